"""PLY reading and writing (``plyfile`` memory-maps binary data for reading).

Reading parses the header first, on its own, and checks every declared element
count against the bytes (binary) or lines (ascii) the file really holds
*before* anything is allocated: a header that claims 10^12 vertices is refused
at once. ASCII vertex data is parsed with ``numpy.loadtxt`` (2.4 ms against
plyfile's 103 ms on a spacetime face, see BENCHMARK.md); binary data and ascii
files whose vertices carry list properties go through ``plyfile`` (binary
memory-mapped from the file).

Writing: binary little-endian by default. x, y, z are stored as ``float``
(float32) unless that would lose precision: float32 is the PLY type every
reader handles (scanner exports, MeshLab, CloudCompare, Open3D, Blender; our
tests check trimesh and Open3D), it halves the file, and at face scale its
step is below 1.2e-4 mm at 1.34 m from the sensor. When the cloud sits
farther from the origin than 100 times its own size (georeferenced data),
float32 would blur it, so x, y, z become ``double``. Normals are float32,
colours uchar red/green/blue; attributes keep their own dtype (PLY has no
64-bit integers or bool: those are stored in the nearest PLY type and
restored from a ``comment facecloud attribute`` header line; the camera
travels in ``comment facecloud camera``).
"""

from __future__ import annotations

import io
import re
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from facecloud._atomic import atomic_open
from facecloud.cloud import PointCloud
from facecloud.errors import FormatError, InputError
from facecloud.io import _common as c

__all__ = ["read_ply", "write_ply"]

_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}  # fmt: skip
_FORMATS = {"ascii": "", "binary_little_endian": "<", "binary_big_endian": ">"}
_NAME = re.compile(r"^[^\s]+$")
_TYPE_NAMES = {
    "i1": "char", "u1": "uchar", "i2": "short", "u2": "ushort",
    "i4": "int", "u4": "uint", "f4": "float", "f8": "double",
}  # fmt: skip


@dataclass
class _Element:
    name: str
    count: int
    props: list[tuple[str, str]] = field(default_factory=list)  # (name, dtype) scalars
    lists: list[tuple[str, str, str]] = field(
        default_factory=list
    )  # (name, count dtype, item dtype)
    order: list[str] = field(default_factory=list)  # property names in file order

    def min_bytes(self) -> int:
        """Least bytes one instance takes in a binary file (lists at length 0)."""
        return sum(np.dtype(t).itemsize for _, t in self.props) + sum(
            np.dtype(ct).itemsize for _, ct, _ in self.lists
        )


@dataclass
class _Header:
    fmt: str
    elements: list[_Element]
    comments: list[str]
    end: int  # byte offset of the data


def _parse_header(data: bytes, path: Path) -> _Header:
    if not data.startswith(b"ply"):
        raise FormatError("not a PLY file (does not start with 'ply')", path)
    end = -1
    for marker in (b"end_header\r\n", b"end_header\n", b"end_header\r"):
        i = data.find(marker, 0, c.MAX_HEADER_BYTES)
        if i >= 0:
            end = i + len(marker)
            break
    if end < 0:
        raise FormatError("no 'end_header' line: truncated or not a PLY file", path)
    try:
        text = data[:end].decode("ascii")
    except UnicodeDecodeError:
        raise FormatError("PLY header is not ASCII text", path) from None
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    fmt = None
    elements: list[_Element] = []
    comments: list[str] = []
    for lineno, line in enumerate(lines[1:], start=2):
        words = line.split()
        if not words:
            continue
        key = words[0]

        def bad(expected: str, line: str = line, lineno: int = lineno) -> FormatError:
            return FormatError(
                f"PLY header line {lineno} {line.strip()!r}: expected {expected}", path
            )

        if key == "format":
            if len(words) != 3 or words[1] not in _FORMATS:
                raise bad("'format ascii|binary_little_endian|binary_big_endian 1.0'")
            fmt = words[1]
        elif key in ("comment", "obj_info"):
            comments.append(line.strip()[len(key) :].strip())
        elif key == "element":
            if len(words) != 3 or not words[2].isdigit():
                raise bad("'element NAME COUNT' with COUNT a non-negative integer")
            elements.append(_Element(words[1], int(words[2])))
        elif key == "property":
            if not elements:
                raise bad("an 'element' line before the first property")
            el = elements[-1]
            if len(words) == 3 and words[1] in _TYPES:
                el.props.append((words[2], _TYPES[words[1]]))
            elif (
                len(words) == 5 and words[1] == "list" and words[2] in _TYPES and words[3] in _TYPES
            ):
                if np.dtype(_TYPES[words[2]]).kind == "f":
                    raise bad("an integer list length type")
                el.lists.append((words[4], _TYPES[words[2]], _TYPES[words[3]]))
            else:
                raise bad(
                    f"'property TYPE NAME' or 'property list TYPE TYPE NAME', TYPE one of {sorted(set(_TYPES))}"
                )
            if words[-1] in el.order:
                raise bad(f"a new property name, {words[-1]!r} appears twice")
            el.order.append(words[-1])
        elif key == "end_header":
            break
        else:
            raise bad("format, element, property, comment or end_header")
    if fmt is None:
        raise FormatError("PLY header has no 'format' line", path)
    return _Header(fmt, elements, comments, end)


