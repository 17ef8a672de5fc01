"""Stage 4: global face motion, robust point-to-plane ICP (paper eq. 1, solved by Cholesky).

The head moves rigidly between two scans; the expression moves the skin on
top of it. :func:`align` estimates the rigid part ``T_target_source`` (maps
source points into the target frame) and :func:`interpolate_rigid` turns it
into the in-between frames. Settings: ``[registration]``
(:class:`~facecloud.config.RegistrationConfig`); distances are in multiples
of the target's median point spacing.

Equation (1), corrected
-----------------------
The paper prints

    epsilon = sum_i [ (R p_i + t - q_i) x n_i ]^2,   n_i the normal of p_i,

with a cross product. That is not the point-to-plane metric its references
(Rusinkiewicz & Levoy 2001, Chen & Medioni) use: the cross product measures
the *tangential* part of the offset, which is exactly the part a plane does
not constrain, and it takes the normal from the moving cloud. We implement the
standard metric: the offset projected on the **target** normal (a dot product)

    epsilon = sum_i w_i [ ((R p_i + t) - q_i) . n_i ]^2,   n_i the normal of q_i,

linearised for a small rotation ``R ~ I + [omega]_x`` into ``C x = b`` with
``x = (omega, t)``, ``C`` symmetric positive definite 6x6, solved by Cholesky
as the paper says. The one place this equation is assembled is
:func:`~facecloud.registration.system.normal_equations` (the ICP calls it
through :func:`point_to_plane_system`, the local-motion patches directly).

Robustness, in the order it acts
--------------------------------
1. Correspondence rejection: pairs farther than a distance that shrinks by
   ``shrink`` per iteration from ``max_correspondence_spacings`` to
   ``min_correspondence_spacings``, pairs whose normals differ by more than
   ``max_normal_angle_deg`` (sign ignored), and pairs on the target's rim.
2. The same low-pass filter on both clouds (``denoise_k``): pairs are found
   raw point to raw point but compared as the means of each point's
   ``denoise_k`` nearest neighbours; the mean's shrinkage on curved skin is
   the same on both scans, so it cancels.
3. Robust kernel (``kernel``, Tukey) on the point-to-plane residuals, scale
   from their MAD, re-estimated every iteration (IRLS).
4. Rigid-region weighting (``rigid_weighting``, fine stage only): a Tukey
   kernel on the residual averaged over each sample point's ``smoothing_k``
   sample neighbours, cut off at ``rigid_width`` robust standard deviations
   taken from the ``rigid_quantile`` quantile (it holds while up to ~75% of
   the face moves). Noise averages away, an expression's displacement does
   not: the estimate locks onto the skin that did not move.
5. Wide kernel (``rigid_wide_k``; 0 = off): the same over patches of about
   ``rigid_wide_k`` sample points, cut off at ``rigid_wide_width``, floored
   at ``rigid_wide_floor``; it sees skin next to a moving region that moves
   by less than the narrow average's noise. Gated: the fine stage first
   converges loosely with the narrow kernel alone, then continues with both;
   the wide result is kept only if it turned the narrow one by at most
   ``rigid_wide_max_change_deg``. A step the wide kernel leaves degenerate
   is solved without it.
6. Border weighting (``rigid_wide_border_floor``; 1 = off): each weight is
   also multiplied by the share of the narrow kernel's weight left in the
   point's wide patches (relative to its 90th percentile, floored): skin
   bordering a moved region is trusted less.

ICP that ping-pongs between a few poses is stopped at the mean of the cycle.
The source is sampled once (``sample_points``; ``sampling``: uniform or
normal-space); the target's kd-tree is built once and its normals, rim flags
and filtered points computed lazily; a :class:`PreparedTarget` can be reused.

Degenerate geometry: the 6x6 system of each surface against itself, rotation
scaled by the RMS radius, must have its smallest eigenvalue above
``degenerate_ratio`` times its largest; else :class:`DegenerateError` names
the free motion (e.g. "translation along (+0.00, +1.00, +0.00)").

Starts: the centroid start (or ``initial``, or ``init``), a coarse stage,
then the fine stage; while the result is not satisfactory (``min_fitness``,
``max_rmse_spacings``) up to ``max_restarts`` other starts
(:mod:`~facecloud.registration.starts`). Modules: ``system`` (eq. 1, solve,
kernels), ``target``, ``sampling``, ``weighting``, ``icp``, ``stages``,
``starts``, ``result``, ``motion``, ``head`` (the head's and the torso's motions,
:func:`~facecloud.registration.head.head_and_torso`), ``acceptance``.

Measurements and rejected alternatives behind these steps: docs/experiments/registration.md.
"""

from facecloud.registration.motion import interpolate_rigid, rotation_angle_deg
from facecloud.registration.result import RegistrationResult
from facecloud.registration.sampling import normal_space_sample
from facecloud.registration.starts import align
from facecloud.registration.system import (
    MIN_POINTS,
    normal_equations,
    point_to_plane_system,
    robust_weights,
    solve_system,
)
from facecloud.registration.target import PreparedTarget, prepare_target

__all__ = [
    "MIN_POINTS",
    "PreparedTarget",
    "RegistrationResult",
    "align",
    "interpolate_rigid",
    "normal_equations",
    "normal_space_sample",
    "point_to_plane_system",
    "prepare_target",
    "robust_weights",
    "rotation_angle_deg",
    "solve_system",
]
