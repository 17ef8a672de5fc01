"""Step 3 of preprocessing: the border of the scan, and trimming a band along it.

Range sensors are least reliable at the border of what they see: the edge of
the image, holes, depth discontinuities. :func:`find_boundary` flags the
border points (on the pixel grid for a range image, geometrically
otherwise); :func:`trim_boundary` returns the indices of the points farther
than a width from every one of them. :func:`flying_pixels` flags the
pixels of a range image that lie on neither side of a depth jump (mixed
measurements): what preprocessing removes from range images by default.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, median_spacing
from facecloud.errors import InputError
from facecloud.preprocess.outliers import Kept, Neighbours, check_tree, keep_all, neighbour_columns

__all__ = ["find_boundary", "flying_pixels", "trim_boundary"]


def _camera_depth(cloud: PointCloud) -> NDArray[np.float64]:
    """Depth along the sensor's optical axis (z of the camera frame)."""
    if cloud.camera is None:
        return cloud.xyz[:, 2].copy()
    T = cloud.camera.T_cloud_camera  # camera -> cloud; depth = z of the inverse image
    return (cloud.xyz - T[:3, 3]) @ T[:3, 2]


def _pixel_edges(
    cloud: PointCloud, depth_jump: float, min_hole: int
) -> tuple[NDArray[np.bool_], NDArray[np.bool_]]:
    """(n,) bool twice: points next to a missing pixel (a hole of at least ``min_hole``
    pixels, or outside the image), and points next to a depth discontinuity (an 8-neighbour
    farther than ``depth_jump`` in depth, on either side of it)."""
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
        from scipy import ndimage  # here: only range images need it, and it takes 0.07 s to import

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
    hole = np.zeros((h, w), dtype=bool)
    jump = np.zeros((h, w), dtype=bool)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            sl = (slice(1 + dr, 1 + dr + h), slice(1 + dc, 1 + dc + w))
            hole |= pad_missing[sl]
            with np.errstate(invalid="ignore"):
                jump |= np.abs(pad_depth[sl] - depth) > depth_jump
    there = index >= 0
    masks = np.zeros((2, n), dtype=bool)
    masks[0, index[hole & there]] = True
    masks[1, index[jump & there]] = True
    return masks[0], masks[1]


_SECTORS = 32  # angular resolution of the geometric border test (11.25 degrees)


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
    from facecloud.normals import smallest_eigenvector, tangent_basis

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
        u, v = tangent_basis(normal)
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
    neighbours: Neighbours | None = None,
    valid: NDArray[np.bool_] | None = None,
) -> NDArray[np.bool_]:
    """Flags of the points on the border of the scan.

    Parameters
    ----------
    cloud : PointCloud
        With a ``pixel`` attribute (a range image): the pixel-grid test; otherwise the
        geometric one (normals not needed).
    depth_jump : float, optional
        Range image: a pixel neighbour farther in depth (z in the camera frame) than this is
        a border (cloud unit; default 10 median spacings).
    min_hole : int
        Range image: a missing region of at least this many pixels (or outside the image)
        makes its neighbours border points.
    k : int
        Geometric: neighbours whose directions are tested.
    max_angle_gap : float
        Geometric: radians; a point whose ``k`` neighbour directions, projected on its
        tangent plane, leave an empty angle of at least this (measured on 32 sectors) is on
        the border. With the defaults the flagged band is about one spacing wide
        (docs/experiments/preprocess.md).
    tree : cKDTree, optional
        Built on the cloud's points.
    neighbours : Neighbours, optional
        Geometric: a :func:`~facecloud.preprocess.nearest_neighbours` table of the cloud
        (its first 8 columns pick the candidates).
    valid : (n,) bool, optional
        Geometric: False for points that must not count as neighbours (e.g. outliers about
        to be removed).

    Returns
    -------
    (n,) bool
        True on the border; fewer than 4 points are all border.

    Raises
    ------
    InputError
        A ``pixel`` attribute that is not (n, 2) integers inside the camera's image, one per
        pixel; ``valid`` given for a range image or of the wrong shape.
    """
    n = len(cloud)
    if n < 4:
        return np.ones(n, dtype=bool)
    if "pixel" in cloud.attributes:
        if valid is not None:
            raise InputError("valid applies to the geometric border test, not to a range image")
        if depth_jump is None:
            depth_jump = 10.0 * median_spacing(cloud.xyz, tree)
        hole, jump = _pixel_edges(cloud, float(depth_jump), int(min_hole))
        return hole | jump
    check_tree(tree, n)
    if valid is not None and np.shape(valid) != (n,):
        raise InputError(f"valid must be ({n},) bool, got shape {np.shape(valid)}")
    tree = cKDTree(cloud.xyz) if tree is None else tree
    _, near = neighbour_columns(cloud.xyz, min(8, n - 1), tree, neighbours)
    return _two_stage_boundary(cloud.xyz, near, tree, k, float(max_angle_gap), valid)


