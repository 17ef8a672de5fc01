"""No blanks: the target points no source point reaches join the frames (paper Figure 2).

The paper's correct corresponding points keep the source from tearing; what
the source never covers at t=1 (skin only the target saw, a mouth that opens)
would still be a blank. :func:`target_only` finds those target points (no
landed source point within ``MorphConfig.blank_spacings``) and where each
starts at t=0, so that they move backward along the local motion and arrive at
their own place at t=1. They fade in, and :func:`vanishing` says which source
points fade out: those whose landing at t=1 has no target surface nearby
(the target has a hole there), so that the frame at every keyframe time shows
only that keyframe's surface. With the cross-fade every target point joins
(:func:`backward`), moving backward along its own motion onto the source (the
points the source's surface hides wait in place), and
:meth:`facecloud.segment.Segment.join` swaps the two scans place by place.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud
from facecloud.config import MatchConfig, MorphConfig
from facecloud.interpolation import Increments
from facecloud.local.context import Pair
from facecloud.local.landing import LocalMap, TargetSearch, local_map, surface_behind

__all__ = [
    "Carried",
    "TargetOnly",
    "backward",
    "behind_new_surface",
    "carried",
    "cover_distance",
    "field_start",
    "hidden_by",
    "hold",
    "nearest_landings",
    "target_only",
    "vanishing",
    "waiting",
]

NEW_SURFACE_MIN = 10
"""Fewer target points than this that no source point lands near are no surface that came in."""


@dataclass(frozen=True)
class TargetOnly(Increments):
    """Target points that join a segment, as eq. 2 increments from their start.

    :class:`~facecloud.interpolation.Increments` of ``e`` points, in the source's head
    frame, the clouds' unit: ``xyz0`` where they are at u=0, ``xyz0 + d_xyz`` their own
    place (u=1), and likewise their normals and colours.

    Attributes
    ----------
    index : (e,) intp
        The points' indices in the target.
    uncovered : (e,) bool
        True for the points of skin the source does not show: they fade in (with the
        cross-fade the others swap with the source's points).
    """

    index: NDArray[np.intp]
    uncovered: NDArray[np.bool_]


def target_only(pair: Pair, forward: LocalMap, landed: NDArray[np.float64]) -> TargetOnly | None:
    """The target points no landed source point covers, and their start; None when there are none.

    A target point is uncovered when no landed source point lies within
    ``morph.blank_spacings * spacing``. Each starts moved back by the inverse-distance
    mean motion of the 8 landed source points nearest to it, then placed by
    :func:`field_start`; its weight is half their confidences' mean (same weights).

    Parameters
    ----------
    pair : Pair
        The source (n points) and the target (m points), in the source's head frame,
        with normals (colours on both or neither)
        (:class:`~facecloud.local.context.Pair`); its ``match`` (:func:`field_start`'s
        re-landing), ``morph`` (``blank_spacings``, ``h`` and :func:`field_start`'s
        ``hidden_spacings``, ``lift_spacings``) and the target's spacing (the unit of
        the thresholds) are used.
    forward : LocalMap
        The source's local motion onto the target (its ``weight`` is used).
    landed : (n, 3) float64
        Where each source point is at u=1 (normalised weights).

    Returns
    -------
    TargetOnly or None
        The ``e`` uncovered target points (all ``uncovered``), or None when ``e`` is 0.
    """
    source, target, morph = pair.source.cloud, pair.target.cloud, pair.morph
    spacing = pair.target.spacing
    landed_tree = cKDTree(landed)
    d, _ = landed_tree.query(target.xyz, k=1, workers=-1)
    blank = d > morph.blank_spacings * spacing
    uncovered = np.flatnonzero(blank)
    if not len(uncovered):
        return None
    extra = target.select(uncovered)
    # they ride backward with the motion of the surface around them: the
    # displacement of the nearest landed source points (inverse-distance mean)
    dist, nb = landed_tree.query(extra.xyz, k=min(8, len(landed)), workers=-1)
    dist, nb = dist.reshape(len(extra), -1), nb.reshape(len(extra), -1)
    w_nb = 1.0 / np.maximum(dist, 1e-3 * spacing)
    w_nb /= w_nb.sum(axis=1, keepdims=True)
    start = extra.xyz - np.einsum("nk,nkd->nd", w_nb, (landed - source.xyz)[nb])
    start = field_start(extra, source, start, pair.match, morph, spacing)
    n_start = extra.normals
    c_start = extra.colors
    w_extra = 0.5 * np.einsum("nk,nk->n", w_nb, forward.weight[nb])
    with_colors = source.colors is not None
    # at u=0 at their start, at u=1 on their own place: moved backward by (1 - u)
    return TargetOnly(
        xyz0=start,
        d_xyz=extra.xyz - start,
        normals0=n_start,
        d_normals=extra.normals - n_start,
        colors0=c_start if with_colors else None,
        d_colors=extra.colors - c_start if with_colors else None,
        weight=w_extra,
        index=uncovered,
        uncovered=np.ones(len(uncovered), dtype=bool),
    )


def backward(
    pair: Pair,
    motion: LocalMap,
    back: NDArray[np.float64],
    landed: NDArray[np.float64],
    cover: NDArray[np.float64] | None = None,
) -> TargetOnly:
    """Every target point, moving backward along its own motion onto the source (the cross-fade).

    At u=0 each point is at its landing on the source, with the normal and colour
    the motion gives it there; at u=1 it is itself. ``uncovered``: the points of
    skin the source does not show, which fade in rather than swap: no landed source
    point within ``morph.blank_spacings * spacing`` of them, or their landing
    farther than ``morph.fade_spacings * spacing`` from every source point (when
    ``fade_spacings > 0``). Of the first kind, those the source's surface hides from
    its sensor (:func:`hidden_by`: the inside of a mouth that opens) have no place
    on it to come from: they wait where they are (zero increments).

    Parameters
    ----------
    pair : Pair
        The source (n points) and the target (m points), in the source's head frame,
        with normals (colours on both or neither)
        (:class:`~facecloud.local.context.Pair`); its ``morph`` (``blank_spacings``,
        ``fade_spacings`` and ``hidden_spacings``), the target's spacing (the unit of
        the thresholds) and the source's index (built when None) are used.
    motion : LocalMap
        The target's local motion onto the source (its eq. 2 increments, m rows).
    back : (m, 3) float64
        Where each target point lands on the source.
    landed : (n, 3) float64
        Where each source point lands on the target.
    cover : (m,) float64, optional
        :func:`cover_distance` of ``landed`` and the target, when already known.

    Returns
    -------
    TargetOnly
        All ``m`` target points in order (``index`` is ``arange(m)``), ``weight`` the
        motion's; colours only when the target and ``motion`` have them.
    """
    source, target, morph = pair.source.cloud, pair.target.cloud, pair.morph
    spacing = pair.target.spacing
    d = cover_distance(landed, target) if cover is None else cover
    uncovered = d > morph.blank_spacings * spacing
    tree = cKDTree(source.xyz) if pair.source.index is None else pair.source.index.tree
    held = waiting(target, source, back, d, spacing, morph, tree)
    gone = vanishing(back, source, spacing, morph, tree)
    if gone is not None:
        uncovered |= gone

    motion = hold(motion, held)
    d_xyz, d_normals = motion.d_xyz, motion.d_normals
    colors0 = d_colors = None
    if target.colors is not None and motion.d_colors is not None:
        colors0, d_colors = target.colors + motion.d_colors, -motion.d_colors
    return TargetOnly(
        xyz0=target.xyz + d_xyz,
        d_xyz=-d_xyz,
        normals0=target.normals + d_normals,
        d_normals=-d_normals,
        colors0=colors0,
        d_colors=d_colors,
        weight=motion.weight,
        index=np.arange(len(target)),
        uncovered=uncovered,
    )


def waiting(
    cloud: PointCloud,
    other: PointCloud,
    landing: NDArray[np.float64],
    cover: NDArray[np.float64],
    spacing: float,
    morph: MorphConfig,
    tree: cKDTree | None = None,
) -> NDArray[np.bool_]:
    """True for the points of surface only ``cloud`` shows that ``other``'s surface hides.

    Points no landing of ``other``'s points nears (``cover`` farther than
    ``morph.blank_spacings * spacing``), that ``other``'s surface hides from its sensor
    (:func:`hidden_by`: the inside of a mouth that opens, behind the other scan's closed
    lips), that face that sensor (normals within 60 deg of the way to it, when ``other``
    has a camera) and whose own ``landing`` lies ``morph.hidden_spacings`` or more toward
    it, across the air in front of them, have no place on ``other`` to go to or come
    from: they wait where they are (:func:`hold`) and fade. Skin the other's surface
    hides whose landing moves along the face (under a jaw that opens) moves, and so does
    skin facing away from that sensor (the crown of a head turned away from it). Either
    scan of a pair holds them (the target's in :func:`backward`, the source's in
    :func:`facecloud.pair.segment`), so that a pair and its reverse treat the inside of a
    mouth alike.

    Parameters
    ----------
    cloud, other : PointCloud
        The two scans, same frame, with normals; ``other``'s ``camera`` (its sensor)
        when known, else ``cloud``'s normals, says which way is toward it.
    landing : (n, 3) float64
        Where each point of ``cloud`` lands on ``other``.
    cover : (n,) float64
        :func:`cover_distance` of ``other``'s landings on ``cloud`` and ``cloud``.
    spacing : float
        The unit of the thresholds (the target's median spacing).
    morph : MorphConfig
        ``blank_spacings`` and ``hidden_spacings``.
    tree : cKDTree, optional
        Of ``other``'s points.

    Returns
    -------
    (n,) bool
    """
    depth = morph.hidden_spacings * spacing
    alone = cover > morph.blank_spacings * spacing
    x = cloud.xyz
    if other.camera is None:
        toward = cloud.normals
    else:
        toward = other.camera.position - x
        toward = toward / np.maximum(np.linalg.norm(toward, axis=1, keepdims=True), 1e-12)
    alone &= np.einsum("ij,ij->i", landing - x, toward) >= depth  # across the air to it
    alone &= np.einsum("ij,ij->i", cloud.normals, toward) > 0.5  # facing it: behind, not beyond
    alone = np.flatnonzero(alone)
    held = np.zeros(len(cloud), dtype=bool)
    if len(alone):
        held[alone] = hidden_by(cloud.select(alone), other, spacing, morph, tree)
    return held


def behind_new_surface(
    source: PointCloud,
    target: PointCloud,
    landed: NDArray[np.float64],
    spacing: float,
    morph: MorphConfig,
    cover: NDArray[np.float64] | None = None,
) -> NDArray[np.bool_]:
    """True for the source points that surface only the target shows hides from its sensor.

    Surface only the target shows: target points with no landed source point within
    ``morph.blank_spacings * spacing`` (a hand come in front of the neck), at least
    :data:`NEW_SURFACE_MIN` of them. What it hides (:func:`hidden_by`, with its
    ``hidden_spacings``) is skin the target's sensor could not see, not skin that moved:
    it stays where the source has it (and fades out) rather than follow the motion found
    around it. Skin hidden by the face itself (the far cheek of a turned head) is not
    counted: it turns with the head.

    Parameters
    ----------
    source : PointCloud
        The source (n points) with normals, in the source's head frame.
    target : PointCloud
        The target (m points), same frame; its ``camera`` (the sensor) when known, else
        its normals, says which way is toward the sensor.
    landed : (n, 3) float64
        Where each source point lands on the target at t=1.
    spacing : float
        The target's median spacing (the unit of the thresholds).
    morph : MorphConfig
        ``blank_spacings`` and ``hidden_spacings``.
    cover : (m,) float64, optional
        :func:`cover_distance` of ``landed`` and ``target``, when already known.

    Returns
    -------
    (n,) bool
    """
    d = cover_distance(landed, target) if cover is None else cover
    new = d > morph.blank_spacings * spacing
    held = np.zeros(len(source), dtype=bool)
    if new.sum() < NEW_SURFACE_MIN:
        return held
    surface = target.select(new)
    maybe = np.arange(len(source))
    if target.camera is not None:  # only points whose sensor ray passes by the new surface
        o = target.camera.position
        rays = surface.xyz - o
        depth = np.linalg.norm(rays, axis=1)
        seen = cKDTree(rays / depth[:, None])
        mine = source.xyz - o
        mine /= np.linalg.norm(mine, axis=1, keepdims=True)
        reach = 2.0 * spacing / float(np.median(depth))  # radians: two spacings at its depth
        d, _ = seen.query(mine, k=1, distance_upper_bound=reach, workers=-1)
        maybe = np.flatnonzero(np.isfinite(d))
        if not len(maybe):
            return held
    held[maybe] = hidden_by(source.select(maybe), surface, spacing, morph)
    return held


class Carried(NamedTuple):
    """What the forward motion carries onto each of the target's m points
    (:func:`carried`)."""

    start: NDArray[np.float64]
    """(m, 3) where the source's skin that lands on the point lies: the inverse of the
    forward motion, on the source's surface (the point's own position where none lands)"""
    colors: NDArray[np.float64] | None
    """(m, 3) that skin's colour (the point's own where none lands); None without colours"""
    where: NDArray[np.bool_]
    """(m,) bool: a moving source point's landing lies within reach of the point"""


