"""Where a source point lands on the target: the eq. 2 increments at t=1, on the target's surface.

:func:`local_map` runs the correct corresponding points (paper steps 1-5) from
the source (or from a deformed copy of it, the local-motion method's guess),
weights each corresponding set with eq. 3 and moves it within its tangent plane
(:func:`land_on_surface`) so that eq. 2 at t=1 lands on the target's surface
rather than inside its curvature. Two rules for points that land over a gap
of the target (a landing point farther than ``MatchConfig.gap_spacings`` from
it): over an opening (:func:`surface_behind`: the target has surface behind,
e.g. the inside of an opening mouth) the point lands on the opening's rim;
over a hole of missing data it lands on the rim's tangent plane moved toward the
guess by up to ``MatchConfig.hole_step_spacings`` (farther than
``MatchConfig.hole_far_spacings`` over the hole: at the guess), and keeps its own
colour.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, median_spacing
from facecloud.config import MatchConfig
from facecloud.interpolation import Weights, interpolate, interpolate_normals, rbf_weights
from facecloud.local.correct import correspondences_within
from facecloud.local.search import KDTreeIndex

__all__ = ["LocalMap", "TargetSearch", "land_on_surface", "local_map", "surface_behind"]


@dataclass(frozen=True)
class LocalMap:
    """Eq. 2 at t=1 for every point of one cloud toward another (same frame).

    Attributes
    ----------
    d_xyz : (n, 3) float64
        Increments of position (the cloud's unit; the frame at ``u`` adds ``u``
        times them).
    d_normals : (n, 3) float64
        Increments of the unit normals (likewise).
    d_colors : (n, 3) float64 or None
        Increments of RGB in [0, 1]; None when either cloud has no colour.
    weight : (n,) float64
        Confidence in [0, 1]: the correspondence's
        (:attr:`~facecloud.local.correct.Correspondences.confidence`), times how well
        the matched target normal faces the same way (clipped dot product).
    """

    d_xyz: NDArray[np.float64]
    d_normals: NDArray[np.float64]
    d_colors: NDArray[np.float64] | None
    weight: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class TargetSearch:
    """How :func:`local_map` searches the target: what one pair's searches share.

    Attributes
    ----------
    spacing : float or None
        The unit of the thresholds; None: the source's median spacing (the target's
        when the source has fewer than 2 points).
    labels : ((n,) int64, (m,) int64) or None
        Face-partition labels of the source and the target: correspondences only
        within equal labels.
    index : KDTreeIndex or None
        A k-d tree of the target's points; built when None.
    neighbours : (m, >= k) intp or None
        The target's k-NN graph (the point itself first, ascending); searched when None.
    """

    spacing: float | None = None
    labels: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None
    index: KDTreeIndex | None = None
    neighbours: NDArray[np.intp] | None = None


def local_map(
    src: PointCloud,
    tgt: PointCloud,
    config: MatchConfig,
    h: float = 0.0,
    weights: Weights = "normalized",
    guess: NDArray[np.float64] | None = None,
    deformed: PointCloud | None = None,
    search: TargetSearch | None = None,
) -> LocalMap:
    """Correct corresponding points + RBF weights -> the eq. 2 increments of ``src`` toward ``tgt``.

    Without ``guess`` and ``deformed`` a mutual match (step 3) lands where the source
    point projects onto the target's tangent plane, a step-4 match on the weighted
    mean of its ``Q_ij``. Colour enters eq. 3's features only when both clouds have it.

    Parameters
    ----------
    src, tgt : PointCloud
        The source (n points) and the target (m points), with normals, in the same
        frame and unit.
    config : MatchConfig
        The correspondence settings (``k``, ``eps1_spacings``, ``eps2_spacings``,
        ``search``) and the landing's (``landing_eps_spacings``, ``gap_spacings``,
        ``hole_step_spacings``, ``hole_far_spacings``).
    h : float
        Eq. 3's width; 0 = from the data (:func:`facecloud.interpolation.rbf_weights`).
    weights : "normalized" | "printed"
        Eq. 2's weighting (:func:`facecloud.interpolation.rbf_weights`).
    guess : (n, 3) float64, optional
        Where each source point should land tangentially (its normal offset is
        snapped to the target's tangent plane); ignored when ``deformed`` is given.
    deformed : PointCloud, optional
        The source after a non-rigid deformation (same points, same order):
        correspondences are searched from it, its normals are eq. 3's features and
        its points are the guess.
    search : TargetSearch, optional
        The unit of the thresholds, the partition labels and the target's index and
        k-NN graph (:class:`TargetSearch`); default ``TargetSearch()``.

    Returns
    -------
    LocalMap
        The increments of every source point (n rows) and their confidences.

    Raises
    ------
    InputError
        No source point, fewer than 2 target points, or ``target_neighbours`` whose
        rows are not the target's (:func:`~facecloud.local.correct.correct_correspondences`).
    """
    search = search or TargetSearch()
    spacing = search.spacing
    if spacing is None:
        spacing = median_spacing(src.xyz if len(src) >= 2 else tgt.xyz)
    probe = src if deformed is None else deformed
    target_index = search.index
    if target_index is None:
        target_index = KDTreeIndex(tgt.xyz)
    corr = correspondences_within(
        probe.xyz, tgt.xyz, config, spacing, search.labels, target_index, search.neighbours
    )
    if deformed is not None:
        guess = deformed.xyz
    idx = corr.index
    qx, qn = tgt.xyz[idx], tgt.normals[idx]  # (n, k, 3) the corresponding sets, gathered once
    use_color = src.colors is not None and tgt.colors is not None
    qc = tgt.colors[idx] if use_color else None
    fp = probe.normals if not use_color else np.hstack([probe.normals, src.colors])
    ft = tgt.normals if not use_color else np.hstack([tgt.normals, tgt.colors])
    w_norm, h = rbf_weights(fp, ft, h, "normalized", index=idx)
    w_printed = None if weights == "normalized" else rbf_weights(fp, ft, h, "printed", idx)[0]
    if guess is None:
        # a mutual match: project P itself (removes the half-spacing discretisation);
        # a step-4 match: the weighted mean of the Q_ij (the point moved away on purpose)
        guess = np.where((corr.step == 3)[:, None], src.xyz, np.einsum("nk,nkd->nd", w_norm, qx))
    if config.landing_eps_spacings > 0:
        w_norm = _near_guess(w_norm, qx, guess, spacing, config.landing_eps_spacings)
    view = None if src.camera is None else src.camera.position
    q, hole = _land(
        (qx, qn, w_norm), guess, probe.normals, view, target_index.tree, spacing, config
    )
    w = w_norm if w_printed is None else w_printed
    d_xyz = interpolate(src.xyz, q, w, 1.0) - src.xyz
    d_nrm = interpolate_normals(src.normals, qn, w, 1.0) - src.normals
    d_col = None
    if use_color:
        d_col = interpolate(src.colors, qc, w, 1.0) - src.colors
        # over a hole of missing data the target has no colour to give: the rim's
        # (a brow, a lip) would smear across it, so those points keep their own
        d_col[hole] = 0.0
    # normal compatibility lowers the confidence of matches that face another way
    facing = np.clip(np.einsum("nd,nd->n", probe.normals, tgt.normals[corr.chosen]), 0.0, 1.0)
    return LocalMap(d_xyz=d_xyz, d_normals=d_nrm, d_colors=d_col, weight=corr.confidence * facing)


def _near_guess(w, qx, guess, spacing: float, eps: float):
    """Eq. 3's weights times an inverse-distance factor ``1 / (d^2 + eps^2)``, renormalised.

    ``d``: each corresponding point's distance to the guess, in spacings. A guess
    on a target point lands there with that point's normal and colour (within
    ``eps^2``): a scan matched to itself is its own landing.
    """
    off = qx - guess[:, None, :]
    d2 = np.einsum("nkd,nkd->nk", off, off) / spacing**2
    del off
    w = w / (d2 + eps * eps)
    return w / w.sum(axis=1, keepdims=True)


def _land(
    sets: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]],
    guess: NDArray[np.float64],
    probe_normals: NDArray[np.float64],
    view: NDArray[np.float64] | None,
    tree: cKDTree,
    spacing: float,
    config: MatchConfig,
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """The corresponding sets moved so that eq. 2 lands on the surface, and the points over holes.

    sets: ``qx``, ``qn`` (n, k, 3) corresponding points and normals and ``w`` (n, k)
    normalised weights; guess : (n, 3); probe_normals : (n, 3) the searching points'
    normals; view: the source's sensor position or None. Returns ``Q'`` (n, k, 3) and
    the indices of the points that hang over a hole of missing data (not an opening).
    """
    qx, qn, w = sets
    q = land_on_surface(qx, w, qn, guess)
    # points left hanging over a gap of the target: an opening (surface behind it,
    # e.g. the inside of an opening mouth) must not be hidden, so those land on its rim
    landed = np.einsum("nk,nkd->nd", w, q)
    gap = tree.query(landed, k=1, workers=-1)[0]
    hang = np.flatnonzero(gap > config.gap_spacings * spacing)
    opening = np.zeros(len(q), dtype=bool)
    if len(hang):
        opening[hang] = surface_behind(
            landed[hang], probe_normals[hang], tree, spacing, view, gap=gap[hang]
        )
        if opening.any():
            del q  # the sets are landed again from ``qx``
            q = land_on_surface(qx, w, qn, guess, opening=opening)
        # over a hole of missing data the rim's tangent plane, extrapolated, leaves the
        # surface: the landing moves toward the guess (the smoothed field's own
        # extrapolation of the motion around it), by up to ``hole_step_spacings`` near
        # the rim (past a scan's edge the guess itself may stray), all the way far out
        over = hang[~opening[hang]]
        if len(over):
            step = np.asarray(guess)[over] - np.einsum("nk,nkd->nd", w[over], q[over])
            size = np.maximum(np.linalg.norm(step, axis=1), 1e-300)
            reach = np.where(
                gap[over] > config.hole_far_spacings * spacing,
                np.inf,
                config.hole_step_spacings * spacing,
            )
            q[over] += (step * np.minimum(1.0, reach / size)[:, None])[:, None, :]
    return q, hang[~opening[hang]]


def surface_behind(
    xyz: NDArray[np.float64],
    normals: NDArray[np.float64],
    tree: cKDTree,
    spacing: float,
    viewpoint: NDArray[np.float64] | None = None,
    depth_spacings: float = 80.0,
    toward: bool = False,
    gap: NDArray[np.float64] | None = None,
) -> NDArray[np.bool_]:
    """True where the cloud in ``tree`` has surface behind ``xyz``, up to ``depth_spacings``.

    Behind = away from ``viewpoint`` along the viewing ray when the sensor is
    known, else along ``-normals``; probed every 2 spacings, a hit within 1.5
    spacings of a probe. Over an opening (a mouth whose inside the scan sees)
    there is surface behind; over a hole of missing data there is not.
    A point over the middle of a wide gap looks through it with a wider beam (half
    the gap), starting twice the gap behind, so that the rim of a plain hole is not
    taken for surface behind: a mouth's inside trimmed at its depth steps (a ring of
    no data between the lips and the cavity) is still seen through the gap.

    Parameters
    ----------
    xyz : (n, 3) float64
        The points looking, in the frame of the cloud in ``tree``.
    normals : (n, 3) float64
        Their unit normals (used without ``viewpoint``).
    tree : scipy.spatial.cKDTree
        The cloud looked at.
    spacing : float
        The unit of the probes and beams (the cloud's median spacing).
    viewpoint : (3,) float64, optional
        The sensor's position in this frame.
    depth_spacings : float
        How far behind to look, in spacings.
    toward : bool
        Look in front instead (between the points and the sensor).
    gap : (n,) float64, optional
        How far each point is from the cloud (0 when not given).

    Returns
    -------
    (n,) bool
    """
    if viewpoint is None:
        away = -normals
    else:
        away = xyz - viewpoint
        away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-300)
    if toward:  # in front instead: between the points and the sensor
        away = -away
    depths = np.arange(2.0, depth_spacings, 2.0) * spacing
    probes = xyz[None, :, :] + depths[:, None, None] * away[None, :, :]  # (depths, n, 3)
    gap = np.zeros(len(xyz)) if gap is None else np.asarray(gap, dtype=np.float64)
    beam = np.maximum(1.5 * spacing, 0.5 * gap)
    d, _ = tree.query(probes.reshape(-1, 3), k=1, workers=-1, distance_upper_bound=beam.max())
    hit = d.reshape(len(depths), len(xyz)) <= beam[None, :]
    hit &= depths[:, None] >= 2.0 * gap[None, :]
    return hit.any(axis=0)


def land_on_surface(
    q_xyz: ArrayLike,
    w: ArrayLike,
    q_normals: ArrayLike,
    guess: ArrayLike | None = None,
    opening: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Move each corresponding set ``Q_ij`` in its tangent plane: eq. 2 at t=1 lands on the surface.

    The landing point is ``guess`` (where the deformed source point is, e.g. the
    local-motion method's guess) projected onto the plane through the weighted mean
    ``m_i = sum_j w_ij Q_ij`` with the weighted mean normal. Without ``guess`` the
    landing point is ``m_i`` itself (the sets are returned unmoved). Every ``Q_ij``
    is moved by the same tangential offset, so with normalised weights
    ``sum_j w_ij Q'_ij`` is exactly that landing point. Where ``opening`` is True
    (the guess lies over an opening of the target, such as a mouth whose inside
    shows through), the offset is at most the set's weighted RMS radius: the point
    lands on the rim the ``Q_ij`` sample instead of hanging over the gap and hiding
    what is behind it. Elsewhere (a hole of missing data) the point may hang over
    the hole and so fill it.

    Parameters
    ----------
    q_xyz : (n, k, 3) array_like
        The corresponding points ``Q_ij`` (the target's frame).
    w : (n, k) array_like
        Their weights, normalised or not (normalised here).
    q_normals : (n, k, 3) array_like
        Their unit normals.
    guess : (n, 3) array_like, optional
        Where each source point should land tangentially.
    opening : (n,) bool array_like, optional
        The points over an opening of the target.

    Returns
    -------
    (n, k, 3) float64
        ``Q'``, the moved sets.
    """
    q = np.asarray(q_xyz, dtype=np.float64)
    w = np.asarray(w, dtype=np.float64)
    wn = w / np.maximum(w.sum(axis=1, keepdims=True), 1e-300)
    m = np.einsum("nk,nkd->nd", wn, q)
    if guess is None:
        return q
    nrm = np.einsum("nk,nkd->nd", wn, np.asarray(q_normals, dtype=np.float64))
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
    d = np.asarray(guess, dtype=np.float64) - m
    tangential = d - np.einsum("nd,nd->n", d, nrm)[:, None] * nrm
    if opening is not None:
        rows = np.flatnonzero(np.asarray(opening, dtype=bool))  # only they are limited
        spread = np.sum((q[rows] - m[rows, None, :]) ** 2, axis=2)
        radius = np.sqrt(np.einsum("nk,nk->n", wn[rows], spread))
        length = np.linalg.norm(tangential[rows], axis=1)
        tangential[rows] *= np.minimum(1.0, radius / np.maximum(length, 1e-300))[:, None]
    return q + tangential[:, None, :]
