"""Face partition (paper section 3): regions from the landmarks, the constraints of local motion.

:func:`partition` labels points ``REST``, ``EYE_RIGHT``, ``EYE_LEFT``,
``MOUTH`` from a scan's landmarks; with ``MatchConfig.partition`` (or a
landmark file) correspondences then pair only equal labels.
:func:`constraints` gathers what a pair's landmarks impose on its local
motion: the labels and the anchors of the "patch" method.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, median_spacing
from facecloud.config import LandmarkConfig, MatchConfig
from facecloud.local.landmarks import (
    LANDMARKS,
    Landmarks,
    detect_landmarks,
    face_frame,
    landmark_points,
)

__all__ = [
    "EYE_LEFT",
    "EYE_RIGHT",
    "MOUTH",
    "REST",
    "Constraints",
    "constraints",
    "detected",
    "partition",
    "trusted",
]

REST, EYE_RIGHT, EYE_LEFT, MOUTH = 0, 1, 2, 3


def partition(cloud: PointCloud, landmarks: dict[str, NDArray[np.float64]]) -> NDArray[np.int8]:
    """Labels REST / EYE_RIGHT / EYE_LEFT / MOUTH from the landmarks.

    An eye region is the ellipsoid around its two corners (half axes 0.8 x and
    0.6 x the corner distance, 0.6 x in depth) in the face's axes
    (:func:`~facecloud.local.landmarks.face_frame`); the mouth region the one
    around the mouth corners (0.75 x and 0.55 x their distance), extended downward
    so an open jaw stays inside. Where regions overlap the later one (mouth last)
    wins.

    Parameters
    ----------
    cloud : PointCloud
        The scan (n points).
    landmarks : dict
        ``name -> (3,)`` in the cloud's frame; needs the four eye corners and the
        two mouth corners.

    Returns
    -------
    (n,) int8
        One of :data:`REST`, :data:`EYE_RIGHT`, :data:`EYE_LEFT`, :data:`MOUTH` per point.
    """
    xyz = cloud.xyz
    F = face_frame(cloud)
    labels = np.full(len(xyz), REST, dtype=np.int8)
    for label, a, b, sa, su, down in (
        (EYE_RIGHT, "eye_right_outer", "eye_right_inner", 0.8, 0.6, 0.0),
        (EYE_LEFT, "eye_left_inner", "eye_left_outer", 0.8, 0.6, 0.0),
        (MOUTH, "mouth_right", "mouth_left", 0.75, 0.55, 0.5),
    ):
        pa, pb = np.asarray(landmarks[a]), np.asarray(landmarks[b])
        width = float(np.linalg.norm(pa - pb))
        mid = (pa + pb) / 2.0 - down * 0.5 * width * F[1]
        rel = (xyz - mid) @ F.T
        r_up = su * width * (1.0 + down)
        inside = (rel[:, 0] / (sa * width)) ** 2 + (rel[:, 1] / r_up) ** 2 + (
            rel[:, 2] / (0.6 * width)
        ) ** 2 <= 1.0
        labels[inside] = label
    return labels


@dataclass(frozen=True)
class Constraints:
    """What the landmarks of a source/target pair impose on its local motion (same frame).

    Attributes
    ----------
    labels : ((n,) int64, (m,) int64) or None
        The source's and the target's partition labels: correspondences only within
        equal labels.
    anchors : ((a,) intp, (a, 3) float64, (a,) float64) or None
        Source indices, target positions (the pair's frame) and weights (``[match]
        anchor``, or ``anchor_colour`` for the colour face mesh's pairs): the pairs
        trusted to anchor the "patch" method (see :func:`trusted`).
    """

    labels: tuple[NDArray[np.int64], NDArray[np.int64]] | None
    anchors: tuple[NDArray[np.intp], NDArray[np.float64], NDArray[np.float64]] | None


def detected(
    src: PointCloud,
    tgt: PointCloud,
    match: MatchConfig,
    detection: LandmarkConfig,
    given: tuple[dict[str, NDArray[np.float64]], dict[str, NDArray[np.float64]]] | None = None,
    trees: tuple[cKDTree, cKDTree] | None = None,
) -> tuple[Landmarks, Landmarks] | None:
    """The landmarks :func:`constraints` detects on (``src``, ``tgt``), or None when it uses none.

    Each scan's are empty when ``given`` names them all; else
    :func:`facecloud.local.landmarks.detect_landmarks`, the two scans in two threads.
    The result does not depend on the order of the pair: swapped, it serves the
    pair swapped.

    Parameters
    ----------
    src, tgt, match, detection, given
        As for :func:`constraints`.
    trees : (scipy.spatial.cKDTree, scipy.spatial.cKDTree), optional
        K-d trees of ``src.xyz`` and ``tgt.xyz``; built when not given.

    Returns
    -------
    (Landmarks, Landmarks) or None
        The source's and the target's, each in its cloud's frame; None when the
        match uses no landmarks (no partition, none given, no anchors).
    """
    if not _uses_landmarks(match, given):
        return None

    def detect(cloud: PointCloud, known: dict[str, NDArray[np.float64]], tree) -> Landmarks:
        if all(k in known for k in LANDMARKS):
            return Landmarks()
        return detect_landmarks(cloud, detection, tree=tree)

    with ThreadPoolExecutor(max_workers=2) as pool:  # the two scans at once
        a, b = pool.map(detect, (src, tgt), given or ({}, {}), trees or (None, None))
    return a, b


def constraints(
    src: PointCloud,
    tgt: PointCloud,
    match: MatchConfig,
    detection: LandmarkConfig,
    given: tuple[dict[str, NDArray[np.float64]], dict[str, NDArray[np.float64]]] | None = None,
    found: tuple[Landmarks, Landmarks] | None = None,
    source_tree: cKDTree | None = None,
    target_tree: cKDTree | None = None,
    spacings: tuple[float, float] | None = None,
) -> Constraints | None:
    """The landmark constraints of one pair, or None when the match uses none.

    Landmarks are used when ``match.partition`` is set, landmarks are given, or the
    "patch" method anchors (``match.anchor > 0``); the partition labels when
    ``match.partition`` is set or landmarks come from a file (colour landmarks alone
    anchor but do not partition). With colour landmarks on both scans, seen from
    directions at most ``match.anchor_view_deg`` apart (:func:`view_angle`), the anchors
    are the named pairs that pass :func:`facecloud.local.colour.pair_gate` (and lie
    on both prepared clouds), and with ``detection.colour_dense`` also the gated
    pairs of the lips', eyes', brows' and nose's face-mesh points.

    Parameters
    ----------
    src, tgt : PointCloud
        Prepared clouds (normals), n and m points, in the same frame.
    match : MatchConfig
        ``partition``, ``method``, ``anchor``, ``anchor_nose_agree_mm``,
        ``anchor_reach_mm``, ``anchor_view_deg``.
    detection : LandmarkConfig
        Landmark detection, and ``colour_dense``.
    given : (dict, dict), optional
        Landmarks (source's, target's: ``name -> (3,)`` in that frame) from a file,
        or from colour (:class:`~facecloud.local.colour.ColourLandmarks`, a file's
        names merged in); names they lack are detected (:func:`detected`).
    found : (Landmarks, Landmarks), optional
        What :func:`detected` returned for this pair already (not detected again).
    source_tree, target_tree : scipy.spatial.cKDTree, optional
        k-d trees of ``src.xyz`` and ``tgt.xyz``; built when not given.
    spacings : (float, float), optional
        The clouds' median spacings (:func:`facecloud.cloud.median_spacing`); measured
        when not given.

    Returns
    -------
    Constraints or None
        ``labels`` as above, or None; ``anchors`` only for the "patch" method with
        ``match.anchor > 0`` and at least one trusted pair, else None.
    """
    if not _uses_landmarks(match, given):
        return None
    founds = found or detected(src, tgt, match, detection, given)
    use_anchors = match.method == "patch" and match.anchor > 0
    marks = given or ({}, {})
    lm, seen = [], []
    for known, found in zip(marks, founds, strict=True):
        lm.append({k: np.asarray(known.get(k, found.get(k)), dtype=np.float64) for k in LANDMARKS})
        seen.append(set(found.observed) - set(known))  # a given name was not detected
    labels = None
    names = tuple(_file_names(m) for m in marks)
    if match.partition or any(names):  # a landmark file asks for the paper's partition
        labels = (partition(src, lm[0]).astype(np.int64), partition(tgt, lm[1]).astype(np.int64))
    idx = landmark_points(src, lm[0], tree=source_tree)
    target_marks = np.array([lm[1][k] for k in LANDMARKS])
    colour = _colour_anchors(
        src, tgt, marks, match, detection, (source_tree, target_tree), spacings
    )
    noses = float(np.linalg.norm(lm[0]["nose_tip"] - lm[1]["nose_tip"]))
    keep = [
        i
        for i, k in enumerate(LANDMARKS)
        if trusted(
            k,
            (names[0], names[1]),
            (seen[0], seen[1]),
            noses <= match.anchor_nose_agree_mm,
            float(np.linalg.norm(lm[1][k] - lm[0][k])) <= match.anchor_reach_mm,
        )
        or k in colour[0]
    ]
    a_idx, a_pos = idx[keep], target_marks[keep].copy()
    a_w = np.full(len(keep), match.anchor)
    for j, i in enumerate(keep):  # a colour pair moves its point by the pair's displacement
        if LANDMARKS[i] in colour[0]:
            k = LANDMARKS[i]
            a_pos[j] = src.xyz[idx[i]] + lm[1][k] - lm[0][k]
            a_w[j] = match.anchor_colour
    if len(colour[1]):
        a_idx, a_pos = np.concatenate([a_idx, colour[1]]), np.concatenate([a_pos, colour[2]])
        a_w = np.concatenate([a_w, np.full(len(colour[1]), match.anchor_colour)])
    pull = a_w > 0
    a_idx, a_pos, a_w = a_idx[pull], a_pos[pull], a_w[pull]
    anchors = (a_idx, a_pos, a_w) if use_anchors and len(a_idx) else None
    return Constraints(labels=labels, anchors=anchors)


def _uses_landmarks(match: MatchConfig, given) -> bool:
    """Whether the match uses landmarks: the partition, given landmarks, or the patches' anchors."""
    return match.partition or given is not None or (match.method == "patch" and match.anchor > 0)


def _file_names(marks: dict[str, NDArray[np.float64]]) -> set[str]:
    """The names of a scan's given landmarks that came from a file (trusted as they are)."""
    from facecloud.local.colour import ColourLandmarks

    return set(marks.given) if isinstance(marks, ColourLandmarks) else set(marks)


def _colour_anchors(
    src, tgt, marks, match: MatchConfig, detection: LandmarkConfig, trees, spacings
):
    """(named landmarks to anchor, further source indices (d,), their target positions (d, 3))
    from colour landmarks on both scans; nothing without them, or when the sensors saw the
    face from directions more than ``match.anchor_view_deg`` apart (MediaPipe's meshes of two
    such views disagree by more than the face moves: ``bench_morph.py colour-turns``). A
    face-mesh point anchors the source point nearest it, moved by the pair's displacement (a
    scan matched to itself stays).
    ``trees``: the clouds' k-d trees (each None: built); ``spacings``: their median spacings
    (None: measured)."""
    from facecloud.local.colour import MEDIAPIPE, ColourLandmarks, dense_indices, pair_gate

    none = (set(), np.zeros(0, dtype=np.intp), np.zeros((0, 3)))
    if not all(isinstance(m, ColourLandmarks) for m in marks):
        return none
    angle = view_angle(src, tgt, marks[0].dense)
    if angle is not None and angle > match.anchor_view_deg:
        return none
    common, ok = pair_gate(marks[0], marks[1], match.anchor_reach_mm)
    if not ok.any():
        return none
    s_pos = marks[0].dense[np.searchsorted(marks[0].dense_index, common)]
    t_pos = marks[1].dense[np.searchsorted(marks[1].dense_index, common)]
    # on both prepared clouds (not trimmed away with a border)
    s_tree = cKDTree(src.xyz) if trees[0] is None else trees[0]
    t_tree = cKDTree(tgt.xyz) if trees[1] is None else trees[1]
    s_sp, t_sp = spacings or (median_spacing(src.xyz), median_spacing(tgt.xyz))
    ds, i_src = s_tree.query(s_pos)
    dt, _ = t_tree.query(t_pos)
    ok &= (ds <= 3.0 * s_sp) & (dt <= 3.0 * t_sp)
    passed = {int(m) for m in common[ok]}
    named = {
        k
        for k, i in MEDIAPIPE.items()
        if i in passed and k not in marks[0].given and k not in marks[1].given
    }
    if not detection.colour_dense:
        return named, none[1], none[2]
    dense = np.isin(common, dense_indices()) & ~np.isin(common, list(MEDIAPIPE.values())) & ok
    i_d = i_src[dense].astype(np.intp)
    return named, i_d, src.xyz[i_d] + (t_pos - s_pos)[dense]


def view_angle(src: PointCloud, tgt: PointCloud, face: NDArray[np.float64]) -> float | None:
    """The angle between the directions from a face to the two clouds' sensors, or None.

    In the frame both clouds are in (the source's head frame): a head turned 40 deg
    between two captures by one still sensor is seen from directions 40 deg apart.

    Parameters
    ----------
    src, tgt : PointCloud
        In one frame; their cameras (``T_cloud_camera``) give the sensors' centres.
    face : (k, 3) float64
        Points of the face (their centroid is the face); none: the source's centroid.

    Returns
    -------
    float or None
        Degrees in [0, 180]; None when a cloud has no camera or a sensor sits on the face.
    """
    if src.camera is None or tgt.camera is None:
        return None
    centre = np.mean(face if len(face) else src.xyz, axis=0)
    rays = [np.asarray(c.T_cloud_camera)[:3, 3] - centre for c in (src.camera, tgt.camera)]
    norms = [float(np.linalg.norm(r)) for r in rays]
    if min(norms) <= 0.0:
        return None
    cos = float(np.dot(rays[0], rays[1])) / (norms[0] * norms[1])
    return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))