def _check_sizes(header: _Header, data: bytes, file_size: int, path: Path) -> None:
    """Refuse headers that declare more than the file can hold, before allocating anything.

    ``data`` is the whole file for ascii, at least the header for binary.
    """
    body = file_size - header.end
    if header.fmt == "ascii":
        # one element instance per line
        lines = data.count(b"\n", header.end) + (1 if body and data[-1:] != b"\n" else 0)
        need = sum(e.count for e in header.elements)
        if need > lines:
            raise FormatError(
                f"header declares {need} element rows "
                f"({', '.join(f'{e.count} {e.name!r}' for e in header.elements)}) "
                f"but only {lines} lines follow: truncated file or wrong header",
                path,
            )
    else:
        need = sum(e.count * e.min_bytes() for e in header.elements)
        if need > body:
            raise FormatError(
                f"header declares {', '.join(f'{e.count} {e.name!r}' for e in header.elements)}, "
                f"needing at least {need} bytes, but only {body} bytes follow the header: "
                "truncated file or wrong header",
                path,
            )


def _vertex(header: _Header, path: Path) -> _Element:
    for el in header.elements:
        if el.name == "vertex":
            return el
    names = ", ".join(e.name for e in header.elements) or "none"
    raise FormatError(f"no 'vertex' element (has: {names})", path)


def _read_ascii_vertices(
    header: _Header, data: bytes, el: _Element, path: Path
) -> dict[str, NDArray[Any]]:
    skip = 0
    for e in header.elements:
        if e is el:
            break
        skip += e.count
    text = io.StringIO(data[header.end :].decode("ascii", errors="replace"))
    try:
        rows = (
            np.loadtxt(
                text, dtype=np.float64, skiprows=skip, max_rows=el.count, ndmin=2, comments=None
            )
            if el.count  # no vertices: nothing to parse (and no numpy warning about it)
            else np.empty((0, len(el.props)))
        )
    except ValueError as exc:
        raise FormatError(
            f"vertex data is not {len(el.order)} numbers per line: {str(exc).split('; use')[0]}",
            path,
        ) from None
    if rows.shape != (el.count, len(el.props)) and el.count:
        raise FormatError(
            f"header declares {el.count} vertices with {len(el.props)} properties, "
            f"found {rows.shape[0]} rows of {rows.shape[1] if rows.ndim == 2 else 0} values",
            path,
        )
    out = {}
    for j, (name, t) in enumerate(el.props):
        col = rows[:, j] if el.count else np.empty(0)
        dt = np.dtype(t)
        if dt.kind in "ui":
            info = np.iinfo(dt)
            if col.size and (
                col.min() < info.min or col.max() > info.max or (col != np.round(col)).any()
            ):
                raise FormatError(f"vertex property {name!r}: values do not fit its type {t}", path)
        out[name] = col.astype(dt)
    return out


