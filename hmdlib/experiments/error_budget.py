"""The error budget of a 16-frame MLP on familiar Bandai motion (issue 14): one change at a time, from a
prototype's setting (the BVH's own 21 joints, joint positions regressed directly, held-out *trials*) to the
project's (SMPL-22 retargeting, local rotations decoded by FK, the 5 % held-out split), each step scored on
the same held-out clips (docs/error_budget.md has the measured budget).

    clips = load_budget_clips(paths, skeleton="native")            # or "smpl" (torso "natural" / "follow")
    train, val, test = split_clips(clips, "prototype")             # or "project" (the study's split)
    result = run_budget_step(BudgetStep(...), train, test, val)    # {"full": {...}, "windows": {...}, ...}

    python -m hmdlib.experiments.error_budget --data ../shared/data/bandai --out runs/error_budget [--steps ...]

runs the steps of :func:`budget_steps` one at a time, writes ``<out>/budget.json`` atomically after each and
prints the Markdown table (:func:`markdown_table`).

What a step can change (:class:`BudgetStep`):

* ``skeleton``: ``"native"`` (Bandai's 21 joints, ``joint_Root`` left out, actor bone lengths, inputs = the
  BVH's own Head / Hand_L / Hand_R poses) or ``"smpl"`` (:func:`hmdlib.data.retarget.retarget_bvh`, inputs and
  targets on the SMPL-22 mean skeleton); ``torso`` the retargeting's torso mode.
* ``model``: ``"positions"`` (an MLP from the canonical head + hands history straight to the joint positions,
  squared error in cm) or ``"project"`` (:class:`hmdlib.evaluation.MLPRegressorBaseline`: 6D local rotations
  + root decoded by FK, the paper's SE(3) loss; SMPL only).
* ``frame``: the canonical frame of each sample, fixed at its own frame t (heights kept):
  ``"headset"`` (head of t) or ``"pelvis"`` (the true pelvis of t, the paper's). Both take their heading from
  the SMPL head / pelvis rotation, which the retargeting transfers rigidly from the BVH's Head / Hips
  (``G = S C``), so the native and SMPL variants share the headings; the origin is the skeleton's own joint.
* ``train_stride``: training samples are the last frames of 16-frame windows at this stride (1: every frame
  with a full history; 4: the project's training windows).
* ``width``, ``depth``, ``epochs``, ``seed``, ``loss``; ``early_stopping``: the project's patience on its
  validation split (only with the project split).

Scoring (both, on every step): ``"full"``: every frame t >= 15 of each held-out clip once, with its complete
16-frame history from the clip; ``"windows"``: the project's protocol (:func:`hmdlib.evaluation.evaluate_method`
on 64-frame test windows at stride 4, every frame of every window, the history padded with the window's first
frame; for the project's baseline it is checked against ``evaluate_method`` itself). MPJPE over all joints,
over the 8 leg joints (hips, knees, ankles, toes / feet), and for SMPL over the 21 joints that have a Bandai
counterpart (all but spine2); also per test dataset and for "familiar" clips (another take of the same
content x style is in training) against "new motion" ones. Positions are in metres, the errors in cm.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import re
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import torch

from hmdlib.atomic_write import atomic_write_json
from hmdlib.data.bvh_parser import bvh_forward_kinematics, parse_bvh
from hmdlib.data.datasets import discover_sources
from hmdlib.data.motion import MotionSequence
from hmdlib.data.preprocess import (
    STRIDE,
    TEST_LENGTH,
    canonical_transform_from_reference,
    split_sequences,
    window_starts,
)
from hmdlib.data.retarget import TORSO_MODES, retarget_bvh
from hmdlib.data.windows import MotionWindows
from hmdlib.errors import ConfigError, MotionDataError
from hmdlib.evaluation.baselines import _MLP, MLPRegressorBaseline, _init_linear, history_indices
from hmdlib.evaluation.evaluation_sets import EvaluationSet
from hmdlib.evaluation.scoring import evaluate_method
from hmdlib.geometry import se3
from hmdlib.skeleton import HEAD, HEAD_AND_HANDS, LEGS, PELVIS, forward_kinematics

Tensor = torch.Tensor

__all__ = [
    "NATIVE_JOINTS",
    "SMPL_OF_NATIVE",
    "NATIVE_LEGS",
    "HISTORY",
    "BudgetClip",
    "BudgetStep",
    "parse_clip_name",
    "load_budget_clip",
    "load_budget_clips",
    "split_clips",
    "sample_indices",
    "canonical_samples",
    "fit_position_mlp",
    "score_positions",
    "familiar",
    "run_budget_step",
    "describe",
    "budget_steps",
    "DEFAULT_STEPS",
    "markdown_table",
    "main",
]

HISTORY = 16
NATIVE_JOINTS = (
    "Hips", "Spine", "Chest", "Neck", "Head",
    "Shoulder_L", "UpperArm_L", "LowerArm_L", "Hand_L",
    "Shoulder_R", "UpperArm_R", "LowerArm_R", "Hand_R",
    "UpperLeg_L", "LowerLeg_L", "Foot_L", "Toes_L",
    "UpperLeg_R", "LowerLeg_R", "Foot_R", "Toes_R",
)  # fmt: skip
"""Bandai's joints in BVH order without the static ``joint_Root``: the prototype's 21-joint skeleton."""
SMPL_OF_NATIVE = (0, 3, 9, 12, 15, 13, 16, 18, 20, 14, 17, 19, 21, 1, 4, 7, 10, 2, 5, 8, 11)
"""The SMPL-22 joint standing for each native joint (the retargeting's position sources; SMPL's spine2, a
point midway on Bandai's Spine-Chest bone, has no counterpart)."""
NATIVE_LEGS = tuple(NATIVE_JOINTS.index(n) for n in NATIVE_JOINTS if n.split("_")[0] in
                    ("UpperLeg", "LowerLeg", "Foot", "Toes"))  # fmt: skip
"""The native leg joints, the same 8 as :data:`hmdlib.skeleton.LEGS` under :data:`SMPL_OF_NATIVE`."""
SKELETONS = ("native", "smpl")
MODELS = ("positions", "project")
REFERENCE_FRAMES = ("headset", "pelvis")
SPLITS = ("prototype", "project")
_NAME = re.compile(r"^(dataset-\d+)_(.+)_([^_]+)_(\d+)$")


@dataclass(frozen=True)
class BudgetClip:
    """One BVH clip on one skeleton, at the file's rate (Bandai: 30 Hz).

    observed: shape=[T, 3, 4, 4] world poses of head, left hand, right hand (the inputs);
    head, pelvis: shape=[T, 4, 4] the references of the headset and pelvis frames;
    joints: shape=[T, J, 3] world joint positions in metres (J = 21 native, 22 SMPL), the targets;
    sequence: the retargeted SMPL-22 clip (``skeleton="smpl"`` only; what the project's baseline trains on).
    """

    name: str
    dataset: str
    content: str
    style: str
    trial: int
    skeleton: str
    observed: Tensor
    head: Tensor
    pelvis: Tensor
    joints: Tensor
    sequence: MotionSequence | None = None

    @property
    def num_frames(self) -> int:
        return int(self.joints.shape[0])


def parse_clip_name(name: str) -> tuple[str, str, str, int]:
    """``"dataset-2_walk_normal_003"`` -> ``("dataset-2", "walk", "normal", 3)``; MotionDataError otherwise."""
    m = _NAME.match(name)
    if m is None:
        raise MotionDataError(f"clip name {name!r} is not Bandai's dataset-N_<content>_<style>_<trial>")
    return m.group(1), m.group(2), m.group(3), int(m.group(4))


def _check(name: str, value, choices) -> None:
    if value not in choices:
        raise ConfigError(f"{name}: must be one of {', '.join(map(str, choices))}, got {value!r}")


def _pose(R: Tensor, t: Tensor) -> Tensor:
    return se3.from_rotation_translation(R.float(), t.float())


def load_budget_clip(path: str | Path, skeleton: str = "native", torso: str = "natural") -> BudgetClip:
    """A Bandai BVH clip on its own 21 joints (``"native"``) or retargeted to SMPL-22 (``"smpl"``, ``torso``
    as in :func:`hmdlib.data.retarget.aligned_joints`). See :class:`BudgetClip`."""
    _check("skeleton", skeleton, SKELETONS)
    _check("torso", torso, TORSO_MODES)
    data = parse_bvh(path)
    dataset, content, style, trial = parse_clip_name(Path(path).stem)
    seq = retarget_bvh(data, "bandai", torso=torso)
    G = seq.global_poses().float()  # [T, 22, 4, 4]
    if skeleton == "smpl":
        return BudgetClip(
            seq.name, dataset, content, style, trial, skeleton,
            G[:, list(HEAD_AND_HANDS)], G[:, HEAD], G[:, PELVIS], G[..., :3, 3].contiguous(), seq,
        )  # fmt: skip
    R, p = (torch.from_numpy(a) for a in bvh_forward_kinematics(data, 0.01))
    idx = [data.skeleton.index(n) for n in NATIVE_JOINTS]
    hh = [data.skeleton.index(n) for n in ("Head", "Hand_L", "Hand_R")]
    # headings from the SMPL head / pelvis: the same BVH rotations times a constant calibration (G = S C),
    # so the native bones' arbitrary local axes need no heading convention of their own
    return BudgetClip(
        seq.name, dataset, content, style, trial, skeleton,
        _pose(R[:, hh], p[:, hh]),
        _pose(G[:, HEAD, :3, :3], p[:, data.skeleton.index("Head")]),
        _pose(G[:, PELVIS, :3, :3], p[:, data.skeleton.index("Hips")]),
        p[:, idx].float().contiguous(),
    )  # fmt: skip


def load_budget_clips(
    paths: Sequence[str | Path],
    skeleton: str = "native",
    torso: str = "natural",
    min_frames: int = TEST_LENGTH,
) -> list[BudgetClip]:
    """Every BVH clip of ``paths`` (files or folders, :func:`hmdlib.data.discover_sources`) at least ``min_frames``
    long (the project keeps clips of >= 64 frames), sorted by name."""
    files = [f for f in discover_sources(paths) if f.suffix.lower() == ".bvh"]
    if not files:
        raise MotionDataError(f"paths: no BVH files in {[str(p) for p in paths]}")
    clips = [load_budget_clip(f, skeleton, torso) for f in files]
    return sorted((c for c in clips if c.num_frames >= min_frames), key=lambda c: c.name)


def split_clips(
    clips: Sequence[BudgetClip],
    split: str = "prototype",
    *,
    test_trial: int = 5,
    train_trials: Sequence[int] | None = None,
    seed: int = 0,
) -> tuple[list[BudgetClip], list[BudgetClip], list[BudgetClip]]:
    """(train, validation, test) clips.

    ``"prototype"``: test = dataset-2's trial ``test_trial`` of every content x style (the same motions as in
    training, another take), train = all of dataset 1 and dataset-2 trials ``train_trials`` (default: every
    other trial), no validation. ``"project"``: the study's split (:func:`hmdlib.data.split_sequences` over
    one ``"bandai"`` tag, seed 0: 5 % test, 5 % of the rest validation), which `hmd study` draws.
    """
    _check("split", split, SPLITS)
    if split == "project":
        parts = split_sequences([("bandai", c.name) for c in clips], seed)
        return tuple(
            [c for c, s in zip(clips, parts, strict=True) if s == name]
            for name in ("train", "validation", "test")
        )
    test = [c for c in clips if c.dataset == "dataset-2" and c.trial == test_trial]
    train = [
        c for c in clips
        if c.dataset != "dataset-2" or (c.trial != test_trial and (train_trials is None or c.trial in train_trials))
    ]  # fmt: skip
    if not test:
        raise MotionDataError(f"test_trial: no dataset-2 clip of trial {test_trial}")
    return train, [], test


def sample_indices(
    num_frames: int, mode: str, history: int = HISTORY, stride: int = 1
) -> tuple[Tensor, Tensor]:
    """Frames and their histories -> (t shape=[n], history indices shape=[n, history], oldest first).

    ``"train"``: the last frame of every ``history``-frame window at ``stride`` (its history complete);
    ``"full"``: every frame t >= history - 1 with history t - history + 1 .. t;
    ``"windows"``: every frame of every 64-frame window at stride 4, the history cut at the window's start
    and padded with its first frame (:func:`hmdlib.evaluation.baselines.history_indices`), as the project
    scores.
    """
    _check("mode", mode, ("train", "full", "windows"))
    if mode == "windows":
        starts = torch.from_numpy(window_starts(num_frames, TEST_LENGTH, STRIDE))
        hist = (starts[:, None, None] + history_indices(TEST_LENGTH, history)).reshape(-1, history)
        return hist[:, -1].clone(), hist
    step = stride if mode == "train" else 1
    t = torch.from_numpy(window_starts(num_frames, history, step)) + (history - 1)
    return t, t[:, None] - (history - 1) + torch.arange(history)


def canonical_samples(clip: BudgetClip, t: Tensor, hist: Tensor, frame: str) -> tuple[Tensor, Tensor]:
    """Inputs and targets in the canonical frame of each sample's frame t (heights kept).

    -> (features shape=[n, history * 36]: head, left hand, right hand poses as 12 numbers each, oldest frame
    first; joints shape=[n, J, 3] metres)
    """
    _check("frame", frame, REFERENCE_FRAMES)
    ref = (clip.head if frame == "headset" else clip.pelvis)[t]
    C = canonical_transform_from_reference(ref, keep_height=True)  # [n, 4, 4]
    x = se3.to_features(C[:, None, None] @ clip.observed[hist]).flatten(1)
    y = clip.joints[t] @ C[:, :3, :3].transpose(-1, -2) + C[:, None, :3, 3]
    return x, y


def _stack(
    clips: Sequence[BudgetClip], mode: str, frame: str, stride: int = 1
) -> tuple[Tensor, Tensor, Tensor]:
    xs, ys, owner = [], [], []
    for i, c in enumerate(clips):
        t, hist = sample_indices(c.num_frames, mode, stride=stride)
        x, y = canonical_samples(c, t, hist, frame)
        xs.append(x)
        ys.append(y)
        owner.append(torch.full((len(t),), i))
    return torch.cat(xs), torch.cat(ys), torch.cat(owner)


class _PositionMLP:
    """Standardised inputs -> joint positions (cm, standardised per coordinate): the prototype's regressor."""

    def __init__(self, x: Tensor, y: Tensor, width: int, depth: int, generator: torch.Generator):
        self.x_mean, x_std = x.mean(0), x.std(0)
        self.x_std = torch.where(x_std > 1e-6, x_std, torch.ones_like(x_std))  # constant inputs stay 0
        flat = y.flatten(1) * 100.0
        self.y_mean, self.y_std = flat.mean(0), flat.std(0).clamp_min(1e-3)
        self.shape = tuple(y.shape[1:])
        self.network = _MLP(x.shape[1], width, depth, flat.shape[1])
        _init_linear(self.network, generator)

    @torch.no_grad()
    def __call__(self, x: Tensor) -> Tensor:
        self.network.eval()
        out = torch.cat(
            [self.network((x[s : s + 4096] - self.x_mean) / self.x_std) for s in range(0, len(x), 4096)]
        )
        return (out * self.y_std + self.y_mean).unflatten(1, self.shape) / 100.0


def fit_position_mlp(
    x: Tensor,
    y: Tensor,
    *,
    width: int = 512,
    depth: int = 4,
    epochs: int = 10,
    learning_rate: float = 1e-3,
    batch_size: int = 256,
    seed: int = 0,
) -> _PositionMLP:
    """Fit the position regressor: Adam on the squared error of the positions in cm, minibatches drawn from
    ``torch.Generator(seed)``, a fixed number of epochs (the last weights kept).

    x: shape=[n, D] features; y: shape=[n, J, 3] metres -> a callable ``features -> [m, J, 3] metres``.
    """
    for name, v in (("width", width), ("depth", depth), ("epochs", epochs), ("batch_size", batch_size)):
        if not (isinstance(v, int) and v >= 1):
            raise ConfigError(f"{name}: must be a positive integer, got {v!r}")
    if x.ndim != 2 or y.ndim != 3 or len(x) != len(y) or len(x) == 0:
        raise ConfigError(
            f"x, y: need [n, D] and [n, J, 3] with n >= 1, got {tuple(x.shape)}, {tuple(y.shape)}"
        )
    generator = torch.Generator().manual_seed(seed)
    model = _PositionMLP(x, y, width, depth, generator)
    xs = (x - model.x_mean) / model.x_std
    ys = (y.flatten(1) * 100.0 - model.y_mean) / model.y_std
    weight = model.y_std.square()  # the loss in cm^2, not in standardised units
    optimiser = torch.optim.Adam(model.network.parameters(), lr=learning_rate)
    model.network.train()
    for _ in range(epochs):
        order = torch.randperm(len(xs), generator=generator)
        for begin in range(0, len(xs), batch_size):
            idx = order[begin : begin + batch_size]
            loss = ((model.network(xs[idx]) - ys[idx]).square() * weight).mean()
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
    return model


def score_positions(predicted: Tensor, truth: Tensor, skeleton: str) -> dict[str, float]:
    """MPJPE (cm) over all joints, the legs and, for SMPL, the 21 joints with a native counterpart.

    predicted, truth: shape=[n, J, 3] metres (any common frame per sample).
    """
    _check("skeleton", skeleton, SKELETONS)
    err = (predicted - truth).norm(dim=-1).double() * 100.0  # [n, J]
    legs = NATIVE_LEGS if skeleton == "native" else LEGS
    out = {
        "mpjpe_cm": float(err.mean()),
        "legs_cm": float(err[:, list(legs)].mean()),
        "samples": int(len(err)),
    }
    out["mpjpe21_cm"] = (
        out["mpjpe_cm"] if skeleton == "native" else float(err[:, list(SMPL_OF_NATIVE)].mean())
    )
    return out


@dataclass(frozen=True)
class BudgetStep:
    """One configuration of the chain (the module docstring says what each field changes)."""

    name: str
    skeleton: str = "native"
    torso: str = "natural"
    model: str = "positions"
    frame: str = "headset"
    split: str = "prototype"
    train_stride: int = 1
    width: int = 512
    depth: int = 4
    epochs: int = 10
    loss: str = "se3"
    early_stopping: bool = False
    seed: int = 0

    def __post_init__(self):
        _check("skeleton", self.skeleton, SKELETONS)
        _check("torso", self.torso, TORSO_MODES)
        _check("model", self.model, MODELS)
        _check("frame", self.frame, REFERENCE_FRAMES)
        _check("split", self.split, SPLITS)
        if self.model == "project" and self.skeleton != "smpl":
            raise ConfigError("model: 'project' (FK on SMPL-22 local rotations) needs skeleton='smpl'")
        if self.early_stopping and (self.model != "project" or self.split != "project"):
            raise ConfigError("early_stopping: the project's baseline on the project split only")
        for name in ("train_stride", "width", "depth", "epochs"):
            v = getattr(self, name)
            if not (isinstance(v, int) and v >= 1):
                raise ConfigError(f"{name}: must be a positive integer, got {v!r}")


def _fit_project_baseline(
    step: BudgetStep, train: Sequence[BudgetClip], validation: Sequence[BudgetClip]
) -> MLPRegressorBaseline:
    """The project's MLPRegressorBaseline fitted on 16-frame windows of ``train`` at ``train_stride`` (and, with
    ``early_stopping``, the project's patience of 6 epochs on 16-frame validation windows at stride 4)."""
    windows = MotionWindows.from_sequences(
        [c.sequence for c in train], HISTORY, step.train_stride, step.frame
    )
    val = None
    if step.early_stopping and validation:
        val = MotionWindows.from_sequences([c.sequence for c in validation], HISTORY, STRIDE, step.frame)
    baseline = MLPRegressorBaseline(
        history=HISTORY, width=step.width, depth=step.depth, loss=step.loss, max_epochs=step.epochs,
        patience=6 if step.early_stopping else step.epochs, seed=step.seed, frame=step.frame,
    )  # fmt: skip
    return baseline.fit(windows, val)


@torch.no_grad()
def _project_positions(baseline: MLPRegressorBaseline, clip: BudgetClip, hist: Tensor) -> Tensor:
    """World joint positions shape=[n, 22, 3] of frames ``hist[:, -1]`` from their histories ``hist`` [n, 16],
    through the baseline's own inputs, standardisation, network and FK (as its ``predict_batch`` does for
    the last frame of a 16-frame window)."""
    world, out = clip.sequence.global_poses().float(), []
    frame_t = torch.tensor([HISTORY - 1])
    for s in range(0, len(hist), 2048):
        win = world[hist[s : s + 2048]]  # [m, 16, 22, 4, 4]
        f, C = baseline._frame_inputs(win, frame_t)  # C: world -> the canonical frame of t
        flat = f.reshape(len(win), -1)
        local, root = baseline._predict_canonical(baseline._standardise(flat), flat)
        pred = forward_kinematics(local, root, baseline.skeleton)
        out.append((se3.inverse(C[:, 0])[:, None] @ pred)[..., :3, 3])
    return torch.cat(out)


def _evaluate_method_windows(baseline: MLPRegressorBaseline, test: Sequence[BudgetClip], frame: str) -> dict:
    """The project's own scoring of a fitted baseline (:func:`hmdlib.evaluation.evaluate_method` on the 64-frame
    test windows at stride 4 of ``test``): the cross-check of this module's ``"windows"`` protocol."""
    windows = MotionWindows.from_sequences([c.sequence for c in test], TEST_LENGTH, STRIDE, frame)
    test_set = EvaluationSet(
        "budget-test", windows, kind="split", total_windows=len(windows), available_windows=len(windows)
    )
    m = evaluate_method(baseline, test_set)[0].metrics
    return {"mpjpe_cm": m["mpjpe_cm"], "legs_cm": m["legs_position_error_cm"], "windows": len(windows)}


def familiar(clip: BudgetClip, train: Sequence[BudgetClip]) -> bool:
    """Whether another take of the clip's motion (same dataset, content and style) is in ``train``."""
    return any((c.dataset, c.content, c.style) == (clip.dataset, clip.content, clip.style) for c in train)


def run_budget_step(
    step: BudgetStep,
    train: Sequence[BudgetClip],
    test: Sequence[BudgetClip],
    validation: Sequence[BudgetClip] = (),
    cross_check: bool = True,
) -> dict:
    """Train ``step``'s regressor on ``train`` and score it on ``test`` both ways (module docstring).

    -> ``{"step": asdict(step), "full": metrics, "windows": metrics, "groups": {group: {"full", "windows"}},
    "fit_seconds", "train_samples", "test_clips"}`` with the metrics of :func:`score_positions`; the groups
    are each test dataset and ``"familiar"`` / ``"new motion"`` (:func:`familiar`); ``"epochs_run"``. For
    ``model="project"`` also ``"history_log"`` (the baseline's loss per epoch) and, with ``cross_check``,
    ``"evaluate_method"``: the project's own window scoring of the same baseline.
    """
    if not train or not test:
        raise MotionDataError("train, test: need at least one clip each")
    bad = {c.skeleton for c in (*train, *test, *validation)} - {step.skeleton}
    if bad:
        raise ConfigError(f"step.skeleton is {step.skeleton!r} but clips on {sorted(bad)} were given")
    start = time.perf_counter()
    if step.model == "positions":
        x, y, _ = _stack(train, "train", step.frame, step.train_stride)
        model = fit_position_mlp(x, y, width=step.width, depth=step.depth, epochs=step.epochs, seed=step.seed)
        info = {"train_samples": int(len(x)), "epochs_run": step.epochs}
    else:
        baseline = _fit_project_baseline(step, train, validation)
        info = {
            "train_samples": _count_samples(train, step),
            "epochs_run": len(baseline.history_log),
            "history_log": baseline.history_log,  # per epoch: train (and validation) loss
        }
    fit_seconds = time.perf_counter() - start
    rows: dict[str, list[tuple[tuple[str, ...], Tensor, Tensor]]] = {"full": [], "windows": []}
    for clip in test:
        groups = (clip.dataset, "familiar" if familiar(clip, train) else "new motion")
        for mode in rows:
            t, hist = sample_indices(clip.num_frames, mode)
            # windows repeat (t, history) pairs: predict each distinct one once
            unique, inverse = torch.unique(hist, dim=0, return_inverse=True)
            _, truth = canonical_samples(clip, t, hist, step.frame)
            if step.model == "positions":
                x, _ = canonical_samples(clip, unique[:, -1], unique, step.frame)
                pred = model(x)[inverse]
            else:
                world = _project_positions(baseline, clip, unique)[inverse]  # [n, 22, 3] world
                ref = (clip.head if step.frame == "headset" else clip.pelvis)[t]
                C = canonical_transform_from_reference(ref, keep_height=True)
                pred = world @ C[:, :3, :3].transpose(-1, -2) + C[:, None, :3, 3]
            rows[mode].append((groups, pred, truth))

    def score(keep) -> dict:
        out = {}
        for mode, r in rows.items():
            chosen = [(p, y) for g, p, y in r if keep(g)]
            if chosen:
                out[mode] = score_positions(
                    torch.cat([p for p, _ in chosen]), torch.cat([y for _, y in chosen]), step.skeleton
                )
        return out

    result = {"step": asdict(step), **info, "fit_seconds": round(fit_seconds, 1), "test_clips": len(test)}
    result.update(score(lambda g: True))
    names = sorted({g for r in rows["full"] for g in r[0]})
    result["groups"] = {
        n: {**score(lambda g, n=n: n in g), "clips": sum(n in r[0] for r in rows["full"])} for n in names
    }
    if step.model == "project" and cross_check:
        result["evaluate_method"] = _evaluate_method_windows(baseline, test, step.frame)
    return result


def _count_samples(train: Sequence[BudgetClip], step: BudgetStep) -> int:
    return sum(len(sample_indices(c.num_frames, "train", stride=step.train_stride)[0]) for c in train)


def describe(step: BudgetStep) -> str:
    """One line: the step's settings (the driver's table and the doc use it)."""
    return (
        f"{step.skeleton}{'' if step.skeleton == 'native' else '/' + step.torso}, {step.model}"
        f"{'/' + step.loss if step.model == 'project' else ''}, {step.frame}, {step.split} split, "
        f"stride {step.train_stride}, {step.depth}x{step.width}, {step.epochs} ep"
        f"{' (early stop)' if step.early_stopping else ''}"
    )


# ---- the budget: the chain from the prototype to the project, and the variants ----------------------------
def budget_steps(epochs: int = 20) -> dict[str, tuple[str, BudgetStep]]:
    """The budget's steps by name -> (what changes from the step before it, or from its base, the step).

    The chain ``prototype`` -> ``retarget`` -> ``fk-model`` -> ``stride4`` -> ``depth3`` ->
    ``project-split`` changes one thing at a time from the prototype's setting to the project's 16-frame MLP
    (``mlp16`` of ``hmd study``, headset frame); the others vary one thing of the step they name. Every run
    trains ``epochs`` epochs (``2 x epochs`` in the ``-epochs2x`` variants; the project split stops early).
    """
    e = epochs
    proto = BudgetStep("prototype", epochs=e)
    retarget = dataclasses.replace(proto, name="retarget", skeleton="smpl")
    fk = dataclasses.replace(retarget, name="fk-model", model="project")
    stride4 = dataclasses.replace(fk, name="stride4", train_stride=STRIDE)
    depth3 = dataclasses.replace(stride4, name="depth3", depth=3)
    split = dataclasses.replace(depth3, name="project-split", split="project", early_stopping=True)
    r = dataclasses.replace
    return {
        "prototype": ("the prototype: native 21 joints, positions, prototype split", proto),
        "retarget": ("SMPL-22 retargeting (torso natural), still positions", retarget),
        "fk-model": ("the project's MLPRegressorBaseline: 6D local rotations + FK, SE(3) loss", fk),
        "stride4": ("training frames: last frame of 16-frame windows at stride 4", stride4),
        "depth3": ("the project's capacity, 3 x 512", depth3),
        "project-split": ("the project's split (5 % of clips held out), early stopping", split),
        "torso-follow": ("retarget with torso='follow'", r(retarget, name="torso-follow", torso="follow")),
        "proto-pelvis": ("prototype, canonical frame of the true pelvis", r(proto, name="proto-pelvis", frame="pelvis")),
        "proto-stride4": ("prototype, training stride 4", r(proto, name="proto-stride4", train_stride=STRIDE)),
        "proto-depth3": ("prototype, 3 x 512", r(proto, name="proto-depth3", depth=3)),
        "proto-wide": ("prototype, 4 x 1024", r(proto, name="proto-wide", width=1024)),
        "proto-epochs2x": ("prototype, twice the epochs", r(proto, name="proto-epochs2x", epochs=2 * e)),
        "proto-project-split": ("prototype model on the project's split", r(proto, name="proto-project-split", split="project")),
        "fk-mse": ("fk-model with the position + rotation loss", r(fk, name="fk-mse", loss="mse")),
        "fk-quarter-epochs": ("fk-model, a quarter of the epochs (stride4's number of updates)", r(fk, name="fk-quarter-epochs", epochs=max(1, e // 4))),
        "depth3-mse": ("depth3 with the position + rotation loss", r(depth3, name="depth3-mse", loss="mse")),
        "depth3-wide": ("depth3, 3 x 1024", r(depth3, name="depth3-wide", width=1024)),
        "retarget-pelvis": ("retarget, canonical frame of the true pelvis", r(retarget, name="retarget-pelvis", frame="pelvis")),
        "depth3-pelvis": ("depth3, canonical frame of the true pelvis", r(depth3, name="depth3-pelvis", frame="pelvis")),
        "depth3-epochs2x": ("depth3, twice the epochs", r(depth3, name="depth3-epochs2x", epochs=2 * e)),
    }  # fmt: skip


DEFAULT_STEPS = (
    "prototype", "retarget", "torso-follow", "fk-model", "stride4", "depth3", "project-split",
    "proto-pelvis", "proto-stride4", "proto-depth3", "proto-epochs2x", "proto-project-split", "depth3-epochs2x",
)  # fmt: skip


def _cell(metrics: dict | None, key: str) -> str:
    return "-" if not metrics or key not in metrics else f"{metrics[key]:.2f}"


def markdown_table(results: Sequence[dict]) -> str:
    """The budget table: one row per step, MPJPE and legs (cm) on every full-history frame and in the
    project's windows, the familiar / new-motion split of the full-history MPJPE, the training set."""
    lines = [
        "| step | change | test clips | MPJPE | legs | windows MPJPE | windows legs | familiar | new motion "
        "| train samples | epochs | fit s |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in results:
        groups = r.get("groups", {})
        fam, new = groups.get("familiar", {}).get("full"), groups.get("new motion", {}).get("full")
        lines.append(
            f"| {r['step']['name']} | {r.get('change', '')} | {r['test_clips']} ({r['step']['split']}) "
            f"| {_cell(r['full'], 'mpjpe_cm')} | {_cell(r['full'], 'legs_cm')} "
            f"| {_cell(r['windows'], 'mpjpe_cm')} | {_cell(r['windows'], 'legs_cm')} "
            f"| {_cell(fam, 'mpjpe_cm')} | {_cell(new, 'mpjpe_cm')} "
            f"| {r['train_samples']} | {r['epochs_run']} | {r['fit_seconds']:.0f} |"
        )
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m hmdlib.experiments.error_budget",
        description="The error budget of a 16-frame MLP on familiar Bandai motion (docs/error_budget.md).",
    )
    p.add_argument("--data", required=True, help="the Bandai folder (dataset-1/, dataset-2/ below it)")
    p.add_argument("--out", required=True, help="folder for budget.json (written after every step)")
    p.add_argument("--steps", nargs="+", default=list(DEFAULT_STEPS), help="steps to run, in order")
    p.add_argument("--epochs", type=int, default=20, help="epochs of every run (default 20)")
    p.add_argument("--test-trial", type=int, default=5, help="dataset-2 trial held out (prototype split)")
    p.add_argument("--seed", type=int, default=0, help="seed of every run (initialisation, minibatches)")
    p.add_argument("--no-cross-check", action="store_true", help="skip evaluate_method on project steps")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the budget steps one after the other, write ``<out>/budget.json`` atomically after each, print the
    Markdown table. Raises ConfigError / MotionDataError naming the bad argument."""
    args = _parser().parse_args(argv)
    data = Path(args.data)
    if not data.is_dir():
        raise MotionDataError(f"--data: {data} is not a folder")
    if not (isinstance(args.epochs, int) and args.epochs >= 1):
        raise ConfigError(f"--epochs: must be a positive integer, got {args.epochs!r}")
    steps = budget_steps(args.epochs)
    unknown = [s for s in args.steps if s not in steps]
    if unknown:
        raise ConfigError(f"--steps: unknown step(s) {unknown}; choose from {', '.join(steps)}")
    out = Path(args.out)
    report = {
        "command": "python -m hmdlib.experiments.error_budget " + " ".join(argv if argv is not None else sys.argv[1:]),
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "machine": f"{platform.node()} {platform.machine()}, {os.cpu_count()} cores, torch {torch.__version__}, "
        f"{torch.get_num_threads()} thread(s)",
        "data": str(data),
        "steps": [],
    }  # fmt: skip
    clips: dict[tuple[str, str], list[BudgetClip]] = {}
    for name in args.steps:
        change, step = steps[name]
        step = dataclasses.replace(step, seed=args.seed)
        key = (step.skeleton, step.torso if step.skeleton == "smpl" else "natural")
        if key not in clips:
            clips[key] = load_budget_clips([data], *key)
        train, validation, test = split_clips(clips[key], step.split, test_trial=args.test_trial)
        result = run_budget_step(step, train, test, validation, cross_check=not args.no_cross_check)
        result.update(change=change, describe=describe(step))
        report["steps"].append(result)
        atomic_write_json(out / "budget.json", report)
        print(f"{name}: {describe(step)}: MPJPE {result['full']['mpjpe_cm']:.2f} cm", flush=True)
    print(markdown_table(report["steps"]))
    return 0


if __name__ == "__main__":
    sys.exit(main())
