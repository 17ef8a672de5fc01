"""PCD (Point Cloud Library) reading and writing.

Writing goes through ``pypcd4``. Reading is done here, on numpy and ``lzf``
(pypcd4's own decompressor), because pypcd4's reader cannot be made safe on
untrusted files: for ``binary_compressed`` it allocates ``np.zeros(POINTS)``
and ``lzf.decompress(..., uncompressed_size)`` straight from the header (a
header claiming 10^12 points exhausts memory), it reads exactly ten header
lines, and its ascii path splits on single spaces only (tabs or double spaces
fail) and reads PCL's integer-packed ascii ``rgb`` as a float. Here every
declared size is checked against the file before anything is allocated.

Field mapping: x y z; normal_x normal_y normal_z; ``rgb``/``rgba`` (packed
0x00RRGGBB, float32 bits or uint32) or r g b; everything else (``curvature``,
``intensity``, ...) becomes an attribute, COUNT k fields an (n, k) attribute.
An organised cloud (HEIGHT > 1) gets the ``pixel`` attribute (row, col).
"""

from __future__ import annotations

import io
import struct
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from facecloud._atomic import atomic_open
from facecloud.cloud import PointCloud
from facecloud.errors import FormatError, InputError
from facecloud.io import _common as c

__all__ = ["read_pcd", "write_pcd"]

_KEYS = (
    "VERSION",
    "FIELDS",
    "SIZE",
    "TYPE",
    "COUNT",
    "WIDTH",
    "HEIGHT",
    "VIEWPOINT",
    "POINTS",
    "DATA",
)
_DATA = ("ascii", "binary", "binary_compressed")
# LZF encodes at most 264 bytes in a 3-byte back reference: ratio < 90.
_LZF_MAX_RATIO = 90


def _parse_header(data: bytes, path: Path) -> tuple[dict[str, list[str]], list[str], int]:
    head: dict[str, list[str]] = {}
    comments: list[str] = []
    pos = 0
    limit = min(len(data), c.MAX_HEADER_BYTES)
    while pos < limit:
        nl = data.find(b"\n", pos, limit)
        end = limit if nl < 0 else nl + 1
        try:
            line = data[pos:end].decode("ascii").strip()
        except UnicodeDecodeError:
            raise FormatError("PCD header is not ASCII text (not a PCD file?)", path) from None
        pos = end
        if not line:
            continue
        if line.startswith("#"):
            comments.append(line[1:].strip())
            continue
        words = line.split()
        key = words[0].upper()
        if key not in _KEYS:
            raise FormatError(
                f"PCD header line {line[:60]!r}: unknown key, expected one of {', '.join(_KEYS)}",
                path,
            )
        head[key] = words[1:]
        if key == "DATA":
            return head, comments, pos
    raise FormatError("no 'DATA' line in the PCD header: truncated or not a PCD file", path)


def _ints(head: dict[str, list[str]], key: str, path: Path) -> list[int]:
    try:
        vals = [int(v) for v in head[key]]
    except ValueError:
        raise FormatError(
            f"PCD header {key} {' '.join(head[key])!r}: expected integers", path
        ) from None
    if any(v < 0 for v in vals):
        raise FormatError(f"PCD header {key}: negative value", path)
    return vals


