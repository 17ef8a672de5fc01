"""Depth noise taken off the sensor's rays (facecloud.preprocess.denoise)."""

from __future__ import annotations

import numpy as np

from conftest import DATA, need
from facecloud.config import Config, PreprocessConfig
from facecloud.normals import normals_and_neighbours
from facecloud.preprocess.denoise import denoise, noise_scale, noisy
from facecloud.synthetic import face_mesh, scan


def _face(noise: float):
    return scan(face_mesh("smile"), noise=noise, outlier_fraction=0.0, holes=0, rng=3)


def test_denoise_moves_noisy_depth_toward_the_surface_along_the_rays():
    """A depth camera's noise (0.6 mm along each ray, half a spacing): the points end up
    nearer the true surface, each on its own ray; a scan as clean as the synthetic ones
    (0.15 mm) is left alone by "auto"."""
    truth, raw = _face(0.0), _face(0.6)
    assert np.array_equal(truth.attributes["pixel"], raw.attributes["pixel"])
    fitted, graph = normals_and_neighbours(raw)
    spacing, scale = noise_scale(fitted.xyz, fitted.normals, graph)
    assert scale > 0.2 * spacing
    assert noisy(fitted, graph, PreprocessConfig())
    moved = denoise(fitted, graph)
    before = np.linalg.norm(raw.xyz - truth.xyz, axis=1).mean()
    after = np.linalg.norm(moved.xyz - truth.xyz, axis=1).mean()
    assert after < 0.6 * before, (before, after)
    # the camera sits at the origin: every point stays on the ray through its pixel
    off_ray = np.linalg.norm(np.cross(moved.xyz, raw.xyz), axis=1) / np.linalg.norm(raw.xyz, axis=1)
    assert off_ray.max() < 1e-6 * np.linalg.norm(raw.xyz, axis=1).max()
    assert moved.normals is None and len(moved) == len(raw)
    clean, graph = normals_and_neighbours(_face(0.15))
    assert not noisy(clean, graph, PreprocessConfig())
    assert noisy(clean, graph, PreprocessConfig(denoise="on"))
    assert not noisy(fitted, graph, PreprocessConfig(denoise="off"))


def test_a_kinect_capture_is_denoised_when_prepared():
    """subject_1NDPQ4Y's front capture (Kinect v2): its noise, 0.39 spacings, is about
    halved by preparing it, and no kept point moves more than 4 noise scales."""
    from facecloud.io import read
    from facecloud.keyframe import prepare_keyframe

    raw = read(need(DATA / "rap3df" / "subject_1NDPQ4Y" / "front_depth.png"))
    off = Config()
    off.preprocess.denoise = "off"
    plain = prepare_keyframe(raw, off, np.random.default_rng(0))
    done = prepare_keyframe(raw, Config(), np.random.default_rng(0))
    assert np.array_equal(plain.kept, done.kept)
    s0, n0 = noise_scale(plain.cloud.xyz, plain.cloud.normals, plain.neighbours)
    s1, n1 = noise_scale(done.cloud.xyz, done.cloud.normals, done.neighbours)
    assert n0 > 0.3 * s0 and n1 / s1 < 0.6 * n0 / s0, (n0 / s0, n1 / s1)
    assert np.linalg.norm(done.cloud.xyz - plain.cloud.xyz, axis=1).max() <= 4.4 * n0


def test_a_denoised_scan_keeps_the_discs_its_sensor_sampled():
    """Denoising draws a noisy scan's neighbours together along the rays; its discs keep
    the sizes of the points as the sensor saw them (the ``radius`` attribute), and a
    cross-fade's frame at t = 0 shows them at exactly those sizes."""
    from facecloud.cloud import surfel_radii
    from facecloud.keyframe import prepare_keyframe
    from facecloud.pair import segment

    noisy_a = _face(0.6)
    noisy_b = scan(face_mesh("neutral"), noise=0.6, outlier_fraction=0.0, holes=0, rng=4)
    off = Config()
    off.preprocess.denoise = "off"
    plain = prepare_keyframe(noisy_a, off, np.random.default_rng(0))
    done = prepare_keyframe(noisy_a, Config(), np.random.default_rng(0))
    assert np.array_equal(plain.kept, done.kept)
    assert "radius" not in plain.cloud.attributes  # not denoised: sized on its own points
    seen = surfel_radii(plain.cloud.xyz, neighbours=plain.neighbours)
    np.testing.assert_allclose(done.cloud.attributes["radius"], seen)
    moved = surfel_radii(done.cloud.xyz, neighbours=done.neighbours)
    assert moved.mean() < 0.97 * seen.mean(), (moved.mean(), seen.mean())
    other = prepare_keyframe(noisy_b, Config(), np.random.default_rng(1))
    seg = segment(done, other, Config(), rng=0, force=True)
    assert seg.radius is not None and seg.n_source == len(done.cloud)
    first = seg.frame(0.0)
    n = len(done.cloud)
    shown = np.asarray(first.attributes["opacity"])[:n] > 0
    assert shown.mean() > 0.9
    np.testing.assert_allclose(np.asarray(first.attributes["radius"])[:n][shown], seen[shown])
