"""Helpers shared by the readers: field mapping, NaN filtering, metadata comments.

Every reader ends in :func:`build_cloud`, so that the same rules hold for every
format: non-finite coordinates are dropped with a warning, colours are brought
to [0, 1], and any inconsistency becomes an :class:`~facecloud.errors.InputError`
naming the file.
"""

from __future__ import annotations

import errno
import os
import re
import warnings
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import Camera, PointCloud
from facecloud.errors import FormatError, InputError

# Per-point properties that carry the cloud's own fields, in the spellings in use.
XYZ_NAMES = ("x", "y", "z")
NORMAL_NAMES = (("nx", "ny", "nz"), ("normal_x", "normal_y", "normal_z"))
COLOR_NAMES = (
    ("red", "green", "blue"),
    ("r", "g", "b"),
    ("diffuse_red", "diffuse_green", "diffuse_blue"),
)

# An (n, k) attribute is stored as k scalar properties ``name__0 .. name__{k-1}``
# (PLY) or as one field with COUNT k (PCD; pypcd4 names its columns ``name__0000``).
_COMPONENT = re.compile(r"^(?P<base>.+)__(?P<index>\d+)$")

# Metadata that a format cannot express natively travels in header comments.
META_PREFIX = "facecloud"

# Extra headroom when comparing declared sizes with what a file can hold.
MAX_HEADER_BYTES = 1 << 20


def dangling(path: Path) -> str:
    """What a symbolic link ``path`` that leads to nothing is, for messages: ``"a symbolic link
    loop"`` or ``"a symbolic link to a missing <target>"``.
    """
    try:
        os.stat(path)
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            return "a symbolic link loop"
    return f"a symbolic link to a missing {os.readlink(path)}"


def _no_file(path: Path) -> str:
    return f"is {dangling(path)}" if path.is_symlink() else "no such file"


def file_bytes(path: Path) -> bytes:
    """The whole file.

    Parameters
    ----------
    path : Path

    Returns
    -------
    bytes
        Not empty.

    Raises
    ------
    InputError
        Missing, a directory, unreadable, a symbolic link that leads nowhere;
        :class:`FormatError` when empty.
    """
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise InputError(_no_file(path), path) from None
    except IsADirectoryError:
        raise InputError("is a directory, expected a point cloud file", path) from None
    except OSError as exc:
        if exc.errno == errno.ELOOP:
            raise InputError(_no_file(path), path) from None
        raise InputError(f"cannot read: {exc.strerror or exc}", path) from None
    if not data:
        raise FormatError("file is empty", path)
    return data


def check_exists(path: Path) -> None:
    """Refuse ``path`` (Path) unless it is an existing, non-empty file: :class:`InputError`
    (missing, a directory) or :class:`FormatError` (empty).
    """
    if not path.exists():
        raise InputError(_no_file(path), path)
    if path.is_dir():
        raise InputError("is a directory, expected a file", path)
    if path.stat().st_size == 0:
        raise FormatError("file is empty", path)


