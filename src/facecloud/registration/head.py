"""The head apart from the shoulders: two rigid motions, blended across the neck.

On a head-and-shoulders scan a head that turns or tilts leaves the shoulders where they
were, and one rigid motion cannot fit both. :func:`head_and_torso` fits each its own
(eq. 1, :func:`~facecloud.registration.align`):

* the **head** (:func:`head_weight` >= 0.5: the points above the narrowest width band
  between the nose tip and the shoulders, in the sensor frame) onto the target's head and
  neck (weight above 0), first start its centroid on the target head's centroid; then
  again from the inverse of the target's head fitted onto the source's, and the pose with
  the higher :func:`~facecloud.registration.result.seen_fitness` is kept; with ``[registration]
  head_turns``, colour on both scans and a fitness below ``TURNS_BELOW_FITNESS``, the
  head-turn starts too (``_turned``: a face seen
  from the front settles on a head turned 45-60 deg's cheek from the first two); then, where
  the colour face mesh lifted on either scan and that fit covers less than
  ``FACE_BELOW_FITNESS`` of the head, refined on the face where that fits the face better
  (``_on_face``: the hair and outline of a turned head slide like a sphere). The refined pose is the face's global motion
  ``T_target_source``, the one the frames interpolate rigidly (eq. 1); the head's own fit is
  the one its reliability is judged on (:attr:`HeadAndTorso.evidence`), over the head or,
  where the face was fitted and fits better, over the face at the pose the frames use
  (:attr:`HeadAndTorso.seen`: long hair, which the sensor measures in holes, lowers the
  head's fitness, not the skin's);
* the **torso** (the other points) onto the target's torso, first start the identity (a
  torso the sensor saw in one place), then the head's motion (a sensor that moved).

:class:`HeadAndTorso` blends them with each point's head weight, 1 on the head and 0 on the
torso through a smoothstep ``BLEND_BANDS`` bands wide about the neck's cut, as linear blend
skinning does: :meth:`HeadAndTorso.starts` moves each scan's points, in the source's head
frame, to where the torso's motion relative to the head's puts them, the start the local
motion searches from (beyond the paper: its global motion is one rigid motion).

A scan without a camera, or without shoulders in view (no band ``SHOULDER_RATIO`` times
wider than the narrowest above it), is all head: the motion is the whole cloud's, as
:func:`~facecloud.registration.align` returns it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud, median_spacing
from facecloud.config import RegistrationConfig
from facecloud.registration.result import (
    RegistrationResult,
    judged_fitness,
    rescored,
    seen_fitness,
    unreliable,
)
from facecloud.registration.starts import align
from facecloud.registration.target import PreparedTarget, prepare_target

__all__ = ["HeadAndTorso", "head_and_torso", "head_of", "head_weight"]

SHOULDER_RATIO = 1.5
"""a band this much wider than the narrowest band above it is the shoulders"""
BAND_SPACINGS = 3.0
"""height of the row bands the width is measured over, in the cloud's median spacings"""
BLEND_BANDS = 4.0
"""width of the head weight's ramp from 1 to 0 about the neck's cut, in bands"""
MIN_PART = 200
"""a head or torso of fewer points is not fitted on its own"""
SAMPLE = 4000
"""about this many points (an even subsample) find the nose tip's row"""
TURNS_BELOW_FITNESS = 0.7
"""with ``head_turns``, the head-turn starts are tried only when the head's fit has a fitness
below this: a face laid on a turned head's cheek fits 0.47-0.56 of the head's points (the ten
RAP3DF people's tuning part), and above 0.6 the starts moved no pose by more than 0.3 deg"""
FACE_SPACINGS = 3.0
"""the face the head's pose is refined on: the source's head points within this many of its
median spacings of the face's points (the colour face mesh lifted on the source)"""
FACE_BELOW_FITNESS = 0.8
"""the head's pose is refined on the face only when its fitness over the head is below this:
above it the face moved no pose of the ten RAP3DF people's tuning part by more than 1.6 deg
(nor the synthetic scans': 0.04 deg), below it by up to 26 deg (a 44 deg turn fitted at 22)"""
FACE_GAIN = 0.02
"""the pose refined on the face is kept only when it fits the face better: its seen fitness over
the face points at least this much above the head's pose's (the tuning part: the turns the head
fit at half 0.09-0.22 above, the pairs whose pose moved without a better face 0.00-0.01, and
those moved the neck's blend into white pixels at t = 0.5)"""
FACE_SEEN_SHARE = 0.9
"""the pose refined on the face is kept only with at least this share of the head's pose's
seen fitness over the head (a face region too small to hold the pose turns it away)"""
TURN_FITNESS_SHARE = 0.9
"""with ``head_turns``, a head-turn start's pose is kept only with at least this share of the
pose it replaces' fitness (a pose that hides the head from the target's sensor sees little)"""


