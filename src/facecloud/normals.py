"""Stage 3: normals by local plane fitting (Hoppe et al. 1992), consistently oriented.

The normal of a point is the eigenvector of the smallest eigenvalue of the
covariance of its k nearest neighbours. Its sign is chosen toward the sensor
when the cloud knows its camera (or a viewpoint is given), otherwise it is
propagated along a minimum spanning tree of the neighbour graph weighted by
``1 - |n_i . n_j|`` (Hoppe's propagation, vectorised by pointer jumping) and
each connected piece is turned to point away from its centroid (outward for
a face, which bulges toward the viewer, and for a closed surface).

The surface variation ``lambda_0 / (lambda_0 + lambda_1 + lambda_2)`` (Pauly
et al. 2002) comes for free and is kept as the ``curvature`` attribute: the
face partition uses it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix, csr_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, as_points
from facecloud.errors import InputError

__all__ = [
    "estimate_normals",
    "fit_planes",
    "normals_and_neighbours",
    "orient_normals",
    "smallest_eigenvector",
    "tangent_basis",
]

Orientation = Literal["auto", "viewpoint", "propagate", "none"]


def fit_planes(
    xyz: ArrayLike, k: int = 16, tree: cKDTree | None = None, chunk: int = 65_536
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]]:
    """Fit a plane to the ``k`` nearest neighbours of every point (the point included).

    Parameters
    ----------
    xyz : (n, 3) array_like
        Points, any unit.
    k : int
        Neighbourhood size, the point itself counted; clipped to ``[3, n]``.
    tree : cKDTree, optional
        Built on ``xyz``.
    chunk : int
        Points per block (bounds the ``(chunk, k, 3)`` temporaries).

    Returns
    -------
    normals : (n, 3) float64
        Unit normals, arbitrary sign.
    curvature : (n,) float64
        Surface variation ``l0 / (l0 + l1 + l2)`` in [0, 1/3]: 0 on a plane.
    neighbours : (n, k) intp
        The neighbour indices used (the point itself first, then ascending distance).

    Raises
    ------
    InputError
        Fewer than 3 points, or ``tree`` built on another number of points.
    """
    pts = as_points(xyz)
    n = len(pts)
    if n < 3:
        raise InputError(f"need at least 3 points to fit normals, got {n}")
    if tree is not None and tree.n != n:
        raise InputError(f"tree was built on {tree.n} points but xyz has {n}")
    k = int(min(max(k, 3), n))
    tree = cKDTree(pts) if tree is None else tree
    normals = np.empty((n, 3))
    curvature = np.empty(n)
    neighbours = np.empty((n, k), dtype=np.intp)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        _, idx = tree.query(pts[lo:hi], k=k, workers=-1)
        idx = idx.reshape(hi - lo, k)
        nb = pts[idx]  # (m, k, 3)
        nb -= nb.mean(axis=1, keepdims=True)
        cov = np.matmul(nb.transpose(0, 2, 1), nb)
        w, normals[lo:hi] = smallest_eigenvector(cov)
        total = w.sum(axis=1)
        curvature[lo:hi] = np.divide(w[:, 0], total, out=np.zeros(hi - lo), where=total > 0)
        neighbours[lo:hi] = idx
    return normals, np.clip(curvature, 0.0, 1.0 / 3.0), neighbours


def tangent_basis(normals: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Two unit vectors spanning the plane normal to each of ``normals``.

    Parameters
    ----------
    normals : (m, 3) float
        Unit normals (a zero row gives zero vectors).

    Returns
    -------
    u, v : (m, 3) float64
        ``u`` orthogonal to the normal and to the axis it is least aligned with among x
        and y, ``v = n x u``.
    """
    n = np.asarray(normals, dtype=np.float64)
    helper = np.where(np.abs(n[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
    u = np.cross(n, helper)
    u /= np.maximum(np.linalg.norm(u, axis=1, keepdims=True), 1e-12)
    return u, np.cross(n, u)


def smallest_eigenvector(
    cov: NDArray[np.float64],
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Eigenvalues and the smallest one's eigenvector of many symmetric 3x3 matrices, in closed form.

    Parameters
    ----------
    cov : (m, 3, 3) float
        Symmetric matrices (covariances).

    Returns
    -------
    eigenvalues : (m, 3) float64
        Ascending.
    eigenvector : (m, 3) float64
        Unit eigenvector of the smallest eigenvalue (sign arbitrary).

    Notes
    -----
    Eigenvalues by the trigonometric solution of the characteristic cubic
    (Smith 1961); the eigenvector as the largest cross product of two rows of
    ``A - l0 I``. About 4x faster than ``numpy.linalg.eigh`` on millions of
    3x3 matrices and as accurate when ``l0`` is a simple eigenvalue (a
    surface); where it is not (isotropic blob, a line of points) the normal is
    undefined anyway and any unit vector orthogonal to the rest is returned
    (``(0, 0, 1)`` when every cross product vanishes).
    """
    a = np.asarray(cov, dtype=np.float64)
    # scaled to O(1) so the products below cannot overflow or underflow
    m = len(a)
    f = a.reshape(m, 9)
    scale = np.abs(f).max(axis=1)
    scale[scale == 0] = 1.0
    inv = 1.0 / scale
    a00, a01, a02, a11, a12, a22 = (f[:, i] * inv for i in (0, 1, 2, 4, 5, 8))
    q = (a00 + a11 + a22) / 3.0
    b00, b11, b22 = a00 - q, a11 - q, a22 - q
    p1 = a01 * a01 + a02 * a02 + a12 * a12
    p = np.sqrt((b00 * b00 + b11 * b11 + b22 * b22 + 2.0 * p1) / 6.0)
    det = (
        b00 * (b11 * b22 - a12 * a12)
        - a01 * (a01 * b22 - a12 * a02)
        + a02 * (a01 * a12 - b11 * a02)
    )
    ps = np.where(p > 0, p, 1.0)
    r = np.clip(det / (2.0 * ps**3), -1.0, 1.0)
    phi = np.arccos(r) / 3.0
    hi = q + 2.0 * p * np.cos(phi)
    lo = q + 2.0 * p * np.cos(phi + 2.0 * np.pi / 3.0)
    mid = 3.0 * q - hi - lo
    c00, c11, c22 = a00 - lo, a11 - lo, a22 - lo
    # candidate normals: cross products of two rows of A - lo I, whose rows are
    # r0 = (c00, a01, a02), r1 = (a01, c11, a12), r2 = (a02, a12, c22)
    x = np.stack(
        [
            np.column_stack([a01 * a12 - a02 * c11, a02 * a01 - c00 * a12, c00 * c11 - a01 * a01]),
            np.column_stack([a01 * c22 - a02 * a12, a02 * a02 - c00 * c22, c00 * a12 - a01 * a02]),
            np.column_stack([c11 * c22 - a12 * a12, a12 * a02 - a01 * c22, a01 * a12 - c11 * a02]),
        ]
    )  # (3, m, 3)
    n2 = np.einsum("cmj,cmj->cm", x, x)
    best = np.argmax(n2, axis=0)
    ar = np.arange(m)
    vec = x[best, ar]
    length = np.sqrt(n2[best, ar])
    bad = length <= 1e-12 * np.maximum(hi - lo, 1e-300) ** 2
    vec[bad] = (0.0, 0.0, 1.0)
    length[bad] = 1.0
    return np.column_stack([lo, mid, hi]) * scale[:, None], vec / length[:, None]


def orient_normals(
    xyz: ArrayLike,
    normals: ArrayLike,
    viewpoint: ArrayLike | None = None,
    neighbours: NDArray[np.intp] | None = None,
    k: int = 6,
) -> NDArray[np.float64]:
    """Flip normals to a consistent side.

    Parameters
    ----------
    xyz : (n, 3) array_like
        Points.
    normals : (n, 3) array_like
        Unit normals of any sign (not modified).
    viewpoint : (3,) array_like, optional
        Cloud frame. Given: each normal is turned toward it (for a scan, the sensor), and
        ``neighbours`` and ``k`` are not used.
    neighbours : (n, >= k + 1) intp, optional
        The k-NN graph of :func:`fit_planes` (the point itself first); default a fresh query.
    k : int
        Links per point of the propagation graph.

    Returns
    -------
    (n, 3) float64
        The normals, each multiplied by +1 or -1.

    Raises
    ------
    InputError
        ``normals`` is not ``(n, 3)`` for the ``n`` points.

    Notes
    -----
    Without ``viewpoint``: Hoppe's propagation. The graph links each point to its first ``k``
    neighbours, weighted ``1 - |n_i . n_j|``; over its minimum spanning forest every normal
    takes the sign that agrees with its parent. Each connected piece is then turned so that
    its normals point away from its centroid (outward for a closed surface and for a face,
    which bulges toward the viewer). ``k = 6`` links suffice: with 4, 6, 8 or 10 of them,
    random initial signs came out all correct on noisy sphere caps, a closed sphere, a
    paraboloid, a cylinder, a sine sheet and the synthetic face scan; fewer links make the
    spanning tree about twice as fast as 10.
    """
    pts = as_points(xyz)
    nrm = as_points(normals, "normals").copy()
    if len(nrm) != len(pts):
        raise InputError(f"normals has {len(nrm)} rows but xyz has {len(pts)} points")
    if viewpoint is not None:
        vp = np.asarray(viewpoint, dtype=np.float64).reshape(3)
        flip = np.einsum("ij,ij->i", nrm, vp - pts) < 0
        nrm[flip] *= -1
        return nrm
    n = len(pts)
    if n < 2:
        return nrm
    if neighbours is None:
        _, neighbours = cKDTree(pts).query(pts, k=min(k + 1, n), workers=-1)
    nb = np.asarray(neighbours)[:, 1 : k + 1]
    sign, labels = _propagated_signs(nrm, nb)
    nrm *= sign[:, None]
    # one sign per connected piece: away from its centroid
    count = np.bincount(labels)
    centre = np.column_stack([np.bincount(labels, pts[:, i]) for i in range(3)]) / count[:, None]
    outward = np.bincount(labels, np.einsum("ij,ij->i", nrm, pts - centre[labels]))
    nrm[outward[labels] < 0] *= -1
    return nrm


def _graph(nb: NDArray[np.intp], weights: NDArray[np.float64], n: int) -> csr_matrix:
    rows = np.repeat(np.arange(n, dtype=nb.dtype), nb.shape[1])
    return csr_matrix((weights, (rows, nb.ravel())), shape=(n, n))


def _propagated_signs(
    nrm: NDArray[np.float64], nb: NDArray[np.intp]
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """(n,) +-1 signs that make each normal agree with its parent over the MST forest, and
    (n,) labels of the forest's pieces.

    The tree is rooted by one breadth-first pass from a virtual node linked to
    every piece; the product of the relative signs from each node up to its
    root is then taken by pointer jumping (log2(depth) vectorised steps)
    instead of a Python loop over the tree.
    """
    n = len(nrm)
    dots = np.empty(nb.shape)
    for j in range(nb.shape[1]):  # column by column: (n, 3) gathers, ~2x faster than one (n, k, 3)
        dots[:, j] = np.einsum("ij,ij->i", nrm, nrm[nb[:, j]])
    dots = np.abs(dots).ravel()
    # small positive floor: zero weights would be dropped from the sparse graph
    graph = _graph(nb, 1.0 - dots + 1e-6, n)
    # no symmetrising: minimum_spanning_tree reads the graph as undirected
    mst = minimum_spanning_tree(graph)
    n_parts, labels = connected_components(mst, directed=False)
    roots = np.empty(n_parts, dtype=np.intp)
    roots[labels] = np.arange(n)  # any member of each piece will do (no sort needed)
    # virtual node n joins one root per piece, so one traversal reaches everything
    link = coo_matrix((np.ones(n_parts), (np.full(n_parts, n), roots)), shape=(n + 1, n + 1))
    mst = mst.tocoo()
    forest = coo_matrix(
        (
            np.concatenate([mst.data, link.data]),
            (np.concatenate([mst.row, link.row]), np.concatenate([mst.col, link.col])),
        ),
        shape=(n + 1, n + 1),
    ).tocsr()
    _, parent = breadth_first_order(forest, n, directed=False, return_predecessors=True)
    parent = parent[:n].astype(np.intp)
    parent[roots] = roots  # roots are their own parents; relative sign +1
    sign = np.where(np.einsum("ij,ij->i", nrm, nrm[parent]) < 0, -1.0, 1.0)
    sign[roots] = 1.0
    # pointer jumping: afterwards sign[v] is the product of relative signs from v to its root.
    # Invariant: sign[v] = product over the path v -> parent[v]; only nodes not yet
    # hanging from their root keep jumping
    active = np.flatnonzero(parent[parent] != parent)
    while len(active):
        up = parent[active]
        sign[active] *= sign[up]
        parent[active] = parent[up]
        active = active[parent[parent[active]] != parent[active]]
    return sign, labels


def estimate_normals(
    cloud: PointCloud,
    k: int = 16,
    orientation: Orientation = "auto",
    viewpoint: ArrayLike | None = None,
) -> PointCloud:
    """The cloud with unit normals and the surface variation.

    Parameters
    ----------
    cloud : PointCloud
        At least 3 points.
    k : int
        Neighbours per plane fit, the point itself included (:func:`fit_planes`).
    orientation : {"auto", "viewpoint", "propagate", "none"}
        ``"viewpoint"``: toward ``viewpoint``; ``"propagate"``: Hoppe's spanning tree
        (:func:`orient_normals`); ``"none"``: the PCA sign; ``"auto"``: viewpoint when one is
        known, else propagate.
    viewpoint : (3,) array_like, optional
        Cloud frame; default the cloud's camera position.

    Returns
    -------
    PointCloud
        ``normals`` (n, 3) float64 unit, and the ``curvature`` attribute (n,) float64: the
        surface variation ``l0 / (l0 + l1 + l2)`` in [0, 1/3].

    Raises
    ------
    InputError
        An unknown ``orientation``; ``"viewpoint"`` with neither a viewpoint nor a camera;
        fewer than 3 points.
    """
    return normals_and_neighbours(cloud, k, orientation, viewpoint)[0]


def normals_and_neighbours(
    cloud: PointCloud,
    k: int = 16,
    orientation: Orientation = "auto",
    viewpoint: ArrayLike | None = None,
) -> tuple[PointCloud, NDArray[np.intp]]:
    """:func:`estimate_normals` and the neighbours of its plane fits.

    Parameters
    ----------
    cloud, k, orientation, viewpoint
        As for :func:`estimate_normals`.

    Returns
    -------
    cloud : PointCloud
        As :func:`estimate_normals` returns it.
    neighbours : (n, k) intp
        The cloud's k-nearest-neighbour graph (the point itself first, then ascending
        distance); the matching reuses it instead of searching again.

    Raises
    ------
    InputError
        As for :func:`estimate_normals`.
    """
    if orientation not in ("auto", "viewpoint", "propagate", "none"):
        raise InputError(
            f"orientation must be auto, viewpoint, propagate or none, got {orientation!r}"
        )
    normals, curvature, neighbours = fit_planes(cloud.xyz, k=k)
    if viewpoint is None and cloud.camera is not None:
        viewpoint = cloud.camera.position
    if orientation == "auto":
        orientation = "viewpoint" if viewpoint is not None else "propagate"
    if orientation == "viewpoint":
        if viewpoint is None:
            raise InputError("orientation='viewpoint' needs a viewpoint or a cloud with a camera")
        normals = orient_normals(cloud.xyz, normals, viewpoint=viewpoint)
    elif orientation == "propagate":
        normals = orient_normals(cloud.xyz, normals, neighbours=neighbours)
    return cloud.replace(normals=normals).with_attributes(curvature=curvature), neighbours
