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


def test_streaming_configs_pair_a_model0_with_its_model4():
    """configs/streaming: a headset-frame model 4 whose frozen decoder is the streaming model 0's size."""
    from hmdlib.models import build_model

    model0 = RunConfig.from_toml(ROOT / "configs" / "streaming" / "model0.toml")
    model4 = RunConfig.from_toml(ROOT / "configs" / "streaming" / "model4.toml")
    assert (model0.setting, model4.setting) == (0, 4)
    assert model0.frame == model4.frame == "headset"
    assert model4.decoder_checkpoint.endswith(f"{model0.name}/checkpoint.pt")
    for field in ("latent_dim", "num_blocks", "hidden_dim", "activation", "normalization"):
        assert getattr(model0, field) == getattr(model4, field)
    # smaller than the paper-sized model 4: under 2 MB of float32 weights (docs/models.md, "Streaming")
    paper = build_model(RunConfig.from_toml(ROOT / "configs" / "model4.toml"), load_decoder=False)
    small = build_model(model4, load_decoder=False)
    size = lambda m: 4 * sum(p.numel() for p in m.parameters())  # noqa: E731
    assert size(small) < 2e6 < size(paper)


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


def test_added_fields_keep_earlier_identities_and_validate():
    """A field added later (ADDED_FIELDS) enters the identity hash only when set away from its default."""
    import hashlib

    from hmdlib.training.config import ADDED_FIELDS, RUNTIME_FIELDS

    config = tiny(4)
    before = {k: v for k, v in config.to_dict().items() if k not in RUNTIME_FIELDS and k not in ADDED_FIELDS}
    digest = hashlib.sha256(json.dumps(before, sort_keys=True).encode()).hexdigest()
    assert config.identity_hash() == digest
    observed = config.replace(likelihood="head_and_hands")
    assert observed.identity_hash() != digest and observed.likelihood_joints == (15, 20, 21)
    assert config.likelihood_joints is None
    for setting in (0, 1, 2):
        with pytest.raises(ConfigError, match="likelihood.*settings 3 and 4"):
            tiny(setting, likelihood="head_and_hands")
    with pytest.raises(ConfigError, match="likelihood"):
        tiny(4, likelihood="legs")
    # posterior matching ignores the ELBO's fields: they neither validate against it nor split its identity
    matching = tiny(4, objective="posterior_matching")
    assert matching.replace(beta=5.0, num_samples=3).identity_hash() == matching.identity_hash()
    assert matching.replace(lr=1e-4).identity_hash() != matching.identity_hash()
    with pytest.raises(ConfigError, match="likelihood.*does not use it"):
        matching.replace(likelihood="head_and_hands")


def test_head_and_hands_likelihood_trains_the_encoder_of_model_4(tmp_path):
    """The observed-joints objective: the validation reconstruction counts 3 joints, the errors all 22."""
    data = tiny_training_data()
    model0 = train(tiny(0, max_epochs=1), data, tmp_path / "m0")
    config = tiny(
        4, max_epochs=2, beta=1.0, likelihood="head_and_hands", decoder_checkpoint=str(model0.checkpoint_path)
    )
    result = train(config, data, tmp_path / "m4")
    full = train(config.replace(likelihood="full_body"), data, tmp_path / "m4_full")
    last, last_full = result.history[-1], full.history[-1]
    assert last["val_reconstruction"] > last_full["val_reconstruction"]  # 3 terms instead of 22
    assert len(result.metrics["position_error_per_joint"]) == 22
    payload = torch.load(result.checkpoint_path, weights_only=True)
    assert payload["config"]["likelihood"] == "head_and_hands"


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


DROPOUTS = dict(input_mask=True, dropout_rate=0.5, dropout_head_only=0.1)  # masks from the seeded generators


@pytest.mark.parametrize(
    "schedule, extra",
    [("constant", {}), ("cosine", {}), ("constant", DROPOUTS)],
    ids=["constant", "cosine", "dropouts"],
)
def test_resumed_run_equals_uninterrupted_run(tmp_path, schedule, extra):
    data = tiny_training_data()
    config = tiny(2, max_epochs=2, lr_schedule=schedule, **extra)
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


