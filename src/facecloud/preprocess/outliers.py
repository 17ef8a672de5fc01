"""Steps 0-2 of preprocessing: points that are not part of the surface.

Every filter returns the KEPT INDICES into its input, (m,) intp ascending.
The neighbour-based ones take an optional prebuilt ``cKDTree`` of the points
and an optional :class:`Neighbours` table (:func:`nearest_neighbours`), so a
caller that runs several of them on one cloud queries the neighbours once.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from facecloud.cloud import as_points
from facecloud.errors import InputError

__all__ = [
    "Kept",
    "Neighbours",
    "check_tree",
    "keep_all",
    "nearest_neighbours",
    "neighbour_columns",
    "outlier_scores",
    "remove_duplicates",
    "remove_nonfinite",
    "remove_radius_outliers",
    "remove_small_clusters",
    "remove_statistical_outliers",
]

Kept = NDArray[np.intp]
"""Indices of the kept points into a filter's input, (m,) intp ascending."""


class Neighbours(NamedTuple):
    """The ``k`` nearest OTHER points of every point, nearest first (self excluded).

    Attributes
    ----------
    distances : (n, k) float64
        Cloud unit, ascending along each row.
    indices : (n, k) intp
        Indices into the same points.
    """

    distances: NDArray[np.float64]
    """(n, k) float64, cloud unit, ascending along each row"""
    indices: NDArray[np.intp]
    """(n, k) intp indices into the same points"""


def nearest_neighbours(xyz: ArrayLike, k: int, tree: cKDTree | None = None) -> Neighbours:
    """The ``k`` nearest other points of every point, one ``cKDTree`` query.

    Parameters
    ----------
    xyz : (n, 3) array_like
    k : int
        Neighbours per point (``< n``).
    tree : cKDTree, optional
        Built on ``xyz``.

    Returns
    -------
    Neighbours
        ``(n, k)`` tables; a filter given them uses their first columns, as many as it needs.

    Raises
    ------
    InputError
        ``tree`` built on another number of points.
    """
    pts = as_points(xyz)
    check_tree(tree, len(pts))
    return _knn(pts, k, tree)


def _knn(pts: NDArray[np.float64], k: int, tree: cKDTree | None) -> Neighbours:
    """Distances and indices of the ``k`` nearest OTHER points, (n, k) each."""
    tree = cKDTree(pts) if tree is None else tree
    d, idx = tree.query(pts, k=k + 1, workers=-1)
    return Neighbours(d[:, 1:], idx[:, 1:])


def neighbour_columns(
    pts: NDArray[np.float64], k: int, tree: cKDTree | None, neighbours: Neighbours | None
) -> Neighbours:
    """The ``k`` nearest other points of each of ``pts``: from a given table, else one query.

    Parameters
    ----------
    pts : (n, 3) float64
        The points.
    k : int
        Neighbours wanted, ``>= 1``.
    tree : cKDTree, optional
        Built on ``pts``; queried when ``neighbours`` is None (built when both are None).
    neighbours : Neighbours, optional
        A table of ``pts`` (:func:`nearest_neighbours`) with at least ``k`` columns.

    Returns
    -------
    Neighbours
        ``(n, k)`` distances (cloud unit, ascending) and indices: the first ``k`` columns of
        ``neighbours``, else a fresh query.

    Raises
    ------
    InputError
        ``neighbours`` is not two ``(n, >= k)`` tables for these points.
    """
    if neighbours is None:
        return _knn(pts, k, tree)
    d, idx = neighbours
    if d.shape != idx.shape or d.ndim != 2 or d.shape[0] != len(pts) or d.shape[1] < k:
        raise InputError(
            f"neighbours must be two (n, >= {k}) tables for the {len(pts)} points, "
            f"got {d.shape} and {idx.shape}"
        )
    return Neighbours(d[:, :k], idx[:, :k])


def check_tree(tree: cKDTree | None, n: int) -> None:
    """Refuse a prebuilt ``tree`` that was not built on the ``n`` points it is given with.

    Raises
    ------
    InputError
        ``tree`` is not None and holds a number of points other than ``n``.
    """
    if tree is not None and tree.n != n:
        raise InputError(f"tree was built on {tree.n} points but xyz has {n}")


def keep_all(n: int) -> Kept:
    """What a filter returns when it keeps every one of ``n`` points: ``arange(n)``, (n,) intp."""
    return np.arange(n, dtype=np.intp)


# -- 0. non-finite points and duplicates ----------------------------------------------


