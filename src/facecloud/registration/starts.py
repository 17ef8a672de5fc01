""":func:`align`: the first start, and further starts while the result is not satisfactory.

Without ``init`` the first start maps the source centroid onto the target
centroid (``initial = "identity"``: no move). A result is satisfactory when
its ``fitness >= min_fitness`` and ``inlier_rmse <= max_rmse_spacings``
target spacings. When it is not (the paper: "if the result is not
satisfactory, another iteration of Global face motion should be made"), the
candidate starts (the four principal-axes alignments; the first start turned
by +-``restart_angle_deg`` about two axes) are ranked by the truncated
residual of their coarse stage, and the best ``max_restarts`` refined, up to
the first satisfactory one.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from facecloud.cloud import PointCloud, as_rng
from facecloud.config import RegistrationConfig
from facecloud.errors import DegenerateError, InputError
from facecloud.registration.icp import RunFailed
from facecloud.registration.motion import orthonormalize, translation
from facecloud.registration.result import RegistrationResult
from facecloud.registration.stages import Stages, build_stages
from facecloud.registration.system import MIN_POINTS
from facecloud.registration.target import PreparedTarget, checked_xyz, prepare_target

__all__ = ["align", "candidates", "check_config"]


def align(
    source: PointCloud,
    target: PointCloud | PreparedTarget,
    config: RegistrationConfig | None = None,
    *,
    init: ArrayLike | None = None,
    rng: np.random.Generator | int | None = None,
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

    Raises
    ------
    InputError
        Empty clouds, non-finite coordinates, malformed ``init``.
    DegenerateError
        Fewer than 6 points, or geometry that leaves a motion free (plane,
        cylinder, sphere); the message names the free motion.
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
    return _from_starts(stages, first)


def _from_starts(stages: Stages, first: NDArray[np.float64]) -> RegistrationResult:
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
        for T0 in candidates(stages.src_xyz, stages.tgt.xyz, first, cfg.restart_angle_deg):
            try:
                runs.append(stages.quick(T0))
            except RunFailed as exc:
                failure = exc
        for run in sorted(runs, key=lambda r: r.score)[: cfg.max_restarts]:
            restarts += 1
            try:
                res = stages.refine(run.T, restarts)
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


def _satisfactory(res: RegistrationResult, cfg: RegistrationConfig) -> bool:
    return res.fitness >= cfg.min_fitness and res.inlier_rmse <= cfg.max_rmse_spacings * res.spacing


def _better(a: RegistrationResult, b: RegistrationResult, cfg: RegistrationConfig) -> bool:
    sa, sb = _satisfactory(a, cfg), _satisfactory(b, cfg)
    if sa != sb:
        return sa
    return a.fitness > b.fitness


def candidates(
    src: NDArray[np.float64], tgt: NDArray[np.float64], first: NDArray[np.float64], angle_deg: float
) -> list[NDArray[np.float64]]:
    """Alternative starts: principal axes (4 sign choices) and ``first`` turned about its centroid."""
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
    c = first[:3, :3] @ cs + first[:3, 3]
    for axis in np.eye(3)[:2]:
        for sign in (1, -1):
            dR = Rotation.from_rotvec(sign * np.radians(angle_deg) * axis).as_matrix()
            step = np.eye(4)
            step[:3, :3] = dR
            step[:3, 3] = c - dR @ c
            out.append(step @ first)
    return out


def _checked_init(init: ArrayLike | None) -> NDArray[np.float64] | None:
    if init is None:
        return None
    T_init = np.asarray(init, dtype=np.float64)
    if T_init.shape != (4, 4) or not np.all(np.isfinite(T_init)):
        raise InputError(f"init must be a finite 4x4 transform, got shape {T_init.shape}")
    return orthonormalize(T_init)


def check_config(cfg: RegistrationConfig) -> None:
    """Raise InputError for settings :func:`align` cannot run with."""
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
    if not cfg.rigid_wide_max_change_deg >= 0:
        raise InputError(
            "registration.rigid_wide_max_change_deg must be >= 0, got "
            f"{cfg.rigid_wide_max_change_deg}"
        )
