"""Which start and which score find a head turned 45-60 deg from the front (#22, the candidates).

For each direction given (``SUBJECT A B``), on the pair as morph prepares it, the head
(:func:`facecloud.registration.head.head_weight` >= 0.5) onto the target's head and neck
from each start: ``fit`` (the head fit's pose, ``head_and_torso`` with the defaults) and
the six head-turn starts (:func:`facecloud.registration.starts.candidates`: +-25, 50, 75 deg
about the turn axis), refined by

* ``fine``: the fine stage of eq. 1's ICP (``Stages.refine``, what ``head_turns`` runs);
* ``colour``: point-to-plane plus photometric ICP (Park, Zhou & Koltun 2017, as Open3D's
  ``registration_colored_icp``; :func:`colour_icp` below) with the photometric rows' weight
  ``--weight`` (each kind of row in units of its own robust noise).

Per refined pose: ``err`` (deg) against the colour face mesh's rotation
(``bench_head_colour.py``), fitness, the seen fitness
(:func:`facecloud.registration.result.seen_fitness`), and two colour agreements of the
pairs within the final distance: the intensity NCC and the median absolute intensity
difference (RGB mean in [0, 1]). Then which pose each score picks (highest fitness, seen
fitness, NCC; lowest difference): the restart choice by colour agreement (candidate b)
against the one by what the target's sensor sees.

Usage::

    PYTHONPATH=src .venv/bin/python benchmarks/bench_head_starts.py "3GXDQET front 5QQ4PNS" \
        "07RI3W42UF front left" --weight 1
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_head_colour import common
from bench_real import DATA
from facecloud.cloud import PointCloud, median_spacing
from facecloud.config import Config, LandmarkConfig, RegistrationConfig
from facecloud.errors import DegenerateError
from facecloud.io import read
from facecloud.local.colour import detect_colour_landmarks
from facecloud.local.patch import intensity_gradient
from facecloud.pipeline import global_motion, prepare_keyframes
from facecloud.registration.head import head_weight
from facecloud.registration.motion import orthonormalize, rotation_angle_deg
from facecloud.registration.result import RegistrationResult, seen_fitness
from facecloud.registration.stages import build_stages
from facecloud.registration.starts import candidates, landmark_start
from facecloud.registration.system import (
    MIN_POINTS,
    normal_equations,
    robust_scale,
    robust_weights,
    solve_system,
)
from facecloud.registration.target import prepare_target

GRADIENT_SPACINGS = 2.0
"""Gaussian width of the intensity planes, spacings (as the local motion's photometric rows)"""


def colour_icp(
    source: PointCloud,
    target: PointCloud,
    T: np.ndarray,
    cfg: RegistrationConfig,
    weight: float,
    spacing: float,
    rng: np.random.Generator,
) -> np.ndarray:
    """Point-to-plane + photometric ICP from ``T`` (Park et al. 2017 eq. 8-10), eq. 1's Cholesky.

    Geometric row: ``r_G = (x - q) . n_q``, direction ``n_q``. Photometric row: the target's
    intensity on ``q``'s tangent plane at ``x``, ``c_q + g_q . (x - q)``, minus the source
    point's smoothed intensity; direction ``g_q`` (the target's tangent-plane intensity
    gradient, :func:`~facecloud.local.patch.intensity_gradient`). Each kind: Tukey weights
    on its robust scale, divided by that scale squared; the photometric ones times
    ``weight``. Distance ``max_correspondence_spacings`` shrinking to
    ``min_correspondence_spacings`` target spacings by ``shrink``; normals within
    ``max_normal_angle_deg``; at most ``max_iterations`` at the final distance.
    """
    idx = np.arange(len(source))
    if len(idx) > cfg.sample_points:
        idx = np.sort(rng.choice(len(source), cfg.sample_points, replace=False))
    p, pn = source.xyz[idx], source.normals[idx]
    cs, _ = intensity_gradient(
        source.xyz, source.normals, source.colors.mean(axis=1), GRADIENT_SPACINGS * spacing, at=idx
    )
    tree = cKDTree(target.xyz)
    ti = target.colors.mean(axis=1)
    radius = float(np.sqrt(np.mean(np.sum((p - p.mean(axis=0)) ** 2, axis=1))))
    cos_max = np.cos(np.radians(cfg.max_normal_angle_deg))
    d_end = cfg.min_correspondence_spacings * spacing
    d = max(cfg.max_correspondence_spacings * spacing, d_end)
    T = T.copy()
    at_end = 0
    for _ in range(4 * cfg.max_iterations):
        X = p @ T[:3, :3].T + T[:3, 3]
        dist, j = tree.query(X, distance_upper_bound=d)
        ok = np.isfinite(dist)
        jj = np.where(ok, j, 0)
        ok &= np.abs(np.einsum("ij,ij->i", pn @ T[:3, :3].T, target.normals[jj])) >= cos_max
        if ok.sum() < MIN_POINTS:
            raise DegenerateError("coloured ICP: too few pairs")
        X, jj, c_s = X[ok], jj[ok], cs[ok]
        q, nq = target.xyz[jj], target.normals[jj]
        c_q, g = intensity_gradient(
            target.xyz, target.normals, ti, GRADIENT_SPACINGS * spacing, at=jj, tree=tree
        )
        r_g = np.einsum("ij,ij->i", X - q, nq)
        r_c = c_q + np.einsum("ij,ij->i", g, X - q) - c_s
        s_g, s_c = robust_scale(r_g, spacing), max(robust_scale(r_c, 1.0), 0.01)
        w_g = robust_weights(r_g, cfg.kernel, s_g) / s_g**2
        w_c = weight * robust_weights(r_c, cfg.kernel, s_c) / s_c**2
        centre = (X * w_g[:, None]).sum(axis=0) / max(w_g.sum(), 1e-300)
        C, b = normal_equations(
            np.concatenate([X - centre, X - centre]),
            np.concatenate([nq, g]),
            np.concatenate([r_g, r_c]),
            np.concatenate([w_g, w_c]),
        )
        x = solve_system(C, b, radius, cfg.degenerate_ratio)
        dR = Rotation.from_rotvec(x[:3]).as_matrix()
        step = np.eye(4)
        step[:3, :3], step[:3, 3] = dR, centre - dR @ centre + x[3:]
        T = step @ T
        small = np.linalg.norm(x[:3]) < cfg.tolerance and np.linalg.norm(x[3:]) < (
            cfg.tolerance * radius
        )
        if d <= d_end * (1 + 1e-9):
            at_end += 1
            if small or at_end >= cfg.max_iterations:
                break
        d = max(d_end, d * cfg.shrink)
    return orthonormalize(T)


def agreement(src: PointCloud, tgt: PointCloud, T: np.ndarray, tree, d: float) -> tuple:
    """(fitness, intensity NCC, median |intensity difference|) of the pairs within ``d``."""
    X = src.xyz @ T[:3, :3].T + T[:3, 3]
    dist, j = tree.query(X, distance_upper_bound=d)
    ok = np.isfinite(dist)
    jj = np.where(ok, j, 0)
    ok &= np.einsum("ij,ij->i", src.normals @ T[:3, :3].T, tgt.normals[jj]) > 0.5
    a, b = src.colors.mean(axis=1)[ok], tgt.colors.mean(axis=1)[jj[ok]]
    if ok.sum() < 10:
        return float(ok.mean()), np.nan, np.nan
    a0, b0 = a - a.mean(), b - b.mean()
    ncc = float((a0 * b0).sum() / np.sqrt((a0 * a0).sum() * (b0 * b0).sum()))
    return float(ok.mean()), ncc, float(np.median(np.abs(a - b)))


def as_result(T: np.ndarray, spacing: float) -> RegistrationResult:
    return RegistrationResult(T, True, 0, 0.0, 0.0, np.zeros((0, 2), np.intp), spacing)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("directions", nargs="+", help="'SUBJECT A B', e.g. '3GXDQET front 5QQ4PNS'")
    ap.add_argument("--weight", type=float, default=1.0, help="the photometric rows' weight")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    cfg = Config()
    rc = cfg.registration
    for direction in args.directions:
        subject, a, b = direction.split()
        d = DATA / "rap3df" / f"subject_{subject}"
        clouds = [read(d / f"{c}_depth.png") for c in (a, b)]
        pa, pb = (prepare_keyframes([c], cfg, np.random.default_rng(args.seed))[0] for c in clouds)
        marks = [detect_colour_landmarks(c, LandmarkConfig(colour="on")) for c in clouds]
        P, Q = common(*marks)
        T_ref = landmark_start(P, Q) if len(P) >= 4 else None
        if T_ref is None:
            print(f"{direction}: no reference (too few face-mesh points on both)")
            continue
        fit = global_motion(
            pa.cloud, pb.cloud, cfg, np.random.default_rng(args.seed), None, force=True
        ).T_target_source
        ws, wt = head_weight(pa.cloud), head_weight(pb.cloud)
        head = pa.cloud.select(np.flatnonzero(ws >= 0.5))
        top_cloud = pb.cloud.select(np.flatnonzero(wt > 0))
        top = prepare_target(top_cloud, denoise_k=rc.denoise_k)
        spacing = median_spacing(top_cloud.xyz)
        stages = build_stages(head, head.xyz, top, rc, np.random.default_rng(args.seed))
        tree = cKDTree(pb.cloud.xyz)
        d_end = rc.min_correspondence_spacings * top.spacing
        turns = candidates(head.xyz, pb.cloud.xyz[wt >= 0.5], fit, rc.restart_angle_deg, 3)[4:10]
        names = ["fit"] + [f"turn{s}{k * 25}" for k in (1, 2, 3) for s in "+-"]
        rows = {}
        for name, T0 in zip(names, [fit, *turns], strict=True):
            for how in ("fine", "colour"):
                try:
                    if how == "fine":
                        T = fit if name == "fit" else stages.refine(T0, 0).T_target_source
                    else:
                        rng = np.random.default_rng(args.seed)
                        T = colour_icp(head, top_cloud, T0, rc, args.weight, spacing, rng)
                except DegenerateError:
                    continue
                f, ncc, dI = agreement(head, pb.cloud, T, tree, d_end)
                seen = seen_fitness(as_result(T, top.spacing), head, pb.cloud, rc, tree)
                err = rotation_angle_deg(T[:3, :3] @ T_ref[:3, :3].T)
                rows[name, how] = (err, f, seen, ncc, dI)
                print(
                    f"{direction:24s} {name:8s} {how:6s} err {err:5.1f} fit {f:.3f} "
                    f"seen {seen:.3f} ncc {ncc:.3f} |dI| {dI:.3f}",
                    flush=True,
                )
        for how in ("fine", "colour"):
            mine = {k[0]: v for k, v in rows.items() if k[1] == how}
            picks = {
                "fitness": max(mine, key=lambda k: mine[k][1]),
                "seen": max(mine, key=lambda k: mine[k][2]),
                "ncc": max(mine, key=lambda k: np.nan_to_num(mine[k][3], nan=-1)),
                "|dI|": min(mine, key=lambda k: np.nan_to_num(mine[k][4], nan=9)),
            }
            print(
                f"{direction:24s} {how:6s} picks: "
                + ", ".join(f"{s} -> {k} ({mine[k][0]:.1f} deg)" for s, k in picks.items())
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
