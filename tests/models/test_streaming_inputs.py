"""StreamingPredictor.step input validation: every invalid frame is a StreamingInputError naming the argument,
the joint and the defect, raised before any state changes; the history is never poisoned; reset().

Each defect of issue 11 has its case here: NaN/inf frames (they used to give NaN bodies for 16 frames), None,
a missing hand, 3x3 instead of 4x4, a batch dimension, float64 on a float32 model (raw AttributeError /
RuntimeError before), non-orthonormal rotations (accepted silently before), and the jit bug: a step that
raised still advanced the history counter, so the next 15 outputs were silently wrong.
"""

from __future__ import annotations

import functools

import pytest
import torch

from hmdlib.errors import HmdError, StreamingInputError
from hmdlib.geometry import se3, so3
from hmdlib.models import StreamingPredictor, build_model
from hmdlib.models.streaming import POSITION_LIMIT, ROTATION_TOLERANCE
from hmdlib.skeleton import HEAD_AND_HANDS
from hmdlib.training import RunConfig
from tests.models._data import tiny_data

TINY = dict(latent_dim=6, num_blocks=1, hidden_dim=32, sequence_channels=16)


@functools.lru_cache(maxsize=4)
def tiny_model(setting: int, frame: str = "pelvis"):
    torch.manual_seed(setting)
    return build_model(RunConfig(setting=setting, frame=frame, **TINY)).eval()


@functools.lru_cache(maxsize=2)
def stream_poses(frame: str = "pelvis") -> torch.Tensor:
    """[64, 3, 4, 4] head and hands poses of one test window (the model's frame, or the world for headset)."""
    test = tiny_data(frame=frame).test
    return test.batch(torch.arange(1)).global_poses[0][:, list(HEAD_AND_HANDS)].contiguous()


# (setting, jit, canonicalize): per-frame and sequence models, eager and traced, model frame and world frame
CONFIGS = [(1, False, None), (1, True, None), (2, False, None), (2, True, None), (2, False, "headset"),
           (2, True, "headset")]  # fmt: skip


def make_predictor(setting, jit, canonicalize):
    frame = "headset" if canonicalize else "pelvis"
    return StreamingPredictor(tiny_model(setting, frame), jit=jit, canonicalize=canonicalize)


def history_state(stream: StreamingPredictor):
    """Everything a step may change: the ring buffer's bytes and the frame counter."""
    h = stream._history
    if h is None:
        return None
    return (None if h.buffer is None else h.buffer.clone(), h.count)


def assert_same_state(a, b):
    if a is None or b is None:
        assert a is b
        return
    (buf_a, count_a), (buf_b, count_b) = a, b
    assert count_a == count_b
    assert (buf_a is None) == (buf_b is None)
    if buf_a is not None:
        assert torch.equal(buf_a, buf_b)


@pytest.fixture(scope="module", params=CONFIGS, ids=lambda c: f"setting{c[0]}-jit{c[1]}-{c[2]}")
def predictors(request):
    """The predictor under test and an eager reference that only ever sees valid frames."""
    setting, jit, canonicalize = request.param
    frame = "headset" if canonicalize else "pelvis"
    return make_predictor(setting, jit, canonicalize), make_predictor(setting, False, canonicalize), frame


