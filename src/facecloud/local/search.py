"""The paper's "octree grids" (section 3): neighbour search behind one small interface.

:class:`GridIndex` is the paper's density-adaptive grid: a uniform hash grid
whose cell width follows the cloud's median spacing (sorted cell keys +
``np.searchsorted``, the 27 cells around a query). After preprocessing has made
the density uniform, every leaf of a density-adaptive octree has the same size,
so the octree reduces to exactly this grid. :class:`KDTreeIndex` wraps scipy's
``cKDTree`` (faster here, the same answers where the grid's bound holds;
``MatchConfig.search`` chooses). :func:`build_index` gives either behind
``.query(points, k) -> (dist, idx)``.
"""

from __future__ import annotations

from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import as_points, median_spacing
from facecloud.errors import InputError

__all__ = ["GridIndex", "KDTreeIndex", "NeighbourIndex", "Search", "build_index"]

Search = Literal["grid", "kdtree"]

# 27 integer offsets of the cells around (and including) a query's own cell
_OFFSETS = np.stack(np.meshgrid([-1, 0, 1], [-1, 0, 1], [-1, 0, 1], indexing="ij"), -1).reshape(
    -1, 3
)


class NeighbourIndex(Protocol):
    """What the matching code needs from a search structure.

    ``query(points, k)`` returns ``(m, k)`` float64 distances and ``(m, k)`` intp
    indices into ``xyz`` of the ``k`` nearest points of each query, ascending.

    Attributes
    ----------
    xyz : (n, 3) float64
        The points searched.
    """

    xyz: NDArray[np.float64]

    def query(
        self, points: ArrayLike, k: int = 1
    ) -> tuple[NDArray[np.float64], NDArray[np.intp]]: ...


class KDTreeIndex:
    """``cKDTree`` (``workers=-1``) behind the :class:`NeighbourIndex` interface.

    Parameters
    ----------
    xyz : (n, 3) array_like
        The points to search.

    Attributes
    ----------
    xyz : (n, 3) float64
        The points, C-contiguous.
    tree : scipy.spatial.cKDTree
        The tree over ``xyz`` (shared with code that queries it directly).

    Raises
    ------
    InputError
        ``xyz`` is not ``(n, 3)``.
    """

    def __init__(self, xyz: ArrayLike):
        self.xyz = as_points(xyz)
        self.tree = cKDTree(self.xyz)

    def query(self, points: ArrayLike, k: int = 1) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
        """The ``k`` nearest points of each query, ascending (always 2-D).

        Parameters
        ----------
        points : (m, 3) array_like
            The queries, in the frame of ``xyz``.
        k : int
            How many neighbours; clipped to ``n``.

        Returns
        -------
        dist : (m, k) float64
            Distances, in the points' unit.
        idx : (m, k) intp
            Indices into ``xyz``.

        Raises
        ------
        InputError
            ``points`` is not ``(m, 3)``.
        """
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

    Parameters
    ----------
    xyz : (n, 3) array_like
        The points to search.
    cell : float
        The cell width, in the points' unit (> 0).

    Raises
    ------
    InputError
        ``xyz`` is not ``(n, 3)``, or ``cell`` is not a positive finite number.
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
        """The ``k`` nearest points of each query among its 27 cells, ascending.

        Parameters
        ----------
        points : (m, 3) array_like
            The queries, in the frame of ``xyz``.
        k : int
            How many neighbours.
        chunk : int
            Queries per pass (bounds the memory on large clouds).

        Returns
        -------
        dist : (m, k) float64
            Distances, in the points' unit; ``inf`` where fewer than ``k``
            candidates were found.
        idx : (m, k) intp
            Indices into ``xyz``; ``n`` where fewer than ``k`` candidates were found.

        Raises
        ------
        InputError
            ``points`` is not ``(m, 3)``.
        """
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
    """A neighbour search structure over ``xyz``.

    Parameters
    ----------
    xyz : (n, 3) array_like
        The points to search.
    search : "kdtree" | "grid"
        :class:`KDTreeIndex` or :class:`GridIndex`.
    spacing : float, optional
        The grid's unit; default the median spacing of ``xyz`` (unused by the k-d tree).
    cell_spacings : float
        The grid's cell width, in spacings.

    Returns
    -------
    NeighbourIndex

    Raises
    ------
    InputError
        ``search`` is unknown, ``xyz`` is not ``(n, 3)``, or the grid's cell width
        is not positive.
    """
    if search == "kdtree":
        return KDTreeIndex(xyz)
    if search == "grid":
        spacing = median_spacing(xyz) if spacing is None else spacing
        return GridIndex(xyz, cell_spacings * spacing)
    raise InputError(f"search must be 'grid' or 'kdtree', got {search!r}")
