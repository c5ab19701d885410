"""The beta-VAE of the paper and its five settings (Section 4): :class:`HmdVAE` and :func:`build_model`.

========  ===========================================  ==================  =================
setting   encoder input f(x)                           encoder             decoder
========  ===========================================  ==================  =================
0         full body at t (22 x 12 = 264 numbers)       PoseEncoder         trained
1         head + hands at t (3 x 12 = 36)              PoseEncoder         trained
2         head + hands over t-15..t (16 x 36)          SequenceEncoder     trained
3         as 1                                         PoseEncoder         model 0's, frozen
4         as 2                                         SequenceEncoder     model 0's, frozen
========  ===========================================  ==================  =================

With ``input_mask`` (settings 1-4, ours) each frame's 36 numbers become 39: the untracked joints' features
zeroed and the three validity flags appended (:mod:`hmdlib.models.input_mask`); a batch's ``validity``
[B, L, 3] says which joints are tracked (none given: all are).

The generated pose is always the full body at the (last) frame t. Per-frame models (0, 1, 3) treat frames
of a training window as examples, every ``frame_step``-th one ending at the last (frames 3, 7, 11, 15 of
16 for ``frame_step = 4``), so their batch shape is [B, L / frame_step]; sequence models (2, 4) give one
example per window, batch shape [B].
"""

from __future__ import annotations

from typing import Protocol

import torch
from torch import nn
from torch.distributions import Normal

from hmdlib.checkpoint_io import load_decoder_state
from hmdlib.errors import ConfigError
from hmdlib.models.blocks import init_parameters
from hmdlib.models.decoder import DecodedPose, PoseDecoder
from hmdlib.models.encoders import PoseEncoder, SequenceEncoder
from hmdlib.models.input_mask import VALIDITY_DIM, batch_validity, mask_features
from hmdlib.skeleton import NUM_JOINTS

Tensor = torch.Tensor

__all__ = [
    "HmdVAE",
    "build_model",
    "WindowBatchLike",
    "HEAD_AND_HANDS_DIM",
    "MASKED_HEAD_AND_HANDS_DIM",
    "BODY_DIM",
]

HEAD_AND_HANDS_DIM = 3 * 12
MASKED_HEAD_AND_HANDS_DIM = HEAD_AND_HANDS_DIM + VALIDITY_DIM
BODY_DIM = NUM_JOINTS * 12


class WindowBatchLike(Protocol):
    """What the models read from a batch (``hmdlib.data.windows.WindowBatch``)."""

    global_poses: Tensor  # [B, L, 22, 4, 4]

    def head_and_hands_features(self) -> Tensor: ...  # [B, L, 3, 12]

    def body_features(self) -> Tensor: ...  # [B, L, 22, 12]


