"""Shared fixtures. Real motion capture lives in ../shared/data (or $HMD_SHARED_DATA) and is never committed."""

import os
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]

# Tests use small tensors: one thread avoids oversubscribing the 2 shared cores (3-20x faster there).
torch.set_num_threads(1)


def shared_data_dir() -> Path:
    return Path(os.environ.get("HMD_SHARED_DATA", ROOT.parent / "shared" / "data"))


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """Path to the real motion data; skips the test with a clear message when it is absent."""
    path = shared_data_dir()
    if not path.is_dir():
        pytest.skip(f"real motion data not found at {path} (set HMD_SHARED_DATA); skipping real-data test")
    return path


@pytest.fixture(autouse=True)
def _seed_and_threads():
    torch.manual_seed(0)
    yield
