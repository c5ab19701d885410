"""The shipped course models' validation curves and test metrics, from their manifests (no training):

.venv/bin/python docs/figures/course_curves.py     # writes docs/figures/course_curves.png, prints the tables

The second table: the real-motion runs in real_sample/models (notebook 07), scored on the Bandai test clips.
"""

import os

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from hmdlib.course import REAL_SAMPLE_DIR, course_runs, read_manifest, real_models_dir, shipped_names  # noqa: E402

OUT = os.path.join(os.path.dirname(__file__), "course_curves.png")


def main() -> None:
    names = shipped_names()
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.4))
    for name in names:
        m = read_manifest(name)
        if m["kind"] != "vae":
            continue
        h = m["history"]
        ax = axes[0] if m["world"]["name"] == "course" else axes[1]
        ax.plot(
            [e["epoch"] for e in h],
            [100 * e["val_position_error"] for e in h],
            label=name.replace("beta_", ""),
        )
    for ax, title in zip(
        axes, ("course world (60 min): notebooks 04, 05", "beta world (20 min): notebook 03"), strict=True
    ):
        ax.set(xlabel="epoch", ylabel="validation position error, one z ~ q (cm)", yscale="log", title=title)
        ax.legend(fontsize=6, ncol=2)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(OUT, dpi=90)
    print("| run | world | epochs | wall time (min) | MPJPE (cm) | legs (cm) | head + hands (cm) |")
    print("|---|---|---|---|---|---|---|")
    for name in names:
        print_row(name, read_manifest(name))
    if REAL_SAMPLE_DIR.is_dir():
        print("\n| run | world | epochs | wall time (min) | MPJPE (cm) | legs (cm) | head + hands (cm) |")
        print("|---|---|---|---|---|---|---|")
        for name, run in course_runs().items():
            if run.real:
                print_row(name, read_manifest(name, real_models_dir()))


def print_row(name: str, m: dict) -> None:
    t = m["test_metrics"]
    print(
        f"| {name} | {m['world']['name']} | {m['epochs']} | {m['wall_time_s'] / 60:.0f} | "
        f"{t['position_error_cm']:.2f} | {t['legs_position_error_cm']:.2f} | {t['head_hands_position_error_cm']:.2f} |"
    )


if __name__ == "__main__":
    main()
