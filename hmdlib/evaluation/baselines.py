"""Simple baselines from the headset signal (head + both hands), sharing one interface.

    baseline.fit(train: MotionWindows, validation: MotionWindows | None = None) -> baseline
    baseline.predict(windows: MotionWindows) -> Tensor [N, L, 22, 4, 4]   (every frame of every window)
    baseline.predict_batch(batch: WindowBatch) -> Tensor [B, L, 22, 4, 4]

Frame t is predicted from the head and hands of frames ``t - history + 1 .. t`` only (and, with
``frame="pelvis"``, the canonical frame of the true pelvis of frame t, as the paper's protocol gives it). Frames of a window that
have fewer than ``history - 1`` predecessors repeat the window's first frame, as the sequence models do
(:mod:`hmdlib.models`). Training samples are the frames with a complete history inside a training window
(all frames for ``history = 1``, the last frame of each 16-frame window for ``history = 16``).

Per-frame canonical frame (``canonicalize="frame"``, the default): each sample is expressed in the headset
frame of its own frame t, ``C_t`` = the rotation about +Y that turns the head's heading to +Z and the
horizontal translation that puts the head above the origin (heights kept, as in
:func:`hmdlib.data.preprocess.canonical_transforms`). The prediction is mapped back by ``C_t^-1``, so the
output is in the window's frame, like the targets. This makes a baseline independent of where frame t lies in
the window (in a 64-frame test window the body walks metres away from the origin of the window frame, further
than in any 16-frame training window). ``canonicalize="window"`` uses the window's frame as it is.
``frame="pelvis"`` canonicalises at the true pelvis of frame t instead of the head (the paper's frame, as the
models trained with ``frame="pelvis"`` see their inputs; information a headset does not have).

The predicted body is decoded by forward kinematics (:func:`hmdlib.skeleton.forward_kinematics`) from 22 local
rotations and a root position, so every prediction is a valid skeleton with the mean SMPL bone lengths.

A fitted baseline is saved like a checkpoint (:func:`save_baseline`: one ``torch.save`` dict of format
:data:`BASELINE_FORMAT`, written atomically by :func:`hmdlib.checkpoint_io.save_checkpoint`) and loaded with
``weights_only=True`` (:func:`load_baseline`); :meth:`Baseline.state` / :func:`baseline_from_state` are the
in-memory form inside it.
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterator
from pathlib import Path

import torch
from torch import nn

import hmdlib
from hmdlib.checkpoint_io import save_checkpoint
from hmdlib.data.preprocess import canonical_transforms, heading_angle, yaw_rotation
from hmdlib.errors import CheckpointError, ConfigError, MotionDataError
from hmdlib.geometry import se3, se3_left_invariant_squared_distance, so3
from hmdlib.skeleton import (
    HEAD,
    HEAD_AND_HANDS,
    NUM_JOINTS,
    Skeleton,
    forward_kinematics,
    global_to_local_rotations,
)

Tensor = torch.Tensor

__all__ = [
    "Baseline",
    "MeanPoseBaseline",
    "NearestNeighbourBaseline",
    "MLPRegressorBaseline",
    "BASELINES",
    "build_baseline",
    "baseline_from_state",
    "BASELINE_FORMAT",
    "save_baseline",
    "load_baseline",
    "chordal_mean",
    "history_indices",
    "headset_frame_transforms",
]


# ---- helpers ----------------------------------------------------------------------------------------------
def chordal_mean(R: Tensor, dim: int = 0, weights: Tensor | None = None) -> Tensor:
    """Chordal L2 mean of rotations: the rotation closest (Frobenius) to their (weighted) arithmetic mean.

    ``argmin_R sum_i w_i ||R - R_i||_F^2 = project_to_so3(sum_i w_i R_i)``. R: [..., 3, 3] reduced over ``dim``
    (a batch axis, not one of the last two); weights: broadcastable to R's shape without its last two axes.
    """
    if weights is not None:
        R = R * weights[..., None, None]
    return so3.project_to_so3(R.sum(dim))


def history_indices(length: int, history: int, device=None) -> Tensor:
    """Frame indices of the history of every frame of a window, padded with frame 0.

    -> shape=[length, history] int64, row t = ``max(0, t - history + 1) ... t`` (oldest first).
    """
    t = torch.arange(length, device=device)[:, None]
    k = torch.arange(history, device=device)[None, :]
    return (t - (history - 1) + k).clamp_min(0)


def headset_frame_transforms(head_poses: Tensor) -> Tensor:
    """World-to-headset-frame transforms ``C`` from head poses, heights kept (see the module docstring).

    head_poses: shape=[..., 4, 4] -> shape=[..., 4, 4]
    """
    R = yaw_rotation(-heading_angle(head_poses[..., :3, :3]))
    origin = head_poses[..., :3, 3].clone()
    origin[..., 1] = 0.0
    return se3.from_rotation_translation(R, -(R @ origin[..., None])[..., 0])


def _check_windows(name: str, windows) -> None:
    if not hasattr(windows, "iterate") or not hasattr(windows, "__len__"):
        raise ConfigError(
            f"{name}: expected a MotionWindows (with iterate() and len()), got {type(windows).__name__}"
        )
    if len(windows) == 0:
        raise MotionDataError(f"{name}: no windows")


class _Samples:
    """Training samples: features [S, history * 36], local rotations [S, 22, 3, 3], root [S, 3]."""

    def __init__(self, features: Tensor, local_rotations: Tensor, root: Tensor):
        self.features, self.local_rotations, self.root = features, local_rotations, root

    def __len__(self) -> int:
        return int(self.features.shape[0])


# ---- the shared interface ---------------------------------------------------------------------------------
class Baseline:
    """Common machinery: per-frame inputs (head + hands history), canonicalisation, FK decoding, batching.

    Subclasses implement :meth:`_fit` on canonical samples and :meth:`_predict_canonical` from canonical
    features ``[M, history * 36]`` to local rotations ``[M, 22, 3, 3]`` and root positions ``[M, 3]``.
    """

    name = "baseline"

    def __init__(
        self,
        history: int = 1,
        canonicalize: str = "frame",
        max_train_samples: int | None = 200_000,
        seed: int = 0,
        skeleton: Skeleton | None = None,
        frame: str = "headset",
    ):
        if not (isinstance(history, int) and history >= 1):
            raise ConfigError(f"history: must be a positive integer, got {history!r}")
        if canonicalize not in ("frame", "window"):
            raise ConfigError(f"canonicalize: must be 'frame' or 'window', got {canonicalize!r}")
        if frame not in ("headset", "pelvis"):
            raise ConfigError(f"frame: must be 'headset' or 'pelvis', got {frame!r}")
        if frame == "pelvis" and canonicalize != "frame":
            raise ConfigError("frame='pelvis' canonicalises each frame t: it needs canonicalize='frame'")
        self.history = history
        self.canonicalize = canonicalize
        self.frame = frame
        self.max_train_samples = max_train_samples
        self.seed = seed
        self.skeleton = skeleton or Skeleton.smpl_mean()
        self.fitted = False
        self.metadata: dict = {}  # what the file it was loaded from says about it (load_baseline)
        self.feature_mean: Tensor | None = None
        self.feature_std: Tensor | None = None
        self.options: dict = {
            "history": history,
            "canonicalize": canonicalize,
            "max_train_samples": max_train_samples,
            "seed": seed,
            "frame": frame,
        }

    # -- inputs -------------------------------------------------------------------------------------------
    def _frame_inputs(self, poses: Tensor, frames: Tensor) -> tuple[Tensor, Tensor]:
        """Headset history of ``frames`` of each window, canonicalised.

        poses: [B, L, 22, 4, 4] (window frame); frames: [n] indices into L.
        -> features [B, n, history * 36], C [B, n, 4, 4] (window frame -> sample frame)
        """
        idx = history_indices(poses.shape[1], self.history, poses.device)[frames]  # [n, h]
        hh = poses[:, :, list(HEAD_AND_HANDS)][:, idx]  # [B, n, h, 3, 4, 4]
        if self.canonicalize == "frame" and self.frame == "headset":
            C = headset_frame_transforms(poses[:, frames, HEAD])  # [B, n, 4, 4]
        elif self.canonicalize == "frame":  # the paper's frame: the true pelvis of frame t
            C = canonical_transforms(poses[:, frames], "pelvis", True)
        else:
            C = se3.identity(poses.shape[:1] + frames.shape, dtype=poses.dtype, device=poses.device)
        hh = C[:, :, None, None] @ hh
        return se3.to_features(hh).flatten(-3), C

    def _standardise(self, features: Tensor) -> Tensor:
        return (features - self.feature_mean) / self.feature_std

    def _collect(self, windows, limit: int | None, generator: torch.Generator) -> _Samples:
        """Frames with a complete history in each window, canonicalised, deduplicated by source frame."""
        feats, locs, roots, ids = [], [], [], []
        for batch in windows.iterate(256, shuffle=False):
            poses = batch.global_poses.to(torch.float32)
            L = poses.shape[1]
            if L < self.history:
                raise MotionDataError(f"windows of {L} frames are shorter than history = {self.history}")
            frames = torch.arange(self.history - 1, L, device=poses.device)
            f, C = self._frame_inputs(poses, frames)
            target = C[:, :, None] @ poses[:, frames]  # [B, n, 22, 4, 4]
            feats.append(f.reshape(-1, f.shape[-1]))
            locs.append(
                global_to_local_rotations(se3.rotation(target), self.skeleton).reshape(-1, NUM_JOINTS, 3, 3)
            )
            roots.append(se3.translation(target[..., 0, :, :]).reshape(-1, 3))
            if (
                self.canonicalize == "frame"
                and batch.window_index is not None
                and hasattr(windows, "window_start")
            ):
                w = batch.window_index
                first = windows.sequence_offsets[windows.window_sequence[w]] + windows.window_start[w]
                ids.append((first[:, None] + frames[None]).reshape(-1))
        features, local, root = torch.cat(feats), torch.cat(locs), torch.cat(roots)
        if ids:  # overlapping windows repeat frames; in per-frame canonical form they are identical samples
            frame_ids = torch.cat(ids)
            _, inverse = torch.unique(frame_ids, return_inverse=True)
            first = torch.full((int(inverse.max()) + 1,), len(frame_ids), dtype=torch.int64)
            first.scatter_reduce_(0, inverse, torch.arange(len(frame_ids)), reduce="amin")
            features, local, root = features[first], local[first], root[first]
        if limit is not None and len(features) > limit:
            keep = torch.randperm(len(features), generator=generator)[:limit].sort().values
            features, local, root = features[keep], local[keep], root[keep]
        return _Samples(features, local, root)

    # -- public API -----------------------------------------------------------------------------------------
    def fit(self, train, validation=None):
        """Fit on the training windows (and validation windows for early stopping, where used). Returns self."""
        _check_windows("train", train)
        generator = torch.Generator().manual_seed(self.seed)
        samples = self._collect(train, self.max_train_samples, generator)
        self.feature_mean = samples.features.mean(0)
        std = samples.features.std(0)
        self.feature_std = torch.where(std > 1e-6, std, torch.ones_like(std))  # constant inputs stay 0
        val = None
        if validation is not None and len(validation):
            val = self._collect(validation, self.max_train_samples, generator)
        self._fit(samples, val, generator)
        self.fitted = True
        return self

    @torch.no_grad()
    def predict_batch(self, batch) -> Tensor:
        """All frames of a batch of windows. batch: WindowBatch with L frames -> shape=[B, L, 22, 4, 4]"""
        if not self.fitted:
            raise ConfigError(f"{type(self).__name__}.predict: call fit() first")
        poses = batch.global_poses.to(torch.float32)
        B, L = poses.shape[:2]
        f, C = self._frame_inputs(poses, torch.arange(L, device=poses.device))
        local, root = self._predict_canonical(self._standardise(f.reshape(B * L, -1)), f.reshape(B * L, -1))
        pred = forward_kinematics(local, root, self.skeleton).reshape(B, L, NUM_JOINTS, 4, 4)
        return se3.inverse(C)[:, :, None] @ pred

    def predict(self, windows, batch_size: int = 64) -> Tensor:
        """Every frame of every window. windows: MotionWindows with N windows of L frames -> [N, L, 22, 4, 4]"""
        _check_windows("windows", windows)
        return torch.cat([self.predict_batch(b) for b in windows.iterate(batch_size, shuffle=False)])

    def __repr__(self) -> str:
        return (
            f"{type(self).__name__}(history={self.history}, canonicalize={self.canonicalize!r}, "
            f"frame={self.frame!r})"
        )

    # -- saving and loading -----------------------------------------------------------------------------------
    def state(self) -> dict:
        """A fitted baseline as plain values and tensors (``torch.save``-able, loadable with ``weights_only``).

        ``{"name", "options" (constructor keywords), "rest_joints" [22, 3], "feature_mean", "feature_std",
        "fitted" (what ``_fit`` learnt)}``; :func:`baseline_from_state` rebuilds it.
        """
        if not self.fitted:
            raise ConfigError(f"{type(self).__name__}.state: call fit() first")
        return {
            "name": self.name,
            "options": dict(self.options),
            "rest_joints": self.skeleton.rest_joints.clone(),
            "feature_mean": self.feature_mean.clone(),
            "feature_std": self.feature_std.clone(),
            "fitted": {k: v.clone() if isinstance(v, Tensor) else v for k, v in self._fitted_state().items()},
        }

    def _fitted_state(self) -> dict:
        raise NotImplementedError

    def _load_fitted_state(self, fitted: dict) -> None:
        raise NotImplementedError

    # -- to implement -----------------------------------------------------------------------------------------
    def _fit(self, samples: _Samples, validation: _Samples | None, generator: torch.Generator) -> None:
        raise NotImplementedError

    def _predict_canonical(self, z: Tensor, raw: Tensor) -> tuple[Tensor, Tensor]:
        """z: standardised features [M, D]; raw: unstandardised -> local rotations [M, 22, 3, 3], root [M, 3]"""
        raise NotImplementedError


# ---- mean pose --------------------------------------------------------------------------------------------
class MeanPoseBaseline(Baseline):
    """One pose for every frame: the chordal mean of the training local rotations, decoded by FK.

    With ``canonicalize="frame"`` the pose is placed in each frame's headset frame (so it faces where the head
    faces); with ``align_head=True`` (default) it is then translated so that its head coincides with the
    observed head (otherwise the root is at the mean training root position). Uses head (and, for the
    heading, nothing else) of frame t only.
    """

    name = "mean"

    def __init__(self, canonicalize: str = "frame", align_head: bool = True, **kwargs):
        super().__init__(history=1, canonicalize=canonicalize, **kwargs)
        self.align_head = align_head
        self.options.update(align_head=align_head)
        del self.options["history"]

    def _fitted_state(self) -> dict:
        return {"mean_local": self.mean_local, "mean_root": self.mean_root}

    def _load_fitted_state(self, fitted: dict) -> None:
        self.mean_local, self.mean_root = fitted["mean_local"], fitted["mean_root"]

    def _fit(self, samples, validation, generator) -> None:
        self.mean_local = chordal_mean(samples.local_rotations.double(), 0).float()
        self.mean_root = samples.root.mean(0)

    def _predict_canonical(self, z, raw):
        M = z.shape[0]
        local = self.mean_local.expand(M, NUM_JOINTS, 3, 3)
        root = self.mean_root.expand(M, 3).clone()
        if self.align_head:
            head = forward_kinematics(self.mean_local, self.mean_root, self.skeleton)[HEAD, :3, 3]
            root = root + (
                raw[:, :3] - head
            )  # raw[:, :3]: the observed head position (features start with it)
        return local, root


# ---- k nearest neighbours ---------------------------------------------------------------------------------
class NearestNeighbourBaseline(Baseline):
    """k-NN regression in the standardised head + hands features (12 numbers per joint and frame).

    The k nearest training frames (Euclidean distance, torch.cdist in chunks) are averaged: local rotations by
    their chordal mean, root positions by their mean; decoded by FK.
    """

    name = "knn"

    def __init__(self, k: int = 8, history: int = 1, query_chunk: int = 256, **kwargs):
        super().__init__(history=history, **kwargs)
        if not (isinstance(k, int) and k >= 1):
            raise ConfigError(f"k: must be a positive integer, got {k!r}")
        self.k, self.query_chunk = k, query_chunk
        self.options.update(k=k, query_chunk=query_chunk)

    def _fitted_state(self) -> dict:
        return {"database": self.database, "local_rotations": self.local_rotations, "root": self.root}

    def _load_fitted_state(self, fitted: dict) -> None:
        self.database, self.local_rotations, self.root = (
            fitted["database"],
            fitted["local_rotations"],
            fitted["root"],
        )

    def _fit(self, samples, validation, generator) -> None:
        if len(samples) < self.k:
            raise MotionDataError(f"k-NN: {len(samples)} training frames for k = {self.k}")
        self.database = self._standardise(samples.features)
        self.local_rotations, self.root = samples.local_rotations, samples.root

    def neighbours(self, z: Tensor) -> tuple[Tensor, Tensor]:
        """Distances and indices of the k nearest training frames. z: [M, D] standardised -> [M, k], [M, k]"""
        dists, idxs = [], []
        for begin in range(0, z.shape[0], self.query_chunk):
            d = torch.cdist(z[begin : begin + self.query_chunk], self.database)
            top = d.topk(self.k, dim=1, largest=False)
            dists.append(top.values)
            idxs.append(top.indices)
        return torch.cat(dists), torch.cat(idxs)

    def _predict_canonical(self, z, raw):
        _, idx = self.neighbours(z)
        local = chordal_mean(self.local_rotations[idx].double(), dim=1).float()
        return local, self.root[idx].mean(1)


# ---- MLP regressor ----------------------------------------------------------------------------------------
class _MLP(nn.Module):
    def __init__(self, inputs: int, width: int, depth: int, outputs: int):
        super().__init__()
        layers: list[nn.Module] = []
        for i in range(depth):
            layers += [nn.Linear(inputs if i == 0 else width, width), nn.ELU()]
        self.body = nn.Sequential(*layers)
        self.head = nn.Linear(width, outputs)

    def forward(self, x: Tensor) -> Tensor:
        return self.head(self.body(x))


def _init_linear(module: nn.Module, generator: torch.Generator) -> None:
    """PyTorch's default Linear initialisation, drawn from ``generator`` (no global RNG)."""
    for m in module.modules():
        if isinstance(m, nn.Linear):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=generator)
            bound = 1.0 / math.sqrt(m.weight.shape[1])
            nn.init.uniform_(m.bias, -bound, bound, generator=generator)


