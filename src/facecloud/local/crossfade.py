"""The cross-fade of two scans (beyond the paper): which scan shows each place, and when.

With ``[morph] crossfade`` a segment holds both scans' points, each moving along its own
motion (:func:`facecloud.local.motion.both_ways`, :func:`facecloud.local.blanks.backward`),
and they swap place by place: :func:`swap` gives every point its swap time from one
smooth field (:func:`swap_field`, value noise of :func:`swap_times`) in the source's
frame; :meth:`facecloud.segment.Segment.join` turns the times into opacity ramps. A pair
is computed in one order and the other direction is that segment reversed
(:func:`facecloud.pair.segment`), so B -> A swaps each place at ``1 -`` the time A -> B
does.
"""

from __future__ import annotations

import hashlib

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud

__all__ = ["digest", "swap", "swap_field", "swap_times"]

SWAP_CELL_SPACINGS = 8.0
"""the lattice of :func:`swap_field`, in the target's spacings: places of about this size
swap together"""


def swap_times(xyz: ArrayLike) -> NDArray[np.float64]:
    """A uniform pseudo-random number per point, a hash of its coordinates' bits.

    The same point gets the same number in every segment it joins, source or
    target (the cross-fade's swap times, :meth:`facecloud.segment.Segment.join`).

    Parameters
    ----------
    xyz : (n, 3) array_like
        The points (as float64).

    Returns
    -------
    (n,) float64
        In [0, 1).
    """
    bits = np.ascontiguousarray(np.asarray(xyz, dtype=np.float64)).view(np.uint64).reshape(-1, 3)
    h = bits[:, 0] * np.uint64(0x9E3779B97F4A7C15)
    h ^= bits[:, 1] * np.uint64(0xC2B2AE3D27D4EB4F) + (h >> np.uint64(29))
    h ^= bits[:, 2] * np.uint64(0x165667B19E3779F9) + (h >> np.uint64(32))
    # splitmix64's finaliser
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return (h >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def swap_field(xyz: ArrayLike, cell: float) -> NDArray[np.float64]:
    """Smooth value noise at ``xyz``: nearby points get nearby values.

    :func:`swap_times` of the lattice corners, blended trilinearly with a smoothstep,
    then spread to about uniform (and clipped).

    Parameters
    ----------
    xyz : (n, 3) array_like
        The points, in the frame whose lattice is used.
    cell : float
        The lattice's cell, in the points' unit.

    Returns
    -------
    (n,) float64
        In [0, 1].
    """
    g = np.asarray(xyz, dtype=np.float64) / cell
    base = np.floor(g)
    f = g - base
    f = f * f * (3.0 - 2.0 * f)
    out = np.zeros(len(g))
    for corner in np.ndindex(2, 2, 2):
        c = np.asarray(corner, dtype=np.float64)
        w = np.prod(np.where(c == 1.0, f, 1.0 - f), axis=1)
        out += w * swap_times(base + c)
    # the blend of 8 uniforms crowds around 0.5; a rank-free stretch back toward uniform
    return np.clip(0.5 + 2.2 * (out - 0.5), 0.0, 1.0)


def digest(cloud: PointCloud) -> bytes:
    """16 bytes that identify a cloud's points (blake2b of its coordinates).

    Parameters
    ----------
    cloud : PointCloud

    Returns
    -------
    bytes
        16 bytes; the same for the same ``xyz`` values in the same order.
    """
    return hashlib.blake2b(np.ascontiguousarray(cloud.xyz).tobytes(), digest_size=16).digest()


def swap(source, landed, extra, spacing, blank_spacings):
    """The cross-fade's swap times of the source points and of ``extra``'s.

    One smooth field (:func:`swap_field`, lattice :data:`SWAP_CELL_SPACINGS` spacings)
    in the source's frame, at the source points and at ``extra``'s starts
    (:meth:`facecloud.segment.Segment.join` turns the times into opacity ramps). The
    other direction of a pair is this one reversed (:func:`facecloud.pair.segment`), so
    B -> A swaps each place at ``1 -`` the time A -> B does. A source point with no
    joined, covered target point within ``blank_spacings`` of its landing has no one
    to swap with: NaN, it stays.

    Parameters
    ----------
    source : PointCloud
        The source (n points), in the source's head frame.
    landed : (n, 3) float64
        Where the source's points land at t=1, in the source's head frame.
    extra : TargetOnly or None
        The target points that join the segment
        (:func:`facecloud.local.blanks.backward`), source's head frame.
    spacing : float
        The target's median spacing.
    blank_spacings : float
        How near a joined point must be to a landing to swap with it, in spacings.

    Returns
    -------
    t_src : (n,) float64
        Each source point's swap time in [0, 1], or NaN (all NaN when ``extra``
        is None).
    t_extra : (e,) float64
        Each of ``extra``'s points' swap time in [0, 1] (empty when ``extra`` is None).
    """
    cell = SWAP_CELL_SPACINGS * spacing
    if extra is None:
        return np.full(len(source), np.nan), np.zeros(0)
    t_src, t_extra = swap_field(source.xyz, cell), swap_field(extra.xyz0, cell)
    covered = ~extra.uncovered
    if covered.any():
        d, _ = cKDTree((extra.xyz0 + extra.d_xyz)[covered]).query(landed, k=1, workers=-1)
        t_src = np.where(d <= blank_spacings * spacing, t_src, np.nan)
    else:
        t_src = np.full(len(source), np.nan)
    return t_src, t_extra
