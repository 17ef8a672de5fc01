"""A keyframe pair's landmarks: from colour (the face mesh), from a file, or both; moved
between the pair's frames; and the rigid start they give (beyond the paper)."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud
from facecloud.config import Config
from facecloud.local.colour import ColourLandmarks
from facecloud.registration.starts import landmark_start

__all__ = [
    "colour_landmarks",
    "landmarks_in",
    "load_file_landmarks",
    "pair_landmarks",
    "rigid_start",
]

Landmarks = dict[str, NDArray[np.float64]]


def colour_landmarks(cloud: PointCloud, config: Config) -> ColourLandmarks | None:
    """The landmarks in a keyframe's colour, or None.

    Mediapipe is not imported for a scan without colour and pixels (unless
    ``[landmarks] colour = "on"``, which then raises).

    Parameters
    ----------
    cloud : PointCloud
        The keyframe, in its own frame (a range-image cloud: colours, the ``pixel``
        attribute and a camera).
    config : Config
        Its ``landmarks.colour`` (``"off"``, ``"auto"`` or ``"on"``).

    Returns
    -------
    ColourLandmarks or None
        In the cloud's frame (:func:`facecloud.local.colour.detect_colour_landmarks`).

    Raises
    ------
    InputError
        ``colour = "on"`` and mediapipe is missing or the cloud cannot carry colour
        landmarks.
    """
    lc = config.landmarks
    if lc.colour == "off" or (
        lc.colour == "auto" and (cloud.colors is None or "pixel" not in cloud.attributes)
    ):
        return None
    from facecloud.local.colour import detect_colour_landmarks

    return detect_colour_landmarks(cloud, lc)


def rigid_start(landmarks) -> NDArray[np.float64] | None:
    """The Kabsch start from the face-mesh points both colour landmark sets have, or None.

    Parameters
    ----------
    landmarks : (ColourLandmarks, ColourLandmarks) or None
        The source's and the target's, each in its own frame.

    Returns
    -------
    (4, 4) float64 or None
        ``T_target_source`` (:func:`facecloud.registration.starts.landmark_start`);
        None without two colour landmark sets, or when the fit is ill-posed.
    """
    if landmarks is None or not all(isinstance(m, ColourLandmarks) for m in landmarks):
        return None
    a, b = landmarks
    _, i, j = np.intersect1d(a.dense_index, b.dense_index, return_indices=True)
    return landmark_start(a.dense[i], b.dense[j])


def landmarks_in(
    landmarks: tuple[Landmarks, Landmarks] | None, T_source_target: NDArray[np.float64]
) -> tuple[Landmarks, Landmarks] | None:
    """The target's landmarks moved into the source's head frame.

    Parameters
    ----------
    landmarks : (landmarks, landmarks) or None
        The source's (kept as they are) and the target's (in its own frame):
        ``name -> (3,)`` dicts or :class:`~facecloud.local.colour.ColourLandmarks`.
    T_source_target : (4, 4) float64
        The target's frame -> the source's head frame.

    Returns
    -------
    (landmarks, landmarks) or None
        None when ``landmarks`` is None.
    """
    if landmarks is None:
        return None
    if isinstance(landmarks[1], ColourLandmarks):
        return landmarks[0], landmarks[1].transformed(T_source_target)
    R, t = T_source_target[:3, :3], T_source_target[:3, 3]
    return landmarks[0], {k: R @ np.asarray(v) + t for k, v in landmarks[1].items()}


def pair_landmarks(
    file: list[Landmarks] | None, colour: tuple[ColourLandmarks | None, ColourLandmarks | None]
) -> tuple[Landmarks, Landmarks] | None:
    """A pair's landmarks: from colour when both keyframes have them, else the file's.

    Parameters
    ----------
    file : [dict, dict] or None
        The source's and the target's ``name -> (3,)`` landmarks from a file, each in
        its own frame.
    colour : (ColourLandmarks or None, ColourLandmarks or None)
        The keyframes' colour landmarks.

    Returns
    -------
    (landmarks, landmarks) or None
        The colour landmarks (a file's names merged in) when both keyframes have
        them, else the file's, or None without either.
    """
    if colour[0] is None or colour[1] is None:
        return None if file is None else (file[0], file[1])
    if file is None:
        return colour[0], colour[1]
    return colour[0].with_file(file[0]), colour[1].with_file(file[1])


def load_file_landmarks(config: Config, n: int) -> list[Landmarks] | None:
    """The ``n`` keyframes' landmarks from ``[match] landmarks`` (a file), or None.

    Parameters
    ----------
    config : Config
        Its ``match.landmarks``: the JSON file's path, or empty.
    n : int
        How many keyframes the file must hold.

    Returns
    -------
    list of dict or None
        Per keyframe ``name -> (3,) float64`` in that keyframe's frame
        (:func:`facecloud.local.landmarks.load_landmarks`); None without a file.

    Raises
    ------
    InputError
        The file is missing, not valid JSON, or not ``n`` keyframes of known names.
    """
    if not config.match.landmarks:
        return None
    from facecloud.local.landmarks import load_landmarks

    return load_landmarks(config.match.landmarks, n)
