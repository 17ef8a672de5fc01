"""Stage 4: global face motion, robust point-to-plane ICP (paper eq. 1, solved by Cholesky).

The head moves rigidly between two scans; the expression moves the skin on
top of it. :func:`align` estimates the rigid part ``T_target_source`` (maps
source points into the target frame) and :func:`interpolate_rigid` turns it
into the in-between frames.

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
as the paper says. The one place this equation lives is
:func:`point_to_plane_system`.

What makes it robust to faces
-----------------------------
An expression moves part of the skin; an unweighted ICP spreads that motion
into the rigid estimate (Open3D: 0.2-0.7 degrees, 0.3-0.7 mm on our smile and
jaw-open pairs, see BENCHMARK.md). In the order they act:

1. **Correspondence rejection**: a distance threshold in multiples of the
   target's median spacing, shrinking coarse to fine (``0.7x`` per iteration
   down to ``min_correspondence_spacings``); normal compatibility (angle
   between the moved source normal and the target normal, sign ignored); and
   target rim points (the scan's border and holes, where the nearest point is
   not the true match) are dropped.
2. **The same low-pass filter on both clouds** (``denoise_k``): pairs are
   found raw point to raw point, but compared as the means of each point's
   ``denoise_k`` nearest neighbours. Noise drops by ~sqrt(k); the mean's
   shrinkage toward the inside of curved skin is the same on both scans, so
   it cancels. Measured: the expression bias halves (smile 0.054 -> 0.026 deg).
3. **Robust kernel** (Tukey by default) on the point-to-plane residuals, the
   scale from their median absolute value (MAD), re-estimated every
   iteration (iteratively reweighted least squares).
4. **Rigid-region weighting** (fine stage): a second Tukey kernel on the
   residual *averaged over each sample point's* ``smoothing_k`` *sample
   neighbours*, cut off at ``rigid_width`` robust standard deviations whose
   scale comes from the ``rigid_quantile`` (0.25) quantile, so it holds while
   up to ~75% of the face moves. Scanner noise averages away, an expression's
   displacement field (smooth over the skin) does not: the estimate locks onto
   the parts of the face that did not move (forehead, nose bridge, temples).
   Measured on synthetic smile pairs (BENCHMARK.md): 0.18 deg without 3 and
   4, 0.03 with.
5. **A second, wide rigid kernel** (``rigid_wide_k=256``): the same
   averaged residual over patches of ~256 sample points (16x the area of
   ``smoothing_k``'s, ~30 mm in radius on a face), cut off at
   ``rigid_wide_width`` (4) of its own robust standard deviations, its
   weight floored at ``rigid_wide_floor`` (0.2; 0.1 before item 6) and
   multiplied in. When
   most of the face moves (ICT jawOpen), the skin next to the moving part
   (eyes, cheeks, nose) moves by 0.02-0.3 mm, below the noise of a
   16-neighbour average: those that move 0.3-1 mm still carry 4-8% of the
   weight at the true pose (10-14% at the converged one) and most of the
   pull (a roll of ~0.1 deg: the still forehead constrains roll weakly,
   and iterating the weights compounds the pull up to ~3.5x). The wide
   average sees them. The floor keeps a region's
   points from losing all their weight (without it roll ran free on
   synthetic laugh). To keep the search cheap, patches are centred on every
   8th sample point (each the 128 nearest of every second sample point)
   and a point's wide average is the mean of its 8 nearest patches' means.
   **Gated**: the fine stage first converges (loosely) with the narrow
   kernel alone, then continues with both; the wide result is kept only
   if it turned the narrow one by at most ``rigid_wide_max_change_deg``
   (0.3 deg), else the narrow result is finished and returned. On pairs
   with a known motion the wide kernel's correction never exceeded 0.28
   deg (300 pairs: ten pair types, 15 head motions, noise 0.15 and 0.2
   mm); on the real scans it turned by more than 0.3 deg in 8 of 20
   refinements (up to 1.3 deg, 6.7 on a pair no method can align), which
   without the gate made the two directions of a real pair agree less
   (BENCHMARK.md, "Third round"). When the wide kernel
   leaves too few points to pin every motion, that step is solved without
   it. Measured over 15 head motions (noise 0.15 mm, seeds 1000-1014),
   rotation error mean / max in degrees, narrow only -> with the gated wide
   kernel: ICT jawOpen 0.126 / 0.215 -> 0.041 / 0.105, synthetic laugh
   0.048 / 0.065 -> 0.033 / 0.054; fresh seeds in BENCHMARK.md.
   Tried and dropped (no gain): a lower ``rigid_quantile`` (0.1, 0.15), a
   narrower ``rigid_width`` (helps laugh, hurts jawOpen), a noise scale
   from split-half neighbourhood differences, more sample points (the bias
   is not noise), rejecting the source's rim points, a wider
   ``smoothing_k`` alone, a fixed prior on the upper face (height above
   the nose tip: halves jawOpen but doubles the error on smile pairs,
   whose nose and cheeks pin the roll), wide averages by 4-64 diffusion
   steps over the 16-neighbour graph (weaker on jawOpen), 128-sample
   patches (half of jawOpen's gain), gating on the first step or on the
   weight the wide kernel removes (they do not separate real scans from
   the known-motion pairs).
6. **Border weighting** (with the wide kernel; ``rigid_wide_border_floor``
   0.3): each point's weight is also multiplied by the share of the
   narrow kernel's weight left in its wide patches (the same patch means),
   relative to its 90th percentile over the sample, floored at 0.3. Amid
   still skin the share is ~1; next to skin that moved (the narrow kernel
   zeroed the jaw) it is low, so the skin bordering a moving region, which
   moves by less than any kernel can see, is trusted less. It takes over
   part of the wide kernel's job, so the wide floor rose from 0.1 to 0.2
   (less variance). Measured on seeds 1000-1009 (tuning), rotation mean /
   max deg, before -> after: ICT jawOpen at noise 0.2 0.045 / 0.125 ->
   0.027 / 0.055, synthetic laugh at 0.15 0.031 / 0.054 -> 0.028 / 0.045;
   fresh seeds in BENCHMARK.md.
   **What limits the accuracy then** (BENCHMARK.md, "Fourth round"): not
   convergence (started at the true motion, ICP settles on the same pose
   to within 0.002 deg) and not the sample (oracle weights, 4000 -> 16000
   points: no change), but
   the noise over the skin that did not move. The Cramer-Rao-type bound of
   point-to-plane over only the skin that moves < 0.02 mm (28% of the
   scanned ICT face under jawOpen) is 0.025 / 0.037 / 0.049 deg RMS at noise
   0.1 / 0.15 / 0.2 mm (synthetic laugh 0.018 / 0.027 / 0.037); an oracle
   that weights only that skin lands there. Tried and dropped: binarising
   the final weights, a wide kernel of 384 / 512 points or width 2.5-5
   with the border weighting, ``denoise_k=24``, weights ``1 / cos^2`` of
   the angle between the normal and the sensor's ray (the noise is along
   the rays; it lowers the bound, but measured mixed: smile better,
   jawOpen and ICT neutral worse), averaging with the
   reverse alignment (jawOpen 0.061 -> 0.052 deg at 0.2 mm, twice the
   time), smoothing the narrow kernel's weights over the sample
   neighbours (helps neutral pairs, hurts jawOpen and smile), the border
   share from the previous iteration's full weights (worse).

ICP that ping-pongs between a few poses (correspondences flipping at the
threshold) is stopped at the mean of the cycle.

The source is sampled (``sample_points``, uniformly; normal-space sampling,
Rusinkiewicz & Levoy 2001, is an option but measured no better on faces);
the target's kd-tree is built once, and its normals, rim flags and filtered
points are computed lazily for the points ICP actually touches.
A :class:`PreparedTarget` can be reused across calls.

Degenerate geometry
-------------------
Before any iteration the source sample and a target sample are checked: the
6x6 point-to-plane matrix of a surface against itself, rotation scaled by the
RMS radius so both halves are lengths, must have its smallest eigenvalue above
``degenerate_ratio`` (1e-3) times its largest. Faces measure >= 0.01; a plane,
a cylinder or a sphere cap <= 2e-4. :class:`DegenerateError` names the free
motion (e.g. "translation along (+0.00, +1.00, +0.00)").

Start and restarts
------------------
Without ``init``, the first start maps the source centroid onto the target
centroid (``initial="identity"``: no move); a coarse ICP (1/4 of the sample,
no rigid weighting, threshold from half the face radius down) brings it into
the fine stage's range. A result is *satisfactory* when its ``fitness`` is at
least ``config.min_fitness`` (0.5) and its ``inlier_rmse`` at most
``config.max_rmse_spacings`` (0.8) target spacings. When it is not (the
paper: "if the result is not satisfactory, another iteration of Global face
motion should be made"), further starts are tried: the four principal-axes
alignments and the first start turned by +-``restart_angle_deg`` about two
axes, ranked by the truncated residual of a quick coarse ICP; the best
``max_restarts`` are refined, stopping at the first satisfactory one. The
result's ``restarts`` says how many were refined.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import cho_factor, cho_solve
from scipy.sparse import csr_matrix
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation
from scipy.special import ndtri

from facecloud.cloud import PointCloud, as_rng
from facecloud.config import RegistrationConfig
from facecloud.errors import DegenerateError, InputError
from facecloud.normals import smallest_eigenvector

__all__ = [
    "PreparedTarget",
    "RegistrationResult",
    "align",
    "interpolate_rigid",
    "normal_space_sample",
    "point_to_plane_system",
    "prepare_target",
    "robust_weights",
    "rotation_angle_deg",
    "solve_system",
]

MIN_POINTS = 6
"""fewer points than unknowns cannot determine a rigid motion"""

_NARROW_TOL = 30.0
"""with the wide kernel, the narrow pass stops at this many times ``config.tolerance``"""


def _workers(m: int) -> int:
    # cKDTree starts threads per call: worth it only for large queries
    return -1 if m > 20_000 else 1


# -- result ------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """The rigid motion found by :func:`align` and how well it fits.

    Attributes
    ----------
    T_target_source : (4, 4) float64
        Maps source points into the target frame: ``x_t = R x_s + t``.
    converged : bool
        The last update fell below ``config.tolerance`` (rotation in radians,
        translation in units of the source sample's RMS radius) before
        ``config.max_iterations``, or ICP settled into a cycle of poses
        (stopped at their mean).
    iterations : int
        ICP iterations of the returned result's fine stage (with the wide
        rigid kernel: the narrow pass's and the continuation's together).
    fitness : float
        Fraction of ALL source points whose nearest target point, after the
        motion, lies within the final correspondence distance
        ``config.min_correspondence_spacings * spacing``.
    inlier_rmse : float
        Root mean square point-to-plane distance ``(x_s' - q) . n_q`` (``q``
        the nearest target point, ``n_q`` its normal) over the inlier pairs of
        the ICP's source sample (``config.sample_points`` points, same
        threshold as ``fitness``), in the cloud unit; 0 when there are none.
    correspondences : (m, 2) intp
        ``(source index, target index)`` of the ``fitness`` inlier pairs (over
        all source points; ``m / n_source == fitness``).
    spacing : float
        The target's median point spacing, the unit of the thresholds.
    restarts : int
        Extra candidate starts refined because a result was not satisfactory.
    """

    T_target_source: NDArray[np.float64]
    converged: bool
    iterations: int
    fitness: float
    inlier_rmse: float
    correspondences: NDArray[np.intp]
    spacing: float = 0.0
    restarts: int = 0

    @property
    def rotation(self) -> NDArray[np.float64]:
        """(3, 3) the rotation part of ``T_target_source``."""
        return self.T_target_source[:3, :3].copy()

    @property
    def translation(self) -> NDArray[np.float64]:
        """(3,) the translation part of ``T_target_source``, cloud unit."""
        return self.T_target_source[:3, 3].copy()

    @property
    def rotation_deg(self) -> float:
        """Angle of the rotation part, degrees."""
        return rotation_angle_deg(self.T_target_source)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (the correspondences as a count only)."""
        return {
            "T_target_source": self.T_target_source.tolist(),
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "fitness": float(self.fitness),
            "inlier_rmse": float(self.inlier_rmse),
            "correspondences": len(self.correspondences),
            "rotation_deg": self.rotation_deg,
            "translation": self.translation.tolist(),
            "spacing": float(self.spacing),
            "restarts": int(self.restarts),
        }


