"""evaluate_method reports smoothness per body part for every method and, with S >= 2 samples, the samples'
interval coverage; the tables print both. Small data: AMASS-like clips, a tiny untrained model."""

import pytest
import torch

from hmdlib.errors import ConfigError
from hmdlib.evaluation import (
    NearestNeighbourBaseline,
    evaluate_method,
    format_metrics_table,
    format_results_table,
    import_test_windows,
    predict_windows,
)
from hmdlib.evaluation.interval_coverage import expected_interval_coverage, interval_coverage
from hmdlib.evaluation.scoring import _truth, interval_metrics
from hmdlib.evaluation.smoothness import smoothness
from hmdlib.geometry import se3
from tests.data._toy_motion import toy_dataset
from tests.data.test_amass import write_amass


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    root = tmp_path_factory.mktemp("clips")
    for k, T in enumerate((400, 480)):  # 100 and 120 frames at 30 Hz
        write_amass(root / f"clip{k}.npz", T=T, fps=120.0, seed=k)
    return import_test_windows(root, name="clips")


@pytest.fixture(scope="module")
def model():
    from hmdlib.models import build_model
    from hmdlib.training import RunConfig

    torch.manual_seed(0)
    return build_model(RunConfig(setting=2, latent_dim=6, num_blocks=1, hidden_dim=32, sequence_channels=16))


def _subset(s, n):
    from hmdlib.evaluation import select_windows

    return select_windows(len(s), None, n)


def test_samples_get_interval_coverage_and_every_result_smoothness(clips, model):
    (r,) = evaluate_method(
        model, clips, mode="sample", num_samples=5, generator=torch.Generator().manual_seed(3), max_windows=3
    )
    m = r.metrics
    # the same draws, scored directly
    subset = clips.subset(*_subset(clips, 3))
    samples = predict_windows(
        model, subset.windows, mode="sample", num_samples=5, generator=torch.Generator().manual_seed(3)
    )
    truth = _truth(subset.windows)
    cover = interval_coverage(se3.translation(samples).movedim(0, -3), se3.translation(truth))
    assert m["interval_coverage_pct"] == pytest.approx(100 * cover.fraction(), rel=1e-12)
    assert m["legs_interval_coverage_pct"] == pytest.approx(100 * cover.by_body_part()["legs"], rel=1e-12)
    assert m["interval_expected_coverage_pct"] == pytest.approx(100 * expected_interval_coverage(5))
    assert m["interval_level_pct"] == pytest.approx(90.0)
    assert 0 < m["legs_interval_width_cm"] and 0 <= m["head_and_hands_interval_coverage_pct"] <= 100
    direct = smoothness(samples, truth, float(clips.windows.fps))
    for key in ("upper_body_acceleration_ratio", "legs_jitter_km_s3", "head_and_hands_gt_acceleration_cm_s2"):
        assert m[key] == pytest.approx(direct[key], rel=1e-12)
    table = format_metrics_table(m)
    assert "smoothness: pred vs true" in table and "interval coverage" in table
    assert "a calibrated sampler holds 66.7 % of the true coordinates" in table  # (5 + 1 - 2) / 6
    assert "legs_interval_coverage_pct" not in table  # in its own table, not among the field metrics
    assert "cover %" in format_results_table([r]) and "calibrated %" in format_results_table([r])

    (r50,) = evaluate_method(
        model,
        clips,
        mode="sample",
        num_samples=5,
        generator=torch.Generator(),
        max_windows=3,
        interval_level=0.5,
    )
    assert r50.metrics["interval_level_pct"] == pytest.approx(50.0)


def test_a_deterministic_method_gets_smoothness_but_no_interval_coverage(clips):
    from hmdlib.data import prepare_sequences

    base = NearestNeighbourBaseline(k=2).fit(
        prepare_sequences(toy_dataset([200 + 20 * i for i in range(8)])).train
    )
    (r,) = evaluate_method(base, clips)
    assert "interval_coverage_pct" not in r.metrics
    direct = smoothness(base.predict(clips.windows), _truth(clips.windows), float(clips.windows.fps))
    assert {k: r.metrics[k] for k in direct} == pytest.approx(direct, rel=1e-12)
    assert "interval coverage" not in format_metrics_table(r.metrics)
    assert "cover %" not in format_results_table([r])


def test_interval_metrics_of_a_calibrated_sampler():
    """Samples and truth drawn alike around a shared mean: the coverage is the calibrated expectation."""
    g = torch.Generator().manual_seed(0)
    S, N, L = 20, 40, 16
    mean = torch.randn(1, N, L, 22, 3, generator=g)
    draws = mean + 0.05 * torch.randn(S + 1, N, L, 22, 3, generator=g)
    poses = se3.from_rotation_translation(torch.eye(3).expand(S + 1, N, L, 22, 3, 3), draws)
    m = interval_metrics(poses[:S], poses[S])
    entries = N * L * 22 * 3
    tolerance = 400 * (0.905 * 0.095 / entries) ** 0.5  # 4 standard errors, in per cent
    assert m["interval_coverage_pct"] == pytest.approx(100 * 19 / 21, abs=tolerance)
    assert m["interval_expected_coverage_pct"] == pytest.approx(100 * 19 / 21)


@pytest.mark.parametrize("level", [0.0, 1.0, 90, True])
def test_a_bad_interval_level_is_named(clips, model, level):
    with pytest.raises(ConfigError, match="interval_level: must be strictly between 0 and 1"):
        evaluate_method(model, clips, mode="sample", num_samples=3, max_windows=1, interval_level=level)
