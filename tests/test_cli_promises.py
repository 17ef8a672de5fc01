"""Promises of the command line that broke when tried as a new user would (issue #25): outputs
that cannot destroy each other, cleanup after SIGTERM, settings checked when they load, a disk
estimate before the frames, repeated renders, scans in metres, checked intrinsics, batch's
Ctrl-C, progress on long commands, messages that name the file, an example in every --help."""

from __future__ import annotations

import pytest

from conftest import one_error_line, run_cli


def _commands() -> list[str]:
    from facecloud.cli import app

    return sorted(app.commands)


@pytest.mark.parametrize("command", _commands())
def test_every_command_help_has_an_example(command):
    """Every registered command (a new one too) shows an example in its --help."""
    res = run_cli(command, "--help")
    assert res.returncode == 0, res.stderr
    assert "Example" in res.stdout, res.stdout
    assert f"facecloud {command}" in res.stdout, res.stdout


# -- 1, 5: renders inside --out, repeated --render ------------------------------------------


def _gif_frames(path) -> int:
    import imageio.v3 as iio

    return len(iio.imread(path, index=None))


def _small_render(folder):
    path = folder / "small.toml"
    path.write_text("[render]\nwidth = 48\nheight = 48\n")
    return path


def test_morph_render_inside_out_survives_the_swap(tmp_path, small_pair):
    out = tmp_path / "o"
    for extra in ([], ["--overwrite"]):  # the second run replaces the first's folder, gif too
        res = run_cli(
            "morph", *small_pair, "--frames", "3", "--out", out, "--render", out / "anim.gif",
            "-c", _small_render(tmp_path), *extra,
        )  # fmt: skip
        assert res.returncode == 0, res.stderr
        assert _gif_frames(out / "anim.gif") == 3
        # no temporary folder left beside it
        assert sorted(p.name for p in tmp_path.iterdir()) == ["o", "small.toml"]


def test_morph_render_deeper_inside_out_is_refused_before_work(tmp_path, small_pair):
    out = tmp_path / "o"
    res = run_cli(
        "morph", *small_pair, "--frames", "3", "--out", out, "--render", out / "sub" / "a.gif"
    )
    one_error_line(res, "--render", "directly")
    assert not out.exists()


def test_morph_writes_every_repeated_render(tmp_path, small_pair):
    pytest.importorskip("imageio_ffmpeg")
    a, b = tmp_path / "x.mp4", tmp_path / "x.gif"
    res = run_cli(
        "morph", *small_pair, "--frames", "4", "--out", tmp_path / "f",
        "--render", a, "--render", b, "-c", _small_render(tmp_path),
    )  # fmt: skip
    assert res.returncode == 0, res.stderr
    assert a.stat().st_size > 0 and _gif_frames(b) == 4
    assert str(a) in res.stderr and str(b) in res.stderr


def test_morph_refuses_the_same_render_twice(tmp_path, small_pair):
    res = run_cli(
        "morph", *small_pair, "--frames", "3", "--out", tmp_path / "f",
        "--render", tmp_path / "x.gif", "--render", tmp_path / "." / "x.gif",
    )  # fmt: skip
    one_error_line(res, "--render given twice")
    assert not (tmp_path / "f").exists()


# -- 2: SIGTERM cleans up; a killed run's temporary folder goes on the next run ---------------