def remove_nonfinite(xyz: ArrayLike) -> Kept:
    """Indices of the points whose three coordinates are finite.

    Parameters
    ----------
    xyz : (n, 3) array_like

    Returns
    -------
    (m,) intp
        Ascending.
    """
    return np.flatnonzero(np.isfinite(as_points(xyz)).all(axis=1)).astype(np.intp)


def remove_duplicates(xyz: ArrayLike) -> Kept:
    """Indices of the first copy of every distinct point (exact equality).

    Parameters
    ----------
    xyz : (n, 3) array_like

    Returns
    -------
    (m,) intp
        Ascending.
    """
    _, first = np.unique(as_points(xyz), axis=0, return_index=True)
    return np.sort(first).astype(np.intp)


# -- 1. outliers ----------------------------------------------------------------------


def outlier_scores(
    xyz: ArrayLike,
    k: int = 8,
    tree: cKDTree | None = None,
    neighbours: Neighbours | None = None,
) -> NDArray[np.float64]:
    """Local outlier score of every point, about 1 on a clean surface.

    Parameters
    ----------
    xyz : (n, 3) array_like
    k : int
        Neighbours considered.
    tree : cKDTree, optional
        Built on ``xyz``.
    neighbours : Neighbours, optional
        A :func:`nearest_neighbours` table of ``xyz`` with at least ``k`` columns.

    Returns
    -------
    (n,) float64
        ``d_i / min(median_j(d_j), 3 median(d))``: the point's mean distance to its ``k``
        nearest neighbours over the median of the same quantity among those neighbours, the
        reference capped at three times the cloud's median. Scale-free: a region sampled up
        to 3x more sparsely (farther from the sensor, grazing angle) scores like any other,
        while a point floating off the surface scores high, also when its neighbours are
        other floaters (the cap).

    Raises
    ------
    InputError
        ``k`` or fewer points; a ``tree`` or ``neighbours`` of other points.
    """
    pts = as_points(xyz)
    check_tree(tree, len(pts))
    if len(pts) <= k:
        raise InputError(f"need more than k={k} points for outlier scores, got {len(pts)}")
    d, idx = neighbour_columns(pts, k, tree, neighbours)
    return _scores(d, idx)


# a neighbourhood up to this many times sparser than the cloud's median counts as
# "just sparser" (grazing angle, farther away); beyond, it is judged by this cap, so a
# thin haze of floaters, each other's neighbours, cannot vouch for one another
_MAX_SPARSITY = 3.0


