"""Predictions of full-body poses for every frame of test windows, and a streaming predictor.

For a window of L frames (L = 64 for the test split), frame t is generated from

* per-frame models (0, 1, 3): the features of frame t;
* sequence models (2, 4): head and hands over frames t-15..t. The first 15 frames of a window have no
  full history inside it; they are padded by repeating the window's first frame (as if the user had
  stood still before it), which is also what :class:`StreamingPredictor` does when a stream starts.
"""

from __future__ import annotations

import torch
from torch.distributions import Normal

from hmdlib.data.preprocess import canonical_transform_from_reference, canonical_transforms
from hmdlib.geometry import se3
from hmdlib.models.encoders import gaussian_from_output
from hmdlib.models.vae import HmdVAE
from hmdlib.skeleton import HEAD_AND_HANDS

Tensor = torch.Tensor

__all__ = ["frame_features", "frame_canonical_inputs", "encode_every_frame", "predict", "StreamingPredictor"]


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


def frame_canonical_inputs(
    model: HmdVAE, batch, frame: str, keep_height: bool = True
) -> tuple[Tensor, Tensor]:
    """Encoder inputs of every frame t expressed in the canonical frame *of t*, as in training.

    Training windows are canonicalised at their last frame (:func:`hmdlib.data.preprocess.canonical_transforms`),
    so the frame a model generates always sits in its own canonical frame. For frame t of a longer window,
    ``C_t = canonical_transforms(pose_t)`` (relative to the window's frame) is applied to frame t (per-frame
    models) or to its history t-T+1..t (sequence models, first frame repeated before the window's start).

    batch: a ``WindowBatch`` with global_poses [B, L, 22, 4, 4]
    -> (features [B, L, F] or [B, L, T, 36], C [B, L, 4, 4])
    """
    poses = batch.global_poses
    C = canonical_transforms(poses, frame, keep_height)  # [B, L, 4, 4]
    if model.setting == 0:
        return se3.to_features(C[:, :, None] @ poses).flatten(-2), C
    hh = poses[:, :, list(HEAD_AND_HANDS)]  # [B, L, 3, 4, 4]
    if not model.is_sequence_model:
        return se3.to_features(C[:, :, None] @ hh).flatten(-2), C
    T = model.encoder.history
    L = poses.shape[1]
    idx = (
        torch.arange(L, device=poses.device)[:, None] + torch.arange(-T + 1, 1, device=poses.device)
    ).clamp(min=0)
    history = C[:, :, None, None] @ hh[:, idx]  # [B, L, T, 3, 4, 4]
    return se3.to_features(history).flatten(-2), C


