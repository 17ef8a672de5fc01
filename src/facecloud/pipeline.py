"""The thin composition of the stages: :func:`match` (one pair) and :func:`morph` (an animation).

Per keyframe pair (source ``P``, target ``Q``)::

    prepare       stage 2-3: preprocess + normals           facecloud.preprocess, facecloud.normals
    align         stage 4: global face motion (eq. 1)       facecloud.registration.head
    local motion  stage 5: where each source point lands    facecloud.local.local_motion
    no blanks     target points no source point reaches     facecloud.local.blanks.target_only
                  (the cross-fade: every target point, moving  facecloud.local.blanks.backward
                  backward along its own motion)
    segment       stage 6: eq. 2 increments + rigid motion  facecloud.segment.Segment

A frame at local time ``u`` in [0, 1] is ``T(u) (P + u D)`` where ``T(u)`` is
the rigid motion interpolated from identity to ``T_target_source`` and ``D``
the local displacement of eq. 2; with ``MorphConfig.stabilize`` the frames stay
in the source's head frame (``T(u)`` left out; later segments are brought into
keyframe 0's frame).

Several keyframes ``C_0 .. C_{K-1}``: time runs from 0 to K-1; frame time
``t`` belongs to segment ``s = min(floor(t), K-2)`` at local time ``u = t - s``.
Within one segment the point count and order are constant (source points
first, then the target points that join); they change between segments.
:meth:`Animation.frame` gives all of them (what the renderer and the viewer
show), :meth:`Animation.frame_file` the points a frame shows (what a frame file
holds: one scan per place, at a keyframe time that prepared keyframe).
"""

from __future__ import annotations

import warnings
from collections.abc import Callable, Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud import registration
from facecloud.checks import check_millimetres, check_pair, check_times, check_units
from facecloud.cloud import PointCloud, as_rng, median_spacing, surfel_radii
from facecloud.config import Config, RegistrationConfig
from facecloud.errors import AlignmentError, DegenerateError, FaceCloudError, InputError, about
from facecloud.local import local_motion
from facecloud.local.blanks import backward, target_only, vanishing
from facecloud.local.colour import ColourLandmarks
from facecloud.local.crossfade import digest
from facecloud.local.crossfade import swap as crossfade_swap
from facecloud.local.motion import both_ways
from facecloud.local.pairing import (
    Landmarks,
    colour_landmarks,
    landmarks_in,
    load_file_landmarks,
    pair_landmarks,
    rigid_start,
)
from facecloud.preprocess import preprocess
from facecloud.preprocess.denoise import planes
from facecloud.registration.head import HeadAndTorso, head_and_torso
from facecloud.registration.result import colour_distance, judged_fitness, unreliable
from facecloud.results import (
    SHOWN,
    Animation,
    MatchResult,
    frame_times,
    segments_for,
    shown_points,
)
from facecloud.segment import Articulation, Segment

__all__ = [
    "SHOWN",
    "Animation",
    "MatchResult",
    "Prepared",
    "align",
    "alignment_problem",
    "animate",
    "colour_landmarks",
    "colour_problem",
    "frame_times",
    "global_motion",
    "keyframe_rng",
    "keyframe_seed",
    "match",
    "morph",
    "prepare",
    "prepare_keyframe",
    "prepare_keyframes",
    "segment",
    "segments_for",
    "shown_points",
]

Progress = Callable[[int, int], object]


@dataclass(frozen=True)
class Prepared:
    """A keyframe after stages 2-3 (:func:`prepare_keyframe`).

    Attributes
    ----------
    cloud : PointCloud
        The preprocessed cloud, ``n`` points, with normals (and ``curvature``), in the
        input's frame (mm).
    kept : (n_input,) bool
        The input points that survived preprocessing (input order).
    neighbours : (n, k) intp or None
        The plane fits' k-NN graph (each point itself first), or None when the cloud
        brought its own normals.
    landmarks : ColourLandmarks or None
        The landmarks found in the input's colour
        (:class:`~facecloud.local.colour.ColourLandmarks`, the input's frame), or None
        (no colour, ``[landmarks] colour = "off"``, no extra, no face).
    """

    cloud: PointCloud
    kept: NDArray[np.bool_]
    neighbours: NDArray[np.intp] | None
    landmarks: ColourLandmarks | None = None


