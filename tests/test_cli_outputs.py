"""Outputs on the command line (issue #13, cases 1-2): every output problem is one line and
exit code 2 before any work; morph frames stream to disk into a folder that is swapped in,
so memory does not grow with the frame count and no run leaves stale or half-written files."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from facecloud.io import read, write

ROOT_USER = hasattr(os, "geteuid") and os.geteuid() == 0


def _cli(*args: str | Path, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONWARNINGS": "default"}
    return subprocess.run(
        [sys.executable, "-m", "facecloud", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


def _one_line(res: subprocess.CompletedProcess[str], *fragments: str) -> str:
    """The run failed with exit 2 and one stderr line holding every fragment."""
    assert res.returncode == 2, res.stderr
    assert "Traceback" not in res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    assert lines[0].startswith("facecloud: error: ")
    for f in fragments:
        assert f in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def pair(tmp_path_factory) -> tuple[Path, Path]:
    """A small synthetic pair (64 x 64 range scans, ~1.9k points each) as PLY files."""
    from facecloud.synthetic import default_camera, scan_pair

    folder = tmp_path_factory.mktemp("pair")
    cam = default_camera(64, 64, focal=1400.0 * 64 / 200.0)
    src, tgt, _ = scan_pair("neutral", "smile", head_motion=(3.0, 4.0), rng=1, camera=cam)
    write(src, folder / "a.ply")
    write(tgt, folder / "b.ply")
    return folder / "a.ply", folder / "b.ply"


@pytest.fixture
def readonly(tmp_path):
    """A folder this process may not write in (mode 555; for root, the immutable flag)."""
    folder = tmp_path / "ro"
    folder.mkdir()
    if ROOT_USER:
        if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode:
            pytest.skip("root, and chattr +i is not available here")
        yield folder
        subprocess.run(["chattr", "-i", str(folder)], check=True)
        return
    folder.chmod(0o555)
    yield folder
    folder.chmod(0o755)


@pytest.mark.parametrize(
    "command",
    [
        ["convert", "{a}", "{ro}/x.ply"],
        ["render", "{a}", "--out", "{ro}/x.png"],
        ["view", "{a}", "--out", "{ro}/x.html"],
        ["match", "{a}", "{b}", "--out", "{ro}/m.npz"],
        ["morph", "{a}", "{b}", "--frames", "3", "--out", "{ro}/f"],
        ["morph", "{a}", "{b}", "--frames", "3", "--out", "{tmp}/f", "--render", "{ro}/a.gif"],
        ["preprocess", "{a}", "{ro}/x.ply"],
        ["align", "{a}", "{b}", "--out", "{ro}/T.json"],
        ["synth", "neutral", "--out", "{ro}/s"],
        ["dump-config", "--out", "{ro}/c.toml"],
    ],
    ids=lambda c: " ".join(c[:1] + [w for w in c if w.startswith("--")][:2]),
)
def test_unwritable_output_folder_fails_before_work(tmp_path, pair, readonly, command):
    a, b = pair
    args = [w.format(a=a, b=b, ro=readonly, tmp=tmp_path) for w in command]
    res = _cli(*args, timeout=60)
    _one_line(res, str(readonly), "cannot write")
    assert res.stdout == ""
    assert list(readonly.iterdir()) == []
    assert not (tmp_path / "f").exists()  # the morph did not run: nothing written beside either


@pytest.mark.parametrize(
    ("command", "fragments"),
    [
        (["convert", "{a}", "{dir}"], ["DST is a folder"]),
        (["render", "{a}", "--out", "{dir}"], ["--out is a folder"]),
        (["match", "{a}", "{b}", "--out", "{dir}"], ["--out is a folder"]),
        (["view", "{a}", "--out", "{dir}"], ["--out is a folder"]),
        (["info", "{a}", "-c", "{dir}"], []),  # info takes no config: click's usage error
        (["render", "{a}", "--out", "{tmp}/x.png", "-c", "{dir}"], ["-c/--config is a folder"]),
        (["morph", "{a}", "{b}", "--out", "{a}"], ["is a file, not a folder"]),
        (["synth", "neutral", "--out", "{a}"], ["--out is a file"]),
        (["convert", "{a}", "{a}/x.ply"], ["is a file, not a folder"]),
    ],
)
def test_output_path_of_the_wrong_kind_is_one_line(tmp_path, pair, command, fragments):
    a, b = pair
    folder = tmp_path / "somedir"
    folder.mkdir()
    args = [w.format(a=a, b=b, dir=folder, tmp=tmp_path) for w in command]
    res = _cli(*args, timeout=60)
    if not fragments:
        assert res.returncode == 2 and "Traceback" not in res.stderr
        return
    _one_line(res, *fragments)
    assert list(folder.iterdir()) == []
    assert not (tmp_path / "x.png").exists()


@pytest.mark.parametrize(
    ("options", "fragments"),
    [
        (["--width", "100000", "--height", "100000"], ["--width x --height", "16777216"]),
        (["--width", "0"], ["--width must be a positive whole number of pixels, got 0"]),
        (["--height", "-3"], ["--height must be a positive whole number of pixels, got -3"]),
        (["--fps", "0"], ["--fps must be a positive number"]),
    ],
)
def test_render_sizes_and_rates_are_checked_before_allocating(tmp_path, pair, options, fragments):
    out = tmp_path / "x.gif"
    res = _cli("render", pair[0], "--out", out, *options, timeout=60)
    _one_line(res, *fragments)
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_config_render_size_is_named_as_written(tmp_path, pair):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nwidth = 0\n")
    res = _cli("render", pair[0], "--out", tmp_path / "x.png", "-c", cfg, timeout=60)
    _one_line(res, "[render] width must be a positive whole number of pixels")


def test_view_and_render_refuse_fps_0_alike(tmp_path, pair):
    view = _cli("view", pair[0], "--out", tmp_path / "v.html", "--fps", "0", timeout=60)
    render = _cli("render", pair[0], pair[1], "--out", tmp_path / "a.gif", "--fps", "0")
    assert (
        _one_line(view, "--fps").split("--fps")[1] == _one_line(render, "--fps").split("--fps")[1]
    )
    assert list(tmp_path.iterdir()) == []


def test_missing_parent_folders_are_created_by_every_command(tmp_path, pair):
    """One rule: a missing parent folder is created when the output is written."""
    a, b = pair
    runs = [
        (["convert", a, "{out}"], "n1/deep/x.pcd"),
        (["preprocess", a, "{out}"], "n2/x.ply"),
        (["render", a, "--out", "{out}", "--width", "32", "--height", "32"], "n3/x.png"),
        (["view", a, "--out", "{out}"], "n4/v.html"),
        (["dump-config", "--out", "{out}"], "n5/c.toml"),
        (["match", a, b, "--out", "{out}"], "n6/m.npz"),
        (["morph", a, b, "--frames", "2", "--out", "{out}"], "n7/deep/frames"),
    ]
    for args, out in runs:
        res = _cli(*[str(w).format(out=tmp_path / out) for w in args], timeout=120)
        assert res.returncode == 0, res.stderr
        assert (tmp_path / out).exists()


def test_morph_streams_frames_memory_does_not_grow_with_frames(tmp_path, pair):
    """``morph --frames 2000`` of a small pair: the peak RSS of the process stays within a
    bound of the 20-frame run (holding 2000 frames of 1.6k points would take ~240 MB more)."""
    peaks = {}
    for n in (20, 2000):
        out = tmp_path / f"f{n}"
        proc = subprocess.Popen(
            [sys.executable, "-m", "facecloud", "morph", *map(str, pair), "--frames", str(n),
             "--out", str(out)],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )  # fmt: skip
        _, status, usage = os.wait4(proc.pid, 0)  # this child's own peak, not other tests'
        err = proc.stderr.read().decode() if proc.stderr else ""
        assert os.waitstatus_to_exitcode(status) == 0, err
        peaks[n] = usage.ru_maxrss / 1024.0  # MB (Linux: kB)
        index = json.loads((out / "frames.json").read_text())["frames"]
        assert len(index) == n and len(list(out.glob("frame_*.ply"))) == n
        assert f"wrote {n} frames" in err
    assert peaks[2000] - peaks[20] < 25.0, peaks
    assert peaks[2000] < 400.0, peaks


def test_streamed_frames_are_the_library_frames(tmp_path, pair):
    """The CLI's frames are the bytes of pipeline.morph + write_frames, frames.json included."""
    from facecloud.config import Config
    from facecloud.io import write_frames
    from facecloud.pipeline import frame_times, morph

    res = _cli("morph", *pair, "--frames", "4", "--out", tmp_path / "cli", "--seed", "3")
    assert res.returncode == 0, res.stderr
    times = frame_times(2, 4)
    frames = morph([read(p) for p in pair], times, Config(), rng=3)
    write_frames(frames, times, tmp_path / "lib")
    for name in ["frames.json"] + [f"frame_{i:04d}.ply" for i in range(4)]:
        assert (tmp_path / "cli" / name).read_bytes() == (tmp_path / "lib" / name).read_bytes()


