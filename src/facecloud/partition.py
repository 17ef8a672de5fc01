"""Stage 5b: face partition from local curvature discontinuities (paper section 3).

The paper decides "the optimized eye corners and mouth corners" from local
curvature discontinuities and uses the matching partitions of two faces as
constraints at t0 and t1. Here:

* :func:`face_frame` builds a face frame from the sensor: ``forward`` toward
  the sensor, ``up`` = the camera's -y, ``left`` = the camera's +x (the
  subject's left, image right).
* :func:`detect_landmarks` finds the nose tip (the most protruding point),
  places the eye and mouth corners at adult anthropometric offsets from it in
  the face frame, and moves each to the most creased point within 6 mm: the
  lid opening and the lip crease are concave (a point lies below the mean of
  its neighbours along its normal) or border a hole (eyes are often missing
  in real scans). With ``method="fissure"`` (the default) the mouth corners
  and the outer eye corners come from the fissure itself where the scan has
  one: the lateral ends of the hole inside the lips (open mouth, or the slit
  of a closed one) or of the eye opening, followed outward along the concave
  crease; closed lips without a hole: the refined corners followed along the
  lip crease. Mean error 2.8 mm on the BENCHMARK.md cases (ICT-FaceKit's
  68-point landmarks and the procedural face). (``method="crease"``, following the creases to their lateral ends
  in wide windows, is kept for comparison; it is worse.)
* :func:`partition` labels points ``REST``, ``EYE_RIGHT``, ``EYE_LEFT``,
  ``MOUTH`` from the landmarks; matching then only pairs equal labels and the
  landmarks are pinned (see ``MatchConfig.partition``).

Landmark names (the subject's anatomy, same as ``facecloud.synthetic``):
``nose_tip``, ``eye_right_outer``, ``eye_right_inner``, ``eye_left_inner``,
``eye_left_outer``, ``mouth_right``, ``mouth_left``, ``lip_upper_inner``,
``lip_lower_inner`` (the lips' inner edges on the mid-line: the top and bottom
of an open mouth, together on a closed one). The pipeline anchors its local
motion on the mouth's landmarks (see ``facecloud.pipeline``): the lips' inner
edges are what reveals how far a jaw opened. A landmark JSON file
(``MatchConfig.landmarks``) holds one such mapping per keyframe, in that
keyframe's input coordinates::

    {"keyframes": [{"nose_tip": [x, y, z], "mouth_left": [x, y, z], ...}, {...}]}

(``{"source": {...}, "target": {...}}`` is accepted for a pair); missing names
are detected instead.

The windows assume millimetres and an upright face seen from the front (head
rotation up to ~20 degrees).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, median_spacing
from facecloud.errors import InputError

__all__ = [
    "EYE_LEFT",
    "EYE_RIGHT",
    "LANDMARKS",
    "MOUTH",
    "REST",
    "Landmarks",
    "detect_landmarks",
    "face_frame",
    "landmark_points",
    "load_landmarks",
    "partition",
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
REST, EYE_RIGHT, EYE_LEFT, MOUTH = 0, 1, 2, 3

# windows relative to the nose tip, mm: (up min, up max, |lateral| min, |lateral| max)
_EYE_WINDOW = (18.0, 48.0, 8.0, 60.0)
_REFINE_MM = {"eye": 6.0, "mouth": 6.0}  # search radius around the prior
# anthropometric priors (lateral toward the subject's left, up), mm from the nose tip
_PRIOR = {
    "eye_right_outer": (-45.0, 34.0),
    "eye_right_inner": (-16.0, 33.0),
    "eye_left_inner": (16.0, 33.0),
    "eye_left_outer": (45.0, 34.0),
    "mouth_right": (-26.0, -32.0),
    "mouth_left": (26.0, -32.0),
}
_MOUTH_WINDOW = (-50.0, -18.0, 8.0, 40.0)
_BEHIND_MM = 3.0  # refine: candidates at most this far behind the neighbourhood's skin
# fissure method: where the hole of the lips / of an eye is searched, relative to the nose tip, mm
_MOUTH_HOLE = (-70.0, -15.0, 45.0)  # up min, up max, |lateral| max (must straddle the mid-plane)
_EYE_HOLE = (15.0, 50.0, 5.0, 62.0)  # up min, up max, lateral min, lateral max (per side)
_MIN_HOLE_SPAN_MM = 12.0  # a fissure spans at least this laterally (drop-outs are smaller)
_LEVEL_WEIGHT = 0.5  # mm of lateral reach traded per mm of height difference to the other corner
_ASYMMETRY_MM = 8.0  # a mouth corner may reach at most this much farther out than the other
_CREASE_STEP_MM, _CREASE_BAND_MM, _CREASE_MAX_MM = 1.0, 2.0, 8.0  # following a crease outward
_CREASE_MIN = 0.45  # crease depth (spacings below the neighbours' mean) to keep following
_CREASE_SEAT_MM = 5.0
_LIP_BAND_MM = 3.0
_LIP_GAP_MM = 2.0  # a step in height along the mid-line rim at least this wide is the opening
_LIP_REACH_MM = 30.0  # the lower lip of an open mouth may sit this far below the corners' window  # lip landmarks: rim points this close to the corners' mid-line  # the crease is looked for this far around the rim's extreme


class Landmarks(dict):
    """name -> (3,) position, as :func:`detect_landmarks` found them.

    ``observed``: the names read off a fissure the scan shows (the rim of an
    open mouth or of the slit between the lips, an eye's opening); the others
    come from creases and anthropometric priors and are less reliable (the
    pipeline anchors the local motion only on observed mouth landmarks).
    """

    def __init__(self, marks=(), observed=()):
        super().__init__(marks)
        self.observed = frozenset(observed)


def face_frame(cloud: PointCloud) -> NDArray[np.float64]:
    """(3, 3) rows ``left``, ``up``, ``forward`` of the face in the cloud's frame.

    From the camera when the cloud has one (``T_cloud_camera``), otherwise the
    cloud is taken to be in a camera frame (OpenCV: x right, y down, z forward).
    ``forward`` points from the face toward the sensor.
    """
    R = np.eye(3) if cloud.camera is None else cloud.camera.T_cloud_camera[:3, :3]
    left, up = R @ np.array([1.0, 0.0, 0.0]), R @ np.array([0.0, -1.0, 0.0])
    forward = np.cross(left, up)
    return np.stack([left, up, forward])


def _concavity(
    xyz: NDArray[np.float64],
    normals: NDArray[np.float64],
    radius: float,
    d: NDArray[np.float64],
    idx: NDArray[np.intp],
    at: NDArray[np.intp],
):
    """Per point of ``at``: depth below the mean of its neighbours along the normal, and a border score.

    ``d``, ``idx``: (m, k) distances and indices of those points' k nearest neighbours (itself first).
    """
    w = (d <= radius).astype(float)
    w[:, 0] = 1.0
    mean = np.einsum("nk,nkd->nd", w, xyz[idx]) / w.sum(1, keepdims=True)
    off = mean - xyz[at]
    depth = np.einsum("nd,nd->n", off, normals[at])  # > 0: the point sits in a crease
    tangential = off - depth[:, None] * normals[at]
    border = np.linalg.norm(tangential, axis=1) / radius  # large at a hole's or the scan's edge
    return depth, border


class _Creases:
    """:func:`_concavity` per point, computed on first use (a landmark search reads ~1 % of them).

    ``crease[i]``: depth in spacings; ``score[i]``: that plus a reward for a hole's border.
    """

    def __init__(self, xyz, normals, tree: cKDTree, radius: float, spacing: float):
        self.xyz, self.normals, self.tree = xyz, normals, tree
        self.radius, self.spacing = radius, max(spacing, 1e-9)
        self.depth = np.zeros(len(xyz))
        self.edge = np.zeros(len(xyz))
        self.have = np.zeros(len(xyz), dtype=bool)
        self.crease = _View(self, lambda d, e: d / self.spacing)
        self.score = _View(self, lambda d, e: d / self.spacing + 2.0 * np.clip(e - 0.35, 0.0, None))

    def ensure(self, idx) -> None:
        idx = np.atleast_1d(np.asarray(idx, dtype=np.intp))
        new = np.unique(idx[~self.have[idx]])
        if len(new):
            k = min(24, len(self.xyz))
            d, nb = self.tree.query(self.xyz[new], k=k)
            self.depth[new], self.edge[new] = _concavity(
                self.xyz,
                self.normals,
                self.radius,
                d.reshape(len(new), k),
                nb.reshape(len(new), k),
                new,
            )
            self.have[new] = True


class _View:
    def __init__(self, creases: _Creases, f):
        self.creases, self.f = creases, f

    def __getitem__(self, idx):
        self.creases.ensure(idx)
        return self.f(self.creases.depth[idx], self.creases.edge[idx])


def detect_landmarks(
    cloud: PointCloud,
    method: Literal["fissure", "prior", "refine", "crease"] = "fissure",
    border: NDArray[np.bool_] | None = None,
) -> Landmarks:
    """The 9 landmarks (name -> (3,) position in the cloud's frame, mm) of a face scan with normals.

    The nose tip is the most protruding point (smoothed over 12 neighbours).
    The corners, by ``method``:

    * ``"prior"``: adult anthropometric averages relative to the nose tip in
      the face frame (Farkas-style: intercanthal width ~32 mm, biocular ~90 mm,
      mouth width ~52 mm; eye corners ~33 mm above the nose tip, mouth
      corners ~32 mm below), snapped to the nearest scan point;
    * ``"refine"``: the prior, then the most creased point (lid opening, lip
      crease, hole border) within 6 mm of it, among the points at most 3 mm
      behind a plane fitted to that neighbourhood (not the eyeball or the
      mouth interior seen through the opening);
    * ``"fissure"`` (default): ``"refine"``, then the curvature discontinuity
      itself. Cue: the scan's border points (``border``, default
      :func:`facecloud.preprocess.find_boundary`: holes and depth steps)
      below the nose form pieces; the widest one straddling the mid-plane is
      the rim of the mouth opening (an open mouth, or the slit between closed
      lips). Its lateral extremes, with a symmetry prior (each corner as far
      out as possible at about the other's height, 0.5 mm of reach per mm of
      height difference; at most 8 mm farther out than the other side, else
      a drop-out merged with the rim would win), are followed outward along
      the concave lip crease (the most creased point within 2 mm of each 1 mm
      step, while at least 0.45 spacings below its neighbours' mean, at most
      8 mm; the start moves onto the crease within 5 mm). Without a rim
      (closed lips scanned without a slit) the ``"refine"`` corners are
      followed the same way. The lateral extreme of an eye's hole, followed
      outward, is the outer eye corner; without a hole (eyes behind lids)
      the ``"refine"`` corner stays. The inner eye corners are always the
      ``"refine"`` ones (the medial end of the eye hole lies ~6 mm off the
      canthus on ICT-FaceKit);
    * ``"crease"``: the lateral ends of the creases in wide windows (worse).

    The lips' inner edges (all methods): of the rim points within 3 mm of the
    corners' mid-line (the rim followed down to 30 mm below the corners'
    window, for a wide-open jaw), the two facing the widest step in height
    (the opening); without a rim, the most creased point of the lip line
    there, for both. The returned
    :class:`Landmarks` name in ``observed`` the landmarks read off a rim or
    hole the scan shows.

    Measured (BENCHMARK.md "Landmarks", 6 ICT-FaceKit expressions incl.
    jawOpen + 4 procedural faces, 18-22k points each): mean error 2.8 mm over
    the first 7 with ``"fissure"`` on range images (mouth corners 3.8 / 3.4
    mm), 3.4 mm when the borders come from the geometric test (no ``pixel``
    attribute; open mouths are then worse), 4.2 mm ``"refine"``; lips' inner
    edges 3.9 / 3.2 mm; ~0.03-0.07 s per scan.
    Raises :class:`InputError` when the cloud has no normals or fewer than
    24 points, ``border`` has the wrong shape, ``method`` is unknown, or
    (``"crease"``) a window is empty.
    """
    if cloud.normals is None:
        raise InputError("landmark detection needs normals (run estimate_normals first)")
    xyz, nrm = cloud.xyz, cloud.normals
    F = face_frame(cloud)
    if len(xyz) < 24:
        raise InputError(f"landmark detection needs a face scan, got {len(xyz)} points")
    tree = cKDTree(xyz)
    spacing = median_spacing(xyz, tree)
    # nose tip: the most protruding point (smoothed over ~3 mm), near the middle of the face;
    # only the most protruding 2 % can hold it
    centre = np.median(xyz, axis=0)
    local = (xyz - centre) @ F.T
    central = np.flatnonzero(np.linalg.norm(local[:, :2], axis=1) < 70.0)
    if len(central) == 0:
        central = np.arange(len(xyz))
    top = central[np.argsort(local[central, 2])[-max(50, len(central) // 50) :]]
    _, nb = tree.query(xyz[top], k=min(12, len(xyz)))
    nb = nb.reshape(len(top), -1)
    tip = xyz[nb[int(np.argmax(local[nb, 2].mean(axis=1)))]].mean(axis=0)
    out = {"nose_tip": tip}
    rel = (xyz - tip) @ F.T  # lateral (subject's left +), up, toward sensor
    # crease depth (spacings below the neighbours' mean) and the score that also rewards a
    # hole's border, computed only at the points a landmark search looks at
    creases = _Creases(xyz, nrm, tree, max(3.0, 3.0 * spacing), spacing)
    score, crease = creases.score, creases.crease
    if method in ("prior", "refine", "fissure"):
        plane = cKDTree(rel[:, :2])
        chosen: dict[str, int] = {}
        for name, (lat_mm, up_mm) in _PRIOR.items():
            _, i = plane.query([lat_mm, up_mm])
            if method != "prior":
                near = np.asarray(
                    plane.query_ball_point(rel[i, :2], _REFINE_MM[name.split("_")[0]]), np.intp
                )
                # skin only: not the eyeball or mouth interior seen through the opening
                near = near[_on_skin(rel[near])]
                i = near[int(np.argmax(score[near]))]
            out[name] = xyz[i]
            chosen[name] = int(i)
        if method == "fissure":
            if border is None:
                from facecloud.preprocess import find_boundary

                border = find_boundary(cloud, depth_jump=10.0 * spacing, tree=tree)
            elif border.shape != (len(xyz),):
                raise InputError(f"border must be ({len(xyz)},) bool, got shape {border.shape}")
            found, seen = _fissure_corners(
                xyz, rel, crease, np.asarray(border, bool), plane, spacing, chosen
            )
            out |= found
            return Landmarks({k: out[k] for k in LANDMARKS}, observed=seen)
        out |= _lips(rel, crease, plane, xyz, chosen["mouth_right"], chosen["mouth_left"])[0]
        return Landmarks({k: out[k] for k in LANDMARKS})
    if method != "crease":
        raise InputError(f"unknown landmark method {method!r} (fissure, refine, prior or crease)")
    corner: dict[str, int] = {}
    for side, sign in (("left", 1.0), ("right", -1.0)):
        lat = sign * rel[:, 0]
        for part, win in (("eye", _EYE_WINDOW), ("mouth", _MOUTH_WINDOW)):
            inside = (rel[:, 1] > win[0]) & (rel[:, 1] < win[1]) & (lat > win[2]) & (lat < win[3])
            if inside.sum() < 5:
                raise InputError(
                    f"no points in the {part} window of the {side} side: is this a frontal face in mm?"
                )
            cand = np.flatnonzero(inside)
            inner, outer = _crease_ends(cand, lat, rel[:, 1], score, part, win)
            if part == "eye":
                out[f"eye_{side}_inner"], out[f"eye_{side}_outer"] = xyz[inner], xyz[outer]
            else:
                out[f"mouth_{side}"] = xyz[outer]
                corner[side] = int(outer)
    plane = cKDTree(rel[:, :2])
    out |= _lips(rel, crease, plane, xyz, corner["right"], corner["left"])[0]
    return Landmarks({k: out[k] for k in LANDMARKS})


def _on_skin(rel: NDArray[np.float64]) -> NDArray[np.bool_]:
    """(m,) bool: points (lateral, up, forward in mm) not deeper than ``_BEHIND_MM`` behind their plane.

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
        keep = rel[:, 2] - A @ coef >= -_BEHIND_MM
    return keep


