"""Surfel rendering: closed surfaces, visibility, determinism, cameras, overlay, animations, CLI."""

from __future__ import annotations

import json
import subprocess
import sys

import imageio.v3 as iio
import numpy as np
import pytest
from scipy.ndimage import binary_erosion

from facecloud.cloud import Camera, PointCloud
from facecloud.config import RenderConfig
from facecloud.errors import InputError
from facecloud.render import (
    AnimationWriter,
    coverage,
    fit_camera,
    look_at,
    read_sequence,
    render,
    render_overlay,
    splat,
    surfel_radii,
    write_animation,
    write_image,
)
from facecloud.render.splatting import _CUT, _LOWPASS, _MIN_COS

# -- an analytic surface scanned like a range image -------------------------------------


def _ray_ellipsoid(origin, dirs, axes, centre):
    """Distance along unit-free rays ``origin + s * dirs`` to the first hit, nan where none."""
    a, c = np.asarray(axes, float), np.asarray(centre, float)
    o = (origin - c) / a
    d = dirs / a
    A = (d * d).sum(1)
    B = 2 * (d * o).sum(1)
    C = (o * o).sum() - 1.0
    disc = B * B - 4 * A * C
    s = np.full(len(d), np.nan)
    ok = disc > 0
    s[ok] = (-B[ok] - np.sqrt(disc[ok])) / (2 * A[ok])
    return s


def _pixel_rays(camera: Camera):
    v, u = np.mgrid[0 : camera.height, 0 : camera.width]
    d = np.stack([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, np.ones(u.shape)], -1)
    return d.reshape(-1, 3)


AXES, CENTRE = (80.0, 100.0, 60.0), (5.0, -8.0, 600.0)


def ellipsoid_scan(n: int = 200, noise: float = 0.0, rng=None) -> PointCloud:
    """An n x n range scan (sensor at the origin, OpenCV frame) of an ellipsoid's front: ~0.6 of the pixels hit."""
    f = (n / 2) / (1.15 * max(AXES[:2]) / (CENTRE[2] - AXES[2]))
    cam = Camera(f, f, (n - 1) / 2, (n - 1) / 2, n, n)
    d = _pixel_rays(cam)
    s = _ray_ellipsoid(np.zeros(3), d, AXES, CENTRE)
    hit = np.isfinite(s)
    xyz = s[hit, None] * d[hit]
    if noise:
        xyz += np.random.default_rng(rng).normal(0, noise, xyz.shape)
    nrm = (xyz - CENTRE) / np.square(AXES)
    nrm /= np.linalg.norm(nrm, axis=1, keepdims=True)
    return PointCloud(xyz, normals=nrm, camera=cam)


def true_mask(camera: Camera) -> np.ndarray:
    """(H, W) pixels of ``camera`` whose ray hits the ellipsoid."""
    d = _pixel_rays(camera) @ camera.T_cloud_camera[:3, :3].T
    s = _ray_ellipsoid(camera.position, d, AXES, CENTRE)
    return np.isfinite(s).reshape(camera.height, camera.width)


def _hole_fraction(rgba: np.ndarray, mask: np.ndarray, border: int = 2) -> float:
    inner = binary_erosion(mask, iterations=border)  # the silhouette band is antialiased
    return float((rgba[..., 3][inner] < 128).mean())


# -- closed surfaces ----------------------------------------------------------------------


def test_ellipsoid_scan_renders_closed_at_512():
    cloud = ellipsoid_scan(200)
    assert len(cloud) > 15000
    cam = fit_camera(cloud)
    rgba = render(cloud, cam, return_alpha=True)
    assert rgba.shape == (512, 512, 4) and rgba.dtype == np.uint8
    mask = true_mask(cam)
    assert mask.mean() > 0.3  # the surface fills a good part of the view
    assert _hole_fraction(rgba, mask) <= 0.01
    # and nothing drawn far outside the true silhouette
    # and the silhouette stays put: beyond 3 px only a faint fringe, beyond 6 px nothing
    assert (rgba[..., 3][binary_erosion(~mask, iterations=3)] >= 128).mean() < 0.0005
    assert (rgba[..., 3][binary_erosion(~mask, iterations=6)] == 0).all()


