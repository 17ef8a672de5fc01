"""The virtual scanner's rasteriser: a triangle mesh -> a :class:`RenderBuffer` (numpy z-buffer).

:func:`render_range_image` casts each pixel centre's ray of a pinhole
:class:`~facecloud.cloud.Camera` (OpenCV: x right, y down, z forward, sensor at
the origin) against a triangle mesh and keeps, per pixel, the nearest hit's
depth, triangle and exact (perspective-correct) barycentric coordinates.
:func:`default_camera` is the virtual Minolta VIVID 700 of the paper.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.cloud import Camera, as_points
from facecloud.errors import InputError


def default_camera(width: int = 200, height: int = 200, focal: float = 1400.0) -> Camera:
    """The virtual Minolta VIVID 700: a ``width`` x ``height`` pinhole.

    Parameters
    ----------
    width, height : int
        Pixels.
    focal : float
        fx = fy, pixels. With 1400 px the procedural face at 1.5 m spans ~176 x 127 pixels
        (~1.07 mm per pixel).

    Returns
    -------
    Camera
        OpenCV convention; pixel (row, col) has its centre at image coordinates (u, v) =
        (col, row), so the principal point is the image centre ((width - 1) / 2,
        (height - 1) / 2); ``T_cloud_camera`` the identity.

    Raises
    ------
    InputError
        A size or focal length that is not > 0.
    """
    return Camera(
        fx=float(focal),
        fy=float(focal),
        cx=(width - 1) / 2.0,
        cy=(height - 1) / 2.0,
        width=int(width),
        height=int(height),
    )


@dataclass(frozen=True, eq=False)
class RenderBuffer:
    """What :func:`render_range_image` saw at each pixel, all (H, W) in the camera's pixel grid.

    Not a range-image file: :func:`facecloud.io.read_range_image` and
    :func:`facecloud.io.write_range_image` handle depth images of real (or synthetic) scans
    as point clouds. This buffer also carries the ground truth only a synthetic scan has:
    which triangle each pixel hit and where in it.

    Attributes
    ----------
    depth : (H, W) float64
        z in the camera frame (mm), nan where no triangle was hit.
    color : (H, W, 3) float64 or None
        Interpolated vertex colours in [0, 1].
    face_index : (H, W) int64
        The triangle seen at the pixel centre, -1 for none.
    barycentric : (H, W, 3) float64
        Exact (perspective-correct) barycentric coordinates of the hit point in that
        triangle; 0 where no hit.
    camera : Camera
        The camera that made it (``T_cloud_camera`` the identity).
    """

    depth: NDArray[np.float64]
    color: NDArray[np.float64] | None
    face_index: NDArray[np.int64]
    barycentric: NDArray[np.float64]
    camera: Camera

    @property
    def valid(self) -> NDArray[np.bool_]:
        """(H, W) bool: True where a triangle was hit."""
        return self.face_index >= 0

    def points(self) -> NDArray[np.float64]:
        """(H, W, 3) float64: camera-frame positions of the hits (mm; nan where none)."""
        rows, cols = np.indices(self.depth.shape)
        x = (cols - self.camera.cx) / self.camera.fx * self.depth
        y = (rows - self.camera.cy) / self.camera.fy * self.depth
        return np.stack([x, y, self.depth], axis=-1)


def as_transform(T: ArrayLike | None, name: str) -> NDArray[np.float64]:
    """A transform argument checked at the boundary.

    Parameters
    ----------
    T : (4, 4) array_like or None
        None: the identity.
    name : str
        The argument's name, for the message.

    Returns
    -------
    (4, 4) float64

    Raises
    ------
    InputError
        Not a finite 4x4 array.
    """
    if T is None:
        return np.eye(4)
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{name} must be a finite 4x4 transform, got shape {T.shape}")
    return T


def apply_transform(T: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Points mapped by a rigid transform: ``R @ p + t``.

    Parameters
    ----------
    T : (4, 4) float64
    p : (n, 3) float64

    Returns
    -------
    (n, 3) float64
    """
    return p @ T[:3, :3].T + T[:3, 3]


def as_triangles(triangles: ArrayLike, n_vertices: int) -> NDArray[np.int64]:
    """Triangle indices checked at the boundary.

    Parameters
    ----------
    triangles : (F, 3) array_like of int
    n_vertices : int

    Returns
    -------
    (F, 3) int64
        Indices in ``[0, n_vertices)``.

    Raises
    ------
    InputError
        Not an (F, 3) integer array, or an index out of range.
    """
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3 or not np.issubdtype(tri.dtype, np.integer):
        raise InputError(f"triangles must be an (F, 3) integer array, got {tri.shape} {tri.dtype}")
    tri = tri.astype(np.int64, copy=False)
    if tri.size and (tri.min() < 0 or tri.max() >= n_vertices):
        raise InputError(
            f"triangles index vertices outside [0, {n_vertices}), got [{tri.min()}, {tri.max()}]"
        )
    return tri


