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


def test_points_far_over_a_hole_keep_their_guess_instead_of_the_rims_plane(rng):
    """A rim's tangent plane, extrapolated far across a hole of missing data, leaves a curved surface."""

    xyz = dome(rng)
    hole = np.hypot(xyz[:, 0], xyz[:, 1]) < 18.0  # no data there in the target, nothing behind
    view = [0, 0, 500]
    src = estimate_normals(PointCloud(xyz), orientation="viewpoint", viewpoint=view)
    tgt = estimate_normals(PointCloud(xyz[~hole]), orientation="viewpoint", viewpoint=view)
    m = local_map(src, tgt, MatchConfig(), guess=src.xyz, search=TargetSearch(1.0))
    landed = src.xyz + m.d_xyz
    middle = np.hypot(xyz[:, 0], xyz[:, 1]) < 6.0  # > 10 spacings from any target point
    # the rim's plane would put them ~2 mm off the dome (12+ mm out over a 50 mm sphere)
    assert on_dome(landed[middle]).max() < 0.1
    ring = np.hypot(xyz[:, 0], xyz[:, 1]) > 22.0
    assert on_dome(landed[ring]).max() < 0.1  # the rest still lands on the target


def test_points_near_a_holes_rim_move_from_the_rims_plane_toward_their_guess_by_a_step(rng):
    """Between 3 and 10 spacings over a hole of missing data a point lands on the rim's
    tangent plane moved toward its guess by at most ``hole_step_spacings``: nearer the curved
    surface than the plane, never farther from it than the step."""
    from dataclasses import replace

    xyz = dome(rng)
    r = np.hypot(xyz[:, 0], xyz[:, 1])
    view = [0, 0, 500]
    src = estimate_normals(PointCloud(xyz), orientation="viewpoint", viewpoint=view)
    tgt = estimate_normals(PointCloud(xyz[r >= 18.0]), orientation="viewpoint", viewpoint=view)
    lands = {}
    for step in (0.0, MatchConfig().hole_step_spacings):
        cfg = replace(MatchConfig(), hole_step_spacings=step)
        m = local_map(src, tgt, cfg, guess=src.xyz, search=TargetSearch(1.0))
        lands[step] = src.xyz + m.d_xyz
    plane, stepped = lands[0.0], lands[MatchConfig().hole_step_spacings]
    near_rim = (r > 18.0 - 9.0) & (r < 18.0 - 4.0)  # 4-9 spacings from the target's points
    moved = np.linalg.norm(stepped[near_rim] - plane[near_rim], axis=1)
    assert moved.max() <= MatchConfig().hole_step_spacings + 1e-9
    assert on_dome(stepped[near_rim]).mean() < 0.5 * on_dome(plane[near_rim]).mean()
