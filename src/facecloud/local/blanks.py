"""No blanks: the target points no source point reaches join the frames (paper Figure 2).

The paper's correct corresponding points keep the source from tearing; what
the source never covers at t=1 (skin only the target saw, a mouth that opens)
would still be a blank. :func:`target_only` finds those target points (no
landed source point within ``MorphConfig.blank_spacings``) and where each
starts at t=0, so that they move backward along the local motion and arrive at
their own place at t=1. They fade in, and :func:`vanishing` says which source
points fade out: those whose landing at t=1 has no target surface nearby
(the target has a hole there), so that the frame at every keyframe time shows
only that keyframe's surface. With the cross-fade (``every=True``) every target
point joins, moving backward the same way (:meth:`facecloud.interpolation.Segment.join`
swaps the two scans place by place).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud
from facecloud.config import MatchConfig, MorphConfig
from facecloud.local.landing import LocalMap, local_map, surface_behind

__all__ = ["TargetOnly", "field_start", "target_only", "vanishing"]


@dataclass(frozen=True)
class TargetOnly:
    """Target points that join a segment, as eq. 2 increments from their start (source's head frame).

    xyz0, normals0 : (e, 3) where they are at u=0; d_xyz, d_normals : (e, 3)
    so that ``xyz0 + d_xyz`` is their own place (u=1). colors0, d_colors :
    (e, 3) or None. weight : (e,) confidence in [0, 1]. index : (e,) the
    points' indices in the target.
    """

    xyz0: NDArray[np.float64]
    d_xyz: NDArray[np.float64]
    normals0: NDArray[np.float64]
    d_normals: NDArray[np.float64]
    colors0: NDArray[np.float64] | None
    d_colors: NDArray[np.float64] | None
    weight: NDArray[np.float64]
    index: NDArray[np.intp]
    uncovered: NDArray[np.bool_]


def target_only(
    source: PointCloud,
    target: PointCloud,
    forward: LocalMap,
    landed: NDArray[np.float64],
    match: MatchConfig,
    morph: MorphConfig,
    spacing: float,
    every: bool = False,
) -> TargetOnly | None:
    """The target points no landed source point covers, and their start; None when there are none.

    ``source`` and ``target`` in the source's head frame, with normals (colours
    on both or neither); ``forward`` the source's local motion and ``landed``
    (n, 3) where each source point is at u=1 (normalised weights).
    ``spacing``: the target's median spacing. ``morph.extras`` says where they
    start: ``"field"`` moved back by the motion of the landed source points
    around them (see :func:`field_start`), ``"project"`` straight "above"
    themselves on the source surface. ``every``: take every target point but
    those within 0.05 spacings of a landed source point (the same point: a scan
    morphed with itself adds none); the covered ones start with the colour and
    normal of the source surface at their start (inverse-distance mean of the 4
    nearest source points), the uncovered ones with their own.
    """
    landed_tree = cKDTree(landed)
    d, _ = landed_tree.query(target.xyz, k=1, workers=-1)
    blank = d > morph.blank_spacings * spacing
    uncovered = np.flatnonzero(d > 0.05 * spacing if every else blank)
    if not len(uncovered):
        return None
    extra = target.select(uncovered)
    if morph.extras == "field":
        # they ride backward with the motion of the surface around them: the
        # displacement of the nearest landed source points (inverse-distance mean)
        dist, nb = landed_tree.query(extra.xyz, k=min(8, len(landed)), workers=-1)
        dist, nb = dist.reshape(len(extra), -1), nb.reshape(len(extra), -1)
        w_nb = 1.0 / np.maximum(dist, 1e-3 * spacing)
        w_nb /= w_nb.sum(axis=1, keepdims=True)
        start = extra.xyz - np.einsum("nk,nkd->nd", w_nb, (landed - source.xyz)[nb])
        start = field_start(extra, source, start, match, morph, spacing)
        n_start = extra.normals
        c_start = extra.colors
        w_extra = 0.5 * np.einsum("nk,nk->n", w_nb, forward.weight[nb])
    else:
        # they start straight "above" themselves on the source surface: each keeps its
        # tangential position and is snapped onto the source's local tangent plane
        back = local_map(extra, source, match, morph.h, guess=extra.xyz, spacing=spacing)
        start = extra.xyz + back.d_xyz
        n_start = extra.normals + back.d_normals
        n_start /= np.maximum(np.linalg.norm(n_start, axis=1, keepdims=True), 1e-12)
        c_start = None if source.colors is None else extra.colors + back.d_colors
        w_extra = back.weight
    with_colors = source.colors is not None
    covered = ~blank[uncovered]
    if every and morph.extras == "field" and covered.any():
        # skin both scans see starts as the source's surface there, and turns into its own
        k, at = min(4, len(source)), start[covered]
        dist, nb = cKDTree(source.xyz).query(at, k=k, workers=-1)
        dist, nb = dist.reshape(len(at), k), nb.reshape(len(at), k)
        w_s = 1.0 / np.maximum(dist, 1e-3 * spacing)
        w_s /= w_s.sum(axis=1, keepdims=True)
        n_start = n_start.copy()
        n_cov = np.einsum("nk,nkd->nd", w_s, source.normals[nb])
        n_cov /= np.maximum(np.linalg.norm(n_cov, axis=1, keepdims=True), 1e-12)
        n_start[covered] = n_cov
        if with_colors:
            c_start = c_start.copy()
            c_start[covered] = np.einsum("nk,nkd->nd", w_s, source.colors[nb])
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
        uncovered=~covered,
    )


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
    ``morph.lift_spacings`` off the source's surface is wrong (the field around the
    point did not follow it, e.g. skin sliding sideways): such a point starts straight
    "above" itself on the source surface instead, as with ``morph.extras = "project"``,
    when that move is at most twice the field's own plus 3 spacings (a longer one
    reached a far, wrong part of the source).
    """
    tree = cKDTree(source.xyz)
    # only points farther than hidden_spacings from the source surface can wait hidden;
    # toward the sensor: its position when known, else along the normals (which face it)
    far = np.flatnonzero(
        tree.query(extra.xyz, k=1, workers=-1)[0] > morph.hidden_spacings * spacing
    )
    hidden = np.zeros(len(extra), dtype=bool)
    if len(far):
        hidden[far] = surface_behind(
            extra.xyz[far],
            extra.normals[far],
            tree,
            spacing,
            None if source.camera is None else source.camera.position,
            toward=True,
        )
    start = np.where(hidden[:, None], extra.xyz, start)
    j = tree.query(start, k=1, workers=-1)[1]
    off = np.abs(np.einsum("nd,nd->n", start - source.xyz[j], source.normals[j]))
    lift = np.flatnonzero(~hidden & (off > morph.lift_spacings * spacing))
    if len(lift):
        back = local_map(
            extra.select(lift), source, match, morph.h, guess=extra.xyz[lift], spacing=spacing
        )
        reach = np.linalg.norm(extra.xyz[lift] - start[lift], axis=1)
        ok = np.linalg.norm(back.d_xyz, axis=1) <= 2.0 * reach + 3.0 * spacing
        start[lift[ok]] = extra.xyz[lift[ok]] + back.d_xyz[ok]
    return start


def vanishing(
    landed: NDArray[np.float64], target: PointCloud, spacing: float, morph: MorphConfig
) -> NDArray[np.bool_] | None:
    """(n,) True for the source points whose landing (n, 3) at u=1 lies farther than
    ``morph.fade_spacings * spacing`` from every target point; None when fades are off."""
    if morph.fade_spacings <= 0:
        return None
    d, _ = cKDTree(target.xyz).query(landed, k=1, workers=-1)
    return d > morph.fade_spacings * spacing
