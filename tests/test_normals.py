"""Normals by local plane fitting: accuracy on analytic surfaces, both orientation modes."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.sparse.csgraph import breadth_first_order

from facecloud.cloud import Camera, PointCloud
from facecloud.errors import InputError
from facecloud.normals import (
    _graph,
    _propagated_signs,
    estimate_normals,
    fit_planes,
    orient_normals,
    smallest_eigenvector,
)

SPACING = 1.3  # mm, like our 200x200 face scans
NOISE = 0.15  # mm


def _grid(half: float) -> tuple[np.ndarray, np.ndarray]:
    ax = np.arange(-half, half + 1e-9, SPACING)
    x, y = np.meshgrid(ax, ax)
    return x.ravel(), y.ravel()


def height_surface(name: str):
    """(xyz, true unit normals toward +z) of a surface z = h(x, y), sampled on a grid."""
    if name == "sphere":
        R = 60.0
        x, y = _grid(45.0)
        keep = x**2 + y**2 < (0.8 * R) ** 2
        x, y = x[keep], y[keep]
        z = np.sqrt(R**2 - x**2 - y**2)
        grad = (-x / z, -y / z)
    elif name == "paraboloid":
        a = 80.0
        x, y = _grid(45.0)
        z = -(x**2 + y**2) / (2 * a)
        grad = (-x / a, -y / a)
    elif name == "cylinder":
        R = 50.0
        x, y = _grid(40.0)
        z = np.sqrt(R**2 - x**2)
        grad = (-x / z, np.zeros_like(x))
    elif name == "sine":
        A, L = 8.0, 15.0
        x, y = _grid(45.0)
        z = A * np.sin(x / L) * np.sin(y / L)
        grad = (A / L * np.cos(x / L) * np.sin(y / L), A / L * np.sin(x / L) * np.cos(y / L))
    else:
        raise ValueError(name)
    n = np.column_stack([-grad[0], -grad[1], np.ones_like(x)])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    return np.column_stack([x, y, z]), n


def _noisy(xyz: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return xyz + rng.normal(0.0, NOISE, xyz.shape)


def _angles(est: np.ndarray, true: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    cos = np.einsum("ij,ij->i", est, true)
    return np.degrees(np.arccos(np.clip(np.abs(cos), 0.0, 1.0))), cos


SURFACES = ["sphere", "paraboloid", "cylinder", "sine"]


@pytest.mark.parametrize("name", SURFACES)
def test_normals_toward_viewpoint_match_analytic(name, rng):
    xyz, true = height_surface(name)
    cloud = PointCloud(_noisy(xyz, rng))
    out = estimate_normals(cloud, k=16, orientation="viewpoint", viewpoint=[0, 0, 1000.0])
    ang, cos = _angles(out.normals, true)
    assert np.all(cos > 0), "every normal must face the viewpoint"
    assert np.percentile(ang, 99) < 5.0
    assert np.median(ang) < 2.0
    np.testing.assert_allclose(np.linalg.norm(out.normals, axis=1), 1.0, atol=1e-9)


def test_camera_gives_viewpoint(rng):
    xyz, true = height_surface("sphere")
    # sensor 1 m above the cap, looking down (-z of the cloud): camera z axis = cloud -z
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, 1000.0]
    cam = Camera(500.0, 500.0, 100.0, 100.0, 200, 200, T)
    out = estimate_normals(PointCloud(_noisy(xyz, rng), camera=cam))  # auto -> viewpoint
    _, cos = _angles(out.normals, true)
    assert np.all(cos > 0)


@pytest.mark.parametrize("name", ["sphere", "paraboloid", "cylinder"])
def test_propagated_normals_point_outward(name, rng):
    xyz, true = height_surface(name)
    noisy = _noisy(xyz, rng)
    out = estimate_normals(PointCloud(noisy), orientation="propagate")
    ang, cos = _angles(out.normals, true)
    assert np.all(cos > 0), f"{np.count_nonzero(cos <= 0)} normals point inward"
    assert np.percentile(ang, 99) < 5.0
    # from random signs too, so the test cannot pass by inheriting the PCA sign
    normals, _, nb = fit_planes(noisy, k=16)
    normals *= rng.choice([-1.0, 1.0], len(normals))[:, None]
    _, cos = _angles(orient_normals(noisy, normals, neighbours=nb), true)
    assert np.all(cos > 0)


def test_propagation_consistent_on_sine_bump(rng):
    # a nearly flat sheet has no outside: only ask for one consistent sign
    xyz, true = height_surface("sine")
    normals, _, nb = fit_planes(_noisy(xyz, rng), k=16)
    normals *= rng.choice([-1.0, 1.0], len(normals))[:, None]
    out = orient_normals(xyz, normals, neighbours=nb)
    cos = np.einsum("ij,ij->i", out, true)
    assert np.all(cos > 0) or np.all(cos < 0)


def test_closed_sphere_outward_from_random_signs(rng):
    v = rng.normal(size=(8000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    xyz = 40.0 * v + rng.normal(0.0, NOISE, v.shape)
    normals, _, nb = fit_planes(xyz, k=16)
    normals *= rng.choice([-1.0, 1.0], len(normals))[:, None]
    out = orient_normals(xyz, normals, neighbours=nb)
    assert np.all(np.einsum("ij,ij->i", out, v) > 0)


def test_two_pieces_each_turned_outward(rng):
    v = rng.normal(size=(6000, 3))
    v /= np.linalg.norm(v, axis=1, keepdims=True)
    xyz = np.vstack([30.0 * v[:3000], 30.0 * v[3000:] + [500.0, 0.0, 0.0]])
    out = estimate_normals(PointCloud(xyz), orientation="propagate")
    assert np.all(np.einsum("ij,ij->i", out.normals, v) > 0)


def test_pointer_jumping_equals_sequential_propagation(rng):
    # oracle: the Python loop over BFS order that the vectorised version replaced
    xyz, _ = height_surface("sine")
    normals, _, nb = fit_planes(_noisy(xyz, rng), k=11)
    normals *= rng.choice([-1.0, 1.0], len(normals))[:, None]
    sign, labels = _propagated_signs(normals, nb[:, 1:])
    assert labels.max() == 0
    fast = normals * sign[:, None]
    from scipy.sparse.csgraph import minimum_spanning_tree

    n = len(normals)
    rows = np.repeat(np.arange(n), nb.shape[1] - 1)
    dots = np.abs(np.einsum("ij,ij->i", normals[rows], normals[nb[:, 1:].ravel()]))
    graph = _graph(nb[:, 1:], 1.0 - dots + 1e-6, n)
    mst = minimum_spanning_tree(graph.maximum(graph.T))
    order, pred = breadth_first_order(mst, 0, directed=False, return_predecessors=True)
    slow = normals.copy()
    for node in order[1:]:
        if slow[node] @ slow[pred[node]] < 0:
            slow[node] *= -1
    agree = np.einsum("ij,ij->i", fast, slow)
    assert np.all(agree > 0) or np.all(agree < 0)


def test_smallest_eigenvector_matches_eigh(rng):
    pts = rng.normal(size=(5000, 16, 3)) * [30.0, 20.0, 0.3]
    rot = np.linalg.qr(rng.normal(size=(5000, 3, 3)))[0]
    pts = pts @ rot
    pts -= pts.mean(axis=1, keepdims=True)
    cov = np.matmul(pts.transpose(0, 2, 1), pts)
    w, v = smallest_eigenvector(cov)
    W, V = np.linalg.eigh(cov)
    np.testing.assert_allclose(w, W, rtol=0, atol=1e-9 * W.max())
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", v, V[:, :, 0])), 1.0, atol=1e-9)


def test_smallest_eigenvector_degenerate_inputs():
    w, v = smallest_eigenvector(np.zeros((2, 3, 3)))
    np.testing.assert_array_equal(w, 0.0)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), 1.0)
    w, v = smallest_eigenvector(np.diag([3.0, 1.0, 2.0])[None])
    np.testing.assert_allclose(w, [[1.0, 2.0, 3.0]], atol=1e-12)
    np.testing.assert_allclose(np.abs(v), [[0.0, 1.0, 0.0]], atol=1e-12)


def test_curvature_attribute(rng):
    x, y = _grid(30.0)
    plane = PointCloud(np.column_stack([x, y, np.zeros_like(x)]))
    assert estimate_normals(plane, orientation="none").attributes["curvature"].max() < 1e-12
    curv = []
    for R, n in ((20.0, 2000), (80.0, 32000)):  # same density: the same neighbourhood size
        v = rng.normal(size=(n, 3))
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        out = estimate_normals(PointCloud(R * v), orientation="none")
        c = out.attributes["curvature"]
        assert c.shape == (n,) and np.all((c >= 0) & (c <= 1 / 3))
        curv.append(np.median(c))
    # surface variation grows like (r / R)^2: 16x from R = 80 to R = 20
    assert curv[0] > 8 * curv[1]


def test_bad_orientation_requests():
    cloud = PointCloud(np.random.default_rng(0).normal(size=(50, 3)))
    with pytest.raises(InputError, match="viewpoint"):
        estimate_normals(cloud, orientation="viewpoint")
    with pytest.raises(InputError, match="orientation"):
        estimate_normals(cloud, orientation="sideways")  # type: ignore[arg-type]
    with pytest.raises(InputError, match="at least 3"):
        fit_planes(np.zeros((2, 3)))
    with pytest.raises(InputError, match="rows"):
        orient_normals(np.zeros((5, 3)), np.zeros((4, 3)), viewpoint=[0, 0, 1])


def test_normals_on_synthetic_face_scan():
    from facecloud import synthetic
    from facecloud.preprocess import preprocess

    mesh = synthetic.face_mesh()
    scan, _ = preprocess(synthetic.scan(mesh, rng=3), rng=0)
    T = synthetic.default_face_pose()
    V = mesh.vertices @ T[:3, :3].T + T[:3, 3]  # the scan's camera frame
    a = scan.attributes
    true = synthetic.true_normals(
        V, mesh.triangles, a["face_index"], a["barycentric"], viewpoint=[0, 0, 0]
    )
    ok = ~np.isnan(true[:, 0])
    assert ok.mean() > 0.99  # outliers (face_index -1) were removed by preprocess
    for orientation in ("viewpoint", "propagate"):
        cloud = scan if orientation == "viewpoint" else scan.replace(camera=None)
        est = estimate_normals(cloud, orientation=orientation).normals[ok]
        cos = np.einsum("ij,ij->i", est, true[ok])
        ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
        # measured: every normal on the right side; median 1.5, 90th percentile 3.5 degrees
        assert np.all(cos > 0), orientation
        assert np.median(ang) < 2.5 and np.percentile(ang, 90) < 5.0


def test_real_scans_normals_outward():
    from conftest import DATA, need
    from facecloud import io
    from facecloud.preprocess import preprocess

    # spacetime faces: a mesh's vertices, no camera: propagation must find the outside
    # that the mesh's own (area-weighted, outward-wound) vertex normals show
    trimesh = pytest.importorskip("trimesh")
    mesh = trimesh.load(need(DATA / "spacetime_faces" / "neutral.ply"), process=False)
    cloud = PointCloud(np.asarray(mesh.vertices), attributes={"true": mesh.vertex_normals})
    clean, _ = preprocess(cloud, rng=0)
    assert 0.7 * len(cloud) < len(clean) < len(cloud)
    out = estimate_normals(clean)
    true = clean.attributes["true"]
    cos = np.einsum("ij,ij->i", out.normals, true)
    ang = np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
    # a mesh's own vertex normal can be wrong where its triangles fold: the one such vertex
    # kept (with the border, 6286 points) is at ~90 deg to all 8 neighbours' vertex normals,
    # while the estimate agrees with theirs (0.97-1.00). Judged on the normals that agree
    # with their neighbours' (median cosine > 0.5); measured: all of those on the mesh's
    # side; median 1.5, 90th percentile 5.4 degrees over all points
    from scipy.spatial import cKDTree

    nb = cKDTree(clean.xyz).query(clean.xyz, k=9)[1][:, 1:]
    agree = np.median(np.einsum("ij,ikj->ik", true, true[nb]), axis=1) > 0.5
    assert agree.mean() > 0.995
    assert np.all(cos[agree] > 0)
    assert np.median(ang) < 2.5 and np.percentile(ang, 90) < 8.0
    # a Kinect range image: oriented by its camera
    scan = io.read(need(DATA / "rap3df" / "subject_1NDPQ4Y" / "front_depth.png"))
    clean, _ = preprocess(scan, rng=0)
    assert len(clean) > 0.7 * len(scan)
    out = estimate_normals(clean)
    assert np.all(np.einsum("ij,ij->i", out.normals, -clean.xyz) > 0)
