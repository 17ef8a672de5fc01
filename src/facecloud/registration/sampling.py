"""The source sample ICP iterates on, its neighbourhoods and wide patches; normal-space sampling.

The source is sampled once (``sampling``: uniform, or normal-space,
Rusinkiewicz & Levoy 2001), filtered like the target (the mean of each
point's ``denoise_k`` neighbours), and given the neighbourhoods the rigid
weighting averages over: ``smoothing_k`` sample neighbours (the narrow
kernel) and patches of about ``rigid_wide_k`` sample points (the wide one).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, as_rng
from facecloud.config import RegistrationConfig
from facecloud.errors import DegenerateError
from facecloud.normals import smallest_eigenvector
from facecloud.registration.system import MIN_POINTS
from facecloud.registration.target import unit, workers

__all__ = ["Source", "WidePatches", "make_source", "normal_space_sample", "wide_patches"]

_WIDE_CENTRE_STRIDE = 8
"""every 8th sample point is a wide patch's centre"""
_WIDE_BLEND = 8
"""each sample point averages the means of its 8 nearest patches"""


@dataclass(frozen=True)
class WidePatches:
    """Wide residual averages as two sparse 0/1 matrices: patch means at centres, then a blend.

    Attributes
    ----------
    members : (c, m) scipy.sparse.csr_matrix
        Row j marks the sample points of patch j.
    blend : (m, c) scipy.sparse.csr_matrix
        Row i marks the patches whose means sample point i averages.
    """

    members: csr_matrix  # (c, m): row j marks the sample points of patch j
    blend: csr_matrix  # (m, c): row i marks the patches whose means sample point i averages

    def average(self, rv: NDArray[np.float64], ok: NDArray[np.bool_]) -> NDArray[np.float64]:
        """(m,) each sample point's blend of the mean of ``rv`` over the ``ok`` members of nearby patches.

        Parameters
        ----------
        rv : (m,) float64
            A value per sample point, already zero where not ``ok`` (it is summed as given;
            only the counts use ``ok``).
        ok : (m,) bool
            The sample points that count.

        Returns
        -------
        (m,) float64
            Patches without an ``ok`` member are left out of the blend; 0 where none of a
            point's patches has one.
        """
        cnt = self.members @ ok.astype(np.float64)
        has = (cnt > 0).astype(np.float64)
        mean = (self.members @ rv) / np.maximum(cnt, 1.0)
        return (self.blend @ mean) / np.maximum(self.blend @ has, 1.0)


@dataclass
class Source:
    """The source sample, source frame (cloud unit).

    Attributes
    ----------
    xyz : (m, 3) float64
        The sample after the denoising filter.
    normals : (m, 3) float64
        Unit normals (sign arbitrary).
    smooth_nb : (m, ks) intp
        Sample neighbours for residual averaging (the narrow kernel).
    wide : WidePatches or None
        The wide rigid kernel's patches (None: narrow kernel only).
    radius : float
        RMS distance of ``xyz`` from its centroid (> 0).
    raw : (m, 3) float64
        The sample as measured.
    """

    xyz: NDArray[np.float64]  # (m, 3) the sample after the denoising filter, source frame
    normals: NDArray[np.float64]  # (m, 3)
    smooth_nb: NDArray[np.intp]  # (m, ks) sample neighbours for residual averaging
    wide: WidePatches | None  # the wide rigid kernel's patches (None: narrow kernel only)
    radius: float  # RMS distance of ``xyz`` from its centroid
    raw: NDArray[np.float64]  # (m, 3) the sample as measured

    def subset(self, sel: NDArray[np.intp]) -> Source:
        """The points ``sel``, without wide patches (``smooth_nb`` keeps the full sample's indices).

        Parameters
        ----------
        sel : (s,) intp
            Indices into the sample.

        Returns
        -------
        Source
            ``s`` points, same ``radius``, ``wide`` None.
        """
        return Source(
            self.xyz[sel], self.normals[sel], self.smooth_nb[sel], None, self.radius, self.raw[sel]
        )


def make_source(
    source: PointCloud,
    xyz: NDArray[np.float64],
    m: int,
    cfg: RegistrationConfig,
    gen: np.random.Generator,
    denoise_k: int,
) -> Source:
    """A sample of ``m`` of the source points ``xyz`` (n, 3), filtered with ``denoise_k`` neighbours.

    Normals are ``source``'s when it has them, else plane fits over 16
    neighbours.

    Parameters
    ----------
    source : PointCloud
        The source cloud (its normals, if any, are used).
    xyz : (n, 3) float64
        Its checked points, source frame.
    m : int
        The sample size (all points when ``n <= m``).
    cfg : RegistrationConfig
        ``sampling``, ``smoothing_k`` and ``rigid_wide_k``.
    gen : numpy.random.Generator
        Draws the sample.
    denoise_k : int
        Neighbours of the denoising filter.

    Returns
    -------
    Source
        Wide patches only when ``rigid_wide_k > smoothing_k``.

    Raises
    ------
    DegenerateError
        Fewer than ``MIN_POINTS`` points, or a sample whose points all coincide.
    InputError
        ``source``'s normals have a zero or non-finite row.
    """
    n = len(xyz)
    if n < MIN_POINTS:
        raise DegenerateError(f"source has {n} points; a rigid motion needs at least {MIN_POINTS}")
    tree = cKDTree(xyz)
    if cfg.sampling == "uniform":
        pool = np.arange(n) if n <= m else np.sort(gen.choice(n, m, replace=False))
        sel = np.arange(len(pool))
    else:
        # normal-space sampling needs normals on a candidate pool twice the sample
        pool = np.arange(n) if n <= 2 * m else np.sort(gen.choice(n, 2 * m, replace=False))
    nrm, centres = _local_surface(xyz, tree, pool, 16, denoise_k)
    if source.normals is not None:
        nrm = unit(np.asarray(source.normals, dtype=np.float64)[pool], "source normals")
    if cfg.sampling != "uniform":
        sel = normal_space_sample(nrm, m, gen)
    pts = centres[sel]
    centre = pts.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((pts - centre) ** 2, axis=1))))
    if not radius > 0:
        raise DegenerateError("source points coincide: nothing to align")
    ks = min(cfg.smoothing_k, len(pts))
    _, nb = cKDTree(pts).query(pts, k=ks, workers=workers(len(pts)))
    nb = nb.reshape(len(pts), ks)
    wide = wide_patches(pts, cfg.rigid_wide_k) if cfg.rigid_wide_k > cfg.smoothing_k else None
    return Source(pts, nrm[sel], nb[:, :ks], wide, radius, xyz[pool[sel]])


