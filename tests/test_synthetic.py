"""Synthetic faces, the virtual range scanner and scan pairs against their ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from conftest import DATA, need
from facecloud import synthetic as syn
from facecloud.errors import InputError
from facecloud.io import load_ict, load_mesh_ply
from facecloud.synthetic.shape import X_EYE, Y_EYE

RES = 120  # a coarser face keeps the suite fast; the code paths are the same


@pytest.fixture(scope="module")
def faces() -> dict[str, syn.FaceMesh]:
    return {name: syn.face_mesh(name, resolution=RES) for name in syn.EXPRESSIONS}


def _lm(mesh: syn.FaceMesh, name: str) -> np.ndarray:
    return mesh.vertices[mesh.landmarks[name]]


# -- the face ---------------------------------------------------------------------


def test_topology_is_shared_across_expressions(faces):
    ref = faces["neutral"]
    for mesh in faces.values():
        assert mesh.vertices.shape == ref.vertices.shape
        assert np.array_equal(mesh.triangles, ref.triangles)
        assert np.array_equal(mesh.colors, ref.colors)
        assert dict(mesh.landmarks) == dict(ref.landmarks)
    assert not np.allclose(faces["smile"].vertices, ref.vertices)


def test_face_size_and_landmarks(faces):
    m = faces["neutral"]
    skin = m.vertices[m.part == 0]
    height, width = np.ptp(skin[:, 1]), np.ptp(skin[:, 0])
    assert 170 < height < 200 and 125 < width < 150
    assert m.triangles.min() >= 0 and m.triangles.max() < len(m.vertices)
    assert m.colors.min() >= 0 and m.colors.max() <= 1
    for name in (
        "eye_left_inner",
        "eye_left_outer",
        "eye_right_inner",
        "eye_right_outer",
        "mouth_left",
        "mouth_right",
        "nose_tip",
        "chin",
    ):
        assert name in m.landmarks
    # the subject's left is +x; inner corners are nearer the midline than outer ones
    assert _lm(m, "eye_left_outer")[0] > _lm(m, "eye_left_inner")[0] > 0
    assert _lm(m, "eye_right_outer")[0] < _lm(m, "eye_right_inner")[0] < 0
    assert _lm(m, "mouth_left")[0] > 0 > _lm(m, "mouth_right")[0]
    # the nose tip is the most forward skin point
    assert _lm(m, "nose_tip")[2] > np.percentile(skin[:, 2], 99.9) - 1.0
    assert (
        _lm(m, "chin")[1]
        < _lm(m, "mouth_left")[1]
        < _lm(m, "nose_tip")[1]
        < _lm(m, "eye_left_inner")[1]
    )


def test_default_resolution_size_and_outward_normals():
    m = syn.face_mesh()
    assert 20_000 <= len(m.vertices) <= 60_000
    v, t = m.vertices, m.triangles
    n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
    skin = m.part[t[:, 0]] == 0
    # skin triangles face the viewer (+z) far more often than not
    assert np.mean(n[skin, 2] > 0) > 0.97


def _edge_neighbours(tri: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairs of triangles sharing an edge."""
    e = np.sort(np.concatenate([tri[:, [0, 1]], tri[:, [1, 2]], tri[:, [2, 0]]]), axis=1)
    f = np.tile(np.arange(len(tri)), 3)
    o = np.lexsort((e[:, 1], e[:, 0]))
    e, f = e[o], f[o]
    same = np.all(e[1:] == e[:-1], axis=1)
    return f[:-1][same], f[1:][same]