def flying_pixels(
    cloud: PointCloud, depth_jump: float | None = None, tree: cKDTree | None = None
) -> NDArray[np.bool_]:
    """Flags of the flying pixels of a range image.

    A pixel flies when none of its 8 neighbours present lies within half of ``depth_jump``
    of it in depth while one of them is farther than ``depth_jump``: a mixed measurement
    between a silhouette and what lies behind it, on neither surface. Pixels on either side
    of a depth jump that continue their own surface are kept (the rims of the mouth's and
    the eyes' openings, a face's outline).

    Parameters
    ----------
    cloud : PointCloud
        A range image (the ``pixel`` attribute; depth = z in the camera frame).
    depth_jump : float, optional
        Cloud unit; default 10 median spacings.
    tree : cKDTree, optional
        Built on the cloud's points (for the default ``depth_jump``).

    Returns
    -------
    (n,) bool
        True for a flying pixel (none below 4 points).

    Raises
    ------
    InputError
        No ``pixel`` attribute.
    """
    if "pixel" not in cloud.attributes:
        raise InputError("flying pixels need a range image (a 'pixel' attribute)")
    n = len(cloud)
    if n < 4:
        return np.zeros(n, dtype=bool)
    if depth_jump is None:
        depth_jump = 10.0 * median_spacing(cloud.xyz, tree)
    pix = np.asarray(cloud.attributes["pixel"])
    h, w = int(pix[:, 0].max()) + 1, int(pix[:, 1].max()) + 1
    depth = np.full((h + 2, w + 2), np.nan)
    depth[pix[:, 0] + 1, pix[:, 1] + 1] = _camera_depth(cloud)
    z = depth[pix[:, 0] + 1, pix[:, 1] + 1]
    nearest = np.full(n, np.inf)
    farthest = np.zeros(n)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            if dr == 0 and dc == 0:
                continue
            dz = np.abs(depth[pix[:, 0] + 1 + dr, pix[:, 1] + 1 + dc] - z)
            has = np.isfinite(dz)
            nearest[has] = np.minimum(nearest[has], dz[has])
            farthest[has] = np.maximum(farthest[has], dz[has])
    return (nearest > 0.5 * depth_jump) & (farthest > depth_jump) & np.isfinite(nearest)


def _trim_band(xyz: NDArray[np.float64], edge: NDArray[np.bool_], width: float) -> Kept:
    """Indices of the points farther than ``width`` from every ``edge`` point."""
    if not edge.any():
        return keep_all(len(xyz))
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
    boundary: NDArray[np.bool_] | None = None,
) -> Kept:
    """Indices of the points farther than ``width`` from the scan's border.

    Parameters
    ----------
    cloud : PointCloud
    width : float
        Cloud unit, 3D distance: every point within it of a border point is dropped, the
        border points included; ``<= 0`` keeps everything.
    depth_jump, min_hole, k, max_angle_gap, tree
        As for :func:`find_boundary`, which finds the border unless ``boundary`` is given.
    boundary : (n,) bool, optional
        The border flags.

    Returns
    -------
    (m,) intp
        Ascending.

    Raises
    ------
    InputError
        ``boundary`` of the wrong shape, and as for :func:`find_boundary`.
    """
    n = len(cloud)
    if width <= 0 or n == 0:
        return keep_all(n)
    if boundary is None:
        boundary = find_boundary(cloud, depth_jump, min_hole, k, max_angle_gap, tree)
    elif np.shape(boundary) != (n,):
        raise InputError(f"boundary must be ({n},) bool, got shape {np.shape(boundary)}")
    return _trim_band(cloud.xyz, np.asarray(boundary, dtype=bool), width)
