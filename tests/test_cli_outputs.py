"""Outputs on the command line (issue #13, cases 1-2): every output problem is one line and
exit code 2 before any work; morph frames stream to disk into a folder that is swapped in,
so memory does not grow with the frame count and no run leaves stale or half-written files."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from conftest import one_error_line, run_cli
from facecloud.io import read

ROOT_USER = hasattr(os, "geteuid") and os.geteuid() == 0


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
def test_unwritable_output_folder_fails_before_work(tmp_path, small_pair, readonly, command):
    a, b = small_pair
    args = [w.format(a=a, b=b, ro=readonly, tmp=tmp_path) for w in command]
    res = run_cli(*args, timeout=60)
    one_error_line(res, str(readonly), "cannot write")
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
def test_output_path_of_the_wrong_kind_is_one_line(tmp_path, small_pair, command, fragments):
    a, b = small_pair
    folder = tmp_path / "somedir"
    folder.mkdir()
    args = [w.format(a=a, b=b, dir=folder, tmp=tmp_path) for w in command]
    res = run_cli(*args, timeout=60)
    if not fragments:
        assert res.returncode == 2 and "Traceback" not in res.stderr
        return
    one_error_line(res, *fragments)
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
def test_render_sizes_and_rates_are_checked_before_allocating(
    tmp_path, small_pair, options, fragments
):
    out = tmp_path / "x.gif"
    res = run_cli("render", small_pair[0], "--out", out, *options, timeout=60)
    one_error_line(res, *fragments)
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_config_render_size_is_named_as_written(tmp_path, small_pair):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[render]\nwidth = 0\n")
    res = run_cli("render", small_pair[0], "--out", tmp_path / "x.png", "-c", cfg, timeout=60)
    one_error_line(res, "[render] width must be a positive whole number of pixels")


def test_view_and_render_refuse_fps_0_alike(tmp_path, small_pair):
    view = run_cli("view", small_pair[0], "--out", tmp_path / "v.html", "--fps", "0", timeout=60)
    render = run_cli(
        "render", small_pair[0], small_pair[1], "--out", tmp_path / "a.gif", "--fps", "0"
    )
    assert (
        one_error_line(view, "--fps").split("--fps")[1]
        == one_error_line(render, "--fps").split("--fps")[1]
    )
    assert list(tmp_path.iterdir()) == []


def test_missing_parent_folders_are_created_by_every_command(tmp_path, small_pair):
    """One rule: a missing parent folder is created when the output is written."""
    a, b = small_pair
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
        res = run_cli(*[str(w).format(out=tmp_path / out) for w in args], timeout=120)
        assert res.returncode == 0, res.stderr
        assert (tmp_path / out).exists()


_PEAK = """
import atexit, sys
def _peak():
    with open("/proc/self/status") as f:
        sys.stderr.write(next(line for line in f if line.startswith("VmHWM")))
