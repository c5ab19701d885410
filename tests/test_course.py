"""The course's shipped models: the recipe, the file format, and every shipped model against its manifest."""

from __future__ import annotations

import copy
import json

import pytest
import torch

from hmdlib.course import (
    WEIGHTS_DIR,
    CourseModelError,
    check_shipped,
    check_world,
    course_runs,
    load_course_model,
    read_manifest,
    shipped_names,
    world_fingerprint,
)
from hmdlib.course.recipe import WORLDS, CourseRun, _export, package_runs
from hmdlib.course.shipped import CHECK_STRIDE, course_metrics, half_precision
from hmdlib.data import prepare_synthetic
from hmdlib.errors import ConfigError
from hmdlib.evaluation import MLPRegressorBaseline
from hmdlib.training import train_or_load

SHIPPED = shipped_names(WEIGHTS_DIR)


# ---- the recipe ---------------------------------------------------------------------------------------------
def test_the_recipe_lists_every_model_a_notebook_loads():
    runs = course_runs()
    assert [runs[f"model{s}"].config.setting for s in range(5)] == [0, 1, 2, 3, 4]
    assert {runs[f"model{s}"].decoder_from for s in (3, 4)} == {"model0"}
    assert runs["model4_posterior_matching"].config.objective == "posterior_matching"
    assert runs["model4_matched_variance"].config.objective == "matched_variance"
    assert runs["mlp16"].kind == "mlp" and runs["mlp16"].options["history"] == 16
    betas0 = sorted(r.config.beta for n, r in runs.items() if n.startswith("beta_model0"))
    betas1 = sorted(r.config.beta for n, r in runs.items() if n.startswith("beta_model1"))
    assert betas0 == [1e-4, 0.01, 0.1, 1.0, 5.0, 50.0, 500.0] and betas1 == [1e-4, 0.01, 0.1, 1.0, 5.0]
    assert all(r.world in WORLDS for r in runs.values())
    assert WORLDS["course"]["minutes"] >= 60  # a world big enough to learn from (issue 10)


def test_unknown_runs_and_config_dirs_are_clear_errors(tmp_path):
    from hmdlib.course import train_course

    with pytest.raises(ConfigError, match="unknown"):
        train_course(["model9"], out_dir=tmp_path, cache_dir=tmp_path)
    with pytest.raises(ConfigError, match="course configs not found"):
        course_runs(tmp_path / "nope")


# ---- the format, on a tiny model trained here -----------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("course")
    data = prepare_synthetic(minutes=3, seed=0, cache_dir=root)
    WORLDS["tiny"] = {"minutes": 3.0, "seed": 0, "frame": "pelvis"}
    config = course_runs()["beta_model1_b1"].config.replace(max_epochs=1, data_minutes=3.0, name="tiny")
    result = train_or_load(config, data, root / "run")
    mlp = MLPRegressorBaseline(history=16, width=32, depth=1, max_epochs=1, frame="pelvis").fit(data.train)
    out = root / "weights"
    _export(CourseRun("tiny_vae", "tiny", config), data, out, result, 1.0)
    _export(CourseRun("tiny_mlp", "tiny", options={}), data, out, mlp, 1.0)
    yield data, out, result.model, mlp
    del WORLDS["tiny"]


def test_an_exported_model_loads_as_its_float16_rounded_weights(tiny):
    data, out, model, mlp = tiny
    loaded = load_course_model("tiny_vae", data, folder=out)
    for key, value in model.state_dict().items():  # float16 on disk, float32 in the model
        assert loaded.state_dict()[key].dtype == value.dtype
        assert torch.equal(loaded.state_dict()[key], half_precision(value).to(value.dtype))
    batch = data.test.batch(torch.arange(4))
    a, b = loaded.decode(loaded.encode(batch).loc), model.decode(model.encode(batch).loc)
    assert (a[..., :3, 3] - b[..., :3, 3]).abs().max() < 2e-3  # metres: rounding moves joints by < 2 mm
    got = load_course_model("tiny_mlp", data, folder=out).predict_batch(batch)
    assert (got[..., :3, 3] - mlp.predict_batch(batch)[..., :3, 3]).abs().max() < 2e-3
    metrics = read_manifest("tiny_vae", out)["check_metrics"]
    assert metrics == pytest.approx(course_metrics(loaded, data, CHECK_STRIDE), rel=1e-6)


