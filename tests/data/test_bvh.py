"""The BVH reader and its forward kinematics, against hmdlib's own FK on generated files and on real clips."""

import time

import numpy as np
import pytest
import torch

from hmdlib.data.bvh import bvh_forward_kinematics, load_bvh, parse_bvh
from hmdlib.skeleton import JOINT_NAMES, Skeleton, forward_kinematics
from tests.data._bvh_synth import smpl_bvh, tiny_bvh_text


@pytest.mark.parametrize("order", ["ZXY", "ZYX", "XYZ"])
def test_bvh_forward_kinematics_matches_hmdlib_fk(tmp_path, order):
    # a BVH of the SMPL skeleton: BVH FK (cm -> m) must equal hmdlib's FK of the same local rotations
    path, local, root = smpl_bvh(tmp_path / "smpl.bvh", num_frames=7, seed=1, order=order)
    data = parse_bvh(path)
    assert data.motion.shape == (7, 6 + 21 * 3)
    assert data.fps == 30.0
    R, p = bvh_forward_kinematics(data, scale=0.01)
    idx = [data.skeleton.index(n) for n in JOINT_NAMES]  # the file lists joints depth first
    R, p = R[:, idx], p[:, idx]
    ours = forward_kinematics(torch.from_numpy(local), torch.from_numpy(root), Skeleton.smpl_mean())
    np.testing.assert_allclose(p, ours[..., :3, 3].numpy(), atol=1e-6)
    np.testing.assert_allclose(R, ours[..., :3, :3].numpy(), atol=1e-6)


def test_position_channels_replace_offsets(tmp_path):
    # root OFFSET (5, 0, 0) is superseded by the position channels (Bandai stores a rest placement there)
    text = tiny_bvh_text(1, "1 2 3 0 0 0 0 0 0").replace("OFFSET 0 0 0", "OFFSET 5 0 0", 1)
    path = tmp_path / "t.bvh"
    path.write_text(text)
    _, p = bvh_forward_kinematics(parse_bvh(path))
    np.testing.assert_allclose(p[0, 0], [1, 2, 3])
    np.testing.assert_allclose(p[0, 1], [1, 12, 3])


def test_crlf_and_tabs_are_accepted(tmp_path):
    path = tmp_path / "crlf.bvh"
    path.write_bytes(tiny_bvh_text(3).replace("\n", "\r\n").replace("  ", "\t").encode())
    data = parse_bvh(path)
    assert data.num_frames == 3 and data.skeleton.names == ("Hips", "Spine")


@pytest.mark.real_data
@pytest.mark.parametrize(
    "rel, dataset, fps, smap",
    [
        ("bandai/dataset-1/dataset-1_walk_active_001.bvh", "bandai", 30.0, "bandai"),
        ("bandai/dataset-2/dataset-2_walk_active_001.bvh", "bandai", 30.0, "bandai"),
        ("cmu/02_01.bvh", "cmu", 120.0, "auto"),
        ("cmu/05_06.bvh", "cmu", 120.0, "cmu"),
        ("cmu/131_01.bvh", "cmu", 120.0, "cmu"),
    ],
)
def test_load_real_bvh(shared_data, rel, dataset, fps, smap):
    path = shared_data / rel
    seq = load_bvh(path, skeleton_map=smap)
    T = parse_bvh(path).num_frames
    assert seq.local_rotations.shape == (T, 22, 3, 3) and seq.local_rotations.dtype == torch.float32
    assert seq.fps == fps and seq.provenance.source_fps == fps
    assert seq.provenance.dataset == dataset and seq.provenance.source == str(path)
    assert seq.provenance.licence.startswith("CC BY-NC 4.0" if dataset == "bandai" else "CMU mocap")
    J = seq.joint_positions().numpy()
    # Y up, metres, source heights kept: the head is 1.3-1.9 m up, the feet near the floor
    assert 1.3 < np.median(J[:, 15, 1]) < 1.9
    assert -0.05 < np.percentile(J[:, [10, 11], 1], 5) < 0.15
    det = torch.linalg.det(seq.local_rotations.double())
    np.testing.assert_allclose(det.numpy(), 1.0, atol=1e-5)


@pytest.mark.real_data
@pytest.mark.slow
def test_all_bandai_clips_import_fast(shared_data):
    torch.set_num_threads(1)
    files = sorted((shared_data / "bandai").glob("dataset-*/*.bvh"))
    start = time.perf_counter()
    frames = sum(load_bvh(f).num_frames for f in files)
    elapsed = time.perf_counter() - start
    assert len(files) == 524 and frames > 80_000
    assert elapsed < 60.0, f"{len(files)} clips took {elapsed:.1f} s on one thread"
