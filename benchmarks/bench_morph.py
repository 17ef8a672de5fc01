"""Local face motion and interpolation: quality against ground truth, and speed.

Quality: pairs of virtual range scans (``facecloud.synthetic.scan_pair``: noise
0.15 mm, 0.3 % outliers, 2 holes, random head motion up to 10 deg / 20 mm on the
target) of the procedural face, ICT-FaceKit expressions (cm -> mm) and the
Spacetime Faces meshes. The method never sees the vertex order; the truth is
each scanned point's face_index + barycentric on the other expression.

Metrics (mm, lower is better except where noted):

* corr    mean distance between where a source point is sent and its true place
* corr_inner  the same over the kept points farther than 2 spacings from the
          preprocessed scan's border
* corr_common the same over the kept points farther than 4 spacings from the RAW
          scan's border: one set of points whether preprocessing trims a band or not
          (``[preprocess] range_boundary_spacings`` 0 or 2), so settings compare fairly
* frame   mean distance of the shown output points at t = 0.25, 0.5, 0.75 to the true
          surface at t (mesh vertices lerped between the expressions, head motion
          interpolated), after a rigid snap of the frame onto it
* blank%  true surface points at t (those either scan saw) with no shown output point
          within 2.5 x the point spacing (mean over the three t)

Methods: ``nn`` (nearest neighbour after ICP, straight-line motion), ``paper``
(ICP + correct corresponding points + eq. 2), ``smooth`` (+ 20 sweeps of
confidence-weighted smoothing of the matched field), ``patch`` (coarse-to-fine
rigid patches of facecloud.local.patch first, + smoothing: the default);
``+lm`` with the true landmarks as a
landmark file would give them, ``+det`` with detected landmarks and the partition, ``+colour``
with the landmarks MediaPipe finds in the scans' colour as ``morph`` uses them (pairs without
colour left out; ``+colour-nodense`` without the face-mesh anchors); ``oracle`` (true correspondences and true head motion),
``oracle-scan`` (the same, each true landing moved onto the target scan's surface: the best a method that
sees only the noisy scans can land),
``copy`` (the preprocessed first scan, moved by the ICP motion only), ``nn-raw`` (ICP + nearest
neighbour on the raw scans, no preprocessing: blanks only),
``cpd`` (pycpd deformable CPD on 2500-point subsamples; corr only, on those).

Usage::

    .venv/bin/python benchmarks/bench_morph.py quality [--cpd] [--methods nn,paper,patch,oracle]
    .venv/bin/python benchmarks/bench_morph.py speed
    .venv/bin/python benchmarks/bench_morph.py glue [--size 200]   # needs open3d (extra "bench")
    .venv/bin/python benchmarks/bench_morph.py generalise [--part tuning|validation] [--only ict] [--texture]
    .venv/bin/python benchmarks/bench_morph.py unorganised   # the pairs as plain PLY (#22)
    .venv/bin/python benchmarks/bench_morph.py colour-turns  # colour anchors across head turns

``generalise`` (issue #12): compound expressions (ICT-FaceKit channels and the procedural
face's controls, several at once, each on its own easing curve, so the true in-between
surface is not the straight line between the keyframes), the Spacetime pairs and head
turns of 30-60 deg, in a TUNING part and a VALIDATION part that share no channel mix,
seed, Spacetime pair or turn (see ``GENERALISE``); each part's means are printed apart.
Per pair also the rigid error (rotation, translation at the target face's centroid)
against the still-skin oracle (:func:`still_skin_oracle`) and each method's p90.
``--texture``: the ICT and Spacetime scans carry a skin texture that moves with the skin
(:func:`skin_texture`), as real captures carry colour (a diagnostic: the suite's scans have
none).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from facecloud.cloud import median_spacing
from facecloud.config import Config
from facecloud.global_motion import head_transform
from facecloud.local.pairing import colour_landmarks
from facecloud.pipeline import Prepared, prepare, segment
from facecloud.preprocess import trim_boundary
from facecloud.registration import interpolate_rigid
from facecloud.synthetic import scan_pair

DATA = Path(
    os.environ.get("FACECLOUD_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)
TS = (0.25, 0.5, 0.75)
# a fixed set of barycentric samples per triangle: a dense true surface
_B = np.array(
    [
        [a, b, 1 - a - b]
        for a in np.linspace(0, 1, 5)
        for b in np.linspace(0, 1, 5)
        if a + b <= 1 + 1e-9
    ]
)


def apply(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def pairs() -> list[tuple[str, object, object, object]]:
    out: list[tuple[str, object, object, object]] = [
        ("synthetic neutral->smile", "neutral", "smile", None),
        ("synthetic neutral->jaw_open", "neutral", "jaw_open", None),
        ("synthetic neutral->surprise", "neutral", "surprise", None),
    ]
    ict = DATA / "ict_facekit" / "ict_face_region_expressions.npz"
    if ict.exists():
        d = np.load(ict)
        names = [str(n) for n in d["expression_names"]]
        for e in ("jawOpen", "mouthSmile_L", "mouthFunnel"):
            out.append(
                (
                    f"ict neutral->{e}",
                    d["neutral"] * 10.0,
                    d["expressions"][names.index(e)] * 10.0,
                    d["triangles"],
                )
            )
    st = DATA / "spacetime_faces"
    if (st / "neutral.ply").exists():
        import plyfile

        def mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
            ply = plyfile.PlyData.read(str(st / f"{name}.ply"))
            v = ply["vertex"]
            V = np.c_[v["x"], v["y"], v["z"]].astype(np.float64)
            F = np.vstack(ply["face"]["vertex_index"]).astype(np.int64)
            return V, F

        Vn, F = mesh("neutral")
        for e in ("smile", "surprise"):
            out.append((f"spacetime neutral->{e}", Vn, mesh(e)[0], F))
    return out


def make_pair(name: str, src_expr, tgt_expr, tri, seed: int):
    from facecloud.synthetic import pose_in_front

    kw = {} if tri is None else {"triangles": tri}
    if name.startswith("ict"):
        kw["T_camera_mesh"] = pose_in_front(src_expr, frame="y_up")  # ICT: y up, looking toward +z
        kw["landmarks"] = ict_landmarks()
    return scan_pair(src_expr, tgt_expr, head_motion=(10.0, 20.0), rng=seed, **kw)


def ict_landmarks() -> dict[str, int]:
    """ICT-FaceKit's 68-point layout -> our landmark names (36/39, 42/45 eyes, 48/54 mouth, 30 nose)."""
    lm = json.loads((DATA / "ict_facekit" / "vertex_indices.json").read_text())[
        "idx_to_landmark_verts"
    ]
    pick = {"nose_tip": 30, "eye_right_outer": 36, "eye_right_inner": 39, "eye_left_inner": 42}
    pick |= {"eye_left_outer": 45, "mouth_right": 48, "mouth_left": 54}
    pick |= {"lip_upper_inner": 62, "lip_lower_inner": 66}
    return {k: int(lm[i]) for k, i in pick.items()}


def true_mesh_at(truth, t: float) -> np.ndarray:
    """Vertices of the true surface at t, in the source scan's frame moved by the interpolated head motion."""
    T = truth.T_target_source
    tgt_in_src_head = apply(np.linalg.inv(T), truth.target_vertices)
    V = (1 - t) * truth.source_vertices + t * tgt_in_src_head
    return apply(interpolate_rigid(T, t), V)


