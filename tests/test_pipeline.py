"""End to end: match and morph (t=0 source, t=1 target, keyframes, no blanks, bad input, CLI)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from facecloud.cloud import PointCloud
from facecloud.config import Config
from facecloud.errors import InputError
from facecloud.pipeline import frame_times, match, morph, prepare


def cap(
    rng: np.random.Generator,
    bulge: float = 0.0,
    half: float = 30.0,
    step: float = 1.0,
    noise: float = 0.05,
) -> np.ndarray:
    """A face-sized paraboloid cap (mm) on a jittered grid; ``bulge`` adds a local smooth bump (an 'expression')."""
    g = np.arange(-half, half + 1e-9, step)
    u, v = np.meshgrid(g, g)
    xy = np.c_[u.ravel(), v.ravel()] + rng.uniform(-0.2, 0.2, (u.size, 2)) * step
    x, y = xy.T
    nose = 6.0 * np.exp(
        -(x**2 + (y - 14.0) ** 2) / (2 * 4.0**2)
    )  # breaks the symmetry: ICP well posed
    z = 40.0 - x**2 / 60.0 - y**2 / 90.0 + nose
    z += bulge * np.exp(-((xy - [8.0, -10.0]) ** 2).sum(1) / (2 * 6.0**2))
    return np.c_[xy, z] + rng.normal(0, noise, (len(xy), 3))


def surface(
    rng: np.random.Generator, bulge: float = 0.0, T: np.ndarray | None = None
) -> np.ndarray:
    """The noise-free cap sampled 5x denser: distances to it are distances to the true surface."""
    dense = cap(rng, bulge, half=32.0, step=0.2, noise=0.0)
    return dense if T is None else moved(dense, T)


def rigid(deg: float, shift: list[float]) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [deg, -deg / 2, deg / 3], degrees=True).as_matrix()
    T[:3, 3] = shift
    return T


def moved(xyz: np.ndarray, T: np.ndarray) -> np.ndarray:
    return xyz @ T[:3, :3].T + T[:3, 3]


def inner(xyz: np.ndarray, half: float, margin: float = 6.0) -> np.ndarray:
    """The points away from the sheet's border (preprocessing trims unreliable borders)."""
    return xyz[np.abs(xyz[:, :2]).max(axis=1) < half - margin]


