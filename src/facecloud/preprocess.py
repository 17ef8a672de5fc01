"""Stage 2: refinement and uniformity according to local density.

The paper preprocesses each scan "for refinement and uniformities according
to local density" before registration. Here that is a chain of small free
functions, each of which returns the KEPT INDICES into its input (never
averaged points), so normals, colours, pixels and any attribute stay in step:

0. non-finite points and exact duplicates (the first copy is kept).
1. :func:`remove_statistical_outliers`: floating points, judged against the
   local density (a point's mean neighbour distance relative to that of its
   neighbours, see :func:`outlier_scores`), so a sparser region (grazing
   angle, farther away) is not mistaken for noise.
2. :func:`remove_small_clusters`: isolated clumps of points that are dense
   among themselves (speckle, hair, dust) and escape 1.
3. :func:`trim_boundary`: points near the border of the scan and near depth
   discontinuities, where range sensors are least reliable.
4. :func:`crop`: the face region around a robust centre (optional).
5. :func:`resample_uniform`: a maximal Poisson-disk subset of the real input
   points, so oversampled regions are thinned to the target spacing and
   sparse ones are left alone.

:func:`preprocess` composes them with one :class:`~facecloud.config.PreprocessConfig`
and returns the cleaned cloud and the indices of the kept points in the
INPUT cloud. :func:`remove_radius_outliers` is the classic fixed-radius
alternative to 1.

Units: lengths are in the cloud's unit (mm for scanners); ``*_spacings`` in the
config are multiples of the scan's median point spacing.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy import ndimage
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, as_points, as_rng, median_spacing
from facecloud.config import PreprocessConfig
from facecloud.errors import DegenerateError, InputError

__all__ = [
    "crop",
    "face_centre",
    "find_boundary",
    "outlier_scores",
    "preprocess",
    "remove_radius_outliers",
    "remove_small_clusters",
    "remove_statistical_outliers",
    "resample_uniform",
    "trim_boundary",
]

Kept = NDArray[np.intp]


# -- helpers ------------------------------------------------------------------------


def _knn(
    pts: NDArray[np.float64], k: int, tree: cKDTree | None
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """Distances and indices of the ``k`` nearest OTHER points, (n, k) each."""
    tree = cKDTree(pts) if tree is None else tree
    d, idx = tree.query(pts, k=k + 1, workers=-1)
    return d[:, 1:], idx[:, 1:]


def _check_tree(tree: cKDTree | None, n: int) -> None:
    if tree is not None and tree.n != n:
        raise InputError(f"tree was built on {tree.n} points but xyz has {n}")


def _spacing(pts: NDArray[np.float64], tree: cKDTree) -> float:
    """Median nearest-neighbour distance (duplicates ignored); DegenerateError on a single spot."""
    try:
        return median_spacing(pts, tree)
    except InputError:
        raise DegenerateError(
            f"all {len(pts)} points coincide: no spacing to preprocess with"
        ) from None


def _all(n: int) -> Kept:
    return np.arange(n, dtype=np.intp)


# -- 1. outliers ----------------------------------------------------------------------


def outlier_scores(xyz: ArrayLike, k: int = 8, tree: cKDTree | None = None) -> NDArray[np.float64]:
    """Local outlier score of every point, (n,) float64, about 1 on a clean surface.

    The score is ``d_i / min(median_j(d_j), 3 median(d))``: the point's mean
    distance to its ``k`` nearest neighbours over the median of the same
    quantity among those neighbours, the reference capped at three times the
    cloud's median. It is scale-free, so a region sampled up to 3x more
    sparsely (farther from the sensor, grazing angle) scores like any other,
    while a point floating off the surface scores high, also when its
    neighbours are other floaters (the cap).
    """
    pts = as_points(xyz)
    _check_tree(tree, len(pts))
    if len(pts) <= k:
        raise InputError(f"need more than k={k} points for outlier scores, got {len(pts)}")
    d, idx = _knn(pts, k, tree)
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


def _statistical_kept(scores: NDArray[np.float64], std_ratio: float) -> Kept:
    # robust spread (MAD) so the outliers themselves do not widen the threshold;
    # the floor keeps a perfectly regular grid (MAD ~ 0) from losing its border rows
    med = np.median(scores)
    sigma = max(1.4826 * np.median(np.abs(scores - med)), 0.1)
    return np.flatnonzero(scores <= med + std_ratio * sigma).astype(np.intp)


def remove_statistical_outliers(
    xyz: ArrayLike, k: int = 8, std_ratio: float = 3.0, tree: cKDTree | None = None
) -> Kept:
    """Indices of the points that are not statistical outliers, (m,) intp ascending.

    A point is an outlier when its :func:`outlier_scores` value exceeds
    ``median + std_ratio * sigma`` over the cloud, ``sigma`` being the robust
    standard deviation (1.4826 MAD, at least 0.1). Unlike the classic rule on
    raw mean distances (PCL's StatisticalOutlierRemoval) the score is relative
    to the local density, so density changes across the scan are not outliers.

    Parameters
    ----------
    xyz : (n, 3) float
    k : neighbours considered.
    std_ratio : threshold in robust standard deviations.
    tree : optional prebuilt ``cKDTree`` of ``xyz``.
    """
    pts = as_points(xyz)
    if len(pts) <= k:
        return _all(len(pts))
    return _statistical_kept(outlier_scores(pts, k, tree), std_ratio)


def remove_radius_outliers(
    xyz: ArrayLike, radius: float, min_neighbors: int, tree: cKDTree | None = None
) -> Kept:
    """Indices of the points with at least ``min_neighbors`` others within ``radius``, (m,) intp.

    ``radius`` in the cloud's unit. The classic fixed-radius filter: simple,
    but a fixed radius treats sparser regions as noise.
    """
    pts = as_points(xyz)
    _check_tree(tree, len(pts))
    if not radius > 0:
        raise InputError(f"radius must be > 0, got {radius}")
    tree = cKDTree(pts) if tree is None else tree
    counts = tree.query_ball_point(pts, r=radius, return_length=True, workers=-1) - 1
    return np.flatnonzero(counts >= min_neighbors).astype(np.intp)


def remove_small_clusters(
    xyz: ArrayLike,
    radius: float,
    min_points: int = 0,
    min_fraction: float = 0.01,
    k: int = 8,
    tree: cKDTree | None = None,
) -> Kept:
    """Indices of the points in large connected pieces, (m,) intp ascending.

    Two points are linked when one is among the other's ``k`` nearest
    neighbours and they are closer than ``radius`` (cloud unit). Pieces with
    fewer than ``max(min_points, min_fraction * n)`` points are dropped: they
    are clumps floating apart from the face. The largest piece is always kept.
    """
    pts = as_points(xyz)
    _check_tree(tree, len(pts))
    if len(pts) <= 1:
        return _all(len(pts))
    d, idx = _knn(pts, min(k, len(pts) - 1), tree)
    return _cluster_kept(d, idx, radius, max(min_points, min_fraction * len(pts)))


def _cluster_kept(
    d: NDArray[np.float64], idx: NDArray[np.intp], radius: float, min_size: float
) -> Kept:
    n, k = d.shape
    # the kNN table is already a CSR graph; a non-link becomes a harmless self-loop
    cols = np.where(d < radius, idx, np.arange(n)[:, None]).ravel()
    graph = csr_matrix((np.ones(n * k, np.int8), cols, np.arange(0, n * k + 1, k)), shape=(n, n))
    _, labels = connected_components(graph, directed=False)
    sizes = np.bincount(labels)
    big = sizes >= min(min_size, sizes.max())  # the largest piece always stays
    return np.flatnonzero(big[labels]).astype(np.intp)


# -- 3. boundary ----------------------------------------------------------------------


def _camera_depth(cloud: PointCloud) -> NDArray[np.float64]:
    """Depth along the sensor's optical axis (z of the camera frame)."""
    if cloud.camera is None:
        return cloud.xyz[:, 2].copy()
    T = cloud.camera.T_cloud_camera  # camera -> cloud; depth = z of the inverse image
    return (cloud.xyz - T[:3, 3]) @ T[:3, 2]


def _pixel_boundary(cloud: PointCloud, depth_jump: float, min_hole: int) -> NDArray[np.bool_]:
    pix = np.asarray(cloud.attributes["pixel"])
    n = len(cloud)
    if pix.ndim != 2 or pix.shape[1] != 2 or not np.issubdtype(pix.dtype, np.integer):
        raise InputError(
            f"attribute 'pixel' must be (n, 2) integer (row, col), got {pix.shape} {pix.dtype}"
        )
    if n and pix.min() < 0:
        raise InputError("attribute 'pixel' has negative (row, col) entries")
    if cloud.camera is not None:
        h, w = cloud.camera.height, cloud.camera.width
    else:
        h, w = (int(pix[:, 0].max()) + 1, int(pix[:, 1].max()) + 1) if n else (0, 0)
    if n and (pix[:, 0].max() >= h or pix[:, 1].max() >= w):
        raise InputError(f"attribute 'pixel' has entries outside the {h}x{w} image of the camera")
    index = np.full((h, w), -1, dtype=np.intp)
    index[pix[:, 0], pix[:, 1]] = np.arange(n)
    if n and np.count_nonzero(index >= 0) != n:
        raise InputError("attribute 'pixel' has two points on the same pixel")
    depth = np.full((h, w), np.nan)
    depth[pix[:, 0], pix[:, 1]] = _camera_depth(cloud)
    missing = index < 0
    if min_hole > 1:
        # tiny holes inside the surface (a dropped pixel, a removed outlier) are not borders
        labels, count = ndimage.label(missing)
        sizes = np.bincount(labels.ravel(), minlength=count + 1)
        touches = np.zeros(count + 1, dtype=bool)
        for edge in (labels[0], labels[-1], labels[:, 0], labels[:, -1]):
            touches[edge] = True
        small = (sizes < min_hole) & ~touches
        small[0] = False
        missing = missing & ~small[labels]
    # outside the image counts as missing; NaN depth (dropped pixel) counts as no jump
    pad_missing = np.pad(missing, 1, constant_values=True)
    pad_depth = np.pad(depth, 1, constant_values=np.nan)
    border = np.zeros((h, w), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            sl = (slice(1 + dr, 1 + dr + h), slice(1 + dc, 1 + dc + w))
            border |= pad_missing[sl]
            with np.errstate(invalid="ignore"):
                border |= np.abs(pad_depth[sl] - depth) > depth_jump
    border &= ~(index < 0)
    mask = np.zeros(n, dtype=bool)
    mask[index[border]] = True
    return mask


_BOUNDARY_K = 32  # neighbours of the geometric border test
_SECTORS = 32  # its angular resolution (11.25 degrees)


def _geometric_boundary(
    pts: NDArray[np.float64],
    nb: NDArray[np.intp],
    max_angle_gap: float,
    valid: NDArray[np.bool_] | None = None,
    rows: NDArray[np.intp] | None = None,
    chunk: int = 65_536,
) -> NDArray[np.bool_]:
    """(m,) bool: the neighbours ``nb`` (m, k) (self excluded) of ``pts[rows]`` leave a gap.

    Each point's tangent plane is fitted to its first 16 neighbours; the
    directions to all ``k`` neighbours, projected on it, mark 32 sectors of
    the circle; a run of empty sectors covering at least ``max_angle_gap``
    makes a border point. Neighbours with ``valid`` False are ignored.
    ``rows`` (m,) are the points tested (default: all).
    """
    from facecloud.normals import smallest_eigenvector

    n = len(nb)
    run = max(1, round(max_angle_gap / (2 * np.pi / _SECTORS)))
    full = np.uint64((1 << _SECTORS) - 1)
    out = np.empty(n, dtype=bool)
    for lo in range(0, n, chunk):
        hi = min(n, lo + chunk)
        idx = nb[lo:hi]
        w = np.ones(idx.shape) if valid is None else valid[idx].astype(np.float64)
        centre = pts[lo:hi] if rows is None else pts[rows[lo:hi]]
        vec = pts[idx] - centre[:, None, :]  # (m, k, 3)
        # tangent plane of the (valid) first 16 neighbours
        near, wn = vec[:, :16], w[:, :16, None]
        s1 = (near * wn).sum(axis=1)  # offsets are local: no cancellation in the moments
        cov = np.matmul((near * wn).transpose(0, 2, 1), near)
        cov -= s1[:, :, None] * s1[:, None, :] / np.maximum(wn.sum(axis=1), 1.0)[:, :, None]
        _, normal = smallest_eigenvector(cov)
        helper = np.where(np.abs(normal[:, :1]) < 0.9, [[1.0, 0.0, 0.0]], [[0.0, 1.0, 0.0]])
        u = np.cross(normal, helper)
        u /= np.linalg.norm(u, axis=1, keepdims=True)
        v = np.cross(normal, u)
        uv = np.matmul(vec, np.stack([u, v], axis=2))  # (m, k, 2) tangent coordinates
        ang = np.arctan2(uv[..., 1], uv[..., 0])
        sector = ((ang + np.pi) * (_SECTORS / (2 * np.pi))).astype(np.uint64) % _SECTORS
        bits = np.left_shift(np.uint64(1), sector) * (w > 0)  # unsigned: shifts stay logical
        empty = ~np.bitwise_or.reduce(bits, axis=1) & full
        empty |= empty << np.uint64(_SECTORS)  # circular: a run may wrap around
        runs = empty.copy()
        for shift in range(1, run):
            runs &= empty >> np.uint64(shift)
        out[lo:hi] = runs != 0
    return out


def _two_stage_boundary(
    pts: NDArray[np.float64],
    near: NDArray[np.intp],
    tree: cKDTree,
    k: int,
    max_angle_gap: float,
    valid: NDArray[np.bool_] | None = None,
) -> NDArray[np.bool_]:
    """The geometric border test on ``k`` neighbours, run only where the few ``near``
    neighbours (n, k0) already leave a gap.

    Fewer directions can only leave wider gaps, so the small test (with a
    two-sector margin for its slightly different tangent plane) passes every
    point the full one would flag; on a scan-like cloud it leaves only the
    border for the expensive ``k``-neighbour query.
    """
    margin = 2 * (2 * np.pi / _SECTORS)
    cand = np.flatnonzero(_geometric_boundary(pts, near, max_angle_gap - margin, valid))
    edge = np.zeros(len(pts), dtype=bool)
    if len(cand):
        _, nb = tree.query(pts[cand], k=min(k, len(pts) - 1) + 1, workers=-1)
        edge[cand] = _geometric_boundary(pts, nb[:, 1:], max_angle_gap, valid, rows=cand)
    return edge


def find_boundary(
    cloud: PointCloud,
    depth_jump: float | None = None,
    min_hole: int = 9,
    k: int = 32,
    max_angle_gap: float = 2 * np.pi / 3,
    tree: cKDTree | None = None,
) -> NDArray[np.bool_]:
    """(n,) bool, True for points on the border of the scan.

    With a ``pixel`` attribute (a range image): a point is on the border when
    one of its 8 pixel neighbours is missing (a hole of at least ``min_hole``
    pixels, or outside the image) or differs in depth by more than
    ``depth_jump`` (cloud unit, default 10 median spacings; depth = z in the
    camera frame).

    Otherwise geometrically: the directions to the ``k`` nearest neighbours,
    projected on the point's tangent plane, leave an empty angle of at least
    ``max_angle_gap`` radians (measured on 32 sectors; interior points are
    surrounded on all sides). With the defaults (32 neighbours, 120 degrees)
    on random samples of an annulus, no interior point is flagged and the
    flagged band is about one spacing wide; 16 neighbours with 90 degrees
    would flag ~20% of the interior, since 16 random directions leave a
    90-degree gap that often.
    """
    n = len(cloud)
    if n < 4:
        return np.ones(n, dtype=bool)
    if "pixel" in cloud.attributes:
        if depth_jump is None:
            depth_jump = 10.0 * median_spacing(cloud.xyz, tree)
        return _pixel_boundary(cloud, float(depth_jump), int(min_hole))
    _check_tree(tree, n)
    tree = cKDTree(cloud.xyz) if tree is None else tree
    _, near = _knn(cloud.xyz, min(8, n - 1), tree)
    return _two_stage_boundary(cloud.xyz, near, tree, k, float(max_angle_gap))


def _trim_band(xyz: NDArray[np.float64], edge: NDArray[np.bool_], width: float) -> Kept:
    """Indices of the points farther than ``width`` from every ``edge`` point."""
    if not edge.any():
        return _all(len(xyz))
    d, _ = cKDTree(xyz[edge]).query(xyz, k=1, distance_upper_bound=width, workers=-1)
    return np.flatnonzero(np.isinf(d)).astype(np.intp)


def trim_boundary(
    cloud: PointCloud,
    width: float,
    depth_jump: float | None = None,
    min_hole: int = 9,
    k: int = 32,
    max_angle_gap: float = 2 * np.pi / 3,
    tree: cKDTree | None = None,
) -> Kept:
    """Indices of the points farther than ``width`` from the scan's border, (m,) intp ascending.

    The border is :func:`find_boundary` (pixel grid for range images: holes,
    image edge, depth discontinuities; geometric otherwise); every point
    within ``width`` (cloud unit, 3D distance) of a border point is dropped,
    the border points included. ``width <= 0`` keeps everything.
    """
    n = len(cloud)
    if width <= 0 or n == 0:
        return _all(n)
    return _trim_band(
        cloud.xyz, find_boundary(cloud, depth_jump, min_hole, k, max_angle_gap, tree), width
    )


# -- 4. crop ----------------------------------------------------------------------------


def face_centre(cloud: PointCloud, k: int = 32, tree: cKDTree | None = None) -> NDArray[np.float64]:
    """A robust face centre, (3,) float64 in the cloud frame.

    With a camera: the point nearest the sensor (the nose tip of a face turned
    toward it) after a median filter over each point's ``k`` neighbours: the
    winner is the neighbourhood with the nearest median, and the centre the
    point realising that median, so clumps of fewer than ``k / 2`` stray
    points in front of the face cannot win. Without a camera: the
    coordinate-wise median of the points.
    """
    pts = cloud.xyz
    if len(pts) == 0:
        raise InputError("cannot find the centre of an empty cloud")
    if cloud.camera is None or len(pts) <= k:
        return np.median(pts, axis=0)
    dist = np.linalg.norm(pts - cloud.camera.position, axis=1)
    tree = cKDTree(pts) if tree is None else tree
    _, idx = tree.query(pts, k=k, workers=-1)
    med = np.partition(dist[idx], k // 2, axis=1)[:, k // 2]
    best = int(np.argmin(med))
    at_median = idx[best, np.argsort(dist[idx[best]])[k // 2]]  # the neighbour realising it
    return pts[at_median].copy()


def crop(
    cloud: PointCloud, radius: float, centre: ArrayLike | None = None, tree: cKDTree | None = None
) -> Kept:
    """Indices of the points within ``radius`` (cloud unit) of ``centre``, (m,) intp ascending.

    ``centre`` (3,) defaults to :func:`face_centre`. ``radius <= 0`` keeps everything.
    """
    if radius <= 0:
        return _all(len(cloud))
    c = (
        face_centre(cloud, tree=tree)
        if centre is None
        else np.asarray(centre, dtype=np.float64).reshape(3)
    )
    return np.flatnonzero(np.linalg.norm(cloud.xyz - c, axis=1) <= radius).astype(np.intp)


# -- 5. uniform density -------------------------------------------------------------------

# Poisson-disk radius in spacings. In the continuum a maximal random disk set of radius r
# has ~0.70 / r^2 points per unit area, but thinning a finite candidate set jams earlier:
# on a grid oversampled 4x, r = 0.7 s measured 1.00 / s^2 (r = 0.8 s: 0.78 / s^2), the
# density of the sparse grid of spacing s, which (pairs >= s apart) is left whole.
POISSON_RADIUS = 0.7


def resample_uniform(
    xyz: ArrayLike,
    spacing: float | None = None,
    rng: np.random.Generator | int | None = None,
    tree: cKDTree | None = None,
) -> Kept:
    """Indices of a density-uniform subset of the input points, (m,) intp ascending.

    A maximal Poisson-disk subset: no two kept points are closer than
    ``r = 0.7 * spacing`` and every input point lies within ``r`` of a kept
    one. Regions sampled more densely than ``spacing`` are thinned to about
    one point per ``spacing**2``; sparser regions are kept whole. Kept points
    are real input points, so every attribute stays valid.

    ``spacing`` (cloud unit) defaults to the cloud's median nearest-neighbour
    distance. The subset is the greedy one in a random priority order
    (``rng``), computed in parallel rounds (Luby's maximal independent set on
    the graph of pairs closer than ``r``), not one point at a time.
    """
    pts = as_points(xyz)
    n = len(pts)
    _check_tree(tree, n)
    if n < 2:
        return _all(n)
    tree = cKDTree(pts) if tree is None else tree
    if spacing is None or spacing <= 0:
        spacing = median_spacing(pts, tree)
    r = POISSON_RADIUS * float(spacing)
    pairs = tree.query_pairs(r, output_type="ndarray")
    if len(pairs) == 0:
        return _all(n)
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


# -- composition ------------------------------------------------------------------------


@contextlib.contextmanager
def _steps(total: int, enabled: bool) -> Iterator[Any]:
    if not enabled:
        yield lambda description: None
        return
    from rich.progress import Progress

    with Progress(transient=True) as bar:
        task = bar.add_task("preprocess", total=total)

        def advance(description: str) -> None:
            bar.update(task, advance=1, description=description)

        yield advance


def preprocess(
    cloud: PointCloud,
    config: PreprocessConfig | None = None,
    rng: np.random.Generator | int | None = None,
    progress: bool = False,
) -> tuple[PointCloud, Kept]:
    """Clean a scan: outliers, small clusters, border, crop, uniform density.

    Returns ``(cleaned, kept)`` where ``kept`` (m,) intp indexes the INPUT
    cloud: ``cleaned`` equals ``cloud.select(kept)``. Points with non-finite
    coordinates are dropped first, exact duplicates next (the first of each
    set is kept). Raises :class:`DegenerateError` when a step would leave no
    point. Lengths in ``config`` given in spacings are
    multiples of the input's median spacing. ``rng`` drives the random order
    of the Poisson-disk resampling. ``progress`` shows a rich progress bar
    (worth it from about a million points).
    """
    cfg = config or PreprocessConfig()
    kept = np.flatnonzero(np.isfinite(cloud.xyz).all(axis=1)).astype(np.intp)
    if len(kept) < 2:
        raise InputError(f"need at least 2 finite points to preprocess, got {len(kept)}")
    # the steps see a light cloud (xyz, pixel, camera); the full one is selected once at the end
    light = {"pixel": cloud.attributes["pixel"]} if "pixel" in cloud.attributes else {}
    cur = PointCloud(cloud.xyz, attributes=light, camera=cloud.camera)
    if len(kept) < len(cloud):
        cur = cur.select(kept)

    def keep(sub: Kept, stage: str) -> None:
        nonlocal cur, kept
        if len(sub) == 0:
            raise DegenerateError(
                f"preprocess: the {stage} step removed all {len(cur)} points "
                "(not a surface scan? see PreprocessConfig to switch steps off)"
            )
        if len(sub) < len(cur):
            cur, kept = cur.select(sub), kept[sub]

    with _steps(4, progress) as step:
        tree = cKDTree(cur.xyz)
        n = len(cur)
        k = min(cfg.outlier_k, n - 1)
        clean = k >= 2 and (cfg.outlier_std > 0 or cfg.cluster_link_spacings > 0)
        # an unorganised cloud finds its border from the same neighbour query
        geometric = cfg.boundary_spacings > 0 and "pixel" not in cur.attributes and n > 4
        edge = None
        if clean or geometric:
            d, idx = _knn(cur.xyz, min(max(k, 8), n - 1), tree)
            if d[:, 0].min() == 0:
                # exact duplicates fill neighbour lists and cut the cluster graph: first of each
                _, first = np.unique(cur.xyz, axis=0, return_index=True)
                keep(np.sort(first).astype(np.intp), "duplicate")
                if len(cur) < 4:
                    raise DegenerateError(f"only {len(cur)} distinct points: nothing to preprocess")
                n, tree = len(cur), cKDTree(cur.xyz)
                k = min(k, n - 1)
                d, idx = _knn(cur.xyz, min(max(k, 8), n - 1), tree)
        spacing = _spacing(cur.xyz, tree)
        if clean or geometric:
            good = np.ones(n, dtype=bool)
            if clean and cfg.outlier_std > 0:
                good[:] = False
                good[_statistical_kept(_scores(d[:, :k], idx[:, :k]), cfg.outlier_std)] = True
            if clean and cfg.cluster_link_spacings > 0:
                big = np.zeros(n, dtype=bool)
                min_size = max(cfg.cluster_min_points, cfg.cluster_min_fraction * n)
                # 8 links per point connect a surface; more only cost time
                links = cfg.cluster_link_spacings * spacing
                big[_cluster_kept(d[:, :8], idx[:, :8], links, min_size)] = True
                good &= big
            if geometric:
                edge = _two_stage_boundary(
                    cur.xyz, idx[:, :8], tree, _BOUNDARY_K, 2 * np.pi / 3, valid=good
                )[good]
            del d, idx
            keep(np.flatnonzero(good).astype(np.intp), "outlier")
        step("outliers")
        if edge is not None:
            keep(_trim_band(cur.xyz, edge, cfg.boundary_spacings * spacing), "border")
        elif cfg.boundary_spacings > 0:
            keep(
                trim_boundary(
                    cur,
                    cfg.boundary_spacings * spacing,
                    depth_jump=cfg.depth_jump_spacings * spacing,
                    min_hole=cfg.boundary_min_hole,
                ),
                "border",
            )
        step("boundary")
        if cfg.crop_radius > 0:
            keep(crop(cur, cfg.crop_radius), "crop")
        if cfg.resample:
            target = cfg.spacing if cfg.spacing > 0 else spacing
            keep(resample_uniform(cur.xyz, target, rng=rng), "resample")
        step("resample")
    return (cloud if len(kept) == len(cloud) else cloud.select(kept)), kept
