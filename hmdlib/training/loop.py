"""The training loop: Adam on the beta-VAE objective (Eq. 7), validation, early stopping, checkpoints.

Determinism: the model is initialised from ``torch.Generator().manual_seed(seed)``, the training windows
are shuffled by a generator seeded with ``seed + 1``, the reparameterisation noise comes from a generator
seeded with ``seed + 2``, and validation uses a fresh generator seeded with ``seed + 3`` every epoch
(common random numbers, so epochs compare without sampling noise). The global RNG is never seeded. All
are CPU generators, also for a run on a GPU: it draws the same noise, and its checkpoint resumes on either.
An interrupted run, resumed from its checkpoint, reproduces the uninterrupted run exactly (on the same
device and torch build): the checkpoint stores the latest weights, the optimiser and both generators.

Continuing a run: ``train(config, data, run_dir, continue_run=True)`` with a larger ``config.max_epochs``
keeps the epochs the checkpoint in ``run_dir`` has trained (weights, history, Adam state, generators,
early-stopping counter) and trains the ones up to the new ``max_epochs``. Under a constant learning rate the
result is the run trained in one go to that many epochs, bit for bit. A cosine schedule is defined over
``max_epochs``, so the epochs already trained followed another cosine than the longer config's: continuing
one needs ``cosine_restart=True``, and then trains the new epochs on a fresh cosine from ``lr``
(a warm restart); the checkpoint's ``lr_segments`` record which cosine each epoch followed, and the
history's ``lr`` the learning rate of each epoch (:func:`train`).
"""

from __future__ import annotations

import copy
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from hmdlib.errors import CheckpointError, ConfigError
from hmdlib.models.vae import HmdVAE, build_model
from hmdlib.objective.elbo import elbo_terms, iwae_bound
from hmdlib.objective.posterior_matching import posterior_matching_terms
from hmdlib.training.checkpoint import (
    CHECKPOINT_FORMAT,
    checkpoint_config,
    code_version,
    file_sha256,
    load_checkpoint,
    load_model0_state,
    read_checkpoint,
    save_checkpoint,
)
from hmdlib.training.config import RunConfig
from hmdlib.training.dropout import draw_validity, has_dropout

__all__ = [
    "TrainResult",
    "CHECKPOINT_NAME",
    "SCALAR_TERMS",
    "resolve_device",
    "evaluate_objective",
    "objective_function",
    "train",
    "train_or_load",
]

CHECKPOINT_NAME = "checkpoint.pt"
SCALAR_TERMS = ("loss", "reconstruction", "kl", "elbo", "position_error", "angle_error")
EpochCallback = Callable[[int, dict[str, float]], None]


@dataclass
class TrainResult:
    """What :func:`train` returns: the model (best weights, eval mode), the per-epoch history, the
    validation metrics of the best weights, the checkpoint path (None without ``run_dir``)."""

    model: HmdVAE
    config: RunConfig
    history: list[dict[str, float]]
    metrics: dict[str, Any]
    checkpoint_path: Path | None
    trained_epochs: int = 0
    resumed: bool = False
    loaded: bool = False
    stopped_early: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    continued: bool = False
    """True when this call continued a run to a larger ``max_epochs`` (``train(..., continue_run=True)``)."""


def resolve_device(name: str = "auto") -> torch.device:
    """``"auto"`` -> CUDA when available, else CPU; any other string is passed to ``torch.device``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def _decoder_sha(config: RunConfig) -> str:
    """SHA-256 of the frozen decoder's checkpoint ("" without one); a clear error when it is unset or missing."""
    if not config.has_frozen_decoder:
        return ""
    if not config.decoder_checkpoint:
        raise ConfigError(
            f"setting {config.setting} needs decoder_checkpoint, the path of a trained model-0 checkpoint"
        )
    path = Path(config.decoder_checkpoint)
    if not path.is_file():
        raise CheckpointError(
            f"decoder checkpoint {path} does not exist (decoder_checkpoint of {config.name!r})"
        )
    return file_sha256(path)