def _scores(d: NDArray[np.float64], idx: NDArray[np.intp]) -> NDArray[np.float64]:
    mean_d = d.mean(axis=1)
    k = idx.shape[1]
    ref = np.partition(mean_d[idx], k // 2, axis=1)[:, k // 2]  # the (upper) median, fast
    ref = np.minimum(ref, _MAX_SPARSITY * np.median(mean_d))
    return mean_d / np.maximum(ref, np.finfo(float).tiny)


def remove_statistical_outliers(
    xyz: ArrayLike,
    k: int = 8,
    std_ratio: float = 3.0,
    tree: cKDTree | None = None,
    neighbours: Neighbours | None = None,
) -> Kept:
    """Indices of the points that are not statistical outliers.

    A point is an outlier when its :func:`outlier_scores` value exceeds
    ``median + std_ratio * sigma`` over the cloud, ``sigma`` being the robust
    standard deviation (1.4826 MAD, at least 0.1). Unlike the classic rule on
    raw mean distances (PCL's StatisticalOutlierRemoval) the score is relative
    to the local density, so density changes across the scan are not outliers.

    Parameters
    ----------
    xyz : (n, 3) array_like
    k : int
        Neighbours considered; a cloud of ``k`` points or fewer is kept whole.
    std_ratio : float
        Threshold in robust standard deviations.
    tree : cKDTree, optional
        Built on ``xyz``.
    neighbours : Neighbours, optional
        A :func:`nearest_neighbours` table of ``xyz``, >= ``k`` columns.

    Returns
    -------
    (m,) intp
        Ascending.

    Raises
    ------
    InputError
        A ``tree`` or ``neighbours`` of other points.
    """
    pts = as_points(xyz)
    if len(pts) <= k:
        return keep_all(len(pts))
    scores = outlier_scores(pts, k, tree, neighbours)
    # robust spread (MAD) so the outliers themselves do not widen the threshold;
    # the floor keeps a perfectly regular grid (MAD ~ 0) from losing its border rows
    med = np.median(scores)
    sigma = max(1.4826 * np.median(np.abs(scores - med)), 0.1)
    return np.flatnonzero(scores <= med + std_ratio * sigma).astype(np.intp)


def remove_radius_outliers(
    xyz: ArrayLike, radius: float, min_neighbors: int, tree: cKDTree | None = None
) -> Kept:
    """Indices of the points with at least ``min_neighbors`` others within ``radius``.

    The classic fixed-radius filter: simple, but a fixed radius treats sparser regions as
    noise.

    Parameters
    ----------
    xyz : (n, 3) array_like
    radius : float
        Cloud unit, > 0.
    min_neighbors : int
    tree : cKDTree, optional
        Built on ``xyz``.

    Returns
    -------
    (m,) intp
        Ascending.

    Raises
    ------
    InputError
        ``radius`` not > 0, or a ``tree`` of other points.
    """
    pts = as_points(xyz)
    check_tree(tree, len(pts))
    if not radius > 0:
        raise InputError(f"radius must be > 0, got {radius}")
    tree = cKDTree(pts) if tree is None else tree
    counts = tree.query_ball_point(pts, r=radius, return_length=True, workers=-1) - 1
    return np.flatnonzero(counts >= min_neighbors).astype(np.intp)


# -- 2. small clusters ----------------------------------------------------------------


def remove_small_clusters(
    xyz: ArrayLike,
    radius: float,
    min_points: int = 0,
    min_fraction: float = 0.01,
    k: int = 8,
    tree: cKDTree | None = None,
    neighbours: Neighbours | None = None,
    min_radius: float = 0.0,
) -> Kept:
    """Indices of the points in large connected pieces.

    Parameters
    ----------
    xyz : (n, 3) array_like
    radius : float
        Cloud unit. Two points are linked when one is among the other's ``k`` nearest
        neighbours and they are closer than ``radius``.
    min_points, min_fraction : int, float
        Pieces with fewer than ``max(min_points, min_fraction * n)`` points are dropped:
        clumps floating apart from the face. The largest piece is always kept.
    k : int
        Links per point.
    tree : cKDTree, optional
        Built on ``xyz``.
    neighbours : Neighbours, optional
        A :func:`nearest_neighbours` table of ``xyz`` with at least ``min(k, n - 1)`` columns.
    min_radius : float
        Cloud unit. When > ``radius`` (a dense cloud, whose spacing-sized links would cut a
        face along gaps a coarser scan bridges, e.g. around the eyes): the points are pooled
        in cubic cells of ``min_radius / 3`` and two cells are linked when their points'
        means are closer than ``min_radius`` (every pair, not only the nearest); a point
        belongs to its cell's piece.

    Returns
    -------
    (m,) intp
        Ascending.

    Raises
    ------
    InputError
        A ``tree`` or ``neighbours`` of other points.
    """
    pts = as_points(xyz)
    check_tree(tree, len(pts))
    n = len(pts)
    if n <= 1:
        return keep_all(n)
    min_size = max(min_points, min_fraction * n)
    if min_radius > radius:
        labels = _cell_pieces(pts, min_radius)
    else:
        d, idx = neighbour_columns(pts, min(k, n - 1), tree, neighbours)
        k = d.shape[1]
        # the kNN table is already a CSR graph; a non-link becomes a harmless self-loop
        cols = np.where(d < radius, idx, np.arange(n)[:, None]).ravel()
        graph = csr_matrix(
            (np.ones(n * k, np.int8), cols, np.arange(0, n * k + 1, k)), shape=(n, n)
        )
        _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    big = sizes >= min(min_size, sizes.max())  # the largest piece always stays
    return np.flatnonzero(big[labels]).astype(np.intp)


def _cell_pieces(pts: NDArray[np.float64], radius: float) -> NDArray[np.intp]:
    """The connected piece of each point (n,) when cells of ``radius / 3`` closer than
    ``radius`` (their points' means) are linked."""
    cell = radius / 3.0
    ijk = np.floor((pts - pts.min(axis=0)) / cell).astype(np.int64)
    nx, ny, nz = (int(v) + 1 for v in ijk.max(axis=0))
    if nx * ny * nz < 2**62:  # one integer per cell: a fast 1-D unique
        keys = ijk[:, 0] + nx * (ijk[:, 1] + ny * ijk[:, 2])
        _, of_point, counts = np.unique(keys, return_inverse=True, return_counts=True)
    else:
        _, of_point, counts = np.unique(ijk, axis=0, return_inverse=True, return_counts=True)
    of_point = of_point.ravel()
    m = len(counts)
    means = np.zeros((m, 3))
    np.add.at(means, of_point, pts)
    means /= counts[:, None]
    pairs = cKDTree(means).query_pairs(radius, output_type="ndarray")
    graph = csr_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(m, m))
    _, labels = connected_components(graph, directed=False)
    return labels[of_point]
