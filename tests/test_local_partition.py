"""Face partition: labels, correspondences within them, landmark files driving the match."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud
from facecloud.config import Config, MatchConfig
from facecloud.errors import InputError
from facecloud.local.correct import correspondences_within
from facecloud.local.landmarks import LANDMARKS
from facecloud.local.partition import EYE_LEFT, EYE_RIGHT, MOUTH, REST, partition
from facecloud.pipeline import match, morph
from facecloud.synthetic import scan_pair


def test_partition_labels_follow_the_true_landmarks(face_pair):
    src, _, truth = face_pair
    lm = {k: np.asarray(truth.source_landmarks[k]) for k in LANDMARKS}
    labels = partition(src, lm)
    tree = cKDTree(src.xyz)
    for name, label in (
        ("eye_left_inner", EYE_LEFT),
        ("eye_right_outer", EYE_RIGHT),
        ("mouth_left", MOUTH),
    ):
        # the corner itself may sit on the region's rim: look a few mm toward its partner
        partner = {
            "eye_left_inner": "eye_left_outer",
            "eye_right_outer": "eye_right_inner",
            "mouth_left": "mouth_right",
        }[name]
        _, j = tree.query(0.8 * lm[name] + 0.2 * lm[partner])
        assert labels[j] == label, name
    _, forehead = tree.query(truth.source_landmarks["forehead"])
    assert labels[forehead] == REST
    assert set(np.unique(labels)) == {REST, EYE_RIGHT, EYE_LEFT, MOUTH}


def test_correspondences_never_cross_partitions(face_pair):
    src, tgt, truth = face_pair
    tgt_s = tgt.transform(truth.T_source_target)
    lm_s = {k: np.asarray(truth.source_landmarks[k]) for k in LANDMARKS}
    R, t = truth.T_source_target[:3, :3], truth.T_source_target[:3, 3]
    lm_t = {k: R @ np.asarray(truth.target_landmarks[k]) + t for k in LANDMARKS}
    ls, lt = partition(src, lm_s).astype(np.int64), partition(tgt_s, lm_t).astype(np.int64)
    c = correspondences_within(src.xyz, tgt_s.xyz, MatchConfig(), 1.0, (ls, lt))
    np.testing.assert_array_equal(lt[c.chosen], ls)
    np.testing.assert_array_equal(lt[c.index], np.repeat(ls[:, None], c.index.shape[1], axis=1))


def test_morph_uses_a_landmark_file(tmp_path, face_pair):
    src, tgt, truth = scan_pair("neutral", "smile", head_motion=(4.0, 5.0), rng=3)
    p = tmp_path / "lm.json"
    marks = [
        {k: list(map(float, lm[k])) for k in LANDMARKS}
        for lm in (truth.source_landmarks, truth.target_landmarks)
    ]
    p.write_text(json.dumps({"keyframes": marks}))
    cfg = Config()
    cfg.match.landmarks = str(p)
    frames = morph([src, tgt], [0.0, 1.0], cfg, rng=0)
    lm_t = np.array([truth.target_landmarks[k] for k in LANDMARKS])
    # every pinned landmark has an output point near it at t=1
    assert cKDTree(frames[1].xyz).query(lm_t)[0].max() < 2.0
    with pytest.raises(InputError):
        morph([src, tgt, src], [0.0], cfg)  # the file has 2 keyframes, not 3
    assert isinstance(frames[0], PointCloud)


def test_match_with_detected_partition_lands_on_the_target():
    src, tgt, truth = scan_pair("neutral", "smile", head_motion=(4.0, 5.0), rng=4)
    cfg = Config()
    cfg.match.partition = True
    r = match(src, tgt, cfg, rng=0)
    # every landing point is on the target surface (the partition only restricts where)
    d, _ = cKDTree(tgt.xyz).query(r.target_xyz)
    assert np.median(d) < 1.0
    err = np.linalg.norm(r.target_xyz - truth.source_in_target[r.kept], axis=1)
    assert np.nanmedian(err) < 2.0


def test_a_landmark_file_partitions_and_colour_landmarks_do_not(face_pair, monkeypatch):
    """Landmarks from a file bring the paper's partition; the same landmarks found in colour
    leave it to ``[match] partition``."""
    from facecloud.config import LandmarkConfig
    from facecloud.local.colour import ColourLandmarks
    from facecloud.local.partition import constraints

    src, tgt, truth = face_pair
    tgt_s = tgt.transform(truth.T_source_target)
    R, t = truth.T_source_target[:3, :3], truth.T_source_target[:3, 3]
    lm_s = {k: np.asarray(truth.source_landmarks[k]) for k in LANDMARKS}
    lm_t = {k: R @ np.asarray(truth.target_landmarks[k]) + t for k in LANDMARKS}
    from facecloud.local import partition as module

    # the colour anchors' gate needs the optional MediaPipe (as colour landmarks do); the
    # partition does not: no colour anchors here
    none = (set(), np.zeros(0, dtype=np.intp), np.zeros((0, 3)))
    monkeypatch.setattr(module, "_colour_anchors", lambda *args: none)
    match_cfg, detection = MatchConfig(), LandmarkConfig()
    assert not match_cfg.partition  # the default
    from_file = constraints(src, tgt_s, match_cfg, detection, (lm_s, lm_t))
    assert from_file.labels is not None
    coloured = (ColourLandmarks(lm_s), ColourLandmarks(lm_t))
    from_colour = constraints(src, tgt_s, match_cfg, detection, coloured)
    assert from_colour.labels is None
    match_cfg.partition = True
    assert constraints(src, tgt_s, match_cfg, detection, coloured).labels is not None


def test_constraints_reuse_the_detected_landmarks_either_way_round(face_pair, monkeypatch):
    """The motion estimated both ways detects each scan's landmarks once: :func:`detected`
    of the pair, swapped for the other direction, gives the constraints a fresh detection gives."""
    from facecloud.config import LandmarkConfig
    from facecloud.local import partition as module
    from facecloud.local.partition import constraints, detected

    src, tgt, truth = face_pair
    tgt_s = tgt.transform(truth.T_source_target)
    match_cfg, detection = MatchConfig(partition=True), LandmarkConfig()
    found = detected(src, tgt_s, match_cfg, detection)
    assert found is not None and all(set(f) == set(LANDMARKS) for f in found)
    fresh = (
        constraints(src, tgt_s, match_cfg, detection),
        constraints(tgt_s, src, match_cfg, detection),
    )
    calls = []
    monkeypatch.setattr(module, "detect_landmarks", lambda *a: calls.append(a))
    reused = (
        constraints(src, tgt_s, match_cfg, detection, found=found),
        constraints(tgt_s, src, match_cfg, detection, found=found[::-1]),
    )
    assert not calls
    for a, b in zip(fresh, reused, strict=True):
        for la, lb in zip(a.labels, b.labels, strict=True):
            np.testing.assert_array_equal(la, lb)
        assert (a.anchors is None) == (b.anchors is None)
        if a.anchors is not None:
            np.testing.assert_array_equal(a.anchors[1], b.anchors[1])
    # each scan's partition (from its own landmarks) is the same in either direction
    np.testing.assert_array_equal(fresh[0].labels[0], fresh[1].labels[1])
    assert len(np.unique(fresh[0].labels[0])) == 4  # eyes, mouth and the rest
    assert detected(src, tgt_s, MatchConfig(anchor=0.0), detection) is None  # nothing to detect


def _seen_from(cloud: PointCloud, centre: np.ndarray, deg: float) -> PointCloud:
    """``cloud`` with its sensor turned ``deg`` about ``centre`` (about an axis across the
    sensor's ray, so that the ray turns by ``deg``)."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    T = np.asarray(cloud.camera.T_cloud_camera)
    ray = T[:3, 3] - centre
    axis = np.cross(ray, [1.0, 0.0, 0.0])
    Y = np.eye(4)
    Y[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    Y[:3, 3] = centre - Y[:3, :3] @ centre
    return cloud.replace(camera=replace(cloud.camera, T_cloud_camera=Y @ T))


def test_view_angle_is_the_turn_between_the_sensors_seen_from_the_face(face_pair):
    from facecloud.local.partition import view_angle

    src, _, _ = face_pair
    face = src.xyz[:500]
    centre = face.mean(axis=0)
    assert view_angle(src, src, face) == pytest.approx(0.0, abs=1e-6)
    for deg in (20.0, 40.0, -55.0):
        assert view_angle(src, _seen_from(src, centre, deg), face) == pytest.approx(abs(deg))
    assert view_angle(src, src.replace(camera=None), face) is None


def _colour_marks(face_pair, monkeypatch):
    """(source, target in the source's frame, colour landmarks of both, mesh indices): the
    face pair's true landmarks and 100 of the source's points as a face mesh that does not
    move; the pair gate (which needs MediaPipe's triangulation) passes every pair."""
    from facecloud.local import colour
    from facecloud.local.colour import ColourLandmarks

    src, tgt, truth = face_pair
    tgt_s = tgt.transform(truth.T_source_target)
    R, t = truth.T_source_target[:3, :3], truth.T_source_target[:3, 3]
    lm_s = {k: np.asarray(truth.source_landmarks[k]) for k in LANDMARKS}
    lm_t = {k: R @ np.asarray(truth.target_landmarks[k]) + t for k in LANDMARKS}
    idx = np.arange(0, 400, 4)  # a face mesh's worth of points, MediaPipe's lips and eyes
    mesh = src.xyz[np.linspace(0, len(src) - 1, len(idx)).astype(int)]
    monkeypatch.setattr(colour, "pair_gate", lambda a, b, reach: (idx, np.ones(len(idx), bool)))
    monkeypatch.setattr(colour, "dense_indices", lambda: idx)
    return src, tgt_s, (ColourLandmarks(lm_s, mesh, idx), ColourLandmarks(lm_t, mesh, idx)), idx


def test_colour_anchors_are_left_out_between_views_turned_far_apart(face_pair, monkeypatch):
    """MediaPipe's meshes of a face seen from directions more than ``[match] anchor_view_deg``
    apart do not anchor the local motion (on the procedural face turned 40-55 deg they put
    the correspondences 2-7x farther off than the shape alone); nearer views do."""
    from facecloud.config import LandmarkConfig
    from facecloud.local.partition import constraints

    src, tgt_s, marks, idx = _colour_marks(face_pair, monkeypatch)
    match_cfg, detection = MatchConfig(), LandmarkConfig()
    centre = marks[0].dense.mean(axis=0)

    def anchored(target: PointCloud) -> int:
        cons = constraints(src, target, match_cfg, detection, marks)
        return 0 if cons is None or cons.anchors is None else len(cons.anchors[0])

    near = anchored(_seen_from(tgt_s, centre, 20.0))
    far = anchored(_seen_from(tgt_s, centre, match_cfg.anchor_view_deg + 10.0))
    assert near > 0.9 * len(idx) and far < 0.1 * len(idx)
    match_cfg.anchor_view_deg = 180.0
    assert anchored(_seen_from(tgt_s, centre, 45.0)) == near


def test_colour_anchors_pull_with_their_own_weight(face_pair, monkeypatch):
    """The colour face mesh's pairs weigh ``[match] anchor_colour`` (0: none of them), a
    landmark file's ``anchor``."""
    from facecloud.config import LandmarkConfig
    from facecloud.local.partition import constraints

    src, tgt_s, marks, idx = _colour_marks(face_pair, monkeypatch)
    match_cfg, detection = MatchConfig(anchor=20.0, anchor_colour=5.0), LandmarkConfig()
    cons = constraints(src, tgt_s, match_cfg, detection, marks)
    assert cons.anchors is not None and len(cons.anchors) == 3
    np.testing.assert_array_equal(cons.anchors[2], 5.0)
    assert len(cons.anchors[0]) > 0.9 * len(idx)
    match_cfg.anchor_colour = 0.0
    assert constraints(src, tgt_s, match_cfg, detection, marks).anchors is None
    files = tuple({k: v for k, v in m.items()} for m in marks)  # the same names from a file
    from_file = constraints(src, tgt_s, match_cfg, detection, files).anchors
    assert from_file is not None and len(from_file[0]) == len(LANDMARKS)
    np.testing.assert_array_equal(from_file[2], 20.0)
