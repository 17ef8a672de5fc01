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
    # (to a rounding: a segment computed the other way round ends there, moved by T T^-1)
    for frame, key in ((frames[0], prepared[0]), (frames[2], prepared[1])):
        np.testing.assert_allclose(shown(frame), key.xyz, rtol=0, atol=1e-9)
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


def _random_segment(rng, n=40, e=30, articulated=True):
    """A segment of random increments: n source rows, e target rows, fades and a torso."""
    from scipy.spatial.transform import Rotation

    from facecloud.segment import Articulation, Segment

    m = n + e
    T, D = np.eye(4), np.eye(4)
    T[:3, :3], T[:3, 3] = Rotation.from_rotvec([0.1, -0.3, 0.2]).as_matrix(), [5.0, -2.0, 30.0]
    D[:3, :3], D[:3, 3] = Rotation.from_rotvec([0.0, 0.15, -0.05]).as_matrix(), [1.0, 3.0, -2.0]
    nrm = rng.normal(size=(m, 3))
    return Segment(
        xyz0=rng.normal(size=(m, 3)) * 40,
        d_xyz=rng.normal(size=(m, 3)) * 3,
        normals0=nrm / np.linalg.norm(nrm, axis=1, keepdims=True),
        d_normals=rng.normal(size=(m, 3)) * 0.1,
        colors0=rng.uniform(size=(m, 3)),
        d_colors=rng.normal(size=(m, 3)) * 0.2,
        weight=rng.uniform(size=m),
        T_target_source=T,
        n_source=n,
        opacity0=np.r_[np.full(n, 1.5), np.full(e, -0.5)],
        d_opacity=np.r_[np.full(n, -2.0), np.full(e, 2.0)],
        radius=rng.uniform(1.0, 2.0, size=m),
        d_radius=rng.uniform(-0.5, 0.5, size=m),
        shown0=np.r_[np.full(n, 1.5), np.full(e, -0.5)],
        d_shown=np.r_[np.full(n, -2.0), np.full(e, 2.0)],
        articulation=Articulation(D, rng.uniform(size=m)) if articulated else None,
    )


@pytest.mark.parametrize("articulated", [False, True])
def test_a_reversed_segment_runs_the_same_frames_backward(articulated):
    seg = _random_segment(np.random.default_rng(3), articulated=articulated)
    rev = seg.reversed()
    n, m = seg.n_source, len(seg.xyz0)
    order = np.r_[n:m, 0:n]
    assert rev.n_source == m - n
    np.testing.assert_allclose(rev.T_target_source @ seg.T_target_source, np.eye(4), atol=1e-12)
    for u in (0.0, 0.2, 0.5, 0.73, 1.0):
        a, b = rev.frame(u), seg.frame(1.0 - u)
        np.testing.assert_allclose(a.xyz, b.xyz[order], atol=1e-9)
        np.testing.assert_allclose(a.normals, b.normals[order], atol=1e-12)
        np.testing.assert_allclose(a.colors, b.colors[order], atol=1e-12)
        np.testing.assert_allclose(
            a.attributes["opacity"], b.attributes["opacity"][order], atol=1e-6
        )
        np.testing.assert_allclose(a.attributes["radius"], b.attributes["radius"][order], atol=1e-6)
        if u != 0.5:
            np.testing.assert_allclose(rev.shown(u), seg.shown(1.0 - u)[order], atol=1e-6)
    twice = rev.reversed()  # and back: the segment itself
    for u in (0.0, 0.4, 1.0):
        np.testing.assert_allclose(twice.frame(u).xyz, seg.frame(u).xyz, atol=1e-9)


def test_splats_grow_with_the_stretch_of_the_motion_and_keep_their_scans_radii_at_keyframes():
    """A source grid pulled apart to twice its spacing (x) and a target grid squeezed onto
    half of it: each row's radius is its own scan's at its own keyframe and grows with its
    neighbourhood's stretch toward the other's (capped), never shrinks."""
    from facecloud.pair import STRETCH_CAP, stretched_radii

    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    src = np.column_stack([g, np.zeros(len(g))])
    tgt = src + np.array([100.0, 0.0, 0.0])
    n = len(src)
    pulled = src * [2.0, 1.0, 1.0]  # x spacing doubled at u = 1
    squeezed = tgt * [0.5, 1.0, 1.0] - [50.0, 0.0, 0.0]  # the target's start, x spacing halved
    xyz0 = np.vstack([src, squeezed])
    d_xyz = np.vstack([pulled - src, tgt - squeezed])
    m = len(xyz0)
    r = np.full(m, 1.5)
    r0, d_r = stretched_radii(xyz0, xyz0 + d_xyz, n, r)
    inner = np.all((g > 1) & (g < 18), axis=1)  # away from the grid's edges
    at = lambda u: r0 + u * d_r  # noqa: E731
    # the source: its own radius at u = 0; at u = 1 grown by its farthest neighbour's stretch
    np.testing.assert_allclose(at(0.0)[:n], 1.5)
    stretch = at(1.0)[:n][inner] / 1.5
    assert np.all((stretch > 1.2) & (stretch <= 2.0 + 1e-9))
    # the target: its own radius at u = 1; squeezed at u = 0, so it does not grow
    np.testing.assert_allclose(at(1.0)[n:], 1.5)
    np.testing.assert_allclose(at(0.0)[n:], 1.5)
    # a stretch past the cap is capped
    end = np.vstack([src * [9.0, 9.0, 1.0], tgt])
    r0, d_r = stretched_radii(xyz0, end, n, r)
    np.testing.assert_allclose((r0 + d_r)[:n][inner], 1.5 * STRETCH_CAP)