def test_no_expression_folds_the_skin(faces):
    extreme = syn.face_mesh(syn.Expression(1, 1, 1, 1, 1, 1), resolution=RES)
    t = extreme.triangles
    skin = extreme.part[t[:, 0]] == 0
    a, b = _edge_neighbours(t)
    ab = skin[a] & skin[b]
    a, b = a[ab], b[ab]
    for mesh in [*faces.values(), extreme]:
        v = mesh.vertices
        n = np.cross(v[t[:, 1]] - v[t[:, 0]], v[t[:, 2]] - v[t[:, 0]])
        n /= np.linalg.norm(n, axis=1, keepdims=True)
        # no fold: neighbouring skin triangles never turn more than 90 degrees to each other
        assert np.einsum("ij,ij->i", n[a], n[b]).min() > 0.0, mesh.expression
        # and nearly all still face the viewer (the open jaw turns the chin's underside down)
        assert np.mean(n[skin, 2] > 0) > 0.995, mesh.expression


def test_jaw_open_moves_chin_down_and_leaves_forehead(faces):
    n, j = faces["neutral"], faces["jaw_open"]
    assert _lm(n, "chin")[1] - _lm(j, "chin")[1] > 10.0
    d = np.linalg.norm(j.vertices - n.vertices, axis=1)
    forehead = (n.part == 0) & (n.vertices[:, 1] > 40)
    assert d[forehead].max() < 0.1
    # the lips separate: a gap of more than 10 mm between the lip centres
    gap = _lm(j, "upper_lip")[1] - _lm(j, "lower_lip")[1]
    assert gap > (_lm(n, "upper_lip")[1] - _lm(n, "lower_lip")[1]) + 10.0


def test_smile_moves_mouth_corners_up_and_outward(faces):
    n, s = faces["neutral"], faces["smile"]
    for name, sign in (("mouth_left", 1), ("mouth_right", -1)):
        d = _lm(s, name) - _lm(n, name)
        assert d[1] > 2.0  # up
        assert sign * d[0] > 2.0  # outward
    assert np.abs(_lm(s, "forehead") - _lm(n, "forehead")).max() < 0.1


def test_brow_raise_and_eye_close_move_their_regions(faces):
    n, b, e = faces["neutral"], faces["brow_raise"], faces["eye_close"]
    skin = n.part == 0
    brow = skin & (np.abs(np.abs(n.vertices[:, 0]) - 30) < 8) & (np.abs(n.vertices[:, 1] - 28) < 3)
    assert (b.vertices[brow, 1] - n.vertices[brow, 1]).mean() > 4.0
    chin = skin & (n.vertices[:, 1] < -75)
    assert np.abs(b.vertices[chin] - n.vertices[chin]).max() < 0.1
    # closing the eyes moves the lids (near the eye centres) and nothing below the nose
    lid = (
        skin
        & (np.abs(np.abs(n.vertices[:, 0]) - X_EYE) < 4)
        & (np.abs(n.vertices[:, 1] - Y_EYE) < 6)
    )
    assert np.abs(e.vertices[lid, 1] - n.vertices[lid, 1]).max() > 3.0
    low = skin & (n.vertices[:, 1] < -40)
    assert np.abs(e.vertices[low] - n.vertices[low]).max() < 1e-9


def test_pucker_and_frown_move_their_regions(faces):
    n, p, f = faces["neutral"], faces["pucker"], faces["frown"]
    assert _lm(p, "upper_lip")[2] - _lm(n, "upper_lip")[2] > 3.0  # lips forward
    assert _lm(p, "mouth_left")[0] < _lm(n, "mouth_left")[0] - 2.0  # corners inward
    assert _lm(p, "mouth_right")[0] > _lm(n, "mouth_right")[0] + 2.0
    skin = n.part == 0
    inner_brow = (
        skin & (np.abs(np.abs(n.vertices[:, 0]) - 18) < 4) & (np.abs(n.vertices[:, 1] - 28) < 3)
    )
    assert (f.vertices[inner_brow, 1] - n.vertices[inner_brow, 1]).mean() < -1.5
    assert _lm(f, "mouth_left")[1] < _lm(n, "mouth_left")[1] - 2.0
    # sideways motion is mirror-symmetric: nothing crosses the midline
    mid = skin & (np.abs(n.vertices[:, 0]) < 1e-9)
    for mesh in faces.values():
        assert np.abs(mesh.vertices[mid, 0]).max() < 1e-9