def group_components(fields: Mapping[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
    """Merge scalar fields ``a__0, a__1, ...`` into one array ``a``.

    Parameters
    ----------
    fields : mapping of str -> (n,) array
        A file's per-point columns, in file order.

    Returns
    -------
    dict of str -> array
        Each complete ``0..k-1`` run of one dtype (and no field ``a`` of its own) as an
        (n, k) array at the place of its first column; every other field as it was.
    """
    groups: dict[str, dict[int, str]] = {}
    for name in fields:
        m = _COMPONENT.match(name)
        if m:
            groups.setdefault(m["base"], {})[int(m["index"])] = name
    merged: dict[str, NDArray[Any]] = {}
    owner: dict[str, str] = {}
    for base, parts in groups.items():
        names = [parts.get(i) for i in range(len(parts))]
        if None in names or base in fields:
            continue  # not a clean 0..k-1 run: keep the columns as they are
        cols = [fields[n] for n in names if n is not None]
        if len({c.dtype for c in cols}) != 1:
            continue
        merged[base] = np.column_stack(cols)
        owner.update(dict.fromkeys((n for n in names if n is not None), base))
    out: dict[str, NDArray[Any]] = {}
    for name, value in fields.items():  # keep the file's order of first appearance
        if name in owner:
            out.setdefault(owner[name], merged[owner[name]])
        else:
            out[name] = value
    return out


def split_components(name: str, value: NDArray[Any]) -> list[tuple[str, NDArray[Any]]]:
    """Inverse of :func:`group_components`.

    Parameters
    ----------
    name : str
    value : (n,) or (n, k, ...) array

    Returns
    -------
    list of (str, (n,) array)
        ``[(name, value)]`` for (n,); else one column ``name__i`` per flattened component.
    """
    if value.ndim == 1:
        return [(name, value)]
    flat = value.reshape(len(value), -1)
    return [(f"{name}__{i}", flat[:, i]) for i in range(flat.shape[1])]


# -- metadata comments -------------------------------------------------------------
#
# ``facecloud attribute NAME dtype=int64 shape=3,3``: restores a dtype or shape the
# format cannot hold (bool, 64-bit ints in PLY, float16, > 2-d attributes).
# ``facecloud camera fx fy cx cy width height t00 ... t33``: the sensor.


def attribute_comment(name: str, value: NDArray[Any], stored_dtype: np.dtype[Any]) -> str | None:
    """The ``facecloud attribute NAME dtype=... shape=...`` comment that restores ``value``'s
    dtype (when the file stores it as ``stored_dtype``) and per-point shape (beyond (n, k)) on
    reading; None when neither is needed.
    """
    parts = []
    if value.dtype != stored_dtype:
        parts.append(f"dtype={value.dtype.str}")
    if value.ndim > 2:
        parts.append("shape=" + ",".join(str(s) for s in value.shape[1:]))
    return f"{META_PREFIX} attribute {name} {' '.join(parts)}" if parts else None


def camera_comment(camera: Camera) -> str:
    """The ``facecloud camera fx fy cx cy width height t00 ... t33`` comment of ``camera``
    (``T_cloud_camera`` row-major, exact float reprs).
    """
    T = " ".join(repr(float(v)) for v in camera.T_cloud_camera.ravel())
    return (
        f"{META_PREFIX} camera {camera.fx!r} {camera.fy!r} {camera.cx!r} {camera.cy!r} "
        f"{camera.width} {camera.height} {T}"
    )


def parse_comments(
    comments: Iterable[str], path: Path
) -> tuple[dict[str, dict[str, Any]], Camera | None]:
    """Read facecloud's metadata comments; any other comment is ignored.

    Parameters
    ----------
    comments : iterable of str
        The file's comment lines, without the comment marker.
    path : Path
        For messages.

    Returns
    -------
    specs : dict of str -> dict
        Per attribute name its ``dtype`` and/or ``shape`` to restore (:func:`restore_attribute`).
    camera : Camera or None

    Raises
    ------
    FormatError
        A facecloud comment that cannot be parsed (or a camera that cannot be).
    """
    attrs: dict[str, dict[str, Any]] = {}
    camera = None
    for line in comments:
        words = line.split()
        if len(words) < 3 or words[0] != META_PREFIX:
            continue
        try:
            if words[1] == "attribute":
                spec: dict[str, Any] = {}
                for w in words[3:]:
                    key, _, val = w.partition("=")
                    if key == "dtype":
                        spec["dtype"] = np.dtype(val)
                    elif key == "shape":
                        spec["shape"] = tuple(int(s) for s in val.split(","))
                attrs[words[2]] = spec
            elif words[1] == "camera" and len(words) == 2 + 6 + 16:
                v = [float(w) for w in words[2:]]
                camera = Camera(
                    v[0], v[1], v[2], v[3], int(v[4]), int(v[5]), np.array(v[6:]).reshape(4, 4)
                )
        except (TypeError, ValueError, InputError) as exc:
            raise FormatError(f"bad facecloud metadata comment {line!r}: {exc}", path) from None
    return attrs, camera


def restore_attribute(value: NDArray[Any], spec: Mapping[str, Any]) -> NDArray[Any]:
    """``value`` (n, ...) cast to ``spec["dtype"]`` and reshaped to ``(n, *spec["shape"])``, each
    when given (a spec of :func:`parse_comments`).
    """
    if "dtype" in spec:
        value = value.astype(spec["dtype"])
    if "shape" in spec:
        value = value.reshape(len(value), *spec["shape"])
    return value


# -- building the cloud --------------------------------------------------------------


def colors_to_unit(
    values: NDArray[Any], path: Path, field: str, warn: bool = True
) -> NDArray[np.float64]:
    """Colours of any dtype to [0, 1].

    Parameters
    ----------
    values : (n, 3) array
        Integers are divided by their type's maximum (255 for uchar, 65535 for ushort); bool
        as 0/1; floats already in [0, 1] stay; floats up to 255 are taken as 8-bit values.
    path : Path
    field : str
        For messages.
    warn : bool
        Warn when floats are read as 8-bit (off for text formats, where 0-255 is the
        documented convention).

    Returns
    -------
    (n, 3) float64
        In [0, 1].

    Raises
    ------
    FormatError
        Negative integers, NaN or Inf, or floats outside [0, 255].
    """
    if values.dtype.kind in "ui":
        top = 255.0 if values.dtype.itemsize == 1 else float(np.iinfo(values.dtype).max)
        if values.dtype.kind == "i" and values.size and values.min() < 0:
            raise FormatError(f"{field}: negative colour values", path)
        return values.astype(np.float64) / top
    if values.dtype.kind == "b":
        return values.astype(np.float64)
    out = np.asarray(values, dtype=np.float64)
    if out.size == 0:
        return out
    if not np.isfinite(out).all():
        raise FormatError(f"{field}: colours contain NaN or Inf", path)
    lo, hi = float(out.min()), float(out.max())
    if lo < 0.0 or hi > 255.0:
        raise FormatError(
            f"{field}: colours must be in [0, 1] or [0, 255], got [{lo:g}, {hi:g}]", path
        )
    if hi > 1.0:
        if warn:
            warnings.warn(
                f"{path}: {field}: float colours up to {hi:g}, read as 0-255", stacklevel=3
            )
        out = out / 255.0
    return out


def take_fields(
    fields: dict[str, NDArray[Any]], path: Path
) -> tuple[NDArray[Any], NDArray[Any] | None, NDArray[Any] | None, dict[str, NDArray[Any]]]:
    """Split named per-point columns into positions, normals, colours and the rest.

    Parameters
    ----------
    fields : dict of str -> (n,) or (n, k) array
    path : Path
        For messages.

    Returns
    -------
    xyz : (n, 3) array
        From ``x``, ``y``, ``z``.
    normals : (n, 3) array or None
        ``nx/ny/nz`` or ``normal_x/y/z``.
    colors : (n, 3) float64 or None
        :func:`colors_to_unit` of the first colour triple present.
    rest : dict of str -> array
        The other fields (attributes).

    Raises
    ------
    FormatError
        No x, y or z; colour channels of different types.
    """
    missing = [n for n in XYZ_NAMES if n not in fields]
    if missing:
        raise FormatError(
            f"no {'/'.join(missing)} field (has: {', '.join(fields) or 'none'}); expected x, y, z",
            path,
        )
    rest = dict(fields)
    xyz = np.column_stack([rest.pop(n) for n in XYZ_NAMES])
    normals = None
    for names in NORMAL_NAMES:
        if all(n in rest for n in names):
            normals = np.column_stack([rest.pop(n) for n in names])
            break
    colors = None
    for names in COLOR_NAMES:
        if all(n in rest for n in names):
            cols = [rest.pop(n) for n in names]
            field = "/".join(names)
            dtypes = {c.dtype for c in cols}
            if len(dtypes) != 1:
                raise FormatError(f"{field}: colour channels of different types", path)
            colors = colors_to_unit(np.column_stack(cols), path, field)
            break
    return xyz, normals, colors, rest


def build_cloud(
    path: Path,
    xyz: NDArray[Any],
    normals: NDArray[Any] | None = None,
    colors: NDArray[Any] | None = None,
    attributes: Mapping[str, NDArray[Any]] | None = None,
    camera: Camera | None = None,
) -> PointCloud:
    """The checked :class:`PointCloud` of a file's arrays.

    Parameters
    ----------
    path : Path
        Named in every error.
    xyz : (n, 3) array
    normals, colors : (n, 3) array, optional
    attributes : mapping of str -> (n, ...) array, optional
    camera : Camera, optional

    Returns
    -------
    PointCloud
        Points with NaN or Inf coordinates dropped (with a warning), every array in step.

    Raises
    ------
    FormatError
        Coordinates that are not (n, 3), no points, no finite point, or fields that do not
        fit together.
    """
    attributes = dict(attributes or {})
    try:
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise FormatError(f"coordinates must be (n, 3), got {xyz.shape}", path)
        n = len(xyz)
        if n == 0:
            raise FormatError("contains no points", path)
        finite = np.isfinite(xyz).all(axis=1)
        bad = int(n - finite.sum())
        if bad == n:
            raise FormatError(f"all {n} points have NaN or Inf coordinates", path)
        cloud = PointCloud(
            xyz=xyz, normals=normals, colors=colors, attributes=attributes, camera=camera
        )
    except FormatError:
        raise
    except InputError as exc:
        raise FormatError(exc.reason, path) from None
    except (TypeError, ValueError) as exc:
        raise FormatError(f"inconsistent fields: {exc}", path) from None
    if bad:
        warnings.warn(
            f"{path}: dropped {bad} of {n} points with NaN or Inf coordinates", stacklevel=3
        )
        cloud = cloud.select(finite)
    return cloud