def _pieces(pts: NDArray[np.float64], link: float) -> NDArray[np.intp]:
    """(m,) label of the connected piece of each point (points closer than ``link`` chained)."""
    pairs = cKDTree(pts).query_pairs(link, output_type="ndarray")
    n = len(pts)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _widest_component(
    cand: NDArray[np.intp],
    xyz: NDArray[np.float64],
    lat: NDArray[np.float64],
    link: float,
    straddle: bool,
) -> NDArray[np.intp] | None:
    """The connected piece (points closer than ``link`` chained) of ``cand`` spanning widest laterally.

    ``straddle``: only pieces reaching 5 mm across the mid-plane on both sides.
    None when no piece spans ``_MIN_HOLE_SPAN_MM``.
    """
    if len(cand) < 8:
        return None
    lab = _pieces(xyz[cand], link)
    x = lat[cand]
    lo = np.full(lab.max() + 1, np.inf)
    hi = np.full(lab.max() + 1, -np.inf)
    np.minimum.at(lo, lab, x)
    np.maximum.at(hi, lab, x)
    span = hi - lo
    if straddle:
        span[(lo > -5.0) | (hi < 5.0)] = -np.inf
    best = int(np.argmax(span))
    if span[best] < _MIN_HOLE_SPAN_MM:
        return None
    return cand[lab == best]


