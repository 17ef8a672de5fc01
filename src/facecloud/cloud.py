"""The data model: one small immutable point cloud, and the pinhole camera that saw it.

Frames and units: coordinates are in whatever unit the input had (mm for the
shipped scanners and the synthetic face). A cloud from a range image is in its
camera's frame, OpenCV convention: x right, y down, z forward (away from the
sensor); the sensor sits at the origin and the face looks toward -z.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.errors import InputError, optional_import

if TYPE_CHECKING:
    from scipy.spatial import cKDTree

__all__ = [
    "Camera",
    "PointCloud",
    "as_points",
    "as_rng",
    "median_spacing",
    "radii_from_distances",
    "splat_radii",
    "surfel_radii",
]


def as_points(values: ArrayLike, name: str = "xyz", dim: int = 3) -> NDArray[np.float64]:
    """Convert ``values`` to points once, at the boundary.

    Parameters
    ----------
    values : (n, dim) array_like
        Coordinates; an empty 1-d input gives ``(0, dim)``.
    name : str
        What the message calls the input.
    dim : int
        Columns expected.

    Returns
    -------
    (n, dim) float64
        C-contiguous (a copy only when the input was not already one).

    Raises
    ------
    InputError
        ``values`` is not ``(n, dim)``.
    """
    arr = np.ascontiguousarray(values, dtype=np.float64)
    if arr.ndim == 1 and arr.size == 0:
        arr = arr.reshape(0, dim)
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise InputError(f"{name} must have shape (n, {dim}), got {arr.shape}")
    return arr


def as_rng(rng: np.random.Generator | int | None) -> np.random.Generator:
    """The one way randomness enters facecloud.

    Parameters
    ----------
    rng : numpy.random.Generator, int or None
        A generator (used as it is), a seed, or None (fresh entropy).

    Returns
    -------
    numpy.random.Generator
    """
    return rng if isinstance(rng, np.random.Generator) else np.random.default_rng(rng)


def _frozen(arr: NDArray[Any]) -> NDArray[Any]:
    arr.flags.writeable = False
    return arr


def _owned(arr: NDArray[Any], given: Any) -> NDArray[Any]:
    """``arr`` (converted from ``given``) as a cloud's read-only array.

    An array that owns its data is kept when the conversion made it, or when it is
    ``given`` itself and read-only (another cloud's array: nobody writes to it);
    anything else (``given`` writable, or a view of data someone may still write)
    is copied.
    """
    if arr.base is not None or (arr is given and arr.flags.writeable):
        arr = arr.copy()
    return _frozen(arr)


@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole intrinsics of a range sensor plus its pose in the cloud frame.

    Attributes
    ----------
    fx, fy : float
        Focal lengths, pixels (> 0).
    cx, cy : float
        Principal point, pixels.
    width, height : int
        Image size, pixels (> 0).
    T_cloud_camera : (4, 4) float64
        Maps camera coordinates (OpenCV: x right, y down, z forward) into the cloud's frame;
        identity (the default) for a cloud fresh from its range image. Stored read-only.

    Raises
    ------
    InputError
        ``T_cloud_camera`` is not 4x4, or fx, fy, width or height is not > 0.
    """

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    T_cloud_camera: NDArray[np.float64] = field(default_factory=lambda: np.eye(4))

    def __post_init__(self) -> None:
        T = np.asarray(self.T_cloud_camera, dtype=np.float64)
        if T.shape != (4, 4):
            raise InputError(f"T_cloud_camera must be 4x4, got {T.shape}")
        if not (self.fx > 0 and self.fy > 0 and self.width > 0 and self.height > 0):
            raise InputError(
                f"camera needs fx, fy, width, height > 0, got fx={self.fx} fy={self.fy} "
                f"width={self.width} height={self.height}"
            )
        object.__setattr__(self, "T_cloud_camera", _frozen(T.copy()))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Camera):
            return NotImplemented
        return (self.fx, self.fy, self.cx, self.cy, self.width, self.height) == (
            other.fx,
            other.fy,
            other.cx,
            other.cy,
            other.width,
            other.height,
        ) and np.array_equal(self.T_cloud_camera, other.T_cloud_camera)

    __hash__ = None  # type: ignore[assignment]  # mutable-looking array field: not hashable

    @property
    def position(self) -> NDArray[np.float64]:
        """(3,) float64: the sensor's centre in the cloud frame (a copy)."""
        return self.T_cloud_camera[:3, 3].copy()

    def transformed(self, T_new_cloud: ArrayLike) -> Camera:
        """The same camera after its cloud is moved.

        Parameters
        ----------
        T_new_cloud : (4, 4) array_like
            Rigid motion taking the cloud's frame to the new one.

        Returns
        -------
        Camera
            Same intrinsics, ``T_cloud_camera = T_new_cloud @ T_cloud_camera``.
        """
        T = np.asarray(T_new_cloud, dtype=np.float64) @ self.T_cloud_camera
        return dataclasses.replace(self, T_cloud_camera=T)