def head_weight(cloud: PointCloud, spacing: float | None = None) -> NDArray[np.float64] | None:
    """Each point's share of the head's motion, (n,) float64 in [0, 1]; None: all head.

    The width of a band is the spread (5th to 95th percentile) of the sensor-frame x
    over its points; bands of ``BAND_SPACINGS`` spacings run from the nose tip's row
    (:func:`~facecloud.preprocess.region.face_centre`) down. The shoulders begin at the
    first band wider than ``SHOULDER_RATIO`` times the narrowest band above it; the neck
    is that narrowest band and its middle row the cut. The weight is a smoothstep of the
    sensor-frame row, 1 above ``cut - BLEND_BANDS / 2`` bands and 0 below ``cut +
    BLEND_BANDS / 2`` (image rows run down the body); 0.5 at the cut. The nose tip comes
    from an even subsample of about ``SAMPLE`` points.

    Parameters
    ----------
    cloud : PointCloud
        A prepared scan in its own frame; its ``camera`` gives the sensor frame.
    spacing : float, optional
        The cloud's median spacing (cloud unit); estimated when not given
        (:func:`~facecloud.cloud.median_spacing`).

    Returns
    -------
    (n,) float64 or None
        In [0, 1], 1 on the head; None without a camera, with fewer than 100 points, or
        with no band that wide (all head).
    """
    from facecloud.preprocess.region import face_centre

    n = len(cloud)
    if cloud.camera is None or n < 100:
        return None
    # the nose tip from an even subsample: its precision (a few mm) is well within a
    # band, at a fraction of the cost of every point's neighbours
    few = cloud.select(np.arange(0, n, max(1, n // SAMPLE)))
    if spacing is None:
        spacing = median_spacing(cloud.xyz)
    T = np.linalg.inv(cloud.camera.T_cloud_camera)
    rows = cloud.xyz @ T[1, :3] + T[1, 3]  # sensor-frame y: down the image
    y0 = float(face_centre(few) @ T[1, :3] + T[1, 3])
    band = BAND_SPACINGS * spacing
    x = cloud.xyz @ T[0, :3]
    idx = np.floor((rows - y0) / band).astype(np.int64)
    narrowest, neck = np.inf, None
    for b in range(0, int(idx.max()) + 1):
        xb = x[idx == b]
        if len(xb) < 10:
            continue
        lo, hi = np.percentile(xb, [5, 95])
        width = hi - lo
        if width > SHOULDER_RATIO * narrowest:
            break
        if width < narrowest:
            narrowest, neck = width, b
    else:
        return None
    cut = y0 + (neck + 0.5) * band
    half = 0.5 * BLEND_BANDS * band
    s = np.clip((cut + half - rows) / (2.0 * half), 0.0, 1.0)
    return s * s * (3.0 - 2.0 * s)


def head_of(cloud: PointCloud, spacing: float | None = None) -> NDArray[np.intp]:
    """The head's points: :func:`head_weight` >= 0.5.

    Parameters
    ----------
    cloud, spacing
        As for :func:`head_weight`.

    Returns
    -------
    (m,) intp
        Ascending indices into ``cloud``; every point when the cloud is all head.
    """
    w = head_weight(cloud, spacing)
    if w is None:
        return np.arange(len(cloud), dtype=np.intp)
    return np.flatnonzero(w >= 0.5).astype(np.intp)


@dataclass(frozen=True, eq=False)
class HeadAndTorso:
    """The global motion of a head-and-shoulders pair.

    Attributes
    ----------
    head : RegistrationResult
        The head's motion ``T_target_source`` (source frame -> target frame), refined on
        the face where a face is known (:func:`head_and_torso`'s ``faces``); the whole
        cloud's when either scan is all head.
    torso : RegistrationResult or None
        The torso's motion, fitted on the torsos alone; None when either scan is all head
        or the torso's fit is unreliable (the torso then moves with the head).
    source_weight, target_weight : (n,), (m,) float64 or None
        :func:`head_weight` of each scan (None: all head).
    seen : float or None
        :func:`~facecloud.registration.result.judged_fitness` of :attr:`evidence`: with
        colour on both scans and its fitness below ``min_fitness``, its fitness over the
        head points the target's sensor sees, or over the face at :attr:`head`'s pose where
        the face was fitted and fits better, what the motion is judged on then; else None.
    judged : RegistrationResult or None
        The head's own fit when ``head`` is its pose refined on the face; None: ``head``.
    """

    head: RegistrationResult
    torso: RegistrationResult | None = None
    source_weight: NDArray[np.float64] | None = None
    target_weight: NDArray[np.float64] | None = None
    seen: float | None = None
    judged: RegistrationResult | None = None

    @property
    def evidence(self) -> RegistrationResult:
        """The fit the motion's reliability is judged on: the head's best rigid fit over the
        head (:attr:`judged`, else :attr:`head`), so that refining the pose on the face
        changes where the head goes, not whether the scans show one face."""
        return self.judged if self.judged is not None else self.head

    @property
    def T_target_source(self) -> NDArray[np.float64]:
        """(4, 4) the head's motion: the face's global motion."""
        return self.head.T_target_source

    @property
    def articulated(self) -> bool:
        """True when the torso has a motion of its own."""
        return self.torso is not None

    def starts(
        self, source: PointCloud, target: PointCloud
    ) -> tuple[PointCloud | None, PointCloud | None]:
        """Where the local motion starts each scan from, both in the source's head frame.

        ``source``: the source scan (its own frame, which is the source's head frame);
        ``target``: the target scan moved into the source's head frame
        (``T_target_source``'s inverse applied). Each point moves by the torso's motion
        relative to the head's, ``D = T_head^-1 T_torso`` (the target's by ``D^-1``),
        in proportion to its torso weight ``1 - w``: ``x + (1 - w) (D x - x)``; normals
        the same way, renormalised.

        Parameters
        ----------
        source : PointCloud
            The source scan (its own frame, which is the source's head frame), the
            points :attr:`source_weight` was computed on.
        target : PointCloud
            The target scan moved into the source's head frame (``T_target_source``'s
            inverse applied), the points :attr:`target_weight` was computed on.

        Returns
        -------
        (PointCloud, PointCloud) or (None, None)
            The moved source and target (same points, order and fields otherwise);
            (None, None) when not :attr:`articulated`.
        """
        if self.torso is None:
            return None, None
        D = np.linalg.inv(self.head.T_target_source) @ self.torso.T_target_source
        return (
            _blend(source, self.source_weight, D),
            _blend(target, self.target_weight, np.linalg.inv(D)),
        )


def _blend(cloud: PointCloud, weight: NDArray[np.float64], D: NDArray[np.float64]) -> PointCloud:
    a = (1.0 - weight)[:, None]
    xyz = cloud.xyz + a * (cloud.xyz @ (D[:3, :3] - np.eye(3)).T + D[:3, 3])
    if cloud.normals is None:
        return cloud.replace(xyz=xyz)
    n = cloud.normals + a * (cloud.normals @ (D[:3, :3] - np.eye(3)).T)
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
    return cloud.replace(xyz=xyz, normals=n)


def head_and_torso(
    source: PointCloud,
    target: PointCloud,
    config: RegistrationConfig | None = None,
    *,
    rng: np.random.Generator | int | None = None,
    guesses=(),
    spacings: tuple[float | None, float | None] = (None, None),
    faces: tuple[NDArray[np.float64] | None, NDArray[np.float64] | None] = (None, None),
    head_start: NDArray[np.float64] | None = None,
) -> HeadAndTorso:
    """The head's and the torso's rigid motions of ``source`` onto ``target``.

    Parameters
    ----------
    source, target : PointCloud
        Prepared scans (normals present), each in its own frame.
    config : RegistrationConfig
        The ICP's settings, for both parts.
    rng : Generator, seed or None
        Drives the sampling; the torso's fit draws after the head's.
    guesses : (4, 4) arrays
        Starts of the head's fit tried when its first is not satisfactory (e.g. the colour
        landmarks' Kabsch start).
    spacings : (float or None, float or None)
        The scans' median spacings when known.
    faces : ((k, 3) float64 or None, (l, 3) float64 or None)
        Points of each scan's face in its own frame (the colour face mesh lifted on it,
        :attr:`~facecloud.local.colour.ColourLandmarks.dense`): the head's pose is refined
        on the head points near the source's face, or when the source has none on the
        target's, fitted back (``_on_face``).
    head_start : (4, 4) float64, optional
        Instead of the head's search (``_head``, its restarts and ``guesses``): its pose
        refined from this start on the source's head points near the source's face
        (``faces[0]``; the whole head without one), no restarts (``_from_start``).

    Returns
    -------
    HeadAndTorso
        When either scan is all head (:func:`head_weight` None), or either part has
        fewer than ``MIN_PART`` points, ``align(source, target, config, rng=rng,
        guesses=guesses)`` (refined on the face, the whole cloud its head) as its head
        and no torso. ``seen`` as
        :func:`~facecloud.registration.result.judged_fitness` gives it.

    Raises
    ------
    InputError, DegenerateError
        What :func:`~facecloud.registration.align` raises for the head (the whole cloud).
    """
    from facecloud.cloud import as_rng

    cfg = config or RegistrationConfig()
    gen = as_rng(rng)
    ws, wt = head_weight(source, spacings[0]), head_weight(target, spacings[1])
    parts = None
    if ws is not None and wt is not None:
        hs, ht = ws >= 0.5, wt >= 0.5
        if min(hs.sum(), (~hs).sum(), ht.sum(), (~ht).sum()) >= MIN_PART:
            parts = hs, ht

    if parts is None:
        whole = prepare_target(target, denoise_k=cfg.denoise_k)
        ones = np.ones(len(source)), np.ones(len(target))
        tops = (None, whole)
        started = None
        if head_start is not None:
            started = _from_start(source, whole, faces[0], head_start, cfg, gen, spacings[0])
        if started is not None:
            return HeadAndTorso(
                started, seen=judged_fitness(started, source, target, cfg, whole.tree)
            )
        res = align(source, whole, cfg, rng=gen, guesses=guesses)
        posed, face = _on_face(
            (source, target), ones, tops, faces, res, cfg, gen, spacings, whole.tree
        )
        seen = judged_fitness(res, source, target, cfg, whole.tree, face)
        return HeadAndTorso(posed, seen=seen, judged=None if posed is res else res)
    hs, ht = parts
    from scipy.spatial import cKDTree

    tree = cKDTree(target.xyz)
    head_src = source.select(np.flatnonzero(hs))
    tops = tuple(  # each scan's head and neck, what the other's head is fitted onto
        prepare_target(c.select(np.flatnonzero(w > 0.0)), denoise_k=cfg.denoise_k)
        for c, w in ((source, ws), (target, wt))
    )
    head = None
    if head_start is not None:
        head = _from_start(head_src, tops[1], faces[0], head_start, cfg, gen, spacings[0])
        posed, face = head, None
    if head is None:
        head = _head(source, target, (ws, wt), cfg, gen, guesses, tree, tops)
        posed, face = _on_face(
            (source, target), (ws, wt), tops, faces, head, cfg, gen, spacings, tree
        )
    torso = _torso(source, target, (hs, ht), head, cfg, gen)
    seen = judged_fitness(head, head_src, target, cfg, tree, face)
    return HeadAndTorso(posed, torso, ws, wt, seen, None if posed is head else head)


def _near_face(cloud: PointCloud, face: NDArray[np.float64], spacing: float | None) -> PointCloud:
    """``cloud``'s points within ``FACE_SPACINGS`` spacings (``spacing``, the cloud's median
    when None) of a point of ``face``."""
    from scipy.spatial import cKDTree

    s = spacing if spacing is not None else median_spacing(cloud.xyz)
    d, _ = cKDTree(face).query(cloud.xyz, distance_upper_bound=FACE_SPACINGS * s)
    return cloud.select(np.flatnonzero(np.isfinite(d)))


def _from_start(
    head_src: PointCloud,
    top: PreparedTarget,
    face: NDArray[np.float64] | None,
    start: NDArray[np.float64],
    cfg: RegistrationConfig,
    gen: np.random.Generator,
    spacing: float | None,
) -> RegistrationResult | None:
    """The head's pose refined from ``start`` (eq. 1's coarse and fine stages, no restarts)
    on ``head_src``'s points within ``FACE_SPACINGS`` spacings of ``face`` (all of them
    without a face or with fewer than ``MIN_PART`` near it), onto ``top`` (the target's head
    and neck), then :func:`rescored` over the whole head; None when the fit fails."""
    from facecloud.errors import DegenerateError
    from facecloud.registration.icp import RunFailed
    from facecloud.registration.stages import build_stages

    moving = head_src
    if face is not None and len(face):
        near = _near_face(head_src, face, spacing)
        moving = near if len(near) >= MIN_PART else head_src
    try:
        stages = build_stages(moving, moving.xyz, top, cfg, gen.spawn(1)[0])
        fit = stages.refine(stages.quick(np.asarray(start, dtype=np.float64)).T, 0)
    except (RunFailed, DegenerateError):
        return None
    return rescored(fit, head_src.xyz, top, cfg)


def _head(
    source: PointCloud,
    target: PointCloud,
    weights: tuple[NDArray[np.float64], NDArray[np.float64]],
    cfg: RegistrationConfig,
    gen: np.random.Generator,
    guesses,
    tree,
    tops,
) -> RegistrationResult:
    """The source's head onto the target's head and neck (their weight above 0, so that the
    restarts' turns and principal axes are the head's, not the shoulders'), from head
    centroid on head centroid; then again from the inverse of the target's head fitted onto
    the source's (a head that turned far finds its pose from one side and settles on its
    cheek from the other). The pose with the higher seen fitness wins (``tree``: a
    ``cKDTree`` of ``target.xyz``; ``tops``: the source's and the target's head and neck,
    PreparedTargets)."""
    from facecloud.errors import DegenerateError

    ws, wt = weights
    hs, ht = ws >= 0.5, wt >= 0.5
    top_src, top = tops
    head_src = source.select(np.flatnonzero(hs))
    init = np.eye(4)
    init[:3, 3] = target.xyz[ht].mean(axis=0) - head_src.xyz.mean(axis=0)
    head = align(head_src, top, cfg, init=init, rng=gen, guesses=guesses)
    try:
        head_tgt = target.select(np.flatnonzero(ht))
        back_init = np.eye(4)
        back_init[:3, 3] = source.xyz[hs].mean(axis=0) - head_tgt.xyz.mean(axis=0)
        back = align(head_tgt, top_src, cfg, init=back_init, rng=gen)
        other = align(head_src, top, cfg, init=np.linalg.inv(back.T_target_source), rng=gen)
    except DegenerateError:
        return head
    best = max((head, other), key=lambda r: seen_fitness(r, head_src, target, cfg, tree))
    if (
        cfg.head_turns
        and source.colors is not None
        and target.colors is not None
        and best.fitness < TURNS_BELOW_FITNESS
    ):
        best = _turned(head_src, top, target.xyz[ht], best, cfg, gen, tree, target)
    return best


def _on_face(
    clouds: tuple[PointCloud, PointCloud],
    weights: tuple[NDArray[np.float64], NDArray[np.float64]],
    tops: tuple[PreparedTarget | None, PreparedTarget],
    faces: tuple[NDArray[np.float64] | None, NDArray[np.float64] | None],
    head: RegistrationResult,
    cfg: RegistrationConfig,
    gen: np.random.Generator,
    spacings: tuple[float | None, float | None],
    tree,
) -> tuple[RegistrationResult, float | None]:
    """``head``'s pose refined on the face, judged over the whole head, and how well the
    face fits there.

    Eq. 1's coarse and fine stages (:class:`~facecloud.registration.stages.Stages`, no
    restarts) of the source head's points within ``FACE_SPACINGS`` spacings of the source's
    face onto the target's head and neck, from ``head``'s motion; when the source has no
    face, the target's face onto the source's head and neck from its inverse, inverted.
    Then :func:`rescored` over the source's head onto the target's head and neck. The face
    is the part of the head that turns with it: the hair, ears and outline of a head seen
    turned 40 deg are near a sphere, slide under ICP and pull a fit over the whole head to
    half the turn (RAP3DF 2XUNTVA front -> AAVZ0GL: 22 deg on the head, 44 deg on the
    face).

    ``clouds``: (source, target); ``weights``: their head weights; ``tops``: their head and
    neck as PreparedTargets (the source's None: prepared here when needed); ``tree``: a
    ``cKDTree`` of ``target.xyz``.

    Returns the pose and the :func:`~facecloud.registration.result.seen_fitness` over the
    face points at that pose (None when the face was not fitted). The pose is ``head``
    itself (its face's seen fitness None) when its fitness is at least
    ``FACE_BELOW_FITNESS``, neither scan has a face, fewer than ``MIN_PART`` points lie near
    it or the fit fails; ``head`` too (with its face's seen fitness) when the refined pose's
    over the face points is not ``FACE_GAIN`` above ``head``'s, or over the head is below
    ``FACE_SEEN_SHARE`` of ``head``'s.
    """

    from facecloud.errors import DegenerateError
    from facecloud.registration.icp import RunFailed
    from facecloud.registration.stages import build_stages

    side = next((i for i in (0, 1) if faces[i] is not None and len(faces[i])), None)
    if side is None or head.fitness >= FACE_BELOW_FITNESS:
        return head, None
    (source, target), (ws, _) = clouds, weights
    top_src, top = tops
    if side == 1 and top_src is None:
        top_src = prepare_target(source.select(np.flatnonzero(ws > 0.0)), denoise_k=cfg.denoise_k)
    near = _near_face(
        clouds[side].select(np.flatnonzero(weights[side] >= 0.5)), faces[side], spacings[side]
    )
    if len(near) < MIN_PART:
        return head, None
    T0 = head.T_target_source if side == 0 else np.linalg.inv(head.T_target_source)
    try:
        stages = build_stages(near, near.xyz, top if side == 0 else top_src, cfg, gen.spawn(1)[0])
        fit = stages.refine(stages.quick(T0).T, head.restarts)
    except (RunFailed, DegenerateError):
        return head, None
    fixed, at_start = clouds[1 - side], dataclasses.replace(fit, T_target_source=T0)
    ours, theirs = (
        seen_fitness(r, near, fixed, cfg, tree if side == 0 else None) for r in (fit, at_start)
    )
    if ours < theirs + FACE_GAIN:  # the face fits no better: keep the head's pose
        return head, theirs
    if side == 1:
        fit = dataclasses.replace(fit, T_target_source=np.linalg.inv(fit.T_target_source))
    head_src = source.select(np.flatnonzero(ws >= 0.5))
    refined = rescored(fit, head_src.xyz, top, cfg)
    on_head = [seen_fitness(r, head_src, target, cfg, tree) for r in (refined, head)]
    return (refined, ours) if on_head[0] >= FACE_SEEN_SHARE * on_head[1] else (head, theirs)


def _turned(
    head_src: PointCloud,
    top,
    head_tgt_xyz: NDArray[np.float64],
    best: RegistrationResult,
    cfg: RegistrationConfig,
    gen: np.random.Generator,
    tree,
    target: PointCloud,
) -> RegistrationResult:
    """``best``, or the fine stage's result from one of the head-turn starts whose seen
    fitness is higher and whose fitness is at least ``TURN_FITNESS_SHARE`` of ``best``'s.

    The starts (:func:`~facecloud.registration.starts.turn_starts`: the source head's
    turn axis on the target head's, turned by ``+-k restart_angle_deg``, ``k = 1 ..
    restart_turns``) go straight to the fine stage (from ``max_correspondence_spacings``):
    the coarse stage's wider reach slides a turned head back onto the cheek it settled on.
    ``top``: the target's head and neck (PreparedTarget); ``head_tgt_xyz``: the target
    head's points; ``tree``: a cKDTree of ``target.xyz``.
    """
    from facecloud.registration.icp import RunFailed
    from facecloud.registration.stages import build_stages
    from facecloud.registration.starts import turn_starts

    stages = build_stages(head_src, head_src.xyz, top, cfg, gen)
    starts = turn_starts(head_src.xyz, head_tgt_xyz, cfg.restart_angle_deg, cfg.restart_turns)
    score = seen_fitness(best, head_src, target, cfg, tree)
    for T0 in starts:
        try:
            res = stages.refine(T0, best.restarts)
        except RunFailed:
            continue
        if res.fitness < TURN_FITNESS_SHARE * best.fitness:
            continue
        seen = seen_fitness(res, head_src, target, cfg, tree)
        if seen > score:
            best, score = res, seen
    return best


def _torso(
    source: PointCloud,
    target: PointCloud,
    heads: tuple[NDArray[np.bool_], NDArray[np.bool_]],
    head: RegistrationResult,
    cfg: RegistrationConfig,
    gen: np.random.Generator,
) -> RegistrationResult | None:
    """The source's torso onto the target's (``heads``: each scan's head points), first from
    the identity (a torso the sensor saw in one place), then from ``head``'s motion (a sensor
    that moved); None when the torso leaves a motion free (a flat shirt) or fits unreliably."""
    from facecloud.errors import DegenerateError

    hs, ht = heads
    try:
        torso = align(
            source.select(np.flatnonzero(~hs)),
            target.select(np.flatnonzero(~ht)),
            cfg,
            init=np.eye(4),
            rng=gen,
            guesses=(head.T_target_source,),
        )
    except DegenerateError:
        return None
    return None if unreliable(torso, cfg) is not None else torso
