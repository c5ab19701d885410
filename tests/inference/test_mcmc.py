"""run_emcee on targets with known answers, its seeding and its quietness (after emcee's own tests)."""

import warnings

import numpy as np
import pytest
from scipy.stats import kstest

from hmdlib.inference import InferenceInputError, initial_ball, initial_from_samples, run_emcee

MEAN = np.array([1.0, -2.0, 0.5])
COV = np.array([[1.0, 0.8, 0.0], [0.8, 1.0, 0.3], [0.0, 0.3, 2.0]])
PRECISION = np.linalg.inv(COV)


def gaussian_log_prob(x: np.ndarray) -> np.ndarray:
    d = x - MEAN
    return -0.5 * np.einsum("wi,ij,wj->w", d, PRECISION, d)


def start(walkers=16, seed=0):
    return initial_ball(MEAN, walkers, np.random.default_rng(seed), scale=0.5)


@pytest.fixture(scope="module")
def gaussian_run():
    return run_emcee(gaussian_log_prob, start(), num_steps=4000, burn_in=400, seed=7)


def test_correlated_gaussian_moments(gaussian_run):
    r = gaussian_run
    assert r.chain.shape == (4000, 16, 3) and r.log_prob.shape == (4000, 16)
    assert r.samples.shape == (3600 * 16, 3)
    assert r.autocorr_reliable and np.all(r.effective_sample_size > 1000)
    ess = r.effective_sample_size
    sd = np.sqrt(np.diag(COV))
    # mean within 4 Monte Carlo standard errors sd / sqrt(ESS)
    assert np.all(np.abs(r.samples.mean(0) - MEAN) < 4 * sd / np.sqrt(ess))
    # variance within 4 standard errors of a Gaussian sample variance, sqrt(2 / ESS) relative
    assert np.all(np.abs(r.samples.var(0) / np.diag(COV) - 1) < 4 * np.sqrt(2 / ess))
    corr = np.corrcoef(r.samples.T)[0, 1]
    assert abs(corr - 0.8) < 0.05
    assert np.all((r.acceptance_fraction > 0.3) & (r.acceptance_fraction < 0.9))


def test_correlated_gaussian_marginal_ks(gaussian_run):
    r = gaussian_run
    thin = int(np.ceil(r.autocorr_time.max()))
    x = r.post_burn_in()[::thin, :, 2].ravel()  # ~ independent draws of the third marginal
    assert kstest(x, "norm", args=(MEAN[2], np.sqrt(COV[2, 2]))).pvalue > 0.01


def test_thin_and_burn_in_select_steps(gaussian_run):
    r = run_emcee(gaussian_log_prob, start(), num_steps=50, burn_in=10, thin=5, seed=7)
    np.testing.assert_array_equal(r.samples, r.chain[10::5].reshape(-1, 3))
    np.testing.assert_array_equal(r.samples_log_prob, r.log_prob[10::5].ravel())
    np.testing.assert_array_equal(r.chain, gaussian_run.chain[:50])  # same seed, same first 50 steps


def test_same_seed_same_chain_whatever_the_global_state():
    np.random.seed(1)
    before = np.random.get_state()
    a = run_emcee(gaussian_log_prob, start(), num_steps=200, seed=3)
    after = np.random.get_state()
    np.testing.assert_array_equal(
        before[1], after[1]
    )  # the global state is neither read for results nor advanced
    np.random.seed(12345)
    b = run_emcee(gaussian_log_prob, start(), num_steps=200, seed=3)
    c = run_emcee(gaussian_log_prob, start(), num_steps=200, seed=4)
    np.testing.assert_array_equal(a.chain, b.chain)
    assert not np.array_equal(a.chain, c.chain)
    g1 = run_emcee(gaussian_log_prob, start(), num_steps=50, seed=np.random.default_rng(9))
    g2 = run_emcee(gaussian_log_prob, start(), num_steps=50, seed=np.random.default_rng(9))
    np.testing.assert_array_equal(g1.chain, g2.chain)


