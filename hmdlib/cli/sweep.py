"""``hmd sweep``: the paper's hyper-parameter grid (Section 5.2), trained and evaluated run by run.

    hmd sweep --preset reduced --workers 2                       # 40 small runs on synthetic data
    hmd sweep --preset paper --workers 8 --out runs/sweep-paper  # d x n x beta x model = 150 runs
    hmd sweep --models 1,2 --latent-dims 15 --blocks 3 --betas 0.1,1 --set max_epochs=20
    hmd sweep --preset paper --backend ray --address auto --out /shared/sweep-paper  # on a Ray cluster

Each run goes to <out>/runs/<run_id>/ (checkpoint.pt + metrics.json) and is skipped when already
finished with the same config and data; models 3/4 start once their model 0 is finished (and plan it when
the selection lacks it). The results table is <out>/results.csv and <out>/results.json (one row per run).
The base config is the preset's, or --config TOML instead; --set key=value applies last.
With --backend ray every run is a Ray task (--address joins a cluster, none starts a local one with
--workers runs at once); on a cluster --out must be a shared POSIX folder at the same path on every node.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from hmdlib.cli.options import add_cache_dir_option, add_set_option, add_start_frame_option, add_subcommand
from hmdlib.errors import ConfigError


def _list(kind: type, name: str):
    def parse(text: str):
        try:
            values = [kind(v) for v in text.split(",") if v.strip()]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"{name}: expected comma-separated {kind.__name__}s, got {text!r}"
            ) from None
        return values

    return parse


def add_parser(subparsers) -> None:
    p = add_subcommand(
        subparsers,
        "sweep",
        "run the paper's hyper-parameter grid (or a subset) and write the results table",
        __doc__,
    )
    p.add_argument(
        "--preset",
        choices=("reduced", "paper"),
        default="reduced",
        help="grid and base config (default: reduced; see docs/sweep.md)",
    )
    p.add_argument("--config", type=Path, default=None, help="TOML base config instead of the preset's")
    add_set_option(p, "a base-config field")
    p.add_argument(
        "--models", type=_list(int, "--models"), default=None, help="e.g. 1,2 (default: the preset's)"
    )
    p.add_argument(
        "--latent-dims", type=_list(int, "--latent-dims"), default=None, help="d values, e.g. 15,30"
    )
    p.add_argument("--blocks", type=_list(int, "--blocks"), default=None, help="n values, e.g. 3,6")
    p.add_argument("--betas", type=_list(float, "--betas"), default=None, help="beta values, e.g. 0.1,1")
    p.add_argument(
        "--model0-beta",
        type=float,
        default=None,
        help="train one model 0 per (d, n) at this beta, shared by models 3/4 of every beta "
        "(default: one model 0 per (d, n, beta), as in the paper)",
    )
    p.add_argument("--workers", type=int, default=1, help="parallel worker processes (default 1)")
    p.add_argument("--threads", type=int, default=1, help="torch threads per worker (default 1)")
    ray = p.add_argument_group("Ray backend (pip install 'hmdlib[ray]'; docs/sweep.md)")
    ray.add_argument(
        "--backend",
        choices=("local", "ray"),
        default="local",
        help="local: this machine's processes (default); ray: one Ray task per run",
    )
    ray.add_argument(
        "--address",
        default=None,
        help="join this Ray cluster ('auto', 'HOST:6379', 'ray://HOST:10001'); "
        "default: start a local one with --workers runs at once",
    )
    ray.add_argument(
        "--cpus-per-run", type=float, default=None, help="num_cpus of each run's task (default: --threads)"
    )
    ray.add_argument(
        "--gpus-per-run",
        type=float,
        default=None,
        help="num_gpus of each run's task (default: 1 where the cluster has GPUs and device is not cpu)",
    )
    ray.add_argument(
        "--max-retries",
        type=int,
        default=None,
        help="re-runs of a run whose worker or node died (default 3; Python errors are not retried)",
    )
    add_start_frame_option(p)
    p.add_argument(
        "--out",
        type=Path,
        default=None,
        help="sweep folder (default: runs/sweep-<preset>, with --config runs/sweep-<config file's stem>)",
    )
    add_cache_dir_option(p)
    p.add_argument("--dry-run", action="store_true", help="list the planned runs and exit")
    p.add_argument("--progress", action="store_true", help="a progress bar over the runs on stderr")
    p.set_defaults(func=run)


def _ray_options(args: argparse.Namespace):
    from hmdlib.experiments.ray_backend import RayOptions

    return RayOptions(
        address=args.address,
        cpus_per_run=args.cpus_per_run,
        gpus_per_run=args.gpus_per_run,
        max_retries=3 if args.max_retries is None else args.max_retries,
    )


def run(args: argparse.Namespace) -> int:
    from hmdlib.experiments.sweep import PRESETS, base_config, expand_grid, run_sweep

    if args.threads < 1:
        raise ConfigError(f"--threads: need >= 1, got {args.threads}")
    ray_given = [
        name
        for name, value in (
            ("--address", args.address),
            ("--cpus-per-run", args.cpus_per_run),
            ("--gpus-per-run", args.gpus_per_run),
            ("--max-retries", args.max_retries),
        )
        if value is not None
    ]
    if args.backend != "ray" and ray_given:
        raise ConfigError(f"{', '.join(ray_given)}: only with --backend ray")
    base = base_config(args.preset, args.config, args.overrides)
    grid = PRESETS[args.preset].grid.subset(args.models, args.latent_dims, args.blocks, args.betas)
    # another base config is another sweep: its own folder, not the preset's (whose runs it would replace)
    out = args.out or Path("runs") / f"sweep-{args.config.stem if args.config else args.preset}"
    plan = expand_grid(base, grid, out, args.model0_beta)
    if args.dry_run:
        for r in plan:
            after = f"  (after {r.depends_on})" if r.depends_on else ""
            print(f"{r.run_id}{after}")
        print(f"{len(plan)} runs -> {out}")
        return 0
    if args.workers == 1 and args.backend == "local":
        import torch

        torch.set_num_threads(args.threads)

    total = len(plan)
    done = [0]

    def report(event: str, planned, outcome) -> None:
        if event == "start":
            print(f"start    {planned.run_id}", flush=True)
            return
        done[0] += 1
        head = f"[{done[0]:3d}/{total}] {event:8s} {planned.run_id}"
        if outcome.row is not None:
            r = outcome.row
            print(
                f"{head}  pos {r['position_error_cm']:7.2f} cm  legs {r['legs_position_error_cm']:7.2f} cm  "
                f"vel {r['velocity_error_cm_s']:7.2f} cm/s  ({outcome.seconds:.0f} s)",
                flush=True,
            )
        else:
            print(f"{head}  {outcome.error}", flush=True)

    result = run_sweep(
        plan,
        out,
        workers=args.workers,
        cache_dir=args.cache_dir,
        start_frame=args.start_frame,
        callback=report,
        progress=args.progress,
        num_threads=args.threads,
        backend=args.backend,
        ray_options=_ray_options(args) if args.backend == "ray" else None,
    )
    print(
        f"{len(result.ids('trained'))} trained, {len(result.ids('skipped'))} skipped, "
        f"{len(result.failed)} failed in {result.seconds:.0f} s; table {result.csv_path} ({len(result.rows)} rows)"
    )
    for rid, err in result.failed.items():
        print(f"failed {rid}: {err.splitlines()[0] if err else ''}", file=sys.stderr)

    return 1 if result.failed else 0