def render_range_image(
    vertices: ArrayLike,
    triangles: ArrayLike,
    camera: Camera | None = None,
    colors: ArrayLike | None = None,
    T_camera_mesh: ArrayLike | None = None,
    *,
    max_candidates: int = 4_000_000,
) -> RenderBuffer:
    """Rasterise a triangle mesh into a range image (vectorised numpy z-buffer).

    Parameters
    ----------
    vertices : (V, 3) array_like
        Mesh frame (any unit; mm here).
    triangles : (F, 3) array_like of int
        Vertex indices.
    camera : Camera, optional
        Pinhole camera (default :func:`default_camera`); its own ``T_cloud_camera`` is
        ignored here.
    colors : (V, 3) array_like, optional
        In [0, 1].
    T_camera_mesh : (4, 4) array_like, optional
        Maps mesh coordinates into the camera frame (default identity: the vertices are
        already camera coordinates).
    max_candidates : int
        Triangle/pixel pairs tested per chunk (memory bound).

    Returns
    -------
    RenderBuffer

    Raises
    ------
    InputError
        Not a Camera, bad vertices, triangles, colours or transform.

    Notes
    -----
    Each pixel centre's ray is tested against every triangle whose projected bounding box
    contains it; the nearest hit wins (ties: the lowest triangle index). Triangles are
    two-sided and ones with a vertex at or behind the sensor plane are skipped (no
    clipping).
    """
    cam = default_camera() if camera is None else camera
    if not isinstance(cam, Camera):
        raise InputError(f"camera must be a facecloud.cloud.Camera, got {type(cam).__name__}")
    V = as_points(vertices, "vertices")
    tri = as_triangles(triangles, len(V))
    T = as_transform(T_camera_mesh, "T_camera_mesh")
    H, W = cam.height, cam.width
    tu, tv, tz = _project(apply_transform(T, V), tri, cam)
    pix, depth, face, bary = _zbuffer(tu, tv, tz, H, W, max_candidates)
    sel = _nearest_per_pixel(pix, depth, H * W)
    out_depth = np.full(H * W, np.nan)
    out_face = np.full(H * W, -1, np.int64)
    out_bary = np.zeros((H * W, 3))
    out_depth[pix[sel]] = depth[sel]
    out_face[pix[sel]] = face[sel]
    out_bary[pix[sel]] = bary[sel]
    color = None
    if colors is not None:
        C = as_points(colors, "colors")
        if len(C) != len(V):
            raise InputError(f"colors has {len(C)} rows but vertices has {len(V)}")
        color = np.zeros((H * W, 3))
        hit = out_face >= 0
        color[hit] = np.einsum("nk,nkc->nc", out_bary[hit], C[tri[out_face[hit]]])
        color = color.clip(0.0, 1.0).reshape(H, W, 3)
    return RenderBuffer(
        depth=out_depth.reshape(H, W),
        color=color,
        face_index=out_face.reshape(H, W),
        barycentric=out_bary.reshape(H, W, 3),
        camera=dataclasses.replace(cam, T_cloud_camera=np.eye(4)),
    )