def carried(
    source: PointCloud,
    landed: NDArray[np.float64],
    moving: NDArray[np.bool_],
    target: PointCloud,
    spacing: float,
    reach_spacings: float,
    tree: cKDTree | None = None,
    nearest: tuple[NDArray[np.float64], NDArray[np.intp]] | None = None,
) -> Carried | None:
    """Where, and with what colour, the forward motion's source skin lies for each target point.

    The inverse of the forward motion at a target point ``q``: over the 6 ``moving``
    source points whose landings ``l_j`` lie nearest it (weights ``1 / (d + 0.3
    spacing)^2``, so a landing on the point itself dominates), the mean of ``s_j + (q -
    l_j)``, put on the source's surface (the nearest source point's tangent plane), and
    the mean of their colours. The cross-fade starts each covered target point half-way
    between its own backward landing and this, with this colour, so that the two layers of
    a place come from nearly the same skin (one motion, beyond the paper).

    Parameters
    ----------
    source : PointCloud
        The source (n points) with normals.
    landed : (n, 3) float64
        Where each source point lands on the target (same frame as ``target``).
    moving : (n,) bool
        The source points that move (not held in place).
    target : PointCloud
        The target (m points).
    spacing : float
        The target's median spacing (the unit of the weights and of the reach).
    reach_spacings : float
        A target point is covered when a moving landing lies within this many spacings
        (the cover test's ``MorphConfig.blank_spacings``).
    tree : scipy.spatial.cKDTree, optional
        A k-d tree of the source's points; built when not given.
    nearest : ((m, k) float64, (m, k) intp), optional
        :func:`nearest_landings` of ``landed`` and ``target``, when every source point moves
        (searched here otherwise).

    Returns
    -------
    Carried or None
        None when no source point moves.
    """
    idx = np.flatnonzero(moving)
    if not len(idx):
        return None
    if nearest is not None and len(idx) == len(landed):
        d, j = nearest
    else:
        d, j = nearest_landings(landed[idx], target)
        j = idx[j]
    w = 1.0 / (d + 0.3 * spacing) ** 2
    w /= w.sum(axis=1, keepdims=True)
    where = d[:, 0] <= reach_spacings * spacing
    q = target.xyz
    inverse = np.einsum("ik,ikj->ij", w, source.xyz[j] + (q[:, None, :] - landed[j]))
    _, near = (cKDTree(source.xyz) if tree is None else tree).query(inverse, k=1, workers=-1)
    n = source.normals[near]
    inverse -= np.einsum("ij,ij->i", inverse - source.xyz[near], n)[:, None] * n
    start = np.where(where[:, None], inverse, q)
    colors = None
    if source.colors is not None and target.colors is not None:
        mixed = np.einsum("ik,ikj->ij", w, source.colors[j])
        colors = np.where(where[:, None], mixed, target.colors)
    return Carried(start, colors, where)