def test_noisy_unoriented_scan_without_normals_still_closed():
    cloud = ellipsoid_scan(200, noise=0.15, rng=3).replace(normals=None)
    cam = fit_camera(cloud)
    rgba = render(cloud, cam, return_alpha=True)
    assert _hole_fraction(rgba, true_mask(cam)) <= 0.01


def test_synthetic_face_scan_closed_at_512():
    S = pytest.importorskip("facecloud.synthetic")
    mesh = S.face_mesh()
    cloud = S.scan(mesh, rng=7, outlier_fraction=0.0, holes=0)
    cam = fit_camera(cloud)
    rgba = render(cloud, cam, return_alpha=True)
    T_render_mesh = np.linalg.inv(cam.T_cloud_camera) @ S.default_face_pose()
    ri = S.render_range_image(mesh.vertices, mesh.triangles, cam, T_camera_mesh=T_render_mesh)
    mask = ri.valid
    assert mask.mean() > 0.2
    assert _hole_fraction(rgba, mask) <= 0.01


def test_front_surface_hides_the_back():
    """Visibility splatting: a red plane 20 mm in front of a blue one hides it completely."""
    g = np.linspace(-50, 50, 101)
    x, y = np.meshgrid(g, g)
    front = np.column_stack([x.ravel(), y.ravel(), np.full(x.size, 500.0)])
    back = front + np.array([0, 0, 20.0])
    xyz = np.concatenate([front, back])
    normals = np.tile([0.0, 0.0, -1.0], (len(xyz), 1))
    colors = np.concatenate(
        [np.tile([1.0, 0, 0], (len(front), 1)), np.tile([0, 0, 1.0], (len(back), 1))]
    )
    cam = Camera(600, 600, 63.5, 63.5, 128, 128)
    rgb, weight = splat(xyz, normals, colors, surfel_radii(xyz), cam, shading=False)
    inside = weight > 0.5 * np.median(weight[weight > 0])
    assert inside.mean() > 0.5
    assert rgb[inside, 2].max() < 1e-3  # no blue at all
    assert rgb[inside, 0].min() > 0.999


# -- the fast path against a brute-force oracle ---------------------------------------------


def _oracle(xyz, normals, colors, radii, cam):
    """Per pixel, per splat, the same EWA weight and depth test, in plain loops over splats."""
    H, W = cam.height, cam.width
    T = np.linalg.inv(cam.T_cloud_camera)
    vv, uu = np.mgrid[0:H, 0:W].astype(float)
    frags = []
    for p, n, c, r in zip(
        xyz @ T[:3, :3].T + T[:3, 3], normals @ T[:3, :3].T, colors, radii, strict=True
    ):
        n = -n if n @ p > 0 else n
        view = -p / np.linalg.norm(p)
        cos = n @ view
        if cos < _MIN_COS:  # footprint tilted back toward the viewer
            side = (n - cos * view) / np.linalg.norm(n - cos * view)
            n, cos = side * np.sqrt(1 - _MIN_COS**2) + view * _MIN_COS, _MIN_COS
        t1 = np.cross(n, [1.0, 0, 0] if abs(n[0]) < 0.9 else [0, 1.0, 0])
        t1 /= np.linalg.norm(t1)
        t2 = np.cross(n, t1)
        x, y, z = p
        Jp = np.array([[cam.fx / z, 0, -cam.fx * x / z**2], [0, cam.fy / z, -cam.fy * y / z**2]])
        J = Jp @ np.column_stack([t1, t2])
        V = (0.5 * r) ** 2 * J @ J.T + _LOWPASS * np.eye(2)
        Q = np.linalg.inv(V)
        du, dv = uu - (cam.fx * x / z + cam.cx), vv - (cam.fy * y / z + cam.cy)
        q = Q[0, 0] * du * du + 2 * Q[0, 1] * du * dv + Q[1, 1] * dv * dv
        norm = (0.5 * r) ** 2 * abs(np.linalg.det(J)) / np.sqrt(np.linalg.det(V))
        w = norm * np.maximum(np.exp(-0.5 * q) - np.exp(-0.5 * _CUT**2), 0)
        ndd = -cos * np.linalg.norm(p) / z
        g = -z * np.array([n[0] / cam.fx, n[1] / cam.fy]) / ndd
        depth = z + np.clip(g[0] * du + g[1] * dv, -r, r)
        frags.append((w, depth, depth + r, c))
    zbuf = np.min([np.where(w > 0, d_eps, np.inf) for w, _, d_eps, _ in frags], axis=0)
    wvis = np.zeros((H, W))
    csum = np.zeros((H, W, 3))
    for w, depth, _, c in frags:
        vis = (w > 0) & (depth <= zbuf)
        wvis += np.where(vis, w, 0)
        csum += np.where(vis, w, 0)[..., None] * c
    coverage = np.sum([w for w, _, _, _ in frags], axis=0)
    return csum / np.maximum(wvis, 1e-30)[..., None], coverage