def test_rerun_into_a_used_folder_needs_overwrite_and_leaves_no_stale_frames(tmp_path, pair):
    out = tmp_path / "f"
    assert _cli("morph", *pair, "--frames", "6", "--out", out).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    refused = _cli("morph", *pair, "--frames", "3", "--out", out, timeout=60)
    _one_line(refused, str(out), "not empty", "--overwrite")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    again = _cli("morph", *pair, "--frames", "3", "--out", out, "--overwrite")
    assert again.returncode == 0, again.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "frame_0000.ply", "frame_0001.ply", "frame_0002.ply", "frames.json", "motion.json",
    ]  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # no temporary folder left
    # a folder with other files is never replaced, even with --overwrite
    (out / "notes.txt").write_text("mine")
    foreign = _cli("morph", *pair, "--frames", "3", "--out", out, "--overwrite", timeout=60)
    _one_line(foreign, "not a morph's output", "notes.txt")
    assert (out / "notes.txt").read_text() == "mine"


def test_failed_morph_leaves_the_old_folder(tmp_path, pair):
    """A run that fails after the frames started (here: a frame time out of range is caught
    first; a bad --render suffix too) changes nothing."""
    out = tmp_path / "f"
    assert _cli("morph", *pair, "--frames", "3", "--out", out).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    bad = _cli("morph", *pair, "--at", "0,0.5,7", "--out", out, "--overwrite", timeout=60)
    _one_line(bad, "frame times must lie in [0, 1]")
    bad = _cli(
        "morph", *pair, "--frames", "3", "--out", out, "--overwrite", "--render", tmp_path / "a.avi"
    )
    _one_line(bad, "--render must end in .gif, .mp4")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]


