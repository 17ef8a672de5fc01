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