def _terminal_ctrl_c() -> None:
    """Popen's preexec_fn: SIGINT as a terminal's process has it. A run started in the
    background by a non-interactive shell (``nohup ... &``) ignores SIGINT, and Python keeps
    an ignored SIGINT ignored in its children."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _parts(folder):
    return sorted(p.name for p in folder.iterdir() if p.name.endswith(".part"))


@pytest.mark.parametrize(
    ("signame", "said"), [("SIGTERM", "terminated"), ("SIGINT", "interrupted")]
)
def test_morph_stopped_by_a_signal_removes_its_temporary_folder(
    tmp_path, small_pair, signame, said
):
    """SIGTERM (timeout, kill) and Ctrl-C alike: exit 128 + signal, one line, nothing left."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "o"
    proc = subprocess.Popen(
        [sys.executable, "-m", "facecloud", "morph", *map(str, small_pair), "--frames", "2000",
         "--out", str(out)],
        stderr=subprocess.PIPE, text=True, preexec_fn=_terminal_ctrl_c,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not any(tmp_path.glob(".o.*.part/frame_0000.ply")) and proc.poll() is None:
        assert time.monotonic() < deadline, "no frame written in 120 s"
        time.sleep(0.005)
    signum = getattr(signal, signame)
    proc.send_signal(signum)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + signum, err
    assert err.strip().splitlines() == [f"facecloud: {said}"], err
    assert list(tmp_path.iterdir()) == []  # neither the frames nor their temporary folder


def _dead_pid() -> int:
    import subprocess
    import sys

    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_stale_temporary_folders_of_dead_runs_are_removed(tmp_path, small_pair):
    import json
    import os
    import socket

    from facecloud.io.outputs import OWNER

    def part(name, owner):
        folder = tmp_path / name
        folder.mkdir()
        (folder / "frame_0000.ply").write_bytes(b"x")
        if owner is not None:
            (folder / OWNER).write_text(json.dumps(owner))
        return folder

    host = socket.gethostname()
    part(".o.dead1234.part", {"pid": _dead_pid(), "host": host})  # killed: goes
    part(".o.live1234.part", {"pid": os.getpid(), "host": host})  # a run still going: kept
    part(".o.away1234.part", {"pid": _dead_pid(), "host": host + "-other"})  # other host: kept
    part(".o.bare1234.part", None)  # no owner record, not certainly ours: kept
    part(".other.dead5678.part", {"pid": _dead_pid(), "host": host})  # another output's: kept
    res = run_cli("morph", *small_pair, "--frames", "3", "--out", tmp_path / "o")
    assert res.returncode == 0, res.stderr
    assert _parts(tmp_path) == [
        ".o.away1234.part", ".o.bare1234.part", ".o.live1234.part", ".other.dead5678.part"
    ]  # fmt: skip
    assert OWNER not in os.listdir(tmp_path / "o")  # the record is not published


# -- 3: every setting's range checked when the config loads ---------------------------------

IMPOSSIBLE = [  # the list, each ran and exited 0 before
    ("render", "radius_scale", "-1", "> 0"),
    ("preprocess", "crop_radius", "-50", ">= 0"),
    ("preprocess", "spacing", "-1", ">= 0"),
    ("preprocess", "cluster_link_spacings", "-3", ">= 0"),
    ("preprocess", "outlier_std", "-1", ">= 0"),
    ("normals", "k", "0", ">= 3"),
    ("morph", "h", "-1", ">= 0"),
    ("morph", "blank_spacings", "-1", ">= 0"),
    ("morph", "fade_spacings", "-2", ">= 0"),
    ("match", "anchor_min_radius_mm", "-40", ">= 0"),
    ("registration", "min_fitness", "2.0", "in [0, 1]"),
    ("morph", "fade_time", "0", "in (0, 1]"),
    ("morph", "dissolve_time", "1.5", "in (0, 1)"),
    ("preprocess", "outlier_std", "nan", ">= 0"),
]


@pytest.mark.parametrize(("table", "key", "value", "allowed"), IMPOSSIBLE)
def test_impossible_settings_are_refused_when_the_config_loads(
    tmp_path, small_pair, table, key, value, allowed
):
    cfg = tmp_path / "c.toml"
    cfg.write_text(f"[{table}]\n{key} = {value}\n")
    out = tmp_path / "f"
    res = run_cli("morph", *small_pair, "--frames", "3", "--out", out, "-c", cfg)
    line = one_error_line(res, str(cfg), f"[{table}] {key} must be {allowed}, got")
    assert not out.exists(), line


def test_a_condition_between_two_settings_is_checked_at_load(tmp_path):
    from facecloud.config import load_config
    from facecloud.errors import InputError

    cfg = tmp_path / "c.toml"
    cfg.write_text("[morph]\nswap_overlap = 0.45\ndissolve_time = 0.2\n")
    with pytest.raises(InputError, match=r"\[morph\] needs 2 swap_overlap \+ dissolve_time < 1"):
        load_config(cfg)


def test_every_default_lies_in_its_declared_range_and_the_bounds_load():
    """The declarations are consistent: each default is allowed, a closed bound loads, and an
    open bound or the value just beyond a closed one is refused."""
    import dataclasses
    import math

    from facecloud.config import Config, _interval, config_from_dict
    from facecloud.errors import InputError

    checked = 0
    for section in dataclasses.fields(Config):
        table = getattr(Config(), section.name)
        for f in dataclasses.fields(table):
            spec = f.metadata.get("allowed")
            if spec is None:
                continue
            default = getattr(table, f.name)
            config_from_dict({section.name: {f.name: default}})
            number = type(default[0] if isinstance(default, tuple) else default)
            step = 1 if number is int else 1e-9
            tup = isinstance(default, tuple)

            def load(v, name=f.name, tup=tup, n=number, s=section.name):
                return config_from_dict({s: {name: (n(v),) if tup else n(v)}})

            lo, hi, lo_in, hi_in = _interval(spec)
            for bound, included, away in ((lo, lo_in, -step), (hi, hi_in, step)):
                if math.isinf(bound):
                    continue
                if included:
                    load(bound)
                refused = bound + away if included else bound
                with pytest.raises(InputError, match=rf"\[{section.name}\] {f.name}"):
                    load(refused)
                checked += 1
    assert checked > 80, checked


# -- 4: a disk estimate before the frames ----------------------------------------------------


def test_morph_refuses_frames_that_do_not_fit_on_the_disk(tmp_path, small_pair):
    """10^7 frames of ~3.7k points need ~1 TB: refused before the first frame file."""
    import shutil

    out = tmp_path / "o"
    free = shutil.disk_usage(tmp_path).free
    if free > 5e11:
        pytest.skip("this disk holds ~1 TB of frames: the refusal cannot be shown here")
    res = run_cli("morph", *small_pair, "--frames", str(10**7), "--out", out)
    line = one_error_line(res, str(out), f"the {10**7} frames need about", "GB free")
    assert list(tmp_path.iterdir()) == [], line


def test_the_disk_estimate_is_the_size_of_the_frames(tmp_path, small_pair, monkeypatch):
    """For a 3-keyframe morph (two segments of different sizes) the estimate of --all-points
    files is exact: the bytes the command's frame files take fit, one byte less does not.
    For the default files (the points each frame shows) it is an upper bound."""
    import shutil

    from facecloud.cli.motion import _check_disk_space
    from facecloud.errors import OutputError
    from facecloud.io import read
    from facecloud.pipeline import animate, frame_times

    a, b = read(small_pair[0]), read(small_pair[1])
    animation = animate([a, b, a], rng=0)
    times = frame_times(3, 7)
    written = {}
    for name, extra in (("all", ["--all-points"]), ("shown", [])):
        res = run_cli("morph", small_pair[0], small_pair[1], small_pair[0], "--frames", "7",
                      "--out", tmp_path / name, *extra)  # fmt: skip
        assert res.returncode == 0, res.stderr
        written[name] = sum(p.stat().st_size for p in (tmp_path / name).glob("frame_*.ply"))
    scratch = tmp_path / "s"
    scratch.mkdir()
    usage = shutil.disk_usage
    free = {"bytes": 0}
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(p)._replace(free=free["bytes"]))
    free["bytes"] = written["all"]
    _check_disk_space(animation, times, scratch, tmp_path / "o2", all_points=True)
    free["bytes"] = written["all"] - 1
    with pytest.raises(OutputError, match="frames need about"):
        _check_disk_space(animation, times, scratch, tmp_path / "o2", all_points=True)
    free["bytes"] = written["shown"] - 1  # the default files' estimate is at least their size
    with pytest.raises(OutputError, match="frames need about"):
        _check_disk_space(animation, times, scratch, tmp_path / "o2")
    free["bytes"] = int(1.05 * written["all"])  # and at most every point with an alpha byte
    _check_disk_space(animation, times, scratch, tmp_path / "o2")
    assert list(scratch.iterdir()) == []  # the probe is gone


