"""The expression rig: blends against the morph and against the truth, files, commands, viewer.

Procedural scans (neutral, smile, jaw open, each with its own head motion) for the
exact properties; ICT-FaceKit's linear blendshapes for the truth (skipped where the
data is missing).
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import DATA, need, one_error_line, run_cli
from facecloud.config import Config
from facecloud.errors import InputError
from facecloud.pipeline import SHOWN
from facecloud.rig import MAX_WEIGHT, Rig, is_rig_file, read_track


@pytest.fixture(scope="module")
def scans():
    from facecloud.synthetic import scan_sequence

    clouds, _ = scan_sequence(["neutral", "smile", "jaw_open"], head_motion=(8.0, 15.0), rng=3)
    return clouds


@pytest.fixture(scope="module")
def rig(scans):
    return Rig.build(scans[0], scans[1:], names=["smile", "jaw_open"], rng=0)


@pytest.fixture(scope="module")
def rig_file(rig, tmp_path_factory):
    return rig.save(tmp_path_factory.mktemp("rig") / "face.rig.npz")


def _shown(cloud):
    return cloud.xyz[np.asarray(cloud.attributes["opacity"]) >= 0.5]


# -- blends against the morph ---------------------------------------------------------


def test_one_hot_blend_is_the_stabilised_morph_frame(scans, rig):
    """w = (u, 0) is the morph neutral -> smile at u without the head motion (the default
    cross-fade) with nothing waiting in place (the rig's ``[morph] hidden_spacings``),
    exactly: the segment's rows, and what its frame file shows; the same generator
    drives both; but for the neutral's rows the rig keeps where the capture's sensor could
    not see them (shown, their own colour: ``test_one_hot_blend_at_1_...``)."""
    from facecloud.pipeline import animate

    config = Config()
    config.morph.stabilize = True
    config.morph.hidden_spacings = np.inf
    segment = animate([scans[0], scans[1]], config, rng=0).segments[0]
    assert segment.articulation is None  # the synthetic head has no torso
    rows = len(segment.xyz0)  # the neutral's points, then smile's: the rig's first rows
    assert rows == rig.n_neutral + int((rig.owner == 0).sum())
    assert segment.n_source == rig.n_neutral
    n = rig.n_neutral
    kept = np.zeros(rows, dtype=bool)  # shown at u = 1 in the rig, gone in the segment
    kept[:n] = (rig.shown0[0, :n] + rig.d_shown[0, :n] >= 1.0) & (
        segment.shown0[:n] + segment.d_shown[:n] <= 0.0
    )
    assert 0 < kept.sum() < 0.01 * n, kept.sum()
    for u in (0.0, 0.3, 0.7, 1.0):
        frame, blend = segment.frame(u, stabilize=True), rig.blend([u, 0.0])
        np.testing.assert_allclose(blend.xyz[:rows], frame.xyz, atol=1e-9)
        np.testing.assert_allclose(blend.normals[:rows], frame.normals, atol=1e-9)
        np.testing.assert_allclose(blend.colors[:rows][~kept], frame.colors[~kept], atol=1e-9)
        np.testing.assert_allclose(
            blend.colors[:n][kept[:n]], _neutral_colours(rig)[kept[:n]], atol=1e-9
        )
        np.testing.assert_allclose(  # the splats grow as the segment's (float32 both)
            blend.attributes["radius"][:rows], frame.attributes["radius"], rtol=1e-6
        )
        shown = np.clip(segment.shown0 + u * segment.d_shown, 0.0, 1.0)
        shown[shown < 1.0 / 512] = 0.0
        shown[kept] = 1.0
        np.testing.assert_allclose(blend.attributes["opacity"][:rows], shown, atol=1e-6)
        assert not np.any(blend.attributes["opacity"][rows:])  # jaw_open's rows: hidden
        # the file the morph writes holds the same points, but for the few it holds in
        # place where no point of the other scan replaces them yet (Segment.shown)
        held = (segment.shown(u) >= 0.5) != (shown >= 0.5)
        assert held[~kept].mean() < 0.01, held.mean()


def _neutral_colours(rig):
    """The neutral's own colours (its rows at w = 0)."""
    return rig.colors0[: rig.n_neutral]


def _unseen_by(capture, xyz, normals, spacing):
    """Which points (capture's frame, unit ``normals``) its camera could not see: facing
    away by more than 75 deg, or projecting onto a capture pixel (within 0.75 pixel of a
    capture point's projection) more than 2 spacings nearer the sensor."""
    cam = capture.camera
    ray = cam.position - xyz
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    away = np.einsum("ij,ij->i", normals, ray) < np.cos(np.radians(75.0))
    T = np.linalg.inv(cam.T_cloud_camera)

    def pixels(p):
        c = p @ T[:3, :3].T + T[:3, 3]
        return np.column_stack([cam.fx * c[:, 0] / c[:, 2], cam.fy * c[:, 1] / c[:, 2]]), c[:, 2]

    (uv, z), (uv_x, z_x) = pixels(capture.xyz), pixels(xyz)
    d, j = cKDTree(uv).query(uv_x, distance_upper_bound=0.75)
    hit = np.isfinite(d)
    behind = np.zeros(len(xyz), dtype=bool)
    behind[hit] = z_x[hit] > z[j[hit]] + 2.0 * spacing
    return away | behind


def test_one_hot_blend_at_1_is_the_capture_and_at_0_the_neutral(scans, rig):
    """At w_k = 1 a blend shows the expression scan's own prepared points, colours and
    all, in the neutral's head frame (its head motion taken out), and of the neutral's
    only rows its sensor could not have seen (facing away, or behind the capture's
    surface), in their own colour; at w = 0 the neutral's."""
    from facecloud.cloud import median_spacing
    from facecloud.keyframe import prepare_keyframes

    prepared = prepare_keyframes(scans, Config(), np.random.default_rng(0))
    zero = rig.blend([0.0, 0.0])
    on = zero.attributes["opacity"] > 0
    np.testing.assert_array_equal(zero.attributes["opacity"][on], 1.0)
    np.testing.assert_allclose(zero.xyz[on], prepared[0].cloud.xyz, atol=1e-9)
    for k in range(2):
        blend = rig.blend(np.eye(2)[k])
        on = blend.attributes["opacity"] > 0
        np.testing.assert_array_equal(blend.attributes["opacity"][on], 1.0)
        capture = prepared[k + 1].cloud
        T = np.linalg.inv(rig.T_expression_neutral[k])
        xyz = capture.xyz @ T[:3, :3].T + T[:3, 3]
        theirs = on & (np.arange(len(on)) >= rig.n_neutral)
        assert theirs.sum() == len(xyz)
        d, j = cKDTree(xyz).query(blend.xyz[theirs])
        assert d.max() < 1e-6 and len(np.unique(j)) == len(xyz)
        np.testing.assert_allclose(blend.colors[theirs], capture.colors[j], atol=1e-9)
        mine = np.flatnonzero(on[: rig.n_neutral])
        assert len(mine) < 0.03 * rig.n_neutral, len(mine)
        np.testing.assert_allclose(blend.colors[mine], _neutral_colours(rig)[mine], atol=1e-9)
        R = rig.T_expression_neutral[k]
        at = blend.xyz[mine] @ R[:3, :3].T + R[:3, 3]  # in the capture's frame
        s = median_spacing(capture.xyz)
        assert cKDTree(capture.xyz).query(at)[0].min() > 2.0 * s
        assert _unseen_by(capture, at, blend.normals[mine] @ R[:3, :3].T, s).all()


@pytest.mark.parametrize("camera", [True, False], ids=["range images", "plain clouds"])
def test_a_turned_captures_far_side_comes_from_the_neutral(camera):
    """A capture with the head turned 40 deg: at w = 1 the blend covers the neutral's
    whole surface (as moved by the expression), where the capture's points alone leave
    its far side bare; without cameras or pixel grids too (the sensor taken in front)."""
    from facecloud.synthetic import scan_sequence

    clouds, _ = scan_sequence(["neutral", "smile"], head_motion=(40.0, 15.0), rng=3)
    if not camera:
        clouds = [c.replace(camera=None, attributes={}) for c in clouds]
    rig = Rig.build(clouds[0], clouds[1:], rng=0)
    n = rig.n_neutral
    blend = rig.blend([1.0])
    on = np.asarray(blend.attributes["opacity"]) >= 0.5
    s = float(np.median(rig.radius[:n]))
    where = blend.xyz[:n]  # the neutral's surface under the expression's motion

    def covered(points):
        return float(np.mean(cKDTree(points).query(where)[0] < 3.0 * s))

    capture_only = covered(blend.xyz[n:][on[n:]])
    assert capture_only < 0.97, capture_only
    assert covered(blend.xyz[on]) > 0.99


def test_blends_are_linear_in_the_weights(rig):
    w1, w2 = np.array([0.6, 0.0]), np.array([0.0, 0.4])
    x0 = rig.xyz0
    a, b, ab = (rig.blend(w).xyz - x0 for w in (w1, w2, w1 + w2))
    np.testing.assert_allclose(ab, a + b, atol=1e-9)
    big = rig.blend([1.3, 0.0])  # exaggeration: the increments scaled
    np.testing.assert_allclose(big.xyz - x0, 1.3 * (rig.blend([1.0, 0.0]).xyz - x0), atol=1e-9)
    zero = rig.blend([0.0, 0.0])
    np.testing.assert_array_equal(zero.xyz, x0)
    n = rig.n_neutral
    assert np.all(zero.attributes["opacity"][:n] == 1) and not zero.attributes["opacity"][n:].any()
    # normals stay unit, colours in range, every point has a radius
    inv = rig.blend([-MAX_WEIGHT, MAX_WEIGHT])
    np.testing.assert_allclose(np.linalg.norm(inv.normals, axis=1), 1.0, atol=1e-9)
    assert inv.colors.min() >= 0 and inv.colors.max() <= 1
    assert np.all(inv.attributes["radius"] > 0)


def test_weights_are_checked(rig):
    assert rig.weights({"jaw_open": 0.5}).tolist() == [0.0, 0.5]
    with pytest.raises(InputError, match="unknown expression 'frown'"):
        rig.blend({"frown": 1.0})
    with pytest.raises(InputError, match="expected 2 weights"):
        rig.blend([1.0, 0.0, 0.0])
    for bad in (MAX_WEIGHT + 0.01, -MAX_WEIGHT - 0.01, np.nan):
        with pytest.raises(InputError, match="smile"):
            rig.blend([bad, 0.0])


def test_a_rig_saves_and_loads_exactly(rig, rig_file, tmp_path):
    assert is_rig_file(rig_file)
    again = Rig.load(rig_file)
    assert again.names == rig.names and again.n_neutral == rig.n_neutral
    # the neutral range scan's sensor travels with the rig and its blends (render's view)
    assert rig.camera is not None and again.camera == rig.camera
    for w in ([0.6, 0.4], [1.3, -0.5]):
        a, b = rig.blend(w), again.blend(w)
        np.testing.assert_array_equal(a.xyz, b.xyz)
        np.testing.assert_array_equal(a.attributes["opacity"], b.attributes["opacity"])
        assert a.camera == rig.camera and b.camera == rig.camera
    bad = tmp_path / "bad.npz"
    np.savez(bad, xyz=np.zeros((3, 3)))
    assert not is_rig_file(bad)
    with pytest.raises(InputError, match=r"bad.npz: not a facecloud rig"):
        Rig.load(bad)
    arrays = dict(np.load(rig_file))
    arrays["d_xyz"] = arrays["d_xyz"][:, :10]
    np.savez(tmp_path / "cut.npz", **arrays)
    with pytest.raises(InputError, match=r"cut.npz: .*d_xyz has shape"):
        Rig.load(tmp_path / "cut.npz")


def test_a_rig_of_the_first_format_still_loads(scans, tmp_path):
    """``facecloud-rig/1`` files (opacity from ``owner``, ``vanish``, ``fade_time``) load with
    the same blends: a rig made without the cross-fade has exactly those fades."""
    config = Config()
    config.morph.crossfade = False
    rig = Rig.build(scans[0], scans[1:], config, names=["smile", "jaw_open"], rng=0)
    f = config.morph.fade_time
    arrays = dict(np.load(rig.save(tmp_path / "new.rig.npz")))
    d_shown = arrays.pop("d_shown")
    for name in ("shown0", "grow0", "d_grow"):  # no cross-fade: no growth either
        assert name == "shown0" or not arrays.pop(name).any()
    assert set(np.unique(d_shown)) <= {-1.0 / f, 0.0, 1.0 / f}
    arrays |= {
        "format": np.array("facecloud-rig/1"),
        "vanish": d_shown < 0,
        "fade_time": np.array(f),
    }
    old = tmp_path / "old.rig.npz"
    np.savez(old, **arrays)
    assert is_rig_file(old)
    again = Rig.load(old)
    for w in ([0.6, 0.4], [1.0, 0.0], [0.95, 1.3], [-0.5, 2.0]):
        a, b = again.blend(w), rig.blend(w)
        for name in ("opacity", "radius"):
            np.testing.assert_array_equal(a.attributes[name], b.attributes[name])
    arrays["fade_time"] = np.array(0.0)
    np.savez(old, **arrays)
    with pytest.raises(InputError, match=r"old.rig.npz: .*fade_time 0"):
        Rig.load(old)


def test_names_are_checked(scans):
    for names, fragment in ((["a", "a"], "twice"), (["time", "b"], "'time'"), (["a"], "2")):
        with pytest.raises(InputError, match=fragment):
            Rig.build(scans[0], scans[1:], names=names)


def test_tracks_are_read_by_name(rig, tmp_path):
    track = tmp_path / "t.csv"
    track.write_text("jaw_open,time\n0.1,0\n0.9,0.5\n")
    times, w = read_track(track, rig)
    assert times.tolist() == [0.0, 0.5]
    assert w.tolist() == [[0.0, 0.1], [0.0, 0.9]]  # smile has no column: 0
    cases = {
        "time,frown\n0,1\n": "unknown column 'frown'",
        "smile\n1\n": "no 'time' column",
        "time,smile\n0,2.5\n": "line 2: weight of 'smile' is 2.5",
        "time,smile\n0,x\n": "line 2: a cell is not a number",
        "time,smile\n1,0\n0,0\n": "must be finite and not decrease",
    }
    for text, fragment in cases.items():
        track.write_text(text)
        with pytest.raises(InputError, match=fragment):
            read_track(track, rig)


# -- the truth: ICT-FaceKit's linear blendshapes ---------------------------------------------

ICT_EXPRESSIONS = {
    "smile": ("mouthSmile_L", "mouthSmile_R"),
    "jaw_open": ("jawOpen",),
    "brows_up": ("browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"),
}


@pytest.fixture(scope="module")
def ict():
    """The ICT neutral and three expressions scanned (each its own head motion), their rig,
    and what the truth needs."""
    from facecloud.cloud import as_rng
    from facecloud.pipeline import prepare_keyframes
    from facecloud.synthetic import pose_in_front, scan_sequence

    d = np.load(need(DATA / "ict_facekit" / "ict_face_region_expressions.npz"))
    names = [str(n) for n in d["expression_names"]]
    N = d["neutral"] * 10.0
    D = np.stack(
        [
            sum(d["expressions"][names.index(c)] * 10.0 - N for c in chans)
            for chans in ICT_EXPRESSIONS.values()
        ]
    )
    tri = d["triangles"].astype(np.int64)
    P = pose_in_front(N, frame="y_up")
    clouds, _ = scan_sequence(
        [N, *(N + D)], tri, head_motion=(10.0, 20.0), rng=500, T_camera_mesh=P
    )
    config = Config()
    rig = Rig.build(clouds[0], clouds[1:], config, names=list(ICT_EXPRESSIONS), rng=0)
    prepared = prepare_keyframes(clouds, config, as_rng(0))
    base = prepared[0].cloud
    assert np.array_equal(base.xyz, rig.xyz0[: rig.n_neutral])
    # the baseline's increments: the nearest expression point after the rig's own head motion
    nn = []
    for p, T in zip(prepared[1:], rig.T_expression_neutral, strict=True):
        _, j = cKDTree(p.cloud.xyz).query(_apply(T, base.xyz))
        nn.append(_apply(np.linalg.inv(T), p.cloud.xyz[j]) - base.xyz)
    return rig, base, N, D, tri, P, clouds, np.stack(nn)


def _apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


def _to_surface(points, V, tri):
    """Distance of points to the mesh (V, tri): to the plane of the triangle of the nearest of
    21 samples per triangle (exact where the nearest point lies inside that triangle)."""
    b = np.array([[i / 5, j / 5, 1 - (i + j) / 5] for i in range(6) for j in range(6 - i)])
    corners = V[tri]
    samples = np.einsum("bk,fkd->fbd", b, corners).reshape(-1, 3)
    _, j = cKDTree(samples).query(points, workers=-1)
    f = j // len(b)
    n = np.cross(corners[f, 1] - corners[f, 0], corners[f, 2] - corners[f, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.abs(np.einsum("nd,nd->n", points - corners[f, 0], n))


def _snapped(points, V, tri, iterations=10):
    """``points`` rigidly snapped onto the mesh (V, tri), as ``bench_rig.py``'s accuracy:
    trimmed point-to-point ICP (the closest 90 %) onto 21 samples per triangle."""
    b = np.array([[i / 5, j / 5, 1 - (i + j) / 5] for i in range(6) for j in range(6 - i)])
    tree = cKDTree(np.einsum("bk,fkd->fbd", b, V[tri]).reshape(-1, 3))
    moved = points
    for _ in range(iterations):
        d, j = tree.query(moved, workers=-1)
        ok = d <= np.quantile(d, 0.9)
        a, c = moved[ok], tree.data[j[ok]]
        U, _, Vt = np.linalg.svd((a - a.mean(0)).T @ (c - c.mean(0)))
        R = Vt.T @ np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))]) @ U.T
        moved = (moved - a.mean(0)) @ R.T + c.mean(0)
    return moved


