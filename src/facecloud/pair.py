"""Stages 5-6 of one keyframe pair: prepared clouds -> a :class:`~facecloud.segment.Segment`.

:func:`segment` works in the source's head frame (the target moved there by the global
motion's inverse): the local motion (:func:`facecloud.local.local_motion`, or both ways
with the cross-fade), the target points that join (:mod:`facecloud.local.blanks`), the
cross-fade's swap (:mod:`facecloud.local.crossfade`) and the torso's articulation.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import as_rng, splat_radii
from facecloud.config import Config
from facecloud.global_motion import global_motion
from facecloud.keyframe import Prepared
from facecloud.local import local_motion
from facecloud.local.blanks import (
    TargetOnly,
    backward,
    behind_new_surface,
    carried,
    cover_distance,
    hold,
    nearest_landings,
    target_only,
    vanishing,
    waiting,
)
from facecloud.local.context import Pair
from facecloud.local.crossfade import digest
from facecloud.local.crossfade import swap as crossfade_swap
from facecloud.local.motion import both_ways
from facecloud.local.pairing import Landmarks
from facecloud.local.search import KDTreeIndex
from facecloud.registration.head import HeadAndTorso
from facecloud.segment import Articulation, Segment

__all__ = ["STRETCH_CAP", "segment", "stretched_radii"]

STRETCH_CAP = 3.0
"""The most a splat grows with the stretch of its neighbourhood (:func:`stretched_radii`).
Chosen on the tuning part of ``benchmarks/bench_real.py``'s ten people (the speckle of
frames at t = 0.5); see docs/experiments/frames-faithful.md."""

STRETCH_NEIGHBOURS = 8
"""Neighbours in a point's own scan whose distances measure its stretch."""