# -- 11: messages that name the file and the problem ----------------------------------------


def test_a_keyframe_with_too_few_points_is_named(tmp_path, small_pair):
    from facecloud.cloud import PointCloud
    from facecloud.io import read, write

    nine = tmp_path / "nine.ply"
    write(PointCloud(read(small_pair[0]).xyz[:9]), nine)
    res = run_cli("morph", small_pair[0], nine, "--frames", "3", "--out", tmp_path / "o")
    one_error_line(res, f"{nine}: a keyframe needs at least 10 points, got 9")
    res = run_cli("match", nine, small_pair[1], "--out", tmp_path / "m.npz")
    one_error_line(res, f"{nine}: a keyframe needs at least 10 points, got 9")


def test_a_shape_that_cannot_be_aligned_names_both_files(tmp_path):
    import numpy as np

    from facecloud.cloud import PointCloud
    from facecloud.io import write

    grid = np.stack(np.meshgrid(np.arange(60.0), np.arange(60.0)), -1).reshape(-1, 2)
    a, b = tmp_path / "p1.ply", tmp_path / "p2.ply"
    write(PointCloud(np.c_[grid, np.zeros(len(grid))]), a)
    write(PointCloud(np.c_[grid + 0.3, np.zeros(len(grid))]), b)
    for args in (["align"], ["match", "--out", tmp_path / "m.npz"],
                 ["morph", "--frames", "3", "--out", tmp_path / "o"]):  # fmt: skip
        res = run_cli(args[0], a, b, *args[1:])
        one_error_line(res, f"{a} and {b}: source shape cannot be aligned uniquely")


