"""Reading and writing cloud files, dispatched on the file extension.

Supported for reading: ``.ply`` ``.pcd`` ``.obj`` ``.xyz`` ``.txt`` ``.npy``
``.npz``, range images (``*_depth.png``, ``.tif``/``.tiff``, a ``.npy`` with
``range_image=True``) and scan descriptors (``.json``/``.toml`` naming a depth
image, its colour image and intrinsics). For writing: ``.ply`` ``.pcd``
``.npz`` ``.xyz``/``.txt``.

Text columns (``.xyz``, ``.txt``) and plain ``.npy`` arrays: 3 columns are
x y z; 6 columns are x y z plus either normals or colours; 9 columns x y z
plus both, in either order. A triple of extra columns is taken as normals when
every row has unit length (within 1e-2, enough for 3-decimal text) or any
value is negative, otherwise as colours (0-255 when any value exceeds 1, else 0-1). ``columns="xyzrgb"``
(or ``xyzn``, ``xyznrgb``, ``xyzrgbn``) overrides the guess.
"""

from __future__ import annotations

import io
import re
import warnings
import zipfile
from pathlib import Path
from tokenize import TokenError
from typing import Any

import numpy as np
from numpy.typing import NDArray

from facecloud._atomic import atomic_open
from facecloud.cloud import Camera, PointCloud
from facecloud.errors import FaceCloudError, FormatError, InputError
from facecloud.io import _common as c

__all__ = ["READ_EXTENSIONS", "WRITE_EXTENSIONS", "read", "write"]

READ_EXTENSIONS = (
    ".ply",
    ".pcd",
    ".obj",
    ".xyz",
    ".txt",
    ".npy",
    ".npz",
    ".png",
    ".tif",
    ".tiff",
    ".json",
    ".toml",
)
WRITE_EXTENSIONS = (".ply", ".pcd", ".npz", ".xyz", ".txt")

_COLUMN_LAYOUTS = {
    "xyz": ("xyz",),
    "xyzn": ("xyz", "n"),
    "xyzrgb": ("xyz", "rgb"),
    "xyznrgb": ("xyz", "n", "rgb"),
    "xyzrgbn": ("xyz", "rgb", "n"),
}
_RANGE_OPTIONS = {"color", "color_path", "intrinsics", "depth_scale", "min_depth", "max_depth"}


def _suffix(path: Path) -> str:
    return path.suffix.lower()


def read(path: str | Path, **options: Any) -> PointCloud:
    """Read a point cloud (or range image, or scan descriptor) from ``path``.

    Parameters
    ----------
    path : path
        The format follows the extension (:data:`READ_EXTENSIONS`, module docstring).
    **options
        ``columns`` (``"xyz"``, ``"xyzn"``, ``"xyzrgb"``, ``"xyznrgb"``, ``"xyzrgbn"``): the
        layout of text/``.npy`` columns instead of the guess; ``range_image=True``: read a
        ``.npy`` depth array; ``color``, ``color_path``, ``intrinsics``, ``depth_scale``,
        ``min_depth``, ``max_depth``: range images only (:func:`facecloud.io.read_range_image`).

    Returns
    -------
    PointCloud
        In the file's unit and frame (a range image: its camera's frame, mm); normals, colours
        (in [0, 1]), attributes and camera when the file holds them.

    Raises
    ------
    InputError
        An unknown extension or option, an option that does not apply, a missing file, or
        anything else that cannot be read, naming the file; :class:`FormatError` for a
        corrupt or lying file (and any parser failure).
    """
    from facecloud.io import rangeimage

    path = Path(path)
    ext = _suffix(path)
    unknown = set(options) - _RANGE_OPTIONS - {"columns", "range_image"}
    if unknown:
        raise InputError(f"unknown read option(s) {sorted(unknown)}", path)
    range_image = options.pop("range_image", False)
    columns = options.pop("columns", None)
    if ext not in READ_EXTENSIONS:
        raise InputError(
            f"unknown extension {path.suffix or '(none)'!r}; supported: {', '.join(READ_EXTENSIONS)}",
            path,
        )
    image = range_image or ext in (".png", ".tif", ".tiff", ".json", ".toml")
    if options and not image:
        raise InputError(f"option(s) {sorted(options)} only apply to range images", path)
    if columns is not None and columns not in _COLUMN_LAYOUTS:
        raise InputError(f"columns={columns!r}: expected one of {', '.join(_COLUMN_LAYOUTS)}", path)
    try:
        if ext in (".json", ".toml") and not range_image:
            return rangeimage.read_scan(path, **options)
        if image:
            return rangeimage.read_range_image(path, **options)
        if ext == ".ply":
            from facecloud.io.ply import read_ply

            return read_ply(path)
        if ext == ".pcd":
            from facecloud.io.pcd import read_pcd

            return read_pcd(path)
        if ext == ".obj":
            return _read_obj(path)
        if ext in (".xyz", ".txt"):
            return _read_text(path, columns)
        if ext == ".npy":
            return _read_npy(path, columns)
        return _read_npz(path)
    except FaceCloudError:
        raise
    except MemoryError:
        raise
    except Exception as exc:  # a parser we did not anticipate failing: still name the file
        raise FormatError(f"cannot parse as {ext[1:].upper()}: {exc}", path) from exc


