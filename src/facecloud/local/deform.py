"""Local motion method "deform": an embedded deformation graph (Sumner et al. 2007), beyond the paper.

:func:`fit_deformation` fits per-node rotations and translations that carry the
source onto the target (point-to-plane + point-to-point data, as-rigid-as-possible
rigidity annealed from stiff to soft, optional pinned landmarks); the correct
corresponding points are then searched from the deformed source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import as_points, as_rng, median_spacing
from facecloud.local.correct import correct_correspondences
from facecloud.local.search import KDTreeIndex

__all__ = ["DeformationGraph", "fit_deformation"]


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
    edges = (np.repeat(np.arange(m), kn - 1), nb[:, 1:].ravel())
    t_index = KDTreeIndex(tgt)
    pins = None
    if landmarks is not None and len(landmarks[0]):
        lm_idx = np.asarray(landmarks[0], dtype=np.intp)
        lm_q = as_points(landmarks[1], "landmarks")
        lm_w, lm_nodes = graph.weights(src[lm_idx])[1], graph.weights(src[lm_idx])[0]
        pins = (src[lm_idx], lm_q, lm_nodes, lm_w)
    for stage, lam in enumerate(stiffness):
        for _ in range(iterations_per_stage):
            r_local = np.einsum(
                "nbij,nbj->nbi", R[idx], v[:, None, :] - nodes[idx]
            )  # R_k (v - g_k)
            moved = np.einsum("nb,nbi->ni", w, r_local + nodes[idx] + t[idx])
            moved_n = np.einsum("nb,nbij,nj->ni", w, R[idx], vn)
            moved_n /= np.maximum(np.linalg.norm(moved_n, axis=1, keepdims=True), 1e-12)
            q, qn, c = _targets(moved, moved_n, tgt, tgt_n, t_index, spacing, labels, sample, stage)
            rows = _Rows()
            rows.data(r_local, w, idx, moved - q, qn, c, point_weight)
            # rigidity rows, weighted relative to the data term's size
            rows.rigidity(R, nodes, t, edges, lam * max(c.sum(), 1.0) / max(len(edges[0]), 1))
            if pins is not None:
                rows.landmarks(
                    R, nodes, t, pins, landmark_weight * max(c.sum(), 1.0) / len(pins[0])
                )
            x = rows.solve(6 * m).reshape(m, 6)
            R = _rodrigues(x[:, :3]) @ R
            t = t + x[:, 3:]
    return DeformationGraph(nodes, R, t, radius)


class _Rows:
    """The weighted rows of one Gauss-Newton step, as a sparse system over (m, 6) node parameters.

    Each node's parameters are a rotation increment (3) and a translation (3);
    a row is ``J[row] . x + rhs[row]`` with weight ``wt[row]``.
    """

    def __init__(self) -> None:
        self.rows: list[NDArray[np.intp]] = []
        self.cols: list[NDArray[np.intp]] = []
        self.vals: list[NDArray[np.float64]] = []
        self.rhs: list[NDArray[np.float64]] = []
        self.wt: list[NDArray[np.float64]] = []
        self.n = 0

    def _add(self, rows, cols, vals, rhs, wt, count: int) -> None:
        self.rows.append(self.n + rows)
        self.cols.append(cols)
        self.vals.append(vals)
        self.rhs.append(rhs)
        self.wt.append(wt)
        self.n += count

    def data(self, r_local, w, idx, res, qn, c, point_weight: float) -> None:
        """Point-to-plane rows (weight ``c``) and point-to-point rows (weight ``point_weight * c``).

        r_local (n, b, 3): ``R_k (v - g_k)`` of each sample point's ``b`` blend
        nodes; w (n, b) blend weights; idx (n, b) node indices; res (n, 3) the
        deformed point minus its target point; qn (n, 3) target normals.
        """
        n = len(res)
        # per (point, node) Jacobian blocks A = w [-[r]x, I]  (n, b, 3, 6)
        A = np.concatenate([-_skew(r_local), np.broadcast_to(np.eye(3), (*r_local.shape, 3))], -1)
        A = A * w[:, :, None, None]
        cols = (6 * idx[:, :, None] + np.arange(6)).reshape(n, -1)  # (n, b*6)
        per_point = np.repeat(np.arange(n), cols.shape[1])
        J_pl = np.einsum("nd,nbdk->nbk", qn, A).reshape(n, -1)
        self._add(per_point, cols.ravel(), J_pl.ravel(), np.einsum("nd,nd->n", qn, res), c, n)
        for d in range(3):
            vals = A[:, :, d, :].reshape(n, -1).ravel()
            self._add(per_point, cols.ravel(), vals, res[:, d], point_weight * c, n)

    def rigidity(self, R, nodes, t, edges, lam: float) -> None:
        """As-rigid-as-possible rows ``R_a (g_b - g_a) + g_a + t_a - (g_b + t_b)`` per node edge (a, b)."""
        ea, eb = edges
        d_ab = nodes[eb] - nodes[ea]
        Rd = np.einsum("eij,ej->ei", R[ea], d_ab)
        e = Rd + nodes[ea] + t[ea] - nodes[eb] - t[eb]
        dRd = -_skew(Rd)  # (E, 3, 3)
        ids = np.arange(len(ea))
        for d in range(3):
            self.rows += [self.n + np.repeat(ids, 3), self.n + ids, self.n + ids]
            self.cols += [(6 * ea[:, None] + np.arange(3)).ravel(), 6 * ea + 3 + d, 6 * eb + 3 + d]
            self.vals += [dRd[:, d, :].ravel(), np.ones(len(ea)), -np.ones(len(ea))]
            self.rhs.append(e[:, d])
            self.wt.append(np.full(len(ea), lam))
            self.n += len(ea)

    def landmarks(self, R, nodes, t, pins, lam: float) -> None:
        """Point-to-point rows pulling each pinned source point onto its target position."""
        p_src, p_tgt, lm_nodes, lm_w = pins
        n = len(p_src)
        r_lm = np.einsum("nbij,nbj->nbi", R[lm_nodes], p_src[:, None, :] - nodes[lm_nodes])
        p_lm = np.einsum("nb,nbi->ni", lm_w, r_lm + nodes[lm_nodes] + t[lm_nodes])
        A_lm = np.concatenate([-_skew(r_lm), np.broadcast_to(np.eye(3), (*r_lm.shape, 3))], -1)
        A_lm = A_lm * lm_w[:, :, None, None]
        c_lm = (6 * lm_nodes[:, :, None] + np.arange(6)).reshape(n, -1)
        per_point = np.repeat(np.arange(n), c_lm.shape[1])
        for d in range(3):
            vals = A_lm[:, :, d, :].reshape(n, -1).ravel()
            self._add(per_point, c_lm.ravel(), vals, p_lm[:, d] - p_tgt[:, d], np.full(n, lam), n)

    def solve(self, n_par: int) -> NDArray[np.float64]:
        """The damped Gauss-Newton step: ``(J^T W J + eps I) x = -J^T W rhs`` (sparse LU)."""
        from scipy.sparse import coo_matrix, identity
        from scipy.sparse.linalg import spsolve

        rows = np.concatenate(self.rows)
        J = coo_matrix(
            (np.concatenate(self.vals), (rows, np.concatenate(self.cols))), shape=(self.n, n_par)
        ).tocsr()
        rhs = np.concatenate(self.rhs)
        wt = np.concatenate(self.wt)
        JtW = J.T.multiply(wt[None, :]).tocsr()
        H = (JtW @ J + 1e-6 * max(wt.max(), 1.0) * identity(n_par)).tocsc()
        return spsolve(H, -(JtW @ rhs))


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
