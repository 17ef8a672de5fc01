"""Frame files that stand alone: each holds the points its frame shows, one scan per place,
each keyframe time that prepared keyframe; the viewer and render still replay every point."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facecloud.cloud import median_spacing
from facecloud.config import Config
from facecloud.io import read, write_frames
from facecloud.pipeline import SHOWN, animate, frame_times, prepare_keyframes
from facecloud.synthetic import scan_sequence


@pytest.fixture(scope="module")
def keyframes():
    clouds, _ = scan_sequence(["neutral", "smile", "jaw_open"], head_motion=(4.0, 6.0), rng=21)
    return clouds


@pytest.fixture(scope="module")
def animation(keyframes):
    return animate(keyframes, Config(), 0)


def test_a_keyframe_time_file_is_the_prepared_keyframe(keyframes, animation):
    prepared = [p.cloud for p in prepare_keyframes(keyframes, Config(), np.random.default_rng(0))]
    for t, key in ((0.0, prepared[0]), (1.0, prepared[1]), (2.0, prepared[2])):
        f = animation.frame_file(t)
        full = animation.frame(t)
        assert len(full) > 1.5 * len(key)  # every point of both scans of the segment...
        assert len(f) == len(key)  # ...the file holds the keyframe's, in its order
        np.testing.assert_allclose(f.xyz, key.xyz, atol=1e-9 * np.abs(key.xyz).max())
        np.testing.assert_allclose(f.colors, key.colors, atol=1e-9)
        assert np.all(f.attributes["opacity"] == 1.0)


def test_a_file_holds_only_shown_points_with_their_alpha(animation):
    partial = 0
    for t in frame_times(3, 31):
        f = animation.frame_file(float(t))
        o, a = f.attributes["opacity"], f.attributes["alpha"]
        assert list(f.attributes)[:2] == ["alpha", "opacity"]  # alpha next to red/green/blue
        assert o.min() >= SHOWN
        assert a.dtype == np.uint8
        np.testing.assert_array_equal(a, np.rint(o * 255.0).astype(np.uint8))
        partial += int(np.sum(o < 1.0))
    assert partial > 0  # the fades and the dissolves carry their alpha


def test_one_scan_per_place_and_no_gap(animation):
    """Mid-segment the frames show both scans at opacity 1 everywhere; a file holds one per
    place, and still covers what the frame shows."""
    seg = animation.segments[0]
    spacing = median_spacing(seg.xyz0[: seg.n_source])
    for t in (0.35, 0.5, 0.65):
        full = animation.frame(t)
        o = full.attributes["opacity"]
        shown = seg.shown(t)
        src = np.arange(len(full)) < seg.n_source

        def doubled(keep, src=src, full=full):
            """Share of the points (both scans) with the other scan's within 0.5 spacings."""
            a, b = full.xyz[keep & src], full.xyz[keep & ~src]
            close = [
                np.sum(cKDTree(y).query(x, k=1)[0] < 0.5 * spacing) for x, y in ((a, b), (b, a))
            ]
            return float(sum(close)) / (len(a) + len(b))

        both = doubled(o >= 1.0)
        one = doubled(shown >= 1.0)
        assert both > 0.2, both  # the frame: both scans interleaved
        assert one < 0.1 * both, (one, both)
        f = animation.frame_file(t, full)
        d, _ = cKDTree(f.xyz).query(full.xyz[o >= 0.5], k=1)
        assert np.mean(d > 1.5 * spacing) < 0.002


def test_all_points_files_are_the_full_frames(animation, tmp_path):
    times = [0.0, 0.5, 1.0, 1.5, 2.0]
    frames = [animation.frame(t) for t in times]
    write_frames(frames, times, tmp_path / "all", motion=animation, all_points=True)
    write_frames(frames, times, tmp_path / "plain")  # no animation: the clouds as given
    write_frames(frames, times, tmp_path / "own", motion=animation)
    for i, t in enumerate(times):
        name = f"frame_{i:04d}.ply"
        assert (tmp_path / "all" / name).read_bytes() == (tmp_path / "plain" / name).read_bytes()
        assert len(read(tmp_path / "own" / name)) == len(animation.frame_file(t))
    assert not (tmp_path / "all" / "segments.npz").exists()
    assert (tmp_path / "own" / "segments.npz").is_file()


