"""No blanks: where the target-only points start."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import dome, on_dome
from facecloud.cloud import Camera, PointCloud
from facecloud.config import Config, MatchConfig, MorphConfig
from facecloud.local.blanks import field_start
from facecloud.local.context import Pair
from facecloud.normals import estimate_normals


def test_target_only_points_start_on_the_source_surface_unless_hidden_far_behind_it(rng):
    """The field's start off the source's surface is lifted onto it; a cavity far behind waits."""
    view = [0, 0, 500]
    src = estimate_normals(PointCloud(dome(rng)), orientation="viewpoint", viewpoint=view)
    g = np.arange(-4.0, 4.0 + 1e-9, 1.0)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    skin = np.column_stack([u + 10.0, v, np.sqrt(50.0**2 - (u + 10.0) ** 2 - v**2)])
    pressed = skin - [0.0, 0.0, 2.0]  # target-only skin 2 mm behind the source's (lips pressed)
    cavity = np.column_stack([u - 10.0, v, np.full(u.size, 30.0)])  # ~19 mm behind the skin
    extra = PointCloud(
        np.vstack([pressed, cavity]),
        normals=np.tile([0.0, 0.0, 1.0], (2 * u.size, 1)),
    )
    # the field's guess: the pressed skin 3 mm off the source's surface, the cavity in place
    guess = extra.xyz + np.vstack([np.tile([0.0, 0.0, -1.0], (u.size, 1)), np.zeros_like(cavity)])
    start = field_start(extra, src, guess, MatchConfig(), MorphConfig(), 1.0)
    assert on_dome(start[: u.size]).max() < 0.1  # lifted onto the source's surface...
    # ...straight "above" themselves (tangential position kept)
    assert np.abs(start[: u.size, :2] - pressed[:, :2]).max() < 1.0
    np.testing.assert_allclose(start[u.size :], cavity)  # hidden by the skin: waits in place


def test_backward_points_run_from_their_landing_and_hidden_ones_wait(rng):
    """Every target point joins from where it lands on the source; a cavity far behind the
    source's surface that no source point reaches, that faces the source's sensor and lands
    on the skin in front of it, holds still and fades in; the same cavity landing beside
    itself, or facing away (the back of a head), moves."""
    from facecloud.local.blanks import backward
    from facecloud.local.landing import LocalMap

    view = [0, 0, 500]
    src = estimate_normals(PointCloud(dome(rng)), orientation="viewpoint", viewpoint=view)
    g = np.arange(-4.0, 4.0 + 1e-9, 1.0)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    skin = np.column_stack([u + 10.0, v, np.sqrt(50.0**2 - (u + 10.0) ** 2 - v**2)])
    cavity = np.column_stack([u - 10.0, v, np.full(u.size, 30.0)])  # ~19 mm behind the skin
    tgt = PointCloud(np.vstack([skin, cavity]), normals=np.tile([0.0, 0.0, 1.0], (2 * u.size, 1)))
    n = u.size
    shift = np.tile([1.5, 0.0, 0.0], (len(tgt), 1))  # where the motion says they come from
    above = cavity.copy()
    above[:, 2] = np.sqrt(50.0**2 - cavity[:, 0] ** 2 - cavity[:, 1] ** 2)  # the skin in front
    landed = src.xyz  # the source's points land where they are: on the skin, not the cavity
    morph = MorphConfig()
    pair = Pair.of(src, tgt, Config(morph=morph))
    assert pair.target.spacing == pytest.approx(1.0, rel=1e-3)  # the unit of the thresholds
    # the cavity facing away from the source's sensor (no camera: its normals say the way)
    away = tgt.replace(normals=tgt.normals * np.r_[np.ones(n), -np.ones(n)][:, None])
    for target, cavity_lands_on, waits in (
        (tgt, above, True),
        (tgt, cavity - shift[n:], False),
        (away, above, False),
    ):
        pair = Pair.of(src, target, Config(morph=morph))
        back = np.vstack([skin - shift[:n], cavity_lands_on])
        d = back - target.xyz
        motion = LocalMap(
            d_xyz=d, d_normals=np.zeros_like(d), d_colors=None, weight=np.ones(len(target))
        )
        extra = backward(pair, motion, back, landed)
        np.testing.assert_allclose(extra.xyz0 + extra.d_xyz, target.xyz)  # at u=1 each is itself
        np.testing.assert_allclose(extra.xyz0[:n], skin - shift[:n])  # skin runs from its landing
        # the cavity waits in place (and fades in), or runs from beside itself
        np.testing.assert_allclose(extra.xyz0[n:], cavity if waits else cavity_lands_on)
        assert not extra.uncovered[:n].any() and extra.uncovered[n:].all()
        np.testing.assert_array_equal(extra.index, np.arange(len(target)))


def test_skin_behind_a_hand_that_came_in_stays_and_skin_the_face_hides_moves(rng):
    """A hand only the target shows (no source point lands near it) in front of part of the
    face: the source points it hides from the target's sensor stay (they are not seen
    moving); without the hand nothing is held, though the same skin may be out of sight."""
    from facecloud.local.blanks import behind_new_surface

    view = [0, 0, 500]
    src = estimate_normals(PointCloud(dome(rng)), orientation="viewpoint", viewpoint=view)
    g = np.arange(-6.0, 6.0 + 1e-9, 1.0)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    hand = np.column_stack([u + 10.0, v, np.full(u.size, 90.0)])  # ~40 mm in front of the skin
    face = PointCloud(src.xyz.copy(), normals=src.normals)
    with_hand = PointCloud(
        np.vstack([face.xyz, hand]),
        normals=np.vstack([face.normals, np.tile([0.0, 0.0, 1.0], (u.size, 1))]),
    )
    landed = src.xyz  # every source point lands on its own place of the face
    held = behind_new_surface(src, with_hand, landed, 1.0, MorphConfig())
    # no camera: toward the sensor is along the normals, which spread from the dome's centre
    # (a point at x reaches the hand's plane near 1.8 x): the hand (x 4-16) hides x ~ 2-9
    x, y = src.xyz[:, 0], src.xyz[:, 1]
    under = (x >= 3.0) & (x <= 8.0) & (np.abs(y) <= 3.0)
    outside = (x < 0.0) | (x > 12.0) | (np.abs(y) > 8.0)
    assert held[under].all() and not held[outside].any()
    assert not behind_new_surface(src, face, landed, 1.0, MorphConfig()).any()
    # with the target's sensor known (at z = 500): the hand's shadow from there, 10 % wider
    T = np.eye(4)
    T[2, 3] = 500.0
    sensor = Camera(fx=500.0, fy=500.0, cx=100.0, cy=100.0, width=200, height=200, T_cloud_camera=T)
    seen = behind_new_surface(src, with_hand.replace(camera=sensor), landed, 1.0, MorphConfig())
    under = (x >= 6.0) & (x <= 15.0) & (np.abs(y) <= 5.0)
    outside = (x < 3.0) | (x > 19.0) | (np.abs(y) > 8.0)
    assert seen[under].all() and not seen[outside].any()
    # the same hand in the source too (points land on it): what it hides is hidden by
    # surface both scans show, like a turned head's far cheek, and moves as found
    both = PointCloud(with_hand.xyz.copy(), normals=with_hand.normals)
    assert not behind_new_surface(both, with_hand, both.xyz, 1.0, MorphConfig()).any()


def test_a_target_point_starts_where_and_with_the_colour_the_forward_motion_carries_onto_it(rng):
    """The forward motion's landings carry the source's skin onto the target points they
    cover: its place (the motion's inverse, on the source's surface) and its colour (a
    landing on the point itself dominates); points no moving landing covers, and landings
    of held points, carry nothing."""
    from facecloud.local.blanks import carried

    g = np.arange(0.0, 20.0)
    tgt_xyz = np.column_stack([a.ravel() for a in np.meshgrid(g, g)] + [np.zeros(400)])
    target = PointCloud(tgt_xyz, colors=np.full((400, 3), 0.2))
    order = rng.permutation(400)  # each source point lands on one target point
    landed = tgt_xyz[order] + rng.normal(0.0, 0.01, (400, 3))
    ramp = np.clip(
        landed[:, :1] / 20.0, 0.0, 1.0
    )  # the source's colour: a ramp over where its skin lands
    src_colors = np.hstack([ramp, 1.0 - ramp, np.full((400, 1), 0.5)])
    src_colors[0] = 1.0  # one white point amid the ramp
    # the source: the target's plane moved by 3 along z and slid by 0.4 along x
    src_xyz = landed + np.array([0.4, 0.0, 3.0])
    src_xyz[:, 2] = 3.0
    normals = np.tile([0.0, 0.0, 1.0], (400, 1))
    source = PointCloud(src_xyz, normals=normals, colors=src_colors)
    moving = np.ones(400, dtype=bool)
    moving[1] = False  # held in place: its landing carries nothing
    out = carried(source, landed, moving, target, 1.0, 1.3)
    assert out.where.all()
    inner = (tgt_xyz[:, :2] >= 2).all(axis=1) & (tgt_xyz[:, :2] <= 17).all(axis=1)
    for special in tgt_xyz[order[:2]]:  # away from the white and the held point
        inner &= np.linalg.norm(tgt_xyz - special, axis=1) > 1.5
    np.testing.assert_allclose(out.colors[inner, 0], tgt_xyz[inner, 0] / 20.0, atol=0.02)
    assert out.colors[order[0]].min() > 0.75  # the landing on the point itself dominates
    # the start: the inverse of the motion (slid back), on the source's plane z = 3
    np.testing.assert_allclose(out.start[inner], tgt_xyz[inner] + [0.4, 0.0, 3.0], atol=0.05)
    # no moving landing within reach: nothing carried, the point's own place and colour
    far = carried(source, landed + np.array([0.0, 0.0, 5.0]), moving, target, 1.0, 1.3)
    assert not far.where.any()
    np.testing.assert_array_equal(far.colors, target.colors)
    np.testing.assert_array_equal(far.start, target.xyz)
    assert carried(source.replace(colors=None), landed, moving, target, 1.0, 1.3).colors is None
    assert carried(source, landed, np.zeros(400, dtype=bool), target, 1.0, 1.3) is None
