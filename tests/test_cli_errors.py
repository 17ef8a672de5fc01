"""Bad input: every case raises the project's error naming the file (library) and gives
one stderr line, exit code 2 and no traceback (CLI)."""

from __future__ import annotations

import json
import re
import struct
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from conftest import one_error_line, run_cli
from facecloud.cloud import PointCloud
from facecloud.errors import FaceCloudError
from facecloud.io import read, write

_PLY_HEAD = "ply\nformat {fmt} 1.0\nelement vertex {n}\nproperty float x\nproperty float y\nproperty float z\nend_header\n"
_PCD_HEAD = (
    "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n"
    "WIDTH {n}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS {n}\nDATA {fmt}\n"
)
_XYZ = np.arange(30, dtype=np.float32).reshape(10, 3)


def _ply(fmt: str, n: int, body: bytes) -> bytes:
    return _PLY_HEAD.format(fmt=fmt, n=n).encode() + body


def _pcd(fmt: str, n: int, body: bytes) -> bytes:
    return _PCD_HEAD.format(fmt=fmt, n=n).encode() + body


def _ascii_rows(xyz: np.ndarray) -> bytes:
    return "".join(" ".join(f"{v:g}" for v in row) + "\n" for row in xyz).encode()


def _write(name: str, data: bytes) -> Callable[[Path], Path]:
    def make(tmp: Path) -> Path:
        (tmp / name).write_bytes(data)
        return tmp / name

    return make


def _depth_without_intrinsics(tmp: Path) -> Path:
    iio.imwrite(tmp / "lone_depth.png", np.full((4, 5), 800, np.uint16))
    return tmp / "lone_depth.png"


def _colour_of_other_size(tmp: Path) -> Path:
    iio.imwrite(tmp / "s_depth.png", np.full((4, 5), 800, np.uint16))
    iio.imwrite(tmp / "s_color.png", np.zeros((6, 7, 3), np.uint8))
    (tmp / "s_intrinsics.json").write_text(
        json.dumps({"fx": 5, "fy": 5, "cx": 2, "cy": 1.5, "width": 5, "height": 4})
    )
    return tmp / "s_depth.png"


def _intrinsics_of_other_size(tmp: Path) -> Path:
    iio.imwrite(tmp / "t_depth.png", np.full((4, 5), 800, np.uint16))
    (tmp / "t_intrinsics.json").write_text(
        json.dumps({"fx": 5, "fy": 5, "cx": 2, "cy": 1.5, "width": 50, "height": 40})
    )
    return tmp / "t_depth.png"


def _png_lying_size(tmp: Path) -> Path:
    """A 16-bit depth PNG whose IHDR claims 12000 x 12000 (288 MB), CRC fixed up."""
    import zlib

    iio.imwrite(tmp / "liar_depth.png", np.full((4, 5), 800, np.uint16))
    (tmp / "liar_intrinsics.json").write_text(json.dumps({"fx": 5, "fy": 5, "cx": 2, "cy": 1.5}))
    data = bytearray((tmp / "liar_depth.png").read_bytes())
    assert data[12:16] == b"IHDR"
    data[16:24] = struct.pack(">II", 12000, 12000)
    data[29:33] = struct.pack(">I", zlib.crc32(bytes(data[12:29])))
    (tmp / "liar_depth.png").write_bytes(bytes(data))
    return tmp / "liar_depth.png"


def _npz_wrong_length(tmp: Path) -> Path:
    np.savez(tmp / "w.npz", xyz=np.zeros((10, 3)), curvature=np.zeros(9))
    return tmp / "w.npz"


def _npz_normals_wrong_length(tmp: Path) -> Path:
    np.savez(tmp / "wn.npz", xyz=np.zeros((10, 3)), normals=np.zeros((7, 3)))
    return tmp / "wn.npz"


def _npy_lying_header(tmp: Path) -> Path:
    np.save(tmp / "big.npy", np.zeros((10, 3)))
    data = (tmp / "big.npy").read_bytes().replace(b"(10, 3)", b"(10000000000000, 3)")
    (tmp / "big.npy").write_bytes(data)
    return tmp / "big.npy"


def _npz_lying_member(tmp: Path) -> Path:
    import zipfile

    np.save(tmp / "m.npy", np.zeros((10, 3)))
    member = (tmp / "m.npy").read_bytes().replace(b"(10, 3)", b"(10000000000000, 3)")
    with zipfile.ZipFile(tmp / "lie.npz", "w") as zf:
        zf.writestr("xyz.npy", member)
    return tmp / "lie.npz"


