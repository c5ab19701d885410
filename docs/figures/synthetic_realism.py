"""Measure the synthetic world against real mocap; writes docs/figures/synthetic_realism_*.png and prints
the numbers quoted in docs/synthetic_world.md. Needs ../shared/data (real data never enters the repo):

    .venv/bin/python docs/figures/synthetic_realism.py [--minutes 10]
"""

import argparse
import glob
import json
import os
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from hmdlib.data.motion import MotionSequence, Provenance  # noqa: E402
from hmdlib.data.synthetic import generate_dataset  # noqa: E402
from hmdlib.evaluation import realism  # noqa: E402
from hmdlib.skeleton import JOINT_NAMES, REST_JOINTS  # noqa: E402

SHARED = os.environ.get(
    "HMD_SHARED_DATA", os.path.join(os.path.dirname(__file__), "..", "..", "..", "shared", "data")
)


def _amass(path):
    """Fallback AMASS reader until hmdlib.data.amass exists: Z-up world -> Y-up, pelvis = trans + J_0."""
    try:
        from hmdlib.data.amass import load_amass_npz

        return load_amass_npz(path)
    except ImportError:
        pass
    d = np.load(path)
    from hmdlib.geometry import so3

    aa = torch.as_tensor(d["poses"][:, :66].reshape(-1, 22, 3))
    R = so3.exp(aa)
    Rw = torch.tensor([[1.0, 0, 0], [0, 0, 1], [0, -1, 0]], dtype=R.dtype)  # -90 deg about X
    R[:, 0] = Rw @ R[:, 0]
    root = (torch.as_tensor(d["trans"]) + torch.as_tensor(REST_JOINTS[0])) @ Rw.T
    fps = float(d["mocap_framerate"])
    return MotionSequence(
        os.path.basename(path), R.float(), root.float(), fps, Provenance(path, "amass", "AMASS", fps)
    )


def load_real():
    from hmdlib.data.bvh import load_bvh

    seqs = []
    files = sorted(glob.glob(f"{SHARED}/bandai/dataset-1/*.bvh")) + sorted(
        glob.glob(f"{SHARED}/bandai/dataset-2/*_001.bvh")
    )
    files += sorted(glob.glob(f"{SHARED}/cmu/*.bvh"))
    for f in files:
        try:
            seqs.append(load_bvh(f))
        except Exception as exc:  # report and go on: the importers are not ours
            print("skip", f, exc)
    for f in sorted(glob.glob(f"{SHARED}/amass/*.npz")):
        seqs.append(_amass(f))
    out = []
    for s in seqs:
        step = max(int(round(s.fps / 30.0)), 1)
        out.append(s.slice(0, s.num_frames, step))
    return out