def _layout(head: dict[str, list[str]], path: Path) -> tuple[np.dtype[Any], int, int, int, str]:
    for key in ("FIELDS", "SIZE", "TYPE", "DATA"):
        if key not in head:
            raise FormatError(f"PCD header has no {key} line", path)
    fields = head["FIELDS"]
    sizes = _ints(head, "SIZE", path)
    types = [t.upper() for t in head["TYPE"]]
    counts = _ints(head, "COUNT", path) if "COUNT" in head else [1] * len(fields)
    if not (len(fields) == len(sizes) == len(types) == len(counts)) or not fields:
        raise FormatError(
            f"PCD header: FIELDS ({len(fields)}), SIZE ({len(sizes)}), TYPE ({len(types)}) "
            f"and COUNT ({len(counts)}) must list the same number of entries",
            path,
        )
    descr = []
    seen: set[str] = set()
    for i, (name, size, typ, count) in enumerate(zip(fields, sizes, types, counts, strict=True)):
        ok = (typ == "F" and size in (4, 8)) or (
            typ in "IU" and len(typ) == 1 and size in (1, 2, 4, 8)
        )
        if not ok or count < 1:
            raise FormatError(
                f"PCD field {name!r}: unsupported TYPE {typ} SIZE {size} COUNT {count}", path
            )
        if name == "_" or name in seen:
            name = f"_pad{i}"  # PCL padding fields
        seen.add(name)
        dt = np.dtype(f"<{ {'F': 'f', 'I': 'i', 'U': 'u'}[typ] }{size}")
        descr.append((name, dt, (count,)) if count > 1 else (name, dt))
    dtype = np.dtype(descr)
    width = _ints(head, "WIDTH", path)[0] if head.get("WIDTH") else 0
    height = _ints(head, "HEIGHT", path)[0] if head.get("HEIGHT") else 1
    points = _ints(head, "POINTS", path)[0] if head.get("POINTS") else width * height
    if width and width * height != points:
        raise FormatError(f"PCD header: WIDTH {width} x HEIGHT {height} != POINTS {points}", path)
    data = head["DATA"][0].lower() if head["DATA"] else ""
    if data not in _DATA:
        raise FormatError(f"PCD header DATA {data!r}: expected one of {', '.join(_DATA)}", path)
    return dtype, points, width, height, data


def _read_binary(
    data: bytes, start: int, dtype: np.dtype[Any], points: int, path: Path
) -> NDArray[Any]:
    need = points * dtype.itemsize
    have = len(data) - start
    if need > have:
        raise FormatError(
            f"header declares {points} points of {dtype.itemsize} bytes ({need} bytes) "
            f"but only {have} bytes follow the header: truncated file or wrong header",
            path,
        )
    return np.frombuffer(data, dtype=dtype, count=points, offset=start)