def test_a_full_disk_names_the_file(tmp_path, monkeypatch, small_pair):
    import errno

    import facecloud._atomic
    from facecloud.io import read, write

    def full(_fd):
        raise OSError(errno.ENOSPC, "No space left on device")

    cloud = read(small_pair[0])
    monkeypatch.setattr(facecloud._atomic.os, "fsync", full)
    with pytest.raises(OSError) as info:
        write(cloud, tmp_path / "x.ply")
    assert info.value.filename == str(tmp_path / "x.ply")
    assert list(tmp_path.iterdir()) == []


def test_symbolic_link_loops_are_named_as_loops_before_any_work(tmp_path, small_pair):
    (tmp_path / "l1.ply").symlink_to(tmp_path / "l2.ply")
    (tmp_path / "l2.ply").symlink_to(tmp_path / "l1.ply")
    (tmp_path / "d1").symlink_to(tmp_path / "d2")
    (tmp_path / "d2").symlink_to(tmp_path / "d1")
    (tmp_path / "gone.ply").symlink_to(tmp_path / "missing.ply")
    one_error_line(run_cli("info", tmp_path / "l1.ply"), "l1.ply: is a symbolic link loop")
    one_error_line(run_cli("info", tmp_path / "gone.ply"), "symbolic link to a missing")
    for args, fragment in [
        (["morph", *small_pair, "--frames", "3", "--out", tmp_path / "d1" / "o"], "d1 is a symbolic link loop"),
        (["morph", *small_pair, "--frames", "3", "--out", tmp_path / "d1"], "d1: is a symbolic link loop"),
        (["convert", small_pair[0], tmp_path / "l1.ply"], "l1.ply: is a symbolic link loop"),
        (["render", small_pair[0], "--out", tmp_path / "d1" / "x.png"], "d1 is a symbolic link loop"),
    ]:  # fmt: skip
        res = run_cli(*args)
        one_error_line(res, fragment)
        assert "wrote" not in res.stderr


