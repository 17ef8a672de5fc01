"""Landing on the target's surface: tangent planes, openings, holes of missing data."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from conftest import dome, on_dome
from facecloud.cloud import PointCloud
from facecloud.config import MatchConfig
from facecloud.local.landing import TargetSearch, land_on_surface, local_map, surface_behind
from facecloud.normals import estimate_normals


def test_land_on_surface_keeps_tangential_and_snaps_normal_offset():
    q = np.array([[[0.0, 0, 0], [1.0, 0, 0], [0.0, 1, 0], [1.0, 1, 0]]])  # plane z = 0
    nq = np.tile([0.0, 0.0, 1.0], (1, 4, 1))
    w = np.full((1, 4), 0.25)
    guess = np.array([[0.8, 0.1, 2.0]])
    moved = land_on_surface(q, w, nq, guess)
    np.testing.assert_allclose(np.einsum("nk,nkd->nd", w, moved), [[0.8, 0.1, 0.0]])
    np.testing.assert_allclose(land_on_surface(q, w, nq, None), q)


def test_land_on_surface_clamps_only_over_an_opening():
    # one corresponding set on the plane z=0 around the origin, radius ~1; the guess 10 to the side
    ring = np.array(
        [[np.cos(a), np.sin(a), 0.0] for a in np.linspace(0, 2 * np.pi, 8, endpoint=False)]
    )
    q = ring[None].repeat(2, axis=0)
    w = np.full((2, 8), 1 / 8)
    nq = np.tile([0.0, 0.0, 1.0], (2, 8, 1))
    guess = np.array([[10.0, 0.0, 3.0], [10.0, 0.0, 3.0]])
    hang, rim = np.einsum("nk,nkd->nd", w, land_on_surface(q, w, nq, guess, opening=[False, True]))
    np.testing.assert_allclose(hang, [10.0, 0.0, 0.0], atol=1e-12)  # missing data: fill the hole
    np.testing.assert_allclose(rim, [1.0, 0.0, 0.0], atol=1e-12)  # an opening: stop at the rim


def test_points_over_a_hole_of_missing_data_keep_their_colour(rng):

    g = np.arange(-30, 30, 1.0)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    xyz = np.column_stack([x, y, 0.02 * (x**2 + y**2) / 30 + rng.normal(0, 0.02, x.size)])
    hole = np.hypot(x, y) < 8.0  # the target scan has no data there, and nothing behind it
    red, blue = np.tile([0.9, 0.1, 0.1], (len(x), 1)), np.tile([0.1, 0.1, 0.9], (len(x), 1))
    src = estimate_normals(
        PointCloud(xyz, colors=red), orientation="viewpoint", viewpoint=[0, 0, 500]
    )
    tgt = estimate_normals(
        PointCloud(xyz[~hole], colors=blue[~hole]), orientation="viewpoint", viewpoint=[0, 0, 500]
    )
    m = local_map(src, tgt, MatchConfig(), guess=src.xyz, search=TargetSearch(1.0))
    at_one = src.colors + m.d_colors
    inside = np.hypot(x, y) < 4.0  # farther than 3 spacings from any target point
    outside = np.hypot(x, y) > 12.0
    np.testing.assert_allclose(at_one[inside], red[inside], atol=1e-9)  # no rim colour smeared in
    np.testing.assert_allclose(
        at_one[outside], blue[outside], atol=1e-6
    )  # eq. 2 reaches the target


def test_a_wide_gap_is_looked_through_with_a_wider_beam():
    """Over a mouth whose depth-step rim was trimmed (a ring of no data), the cavity is seen."""
    g = np.arange(-40.0, 40.0, 1.0)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    r = np.hypot(x, y)
    skin = np.column_stack([x, y, np.zeros_like(x)])
    cavity = np.column_stack([x, y, np.full_like(x, -20.0)])[r < 6.0]  # inside, 20 mm deep
    mouth = np.vstack([skin[r > 16.0], cavity])  # skin trimmed back to 16 mm around it
    hole = skin[r > 8.0]  # a plain hole of missing data: nothing behind it
    view = np.array([0.0, 0.0, 500.0])
    up = np.array([[0.0, 0.0, 1.0]])

    def behind(cloud, p, wide):
        tree = cKDTree(cloud)
        gap = np.array([tree.query(p)[0]]) if wide else None
        return bool(surface_behind(np.array([p]), up, tree, 1.0, view, gap=gap)[0])

    p = [8.0, 0.0, 0.0]  # over the ring, 9 mm from the skin, 3 mm beside the cavity's edge
    assert not behind(mouth, p, wide=False)  # a thin beam straight back misses the cavity
    assert behind(mouth, p, wide=True)
    assert not behind(hole, [0.0, 0.0, 0.0], wide=True)  # the hole's own rim is not "behind"


def test_points_over_a_hole_move_with_the_nearest_skin_that_landed(rng):
    """Over a hole of missing data the rim's tangent plane, extrapolated, leaves a curved
    surface; with ``move_holes`` those points move with the skin that landed instead."""
    xyz = dome(rng)
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    shift = np.array([0.0, 0.0, -3.0])  # the target: the dome moved 3 mm, a hole in its top
    view = [0, 0, 500]
    src = estimate_normals(PointCloud(xyz), orientation="viewpoint", viewpoint=view)
    tgt = estimate_normals(
        PointCloud(xyz[r >= 18.0] + shift), orientation="viewpoint", viewpoint=view
    )
    cfg = MatchConfig()
    maps = [
        local_map(src, tgt, cfg, guess=src.xyz + shift, search=TargetSearch(1.0), move_holes=m)
        for m in (False, True)
    ]
    plane, moved = (src.xyz + m.d_xyz for m in maps)

    def off(p):
        return on_dome(p - shift)

    middle = r < 6.0  # > 12 spacings from any target point
    assert off(plane[middle]).min() > 1.0  # the rim's plane, 12+ mm out over a 50 mm sphere
    hang = cKDTree(tgt.xyz).query(plane)[0] > cfg.gap_spacings
    assert hang[middle].all() and not hang[r > 19.0].any()
    # moved by the rim's 3 mm: on the moved dome (its points' noise 0.02 mm)
    assert off(moved[hang]).mean() < 0.05 and off(moved[hang]).max() < 0.2
    np.testing.assert_array_equal(moved[~hang], plane[~hang])  # the rest as they landed
    # a shift turns no normal: what is left is the noise of the normals along the hole's rim
    turn = [np.abs(m.d_normals[hang]).max() for m in maps]
    assert turn[1] < 0.06 < turn[0]
    np.testing.assert_array_equal(maps[1].weight, maps[0].weight)
