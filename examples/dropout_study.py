"""Lost trackers: a model trained with a validity mask and tracker dropouts beside "hold the last hand pose"
with the same model trained without one (issue 13, item 2; docs/headset.md, "Lost trackers").

Every test window (64 frames, 30 Hz, headset frame) is scored at its **last frame**, after a loss of the
given length that is still going on there (the hand lost over the window's last frames):

* ``tracked``: nothing lost (0 s);
* ``one hand 0.5 s`` / ``one hand 2 s``: the left, then the right hand lost for the last 15 / 60 frames
  (each window twice);
* ``both hands 2 s``: both hands lost for the last 60 frames;
* ``head only``: both hands never tracked in the window (hold-last has no pose to hold: not scored).

For each: MPJPE and legs error (cm) of the decoded posterior mean, for the unmasked model given the held poses (:func:`hmdlib.models.predict_frames` with
``validity``, which holds the lost hands for a model without a mask, the policy of ``hmd stream``) and for
the masked model given the mask; and the masked model's posterior spread (10 samples,
:func:`hmdlib.inference.spread_and_error`, per body part; :func:`hmdlib.inference.per_joint_spread` of the
lost wrist) beside the error of its mean. Train the two models first::

    hmd train --config configs/dropout/model2.toml --run-dir runs/dropout_model2
    hmd train --config configs/dropout/model2_masked.toml --run-dir runs/dropout_model2_masked
    .venv/bin/python examples/dropout_study.py                       # the synthetic test split
    .venv/bin/python examples/dropout_study.py --real ../shared/data/bandai   # Bandai's test split

and, on real motion, configs/dropout/real_model2{,_masked}.toml the same way (runs/dropout_real_model2{,_masked}),
then ``examples/dropout_study.py --held runs/dropout_real_model2/checkpoint.pt --masked
runs/dropout_real_model2_masked/checkpoint.pt`` (their own data's test split: Bandai's).

The functions (:func:`scenario_validity`, :func:`dropout_rows`) are what tests/headset/test_dropout_study.py
checks over every test window of tiny models.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from hmdlib.geometry import se3
from hmdlib.inference import per_joint_spread, spread_and_error, spread_by_body_part
from hmdlib.models.predict import predict_frames
from hmdlib.skeleton.smpl22 import LEFT_WRIST, LEGS, RIGHT_WRIST

FPS = 30
SCENARIOS = ("tracked", "one hand 0.5 s", "one hand 2 s", "both hands 2 s", "head only")
"""The rows of the table, in order (module docstring)."""


def scenario_validity(name: str, num_windows: int, length: int) -> tuple[torch.Tensor, torch.Tensor, list]:
    """The examples of one scenario: ``(window_index [M], validity [M, L, 3] bool, lost wrists [M])``.

    One-hand scenarios list every window twice (left hand lost, then right); the loss covers the last
    ``seconds * 30`` frames of the window (all of them for ``head only``). ``lost wrists``: the SMPL joints of
    the lost hands of each example (a tuple, empty when nothing is lost).
    """
    if name not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {name!r}")
    windows = torch.arange(num_windows)
    hands = {"tracked": [()], "head only": [(1, 2)], "both hands 2 s": [(1, 2)]}.get(name, [(1,), (2,)])
    frames = {"one hand 0.5 s": FPS // 2, "head only": length}.get(name, 2 * FPS)
    index, masks, lost = [], [], []
    for hand in hands:
        v = torch.ones(num_windows, length, 3, dtype=torch.bool)
        for h in hand:
            v[:, length - min(frames, length) :, h] = False
        index.append(windows)
        masks.append(v)
        lost += [tuple((LEFT_WRIST, RIGHT_WRIST)[h - 1] for h in hand)] * num_windows
    return torch.cat(index), torch.cat(masks), lost


def _joint_errors(poses: torch.Tensor, truth: torch.Tensor) -> torch.Tensor:
    """[M, 22, 4, 4] twice -> [M, 22] metres: each joint's distance to the truth (Eq. 8 before the mean)."""
    return torch.linalg.vector_norm(se3.translation(poses) - se3.translation(truth), dim=-1)


def _truth(windows, index: torch.Tensor) -> torch.Tensor:
    """The true last-frame bodies of windows ``index`` in the canonical frame of that frame -> [M, 22, 4, 4]
    (where :func:`predict_frames` puts its output)."""
    from hmdlib.data.preprocess import canonical_transforms

    out = []
    for begin in range(0, len(index), 256):
        poses = windows.batch(index[begin : begin + 256]).global_poses[:, -1:]
        C = canonical_transforms(poses, windows.frame, windows.keep_height)
        out.append((C[:, :, None] @ poses)[:, 0])
    return torch.cat(out)


