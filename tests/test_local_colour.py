"""Landmarks from colour (facecloud.local.colour): image rebuild, lifting, registration, gates."""

from __future__ import annotations

import numpy as np
import pytest

from facecloud.cloud import Camera, PointCloud
from facecloud.config import Config, LandmarkConfig
from facecloud.errors import InputError
from facecloud.io import from_depth
from facecloud.keyframe import prepare_keyframe
from facecloud.local import colour
from facecloud.local.colour import ColourLandmarks, colour_image, lift, register_relief
from facecloud.local.landmarks import LANDMARKS
from facecloud.local.pairing import colour_landmarks


def _dome(h: int = 60, w: int = 50, hole: bool = False) -> PointCloud:
    """A range image of a smooth dome (mm) 600 mm away, with a colour ramp."""
    cam = Camera(500.0, 500.0, (w - 1) / 2, (h - 1) / 2, w, h)
    r, c = np.mgrid[0:h, 0:w]
    depth = 600.0 - 30.0 * np.exp(-(((r - h / 2) / 15.0) ** 2 + ((c - w / 2) / 12.0) ** 2))
    if hole:
        depth[20:26, 20:26] = 0.0
    rgb = np.stack([r / h, c / w, np.full_like(r, 0.5, dtype=float)], -1)
    return from_depth(depth, cam, color=rgb)


def test_colour_image_rebuilds_the_pixels():
    cloud = _dome(hole=True)
    image, has = colour_image(cloud)
    assert image.shape == (60, 50, 3) and image.dtype == np.uint8
    assert not has[22, 22] and has[0, 0]
    pix = cloud.attributes["pixel"]
    np.testing.assert_array_equal(image[pix[:, 0], pix[:, 1]], np.round(cloud.colors * 255))
    assert colour_image(cloud.replace(colors=None)) is None


def test_lift_returns_the_surface_at_a_pixel_and_rejects_holes():
    cloud = _dome(hole=True)
    pix = cloud.attributes["pixel"]
    i = int(np.flatnonzero((pix[:, 0] == 40) & (pix[:, 1] == 10))[0])
    out = lift(cloud, np.array([[40.0, 10.0], [22.5, 22.5], [-5.0, 3.0]]))
    np.testing.assert_allclose(out[0], cloud.xyz[i], atol=0.3)  # a plane over a 5 x 5 window
    assert np.all(np.isnan(out[1])) and np.all(np.isnan(out[2]))


def test_lift_rejects_a_depth_jump_and_follows_the_camera_pose():
    cam = Camera(500.0, 500.0, 24.5, 29.5, 50, 60)
    depth = np.full((60, 50), 600.0)
    depth[:, 25:] = 700.0  # a step of 100 mm between columns 24 and 25
    cloud = from_depth(depth, cam, color=np.full((60, 50, 3), 0.5))
    out = lift(cloud, np.array([[30.0, 24.5], [30.0, 10.0]]))
    assert np.all(np.isnan(out[0])) and np.all(np.isfinite(out[1]))
    T = np.eye(4)
    T[:3, 3] = [5.0, -3.0, 10.0]
    moved = cloud.transform(T)
    np.testing.assert_allclose(lift(moved, np.array([[30.0, 10.0]]))[0], out[1] + T[:3, 3])


def test_register_relief_finds_a_colour_to_depth_shift():
    rng = np.random.default_rng(0)
    cloud = _dome(h=80, w=80)
    depth = colour._depth_image(cloud)
    rc = rng.uniform(25, 55, size=(300, 2))
    # the relief the mesh would report: the dome's height at the true (shifted) pixels
    true = rc + np.array([3.0, -4.0])
    relief = 600.0 - depth[np.round(true[:, 0]).astype(int), np.round(true[:, 1]).astype(int)]
    np.testing.assert_array_equal(register_relief(depth, rc, -relief), [3.0, -4.0])
    assert register_relief(depth, rc, rng.normal(size=300)) is None  # no relief: no match


def test_colour_landmarks_moved_and_merged_with_a_file():
    lm = ColourLandmarks({"nose_tip": np.zeros(3)}, np.ones((2, 3)), np.array([1, 5]))
    T = np.eye(4)
    T[:3, 3] = [1.0, 2.0, 3.0]
    moved = lm.transformed(T)
    np.testing.assert_allclose(moved["nose_tip"], [1, 2, 3])
    np.testing.assert_allclose(moved.dense, [[2, 3, 4]] * 2)
    merged = moved.with_file({"mouth_left": [9.0, 9.0, 9.0]})
    assert merged.given == {"mouth_left"} and set(merged) == {"nose_tip", "mouth_left"}


def test_off_and_missing_extra(monkeypatch):
    cloud = _dome()
    assert colour.detect_colour_landmarks(cloud, LandmarkConfig(colour="off")) is None
    monkeypatch.setattr(colour, "available", lambda: False)
    assert colour.detect_colour_landmarks(cloud, LandmarkConfig(colour="auto")) is None
    with pytest.raises(InputError, match="facecloud\\[landmarks\\]"):
        colour.detect_colour_landmarks(cloud, LandmarkConfig(colour="on"))
    with pytest.raises(InputError, match="colours"):
        colour.detect_colour_landmarks(cloud.replace(colors=None), LandmarkConfig(colour="on"))


