"""Global face motion (facecloud.registration): align (robust point-to-plane ICP) and interpolate_rigid.

The system, kernels and sampling have their own files: test_registration_system.py,
test_registration_sampling.py.
"""

from __future__ import annotations

import itertools
import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from conftest import DATA, need
from facecloud.cloud import PointCloud
from facecloud.config import RegistrationConfig
from facecloud.errors import DegenerateError, InputError
from facecloud.registration import (
    align,
    interpolate_rigid,
    prepare_target,
    rotation_angle_deg,
)

# -- fixtures: a face-like analytic surface ------------------------------------------------


def face_surface(
    spacing: float = 1.5, rng: np.random.Generator | None = None, noise: float = 0.0
) -> np.ndarray:
    """A face-sized height field (mm): a dome, a nose, two eye sockets, a mouth crease."""
    x, y = np.meshgrid(np.arange(-60, 60, spacing), np.arange(-75, 75, spacing))
    x, y = x.ravel(), y.ravel()
    z = (
        40 * np.exp(-(x**2 + y**2) / (2 * 55**2))
        + 18 * np.exp(-(x**2 / (2 * 7**2) + (y - 5) ** 2 / (2 * 18**2)))
        - 8 * np.exp(-((x - 30) ** 2 + (y - 28) ** 2) / (2 * 10**2))
        - 8 * np.exp(-((x + 30) ** 2 + (y - 28) ** 2) / (2 * 10**2))
        - 4 * np.exp(-(x**2 / (2 * 20**2) + (y + 35) ** 2 / (2 * 3**2)))
    )
    # the face looks toward -z, a metre from the sensor
    pts = np.column_stack([x, -y, 1000.0 - z])
    if noise:
        pts = pts + (rng or np.random.default_rng(0)).normal(scale=noise, size=pts.shape)
    return pts


def random_motion(
    rng: np.random.Generator, max_deg: float = 30.0, max_mm: float = 50.0
) -> np.ndarray:
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    T = np.eye(4)
    T[:3, :3] = Rotation.from_rotvec(axis * np.radians(rng.uniform(0.3, 1.0) * max_deg)).as_matrix()
    d = rng.normal(size=3)
    T[:3, 3] = d / np.linalg.norm(d) * rng.uniform(0.3, 1.0) * max_mm
    return T