def prepare(
    cloud: PointCloud, config: Config, rng: np.random.Generator | None = None
) -> tuple[PointCloud, NDArray[np.bool_]]:
    """Preprocess and estimate normals (stages 2-3): :func:`prepare_keyframe` without the
    graph and landmarks.

    Parameters
    ----------
    cloud : PointCloud
        One keyframe as read, in mm.
    config : Config
        Its ``preprocess``, ``normals`` and ``landmarks`` sections are used.
    rng : numpy.random.Generator, optional
        Drives the random parts of preprocessing.

    Returns
    -------
    cloud : PointCloud
        The preprocessed cloud with normals, in the input's frame.
    kept : (n_input,) bool
        The input points that survived (input order).

    Raises
    ------
    InputError
        As for :func:`prepare_keyframe`.
    """
    p = prepare_keyframe(cloud, config, rng)
    return p.cloud, p.kept


def prepare_keyframe(
    cloud: PointCloud, config: Config, rng: np.random.Generator | None = None
) -> Prepared:
    """Stages 2-3 on one keyframe, keeping the plane fits' k-NN graph for the later stages.

    A noisy scan (``[preprocess] denoise``) is denoised along its rays between two plane
    fits (:func:`facecloud.preprocess.denoise.planes`). Landmarks from colour are detected
    on the input, where every pixel is present
    (:func:`facecloud.local.colour.detect_colour_landmarks`). Normals are estimated only
    when the preprocessed cloud lacks normals or ``curvature``.

    Parameters
    ----------
    cloud : PointCloud
        One keyframe as read, in mm.
    config : Config
        Its ``preprocess``, ``normals`` and ``landmarks`` sections are used.
    rng : numpy.random.Generator, optional
        Drives the random parts of preprocessing.

    Returns
    -------
    Prepared
        The prepared cloud (input's frame), ``kept``, the k-NN graph (None when the cloud
        brought its own normals) and the colour landmarks (or None).

    Raises
    ------
    InputError
        Fewer than 10 points; the cloud looks like metres (:func:`check_millimetres`); or
        as raised by preprocessing.
    DegenerateError
        Preprocessing left no points, or too few distinct ones.
    """
    if len(cloud) < 10:
        raise InputError(f"a keyframe needs at least 10 points, got {len(cloud)}")
    check_millimetres(cloud)
    marks = colour_landmarks(cloud, config)
    kept = np.zeros(len(cloud), dtype=bool)
    cloud, index = preprocess(cloud, config.preprocess, rng=rng)
    kept[index] = True
    neighbours = None
    if cloud.normals is None or "curvature" not in cloud.attributes:
        nc = config.normals
        cloud, neighbours, _ = planes(cloud, config.preprocess, nc.k, nc.orientation)
    return Prepared(cloud, kept, neighbours, marks)


def prepare_keyframes(
    clouds: list[PointCloud], config: Config, rng: np.random.Generator
) -> list[Prepared]:
    """:func:`prepare_keyframe` for every keyframe, two at a time.

    The k-d tree queries and most array work release the GIL, so two threads
    overlap on two cores. Each keyframe draws from its own generator,
    :func:`keyframe_rng` of ``rng`` and the keyframe's points: the same scan is
    prepared the same way wherever it stands in the sequence (``morph A A``
    matches A to an identical copy), and the result does not depend on the
    order the threads run.

    Parameters
    ----------
    clouds : list of PointCloud
        The keyframes as read, in mm.
    config : Config
        As for :func:`prepare_keyframe`.
    rng : numpy.random.Generator
        Only a spawned child is drawn from (:func:`keyframe_seed`).

    Returns
    -------
    list of Prepared
        One per keyframe, in the order of ``clouds``.

    Raises
    ------
    FaceCloudError
        What :func:`prepare_keyframe` raised, its message prefixed with
        ``"keyframe <i>"``.
    """
    base = keyframe_seed(rng)
    rngs = [keyframe_rng(base, c) for c in clouds]

    def one(i: int, cloud: PointCloud, gen: np.random.Generator) -> Prepared:
        try:
            return prepare_keyframe(cloud, config, gen)
        except FaceCloudError as exc:  # say which keyframe (the command line names its file)
            raise about(exc, f"keyframe {i}") from None

    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(one, range(len(clouds)), clouds, rngs))


