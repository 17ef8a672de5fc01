"""Inputs that used to give silent wrong results (issue #13, case 3): depth units, failed
alignments, frame paths leaving their folder, NaN coordinates; each is one line on stderr."""

from __future__ import annotations

import json
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from conftest import one_error_line, run_cli
from facecloud.errors import FaceCloudError, FormatError, InputError
from facecloud.io import read, write


def _scan(tmp: Path, name: str, depth: np.ndarray, **intrinsics) -> Path:
    """``<name>_depth.<ext>`` + ``<name>_intrinsics.json`` (a 5 x 4 pinhole unless given)."""
    ext = ".png" if depth.dtype.kind in "iu" else ".tif"
    path = tmp / f"{name}_depth{ext}"
    iio.imwrite(path, depth)
    spec = {"fx": 5, "fy": 5, "cx": 2, "cy": 1.5, **intrinsics}
    (tmp / f"{name}_intrinsics.json").write_text(json.dumps(spec))
    return path


# -- depth images -----------------------------------------------------------------------


def test_8_bit_depth_png_is_refused(tmp_path):
    path = _scan(tmp_path, "e", np.full((4, 5), 120, np.uint8))
    with pytest.raises(FormatError, match="8-bit"):
        read(path)
    one_error_line(run_cli("info", path), "e_depth.png", "8-bit")


@pytest.mark.parametrize("unit", [-1, 0, "abc", True, None])
def test_bad_depth_unit_is_refused_naming_the_intrinsics(tmp_path, unit):
    path = _scan(tmp_path, "u", np.full((4, 5), 800, np.uint16), depth_unit_m=unit)
    with pytest.raises(InputError, match=r"u_intrinsics\.json.*depth_unit_m"):
        read(path)
    one_error_line(run_cli("info", path), "u_intrinsics.json", "depth_unit_m", "positive number")


def test_depth_unit_scales_to_mm(tmp_path):
    """depth_unit_m = 0.0001 (0.1 mm units): a face 800 mm away, not 8 m."""
    path = _scan(tmp_path, "d", np.full((4, 5), 8000, np.uint16), depth_unit_m=0.0001)
    np.testing.assert_allclose(read(path).xyz[:, 2], 800.0)


@pytest.mark.parametrize(
    ("depth", "unit", "fragment"),
    [
        (np.full((4, 5), 1.2, np.float32), None, "1.2 mm from the camera"),  # metres, no unit
        (np.full((4, 5), 30000, np.uint16), None, "3e+04 mm"),  # 0.1 mm units read as mm
        (np.full((4, 5), 800, np.uint16), 1.0, "8e+05 mm"),  # mm data labelled as metres
    ],
)
def test_depths_that_cannot_be_a_face_are_refused(tmp_path, depth, unit, fragment):
    extra = {} if unit is None else {"depth_unit_m": unit}
    path = _scan(tmp_path, "far", depth, **extra)
    with pytest.raises(FormatError, match="set depth_unit_m"):
        read(path)
    one_error_line(run_cli("info", path), path.name, fragment, "set depth_unit_m")


def test_explicit_depth_scale_is_trusted(tmp_path):
    """A scan descriptor's depth_scale states the unit: no plausibility check."""
    iio.imwrite(tmp_path / "m.tif", np.full((4, 5), 1.2, np.float32))
    (tmp_path / "scan.json").write_text(
        json.dumps(
            {
                "depth": "m.tif",
                "depth_scale": 1.0,
                "intrinsics": {"fx": 5, "fy": 5, "cx": 2, "cy": 1.5},
            }
        )
    )
    assert np.allclose(read(tmp_path / "scan.json").xyz[:, 2], 1.2)


@pytest.mark.parametrize(
    ("data", "fragment"),
    [
        (b"\x89PNG\r\n\x1a\n garbage", "corrupt"),
        (b"hello, not an image", "not a PNG file"),
    ],
)
def test_junk_depth_png_names_the_problem_not_a_plugin(tmp_path, data, fragment):
    (tmp_path / "j_depth.png").write_bytes(data)
    (tmp_path / "j_intrinsics.json").write_text('{"fx": 5, "fy": 5, "cx": 2, "cy": 1.5}')
    line = one_error_line(run_cli("info", tmp_path / "j_depth.png"), "j_depth.png", fragment)
    assert "pip" not in line and "imageio" not in line and "Error" not in line.split(": ", 2)[2]


# -- failed alignment -------------------------------------------------------------------


@pytest.fixture
def strict(tmp_path) -> Path:
    """Settings under which no real alignment is satisfactory (fitness 0.99 required)."""
    path = tmp_path / "strict.toml"
    # (a fitness threshold would pass: every point the target's sensor sees lies on it)
    path.write_text("[registration]\nmax_rmse_spacings = 0.01\n")
    return path


