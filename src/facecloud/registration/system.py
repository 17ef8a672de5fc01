"""Paper eq. 1: the linearised point-to-plane system, its Cholesky solve, the robust kernels.

Every caller of eq. 1 assembles it with :func:`normal_equations` (the ICP
through :func:`point_to_plane_system`; the local-motion patches of
:func:`facecloud.local.patch.patch_field` with per-node systems) and weighs
its rows with :func:`robust_weights`. The equation as printed and as
implemented is in the package docstring (:mod:`facecloud.registration`).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse import csr_matrix
from scipy.special import ndtri

from facecloud.errors import DegenerateError, InputError

__all__ = [
    "KERNEL_C",
    "MIN_POINTS",
    "TUKEY_C",
    "check_shape",
    "linear_quantile",
    "mad_scale",
    "normal_equations",
    "point_to_plane_system",
    "robust_scale",
    "robust_weights",
    "solve_system",
]

MIN_POINTS = 6
"""fewer points than unknowns cannot determine a rigid motion"""


# -- eq. (1) ---------------------------------------------------------------------------


def normal_equations(
    offsets: ArrayLike,
    directions: ArrayLike,
    residuals: ArrayLike,
    weights: ArrayLike,
    groups: ArrayLike | None = None,
    n_groups: int = 0,
    centres: ArrayLike | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    r"""Normal equations ``C x = b`` of weighted rows linear in a small twist (paper eq. 1).

    Row ``i`` says that the motion ``x = (\omega, t)`` (rotation vector,
    translation; ``R ~ I + [\omega]_\times`` about the origin of ``offsets``)
    changes residual ``r_i`` by ``a_i . x`` with ``a_i = [p_i \times d_i ; d_i]``:
    ``p_i`` the point relative to the centre of rotation, ``d_i`` the
    direction its residual measures along (a target normal: point to plane;
    an intensity gradient: photometric; a unit axis: point to point). The
    energy ``sum_i w_i (r_i + a_i . x)^2`` is least at

    .. math::

        C = \sum_i w_i a_i a_i^T, \qquad b = -\sum_i w_i a_i r_i .

    Parameters
    ----------
    offsets, directions : (m, 3) float
    residuals : (m,) float
    weights : (m,) float, or (m, k) with (m, k) ``groups``
    groups : (m,) or (m, k) int in ``[0, n_groups)``, or None
        None: one system over all rows. Else one system per group, each
        summing its own rows; with (m, k) row ``i`` serves the ``k`` groups
        ``groups[i]``, with weight ``weights[i, j]`` in group ``groups[i, j]``.
    n_groups : int
        Number of groups (systems) when ``groups`` is given.
    centres : (n_groups, 3) float or None
        Only with ``groups``: each group's twist is about its own centre ``c_g``
        (``p_i = offsets_i - c_g``), ``offsets`` sharing one origin. The rows'
        products are formed once and moved to each centre,
        ``a = [[I, -[c_g]_\times], [0, I]] a_0``.

    Returns
    -------
    C : (6, 6) float64, or (n_groups, 6, 6) with ``groups``; symmetric positive semi-definite
    b : (6,) float64, or (n_groups, 6) with ``groups``

    Raises
    ------
    InputError
        ``centres`` without ``groups``.
    """
    p = np.asarray(offsets, dtype=np.float64)
    d = np.asarray(directions, dtype=np.float64)
    r = np.asarray(residuals, dtype=np.float64)
    w = np.asarray(weights, dtype=np.float64)
    c = None
    if centres is not None:
        if groups is None:
            raise InputError("normal_equations: centres need groups (one centre per group)")
        c = np.asarray(centres, dtype=np.float64)
        origin = c.mean(axis=0)  # small offsets keep the products well conditioned
        p, c = p - origin, c - origin
    a = np.concatenate([np.cross(p, d), d], axis=1)  # (m, 6)
    if groups is None:
        aw = a * w[:, None]
        return aw.T @ a, -(aw.T @ r)
    g = np.asarray(groups, dtype=np.intp).reshape(len(a), -1)
    k = g.shape[1]
    rows_of = np.repeat(np.arange(len(a)), k)
    S = csr_matrix((w.reshape(-1), (g.reshape(-1), rows_of)), shape=(n_groups, len(a)))
    i, j = _UPPER
    rows = np.empty((len(a), len(i)))  # the 21 distinct entries of each row's a a^T
    for col in range(len(i)):  # column by column: 3x faster than a[:, i] * a[:, j]
        np.multiply(a[:, i[col]], a[:, j[col]], out=rows[:, col])
    upper = S @ rows
    C = np.empty((n_groups, 6, 6))
    C[:, i, j] = upper
    C[:, j, i] = upper
    b = -(S @ (a * r[:, None]))
    if c is None:
        return C, b
    L = np.tile(np.eye(6), (n_groups, 1, 1))  # a = L a_0: the cross term -[c]_x d
    L[:, 0, 4], L[:, 0, 5] = c[:, 2], -c[:, 1]
    L[:, 1, 3], L[:, 1, 5] = -c[:, 2], c[:, 0]
    L[:, 2, 3], L[:, 2, 4] = c[:, 1], -c[:, 0]
    return L @ C @ L.transpose(0, 2, 1), np.einsum("gij,gj->gi", L, b)


_UPPER = np.triu_indices(6)


def point_to_plane_system(
    src: ArrayLike, dst: ArrayLike, normals: ArrayLike, weights: ArrayLike | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    r"""The linearised point-to-plane normal equations ``C x = b`` (paper eq. 1, corrected).

    Energy, for source points ``p_i`` (already moved by the current estimate),
    their target points ``q_i`` with target normals ``n_i``, weights ``w_i``:

    .. math::

        E(R, t) = \sum_i w_i \, [((R p_i + t) - q_i) \cdot n_i]^2

    With ``R ~ I + [\omega]_\times`` the residual is
    ``r_i + a_i . x`` where ``r_i = (p_i - q_i) . n_i``,
    ``a_i = [p_i \times n_i ; n_i]`` and ``x = (\omega, t)``, so

    .. math::

        C = \sum_i w_i a_i a_i^T, \qquad b = -\sum_i w_i a_i r_i .

    (:func:`normal_equations` with ``d_i = n_i``.)

    Parameters
    ----------
    src, dst : (m, 3) float
        Corresponding points; express them relative to a nearby centre
        (e.g. the centroid) for a well-conditioned ``C``: the rotation is
        about the origin of these coordinates.
    normals : (m, 3) float
        Unit normals at ``dst``.
    weights : (m,) float or None
        Non-negative weights (None = all 1).

    Returns
    -------
    C : (6, 6) float64, symmetric positive semi-definite
    b : (6,) float64
    """
    p = np.asarray(src, dtype=np.float64)
    q = np.asarray(dst, dtype=np.float64)
    n = np.asarray(normals, dtype=np.float64)
    w = np.ones(len(p)) if weights is None else np.asarray(weights, dtype=np.float64)
    r = np.einsum("ij,ij->i", p - q, n)
    return normal_equations(p, n, r, w)


def solve_system(
    C: NDArray[np.float64], b: NDArray[np.float64], radius: float, min_ratio: float
) -> NDArray[np.float64]:
    """Solve ``C x = b`` by Cholesky after checking that all six motions are constrained.

    Rotation and translation are made comparable by measuring rotation as the
    arc length it moves a point at distance ``radius`` (the cloud's RMS
    radius). If the smallest eigenvalue of that normalised ``C`` is below
    ``min_ratio`` times the largest, the geometry leaves a motion free (a
    plane: in-plane slide and spin; a cylinder: slide along and turn about
    its axis) and :class:`DegenerateError` names it.

    Parameters
    ----------
    C : (6, 6) float64
        Symmetric positive semi-definite (:func:`normal_equations`).
    b : (6,) float64
        The right-hand side.
    radius : float
        The cloud's RMS radius (cloud unit), > 0.
    min_ratio : float
        The smallest eigenvalue ratio accepted.

    Returns
    -------
    (6,) float64
        The twist ``x = (omega, t)``: rotation vector (radians), translation (cloud unit).

    Raises
    ------
    DegenerateError
        A motion is free (or ``C`` is zero); the message names each free direction and
        the eigenvalue ratio.
    """
    d = np.array([1.0 / radius] * 3 + [1.0] * 3)
    Cn = C * d[:, None] * d[None, :]
    evals, evecs = np.linalg.eigh(Cn)
    top = evals[-1]
    if not (top > 0) or evals[0] < min_ratio * top:
        free = [evecs[:, i] for i in range(6) if not (top > 0) or evals[i] < min_ratio * top]
        raise DegenerateError(
            "the geometry does not constrain the rigid motion: free "
            + "; ".join(_describe_direction(v) for v in free)
            + f" (eigenvalue ratio {max(evals[0], 0.0) / top if top > 0 else 0.0:.1e} < {min_ratio:.0e}; "
            "a plane, sphere or cylinder cannot be aligned uniquely)"
        )
    return cho_solve(cho_factor(C), b)


def _describe_direction(v: NDArray[np.float64]) -> str:
    rot, tra = v[:3], v[3:]
    kind, u = (
        ("rotation about axis", rot)
        if np.linalg.norm(rot) >= np.linalg.norm(tra)
        else ("translation along", tra)
    )
    u = u / np.linalg.norm(u)
    u = np.round(u * np.sign(u[np.argmax(np.abs(u))]), 2) + 0.0  # canonical sign, no "-0.00"
    return f"{kind} ({u[0]:+.2f}, {u[1]:+.2f}, {u[2]:+.2f})"


def check_shape(
    xyz: NDArray[np.float64], normals: NDArray[np.float64], min_ratio: float, name: str
) -> None:
    """Raise DegenerateError if the surface itself leaves a rigid motion free (plane, cylinder, ...).

    The system of the surface against itself, about its centroid, must pass
    :func:`solve_system`'s check.

    Parameters
    ----------
    xyz : (m, 3) float64
        The surface's points.
    normals : (m, 3) float64
        Their unit normals.
    min_ratio : float
        As for :func:`solve_system`.
    name : str
        Names the surface in the message (``"source"``).

    Raises
    ------
    DegenerateError
        ``"<name> shape cannot be aligned uniquely: ..."`` with the free motions.
    """
    c = xyz.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((xyz - c) ** 2, axis=1))))
    C, _ = point_to_plane_system(xyz - c, xyz - c, normals)
    try:
        solve_system(C, np.zeros(6), radius, min_ratio)
    except DegenerateError as exc:
        raise DegenerateError(f"{name} shape cannot be aligned uniquely: {exc}") from None


# -- robust kernels ---------------------------------------------------------------------

KERNEL_C = {"tukey": 4.685}
"""tuning constant (95% efficiency), in standard deviations of the residuals"""
TUKEY_C = KERNEL_C["tukey"]
"""Tukey's biweight cuts off at this many standard deviations"""