def test_cosine_schedule_decays_the_learning_rate_per_epoch():
    config = tiny(1, max_epochs=4, lr=1e-3, lr_schedule="cosine")
    assert [config.learning_rate(e) for e in range(4)] == pytest.approx(
        [1e-3, 8.536e-4, 5e-4, 1.464e-4], rel=1e-3
    )
    assert tiny(1, lr=1e-3).learning_rate(3) == 1e-3
    history = train(config, tiny_training_data()).history
    assert [h["lr"] for h in history] == pytest.approx([config.learning_rate(e) for e in range(4)])
    with pytest.raises(ConfigError, match="lr_schedule"):
        tiny(1, lr_schedule="step")


# ---- continuing a finished run to more epochs (issue 14) -------------------------------------------------
def _without_seconds(history):
    return [{k: v for k, v in h.items() if k != "seconds"} for h in history]


def _latest_weights(run_dir):
    return torch.load(run_dir / CHECKPOINT_NAME, weights_only=True)["resume"]["model_state"]


def test_continued_run_equals_the_run_trained_in_one_go(tmp_path):
    """Constant lr: 2 epochs, then continued to 4, is the 4-epoch run bit for bit (best and latest weights,
    history, Adam state through them), and its checkpoint is that run's: a plain call loads it."""
    data = tiny_training_data()
    short, long = tiny(1, max_epochs=2), tiny(1, max_epochs=4)
    train(short, data, tmp_path / "run")
    with pytest.raises(CheckpointError, match=r"max_epochs \(checkpoint 2, this config 4\).*continue_run"):
        train(long, data, tmp_path / "run")  # without the flag: refused, as before, with the way out named
    continued = train(long, data, tmp_path / "run", continue_run=True)
    assert continued.continued and continued.resumed and continued.trained_epochs == 2
    assert [h["epoch"] for h in continued.history] == [1, 2, 3, 4]
    one_go = train(long, data, tmp_path / "one_go")
    assert _without_seconds(continued.history) == _without_seconds(one_go.history)
    assert torch.equal(params(continued.model), params(one_go.model))
    a, b = _latest_weights(tmp_path / "run"), _latest_weights(tmp_path / "one_go")
    assert all(torch.equal(a[k], b[k]) for k in a)
    _, config, meta = load_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)
    assert config == long and meta["finished"] and meta["config_hash"] == long.identity_hash()
    assert meta["lr_segments"] == [{"start_epoch": 0, "max_epochs": 2}, {"start_epoch": 2, "max_epochs": 4}]
    assert train(long, data, tmp_path / "run").loaded
    assert train_or_load(long, data, tmp_path / "run").loaded


def test_continuing_refuses_another_config_and_a_max_epochs_not_larger(tmp_path):
    data = tiny_training_data()
    config = tiny(1, max_epochs=2)
    train(config, data, tmp_path)
    with pytest.raises(CheckpointError, match=r"another run.*beta \(checkpoint 0\.01, this config 1\.0\)"):
        train(config.replace(max_epochs=4, beta=1.0), data, tmp_path, continue_run=True)
    with pytest.raises(CheckpointError, match="data manifest"):
        train(
            config.replace(max_epochs=4),
            dataclasses.replace(data, manifest_hash="x"),
            tmp_path,
            continue_run=True,
        )
    for fewer in (1, 0):
        with pytest.raises(ConfigError, match=f"trained 2 epochs.*needs max_epochs > 2, got {fewer}"):
            train(config.replace(max_epochs=fewer), data, tmp_path, continue_run=True)
    same = train(config, data, tmp_path, continue_run=True)  # the same max_epochs: the finished run, loaded
    assert same.loaded and not same.continued and len(same.history) == 2
    assert load_checkpoint(tmp_path / CHECKPOINT_NAME)[1] == config  # nothing was rewritten
    with pytest.raises(ConfigError, match="needs resume=True"):
        train(config.replace(max_epochs=4), data, tmp_path, resume=False, continue_run=True)


