"""Shared fixtures. Real data comes from $MPP_REAL_DATA (default ../shared/data/real); when it is
missing the tests that need it fail, never skip, so a green run always means they ran."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # before torch loads: see mpp_env/__init__.py


def real_data_root() -> Path:
    return Path(os.environ.get("MPP_REAL_DATA", REPO_ROOT.parent / "shared" / "data" / "real"))


@pytest.fixture(scope="session")
def real_data() -> Path:
    root = real_data_root()
    if not root.is_dir():
        pytest.fail(f"real data folder {root} is missing: set MPP_REAL_DATA (tests must not skip it)")
    return root


@pytest.fixture(scope="module")
def one_torch_thread():
    """The predictor's small batches run far faster single-threaded on a shared CPU."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
