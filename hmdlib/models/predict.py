"""Predictions of full-body poses for every frame of test windows, and a streaming predictor.

For a window of L frames (L = 64 for the test split), frame t is generated from

* per-frame models (0, 1, 3): the features of frame t;
* sequence models (2, 4): head and hands over frames t-15..t. The first 15 frames of a window have no
  full history inside it; they are padded by repeating the window's first frame (as if the user had
  stood still before it), which is also what :class:`StreamingPredictor` does when a stream starts.
"""

from __future__ import annotations

import torch

from hmdlib.models.encoders import gaussian_from_output
from hmdlib.models.vae import HmdVAE

Tensor = torch.Tensor

__all__ = ["frame_features", "encode_every_frame", "predict", "StreamingPredictor"]


def frame_features(model: HmdVAE, batch) -> Tensor:
    """The encoder's per-frame input for every frame of a batch: [B, L, 264] (setting 0) or [B, L, 36]."""
    if model.setting == 0:
        return batch.body_features().flatten(-2)
    return batch.head_and_hands_features().flatten(-2)


def encode_every_frame(model: HmdVAE, features: Tensor):
    """``q(z_t | .)`` for every frame t. features: [B, L, F] -> Normal with batch shape [B, L, d].

    Sequence models see frames t-T+1..t, the window's first frame repeated before its start.
    """
    if not model.is_sequence_model:
        return model.encode_features(features)
    encoder = model.encoder
    T = encoder.history
    B, L, _ = features.shape
    e = encoder.embed_frames(features)  # embed each frame once, then slide
    e = torch.cat([e[:, :1].expand(B, T - 1, -1), e], 1)  # [B, L + T - 1, E]
    windows = e.unfold(1, T, 1).transpose(-1, -2)  # [B, L, T, E]
    raw = encoder.forward_embeddings(windows.reshape(B * L, T, -1))
    return gaussian_from_output(raw.reshape(B, L, -1))


@torch.no_grad()
def predict(
    model: HmdVAE,
    windows,
    mode: str = "mean",
    num_samples: int = 1,
    generator: torch.Generator | None = None,
    batch_size: int = 64,
) -> Tensor:
    """Generated global poses for every frame of every window, in each window's canonical frame.

    model: an :class:`HmdVAE`; windows: a ``MotionWindows`` (N windows of L frames).
    mode: ``"mean"`` decodes the posterior mean ``E_q[z]``; ``"sample"`` decodes ``z ~ q(z | f(x))``
    drawn from ``generator`` (a CPU generator; the noise is moved to the model's device).
    Returns [N, L, 22, 4, 4] on the CPU; with ``mode="sample"`` and ``num_samples = S > 1``,
    [S, N, L, 22, 4, 4].
    """
    if mode not in ("mean", "sample"):
        raise ValueError(f"predict: mode must be 'mean' or 'sample', got {mode!r}")
    if num_samples < 1:
        raise ValueError(f"predict: num_samples must be >= 1, got {num_samples}")
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    out = []
    for batch in windows.iterate(batch_size, shuffle=False):
        q = encode_every_frame(model, frame_features(model, batch.to(device)))
        if mode == "mean":
            z = q.loc
        else:
            eps = torch.randn((num_samples, *q.loc.shape), generator=generator, dtype=q.loc.dtype)
            z = q.loc + q.scale * eps.to(q.loc.device)
            z = z if num_samples > 1 else z[0]
        out.append(model.decode(z).cpu())
    model.train(was_training)
    if not out:
        shape = (0, windows.length, 22, 4, 4)
        return torch.zeros((num_samples, *shape) if mode == "sample" and num_samples > 1 else shape)
    return torch.cat(out, 1 if mode == "sample" and num_samples > 1 else 0)


class StreamingPredictor:
    """Frame-by-frame inference for a live headset stream (batch 1), with a cached history.

    Each :meth:`step` takes the newest head and hands poses and returns the body for that frame from the
    posterior mean. Sequence models keep the per-frame embeddings of the last T frames in a buffer, so a
    step embeds only the new frame; the first frame fills the whole buffer (the padding of :func:`predict`).

    model: an :class:`HmdVAE` of setting 1..4 (head and hands input), on the CPU or a GPU.
    jit: compile the history -> pose function with ``torch.jit.trace`` + ``freeze`` (about 2x faster at
    batch 1 on a CPU, where the eager per-op overhead of the 22-joint kinematics dominates; see
    benchmarks/bench_models.py). The traced function is specialised to batch 1.
    """

    def __init__(self, model: HmdVAE, jit: bool = False):
        if model.setting == 0:
            raise ValueError("StreamingPredictor needs a head-and-hands model (settings 1-4), got setting 0")
        self.model = model.eval()
        self._buffer: Tensor | None = None
        self._core = _StreamingCore(model)
        if jit:
            self._core = _trace(self._core, model)

    def reset(self) -> None:
        """Forget the history (a new stream)."""
        self._buffer = None

    @torch.inference_mode()
    def step(self, head_and_hands: Tensor) -> Tensor:
        """head_and_hands: [3, 4, 4] poses (head, left wrist, right wrist) or [36] features -> [22, 4, 4]"""
        x = head_and_hands
        if x.shape[-2:] == (4, 4):
            x = torch.cat([x[..., :3, 3], x[..., :3, :3].flatten(-2)], -1)
        x = x.reshape(1, 36)
        model = self.model
        if not model.is_sequence_model:
            return self._core(x)
        enc = model.encoder
        e = enc.embed_frames(x)[:, None]  # [1, 1, E]
        if self._buffer is None:
            self._buffer = e.expand(1, enc.history, -1).clone()
        else:
            self._buffer = torch.cat([self._buffer[:, 1:], e], 1)
        return self._core(self._buffer)


class _StreamingCore(torch.nn.Module):
    """Encoder input (features [1, 36], or the embedding buffer [1, T, E]) -> pose of the posterior mean."""

    def __init__(self, model: HmdVAE):
        super().__init__()
        self.model = model

    def forward(self, x: Tensor) -> Tensor:
        m = self.model
        raw = m.encoder.forward_embeddings(x) if m.is_sequence_model else m.encoder.forward_raw(x)
        return m.decode(raw[..., : m.latent_dim])[0]


def _trace(core: _StreamingCore, model: HmdVAE):
    import warnings

    device = next(model.parameters()).device
    if model.is_sequence_model:
        example = torch.zeros(1, model.encoder.history, model.encoder.embed_dim, device=device)
    else:
        example = torch.zeros(1, 36, device=device)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape checks become constants: intended
        traced = torch.jit.trace(core.eval(), example, check_trace=False)
        return torch.jit.optimize_for_inference(torch.jit.freeze(traced.eval()))