def positions(seqs):
    res = []
    for s in seqs:
        x = s.joint_positions().numpy().astype(np.float64)
        x[..., 1] -= realism.floor_height(x)
        res.append(x)
    return res


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--minutes", type=float, default=10.0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    t0 = time.time()
    real = load_real()
    t1 = time.time()
    syn = generate_dataset(args.minutes, seed=0)
    print(
        f"loaded {len(real)} real clips ({sum(s.duration for s in real) / 60:.1f} min) in {t1 - t0:.1f} s; "
        f"{len(syn)} synthetic ({sum(s.duration for s in syn) / 60:.1f} min) in {time.time() - t1:.1f} s"
    )
    xr, xs = positions(real), positions(syn)
    fps = 30.0
    stats = {}
    # speeds
    sp_r = np.concatenate([realism.joint_speeds(x, fps) for x in xr])
    sp_s = np.concatenate([realism.joint_speeds(x, fps) for x in xs])
    joints = [0, 15, 20, 4, 7, 10]
    fig, axes = plt.subplots(1, len(joints), figsize=(3 * len(joints), 2.8))
    for ax, j in zip(axes, joints, strict=True):
        bins = np.linspace(0, np.quantile(np.r_[sp_r[:, j], sp_s[:, j]], 0.995), 40)
        ax.hist(sp_r[:, j], bins, density=True, alpha=0.5, label="real")
        ax.hist(sp_s[:, j], bins, density=True, alpha=0.5, label="synthetic")
        ax.set_title(f"{JOINT_NAMES[j]} speed (m/s)", fontsize=9)
        stats[f"speed_median_{JOINT_NAMES[j]}"] = [float(np.median(sp_r[:, j])), float(np.median(sp_s[:, j]))]
        stats[f"speed_p95_{JOINT_NAMES[j]}"] = [
            float(np.quantile(sp_r[:, j], 0.95)),
            float(np.quantile(sp_s[:, j], 0.95)),
        ]
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig("docs/figures/synthetic_realism_speeds.png", dpi=80)
    # angles: hinge flexion from positions + geodesic local-rotation angles
    ha_r = {k: np.concatenate([realism.hinge_angles(x)[k] for x in xr]) for k in realism.HINGES}
    ha_s = {k: np.concatenate([realism.hinge_angles(x)[k] for x in xs]) for k in realism.HINGES}
    ga_r = np.degrees(np.concatenate([realism.joint_angles(s.local_rotations.numpy()) for s in real]))
    ga_s = np.degrees(np.concatenate([realism.joint_angles(s.local_rotations.numpy()) for s in syn]))
    names = ["left_knee", "left_hip", "left_elbow"]
    gj = [3, 9, 12, 15, 16, 7]
    fig, axes = plt.subplots(2, 3 + len(gj) // 2, figsize=(3 * (3 + len(gj) // 2), 5.4))
    axes = axes.ravel()
    for ax, k in zip(axes[:3], names, strict=True):
        bins = np.linspace(0, 150, 40)
        ax.hist(np.degrees(ha_r[k]), bins, density=True, alpha=0.5, label="real")
        ax.hist(np.degrees(ha_s[k]), bins, density=True, alpha=0.5, label="synthetic")
        ax.set_title(f"{k} flexion (deg, from positions)", fontsize=8)
        stats[f"flexion_p5_p50_p95_{k}"] = [
            np.percentile(np.degrees(v[k]), [5, 50, 95]).round(1).tolist() for v in (ha_r, ha_s)
        ]
    for ax, j in zip(axes[3:], gj, strict=False):
        bins = np.linspace(0, np.quantile(np.r_[ga_r[:, j], ga_s[:, j]], 0.995), 40)
        ax.hist(ga_r[:, j], bins, density=True, alpha=0.5, label="real")
        ax.hist(ga_s[:, j], bins, density=True, alpha=0.5, label="synthetic")
        ax.set_title(f"{JOINT_NAMES[j]} local rotation angle (deg)", fontsize=8)
    for ax in axes[3 + len(gj) :]:
        ax.axis("off")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig("docs/figures/synthetic_realism_angles.png", dpi=80)
    # foot skating
    for tag, xx in (("real", xr), ("synthetic", xs)):
        x = np.concatenate([realism.foot_skating(x, fps)["mean_speed"] * np.ones(1) for x in xx])
        allc = [realism.foot_skating(x, fps) for x in xx]
        w = np.array([c["contact_frames"] for c in allc], float)
        ms = np.array([c["mean_speed"] for c in allc])
        ok = w > 0
        stats[f"skating_mean_speed_{tag}"] = float((ms[ok] * w[ok]).sum() / w[ok].sum())
        stats[f"contact_fraction_{tag}"] = float(np.mean([c["contact_fraction"] for c in allc]))
        stats[f"skating_p95_{tag}"] = float(np.median([c["p95_speed"] for c in allc if c["contact_frames"]]))
        del x
    # two-sample classifier: the default features, then each feature group on its own
    groups = realism.WINDOW_FEATURE_GROUPS
    names = np.array(realism.window_feature_names(groups))
    fr = [realism.window_features(x, fps, groups=groups) for x in xr]
    fs = [realism.window_features(x, fps, groups=groups) for x in xs]
    gr = np.concatenate([np.full(len(f), i) for i, f in enumerate(fr)])
    gs = np.concatenate([np.full(len(f), i) for i, f in enumerate(fs)])
    Fr = np.concatenate([f for f in fr if len(f)])
    Fs = np.concatenate([f for f in fs if len(f)])

    def accuracy(cols):
        return realism.two_sample_accuracy(Fr[:, cols], Fs[:, cols], groups_a=gr, groups_b=gs)

    group_of = np.array([n.split("/")[0] for n in names])
    stats["classifier_all_features"] = accuracy(np.isin(group_of, realism.DEFAULT_WINDOW_FEATURE_GROUPS))
    stats["classifier_with_acceleration"] = accuracy(np.ones(len(names), bool))["accuracy"]
    subsets = {g: group_of == g for g in groups}
    subsets["pose_mean: heights only"] = np.char.endswith(names, "/y") & (group_of == "pose_mean")
    subsets["pose_mean: pelvis height"] = names == "pose_mean/pelvis/y"
    subsets["hinge: knees"] = (group_of == "hinge") & np.char.endswith(names, "knee")
    subsets["hinge: elbows"] = (group_of == "hinge") & np.char.endswith(names, "elbow")
    stats["classifier_per_group"] = {k: round(accuracy(v)["accuracy"], 3) for k, v in subsets.items()}
    # the features that differ most (standardised mean difference, synthetic - real)
    d = (Fs.mean(0) - Fr.mean(0)) / np.sqrt(0.5 * (Fs.var(0) + Fr.var(0)) + 1e-12)
    stats["largest_effect_sizes"] = {names[i]: round(float(d[i]), 2) for i in np.argsort(-np.abs(d))[:12]}
    print(json.dumps(stats, indent=1))


if __name__ == "__main__":
    main()