def test_no_colour_path_imports_nothing(monkeypatch):
    def boom(*args, **kwargs):
        raise AssertionError("the colour path ran on a scan without colour")

    monkeypatch.setattr(colour, "detect_colour_landmarks", boom)
    cloud = _dome().replace(colors=None)
    cfg = Config()
    cfg.landmarks.colour = "auto"
    assert colour_landmarks(cloud, cfg) is None
    p = prepare_keyframe(cloud, cfg, np.random.default_rng(0))
    assert p.landmarks is None


def test_mediapipe_finds_the_synthetic_face():
    pytest.importorskip("mediapipe")
    from facecloud.synthetic import scan_pair

    src, _, truth = scan_pair("neutral", "smile", head_motion=(10.0, 20.0), rng=5)
    found = colour.detect_colour_landmarks(src, LandmarkConfig(colour="auto"))
    assert found is not None and len(found.dense) > 300
    errors = [np.linalg.norm(found[k] - truth.source_landmarks[k]) for k in LANDMARKS if k in found]
    assert len(errors) >= 7 and np.mean(errors) < 5.0
    cfg = Config()
    assert cfg.landmarks.colour == "auto"  # the default: used where the extra is installed
    p = prepare_keyframe(src, cfg, np.random.default_rng(0))
    assert isinstance(p.landmarks, ColourLandmarks) and len(p.landmarks) == len(found)
    cfg.landmarks.colour = "off"
    assert prepare_keyframe(src, cfg, np.random.default_rng(0)).landmarks is None


def test_pair_gate_drops_a_misplaced_point():
    pytest.importorskip("mediapipe")
    rng = np.random.default_rng(1)
    idx = np.arange(468)
    base = rng.normal(size=(468, 3)) * 30.0
    a = ColourLandmarks({}, base, idx)
    moved = base + np.array([1.0, 0.0, 0.0])
    moved[14] += [0.0, -25.0, 0.0]  # one point 25 mm off where its neighbours go
    common, ok = colour.pair_gate(a, ColourLandmarks({}, moved, idx), reach_mm=50.0)
    np.testing.assert_array_equal(common, idx)
    assert not ok[14] and ok.sum() >= 460


def test_pair_gate_is_the_per_point_median_of_the_mesh_neighbours():
    """Against the definition: each common point's displacement to the median of its face-mesh
    neighbours' (among the common points), checked with at least two of them."""
    pytest.importorskip("mediapipe")
    from mediapipe.python.solutions.face_mesh import FACEMESH_TESSELATION

    rng = np.random.default_rng(7)
    base = rng.normal(size=(468, 3)) * 30.0
    by_neighbours = 0
    for _ in range(20):
        ia = np.flatnonzero(rng.random(468) < rng.uniform(0.3, 1.0))
        ib = np.flatnonzero(rng.random(468) < rng.uniform(0.3, 1.0))
        moved = base + rng.normal(0.0, rng.uniform(0.0, 4.0), (468, 3))
        moved[rng.random(468) < 0.1] += [0.0, 15.0, 0.0]  # misplaced on one scan
        reach = rng.uniform(10.0, 30.0)
        common, ok = colour.pair_gate(
            ColourLandmarks({}, base[ia], ia), ColourLandmarks({}, moved[ib], ib), reach
        )
        np.testing.assert_array_equal(common, np.intersect1d(ia, ib))
        d = moved[common] - base[common]
        pos = {int(m): j for j, m in enumerate(common)}
        nbs = [[] for _ in common]
        for a, b in FACEMESH_TESSELATION:
            if a in pos and b in pos:
                nbs[pos[a]].append(pos[b])
                nbs[pos[b]].append(pos[a])
        want = np.linalg.norm(d, axis=1) <= reach
        near = want.copy()
        for j, nb in enumerate(nbs):
            if len(nb) >= 2:
                want[j] &= np.linalg.norm(d[j] - np.median(d[nb], axis=0)) <= colour._AGREE_MM
        np.testing.assert_array_equal(ok, want)
        by_neighbours += int(np.sum(near & ~want))
    assert by_neighbours > 100  # the neighbour test decided many of them


def test_native_stderr_is_muted_for_the_block_and_restored(capfd):
    """MediaPipe's graph writes its start-up lines straight to file descriptor 2."""
    import os

    os.write(2, b"before\n")
    with colour._native_stderr_muted():
        os.write(2, b"from C++\n")
    os.write(2, b"after\n")
    assert capfd.readouterr().err == "before\nafter\n"


def test_the_relief_search_median_is_nanmedian():
    """``_row_median`` (one sort, NaN last) gives ``np.nanmedian``'s values, nan where a row
    has no finite value."""
    import warnings

    rng = np.random.default_rng(0)
    for trial in range(100):
        a = rng.normal(size=(rng.integers(1, 30), rng.integers(1, 40)))
        a[rng.uniform(size=a.shape) < rng.uniform()] = np.nan
        if trial % 7 == 0:
            a[0] = np.nan
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # all-nan rows
            ref = np.nanmedian(a, axis=-1, keepdims=True)
        got = colour._row_median(a, np.isfinite(a).sum(axis=-1))[:, None]
        np.testing.assert_array_equal(got, ref)