def segment(
    source: Prepared,
    target: Prepared,
    config: Config | None = None,
    T_target_source: ArrayLike | None = None,
    rng: np.random.Generator | int | None = None,
    landmarks: tuple[Landmarks, Landmarks] | None = None,
    *,
    force: bool = False,
    what: str = "source and target",
) -> Segment:
    """One prepared keyframe pair -> a :class:`~facecloud.segment.Segment`.

    Local motion and blanks are computed in the source's head frame (the target moved
    there by ``T_target_source``'s inverse: :meth:`Pair.in_head_frame
    <facecloud.local.context.Pair.in_head_frame>`).

    With the cross-fade (``[morph] crossfade``) the pair is computed in one order
    whichever way it is asked for (the keyframe with more points as the source, a tie
    to the first by :func:`~facecloud.local.crossfade.digest`) and the other order is
    that segment reversed (:meth:`~facecloud.segment.Segment.reversed`): B -> A is
    A -> B run backward, frame for frame (beyond the paper). The motion is estimated both
    ways (:func:`facecloud.local.motion.both_ways`): the source's points move
    along the forward motion, every target point backward along its own
    (:func:`facecloud.local.blanks.backward`; those the source's surface hides,
    held still); where the forward motion covers a target point, the point starts half-way
    between its own backward landing and the forward motion's inverse, with the colour of
    the source's skin that lands on it (:func:`facecloud.local.blanks.carried`), and the
    two scans swap place by place. A scan morphed with
    itself (the same points) joins only blanks, as without the cross-fade.

    Parameters
    ----------
    source, target : Prepared
        The prepared pair (:class:`~facecloud.keyframe.Prepared`: clouds with normals,
        each in its own frame, mm; their k-NN graphs, reused instead of searched again,
        or None). Their colour landmarks are not read: see ``landmarks``.
    config : Config, optional
        Default ``Config()``; its ``registration``, ``match``, ``landmarks`` and ``morph``
        sections are used.
    T_target_source : (4, 4) array_like, optional
        The global motion (source's frame -> target's), aligned here
        (:func:`~facecloud.global_motion.global_motion`) when not given.
    rng : numpy.random.Generator or int, optional
        Drives the random parts of registration and local motion.
    landmarks : (Landmarks, Landmarks), optional
        (source's, target's), each in its own cloud's frame: from a file, or from colour
        (:class:`~facecloud.local.colour.ColourLandmarks`, which also start the rigid
        stage); :func:`facecloud.local.pairing.pair_landmarks` makes them.
    force, what
        As for :func:`~facecloud.global_motion.global_motion` (when it aligns).

    Returns
    -------
    Segment
        The source's points first, then the joined target points; in the source's head
        frame, with ``T_target_source``, the fade and the swap (cross-fade), the torso's
        :class:`~facecloud.segment.Articulation` when the motion is articulated, and each
        point's splat radius (cross-fade only).

    Raises
    ------
    AlignmentError, DegenerateError
        As for :func:`~facecloud.global_motion.global_motion` (only when
        ``T_target_source`` is not given).
    """
    config = config or Config()
    mc = config.morph
    digests = digest(source.cloud), digest(target.cloud)
    same = digests[0] == digests[1]  # a scan morphed with itself
    if mc.crossfade and _second(source, target, digests):  # one motion for both directions
        back = segment(
            target,
            source,
            config,
            None if T_target_source is None else np.linalg.inv(T_target_source),
            rng,
            None if landmarks is None else (landmarks[1], landmarks[0]),
            force=force,
            what=what,
        )
        return back.reversed()
    neighbours = source.neighbours, target.neighbours
    motion = None
    if T_target_source is None:
        motion = global_motion(
            source.cloud,
            target.cloud,
            config,
            as_rng(rng),
            landmarks,
            force=force,
            what=what,
            neighbours=neighbours,
            faces=(source.landmarks, target.landmarks),
        )
    T = motion.T_target_source if motion is not None else np.asarray(T_target_source, float)
    pair = Pair.in_head_frame(
        source.cloud, target.cloud, T, config, rng, landmarks, neighbours, motion
    )
    tgt_tree = None
    if mc.crossfade and not same:  # both scans' points, each moving along its own motion
        with ThreadPoolExecutor(max_workers=2) as pool:  # one index each, for every stage
            clouds = pair.source.cloud.xyz, pair.target.cloud.xyz
            pair = pair.indexed(tuple(pool.map(KDTreeIndex, clouds)))
        (fwd, landed), (bwd, back) = both_ways(pair)
        # skin behind surface only the target shows (a hand come in) stays and fades, and
        # so does surface only the source shows behind the target's (inside a mouth)
        nearest = nearest_landings(landed, pair.target.cloud)  # for the cover and the carry
        cover = nearest[0][:, 0]
        src, tgt, spacing = pair.source.cloud, pair.target.cloud, pair.target.spacing
        held = behind_new_surface(src, tgt, landed, spacing, mc, cover)
        away = cover_distance(back, src)
        held |= waiting(src, tgt, landed, away, spacing, mc, pair.target.index.tree)
        if held.any():
            fwd, landed, cover = hold(fwd, held), np.where(held[:, None], src.xyz, landed), None
            nearest = None
        fwd_carries = carried(
            src, landed, ~held, tgt, spacing, mc.blank_spacings, pair.source.index.tree, nearest
        )
        if fwd_carries is not None:  # one motion: where the forward motion's skin starts
            at = fwd_carries.where[:, None]
            back = np.where(at, 0.5 * (back + fwd_carries.start), back)
            bwd = replace(bwd, d_xyz=back - tgt.xyz)
            if fwd_carries.colors is not None and bwd.d_colors is not None:
                bwd = replace(
                    bwd, d_colors=np.where(at, fwd_carries.colors - tgt.colors, bwd.d_colors)
                )
        extra = backward(pair, bwd, back, landed, cover)
        tgt_tree = pair.target.index.tree
    else:
        fwd, landed = local_motion(pair)
        extra = target_only(pair, fwd, landed)
    src, spacing = pair.source.cloud, pair.target.spacing
    swap = radius = None
    with ThreadPoolExecutor(max_workers=1) as pool:  # beside this thread
        vanish = pool.submit(vanishing, landed, pair.target.cloud, spacing, mc, tgt_tree)
        if mc.crossfade:
            radius = pool.submit(_radii, source, target, fwd, extra)
            swap = crossfade_swap(src, landed, extra, spacing, mc.blank_spacings)
        seg = Segment.join(src, fwd, extra, T, vanish.result(), swap, mc)
        if motion is not None and motion.articulated:
            seg = replace(seg, articulation=_articulation(motion, extra))
        if not mc.crossfade:
            return seg
        r0, d_r = radius.result()
        return replace(seg, radius=r0, d_radius=d_r)


def _second(source: Prepared, target: Prepared, digests: tuple[bytes, bytes]) -> bool:
    """Whether :func:`segment` computes the pair the other way round: the keyframe with
    more points is the source, a tie goes to the first by digest. The count decides where
    it can, so that a scan whose coordinates changed by a rounding (mm to m and back)
    keeps its role."""
    n_source, n_target = len(source.cloud), len(target.cloud)
    return n_target > n_source or (n_target == n_source and digests[1] < digests[0])


def _articulation(motion: HeadAndTorso, extra) -> Articulation:
    """The segment's :class:`~facecloud.segment.Articulation`: the torso's motion
    relative to the head's and the torso share of the source's points, then of ``extra``'s
    (the joined target points)."""
    D = np.linalg.inv(motion.head.T_target_source) @ motion.torso.T_target_source
    shares = [1.0 - motion.source_weight]
    if extra is not None:
        shares.append(1.0 - motion.target_weight[extra.index])
    return Articulation(D, np.concatenate(shares))


