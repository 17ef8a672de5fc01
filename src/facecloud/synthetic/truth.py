"""Ground truth of synthetic scans: scan pairs and sequences with random head motion between them.

:func:`scan_sequence` scans several expressions of one mesh from one fixed
camera, the head moving rigidly between scans, and returns for each
consecutive pair a :class:`PairTruth`: the true rigid motion, the true
correspondences both ways and which points the other scan can see.
:func:`write_truth` stores them for ``facecloud synth``.

All arrays are in mm, each scan's in its own camera frame (the camera is
fixed; the head moves).
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud._atomic import atomic_open
from facecloud.cloud import Camera, PointCloud, as_points, as_rng
from facecloud.errors import InputError
from facecloud.synthetic.face import Expression, FaceMesh, face_mesh
from facecloud.synthetic.raster import RenderBuffer, apply_transform, as_transform, as_triangles
from facecloud.synthetic.scanner import (
    default_face_pose,
    pose_in_front,
    scan_with_render,
    surface_points,
)

FaceInput = Expression | Mapping[str, float] | str | FaceMesh | ArrayLike | None
"""A face to scan: a procedural expression (Expression, mapping, preset name, None), a
:class:`FaceMesh`, or (V, 3) vertices of a mesh given with its triangles."""


def head_motion_transform(
    degrees: float, mm: float, centre: ArrayLike, rng: np.random.Generator | int | None = None
) -> NDArray[np.float64]:
    """A random rigid motion.

    Parameters
    ----------
    degrees : float
        Rotation by U(0, ``degrees``) about a random axis through ``centre``.
    mm : float
        Then a translation of U(0, ``mm``) in a random direction.
    centre : (3,) array_like
        In the frame the motion acts in.
    rng : numpy.random.Generator, int or None

    Returns
    -------
    (4, 4) float64
        Rigid, in that frame.
    """
    gen = as_rng(rng)
    axis = gen.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(gen.uniform(0.0, degrees))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    direction = gen.normal(size=3)
    direction /= np.linalg.norm(direction)
    t = direction * gen.uniform(0.0, mm)
    c = np.asarray(centre, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c - R @ c + t
    return T


@dataclass(frozen=True, eq=False)
class PairTruth:
    """Ground truth of a :func:`scan_pair`: source arrays in the source scan's (camera) frame,
    target arrays in the target scan's frame; mm.

    Attributes
    ----------
    T_target_source : (4, 4) float64
        The true head motion: maps source-scan coordinates of a rigid (skull) point to its
        target-scan coordinates.
    T_source_target : (4, 4) float64
        Its inverse.
    source_in_target : (n_source, 3) float64
        Where each source point's skin point is in the target scan (nan for outliers).
    target_in_source : (n_target, 3) float64
        Where each target point's skin point is in the source scan (nan for outliers).
    source_vertices, target_vertices : (V, 3) float64
        The two meshes in their scan frames.
    triangles : (F, 3) int64
        Shared topology.
    source_visible_in_target : (n_source,) bool
        True where the source point's skin point is seen by the target scan's sensor (inside
        the image, not occluded; the random holes do not count). False marks the paper's
        "blank" case from the other side: e.g. lips that an open mouth hides.
    target_visible_in_source : (n_target,) bool
        The same for target points: False for the inner mouth of an open-mouth target when
        the source mouth is shut.
    source_landmarks, target_landmarks : mapping of str -> (3,) float64
        Landmark positions in each scan's frame (empty for meshes without landmarks).
    """

    T_target_source: NDArray[np.float64]
    T_source_target: NDArray[np.float64]
    source_in_target: NDArray[np.float64]
    target_in_source: NDArray[np.float64]
    source_vertices: NDArray[np.float64]
    target_vertices: NDArray[np.float64]
    triangles: NDArray[np.int64]
    source_visible_in_target: NDArray[np.bool_]
    target_visible_in_source: NDArray[np.bool_]
    source_landmarks: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    target_landmarks: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, NDArray[Any]]:
        """Plain arrays: every field, landmarks as ``source_landmark_<name>`` /
        ``target_landmark_<name>`` (3,).
        """
        out: dict[str, NDArray[Any]] = {
            f.name: np.asarray(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if not f.name.endswith("_landmarks")
        }
        for side in ("source", "target"):
            for name, p in getattr(self, f"{side}_landmarks").items():
                out[f"{side}_landmark_{name}"] = np.asarray(p)
        return out

    def correspondence_error(self, predicted_source_in_target: ArrayLike) -> NDArray[np.float64]:
        """Distance from predicted to true target positions.

        Parameters
        ----------
        predicted_source_in_target : (n_source, 3) array_like
            Target frame, mm.

        Returns
        -------
        (n_source,) float64
            mm; nan for outliers.

        Raises
        ------
        InputError
            Another number of rows.
        """
        p = as_points(predicted_source_in_target, "predicted_source_in_target")
        if len(p) != len(self.source_in_target):
            raise InputError(
                f"predicted has {len(p)} rows, the source scan has {len(self.source_in_target)} points"
            )
        return np.linalg.norm(p - self.source_in_target, axis=1)


def _visible(ri: RenderBuffer, points: NDArray[np.float64], tol: float = 1.5) -> NDArray[np.bool_]:
    """(n,) True where camera-frame ``points`` are what the range image saw: the depth of a pixel
    in the 3 x 3 block around the projection is within ``tol`` mm of the point's depth."""
    cam = ri.camera
    out = np.zeros(len(points), bool)
    ok = np.all(np.isfinite(points), axis=1) & (points[:, 2] > 0)
    p = points[ok]
    col = np.rint(cam.fx * p[:, 0] / p[:, 2] + cam.cx).astype(np.int64)
    row = np.rint(cam.fy * p[:, 1] / p[:, 2] + cam.cy).astype(np.int64)
    best = np.full(len(p), np.inf)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r, c = row + dr, col + dc
            inside = (r >= 0) & (r < cam.height) & (c >= 0) & (c < cam.width)
            d = np.full(len(p), np.nan)
            d[inside] = ri.depth[r[inside], c[inside]]
            best = np.fmin(best, np.abs(d - p[:, 2]))
    out[np.flatnonzero(ok)] = best < tol
    return out