def test_nothing_on_stdout_or_stderr_and_warnings_are_captured(capfd):
    def box(x):
        warnings.warn("noisy target", UserWarning, stacklevel=1)
        inside = np.all(np.abs(x) < 1.0, axis=1)
        return np.where(inside, 0.0, -np.inf)

    r = run_emcee(box, initial_ball(np.zeros(2), 8, np.random.default_rng(0), 0.1), num_steps=100, seed=0)
    out, err = capfd.readouterr()
    assert out == "" and err == ""
    assert any("noisy target" in w for w in r.warnings)
    assert np.all(np.abs(r.samples) < 1.0)
    # uniform on the square: variance 1/3 per coordinate, within 4 standard errors
    assert np.all(np.abs(r.samples.var(0) - 1 / 3) < 4 * np.sqrt(0.09 / r.effective_sample_size))


def test_bad_arguments_raise():
    with pytest.raises(InferenceInputError, match="walkers >= 2"):
        run_emcee(gaussian_log_prob, start(walkers=4), num_steps=10)
    with pytest.raises(InferenceInputError, match="linearly independent"):
        run_emcee(gaussian_log_prob, np.ones((8, 3)), num_steps=10)
    with pytest.raises(InferenceInputError, match="burn_in"):
        run_emcee(gaussian_log_prob, start(), num_steps=10, burn_in=10)
    with pytest.raises(InferenceInputError, match="seed"):
        run_emcee(gaussian_log_prob, start(), num_steps=10, seed=1.5)


def test_initialisation_helpers():
    rng = np.random.default_rng(0)
    q = rng.standard_normal((40, 3))
    init = initial_from_samples(q, 12, np.random.default_rng(1))
    rows = [int(np.flatnonzero((q == w).all(1))[0]) for w in init]
    assert init.shape == (12, 3) and len(set(rows)) == 12  # distinct rows of q
    ball = initial_ball(np.array([1.0, 2.0]), 1000, np.random.default_rng(2), scale=0.01)
    np.testing.assert_allclose(ball.mean(0), [1.0, 2.0], atol=0.01 * 4 / np.sqrt(1000))
    np.testing.assert_allclose(ball.std(0), 0.01, rtol=0.1)
    with pytest.raises(InferenceInputError, match="num_walkers"):
        initial_from_samples(q, 41, rng)


def test_a_compact_result_keeps_the_draws_and_the_full_run_diagnostics(tmp_path):
    import torch

    from hmdlib.inference import MCMCResult

    full = run_emcee(gaussian_log_prob, start(), num_steps=600, burn_in=100, thin=5, seed=3)
    small = full.compact()
    assert small.chain.shape == (100, 16, 3) and small.chain_stride == 5 and small.compact() is small
    np.testing.assert_array_equal(small.samples, full.samples)
    np.testing.assert_array_equal(small.kept_chains(), full.kept_chains())
    # the full run's, not re-estimated from the kept draws
    np.testing.assert_array_equal(small.autocorr_time, full.autocorr_time)
    np.testing.assert_array_equal(small.diagnostics()["rhat"], full.diagnostics()["rhat"])
    assert small.to_inference_data().posterior["z"].shape == full.to_inference_data().posterior["z"].shape

    torch.save(small.state_dict(), tmp_path / "r.pt")
    back = MCMCResult.from_state_dict(torch.load(tmp_path / "r.pt", weights_only=True))
    np.testing.assert_array_equal(back.samples, full.samples)
    np.testing.assert_array_equal(back.samples_log_prob, full.samples_log_prob)
    assert back.chain_stride == 5 and back.autocorr_reliable == full.autocorr_reliable
    half = MCMCResult.from_state_dict(small.state_dict(chain_dtype=torch.float32))
    assert half.chain.dtype == np.float32 and half.log_prob.dtype == np.float64
    state = small.state_dict()
    del state["thin"]
    with pytest.raises(InferenceInputError, match="missing thin"):
        MCMCResult.from_state_dict(state)
    state = small.state_dict()
    state["log_prob"] = state["log_prob"][1:]
    with pytest.raises(InferenceInputError, match="do not match"):
        MCMCResult.from_state_dict(state)
