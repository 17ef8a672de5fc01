"""Rendering honours a per-point opacity and closes the cracks where splats part."""

from __future__ import annotations

import numpy as np

from facecloud.cloud import PointCloud
from facecloud.render import fill_cracks, fit_camera, render


def sheet(step: float = 1.0, half: float = 30.0) -> PointCloud:
    g = np.arange(-half, half + 1e-9, step)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    xyz = np.column_stack([x, y, np.full(x.size, 500.0)])
    return PointCloud(xyz, normals=np.tile([0.0, 0.0, -1.0], (x.size, 1)))


def test_invisible_points_are_left_out_and_half_opacity_half_covers():
    cloud = sheet()
    cam = fit_camera(cloud, width=96, height=96)
    far = cloud.xyz[:, 0] > 15.0  # a band on the right
    hidden = cloud.with_attributes(opacity=np.where(far, 0.0, 1.0))
    np.testing.assert_array_equal(
        render(hidden, cam, return_alpha=True), render(cloud.select(~far), cam, return_alpha=True)
    )
    half = render(cloud.with_attributes(opacity=np.full(len(cloud), 0.5)), cam, return_alpha=True)
    full = render(cloud, cam, return_alpha=True)
    inside = full[..., 3] == 255
    assert inside.mean() > 0.3
    assert np.all(half[..., 3][inside] < 200)  # the sheet shows half through


def test_narrow_cracks_close_and_wide_holes_stay():
    rgb = np.full((60, 60, 3), 0.5, np.float32)
    alpha = np.ones((60, 60), np.float32)
    alpha[:, 0:5] = 0.0  # outside: background at the left edge
    alpha[30, 10:50] = 0.0  # a one-pixel crack across the middle
    alpha[5:20, 35:55] = 0.0  # a 15 x 20 pixel hole (missing data)
    rgb[30, 10:50] = 0.0
    out_rgb, out_alpha = fill_cracks(rgb, alpha)
    assert np.all(out_alpha[30, 12:48] == 1.0)
    np.testing.assert_allclose(out_rgb[30, 12:48], 0.5, atol=1e-6)  # neighbours' colour
    assert np.all(out_alpha[8:17, 38:52] == 0.0)  # the hole stays open
    assert np.all(out_alpha[:, 0:3] == 0.0)  # and the outside stays outside


def test_cracks_in_a_fading_cloud_close_too():
    cloud = sheet(step=1.0)
    keep = np.abs(cloud.xyz[:, 1] - 0.0) > 0.6  # remove one row: a crack across the sheet
    cracked = cloud.select(keep).with_attributes(opacity=np.ones(int(keep.sum())))
    cam = fit_camera(cloud, width=160, height=160)
    plain = render(cloud.select(keep), cam, return_alpha=True)
    faded = render(cracked, cam, return_alpha=True)
    np.testing.assert_array_equal(faded, plain)  # opacity 1 everywhere = no opacity at all


def test_an_opaque_layer_stays_opaque_under_a_fading_one():
    # two samplings of one surface, as a cross-fade's swap shows them: one fully shown,
    # the other fading (opacity 0.3, in front by a fraction of a spacing)
    opaque = sheet()
    fading = sheet()
    fading = PointCloud(
        fading.xyz + np.array([0.5, 0.5, -0.2]), normals=fading.normals
    ).with_attributes(opacity=np.full(len(fading), 0.3))
    both = PointCloud(
        np.vstack([opaque.xyz, fading.xyz]),
        normals=np.vstack([opaque.normals, fading.normals]),
    ).with_attributes(opacity=np.concatenate([np.ones(len(opaque)), fading.attributes["opacity"]]))
    cam = fit_camera(opaque, width=96, height=96)
    alone = render(opaque, cam, return_alpha=True)[..., 3]
    inside = alone == 255
    assert inside.mean() > 0.3
    assert np.all(render(both, cam, return_alpha=True)[..., 3][inside] == 255)
    assert np.all(render(fading, cam, return_alpha=True)[..., 3][inside] < 200)  # alone: faint