def scan_sequence(
    faces: list[FaceInput] | tuple[FaceInput, ...],
    triangles: ArrayLike | None = None,
    *,
    head_motion: tuple[float, float] | ArrayLike = (5.0, 10.0),
    rng: np.random.Generator | int | None = None,
    camera: Camera | None = None,
    T_camera_mesh: ArrayLike | None = None,
    head_centre: ArrayLike | None = None,
    colors: ArrayLike | None = None,
    landmarks: Mapping[str, int] | None = None,
    resolution: int = 240,
    noise: float = 0.15,
    outlier_fraction: float = 0.003,
    holes: int = 2,
    max_incidence: float | None = None,
) -> tuple[list[PointCloud], list[PairTruth]]:
    """Scan several expressions of one face, the head moving rigidly between scans.

    Parameters
    ----------
    faces : sequence
        Two or more: expressions of the procedural face (:class:`Expression`, mapping,
        preset name, None) or :class:`FaceMesh` objects; or (V, 3) vertex arrays of a real
        mesh, all sharing ``triangles`` (Spacetime Faces, ICT-FaceKit in mm).
    triangles : (F, 3) array_like of int, optional
        Needed with vertex arrays.
    head_motion : (degrees, mm), (4, 4) array_like or list of them
        (degrees, mm): every scan after the first gets its own random motion away from the
        first scan's head pose (rotation up to ``degrees`` about a random axis through the
        head centre, translation up to ``mm``); or a list of 4x4 camera-frame motions, one per
        later scan; or one 4x4 when there are two faces. (0, 0) keeps the head still.
    rng : numpy.random.Generator, int or None
    camera : Camera, optional
        Default :func:`default_camera`.
    T_camera_mesh : (4, 4) array_like, optional
        The first scan's head pose (default :func:`default_face_pose` for the procedural
        face, ``pose_in_front(vertices)`` for arrays, which faces ICT-FaceKit (y up) and
        Spacetime Faces (a capture frame) toward the camera; pass
        ``pose_in_front(v, roll=90)`` to stand Spacetime upright).
    head_centre : (3,) array_like, optional
        Mesh-frame rotation centre (default: the face frame's origin for the procedural face;
        the first mesh's centroid pushed 80 mm away from the camera for arrays).
    colors : (V, 3) array_like, optional
        For arrays, in [0, 1].
    landmarks : mapping of str -> int, optional
        Vertex indices, for arrays (the procedural face has its own).
    resolution : int
        Of the procedural face (:func:`face_mesh`).
    noise, outlier_fraction, holes, max_incidence
        As in :func:`scan`.

    Returns
    -------
    clouds : list of PointCloud
        All in the same fixed camera's frame (mm).
    truths : list of PairTruth
        ``truths[k]`` relates ``clouds[k]`` (source) to ``clouds[k + 1]`` (target).

    Raises
    ------
    InputError
        Fewer than two faces, an argument out of its range, bad arrays or motions.
    """
    gen = as_rng(rng)
    if not (noise >= 0 and math.isfinite(noise)):
        raise InputError(f"noise must be a finite std >= 0 (mm), got {noise}")
    if not (0.0 <= outlier_fraction <= 0.5):
        raise InputError(f"outlier_fraction must lie in [0, 0.5], got {outlier_fraction}")
    if len(faces) < 2:
        raise InputError(f"need at least two faces to scan, got {len(faces)}")
    seq = _placed_meshes(
        faces, triangles, T_camera_mesh, head_centre, colors, landmarks, resolution
    )
    n_later = len(faces) - 1
    Ms = [np.eye(4), *_head_motions(head_motion, n_later, seq.centre, gen)]
    clouds, images, cams = [], [], []
    options = (camera, noise, outlier_fraction, int(holes), gen, max_incidence)
    for V, M in zip(seq.vertices, Ms, strict=True):
        T = M @ seq.pose
        cloud, ri = scan_with_render(V, seq.triangles, seq.colors, T, *options)
        clouds.append(cloud)
        images.append(ri)
        cams.append(apply_transform(T, V))
    truths = [
        _pair_truth(
            (clouds[k], clouds[k + 1]),
            (images[k], images[k + 1]),
            (cams[k], cams[k + 1]),
            Ms[k + 1] @ np.linalg.inv(Ms[k]),
            seq.triangles,
            seq.landmarks,
        )
        for k in range(n_later)
    ]
    return clouds, truths