def test_a_ply_without_vertices_is_one_line(tmp_path):
    path = tmp_path / "zero.ply"
    path.write_text(
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
        "property float z\nend_header\n"
    )
    comments = tmp_path / "c.xyz"
    comments.write_text("# x y z\n\n")
    one_error_line(run_cli("info", path), "zero.ply: contains no points")
    one_error_line(run_cli("info", comments), "c.xyz: contains no points")


def test_an_unknown_table_is_named_as_a_table(tmp_path, small_pair):
    cfg = tmp_path / "c.toml"
    cfg.write_text("[mroph]\nh = 1\n")
    res = run_cli("morph", *small_pair, "--frames", "3", "--out", tmp_path / "o", "-c", cfg)
    one_error_line(res, "unknown table(s) [mroph] (did you mean [morph]?)", "[render]")


def test_manifest_problems_come_one_a_line(tmp_path, small_pair):
    manifest = tmp_path / "m.toml"
    manifest.write_text(
        f'[[job]]\nname = "../x"\nkeyframes = ["{small_pair[0]}", "{small_pair[1]}"]\n'
        f'[[job]]\nname = "y"\nkeyframes = ["{small_pair[0]}", "nope.ply"]\n'
    )
    res = run_cli("batch", manifest, "--out", tmp_path / "out")
    assert res.returncode == 2, res.stderr
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 3, res.stderr
    assert all(line.startswith("facecloud: error: ") for line in lines)
    assert "2 problems in the manifest" in lines[0]
    assert "job '../x'" in lines[1] and "job 'y'" in lines[2] and "nope.ply" in lines[2]


# -- 8: batch's Ctrl-C, and no Dask noise -----------------------------------------------------


def _batch(tmp_path, small_pair, jobs: int):
    manifest = tmp_path / "m.toml"
    manifest.write_text(
        "[defaults]\nframes = 20\n"
        + "".join(
            f'[[job]]\nname = "j{i}"\nkeyframes = ["{small_pair[0]}", "{small_pair[1]}"]\n'
            for i in range(jobs)
        )
    )
    return manifest


def _no_noise(err: str) -> None:
    for word in ("Traceback", "distributed", "Error", "Aborted", "Exception"):
        assert word not in err, err


def test_batch_ctrl_c_exits_130_with_one_line_and_cleans_up(tmp_path, small_pair):
    """A Ctrl-C on the terminal (SIGINT to the whole process group, workers included)."""
    pytest.importorskip("distributed")
    import os
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "facecloud", "batch", str(_batch(tmp_path, small_pair, 8)),
         "--out", str(out), "--workers", "2"],
        stderr=subprocess.PIPE, text=True, start_new_session=True, preexec_fn=_terminal_ctrl_c,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(out.glob(".tmp-*")) and proc.poll() is None:
        assert time.monotonic() < deadline, "no job started in 120 s"
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGINT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130, err
    assert err.strip().splitlines()[-1] == "facecloud: interrupted", err
    _no_noise(err)
    assert not list(out.glob(".tmp-*")) and not list(out.glob(".old-*"))
    report = (out / "report.json").read_text()
    assert '"not run"' in report


def test_a_successful_batch_prints_no_dask_noise(tmp_path, small_pair):
    pytest.importorskip("distributed")
    res = run_cli("batch", _batch(tmp_path, small_pair, 2), "--out", tmp_path / "out",
                  "--workers", "2")  # fmt: skip
    assert res.returncode == 0, res.stderr
    _no_noise(res.stderr)
    assert res.stderr.strip().splitlines()[-1].startswith("batch: 2 ok")