def _piece_containing(
    cand: NDArray[np.intp], seed: NDArray[np.intp], xyz: NDArray[np.float64], link: float
) -> NDArray[np.intp]:
    """The points of ``cand`` chained (closer than ``link``) to the piece ``seed`` (a subset of it)."""
    lab = _pieces(xyz[cand], link)
    mine = np.unique(lab[np.isin(cand, seed)])
    return cand[np.isin(lab, mine)]


def _follow_crease(
    i: int,
    direction: float,
    rel: NDArray[np.float64],
    crease: NDArray[np.float64],
    plane: cKDTree,
) -> int:
    """From point ``i``, step laterally (``direction`` +1 = subject's left) along the concave crease.

    Each 1 mm step takes the most creased point within 2 mm of the next
    position (lateral, up) that is farther out; stops when it is shallower
    than ``_CREASE_MIN`` spacings or after ``_CREASE_MAX_MM``.
    """
    cur = i
    # the rim's extreme may sit on a lip's edge beside the crease: start on the crease when near
    near = np.asarray(plane.query_ball_point(rel[i, :2], _CREASE_SEAT_MM), dtype=np.intp)
    near = near[direction * (rel[near, 0] - rel[i, 0]) >= 0.0]
    if len(near) and crease[near].max() >= _CREASE_MIN:
        cur = int(near[np.argmax(crease[near])])
    for _ in range(int(_CREASE_MAX_MM / _CREASE_STEP_MM)):
        q = rel[cur, :2] + np.array([direction * _CREASE_STEP_MM, 0.0])
        near = np.asarray(plane.query_ball_point(q, _CREASE_BAND_MM), dtype=np.intp)
        near = near[direction * (rel[near, 0] - rel[cur, 0]) > 0.3 * _CREASE_STEP_MM]
        if len(near) == 0:
            break
        j = int(near[np.argmax(crease[near])])
        if crease[j] < _CREASE_MIN:
            break
        cur = j
    return cur


