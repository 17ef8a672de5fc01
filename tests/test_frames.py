"""Frames faithful to the scans: each keyframe reproduced, a still face still, no jump at a keyframe."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facecloud.cloud import median_spacing
from facecloud.config import Config
from facecloud.pipeline import animate, morph, prepare_keyframes
from facecloud.synthetic import scan_sequence


@pytest.fixture(scope="module")
def sequence():
    clouds, _ = scan_sequence(["neutral", "smile", "jaw_open"], head_motion=(4.0, 6.0), rng=21)
    return clouds


def shown(cloud):
    opacity = cloud.attributes.get("opacity")
    return cloud.xyz if opacity is None else cloud.xyz[opacity >= 0.5]


def test_every_keyframe_time_shows_that_keyframe(sequence):
    config = Config()
    prepared = [p.cloud for p in prepare_keyframes(sequence, config, np.random.default_rng(0))]
    frames = morph(sequence, [0.0, 0.999, 1.0, 2.0], config, rng=0)
    # at t = 0 and t = 1 (segment 1's start) exactly the prepared keyframe's points are shown
    np.testing.assert_array_equal(shown(frames[0]), prepared[0].xyz)
    np.testing.assert_array_equal(shown(frames[2]), prepared[1].xyz)
    for frame, key in ((frames[1], prepared[1]), (frames[3], prepared[2])):
        # arriving at a keyframe: every shown point lies on that keyframe's surface...
        d, _ = cKDTree(key.xyz).query(shown(frame))
        spacing = median_spacing(key.xyz)
        assert d.max() < config.morph.fade_spacings * spacing + 0.05 * spacing
        # ...and the keyframe is covered as its own points cover it
        back, _ = cKDTree(shown(frame)).query(key.xyz)
        assert np.mean(back > 1.5 * spacing) < 0.01


def test_morphing_a_scan_with_itself_leaves_it_unchanged(sequence):
    a = sequence[0]
    frames = morph([a, a], [0.0, 0.3, 0.7, 1.0], Config(), rng=0)
    spacing = median_spacing(frames[0].xyz)
    for f in frames[1:]:
        assert len(f) == len(frames[0])
        np.testing.assert_allclose(f.xyz, frames[0].xyz, atol=0.02 * spacing)
        np.testing.assert_allclose(f.colors, frames[0].colors, atol=0.5 / 255)
        assert np.all(f.attributes["opacity"] == 1.0)


def test_no_jump_across_an_interior_keyframe(sequence):
    frames = morph(sequence, [0.98, 1.0, 1.02], Config(), rng=0)
    before, at, after = (shown(f) for f in frames)
    spacing = median_spacing(at)
    for a, b in ((before, at), (at, after), (before, after)):
        d_ab = cKDTree(b).query(a)[0].mean()
        d_ba = cKDTree(a).query(b)[0].mean()
        assert 0.5 * (d_ab + d_ba) < 0.6 * spacing


def test_points_fade_in_and_out_within_the_fade_time(sequence):
    config = Config()
    config.morph.crossfade = False  # only the target points no source point covers join
    anim = animate(sequence[:2], config, rng=0)
    seg = anim.segments[0]
    n = seg.n_source
    w = config.morph.fade_time
    o = {u: anim.frame(u).attributes["opacity"] for u in (0.0, w / 2, w, 1 - w, 1.0)}
    extra = slice(n, None)
    assert np.all(o[0.0][extra] == 0.0) and np.all(o[w][extra] == 1.0)
    assert np.allclose(o[w / 2][extra], 0.5)
    vanish = seg.d_opacity[:n] < 0
    assert vanish.any() and np.all(o[0.0][:n] == 1.0) and np.all(o[1 - w][:n] == 1.0)
    assert np.all(o[1.0][:n][vanish] == 0.0) and np.all(o[1.0][:n][~vanish] == 1.0)


def test_no_fades_when_switched_off(sequence):
    config = Config()
    config.morph.fade_spacings = 0.0
    config.morph.crossfade = False
    frame = morph(sequence[:2], [0.0], config, rng=0)[0]
    assert "opacity" not in frame.attributes


def test_crossfade_swaps_every_place_once_and_both_ways_alike(sequence):
    config = Config()
    assert config.morph.crossfade  # the default
    a, b = sequence[:2]
    ab = animate([a, b], config, rng=0).segments[0]
    ba = animate([b, a], config, rng=0).segments[0]
    n_a, n_b = ab.n_source, ba.n_source
    # each direction holds both scans' points, its source's first
    assert len(ab.xyz0) == len(ba.xyz0) == n_a + n_b
    for seg, n in ((ab, n_a), (ba, n_b)):
        opacity = lambda u, seg=seg: np.clip(seg.opacity0 + u * seg.d_opacity, 0, 1)  # noqa: E731
        # the source's points are shown until they swap, the other scan's from then on
        assert np.all(opacity(0.0)[:n] == 1) and np.all(opacity(0.0)[n:] == 0)
        assert np.all(opacity(1.0)[n:] == 1)
        assert np.mean(opacity(1.0)[:n] == 0) > 0.95
        # the target's points come in over the first part, the source's go over the last,
        # place by place; in the middle both scans show
        assert 0.1 < np.mean(opacity(0.2)[n:] == 1) < 0.9
        assert 0.1 < np.mean(opacity(0.8)[:n] == 0) < 0.9
        assert np.mean(opacity(0.5) == 1) > 0.95
    # the half-way frames from either side are one face: both hold both scans' points,
    # each moving along one motion estimated both ways
    h_ab, h_ba = morph([a, b], [0.5], config, rng=0)[0], morph([b, a], [0.5], config, rng=0)[0]
    spacing = median_spacing(shown(h_ab))
    d = cKDTree(shown(h_ba)).query(shown(h_ab))[0].mean()
    assert d < 0.16 * spacing