def test_unreliable_alignment_stops_match_and_morph_unless_forced(tmp_path, small_pair, strict):
    a, b = small_pair
    res = run_cli("match", a, b, "--out", tmp_path / "m.npz", "-c", strict)
    one_error_line(res, f"{a} and {b}", "unreliable", "max_rmse_spacings 0.01", "--force")
    assert not (tmp_path / "m.npz").exists()
    res = run_cli("morph", a, b, "--frames", "3", "--out", tmp_path / "f", "-c", strict)
    one_error_line(res, f"{a} and {b}", "unreliable", "--force")
    assert not (tmp_path / "f").exists() and sorted(p.name for p in tmp_path.iterdir()) == [
        "strict.toml"
    ]
    forced = run_cli(
        "morph", a, b, "--frames", "3", "--out", tmp_path / "f", "-c", strict, "--force"
    )
    assert forced.returncode == 0, forced.stderr
    assert "facecloud: warning:" in forced.stderr and "forced" in forced.stderr
    assert len(list((tmp_path / "f").glob("frame_*.ply"))) == 3
    forced = run_cli("match", a, b, "--out", tmp_path / "m.npz", "-c", strict, "--force")
    assert forced.returncode == 0 and (tmp_path / "m.npz").is_file()


def test_library_raises_alignment_error_with_the_result(small_pair, strict):
    from facecloud.config import load_config
    from facecloud.errors import AlignmentError
    from facecloud.pipeline import match

    with pytest.raises(AlignmentError, match="max_rmse_spacings") as info:
        match(read(small_pair[0]), read(small_pair[1]), load_config(strict), rng=0)
    result = info.value.result
    assert result.inlier_rmse / result.spacing > 0.01


def test_align_exits_3_when_not_reliable_and_still_prints(tmp_path, small_pair):
    a, b = small_pair
    strict = tmp_path / "strict.toml"
    strict.write_text("[registration]\nmin_fitness = 0.999\n")
    res = run_cli("align", a, b, "-c", strict, "--out", tmp_path / "T.json")
    one_error_line(res, "unreliable", "min_fitness 0.999", code=3)
    assert json.loads(res.stdout) == json.loads((tmp_path / "T.json").read_text())
    forced = run_cli("align", a, b, "-c", strict, "--force")
    assert forced.returncode == 0 and "facecloud: warning:" in forced.stderr
    assert run_cli("align", a, b).returncode == 0
    # an ICP stopped before it converged, its last motion satisfactory: a warning, as morph
    short = tmp_path / "short.toml"
    short.write_text("[registration]\nmax_iterations = 1\nmin_fitness = 0.1\n")
    res = run_cli("align", a, b, "-c", short)
    assert res.returncode == 0 and json.loads(res.stdout)["converged"] is False
    assert res.stderr.strip().startswith("facecloud: warning:") and "did not converge" in res.stderr


def test_align_finds_and_judges_the_motion_as_morph_does(tmp_path, data_dir):
    """2XUNTVA front -> AAVZ0GL, a head turned ~44 deg with the shoulders in view: one rigid
    fit of the raw clouds was flagged (seen fitness 0.38 < min_fitness); ``morph`` fits the
    head and the torso apart and morphs it. ``align`` now prepares both scans and fits and
    judges them as ``match`` and ``morph`` do: exit 0, the head's turn, the torso's own
    motion, what the library's ``pipeline.align`` returns."""
    from conftest import need
    from facecloud.pipeline import align

    d = need(data_dir / "rap3df" / "subject_2XUNTVA")
    a, b = d / "front_depth.png", d / "AAVZ0GL_depth.png"
    res = run_cli("align", a, b, "--out", tmp_path / "T.json")
    assert res.returncode == 0, res.stderr
    printed = json.loads(res.stdout)
    assert printed == json.loads((tmp_path / "T.json").read_text())
    assert 20.0 < printed["rotation_deg"] < 60.0
    assert (
        printed["torso"] is not None and printed["torso"]["rotation_deg"] < printed["rotation_deg"]
    )
    motion, problem = align(read(a), read(b), rng=0)
    assert problem is None
    np.testing.assert_allclose(printed["T_target_source"], motion.T_target_source, atol=1e-9)
    # two people's fronts: refused by the same decision (their colours), exit 3
    other = need(data_dir / "rap3df" / "subject_1NDPQ4Y" / "front_depth.png")
    one_error_line(run_cli("align", a, other), "unreliable", "max_colour_distance", code=3)


