"""Scoring samples of bodies against the true alternatives a headset cannot tell apart.

For a frame with two true alternatives ``A_0`` (the truth) and ``A_1`` (the other acting leg, see
:func:`hmdlib.data.synthetic_truth.headset_alternatives`) and S sampled bodies ``x_s``, with the legs'
distance ``d(x, A) = mean_{j in legs} ||p_j(x) - p_j(A)||``:

* ``share`` [M, 2]: the fraction of samples nearer to each alternative (a kick's truth: 1/2 each);
* ``minority_share`` [M]: the smaller of the two: 0 for a sampler that sees only one leg, 1/2 at best;
* ``covers`` [M, 2]: whether some sample lies within ``radius`` of each alternative;
* ``spread`` [M]: the samples' legs spread, the RMS over leg joints of the distance to their mean, beside
  ``true_spread`` [M]: the same of the two-point truth (each alternative with weight 1/2), which is half the
  RMS distance between the two.

Means over frames are returned as floats with the per-frame arrays.

:func:`ankle_gap`, the left minus the right ankle height, is the kick's interpretable quantity: the world's two
kicking bodies have gaps of about +-30 cm, one body with both feet down a gap near 0. Its sign alone is not a
choice of leg: a pose distribution centred on an even stance has either ankle a little higher half the time.
"""

from __future__ import annotations

import torch

from hmdlib.skeleton import LEGS
from hmdlib.skeleton.smpl22 import LEFT_ANKLE, RIGHT_ANKLE

__all__ = ["ankle_gap", "score_alternatives"]


def ankle_gap(poses: torch.Tensor) -> torch.Tensor:
    """Left minus right ankle height (m; the skeleton's y axis is up).

    poses: shape=[..., 22, 4, 4] global poses (or joint positions [..., 22, 3]). Returns shape=[...].
    """
    if poses.dim() < 2 or not (poses.shape[-3:] == (22, 4, 4) or poses.shape[-2:] == (22, 3)):
        raise ValueError(
            f"poses [..., 22, 4, 4] or positions [..., 22, 3] expected, got {tuple(poses.shape)}"
        )
    y = poses[..., 1, 3] if poses.shape[-2:] == (4, 4) else poses[..., 1]  # [..., 22]
    return y[..., LEFT_ANKLE] - y[..., RIGHT_ANKLE]


def _legs(x: torch.Tensor) -> torch.Tensor:
    return x[..., LEGS, :3, 3] if x.shape[-2:] == (4, 4) else x[..., LEGS, :]


def score_alternatives(samples: torch.Tensor, alternatives: torch.Tensor, radius: float = 0.05) -> dict:
    """Score samples against two alternatives per frame.

    samples: shape=[S, M, 22, 4, 4] (or joint positions [S, M, 22, 3]), in the frame of the alternatives;
    alternatives: shape=[M, 2, 22, 4, 4] (or [M, 2, 22, 3]); radius: metres.
    Returns ``{"share", "minority_share", "covers", "spread", "true_spread"}`` per frame and their means
    ``"mean_minority_share"``, ``"both_covered"`` (fraction of frames with both alternatives covered),
    ``"mean_spread"``, ``"mean_true_spread"``.
    """
    if samples.dim() < 4 or alternatives.dim() < 4 or alternatives.shape[1] != 2:
        raise ValueError(
            f"samples [S, M, 22, ...] and alternatives [M, 2, 22, ...] expected, got {tuple(samples.shape)}, "
            f"{tuple(alternatives.shape)}"
        )
    x = _legs(samples).double()  # [S, M, J, 3]
    a = _legs(alternatives).double()  # [M, 2, J, 3]
    if x.shape[1] != a.shape[0]:
        raise ValueError(f"samples cover {x.shape[1]} frames, alternatives {a.shape[0]}")
    d = (x[:, :, None] - a[None]).norm(dim=-1).mean(-1)  # [S, M, 2]
    nearer_first = (d[..., 0] <= d[..., 1]).double()
    share = torch.stack([nearer_first.mean(0), 1 - nearer_first.mean(0)], -1)  # [M, 2]
    covers = (d <= radius).any(0)  # [M, 2]
    spread = (x - x.mean(0)).square().sum(-1).mean(-1).mean(0).sqrt()  # [M]
    true_spread = 0.5 * (a[:, 0] - a[:, 1]).square().sum(-1).mean(-1).sqrt()  # [M]
    minority = share.min(-1).values
    return {
        "share": share,
        "minority_share": minority,
        "covers": covers,
        "spread": spread,
        "true_spread": true_spread,
        "mean_minority_share": float(minority.mean()),
        "both_covered": float(covers.all(-1).double().mean()),
        "mean_spread": float(spread.mean()),
        "mean_true_spread": float(true_spread.mean()),
    }
