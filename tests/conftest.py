"""Shared fixtures. Real data is read from ../shared/data (override: FACECLOUD_DATA).

Where the data is missing, tests that need it skip on a user's machine and
fail in CI (CI=true), so CI can never pass by skipping them.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FACECLOUD_DATA", ROOT.parent / "shared" / "data"))


def need(path: Path) -> Path:
    """``path`` if it exists; otherwise skip (user machine) or fail (CI)."""
    if not path.exists():
        msg = f"real data not found: {path} (set FACECLOUD_DATA)"
        if os.environ.get("CI"):
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture
def data_dir() -> Path:
    return need(DATA)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)
