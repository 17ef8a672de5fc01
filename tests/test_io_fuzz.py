"""Property test of the readers: any bytes -> a clean PointCloud or a FaceCloudError.

Random bytes and mutations of valid files (truncation, flipped bytes, changed
header counts) must never leak a numpy/plyfile/zip exception, a MemoryError
or a hang.
"""

from __future__ import annotations

import io
import re
import tempfile
import warnings
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from facecloud.cloud import PointCloud
from facecloud.errors import FaceCloudError
from facecloud.io import read, write


def _seeds() -> dict[str, bytes]:
    rng = np.random.default_rng(7)
    n = 40
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    cloud = PointCloud(
        xyz=rng.normal(size=(n, 3)) * 10,
        normals=normals,
        colors=rng.random((n, 3)),
        attributes={
            "pixel": rng.integers(0, 9, (n, 2)).astype(np.int32),
            "curvature": rng.random(n),
        },
    )
    out: dict[str, bytes] = {}
    with tempfile.TemporaryDirectory() as d:
        for name, binary in [("b.ply", True), ("a.ply", False), ("b.pcd", True), ("a.pcd", False),
                             ("c.npz", True), ("c.xyz", True)]:  # fmt: skip
            plain = cloud.replace(attributes={}) if name.endswith(".xyz") else cloud
            write(plain, Path(d) / name, binary=binary)
            out[name] = (Path(d) / name).read_bytes()
    from pypcd4 import pypcd4

    buf = io.BytesIO()
    pypcd4.PointCloud.from_xyz_points(cloud.xyz.astype(np.float32)).save(
        buf, encoding=pypcd4.Encoding.BINARY_COMPRESSED
    )
    out["z.pcd"] = buf.getvalue()
    buf = io.BytesIO()
    np.save(buf, cloud.xyz)
    out["c.npy"] = buf.getvalue()
    out["m.obj"] = b"".join(b"v %g %g %g\n" % tuple(p) for p in cloud.xyz) + b"f 1 2 3\n"
    return out


SEEDS = _seeds()
EXTS = [".ply", ".pcd", ".xyz", ".txt", ".obj", ".npy", ".npz", ".png", ".tif", ".json", ".toml"]
_COUNT = re.compile(rb"(element vertex |POINTS |WIDTH )(\d+)")


@pytest.fixture(scope="module")
def workdir() -> Iterator[Path]:
    with tempfile.TemporaryDirectory() as d:
        yield Path(d)


def _check(workdir: Path, name: str, data: bytes) -> None:
    path = workdir / name
    path.write_bytes(data)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cloud = read(path)
    except FaceCloudError as exc:
        assert path.name in str(exc)
        return
    assert isinstance(cloud, PointCloud)
    assert len(cloud) > 0
    assert np.isfinite(cloud.xyz).all()
    if cloud.colors is not None:
        assert cloud.colors.min() >= 0 and cloud.colors.max() <= 1


FUZZ = settings(
    max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)


@FUZZ
@given(ext=st.sampled_from(EXTS), data=st.binary(max_size=2048))
def test_random_bytes(workdir: Path, ext: str, data: bytes) -> None:
    _check(workdir, "rand" + ext, data)


@FUZZ
@given(
    seed=st.sampled_from(sorted(SEEDS)),
    cut=st.floats(0.0, 1.0),
    flips=st.lists(
        st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 255)), max_size=6
    ),
)
def test_truncated_and_flipped(
    workdir: Path, seed: str, cut: float, flips: list[tuple[float, int]]
) -> None:
    data = bytearray(SEEDS[seed])
    for where, value in flips:
        data[int(where * len(data))] = value
    data = data[: max(1, int(cut * len(data)))] if cut < 1.0 else data
    _check(workdir, "mut_" + seed, bytes(data))


@FUZZ
@given(
    seed=st.sampled_from(["b.ply", "a.ply", "b.pcd", "a.pcd", "z.pcd"]),
    count=st.one_of(st.integers(0, 100), st.integers(0, 10**13)),
)
def test_changed_header_counts(workdir: Path, seed: str, count: int) -> None:
    data = _COUNT.sub(lambda m: m.group(1) + str(count).encode(), SEEDS[seed])
    _check(workdir, "cnt_" + seed, data)


def test_seeds_are_valid(workdir: Path) -> None:
    """The unmutated seeds read back with all their points (so the mutations start from valid files)."""
    for name, data in SEEDS.items():
        (workdir / name).write_bytes(data)
        assert len(read(workdir / name)) == 40, name