_ONE = _XYZ.tobytes()
CASES: dict[str, tuple[Callable[[Path], Path], str]] = {
    "empty ply": (_write("empty.ply", b""), "empty"),
    "empty pcd": (_write("empty.pcd", b""), "empty"),
    "empty xyz": (_write("empty.xyz", b""), "empty"),
    "missing file": (lambda tmp: tmp / "nowhere.ply", "no such file"),
    "unknown extension": (_write("scan.abc", b"1 2 3\n"), "supported: .ply"),
    "truncated binary ply": (
        _write("trunc.ply", _ply("binary_little_endian", 10, _ONE[:70])),
        "truncated",
    ),
    "truncated ascii ply": (
        _write("trunc_a.ply", _ply("ascii", 10, _ascii_rows(_XYZ[:6]))),
        "truncated",
    ),
    "ply without end_header": (
        _write("nohead.ply", b"ply\nformat ascii 1.0\nelement vertex 3\n"),
        "end_header",
    ),
    "ply bad property type": (
        _write(
            "badtype.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty quad x\nend_header\n0\n",
        ),
        "property",
    ),
    "ply not numbers": (_write("words.ply", _ply("ascii", 2, b"a b c\nd e f\n")), "numbers"),
    "ply without xyz": (
        _write(
            "noxyz.ply",
            b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float q\nend_header\n1\n",
        ),
        "x/y/z",
    ),
    "ply 10^12 vertices binary": (
        _write("huge.ply", _ply("binary_little_endian", 10**12, _ONE)),
        "declares",
    ),
    "ply 10^12 vertices ascii": (
        _write("huge_a.ply", _ply("ascii", 10**12, _ascii_rows(_XYZ))),
        "declares",
    ),
    "ply random bytes": (_write("noise.ply", b"ply\n" + bytes(range(256)) * 4), "PLY"),
    "not a ply": (_write("text.ply", b"hello world\n"), "not a PLY"),
    "ply short row": (_write("short.ply", _ply("ascii", 2, b"0 0 0\n1 1\n")), "numbers"),
    "truncated binary pcd": (_write("trunc.pcd", _pcd("binary", 10, _ONE[:50])), "truncated"),
    "truncated ascii pcd": (
        _write("trunc_a.pcd", _pcd("ascii", 10, _ascii_rows(_XYZ[:3]))),
        "truncated",
    ),
    "pcd 10^12 points binary": (_write("huge.pcd", _pcd("binary", 10**12, _ONE)), "declares"),
    "pcd 10^12 points compressed": (
        _write(
            "huge_c.pcd",
            _pcd(
                "binary_compressed",
                10**12,
                struct.pack("<II", 20, 12 * 10**12 % 2**32) + b"\0" * 20,
            ),
        ),
        "declares",
    ),
    "pcd corrupt compressed": (
        _write(
            "bad_c.pcd", _pcd("binary_compressed", 10, struct.pack("<II", 20, 120) + b"\xff" * 20)
        ),
        "corrupt",
    ),
    "pcd bad header": (
        _write("bad.pcd", b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4\nTYPE F F F\nDATA ascii\n"),
        "SIZE",
    ),
    "pcd no data line": (_write("nodata.pcd", b"VERSION 0.7\nFIELDS x y z\n"), "DATA"),
    "all NaN": (_write("nan.xyz", b"nan nan nan\ninf 0 0\n"), "NaN"),
    "npz attribute wrong length": (_npz_wrong_length, "curvature"),
    "npz normals wrong length": (_npz_normals_wrong_length, "normals"),
    "npz not a zip": (_write("junk.npz", b"PK\x03\x04 not really"), "npz"),
    "npy lying header": (_npy_lying_header, "npy"),
    "npz lying member": (_npz_lying_member, "declares"),
    "depth without intrinsics": (_depth_without_intrinsics, "intrinsics"),
    "colour of another size": (_colour_of_other_size, "7x6.*5x4"),
    "intrinsics of another size": (_intrinsics_of_other_size, "5x4.*50x40"),
    "png lying size": (_png_lying_size, "declares shape"),
    "corrupt png": (_write("broken_depth.png", b"\x89PNG\r\n\x1a\n garbage"), "depth image"),
    "obj without vertices": (_write("novert.obj", b"# nothing\nf 1 2 3\n"), "vertex"),
    "xyz wrong columns": (_write("cols.xyz", b"1 2 3 4 5\n"), "columns"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_library_raises_project_error_naming_the_file(tmp_path: Path, case: str) -> None:
    make, fragment = CASES[case]
    path = make(tmp_path)
    tracemalloc.start()
    try:
        with pytest.raises(FaceCloudError, match=fragment) as info:
            read(path)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert path.name in str(info.value)
    assert peak < 64 * 2**20, (
        f"reading {path.name} allocated {peak / 2**20:.0f} MiB"
    )  # bounded memory


# The CLI runs a fresh interpreter per file; a representative subset keeps this quick.
CLI_CASES = [
    "empty ply",
    "missing file",
    "unknown extension",
    "truncated binary ply",
    "ply 10^12 vertices binary",
    "pcd 10^12 points compressed",
    "truncated ascii pcd",
    "all NaN",
    "npz attribute wrong length",
    "npy lying header",
    "depth without intrinsics",
    "colour of another size",
    "corrupt png",
    "png lying size",
]


@pytest.mark.parametrize("case", CLI_CASES)
def test_cli_one_line_exit_2(tmp_path: Path, case: str) -> None:
    make, fragment = CASES[case]
    path = make(tmp_path)
    res = run_cli("info", path, timeout=120)
    line = one_error_line(res, path.name)
    assert re.search(fragment, line), line
    assert res.stdout == ""


def test_cli_nan_points_warn_but_succeed(tmp_path: Path) -> None:
    p = tmp_path / "somenan.xyz"
    p.write_text("1 2 3\nnan 0 0\n4 5 6\n")
    res = run_cli("info", p)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["points"] == 2
    assert "dropped 1 of 3" in res.stderr


def test_cli_info_good_file(tmp_path: Path, rng) -> None:
    write(PointCloud(xyz=rng.random((30, 3))), tmp_path / "ok.ply")
    res = run_cli("info", tmp_path / "ok.ply")
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["points"] == 30


def test_nothing_half_written_on_failed_write(tmp_path: Path, rng) -> None:
    """A write that fails midway leaves neither a partial file nor a temp file."""
    good = PointCloud(xyz=rng.random((10, 3)))
    write(good, tmp_path / "keep.ply")
    before = (tmp_path / "keep.ply").read_bytes()
    bad = PointCloud(xyz=rng.random((10, 3)), attributes={"obj": np.array([object()] * 10)})
    for name in ("keep.ply", "new.pcd"):
        with pytest.raises((FaceCloudError, ValueError, TypeError)):
            write(bad, tmp_path / name)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["keep.ply"]
    assert (tmp_path / "keep.ply").read_bytes() == before


def test_cli_convert_range_image_to_ply(tmp_path: Path) -> None:
    from conftest import DATA, need

    depth = need(DATA / "rap3df" / "subject_1NDPQ4Y" / "front_depth.png")
    res = run_cli("convert", depth, tmp_path / "front.ply")
    assert res.returncode == 0, res.stderr
    back = read(tmp_path / "front.ply")
    ref = read(depth)
    np.testing.assert_allclose(back.xyz, ref.xyz, rtol=1e-6)
    np.testing.assert_array_equal(back.attributes["pixel"], ref.attributes["pixel"])
    assert (back.camera.fx, back.camera.width, back.camera.height) == (ref.camera.fx, 119, 149)
    # a bad input writes nothing
    res = run_cli("convert", tmp_path / "missing.ply", tmp_path / "out.pcd")
    assert res.returncode == 2 and not (tmp_path / "out.pcd").exists()


@pytest.mark.parametrize(
    ("options", "fragment"),
    [
        (["--at", "0,x"], r"--at must be comma-separated numbers"),
        (["--frames", "1"], r"--frames must be at least 2"),
        (["--frames", "3", "--at", "0.5"], r"exactly one of --frames N or --at"),
    ],
)
def test_cli_morph_frame_options_exit_2(tmp_path: Path, options: list[str], fragment: str) -> None:
    a = tmp_path / "a.xyz"
    a.write_text("".join(f"{x} {y} 0\n" for x in range(5) for y in range(5)))
    res = run_cli("morph", a, a, "--out", tmp_path / "out", *options)
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and re.search(fragment, lines[0]), res.stderr
    assert not (tmp_path / "out").exists()
