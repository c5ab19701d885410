"""Which sampler, where: emcee (vectorised and per walker), HMC and NUTS over the latent z, ours beside ours.

    OMP_NUM_THREADS=1 nice -n 10 .venv/bin/python benchmarks/bench_samplers.py            # d = 16 and 30
    .venv/bin/python benchmarks/bench_samplers.py --quick                                  # smaller runs
    .venv/bin/python benchmarks/bench_samplers.py --dims 16 --cache-dir /tmp/hmd-bench     # one size

Models: two small setting-1 VAEs (head + hands at t -> full body at t; 2 blocks of 128 units, beta = 1 so
that p(z) p(x | z) is the generative model whose posterior the samplers target), d = 16 (the course's) and
d = 30 (the paper's middle size), trained here on the synthetic world by ``train_or_load`` and cached under
``--cache-dir`` (default ``$HMD_CACHE_DIR/bench_samplers`` or ``~/.cache/hmdlib/bench_samplers``); the first
run trains them (about a minute each on one core), later runs load them.

Frames (test split, pelvis frame): *kick*, a kick with the acting foot about 30 cm above the other (the
head and hands do not tell which leg kicks: in the world two bodies, the left or the right foot up), and
*determined*, a reach with
both feet on the floor (the legs follow from the head and hands). The target is
``HeadHandsLatentPosterior`` (prior times the SE(3) likelihood of head and hands, s1 = 2 cm, s2 = 0.1 rad).

Printed, per d and frame:

1. emcee's cost per step, ``vectorize=True`` (one batched decoder call per half-ensemble) against
   ``vectorize=False`` (one call per walker), the same walkers, for W = 2d + 2 walkers and the
   ``--speed-walkers`` sizes (64 and 128), best of 3 rounds after a warm-up; target: >= 20x. W calls of one row against two of W/2 rows: the
   speed-up is at most W/2 (17 for the 34 walkers at d = 16), reached if W/2 rows cost what one does.
   ``--speed-only`` prints only this.
2. emcee (W = 2d + 2 walkers from q), HMC and NUTS (4 chains from q, step size and diagonal mass matrix
   adapted): ArviZ's rank-normalised R-hat (max over z), bulk ESS (min over z), ESS per second and per
   target evaluation (emcee: log-density rows; HMC/NUTS: gradient evaluations), divergences, the share of
   all draws with the left / right foot up by ``LIFT_CM`` (15 cm, half the kick's 30) and how many chains
   (emcee: walkers) visit both kicking legs (at least 5 % of their draws with each foot up by that much).
   The sign of the ankle gap is not a kick: a posterior with one peak at an even stance has either ankle
   a little higher half the time.
3. The remedies for two peaks, measured on the kick: (a) self-normalised importance sampling from q
   widened 1.5x (``log w = log p(z, x) - log q'(z)``), its Kish ESS and P(left foot up), P(right foot up)
   with their standard errors; (b) NUTS chains started in both kicks (half at latents whose decoded left
   foot is up, half the right, taken from q's draws or, where q has none, from 20,000 prior draws), the
   share of each chain's draws still with a foot up, R-hat within each start group.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import emcee
import numpy as np
import torch

from hmdlib.data import canonical_transforms, default_cache_dir, prepare_synthetic
from hmdlib.data.synthetic import ACTIVITY_NAMES
from hmdlib.evaluation.ambiguity import ankle_gap
from hmdlib.inference import (
    HeadHandsLatentPosterior,
    arviz_diagnostics,
    initial_from_samples,
    run_emcee,
    run_hmc,
)
from hmdlib.models.predict import frame_canonical_inputs
from hmdlib.skeleton import HEAD_AND_HANDS
from hmdlib.training import RunConfig, train_or_load

LIFT_CM = 15.0  # a foot "up": half the kick's 30 cm ankle gap


def train_model(data, d: int, minutes: float, epochs: int, cache: Path):
    config = RunConfig(
        name=f"bench_samplers_d{d}",
        setting=1,
        latent_dim=d,
        num_blocks=2,
        hidden_dim=128,
        beta=1.0,
        lr=2e-3,
        lr_schedule="cosine",
        batch_size=64,
        max_epochs=epochs,
        patience=0,
        data_minutes=minutes,
        data_seed=0,
        frame="pelvis",
        device="cpu",
        seed=0,
    )
    t = time.perf_counter()
    result = train_or_load(config, data, cache / f"{config.name}_m{minutes:g}_e{epochs}")
    print(
        f"model d = {d}: trained or loaded in {time.perf_counter() - t:.0f} s, validation position "
        f"error {100 * result.metrics['position_error']:.1f} cm"
    )
    return result.model.eval()


def pick_frames(data):
    test = data.test
    everything = test.batch(torch.arange(len(test)))
    activity, positions = everything.factors["activity"], everything.global_poses[..., :3, 3]
    foot_gap = ankle_gap(positions).abs()
    hands_below_head = positions[..., 15, 1] - positions[..., 20:22, 1].max(-1).values
    has_history = torch.arange(test.length) >= 15

    def pick(mask, score):
        flat = torch.where(mask & has_history, score, torch.tensor(-np.inf)).argmax()
        return tuple(int(i) for i in np.unravel_index(int(flat), score.shape))

    cases = {
        "kick": pick(activity == ACTIVITY_NAMES.index("kick"), -(foot_gap - 0.30).abs()),
        "determined": pick(
            (activity == ACTIVITY_NAMES.index("reach")) & (foot_gap < 0.02), -(hands_below_head - 0.15).abs()
        ),
    }
    frames = {}
    for name, (w, t) in cases.items():
        C = canonical_transforms(everything.global_poses[w, t], test.frame, test.keep_height)
        truth = C @ everything.global_poses[w, t]
        frames[name] = (w, t, truth[list(HEAD_AND_HANDS)], int(everything.factors["acting_leg"][w, t]))
    return frames


def q_at(model, data, w: int, t: int) -> torch.distributions.Normal:
    window = data.test.batch(torch.tensor([w]))
    features, _ = frame_canonical_inputs(model, window, data.test.frame, data.test.keep_height)
    with torch.no_grad():
        q = model.encode_features(features[:, t])
    return torch.distributions.Normal(q.loc[0].double(), q.scale[0].double())


def ankle_gap_cm(model, z: np.ndarray) -> np.ndarray:
    """(..., d) -> (...): left minus right ankle height of the decoded pose, cm."""
    flat = torch.as_tensor(z.reshape(-1, z.shape[-1]), dtype=torch.float32)
    with torch.no_grad():
        gap = torch.cat([ankle_gap(model.decode(part)) for part in flat.split(4096)])
    return (100 * gap).double().numpy().reshape(z.shape[:-1])


def both_legs(model, result) -> tuple[int, int, float, float]:
    """Chains with >= 5 % of their draws with each foot up by LIFT_CM, the chain count, and the share of all
    draws with the left / right foot up."""
    gap = ankle_gap_cm(model, result.kept_chains())  # (W, n)
    left, right = gap > LIFT_CM, gap < -LIFT_CM
    visits = int(np.sum((left.mean(axis=1) >= 0.05) & (right.mean(axis=1) >= 0.05)))
    return visits, gap.shape[0], float(left.mean()), float(right.mean())


def summary(name, result, seconds, model, evaluations):
    diag = result.diagnostics()
    ess = float(np.min(diag["ess_bulk"]))
    visits, chains, up_left, up_right = both_legs(model, result)
    div = (
        int(result.sample_stats["diverging"][result.burn_in :].sum())
        if "diverging" in result.sample_stats
        else 0
    )
    print(
        f"  {name:14s} {seconds:7.1f} s {evaluations:9d} evals  R-hat {np.max(diag['rhat']):6.3f}  "
        f"ESS {ess:7.1f}  ESS/s {ess / seconds:7.2f}  ESS/1000 evals {1000 * ess / evaluations:7.3f}  "
        f"divergent {div:4d}  foot up L/R {100 * up_left:.1f}/{100 * up_right:.1f} %  both legs {visits}/{chains}"
    )
    return diag


def emcee_speed(posterior, init, steps_vec: int, steps_loop: int, rounds: int = 3):
    """emcee's seconds per step, vectorised and per walker: the same walkers, each arm warmed up by 3 steps
    (first-call allocations), then the best of ``rounds`` timed runs of ``run_mcmc`` (the step alone, not
    run_emcee's checks and autocorrelation)."""
    per_step = []
    for vectorize, steps in ((True, steps_vec), (False, steps_loop)):
        sampler = emcee.EnsembleSampler(*init.shape, posterior.log_prob, vectorize=vectorize)
        sampler.run_mcmc(init, 3)
        best = np.inf
        for _ in range(rounds):
            t = time.perf_counter()
            sampler.run_mcmc(None, steps)
            best = min(best, (time.perf_counter() - t) / steps)
        per_step.append(best)
    return tuple(per_step)


def importance_resampling(model, posterior, q, num: int, widen: float, generator):
    wide = torch.distributions.Normal(q.loc, widen * q.scale)
    z = q.loc + widen * q.scale * torch.randn(num, q.loc.shape[0], generator=generator, dtype=torch.float64)
    log_w = posterior.log_prob(z.numpy()) - wide.log_prob(z).sum(-1).numpy()
    w = np.exp(log_w - log_w.max())
    w /= w.sum()
    kish = 1.0 / np.sum(w**2)
    gap = ankle_gap_cm(model, z.numpy())
    estimates = []
    for up in (gap > LIFT_CM, gap < -LIFT_CM):  # left foot up, right foot up
        p = float(np.sum(w * up))
        # delta-method standard error of a self-normalised estimate: sqrt(sum w^2 (f - p)^2)
        estimates.append((p, float(np.sqrt(np.sum(w**2 * (up - p) ** 2)))))
    return kish, estimates


def main():
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--dims", type=int, nargs="+", default=[16, 30])
    parser.add_argument("--quick", action="store_true", help="shorter chains (a smoke run)")
    parser.add_argument("--cache-dir", type=Path, default=None)
    parser.add_argument("--minutes", type=float, default=20.0, help="synthetic minutes to train on")
    parser.add_argument("--epochs", type=int, default=3)
    parser.add_argument(
        "--depth", type=int, default=5, help="NUTS max tree depth (2^depth - 1 leapfrog steps)"
    )
    parser.add_argument(
        "--speed-walkers",
        type=int,
        nargs="*",
        default=[64, 128],
        help="more ensemble sizes for emcee's per-step speed-up (default 64 128)",
    )
    parser.add_argument(
        "--speed-only", action="store_true", help="only emcee's per-step speed-up (no chains)"
    )
    args = parser.parse_args()
    torch.set_num_threads(1)
    cache = args.cache_dir or default_cache_dir() / "bench_samplers"
    print(
        f"torch threads 1, OMP_NUM_THREADS={os.environ.get('OMP_NUM_THREADS')}, load average "
        f"{os.getloadavg()[0]:.1f}, cache {cache}"
    )
    scale = 0.25 if args.quick else 1.0
    emcee_steps, emcee_burn = int(2000 * scale), int(500 * scale)
    hmc_warmup, hmc_samples = int(150 * scale), int(150 * scale)
    chains, depth = 4, args.depth

    data = prepare_synthetic(minutes=args.minutes, seed=0)
    frames = pick_frames(data)
    for name, (w, t, _, leg) in frames.items():
        print(f"frame {name}: test window {w}, frame {t}, acting leg {leg} (0 left, 1 right, -1 none)")

    for d in args.dims:  # each model trained (or loaded) just before it is sampled
        model = train_model(data, d, args.minutes, args.epochs, cache)
        walkers = 2 * d + 2
        for name, (w, t, observed, _) in frames.items():
            print(f"\nd = {d}, {name} frame")
            posterior = HeadHandsLatentPosterior(model.decode, observed, latent_dim=d)
            q = q_at(model, data, w, t)
            gen = torch.Generator().manual_seed(0)
            q_draws = (q.loc + q.scale * torch.randn(512, d, generator=gen, dtype=torch.float64)).numpy()
            rng = np.random.default_rng(0)
            init = initial_from_samples(q_draws, walkers, rng)

            # W per-walker calls against 2 calls of W/2 rows: at most W/2 times faster, reached only if a
            # batch of W/2 rows cost what one row does
            for size in [walkers, *[w for w in args.speed_walkers if w != walkers]]:
                start = initial_from_samples(q_draws, size, np.random.default_rng(0))
                per_vec, per_loop = emcee_speed(
                    posterior, start, steps_vec=50, steps_loop=max(5, int(20 * scale))
                )
                print(
                    f"  emcee per step, W = {size}: vectorised {1e3 * per_vec:.2f} ms, per walker "
                    f"{1e3 * per_loop:.1f} ms: {per_loop / per_vec:.0f}x (target >= 20x; bound W/2 = {size // 2})"
                )
            if args.speed_only:
                continue

            t0 = time.perf_counter()
            e = run_emcee(posterior.log_prob, init, num_steps=emcee_steps, burn_in=emcee_burn, seed=0)
            summary("emcee", e, time.perf_counter() - t0, model, e.num_log_prob_evaluations)

            starts = initial_from_samples(q_draws, chains, np.random.default_rng(1))
            results = {}
            for kernel in ("hmc", "nuts"):
                t0 = time.perf_counter()
                r = run_hmc(
                    posterior, starts, hmc_samples, hmc_warmup, kernel=kernel, seed=0, max_tree_depth=depth
                )
                seconds = time.perf_counter() - t0
                summary(kernel, r, seconds, model, r.num_gradient_evaluations)
                steps = r.sample_stats["n_steps"][r.burn_in :].mean()
                print(
                    f"  {'':14s} step size {np.median(r.adaptation['step_size']):.3g}, "
                    f"{steps:.1f} gradients per iteration, {1e3 * seconds / r.num_gradient_evaluations:.2f} ms "
                    f"per gradient, mean log target {r.samples_log_prob.mean():.1f} (emcee "
                    f"{e.samples_log_prob.mean():.1f})"
                )
                results[kernel] = r

            if name != "kick":
                continue
            t0 = time.perf_counter()
            kish, ((p_left, se_left), (p_right, se_right)) = importance_resampling(
                model, posterior, q, 4000, 1.5, gen
            )
            q_gap = ankle_gap_cm(model, q_draws)
            print(
                f"  remedy (a) importance sampling from q x1.5, 4000 draws: {time.perf_counter() - t0:.1f} s, "
                f"Kish ESS {kish:.1f}, P(left foot up) = {p_left:.3f} +- {se_left:.3f}, P(right foot up) = "
                f"{p_right:.3f} +- {se_right:.3f}; q's own draws: ankle gap {np.median(q_gap):+.1f} cm (median), "
                f"a foot up in {100 * (np.abs(q_gap) > LIFT_CM).mean():.1f} %"
            )
            pool, source = q_draws, "q's 512 draws"
            gap = q_gap
            if min((gap > LIFT_CM).sum(), (gap < -LIFT_CM).sum()) < chains // 2:
                pool = torch.randn(20000, d, generator=gen, dtype=torch.float64).numpy()
                source = "20,000 prior draws"
                gap = ankle_gap_cm(model, pool)
            left_up, right_up = pool[gap > LIFT_CM], pool[gap < -LIFT_CM]
            if min(len(left_up), len(right_up)) < chains // 2:
                print(
                    f"  remedy (b) skipped: {source} hold {len(left_up)} with the left foot up by {LIFT_CM:.0f} cm "
                    f"and {len(right_up)} with the right"
                )
                continue
            both = np.concatenate(
                [
                    initial_from_samples(left_up, chains // 2, np.random.default_rng(2)),
                    initial_from_samples(right_up, chains // 2, np.random.default_rng(3)),
                ]
            )
            t0 = time.perf_counter()
            r = run_hmc(posterior, both, hmc_samples, hmc_warmup, kernel="nuts", seed=1, max_tree_depth=depth)
            seconds = time.perf_counter() - t0
            kept = r.kept_chains()
            kept_gap = ankle_gap_cm(model, kept)
            up = [
                f"{a:.2f}/{b:.2f}"
                for a, b in zip((kept_gap > LIFT_CM).mean(1), (kept_gap < -LIFT_CM).mean(1), strict=True)
            ]
            half = chains // 2
            within = [
                float(np.max(arviz_diagnostics(kept[g])["rhat"])) for g in (slice(0, half), slice(half, None))
            ]
            print(
                f"  remedy (b) NUTS, {half} chains started with each foot up (from {source}): {seconds:.1f} s; "
                f"share of draws with the left / right foot up per chain "
                f"{up}, "
                f"median gap per chain {np.round(np.median(kept_gap, axis=1), 1).tolist()} cm, R-hat all chains "
                f"{np.max(r.diagnostics()['rhat']):.3f}, within the left / right start {within[0]:.3f} / {within[1]:.3f}"
            )


if __name__ == "__main__":
    main()
