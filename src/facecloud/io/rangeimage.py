"""Range images: depth (+ registered colour) + pinhole intrinsics -> a cloud in the camera frame.

Backprojection, OpenCV convention (x right, y down, z forward, sensor at the
origin, the face looking toward -z)::

    z = depth[row, col] * depth_scale
    x = (col - cx) * z / fx
    y = (row - cy) * z / fy

Pixels with depth 0, negative or non-finite carry no data and give no point.
Each point keeps its pixel as the ``pixel`` attribute ((n, 2) int32, row and
col), so later stages can use the image grid.

Colour the sensor did not see: a colour camera beside the depth camera has no
view of the strip beside each depth step (beside the nose, along the face's
and jaw's edges), and registered depth-camera images hold pure black (0, 0, 0)
there. :func:`fill_unseen_colour` gives those points the colour of the nearest
seen pixel and marks them in the ``unseen_colour`` attribute ((n,) bool), so
that the session test that compares colour histograms still sees the colours
as captured (:func:`captured_colors`), and so does the face mesh.

Files: a depth image is a 16-bit PNG (integer units, mm for the shipped
Kinect data), a float or integer TIFF, or a 2-d ``.npy``; an 8-bit image is
refused (a preview or a colour image, not depth). Intrinsics come
from a JSON file (``fx fy cx cy width height`` as in ``rap3df``; or Open3D's
``intrinsic_matrix`` (column-major 3x3); or ``K`` (row-major 3x3)), a mapping
with those keys, or a :class:`~facecloud.cloud.Camera`. Next to
``<name>_depth.png`` the colour image ``<name>_color.png`` and
``<name>_intrinsics.json`` are found by name.

:func:`write_range_image` writes a scan back in that layout: float32 depth
TIFF, 8-bit colour PNG and intrinsics JSON, which :func:`read_range_image`
reads back to the same pixels.

Units: ``depth_unit_m`` in the intrinsics (metres per stored unit, e.g.
0.001) gives a cloud in mm; without it the stored unit is taken to be mm.
When the unit comes from there (no explicit ``depth_scale``, intrinsics
from a file or mapping rather than a :class:`~facecloud.cloud.Camera`), the median
valid depth must put the face :data:`FACE_DEPTH_MM` (100-5000 mm) from the
camera, or the file is refused with a message that says how to set the unit.
"""

from __future__ import annotations

import json
import math
import tomllib
import warnings
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud._atomic import atomic_open, atomic_path
from facecloud.cloud import Camera, PointCloud
from facecloud.errors import FaceCloudError, FormatError, InputError
from facecloud.io import _common as c

__all__ = [
    "captured_colors",
    "fill_unseen_colour",
    "find_siblings",
    "from_depth",
    "read_range_image",
    "read_scan",
    "seen_colour",
    "write_range_image",
]

UNSEEN_WINDOW = 5
"""pixels on a side of the window whose seen pixels say whether a black pixel was lit"""
UNSEEN_LIT = 0.25
"""mean intensity of a window's seen pixels above which its black pixel was not seen"""
UNSEEN_REACH = 8.0
"""pixels: how far a colour is carried to an unseen pixel"""
UNSEEN_PASSES = 4
"""rounds of :func:`fill_unseen_colour`, each reaching one window further into a wide strip"""

FACE_DEPTH_MM = (100.0, 5000.0)
"""A face scan's median depth lies in this range, mm (close-range scanners to room-size depth cameras)."""

_COLOR_WORDS = ("color", "colour", "rgb")
_IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


