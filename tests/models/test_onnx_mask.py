"""ONNX graphs of models with a validity mask (hmdlib.models.onnx_export): the graph's ``valid`` input, run by
onnxruntime, gives the PyTorch StreamingPredictor's bodies to 1e-5 over a stream in which hands are lost (with
NaN, zeros or stale values where they are lost), per-frame and sequence models, model frame and world frame,
and through the dynamo exporter; an unmasked graph holds a lost hand as StreamingPredictor does. Tiny random
models; 15-40 s on the loaded 2-core machine (the one dynamo export is most of it).
"""

from __future__ import annotations

import functools
import math

import pytest
import torch

pytest.importorskip("onnx", reason="needs onnx (the 'onnx' extra: pip install -e '.[onnx]')")
pytest.importorskip("onnxruntime", reason="needs onnxruntime (the 'onnx' extra: pip install -e '.[onnx]')")

from hmdlib.errors import StreamingInputError  # noqa: E402
from hmdlib.models import StreamingPredictor, build_model  # noqa: E402
from hmdlib.models.onnx_export import OnnxStreamingPredictor, export_streaming_onnx  # noqa: E402
from hmdlib.training import RunConfig  # noqa: E402
from tests.models.test_onnx import POSITION_ATOL, ROTATION_ATOL, world_stream  # noqa: E402
from tests.models.test_streaming_inputs import TINY  # noqa: E402

FRAMES = 40


@functools.lru_cache(maxsize=8)
def tiny_model(setting: int, frame: str, masked: bool = True):
    extra = dict(input_mask=True) if masked else {}
    config = RunConfig(setting=setting, frame=frame, seed=20 + setting, **TINY, **extra)
    return build_model(config, load_decoder=False).eval()


def lost_flags(t: int) -> torch.Tensor:
    """The left hand lost over frames 5..24, the right one over 12..17 (both lost 12..17)."""
    return torch.tensor([True, not 5 <= t < 25, not 12 <= t < 18])


def run(predictor, poses: torch.Tensor, garbage: float) -> torch.Tensor:
    out = []
    for t in range(FRAMES):
        frame, valid = poses[t].clone(), lost_flags(t)
        frame[~valid] = garbage
        out.append(predictor.step(frame, valid))
    return torch.stack(out)


def assert_same(got: torch.Tensor, want: torch.Tensor) -> None:
    assert torch.isfinite(got).all()
    assert (got[..., :3, 3] - want[..., :3, 3]).abs().max() <= POSITION_ATOL
    assert (got[..., :3, :3] - want[..., :3, :3]).abs().max() <= ROTATION_ATOL


@pytest.mark.parametrize(
    "setting, canonicalize, masked",
    [(1, None, True), (2, None, True), (4, "headset", True), (2, "headset", False)],
)
def test_masked_graph_equals_pytorch_with_lost_hands(tmp_path, setting, canonicalize, masked):
    model = tiny_model(setting, "headset" if canonicalize else "pelvis", masked)
    path = export_streaming_onnx(model, tmp_path / "step.onnx", canonicalize)
    onnx = OnnxStreamingPredictor(path, threads=1)
    assert onnx.input_mask is masked
    names = [i.name for i in onnx.session.get_inputs()]
    assert names == ["head_and_hands"] + (["valid"] if masked else []) + (
        ["history"] if setting in (2, 4) else []
    )
    poses = world_stream(canonicalize)
    want = run(StreamingPredictor(model, canonicalize=canonicalize), poses, 0.0)
    for garbage in (math.nan, 0.0, 5.0):
        onnx.reset()
        assert_same(run(onnx, poses, garbage), want)
    onnx.reset()
    assert_same(
        run(onnx, poses, 0.0)[:10], run(StreamingPredictor(model, True, canonicalize), poses, 0.0)[:10]
    )


def test_masked_graph_through_the_dynamo_exporter(tmp_path):
    model = tiny_model(4, "headset")
    path = export_streaming_onnx(model, tmp_path / "step.onnx", "headset", dynamo=True)
    poses = world_stream("headset")
    want = run(StreamingPredictor(model, canonicalize="headset"), poses, 0.0)
    assert_same(run(OnnxStreamingPredictor(path, threads=1), poses, math.nan), want)


def test_masked_graph_refuses_a_lost_head_and_keeps_its_history(tmp_path):
    model = tiny_model(2, "pelvis")
    onnx = OnnxStreamingPredictor(export_streaming_onnx(model, tmp_path / "s.onnx"), threads=1)
    poses = world_stream(None)
    onnx.step(poses[0])
    before = onnx._history.copy()
    with pytest.raises(StreamingInputError, match=r"head_and_hands\[0\] \(head\) is not tracked"):
        onnx.step(poses[1], torch.tensor([False, True, True]))
    with pytest.raises(StreamingInputError, match=r"valid must be a bool tensor \[3\]"):
        onnx.step(poses[1], torch.ones(3))
    assert (onnx._history == before).all()
