"""What the device layer and the frame cost: a shipped course model (trained in the pelvis or the headset frame) fed
(a) the synthetic motion's own head and wrists and (b) a device log of the same motion (OpenXR or Unity,
90 Hz, jitter, a 2 s left-hand dropout, offsets, calibration), both streamed in the head's frame by
``hmdlib.headset.stream_bodies``, beside (c) the same model given each window in the frame of the *true*
pelvis, as in its training and test (which a headset cannot know). MPJPE against the motion, frames from
0.5 s on (the history filled), up to the start heading and origin.

    .venv/bin/python examples/headset_accuracy.py --model model2 --seconds 30 --seeds 0 1 2
    .venv/bin/python examples/headset_accuracy.py --model model2_headset --seconds 30 --seeds 0 1 2
"""

from __future__ import annotations

import argparse

import torch

from hmdlib.data.preprocess import canonical_transform_from_reference
from hmdlib.data.synthetic import generate_sequence
from hmdlib.geometry import se3
from hmdlib.headset import (
    Calibration,
    HeadsetInput,
    device_log_from_motion,
    headset_input,
    stream_bodies,
)
from hmdlib.skeleton import HEAD_AND_HANDS, LEGS


def _aligned(poses: torch.Tensor, head0: torch.Tensor) -> torch.Tensor:
    return canonical_transform_from_reference(head0) @ poses


@torch.inference_mode()
def _true_pelvis_frame(model, truth: torch.Tensor) -> torch.Tensor:
    """Each window (the first frame repeated before the start) in its last frame's true pelvis frame."""
    joints = truth[:, list(HEAD_AND_HANDS)].float()
    T = model.history
    out = []
    for t in range(truth.shape[0]):
        window = joints[torch.arange(t - T + 1, t + 1).clamp(min=0)]
        C = canonical_transform_from_reference(truth[t, 0].float())
        features = se3.to_features(C @ window).reshape(1, T, 36) if model.is_sequence_model else None
        if features is None:
            features = se3.to_features(C @ window[-1]).reshape(1, 36)
        out.append((se3.inverse(C) @ model.decode(model.encode_features(features).mean)[0]).double())
    return torch.stack(out)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", default="model2")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--seeds", type=int, nargs="+", default=[0])
    p.add_argument("--convention", default="openxr")
    args = p.parse_args()
    torch.set_num_threads(1)
    from hmdlib.course import course_model, course_runs

    model = course_model(args.model)
    frame = course_runs()[args.model].config.frame  # "pelvis" (the course's models) or "headset"
    variants = (("joints", "exact"), ("device log", "device"))
    if frame == "pelvis":  # beside the frame it was trained and tested in, which a headset cannot know
        variants += (("true pelvis", None),)
    rows = []
    for seed in args.seeds:
        sequence = generate_sequence(args.seconds, 1000 + seed, fps=120.0)
        truth = sequence.global_poses().double()[::4]  # 30 Hz
        M = truth.shape[0]
        joints = truth[:, list(HEAD_AND_HANDS)]
        exact = HeadsetInput(
            torch.arange(M, dtype=torch.float64) / 30, joints, torch.ones(M, 3, dtype=torch.bool),
            torch.zeros(M, 3, dtype=torch.bool), 30.0, Calibration(), "hmdlib", M, 0,
        )  # fmt: skip
        log = device_log_from_motion(
            sequence,
            args.convention,
            dropouts=(("left", 0.4 * args.seconds, 0.4 * args.seconds + 2.0),),
            seed=seed,
        )
        device = headset_input(log)
        for name, which in variants:
            frames = {"exact": exact, "device": device}.get(which)
            if frames is None:
                bodies, head0 = _true_pelvis_frame(model, truth), truth[0, 15]
            else:
                bodies, head0 = stream_bodies(model, frames, frame=frame), frames.poses[0, 0]
            n = min(bodies.shape[0], M)
            a = _aligned(bodies[:n], head0)[15:, :, :3, 3]
            b = _aligned(truth[:n], truth[0, 15])[15:, :, :3, 3]
            err = (a - b).norm(dim=-1)
            rows.append((seed, name, err.mean().item() * 100, err[:, list(LEGS)].mean().item() * 100))
    for seed, name, mpjpe, legs in rows:
        print(f"seed {seed} {name:>11}: MPJPE {mpjpe:.2f} cm, legs {legs:.2f} cm")


if __name__ == "__main__":
    main()