def bad_inputs(poses: torch.Tensor) -> list[tuple[str, object, str]]:
    """(label, input, words the message must contain) for one valid [3, 4, 4] frame."""
    nan_head = poses.clone()
    nan_head[0, 1, 3] = float("nan")
    inf_wrist = poses.clone()
    inf_wrist[2, 0, 0] = float("inf")
    far = poses.clone()
    far[1, 0, 3] = 2 * POSITION_LIMIT
    scaled = poses.clone()
    scaled[1, :3, :3] *= 1.01
    reflected = poses.clone()
    reflected[2, :3, 0] *= -1.0  # orthogonal, det -1: a mirror, not a rotation
    bottom = poses.clone()
    bottom[0, 3, 3] = 2.0
    sheared = poses.clone()
    sheared[0, 0, 1] += 0.05
    features = se3.to_features(poses)  # [3, 12]
    nan_features = features.clone()
    nan_features[1, 5] = float("nan")
    skew_features = features.reshape(36).clone()
    skew_features[12 + 3] += 0.2  # left wrist, R[0, 0]
    return [
        ("None", None, ["head_and_hands", "torch.Tensor", "NoneType"]),
        ("numpy", poses.numpy(), ["head_and_hands", "torch.Tensor", "ndarray"]),
        ("list", poses.tolist(), ["head_and_hands", "torch.Tensor", "list"]),
        ("missing hand", poses[:2], ["head_and_hands", "[2, 4, 4]", "missing"]),
        ("3x3", poses[:, :3, :3], ["head_and_hands", "[3, 3, 3]", "4x4"]),
        ("batch", poses[None], ["head_and_hands", "[1, 3, 4, 4]", "batch"]),
        ("batch of features", features.reshape(1, 36), ["head_and_hands", "[1, 36]", "batch"]),
        ("float64", poses.double(), ["head_and_hands", "float64", "float32"]),
        ("int", poses.round().int(), ["head_and_hands", "int32", "float32"]),
        ("device", torch.empty(3, 4, 4, device="meta"), ["head_and_hands", "meta", "cpu"]),
        ("nan head", nan_head, ["head_and_hands[0]", "head", "NaN or inf"]),
        ("inf wrist", inf_wrist, ["head_and_hands[2]", "right wrist", "NaN or inf"]),
        ("far", far, ["head_and_hands[1]", "left wrist", "position", f"{POSITION_LIMIT:g}"]),
        ("scaled", scaled, ["head_and_hands[1]", "left wrist", "not a rotation", "orthonormal"]),
        ("reflected", reflected, ["head_and_hands[2]", "right wrist", "not a rotation", "det"]),
        ("sheared", sheared, ["head_and_hands[0]", "head", "not a rotation"]),
        ("bottom row", bottom, ["head_and_hands[0]", "head", "bottom row"]),
        ("nan features", nan_features, ["head_and_hands[1]", "left wrist", "NaN or inf"]),
        ("skew features", skew_features, ["head_and_hands[1]", "left wrist", "not a rotation"]),
    ]


LABELS = [label for label, _, _ in bad_inputs(torch.eye(4).expand(3, 4, 4).clone())]


@pytest.mark.parametrize("label", LABELS)
def test_invalid_frame_is_named_and_leaves_the_history_untouched(predictors, label):
    stream, reference, frame = predictors
    poses = stream_poses(frame)
    stream.reset()
    reference.reset()
    for t in range(5):
        torch.testing.assert_close(stream.step(poses[t]), reference.step(poses[t]), atol=1e-4, rtol=1e-4)
    _, bad, words = next(case for case in bad_inputs(poses[5]) if case[0] == label)
    if stream.canonicalize and label in ("nan features", "skew features"):
        words = ["head_and_hands", "[3, 4, 4]"]  # world-frame streams take poses only
    before = history_state(stream)
    with pytest.raises(StreamingInputError) as err:
        stream.step(bad)
    for word in words:
        assert word in str(err.value), (word, str(err.value))
    assert isinstance(err.value, HmdError) and isinstance(err.value, ValueError)
    assert_same_state(history_state(stream), before)
    # the stream goes on as if the invalid frame had never arrived: > T frames, so every ring slot is reused
    for t in range(5, 25):
        got = stream.step(poses[t])
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, reference.step(poses[t]), atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("canonicalize", [None, "headset"])
def test_jit_step_that_raises_does_not_advance_the_history(canonicalize):
    """The bug: on the jit path a step that raised had already advanced the counter, so the next 15 outputs
    read a ring slot that was never written. Now the history after a failed step is bit-identical."""
    frame = "headset" if canonicalize else "pelvis"
    poses = stream_poses(frame)
    stream, clean = (make_predictor(2, True, canonicalize) for _ in range(2))
    for t in range(20):
        stream.step(poses[t])
        clean.step(poses[t])
    before = history_state(stream)
    for bad in (poses[20, :2], poses[20].double(), poses[20][None]):
        with pytest.raises(StreamingInputError):
            stream.step(bad)
        assert_same_state(history_state(stream), before)
    for t in range(20, 40):
        assert torch.equal(stream.step(poses[t]), clean.step(poses[t]))


def test_a_failure_inside_the_model_rolls_the_history_back(monkeypatch):
    """Validation catches bad frames before any state changes; should the model itself raise (a bug, out
    of memory, an interrupt), the provisional push is undone as well."""
    poses = stream_poses()
    for jit in (False, True):
        stream, clean = make_predictor(2, jit, None), make_predictor(2, jit, None)
        for t in range(18):
            stream.step(poses[t])
            clean.step(poses[t])
        before = history_state(stream)
        core = stream._core

        def broken(*args, **kwargs):
            raise RuntimeError("simulated failure inside the model")

        stream._core = broken
        with pytest.raises(RuntimeError, match="simulated"):
            stream.step(poses[18])
        assert_same_state(history_state(stream), before)
        stream._core = core
        for t in range(18, 40):
            assert torch.equal(stream.step(poses[t]), clean.step(poses[t]))
    # the very first frame too: nothing is left behind
    stream = make_predictor(2, False, None)
    stream._core = broken
    with pytest.raises(RuntimeError):
        stream.step(poses[0])
    assert stream._history.buffer is None and stream._history.count == -1


