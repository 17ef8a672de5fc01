""":func:`align`: the first start, and further starts while the result is not satisfactory.

Without ``init`` the first start maps the source centroid onto the target
centroid (``initial = "identity"``: no move). A result is satisfactory when
its ``fitness >= min_fitness`` and ``inlier_rmse <= max_rmse_spacings``
target spacings. When it is not (the paper: "if the result is not
satisfactory, another iteration of Global face motion should be made"), the
candidate starts (:func:`candidates`: the four principal-axes alignments; head
turns, the source's turn axis (:func:`turn_axis`, vertical in the cloud frame)
put on the target's and turned about it by +-``k * restart_angle_deg`` for
``k = 1 .. restart_turns``; the first start turned about the cloud frame's
horizontal axis by +-``restart_angle_deg``) each run the coarse stage, are
ranked by how much of the coarse sample then lies on the target
(:func:`overlap_score`, point to point), poses the first start or a better
candidate already reached are dropped, and the best ``max_restarts`` refined,
up to the first satisfactory one.

:func:`landmark_start` gives a start from landmark pairs (a robust Kabsch
fit): :func:`facecloud.global_motion.global_motion` passes it (through
:func:`facecloud.registration.head.head_and_torso`) as ``guesses`` when both
keyframes carry landmarks from colour (:mod:`facecloud.local.colour`), the
first start tried when the centroid start's result is not satisfactory.

Measurements: docs/experiments/motion-generalisation.md.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from facecloud.cloud import PointCloud, as_rng
from facecloud.config import RegistrationConfig
from facecloud.errors import DegenerateError, InputError
from facecloud.registration.icp import RunFailed
from facecloud.registration.motion import orthonormalize, rotation_angle_deg, translation
from facecloud.registration.result import RegistrationResult, unreliable
from facecloud.registration.stages import Stages, build_stages
from facecloud.registration.system import MIN_POINTS
from facecloud.registration.target import PreparedTarget, checked_xyz, prepare_target

__all__ = ["align", "candidates", "check_config", "landmark_start", "overlap_score", "turn_axis"]


def align(
    source: PointCloud,
    target: PointCloud | PreparedTarget,
    config: RegistrationConfig | None = None,
    *,
    init: ArrayLike | None = None,
    rng: np.random.Generator | int | None = None,
    guesses: Sequence[ArrayLike] = (),
) -> RegistrationResult:
    """Rigid motion ``T_target_source`` taking ``source`` onto ``target`` (robust point-to-plane ICP).

    Parameters
    ----------
    source : PointCloud
        The moving cloud, (n, 3) in any unit; its normals are used when present.
    target : PointCloud or PreparedTarget
        The fixed cloud; normals are estimated (Hoppe) when missing.
    config : RegistrationConfig
        Thresholds in multiples of the target's median spacing, kernel,
        sample size, restart criterion (see :mod:`facecloud.registration`).
    init : (4, 4) array, optional
        Initial guess of ``T_target_source``; replaces the centroid start.
    rng : Generator, seed or None
        Drives the source sampling.
    guesses : (4, 4) arrays
        Starts tried before the candidates when the first result is not
        satisfactory (e.g. :func:`landmark_start` of colour landmarks).

    Returns
    -------
    RegistrationResult
        The first start's result when satisfactory, else the best of those refined
        (a satisfactory one first, then the highest fitness); ``T_target_source`` maps
        the source's frame into the target's, ``restarts`` counts the refined restarts.

    Raises
    ------
    InputError
        Empty clouds, non-finite coordinates, malformed ``init`` or ``guesses``, settings
        :func:`check_config` refuses.
    DegenerateError
        Fewer than 6 points, or geometry that leaves a motion free (plane,
        cylinder, sphere); the message names the free motion. Also when no start led to
        an alignment.
    """
    cfg = config or RegistrationConfig()
    check_config(cfg)
    gen = as_rng(rng)
    src_xyz = checked_xyz(source, "source")
    tgt = (
        target
        if isinstance(target, PreparedTarget)
        else prepare_target(target, denoise_k=cfg.denoise_k)
    )
    if len(tgt) < MIN_POINTS:
        raise DegenerateError(
            f"target has {len(tgt)} points; a rigid motion needs at least {MIN_POINTS}"
        )
    T_init = _checked_init(init)
    stages = build_stages(source, src_xyz, tgt, cfg, gen)
    if T_init is not None:
        first = T_init
    elif cfg.initial == "identity":
        first = np.eye(4)
    else:
        first = translation(tgt.xyz.mean(axis=0) - src_xyz.mean(axis=0))
    extra = [_checked_init(g) for g in guesses]
    return _from_starts(stages, first, [g for g in extra if g is not None])


def _from_starts(
    stages: Stages, first: NDArray[np.float64], guesses: Sequence[NDArray[np.float64]] = ()
) -> RegistrationResult:
    """The result from ``first``, or the best of the candidate starts when it is not satisfactory."""
    cfg = stages.cfg
    result: RegistrationResult | None = None
    failure: RunFailed | None = None
    try:
        result = stages.refine(stages.quick(first).T, 0)
    except RunFailed as exc:
        failure = exc
    restarts = 0
    if (result is None or not _satisfactory(result, cfg)) and cfg.max_restarts > 0:
        # "if the result is not satisfactory, another iteration of Global face motion should be made"
        runs = []
        for T0 in guesses:  # ahead of every candidate
            try:
                runs.append((-np.inf, stages.quick(T0).T))
            except RunFailed as exc:
                failure = exc
        for T0 in candidates(
            stages.src_xyz, stages.tgt.xyz, first, cfg.restart_angle_deg, cfg.restart_turns
        ):
            try:
                run = stages.quick(T0)
            except RunFailed as exc:
                failure = exc
                continue
            runs.append((overlap_score(stages, run.T), run.T))
        seen = [] if result is None else [result.T_target_source]
        for T0 in _distinct(sorted(runs, key=lambda r: r[0]), seen, stages)[: cfg.max_restarts]:
            restarts += 1
            try:
                res = stages.refine(T0, restarts)
            except RunFailed as exc:
                failure = exc
                continue
            if result is None or _better(res, result, cfg):
                result = res
            if _satisfactory(result, cfg):
                break
    if result is None:
        assert failure is not None
        raise DegenerateError(f"no start led to an alignment: {failure}")
    return dataclasses.replace(result, restarts=restarts)


def overlap_score(stages: Stages, T: NDArray[np.float64]) -> float:
    """Mean squared distance (target spacings^2) from the moved coarse sample to its nearest
    target point, truncated at 3 spacings: low when much of the face lies on the target.

    Point to point on purpose: a pose that slides the face along the target's
    surface has small point-to-plane residuals but not small distances.

    Parameters
    ----------
    stages : Stages
        The coarse sample (source's frame) and the prepared target.
    T : (4, 4) float64
        A candidate ``T_target_source``.

    Returns
    -------
    float
        In [0, 9] (target spacings squared).
    """
    s = stages.tgt.spacing
    X = stages.coarse.raw @ T[:3, :3].T + T[:3, 3]
    d, _ = stages.tgt.tree.query(X, distance_upper_bound=3.0 * s)
    return float(np.mean(np.minimum(d / s, 3.0) ** 2))


def _distinct(
    runs: list[tuple[float, NDArray[np.float64]]],
    seen: list[NDArray[np.float64]],
    stages: Stages,
) -> list[NDArray[np.float64]]:
    """The poses of ``runs`` (best first) that none of ``seen`` or a better run already reached.

    Two poses are the same when they differ by less than 2 degrees and move the
    source centroid by less than 2 target spacings.
    """
    c = stages.src_xyz.mean(axis=0)
    tol = 2.0 * stages.tgt.spacing
    out: list[NDArray[np.float64]] = []
    for _, T in runs:
        if all(
            rotation_angle_deg(T @ np.linalg.inv(S)) >= 2.0
            or np.linalg.norm((T[:3, :3] - S[:3, :3]) @ c + T[:3, 3] - S[:3, 3]) >= tol
            for S in [*seen, *out]
        ):
            out.append(T)
    return out


def _satisfactory(res: RegistrationResult, cfg: RegistrationConfig) -> bool:
    return unreliable(res, cfg) is None


def _better(a: RegistrationResult, b: RegistrationResult, cfg: RegistrationConfig) -> bool:
    sa, sb = _satisfactory(a, cfg), _satisfactory(b, cfg)
    if sa != sb:
        return sa
    return a.fitness > b.fitness


def turn_starts(
    src: NDArray[np.float64], tgt: NDArray[np.float64], angle_deg: float, turns: int = 1
) -> list[NDArray[np.float64]]:
    """Head-turn starts (4, 4): the source's turn axis (:func:`turn_axis`) onto the target's,
    turned about it by ``+k * angle_deg`` then ``-k * angle_deg``, for ``k = 1 .. max(turns, 1)``.

    Parameters
    ----------
    src, tgt : (n, 3), (m, 3) float64
        The clouds' points, each in its own frame (cloud frame, y vertical).
    angle_deg : float
        The turn step, degrees.
    turns : int
        Turn steps each way (at least 1 is used).

    Returns
    -------
    list of (4, 4) float64
        ``2 max(turns, 1)`` rigid starts ``T_target_source``.
    """
    y_axis = np.eye(3)[1]
    ps, pt = turn_axis(src), turn_axis(tgt)
    out = []
    for k in range(1, max(turns, 1) + 1):
        for sign in (1, -1):
            T = np.eye(4)
            T[:3, :3] = Rotation.from_rotvec(sign * np.radians(k * angle_deg) * y_axis).as_matrix()
            T[:3, 3] = pt - T[:3, :3] @ ps
            out.append(T)
    return out


def candidates(
    src: NDArray[np.float64],
    tgt: NDArray[np.float64],
    first: NDArray[np.float64],
    angle_deg: float,
    turns: int = 1,
) -> list[NDArray[np.float64]]:
    """Alternative starts (4, 4): principal axes (4 sign choices), head turns, then ``first`` nodded.

    The head turns: the source's turn axis (:func:`turn_axis`) onto the
    target's, turned about it by ``+-k * angle_deg`` for ``k = 1 .. turns``
    (a head turns about a vertical axis behind the face, not about the
    centroid of what the sensor sees of it). The nods: ``first`` turned about
    the cloud frame's x axis through the moved source centroid by
    ``+-angle_deg``.

    Parameters
    ----------
    src, tgt : (n, 3), (m, 3) float64
        The clouds' points, each in its own frame (cloud frame, y vertical).
    first : (4, 4) float64
        The first start ``T_target_source``.
    angle_deg : float
        The turn and nod step, degrees.
    turns : int
        Turn steps each way (at least 1 is used).

    Returns
    -------
    list of (4, 4) float64
        ``4 + 2 max(turns, 1) + 2`` rigid starts ``T_target_source``, in that order.
    """
    cs, ct = src.mean(axis=0), tgt.mean(axis=0)
    Vs = np.linalg.eigh(np.cov((src - cs).T))[1]
    Vt = np.linalg.eigh(np.cov((tgt - ct).T))[1]
    out = []
    for sx, sy in ((1, 1), (1, -1), (-1, 1), (-1, -1)):
        D = np.diag([sx, sy, sx * sy * np.linalg.det(Vs) * np.linalg.det(Vt)])
        R = Vt @ D @ Vs.T
        T = np.eye(4)
        T[:3, :3] = R
        T[:3, 3] = ct - R @ cs
        out.append(T)
    out += turn_starts(src, tgt, angle_deg, turns)
    x_axis = np.eye(3)[0]
    c = first[:3, :3] @ cs + first[:3, 3]
    for sign in (1, -1):
        dR = Rotation.from_rotvec(sign * np.radians(angle_deg) * x_axis).as_matrix()
        step = np.eye(4)
        step[:3, :3] = dR
        step[:3, 3] = c - dR @ c
        out.append(step @ first)
    return out


def turn_axis(points: NDArray[np.float64]) -> NDArray[np.float64]:
    """A point (3,) on the vertical (y) axis the cloud's surface curves around: a head's turn axis.

    The axis is the centre of the circle fitted (least squares, algebraic) to the points'
    x-z projection: a face's horizontal sections are arcs about the head.

    Parameters
    ----------
    points : (n, 3) float64
        The cloud's points, y vertical (cloud frame).

    Returns
    -------
    (3,) float64
        The circle's centre in x and z, the points' mean y; the centroid when the points
        do not curve about a vertical axis (the circle's radius beyond 10 times their RMS
        spread in x-z, or no circle: a line in x-z).
    """
    c = points.mean(axis=0)
    x, z = points[:, 0] - c[0], points[:, 2] - c[2]
    A = np.column_stack([x, z, np.ones_like(x)])
    (a, b, f), _, rank, _ = np.linalg.lstsq(A, -(x * x + z * z), rcond=None)
    r2 = (a * a + b * b) / 4.0 - f
    spread2 = float(np.mean(x * x + z * z))
    if rank < 3 or not np.isfinite(r2) or r2 <= 0 or r2 > 100.0 * spread2:
        return c
    return np.array([c[0] - a / 2.0, c[1], c[2] - b / 2.0])


def landmark_start(
    source_points: ArrayLike, target_points: ArrayLike, keep: float = 0.75
) -> NDArray[np.float64] | None:
    """``T_target_source`` (4, 4) from landmark pairs, robust to a few wrong ones; None if ill-posed.

    A rigid Kabsch fit (no scale), refitted twice on the ``keep`` share of pairs with the
    smallest residuals.

    Parameters
    ----------
    source_points, target_points : (a, 3) array_like
        The same landmarks on both clouds, each in its own frame; pairs with a
        non-finite coordinate are dropped.
    keep : float
        The share of pairs (smallest residuals) each refit uses.

    Returns
    -------
    (4, 4) float64 or None
        The rigid motion source's frame -> target's; None for fewer than 4 finite pairs
        or source points (nearly) on a line.
    """
    P = np.asarray(source_points, dtype=np.float64).reshape(-1, 3)
    Q = np.asarray(target_points, dtype=np.float64).reshape(-1, 3)
    ok = np.all(np.isfinite(P), axis=1) & np.all(np.isfinite(Q), axis=1)
    P, Q = P[ok], Q[ok]
    if len(P) < 4:
        return None
    spread = np.linalg.svd(P - P.mean(axis=0), compute_uv=False)
    if spread[1] < 1e-3 * spread[0]:
        return None
    use = np.ones(len(P), dtype=bool)
    T = np.eye(4)
    for _ in range(3):
        T = _kabsch(P[use], Q[use])
        r = np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1)
        use = r <= np.quantile(r, keep)
        if use.sum() < 4:
            break
    return T


def _kabsch(P: NDArray[np.float64], Q: NDArray[np.float64]) -> NDArray[np.float64]:
    """The rigid motion (4, 4) taking ``P`` onto ``Q`` (a, 3) in least squares."""
    cp, cq = P.mean(axis=0), Q.mean(axis=0)
    U, _, Vt = np.linalg.svd((P - cp).T @ (Q - cq))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
    T = np.eye(4)
    T[:3, :3] = Vt.T @ D @ U.T
    T[:3, 3] = cq - T[:3, :3] @ cp
    return T


def _checked_init(init: ArrayLike | None) -> NDArray[np.float64] | None:
    if init is None:
        return None
    T_init = np.asarray(init, dtype=np.float64)
    if T_init.shape != (4, 4) or not np.all(np.isfinite(T_init)):
        raise InputError(f"init must be a finite 4x4 transform, got shape {T_init.shape}")
    return orthonormalize(T_init)


def check_config(cfg: RegistrationConfig) -> None:
    """Refuse settings :func:`align` cannot run with.

    Parameters
    ----------
    cfg : RegistrationConfig
        The settings to check.

    Raises
    ------
    InputError
        Correspondence distances not ``0 < min <= max``, ``sample_points`` below
        ``MIN_POINTS`` or ``max_iterations < 1``, ``shrink`` outside (0, 1],
        ``rigid_wide_floor`` or ``rigid_wide_border_floor`` outside [0, 1],
        ``restart_turns < 1``, or ``rigid_wide_max_change_deg`` negative (or NaN); the
        message names the setting.
    """
    if not (0 < cfg.min_correspondence_spacings <= cfg.max_correspondence_spacings):
        raise InputError(
            "registration: need 0 < min_correspondence_spacings <= max_correspondence_spacings"
        )
    if cfg.sample_points < MIN_POINTS or cfg.max_iterations < 1:
        raise InputError(
            f"registration: sample_points must be >= {MIN_POINTS} and max_iterations >= 1"
        )
    if not 0 < cfg.shrink <= 1:
        raise InputError("registration.shrink must be in (0, 1]")
    if not 0 <= cfg.rigid_wide_floor <= 1:
        raise InputError(
            f"registration.rigid_wide_floor must be in [0, 1], got {cfg.rigid_wide_floor}"
        )
    if not 0 <= cfg.rigid_wide_border_floor <= 1:
        raise InputError(
            "registration.rigid_wide_border_floor must be in [0, 1], got "
            f"{cfg.rigid_wide_border_floor}"
        )
    if cfg.restart_turns < 1:
        raise InputError(f"registration.restart_turns must be >= 1, got {cfg.restart_turns}")
    if not cfg.rigid_wide_max_change_deg >= 0:
        raise InputError(
            "registration.rigid_wide_max_change_deg must be >= 0, got "
            f"{cfg.rigid_wide_max_change_deg}"
        )
