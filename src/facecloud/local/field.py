"""Smoothing of a matched displacement field over the source's neighbour graph."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

__all__ = ["smooth_field"]


def smooth_field(
    xyz: NDArray[np.float64],
    d: NDArray[np.float64],
    weight: NDArray[np.float64],
    iterations: int,
    neighbours: NDArray[np.intp] | None = None,
    k: int = 16,
) -> NDArray[np.float64]:
    """Confidence-weighted neighbour averaging of a displacement field (Jacobi sweeps, sparse).

    Each of ``iterations`` sweeps replaces every displacement by the weighted mean
    over its ``k`` nearest neighbours (itself included).

    Parameters
    ----------
    xyz : (n, 3) float64
        The points.
    d : (n, 3) float64
        Their displacements (any frame, the points' unit).
    weight : (n,) float64
        Confidence in [0, 1], floored at 0.05.
    iterations : int
        Sweeps; 0 returns ``d`` as float64.
    neighbours : (n, k) intp, optional
        The normals stage's k-NN graph (itself first); used when it is exactly
        ``(n, min(k, n))``, else searched.
    k : int
        Neighbours per point, clipped to ``n``.

    Returns
    -------
    (n, 3) float64
        The smoothed displacements.
    """
    from scipy.sparse import csr_matrix

    n = len(xyz)
    k = min(k, n)
    if neighbours is not None and neighbours.shape == (n, k):
        nb = neighbours
    else:
        _, nb = cKDTree(xyz).query(xyz, k=k, workers=-1)
    w = np.maximum(weight, 0.05)[nb]
    w /= w.sum(axis=1, keepdims=True)
    W = csr_matrix((w.ravel(), nb.ravel(), np.arange(0, n * k + 1, k)), shape=(n, n))
    out = np.asarray(d, dtype=np.float64)
    for _ in range(iterations):
        out = W @ out
    return out
