"""Training-data augmentation: motion the training clips do not have, made from them (issue 14, item 2).

Each lever makes one new clip from every *training* clip (:func:`hmdlib.data.prepare_sequences` applies them
after the split, so held-out clips are never augmented and no augmented copy of a test clip can leak into
training). Levers are named by strings, so that configs and the command line can carry them:

=================  ====================================================================================
``"mirror"``       the left-right mirror image: the plane x = 0 of the body's world (X is its left), left and
                   right joints swapped (:data:`MIRROR_PERMUTATION`). Local rotations ``M Omega_sigma(j) M``
                   with ``M = diag(-1, 1, 1)``, the root ``M p``; on the same (mean) skeleton, whose sides
                   differ by up to 1.1 cm per bone, so the result is a valid body on the training skeleton and
                   the mirror image to within that asymmetry.
``"speed:S"``      the clip played S times as fast (0.5 <= S <= 2), resampled back to its frame rate by slerp
                   and a linear root (:func:`hmdlib.data.resample.resample`).
``"height:DY"``    the whole body DY metres higher (|DY| <= 0.3): what a floor calibrated off by DY gives a
                   headset (the canonical frames keep the height, docs/data.md).
``"synthetic:M"``  not a copy: M minutes (0 < M <= 240) of the embedded synthetic world
                   (:func:`hmdlib.data.synthetic.generate_dataset`, seed 0) mixed into the training clips,
                   tagged dataset ``"synthetic"``, their latent factors dropped (:func:`mixed_in`).
=================  ====================================================================================

A copy is named ``<clip>~<lever>`` (``walk_001~mirror``). Bone-length scaling is not a lever here: the
decoder generates bodies on the SMPL mean skeleton and every importer retargets onto it, so scaled bones would
only make inputs that no test clip has.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import torch

from hmdlib.data.motion import MotionSequence
from hmdlib.data.resample import resample
from hmdlib.errors import ConfigError

__all__ = [
    "MIRROR_PERMUTATION",
    "augment",
    "check_levers",
    "copy_levers",
    "mirror",
    "mixed_in",
    "offset_height",
    "change_speed",
]

MIRROR_PERMUTATION = (0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20)
"""SMPL-22 joint j's mirror joint: left and right hips, knees, ankles, feet, collars, shoulders, elbows,
wrists swapped; the spine, neck and head are their own."""

SPEED_RANGE = (0.5, 2.0)
HEIGHT_LIMIT = 0.3
SYNTHETIC_MINUTES_LIMIT = 240.0
MIX_DATASET = "synthetic"
_MIRROR = torch.diag(torch.tensor([-1.0, 1.0, 1.0]))


def mirror(sequence: MotionSequence) -> MotionSequence:
    """The left-right mirror image of ``sequence`` (module docstring), factors kept."""
    perm = list(MIRROR_PERMUTATION)
    M = _MIRROR.to(sequence.local_rotations.dtype)
    local = M @ sequence.local_rotations[:, perm] @ M
    return dataclasses.replace(
        sequence,
        name=f"{sequence.name}~mirror",
        local_rotations=local.contiguous(),
        root_position=(sequence.root_position @ M).contiguous(),
    )


def change_speed(sequence: MotionSequence, speed: float) -> MotionSequence:
    """``sequence`` played ``speed`` times as fast, at its own frame rate (fewer frames for speed > 1)."""
    if not (math.isfinite(speed) and SPEED_RANGE[0] <= speed <= SPEED_RANGE[1]):
        raise ConfigError(f"augment: speed must be within {SPEED_RANGE[0]}..{SPEED_RANGE[1]}, got {speed}")
    fps = float(sequence.fps)
    # sampled at fps / speed and played at fps: decimation where an integer step gives it, slerp otherwise
    out = resample(sequence, fps / speed) if speed != 1.0 else sequence
    return dataclasses.replace(out, name=f"{sequence.name}~speed:{speed:g}", fps=fps)


def offset_height(sequence: MotionSequence, dy: float) -> MotionSequence:
    """``sequence`` moved ``dy`` metres up (negative: down)."""
    if not (math.isfinite(dy) and abs(dy) <= HEIGHT_LIMIT):
        raise ConfigError(f"augment: height offset must be within +-{HEIGHT_LIMIT} m, got {dy}")
    root = sequence.root_position.clone()
    root[:, 1] += dy
    return dataclasses.replace(sequence, name=f"{sequence.name}~height:{dy:g}", root_position=root)


def _parse(lever: str):
    if not isinstance(lever, str):
        raise ConfigError(f"augment: levers are strings such as 'mirror' or 'speed:1.25', got {lever!r}")
    name, _, value = lever.partition(":")
    if name == "mirror" and not value:
        return mirror
    if name in ("speed", "height") and value:
        try:
            number = float(value)
        except ValueError:
            raise ConfigError(f"augment: {lever!r}: {value!r} is not a number") from None
        if name == "speed":
            if not (math.isfinite(number) and SPEED_RANGE[0] <= number <= SPEED_RANGE[1]):
                raise ConfigError(
                    f"augment: {lever!r}: speed must be within {SPEED_RANGE[0]}..{SPEED_RANGE[1]}"
                )
            return lambda s: change_speed(s, number)
        if not (math.isfinite(number) and abs(number) <= HEIGHT_LIMIT):
            raise ConfigError(f"augment: {lever!r}: height offset must be within +-{HEIGHT_LIMIT} m")
        return lambda s: offset_height(s, number)
    if name == "synthetic" and value:
        try:
            minutes = float(value)
        except ValueError:
            raise ConfigError(f"augment: {lever!r}: {value!r} is not a number of minutes") from None
        if not (math.isfinite(minutes) and 0 < minutes <= SYNTHETIC_MINUTES_LIMIT):
            raise ConfigError(
                f"augment: {lever!r}: synthetic minutes must be within 0..{SYNTHETIC_MINUTES_LIMIT:g} (exclusive of 0)"
            )
        return minutes
    raise ConfigError(
        f"augment: unknown lever {lever!r}; use 'mirror', 'speed:S' (0.5..2), 'height:DY' (metres, |DY| <= 0.3) "
        "or 'synthetic:M' (minutes, 0 < M <= 240)"
    )


def check_levers(levers: Sequence[str]) -> tuple[str, ...]:
    """``levers`` as a tuple, each checked (ConfigError naming a bad one or a repeated one)."""
    if isinstance(levers, str):
        raise ConfigError(f"augment: give a list of levers, got the string {levers!r}")
    levers = tuple(levers)
    for lever in levers:
        _parse(lever)
    repeated = sorted({lever for lever in levers if levers.count(lever) > 1})
    if repeated:
        raise ConfigError(f"augment: levers repeated: {', '.join(repeated)}")
    return levers


def copy_levers(levers: Sequence[str]) -> tuple[str, ...]:
    """The levers that make one copy of every training clip (all but ``synthetic:M``), in order."""
    return tuple(lever for lever in check_levers(levers) if callable(_parse(lever)))


def mixed_in(levers: Sequence[str]) -> list[MotionSequence]:
    """The training motion the ``synthetic:M`` levers add: M minutes of the synthetic world per lever (seed 0,
    its sequences named ``synthetic_0_<i>``), the latent factors dropped (a real set has none to match)."""
    from hmdlib.data.synthetic import generate_dataset

    out = []
    for lever in check_levers(levers):
        minutes = _parse(lever)
        if callable(minutes):
            continue
        for s in generate_dataset(minutes=minutes, seed=0):
            out.append(dataclasses.replace(s, name=f"{s.name}~{lever}", factors={}))
    return out


def augment(sequences: Sequence[MotionSequence], levers: Sequence[str]) -> list[MotionSequence]:
    """One copy of every sequence per copy lever, in lever order (the originals are not included; the
    ``synthetic:M`` levers copy nothing, :func:`mixed_in` makes their motion)."""
    makers = [_parse(lever) for lever in copy_levers(levers)]
    with_factors = [s.name for s in sequences if s.factors]
    if makers and with_factors:  # a mirrored kick would keep its acting leg's label: refuse, not mislabel
        raise ConfigError(
            f"augment: sequences with latent factors (synthetic clips: {', '.join(with_factors[:3])}) cannot be "
            "augmented: the factors would no longer describe the motion"
        )
    return [make(s) for make in makers for s in sequences]
