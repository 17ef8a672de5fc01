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


# -- range images: depth + intrinsics ------------------------------------------------------


def _depth_seed() -> tuple[bytes, dict]:
    """A 9 x 12 16-bit depth PNG of a face-distance surface (mm, holes) and its intrinsics."""
    import imageio.v3 as iio

    rng = np.random.default_rng(3)
    depth = rng.integers(800, 1200, (9, 12)).astype(np.uint16)
    depth[rng.random((9, 12)) < 0.2] = 0
    buf = io.BytesIO()
    iio.imwrite(buf, depth, extension=".png")
    spec = {"fx": 20.0, "fy": 21.0, "cx": 5.5, "cy": 4.0, "width": 12, "height": 9,
            "depth_unit_m": 0.001}  # fmt: skip
    return buf.getvalue(), spec


DEPTH_PNG, INTRINSICS = _depth_seed()


def _check_scan(workdir: Path, depth: bytes, intrinsics: bytes, ext: str = ".png") -> None:
    """Reading the pair gives a clean cloud or an error naming one of its two files."""
    import json

    d = workdir / f"scan_depth{ext}"
    j = workdir / "scan_intrinsics.json"
    d.write_bytes(depth)
    j.write_bytes(intrinsics)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cloud = read(d)
    except FaceCloudError as exc:
        assert d.name in str(exc) or j.name in str(exc), str(exc)
        return
    assert isinstance(cloud, PointCloud) and len(cloud) > 0
    assert np.isfinite(cloud.xyz).all()
    assert cloud.camera is not None and "pixel" in cloud.attributes
    spec = json.loads(intrinsics)
    assert (cloud.camera.width, cloud.camera.height) == (
        int(spec.get("width", 12)),
        int(spec.get("height", 9)),
    )


def test_depth_seed_is_valid(workdir: Path) -> None:
    import json

    _check_scan(workdir, DEPTH_PNG, json.dumps(INTRINSICS).encode())
    assert len(read(workdir / "scan_depth.png")) > 50


@FUZZ
@given(
    cut=st.floats(0.0, 1.0),
    flips=st.lists(
        st.tuples(st.floats(0.0, 1.0, exclude_max=True), st.integers(0, 255)), max_size=6
    ),
)
def test_depth_image_truncated_and_flipped(
    workdir: Path, cut: float, flips: list[tuple[float, int]]
) -> None:
    import json

    data = bytearray(DEPTH_PNG)
    for where, value in flips:
        data[int(where * len(data))] = value
    data = data[: max(1, int(cut * len(data)))] if cut < 1.0 else data
    _check_scan(workdir, bytes(data), json.dumps(INTRINSICS).encode())


_JSON_VALUES = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(-(10**12), 10**12),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8),
    st.lists(st.integers(-5, 5), max_size=4),
)


@FUZZ
@given(
    changes=st.dictionaries(
        st.sampled_from(["fx", "fy", "cx", "cy", "width", "height", "depth_unit_m", "K"]),
        _JSON_VALUES,
        max_size=4,
    ),
    drop=st.lists(st.sampled_from(["fx", "fy", "cx", "cy", "width", "height"]), max_size=2),
)
def test_intrinsics_with_any_values(workdir: Path, changes: dict, drop: list[str]) -> None:
    import json

    spec = {**INTRINSICS, **changes}
    for key in drop:
        spec.pop(key, None)
    _check_scan(workdir, DEPTH_PNG, json.dumps(spec).encode())


@FUZZ
@given(data=st.binary(max_size=512))
def test_intrinsics_random_bytes(workdir: Path, data: bytes) -> None:
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        text = None
    if text is not None and text.strip().startswith("{"):
        return  # a JSON object: covered by test_intrinsics_with_any_values
    d = workdir / "scan_depth.png"
    j = workdir / "scan_intrinsics.json"
    d.write_bytes(DEPTH_PNG)
    j.write_bytes(data)
    with pytest.raises(FaceCloudError) as info:
        read(d)
    assert j.name in str(info.value) or d.name in str(info.value)