def test_continuing_carries_the_early_stopping_state(tmp_path, monkeypatch):
    """patience 2: 3 epochs (one without improvement), continued to 6, stops after epoch 4, as the 6-epoch run
    does; continuing a run that stopped early adds no epoch."""
    data = tiny_training_data()
    losses = [5.0, 4.0, 6.0, 7.0, 3.0, 2.0]
    calls = iter(losses + losses)

    def fake_eval(model, windows, config, generator=None, **kw):
        return {"loss": next(calls), "kl": 0.0, "position_error": 0.0, "angle_error": 0.0}

    monkeypatch.setattr(loop_module, "evaluate_objective", fake_eval)
    config = tiny(1, max_epochs=3, patience=2)
    first = train(config, data, tmp_path)
    assert not first.stopped_early and len(first.history) == 3
    continued = train(config.replace(max_epochs=6), data, tmp_path, continue_run=True)
    assert continued.stopped_early and [h["epoch"] for h in continued.history] == [1, 2, 3, 4]
    assert continued.metrics["epoch"] == 2
    one_go = train(config.replace(max_epochs=6), data)  # the next four losses: 5, 4, 6, 7 -> stops at 4
    assert one_go.stopped_early and len(one_go.history) == 4
    assert torch.equal(params(continued.model), params(one_go.model))
    again = train(config.replace(max_epochs=10), data, tmp_path, continue_run=True)
    assert again.loaded and again.stopped_early and len(again.history) == 4
    assert load_checkpoint(tmp_path / CHECKPOINT_NAME)[1].max_epochs == 6


def test_continuing_a_cosine_run_restarts_the_cosine_only_on_request(tmp_path):
    """A 2-epoch cosine run (lr, lr/2) continued to 4 with cosine_restart trains epochs 3, 4 on a new cosine
    (lr, lr/2), recorded in lr_segments; its hash is not the one-go 4-epoch run's, which it never passes for.
    An interrupted continuation resumes on the new segment, bit for bit."""
    data = tiny_training_data()
    config = tiny(1, max_epochs=2, lr=1e-3, lr_schedule="cosine")
    long = config.replace(max_epochs=4)
    train(config, data, tmp_path / "run")
    with pytest.raises(ConfigError, match="cosine.*cosine_restart=True"):
        train(long, data, tmp_path / "run", continue_run=True)
    continued = train(long, data, tmp_path / "run", continue_run=True, cosine_restart=True)
    assert [h["lr"] for h in continued.history] == pytest.approx([1e-3, 5e-4, 1e-3, 5e-4])
    assert [long.learning_rate(e, 2) for e in (2, 3)] == pytest.approx([1e-3, 5e-4])
    assert [long.learning_rate(e) for e in (2, 3)] == pytest.approx([5e-4, 1.464e-4], rel=1e-3)
    meta = load_checkpoint(tmp_path / "run" / CHECKPOINT_NAME)[2]
    assert meta["lr_segments"] == [{"start_epoch": 0, "max_epochs": 2}, {"start_epoch": 2, "max_epochs": 4}]
    assert meta["config_hash"] != long.identity_hash()
    assert meta["config_hash"] == long.identity_hash(meta["lr_segments"])
    with pytest.raises(CheckpointError, match="restarted cosine.*continue_run=True"):
        train(long, data, tmp_path / "run")  # a plain call: not the one-go cosine run
    assert train(long, data, tmp_path / "run", continue_run=True).loaded

    def interrupt(epoch, entry):
        if epoch == 3:
            raise KeyboardInterrupt

    train(config, data, tmp_path / "cut")
    with pytest.raises(KeyboardInterrupt):
        train(long, data, tmp_path / "cut", callbacks=[interrupt], continue_run=True, cosine_restart=True)
    resumed = train(long, data, tmp_path / "cut", continue_run=True)
    assert resumed.resumed and not resumed.continued and resumed.trained_epochs == 1
    assert _without_seconds(resumed.history) == _without_seconds(continued.history)
    assert torch.equal(params(resumed.model), params(continued.model))


