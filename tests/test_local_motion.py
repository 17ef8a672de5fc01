"""Local motion: landmark anchors of the patch method."""

from __future__ import annotations

import numpy as np

from conftest import DATA, moved, need
from facecloud.config import Config
from facecloud.local import local_motion
from facecloud.local.landmarks import detect_landmarks
from facecloud.pipeline import align, match, prepare
from facecloud.synthetic import scan_pair


def test_mouth_anchors_carry_the_jaw_that_geometry_cannot_see():
    """Geometry only (no colour): the opening jaw slides the chin along itself."""
    src, tgt, truth = scan_pair("neutral", "jaw_open", head_motion=(5.0, 10.0), rng=3)
    src, tgt = src.replace(colors=None), tgt.replace(colors=None)
    errors = {}
    for anchor in (0.0, 20.0):
        config = Config()
        config.match.anchor = anchor
        m = match(src, tgt, config, rng=0)
        true_xyz = truth.source_in_target[m.kept]
        ok = ~np.asarray(src.attributes["outlier"])[m.kept] & np.all(np.isfinite(true_xyz), axis=1)
        moving = ok & (
            np.linalg.norm(true_xyz - moved(src.xyz[m.kept], truth.T_target_source), axis=1) > 10
        )
        err = np.linalg.norm(m.target_xyz - true_xyz, axis=1)
        errors[anchor] = (err[ok].mean(), err[moving].mean())
    (all_free, jaw_free), (all_anchored, jaw_anchored) = errors[0.0], errors[20.0]
    assert jaw_free > 20.0  # without anchors most of the jaw's slide is missed (34.6 mm)
    assert jaw_anchored < 0.7 * jaw_free  # 21.5 mm with the lips anchored
    assert all_anchored < 0.8 * all_free  # 6.2 -> 4.2 mm over the face


def test_landmarks_that_disagree_anchor_nothing():
    """Real Kinect scans where detection fails (nose tips 60-160 mm apart): no anchors at all."""
    from facecloud.io import read

    folder = need(DATA / "rap3df" / "subject_07RI3W42UF")
    config = Config()
    gen = np.random.default_rng(0)
    src, _ = prepare(read(folder / "front_depth.png"), config, gen)
    tgt, _ = prepare(read(folder / "down_depth.png"), config, gen)
    tgt = tgt.transform(np.linalg.inv(align(src, tgt, config, gen)))
    noses = detect_landmarks(src)["nose_tip"], detect_landmarks(tgt)["nose_tip"]
    assert np.linalg.norm(noses[0] - noses[1]) > 10.0  # the case this guards against
    landed = []
    for anchor in (0.0, 20.0):
        config.match.anchor = anchor
        landed.append(local_motion(src, tgt, config.match, config.landmarks, config.morph, 0)[1])
    np.testing.assert_array_equal(landed[0], landed[1])
