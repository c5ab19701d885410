"""RunConfig, the training loop, checkpoints, resumption, train_or_load and the ``hmd train`` CLI."""

import dataclasses
import json
from pathlib import Path

import pytest
import torch

from hmdlib.cli import main as hmd_main
from hmdlib.errors import CheckpointError, ConfigError
from hmdlib.training import (
    CHECKPOINT_NAME,
    RunConfig,
    load_checkpoint,
    load_config,
    train,
    train_or_load,
)
from hmdlib.training import loop as loop_module
from tests.models._data import tiny_training_data

ROOT = Path(__file__).resolve().parents[1]
TINY = dict(
    latent_dim=4, num_blocks=1, hidden_dim=16, sequence_channels=8, batch_size=8, device="cpu", patience=0
)


def tiny(setting=1, **kw):
    return RunConfig(setting=setting, **{**TINY, **kw})


def params(model):
    return torch.cat([p.detach().flatten() for p in model.state_dict().values()])


# ---- config --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", ["model0", "model1", "model2", "model3", "model4", "smoke"])
def test_shipped_configs_load(name):
    config = RunConfig.from_toml(ROOT / "configs" / f"{name}.toml")
    assert config.name == name
    if name != "smoke":
        assert config.setting == int(name[-1])
    if config.has_frozen_decoder:
        assert config.decoder_checkpoint


def test_config_overrides_and_errors(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('setting = 2\nbeta = 1\nframe = "pelvis"\n')
    config = load_config(path, ["beta=0.1", "latent_dim=30", "frame=headset", 'data_paths=["a", "b"]'])
    assert (config.setting, config.beta, config.latent_dim, config.frame) == (2, 0.1, 30, "headset")
    assert config.data_paths == ("a", "b") and isinstance(load_config(path).beta, float)
    with pytest.raises(ConfigError, match="unknown field.*latnt_dim"):
        load_config(path, ["latnt_dim=3"])
    path.write_text("setting = 1\nbogus = 3\n")
    with pytest.raises(ConfigError, match=r"c\.toml.*bogus"):
        RunConfig.from_toml(path)
    for bad, match in [
        ("setting=7", "setting"),
        ("latent_dim=1.5", "latent_dim"),
        ("beta=-1", "beta"),
        ("frame=world", "frame"),
        ("predict_root_translation=1", "predict_root_translation"),
    ]:
        with pytest.raises(ConfigError, match=match):
            RunConfig().with_overrides([bad])
    with pytest.raises(ConfigError, match="key=value"):
        RunConfig().with_overrides(["beta"])
    with pytest.raises(ConfigError, match="does not exist"):
        RunConfig.from_toml(tmp_path / "nope.toml")


def test_config_roundtrip_and_identity():
    config = tiny(2, beta=0.5)
    assert RunConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert config.replace(device="cuda").identity_hash() == config.identity_hash()
    assert config.replace(beta=0.6).identity_hash() != config.identity_hash()


# ---- training ------------------------------------------------------------------------------------------
def test_training_reduces_the_loss_and_writes_a_complete_checkpoint(tmp_path, capsys):
    data = tiny_training_data()
    result = train(tiny(1, max_epochs=3, lr=3e-3), data, tmp_path)
    assert capsys.readouterr().out == ""  # the library never prints
    losses = [h["val_loss"] for h in result.history]
    assert len(losses) == 3 and losses[-1] < losses[0]
    assert result.checkpoint_path == tmp_path / CHECKPOINT_NAME
    payload = torch.load(result.checkpoint_path, weights_only=True)
    for key in ("config", "manifest_hash", "seed", "code_version", "metrics", "history", "model_state"):
        assert key in payload
    assert payload["manifest_hash"] == data.manifest_hash
    assert payload["code_version"]["hmdlib"]
    assert {"optimizer", "shuffle_rng", "noise_rng", "model_state", "epoch"} <= set(payload["resume"])
    model, config, meta = load_checkpoint(result.checkpoint_path)
    assert config == result.config and meta["finished"]
    assert torch.equal(params(model), params(result.model))
    assert meta["metrics"]["loss"] == min(losses)


def test_resumed_run_equals_uninterrupted_run(tmp_path):
    data = tiny_training_data()
    config = tiny(2, max_epochs=2)
    full = train(config, data, tmp_path / "full")

    def interrupt(epoch, entry):
        if epoch == 1:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        train(config, data, tmp_path / "cut", callbacks=[interrupt])
    assert not torch.load(tmp_path / "cut" / CHECKPOINT_NAME, weights_only=True)["finished"]
    resumed = train(config, data, tmp_path / "cut")
    assert resumed.resumed and resumed.trained_epochs == 1
    assert torch.equal(params(resumed.model), params(full.model))
    strip = [{k: v for k, v in h.items() if k != "seconds"} for h in full.history]
    assert [{k: v for k, v in h.items() if k != "seconds"} for h in resumed.history] == strip
    # the latest weights too, not only the best ones
    a = torch.load(tmp_path / "full" / CHECKPOINT_NAME, weights_only=True)["resume"]["model_state"]
    b = torch.load(tmp_path / "cut" / CHECKPOINT_NAME, weights_only=True)["resume"]["model_state"]
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_same_seed_same_result_without_run_dir():
    data = tiny_training_data()
    a, b = (train(tiny(1, max_epochs=1), data) for _ in range(2))
    c = train(tiny(1, max_epochs=1, seed=1), data)
    assert a.checkpoint_path is None
    assert torch.equal(params(a.model), params(b.model)) and not torch.equal(params(a.model), params(c.model))


def test_early_stopping_keeps_the_best_epoch(monkeypatch):
    data = tiny_training_data()
    losses = iter([5.0, 4.0, 6.0, 7.0, 8.0, 9.0])

    def fake_eval(model, windows, config, generator=None, **kw):
        return {"loss": next(losses), "kl": 0.0, "position_error": 0.0, "angle_error": 0.0}

    monkeypatch.setattr(loop_module, "evaluate_objective", fake_eval)
    weights = {}
    result = train(
        tiny(1, max_epochs=6, patience=2), data, callbacks=[lambda e, h: weights.setdefault(e, None)]
    )
    assert result.stopped_early and len(result.history) == 4 and result.metrics["epoch"] == 2


def test_frozen_decoder_does_not_change_in_training(tmp_path):
    data = tiny_training_data()
    model0 = train(tiny(0, max_epochs=1), data, tmp_path / "m0")
    result = train(
        tiny(3, max_epochs=1, decoder_checkpoint=str(model0.checkpoint_path)), data, tmp_path / "m3"
    )
    for k, v in result.model.decoder.state_dict().items():
        assert torch.equal(v, model0.model.decoder.state_dict()[k])


def test_train_or_load(tmp_path, monkeypatch):
    data = tiny_training_data()
    config = tiny(1, max_epochs=1)
    first = train_or_load(config, data, tmp_path)
    assert not first.loaded and first.trained_epochs == 1
    second = train_or_load(config, data, tmp_path)
    assert second.loaded and torch.equal(params(second.model), params(first.model))
    # another config in the same folder: train() refuses, train_or_load retrains over it
    other = config.replace(beta=1.0)
    with pytest.raises(CheckpointError, match="another run"):
        train(other, data, tmp_path)
    third = train_or_load(other, data, tmp_path)
    assert not third.loaded and load_checkpoint(tmp_path / CHECKPOINT_NAME)[1] == other
    # other data: retrains too
    moved = dataclasses.replace(data, manifest_hash="different")
    assert not train_or_load(other, moved, tmp_path).loaded


def test_bad_checkpoints_raise_checkpoint_error_naming_the_file(tmp_path):
    bad = tmp_path / "corrupt.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt.pt"):
        load_checkpoint(bad)
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": torch.zeros(2)}, foreign)
    with pytest.raises(CheckpointError, match="foreign.pt.*not an hmdlib checkpoint"):
        load_checkpoint(foreign)
    result = train(tiny(1, max_epochs=1), tiny_training_data(), tmp_path / "run")
    payload = torch.load(result.checkpoint_path, weights_only=True)
    payload["model_state"]["encoder.extra"] = torch.zeros(1)  # strict loading refuses it
    torch.save(payload, tmp_path / "extra.pt")
    with pytest.raises(CheckpointError, match="extra.pt.*does not match"):
        load_checkpoint(tmp_path / "extra.pt")
    with pytest.raises(CheckpointError, match="does not exist"):
        load_checkpoint(tmp_path / "missing.pt")


