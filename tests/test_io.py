"""Reading and writing: round trips of every format, real scans, range images."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from conftest import DATA, need
from facecloud.cloud import Camera, PointCloud
from facecloud.errors import FormatError, InputError
from facecloud.io import (
    describe,
    find_siblings,
    from_depth,
    load_ict,
    load_mesh_ply,
    read,
    read_range_image,
    write,
    write_range_image,
)
from facecloud.io.rangeimage import captured_colors

SPACETIME = ["neutral", "smile", "disgust", "surprise"]
RAP = DATA / "rap3df"
F32 = 1e-6  # relative tolerance of float32 storage


def _cloud(rng: np.random.Generator, n: int = 257, camera: bool = True) -> PointCloud:
    xyz = rng.normal(size=(n, 3)) * 50.0 + [0.0, 0.0, 1200.0]
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    colors = rng.integers(0, 256, size=(n, 3)) / 255.0  # exactly representable in uchar
    T = np.eye(4)
    T[:3, 3] = [1.0, -2.0, 3.5]
    cam = Camera(365.5, 365.0, 59.0, 74.5, 119, 149, T) if camera else None
    return PointCloud(
        xyz=xyz,
        normals=normals,
        colors=colors,
        attributes={
            "curvature": rng.random(n),  # float64
            "pixel": rng.integers(0, 149, size=(n, 2)).astype(np.int32),
            "label": rng.random(n) > 0.5,  # bool
            "index": np.arange(n, dtype=np.int64),
            "weight": rng.random(n).astype(np.float32),
            "frame": rng.normal(size=(n, 3, 3)),  # > 2-d
        },
        camera=cam,
    )


def _assert_same(a: PointCloud, b: PointCloud, exact: bool) -> None:
    assert len(a) == len(b)
    tol = 0.0 if exact else F32
    np.testing.assert_allclose(b.xyz, a.xyz, rtol=tol, atol=0)
    np.testing.assert_allclose(b.normals, a.normals, rtol=0, atol=0 if exact else 1e-7)
    np.testing.assert_allclose(b.colors, a.colors, rtol=0, atol=1e-12)
    assert list(b.attributes) == list(a.attributes)
    for k, v in a.attributes.items():
        assert b.attributes[k].dtype == v.dtype, k
        assert b.attributes[k].shape == v.shape, k
        np.testing.assert_array_equal(b.attributes[k], v, err_msg=k)
    assert (a.camera is None) == (b.camera is None)
    if a.camera is not None:
        for f in ("fx", "fy", "cx", "cy", "width", "height"):
            assert getattr(b.camera, f) == getattr(a.camera, f)
        np.testing.assert_array_equal(b.camera.T_cloud_camera, a.camera.T_cloud_camera)


@pytest.mark.parametrize(
    ("name", "binary", "exact"),
    [
        ("c.ply", True, False),
        ("c.ply", False, False),
        ("c.pcd", True, False),
        ("c.npz", True, True),
    ],
)
def test_round_trip_keeps_every_attribute(tmp_path: Path, rng, name, binary, exact) -> None:
    cloud = _cloud(rng)
    path = tmp_path / name
    write(cloud, path, binary=binary)
    _assert_same(cloud, read(path), exact)
    # nothing but the file itself is left behind (atomic write)
    assert [p.name for p in tmp_path.iterdir()] == [name]


def test_ascii_pcd_round_trip(tmp_path: Path, rng) -> None:
    cloud = _cloud(rng, camera=False)
    cloud = cloud.replace(attributes={k: cloud.attributes[k] for k in ("pixel", "index", "label")})
    write(cloud, tmp_path / "a.pcd", binary=False)
    assert b"DATA ascii" in (tmp_path / "a.pcd").read_bytes()
    back = read(tmp_path / "a.pcd")
    np.testing.assert_allclose(back.xyz, cloud.xyz, rtol=F32)
    np.testing.assert_array_equal(back.colors, cloud.colors)
    for k in ("pixel", "index", "label"):
        np.testing.assert_array_equal(back.attributes[k], cloud.attributes[k])


@pytest.mark.parametrize("columns", ["xyz", "xyzn", "xyzrgb", "xyznrgb"])
def test_xyz_text_round_trip(tmp_path: Path, rng, columns: str) -> None:
    full = _cloud(rng, camera=False)
    cloud = PointCloud(
        xyz=full.xyz,
        normals=full.normals if "n" in columns else None,
        colors=full.colors if "rgb" in columns else None,
    )
    write(cloud, tmp_path / "c.xyz")
    back = read(tmp_path / "c.xyz")  # layout guessed, not told
    np.testing.assert_allclose(back.xyz, cloud.xyz, rtol=1e-8)
    assert (back.normals is None) == (cloud.normals is None)
    assert (back.colors is None) == (cloud.colors is None)
    if cloud.normals is not None:
        np.testing.assert_allclose(back.normals, cloud.normals, atol=1e-8)
    if cloud.colors is not None:
        np.testing.assert_allclose(back.colors, cloud.colors, atol=1e-12)


def test_xyz_columns_decision(tmp_path: Path) -> None:
    # rgb then normals (CloudCompare order), with a header line and commas
    p = tmp_path / "cc.txt"
    p.write_text("//X,Y,Z,R,G,B,Nx,Ny,Nz\n1,2,3,255,0,10,0,0,1\n4,5,6,0,128,0,1,0,0\n")
    c = read(p)
    np.testing.assert_allclose(c.colors[0], [1.0, 0.0, 10 / 255])
    np.testing.assert_allclose(c.normals[1], [1.0, 0.0, 0.0])
    # unit-length extra columns are normals, unless told otherwise
    p2 = tmp_path / "n.xyz"
    p2.write_text("0 0 0 0 0 1\n1 1 1 0.6 0.8 0\n")
    assert read(p2).normals is not None
    assert read(p2, columns="xyzrgb").colors is not None
    with pytest.raises(FormatError, match=r"n\.xyz.*columns"):
        read(p2, columns="xyznrgb")


def test_text_wrong_column_count(tmp_path: Path) -> None:
    p = tmp_path / "four.xyz"
    p.write_text("1 2 3 4\n5 6 7 8\n")
    with pytest.raises(FormatError, match=r"four\.xyz.*3 \(xyz\)"):
        read(p)
    p.write_text("1 2 3\n4 5\n")
    with pytest.raises(FormatError, match=r"four\.xyz"):
        read(p)


def test_npy_arrays(tmp_path: Path, rng) -> None:
    xyz = rng.normal(size=(50, 3))
    np.save(tmp_path / "a.npy", xyz)
    np.testing.assert_array_equal(read(tmp_path / "a.npy").xyz, xyz)
    rgb = rng.random((50, 3)) * 0.5
    np.save(tmp_path / "b.npy", np.hstack([xyz, rgb]))
    np.testing.assert_allclose(read(tmp_path / "b.npy").colors, rgb)
    np.save(tmp_path / "depth.npy", rng.random((8, 10)))
    with pytest.raises(FormatError, match="range_image=True"):
        read(tmp_path / "depth.npy")
    cam = Camera(10.0, 10.0, 4.5, 3.5, 10, 8)
    c = read(tmp_path / "depth.npy", range_image=True, intrinsics=cam)
    assert len(c) == 80
    assert c.camera == cam


def test_obj_vertices_with_and_without_colour(tmp_path: Path) -> None:
    p = tmp_path / "m.obj"
    p.write_text("# mesh\nv 1 2 3\nv 4 5 6\nvn 0 0 1\nvt 0.5 0.5\nf 1 2 1\n")
    np.testing.assert_array_equal(read(p).xyz, [[1, 2, 3], [4, 5, 6]])
    p.write_text("v 1 2 3 1 0 0.5\nv 4 5 6 0 1 0\n")
    np.testing.assert_allclose(read(p).colors, [[1, 0, 0.5], [0, 1, 0]])


def test_ply_property_types_and_colours(tmp_path: Path) -> None:
    """double coordinates, big-endian, uchar colours, extra properties, mesh faces."""
    import plyfile

    v = np.zeros(3, dtype=[("x", ">f8"), ("y", ">f8"), ("z", ">f8"), ("red", "u1"), ("green", "u1"),
                           ("blue", "u1"), ("quality", ">f4"), ("nx", ">f4"), ("ny", ">f4"), ("nz", ">f4")])  # fmt: skip
    v["x"] = [1.0 + 1e-12, 2.0, 3.0]
    v["red"] = [255, 0, 51]
    v["quality"] = [0.5, 1.5, 2.5]
    v["nz"] = 1.0
    faces = np.array([([0, 1, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    ply = plyfile.PlyData(
        [plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(faces, "face")],
        byte_order=">",
    )
    ply.write(str(tmp_path / "be.ply"))
    c = read(tmp_path / "be.ply")
    assert c.xyz[0, 0] == 1.0 + 1e-12  # double kept double
    np.testing.assert_allclose(c.colors[:, 0], [1.0, 0.0, 0.2])
    np.testing.assert_array_equal(c.attributes["quality"], [0.5, 1.5, 2.5])
    np.testing.assert_array_equal(c.normals[:, 2], 1.0)


def test_write_picks_double_when_float_would_lose_precision(tmp_path: Path, rng) -> None:
    near = PointCloud(xyz=rng.random((20, 3)) * 100.0)
    far = PointCloud(xyz=rng.random((20, 3)) + 1e6)  # 1 km offset, 1 unit extent
    write(near, tmp_path / "near.ply")
    write(far, tmp_path / "far.ply")
    assert b"property float x" in (tmp_path / "near.ply").read_bytes()[:300]
    assert b"property double x" in (tmp_path / "far.ply").read_bytes()[:300]
    np.testing.assert_array_equal(read(tmp_path / "far.ply").xyz, far.xyz)


@pytest.mark.parametrize("name", SPACETIME)
def test_spacetime_faces_read_and_round_trip(tmp_path: Path, name: str) -> None:
    path = need(DATA / "spacetime_faces" / f"{name}.ply")
    cloud = read(path)
    assert len(cloud) == 7118
    assert cloud.xyz[:, 2].min() > 1150 and cloud.xyz[:, 2].max() < 1400  # mm, capture frame
    # the first vertex as written in the ascii file, as the declared ``float``
    first = path.read_text().split("end_header\n", 1)[1].split("\n", 1)[0]
    np.testing.assert_array_equal(cloud.xyz[0], np.array(first.split(), dtype=np.float32))
    for binary in (True, False):
        write(cloud, tmp_path / "out.ply", binary=binary)
        np.testing.assert_array_equal(
            read(tmp_path / "out.ply").xyz, cloud.xyz
        )  # float in, float out


def test_spacetime_faces_share_vertex_order() -> None:
    a = read(need(DATA / "spacetime_faces" / "neutral.ply"))
    b = read(need(DATA / "spacetime_faces" / "smile.ply"))
    moved = np.linalg.norm(a.xyz - b.xyz, axis=1)
    assert len(a) == len(b)
    assert np.median(moved) < 10.0  # same skin point, small expression motion (mm)


def _rap_captures() -> list[Path]:
    return sorted(RAP.glob("*/*_depth.png")) if RAP.exists() else []


def test_rap3df_front_found_by_name() -> None:
    depth = need(RAP / "subject_1NDPQ4Y" / "front_depth.png")
    color, intr = find_siblings(depth)
    assert color is not None and color.name == "front_color.png"
    assert intr is not None and intr.name == "front_intrinsics.json"
    cloud = read(depth)
    assert cloud.camera is not None and cloud.colors is not None
    assert set(cloud.attributes) == {"pixel", "unseen_colour"}


@pytest.mark.parametrize(
    "depth_path", _rap_captures() or [RAP / "missing_depth.png"], ids=lambda p: p.stem
)
def test_rap3df_range_images(depth_path: Path) -> None:
    need(depth_path)
    cloud = read(depth_path)
    raw = iio.imread(depth_path)
    spec = json.loads(
        depth_path.with_name(depth_path.name.replace("_depth.png", "_intrinsics.json")).read_text()
    )
    h, w = raw.shape
    assert (cloud.camera.width, cloud.camera.height) == (w, h)
    assert len(cloud) == int((raw > 0).sum())
    assert 0.2 * h * w < len(cloud) < h * w  # a face crop: mostly valid, some holes
    assert cloud.xyz[:, 2].min() > 500.0 and cloud.xyz[:, 2].max() < 2000.0  # mm from a Kinect
    assert cloud.colors.std(axis=0).min() > 0.02  # a real colour image, not a constant
    # the pixel attribute backprojects to the point, with the file's intrinsics
    r, c = cloud.attributes["pixel"].T
    z = raw[r, c].astype(float)
    np.testing.assert_allclose(cloud.xyz[:, 2], z)
    np.testing.assert_allclose(cloud.xyz[:, 0], (c - spec["cx"]) * z / spec["fx"])
    np.testing.assert_allclose(cloud.xyz[:, 1], (r - spec["cy"]) * z / spec["fy"])
    rgb = iio.imread(depth_path.with_name(depth_path.name.replace("_depth", "_color")))
    np.testing.assert_allclose(captured_colors(cloud), rgb[r, c, :3] / 255.0)
    unseen = cloud.attributes["unseen_colour"]  # black in the file, filled in the cloud
    assert not rgb[r[unseen], c[unseen], :3].any() and cloud.colors[unseen].any(axis=1).all()
    np.testing.assert_allclose(cloud.colors[~unseen], rgb[r[~unseen], c[~unseen], :3] / 255.0)


def test_scan_descriptor_json_and_toml(tmp_path: Path) -> None:
    depth = need(RAP / "subject_1NDPQ4Y" / "front_depth.png")
    ref = read(depth)
    folder = depth.parent
    (tmp_path / "scan.json").write_text(
        json.dumps(
            {
                "depth": str(depth),
                "color": str(folder / "front_color.png"),
                "intrinsics": str(folder / "front_intrinsics.json"),
            }
        )
    )
    np.testing.assert_array_equal(read(tmp_path / "scan.json").xyz, ref.xyz)
    # toml, relative paths, inline intrinsics, depth in metres
    iio.imwrite(tmp_path / "d.tif", iio.imread(depth).astype(np.float32) / 1000.0)
    (tmp_path / "scan.toml").write_text(
        'depth = "d.tif"\ndepth_scale = 1000.0\n[intrinsics]\nfx = 365.5\nfy = 365.5\ncx = 59.0\ncy = 74.0\n'
    )
    c = read(tmp_path / "scan.toml")
    assert c.colors is None
    np.testing.assert_allclose(c.xyz, ref.xyz, rtol=1e-6)
    (tmp_path / "bad.json").write_text('{"fx": 1}')
    with pytest.raises(InputError, match=r"bad\.json.*depth"):
        read(tmp_path / "bad.json")


def test_from_depth_backprojects_and_moves_to_cloud_frame() -> None:
    depth = np.array([[0.0, 1000.0], [np.nan, 2000.0]])
    T = np.eye(4)
    T[:3, 3] = [0.0, 0.0, -1000.0]
    cam = Camera(100.0, 200.0, 0.5, 0.5, 2, 2, T)
    color = np.array([[[0, 0, 0], [255, 0, 0]], [[0, 0, 0], [0, 0, 255]]], dtype=np.uint8)
    c = from_depth(depth, cam, color)
    np.testing.assert_array_equal(c.attributes["pixel"], [[0, 1], [1, 1]])
    np.testing.assert_allclose(c.xyz, [[5.0, -2.5, 0.0], [10.0, 5.0, 1000.0]])
    np.testing.assert_allclose(c.colors, [[1, 0, 0], [0, 0, 1]])
    with pytest.raises(InputError, match="3x2"):
        from_depth(depth, cam, np.zeros((2, 3, 3)))
    with pytest.raises(InputError, match="intrinsics"):
        from_depth(np.ones((3, 3)), cam)


def test_colour_the_sensor_did_not_see_takes_its_neighbours_and_black_surfaces_stay() -> None:
    """A black strip beside a depth step amid lit skin (what a colour camera beside the depth
    camera cannot see) takes the nearest seen colour, even 12 pixels wide (passes); a dark
    surface (a beard: black among dark pixels) stays black; the histogram test and the face
    mesh see the colours as captured."""
    from facecloud.registration.result import colour_distance

    h, w = 40, 60
    color = np.zeros((h, w, 3), dtype=np.uint8)
    color[:, :] = (200, 150, 120)  # skin
    color[:, 20:32] = 0  # the unseen strip, 12 px wide
    color[25:, 40:] = (30, 25, 20)  # a dark beard ...
    color[30:38, 45:55] = 0  # ... with black in it
    cam = Camera(50.0, 50.0, w / 2, h / 2, w, h)
    c = from_depth(np.full((h, w), 800.0), cam, color)
    unseen = c.attributes["unseen_colour"].reshape(h, w)
    strip = np.zeros((h, w), dtype=bool)
    strip[:, 20:32] = True
    np.testing.assert_array_equal(unseen, strip)
    filled = c.colors.reshape(h, w, 3)
    np.testing.assert_allclose(filled[:, 20:32], np.broadcast_to([200, 150, 120], (h, 12, 3)) / 255)
    np.testing.assert_array_equal(filled[30:38, 45:55], 0.0)  # the beard's black stays
    as_captured = captured_colors(c)
    np.testing.assert_allclose(as_captured.reshape(h, w, 3), color / 255.0)
    assert colour_distance(as_captured, color.reshape(-1, 3) / 255.0) == 0.0
    grey = from_depth(np.full((h, w), 800.0), cam)  # no colour: nothing to fill
    assert grey.colors is None and "unseen_colour" not in grey.attributes


def test_open3d_intrinsics_layout(tmp_path: Path) -> None:
    d = np.full((4, 6), 500, dtype=np.uint16)
    iio.imwrite(tmp_path / "s_depth.png", d)
    (tmp_path / "s_intrinsics.json").write_text(
        json.dumps({"width": 6, "height": 4, "intrinsic_matrix": [50, 0, 0, 0, 60, 0, 2.5, 1.5, 1]})
    )
    c = read(tmp_path / "s_depth.png")
    assert (c.camera.fx, c.camera.fy, c.camera.cx, c.camera.cy) == (50, 60, 2.5, 1.5)
    assert c.colors is None and len(c) == 24


def test_nan_points_dropped_with_warning(tmp_path: Path) -> None:
    p = tmp_path / "n.xyz"
    p.write_text("1 2 3\nnan 0 0\n4 5 inf\n7 8 9\n")
    with pytest.warns(UserWarning, match=r"n\.xyz.*dropped 2 of 4"):
        c = read(p)
    np.testing.assert_array_equal(c.xyz, [[1, 2, 3], [7, 8, 9]])


def test_organised_pcd_gets_pixel_grid(tmp_path: Path) -> None:
    body = "\n".join(f"{x} {y} 1.0" for y in range(2) for x in range(3))
    header = "VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 3\nHEIGHT 2\nPOINTS 6\nDATA ascii\n"
    (tmp_path / "o.pcd").write_text(header + body + "\n")
    c = read(tmp_path / "o.pcd")
    np.testing.assert_array_equal(
        c.attributes["pixel"], [[0, 0], [0, 1], [0, 2], [1, 0], [1, 1], [1, 2]]
    )


def test_pcd_binary_compressed_and_packed_rgb(tmp_path: Path, rng) -> None:
    from pypcd4 import pypcd4

    xyz = rng.random((100, 3)).astype(np.float32)
    rgb = rng.integers(0, 256, size=(100, 3))
    packed = pypcd4.PointCloud.encode_rgb(rgb)
    pc = pypcd4.PointCloud.from_xyzrgb_points(np.column_stack([xyz, packed]))
    pc.save(tmp_path / "c.pcd", encoding=pypcd4.Encoding.BINARY_COMPRESSED)
    c = read(tmp_path / "c.pcd")
    np.testing.assert_array_equal(c.xyz, xyz)
    np.testing.assert_allclose(c.colors, rgb / 255.0)


def test_describe_reports_what_is_there(rng) -> None:
    cloud = _cloud(rng)
    d = describe(cloud, "x.ply")
    json.dumps(d)  # JSON-ready
    assert d["file"] == "x.ply" and d["points"] == len(cloud)
    np.testing.assert_allclose(d["bounds"]["min"], cloud.xyz.min(axis=0))
    np.testing.assert_allclose(d["bounds"]["max"], cloud.xyz.max(axis=0))
    assert d["normals"] and d["colors"]
    assert d["attributes"]["pixel"] == {"dtype": "int32", "shape": [2]}
    assert d["camera"]["fx"] == 365.5
    assert d["median_spacing"] > 0
    bare = describe(PointCloud(xyz=[[0.0, 0, 0]]))
    assert bare["median_spacing"] is None and bare["camera"] is None and not bare["normals"]


def test_xyz_write_warns_about_what_it_drops(tmp_path: Path, rng) -> None:
    with pytest.warns(UserWarning, match=r"c\.xyz.*pixel.*camera"):
        write(_cloud(rng), tmp_path / "c.xyz")
    assert len(read(tmp_path / "c.xyz")) == 257


def test_write_unknown_extension(tmp_path: Path, rng) -> None:
    with pytest.raises(InputError, match=r"c\.obj.*supported"):
        write(_cloud(rng), tmp_path / "c.obj")
    assert not list(tmp_path.iterdir())


def test_failed_write_leaves_nothing(tmp_path: Path, rng) -> None:
    cloud = PointCloud(xyz=rng.random((5, 3)), attributes={"has space": np.zeros(5)})
    with pytest.raises(InputError):
        write(cloud, tmp_path / "c.ply")
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert not list(tmp_path.iterdir())


def test_other_readers_open_our_files(tmp_path: Path, rng) -> None:
    """trimesh (and Open3D, when installed) read what write() makes: same points and colours."""
    trimesh = pytest.importorskip("trimesh")
    cloud = _cloud(rng)
    for binary in (True, False):
        write(cloud, tmp_path / "c.ply", binary=binary)
        t = trimesh.load(tmp_path / "c.ply", process=False)
        np.testing.assert_allclose(t.vertices, cloud.xyz, rtol=F32)
        np.testing.assert_allclose(t.colors[:, :3] / 255.0, cloud.colors)
    try:
        import open3d as o3d
    except ImportError:
        return
    for name, binary in [("c.ply", True), ("c.pcd", True), ("a.pcd", False)]:
        write(cloud, tmp_path / name, binary=binary)
        pc = o3d.io.read_point_cloud(str(tmp_path / name))
        np.testing.assert_allclose(np.asarray(pc.points), cloud.xyz, rtol=F32)
        np.testing.assert_allclose(np.asarray(pc.colors), cloud.colors, atol=1e-12)
        np.testing.assert_allclose(np.asarray(pc.normals), cloud.normals, atol=1e-6)


def test_binary_ply_writer_matches_plyfile_byte_for_byte(tmp_path: Path, rng) -> None:
    """Our one-write binary PLY writer gives the bytes plyfile writes for the same table and header.

    (ascii frames print floats more briefly than plyfile; the round-trip tests cover them.)
    """
    binary = True
    import io

    import plyfile

    n = 257
    cloud = PointCloud(
        xyz=rng.normal(0, 50, (n, 3)),
        normals=rng.normal(0, 1, (n, 3)),
        colors=rng.uniform(0, 1, (n, 3)),
        attributes={"label": rng.integers(0, 9, n).astype(np.int32), "q": rng.uniform(0, 1, n)},
    )
    ours = tmp_path / "ours.ply"
    write(cloud, ours, binary=binary)
    data = ours.read_bytes()
    back = plyfile.PlyData.read(str(ours))  # plyfile parses it: same table, header comments
    buf = io.BytesIO()
    plyfile.PlyData(
        [plyfile.PlyElement.describe(back["vertex"].data, "vertex")],
        text=not binary,
        byte_order="<",
        comments=list(back.comments),
    ).write(buf)
    assert data == buf.getvalue()


def test_ply_writer_refuses_a_non_ascii_attribute_name(tmp_path: Path, rng) -> None:
    cloud = PointCloud(xyz=rng.normal(0, 1, (5, 3)), attributes={"größe": np.arange(5.0)})
    with pytest.raises(InputError, match="not ASCII"):
        write(cloud, tmp_path / "bad.ply")
    assert not (tmp_path / "bad.ply").exists()


# -- the range-image writer ----------------------------------------------------------


def _depth_scan(rng: np.random.Generator, T: np.ndarray | None = None) -> PointCloud:
    """A 7 x 9 range scan with holes, sub-millimetre depths and colours, camera pose ``T``."""
    depth = rng.uniform(900.0, 1100.0, (7, 9))
    depth[rng.random((7, 9)) < 0.3] = 0.0
    color = rng.integers(0, 256, (7, 9, 3)).astype(np.uint8)
    cam = Camera(50.0, 52.0, 4.0, 3.0, 9, 7, np.eye(4) if T is None else T)
    return from_depth(depth, cam, color)


def test_range_image_writer_round_trip(tmp_path: Path, rng) -> None:
    scan = _depth_scan(rng)
    depth_path = write_range_image(scan, tmp_path / "front_depth.tiff")
    assert depth_path == tmp_path / "front_depth.tiff"
    assert find_siblings(depth_path) == (
        tmp_path / "front_color.png",
        tmp_path / "front_intrinsics.json",
    )
    back = read_range_image(depth_path)
    np.testing.assert_array_equal(back.attributes["pixel"], scan.attributes["pixel"])
    np.testing.assert_allclose(back.xyz, scan.xyz, rtol=F32, atol=0)  # float32 depth
    np.testing.assert_array_equal(back.colors, scan.colors)  # 8-bit colours survive exactly
    assert back.camera == scan.camera
    # a cloud whose camera has moved: the depth written is z in the camera frame
    T = np.eye(4)
    T[:3, :3] = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
    T[:3, 3] = [10.0, -20.0, 300.0]
    moved = _depth_scan(np.random.default_rng(7), T)
    write_range_image(moved, tmp_path / "moved_depth.tif")
    again = read_range_image(tmp_path / "moved_depth.tif")
    still = _depth_scan(np.random.default_rng(7))
    np.testing.assert_allclose(again.xyz, still.xyz, rtol=F32, atol=1e-9)


def test_range_image_writer_refuses_what_it_cannot_write(tmp_path: Path, rng) -> None:
    scan = _depth_scan(rng)
    out = tmp_path / "scan_depth.tiff"
    with pytest.raises(InputError, match=r"scan_depth\.tiff: .*camera and a pixel"):
        write_range_image(scan.replace(camera=None), out)
    with pytest.raises(InputError, match="pixel"):
        write_range_image(PointCloud(xyz=scan.xyz, camera=scan.camera), out)
    far = dict(scan.attributes, pixel=scan.attributes["pixel"] + np.int32(5))
    with pytest.raises(InputError, match="outside the camera's 9x7 image"):
        write_range_image(PointCloud(xyz=scan.xyz, attributes=far, camera=scan.camera), out)
    with pytest.raises(InputError, match=r"scan_depth\.png: .*TIFF"):
        write_range_image(scan, tmp_path / "scan_depth.png")
    assert list(tmp_path.iterdir()) == []


# -- triangle meshes -----------------------------------------------------------------


def test_mesh_ply_reader_keeps_triangles_and_names_bad_files(tmp_path: Path) -> None:
    import plyfile

    v = np.zeros(4, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    v["x"] = [0.0, 1.0, 0.0, 1.0]
    v["y"] = [0.0, 0.0, 1.0, 1.0]
    tri = np.array([([0, 1, 2],), ([1, 3, 2],)], dtype=[("vertex_indices", "i4", (3,))])
    plyfile.PlyData(
        [plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(tri, "face")]
    ).write(str(tmp_path / "mesh.ply"))
    V, F = load_mesh_ply(tmp_path / "mesh.ply")
    assert V.dtype == np.float64 and F.dtype == np.int64
    np.testing.assert_array_equal(V[:, 0], [0.0, 1.0, 0.0, 1.0])
    np.testing.assert_array_equal(F, [[0, 1, 2], [1, 3, 2]])
    quad = np.array([([0, 1, 3, 2],)], dtype=[("vertex_indices", "i4", (4,))])
    plyfile.PlyData(
        [plyfile.PlyElement.describe(v, "vertex"), plyfile.PlyElement.describe(quad, "face")]
    ).write(str(tmp_path / "quad.ply"))
    with pytest.raises(FormatError, match=r"quad\.ply: faces must be triangles"):
        load_mesh_ply(tmp_path / "quad.ply")
    write(PointCloud(xyz=np.zeros((3, 3))), tmp_path / "cloud.ply")  # vertices, no faces
    with pytest.raises(FormatError, match=r"cloud\.ply: not a readable triangle-mesh PLY"):
        load_mesh_ply(tmp_path / "cloud.ply")


def test_ict_reader_scales_cm_to_mm_and_picks_expressions(tmp_path: Path) -> None:
    path = tmp_path / "ict.npz"
    neutral = np.arange(9.0).reshape(3, 3)
    np.savez(
        path,
        triangles=np.array([[0, 1, 2]], np.int32),
        neutral=neutral,
        expressions=np.stack([neutral + 1.0, neutral + 2.0]),
        expression_names=np.array(["jawOpen", "mouthSmile_L"]),
    )
    V, F = load_ict(path)
    np.testing.assert_array_equal(V, 10.0 * neutral)
    assert F.dtype == np.int64 and F.tolist() == [[0, 1, 2]]
    np.testing.assert_array_equal(load_ict(path, "mouthSmile_L")[0], 10.0 * (neutral + 2.0))
    np.testing.assert_array_equal(load_ict(path, 0)[0], 10.0 * (neutral + 1.0))
    with pytest.raises(InputError, match="grin"):
        load_ict(path, "grin")
    np.savez(tmp_path / "other.npz", points=neutral)
    with pytest.raises(FormatError, match=r"other\.npz: not an ICT face-region npz"):
        load_ict(tmp_path / "other.npz")
