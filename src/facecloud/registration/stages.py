"""The two ICP stages from one start: a quick coarse stage, then the fine one (narrow, then gated wide).

The coarse stage (a quarter of the sample, at least 300 points; no rigid
weighting; distance from ``max(max_correspondence_spacings, half the
sample's radius)`` down to the fine stage's start) only has to land within
the fine stage's reach. The fine stage runs from ``max_correspondence_spacings``
down to ``min_correspondence_spacings`` target spacings; with the wide
kernel it is gated (:meth:`Stages.refine`).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud
from facecloud.config import RegistrationConfig
from facecloud.registration.icp import Run, run_icp
from facecloud.registration.motion import rotation_angle_deg
from facecloud.registration.result import RegistrationResult, finish
from facecloud.registration.sampling import Source, make_source
from facecloud.registration.system import check_shape
from facecloud.registration.target import PreparedTarget

__all__ = ["Stages", "build_stages"]

_NARROW_TOL = 30.0
"""with the wide kernel, the narrow pass stops at this many times ``config.tolerance``"""


@dataclass(frozen=True)
class Stages:
    """The source's fine and coarse samples against the target, with the stages' distances (cloud unit).

    Attributes
    ----------
    fine, coarse : Source
        The fine stage's sample and the coarse stage's subset of it (no wide patches).
    tgt : PreparedTarget
        The target.
    src_xyz : (n, 3) float64
        All source points (source frame), for the result's fitness.
    cfg : RegistrationConfig
        The settings.
    d_coarse, d_fine, d_end : float
        The coarse stage's first correspondence distance, the fine stage's first (the
        coarse stage's last) and the fine stage's last.
    """

    fine: Source
    coarse: Source  # no wide patches: the coarse stage has no rigid weighting
    tgt: PreparedTarget
    src_xyz: NDArray[np.float64]  # (n, 3) all source points, for the result's fitness
    cfg: RegistrationConfig
    d_coarse: float  # the coarse stage's first correspondence distance
    d_fine: float  # the fine stage's first (the coarse stage's last)
    d_end: float  # the fine stage's last

    def quick(self, T0: NDArray[np.float64]) -> Run:
        """The coarse stage from ``T0`` (4, 4), 12 iterations at most.

        Parameters
        ----------
        T0 : (4, 4) float64
            The start ``T_target_source``.

        Returns
        -------
        Run
            No rigid weighting, tolerance 1e-3, from ``d_coarse`` to ``d_fine``.

        Raises
        ------
        RunFailed
            As for :func:`~facecloud.registration.icp.run_icp`.
        """
        # only needs to land within the fine stage's reach: a loose tolerance
        return run_icp(
            self.coarse,
            self.tgt,
            T0,
            self.cfg,
            (self.d_coarse, self.d_fine),
            12,
            rigid=False,
            tolerance=1e-3,
        )

    def refine(self, T0: NDArray[np.float64], restarts: int) -> RegistrationResult:
        """The fine stage from ``T0``, measured over all source points; ``restarts`` goes into the result.

        With the wide kernel (``rigid_weighting`` and wide patches) the narrow pass runs
        first and the wide result is kept only if it turned by at most
        ``rigid_wide_max_change_deg`` from it.

        Parameters
        ----------
        T0 : (4, 4) float64
            The start ``T_target_source``.
        restarts : int
            Stored in the result.

        Returns
        -------
        RegistrationResult
            :func:`~facecloud.registration.result.finish` of the run.

        Raises
        ------
        RunFailed
            As for :func:`~facecloud.registration.icp.run_icp`.
        """
        cfg = self.cfg
        if self.fine.wide is None or not cfg.rigid_weighting:
            run = run_icp(
                self.fine,
                self.tgt,
                T0,
                cfg,
                (self.d_fine, self.d_end),
                cfg.max_iterations,
                rigid=cfg.rigid_weighting,
            )
        else:
            run = self._gated(T0)
        return finish(run, self.src_xyz, self.fine, self.tgt, cfg, restarts)

    def _gated(self, T0: NDArray[np.float64]) -> Run:
        """Narrow kernel, then wide from there; the wide result only if it turned by <= ``rigid_wide_max_change_deg``."""
        # the narrow kernel first (loosely converged: a reference and a start), then the wide
        # one from there; the wide result is kept only if it stayed close (a correction, not
        # another region taken for the rigid one)
        cfg, tgt, d_end = self.cfg, self.tgt, self.d_end
        narrow = dataclasses.replace(self.fine, wide=None)
        n_it = cfg.max_iterations
        run0 = run_icp(
            narrow,
            tgt,
            T0,
            cfg,
            (self.d_fine, d_end),
            n_it,
            rigid=True,
            tolerance=_NARROW_TOL * cfg.tolerance,
        )
        run = run_icp(self.fine, tgt, run0.T, cfg, (d_end, d_end), n_it, rigid=True)
        if rotation_angle_deg(run.T @ np.linalg.inv(run0.T)) > cfg.rigid_wide_max_change_deg:
            run = run_icp(narrow, tgt, run0.T, cfg, (d_end, d_end), n_it, rigid=True)
        return dataclasses.replace(run, iterations=run0.iterations + run.iterations)


def build_stages(
    source: PointCloud,
    src_xyz: NDArray[np.float64],
    tgt: PreparedTarget,
    cfg: RegistrationConfig,
    gen: np.random.Generator,
) -> Stages:
    """Sample ``source`` (points ``src_xyz``), check that both shapes pin all six motions, draw the coarse sample.

    Parameters
    ----------
    source : PointCloud
        The source cloud (its normals used when present).
    src_xyz : (n, 3) float64
        Its checked points, source frame.
    tgt : PreparedTarget
        The target; its ``denoise_k`` filters the source too.
    cfg : RegistrationConfig
        ``sample_points``, the correspondence distances, ``degenerate_ratio``, sampling.
    gen : numpy.random.Generator
        Draws both samples.

    Returns
    -------
    Stages
        The coarse sample ``min(m, max(300, sample_points // 4))`` points of the fine
        one; ``d_coarse = max(max_correspondence_spacings * spacing, fine radius / 2)``.

    Raises
    ------
    DegenerateError
        Too few source points, or a shape (source's sample, or a probe of up to 1000
        target points) that leaves a motion free, naming it.
    """
    s = tgt.spacing
    # the source gets the target's filter (a PreparedTarget keeps the one it was built with)
    fine = make_source(
        source, src_xyz, min(cfg.sample_points, len(src_xyz)), cfg, gen, tgt.denoise_k
    )
    # the shapes themselves must pin all six motions, whatever the start
    check_shape(fine.xyz, fine.normals, cfg.degenerate_ratio, "source")
    probe = np.unique(np.linspace(0, len(tgt) - 1, min(len(tgt), 1000)).astype(np.intp))
    check_shape(tgt.xyz[probe], tgt.normals_at(probe), cfg.degenerate_ratio, "target")
    coarse_m = min(len(fine.xyz), max(300, cfg.sample_points // 4))
    coarse_sel = (
        np.sort(gen.choice(len(fine.xyz), coarse_m, replace=False))
        if coarse_m < len(fine.xyz)
        else np.arange(len(fine.xyz))
    )
    return Stages(
        fine,
        fine.subset(coarse_sel),
        tgt,
        src_xyz,
        cfg,
        d_coarse=max(cfg.max_correspondence_spacings * s, 0.5 * fine.radius),
        d_fine=cfg.max_correspondence_spacings * s,
        d_end=cfg.min_correspondence_spacings * s,
    )
