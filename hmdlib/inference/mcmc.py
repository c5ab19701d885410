"""Affine-invariant ensemble MCMC in latent space with emcee, seeded reproducibly, and its initialisation.

:func:`run_emcee` wraps :class:`emcee.EnsembleSampler` (Goodman & Weare 2010; Foreman-Mackey et al. 2013)
with ``vectorize=True``: the log-probability receives all ``W`` walkers of a half-ensemble at once,
``(W', d) -> (W',)``, so a neural decoder runs one batched forward pass per proposal instead of ``W'``.

Seeding. ``EnsembleSampler`` draws every random number (move choice, stretch factors, accept tests)
from a private legacy ``numpy.random.RandomState`` that it initialises by *copying numpy's global state*
when it is built. :func:`run_emcee` never touches the global state: it builds a ``RandomState`` on an
``MT19937`` bit generator seeded from ``seed`` and installs its state through emcee's public
``sampler.random_state`` setter (checked, since that setter fails silently), so the same seed gives the
same chain whatever numpy's global state is.

Quiet. Warnings raised while sampling (e.g. numpy's ``inf - inf`` when walkers sit at ``log p = -inf``)
and records of the ``emcee`` logger are captured into :attr:`MCMCResult.warnings` instead of stderr.
"""

from __future__ import annotations

import contextlib
import logging
import warnings
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import emcee
import numpy as np
import torch
from emcee.ensemble import walkers_independent

from hmdlib.inference.diagnostics import (
    arviz_diagnostics,
    autocorrelation_is_reliable,
    autocorrelation_time,
    to_inference_data,
)
from hmdlib.inference.errors import InferenceInputError

Tensor = torch.Tensor

__all__ = [
    "MCMCResult",
    "MAPEstimate",
    "run_emcee",
    "seeded_random_state",
    "seed_sequence",
    "initial_from_samples",
    "initial_ball",
    "find_map",
]

SeedLike = int | np.random.SeedSequence | np.random.Generator


