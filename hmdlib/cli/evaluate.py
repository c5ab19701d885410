"""``hmd evaluate``: the metrics of a trained model or of a baseline, on a held-out split or on whole datasets.

    hmd evaluate --checkpoint runs/model2/checkpoint.pt [--mode mean|sample [--samples 20 --every 16]]
    hmd evaluate --baseline knn --history 16 [--data synthetic | --data bandai | --data PATH ...]
    hmd evaluate --baseline mlp --data bandai --test-data cmu amass --save-baseline runs/mlp.pt
    hmd evaluate --baseline-file runs/mlp.pt --test-data cmu amass
    hmd evaluate --course-model model4_matched_variance --mode sample --samples 20 --every 16

What is scored:

* without --test-data, the test split of --data (5 % of each dataset's sequences, held out), and the output
  says so: "test split, n of N windows". A checkpoint uses the data of its own config unless --data says
  otherwise; an empty split is an error naming the data. A shipped course model (--course-model, see
  `hmd course list`) is scored on the test split of the course world it was trained on. A checkpoint of a
  run still training or interrupted is scored at its best epoch so far, and the output says so.
* --test-data SOURCE ...: every 64-frame window (stride 4) of each source, no split, one result (and one
  table row) per source; every file left out (shorter than 64 frames at 30 Hz, or rejected by its importer)
  is named.

Baselines (--baseline) are fitted on the train split of --data (the MLP stops early on its validation
split), in the --frame given (default pelvis); --save-baseline writes the fitted baseline (atomically, a
file that --baseline-file loads). --every K / --sample-windows N score a subset of the windows (for
--samples S > 1, whose memory grows with S x windows), stated in the output.

Prints a table of the paper's metrics (Eqs. 8-12, full body and legs) and the field's (MPJPE, MPJRE, ...)
per set, then the smoothness of the prediction against the truth's per body part (mean |acceleration|
and |jerk|, their ratio), and with --samples S >= 2 how often the samples' central --interval-level
(default 90 %) per-coordinate intervals hold the true joints, per body part, beside what a calibrated
sampler with S samples scores; and writes them, with per-joint errors, to a JSON file (atomically;
default runs/evaluation/<label>.json).
"""

from __future__ import annotations

import argparse
import datetime
from pathlib import Path

from hmdlib.atomic_write import atomic_write_json
from hmdlib.cli.options import add_cache_dir_option, add_start_frame_option, add_subcommand, path_name
from hmdlib.errors import ConfigError