def _errors(ict, w, snap=False, neutral_rows=True):
    """(rig, oracle, nn) mean distances (mm) to the true surface of the mix ``w`` (``snap``:
    each rigidly snapped onto it first, leaving out the captures' rigid error; without
    ``neutral_rows``, the rig's expression rows alone), and the rig's and oracle's blank
    fractions (scanned surface with no shown point within 2.5 spacings)."""
    from facecloud.cloud import median_spacing
    from facecloud.synthetic import surface_points

    rig, base, N, D, tri, P, clouds, _ = ict
    w = np.asarray(w, dtype=float)
    V = _apply(P, N + np.tensordot(w, D, axes=1))
    skin = base.attributes["face_index"], base.attributes["barycentric"]
    motion = surface_points(V, tri, *skin) - surface_points(_apply(P, N), tri, *skin)
    good = np.isfinite(motion).all(axis=1)
    oracle = base.xyz[good] + motion[good]
    blend = rig.blend(w)
    if not neutral_rows:
        blend = blend.select(np.arange(rig.n_neutral, len(blend)))
    blend = _shown(blend)
    spacing = median_spacing(base.xyz)
    seen = []
    for k, c in enumerate(clouds):
        if k == 0 or w[k - 1] != 0:
            f, bc = c.attributes["face_index"], c.attributes["barycentric"]
            seen.append(surface_points(V, tri, f[f >= 0], bc[f >= 0]))
    seen = np.vstack(seen)

    def blank(pts):
        return np.mean(cKDTree(pts).query(seen, workers=-1)[0] > 2.5 * spacing)

    if snap:
        blend, oracle = _snapped(blend, V, tri), _snapped(oracle, V, tri)
    acc = {"rig": _to_surface(blend, V, tri).mean(), "oracle": _to_surface(oracle, V, tri).mean()}
    return acc, {"rig": blank(blend), "oracle": blank(oracle)}