def test_nan_frame_does_not_poison_the_next_frames():
    """Issue 11: one NaN frame gave a NaN body, and 15 more for the 16-frame models."""
    poses = stream_poses()
    for jit in (False, True):
        stream = make_predictor(2, jit, None)
        for t in range(10):
            stream.step(poses[t])
        bad = poses[10].clone()
        bad[1, 2, 3] = float("nan")
        with pytest.raises(StreamingInputError, match="NaN or inf"):
            stream.step(bad)
        out = torch.stack([stream.step(poses[t]) for t in range(10, 30)])
        assert torch.isfinite(out).all()


def test_rotation_tolerance_is_as_stated():
    """Rotations are accepted within ROTATION_TOLERANCE of orthonormal (float32 round-off, a renormalised
    quaternion) and rejected beyond it."""
    stream = make_predictor(1, False, None)
    poses = stream_poses()[0]
    good = so3.exp(torch.tensor([0.3, -1.2, 0.5]))
    for scale, accepted in ((1 + ROTATION_TOLERANCE / 10, True), (1 + 3 * ROTATION_TOLERANCE, False)):
        frame = poses.clone()
        frame[1, :3, :3] = good * scale
        if accepted:
            assert torch.isfinite(stream.step(frame)).all()
        else:
            with pytest.raises(StreamingInputError, match="not a rotation"):
                stream.step(frame)
    frame = poses.clone()
    frame[0, :3, 3] = torch.tensor([POSITION_LIMIT * 0.99, 0.0, 0.0])
    assert torch.isfinite(stream.step(frame)).all()  # far, but within the stated limit


def test_reset_forgets_the_history_and_matches_a_fresh_predictor():
    poses = stream_poses()
    for jit in (False, True):
        stream = make_predictor(2, jit, None)
        for t in range(30):
            stream.step(poses[t])
        with pytest.raises(StreamingInputError):
            stream.step(None)
        stream.reset()
        assert stream._history.buffer is None and stream._history.count == -1
        fresh = make_predictor(2, jit, None)
        for t in range(40, 60):
            assert torch.equal(stream.step(poses[t]), fresh.step(poses[t]))


def test_constructor_errors_are_hmdlib_errors():
    with pytest.raises(HmdError, match="canonicalize"):
        StreamingPredictor(tiny_model(1), canonicalize="pelvis")
    with pytest.raises(HmdError, match="setting 0"):
        StreamingPredictor(tiny_model(0))


def test_lost_tracking_zero_rotation_is_rejected_not_streamed():
    """A zero rotation (what some trackers report when they lose a device) is not a pose: it used to be fed
    to the model as it was (a finite but meaningless body). Now it is rejected and the stream goes on."""
    poses = stream_poses("headset")
    for jit in (False, True):
        stream, clean = make_predictor(2, jit, "headset"), make_predictor(2, jit, "headset")
        for t in range(3):
            stream.step(poses[t])
            clean.step(poses[t])
        lost = poses[3].clone()
        lost[0, :3, :3] = 0.0
        with pytest.raises(StreamingInputError, match=r"head_and_hands\[0\] \(head\): not a rotation"):
            stream.step(lost)
        for t in range(3, 8):
            assert torch.equal(stream.step(poses[t]), clean.step(poses[t]))


# -- the mutation harness -----------------------------------------------------------------------------------
# hypothesis mutates one valid frame of a stream (one entry to NaN/inf/an extreme or a nearby value, a
# rotation scaled, sheared, transposed or replaced, a translation moved, the shape, dtype, device or type
# changed, the features form) and the stream must either give the eager reference's body for it (valid
# after all) or raise StreamingInputError with the history unchanged; never another exception, never a
# changed history, and the frames after it always give the reference's bodies.
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@functools.cache
def _pair(index: int):
    setting, jit, canonicalize = CONFIGS[index]
    return make_predictor(setting, jit, canonicalize), make_predictor(setting, False, canonicalize)