# -- text columns --------------------------------------------------------------------


def _is_unit(block: NDArray[np.float64]) -> bool:
    return bool(len(block)) and bool(np.all(np.abs(np.linalg.norm(block, axis=1) - 1.0) < 1e-2))


def _columns_cloud(path: Path, table: NDArray[np.float64], columns: str | None) -> PointCloud:
    """x y z [+ normals | + colours | + both] from an (n, 3|6|9) float table."""
    if table.ndim != 2 or table.shape[1] not in (3, 6, 9):
        shape = table.shape if table.ndim != 2 else f"{table.shape[1]} columns"
        raise FormatError(
            f"expected 3 (xyz), 6 (xyz + normals or rgb) or 9 (xyz + normals + rgb) columns, got {shape}",
            path,
        )
    k = table.shape[1] // 3
    if columns is not None:
        layout = _COLUMN_LAYOUTS[columns]
        if len(layout) != k:
            raise FormatError(
                f"columns={columns!r} needs {3 * len(layout)} columns, file has {table.shape[1]}",
                path,
            )
    else:
        blocks = [table[:, 3 * i : 3 * i + 3] for i in range(1, k)]
        kinds = ["n" if _is_unit(b) or (b < 0).any() else "rgb" for b in blocks]
        if k == 3 and kinds[0] == kinds[1]:
            kinds = (
                ["n", "rgb"] if kinds[0] == "n" else ["rgb", "n"]
            )  # both unit-ish: file order n, rgb
        layout = ("xyz", *kinds)
    normals = colors = None
    for i, kind in enumerate(layout[1:], start=1):
        block = table[:, 3 * i : 3 * i + 3]
        if kind == "n":
            normals = block
        else:
            colors = c.colors_to_unit(block, path, f"columns {3 * i + 1}-{3 * i + 3}", warn=False)
    return c.build_cloud(path, table[:, :3], normals, colors)


def _loadtxt(text: str, path: Path) -> NDArray[np.float64]:
    if "," in text or ";" in text:
        text = text.replace(",", " ").replace(";", " ")
    if "//" in text:  # CloudCompare-style comment lines
        text = "\n".join(ln for ln in text.split("\n") if not ln.lstrip().startswith("//"))
    if not re.search(r"^[ \t]*[^#\s]", text, re.MULTILINE):  # blank and comment lines only
        return np.empty((0, 3))  # (numpy would warn "input contained no data")
    try:
        table = np.loadtxt(io.StringIO(text), dtype=np.float64, ndmin=2, comments="#")
    except ValueError as exc:
        reason = str(exc).split("; use")[0]
        raise FormatError(
            f"not a table of numbers with the same count on every line: {reason}", path
        ) from None
    return table