ObjectiveFn = Callable[[HmdVAE, Any, "torch.Generator | None"], dict[str, torch.Tensor]]


def objective_function(config: RunConfig, device: torch.device | str = "cpu") -> ObjectiveFn:
    """``terms(model, batch, generator)`` of the config's objective: Eq. (7) (:func:`elbo_terms`) or
    posterior matching (:func:`posterior_matching_terms`, with model 0's encoder loaded, frozen, from
    ``config.decoder_checkpoint``). With tracker dropout (:func:`~hmdlib.training.dropout.has_dropout`)
    each batch first gets a random validity mask drawn from ``generator`` (:mod:`hmdlib.training.dropout`;
    ``None``: a fresh one seeded with ``config.seed + 4``)."""
    terms = _objective_terms(config, device)
    if not has_dropout(config):
        return terms
    from hmdlib.models.input_mask import with_validity

    def dropped(model, batch, generator):
        masks = generator if generator is not None else torch.Generator().manual_seed(config.seed + 4)
        B, L = batch.global_poses.shape[:2]
        return terms(model, with_validity(batch, draw_validity(config, B, L, masks)), generator)

    return dropped


def _objective_terms(config: RunConfig, device: torch.device | str) -> ObjectiveFn:
    if config.objective == "elbo":

        def terms(model, batch, generator):
            return elbo_terms(
                model,
                batch,
                config.beta,
                config.num_samples,
                generator,
                config.sigma_translation,
                config.sigma_rotation,
                config.likelihood_joints,
            )

        return terms
    from hmdlib.models.encoders import PoseEncoder
    from hmdlib.models.vae import BODY_DIM

    teacher = PoseEncoder(
        BODY_DIM,
        config.latent_dim,
        config.num_blocks,
        config.hidden_dim,
        activation=config.activation,
        normalization=config.normalization,
    )
    teacher.load_state_dict(load_model0_state(config.decoder_checkpoint, config, "encoder"), strict=True)
    teacher.requires_grad_(False).eval().to(device)

    def matching(model, batch, generator):
        return posterior_matching_terms(
            model,
            teacher,
            batch,
            generator,
            config.sigma_translation,
            config.sigma_rotation,
            mean_from="likelihood" if config.objective == "matched_variance" else "posterior",
        )

    return matching


@torch.no_grad()
def evaluate_objective(
    model: HmdVAE,
    windows,
    config: RunConfig,
    generator: torch.Generator | None = None,
    batch_size: int | None = None,
    iwae_samples: int = 0,
    objective: ObjectiveFn | None = None,
) -> dict[str, Any]:
    """The terms of the config's objective (Eq. 7, or posterior matching) averaged over all examples of
    ``windows`` (a ``MotionWindows``).

    With ``iwae_samples = K > 0`` adds ``iwae`` (the K-sample bound, mean per example). Per-joint errors come
    back as lists of 22 floats. objective: from :func:`objective_function` (built from ``config`` if None).
    """
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    if objective is None:
        objective = objective_function(config, device)
    totals: dict[str, Any] = {}
    count = 0
    for batch in windows.iterate(batch_size or config.batch_size, shuffle=False):
        batch = batch.to(device)
        terms = objective(model, batch, generator)
        if iwae_samples:
            terms["iwae"] = iwae_bound(
                model,
                batch,
                iwae_samples,
                generator,
                config.sigma_translation,
                config.sigma_rotation,
                likelihood_joints=config.likelihood_joints,
            ).mean()
        n = model.targets(batch).shape[:-3].numel()
        for k, v in terms.items():
            totals[k] = totals.get(k, 0.0) + v.detach().double().cpu() * n
        count += n
    model.train(was_training)
    if count == 0:
        return {}
    out: dict[str, Any] = {}
    for k, v in totals.items():
        v = v / count
        out[k] = v.tolist() if v.dim() else float(v)
    return out