def _project(
    P: NDArray[np.float64], tri: NDArray[np.int64], cam: Camera
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(tu, tv, tz), each (F, 3): the image coordinates (pixels) and depths of the triangles'
    corners, from camera-frame vertices ``P`` (V, 3). Corners at or behind the sensor plane get
    nan image coordinates, which fail every test after."""
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.fx * P[:, 0] / P[:, 2] + cam.cx
        v = cam.fy * P[:, 1] / P[:, 2] + cam.cy
    z = P[:, 2]
    # vertices at or behind the sensor plane poison their triangles (nan fails every test below)
    bad = ~((z > 1e-9) & np.isfinite(u) & np.isfinite(v))
    u[bad] = np.nan
    v[bad] = np.nan
    return u[tri], v[tri], z[tri]


def _zbuffer(
    tu: NDArray[np.float64],
    tv: NDArray[np.float64],
    tz: NDArray[np.float64],
    H: int,
    W: int,
    max_candidates: int,
) -> tuple[NDArray[np.int64], NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """(pixel, depth, triangle, barycentric) of the nearest hit per pixel within each chunk of
    about ``max_candidates`` triangle/pixel pairs, concatenated over the chunks (a pixel can
    appear once per chunk). Pixels are row-major indices into the ``H`` x ``W`` image."""
    # column-wise min/max: much faster than .min(axis=1) on (F, 3)
    c_lo = np.ceil(np.minimum(np.minimum(tu[:, 0], tu[:, 1]), tu[:, 2])).clip(0, None)
    c_hi = np.floor(np.maximum(np.maximum(tu[:, 0], tu[:, 1]), tu[:, 2])).clip(None, W - 1)
    r_lo = np.ceil(np.minimum(np.minimum(tv[:, 0], tv[:, 1]), tv[:, 2])).clip(0, None)
    r_hi = np.floor(np.maximum(np.maximum(tv[:, 0], tv[:, 1]), tv[:, 2])).clip(None, H - 1)
    with np.errstate(invalid="ignore"):
        ok = (c_hi >= c_lo) & (r_hi >= r_lo)
    area = (tu[:, 1] - tu[:, 0]) * (tv[:, 2] - tv[:, 0]) - (tu[:, 2] - tu[:, 0]) * (
        tv[:, 1] - tv[:, 0]
    )
    ok &= np.abs(area) > 1e-14
    ids = np.flatnonzero(ok)
    nc = (c_hi[ids] - c_lo[ids] + 1).astype(np.int64)
    nr = (r_hi[ids] - r_lo[ids] + 1).astype(np.int64)
    counts = nc * nr
    best_pix = [np.empty(0, np.int64)]
    best_depth = [np.empty(0)]
    best_face = [np.empty(0, np.int64)]
    best_bary = [np.empty((0, 3))]
    cum = np.cumsum(counts)
    start = 0
    while start < len(ids):
        base = cum[start - 1] if start else 0
        stop = int(np.searchsorted(cum, base + max_candidates, side="right"))
        stop = max(stop, start + 1)
        sl = slice(start, stop)
        f = np.repeat(ids[sl], counts[sl])
        first = np.repeat(np.cumsum(counts[sl]) - counts[sl], counts[sl])
        k = np.arange(len(f)) - first
        ncf = np.repeat(nc[sl], counts[sl])
        col = c_lo[f].astype(np.int64) + k % ncf
        row = r_lo[f].astype(np.int64) + k // ncf
        f, row, col, depth, bary = _ray_hits(f, row, col, tu, tv, tz, area)
        pix = row * W + col
        sel = _nearest_per_pixel(pix, depth, H * W)
        best_pix.append(pix[sel])
        best_depth.append(depth[sel])
        best_face.append(f[sel])
        best_bary.append(bary[sel])
        start = stop
    return (
        np.concatenate(best_pix),
        np.concatenate(best_depth),
        np.concatenate(best_face),
        np.concatenate(best_bary),
    )


def _ray_hits(
    f: NDArray[np.int64],
    row: NDArray[np.int64],
    col: NDArray[np.int64],
    tu: NDArray[np.float64],
    tv: NDArray[np.float64],
    tz: NDArray[np.float64],
    area: NDArray[np.float64],
) -> tuple[
    NDArray[np.int64],
    NDArray[np.int64],
    NDArray[np.int64],
    NDArray[np.float64],
    NDArray[np.float64],
]:
    """The candidate (triangle ``f``, pixel ``row``, ``col``) pairs whose pixel centre lies in
    the projected triangle, as (f, row, col, depth, barycentric): the screen-space barycentrics
    corrected for perspective (weights / z, renormalised), the depth interpolated in 1 / z.
    ``area`` (F,) is twice each projected triangle's signed area."""
    pu, pv = col.astype(np.float64), row.astype(np.float64)
    u0, v0 = tu[f, 0], tv[f, 0]
    du1, dv1 = tu[f, 1] - u0, tv[f, 1] - v0
    du2, dv2 = tu[f, 2] - u0, tv[f, 2] - v0
    a = area[f]
    b1 = ((pu - u0) * dv2 - du2 * (pv - v0)) / a
    b2 = (du1 * (pv - v0) - (pu - u0) * dv1) / a
    b0 = 1.0 - b1 - b2
    eps = -1e-12
    inside = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
    f, row, col = f[inside], row[inside], col[inside]
    bs = np.column_stack([b0[inside], b1[inside], b2[inside]]).clip(0.0, None)
    # perspective correction: screen-space weights / z, renormalised
    wz = bs / tz[f]
    s = wz.sum(1)
    depth = 1.0 / s
    bary = wz * depth[:, None]
    return f, row, col, depth, bary


def _nearest_per_pixel(
    pix: NDArray[np.int64], depth: NDArray[np.float64], n_pixels: int
) -> NDArray[np.int64]:
    """Indices of the smallest depth for each distinct pixel (ties: the lowest index)."""
    if len(pix) == 0:
        return np.empty(0, np.int64)
    zbuf = np.full(n_pixels, np.inf)
    np.minimum.at(zbuf, pix, depth)
    cand = np.flatnonzero(depth == zbuf[pix])
    first = np.full(n_pixels, len(depth), np.int64)
    np.minimum.at(first, pix[cand], cand)
    return first[first < len(depth)]
