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


# -- shared test surfaces ------------------------------------------------------------


def cap(
    rng: np.random.Generator,
    bulge: float = 0.0,
    half: float = 30.0,
    step: float = 1.0,
    noise: float = 0.05,
) -> np.ndarray:
    """A face-sized paraboloid cap (mm) on a jittered grid; ``bulge`` adds a local smooth bump (an 'expression')."""
    g = np.arange(-half, half + 1e-9, step)
    u, v = np.meshgrid(g, g)
    xy = np.c_[u.ravel(), v.ravel()] + rng.uniform(-0.2, 0.2, (u.size, 2)) * step
    x, y = xy.T
    nose = 6.0 * np.exp(
        -(x**2 + (y - 14.0) ** 2) / (2 * 4.0**2)
    )  # breaks the symmetry: ICP well posed
    z = 40.0 - x**2 / 60.0 - y**2 / 90.0 + nose
    z += bulge * np.exp(-((xy - [8.0, -10.0]) ** 2).sum(1) / (2 * 6.0**2))
    return np.c_[xy, z] + rng.normal(0, noise, (len(xy), 3))


def moved(xyz: np.ndarray, T: np.ndarray) -> np.ndarray:
    return xyz @ T[:3, :3].T + T[:3, 3]


def dome(rng: np.random.Generator, radius: float = 50.0, half: float = 30.0) -> np.ndarray:
    """A sphere cap (mm, 30 mm around its top) on a 1 mm grid, seen from +z, 0.02 mm noise."""
    g = np.arange(-half, half + 1e-9, 1.0)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    keep = np.hypot(x, y) <= half
    x, y = x[keep], y[keep]
    z = np.sqrt(radius**2 - x**2 - y**2) + rng.normal(0, 0.02, x.size)
    return np.column_stack([x, y, z])


def on_dome(xyz: np.ndarray, radius: float = 50.0) -> np.ndarray:
    """Distance of points to the noise-free sphere of ``dome``."""
    return np.abs(np.linalg.norm(xyz, axis=1) - radius)


def wavy_sheet(rng: np.random.Generator, n_side: int = 60, noise: float = 0.05) -> np.ndarray:
    u, v = np.meshgrid(np.arange(n_side, dtype=float), np.arange(n_side, dtype=float))
    xyz = np.c_[u.ravel(), v.ravel(), 3.0 * np.sin(u.ravel() / 7.0) * np.cos(v.ravel() / 9.0)]
    return xyz + rng.normal(0.0, noise, xyz.shape)


@pytest.fixture(scope="session")
def face_pair():
    from facecloud.config import Config
    from facecloud.pipeline import prepare
    from facecloud.synthetic import scan_pair

    src, tgt, truth = scan_pair("neutral", "smile", head_motion=(4.0, 5.0), rng=3)
    gen = np.random.default_rng(0)
    return prepare(src, Config(), gen)[0], prepare(tgt, Config(), gen)[0], truth


# -- the command line, run as a user runs it ------------------------------------------


def run_cli(*args, timeout: float = 300):
    """``python -m facecloud ARGS`` in a fresh process (Python warnings shown)."""
    import subprocess
    import sys

    env = {**os.environ, "PYTHONWARNINGS": "default"}
    return subprocess.run(
        [sys.executable, "-m", "facecloud", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def one_error_line(res, *fragments: str, code: int = 2) -> str:
    """The run failed with ``code`` and one stderr line, ``facecloud: error: ...``, holding every fragment."""
    assert res.returncode == code, res.stderr
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("facecloud: error: ")
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="session")
def small_pair(tmp_path_factory):
    """A small synthetic pair (64 x 64 range scans, ~1.9k points each) as PLY files."""
    from facecloud.io import write
    from facecloud.synthetic import default_camera, scan_pair

    folder = tmp_path_factory.mktemp("pair")
    cam = default_camera(64, 64, focal=1400.0 * 64 / 200.0)
    src, tgt, _ = scan_pair("neutral", "smile", head_motion=(3.0, 4.0), rng=1, camera=cam)
    write(src, folder / "a.ply")
    write(tgt, folder / "b.ply")
    return folder / "a.ply", folder / "b.ply"
