"""A keyframe after stages 2-3 (preprocess + normals): :class:`Prepared`, made by
:func:`prepare_keyframe` (one) and :func:`prepare_keyframes` (all of a sequence, two
at a time, each from its own generator: :func:`keyframe_seed`, :func:`keyframe_rng`)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from facecloud.checks import check_millimetres
from facecloud.cloud import PointCloud
from facecloud.config import Config
from facecloud.errors import FaceCloudError, InputError, about
from facecloud.local.colour import ColourLandmarks
from facecloud.local.crossfade import digest
from facecloud.local.pairing import colour_landmarks
from facecloud.preprocess import preprocess
from facecloud.preprocess.denoise import planes

__all__ = [
    "Prepared",
    "keyframe_rng",
    "keyframe_seed",
    "prepare",
    "prepare_keyframe",
    "prepare_keyframes",
]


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
        (no colour, ``[landmarks] colour = "off"``, no extra with ``"auto"``, no face).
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
        Fewer than 10 points; the cloud is not the size of a face in mm (metres, cm,
        micrometres: :func:`check_millimetres`); or as raised by preprocessing.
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
