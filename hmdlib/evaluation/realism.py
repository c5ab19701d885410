"""How real does motion look? Statistics to compare a motion source (e.g. the synthetic world) with mocap.

All functions take world joint positions ``[T, 22, 3]`` (metres, Y up, SMPL-22 order) and/or local
rotations ``[T, 22, 3, 3]``, at a frame rate ``fps``:

* :func:`joint_speeds` and :func:`joint_angles` / :func:`hinge_angles`: per-joint distributions to plot
  side by side;
* :func:`foot_skating`: horizontal speed of a foot joint while it is in contact with the floor (height
  below ``height_threshold`` and small vertical speed), the usual skating measure (e.g. Zhang et al.
  2018's foot-contact heuristic);
* :func:`two_sample_accuracy`: a classifier two-sample test (Lopez-Paz & Oquab, ICLR 2017): the
  cross-validated accuracy of an L2-regularised logistic regression telling real from generated windows
  of per-window features (:func:`window_features`); 0.5 means indistinguishable to that classifier.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch

from hmdlib.errors import MotionDataError
from hmdlib.skeleton import PARENTS

__all__ = [
    "FOOT_JOINTS",
    "HINGES",
    "floor_height",
    "joint_speeds",
    "joint_angles",
    "hinge_angles",
    "foot_skating",
    "WINDOW_FEATURE_GROUPS",
    "DEFAULT_WINDOW_FEATURE_GROUPS",
    "window_feature_names",
    "window_features",
    "two_sample_accuracy",
]

FOOT_JOINTS = (7, 8, 10, 11)
"""Ankles and feet (toes), the joints that touch the floor."""

HINGES: dict[str, tuple[int, int, int]] = {
    "left_knee": (1, 4, 7),
    "right_knee": (2, 5, 8),
    "left_elbow": (16, 18, 20),
    "right_elbow": (17, 19, 21),
    "left_hip": (3, 1, 4),
    "right_hip": (3, 2, 5),
}
"""Flexion angles from positions (0 = straight limb): the angle between the proximal bone (a -> b) and the
distal bone (b -> c). For the hips the proximal direction is the trunk axis pointing down (spine1 ->
pelvis), so 0 = thigh along the trunk."""


def _positions(x, what: str = "positions") -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    if x.ndim != 3 or x.shape[1:] != (len(PARENTS), 3):
        raise MotionDataError(f"{what} must have shape [T, 22, 3], got {x.shape}")
    return x


def floor_height(positions, quantile: float = 0.01) -> float:
    """Floor estimate: the ``quantile`` of the foot joints' heights over the sequence (metres)."""
    x = _positions(positions)
    return float(np.quantile(x[:, list(FOOT_JOINTS), 1], quantile))


def joint_speeds(positions, fps: float) -> np.ndarray:
    """Speed of every joint by finite differences, shape [T-1, 22], m/s."""
    x = _positions(positions)
    return np.linalg.norm(np.diff(x, axis=0), axis=-1) * fps


def joint_angles(local_rotations) -> np.ndarray:
    """Geodesic angle of each local rotation (from the T-pose rest), shape [T, 22], radians."""
    R = torch.as_tensor(np.asarray(local_rotations), dtype=torch.float64)
    if R.ndim != 4 or R.shape[1:] != (len(PARENTS), 3, 3):
        raise MotionDataError(f"local_rotations must have shape [T, 22, 3, 3], got {tuple(R.shape)}")
    cos = ((R.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1)
    return torch.arccos(cos).numpy()


def hinge_angles(positions) -> dict[str, np.ndarray]:
    """Flexion of knees, elbows and hips from positions (see :data:`HINGES`), each shape [T], radians."""
    x = _positions(positions)
    out = {}
    for name, (a, b, c) in HINGES.items():
        if name.endswith("hip"):
            u = x[:, 0] - x[:, a]  # trunk axis pointing down (spine1 -> pelvis)
        else:
            u = x[:, b] - x[:, a]
        v = x[:, c] - x[:, b]
        cos = (u * v).sum(-1) / np.maximum(np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1), 1e-9)
        out[name] = np.arccos(np.clip(cos, -1, 1))
    return out