class _Placed(NamedTuple):
    """The meshes of a sequence, checked: (V, 3) vertices per face in the mesh frame, shared
    (F, 3) triangles, colours, landmarks, the first scan's ``T_camera_mesh`` and the head
    centre in the camera frame."""

    vertices: list[NDArray[np.float64]]
    triangles: NDArray[np.int64]
    colors: ArrayLike | None
    landmarks: dict[str, int]
    pose: NDArray[np.float64]
    centre: NDArray[np.float64]


def _placed_meshes(
    faces: list[FaceInput] | tuple[FaceInput, ...],
    triangles: ArrayLike | None,
    T_camera_mesh: ArrayLike | None,
    head_centre: ArrayLike | None,
    colors: ArrayLike | None,
    landmarks: Mapping[str, int] | None,
    resolution: int,
) -> _Placed:
    """:func:`scan_sequence`'s faces as meshes with their defaults (see there): all procedural
    (built at ``resolution``, one topology) or all vertex arrays sharing ``triangles``."""

    def as_mesh(x: FaceInput) -> FaceMesh | None:
        if isinstance(x, FaceMesh):
            return x
        if x is None or isinstance(x, Expression | Mapping | str):
            return face_mesh(x, resolution=resolution)
        return None

    meshes = [as_mesh(f) for f in faces]
    procedural = [m is not None for m in meshes]
    if any(procedural) and not all(procedural):
        raise InputError("faces must all be procedural faces or all be vertex arrays")
    if all(procedural):
        tri = meshes[0].triangles
        for m in meshes[1:]:
            if m.triangles.shape != tri.shape or not np.array_equal(m.triangles, tri):
                raise InputError("the FaceMesh objects have different topology (resolution)")
        Vs = [m.vertices for m in meshes]
        col = meshes[0].colors if colors is None else colors
        lm = dict(meshes[0].landmarks) if landmarks is None else dict(landmarks)
        P = (
            default_face_pose()
            if T_camera_mesh is None
            else as_transform(T_camera_mesh, "T_camera_mesh")
        )
        centre_mesh = np.zeros(3) if head_centre is None else np.asarray(head_centre, float)
        centre = apply_transform(P, centre_mesh[None])[0]
        return _Placed(Vs, tri, col, lm, P, centre)
    if triangles is None:
        raise InputError("scanning vertex arrays needs their shared triangles")
    Vs = [as_points(f, f"vertices of face {k}") for k, f in enumerate(faces)]
    for k, V in enumerate(Vs[1:], 1):
        if V.shape != Vs[0].shape:
            raise InputError(f"face {k} has vertices {V.shape}, face 0 has {Vs[0].shape}")
    tri = as_triangles(triangles, len(Vs[0]))
    lm = {} if landmarks is None else dict(landmarks)
    P = (
        pose_in_front(Vs[0])
        if T_camera_mesh is None
        else as_transform(T_camera_mesh, "T_camera_mesh")
    )
    if head_centre is None:
        centre = apply_transform(P, Vs[0].mean(axis=0)[None])[0]
        centre = centre + 80.0 * centre / np.linalg.norm(centre)
    else:
        centre = apply_transform(P, np.asarray(head_centre, float)[None])[0]
    return _Placed(Vs, tri, colors, lm, P, centre)