@torch.no_grad()
def dropout_rows(
    held_model, masked_model, windows, samples: int = 10, seed: int = 0, scenarios=SCENARIOS
) -> list[dict]:
    """One row per scenario: the errors (metres) of the held and the masked model and the masked model's
    spread. windows: a ``MotionWindows`` (the test split); held_model: a model without ``input_mask`` (None:
    skip it); masked_model: one with it. Row keys: ``scenario``, ``examples``, ``held_mpjpe``,
    ``held_legs`` (NaN for ``head only``), ``masked_mpjpe``, ``masked_legs``, ``spread_legs``,
    ``spread_upper_body``, ``spread_lost_wrist`` and ``error_lost_wrist`` (the lost wrists; NaN when none
    is lost), ``spread_tracked_wrist`` and ``error_tracked_wrist`` (the tracked ones; NaN when none), and
    per-example ``per_example`` tensors (``held``, ``masked`` MPJPE [M], ``spread_legs`` [M]) for tests.
    """
    L = windows.length
    rows = []
    for name in scenarios:
        index, validity, lost = scenario_validity(name, len(windows), L)
        last = torch.full_like(index, L - 1)
        truth = _truth(windows, index)
        row = {"scenario": name, "examples": len(index), "per_example": {}}
        if held_model is not None and name != "head only":
            held, _ = predict_frames(held_model, windows, index, last, validity=validity)
            e = _joint_errors(held, truth)
            row.update(held_mpjpe=float(e.mean()), held_legs=float(e[:, list(LEGS)].mean()))
            row["per_example"]["held"] = e.mean(-1)
        else:
            row.update(held_mpjpe=float("nan"), held_legs=float("nan"))
        mean, _ = predict_frames(masked_model, windows, index, last, validity=validity)
        e = _joint_errors(mean, truth)
        row.update(masked_mpjpe=float(e.mean()), masked_legs=float(e[:, list(LEGS)].mean()))
        row["per_example"]["masked"] = e.mean(-1)
        generator = torch.Generator().manual_seed(seed)
        draws, _ = predict_frames(
            masked_model, windows, index, last, num_samples=samples, generator=generator, validity=validity
        )
        draws = draws.transpose(0, 1)  # [M, S, 22, 4, 4]
        parts = spread_and_error(draws, truth, center=mean)
        row.update(spread_legs=parts["legs"]["spread"], spread_upper_body=parts["upper_body"]["spread"])
        spread = per_joint_spread(draws)  # [M, 22]
        row["per_example"]["spread_legs"] = spread_by_body_part(draws)["legs"]
        for kind in ("lost", "tracked"):
            pairs = [(m, j) for m, hand in enumerate(lost) for j in (LEFT_WRIST, RIGHT_WRIST)
                     if (j in hand) == (kind == "lost")]  # fmt: skip
            m, j = (torch.tensor(x) for x in zip(*pairs, strict=True)) if pairs else (None, None)
            row[f"spread_{kind}_wrist"] = float(spread[m, j].mean()) if pairs else float("nan")
            row[f"error_{kind}_wrist"] = float(e[m, j].mean()) if pairs else float("nan")
        rows.append(row)
    return rows


def format_table(rows: list[dict], title: str) -> str:
    """The rows as the markdown table of docs/headset.md (cm)."""

    def cm(x: float) -> str:
        return "-" if x != x else f"{100 * x:.2f}"

    lines = [
        f"{title}",
        "",
        "| lost | examples | hold-last: MPJPE / legs | mask: MPJPE / legs | mask: spread legs / upper body | "
        "mask: wrist spread, lost / tracked | mask: wrist error, lost / tracked |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['scenario']} | {r['examples']} | {cm(r['held_mpjpe'])} / {cm(r['held_legs'])} | "
            f"{cm(r['masked_mpjpe'])} / {cm(r['masked_legs'])} | {cm(r['spread_legs'])} / "
            f"{cm(r['spread_upper_body'])} | {cm(r['spread_lost_wrist'])} / {cm(r['spread_tracked_wrist'])} | "
            f"{cm(r['error_lost_wrist'])} / {cm(r['error_tracked_wrist'])} |"
        )
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--held", type=Path, default=Path("runs/dropout_model2/checkpoint.pt"))
    p.add_argument("--masked", type=Path, default=Path("runs/dropout_model2_masked/checkpoint.pt"))
    p.add_argument(
        "--real",
        type=Path,
        default=None,
        help="score the test split of this real motion (default: the models' data)",
    )
    p.add_argument("--samples", type=int, default=10)
    p.add_argument("--threads", type=int, default=1)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    from hmdlib.cli.train import prepare_data
    from hmdlib.data.datasets import prepare_real
    from hmdlib.training import load_checkpoint

    held, _, _ = load_checkpoint(args.held, "cpu")
    masked, config, _ = load_checkpoint(args.masked, "cpu")
    if held.input_mask or not masked.input_mask:
        raise SystemExit(
            f"--held must be a model without input_mask and --masked one with it ({args.held}, {args.masked})"
        )
    if args.real is not None:
        windows = prepare_real([args.real], frame=config.frame).test
        title = f"real motion: the test split of {args.real} ({config.frame} frame)"
    else:  # the test split of the data the masked model was trained on
        windows = prepare_data(config).test
        if config.data_source == "synthetic":
            title = f"synthetic test split ({config.data_minutes:g} min world, seed {config.data_seed})"
        else:
            title = f"real motion: the test split of {', '.join(config.data_paths)} ({config.frame} frame)"
    print(format_table(dropout_rows(held, masked, windows, args.samples), title))


if __name__ == "__main__":
    main()