def test_a_batch_whose_worker_died_prints_no_dask_noise(tmp_path, small_pair):
    """A worker killed mid-run: its job runs again elsewhere and the run succeeds; Dask's
    own log lines (the scheduler's lost tasks, the nanny's restart, a closed comm) are not
    facecloud's output."""
    pytest.importorskip("distributed")
    psutil = pytest.importorskip("psutil")
    import subprocess
    import sys
    import time

    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "facecloud", "batch", str(_batch(tmp_path, small_pair, 8)),
         "--out", str(out), "--workers", "2"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    deadline = time.monotonic() + 120
    while not list(out.glob("j*/job.json")) and proc.poll() is None:
        assert time.monotonic() < deadline, "no job finished in 120 s"
        time.sleep(0.05)
    workers = [c for c in psutil.Process(proc.pid).children(recursive=True)
               if "spawn_main" in " ".join(c.cmdline())]  # fmt: skip
    assert workers, "no worker process found"
    workers[0].kill()
    _, err = proc.communicate(timeout=300)
    assert proc.returncode == 0, err
    _no_noise(err)
    last = err.strip().splitlines()[-1]  # the killed job: ok, or up to date if it had written
    assert last.startswith("batch: ") and " 0 failed" in last, err
    assert sum(line.startswith("[") for line in err.splitlines()) == 8, err


# -- 9: a progress bar with a true estimate, on every long command ----------------------------


def _bar_text(total, completed) -> str:
    import io

    from rich.console import Console

    from facecloud._progress import progress_bar

    file = io.StringIO()
    bar = progress_bar(console=Console(file=file, width=120))
    task = bar.add_task("aligning + matching", total=total)
    bar.update(task, completed=completed)
    Console(file=file, width=120).print(bar.make_tasks_table(bar.tasks))
    return file.getvalue()


def test_the_bar_shows_time_left_only_with_an_estimate():
    assert "left" not in _bar_text(None, 0)  # no total: "0/?" and the elapsed time, no "left"
    assert "left" not in _bar_text(3, 0)  # nothing done yet: no estimate
    assert "left" not in _bar_text(3, 3)  # done
    text = _bar_text(3, 1)
    assert "1/3" in text and "left" in text


def test_preprocess_shows_a_bar_on_a_terminal_like_the_other_commands(tmp_path, small_pair):
    """stderr a terminal: the bar is drawn there (stdout, the JSON, stays clean); not with
    --no-progress; never when stderr is a file."""
    import json
    import os
    import pty
    import subprocess
    import sys

    def run(*extra):
        main, child = pty.openpty()
        proc = subprocess.run(
            [sys.executable, "-m", "facecloud", "preprocess", str(small_pair[0]),
             str(tmp_path / "c.ply"), *extra],
            stdout=subprocess.PIPE, stderr=child, timeout=120,
        )  # fmt: skip
        os.close(child)
        chunks = []
        while True:
            try:
                chunk = os.read(main, 65536)
            except OSError:  # the terminal's other end is closed: all read
                break
            if not chunk:
                break
            chunks.append(chunk)
        os.close(main)
        assert proc.returncode == 0
        json.loads(proc.stdout)  # stdout holds only the JSON
        return b"".join(chunks).decode(errors="replace")

    drawn = run()
    assert "preprocess" in drawn and "/4" in drawn, drawn  # its 4 steps, done / total
    assert run("--no-progress") == ""
    res = run_cli("preprocess", small_pair[0], tmp_path / "d.ply")
    assert res.returncode == 0 and res.stderr == "", res.stderr


# -- 6: a scan in metres is refused, with the fix ---------------------------------------------


def test_a_scan_in_metres_is_refused_and_convert_scale_fixes_it(tmp_path, small_pair):
    """The issue's case: a mm scan divided by 1000 was morphed with the mm settings (frames
    off by a median 0.9 mm). Now: one line naming the file, exit 2, nothing written; the
    fix it names (convert --scale 1000) gives back the mm run's frames."""
    import numpy as np

    from facecloud.io import read, write

    metres = []
    for p in small_pair:
        m = tmp_path / f"{p.stem}_m.ply"
        write(read(p).scaled(0.001), m)
        metres.append(m)
    for args in (["morph", *metres, "--frames", "3", "--out", tmp_path / "o"],
                 ["match", *metres, "--out", tmp_path / "m.npz"]):  # fmt: skip
        res = run_cli(*args)
        one_error_line(res, f"{metres[0]}: looks like metres", "convert --scale 1000")
    assert not (tmp_path / "o").exists() and not (tmp_path / "m.npz").exists()

    back = []
    for m in metres:
        mm = tmp_path / f"{m.stem}m.ply"
        assert run_cli("convert", m, mm, "--scale", "1000").returncode == 0
        back.append(mm)
    # every point (--all-points): the default files' choice of one scan per place may flip
    # where the two scans are a rounding apart
    for folder, pair in (("b", back), ("a", small_pair)):
        res = run_cli("morph", *pair, "--frames", "3", "--out", tmp_path / folder, "--all-points")
        assert res.returncode == 0, res.stderr
    for i in range(3):
        a = read(tmp_path / "a" / f"frame_{i:04d}.ply").xyz
        b = read(tmp_path / "b" / f"frame_{i:04d}.ply").xyz
        assert a.shape == b.shape
        assert np.median(np.linalg.norm(a - b, axis=1)) < 1e-3  # mm: the same frames