def _fissure_corners(
    xyz: NDArray[np.float64],
    rel: NDArray[np.float64],
    crease: NDArray[np.float64],
    border: NDArray[np.bool_],
    plane: cKDTree,
    spacing: float,
    start: dict[str, int],
) -> tuple[dict[str, NDArray[np.float64]], set[str]]:
    """Mouth corners, lips and outer eye corners from the holes' rims (see :func:`detect_landmarks`).

    Also returns the names taken from a rim the scan shows (the others come from creases).
    """
    out: dict[str, NDArray[np.float64]] = {}
    seen: set[str] = set()
    lat, up = rel[:, 0], rel[:, 1]
    link = 2.5 * spacing
    u0, u1, w = _MOUTH_HOLE
    cand = np.flatnonzero(border & (up > u0) & (up < u1) & (np.abs(lat) < w))
    rim = _widest_component(cand, xyz, lat, link, straddle=True)
    if rim is not None:
        seen |= {"mouth_right", "mouth_left"}
        cap = min(-lat[rim].min(), lat[rim].max()) + _ASYMMETRY_MM
        rim = rim[np.abs(lat[rim]) <= cap]
        right, left = int(rim[np.argmin(lat[rim])]), int(rim[np.argmax(lat[rim])])
        # symmetry prior: each corner as lateral as possible at about the other one's height
        for _ in range(2):
            right, left = (
                int(rim[np.argmax(-lat[rim] - _LEVEL_WEIGHT * np.abs(up[rim] - up[left]))]),
                int(rim[np.argmax(lat[rim] - _LEVEL_WEIGHT * np.abs(up[rim] - up[right]))]),
            )
    else:  # closed lips without a slit: follow the lip crease from the refined corners
        right, left = int(start["mouth_right"]), int(start["mouth_left"])
    out["mouth_right"] = xyz[_follow_crease(right, -1.0, rel, crease, plane)]
    out["mouth_left"] = xyz[_follow_crease(left, 1.0, rel, crease, plane)]
    if rim is not None:
        # the rim of a wide-open mouth reaches below the corners' window: follow the piece down
        cand = np.flatnonzero(border & (up > u0 - _LIP_REACH_MM) & (up < u1) & (np.abs(lat) < w))
        rim = _piece_containing(cand, rim, xyz, link)
    lips, on_rim = _lips(rel, crease, plane, xyz, right, left, rim)
    out |= lips
    if on_rim:
        seen |= set(lips)
    u0, u1, w0, w1 = _EYE_HOLE
    for side, sign in (("left", 1.0), ("right", -1.0)):
        sl = sign * lat
        cand = np.flatnonzero(border & (up > u0) & (up < u1) & (sl > w0) & (sl < w1))
        rim = _widest_component(cand, xyz, sl, link, straddle=False)
        if rim is not None:
            outer = int(rim[np.argmax(sl[rim])])
            out[f"eye_{side}_outer"] = xyz[_follow_crease(outer, sign, rel, crease, plane)]
            seen.add(f"eye_{side}_outer")
    return out, seen