def evaluate(
    name,
    src_raw,
    tgt_raw,
    truth,
    methods,
    config,
    use_cpd,
    *,
    surface_at=None,
    details=False,
    match_seed=0,
) -> dict:
    """One pair: every method's correspondence and frame errors (see the module docstring).

    ``surface_at(t)``: the true surface's vertices at t (camera frame, head moved by the
    interpolated motion); default :func:`true_mesh_at` (vertices on straight lines).
    ``details`` adds the rigid translation error at the target face's centroid and each
    method's 90th percentile of the correspondence error (``generalise``).
    """
    gen = np.random.default_rng(7)
    src, kept = prepare(src_raw, config, gen)
    tgt, tgt_kept = prepare(tgt_raw, config, gen)
    keyframes = Prepared(src, kept, None), Prepared(tgt, tgt_kept, None)  # no k-NN graphs
    T = head_transform(src, tgt, config, gen, force=True)  # measured whatever its fitness
    good = ~np.asarray(src_raw.attributes["outlier"])[kept]
    true_land = truth.source_in_target[kept]
    spacing = median_spacing(src.xyz)
    # the interior: kept points farther than 2 spacings from the preprocessed scan's border
    # (holes, image edge, depth jumps); common: farther than 4 from the raw scan's, the same
    # points whatever border band preprocessing trims
    inner = np.zeros(len(src), dtype=bool)
    inner[trim_boundary(src, 2.0 * spacing, depth_jump=10.0 * spacing)] = True
    far_raw = np.zeros(len(src_raw), dtype=bool)
    far_raw[trim_boundary(src_raw, 4.0 * spacing, depth_jump=10.0 * spacing)] = True
    common = far_raw[kept]
    tri = truth.triangles
    f_all = np.concatenate([src_raw.attributes["face_index"], tgt_raw.attributes["face_index"]])
    b_all = np.concatenate([src_raw.attributes["barycentric"], tgt_raw.attributes["barycentric"]])
    ok = f_all >= 0
    f_all, b_all = f_all[ok], b_all[ok]
    touched = np.unique(f_all)
    refs = {}
    for t in TS:
        V = true_mesh_at(truth, t) if surface_at is None else surface_at(t)
        dense = np.einsum("bk,fkd->fbd", _B, V[tri[touched]]).reshape(-1, 3)
        seen = np.einsum("nk,nkd->nd", b_all, V[tri[f_all]])
        refs[t] = (cKDTree(dense), seen, V[tri[touched]])
    row = {
        "pair": name,
        "n_source": len(src),
        "n_target": len(tgt),
        "spacing": spacing,
        "rot_err_deg": float(
            np.degrees(
                np.arccos(
                    np.clip((np.trace(T[:3, :3].T @ truth.T_target_source[:3, :3]) - 1) / 2, -1, 1)
                )
            )
        ),
        "motion": float(
            np.nanmean(
                np.linalg.norm(
                    true_land[good] - apply(truth.T_target_source, src.xyz[good]), axis=1
                )
            )
        ),
    }
    if details:
        E = T @ np.linalg.inv(truth.T_target_source)
        centre = tgt_raw.xyz[~np.asarray(tgt_raw.attributes["outlier"])].mean(axis=0)
        row["trans_err_mm"] = float(np.linalg.norm(E[:3, :3] @ centre + E[:3, 3] - centre))
    for method in methods:
        t0 = time.perf_counter()
        if method == "copy":  # the first scan, moved rigidly, at every t
            Tm = T
            land = apply(T, src.xyz)
        elif method == "nn-raw":  # ICP + nearest neighbour on the raw scans (no preprocessing)
            Tm = T
            _, j = cKDTree(tgt_raw.xyz).query(apply(T, src_raw.xyz), workers=-1)
            land = tgt_raw.xyz[j]
        elif method in ("oracle", "oracle-scan"):
            Tm = truth.T_target_source
            land = true_land.copy()
            land[~good] = apply(Tm, src.xyz[~good])
            if method == "oracle-scan":
                # the true landing moved onto the target scan's surface (the tangent plane of
                # its nearest scanned point): what perfect correspondences give a method that
                # sees only the scans, whose target surface carries the scanner's noise
                # (only where the scan has surface within 2 spacings: not over its holes)
                d, j = cKDTree(tgt.xyz).query(land, workers=-1)
                off = np.einsum("nd,nd->n", land - tgt.xyz[j], tgt.normals[j])
                land = land - np.where(d <= 2.0 * spacing, off, 0.0)[:, None] * tgt.normals[j]
        elif method == "nn":
            Tm = T
            _, j = cKDTree(tgt.xyz).query(apply(T, src.xyz), workers=-1)
            land = tgt.xyz[j]
        else:
            import copy

            cfg = copy.deepcopy(config)
            base, _, extra = method.partition("+")
            # "paper": exactly the paper's local motion; "smooth": + the smoothed field;
            # "patch": the settings' own (default)
            cfg.match.method = "patch" if base == "patch" else "paper"
            if base != "patch":
                cfg.match.smooth = 20 if base == "smooth" else 0
            marks = None
            if extra == "lm":  # true landmarks, through the landmark-file path
                if not truth.source_landmarks:
                    continue
                marks = (dict(truth.source_landmarks), dict(truth.target_landmarks))
            elif extra == "det":  # detected landmarks + partition
                cfg.match.partition = True
            Tm = T
            if extra in ("colour", "colour-nodense"):  # landmarks from colour, as morph finds them
                cfg.match.partition = config.match.partition
                cfg.landmarks.colour = "auto"  # as the default, whatever --config says
                cfg.landmarks.colour_dense = extra == "colour"
                marks = (colour_landmarks(src_raw, cfg), colour_landmarks(tgt_raw, cfg))
                if marks[0] is None or marks[1] is None:
                    continue
                Tm = head_transform(src, tgt, cfg, np.random.default_rng(7), marks)
            seg = segment(*keyframes, cfg, T_target_source=Tm, rng=match_seed, landmarks=marks)
            land = apply(Tm, seg.xyz0[: len(src)] + seg.d_xyz[: len(src)])
        elapsed = time.perf_counter() - t0
        if method == "nn-raw":
            d_raw = apply(np.linalg.inv(Tm), land) - src_raw.xyz
            blanks = []
            for t in TS:
                pts = apply(interpolate_rigid(Tm, t), src_raw.xyz + t * d_raw)
                tree, seen, _ = refs[t]
                pts = apply(snap(pts, tree), pts)
                d, _ = cKDTree(pts).query(seen, workers=-1)
                blanks.append(float(np.mean(d > 2.5 * spacing) * 100))
            row[method] = {"blank%": float(np.mean(blanks)), "time_s": time.perf_counter() - t0}
            continue
        err = np.linalg.norm(land - true_land, axis=1)[good]
        res = {"corr": float(np.mean(err)), "corr_median": float(np.median(err)), "time_s": elapsed}
        res["corr_inner"] = float(np.mean(np.linalg.norm(land - true_land, axis=1)[good & inner]))
        res["corr_common"] = float(np.mean(np.linalg.norm(land - true_land, axis=1)[good & common]))
        if details:
            res["corr_p90"] = float(np.percentile(err, 90))
        if method in ("oracle", "oracle-scan", "nn", "copy"):
            d_src = apply(np.linalg.inv(Tm), land) - src.xyz

            def frame(t, Tm=Tm, d_src=d_src):
                pts = apply(interpolate_rigid(Tm, t), src.xyz + t * d_src)
                return pts, np.ones(len(pts), dtype=bool)
        else:

            def frame(t, seg=seg):
                cloud = seg.frame(t)
                opacity = cloud.attributes.get("opacity")
                return cloud.xyz, np.ones(len(cloud), bool) if opacity is None else opacity >= 0.5

        accs, blanks, extras = [], [], []
        n_src = len(src)  # the rest of a frame: target points no source point covers
        for t in TS:
            pts, shown = frame(t)  # points fading in or out count where at least half shown
            tree, seen, faces = refs[t]
            pts = apply(snap(pts[shown], tree), pts)
            dist = surface_distance(pts[shown], tree, faces)
            accs.append(float(np.mean(dist)))
            if len(pts) > n_src:
                src_shown = shown[:n_src]
                dist_all = np.full(len(pts), np.nan)
                dist_all[shown] = dist
                extras.append(
                    (
                        float(np.nanmean(dist_all[:n_src][src_shown])),
                        float(np.nanmean(dist_all[n_src:])),
                    )
                )
            d, _ = cKDTree(pts[shown]).query(seen, workers=-1)
            blanks.append(float(np.mean(d > 2.5 * spacing) * 100))
        res["frame"] = float(np.mean(accs))
        if extras:  # frame accuracy of the source points and of the target-only ones
            res["frame_src"], res["frame_extra"] = (float(v) for v in np.mean(extras, axis=0))
        res["blank%"] = float(np.mean(blanks))
        row[method] = res
    if use_cpd:
        row["cpd"] = run_cpd(src, tgt, T, true_land, good, n=use_cpd)
    return row


