"""Global face motion: facecloud's robust point-to-plane ICP against Open3D and small_gicp.

Every method sees the same pairs in the same process, starts from the same
centroid alignment and is timed from plain arrays to a 4x4 (normal
estimation included):

* ``facecloud``        :func:`facecloud.registration.align` with the defaults
* ``facecloud-plain``  the same without the robust kernel and the rigid weighting (ablation)
* ``facecloud-narrow`` the defaults without the wide rigid kernel (``rigid_wide_k=0``: the
                       algorithm before the wide kernel became the default)
* ``facecloud-third``  the third round's default (651eced): no border weighting, wide
                       floor 0.1 (``rigid_wide_border_floor=1, rigid_wide_floor=0.1``)
* ``facecloud-ungated`` the defaults, the wide kernel's result kept however far it turned
                       (``rigid_wide_max_change_deg=inf``)
* ``open3d``           ``registration_icp`` point-to-plane, target normals from 16
                       neighbours, 10 mm then 2 mm correspondence distance (RESEARCH.md),
                       default convergence criteria (30 iterations per stage at most)
* ``sgicp-plane``      small_gicp ``PLANE_ICP``, same two distances, 0.5 mm voxel
                       downsampling (below the scans' ~1.3 mm spacing), 1 thread (faster than 2 here),
                       50 iterations, convergence at 1e-5 rad / 1e-4 mm
* ``sgicp-gicp``       small_gicp ``GICP``, same settings

Pairs with a known head motion:

* ``synthetic``  :func:`facecloud.synthetic.scan_pair`: 200 x 200 scans (~19k points, or
  ``--points 40k``: 283 x 283) of the procedural face, neutral against an expression,
  noise 0.15 mm; the skull is exactly rigid, so the applied motion is the truth.
* ``ict``        ICT-FaceKit face region (cm -> mm) scanned the same way; the blendshapes
  keep the skull fixed, so the applied motion is the truth.
* ``spacetime``  Spacetime Faces meshes scanned the same way. The expressions were
  captured at different moments and the head moved between them (a rigid fit on the
  known vertex correspondences leaves >= 1 mm everywhere), so there is no ground
  truth: reported are the self-consistency |T_ab T_ba - I| and fitness.
* ``rap3df``     real Kinect v2 range images (depth in 8 mm steps), cropped to 110 mm
  around the nose: self-consistency and fitness only.

Usage::

    .venv/bin/python benchmarks/bench_registration.py --suite accuracy   # errors + times
    .venv/bin/python benchmarks/bench_registration.py --suite convergence --trials 50
    .venv/bin/python benchmarks/bench_registration.py --suite timing --points 40k
    .venv/bin/python benchmarks/bench_registration.py --suite interleaved --points 40k --trials 3 --methods facecloud,facecloud-narrow,open3d
    .venv/bin/python benchmarks/bench_registration.py --suite real
    .venv/bin/python benchmarks/bench_registration.py --suite restart --trials 4
    .venv/bin/python benchmarks/bench_registration.py --suite bound   # noise floor of the still skin
    .venv/bin/python benchmarks/bench_registration.py --suite accuracy --trials 10 --first-seed 3000 --methods facecloud,facecloud-narrow
    .venv/bin/python benchmarks/bench_registration.py --suite turns --trials 3 --methods facecloud,facecloud-plain
    .venv/bin/python benchmarks/bench_registration.py --suite compound --methods facecloud,facecloud-plain
    .venv/bin/python benchmarks/bench_registration.py --suite settle --trials 6 --first-seed 0

``turns`` (#12): head turns of 15, 30, 45 and 60 deg (yaw, plus up to 5 deg of tilt and
10 mm) from the neutral face to an expression, the procedural face and the ICT face with
a compound expression; a tuning part (smile, ICT mixes "smile-jaw" and "grin-jaw-sneer",
turns to one side) and a validation part (laugh, "jaw-smiles-squints", the other side,
other seeds), reported apart; converged = < 1 deg and < 2 mm. ``compound`` (#12): the rigid error on
bench_morph.py's generalising suite (both parts) against the still-skin oracle (ICP
from the truth on only the skin that moved < 1 mm). Methods whose package is missing
are left out of these two.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from facecloud import synthetic as syn
from facecloud.cloud import PointCloud
from facecloud.config import RegistrationConfig
from facecloud.io import load_mesh_ply
from facecloud.registration import align, rotation_angle_deg

DATA = Path(
    os.environ.get("FACECLOUD_DATA", Path(__file__).resolve().parents[2] / "shared" / "data")
)

Method = Callable[[np.ndarray, np.ndarray], np.ndarray]
NOISE = 0.15
"""scanner noise (mm) of the synthetic and ICT scans; --noise"""


# -- methods ---------------------------------------------------------------------------


def centroid_start(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, 3] = b.mean(axis=0) - a.mean(axis=0)
    return T


def m_facecloud(cfg: RegistrationConfig | None = None) -> Method:
    def run(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        return align(PointCloud(a), PointCloud(b), cfg, rng=0).T_target_source

    return run


def m_open3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    import open3d as o3d

    reg = o3d.pipelines.registration
    A = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    B = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    B.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
    T = centroid_start(a, b)
    crit = reg.ICPConvergenceCriteria()  # Open3D's defaults: 1e-6 relative change, 30 iterations
    for d in (10.0, 2.0):
        T = reg.registration_icp(
            A, B, d, T, reg.TransformationEstimationPointToPlane(), crit
        ).transformation
    return np.asarray(T)


def m_small_gicp(kind: str) -> Method:
    def run(a: np.ndarray, b: np.ndarray) -> np.ndarray:
        import small_gicp

        tgt, tree = small_gicp.preprocess_points(
            b, downsampling_resolution=0.5, num_neighbors=16, num_threads=1
        )
        src, _ = small_gicp.preprocess_points(
            a, downsampling_resolution=0.5, num_neighbors=16, num_threads=1
        )
        T = centroid_start(a, b)
        for d in (10.0, 2.0):
            res = small_gicp.align(
                tgt,
                src,
                tree,
                init_T_target_source=T,
                registration_type=kind,
                max_correspondence_distance=d,
                num_threads=1,
                max_iterations=50,
                rotation_epsilon=1e-5,
                translation_epsilon=1e-4,
            )
            T = res.T_target_source
        return np.asarray(T)

    return run


def methods(names: list[str]) -> dict[str, Method]:
    table: dict[str, Callable[[], Method]] = {
        "facecloud": lambda: m_facecloud(),
        "facecloud-plain": lambda: m_facecloud(
            RegistrationConfig(kernel="none", rigid_weighting=False)
        ),
        "facecloud-narrow": lambda: m_facecloud(RegistrationConfig(rigid_wide_k=0)),
        "facecloud-third": lambda: m_facecloud(
            RegistrationConfig(rigid_wide_border_floor=1.0, rigid_wide_floor=0.1)
        ),
        "facecloud-ungated": lambda: m_facecloud(
            RegistrationConfig(rigid_wide_max_change_deg=float("inf"))
        ),
        "open3d": lambda: m_open3d,
        "sgicp-plane": lambda: m_small_gicp("PLANE_ICP"),
        "sgicp-gicp": lambda: m_small_gicp("GICP"),
    }
    return {n: table[n]() for n in names}


# -- pairs -----------------------------------------------------------------------------


def camera_for(points: str):
    if points == "40k":
        return syn.default_camera(283, 283, 1400.0 * 283 / 200)
    return syn.default_camera()


def ict_meshes() -> tuple[np.ndarray, dict[str, np.ndarray], np.ndarray]:
    d = np.load(DATA / "ict_facekit" / "ict_face_region_expressions.npz")
    names = [str(n) for n in d["expression_names"]]
    expr = {n: d["expressions"][i] * 10.0 for i, n in enumerate(names)}
    return d["neutral"] * 10.0, expr, d["triangles"]


def spacetime_mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
    return load_mesh_ply(DATA / "spacetime_faces" / f"{name}.ply")


def synthetic_pairs(exprs, motion, seeds, points="20k"):
    cam = camera_for(points)
    for e in exprs:
        for seed in seeds:
            s, t, truth = syn.scan_pair(
                "neutral", e, head_motion=motion, rng=seed, camera=cam, noise=NOISE
            )
            yield f"synthetic {e}", s.xyz.copy(), t.xyz.copy(), truth.T_target_source


def ict_pairs(exprs, motion, seeds, points="20k"):
    neutral, expr, tri = ict_meshes()
    cam = camera_for(points)
    for e in exprs:
        for seed in seeds:
            target = neutral if e == "neutral" else expr[e]
            s, t, truth = syn.scan_pair(
                neutral, target, tri, head_motion=motion, rng=seed, camera=cam, noise=NOISE
            )
            yield f"ict {e}", s.xyz.copy(), t.xyz.copy(), truth.T_target_source


# -- measurement -----------------------------------------------------------------------


def errors(T: np.ndarray, T_true: np.ndarray, centre: np.ndarray) -> tuple[float, float]:
    """Rotation error (deg) and translation error (mm) at ``centre`` (the target face's centroid)."""
    E = T @ np.linalg.inv(T_true)
    return rotation_angle_deg(E), float(np.linalg.norm(E[:3, :3] @ centre + E[:3, 3] - centre))


def timed(fn: Method, a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    t0 = time.perf_counter()
    T = fn(a, b)
    return T, time.perf_counter() - t0


def run_truth(
    pairs, meths: dict[str, Method], success_deg: float = 1.0, success_mm: float = 2.0
) -> None:
    rows: dict[tuple[str, str], list[tuple[float, float, float]]] = {}
    npts = []
    for label, a, b, T_true in pairs:
        npts.append((len(a) + len(b)) / 2)
        for name, fn in meths.items():
            T, dt = timed(fn, a, b)
            rows.setdefault((label, name), []).append((*errors(T, T_true, b.mean(axis=0)), dt))
    print(f"mean points per cloud: {np.mean(npts):.0f}")
    print(
        f"| pair | method | n | rot err mean / max (deg) | trans err mean / max (mm) "
        f"| converged (<{success_deg} deg, <{success_mm} mm) | the others: deg / mm "
        "| median time (ms) |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for (label, name), r in rows.items():
        x = np.array(r)
        ok = (x[:, 0] < success_deg) & (x[:, 1] < success_mm)
        good = x[ok] if ok.any() else x
        missed = ", ".join(f"{e[0]:.2f} / {e[1]:.2f}" for e in x[~ok]) or "-"
        print(
            f"| {label} | {name} | {len(x)} | {good[:, 0].mean():.4f} / {good[:, 0].max():.4f} "
            f"| {good[:, 1].mean():.3f} / {good[:, 1].max():.3f} | {ok.sum()}/{len(x)} "
            f"| {missed} | {np.median(x[:, 2]) * 1e3:.0f} |"
        )
    print("(errors over the converged runs only; each run that did not converge on its own)")


def run_interleaved(pairs, meths: dict[str, Method], reps: int = 3) -> None:
    """Wall time with the methods alternating pair by pair (``reps`` rounds): the load hits all alike."""
    pairs = list(pairs)
    times: dict[str, list[float]] = {n: [] for n in meths}
    cpu: dict[str, list[float]] = {n: [] for n in meths}
    for _ in range(reps):
        for _label, a, b, _T in pairs:
            for name, fn in meths.items():
                c0 = time.process_time()
                times[name].append(timed(fn, a, b)[1])
                cpu[name].append(time.process_time() - c0)
    print("| method | calls | median ms | mean ms | CPU median ms (all threads) |")
    print("|---|---|---|---|---|")
    for name, t in times.items():
        print(
            f"| {name} | {len(t)} | {np.median(t) * 1e3:.0f} | {np.mean(t) * 1e3:.0f} "
            f"| {np.median(cpu[name]) * 1e3:.0f} |"
        )


def fitness_of(
    T: np.ndarray, a: np.ndarray, b: np.ndarray, spacings: float = 1.5
) -> tuple[float, float]:
    """facecloud's fitness and point-to-point inlier RMSE (mm) of any method's ``T``: the
    fraction of ``a`` whose nearest ``b`` point lies within ``spacings`` median spacings of ``b``."""
    from scipy.spatial import cKDTree

    tree = cKDTree(b)
    spacing = float(np.median(tree.query(b[::10], k=2)[0][:, 1]))
    d, _ = tree.query(a @ T[:3, :3].T + T[:3, 3], distance_upper_bound=spacings * spacing)
    ok = np.isfinite(d)
    return float(ok.mean()), float(np.sqrt(np.mean(d[ok] ** 2))) if ok.any() else float("nan")


def run_consistency(pairs, meths: dict[str, Method]) -> None:
    print(
        "| pair | method | rot \\|T_ab T_ba - I\\| (deg) | trans (mm) | fitness ab / ba "
        "| inlier RMSE ab (mm) | median time (ms) |"
    )
    print("|---|---|---|---|---|---|---|")
    for label, a, b in pairs:
        for name, fn in meths.items():
            Tab, t1 = timed(fn, a, b)
            Tba, t2 = timed(fn, b, a)
            rot, tr = errors(Tab @ Tba, np.eye(4), b.mean(axis=0))
            fab, rmse = fitness_of(Tab, a, b)
            fba, _ = fitness_of(Tba, b, a)
            print(
                f"| {label} | {name} | {rot:.3f} | {tr:.3f} | {fab:.2f} / {fba:.2f} | {rmse:.2f} "
                f"| {np.median([t1, t2]) * 1e3:.0f} |"
            )


def run_restarts(pairs, angles=(0.0, 45.0, 70.0, 100.0)) -> None:
    """Starts turned ``angles`` degrees off the truth about the source centroid: the result
    without restarts (fitness, RMSE in spacings, error) and with the default restarts."""
    from scipy.spatial.transform import Rotation

    print(
        "| pair | start off (deg) | no restarts: rot err (deg) | fitness | inlier RMSE (spacings) "
        "| default: rot err (deg) | fitness | restarts |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for i, (label, a, b, T_true) in enumerate(pairs):
        c = a.mean(axis=0)
        for ang in angles:
            axis = np.random.default_rng(i).normal(size=3)
            D = np.eye(4)
            D[:3, :3] = Rotation.from_rotvec(
                np.radians(ang) * axis / np.linalg.norm(axis)
            ).as_matrix()
            D[:3, 3] = c - D[:3, :3] @ c
            init = T_true @ D
            once = align(
                PointCloud(a), PointCloud(b), RegistrationConfig(max_restarts=0), init=init, rng=0
            )
            full = align(PointCloud(a), PointCloud(b), init=init, rng=0)
            e0 = errors(once.T_target_source, T_true, b.mean(axis=0))[0]
            e1 = errors(full.T_target_source, T_true, b.mean(axis=0))[0]
            print(
                f"| {label} | {ang:.0f} | {e0:.3f} | {once.fitness:.3f} | {once.inlier_rmse / once.spacing:.2f} "
                f"| {e1:.3f} | {full.fitness:.3f} | {full.restarts} |"
            )


def still_skin_bound(exprs_synthetic, exprs_ict, seed: int, thresholds=(0.02, 0.1)) -> None:
    """The noise floor of point-to-plane over the skin that did not move.

    For each pair (one head motion, ``seed``), the source points whose skin moves by
    less than a threshold between the two meshes (from the scans' barycentric
    coordinates) are the only trustworthy ones. With the scanner's noise (std ``s``
    along each viewing ray, on both scans) the point-to-plane residual of such a point
    has variance ``2 s^2 (n . ray)^2``; unweighted least squares over them has
    covariance ``(A^T A)^-1 A^T D A (A^T A)^-1``. Printed: the RMS of the rotation error
    vector (deg) and of the translation (mm, at the still points' centroid).
    """
    from scipy.spatial import cKDTree

    from facecloud.normals import smallest_eigenvector

    neutral, expr, tri = ict_meshes()
    jobs = [("synthetic", e, "neutral", e, None) for e in exprs_synthetic]
    jobs += [("ict", e, neutral, neutral if e == "neutral" else expr[e], tri) for e in exprs_ict]
    print("| pair | skin used | kept | noise 0.1 | noise 0.15 | noise 0.2 |")
    print("|---|---|---|---|---|---|")
    for kind, name, src_face, tgt_face, triangles in jobs:
        s, _, truth = syn.scan_pair(
            src_face, tgt_face, triangles, head_motion=(10.0, 20.0), rng=seed, noise=NOISE
        )
        f, bary = s.attributes["face_index"], s.attributes["barycentric"]
        good = f >= 0
        corners = truth.triangles[f[good]]
        ps = np.einsum("nk,nkc->nc", bary[good], truth.source_vertices[corners])
        pt = np.einsum("nk,nkc->nc", bary[good], truth.target_vertices[corners])
        T = truth.T_target_source
        moved = np.full(len(f), np.inf)
        moved[good] = np.linalg.norm(pt - (ps @ T[:3, :3].T + T[:3, 3]), axis=1)
        xyz = s.xyz
        _, nb = cKDTree(xyz).query(xyz, k=32)
        P = xyz[nb] - xyz[nb].mean(axis=1, keepdims=True)
        n = smallest_eigenvector(np.einsum("mki,mkj->mij", P, P))[1]
        cos2 = np.einsum("ij,ij->i", n, xyz / np.linalg.norm(xyz, axis=1, keepdims=True)) ** 2
        for thr in (np.inf,) if name == "neutral" else thresholds:
            keep = moved < thr
            p = xyz[keep] - xyz[keep].mean(axis=0)
            A = np.hstack([np.cross(p, n[keep]), n[keep]])
            inv = np.linalg.inv(A.T @ A)
            cells = []
            for noise in (0.1, 0.15, 0.2):
                cov = inv @ (A.T * (2 * noise**2 * cos2[keep])) @ A @ inv
                rot = np.degrees(np.sqrt(np.trace(cov[:3, :3])))
                cells.append(f"{rot:.4f} deg, {np.sqrt(np.trace(cov[3:, 3:])):.3f} mm")
            used = "all" if name == "neutral" else f"moves < {thr} mm"
            print(f"| {kind} {name} | {used} | {keep.mean():.2f} | " + " | ".join(cells) + " |")


def real_pairs():
    from facecloud.io import read
    from facecloud.preprocess import crop

    def load(path: Path) -> np.ndarray:
        c = read(path)
        return c.xyz[crop(c, 110.0)].copy()

    st = {n: spacetime_mesh(n) for n in ("neutral", "smile", "disgust", "surprise")}
    for e in ("smile", "disgust", "surprise"):
        s, t, _ = syn.scan_pair(
            st["neutral"][0], st[e][0], st["neutral"][1], head_motion=np.eye(4), rng=0
        )
        yield f"spacetime neutral-{e}", s.xyz.copy(), t.xyz.copy()
    sub = DATA / "rap3df" / "subject_07RI3W42UF"
    for pose in ("left", "right", "up", "down"):
        yield f"rap3df front-{pose}", load(sub / "front_depth.png"), load(sub / f"{pose}_depth.png")
    sub = DATA / "rap3df" / "subject_1NDPQ4Y"
    for cap in ("0Z4ARAV", "5I0DNMN", "KL9LA8B", "PKHOTG9"):
        yield f"rap3df front-{cap}", load(sub / "front_depth.png"), load(sub / f"{cap}_depth.png")


# -- head turns and compound expressions (issue #12) -----------------------------------


def _bench_morph():
    """The generalising suite's cases live in bench_morph.py (this folder)."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import bench_morph

    return bench_morph


def available(meths: dict[str, Method]) -> dict[str, Method]:
    """``meths`` without those whose package is not installed (said once, on stdout)."""
    import importlib.util

    need = {"open3d": "open3d", "sgicp-plane": "small_gicp", "sgicp-gicp": "small_gicp"}
    out = {}
    for name, fn in meths.items():
        if name in need and importlib.util.find_spec(need[name]) is None:
            print(f"# {name}: {need[name]} is not installed, left out")
            continue
        out[name] = fn
    return out


TURN_ANGLES = (15.0, 30.0, 45.0, 60.0)
TURN_PARTS = {
    # part: (procedural expression, ICT channel mixes of bench_morph.MIXES, turn sign, seed offset)
    "tuning": ("smile", ("smile-jaw", "grin-jaw-sneer"), 1.0, 0),
    "validation": ("laugh", ("jaw-smiles-squints",), -1.0, 500),
}


def turn_pairs(part: str, angles, seeds, points: str = "20k"):
    """Head turns of ``angles`` deg (yaw, plus up to 5 deg of tilt and 10 mm, the face kept
    in view; bench_morph.turn_motion) from the neutral face to an expression: the
    procedural face and the ICT face with each of the part's compound expressions at its
    end (tau = 1). Per seed the motions are drawn in that order from one generator."""
    bm = _bench_morph()
    expression, mixes, sign, offset = TURN_PARTS[part]
    cam = camera_for(points)
    P_syn = syn.default_face_pose()
    faces = {"synthetic": (P_syn, P_syn[:3, 3].copy(), syn.face_mesh("neutral").vertices, None)}
    for mix in mixes:
        blend, tri = bm.ict_animation(mix)
        P_ict = syn.pose_in_front(blend(None), frame="y_up")
        faces[mix] = (P_ict, None, blend(None), (blend, tri))
    for angle in angles:
        for seed in seeds:
            gen = np.random.default_rng(seed + offset)
            for kind, (P, centre, V, anim) in faces.items():
                face = bm.apply(P, V).mean(axis=0)
                if centre is None:  # arrays: 80 mm behind the face's centroid (facecloud.synthetic)
                    centre = face + 80.0 * face / np.linalg.norm(face)
                M = bm.turn_motion(sign * angle, centre, face, gen)
                if anim is None:
                    s, t, _ = syn.scan_pair(
                        "neutral", expression, head_motion=M, rng=gen, camera=cam, noise=NOISE
                    )
                    label = f"{part}: synthetic {expression}, turn {sign * angle:+.0f} deg"
                else:
                    blend, tri = anim
                    s, t, _ = syn.scan_pair(
                        blend(0.0),
                        blend(1.0),
                        tri,
                        head_motion=M,
                        rng=gen,
                        camera=cam,
                        noise=NOISE,
                        T_camera_mesh=P,
                    )
                    label = f"{part}: ict {kind}, turn {sign * angle:+.0f} deg"
                yield label, s.xyz.copy(), t.xyz.copy(), M


def run_compound(meths: dict[str, Method], parts: list[str]) -> None:
    """Rigid error on bench_morph's generalising suite (compound expressions, turns) against
    the still-skin oracle (bench_morph.still_skin_oracle): ICP on only the skin that moved
    < 1 mm, started from the truth. Spacetime pairs have no rigid truth and are left out."""
    bm = _bench_morph()
    print(
        "| part | pair | method | rot err (deg) | trans err (mm) | oracle rot (deg) "
        "| oracle trans (mm) | rot / oracle | trans / oracle | time (ms) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|")
    sums: dict[tuple[str, str, str], list[tuple[float, float, float, float]]] = {}
    for case in bm.GENERALISE:
        if case.kind == "spacetime" or case.part not in parts:
            continue
        src, tgt, truth, _ = bm.make_case(case)
        orot, otrans, _ = bm.still_skin_oracle(src, tgt, truth)
        centre = tgt.xyz[~np.asarray(tgt.attributes["outlier"])].mean(axis=0)
        for name, fn in meths.items():
            T, dt = timed(fn, src.xyz.copy(), tgt.xyz.copy())
            rot, trans = errors(T, truth.T_target_source, centre)
            for group in (case.group, "all"):
                sums.setdefault((case.part, group, name), []).append((rot, trans, orot, otrans))
            print(
                f"| {case.part} | {case.name} | {name} | {rot:.3f} | {trans:.2f} | {orot:.3f} "
                f"| {otrans:.2f} | {rot / orot:.2f} | {trans / otrans:.2f} | {dt * 1e3:.0f} |",
                flush=True,
            )
    print(
        "\n| part | pairs | method | n | mean rot / oracle (deg) | mean trans / oracle (mm) "
        "| ratios (target <= 1.25) |"
    )
    print("|---|---|---|---|---|---|---|")
    order = {"tuning": 0, "validation": 1, "expression": 0, "turn": 1, "all": 2}
    for (part, group, name), v in sorted(
        sums.items(), key=lambda kv: (order[kv[0][0]], order[kv[0][1]])
    ):
        r, t, o_r, o_t = np.mean(v, axis=0)
        print(
            f"| {part} | {group} | {name} | {len(v)} | {r:.3f} / {o_r:.3f} | {t:.2f} / {o_t:.2f} "
            f"| {r / o_r:.2f}, {t / o_t:.2f} |"
        )


def run_settle(seeds) -> None:
    """How often ICP reports ``converged`` on real captures, with and without the settle rule.

    ``registration.align`` on the raw range images of subject_1NDPQ4Y, front -> each other
    capture, one run per seed; "tolerance alone" sets ``icp.SETTLE_SPACINGS`` to 0 (the poses
    are the same either way: only the flag differs, and with it the warning of ``facecloud
    align`` and ``morph``).
    """
    from facecloud.io import read
    from facecloud.registration import icp

    sub = DATA / "rap3df" / "subject_1NDPQ4Y"
    src = read(sub / "front_depth.png")
    settle = icp.SETTLE_SPACINGS
    print("| pair | seeds | converged (settle rule) | converged (tolerance alone) | iterations |")
    print("|---|---|---|---|---|")
    totals = [0, 0, 0]
    for cap in ("0Z4ARAV", "5I0DNMN", "KL9LA8B", "PKHOTG9"):
        tgt = read(sub / f"{cap}_depth.png")
        flags, iters = {}, []
        for bound in (settle, 0.0):
            icp.SETTLE_SPACINGS = bound
            try:
                runs = [align(src, tgt, rng=s) for s in seeds]
            finally:
                icp.SETTLE_SPACINGS = settle
            flags[bound] = sum(r.converged for r in runs)
            iters = [r.iterations for r in runs]
        totals = [totals[0] + len(seeds), totals[1] + flags[settle], totals[2] + flags[0.0]]
        print(
            f"| front-{cap} | {len(seeds)} | {flags[settle]} | {flags[0.0]} | "
            f"{min(iters)}-{max(iters)} |"
        )
    print(f"| all | {totals[0]} | {totals[1]} | {totals[2]} | |")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--suite",
        choices=[
            "accuracy",
            "convergence",
            "timing",
            "interleaved",
            "real",
            "restart",
            "bound",
            "turns",
            "compound",
            "settle",
        ],
        default="accuracy",
    )
    p.add_argument("--trials", type=int, default=5, help="random motions per expression")
    p.add_argument("--points", choices=["20k", "40k"], default="20k")
    p.add_argument("--methods", default="facecloud,facecloud-plain,open3d,sgicp-plane,sgicp-gicp")
    p.add_argument("--data", choices=["synthetic", "ict", "both"], default="both")
    p.add_argument("--noise", type=float, default=0.15, help="scanner noise of the scans, mm")
    p.add_argument(
        "--part",
        choices=["tuning", "validation", "both"],
        default="both",
        help="turns, compound: which part of the generalising suite",
    )
    p.add_argument(
        "--first-seed", type=int, default=1000, help="seeds first-seed .. first-seed + trials - 1"
    )
    args = p.parse_args(argv)
    global NOISE
    NOISE = args.noise
    meths = methods(args.methods.split(","))
    print(f"# {' '.join(sys.argv)}")
    print(f"# load average at start: {os.getloadavg()[0]:.2f}")
    seeds = range(args.first_seed, args.first_seed + args.trials)
    if args.suite == "accuracy":
        # a subject's head between two takes: up to 10 degrees and 20 mm
        motion = (10.0, 20.0)
        if args.data in ("synthetic", "both"):
            run_truth(
                synthetic_pairs(
                    ["neutral", "smile", "jaw_open", "surprise", "laugh"],
                    motion,
                    seeds,
                    args.points,
                ),
                meths,
            )
        if args.data in ("ict", "both"):
            run_truth(
                ict_pairs(
                    ["neutral", "mouthSmile_L", "jawOpen", "browInnerUp_L", "cheekPuff_L"],
                    motion,
                    seeds,
                    args.points,
                ),
                meths,
            )
    elif args.suite == "convergence":
        motion = (30.0, 50.0)
        if args.data in ("synthetic", "both"):
            run_truth(synthetic_pairs(["smile"], motion, seeds, args.points), meths)
        if args.data in ("ict", "both"):
            run_truth(ict_pairs(["mouthSmile_L"], motion, seeds, args.points), meths)
    elif args.suite == "timing":
        run_truth(synthetic_pairs(["neutral", "smile"], (10.0, 20.0), seeds, args.points), meths)
    elif args.suite == "interleaved":
        run_interleaved(
            synthetic_pairs(["neutral", "smile"], (10.0, 20.0), seeds, args.points), meths
        )
    elif args.suite == "bound":
        still_skin_bound(
            ["neutral", "smile", "laugh"], ["neutral", "mouthSmile_L", "jawOpen"], seeds[0]
        )
    elif args.suite in ("turns", "compound"):
        parts = ["tuning", "validation"] if args.part == "both" else [args.part]
        meths = available(meths)
        if args.suite == "compound":
            run_compound(meths, parts)
        for part in parts if args.suite == "turns" else []:
            print(f"\n## {part}\n")
            run_truth(turn_pairs(part, TURN_ANGLES, seeds, args.points), meths)
    elif args.suite == "settle":
        run_settle(seeds)
    elif args.suite == "restart":
        run_restarts(synthetic_pairs(["smile", "laugh"], (30.0, 50.0), seeds, args.points))
    else:
        run_consistency(real_pairs(), meths)
    print(f"# load average at end: {os.getloadavg()[0]:.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
