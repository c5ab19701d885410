"""The decoder ``z -> x = G(Omega(z))`` shared by the five models (Section 5.2).

    z (d) -> Linear(d, 256) -> n residual blocks -> Linear(256, 132 [+ 3])
          -> 22 x 6D -> Gram-Schmidt -> 22 local rotations Omega_j  (+ root translation)
          -> forward kinematics -> global SE(3) poses of the 22 joints

Two choices of ours, stated in docs/models.md:

* The 6D outputs are offsets from the identity's 6D code ``[1, 0, 0, 0, 1, 0]``, so an untrained decoder
  starts near the rest pose instead of at random rotations.
* With ``predict_root_translation=True`` (the default) the decoder has 3 more outputs, the root (pelvis)
  position in the window's canonical frame. The paper's 132 outputs suffice only when the pelvis sits at
  a fixed point of that frame; in the headset frame, or for the earlier frames of a window expressed in
  the last frame's pelvis frame, it does not. With ``False`` the root sits at the skeleton's rest pelvis.
"""

from __future__ import annotations

from typing import NamedTuple

import torch
from torch import nn

from hmdlib.geometry import so3
from hmdlib.models.blocks import ResidualBlock, activation_module
from hmdlib.skeleton import NUM_JOINTS, Skeleton
from hmdlib.skeleton.kinematics import LevelKinematics

Tensor = torch.Tensor

__all__ = ["DecodedPose", "PoseDecoder"]


class DecodedPose(NamedTuple):
    """Decoder output. global_poses: [..., 22, 4, 4]; local_rotations: [..., 22, 3, 3]; root_position: [..., 3]"""

    global_poses: Tensor
    local_rotations: Tensor
    root_position: Tensor


class PoseDecoder(nn.Module):
    """``p(x | z)``'s mean: latent code -> global SE(3) poses of the SMPL-22 joints.

    latent_dim d, num_blocks n, hidden_dim (256 in the paper); see the module docstring for the rest.
    """

    def __init__(
        self,
        latent_dim: int,
        num_blocks: int,
        hidden_dim: int = 256,
        activation: str = "elu",
        normalization: str = "layer",
        predict_root_translation: bool = True,
        skeleton: Skeleton | None = None,
    ):
        super().__init__()
        self.latent_dim = latent_dim
        self.predict_root_translation = predict_root_translation
        self.skeleton = skeleton or Skeleton.smpl_mean()
        self.input = nn.Linear(latent_dim, hidden_dim)
        self.blocks = nn.Sequential(
            *[ResidualBlock(hidden_dim, activation, normalization) for _ in range(num_blocks)]
        )
        self.act = activation_module(activation)
        self.num_outputs = 6 * NUM_JOINTS + (3 if predict_root_translation else 0)
        self.output = nn.Linear(hidden_dim, self.num_outputs)
        identity_6d = torch.tensor([1.0, 0.0, 0.0, 0.0, 1.0, 0.0]).repeat(NUM_JOINTS)
        self.register_buffer("identity_6d", identity_6d, persistent=False)
        rest_root = self.skeleton.offsets[0].to(torch.float32)
        self.register_buffer("rest_root", rest_root, persistent=False)
        self.kinematics = LevelKinematics(self.skeleton)  # non-persistent buffers only: same state_dict

    def rigid_transforms(self, z: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """The decoder without the homogeneous row: what the likelihood needs, with less memory traffic.

        z: [..., d] -> (global ``[R | t]`` blocks [..., 22, 3, 4], local rotations [..., 22, 3, 3],
        root position [..., 3]).
        """
        if z.shape[-1] != self.latent_dim:
            raise ValueError(f"decoder expects z of shape [..., {self.latent_dim}], got {tuple(z.shape)}")
        out = self.output(self.act(self.blocks(self.input(z))))
        rot6d = (out[..., : 6 * NUM_JOINTS] + self.identity_6d).unflatten(-1, (NUM_JOINTS, 6))
        local = so3.rotation_6d_to_matrix(rot6d)
        if self.predict_root_translation:
            root = out[..., 6 * NUM_JOINTS :]
        else:
            root = self.rest_root.expand(*z.shape[:-1], 3)
        return self.kinematics(local, root), local, root

    def forward(self, z: Tensor) -> DecodedPose:
        """z: [..., d] -> :class:`DecodedPose` with global poses [..., 22, 4, 4]."""
        blocks, local, root = self.rigid_transforms(z)
        return DecodedPose(self.kinematics.append_bottom_row(blocks), local, root)
