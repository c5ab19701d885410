"""The synthetic world's ground truth of ambiguity: the bodies a headset cannot tell apart.

In a kick or a leg raise the generator draws the arms, trunk and head the same way for either leg
(:mod:`hmdlib.data.synthetic`), so the same sequence regenerated with the other acting leg in the segment of
frame t (``generate_sequence(..., mirror_acting_legs=[segment])``) has the same head and hands and another
body. Only that segment is mirrored: the stance foot drives the pelvis, so mirroring earlier kicks too would
move the whole body by the time of frame t. For a
frame of a test window, :func:`headset_alternatives` returns both bodies: the truth and its alternative.
They coincide where no leg acts (the legs are then determined by the head and hands, up to the world's
small standing noise). A posterior over bodies given the head and hands should put about half its mass on
each of the two during a kick; :func:`hmdlib.evaluation.ambiguity.score_alternatives` scores samples
against them.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

import torch

from hmdlib.data.synthetic import generate_sequence, sequence_seed
from hmdlib.errors import MotionDataError
from hmdlib.skeleton import HEAD, HEAD_AND_HANDS, LEGS, forward_kinematics

__all__ = ["HeadsetAlternatives", "headset_alternatives"]

_NAME = re.compile(r"^synthetic_(-?\d+)_(\d+)$")


@dataclass
class HeadsetAlternatives:
    """Two bodies per frame with the same head and hands, in the windows' canonical frames.

    bodies: shape=[M, 2, 22, 4, 4]; ``bodies[:, 0]`` the truth (as the windows hold it), ``bodies[:, 1]``
    the body with the other acting leg. legs_gap: [M] mean distance of the 8 leg joints between the two (m).
    head_hands_gap: [M] largest distance of the head and wrists between the two (m), after the alternative is
    moved horizontally under the true head (the stance foot drives the pelvis, so a kick that blends in from
    a walk leaves the mirrored body a few centimetres elsewhere on the floor): about a millimetre, from the
    SMPL skeleton's small left-right asymmetry, more during blends with the legs of a walk. consistent: [M] bool, ``head_hands_gap`` at most
    ``consistent_below``: the alternative is one the headset cannot tell from the truth.
    ambiguous: [M] bool, consistent and ``legs_gap`` above ``ambiguous_above``: two distinct bodies.
    """

    bodies: torch.Tensor
    legs_gap: torch.Tensor
    head_hands_gap: torch.Tensor
    consistent: torch.Tensor
    ambiguous: torch.Tensor


def headset_alternatives(
    windows, window_index, frame_index, ambiguous_above: float = 0.02, consistent_below: float = 0.01
) -> HeadsetAlternatives:
    """The truth and its mirrored-leg alternative for frames ``frame_index`` of windows ``window_index``.

    windows: ``MotionWindows`` of the synthetic world (sequence names ``synthetic_<seed>_<i>``);
    window_index, frame_index: shape=[M] integer tensors (frame within the window).
    Raises MotionDataError when a window is not from the synthetic generator or does not match it.
    """
    w = torch.as_tensor(window_index, dtype=torch.long).reshape(-1)
    f = torch.as_tensor(frame_index, dtype=torch.long).reshape(-1)
    if w.shape != f.shape:
        raise MotionDataError(
            f"window_index and frame_index must have one shape, got {tuple(w.shape)}, {tuple(f.shape)}"
        )
    if len(w) and (int(f.min()) < 0 or int(f.max()) >= windows.length):
        raise MotionDataError(
            f"frame_index must lie in [0, {windows.length}), got {int(f.min())}..{int(f.max())}"
        )
    truth = windows.batch(w).global_poses[torch.arange(len(w)), f]  # [M, 22, 4, 4], window frame
    alternative = torch.empty_like(truth)
    seq = windows.window_sequence[w]
    frame_in_seq = windows.window_start[w] + f
    segment = (
        windows.factors["segment"][windows.sequence_offsets[seq] + frame_in_seq]
        if "segment" in windows.factors
        else None
    )
    if segment is None:
        raise MotionDataError("the windows carry no 'segment' factor: not from the synthetic generator")
    for s, g in torch.unique(torch.stack([seq, segment], 1), dim=0).tolist():
        name = windows.sequence_names[s]
        match = _NAME.match(name)
        if match is None:
            raise MotionDataError(
                f"sequence {name!r} is not from the synthetic generator (synthetic_<seed>_<i>)"
            )
        seed, index = int(match.group(1)), int(match.group(2))
        frames = int(windows.sequence_offsets[s + 1] - windows.sequence_offsets[s])
        mirrored = generate_sequence(frames / windows.fps, sequence_seed(seed, index), windows.fps,
                                     mirror_acting_legs=[g])  # fmt: skip
        if mirrored.num_frames != frames:
            raise MotionDataError(
                f"sequence {name!r}: regenerated {mirrored.num_frames} frames, stored {frames}"
            )
        rows = ((seq == s) & (segment == g)).nonzero().reshape(-1)
        t = frame_in_seq[rows]
        world = forward_kinematics(mirrored.local_rotations[t], mirrored.root_position[t], mirrored.skeleton)
        alternative[rows] = windows.canonical[w[rows]][:, None] @ world.to(truth.dtype)
    # the stance foot drives the pelvis, so where a kick blends in from a walk the other stance foot leaves the
    # mirrored body a few cm elsewhere on the floor: move it horizontally under the true head
    shift = truth[:, HEAD, :3, 3] - alternative[:, HEAD, :3, 3]
    shift[:, 1] = 0.0  # Y up: heights stay as generated
    alternative[..., :3, 3] += shift[:, None]
    legs_gap = (truth[:, LEGS, :3, 3] - alternative[:, LEGS, :3, 3]).norm(dim=-1).mean(-1)
    hh = list(HEAD_AND_HANDS)
    head_hands_gap = (truth[:, hh, :3, 3] - alternative[:, hh, :3, 3]).norm(dim=-1).amax(-1)
    consistent = head_hands_gap <= consistent_below
    return HeadsetAlternatives(
        bodies=torch.stack([truth, alternative], 1),
        legs_gap=legs_gap,
        head_hands_gap=head_hands_gap,
        consistent=consistent,
        ambiguous=consistent & (legs_gap > ambiguous_above),
    )
