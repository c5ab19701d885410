"""``hmd data``: generate, import, inspect and plot the prepared datasets.

hmd data synthetic [--minutes 30] [--seed 0] [--frame pelvis|headset]
hmd data import PATH... [--dataset bandai|cmu|amass] [--frame pelvis|headset] [--workers 2]
hmd data stats [PATH...] [--minutes M --seed S] [--json]      (no PATH: the synthetic set)
hmd data plot [PATH...] [--sequence NAME|INDEX] [--split test] --out figure.png
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

from hmdlib.data.datasets import REAL_DATASETS, PreparedData, prepare_real, prepare_synthetic
from hmdlib.data.preprocess import FRAMES, SPLITS
from hmdlib.errors import ConfigError

__all__ = ["add_parser", "format_counts_table"]


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--frame", choices=FRAMES, default="pelvis", help="canonical frame of each window (default: pelvis)"
    )
    p.add_argument(
        "--no-keep-height",
        dest="keep_height",
        action="store_false",
        help="put the reference joint itself at the origin (default: origin on the floor under it)",
    )
    p.add_argument(
        "--split-seed", type=int, default=0, help="seed of the test/validation hold-out (default: 0)"
    )
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="cache folder (default: $HMD_CACHE_DIR or ~/.cache/hmdlib)",
    )
    p.add_argument("--rebuild", action="store_true", help="ignore an existing cache entry and rebuild it")


def _synthetic_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--minutes", type=float, default=30.0, help="minutes of synthetic motion (default: 30)")
    p.add_argument("--seed", type=int, default=0, help="generator seed (default: 0)")


def _real_args(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--dataset", default=None, help=f"dataset tag for all files ({', '.join(REAL_DATASETS)}, ...)"
    )
    p.add_argument("--workers", type=int, default=2, help="processes for the per-file import (default: 2)")
    p.add_argument("--progress", action="store_true", help="show a progress bar while importing")


def add_parser(subparsers) -> None:
    """Register ``hmd data`` and its subcommands."""
    data = subparsers.add_parser("data", help="generate, import, inspect and plot datasets", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)  # fmt: skip
    sub = data.add_subparsers(dest="data_command", required=True)

    p = sub.add_parser("synthetic", help="generate (or load from the cache) the embedded synthetic set")
    _synthetic_args(p)
    _common(p)
    p.set_defaults(func=_cmd_synthetic)

    p = sub.add_parser("import", help="import AMASS .npz / BVH files or folders")
    p.add_argument("paths", nargs="+", help="files or folders (or bandai / cmu / amass for the shared data)")
    _real_args(p)
    _common(p)
    p.set_defaults(func=_cmd_import)

    p = sub.add_parser("stats", help="per-source counts: sequences, frames, windows per split")
    p.add_argument("paths", nargs="*", help="real-data files/folders; none: the synthetic set")
    _synthetic_args(p)
    _real_args(p)
    _common(p)
    p.add_argument("--json", action="store_true", help="print the counts as JSON")
    p.set_defaults(func=_cmd_stats)

    p = sub.add_parser("plot", help="save a stick-figure PNG of one sequence")
    p.add_argument("paths", nargs="*", help="real-data files/folders; none: the synthetic set")
    _synthetic_args(p)
    _real_args(p)
    _common(p)
    p.add_argument(
        "--split", choices=SPLITS, default="train", help="split holding the sequence (default: train)"
    )
    p.add_argument("--sequence", default="0", help="sequence name or index within the split (default: 0)")
    p.add_argument(
        "--frames", type=int, default=8, help="number of poses drawn along the sequence (default: 8)"
    )
    p.add_argument("--out", type=Path, required=True, help="PNG file to write")
    p.set_defaults(func=_cmd_plot)


def _load(args) -> PreparedData:
    common = dict(
        frame=args.frame,
        cache_dir=args.cache_dir,
        keep_height=args.keep_height,
        split_seed=args.split_seed,
        rebuild=args.rebuild,
    )
    if getattr(args, "paths", None):
        return prepare_real(
            args.paths, dataset=args.dataset, progress=args.progress, workers=args.workers, **common
        )
    return prepare_synthetic(minutes=args.minutes, seed=args.seed, **common)


def format_counts_table(manifest: dict) -> str:
    """The manifest's per-dataset counts as a fixed-width table (one row per dataset, then the total)."""
    head = ("dataset", "seqs", "dropped", "seqs tr/va/te", "frames tr/va/te", "windows tr/va/te")
    rows = [head]
    for name, c in manifest["counts"].items():
        rows.append(
            (
                name,
                str(c["sequences_in"]),
                str(c["dropped_short"]),
                "/".join(str(c["sequences"][s]) for s in SPLITS),
                "/".join(str(c["frames"][s]) for s in SPLITS),
                "/".join(str(c["windows"][s]) for s in SPLITS),
            )
        )
    widths = [max(len(r[i]) for r in rows) for i in range(len(head))]
    lines = ["  ".join(cell.ljust(w) if i == 0 else cell.rjust(w) for i, (cell, w) in enumerate(zip(r, widths, strict=True))) for r in rows]  # fmt: skip
    lines.insert(1, "-" * len(lines[0]))
    return "\n".join(lines)