def add_parser(subparsers) -> None:
    p = add_subcommand(
        subparsers,
        "evaluate",
        "evaluate a checkpoint or a baseline on a test split or whole datasets",
        __doc__,
    )
    what = p.add_mutually_exclusive_group(required=True)
    what.add_argument("--checkpoint", type=Path, help="a checkpoint written by `hmd train`")
    what.add_argument(
        "--baseline", choices=("mean", "knn", "mlp"), help="a simple baseline, fitted on --data"
    )
    what.add_argument(
        "--baseline-file", type=Path, help="a fitted baseline written by --save-baseline (not refitted)"
    )
    what.add_argument(
        "--course-model",
        metavar="NAME",
        help="a model shipped with the course (`hmd course list`), on its world's test split",
    )
    p.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="SOURCE",
        help="'synthetic' (default for baselines), or real sources: bandai, cmu, amass or BVH/npz "
        "files/folders: what a baseline is fitted on, and whose test split is scored without --test-data",
    )
    p.add_argument(
        "--test-data",
        nargs="+",
        default=None,
        metavar="SOURCE",
        help="score every 64-frame window of each source (bandai, cmu, amass or BVH/npz files/folders), "
        "no split, one result per source",
    )
    p.add_argument(
        "--minutes", type=float, default=30.0, help="synthetic data: minutes generated (default 30)"
    )
    p.add_argument("--data-seed", type=int, default=0, help="synthetic data: generator seed (default 0)")
    p.add_argument(
        "--frame",
        choices=("pelvis", "headset"),
        default=None,
        help="canonical frame of the windows and of a baseline's inputs (default: the checkpoint's, the "
        "baseline file's, or pelvis)",
    )
    p.add_argument(
        "--mode", choices=("mean", "sample"), default="mean", help="checkpoint: decode E[z] or samples"
    )
    p.add_argument(
        "--samples", type=int, default=1, help="checkpoint, --mode sample: poses drawn per frame (default 1)"
    )
    p.add_argument(
        "--every", type=int, default=None, metavar="K", help="score every K-th window only (default: all)"
    )
    p.add_argument(
        "--sample-windows",
        type=int,
        default=None,
        metavar="N",
        help="score at most N evenly spaced windows of each set (default: all)",
    )
    p.add_argument(
        "--interval-level",
        type=float,
        default=0.9,
        metavar="LEVEL",
        help="--samples S >= 2: level of the samples' central per-coordinate intervals whose coverage of "
        "the true joints is reported (default 0.9)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the sampling (mode=sample) or of the baseline"
    )
    p.add_argument("--history", type=int, default=1, help="baselines knn/mlp: frames of history (1 or 16)")
    p.add_argument("--k", type=int, default=8, help="baseline knn: neighbours (default 8)")
    p.add_argument("--max-epochs", type=int, default=60, help="baseline mlp: epoch limit (early stopping)")
    p.add_argument(
        "--save-baseline",
        type=Path,
        default=None,
        metavar="PATH",
        help="--baseline: write the fitted baseline",
    )
    add_start_frame_option(p, default=None, default_text="0; a course model: 15, as in its manifest")
    p.add_argument(
        "--label",
        type=path_name,
        default=None,
        help="name of this result (default: from the checkpoint/baseline)",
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


def _source_name(sources) -> str:
    return "synthetic" if list(sources) == ["synthetic"] else "+".join(map(str, sources))


def _check_arguments(args: argparse.Namespace) -> None:
    if args.save_baseline is not None and args.baseline is None:
        raise ConfigError("--save-baseline: only with --baseline (a baseline fitted here)")
    if args.test_data is not None and "synthetic" in args.test_data:
        raise ConfigError(
            "--test-data: 'synthetic' has no whole-dataset form; its test split is --data synthetic"
        )
    if args.course_model is not None and args.data is not None:
        raise ConfigError(
            "--course-model and --data: a course model is scored on its own world's test split (or on --test-data)"
        )
    if args.test_data is not None and args.data is not None and args.baseline is None:
        raise ConfigError(
            "--data and --test-data: nothing is fitted here, so --data would be unused; give --test-data only"
        )
    if args.samples < 1:
        raise ConfigError(f"--samples: must be a positive integer, got {args.samples}")
    if args.samples > 1 and (
        args.mode != "sample" or (args.checkpoint is None and args.course_model is None)
    ):
        raise ConfigError(
            "--samples: more than one pose per frame needs --checkpoint or --course-model, and --mode sample"
        )
    if not 0.0 < args.interval_level < 1.0:
        raise ConfigError(
            f"--interval-level: must be strictly between 0 and 1 (e.g. 0.9), got {args.interval_level}"
        )
    for option, value in (("--every", args.every), ("--sample-windows", args.sample_windows)):
        if value is not None and value < 1:
            raise ConfigError(f"{option}: must be a positive integer, got {value}")


def run(args: argparse.Namespace) -> int:
    import torch

    from hmdlib.evaluation.evaluation_sets import held_out_test_windows, import_test_windows
    from hmdlib.evaluation.metrics import format_metrics_table
    from hmdlib.evaluation.scoring import evaluate_method, format_results_table

    _check_arguments(args)
    if args.start_frame is None and args.course_model is None:
        args.start_frame = 0
    data = None
    method: dict
    if args.checkpoint is not None:
        from hmdlib.training import load_checkpoint

        model, config, metadata = load_checkpoint(args.checkpoint)
        frame = args.frame or config.frame
        if args.data is None:
            sources = ["synthetic"] if config.data_source == "synthetic" else list(config.data_paths)
            minutes, data_seed = config.data_minutes, config.data_seed
        else:
            sources, minutes, data_seed = args.data, args.minutes, args.data_seed
        if args.test_data is None:
            data = _prepare(sources, frame, minutes, data_seed, args.cache_dir, args.progress)
        predictor = model
        label = args.label or f"{config.name}-{args.mode}"
        method = {
            "kind": "checkpoint",
            "checkpoint": str(args.checkpoint),
            "config": config.to_dict(),
            "mode": args.mode,
            "samples": args.samples,
            "seed": args.seed,
            "trained_on": metadata.get("manifest_hash"),
            "finished": bool(metadata.get("finished", True)),
            "epochs": len(metadata.get("history", [])),
        }
        if not method["finished"]:  # a run still training (or interrupted) scores its best epoch so far
            print(
                f"note: {args.checkpoint} is an unfinished run: {method['epochs']} of {config.max_epochs} epochs "
                "trained; scoring its best epoch so far"
            )
    elif args.course_model is not None:
        from hmdlib.course import WORLDS, course_manifest, course_world, load_course_model

        manifest = course_manifest(args.course_model)  # an unknown name is a CourseModelError naming it
        world = manifest["world"]["name"]
        frame = WORLDS[world]["frame"]
        if args.frame is not None and args.frame != frame:
            raise ConfigError(
                f"--frame {args.frame}: course model {args.course_model!r} was trained in the {frame} frame"
            )
        if args.test_data is None:
            data = course_world(world, args.cache_dir)
        predictor = load_course_model(args.course_model, data)  # checks the world's fingerprint
        if args.start_frame is None:  # the manifest's metrics start at the first frame with a full history
            from hmdlib.course.shipped import START_FRAME

            args.start_frame = START_FRAME
        sampled = hasattr(predictor, "encode")  # a VAE (the shipped MLP baseline predicts one pose)
        if args.mode == "sample" and not sampled:
            raise ConfigError(f"--mode sample: course model {args.course_model!r} is a baseline, not a VAE")
        sources = [f"course world {world!r}"]
        label = args.label or f"{args.course_model}-{args.mode}"
        method = {
            "kind": "course_model",
            "course_model": args.course_model,
            "sha256": manifest["sha256"],
            "mode": args.mode,
            "samples": args.samples,
            "seed": args.seed,
        }
    elif args.baseline_file is not None:
        from hmdlib.evaluation.baselines import load_baseline

        predictor = load_baseline(args.baseline_file)
        frame = predictor.frame
        if args.frame is not None and args.frame != frame:
            raise ConfigError(
                f"--frame {args.frame}: the baseline in {args.baseline_file} was fitted in the {frame} frame"
            )
        sources = args.data or ["synthetic"]
        if args.test_data is None:
            data = _prepare(sources, frame, args.minutes, args.data_seed, args.cache_dir, args.progress)
        label = args.label or args.baseline_file.stem
        method = {
            "kind": "baseline_file",
            "baseline_file": str(args.baseline_file),
            "baseline": repr(predictor),
            "trained_on": predictor.metadata.get("manifest_hash"),
        }
    else:
        from hmdlib.evaluation.baselines import build_baseline, save_baseline

        frame = args.frame or "pelvis"
        sources = args.data or ["synthetic"]
        data = _prepare(sources, frame, args.minutes, args.data_seed, args.cache_dir, args.progress)
        kwargs: dict = {"seed": args.seed}
        if args.baseline == "knn":
            kwargs.update(k=args.k, history=args.history)
        elif args.baseline == "mlp":
            kwargs.update(history=args.history, max_epochs=args.max_epochs)
        # the baseline's inputs in the requested frame (per-frame canonicalisation at the pelvis or the head)
        predictor = build_baseline(args.baseline, frame=frame, **kwargs).fit(data.train, data.validation)
        label = (
            args.label
            or {
                "mean": "mean-pose",
                "knn": f"knn{args.k}-h{args.history}",
                "mlp": f"mlp-h{args.history}",
            }[args.baseline]
        )
        method = {"kind": "baseline", "baseline": repr(predictor), "frame": frame, **kwargs}
        if args.save_baseline is not None:
            saved = save_baseline(
                predictor,
                args.save_baseline,
                metadata={
                    "manifest_hash": data.manifest_hash,
                    "sources": [str(s) for s in sources],
                    "frame": frame,
                    "label": label,
                },
            )
            method["saved_to"] = str(saved)
            print(f"wrote baseline {saved}")

    if args.test_data is not None:
        sets = [
            import_test_windows([source], name=str(source), frame=frame, progress=args.progress)
            for source in args.test_data
        ]
    else:
        sets = [held_out_test_windows(data, name=_source_name(sources))]
    generator = torch.Generator().manual_seed(args.seed)
    results = evaluate_method(
        predictor,
        sets,
        mode=args.mode if args.checkpoint is not None or args.course_model is not None else "mean",
        num_samples=args.samples,
        generator=generator,
        windows=args.every,
        max_windows=args.sample_windows,
        start_frame=args.start_frame,
        interval_level=args.interval_level,
    )
    for result in results:
        s = result.evaluation_set
        print(format_metrics_table(result.metrics, title=f"{label} on {s.describe()} ({frame} frame)"))
        for d in s.dropped:
            print(f"  dropped {d['path']}: {d['reason']}")
    if len(results) > 1:
        print(format_results_table(results, title=f"{label}, one row per set ({frame} frame)"))

    output = args.output or Path("runs") / "evaluation" / f"{label}.json"
    payload = {
        "label": label,
        "created": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "method": method,
        "frame": frame,
        "start_frame": args.start_frame,
        "results": [r.to_dict() for r in results],
    }
    if len(results) == 1:  # the single-set layout of earlier versions, kept for readers of it
        r, s = results[0], results[0].evaluation_set
        payload["data"] = {
            "sources": [str(x) for x in (args.test_data or sources)],
            "frame": frame,
            "manifest_hash": s.manifest_hash,
            "test_windows": len(s),
            "window_length": s.windows.length,
            "fps": float(s.windows.fps),
        }
        payload["metrics"] = r.metrics
        payload["per_joint"] = r.to_dict()["per_joint"]
    atomic_write_json(output, payload)
    print(f"wrote {output}")
    return 0