def test_any_flipped_byte_of_the_weights_is_detected(tiny, tmp_path):
    _, out, _, _ = tiny
    for name in ("tiny_vae.pt", "tiny_vae.json"):
        (tmp_path / name).write_bytes((out / name).read_bytes())
    raw = bytearray((tmp_path / "tiny_vae.pt").read_bytes())
    for position in (0, len(raw) // 2, len(raw) - 1):
        flipped = bytearray(raw)
        flipped[position] ^= 0x01
        (tmp_path / "tiny_vae.pt").write_bytes(bytes(flipped))
        with pytest.raises(CourseModelError, match="does not match its manifest"):
            load_course_model("tiny_vae", folder=tmp_path)
    (tmp_path / "tiny_vae.pt").unlink()
    with pytest.raises(CourseModelError, match="missing"):
        load_course_model("tiny_vae", folder=tmp_path)
    with pytest.raises(CourseModelError, match="not shipped"):
        load_course_model("no_such_model", folder=tmp_path)


def test_the_world_is_matched_with_a_tolerance_never_bit_for_bit(tiny):
    data, out, _, _ = tiny
    expected = read_manifest("tiny_vae", out)["world"]["fingerprint"]
    assert expected == json.loads(json.dumps(world_fingerprint(data)))
    # last-bit differences (another CPU or BLAS regenerating the world): accepted
    nudged = copy.deepcopy(expected)
    for stats in nudged.values():
        for key in ("translation_sum", "translation_abs", "rotation_abs"):
            stats[key] *= 1 + 3e-6
    check_world(nudged, data, "tiny")
    # a different world: an error that says so, never a silent retrain
    for key, factor in (("translation_abs", 1.01), ("windows", None)):
        changed = copy.deepcopy(expected)
        changed["test"][key] = changed["test"][key] + 1 if factor is None else changed["test"][key] * factor
        with pytest.raises(CourseModelError, match="another world"):
            check_world(changed, data, "tiny")
    other = prepare_synthetic(minutes=3, seed=1, cache_dir=out.parent)
    with pytest.raises(CourseModelError, match="another world"):
        load_course_model("tiny_vae", other, folder=out)


# ---- every shipped model -------------------------------------------------------------------------------------
def test_every_run_of_the_recipe_is_shipped_within_the_size_budget():
    assert SHIPPED == package_runs(), f"missing: {sorted(set(package_runs()) - set(SHIPPED))}"
    total = sum(p.stat().st_size for p in WEIGHTS_DIR.glob("*.pt"))
    assert total <= 25 * 2**20, f"shipped weights are {total / 2**20:.1f} MB, over the 25 MB budget"


@pytest.mark.parametrize("name", SHIPPED)
def test_a_shipped_model_reproduces_its_manifest_metrics(name):
    manifest = read_manifest(name)
    for key in (
        "config" if manifest["kind"] == "vae" else "options",
        "code_version",
        "epochs",
        "wall_time_s",
    ):
        assert key in manifest, key
    assert check_shipped(name) <= 1e-3


def test_the_claims_of_the_docs_hold_for_the_shipped_manifests():
    """docs/course.md and the README, from the manifests that the test above recomputes: what is met of
    issue 10's targets, and the findings the notebooks teach."""
    names = ("model1", "model2", "model3", "model4", "model4_posterior_matching", "mlp16")
    m = {n: read_manifest(n)["test_metrics"] for n in names}
    for s in (2, 4):
        assert m[f"model{s}"]["head_hands_position_error_cm"] <= 3.0
        assert m[f"model{s}"]["legs_position_error_cm"] <= 1.10 * m["mlp16"]["legs_position_error_cm"]
        assert m[f"model{s}"]["position_error_cm"] > 1.10 * m["mlp16"]["position_error_cm"]  # not met, stated
    for short, long in ((1, 2), (3, 4)):  # history helps the legs
        assert (
            m[f"model{long}"]["legs_position_error_cm"] < m[f"model{short}"]["legs_position_error_cm"] - 0.3
        )
    assert m["model4_posterior_matching"]["position_error_cm"] < m["mlp16"]["position_error_cm"]


@pytest.mark.slow
def test_the_recipe_at_a_reduced_budget_gives_models_of_the_same_kind(tmp_path):
    """`hmd course train` end to end, every run, 1 epoch on a 3-minute world: same kinds, loadable."""
    from hmdlib.course import train_course

    out = tmp_path / "weights"
    names = train_course(out_dir=out, cache_dir=tmp_path, max_epochs=1, world_minutes=3.0)
    assert names == package_runs() == shipped_names(out)
    data = {
        w: prepare_synthetic(**{**WORLDS[w], "minutes": 3.0}, cache_dir=tmp_path)
        for w in WORLDS
        if "sources" not in WORLDS[w]
    }
    for name in names:
        shipped, rehearsed = read_manifest(name), read_manifest(name, out)
        assert rehearsed["kind"] == shipped["kind"] and rehearsed["epochs"] == 1
        model = load_course_model(name, data[rehearsed["world"]["name"]], folder=out)
        if rehearsed["kind"] == "vae":
            for key in ("setting", "latent_dim", "num_blocks", "hidden_dim", "objective", "beta"):
                assert rehearsed["config"][key] == shipped["config"][key], (name, key)
            assert type(model).__name__ == "HmdVAE"


@pytest.mark.slow
def test_a_wheel_ships_the_course_configs_and_weights(tmp_path):
    """A non-editable install finds the course: the wheel holds every config and every shipped model."""
    import subprocess
    import sys
    import zipfile
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            str(root),
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
        ],
        check=True,
    )
    (wheel,) = tmp_path.glob("hmdlib-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    for path in WEIGHTS_DIR.iterdir():  # every model and notebook 05's MCMC chains
        assert f"hmdlib/course/weights/{path.name}" in names, path.name
    assert {f"hmdlib/course/configs/model{s}.toml" for s in range(5)} <= names


def test_the_course_command_lists_and_checks_the_shipped_models(capsys):
    from hmdlib.cli import main

    assert main(["course", "list"]) == 0
    listed = capsys.readouterr().out.splitlines()
    real = [line.split()[0] for line in listed if "real_sample/models" in line]
    assert [line.split()[0] for line in listed if "real_sample" not in line] == SHIPPED
    assert real == [n for n in course_runs() if n.startswith("real_")]
    assert main(["course", "check", "model2"]) == 0
    assert "model2: metrics reproduced" in capsys.readouterr().out
    assert main(["course", "check", "no_such_run"]) == 2  # a clear error, not a traceback
