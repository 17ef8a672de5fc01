"""The data model: immutability, attribute alignment, transforms, conversions."""

from __future__ import annotations

import numpy as np
import pytest

from facecloud import Camera, InputError, PointCloud
from facecloud.cloud import as_rng, median_spacing


def _cloud(rng, n=50):
    xyz = rng.normal(size=(n, 3))
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return PointCloud.from_arrays(xyz, normals, rng.uniform(size=(n, 3)), index=np.arange(n))


def test_arrays_are_read_only_copies(rng):
    xyz = rng.normal(size=(10, 3))
    cloud = PointCloud(xyz)
    xyz[0] = 99.0
    assert cloud.xyz[0, 0] != 99.0
    with pytest.raises(ValueError):
        cloud.xyz[0, 0] = 1.0
    with pytest.raises(TypeError):
        cloud.attributes["x"] = np.zeros(10)  # type: ignore[index]


def test_read_only_arrays_of_another_cloud_are_shared_and_the_rest_copied(rng):
    base = PointCloud(rng.normal(size=(10, 3)), attributes={"w": np.arange(10.0)})
    again = base.replace(normals=np.tile([0.0, 0.0, 1.0], (10, 1)))
    assert again.xyz is base.xyz and again.attributes["w"] is base.attributes["w"]
    for read_only_view in (False, True):
        writable = rng.normal(size=(10, 3))
        given = writable[:]  # a view: read-only, but its base can still be written
        given.flags.writeable = not read_only_view
        cloud = PointCloud(given, attributes={"w": given[:, 0]})
        writable[0, 0] = 99.0
        assert cloud.xyz[0, 0] != 99.0 and cloud.attributes["w"][0] != 99.0


def test_select_keeps_every_attribute_in_step(rng):
    cloud = _cloud(rng)
    kept = np.array([3, 7, 7, 1])
    sub = cloud.select(kept)
    assert np.array_equal(sub.attributes["index"], kept)
    assert np.array_equal(sub.xyz, cloud.xyz[kept])
    assert np.array_equal(sub.normals, cloud.normals[kept])
    assert np.array_equal(sub.colors, cloud.colors[kept])
    mask = np.zeros(len(cloud), bool)
    mask[[2, 5]] = True
    assert np.array_equal(cloud.select(mask).attributes["index"], [2, 5])


def test_wrong_lengths_and_ranges_are_refused(rng):
    with pytest.raises(InputError, match="normals has 4 rows"):
        PointCloud(rng.normal(size=(5, 3)), normals=np.ones((4, 3)))
    with pytest.raises(InputError, match="attribute 'label'"):
        PointCloud.from_arrays(rng.normal(size=(5, 3)), label=np.ones(3))
    with pytest.raises(InputError, match=r"\[0, 1\]"):
        PointCloud(rng.normal(size=(5, 3)), colors=np.full((5, 3), 255.0))
    with pytest.raises(InputError, match=r"shape \(n, 3\)"):
        PointCloud(np.ones((5, 2)))


def test_transform_moves_points_normals_and_camera(rng):
    cloud = _cloud(rng).replace(camera=Camera(500, 500, 100, 100, 200, 200))
    angle = 0.3
    T = np.eye(4)
    T[:3, :3] = [[np.cos(angle), -np.sin(angle), 0], [np.sin(angle), np.cos(angle), 0], [0, 0, 1]]
    T[:3, 3] = [1.0, 2.0, 3.0]
    moved = cloud.transform(T)
    assert np.allclose(moved.xyz, cloud.xyz @ T[:3, :3].T + T[:3, 3])
    assert np.allclose(np.linalg.norm(moved.normals, axis=1), 1.0)
    assert np.allclose(moved.camera.position, [1.0, 2.0, 3.0])
    back = moved.transform(np.linalg.inv(T))
    assert np.allclose(back.xyz, cloud.xyz)
    assert np.allclose(back.camera.T_cloud_camera, np.eye(4))


def test_median_spacing_of_a_grid():
    g = np.stack(np.meshgrid(np.arange(30), np.arange(30)), -1).reshape(-1, 2) * 1.5
    xyz = np.column_stack([g, np.zeros(len(g))])
    assert median_spacing(xyz) == pytest.approx(1.5)
    assert median_spacing(np.vstack([xyz, xyz])) == pytest.approx(1.5)  # duplicates ignored
    with pytest.raises(InputError):
        median_spacing(xyz[:1])
    with pytest.raises(InputError, match="coincide"):
        median_spacing(np.zeros((5, 3)))


def test_median_spacing_from_a_neighbour_graph_equals_the_search(rng):
    from scipy.spatial import cKDTree

    xyz = rng.normal(size=(3000, 3))
    _, graph = cKDTree(xyz).query(xyz, k=16)
    assert median_spacing(xyz, neighbours=graph) == median_spacing(xyz)


def test_surfel_radii_from_a_neighbour_graph_equal_the_search(rng):
    from scipy.spatial import cKDTree

    from facecloud.cloud import surfel_radii

    xyz = rng.normal(size=(3000, 3))
    _, graph = cKDTree(xyz).query(xyz, k=16)
    r = surfel_radii(xyz)
    np.testing.assert_allclose(surfel_radii(xyz, neighbours=graph), r, rtol=1e-12)
    np.testing.assert_allclose(surfel_radii(xyz, neighbours=graph[:, :7]), r, rtol=1e-12)
    assert not np.allclose(surfel_radii(xyz, k=3, neighbours=graph), r)  # k is honoured


def test_rng_is_explicit():
    assert as_rng(3).integers(1 << 30) == as_rng(3).integers(1 << 30)
    gen = np.random.default_rng(1)
    assert as_rng(gen) is gen


def test_open3d_round_trip(rng):
    o3d = pytest.importorskip("open3d")
    del o3d
    cloud = _cloud(rng)
    back = PointCloud.from_open3d(cloud.to_open3d())
    assert np.allclose(back.xyz, cloud.xyz) and np.allclose(back.colors, cloud.colors)


def test_trimesh_round_trip(rng):
    pytest.importorskip("trimesh")
    cloud = _cloud(rng)
    back = PointCloud.from_trimesh(cloud.to_trimesh())
    assert np.allclose(back.xyz, cloud.xyz)
    assert np.abs(back.colors - cloud.colors).max() <= 0.5 / 255 + 1e-9


def test_camera_equality_compares_values():
    a = Camera(500, 500, 100, 100, 200, 200)
    b = Camera(500, 500, 100, 100, 200, 200, T_cloud_camera=np.eye(4))
    assert a == b
    T = np.eye(4)
    T[0, 3] = 1.0
    assert a != a.transformed(T)
    assert a != Camera(501, 500, 100, 100, 200, 200)
