"""The encoders ``q(z | f(x))`` of Section 5.2, both returning ``torch.distributions.Normal`` (Eq. 6).

* :class:`PoseEncoder` (settings 0, 1, 3): the features of one frame, 264 numbers for the full body
  (setting 0) or 36 for head and hands, ``-> Linear 256 -> n residual blocks -> Linear 2d``.
* :class:`SequenceEncoder` (settings 2, 4): head and hands over T frames. Each frame's 36 features go
  through a shared linear layer to 128 channels; a linear positional encoding (T values evenly spaced in
  [-1, 1]) is concatenated as one more channel; a 1x1 convolution, n residual blocks of two 1D
  convolutions (kernel 3), then a linear layer on the flattened [channels x T] map gives 2d numbers.

The 2d outputs are the mean and the log-variance; the distribution is a diagonal ``Normal`` with batch
shape [..., d]: sum its ``log_prob`` over the last dimension.
"""

from __future__ import annotations

import torch
from torch import nn
from torch.distributions import Normal

from hmdlib.models.blocks import ConvResidualBlock, ResidualBlock, activation_module

Tensor = torch.Tensor

__all__ = ["PoseEncoder", "SequenceEncoder", "gaussian_from_output", "LOG_VARIANCE_RANGE"]

LOG_VARIANCE_RANGE = (-20.0, 10.0)
"""The encoder's log-variance is clamped to this range (std from 4.5e-5 to 148) to keep exp() finite."""


def gaussian_from_output(out: Tensor) -> Normal:
    """[..., 2d] = (mean, log-variance) -> Normal with batch shape [..., d]."""
    mean, log_var = out.chunk(2, dim=-1)
    log_var = log_var.clamp(*LOG_VARIANCE_RANGE)
    return Normal(mean, torch.exp(0.5 * log_var))


class PoseEncoder(nn.Module):
    """One frame's features -> ``q(z | f(x_t))``. x: [..., input_dim] -> Normal [..., d]"""

    def __init__(
        self,
        input_dim: int,
        latent_dim: int,
        num_blocks: int,
        hidden_dim: int = 256,
        activation: str = "elu",
        normalization: str = "layer",
    ):
        super().__init__()
        self.input_dim = input_dim
        self.latent_dim = latent_dim
        self.input = nn.Linear(input_dim, hidden_dim)
        self.blocks = nn.Sequential(
            *[ResidualBlock(hidden_dim, activation, normalization) for _ in range(num_blocks)]
        )
        self.act = activation_module(activation)
        self.output = nn.Linear(hidden_dim, 2 * latent_dim)

    def forward_raw(self, x: Tensor) -> Tensor:
        """x: [..., input_dim] -> [..., 2d] (mean, log-variance)."""
        if x.shape[-1] != self.input_dim:
            raise ValueError(f"pose encoder expects [..., {self.input_dim}] features, got {tuple(x.shape)}")
        return self.output(self.act(self.blocks(self.input(x))))

    def forward(self, x: Tensor) -> Normal:
        return gaussian_from_output(self.forward_raw(x))


class SequenceEncoder(nn.Module):
    """Head and hands over ``history`` frames -> ``q(z | f(x_{t-T+1..t}))``.

    x: [B, T, frame_dim] (frame_dim = 36) -> Normal [B, d]. The work splits into :meth:`embed_frames`
    (per frame, cacheable for streaming) and :meth:`forward_embeddings`.
    """

    def __init__(
        self,
        frame_dim: int,
        latent_dim: int,
        num_blocks: int,
        history: int = 16,
        embed_dim: int = 128,
        channels: int = 128,
        activation: str = "elu",
        normalization: str = "layer",
    ):
        super().__init__()
        self.frame_dim = frame_dim
        self.latent_dim = latent_dim
        self.history = history
        self.embed_dim = embed_dim
        self.embed = nn.Linear(frame_dim, embed_dim)
        self.register_buffer(
            "position", torch.linspace(-1.0, 1.0, history).reshape(1, 1, history), persistent=False
        )
        self.input = nn.Conv1d(embed_dim + 1, channels, kernel_size=1)
        self.blocks = nn.Sequential(
            *[ConvResidualBlock(channels, activation, normalization) for _ in range(num_blocks)]
        )
        self.act = activation_module(activation)
        self.output = nn.Linear(channels * history, 2 * latent_dim)

    def embed_frames(self, x: Tensor) -> Tensor:
        """Per-frame linear layer. x: [..., frame_dim] -> [..., embed_dim]"""
        if x.shape[-1] != self.frame_dim:
            raise ValueError(
                f"sequence encoder expects [..., {self.frame_dim}] per frame, got {tuple(x.shape)}"
            )
        return self.embed(x)

    def forward_embeddings(self, e: Tensor) -> Tensor:
        """e: [B, T, embed_dim] -> [B, 2d] (mean, log-variance)."""
        if e.dim() != 3 or e.shape[1] != self.history:
            raise ValueError(
                f"sequence encoder expects [B, {self.history}, {self.embed_dim}], got {tuple(e.shape)}"
            )
        h = torch.cat([e.transpose(1, 2), self.position.expand(e.shape[0], 1, self.history)], 1)
        h = self.act(self.blocks(self.input(h)))
        return self.output(h.flatten(1))

    def forward_raw(self, x: Tensor) -> Tensor:
        """x: [B, T, frame_dim] -> [B, 2d]."""
        return self.forward_embeddings(self.embed_frames(x))

    def forward(self, x: Tensor) -> Normal:
        return gaussian_from_output(self.forward_raw(x))
