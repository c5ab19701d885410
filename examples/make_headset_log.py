"""Make a headset log as a device would record it, from the synthetic world or from real motion.

    .venv/bin/python examples/make_headset_log.py examples/headset_unity_90hz.csv --seconds 0.8 --decimals 4
    .venv/bin/python examples/make_headset_log.py build/walk_openxr.jsonl --convention openxr --seconds 10
    .venv/bin/python examples/make_headset_log.py build/bandai.csv --motion ../shared/data/bandai/some.bvh

Device: the chosen convention, 90 Hz (--rate), timestamp jitter (--jitter s), the left controller lost for
a stretch (--dropout START END, seconds), one sample delivered twice and one missing
(hmdlib.headset.device_log_from_motion). The committed example is the first command's output.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from hmdlib.headset import device_log_from_motion, synthetic_device_log, write_headset_log


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path, help=".csv or .jsonl")
    p.add_argument("--convention", default="unity")
    p.add_argument("--rate", type=float, default=90.0)
    p.add_argument("--jitter", type=float, default=0.002)
    p.add_argument("--seconds", type=float, default=4.0, help="synthetic motion length")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--dropout", type=float, nargs=2, default=None, metavar=("START", "END"))
    p.add_argument(
        "--motion", type=Path, default=None, help="a BVH or AMASS file instead of synthetic motion"
    )
    p.add_argument("--decimals", type=int, default=6)
    args = p.parse_args()
    duration = args.seconds
    if args.motion is not None:
        from hmdlib.data import load_source

        sequence = load_source(args.motion, target_fps=None, min_frames=None)
        duration = sequence.duration
    dropout = tuple(args.dropout) if args.dropout else (0.4 * duration, 0.55 * duration)
    options = dict(rate=args.rate, jitter=args.jitter, dropouts=(("left", *dropout),))
    if args.motion is not None:
        log = device_log_from_motion(sequence, args.convention, seed=args.seed, **options)
    else:  # a clip cut from 1.0 s into a longer synthetic sequence (synthetic_device_log)
        log, _ = synthetic_device_log(args.seconds, args.seed, convention=args.convention, **options)
    write_headset_log(args.out, log, args.decimals)
    print(f"wrote {args.out}: {log.num_samples} samples, {args.convention}, {args.rate:g} Hz")


if __name__ == "__main__":
    main()
