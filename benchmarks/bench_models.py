"""Benchmarks of the models: training throughput and single-frame streaming latency.

    .venv/bin/python benchmarks/bench_models.py                # full run (a few minutes on 2 shared cores)
    .venv/bin/python benchmarks/bench_models.py --quick        # fewer repetitions
    .venv/bin/python benchmarks/bench_models.py --only streaming --rounds 5

1. Training throughput of models 1 and 2 (d = 30, n = 3, hidden 256; windows of 16 frames) in windows/s,
   batch 256 and 1024, 2 threads: one step = objective (Eq. 7, S = 1) + backward + Adam. Three versions
   of the same model, steps interleaved so that a change in machine load hits all three:
   ``ours`` (the library), ``previous`` (the implementation before the fast paths, rebuilt here:
   ``roma.special_gramschmidt``, joint-by-joint FK with 4x4 output (``bench_geometry.forward_kinematics_per_joint``),
   ``|log(R^T R')|^2`` through the
   quaternion) and ``naive`` (as previous, with 4x4 FK products joint by joint and a Python loop over the
   22 joints' likelihoods).
2. Streaming latency of model 4 (batch 1, one thread), median and p99 in microseconds, target <= 200 us
   median, for the paper-sized model 4 (hidden 256, convolutions of 128 channels: 3.5 MB of float32
   weights) and the streaming-sized one of configs/streaming (hidden 128, 64 channels: 1.1 MB):
   (a) naive: re-encode the whole 16-frame history each frame under ``no_grad``;
   (b) :class:`hmdlib.models.StreamingPredictor` (``inference_mode``, ring buffer of per-frame embeddings);
   (c) ``StreamingPredictor(jit=True)`` (encoder mean and decoder packed on pre-transposed weights,
   ``torch.jit.trace`` + ``freeze``); (d) as (c) for a live stream in world coordinates
   (``canonicalize="headset"``: each step expresses the 16 frames in the newest head pose's frame, inside
   the trace). (a) and (b) on the paper-sized model only.
   Two ways, repeated in ``--rounds`` rounds: *alone* (each candidate runs its steps back to back, as a
   dedicated inference thread would, caches warm) and *interleaved* (the candidates take turns frame by
   frame, so each finds its weights evicted by the others', as after other work on the core). Each round
   reports the wall-clock median and p99 and the median *thread CPU time* (``time.thread_time_ns``), which
   leaves out the time the thread waits for a core on a shared machine but not cache contention.
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import roma
import torch
from bench_geometry import forward_kinematics_per_joint  # benchmarks/, the script's folder, is on sys.path

from hmdlib.data.windows import WindowBatch
from hmdlib.geometry import so3
from hmdlib.models import StreamingPredictor, build_model
from hmdlib.models.decoder import DecodedPose
from hmdlib.objective import elbo_terms, kl_to_standard_normal, sample_latents, se3_log_normalizer
from hmdlib.skeleton import HEAD_AND_HANDS, forward_kinematics, forward_kinematics_naive
from hmdlib.training import RunConfig


def random_batch(num_windows: int, length: int = 16, seed: int = 0) -> WindowBatch:
    g = torch.Generator().manual_seed(seed)
    local = so3.exp(0.3 * torch.randn(num_windows, length, 22, 3, generator=g))
    root = torch.randn(num_windows, length, 3, generator=g) * 0.1
    return WindowBatch(forward_kinematics(local, root), local)


def previous_6d_to_matrix(x):
    return roma.special_gramschmidt(torch.stack([x[..., :3], x[..., 3:]], -1))


def previous_squared_angle(A, B):
    phi = so3.log(A.transpose(-1, -2) @ B)  # quaternion (Shepperd) route
    return (phi * phi).sum(-1)


class PreviousDecoder(torch.nn.Module):
    """The same decoder as before the fast paths: roma Gram-Schmidt, joint-by-joint FK (or naive 4x4 FK)."""

    def __init__(self, decoder, naive: bool):
        super().__init__()
        self.inner = decoder
        self.fk = forward_kinematics_naive if naive else forward_kinematics_per_joint

    @property
    def latent_dim(self):
        return self.inner.latent_dim

    def forward(self, z):
        d = self.inner
        out = d.output(d.act(d.blocks(d.input(z))))
        local = previous_6d_to_matrix((out[..., :132] + d.identity_6d).unflatten(-1, (22, 6)))
        root = out[..., 132:]
        return DecodedPose(self.fk(local, root, d.skeleton), local, root)


def previous_elbo_loss(model, batch, beta, generator, per_joint_loop: bool):
    q = model.encode(batch)
    target = model.targets(batch)
    pred = model.decode(sample_latents(q, 1, generator)[0])
    log_z = se3_log_normalizer()

    def joint_log_lik(P, M):
        t2 = ((P[..., :3, 3] - M[..., :3, 3]) ** 2).sum(-1)
        return -0.5 * (t2 / 0.02**2 + previous_squared_angle(P[..., :3, :3], M[..., :3, :3]) / 0.1**2) - log_z

    if per_joint_loop:
        log_lik = sum(joint_log_lik(pred[..., j, :, :], target[..., j, :, :]) for j in range(22))
    else:
        log_lik = joint_log_lik(pred, target).sum(-1)
    return -(log_lik.mean() - beta * kl_to_standard_normal(q).mean())


VERSIONS = ("ours", "previous", "naive")


def time_training(setting: int, batch_size: int, steps: int) -> list[float]:
    """Windows/s of ``VERSIONS``. Steps alternate, so that a change in machine load hits all of them."""
    config = RunConfig(setting=setting, latent_dim=30, num_blocks=3, device="cpu")
    batch = random_batch(batch_size)
    runners = []
    for version in VERSIONS:
        model = build_model(config)
        if version != "ours":
            model.decoder = PreviousDecoder(model.decoder, naive=version == "naive")
        opt = torch.optim.Adam(model.parameters(), lr=1e-4)
        g = torch.Generator().manual_seed(0)

        def step(model=model, opt=opt, g=g, version=version):
            if version == "ours":
                loss = elbo_terms(model, batch, 0.01, 1, g)["loss"]
            else:
                loss = previous_elbo_loss(model, batch, 0.01, g, per_joint_loop=version == "naive")
            opt.zero_grad()
            loss.backward()
            opt.step()

        step()  # warm-up
        runners.append(step)
    times: list[list[float]] = [[] for _ in runners]
    for _ in range(steps):
        for i, step in enumerate(runners):
            t0 = time.perf_counter()
            step()
            times[i].append(time.perf_counter() - t0)
    return [batch_size / statistics.median(t) for t in times]  # median step: robust to a busy machine


def summary(wall_us: list[float], cpu_us: list[float]) -> tuple[float, float, float]:
    """(wall median, wall p99, thread-CPU median) in microseconds."""
    wall = sorted(wall_us)
    return statistics.median(wall), wall[min(len(wall) - 1, int(0.99 * len(wall)))], statistics.median(cpu_us)


STREAMING_MODELS = {
    # name: (RunConfig fields); both are setting 4, d = 30, n = 3 (weights random: latency only)
    "paper-sized (hidden 256, conv 128)": {"hidden_dim": 256, "sequence_channels": 128},
    "streaming-sized (hidden 128, conv 64)": {"hidden_dim": 128, "sequence_channels": 64},
}


def weight_megabytes(model: torch.nn.Module) -> float:
    return sum(p.numel() * p.element_size() for p in model.parameters()) / 1e6


def weight_traffic(repeats: int) -> list[tuple[float, float]]:
    """Why batch-1 latency depends on model size: microseconds per [1, 256] x [256, 256] product when the
    products cycle through 0.25 to 8 MB of distinct float32 weight matrices (one thread). Once the set
    exceeds a core's L2 cache, every product streams its 256 KB from further away."""
    torch.set_num_threads(1)
    x = torch.randn(1, 256)
    out = []
    for count in (1, 4, 8, 16, 32):
        weights = [torch.randn(256, 256) for _ in range(count)]
        times = []
        for _ in range(max(repeats // count, 20)):
            t0 = time.perf_counter_ns()
            for w in weights:
                torch.mm(x, w)
            times.append((time.perf_counter_ns() - t0) / 1e3 / count)
        out.append((count * 256 * 256 * 4 / 1e6, statistics.median(times[5:])))
    return out


def time_steps(candidates: dict, frames: list, repeats: int, rounds: int) -> dict[str, dict[str, list]]:
    """Per step of each ``candidates[name](frame)``: :func:`summary` per round, ``alone`` (each candidate's
    ``repeats`` steps back to back) and ``interleaved`` (frame by frame, candidates in turn), after a warm-up."""
    for fn in candidates.values():
        for f in frames:
            fn(f)  # warm-up
    results: dict[str, dict[str, list[tuple[float, float, float]]]] = {
        mode: {name: [] for name in candidates} for mode in ("alone", "interleaved")
    }
    for _ in range(rounds):
        # alone: each candidate runs `repeats` steps back to back (a dedicated inference thread, warm caches)
        for name, fn in candidates.items():
            wall, cpu = [], []
            for i in range(repeats):
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                fn(frames[i % len(frames)])
                c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
                wall.append((t1 - t0) / 1e3)
                cpu.append((c1 - c0) / 1e3)
            results["alone"][name].append(summary(wall, cpu))
        # interleaved frame by frame: the other candidates' weights evict this one's from the caches, as
        # other work on the core would between two frames of a real application
        walls: dict[str, list[float]] = {name: [] for name in candidates}
        cpus: dict[str, list[float]] = {name: [] for name in candidates}
        for i in range(repeats):
            x = frames[i % len(frames)]
            for name, fn in candidates.items():
                t0, c0 = time.perf_counter_ns(), time.thread_time_ns()
                fn(x)
                c1, t1 = time.thread_time_ns(), time.perf_counter_ns()
                walls[name].append((t1 - t0) / 1e3)
                cpus[name].append((c1 - c0) / 1e3)
        for name in candidates:
            results["interleaved"][name].append(summary(walls[name], cpus[name]))
    return results


def bench_streaming(repeats: int, rounds: int) -> dict[str, dict[str, list[tuple[float, float, float]]]]:
    """Per mode ("alone", "interleaved") and candidate, one (median, p99, CPU median) per round.

    Candidates: for the paper-sized model 4, (a) naive, (b) eager StreamingPredictor, (c) jit, (d) jit
    with canonicalize="headset"; for the streaming-sized model 4 (configs/streaming/model4.toml), (c) and
    (d). Each jit path is checked against the eager step of its own model before timing.
    """
    torch.set_num_threads(1)
    poses = random_batch(1, 64).global_poses[0][:, list(HEAD_AND_HANDS)]  # [64, 3, 4, 4]
    frames = [poses[t] for t in range(64)]
    candidates = {}
    for label, fields in STREAMING_MODELS.items():
        config = RunConfig(setting=4, latent_dim=30, num_blocks=3, device="cpu", **fields)
        model = build_model(config, load_decoder=False).eval()
        jitted, ref = StreamingPredictor(model, jit=True), StreamingPredictor(model)
        check = all(torch.allclose(jitted.step(f), ref.step(f), atol=1e-5) for f in frames * 2)
        size = f"{weight_megabytes(model):.1f} MB"
        if not candidates:  # the naive and eager ways on the paper-sized model only
            history: list[torch.Tensor] = []

            @torch.no_grad()
            def naive(x, model=model, history=history):
                f = torch.cat([x[:, :3, 3], x[:, :3, :3].flatten(-2)], -1).reshape(1, 36)
                history.append(f)
                del history[:-16]
                h = torch.cat([history[0]] * (16 - len(history)) + history, 0)[None]
                return model.decode(model.encode_features(h).loc)[0]

            candidates[f"{label}, {size}: naive (re-encode 16 frames, no_grad)"] = naive
            candidates[f"{label}, {size}: StreamingPredictor (eager)"] = StreamingPredictor(model).step
        candidates[f"{label}, {size}: StreamingPredictor(jit=True) (matches eager: {check})"] = jitted.step
        # a live stream in world coordinates: canonicalised at the newest head pose inside the trace
        world, world_ref = (StreamingPredictor(model, jit=j, canonicalize="headset") for j in (True, False))
        check = all(torch.allclose(world.step(f), world_ref.step(f), atol=1e-4) for f in frames * 2)
        candidates[f"{label}, {size}: jit=True, canonicalize='headset' (matches eager: {check})"] = world.step
    return time_steps(candidates, frames, repeats, rounds)


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--quick", action="store_true")
    parser.add_argument("--only", choices=("training", "streaming"), default=None)
    parser.add_argument("--rounds", type=int, default=3, help="streaming measurement rounds")
    args = parser.parse_args()
    steps = 2 if args.quick else 5
    repeats = 300 if args.quick else 2000
    print(f"torch {torch.__version__}, load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs")

    if args.only in (None, "training"):
        torch.set_num_threads(2)
        print("Training throughput (windows of 16 frames per second; d=30, n=3, 2 threads)")
        print(
            f"{'model':>6} {'batch':>6} {'ours':>8} {'previous':>9} {'naive':>8} {'vs prev':>8} {'vs naive':>9}"
        )
        for setting in (1, 2):
            for batch_size in (256, 1024):
                ours, prev, naive = time_training(setting, batch_size, steps)
                print(
                    f"{setting:>6} {batch_size:>6} {ours:>8.0f} {prev:>9.0f} {naive:>8.0f} "
                    f"{ours / prev:>7.2f}x {ours / naive:>8.2f}x"
                )

    if args.only in (None, "streaming"):
        print(
            f"\nStreaming inference, model 4, batch 1, 1 thread (microseconds per frame), {args.rounds} rounds;"
            " speed-up against the naive way"
        )
        results = bench_streaming(repeats, args.rounds)
        for mode, table in results.items():
            print(f"  {mode}:")
            base = min(r[0] for r in next(iter(table.values())))
            for name, rows in table.items():
                medians = [r[0] for r in rows]
                print(
                    f"    {name:<100} median best {min(medians):6.0f} (rounds {min(medians):.0f}-{max(medians):.0f})"
                    f"  p99 best {min(r[1] for r in rows):6.0f}  CPU-time median best {min(r[2] for r in rows):5.0f}"
                    f"  speed-up {base / min(medians):5.2f}x"
                )
        print(f"  target: median <= 200 us; load average now {os.getloadavg()[0]:.1f}")
        print("  weight traffic: [1, 256] x [256, 256] products cycling through N distinct weight matrices")
        for megabytes, us in weight_traffic(repeats):
            print(f"    working set {megabytes:5.2f} MB: {us:5.1f} us per product")


if __name__ == "__main__":
    main()