def test_mesh_arrays_are_read_only(faces):
    m = faces["neutral"]
    for arr in (m.vertices, m.triangles, m.colors, m.part):
        with pytest.raises(ValueError):
            arr[0] = 0


def test_expression_validation():
    with pytest.raises(InputError, match="smile"):
        syn.Expression(smile=1.5)
    with pytest.raises(InputError, match="grin"):
        syn.Expression.of({"grin": 0.5})
    with pytest.raises(InputError, match="preset"):
        syn.Expression.of("nope")
    assert syn.Expression.of({"smile": 1}) == syn.Expression(smile=1.0)


# -- the rasteriser ----------------------------------------------------------------


def _ray_triangle_oracle(P: np.ndarray, tri: np.ndarray, cam) -> tuple[np.ndarray, np.ndarray]:
    """Brute force: every pixel ray against every triangle (Möller-Trumbore), nearest z wins."""
    depth = np.full((cam.height, cam.width), np.nan)
    face = np.full((cam.height, cam.width), -1)
    for r in range(cam.height):
        for c in range(cam.width):
            d = np.array([(c - cam.cx) / cam.fx, (r - cam.cy) / cam.fy, 1.0])
            best = np.inf
            for f, (i, j, k) in enumerate(tri):
                e1, e2 = P[j] - P[i], P[k] - P[i]
                h = np.cross(d, e2)
                a = e1 @ h
                if abs(a) < 1e-12:
                    continue
                s = -P[i]
                u = (s @ h) / a
                q = np.cross(s, e1)
                v = (d @ q) / a
                t = (e2 @ q) / a
                if u >= 0 and v >= 0 and u + v <= 1 and 0 < t < best:
                    best, face[r, c] = t, f
            if np.isfinite(best):
                depth[r, c] = best  # d has z = 1, so t is the depth
    return depth, face


def test_rasteriser_matches_brute_force_ray_casting():
    rng = np.random.default_rng(3)
    cam = syn.default_camera(24, 20, focal=30.0)
    # random overlapping triangles in front of the camera, some partly off-image
    centres = rng.uniform([-6, -5, 15], [6, 5, 30], size=(25, 1, 3))
    P = (centres + rng.normal(0, 3.0, size=(25, 3, 3))).reshape(-1, 3)
    tri = np.arange(75).reshape(25, 3)
    ri = syn.render_range_image(P, tri, cam)
    depth, face = _ray_triangle_oracle(P, tri, cam)
    hit = face >= 0
    assert hit.sum() > 100
    assert np.array_equal(hit, ri.face_index >= 0)
    assert np.array_equal(face[hit], ri.face_index[hit])
    assert np.allclose(depth[hit], ri.depth[hit], atol=1e-9)
    # exact barycentrics: they rebuild the ray's hit point
    pts = syn.surface_points(P, tri, ri.face_index[hit], ri.barycentric[hit])
    assert np.allclose(pts, ri.points()[hit], atol=1e-9)
    # the chunked path (few candidates per chunk) gives the same image
    small = syn.render_range_image(P, tri, cam, max_candidates=7)
    assert np.array_equal(small.face_index, ri.face_index)
    assert np.array_equal(small.depth, ri.depth, equal_nan=True)


def test_bad_scanner_input_is_named():
    m = syn.face_mesh(resolution=RES)
    with pytest.raises(InputError, match="triangles"):
        syn.render_range_image(m.vertices, m.triangles + len(m.vertices))
    with pytest.raises(InputError, match="T_camera_mesh"):
        syn.render_range_image(m.vertices, m.triangles, T_camera_mesh=np.eye(3))
    with pytest.raises(InputError, match="camera"):
        syn.render_range_image(m.vertices, m.triangles, camera="vivid")
    with pytest.raises(InputError, match="noise"):
        syn.scan(m, noise=-1.0)
    with pytest.raises(InputError, match="triangles"):
        syn.scan(m.vertices)
    with pytest.raises(InputError, match="resolution"):
        syn.face_mesh(resolution=3)


