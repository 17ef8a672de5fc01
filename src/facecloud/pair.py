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

from facecloud.cloud import as_rng, surfel_radii
from facecloud.config import Config
from facecloud.global_motion import global_motion
from facecloud.keyframe import Prepared
from facecloud.local import local_motion
from facecloud.local.blanks import backward, target_only, vanishing
from facecloud.local.context import Pair
from facecloud.local.crossfade import digest
from facecloud.local.crossfade import swap as crossfade_swap
from facecloud.local.motion import both_ways
from facecloud.local.pairing import Landmarks
from facecloud.local.search import KDTreeIndex
from facecloud.registration.head import HeadAndTorso
from facecloud.segment import Articulation, Segment

__all__ = ["segment"]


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
    held still), and the two scans swap place by place. A scan morphed with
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
        extra = backward(pair, bwd, back, landed)
        tgt_tree = pair.target.index.tree
    else:
        fwd, landed = local_motion(pair)
        extra = target_only(pair, fwd, landed)
    src, spacing = pair.source.cloud, pair.target.spacing
    swap = radius = None
    with ThreadPoolExecutor(max_workers=1) as pool:  # beside this thread
        vanish = pool.submit(vanishing, landed, pair.target.cloud, spacing, mc, tgt_tree)
        if mc.crossfade:
            radius = pool.submit(_radii, source, target, extra)
            swap = crossfade_swap(src, landed, extra, spacing, mc.blank_spacings)
        seg = Segment.join(src, fwd, extra, T, vanish.result(), swap, mc)
        if motion is not None and motion.articulated:
            seg = replace(seg, articulation=_articulation(motion, extra))
        if not mc.crossfade:
            return seg
        return replace(seg, radius=radius.result())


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


def _radii(source: Prepared, target: Prepared, extra) -> NDArray[np.float64]:
    """Each point's splat radius in its own scan: the source's, then ``extra``'s (the
    target points that join)."""
    r = [surfel_radii(source.cloud.xyz, neighbours=source.neighbours)]
    if extra is not None:
        r.append(surfel_radii(target.cloud.xyz, neighbours=target.neighbours)[extra.index])
    return np.concatenate(r)