def cover_distance(landed: NDArray[np.float64], target: PointCloud) -> NDArray[np.float64]:
    """(m,) float64: how far each target point lies from the nearest landed source point."""
    return cKDTree(landed).query(target.xyz, k=1, workers=-1)[0]


CARRY_K = 6
"""landings :func:`carried` averages over at each target point"""


def nearest_landings(
    landed: NDArray[np.float64], target: PointCloud
) -> tuple[NDArray[np.float64], NDArray[np.intp]]:
    """The ``min(CARRY_K, n)`` landings nearest each target point: distances and indices
    into ``landed``, each (m, k), ascending; the first column is :func:`cover_distance`."""
    k = min(CARRY_K, len(landed))
    d, j = cKDTree(landed).query(target.xyz, k=k, workers=-1)
    return d.reshape(len(target), k), j.reshape(len(target), k)


def hold(motion: LocalMap, held: NDArray[np.bool_]) -> LocalMap:
    """``motion`` with no increments (position, normal, colour) for the ``held`` points."""
    if not held.any():
        return motion

    def still(v):
        return None if v is None else np.where(held[:, None], 0.0, v)

    return replace(
        motion,
        d_xyz=still(motion.d_xyz),
        d_normals=still(motion.d_normals),
        d_colors=still(motion.d_colors),
    )