def test_vectorised_splatting_matches_brute_force(rng):
    n = 60
    xyz = np.column_stack(
        [rng.uniform(-20, 20, n), rng.uniform(-20, 20, n), rng.uniform(300, 330, n)]
    )
    normals = rng.normal(size=(n, 3)) + np.array([0, 0, -2.0])
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    colors = rng.uniform(0, 1, (n, 3))
    radii = rng.uniform(1.0, 6.0, n)
    cam = Camera(400, 380, 31.0, 29.5, 64, 60, look_at([1.0, -2.0, 0.0], [0, 0, 315.0]))
    rgb, weight = splat(xyz, normals, colors, radii, cam, shading=False)
    ref_rgb, ref_w = _oracle(xyz, normals, colors, radii, cam)
    assert weight.sum() > 10
    np.testing.assert_allclose(weight, ref_w, rtol=2e-3, atol=2e-4)
    on = ref_w > 1e-3
    np.testing.assert_allclose(rgb[on], ref_rgb[on], atol=2e-3)


# -- properties ---------------------------------------------------------------------------


def test_render_is_deterministic(tmp_path):
    cloud = ellipsoid_scan(120, noise=0.2, rng=1)
    cloud = cloud.replace(colors=np.random.default_rng(2).uniform(0, 1, (len(cloud), 3)))
    a = render(cloud, azimuth=25, elevation=-10)
    b = render(cloud, azimuth=25, elevation=-10)
    assert np.array_equal(a, b)
    p1, p2 = write_image(a, tmp_path / "a.png"), write_image(b, tmp_path / "b.png")
    assert p1.read_bytes() == p2.read_bytes()
    assert np.array_equal(iio.imread(p1), a)


def test_shading_and_colour():
    cloud = ellipsoid_scan(100)
    flat = render(cloud, width=128, height=128, shading=False, background=(0, 0, 0))
    lit = render(cloud, width=128, height=128, background=(0, 0, 0))
    covered = flat.max(axis=2) > 0
    # flat shading reproduces the skin tone exactly in the interior
    inner = binary_erosion(covered, iterations=3)
    np.testing.assert_allclose(
        flat[inner].mean(axis=0), np.array([0.86, 0.69, 0.58]) * 255, atol=1.0
    )
    # Lambert: the rim (normals turned away from the light) is darker than the middle
    assert lit[64, 64].astype(int).sum() > lit[inner].astype(int).sum(axis=1).min() + 60
    red = render(cloud.replace(colors=np.tile([1.0, 0, 0], (len(cloud), 1))), width=64, height=64)
    assert red[32, 32, 0] > 150 and red[32, 32, 1] < 60 and red[32, 32, 2] < 60


def test_fit_camera_frames_the_cloud_and_orbits():
    cloud = ellipsoid_scan(100)
    centre = 0.5 * (cloud.xyz.min(0) + cloud.xyz.max(0))
    front = fit_camera(cloud)
    # from the sensor's side: the camera sits between the sensor (origin) and the face
    assert front.position[2] < cloud.xyz[:, 2].min()
    T = np.linalg.inv(front.T_cloud_camera)
    p = cloud.xyz @ T[:3, :3].T + T[:3, 3]
    u = front.fx * p[:, 0] / p[:, 2] + front.cx
    v = front.fy * p[:, 1] / p[:, 2] + front.cy
    assert u.min() > 0 and u.max() < 511 and v.min() > 0 and v.max() < 511
    assert (u.max() - u.min()) > 300  # and it fills the view
    left = fit_camera(cloud, azimuth=60)
    assert left.position[0] - centre[0] > 0.5 * np.linalg.norm(front.position - centre)  # toward +x
    above = fit_camera(cloud, elevation=45)
    assert above.position[1] < centre[1] - 0.3 * np.linalg.norm(
        front.position - centre
    )  # y down: above
    # without a sensor, the normals say where the face looks (toward -z here)
    bare = fit_camera(cloud.replace(camera=None))
    assert bare.T_cloud_camera[2, 2] > 0.95