def _summary(data: PreparedData) -> str:
    m = data.manifest
    origin = "loaded from cache" if data.from_cache else "built"
    lines = [
        f"{m.get('kind', 'data')}: {origin}; frame={data.frame}, keep_height={m['parameters']['keep_height']}, "
        f"hash {data.manifest_hash[:16]}",
        f"cache: {data.cache_path}" if data.cache_path else "cache: not used",
        format_counts_table(m),
    ]
    for entry in m.get("log", []):
        lines.append(f"note: {entry}")
    skipped = m.get("skipped", [])
    if skipped:
        lines.append(f"skipped {len(skipped)} file(s):")
        lines.extend(f"  {s['path']}: {s['reason']}" for s in skipped)
    return "\n".join(lines)


def _cmd_synthetic(args) -> int:
    print(_summary(_load(args)))
    return 0


def _cmd_import(args) -> int:
    print(_summary(_load(args)))
    return 0


def _cmd_stats(args) -> int:
    data = _load(args)
    if args.json:
        print(json.dumps(data.manifest["counts"], indent=1))
    else:
        print(_summary(data))
    return 0


def _cmd_plot(args) -> int:
    data = _load(args)
    windows = data.split(args.split)
    if windows.num_sequences == 0:
        raise ConfigError(f"--split: the {args.split} split has no sequences")
    key = args.sequence
    if key.lstrip("-").isdigit():
        index = int(key)
        if not -windows.num_sequences <= index < windows.num_sequences:
            raise ConfigError(f"--sequence: index {index} out of range ({windows.num_sequences} sequences)")
        index %= windows.num_sequences
    elif key in windows.sequence_names:
        index = windows.sequence_names.index(key)
    else:
        raise ConfigError(f"--sequence: no sequence {key!r} in the {args.split} split")
    poses = windows.sequence_poses(index)
    title = f"{windows.sequence_names[index]} ({windows.sequence_datasets[index]}, {args.split})"
    _save_stick_figure(poses, title, args.frames, args.out, windows.fps)
    print(f"wrote {args.out}")
    return 0


def _save_stick_figure(poses, title: str, num_poses: int, out: Path, fps: float) -> None:
    """Poses [T, 22, 4, 4] (world frame) drawn ``num_poses`` times evenly along the sequence (side view)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import torch

    T = poses.shape[0]
    frames = torch.linspace(0, T - 1, max(1, num_poses)).round().long().unique()
    positions = poses[frames, :, :3, 3].cpu().numpy()
    labels = [f"t = {int(f) / fps:.1f} s" for f in frames]
    try:  # the project's stick figures (hmdlib.plots.skeleton)
        from hmdlib.plots.skeleton import plot_skeletons

        fig, _ = plot_skeletons(list(positions), titles=labels, view="side")
    except ImportError:  # plotting module absent: a plain side view
        from hmdlib.skeleton import PARENTS

        fig, axes = plt.subplots(1, len(frames), figsize=(2.2 * len(frames), 3), squeeze=False)
        for ax, pos, label in zip(axes[0], positions, labels, strict=True):
            for j, p in enumerate(PARENTS):
                if p >= 0:
                    ax.plot(pos[[p, j], 2], pos[[p, j], 1], color="k", lw=1.5)
            ax.set_aspect("equal")
            ax.set_title(label, fontsize=9)
    fig.suptitle(title, fontsize=10)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.name}.tmp.png")
    try:
        fig.savefig(tmp, dpi=100, bbox_inches="tight")
        os.replace(tmp, out)
    finally:
        tmp.unlink(missing_ok=True)
        plt.close(fig)


if __name__ == "__main__":  # pragma: no cover
    from hmdlib.cli import main

    sys.exit(main(["data", *sys.argv[1:]]))