@torch.no_grad()
def predict(
    model: HmdVAE,
    windows,
    mode: str = "mean",
    num_samples: int = 1,
    generator: torch.Generator | None = None,
    batch_size: int = 64,
    canonicalize: str = "frame",
) -> Tensor:
    """Generated global poses for every frame of every window, in each window's canonical frame.

    model: an :class:`HmdVAE`; windows: a ``MotionWindows`` (N windows of L frames).
    mode: ``"mean"`` decodes the posterior mean ``E_q[z]``; ``"sample"`` decodes ``z ~ q(z | f(x))``
    drawn from ``generator`` (a CPU generator; the noise is moved to the model's device).
    canonicalize: ``"frame"`` (default) feeds each frame t in its own canonical frame (the window's
    ``frame`` option, see :func:`frame_canonical_inputs`) and maps the generated pose back, which is how
    the models were trained; ``"window"`` feeds every frame in the window's frame, as is (frames far from
    the window's last are then outside the training distribution).
    Returns [N, L, 22, 4, 4] on the CPU; with ``mode="sample"`` and ``num_samples = S > 1``,
    [S, N, L, 22, 4, 4].
    """
    if mode not in ("mean", "sample"):
        raise ValueError(f"predict: mode must be 'mean' or 'sample', got {mode!r}")
    if num_samples < 1:
        raise ValueError(f"predict: num_samples must be >= 1, got {num_samples}")
    if canonicalize not in ("frame", "window"):
        raise ValueError(f"predict: canonicalize must be 'frame' or 'window', got {canonicalize!r}")
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    out = []
    for batch in windows.iterate(batch_size, shuffle=False):
        batch = batch.to(device)
        if canonicalize == "frame":
            features, C = frame_canonical_inputs(model, batch, windows.frame, windows.keep_height)
            B, L = features.shape[:2]
            q = model.encode_features(features.flatten(0, 1) if model.is_sequence_model else features)
            if model.is_sequence_model:
                q = Normal(q.loc.reshape(B, L, -1), q.scale.reshape(B, L, -1))
        else:
            C = None
            q = encode_every_frame(model, frame_features(model, batch))
        if mode == "mean":
            z = q.loc
        else:
            eps = torch.randn((num_samples, *q.loc.shape), generator=generator, dtype=q.loc.dtype)
            z = q.loc + q.scale * eps.to(q.loc.device)
            z = z if num_samples > 1 else z[0]
        y = model.decode(z)
        if C is not None:
            y = se3.inverse(C)[:, :, None] @ y
        out.append(y.cpu())
    model.train(was_training)
    if not out:
        shape = (0, windows.length, 22, 4, 4)
        return torch.zeros((num_samples, *shape) if mode == "sample" and num_samples > 1 else shape)
    return torch.cat(out, 1 if mode == "sample" and num_samples > 1 else 0)


