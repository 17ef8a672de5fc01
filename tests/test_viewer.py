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


def test_page_is_self_contained_and_compact(tmp_path):
    frames = [_dome(bulge=b) for b in (10.0, 20.0, 30.0)]
    path = write_viewer(frames, tmp_path / "v.html", times=[0.0, 0.5, 1.0])
    html = path.read_text(encoding="utf-8")
    assert "http://" not in html and "https://" not in html  # offline: nothing fetched
    data = _data(html)
    assert [f["t"] for f in data["frames"]] == [0.0, 0.5, 1.0]
    assert data["interpolate"] is True
    # colours do not change between frames: stored once
    assert len({f["col"] for f in data["frames"]}) == 1
    # positions decode back to within the uint16 quantisation step
    pos = np.frombuffer(base64.b64decode(data["blobs"][data["frames"][2]["pos"]]), "<u2").reshape(
        -1, 3
    )
    xyz = np.asarray(data["bbox_min"]) + pos / 65535.0 * np.asarray(data["bbox_size"])
    assert np.abs(xyz - frames[2].xyz).max() <= np.max(data["bbox_size"]) / 65535.0
    # about 13.3 bytes per point per frame (base64 of 10), plus one colour field and the page
    assert path.stat().st_size < 3 * 3600 * 13.5 + 3600 * 4 + 20_000
    # sprite radii follow the surfel radii
    rad = np.frombuffer(base64.b64decode(data["blobs"][data["frames"][0]["rad"]]), np.uint8)
    assert len(rad) == 3600 and rad.min() >= 1 and data["radius_max"] > 0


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
