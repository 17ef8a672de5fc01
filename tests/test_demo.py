"""The demo runs the whole pipeline on synthetic scans and writes what it promises."""

from __future__ import annotations

import json
import subprocess
import sys

import imageio.v3 as iio
import numpy as np

from facecloud.io import read


def test_demo_writes_scans_clouds_frames_renders_and_viewer(tmp_path):
    out = tmp_path / "demo"
    run = subprocess.run(
        [sys.executable, "-m", "facecloud", "demo", "--out", str(out), "--frames", "5"],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    # acquisition: range images that read back with colour and camera
    scan = read(out / "scans" / "smile_depth.tiff")
    assert scan.camera is not None and scan.colors is not None and len(scan) > 10_000
    # stages 2-3: preprocessed clouds with unit normals
    cloud = read(out / "clouds" / "smile.ply")
    assert cloud.normals is not None
    assert np.allclose(np.linalg.norm(cloud.normals, axis=1), 1.0, atol=1e-3)
    # stages 4-6: frames through three keyframes, t from 0 to 2
    index = json.loads((out / "frames" / "frames.json").read_text())["frames"]
    assert [f["t"] for f in index] == [0.0, 0.5, 1.0, 1.5, 2.0]
    frames = [read(out / "frames" / f["path"]) for f in index]
    assert all(f.normals is not None and f.colors is not None and len(f) > 10_000 for f in frames)
    # the first frame sits on the first keyframe's surface (t=0 reproduces the source)
    first = read(out / "clouds" / "neutral.ply")
    from scipy.spatial import cKDTree

    d, _ = cKDTree(first.xyz).query(frames[0].xyz)
    assert np.median(d) < 0.5  # mm
    # stage 7: a still that is not blank, animations with every frame, the viewer
    image = iio.imread(out / "frame.png")
    assert (image[..., :3] < 250).any(axis=-1).mean() > 0.2
    assert iio.imread(out / "morph.gif", index=None).shape[0] == 5
    html = (out / "viewer.html").read_text()
    assert "<canvas" in html and 'src="http' not in html  # standalone: no remote scripts
    assert run.stderr.count("wrote") == 1