def keyframe_seed(rng: np.random.Generator) -> int:
    """A seed drawn from a generator spawned off ``rng`` (``rng``'s own stream is not advanced).

    Parameters
    ----------
    rng : numpy.random.Generator
        Spawns one child (which advances its spawn counter, not its stream).

    Returns
    -------
    int
        In ``[0, 2**63)``.
    """
    return int(rng.spawn(1)[0].integers(2**63))


def keyframe_rng(seed: int, cloud: PointCloud) -> np.random.Generator:
    """The generator of one keyframe's preparation: from ``seed`` and a digest of its points.

    Parameters
    ----------
    seed : int
        From :func:`keyframe_seed`.
    cloud : PointCloud
        The keyframe; :func:`facecloud.local.crossfade.digest` of it keys the stream.

    Returns
    -------
    numpy.random.Generator
        The same for the same ``seed`` and the same points.
    """
    key = digest(cloud)
    return np.random.default_rng([seed, *np.frombuffer(key, dtype=np.uint32).tolist()])


def global_motion(
    source: PointCloud,
    target: PointCloud,
    config: Config,
    rng: np.random.Generator | None = None,
    landmarks: tuple[Landmarks, Landmarks] | None = None,
    *,
    force: bool = False,
    what: str = "source and target",
    neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] | None = None,
) -> HeadAndTorso:
    """The global face motion of a prepared pair: the registration stage (eq. 1).

    The head's rigid motion ``T_target_source`` and, on head-and-shoulders scans, the
    torso's, blended across the neck
    (:func:`facecloud.registration.head.head_and_torso`; beyond the paper). With colour
    landmarks on both their robust Kabsch fit
    (:func:`facecloud.registration.starts.landmark_start`) is the head's first restart
    when its first start's result is not satisfactory.

    Parameters
    ----------
    source, target : PointCloud
        The prepared pair (normals present), each in its own frame, mm.
    config : Config
        Its ``registration`` section is used.
    rng : numpy.random.Generator, optional
        Drives the registration's random parts.
    landmarks : (Landmarks, Landmarks), optional
        (source's, target's), each in its own cloud's frame.
    force : bool
        Warn instead of raising on a colour mismatch or an unreliable motion.
    what : str
        Names the pair in messages and warnings.
    neighbours : (graph, graph), optional
        The normals stage's k-NN graphs (source's, target's; each ``(n, k) intp`` or None),
        for the spacings.

    Returns
    -------
    HeadAndTorso
        The head's motion (``T_target_source``: source frame -> target frame) and the
        torso's, if any.

    Raises
    ------
    AlignmentError
        Unless ``force``: the scans' colours differ (:func:`colour_problem`, checked before
        any ICP), or the head's motion is not satisfactory (too low a fitness, with colour
        on both over the head points the target's sensor sees, or too large an inlier RMSE
        for ``config.registration``; :func:`facecloud.registration.result.unreliable`).
        With ``force`` it warns instead (``UserWarning``, one line naming ``what``).
    DegenerateError
        A shape leaves a rigid motion free, or no start led to an alignment
        (:func:`facecloud.registration.align`); the message names ``what``.

    Warns
    -----
    UserWarning
        ICP stopped at ``max_iterations`` with a satisfactory fit (its last motion is used).
    """
    refused = colour_problem(source, target, config.registration)
    if refused is not None and not force:  # before any ICP: the session's colours differ
        raise AlignmentError(
            f"{what}: the scans look like different people or sessions ({refused}); "
            "--force (or force=True) goes on anyway"
        )
    if refused is not None:
        warnings.warn(f"{what}: {refused}, forced", stacklevel=2)
    start = rigid_start(landmarks)
    guesses = () if start is None else (start,)
    try:
        nb = neighbours or (None, None)
        spacings = tuple(
            None if g is None else median_spacing(c.xyz, neighbours=g)
            for c, g in zip((source, target), nb, strict=True)
        )
        motion = head_and_torso(
            source, target, config.registration, rng=rng, guesses=guesses, spacings=spacings
        )
    except DegenerateError as exc:  # "source shape cannot be aligned uniquely": of which pair
        raise about(exc, what) from None
    result = motion.head
    problem = unreliable(result, config.registration, seen=motion.seen)
    if problem is not None and not force:
        raise AlignmentError(
            f"{what}: the global face motion is unreliable ({problem}); the scans may not "
            "show the same face or overlap too little (--force, or force=True, goes on "
            "anyway)",
            result,
        )
    if problem is not None:
        warnings.warn(f"{what}: unreliable global face motion ({problem}), forced", stacklevel=2)
    elif not result.converged:
        warnings.warn(
            f"{what}: ICP did not converge in {result.iterations} iterations; using its last "
            f"motion (fitness {result.fitness:.2f}, inlier RMSE "
            f"{result.inlier_rmse / max(result.spacing, 1e-300):.2f} spacings)",
            stacklevel=2,
        )
    return motion


