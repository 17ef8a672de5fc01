"""Local face motion beyond the paper: coarse-to-fine local rigid patches (point-to-plane only).

Why: nearest neighbours cannot see a point sliding along a surface that keeps
its shape (RESEARCH.md), and a point-to-point pull toward them actively
resists that slide. A curved *patch* of skin, though, fixes its own rigid
motion, tangential part included, the way a whole head fixes the ICP of
eq. (1). So the source is covered by overlapping patches around nodes (voxel
subsample of the current positions, node spacing R / 2, Gaussian weights of
width R); each node solves the paper's point-to-plane system (eq. 1, the same
6x6 normal equations as :func:`facecloud.registration.point_to_plane_system`,
with a Tukey kernel) for a small twist about its centre; node twists are
smoothed over neighbouring nodes and blended onto the points. The patch radius
shrinks from the whole lower face (60 mm) to features (15 mm): big patches
first catch the motion that only their curvature reveals, small ones then fit
the detail.

Two additions (second round, measured with ``benchmarks/bench_morph.py
quality``; ratios are mean correspondence error / nearest neighbours after ICP):

* Colour: geometry cannot see skin sliding along a surface that keeps its
  shape (the synthetic jaw's rotation about its hinge moves the chin 37 mm
  almost entirely tangentially; with geometry alone the chin's error was 38 mm
  and only ~0 % of its motion was found). When both clouds carry colours, each
  sample adds the photometric row of Park et al. 2017 ("Colored point cloud
  registration"): its intensity against the target's, read on the nearest
  target point's tangent plane through the intensity gradient there
  (:func:`intensity_gradient`), same twist parametrisation and Tukey kernel.
  Synthetic pairs: smile 0.56 -> 0.27, jaw_open 1.00 -> 0.76, surprise 1.03
  -> 0.54 (weight flat between 8e4 and 6e5 x spacing**2).
* Momentum: a slide revealed only by curvature is found in many small steps
  the same way (20 iterations instead of 5 took the four large-motion pairs
  from 0.72 to 0.61); heavy-ball momentum on the node twists (0.8 of the
  previous step, within a level) gets there at the cost of 5. With colour:
  mean over the 8 pairs 0.61 -> 0.54 (synthetic jaw_open 0.76 -> 0.58,
  surprise 0.54 -> 0.23, ICT jawOpen 0.70 -> 0.63; Spacetime smile worse,
  0.61 -> 0.68). On geometry alone it is neutral (0.732 -> 0.741 over the 8).

* Anchors (third round): a jaw that opens rotates the chin about its hinge,
  which slides the skin along a surface of nearly the same shape: neither
  curvature nor, without colour, intensity sees it, and the chin stayed ~20 mm
  short (ICT jawOpen: 37 % of the >20 mm movers' motion found). A few pairs of
  landmarks fix it: 5 true correspondences on the jaw took that pair's mean
  error from 4.5 to 2.1 mm. The pipeline detects the lips' inner edges on the
  mid-line with :func:`facecloud.partition.detect_landmarks` and anchors them
  at the two coarse patch sizes, where the fine sizes can still correct their
  few millimetres of detection error. Mean of the 8 pairs 2.57 -> 1.94 mm
  (synthetic jaw_open 3.65 -> ~1.0, ICT jawOpen 4.59 -> ~2.6).

Tried and not kept: larger gates at the coarse levels or an extra 80/100 mm
level (the gates pass 90-100 % of the synthetic jaw's points already; mixed
results per pair), no smoothing of the node twists (worse, 0.744 vs 0.732).

The field is estimated on a subsample of the source and carried to every
point by Gaussian-weighted averaging of the subsample's displacements (the
field is smooth at the finest patch size). Lengths are in the clouds' unit;
``levels`` default to millimetre-sized faces.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import as_points, as_rng
from facecloud.registration.system import TUKEY_C, mad_scale, normal_equations, robust_weights

__all__ = ["carry_field", "intensity_gradient", "patch_field"]

LEVELS_MM = (60.0, 40.0, 25.0, 15.0)


def _voxel_nodes(x: NDArray[np.float64], size: float) -> NDArray[np.float64]:
    """One point per occupied voxel of edge ``size`` (the first in input order)."""
    key = np.floor(x / size).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return x[np.sort(first)]


def intensity_gradient(
    xyz: ArrayLike,
    normals: ArrayLike,
    intensity: ArrayLike,
    width: float,
    at: ArrayLike | None = None,
    k: int = 16,
    tree: cKDTree | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Local intensity and its gradient in the tangent plane (Park et al. 2017).

    xyz, normals : (m, 3); intensity : (m,) (e.g. the mean of RGB in [0, 1]).
    width : Gaussian width of the weights over the ``k`` nearest neighbours (cloud unit).
    at : indices of the points to evaluate (default all).
    Returns ``(intensity (a,), gradient (a, 3))`` at those points: the weighted
    least-squares plane ``c_j = c + g . (p_j - p_i)`` over the neighbours'
    offsets projected on the point's tangent plane; ``g`` (intensity per cloud
    unit) lies in that plane, ``c`` is the smoothed intensity.
    """
    pts = as_points(xyz, "xyz")
    nrm = as_points(normals, "normals")
    c = np.asarray(intensity, dtype=np.float64).reshape(len(pts))
    at = np.arange(len(pts)) if at is None else np.asarray(at, dtype=np.intp)
    tree = cKDTree(pts) if tree is None else tree
    k = min(k, len(pts))
    d, nb = tree.query(pts[at], k=k, workers=-1 if len(at) > 10_000 else 1)
    d, nb = d.reshape(len(at), k), nb.reshape(len(at), k)
    w = np.exp(-((d / width) ** 2))
    n = nrm[at]
    # a tangent basis (u, v) per point
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(n, helper)
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    v = np.cross(n, u)
    off = pts[nb] - pts[at][:, None, :]
    basis = np.stack(
        [np.ones((len(at), k)), np.einsum("nkj,nj->nk", off, u), np.einsum("nkj,nj->nk", off, v)],
        axis=2,
    )
    A = np.einsum("nk,nki,nkj->nij", w, basis, basis)
    A += (1e-9 + 1e-6 * np.trace(A, axis1=1, axis2=2))[:, None, None] * np.eye(3)
    sol = np.linalg.solve(A, np.einsum("nk,nki,nk->ni", w, basis, c[nb])[..., None])[..., 0]
    return sol[:, 0], sol[:, 1:2] * u + sol[:, 2:3] * v


