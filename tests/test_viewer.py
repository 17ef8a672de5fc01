"""The standalone HTML viewer: content checks, and a real headless Chromium run (Playwright).

The browser test needs the Debian package ``chromium`` (never ``playwright
install``). Without it the test skips, unless FACECLOUD_REQUIRE_BROWSER=1
(CI), where it fails.
"""

from __future__ import annotations

import base64
import io
import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facecloud.cloud import PointCloud
from facecloud.config import RenderConfig
from facecloud.errors import InputError
from facecloud.io.ply import read_ply
from facecloud.render import view_files, viewer_html, write_viewer

CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
    # WebGL without a GPU: SwiftShader. Chromium 156 here falls back to it on its own; newer
    # releases want it allowed explicitly.
    "--enable-unsafe-swiftshader",
]


def _dome(n: int = 60, bulge: float = 30.0, colored: bool = True) -> PointCloud:
    """A bumpy dome facing the sensor (toward -z), n x n points, 80 mm across."""
    g = np.linspace(-40, 40, n)
    x, y = np.meshgrid(g, g)
    z = (
        500.0
        - bulge * np.exp(-(x**2 + y**2) / 900.0)
        - 8.0 * np.exp(-((x - 15) ** 2 + (y + 10) ** 2) / 60.0)
    )
    xyz = np.column_stack([x.ravel(), y.ravel(), z.ravel()])
    colors = None
    if colored:
        colors = np.column_stack(
            [0.5 + 0.5 * (x.ravel() > 0), np.full(x.size, 0.6), 0.5 + 0.5 * (y.ravel() > 0)]
        )
    return PointCloud(xyz, colors=colors)


def _data(html: str) -> dict:
    m = re.search(r'<script id="facecloud-data" type="application/json">(.*?)</script>', html, re.S)
    assert m is not None
    return json.loads(m.group(1))


def _blob(data: dict, index: int, dtype: str, cols: int) -> np.ndarray:
    return np.frombuffer(base64.b64decode(data["blobs"][index]), dtype).reshape(-1, cols)