def align(
    source: PointCloud,
    target: PointCloud,
    config: Config,
    rng: np.random.Generator | None = None,
    landmarks: tuple[Landmarks, Landmarks] | None = None,
    *,
    force: bool = False,
    what: str = "source and target",
) -> NDArray[np.float64]:
    """The head's motion of :func:`global_motion` (same arguments, same errors and warnings).

    Parameters
    ----------
    source, target, config, rng, landmarks, force, what
        As for :func:`global_motion`.

    Returns
    -------
    (4, 4) float64
        ``T_target_source``: rigid, source's frame -> target's frame.

    Raises
    ------
    AlignmentError, DegenerateError
        As for :func:`global_motion`.
    """
    motion = global_motion(source, target, config, rng, landmarks, force=force, what=what)
    return np.asarray(motion.T_target_source, dtype=np.float64)


def alignment_problem(
    result: registration.RegistrationResult,
    config: RegistrationConfig,
    source: PointCloud | None = None,
    target: PointCloud | None = None,
) -> str | None:
    """Why a registration result is too poor to build on, or None.

    The one decision, :func:`facecloud.registration.result.unreliable` (also the restarts'
    criterion), and, given the two scans ``result`` moved and was moved onto,
    :func:`colour_problem` and the fitness
    :func:`~facecloud.registration.result.judged_fitness` puts in place of
    ``result.fitness``, as :func:`global_motion` judges.

    Parameters
    ----------
    result : RegistrationResult
        A rigid fit of ``source`` onto ``target``.
    config : RegistrationConfig
        The thresholds (``min_fitness``, ``max_colour_distance``, ...).
    source, target : PointCloud, optional
        The two scans; without both only ``unreliable`` is asked.

    Returns
    -------
    str or None
        The problems joined by ``"; "``, or None when the result is satisfactory.
    """
    if source is None or target is None:
        return unreliable(result, config)
    seen = judged_fitness(result, source, target, config)
    problems = [colour_problem(source, target, config), unreliable(result, config, seen)]
    return "; ".join(p for p in problems if p) or None


def colour_problem(
    source: PointCloud, target: PointCloud, config: RegistrationConfig
) -> str | None:
    """Why two scans do not look like one person in one session, or None.

    Parameters
    ----------
    source, target : PointCloud
        The two scans; their ``colors`` are compared.
    config : RegistrationConfig
        ``max_colour_distance`` is the threshold.

    Returns
    -------
    str or None
        A one-line reason when their
        :func:`~facecloud.registration.result.colour_distance` is above
        ``config.max_colour_distance``; None otherwise, and when either has no colour.
    """
    d = colour_distance(source.colors, target.colors)
    if not d > config.max_colour_distance:  # NaN: no colour on one
        return None
    return (
        f"colour histograms {d:.2f} apart > [registration] max_colour_distance "
        f"{config.max_colour_distance:g}"
    )


