"""``hmd figures``: the paper's result figures (Figs. 4-7) from a sweep's results table, as PNG files.

    hmd figures --results runs/sweep-reduced/results.csv --out docs/figures

Writes <out>/<prefix>fig4_qualitative.png (needs the checkpoints named in the table and their data; skip
with --no-qualitative), <prefix>fig5_position.png, <prefix>fig6_velocity.png, <prefix>fig7_acceleration.png.
Fig. 4 shows, per model, the run with the lowest position error unless --setting d,n,beta picks one.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hmdlib.cli.options import add_subcommand
from hmdlib.errors import ConfigError


def add_parser(subparsers) -> None:
    p = add_subcommand(subparsers, "figures", "plot Figs. 4-7 of the paper from a sweep's results table", __doc__)
    p.add_argument("--results", type=Path, required=True, help="results.csv or results.json of `hmd sweep`")
    p.add_argument("--out", type=Path, required=True, help="folder for the PNG files")
    p.add_argument("--prefix", default="sweep_", help="file-name prefix (default: sweep_)")
    p.add_argument("--models", default="1,2,3,4", help="models to plot (default: 1,2,3,4)")
    p.add_argument("--setting", default=None, metavar="D,N,BETA", help="Fig. 4: the runs of this setting")
    p.add_argument(
        "--window", type=int, default=None, help="Fig. 4: test-window index (default: most walking)"
    )
    p.add_argument("--no-qualitative", action="store_true", help="skip Fig. 4 (no checkpoints needed)")
    p.add_argument("--dpi", type=int, default=130, help="resolution (default 130)")
    p.add_argument(
        "--cache-dir", type=Path, default=None, help="data cache (default: $HMD_CACHE_DIR or ~/.cache/hmdlib)"
    )
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from hmdlib.experiments.results import read_results
    from hmdlib.plots import figures

    try:
        models = [int(m) for m in args.models.split(",") if m.strip()]
    except ValueError:
        raise ConfigError(f"--models: expected comma-separated integers, got {args.models!r}") from None
    setting = None
    if args.setting is not None:
        parts = args.setting.split(",")
        try:
            d, n, beta = int(parts[0]), int(parts[1]), float(parts[2])
        except (ValueError, IndexError):
            raise ConfigError(
                f"--setting: expected D,N,BETA (e.g. 30,3,0.01), got {args.setting!r}"
            ) from None
        setting = {"latent_dim": d, "num_blocks": n, "beta": beta}
    table = read_results(args.results)
    args.out.mkdir(parents=True, exist_ok=True)
    made = {
        "fig5_position": figures.figure5_position_errors(table, models),
        "fig6_velocity": figures.figure6_velocity_errors(table, models),
        "fig7_acceleration": figures.figure7_accelerations(table, models),
    }
    if not args.no_qualitative:
        gt, preds, info = figures.qualitative_inputs(
            table, models, setting, window=args.window, cache_dir=args.cache_dir
        )
        made["fig4_qualitative"] = figures.figure4_qualitative(gt, preds)
        print(f"Fig. 4: test window {info['window']} ({info['sequence']}, frame {info['start']})")
    for name, fig in made.items():
        path = args.out / f"{args.prefix}{name}.png"
        fig.savefig(path, dpi=args.dpi)
        plt.close(fig)
        print(f"wrote {path}")
    return 0
