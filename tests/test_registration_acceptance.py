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


def test_a_head_motion_that_the_colour_face_meshes_contradict_is_refused(rng):
    """The face meshes of one face follow a right head motion and not a wrong one."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from facecloud.local.colour import ColourLandmarks
    from facecloud.registration.result import face_mesh_distance, face_mesh_problem

    face = rng.uniform([-70, -100, 750], [70, 100, 800], (300, 3))  # a face-sized patch, mm
    index = np.arange(0, 600, 2)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("y", 40, degrees=True).as_matrix()
    T[:3, 3] = [300.0, 0.0, 150.0]
    seen = face @ T[:3, :3].T + T[:3, 3] + rng.normal(0, 5.0, face.shape)  # lifting errors
    source, target = ColourLandmarks({}, face, index), ColourLandmarks({}, seen, index)
    cfg = Config().registration
    d, n = face_mesh_distance(T, source, target)
    assert d < 10.0 and n == 300
    assert face_mesh_problem(T, source, target, cfg) is None
    wrong = T.copy()  # the head turned 40 deg less: ICP's slide toward more overlap
    wrong[:3, :3] = Rotation.from_euler("y", 0, degrees=True).as_matrix()
    problem = face_mesh_problem(wrong, source, target, cfg)
    assert problem is not None and "max_face_mesh_mm 45" in problem
    assert face_mesh_problem(wrong, source, target, replace(cfg, max_face_mesh_mm=0.0)) is None
    few = ColourLandmarks({}, seen[:9], index[:9])  # too few shared points to judge
    assert face_mesh_distance(wrong, source, few) is None
    assert face_mesh_problem(wrong, source, ColourLandmarks({"nose_tip": seen[0]}), cfg) is None


def test_a_real_head_turned_80_deg_between_two_captures_gets_the_faces_pose_not_icps():
    """07RI3W42UF turned left and turned right: ICP alone slides to a 16 deg pose, its
    face meshes 79 mm apart; the face meshes' own pose, refined on the face, is the turn that
    the two captures' motions from the front compose to (~79 deg)."""
    import pytest

    pytest.importorskip("mediapipe", reason="the colour face mesh needs facecloud[landmarks]")
    from facecloud.pipeline import align
    from facecloud.registration.motion import rotation_angle_deg

    folder = need(DATA / "rap3df" / "subject_07RI3W42UF")
    left, right, front = (read(folder / f"{c}_depth.png") for c in ("left", "right", "front"))
    motion, problem = align(left, right, Config(), rng=0)
    assert problem is None
    to_left, to_right = (align(front, c, Config(), rng=0) for c in (left, right))
    assert to_left[1] is None and to_right[1] is None
    composed = to_right[0].T_target_source @ np.linalg.inv(to_left[0].T_target_source)
    assert rotation_angle_deg(composed) > 70.0
    assert rotation_angle_deg(motion.T_target_source @ np.linalg.inv(composed)) < 8.0