def segment(
    source: PointCloud,
    target: PointCloud,
    config: Config | None = None,
    T_target_source: ArrayLike | None = None,
    rng: np.random.Generator | int | None = None,
    landmarks: tuple[Landmarks, Landmarks] | None = None,
    neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] | None = None,
    *,
    force: bool = False,
    what: str = "source and target",
) -> Segment:
    """One keyframe pair, prepared clouds (normals present) -> a :class:`~facecloud.segment.Segment`.

    Local motion and blanks are computed in the source's head frame (the target moved
    there by ``T_target_source``'s inverse).

    With the cross-fade (``[morph] crossfade``) the motion is estimated both
    ways (:func:`facecloud.local.motion.both_ways`): the source's points move
    along the forward motion, every target point backward along its own
    (:func:`facecloud.local.blanks.backward`; those the source's surface hides,
    held still), and the two scans swap place by place. A scan morphed with
    itself (the same points) joins only blanks, as without the cross-fade.

    Parameters
    ----------
    source, target : PointCloud
        The prepared pair (normals present), each in its own frame, mm.
    config : Config, optional
        Default ``Config()``; its ``registration``, ``match``, ``landmarks`` and ``morph``
        sections are used.
    T_target_source : (4, 4) array_like, optional
        The global motion (source's frame -> target's), aligned here
        (:func:`global_motion`) when not given.
    rng : numpy.random.Generator or int, optional
        Drives the random parts of registration and local motion.
    landmarks : (Landmarks, Landmarks), optional
        (source's, target's), each in its own cloud's frame: from a file, or from colour
        (:class:`~facecloud.local.colour.ColourLandmarks`, which also start the rigid
        stage).
    neighbours : (graph, graph), optional
        (source's, target's) k-NN graphs from the normals stage (``(n, k) intp``, the
        point itself first), reused instead of searched again.
    force, what
        As for :func:`global_motion` (when it aligns).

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
        As for :func:`global_motion` (only when ``T_target_source`` is not given).
    """
    config = config or Config()
    mc = config.morph
    digests = digest(source), digest(target)
    same = digests[0] == digests[1]  # a scan morphed with itself
    motion = (
        global_motion(
            source,
            target,
            config,
            as_rng(rng),
            landmarks,
            force=force,
            what=what,
            neighbours=neighbours,
        )
        if T_target_source is None
        else None
    )
    T = motion.T_target_source if motion is not None else np.asarray(T_target_source, float)
    T_source_target = np.linalg.inv(T)
    tgt = target.transform(T_source_target)  # work in the source's head frame
    if (source.colors is None) != (target.colors is None):
        source, tgt = source.replace(colors=None), tgt.replace(colors=None)
    starts = (None, None) if motion is None else motion.starts(source, tgt)
    marks = landmarks_in(landmarks, T_source_target)
    spacing = median_spacing(tgt.xyz, neighbours=None if neighbours is None else neighbours[1])
    tgt_tree = None
    if mc.crossfade and not same:  # both scans' points, each moving along its own motion
        from facecloud.local.search import KDTreeIndex

        with ThreadPoolExecutor(max_workers=2) as pool:  # one index each, for every stage
            indexes = tuple(pool.map(KDTreeIndex, (source.xyz, tgt.xyz)))
        (fwd, landed), (bwd, back) = both_ways(
            source, tgt, config.match, config.landmarks, mc, rng, marks, neighbours, indexes, starts
        )
        extra = backward(tgt, bwd, back, landed, source, spacing, mc, indexes[0].tree)
        tgt_tree = indexes[1].tree
    else:
        fwd, landed = _local(source, tgt, config, rng, marks, neighbours, starts)
        extra = target_only(source, tgt, fwd, landed, config.match, mc, spacing)
    swap = radius = None
    with ThreadPoolExecutor(max_workers=1) as pool:  # beside this thread
        vanish = pool.submit(vanishing, landed, tgt, spacing, mc, tgt_tree)
        if mc.crossfade:
            radius = pool.submit(_radii, source, target, extra, neighbours)
            forward = digests[0] <= digests[1]
            swap = crossfade_swap(
                source, target, T, landed, extra, spacing, mc.blank_spacings, forward
            )
        seg = Segment.join(
            source,
            fwd,
            extra,
            T,
            vanish.result(),
            mc.fade_time,
            swap,
            mc.dissolve_time,
            mc.swap_overlap,
        )
        if motion is not None and motion.articulated:
            seg = replace(seg, articulation=_articulation(motion, extra))
        if not mc.crossfade:
            return seg
        return replace(seg, radius=radius.result())


def _articulation(motion: HeadAndTorso, extra) -> Articulation:
    """The segment's :class:`~facecloud.segment.Articulation`: the torso's motion
    relative to the head's and the torso share of the source's points, then of ``extra``'s
    (the joined target points)."""
    D = np.linalg.inv(motion.head.T_target_source) @ motion.torso.T_target_source
    shares = [1.0 - motion.source_weight]
    if extra is not None:
        shares.append(1.0 - motion.target_weight[extra.index])
    return Articulation(D, np.concatenate(shares))