def patch_field(
    source_xyz: ArrayLike,
    source_normals: ArrayLike,
    target_xyz: ArrayLike,
    target_normals: ArrayLike,
    spacing: float,
    *,
    levels: tuple[float, ...] = LEVELS_MM,
    iterations: int | tuple[int, ...] = 8,
    damping: float = 3e-3,
    neighbours: int = 6,
    sample: int = 5000,
    normal_agreement: float = 0.6,
    target_tree: cKDTree | None = None,
    rng: np.random.Generator | int | None = None,
    source_colors: ArrayLike | None = None,
    target_colors: ArrayLike | None = None,
    color_weight: float = 2e5,
    momentum: float = 0.8,
    anchors: tuple[ArrayLike, ArrayLike] | None = None,
    anchor_weight: float = 1.0,
    anchor_min_radius: float = 40.0,
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Displacements that carry source points onto the target, estimated on a subsample.

    source_xyz, source_normals : (n, 3) the source, already rigidly aligned
        into the target's frame (after the global motion).
    target_xyz, target_normals : (m, 3).
    spacing : median point spacing (sets the correspondence gates).
    levels : patch radii R, coarse to fine, in the clouds' unit.
    iterations : point-to-plane iterations per level (correspondences re-found each time);
        one number for every level or one per level.
    damping : Levenberg damping of each node's 6x6 system, relative to its trace;
        keeps directions a patch cannot see (a flat patch's slide) at zero so
        that the neighbours' smoothing fills them in.
    sample : source points used to estimate the field.
    source_colors, target_colors : (n, 3), (m, 3) in [0, 1], or None. With both
        (and ``color_weight > 0``) each sampled point also contributes a
        photometric row (Park et al. 2017): its own intensity against the
        target's, read on the nearest target point's tangent plane through the
        intensity gradient there (:func:`intensity_gradient`).
    color_weight : weight of a photometric row (intensity difference) against a
        point-to-plane row (distance), times ``spacing**2`` so that it does not
        depend on the unit.
    momentum : fraction of a node's previous step added to its next one (within a
        level); 0 = plain Gauss-Newton steps.
    anchors : ``(source indices (a,), target positions (a, 3))``: landmark pairs that
        pull the sampled source points (the indices join the sample) toward the
        target positions with point-to-point rows, at the patch radii
        ``>= anchor_min_radius`` only.
    anchor_weight : an anchor's rows weigh this many times the mean of what one
        sample's rows weigh (their squared directions), so that the balance does
        not depend on whether colour rows are present.

    Returns ``(displacement (s, 3), sample_index (s,))``: the displacement of
    each sampled source point; :func:`carry_field` spreads it to all points.
    """
    src = as_points(source_xyz, "source_xyz")
    nrm = as_points(source_normals, "source_normals")
    tgt = as_points(target_xyz, "target_xyz")
    tnrm = as_points(target_normals, "target_normals")
    gen = as_rng(rng)
    idx = np.arange(len(src))
    if len(src) > sample:
        idx = np.sort(gen.choice(len(src), size=sample, replace=False))
    if anchors is not None:
        a_idx = np.asarray(anchors[0], dtype=np.intp)
        a_pos = as_points(anchors[1], "anchor positions")
        idx = np.union1d(idx, a_idx)
        a_at = np.searchsorted(idx, a_idx)
    X = src[idx].copy()
    N = nrm[idx].copy()
    tree = cKDTree(tgt) if target_tree is None else target_tree
    use_color = color_weight > 0 and source_colors is not None and target_colors is not None
    if use_color:
        # the target's intensity planes, computed where a sample lands (cached); the
        # samples' own intensity smoothed the same way over all source points
        ti = np.asarray(target_colors, float).mean(axis=1)
        ct, gt = np.zeros(len(tgt)), np.zeros((len(tgt), 3))
        done = np.zeros(len(tgt), dtype=bool)
        cs, _ = intensity_gradient(
            src, nrm, np.asarray(source_colors, float).mean(axis=1), 2.0 * spacing, at=idx
        )
        lam_c = color_weight * spacing**2
    per_level = np.broadcast_to(np.asarray(iterations, dtype=int), (len(levels),))
    for R, n_it in zip(levels, per_level, strict=True):
        nodes = _voxel_nodes(X, 0.5 * R)
        M = len(nodes)
        k = min(neighbours, M)
        node_tree = cKDTree(nodes)
        _, node_nb = node_tree.query(nodes, k=min(7, M))
        node_nb = node_nb.reshape(M, -1)
        prev = np.zeros((M, 6))
        for _ in range(int(n_it)):
            dn, kn = node_tree.query(X, k=k)
            dn, kn = dn.reshape(len(X), k), kn.reshape(len(X), k)
            w = np.exp(-((dn / R) ** 2)) * (dn < 1.5 * R)
            # one thread: scipy starts threads per call, which costs more than a
            # few thousand queries
            d, j = tree.query(X, k=1)
            q, nq = tgt[j], tnrm[j]
            r = np.einsum("ij,ij->i", X - q, nq)
            gate = max(3.0 * spacing, 0.25 * R)
            ok = (d < gate) & (np.einsum("ij,ij->i", N, nq) > normal_agreement)
            if ok.sum() < 6:
                break
            # the kernel's scale never drops below the gate's: the points that moved are the
            # ones with large residuals, and a scale from the (mostly still) majority would
            # reject exactly them
            s = max(mad_scale(r[ok]), gate / TUKEY_C)
            rw = robust_weights(r, "tukey", s) * ok
            rows = [nq]  # the direction each row measures motion along
            res = [r]
            rws = [rw]
            if use_color:
                # photometric rows (Park et al. 2017): the target's intensity at X's
                # projection on q's tangent plane minus X's own; d(rc)/d(motion) = g
                new = np.unique(j[~done[j]])
                if len(new):
                    ct[new], gt[new] = intensity_gradient(
                        tgt, tnrm, ti, 2.0 * spacing, at=new, tree=tree
                    )
                    done[new] = True
                g = gt[j]
                rc = ct[j] + np.einsum("ij,ij->i", g, X - q) - cs
                sc = max(mad_scale(rc[ok]), 0.02)
                rows.append(g)
                res.append(rc)
                rws.append(lam_c * robust_weights(rc, "tukey", sc) * ok)
            every = slice(None)  # the rows every sample has
            blocks = [(every, d_, r_, w_) for d_, r_, w_ in zip(rows, res, rws, strict=True)]
            if anchors is not None and anchor_min_radius <= R:
                # landmark anchors at the coarse sizes (they are a few mm off; the fine
                # sizes fit the detail from the surface alone): three point-to-point rows
                # each, weighing ``anchor_weight`` times what an average sample's rows
                # tell about its translation (so that colour rows do not drown them)
                info = sum(
                    v * np.einsum("ij,ij->i", d_, d_) for v, d_ in zip(rws, rows, strict=True)
                )
                aw = anchor_weight * max(float(np.mean(info[ok])) if ok.any() else 1.0, 1e-12)
                for axis in range(3):
                    e = np.zeros((len(a_at), 3))
                    e[:, axis] = 1.0
                    blocks.append((a_at, e, X[a_at, axis] - a_pos[:, axis], np.full(len(a_at), aw)))
            pk = np.concatenate([kn[at].ravel() for at, *_ in blocks])
            pw = np.concatenate([(w[at] * v[:, None]).ravel() for at, _, _, v in blocks])
            dirs = np.concatenate([np.repeat(d_, k, axis=0) for _, d_, _, _ in blocks])
            rel = np.concatenate(
                [(X[at][:, None, :] - nodes[kn[at]]).reshape(-1, 3) for at, *_ in blocks]
            )
            rr = np.concatenate([np.repeat(r_, k) for _, _, r_, _ in blocks])
            # one row per (point, node, term), eq. 1 about the node: one 6x6 system per node
            C, b = normal_equations(rel, dirs, rr, pw, groups=pk, n_groups=M)
            diag = np.array([R * R] * 3 + [1.0] * 3)
            lam = damping * np.trace(C, axis1=1, axis2=2) / 6.0 + 1e-12
            C[:, np.arange(6), np.arange(6)] += lam[:, None] * diag
            # heavy-ball momentum: point-to-plane sees a slide along a curved surface
            # only through the curvature, so it takes many small steps the same way
            x = np.linalg.solve(C, b[..., None])[..., 0] + momentum * prev
            for _ in range(2):  # couple neighbouring patches (as-rigid-as-possible, cheaply)
                x = 0.5 * x + 0.5 * x[node_nb].mean(axis=1)
            prev = x
            wn = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
            om, tt = x[kn, :3], x[kn, 3:]
            X = X + np.einsum("ik,ikj->ij", wn, np.cross(om, X[:, None, :] - nodes[kn]) + tt)
            N = N + np.einsum("ik,ikj->ij", wn, np.cross(om, N[:, None, :]))
            N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    return X - src[idx], idx


def carry_field(
    xyz: ArrayLike,
    sample_xyz: ArrayLike,
    sample_displacement: ArrayLike,
    width: float,
    k: int = 8,
) -> NDArray[np.float64]:
    """Spread displacements known at ``sample_xyz`` (s, 3) to every point of ``xyz`` (n, 3).

    Gaussian weights of ``width`` over the ``k`` nearest samples; (n, 3).
    """
    pts = as_points(xyz)
    smp = as_points(sample_xyz, "sample_xyz")
    disp = as_points(sample_displacement, "sample_displacement")
    k = min(k, len(smp))
    d, j = cKDTree(smp).query(pts, k=k, workers=-1)
    d, j = d.reshape(len(pts), k), j.reshape(len(pts), k)
    w = np.exp(-((d / width) ** 2)) + 1e-12
    return np.einsum("ik,ikj->ij", w, disp[j]) / w.sum(axis=1, keepdims=True)
