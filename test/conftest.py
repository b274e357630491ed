"""Shared pytest fixtures: deterministic seeds and the optional real data folder."""

from __future__ import annotations

import os
import random
from pathlib import Path

import numpy as np
import pytest

SHARED_DATA = Path(__file__).resolve().parents[2] / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real third-party data folder ../shared/data; skips the test when it is absent."""
    root = Path(os.environ.get("DBENET_SHARED_DATA", SHARED_DATA))
    if not root.is_dir():
        pytest.skip(f"real test data not found at {root} (set DBENET_SHARED_DATA or place ../shared/data)")
    return root


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread: on a shared 2-core machine two OpenMP threads can be 10-50x slower."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(autouse=True)
def _fixed_seeds() -> None:
    random.seed(0)
    np.random.seed(0)
    try:
        import torch
    except ImportError:
        return
    torch.manual_seed(0)
