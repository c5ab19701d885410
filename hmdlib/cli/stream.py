"""``hmd stream``: replay a recorded headset log through a model and export the body.

    hmd stream LOG.csv --checkpoint runs/streaming_model4/checkpoint.pt      # writes LOG.bvh and LOG.npz
    hmd stream LOG.jsonl --model model2 --convention openxr --out build/take1
    hmd stream LOG.csv --model model4 --head-height 1.49 --bvh-units cm

LOG is a CSV or JSON-lines headset log (docs/headset.md): time, head, left and right hand as position +
quaternion (x, y, z, w) and a validity flag each, in the OpenXR, Unity or hmdlib convention (--convention,
or the log's own ``convention`` header). The poses are converted to hmdlib's SMPL frame, moved from the
headset's eye and the controllers' grip poses to the SMPL head and wrists (--offsets FILE.json to change
the defaults, --no-offsets when the log holds joints), resampled to 30 Hz on SE(3), calibrated (the floor
at y = 0: --floor-height or --head-height; the first 0.5 s of head heading as +Z), lost hands held at
their last valid pose (the head for at most --max-head-gap seconds, else an error), and streamed through
the model frame by frame (StreamingPredictor, world coordinates). The body is written as BVH (SMPL-22, the
SMPL rest offsets; read back with hmdlib's BVH reader and checked) and npz.

The model: --checkpoint (an hmdlib checkpoint of settings 1-4) or --model (a shipped course model,
``hmd course list``). Models trained in the headset frame are the right input for a live stream: the shipped
``model2_headset`` (``--model model2_headset``), or configs/streaming; the other course models are trained in
the pelvis frame and are streamed in the head's frame as an approximation (a note says so).
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from hmdlib.cli.options import add_subcommand


def add_parser(subparsers) -> None:
    p = add_subcommand(
        subparsers, "stream", "replay a headset log through a model, write BVH and npz", __doc__
    )
    p.add_argument("log", type=Path, help="headset log (.csv or .jsonl)")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", type=Path, help="an hmdlib checkpoint (settings 1-4)")
    which.add_argument("--model", help="a shipped course model name (hmd course list), e.g. model2")
    p.add_argument("--convention", default=None, help="openxr, unity or hmdlib (default: the log's header)")
    p.add_argument(
        "--out", type=Path, default=None, help="output stem: STEM.bvh and STEM.npz (default: LOG's)"
    )
    p.add_argument("--bvh", type=Path, default=None, help="BVH path (overrides --out)")
    p.add_argument("--npz", type=Path, default=None, help="npz path (overrides --out)")
    p.add_argument(
        "--offsets", type=Path, default=None, help="tracker -> joint offsets (JSON, docs/headset.md)"
    )
    p.add_argument("--no-offsets", action="store_true", help="the log already holds the SMPL joints")
    floor = p.add_mutually_exclusive_group()
    floor.add_argument(
        "--floor-height", type=float, default=None, help="the floor's y in the device (m; default 0)"
    )
    floor.add_argument(
        "--head-height", type=float, default=None, help="the user's standing head-joint height (m)"
    )
    p.add_argument("--calibration-seconds", type=float, default=0.5, help="start heading over these seconds")
    p.add_argument(
        "--fps",
        type=float,
        default=30.0,
        help="the model's frame rate: 30, the rate every model is trained at",
    )
    p.add_argument("--max-gap", type=float, default=0.1, help="longest gap interpolated (s, default 0.1)")
    p.add_argument(
        "--max-head-gap", type=float, default=0.25, help="longest head loss held (s, default 0.25)"
    )
    p.add_argument("--bvh-units", choices=("m", "cm"), default="m", help="BVH units (default m)")
    p.add_argument("--bvh-order", choices=("ZXY", "ZYX"), default="ZXY", help="BVH Euler order (default ZXY)")
    p.add_argument(
        "--jit", action="store_true", help="StreamingPredictor(jit=True): faster, a second to build"
    )
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1)")
    p.add_argument(
        "--cache-dir",
        type=Path,
        default=None,
        help="cache for course worlds (default: $HMD_CACHE_DIR or ~/.cache/hmdlib)",
    )
    p.set_defaults(func=run)


def _load_model(args):
    """-> (model, frame, description)."""
    from hmdlib.errors import ConfigError
    from hmdlib.models.vae import HmdVAE

    if args.checkpoint is not None:
        from hmdlib.training.checkpoint import load_checkpoint

        model, config, _ = load_checkpoint(args.checkpoint)
        frame, what = config.frame, f"checkpoint {args.checkpoint}"
    else:
        from hmdlib.course import course_model
        from hmdlib.course.recipe import course_runs

        runs = course_runs()
        if args.model not in runs:
            raise ConfigError(f"course model {args.model!r} unknown; choose from {', '.join(runs)}")
        model = course_model(args.model, cache_dir=args.cache_dir)
        frame, what = runs[args.model].config.frame, f"course model {args.model}"
    if not isinstance(model, HmdVAE):
        raise ConfigError(f"{what} is not a VAE of settings 1-4 (a baseline cannot be streamed)")
    if model.setting == 0:
        raise ConfigError(f"{what} is setting 0 (full-body input): a headset gives head and hands only")
    return model, frame, what


def run(args) -> int:
    import torch

    from hmdlib.data.preprocess import TARGET_FPS
    from hmdlib.errors import ConfigError
    from hmdlib.headset import (
        DEFAULT_OFFSETS,
        TrackerOffsets,
        bvh_round_trip_error,
        headset_input,
        read_headset_log,
        stream_bodies,
        write_bvh,
        write_stream_npz,
    )
    from hmdlib.headset.errors import HeadsetInputError

    if args.fps != TARGET_FPS:  # before reading anything: another rate gives a wrong body, not an error
        raise ConfigError(
            f"--fps {args.fps:g}: the models are trained at {TARGET_FPS:g} Hz (the preprocessing resamples every "
            "data set to that rate); at another rate a frame and the model's history span other times than in "
            f"training, a wrong body. Leave --fps at {TARGET_FPS:g} (the log itself may be at any rate: it is "
            "resampled)"
        )
    torch.set_num_threads(max(1, args.threads))
    log = read_headset_log(args.log)
    offsets = (
        None
        if args.no_offsets
        else (TrackerOffsets.from_json(args.offsets) if args.offsets else DEFAULT_OFFSETS)
    )
    frames = headset_input(
        log,
        args.convention,
        offsets,
        fps=args.fps,
        max_gap=args.max_gap,
        calibration_seconds=args.calibration_seconds,
        floor_height=args.floor_height,
        head_height=args.head_height,
        max_head_gap=args.max_head_gap,
        require_hands=False,  # a masked model streams a hand never tracked; another is refused below
    )
    model, frame, what = _load_model(args)
    if frames.untracked_hands and not model.input_mask:  # stream_bodies refuses it too; here naming the log
        raise HeadsetInputError(
            f"{args.log}: the {' and '.join(frames.untracked_hands)} hand is never tracked; {what} has no validity mask "
            "(input_mask) and needs a pose to hold (a masked model streams it)"
        )
    if frame == "pelvis":
        print(
            f"note: {what} was trained in the pelvis frame; a headset has no pelvis, so it is streamed in the "
            "head's frame, an approximation that costs accuracy (course model2 on the synthetic world: MPJPE "
            "7-10 cm against 1.5-1.8 cm given the true pelvis, docs/headset.md); use the headset-frame "
            '--model model2_headset (1.8-2.6 cm from a device log), or a model trained with frame = "headset"',
            file=sys.stderr,
        )
    bodies = stream_bodies(model, frames, frame=frame, jit=args.jit)
    stem = args.out if args.out is not None else args.log.with_suffix("")
    bvh = args.bvh or stem.with_name(stem.name + ".bvh")
    npz = args.npz or stem.with_name(stem.name + ".npz")
    # the BVH goes to a temporary name until it has been read back and the npz written: on an error
    # neither a BVH that failed its check nor one without its npz is left at the output path
    unchecked = bvh.with_name(f".{bvh.name}.unchecked")
    try:
        write_bvh(unchecked, bodies, frames.fps, units=args.bvh_units, order=args.bvh_order)
        position_error, angle_error = bvh_round_trip_error(unchecked, bodies, units=args.bvh_units)
        if position_error > 1e-4:
            raise HeadsetInputError(
                f"{bvh}: read back by hmdlib's BVH reader, a joint is {position_error * 1000:.3f} mm off "
                "(> 0.1 mm); nothing written"
            )
        write_stream_npz(
            npz,
            bodies,
            frames.fps,
            times=frames.times,
            input_poses=frames.poses,
            input_valid=frames.valid,
            input_held=frames.held,
            convention=frames.convention,
            model=what,
        )
        os.replace(unchecked, bvh)
    finally:
        unchecked.unlink(missing_ok=True)
    held = frames.held.sum(0).tolist()
    hands = "given to the model as its validity mask" if model.input_mask else "held at their last pose"
    print(
        f"{args.log}: {frames.raw_samples} samples ({frames.convention}; {frames.repeated_samples} repeated) -> "
        f"{frames.num_frames} frames at {frames.fps:g} Hz; untracked frames: head {held[0]} (held), "
        f"left {held[1]}, right {held[2]} ({hands})"
    )
    print(
        f"wrote {bvh} (read back: joints within {position_error * 1000:.4f} mm, {angle_error:.1e} rad) and {npz}"
    )
    return 0
