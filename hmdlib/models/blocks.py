"""Residual building blocks shared by the encoders and the decoder (Section 5.2).

Each block holds two layers (linear, or 1D convolutions for the sequence encoder) and a skip connection,
in the pre-activation form ``x + W2 act(W1 act(norm(x)))`` (He et al. 2016), so a stack of blocks starts
close to the identity and trains stably at the large magnitudes of the SE(3) log-likelihood.
"""

from __future__ import annotations

import math

import torch
from torch import nn

Tensor = torch.Tensor

__all__ = ["activation_module", "ResidualBlock", "ConvResidualBlock", "init_parameters"]

_ACTIVATIONS = {"relu": nn.ReLU, "elu": nn.ELU, "silu": nn.SiLU, "gelu": nn.GELU}


def activation_module(name: str) -> nn.Module:
    """``"relu" | "elu" | "silu" | "gelu"`` -> the module."""
    try:
        return _ACTIVATIONS[name]()
    except KeyError:
        raise ValueError(f"activation must be one of {sorted(_ACTIVATIONS)}, got {name!r}") from None


class ResidualBlock(nn.Module):
    """Two linear layers with a skip: ``x + fc2(act(fc1(act(norm(x)))))``. x: [..., width] -> [..., width]"""

    def __init__(self, width: int, activation: str = "elu", normalization: str = "layer"):
        super().__init__()
        self.norm = nn.LayerNorm(width) if normalization == "layer" else nn.Identity()
        self.act = activation_module(activation)
        self.fc1 = nn.Linear(width, width)
        self.fc2 = nn.Linear(width, width)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.fc2(self.act(self.fc1(self.act(self.norm(x)))))


class ConvResidualBlock(nn.Module):
    """Two 1D convolutions (kernel 3, length-preserving) with a skip. x: [B, C, T] -> [B, C, T]

    The normalisation is GroupNorm with one group (a layer norm over channels and time).
    """

    def __init__(
        self, channels: int, activation: str = "elu", normalization: str = "layer", kernel_size: int = 3
    ):
        super().__init__()
        self.norm = nn.GroupNorm(1, channels) if normalization == "layer" else nn.Identity()
        self.act = activation_module(activation)
        pad = kernel_size // 2
        self.conv1 = nn.Conv1d(channels, channels, kernel_size, padding=pad)
        self.conv2 = nn.Conv1d(channels, channels, kernel_size, padding=pad)

    def forward(self, x: Tensor) -> Tensor:
        return x + self.conv2(self.act(self.conv1(self.act(self.norm(x)))))


@torch.no_grad()
def init_parameters(module: nn.Module, generator: torch.Generator | None = None) -> nn.Module:
    """Re-initialise every Linear/Conv1d like PyTorch's default, but from ``generator`` (no global RNG).

    Weights ``kaiming_uniform(a=sqrt(5))``, biases ``U(-1/sqrt(fan_in), 1/sqrt(fan_in))``; norm layers
    get ones and zeros. Returns ``module``.
    """
    for m in module.modules():
        if isinstance(m, (nn.Linear, nn.Conv1d)):
            nn.init.kaiming_uniform_(m.weight, a=math.sqrt(5), generator=generator)
            if m.bias is not None:
                fan_in = m.weight[0].numel()
                bound = 1.0 / math.sqrt(fan_in) if fan_in > 0 else 0.0
                nn.init.uniform_(m.bias, -bound, bound, generator=generator)
        elif isinstance(m, (nn.LayerNorm, nn.GroupNorm)):
            nn.init.ones_(m.weight)
            nn.init.zeros_(m.bias)
    return module