def _radii(source, target, extra, neighbours) -> NDArray[np.float64]:
    """Each point's splat radius in its own scan: the source's, then ``extra``'s (the
    target points that join)."""
    nb_src, nb_tgt = neighbours or (None, None)
    r = [surfel_radii(source.xyz, neighbours=nb_src)]
    if extra is not None:
        r.append(surfel_radii(target.xyz, neighbours=nb_tgt)[extra.index])
    return np.concatenate(r)


def match(
    source: PointCloud,
    target: PointCloud,
    config: Config | None = None,
    rng: np.random.Generator | int | None = None,
    *,
    force: bool = False,
) -> MatchResult:
    """Where every (kept) source point lands on the target, in the target's frame.

    Both scans are prepared (:func:`prepare_keyframes`), aligned (:func:`global_motion`)
    and matched (stage 5) in the source's head frame; the landing points are then moved
    into the target's frame.

    Parameters
    ----------
    source, target : PointCloud
        Two scans as read, each in its own frame, mm.
    config : Config, optional
        Default ``Config()``.
    rng : numpy.random.Generator or int, optional
        Drives the random parts of preprocessing and registration (seed for repeatable
        runs).
    force : bool
        Go on past an unreliable global motion (see :func:`global_motion`).

    Returns
    -------
    MatchResult
        ``kept`` (input order), ``target_xyz`` (target's frame, mm), ``weight`` clipped
        to [0, 1] and ``T_target_source``.

    Raises
    ------
    InputError
        Not two non-empty finite clouds (:func:`~facecloud.checks.check_pair`), fewer
        than 10 points, metres, the two in different units
        (:func:`~facecloud.checks.check_units`), or a bad ``[match] landmarks`` file.
    AlignmentError
        An unreliable global motion, unless ``force``.
    DegenerateError
        As for :func:`prepare_keyframe` and :func:`global_motion`.
    """
    config = config or Config()
    gen = as_rng(rng)
    check_pair(source, target)
    p_src, p_tgt = prepare_keyframes([source, target], config, gen)
    src, kept, nb_src = p_src.cloud, p_src.kept, p_src.neighbours
    tgt, nb_tgt = p_tgt.cloud, p_tgt.neighbours
    check_units(src, tgt, neighbours=(nb_src, nb_tgt))
    lms = load_file_landmarks(config, 2)
    pair = pair_landmarks(None if lms is None else lms[:2], (p_src.landmarks, p_tgt.landmarks))
    motion = global_motion(src, tgt, config, gen, pair, force=force, neighbours=(nb_src, nb_tgt))
    T = motion.T_target_source
    tgt_s = tgt.transform(np.linalg.inv(T))
    if (src.colors is None) != (tgt_s.colors is None):
        src, tgt_s = src.replace(colors=None), tgt_s.replace(colors=None)
    marks = landmarks_in(pair, np.linalg.inv(T))
    starts = motion.starts(src, tgt_s)
    fwd, landed = _local(src, tgt_s, config, gen, marks, (nb_src, nb_tgt), starts)
    return MatchResult(
        kept=kept,
        target_xyz=landed @ T[:3, :3].T + T[:3, 3],
        weight=np.clip(fwd.weight, 0.0, 1.0),
        T_target_source=T,
    )


