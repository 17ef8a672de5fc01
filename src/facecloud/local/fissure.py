"""Landmarks read off the openings a face scan shows: the mouth's and eyes' rims, the lip crease.

The paper decides eye and mouth corners "according to local curvature
discontinuity". On a range scan the strongest discontinuity is an opening: the
rim of an open mouth or of the slit between closed lips, an eye's opening.
:func:`fissure_corners` takes the lateral extremes of those rims (with a
symmetry prior for the mouth) and follows them outward along the concave
crease; :func:`lips_inner` reads the lips' inner edges on the mid-line.
:class:`Creases` computes crease depth lazily, only where a search looks.
All lengths in mm in the face frame (lateral, up, toward the sensor) relative
to the nose tip; settings in :class:`~facecloud.config.LandmarkConfig`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from facecloud.config import LandmarkConfig

__all__ = ["Creases", "fissure_corners", "lips_inner"]


def _concavity(
    xyz: NDArray[np.float64],
    normals: NDArray[np.float64],
    radius: float,
    d: NDArray[np.float64],
    idx: NDArray[np.intp],
    at: NDArray[np.intp],
):
    """Per point of ``at``: depth below its neighbours' mean along the normal, and a border score.

    ``d``, ``idx``: (m, k) distances and indices of those points' k nearest neighbours
    (itself first).
    """
    w = (d <= radius).astype(float)
    w[:, 0] = 1.0
    mean = np.einsum("nk,nkd->nd", w, xyz[idx]) / w.sum(1, keepdims=True)
    off = mean - xyz[at]
    depth = np.einsum("nd,nd->n", off, normals[at])  # > 0: the point sits in a crease
    tangential = off - depth[:, None] * normals[at]
    border = np.linalg.norm(tangential, axis=1) / radius  # large at a hole's or the scan's edge
    return depth, border


class Creases:
    """:func:`_concavity` per point, computed on first use (a landmark search reads ~1 % of them).

    Parameters
    ----------
    xyz, normals : (n, 3) float64
        The scan and its unit normals.
    tree : scipy.spatial.cKDTree
        A k-d tree of ``xyz`` (24 neighbours per point are read from it).
    radius : float
        The neighbourhood's radius, in the scan's unit.
    spacing : float
        The unit of ``crease`` (floored at 1e-9).

    Attributes
    ----------
    crease : indexable
        ``crease[i]``: the depth below the neighbours' mean along the normal, in
        spacings (> 0 in a crease).
    score : indexable
        ``score[i]``: that plus ``2 * max(border - 0.35, 0)``, a reward for a hole's
        or the scan's border (the tangential offset of the neighbours' mean, in radii).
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
        """Compute the depth and border score of those of the points ``idx`` not done yet.

        Parameters
        ----------
        idx : int or array_like of int
            Point indices into ``xyz``.
        """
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
    def __init__(self, creases: Creases, f):
        self.creases, self.f = creases, f

    def __getitem__(self, idx):
        self.creases.ensure(idx)
        return self.f(self.creases.depth[idx], self.creases.edge[idx])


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
    cfg: LandmarkConfig,
) -> NDArray[np.intp] | None:
    """The connected piece (points closer than ``link`` chained) of ``cand`` widest laterally.

    ``straddle``: only pieces reaching ``cfg.straddle_mm`` across the mid-plane on both
    sides. None when no piece spans ``cfg.min_hole_span_mm``.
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
        span[(lo > -cfg.straddle_mm) | (hi < cfg.straddle_mm)] = -np.inf
    best = int(np.argmax(span))
    if span[best] < cfg.min_hole_span_mm:
        return None
    return cand[lab == best]


def _piece_containing(
    cand: NDArray[np.intp], seed: NDArray[np.intp], xyz: NDArray[np.float64], link: float
) -> NDArray[np.intp]:
    """The points of ``cand`` chained (closer than ``link``) to the piece ``seed`` (a subset)."""
    lab = _pieces(xyz[cand], link)
    mine = np.unique(lab[np.isin(cand, seed)])
    return cand[np.isin(lab, mine)]


def _follow_crease(
    i: int,
    direction: float,
    rel: NDArray[np.float64],
    crease: NDArray[np.float64],
    plane: cKDTree,
    cfg: LandmarkConfig,
) -> int:
    """From point ``i``, step laterally (``direction`` +1: subject's left) along the concave crease.

    Each ``cfg.crease_step_mm`` step takes the most creased point within
    ``cfg.crease_band_mm`` of the next position (lateral, up) that is farther
    out; stops when it is shallower than ``cfg.crease_min_spacings`` or after
    ``cfg.crease_max_mm``.
    """
    cur = i
    # the rim's extreme may sit on a lip's edge beside the crease: start on the crease when near
    near = np.asarray(plane.query_ball_point(rel[i, :2], cfg.crease_seat_mm), dtype=np.intp)
    near = near[direction * (rel[near, 0] - rel[i, 0]) >= 0.0]
    if len(near) and crease[near].max() >= cfg.crease_min_spacings:
        cur = int(near[np.argmax(crease[near])])
    for _ in range(int(cfg.crease_max_mm / cfg.crease_step_mm)):
        q = rel[cur, :2] + np.array([direction * cfg.crease_step_mm, 0.0])
        near = np.asarray(plane.query_ball_point(q, cfg.crease_band_mm), dtype=np.intp)
        near = near[direction * (rel[near, 0] - rel[cur, 0]) > 0.3 * cfg.crease_step_mm]
        if len(near) == 0:
            break
        j = int(near[np.argmax(crease[near])])
        if crease[j] < cfg.crease_min_spacings:
            break
        cur = j
    return cur


def fissure_corners(
    xyz: NDArray[np.float64],
    rel: NDArray[np.float64],
    crease: NDArray[np.float64],
    border: NDArray[np.bool_],
    plane: cKDTree,
    spacing: float,
    start: dict[str, int],
    cfg: LandmarkConfig,
) -> tuple[dict[str, NDArray[np.float64]], set[str]]:
    """Mouth corners, lips and outer eye corners from the holes' rims.

    See :func:`facecloud.local.landmarks.detect_landmarks`, step 2. The mouth
    corners are always returned (from the rim, or followed along the lip crease from
    ``start``); an outer eye corner only when its eye's rim is found.

    Parameters
    ----------
    xyz : (n, 3) float64
        The scan, in its frame (mm).
    rel : (n, 3) float64
        The points in the face frame relative to the nose tip: lateral (subject's
        left +), up, toward the sensor, mm.
    crease : (n,) indexable
        Crease depth in spacings (:attr:`Creases.crease`).
    border : (n,) bool
        The scan's border points (holes and depth steps).
    plane : scipy.spatial.cKDTree
        A k-d tree of ``rel[:, :2]``.
    spacing : float
        The scan's median spacing (rim points closer than 2.5 spacings are chained).
    start : dict
        ``name -> point index`` of the crease-refined prior corners
        (``mouth_right``, ``mouth_left`` are used).
    cfg : LandmarkConfig
        The windows (``mouth_hole_mm``, ``eye_hole_mm``) and the crease and lip settings.

    Returns
    -------
    dict
        ``name -> (3,) float64`` points of ``xyz``: the mouth corners, the lips'
        inner edges and the outer eye corners found.
    set of str
        The names taken from a rim the scan shows (the others come from creases).
    """
    out: dict[str, NDArray[np.float64]] = {}
    seen: set[str] = set()
    lat, up = rel[:, 0], rel[:, 1]
    link = 2.5 * spacing
    u0, u1, w = cfg.mouth_hole_mm
    cand = np.flatnonzero(border & (up > u0) & (up < u1) & (np.abs(lat) < w))
    rim = _widest_component(cand, xyz, lat, link, True, cfg)
    if rim is not None:
        seen |= {"mouth_right", "mouth_left"}
        cap = min(-lat[rim].min(), lat[rim].max()) + cfg.asymmetry_mm
        rim = rim[np.abs(lat[rim]) <= cap]
        right, left = int(rim[np.argmin(lat[rim])]), int(rim[np.argmax(lat[rim])])
        # symmetry prior: each corner as lateral as possible at about the other one's height
        for _ in range(2):
            right, left = (
                int(rim[np.argmax(-lat[rim] - cfg.level_weight * np.abs(up[rim] - up[left]))]),
                int(rim[np.argmax(lat[rim] - cfg.level_weight * np.abs(up[rim] - up[right]))]),
            )
    else:  # closed lips without a slit: follow the lip crease from the refined corners
        right, left = int(start["mouth_right"]), int(start["mouth_left"])
    out["mouth_right"] = xyz[_follow_crease(right, -1.0, rel, crease, plane, cfg)]
    out["mouth_left"] = xyz[_follow_crease(left, 1.0, rel, crease, plane, cfg)]
    if rim is not None:
        # the rim of a wide-open mouth reaches below the corners' window: follow the piece down
        cand = np.flatnonzero(border & (up > u0 - cfg.lip_reach_mm) & (up < u1) & (np.abs(lat) < w))
        rim = _piece_containing(cand, rim, xyz, link)
    lips, on_rim = lips_inner(rel, crease, plane, xyz, right, left, cfg, rim)
    out |= lips
    if on_rim:
        seen |= set(lips)
    u0, u1, w0, w1 = cfg.eye_hole_mm
    for side, sign in (("left", 1.0), ("right", -1.0)):
        sl = sign * lat
        cand = np.flatnonzero(border & (up > u0) & (up < u1) & (sl > w0) & (sl < w1))
        rim = _widest_component(cand, xyz, sl, link, False, cfg)
        if rim is not None:
            outer = int(rim[np.argmax(sl[rim])])
            out[f"eye_{side}_outer"] = xyz[_follow_crease(outer, sign, rel, crease, plane, cfg)]
            seen.add(f"eye_{side}_outer")
    return out, seen


def lips_inner(
    rel: NDArray[np.float64],
    crease: NDArray[np.float64],
    plane: cKDTree,
    xyz: NDArray[np.float64],
    right: int,
    left: int,
    cfg: LandmarkConfig,
    rim: NDArray[np.intp] | None = None,
) -> tuple[dict[str, NDArray[np.float64]], bool]:
    """``lip_upper_inner``, ``lip_lower_inner``: the lips' inner edges on the mid-line.

    The two rim points within ``cfg.lip_band_mm`` of the mid-line between the
    corners facing the widest step in height there (wider than ``cfg.lip_gap_mm``:
    the opening between the lips; else the top and bottom of a thin slit); without
    a rim there, the most creased point of the lip line within ``cfg.refine_mm``
    (both).

    Parameters
    ----------
    rel : (n, 3) float64
        The points in the face frame relative to the nose tip (lateral, up, toward
        the sensor), mm.
    crease : (n,) indexable
        Crease depth in spacings (:attr:`Creases.crease`).
    plane : scipy.spatial.cKDTree
        A k-d tree of ``rel[:, :2]``.
    xyz : (n, 3) float64
        The scan, in its frame.
    right, left : int
        Point indices of the mouth corners.
    cfg : LandmarkConfig
        ``lip_band_mm``, ``lip_gap_mm``, ``refine_mm``.
    rim : (r,) intp, optional
        Point indices of the mouth's rim.

    Returns
    -------
    dict
        ``lip_upper_inner`` and ``lip_lower_inner`` -> (3,) float64 points of ``xyz``.
    bool
        Whether they were read off the rim.
    """
    lat, up = rel[:, 0], rel[:, 1]
    mid = 0.5 * (lat[right] + lat[left])
    near = None if rim is None else rim[np.abs(lat[rim] - mid) < cfg.lip_band_mm]
    if near is not None and len(near):
        near = near[np.argsort(up[near])]
        # the opening between the lips is the widest step in height along the mid-line:
        # each lip's inner edge faces it (a rim may run on down a depth step below the lip)
        steps = np.diff(up[near])
        cut = int(np.argmax(steps)) + 1 if len(steps) and steps.max() > cfg.lip_gap_mm else None
        if cut is None:
            return {"lip_upper_inner": xyz[near[-1]], "lip_lower_inner": xyz[near[0]]}, True
        return {"lip_upper_inner": xyz[near[cut]], "lip_lower_inner": xyz[near[cut - 1]]}, True
    _, i = plane.query([mid, 0.5 * (up[right] + up[left])])
    cand = np.asarray(plane.query_ball_point(rel[i, :2], cfg.refine_mm), np.intp)
    cand = cand[np.abs(lat[cand] - mid) < cfg.lip_band_mm]
    j = int(cand[np.argmax(crease[cand])]) if len(cand) else int(i)
    return {"lip_upper_inner": xyz[j], "lip_lower_inner": xyz[j]}, False
