"""Promises of the command line that broke when tried as a new user would (issue #25): outputs
that cannot destroy each other, cleanup after SIGTERM, settings checked when they load, a disk
estimate before the frames, repeated renders, scans in metres, checked intrinsics, batch's
Ctrl-C, progress on long commands, messages that name the file, an example in every --help."""

from __future__ import annotations

import pytest

from conftest import run_cli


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