def test_given_camera_is_used_exactly():
    cloud = ellipsoid_scan(60)
    img = render(cloud, cloud.camera)  # the sensor itself: 60 x 60
    assert img.shape == (60, 60, 3)


def test_empty_and_bad_input():
    empty = PointCloud(np.zeros((0, 3)))
    with pytest.raises(InputError, match="empty"):
        render(empty)
    one = ellipsoid_scan(40)
    with pytest.raises(InputError, match="target"):
        render_overlay(one, empty)
    with pytest.raises(InputError):
        render(one.xyz)  # type: ignore[arg-type]
    xyz = one.xyz.copy()
    xyz[5, 1] = np.nan
    with pytest.raises(InputError, match="nan/inf"):
        render(one.replace(xyz=xyz))


def test_single_point_renders_a_dot():
    img = render(PointCloud([[0.0, 0.0, 100.0]]), width=32, height=32)
    assert (img.min(axis=2) < 200).sum() >= 1


# -- overlay (paper Figure 7) -----------------------------------------------------------------


def _patch(x0: float, z: float = 500.0) -> PointCloud:
    g = np.linspace(-15, 15, 31)
    x, y = np.meshgrid(g + x0, g)
    return PointCloud(
        np.column_stack([x.ravel(), y.ravel(), np.full(x.size, z)]),
        normals=np.tile([0, 0, -1.0], (x.size, 1)),
    )


def _hue(px: np.ndarray) -> str:
    r, g, b = (int(v) for v in px)
    if max(r, g, b) < 60:
        return "black"
    if r > 150 and g < 90 and b < 90:
        return "red"
    if b > 150 and r < 90 and g < 120:
        return "blue"
    return f"other{(r, g, b)}"


def test_overlay_colours():
    source, frame, target = _patch(-40), _patch(0), _patch(40)
    cam = fit_camera([source, frame, target], width=192, height=192)
    img = render_overlay(source, target, frame, cam)
    T = np.linalg.inv(cam.T_cloud_camera)

    def at(x):
        p = T[:3, :3] @ np.array([x, 0.0, 500.0]) + T[:3, 3]
        return img[round(cam.fy * p[1] / p[2] + cam.cy), round(cam.fx * p[0] / p[2] + cam.cx)]

    assert _hue(at(-40)) == "red"
    assert _hue(at(0)) == "black"
    assert _hue(at(40)) == "blue"
    assert _hue(img[3, 3]) != "black" and img[3, 3].min() > 250  # white background


def test_overlay_coincident_surfaces_show_the_frame():
    """t=0: the frame equals the source; the frame wins ties, the target shows only where apart."""
    source = _patch(0)
    target = _patch(0, z=540.0)  # behind
    img = render_overlay(source, target, source, width=96, height=96)
    centre = img[40:56, 40:56].reshape(-1, 3)
    assert all(_hue(px) == "black" for px in centre)
    img2 = render_overlay(source, target, None, width=96, height=96)
    assert all(_hue(px) == "red" for px in img2[40:56, 40:56].reshape(-1, 3))


# -- files ------------------------------------------------------------------------------------


def _frames(k: int = 4) -> list[PointCloud]:
    base = ellipsoid_scan(50)
    return [
        base.transform(np.array([[1, 0, 0, 4.0 * i], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]))
        for i in range(k)
    ]


def test_gif_and_mp4_have_the_right_frame_count(tmp_path):
    frames = _frames(4)
    gif = write_animation(frames, tmp_path / "a.gif", RenderConfig(width=64, height=48, fps=10))
    assert iio.imread(gif, index=None).shape[:3] == (4, 48, 64)
    pytest.importorskip("imageio_ffmpeg")
    import imageio_ffmpeg

    mp4 = write_animation(frames, tmp_path / "a.mp4", RenderConfig(width=64, height=48, fps=10))
    reader = imageio_ffmpeg.read_frames(str(mp4))
    meta = next(reader)
    assert tuple(meta["size"]) == (64, 48)
    assert sum(1 for _ in reader) == 4
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "a.mp4"]  # no temporary files