def _head_motions(
    head_motion: tuple[float, float] | ArrayLike,
    n_later: int,
    centre: NDArray[np.float64],
    gen: np.random.Generator,
) -> list[NDArray[np.float64]]:
    """The ``n_later`` camera-frame head motions of :func:`scan_sequence`'s later scans: random
    ones about ``centre`` for ``(degrees, mm)``, else the given 4x4 transform(s)."""
    hm = np.asarray(head_motion, dtype=np.float64)
    if hm.shape == (2,):
        motions = [
            head_motion_transform(float(hm[0]), float(hm[1]), centre, gen) for _ in range(n_later)
        ]
    elif hm.shape == (4, 4) and n_later == 1:
        motions = [hm]
    elif hm.shape == (n_later, 4, 4):
        motions = list(hm)
    else:
        raise InputError(
            f"head_motion must be (degrees, mm), or {n_later} 4x4 transform(s), got shape {hm.shape}"
        )
    return [as_transform(M, "head_motion") for M in motions]


def _pair_truth(
    clouds: tuple[PointCloud, PointCloud],
    images: tuple[RenderBuffer, RenderBuffer],
    cams: tuple[NDArray[np.float64], NDArray[np.float64]],
    M: NDArray[np.float64],
    tri: NDArray[np.int64],
    lm: Mapping[str, int],
) -> PairTruth:
    """The :class:`PairTruth` of a (source, target) pair of scans: their clouds, the render
    buffers they were scanned from, their meshes' camera-frame vertices, the head motion ``M``
    (``T_target_source``), the shared triangles and the landmark vertex indices."""
    src, tgt = clouds
    Vs_cam, Vt_cam = cams
    s_in_t = surface_points(
        Vt_cam, tri, src.attributes["face_index"], src.attributes["barycentric"]
    )
    t_in_s = surface_points(
        Vs_cam, tri, tgt.attributes["face_index"], tgt.attributes["barycentric"]
    )
    return PairTruth(
        T_target_source=M,
        T_source_target=np.linalg.inv(M),
        source_in_target=s_in_t,
        target_in_source=t_in_s,
        source_vertices=Vs_cam,
        target_vertices=Vt_cam,
        triangles=tri,
        source_visible_in_target=_visible(images[1], s_in_t),
        target_visible_in_source=_visible(images[0], t_in_s),
        source_landmarks={n: Vs_cam[i].copy() for n, i in lm.items()},
        target_landmarks={n: Vt_cam[i].copy() for n, i in lm.items()},
    )


