"""The GPU path: ``device="auto"`` picks CUDA when present. The CUDA tests skip where there is none."""

import pytest
import torch

from hmdlib.data import MotionWindows
from hmdlib.geometry import se3
from hmdlib.models import StreamingPredictor, predict
from hmdlib.skeleton import HEAD_AND_HANDS
from hmdlib.training import CHECKPOINT_NAME, RunConfig, load_checkpoint, train
from hmdlib.training.loop import resolve_device
from tests.models._data import tiny_training_data

cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device on this machine")
TINY = dict(latent_dim=4, num_blocks=1, hidden_dim=16, sequence_channels=8, batch_size=8, patience=0)


def test_auto_device_is_cuda_exactly_when_available(monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert resolve_device("auto") == torch.device("cuda")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto") == torch.device("cpu")
    assert resolve_device("cuda:1") == torch.device("cuda", 1)
    assert RunConfig().device == "auto"


@cuda
@pytest.mark.parametrize("setting", [1, 2])
def test_training_resuming_and_streaming_on_cuda(setting, tmp_path, monkeypatch):
    """On the GPU: training runs there, an interrupted run resumes to the uninterrupted one (and on the CPU),
    the checkpoint loads on the CPU, the first epoch agrees with the CPU's (the noise comes from CPU
    generators on any device), and predict/streaming run on the device."""
    # full float32 convolutions, as on the CPU (cuDNN allows TF32 by default; matmul does not)
    monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
    data = tiny_training_data()
    config = RunConfig(setting=setting, max_epochs=2, device="auto", **TINY)
    full = train(config, data, tmp_path / "full")
    assert next(full.model.parameters()).is_cuda

    def interrupt(epoch, entry):
        if epoch == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(config, data, tmp_path / "cut", callbacks=[interrupt])
    (tmp_path / "cut_cpu").mkdir()
    (tmp_path / "cut_cpu" / CHECKPOINT_NAME).write_bytes((tmp_path / "cut" / CHECKPOINT_NAME).read_bytes())
    resumed = train(config, data, tmp_path / "cut")
    assert resumed.resumed
    on_cpu = train(config.replace(device="cpu"), data, tmp_path / "cut_cpu")  # a GPU run finished on a CPU
    assert on_cpu.resumed and len(on_cpu.history) == 2
    # CUDA kernels need not be bitwise deterministic
    for a, b in zip(resumed.model.parameters(), full.model.parameters(), strict=True):
        torch.testing.assert_close(a, b, atol=1e-5, rtol=1e-4)

    model, _, _ = load_checkpoint(tmp_path / "full" / CHECKPOINT_NAME)  # map_location: the CPU
    assert next(model.parameters()).device.type == "cpu"
    cpu = train(config.replace(device="cpu", max_epochs=1), data)
    assert cpu.history[0]["val_loss"] == pytest.approx(full.history[0]["val_loss"], rel=1e-3)

    gpu_model = full.model
    test: MotionWindows = data.test.subset(torch.arange(1))
    on_gpu = predict(gpu_model, test)
    torch.testing.assert_close(on_gpu.cpu(), predict(model, test), atol=1e-4, rtol=1e-4)
    poses = test.batch(torch.arange(1)).global_poses[0][:, list(HEAD_AND_HANDS)].cuda()
    jit, eager = StreamingPredictor(gpu_model, jit=True), StreamingPredictor(gpu_model)
    for t in range(20):
        got = jit.step(poses[t])
        assert got.is_cuda
        torch.testing.assert_close(got, eager.step(poses[t]), atol=1e-4, rtol=1e-4)
    world = StreamingPredictor(gpu_model, jit=True, canonicalize="headset")
    body = world.step(poses[0])
    assert body.is_cuda and torch.isfinite(se3.to_features(body)).all()