@pytest.mark.parametrize("k", range(3))
def test_ict_one_hot_reproduces_its_expression(ict, k):
    """A one-hot blend shows the expression's scan (the test above): its rows within 1.1x
    the oracle's accuracy once the capture's rigid error is left out (unsnapped 1.07-1.24x:
    BENCHMARK.md); with the neutral's rows it shows where the capture could not see (their
    landings the motion's guess, 0.1-0.5 mm off the truth) within 1.2x."""
    acc, blanks = _errors(ict, np.eye(3)[k], snap=True, neutral_rows=False)
    assert acc["rig"] <= 1.1 * acc["oracle"], acc
    acc, blanks = _errors(ict, np.eye(3)[k], snap=True)
    assert acc["rig"] <= 1.2 * acc["oracle"], acc
    assert blanks["rig"] <= 2.0 * blanks["oracle"], blanks


@pytest.mark.parametrize(
    "w", [(0.5, 0.5, 0.0), (0.0, 0.5, 0.5), (0.6, 0.4, 0.7), (1.3, 0.0, 0.0)], ids=str
)
def test_ict_mixes_follow_the_true_blend(ict, w):
    """Mixes: blanks within 2x the oracle's; the accuracy within 3x the oracle's (measured
    1.6-2.8x, the local motion's tangential error off the mixed surface: BENCHMARK.md) and
    far better than blending ICP + nearest-neighbour increments."""
    _, base, N, D, tri, P, _, inc = ict
    acc, blanks = _errors(ict, w)
    assert acc["rig"] <= 3.0 * acc["oracle"], acc
    assert blanks["rig"] <= 2.0 * blanks["oracle"], blanks
    nn = base.xyz + np.tensordot(np.asarray(w), inc, axes=1)
    V = _apply(P, N + np.tensordot(np.asarray(w), D, axes=1))
    assert acc["rig"] < 0.75 * _to_surface(nn, V, tri).mean()