class MLPRegressorBaseline(Baseline):
    """A deterministic MLP from the head + hands history to 22 x 6D local rotations and the root position.

    Trained with ``loss="se3"``: the mean over joints of the paper's squared SE(3) distance between the FK
    poses and the truth (Eqs. 4-5, sigma = 0.02 m, 0.1 rad), or ``loss="mse"``: squared position error (cm^2)
    plus the squared chordal distance of the global rotations. Adam, minibatches drawn from
    ``torch.Generator(seed)``, early stopping on the validation loss (best weights kept). The output layer
    starts at the mean pose (its bias), so training starts from the mean-pose baseline.
    """

    name = "mlp"

    def __init__(
        self,
        history: int = 1,
        width: int = 512,
        depth: int = 3,
        loss: str = "se3",
        learning_rate: float = 1e-3,
        batch_size: int = 256,
        max_epochs: int = 60,
        patience: int = 6,
        **kwargs,
    ):
        super().__init__(history=history, **kwargs)
        if loss not in ("se3", "mse"):
            raise ConfigError(f"loss: must be 'se3' or 'mse', got {loss!r}")
        self.width, self.depth, self.loss = width, depth, loss
        self.learning_rate, self.batch_size = learning_rate, batch_size
        self.max_epochs, self.patience = max_epochs, patience
        self.history_log: list[dict[str, float]] = []
        self.options.update(
            width=width,
            depth=depth,
            loss=loss,
            learning_rate=learning_rate,
            batch_size=batch_size,
            max_epochs=max_epochs,
            patience=patience,
        )

    def _fitted_state(self) -> dict:
        return {"network": dict(self.network.state_dict()), "inputs": int(self.network.body[0].in_features)}

    def _load_fitted_state(self, fitted: dict) -> None:
        self.network = _MLP(fitted["inputs"], self.width, self.depth, 6 * NUM_JOINTS + 3)
        try:
            self.network.load_state_dict(fitted["network"], strict=True)
        except RuntimeError as exc:
            raise ConfigError(f"MLP baseline state does not fit its options: {exc}") from None
        self.network.eval()

    def _decode(self, out: Tensor) -> tuple[Tensor, Tensor]:
        local = so3.rotation_6d_to_matrix(out[:, : 6 * NUM_JOINTS].reshape(-1, NUM_JOINTS, 6))
        return local, out[:, 6 * NUM_JOINTS :]

    def _loss(self, out: Tensor, local: Tensor, root: Tensor) -> Tensor:
        p_local, p_root = self._decode(out)
        pred = forward_kinematics(p_local, p_root, self.skeleton)
        true = forward_kinematics(local, root, self.skeleton)
        if self.loss == "se3":
            return se3_left_invariant_squared_distance(pred, true).mean()
        d_pos = (se3.translation(pred) - se3.translation(true)).mul(100).square().sum(-1)
        d_rot = (se3.rotation(pred) - se3.rotation(true)).square().sum((-1, -2))
        return (d_pos + d_rot).mean()

    def _batches(self, n: int, generator: torch.Generator) -> Iterator[Tensor]:
        order = torch.randperm(n, generator=generator)
        for begin in range(0, n, self.batch_size):
            yield order[begin : begin + self.batch_size]

    def _fit(self, samples, validation, generator) -> None:
        x = self._standardise(samples.features)
        self.network = _MLP(x.shape[1], self.width, self.depth, 6 * NUM_JOINTS + 3)
        _init_linear(self.network, generator)
        with torch.no_grad():  # start at the mean pose
            mean_local = chordal_mean(samples.local_rotations.double(), 0).float()
            self.network.head.weight.mul_(0.01)
            self.network.head.bias.copy_(
                torch.cat([so3.matrix_to_rotation_6d(mean_local).reshape(-1), samples.root.mean(0)])
            )
        optimiser = torch.optim.Adam(self.network.parameters(), lr=self.learning_rate)
        x_val = None if validation is None else self._standardise(validation.features)
        best, best_state, bad_epochs = math.inf, None, 0
        self.history_log = []
        for epoch in range(self.max_epochs):
            self.network.train()
            total, count = 0.0, 0
            for idx in self._batches(len(x), generator):
                loss = self._loss(self.network(x[idx]), samples.local_rotations[idx], samples.root[idx])
                optimiser.zero_grad()
                loss.backward()
                optimiser.step()
                total, count = total + float(loss.detach()) * len(idx), count + len(idx)
            record = {"epoch": float(epoch), "train_loss": total / count}
            if x_val is not None:
                record["validation_loss"] = self._evaluate(x_val, validation)
            self.history_log.append(record)
            score = record.get("validation_loss", record["train_loss"])
            if not math.isfinite(best) or score < best - 1e-6 * abs(best):
                best, best_state, bad_epochs = score, copy.deepcopy(self.network.state_dict()), 0
            else:
                bad_epochs += 1
                if bad_epochs >= self.patience:
                    break
        if best_state is not None:
            self.network.load_state_dict(best_state)
        self.network.eval()

    @torch.no_grad()
    def _evaluate(self, x: Tensor, samples: _Samples) -> float:
        self.network.eval()
        total = 0.0
        for begin in range(0, len(x), 2048):
            s = slice(begin, begin + 2048)
            total += float(self._loss(self.network(x[s]), samples.local_rotations[s], samples.root[s])) * len(
                x[s]
            )
        return total / len(x)

    def _predict_canonical(self, z, raw):
        return self._decode(self.network(z))


