"""Local motion method "patch" (beyond the paper): coarse-to-fine local rigid patches.

Nearest neighbours cannot see a point sliding along a surface that keeps its
shape, and a point-to-point pull toward them resists that slide. A curved
*patch* of skin, though, fixes its own rigid motion, tangential part included,
the way a whole head fixes the ICP of eq. (1). So the source is covered by
overlapping patches around nodes (voxel subsample of the current positions,
node spacing R / 2, Gaussian weights of width R); each node solves eq. 1's
point-to-plane normal equations (:func:`facecloud.registration.system.normal_equations`,
Tukey kernel) for a small twist about its centre; node twists are smoothed over
neighbouring nodes and blended onto the points. The radius R shrinks coarse to
fine (``MatchConfig.patch_levels_mm``): big patches catch the motion only their
curvature reveals, small ones fit the detail. Three more kinds of rows join
the point-to-plane ones:

* photometric rows (Park et al. 2017) when both clouds carry colours: a
  sample's intensity against the target's, read on the nearest target point's
  tangent plane through the intensity gradient there (:func:`intensity_gradient`);
* heavy-ball momentum on the node twists within a level (a slide seen only
  through curvature is found in many small steps the same way);
* anchors: landmark pairs pulling with point-to-point rows at the coarse radii
  (an opening jaw slides the chin along a surface of nearly the same shape,
  which neither curvature nor intensity shows).

The field is estimated on a subsample of the source and carried to every point
by :func:`carry_field`. Lengths are in the clouds' unit (mm for the levels).
How the defaults were chosen: docs/experiments/local-motion.md.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, as_points, as_rng
from facecloud.config import MatchConfig
from facecloud.errors import InputError
from facecloud.io.rangeimage import seen_colour
from facecloud.normals import tangent_basis
from facecloud.registration.system import TUKEY_C, mad_scale, normal_equations, robust_weights

__all__ = ["carry_field", "intensity_gradient", "patch_field"]


def _voxel_nodes(x: NDArray[np.float64], size: float) -> NDArray[np.float64]:
    """One point per occupied voxel of edge ``size`` (the first in input order)."""
    key = np.floor(x / size).astype(np.int64)
    key -= key.min(axis=0)
    span = key.max(axis=0) + 1
    flat = (key[:, 0] * span[1] + key[:, 1]) * span[2] + key[:, 2]  # one integer per voxel
    _, first = np.unique(flat, return_index=True)
    return x[np.sort(first)]


def intensity_gradient(
    xyz: ArrayLike,
    normals: ArrayLike,
    intensity: ArrayLike,
    width: float,
    at: ArrayLike | None = None,
    k: int = 16,
    tree: cKDTree | None = None,
    neighbours: NDArray[np.intp] | None = None,
    seen: NDArray[np.bool_] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Local intensity and its gradient in the tangent plane (Park et al. 2017).

    At each evaluated point ``p_i``: the weighted least-squares plane
    ``c_j = c + g . (p_j - p_i)`` over its neighbours' offsets projected on its
    tangent plane (weights ``exp(-(d / width)^2)``, slightly Tikhonov-regularised).

    Parameters
    ----------
    xyz : (m, 3) array_like
        The cloud's points.
    normals : (m, 3) array_like
        Their unit normals.
    intensity : (m,) array_like
        Per point intensity (e.g. the mean of RGB in [0, 1]).
    width : float
        Gaussian width of the weights, in the cloud's unit.
    at : (a,) int array_like, optional
        Indices of the points to evaluate; default all (``a = m``).
    k : int
        Neighbours per point (clipped to ``m``), the point itself included.
    tree : scipy.spatial.cKDTree, optional
        A k-d tree of ``xyz``; built when not given.
    neighbours : (m, k) intp, optional
        The ``k`` nearest neighbours of every point of ``xyz``, ascending, itself first
        (the normals stage's graph); used instead of searching when exactly ``(m, k)``.
    seen : (m,) bool, optional
        The points whose colour the sensor saw; the others carry no weight (an evaluated
        point whose neighbours are all unseen gets ``c`` and ``g`` near 0).

    Returns
    -------
    intensity : (a,) float64
        ``c``, the smoothed intensity at those points.
    gradient : (a, 3) float64
        ``g``, in each point's tangent plane, in intensity per cloud unit.

    Raises
    ------
    InputError
        ``xyz`` or ``normals`` is not ``(m, 3)``.
    """
    pts = as_points(xyz, "xyz")
    nrm = as_points(normals, "normals")
    c = np.asarray(intensity, dtype=np.float64).reshape(len(pts))
    at = np.arange(len(pts)) if at is None else np.asarray(at, dtype=np.intp)
    k = min(k, len(pts))
    if neighbours is not None and neighbours.shape == (len(pts), k):
        nb = neighbours[at]
        off = pts[nb] - pts[at][:, None, :]
        d2 = np.einsum("nkj,nkj->nk", off, off)
    else:
        tree = cKDTree(pts) if tree is None else tree
        d, nb = tree.query(pts[at], k=k, workers=-1 if len(at) > 10_000 else 1)
        d, nb = d.reshape(len(at), k), nb.reshape(len(at), k)
        off = pts[nb] - pts[at][:, None, :]
        d2 = d * d
    w = np.exp(-d2 / (width * width))
    if seen is not None:
        w = w * seen[nb]
    u, v = tangent_basis(nrm[at])
    basis = np.stack(
        [np.ones((len(at), k)), np.einsum("nkj,nj->nk", off, u), np.einsum("nkj,nj->nk", off, v)],
        axis=2,
    )
    weighted = basis * w[..., None]
    A = np.matmul(weighted.transpose(0, 2, 1), basis)
    A += (1e-9 + 1e-6 * np.trace(A, axis1=1, axis2=2))[:, None, None] * np.eye(3)
    b = np.einsum("nki,nk->ni", weighted, c[nb])
    sol = np.linalg.solve(A, b[..., None])[..., 0]
    return sol[:, 0], sol[:, 1:2] * u + sol[:, 2:3] * v