def test_frame_writer_removes_its_temporary_folder_on_failure(tmp_path, rng):
    from facecloud.cloud import PointCloud
    from facecloud.io.outputs import FrameWriter

    good = PointCloud(rng.random((20, 3)))
    with pytest.raises(RuntimeError, match="stop"), FrameWriter(tmp_path / "f") as w:
        w.write(good, 0.0)
        raise RuntimeError("stop")
    assert list(tmp_path.iterdir()) == []
    with FrameWriter(tmp_path / "f") as w:
        for i in range(3):
            w.write(good, i / 2)
    index = json.loads((tmp_path / "f" / "frames.json").read_text())
    assert [e["t"] for e in index["frames"]] == [0.0, 0.5, 1.0]
    np.testing.assert_allclose(read(tmp_path / "f" / "frame_0002.ply").xyz, good.xyz, rtol=1e-6)


def test_morph_render_streams_into_an_animation(tmp_path, pair):
    import imageio.v3 as iio

    res = _cli(
        "morph", *pair, "--frames", "4", "--out", tmp_path / "f", "--render", tmp_path / "a.gif"
    )
    assert res.returncode == 0, res.stderr
    assert iio.imread(tmp_path / "a.gif", index=None).shape[0] == 4
    assert "rendered" in res.stderr and str(tmp_path / "a.gif") in res.stderr
    assert not list(tmp_path.glob(".gif-frames*"))
