"""Shared fixtures: the real data in ../shared/data, read in place.

In CI (``CI`` set) a missing data folder is a failure; elsewhere tests that need it skip with the reason.
``HGPLVM_SHARED_DATA`` overrides the location.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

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
