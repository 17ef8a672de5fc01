"""Stage 6: RBF interpolation of position, normal and colour (paper eq. 2 and eq. 3).

:func:`rbf_weights` is eq. 3 with the Gaussian ``phi``, :func:`interpolate` is eq. 2 and
:func:`interpolate_normals` eq. 2 on unit normals; :class:`Increments` holds eq. 2's
result for many points (start values and the increments to time 1), from which
:class:`facecloud.segment.Segment` makes the frames between two keyframes.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.errors import InputError

__all__ = ["Increments", "Weights", "interpolate", "interpolate_normals", "rbf_weights"]

Weights = Literal["normalized", "printed"]


@dataclass(frozen=True)
class Increments:
    """Eq. 2 for ``m`` points, evaluated once: their values at u = 0 and the increments to u = 1.

    At local time ``u`` a point is ``xyz0 + u * d_xyz`` (eq. 2's ``P_i + t sum_j w_ij
    (Q_ij - P_i)`` with the sum, the increment, computed once), its normal ``normals0 + u *
    d_normals`` renormalised, its colour ``colors0 + u * d_colors``. All in one frame and unit.

    Attributes
    ----------
    xyz0, d_xyz : (m, 3) float64
        The points at u = 0 and their increments.
    normals0, d_normals : (m, 3) float64
        The unit normals at u = 0 and their increments.
    colors0, d_colors : (m, 3) float64 or None
        RGB in [0, 1] at u = 0 and the increments; None without colour.
    weight : (m,) float64
        Each point's confidence in [0, 1].
    """

    xyz0: NDArray[np.float64]
    d_xyz: NDArray[np.float64]
    normals0: NDArray[np.float64]
    d_normals: NDArray[np.float64]
    colors0: NDArray[np.float64] | None
    d_colors: NDArray[np.float64] | None
    weight: NDArray[np.float64]


_ROWS = 1 << 16  # rows of the features' differences at a time


def rbf_weights(
    source_features: ArrayLike,
    neighbour_features: ArrayLike,
    h: float = 0.0,
    weights: Weights = "normalized",
    index: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], float]:
    """The weights ``w_ij`` of eq. 2 from the Gaussian RBF of eq. 3.

    Paper eq. 3::

        phi(x) = exp(-2 x^2 / h^2),   x = sum_j || Q_ij(N, C) - P_i(N, C) ||

    As printed, ``x`` sums over j, which gives all k neighbours of ``P_i`` the
    same weight (the RBF then only scales the whole step). We use the
    per-neighbour difference ``x_ij = || Q_ij(N, C) - P_i(N, C) ||`` instead,
    so a neighbour whose normal (and colour) agrees with ``P_i`` counts more.

    Parameters
    ----------
    source_features : (n, f) float
        Per source point the features compared: the unit normal (3), followed
        by the RGB colour in [0, 1] (3) when both scans have colour.
    neighbour_features : (n, k, f) float, or (m, f) with ``index``
        The same features of its k corresponding points ``Q_ij``; with ``index``,
        those of every target point.
    h : float
        RBF width; 0 = from the data: the median of the ``x_ij`` (so a typical
        neighbour gets ``phi = exp(-2)``), floored to keep it positive.
    weights : "normalized" | "printed"
        ``"normalized"``: ``w_ij = phi_ij / sum_j phi_ij``, so eq. 2 at t=1
        lands on the weighted mean of the ``Q_ij`` (on the target).
        ``"printed"``: ``w_ij = phi_ij / k`` exactly as eq. 2 is printed; since
        ``phi <= 1`` the points stop short of the target at t=1.
    index : (n, k) int, optional
        The corresponding points' rows of ``neighbour_features`` (m, f): the same
        weights as of ``neighbour_features[index]``, without that (n, k, f) array.

    Returns
    -------
    w : (n, k) float64
        The weights ``w_ij``; a row whose ``phi`` all vanish gets ``1 / k`` each
        (``"normalized"``).
    h : float
        The width used.

    Raises
    ------
    InputError
        Features not ``(n, f)`` and ``(n, k, f)`` with matching ``n`` and ``f``, or an
        unknown ``weights``.
    """
    p = np.asarray(source_features, dtype=np.float64)
    q = np.asarray(neighbour_features, dtype=np.float64)
    if index is not None:
        index = np.asarray(index, dtype=np.intp)
        if q.ndim != 2 or index.ndim != 2 or len(index) != len(p):
            raise InputError(
                f"features must be (n, f) and (m, f) with an (n, k) index, got {p.shape}, "
                f"{q.shape} and {index.shape}"
            )
        if index.size and (index.min() < 0 or index.max() >= len(q)):
            raise InputError(f"index must lie in [0, {len(q)}), the rows of the target's features")
        shape = index.shape
    elif q.ndim != 3 or q.shape[0] != p.shape[0]:
        raise InputError(f"features must be (n, f) and (n, k, f), got {p.shape} and {q.shape}")
    else:
        shape = q.shape[:2]
    if q.shape[-1] != p.shape[1]:
        raise InputError(f"source and neighbour features differ: {p.shape} and {q.shape}")
    x2 = np.empty(shape)  # (n, k): per-neighbour x_ij squared
    for lo in range(0, len(p), _ROWS):  # in blocks: no (n, k, f) temporary
        block = q[index[lo : lo + _ROWS]] if index is not None else q[lo : lo + _ROWS]
        diff = block - p[lo : lo + _ROWS, None, :]
        x2[lo : lo + _ROWS] = np.einsum("nkf,nkf->nk", diff, diff)
    if h <= 0:
        h = float(np.median(np.sqrt(x2))) if x2.size else 1.0
        h = max(h, 1e-3)
    phi = np.exp(-2.0 * x2 / h**2)
    if weights == "normalized":
        total = phi.sum(axis=1, keepdims=True)
        w = np.divide(
            phi, total, out=np.full_like(phi, 1.0 / max(phi.shape[1], 1)), where=total > 1e-300
        )
    elif weights == "printed":
        w = phi / phi.shape[1]
    else:
        raise InputError(f"weights must be 'normalized' or 'printed', got {weights!r}")
    return w, h


def interpolate(p: ArrayLike, q: ArrayLike, w: ArrayLike, t: float) -> NDArray[np.float64]:
    """Paper eq. 2: the interpolated value of every point at time ``t``.

    ::

        R_i(t) = P_i + t * sum_j w_ij (Q_ij - P_i),   j = 1..k

    (the paper writes ``w_ij = phi(x) / k``; see :func:`rbf_weights`).

    Parameters
    ----------
    p : (n, d) array_like
        The source values (position, normal or colour).
    q : (n, k, d) array_like
        The values of each point's k corresponding points ``Q_ij``.
    w : (n, k) array_like
        The weights (:func:`rbf_weights`).
    t : float
        Time; 0 gives ``p``.

    Returns
    -------
    (n, d) float64
        ``R_i(t)``; shapes are not checked (einsum raises on a mismatch).
    """
    p = np.asarray(p, dtype=np.float64)
    q = np.asarray(q, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    return p + t * np.einsum("nk,nkd->nd", w, q - p[:, None, :])


def interpolate_normals(p: ArrayLike, q: ArrayLike, w: ArrayLike, t: float) -> NDArray[np.float64]:
    """Eq. 2 on unit normals, renormalised; falls back to ``p`` where the blend vanishes.

    Parameters
    ----------
    p : (n, 3) array_like
        The source points' unit normals.
    q : (n, k, 3) array_like
        The corresponding points' unit normals.
    w : (n, k) array_like
        The weights (:func:`rbf_weights`).
    t : float
        Time.

    Returns
    -------
    (n, 3) float64
        Unit normals; ``p``'s row where the interpolated normal's length is <= 1e-9.
    """
    r = interpolate(p, q, w, t)
    norm = np.linalg.norm(r, axis=1, keepdims=True)
    return np.where(norm > 1e-9, r / np.maximum(norm, 1e-12), np.asarray(p, dtype=np.float64))