# -- the commands ---------------------------------------------------------------------


def test_rig_and_blend_commands(scans, tmp_path):
    from facecloud.io import read, write

    for name, c in zip(("neutral", "smile"), scans[:2], strict=True):
        write(c, tmp_path / f"{name}.ply")
    out = tmp_path / "face.rig.npz"
    res = run_cli("rig", tmp_path / "neutral.ply", tmp_path / "smile.ply", "--out", out)
    assert res.returncode == 0, res.stderr
    assert "wrote" in res.stderr and "1 expressions (smile)" in res.stderr
    made = Rig.load(out)
    assert made.names == ("smile",)
    res = run_cli(
        "blend",
        out,
        "--weights",
        "smile=1",
        "--out",
        tmp_path / "b.ply",
        "--render",
        tmp_path / "b.png",
    )
    assert res.returncode == 0, res.stderr
    assert (tmp_path / "b.png").stat().st_size > 1000
    # the file stands alone: the points the blend shows, with alpha; --all-points: every one
    full = made.blend([1.0])
    opacity = full.attributes["opacity"]
    shown = opacity >= SHOWN
    assert 0 < shown.sum() < len(full)  # the neutral's points that vanish with smile: out
    cloud = read(tmp_path / "b.ply")
    np.testing.assert_allclose(cloud.xyz, full.xyz[shown], atol=1e-3)  # float32 PLY
    np.testing.assert_array_equal(cloud.attributes["alpha"], np.rint(opacity[shown] * 255))
    res = run_cli(
        "blend", out, "--weights", "smile=1", "--out", tmp_path / "all.ply", "--all-points"
    )
    assert res.returncode == 0, res.stderr
    every = read(tmp_path / "all.ply")
    np.testing.assert_allclose(every.xyz, full.xyz, atol=1e-3)
    np.testing.assert_allclose(every.attributes["opacity"], opacity, atol=1e-6)
    # weights over the limit: one line, exit 2, nothing written (before any matching)
    for args in (
        (out, "--weights", "2.5"),
        (tmp_path / "neutral.ply", tmp_path / "smile.ply", "--weights", "-3"),
    ):
        res = run_cli("blend", *args, "--out", tmp_path / "over.ply")
        one_error_line(res, "--weights", "|w| <= 2")
    res = run_cli("blend", out, "--weights", "frown=1", "--out", tmp_path / "over.ply")
    one_error_line(res, "--weights", "unknown expression 'frown'", "smile")
    res = run_cli("blend", tmp_path / "neutral.ply", "--weights", "1", "--out", tmp_path / "x.ply")
    one_error_line(res, "neutral.ply", "expected a rig")
    assert not (tmp_path / "over.ply").exists() and not (tmp_path / "x.ply").exists()


