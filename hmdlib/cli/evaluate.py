"""``hmd evaluate``: the metrics of a trained model or of a baseline on the test windows.

    hmd evaluate --checkpoint runs/model2/checkpoint.pt [--mode mean|sample]
    hmd evaluate --baseline knn --history 16 [--data synthetic | --data bandai | --data PATH ...]

Prints the table of the paper's metrics (Eqs. 8-12, full body and legs) and the field's (MPJPE, MPJRE, ...),
and writes them, with per-joint errors, to a JSON file (atomically; default runs/evaluation/<label>.json).
A checkpoint is evaluated on the data of its own config unless --data says otherwise; baselines are fitted on
the train split (the MLP stops early on the validation split) and evaluated on the test split.
"""

from __future__ import annotations

import argparse
import datetime
from pathlib import Path

from hmdlib.atomic_write import atomic_write_json
from hmdlib.cli.options import add_cache_dir_option, add_start_frame_option, add_subcommand
from hmdlib.errors import ConfigError


def add_parser(subparsers) -> None:
    p = add_subcommand(
        subparsers, "evaluate", "evaluate a checkpoint or a baseline on the test split", __doc__
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--checkpoint", type=Path, help="a checkpoint written by `hmd train`")
    what.add_argument(
        "--baseline", choices=("mean", "knn", "mlp"), help="a simple baseline instead of a model"
    )
    p.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="SOURCE",
        help="'synthetic' (default for baselines), or real sources: bandai, cmu, amass or BVH/npz files/folders",
    )
    p.add_argument(
        "--minutes", type=float, default=30.0, help="synthetic data: minutes generated (default 30)"
    )
    p.add_argument("--data-seed", type=int, default=0, help="synthetic data: generator seed (default 0)")
    p.add_argument(
        "--frame", choices=("pelvis", "headset"), default=None, help="canonical frame (default: pelvis)"
    )
    p.add_argument(
        "--mode", choices=("mean", "sample"), default="mean", help="checkpoint: decode E[z] or a sample"
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the sampling (mode=sample) or of the baseline"
    )
    p.add_argument("--history", type=int, default=1, help="baselines knn/mlp: frames of history (1 or 16)")
    p.add_argument("--k", type=int, default=8, help="baseline knn: neighbours (default 8)")
    p.add_argument("--max-epochs", type=int, default=60, help="baseline mlp: epoch limit (early stopping)")
    add_start_frame_option(p)
    p.add_argument(
        "--label", default=None, help="name of this result (default: from the checkpoint/baseline)"
    )
    p.add_argument(
        "--output", type=Path, default=None, help="JSON file (default: runs/evaluation/<label>.json)"
    )
    add_cache_dir_option(p)
    p.add_argument("--progress", action="store_true", help="show progress bars on stderr")
    p.set_defaults(func=run)


def _prepare(sources, frame: str, minutes: float, data_seed: int, cache_dir, progress: bool):
    from hmdlib.data.datasets import prepare_real, prepare_synthetic

    if sources == ["synthetic"]:
        return prepare_synthetic(minutes, data_seed, frame, cache_dir, progress)
    if "synthetic" in sources:
        raise ConfigError("--data: 'synthetic' cannot be mixed with real sources")
    return prepare_real(sources, frame=frame, cache_dir=cache_dir, progress=progress)


def run(args: argparse.Namespace) -> int:
    import torch

    from hmdlib.evaluation.metrics import evaluate_poses, format_metrics_table, per_joint_errors

    method: dict
    if args.checkpoint is not None:
        from hmdlib.models import predict
        from hmdlib.training import load_checkpoint

        model, config, metadata = load_checkpoint(args.checkpoint)
        frame = args.frame or config.frame
        if args.data is None:
            sources = ["synthetic"] if config.data_source == "synthetic" else list(config.data_paths)
            minutes, data_seed = config.data_minutes, config.data_seed
        else:
            sources, minutes, data_seed = args.data, args.minutes, args.data_seed
        data = _prepare(sources, frame, minutes, data_seed, args.cache_dir, args.progress)
        generator = torch.Generator().manual_seed(args.seed)
        with torch.no_grad():
            predicted = predict(model, data.test, mode=args.mode, generator=generator)
        label = args.label or f"{config.name}-{args.mode}"
        method = {
            "kind": "checkpoint",
            "checkpoint": str(args.checkpoint),
            "config": config.to_dict(),
            "mode": args.mode,
            "seed": args.seed,
            "trained_on": metadata.get("manifest_hash"),
        }
    else:
        from hmdlib.evaluation.baselines import build_baseline

        frame = args.frame or "pelvis"
        sources = args.data or ["synthetic"]
        data = _prepare(sources, frame, args.minutes, args.data_seed, args.cache_dir, args.progress)
        kwargs: dict = {"seed": args.seed}
        if args.baseline == "knn":
            kwargs.update(k=args.k, history=args.history)
        elif args.baseline == "mlp":
            kwargs.update(history=args.history, max_epochs=args.max_epochs)
        baseline = build_baseline(args.baseline, **kwargs).fit(data.train, data.validation)
        predicted = baseline.predict(data.test)
        label = (
            args.label
            or {
                "mean": "mean-pose",
                "knn": f"knn{args.k}-h{args.history}",
                "mlp": f"mlp-h{args.history}",
            }[args.baseline]
        )
        method = {"kind": "baseline", "baseline": repr(baseline), **kwargs}

    target = torch.cat([b.global_poses for b in data.test.iterate(64, shuffle=False)])
    fps = float(data.test.fps)
    metrics = evaluate_poses(predicted, target, fps=fps, start_frame=args.start_frame)
    per_joint = {k: v.tolist() for k, v in per_joint_errors(predicted, target, fps, args.start_frame).items()}
    source_name = "synthetic" if sources == ["synthetic"] else "+".join(map(str, sources))
    print(format_metrics_table(metrics, title=f"{label} on {source_name} test ({frame} frame)"))

    output = args.output or Path("runs") / "evaluation" / f"{label}.json"
    payload = {
        "label": label,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "method": method,
        "data": {
            "sources": [str(s) for s in sources],
            "frame": frame,
            "manifest_hash": data.manifest_hash,
            "test_windows": len(data.test),
            "window_length": data.test.length,
            "fps": fps,
        },
        "start_frame": args.start_frame,
        "metrics": metrics,
        "per_joint": per_joint,
    }
    atomic_write_json(output, payload)
    print(f"wrote {output}")
    return 0
