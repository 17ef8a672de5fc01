"""Configuration: defaults dump and load back; bad files get clear errors."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys

import pytest

from facecloud.config import Config, dump_config, load_config
from facecloud.errors import InputError


def test_dump_and_load_round_trip(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text(dump_config())
    assert load_config(path) == Config()


def test_partial_file_overrides_only_its_keys(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[morph]\nframes = 7\nweights = 'printed'\n[render]\nazimuth = 30\n")
    config = load_config(path)
    assert config.morph.frames == 7 and config.morph.weights == "printed"
    assert config.render.azimuth == 30.0 and isinstance(config.render.azimuth, float)
    assert config.normals == Config().normals


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[morph]\nframes = 'many'\n", "[morph] frames"),
        ("[morph]\nweights = 'mean'\n", "[morph] weights"),
        ("[morph]\nfram = 3\n", "fram"),
        ("[nope]\n", "nope"),
        ("morph = 3\n", "[morph]"),
        ("[morph\n", "not valid TOML"),
    ],
)
def test_bad_files_name_file_and_field(tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError) as info:
        load_config(path)
    assert str(path) in str(info.value) and needle in str(info.value)


def test_cli_dump_config_and_version(tmp_path):
    out = tmp_path / "cfg" / "defaults.toml"
    run = subprocess.run(
        [sys.executable, "-m", "facecloud", "dump-config", "--out", str(out)],
        capture_output=True,
        text=True,
    )
    assert run.returncode == 0, run.stderr
    assert load_config(out) == Config()
    run = subprocess.run(
        [sys.executable, "-m", "facecloud", "--version"], capture_output=True, text=True
    )
    assert run.returncode == 0 and run.stdout.startswith("facecloud ")


def test_dump_puts_a_comment_above_every_key():
    lines = dump_config().splitlines()
    keys = [i for i, line in enumerate(lines) if " = " in line and not line.startswith("#")]
    n_fields = sum(
        len(dataclasses.fields(getattr(Config(), f.name))) for f in dataclasses.fields(Config)
    )
    assert len(keys) == n_fields
    for i in keys:
        assert lines[i - 1].startswith("# ") and len(lines[i - 1]) > 8, lines[i]


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ("[match]\npatch_levels_mm = []\n", "[match] patch_levels_mm must be a non-empty array"),
        ("[landmarks]\neye_hole_mm = [1, 2]\n", "[landmarks] eye_hole_mm must be 4 numbers"),
        ("[landmarks]\neye_hole_mm = [1, 2, 'x', 4]\n", "[landmarks] eye_hole_mm[2]"),
    ],
)
def test_bad_arrays_name_the_key(tmp_path, text, needle):
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=re.escape(needle)):
        load_config(path)


@pytest.mark.parametrize(
    ("text", "needle"),
    [
        ('[match]\nmethod = "deform"\n', "[match] method must be one of ['paper', 'patch']"),
        ('[registration]\nkernel = "huber"\n', "[registration] kernel must be one of"),
        ('[landmarks]\nmethod = "crease"\n', "[landmarks] method = 'crease' was removed"),
        ('[morph]\nextras = "project"\n', "[morph] extras = 'project' was removed"),
        ("[landmarks]\neye_window_mm = [1, 2, 3, 4]\n", "eye_window_mm = [1, 2, 3, 4] was removed"),
        ("[landmarks]\nmethod = 3\n", "[landmarks] method = 3 was removed"),
        ("[landmarks]\nnot_a_key = 3\n", "unknown setting(s) in [landmarks]: not_a_key"),
    ],
)
def test_removed_options_are_refused_by_name(tmp_path, text, needle):
    path = tmp_path / "old.toml"
    path.write_text(text)
    with pytest.raises(InputError, match=re.escape(needle)) as err:
        load_config(path)
    assert str(err.value).startswith(f"{path}: ") and "\n" not in str(err.value)


def test_a_dump_from_before_the_removals_still_loads(tmp_path):
    """A file ``dump-config`` wrote before options were removed (their keys at the old
    defaults, the behaviour that is left) loads as the defaults."""
    old = {
        "[landmarks]": 'method = "fissure"\neye_window_mm = [18.0, 48.0, 8.0, 60.0]\n'
        "mouth_window_mm = [-50, -18, 8, 40]",
        "[morph]": 'extras = "field"',
    }
    text = dump_config()
    for table, keys in old.items():
        text = text.replace(f"{table}\n", f"{table}\n{keys}\n", 1)
    path = tmp_path / "old.toml"
    path.write_text(text)
    assert "extras" in text and load_config(path) == Config()


def test_arrays_load_as_tuples(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text("[match]\npatch_levels_mm = [50, 20]\n")
    assert load_config(path).match.patch_levels_mm == (50.0, 20.0)
