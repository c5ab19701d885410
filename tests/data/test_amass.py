"""AMASS .npz import: the Z-up -> Y-up conversion against an independent oracle, both layouts, the directory importer."""

import numpy as np
import pytest
import torch

from hmdlib.data.amass import AMASS_LICENCE, Z_UP_TO_Y_UP, load_amass_npz
from hmdlib.data.sources import PAPER_AMASS_DATASETS, import_amass, import_directory
from hmdlib.errors import MotionDataError
from hmdlib.geometry import so3
from hmdlib.skeleton import REST_JOINTS, Skeleton, forward_kinematics


def write_amass(path, T=8, width=156, seed=0, rate_key="mocap_framerate", fps=120.0, **overrides):
    rng = np.random.default_rng(seed)
    data = {
        "poses": 0.4 * rng.standard_normal((T, width)),
        "trans": rng.standard_normal((T, 3)),
        rate_key: np.array(fps),
        "betas": np.zeros(16),
        "gender": np.array("neutral"),
    }
    data.update(overrides)
    data = {k: v for k, v in data.items() if v is not None}
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **data)
    return data


@pytest.mark.parametrize(
    "width, rate_key", [(156, "mocap_framerate"), (165, "mocap_frame_rate"), (72, "mocap_framerate")]
)
def test_amass_world_matches_smpl_in_z_up_rotated(tmp_path, width, rate_key):
    raw = write_amass(tmp_path / "a.npz", width=width, rate_key=rate_key)
    seq = load_amass_npz(tmp_path / "a.npz")
    assert seq.fps == 120.0 and seq.num_frames == 8
    assert seq.provenance.licence == AMASS_LICENCE and seq.provenance.dataset == "amass"
    # oracle: SMPL's own FK in the Z-up world (pelvis at J_0 + trans), then the world rotated to Y up
    local = so3.exp(torch.from_numpy(raw["poses"][:, :66].reshape(8, 22, 3)))
    z_up = forward_kinematics(local, torch.from_numpy(raw["trans"] + REST_JOINTS[0]), Skeleton.smpl_mean())
    A = np.eye(4)
    A[:3, :3] = Z_UP_TO_Y_UP
    expected = torch.from_numpy(A) @ z_up
    np.testing.assert_allclose(seq.global_poses().double().numpy(), expected.numpy(), atol=1e-5)


def test_z_up_to_y_up_is_minus_90_about_x():
    np.testing.assert_allclose(Z_UP_TO_Y_UP @ [1.0, 2.0, 3.0], [1.0, 3.0, -2.0])
    np.testing.assert_allclose(Z_UP_TO_Y_UP @ [0.0, 0.0, 1.0], [0.0, 1.0, 0.0])  # AMASS up is our up


@pytest.mark.real_data
@pytest.mark.parametrize(
    "name, T", [("amass_repo_amass_sample.npz", 601), ("hbp_amass_sample_v2020.npz", 1000)]
)
def test_real_amass_files(shared_data, name, T):
    seq = load_amass_npz(shared_data / "amass" / name)
    assert seq.num_frames == T and seq.fps == 120.0
    assert seq.provenance.source == str(shared_data / "amass" / name)
    J = seq.joint_positions().numpy()
    assert (J[:, 15, 1] > J[:, 0, 1]).mean() > 0.95  # Y up: the head above the pelvis
    assert -0.1 < np.percentile(J[:, [10, 11], 1], 5) < 0.1  # AMASS's floor z = 0 became y = 0


def test_import_amass_layout_selects_paper_datasets(tmp_path):
    for rel in ("KIT/3/walk.npz", "CMU/01/01_01_poses.npz", "BMLrub/x/run.npz"):
        write_amass(tmp_path / rel)
    np.savez(tmp_path / "KIT" / "3" / "shape.npz", betas=np.zeros(16), gender=np.array("male"))
    report = import_amass(tmp_path)
    tags = sorted(s.provenance.dataset for s in report.sequences)
    assert tags == ["amass/CMU", "amass/KIT"]
    assert {s.name for s in report.sequences} == {"KIT/3/walk", "CMU/01/01_01_poses"}
    reasons = dict(report.skipped)
    assert "no motion" in reasons[str(tmp_path / "KIT" / "3" / "shape.npz")]
    assert reasons[str(tmp_path / "MPI_HDM05")] == "requested dataset not found"
    assert set(PAPER_AMASS_DATASETS) == {"KIT", "MPI_HDM05", "CMU"}
    everything = import_directory(tmp_path)  # auto-detects the layout; all datasets
    assert sorted({s.provenance.dataset for s in everything.sequences}) == [
        "amass/BMLrub",
        "amass/CMU",
        "amass/KIT",
    ]


def test_both_frame_rate_keys_must_agree(tmp_path):
    write_amass(tmp_path / "same.npz", mocap_frame_rate=np.array(120.0))
    assert load_amass_npz(tmp_path / "same.npz").fps == 120.0
    write_amass(tmp_path / "two.npz", mocap_frame_rate=np.array(60.0))
    with pytest.raises(MotionDataError, match=r"two\.npz.*'mocap_framerate' and 'mocap_frame_rate' disagree"):
        load_amass_npz(tmp_path / "two.npz")