# -- the target, prepared once ---------------------------------------------------------


@dataclass(frozen=True, eq=False)
class PreparedTarget:
    """A target cloud with what every ICP iteration needs: kd-tree, spacing, lazy normals.

    Build it with :func:`prepare_target` and pass it to :func:`align` instead
    of a :class:`PointCloud` when aligning several sources to one target
    (its ``denoise_k`` then overrides the config's, for both clouds).
    Normals (when the cloud has none) and the rim flags are computed on first
    use, only for the target points that get matched: ICP touches a few
    thousand of them, not the whole scan.
    """

    xyz: NDArray[np.float64]
    tree: cKDTree
    spacing: float
    k: int
    denoise_k: int
    _normals: NDArray[np.float64]  # (n, 3), nan = not computed yet
    _centres: NDArray[np.float64]  # (n, 3) neighbourhood means, valid where _boundary >= 0
    _boundary: NDArray[np.int8]  # (n,), -1 unknown, 0 interior, 1 rim

    def __len__(self) -> int:
        return len(self.xyz)

    def normals_at(self, idx: NDArray[np.intp]) -> NDArray[np.float64]:
        """(m, 3) unit normals (Hoppe plane fits, arbitrary sign) of target points ``idx``."""
        self._fill(idx)
        return self._normals[idx]

    def centres_at(self, idx: NDArray[np.intp]) -> NDArray[np.float64]:
        """(m, 3) target points ``idx`` after the denoising filter (mean of ``denoise_k`` neighbours)."""
        self._fill(idx)
        return self._centres[idx]

    def is_boundary(self, idx: NDArray[np.intp]) -> NDArray[np.bool_]:
        """Whether target points ``idx`` lie on the scan's rim (or a hole's)."""
        self._fill(idx)
        return self._boundary[idx] == 1

    def _fill(self, idx: NDArray[np.intp]) -> None:
        todo = np.unique(idx[self._boundary[idx] < 0])
        if not len(todo):
            return
        k = min(max(self.k, self.denoise_k), len(self.xyz))
        dist, nb = self.tree.query(self.xyz[todo], k=k, workers=_workers(len(todo)))
        dist, nb = dist.reshape(len(todo), k), nb.reshape(len(todo), k)
        P = self.xyz[nb[:, : self.k]]
        mean = P.mean(axis=1)
        if np.isnan(self._normals[todo[0], 0]):
            Q = P - mean[:, None]
            self._normals[todo] = smallest_eigenvector(np.einsum("mki,mkj->mij", Q, Q))[1]
        self._centres[todo] = self.xyz[nb[:, : max(self.denoise_k, 1)]].mean(axis=1)
        n = self._normals[todo]
        off = mean - self.xyz[todo]
        off -= np.einsum("ij,ij->i", off, n)[:, None] * n
        # an interior point sits amid its neighbours; a rim point has them all on one side
        rim = np.linalg.norm(off, axis=1) > 0.35 * dist[:, : self.k].mean(axis=1)
        self._boundary[todo] = rim.astype(np.int8)