def test_animate_command_streams_the_track(rig, rig_file, tmp_path):
    from facecloud.io import read

    track = tmp_path / "track.csv"
    track.write_text("time,smile,jaw_open\n0,0,0\n0.5,0.5,0.2\n1.0,1.3,0\n")
    out = tmp_path / "frames"
    res = run_cli("animate", rig_file, "--track", track, "--out", out)
    assert res.returncode == 0, res.stderr
    index = json.loads((out / "frames.json").read_text())["frames"]
    assert [e["t"] for e in index] == [0.0, 0.5, 1.0]
    full = rig.blend([1.3, 0.0])
    opacity = full.attributes["opacity"]
    shown = opacity >= SHOWN
    assert not shown.all()  # jaw_open's own points are hidden at weight 0
    last = read(out / index[2]["path"])  # only the points the frame shows
    np.testing.assert_allclose(last.xyz, full.xyz[shown], atol=1e-3)
    np.testing.assert_allclose(last.attributes["opacity"], opacity[shown], atol=1e-6)
    res = run_cli("animate", rig_file, "--track", track, "--out", tmp_path / "all", "--all-points")
    assert res.returncode == 0, res.stderr
    every = read(tmp_path / "all" / index[2]["path"])
    np.testing.assert_allclose(every.xyz, full.xyz, atol=1e-3)
    np.testing.assert_allclose(every.attributes["opacity"], opacity, atol=1e-6)
    # an unknown column: exit 2, named, no folder
    track.write_text("time,smile,frown\n0,0,0\n")
    res = run_cli("animate", rig_file, "--track", track, "--out", tmp_path / "none")
    one_error_line(res, "track.csv", "unknown column 'frown'", "smile, jaw_open")
    track.write_text("time,smile\n0,2.1\n")
    res = run_cli("animate", rig_file, "--track", track, "--out", tmp_path / "none")
    one_error_line(res, "track.csv", "line 2", "|w| <= 2")
    assert not (tmp_path / "none").exists()


