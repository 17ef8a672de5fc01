"""Step 5 of preprocessing: a density-uniform subset of the real input points (Poisson disk)."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import as_points, as_rng, median_spacing
from facecloud.preprocess.outliers import Kept, check_tree, keep_all

__all__ = ["POISSON_RADIUS", "resample_uniform"]

POISSON_RADIUS = 0.7
"""Poisson-disk radius, in spacings: a grid oversampled 4x is thinned to about one point per
spacing**2, a grid of the target spacing is kept whole (docs/experiments/preprocess.md)."""


def resample_uniform(
    xyz: ArrayLike,
    spacing: float | None = None,
    rng: np.random.Generator | int | None = None,
    tree: cKDTree | None = None,
) -> Kept:
    """Indices of a density-uniform subset of the input points.

    A maximal Poisson-disk subset: no two kept points are closer than ``r = POISSON_RADIUS * spacing`` (0.7)
    and every input point lies within ``r`` of a kept one. Regions sampled more densely than
    ``spacing`` are thinned to about one point per ``spacing**2``; sparser regions are kept
    whole. Kept points are real input points, so every attribute stays valid.

    Parameters
    ----------
    xyz : (n, 3) array_like
    spacing : float, optional
        Cloud unit; None or ``<= 0``: the cloud's median nearest-neighbour distance.
    rng : numpy.random.Generator, int or None
        The random priority order.
    tree : cKDTree, optional
        Built on ``xyz``.

    Returns
    -------
    (m,) intp
        Ascending.

    Raises
    ------
    InputError
        A ``tree`` of other points; all points coinciding (no spacing to default to).

    Notes
    -----
    The subset is the greedy one in a random priority order, computed in parallel rounds
    (Luby's maximal independent set on the graph of pairs closer than ``r``), not one point
    at a time.
    """
    pts = as_points(xyz)
    n = len(pts)
    check_tree(tree, n)
    if n < 2:
        return keep_all(n)
    tree = cKDTree(pts) if tree is None else tree
    if spacing is None or spacing <= 0:
        spacing = median_spacing(pts, tree)
    r = POISSON_RADIUS * float(spacing)
    pairs = tree.query_pairs(r, output_type="ndarray")
    if len(pairs) == 0:
        return keep_all(n)
    prio = as_rng(rng).permutation(n)
    return np.flatnonzero(_greedy_mis(n, pairs, prio)).astype(np.intp)


def _greedy_mis(n: int, pairs: NDArray[np.intp], prio: NDArray[np.intp]) -> NDArray[np.bool_]:
    """The greedy maximal independent set in priority order (highest first), by rounds.

    A vertex joins once it outranks every undecided neighbour; its neighbours
    then leave. This gives exactly the sequential greedy set, in O(log n)
    rounds for random priorities.
    """
    state = np.zeros(n, dtype=np.int8)  # 0 undecided, 1 kept, -1 dropped
    a, b = pairs[:, 0], pairs[:, 1]
    while len(a):
        # the lower-priority end of each edge cannot join this round
        lower = np.where(prio[a] < prio[b], a, b)
        blocked = np.zeros(n, dtype=bool)
        blocked[lower] = True
        join = (state == 0) & ~blocked
        state[join] = 1
        hit = join[a] | join[b]
        state[a[hit & ~join[a]]] = -1
        state[b[hit & ~join[b]]] = -1
        live = (state[a] == 0) & (state[b] == 0)
        a, b = a[live], b[live]
    state[state == 0] = 1  # no undecided neighbour left
    return state == 1