def hidden_by(
    cloud: PointCloud,
    other: PointCloud,
    spacing: float,
    morph: MorphConfig,
    tree: cKDTree | None = None,
) -> NDArray[np.bool_]:
    """True for the points of ``cloud`` that ``other``'s surface hides from its sensor.

    Only points farther than ``morph.hidden_spacings * spacing`` from ``other``'s
    points count (skin that moved a little behind the other's surface is not
    hidden); toward the sensor: ``other.camera``'s position when known, else along
    the normals (which face it); see :func:`~facecloud.local.landing.surface_behind`.

    Parameters
    ----------
    cloud : PointCloud
        The points looked at (n), with normals.
    other : PointCloud
        The cloud whose surface may hide them, same frame.
    spacing : float
        The unit of the thresholds and probes.
    morph : MorphConfig
        ``hidden_spacings``.
    tree : scipy.spatial.cKDTree, optional
        A k-d tree of ``other.xyz``; built when not given.

    Returns
    -------
    (n,) bool
    """
    tree = cKDTree(other.xyz) if tree is None else tree
    far = np.flatnonzero(
        tree.query(cloud.xyz, k=1, workers=-1)[0] > morph.hidden_spacings * spacing
    )
    hidden = np.zeros(len(cloud), dtype=bool)
    if len(far):
        hidden[far] = surface_behind(
            cloud.xyz[far],
            cloud.normals[far],
            tree,
            spacing,
            None if other.camera is None else other.camera.position,
            toward=True,
        )
    return hidden


