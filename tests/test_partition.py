"""Face partition: landmarks (detected or from a JSON file), labels, constraints, pinned landmarks."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import DATA, need
from facecloud.cloud import PointCloud
from facecloud.config import Config, MatchConfig
from facecloud.correspondence import fit_deformation
from facecloud.errors import InputError
from facecloud.partition import (
    EYE_LEFT,
    EYE_RIGHT,
    LANDMARKS,
    MOUTH,
    REST,
    detect_landmarks,
    face_frame,
    load_landmarks,
    partition,
)
from facecloud.pipeline import _correspondences, morph, prepare


@pytest.fixture(scope="module")
def face_pair():
    from facecloud.synthetic import scan_pair

    src, tgt, truth = scan_pair("neutral", "smile", head_motion=(4.0, 5.0), rng=3)
    gen = np.random.default_rng(0)
    return prepare(src, Config(), gen)[0], prepare(tgt, Config(), gen)[0], truth


def test_nose_tip_is_found_and_the_other_landmarks_sit_on_the_right_sides(face_pair):
    src, _, truth = face_pair
    lm = detect_landmarks(src)
    assert set(lm) == set(LANDMARKS)
    assert np.linalg.norm(lm["nose_tip"] - truth.source_landmarks["nose_tip"]) < 3.0
    errors = [np.linalg.norm(lm[k] - truth.source_landmarks[k]) for k in LANDMARKS]
    assert np.mean(errors) < 3.0  # measured 2.0 mm on this scan
    F = face_frame(src)
    rel = {k: F @ (v - lm["nose_tip"]) for k, v in lm.items()}  # left, up, toward the sensor
    for side, sign in (("left", 1), ("right", -1)):
        assert sign * rel[f"eye_{side}_outer"][0] > sign * rel[f"eye_{side}_inner"][0] > 0
        assert (
            rel[f"eye_{side}_inner"][1] > 0 and rel[f"eye_{side}_outer"][1] > 0
        )  # eyes above the nose
        assert sign * rel[f"mouth_{side}"][0] > 0 and rel[f"mouth_{side}"][1] < 0  # mouth below


def _errors(cloud, truth, method="fissure"):
    lm = detect_landmarks(cloud, method=method)
    return {k: float(np.linalg.norm(lm[k] - truth[k])) for k in LANDMARKS}


def test_open_mouth_corners_come_from_the_rim_of_the_lips():
    from facecloud.synthetic import scan_pair

    s, _, truth = scan_pair("jaw_open", "jaw_open", head_motion=(4.0, 5.0), rng=3)
    cloud = prepare(s, Config(), np.random.default_rng(0))[0]
    fissure, refine = (
        _errors(cloud, truth.source_landmarks),
        _errors(cloud, truth.source_landmarks, "refine"),
    )
    # measured: mean 2.6 mm, mouth corners 1.9 / 7.8 mm (refine: 13.7 / 11.4 mm)
    assert np.mean(list(fissure.values())) < 3.5
    assert max(fissure["mouth_right"], fissure["mouth_left"]) < 10.0
    assert fissure["mouth_right"] + fissure["mouth_left"] < 0.5 * (
        refine["mouth_right"] + refine["mouth_left"]
    )
    with pytest.raises(InputError, match="border"):
        detect_landmarks(cloud, border=np.zeros(3, dtype=bool))
    with pytest.raises(InputError, match="unknown landmark method"):
        detect_landmarks(cloud, method="nope")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="10 points"):
        detect_landmarks(cloud.select(np.arange(10)))


@pytest.mark.parametrize("expression", ["neutral", "jawOpen"])
def test_ict_landmarks_within_4_mm(expression):
    from facecloud.synthetic import pose_in_front, scan_pair

    folder = need(DATA / "ict_facekit")
    d = np.load(folder / "ict_face_region_expressions.npz")
    layout = json.loads((folder / "vertex_indices.json").read_text())["idx_to_landmark_verts"]
    pick = {"nose_tip": 30, "eye_right_outer": 36, "eye_right_inner": 39, "eye_left_inner": 42}
    pick |= {"eye_left_outer": 45, "mouth_right": 48, "mouth_left": 54}
    pick |= {"lip_upper_inner": 62, "lip_lower_inner": 66}
    names = [str(n) for n in d["expression_names"]]
    V = d["neutral"] if expression == "neutral" else d["expressions"][names.index(expression)]
    s, _, truth = scan_pair(
        V * 10.0,  # cm -> mm
        V * 10.0,
        d["triangles"],
        head_motion=(10.0, 20.0),
        rng=1,
        T_camera_mesh=pose_in_front(d["neutral"] * 10.0, frame="y_up"),
        landmarks={k: int(layout[i]) for k, i in pick.items()},
    )
    cloud = prepare(s, Config(), np.random.default_rng(0))[0]
    err = _errors(cloud, truth.source_landmarks)
    assert np.mean(list(err.values())) < 4.0, err  # measured: neutral 2.1, jawOpen 3.7 mm
    assert max(err.values()) < 10.5, err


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
    c = _correspondences(src.xyz, tgt_s.xyz, MatchConfig(), 1.0, (ls, lt))
    np.testing.assert_array_equal(lt[c.chosen], ls)
    np.testing.assert_array_equal(lt[c.index], np.repeat(ls[:, None], c.index.shape[1], axis=1))


def test_deformation_pins_landmarks_and_fits_the_surface():
    rng = np.random.default_rng(0)
    g = np.arange(-30.0, 30.0 + 1e-9, 1.0)
    u, v = np.meshgrid(g, g)
    xy = np.c_[u.ravel(), v.ravel()] + rng.uniform(-0.2, 0.2, (u.size, 2))
    z0 = 40.0 - (xy**2).sum(1) / 80.0
    src = np.c_[xy, z0]
    tgt = np.c_[xy, z0 + 4.0 * np.exp(-((xy - [5.0, 0.0]) ** 2).sum(1) / (2 * 8.0**2))]
    n = np.tile([0.0, 0.0, 1.0], (len(src), 1))
    top = np.argsort(np.linalg.norm(xy - [5.0, 0.0], axis=1))[:1]
    side = np.argsort(np.linalg.norm(xy - [-25.0, 20.0], axis=1))[:1]
    # the bump's top is pinned 4 mm up, a far point is pinned 2 mm sideways (tangentially)
    slid = np.argsort(np.linalg.norm(xy - (xy[side] + [2.0, 0.0]), axis=1))[:1]
    pins = (np.r_[top, side], np.vstack([tgt[top], tgt[slid]]))
    before = cKDTree(tgt).query(src)[0].mean()
    free, _ = fit_deformation(src, n, tgt, n, sample_points=1500, rng=0).apply(src)
    assert cKDTree(tgt).query(free)[0].mean() < 0.25 * before
    graph = fit_deformation(src, n, tgt, n, sample_points=1500, landmarks=pins, rng=0)
    moved, moved_n = graph.apply(src, n)
    assert cKDTree(tgt).query(moved)[0].mean() < 0.7 * before  # the slide costs some fit
    assert np.linalg.norm(moved[pins[0]] - pins[1], axis=1).max() < 0.5
    np.testing.assert_allclose(np.linalg.norm(moved_n, axis=1), 1.0)
    same = fit_deformation(src, n, src, n, sample_points=1500, rng=0)
    assert np.abs(same.apply(src)[0] - src).max() < 0.1  # a cloud onto itself: (almost) no motion


def test_landmark_file_formats_and_errors(tmp_path):
    good = {
        "keyframes": [{"nose_tip": [0, 0, 1]}, {"nose_tip": [0, 0, 2], "mouth_left": [1, 2, 3]}]
    }
    p = tmp_path / "lm.json"
    p.write_text(json.dumps(good))
    lms = load_landmarks(p, 2)
    np.testing.assert_allclose(lms[1]["mouth_left"], [1, 2, 3])
    p.write_text(json.dumps({"source": {"nose_tip": [0, 0, 1]}, "target": {}}))
    assert load_landmarks(p, 2)[1] == {}
    for bad, msg in (
        ({"keyframes": [{"nose": [0, 0, 1]}, {}]}, "unknown landmark"),
        ({"keyframes": [{"nose_tip": [0, 0]}, {}]}, r"\[x, y, z\]"),
        ({"keyframes": [{}]}, "2 keyframes"),
        ([1, 2], "expected"),
    ):
        p.write_text(json.dumps(bad))
        with pytest.raises(InputError, match=msg) as err:
            load_landmarks(p, 2)
        assert str(p) in str(err.value)
    p.write_text("{not json")
    with pytest.raises(InputError, match="JSON"):
        load_landmarks(p, 2)
    with pytest.raises(InputError, match="not found"):
        load_landmarks(tmp_path / "missing.json", 2)


def test_morph_uses_a_landmark_file(tmp_path, face_pair):
    from facecloud.synthetic import scan_pair

    src, tgt, truth = scan_pair("neutral", "smile", head_motion=(4.0, 5.0), rng=3)
    p = tmp_path / "lm.json"
    marks = [
        {k: list(map(float, lm[k])) for k in LANDMARKS}
        for lm in (truth.source_landmarks, truth.target_landmarks)
    ]
    p.write_text(json.dumps({"keyframes": marks}))
    cfg = Config()
    cfg.match.landmarks = str(p)
    cfg.match.method = "deform"
    frames = morph([src, tgt], [0.0, 1.0], cfg, rng=0)
    lm_t = np.array([truth.target_landmarks[k] for k in LANDMARKS])
    # every pinned landmark has an output point near it at t=1
    assert cKDTree(frames[1].xyz).query(lm_t)[0].max() < 2.0
    with pytest.raises(InputError):
        morph([src, tgt, src], [0.0], cfg)  # the file has 2 keyframes, not 3
    assert isinstance(frames[0], PointCloud)


def test_match_with_detected_partition_lands_on_the_target():
    from facecloud.pipeline import match
    from facecloud.synthetic import scan_pair

    src, tgt, truth = scan_pair("neutral", "smile", head_motion=(4.0, 5.0), rng=4)
    cfg = Config()
    cfg.match.partition = True
    r = match(src, tgt, cfg, rng=0)
    # every landing point is on the target surface (the partition only restricts where)
    d, _ = cKDTree(tgt.xyz).query(r.target_xyz)
    assert np.median(d) < 1.0
    err = np.linalg.norm(r.target_xyz - truth.source_in_target[r.kept], axis=1)
    assert np.nanmedian(err) < 2.0