def test_progress_bars_only_on_request(tmp_path, capsys):
    train(tiny(1, max_epochs=1), tiny_training_data(), progress=True)
    captured = capsys.readouterr()
    assert captured.out == "" and "epoch" in captured.err


# ---- CLI -----------------------------------------------------------------------------------------------
def test_cli_train(tmp_path, monkeypatch, capsys):
    import hmdlib.cli.train as cli_train

    monkeypatch.setattr(
        cli_train, "prepare_data", lambda config, cache_dir=None, progress=False: tiny_training_data()
    )
    argv = [
        "train",
        "--config",
        str(ROOT / "configs" / "smoke.toml"),
        "--set",
        "max_epochs=1",
        "--set",
        "hidden_dim=16",
        "--run-dir",
        str(tmp_path),
    ]
    assert hmd_main(argv) == 0
    out = capsys.readouterr().out
    assert "epoch    1" in out and "checkpoint" in out
    assert (tmp_path / CHECKPOINT_NAME).exists()
    assert hmd_main(argv) == 0 and "loaded" in capsys.readouterr().out
    assert hmd_main(["train", "--config", str(ROOT / "configs" / "smoke.toml"), "--set", "nope=1"]) == 2
    assert "unknown field" in capsys.readouterr().err
    assert hmd_main(["train", "--set", "beta=0.5", "--print-config"]) == 0
    assert json.loads(capsys.readouterr().out)["beta"] == 0.5