def field_start(
    extra: PointCloud,
    source: PointCloud,
    start: NDArray[np.float64],
    match: MatchConfig,
    morph: MorphConfig,
    spacing: float,
) -> NDArray[np.float64]:
    """Where target-only points start (u=0), given where the field around them puts them.

    Those the source's own surface hides from its sensor (the inside of a mouth that
    opens) wait where they are and are uncovered, but only when that surface is more
    than ``morph.hidden_spacings`` away: skin that moved a little behind the source's
    surface (lips pressed back) rides like the rest. A start more than
    ``morph.lift_spacings`` off the source's surface (along the nearest source
    point's normal) is wrong (the field around the point did not follow it, e.g.
    skin sliding sideways): such a point starts straight "above" itself on the
    source surface instead (:func:`~facecloud.local.landing.local_map` with its own
    place as the guess), when that move is at most twice the field's own plus 3
    spacings (a longer one reached a far, wrong part of the source).

    Parameters
    ----------
    extra : PointCloud
        The target-only points (e), with normals, in the source's head frame.
    source : PointCloud
        The source, same frame, with normals.
    start : (e, 3) float64
        Where the field around them puts them at u=0 (not modified).
    match : MatchConfig
        The correspondence settings of the re-landing.
    morph : MorphConfig
        ``hidden_spacings``, ``lift_spacings`` and eq. 3's ``h``.
    spacing : float
        The unit of the thresholds (the target's median spacing).

    Returns
    -------
    (e, 3) float64
        The starts, a new array.
    """
    tree = cKDTree(source.xyz)
    hidden = hidden_by(extra, source, spacing, morph, tree)
    start = np.where(hidden[:, None], extra.xyz, start)
    j = tree.query(start, k=1, workers=-1)[1]
    off = np.abs(np.einsum("nd,nd->n", start - source.xyz[j], source.normals[j]))
    lift = np.flatnonzero(~hidden & (off > morph.lift_spacings * spacing))
    if len(lift):
        back = local_map(
            extra.select(lift),
            source,
            match,
            morph.h,
            guess=extra.xyz[lift],
            search=TargetSearch(spacing),
        )
        reach = np.linalg.norm(extra.xyz[lift] - start[lift], axis=1)
        ok = np.linalg.norm(back.d_xyz, axis=1) <= 2.0 * reach + 3.0 * spacing
        start[lift[ok]] = extra.xyz[lift[ok]] + back.d_xyz[ok]
    return start


def vanishing(
    landed: NDArray[np.float64],
    target: PointCloud,
    spacing: float,
    morph: MorphConfig,
    tree: cKDTree | None = None,
) -> NDArray[np.bool_] | None:
    """True for the points whose landing at u=1 lies farther than
    ``morph.fade_spacings * spacing`` from every point of ``target``; None when fades
    are off (``morph.fade_spacings <= 0``).

    Parameters
    ----------
    landed : (n, 3) float64
        Where the points land (the source's on the target, or the target's on the
        source for :func:`backward`), in ``target``'s frame.
    target : PointCloud
        The cloud landed on.
    spacing : float
        The unit of ``fade_spacings``.
    morph : MorphConfig
        ``fade_spacings``.
    tree : scipy.spatial.cKDTree, optional
        A k-d tree of ``target.xyz``; built when not given.

    Returns
    -------
    (n,) bool or None
    """
    if morph.fade_spacings <= 0:
        return None
    tree = cKDTree(target.xyz) if tree is None else tree
    d, _ = tree.query(landed, k=1, workers=-1)
    return d > morph.fade_spacings * spacing