BASELINES: dict[str, type[Baseline]] = {
    "mean": MeanPoseBaseline,
    "knn": NearestNeighbourBaseline,
    "mlp": MLPRegressorBaseline,
}


def baseline_from_state(state: dict) -> Baseline:
    """The fitted baseline that :meth:`Baseline.state` saved. Raises ConfigError on a malformed state."""
    if not isinstance(state, dict) or not {"name", "options", "fitted"} <= set(state):
        raise ConfigError("baseline state: expected a dict with 'name', 'options' and 'fitted'")
    baseline = build_baseline(
        state["name"], skeleton=Skeleton(state["rest_joints"].double()), **state["options"]
    )
    try:
        baseline.feature_mean, baseline.feature_std = state["feature_mean"], state["feature_std"]
        baseline._load_fitted_state(state["fitted"])
    except KeyError as exc:
        raise ConfigError(f"baseline state of {state['name']!r}: missing entry {exc}") from None
    baseline.fitted = True
    return baseline


def build_baseline(name: str, **kwargs) -> Baseline:
    """A baseline by name (``"mean"``, ``"knn"``, ``"mlp"``) with its keyword arguments."""
    try:
        cls = BASELINES[name]
    except KeyError:
        raise ConfigError(
            f"baseline: unknown baseline {name!r}; choose one of {', '.join(BASELINES)}"
        ) from None
    return cls(**kwargs)