def foot_skating(
    positions,
    fps: float,
    height_threshold: float = 0.025,
    vertical_speed_threshold: float = 0.1,
    floor: float | None = None,
    joints: Sequence[int] = (10, 11),
) -> dict[str, float]:
    """Horizontal speed of feet in contact, pooled over ``joints`` (default: the two foot joints).

    A joint is in contact at frame t when its height above ``floor`` (default :func:`floor_height`) is
    below ``height_threshold`` (m) and its vertical speed below ``vertical_speed_threshold`` (m/s).
    -> {"contact_fraction", "mean_speed", "median_speed", "p95_speed" (m/s), "mean_penetration" (m, of
    frames below the floor), "contact_frames"}
    """
    x = _positions(positions)
    floor = floor_height(x) if floor is None else float(floor)
    j = list(joints)
    h = 0.5 * (x[1:, j, 1] + x[:-1, j, 1]) - floor
    v = np.diff(x[:, j], axis=0) * fps
    contact = (h < height_threshold) & (np.abs(v[..., 1]) < vertical_speed_threshold)
    hs = np.linalg.norm(v[..., [0, 2]], axis=-1)[contact]
    below = x[:, j, 1] - floor
    return {
        "contact_fraction": float(contact.mean()),
        "mean_speed": float(hs.mean()) if hs.size else float("nan"),
        "median_speed": float(np.median(hs)) if hs.size else float("nan"),
        "p95_speed": float(np.quantile(hs, 0.95)) if hs.size else float("nan"),
        "mean_penetration": float(np.clip(-below, 0, None).mean()),
        "contact_frames": int(contact.sum()),
    }


def _heading_frame(x: np.ndarray) -> np.ndarray:
    """Positions relative to the window's first pelvis, yaw removed by the hip line. [L, 22, 3]"""
    across = x[0, 1] - x[0, 2]  # right hip -> left hip = the body's +X
    yaw = np.arctan2(-across[2], across[0])  # Ry(yaw) takes +X onto `across`
    c, s = np.cos(yaw), np.sin(yaw)
    R = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # p @ Ry(yaw) == (Ry(yaw)^T p^T)^T: undo the yaw
    rel = x - x[0, 0] * np.array([1.0, 0.0, 1.0])
    return rel @ R


WINDOW_FEATURE_GROUPS: tuple[str, ...] = (
    "pose_mean",
    "pose_std",
    "joint_speed",
    "hinge",
    "pelvis_speed",
    "acceleration",
)
"""Feature groups of :func:`window_features`, in column order:

* ``pose_mean`` (66): mean joint position in the window's heading frame (heights absolute, horizontal
  relative to the pelvis): posture, pelvis height;
* ``pose_std`` (66): standard deviation of the same: movement amplitude, idle variability;
* ``joint_speed`` (66): per-joint speed mean, std and 90th percentile;
* ``hinge`` (18): knee, elbow and hip flexion mean, std and range;
* ``pelvis_speed`` (2): mean and std of the horizontal pelvis speed;
* ``acceleration`` (44): per-joint mean and 90th percentile of the acceleration magnitude (second
  differences): high-frequency content such as marker noise and tremor.
"""

DEFAULT_WINDOW_FEATURE_GROUPS: tuple[str, ...] = WINDOW_FEATURE_GROUPS[:5]
"""The groups :func:`window_features` uses by default (the 218 features of the original measurement)."""


def window_feature_names(groups: Sequence[str] = DEFAULT_WINDOW_FEATURE_GROUPS) -> list[str]:
    """Names of :func:`window_features`' columns for ``groups``, ``"group/statistic/joint[/axis]"``."""
    from hmdlib.skeleton import JOINT_NAMES

    _check_groups(groups)
    out: list[str] = []
    for g in WINDOW_FEATURE_GROUPS:
        if g not in groups:
            continue
        if g in ("pose_mean", "pose_std"):
            out += [f"{g}/{j}/{a}" for j in JOINT_NAMES for a in "xyz"]
        elif g == "joint_speed":
            out += [f"{g}/{st}/{j}" for st in ("mean", "std", "p90") for j in JOINT_NAMES]
        elif g == "hinge":
            out += [f"{g}/{st}/{h}" for st in ("mean", "std", "range") for h in HINGES]
        elif g == "pelvis_speed":
            out += [f"{g}/mean", f"{g}/std"]
        else:
            out += [f"{g}/{st}/{j}" for st in ("mean", "p90") for j in JOINT_NAMES]
    return out


def _check_groups(groups: Sequence[str]) -> None:
    bad = [g for g in groups if g not in WINDOW_FEATURE_GROUPS]
    if bad or not groups:
        raise MotionDataError(f"groups: unknown or empty {bad or groups}; known: {WINDOW_FEATURE_GROUPS}")