_VALUES = [float("nan"), float("inf"), -float("inf"), 1e30, -1e30, 3e38, 2 * POSITION_LIMIT, 1e-30, 0.0, 1.0,
           -1.0, 0.5]  # fmt: skip

_mutation = st.one_of(
    st.tuples(st.just("entry"), st.integers(0, 2), st.integers(0, 3), st.integers(0, 3), st.sampled_from(_VALUES)),
    st.tuples(st.just("nudge"), st.integers(0, 2), st.integers(0, 3), st.integers(0, 3),
              st.floats(-0.1, 0.1, allow_nan=False)),
    st.tuples(st.just("scale"), st.integers(0, 2), st.floats(0.9, 1.1, allow_nan=False)),
    st.tuples(st.just("noise"), st.integers(0, 2), st.floats(1e-7, 0.3), st.integers(0, 2**16)),
    st.tuples(st.just("transpose"), st.integers(0, 2)),
    st.tuples(st.just("rotate"), st.integers(0, 2), st.integers(0, 2**16)),
    st.tuples(st.just("move"), st.integers(0, 2), st.floats(-50.0, 50.0, allow_nan=False)),
    st.tuples(st.just("form"), st.sampled_from(["features", "features36", "batch", "drop", "extra", "3x3", "3x4",
                                                "float64", "float16", "int64", "bool", "meta", "numpy", "list",
                                                "none", "scalar", "noncontiguous"])),
)  # fmt: skip


def _mutate(frame: torch.Tensor, mutation):
    kind, *args = mutation
    x = frame.clone()
    if kind == "entry":
        j, r, c, value = args
        x[j, r, c] = value
    elif kind == "nudge":
        j, r, c, delta = args
        x[j, r, c] += delta
    elif kind == "scale":
        j, factor = args
        x[j, :3, :3] *= factor
    elif kind == "noise":
        j, size, seed = args
        x[j, :3, :3] += size * torch.randn(3, 3, generator=torch.Generator().manual_seed(seed))
    elif kind == "transpose":  # still a rotation: must be accepted
        x[args[0], :3, :3] = x[args[0], :3, :3].T.clone()
    elif kind == "rotate":  # a different valid rotation: must be accepted
        j, seed = args
        x[j, :3, :3] = so3.exp(torch.randn(3, generator=torch.Generator().manual_seed(seed)))
    elif kind == "move":
        j, shift = args
        x[j, 0, 3] += shift
    else:
        form = args[0]
        return {
            "features": lambda: se3.to_features(x),
            "features36": lambda: se3.to_features(x).reshape(36),
            "batch": lambda: x[None],
            "drop": lambda: x[1:],
            "extra": lambda: torch.cat([x, x[:1]]),
            "3x3": lambda: x[:, :3, :3],
            "3x4": lambda: x[:, :3, :],
            "float64": lambda: x.double(),
            "float16": lambda: x.half(),
            "int64": lambda: x.long(),
            "bool": lambda: x.bool(),
            "meta": lambda: x.to("meta"),
            "numpy": lambda: x.numpy(),
            "list": lambda: x.tolist(),
            "none": lambda: None,
            "scalar": lambda: torch.tensor(1.0),
            "noncontiguous": lambda: x.transpose(-1, -2).contiguous().transpose(-1, -2),  # same values
        }[form]()
    return x


@settings(max_examples=100, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(
    config=st.integers(0, len(CONFIGS) - 1),
    start=st.integers(0, 30),
    before=st.integers(0, 20),
    mutation=_mutation,
)
def test_mutated_frames_give_the_right_body_or_a_named_error(config, start, before, mutation):
    stream, reference = _pair(config)
    poses = stream_poses("headset" if CONFIGS[config][2] else "pelvis")
    stream.reset()
    reference.reset()
    frames = poses[start : start + before + 6]
    for f in frames[:before]:
        stream.step(f)
        reference.step(f)
    bad = _mutate(frames[before], mutation)
    state = history_state(stream)
    try:
        got = stream.step(bad)
    except StreamingInputError as err:
        assert "head_and_hands" in str(err)
        assert_same_state(history_state(stream), state)
    else:  # accepted: then it was a valid frame, and the body is the reference's for it
        assert torch.isfinite(got).all()
        torch.testing.assert_close(got, reference.step(bad), atol=1e-4, rtol=1e-4)
    for f in frames[before + 1 :]:
        torch.testing.assert_close(stream.step(f), reference.step(f), atol=1e-4, rtol=1e-4)
