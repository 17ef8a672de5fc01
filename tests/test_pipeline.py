"""End to end: match and morph (t=0 source, t=1 target, keyframes, no blanks, bad input, CLI)."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from conftest import cap, moved
from facecloud.cloud import PointCloud
from facecloud.config import Config
from facecloud.errors import InputError
from facecloud.pipeline import frame_times, match, morph, prepare, prepare_keyframes, segment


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
    times = frame_times(3, 5)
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


def test_opening_mouth_leaves_no_blank_in_any_frame(rng):
    src, tgt, interior = opening_mouth(rng)
    times = [0.0, 0.25, 0.5, 0.75, 1.0]
    frames = [f.xyz for f in morph([PointCloud(src), PointCloud(tgt)], times, Config(), rng=1)]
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


def test_an_opening_jaw_follows_the_truth_when_the_open_scan_has_more_points():
    """The procedural face's jaw opening, scanned: the open scan has more points, so the pair
    is computed open -> closed and run backward. The inside of the mouth, which only the
    open scan shows, waits where it is while it fades (it does not start on the closed lips
    and cross the air): the frames stay on the true in-between surface."""
    from facecloud.registration import interpolate_rigid
    from facecloud.synthetic import scan_pair

    src, tgt, truth = scan_pair("neutral", "jaw_open", rng=3)
    closed, opened = prepare_keyframes([src, tgt], Config(), np.random.default_rng(1))
    assert len(opened.cloud) > len(closed.cloud)
    T = truth.T_target_source
    seg = segment(closed, opened, Config(), T_target_source=T, rng=1)
    g = np.linspace(0.0, 1.0, 7)
    bary = np.array([(a, b, 1.0 - a - b) for a in g for b in g if a + b <= 1.0 + 1e-9])
    back = np.linalg.inv(T)
    target_in_source = truth.target_vertices @ back[:3, :3].T + back[:3, 3]
    for t in (0.25, 0.5, 0.75):
        M = interpolate_rigid(T, t)
        V = ((1 - t) * truth.source_vertices + t * target_in_source) @ M[:3, :3].T + M[:3, 3]
        dense = np.einsum("bk,fkd->fbd", bary, V[truth.triangles]).reshape(-1, 3)
        frame = seg.frame(t)
        shown = np.asarray(frame.attributes["opacity"]) >= 0.5
        d = near(frame.xyz[shown], dense)
        assert d.mean() < 0.2 and np.percentile(d, 99) < 4.0, (t, d.mean(), np.percentile(d, 99))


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
    with pytest.raises(InputError, match="at least 2 frames"):
        frame_times(2, 1)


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


def test_keyframes_prepared_in_threads_repeat_exactly_and_match_one_at_a_time(rng):
    from facecloud.keyframe import (
        keyframe_rng,
        keyframe_seed,
        prepare_keyframe,
        prepare_keyframes,
    )

    clouds = [PointCloud(xyz=cap(rng, b)) for b in (0.0, 3.0, 6.0)]
    config = Config()
    first = prepare_keyframes(clouds, config, np.random.default_rng(5))
    again = prepare_keyframes(clouds, config, np.random.default_rng(5))
    seed = keyframe_seed(np.random.default_rng(5))
    alone = [prepare_keyframe(c, config, keyframe_rng(seed, c)) for c in clouds]
    # the same scan twice in a sequence is prepared the same way both times
    twice = prepare_keyframes([clouds[1], clouds[0], clouds[1]], config, np.random.default_rng(5))
    np.testing.assert_array_equal(twice[0].cloud.xyz, twice[2].cloud.xyz)
    np.testing.assert_array_equal(twice[1].cloud.xyz, first[0].cloud.xyz)
    for a, b, c in zip(first, again, alone, strict=True):
        np.testing.assert_array_equal(a.cloud.xyz, b.cloud.xyz)
        np.testing.assert_array_equal(a.cloud.xyz, c.cloud.xyz)
        np.testing.assert_array_equal(a.cloud.normals, c.cloud.normals)
        np.testing.assert_array_equal(a.kept, c.kept)
        np.testing.assert_array_equal(a.neighbours, c.neighbours)
    times = [0.0, 0.7, 1.5, 2.0]
    f1 = morph(clouds, times, config, rng=9)
    f2 = morph(clouds, times, config, rng=9)
    for a, b in zip(f1, f2, strict=True):
        np.testing.assert_array_equal(a.xyz, b.xyz)


@pytest.mark.parametrize(("keyframes", "frames"), [(2, 30), (3, 30), (3, 6), (4, 4), (5, 17)])
def test_frame_times_include_every_keyframe(keyframes, frames):
    times = frame_times(keyframes, frames)
    assert len(times) == frames and times[0] == 0.0 and times[-1] == keyframes - 1
    assert np.all(np.diff(times) > 0)
    assert set(range(keyframes)) <= set(times.tolist())
    steps = np.diff(times)
    assert steps.max() - steps.min() < 1.0 / (frames - 1) + 1e-12  # as even as it goes
    with pytest.raises(InputError, match=f"at least {max(2, keyframes)} frames"):
        frame_times(keyframes, max(2, keyframes) - 1)
