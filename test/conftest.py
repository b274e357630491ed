"""Shared pytest fixtures: deterministic seeds and the optional real data folder."""

from __future__ import annotations

import random
from pathlib import Path

import numpy as np
import pytest

from dbenet_core.datasets.paths import shared_data_folder


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real third-party data folder (DBENET_SHARED_DATA, default ../shared/data); skips the test when it is absent."""
    root = shared_data_folder()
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
