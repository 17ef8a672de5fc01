"""The head of a head-and-shoulders scan, and the acceptance measurement judged on it."""

from __future__ import annotations

import numpy as np

from conftest import DATA, need
from facecloud.cloud import Camera, PointCloud
from facecloud.config import Config
from facecloud.io import read
from facecloud.pipeline import prepare
from facecloud.registration.acceptance import acceptance, head_of


def bust(rng: np.random.Generator, spacing: float = 2.5) -> tuple[PointCloud, float]:
    """A range-scan-like bust seen from the sensor at the origin looking down +z (y down):
    an ellipsoidal head (half-widths 75 x 110 mm), a neck 80 mm wide, shoulders 400 mm wide.
    Returns the cloud and the sensor-frame y of the neck's middle."""
    ys = np.arange(-110.0, 330.0, spacing)
    rows = []
    for y in ys:
        if y <= 110.0:  # head: the ellipse's width at this height
            half = 75.0 * np.sqrt(max(0.0, 1.0 - (y / 110.0) ** 2))
            half = max(half, 50.0) if y > 60.0 else half  # the jaw onto the neck
        elif y <= 170.0:
            half = 40.0  # neck
        else:
            half = 200.0  # shoulders and chest
        xs = np.arange(-half, half + 1e-9, spacing)
        back = 800.0 if y <= 170.0 else 950.0  # the chest lies behind the face
        z = back - np.sqrt(np.maximum(half**2 - xs**2, 0.0)) * (0.5 if y <= 170.0 else 0.2)
        rows.append(np.column_stack([xs, np.full_like(xs, y), z]))
    xyz = np.concatenate(rows) + rng.normal(0.0, 0.2, (sum(len(r) for r in rows), 3))
    near = np.linalg.norm(xyz[:, :2], axis=1) < 15.0
    xyz[near, 2] -= 20.0 - np.linalg.norm(xyz[near, :2], axis=1)  # the nose
    cam = Camera(fx=500.0, fy=500.0, cx=200.0, cy=200.0, width=400, height=400)
    return PointCloud(xyz, camera=cam), 140.0


def test_head_stops_at_the_neck(rng):
    cloud, neck = bust(rng)
    head = head_of(cloud)
    y = cloud.xyz[:, 1]
    assert y[head].max() < neck + 25.0  # nothing of the shoulders
    assert y[head].max() > 100.0  # the whole face, down to the jaw
    assert np.all(np.isin(np.flatnonzero(y < 100.0), head))


def test_head_is_everything_without_camera_or_shoulders(rng):
    cloud, _ = bust(rng)
    assert len(head_of(cloud.replace(camera=None))) == len(cloud)
    face_only = cloud.select(np.flatnonzero(cloud.xyz[:, 1] < 150.0))
    assert len(head_of(face_only)) == len(face_only)


def test_real_front_head_excludes_the_shoulders():
    path = need(DATA / "rap3df" / "subject_07RI3W42UF" / "front_depth.png")
    cloud, _ = prepare(read(path), Config(), np.random.default_rng(0))
    head = cloud.xyz[head_of(cloud)]
    # the shoulders are over 400 mm wide (bench_acceptance's width profile); a head is < 250
    assert np.ptp(head[:, 0]) < 250.0 < np.ptp(cloud.xyz[:, 0])


def test_same_scan_is_accepted_at_identity():
    path = need(DATA / "rap3df" / "subject_1NDPQ4Y" / "front_depth.png")
    cloud, _ = prepare(read(path), Config(), np.random.default_rng(0))
    acc = acceptance(cloud, cloud, rng=0)
    assert acc.problem is None
    assert acc.head.fitness > 0.99
    assert acc.residual_median < 0.05
    np.testing.assert_allclose(acc.head.T_target_source, np.eye(4), atol=1e-4)  # mm