@pytest.mark.parametrize(
    ("scale", "unit", "fix"),
    [
        (0.1, "centimetres or inches", "convert --scale 10 IN OUT"),
        (1 / 25.4, "centimetres or inches", "inches: 25.4"),
        (1000.0, "micrometres", "convert --scale 0.001 IN OUT"),
    ],
    ids=["cm", "inches", "micrometres"],
)
def test_a_scan_in_another_unit_is_refused_with_its_factor(tmp_path, small_pair, scale, unit, fix):
    """A face in cm (ICT-FaceKit's unit) was morphed with the mm settings without a word
    (the Spacetime pairs' correspondences 1.3-1.6x as far off at 1/10 scale); one in
    micrometres (the Basel Face Model's) alike. Now refused as metres are, the factor named."""
    from facecloud.io import read, write

    other = []
    for p in small_pair:
        o = tmp_path / f"{p.stem}_{scale:g}.ply"
        write(read(p).scaled(scale), o)
        other.append(o)
    res = run_cli("morph", *other, "--frames", "3", "--out", tmp_path / "o")
    one_error_line(res, f"{other[0]}: looks like {unit}, not millimetres", fix)
    assert not (tmp_path / "o").exists()
    # the rig names the file too (it said "keyframe 1"), here an expression in another unit
    res = run_cli("rig", small_pair[0], other[1], "--out", tmp_path / "r.rig.npz")
    one_error_line(res, f"{other[1]}: looks like {unit}", fix)
    assert not (tmp_path / "r.rig.npz").exists()


def test_the_unit_check_passes_a_small_face_crop_in_mm():
    """The smallest the check lets through is a crop of a face in mm (a mouth, ~60 mm)."""
    import numpy as np

    from facecloud.checks import MIN_FACE_MM, check_millimetres
    from facecloud.cloud import PointCloud
    from facecloud.errors import InputError

    rng = np.random.default_rng(0)
    crop = PointCloud(rng.uniform(0.0, 1.0, (500, 3)) * [50.0, 30.0, 10.0])  # 2-98 %: ~55 mm
    check_millimetres(crop)
    with pytest.raises(InputError, match="centimetres"):
        check_millimetres(crop.scaled(0.8 * MIN_FACE_MM / 55.0))


def test_convert_scale_must_be_positive(tmp_path, small_pair):
    res = run_cli("convert", small_pair[0], tmp_path / "x.ply", "--scale", "-2")
    one_error_line(res, "--scale must be a positive number")
    assert not (tmp_path / "x.ply").exists()


def test_info_warns_of_a_scan_in_another_unit(tmp_path, small_pair):
    """`info` says what `morph` will refuse (exit 0, the JSON as ever, one warning line)."""
    import json

    from facecloud.io import read, write

    cm = tmp_path / "a_cm.ply"
    write(read(small_pair[0]).scaled(0.1), cm)
    res = run_cli("info", cm, small_pair[1])
    assert res.returncode == 0, res.stderr
    assert [d["file"] for d in json.loads(res.stdout)] == [str(cm), str(small_pair[1])]
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(
        f"facecloud: warning: {cm}: looks like centimetres"
    )
    assert "convert --scale 10" in lines[0]