def from_depth(
    depth: ArrayLike,
    camera: Camera,
    color: ArrayLike | None = None,
    depth_scale: float = 1.0,
    *,
    min_depth: float = 0.0,
    max_depth: float = math.inf,
) -> PointCloud:
    """Backproject an in-memory depth image to a cloud.

    Parameters
    ----------
    depth : (h, w) array_like of numbers
        Depth along the optical axis (z, not ray length); 0, negative or non-finite = no
        data. Multiplied by ``depth_scale`` to give the cloud's unit.
    camera : Camera
        Pinhole intrinsics (pixels), ``width == w`` and ``height == h``; the points are
        returned in the cloud frame (``camera.T_cloud_camera`` applied).
    color : (h, w, 3 | 4) or (h, w) array_like, optional
        Registered colour (uint8 / 255, uint16 / 65535, float in [0, 1]); alpha is dropped,
        grey is repeated to RGB.
    depth_scale : float
        Cloud units per stored depth unit (> 0).
    min_depth, max_depth : float
        Keep only points with ``min_depth < z <= max_depth`` (scaled units).

    Returns
    -------
    PointCloud
        One point per valid pixel in row-major order, ``camera`` set, the ``pixel``
        attribute (n, 2) int32 row, col; colours when ``color`` is given.

    Raises
    ------
    InputError
        A depth that is not a numeric (h, w) image, a camera or colour image of another size,
        a ``depth_scale`` that is not positive, intrinsics that give non-finite coordinates.
    """
    d = np.asarray(depth)
    if d.ndim != 2:
        raise InputError(f"depth must be a single-channel (h, w) image, got shape {d.shape}")
    if d.dtype.kind not in "iuf":
        raise InputError(f"depth must be numeric, got dtype {d.dtype}")
    h, w = d.shape
    if (camera.width, camera.height) != (w, h):
        raise InputError(
            f"intrinsics are for a {camera.width}x{camera.height} image but the depth image is {w}x{h} (width x height)"
        )
    if not (np.isfinite(depth_scale) and depth_scale > 0):
        raise InputError(f"depth_scale must be a positive number, got {depth_scale}")
    z = d.astype(np.float64) * float(depth_scale)
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(z) & (z > max(0.0, min_depth)) & (z <= max_depth)
    rows, cols = np.nonzero(valid)
    zv = z[rows, cols]
    xyz = np.column_stack(
        [(cols - camera.cx) * zv / camera.fx, (rows - camera.cy) * zv / camera.fy, zv]
    )
    T = camera.T_cloud_camera
    if not np.array_equal(T, np.eye(4)):
        xyz = xyz @ T[:3, :3].T + T[:3, 3]
    if not np.isfinite(xyz).all():
        raise InputError(
            f"intrinsics fx={camera.fx:g} fy={camera.fy:g} cx={camera.cx:g} cy={camera.cy:g} "
            "give non-finite coordinates: expected focal lengths and principal point in pixels"
        )
    colors = None
    if color is not None:
        col = np.asarray(color)
        if col.ndim == 2:
            col = np.repeat(col[:, :, None], 3, axis=2)
        if col.ndim != 3 or col.shape[2] not in (3, 4):
            raise InputError(
                f"colour image must be (h, w, 3), (h, w, 4) or (h, w), got shape {col.shape}"
            )
        if col.shape[:2] != (h, w):
            raise InputError(
                f"colour image is {col.shape[1]}x{col.shape[0]} but the depth image is {w}x{h} (width x height)"
            )
        colors = c.colors_to_unit(col[rows, cols, :3], Path("<colour image>"), "colour")
    pixel = np.column_stack([rows, cols]).astype(np.int32)
    attributes: dict[str, NDArray[Any]] = {"pixel": pixel}
    if colors is not None:
        colors, attributes["unseen_colour"] = fill_unseen_colour(colors, pixel, (h, w))
    return PointCloud(xyz=xyz, colors=colors, attributes=attributes, camera=camera)