# -- the viewer -----------------------------------------------------------------------


def test_rig_page_size_does_not_depend_on_any_frame_count(rig, rig_file, tmp_path):
    from facecloud.render import rig_viewer_html

    res = run_cli("view", rig_file, "--out", tmp_path / "v.html")
    assert res.returncode == 0, res.stderr
    html = (tmp_path / "v.html").read_text(encoding="utf-8")
    assert "http://" not in html and "https://" not in html
    assert html == rig_viewer_html(rig, title="facecloud: face.rig.npz")
    # the rig once, base64: 22 bytes a point (float32 position and radius, int8 normal, uint8
    # colour) + 28 per point and expression (increments, float32 opacity and radius ramps)
    assert len(html) < 1.4 * len(rig) * (22 + 28 * rig.n_expressions) + 20_000


@pytest.mark.browser
def test_rig_sliders_in_headless_chromium(rig, rig_file, tmp_path):
    from test_viewer import CHROMIUM_ARGS, _browser, _png

    exe, sync_playwright = _browser()
    page_path = tmp_path / "rig.html"
    res = run_cli("view", rig_file, "--out", page_path)
    assert res.returncode == 0, res.stderr
    errors: list[str] = []
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=exe, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page(viewport={"width": 480, "height": 400})
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.goto(page_path.as_uri())
            page.wait_for_function(
                "window.facecloudViewer && (window.facecloudViewer.ready || window.facecloudViewer.error)",
                timeout=30_000,
            )
            assert page.evaluate("window.facecloudViewer.error") is None
            assert page.evaluate("window.facecloudViewer.names") == ["smile", "jaw_open"]
            assert page.locator("#rig input[type=range]").count() == 2
            assert not page.locator("#time").is_visible()
            canvas = page.locator("#view")
            first = _png(canvas.screenshot())
            # move the jaw_open slider like a user (input event)
            page.eval_on_selector(
                '#rig input[data-k="1"]',
                "el => { el.value = '1'; el.dispatchEvent(new Event('input', {bubbles: true})); }",
            )
            page.wait_for_function("window.facecloudViewer.weights()[1] === 1")
            page.evaluate("window.facecloudViewer.draw()")
            opened = _png(canvas.screenshot())
            assert np.abs(opened - first).sum(axis=2).astype(bool).mean() > 0.01
            assert "1.00" in page.inner_text("#rig")
            # the page's blend is the library's: float32 positions (~1e-4 mm at 1.5 m),
            # int16 increments over each expression's largest (half a step each)
            steps = np.abs(rig.d_xyz).max(axis=(1, 2)) / 32767
            for w in ([0.0, 1.0], [1.3, -0.5], [-MAX_WEIGHT, MAX_WEIGHT]):
                page.evaluate(f"window.facecloudViewer.setWeights({json.dumps(w)})")
                xyz = np.array(page.evaluate("window.facecloudViewer.positions()")).reshape(-1, 3)
                alpha = np.array(page.evaluate("window.facecloudViewer.opacity()"))
                radii = np.array(page.evaluate("window.facecloudViewer.radii()"))
                ref = rig.blend(w)
                tol = 0.5 * float(np.abs(w) @ steps) + 3e-4
                assert np.abs(xyz - ref.xyz).max() < tol, (w, tol)
                np.testing.assert_allclose(alpha, ref.attributes["opacity"], atol=1e-6)
                np.testing.assert_allclose(radii, ref.attributes["radius"], rtol=1e-5)
        finally:
            browser.close()
    assert errors == []


def test_help_lists_the_rig_commands_after_morph():
    res = subprocess.run(
        [sys.executable, "-m", "facecloud", "--help"], capture_output=True, text=True
    )
    assert res.returncode == 0
    names = [line.split()[0] for line in res.stdout.splitlines() if line.startswith("  ")]
    assert names.index("morph") < names.index("rig") < names.index("blend") < names.index("animate")
