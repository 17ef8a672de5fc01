"""Landmarks: detected from curvature discontinuities, or read from a JSON file."""

from __future__ import annotations

import json

import numpy as np
import pytest

from conftest import DATA, need
from facecloud.config import Config, LandmarkConfig
from facecloud.errors import InputError
from facecloud.local.landmarks import LANDMARKS, detect_landmarks, face_frame, load_landmarks
from facecloud.pipeline import prepare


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


def _errors(cloud, truth):
    lm = detect_landmarks(cloud, LandmarkConfig())
    return {k: float(np.linalg.norm(lm[k] - truth[k])) for k in LANDMARKS}


def test_open_mouth_corners_come_from_the_rim_of_the_lips():
    from facecloud.synthetic import scan_pair

    s, _, truth = scan_pair("jaw_open", "jaw_open", head_motion=(4.0, 5.0), rng=3)
    cloud = prepare(s, Config(), np.random.default_rng(0))[0]
    fissure = _errors(cloud, truth.source_landmarks)
    # measured: mean 2.6 mm, mouth corners 1.9 / 7.8 mm (the creased points near the
    # anthropometric prior they start from: 13.7 / 11.4 mm)
    assert np.mean(list(fissure.values())) < 3.5
    assert max(fissure["mouth_right"], fissure["mouth_left"]) < 10.0
    assert fissure["mouth_right"] + fissure["mouth_left"] < 0.5 * (13.7 + 11.4)
    with pytest.raises(InputError, match="border"):
        detect_landmarks(cloud, border=np.zeros(3, dtype=bool))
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
        ({"keyframes": [{"nose_tip": ["a", "b", "c"]}, {}]}, r"\[x, y, z\]"),
        ({"keyframes": [{"nose_tip": [1, [2], 3]}, {}]}, r"\[x, y, z\]"),
        ({"keyframes": [{"nose_tip": [True, 1, 2]}, {}]}, r"\[x, y, z\]"),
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