def fill_unseen_colour(
    colors: NDArray[np.float64], pixel: NDArray[np.integer], shape: tuple[int, int]
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Colour for the depth pixels the colour camera did not see.

    A pure-black point (0, 0, 0) whose :data:`UNSEEN_WINDOW` square of pixels holds seen
    points of mean intensity above :data:`UNSEEN_LIT` lies amid lit skin or cloth, so its
    black is the registration's "no view" (the strip beside a depth step), not a dark
    surface: it takes the colour of the nearest seen pixel within :data:`UNSEEN_REACH`
    pixels. :data:`UNSEEN_PASSES` rounds, each counting the filled pixels as seen, reach
    into strips wider than the window. Black beards, hair and shirts (dark neighbours)
    stay black.

    Parameters
    ----------
    colors : (n, 3) float64
        RGB in [0, 1] of the points.
    pixel : (n, 2) integer
        Each point's row and column (distinct).
    shape : (h, w)
        The image's size.

    Returns
    -------
    colors : (n, 3) float64
        A copy, the unseen points filled.
    unseen : (n,) bool
        The points filled.
    """
    from scipy import ndimage

    rows, cols = pixel[:, 0], pixel[:, 1]
    image = np.zeros((*shape, 3))
    image[rows, cols] = colors
    valid = np.zeros(shape, dtype=bool)
    valid[rows, cols] = True
    black = valid & ~image.any(axis=2)
    seen = valid & ~black
    unseen = np.zeros(shape, dtype=bool)
    intensity = image.mean(axis=2)
    for _ in range(UNSEEN_PASSES):
        count = ndimage.uniform_filter(seen.astype(np.float64), UNSEEN_WINDOW, mode="constant")
        total = ndimage.uniform_filter(
            np.where(seen, intensity, 0.0), UNSEEN_WINDOW, mode="constant"
        )
        lit = (count > 0.5 / UNSEEN_WINDOW**2) & (total > UNSEEN_LIT * count)
        new = black & ~unseen & lit
        if not new.any():
            break
        reach, (near_r, near_c) = ndimage.distance_transform_edt(~seen, return_indices=True)
        new &= reach <= UNSEEN_REACH
        image[new] = image[near_r[new], near_c[new]]
        intensity[new] = intensity[near_r[new], near_c[new]]
        seen |= new
        unseen |= new
    return image[rows, cols], unseen[rows, cols]


def captured_colors(cloud: PointCloud) -> NDArray[np.float64] | None:
    """A scan's colours as its sensor delivered them: black where the colour camera had no
    view (the ``unseen_colour`` points that :func:`fill_unseen_colour`
    filled): what the session test's histograms and the face mesh look at.

    Parameters
    ----------
    cloud : PointCloud

    Returns
    -------
    (n, 3) float64 or None
        ``cloud.colors`` (a copy when points are put back to black); None without colour.
    """
    seen = seen_colour(cloud)
    if cloud.colors is None or seen is None or seen.all():
        return cloud.colors
    colors = cloud.colors.copy()
    colors[~seen] = 0.0
    return colors


def seen_colour(cloud: PointCloud) -> NDArray[np.bool_] | None:
    """(n,) bool: the points whose colour the sensor saw (not marked ``unseen_colour`` by
    :func:`fill_unseen_colour`); None when the cloud carries no such mark (a cloud that
    did not come from a range image with colour: every colour is taken as seen)."""
    unseen = cloud.attributes.get("unseen_colour")
    return None if unseen is None else ~np.asarray(unseen, dtype=bool).reshape(len(cloud))


# -- files ---------------------------------------------------------------------------


def find_siblings(depth_path: str | Path) -> tuple[Path | None, Path | None]:
    """The colour image and intrinsics JSON found next to a depth image by name.

    Parameters
    ----------
    depth_path : path
        E.g. ``front_depth.png``.

    Returns
    -------
    color : Path or None
        ``front_color.png`` (or ``_colour``, ``_rgb``; png, jpg, jpeg, tif, tiff), when it is
        a file.
    intrinsics : Path or None
        ``front_intrinsics.json``, ``front_camera.json`` or ``intrinsics.json`` in the same
        folder, the first that is a file.
    """
    p = Path(depth_path)
    stem = p.stem
    base = stem[: -len("depth")] if stem.lower().endswith("depth") else stem + "_"
    color = next(
        (
            p.with_name(base + word + ext)
            for word in _COLOR_WORDS
            for ext in _IMAGE_EXTS
            if p.with_name(base + word + ext).is_file()
        ),
        None,
    )
    names = [base + "intrinsics.json", base + "camera.json", "intrinsics.json"]
    intr = next((p.with_name(n) for n in names if p.with_name(n).is_file()), None)
    return color, intr


def _number(spec: Mapping[str, Any], key: str, where: str) -> float:
    """``spec[key]`` as a finite float; a string, a boolean or null is refused (not converted)."""
    try:
        value = spec[key]
    except KeyError:
        raise InputError(f"intrinsics have no {key!r} (need fx, fy, cx, cy)", where) from None
    if isinstance(value, bool) or not isinstance(value, int | float | np.integer | np.floating):
        raise InputError(f"intrinsics field {key!r} = {value!r}: expected a number", where)
    v = float(value)
    if not math.isfinite(v):
        raise InputError(f"intrinsics field {key!r} is not finite", where)
    return v


def _pixels(spec: Mapping[str, Any], key: str, where: str) -> int:
    """``spec[key]`` as a whole number of pixels > 0 (``640`` or ``640.0``, not ``"640"``)."""
    try:
        value = spec[key]
    except KeyError:
        raise InputError(f"intrinsics have no {key!r}", where) from None
    ok = not isinstance(value, bool) and isinstance(value, int | float | np.integer | np.floating)
    if not (ok and math.isfinite(value) and float(value).is_integer() and value > 0):
        raise InputError(
            f"intrinsics field {key!r} = {value!r}: expected a whole number of pixels > 0", where
        )
    return int(value)


def _load_intrinsics(
    spec: str | Path | Mapping[str, Any] | Camera, size: tuple[int, int] | None = None
) -> tuple[Camera, dict[str, Any]]:
    """A :class:`Camera` from a JSON file, a mapping or a Camera; also the raw mapping.

    ``size`` = (width, height) of the depth image fills in a missing width/height.
    Checked: fx, fy, cx, cy finite numbers (JSON numbers: a string is refused), width and
    height whole numbers > 0, fx, fy > 0 and the principal point on the image
    (0 <= cx <= width, 0 <= cy <= height); raises :class:`InputError` naming the file.
    """
    if isinstance(spec, Camera):
        return spec, {}
    where = "<intrinsics>"
    if isinstance(spec, str | Path):
        where = str(spec)
        raw = c.file_bytes(Path(spec))
        try:
            spec = json.loads(raw.decode("utf-8"))
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise FormatError(f"intrinsics are not valid JSON: {exc}", where) from None
    if not isinstance(spec, Mapping):
        raise InputError(
            "intrinsics must be a JSON object with fx, fy, cx, cy, width, height", where
        )
    flat = dict(spec)
    matrix = flat.get("intrinsic_matrix")  # Open3D: column-major 3x3
    if matrix is not None and "fx" not in flat:
        try:
            K = np.asarray(matrix, dtype=np.float64).reshape(3, 3).T
        except (TypeError, ValueError):
            raise InputError(f"intrinsic_matrix {matrix!r}: expected 9 numbers", where) from None
        flat.update(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
    K_rows = flat.get("K", flat.get("camera_matrix"))
    if K_rows is not None and "fx" not in flat:
        try:
            K = np.asarray(K_rows, dtype=np.float64).reshape(3, 3)
        except (TypeError, ValueError):
            raise InputError(f"K {K_rows!r}: expected a 3x3 matrix", where) from None
        flat.update(fx=K[0, 0], fy=K[1, 1], cx=K[0, 2], cy=K[1, 2])
    fx, fy, cx, cy = (_number(flat, k, where) for k in ("fx", "fy", "cx", "cy"))
    if size is not None:
        flat.setdefault("width", size[0])
        flat.setdefault("height", size[1])
    width, height = _pixels(flat, "width", where), _pixels(flat, "height", where)
    for key, centre, size in (("cx", cx, width), ("cy", cy, height)):
        if not 0 <= centre <= size:  # the principal point lies on the image
            side = "width" if key == "cx" else "height"
            raise InputError(
                f"intrinsics field {key!r} = {centre:g} lies outside the image: expected 0 <= "
                f"{key} <= {side} ({size})",
                where,
            )
    try:
        camera = Camera(fx, fy, cx, cy, width, height)
    except InputError as exc:
        raise InputError(exc.reason, where) from None
    return camera, flat


def _check_image_size(path: Path, what: str, shape: tuple[int, ...], dtype: Any) -> None:
    """Refuse an image whose header declares more pixels than its file could hold compressed."""
    need = int(np.prod(shape, dtype=object)) * np.dtype(dtype).itemsize
    limit = 1100 * path.stat().st_size + (64 << 20)  # deflate packs at most ~1032:1
    if need > limit:
        raise FormatError(
            f"{what} image header declares shape {tuple(shape)} ({need} bytes) from a "
            f"{path.stat().st_size}-byte file: corrupt or not an image",
            path,
        )


def _read_image(path: Path, what: str) -> NDArray[Any]:
    c.check_exists(path)
    ext = path.suffix.lower()
    try:
        if ext in (".tif", ".tiff"):
            import tifffile

            with tifffile.TiffFile(path) as tif:
                page = tif.pages.first
                _check_image_size(path, what, page.shape, page.dtype)
                return np.asarray(page.asarray())
        if ext == ".npy":
            return np.array(np.load(path, mmap_mode="r", allow_pickle=False))
        import imageio.v3 as iio

        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # Pillow's bomb warning: the size check below decides
            props = iio.improps(path)  # reads the header only
        _check_image_size(path, what, props.shape, props.dtype)
        return np.asarray(iio.imread(path))
    except FaceCloudError:
        raise
    except MemoryError:
        raise
    except Exception as exc:  # imageio/Pillow/tifffile raise many types on corrupt files
        raise FormatError(
            f"cannot read the {what} image: {_image_problem(path, exc)}", path
        ) from None


_MAGIC = {
    ".png": (b"\x89PNG\r\n\x1a\n",),
    ".jpg": (b"\xff\xd8\xff",),
    ".jpeg": (b"\xff\xd8\xff",),
    ".tif": (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"),
    ".tiff": (b"II*\x00", b"MM\x00*", b"II+\x00", b"MM\x00+"),
}


def _image_problem(path: Path, exc: Exception) -> str:
    """What is wrong with an image file that did not decode, in words (no library hints)."""
    ext = path.suffix.lower()
    kind = ext[1:].upper().replace("JPEG", "JPG").replace("TIFF", "TIF")
    magic = _MAGIC.get(ext)
    if magic is not None:
        with open(path, "rb") as f:
            head = f.read(8)
        if not head.startswith(magic):
            return f"not a {kind} file (it does not start with the {kind} signature)"
    text = str(exc).splitlines()[0] if str(exc) else ""
    if not text or "pip install" in text or "backend" in text.lower() or "plugin" in text.lower():
        return f"corrupt or truncated {kind} file"
    return f"corrupt {kind} file ({text})"


def read_range_image(
    depth_path: str | Path,
    color: str | Path | Literal["auto"] | None = "auto",
    intrinsics: str | Path | Mapping[str, Any] | Camera | None = None,
    depth_scale: float | None = None,
    *,
    min_depth: float = 0.0,
    max_depth: float = math.inf,
    color_path: str | Path | None = None,
) -> PointCloud:
    """Read a depth image (+ colour) and backproject it (:func:`from_depth`).

    Parameters
    ----------
    depth_path : path
        16-bit PNG (0 = no data), float/int TIFF, or 2-d ``.npy``.
    color : path, "auto" or None
        Colour image; ``"auto"``: the one :func:`find_siblings` finds, when there is one;
        None: no colours. ``color_path`` is an alias (it wins when given).
    intrinsics : path, mapping, Camera or None
        JSON file or mapping with fx, fy, cx, cy (pixels) [, width, height, depth_unit_m];
        None: the JSON :func:`find_siblings` finds.
    depth_scale : float, optional
        Multiplies the stored depth; default ``depth_unit_m * 1000`` from the intrinsics
        (0.001 when absent), so that the cloud is in mm.
    min_depth, max_depth : float
        As for :func:`from_depth` (scaled units).
    color_path : path, optional
        Alias of ``color``.

    Returns
    -------
    PointCloud
        In the camera's frame (the pose of a given :class:`Camera`, else identity), mm
        unless ``depth_scale`` says otherwise; ``pixel`` attribute and ``camera`` set.

    Raises
    ------
    InputError
        No intrinsics found, sizes that disagree, bad intrinsics fields, naming the file;
        :class:`FormatError` for an unreadable or 8-bit depth image, no valid pixel, or (when
        the unit comes from the intrinsics) a median depth outside :data:`FACE_DEPTH_MM`.
    """
    depth_path = Path(depth_path)
    if color_path is not None:
        color = color_path
    auto_color, auto_intr = find_siblings(depth_path)
    depth = _read_depth(depth_path)
    h, w = depth.shape
    if intrinsics is None:
        if auto_intr is None:
            raise InputError(
                f"depth image without intrinsics: no {depth_path.stem.removesuffix('depth')}intrinsics.json "
                "beside it; pass intrinsics=... (JSON with fx, fy, cx, cy) or use a scan descriptor",
                depth_path,
            )
        intrinsics = auto_intr
    camera, raw = _load_intrinsics(intrinsics, size=(w, h))
    where = str(intrinsics) if isinstance(intrinsics, str | Path) else "intrinsics"
    if (camera.width, camera.height) != (w, h):
        raise InputError(
            f"depth image is {w}x{h} but the intrinsics ({where}) are for {camera.width}x{camera.height}",
            depth_path,
        )
    check_units = depth_scale is None and not isinstance(intrinsics, Camera)
    if depth_scale is None:
        depth_scale = _depth_unit(raw, where) * 1000.0
    color_img = None
    color_file = auto_color if color == "auto" else (None if color is None else Path(color))
    if color_file is not None:
        color_img = _read_image(color_file, "colour")
        if color_img.shape[:2] != (h, w):
            raise InputError(
                f"colour image {color_file} is {color_img.shape[1] if color_img.ndim > 1 else '?'}x"
                f"{color_img.shape[0]} but the depth image {depth_path.name} is {w}x{h} (width x height)",
                depth_path,
            )
    try:
        cloud = from_depth(
            depth, camera, color_img, depth_scale, min_depth=min_depth, max_depth=max_depth
        )
    except InputError as exc:
        raise InputError(exc.reason, depth_path) from None
    if len(cloud) == 0:
        raise FormatError("depth image has no valid pixels (all 0, negative or NaN)", depth_path)
    if check_units:
        _check_face_depth(depth, depth_scale, "depth_unit_m" in raw, where, depth_path)
    return cloud


def _read_depth(path: Path) -> NDArray[Any]:
    """The (h, w) depth array of a depth image file: one channel, 16-bit integers or floats."""
    depth = _read_image(path, "depth")
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise FormatError(f"depth image has shape {depth.shape}; expected one channel (h, w)", path)
    if depth.dtype.kind not in "iuf":
        raise FormatError(
            f"depth image has dtype {depth.dtype}; expected integer or float depth", path
        )
    if depth.dtype.kind in "iu" and depth.dtype.itemsize == 1:
        raise FormatError(
            "depth image is 8-bit (values 0-255); depth needs 16-bit integers or floats "
            "(an 8-bit image is a preview or a colour image, not a depth map)",
            path,
        )
    return depth


def _depth_unit(raw: Mapping[str, Any], where: str) -> float:
    """Metres per stored depth unit: ``depth_unit_m`` of the intrinsics, or 0.001 (mm)."""
    if "depth_unit_m" not in raw:
        return 0.001
    unit = raw["depth_unit_m"]
    if isinstance(unit, bool) or not isinstance(unit, int | float) or not unit > 0:
        raise InputError(
            f"depth_unit_m = {unit!r}: expected a positive number, metres per depth unit "
            "(0.001 for mm)",
            where,
        )
    if not math.isfinite(unit):
        raise InputError(f"depth_unit_m = {unit!r}: expected a finite number", where)
    return float(unit)


def _check_face_depth(
    depth: NDArray[Any], scale: float, stated: bool, where: str, path: Path
) -> None:
    """Refuse depths whose median (times ``scale``, mm) cannot be a face's distance."""
    z = depth.astype(np.float64).ravel() * scale
    with np.errstate(invalid="ignore"):
        z = z[np.isfinite(z) & (z > 0)]
    median = float(np.median(z))
    lo, hi = FACE_DEPTH_MM
    if lo <= median <= hi:
        return
    unit = (
        f"depth_unit_m {scale / 1000.0:g} in {where}"
        if stated
        else f"mm (no depth_unit_m in {where})"
    )
    raise FormatError(
        f"depth values put the face {median:.4g} mm from the camera (median of {len(z)} "
        f"pixels, read as {unit}); a face scan lies {lo:g}-{hi:g} mm away: set depth_unit_m "
        "(metres per depth unit, e.g. 0.001 for mm, 1 for metres) in the intrinsics",
        path,
    )


def read_scan(path: str | Path, **options: Any) -> PointCloud:
    """Read a scan descriptor: a JSON or TOML file naming the parts of a range image.

    Parameters
    ----------
    path : path
        Keys: ``depth`` (required), ``color``, ``intrinsics`` (path, or an inline table with
        fx, fy, cx, cy[, width, height]), ``depth_scale``, ``min_depth``, ``max_depth``;
        paths relative to the descriptor.
    **options
        Keyword arguments of :func:`read_range_image`, overriding the file.

    Returns
    -------
    PointCloud
        As :func:`read_range_image` returns it.

    Raises
    ------
    InputError
        Not a descriptor (no ``depth``), unknown keys, a value of the wrong type, and
        whatever :func:`read_range_image` raises; :class:`FormatError` for invalid JSON/TOML.
    """
    path = Path(path)
    raw = c.file_bytes(path)
    try:
        text = raw.decode("utf-8")
        spec = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (UnicodeDecodeError, json.JSONDecodeError, tomllib.TOMLDecodeError) as exc:
        raise FormatError(
            f"scan descriptor is not valid {path.suffix[1:].upper()}: {exc}", path
        ) from None
    if not isinstance(spec, dict) or "depth" not in spec:
        raise InputError(
            "not a scan descriptor: expected keys depth (required), color, intrinsics, depth_scale",
            path,
        )
    known = {"depth", "color", "intrinsics", "depth_scale", "min_depth", "max_depth"}
    extra = set(spec) - known
    if extra:
        raise InputError(
            f"unknown key(s) {sorted(extra)} in scan descriptor; known: {sorted(known)}", path
        )

    def rel(value: Any, key: str) -> Any:
        if isinstance(value, str):
            return path.parent / value
        if key == "intrinsics" and isinstance(value, Mapping):
            return value
        raise InputError(f"{key!r} must be a path string", path)

    kwargs: dict[str, Any] = {"color": rel(spec["color"], "color") if "color" in spec else None}
    if "intrinsics" in spec:
        kwargs["intrinsics"] = rel(spec["intrinsics"], "intrinsics")
    for key in ("depth_scale", "min_depth", "max_depth"):
        if key in spec:
            if not isinstance(spec[key], int | float):
                raise InputError(f"{key!r} must be a number, got {spec[key]!r}", path)
            kwargs[key] = float(spec[key])
    kwargs.update(options)
    return read_range_image(rel(spec["depth"], "depth"), **kwargs)


def write_range_image(cloud: PointCloud, depth_path: str | Path) -> Path:
    """Write a scanned cloud as a range image that :func:`read_range_image` reads back.

    Parameters
    ----------
    cloud : PointCloud
        A scan with ``camera`` and the ``pixel`` attribute ((n, 2) integer row, col inside
        the camera's image, one point per pixel), e.g. from :func:`facecloud.synthetic.scan`
        or :func:`read_range_image`. Each point's depth is its z in the camera frame
        (``camera.T_cloud_camera`` undone), in the cloud's unit.
    depth_path : path
        The depth image, ``.tif`` or ``.tiff`` (float32, so sub-millimetre noise survives; 0
        where no point). Its siblings are named as :func:`find_siblings` looks for them:
        ``<name>_depth.tiff`` -> ``<name>_color.png`` (8-bit, written when the cloud has
        colours) and ``<name>_intrinsics.json`` (the layout of the shipped Kinect data,
        ``depth_unit_m`` 0.001: the depth is in mm).

    Returns
    -------
    Path
        ``depth_path``; each file is written atomically.

    Raises
    ------
    InputError
        Naming ``depth_path``: another extension, a cloud without camera or pixels, pixels
        that are not (n, 2) integers or lie outside the image.
    """
    import imageio.v3 as iio
    import tifffile

    depth_path = Path(depth_path)
    if depth_path.suffix.lower() not in (".tif", ".tiff"):
        raise InputError(
            f"a range image is written as a float32 TIFF (.tif, .tiff), not {depth_path.suffix!r}",
            depth_path,
        )
    cam = cloud.camera
    if cam is None or "pixel" not in cloud.attributes:
        raise InputError(
            "writing a range image needs a scan with a camera and a pixel attribute", depth_path
        )
    pixel = np.asarray(cloud.attributes["pixel"])
    if pixel.shape != (len(cloud), 2) or pixel.dtype.kind not in "iu":
        raise InputError(f"pixel attribute must be (n, 2) integers, got {pixel.shape}", depth_path)
    rows, cols = pixel.T
    if len(pixel) and not (
        rows.min() >= 0 and cols.min() >= 0 and rows.max() < cam.height and cols.max() < cam.width
    ):
        raise InputError(
            f"pixels outside the camera's {cam.width}x{cam.height} image (width x height)",
            depth_path,
        )
    xyz = cloud.xyz
    T = cam.T_cloud_camera
    if not np.array_equal(T, np.eye(4)):
        xyz = (xyz - T[:3, 3]) @ T[:3, :3]  # cloud frame -> camera frame
    depth = np.zeros((cam.height, cam.width), np.float32)
    depth[rows, cols] = xyz[:, 2]
    with atomic_path(depth_path) as tmp:
        tifffile.imwrite(tmp, depth)
    stem = depth_path.stem
    base = stem[: -len("depth")] if stem.lower().endswith("depth") else stem + "_"
    if cloud.colors is not None:
        color = np.zeros((cam.height, cam.width, 3), np.uint8)
        color[rows, cols] = np.round(cloud.colors * 255).astype(np.uint8)
        with atomic_path(depth_path.with_name(base + "color.png")) as tmp:
            iio.imwrite(tmp, color)
    intrinsics = {
        "width": cam.width,
        "height": cam.height,
        "fx": cam.fx,
        "fy": cam.fy,
        "cx": cam.cx,
        "cy": cam.cy,
        "depth_unit_m": 0.001,
    }
    with atomic_open(depth_path.with_name(base + "intrinsics.json"), "w") as f:
        json.dump(intrinsics, f, indent=1)
    return depth_path