@dataclass(frozen=True)
class MCMCResult:
    """The output of :func:`run_emcee` and of :func:`hmdlib.inference.run_hmc` (HMC, NUTS).

    chain: (num_steps, W, d), every step including burn-in (W walkers of the ensemble, or W independent
    chains for HMC/NUTS, whose ``burn_in`` is the warm-up); log_prob: (num_steps, W);
    samples: (n, d) = ``chain[burn_in::thin]`` flattened over walkers (step-major); samples_log_prob: (n,);
    acceptance_fraction: (W,) (emcee's; for HMC/NUTS the fraction of kept iterations that moved);
    autocorr_time: (d,) integrated autocorrelation time in steps of the post-burn-in chain (emcee's
    estimator, ``tol=0``, the autocorrelation averaged over walkers or chains); autocorr_reliable:
    ``num_steps - burn_in > 50 max(tau)``; effective_sample_size: (d,) ``(num_steps - burn_in) W / tau``;
    warnings: captured messages.

    sampler: ``"emcee"``, ``"hmc"`` or ``"nuts"``; num_log_prob_evaluations: points at which the target was
    evaluated (all walkers or chains, burn-in included); num_gradient_evaluations: of them, those with a
    gradient (0 for emcee); chains_independent: False for an ensemble (its walkers interact);
    sample_stats: per-step arrays (num_steps, W), e.g. ``lp``, and for HMC/NUTS ``diverging``, ``energy``,
    ``n_steps`` (gradient evaluations of the step), ``step_size``; adaptation: HMC/NUTS's adapted
    ``step_size`` (W,) and ``inverse_mass_matrix`` (W, d) or (W, d, d).

    ArviZ: :meth:`to_inference_data` (the post-burn-in, thinned draws, one ArviZ chain per walker or chain)
    and :meth:`diagnostics` (rank-normalised R-hat, bulk and tail ESS, MCSE of the mean and sd).

    Stored: :meth:`compact` keeps only the kept draws (``chain[burn_in::thin]``; ``chain_stride`` = ``thin``
    says that chain rows are that many steps apart, and the autocorrelation fields still describe the whole
    run); :meth:`state_dict` / :meth:`from_state_dict` turn it into tensors and back (``torch.save`` /
    ``torch.load(weights_only=True)``).
    """

    chain: np.ndarray
    log_prob: np.ndarray
    samples: np.ndarray
    samples_log_prob: np.ndarray
    acceptance_fraction: np.ndarray
    autocorr_time: np.ndarray
    autocorr_reliable: bool
    effective_sample_size: np.ndarray
    burn_in: int
    thin: int
    warnings: tuple[str, ...] = ()
    sampler: str = "emcee"
    num_log_prob_evaluations: int = 0
    num_gradient_evaluations: int = 0
    chains_independent: bool = False
    sample_stats: Mapping[str, np.ndarray] = field(default_factory=dict)
    adaptation: Mapping[str, np.ndarray] = field(default_factory=dict)
    chain_stride: int = 1

    @property
    def num_steps(self) -> int:
        """Rows of :attr:`chain`: the run's steps, or its kept steps after :meth:`compact`."""
        return int(self.chain.shape[0])

    @property
    def num_walkers(self) -> int:
        return int(self.chain.shape[1])

    def post_burn_in(self) -> np.ndarray:
        """The chain after burn-in, unthinned: (num_steps - burn_in, W, d)."""
        return self.chain[self.burn_in :]

    def walker_chains(self) -> np.ndarray:
        """Post-burn-in chain as (W, steps, d), one row per walker: the layout of :func:`split_rhat`."""
        return np.swapaxes(self.post_burn_in(), 0, 1)

    def kept_chains(self) -> np.ndarray:
        """The draws of :attr:`samples` per walker or chain: ``chain[burn_in::thin]`` as (W, n / W, d)."""
        return np.swapaxes(self.chain[self.burn_in :: self.thin], 0, 1)

    def to_inference_data(self, var_name: str = "z"):
        """The kept draws as ArviZ data (``InferenceData`` for arviz 0.x, ``xarray.DataTree`` for 1.x).

        posterior: ``var_name`` with dims (chain, draw, latent), one ArviZ chain per walker or chain;
        sample_stats: :attr:`sample_stats` at the same steps; attrs: the sampler and the evaluation counts.
        """
        kept = slice(self.burn_in, None, self.thin)
        stats = {k: np.swapaxes(np.asarray(v)[kept], 0, 1) for k, v in self.sample_stats.items()}
        if "lp" not in stats:
            stats["lp"] = np.swapaxes(self.log_prob[kept], 0, 1)
        attrs = {
            "sampler": self.sampler,
            "num_log_prob_evaluations": int(self.num_log_prob_evaluations),
            "num_gradient_evaluations": int(self.num_gradient_evaluations),
            "chains_independent": int(self.chains_independent),
            "burn_in": int(self.burn_in),
            "thin": int(self.thin),
        }
        return to_inference_data(self.kept_chains(), sample_stats=stats, var_name=var_name, attrs=attrs)

    def compact(self) -> MCMCResult:
        """The same result holding only the kept draws: ``chain`` and ``log_prob`` become
        ``chain[burn_in::thin]`` (``burn_in = 0``, ``thin = 1``, ``chain_stride = thin``); ``samples``,
        :meth:`kept_chains`, :meth:`to_inference_data` and :meth:`diagnostics` are unchanged, and
        ``autocorr_time``, ``effective_sample_size`` and the acceptance still describe the full run (they
        cannot be recomputed from the thinned chain). A compact result is compact already."""
        if self.burn_in == 0 and self.thin == 1:
            return self
        kept = slice(self.burn_in, None, self.thin)
        return replace(
            self,
            chain=self.chain[kept],
            log_prob=self.log_prob[kept],
            sample_stats={k: np.asarray(v)[kept] for k, v in self.sample_stats.items()},
            burn_in=0,
            thin=1,
            chain_stride=self.chain_stride * self.thin,
        )

    _ARRAYS = (
        "chain",
        "log_prob",
        "acceptance_fraction",
        "autocorr_time",
        "effective_sample_size",
    )
    _SCALARS = (
        "autocorr_reliable",
        "burn_in",
        "thin",
        "sampler",
        "num_log_prob_evaluations",
        "num_gradient_evaluations",
        "chains_independent",
        "chain_stride",
    )

    def state_dict(self, chain_dtype: torch.dtype = torch.float64) -> dict:
        """Tensors, numbers and strings only (loadable with ``torch.load(weights_only=True)``); ``samples`` are
        not stored (they are ``chain[burn_in::thin]``). chain_dtype: the chain's (``torch.float32`` halves the
        file; the log densities stay float64)."""
        arrays = {k: torch.from_numpy(np.ascontiguousarray(getattr(self, k))) for k in self._ARRAYS}
        arrays["chain"] = arrays["chain"].to(chain_dtype)
        return {
            **arrays,
            **{k: getattr(self, k) for k in self._SCALARS},
            "warnings": list(self.warnings),
            "sample_stats": {
                k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.sample_stats.items()
            },
            "adaptation": {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in self.adaptation.items()},
        }

    @classmethod
    def from_state_dict(cls, state: Mapping) -> MCMCResult:
        """The inverse of :meth:`state_dict`. Raises InferenceInputError when a field is missing or the
        arrays' shapes disagree."""
        missing = [k for k in (*cls._ARRAYS, *cls._SCALARS) if k not in state]
        if missing:
            raise InferenceInputError(f"MCMC result state: missing {', '.join(missing)}")

        def array(v):
            return v.numpy() if isinstance(v, Tensor) else np.asarray(v)

        chain, log_prob = array(state["chain"]), array(state["log_prob"])
        if chain.ndim != 3 or log_prob.shape != chain.shape[:2]:
            raise InferenceInputError(
                f"MCMC result state: chain {chain.shape} and log_prob {log_prob.shape} do not match"
            )
        kept = slice(state["burn_in"], None, state["thin"])
        return cls(
            **{k: array(state[k]) for k in cls._ARRAYS},
            samples=chain[kept].reshape(-1, chain.shape[-1]),
            samples_log_prob=log_prob[kept].reshape(-1),
            **{k: state[k] for k in cls._SCALARS},
            warnings=tuple(state.get("warnings", ())),
            sample_stats={k: array(v) for k, v in state.get("sample_stats", {}).items()},
            adaptation={k: array(v) for k, v in state.get("adaptation", {}).items()},
        )

    def diagnostics(self) -> dict[str, np.ndarray]:
        """ArviZ's diagnostics of the kept draws, each (d,): ``rhat`` (rank-normalised split R-hat,
        ``max(bulk, folded)``), ``ess_bulk``, ``ess_tail``, ``mcse_mean``, ``mcse_sd``
        (:func:`hmdlib.inference.arviz_diagnostics`). For emcee the walkers stand in for chains (as
        ArviZ's ``from_emcee`` does) although they are not independent."""
        return arviz_diagnostics(self.kept_chains())