def window_features(
    positions,
    fps: float,
    window: int = 32,
    stride: int = 16,
    groups: Sequence[str] = DEFAULT_WINDOW_FEATURE_GROUPS,
) -> np.ndarray:
    """Per-window summary features for :func:`two_sample_accuracy`, shape [N, F].

    For each window of ``window`` frames, the :data:`WINDOW_FEATURE_GROUPS` named in ``groups`` (columns in
    the order of :data:`WINDOW_FEATURE_GROUPS`, names from :func:`window_feature_names`): joint heights and
    pelvis-relative horizontal positions in the window's heading frame (mean, std), joint speeds (mean,
    std, 90th percentile), hinge angles (mean, std, range), the pelvis's horizontal speed and, if asked,
    acceleration magnitudes. Invariant to where the motion happens and which way it faces.
    """
    x = _positions(positions)
    _check_groups(groups)
    T = x.shape[0]
    if T < window:
        return np.zeros((0, len(window_feature_names(groups))))
    feats = []
    for s in range(0, T - window + 1, stride):
        w = _heading_frame(x[s : s + window])
        parts = []
        if "pose_mean" in groups or "pose_std" in groups:
            rel = w - w[:, :1] * np.array([1.0, 0.0, 1.0])
            if "pose_mean" in groups:
                parts.append(rel.mean(0).ravel())
            if "pose_std" in groups:
                parts.append(rel.std(0).ravel())
        if "joint_speed" in groups:
            sp = np.linalg.norm(np.diff(w, axis=0), axis=-1) * fps
            parts += [sp.mean(0), sp.std(0), np.quantile(sp, 0.9, axis=0)]
        if "hinge" in groups:
            ha = np.stack(list(hinge_angles(w).values()), 1)
            parts += [ha.mean(0), ha.std(0), np.ptp(ha, axis=0)]
        if "pelvis_speed" in groups:
            pel = np.linalg.norm(np.diff(w[:, 0, [0, 2]], axis=0), axis=-1) * fps
            parts.append([pel.mean(), pel.std()])
        if "acceleration" in groups:
            acc = np.linalg.norm(np.diff(w, 2, axis=0), axis=-1) * fps**2
            parts += [acc.mean(0), np.quantile(acc, 0.9, axis=0)]
        feats.append(np.concatenate(parts))
    return np.asarray(feats)


def two_sample_accuracy(
    features_a: np.ndarray,
    features_b: np.ndarray,
    folds: int = 5,
    l2: float = 1e-2,
    seed: int = 0,
    groups_a: np.ndarray | None = None,
    groups_b: np.ndarray | None = None,
) -> dict[str, float]:
    """Cross-validated accuracy of logistic regression separating two samples of feature vectors.

    features_a: [Na, F], features_b: [Nb, F]. The larger sample is subsampled to the smaller (balanced,
    so chance is 0.5). ``groups_*`` (e.g. the sequence index of each window) keep all windows of a group in
    the same fold, so overlapping windows of one clip never sit on both sides of a split.
    Features are standardised on each training fold. Optimiser: L-BFGS on the mean logistic loss plus
    ``l2 * |w|^2``.
    -> {"accuracy", "accuracy_std" (over folds), "n_per_class"}
    """
    A, B = np.asarray(features_a, np.float64), np.asarray(features_b, np.float64)
    if A.ndim != 2 or B.ndim != 2 or A.shape[1] != B.shape[1]:
        raise MotionDataError(f"features must be [N, F] with the same F, got {A.shape} and {B.shape}")
    rng = np.random.default_rng(seed)
    n = min(len(A), len(B))
    if n < folds:
        raise MotionDataError(f"need at least {folds} samples per class, got {n}")
    ga = np.arange(len(A)) if groups_a is None else np.asarray(groups_a)
    gb = np.arange(len(B)) if groups_b is None else np.asarray(groups_b)
    ia, ib = rng.permutation(len(A))[:n], rng.permutation(len(B))[:n]
    X = np.concatenate([A[ia], B[ib]])
    y = np.r_[np.zeros(n), np.ones(n)]
    g = np.r_[ga[ia].astype(str), np.char.add("b", gb[ib].astype(str))]
    ug = rng.permutation(np.unique(g))
    fold_of = {k: i % folds for i, k in enumerate(ug)}
    fold = np.array([fold_of[k] for k in g])
    accs = []
    for k in range(folds):
        tr, te = fold != k, fold == k
        if te.sum() == 0 or len(np.unique(y[tr])) < 2:
            continue
        mu, sd = X[tr].mean(0), X[tr].std(0) + 1e-8
        Xtr = torch.as_tensor((X[tr] - mu) / sd)
        Xte = torch.as_tensor((X[te] - mu) / sd)
        ytr = torch.as_tensor(y[tr])
        w = torch.zeros(X.shape[1] + 1, dtype=torch.float64, requires_grad=True)
        opt = torch.optim.LBFGS([w], max_iter=200, line_search_fn="strong_wolfe")

        def closure(Xtr=Xtr, ytr=ytr, w=w, opt=opt):
            opt.zero_grad()
            logits = Xtr @ w[:-1] + w[-1]
            loss = (
                torch.nn.functional.binary_cross_entropy_with_logits(logits, ytr) + l2 * (w[:-1] ** 2).sum()
            )
            loss.backward()
            return loss

        opt.step(closure)
        with torch.no_grad():
            pred = (Xte @ w[:-1] + w[-1]) > 0
        accs.append(float((pred.numpy() == (y[te] > 0.5)).mean()))
    return {"accuracy": float(np.mean(accs)), "accuracy_std": float(np.std(accs)), "n_per_class": int(n)}