def motion_error(T: np.ndarray, T_true: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """(rotation error in degrees, translation error in mm measured at ``centre`` of the target)."""
    E = T @ np.linalg.inv(T_true)
    return rotation_angle_deg(E), float(np.linalg.norm(E[:3, :3] @ centre + E[:3, 3] - centre))


def moved(xyz: np.ndarray, T: np.ndarray) -> np.ndarray:
    return xyz @ T[:3, :3].T + T[:3, 3]


# -- properties of align -------------------------------------------------------------------


def test_self_alignment_is_identity():
    xyz = face_surface()
    res = align(PointCloud(xyz), PointCloud(xyz), rng=0)
    assert res.converged
    assert rotation_angle_deg(res.T_target_source) < 1e-6
    assert np.linalg.norm(res.translation) < 1e-6
    assert res.fitness == 1.0
    assert res.inlier_rmse < 1e-6
    assert res.correspondences.shape == (len(xyz), 2)
    assert np.array_equal(res.correspondences[:, 0], res.correspondences[:, 1])


def test_known_motions_recovered_from_random_starts(rng):
    src_clean = face_surface()
    src = src_clean + rng.normal(scale=0.1, size=src_clean.shape)
    for _ in range(6):
        T_true = random_motion(rng)
        tgt = moved(src_clean, T_true) + rng.normal(scale=0.1, size=src_clean.shape)
        res = align(PointCloud(src), PointCloud(tgt), rng=rng)
        rot_err, tr_err = motion_error(res.T_target_source, T_true, tgt.mean(axis=0))
        assert rot_err < 0.05 and tr_err < 0.05, (rot_err, tr_err, res)
        assert res.fitness > 0.95
        R = res.rotation
        assert np.allclose(R @ R.T, np.eye(3), atol=1e-12) and np.isclose(np.linalg.det(R), 1.0)


def test_swapping_source_and_target_inverts(rng):
    a = face_surface(rng=rng, noise=0.1)
    T_true = random_motion(rng, 20, 30)
    b = moved(face_surface(rng=rng, noise=0.1), T_true)
    ab = align(PointCloud(a), PointCloud(b), rng=1).T_target_source
    ba = align(PointCloud(b), PointCloud(a), rng=1).T_target_source
    rot_err, tr_err = motion_error(ab @ ba, np.eye(4), b.mean(axis=0))
    assert rot_err < 0.02 and tr_err < 0.03


def test_init_is_used_and_prepared_target_reused(rng):
    src = face_surface()
    T_true = random_motion(rng)
    tgt = PointCloud(moved(src, T_true))
    prepared = prepare_target(tgt)
    res = align(PointCloud(src), prepared, init=T_true, rng=0)
    assert res.iterations <= 3 and res.restarts == 0
    assert motion_error(res.T_target_source, T_true, tgt.xyz.mean(axis=0))[0] < 1e-6
    again = align(PointCloud(src), prepared, rng=0)
    assert motion_error(again.T_target_source, T_true, tgt.xyz.mean(axis=0))[0] < 1e-3


def test_bad_start_is_repaired_by_restart():
    src = face_surface()
    T_true = np.eye(4)
    T_true[:3, :3] = Rotation.from_euler("y", 28, degrees=True).as_matrix()
    tgt = moved(src, T_true)
    # a start turned 60 degrees the wrong way lands in a poor minimum first
    wrong = np.eye(4)
    c = src.mean(axis=0)
    wrong[:3, :3] = Rotation.from_euler("y", -35, degrees=True).as_matrix()
    wrong[:3, 3] = c - wrong[:3, :3] @ c
    res = align(PointCloud(src), PointCloud(tgt), init=wrong, rng=0)
    assert res.fitness > 0.9
    assert motion_error(res.T_target_source, T_true, tgt.mean(axis=0))[0] < 0.05


def test_result_json_summary():
    xyz = face_surface(spacing=3.0)
    res = align(PointCloud(xyz), PointCloud(xyz), rng=0)
    d = json.loads(json.dumps(res.to_dict()))
    assert np.allclose(d["T_target_source"], np.eye(4), atol=1e-9)
    assert d["correspondences"] == len(xyz)
    assert d["fitness"] == 1.0 and d["converged"] is True


# -- degenerate and bad input --------------------------------------------------------------


def test_plane_is_degenerate(rng):
    x, y = np.meshgrid(np.linspace(0, 100, 40), np.linspace(0, 100, 40))
    plane = np.column_stack([x.ravel(), y.ravel(), np.zeros(x.size)])
    with pytest.raises(DegenerateError, match=r"translation along|rotation about"):
        align(PointCloud(plane), PointCloud(plane + np.array([1.0, 2.0, 0.5])), rng=0)


def test_cylinder_is_degenerate():
    th, h = np.meshgrid(np.linspace(0, np.pi, 60), np.linspace(0, 120, 60))
    cyl = np.column_stack([50 * np.cos(th.ravel()), h.ravel(), 50 * np.sin(th.ravel())])
    with pytest.raises(DegenerateError) as info:
        align(PointCloud(cyl), PointCloud(cyl + np.array([0.5, 0.0, 0.5])), rng=0)
    msg = str(info.value)
    # the free motions are the slide along and the turn about the cylinder's axis (y)
    assert "translation along (+0.00, +1.00, +0.00)" in msg
    assert "rotation about axis" in msg


def test_too_few_points_is_degenerate():
    three = np.array([[0.0, 0, 0], [1, 0, 0], [0, 1, 0]])
    with pytest.raises(DegenerateError, match="at least 6"):
        align(PointCloud(three), PointCloud(three))


def test_bad_inputs_raise_input_error():
    good = PointCloud(face_surface(spacing=4.0))
    with pytest.raises(InputError, match="empty"):
        align(PointCloud(np.zeros((0, 3))), good)
    with pytest.raises(InputError, match="empty"):
        align(good, PointCloud(np.zeros((0, 3))))
    nan = good.xyz.copy()
    nan[7] = np.nan
    with pytest.raises(InputError, match="non-finite"):
        align(PointCloud(nan), good)
    with pytest.raises(InputError, match="4x4"):
        align(good, good, init=np.eye(3))
    with pytest.raises(InputError, match="PointCloud"):
        align(good.xyz, good)  # type: ignore[arg-type]
    with pytest.raises(InputError, match="min_correspondence"):
        align(good, good, RegistrationConfig(min_correspondence_spacings=0))
    with pytest.raises(InputError, match="rigid_wide_floor"):
        align(good, good, RegistrationConfig(rigid_wide_floor=1.5))


# -- real faces ----------------------------------------------------------------------------


def _ict(name: str) -> tuple[np.ndarray, np.ndarray]:
    data = np.load(need(DATA / "ict_facekit" / "ict_face_region_expressions.npz"))
    names = list(data["expression_names"])
    return data["neutral"] * 10.0, data["expressions"][names.index(name)] * 10.0  # cm -> mm


def test_ict_face_motions_recovered(rng):
    neutral, _ = _ict("jawOpen")
    for _ in range(3):
        T_true = random_motion(rng)
        src = neutral + rng.normal(scale=0.15, size=neutral.shape)
        tgt = moved(neutral, T_true) + rng.normal(scale=0.15, size=neutral.shape)
        res = align(PointCloud(src), PointCloud(tgt), rng=rng)
        rot_err, tr_err = motion_error(res.T_target_source, T_true, tgt.mean(axis=0))
        assert rot_err < 0.05 and tr_err < 0.05, (rot_err, tr_err)


def test_ict_expression_barely_moves_the_rigid_estimate(rng):
    """The skull is fixed in ICT blendshapes: the true head motion is the applied one."""
    neutral, smile = _ict("mouthSmile_L")
    T_true = random_motion(rng, 20, 30)
    src = neutral + rng.normal(scale=0.15, size=neutral.shape)
    tgt = moved(smile, T_true) + rng.normal(scale=0.15, size=neutral.shape)
    res = align(PointCloud(src), PointCloud(tgt), rng=rng)
    rot_err, tr_err = motion_error(res.T_target_source, T_true, tgt.mean(axis=0))
    assert rot_err < 0.2 and tr_err < 0.5, (rot_err, tr_err)
    assert 0.8 < res.fitness < 1.0


def test_spacetime_scans_swap_consistently():
    from plyfile import PlyData

    def load(name: str) -> np.ndarray:
        v = PlyData.read(need(DATA / "spacetime_faces" / f"{name}.ply"))["vertex"]
        return np.column_stack([v["x"], v["y"], v["z"]]).astype(np.float64)

    a, b = load("neutral"), load("smile")
    ab = align(PointCloud(a), PointCloud(b), rng=0)
    ba = align(PointCloud(b), PointCloud(a), rng=0)
    rot_err, tr_err = motion_error(
        ab.T_target_source @ ba.T_target_source, np.eye(4), b.mean(axis=0)
    )
    # real capture: the meshes differ by more than the expression (inlier RMSE ~1.2 mm, fitness ~0.65
    # at 2.7 mm), so this checks consistency at the degree level only; Open3D is off by 0.2-2.5 deg here
    assert rot_err < 1.5 and tr_err < 3.0, (rot_err, tr_err)
    assert ab.fitness > 0.55 and ba.fitness > 0.55


# -- interpolation -------------------------------------------------------------------------


def test_interpolate_rigid_endpoints(rng):
    T = random_motion(rng)
    assert np.array_equal(interpolate_rigid(T, 0.0), np.eye(4))
    assert np.array_equal(interpolate_rigid(T, 1.0), T)
    c = rng.normal(size=3) * 100
    assert np.array_equal(interpolate_rigid(T, 1.0, center=c), T)
    np.testing.assert_allclose(interpolate_rigid(T, 1.0 - 1e-12), T, atol=1e-9)
    with pytest.raises(InputError):
        interpolate_rigid(np.eye(3), 0.5)


def test_interpolate_rigid_constant_angular_velocity(rng):
    T = random_motion(rng, 40, 50)
    axis = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    angle = np.linalg.norm(axis)
    ts = np.linspace(0, 1, 11)
    for center in (None, rng.normal(size=3) * 100):
        frames = [interpolate_rigid(T, t, center=center) for t in ts]
        for t, F in zip(ts, frames, strict=True):
            v = Rotation.from_matrix(F[:3, :3]).as_rotvec()
            np.testing.assert_allclose(v, t * axis, atol=1e-12)
            assert np.allclose(F[:3, :3] @ F[:3, :3].T, np.eye(3))
        # equal steps: consecutive frames differ by the same motion
        steps = [b @ np.linalg.inv(a) for a, b in itertools.pairwise(frames)]
        for S in steps:
            assert np.isclose(rotation_angle_deg(S), np.degrees(angle) / 10, atol=1e-9)
    # screw motion: a half step applied twice is the whole motion
    half = interpolate_rigid(T, 0.5)
    np.testing.assert_allclose(half @ half, T, atol=1e-9)


def test_interpolate_rigid_screw_does_not_depend_on_the_origin(rng):
    T = random_motion(rng)
    A = random_motion(rng, 90, 1000)  # another coordinate frame
    lhs = interpolate_rigid(A @ T @ np.linalg.inv(A), 0.3)
    rhs = A @ interpolate_rigid(T, 0.3) @ np.linalg.inv(A)
    np.testing.assert_allclose(lhs, rhs, atol=1e-8)


def test_interpolate_rigid_center_moves_straight(rng):
    T = random_motion(rng)
    c = np.array([10.0, -20.0, 1200.0])
    end = T[:3, :3] @ c + T[:3, 3]
    for t in (0.25, 0.5, 0.75):
        F = interpolate_rigid(T, t, center=c)
        np.testing.assert_allclose(F[:3, :3] @ c + F[:3, 3], c + t * (end - c), atol=1e-9)


# -- command line --------------------------------------------------------------------------


def test_cli_align_prints_and_writes_json(tmp_path, rng):
    import subprocess
    import sys

    from facecloud.io import write

    src = face_surface(spacing=2.0)
    T_true = random_motion(rng, 20, 30)
    write(PointCloud(src), tmp_path / "a.ply")
    write(PointCloud(moved(src, T_true)), tmp_path / "b.ply")
    (tmp_path / "cfg.toml").write_text("[registration]\nsample_points = 2000\n")
    out = tmp_path / "sub" / "T.json"
    cmd = [
        sys.executable,
        "-m",
        "facecloud",
        "align",
        str(tmp_path / "a.ply"),
        str(tmp_path / "b.ply"),
    ]
    proc = subprocess.run(
        [*cmd, "--out", str(out), "--config", str(tmp_path / "cfg.toml")],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    printed = json.loads(proc.stdout)
    assert printed == json.loads(out.read_text())
    assert (
        motion_error(np.array(printed["T_target_source"]), T_true, moved(src, T_true).mean(axis=0))[
            0
        ]
        < 0.01
    )
    assert isinstance(printed["correspondences"], int) and printed["correspondences"] > 0.9 * len(
        src
    )
    assert not list(out.parent.glob(".*part*"))  # written through a temporary file

    proc = subprocess.run(
        [*cmd[:-1], str(tmp_path / "missing.ply")], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2
    assert "missing.ply" in proc.stderr and "Traceback" not in proc.stderr


# -- synthetic scans with expressions (facecloud.synthetic) --------------------------------


def test_expression_does_not_drag_the_rigid_estimate():
    """200 x 200 scans, noise 0.15 mm: smile against neutral under a random head motion."""
    from facecloud.synthetic import scan_pair

    plain = RegistrationConfig(kernel="none", rigid_weighting=False)
    for seed in (1, 2):
        src, tgt, truth = scan_pair("neutral", "smile", head_motion=(10.0, 20.0), rng=seed)
        centre = tgt.xyz.mean(axis=0)
        rot, tr = motion_error(
            align(src, tgt, rng=seed).T_target_source, truth.T_target_source, centre
        )
        rot_plain, tr_plain = motion_error(
            align(src, tgt, plain, rng=seed).T_target_source, truth.T_target_source, centre
        )
        assert rot < 0.05 and tr < 0.06, (rot, tr)
        # the robust, rigid-weighted estimate is several times closer than plain point-to-plane
        assert rot < rot_plain / 2.5 and tr < tr_plain / 2.5, (rot, rot_plain, tr, tr_plain)


def _ict_jaw_open_pair(seed):
    from facecloud.synthetic import scan_pair

    data = np.load(need(DATA / "ict_facekit" / "ict_face_region_expressions.npz"))
    names = list(data["expression_names"])
    neutral, jaw = data["neutral"] * 10.0, data["expressions"][names.index("jawOpen")] * 10.0
    return scan_pair(
        neutral, jaw, data["triangles"], head_motion=(10.0, 20.0), rng=seed, noise=0.15
    )


def _default_and(variant: RegistrationConfig, src, tgt, truth) -> tuple[float, float, float]:
    """Rotation (deg) and translation (mm) errors of the default alignment, and the
    rotation error of ``variant``'s, both measured at the target's centroid."""
    centre = tgt.xyz.mean(axis=0)
    rot, tr = motion_error(align(src, tgt, rng=0).T_target_source, truth.T_target_source, centre)
    rot_v, _ = motion_error(
        align(src, tgt, variant, rng=0).T_target_source, truth.T_target_source, centre
    )
    return rot, tr, rot_v


def test_wide_rigid_kernel_holds_when_most_of_the_face_moves():
    """ICT jawOpen (~75% of the face region moves, the eyes and cheeks by 0.02-0.2 mm):
    the default wide rigid kernel cuts the rotation error of the narrow (16-neighbour)
    kernel alone (``rigid_wide_k=0``) to a third or less."""
    narrow = RegistrationConfig(rigid_wide_k=0)
    for seed in (1000, 1006):
        rot, tr, rot_n = _default_and(narrow, *_ict_jaw_open_pair(seed))
        assert rot < 0.05 and tr < 0.05, (seed, rot, tr)
        assert rot < rot_n / 3, (seed, rot, rot_n)


def test_wide_kernel_result_dropped_when_it_turns_too_far():
    """The wide kernel only refines the narrow kernel's result: with
    ``rigid_wide_max_change_deg=0`` every refinement is dropped, and the result is the
    narrow kernel's (``rigid_wide_k=0``), not the default's."""
    src, tgt, _ = _ict_jaw_open_pair(1000)
    gated = align(src, tgt, RegistrationConfig(rigid_wide_max_change_deg=0.0), rng=0)
    narrow = align(src, tgt, RegistrationConfig(rigid_wide_k=0), rng=0)
    default = align(src, tgt, rng=0)
    to_narrow = rotation_angle_deg(gated.T_target_source @ np.linalg.inv(narrow.T_target_source))
    to_default = rotation_angle_deg(gated.T_target_source @ np.linalg.inv(default.T_target_source))
    assert to_narrow < 0.01 and to_default > 0.05, (to_narrow, to_default)
    assert gated.converged
    with pytest.raises(InputError, match="rigid_wide_max_change_deg"):
        align(src, tgt, RegistrationConfig(rigid_wide_max_change_deg=-1.0))


def test_border_weighting_lowers_the_error_when_much_of_the_face_moves():
    """Synthetic laugh (~60% of the face moves): weighting each point by the share of the
    narrow kernel's weight left in its wide patches (the default
    ``rigid_wide_border_floor=0.3``) trusts the skin next to what moved less; over four
    head motions (noise 0.15 mm) the mean rotation error is lower than without it."""
    from facecloud.synthetic import scan_pair

    off = RegistrationConfig(rigid_wide_border_floor=1.0)
    errs, errs_off = [], []
    for seed in (1000, 1001, 1002, 1003):
        src, tgt, truth = scan_pair("neutral", "laugh", head_motion=(10.0, 20.0), rng=seed)
        rot, tr, rot_off = _default_and(off, src, tgt, truth)
        assert rot < 0.05 and tr < 0.05, (seed, rot, tr)
        errs.append(rot)
        errs_off.append(rot_off)
    assert np.mean(errs) < 0.95 * np.mean(errs_off), (errs, errs_off)
    with pytest.raises(InputError, match="rigid_wide_border_floor"):
        align(src, tgt, RegistrationConfig(rigid_wide_border_floor=1.5))


def test_large_head_motion_converges_on_scans():
    from facecloud.synthetic import scan_pair

    for seed in (7, 8):
        src, tgt, truth = scan_pair("neutral", "jaw_open", head_motion=(30.0, 50.0), rng=seed)
        res = align(src, tgt, rng=seed)
        rot, tr = motion_error(res.T_target_source, truth.T_target_source, tgt.xyz.mean(axis=0))
        assert rot < 0.05 and tr < 0.06, (rot, tr, rotation_angle_deg(truth.T_target_source))
        assert res.converged and 0.7 < res.fitness < 1.0


def _head_turn(deg: float, expression: str, seed: int):
    """A procedural scan pair: the neutral face, then ``expression`` with the head turned by
    ``deg`` (yaw) about a point behind the face, 3 deg / 5 mm more, the face kept in view."""
    from facecloud.synthetic import default_face_pose, face_mesh, head_motion_transform, scan_pair

    P = default_face_pose()
    centre = P[:3, 3]
    face = (face_mesh("neutral").vertices @ P[:3, :3].T + P[:3, 3]).mean(axis=0)
    a = np.radians(deg)
    Y = np.eye(4)
    Y[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    Y[:3, 3] = centre - Y[:3, :3] @ centre
    M = head_motion_transform(3.0, 5.0, centre, np.random.default_rng(seed)) @ Y
    M[0, 3] -= (M[:3, :3] @ face + M[:3, 3] - face)[0]  # the face stays in the sensor's view
    return scan_pair("neutral", expression, head_motion=M, rng=seed)


def test_a_sixty_degree_head_turn_converges():
    """A yaw of 60 deg about a point behind the face: the centroid start falls into a wrong
    minimum; the turned starts about the vertical axis (restart_turns), ranked by overlap, find
    the head; with restart_turns=1 (the starts before) they do not."""
    src, tgt, truth = _head_turn(60.0, "smile", 3)
    res = align(src, tgt, rng=0)
    rot, tr = motion_error(res.T_target_source, truth.T_target_source, tgt.xyz.mean(axis=0))
    assert rot < 0.5 and tr < 1.0, (rot, tr)
    assert res.restarts >= 1
    old = align(src, tgt, RegistrationConfig(restart_turns=1), rng=0)
    assert motion_error(old.T_target_source, truth.T_target_source, tgt.xyz.mean(axis=0))[0] > 10
    with pytest.raises(InputError, match="restart_turns"):
        align(src, tgt, RegistrationConfig(restart_turns=0))


def test_a_seventy_degree_head_turn_with_the_jaw_open_converges():
    """At 70 deg the sensor sees another part of the face: the centroids of the two scans are
    far from corresponding, and starts turned about the source centroid put onto the target's
    land in wrong minima; turned about the head's axis (turn_axis) one reaches the head."""
    src, tgt, truth = _head_turn(70.0, "jaw_open", 4)
    res = align(src, tgt, rng=0)
    rot, tr = motion_error(res.T_target_source, truth.T_target_source, tgt.xyz.mean(axis=0))
    assert rot < 0.5 and tr < 1.0, (rot, tr)
    assert res.restarts >= 1


def test_candidates_turn_about_the_head_axis():
    """The turned starts put the source's turn axis on the target's and turn about it (y)."""
    from facecloud.registration.starts import candidates, turn_axis

    gen = np.random.default_rng(0)
    # a face-like arc: 100 deg of a vertical cylinder of radius 80 about x = 10, z = 680
    phi = np.radians(gen.uniform(-50, 50, 400))
    y = gen.uniform(-60, 60, 400)
    pts = np.column_stack([10 - 80 * np.sin(phi), y, 680 - 80 * np.cos(phi)])
    pts += gen.normal(scale=0.2, size=pts.shape)
    axis = turn_axis(pts)
    np.testing.assert_allclose(axis[[0, 2]], [10, 680], atol=0.5)
    assert axis[1] == pytest.approx(pts[:, 1].mean())
    first = np.eye(4)
    out = candidates(pts, pts, first, 25.0, turns=3)
    assert len(out) == 4 + 6 + 2
    angles = [rotation_angle_deg(T) for T in out[4:10]]
    np.testing.assert_allclose(angles, [25, 25, 50, 50, 75, 75], atol=1e-9)
    for T in out[4:10]:  # about the y axis, through the turn axis
        np.testing.assert_allclose(T[:3, 1], [0, 1, 0], atol=1e-12)
        np.testing.assert_allclose(T[:3, :3] @ axis + T[:3, 3], axis, atol=1e-9)
    for T in out[10:]:  # the nods: about x through the centroid
        np.testing.assert_allclose(T[:3, 0], [1, 0, 0], atol=1e-12)
        np.testing.assert_allclose(T[:3, :3] @ pts.mean(0) + T[:3, 3], pts.mean(0), atol=1e-9)
    # a plane does not curve about an axis: the centroid
    flat = np.column_stack(
        [gen.uniform(-50, 50, 300), gen.uniform(-50, 50, 300), np.full(300, 600.0)]
    )
    np.testing.assert_allclose(turn_axis(flat), flat.mean(axis=0))


def test_landmark_start_is_robust_to_wrong_pairs(rng):
    from facecloud.registration.starts import landmark_start

    P = rng.normal(size=(60, 3)) * 40.0
    T_true = random_motion(rng, 50, 30)
    Q = P @ T_true[:3, :3].T + T_true[:3, 3] + rng.normal(scale=0.5, size=P.shape)
    Q[:8] += rng.normal(scale=30.0, size=(8, 3))  # 8 of 60 pairs wrong
    T = landmark_start(P, Q)
    rot, tr = motion_error(T, T_true, Q.mean(axis=0))
    assert rot < 0.5 and tr < 1.0, (rot, tr)
    assert landmark_start(P[:3], Q[:3]) is None  # too few
    line = np.outer(np.arange(10.0), [1.0, 2.0, 3.0])
    assert landmark_start(line, line) is None  # on a line


def test_given_normals_and_identity_start(rng):
    from facecloud.normals import estimate_normals

    src = estimate_normals(PointCloud(face_surface(spacing=2.0)), orientation="none")
    T_true = random_motion(rng, 8, 10)
    tgt = src.transform(T_true)
    res = align(src, tgt, RegistrationConfig(initial="identity"), rng=0)
    assert motion_error(res.T_target_source, T_true, tgt.xyz.mean(axis=0))[0] < 1e-3
    bad = src.replace(normals=np.zeros_like(src.xyz))
    with pytest.raises(InputError, match="normals"):
        align(bad, tgt)


def test_real_kinect_scan_against_itself_moved(rng):
    """A rap3df range image (depth in 8 mm steps) cropped to the face, moved by a known motion."""
    from facecloud.io import read
    from facecloud.preprocess import crop

    scan = read(need(DATA / "rap3df" / "subject_07RI3W42UF" / "front_depth.png"))
    face = scan.select(crop(scan, 110.0))
    T_true = random_motion(rng, 15, 30)
    res = align(face, face.transform(T_true), rng=0)
    rot, tr = motion_error(res.T_target_source, T_true, face.transform(T_true).xyz.mean(axis=0))
    assert rot < 0.01 and tr < 0.02, (rot, tr)
    assert res.fitness > 0.99


def test_icp_settled_at_a_real_sensors_noise_counts_as_converged(monkeypatch):
    """Two real Kinect captures of one face, another expression: ICP's last steps jitter at
    the depth noise (0.001-0.004 deg, a few um) above the tolerance; the run has settled
    and the result says converged. The pose is the same either way."""
    from facecloud.io import read
    from facecloud.registration import icp

    folder = DATA / "rap3df" / "subject_1NDPQ4Y"
    src, tgt = (read(need(folder / f"{name}_depth.png")) for name in ("front", "0Z4ARAV"))
    settled = align(src, tgt, rng=0)
    assert settled.converged and settled.fitness > 0.6
    monkeypatch.setattr(icp, "SETTLE_SPACINGS", 0.0)  # the tolerance alone
    strict = align(src, tgt, rng=0)
    assert not strict.converged
    assert np.array_equal(strict.T_target_source, settled.T_target_source)