def test_render_respects_T_camera_mesh(faces):
    m = faces["neutral"]
    T = syn.default_face_pose()
    a = syn.render_range_image(m.vertices, m.triangles, T_camera_mesh=T)
    moved = m.vertices @ T[:3, :3].T + T[:3, 3]
    b = syn.render_range_image(moved, m.triangles)
    assert np.array_equal(a.face_index, b.face_index)
    assert np.allclose(a.depth, b.depth, equal_nan=True, atol=1e-9)
    # the face fills most of the image and sits ~1.5 m away
    assert a.valid.mean() > 0.4
    assert 1420 < np.nanmin(a.depth) < 1500 < np.nanmax(a.depth) < 1600


# -- scans and truth ---------------------------------------------------------------


def test_noiseless_scan_equals_surface_points(faces):
    m = faces["smile"]
    c = syn.scan(m, noise=0.0, outlier_fraction=0.0, holes=0, rng=0)
    T = syn.default_face_pose()
    V = m.vertices @ T[:3, :3].T + T[:3, 3]
    pts = syn.surface_points(
        V, m.triangles, c.attributes["face_index"], c.attributes["barycentric"]
    )
    assert np.abs(pts - c.xyz).max() < 1e-6
    assert c.attributes["pixel"].dtype == np.int32
    assert c.colors is not None and c.camera is not None


def test_scan_noise_outliers_holes_and_determinism(faces):
    m = faces["neutral"]
    clean = syn.scan(m, noise=0.0, outlier_fraction=0.0, holes=0, rng=0)
    noisy = syn.scan(m, noise=0.5, outlier_fraction=0.0, holes=0, rng=1)
    assert np.array_equal(clean.attributes["pixel"], noisy.attributes["pixel"])
    ray = clean.xyz / np.linalg.norm(clean.xyz, axis=1, keepdims=True)
    delta = noisy.xyz - clean.xyz
    along = np.einsum("nc,nc->n", delta, ray)
    assert abs(along.std() - 0.5) < 0.02
    assert np.abs(delta - along[:, None] * ray).max() < 1e-9  # noise is along the ray only

    c = syn.scan(m, noise=0.15, outlier_fraction=0.01, holes=3, rng=7)
    out = c.attributes["outlier"]
    assert abs(out.sum() - 0.01 * len(c)) <= 1
    assert np.all(c.attributes["face_index"][out] == -1)
    assert np.all(c.attributes["face_index"][~out] >= 0)
    # outliers float off the surface, the others stay within a few noise std
    T = syn.default_face_pose()
    V = m.vertices @ T[:3, :3].T + T[:3, 3]
    truth = syn.surface_points(
        V, m.triangles, c.attributes["face_index"], c.attributes["barycentric"]
    )
    err = np.linalg.norm(c.xyz - truth, axis=1)
    assert np.all(np.isnan(err[out])) and np.nanmax(err) < 0.15 * 6
    # holes: pixels hit in the clean scan are missing
    assert len(clean) - len(c) > 3 * 10
    again = syn.scan(m, noise=0.15, outlier_fraction=0.01, holes=3, rng=7)
    assert np.array_equal(again.xyz, c.xyz)
    other = syn.scan(m, noise=0.15, outlier_fraction=0.01, holes=3, rng=8)
    assert len(other) != len(c) or not np.array_equal(other.xyz, c.xyz)


