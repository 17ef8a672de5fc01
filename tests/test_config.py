"""Configuration: defaults dump and load back; bad files get clear errors."""

from __future__ import annotations

import dataclasses
import re
import subprocess
import sys
import typing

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
        [sys.executable, "-m", "facecloud", "dump-config", "--all"], capture_output=True, text=True
    )
    assert run.returncode == 0 and run.stdout == dump_config(internals=True), run.stderr
    run = subprocess.run(
        [sys.executable, "-m", "facecloud", "--version"], capture_output=True, text=True
    )
    assert run.returncode == 0 and run.stdout.startswith("facecloud ")


def _settings() -> dict[tuple[str, str], dataclasses.Field]:
    """(table, key) -> field, for every setting."""
    return {
        (t.name, f.name): f
        for t in dataclasses.fields(Config)
        for f in dataclasses.fields(getattr(Config(), t.name))
    }


def _keys(text: str) -> dict[tuple[str, str], int]:
    """(table, key) -> line index of each ``key = value`` line of a dump."""
    table, out = None, {}
    for i, line in enumerate(text.splitlines()):
        if line.startswith("["):
            table = line.strip("[]")
        elif line and not line.startswith("#"):
            out[(table, line.split(" = ")[0])] = i
    return out


def test_dump_shows_the_user_tier_each_key_under_one_comment_line():
    settings, text = _settings(), dump_config()
    keys, lines = _keys(text), text.splitlines()
    user = {k for k, f in settings.items() if f.metadata["internal"] is None}
    assert set(keys) == user and 25 <= len(keys) <= 35, len(keys)
    for i in keys.values():
        assert lines[i - 1].startswith("# ") and len(lines[i - 1]) > 8, lines[i]
        assert not lines[i - 2].startswith("#"), lines[i]  # exactly one comment line
        assert len(lines[i - 1]) <= 120, lines[i - 1]
    assert "# ---" not in text  # no internals at their defaults


def test_dump_all_shows_every_setting_internals_under_their_method_heading():
    settings, text = _settings(), dump_config(internals=True)
    keys, lines = _keys(text), text.splitlines()
    assert set(keys) == set(settings) and len(keys) == len(settings) > 100
    for (table, key), i in keys.items():
        comment, above = lines[i - 1], lines[i - 2]
        assert comment.startswith("# ") and not comment.startswith("# ---"), key
        assert len(comment) <= 120 and (not above.startswith("#") or above.startswith("# ---"))
        group = settings[table, key].metadata["internal"]
        heading = next(line for line in reversed(lines[:i]) if line.startswith(("[", "# ---")))
        if group is None:  # user settings come first, right under the table
            assert heading == f"[{table}]", key
        else:
            assert heading.startswith(f"# --- [{table}] internals: "), key


def test_every_internal_group_has_a_heading_and_every_heading_a_group():
    from facecloud.config import _INTERNALS

    used = {(t, f.metadata["internal"]) for (t, _), f in _settings().items()}
    assert used - {(t, None) for t, _ in used} == set(_INTERNALS)


@pytest.mark.parametrize("internals", [False, True], ids=["default", "all"])
def test_both_dumps_load_back_to_the_defaults_and_to_a_changed_config(tmp_path, internals):
    path = tmp_path / "c.toml"
    path.write_text(dump_config(internals=internals))
    assert load_config(path) == Config()
    changed = Config()
    changed.match.patch_sample = 1234  # an internal: the short dump shows it too
    changed.landmarks.eye_hole_mm = (16.0, 51.0, 6.0, 63.0)
    changed.morph.frames = 7
    text = dump_config(changed, internals=internals)
    path.write_text(text)
    assert load_config(path) == changed and "patch_sample = 1234" in text
    assert ("lip_gap_mm" in text) is internals  # an internal at its default


def test_old_flat_files_with_internal_keys_still_load(tmp_path):
    """Internals are keys of their stage's table as before: a file written before the tiers,
    with every key flat in its table, loads unchanged."""
    import tomli_w

    every = dataclasses.asdict(Config())  # every key, flat, as dump-config wrote them all
    every["match"]["patch_sample"] = 1500
    every["registration"]["rigid_wide_k"] = 128
    path = tmp_path / "old.toml"
    path.write_text(tomli_w.dumps(every))
    config = load_config(path)
    assert config.match.patch_sample == 1500 and config.registration.rigid_wide_k == 128
    path.write_text("[match]\npatch_levels_mm = [50, 30]\nmethod = 'paper'\n")
    config = load_config(path)
    assert config.match.patch_levels_mm == (50.0, 30.0) and config.match.method == "paper"


def test_a_choice_setting_names_each_choice_in_its_help():
    hints = {t: typing.get_type_hints(cls) for t, cls in typing.get_type_hints(Config).items()}
    for (table, key), f in _settings().items():
        if typing.get_origin(hints[table][key]) is typing.Literal:
            for choice in typing.get_args(hints[table][key]):
                assert f"'{choice}'" in f.metadata["doc"], (table, key, choice)


def test_help_lines_are_one_line():
    from facecloud.config import setting

    with pytest.raises(ValueError, match="one line"):
        setting(1, "two\nlines")
    for key, f in _settings().items():
        assert f.metadata["doc"] and "\n" not in f.metadata["doc"], key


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