def _read_with_plyfile(path: Path, el: _Element) -> dict[str, NDArray[Any]]:
    import plyfile

    try:
        # from the path, so plyfile can memory-map binary data (from a BytesIO it
        # parses row by row: 13 s instead of 0.1 s for 1M points)
        ply = plyfile.PlyData.read(str(path))
        arr = ply["vertex"].data
    except (plyfile.PlyParseError, ValueError, KeyError, IndexError, TypeError, EOFError) as exc:
        raise FormatError(f"corrupt PLY data: {exc}", path) from None
    out = {}
    for name in el.order:
        col = np.asarray(arr[name])
        if col.dtype == object:  # list property: keep it only when every row has the same length
            try:
                col = np.stack([np.asarray(v) for v in col]) if len(col) else np.empty((0, 0))
            except ValueError:
                warnings.warn(
                    f"{path}: vertex list property {name!r} has rows of different lengths; dropped",
                    stacklevel=4,
                )
                continue
        out[name] = col.astype(col.dtype.newbyteorder("="))
    return out


def read_ply(path: str | Path) -> PointCloud:
    """Read the vertices of a PLY file (point cloud or mesh; faces are ignored).

    Parameters
    ----------
    path : path
        ascii or binary PLY.

    Returns
    -------
    PointCloud
        x, y, z (any numeric type) as ``xyz`` float64, the file's unit and frame; nx/ny/nz (or
        normal_x...) the normals; red/green/blue (uchar / 255, ushort / 65535, or float in
        [0, 1]) the colours; every other vertex property an attribute (``name__0..k`` columns
        merged into one (n, k) attribute; types and the camera restored from
        ``comment facecloud`` lines).

    Raises
    ------
    InputError
        A missing or unreadable file; :class:`FormatError` for a header or body that is not
        valid PLY or that disagrees with the file's size.
    """
    path = Path(path)
    c.check_exists(path)
    size = path.stat().st_size
    try:
        with open(path, "rb") as f:
            data = f.read(c.MAX_HEADER_BYTES)
            header = _parse_header(data, path)
            if (
                header.fmt == "ascii"
            ):  # the text is parsed here; binary data is memory-mapped by plyfile
                data += f.read()
    except OSError as exc:
        raise InputError(f"cannot read: {exc.strerror or exc}", path) from None
    el = _vertex(header, path)
    _check_sizes(header, data, size, path)
    if header.fmt == "ascii" and not el.lists:
        fields = _read_ascii_vertices(header, data, el, path)
    else:
        fields = _read_with_plyfile(path, el)
    specs, camera = c.parse_comments(header.comments, path)
    fields = c.group_components(fields)
    xyz, normals, colors, rest = c.take_fields(fields, path)
    attrs = {k: c.restore_attribute(v, specs.get(k, {})) for k, v in rest.items()}
    return c.build_cloud(path, xyz, normals, colors, attrs, camera)


# -- writing -------------------------------------------------------------------------


def _ply_dtype(value: NDArray[Any], name: str) -> np.dtype[Any]:
    dt = value.dtype
    if dt.kind == "b":
        return np.dtype("u1")
    if dt == np.float16:
        return np.dtype("f4")
    if dt.kind in "iu" and dt.itemsize == 8:
        small = np.dtype("i4" if dt.kind == "i" else "u4")
        info = np.iinfo(small)
        if value.size == 0 or (value.min() >= info.min and value.max() <= info.max):
            return small
        if np.abs(value).max() > 2**53:
            raise InputError(
                f"attribute {name!r}: 64-bit integers beyond 2^53 have no exact PLY type; write .npz or .pcd"
            )
        return np.dtype("f8")
    if dt.kind in "iuf" and dt.itemsize <= 8:
        return dt.newbyteorder("=")
    raise InputError(
        f"attribute {name!r} has dtype {dt}, which PLY cannot store (needs numbers or bool)"
    )


def _header(
    fmt: str, comments: list[str], count: int, columns: list[tuple[str, NDArray[Any]]]
) -> bytes:
    """The PLY header of one ``vertex`` element with scalar ``columns`` (plyfile's layout)."""
    lines = ["ply", f"format {fmt} 1.0", *(f"comment {text}" for text in comments)]
    lines.append(f"element vertex {count}")
    lines += [f"property {_TYPE_NAMES[col.dtype.str[1:]]} {name}" for name, col in columns]
    lines.append("end_header\n")
    return "\n".join(lines).encode("ascii")