def test_grazing_angle_dropouts(faces):
    m = faces["neutral"]
    full = syn.scan(m, noise=0, outlier_fraction=0, holes=0)
    cut = syn.scan(m, noise=0, outlier_fraction=0, holes=0, max_incidence=60.0)
    assert 0.5 * len(full) < len(cut) < 0.97 * len(full)
    T = syn.default_face_pose()
    V = m.vertices @ T[:3, :3].T + T[:3, 3]
    a = cut.attributes
    n = syn.true_normals(V, m.triangles, a["face_index"], a["barycentric"], smooth=False)
    cos = np.abs(np.einsum("nc,nc->n", n, cut.xyz)) / np.linalg.norm(cut.xyz, axis=1)
    assert cos.min() >= np.cos(np.radians(60.0)) - 1e-9
    with pytest.raises(InputError, match="max_incidence"):
        syn.scan(m, max_incidence=120.0)


def test_open_mouth_shows_surfaces_hidden_when_closed(faces):
    closed = syn.scan(faces["neutral"], noise=0, outlier_fraction=0, holes=0)
    opened = syn.scan(faces["jaw_open"], noise=0, outlier_fraction=0, holes=0)
    part = faces["neutral"].part[faces["neutral"].triangles[:, 0]]
    assert np.sum(part[closed.attributes["face_index"]] == 2) == 0
    inner = part[opened.attributes["face_index"]] == 2
    assert inner.sum() > 200
    assert opened.colors[inner].mean() < 0.5  # a dark cavity


def test_true_normals_face_the_camera(faces):
    m = faces["neutral"]
    c = syn.scan(m, noise=0, outlier_fraction=0, holes=0)
    T = syn.default_face_pose()
    V = m.vertices @ T[:3, :3].T + T[:3, 3]
    fi, bc = c.attributes["face_index"], c.attributes["barycentric"]
    n = syn.true_normals(V, m.triangles, fi, bc)
    assert np.allclose(np.linalg.norm(n, axis=1), 1.0)
    to_cam = -c.xyz / np.linalg.norm(c.xyz, axis=1, keepdims=True)
    assert np.mean(np.einsum("nc,nc->n", n, to_cam) > 0) > 0.99
    flat = syn.true_normals(V, m.triangles, fi, bc, smooth=False, viewpoint=np.zeros(3))
    assert np.all(np.einsum("nc,nc->n", flat, to_cam) >= 0)
    assert np.median(np.einsum("nc,nc->n", n, flat)) > 0.999


def test_scan_pair_truth(rng):
    src, tgt, truth = syn.scan_pair(
        "neutral", "smile", head_motion=(8.0, 15.0), rng=rng, resolution=RES
    )
    M = truth.T_target_source
    assert np.allclose(M @ truth.T_source_target, np.eye(4))
    assert np.allclose(M[:3, :3] @ M[:3, :3].T, np.eye(3))
    fi = src.attributes["face_index"]
    ok = fi >= 0
    assert np.all(np.isnan(truth.source_in_target[~ok]))
    # a point that does not move with the expression (forehead) moves exactly by M
    m0 = syn.face_mesh("neutral", resolution=RES)
    still = (
        ok
        & (m0.vertices[m0.triangles[np.maximum(fi, 0), 0], 1] > 45)
        & (m0.part[m0.triangles[np.maximum(fi, 0), 0]] == 0)
    )
    clean_src = syn.surface_points(
        truth.source_vertices, truth.triangles, fi[still], src.attributes["barycentric"][still]
    )
    rigid = clean_src @ M[:3, :3].T + M[:3, 3]
    assert np.abs(rigid - truth.source_in_target[still]).max() < 1e-4  # Gaussian tails of the smile
    # truth lands on the target scan's surface: the nearest target point is within ~a spacing
    from scipy.spatial import cKDTree

    d, _ = cKDTree(tgt.xyz).query(truth.source_in_target[ok])
    assert np.median(d) < 1.0
    # both ways are consistent: target -> source truth matches the source surface
    d2, _ = cKDTree(src.xyz).query(truth.target_in_source[tgt.attributes["face_index"] >= 0])
    assert np.median(d2) < 1.0
    assert set(truth.source_landmarks) == set(m0.landmarks)
    lm_moved = truth.source_landmarks["forehead"] @ M[:3, :3].T + M[:3, 3]
    assert np.allclose(lm_moved, truth.target_landmarks["forehead"], atol=1e-6)
    err = truth.correspondence_error(truth.source_in_target)
    assert np.nanmax(err) == 0.0


