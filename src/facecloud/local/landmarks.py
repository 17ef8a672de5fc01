"""Landmarks from local curvature discontinuities: eye and mouth corners, lips (paper section 3).

The paper decides "the optimized eye corners and mouth corners" from local
curvature discontinuities and uses the matching partitions of two faces as
constraints at t0 and t1 (:mod:`facecloud.local.partition`). Here:

* :func:`face_frame`: ``forward`` toward the sensor, ``up`` = the camera's
  -y, ``left`` = the camera's +x (the subject's left, image right).
* :func:`detect_landmarks`: the nose tip is the most protruding point; the
  eye and mouth corners start at adult anthropometric offsets from it
  (:data:`PRIOR_MM`) and move to the most creased point nearby (the lid
  opening and the lip crease are concave, or border a hole); the mouth
  corners and outer eye corners then come from the openings the scan shows
  (:mod:`facecloud.local.fissure`). Accuracy: BENCHMARK.md, "Landmarks".
* :func:`load_landmarks` reads a landmark file (``MatchConfig.landmarks``),
  one mapping per keyframe, in that keyframe's input coordinates::

      {"keyframes": [{"nose_tip": [x, y, z], "mouth_left": [x, y, z], ...}, {...}]}

  (``{"source": {...}, "target": {...}}`` is accepted for a pair); missing
  names are detected instead.

Landmark names (the subject's anatomy, as in :mod:`facecloud.synthetic`):
``nose_tip``, ``eye_right_outer``, ``eye_right_inner``, ``eye_left_inner``,
``eye_left_outer``, ``mouth_right``, ``mouth_left``, ``lip_upper_inner``,
``lip_lower_inner`` (the lips' inner edges on the mid-line: the top and bottom
of an open mouth, together on a closed one).

Lengths are millimetres (:class:`~facecloud.config.LandmarkConfig`): an adult
face in mm, upright and seen from the front (head rotation up to ~20 degrees).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, median_spacing
from facecloud.config import LandmarkConfig
from facecloud.errors import InputError
from facecloud.local.fissure import Creases, fissure_corners

__all__ = [
    "LANDMARKS",
    "PRIOR_MM",
    "Landmarks",
    "detect_landmarks",
    "face_frame",
    "landmark_points",
    "load_landmarks",
]

LANDMARKS = (
    "nose_tip",
    "eye_right_outer",
    "eye_right_inner",
    "eye_left_inner",
    "eye_left_outer",
    "mouth_right",
    "mouth_left",
    "lip_upper_inner",
    "lip_lower_inner",
)

PRIOR_MM = {
    "eye_right_outer": (-45.0, 34.0),
    "eye_right_inner": (-16.0, 33.0),
    "eye_left_inner": (16.0, 33.0),
    "eye_left_outer": (45.0, 34.0),
    "mouth_right": (-26.0, -32.0),
    "mouth_left": (26.0, -32.0),
}
"""Adult anthropometric averages (Farkas): (lateral toward the subject's left, up) from the nose tip, mm."""


class Landmarks(dict):
    """name -> (3,) position, as :func:`detect_landmarks` found them.

    Parameters
    ----------
    marks : mapping or iterable of pairs
        ``name -> (3,) float64`` in the cloud's frame.
    observed : iterable of str
        See ``observed``.

    Attributes
    ----------
    observed : frozenset of str
        The names read off a fissure the scan shows (the rim of an open mouth or of
        the slit between the lips, an eye's opening); the others come from creases
        and anthropometric priors and are less reliable (the pipeline anchors the
        local motion only on observed mouth landmarks).
    """

    def __init__(self, marks=(), observed=()):
        super().__init__(marks)
        self.observed = frozenset(observed)


def face_frame(cloud: PointCloud) -> NDArray[np.float64]:
    """The face's axes ``left``, ``up``, ``forward`` in the cloud's frame.

    From the camera when the cloud has one (``T_cloud_camera``), otherwise the
    cloud is taken to be in a camera frame (OpenCV: x right, y down, z forward).
    ``forward`` points from the face toward the sensor.

    Parameters
    ----------
    cloud : PointCloud

    Returns
    -------
    (3, 3) float64
        Rows ``left`` (the camera's +x), ``up`` (its -y), ``forward`` (their cross
        product), unit vectors.
    """
    R = np.eye(3) if cloud.camera is None else cloud.camera.T_cloud_camera[:3, :3]
    left, up = R @ np.array([1.0, 0.0, 0.0]), R @ np.array([0.0, -1.0, 0.0])
    forward = np.cross(left, up)
    return np.stack([left, up, forward])


def detect_landmarks(
    cloud: PointCloud,
    config: LandmarkConfig | None = None,
    border: NDArray[np.bool_] | None = None,
    tree: cKDTree | None = None,
) -> Landmarks:
    """The 9 landmarks of a face scan with normals (:data:`LANDMARKS`).

    The nose tip is the most protruding point (smoothed over 12 neighbours)
    within ``config.central_mm`` of the scan's median point. The corners:

    1. start at :data:`PRIOR_MM` relative to the nose tip in the face frame
       (intercanthal width ~32 mm, biocular ~90 mm, mouth width ~52 mm) and
       move to the most creased point (lid opening, lip crease, hole border)
       within ``config.refine_mm`` of it, among the points at most
       ``config.behind_mm`` behind a plane fitted to that neighbourhood (not
       the eyeball or the mouth interior seen through the opening);
    2. then the openings the scan shows
       (:func:`facecloud.local.fissure.fissure_corners`): the mouth corners and
       outer eye corners from the rims of the mouth's and eyes' openings
       (``border``, default :func:`facecloud.preprocess.find_boundary`: holes
       and depth steps), followed outward along the concave crease; without a
       rim the corners of step 1 are followed along the lip crease. The
       inner eye corners are always those of step 1.

    The lips' inner edges: :func:`facecloud.local.fissure.lips_inner`.

    Parameters
    ----------
    cloud : PointCloud
        A face scan in mm, with normals (n >= 24 points).
    config : LandmarkConfig, optional
        ``central_mm``, ``refine_mm``, ``behind_mm``, ``crease_radius_mm`` and the
        fissure settings; default ``LandmarkConfig()``.
    border : (n,) bool, optional
        The scan's border points; default :func:`facecloud.preprocess.find_boundary`
        (depth jump 10 spacings).
    tree : scipy.spatial.cKDTree, optional
        A k-d tree of ``cloud.xyz``; built when not given.

    Returns
    -------
    Landmarks
        ``name -> (3,) float64`` in the cloud's frame, all 9 names; ``observed``
        names the landmarks read off a rim or hole the scan shows.

    Raises
    ------
    InputError
        The cloud has no normals or fewer than 24 points, or ``border`` is not ``(n,)``.
    """
    cfg = config or LandmarkConfig()
    if cloud.normals is None:
        raise InputError("landmark detection needs normals (run estimate_normals first)")
    xyz, nrm = cloud.xyz, cloud.normals
    F = face_frame(cloud)
    if len(xyz) < 24:
        raise InputError(f"landmark detection needs a face scan, got {len(xyz)} points")
    tree = cKDTree(xyz) if tree is None else tree
    spacing = median_spacing(xyz, tree)
    tip = _nose_tip(xyz, F, tree, cfg.central_mm)
    out = {"nose_tip": tip}
    rel = (xyz - tip) @ F.T  # lateral (subject's left +), up, toward sensor
    # crease depth (spacings below the neighbours' mean) and the score that also rewards a
    # hole's border, computed only at the points a landmark search looks at
    creases = Creases(xyz, nrm, tree, max(cfg.crease_radius_mm, 3.0 * spacing), spacing)
    score, crease = creases.score, creases.crease
    plane = cKDTree(rel[:, :2])
    chosen = _prior_corners(rel, plane, score, cfg)
    out |= {name: xyz[i] for name, i in chosen.items()}
    if border is None:
        from facecloud.preprocess import find_boundary

        border = find_boundary(cloud, depth_jump=10.0 * spacing, tree=tree)
    elif border.shape != (len(xyz),):
        raise InputError(f"border must be ({len(xyz)},) bool, got shape {border.shape}")
    found, seen = fissure_corners(
        xyz, rel, crease, np.asarray(border, bool), plane, spacing, chosen, cfg
    )
    out |= found
    return Landmarks({k: out[k] for k in LANDMARKS}, observed=seen)


def _prior_corners(
    rel: NDArray[np.float64], plane: cKDTree, score, cfg: LandmarkConfig
) -> dict[str, int]:
    """Point index of each corner: the scan point nearest its :data:`PRIOR_MM` offset, then
    the most creased skin point within ``cfg.refine_mm`` of it."""
    chosen: dict[str, int] = {}
    for name, (lat_mm, up_mm) in PRIOR_MM.items():
        _, i = plane.query([lat_mm, up_mm])
        near = np.asarray(plane.query_ball_point(rel[i, :2], cfg.refine_mm), np.intp)
        # skin only: not the eyeball or mouth interior seen through the opening
        near = near[_on_skin(rel[near], cfg.behind_mm)]
        i = near[int(np.argmax(score[near]))]
        chosen[name] = int(i)
    return chosen


def _nose_tip(
    xyz: NDArray[np.float64], F: NDArray[np.float64], tree: cKDTree, central_mm: float
) -> NDArray[np.float64]:
    """(3,) the most protruding point toward the sensor, smoothed over ~3 mm (12 neighbours).

    Only points within ``central_mm`` (lateral, up) of the scan's median point
    and among the most protruding 2 % of them can hold it.
    """
    centre = np.median(xyz, axis=0)
    local = (xyz - centre) @ F.T
    central = np.flatnonzero(np.linalg.norm(local[:, :2], axis=1) < central_mm)
    if len(central) == 0:
        central = np.arange(len(xyz))
    top = central[np.argsort(local[central, 2])[-max(50, len(central) // 50) :]]
    _, nb = tree.query(xyz[top], k=min(12, len(xyz)))
    nb = nb.reshape(len(top), -1)
    return xyz[nb[int(np.argmax(local[nb, 2].mean(axis=1)))]].mean(axis=0)


def _on_skin(rel: NDArray[np.float64], behind_mm: float) -> NDArray[np.bool_]:
    """(m,) bool: points (lateral, up, forward, mm) at most ``behind_mm`` behind their plane.

    A plane ``forward = a + b lateral + c up`` is fitted (twice, the second time
    without the points far behind the first) so that an eyeball or a mouth
    interior seen through the opening is not taken for the crease.
    """
    keep = np.ones(len(rel), dtype=bool)
    A = np.c_[np.ones(len(rel)), rel[:, :2]]
    for _ in range(2):
        if keep.sum() < 3:
            return np.ones(len(rel), dtype=bool)
        coef, *_ = np.linalg.lstsq(A[keep], rel[keep, 2], rcond=None)
        keep = rel[:, 2] - A @ coef >= -behind_mm
    return keep


def landmark_points(
    cloud: PointCloud,
    landmarks: dict[str, NDArray[np.float64]],
    names=LANDMARKS,
    tree: cKDTree | None = None,
) -> NDArray[np.intp]:
    """The index of the cloud's point that carries each landmark.

    The nearest point, except for the lips' inner edges: on a closed mouth the
    two lie together on the slit, so ``lip_upper_inner`` takes the nearest
    point at least half a spacing above it (in the face frame) and
    ``lip_lower_inner`` the nearest half a spacing below it, within 3
    spacings (else the nearest point); a point of the other lip would travel
    with the other lip.

    Parameters
    ----------
    cloud : PointCloud
        The scan.
    landmarks : dict
        ``name -> (3,)`` in the cloud's frame; must hold every name of ``names``.
    names : sequence of str
        The landmarks to place, in the order returned.
    tree : scipy.spatial.cKDTree, optional
        A k-d tree of ``cloud.xyz``; built when not given.

    Returns
    -------
    (len(names),) intp
    """
    tree = cKDTree(cloud.xyz) if tree is None else tree
    up_axis = face_frame(cloud)[1]
    reach = 3.0 * median_spacing(cloud.xyz, tree)
    out = []
    for name in names:
        p = np.asarray(landmarks[name], dtype=np.float64)
        _, i = tree.query(p)
        side = {"lip_upper_inner": 1.0, "lip_lower_inner": -1.0}.get(name)
        if side is not None:
            near = np.asarray(tree.query_ball_point(p, reach), dtype=np.intp)
            near = near[side * ((cloud.xyz[near] - p) @ up_axis) >= 0.5 * reach / 3.0]
            if len(near):
                i = near[np.argmin(np.linalg.norm(cloud.xyz[near] - p, axis=1))]
        out.append(int(i))
    return np.asarray(out, dtype=np.intp)


def load_landmarks(path: str | Path, n_keyframes: int) -> list[dict[str, NDArray[np.float64]]]:
    """Per-keyframe landmark mappings from a JSON file (see the module docstring).

    Parameters
    ----------
    path : str or path
        The JSON file: ``{"keyframes": [...]}`` or ``{"source": ..., "target": ...}``.
    n_keyframes : int
        How many keyframes it must hold.

    Returns
    -------
    list of dict
        Per keyframe ``name -> (3,) float64`` in that keyframe's input coordinates;
        only the names the file gives.

    Raises
    ------
    InputError
        Naming the file: it is missing, not valid JSON, not one of the two layouts,
        not ``n_keyframes`` keyframes, or holds an unknown name or a value that is
        not a list of 3 finite numbers.
    """
    path = Path(path)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("landmark file not found", path) from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid JSON: {exc}", path) from None
    if isinstance(data, dict) and "keyframes" in data:
        frames = data["keyframes"]
    elif isinstance(data, dict) and "source" in data and "target" in data:
        frames = [data["source"], data["target"]]
    else:
        raise InputError(
            'expected {"keyframes": [{...}, ...]} or {"source": {...}, "target": {...}}', path
        )
    if not isinstance(frames, list) or len(frames) != n_keyframes:
        raise InputError(
            f"expected landmarks for {n_keyframes} keyframes, got {len(frames) if isinstance(frames, list) else frames!r}",
            path,
        )
    out = []
    for i, frame in enumerate(frames):
        if not isinstance(frame, dict):
            raise InputError(f"keyframes[{i}] must be an object of name -> [x, y, z]", path)
        marks = {}
        for name, value in frame.items():
            if name not in LANDMARKS:
                raise InputError(
                    f"keyframes[{i}]: unknown landmark {name!r} (expected one of {', '.join(LANDMARKS)})",
                    path,
                )
            numbers = (
                isinstance(value, list)
                and len(value) == 3
                and all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)
            )
            arr = np.asarray(value, dtype=np.float64) if numbers else None
            if arr is None or not np.all(np.isfinite(arr)):
                raise InputError(
                    f"keyframes[{i}].{name} must be [x, y, z] numbers, got {value!r}", path
                )
            marks[name] = arr
        out.append(marks)
    return out