atexit.register(_peak)
from facecloud.cli import main
sys.argv = ["facecloud", *sys.argv[1:]]
main()
"""


@pytest.mark.skipif(not os.path.exists("/proc/self/status"), reason="needs Linux /proc")
def test_morph_streams_frames_memory_does_not_grow_with_frames(tmp_path, small_pair):
    """``morph --frames 2000`` of a small pair: the peak RSS of the morph process stays within
    a bound of the 20-frame run (holding 2000 frames of 1.6k points would take ~240 MB more).
    The peak is the process's own (``VmHWM`` of its memory after exec, printed as it exits):
    ``ru_maxrss`` of a child would include the RSS it had as a fork of this test process."""
    peaks = {}
    for n in (20, 2000):
        out = tmp_path / f"f{n}"
        res = subprocess.run(
            [sys.executable, "-c", _PEAK, "morph", *map(str, small_pair), "--frames", str(n),
             "--out", str(out)],
            capture_output=True, text=True, timeout=300,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        line = [ln for ln in res.stderr.splitlines() if ln.startswith("VmHWM")][-1]
        peaks[n] = int(line.split()[1]) / 1024.0  # MB (kB in /proc)
        index = json.loads((out / "frames.json").read_text())["frames"]
        assert len(index) == n and len(list(out.glob("frame_*.ply"))) == n
        assert f"wrote {n} frames" in res.stderr
    assert peaks[2000] - peaks[20] < 25.0, peaks
    assert peaks[2000] < 400.0, peaks


def test_streamed_frames_are_the_library_frames(tmp_path, small_pair):
    """The CLI's frames are the bytes of pipeline.animate + write_frames (the frame files of
    the animation), frames.json included; with --all-points, of pipeline.morph's frames."""
    from facecloud.config import Config
    from facecloud.io import write_frames
    from facecloud.pipeline import animate, frame_times, morph

    res = run_cli("morph", *small_pair, "--frames", "4", "--out", tmp_path / "cli", "--seed", "3")
    assert res.returncode == 0, res.stderr
    res = run_cli(
        "morph", *small_pair, "--frames", "4", "--out", tmp_path / "all", "--seed", "3",
        "--all-points",
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    times = frame_times(2, 4)
    clouds = [read(p) for p in small_pair]
    animation = animate(clouds, Config(), 3)
    frames = [animation.frame(float(t)) for t in times]
    write_frames(frames, times, tmp_path / "lib", motion=animation)
    write_frames(morph(clouds, times, Config(), rng=3), times, tmp_path / "lib_all")
    for name in ["frames.json"] + [f"frame_{i:04d}.ply" for i in range(4)]:
        assert (tmp_path / "cli" / name).read_bytes() == (tmp_path / "lib" / name).read_bytes()
        assert (tmp_path / "all" / name).read_bytes() == (tmp_path / "lib_all" / name).read_bytes()
    assert (tmp_path / "cli" / "segments.npz").is_file()
    assert not (tmp_path / "all" / "segments.npz").exists()


def test_rerun_into_a_used_folder_needs_overwrite_and_leaves_no_stale_frames(tmp_path, small_pair):
    out = tmp_path / "f"
    assert run_cli("morph", *small_pair, "--frames", "6", "--out", out).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    refused = run_cli("morph", *small_pair, "--frames", "3", "--out", out, timeout=60)
    one_error_line(refused, str(out), "not empty", "--overwrite")
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    again = run_cli("morph", *small_pair, "--frames", "3", "--out", out, "--overwrite")
    assert again.returncode == 0, again.stderr
    assert sorted(p.name for p in out.iterdir()) == [
        "frame_0000.ply", "frame_0001.ply", "frame_0002.ply", "frames.json", "motion.json",
        "opacity.npz", "segments.npz",
    ]  # fmt: skip
    assert sorted(p.name for p in tmp_path.iterdir()) == ["f"]  # no temporary folder left
    # a folder with other files is never replaced, even with --overwrite
    (out / "notes.txt").write_text("mine")
    foreign = run_cli(
        "morph", *small_pair, "--frames", "3", "--out", out, "--overwrite", timeout=60
    )
    one_error_line(foreign, "not a morph's output", "notes.txt")
    assert (out / "notes.txt").read_text() == "mine"


def test_failed_morph_leaves_the_old_folder(tmp_path, small_pair):
    """A run that fails after the frames started (here: a frame time out of range is caught
    first; a bad --render suffix too) changes nothing."""
    out = tmp_path / "f"
    assert run_cli("morph", *small_pair, "--frames", "3", "--out", out).returncode == 0
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    bad = run_cli("morph", *small_pair, "--at", "0,0.5,7", "--out", out, "--overwrite", timeout=60)
    one_error_line(bad, "frame times must lie in [0, 1]")
    bad = run_cli(
        "morph",
        *small_pair,
        "--frames",
        "3",
        "--out",
        out,
        "--overwrite",
        "--render",
        tmp_path / "a.avi",
    )
    one_error_line(bad, "--render must end in .gif, .mp4")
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


def test_morph_render_streams_into_an_animation(tmp_path, small_pair):
    import imageio.v3 as iio

    res = run_cli(
        "morph",
        *small_pair,
        "--frames",
        "4",
        "--out",
        tmp_path / "f",
        "--render",
        tmp_path / "a.gif",
    )
    assert res.returncode == 0, res.stderr
    assert iio.imread(tmp_path / "a.gif", index=None).shape[0] == 4
    assert "rendered" in res.stderr and str(tmp_path / "a.gif") in res.stderr
    assert not list(tmp_path.glob(".gif-frames*"))