def trusted(
    name: str,
    given: tuple[set[str], set[str]],
    seen: tuple[set[str], set[str]],
    noses_agree: bool,
    within_reach: bool,
) -> bool:
    """Whether a landmark pair is trusted to anchor the local motion.

    Landmarks a file gave for both scans always anchor (colour landmarks are gated
    apart, in :func:`constraints`). Of the detected ones only the lips' inner edges,
    when either scan shows the mouth's rim (an open mouth or a slit; a closed
    mouth's mid-line crease then matches it), the nose tips agree and the pair is
    within reach: they show how far a jaw opened. Detected corners and the nose tip
    never anchor (BENCHMARK.md, "Local motion").

    Parameters
    ----------
    name : str
        The landmark (one of :data:`facecloud.local.landmarks.LANDMARKS`).
    given : (set of str, set of str)
        The names a landmark file gave for the source and the target.
    seen : (set of str, set of str)
        The detected names each scan shows
        (:attr:`~facecloud.local.landmarks.Landmarks.observed`).
    noses_agree : bool
        The two nose tips lie within ``MatchConfig.anchor_nose_agree_mm``.
    within_reach : bool
        The pair moves at most ``MatchConfig.anchor_reach_mm``.

    Returns
    -------
    bool
    """
    if name in given[0] and name in given[1]:
        return True
    return (
        name.startswith("lip_")
        and (name in seen[0] or name in seen[1])
        and noses_agree
        and within_reach
    )