def wide_patches(pts: NDArray[np.float64], k: int) -> WidePatches:
    """Patches of about ``k`` sample points around every 8th sample point, blended 8 at a time.

    A patch is the ``k // 2`` nearest of every second sample point (the area of ``k``
    points at half the search); a point's wide average is the mean of its 8 nearest
    patches' means, so it varies smoothly over the face (measurements:
    docs/experiments/registration.md).

    Parameters
    ----------
    pts : (m, 3) float64
        The sample points.
    k : int
        The patch size in sample points.

    Returns
    -------
    WidePatches
        ``ceil(m / 8)`` patches.
    """
    m = len(pts)
    centres = pts[::_WIDE_CENTRE_STRIDE]
    half = np.arange(0, m, 2)
    kh = min(max(k // 2, 1), len(half))
    _, nbw = cKDTree(pts[half]).query(centres, k=kh, workers=workers(len(centres) * kh))
    cols = half[nbw.reshape(len(centres), kh)].ravel()
    members = csr_matrix(
        (np.ones(cols.size), cols, np.arange(0, cols.size + 1, kh)), (len(centres), m)
    )
    kb = min(_WIDE_BLEND, len(centres))
    _, nbb = cKDTree(centres).query(pts, k=kb, workers=workers(m))
    nbb = nbb.reshape(m, kb).ravel()
    blend = csr_matrix((np.ones(nbb.size), nbb, np.arange(0, nbb.size + 1, kb)), (m, len(centres)))
    return WidePatches(members, blend)


def _local_surface(
    xyz: NDArray[np.float64], tree: cKDTree, idx: NDArray[np.intp], k: int, denoise_k: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Plane-fit normals over ``k`` neighbours and means of ``denoise_k`` neighbours, at points ``idx``."""
    kk = min(max(k, denoise_k), len(xyz))
    _, nb = tree.query(xyz[idx], k=kk, workers=workers(len(idx)))
    nb = nb.reshape(len(idx), kk)
    P = xyz[nb[:, :k]]
    P -= P.mean(axis=1, keepdims=True)
    normals = smallest_eigenvector(np.einsum("mki,mkj->mij", P, P))[1]
    return normals, xyz[nb[:, : max(denoise_k, 1)]].mean(axis=1)


def normal_space_sample(
    normals: ArrayLike, m: int, rng: np.random.Generator | int | None = None, bins: int = 8
) -> NDArray[np.intp]:
    """Indices of ``m`` points spread evenly over normal directions (Rusinkiewicz & Levoy 2001).

    The unit ``normals`` (n, 3) (sign ignored) are put in ``bins`` x ``bins``
    cells per cube face; points are drawn round-robin over the cells, so rare
    orientations (the nose's flanks, the brow) that constrain the rotation are
    not drowned by the many front-facing points.

    Parameters
    ----------
    normals : (n, 3) array_like
        Unit normals (sign ignored).
    m : int
        How many to draw.
    rng : numpy.random.Generator, seed or None
        Drives the draw.
    bins : int
        Cells per cube-face side.

    Returns
    -------
    (min(m, n),) intp
        Ascending, distinct indices into ``normals`` (all of them when ``m >= n``).
    """
    nrm = np.asarray(normals, dtype=np.float64)
    n = len(nrm)
    if m >= n:
        return np.arange(n)
    gen = as_rng(rng)
    # sign-agnostic: fold onto the hemisphere of the dominant normal direction
    mean_dir = np.linalg.svd(nrm[:: max(1, n // 2000)], full_matrices=False)[2][0]
    nrm = np.where((nrm @ mean_dir)[:, None] < 0, -nrm, nrm)
    face = np.argmax(np.abs(nrm), axis=1)
    major = np.abs(nrm[np.arange(n), face])
    uv = np.delete(nrm, 0, axis=1), np.delete(nrm, 1, axis=1), np.delete(nrm, 2, axis=1)
    coords = np.choose(face[:, None], uv) / np.maximum(major, 1e-12)[:, None]  # in [-1, 1]
    cell = np.clip(((coords + 1.0) * 0.5 * bins).astype(np.intp), 0, bins - 1)
    sign = (nrm[np.arange(n), face] > 0).astype(np.intp)
    key = ((face * 2 + sign) * bins + cell[:, 0]) * bins + cell[:, 1]
    # rank of each point within its cell, in random order; take the lowest ranks first
    order = gen.permutation(n)
    k_sorted = key[order]
    srt = np.argsort(k_sorted, kind="stable")
    ks = k_sorted[srt]
    starts = np.r_[0, np.flatnonzero(np.diff(ks)) + 1]
    rank_sorted = np.arange(n) - np.repeat(starts, np.diff(np.r_[starts, n]))
    rank = np.empty(n, np.intp)
    rank[order[srt]] = rank_sorted
    pick = np.lexsort((gen.random(n), rank))[:m]
    return np.sort(pick)
