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
    """The landmarks in a keyframe's colour, or None; mediapipe is not imported for a scan
    without colour and pixels (unless ``[landmarks] colour = "on"``, which then raises)."""
    lc = config.landmarks
    if lc.colour == "off" or (
        lc.colour == "auto" and (cloud.colors is None or "pixel" not in cloud.attributes)
    ):
        return None
    from facecloud.local.colour import detect_colour_landmarks

    return detect_colour_landmarks(cloud, lc)


def rigid_start(landmarks) -> NDArray[np.float64] | None:
    """The Kabsch start from the face-mesh points both colour landmark sets have, or None."""
    if landmarks is None or not all(isinstance(m, ColourLandmarks) for m in landmarks):
        return None
    a, b = landmarks
    _, i, j = np.intersect1d(a.dense_index, b.dense_index, return_indices=True)
    return landmark_start(a.dense[i], b.dense[j])


def landmarks_in(
    landmarks: tuple[Landmarks, Landmarks] | None, T_source_target: NDArray[np.float64]
) -> tuple[Landmarks, Landmarks] | None:
    """The target's landmarks moved into the source's head frame."""
    if landmarks is None:
        return None
    if isinstance(landmarks[1], ColourLandmarks):
        return landmarks[0], landmarks[1].transformed(T_source_target)
    R, t = T_source_target[:3, :3], T_source_target[:3, 3]
    return landmarks[0], {k: R @ np.asarray(v) + t for k, v in landmarks[1].items()}


def pair_landmarks(
    file: list[Landmarks] | None, colour: tuple[ColourLandmarks | None, ColourLandmarks | None]
) -> tuple[Landmarks, Landmarks] | None:
    """A pair's landmarks: from colour when both keyframes have them (a file's names merged
    in), else the file's (or None)."""
    if colour[0] is None or colour[1] is None:
        return None if file is None else (file[0], file[1])
    if file is None:
        return colour[0], colour[1]
    return colour[0].with_file(file[0]), colour[1].with_file(file[1])


def load_file_landmarks(config: Config, n: int) -> list[Landmarks] | None:
    """The ``n`` keyframes' landmarks from ``[match] landmarks`` (a file), or None."""
    if not config.match.landmarks:
        return None
    from facecloud.local.landmarks import load_landmarks

    return load_landmarks(config.match.landmarks, n)
