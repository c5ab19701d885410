"""The shipped-model format: one weights file and one manifest per course model, verified when loaded.

A shipped model ``NAME`` is two files in :data:`WEIGHTS_DIR` (package data, so a non-editable install has them):

* ``NAME.pt``: ``{"format", "name", "kind", "config", "state", "decoder_from"}``, read with
  ``torch.load(weights_only=True)``. ``state`` holds only the weights the run trained: a model that froze
  model 0's decoder (settings 3 and 4) names it in ``decoder_from`` and loads it from that model's file, so
  the shared decoder is stored once.
* ``NAME.json``: the manifest: the config, the SHA-256 of ``NAME.pt`` (checked on every load: a flipped
  byte is an error, never a silently different model), the world it was trained on with its
  :func:`world_fingerprint`, the data manifest hash, the code version, epochs, wall time, the validation
  curve and the test metrics (:func:`course_metrics`), which ``tests/test_course_shipped.py`` recomputes.

The world is regenerated on the user's machine. Its last bits may differ from the development machine's
(other CPU, BLAS, numpy), so a shipped model is matched to the world by :func:`world_fingerprint`, compared
with a relative tolerance (:data:`FINGERPRINT_RTOL`), never by the exact data hash; a world outside the
tolerance is an error that says so, never a silent retrain.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import torch

from hmdlib.atomic_write import atomic_open, atomic_write_text
from hmdlib.errors import CheckpointError
from hmdlib.evaluation.metrics import evaluate_poses, per_joint_errors
from hmdlib.models.predict import predict
from hmdlib.skeleton import HEAD_AND_HANDS
from hmdlib.training.checkpoint import file_sha256

__all__ = [
    "WEIGHTS_DIR",
    "weights_dir",
    "SHIPPED_FORMAT",
    "FINGERPRINT_RTOL",
    "CourseModelError",
    "world_fingerprint",
    "windows_fingerprint",
    "check_world",
    "course_metrics",
    "half_precision",
    "write_shipped",
    "read_manifest",
    "read_weights",
]

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
"""The shipped models, package data. ``$HMD_COURSE_WEIGHTS`` names another folder (``hmd course train --out``)."""


def weights_dir(folder: str | Path | None = None) -> Path:
    """``folder``, else ``$HMD_COURSE_WEIGHTS``, else :data:`WEIGHTS_DIR`."""
    return Path(folder or os.environ.get("HMD_COURSE_WEIGHTS") or WEIGHTS_DIR)


SHIPPED_FORMAT = "hmdlib-course-model/1"
FINGERPRINT_RTOL = 1e-4
"""Relative tolerance of the world's float statistics: far above float32 round-off of sums over the world
(about 1e-7 relative), far below any real change of the generator (a changed motion moves them by 1e-3 or more)."""

START_FRAME = 15  # metrics from the first frame with a full 16-frame history, as notebook 04 reports them


class CourseModelError(CheckpointError):
    """A shipped course model is missing, corrupt, or does not fit the world it is used with."""


# ---- the world ----------------------------------------------------------------------------------------------
def world_fingerprint(data) -> dict[str, Any]:
    """Counts (exact) and float64 statistics (compared with a tolerance) of each split of a ``PreparedData``.

    Returns ``{split: {"windows", "frames", "sequences", "length", "translation_sum", "translation_abs",
    "rotation_abs"}}``: the sums over every frame of the joint positions (m), their absolute values, and the
    absolute values of the local rotation matrices' entries.
    """
    return {split: windows_fingerprint(data.split(split)) for split in ("train", "validation", "test")}


def windows_fingerprint(w) -> dict[str, Any]:
    """The fingerprint of one split (a ``MotionWindows``): the entries of :func:`world_fingerprint`."""
    t = w.global_poses[..., :3, 3].double()
    return {
        "windows": len(w),
        "frames": int(w.global_poses.shape[0]),
        "sequences": len(w.sequence_names),
        "length": int(w.length),
        "translation_sum": float(t.sum()),
        "translation_abs": float(t.abs().sum()),
        "rotation_abs": float(w.local_rotations.double().abs().sum()),
    }


def check_world(expected: dict[str, Any], data, what: str, rtol: float = FINGERPRINT_RTOL) -> None:
    """Raise CourseModelError naming ``what`` when ``data`` is not the world of the fingerprint ``expected``
    (counts equal, statistics within ``rtol`` relative, of the larger of the two values)."""
    actual = {split: windows_fingerprint(data.split(split)) for split in expected}
    problems = []
    for split, stats in expected.items():
        for key, value in stats.items():
            got = actual.get(split, {}).get(key)
            if isinstance(value, int):
                ok = got == value
            else:
                ok = got is not None and math.isclose(got, value, rel_tol=rtol, abs_tol=rtol)
            if not ok:
                problems.append(f"{split}.{key}: expected {value!r}, got {got!r}")
    if problems:
        raise CourseModelError(
            f"{what} was trained on another world than this one ({'; '.join(problems[:4])}). The synthetic "
            "generator or its preprocessing changed: retrain the course models (`hmd course train`) or "
            "install the hmdlib version they came with"
        )


# ---- metrics -------------------------------------------------------------------------------------------------
CHECK_STRIDE = 16
"""``check_metrics`` use every 16th test window: windows start every 4 frames and span 64, so these cover the
test frames about once, at a sixteenth of the cost of ``test_metrics`` (all windows)."""


@torch.no_grad()
def course_metrics(predictor, data, stride: int = 1) -> dict[str, float]:
    """Test-split metrics of a course model or baseline, as notebook 04 reports them (frames >= 15).

    predictor: an ``HmdVAE`` (posterior mean, per-frame canonical inputs) or a fitted baseline;
    stride: every ``stride``-th test window (1: all). Returns Eq. (8)-(12) of
    :func:`~hmdlib.evaluation.evaluate_poses` (cm, cm/s, ...) plus ``head_hands_position_error_cm``: the
    error on the observed joints (head and both wrists).
    """
    test = data.test if stride == 1 else data.test.subset(torch.arange(0, len(data.test), stride))
    truth = torch.cat([b.global_poses for b in test.iterate(256, shuffle=False)])
    pred = predictor.predict(test) if hasattr(predictor, "fit") else predict(predictor, test)
    metrics = evaluate_poses(pred, truth, fps=test.fps, start_frame=START_FRAME)
    per_joint = per_joint_errors(pred, truth, fps=test.fps, start_frame=START_FRAME)["position_cm"]
    metrics["head_hands_position_error_cm"] = float(per_joint[list(HEAD_AND_HANDS)].mean())
    return {k: float(v) for k, v in metrics.items()}


# ---- files ---------------------------------------------------------------------------------------------------
def half_precision(state):
    """``state`` (nested dicts of tensors) with its float32 tensors stored as float16.

    The shipped weights are float16 on disk (the 20 runs fit the course's 25 MB budget) and float32 in the
    model after loading; a manifest's metrics are those of the model as loaded, rounded weights included.
    """
    if isinstance(state, dict):
        return {k: half_precision(v) for k, v in state.items()}
    if isinstance(state, torch.Tensor) and state.dtype == torch.float32:
        return state.half()
    return state


def write_shipped(
    out_dir: str | Path, name: str, kind: str, state: dict, manifest: dict, **payload: Any
) -> tuple[Path, Path]:
    """Write ``NAME.pt`` (weights) then ``NAME.json`` (manifest with the weights' SHA-256), each atomically.

    The manifest is written last: a model whose manifest exists is complete, and its hash names its weights.
    """
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    weights = out_dir / f"{name}.pt"
    blob = {"format": SHIPPED_FORMAT, "name": name, "kind": kind, "state": state, **payload}
    with atomic_open(weights) as fh:
        torch.save(blob, fh)
    manifest = {
        "format": SHIPPED_FORMAT,
        "name": name,
        "kind": kind,
        **manifest,
        "sha256": file_sha256(weights),
    }
    text = json.dumps(manifest, indent=1, sort_keys=True, default=float) + "\n"
    return weights, atomic_write_text(out_dir / f"{name}.json", text)


def read_manifest(name: str, folder: str | Path | None = None) -> dict[str, Any]:
    """The manifest of shipped model ``name``. Raises CourseModelError when it is missing or unreadable."""
    path = weights_dir(folder) / f"{name}.json"
    if not path.is_file():
        raise CourseModelError(
            f"course model {name!r} is not shipped in {path.parent} (no {path.name}); "
            "train it with `hmd course train`"
        )
    try:
        manifest = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CourseModelError(f"course manifest {path} cannot be read: {exc}") from None
    if not isinstance(manifest, dict) or manifest.get("format") != SHIPPED_FORMAT:
        raise CourseModelError(f"course manifest {path} is not of format {SHIPPED_FORMAT!r}")
    return manifest


def read_weights(name: str, folder: str | Path | None = None) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(manifest, payload)`` of shipped model ``name``, the weights checked against the manifest's SHA-256."""
    manifest = read_manifest(name, folder)
    path = weights_dir(folder) / f"{name}.pt"
    if not path.is_file():
        raise CourseModelError(f"course model {name!r}: weights file {path} is missing")
    digest = file_sha256(path)
    if digest != manifest.get("sha256"):
        raise CourseModelError(
            f"course model {name!r}: {path} does not match its manifest (SHA-256 {digest[:12]}..., "
            f"manifest {str(manifest.get('sha256'))[:12]}...): the file is corrupt or from another build"
        )
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # hash matched, so this is a format problem, not corruption
        raise CourseModelError(f"course model {name!r}: {path} cannot be read ({exc})") from None
    if (
        not isinstance(payload, dict)
        or payload.get("format") != SHIPPED_FORMAT
        or payload.get("name") != name
    ):
        raise CourseModelError(f"course model {name!r}: {path} is not a {SHIPPED_FORMAT} file of that name")
    return manifest, payload