# ---- the baseline file --------------------------------------------------------------------------------------
BASELINE_FORMAT = "hmdlib-baseline-v1"
"""The ``format`` entry of a baseline file: ``{"format", "state" (Baseline.state()), "metadata",
"hmdlib_version"}``, a ``torch.save`` dict of plain values and tensors (``weights_only`` loadable)."""


def save_baseline(baseline: Baseline, path: str | Path, metadata: dict | None = None) -> Path:
    """Write a fitted baseline to ``path`` atomically (:func:`hmdlib.checkpoint_io.save_checkpoint`).

    metadata: JSON-like values stored beside it (e.g. the training data's manifest hash and sources); merged
    over ``baseline.metadata``. Raises ConfigError when the baseline is not fitted.
    """
    payload = {
        "format": BASELINE_FORMAT,
        "state": baseline.state(),
        "metadata": {**baseline.metadata, **(metadata or {})},
        "hmdlib_version": hmdlib.__version__,
    }
    return save_checkpoint(path, payload)


def load_baseline(path: str | Path) -> Baseline:
    """The fitted baseline that :func:`save_baseline` wrote, its ``metadata`` attribute set from the file.

    Loaded with ``torch.load(weights_only=True)`` (no code is run from the file). Raises CheckpointError
    naming the file when it is missing, unreadable (truncated, corrupt, not a torch file), of another format
    (e.g. a model checkpoint), or holds a state that does not rebuild a baseline.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"baseline file {path} does not exist")
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # corrupt, truncated, not a torch file, or objects weights_only refuses
        raise CheckpointError(f"baseline file {path} cannot be read ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != BASELINE_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise CheckpointError(
            f"baseline file {path} is not an hmdlib baseline (format {found!r}, expected {BASELINE_FORMAT!r})"
        )
    try:
        baseline = baseline_from_state(payload.get("state"))
    except (ConfigError, KeyError, TypeError, ValueError, AttributeError, RuntimeError) as exc:
        raise CheckpointError(f"baseline file {path} holds an invalid baseline state: {exc}") from None
    baseline.metadata = dict(payload.get("metadata") or {})
    return baseline