@dataclass(frozen=True, eq=False)
class PointCloud:
    """An immutable point cloud.

    Attributes
    ----------
    xyz : (n, 3) float64
        Positions, in the input's unit (mm for the shipped scanners and the synthetic face).
    normals : (n, 3) float64 or None
        Unit normals, oriented outward (toward the sensor for a scan).
    colors : (n, 3) float64 or None
        RGB in [0, 1].
    attributes : mapping of str -> (n, ...) array
        Named per-point values that travel with the points through every
        stage (``pixel`` for range images: (n, 2) int row, col; ``curvature``; ...).
    camera : Camera or None
        The sensor that took the scan, when known.

    Raises
    ------
    InputError
        ``xyz`` is not ``(n, 3)``; ``normals`` or ``colors`` is not ``(n, 3)``; ``colors``
        outside [0, 1]; an attribute without ``n`` rows.

    Notes
    -----
    Arrays are stored read-only; every operation returns a new cloud. An array
    given that is writable (or a view) is copied; a read-only one that owns its
    data (another cloud's) is shared.
    """

    xyz: NDArray[np.float64]
    normals: NDArray[np.float64] | None = None
    colors: NDArray[np.float64] | None = None
    attributes: Mapping[str, NDArray[Any]] = field(default_factory=dict)
    camera: Camera | None = None

    def __post_init__(self) -> None:
        xyz = as_points(self.xyz, "xyz")
        n = len(xyz)
        object.__setattr__(self, "xyz", _owned(xyz, self.xyz))
        for name in ("normals", "colors"):
            value = getattr(self, name)
            if value is None:
                continue
            arr = as_points(value, name)
            if len(arr) != n:
                raise InputError(f"{name} has {len(arr)} rows but xyz has {n} points")
            if name == "colors" and arr.size and (arr.min() < 0.0 or arr.max() > 1.0):
                raise InputError("colors must lie in [0, 1] (divide 8-bit colours by 255)")
            object.__setattr__(self, name, _owned(arr, value))
        attrs: dict[str, NDArray[Any]] = {}
        for key, value in dict(self.attributes).items():
            arr = np.asarray(value)
            if arr.ndim == 0 or len(arr) != n:
                raise InputError(
                    f"attribute {key!r} has {arr.shape[:1] or 'no'} rows but xyz has {n} points"
                )
            attrs[str(key)] = _owned(arr, value)
        object.__setattr__(self, "attributes", MappingProxyType(attrs))

    def __len__(self) -> int:
        return len(self.xyz)

    def __repr__(self) -> str:
        has = [k for k in ("normals", "colors") if getattr(self, k) is not None]
        has += list(self.attributes)
        cam = ", camera" if self.camera is not None else ""
        return f"PointCloud({len(self)} points, {', '.join(has) or 'xyz only'}{cam})"

    # -- derived clouds -------------------------------------------------------------

    def replace(self, **changes: Any) -> PointCloud:
        """A copy with some fields replaced (``normals=...``, ``colors=None``, ...), checked as on
        construction (:class:`InputError`).
        """
        return dataclasses.replace(self, **changes)

    def with_attributes(self, **attributes: ArrayLike) -> PointCloud:
        """A copy with the keyword arrays (each ``(n, ...)``) added to or replacing its attributes.

        Raises
        ------
        InputError
            An array without ``n`` rows.
        """
        return dataclasses.replace(self, attributes={**self.attributes, **attributes})

    def select(self, kept: ArrayLike) -> PointCloud:
        """The points chosen by ``kept``, every field and attribute in step.

        Parameters
        ----------
        kept : (n,) bool or (m,) int array_like
            A mask over the points, or indices into them (in the order wanted; repeats allowed).

        Returns
        -------
        PointCloud
            The chosen points, same camera.

        Raises
        ------
        InputError
            A mask whose shape is not ``(n,)``.
        """
        idx = np.asarray(kept)
        if idx.dtype == bool and idx.shape != (len(self),):
            raise InputError(f"mask has shape {idx.shape}, cloud has {len(self)} points")

        def take(a: NDArray[Any] | None) -> NDArray[Any] | None:
            return None if a is None else _frozen(a[idx])  # new (or a view, which is copied)

        return PointCloud(
            xyz=take(self.xyz),
            normals=take(self.normals),
            colors=take(self.colors),
            attributes={k: take(v) for k, v in self.attributes.items()},
            camera=self.camera,
        )

    def scaled(self, factor: float) -> PointCloud:
        """The cloud in another unit.

        Parameters
        ----------
        factor : float
            Multiplies the points and the camera's position (> 0, finite); its intrinsics are in
            pixels and do not change; normals, colours and attributes stay as they are.

        Returns
        -------
        PointCloud

        Raises
        ------
        InputError
            ``factor`` is not a positive finite number.
        """
        if not (np.isfinite(factor) and factor > 0):
            raise InputError(f"scale factor must be a positive number, got {factor}")
        camera = None
        if self.camera is not None:
            T = np.array(self.camera.T_cloud_camera)
            T[:3, 3] *= factor
            camera = dataclasses.replace(self.camera, T_cloud_camera=T)
        return dataclasses.replace(self, xyz=_frozen(self.xyz * factor), camera=camera)

    def transform(self, T: ArrayLike) -> PointCloud:
        """The cloud moved by a rigid transform.

        Parameters
        ----------
        T : (4, 4) array_like
            Rigid motion, current frame -> new frame (``x' = R x + t``).

        Returns
        -------
        PointCloud
            Points and normals rotated (and moved), the camera's pose moved with them.

        Raises
        ------
        InputError
            ``T`` is not 4x4.
        """
        T = np.asarray(T, dtype=np.float64)
        if T.shape != (4, 4):
            raise InputError(f"transform must be 4x4, got {T.shape}")
        R, t = T[:3, :3], T[:3, 3]
        return dataclasses.replace(
            self,
            xyz=_frozen(self.xyz @ R.T + t),
            normals=None if self.normals is None else _frozen(self.normals @ R.T),
            camera=None if self.camera is None else self.camera.transformed(T),
        )

    # -- numpy and friends ----------------------------------------------------------

    @classmethod
    def from_arrays(
        cls,
        xyz: ArrayLike,
        normals: ArrayLike | None = None,
        colors: ArrayLike | None = None,
        **attributes: ArrayLike,
    ) -> PointCloud:
        """Build a cloud from plain arrays.

        Parameters
        ----------
        xyz : (n, 3) array_like
        normals, colors : (n, 3) array_like, optional
            As for :class:`PointCloud`.
        **attributes : (n, ...) array_like
            Named per-point attributes.

        Returns
        -------
        PointCloud

        Raises
        ------
        InputError
            As for :class:`PointCloud`.
        """
        return cls(xyz=xyz, normals=normals, colors=colors, attributes=attributes)  # type: ignore[arg-type]

    def to_dict(self) -> dict[str, NDArray[Any]]:
        """Plain arrays: ``xyz``, ``normals``/``colors`` when present, then the attributes (the
        cloud's read-only arrays, not copies).
        """
        out: dict[str, NDArray[Any]] = {"xyz": self.xyz}
        if self.normals is not None:
            out["normals"] = self.normals
        if self.colors is not None:
            out["colors"] = self.colors
        out.update(self.attributes)
        return out

    def to_open3d(self) -> Any:
        """An ``open3d.geometry.PointCloud`` of copies of the points, normals and colours.

        Raises
        ------
        FaceCloudError
            ``open3d`` is not installed.
        """
        o3d = optional_import("open3d", "facecloud[bench]")
        # Open3D's pybind11 converter refuses read-only arrays: hand it copies
        pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(self.xyz.copy()))
        if self.normals is not None:
            pc.normals = o3d.utility.Vector3dVector(self.normals.copy())
        if self.colors is not None:
            pc.colors = o3d.utility.Vector3dVector(self.colors.copy())
        return pc

    @classmethod
    def from_open3d(cls, pc: Any) -> PointCloud:
        """From an ``open3d.geometry.PointCloud``: its points, and normals and colours when it has them."""
        xyz = np.asarray(pc.points)
        normals = np.asarray(pc.normals) if pc.has_normals() else None
        colors = np.asarray(pc.colors) if pc.has_colors() else None
        return cls(xyz=xyz, normals=normals, colors=colors)

    def to_trimesh(self) -> Any:
        """A ``trimesh.PointCloud`` of the points, colours as 8-bit RGBA (alpha 255).

        Raises
        ------
        FaceCloudError
            ``trimesh`` is not installed.
        """
        trimesh = optional_import("trimesh", "facecloud[interop]")
        colors = None
        if self.colors is not None:
            rgb = np.round(self.colors * 255).astype(np.uint8)
            colors = np.column_stack([rgb, np.full(len(rgb), 255, np.uint8)])
        return trimesh.PointCloud(self.xyz, colors=colors)

    @classmethod
    def from_trimesh(cls, geom: Any) -> PointCloud:
        """From a ``trimesh.PointCloud`` or ``trimesh.Trimesh``: its vertices, 8-bit vertex colours
        (as [0, 1] RGB) when there is one per vertex, and a mesh's vertex normals.
        """
        xyz = np.asarray(geom.vertices, dtype=np.float64)
        colors = None
        vc = getattr(getattr(geom, "visual", None), "vertex_colors", None)
        if vc is None:
            vc = getattr(geom, "colors", None)
        if vc is not None and len(vc) == len(xyz):
            colors = np.asarray(vc)[:, :3] / 255.0
        normals = None
        if hasattr(geom, "faces") and len(getattr(geom, "faces", [])):
            normals = np.asarray(geom.vertex_normals, dtype=np.float64)
        return cls(xyz=xyz, normals=normals, colors=colors)