def near(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance from every point of ``a`` to the nearest of ``b``."""
    return cKDTree(b).query(a)[0]


def test_t0_is_the_source_and_t1_the_target(rng):
    T = rigid(4.0, [3.0, -2.0, 5.0])
    src = cap(rng)
    tgt = moved(cap(rng, bulge=4.0), T)
    frames = morph([PointCloud(src), PointCloud(tgt)], [0.0, 0.5, 1.0], rng=1)
    f0, f_half, f1 = (f.xyz for f in frames)
    assert len(f0) == len(f_half) == len(f1)  # constant count within a segment
    # t=0 on the source surface, covering it; t=1 on the target surface, covering it (noise 0.05)
    assert np.percentile(near(f0, surface(rng)), 95) < 0.2 and near(inner(src, 30), f0).max() < 2.5
    assert np.percentile(near(f1, surface(rng, 4.0, T)), 95) < 0.2
    assert near(moved(inner(cap(rng, 4.0), 30), T), f1).max() < 2.5
    # the middle frame is neither
    assert np.percentile(near(f_half, surface(rng, 4.0, T)), 95) > 1.0
    for f in frames:
        np.testing.assert_allclose(np.linalg.norm(f.normals, axis=1), 1.0, atol=1e-9)


def test_match_lands_on_the_target_and_finds_the_rigid_motion(rng):
    src = cap(rng)
    T_true = rigid(3.0, [2.0, 1.0, -3.0])
    tgt = moved(cap(rng), T_true)
    r = match(PointCloud(src), PointCloud(tgt), rng=1)
    assert r.kept.shape == (len(src),) and r.kept.sum() == len(r.target_xyz) == len(r.weight)
    assert np.all((r.weight >= 0) & (r.weight <= 1))
    truth = moved(src[r.kept], T_true)
    err = np.linalg.norm(r.target_xyz - truth, axis=1)
    assert np.median(err) < 0.7  # no expression: the rigid motion explains everything
    assert np.abs(r.T_target_source - T_true).max() < 0.2


def test_stabilize_keeps_the_source_head_frame(rng):
    src = cap(rng)
    T = rigid(6.0, [10.0, 0.0, 0.0])
    tgt = moved(cap(rng, bulge=3.0), T)
    cfg = Config()
    cfg.morph.stabilize = True
    f1 = morph([PointCloud(src), PointCloud(tgt)], [1.0], cfg, rng=1)[0].xyz
    # the target expression seen in the source's head frame
    assert (
        np.percentile(near(f1, surface(rng, 3.0)), 95) < 0.3
    )  # + the expression's bias on the rigid motion


def test_several_keyframes_pass_through_every_keyframe(rng):
    Ts = [np.eye(4), rigid(2.0, [2, 0, 0]), rigid(-2.0, [0, 3, 0])]
    bulges = [0.0, 4.0, -3.0]
    clouds = [moved(cap(rng, b), T) for b, T in zip(bulges, Ts, strict=True)]
    times = frame_times(3, frames=5)
    np.testing.assert_allclose(times, [0, 0.5, 1, 1.5, 2])
    frames = morph([PointCloud(c) for c in clouds], times, rng=1)
    assert len(frames) == 5
    for t, c in ((0, 0), (2, 1), (4, 2)):
        assert np.percentile(near(frames[t].xyz, surface(rng, bulges[c], Ts[c])), 95) < 0.2
    assert len(frames[0]) == len(frames[1])  # same segment, same points
    assert len(frames[3]) == len(frames[4])


def opening_mouth(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Source: a closed sheet. Target: the same sheet with a 12 x 12 opening and the cavity behind it."""
    sheet = cap(rng, half=25.0)
    mouth = (np.abs(sheet[:, 0]) < 6) & (np.abs(sheet[:, 1]) < 6)
    g = np.arange(-6.0, 6.0 + 1e-9, 1.0)
    u, v = np.meshgrid(g, g)
    floor = np.c_[u.ravel(), v.ravel(), np.full(u.size, 32.0)]  # 8 mm behind the opening
    depth = np.arange(32.0, 40.0, 1.0)
    walls = []
    for d in depth:
        for s in g:
            walls += [[s, -6.0, d], [s, 6.0, d], [-6.0, s, d], [6.0, s, d]]
    interior = np.vstack([floor, np.array(walls)]) + rng.normal(
        0, 0.05, (len(floor) + len(walls), 3)
    )
    target = np.vstack([sheet[~mouth], interior])
    return sheet, target, interior


@pytest.mark.parametrize("extras", ["field", "project"])
def test_opening_mouth_leaves_no_blank_in_any_frame(rng, extras):
    src, tgt, interior = opening_mouth(rng)
    times = [0.0, 0.25, 0.5, 0.75, 1.0]
    cfg = Config()
    cfg.morph.extras = extras
    frames = [f.xyz for f in morph([PointCloud(src), PointCloud(tgt)], times, cfg, rng=1)]
    assert len({len(f) for f in frames}) == 1
    # the cavity exists only in the target, yet appears at t=1 (and the closed sheet at t=0)
    # as far as the preprocessed target has it (preprocessing trims a rim at depth discontinuities)
    kept_tgt, _ = prepare(PointCloud(tgt), Config(), np.random.default_rng(1))
    has = near(interior, kept_tgt.xyz) < 2.0
    assert has.mean() > 0.9
    assert np.mean(near(interior[has], frames[-1]) < 2.0) > 0.95  # (a different random thinning)
    assert near(inner(src, 25), frames[0]).max() < 2.5
    # no frame has a hole that neither keyframe has: seen from the front, every 2.5 mm cell is filled
    for f in frames:
        inside = (np.abs(f[:, 0]) < 20) & (np.abs(f[:, 1]) < 20)
        cells = {tuple(c) for c in np.floor(f[inside, :2] / 2.5).astype(int)}
        assert len(cells) == 16 * 16


def test_bad_input_raises_input_error(rng):
    a = PointCloud(cap(rng))
    with pytest.raises(InputError, match="at least 2 keyframes"):
        morph([a], [0.0])
    with pytest.raises(InputError, match="empty"):
        morph([a, PointCloud(np.zeros((0, 3)))], [0.5])
    with pytest.raises(InputError, match="units"):
        morph([a, PointCloud(a.xyz / 10.0)], [0.5])  # mm vs cm
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        morph([a, a], [1.5])
    with pytest.raises(InputError):
        frame_times(2, frames=None, at=None)
    with pytest.raises(InputError):
        frame_times(2, at="0,x")


def test_cli_morph_and_match_write_frames(tmp_path, rng):
    io = pytest.importorskip("facecloud.io", reason="the io stage has not landed yet")
    if not hasattr(io, "write"):
        pytest.skip("facecloud.io.write has not landed yet")
    from click.testing import CliRunner

    from facecloud.cli import app

    src, tgt = (
        cap(rng, bulge=2.0),
        cap(rng, bulge=3.0),
    )  # a bare cap would not fix rotation; at half=20 mm the nose alone barely does (ratio ~1e-3)
    io.write(PointCloud(src), tmp_path / "a.ply")
    io.write(PointCloud(tgt), tmp_path / "b.ply")
    runner = CliRunner()
    res = runner.invoke(
        app,
        [
            "morph",
            str(tmp_path / "a.ply"),
            str(tmp_path / "b.ply"),
            "--at",
            "0,0.5,1",
            "--out",
            str(tmp_path / "out"),
            "--render",
            str(tmp_path / "anim.gif"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert (tmp_path / "anim.gif").stat().st_size > 0
    index = json.loads((tmp_path / "out" / "frames.json").read_text())
    assert [f["t"] for f in index["frames"]] == [0.0, 0.5, 1.0]
    last = io.read(tmp_path / "out" / index["frames"][-1]["path"])
    assert last.normals is not None and np.percentile(near(last.xyz, surface(rng, 3.0)), 95) < 0.2
    res = runner.invoke(
        app,
        [
            "match",
            str(tmp_path / "a.ply"),
            str(tmp_path / "b.ply"),
            "--out",
            str(tmp_path / "m.npz"),
        ],
    )
    assert res.exit_code == 0, res.output
    m = np.load(tmp_path / "m.npz")
    assert set(m.files) == {"kept", "target_xyz", "weight", "T_target_source"}


def test_smoothing_keeps_a_constant_field_and_damps_noise(rng):
    from facecloud.pipeline import _smooth_field

    xyz = cap(rng, half=15.0)
    const = np.tile([1.0, -2.0, 0.5], (len(xyz), 1))
    np.testing.assert_allclose(_smooth_field(xyz, const, rng.uniform(0, 1, len(xyz)), 10), const)
    noisy = const + rng.normal(0, 1.0, const.shape)
    smooth = _smooth_field(xyz, noisy, np.ones(len(xyz)), 10)
    assert np.std(smooth - const) < 0.3 * np.std(noisy - const)


def test_synthetic_jaw_open_has_no_blank_the_keyframes_lack():
    from facecloud.registration import interpolate_rigid
    from facecloud.synthetic import scan_pair, surface_points

    src, tgt, truth = scan_pair("neutral", "jaw_open", head_motion=(5.0, 10.0), rng=11)
    times = [0.0, 0.5, 1.0]
    frames = morph([src, tgt], times, rng=0)
    assert len({len(f) for f in frames}) == 1
    spacing = 1.1  # mm, the scans' point spacing

    def blank(t: float, pts: np.ndarray) -> float:
        """% of the surface either scan saw, at time t, with no output point within 2.5 spacings."""
        T = truth.T_target_source
        V = (1 - t) * truth.source_vertices + t * moved(truth.target_vertices, np.linalg.inv(T))
        V = moved(V, interpolate_rigid(T, t))
        seen = []
        for c in (src, tgt):
            ok = ~np.asarray(c.attributes["outlier"])
            seen.append(
                surface_points(
                    V,
                    truth.triangles,
                    c.attributes["face_index"][ok],
                    c.attributes["barycentric"][ok],
                )
            )
        return 100.0 * float(np.mean(near(np.vstack(seen), pts) > 2.5 * spacing))

    # the open mouth's inside exists only in the target, yet no frame leaves it (or anything) blank
    # beyond what preprocessing trims from the keyframes themselves (a few % at borders and holes)
    b0, b_half, b1 = (blank(t, f.xyz) for t, f in zip(times, frames, strict=True))
    assert max(b0, b1) < 8.0
    assert b_half < max(b0, b1) + 1.0


def test_points_over_a_hole_of_missing_data_keep_their_colour(rng):
    from facecloud.config import MatchConfig, MorphConfig
    from facecloud.normals import estimate_normals
    from facecloud.pipeline import local_map

    g = np.arange(-30, 30, 1.0)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    xyz = np.column_stack([x, y, 0.02 * (x**2 + y**2) / 30 + rng.normal(0, 0.02, x.size)])
    hole = np.hypot(x, y) < 8.0  # the target scan has no data there, and nothing behind it
    red, blue = np.tile([0.9, 0.1, 0.1], (len(x), 1)), np.tile([0.1, 0.1, 0.9], (len(x), 1))
    src = estimate_normals(
        PointCloud(xyz, colors=red), orientation="viewpoint", viewpoint=[0, 0, 500]
    )
    tgt = estimate_normals(
        PointCloud(xyz[~hole], colors=blue[~hole]), orientation="viewpoint", viewpoint=[0, 0, 500]
    )
    m = local_map(src, tgt, MatchConfig(), MorphConfig(), guess=src.xyz, spacing=1.0)
    at_one = src.colors + m.d_colors
    inside = np.hypot(x, y) < 4.0  # farther than 3 spacings from any target point
    outside = np.hypot(x, y) > 12.0
    np.testing.assert_allclose(at_one[inside], red[inside], atol=1e-9)  # no rim colour smeared in
    np.testing.assert_allclose(
        at_one[outside], blue[outside], atol=1e-6
    )  # eq. 2 reaches the target


def test_mouth_anchors_carry_the_jaw_that_geometry_cannot_see():
    """Geometry only (no colour): the opening jaw slides the chin along itself."""
    from facecloud.synthetic import scan_pair

    src, tgt, truth = scan_pair("neutral", "jaw_open", head_motion=(5.0, 10.0), rng=3)
    src, tgt = src.replace(colors=None), tgt.replace(colors=None)
    errors = {}
    for anchor in (0.0, 20.0):
        config = Config()
        config.match.anchor = anchor
        m = match(src, tgt, config, rng=0)
        true_xyz = truth.source_in_target[m.kept]
        ok = ~np.asarray(src.attributes["outlier"])[m.kept] & np.all(np.isfinite(true_xyz), axis=1)
        moving = ok & (
            np.linalg.norm(true_xyz - moved(src.xyz[m.kept], truth.T_target_source), axis=1) > 10
        )
        err = np.linalg.norm(m.target_xyz - true_xyz, axis=1)
        errors[anchor] = (err[ok].mean(), err[moving].mean())
    (all_free, jaw_free), (all_anchored, jaw_anchored) = errors[0.0], errors[20.0]
    assert jaw_free > 20.0  # without anchors most of the jaw's slide is missed (34.6 mm)
    assert jaw_anchored < 0.7 * jaw_free  # 21.5 mm with the lips anchored
    assert all_anchored < 0.8 * all_free  # 6.2 -> 4.2 mm over the face


def test_landmarks_that_disagree_anchor_nothing():
    """Real Kinect scans where detection fails (nose tips 60-160 mm apart): no anchors at all."""
    from conftest import DATA, need
    from facecloud.io import read
    from facecloud.partition import detect_landmarks
    from facecloud.pipeline import align, local_motion

    folder = need(DATA / "rap3df" / "subject_07RI3W42UF")
    config = Config()
    gen = np.random.default_rng(0)
    src, _ = prepare(read(folder / "front_depth.png"), config, gen)
    tgt, _ = prepare(read(folder / "down_depth.png"), config, gen)
    tgt = tgt.transform(np.linalg.inv(align(src, tgt, config, gen)))
    noses = detect_landmarks(src)["nose_tip"], detect_landmarks(tgt)["nose_tip"]
    assert np.linalg.norm(noses[0] - noses[1]) > 10.0  # the case this guards against
    landed = []
    for anchor in (0.0, 20.0):
        config.match.anchor = anchor
        landed.append(local_motion(src, tgt, config, 0)[1])
    np.testing.assert_array_equal(landed[0], landed[1])


def test_a_wide_gap_is_looked_through_with_a_wider_beam():
    """Over a mouth whose depth-step rim was trimmed (a ring of no data), the cavity is seen."""
    from facecloud.pipeline import _surface_behind

    g = np.arange(-40.0, 40.0, 1.0)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    r = np.hypot(x, y)
    skin = np.column_stack([x, y, np.zeros_like(x)])
    cavity = np.column_stack([x, y, np.full_like(x, -20.0)])[r < 6.0]  # inside, 20 mm deep
    mouth = np.vstack([skin[r > 16.0], cavity])  # skin trimmed back to 16 mm around it
    hole = skin[r > 8.0]  # a plain hole of missing data: nothing behind it
    view = np.array([0.0, 0.0, 500.0])
    up = np.array([[0.0, 0.0, 1.0]])

    def behind(cloud, p, wide):
        tree = cKDTree(cloud)
        gap = np.array([tree.query(p)[0]]) if wide else None
        return bool(_surface_behind(np.array([p]), up, tree, 1.0, view, gap=gap)[0])

    p = [8.0, 0.0, 0.0]  # over the ring, 9 mm from the skin, 3 mm beside the cavity's edge
    assert not behind(mouth, p, wide=False)  # a thin beam straight back misses the cavity
    assert behind(mouth, p, wide=True)
    assert not behind(hole, [0.0, 0.0, 0.0], wide=True)  # the hole's own rim is not "behind"


def dome(rng: np.random.Generator, radius: float = 50.0, half: float = 30.0) -> np.ndarray:
    """A sphere cap (mm, 30 mm around its top) on a 1 mm grid, seen from +z, 0.02 mm noise."""
    g = np.arange(-half, half + 1e-9, 1.0)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    keep = np.hypot(x, y) <= half
    x, y = x[keep], y[keep]
    z = np.sqrt(radius**2 - x**2 - y**2) + rng.normal(0, 0.02, x.size)
    return np.column_stack([x, y, z])


def on_dome(xyz: np.ndarray, radius: float = 50.0) -> np.ndarray:
    """Distance of points to the noise-free sphere of ``dome``."""
    return np.abs(np.linalg.norm(xyz, axis=1) - radius)


def test_points_far_over_a_hole_keep_their_guess_instead_of_the_rims_plane(rng):
    """A rim's tangent plane, extrapolated far across a hole of missing data, leaves a curved surface."""
    from facecloud.config import MatchConfig, MorphConfig
    from facecloud.normals import estimate_normals
    from facecloud.pipeline import local_map

    xyz = dome(rng)
    hole = np.hypot(xyz[:, 0], xyz[:, 1]) < 18.0  # no data there in the target, nothing behind
    view = [0, 0, 500]
    src = estimate_normals(PointCloud(xyz), orientation="viewpoint", viewpoint=view)
    tgt = estimate_normals(PointCloud(xyz[~hole]), orientation="viewpoint", viewpoint=view)
    m = local_map(src, tgt, MatchConfig(), MorphConfig(), guess=src.xyz, spacing=1.0)
    landed = src.xyz + m.d_xyz
    middle = np.hypot(xyz[:, 0], xyz[:, 1]) < 6.0  # > 10 spacings from any target point
    # the rim's plane would put them ~2 mm off the dome (12+ mm out over a 50 mm sphere)
    assert on_dome(landed[middle]).max() < 0.1
    ring = np.hypot(xyz[:, 0], xyz[:, 1]) > 22.0
    assert on_dome(landed[ring]).max() < 0.1  # the rest still lands on the target


def test_target_only_points_start_on_the_source_surface_unless_hidden_far_behind_it(rng):
    """The field's start off the source's surface is lifted onto it; a cavity far behind waits."""
    from facecloud.normals import estimate_normals
    from facecloud.pipeline import _extras_start

    view = [0, 0, 500]
    src = estimate_normals(PointCloud(dome(rng)), orientation="viewpoint", viewpoint=view)
    g = np.arange(-4.0, 4.0 + 1e-9, 1.0)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    skin = np.column_stack([u + 10.0, v, np.sqrt(50.0**2 - (u + 10.0) ** 2 - v**2)])
    pressed = skin - [0.0, 0.0, 2.0]  # target-only skin 2 mm behind the source's (lips pressed)
    cavity = np.column_stack([u - 10.0, v, np.full(u.size, 30.0)])  # ~19 mm behind the skin
    extra = PointCloud(
        np.vstack([pressed, cavity]),
        normals=np.tile([0.0, 0.0, 1.0], (2 * u.size, 1)),
    )
    # the field's guess: the pressed skin 3 mm off the source's surface, the cavity in place
    guess = extra.xyz + np.vstack([np.tile([0.0, 0.0, -1.0], (u.size, 1)), np.zeros_like(cavity)])
    start = _extras_start(extra, src, guess, Config(), 1.0)
    assert on_dome(start[: u.size]).max() < 0.1  # lifted onto the source's surface...
    # ...straight "above" themselves (tangential position kept)
    assert np.abs(start[: u.size, :2] - pressed[:, :2]).max() < 1.0
    np.testing.assert_allclose(start[u.size :], cavity)  # hidden by the skin: waits in place


def test_keyframes_prepared_in_threads_repeat_exactly_and_match_one_at_a_time(rng):
    from facecloud.pipeline import _prepare, _prepare_all

    clouds = [PointCloud(xyz=cap(rng, b)) for b in (0.0, 3.0, 6.0)]
    config = Config()
    first = _prepare_all(clouds, config, np.random.default_rng(5))
    again = _prepare_all(clouds, config, np.random.default_rng(5))
    alone = [
        _prepare(c, config, g)
        for c, g in zip(clouds, np.random.default_rng(5).spawn(3), strict=True)
    ]
    for a, b, c in zip(first, again, alone, strict=True):
        np.testing.assert_array_equal(a[0].xyz, b[0].xyz)
        np.testing.assert_array_equal(a[0].xyz, c[0].xyz)
        np.testing.assert_array_equal(a[0].normals, c[0].normals)
        np.testing.assert_array_equal(a[1], c[1])
        np.testing.assert_array_equal(a[2], c[2])
    times = [0.0, 0.7, 1.5, 2.0]
    f1 = morph(clouds, times, config, rng=9)
    f2 = morph(clouds, times, config, rng=9)
    for a, b in zip(f1, f2, strict=True):
        np.testing.assert_array_equal(a.xyz, b.xyz)