def test_animation_writer_fixed_camera_and_abort(tmp_path):
    frames = _frames(3)
    with AnimationWriter(tmp_path / "w.gif", RenderConfig(width=48, height=48, fps=5)) as anim:
        images = [anim.append(c) for c in frames]
    cam = anim.camera
    assert cam is not None and np.allclose(
        cam.T_cloud_camera, fit_camera(frames[0], width=48, height=48, margin=0.15).T_cloud_camera
    )
    assert not np.array_equal(images[0], images[2])  # the cloud moves in a fixed view
    assert iio.imread(tmp_path / "w.gif", index=None).shape[0] == 3
    with (
        pytest.raises(RuntimeError),
        AnimationWriter(tmp_path / "x.gif", RenderConfig(width=32, height=32)) as anim,
    ):
        anim.append(frames[0])
        raise RuntimeError("boom")
    with pytest.raises(InputError):
        AnimationWriter(tmp_path / "y.avi")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["w.gif"]


def test_animation_writer_accepts_render_config(tmp_path):
    with AnimationWriter(tmp_path / "c.gif", RenderConfig(width=40, height=30, fps=4)) as anim:
        anim.add(_frames(1)[0])  # the name the morph command uses
    assert iio.imread(tmp_path / "c.gif", index=None).shape[:3] == (1, 30, 40)


def test_render_files_takes_its_settings_from_one_render_config(tmp_path):
    from facecloud import io as cloud_io
    from facecloud.render import render_files

    cloud = ellipsoid_scan(50)
    cloud_io.write(cloud, tmp_path / "a.ply")
    settings = RenderConfig(width=40, height=30, azimuth=20.0, roll=10.0, radius_scale=1.5)
    png = render_files([tmp_path / "a.ply"], tmp_path / "a.png", settings)
    expected = render(
        cloud_io.read(tmp_path / "a.ply"),
        width=40,
        height=30,
        azimuth=20.0,
        roll=10.0,
        radius_scale=1.5,
    )
    assert np.array_equal(iio.imread(png), expected)
    cloud_io.write(_frames(2)[1], tmp_path / "b.ply")
    inputs = [tmp_path / "a.ply", tmp_path / "b.ply"]
    gif = render_files(inputs, tmp_path / "a.gif", RenderConfig(width=24, height=16, fps=5))
    assert iio.imread(gif, index=None).shape[:3] == (2, 16, 24)


def test_read_sequence(tmp_path):
    (tmp_path / "m").mkdir()
    for name in ("a.ply", "b.ply"):
        (tmp_path / "m" / name).write_text("x")
    (tmp_path / "m" / "frames.json").write_text(
        json.dumps({"frames": [{"t": 0.0, "path": "a.ply"}, {"t": 1.0, "path": "b.ply"}]})
    )
    assert read_sequence(tmp_path / "m") == [
        (0.0, tmp_path / "m" / "a.ply"),
        (1.0, tmp_path / "m" / "b.ply"),
    ]
    (tmp_path / "e").mkdir()
    with pytest.raises(InputError, match=r"frames\.json"):
        read_sequence(tmp_path / "e")
    (tmp_path / "e" / "frames.json").write_text('{"frames": [{"time": 0}]}')
    with pytest.raises(InputError, match="expected"):
        read_sequence(tmp_path / "e")
    with pytest.raises(InputError, match="no such"):
        read_sequence([tmp_path / "nothing.ply"])


