"""Predictions of full-body poses for every frame of test windows, and a streaming predictor.

For a window of L frames (L = 64 for the test split), frame t is generated from

* per-frame models (0, 1, 3): the features of frame t;
* sequence models (2, 4): head and hands over frames t-15..t. The first 15 frames of a window have no
  full history inside it; they are padded by repeating the window's first frame (as if the user had
  stood still before it), which is also what :class:`hmdlib.models.StreamingPredictor` does when a stream starts.
"""

from __future__ import annotations

import torch
from torch.distributions import Normal

from hmdlib.data.preprocess import canonical_transforms
from hmdlib.geometry import se3
from hmdlib.models.encoders import gaussian_from_output
from hmdlib.models.vae import HmdVAE
from hmdlib.skeleton import HEAD_AND_HANDS

Tensor = torch.Tensor

__all__ = ["frame_features", "frame_canonical_inputs", "encode_every_frame", "predict", "predict_frames"]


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


@torch.no_grad()
def predict_frames(
    model: HmdVAE,
    windows,
    window_index,
    frame_index,
    num_samples: int = 0,
    generator: torch.Generator | None = None,
    batch_size: int = 256,
) -> tuple[Tensor, Normal]:
    """Generated poses at chosen frames, each in the canonical frame *of its own frame t*.

    window_index, frame_index: shape=[M] (frame t within its window). The inputs are those of :func:`predict`
    with ``canonicalize="frame"`` (frame t, or its history t-15..t, in the canonical frame of t), so the
    output sits where the truth ``C_t @ pose_t`` does (``C_t`` = ``canonical_transforms(pose_t)``).
    num_samples: 0 decodes the posterior mean, ``S >= 1`` draws ``z ~ q`` from ``generator``.
    Returns ``(poses, q)``: poses [M, 22, 4, 4] (mean) or [S, M, 22, 4, 4]; q: Normal of batch shape [M, d].
    """
    w = torch.as_tensor(window_index, dtype=torch.long).reshape(-1)
    f = torch.as_tensor(frame_index, dtype=torch.long).reshape(-1)
    if w.shape != f.shape:
        raise ValueError(f"predict_frames: window_index {tuple(w.shape)} and frame_index {tuple(f.shape)} differ")
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    locs, scales = [], []
    for begin in range(0, len(w), batch_size):
        rows = slice(begin, begin + batch_size)
        batch = windows.batch(w[rows]).to(device)
        features, _ = frame_canonical_inputs(model, batch, windows.frame, windows.keep_height)
        q = model.encode_features(features[torch.arange(len(features)), f[rows].to(device)])
        locs.append(q.loc)
        scales.append(q.scale)
    q = Normal(torch.cat(locs), torch.cat(scales)) if locs else Normal(torch.zeros(0, model.latent_dim), 1.0)
    if num_samples == 0:
        z = q.loc
    else:
        eps = torch.randn((num_samples, *q.loc.shape), generator=generator, dtype=q.loc.dtype)
        z = q.loc + q.scale * eps.to(q.loc.device)
    poses = model.decode(z).cpu()
    model.train(was_training)
    return poses, Normal(q.loc.cpu(), q.scale.cpu())