def prepare_target(target: PointCloud, k: int = 16, denoise_k: int = 16) -> PreparedTarget:
    """kd-tree and median spacing of ``target``; its normals when present, else fitted lazily over ``k`` neighbours.

    ``denoise_k``: ICP matches against the mean of each target point's
    ``denoise_k`` nearest neighbours (the source gets the same filter, so the
    filter's shrinkage on curved skin cancels); 1 = the raw points. Normal
    signs do not matter for the point-to-plane metric.
    """
    xyz = _checked_xyz(target, "target")
    tree = cKDTree(xyz)
    if target.normals is not None:
        normals = _unit(np.asarray(target.normals, dtype=np.float64), "target normals")
    else:
        normals = np.full((len(xyz), 3), np.nan)
    probe = xyz[:: max(1, len(xyz) // 5000)]
    d, _ = tree.query(probe, k=min(2, len(xyz)), workers=_workers(len(probe)))
    spacing = float(np.median(d[:, -1])) if len(xyz) > 1 else 0.0
    if not spacing > 0:
        raise DegenerateError("target points coincide (median spacing 0): nothing to align to")
    return PreparedTarget(
        xyz,
        tree,
        spacing,
        k,
        int(denoise_k),
        normals,
        np.empty_like(xyz),
        np.full(len(xyz), -1, np.int8),
    )


# -- eq. (1) ---------------------------------------------------------------------------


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
    a = np.hstack([np.cross(p, n), n])  # (m, 6)
    r = np.einsum("ij,ij->i", p - q, n)
    aw = a * w[:, None]
    return aw.T @ a, -(aw.T @ r)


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


# -- robust weights and sampling ---------------------------------------------------------

_KERNEL_C = {"tukey": 4.685, "huber": 1.345, "cauchy": 2.385, "geman_mcclure": 2.0}


def robust_weights(
    residuals: ArrayLike, kernel: str, scale: float | None = None
) -> NDArray[np.float64]:
    """IRLS weights in [0, 1] of a robust kernel applied to ``residuals`` (m,).

    ``scale`` is the residuals' standard deviation; by default
    ``1.4826 * median(|r|)`` (MAD about zero: residuals of a good fit centre
    on zero). Tuning constants (95% efficiency): Tukey 4.685, Huber 1.345,
    Cauchy 2.385, Geman-McClure 2.0 scales.
    """
    r = np.abs(np.asarray(residuals, dtype=np.float64))
    if kernel == "none" or len(r) == 0:
        return np.ones(len(r))
    if kernel not in _KERNEL_C:
        raise InputError(
            f"registration.kernel must be one of {[*_KERNEL_C, 'none']}, got {kernel!r}"
        )
    if scale is None:
        scale = 1.4826 * float(np.median(r))
    c = _KERNEL_C[kernel] * scale
    if not c > 0:
        return np.ones(len(r))
    u = r / c
    if kernel == "tukey":
        return np.where(u < 1.0, (1.0 - u * u) ** 2, 0.0)
    if kernel == "huber":
        return np.minimum(1.0, 1.0 / np.maximum(u, 1e-300))
    if kernel == "cauchy":
        return 1.0 / (1.0 + u * u)
    return 1.0 / (1.0 + u * u) ** 2


def normal_space_sample(
    normals: ArrayLike, m: int, rng: np.random.Generator | int | None = None, bins: int = 8
) -> NDArray[np.intp]:
    """Indices of ``m`` points spread evenly over normal directions (Rusinkiewicz & Levoy 2001).

    The unit ``normals`` (n, 3) (sign ignored) are put in ``bins`` x ``bins``
    cells per cube face; points are drawn round-robin over the cells, so rare
    orientations (the nose's flanks, the brow) that constrain the rotation are
    not drowned by the many front-facing points.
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


# -- the ICP -----------------------------------------------------------------------------


class _RunFailed(DegenerateError):
    """One start failed (no overlap, degenerate overlap); another start may work."""


def _check_shape(
    xyz: NDArray[np.float64], normals: NDArray[np.float64], min_ratio: float, name: str
) -> None:
    """Raise DegenerateError if the surface itself leaves a rigid motion free (plane, cylinder, ...)."""
    c = xyz.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((xyz - c) ** 2, axis=1))))
    C, _ = point_to_plane_system(xyz - c, xyz - c, normals)
    try:
        solve_system(C, np.zeros(6), radius, min_ratio)
    except DegenerateError as exc:
        raise DegenerateError(f"{name} shape cannot be aligned uniquely: {exc}") from None


@dataclass(frozen=True)
class _WidePatches:
    """Wide residual averages as two sparse 0/1 matrices: patch means at centres, then a blend."""

    members: csr_matrix  # (c, m): row j marks the sample points of patch j
    blend: csr_matrix  # (m, c): row i marks the patches whose means sample point i averages

    def average(self, rv: NDArray[np.float64], ok: NDArray[np.bool_]) -> NDArray[np.float64]:
        """(m,) each sample point's blend of the mean of ``rv`` over the ``ok`` members of nearby patches."""
        cnt = self.members @ ok.astype(np.float64)
        has = (cnt > 0).astype(np.float64)
        mean = (self.members @ rv) / np.maximum(cnt, 1.0)
        return (self.blend @ mean) / np.maximum(self.blend @ has, 1.0)


@dataclass
class _Source:
    xyz: NDArray[np.float64]  # (m, 3) the sample after the denoising filter, source frame
    normals: NDArray[np.float64]  # (m, 3)
    smooth_nb: NDArray[np.intp]  # (m, ks) sample neighbours for residual averaging
    wide: _WidePatches | None  # the wide rigid kernel's patches (None: narrow kernel only)
    radius: float
    raw: NDArray[np.float64]  # (m, 3) the sample as measured


@dataclass
class _Run:
    T: NDArray[np.float64]
    iterations: int
    converged: bool
    score: float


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
        sample size, restart criterion (see the module docstring).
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
    _check_config(cfg)
    gen = as_rng(rng)
    src_xyz = _checked_xyz(source, "source")
    tgt = (
        target
        if isinstance(target, PreparedTarget)
        else prepare_target(target, denoise_k=cfg.denoise_k)
    )
    if len(tgt) < MIN_POINTS:
        raise DegenerateError(
            f"target has {len(tgt)} points; a rigid motion needs at least {MIN_POINTS}"
        )
    T_init = None
    if init is not None:
        T_init = np.asarray(init, dtype=np.float64)
        if T_init.shape != (4, 4) or not np.all(np.isfinite(T_init)):
            raise InputError(f"init must be a finite 4x4 transform, got shape {T_init.shape}")
        T_init = _orthonormalize(T_init)

    s = tgt.spacing
    # the source gets the target's filter (a PreparedTarget keeps the one it was built with)
    fine = _make_source(
        source, src_xyz, min(cfg.sample_points, len(src_xyz)), cfg, gen, tgt.denoise_k
    )
    # the shapes themselves must pin all six motions, whatever the start
    _check_shape(fine.xyz, fine.normals, cfg.degenerate_ratio, "source")
    probe = np.unique(np.linspace(0, len(tgt) - 1, min(len(tgt), 1000)).astype(np.intp))
    _check_shape(tgt.xyz[probe], tgt.normals_at(probe), cfg.degenerate_ratio, "target")
    coarse_m = min(len(fine.xyz), max(300, cfg.sample_points // 4))
    coarse_sel = (
        np.sort(gen.choice(len(fine.xyz), coarse_m, replace=False))
        if coarse_m < len(fine.xyz)
        else np.arange(len(fine.xyz))
    )
    coarse = _Source(
        fine.xyz[coarse_sel],
        fine.normals[coarse_sel],
        fine.smooth_nb[coarse_sel],
        None,  # the coarse stage has no rigid weighting
        fine.radius,
        fine.raw[coarse_sel],
    )
    d_coarse = max(cfg.max_correspondence_spacings * s, 0.5 * fine.radius)
    d_fine, d_end = cfg.max_correspondence_spacings * s, cfg.min_correspondence_spacings * s

    def quick(T0: NDArray[np.float64]) -> _Run:
        # only needs to land within the fine stage's reach: a loose tolerance
        return _icp(coarse, tgt, T0, cfg, d_coarse, d_fine, 12, rigid=False, tolerance=1e-3)

    def refine(T0: NDArray[np.float64], restarts: int) -> RegistrationResult:
        if fine.wide is None or not cfg.rigid_weighting:
            run = _icp(
                fine, tgt, T0, cfg, d_fine, d_end, cfg.max_iterations, rigid=cfg.rigid_weighting
            )
            return _finish(run, src_xyz, fine, tgt, cfg, restarts)
        # the narrow kernel first (loosely converged: a reference and a start), then the wide
        # one from there; the wide result is kept only if it stayed close (a correction, not
        # another region taken for the rigid one)
        narrow = dataclasses.replace(fine, wide=None)
        n_it = cfg.max_iterations
        run0 = _icp(
            narrow,
            tgt,
            T0,
            cfg,
            d_fine,
            d_end,
            n_it,
            rigid=True,
            tolerance=_NARROW_TOL * cfg.tolerance,
        )
        run = _icp(fine, tgt, run0.T, cfg, d_end, d_end, n_it, rigid=True)
        if rotation_angle_deg(run.T @ np.linalg.inv(run0.T)) > cfg.rigid_wide_max_change_deg:
            run = _icp(narrow, tgt, run0.T, cfg, d_end, d_end, n_it, rigid=True)
        run = dataclasses.replace(run, iterations=run0.iterations + run.iterations)
        return _finish(run, src_xyz, fine, tgt, cfg, restarts)

    if T_init is not None:
        first = T_init
    elif cfg.initial == "identity":
        first = np.eye(4)
    else:
        first = _translation(tgt.xyz.mean(axis=0) - src_xyz.mean(axis=0))
    result: RegistrationResult | None = None
    failure: _RunFailed | None = None
    try:
        result = refine(quick(first).T, 0)
    except _RunFailed as exc:
        failure = exc
    restarts = 0
    if (result is None or not _satisfactory(result, cfg)) and cfg.max_restarts > 0:
        # "if the result is not satisfactory, another iteration of Global face motion should be made"
        runs = []
        for T0 in _candidates(src_xyz, tgt.xyz, first, cfg.restart_angle_deg):
            try:
                runs.append(quick(T0))
            except _RunFailed as exc:
                failure = exc
        for run in sorted(runs, key=lambda r: r.score)[: cfg.max_restarts]:
            restarts += 1
            try:
                res = refine(run.T, restarts)
            except _RunFailed as exc:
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


def _icp(
    src: _Source,
    tgt: PreparedTarget,
    T: NDArray[np.float64],
    cfg: RegistrationConfig,
    d_start: float,
    d_end: float,
    max_iter: int,
    *,
    rigid: bool,
    tolerance: float | None = None,
) -> _Run:
    """Iterate correspondences -> robust weights -> Cholesky step from ``T``, distance ``d_start`` shrinking to ``d_end``.

    Stops when a step is below ``tolerance`` (rad; the translation in units
    of the sample's RMS radius; default ``cfg.tolerance``) at the final distance.
    """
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
        R, t = T[:3, :3], T[:3, 3]
        X = src.xyz @ R.T + t
        # pair raw point with raw point (a cloud matched to itself pairs each point with
        # itself), then compare the denoised versions of the pair
        dist, j = tgt.tree.query(
            src.raw @ R.T + t, distance_upper_bound=d_max, workers=_workers(len(X))
        )
        ok = np.isfinite(dist)
        jj = np.where(ok, j, 0)
        nq = np.zeros_like(X)
        nq[ok] = tgt.normals_at(jj[ok])
        ok &= np.abs(np.einsum("ij,ij->i", src.normals @ R.T, nq)) >= cos_max
        ok[ok] &= ~tgt.is_boundary(jj[ok])
        if ok.sum() < MIN_POINTS:
            raise _RunFailed(
                f"only {int(ok.sum())} source points found a target point within {d_max:.3g} "
                "(do the clouds overlap? give init=)"
            )
        q = np.zeros_like(X)
        q[ok] = tgt.centres_at(jj[ok])
        r = np.einsum("ij,ij->i", X - q, nq)
        w = np.zeros(len(X))
        w[ok] = robust_weights(r[ok], cfg.kernel, _scale(r[ok], s))
        if rigid:
            # kernel on neighbour-averaged residuals: noise averages out, skin motion does not
            rv = np.where(ok, r, 0.0)
            nb = src.smooth_nb
            cnt = ok[nb].sum(axis=1)
            rs = rv[nb].sum(axis=1) / np.maximum(cnt, 1)
            sigma = _scale(rs[ok], s, cfg.rigid_quantile)
            w[ok] *= robust_weights(rs[ok], "tukey", sigma * cfg.rigid_width / _KERNEL_C["tukey"])
            w_narrow = w.copy()
            if src.wide is not None:
                # the same over ~8x wider patches: their averages see motions below the noise of
                # the small ones (the eyes and cheeks near a jaw that opens); floored, so that
                # they cannot take all the weight off a region and leave a motion unconstrained
                rw = src.wide.average(rv, ok)
                sw = _scale(rw[ok], s, cfg.rigid_quantile) * cfg.rigid_wide_width
                fl = cfg.rigid_wide_floor
                w[ok] *= fl + (1.0 - fl) * robust_weights(rw[ok], "tukey", sw / _KERNEL_C["tukey"])
                bf = cfg.rigid_wide_border_floor
                if bf < 1.0:
                    # skin bordering what moved: the share of the narrow kernel's weight left
                    # in a point's wide patches (1 amid still skin, low next to a moving jaw)
                    share = src.wide.average(np.where(ok, w_narrow, 0.0), ok)[ok]
                    ref = max(float(np.quantile(share, 0.9)), 1e-12)
                    w[ok] *= np.clip(share / ref, bf, 1.0)
        score = float(np.sum(np.minimum(np.where(ok, r * r, np.inf), d_max * d_max))) / len(X)
        c = (X[ok] * w[ok, None]).sum(axis=0) / max(w[ok].sum(), 1e-300)
        C, b = point_to_plane_system(X[ok] - c, q[ok] - c, nq[ok], w[ok])
        try:
            try:
                x = solve_system(C, b, src.radius, cfg.degenerate_ratio)
            except DegenerateError:
                if not (rigid and src.wide is not None):
                    raise
                # the wide kernel left too few points to pin every motion: this step without it
                w = w_narrow
                c = (X[ok] * w[ok, None]).sum(axis=0) / max(w[ok].sum(), 1e-300)
                C, b = point_to_plane_system(X[ok] - c, q[ok] - c, nq[ok], w[ok])
                x = solve_system(C, b, src.radius, cfg.degenerate_ratio)
        except DegenerateError as exc:  # the overlap, not the shape, is degenerate from this start
            raise _RunFailed(str(exc)) from None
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
    return _Run(_orthonormalize(T), it, converged, score)


def _cycle_length(
    history: list[NDArray[np.float64]], c: NDArray[np.float64], radius: float, step: float
) -> int:
    """A lag 2..4 at which the pose came back to within a fifth of the last step, else 0."""
    T = history[-1]
    for lag in (2, 3, 4):
        if len(history) > lag:
            E = T @ np.linalg.inv(history[-1 - lag])
            moved = np.linalg.norm(Rotation.from_matrix(E[:3, :3]).as_rotvec()) * radius
            moved += np.linalg.norm(E[:3, :3] @ c + E[:3, 3] - c)
            if moved < 0.2 * step:
                return lag
    return 0


def _mean_pose(Ts: list[NDArray[np.float64]]) -> NDArray[np.float64]:
    out = np.eye(4)
    out[:3, :3] = Rotation.from_matrix(np.array([T[:3, :3] for T in Ts])).mean().as_matrix()
    out[:3, 3] = np.mean([T[:3, 3] for T in Ts], axis=0)
    return out


def _scale(r: NDArray[np.float64], spacing: float, quantile: float = 0.5) -> float:
    """Robust standard deviation from a quantile of |r| (0.5: the MAD about zero).

    A lower quantile tolerates more moving points: with 0.25 the estimate
    stands while up to 75% of the face moves. Floored so that a perfect fit
    does not weight by round-off.
    """
    z = float(ndtri(0.5 + 0.5 * quantile))  # quantile of |N(0, 1)|
    return max(float(np.quantile(np.abs(r), quantile)) / z, 1e-3 * spacing)


def _finish(
    run: _Run,
    src_xyz: NDArray[np.float64],
    sample: _Source,
    tgt: PreparedTarget,
    cfg: RegistrationConfig,
    restarts: int,
) -> RegistrationResult:
    d_end = cfg.min_correspondence_spacings * tgt.spacing
    R, t = run.T[:3, :3], run.T[:3, 3]
    dist, j = tgt.tree.query(
        src_xyz @ R.T + t, distance_upper_bound=d_end, workers=_workers(len(src_xyz))
    )
    ok = np.isfinite(dist)
    idx = np.flatnonzero(ok)
    # point-to-plane RMSE on the sample's inliers (their target normals are already known)
    Xs = sample.raw @ R.T + t
    ds, js = tgt.tree.query(Xs, distance_upper_bound=d_end, workers=_workers(len(Xs)))
    oks = np.isfinite(ds)
    r = np.einsum("ij,ij->i", Xs[oks] - tgt.xyz[js[oks]], tgt.normals_at(js[oks]))
    return RegistrationResult(
        T_target_source=run.T,
        converged=run.converged,
        iterations=run.iterations,
        fitness=len(idx) / len(src_xyz),
        inlier_rmse=float(np.sqrt(np.mean(r * r))) if len(r) else 0.0,
        correspondences=np.column_stack([idx, j[ok]]).astype(np.intp),
        spacing=tgt.spacing,
        restarts=restarts,
    )


def _satisfactory(res: RegistrationResult, cfg: RegistrationConfig) -> bool:
    return res.fitness >= cfg.min_fitness and res.inlier_rmse <= cfg.max_rmse_spacings * res.spacing


def _better(a: RegistrationResult, b: RegistrationResult, cfg: RegistrationConfig) -> bool:
    sa, sb = _satisfactory(a, cfg), _satisfactory(b, cfg)
    if sa != sb:
        return sa
    return a.fitness > b.fitness


def _candidates(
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


def _make_source(
    source: PointCloud,
    xyz: NDArray[np.float64],
    m: int,
    cfg: RegistrationConfig,
    gen: np.random.Generator,
    denoise_k: int,
) -> _Source:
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
        nrm = _unit(np.asarray(source.normals, dtype=np.float64)[pool], "source normals")
    if cfg.sampling != "uniform":
        sel = normal_space_sample(nrm, m, gen)
    pts = centres[sel]
    centre = pts.mean(axis=0)
    radius = float(np.sqrt(np.mean(np.sum((pts - centre) ** 2, axis=1))))
    if not radius > 0:
        raise DegenerateError("source points coincide: nothing to align")
    ks = min(cfg.smoothing_k, len(pts))
    _, nb = cKDTree(pts).query(pts, k=ks, workers=_workers(len(pts)))
    nb = nb.reshape(len(pts), ks)
    wide = _wide_patches(pts, cfg.rigid_wide_k) if cfg.rigid_wide_k > cfg.smoothing_k else None
    return _Source(pts, nrm[sel], nb[:, :ks], wide, radius, xyz[pool[sel]])


_WIDE_CENTRE_STRIDE = 8
"""every 8th sample point is a wide patch's centre"""
_WIDE_BLEND = 8
"""each sample point averages the means of its 8 nearest patches"""


def _wide_patches(pts: NDArray[np.float64], k: int) -> _WidePatches:
    """Patches of about ``k`` sample points around every 8th sample point, blended 8 at a time.

    A patch is the ``k // 2`` nearest of every second sample point (the area of ``k``
    points at half the search); a point's wide average is the mean of its 8 nearest
    patches' means, so it varies smoothly over the face. Measured against a patch around
    every sample point (4000-point sample, loaded machine): 15 ms of CPU instead of 65;
    ICT jawOpen 0.028 instead of 0.020 deg mean rotation error (8-10 head motions), the
    same on synthetic laugh and smile and ICT mouthSmile_L.
    """
    m = len(pts)
    centres = pts[::_WIDE_CENTRE_STRIDE]
    half = np.arange(0, m, 2)
    kh = min(max(k // 2, 1), len(half))
    _, nbw = cKDTree(pts[half]).query(centres, k=kh, workers=_workers(len(centres) * kh))
    cols = half[nbw.reshape(len(centres), kh)].ravel()
    members = csr_matrix(
        (np.ones(cols.size), cols, np.arange(0, cols.size + 1, kh)), (len(centres), m)
    )
    kb = min(_WIDE_BLEND, len(centres))
    _, nbb = cKDTree(centres).query(pts, k=kb, workers=_workers(m))
    nbb = nbb.reshape(m, kb).ravel()
    blend = csr_matrix((np.ones(nbb.size), nbb, np.arange(0, nbb.size + 1, kb)), (m, len(centres)))
    return _WidePatches(members, blend)


def _local_surface(
    xyz: NDArray[np.float64], tree: cKDTree, idx: NDArray[np.intp], k: int, denoise_k: int
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Plane-fit normals over ``k`` neighbours and means of ``denoise_k`` neighbours, at points ``idx``."""
    kk = min(max(k, denoise_k), len(xyz))
    _, nb = tree.query(xyz[idx], k=kk, workers=_workers(len(idx)))
    nb = nb.reshape(len(idx), kk)
    P = xyz[nb[:, :k]]
    P -= P.mean(axis=1, keepdims=True)
    normals = smallest_eigenvector(np.einsum("mki,mkj->mij", P, P))[1]
    return normals, xyz[nb[:, : max(denoise_k, 1)]].mean(axis=1)


# -- helpers -----------------------------------------------------------------------------


def _checked_xyz(cloud: PointCloud, name: str) -> NDArray[np.float64]:
    if not isinstance(cloud, PointCloud):
        raise InputError(f"{name} must be a PointCloud, got {type(cloud).__name__}")
    xyz = cloud.xyz
    if len(xyz) == 0:
        raise InputError(f"{name} cloud is empty: xyz has 0 points")
    bad = ~np.all(np.isfinite(xyz), axis=1)
    if bad.any():
        raise InputError(
            f"{name} xyz has {int(bad.sum())} non-finite rows (first at index {int(np.argmax(bad))}); expected finite coordinates"
        )
    return xyz


def _unit(n: NDArray[np.float64], name: str) -> NDArray[np.float64]:
    norm = np.linalg.norm(n, axis=1)
    if not np.all(np.isfinite(norm)) or np.any(norm == 0):
        raise InputError(f"{name} must be finite and non-zero")
    return n / norm[:, None]


def _check_config(cfg: RegistrationConfig) -> None:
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


def _translation(t: NDArray[np.float64]) -> NDArray[np.float64]:
    T = np.eye(4)
    T[:3, 3] = t
    return T


def _orthonormalize(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Nearest proper rotation (SVD polar factor) with the translation kept."""
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def rotation_angle_deg(T: ArrayLike) -> float:
    """Angle of the rotation part of a 4x4 (or 3x3) transform, degrees in [0, 180]."""
    R = np.asarray(T, dtype=np.float64)[:3, :3]
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


# -- interpolation -----------------------------------------------------------------------


def interpolate_rigid(
    T: ArrayLike, t: float, *, center: ArrayLike | None = None
) -> NDArray[np.float64]:
    """The rigid motion a fraction ``t`` of the way from identity to ``T`` (4, 4).

    Default: the **screw motion** (exponential map of SE(3)): ``exp(t log T)``.
    Every point turns about one fixed axis at constant angular velocity while
    sliding along it, and the path does not depend on where the coordinate
    origin is (a scan's origin is the sensor, a metre from the face, where a
    "rotate about the origin, translate linearly" path would swing the face
    sideways).

    With ``center`` (3,), e.g. the source face's centroid: that point moves
    on a straight line while the rotation is slerped about it (also constant
    angular velocity).

    ``t = 0`` gives the identity and ``t = 1`` gives ``T`` exactly; other
    ``t`` (also outside [0, 1]) extrapolate along the same motion.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"T must be a finite 4x4 transform, got shape {T.shape}")
    t = float(t)
    if t == 0.0:
        return np.eye(4)
    if t == 1.0:
        return T.copy()
    omega = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(t * omega).as_matrix()
    if center is not None:
        c = np.asarray(center, dtype=np.float64).reshape(3)
        moved = T[:3, :3] @ c + T[:3, 3]
        ct = c + t * (moved - c)
        out[:3, 3] = ct - out[:3, :3] @ c
        return out
    u = np.linalg.solve(_left_jacobian(omega), T[:3, 3])  # log: translation part of the twist
    out[:3, 3] = _left_jacobian(t * omega) @ (t * u)
    return out


def _left_jacobian(omega: NDArray[np.float64]) -> NDArray[np.float64]:
    """V(omega) of the SE(3) exponential: exp((omega, u)) has translation V u."""
    th = float(np.linalg.norm(omega))
    W = np.array(
        [[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]]
    )
    if th < 1e-6:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return np.eye(3) + (1 - np.cos(th)) / th**2 * W + (th - np.sin(th)) / th**3 * (W @ W)