def test_cli_render_png_gif_and_errors(tmp_path):
    from facecloud.io import write

    frames = _frames(3)
    folder = tmp_path / "morph"
    folder.mkdir()
    entries = []
    for i, c in enumerate(frames):
        write(c, folder / f"f{i}.ply")
        entries.append({"t": i / 2, "path": f"f{i}.ply"})
    (folder / "frames.json").write_text(json.dumps({"frames": entries}))
    cli = [sys.executable, "-m", "facecloud"]
    ok = subprocess.run(
        [
            *cli,
            "render",
            str(folder / "f0.ply"),
            "--out",
            str(tmp_path / "f0.png"),
            "--width",
            "80",
            "--height",
            "60",
        ],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    assert iio.imread(tmp_path / "f0.png").shape == (60, 80, 3)
    ok = subprocess.run(
        [
            *cli,
            "render",
            str(folder),
            "--overlay",
            "--out",
            str(tmp_path / "o.gif"),
            "--width",
            "40",
            "--height",
            "40",
        ],
        capture_output=True,
        text=True,
    )
    assert ok.returncode == 0, ok.stderr
    assert iio.imread(tmp_path / "o.gif", index=None).shape[0] == 3
    bad = subprocess.run(
        [*cli, "render", str(folder), "--out", str(tmp_path / "many.png")],
        capture_output=True,
        text=True,
    )
    assert bad.returncode == 2
    assert "one cloud" in bad.stderr and "Traceback" not in bad.stderr
    assert not (tmp_path / "many.png").exists()


def test_coverage_is_relative_to_the_median():
    w = np.array([[0.0, 0.3, 1.2], [1.2, 1.2, 0.6]], np.float32)
    a = coverage(w)
    assert a[0, 0] == 0 and a[0, 2] == 1 and a[1, 2] == 1 and 0 < a[0, 1] < 1


def test_layered_coverage_keeps_a_surface_only_one_layer_shows_opaque():
    """Five samplings of one plane (a morph frame's scans, here five), four of them over
    its left three quarters only: as one surface the right quarter would be judged against
    the fivefold weight and let the background through (below half covered, which the
    crack filling leaves); with the layers it is as covered as one sampling's own render."""
    rng = np.random.default_rng(5)
    parts = []
    for k, right in enumerate((50.0, 25.0, 25.0, 25.0, 25.0)):
        g = np.arange(-50.0, 50.0 + 1e-9, 2.0) + 0.37 * k  # each its own sampling
        x, y = np.meshgrid(g[g <= right], g)
        z = 500.0 + rng.normal(0.0, 0.05, x.size)
        parts.append(np.column_stack([x.ravel(), y.ravel(), z]))
    xyz = np.concatenate(parts)
    layer = np.concatenate([np.full(len(p), k, np.uint8) for k, p in enumerate(parts)])
    radius = np.concatenate([surfel_radii(p) for p in parts])  # each sized in its own scan
    flat = PointCloud(
        xyz=xyz,
        normals=np.tile([0.0, 0.0, -1.0], (len(xyz), 1)),
        attributes={"radius": radius},
    )
    cam = Camera(1000.0, 1000.0, 127.5, 127.5, 256, 256)  # the plane: pixels 27-228
    alone = flat.with_attributes(layer=layer)
    plain = render(flat, cam, return_alpha=True)[..., 3] / 255.0
    layered = render(alone, cam, return_alpha=True)[..., 3] / 255.0
    own = render(flat.select(layer == 0), cam, return_alpha=True)[..., 3] / 255.0
    # the right quarter, away from its edges (x in 31-44 mm, |y| < 40 mm)
    cols, rows = slice(190, 216), slice(48, 208)
    assert own[rows, cols].min() > 0.99
    assert layered[rows, cols].min() > 0.99
    assert plain[rows, cols].mean() < 0.6, plain[rows, cols].mean()
    # one layer alone renders as without the attribute
    one = flat.select(layer == 0)
    assert np.array_equal(
        render(one.with_attributes(layer=np.zeros(len(one), np.uint8)), cam), render(one, cam)
    )


def test_roll_turns_the_picture_counter_clockwise():
    cloud = ellipsoid_scan(60)
    cam0, cam90 = fit_camera(cloud), fit_camera(cloud, roll=90)
    # the camera's right axis turns to where its up axis was: content turns counter-clockwise
    np.testing.assert_allclose(cam90.T_cloud_camera[:3, 0], cam0.T_cloud_camera[:3, 1], atol=1e-12)
    np.testing.assert_allclose(cam90.position, cam0.position)


def test_real_structured_light_face_renders_closed(data_dir):
    """Spacetime Faces smile (7118 irregular vertices, no normals): no holes where the mesh has none."""
    from conftest import need
    from facecloud.io import load_mesh_ply
    from facecloud.synthetic import render_range_image

    path = need(data_dir / "spacetime_faces" / "smile.ply")
    V, F = load_mesh_ply(path)
    cloud = PointCloud(V)
    cam = fit_camera(cloud)  # upright by default (no --roll -90 any more)
    rgba = render(cloud, cam, return_alpha=True)
    mesh = render_range_image(V, F, cam, T_camera_mesh=np.linalg.inv(cam.T_cloud_camera)).valid
    assert mesh.mean() > 0.25
    assert _hole_fraction(rgba, mesh) <= 0.005


def test_facecloud_render_is_the_package_before_and_after_it_is_imported():
    """``facecloud.render.render(cloud)`` (README) works on a fresh interpreter, without
    importing the package first, and ``facecloud.render`` is the package either way."""
    code = (
        "import sys, types, facecloud; "
        "assert 'facecloud.render' not in sys.modules; "
        "m = facecloud.render; assert isinstance(m, types.ModuleType); "
        "import facecloud.render as p; assert p is m and facecloud.render is m; "
        "assert callable(m.render) and not callable(m)"
    )
    run = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert run.returncode == 0, run.stderr


def test_dense_and_sparse_halves_both_close():
    """Radii follow the local spacing: a plane sampled at 1 mm on the left, 3 mm on the right."""
    dense = np.stack(np.meshgrid(np.arange(-60, 0, 1.0), np.arange(-30, 30, 1.0)), -1).reshape(
        -1, 2
    )
    sparse = np.stack(np.meshgrid(np.arange(0, 60, 3.0), np.arange(-30, 30, 3.0)), -1).reshape(
        -1, 2
    )
    xy = np.concatenate([dense, sparse])
    cloud = PointCloud(
        np.column_stack([xy, np.full(len(xy), 400.0)]), normals=np.tile([0, 0, -1.0], (len(xy), 1))
    )
    radii = surfel_radii(cloud.xyz)
    assert np.median(radii[len(dense) :]) > 2.5 * np.median(radii[: len(dense)])
    cam = Camera(800, 800, 127.5, 63.5, 256, 128)
    alpha = render(cloud, cam, return_alpha=True)[..., 3]
    inner = np.zeros_like(alpha, bool)
    inner[20:108, 20:236] = True  # well inside the 120 x 60 mm rectangle
    assert (alpha[inner] < 128).mean() <= 0.01


def test_one_render_pass_to_several_files(tmp_path):
    pytest.importorskip("imageio_ffmpeg")
    import imageio_ffmpeg

    frames = _frames(3)
    out = write_animation(
        frames, [tmp_path / "a.gif", tmp_path / "a.mp4"], RenderConfig(width=48, height=32)
    )
    assert out == [tmp_path / "a.gif", tmp_path / "a.mp4"]
    gif = iio.imread(tmp_path / "a.gif", index=None)
    assert gif.shape[:3] == (3, 32, 48)
    reader = imageio_ffmpeg.read_frames(str(tmp_path / "a.mp4"))
    next(reader)
    assert sum(1 for _ in reader) == 3
    # the same images as rendering to one file
    single = write_animation(frames, tmp_path / "b.gif", RenderConfig(width=48, height=32))
    assert np.array_equal(iio.imread(single, index=None), gif)


def test_image_does_not_depend_on_point_order_or_frame(rng):
    """Properties: a permutation of the points, or moving cloud and camera together, gives the same picture."""
    cloud = ellipsoid_scan(90, noise=0.1, rng=4)
    cloud = cloud.replace(colors=rng.uniform(0, 1, (len(cloud), 3)))
    cam = fit_camera(cloud, width=128, height=128, azimuth=15)
    base = render(cloud, cam).astype(int)
    shuffled = render(cloud.select(rng.permutation(len(cloud))), cam).astype(int)
    assert np.abs(shuffled - base).max() <= 1  # float summation order only
    c, s = np.cos(0.7), np.sin(0.7)
    T = np.array([[c, 0, s, 30.0], [0, 1, 0, -12.0], [-s, 0, c, 250.0], [0, 0, 0, 1]])
    moved = render(cloud.transform(T), cam.transformed(T)).astype(int)
    assert np.abs(moved - base).max() <= 2
    assert (np.abs(moved - base) > 1).mean() < 0.001


# -- orientation: a face is upright by default ---------------------------------------------


@pytest.mark.parametrize("name", ["neutral", "smile", "disgust", "surprise"])
def test_spacetime_faces_open_upright(data_dir, name):
    """The Spacetime scans lie sideways in their frame (the face's long axis is x): the view's
    down is +x, what ``--roll -90`` gave before, so the forehead is at the top."""
    from conftest import need
    from facecloud.io import read

    cloud = read(need(data_dir / "spacetime_faces" / f"{name}.ply"))
    cam = fit_camera(cloud)
    np.testing.assert_allclose(cam.T_cloud_camera[:3, 1], [1.0, 0.0, 0.0], atol=1e-12)
    old = fit_camera(cloud, down=[0.0, 1.0, 0.0], roll=-90)
    np.testing.assert_allclose(cam.T_cloud_camera, old.T_cloud_camera, atol=1e-9)
    # the nose tip (the point nearest the camera) lies below the image centre and the widest
    # rows (forehead, cheeks) above the chin's: rows in the upper half are wider
    uv = (cloud.xyz - cam.position) @ cam.T_cloud_camera[:3, :3]
    rows = uv[:, 1] / uv[:, 2]
    tip = int(np.argmin(uv[:, 2]))
    assert rows[tip] > np.median(rows) - 0.01
    cols = uv[:, 0] / uv[:, 2]
    top, bottom = rows < np.quantile(rows, 0.3), rows > np.quantile(rows, 0.7)
    assert np.ptp(cols[top]) > np.ptp(cols[bottom])


def test_faces_in_a_camera_frame_keep_their_view(face_pair):
    """Synthetic and Kinect scans (y down) and frames without a camera keep exactly +y down."""
    src, tgt, _ = face_pair
    for cloud in (src, tgt, src.replace(camera=None), PointCloud(src.xyz)):
        cam = fit_camera(cloud)
        assert np.array_equal(
            cam.T_cloud_camera[:3, 1], fit_camera(cloud, down=[0, 1.0, 0]).T_cloud_camera[:3, 1]
        )
    assert np.array_equal(
        fit_camera(src.replace(camera=None)).T_cloud_camera,
        fit_camera(src.replace(camera=None), down=[0.0, 1.0, 0.0]).T_cloud_camera,
    )


def test_face_down_needs_a_clear_long_axis_and_nose():
    from facecloud.render.camera import face_down

    # a round cap has no long axis: the default stays
    cloud = ellipsoid_scan(60)
    assert np.array_equal(face_down(cloud.xyz, [0, 0, -1.0]), [0.0, 1.0, 0.0])
    # a long shape along x without a nose: no sign, the default stays
    flat = np.column_stack(
        [np.linspace(-100, 100, 400), np.tile([-30.0, 30.0], 200), np.zeros(400)]
    )
    assert np.array_equal(face_down(flat, [0, 0, -1.0]), [0.0, 1.0, 0.0])


def test_sequence_bounds_fit_the_camera_of_the_list(rng):
    """``render DIR`` fits its camera from SceneBounds, one cloud at a time: the same camera."""
    from facecloud.render.camera import SceneBounds

    frames = _frames(4)
    bounds = SceneBounds()
    for f in frames:
        bounds.add(f)
    for kw in ({}, {"azimuth": 20.0, "elevation": -10.0, "roll": 15.0}):
        a, b = fit_camera(frames, **kw), fit_camera(bounds, **kw)
        np.testing.assert_array_equal(a.T_cloud_camera, b.T_cloud_camera)
        assert a.fx == b.fx


def test_render_of_a_folder_is_the_render_of_its_frames(tmp_path):
    """The streamed ``render DIR`` writes the file write_animation writes for the list."""
    from facecloud.io import read, write
    from facecloud.render import render_files

    folder = tmp_path / "f"
    folder.mkdir()
    frames = _frames(3)
    for i, c in enumerate(frames):
        write(c, folder / f"f{i}.ply")
    (folder / "frames.json").write_text(
        json.dumps({"frames": [{"t": i / 2, "path": f"f{i}.ply"} for i in range(3)]})
    )
    settings = RenderConfig(width=48, height=40)
    render_files([folder], tmp_path / "a.gif", settings)
    write_animation([read(folder / f"f{i}.ply") for i in range(3)], tmp_path / "b.gif", settings)
    assert (tmp_path / "a.gif").read_bytes() == (tmp_path / "b.gif").read_bytes()


def test_gif_frames_wait_on_disk_and_encode_as_imageio_would(tmp_path, rng):
    images = [rng.integers(0, 255, (30, 40, 3), dtype=np.uint8) for _ in range(3)]
    images.insert(1, images[0].copy())  # a repeated frame (Pillow merges its duration)
    with AnimationWriter(tmp_path / "a.gif", RenderConfig(fps=12)) as anim:
        for im in images:
            anim.append_image(im)
    iio.imwrite(tmp_path / "b.gif", np.stack(images), extension=".gif", duration=1000 / 12, loop=0)
    assert (tmp_path / "a.gif").read_bytes() == (tmp_path / "b.gif").read_bytes()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.gif", "b.gif"]