class StreamingPredictor:
    """Frame-by-frame inference for a live headset stream (batch 1), with a cached history.

    Each :meth:`step` takes the newest head and hands poses and returns the body for that frame from the
    posterior mean. Sequence models keep the per-frame embeddings (the encoder's shared per-frame linear
    layer, 128 numbers) of the last T frames in a ring buffer, so a step costs one per-frame linear, the
    convolution stack and the decoder; the first frame fills the whole buffer (the padding of
    :func:`predict`). Steps run under ``torch.inference_mode``. Latency is per-operator bound at batch 1:
    use one thread (``torch.set_num_threads(1)``; the caller's choice, never set here).

    model: an :class:`HmdVAE` of setting 1..4 (head and hands input), on the CPU or a GPU. The eager path
    (``jit=False``) reads the model's live weights at every step.
    jit: compile the history -> pose function with ``torch.jit.trace`` + ``torch.jit.freeze`` at
    construction (a second or two, never at import): it removes the Python and autograd-dispatch overhead
    of the about 100 small operators, about 1.5x faster at batch 1 on a CPU (benchmarks/bench_models.py,
    docs/models.md). The traced function is specialised to batch 1 and **snapshots the weights**: build a
    new predictor after further training.
    canonicalize: ``None`` (default) feeds the poses as given: they must already be in the model's frame,
    as in a window of :mod:`hmdlib.data.windows` (then steps match :func:`predict` with
    ``canonicalize="window"``). ``"headset"``, for a live stream in world coordinates with a model trained
    in the headset frame: each step expresses the last T frames in the canonical frame of the newest head
    pose (:func:`hmdlib.data.preprocess.canonical_transform_from_reference`), as in training, and returns the
    body in world coordinates; the T per-frame embeddings are recomputed each step (one [T, 36] x [36, E]
    product). Models trained in the paper's pelvis frame need the true pelvis, which a headset does not
    have, so they cannot be streamed from world coordinates.
    """

    def __init__(self, model: HmdVAE, jit: bool = False, canonicalize: str | None = None):
        if model.setting == 0:
            raise ValueError("StreamingPredictor needs a head-and-hands model (settings 1-4), got setting 0")
        if canonicalize not in (None, "headset"):
            raise ValueError(
                f"StreamingPredictor: canonicalize must be None or 'headset', got {canonicalize!r}"
            )
        self.canonicalize = canonicalize
        self._poses: Tensor | None = (
            None  # [2T, 3, 4, 4] raw poses, same ring layout (canonicalize="headset")
        )
        self.model = model.eval()
        self._core = _StreamingCore(model)
        if jit:
            core = _PackedSequenceCore(model) if model.is_sequence_model else self._core
            self._core = _trace(core, model)
        self._ring: Tensor | None = None  # [1, 2T, E]: frame c at c % T and c % T + T
        self._count = 0

    def reset(self) -> None:
        """Forget the history (a new stream)."""
        self._ring = None
        self._poses = None
        self._count = 0

    @torch.inference_mode()
    def step(self, head_and_hands: Tensor) -> Tensor:
        """head_and_hands: [3, 4, 4] poses (head, left wrist, right wrist) or [36] features -> [22, 4, 4]"""
        if self.canonicalize is not None:
            return self._step_headset(head_and_hands)
        x = head_and_hands
        if x.shape[-2:] == (4, 4):
            x = torch.cat([x[..., :3, 3], x[..., :3, :3].flatten(-2)], -1)
        x = x.reshape(1, 36)
        model = self.model
        if not model.is_sequence_model:
            return self._core(x)
        enc = model.encoder
        T = enc.history
        e = enc.embed_frames(x)  # [1, E]
        if self._ring is None:
            self._ring = e[:, None].expand(1, 2 * T, e.shape[-1]).clone()
            self._count = 0
        else:
            self._count += 1
        p = self._count % T
        # written twice, so that the last T frames are always one contiguous slice, oldest first
        self._ring[:, p] = e
        self._ring[:, p + T] = e
        return self._core(self._ring[:, p + 1 : p + 1 + T])

    def _step_headset(self, poses: Tensor) -> Tensor:
        if poses.shape != (3, 4, 4):
            raise ValueError(
                f"StreamingPredictor(canonicalize='headset'): step takes [3, 4, 4] poses, got {tuple(poses.shape)}"
            )
        C = canonical_transform_from_reference(poses[0])
        model = self.model
        if not model.is_sequence_model:
            return se3.inverse(C) @ self._core(se3.to_features(C @ poses).reshape(1, 36))
        T = model.encoder.history
        if self._poses is None:
            self._poses = poses[None].expand(2 * T, 3, 4, 4).clone()
            self._count = 0
        else:
            self._count += 1
        p = self._count % T
        self._poses[p] = poses
        self._poses[p + T] = poses
        history = C @ self._poses[p + 1 : p + 1 + T]  # [T, 3, 4, 4], oldest first, in the frame of the newest
        e = model.encoder.embed_frames(se3.to_features(history).reshape(T, 36))  # [T, E]
        return se3.inverse(C) @ self._core(e[None])


class _StreamingCore(torch.nn.Module):
    """Encoder input (features [1, 36], or the embedding window [1, T, E]) -> pose of the posterior mean."""

    def __init__(self, model: HmdVAE):
        super().__init__()
        self.model = model

    def forward(self, x: Tensor) -> Tensor:
        m = self.model
        raw = m.encoder.forward_embeddings(x) if m.is_sequence_model else m.encoder.forward_raw(x)
        return m.decode(raw[..., : m.latent_dim])[0]