def _scalars(terms: dict[str, Any], prefix: str) -> dict[str, float]:
    return {f"{prefix}{k}": float(terms[k]) for k in SCALAR_TERMS if k in terms}


def _clone_state(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().cpu().clone() for k, v in model.state_dict().items()}


def _stored_lr_segments(payload: dict[str, Any]) -> list[dict[str, int]]:
    """The checkpoint's ``lr_segments``; a checkpoint written before they existed trained in one go."""
    if "lr_segments" in payload:
        return [dict(s) for s in payload["lr_segments"]]
    return [{"start_epoch": 0, "max_epochs": int(payload["config"].get("max_epochs", 0))}]


def _field_values(names: Sequence[str], stored: RunConfig, config: RunConfig) -> str:
    return ", ".join(
        f"{name} (checkpoint {getattr(stored, name)!r}, this config {getattr(config, name)!r})"
        for name in names
    )


def train(
    config: RunConfig,
    data,
    run_dir: str | Path | None = None,
    progress: bool = False,
    resume: bool = True,
    callbacks: Sequence[EpochCallback] = (),
    continue_run: bool = False,
    cosine_restart: bool = False,
) -> TrainResult:
    """Train the model of ``config`` on ``data`` (a ``PreparedData``: ``train``, ``validation`` windows and a
    ``manifest_hash``).

    Each epoch: one pass over the shuffled training windows with Adam, then the objective on the validation
    windows; the best weights by validation loss are kept, and training stops after ``config.patience``
    epochs without improvement (or at ``config.max_epochs``). With ``run_dir`` the checkpoint
    ``run_dir/checkpoint.pt`` is rewritten (atomically) after every epoch, and with ``resume=True`` an
    existing one of the same config and data is continued (a finished one is only loaded). ``callbacks``
    are called as ``cb(epoch, history_entry)`` after each epoch's checkpoint.

    ``continue_run=True`` continues the run in ``run_dir`` (finished or interrupted) to this config's
    ``max_epochs``, which is then the only field that may differ from the checkpoint's config (any other
    field that changes what is computed, the data or the frozen decoder is a CheckpointError naming it).
    Epochs 1..n of the checkpoint, their history and best weights are kept; training goes on from the latest
    weights with the stored Adam state, generators and early-stopping counter, for epochs n+1..max_epochs.

    * constant ``lr_schedule``: the result is that of the run trained in one go to ``max_epochs``, bit for
      bit (on the same device and torch build), and the checkpoint's config hash is that run's;
    * cosine ``lr_schedule``: the epochs already trained followed the cosine of the checkpoint's
      ``max_epochs``, not of this one, so no continuation reproduces this config's schedule. Continuing
      needs ``cosine_restart=True`` (a ConfigError otherwise) and then trains epochs n+1..N on a new cosine
      segment from ``lr`` down towards 0 at N (a warm restart, :meth:`RunConfig.learning_rate` with
      ``segment_start = n``). The checkpoint records the segments (``lr_segments``: one
      ``{"start_epoch": s, "max_epochs": E}`` per segment, epoch e > s following ``lr (1 + cos(pi (e - 1 - s)
      / (E - s))) / 2`` up to the next segment's start) and each history entry its ``lr``; its config hash
      includes the segments (:meth:`RunConfig.identity_hash`), so a plain ``train`` or ``train_or_load``
      of the same config never takes it for a run trained in one go (train refuses it, train_or_load
      retrains). Resuming or loading such a run needs ``continue_run=True`` again (but no new flag).
    * ``max_epochs`` not larger than the n epochs trained: a ConfigError (a shorter run is another run:
      train it in another ``run_dir`` or with ``resume=False``). The same ``max_epochs`` as the checkpoint's is
      the ordinary resume (or load, when finished).
    * a run that stopped early stays stopped (the early-stopping counter carries over): it is loaded,
      unchanged (``loaded=True``, ``stopped_early=True``; its checkpoint keeps its own config).
    * no checkpoint in ``run_dir`` (or no ``run_dir``): trains from epoch 1, as without the flag.

    Raises CheckpointError when ``run_dir`` holds a checkpoint of another config or data and ``resume``
    (the message names the fields that differ).
    """
    if continue_run and not resume:
        raise ConfigError("continue_run=True continues the checkpoint in run_dir: it needs resume=True")
    device = resolve_device(config.device)
    manifest_hash = str(data.manifest_hash)
    decoder_sha = _decoder_sha(config)
    path = Path(run_dir) / CHECKPOINT_NAME if run_dir is not None else None
    if (
        path is not None
        and config.has_frozen_decoder
        and Path(config.decoder_checkpoint).resolve() == path.resolve()
    ):
        raise ConfigError(
            f"decoder_checkpoint {config.decoder_checkpoint} is this run's own checkpoint ({path}): training "
            "would overwrite the decoder it freezes; use another run_dir"
        )

    model = build_model(config).to(device)
    objective = objective_function(config, device)
    params = [p for p in model.parameters() if p.requires_grad]
    optimizer = torch.optim.Adam(params, lr=config.lr, weight_decay=config.weight_decay)
    shuffle_gen = torch.Generator().manual_seed(config.seed + 1)
    # CPU generators whatever the device: the same noise on a GPU, and a state that resumes on either
    noise_gen = torch.Generator().manual_seed(config.seed + 2)
    history: list[dict[str, float]] = []
    start_epoch, best_loss, bad_epochs = 0, float("inf"), 0
    best_state, best_metrics = _clone_state(model), {}
    resumed = False

    lr_segments = [{"start_epoch": 0, "max_epochs": config.max_epochs}]
    continued = False
    if path is not None and resume and path.exists():
        payload = read_checkpoint(path)
        stored_segments = _stored_lr_segments(payload)
        mismatch = [
            name
            for name, ours, theirs in (
                ("data manifest", manifest_hash, payload["manifest_hash"]),
                ("decoder checkpoint", decoder_sha, payload.get("decoder_checkpoint_sha256", "")),
            )
            if ours != theirs
        ]
        # a run continued with a restarted cosine is the same run only for a call that continues too
        same_config = payload["config_hash"] == (
            config.identity_hash(stored_segments) if continue_run else config.identity_hash()
        )
        stored = None if same_config else checkpoint_config(payload, path, RunConfig)
        fields = [] if same_config else config.identity_differences(stored)
        only_epochs = fields == ["max_epochs"]
        if mismatch or not same_config and not (continue_run and only_epochs):
            if not same_config:
                described = _field_values(fields, stored, config) if fields else "its config hash"
                mismatch.insert(0, f"config: {described}")
            hint = "use another run_dir, resume=False to overwrite it, or train_or_load"
            if only_epochs and not mismatch[1:]:
                hint = (
                    "to train it on to this max_epochs pass continue_run=True (hmd train --continue); "
                    "otherwise " + hint
                )
            elif not fields and not continue_run and len(stored_segments) > 1:
                hint = (
                    "it is a continued run with a restarted cosine (lr_segments "
                    f"{stored_segments}); pass continue_run=True to resume or load it; otherwise " + hint
                )
            raise CheckpointError(
                f"checkpoint {path} belongs to another run (different {'; '.join(mismatch)}); {hint}"
            )
        state = payload["resume"]
        if not same_config:  # continue_run, and only max_epochs differs
            done = int(state["epoch"])
            if config.max_epochs <= done:
                raise ConfigError(
                    f"checkpoint {path} has trained {done} epochs (max_epochs {stored.max_epochs}): continuing "
                    f"needs max_epochs > {done}, got {config.max_epochs}; a shorter run is another run (train "
                    "it in another run_dir, or with resume=False / hmd train --restart)"
                )
            if payload["finished"] and payload.get("stopped_early", False):
                model, _, meta = load_checkpoint(path, device)  # its patience ran out: it stays stopped
                return TrainResult(
                    model, config, meta["history"], meta["metrics"], path, 0, False, True, True
                )
            if config.lr_schedule == "cosine" and not cosine_restart:
                raise ConfigError(
                    f"checkpoint {path} trained {done} epochs on a cosine schedule over max_epochs "
                    f"{stored.max_epochs}; max_epochs {config.max_epochs} defines another cosine, which those "
                    "epochs did not follow. Pass cosine_restart=True (hmd train --cosine-restart) to train "
                    f"epochs {done + 1}..{config.max_epochs} on a new cosine from lr = {config.lr} (recorded "
                    "in the checkpoint's lr_segments), or train the longer run from scratch (resume=False)"
                )
            stored_segments.append({"start_epoch": done, "max_epochs": config.max_epochs})
            continued = True
        lr_segments = stored_segments
        if payload["finished"] and not continued:
            model, _, meta = load_checkpoint(path, device)
            return TrainResult(
                model,
                config,
                meta["history"],
                meta["metrics"],
                path,
                0,
                False,
                True,
                bool(meta.get("stopped_early", False)),
            )
        model.load_state_dict(state["model_state"], strict=True)
        optimizer.load_state_dict(state["optimizer"])
        shuffle_gen.set_state(state["shuffle_rng"])
        noise_gen.set_state(state["noise_rng"])
        start_epoch, best_loss, bad_epochs = state["epoch"], state["best_loss"], state["bad_epochs"]
        best_state, best_metrics, history = payload["model_state"], payload["metrics"], payload["history"]
        resumed = True
    segment_start = lr_segments[-1]["start_epoch"]

    def validate() -> dict[str, Any]:  # common random numbers: the same generator seed every epoch
        return evaluate_objective(
            model,
            data.validation,
            config,
            torch.Generator().manual_seed(config.seed + 3),
            objective=objective,
        )

    def checkpoint(finished: bool, stopped_early: bool, epoch: int) -> None:
        save_checkpoint(
            path,
            _payload(
                config,
                manifest_hash=manifest_hash,
                decoder_sha=decoder_sha,
                best_state=best_state,
                best_metrics=best_metrics,
                history=history,
                finished=finished,
                stopped_early=stopped_early,
                model=model,
                optimizer=optimizer,
                shuffle_gen=shuffle_gen,
                noise_gen=noise_gen,
                epoch=epoch,
                best_loss=best_loss,
                bad_epochs=bad_epochs,
                lr_segments=lr_segments,
            ),
        )

    epochs = range(start_epoch, config.max_epochs)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=config.max_epochs, initial=start_epoch, desc=f"{config.name} epochs", unit="epoch")
    stopped_early = False
    has_validation = len(data.validation) > 0
    epoch = start_epoch
    for epoch in epochs:
        t0 = time.perf_counter()
        for group in optimizer.param_groups:
            group["lr"] = config.learning_rate(epoch, segment_start)
        model.train()
        sums = {k: 0.0 for k in SCALAR_TERMS}
        n_batches = 0
        batches = data.train.iterate(config.batch_size, shuffle=True, generator=shuffle_gen)
        if progress:
            from tqdm.auto import tqdm

            batches = tqdm(
                batches,
                total=data.train.num_batches(config.batch_size),
                desc=f"epoch {epoch + 1}",
                leave=False,
                unit="batch",
            )
        for batch in batches:
            batch = batch.to(device)
            terms = objective(model, batch, noise_gen)
            optimizer.zero_grad(set_to_none=True)
            terms["loss"].backward()
            if config.grad_clip_norm > 0:
                torch.nn.utils.clip_grad_norm_(params, config.grad_clip_norm)
            optimizer.step()
            for k in SCALAR_TERMS:
                sums[k] += float(terms[k].detach())
            n_batches += 1
            if progress:
                batches.set_postfix(
                    loss=f"{float(terms['loss'].detach()):.1f}",
                    rec=f"{float(terms['reconstruction'].detach()):.1f}",
                    kl=f"{float(terms['kl'].detach()):.2f}",
                    pos_cm=f"{100 * float(terms['position_error']):.2f}",
                )
        train_terms = {k: v / max(n_batches, 1) for k, v in sums.items()}
        if has_validation:
            val_terms = validate()
        else:  # no validation windows: select on the training loss
            val_terms = dict(train_terms)
        entry = {
            "epoch": epoch + 1,
            **_scalars(train_terms, "train_"),
            **_scalars(val_terms, "val_"),
            "lr": config.learning_rate(epoch, segment_start),
            "seconds": time.perf_counter() - t0,
        }
        history.append(entry)
        if val_terms["loss"] < best_loss:
            best_loss, bad_epochs = float(val_terms["loss"]), 0
            best_state, best_metrics = _clone_state(model), {**val_terms, "epoch": epoch + 1}
        else:
            bad_epochs += 1
        stopped_early = config.patience > 0 and bad_epochs >= config.patience
        finished = stopped_early or epoch + 1 >= config.max_epochs
        if path is not None:
            checkpoint(finished, stopped_early, epoch + 1)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(
                val_loss=f"{val_terms['loss']:.1f}", val_pos_cm=f"{100 * val_terms['position_error']:.2f}"
            )
        for cb in callbacks:
            cb(epoch + 1, entry)
        if stopped_early:
            break
    if bar is not None:
        bar.close()
    trained = len(history) - (start_epoch if resumed else 0)
    if not best_metrics:  # max_epochs = 0: the initial weights
        best_metrics = validate() if has_validation else {}
        if path is not None:
            checkpoint(True, False, 0)
    model.load_state_dict(best_state, strict=True)
    model.eval()
    return TrainResult(
        model,
        config,
        history,
        best_metrics,
        path,
        trained,
        resumed,
        False,
        stopped_early,
        continued=continued,
    )


