"""Random tracker dropouts for training models with a validity mask (``input_mask = true``).

Per example, from a seeded CPU generator (the training loop's reparameterisation generator, so a resumed
run draws the same masks; validation a fresh ``seed + 3`` one each epoch: common random numbers):

* with probability ``dropout_head_only``: both hands lost over the whole history (head-only input);
* else with probability ``dropout_rate``: a run of lost frames, of both hands with probability
  ``dropout_both_hands``, else of the left or the right one (even odds). Sequence models (settings 2, 4),
  with even odds: a **long** loss, the whole T-frame history (a hand lost for T frames or more: most
  frames of a 2 s dropout); a **short** loss ending at the newest frame, 1..T-1 frames long (uniform: a
  hand lost that long ago); a short run of 1..T-1 frames starting uniformly inside the history (a hand
  that was lost and is back, or is just lost). Per-frame models (settings 1, 3): each frame is an example
  of its own, so the run is that one frame.

The head is never dropped: every window's canonical frame is the newest head pose's.
"""

from __future__ import annotations

import torch

from hmdlib.models.input_mask import VALIDITY_DIM

Tensor = torch.Tensor

__all__ = ["draw_validity", "has_dropout"]


def has_dropout(config) -> bool:
    """Whether the config drops trackers in training."""
    return config.dropout_rate > 0 or config.dropout_head_only > 0


def draw_validity(config, batch_size: int, length: int, generator: torch.Generator) -> Tensor:
    """A random validity mask for ``batch_size`` windows of ``length`` frames -> [B, L, 3] bool (CPU).

    config: a :class:`~hmdlib.training.RunConfig` (``history``, ``is_sequence_model`` and the dropout
    fields); generator: a CPU ``torch.Generator``. Sequence models draw over the last ``history`` frames
    (earlier frames stay tracked: the encoder does not see them).
    """
    B, L = batch_size, length
    valid = torch.ones(B, L, VALIDITY_DIM, dtype=torch.bool)
    if B == 0 or L == 0:
        return valid
    if not config.is_sequence_model:  # every frame an example: a run of one frame
        lost = _lost_hands(config, (B, L), generator)  # [B, L, 2]
        valid[..., 1:] = ~lost
        return valid
    T = min(config.history, L)
    u = torch.rand(B, 4, generator=generator)
    lost = _lost_hands(config, (B,), generator, u[:, 0], u[:, 1])  # [B, 2]
    kind = torch.floor(u[:, 2] * 3).long()  # 0 long, 1 short ending now, 2 short inside
    short = 1 + torch.floor(u[:, 3] * (T - 1)).long().clamp(max=T - 2)  # 1..T-1 frames
    inside = torch.floor(torch.rand(B, generator=generator) * (T - short + 1)).long().clamp(max=T - short)
    head_only = _head_only(config, B, generator)
    long_loss = (kind == 0) | head_only
    run = torch.where(long_loss, T, short)
    start = torch.where(long_loss, 0, torch.where(kind == 1, T - short, inside))
    lost = lost | head_only[:, None]
    t = torch.arange(T)
    in_run = (t >= start[:, None]) & (t < (start + run)[:, None])  # [B, T]
    valid[:, L - T :, 1:] = ~(in_run[..., None] & lost[:, None])
    return valid


def _lost_hands(config, shape, generator, u_drop=None, u_which=None) -> Tensor:
    """[*shape, 2] bool: the hands (left, right) a dropout takes, for the examples that have one (per-frame
    models: also the head-only ones)."""
    if u_drop is None:
        u_drop = torch.rand(shape, generator=generator)
        u_which = torch.rand(shape, generator=generator)
        head_only = u_drop < config.dropout_head_only
        u_drop = torch.rand(shape, generator=generator)
    else:
        head_only = torch.zeros(shape, dtype=torch.bool)
    drop = u_drop < config.dropout_rate
    both = u_which < config.dropout_both_hands
    left_only = u_which >= config.dropout_both_hands + (1 - config.dropout_both_hands) / 2
    left = drop & (both | left_only)
    right = drop & ~left_only
    return torch.stack([left | head_only, right | head_only], -1)


def _head_only(config, batch_size: int, generator) -> Tensor:
    return torch.rand(batch_size, generator=generator) < config.dropout_head_only
