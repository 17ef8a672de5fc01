"""Is the global face motion built on the same face? The head, and the test judged on it.

:func:`~facecloud.registration.head.head_of` finds the head of a head-and-shoulders scan.

:func:`acceptance` aligns the source's head onto the target (robust point-to-plane ICP,
:func:`~facecloud.registration.align`) and measures how the moved head lies on the
target: the share of its points within the final correspondence distance, the median
and 90th percentile of their distances to the nearest target point (target spacings),
and, on colour scans, the median colour difference to the nearest target point.
:func:`verdict` gives the reason to refuse the head's fit, or None: the criteria of
:func:`~facecloud.registration.result.unreliable` (the one decision ``morph``, ``match``,
``align`` and ``batch`` take; thresholds in ``[registration]``) on the head's fitness and
inlier RMSE. ``benchmarks/bench_acceptance.py`` measures with it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from facecloud.cloud import PointCloud
from facecloud.config import RegistrationConfig
from facecloud.registration.head import head_of
from facecloud.registration.result import RegistrationResult, seen_by
from facecloud.registration.starts import align
from facecloud.registration.target import PreparedTarget, prepare_target

__all__ = ["Acceptance", "acceptance", "head_of", "verdict"]


@dataclass(frozen=True, eq=False)
class Acceptance:
    """The head's rigid motion onto the target and how it lies there.

    Attributes
    ----------
    head : RegistrationResult
        :func:`~facecloud.registration.align` of the source's head onto the whole
        target; ``head.fitness`` is over the head's points.
    head_points : int
        Points of the source's head (:func:`head_of`).
    residual_median, residual_p90 : float
        Median and 90th percentile of the moved head points' distances to their
        nearest target point, in target spacings.
    colour_median : float
        Median over the moved head points within 2 target spacings of the target of the
        mean absolute RGB difference to the nearest target point, levels of 255; NaN
        without colour on both (or with a :class:`PreparedTarget`).
    problem : str or None
        :func:`verdict` of the above.
    overlap : float
        Share of the moved head points within 3 target spacings of a target point.
    overlap_residual : float
        Median distance of those points, target spacings (NaN: none).
    visible : float
        Share of the moved head points the target's sensor sees
        (:func:`~facecloud.registration.result.seen_by`; 1 without a camera or with a
        :class:`PreparedTarget`).
    visible_fitness : float
        Share of the seen points within ``min_correspondence_spacings`` (0: none seen).
    visible_median : float
        Median distance of the seen points, target spacings (NaN: none seen).
    """

    head: RegistrationResult
    head_points: int
    residual_median: float
    residual_p90: float
    colour_median: float
    problem: str | None
    overlap: float = float("nan")
    overlap_residual: float = float("nan")
    visible: float = float("nan")
    visible_fitness: float = float("nan")
    visible_median: float = float("nan")


def acceptance(
    source: PointCloud,
    target: PointCloud | PreparedTarget,
    config: RegistrationConfig | None = None,
    *,
    rng: np.random.Generator | int | None = None,
    guesses=(),
) -> Acceptance:
    """Align the source's head (:func:`head_of`) onto ``target`` and judge it (:func:`verdict`).

    The first start puts the source head's centroid on the target head's (on the whole
    target's with a :class:`PreparedTarget`).

    Parameters
    ----------
    source : PointCloud
        A prepared cloud (normals present), its own frame, any unit.
    target : PointCloud or PreparedTarget
        The prepared target, its own frame, the same unit.
    config : RegistrationConfig, optional
        The ICP's settings and thresholds.
    rng : numpy.random.Generator, seed or None
        Drives the sampling.
    guesses : (4, 4) arrays
        As for :func:`~facecloud.registration.align`.

    Returns
    -------
    Acceptance
        ``head.T_target_source`` is the head's motion, source frame to target frame.

    Raises
    ------
    InputError, DegenerateError
        What :func:`~facecloud.registration.align` raises.
    """
    cfg = config or RegistrationConfig()
    tgt = (
        target
        if isinstance(target, PreparedTarget)
        else prepare_target(target, denoise_k=cfg.denoise_k)
    )
    head_idx = head_of(source)
    head = source.select(head_idx)
    # the first start puts the source's head centroid on the target's head centroid
    to = target.xyz[head_of(target)] if isinstance(target, PointCloud) else tgt.xyz
    init = np.eye(4)
    init[:3, 3] = to.mean(axis=0) - head.xyz.mean(axis=0)
    res = align(head, tgt, cfg, init=init, rng=rng, guesses=guesses)
    T = res.T_target_source
    moved = head.xyz @ T[:3, :3].T + T[:3, 3]
    d, j = tgt.tree.query(moved, workers=-1)
    d = d / tgt.spacing
    med, p90 = (float(v) for v in np.quantile(d, [0.5, 0.9]))
    colour = float("nan")
    tcol = target.colors if isinstance(target, PointCloud) else None
    if head.colors is not None and tcol is not None:
        near = d <= 2.0
        if near.any():
            diff = np.abs(head.colors[near] - tcol[j[near]]).mean(axis=1) * 255.0
            colour = float(np.median(diff))
    problem = verdict(res, med, p90, colour, cfg)
    ov = d <= 3.0
    ov_res = float(np.median(d[ov])) if ov.any() else float("nan")
    vis = np.ones(len(moved), dtype=bool)
    if isinstance(target, PointCloud):
        vis = seen_by(
            target, moved, head.normals @ T[:3, :3].T if head.normals is not None else None
        )
    dv = d[vis]
    d_end = cfg.min_correspondence_spacings
    vfit = float(np.mean(dv <= d_end)) if len(dv) else 0.0
    vmed = float(np.median(dv)) if len(dv) else float("nan")
    return Acceptance(
        res,
        len(head_idx),
        med,
        p90,
        colour,
        problem,
        float(ov.mean()),
        ov_res,
        float(vis.mean()),
        vfit,
        vmed,
    )


def verdict(
    head: RegistrationResult,
    residual_median: float,
    residual_p90: float,
    colour_median: float,
    config: RegistrationConfig,
) -> str | None:
    """Why the head's motion is not to be built on (different faces, too little overlap),
    or None.

    Parameters
    ----------
    head : RegistrationResult
        The head's fit; its ``fitness`` and ``inlier_rmse`` (in ``spacing``) are judged.
    residual_median, residual_p90, colour_median : float
        As in :class:`Acceptance`; accepted but not judged.
    config : RegistrationConfig
        ``min_fitness`` and ``max_rmse_spacings``.

    Returns
    -------
    str or None
        The problems joined by ``"; "``, naming the values and the ``[registration]``
        settings; None when satisfactory.
    """
    problems = []
    if head.fitness < config.min_fitness:
        problems.append(
            f"head fitness {head.fitness:.2f} < [registration] min_fitness {config.min_fitness:g}"
        )
    rmse = head.inlier_rmse / max(head.spacing, 1e-300)
    if rmse > config.max_rmse_spacings:
        problems.append(
            f"head inlier RMSE {rmse:.2f} spacings > [registration] max_rmse_spacings "
            f"{config.max_rmse_spacings:g}"
        )
    return "; ".join(problems) or None
