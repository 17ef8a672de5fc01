"""Local rigid patches: the field sees tangential motion that nearest neighbours cannot."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud
from facecloud.config import MatchConfig
from facecloud.local.patch import carry_field, intensity_gradient, patch_field
from facecloud.normals import estimate_normals


def _bumpy_sheet(shift_x: float, rng, spacing: float = 1.0, noise: float = 0.05):
    """A 120 x 120 mm sheet with three smooth bumps, sampled on a jittered grid, the bumps shifted."""
    g = np.arange(-60, 60, spacing)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    x = x + rng.uniform(-0.3, 0.3, x.size)
    y = y + rng.uniform(-0.3, 0.3, y.size)
    centres = [(-25.0, 0.0), (20.0, 20.0), (15.0, -25.0)]

    def height(u, v):
        return sum(
            8.0 * np.exp(-((u - cx) ** 2 + (v - cy) ** 2) / (2 * 9.0**2)) for cx, cy in centres
        )

    # the material point (x, y) is carried to (x + shift, y): skin sliding with its bumps
    xyz = np.column_stack([x + shift_x, y, height(x, y) + rng.normal(0, noise, x.size)])
    return xyz, np.column_stack([x, y, height(x, y)])


def test_patches_recover_a_tangential_slide_that_nearest_neighbours_miss(rng):
    src_xyz, _ = _bumpy_sheet(0.0, rng)
    tgt_xyz, _ = _bumpy_sheet(0.0, rng)
    tgt_xyz[:, 0] += 4.0  # the whole skin slides 4 mm along x; the sheet keeps its shape
    src = estimate_normals(PointCloud(src_xyz), orientation="viewpoint", viewpoint=[0, 0, 500])
    tgt = estimate_normals(PointCloud(tgt_xyz), orientation="viewpoint", viewpoint=[0, 0, 500])
    truth = src.xyz + np.array([4.0, 0.0, 0.0])
    centres = np.array([(-25.0, 0.0), (20.0, 20.0), (15.0, -25.0)])
    d_bump = np.linalg.norm(src.xyz[:, None, :2] - centres[None], axis=2).min(axis=1)
    near = d_bump < 15  # where the skin's shape reveals the slide
    inner = np.all(np.abs(src.xyz[:, :2]) < 45, axis=1)  # away from the sheet's border

    _, j = cKDTree(tgt.xyz).query(src.xyz)
    err_nn = np.linalg.norm(tgt.xyz[j] - truth, axis=1)
    cfg = MatchConfig(patch_sample=4000, patch_iterations=8)
    disp, idx = patch_field(src, tgt, 1.0, cfg, rng=0)
    moved = src.xyz + carry_field(src.xyz, src.xyz[idx], disp, width=5.0)
    err = np.linalg.norm(moved - truth, axis=1)
    assert err_nn[inner].mean() > 2.5  # nearest neighbours barely see the slide
    assert err[near].mean() < 0.3 * err_nn[near].mean()
    assert err[inner].mean() < 0.5 * err_nn[inner].mean()  # flat skin learns it from the bumps


def test_identical_clouds_give_no_motion(rng):
    xyz, _ = _bumpy_sheet(0.0, rng)
    cloud = estimate_normals(PointCloud(xyz), orientation="viewpoint", viewpoint=[0, 0, 500])
    cfg = MatchConfig(patch_sample=3000, patch_iterations=8)
    disp, idx = patch_field(cloud, cloud, 1.0, cfg, rng=1)
    assert len(idx) == 3000 and len(np.unique(idx)) == 3000
    assert np.abs(disp).max() < 0.05


def test_carry_field_reproduces_a_smooth_field(rng):
    pts = np.column_stack([rng.uniform(-50, 50, (5000, 2)), np.zeros(5000)])  # a surface sample
    field = np.column_stack([np.sin(pts[:, 0] / 30), np.cos(pts[:, 1] / 30), pts[:, 0] / 100])
    sample = rng.choice(len(pts), 1500, replace=False)
    carried = carry_field(pts, pts[sample], field[sample], width=3.0)
    assert np.abs(carried - field).mean() < 0.02
    inner = np.all(np.abs(pts[:, :2]) < 45, axis=1)  # one-sided averages at the border
    assert np.abs(carried - field)[inner].max() < 0.1


def _painted_plane(rng, shift_x: float = 0.0):
    """A flat 100 x 100 mm sheet on a jittered 1 mm grid, painted with smooth dark blobs
    that move with the skin: the material point (x, y) sits at (x + shift_x, y)."""
    g = np.arange(-50, 50, 1.0)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    x = x + rng.uniform(-0.3, 0.3, x.size)
    y = y + rng.uniform(-0.3, 0.3, y.size)
    blobs = [(-20.0, 10.0), (15.0, 20.0), (10.0, -20.0), (-15.0, -25.0)]
    ink = sum(np.exp(-((x - cx) ** 2 + (y - cy) ** 2) / (2 * 5.0**2)) for cx, cy in blobs)
    intensity = 0.8 - 0.6 * np.clip(ink, 0, 1)
    xyz = np.column_stack([x + shift_x, y, rng.normal(0, 0.05, x.size)])
    return xyz, np.repeat(intensity[:, None], 3, axis=1)


def test_colour_rows_recover_a_slide_that_geometry_cannot_see(rng):
    src_xyz, src_col = _painted_plane(rng)
    tgt_xyz, tgt_col = _painted_plane(rng, shift_x=3.0)  # flat: only the paint shows the slide
    normals = np.tile([0.0, 0.0, 1.0], (len(src_xyz), 1))
    tnormals = np.tile([0.0, 0.0, 1.0], (len(tgt_xyz), 1))
    truth = np.array([3.0, 0.0, 0.0])
    inner = np.all(np.abs(src_xyz[:, :2]) < 35, axis=1)
    cfg = MatchConfig(patch_sample=3000, patch_iterations=8, patch_levels_mm=(40.0, 25.0, 15.0))
    kw = dict(config=cfg, rng=0)
    src, tgt = PointCloud(src_xyz, normals=normals), PointCloud(tgt_xyz, normals=tnormals)
    d0, i0 = patch_field(src, tgt, 1.0, **kw)
    d1, i1 = patch_field(src.replace(colors=src_col), tgt.replace(colors=tgt_col), 1.0, **kw)
    e0 = np.linalg.norm(d0 - truth, axis=1)[inner[i0]].mean()
    e1 = np.linalg.norm(d1 - truth, axis=1)[inner[i1]].mean()
    assert e0 > 2.5  # geometry alone: a flat sheet shows no slide
    assert e1 < 0.25 * e0
    # without the target's colours the term is off: the same field as geometry alone
    d2, _ = patch_field(src.replace(colors=src_col), tgt, 1.0, **kw)
    assert np.allclose(d2, d0)


def test_intensity_gradient_of_a_ramp_on_a_tilted_plane(rng):
    uv = rng.uniform(-20, 20, (3000, 2))
    n = np.array([0.0, 0.6, 0.8])  # the plane z = -0.75 y, unit normal n
    u, v = np.array([1.0, 0.0, 0.0]), np.cross(n, [1.0, 0.0, 0.0])
    xyz = uv[:, :1] * u + uv[:, 1:] * v
    c = 0.5 + 0.01 * uv[:, 0] - 0.02 * uv[:, 1]  # intensity per mm along u and v
    at = np.flatnonzero(np.all(np.abs(uv) < 15, axis=1))
    cs, g = intensity_gradient(xyz, np.tile(n, (len(xyz), 1)), c, 2.0, at=at)
    assert np.allclose(g, 0.01 * u - 0.02 * v, atol=2e-3)
    assert np.abs(g @ n).max() < 1e-9  # in the tangent plane
    assert np.allclose(cs, c[at], atol=2e-3)  # a linear ramp survives the smoothing
    # the normals stage's graph in place of the search: the same planes
    graph = cKDTree(xyz).query(xyz, k=16)[1]
    cs2, g2 = intensity_gradient(xyz, np.tile(n, (len(xyz), 1)), c, 2.0, at=at, neighbours=graph)
    assert np.allclose(cs2, cs, rtol=0, atol=1e-12) and np.allclose(g2, g, rtol=0, atol=1e-12)
    # a graph of another size is not used
    cs3, _ = intensity_gradient(xyz, np.tile(n, (len(xyz), 1)), c, 2.0, at=at, neighbours=graph[1:])
    assert np.allclose(cs3, cs, rtol=0, atol=1e-12)
    # colour the sensor did not see (black, a fifth of the points) is left out of the planes
    unseen = rng.random(len(xyz)) < 0.2
    dark = np.where(unseen, 0.0, c)
    at_seen = at[~unseen[at]]
    cs4, g4 = intensity_gradient(
        xyz, np.tile(n, (len(xyz), 1)), dark, 2.0, at=at_seen, seen=~unseen
    )
    assert np.allclose(g4, 0.01 * u - 0.02 * v, atol=3e-3)
    assert np.allclose(cs4, c[at_seen], atol=3e-3)
    cs5, _ = intensity_gradient(xyz, np.tile(n, (len(xyz), 1)), dark, 2.0, at=at_seen)
    assert np.abs(cs5 - c[at_seen]).mean() > 0.03  # counted in, the black darkens the planes


def test_an_anchor_carries_a_slide_the_surface_cannot_show(rng):
    """A flat sheet sliding 6 mm along itself: no geometry sees it; one anchored pair does."""
    g = np.arange(-60, 60, 1.0)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    src_xyz = np.column_stack([x, y, rng.normal(0, 0.05, x.size)])
    tgt_xyz = np.column_stack([x, y, rng.normal(0, 0.05, x.size)])  # same plane; skin moved +6 x
    src = estimate_normals(PointCloud(src_xyz), orientation="viewpoint", viewpoint=[0, 0, 500])
    tgt = estimate_normals(PointCloud(tgt_xyz), orientation="viewpoint", viewpoint=[0, 0, 500])
    a = int(np.argmin(np.linalg.norm(src.xyz[:, :2], axis=1)))  # the centre point
    anchor = (np.array([a]), src.xyz[[a]] + [6.0, 0.0, 0.0])
    near = np.linalg.norm(src.xyz[:, :2], axis=1) < 15.0

    args = (src, tgt, 1.0)
    kw = {"config": MatchConfig(patch_sample=3000, anchor=1.0), "rng": 0}  # 5 iterations, as run
    free, idx0 = patch_field(*args, **kw)
    pulled, idx = patch_field(*args, **kw, anchors=anchor)
    assert a in idx  # the anchored point joins the sample
    assert np.abs(free[near[idx0], 0]).mean() < 0.1  # the surface alone sees no slide
    slide = pulled[near[idx], 0]
    # its neighbourhood follows the anchor part of the way (one anchor against ~2000
    # samples that see nothing; on a face the geometry does the rest), never past it
    assert slide.mean() > 1.0 and pulled[:, 0].max() < 6.5
    far = np.linalg.norm(src.xyz[idx, :2], axis=1) > 40.0
    assert pulled[far, 0].mean() < 0.5 * slide.mean()  # and the pull fades with distance
    assert np.abs(pulled[near[idx], 2]).max() < 0.3  # and stays on the plane
    # only the coarse sizes are anchored: with every size below anchor_min_radius, no pull
    high = MatchConfig(patch_sample=3000, anchor=1.0, anchor_min_radius_mm=100.0)
    off, idx1 = patch_field(*args, config=high, rng=0, anchors=anchor)
    assert np.abs(off[near[idx1], 0]).mean() < 0.1


def test_no_sample_pairs_with_a_target_border_point(rng):
    # the same sheet, but the target's border band measured 1.2 mm off (as a scan's edge often is)
    xyz, _ = _bumpy_sheet(0.0, rng)
    cloud = estimate_normals(PointCloud(xyz), orientation="viewpoint", viewpoint=[0, 0, 500])
    border = np.any(np.abs(cloud.xyz[:, :2]) > 52, axis=1)
    tgt = cloud.replace(xyz=cloud.xyz + 1.2 * border[:, None] * cloud.normals)
    cfg = MatchConfig(patch_sample=3000, patch_iterations=8)
    edge = np.any(np.abs(cloud.xyz[:, :2]) > 55, axis=1)

    def edge_motion(target_border):
        disp, idx = patch_field(
            cloud, tgt, 1.0, cfg, rng=1, target_border=target_border
        )  # fmt: skip
        return np.linalg.norm(disp[edge[idx]], axis=1).mean()

    assert edge_motion(None) > 0.5  # pulled onto the bad band
    assert edge_motion(border) < 0.3  # carried by the sheet inside, which does not move


def test_colour_rows_do_not_slide_the_skin_toward_a_change_of_light(rng):
    """The same painted sheet, still, its second capture lit anew: darker overall and
    brighter toward +x (the light's gain 0.55 .. 0.95 across the sheet). Each patch fits
    the change of light as its own brightness, offset and gradient, so the paint holds
    the skin still (compared raw, the rows pull it ~100 mm toward where the new light
    matches the paint)."""
    src_xyz, src_col = _painted_plane(rng)
    tgt_xyz, tgt_col = _painted_plane(rng)
    light = 0.75 + 0.004 * tgt_xyz[:, :1]
    tgt_col = np.clip(tgt_col * light - 0.05, 0.0, 1.0)
    normals = np.tile([0.0, 0.0, 1.0], (len(src_xyz), 1))
    src = PointCloud(src_xyz, normals=normals, colors=src_col)
    tgt = PointCloud(tgt_xyz, normals=normals.copy(), colors=tgt_col)
    inner = np.all(np.abs(src_xyz[:, :2]) < 35, axis=1)
    cfg = MatchConfig(patch_sample=3000, patch_iterations=8, patch_levels_mm=(40.0, 25.0, 15.0))
    d, i = patch_field(src, tgt, 1.0, cfg, rng=0)
    assert np.linalg.norm(d, axis=1)[inner[i]].mean() < 2.5
