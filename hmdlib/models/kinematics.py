"""Forward kinematics for the decoder, batched by tree depth on 3x4 affine blocks.

The same map as :func:`hmdlib.skeleton.forward_kinematics` (its test oracle),
``T_j = T_parent(j) [[Omega_j, o_j], [0, 1]]``, organised for the decoder's two regimes:

* training (thousands of frames): one product per depth level instead of one per joint, and the joints
  of a level are cut from one tensor with ``split`` (whose backward is one ``cat``) rather than indexed
  one by one (each index's backward writes a full-size zero gradient);
* streaming (batch 1): the cost is per operator, and the whole tree is about 15 operators (7 levels for
  SMPL-22) instead of about 65.

Each level multiplies the parents' ``[R | t]`` (3x4) by the children's local 4x4 blocks, which gives the
rotations ``R_p Omega_j`` and the translations ``t_p + R_p o_j`` in one ``matmul``.
"""

from __future__ import annotations

import torch
from torch import nn

from hmdlib.skeleton import Skeleton

Tensor = torch.Tensor

__all__ = ["LevelKinematics"]


class LevelKinematics(nn.Module):
    """Local rotations and root position -> global ``[R | t]`` blocks of every joint.

    skeleton: the kinematic tree (parents listed before children). Holds only non-persistent buffers, so
    a module owning it keeps its ``state_dict``.
    """

    def __init__(self, skeleton: Skeleton):
        super().__init__()
        self.num_joints = len(skeleton.parents)
        levels = skeleton.levels
        order = [j for level in levels for j in level]
        self._order = None if order == list(range(self.num_joints)) else order
        inverse = None if self._order is None else [order.index(j) for j in range(self.num_joints)]
        self._sizes = [len(level) for level in levels]
        # how each level reads its parents from the previous level's [..., k, 3, 4] tensor
        self._parents: list[tuple[str, object]] = []
        for previous, level in zip(levels[:-1], levels[1:], strict=True):
            pos = [previous.index(skeleton.parents[j]) for j in level]
            if len(set(pos)) == 1 and len(previous) == 1:
                self._parents.append(("all", None))  # broadcast in the matmul
            elif pos == list(range(pos[0], pos[0] + len(pos))):
                self._parents.append(("slice", (pos[0], len(pos))))
            else:
                self._parents.append(("index", len(self._parents)))
                self.register_buffer(f"_parents{len(self._parents) - 1}", torch.tensor(pos), persistent=False)
        offsets = skeleton.offsets  # float64, cast to the input's dtype per call (as the skeleton's FK)
        if self._order is not None:
            offsets = offsets[order]
        self.register_buffer("offsets", offsets[1:].clone(), persistent=False)  # [J - 1, 3] non-root bones
        self.register_buffer("bottom", torch.tensor([[0.0, 0.0, 0.0, 1.0]]), persistent=False)
        # index_select, not advanced indexing: a third of the cost at batch 1; these two are permutations, so
        # its backward (one addition per entry) is exact on any device
        if self._order is not None:
            self.register_buffer("_order_index", torch.tensor(order), persistent=False)
            self.register_buffer("_inverse", torch.tensor(inverse), persistent=False)

    def local_blocks(self, local_rotations: Tensor, root_position: Tensor) -> Tensor:
        """The local 3x4 blocks ``[Omega_j | o_j]`` (``o_0`` = root position), in level order.

        local_rotations: [..., J, 3, 3]; root_position: [..., 3] -> [..., J, 3, 4]
        """
        if self._order is not None:
            local_rotations = local_rotations.index_select(-3, self._order_index)
        batch = local_rotations.shape[:-3]
        offsets = self.offsets.to(local_rotations.dtype)
        trans = torch.cat([root_position[..., None, :], offsets.expand(*batch, -1, 3)], -2)
        return torch.cat([local_rotations, trans[..., None]], -1)

    def local_homogeneous(self, local_rotations: Tensor, root_position: Tensor) -> Tensor:
        """:meth:`local_blocks` with the bottom row ``[0, 0, 0, 1]``: [..., J, 3, 3], [..., 3] -> [..., J, 4, 4]"""
        blocks = self.local_blocks(local_rotations, root_position)
        return torch.cat([blocks, self.bottom.expand(*blocks.shape[:-3], self.num_joints, 1, 4)], -2)

    def forward_blocks(self, blocks: Tensor) -> Tensor:
        """Local 3x4 blocks in level order [..., J, 3, 4] -> global ``[R | t]`` in joint order [..., J, 3, 4]."""
        batch = blocks.shape[:-3]
        full = torch.cat([blocks, self.bottom.expand(*batch, self.num_joints, 1, 4)], -2)
        return self._compose(full, rows=3)

    def forward_homogeneous(self, local: Tensor) -> Tensor:
        """Local 4x4 transforms in level order [..., J, 4, 4] -> global 4x4 poses in joint order [..., J, 4, 4].

        The streaming form: no 3x4 block to assemble and no bottom row to append afterwards.
        """
        return self._compose(local, rows=4)

    def _compose(self, full: Tensor, rows: int) -> Tensor:
        pieces = torch.split(full, self._sizes, dim=-3)
        out = [pieces[0][..., :rows, :]]
        for (kind, arg), local in zip(self._parents, pieces[1:], strict=True):
            prev = out[-1]
            if kind == "slice":
                prev = prev.narrow(-3, arg[0], arg[1])
            elif kind == "index":
                # parents repeat here: index_select's CUDA backward would add them atomically
                index = getattr(self, f"_parents{arg}")
                prev = prev[..., index, :, :] if prev.requires_grad else prev.index_select(-3, index)
            elif prev.dim() == 3:  # "all" at batch 1: bmm reads the expanded parent without copying it
                prev = prev.expand(local.shape[0], rows, 4)
            out.append(prev @ local)
        g = torch.cat(out, -3)
        return g if self._order is None else g.index_select(-3, self._inverse)

    def forward(self, local_rotations: Tensor, root_position: Tensor) -> Tensor:
        """local_rotations: [..., J, 3, 3]; root_position: [..., 3] (same batch) -> global [R | t] [..., J, 3, 4]"""
        return self.forward_blocks(self.local_blocks(local_rotations, root_position))