def surface_distance(pts: np.ndarray, tree: cKDTree, faces: np.ndarray, k: int = 16) -> np.ndarray:
    """Exact distance of every point to the true surface (the triangles ``faces``, (m, 3, 3)).

    ``tree`` holds the ``len(_B)`` dense samples of each triangle in order; the
    triangles of the ``k`` nearest samples are the candidates. (Until session 3
    the metric was the distance to the nearest sample, which on the coarser
    meshes, ICT-FaceKit and Spacetime Faces with 2.7-2.9 mm edges, added
    ~0.2 mm of sampling error to every method.)
    """
    _, j = tree.query(pts, k=k, workers=-1)
    tri = faces[j // len(_B)]  # (n, k, 3, 3)
    p = np.broadcast_to(pts[:, None, :], (*tri.shape[:2], 3))
    return np.min(
        _point_triangle_distance(p, tri[..., 0, :], tri[..., 1, :], tri[..., 2, :]), axis=1
    )


def _point_triangle_distance(p, a, b, c):
    """Distance from points ``p`` to triangles ``(a, b, c)`` (arrays of shape (..., 3))."""

    def seg(p, u, v):
        e = v - u
        s = np.clip(
            np.einsum("...d,...d->...", p - u, e)
            / np.maximum(np.einsum("...d,...d->...", e, e), 1e-300),
            0,
            1,
        )
        return np.linalg.norm(p - (u + s[..., None] * e), axis=-1)

    n = np.cross(b - a, c - a)
    area2 = np.linalg.norm(n, axis=-1)
    nh = n / np.maximum(area2, 1e-300)[..., None]
    off = np.einsum("...d,...d->...", p - a, nh)
    q = p - off[..., None] * nh  # the projection on the triangle's plane
    # inside when q is on the inner side of all three edges
    inside = area2 > 1e-12
    for u, v in ((a, b), (b, c), (c, a)):
        inside &= np.einsum("...d,...d->...", np.cross(v - u, q - u), nh) >= 0
    edges = np.minimum(np.minimum(seg(p, a, b), seg(p, b, c)), seg(p, c, a))
    return np.where(inside, np.abs(off), edges)


def snap(pts: np.ndarray, tree: cKDTree, iterations: int = 10) -> np.ndarray:
    """Rigid snap of a frame onto the true surface: trimmed point-to-point ICP from identity."""
    T = np.eye(4)
    for _ in range(iterations):
        moved = apply(T, pts)
        d, j = tree.query(moved, workers=-1)
        ok = d <= np.quantile(d, 0.9)
        a, b = moved[ok], tree.data[j[ok]]
        ca, cb = a.mean(0), b.mean(0)
        U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        R = Vt.T @ D @ U.T
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = R, cb - R @ ca
        T = step @ T
    return T


def run_cpd(src, tgt, T, true_land, good, n: int = 2500) -> dict:
    from pycpd import DeformableRegistration

    rng = np.random.default_rng(3)
    i = rng.choice(np.flatnonzero(good), size=min(n, good.sum()), replace=False)
    j = rng.choice(len(tgt), size=min(n, len(tgt)), replace=False)
    t0 = time.perf_counter()
    reg = DeformableRegistration(
        X=tgt.xyz[j], Y=apply(T, src.xyz[i]), alpha=2.0, beta=2.0, max_iterations=60
    )
    moved, _ = reg.register()
    elapsed = time.perf_counter() - t0
    err = np.linalg.norm(moved - true_land[i], axis=1)
    return {
        "corr": float(np.mean(err)),
        "corr_median": float(np.median(err)),
        "time_s": elapsed,
        "points": len(i),
    }


def _config(args) -> Config:
    """The settings the methods run with: ``--config`` (a facecloud TOML), else the defaults."""
    from facecloud.config import load_config

    return load_config(args.config) if args.config else Config()


def quality(args) -> None:
    methods = args.methods.split(",")
    config = _config(args)
    rows = []
    for k, (name, a, b, tri) in enumerate(pairs()):
        if args.only and args.only not in name:
            continue
        src_raw, tgt_raw, truth = make_pair(name, a, b, tri, seed=args.first_seed + k)
        row = evaluate(
            name, src_raw, tgt_raw, truth, methods, config, args.cpd, match_seed=args.match_seed
        )
        rows.append(row)
        cells = [
            f"{m}: corr {row[m]['corr']:.2f} frame {row[m].get('frame', float('nan')):.3f}"
            + (
                f" (source pts {row[m]['frame_src']:.3f}, target-only {row[m]['frame_extra']:.3f})"
                if "frame_extra" in row[m]
                else ""
            )
            + f" blank {row[m].get('blank%', float('nan')):.2f}% ({row[m]['time_s']:.1f}s)"
            for m in [*methods, *(["cpd"] if args.cpd else [])]
            if m in row
        ]
        print(
            f"{name} [{row['n_source']} pts, motion {row['motion']:.2f} mm, ICP rot err {row['rot_err_deg']:.2f} deg]",
            flush=True,
        )
        for c in cells:
            print("   ", c, flush=True)
    print("\nmean over pairs:")
    for m in [*methods, *(["cpd"] if args.cpd else [])]:
        have = [r for r in rows if m in r]
        vals = {
            key: np.mean([r[m][key] for r in have if key in r[m]])
            for key in (
                "corr",
                "corr_inner",
                "corr_common",
                "frame",
                "frame_src",
                "frame_extra",
                "blank%",
            )
            if any(key in r[m] for r in have)
        }
        vals["pairs"] = len(have)
        print(f"  {m:7s} " + "  ".join(f"{k} {v:.3f}" for k, v in vals.items()))
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def speed(args) -> None:
    from facecloud.pipeline import morph
    from facecloud.synthetic import default_camera

    size = args.size
    cam = default_camera(size, size, focal=args.focal * size / 200.0)
    src, tgt, _ = scan_pair("neutral", "smile", head_motion=(10.0, 20.0), rng=1, camera=cam)
    print(
        f"{size}x{size} scans: {len(src)} and {len(tgt)} points; load {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    times = np.linspace(0, 1, 30)
    rss0 = peak_rss_mb()
    cpu0 = time.process_time()
    t0 = time.perf_counter()
    frames = morph([src, tgt], times, rng=1)
    elapsed = time.perf_counter() - t0
    cpu = time.process_time() - cpu0
    print(
        f"morph into 30 frames: {elapsed:.2f} s wall, {cpu:.2f} s CPU, {len(frames[0])} points a frame, "
        f"peak RSS {peak_rss_mb():.0f} MB (before morph {rss0:.0f} MB); load {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    del frames
    # where the time goes (same work, stage by stage)
    cfg = Config()
    gen = np.random.default_rng(1)
    t = time.perf_counter()
    a, a_kept = prepare(src, cfg, gen)
    b, b_kept = prepare(tgt, cfg, gen)
    t_prep = time.perf_counter() - t
    t = time.perf_counter()
    T = head_transform(a, b, cfg, gen)
    t_align = time.perf_counter() - t
    t = time.perf_counter()
    seg = segment(
        Prepared(a, a_kept, None), Prepared(b, b_kept, None), cfg, T_target_source=T, rng=gen
    )
    t_local = time.perf_counter() - t
    t = time.perf_counter()
    for u in times:
        seg.frame(float(u))
    t_frames = time.perf_counter() - t
    print(
        f"  stages: preprocess+normals {t_prep:.2f} s, align {t_align:.2f} s, "
        f"local motion + interpolation setup {t_local:.2f} s, 30 frames {t_frames:.2f} s",
        flush=True,
    )
    # the command line end to end: a fresh process reads the two scans as PLY and
    # writes 30 binary PLY frames + frames.json (wall from the parent, CPU and peak
    # RSS of the child from wait4; 5 runs, 1 above 200k points)
    import shutil
    import statistics
    import subprocess
    import tempfile

    from facecloud.io import write

    exe = Path(sys.executable).with_name("facecloud")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "facecloud"]
    cmd += ["morph", "a.ply", "b.ply", "--frames", "30", "--out", "out"]
    runs, loads = [], []
    with tempfile.TemporaryDirectory() as tmp:
        write(src, Path(tmp) / "a.ply")
        write(tgt, Path(tmp) / "b.ply")
        for _ in range(5 if len(src) <= 200_000 else 1):
            shutil.rmtree(Path(tmp) / "out", ignore_errors=True)
            loads.append(os.getloadavg()[0])
            t = time.perf_counter()
            proc = subprocess.Popen(cmd, cwd=tmp)
            _, status, usage = os.wait4(proc.pid, 0)
            wall = time.perf_counter() - t
            proc.returncode = os.waitstatus_to_exitcode(status)
            if proc.returncode != 0:
                raise SystemExit(f"facecloud morph failed with exit code {proc.returncode}")
            runs.append((wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024.0))
    walls, cpus, rss = zip(*runs, strict=True)
    print(
        f"facecloud morph a.ply b.ply --frames 30 (CLI, end to end, {len(runs)} runs): "
        f"median {statistics.median(walls):.2f} s wall (min {min(walls):.2f}, max {max(walls):.2f}), "
        f"median {statistics.median(cpus):.2f} s CPU, peak RSS {max(rss):.0f} MB; "
        f"load {min(loads):.2f}-{max(loads):.2f}",
        flush=True,
    )


GLUE = """# the Open3D glue process a user would write: ICP + nearest neighbour + straight lines
import sys
import numpy as np
import open3d as o3d
from scipy.spatial import cKDTree

a, b = (o3d.io.read_point_cloud(x) for x in sys.argv[1:3])
out = sys.argv[3]
for c in (a, b):
    c.estimate_normals(o3d.geometry.KDTreeSearchParamKNN(16))
s = float(np.median(a.compute_nearest_neighbor_distance()))
init = np.eye(4)
init[:3, 3] = b.get_center() - a.get_center()
est = o3d.pipelines.registration.TransformationEstimationPointToPlane()
crit = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=50)
T = o3d.pipelines.registration.registration_icp(a, b, 3.0 * s, init, est, crit).transformation
P = np.asarray(a.points)
moved = P @ T[:3, :3].T + T[:3, 3]
Q = np.asarray(b.points)
j = cKDTree(Q).query(moved, workers=-1)[1]
cols = np.asarray(a.colors) if a.has_colors() else None
for k, t in enumerate(np.linspace(0.0, 1.0, 30)):
    f = o3d.geometry.PointCloud(o3d.utility.Vector3dVector((1 - t) * P + t * Q[j]))
    if cols is not None:
        f.colors = o3d.utility.Vector3dVector(cols)
    o3d.io.write_point_cloud(f"{out}/frame_{k:04d}.ply", f)
"""


def glue(args) -> None:
    """``facecloud morph`` of a small pair against the Open3D glue (#12 item 6), end to end.

    Both in fresh processes, alternating, ``--runs`` each: read two PLY scans, 30 frames
    out as binary PLY (``--config``: a TOML config the morph command reads). The glue (:data:`GLUE`): Open3D normals, point-to-plane ICP from
    the centroid offset, each source point's nearest target point (scipy), straight lines.
    """
    import statistics
    import subprocess
    import tempfile

    from facecloud.io import write
    from facecloud.synthetic import default_camera

    size = args.size
    cam = default_camera(size, size, focal=1400.0 * size / 200.0)
    src, tgt, _ = scan_pair("neutral", "smile", head_motion=(10.0, 20.0), rng=1, camera=cam)
    exe = Path(sys.executable).with_name("facecloud")
    fc = [str(exe)] if exe.exists() else [sys.executable, "-m", "facecloud"]
    times: dict[str, list[float]] = {"facecloud": [], "glue": []}
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        write(src, tmp / "a.ply")
        write(tgt, tmp / "b.ply")
        (tmp / "glue.py").write_text(GLUE)
        cmds = {
            "facecloud": [*fc, "morph", "a.ply", "b.ply", "--frames", "30", "--out", "out"]
            + (["--config", str(Path(args.config).resolve())] if args.config else []),
            "glue": [sys.executable, "glue.py", "a.ply", "b.ply", "glue_out"],
        }
        load = os.getloadavg()[0]
        for _ in range(args.runs):
            for name, cmd in cmds.items():
                out = tmp / ("out" if name == "facecloud" else "glue_out")
                if out.exists():
                    import shutil

                    shutil.rmtree(out)
                if name == "glue":
                    out.mkdir()
                t = time.perf_counter()
                subprocess.run(cmd, cwd=tmp, check=True, capture_output=True)
                times[name].append(time.perf_counter() - t)
    med = {k: statistics.median(v) for k, v in times.items()}
    print(
        f"{size}x{size} scans, {len(src)} and {len(tgt)} points; {args.runs} runs each, "
        f"alternating; load {load:.2f}-{os.getloadavg()[0]:.2f}"
    )
    for k, v in times.items():
        print(f"  {k}: median {med[k]:.2f} s (min {min(v):.2f}, max {max(v):.2f})")
    print(f"  facecloud / glue: {med['facecloud'] / med['glue']:.2f}x (target <= 1)")


def search(args) -> None:
    """GridIndex (the paper's grid) vs cKDTree: same neighbours? how fast?"""
    from facecloud.local.search import GridIndex
    from facecloud.synthetic import default_camera, scan

    for size in args.sizes:
        cam = default_camera(size, size, focal=1400.0 * size / 200.0)
        from facecloud.synthetic import face_mesh

        m = face_mesh("neutral")
        a = scan(m, camera=cam, rng=1).xyz
        b = scan(face_mesh("smile"), camera=cam, rng=2).xyz
        sp = median_spacing(a)
        for k in (1, 8):
            t0 = time.perf_counter()
            tree = cKDTree(a)
            dt, it = tree.query(b, k=k, workers=-1)
            t_tree = time.perf_counter() - t0
            t0 = time.perf_counter()
            grid = GridIndex(a, 2.5 * sp)
            dg, _ = grid.query(b, k)
            t_grid = time.perf_counter() - t0
            dt, it = dt.reshape(len(b), k), it.reshape(len(b), k)
            exact = dt[:, -1] <= grid.cell
            same = np.mean(np.all(np.isclose(dg[exact], dt[exact]), axis=1)) * 100
            print(
                f"{len(a)} pts, k={k}: kdtree {t_tree * 1000:.0f} ms, grid {t_grid * 1000:.0f} ms "
                f"(build+query); within-bound queries {exact.mean() * 100:.2f}%, identical distances there {same:.2f}%; "
                f"load {os.getloadavg()[0]:.2f}",
                flush=True,
            )


def landmarks(args) -> None:
    """Landmark detection error (mm) against the truth: ICT-FaceKit's 68-point layout and the procedural face."""
    from facecloud.config import LandmarkConfig
    from facecloud.local.landmarks import LANDMARKS, detect_landmarks
    from facecloud.synthetic import pose_in_front

    d = np.load(DATA / "ict_facekit" / "ict_face_region_expressions.npz")
    names = [str(n) for n in d["expression_names"]]
    cases = []
    for e in ("neutral", "jawOpen", "mouthSmile_L", "eyeBlink_L", "mouthFunnel", "browInnerUp_L"):
        V = d["neutral"] * 10.0 if e == "neutral" else d["expressions"][names.index(e)] * 10.0
        pose = pose_in_front(d["neutral"] * 10.0, frame="y_up")
        s, _, tr = scan_pair(
            V,
            V,
            d["triangles"],
            head_motion=(10.0, 20.0),
            rng=5,
            T_camera_mesh=pose,
            landmarks=ict_landmarks(),
        )
        cases.append((f"ict {e}", s, tr.source_landmarks))
    for e in ("neutral", "smile", "jaw_open", "surprise"):
        s, _, tr = scan_pair(e, e, head_motion=(10.0, 20.0), rng=5)
        cases.append((f"synthetic {e}", s, tr.source_landmarks))
    errs = {k: [] for k in LANDMARKS}
    seconds = []
    print("case | " + " | ".join(LANDMARKS) + " | mean")
    for name, cloud, truth in cases:
        if args.geometric:  # an unorganised cloud: no pixel grid, borders from the geometric test
            cloud = cloud.replace(
                attributes={k: v for k, v in cloud.attributes.items() if k != "pixel"}
            )
        c, _ = prepare(cloud, Config(), np.random.default_rng(0))
        t0 = time.perf_counter()
        found = detect_landmarks(c, LandmarkConfig())
        seconds.append((time.perf_counter() - t0, len(c)))
        e = {k: float(np.linalg.norm(found[k] - truth[k])) for k in LANDMARKS}
        for k in LANDMARKS:
            errs[k].append(e[k])
        print(
            f"{name} | "
            + " | ".join(f"{e[k]:.1f}" for k in LANDMARKS)
            + f" | {np.mean(list(e.values())):.1f}"
        )
    print(
        "mean | "
        + " | ".join(f"{np.mean(errs[k]):.1f}" for k in LANDMARKS)
        + f" | {np.mean([np.mean(v) for v in errs.values()]):.1f}"
    )
    t, n = np.array(seconds).T
    print(
        f"detect_landmarks: median {np.median(t):.3f} s, max {t.max():.3f} s per scan "
        f"({n.min():.0f}-{n.max():.0f} points), load {os.getloadavg()[0]:.1f}"
    )


# -- the generalising suite (#12) -------------------------------------------------------
#
# Compound expressions (several channels at once, each on its own easing curve), the
# Spacetime pairs and head turns, in two parts: TUNING (try changes on it) and
# VALIDATION (other channel mixes, another warped identity, other Spacetime pairs,
# other seeds and turns; report it, never tune on it).

EASE = {
    "linear": lambda u: u,
    "smooth": lambda u: u * u * (3.0 - 2.0 * u),
    "in": lambda u: u * u,
    "out": lambda u: 1.0 - (1.0 - u) ** 2,
}


@dataclass(frozen=True)
class Channel:
    """One expression channel's weight over the animation time tau in [0, 1]: from ``start``
    to ``end`` between tau = ``t0`` and ``t1`` on the easing curve ``ease``, flat outside."""

    name: str
    start: float
    end: float
    t0: float = 0.0
    t1: float = 1.0
    ease: str = "smooth"

    def at(self, tau: float) -> float:
        u = float(np.clip((tau - self.t0) / (self.t1 - self.t0), 0.0, 1.0))
        return self.start + (self.end - self.start) * EASE[self.ease](u)


C = Channel
MIXES: dict[str, tuple[Channel, ...]] = {
    # tuning mixes
    "smile-jaw": (
        C("jawOpen", 0, 0.4, 0, 0.8),
        C("mouthSmile_L", 0, 0.7, 0.1, 1, "out"),
        C("mouthSmile_R", 0, 0.6, 0, 0.9, "in"),
        C("cheekSquint_L", 0, 0.4, 0.3, 1),
        C("cheekSquint_R", 0, 0.3, 0.4, 1),
        C("browInnerUp_L", 0.3, 0, 0, 0.6, "linear"),
        C("browInnerUp_R", 0.3, 0, 0, 0.6, "linear"),
    ),
    "pucker-blink-brow": (
        C("mouthPucker", 0, 0.7),
        C("eyeBlink_L", 0, 0.8, 0.4, 1, "in"),
        C("eyeBlink_R", 0, 0.6, 0.5, 1, "in"),
        C("browDown_L", 0, 0.5, 0, 0.7, "out"),
        C("browDown_R", 0, 0.4, 0.1, 0.8, "out"),
        C("noseSneer_L", 0, 0.3),
    ),
    "grin-jaw-sneer": (
        C("jawOpen", 0, 0.7, 0, 0.9),
        C("mouthSmile_L", 0, 0.8, 0, 1, "out"),
        C("mouthSmile_R", 0, 0.8, 0.1, 1, "out"),
        C("mouthUpperUp_L", 0, 0.4, 0.2, 1),
        C("mouthUpperUp_R", 0, 0.4, 0.2, 1),
        C("cheekSquint_L", 0, 0.6, 0.3, 1, "in"),
        C("cheekSquint_R", 0, 0.5, 0.3, 1, "in"),
        C("noseSneer_L", 0, 0.4, 0.4, 1),
        C("browOuterUp_L", 0, 0.5, 0, 0.7, "linear"),
        C("browOuterUp_R", 0, 0.5, 0, 0.7, "linear"),
    ),
    "laugh": (
        C("smile", 0, 0.8, 0, 1, "out"),
        C("jaw_open", 0, 0.5, 0.2, 1),
        C("eye_close", 0, 0.3, 0.5, 1, "in"),
        C("brow_raise", 0.4, 0, 0, 1, "linear"),
    ),
    # validation mixes (the first is the held-out case of issue #12)
    "jaw-smiles-squints": (
        C("jawOpen", 0, 0.55, 0, 0.9),
        C("mouthSmile_L", 0, 0.6, 0, 0.8, "out"),
        C("mouthSmile_R", 0, 0.7, 0.1, 1, "out"),
        C("eyeSquint_L", 0, 0.5, 0.3, 1, "in"),
        C("eyeSquint_R", 0, 0.4, 0.2, 1, "in"),
        C("cheekSquint_L", 0, 0.5, 0.2, 1),
        C("cheekSquint_R", 0, 0.45, 0.25, 1),
        C("browInnerUp_L", 0.5, 0, 0, 0.7, "out"),
        C("browOuterUp_R", 0.4, 0, 0, 1, "linear"),
    ),
    "stretch-funnel-wide": (
        C("mouthStretch_L", 0, 0.6),
        C("mouthStretch_R", 0, 0.5, 0, 1, "in"),
        C("mouthFunnel", 0, 0.4, 0.3, 1, "out"),
        C("jawLeft", 0, 0.3),
        C("mouthLowerDown_L", 0, 0.4, 0.2, 0.9),
        C("mouthLowerDown_R", 0, 0.4, 0.2, 0.9),
        C("eyeWide_L", 0, 0.6, 0, 1, "out"),
        C("eyeWide_R", 0, 0.5, 0, 1, "out"),
        C("browOuterUp_L", 0, 0.5),
    ),
    "frown-pucker": (
        C("frown", 0, 0.7),
        C("pucker", 0, 0.6, 0, 1, "out"),
        C("brow_raise", 0.5, 0, 0, 1, "linear"),
        C("eye_close", 0, 0.4, 0.3, 1, "in"),
        C("jaw_open", 0, 0.25, 0.5, 1),
    ),
}
del C


@dataclass(frozen=True)
class Case:
    """One pair of the generalising suite: keyframes at tau0 and tau1 of an animation."""

    part: str  # "tuning" | "validation"
    kind: str  # "ict" | "ict-warped" | "procedural" | "spacetime"
    what: str  # a MIXES key, or "neutral->smile" for Spacetime
    seed: int
    tau: tuple[float, float] = (0.0, 1.0)
    turn_deg: float = 0.0  # 0: a random head motion (10 deg, 20 mm); else a yaw turn

    @property
    def group(self) -> str:
        return "turn" if self.turn_deg else "expression"

    @property
    def name(self) -> str:
        span = "" if self.tau == (0.0, 1.0) else f" tau {self.tau[0]:g}->{self.tau[1]:g}"
        turn = f" turn {self.turn_deg:+g} deg" if self.turn_deg else ""
        return f"{self.kind} {self.what}{span}{turn}"


GENERALISE: tuple[Case, ...] = (
    Case("tuning", "ict", "smile-jaw", 300),
    Case("tuning", "ict", "pucker-blink-brow", 301),
    Case("tuning", "ict", "smile-jaw", 302, tau=(0.4, 1.0)),
    Case("tuning", "procedural", "laugh", 303),
    Case("tuning", "spacetime", "smile->surprise", 304),
    Case("tuning", "ict", "pucker-blink-brow", 305, turn_deg=30.0),
    Case("validation", "ict", "jaw-smiles-squints", 400),
    Case("validation", "ict", "stretch-funnel-wide", 401),
    Case("validation", "ict-warped", "jaw-smiles-squints", 402),
    Case("validation", "ict", "stretch-funnel-wide", 403, tau=(0.3, 1.0)),
    Case("validation", "procedural", "frown-pucker", 404),
    Case("validation", "spacetime", "neutral->disgust", 405),
    Case("validation", "spacetime", "disgust->smile", 406),
    Case("validation", "ict", "jaw-smiles-squints", 407, turn_deg=-45.0),
    Case("validation", "procedural", "frown-pucker", 408, turn_deg=60.0),
)
"""The suite. Tuning and validation share no channel mix, seed, Spacetime pair or turn."""

COLOUR_TURNS: tuple[Case, ...] = tuple(
    Case(part, "procedural", mix, seed, turn_deg=deg)
    for part, mix, cases in (
        ("tuning", "laugh", ((350, 0), (351, 20), (352, -30), (353, 40), (354, -45), (355, 50))),
        ("tuning", "laugh", ((321, 35), (322, -45), (323, 50), (324, 0))),
        (
            "validation",
            "frown-pucker",
            ((450, 0), (451, -20), (452, 30), (453, -40), (454, 45), (455, -50), (456, 55)),
        ),
        ("validation", "frown-pucker", ((457, 0),)),
    )
    for seed, deg in cases
)
"""``colour-turns``: the procedural face (whose scans carry colour that MediaPipe finds a face
in) turned 0-55 deg between its two scans (a turn of 0: a random head motion of 10 deg)."""


def warp_identity(V: np.ndarray) -> np.ndarray:
    """A smooth warp of the ICT face (mm, y up): another face shape for validation (a
    proxy for an unseen identity: wider, shorter, deeper, a low bump across the cheeks)."""
    x, y, z = V[:, 0], V[:, 1], V[:, 2]
    c = V.mean(axis=0)
    return np.column_stack(
        [
            c[0] + 1.08 * (x - c[0]),
            c[1] + 0.94 * (y - c[1]) + 3.0 * np.sin((x - c[0]) / 25.0),
            c[2] + 1.05 * (z - c[2]) + 2.0 * np.cos((y - c[1]) / 30.0),
        ]
    )


def turn_motion(
    deg: float, centre: np.ndarray, face: np.ndarray, rng: np.random.Generator
) -> np.ndarray:
    """A head turn (camera frame): ``deg`` about the vertical axis through ``centre`` (3,),
    then a tilt of up to 5 deg about a random axis and up to 10 mm of translation; the
    sideways shift of the face centroid ``face`` (3,) taken out, so the face stays in the
    virtual camera's view (a subject turning in front of a sensor that frames the face)."""
    from facecloud.synthetic import head_motion_transform

    a = np.radians(deg)
    Y = np.eye(4)
    Y[:3, :3] = [[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]]
    Y[:3, 3] = centre - Y[:3, :3] @ centre
    M = head_motion_transform(5.0, 10.0, centre, rng) @ Y
    M[0, 3] -= (M[:3, :3] @ face + M[:3, 3] - face)[0]
    return M


def _motion(case: Case, centre: np.ndarray, face: np.ndarray, gen: np.random.Generator):
    return turn_motion(case.turn_deg, centre, face, gen) if case.turn_deg else (10.0, 20.0)


def ict_animation(mix: str, warped: bool = False):
    """(blend, triangles) of an ICT-FaceKit animation (mm, y up): ``blend(tau)`` the
    vertices at animation time tau, the blendshapes weighted by ``MIXES[mix]``'s curves
    (``blend(None)``: the neutral face), ``warped`` through :func:`warp_identity`."""
    d = np.load(DATA / "ict_facekit" / "ict_face_region_expressions.npz")
    names = [str(n) for n in d["expression_names"]]
    N = d["neutral"] * 10.0
    channels = MIXES[mix]
    deltas = {c.name: d["expressions"][names.index(c.name)] * 10.0 - N for c in channels}
    warp = warp_identity if warped else (lambda V: V)

    def blend(tau: float | None) -> np.ndarray:
        if tau is None:
            return warp(N)
        return warp(N + sum(c.at(tau) * deltas[c.name] for c in channels))

    return blend, d["triangles"]


def skin_texture(vertices: np.ndarray, seed: int = 11) -> np.ndarray:
    """(V, 3) colours in [0, 1] that move with the skin: a skin tone times ``1 + 0.2 z``,
    ``z`` a unit-variance random field over the vertices smoothed twice over 8 neighbours
    (blotches of ~5 mm on ICT's 2.7 mm edges)."""
    z = np.random.default_rng(seed).standard_normal(len(vertices))
    _, nb = cKDTree(vertices).query(vertices, k=8)
    for _ in range(2):
        z = z[nb].mean(axis=1)
    z = (z - z.mean()) / z.std()
    return np.clip(np.array([0.80, 0.62, 0.52]) * (1.0 + 0.2 * z[:, None]), 0.0, 1.0)


def make_case(case: Case, texture: bool = False):
    """(source scan, target scan, truth, surface_at) of one case; ``surface_at(t)`` is the
    true surface at frame time t: each channel on its own curve, the head on the
    interpolated motion (Spacetime: the vertices on straight lines). ``texture``: the
    mesh cases' scans carry :func:`skin_texture` (the procedural face's stay grey)."""
    from facecloud.synthetic import default_face_pose, face_mesh, pose_in_front

    gen = np.random.default_rng(case.seed)
    tau0, tau1 = case.tau
    if case.kind == "spacetime":
        src_name, tgt_name = case.what.split("->")
        V0, F = spacetime_mesh(src_name)
        P = pose_in_front(V0)
        centre = apply(P, V0.mean(axis=0)[None])[0]
        centre = centre + 80.0 * centre / np.linalg.norm(centre)
        src, tgt, truth = scan_pair(
            V0,
            spacetime_mesh(tgt_name)[0],
            F,
            head_motion=_motion(case, centre, apply(P, V0).mean(axis=0), gen),
            rng=gen,
            colors=skin_texture(V0) if texture else None,
        )
        return src, tgt, truth, None
    mix = MIXES[case.what]
    if case.kind == "procedural":
        from facecloud.synthetic import Expression

        def vertices(tau):
            return face_mesh(Expression(**{c.name: c.at(tau) for c in mix}))

        P = default_face_pose()
        centre = P[:3, 3].copy()
        face = apply(P, vertices(tau0).vertices).mean(axis=0)
        src, tgt, truth = scan_pair(
            vertices(tau0), vertices(tau1), head_motion=_motion(case, centre, face, gen), rng=gen
        )

        def surface(tau):
            return apply(P, vertices(tau).vertices)
    else:
        blend, triangles = ict_animation(case.what, warped=case.kind == "ict-warped")
        P = pose_in_front(blend(None), frame="y_up")
        centre = apply(P, blend(None).mean(axis=0)[None])[0]
        centre = centre + 80.0 * centre / np.linalg.norm(centre)
        src, tgt, truth = scan_pair(
            blend(tau0),
            blend(tau1),
            triangles,
            head_motion=_motion(case, centre, apply(P, blend(tau0)).mean(axis=0), gen),
            rng=gen,
            T_camera_mesh=P,
            landmarks=ict_landmarks(),
            colors=skin_texture(blend(None)) if texture else None,
        )

        def surface(tau):
            return apply(P, blend(tau))

    def surface_at(t: float) -> np.ndarray:
        return apply(interpolate_rigid(truth.T_target_source, t), surface(tau0 + t * (tau1 - tau0)))

    # the curves end on the scanned keyframes
    assert np.allclose(surface_at(0.0), truth.source_vertices, atol=1e-6)
    assert np.allclose(surface_at(1.0), truth.target_vertices, atol=1e-6)
    return src, tgt, truth, surface_at


def spacetime_mesh(name: str) -> tuple[np.ndarray, np.ndarray]:
    from facecloud.io import load_mesh_ply

    return load_mesh_ply(DATA / "spacetime_faces" / f"{name}.ply")


def still_skin_oracle(src_raw, tgt_raw, truth, below_mm: float = 1.0, iterations: int = 30):
    """Rigid motion from only the still skin, started at the truth: the floor of "weight
    the skin that did not move" (#12).

    Point-to-plane ICP (nearest target point, its plane from 16 neighbours, pairs within
    3 target spacings, Gauss-Newton on the linearised rotation) from the true motion,
    on the source points whose skin moved less than ``below_mm`` (their true motion from
    the scans' barycentric coordinates, head motion taken out), outliers of either scan
    left out. Returns (rotation error deg, translation error mm at the target face's
    centroid, share of the source points used).
    """
    f, bary = src_raw.attributes["face_index"], src_raw.attributes["barycentric"]
    good = f >= 0
    corners = truth.triangles[f[good]]
    ps = np.einsum("nk,nkc->nc", bary[good], truth.source_vertices[corners])
    pt = np.einsum("nk,nkc->nc", bary[good], truth.target_vertices[corners])
    T_true = truth.T_target_source
    moved = np.full(len(f), np.inf)
    moved[good] = np.linalg.norm(pt - apply(T_true, ps), axis=1)
    a = src_raw.xyz[moved < below_mm]
    b = tgt_raw.xyz[~np.asarray(tgt_raw.attributes["outlier"])]
    tree = cKDTree(b)
    dist, nb = tree.query(b, k=16, workers=-1)
    P = b[nb] - b[nb].mean(axis=1, keepdims=True)
    normals = np.linalg.eigh(np.einsum("mki,mkj->mij", P, P))[1][:, :, 0]
    reach = 3.0 * float(np.median(dist[:, 1]))
    T = T_true.copy()
    for _ in range(iterations):
        p = apply(T, a)
        d, j = tree.query(p, workers=-1)
        ok = d < reach
        n, q, p = normals[j[ok]], b[j[ok]], p[ok]
        J = np.hstack([np.cross(p, n), n])
        r = np.einsum("ij,ij->i", p - q, n)
        x = np.linalg.solve(J.T @ J, -J.T @ r)
        w = x[:3]
        angle = np.linalg.norm(w)
        K = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / max(angle, 1e-300)
        step = np.eye(4)
        step[:3, :3] = np.eye(3) + np.sin(angle) * K + (1 - np.cos(angle)) * K @ K
        step[:3, 3] = x[3:]
        T = step @ T
        if angle < 1e-9 and np.linalg.norm(x[3:]) < 1e-7:
            break
    E = T @ np.linalg.inv(T_true)
    centre = b.mean(axis=0)
    rot = float(np.degrees(np.arccos(np.clip((np.trace(E[:3, :3]) - 1) / 2, -1, 1))))
    return (
        rot,
        float(np.linalg.norm(E[:3, :3] @ centre + E[:3, 3] - centre)),
        float(np.mean(moved < below_mm)),
    )


def generalise(args) -> None:
    """The generalising suite: every case's errors, then the means of each part."""
    methods = args.methods.split(",")
    config = _config(args)
    rows = []
    for case in GENERALISE:
        if args.part != "both" and case.part != args.part:
            continue
        if args.only and args.only not in case.name:
            continue
        src_raw, tgt_raw, truth, surface_at = make_case(case, args.texture)
        row = evaluate(
            case.name,
            src_raw,
            tgt_raw,
            truth,
            methods,
            config,
            0,
            surface_at=surface_at,
            details=True,
        )
        row |= {"part": case.part, "group": case.group, "seed": case.seed}
        if case.kind == "spacetime":
            # the captures' own head motion is unknown (bench_registration.py): no rigid truth
            row |= {"rot_err_deg": None, "trans_err_mm": None}
            rigid = "rigid: no truth (the captures' own head motion is unknown)"
        else:
            rot, trans, used = still_skin_oracle(src_raw, tgt_raw, truth)
            row |= {"oracle_rot_deg": rot, "oracle_trans_mm": trans, "still_share": used}
            rigid = (
                f"rigid {row['rot_err_deg']:.3f} deg {row['trans_err_mm']:.2f} mm, still-skin "
                f"oracle {rot:.3f} deg {trans:.2f} mm on {100 * used:.0f}% of the points"
            )
        rows.append(row)
        print(
            f"[{case.part}] {case.name} (seed {case.seed}) [{row['n_source']} pts, motion "
            f"{row['motion']:.2f} mm; {rigid}]",
            flush=True,
        )
        for m in methods:
            if m in row:
                r = row[m]
                print(
                    f"    {m}: corr {r['corr']:.2f} (p90 {r['corr_p90']:.2f}) frame {r['frame']:.3f} "
                    f"blank {r['blank%']:.2f}% ({r['time_s']:.1f}s)",
                    flush=True,
                )
    for part in ("tuning", "validation"):
        groups = {r["group"] for r in rows if r["part"] == part}
        for group in ("expression", "turn", *([None] if len(groups) > 1 else [])):
            have = [r for r in rows if r["part"] == part and (group is None or r["group"] == group)]
            if have:
                print_generalise_means(f"{part}, {group or 'all'}", have, methods)
    print_generalise_targets(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


def colour_turns(args) -> None:
    """Colour anchors across head turns: ``patch`` (shape) against ``patch+colour`` (the
    MediaPipe landmarks as ``morph`` uses them) on :data:`COLOUR_TURNS`, per case and per
    part (means), with each pair's view angle (:func:`facecloud.local.partition.view_angle`)."""
    from facecloud.local.partition import view_angle

    methods = ["patch", "patch+colour"]
    config = _config(args)
    rows: dict[str, list[dict]] = {"tuning": [], "validation": []}
    for case in COLOUR_TURNS:
        src_raw, tgt_raw, truth, surface_at = make_case(case)
        row = evaluate(
            case.name, src_raw, tgt_raw, truth, methods, config, 0, surface_at=surface_at
        )
        marks = colour_landmarks(src_raw, config)
        face = marks.dense if marks is not None else src_raw.xyz
        row["view_deg"] = view_angle(src_raw, tgt_raw.transform(truth.T_source_target), face)
        rows[case.part].append(row)
        print(
            f"[{case.part}] {case.name} (seed {case.seed}), views {row['view_deg']:.1f} deg apart: "
            + " | ".join(
                f"{m} corr {row[m]['corr']:.2f} frame {row[m]['frame']:.3f}" for m in methods
            ),
            flush=True,
        )
    for part, have in rows.items():
        print(
            f"{part} ({len(have)} pairs), means: "
            + " | ".join(
                f"{m} corr {np.mean([r[m]['corr'] for r in have]):.3f} "
                f"frame {np.mean([r[m]['frame'] for r in have]):.3f}"
                for m in methods
            )
        )
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


def print_generalise_targets(rows: list[dict], method: str = "patch") -> None:
    """The #12 targets on the subsets they are stated for, per part (ratios of means)."""

    def mean(sel, m, key):
        return float(np.mean([r[m][key] for r in sel]))

    print(f"\n#12 targets ({method}; ratios of the means over the pairs named):")
    print("| part | check | pairs | value | target |")
    print("|---|---|---|---|---|")
    for part in ("tuning", "validation"):
        mine = [r for r in rows if r["part"] == part and method in r and "nn" in r]
        expr = [r for r in mine if r["group"] == "expression"]
        corr = [r for r in expr if r["pair"].split()[0] in ("ict", "ict-warped", "spacetime")]
        ict = [r for r in expr if r["pair"].split()[0] in ("ict", "ict-warped")]
        rigid = [r for r in expr if "oracle_rot_deg" in r]
        checks = []
        if corr:
            v = mean(corr, method, "corr") / mean(corr, "nn", "corr")
            checks.append(("corr / ICP+NN, ICT and Spacetime", len(corr), v, 0.6))
        if ict and "oracle" in ict[0]:
            v = mean(ict, method, "frame") / mean(ict, "oracle", "frame")
            checks.append(("frame / oracle, compound ICT", len(ict), v, 1.10))
            if "oracle-scan" in ict[0]:  # the target's floor for a method that sees the scans
                v = mean(ict, "oracle-scan", "frame") / mean(ict, "oracle", "frame")
                checks.append(
                    ("floor: frame oracle-scan / oracle, compound ICT", len(ict), v, 1.10)
                )
        if rigid:
            for key, okey, what in (
                ("rot_err_deg", "oracle_rot_deg", "rotation"),
                ("trans_err_mm", "oracle_trans_mm", "translation"),
            ):
                v = np.mean([r[key] for r in rigid]) / np.mean([r[okey] for r in rigid])
                checks.append((f"rigid {what} / still-skin oracle, compound", len(rigid), v, 1.25))
        for what, n, v, target in checks:
            print(f"| {part} | {what} | {n} | {v:.2f} | <= {target:g} |")


def print_generalise_means(label: str, rows: list[dict], methods: list[str]) -> None:
    """Means of one part (or group) and the ratios the issues' targets are stated in."""
    print(f"\n{label} ({len(rows)} pairs):")
    mean = {}
    for m in methods:
        have = [r[m] for r in rows if m in r]
        if not have:
            continue
        mean[m] = {
            k: float(np.mean([h[k] for h in have])) for k in ("corr", "corr_p90", "frame", "blank%")
        }
        print(f"  {m:7s} " + "  ".join(f"{k} {v:.3f}" for k, v in mean[m].items()))
    if "nn" in mean:
        for m in mean:
            if m not in ("nn", "oracle"):
                per = [r[m]["corr"] / r["nn"]["corr"] for r in rows if m in r and "nn" in r]
                print(
                    f"  corr {m}/nn: {mean[m]['corr'] / mean['nn']['corr']:.3f} (ratio of means), "
                    f"{np.mean(per):.3f} (mean of per-pair ratios); target <= 0.6"
                )
    if "oracle" in mean:
        for m in mean:
            if m != "oracle":
                print(
                    f"  frame {m}/oracle: {mean[m]['frame'] / mean['oracle']['frame']:.3f}; target <= 1.10"
                )
    rigid = [r for r in rows if "oracle_rot_deg" in r]
    if not rigid:
        return
    rot = np.mean([r["rot_err_deg"] for r in rigid])
    trans = np.mean([r["trans_err_mm"] for r in rigid])
    orot = np.mean([r["oracle_rot_deg"] for r in rigid])
    otrans = np.mean([r["oracle_trans_mm"] for r in rigid])
    print(
        f"  rigid ({len(rigid)} pairs with a known head motion): facecloud {rot:.3f} deg "
        f"{trans:.2f} mm, still-skin oracle {orot:.3f} deg {otrans:.2f} mm: "
        f"{rot / orot:.2f}x, {trans / otrans:.2f}x (target <= 1.25x)"
    )


def at_random(src_raw, tgt_raw, truth, seed: int, noise: float = 0.15):
    """The pair with each scanned point moved to a uniformly random place on its own triangle
    (+ isotropic noise, mm): mesh-sampled clouds, no grid; the truth follows the points."""
    import dataclasses

    from facecloud.synthetic import surface_points

    rng = np.random.default_rng(seed)
    out = []
    for c, own, other in (
        (src_raw, truth.source_vertices, truth.target_vertices),
        (tgt_raw, truth.target_vertices, truth.source_vertices),
    ):
        f = np.asarray(c.attributes["face_index"])
        b = np.asarray(c.attributes["barycentric"], dtype=np.float64).copy()
        on = f >= 0
        b[on] = rng.dirichlet([1.0, 1.0, 1.0], size=int(on.sum()))
        xyz = c.xyz.copy()
        xyz[on] = surface_points(own, truth.triangles, f[on], b[on])
        xyz[on] += rng.normal(0.0, noise, (int(on.sum()), 3))
        there = np.full_like(xyz, np.nan)
        there[on] = surface_points(other, truth.triangles, f[on], b[on])
        out.append((c.replace(xyz=xyz).with_attributes(barycentric=b), there))
    truth = dataclasses.replace(truth, source_in_target=out[0][1], target_in_source=out[1][1])
    return out[0][0], out[1][0], truth


def unorganised(args) -> None:
    """Issue #22: the virtual scans saved as plain PLY (no pixel grid, no camera).

    Per pair: the share of each scan that ``preprocess`` removes as border and by
    resampling, and the blanks of ``nn`` (ICP + nearest neighbour), ``copy`` (the
    first scan shown unmoved at every t, after the rigid motion) and the default
    method. Tuning: the procedural face and ICT-FaceKit; validation: the Spacetime
    Faces identity (nothing was tuned on it).
    """
    from facecloud.preprocess import preprocess

    config = _config(args)
    parts: dict[str, list[dict]] = {"tuning": [], "validation": []}
    for k, (name, a, b, tri) in enumerate(pairs()):
        if args.only and args.only not in name:
            continue
        src_raw, tgt_raw, truth = make_pair(name, a, b, tri, seed=args.first_seed + k)
        if args.random:
            src_raw, tgt_raw, truth = at_random(src_raw, tgt_raw, truth, seed=args.first_seed + k)
        plain = [
            c.replace(
                camera=None, attributes={n: v for n, v in c.attributes.items() if n != "pixel"}
            )
            for c in (src_raw, tgt_raw)
        ]
        removed: dict[str, int] = {}
        preprocess(plain[0], config.preprocess, rng=0, removed=removed)
        row = evaluate(name, *plain, truth, ["nn", "nn-raw", "copy", "patch"], config, False)
        row["border%"] = 100.0 * removed.get("border", 0) / len(plain[0])
        row["resample%"] = 100.0 * removed.get("resample", 0) / len(plain[0])
        parts["validation" if name.startswith("spacetime") else "tuning"].append(row)
        print(
            f"{name} [{len(plain[0])} pts]: border {row['border%']:.2f}% resample "
            f"{row['resample%']:.2f}%; blank nn {row['nn']['blank%']:.2f}% copy "
            f"{row['copy']['blank%']:.2f}% nn-raw {row['nn-raw']['blank%']:.2f}% patch {row['patch']['blank%']:.2f}%",
            flush=True,
        )
    for part, rows in parts.items():
        if rows:
            mean = {k: np.mean([r[k] for r in rows]) for k in ("border%", "resample%")}
            blank = {
                m: np.mean([r[m]["blank%"] for r in rows])
                for m in ("nn", "nn-raw", "copy", "patch")
            }
            worst = max(r["patch"]["blank%"] - r["nn-raw"]["blank%"] for r in rows)
            print(
                f"{part} ({len(rows)} pairs): border {mean['border%']:.2f}% resample "
                f"{mean['resample%']:.2f}%; blank nn {blank['nn']:.2f}% copy {blank['copy']:.2f}% "
                f"nn-raw {blank['nn-raw']:.2f}% patch {blank['patch']:.2f}% (worst patch - nn-raw {worst:+.2f} points)"
            )


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = p.add_subparsers(dest="cmd", required=True)
    q = sub.add_parser("quality")
    q.add_argument("--methods", default="nn,paper,oracle")
    q.add_argument(
        "--cpd", type=int, default=0, help="also run pycpd on this many subsampled points (0 = no)"
    )
    q.add_argument("--only", default="")
    q.add_argument("--config", default="", help="a facecloud TOML config the methods run with")
    q.add_argument("--first-seed", type=int, default=100, help="pair k uses seed first_seed + k")
    q.add_argument(
        "--match-seed",
        type=int,
        default=0,
        help="random seed of the local motion (its samples): the suite's noise at fixed data",
    )
    q.add_argument("--json", default="")
    s = sub.add_parser("speed")
    s.add_argument("--size", type=int, default=200)
    s.add_argument(
        "--focal", type=float, default=1400.0, help="focal length at 200 px (scaled with --size)"
    )
    gl = sub.add_parser("glue", help="facecloud morph against the Open3D glue (#12)")
    gl.add_argument("--size", type=int, default=200, help="scan size in pixels (200: ~19k points)")
    gl.add_argument("--runs", type=int, default=5)
    gl.add_argument("--config", default="", help="a facecloud TOML config for the morph command")
    g = sub.add_parser("search")
    g.add_argument("--sizes", type=int, nargs="+", default=[280, 1000])
    lm = sub.add_parser("landmarks")
    lm.add_argument(
        "--geometric",
        action="store_true",
        help="drop the pixel grid before preprocessing (an unorganised cloud)",
    )
    gs = sub.add_parser("generalise", help="compound expressions, Spacetime, head turns (#12)")
    gs.add_argument("--methods", default="nn,patch,oracle,oracle-scan")
    gs.add_argument("--part", default="both", choices=["tuning", "validation", "both"])
    gs.add_argument("--only", default="", help="a substring of the case names")
    gs.add_argument("--texture", action="store_true", help="mesh cases' scans with a skin texture")
    gs.add_argument("--config", default="", help="a facecloud TOML config the methods run with")
    gs.add_argument("--json", default="")
    ct = sub.add_parser("colour-turns", help="colour anchors across head turns (#23)")
    ct.add_argument("--config", default="", help="a facecloud TOML config the methods run with")
    ct.add_argument("--json", default="")
    un = sub.add_parser("unorganised", help="virtual scans as plain PLY: border, blanks (#22)")
    un.add_argument("--only", default="")
    un.add_argument(
        "--random", action="store_true", help="points at random on the triangles (mesh-sampled)"
    )
    un.add_argument("--config", default="", help="a facecloud TOML config the methods run with")
    un.add_argument("--first-seed", type=int, default=100, help="pair k uses seed first_seed + k")
    args = p.parse_args()
    commands = {"quality": quality, "speed": speed, "search": search, "landmarks": landmarks}
    commands["generalise"] = generalise
    commands["glue"] = glue
    commands["unorganised"] = unorganised
    commands["colour-turns"] = colour_turns
    commands[args.cmd](args)


if __name__ == "__main__":
    sys.exit(main())