def _read_text(path: Path, columns: str | None) -> PointCloud:
    data = c.file_bytes(path)
    text = data.decode("utf-8", errors="replace")
    # one leading line of column names (``x y z nx ...``) is allowed
    first, _, remainder = text.lstrip().partition("\n")
    if first and not first.startswith(("#", "//")):
        try:
            [float(w) for w in first.replace(",", " ").replace(";", " ").split()]
        except ValueError:
            text = remainder
    table = _loadtxt(text, path)
    if table.size == 0:
        raise FormatError("contains no points", path)
    return _columns_cloud(path, table, columns)


def _read_obj(path: Path) -> PointCloud:
    """Vertices of a Wavefront OBJ: ``v x y z [w]`` or ``v x y z r g b``; faces etc. ignored."""
    data = c.file_bytes(path)
    lines = [ln[2:] for ln in data.split(b"\n") if ln[:2] == b"v " or ln[:2] == b"v\t"]
    if not lines:
        raise FormatError("no vertex ('v x y z') lines", path)
    table = _loadtxt(b"\n".join(lines).decode("utf-8", errors="replace"), path)
    if table.shape[1] in (3, 4):
        return c.build_cloud(path, table[:, :3])
    if table.shape[1] in (6, 7):
        colors = c.colors_to_unit(table[:, 3:6], path, "vertex colours", warn=False)
        return c.build_cloud(path, table[:, :3], colors=colors)
    raise FormatError(
        f"vertex lines have {table.shape[1]} values, expected 3 (x y z), 4 (x y z w) or 6 (x y z r g b)",
        path,
    )


# -- numpy ---------------------------------------------------------------------------


def _read_npy(path: Path, columns: str | None) -> PointCloud:
    c.check_exists(path)
    try:
        # memory-mapped: a header that claims more than the file holds fails here, unallocated
        arr = np.load(path, mmap_mode="r", allow_pickle=False)
    except (ValueError, OSError, EOFError, SyntaxError, TokenError) as exc:
        raise FormatError(
            f"not a readable .npy array (truncated or corrupt?): {exc}", path
        ) from None
    if arr.dtype.names is not None:
        fields = {n: np.array(arr[n]) for n in arr.dtype.names}
        xyz, normals, colors, rest = c.take_fields(c.group_components(fields), path)
        return c.build_cloud(path, xyz, normals, colors, rest)
    if arr.dtype.kind not in "iuf":
        raise FormatError(f"array dtype {arr.dtype}: expected numbers", path)
    if arr.ndim == 2 and arr.shape[1] not in (3, 6, 9):
        raise FormatError(
            f"array of shape {arr.shape}: expected (n, 3), (n, 6) or (n, 9); "
            "for a depth image pass range_image=True",
            path,
        )
    return _columns_cloud(path, np.array(arr, dtype=np.float64), columns)


_CAMERA_KEYS = ("_camera_intrinsics", "_camera_T_cloud_camera")


def _check_npz_members(zf: zipfile.ZipFile, path: Path) -> None:
    """Each member's declared array size must fit its (uncompressed) zip entry."""
    from numpy.lib import format as npformat

    for info in zf.infolist():
        with zf.open(info) as f:
            try:
                version = npformat.read_magic(f)
                reader = (
                    npformat.read_array_header_1_0
                    if version == (1, 0)
                    else npformat.read_array_header_2_0
                )
                shape, _, dtype = reader(f)
            except (ValueError, OSError, EOFError, SyntaxError, TokenError) as exc:
                raise FormatError(
                    f"member {info.filename!r} is not a .npy array: {exc}", path
                ) from None
        need = int(np.prod(shape, dtype=object)) * dtype.itemsize
        if need > info.file_size or (
            info.compress_type != zipfile.ZIP_STORED
            and info.file_size > 1100 * info.compress_size + (1 << 20)
        ):
            raise FormatError(
                f"member {info.filename!r} declares shape {shape} ({need} bytes) but holds "
                f"{info.file_size} bytes: truncated or corrupt",
                path,
            )


