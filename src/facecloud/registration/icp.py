"""The ICP loop: correspondences -> robust weights -> eq. 1 step, coarse to fine; cycle detection.

One run iterates from a start pose with a correspondence distance shrinking
from ``d_start`` to ``d_end`` (``shrink`` per iteration after the first two)
and stops when a step falls below the tolerance at the final distance, or
when the poses cycle (stopped at the cycle's mean). A run that reaches its
iteration limit counts as converged when its last poses have settled at the
sensor's noise (:data:`SETTLE_ITERATIONS`, :data:`SETTLE_SPACINGS`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial.transform import Rotation

from facecloud.config import RegistrationConfig
from facecloud.errors import DegenerateError
from facecloud.registration.motion import orthonormalize
from facecloud.registration.sampling import Source
from facecloud.registration.system import (
    MIN_POINTS,
    point_to_plane_system,
    robust_scale,
    robust_weights,
    solve_system,
)
from facecloud.registration.target import PreparedTarget, workers
from facecloud.registration.weighting import rigid_weights

__all__ = ["SETTLE_ITERATIONS", "SETTLE_SPACINGS", "Run", "RunFailed", "run_icp"]

SETTLE_ITERATIONS = 8
"""the poses at the final distance over which a run at its iteration limit is judged settled"""
SETTLE_SPACINGS = 0.05
"""a run at its iteration limit whose last :data:`SETTLE_ITERATIONS` poses all lie within
this many target spacings of its last pose (arc length at the sample's RMS radius plus the
shift of the sample's centroid) has settled and counts as converged: its steps are the noise
of the pairs changing, not a motion still under way"""


class RunFailed(DegenerateError):
    """One start failed (no overlap, degenerate overlap); another start may work."""


@dataclass
class Run:
    """One ICP run's end: the pose ``T`` (target from source), and its last truncated residual ``score``.

    Attributes
    ----------
    T : (4, 4) float64
        ``T_target_source``, orthonormalised.
    iterations : int
        Iterations run.
    converged : bool
        A small step at the final distance, a cycle of poses, or poses settled at the
        iteration limit (:data:`SETTLE_SPACINGS`).
    score : float
        The last iteration's mean squared point-to-plane residual over the sample, each
        truncated at the correspondence distance squared (cloud unit squared).
    """

    T: NDArray[np.float64]
    iterations: int
    converged: bool
    score: float


def run_icp(
    src: Source,
    tgt: PreparedTarget,
    T: NDArray[np.float64],
    cfg: RegistrationConfig,
    distances: tuple[float, float],
    max_iter: int,
    *,
    rigid: bool,
    tolerance: float | None = None,
) -> Run:
    """Iterate correspondences -> robust weights -> Cholesky step from ``T``, the
    correspondence distance shrinking from ``distances[0]`` to ``distances[1]``.

    Stops when a step is below ``tolerance`` at the final distance, or when the poses
    cycle (at the cycle's mean).

    Parameters
    ----------
    src : Source
        The source sample, source frame.
    tgt : PreparedTarget
        The target, its own frame.
    T : (4, 4) float64
        The start ``T_target_source`` (not modified).
    cfg : RegistrationConfig
        ``kernel``, ``shrink``, ``max_normal_angle_deg``, ``degenerate_ratio``, the rigid
        weighting's settings and ``tolerance``.
    distances : (float, float)
        ``(d_start, d_end)``: the first and last correspondence distance (cloud unit).
    max_iter : int
        The iteration limit.
    rigid : bool
        Apply the rigid weighting (:func:`rigid_weights`).
    tolerance : float, optional
        Rotation step in radians, translation step in units of the sample's RMS radius;
        default ``cfg.tolerance``.

    Returns
    -------
    Run

    Raises
    ------
    RunFailed
        Fewer than ``MIN_POINTS`` pairs are left, or their geometry leaves a motion free.
    """
    d_start, d_end = distances
    tol = cfg.tolerance if tolerance is None else tolerance
    T = T.copy()
    s = tgt.spacing
    cos_max = np.cos(np.radians(cfg.max_normal_angle_deg))
    d_max = d_start
    converged = False
    score = np.inf
    it = 0
    history: list[NDArray[np.float64]] = []
    for it in range(1, max_iter + 1):
        X, q, nq, ok = _pairs(src, tgt, T, d_max, cos_max)
        r = np.einsum("ij,ij->i", X - q, nq)
        w = np.zeros(len(X))
        w[ok] = robust_weights(r[ok], cfg.kernel, robust_scale(r[ok], s))
        fallback = rigid_weights(src, r, ok, w, s, cfg) if rigid else None
        score = float(np.sum(np.minimum(np.where(ok, r * r, np.inf), d_max * d_max))) / len(X)
        c, x = _step(X, q, nq, ok, w, fallback, src.radius, cfg.degenerate_ratio)
        dR = Rotation.from_rotvec(x[:3]).as_matrix()
        step = np.eye(4)
        step[:3, :3] = dR
        step[:3, 3] = c - dR @ c + x[3:]
        T = step @ T
        # translation measured like the rotation: as arc length at the sample's RMS radius
        small = np.linalg.norm(x[:3]) < tol and np.linalg.norm(x[3:]) < tol * src.radius
        finest = d_max <= d_end * (1 + 1e-9)
        if finest and small:
            converged = True
            break
        if finest:
            # correspondences flipping back and forth: ICP can cycle between a few poses
            # around the optimum; stop there, at their mean
            history.append(T.copy())
            lag = _cycle_length(
                history, c, src.radius, np.linalg.norm(x[:3]) * src.radius + np.linalg.norm(x[3:])
            )
            if lag:
                T = _mean_pose(history[-lag:])
                converged = True
                break
        # coarse to fine: shrink every iteration after the first two; settled early = go to the finest
        d_max = d_end if small else max(d_end, d_max * cfg.shrink) if it > 2 else d_max
    if not converged and len(history) >= SETTLE_ITERATIONS:
        window = history[-SETTLE_ITERATIONS:]
        converged = _spread(window, c, src.radius) < SETTLE_SPACINGS * s
    return Run(orthonormalize(T), it, converged, score)


def _pairs(
    src: Source, tgt: PreparedTarget, T: NDArray[np.float64], d_max: float, cos_max: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """The moved sample ``X``, its target points ``q`` and normals ``nq`` (m, 3), and which pairs are kept.

    Pairs farther than ``d_max``, with normals apart by more than ``arccos(cos_max)``
    (sign ignored) or on the target's rim are dropped (zeros in ``q``, ``nq``).
    """
    R, t = T[:3, :3], T[:3, 3]
    X = src.xyz @ R.T + t
    # pair raw point with raw point (a cloud matched to itself pairs each point with
    # itself), then compare the denoised versions of the pair
    dist, j = tgt.tree.query(src.raw @ R.T + t, distance_upper_bound=d_max, workers=workers(len(X)))
    ok = np.isfinite(dist)
    jj = np.where(ok, j, 0)
    nq = np.zeros_like(X)
    nq[ok] = tgt.normals_at(jj[ok])
    ok &= np.abs(np.einsum("ij,ij->i", src.normals @ R.T, nq)) >= cos_max
    ok[ok] &= ~tgt.is_boundary(jj[ok])
    if ok.sum() < MIN_POINTS:
        raise RunFailed(
            f"only {int(ok.sum())} source points found a target point within {d_max:.3g} "
            "(do the clouds overlap? give init=)"
        )
    q = np.zeros_like(X)
    q[ok] = tgt.centres_at(jj[ok])
    return X, q, nq, ok


def _step(
    X: NDArray[np.float64],
    q: NDArray[np.float64],
    nq: NDArray[np.float64],
    ok: NDArray[np.bool_],
    w: NDArray[np.float64],
    fallback: NDArray[np.float64] | None,
    radius: float,
    min_ratio: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The weighted centroid ``c`` of the kept pairs and the twist ``x = (omega, t)`` about it (eq. 1).

    With weights ``w`` that leave a motion free, the step is solved with
    ``fallback`` instead (when given); RunFailed if that fails too.
    """
    try:
        try:
            return _weighted_step(X, q, nq, ok, w, radius, min_ratio)
        except DegenerateError:
            if fallback is None:
                raise
            # the wide kernel left too few points to pin every motion: this step without it
            return _weighted_step(X, q, nq, ok, fallback, radius, min_ratio)
    except DegenerateError as exc:  # the overlap, not the shape, is degenerate from this start
        raise RunFailed(str(exc)) from None


def _weighted_step(
    X: NDArray[np.float64],
    q: NDArray[np.float64],
    nq: NDArray[np.float64],
    ok: NDArray[np.bool_],
    w: NDArray[np.float64],
    radius: float,
    min_ratio: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    c = (X[ok] * w[ok, None]).sum(axis=0) / max(w[ok].sum(), 1e-300)
    C, b = point_to_plane_system(X[ok] - c, q[ok] - c, nq[ok], w[ok])
    return c, solve_system(C, b, radius, min_ratio)


def _cycle_length(
    history: list[NDArray[np.float64]], c: NDArray[np.float64], radius: float, step: float
) -> int:
    """A lag 2..4 at which the pose came back to within a fifth of the last step, else 0."""
    T = history[-1]
    for lag in (2, 3, 4):
        if (
            len(history) > lag
            and _moved(T @ np.linalg.inv(history[-1 - lag]), c, radius) < 0.2 * step
        ):
            return lag
    return 0


def _spread(history: list[NDArray[np.float64]], c: NDArray[np.float64], radius: float) -> float:
    """How far the poses ``history`` lie from the last one, at most (:func:`_moved`)."""
    return max(_moved(history[-1] @ np.linalg.inv(P), c, radius) for P in history[:-1])


def _moved(E: NDArray[np.float64], c: NDArray[np.float64], radius: float) -> float:
    """How far the motion ``E`` (4, 4) moves things: its arc length at ``radius`` plus the
    shift of the point ``c``."""
    R = E[:3, :3]
    # the angle from sin and cos (atan2: as accurate near 0 and pi as the rotation vector)
    sin = 0.5 * np.linalg.norm((R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]))
    turn = np.arctan2(sin, 0.5 * (np.trace(R) - 1.0)) * radius
    return float(turn + np.linalg.norm(R @ c + E[:3, 3] - c))


def _mean_pose(Ts: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(np.array([T[:3, :3] for T in Ts])).mean().as_matrix()
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    return out