def test_render_of_a_folder_replays_every_point(animation, tmp_path):
    """``render`` of a default folder (segments.npz) gives the images of an --all-points
    folder (the full frames read from the files)."""
    import imageio.v3 as iio

    from facecloud.config import RenderConfig
    from facecloud.io.morph_folder import read_animation
    from facecloud.render import render_files

    times = frame_times(3, 5)
    frames = [animation.frame(float(t)) for t in times]
    write_frames(frames, times, tmp_path / "own", motion=animation)
    write_frames(frames, times, tmp_path / "all", motion=animation, all_points=True)
    back = read_animation(tmp_path / "own")
    for t, frame in zip(times, frames, strict=True):
        again = back.frame(float(t))
        np.testing.assert_allclose(again.xyz, frame.xyz, atol=1e-9 * np.abs(frame.xyz).max())
        np.testing.assert_allclose(again.attributes["opacity"], frame.attributes["opacity"])
        # the splats' radii, which grow along the segment with the motion's stretch
        np.testing.assert_allclose(
            again.attributes["radius"], frame.attributes["radius"], rtol=1e-6
        )
    settings = RenderConfig(width=160, height=120, fps=5)
    for name in ("own", "all"):
        render_files([tmp_path / name], tmp_path / f"{name}.gif", settings)
    a = iio.imread(tmp_path / "own.gif").astype(int)
    b = iio.imread(tmp_path / "all.gif").astype(int)
    assert a.shape == b.shape
    # the --all-points files hold float32 positions and 8-bit colours (half a level off the
    # frames'); each GIF frame's 256-colour palette maps a few such pixels to other entries
    assert np.mean(np.abs(a - b).max(axis=-1) > 2) < 0.005


def test_frames_open_in_open3d_and_trimesh(animation, tmp_path):
    """What the README says of Open3D and trimesh: the shown points, colours, alpha."""
    o3d = pytest.importorskip("open3d")
    trimesh = pytest.importorskip("trimesh")
    times = [0.0, 0.5, 1.0]
    write_frames([animation.frame(t) for t in times], times, tmp_path / "f", motion=animation)
    for i, t in enumerate(times):
        path = tmp_path / "f" / f"frame_{i:04d}.ply"
        own = animation.frame_file(t)
        pc = o3d.io.read_point_cloud(str(path))
        assert len(pc.points) == len(own) and pc.has_colors() and pc.has_normals()
        np.testing.assert_allclose(np.asarray(pc.points), own.xyz, rtol=1e-6, atol=1e-4)
        tp = o3d.t.io.read_point_cloud(str(path))
        np.testing.assert_array_equal(tp.point.alpha.numpy()[:, 0], own.attributes["alpha"])
        np.testing.assert_allclose(tp.point.opacity.numpy()[:, 0], own.attributes["opacity"])
        mesh = trimesh.load(path)
        assert isinstance(mesh, trimesh.PointCloud) and len(mesh.vertices) == len(own)
        np.testing.assert_array_equal(mesh.colors[:, 3], own.attributes["alpha"])
        rgb = np.rint(own.colors * 255.0).astype(np.uint8)
        np.testing.assert_array_equal(mesh.colors[:, :3], rgb)


def test_a_batch_job_writes_all_points_from_its_settings(keyframes, tmp_path):
    """The batch manifest's equivalent of --all-points: ``[morph] all_points`` in its config."""
    from facecloud.batch.job import morph_to_folder
    from facecloud.io import write

    paths = []
    for i, cloud in enumerate(keyframes[:2]):
        paths.append(str(tmp_path / f"k{i}.ply"))
        write(cloud, paths[-1])
    sizes = {}
    for all_points in (False, True):
        config = Config()
        config.morph.all_points = all_points
        folder = tmp_path / f"job{all_points}"
        folder.mkdir()
        _, names, _ = morph_to_folder(paths, None, [0.0, 0.5, 1.0], config, 0, folder)
        sizes[all_points] = [len(read(folder / n)) for n in names]
        assert (folder / "segments.npz").is_file() is not all_points
    assert len(set(sizes[True])) == 1  # every point, the same count through the segment
    assert all(a < b for a, b in zip(sizes[False], sizes[True], strict=True))


def test_a_morph_folder_says_where_each_keyframes_landmarks_came_from(
    keyframes, animation, tmp_path
):
    """``motion.json`` records each keyframe's landmark source, so that two machines (one with
    the landmarks extra) that give two answers say why; read back with the folder."""
    import json

    from facecloud.io.morph_folder import read_animation
    from facecloud.local.colour import available

    expected = "colour" if available() else "shape"  # the synthetic scans carry colour
    assert animation.landmarks == (expected,) * 3
    times = [0.0, 1.0, 2.0]
    write_frames([animation.frame(t) for t in times], times, tmp_path / "f", motion=animation)
    record = json.loads((tmp_path / "f" / "motion.json").read_text())
    assert record["landmarks"] == [expected] * 3
    assert read_animation(tmp_path / "f").landmarks == (expected,) * 3
    off = Config()
    off.landmarks.colour = "off"
    assert animate(keyframes, off, 0, segments=[0]).landmarks == ("shape",) * 3


def test_landmarks_from_a_file_are_named_so(keyframes, tmp_path):
    import json

    from facecloud.local.colour import available

    marks = tmp_path / "marks.json"
    nose = keyframes[0].xyz[np.argmin(keyframes[0].xyz[:, 2])].tolist()  # nearest the sensor
    marks.write_text(json.dumps({"keyframes": [{"nose_tip": nose}, {}, {}]}))
    cfg = Config()
    cfg.match.landmarks = str(marks)
    other = "colour" if available() else "shape"
    assert animate(keyframes, cfg, 0, segments=[0]).landmarks == ("file", other, other)