class HmdVAE(nn.Module):
    """Encoder ``q(z | f(x))`` and decoder ``x = G(z)`` for one of the five settings.

    setting: 0..4; encoder: :class:`PoseEncoder` or :class:`SequenceEncoder`; decoder: :class:`PoseDecoder`;
    frame_step: which frames of a window per-frame models train on (see the module docstring);
    input_mask: the encoder reads the validity mask (39 numbers per frame, :mod:`hmdlib.models.input_mask`).
    """

    def __init__(
        self,
        setting: int,
        encoder: nn.Module,
        decoder: PoseDecoder,
        frame_step: int = 1,
        input_mask: bool = False,
    ):
        super().__init__()
        if setting not in range(5):
            raise ValueError(f"setting must be in 0..4, got {setting}")
        if frame_step < 1:
            raise ValueError(f"frame_step must be >= 1, got {frame_step}")
        if input_mask and setting == 0:
            raise ValueError("input_mask: setting 0 encodes the full body, which has no validity mask")
        self.frame_step = frame_step
        self.input_mask = bool(input_mask)
        self.setting = setting
        self.encoder = encoder
        self.decoder = decoder
        self.latent_dim = decoder.latent_dim

    @property
    def is_sequence_model(self) -> bool:
        return self.setting in (2, 4)

    @property
    def history(self) -> int:
        """Frames the encoder sees: T for sequence models, 1 otherwise."""
        return self.encoder.history if self.is_sequence_model else 1

    # ---- data -> tensors --------------------------------------------------------------------------------
    def _frames(self, x: Tensor) -> Tensor:
        """Every ``frame_step``-th frame of [B, L, ...], ending at the last."""
        k = self.frame_step
        return x if k == 1 else x[:, (x.shape[1] - 1) % k :: k]

    def encoder_inputs(self, batch: WindowBatchLike) -> Tensor:
        """f(x) of a batch of windows.

        Per-frame models: [B, L', 264] (setting 0) or [B, L', 36], L' = ceil(L / frame_step). Sequence
        models: the last T frames of head and hands, [B, T, 36] (the window must have L >= T). With
        ``input_mask``, 39 instead of 36: the batch's ``validity`` applied (all tracked when it has none).
        """
        if self.setting == 0:
            return self._frames(batch.body_features()).flatten(-2)
        hh = self.head_and_hands_inputs(batch.head_and_hands_features(), batch_validity(batch))
        if not self.is_sequence_model:
            return self._frames(hh)
        T = self.history
        if hh.shape[1] < T:
            raise ValueError(f"sequence model needs windows of >= {T} frames, got {hh.shape[1]}")
        return hh[:, -T:]

    def head_and_hands_inputs(self, features: Tensor, valid: Tensor | None = None) -> Tensor:
        """Per-frame encoder input from head and hands features [..., 3, 12] -> [..., 36], or with
        ``input_mask`` [..., 39] (``valid`` [..., 3] bool applied; None: all tracked). A model without the
        mask refuses a ``valid`` with an untracked joint (ValueError): it would read stale values."""
        if self.input_mask:
            return mask_features(features, valid)
        if valid is not None and not bool(valid.all()):
            raise ValueError(
                "valid: this model takes no validity mask (input_mask = false) and cannot be given untracked "
                "joints; hold them at their last pose (hmdlib.headset.calibration.hold_last_valid)"
            )
        return features.flatten(-2)

    def target_body_features(self, batch: WindowBatchLike) -> Tensor:
        """Model 0's encoder input (264 body features) of the frames :meth:`targets` returns: [B, 264]
        (sequence models) or [B, L', 264]."""
        body = batch.body_features().flatten(-2)
        return body[:, -1] if self.is_sequence_model else self._frames(body)

    def targets(self, batch: WindowBatchLike) -> Tensor:
        """Poses to generate: [B, L', 22, 4, 4] for per-frame models, the last frame [B, 22, 4, 4] otherwise."""
        poses = batch.global_poses
        return poses[:, -1] if self.is_sequence_model else self._frames(poses)

    # ---- the two halves ---------------------------------------------------------------------------------
    def encode_features(self, features: Tensor) -> Normal:
        """features: as :meth:`encoder_inputs` -> Normal with batch shape [..., d] (Eq. 6)."""
        return self.encoder(features)

    def encode(self, batch: WindowBatchLike) -> Normal:
        """``q(z | f(x))`` of a batch: Normal [B, L', d] (per-frame models) or [B, d] (sequence models)."""
        return self.encode_features(self.encoder_inputs(batch))

    def decode(self, z: Tensor) -> Tensor:
        """Global SE(3) poses of all joints. z: [..., d] -> [..., 22, 4, 4]"""
        return self.decoder(z).global_poses

    def decode_full(self, z: Tensor) -> DecodedPose:
        """z: [..., d] -> global poses [..., 22, 4, 4], local rotations [..., 22, 3, 3], root [..., 3]."""
        return self.decoder(z)

    def freeze_decoder(self) -> None:
        """Stop gradients into the decoder (settings 3, 4)."""
        for p in self.decoder.parameters():
            p.requires_grad_(False)


def build_model(config, generator: torch.Generator | None = None, load_decoder: bool = True) -> HmdVAE:
    """The model a :class:`~hmdlib.training.config.RunConfig` describes, initialised from ``generator``
    (default: one seeded with ``config.seed``; the global RNG is neither used nor advanced).

    For settings 3 and 4 with ``load_decoder=True`` the decoder is loaded from ``config.decoder_checkpoint``
    (a setting-0 checkpoint with the same decoder hyperparameters) and frozen; so is setting 0's when it names
    a ``decoder_checkpoint`` (of any setting), through :func:`hmdlib.checkpoint_io.load_decoder_state`.
    Raises ConfigError when no checkpoint is named, CheckpointError when it is missing or incompatible.
    """
    if generator is None:
        generator = torch.Generator().manual_seed(config.seed)
    common = dict(activation=config.activation, normalization=config.normalization)
    input_mask = bool(getattr(config, "input_mask", False))
    frame_dim = MASKED_HEAD_AND_HANDS_DIM if input_mask else HEAD_AND_HANDS_DIM
    with torch.random.fork_rng(devices=[]):  # the default init draws from the global RNG: keep it untouched
        decoder = PoseDecoder(
            config.latent_dim,
            config.num_blocks,
            config.hidden_dim,
            predict_root_translation=config.predict_root_translation,
            **common,
        )
        if config.is_sequence_model:
            encoder = SequenceEncoder(
                frame_dim,
                config.latent_dim,
                config.num_blocks,
                history=config.history,
                channels=config.sequence_channels,
                **common,
            )
        else:
            encoder = PoseEncoder(
                BODY_DIM if config.setting == 0 else frame_dim,
                config.latent_dim,
                config.num_blocks,
                config.hidden_dim,
                **common,
            )
        model = HmdVAE(config.setting, encoder, decoder, frame_step=config.frame_step, input_mask=input_mask)
    init_parameters(model, generator)
    if config.has_frozen_decoder:
        if load_decoder:
            if not config.decoder_checkpoint:
                raise ConfigError(
                    f"setting {config.setting} needs decoder_checkpoint, the path of a trained model-0 checkpoint"
                )
            model.decoder.load_state_dict(load_decoder_state(config.decoder_checkpoint, config), strict=True)
        model.freeze_decoder()
    return model