def _read_compressed(
    data: bytes, start: int, dtype: np.dtype[Any], points: int, path: Path
) -> NDArray[Any]:
    import lzf

    if len(data) - start < 8:
        raise FormatError("binary_compressed data is missing its size words: truncated file", path)
    packed, unpacked = struct.unpack_from("<II", data, start)
    have = len(data) - start - 8
    need = points * dtype.itemsize
    if packed > have:
        raise FormatError(
            f"compressed block declares {packed} bytes but only {have} follow: truncated file", path
        )
    if unpacked != need:
        raise FormatError(
            f"header declares {points} points ({need} bytes) but the compressed block "
            f"unpacks to {unpacked} bytes: wrong header or corrupt file",
            path,
        )
    if need > _LZF_MAX_RATIO * packed + 64:
        raise FormatError(
            f"header declares {points} points ({need} bytes) from {packed} compressed bytes, "
            "more than LZF can encode: wrong header or corrupt file",
            path,
        )
    if points == 0:
        return np.empty(0, dtype)
    try:
        raw = lzf.decompress(data[start + 8 : start + 8 + packed], unpacked)
    except ValueError as exc:
        raise FormatError(f"corrupt binary_compressed data: {exc}", path) from None
    if raw is None or len(raw) != unpacked:
        raise FormatError(
            "corrupt binary_compressed data: LZF block does not unpack to its size", path
        )
    # field-major ("structure of arrays") layout
    out = np.empty(points, dtype)
    offset = 0
    for name in dtype.names or ():
        sub = dtype[name]
        nbytes = points * sub.itemsize
        out[name] = np.frombuffer(
            raw,
            dtype=sub.base,
            count=points * max(1, sub.itemsize // sub.base.itemsize),
            offset=offset,
        ).reshape(out[name].shape)
        offset += nbytes
    return out


def _read_ascii(
    data: bytes, start: int, dtype: np.dtype[Any], points: int, path: Path
) -> NDArray[Any]:
    ncols = sum(int(np.prod(dtype[n].shape)) if dtype[n].shape else 1 for n in dtype.names or ())
    body = data[start:]
    lines = body.count(b"\n") + (1 if body and not body.endswith(b"\n") else 0)
    if points > lines:
        raise FormatError(
            f"header declares {points} points but only {lines} lines of data follow: "
            "truncated file or wrong header",
            path,
        )
    try:
        rows = (
            np.loadtxt(
                io.StringIO(body.decode("ascii", errors="replace")),
                dtype=np.float64,
                max_rows=points,
                ndmin=2,
                comments="#",
            )
            if points  # no points: nothing to parse (and no numpy warning about it)
            else np.empty((0, ncols))
        )
    except ValueError as exc:
        raise FormatError(
            f"ascii data is not {ncols} numbers per line: {str(exc).split('; use')[0]}", path
        ) from None
    if points and rows.shape != (points, ncols):
        raise FormatError(
            f"header declares {points} points of {ncols} values, found {rows.shape[0]} rows "
            f"of {rows.shape[1]} values",
            path,
        )
    out = np.empty(points, dtype)
    j = 0
    for name in dtype.names or ():
        sub = dtype[name]
        k = int(np.prod(sub.shape)) if sub.shape else 1
        block = rows[:, j : j + k] if points else np.empty((0, k))
        j += k
        # PCL writes packed colours in ascii as the uint32 integer
        packed_int = (
            block.size
            and (block == np.round(block)).all()
            and 0 <= block.min() <= block.max() < 2**32
        )
        if name.lower() in ("rgb", "rgba") and sub.base.kind == "f" and packed_int:
            out[name] = block.astype(np.uint32).view(np.float32).reshape(out[name].shape)
            continue
        if sub.base.kind in "iu":
            info = np.iinfo(sub.base)
            if block.size and (
                block.min() < info.min or block.max() > info.max or (block != np.round(block)).any()
            ):
                raise FormatError(f"field {name!r}: values do not fit its type {sub.base}", path)
        out[name] = block.reshape(out[name].shape) if sub.shape else block[:, 0]
    return out


def read_pcd(path: str | Path) -> PointCloud:
    """Read a PCD file (ascii, binary or binary_compressed; PCD v0.5-0.7).

    Parameters
    ----------
    path : path

    Returns
    -------
    PointCloud
        x/y/z as float64 (the file's unit and frame), normals, a packed ``rgb``/``rgba`` as
        colours in [0, 1], every other field an attribute; an organised cloud (HEIGHT > 1)
        gets a ``pixel`` attribute (n, 2) int32 row, col, unless it has one.

    Raises
    ------
    InputError
        A missing or unreadable file; :class:`FormatError` for a header or data that is not
        valid PCD.
    """
    path = Path(path)
    data = c.file_bytes(path)
    head, comments, start = _parse_header(data, path)
    dtype, points, width, height, kind = _layout(head, path)
    reader = {"ascii": _read_ascii, "binary": _read_binary, "binary_compressed": _read_compressed}[
        kind
    ]
    table = reader(data, start, dtype, points, path)
    fields: dict[str, NDArray[Any]] = {}
    colors = None
    for name in dtype.names or ():
        if name.startswith("_pad"):
            continue
        col = np.asarray(table[name])
        col = col.astype(col.dtype.newbyteorder("="))
        if name.lower() in ("rgb", "rgba") and col.ndim == 1 and col.dtype.itemsize == 4:
            packed = col.view(np.uint32)
            rgb = np.column_stack([(packed >> 16) & 255, (packed >> 8) & 255, packed & 255]).astype(
                np.uint8
            )
            colors = rgb.astype(np.float64) / 255.0
            continue
        if col.ndim == 2:
            fields.update({f"{name}__{i}": col[:, i] for i in range(col.shape[1])})
        else:
            fields[name] = col
    specs, camera = c.parse_comments(comments, path)
    fields = c.group_components(fields)
    xyz, normals, rgb_colors, rest = c.take_fields(fields, path)
    colors = rgb_colors if colors is None else colors
    attrs = {k: c.restore_attribute(v, specs.get(k, {})) for k, v in rest.items()}
    if height > 1 and "pixel" not in attrs and width * height == points:
        idx = np.arange(points)
        attrs["pixel"] = np.column_stack([idx // width, idx % width]).astype(np.int32)
    return c.build_cloud(path, xyz, normals, colors, attrs, camera)


# -- writing -------------------------------------------------------------------------


def write_pcd(cloud: PointCloud, path: str | Path, binary: bool = True) -> None:
    """Write ``cloud`` as PCD v0.7 through pypcd4, atomically.

    Parameters
    ----------
    cloud : PointCloud
    path : path
    binary : bool
        Binary (default, exact) or ascii (10 decimals).

    Raises
    ------
    InputError
        An attribute name that is not an identifier or clashes with a field, or of a dtype
        PCD cannot store (not numbers or bool).

    Notes
    -----
    x/y/z and normals as float32 (PCL's PointNormal layout; double when float32 would lose
    precision, :func:`facecloud.io.ply.coordinate_dtype`), colours as packed ``rgb`` (float32
    bits in binary, uint32 in ascii, which PCL and Open3D both read), attributes as fields of
    their own dtype (bool as U1, restored from a ``# facecloud`` comment), (n, k) attributes
    as COUNT k.
    """
    from pypcd4 import pypcd4

    from facecloud.io.ply import coordinate_dtype

    path = Path(path)
    xyz_t = coordinate_dtype(cloud.xyz)
    cols: list[tuple[str, NDArray[Any]]] = [
        (n, cloud.xyz[:, i].astype(xyz_t)) for i, n in enumerate(c.XYZ_NAMES)
    ]
    if cloud.normals is not None:
        cols += [
            (n, cloud.normals[:, i].astype(np.float32)) for i, n in enumerate(c.NORMAL_NAMES[1])
        ]
    if cloud.colors is not None:
        rgb = np.round(cloud.colors * 255.0).astype(np.uint32)
        packed = (rgb[:, 0] << 16) | (rgb[:, 1] << 8) | rgb[:, 2]
        cols.append(("rgb", packed.view(np.float32) if binary else packed))
    notes = [".PCD v0.7 - Point Cloud Data file format"]
    taken = {n for n, _ in cols}
    for name, value in cloud.attributes.items():
        if name in taken or not name.isidentifier():
            raise InputError(
                f"attribute name {name!r} cannot be a PCD field (clash or not an identifier)", path
            )
        taken.add(name)
        stored = value
        if value.dtype.kind == "b":
            stored = value.astype(np.uint8)
        elif value.dtype == np.float16:
            stored = value.astype(np.float32)
        elif value.dtype.kind not in "iuf":
            raise InputError(
                f"attribute {name!r} has dtype {value.dtype}, which PCD cannot store", path
            )
        note = c.attribute_comment(name, value, stored.dtype)
        if note:
            notes.append(note)
        cols.append((name, stored.reshape(len(stored), -1) if stored.ndim > 1 else stored))
    if cloud.camera is not None:
        notes.append(c.camera_comment(cloud.camera))
    types = [
        pypcd4.NUMPY_TYPE_TO_PCD_TYPE[np.dtype(v.dtype.base.newbyteorder("="))] for _, v in cols
    ]
    meta = pypcd4.MetaData(
        fields=tuple(n for n, _ in cols),
        size=tuple(s for _, s in types),
        type=tuple(t for t, _ in types),
        count=tuple(1 if v.ndim == 1 else v.shape[1] for _, v in cols),
        points=len(cloud),
        width=len(cloud),
        height=1,
        data=pypcd4.Encoding.BINARY if binary else pypcd4.Encoding.ASCII,
    )
    table = np.empty(len(cloud), dtype=meta.build_dtype())
    for name, value in cols:
        if value.ndim == 1:
            table[name] = value
        else:
            for i in range(value.shape[1]):
                table[f"{name}__{i:04d}"] = value[:, i]
    buf = io.BytesIO()
    pypcd4.PointCloud(meta, table).save(buf, encoding=meta.data)
    with atomic_open(path, "wb") as f:
        f.write("".join(f"# {n}\n" for n in notes).encode("ascii"))
        f.write(buf.getvalue())