def _lips(
    rel: NDArray[np.float64],
    crease: NDArray[np.float64],
    plane: cKDTree,
    xyz: NDArray[np.float64],
    right: int,
    left: int,
    rim: NDArray[np.intp] | None = None,
) -> tuple[dict[str, NDArray[np.float64]], bool]:
    """``lip_upper_inner``, ``lip_lower_inner``: the lips' inner edges on the mid-line between the corners.

    The two rim points facing the widest step in height there (the opening
    between the lips; the top and bottom of a thin slit when there is no
    wider step); without a rim, the most creased point of the lip line there
    (both).
    Also returns whether a rim was seen there.
    """
    lat, up = rel[:, 0], rel[:, 1]
    mid = 0.5 * (lat[right] + lat[left])
    near = None if rim is None else rim[np.abs(lat[rim] - mid) < _LIP_BAND_MM]
    if near is not None and len(near):
        near = near[np.argsort(up[near])]
        # the opening between the lips is the widest step in height along the mid-line:
        # each lip's inner edge faces it (a rim may run on down a depth step below the lip)
        steps = np.diff(up[near])
        cut = int(np.argmax(steps)) + 1 if len(steps) and steps.max() > _LIP_GAP_MM else None
        if cut is None:
            return {"lip_upper_inner": xyz[near[-1]], "lip_lower_inner": xyz[near[0]]}, True
        return {"lip_upper_inner": xyz[near[cut]], "lip_lower_inner": xyz[near[cut - 1]]}, True
    _, i = plane.query([mid, 0.5 * (up[right] + up[left])])
    cand = np.asarray(plane.query_ball_point(rel[i, :2], _REFINE_MM["mouth"]), np.intp)
    cand = cand[np.abs(lat[cand] - mid) < _LIP_BAND_MM]
    j = int(cand[np.argmax(crease[cand])]) if len(cand) else int(i)
    return {"lip_upper_inner": xyz[j], "lip_lower_inner": xyz[j]}, False


