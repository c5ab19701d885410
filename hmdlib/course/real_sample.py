"""The real-motion sample of the course (notebook 07): real clips and the models trained on real motion.

    from hmdlib.course import load_real_sample
    sample = load_real_sample()             # the repository's real_sample/ folder, checked
    sample.sets["bandai"], sample.sets["cmu"]   # EvaluationSets: every 64-frame window of the shipped clips
    sample.models["model4"], sample.models["mlp16"]

The folder (:data:`~hmdlib.course.recipe.REAL_SAMPLE_DIR`, ``$HMD_REAL_SAMPLE``) is not package data: its
clips and models are under the licences of the motion they come from (real_sample/README.md), so it lives in
the repository beside the package. It holds

* ``bandai/``: the 24 clips of the Bandai Namco test split the ``real_*`` models never saw in training
  (``prepare_real(["bandai"])``, 5 % of the sequences held out, seed 0), CC BY-NC 4.0;
* ``cmu/``: three CMU clips (other people, another studio), never seen;
* ``models/``: the ``real_*`` runs of :func:`~hmdlib.course.course_runs`, trained by ``hmd course train`` on
  the Bandai training split of ``../shared/data``.

:func:`load_real_sample` checks that the Bandai clips are the models' test split (the fingerprint of the
windows against the one each manifest recorded, so its test metrics are reproducible here), besides the
weights' SHA-256 that every shipped model checks.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hmdlib.course.loading import load_course_model
from hmdlib.course.recipe import REAL_SAMPLE_DIR, course_runs, real_models_dir
from hmdlib.course.shipped import CHECK_STRIDE, CourseModelError, check_world, course_metrics, read_manifest

__all__ = ["REAL_SETS", "RealSample", "load_real_sample"]

REAL_SETS = {
    "bandai": "Bandai Namco, the models' held-out test split (new trials of familiar people and motions)",
    "cmu": "CMU, three clips of other people and motions, from another studio (never seen)",
}
"""The sample's test sets, by folder name."""

@dataclass
class RealSample:
    """The shipped real clips as test sets, and the ``real_*`` runs by their names without ``real_``
    (``"model0"`` ... ``"model4"``, ``"model4_matched_variance"``: ``HmdVAE``; ``"mlp16"``, ``"mean"``: fitted
    baselines), with their manifests."""

    folder: Path
    sets: dict[str, Any]
    models: dict[str, Any]
    manifests: dict[str, dict]

    def check_metrics(self) -> float:
        """Recompute every model's ``check_metrics`` (every 16th window of the Bandai clips, the manifest's
        protocol: :func:`~hmdlib.course.course_metrics`) and return the largest relative difference from its
        manifest. Raises CourseModelError for a metric that is missing or not finite."""
        worst = 0.0
        test = _TestOnly(self.sets["bandai"].windows)
        for name, manifest in self.manifests.items():
            got = course_metrics(self.models[name], test, CHECK_STRIDE)
            for key, expected in manifest["check_metrics"].items():
                value = got.get(key)
                if value is None or not math.isfinite(value):
                    raise CourseModelError(f"real model {name!r}: metric {key} not reproduced (got {value})")
                worst = max(worst, abs(value - expected) / max(abs(expected), 1e-9))
        return worst


class _TestOnly:
    """A set's windows where :func:`check_world` expects a prepared dataset (only its test split exists)."""

    def __init__(self, windows):
        self.windows = self.test = windows

    def split(self, name: str):
        if name != "test":
            raise KeyError(name)
        return self.windows


def _check_test_split(manifest: dict, windows, name: str) -> None:
    expected = {"test": manifest["world"]["fingerprint"]["test"]}
    probe = _TestOnly(windows)
    try:
        check_world(expected, probe, f"real model {name!r}")
    except CourseModelError as exc:
        raise CourseModelError(
            f"the Bandai clips of the real sample are not the test split real model {name!r} was scored on: {exc}"
        ) from None


def load_real_sample(folder: str | Path | None = None, frame: str = "pelvis") -> RealSample:
    """The real sample in ``folder`` (default :data:`~hmdlib.course.recipe.REAL_SAMPLE_DIR`).

    frame: the canonical frame of the test windows; the shipped models are trained in ``"pelvis"`` (the
    paper's frame), so that is the only frame their inputs fit.
    Raises CourseModelError when the folder, a clip folder or a model is missing, a file is corrupt, or the
    Bandai clips are not the models' test split.
    """
    from hmdlib.evaluation.evaluation_sets import import_test_windows

    folder = Path(folder) if folder is not None else REAL_SAMPLE_DIR
    if not folder.is_dir():
        raise CourseModelError(
            f"real sample: {folder} is not a folder. It ships with the hmdlib repository (real_sample/), not "
            "with the installed package; clone the repository or set $HMD_REAL_SAMPLE"
        )
    for name in REAL_SETS:
        if not (folder / name).is_dir():
            raise CourseModelError(f"real sample: {folder / name} is missing")
    sets = {name: import_test_windows([folder / name], name=name, frame=frame) for name in REAL_SETS}
    models_dir = real_models_dir(folder / "models")
    runs = [n for n in course_runs() if n.startswith("real_")]
    manifests = {n: read_manifest(n, models_dir) for n in runs}
    for n, m in manifests.items():
        if m["world"].get("frame") != frame:
            raise CourseModelError(
                f"real model {n!r} was trained in the {m['world'].get('frame')!r} frame, not {frame!r}"
            )
        _check_test_split(m, sets["bandai"].windows, n)
    models = {n.removeprefix("real_"): load_course_model(n, folder=models_dir) for n in runs}
    return RealSample(folder, sets, models, {n.removeprefix("real_"): m for n, m in manifests.items()})