def surfel_radii(
    xyz: ArrayLike,
    k: int = 6,
    scale: float = 1.0,
    tree: cKDTree | None = None,
    neighbours: NDArray[np.intp] | None = None,
) -> NDArray[np.float64]:
    """Support radius of each point's disc: ``scale`` times its mean distance to ``k`` neighbours.

    Parameters
    ----------
    xyz : (n, 3) array_like
        Points.
    k : int
        Neighbours averaged, clipped to ``[2, n - 1]``.
    scale : float
        Multiplies the radii.
    tree : cKDTree, optional
        Built on ``xyz``.
    neighbours : (n, >= k + 1) intp, optional
        The cloud's k-NN graph (the point itself first, ascending), looked up instead of
        searched; same result.

    Returns
    -------
    (n,) float64
        Radii in the cloud's unit (ones for fewer than 2 points), as
        :func:`radii_from_distances` caps them.

    Notes
    -----
    On a regular grid of spacing h, k=6 gives about 1.14 h: discs overlap enough to close the
    surface, and a sparse region gets larger discs than a dense one. Two caps: at most 3x the
    distance to the second neighbour (a small isolated clump, whose nearest points are close
    but the rest far, stays small) and at most 4x the median radius (a lone outlier does not
    become a blob).
    """
    from scipy.spatial import cKDTree  # here, not at the top: keeps `import facecloud` light

    pts = as_points(xyz)
    n = len(pts)
    if n < 2:
        return np.ones(n)
    k = int(min(max(k, 2), n - 1))
    if neighbours is not None and neighbours.shape[0] == n and neighbours.shape[1] > k:
        d = np.linalg.norm(pts[neighbours[:, : k + 1]] - pts[:, None, :], axis=2)
    else:
        tree = cKDTree(pts) if tree is None else tree
        d, _ = tree.query(pts, k=k + 1, workers=-1)
    return scale * radii_from_distances(d)


