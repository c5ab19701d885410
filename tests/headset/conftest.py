"""Shared fixtures of the headset tests: a small device log of the synthetic world and a tiny untrained
headset-frame model saved as a checkpoint (seconds to build; its bodies are not meant to be good)."""

from __future__ import annotations

import pytest
import torch

from hmdlib.checkpoint_io import CHECKPOINT_FORMAT, save_checkpoint
from hmdlib.headset import synthetic_device_log
from hmdlib.models.vae import build_model
from hmdlib.training.config import RunConfig
from tests.conftest import ROOT


@pytest.fixture(scope="session")
def unity_log():
    """2.5 s of walking and a left-hand wave as a Unity device at 90 Hz would log it: jitter, the left
    controller lost from 0.8 to 1.2 s, one sample twice, one missing -> (log, sequence at 120 Hz)."""
    return synthetic_device_log(2.5, seed=3, activities=("walk", "wave:left"), convention="unity")


@pytest.fixture(scope="session")
def tiny_checkpoint(tmp_path_factory):
    """A setting-2 model in the headset frame (smoke sizes, untrained) as an hmdlib checkpoint file."""
    return untrained_checkpoint(tmp_path_factory.mktemp("model"), setting=2, frame="headset")


def untrained_checkpoint(folder, **fields):
    """The smoke config with ``fields``, untrained, saved as ``folder/checkpoint.pt`` -> (path, model)."""
    config = RunConfig.from_toml(ROOT / "configs" / "smoke.toml").replace(**fields)
    model = build_model(config)
    path = folder / "checkpoint.pt"
    save_checkpoint(
        path,
        {
            "format": CHECKPOINT_FORMAT,
            "config": config.to_dict(),
            "config_hash": config.identity_hash(),
            "manifest_hash": "test",
            "model_state": {k: v.clone() for k, v in model.state_dict().items()},
            "metrics": {},
            "history": [],
            "finished": True,
        },
    )
    return path, model.eval()


@pytest.fixture
def double():
    return torch.float64