def test_scan_pair_visibility_marks_the_blank_inner_mouth():
    src, tgt, truth = syn.scan_pair(
        "neutral", "jaw_open", head_motion=(3.0, 5.0), rng=5, resolution=RES
    )
    part = syn.face_mesh(resolution=RES).part[truth.triangles[:, 0]]
    fi = tgt.attributes["face_index"]
    ok = fi >= 0
    inner = ok & (part[np.maximum(fi, 0)] == 2)
    assert inner.sum() > 200
    # the open mouth's inside has no counterpart in the closed-mouth source ...
    assert not truth.target_visible_in_source[inner].any()
    # ... while the rest of the face (above the mouth) does
    upper = ok & ~inner & (tgt.xyz[:, 1] < np.percentile(tgt.xyz[:, 1], 50))
    assert truth.target_visible_in_source[upper].mean() > 0.99
    assert truth.source_visible_in_target.shape == (len(src),)


def test_scan_sequence_chains_pairs():
    clouds, truths = syn.scan_sequence(
        ["neutral", "smile", "jaw_open"], head_motion=(6.0, 8.0), rng=11, resolution=RES
    )
    assert len(clouds) == 3 and len(truths) == 2
    for k, t in enumerate(truths):
        assert t.source_in_target.shape == (len(clouds[k]), 3)
        assert t.target_in_source.shape == (len(clouds[k + 1]), 3)
    # motions compose: T_2_0 = T_2_1 @ T_1_0 maps a still (forehead) landmark from scan 0 to scan 2
    T20 = truths[1].T_target_source @ truths[0].T_target_source
    p0 = truths[0].source_landmarks["forehead"]
    assert np.allclose(
        T20[:3, :3] @ p0 + T20[:3, 3], truths[1].target_landmarks["forehead"], atol=1e-4
    )
    with pytest.raises(InputError, match="head_motion"):
        syn.scan_sequence(["neutral", "smile", "frown"], head_motion=np.eye(4), resolution=RES)


def test_scan_pair_exact_motion_and_no_motion():
    T = np.eye(4)
    src, tgt, truth = syn.scan_pair(
        "neutral",
        "neutral",
        head_motion=T,
        noise=0,
        outlier_fraction=0,
        holes=0,
        rng=0,
        resolution=RES,
    )
    assert np.array_equal(src.xyz, tgt.xyz)
    assert np.allclose(truth.source_in_target, src.xyz, atol=1e-6)


def test_write_truth_stores_every_pair(tmp_path):
    clouds, truths = syn.scan_sequence(
        ["neutral", "smile", "frown"], head_motion=(4.0, 6.0), rng=2, resolution=RES
    )
    path = syn.write_truth(tmp_path / "truth.npz", truths)
    assert path == tmp_path / "truth.npz"
    with np.load(path) as d:
        assert np.array_equal(d["triangles"], truths[0].triangles)
        for k in range(len(clouds)):
            assert d[f"scan{k}_vertices"].shape == truths[0].source_vertices.shape
        assert np.array_equal(d["scan2_vertices"], truths[1].target_vertices)
        for k, t in enumerate(truths):
            assert np.array_equal(d[f"pair{k}_T_target_source"], t.T_target_source)
            assert np.array_equal(
                d[f"pair{k}_source_in_target"], t.source_in_target, equal_nan=True
            )
            assert d[f"pair{k}_source_in_target"].shape == (len(clouds[k]), 3)
            assert np.array_equal(
                d[f"pair{k}_target_landmark_forehead"], t.target_landmarks["forehead"]
            )
    with pytest.raises(InputError, match="at least two scans"):
        syn.write_truth(tmp_path / "none.npz", [])
    assert not (tmp_path / "none.npz").exists()


