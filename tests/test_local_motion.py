"""Local motion: landmark anchors of the patch method."""

from __future__ import annotations

import numpy as np

from conftest import DATA, moved, need
from facecloud.config import Config
from facecloud.global_motion import head_transform
from facecloud.local import local_motion
from facecloud.local.context import Pair
from facecloud.local.landmarks import detect_landmarks
from facecloud.pipeline import match, prepare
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
    tgt = tgt.transform(np.linalg.inv(head_transform(src, tgt, config, gen)))
    noses = detect_landmarks(src)["nose_tip"], detect_landmarks(tgt)["nose_tip"]
    assert np.linalg.norm(noses[0] - noses[1]) > 10.0  # the case this guards against
    landed = []
    for anchor in (0.0, 20.0):
        config.match.anchor = anchor
        landed.append(local_motion(Pair.of(src, tgt, config, 0))[1])
    np.testing.assert_array_equal(landed[0], landed[1])


def _grid(x0: float, x1: float, step: float = 1.0, offset: float = 0.0) -> np.ndarray:
    g = np.arange(x0, x1 + 1e-9, step) + offset
    u, v = (a.ravel() for a in np.meshgrid(g, np.arange(0.0, 30.0 + 1e-9, step) + offset))
    return np.column_stack([u, v, np.zeros(u.size)])


def test_fuse_averages_the_two_estimates_and_keeps_the_forward_beyond_the_other_scan():
    """Both estimates of one motion, noisy each: their mean is closer; skin only the source
    shows keeps its forward landing."""
    from facecloud.local.motion import fuse

    gen = np.random.default_rng(0)

    def motion(p):
        return p + np.column_stack([2.0 + 0.5 * np.sin(p[:, 1] / 5.0), np.zeros((len(p), 2))])

    src = _grid(0.0, 40.0)
    tgt = motion(_grid(0.0, 28.0, offset=0.5))  # the target shows only x < ~30 of the source
    noise = np.column_stack([gen.normal(0.0, 0.3, (len(src), 2)), np.zeros(len(src))])
    landed = motion(src) + noise
    # where the target's points land on the source: the motion's inverse, noisy too
    inverse = tgt - (motion(tgt) - tgt)  # the motion is a shift in x that depends on y only
    back = inverse + np.column_stack([gen.normal(0.0, 0.3, (len(tgt), 2)), np.zeros(len(tgt))])
    fused = fuse(src, landed, np.ones(len(src)), tgt, back, np.ones(len(tgt)), 1.0)
    both = src[:, 0] < 25.0
    alone = src[:, 0] > 31.0
    err = lambda p: np.linalg.norm(p - motion(src), axis=1)  # noqa: E731
    assert err(fused)[both].mean() < 0.75 * err(landed)[both].mean()
    np.testing.assert_array_equal(fused[alone], landed[alone])
    # a confident forward landing outweighs an unsure backward one
    sure = fuse(src, landed, np.ones(len(src)), tgt, back, np.full(len(tgt), 1e-3), 1.0)
    assert np.abs(sure - landed).max() < 0.01


def test_symmetric_motion_agrees_from_either_end(face_pair):
    """With ``symmetric`` the forward landing and the inverse of the backward motion agree
    better than the two one-way estimates do."""
    from scipy.spatial import cKDTree

    from facecloud.local.motion import both_ways

    src, tgt, _ = face_pair
    config = Config()
    T = head_transform(src, tgt, config, np.random.default_rng(0))
    tgt = tgt.transform(np.linalg.inv(T))
    gaps = {}
    for symmetric in (False, True):
        config.match.symmetric = symmetric
        (_, landed), (_, back) = both_ways(Pair.of(src, tgt, config, rng=0))
        # the inverse of the backward motion at the source points the target covers
        d, j = cKDTree(back).query(src.xyz, k=8)
        w = 1.0 / np.maximum(d, 1e-3)
        w /= w.sum(axis=1, keepdims=True)
        inverse = src.xyz + np.einsum("nk,nkd->nd", w, (tgt.xyz - back)[j])
        near = d[:, 0] < 1.0
        gaps[symmetric] = np.linalg.norm(landed - inverse, axis=1)[near].mean()
    assert gaps[True] < 0.5 * gaps[False]


def test_large_pairs_run_one_way_at_a_time_with_the_same_result(small_pair, monkeypatch):
    """Above ONE_WAY_AT_A_TIME points the two directions run one after the other (memory);
    the match is the same array for array."""
    import facecloud.local.motion as motion
    from facecloud.io import read

    a, b = read(small_pair[0]), read(small_pair[1])
    both = match(a, b, rng=0)
    monkeypatch.setattr(motion, "ONE_WAY_AT_A_TIME", 0)
    one = match(a, b, rng=0)
    for name in ("kept", "target_xyz", "weight", "T_target_source"):
        np.testing.assert_array_equal(getattr(both, name), getattr(one, name))
