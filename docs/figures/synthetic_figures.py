"""Make docs/figures/synthetic_activities.png (filmstrips of each activity). Run from the repo root:

.venv/bin/python docs/figures/synthetic_figures.py
"""

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from hmdlib.data.synthetic import generate_sequence  # noqa: E402
from hmdlib.plots.skeleton import plot_skeleton  # noqa: E402

ROWS = [
    ("walk", "walk", 3.0, 1.2),
    ("run", "run", 3.0, 0.7),
    ("stand (weight shifts)", "stand", 1.0, 4.0),
    ("crouch", "crouch", 0.5, 3.5),
    ("reach: right", "reach:right", 0.5, 4.0),
    ("wave: both", "wave:both", 0.5, 3.0),
    ("kick: left", "kick:left", 0.3, 1.5),
    ("leg raise: right", "leg_raise:right", 0.4, 3.0),
]


def main(path="docs/figures/synthetic_activities.png", n=8, seed=4):
    fig, axes = plt.subplots(len(ROWS), n, figsize=(1.5 * n, 2.0 * len(ROWS)))
    for r, (title, act, t0, span) in enumerate(ROWS):
        seq = generate_sequence(t0 + span + 1.0, seed + r, activities=[act])
        x = seq.joint_positions().numpy()
        frames = np.linspace(t0 * 30, (t0 + span) * 30, n).astype(int)
        view = "side" if act.split(":")[0] in ("walk", "run", "crouch", "kick", "reach") else "front"
        for c, f in enumerate(frames):
            ax = axes[r, c]
            # face the viewer / the right: undo the heading so every figure is seen from the same side
            yaw = np.arctan2(*(seq.local_rotations[f, 0, [0, 2], 2].numpy()))
            ca, sa = np.cos(-yaw), np.sin(-yaw)
            Ry = np.array([[ca, 0, sa], [0, 1, 0], [-sa, 0, ca]])
            xf = (x[f] - x[f, 0] * [1, 0, 1]) @ Ry.T
            plot_skeleton(ax, xf, view=view, extent=0.9, linewidth=2, joint_size=5)
            ax.set_xticks([])
            ax.set_yticks([])
            ax.set_title(f"{f / 30:.2f} s", fontsize=7)
            if c == 0:
                ax.set_ylabel(f"{title}\n({view})", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=80)


if __name__ == "__main__":
    main()