def _read_npz(path: Path) -> PointCloud:
    c.check_exists(path)
    try:
        with zipfile.ZipFile(path) as zf:
            _check_npz_members(zf, path)
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except FaceCloudError:
        raise
    except (
        ValueError,
        OSError,
        EOFError,
        SyntaxError,
        TokenError,
        zipfile.BadZipFile,
        KeyError,
    ) as exc:
        raise FormatError(
            f"not a readable .npz archive (truncated or corrupt?): {exc}", path
        ) from None
    if "xyz" not in arrays:
        raise FormatError(
            f"no 'xyz' array (has: {', '.join(arrays) or 'none'}); expected xyz (n, 3)", path
        )
    camera = None
    if all(k in arrays for k in _CAMERA_KEYS):
        v = arrays.pop(_CAMERA_KEYS[0]).astype(np.float64).ravel()
        T = arrays.pop(_CAMERA_KEYS[1])
        try:
            camera = Camera(*(float(x) for x in v[:4]), int(v[4]), int(v[5]), T)
        except (IndexError, TypeError, ValueError, InputError) as exc:
            raise FormatError(f"bad camera arrays: {exc}", path) from None
    xyz = arrays.pop("xyz")
    normals = arrays.pop("normals", None)
    colors = arrays.pop("colors", None)
    if colors is not None:
        colors = c.colors_to_unit(np.asarray(colors), path, "colors")
    for k, v in arrays.items():
        if v.ndim == 0:
            raise FormatError(
                f"array {k!r} is a scalar; per-point attributes need one row per point", path
            )
    return c.build_cloud(path, xyz, normals, colors, arrays, camera)


# -- writing -------------------------------------------------------------------------


def write(cloud: PointCloud, path: str | Path, binary: bool = True) -> None:
    """Write ``cloud`` to ``path``, the format following the extension, atomically.

    Parameters
    ----------
    cloud : PointCloud
        Written as it is (its unit and frame).
    path : path
        ``.ply`` (binary little-endian, or ascii), ``.pcd`` (binary or ascii), ``.npz``
        (uncompressed, exact: float64, every attribute and the camera), ``.xyz``/``.txt``
        (x y z [nx ny nz] [r g b 0-255], text; attributes and camera dropped with a warning).
    binary : bool
        PLY and PCD: binary (default) or ascii.

    Raises
    ------
    InputError
        An extension that cannot be written, or (``.npz``) attribute names starting
        ``_camera``. Every write goes through a temporary file and a rename: a failed
        write leaves no partial file.
    """
    path = Path(path)
    ext = _suffix(path)
    if ext == ".ply":
        from facecloud.io.ply import write_ply

        write_ply(cloud, path, binary=binary)
    elif ext == ".pcd":
        from facecloud.io.pcd import write_pcd

        write_pcd(cloud, path, binary=binary)
    elif ext == ".npz":
        arrays = dict(cloud.to_dict())
        clash = [k for k in arrays if k.startswith("_camera")]
        if clash:
            raise InputError(f"attribute names {clash} are reserved for the camera", path)
        if cloud.camera is not None:
            cam = cloud.camera
            arrays[_CAMERA_KEYS[0]] = np.array(
                [cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height], dtype=np.float64
            )
            arrays[_CAMERA_KEYS[1]] = cam.T_cloud_camera
        with atomic_open(path, "wb") as f:
            np.savez(
                f, **arrays
            )  # uncompressed: float scans barely compress, and it reads 3x faster
    elif ext in (".xyz", ".txt"):
        if cloud.attributes or cloud.camera is not None:
            dropped = [*cloud.attributes, *(["camera"] if cloud.camera is not None else [])]
            warnings.warn(
                f"{path}: text columns cannot hold {', '.join(dropped)}; not written", stacklevel=2
            )
        table = [cloud.xyz]
        if cloud.normals is not None:
            table.append(cloud.normals)
        if cloud.colors is not None:
            table.append(np.round(cloud.colors * 255.0))
        fmt = ["%.9g"] * (3 * (1 + (cloud.normals is not None))) + ["%d"] * (
            3 * (cloud.colors is not None)
        )
        with atomic_open(path, "w") as f:
            np.savetxt(f, np.column_stack(table), fmt=fmt)
    else:
        raise InputError(
            f"cannot write extension {path.suffix or '(none)'!r}; supported: {', '.join(WRITE_EXTENSIONS)}",
            path,
        )