def robust_weights(
    residuals: ArrayLike, kernel: str, scale: float | None = None
) -> NDArray[np.float64]:
    """IRLS weights in [0, 1] of a robust kernel applied to ``residuals`` (m,).

    Parameters
    ----------
    residuals : (m,) array_like
        Signed residuals (their absolute values count).
    kernel : str
        ``"tukey"``: Tukey's biweight, cut off at ``KERNEL_C["tukey"] * scale`` (4.685);
        ``"none"``: all 1.
    scale : float, optional
        The residuals' standard deviation; by default :func:`mad_scale` (MAD about
        zero: residuals of a good fit centre on zero).

    Returns
    -------
    (m,) float64
        In [0, 1]; all 1 for ``"none"``, no residuals, or a cut-off that is not > 0.

    Raises
    ------
    InputError
        An unknown ``kernel`` (with residuals to weigh).
    """
    r = np.abs(np.asarray(residuals, dtype=np.float64))
    if kernel == "none" or len(r) == 0:
        return np.ones(len(r))
    if kernel not in KERNEL_C:
        raise InputError(
            f"registration.kernel must be one of {[*KERNEL_C, 'none']}, got {kernel!r}"
        )
    if scale is None:
        scale = mad_scale(r)
    c = KERNEL_C[kernel] * scale
    if not c > 0:
        return np.ones(len(r))
    u = r / c
    return np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)


