"""Feedback on the command line (issue #13, case 4): what match and morph wrote, how many
points and frames and how long it took; progress bars with done / total and time left on a
terminal; defaults in --help."""

from __future__ import annotations

import os
import re
import select
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import run_cli


def _on_a_terminal(*args: str | Path, timeout: float = 300) -> tuple[int, str]:
    """Run with stderr on a pseudo-terminal (as a user sees it); returns (exit code, the
    text the terminal received, without escape sequences)."""
    import pty

    master, slave = pty.openpty()
    env = {**os.environ, "COLUMNS": "120", "TERM": "xterm"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "facecloud", *map(str, args)],
        stdin=subprocess.DEVNULL,
        stdout=subprocess.DEVNULL,
        stderr=slave,
        env=env,
    )
    os.close(slave)
    chunks = []
    while True:
        ready, _, _ = select.select([master], [], [], timeout)
        if not ready:
            proc.kill()
            break
        try:
            data = os.read(master, 65536)
        except OSError:  # the child closed the terminal
            break
        if not data:
            break
        chunks.append(data)
    os.close(master)
    text = b"".join(chunks).decode("utf-8", "replace")
    return proc.wait(timeout=timeout), re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)  # no colours


def test_match_says_what_it_wrote(tmp_path, small_pair):
    res = run_cli("match", *small_pair, "--out", tmp_path / "m.npz")
    assert res.returncode == 0, res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert re.fullmatch(
        rf"wrote {re.escape(str(tmp_path / 'm.npz'))}: \d+ of \d+ source points matched "
        r"\(mean weight [01]\.\d\d\) in \d+\.\d s",
        line,
    ), line


def test_morph_says_what_it_wrote(tmp_path, small_pair):
    res = run_cli("morph", *small_pair, "--frames", "4", "--out", tmp_path / "f")
    assert res.returncode == 0, res.stderr
    line = res.stderr.strip().splitlines()[-1]
    assert re.fullmatch(
        rf"wrote 4 frames \(\d+(-\d+)? points each\) to {re.escape(str(tmp_path / 'f'))}/ in \d+\.\d s",
        line,
    ), line


def test_convert_render_and_view_say_what_they_wrote(tmp_path, small_pair):
    """The one line on stderr of the commands that write one file: the file, what is in it
    (points; image size; file size), the time."""
    cloud, png, page = tmp_path / "a.ply", tmp_path / "a.png", tmp_path / "a.html"
    expected = [
        (("convert", small_pair[0], cloud), rf"wrote {re.escape(str(cloud))}: \d+ points"),
        (
            ("render", cloud, "--out", png, "--width", "40", "--height", "30"),
            rf"wrote {re.escape(str(png))} \(40 x 30, \d+ (B|kB)\)",
        ),
        (("view", cloud, "--out", page), rf"wrote {re.escape(str(page))} \(\d+(\.\d)? (kB|MB)\)"),
    ]
    for args, message in expected:
        res = run_cli(*args)
        assert res.returncode == 0, res.stderr
        line = res.stderr.strip().splitlines()[-1]
        assert re.fullmatch(message + r" in \d+\.\d s", line), (args[0], line)


def test_morph_bar_counts_frames_with_elapsed_time(tmp_path, small_pair):
    """The frames bar on a terminal: done / total and the elapsed time. Whether a redraw
    falls between two frames with an estimate depends on the machine's speed (40 frames of
    this pair take 0.6 s), so the time left is checked on the bar itself, without timing:
    ``test_cli_promises.test_the_bar_shows_time_left_only_with_an_estimate``."""
    code, seen = _on_a_terminal("morph", *small_pair, "--frames", "40", "--out", tmp_path / "f")
    assert code == 0, seen
    assert re.search(r"frames .*\b\d+/40\b", seen), seen  # frames done / total
    assert re.search(r"\d:\d\d:\d\d", seen), seen  # elapsed
    assert "wrote 40 frames" in seen


def test_render_of_a_folder_has_a_bar(tmp_path, small_pair):
    assert run_cli("morph", *small_pair, "--frames", "5", "--out", tmp_path / "f").returncode == 0
    code, seen = _on_a_terminal(
        "render", tmp_path / "f", "--out", tmp_path / "a.gif", "--width", "48", "--height", "48"
    )
    assert code == 0, seen
    assert re.search(r"rendering .*\b\d/5\b", seen), seen
    assert (tmp_path / "a.gif").is_file()


@pytest.mark.parametrize(
    ("command", "shown"),
    [
        ("morph", ["--frames", "[morph] frames, 30", "--seed", "default: 0"]),
        ("render", ["[render] width, 512", "[render] height, 512", "[render] fps, 15"]),
        ("view", ["[render] fps, 15"]),
        ("synth", ["default: 0.15", "default: ply"]),
        ("demo", ["default: demo_out", "default: 30"]),
    ],
)
def test_help_shows_defaults(command, shown):
    res = run_cli(command, "--help")
    assert res.returncode == 0
    text = " ".join(res.stdout.split())
    for item in shown:
        assert item in text, (item, res.stdout)