def test_continuing_an_interrupted_run(tmp_path):
    """An interrupted run: continue_run with its own max_epochs is the ordinary resume; with a larger one
    (constant lr) it is the run trained in one go to that many epochs."""
    data = tiny_training_data()
    config = tiny(1, max_epochs=2)

    def interrupt(epoch, entry):
        raise KeyboardInterrupt

    for name in ("a", "b"):
        with pytest.raises(KeyboardInterrupt):
            train(config, data, tmp_path / name, callbacks=[interrupt])
    resumed = train(config, data, tmp_path / "a", continue_run=True)
    assert resumed.resumed and not resumed.continued and resumed.trained_epochs == 1
    assert torch.equal(params(resumed.model), params(train(config, data).model))
    longer = train(config.replace(max_epochs=3), data, tmp_path / "b", continue_run=True)
    assert longer.continued and [h["epoch"] for h in longer.history] == [1, 2, 3]
    assert torch.equal(params(longer.model), params(train(config.replace(max_epochs=3), data).model))


def test_cli_train_continue(tmp_path, monkeypatch, capsys):
    import hmdlib.cli.train as cli_train

    monkeypatch.setattr(
        cli_train, "prepare_data", lambda config, cache_dir=None, progress=False: tiny_training_data()
    )
    base = ["train", *[f"--set={k}={json.dumps(v)}" for k, v in TINY.items()], "--run-dir", str(tmp_path)]
    assert hmd_main([*base, "--set", "max_epochs=1"]) == 0
    capsys.readouterr()
    assert hmd_main([*base, "--set", "max_epochs=2"]) == 2
    assert "continue_run=True (hmd train --continue)" in capsys.readouterr().err
    assert hmd_main([*base, "--continue", "--set", "max_epochs=2"]) == 0
    out = capsys.readouterr().out
    assert "epoch    2" in out and "epoch    1" not in out and "continued to epoch 2" in out
    assert len(load_checkpoint(tmp_path / CHECKPOINT_NAME)[2]["history"]) == 2
    assert hmd_main([*base, "--continue", "--set", "max_epochs=1"]) == 2
    assert "needs max_epochs > 2" in capsys.readouterr().err
    assert hmd_main([*base, "--cosine-restart", "--set", "max_epochs=3"]) == 2
    assert "only applies with --continue" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        hmd_main([*base, "--continue", "--restart"])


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


