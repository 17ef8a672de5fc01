"""The thin composition of the stages: :func:`align` and :func:`match` (one pair), :func:`morph` (an animation).

Per keyframe pair (source ``P``, target ``Q``)::

    prepare        stage 2-3: preprocess + normals           facecloud.keyframe.prepare_keyframes
    global motion  stage 4: the head's rigid motion (eq. 1)  facecloud.global_motion.global_motion
    local motion   stage 5: where each source point lands    facecloud.local.local_motion
    no blanks      target points no source point reaches     facecloud.local.blanks.target_only
                   (the cross-fade: every target point, moving  facecloud.local.blanks.backward
                   backward along its own motion)
    segment        stage 6: eq. 2 increments + rigid motion  facecloud.pair.segment -> Segment

The stages after the global motion share one :class:`~facecloud.local.context.Pair`
(both prepared keyframes in the source's head frame: cloud, k-NN graph, k-d index,
spacing, landmarks, start; and the settings), built once per pair.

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

from collections.abc import Callable, Iterable
from itertools import pairwise

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.checks import check_pair, check_times, check_units
from facecloud.cloud import PointCloud, as_rng
from facecloud.config import Config
from facecloud.errors import InputError
from facecloud.global_motion import global_motion, motion_problem
from facecloud.keyframe import Prepared, prepare, prepare_keyframes
from facecloud.local import local_motion
from facecloud.local.context import Pair
from facecloud.local.pairing import load_file_landmarks, pair_landmarks
from facecloud.pair import segment
from facecloud.registration.head import HeadAndTorso
from facecloud.results import SHOWN, Animation, MatchResult, frame_times, segments_for
from facecloud.segment import Segment

__all__ = [
    "SHOWN",
    "Animation",
    "MatchResult",
    "Prepared",
    "align",
    "animate",
    "frame_times",
    "global_motion",
    "match",
    "morph",
    "prepare",
    "prepare_keyframes",
    "segment",
    "segments_for",
]

Progress = Callable[[int, int], object]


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
        As for :func:`~facecloud.keyframe.prepare_keyframe` and :func:`global_motion`.
    """
    config = config or Config()
    gen = as_rng(rng)
    (p_src, p_tgt), marks, motion = _aligned(source, target, config, gen, force)
    src, tgt, graphs = p_src.cloud, p_tgt.cloud, (p_src.neighbours, p_tgt.neighbours)
    T = motion.T_target_source
    pair = Pair.in_head_frame(src, tgt, T, config, gen, marks, graphs, motion)
    fwd, landed = local_motion(pair)
    return MatchResult(
        kept=p_src.kept,
        target_xyz=landed @ T[:3, :3].T + T[:3, 3],
        weight=np.clip(fwd.weight, 0.0, 1.0),
        T_target_source=T,
    )


def align(
    source: PointCloud,
    target: PointCloud,
    config: Config | None = None,
    rng: np.random.Generator | int | None = None,
) -> tuple[HeadAndTorso, str | None]:
    """The global face motion of two scans as read, as :func:`match` and :func:`morph` find
    and judge it, and why it is unreliable.

    Both scans are prepared (:func:`prepare_keyframes`: preprocessing, normals, colour
    landmarks) and the head's and the torso's rigid motions fitted
    (:func:`~facecloud.global_motion.global_motion`, eq. 1); nothing is refused here.

    Parameters
    ----------
    source, target : PointCloud
        Two scans as read, each in its own frame, mm.
    config : Config, optional
        Default ``Config()``.
    rng : numpy.random.Generator or int, optional
        Drives the random parts of preprocessing and registration.

    Returns
    -------
    HeadAndTorso
        The head's motion ``T_target_source`` (source frame -> target frame; the prepared
        points are the input's, so the frames are the input's) and the torso's, if any.
    str or None
        Why :func:`match` and :func:`morph` would refuse the pair without ``force``
        (:func:`~facecloud.global_motion.motion_problem`); None: reliable.

    Raises
    ------
    InputError, DegenerateError
        As for :func:`match`.
    """
    config = config or Config()
    (p_src, p_tgt), _, motion = _aligned(source, target, config, as_rng(rng), True, quiet=True)
    faces = p_src.landmarks, p_tgt.landmarks
    return motion, motion_problem(p_src.cloud, p_tgt.cloud, motion, config, faces=faces)


def _aligned(source, target, config: Config, gen, force: bool, quiet: bool = False):
    """Stages 2-4 of a pair as read: ``((source, target) Prepared, their landmarks, the
    HeadAndTorso)``; with ``force`` an unreliable motion only warns, with ``quiet`` (the
    caller judges it) the global motion does not warn either."""
    import warnings

    check_pair(source, target)
    p_src, p_tgt = prepare_keyframes([source, target], config, gen)
    src, tgt, graphs = p_src.cloud, p_tgt.cloud, (p_src.neighbours, p_tgt.neighbours)
    check_units(src, tgt, neighbours=graphs)
    lms = load_file_landmarks(config, 2)
    marks = pair_landmarks(None if lms is None else lms[:2], (p_src.landmarks, p_tgt.landmarks))
    faces = p_src.landmarks, p_tgt.landmarks
    with warnings.catch_warnings():
        if quiet:  # what they would say, the caller says once
            warnings.simplefilter("ignore", UserWarning)
        motion = global_motion(
            src, tgt, config, gen, marks, force=force, neighbours=graphs, faces=faces
        )
    return (p_src, p_tgt), marks, motion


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
    for i, (a, b) in enumerate(pairwise(keyframes)):
        check_units(a.cloud, b.cloud, f"keyframes {i} and {i + 1}", (a.neighbours, b.neighbours))
    out: list[Segment | None] = [None] * (K - 1)
    # head frame of keyframe s expressed in keyframe 0's frame (for stabilised output)
    T0: list[NDArray[np.float64]] = [np.eye(4)]
    for s in range(max(needed) + 1):
        if s in needed or config.morph.stabilize:
            marks = pair_landmarks(
                None if lms is None else lms[s : s + 2],
                (keyframes[s].landmarks, keyframes[s + 1].landmarks),
            )
            out[s] = segment(
                keyframes[s],
                keyframes[s + 1],
                config,
                rng=gen,
                landmarks=marks,
                force=force,
                what=f"keyframes {s} and {s + 1}",
            )
            T0.append(T0[-1] @ np.linalg.inv(out[s].T_target_source))
        if s in needed and progress:
            progress(needed.index(s) + 1, len(needed))
    sources = tuple(
        "file" if lms is not None and lms[i] else "colour" if k.landmarks is not None else "shape"
        for i, k in enumerate(keyframes)
    )
    return Animation(
        tuple(out),
        tuple(T0),
        stabilize=config.morph.stabilize,
        camera=keyframes[0].cloud.camera,
        landmarks=sources,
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
