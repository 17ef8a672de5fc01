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
    optical axis with its vertex centroid ``distance`` mm away (the nose tip ~40 mm nearer).

    Face frame (y up, z toward the viewer) -> camera frame (y down, z forward) is a
    180-degree turn about x.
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

    frame : how the mesh is oriented. ``"y_up"`` (ICT-FaceKit, the procedural
        face): y up, the face looking toward +z; it is turned 180 degrees about
        x. ``"camera"`` (Spacetime Faces): already a camera frame with the face
        looking toward -z; only translated (and rolled). ``"auto"``: "camera"
        when the centroid is more than 300 units in front of the origin (a
        capture frame), else "y_up" (a model centred near its origin).
    roll : degrees about the optical axis, applied last; positive turns the
        image x axis toward y (clockwise on screen). The Spacetime Faces meshes
        lie on their side (chin toward +x): ``frame="camera", roll=90`` stands
        them upright.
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
    """(n, 3) the points given by (triangle, barycentric) on a mesh with these vertices.

    Pass another expression's vertices (same topology) to find where each
    scanned skin point went, in that mesh's frame. Rows with ``face_index`` < 0
    (outliers, no hit) are nan.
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
    """(n, 3) unit surface normals at the given (triangle, barycentric) points.

    smooth : interpolate area-weighted vertex normals (True) or use the flat
        triangle normal (False).
    viewpoint : (3,) if given, normals are flipped to face it (e.g. the sensor
        at the origin of the camera frame, with camera-frame vertices).
        Otherwise their sign follows the triangle winding (outward for the
        procedural face). Rows with ``face_index`` < 0 are nan.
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

    mesh_or_vertices : a :class:`FaceMesh` (placed by :func:`default_face_pose`
        unless ``T_camera_mesh`` is given) or (V, 3) vertices with ``triangles``
        (placed by ``T_camera_mesh``, default identity).
    noise : std (mm) of Gaussian noise along each pixel's viewing ray.
    outlier_fraction : about this fraction of the points is replaced by
        outliers floating 4-40 mm in front of or behind the surface along the
        same ray (``outlier`` attribute True, ``face_index`` -1).
    holes : number of small random blobs of pixels removed.
    max_incidence : if given (degrees), pixels whose surface is seen at a larger
        angle from its normal are dropped, like a real scanner's grazing-angle
        dropouts (ragged silhouettes, missing nose sides). Default: keep all.
    rng : the randomness (Generator, seed or None).

    The cloud carries ``camera`` (identity pose), ``colors`` when the mesh has
    colours, and attributes ``pixel`` (n, 2) int32 (row, col), ``face_index``
    (n,) int64, ``barycentric`` (n, 3) float64 and ``outlier`` (n,) bool.
    Points are in row-major pixel order. With noise=0 and no outliers each
    point equals :func:`surface_points` of the scanned mesh's camera-frame
    vertices.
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
    """:func:`scan` of checked arrays (vertices ``V``, triangles ``tri``, colours ``col``,
    ``T_camera_mesh`` ``T``), also returning the :class:`RenderBuffer` it scanned (before
    holes, noise and outliers). Draws from ``gen`` in this order: holes, noise, outliers."""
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