def _crease_ends(
    cand: NDArray[np.intp],
    lat: NDArray[np.float64],
    up: NDArray[np.float64],
    score: NDArray[np.float64],
    part: str,
    win: tuple[float, float, float, float],
    bin_mm: float = 2.0,
    keep: float = 0.35,
    max_step: float = 4.0,
) -> tuple[int, int]:
    """Follow the crease (lid opening, lip line) column by column; its two lateral ends.

    Each ``bin_mm`` column of the window contributes its most creased point.
    The walk starts at the strongest column (eye: near the eye's centre; mouth:
    the middle) and goes outward while the crease stays at least ``keep`` of
    its start strength and moves less than ``max_step`` mm up or down per column.
    """
    bins = np.floor((lat[cand] - win[2]) / bin_mm).astype(int)
    n_bins = int(bins.max()) + 1
    best = np.full(n_bins, -1, dtype=np.intp)
    order = np.lexsort((score[cand], bins))  # per bin ascending score: the last one wins
    best[bins[order]] = cand[order]
    have = best >= 0
    col_score = np.where(have, score[np.maximum(best, 0)], -np.inf)
    centres = (np.arange(n_bins) + 0.5) * bin_mm + win[2]
    if part == "eye":
        near_centre = (centres > 22.0) & (centres < 42.0)
        start = int(np.flatnonzero(near_centre)[np.argmax(col_score[near_centre])])
    else:
        start = int(np.argmax(np.where(centres < 16.0, col_score, -np.inf)))
    floor = keep * max(col_score[start], 1e-9)

    def walk(step: int) -> int:
        cur = start
        j = start + step
        misses = 0
        while 0 <= j < n_bins:
            ok = have[j] and col_score[j] >= floor and abs(up[best[j]] - up[best[cur]]) <= max_step
            if ok:
                cur, misses = j, 0
            else:
                misses += 1
                if misses > 1:
                    break
            j += step
        return int(best[cur])

    outer = walk(+1)
    inner = walk(-1) if part == "eye" else int(best[start])
    return inner, outer


