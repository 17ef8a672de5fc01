"""The head's rigid fit against the colour face mesh's rotation, on the ten RAP3DF people (#22).

For every same-face pair ``front <-> capture`` of the ten shared RAP3DF people, both ways
(``TUNING_SUBJECTS`` / ``VALIDATION_SUBJECTS`` of ``bench_real.py``, reported apart):

* the head fit: :func:`facecloud.pipeline.global_motion` (``head_and_torso``) on the pair as
  ``facecloud morph A B`` prepares it (:func:`facecloud.pipeline.prepare_keyframes` with
  ``--seed``), ``force=True`` so that an unreliable fit is measured too: ``err`` of the pose
  the frames use (``HeadAndTorso.head``), ``fit`` and ``seen`` of the fit the pair is judged on
  (``HeadAndTorso.evidence``). With the default ``[landmarks] colour = "auto"`` and the extra
  installed the fit starts from, and is refined near, the same face mesh the reference is made
  of; ``--set landmarks.colour=off`` measures the shape-only fit
  (what BENCHMARK.md reports: an independent check);
* the reference: a rigid Kabsch fit (trimmed, :func:`facecloud.registration.starts.landmark_start`)
  of the MediaPipe face-mesh points lifted to 3D on both scans
  (:mod:`facecloud.local.colour`, detected on the scans as read whatever the config says)
  that lifted on both. Its residual: the median and 90th
  percentile distance (mm) of those points after the fit, over all of them. A reference with
  fewer than ``MIN_COMMON`` common points or a median residual above ``MAX_RESIDUAL_MM`` is
  rejected (printed, not counted);
* ``err``: the angle (deg) of ``R_fit R_ref^T``; ``turn``: the reference's own angle; ``shift``:
  how far the two motions put the source's landmark centroid apart (mm).

Summaries per part: median and worst ``err``, and how many directions are off by more than
10 deg. ``--set SECTION.KEY=VALUE`` (repeatable) changes a setting; ``--json PATH``
writes the rows.

Usage::

    PYTHONPATH=src .venv/bin/python benchmarks/bench_head_colour.py [--only 3GXDQET ...]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_real import DATA, TUNING_SUBJECTS, VALIDATION_SUBJECTS, ten_captures
from facecloud.config import Config, LandmarkConfig
from facecloud.io import read
from facecloud.local.colour import detect_colour_landmarks
from facecloud.local.pairing import pair_landmarks
from facecloud.pipeline import global_motion, prepare_keyframes
from facecloud.registration.motion import rotation_angle_deg
from facecloud.registration.starts import landmark_start

MIN_COMMON = 30
"""a reference from fewer face-mesh points lifted on both scans is rejected"""
MAX_RESIDUAL_MM = 6.0
"""a reference whose median landmark residual is larger is rejected (about 2 Kinect spacings)"""


def common(a, b) -> tuple[np.ndarray, np.ndarray]:
    """The face-mesh points lifted on both ColourLandmarks (or none), (k, 3) each."""
    if a is None or b is None:
        return np.zeros((0, 3)), np.zeros((0, 3))
    _, i, j = np.intersect1d(a.dense_index, b.dense_index, return_indices=True)
    return a.dense[i], b.dense[j]


def residual(T: np.ndarray, P: np.ndarray, Q: np.ndarray) -> tuple[float, float]:
    """Median and 90 % distance (mm) of the points ``P`` moved by ``T`` from ``Q``."""
    r = np.linalg.norm(P @ T[:3, :3].T + T[:3, 3] - Q, axis=1)
    return float(np.median(r)), float(np.quantile(r, 0.9))


def configured(sets: list[str]) -> Config:
    cfg = Config()
    for s in sets:
        key, value = s.split("=", 1)
        section, name = key.split(".", 1)
        sec = getattr(cfg, section)
        old = getattr(sec, name)
        new = type(old)(value) if not isinstance(old, bool) else value.lower() in ("1", "true")
        cfg = dataclasses.replace(cfg, **{section: dataclasses.replace(sec, **{name: new})})
    return cfg


def run(args) -> list[dict]:
    cfg = configured(args.set)
    rows = []
    for subject in (*TUNING_SUBJECTS, *VALIDATION_SUBJECTS):
        short = subject.removeprefix("subject_")
        if args.only and not any(o in short for o in args.only):
            continue
        part = "tuning" if subject in TUNING_SUBJECTS else "validation"
        clouds = {
            c: read(DATA / "rap3df" / subject / f"{c}_depth.png")
            for c in ["front", *ten_captures(subject)]
        }
        prepared, marks = {}, {}
        for c, cloud in clouds.items():
            # as morph prepares a keyframe: its own generator from the seed and its points
            prepared[c] = prepare_keyframes([cloud], cfg, np.random.default_rng(args.seed))[0]
            # the reference's landmarks whatever [landmarks] colour says
            marks[c] = detect_colour_landmarks(cloud, LandmarkConfig(colour="on"))
        for c in ten_captures(subject):
            if args.captures and c not in args.captures:
                continue
            for a, b in (("front", c), (c, "front")):
                pa, pb = prepared[a], prepared[b]
                pair = pair_landmarks(None, (pa.landmarks, pb.landmarks))
                P, Q = common(marks[a], marks[b])
                T_ref = landmark_start(P, Q) if len(P) >= 4 else None
                med, p90 = residual(T_ref, P, Q) if T_ref is not None else (np.nan, np.nan)
                t0 = time.perf_counter()
                motion = global_motion(
                    pa.cloud,
                    pb.cloud,
                    cfg,
                    np.random.default_rng(args.seed),
                    pair,
                    force=True,
                    neighbours=(pa.neighbours, pb.neighbours),
                )
                dt = time.perf_counter() - t0
                T = motion.T_target_source
                row = {
                    "part": part,
                    "pair": f"{short} {a}->{b}",
                    "common": len(P),
                    "res_med": med,
                    "res_p90": p90,
                    "fitness": motion.evidence.fitness,  # what the pair is judged on
                    "seen": motion.seen,
                    "time_s": dt,
                }
                ok = T_ref is not None and len(P) >= MIN_COMMON and med <= MAX_RESIDUAL_MM
                row["reference"] = ok
                if ok:
                    c0 = P.mean(axis=0)
                    row["fit_res_med"] = residual(T, P, Q)[0]
                    row["turn"] = rotation_angle_deg(T_ref)
                    row["err"] = rotation_angle_deg(T[:3, :3] @ T_ref[:3, :3].T)
                    row["shift"] = float(
                        np.linalg.norm(
                            T[:3, :3] @ c0 + T[:3, 3] - T_ref[:3, :3] @ c0 - T_ref[:3, 3]
                        )
                    )
                rows.append(row)
                print_row(row)
    return rows


def fmt(x, d=1) -> str:
    return "-" if x is None or not np.isfinite(x) else f"{x:.{d}f}"


def print_row(r: dict) -> None:
    ref = "" if r["reference"] else "  (reference rejected)"
    print(
        f"{r['part']:10s} {r['pair']:28s} turn {fmt(r.get('turn')):>5s} err {fmt(r.get('err')):>5s}"
        f" shift {fmt(r.get('shift')):>5s} mm fit res {fmt(r.get('fit_res_med')):>5s} | lm {r['common']:3d} res {fmt(r['res_med'])}"
        f"/{fmt(r['res_p90'])} mm | fit {fmt(r['fitness'], 2)} seen {fmt(r['seen'], 2)}"
        f" {r['time_s']:.1f}s{ref}",
        flush=True,
    )


def summary(rows: list[dict]) -> None:
    for part in ("tuning", "validation"):
        rs = [r for r in rows if r["part"] == part]
        if not rs:
            continue
        e = np.array([r["err"] for r in rs if r["reference"]])
        res = np.array([r["res_med"] for r in rs if r["reference"]])
        if len(e) == 0:
            print(f"{part}: no reference")
            continue
        worst = max((r for r in rs if r["reference"]), key=lambda r: r["err"])
        print(
            f"{part}: {len(e)} directions ({len(rs) - len(e)} rejected) | err median "
            f"{np.median(e):.1f} deg, worst {e.max():.1f} ({worst['pair']}), > 10 deg: "
            f"{int((e > 10).sum())} | landmark residual median {np.median(res):.1f} mm "
            f"(max {res.max():.1f})"
        )


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument(
        "--only", nargs="*", default=[], help="subjects whose name contains one of these"
    )
    ap.add_argument("--captures", nargs="*", default=[], help="only these captures (with front)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument(
        "--set", action="append", default=[], help="SECTION.KEY=VALUE, e.g. landmarks.colour=off"
    )
    ap.add_argument("--json", type=Path, help="write the rows here")
    args = ap.parse_args(argv)
    rows = run(args)
    summary(rows)
    if args.json:
        args.json.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