def seed_sequence(seed: SeedLike) -> np.random.SeedSequence:
    """A ``SeedSequence`` from an int >= 0, a ``SeedSequence``, or a numpy ``Generator`` (one draw from it)."""
    if isinstance(seed, np.random.Generator):
        seed = np.random.SeedSequence(seed.integers(0, 2**63, size=2).tolist())
    elif isinstance(seed, (bool, np.bool_)) or not isinstance(
        seed, (int, np.integer, np.random.SeedSequence)
    ):
        raise InferenceInputError(
            f"seed must be an int, SeedSequence or numpy Generator, got {type(seed).__name__}"
        )
    elif not isinstance(seed, np.random.SeedSequence) and seed < 0:
        raise InferenceInputError(f"seed must be non-negative, got {seed}")
    return seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(int(seed))


def seeded_random_state(seed: SeedLike) -> np.random.RandomState:
    """A legacy ``RandomState`` (the type emcee's moves call) on an ``MT19937`` seeded from ``seed``.

    seed: int, ``SeedSequence``, or a ``numpy.random.Generator`` (one draw from it gives the entropy).
    """
    return np.random.RandomState(np.random.MT19937(seed_sequence(seed)))


def _install_random_state(sampler: emcee.EnsembleSampler, rng: np.random.RandomState) -> None:
    sampler.random_state = rng.get_state()
    got, want = sampler.random_state, rng.get_state()
    if not (np.array_equal(got[1], want[1]) and got[2] == want[2]):  # the setter swallows errors
        raise RuntimeError("could not seed emcee.EnsembleSampler through its random_state setter")