def _evaluate(data: dict, t: float) -> np.ndarray:
    """Positions the page draws at time ``t``, computed from its data as the page does (the
    piece whose span holds t; ``M(t) (a + m (b - a))``, ``M`` from the stored twist by the
    matrix exponential)."""
    from scipy.linalg import expm

    piece = [p for p in data["pieces"] if p["t_lo"] <= t + 1e-12][-1]
    tc = min(max(t, piece["t_lo"]), piece["t_hi"])
    m = (tc - piece["t_a"]) / (piece["t_b"] - piece["t_a"]) if piece["t_b"] != piece["t_a"] else 0
    lo, size = np.asarray(piece["lo"]), np.asarray(piece["size"])
    a, b = (lo + _blob(data, i, "<u2", 3) / 65535.0 * size for i in piece["pos"])
    base = a + m * (b - a)
    mo = piece["motion"]
    if mo is None:
        return base
    w, v = np.asarray(mo["twist"][:3]), np.asarray(mo["twist"][3:])
    xi = np.zeros((4, 4))
    xi[:3, :3] = [[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]
    xi[:3, 3] = v
    M = np.asarray(mo["A"]).reshape(4, 4).T @ expm((tc - mo["s"]) * xi)
    return base @ M[:3, :3].T + M[:3, 3]


def test_page_is_self_contained_and_compact(tmp_path):
    frames = [_dome(bulge=b) for b in (10.0, 20.0, 30.0)]
    path = write_viewer(frames, tmp_path / "v.html", times=[0.0, 0.5, 1.0])
    html = path.read_text(encoding="utf-8")
    assert "http://" not in html and "https://" not in html  # offline: nothing fetched
    data = _data(html)
    assert data["times"] == [0.0, 0.5, 1.0]
    assert data["interpolate"] is True
    # plain clouds: one piece per pair of frames, blending linearly (no motion)
    assert [(p["t_a"], p["t_b"]) for p in data["pieces"]] == [(0.0, 0.5), (0.5, 1.0)]
    assert all(p["motion"] is None and p["alpha"] is None for p in data["pieces"])
    # colours do not change between frames: stored once
    assert len({i for p in data["pieces"] for i in p["col"]}) == 1
    # consecutive pieces share their common frame
    assert data["pieces"][0]["pos"][1] == data["pieces"][1]["pos"][0]
    # positions decode back to within the uint16 quantisation step, at each frame time
    for t, frame in zip(data["times"], frames, strict=True):
        err = np.abs(_evaluate(data, t) - frame.xyz).max()
        assert err <= max(p["size"][k] for p in data["pieces"] for k in range(3)) / 65535.0
    # about 2 x 13.3 bytes per point per piece (base64 of both ends), less where shared
    assert path.stat().st_size < 3 * 3600 * 13.5 + 3600 * 4 + 20_000
    # sprite radii follow the surfel radii
    rad = _blob(data, data["pieces"][0]["rad"][0], np.uint8, 1)
    assert len(rad) == 3600 and rad.min() >= 1 and data["radius_max"] > 0


@pytest.fixture(scope="module")
def animation():
    """A small three-keyframe morph (64 x 64 synthetic scans)."""
    from facecloud.config import Config
    from facecloud.pipeline import animate
    from facecloud.synthetic import default_camera, scan_sequence

    cam = default_camera(64, 64, focal=1400.0 * 64 / 200.0)
    scans, _ = scan_sequence(
        ["neutral", "smile", "surprise"], head_motion=(4.0, 8.0), rng=1, camera=cam
    )
    return animate(scans, Config(), rng=0)


def test_page_of_a_morph_is_exact_at_every_t_and_stores_each_segment_once(animation):
    from facecloud.pipeline import frame_times

    data = _data(viewer_html(animation, frame_times(3, 9)))
    assert len(data["pieces"]) == 2 and all(p["motion"] for p in data["pieces"])
    for t in [0.0, 0.1, 0.25, 0.5, 0.93, 1.0, 1.3, 1.75, 2.0]:
        want = animation.frame(t).xyz
        step = max(max(p["size"]) for p in data["pieces"]) / 65535.0
        assert np.abs(_evaluate(data, t) - want).max() <= 2 * step, t


def test_page_of_a_stabilised_morph(animation):
    import dataclasses

    from facecloud.pipeline import frame_times

    still = dataclasses.replace(animation, stabilize=True)
    data = _data(viewer_html(still, frame_times(3, 5)))
    for t in [0.0, 0.4, 1.0, 1.6, 2.0]:
        step = max(max(p["size"]) for p in data["pieces"]) / 65535.0
        assert np.abs(_evaluate(data, t) - still.frame(t).xyz).max() <= 2 * step, t


def test_page_size_does_not_depend_on_the_frame_count(animation, tmp_path):
    from facecloud.io import write_frames
    from facecloud.pipeline import frame_times

    sizes = {}
    for n in (30, 300):
        times = frame_times(3, n)
        sizes[n] = len(viewer_html(animation, times))
        folder = tmp_path / f"f{n}"
        write_frames((animation.frame(float(t)) for t in times), times, folder, motion=animation)
        page = view_files([folder], tmp_path / f"v{n}.html")
        sizes[f"dir{n}"] = page.stat().st_size
    # only the frame times grow (~20 bytes a frame), not frames x points
    assert sizes[300] - sizes[30] < 300 * 25, sizes
    assert sizes["dir300"] - sizes["dir30"] < 300 * 25, sizes
    assert abs(sizes["dir30"] - sizes[30]) < 0.02 * sizes[30], sizes


@pytest.mark.parametrize("all_points", [False, True])
def test_morph_folder_page_matches_the_frames(animation, tmp_path, all_points):
    """The page of a morph folder plays every point of the morph: from segments.npz when
    the frame files hold only what each frame shows, from the files with all_points."""
    from facecloud.io import read, write_frames
    from facecloud.pipeline import frame_times

    times = frame_times(3, 7)
    write_frames(
        [animation.frame(float(t)) for t in times],
        times,
        tmp_path / "f",
        motion=animation,
        all_points=all_points,
    )
    assert (tmp_path / "f" / "segments.npz").is_file() is not all_points
    data = _data(view_files([tmp_path / "f"], tmp_path / "v.html").read_text(encoding="utf-8"))
    assert len(data["pieces"]) == 2
    for i, t in enumerate(times):
        full = animation.frame(float(t))
        if all_points:
            assert len(read(tmp_path / "f" / f"frame_{i:04d}.ply")) == len(full)
        step = max(max(p["size"]) for p in data["pieces"]) / 65535.0
        assert np.abs(_evaluate(data, float(t)) - full.xyz).max() <= 2 * step + 1e-3


def test_opacity_attribute_becomes_alpha(tmp_path):
    from facecloud.io import read, write

    a = _dome(20)
    alpha = np.linspace(0.0, 1.0, len(a))
    write(a.with_attributes(opacity=alpha), tmp_path / "o.ply")
    cloud = read(tmp_path / "o.ply")
    data = _data(viewer_html([cloud, cloud]))
    assert data["alpha"] is True
    stored = _blob(data, data["pieces"][0]["alpha"][0], np.uint8, 1)[:, 0]
    np.testing.assert_allclose(stored / 255.0, alpha, atol=0.5 / 255 + 1e-9)
    assert _data(viewer_html([a, a]))["alpha"] is False  # without it: opaque


def test_viewer_rejects_empty_and_mismatched():
    with pytest.raises(InputError):
        viewer_html([])
    with pytest.raises(InputError):
        viewer_html([PointCloud(np.zeros((0, 3)))])
    with pytest.raises(InputError):
        viewer_html([_dome(10)], times=[0.0, 1.0])


def test_different_point_counts_are_not_interpolated():
    data = _data(viewer_html([_dome(20), _dome(25)]))
    assert data["interpolate"] is False


def test_view_files_takes_its_settings_from_one_render_config(tmp_path):
    from facecloud import io as cloud_io

    for i, bulge in enumerate((10.0, 30.0)):
        cloud_io.write(_dome(20, bulge), tmp_path / f"f{i}.ply")
    inputs = [tmp_path / "f0.ply", tmp_path / "f1.ply"]
    settings = RenderConfig(fps=7, azimuth=20.0, elevation=10.0, roll=30.0)
    page = view_files(inputs, tmp_path / "v.html", settings).read_text(encoding="utf-8")
    frames = [cloud_io.read(p) for p in inputs]
    same = viewer_html(frames, [0.0, 1.0], fps=7, azimuth=20.0, elevation=10.0, roll=30.0)
    assert _data(page) == _data(same)
    assert _data(page)["fps"] == 7.0
    default = _data(view_files(inputs, tmp_path / "d.html").read_text(encoding="utf-8"))
    assert default["fps"] == RenderConfig().fps and default["view"] != _data(page)["view"]
    with pytest.raises(InputError, match="html"):
        view_files(inputs, tmp_path / "v.png", settings)


def _browser():
    """A launched headless Chromium, or skip/fail when there is none."""
    exe = shutil.which("chromium") or (
        "/usr/bin/chromium" if Path("/usr/bin/chromium").exists() else None
    )
    required = os.environ.get("FACECLOUD_REQUIRE_BROWSER") == "1"
    if exe is None:
        if required:
            pytest.fail("FACECLOUD_REQUIRE_BROWSER=1 but chromium is not installed")
        pytest.skip("chromium not installed (apt-get install chromium)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        if required:
            pytest.fail("FACECLOUD_REQUIRE_BROWSER=1 but playwright is not installed")
        pytest.skip("playwright not installed")
    return exe, sync_playwright


def _png(data: bytes) -> np.ndarray:
    import imageio.v3 as iio

    return iio.imread(io.BytesIO(data))[..., :3].astype(int)


@pytest.mark.browser
def test_viewer_plays_in_headless_chromium(tmp_path):
    exe, sync_playwright = _browser()
    frames = [_dome(bulge=b) for b in (5.0, 20.0, 35.0)]
    # the CLI path: a morph folder with frames.json
    from facecloud.io import write

    folder = tmp_path / "morph"
    folder.mkdir()
    for i, c in enumerate(frames):
        write(c, folder / f"f{i}.ply")
    entries = [{"t": i / 2, "path": f"f{i}.ply"} for i in range(3)]
    (folder / "frames.json").write_text(json.dumps({"frames": entries}))
    page_path = tmp_path / "viewer.html"
    run = subprocess.run(
        [sys.executable, "-m", "facecloud", "view", str(folder), "--out", str(page_path)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    bg = np.array(_data(page_path.read_text(encoding="utf-8"))["background"]) * 255

    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 480, "height": 400})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(page_path.as_uri())
            page.wait_for_function(
                "window.facecloudViewer && (window.facecloudViewer.ready || window.facecloudViewer.error)",
                timeout=30_000,
            )
            assert page.evaluate("window.facecloudViewer.error") is None
            assert page.evaluate("window.facecloudViewer.frameCount") == 3
            canvas = page.locator("#view")
            first = _png(canvas.screenshot())
            # the face is on the canvas: many pixels differ from the background
            drawn = np.abs(first - bg).sum(axis=2) > 30
            assert drawn.mean() > 0.05
            # move the slider like a user (input event) to the last frame
            page.eval_on_selector(
                "#time",
                "el => { el.value = el.max; el.dispatchEvent(new Event('input', {bubbles: true})); }",
            )
            page.wait_for_function("window.facecloudViewer.time === 2")
            page.evaluate("window.facecloudViewer.draw()")
            last = _png(canvas.screenshot())
            assert (
                np.abs(last - first).sum(axis=2).astype(bool).mean() > 0.01
            )  # the image changes with t
            assert "t = 1.00" in page.inner_text("#tlabel")
            # halfway between frames (same point count): interpolated, differs from both ends
            page.evaluate("window.facecloudViewer.setTime(1.5)")
            mid = _png(canvas.screenshot())
            assert np.abs(mid - last).sum() > 0 and np.abs(mid - first).sum() > 0
            # orbit by dragging, then play
            box = canvas.bounding_box()
            assert box is not None
            page.mouse.move(box["x"] + 200, box["y"] + 150)
            page.mouse.down()
            page.mouse.move(box["x"] + 300, box["y"] + 170, steps=5)
            page.mouse.up()
            page.evaluate("window.facecloudViewer.draw()")
            turned = _png(canvas.screenshot())
            assert np.abs(turned - mid).sum(axis=2).astype(bool).mean() > 0.01
            page.evaluate("window.facecloudViewer.setTime(0)")
            page.click("#play")
            page.wait_for_function("window.facecloudViewer.time > 0.2", timeout=10_000)
        finally:
            browser.close()
    assert errors == []


def test_view_command_refuses_a_non_html_output(tmp_path):
    from facecloud.io import write

    write(_dome(10), tmp_path / "a.ply")
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "facecloud",
            "view",
            str(tmp_path / "a.ply"),
            "--out",
            str(tmp_path / "v.png"),
        ],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 2
    assert ".html" in run.stderr and "Traceback" not in run.stderr
    assert not (tmp_path / "v.png").exists()


def _open(page, path: Path) -> None:
    page.goto(path.as_uri())
    page.wait_for_function(
        "window.facecloudViewer && (window.facecloudViewer.ready || window.facecloudViewer.error)",
        timeout=30_000,
    )
    assert page.evaluate("window.facecloudViewer.error") is None


@pytest.mark.browser
def test_morph_page_and_opacity_in_headless_chromium(tmp_path, animation):
    """A morph folder (motion.json: one piece per segment) plays; opacity 0 hides points."""
    exe, sync_playwright = _browser()
    from facecloud.io import write, write_frames
    from facecloud.pipeline import frame_times

    times = frame_times(3, 25)
    folder = tmp_path / "morph"
    write_frames((animation.frame(float(t)) for t in times), times, folder, motion=animation)
    page_path = tmp_path / "viewer.html"
    run = subprocess.run(
        [sys.executable, "-m", "facecloud", "view", str(folder), "--out", str(page_path)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    bg = np.array(_data(page_path.read_text(encoding="utf-8"))["background"]) * 255
    dome = _dome(40, colored=False)
    half = np.where(dome.xyz[:, 0] < 0, 0.0, 1.0)
    for name, alpha in (("opaque", np.ones(len(dome))), ("half", half), ("none", 0 * half)):
        write(dome.with_attributes(opacity=alpha), tmp_path / f"{name}.ply")
        write_viewer([read_ply(tmp_path / f"{name}.ply")], tmp_path / f"{name}.html")

    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 480, "height": 400})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            _open(page, page_path)
            assert page.evaluate("window.facecloudViewer.frameCount") == 25
            assert page.evaluate("window.facecloudViewer.pieceCount") == 2
            canvas = page.locator("#view")
            shots = {}
            for s in (0, 6, 12, 18, 24):
                page.evaluate(f"window.facecloudViewer.setTime({s})")
                shots[s] = _png(canvas.screenshot())
                assert (np.abs(shots[s] - bg).sum(axis=2) > 30).mean() > 0.05, s
            # the morph moves: each quarter of the way differs from the next
            for a, b in ((0, 6), (6, 12), (12, 18), (18, 24)):
                assert np.abs(shots[a] - shots[b]).sum(axis=2).astype(bool).mean() > 0.005
            assert "t = 2.00" in page.inner_text("#tlabel")
            page.evaluate("window.facecloudViewer.setTime(3.5)")  # between frames: in the piece
            assert "t = 0.29" in page.inner_text("#tlabel")
            shot = {}
            for name in ("opaque", "half", "none"):
                _open(page, tmp_path / f"{name}.html")
                shot[name] = _png(canvas.screenshot())
            # (the page's controls overlap the canvas in every screenshot: compare with "none")
            empty = (np.abs(shot["none"] - bg).sum(axis=2) > 30).mean()
            drawn = {k: (np.abs(v - shot["none"]).sum(axis=2) > 30).mean() for k, v in shot.items()}
            assert drawn["opaque"] > 0.2 and empty < 0.2
            assert 0.3 * drawn["opaque"] < drawn["half"] < 0.7 * drawn["opaque"]
        finally:
            browser.close()
    assert errors == []


def test_fading_morph_stores_each_segments_opacity_ramps(tmp_path, animation):
    """Frames that fade (the cross-fade's swaps) play their ramps exactly: from the
    Animation and from a morph folder (opacity.npz), not a blend of two clipped frames."""
    from facecloud.io import write_frames
    from facecloud.pipeline import frame_times

    times = frame_times(3, 21)
    folder = tmp_path / "morph"
    write_frames((animation.frame(float(t)) for t in times), times, folder, motion=animation)
    assert (folder / "opacity.npz").is_file()
    page = view_files([folder], tmp_path / "v.html").read_text(encoding="utf-8")
    for data in (_data(viewer_html(animation, times)), _data(page)):
        assert len(data["pieces"]) == 2
        for piece in data["pieces"]:
            s = min(int(np.floor(piece["t_lo"] + 1e-9)), 1)
            seg = animation.segments[s]
            lo, size = piece["alpha_box"]
            a0, a1 = (lo + size * _blob(data, e, "<u2", 1)[:, 0] / 65535.0 for e in piece["alpha"])
            for stored, t in ((a0, piece["t_a"]), (a1, piece["t_b"])):
                ramp = seg.opacity0 + (t - s) * seg.d_opacity  # unclipped
                np.testing.assert_allclose(stored, ramp, atol=size / 65535.0 + 1e-5)
            # between two frames the page's clipped blend is the frame's own opacity
            t = 0.5 * (piece["t_a"] + piece["t_b"])
            m = (t - piece["t_a"]) / (piece["t_b"] - piece["t_a"])
            want = animation.frame(t).attributes["opacity"]
            np.testing.assert_allclose(np.clip(a0 + m * (a1 - a0), 0, 1), want, atol=1e-3)


def test_sprites_take_the_frames_own_radius():
    """Frames that carry a ``radius`` (the cross-fade's points, sized in their own scan) keep
    it in the page instead of sizes from the frame's own neighbours."""
    dome = _dome(30, colored=False)
    radius = np.linspace(0.5, 2.0, len(dome))
    data = _data(viewer_html([dome.with_attributes(radius=radius)] * 2))
    stored = _blob(data, data["pieces"][0]["rad"][0], np.uint8, 1)[:, 0]
    np.testing.assert_allclose(
        stored / 255.0 * data["radius_max"], radius, atol=data["radius_max"] / 255
    )
    plain = _data(viewer_html([dome] * 2))  # without it: sized from the neighbours
    assert abs(plain["radius_max"] - radius.max()) > 0.5