def splat_radii(
    cloud: PointCloud, neighbours: NDArray[np.intp] | None = None
) -> NDArray[np.float64]:
    """Each point's disc radius: the cloud's own ``radius`` attribute when it has one (a
    denoised scan's, sized where the sensor saw its points; a cross-fade's frame), else
    :func:`surfel_radii` of its points.

    Parameters
    ----------
    cloud : PointCloud
        At least 2 points without a ``radius`` attribute.
    neighbours : (n, >= 7) intp, optional
        Its k-NN graph, as for :func:`surfel_radii`.

    Returns
    -------
    (n,) float64
        Radii in the cloud's unit.
    """
    if "radius" in cloud.attributes:
        return np.asarray(cloud.attributes["radius"], dtype=np.float64).reshape(len(cloud))
    return surfel_radii(cloud.xyz, neighbours=neighbours)


def radii_from_distances(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`surfel_radii` from neighbour distances already at hand.

    Parameters
    ----------
    d : (n, k + 1) float64
        Each point's distances to its ``k`` nearest points, ascending along a row, column 0
        the point itself (0), cloud unit; ``k >= 1``.

    Returns
    -------
    (n,) float64
        The disc radii, cloud unit: the mean of a row's ``k`` distances, capped at 3x the
        second neighbour's distance (when ``k >= 2`` and it is > 0), then at 4x the median
        radius. When that median is 0 (mostly duplicated points) the largest radius (1 if
        all are 0) takes its place and replaces the radii of 0.
    """
    r = d[:, 1:].mean(axis=1)
    if d.shape[1] > 2:
        second = d[:, 2]
        r = np.where(second > 0, np.minimum(r, 3.0 * second), r)
    med = float(np.median(r))
    if med <= 0:  # duplicated points
        med = float(r.max()) or 1.0
        r = np.where(r > 0, r, med)
    return np.minimum(r, 4.0 * med)


def median_spacing(
    xyz: ArrayLike,
    tree: cKDTree | None = None,
    sample: int = 5000,
    neighbours: NDArray[np.intp] | None = None,
) -> float:
    """Median distance from a point to its nearest point at a positive distance.

    Parameters
    ----------
    xyz : (n, 3) array_like
        Points.
    tree : cKDTree, optional
        Built on ``xyz``.
    sample : int
        At most this many points are measured (evenly strided, deterministic), each by its
        first positive distance among its 3 nearest (exact duplicates are not neighbours).
    neighbours : (n, >= 4) intp, optional
        The cloud's k-NN graph (the point itself first, ascending), looked up instead of
        searched; same result.

    Returns
    -------
    float
        In the cloud's unit.

    Raises
    ------
    InputError
        Fewer than 2 points, or no measured point has a neighbour at a positive distance.
    """
    from scipy.spatial import cKDTree  # here, not at the top: keeps `import facecloud` light

    pts = as_points(xyz)
    if len(pts) < 2:
        raise InputError(f"need at least 2 points to measure spacing, got {len(pts)}")
    step = max(1, len(pts) // sample)
    k = min(4, len(pts))
    if neighbours is not None and neighbours.shape[0] == len(pts) and neighbours.shape[1] >= k:
        nb = neighbours[::step, :k]
        d = np.linalg.norm(pts[nb] - pts[::step, None, :], axis=2)
    else:
        tree = cKDTree(pts) if tree is None else tree
        d, _ = tree.query(pts[::step], k=k)
    # exact duplicates are not neighbours: the first positive distance of each point
    d = np.where(d[:, 1:] > 0, d[:, 1:], np.inf).min(axis=1)
    d = d[np.isfinite(d)]
    if len(d) == 0:
        raise InputError("all points coincide: no spacing to measure")
    return float(np.median(d))
