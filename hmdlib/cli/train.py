"""``hmd train``: train one of the five models from a TOML config, with ``--set key=value`` overrides.

    hmd train --config configs/model1.toml --set beta=0.1 --set latent_dim=30 --run-dir runs/model1

Writes ``<run-dir>/checkpoint.pt`` after every epoch and continues an interrupted run of the same config
and data. Prints a one-line summary per epoch and the final validation metrics.

Training a finished run on for more epochs (the other fields as before):

    hmd train --config configs/model1.toml --continue --set max_epochs=200

keeps its epochs and history and trains the epochs up to the new max_epochs. A cosine lr_schedule also needs
--cosine-restart: the new epochs follow a fresh cosine from lr (the epochs already trained followed the
cosine of the old max_epochs; the checkpoint records both). A run that stopped early stays stopped.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from hmdlib.cli.options import add_cache_dir_option, add_set_option, add_subcommand
from hmdlib.errors import ConfigError


def add_parser(subparsers) -> None:
    p = add_subcommand(subparsers, "train", "train a model (settings 0-4 of the paper)", __doc__)
    p.add_argument(
        "--config", type=Path, default=None, help="TOML file of RunConfig fields (default: the defaults)"
    )
    add_set_option(p)
    p.add_argument(
        "--run-dir", type=Path, default=None, help="where the checkpoint goes (default: runs/<name>)"
    )
    add_cache_dir_option(p)
    again = p.add_mutually_exclusive_group()
    again.add_argument("--restart", action="store_true", help="ignore and overwrite an existing checkpoint")
    again.add_argument(
        "--continue",
        dest="continue_run",
        action="store_true",
        help="train the run in the run dir on to a larger max_epochs (--set max_epochs=N), keeping its epochs",
    )
    p.add_argument(
        "--cosine-restart",
        action="store_true",
        help="with --continue on a cosine lr_schedule: the new epochs follow a new cosine from lr",
    )
    p.add_argument("--progress", action="store_true", help="show tqdm progress bars on stderr")
    p.add_argument("--print-config", action="store_true", help="print the resolved config as JSON and exit")
    p.set_defaults(func=run)


def prepare_data(config, cache_dir=None, progress: bool = False):
    """The ``PreparedData`` a config names (synthetic or real), cached: the sweep's, one way for both."""
    from hmdlib.experiments.sweep import prepare_sweep_data

    return prepare_sweep_data(config, cache_dir, progress)


def run(args: argparse.Namespace) -> int:
    from hmdlib.training import load_config, train

    config = load_config(args.config, args.overrides)
    if args.print_config:
        print(json.dumps(config.to_dict(), indent=2))
        return 0
    run_dir = args.run_dir or Path("runs") / config.name
    data = prepare_data(config, args.cache_dir, args.progress)

    def report(epoch: int, entry: dict) -> None:
        print(
            f"epoch {epoch:4d}  train loss {entry['train_loss']:10.2f}  val loss {entry['val_loss']:10.2f}  "
            f"val kl {entry['val_kl']:7.2f}  val pos {100 * entry['val_position_error']:6.2f} cm  "
            f"val ang {entry['val_angle_error']:.3f} rad",
            flush=True,
        )

    if args.cosine_restart and not args.continue_run:
        raise ConfigError("--cosine-restart only applies with --continue")
    result = train(
        config,
        data,
        run_dir,
        progress=args.progress,
        resume=not args.restart,
        callbacks=[report],
        continue_run=args.continue_run,
        cosine_restart=args.cosine_restart,
    )
    if result.loaded:
        how = "loaded (already finished)"
        if result.stopped_early and args.continue_run and len(result.history) < config.max_epochs:
            how = f"loaded (stopped early at epoch {len(result.history)}: continuing adds no epoch)"
    elif result.continued:
        how = f"continued to epoch {len(result.history)}"
    else:
        how = "resumed and finished" if result.resumed else "finished"
    scalars = {k: round(v, 5) for k, v in result.metrics.items() if isinstance(v, float)}
    print(f"{config.name}: {how}; checkpoint {result.checkpoint_path}", file=sys.stdout)
    print(json.dumps(scalars, indent=2))
    return 0