def _payload(
    config,
    *,
    manifest_hash,
    decoder_sha,
    best_state,
    best_metrics,
    history,
    finished,
    stopped_early,
    model,
    optimizer,
    shuffle_gen,
    noise_gen,
    epoch,
    best_loss,
    bad_epochs,
    lr_segments,
) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "config": config.to_dict(),
        "config_hash": config.identity_hash(lr_segments),
        "lr_segments": copy.deepcopy(lr_segments),
        "manifest_hash": manifest_hash,
        "decoder_checkpoint_sha256": decoder_sha,
        "seed": config.seed,
        "code_version": code_version(),
        "model_state": best_state,
        "metrics": best_metrics,
        "history": copy.deepcopy(history),
        "finished": finished,
        "stopped_early": stopped_early,
        "resume": {
            "model_state": _clone_state(model),
            "optimizer": optimizer.state_dict(),
            "shuffle_rng": shuffle_gen.get_state(),
            "noise_rng": noise_gen.get_state().cpu(),
            "epoch": epoch,
            "best_loss": best_loss,
            "bad_epochs": bad_epochs,
        },
    }


def train_or_load(config: RunConfig, data, run_dir: str | Path, progress: bool = False) -> TrainResult:
    """Load ``run_dir/checkpoint.pt`` when it is a finished run of this config and data; otherwise train
    (continuing an unfinished run of the same config and data, replacing a run of another one).

    Meant for notebooks: the first execution trains, the next ones load in a second. A run of another
    ``max_epochs`` is another run here, and so is a cosine run continued with ``cosine_restart`` (it is
    replaced); to train a finished run on for more epochs use ``train(..., continue_run=True)``.
    """
    path = Path(run_dir) / CHECKPOINT_NAME
    if path.exists():
        try:
            payload = read_checkpoint(path)
            same = (
                payload["config_hash"] == config.identity_hash()
                and payload["manifest_hash"] == str(data.manifest_hash)
                and payload.get("decoder_checkpoint_sha256", "") == _decoder_sha(config)
            )
        except CheckpointError:
            same = False  # corrupt or foreign: retrain over it
        return train(config, data, run_dir, progress=progress, resume=same)
    return train(config, data, run_dir, progress=progress)
