"""Benchmarks of the models: training throughput and single-frame streaming latency.

    .venv/bin/python benchmarks/bench_models.py            # full run (about a minute on 2 free cores)
    .venv/bin/python benchmarks/bench_models.py --quick    # fewer repetitions

1. Training throughput of models 1 and 2 (d = 30, n = 3, hidden 256; windows of 16 frames) in windows/s,
   batch 256 and 1024, 2 threads: one step = objective (Eq. 7, S = 1) + backward + Adam. Beside it a naive
   reference: the same model with forward kinematics as 4x4 products joint by joint
   (``forward_kinematics_naive``) and the likelihood as a Python loop over joints with
   ``SE3ConcentratedGaussian``.
2. Streaming latency of model 4 (batch 1, one thread), median and p99 in microseconds, target <= 200 us
   median: (a) naive: re-encode the whole 16-frame history each frame under ``no_grad``;
   (b) :class:`hmdlib.models.StreamingPredictor` (``inference_mode``, cached per-frame embeddings);
   (c) as (b) with the buffer -> pose function compiled by ``torch.jit.trace``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from hmdlib.data.windows import WindowBatch
from hmdlib.geometry import SE3ConcentratedGaussian, so3
from hmdlib.models import StreamingPredictor, build_model
from hmdlib.models.decoder import DecodedPose
from hmdlib.objective import elbo_terms, kl_to_standard_normal, sample_latents
from hmdlib.skeleton import HEAD_AND_HANDS, forward_kinematics, forward_kinematics_naive
from hmdlib.training import RunConfig


def random_batch(num_windows: int, length: int = 16, seed: int = 0) -> WindowBatch:
    g = torch.Generator().manual_seed(seed)
    local = so3.exp(0.3 * torch.randn(num_windows, length, 22, 3, generator=g))
    root = torch.randn(num_windows, length, 3, generator=g) * 0.1
    return WindowBatch(forward_kinematics(local, root), local)


class NaiveDecoder(torch.nn.Module):
    """The same decoder, with 4x4 forward kinematics joint by joint."""

    def __init__(self, decoder):
        super().__init__()
        self.inner = decoder

    @property
    def latent_dim(self):
        return self.inner.latent_dim

    def forward(self, z):
        d = self.inner
        out = d.output(d.act(d.blocks(d.input(z))))
        local = so3.rotation_6d_to_matrix((out[..., :132] + d.identity_6d).unflatten(-1, (22, 6)))
        root = out[..., 132:]
        return DecodedPose(forward_kinematics_naive(local, root, d.skeleton), local, root)


def naive_elbo_loss(model, batch, beta):
    q = model.encode(batch)
    target = model.targets(batch)
    pred = model.decode(sample_latents(q, 1)[0])
    log_lik = sum(
        SE3ConcentratedGaussian(pred[..., j, :, :]).log_prob(target[..., j, :, :]) for j in range(22)
    )
    return -(log_lik.mean() - beta * kl_to_standard_normal(q).mean())


def time_training(setting: int, batch_size: int, steps: int) -> tuple[float, float]:
    """(ours, naive) windows/s. Steps of the two alternate, so that a change in machine load hits both."""
    config = RunConfig(setting=setting, latent_dim=30, num_blocks=3, device="cpu")
    batch = random_batch(batch_size)
    runners = []
    for naive in (False, True):
        model = build_model(config)
        if naive:
            model.decoder = NaiveDecoder(model.decoder)
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        g = torch.Generator().manual_seed(0)

        def step(model=model, opt=opt, g=g, naive=naive):
            loss = (
                naive_elbo_loss(model, batch, 0.01) if naive else elbo_terms(model, batch, 0.01, 1, g)["loss"]
            )
            opt.zero_grad()
            loss.backward()
            opt.step()

        step()  # warm-up
        runners.append(step)
    times: list[list[float]] = [[], []]
    for _ in range(steps):
        for i, step in enumerate(runners):
            t0 = time.perf_counter()
            step()
            times[i].append(time.perf_counter() - t0)
    ours, naive = (batch_size / statistics.median(t) for t in times)  # median step: robust to a busy machine
    return ours, naive


def latencies(fn, frames, repeats: int) -> list[float]:
    out = []
    for i in range(repeats):
        x = frames[i % len(frames)]
        t0 = time.perf_counter_ns()
        fn(x)
        out.append((time.perf_counter_ns() - t0) / 1e3)
    return out


def summary(us: list[float]) -> tuple[float, float]:
    us = sorted(us)
    return statistics.median(us), us[min(len(us) - 1, int(0.99 * len(us)))]


def bench_streaming(repeats: int) -> dict[str, tuple[float, float]]:
    torch.set_num_threads(1)
    config = RunConfig(setting=4, latent_dim=30, num_blocks=3, device="cpu")
    model = build_model(config, load_decoder=False).eval()
    poses = random_batch(1, 64).global_poses[0][:, list(HEAD_AND_HANDS)]  # [64, 3, 4, 4]
    frames = [poses[t] for t in range(64)]
    results = {}

    history: list[torch.Tensor] = []

    @torch.no_grad()
    def naive(x):
        f = torch.cat([x[:, :3, 3], x[:, :3, :3].flatten(-2)], -1).reshape(1, 36)
        history.append(f)
        del history[:-16]
        h = torch.cat([history[0]] * (16 - len(history)) + history, 0)[None]
        return model.decode(model.encode_features(h).loc)[0]

    stream = StreamingPredictor(model)
    for _ in range(50):
        naive(frames[0]), stream.step(frames[0])
    results["naive (re-encode 16 frames, no_grad)"] = summary(latencies(naive, frames, repeats))
    results["StreamingPredictor (inference_mode, cached history)"] = summary(
        latencies(stream.step, frames, repeats)
    )

    jitted = StreamingPredictor(model, jit=True)
    for _ in range(50):
        jitted.step(frames[0])
    ref = StreamingPredictor(model)
    jitted.reset()
    check = all(torch.allclose(jitted.step(f), ref.step(f), atol=1e-4) for f in frames[:20])
    results[f"StreamingPredictor(jit=True) (matches eager: {check})"] = summary(
        latencies(jitted.step, frames, repeats)
    )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    steps = 2 if args.quick else 5
    repeats = 300 if args.quick else 2000

    torch.set_num_threads(2)
    print("Training throughput (windows of 16 frames per second; d=30, n=3, 2 threads)")
    print(f"{'model':>6} {'batch':>6} {'ours':>10} {'naive':>10} {'ratio':>7}")
    for setting in (1, 2):
        for batch_size in (256, 1024):
            ours, naive = time_training(setting, batch_size, steps)
            print(f"{setting:>6} {batch_size:>6} {ours:>10.0f} {naive:>10.0f} {ours / naive:>6.2f}x")

    print("\nStreaming inference, model 4, batch 1, 1 thread (microseconds per frame)")
    results = bench_streaming(repeats)
    base = next(iter(results.values()))[0]
    for name, (median, p99) in results.items():
        print(f"  {name:<55} median {median:7.0f}  p99 {p99:7.0f}  speed-up {base / median:5.2f}x")
    print("  target: median <= 200 us")


if __name__ == "__main__":
    main()
