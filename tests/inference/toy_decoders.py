"""Stand-in decoders for the inference tests: closed-form maps z -> 22 global SE(3) poses."""

from __future__ import annotations

import torch

from hmdlib.geometry import so3
from hmdlib.skeleton import Skeleton, forward_kinematics


class LinearAxisAngleDecoder:
    """``z -> FK(exp(z A_j) for each joint, rest pelvis + z B)``: smooth, and the head/hands pin down z.

    Counts its calls and the batch sizes it saw, to check that the posterior decodes once per evaluation.
    """

    def __init__(self, latent_dim: int, scale: float = 0.3, seed: int = 0, dtype=torch.float64):
        g = torch.Generator().manual_seed(seed)
        self.latent_dim = latent_dim
        self.A = scale * torch.randn(latent_dim, 22 * 3, generator=g, dtype=dtype)
        self.B = 0.2 * torch.randn(latent_dim, 3, generator=g, dtype=dtype)
        self.skeleton = Skeleton.smpl_mean()
        self.pelvis = self.skeleton.offsets[0].to(dtype)
        self.calls: list[int] = []

    def __call__(self, z: torch.Tensor) -> torch.Tensor:
        self.calls.append(z.shape[0])
        z = z.to(self.A.dtype)
        local = so3.exp((z @ self.A).reshape(*z.shape[:-1], 22, 3))
        return forward_kinematics(local, self.pelvis + z @ self.B, self.skeleton)