def test_splats_grow_on_both_edges_of_a_tear_and_nowhere_else():
    """A source grid whose right half moves 2 spacings away from its left half: the splats
    of the two columns along the tear grow (they must reach across it), those of the
    columns farther away, whose neighbourhoods move rigidly, keep their radius."""
    from facecloud.pair import stretched_radii

    g = np.stack(np.meshgrid(np.arange(20.0), np.arange(20.0)), -1).reshape(-1, 2)
    src = np.column_stack([g, np.zeros(len(g))])
    right = g[:, 0] >= 10
    end = src + np.where(right, 2.0, 0.0)[:, None] * [1.0, 0.0, 0.0]
    r = np.full(len(src), 1.5)
    r0, d_r = stretched_radii(src, end, len(src), r)
    grow = (r0 + d_r) / r0
    rows = (g[:, 1] > 1) & (g[:, 1] < 18)
    edge = rows & np.isin(g[:, 0], (9.0, 10.0))
    far = rows & ((g[:, 0] < 7) | (g[:, 0] > 12)) & (g[:, 0] > 1) & (g[:, 0] < 18)
    # the farthest of 8 neighbours across the tear: (3, 1) instead of (1, 1) apart
    np.testing.assert_allclose(grow[edge], np.sqrt(10.0) / np.sqrt(2.0))
    np.testing.assert_allclose(grow[far], 1.0)
    np.testing.assert_allclose(r0, 1.5)


def test_b_to_a_is_a_to_b_run_backward(sequence):
    """With the cross-fade one motion serves both directions: every frame of B -> A is the
    frame of A -> B at 1 - t (the same points, the same files)."""
    config = Config()
    a, b = sequence[:2]
    ts = [0.0, 0.3, 0.5, 1.0]
    ab = animate([a, b], config, rng=0)
    ba = animate([b, a], config, rng=0)
    for t in ts:
        one, other = ba.frame(t), ab.frame(1.0 - t)
        order = np.lexsort(one.xyz.T)
        back = np.lexsort(other.xyz.T)
        np.testing.assert_allclose(one.xyz[order], other.xyz[back], atol=1e-6)
        np.testing.assert_allclose(one.colors[order], other.colors[back], atol=1e-9)
        if t != 0.5:
            f, g = ba.frame_file(t), ab.frame_file(1.0 - t)
            assert len(f) == len(g)
            d, _ = cKDTree(g.xyz).query(f.xyz)
            assert d.max() < 1e-6


def test_a_cross_fade_frame_names_each_points_scan_for_the_renderer(sequence):
    """A frame's ``layer`` is 0 for the source's points and 1 for the joined target's; at a
    keyframe time only one scan shows, and the frame renders as it would without layers."""
    from facecloud.render import fit_camera, render

    animation = animate(sequence[:2], Config(), rng=0)
    n = animation.segments[0].n_source
    half = animation.frame(0.5)
    layer = np.asarray(half.attributes["layer"])
    assert len(half) > n and np.array_equal(layer, (np.arange(len(half)) >= n).astype(np.uint8))
    start = animation.frame(0.0)
    camera = fit_camera(start, width=160, height=160)
    plain = start.replace(attributes={k: v for k, v in start.attributes.items() if k != "layer"})
    assert np.array_equal(render(start, camera), render(plain, camera))
    # at t = 0.5 both scans show: the layered coverage is never below the single surface's
    a = render(half, camera, return_alpha=True)[..., 3].astype(int)
    unlayered = half.replace(attributes={k: v for k, v in half.attributes.items() if k != "layer"})
    b = render(unlayered, camera, return_alpha=True)[..., 3].astype(int)
    assert (a >= b - 1).all() and a.sum() > b.sum()