def landmark_points(
    cloud: PointCloud, landmarks: dict[str, NDArray[np.float64]], names=LANDMARKS
) -> NDArray[np.intp]:
    """(len(names),) index of the cloud's point that carries each landmark.

    The nearest point, except for the lips' inner edges: on a closed mouth the
    two lie together on the slit, so ``lip_upper_inner`` takes the nearest
    point at least half a spacing above it (in the face frame) and
    ``lip_lower_inner`` the nearest half a spacing below it, within 3
    spacings; a point of the other lip would travel with the other lip.
    """
    tree = cKDTree(cloud.xyz)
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


def partition(cloud: PointCloud, landmarks: dict[str, NDArray[np.float64]]) -> NDArray[np.int8]:
    """(n,) labels REST / EYE_RIGHT / EYE_LEFT / MOUTH from the landmarks.

    An eye region is the ellipsoid around its two corners (half axes 0.8 x and
    0.6 x the corner distance); the mouth region the one around the mouth
    corners (0.75 x and 0.55 x their distance), extended downward so an open
    jaw stays inside.
    """
    xyz = cloud.xyz
    F = face_frame(cloud)
    labels = np.full(len(xyz), REST, dtype=np.int8)
    for label, a, b, sa, su, down in (
        (EYE_RIGHT, "eye_right_outer", "eye_right_inner", 0.8, 0.6, 0.0),
        (EYE_LEFT, "eye_left_inner", "eye_left_outer", 0.8, 0.6, 0.0),
        (MOUTH, "mouth_right", "mouth_left", 0.75, 0.55, 0.5),
    ):
        pa, pb = np.asarray(landmarks[a]), np.asarray(landmarks[b])
        width = float(np.linalg.norm(pa - pb))
        mid = (pa + pb) / 2.0 - down * 0.5 * width * F[1]
        rel = (xyz - mid) @ F.T
        r_up = su * width * (1.0 + down)
        inside = (rel[:, 0] / (sa * width)) ** 2 + (rel[:, 1] / r_up) ** 2 + (
            rel[:, 2] / (0.6 * width)
        ) ** 2 <= 1.0
        labels[inside] = label
    return labels


def load_landmarks(path: str | Path, n_keyframes: int) -> list[dict[str, NDArray[np.float64]]]:
    """Per-keyframe landmark mappings from a JSON file (see the module docstring)."""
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
            arr = np.asarray(value, dtype=np.float64) if isinstance(value, list) else None
            if arr is None or arr.shape != (3,) or not np.all(np.isfinite(arr)):
                raise InputError(
                    f"keyframes[{i}].{name} must be [x, y, z] numbers, got {value!r}", path
                )
            marks[name] = arr
        out.append(marks)
    return out