@contextlib.contextmanager
def captured_messages(logger_name: str):
    """Python warnings and records of the logger ``logger_name`` raised inside the block, kept instead of
    printed (nbval compares stderr): ``with captured_messages("emcee") as messages:``; ``messages`` (a list of
    str) is filled when the block exits."""
    logger = logging.getLogger(logger_name)
    handler, propagate = _LogCapture(logger_name), logger.propagate
    logger.addHandler(handler)
    logger.propagate = False
    messages: list[str] = []
    caught: list = []
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            yield messages
    finally:
        logger.removeHandler(handler)
        logger.propagate = propagate
        messages.extend(f"{w.category.__name__}: {w.message}" for w in caught)
        messages.extend(handler.messages)


class _LogCapture(logging.Handler):
    def __init__(self, name: str = "emcee"):
        super().__init__(level=logging.DEBUG)
        self.name = name
        self.messages: list[str] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(f"{self.name} log {record.levelname}: {record.getMessage()}")


def run_emcee(
    log_prob: Callable[[np.ndarray], np.ndarray],
    initial,
    num_steps: int,
    burn_in: int = 0,
    thin: int = 1,
    seed: SeedLike = 0,
    moves: Sequence | object | None = None,
    progress: bool = False,
    vectorize: bool = True,
) -> MCMCResult:
    """Run ``emcee.EnsembleSampler`` for ``num_steps`` steps from ``initial`` and summarise the chain.

    log_prob: ``(W', d) -> (W',)`` float64 when ``vectorize`` (emcee calls it on half-ensembles),
    ``(d,) -> float`` otherwise; ``-inf`` marks zero density. initial: (W, d) with ``W >= 2 d`` linearly
    independent walkers. moves: passed to emcee (default: its stretch move, a = 2). seed: see
    :func:`seeded_random_state`; the same seed gives the same chain. progress: emcee's tqdm bar.
    vectorize: False calls ``log_prob`` once per walker (W decoder calls per step instead of 2).
    -> :class:`MCMCResult` (``num_log_prob_evaluations`` counts the walker positions evaluated).
    """
    x0 = np.array(initial, dtype=np.float64, copy=True)
    if x0.ndim != 2:
        raise InferenceInputError(f"initial must have shape (walkers, dim), got {x0.shape}")
    num_walkers, dim = x0.shape
    if num_walkers < 2 * dim:
        raise InferenceInputError(
            f"initial: emcee needs walkers >= 2 * dim, got {num_walkers} walkers for dim {dim}"
        )
    if not walkers_independent(x0):
        raise InferenceInputError(
            "initial: walkers must be finite and linearly independent (spread them, e.g. initial_ball)"
        )
    for name, value, low in (("num_steps", num_steps, 1), ("burn_in", burn_in, 0), ("thin", thin, 1)):
        if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or value < low:
            raise InferenceInputError(f"{name} must be an integer >= {low}, got {value!r}")
    if burn_in >= num_steps:
        raise InferenceInputError(f"burn_in ({burn_in}) must be smaller than num_steps ({num_steps})")

    evaluations = [0]

    def counted(x):
        evaluations[0] += len(x) if vectorize else 1
        return log_prob(x)

    sampler = emcee.EnsembleSampler(num_walkers, dim, counted, moves=moves, vectorize=vectorize)
    _install_random_state(sampler, seeded_random_state(seed))

    with captured_messages("emcee") as captured:
        sampler.run_mcmc(x0, int(num_steps), progress=progress)
        chain = sampler.get_chain()
        lp = sampler.get_log_prob()
        kept = chain[burn_in:]
        tau = autocorrelation_time(kept) if np.all(np.isfinite(kept)) else np.full(dim, np.nan)
    messages = tuple(captured)
    return MCMCResult(
        chain=chain,
        log_prob=lp,
        samples=chain[burn_in::thin].reshape(-1, dim),
        samples_log_prob=lp[burn_in::thin].reshape(-1),
        acceptance_fraction=np.asarray(sampler.acceptance_fraction, dtype=np.float64),
        autocorr_time=tau,
        autocorr_reliable=autocorrelation_is_reliable(kept.shape[0], tau),
        effective_sample_size=kept.shape[0] * num_walkers / tau,
        burn_in=int(burn_in),
        thin=int(thin),
        warnings=messages,
        sampler="emcee",
        num_log_prob_evaluations=evaluations[0],
        sample_stats={"lp": lp},
    )


