"""One viewpoint: a scan, its prepared cloud, a morph's frames and the viewer seen from its sensor."""

from __future__ import annotations

import json

import numpy as np
import pytest
from PIL import Image

from conftest import need
from facecloud.cloud import Camera, PointCloud
from facecloud.config import Config
from facecloud.io import read, write
from facecloud.io.outputs import FrameWriter
from facecloud.pipeline import animate
from facecloud.render import fit_camera, render_files
from facecloud.render.camera import look_at
from facecloud.render.viewer import view_files, viewer_html
from facecloud.synthetic import default_camera, default_face_pose, scan_sequence
from test_viewer import _data


def _turned_pose(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """The procedural face's pose turned ``yaw``, ``pitch``, ``roll`` degrees about its centre."""
    from scipy.spatial.transform import Rotation

    T = default_face_pose(600.0)
    R = np.eye(4)
    R[:3, :3] = Rotation.from_euler("yxz", [yaw, pitch, roll], degrees=True).as_matrix()
    c = T[:3, 3].copy()
    return np.linalg.multi_dot([_shift(c), R, _shift(-c), T])


def _shift(t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = t
    return T


@pytest.fixture(scope="module")
def turned():
    """A face turned 30 deg, tilted 15 deg and rolled 10 deg from its sensor (100 x 100 scans):
    the face's own front is not the sensor's view, so a view fitted without the sensor differs."""
    cam = default_camera(100, 100, focal=280.0)  # the 200 px, 1500 mm view at 600 mm
    scans, _ = scan_sequence(
        ["neutral", "smile"],
        head_motion=(3.0, 4.0),
        rng=5,
        camera=cam,
        T_camera_mesh=_turned_pose(30.0, 15.0, 10.0),
    )
    return scans, animate(scans, Config(), rng=0)


def silhouette(png) -> np.ndarray:
    img = np.asarray(Image.open(png).convert("RGB"))
    return (img != img[0, 0]).any(axis=2)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_frames_carry_the_first_keyframes_sensor(turned, tmp_path):
    scans, animation = turned
    assert animation.camera == scans[0].camera
    for t in (0.0, 0.5, 1.0):
        assert animation.frame(t).camera == scans[0].camera
    with FrameWriter(tmp_path / "m", motion=animation) as writer:
        for t in (0.0, 1.0):
            writer.write(animation.frame(t), t)
    assert read(tmp_path / "m" / "frame_0001.ply").camera == scans[0].camera
    record = json.loads((tmp_path / "m" / "frames.json").read_text())["camera"]
    cam = scans[0].camera
    assert (record["fx"], record["width"], record["height"]) == (cam.fx, cam.width, cam.height)
    np.testing.assert_array_equal(record["T_cloud_camera"], cam.T_cloud_camera)


def test_a_t0_frame_is_rendered_from_its_scans_place(turned, tmp_path):
    """``render scan`` and ``render frame_0000.ply``: the same camera pose, silhouettes overlap."""
    scans, animation = turned
    write(scans[0], tmp_path / "scan.ply")
    with FrameWriter(tmp_path / "m", motion=animation) as writer:
        writer.write(animation.frame(0.0), 0.0)
    frame = read(tmp_path / "m" / "frame_0000.ply")
    np.testing.assert_array_equal(
        fit_camera(frame).T_cloud_camera, fit_camera(scans[0]).T_cloud_camera
    )
    render_files([tmp_path / "scan.ply"], tmp_path / "scan.png")
    render_files([tmp_path / "m" / "frame_0000.ply"], tmp_path / "frame.png")
    render_files([tmp_path / "m"], tmp_path / "folder.gif")  # a sequence: the same sensor
    assert iou(silhouette(tmp_path / "scan.png"), silhouette(tmp_path / "frame.png")) >= 0.9


def test_sensor_view_ignores_depth_strays_and_hidden_points():
    cam = Camera(500.0, 500.0, 49.5, 49.5, 100, 100, look_at([30.0, -20.0, 0.0], [0, 0, 600.0]))
    g = np.linspace(-60.0, 60.0, 25)
    x, y = np.meshgrid(g, g)
    face = PointCloud(np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 600.0)]), camera=cam)
    view = fit_camera(face)
    np.testing.assert_array_equal(view.T_cloud_camera, cam.T_cloud_camera)  # the sensor's pose
    # a point far behind the face, on the ray of a face point: the same picture
    ray = face.xyz[300] - cam.position
    stray = np.vstack([face.xyz, cam.position + 3.0 * ray])
    same = fit_camera(face.replace(xyz=stray))
    np.testing.assert_allclose([same.fx, same.cx, same.cy], [view.fx, view.cx, view.cy])
    # points at opacity 0 (a frame's not yet shown points) do not size the view
    hidden = np.vstack([face.xyz, face.xyz[:50] + np.array([400.0, 0.0, 0.0])])
    opacity = np.r_[np.ones(len(face)), np.zeros(50)].astype(np.float32)
    faded = PointCloud(hidden, attributes={"opacity": opacity}, camera=cam)
    np.testing.assert_allclose(fit_camera(faded).fx, view.fx)
    # orbiting starts from the sensor's pose: a tiny orbit is a tiny change
    near = fit_camera(face, azimuth=1e-6, elevation=1e-6)
    np.testing.assert_allclose(near.T_cloud_camera, view.T_cloud_camera, atol=1e-4)
    np.testing.assert_allclose(near.fx, view.fx, rtol=1e-6)


def test_viewer_starts_from_the_frames_sensor(turned, tmp_path):
    animation = turned[1]
    cam = fit_camera(animation.frame(0.0))

    pages = [viewer_html(animation, [0.0, 0.5, 1.0])]
    with FrameWriter(tmp_path / "m", motion=animation) as writer:
        for t in (0.0, 0.5, 1.0):
            writer.write(animation.frame(t), t)
    view_files([tmp_path / "m"], tmp_path / "folder.html")
    pages.append((tmp_path / "folder.html").read_text())
    frames = [read(tmp_path / "m" / f"frame_000{i}.ply") for i in range(3)]
    pages.append(viewer_html(frames, [0.0, 0.5, 1.0]))
    for page in pages:
        v = _data(page)["view"]
        back = np.asarray(v["back"])
        to_sensor = cam.position - np.asarray(v["centre"])
        np.testing.assert_allclose(back, to_sensor / np.linalg.norm(to_sensor), atol=1e-6)
        # image up is the sensor's (the render's) up, as far as it is across the view
        up = -cam.T_cloud_camera[:3, 1]
        up = up - (up @ back) * back
        np.testing.assert_allclose(v["up"], up / np.linalg.norm(up), atol=1e-6)


@pytest.mark.parametrize("subject", ["subject_3OF2MLZ", "subject_5HNLC4F"])
def test_real_t0_frame_overlaps_its_scan(data_dir, tmp_path, subject):
    """RAP3DF validation people (Kinect v2 crops): render(front) and render(t = 0 frame)."""
    folder = need(data_dir / "rap3df" / subject)
    front = folder / "front_depth.png"
    other = sorted(p for p in folder.glob("*_depth.png") if p.name != "front_depth.png")[0]
    animation = animate([read(front), read(other)], Config(), rng=0, force=True)
    with FrameWriter(tmp_path / "m", motion=animation) as writer:
        writer.write(animation.frame(0.0), 0.0)
    render_files([front], tmp_path / "scan.png")
    render_files([tmp_path / "m" / "frame_0000.ply"], tmp_path / "frame.png")
    assert iou(silhouette(tmp_path / "scan.png"), silhouette(tmp_path / "frame.png")) >= 0.9