def stretched_radii(
    start: NDArray[np.float64],
    end: NDArray[np.float64],
    n_source: int,
    radius: NDArray[np.float64],
    neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] = (None, None),
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each point's splat radius along a cross-fade's segment: its own scan's at its own
    keyframe, grown toward the other's with the stretch of its neighbourhood.

    A point's stretch is the distance to the farthest of its :data:`STRETCH_NEIGHBOURS`
    nearest neighbours of its own scan at the other keyframe's time over the same at its
    own (the source's rows: u = 1 over u = 0; the target's: u = 0 over u = 1; positions
    ``xyz0 + u d_xyz``, the rigid motion and the torso's articulation left out), clipped
    to ``[1, STRETCH_CAP]``: the farthest, so that along a tear (the motion parting two
    pieces of one scan) the points of both edges grow, though most of their neighbours
    stay on their own side. The radius goes linearly from ``r`` at the point's own time
    to ``r`` times its stretch at the other's. A distance between two points on straight
    paths is convex in ``u`` (and so is the largest of several), so at every ``u`` between
    the radius grows at least as the neighbourhood does (capped): splats the motion
    spreads apart still meet, and at each keyframe time the shown points keep their own
    scan's radii.

    Parameters
    ----------
    start, end : (m, 3) float64
        A segment's rows at u = 0 and u = 1 (``xyz0``, ``xyz0 + d_xyz``): ``n_source``
        source points, then every target point in the target's order (the cross-fade's).
    n_source : int
        How many rows are the source's.
    radius : (m,) float64
        Each row's radius in its own scan (:func:`facecloud.cloud.splat_radii`).
    neighbours : (graph or None, graph or None)
        The source's and the target's k-NN graphs (``(n, >= 9)`` and ``(m - n, >= 9)``
        intp, the point itself first); searched when None or of another shape.

    Returns
    -------
    radius0 : (m,) float64
        The radii at u = 0.
    d_radius : (m,) float64
        Their increments to u = 1.
    """
    n, m = n_source, len(start)
    x0, x1 = np.asarray(start, dtype=np.float64), np.asarray(end, dtype=np.float64)
    grow = np.ones(m)
    for lo, hi, graph, own, other in ((0, n, neighbours[0], x0, x1), (n, m, neighbours[1], x1, x0)):
        a, b = own[lo:hi], other[lo:hi]
        k = min(STRETCH_NEIGHBOURS, len(a) - 1)
        if k < 1:
            continue
        if graph is None or graph.shape[0] != len(a) or graph.shape[1] < k + 1:
            graph = cKDTree(a).query(a, k=k + 1, workers=-1)[1]
        coords = np.ascontiguousarray(a.T), np.ascontiguousarray(b.T)  # (3, rows) each
        step = 1 << 18  # rows at a time: (rows, k) temporaries of ~16 MB
        for c in range(0, len(a), step):
            nb = graph[c : c + step, 1 : k + 1]
            d_own, d_other = (_farthest_distance(x, nb, c) for x in coords)
            ratio = d_other / np.maximum(d_own, 1e-12)
            grow[lo + c : lo + c + len(nb)] = np.clip(ratio, 1.0, STRETCH_CAP)
    r = np.asarray(radius, dtype=np.float64)
    source = np.arange(m) < n
    d_radius = np.where(source, 1.0, -1.0) * r * (grow - 1.0)
    return np.where(source, r, r * grow), d_radius


def _farthest_distance(
    coords: NDArray[np.float64], nb: NDArray[np.intp], first: int = 0
) -> NDArray[np.float64]:
    """(r,) the distance from each of the points ``first .. first + r`` of ``coords`` (3, n:
    the points' x, y and z rows) to the farthest of its neighbours ``nb`` (r, k) (indices
    into the points), one coordinate at a time."""
    d2 = np.zeros(nb.shape)
    for x in coords:
        t = x[nb]
        t -= x[first : first + len(nb), None]
        t *= t
        d2 += t
    return np.sqrt(d2.max(axis=1))


def _radii(
    source: Prepared, target: Prepared, forward, extra: TargetOnly | None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The cross-fade's splat radii at u = 0 and their increments (:func:`stretched_radii`):
    each point's in its own scan, the source's, then ``extra``'s (the target points that
    join: every one with the cross-fade, the uncovered ones for a scan morphed with itself)."""
    src = source.cloud.xyz
    r = [splat_radii(source.cloud, neighbours=source.neighbours)]
    start, end = [src], [src + forward.d_xyz]
    graph = None
    if extra is not None:
        r.append(splat_radii(target.cloud, neighbours=target.neighbours)[extra.index])
        start.append(extra.xyz0)
        end.append(extra.xyz0 + extra.d_xyz)
        if len(extra.index) == len(target.cloud):  # every target point, in order
            graph = target.neighbours
    r, start, end = (np.concatenate(a) for a in (r, start, end))
    return stretched_radii(start, end, len(src), r, (source.neighbours, graph))