# -- real meshes -------------------------------------------------------------------


def test_spacetime_meshes_scan_into_plausible_clouds(rng):
    neutral = need(DATA / "spacetime_faces" / "neutral.ply")
    smile = need(DATA / "spacetime_faces" / "smile.ply")
    Vn, F = load_mesh_ply(neutral)
    Vs, F2 = load_mesh_ply(smile)
    assert Vn.shape == (7118, 3) and np.array_equal(F, F2)
    T = syn.pose_in_front(Vn, frame="camera", roll=90.0)  # the capture lies on its side
    assert np.array_equal(syn.pose_in_front(Vn, roll=90.0), T)  # "auto" sees a capture frame
    src, tgt, truth = syn.scan_pair(Vn, Vs, F, T_camera_mesh=T, head_motion=(5.0, 5.0), rng=rng)
    for c in (src, tgt):
        assert 8_000 < len(c) < 40_000
        # upright: taller (image rows) than wide (image columns)
        rows, cols = c.attributes["pixel"].T
        assert np.ptp(rows) > np.ptp(cols)
        z = c.xyz[~c.attributes["outlier"], 2]
        assert 1400 < np.median(z) < 1600
    from scipy.spatial import cKDTree

    ok = src.attributes["face_index"] >= 0
    d, _ = cKDTree(tgt.xyz).query(truth.source_in_target[ok])
    assert np.median(d) < 1.5


def test_ict_mesh_scans_into_plausible_cloud(rng):
    path = need(DATA / "ict_facekit" / "ict_face_region_expressions.npz")
    V, F = load_ict(path)
    Vj, _ = load_ict(path, "jawOpen")
    assert np.ptp(V[:, 0]) > 150  # cm scaled to mm
    T = syn.pose_in_front(V, frame="y_up")
    assert np.array_equal(syn.pose_in_front(V), T)  # "auto" sees a model centred at its origin
    c = syn.scan(V, F, T_camera_mesh=T, rng=rng)
    assert 8_000 < len(c) < 40_000
    ri = syn.render_range_image(V, F, T_camera_mesh=T)
    # facing the camera: the nose (max +z in the model) is the nearest hit
    nose = V[:, 2].argmax()
    assert (T[:3, :3] @ V[nose] + T[:3, 3])[2] - np.nanmin(ri.depth) < 2.0
    src, _tgt, truth = syn.scan_pair(V, Vj, F, T_camera_mesh=T, head_motion=np.eye(4), rng=rng)
    ok = src.attributes["face_index"] >= 0
    moved = np.linalg.norm(truth.source_in_target[ok] - src.xyz[ok], axis=1)
    assert np.percentile(moved, 99) > 5.0  # the jaw really moves


# -- the command line --------------------------------------------------------------


def test_synth_command_writes_scans_and_truth(tmp_path):
    from click.testing import CliRunner

    from facecloud.cli import app
    from facecloud.io import read

    out = tmp_path / "scans"
    result = CliRunner().invoke(
        app, ["synth", "neutral", "smile=0.7,jaw_open=0.4", "--out", str(out), "--seed", "3"]
    )
    assert result.exit_code == 0, result.output
    first, second = out / "00_neutral.ply", out / "01_smile_0.7_jaw_open_0.4.ply"
    a, b = read(first), read(second)
    assert len(a) > 10_000 and len(b) > 10_000
    truth = np.load(out / "truth.npz")
    assert truth["pair0_source_in_target"].shape == (len(a), 3)
    assert truth["pair0_T_target_source"].shape == (4, 4)
    assert truth["scan0_vertices"].shape == truth["scan1_vertices"].shape
    bad = CliRunner().invoke(app, ["synth", "grin", "--out", str(tmp_path / "x")])
    assert bad.exit_code != 0