def mad_scale(residuals: NDArray[np.float64]) -> float:
    """Robust standard deviation ``1.4826 * median(|r|)`` (MAD about zero) of ``residuals`` (m,).

    Parameters
    ----------
    residuals : (m,) float64
        Signed residuals.

    Returns
    -------
    float
        In the residuals' unit; NaN for no residuals.
    """
    return 1.4826 * float(np.median(np.abs(residuals)))


def robust_scale(r: NDArray[np.float64], spacing: float, quantile: float = 0.5) -> float:
    """Robust standard deviation from a quantile of |r| (0.5: the MAD about zero).

    A lower quantile tolerates more moving points: with 0.25 the estimate
    stands while up to 75% of the face moves. Floored at ``1e-3 * spacing``
    so that a perfect fit does not weight by round-off.

    Parameters
    ----------
    r : (m,) float64
        Residuals (cloud unit), at least one.
    spacing : float
        The target's median spacing.
    quantile : float
        In (0, 1).

    Returns
    -------
    float
        The quantile of ``|r|`` over that of ``|N(0, 1)|``, at least ``1e-3 * spacing``.
    """
    z = float(ndtri(0.5 + 0.5 * quantile))  # quantile of |N(0, 1)|
    return max(linear_quantile(np.abs(r), quantile) / z, 1e-3 * spacing)


def linear_quantile(x: NDArray[np.float64], q: float) -> float:
    """``np.quantile(x, q)`` (its default, linear method) to the last bit, for finite ``x``
    of at least one value: two order statistics by one partition, without the general
    function's dispatch (an ICP iteration asks for two or three).

    Parameters
    ----------
    x : (m,) float64
        Finite values, m >= 1.
    q : float
        In [0, 1].

    Returns
    -------
    float
    """
    v = q * (len(x) - 1)
    lo = int(np.floor(v))
    hi = min(lo + 1, len(x) - 1)
    part = np.partition(x, (lo, hi))
    a, b = part[lo], part[hi]
    g = v - lo
    d = b - a
    return float(b - d * (1.0 - g) if g >= 0.5 else a + d * g)  # numpy's lerp
