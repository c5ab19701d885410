"""One training step of models 0-4 beside its networks-only bound: the cost the sweep multiplies by 150.

    .venv/bin/python benchmarks/bench_training_step.py             # batch 256, d = 30, n = 3, hidden 256
    .venv/bin/python benchmarks/bench_training_step.py --quick     # fewer steps
    .venv/bin/python benchmarks/bench_training_step.py --threads 2 --batch-size 64

*full*: what :func:`hmdlib.training.train` does per batch: the config's objective (Eq. 7 with S = 1 for models
0-2, posterior matching against model 0's frozen encoder for 3 and 4, whose decoder is frozen), backward, Adam.
*bound*: the same encoder and decoder networks, batch, threads and optimiser, with the 6D-to-rotation map,
the forward kinematics and the SE(3) likelihood removed: the decoder's last linear layer feeds a squared
error against a fixed target of its shape (models 0-2); models 3 and 4 keep the matching KL and run the
decoder's layers once under ``no_grad`` where the full step decodes a sample for its monitoring terms.
Steps of the two alternate, so a change in the machine's load hits both. Reported: the median wall time and
the median *thread CPU time* (``time.thread_time``: leaves out the time spent waiting for a core on a shared
machine; with one torch thread it is the whole step's CPU), windows/s, the ratio full / bound throughput
(goal >= 0.9), and for the full step of each model the operators that take the most CPU (torch.profiler).
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.distributions import Normal, kl_divergence

from hmdlib.data.windows import WindowBatch
from hmdlib.geometry import so3
from hmdlib.models import build_model
from hmdlib.models.encoders import PoseEncoder
from hmdlib.models.vae import BODY_DIM
from hmdlib.objective import elbo_terms, kl_to_standard_normal, sample_latents
from hmdlib.objective.posterior_matching import posterior_matching_terms
from hmdlib.skeleton import forward_kinematics
from hmdlib.training import RunConfig


def random_batch(num_windows: int, length: int = 16, seed: int = 0) -> WindowBatch:
    g = torch.Generator().manual_seed(seed)
    local = so3.exp(0.3 * torch.randn(num_windows, length, 22, 3, generator=g))
    root = torch.randn(num_windows, length, 3, generator=g) * 0.1
    return WindowBatch(forward_kinematics(local, root), local)


def decoder_layers(decoder, z):
    """The decoder's networks only: z -> its 6 x 22 (+ 3) raw outputs."""
    return decoder.output(decoder.act(decoder.blocks(decoder.input(z))))


def make_steps(setting: int, batch: WindowBatch, args):
    config = RunConfig(
        setting=setting,
        latent_dim=args.latent_dim,
        num_blocks=args.blocks,
        hidden_dim=args.hidden,
        beta=0.01,
        device="cpu",
    )
    model = build_model(config, load_decoder=False)
    teacher = None
    if setting in (3, 4):
        model.freeze_decoder()
        teacher = PoseEncoder(BODY_DIM, config.latent_dim, config.num_blocks, config.hidden_dim)
        teacher.requires_grad_(False).eval()
    params = [p for p in model.parameters() if p.requires_grad]
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():  # the bound's fixed target, of the raw decoder output's shape
        q = model.encode(batch)
        target = torch.zeros_like(decoder_layers(model.decoder, q.loc))

    opt_full, opt_bound = torch.optim.Adam(params, lr=1e-4), torch.optim.Adam(params, lr=1e-4)

    def full(opt=opt_full):
        if teacher is None:
            loss = elbo_terms(model, batch, config.beta, 1, g)["loss"]
        else:
            loss = posterior_matching_terms(model, teacher, batch, g)["loss"]
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    def bound(opt=opt_bound):
        q = model.encode(batch)
        if teacher is None:
            z = sample_latents(q, 1, g)[0]
            out = decoder_layers(model.decoder, z)
            loss = ((out - target) ** 2).sum(-1).mean() + config.beta * kl_to_standard_normal(q).mean()
        else:
            with torch.no_grad():
                q0 = teacher(model.target_body_features(batch))
            loss = kl_divergence(Normal(q0.loc, q0.scale), q).sum(-1).mean()
            with torch.no_grad():  # the full step's monitoring decode of one sample, networks only
                decoder_layers(model.decoder, sample_latents(q, 1, g))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()

    return full, bound


def time_pair(full, bound, steps: int) -> dict[str, list[float]]:
    full(), bound()  # warm-up
    out = {"full_wall": [], "full_cpu": [], "bound_wall": [], "bound_cpu": []}
    for _ in range(steps):
        for name, fn in (("full", full), ("bound", bound)):
            w0, c0 = time.perf_counter(), time.thread_time()
            fn()
            out[f"{name}_cpu"].append(time.thread_time() - c0)
            out[f"{name}_wall"].append(time.perf_counter() - w0)
    return {k: statistics.median(v) for k, v in out.items()}


def top_ops(fn, rows: int) -> str:
    from torch.profiler import ProfilerActivity, profile

    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(3):
            fn()
    return prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=rows)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--batch-size", type=int, default=256)
    parser.add_argument("--latent-dim", type=int, default=30)
    parser.add_argument("--blocks", type=int, default=3)
    parser.add_argument("--hidden", type=int, default=256)
    parser.add_argument("--threads", type=int, default=1, help="torch threads (the sweep uses 1 per run)")
    parser.add_argument("--steps", type=int, default=30)
    parser.add_argument("--quick", action="store_true", help="10 steps")
    parser.add_argument("--profile-rows", type=int, default=8, help="profiler rows per model (0: none)")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    steps = 10 if args.quick else args.steps
    batch = random_batch(args.batch_size)
    print(
        f"one training step, batch {args.batch_size} windows of 16 frames, d = {args.latent_dim}, "
        f"n = {args.blocks}, hidden {args.hidden}, {args.threads} thread(s), median of {steps} steps"
    )
    print(
        f"{'model':>5} | {'full ms (cpu)':>14} | {'bound ms (cpu)':>15} | {'full win/s':>10} | "
        f"{'bound win/s':>11} | ratio cpu | ratio wall"
    )
    profiles = {}
    for setting in range(5):
        full, bound = make_steps(setting, batch, args)
        t = time_pair(full, bound, steps)
        ratio_cpu = t["bound_cpu"] / t["full_cpu"]
        ratio_wall = t["bound_wall"] / t["full_wall"]
        print(
            f"{setting:>5} | {1e3 * t['full_wall']:6.1f} ({1e3 * t['full_cpu']:5.1f}) | "
            f"{1e3 * t['bound_wall']:6.1f} ({1e3 * t['bound_cpu']:6.1f}) | "
            f"{args.batch_size / t['full_cpu']:10.0f} | {args.batch_size / t['bound_cpu']:11.0f} | "
            f"{ratio_cpu:9.2f} | {ratio_wall:10.2f}",
            flush=True,
        )
        if args.profile_rows:
            profiles[setting] = top_ops(full, args.profile_rows)
    print("ratio = full throughput / bound throughput (goal >= 0.9); win/s from the thread CPU time")
    for setting, table in profiles.items():
        print(f"\nmodel {setting}, full step: operators by self CPU time (3 steps)\n{table}")


if __name__ == "__main__":
    main()
