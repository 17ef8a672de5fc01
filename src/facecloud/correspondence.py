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
    target_neighbours: ArrayLike | None = None,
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
    target_neighbours : (m, >= k) int, optional
        Each target point's nearest target points, itself first, ascending
        (the normals stage's plane-fit neighbourhoods): step 5 then looks them
        up instead of searching.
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
    if target_neighbours is not None and np.shape(target_neighbours)[1] >= k:
        if len(target_neighbours) != len(tgt):
            raise InputError(
                f"target_neighbours has {len(target_neighbours)} rows for {len(tgt)} target points"
            )
        index = np.asarray(target_neighbours)[chosen, :k]
    else:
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


# -- beyond the paper: a smooth non-rigid deformation (embedded deformation graph) --------


@dataclass(frozen=True)
class DeformationGraph:
    """An embedded deformation graph (Sumner et al. 2007) fitted from a source to a target.

    nodes : (m, 3) node positions ``g_k`` (source frame).
    rotations : (m, 3, 3) per-node rotations ``R_k``; translations : (m, 3) ``t_k``.
    radius : node spacing used to build it (cloud unit).

    A point ``v`` moves to ``sum_k w_k (R_k (v - g_k) + g_k + t_k)`` over its
    ``n_blend`` nearest nodes with ``w_k`` proportional to ``(1 - d_k / d_max)^2``
    (``d_max``: distance to the next-nearest node).
    """

    nodes: NDArray[np.float64]
    rotations: NDArray[np.float64]
    translations: NDArray[np.float64]
    radius: float
    n_blend: int = 4

    def weights(self, xyz: ArrayLike) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
        """(n, n_blend) node indices and blend weights of every point."""
        return _blend(self.nodes, as_points(xyz), self.n_blend)

    def apply(
        self, xyz: ArrayLike, normals: ArrayLike | None = None
    ) -> tuple[NDArray[np.float64], NDArray[np.float64] | None]:
        """Deformed positions (n, 3) and, when given, deformed unit normals (n, 3)."""
        pts = as_points(xyz)
        idx, w = self.weights(pts)
        R = self.rotations[idx]  # (n, b, 3, 3)
        local = pts[:, None, :] - self.nodes[idx]
        moved = np.einsum("nbij,nbj->nbi", R, local) + self.nodes[idx] + self.translations[idx]
        out = np.einsum("nb,nbi->ni", w, moved)
        if normals is None:
            return out, None
        nrm = np.einsum("nb,nbij,nj->ni", w, R, as_points(normals, "normals"))
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        return out, nrm


def _blend(nodes: NDArray[np.float64], pts: NDArray[np.float64], n_blend: int):
    k = int(min(n_blend + 1, len(nodes)))
    d, i = cKDTree(nodes).query(pts, k=k, workers=-1)
    d, i = d.reshape(len(pts), k), i.reshape(len(pts), k)
    if k == 1:
        return i, np.ones((len(pts), 1))
    dmax = d[:, -1:] + 1e-12
    w = (1.0 - d[:, :-1] / dmax) ** 2
    w /= np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
    return i[:, :-1], w


def _skew(v: NDArray[np.float64]) -> NDArray[np.float64]:
    """(..., 3) -> (..., 3, 3) cross-product matrices."""
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def _rodrigues(w: NDArray[np.float64]) -> NDArray[np.float64]:
    """(m, 3) rotation vectors -> (m, 3, 3) matrices."""
    theta = np.linalg.norm(w, axis=1)[:, None, None]
    K = _skew(w / np.maximum(theta[:, :, 0], 1e-12))
    eye = np.eye(3)[None]
    return eye + np.sin(theta) * K + (1.0 - np.cos(theta)) * (K @ K)


def _subsample(xyz: NDArray[np.float64], radius: float) -> NDArray[np.intp]:
    """Indices of points at least about ``radius`` apart (voxel grid, the point nearest each voxel centre)."""
    cell = np.floor(xyz / radius).astype(np.int64)
    _, inverse = np.unique(cell, axis=0, return_inverse=True)
    inverse = inverse.ravel()
    centre = (cell + 0.5) * radius
    d = np.linalg.norm(xyz - centre, axis=1)
    order = np.lexsort((d, inverse))
    first = np.ones(len(order), dtype=bool)
    first[1:] = inverse[order][1:] != inverse[order][:-1]
    return np.sort(order[first])


def fit_deformation(
    source_xyz: ArrayLike,
    source_normals: ArrayLike,
    target_xyz: ArrayLike,
    target_normals: ArrayLike,
    node_spacings: float = 10.0,
    sample_points: int = 4000,
    stiffness: tuple[float, ...] = (100.0, 30.0, 10.0, 3.0, 1.0, 0.3, 0.1),
    iterations_per_stage: int = 2,
    point_weight: float = 0.1,
    landmarks: tuple[NDArray[np.intp], NDArray[np.float64]] | None = None,
    landmark_weight: float = 0.5,
    labels: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
    rng: np.random.Generator | int | None = None,
) -> DeformationGraph:
    """Fit an embedded deformation graph taking the source onto the target (same frame).

    Energy, minimised by Gauss-Newton (sparse normal equations, ``scipy.sparse``
    LU solve) over per-node rotation increments and translations::

        E = sum_i c_i [ (n_qi . (v_i' - q_i))^2 + point_weight |v_i' - q_i|^2 ]      data
          + lambda * sum_(a,b) | R_a (g_b - g_a) + g_a + t_a - (g_b + t_b) |^2        rigidity (ARAP)
          + landmark_weight * sum_l | v_l' - q_l |^2                                    landmarks

    ``q_i`` are re-found every iteration by :func:`correct_correspondences` from
    the deformed points (``c_i``: its confidence times normal compatibility);
    ``lambda`` is annealed through ``stiffness`` (relative to the data term),
    from stiff (nearly rigid) to soft. The fit runs on ``sample_points`` source
    points; :meth:`DeformationGraph.apply` moves any point.

    landmarks : (source indices (L,), target positions (L, 3)) pinned pairs.
    labels : (source labels (n,), target labels (m,)): correspondences only
        within the same label (face partition).
    """
    from scipy.sparse import coo_matrix, identity
    from scipy.sparse.linalg import spsolve

    from facecloud.cloud import as_rng

    src = as_points(source_xyz, "source xyz")
    src_n = as_points(source_normals, "source normals")
    tgt = as_points(target_xyz, "target xyz")
    tgt_n = as_points(target_normals, "target normals")
    spacing = median_spacing(src)
    gen = as_rng(rng)
    sample = np.sort(gen.choice(len(src), size=min(sample_points, len(src)), replace=False))
    radius = node_spacings * spacing
    nodes = src[_subsample(src, radius)]
    m = len(nodes)
    R = np.tile(np.eye(3), (m, 1, 1))
    t = np.zeros((m, 3))
    graph = DeformationGraph(nodes, R, t, radius)
    v, vn = src[sample], src_n[sample]
    idx, w = graph.weights(v)
    # node graph: each node tied to its 6 nearest nodes
    kn = int(min(7, m))
    _, nb = cKDTree(nodes).query(nodes, k=kn)
    nb = np.asarray(nb).reshape(m, kn)
    ea = np.repeat(np.arange(m), kn - 1)
    eb = nb[:, 1:].ravel()
    t_index = KDTreeIndex(tgt)
    lm_idx = None
    if landmarks is not None and len(landmarks[0]):
        lm_idx, lm_q = np.asarray(landmarks[0], dtype=np.intp), as_points(landmarks[1], "landmarks")
        lm_w, lm_nodes = graph.weights(src[lm_idx])[1], graph.weights(src[lm_idx])[0]
    n_par = 6 * m
    for stage, lam in enumerate(stiffness):
        for _ in range(iterations_per_stage):
            r_local = np.einsum(
                "nbij,nbj->nbi", R[idx], v[:, None, :] - nodes[idx]
            )  # R_k (v - g_k)
            moved = np.einsum("nb,nbi->ni", w, r_local + nodes[idx] + t[idx])
            moved_n = np.einsum("nb,nbij,nj->ni", w, R[idx], vn)
            moved_n /= np.maximum(np.linalg.norm(moved_n, axis=1, keepdims=True), 1e-12)
            q, qn, c = _targets(moved, moved_n, tgt, tgt_n, t_index, spacing, labels, sample, stage)
            # per (point, node) Jacobian blocks A = w [-[r]x, I]  (n, b, 3, 6)
            A = np.concatenate(
                [-_skew(r_local), np.broadcast_to(np.eye(3), (*r_local.shape, 3))], -1
            )
            A = A * w[:, :, None, None]
            res = moved - q
            cols = (6 * idx[:, :, None] + np.arange(6)).reshape(len(v), -1)  # (n, b*6)
            rows_list, cols_list, vals_list, rhs_list, wt_list = [], [], [], [], []
            n_rows = 0
            # point-to-plane rows
            J_pl = np.einsum("nd,nbdk->nbk", qn, A).reshape(len(v), -1)
            rows_list.append(np.repeat(np.arange(len(v)), cols.shape[1]))
            cols_list.append(cols.ravel())
            vals_list.append(J_pl.ravel())
            rhs_list.append(np.einsum("nd,nd->n", qn, res))
            wt_list.append(c)
            n_rows += len(v)
            # point-to-point rows
            for d in range(3):
                rows_list.append(n_rows + np.repeat(np.arange(len(v)), cols.shape[1]))
                cols_list.append(cols.ravel())
                vals_list.append(A[:, :, d, :].reshape(len(v), -1).ravel())
                rhs_list.append(res[:, d])
                wt_list.append(point_weight * c)
                n_rows += len(v)
            # rigidity rows, weighted relative to the data term's size
            lam_eff = lam * max(c.sum(), 1.0) / max(len(ea), 1)
            d_ab = nodes[eb] - nodes[ea]
            Rd = np.einsum("eij,ej->ei", R[ea], d_ab)
            e = Rd + nodes[ea] + t[ea] - nodes[eb] - t[eb]
            dRd = -_skew(Rd)  # (E, 3, 3)
            for d in range(3):
                r_ids = n_rows + np.arange(len(ea))
                rows_list += [np.repeat(r_ids, 3), r_ids, r_ids]
                cols_list += [
                    (6 * ea[:, None] + np.arange(3)).ravel(),
                    6 * ea + 3 + d,
                    6 * eb + 3 + d,
                ]
                vals_list += [dRd[:, d, :].ravel(), np.ones(len(ea)), -np.ones(len(ea))]
                rhs_list.append(e[:, d])
                wt_list.append(np.full(len(ea), lam_eff))
                n_rows += len(ea)
            if lm_idx is not None:
                r_lm = np.einsum(
                    "nbij,nbj->nbi", R[lm_nodes], src[lm_idx][:, None, :] - nodes[lm_nodes]
                )
                p_lm = np.einsum("nb,nbi->ni", lm_w, r_lm + nodes[lm_nodes] + t[lm_nodes])
                A_lm = np.concatenate(
                    [-_skew(r_lm), np.broadcast_to(np.eye(3), (*r_lm.shape, 3))], -1
                )
                A_lm = A_lm * lm_w[:, :, None, None]
                c_lm = (6 * lm_nodes[:, :, None] + np.arange(6)).reshape(len(lm_idx), -1)
                lam_lm = landmark_weight * max(c.sum(), 1.0) / len(lm_idx)
                for d in range(3):
                    rows_list.append(n_rows + np.repeat(np.arange(len(lm_idx)), c_lm.shape[1]))
                    cols_list.append(c_lm.ravel())
                    vals_list.append(A_lm[:, :, d, :].reshape(len(lm_idx), -1).ravel())
                    rhs_list.append(p_lm[:, d] - lm_q[:, d])
                    wt_list.append(np.full(len(lm_idx), lam_lm))
                    n_rows += len(lm_idx)
            rows = np.concatenate(rows_list)
            J = coo_matrix(
                (np.concatenate(vals_list), (rows, np.concatenate(cols_list))),
                shape=(n_rows, n_par),
            ).tocsr()
            rhs = np.concatenate(rhs_list)
            wt = np.concatenate(wt_list)
            JtW = J.T.multiply(wt[None, :]).tocsr()
            H = (JtW @ J + 1e-6 * max(wt.max(), 1.0) * identity(n_par)).tocsc()
            x = spsolve(H, -(JtW @ rhs)).reshape(m, 6)
            R = _rodrigues(x[:, :3]) @ R
            t = t + x[:, 3:]
    return DeformationGraph(nodes, R, t, radius)


def _targets(moved, moved_n, tgt, tgt_n, t_index, spacing, labels, sample, stage):
    """Correspondences of the deformed sample points on the target, with confidences."""
    if labels is None:
        corr = correct_correspondences(moved, tgt, k=1, target_index=t_index)
        chosen, conf = corr.chosen, corr.confidence.copy()
    else:
        chosen = np.zeros(len(moved), dtype=np.intp)
        conf = np.zeros(len(moved))
        s_lab, t_lab = labels[0][sample], labels[1]
        for lab in np.unique(s_lab):
            si, ti = np.flatnonzero(s_lab == lab), np.flatnonzero(t_lab == lab)
            if len(ti) < 2:
                continue
            corr = correct_correspondences(moved[si], tgt[ti], k=1)
            chosen[si] = ti[corr.chosen]
            conf[si] = corr.confidence
    q, qn = tgt[chosen], tgt_n[chosen]
    facing = np.einsum("nd,nd->n", moved_n, qn)
    conf *= np.clip((facing - 0.3) / 0.5, 0.0, 1.0)  # normal compatibility
    dist = np.linalg.norm(moved - q, axis=1)
    gate = max(20.0 / (stage + 1), 4.0) * spacing  # distance gate shrinks with the stiffness
    conf *= dist < gate
    return q, qn, conf