def coordinate_dtype(xyz: NDArray[np.float64]) -> np.dtype[Any]:
    """The x/y/z type a file stores ``xyz`` (n, 3) in: float32, unless the cloud's offset from
    the origin exceeds 100x its size (or 1e30), where float32 would lose precision: float64.
    """
    if len(xyz) == 0:
        return np.dtype("f4")
    # column by column: ~9x faster than min(axis=0) on an (n, 3) array, same values
    lo = np.array([xyz[:, i].min() for i in range(xyz.shape[1])])
    hi = np.array([xyz[:, i].max() for i in range(xyz.shape[1])])
    size = float(np.linalg.norm(hi - lo))
    far = float(np.abs(np.concatenate([lo, hi])).max())  # = max |xyz|
    return np.dtype("f8") if far > 100.0 * max(size, 1e-30) or far > 1e30 else np.dtype("f4")


def write_ply(
    cloud: PointCloud,
    path: str | Path,
    binary: bool = True,
    precision: Literal["auto", "float", "double"] = "auto",
) -> None:
    """Write ``cloud`` as a PLY point cloud, atomically.

    Parameters
    ----------
    cloud : PointCloud
    path : path
    binary : bool
        Binary little-endian (default) or ascii.
    precision : {"auto", "float", "double"}
        The x/y/z type; ``"auto"``: :func:`coordinate_dtype`. Normals are float32, colours
        uchar.

    Raises
    ------
    InputError
        An attribute name with whitespace or non-ASCII characters or that clashes with a
        property written, or of a type PLY cannot store (not numbers or bool; 64-bit integers
        beyond 2^53).

    Notes
    -----
    The camera and any dtype PLY lacks are kept in ``comment facecloud ...`` header lines, so
    :func:`read_ply` gives back the same cloud (x/y/z/normals within float32 precision,
    colours within 1/255).
    """
    path = Path(path)
    xyz_t = {"float": np.dtype("f4"), "double": np.dtype("f8")}.get(precision) or coordinate_dtype(
        cloud.xyz
    )
    columns: list[tuple[str, NDArray[Any]]] = [
        (n, cloud.xyz[:, i].astype(xyz_t)) for i, n in enumerate(c.XYZ_NAMES)
    ]
    if cloud.normals is not None:
        columns += [(n, cloud.normals[:, i].astype("f4")) for i, n in enumerate(c.NORMAL_NAMES[0])]
    if cloud.colors is not None:
        rgb = np.round(cloud.colors * 255.0).astype(np.uint8)
        columns += [(n, rgb[:, i]) for i, n in enumerate(c.COLOR_NAMES[0])]
    comments = []
    taken = {n for n, _ in columns}
    for name, value in cloud.attributes.items():
        if not _NAME.match(name):
            raise InputError(
                f"attribute name {name!r} contains whitespace; PLY cannot store it", path
            )
        if not name.isascii():
            raise InputError(f"attribute name {name!r} is not ASCII; PLY cannot store it", path)
        try:
            stored = _ply_dtype(value, name)
        except InputError as exc:
            raise InputError(exc.reason, path) from None
        note = c.attribute_comment(name, value, stored)
        if note:
            comments.append(note)
        for col_name, col in c.split_components(name, value):
            if col_name in taken:
                raise InputError(f"attribute {name!r} clashes with PLY property {col_name!r}", path)
            taken.add(col_name)
            columns.append((col_name, col.astype(stored)))
    if cloud.camera is not None:
        comments.append(c.camera_comment(cloud.camera))
    header = _header("binary_little_endian" if binary else "ascii", comments, len(cloud), columns)
    with atomic_open(path, "wb") as f:
        f.write(header)
        if binary:
            # one packed little-endian record array, one write (the bytes plyfile wrote)
            table = np.empty(
                len(cloud), dtype=[(n, col.dtype.newbyteorder("<")) for n, col in columns]
            )
            for n, col in columns:
                table[n] = col
            f.write(table.view(np.uint8))
        else:
            # plyfile's text writer prints float32 with 18 digits (36 s for 1M
            # points); the shortest exact forms, formatted in chunks, are ~6x faster
            kinds = [
                ("%.9g" if col.dtype.itemsize == 4 else "%.17g") if col.dtype.kind == "f" else "%d"
                for _, col in columns
            ]
            line = " ".join(kinds) + "\n"
            for lo in range(0, len(cloud), 100_000):
                chunk = [col[lo : lo + 100_000].tolist() for _, col in columns]
                f.write("".join([line % row for row in zip(*chunk, strict=True)]).encode("ascii"))