def test_any_changed_byte_in_a_checkpoint_is_detected(tmp_path):
    """The checkpoint is sealed with the SHA-256 of its bytes (zip comment): a flipped byte anywhere, a cut or
    an inserted byte is a CheckpointError naming the file, never weights read wrong (issue 11: weights up to
    2.5e38 loaded silently). The file stays a plain torch.save archive."""
    import zipfile

    result = train(tiny(1, max_epochs=1), tiny_training_data(), tmp_path / "run")
    raw = result.checkpoint_path.read_bytes()
    assert zipfile.ZipFile(result.checkpoint_path).comment.startswith(b"hmdlib-sha256:")
    assert torch.load(result.checkpoint_path, weights_only=True)["finished"]
    load_checkpoint(result.checkpoint_path)  # intact: loads
    bad = tmp_path / "damaged.pt"
    n = len(raw)
    flips = sorted(set(range(0, n, max(1, n // 300))) | set(range(n - 120, n)))
    for i in flips:
        damaged = bytearray(raw)
        damaged[i] ^= 0x5A
        bad.write_bytes(bytes(damaged))
        with pytest.raises(CheckpointError) as err:
            load_checkpoint(bad)
        assert str(err.value).startswith(f"checkpoint {bad} is "), (i, str(err.value))
        assert "damaged" in str(err.value) or "truncated" in str(err.value), (i, str(err.value))
    for mutated in (raw[: n // 2], raw[:-1], raw[:-90], raw[:100] + b"x" + raw[100:], raw + b"\n"):
        bad.write_bytes(mutated)
        with pytest.raises(CheckpointError, match="damaged|truncated"):
            load_checkpoint(bad)


def test_run_names_are_one_path_component(tmp_path):
    """A name becomes runs/<name>: separators, '..', empty names and control characters are refused, from a
    config file, --set, or the config inside a checkpoint (issue 11: a downloaded checkpoint named ../../x)."""
    from hmdlib.training.checkpoint import read_checkpoint, save_checkpoint
    from hmdlib.training.config import check_path_name

    for bad in ("../../x", "..", ".", "a/b", "a\\b", "/abs", "", "  ", "x\x00y", "up..down"):
        with pytest.raises(ConfigError, match="field 'name'.*not usable as a run folder name"):
            RunConfig(name=bad)
        with pytest.raises(ConfigError, match="label"):
            check_path_name(bad, "label")
    for good in ("model1", "course_model2_b0.1", "m3_d15_n6_b1e-05", "run 2"):
        assert RunConfig(name=good).name == good == check_path_name(good)
    path = tmp_path / "c.toml"
    path.write_text('name = "../../outside"\n')
    with pytest.raises(ConfigError, match=r"c\.toml.*'name'.*'\.\.'"):
        load_config(path)
    with pytest.raises(ConfigError, match="--set.*'name'.*path separator"):
        load_config(None, ["name=a/b"])
    result = train(tiny(1, max_epochs=1), tiny_training_data(), tmp_path / "run")
    payload = read_checkpoint(result.checkpoint_path)
    payload["config"]["name"] = "../../x"
    save_checkpoint(tmp_path / "evil.pt", payload)
    with pytest.raises(CheckpointError, match="evil.pt holds an invalid config.*'name'"):
        load_checkpoint(tmp_path / "evil.pt")


def test_config_that_is_a_directory_or_missing_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ConfigError, match="is a directory, not a TOML file"):
        RunConfig.from_toml(tmp_path)
    (tmp_path / "latin1.toml").write_bytes(b'name = "caf\xe9"\n')
    with pytest.raises(ConfigError, match="latin1.toml is not UTF-8 text"):
        RunConfig.from_toml(tmp_path / "latin1.toml")
    for command in ("train", "sweep"):
        assert hmd_main([command, "--config", str(tmp_path)]) == 2
        err = capsys.readouterr().err
        assert f"config file {tmp_path} is a directory" in err and "Traceback" not in err
        assert hmd_main([command, "--config", str(tmp_path / "absent.toml")]) == 2
        assert "absent.toml does not exist" in capsys.readouterr().err


def test_cli_train_writes_under_runs_and_refuses_names_leading_out(tmp_path, monkeypatch, capsys):
    import hmdlib.cli.train as cli_train

    monkeypatch.setattr(
        cli_train, "prepare_data", lambda config, cache_dir=None, progress=False: tiny_training_data()
    )
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    tiny_set = [f"--set={k}={json.dumps(v)}" for k, v in {**TINY, "max_epochs": 1}.items()]
    assert hmd_main(["train", "--set", 'name="../../escaped"', *tiny_set]) == 2
    assert "not usable as a run folder name" in capsys.readouterr().err
    assert hmd_main(["train", "--set", "name=a/b", *tiny_set]) == 2
    assert sorted(p.name for p in tmp_path.rglob("*") if p.is_file()) == []
    assert hmd_main(["train", "--set", "name=inside", *tiny_set]) == 0
    assert [p.relative_to(tmp_path) for p in tmp_path.rglob("*") if p.is_file()] == [
        Path("work/runs/inside") / CHECKPOINT_NAME
    ]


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


def test_posterior_matching_fits_the_encoder_to_model0_posteriors(tmp_path):
    """objective="posterior_matching": loss = mean KL(q_0(z | x) || q(z | f(x))) with model 0's encoder,
    which training lowers; the decoder stays frozen and the teacher is not part of the model."""
    from torch.distributions import kl_divergence

    from hmdlib.objective import posterior_matching_terms
    from hmdlib.training import objective_function

    data = tiny_training_data()
    model0 = train(tiny(0, max_epochs=1), data, tmp_path / "m0")
    config = tiny(
        4,
        max_epochs=3,
        lr=3e-3,
        objective="posterior_matching",
        decoder_checkpoint=str(model0.checkpoint_path),
    )
    assert config.identity_hash() != config.replace(objective="elbo").identity_hash()
    result = train(config, data, tmp_path / "m4")
    losses = [h["val_loss"] for h in result.history]
    assert losses[-1] < losses[0]
    assert not any(k.startswith("teacher") for k in result.model.state_dict())
    for k, v in result.model.decoder.state_dict().items():
        assert torch.equal(v, model0.model.decoder.state_dict()[k])
    batch = data.validation.batch(torch.arange(4))
    terms = objective_function(config)(result.model, batch, torch.Generator().manual_seed(0))
    with torch.no_grad():
        q0 = model0.model.encode_features(result.model.target_body_features(batch))
        q = result.model.encode(batch)
        expected = kl_divergence(q0, q).sum(-1).mean()
    assert terms["loss"].item() == pytest.approx(expected.item(), rel=1e-5)
    assert set(loop_module.SCALAR_TERMS) <= set(terms) and terms["position_error_per_joint"].shape == (22,)
    assert posterior_matching_terms.__module__ == "hmdlib.objective.posterior_matching"
    for setting in (0, 1, 2):
        with pytest.raises(ConfigError, match="posterior matching"):
            tiny(setting, objective="posterior_matching")


def test_matched_variance_fits_the_mean_by_the_likelihood_and_the_spread_by_matching(tmp_path):
    """objective="matched_variance": loss = KL(q_0 || N(stop_grad(mu), sigma)) - log p(x | G(mu))."""
    from torch.distributions import kl_divergence

    from hmdlib.objective import log_likelihood, posterior_matching_terms
    from hmdlib.training import objective_function

    data = tiny_training_data()
    model0 = train(tiny(0, max_epochs=1), data, tmp_path / "m0")
    config = tiny(3, objective="matched_variance", decoder_checkpoint=str(model0.checkpoint_path))
    model = train(config.replace(max_epochs=1), data).model
    batch = data.validation.batch(torch.arange(3))
    terms = objective_function(config)(model, batch, torch.Generator().manual_seed(0))
    with torch.no_grad():
        q0 = model0.model.encode_features(model.target_body_features(batch))
        q = model.encode(batch)
        expected = (
            kl_divergence(q0, q).sum(-1).mean()
            - log_likelihood(model.decode(q.loc), model.targets(batch)).mean()
        )
    assert terms["loss"].item() == pytest.approx(expected.item(), rel=1e-4)
    with pytest.raises(ValueError, match="mean_from"):
        posterior_matching_terms(model, model0.model.encoder, batch, mean_from="prior")


# ---- recalibrating models 1 and 2 (docs/models.md) -------------------------------------------------------
def test_decoder_checkpoint_only_where_a_decoder_is_frozen():
    for setting in (1, 2):
        with pytest.raises(ConfigError, match="trains its own decoder"):
            tiny(setting, decoder_checkpoint="runs/model2/checkpoint.pt")
    assert not tiny(0).has_frozen_decoder
    assert tiny(0, decoder_checkpoint="runs/model2/checkpoint.pt").has_frozen_decoder
    with pytest.raises(ConfigError, match="settings 3 and 4"):
        tiny(0, decoder_checkpoint="runs/model2/checkpoint.pt", likelihood="head_and_hands")
    with pytest.raises(ConfigError, match="posterior matching"):
        tiny(0, decoder_checkpoint="runs/model2/checkpoint.pt", objective="matched_variance")


def test_recalibrating_model2_keeps_its_decoder(tmp_path):
    """Setting 0 on model 2's checkpoint trains only a full-body encoder for model 2's (frozen) decoder; a
    matched-variance setting-4 run on that checkpoint refits the sequence encoder under the same decoder."""
    from hmdlib.models import build_model
    from hmdlib.training.checkpoint import file_sha256

    data = tiny_training_data()
    model2 = train(tiny(2, max_epochs=1), data, tmp_path / "m2")
    decoder2 = model2.model.decoder.state_dict()
    config0 = tiny(0, max_epochs=3, lr=3e-3, decoder_checkpoint=str(model2.checkpoint_path))
    fresh = build_model(config0)
    assert not any(p.requires_grad for p in fresh.decoder.parameters())
    assert all(p.requires_grad for p in fresh.encoder.parameters())
    full_body = train(config0, data, tmp_path / "m0")
    losses = [h["val_loss"] for h in full_body.history]
    assert losses[-1] < losses[0]
    payload = torch.load(full_body.checkpoint_path, weights_only=True)
    assert payload["decoder_checkpoint_sha256"] == file_sha256(model2.checkpoint_path)

    config4 = tiny(
        4, max_epochs=1, objective="matched_variance", decoder_checkpoint=str(full_body.checkpoint_path)
    )
    recalibrated = train(config4, data, tmp_path / "m4")
    for model in (full_body.model, recalibrated.model, load_checkpoint(recalibrated.checkpoint_path)[0]):
        for k, v in model.decoder.state_dict().items():
            assert torch.equal(v, decoder2[k])
    initial = build_model(config4).encoder.state_dict()  # the encoder trained away from its initial weights
    assert not torch.equal(recalibrated.model.encoder.state_dict()["output.weight"], initial["output.weight"])
    with pytest.raises(CheckpointError, match="latent_dim"):
        build_model(config0.replace(latent_dim=5))
    with pytest.raises(CheckpointError, match="frame"):
        build_model(config0.replace(frame="headset"))
    # settings 3 and 4 freeze model 0's decoder (and match its encoder): model 2's own checkpoint is refused
    with pytest.raises(CheckpointError, match="setting 2"):
        train(config4.replace(decoder_checkpoint=str(model2.checkpoint_path)), data)
    from hmdlib.training import objective_function

    with pytest.raises(CheckpointError, match="setting 2"):  # the teacher's own check
        objective_function(config4.replace(decoder_checkpoint=str(model2.checkpoint_path)))
    # a run may not freeze the decoder of the checkpoint it is about to overwrite
    with pytest.raises(ConfigError, match="own checkpoint"):
        train(config0.replace(decoder_checkpoint=str(full_body.checkpoint_path)), data, tmp_path / "m0")


def test_missing_decoder_checkpoint_is_a_clear_error(tmp_path):
    data = tiny_training_data()
    with pytest.raises(ConfigError, match="needs decoder_checkpoint"):
        train(tiny(3), data)
    with pytest.raises(CheckpointError, match="does not exist"):
        train(tiny(4, decoder_checkpoint=str(tmp_path / "moved.pt")), data)
    with pytest.raises(CheckpointError, match="does not exist"):
        train(tiny(0, decoder_checkpoint=str(tmp_path / "moved.pt")), data)


def test_recalibration_recipe_runs_from_the_cli(tmp_path, capsys):
    """The three ``hmd train`` calls of docs/models.md, "Recalibrating models 1 and 2", on the smoke config."""
    smoke = ["train", "--config", str(ROOT / "configs" / "smoke.toml"), "--set", "max_epochs=1"]
    m2, m0, m4 = (tmp_path / n for n in ("model2", "model2_full_body", "model2_recalibrated"))
    assert hmd_main([*smoke, "--set", "setting=2", "--run-dir", str(m2)]) == 0
    assert (
        hmd_main(
            [*smoke, "--set", "setting=0", "--set", f'decoder_checkpoint="{m2 / CHECKPOINT_NAME}"']
            + ["--run-dir", str(m0)]
        )
        == 0
    )
    recalibrate = [*smoke, "--set", "setting=4", "--set", f'decoder_checkpoint="{m0 / CHECKPOINT_NAME}"']
    assert hmd_main([*recalibrate, "--set", 'objective="matched_variance"', "--run-dir", str(m4)]) == 0
    capsys.readouterr()
    decoder2 = load_checkpoint(m2 / CHECKPOINT_NAME)[0].decoder.state_dict()
    for k, v in load_checkpoint(m4 / CHECKPOINT_NAME)[0].decoder.state_dict().items():
        assert torch.equal(v, decoder2[k])
    # a setting-4 run straight on model 2's checkpoint has no full-body teacher: a clear error
    wrong = [*smoke, "--set", "setting=4", "--set", f'decoder_checkpoint="{m2 / CHECKPOINT_NAME}"']
    assert hmd_main([*wrong, "--run-dir", str(tmp_path / "wrong")]) == 2
    assert "expected setting 0" in capsys.readouterr().err


@pytest.mark.parametrize("label", ["../../x", "a/b", "", ".."])
def test_cli_evaluate_label_is_one_path_component(label, capsys):
    """hmd evaluate writes runs/evaluation/<label>.json: a label leading out of that folder is a usage error
    (exit 2, the option and the defect named) before anything is computed."""
    with pytest.raises(SystemExit) as err:
        hmd_main(["evaluate", "--baseline", "mean", "--label", label])
    assert err.value.code == 2
    message = capsys.readouterr().err
    assert "argument --label: name" in message and repr(label) in message
