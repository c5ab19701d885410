"""One configuration type for any training run: :class:`RunConfig`, read from TOML, overridable from the CLI.

A TOML file holds the fields of :class:`RunConfig` as flat top-level keys (see ``configs/``)::

    setting = 1
    latent_dim = 30
    beta = 0.01

Unknown keys, values of the wrong type and out-of-range values raise :class:`hmdlib.errors.ConfigError`
naming the file (or ``--set``) and the field.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib  # type: ignore[no-redef]

from hmdlib.data.augment import check_levers
from hmdlib.errors import ConfigError
from hmdlib.skeleton import HEAD_AND_HANDS

__all__ = ["RunConfig", "SETTINGS", "load_config", "parse_override", "PAPER_GRID", "check_path_name"]

SETTINGS = {
    0: "full body at t -> full body at t (decoder pre-training)",
    1: "head + hands at t -> full body at t",
    2: "head + hands over t-15..t -> full body at t",
    3: "as 1, with model 0's decoder frozen",
    4: "as 2, with model 0's decoder frozen",
}
"""The five settings of Section 4."""

PAPER_GRID = {"latent_dim": (15, 30, 60), "num_blocks": (3, 6), "beta": (1e-4, 0.01, 0.1, 1.0, 5.0)}
"""The hyperparameter grid of Section 5.2."""

_ACTIVATIONS = ("relu", "elu", "silu", "gelu")
_NORMALIZATIONS = ("none", "layer")
_FRAMES = ("pelvis", "headset")
_SOURCES = ("synthetic", "real")
_DEVICES_PREFIX = ("auto", "cpu", "cuda", "mps")
_LIKELIHOODS = ("full_body", "head_and_hands")
_OBJECTIVES = ("elbo", "posterior_matching", "matched_variance")
_LR_SCHEDULES = ("constant", "cosine")


def check_path_name(value: str, what: str = "name") -> str:
    """``value`` when it can be one component of a path below a folder the user named (a run folder
    ``runs/<name>``, a result file ``<label>.json``); raises :class:`ConfigError` naming ``what`` otherwise.

    Refused: an empty or all-blank name, ``.`` and ``..`` and any name containing ``..``, a path separator
    (``/``, ``\\``, the system's own), a NUL or other control character. A name from an untrusted source (a
    downloaded checkpoint's config) can then not write outside the folder it is joined to.
    """
    if not isinstance(value, str):
        raise ConfigError(f"{what}: expected a string, got {type(value).__name__}")
    why = _path_name_problem(value)
    if why is not None:
        raise ConfigError(f"{what} {value!r} {why}")
    return value


def _path_name_problem(value: str) -> str | None:
    if not value.strip():
        return "is empty"
    if ".." in value or value == ".":
        return "contains '..' (or is '.'): a name must not lead out of its folder"
    if any(sep in value for sep in {"/", "\\", os.sep, os.altsep or "/"}):
        return "contains a path separator: a name is one folder or file name, not a path"
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in value):
        return "contains a control character"
    return None


# what _validate checks field by field: the allowed values of the fields with a fixed set of choices, and
# lower bounds ((fields, ">=" or ">", bound), in the order they are checked)
_CHOICES = {
    "setting": sorted(SETTINGS),
    "likelihood": _LIKELIHOODS,
    "lr_schedule": _LR_SCHEDULES,
    "objective": _OBJECTIVES,
    "activation": _ACTIVATIONS,
    "normalization": _NORMALIZATIONS,
    "frame": _FRAMES,
    "data_source": _SOURCES,
}
_BOUNDS = (
    (("latent_dim", "hidden_dim", "sequence_channels", "batch_size", "num_samples", "frame_step"), ">=", 1),
    (("num_blocks", "max_epochs", "patience"), ">=", 0),
    (("history",), ">=", 2),
    (("lr", "sigma_translation", "sigma_rotation", "data_minutes"), ">", 0),
    (("beta", "weight_decay", "grad_clip_norm"), ">=", 0),
)
_PROBABILITIES = ("dropout_rate", "dropout_both_hands", "dropout_head_only")

# fields that change where/how a run executes, not what it computes
RUNTIME_FIELDS = ("device",)

ELBO_ONLY_FIELDS = ("beta", "num_samples", "likelihood")
"""Fields that only Eq. (7) reads: posterior matching ignores them (and they leave its identity hash)."""

ADDED_FIELDS = {
    "likelihood": "full_body",
    "objective": "elbo",
    "lr_schedule": "constant",
    "input_mask": False,
    "dropout_rate": 0.0,
    "dropout_both_hands": 0.25,
    "dropout_head_only": 0.0,
    "augment": [],
}
"""Fields added after the first release, with their defaults: :meth:`RunConfig.identity_hash` includes one only
when it differs from its default, so every run configured before it existed keeps its identity (its cache
entries and finished sweep runs stay valid)."""


@dataclass(frozen=True)
class RunConfig:
    """Everything that defines a training run of one of the five models.

    Model (Section 5.2): ``setting`` in {0..4} (Section 4), ``latent_dim`` d, ``num_blocks`` n (the same in
    encoder and decoder), ``hidden_dim`` (256 in the paper), ``sequence_channels`` (channels of the sequence
    encoder's convolutions), ``history`` (T = 16 frames for settings 2 and 4), ``activation``,
    ``normalization``, ``predict_root_translation`` (3 extra decoder outputs, see docs/models.md),
    ``frame_step`` (per-frame models train on every k-th frame of each window, ending at the last: with
    the data's window stride of 4, k = 4 sees every frame about once per epoch instead of 4 times).

    Objective (Eq. 7): ``beta``, ``num_samples`` S, ``sigma_translation`` s1 (m), ``sigma_rotation`` s2 (rad),
    ``likelihood``: the joints of ``log p(x | z)``. ``"full_body"`` (the paper's: all 22) or, for settings 3
    and 4 only (frozen decoder), ``"head_and_hands"`` (ours): the likelihood of the observed joints alone, so
    that with beta = 1 the encoder fits the posterior ``p(z | head, hands)`` of model 0's generative model
    (prior N(0, I), frozen decoder) instead of regressing the full body; docs/models.md.
    ``objective``: ``"elbo"`` (Eq. 7, the paper's) or, for settings 3 and 4 (ours,
    :mod:`hmdlib.objective.posterior_matching`), ``"posterior_matching"``: fit the encoder to model 0's
    full-body posteriors ``q_0(z | x)`` from ``decoder_checkpoint`` by ``KL(q_0 || q)``, so that its spread
    is the ambiguity of the body given the headset; or ``"matched_variance"``: the mean by
    ``-log p(x | G(mu))`` (all 22 joints), the variance by posterior matching with the mean held fixed.
    Both ignore ``beta``, ``num_samples`` and ``likelihood`` (:data:`ELBO_ONLY_FIELDS`), and their ``loss``
    is not a negative ELBO: compare validation losses within one objective only.

    Optimisation: ``lr``, ``batch_size``, ``max_epochs``, ``patience`` (epochs without a better validation
    loss before stopping; 0 disables early stopping), ``weight_decay``, ``grad_clip_norm`` (0 = off),
    ``lr_schedule``: ``"constant"`` or ``"cosine"`` (epoch e of E trains at
    ``lr (1 + cos(pi e / E)) / 2``, from ``lr`` down towards 0 at ``max_epochs``; :func:`learning_rate`; a
    run continued to a larger ``max_epochs`` restarts the cosine only on request, see
    :func:`hmdlib.training.train`), ``seed``.

    Lost trackers (ours; docs/headset.md, "Lost trackers"): ``input_mask``, the encoder reads a per-frame
    validity mask of head and hands (settings 1-4; :mod:`hmdlib.models.input_mask`); training then drops
    hands at random (:mod:`hmdlib.training.dropout`): ``dropout_head_only``, the probability that an example
    loses both hands over its whole history (head-only input), ``dropout_rate``, the probability that one
    of the others has a run of lost frames, of both hands with probability ``dropout_both_hands``, else of
    the left or the right one. Both need ``input_mask``.

    Data: ``data_source`` ("synthetic" or "real"), ``data_minutes`` and ``data_seed`` (synthetic),
    ``data_paths`` (real), ``augment`` (real: levers of :mod:`hmdlib.data.augment` applied to the training
    clips, e.g. ``["mirror", "speed:1.25"]``), ``frame`` ("pelvis" or "headset").

    ``decoder_checkpoint``: a setting-0 checkpoint whose decoder settings 3 and 4 load and freeze (and whose
    encoder is the teacher of posterior matching). Setting 0 may name one too, of any setting (ours): it then
    freezes that run's decoder and trains only the full-body encoder, the posterior ``q(z | x)`` of another
    model's generative model, so that a setting-3/4 run on it recalibrates a model 1 or 2 (docs/models.md,
    "Recalibrating models 1 and 2").
    ``device``: "auto" (CUDA when present, else CPU), "cpu", "cuda", "cuda:1", ...
    """

    name: str = "run"
    setting: int = 1
    latent_dim: int = 30
    num_blocks: int = 3
    hidden_dim: int = 256
    sequence_channels: int = 128
    history: int = 16
    frame_step: int = 4
    activation: str = "elu"
    normalization: str = "layer"
    predict_root_translation: bool = True
    beta: float = 0.01
    num_samples: int = 1
    sigma_translation: float = 0.02
    sigma_rotation: float = 0.1
    likelihood: str = "full_body"
    objective: str = "elbo"
    lr: float = 1e-3
    batch_size: int = 256
    max_epochs: int = 100
    patience: int = 10
    weight_decay: float = 0.0
    grad_clip_norm: float = 0.0
    lr_schedule: str = "constant"
    seed: int = 0
    data_source: str = "synthetic"
    data_minutes: float = 30.0
    data_seed: int = 0
    data_paths: tuple[str, ...] = field(default_factory=tuple)
    augment: tuple[str, ...] = field(default_factory=tuple)
    frame: str = "pelvis"
    input_mask: bool = False
    dropout_rate: float = 0.0
    dropout_both_hands: float = 0.25
    dropout_head_only: float = 0.0
    decoder_checkpoint: str = ""
    device: str = "auto"

    def __post_init__(self):
        self._validate("RunConfig")

    # ---- validation -------------------------------------------------------------------------------------
    def _validate(self, origin: str) -> None:
        def bad(name: str, why: str) -> ConfigError:
            return ConfigError(f"{origin}: field {name!r} = {getattr(self, name)!r}: {why}")

        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            kind = _field_kind(f)
            if kind is bool and not isinstance(value, bool):
                raise bad(f.name, "expected true or false")
            if kind is int and (isinstance(value, bool) or not isinstance(value, int)):
                raise bad(f.name, "expected an integer")
            if kind is float and (isinstance(value, bool) or not isinstance(value, (int, float))):
                raise bad(f.name, "expected a number")
            if kind is float and not math.isfinite(float(value)):
                raise bad(f.name, "expected a finite number")
            if kind is str and not isinstance(value, str):
                raise bad(f.name, "expected a string")
            if kind is tuple and not (
                isinstance(value, (tuple, list)) and all(isinstance(v, str) for v in value)
            ):
                raise bad(f.name, "expected a list of strings")
        for name, choices in _CHOICES.items():
            if getattr(self, name) not in choices:
                raise bad(name, f"must be one of {choices}")
        for names, op, bound in _BOUNDS:
            for name in names:
                value = getattr(self, name)
                if not (value > bound if op == ">" else value >= bound):
                    raise bad(name, f"must be {op} {bound}")
        if self.decoder_checkpoint and self.setting in (1, 2):
            raise bad(
                "decoder_checkpoint",
                f"setting {self.setting} trains its own decoder; only settings 3, 4 (model 0's decoder) and 0 "
                "(a full-body encoder for another run's decoder) load one",
            )
        if self.likelihood != "full_body" and self.setting not in (3, 4):
            raise bad(
                "likelihood",
                "only settings 3 and 4 (a headset encoder on a frozen decoder) can drop joints from the "
                "likelihood: a trained decoder would never learn the joints left out, and a full-body "
                "encoder (setting 0) is fitted to the whole body",
            )
        if self.objective != "elbo" and self.likelihood != "full_body":
            raise bad("likelihood", f"is a field of the ELBO; objective {self.objective!r} does not use it")
        if self.objective != "elbo" and self.setting not in (3, 4):
            raise bad(
                "objective",
                "posterior matching needs model 0's encoder and decoder: settings 3 and 4 only",
            )
        for name in _PROBABILITIES:
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise bad(name, "is a probability: must be in [0, 1]")
        if self.input_mask and self.setting == 0:
            raise bad("input_mask", "setting 0 encodes the full body; only settings 1-4 take a validity mask")
        for name in ("dropout_rate", "dropout_head_only"):
            if getattr(self, name) > 0 and not self.input_mask:
                raise bad(name, "drops tracked joints in training: needs input_mask = true")
        problem = _path_name_problem(self.name)
        if problem is not None:
            raise bad("name", f"not usable as a run folder name: {problem}")
        if self.data_source == "real" and not self.data_paths:
            raise bad("data_paths", 'data_source = "real" needs at least one path')
        if self.augment:
            if self.data_source != "real":
                raise bad("augment", "augments real training clips (data_source = \"real\"); the synthetic world has its own factors")
            try:
                check_levers(self.augment)
            except ConfigError as error:
                raise bad("augment", str(error).removeprefix("augment: ")) from None
        if not self.device.startswith(_DEVICES_PREFIX):
            raise bad("device", f"must start with one of {_DEVICES_PREFIX}")

    # ---- properties of the setting ----------------------------------------------------------------------
    @property
    def is_sequence_model(self) -> bool:
        """Settings 2 and 4 encode a history of ``history`` frames."""
        return self.setting in (2, 4)

    @property
    def has_frozen_decoder(self) -> bool:
        """Settings 3 and 4 reuse model 0's decoder, frozen; setting 0 with a ``decoder_checkpoint`` freezes
        that run's decoder."""
        return self.setting in (3, 4) or (self.setting == 0 and bool(self.decoder_checkpoint))

    @property
    def likelihood_joints(self) -> tuple[int, ...] | None:
        """The joints summed in ``log p(x | z)``: None for all 22, else the head and hands."""
        return None if self.likelihood == "full_body" else HEAD_AND_HANDS

    # ---- (de)serialisation ------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Plain dict of all fields (tuples as lists), JSON- and TOML-friendly."""
        out = dataclasses.asdict(self)
        out["data_paths"] = list(self.data_paths)
        out["augment"] = list(self.augment)
        return out

    @classmethod
    def from_dict(cls, values: dict[str, Any], origin: str = "RunConfig") -> RunConfig:
        """Build from a dict; unknown keys raise ConfigError naming ``origin``."""
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(values) - known)
        if unknown:
            raise ConfigError(f"{origin}: unknown field(s) {unknown}; known fields: {sorted(known)}")
        values = dict(values)
        for name in ("data_paths", "augment"):
            if name in values and isinstance(values[name], list):
                values[name] = tuple(values[name])
        for f in dataclasses.fields(cls):  # TOML writes 1 for 1.0; accept ints for float fields
            if f.name in values and _field_kind(f) is float and type(values[f.name]) is int:
                values[f.name] = float(values[f.name])
        obj = cls.__new__(cls)
        for f in dataclasses.fields(cls):
            default = f.default if f.default is not dataclasses.MISSING else f.default_factory()
            object.__setattr__(obj, f.name, values.get(f.name, default))
        obj._validate(origin)
        return obj

    @classmethod
    def from_toml(cls, path: str | Path) -> RunConfig:
        """Read a TOML file of flat ``key = value`` fields. Raises ConfigError naming the file."""
        path = Path(path)
        try:
            with path.open("rb") as fh:
                values = tomllib.load(fh)
        except FileNotFoundError:
            raise ConfigError(f"config file {path} does not exist") from None
        except IsADirectoryError:
            raise ConfigError(f"config file {path} is a directory, not a TOML file") from None
        except OSError as exc:
            raise ConfigError(f"config file {path} cannot be read ({exc.strerror or exc})") from None
        except UnicodeDecodeError as exc:
            raise ConfigError(f"config file {path} is not UTF-8 text ({exc.reason})") from None
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"config file {path} is not valid TOML: {exc}") from None
        nested = [k for k, v in values.items() if isinstance(v, dict)]
        if nested:
            raise ConfigError(f"config file {path}: tables {nested} are not supported; use flat keys")
        return cls.from_dict(values, origin=f"config file {path}")

    def with_overrides(self, overrides: list[str] | dict[str, Any], origin: str = "--set") -> RunConfig:
        """A copy with fields replaced: ``["beta=0.1", "latent_dim=30"]`` (values in TOML syntax) or a dict."""
        if not isinstance(overrides, dict):
            overrides = dict(parse_override(item) for item in overrides)
        return RunConfig.from_dict({**self.to_dict(), **overrides}, origin=origin)

    def replace(self, **changes: Any) -> RunConfig:
        """``dataclasses.replace`` with validation."""
        return self.with_overrides(changes, origin="RunConfig.replace")

    def learning_rate(self, epoch: int, segment_start: int = 0) -> float:
        """The learning rate of (0-based) ``epoch`` under ``lr_schedule``: stateless, so a resumed run agrees.

        ``segment_start``: the first epoch of the cosine segment that ``epoch`` belongs to (0 for a run trained
        in one go). A run continued to a larger ``max_epochs`` with ``cosine_restart``
        (:func:`hmdlib.training.train`) trains its new epochs on a fresh cosine from ``lr`` at epoch
        ``segment_start`` down towards 0 at ``max_epochs``: ``lr (1 + cos(pi (e - s) / (E - s))) / 2``.
        """
        if self.lr_schedule == "constant" or self.max_epochs <= segment_start:
            return self.lr
        span = self.max_epochs - segment_start
        return self.lr * 0.5 * (1.0 + math.cos(math.pi * (epoch - segment_start) / span))

    def identity_values(self, ignore: tuple[str, ...] = ()) -> dict[str, Any]:
        """The fields :meth:`identity_hash` hashes (all but :data:`RUNTIME_FIELDS`, :data:`ELBO_ONLY_FIELDS`
        under another objective, and :data:`ADDED_FIELDS` at their defaults), less ``ignore``."""
        unused = ELBO_ONLY_FIELDS if self.objective != "elbo" else ()
        return {
            k: v
            for k, v in self.to_dict().items()
            if k not in RUNTIME_FIELDS
            and k not in unused
            and k not in ignore
            and not (k in ADDED_FIELDS and v == ADDED_FIELDS[k])
        }

    def identity_differences(self, other: RunConfig, ignore: tuple[str, ...] = ()) -> list[str]:
        """The names of the fields (of :meth:`identity_values`, less ``ignore``) in which ``other`` computes
        something else than this config, sorted; empty when the two are the same run."""
        ours, theirs = self.identity_values(ignore), other.identity_values(ignore)
        return sorted(k for k in set(ours) | set(theirs) if ours.get(k, _ABSENT) != theirs.get(k, _ABSENT))

    def identity_hash(self, lr_segments: list[dict[str, int]] | None = None) -> str:
        """SHA-256 of the fields that define what is computed (all but :data:`RUNTIME_FIELDS`, and
        :data:`ELBO_ONLY_FIELDS` under another objective, so that a beta sweep of such runs is one run).

        ``max_epochs`` is part of it: a 20-epoch and a 40-epoch run are different runs (a cache entry, a sweep
        row). ``lr_segments``: the learning-rate segments a checkpoint records (:func:`hmdlib.training.train`,
        continuing a run). A cosine run continued with a restarted cosine did not train on this config's one
        cosine over ``max_epochs``, so its segments enter the hash and the run is never taken for a run trained
        in one go; under a constant schedule, and for the one segment of a run trained in one go, they leave the
        hash unchanged (a continued constant-lr run computes what the one-go run computes).
        """
        values = self.identity_values()
        if lr_segments is not None and self.lr_schedule != "constant":
            segments = [[int(s["start_epoch"]), int(s["max_epochs"])] for s in lr_segments]
            if segments != [[0, self.max_epochs]]:
                values["lr_segments"] = segments
        return hashlib.sha256(json.dumps(values, sort_keys=True).encode()).hexdigest()


_ABSENT = object()


def _field_kind(f: dataclasses.Field) -> type:
    t = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
    if t.startswith("tuple"):
        return tuple
    return {"int": int, "float": float, "str": str, "bool": bool}[t]


def parse_override(item: str) -> tuple[str, Any]:
    """``"key=value"`` -> ``(key, value)``; the value is read as TOML (``0.1``, ``true``, ``"x"``, ``[..]``),
    falling back to a bare string (``frame=headset``)."""
    if "=" not in item:
        raise ConfigError(f"--set {item!r}: expected key=value")
    key, raw = (s.strip() for s in item.split("=", 1))
    if not key:
        raise ConfigError(f"--set {item!r}: empty key")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    return key, value


def load_config(path: str | Path | None = None, overrides: list[str] | None = None) -> RunConfig:
    """The defaults, updated by the TOML file at ``path`` (if any), then by ``overrides`` (``key=value``)."""
    config = RunConfig.from_toml(path) if path is not None else RunConfig()
    return config.with_overrides(overrides or [])