class _PackedSequenceCore(torch.nn.Module):
    """The sequence encoder's conv stack in time-major layout with pre-packed weights, then the decoder.

    Same map as :class:`_StreamingCore` for sequence models (tested to 1e-5). At batch 1 the stock
    ``Conv1d`` takes a slow im2col path; here each kernel-3 convolution is one ``addmm`` on a [T, 3C]
    im2col block, the GroupNorm(1) is one ``layer_norm`` over [T, C] with per-channel affine weights
    broadcast to [T, C], the 1x1 input convolution of [embedding, position] is one ``addmm`` whose bias
    carries the positional term, and only the mean half of the output layer is computed.
    Input: the embedding window [1, T, E]; output: [22, 4, 4]. Weights are copied (snapshot).
    """

    def __init__(self, model: HmdVAE):
        super().__init__()
        enc = model.encoder
        T, E, C, d = enc.history, enc.embed_dim, enc.input.out_channels, model.latent_dim
        self.T, self.C = T, C
        self.decoder = model.decoder
        self.act = enc.act
        with torch.no_grad():
            w_in = enc.input.weight[:, :, 0]  # [C, E + 1]: embedding channels, then position
            self.register_buffer("w_in", w_in[:, :E].t().contiguous())
            pos = enc.position.reshape(T, 1) * w_in[:, E] + enc.input.bias  # [T, C]
            self.register_buffer("b_in", pos.contiguous())
            self.blocks = []
            for i, block in enumerate(enc.blocks):
                norm = block.norm
                layer = isinstance(norm, torch.nn.GroupNorm)
                packed = {
                    "w1": _pack_conv(block.conv1.weight),
                    "b1": block.conv1.bias.clone(),
                    "w2": _pack_conv(block.conv2.weight),
                    "b2": block.conv2.bias.clone(),
                }
                if layer:
                    packed["gw"] = norm.weight.expand(T, C).contiguous()
                    packed["gb"] = norm.bias.expand(T, C).contiguous()
                for k, v in packed.items():
                    self.register_buffer(f"block{i}_{k}", v)
                self.blocks.append((i, layer, norm.eps if layer else 0.0, block.act))
            # flatten order of [C, T] (channel-major) -> rows t * C + c of the time-major map
            w_out = enc.output.weight[:d].reshape(d, C, T).permute(2, 1, 0).reshape(T * C, d)
            self.register_buffer("w_out", w_out.contiguous())
            self.register_buffer("b_out", enc.output.bias[:d].clone())

    def _conv(self, h: Tensor, w: Tensor, b: Tensor) -> Tensor:
        hp = torch.nn.functional.pad(h, (0, 0, 1, 1))  # [T + 2, C], zero padding as Conv1d(padding=1)
        cols = torch.cat([hp[: self.T], hp[1 : self.T + 1], hp[2:]], 1)  # [T, 3C], tap-major
        return torch.addmm(b, cols, w)

    def forward(self, e: Tensor) -> Tensor:
        h = e[0] @ self.w_in + self.b_in  # [T, C] (addmm with a 2-D bias trips the JIT shape pass)
        for i, layer, eps, act in self.blocks:
            y = h
            if layer:
                gw, gb = getattr(self, f"block{i}_gw"), getattr(self, f"block{i}_gb")
                y = torch.nn.functional.layer_norm(y, (self.T, self.C), gw, gb, eps)
            y = act(self._conv(act(y), getattr(self, f"block{i}_w1"), getattr(self, f"block{i}_b1")))
            h = h + self._conv(y, getattr(self, f"block{i}_w2"), getattr(self, f"block{i}_b2"))
        z = torch.addmm(self.b_out, self.act(h).reshape(1, -1), self.w_out)
        return self.decoder(z).global_poses[0]


def _pack_conv(weight: Tensor) -> Tensor:
    """Conv1d weight [C_out, C_in, 3] -> [3 C_in, C_out], rows tap-major (k * C_in + c)."""
    c_out, c_in, k = weight.shape
    return weight.permute(2, 1, 0).reshape(k * c_in, c_out).contiguous()


def _trace(core: torch.nn.Module, model: HmdVAE):
    import warnings

    device = next(model.parameters()).device
    if model.is_sequence_model:
        example = torch.zeros(1, model.encoder.history, model.encoder.embed_dim, device=device)
    else:
        example = torch.zeros(1, 36, device=device)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore", torch.jit.TracerWarning)  # shape checks become constants: intended
        traced = torch.jit.trace(core.eval(), example, check_trace=False)
        return torch.jit.freeze(traced.eval())
