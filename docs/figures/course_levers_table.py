"""The table of docs/results_real.md's "The real course's recipe with the levers", mean +- sd over seeds, from
the `hmd evaluate` JSON files of its commands (runs/levers_course/eval/<run>-s<seed>-<model>-{bandai,ood}.json):

    python docs/figures/course_levers_table.py runs/levers_course/eval
"""

import json
import statistics
import sys
from collections import defaultdict
from pathlib import Path

SETS = ("bandai", "cmu", "amass")
KEYS = ("mpjpe_cm", "legs_position_error_cm")


def main(folder: str) -> None:
    runs = defaultdict(list)
    for bandai in sorted(Path(folder).glob("*-s*-model*-bandai.json")):
        stem = bandai.name.removesuffix("-bandai.json")
        run, model = stem.rsplit("-", 1)
        metrics = {}
        for part in ("bandai", "ood"):
            for result in json.loads((bandai.parent / f"{stem}-{part}.json").read_text())["results"]:
                metrics["bandai" if part == "bandai" else result["set"]["name"]] = result["metrics"]
        runs[(model, run.rsplit("-s", 1)[0])].append(metrics)
    if not runs:
        sys.exit(f"no <run>-s<seed>-<model>-bandai.json in {folder}")
    print(
        "| model | recipe | seeds | "
        + " | ".join(f"{s} MPJPE | {s} legs" for s in SETS)
        + " | Bandai acceleration / truth |"
    )
    print("|---|---|---|" + "---|" * (2 * len(SETS) + 1))
    for (model, recipe), rows in sorted(runs.items()):
        cells = [[r[s][k] for r in rows] for s in SETS for k in KEYS]
        cells.append([r["bandai"]["acceleration_ratio"] for r in rows])
        text = [
            f"{statistics.mean(v):.2f}" + (f" ± {statistics.stdev(v):.2f}" if len(v) > 1 else "")
            for v in cells
        ]
        print(f"| {model} | {recipe} | {len(rows)} | " + " | ".join(text) + " |")


if __name__ == "__main__":
    main(sys.argv[1])
