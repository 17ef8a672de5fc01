"""Stage 5a: local face motion — nearest-neighbour search and the paper's correct corresponding points.

Two pieces, in the order the paper describes them (section 3):

* :class:`GridIndex`, the paper's "octree grids" whose cell width follows the
  cloud's density: a uniform hash grid (cell = ``c`` x median spacing, sorted
  cell keys + ``np.searchsorted``, the 27 cells around a query). After the
  preprocessing stage has made the density uniform, every leaf of a
  density-adaptive octree has the same size, so the octree reduces to exactly
  this grid. :func:`build_index` gives either the grid or a ``cKDTree``
  behind one ``.query(points, k) -> (dist, idx)`` interface.
* :func:`correct_correspondences`, the paper's steps 1-5 (Figure 3): the
  mutual nearest-neighbour check, the fallback through the reverse nearest
  map, and the k nearest neighbours of the chosen target point as the
  corresponding set ``Q_ij``.

Both clouds must be in the same frame (the source already moved by the rigid
motion of eq. 1) and the same unit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import as_points, median_spacing
from facecloud.errors import InputError

__all__ = [
    "Correspondences",
    "GridIndex",
    "KDTreeIndex",
    "NeighbourIndex",
    "build_index",
    "correct_correspondences",
]

Search = Literal["grid", "kdtree"]

# 27 integer offsets of the cells around (and including) a query's own cell
_OFFSETS = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(
    -1, 3
)


class NeighbourIndex(Protocol):
    """What the matching code needs from a search structure."""

    xyz: NDArray[np.float64]

    def query(
        self, points: ArrayLike, k: int = 1
    ) -> tuple[NDArray[np.float64], NDArray[np.intp]]: ...


class KDTreeIndex:
    """``cKDTree`` (``workers=-1``) behind the :class:`NeighbourIndex` interface."""

    def __init__(self, xyz: ArrayLike):
        self.xyz = as_points(xyz)
        self.tree = cKDTree(self.xyz)

    def query(self, points: ArrayLike, k: int = 1) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        """(m, k) distances and indices of the ``k`` nearest points, ascending (always 2-D)."""
        pts = as_points(points, "points")
        k = int(min(k, len(self.xyz)))
        d, i = self.tree.query(pts, k=k, workers=-1)
        return np.asarray(d).reshape(len(pts), k), np.asarray(i, dtype=np.intp).reshape(len(pts), k)


class GridIndex:
    """Uniform hash grid over ``xyz`` with cell width ``cell`` (the paper's octree grids).

    The paper's two steps — find the cell of ``P_i`` and its neighbouring
    cells, then search the points inside them — done for all queries at once:
    each point gets an integer cell key, points are sorted by key, and a query
    looks up its 27 surrounding cells with ``np.searchsorted``.

    Exactness bound: every neighbour closer than ``cell`` to the query lies in
    the 27 searched cells, so a returned k-th distance ``<= cell`` means the
    answer equals an exact search. Farther neighbours may be missed (then a
    farther candidate, or ``inf`` / index ``n`` when fewer than ``k``
    candidates exist, is returned). With ``cell = 2-3`` spacings and
    ``k <= 8`` on a surface at uniform density the search is exact.
    """

    def __init__(self, xyz: ArrayLike, cell: float):
        self.xyz = as_points(xyz)
        if not (np.isfinite(cell) and cell > 0):
            raise InputError(f"grid cell width must be a positive number, got {cell}")
        self.cell = float(cell)
        self.origin = self.xyz.min(axis=0) - self.cell if len(self.xyz) else np.zeros(3)
        ijk = self._cells(self.xyz)
        self._dims = ijk.max(axis=0) + 3 if len(ijk) else np.ones(3, np.int64)
        keys = self._key(ijk)
        self.order = np.argsort(keys, kind="stable")
        self.sorted_xyz = self.xyz[self.order]
        self.keys, self.starts, self.counts = np.unique(
            keys[self.order], return_index=True, return_counts=True
        )

    def _cells(self, pts: NDArray[np.float64]) -> NDArray[np.int64]:
        return np.floor((pts - self.origin) / self.cell).astype(np.int64)

    def _key(self, ijk: NDArray[np.int64]) -> NDArray[np.int64]:
        # cells outside the bounding box get -1 and are never found
        dims = self._dims
        inside = np.all((ijk >= 0) & (ijk < dims), axis=-1)
        key = (ijk[..., 0] * dims[1] + ijk[..., 1]) * dims[2] + ijk[..., 2]
        return np.where(inside, key, -1)

    def query(
        self, points: ArrayLike, k: int = 1, chunk: int = 50_000
    ) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        """(m, k) distances and indices of the ``k`` nearest points among the 27 cells, ascending."""
        pts = as_points(points, "points")
        m, n = len(pts), len(self.xyz)
        dist = np.full((m, k), np.inf)
        idx = np.full((m, k), n, dtype=np.intp)
        for lo in range(0, m, chunk):  # bounded memory on large clouds
            hi = min(m, lo + chunk)
            dist[lo:hi], idx[lo:hi] = self._query_chunk(pts[lo:hi], k)
        return dist, idx

    def _query_chunk(
        self, pts: NDArray[np.float64], k: int
    ) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        m = len(pts)
        ijk = self._cells(pts)[:, None, :] + _OFFSETS[None]  # (m, 27, 3)
        keys = self._key(ijk).ravel()
        pos = np.searchsorted(self.keys, keys)
        pos = np.minimum(pos, len(self.keys) - 1)
        hit = (self.keys[pos] == keys) & (keys >= 0)
        start = np.where(hit, self.starts[pos], 0)
        count = np.where(hit, self.counts[pos], 0)
        qid = np.repeat(np.repeat(np.arange(m), 27), count)
        # flat candidate list: for each (query, cell) the run start..start+count
        run_start = np.repeat(start, count)
        offsets = np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)
        cand = run_start + offsets
        d2 = np.einsum(
            "ij,ij->i", self.sorted_xyz[cand] - pts[qid], self.sorted_xyz[cand] - pts[qid]
        )
        order = np.lexsort((d2, qid))
        qid, cand, d2 = qid[order], cand[order], d2[order]
        per_query = np.bincount(qid, minlength=m)
        rank = np.arange(len(qid)) - np.repeat(np.cumsum(per_query) - per_query, per_query)
        keep = rank < k
        dist = np.full((m, k), np.inf)
        idx = np.full((m, k), len(self.xyz), dtype=np.intp)
        dist[qid[keep], rank[keep]] = np.sqrt(d2[keep])
        idx[qid[keep], rank[keep]] = self.order[cand[keep]]
        return dist, idx


def build_index(
    xyz: ArrayLike,
    search: Search = "kdtree",
    spacing: float | None = None,
    cell_spacings: float = 2.5,
) -> NeighbourIndex:
    """A neighbour search structure over ``xyz`` (n, 3): ``"kdtree"`` or ``"grid"`` (cell = ``cell_spacings`` x spacing)."""
    if search == "kdtree":
        return KDTreeIndex(xyz)
    if search == "grid":
        spacing = median_spacing(xyz) if spacing is None else spacing
        return GridIndex(xyz, cell_spacings * spacing)
    raise InputError(f"search must be 'grid' or 'kdtree', got {search!r}")


@dataclass(frozen=True)
class Correspondences:
    """Per source point, its corresponding set in the target (paper: ``Q_ij``, j = 1..k).

    index : (n, k) intp
        Target indices of ``Q_ij`` (the k nearest target points of the chosen ``Q_j``).
    chosen : (n,) intp
        The chosen target point (``Q_i'`` after step 3, ``Q_j`` after step 4).
    step : (n,) int8
        How it was found: 3 = mutual check passed, 4 = the reverse-map
        fallback, 0 = neither (plain nearest neighbour kept, ``valid`` False).
    valid : (n,) bool
        ``step > 0``.
    confidence : (n,) float64 in [0, 1]
        1 for a mutual match, decreasing with the step-4 distance ``|P_i - P_j|``
        relative to eps2, 0 for invalid ones.
    """

    index: NDArray[np.intp]
    chosen: NDArray[np.intp]
    step: NDArray[np.int8]
    valid: NDArray[np.bool_]
    confidence: NDArray[np.float64]


def correct_correspondences(
    source_xyz: ArrayLike,
    target_xyz: ArrayLike,
    k: int = 8,
    eps1: float | None = None,
    eps2: float | None = None,
    search: Search = "kdtree",
    source_index: NeighbourIndex | None = None,
    target_index: NeighbourIndex | None = None,
    fallback_candidates: int = 16,
) -> Correspondences:
    """The paper's correct corresponding points (section 3, Figure 3), vectorised.

    For every source point ``P_i`` (PC1) in the target's frame:

    1. ``Q_i'`` = nearest point of ``P_i`` in the target (PC2);
    2. ``P_i'`` = nearest point of ``Q_i'`` back in the source;
    3. if ``|P_i - P_i'| <= eps1`` accept ``Q_i'``;
    4. otherwise look among all ``Q_j`` whose nearest source point ``P_j``
       satisfies ``|P_i - P_j| < eps2`` and take the one whose ``P_j`` is
       nearest to ``P_i`` (ties: the ``Q_j`` nearest to its ``P_j``);
    5. the ``k`` nearest target neighbours of the chosen point are ``Q_ij``.

    "For every Q_j" is made efficient with the reverse nearest map: every
    target point is mapped once to its nearest source point (step 2 needs that
    map anyway), the map is grouped by source point (CSR arrays), and for
    ``P_i`` only the ``fallback_candidates`` source points nearest to it
    (within eps2) are visited; their groups hold exactly the ``Q_j`` of step 4.

    Parameters
    ----------
    source_xyz : (n, 3) float, target_xyz : (m, 3) float
        Same frame, same unit.
    eps1, eps2 : float
        Thresholds in the cloud's unit; default 1.5 and 3 x the source's median spacing.
    search : "kdtree" | "grid"
        The neighbour search used when indices are not passed in.
    """
    src = as_points(source_xyz, "source xyz")
    tgt = as_points(target_xyz, "target xyz")
    if len(src) < 1 or len(tgt) < 2:
        raise InputError(
            f"need at least 1 source and 2 target points, got {len(src)} and {len(tgt)}"
        )
    spacing = None
    if eps1 is None or eps2 is None or search == "grid":
        spacing = median_spacing(src if len(src) >= 2 else tgt)
    eps1 = 1.5 * spacing if eps1 is None else float(eps1)
    eps2 = 3.0 * spacing if eps2 is None else float(eps2)
    k = int(min(max(k, 1), len(tgt)))
    s_index = source_index if source_index is not None else build_index(src, search, spacing)
    t_index = target_index if target_index is not None else build_index(tgt, search, spacing)

    # step 1 and the reverse nearest map (target -> source), used by steps 2 and 4
    _, q1 = t_index.query(src, 1)
    q1 = _clip_missing(q1[:, 0], len(tgt), t_index, src)
    _, back = s_index.query(tgt, 1)
    back = _clip_missing(back[:, 0], len(src), s_index, tgt)
    # step 2 and 3
    p_prime = back[q1]
    la = np.linalg.norm(src - src[p_prime], axis=1)
    chosen = q1.copy()
    step = np.where(la <= eps1, 3, 0).astype(np.int8)
    confidence = (step == 3).astype(np.float64)

    # step 4 on the rejected points
    todo = np.flatnonzero(step == 0)
    if len(todo):
        order = np.argsort(
            back, kind="stable"
        )  # target points grouped by their nearest source point
        group_start = np.searchsorted(back[order], np.arange(len(src)))
        group_count = np.bincount(back, minlength=len(src))
        n_cand = int(min(fallback_candidates, len(src)))
        dpj, pj = s_index.query(src[todo], n_cand)
        pj = np.minimum(pj, len(src) - 1)
        usable = (dpj < eps2) & (group_count[pj] > 0)
        has = usable.any(axis=1)
        first = np.argmax(usable, axis=1)  # the nearest usable P_j (query results are ascending)
        rows = np.flatnonzero(has)
        best_p = pj[rows, first[rows]]
        # among the Q_j mapped to that P_j, the one nearest to it
        best_q = _nearest_in_group(best_p, order, group_start, group_count, tgt, src)
        hit = todo[rows]
        chosen[hit] = best_q
        step[hit] = 4
        confidence[hit] = np.clip(1.0 - dpj[rows, first[rows]] / eps2, 0.05, 1.0)

    # step 5
    _, index = t_index.query(tgt[chosen], k)
    index = _clip_missing_rows(index, len(tgt), chosen)
    return Correspondences(
        index=index, chosen=chosen, step=step, valid=step > 0, confidence=confidence
    )


def _nearest_in_group(
    p: NDArray[np.intp],
    order: NDArray[np.intp],
    start: NDArray[np.intp],
    count: NDArray[np.intp],
    tgt: NDArray[np.float64],
    src: NDArray[np.float64],
) -> NDArray[np.intp]:
    """For each source index in ``p``, the target point of its group nearest to ``src[p]``."""
    c = count[p]
    owner = np.repeat(np.arange(len(p)), c)
    flat = np.repeat(start[p], c) + np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
    q = order[flat]
    d = np.linalg.norm(tgt[q] - src[p[owner]], axis=1)
    srt = np.lexsort((d, owner))
    first = np.searchsorted(owner[srt], np.arange(len(p)))
    return q[srt[first]]


def _clip_missing(
    idx: NDArray[np.intp], n: int, index: NeighbourIndex, pts: NDArray[np.float64]
) -> NDArray[np.intp]:
    """Grid queries with no candidate in their 27 cells return ``n``: fall back to an exact search."""
    missing = idx >= n
    if missing.any():
        _, fix = cKDTree(index.xyz).query(pts[missing], k=1, workers=-1)
        idx = idx.copy()
        idx[missing] = fix
    return idx


def _clip_missing_rows(
    index: NDArray[np.intp], n: int, chosen: NDArray[np.intp]
) -> NDArray[np.intp]:
    """Missing k-NN slots (grid search, sparse region) repeat the chosen point itself."""
    return np.where(index >= n, chosen[:, None], index)