def initial_from_samples(samples, num_walkers: int, generator: np.random.Generator) -> np.ndarray:
    """Walker positions drawn without replacement from samples of the amortised posterior q(z | x).

    samples: (M, d) array or tensor with ``M >= num_walkers`` -> np.ndarray (num_walkers, d) float64.
    Starting from q spreads the ensemble over the region q believes in; MCMC then corrects q's bias.
    """
    if isinstance(samples, Tensor):
        samples = samples.detach().cpu().double().numpy()
    s = np.asarray(samples, dtype=np.float64)
    if s.ndim != 2:
        raise InferenceInputError(f"samples must have shape (M, d), got {s.shape}")
    if s.shape[0] < num_walkers:
        raise InferenceInputError(f"samples: need at least num_walkers={num_walkers} rows, got {s.shape[0]}")
    return s[generator.choice(s.shape[0], size=num_walkers, replace=False)].copy()


def initial_ball(center, num_walkers: int, generator: np.random.Generator, scale: float = 1e-2) -> np.ndarray:
    """``center + scale * N(0, I)`` for each walker: a small ball, e.g. around the MAP.

    center: (d,) array or tensor -> np.ndarray (num_walkers, d) float64.
    """
    if isinstance(center, Tensor):
        center = center.detach().cpu().double().numpy()
    c = np.asarray(center, dtype=np.float64)
    if c.ndim != 1:
        raise InferenceInputError(f"center must have shape (d,), got {c.shape}")
    if not scale > 0:
        raise InferenceInputError(f"scale must be positive, got {scale}")
    return c[None, :] + scale * generator.standard_normal((num_walkers, c.shape[0]))


class MAPEstimate(NamedTuple):
    """z: (d,) the best optimum found; log_prob: its value; all_z: (K, d) every start's optimum; all_log_prob: (K,)."""

    z: Tensor
    log_prob: float
    all_z: Tensor
    all_log_prob: Tensor


def find_map(
    log_prob: Callable[[Tensor], Tensor], initial: Tensor, num_steps: int = 300, lr: float = 0.05
) -> MAPEstimate:
    """Multi-start maximisation of a differentiable log density by Adam, all starts in one batch.

    log_prob: ``(K, d) -> (K,)`` torch function (e.g. ``HeadHandsLatentPosterior.log_prob_torch``);
    initial: (K, d) starting points (e.g. the means of q(z | x) plus prior draws). The starts are
    independent because the objective is the sum of their log densities.
    """
    if not isinstance(initial, Tensor) or initial.ndim != 2:
        raise InferenceInputError("initial must be a (K, d) torch.Tensor")
    z = initial.detach().clone().requires_grad_(True)
    optimiser = torch.optim.Adam([z], lr=lr)
    with torch.enable_grad():
        for _ in range(num_steps):
            optimiser.zero_grad(set_to_none=True)
            loss = -log_prob(z).sum()
            (grad,) = torch.autograd.grad(loss, z)
            z.grad = grad
            optimiser.step()
    with torch.no_grad():
        final = log_prob(z).detach()
        final = torch.where(torch.isfinite(final), final, torch.full_like(final, -torch.inf))
        best = int(torch.argmax(final))
    return MAPEstimate(z[best].detach().clone(), float(final[best]), z.detach().clone(), final)