def scan_pair(
    source: FaceInput,
    target: FaceInput,
    triangles: ArrayLike | None = None,
    *,
    head_motion: tuple[float, float] | ArrayLike = (5.0, 10.0),
    rng: np.random.Generator | int | None = None,
    camera: Camera | None = None,
    T_camera_mesh: ArrayLike | None = None,
    head_centre: ArrayLike | None = None,
    colors: ArrayLike | None = None,
    landmarks: Mapping[str, int] | None = None,
    resolution: int = 240,
    noise: float = 0.15,
    outlier_fraction: float = 0.003,
    holes: int = 2,
    max_incidence: float | None = None,
) -> tuple[PointCloud, PointCloud, PairTruth]:
    """Scan two expressions of one face, the head moved rigidly between them.

    Parameters
    ----------
    source, target
        As the faces of :func:`scan_sequence` (procedural expressions or FaceMesh objects, or
        two vertex arrays with ``triangles``).
    head_motion : (degrees, mm) or (4, 4) array_like
        A random motion (rotation up to ``degrees`` about a random axis through the head
        centre, translation up to ``mm``), or a 4x4 ``T_target_source`` in the camera frame.
    T_camera_mesh : (4, 4) array_like, optional
        The source's pose; the target is at ``T_target_source @ T_camera_mesh``.
    triangles, rng, camera, head_centre, colors, landmarks, resolution
        As for :func:`scan_sequence`.
    noise, outlier_fraction, holes, max_incidence
        As for :func:`scan`.

    Returns
    -------
    source_cloud, target_cloud : PointCloud
        Both in the same fixed camera's frame (mm).
    truth : PairTruth
        Swap the roles with ``truth.target_in_source`` and ``truth.T_source_target``.

    Raises
    ------
    InputError
        As for :func:`scan_sequence`.
    """
    clouds, truths = scan_sequence(
        [source, target],
        triangles,
        head_motion=head_motion,
        rng=rng,
        camera=camera,
        T_camera_mesh=T_camera_mesh,
        head_centre=head_centre,
        colors=colors,
        landmarks=landmarks,
        resolution=resolution,
        noise=noise,
        outlier_fraction=outlier_fraction,
        holes=holes,
        max_incidence=max_incidence,
    )
    return clouds[0], clouds[1], truths[0]


def write_truth(path: str | PathLike[str], truths: Sequence[PairTruth]) -> Path:
    """Write the truths of one :func:`scan_sequence` to an uncompressed ``.npz``, atomically.

    Parameters
    ----------
    path : path
    truths : sequence of PairTruth
        ``truths[k]`` relating scan k to k + 1.

    Returns
    -------
    Path
        ``path``. Arrays: ``triangles``; ``scan<k>_vertices`` each scan's mesh in its camera
        frame; and for each pair k the other arrays of :meth:`PairTruth.to_dict` prefixed
        ``pair<k>_`` (``T_target_source``, ``source_in_target``, ``target_in_source``,
        visibility, ``source_landmark_<name>``, ...).

    Raises
    ------
    InputError
        No truths.
    """
    if not truths:
        raise InputError("no scan pairs: the truth needs at least two scans", path)
    arrays = {}
    for k, t in enumerate(truths):
        pair = t.to_dict()
        arrays["triangles"] = pair.pop("triangles")
        arrays[f"scan{k}_vertices"] = pair.pop("source_vertices")
        arrays[f"scan{k + 1}_vertices"] = pair.pop("target_vertices")
        arrays.update({f"pair{k}_{name}": v for name, v in pair.items()})
    with atomic_open(path, "wb") as f:
        np.savez(f, **arrays)
    return Path(path)