def animate(
    clouds: list[PointCloud],
    config: Config | None = None,
    rng: np.random.Generator | int | None = None,
    segments: Iterable[int] | None = None,
    progress: Progress | None = None,
    *,
    force: bool = False,
) -> Animation:
    """Prepare, align and match every consecutive pair of the keyframes ``clouds``.

    Parameters
    ----------
    clouds : list of PointCloud
        The ``K >= 2`` keyframes as read, each in its own frame, mm.
    config : Config, optional
        Default ``Config()``.
    rng : numpy.random.Generator or int, optional
        Drives the random parts of preprocessing and registration.
    segments : iterable of int, optional
        The indices ``s`` of the pairs ``(s, s + 1)`` needed (default all; with
        ``MorphConfig.stabilize`` every pair up to the last one needed is computed).
    progress : callable, optional
        ``progress(done, total)``, called after each needed pair.
    force : bool
        Go on past an unreliable global motion (see :func:`global_motion`).

    Returns
    -------
    Animation
        ``K - 1`` segments (None where not computed), each keyframe's head frame in
        keyframe 0's, ``stabilize`` and keyframe 0's prepared camera.

    Raises
    ------
    InputError
        Fewer than 2 keyframes, or a bad keyframe or pair (as for :func:`match`), naming
        the keyframes.
    AlignmentError
        An unreliable global motion of a pair, naming its keyframes, unless ``force``.
    DegenerateError
        As for :func:`match`, naming the keyframes.
    """
    config = config or Config()
    gen = as_rng(rng)
    if len(clouds) < 2:
        raise InputError(f"morph needs at least 2 keyframes, got {len(clouds)}")
    K = len(clouds)
    needed = sorted(set(range(K - 1) if segments is None else segments))
    for i in range(K - 1):
        check_pair(clouds[i], clouds[i + 1], f"keyframes {i} and {i + 1}")
    lms = load_file_landmarks(config, K)
    keyframes = prepare_keyframes(clouds, config, gen)
    prepared = [p.cloud for p in keyframes]
    graphs = [p.neighbours for p in keyframes]
    for i in range(K - 1):
        check_units(prepared[i], prepared[i + 1], f"keyframes {i} and {i + 1}", graphs[i : i + 2])
    out: list[Segment | None] = [None] * (K - 1)
    # head frame of keyframe s expressed in keyframe 0's frame (for stabilised output)
    T0: list[NDArray[np.float64]] = [np.eye(4)]
    for s in range(max(needed) + 1):
        if s in needed or config.morph.stabilize:
            pair = pair_landmarks(
                None if lms is None else lms[s : s + 2],
                (keyframes[s].landmarks, keyframes[s + 1].landmarks),
            )
            out[s] = segment(
                prepared[s],
                prepared[s + 1],
                config,
                rng=gen,
                landmarks=pair,
                neighbours=(graphs[s], graphs[s + 1]),
                force=force,
                what=f"keyframes {s} and {s + 1}",
            )
            T0.append(T0[-1] @ np.linalg.inv(out[s].T_target_source))
        if s in needed and progress:
            progress(needed.index(s) + 1, len(needed))
    return Animation(
        tuple(out), tuple(T0), stabilize=config.morph.stabilize, camera=prepared[0].camera
    )


def morph(
    clouds: list[PointCloud],
    times: ArrayLike,
    config: Config | None = None,
    progress: Progress | None = None,
    rng: np.random.Generator | int | None = None,
    *,
    force: bool = False,
) -> list[PointCloud]:
    """Intermediate clouds through the keyframes ``clouds`` at ``times`` in [0, K-1].

    Holds every frame: to write frames as they are made, use :func:`animate` +
    :meth:`Animation.frame` (the CLI does).

    Parameters
    ----------
    clouds : list of PointCloud
        The ``K >= 2`` keyframes as read, mm.
    times : (n,) array_like of float
        Frame times in ``[0, K - 1]``.
    config : Config, optional
        Default ``Config()``.
    progress : callable, optional
        ``progress(done, total)``, called as work advances (after each needed pair, then
        each frame; the CLI passes a progress bar).
    rng : numpy.random.Generator or int, optional
        Drives the random parts of preprocessing and registration (seed for repeatable
        runs).
    force : bool
        As for :func:`animate`.

    Returns
    -------
    list of PointCloud
        Frame ``i`` is ``animation.frame(times[i])``: every point, in the frames' frame
        (keyframe 0's with ``stabilize``).

    Raises
    ------
    InputError
        Bad times (:func:`~facecloud.checks.check_times`) or keyframes (as for
        :func:`animate`).
    AlignmentError, DegenerateError
        As for :func:`animate`.
    """
    times = check_times(times, len(clouds))
    needed = segments_for(times, len(clouds))
    total = len(needed) + len(times)
    report = None if progress is None else (lambda done, _: progress(done, total))
    animation = animate(clouds, config, rng, needed, report, force=force)
    frames = []
    for i, t in enumerate(times):
        frames.append(animation.frame(float(t)))
        if progress:
            progress(len(needed) + i + 1, total)
    return frames


# -- checks and helpers ---------------------------------------------------------------


def _local(src, tgt, config: Config, rng, landmarks, neighbours, starts=(None, None)):
    """:func:`facecloud.local.local_motion` with this config's sections."""
    return local_motion(
        src, tgt, config.match, config.landmarks, config.morph, rng, landmarks, neighbours, starts
    )
