"""The virtual range scanner: place a mesh before the camera, scan it with noise, holes and
outliers, and say where each scanned point lies on the mesh.

Every cloud :func:`scan` returns is in its camera's frame (OpenCV: x right,
y down, z forward, sensor at the origin; ``camera.T_cloud_camera`` is the
identity), in mm, one point per hit pixel in row-major pixel order. Its
``face_index`` / ``barycentric`` attributes name the skin point each pixel
saw, so :func:`surface_points` can place it on any other expression of the
same mesh (ground-truth correspondence) and :func:`true_normals` give its
exact normal.

``T_camera_mesh`` maps mesh-frame vertices into the camera frame
(``p_camera = R @ p_mesh + t``): :func:`default_face_pose` for the procedural
face, :func:`pose_in_front` for other meshes.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.cloud import Camera, PointCloud, as_points, as_rng
from facecloud.errors import InputError
from facecloud.synthetic.face import FaceMesh
from facecloud.synthetic.raster import (
    RenderBuffer,
    apply_transform,
    as_transform,
    as_triangles,
    render_range_image,
)
from facecloud.synthetic.shape import FACE_CENTRE


def default_face_pose(distance: float = 1500.0) -> NDArray[np.float64]:
    """``T_camera_mesh`` of the procedural face: upright, looking at the camera, centred on the
    optical axis.

    Parameters
    ----------
    distance : float
        mm from the sensor to the face's vertex centroid (the nose tip ~40 mm nearer).

    Returns
    -------
    (4, 4) float64
        Face frame (y up, z toward the viewer) -> camera frame (y down, z forward): a
        180-degree turn about x and a translation.
    """
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    cx, cy, cz = FACE_CENTRE
    T[:3, 3] = (-cx, cy, distance + cz)
    return T


def pose_in_front(
    vertices: ArrayLike,
    distance: float = 1500.0,
    *,
    frame: Literal["auto", "y_up", "camera"] = "auto",
    roll: float = 0.0,
) -> NDArray[np.float64]:
    """A ``T_camera_mesh`` that puts the mesh's vertex centroid at (0, 0, ``distance``).

    Parameters
    ----------
    vertices : (V, 3) array_like
        The mesh, its own frame and unit.
    distance : float
        In the mesh's unit.
    frame : {"auto", "y_up", "camera"}
        How the mesh is oriented. ``"y_up"`` (ICT-FaceKit, the procedural face): y up, the
        face looking toward +z; it is turned 180 degrees about x. ``"camera"`` (Spacetime
        Faces): already a camera frame with the face looking toward -z; only translated (and
        rolled). ``"auto"``: "camera" when the centroid is more than 300 units in front of the
        origin (a capture frame), else "y_up" (a model centred near its origin).
    roll : float
        Degrees about the optical axis, applied last; positive turns the image x axis toward
        y (clockwise on screen). The Spacetime Faces meshes lie on their side (chin toward
        +x): ``frame="camera", roll=90`` stands them upright.

    Returns
    -------
    (4, 4) float64
        Rigid, mesh frame -> camera frame.

    Raises
    ------
    InputError
        Bad vertices or an unknown ``frame``.
    """
    v = as_points(vertices, "vertices")
    if frame == "auto":
        frame = "camera" if v.mean(axis=0)[2] > 300.0 else "y_up"
    if frame == "y_up":
        R = np.diag([1.0, -1.0, -1.0])
    elif frame == "camera":
        R = np.eye(3)
    else:
        raise InputError(f"frame must be 'auto', 'y_up' or 'camera', got {frame!r}")
    a = math.radians(roll)
    Rz = np.array(
        [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
    )
    R = Rz @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([0.0, 0.0, distance]) - R @ v.mean(axis=0)
    return T


def surface_points(
    vertices: ArrayLike, triangles: ArrayLike, face_index: ArrayLike, barycentric: ArrayLike
) -> NDArray[np.float64]:
    """The points given by (triangle, barycentric) on a mesh with these vertices.

    Parameters
    ----------
    vertices : (V, 3) array_like
        Pass another expression's vertices (same topology) to find where each scanned skin
        point went, in that mesh's frame.
    triangles : (F, 3) array_like of int
    face_index : (n,) array_like of int
        Triangle per point; < 0 for none (outliers, no hit).
    barycentric : (n, 3) array_like

    Returns
    -------
    (n, 3) float64
        In the vertices' frame and unit; rows with ``face_index`` < 0 are nan.

    Raises
    ------
    InputError
        Shapes that disagree, or a triangle index out of range.
    """
    V = as_points(vertices, "vertices")
    tri = as_triangles(triangles, len(V))
    fi = np.asarray(face_index, dtype=np.int64).ravel()
    bc = as_points(barycentric, "barycentric")
    if len(bc) != len(fi):
        raise InputError(f"barycentric has {len(bc)} rows but face_index has {len(fi)}")
    if fi.size and fi.max() >= len(tri):
        raise InputError(f"face_index refers to triangle {fi.max()} but the mesh has {len(tri)}")
    ok = fi >= 0
    out = np.full((len(fi), 3), np.nan)
    out[ok] = np.einsum("nk,nkc->nc", bc[ok], V[tri[fi[ok]]])
    return out


def _vertex_normals(V: NDArray[np.float64], tri: NDArray[np.int64]) -> NDArray[np.float64]:
    fn = np.cross(V[tri[:, 1]] - V[tri[:, 0]], V[tri[:, 2]] - V[tri[:, 0]])  # area-weighted
    idx = tri.T.ravel()
    vn = np.column_stack(
        [np.bincount(idx, np.tile(fn[:, c], 3), minlength=len(V)) for c in range(3)]
    )
    n = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, n, out=np.zeros_like(vn), where=n > 0)


def true_normals(
    vertices: ArrayLike,
    triangles: ArrayLike,
    face_index: ArrayLike,
    barycentric: ArrayLike,
    *,
    smooth: bool = True,
    viewpoint: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Unit surface normals at the given (triangle, barycentric) points.

    Parameters
    ----------
    vertices, triangles, face_index, barycentric
        As for :func:`surface_points`.
    smooth : bool
        Interpolate area-weighted vertex normals (True) or use the flat triangle normal.
    viewpoint : (3,) array_like, optional
        Normals are flipped to face it (e.g. the sensor at the origin of the camera frame,
        with camera-frame vertices). Otherwise their sign follows the triangle winding
        (outward for the procedural face).

    Returns
    -------
    (n, 3) float64
        In the vertices' frame; rows with ``face_index`` < 0 are nan.

    Raises
    ------
    InputError
        Bad vertices or triangles.
    """
    V = as_points(vertices, "vertices")
    tri = as_triangles(triangles, len(V))
    fi = np.asarray(face_index, dtype=np.int64).ravel()
    bc = as_points(barycentric, "barycentric")
    ok = fi >= 0
    out = np.full((len(fi), 3), np.nan)
    t = tri[fi[ok]]
    if smooth:
        vn = _vertex_normals(V, tri)
        n = np.einsum("nk,nkc->nc", bc[ok], vn[t])
    else:
        n = np.cross(V[t[:, 1]] - V[t[:, 0]], V[t[:, 2]] - V[t[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-300, None)
    if viewpoint is not None:
        p = np.einsum("nk,nkc->nc", bc[ok], V[t])
        flip = np.einsum("nc,nc->n", n, np.asarray(viewpoint, dtype=np.float64) - p) < 0
        n[flip] *= -1.0
    out[ok] = n
    return out


def _cut_holes(valid: NDArray[np.bool_], holes: int, rng: np.random.Generator) -> NDArray[np.bool_]:
    """Remove ``holes`` random blobs (radius 2.5-6 px, wobbly outline) from the valid mask."""
    _H, W = valid.shape
    keep = valid.copy()
    rows, cols = np.indices(valid.shape)
    for _ in range(holes):
        cand = np.flatnonzero(keep)
        if len(cand) == 0:
            break
        c = cand[rng.integers(len(cand))]
        r0, c0 = divmod(int(c), W)
        radius = rng.uniform(2.5, 6.0)
        phase, k = rng.uniform(0, 2 * np.pi), rng.integers(2, 5)
        dr, dc = rows - r0, cols - c0
        ang = np.arctan2(dr, dc)
        reach = radius * (1.0 + 0.15 * np.sin(k * ang + phase))
        keep &= (dr * dr + dc * dc) > reach * reach
    return keep


def _unpack_mesh(
    mesh_or_vertices: FaceMesh | ArrayLike,
    triangles: ArrayLike | None,
    colors: ArrayLike | None,
    T_camera_mesh: ArrayLike | None,
) -> tuple[NDArray[np.float64], NDArray[np.int64], ArrayLike | None, NDArray[np.float64]]:
    """(vertices, triangles, colours, T_camera_mesh) of :func:`scan`'s mesh argument, checked:
    a FaceMesh brings its own triangles, colours and :func:`default_face_pose`."""
    if isinstance(mesh_or_vertices, FaceMesh):
        m = mesh_or_vertices
        V, tri = m.vertices, m.triangles
        col = m.colors if colors is None else colors
        T = default_face_pose() if T_camera_mesh is None else T_camera_mesh
    else:
        if triangles is None:
            raise InputError("scan of a vertex array needs triangles (or pass a FaceMesh)")
        V, tri, col, T = mesh_or_vertices, triangles, colors, T_camera_mesh
    V = as_points(V, "vertices")
    return V, as_triangles(tri, len(V)), col, as_transform(T, "T_camera_mesh")


def scan(
    mesh_or_vertices: FaceMesh | ArrayLike,
    triangles: ArrayLike | None = None,
    *,
    camera: Camera | None = None,
    T_camera_mesh: ArrayLike | None = None,
    noise: float = 0.15,
    outlier_fraction: float = 0.003,
    holes: int = 2,
    max_incidence: float | None = None,
    rng: np.random.Generator | int | None = None,
    colors: ArrayLike | None = None,
) -> PointCloud:
    """A virtual range scan of a mesh: one point per hit pixel, in the camera frame (mm).

    Parameters
    ----------
    mesh_or_vertices : FaceMesh or (V, 3) array_like
        A :class:`FaceMesh` (placed by :func:`default_face_pose` unless ``T_camera_mesh`` is
        given) or vertices with ``triangles`` (placed by ``T_camera_mesh``, default identity).
    triangles : (F, 3) array_like of int, optional
        Needed with vertices.
    camera : Camera, optional
        Default :func:`default_camera`.
    T_camera_mesh : (4, 4) array_like, optional
        Mesh frame -> camera frame.
    noise : float
        Std (mm) of Gaussian noise along each pixel's viewing ray, >= 0.
    outlier_fraction : float
        In [0, 0.5]: about this fraction of the points is replaced by outliers floating
        4-40 mm in front of or behind the surface along the same ray (``outlier`` attribute
        True, ``face_index`` -1).
    holes : int
        Number of small random blobs of pixels removed, >= 0.
    max_incidence : float, optional
        Degrees in (0, 90]: pixels whose surface is seen at a larger angle from its normal
        are dropped, like a real scanner's grazing-angle dropouts (ragged silhouettes,
        missing nose sides). Default: keep all.
    rng : numpy.random.Generator, int or None
        The randomness.
    colors : (V, 3) array_like, optional
        With vertices: in [0, 1] (a FaceMesh brings its own).

    Returns
    -------
    PointCloud
        ``camera`` (identity pose), ``colors`` when the mesh has colours, and attributes
        ``pixel`` (n, 2) int32 (row, col), ``face_index`` (n,) int64, ``barycentric`` (n, 3)
        float64 and ``outlier`` (n,) bool. Points are in row-major pixel order. With noise=0
        and no outliers each point equals :func:`surface_points` of the scanned mesh's
        camera-frame vertices.

    Raises
    ------
    InputError
        Any argument out of its range, vertices without triangles, bad arrays.
    """
    if not (noise >= 0 and math.isfinite(noise)):
        raise InputError(f"noise must be a finite std >= 0 (mm), got {noise}")
    if not (0.0 <= outlier_fraction <= 0.5):
        raise InputError(f"outlier_fraction must lie in [0, 0.5], got {outlier_fraction}")
    if holes < 0:
        raise InputError(f"holes must be >= 0, got {holes}")
    gen = as_rng(rng)
    V, tri, col, T = _unpack_mesh(mesh_or_vertices, triangles, colors, T_camera_mesh)
    return scan_with_render(
        V, tri, col, T, camera, noise, outlier_fraction, int(holes), gen, max_incidence
    )[0]


def scan_with_render(
    V: NDArray[np.float64],
    tri: NDArray[np.int64],
    col: ArrayLike | None,
    T: NDArray[np.float64],
    camera: Camera | None,
    noise: float,
    outlier_fraction: float,
    holes: int,
    gen: np.random.Generator,
    max_incidence: float | None = None,
) -> tuple[PointCloud, RenderBuffer]:
    """:func:`scan` of checked arrays, also returning the buffer it scanned.

    Parameters
    ----------
    V : (V, 3) float64
        Vertices.
    tri : (F, 3) int64
        Triangles.
    col : (V, 3) array_like or None
        Colours in [0, 1].
    T : (4, 4) float64
        ``T_camera_mesh``.
    camera, noise, outlier_fraction, holes, max_incidence
        As for :func:`scan`.
    gen : numpy.random.Generator
        Drawn from in this order: holes, noise, outliers.

    Returns
    -------
    cloud : PointCloud
        As :func:`scan` returns it.
    buffer : RenderBuffer
        What was scanned, before holes, noise and outliers.

    Raises
    ------
    InputError
        ``max_incidence`` outside (0, 90], and as for :func:`render_range_image`.
    """
    ri = render_range_image(V, tri, camera, colors=col, T_camera_mesh=T)
    cam = ri.camera
    valid = ri.valid
    if max_incidence is not None:
        valid = _facing(ri, apply_transform(T, V), tri, max_incidence)
    keep = _cut_holes(valid, holes, gen)
    rows, cols = np.nonzero(keep)
    z = ri.depth[rows, cols]
    ray = np.column_stack([(cols - cam.cx) / cam.fx, (rows - cam.cy) / cam.fy, np.ones(len(z))])
    xyz = ray * z[:, None]
    unit = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    n = len(xyz)
    if noise > 0:
        xyz = xyz + unit * gen.normal(0.0, noise, n)[:, None]
    face = ri.face_index[rows, cols].copy()
    bary = ri.barycentric[rows, cols].copy()
    outlier = np.zeros(n, bool)
    n_out = round(outlier_fraction * n)
    if n_out:
        idx = gen.choice(n, size=n_out, replace=False)
        offset = gen.uniform(4.0, 40.0, n_out) * gen.choice([-1.0, 1.0], n_out)
        xyz[idx] += unit[idx] * offset[:, None]
        outlier[idx] = True
        face[idx] = -1
        bary[idx] = 0.0
    cloud = PointCloud(
        xyz=xyz,
        colors=None if ri.color is None else ri.color[rows, cols],
        attributes={
            "pixel": np.column_stack([rows, cols]).astype(np.int32),
            "face_index": face,
            "barycentric": bary,
            "outlier": outlier,
        },
        camera=cam,
    )
    return cloud, ri


def _facing(
    ri: RenderBuffer, Vc: NDArray[np.float64], tri: NDArray[np.int64], max_incidence: float
) -> NDArray[np.bool_]:
    """(H, W) the hit pixels whose triangle (camera-frame vertices ``Vc``) is seen at most
    ``max_incidence`` degrees (in (0, 90], else :class:`InputError`) from its normal."""
    if not (0.0 < max_incidence <= 90.0):
        raise InputError(f"max_incidence must be in (0, 90] degrees, got {max_incidence}")
    valid = ri.valid
    fi = ri.face_index[valid]
    t = tri[fi]
    n = np.cross(Vc[t[:, 1]] - Vc[t[:, 0]], Vc[t[:, 2]] - Vc[t[:, 0]])
    p = ri.points()[valid]
    cos = np.abs(np.einsum("nc,nc->n", n, p)) / (
        np.linalg.norm(n, axis=1) * np.linalg.norm(p, axis=1)
    ).clip(1e-300, None)
    valid = valid.copy()
    valid[valid] = cos >= math.cos(math.radians(max_incidence))
    return valid
