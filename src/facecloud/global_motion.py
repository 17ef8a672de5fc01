"""Stage 4 from a :class:`~facecloud.config.Config`: the global face motion of a prepared
keyframe pair (eq. 1), refused when unreliable.

:func:`global_motion` gives the head's and, on head-and-shoulders scans, the torso's
motion (:func:`facecloud.registration.head.head_and_torso`), with the pair's colour
landmarks as a restart and the one acceptance test of a registration
(:func:`facecloud.registration.result.unreliable`, :func:`~facecloud.registration.result.colour_problem`,
:func:`~facecloud.registration.result.face_mesh_problem`);
:func:`head_transform` the head's ``T_target_source`` alone.
"""

from __future__ import annotations

import warnings
from functools import partial

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud, median_spacing
from facecloud.config import Config
from facecloud.errors import AlignmentError, DegenerateError, about
from facecloud.local.pairing import Landmarks, rigid_start
from facecloud.registration.head import HeadAndTorso, head_and_torso
from facecloud.registration.result import colour_problem, face_mesh_problem, unreliable

__all__ = ["global_motion", "head_transform", "motion_problem"]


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
    faces: tuple[Landmarks | None, Landmarks | None] | None = None,
) -> HeadAndTorso:
    """The global face motion of a prepared pair: the registration stage (eq. 1).

    The head's rigid motion ``T_target_source`` and, on head-and-shoulders scans, the
    torso's, blended across the neck
    (:func:`facecloud.registration.head.head_and_torso`; beyond the paper). With colour
    landmarks on both their robust Kabsch fit
    (:func:`facecloud.registration.starts.landmark_start`) is the head's first restart
    when its first start's result is not satisfactory; where the head's pose leaves the
    two face meshes more than ``[registration] max_face_mesh_mm`` apart (ICP's slide on a
    head turned far between the scans), the head is refitted on its face from the meshes'
    own Kabsch pose (``head_and_torso``'s ``head_start``) and that pose is kept where the
    meshes agree with it (beyond the paper).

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
    faces : (ColourLandmarks or None, ColourLandmarks or None), optional
        Each keyframe's own colour landmarks, whether or not the other has any: their
        face-mesh points (``dense``) are the face the head's pose is refined on
        (:func:`~facecloud.registration.head.head_and_torso`). Default: ``landmarks``.

    Returns
    -------
    HeadAndTorso
        The head's motion (``T_target_source``: source frame -> target frame) and the
        torso's, if any.

    Raises
    ------
    AlignmentError
        Unless ``force``: the scans' colours differ (:func:`~facecloud.registration.result.colour_problem`, checked before
        any ICP), or the head's motion is not satisfactory (too low a fitness, with colour
        on both over the head points the target's sensor sees, or too large an inlier RMSE
        for ``config.registration``; :func:`facecloud.registration.result.unreliable`), or
        it leaves the two colour face meshes of ``faces`` too far apart
        (:func:`~facecloud.registration.result.face_mesh_problem`).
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
        meshes = faces or landmarks or (None, None)
        face_xyz = tuple(getattr(m, "dense", None) for m in meshes)
        fit = partial(head_and_torso, source, target, config.registration, rng=rng)
        motion = fit(guesses=guesses, spacings=spacings, faces=face_xyz)
        mesh_start = rigid_start(meshes)
        if mesh_start is not None and face_mesh_problem(
            motion.T_target_source, *meshes, config.registration
        ):  # ICP's pose contradicts the faces (a head turned far, the surfaces slid for
            # overlap): the face meshes' own pose, refined on the face, where it agrees
            again = fit(spacings=spacings, faces=face_xyz, head_start=mesh_start)
            if not face_mesh_problem(again.T_target_source, *meshes, config.registration):
                motion = again
    except DegenerateError as exc:  # "source shape cannot be aligned uniquely": of which pair
        raise about(exc, what) from None
    result = motion.evidence  # the head's own fit: is it one face?
    problem = motion_problem(
        source, target, motion, config, colours=False, faces=faces or landmarks
    )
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


def head_transform(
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


def motion_problem(
    source: PointCloud,
    target: PointCloud,
    motion: HeadAndTorso,
    config: Config,
    *,
    colours: bool = True,
    faces: tuple[Landmarks | None, Landmarks | None] | None = None,
) -> str | None:
    """Why a pair's global motion is refused, or None: the one decision of
    :func:`global_motion` (``morph``, ``match``, ``batch``) and of ``facecloud align``.

    First the scans' colours (:func:`~facecloud.registration.result.colour_problem`, which
    :func:`global_motion` checks before any ICP), then the head's own fit
    (:attr:`~facecloud.registration.head.HeadAndTorso.evidence`) judged by
    :func:`~facecloud.registration.result.unreliable` with
    :attr:`~facecloud.registration.head.HeadAndTorso.seen` in place of its fitness, then
    whether the head's motion carries one scan's colour face mesh onto the other's
    (:func:`~facecloud.registration.result.face_mesh_problem`; beyond the paper).

    Parameters
    ----------
    source, target : PointCloud
        The prepared pair ``motion`` was fitted on, each in its own frame.
    motion : HeadAndTorso
        Their global motion (:func:`global_motion` with ``force``).
    config : Config
        Its ``registration`` thresholds.
    colours : bool
        Judge the colours too (False: they were judged already).
    faces : (ColourLandmarks or None, ColourLandmarks or None), optional
        Each scan's own colour landmarks (own frame); their face meshes are compared.

    Returns
    -------
    str or None
        The problems, each naming its value and the ``[registration]`` setting.
    """
    refused = colour_problem(source, target, config.registration) if colours else None
    fit = unreliable(motion.evidence, config.registration, seen=motion.seen)
    meshes = faces or (None, None)
    face = face_mesh_problem(motion.T_target_source, *meshes, config.registration)
    problems = [p for p in (refused, fit, face) if p is not None]
    return "; ".join(problems) if problems else None
