"""Stage 3: normals by local plane fitting (Hoppe et al. 1992), consistently oriented.

The normal of a point is the eigenvector of the smallest eigenvalue of the
covariance of its k nearest neighbours. Its sign is chosen toward the sensor
when the cloud knows its camera (or a viewpoint is given), otherwise it is
propagated along a minimum spanning tree of the neighbour graph weighted by
``1 - |n_i . n_j|`` (Hoppe's propagation) and the whole field is turned to
point away from the cloud's centroid (outward for a face, which bulges toward
the viewer).

The surface variation ``lambda_0 / (lambda_0 + lambda_1 + lambda_2)`` (Pauly
et al. 2002) comes for free and is kept as the ``curvature`` attribute: the
face partition uses it.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import breadth_first_order, connected_components, minimum_spanning_tree
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, as_points
from facecloud.errors import InputError

__all__ = ["estimate_normals", "fit_planes", "orient_normals"]

Orientation = Literal["auto", "viewpoint", "propagate", "none"]


def fit_planes(
    xyz: ArrayLike, k: int = 16, tree: cKDTree | None = None, chunk: int = 200_000
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]]:
    """Fit a plane to the ``k`` nearest neighbours of every point.

    Returns
    -------
    normals : (n, 3) float64
        Unit normals, arbitrary sign.
    curvature : (n,) float64
        Surface variation in [0, 1/3]: 0 on a plane.
    neighbours : (n, k) intp
        The neighbour indices used (the point itself first).
    """
    pts = as_points(xyz)
    n = len(pts)
    if n < 3:
        raise InputError(f"need at least 3 points to fit normals, got {n}")
    k = int(min(max(k, 3), n))
    tree = cKDTree(pts) if tree is None else tree
    normals = np.empty((n, 3))
    curvature = np.empty(n)
    neighbours = np.empty((n, k), dtype=np.intp)
    for lo in range(0, n, chunk):  # bounded memory on large clouds
        hi = min(n, lo + chunk)
        _, idx = tree.query(pts[lo:hi], k=k, workers=-1)
        idx = idx.reshape(hi - lo, k)
        nb = pts[idx]  # (m, k, 3)
        nb -= nb.mean(axis=1, keepdims=True)
        cov = np.einsum("mki,mkj->mij", nb, nb)
        w, v = np.linalg.eigh(cov)  # ascending eigenvalues
        normals[lo:hi] = v[:, :, 0]
        total = w.sum(axis=1)
        curvature[lo:hi] = np.divide(w[:, 0], total, out=np.zeros(hi - lo), where=total > 0)
        neighbours[lo:hi] = idx
    return normals, np.clip(curvature, 0.0, None), neighbours


def orient_normals(
    xyz: ArrayLike,
    normals: ArrayLike,
    viewpoint: ArrayLike | None = None,
    neighbours: NDArray[np.intp] | None = None,
) -> NDArray[np.float64]:
    """Flip normals to a consistent side.

    With ``viewpoint`` (3,): each normal points toward it. Without: Hoppe's
    propagation over the neighbour graph (``neighbours`` (n, k), from
    :func:`fit_planes`), then each connected piece is turned to point away from
    its centroid.
    """
    pts = as_points(xyz)
    nrm = as_points(normals, "normals").copy()
    if viewpoint is not None:
        vp = np.asarray(viewpoint, dtype=np.float64).reshape(3)
        flip = np.einsum("ij,ij->i", nrm, vp - pts) < 0
        nrm[flip] *= -1
        return nrm
    if neighbours is None:
        _, neighbours = cKDTree(pts).query(pts, k=min(10, len(pts)))
    n, k = neighbours.shape
    rows = np.repeat(np.arange(n), k - 1)
    cols = neighbours[:, 1:].ravel()
    dots = np.abs(np.einsum("ij,ij->i", nrm[rows], nrm[cols]))
    # small positive floor: zero weights would be dropped from the sparse graph
    graph = coo_matrix((1.0 - dots + 1e-6, (rows, cols)), shape=(n, n)).tocsr()
    graph = graph.maximum(graph.T)
    mst = minimum_spanning_tree(graph)
    mst = mst + mst.T
    n_parts, labels = connected_components(mst, directed=False)
    for part in range(n_parts):
        members = np.flatnonzero(labels == part)
        # seed at the point farthest along the piece's mean direction from its centroid
        centre = pts[members].mean(axis=0)
        seed = members[np.argmax(np.linalg.norm(pts[members] - centre, axis=1))] if len(members) > 1 else members[0]
        order, pred = breadth_first_order(mst, seed, directed=False, return_predecessors=True)
        for node in order[1:]:  # parents come before children in BFS order
            if nrm[node] @ nrm[pred[node]] < 0:
                nrm[node] *= -1
        if np.einsum("ij,ij->", nrm[members], pts[members] - centre) < 0:
            nrm[members] *= -1
    return nrm


def estimate_normals(
    cloud: PointCloud,
    k: int = 16,
    orientation: Orientation = "auto",
    viewpoint: ArrayLike | None = None,
) -> PointCloud:
    """The cloud with unit ``normals`` and a ``curvature`` attribute (surface variation).

    ``orientation``: ``"viewpoint"`` toward ``viewpoint`` (or the cloud's
    camera), ``"propagate"`` by Hoppe's spanning tree, ``"none"`` leaves the
    PCA sign, ``"auto"`` picks viewpoint when one is known, else propagate.
    """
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
    elif orientation != "none":
        raise InputError(f"orientation must be auto, viewpoint, propagate or none, got {orientation!r}")
    return cloud.replace(normals=normals).with_attributes(curvature=curvature)
