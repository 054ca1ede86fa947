"""Shared fixtures: the real data in ../shared/data, read in place.

In CI (``CI`` set) a missing data folder is a failure; elsewhere tests that need it skip with the reason.
``HGPLVM_SHARED_DATA`` overrides the location.
"""

from __future__ import annotations

import os
from pathlib import Path

# One intra-op thread: torch's OpenMP pool with 2 threads on a busy 2-core machine ran the CMU training
# 30x slower than one thread (431 s against 14 s, measured 2026-12-13). Subprocesses (examples) inherit it.
os.environ.setdefault("OMP_NUM_THREADS", "1")

import pytest
import torch

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))


@pytest.fixture(autouse=True)
def _pinned_torch_threads():
    """Every test starts at the pinned thread count, whatever an earlier test (a CLI's ``--threads``) set."""
    torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
    yield

ROOT = Path(__file__).resolve().parents[1]


def shared_data_dir() -> Path:
    env = os.environ.get("HGPLVM_SHARED_DATA")
    return Path(env) if env else ROOT.parent / "shared" / "data"


def require_data(*parts: str) -> Path:
    """Path to ``shared/data/<parts>``; fail in CI, skip elsewhere, when it is missing."""
    path = shared_data_dir().joinpath(*parts)
    if not path.exists():
        msg = f"real data not found at {path} (set HGPLVM_SHARED_DATA or place ../shared/data)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def shared_data() -> Path:
    return require_data()