def test_spacetime_face_against_a_kinect_head_is_refused(tmp_path, data_dir):
    """The issue's case: converged false / fitness 0.42 printed with exit 0, torn frames written."""
    from conftest import need

    st = need(data_dir / "spacetime_faces" / "neutral.ply")
    kinect = need(data_dir / "rap3df" / "subject_1NDPQ4Y" / "front_depth.png")
    res = run_cli("align", st, kinect)
    one_error_line(res, "unreliable", "min_fitness", code=3)
    assert json.loads(res.stdout)["fitness"] < 0.5
    res = run_cli("morph", st, kinect, "--frames", "3", "--out", tmp_path / "f")
    one_error_line(res, "neutral.ply and", "front_depth.png", "unreliable")
    assert not (tmp_path / "f").exists()


# -- frames.json paths, NaN ---------------------------------------------------------------


@pytest.mark.parametrize("bad", ["../outside.ply", "/etc/passwd", "sub/../../outside.ply"])
@pytest.mark.parametrize("command", ["view", "render"])
def test_frame_paths_outside_the_folder_are_refused(tmp_path, small_pair, bad, command):
    folder = tmp_path / "frames"
    folder.mkdir()
    write(read(small_pair[0]), folder / "f0.ply")
    write(read(small_pair[1]), tmp_path / "outside.ply")
    entries = [{"t": 0.0, "path": "f0.ply"}, {"t": 1.0, "path": bad}]
    (folder / "frames.json").write_text(json.dumps({"frames": entries}))
    out = tmp_path / ("v.html" if command == "view" else "a.gif")
    one_error_line(
        run_cli(command, folder, "--out", out), "frames.json", repr(bad), "leaves the folder"
    )
    assert not out.exists()


def test_nan_points_dropped_with_a_plain_one_line_warning(tmp_path):
    p = tmp_path / "somenan.xyz"
    p.write_text("1 2 3\nnan 0 0\n4 5 inf\n6 7 8\n")
    res = run_cli("info", p)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout)["points"] == 2
    lines = res.stderr.strip().splitlines()
    assert lines == [f"facecloud: warning: {p}: dropped 2 of 4 points with NaN or Inf coordinates"]


def test_messages_name_no_python_classes(tmp_path):
    """The errors above are in the user's words: no exception or config class names."""
    cases = [
        run_cli("info", _scan(tmp_path, "e", np.full((4, 5), 9, np.uint8))),
        run_cli("render", tmp_path / "none.ply", "--out", tmp_path / "x.png", "--width", "0"),
    ]
    (tmp_path / "j_depth.png").write_bytes(b"\x89PNG\r\n\x1a\n garbage")
    (tmp_path / "j_intrinsics.json").write_text('{"fx": 5, "fy": 5, "cx": 2, "cy": 1.5}')
    cases.append(run_cli("info", tmp_path / "j_depth.png"))
    for res in cases:
        line = one_error_line(res)
        for word in ("Config", "Error:", "Exception", "UserWarning", "numpy", "imageio"):
            assert word not in line, line
    assert issubclass(FormatError, FaceCloudError)


# -- intrinsics (issue #25 item 7) -------------------------------------------------------


@pytest.mark.parametrize(
    ("field", "value", "fragment"),
    [
        ("cx", 5000, "'cx' = 5000 lies outside the image: expected 0 <= cx <= width (5)"),
        ("cy", -1, "'cy' = -1 lies outside the image: expected 0 <= cy <= height (4)"),
        ("fx", "365.5", "'fx' = '365.5': expected a number"),
        ("fy", True, "'fy' = True: expected a number"),
        ("cx", None, "'cx' = None: expected a number"),
        ("fx", 0, "fx, fy, width, height > 0"),
        ("fy", -5, "fx, fy, width, height > 0"),
        ("width", "5", "'width' = '5': expected a whole number of pixels > 0"),
        ("height", 4.5, "'height' = 4.5: expected a whole number of pixels > 0"),
    ],
)
def test_bad_intrinsics_are_refused_naming_the_file(tmp_path, field, value, fragment):
    path = _scan(tmp_path, "k", np.full((4, 5), 800, np.uint16), **{field: value})
    with pytest.raises(InputError, match=r"k_intrinsics\.json"):
        read(path)
    one_error_line(run_cli("info", path), "k_intrinsics.json", fragment)


def test_intrinsics_at_the_image_edges_and_as_whole_floats_are_read(tmp_path):
    path = _scan(tmp_path, "k", np.full((4, 5), 800, np.uint16), cx=5, cy=0.0, width=5.0)
    cam = read(path).camera
    assert (cam.cx, cam.cy, cam.width, cam.height) == (5.0, 0.0, 5, 4)