def patch_field(
    source: PointCloud,
    target: PointCloud,
    spacing: float,
    config: MatchConfig | None = None,
    *,
    trees: tuple[cKDTree | None, cKDTree | None] = (None, None),
    neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] = (None, None),
    rng: np.random.Generator | int | None = None,
    anchors: tuple[ArrayLike, ...] | None = None,
    target_border: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Displacements that carry source points onto the target, estimated on a subsample.

    A level whose samples find fewer than 6 target pairs stops there.

    Parameters
    ----------
    source : PointCloud
        The source (n points) with unit normals, already rigidly aligned into the
        target's frame (after the global motion).
    target : PointCloud
        The target (m points) with unit normals. With colours (RGB in [0, 1]) on both
        (and ``patch_color > 0``) each sampled point also contributes a photometric
        row (:func:`intensity_gradient`).
    spacing : float
        Median point spacing, in the clouds' unit (sets the correspondence gates).
    config : MatchConfig, optional
        Its ``patch_*`` and ``anchor*`` settings (default ``MatchConfig()``):
        ``patch_levels_mm`` the radii R coarse to fine; ``patch_iterations``
        point-to-plane iterations per radius (correspondences re-found each time);
        ``patch_damping`` Levenberg damping of each node's 6x6 system relative to
        its trace (directions a patch cannot see stay at zero for the neighbours'
        smoothing to fill in); ``patch_neighbours`` nodes blended at a point;
        ``patch_sample`` source points the field is estimated on;
        ``patch_normal_agreement`` the least cosine between a sample's normal and
        its target point's; ``patch_color`` the weight of a photometric row
        (intensity difference) against a point-to-plane row (distance), times
        ``spacing**2`` so that it does not depend on the unit; ``patch_momentum``
        the fraction of a node's previous step added to its next one within a
        radius; ``anchor`` how many times the mean of what one sample's rows weigh
        (their squared directions) an anchor's rows weigh; ``anchor_min_radius_mm``
        the smallest radius at which anchors pull.
    trees : (scipy.spatial.cKDTree or None, scipy.spatial.cKDTree or None)
        K-d trees of the source's and the target's points, built when None (the
        source's only for the photometric rows).
    neighbours : ((n, 16) intp or None, (m, 16) intp or None)
        The 16-nearest-neighbour graphs of the source's and the target's points (the
        normals stage's, itself first), searched when None; used only by the
        photometric rows (:func:`intensity_gradient`).
    rng : numpy.random.Generator, int or None
        Draws the sample (when ``n > patch_sample``).
    anchors : ((a,) int, (a, 3) float[, (a,) float]), optional
        Landmark pairs, source indices and target positions (the target's frame),
        that pull the sampled source points (the indices join the sample) toward
        the target positions with point-to-point rows; the third, each pair's weight
        in place of ``anchor`` (what :func:`facecloud.local.partition.constraints`
        gives the colour face mesh's pairs).
    target_border : (m,) bool array_like, optional
        The target's border points (holes, image edge, depth jumps:
        :func:`facecloud.preprocess.find_boundary`), which no sample pairs with:
        their positions and normals are the scan's least reliable.

    Returns
    -------
    displacement : (s, 3) float64
        The displacement of each sampled source point (the clouds' unit);
        :func:`carry_field` spreads it to all points.
    sample_index : (s,) intp
        The sampled source points' indices, ascending.

    Raises
    ------
    InputError
        A cloud without normals, ``anchors[1]`` not ``(., 3)``, or ``target_border``
        not ``(m,)``.
    """
    if source.normals is None or target.normals is None:
        raise InputError("patch_field needs normals on the source and the target")
    cfg = config or MatchConfig()
    src, nrm = source.xyz, source.normals
    tgt, tnrm = target.xyz, target.normals
    gen = as_rng(rng)
    idx = np.arange(len(src))
    if len(src) > cfg.patch_sample:
        idx = np.sort(gen.choice(len(src), size=cfg.patch_sample, replace=False))
    pull = None
    if anchors is not None:
        a_idx = np.asarray(anchors[0], dtype=np.intp)
        a_pos = as_points(anchors[1], "anchor positions")
        a_w = np.full(len(a_idx), cfg.anchor)
        if len(anchors) > 2:
            a_w = np.broadcast_to(np.asarray(anchors[2], dtype=np.float64), (len(a_idx),))
        idx = np.union1d(idx, a_idx)
        pull = (np.searchsorted(idx, a_idx), a_pos, a_w)
    X = src[idx].copy()
    N = nrm[idx].copy()
    tree = cKDTree(tgt) if trees[1] is None else trees[1]
    border = None if target_border is None else np.asarray(target_border, dtype=bool)
    if border is not None and border.shape != (len(tgt),):
        raise InputError(f"target_border must be ({len(tgt)},) bool, got {border.shape}")
    photo = None
    if cfg.patch_color > 0 and source.colors is not None and target.colors is not None:
        photo = _Photometric(source, target, idx, spacing, (trees[0], tree), neighbours)
    fit = _Fit(tgt, tnrm, tree, spacing, cfg, border, photo, pull)
    levels = tuple(cfg.patch_levels_mm)
    per_level = np.broadcast_to(np.asarray(cfg.patch_iterations, dtype=int), (len(levels),))
    for R, n_it in zip(levels, per_level, strict=True):
        X, N = _fit_level(X, N, fit, float(R), int(n_it))
    return X - src[idx], idx


@dataclass(frozen=True, eq=False)
class _Fit:
    """What every level's rows see: the target's points (m, 3), normals (m, 3), k-d tree
    and border (m,) bool or None; the spacing; the settings; the photometric rows' data
    (or None) and the anchors (sample positions, target points, weights; or None)."""

    tgt: NDArray[np.float64]
    tnrm: NDArray[np.float64]
    tree: cKDTree
    spacing: float
    cfg: MatchConfig
    border: NDArray[np.bool_] | None
    photo: _Photometric | None
    pull: tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]] | None


def _fit_level(X, N, fit: _Fit, R: float, n_it: int):
    """``n_it`` iterations at patch radius ``R``: the moved sample points (s, 3) and normals (s, 3).

    Nodes are a voxel subsample of the current positions (edge R / 2); each
    iteration re-pairs, solves every node's twist, adds momentum, couples
    neighbouring nodes and blends the twists onto the points.
    """
    cfg, pull = fit.cfg, fit.pull
    nodes = _voxel_nodes(X, 0.5 * R)
    M = len(nodes)
    k = min(cfg.patch_neighbours, M)
    node_tree = cKDTree(nodes)
    _, node_nb = node_tree.query(nodes, k=min(7, M))
    node_nb = node_nb.reshape(M, -1)
    prev = np.zeros((M, 6))
    for _ in range(n_it):
        dn, kn = node_tree.query(X, k=k)
        dn, kn = dn.reshape(len(X), k), kn.reshape(len(X), k)
        w = np.exp(-((dn / R) ** 2)) * (dn < 1.5 * R)
        paired = _rows(X, N, fit, R)
        if paired is None:
            break
        blocks, ok = paired
        if pull is not None and cfg.anchor_min_radius_mm <= R:
            blocks += _anchor_rows(X, blocks, ok, pull)
        photometric = None if fit.photo is None else 1  # _rows' second block
        x = _node_twists(X, N, nodes, kn, w, blocks, R, cfg.patch_damping, photometric)
        x = x + cfg.patch_momentum * prev
        for _ in range(2):  # couple neighbouring patches (as-rigid-as-possible, cheaply)
            x = 0.5 * x + 0.5 * x[node_nb].mean(axis=1)
        prev = x
        # blend: X + sum_k wn_k (om_k x (X - c_k) + t_k) = X + om x X + v, with the
        # blended (om, v) of the nodes' (om, t - om x c)
        wn = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-12)
        about_origin = np.hstack([x[:, :3], x[:, 3:] - np.cross(x[:, :3], nodes)])
        om_v = np.einsum("ik,ikj->ij", wn, about_origin[kn])
        X = X + np.cross(om_v[:, :3], X) + om_v[:, 3:]
        N = N + np.cross(om_v[:, :3], N)
        N /= np.maximum(np.linalg.norm(N, axis=1, keepdims=True), 1e-12)
    return X, N


Block = tuple[
    slice | NDArray[np.intp], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]
]
"""(which samples, directions (a, 3), residuals (a,), weights (a,)): one kind of eq. 1 row."""


class _Photometric:
    """The photometric rows' data: the samples' smoothed intensity, the target's intensity planes.

    The target's planes (:func:`intensity_gradient`) are computed where a sample
    lands, on first use, and cached. Colour the sensor did not see
    (:func:`~facecloud.io.rangeimage.seen_colour`, filled from its neighbours) is no
    evidence: such points enter neither plane, and a sample whose own point or target
    point is one has no photometric row.
    """

    def __init__(
        self, source: PointCloud, target: PointCloud, idx, spacing: float, trees, neighbours
    ):
        """``idx``: the sampled source points; ``trees``: (the source's k-d tree or None,
        the target's); ``neighbours``: their k-NN graphs or None (:func:`patch_field`)."""
        tgt = target.xyz
        self.tgt, self.tnrm, self.tree, self.spacing = tgt, target.normals, trees[1], spacing
        self.graph = neighbours[1]
        self.ti = np.asarray(target.colors, float).mean(axis=1)
        self.ct, self.gt = np.zeros(len(tgt)), np.zeros((len(tgt), 3))
        self.done = np.zeros(len(tgt), dtype=bool)
        seen_s, self.seen_t = seen_colour(source), seen_colour(target)
        self.row_s = None if seen_s is None else seen_s[idx]
        self.cs, _ = intensity_gradient(
            source.xyz,
            source.normals,
            np.asarray(source.colors, float).mean(axis=1),
            2.0 * spacing,
            at=idx,
            tree=trees[0],
            neighbours=neighbours[0],
            seen=seen_s,
        )

    def at(self, j: NDArray[np.intp]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Intensity (a,) and its tangent-plane gradient (a, 3) at target points ``j``."""
        new = np.unique(j[~self.done[j]])
        if len(new):
            self.ct[new], self.gt[new] = intensity_gradient(
                self.tgt,
                self.tnrm,
                self.ti,
                2.0 * self.spacing,
                at=new,
                tree=self.tree,
                neighbours=self.graph,
                seen=self.seen_t,
            )
            self.done[new] = True
        return self.ct[j], self.gt[j]


def _rows(X, N, fit: _Fit, R: float) -> tuple[list[Block], NDArray[np.bool_]] | None:
    """The point-to-plane rows of every sample (and its photometric rows) and which samples paired.

    None with fewer than 6 pairs.

    Each sample pairs with its nearest target point within the gate
    ``max(3 spacings, R / 4)`` whose normal agrees and which is not on the
    target's ``border``; Tukey weights whose scale
    never drops below the gate's (the points that moved are the ones with large
    residuals, and a scale from the mostly still majority would reject them).
    """
    tgt, tnrm, spacing, cfg, photo, border = (
        fit.tgt,
        fit.tnrm,
        fit.spacing,
        fit.cfg,
        fit.photo,
        fit.border,
    )
    # one thread: scipy starts threads per call, which costs more than a few thousand queries
    d, j = fit.tree.query(X, k=1)
    q, nq = tgt[j], tnrm[j]
    r = np.einsum("ij,ij->i", X - q, nq)
    gate = max(3.0 * spacing, 0.25 * R)
    ok = (d < gate) & (np.einsum("ij,ij->i", N, nq) > cfg.patch_normal_agreement)
    if border is not None:
        ok &= ~border[j]
    if ok.sum() < 6:
        return None
    s = max(mad_scale(r[ok]), gate / TUKEY_C)
    every = slice(None)  # the rows every sample has
    blocks: list[Block] = [(every, nq, r, robust_weights(r, "tukey", s) * ok)]
    if photo is not None:
        # photometric rows (Park et al. 2017): the target's intensity at X's
        # projection on q's tangent plane minus X's own; d(rc)/d(motion) = g
        c, g = photo.at(j)
        rc = c + np.einsum("ij,ij->i", g, X - q) - photo.cs
        okc = ok if photo.row_s is None else ok & photo.row_s
        if photo.seen_t is not None:
            okc = okc & photo.seen_t[j]
        sc = max(mad_scale(rc[okc]), 0.02) if okc.any() else 0.02
        lam_c = cfg.patch_color * spacing**2
        blocks.append((every, g, rc, lam_c * robust_weights(rc, "tukey", sc) * okc))
    return blocks, ok


def _anchor_rows(X, blocks: list[Block], ok, pull) -> list[Block]:
    """Three point-to-point rows per anchor, each weighing its weight times an average
    sample's rows.

    What a sample's rows tell about its translation is the weighted sum of
    their squared directions, so colour rows do not drown the anchors.
    """
    at, pos, weight = pull
    info = sum(v * np.einsum("ij,ij->i", d_, d_) for _, d_, _, v in blocks)
    aw = weight * max(float(np.mean(info[ok])) if ok.any() else 1.0, 1e-12)
    out: list[Block] = []
    for axis in range(3):
        e = np.zeros((len(at), 3))
        e[:, axis] = 1.0
        out.append((at, e, X[at, axis] - pos[:, axis], aw))
    return out


def _node_twists(
    X,
    N,
    nodes,
    kn,
    w,
    blocks: list[Block],
    R: float,
    damping: float,
    photometric: int | None = None,
):
    """(M, 6) each node's damped Gauss-Newton twist (rotation, translation) about its centre.

    Every row of every block serves the ``k`` nodes blended at its sample (weights
    ``w`` times the row's): eq. 1 about each node, one 6x6 system per node,
    Levenberg-damped by ``damping`` times its trace (rotation scaled by R).

    ``photometric``: the index of the photometric block. Its rows compare the two scans'
    intensities, which differ by more than the skin's motion: the light stays in the room
    while the face turns (each patch of skin is shaded anew) and the camera's exposure
    changes between captures. So each node fits them with a brightness of its own, an
    offset plus a gradient across the patch's tangent plane (three unknowns,
    :func:`_brightness`), eliminated from its system (the Schur complement): what the
    rows tell of the motion is what an affine change of light cannot explain, the skin's
    own detail.
    """
    rest = [blk for i, blk in enumerate(blocks) if i != photometric]
    C, b = _system(X, nodes, kn, w, rest)
    if photometric is not None:
        C_ph, b_ph = _system(X, nodes, kn, w, [blocks[photometric]])
        B, E, er = _brightness(X, N, nodes, kn, w, blocks[photometric], R)
        Ei = np.linalg.inv(E)
        C = C + C_ph - np.einsum("gpi,gpq,gqj->gij", B, Ei, B)
        b = b + b_ph + np.einsum("gpi,gpq,gq->gi", B, Ei, er)
    diag = np.array([R * R] * 3 + [1.0] * 3)
    lam = damping * np.trace(C, axis1=1, axis2=2) / 6.0 + 1e-12
    C[:, np.arange(6), np.arange(6)] += lam[:, None] * diag
    return np.linalg.solve(C, b[..., None])[..., 0]


def _system(X, nodes, kn, w, blocks: list[Block]):
    """Every node's eq. 1 normal equations ``(M, 6, 6), (M, 6)`` over ``blocks``' rows."""
    return normal_equations(
        np.concatenate([X[at] for at, *_ in blocks]),
        np.concatenate([d_ for _, d_, _, _ in blocks]),
        np.concatenate([r_ for _, _, r_, _ in blocks]),
        np.concatenate([w[at] * v[:, None] for at, _, _, v in blocks]),
        groups=np.concatenate([kn[at] for at, *_ in blocks]),
        n_groups=len(nodes),
        centres=nodes,
    )


_BRIGHTNESS_RIDGE = 1e-6
"""Added to each node's brightness system, relative to its mean diagonal."""


def _brightness(X, N, nodes, kn, w, block: Block, R: float):
    """The coupling of each node's brightness unknowns ``theta`` (offset, gradient in the
    patch's tangent plane) with its twist: a row's residual is ``r + a . x + e . theta``
    with ``e = (1, (p - c) . u / R, (p - c) . v / R)``, ``(u, v)`` spanning the plane normal
    to the mean of the node's samples' normals ``N``. Returns ``B = sum W e a^T``
    (M, 3, 6), ``E = sum W e e^T`` (M, 3, 3, regularised) and ``sum W e r`` (M, 3), the sums
    over each node's rows (``W`` their blend times weight)."""
    at, d, r, v = block
    W = w[at] * v[:, None]  # (rows, k)
    g = kn[at]
    M = len(nodes)
    S = csr_matrix((W.ravel(), (g.ravel(), np.arange(W.size))), shape=(M, W.size))

    def summed(x):  # (rows, k, ...) weighted by W, summed into the nodes: (M, ...)
        return (S @ x.reshape(W.size, -1)).reshape((M, *x.shape[2:]))

    normal = summed(np.broadcast_to(N[at][:, None, :], (*g.shape, 3)))
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-12)
    tu, tv = tangent_basis(normal)
    P = X[at][:, None, :] - nodes[g]  # (rows, k, 3): each row about each of its nodes
    a = np.concatenate(
        [np.cross(P, d[:, None, :]), np.broadcast_to(d[:, None, :], P.shape)], axis=2
    )
    e = np.stack(
        [
            np.ones(g.shape),
            np.einsum("rkj,rkj->rk", P, tu[g]) / R,
            np.einsum("rkj,rkj->rk", P, tv[g]) / R,
        ],
        axis=2,
    )
    E = summed(e[..., :, None] * e[..., None, :])
    # a ridge, relative to the node's own rows, for nodes that cannot see every direction
    ridge = _BRIGHTNESS_RIDGE * np.trace(E, axis1=1, axis2=2) / 3.0 + 1e-300
    E += ridge[:, None, None] * np.eye(3)
    return summed(e[..., :, None] * a[..., None, :]), E, summed(e * r[:, None, None])


def carry_field(
    xyz: ArrayLike,
    sample_xyz: ArrayLike,
    sample_displacement: ArrayLike,
    width: float,
    k: int = 8,
) -> NDArray[np.float64]:
    """Spread displacements known at ``sample_xyz`` to every point of ``xyz``.

    The Gaussian-weighted mean (``exp(-(d / width)^2)``) over the ``k`` nearest samples.

    Parameters
    ----------
    xyz : (n, 3) array_like
        The points to move.
    sample_xyz : (s, 3) array_like
        Where the displacements are known, in the same frame.
    sample_displacement : (s, 3) array_like
        The displacements there.
    width : float
        Gaussian width, in the points' unit.
    k : int
        Samples per point (clipped to ``s``).

    Returns
    -------
    (n, 3) float64
        The displacement of every point.

    Raises
    ------
    InputError
        An input is not ``(., 3)``.
    """
    pts = as_points(xyz)
    smp = as_points(sample_xyz, "sample_xyz")
    disp = as_points(sample_displacement, "sample_displacement")
    k = min(k, len(smp))
    d, j = cKDTree(smp).query(pts, k=k, workers=-1)
    d, j = d.reshape(len(pts), k), j.reshape(len(pts), k)
    w = np.exp(-((d / width) ** 2)) + 1e-12
    return np.einsum("ik,ikj->ij", w, disp[j]) / w.sum(axis=1, keepdims=True)
