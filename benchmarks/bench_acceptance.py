"""Same face accepted, different people refused: the rigid stage's statistics (issue #22).

Cases, over the ten shared RAP3DF people (``bench_real.TUNING_SUBJECTS`` and
``VALIDATION_SUBJECTS``): every front <-> capture direction of one person ("same"), and
every ordered pair of two people's fronts ("different"). Each keyframe is prepared once
(``facecloud.pipeline.prepare``, the defaults, seed 0), then for each direction:

* ``full``: ``facecloud.registration.align`` of the whole prepared source onto the whole
  prepared target: its ``fitness`` and inlier RMSE (target spacings), ``converged``;
* ``full_head_fit``, ``full_head_med``: that motion judged on the head (:func:`head_of`): the
  share of the moved head's points within the final correspondence distance of the target
  and their median distance to it (target spacings);
* ``head``: the same with the source cut to the head (:func:`head_of`), onto the whole target;
  ``fit`` = its fitness, ``med`` / ``p90`` = the median and 90th percentile of the moved
  head's nearest-target distances (target spacings), ``col`` = the median |RGB difference|
  (mean of the channels, levels of 255) to the nearest target point over head points
  within 2 spacings;
* ``verdict``: :func:`facecloud.pipeline.acceptance` (what ``morph``, ``match``, ``align``
  and ``batch`` decide on).

``--appearance``: instead, statistics that need no alignment: ``hist``, the total-variation
distance between the two prepared scans' colour histograms
(``facecloud.registration.result.colour_distance``: 8 x 8 x 8 RGB bins, every point; what
``morph`` refuses on above ``[registration] max_colour_distance``), and, with mediapipe
installed, ``landmarks``, the median distance (mm) between the two raw scans' colour
face-mesh points (``facecloud.local.colour``) after their robust Kabsch fit
(``registration.starts.landmark_start``).

``--poses``: instead, every ordered pair of one person's captures (front and the others
alike): the head's motion as ``morph`` finds it (``facecloud.pipeline.prepare_keyframes``,
``global_motion`` with ``force``), its angle to the composition of the two captures'
motions from the front (a pose more than 10 deg from it is "wrong"; pairs with the front
are taken as right), the two colour face meshes' median distance under it
(``facecloud.registration.result.face_mesh_distance``, mm; with mediapipe) and the verdict
(``motion_problem``): what ``[registration] max_face_mesh_mm`` is chosen on (tuning).

``--combinations acc.json``: from a saved run, a logistic fit on the tuning rows (same vs
different) of every combination of 1-3 statistics, its errors on the tuning rows at the
threshold half-way between the classes (or 0), the gap between them, and its errors on the
other rows.

Each group is printed as min / 10 % / median / 90 % / max per statistic, by part (tuning
people only; validation people only; "mixed": a different-person pair with one of each).

Usage::

    .venv/bin/python benchmarks/bench_acceptance.py                   # ~10 min on 2 busy cores
    .venv/bin/python benchmarks/bench_acceptance.py --only 3GXDQET --json acc.json
    .venv/bin/python benchmarks/bench_acceptance.py --appearance      # ~20 s, needs mediapipe
    .venv/bin/python benchmarks/bench_acceptance.py --poses           # ~6 min, needs mediapipe
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from bench_real import DATA, TUNING_SUBJECTS, VALIDATION_SUBJECTS
from facecloud import registration
from facecloud.config import Config
from facecloud.io import read
from facecloud.pipeline import prepare
from facecloud.registration.acceptance import acceptance, head_of

STATS = (
    "full_fit",
    "full_head_fit",
    "full_head_med",
    "full_rmse",
    "head_fit",
    "head_med",
    "head_p90",
    "head_col",
    "ov",
    "ov_res",
    "head_rmse",
    "vis",
    "vis_fit",
    "vis_med",
)


def captures(subject: str) -> list[str]:
    names = sorted(
        p.name.removesuffix("_depth.png") for p in (DATA / "rap3df" / subject).glob("*_depth.png")
    )
    return ["front"] + [n for n in names if n != "front"]


def part(subject: str) -> str:
    return "tuning" if subject in TUNING_SUBJECTS else "validation"


def direction(src, tgt, cfg: Config) -> dict:
    full = registration.align(src, tgt, cfg.registration, rng=0)
    row = {
        "full_fit": full.fitness,
        "full_rmse": full.inlier_rmse / full.spacing,
        "full_converged": bool(full.converged),
    }
    # the whole cloud's motion judged on the head, as the head's own motion is below
    head = src.xyz[head_of(src)]
    T = full.T_target_source
    d, _ = cKDTree(tgt.xyz).query(head @ T[:3, :3].T + T[:3, 3], workers=-1)
    d /= full.spacing
    row["full_head_fit"] = float(np.mean(d <= cfg.registration.min_correspondence_spacings))
    row["full_head_med"] = float(np.median(d))
    verdict = acceptance(src, tgt, cfg.registration, rng=0)
    h = verdict.head
    row |= {
        "head_fit": h.fitness,
        "head_med": verdict.residual_median,
        "head_p90": verdict.residual_p90,
        "head_col": verdict.colour_median,
        "head_points": int(verdict.head_points),
        "ov": verdict.overlap,
        "ov_res": verdict.overlap_residual,
        "head_rmse": h.inlier_rmse / h.spacing,
        "head_deg": h.rotation_deg,
        "vis": verdict.visible,
        "vis_fit": verdict.visible_fitness,
        "vis_med": verdict.visible_median,
        "accepted": verdict.problem is None,
        "problem": verdict.problem,
    }
    return row


def appearance(subjects: list[str]) -> list[dict]:
    """``hist`` and ``landmarks`` (see the module's docstring) for every direction's pair."""
    import dataclasses
    import importlib.util

    from facecloud.io.rangeimage import captured_colors
    from facecloud.local.colour import detect_colour_landmarks
    from facecloud.registration.result import colour_distance
    from facecloud.registration.starts import landmark_start

    cfg = Config()
    lc = dataclasses.replace(cfg.landmarks, colour="on")
    faces = importlib.util.find_spec("mediapipe") is not None
    cache: dict = {}

    def scan(subject: str, capture: str):
        if (subject, capture) not in cache:
            cloud = read(DATA / "rap3df" / subject / f"{capture}_depth.png")
            prepared = prepare(cloud, cfg, np.random.default_rng(0))[0]
            marks = detect_colour_landmarks(cloud, lc) if faces else None
            cache[subject, capture] = (captured_colors(prepared), marks)
        return cache[subject, capture]

    pairs = [("same", part(s), (s, "front"), (s, c)) for s in subjects for c in captures(s)[1:]]
    for i, s in enumerate(subjects):
        for o in subjects[i + 1 :]:
            pt = part(s) if part(s) == part(o) else "mixed"
            pairs.append(("different", pt, (s, "front"), (o, "front")))
    rows = []
    for kind, pt, a, b in pairs:
        (ca, la), (cb, lb) = scan(*a), scan(*b)
        row = {"kind": kind, "part": pt, "case": f"{a[0][8:]} {a[1]}->{b[0][8:]} {b[1]}"}
        row["hist"] = colour_distance(ca, cb)
        row["landmarks"] = float("nan")
        if la is not None and lb is not None:
            _, i, j = np.intersect1d(la.dense_index, lb.dense_index, return_indices=True)
            T = landmark_start(la.dense[i], lb.dense[j])
            moved = la.dense[i] @ T[:3, :3].T + T[:3, 3]
            row["landmarks"] = float(np.median(np.linalg.norm(moved - lb.dense[j], axis=1)))
        rows.append(row)
    limit = cfg.registration.max_colour_distance
    print(
        f"\n| kind | part | pairs | hist | refused at max_colour_distance {limit:g} "
        "| landmarks (mm) |\n|---|---|---|---|---|---|"
    )
    for kind in ("same", "different"):
        for pt in ("tuning", "validation", "mixed"):
            g = [r for r in rows if r["kind"] == kind and r["part"] == pt]
            if g:
                lm = [r["landmarks"] for r in g if np.isfinite(r["landmarks"])]
                refused = sum(r["hist"] > limit for r in g)
                print(
                    f"| {kind} | {pt} | {len(g)} | {quantiles([r['hist'] for r in g])} "
                    f"| {refused} | {quantiles(lm)} ({len(lm)} with a face on both) |"
                )
    print("\n(each statistic: min / 10 % / median / 90 % / max)")
    return rows


def combinations(rows: list[dict]) -> None:
    """Linear (logistic) decisions on 1-3 statistics, fitted on the tuning part."""
    import itertools

    feats = [
        "full_fit",
        "full_rmse",
        "head_fit",
        "head_med",
        "head_rmse",
        "head_col",
        "ov",
        "ov_res",
    ]
    tune = [r for r in rows if r["part"] == "tuning"]
    rest = [r for r in rows if r["part"] != "tuning"]

    def xy(rs, fs):
        x = np.array([[r[f] for f in fs] for r in rs], dtype=float)
        return x, np.array([r["kind"] == "same" for r in rs], dtype=float)

    out = []
    for k in (1, 2, 3):
        for fs in itertools.combinations(feats, k):
            A, Y = xy(tune, fs)
            mu, sd = A.mean(0), A.std(0) + 1e-12
            A = (A - mu) / sd
            w, b = np.zeros(k), 0.0
            for _ in range(3000):
                g = 1.0 / (1.0 + np.exp(-(A @ w + b))) - Y
                w -= 0.1 * (A.T @ g / len(Y) + 1e-3 * w)
                b -= 0.1 * g.mean()
            z = A @ w + b
            gap = z[Y == 1].min() - z[Y == 0].max()
            thr = 0.5 * (z[Y == 1].min() + z[Y == 0].max()) if gap > 0 else 0.0
            err = int(((z < thr) & (Y == 1)).sum() + ((z >= thr) & (Y == 0)).sum())
            B, V = xy(rest, fs)
            zv = ((B - mu) / sd) @ w + b
            out.append(
                (
                    err,
                    -gap,
                    fs,
                    int(((zv < thr) & (V == 1)).sum()),
                    int(((zv >= thr) & (V == 0)).sum()),
                )
            )
    out.sort(key=lambda r: (r[0], r[1]))
    n_same = sum(r["kind"] == "same" for r in rest)
    print("\n| statistics | tuning errors | gap | other rows: same refused | different accepted |")
    print("|---|---|---|---|---|")
    for err, gap, fs, es, ed in out[:8]:
        print(
            f"| {', '.join(fs)} | {err} | {-gap:.2f} | {es}/{n_same} | {ed}/{len(rest) - n_same} |"
        )


def quantiles(v: list[float]) -> str:
    if not v:
        return "-"
    q = np.quantile(np.asarray(v, dtype=float), [0, 0.1, 0.5, 0.9, 1])
    return " / ".join(f"{x:.2f}" for x in q)


def poses(subjects: list[str], cfg: Config) -> list[dict]:
    """``--poses``: every ordered pair of one person's captures (see the module docstring)."""
    from facecloud.global_motion import global_motion, motion_problem
    from facecloud.pipeline import prepare_keyframes
    from facecloud.registration.motion import rotation_angle_deg
    from facecloud.registration.result import face_mesh_distance

    rows = []
    for s in subjects:
        kept = {
            c: prepare_keyframes(
                [read(DATA / "rap3df" / s / f"{c}_depth.png")], cfg, np.random.default_rng(0)
            )[0]
            for c in captures(s)
        }
        motions = {}
        for a in kept:
            for b in kept:
                if a == b:
                    continue
                pa, pb = kept[a], kept[b]
                faces = pa.landmarks, pb.landmarks
                motion = global_motion(
                    pa.cloud, pb.cloud, cfg, np.random.default_rng(0), force=True, faces=faces
                )
                motions[a, b] = motion.T_target_source
                mesh = face_mesh_distance(motion.T_target_source, *faces)
                problem = motion_problem(pa.cloud, pb.cloud, motion, cfg, faces=faces)
                rows.append(
                    {
                        "part": part(s),
                        "case": f"{s[8:]} {a}->{b}",
                        "pair": [a, b],
                        "deg": rotation_angle_deg(motion.T_target_source),
                        "mesh_mm": None if mesh is None else mesh[0],
                        "mesh_points": None if mesh is None else mesh[1],
                        "problem": problem,
                    }
                )
        for r in rows[-len(motions) :]:
            a, b = r["pair"]
            if "front" in (a, b):
                r["pose_err_deg"] = 0.0
                continue
            composed = motions["front", b] @ np.linalg.inv(motions["front", a])
            r["pose_err_deg"] = rotation_angle_deg(motions[a, b] @ np.linalg.inv(composed))
            print(json.dumps(r), flush=True)
    for pt in ("tuning", "validation"):
        for label, sel in (("right", lambda e: e <= 10.0), ("wrong", lambda e: e > 10.0)):
            label += " (<= 10 deg from the front's composition)" if label == "right" else " (> 10)"
            g = [r for r in rows if r["part"] == pt and sel(r["pose_err_deg"])]
            mesh = [r["mesh_mm"] for r in g if r["mesh_mm"] is not None]
            refused = sum(r["problem"] is not None for r in g)
            print(
                f"| {pt} | {label} | {len(g)} | "
                f"{len(mesh)} | {quantiles(mesh) if mesh else '-'} | {refused} |"
            )
    print(
        "(columns: part, poses, directions, with a face mesh on both, its distance mm "
        "min / 10 % / median / 90 % / max, refused)"
    )
    return rows


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--only", default="", help="comma-separated substrings of subject names")
    p.add_argument("--skip-different", action="store_true")
    p.add_argument("--combinations", default="", help="a saved --json run: search decisions")
    p.add_argument("--appearance", action="store_true", help="colour histograms and landmarks only")
    p.add_argument("--poses", action="store_true", help="every capture pair's head motion")
    p.add_argument("--json", default="")
    args = p.parse_args(argv)
    only = [s for s in args.only.split(",") if s]
    subjects = [
        s
        for s in (*TUNING_SUBJECTS, *VALIDATION_SUBJECTS)
        if (DATA / "rap3df" / s).is_dir() and (not only or any(o in s for o in only))
    ]
    cfg = Config()
    print(f"# {' '.join(sys.argv)}\n# data {DATA}", flush=True)
    if args.combinations:
        combinations(json.loads(Path(args.combinations).read_text()))
        return 0
    if args.appearance or args.poses:
        rows = appearance(subjects) if args.appearance else poses(subjects, cfg)
        if args.json:
            Path(args.json).write_text(json.dumps(rows, indent=1))
        return 0
    t_start = time.perf_counter()
    prepared: dict[tuple[str, str], object] = {}

    def key(subject: str, capture: str):
        if (subject, capture) not in prepared:
            cloud = read(DATA / "rap3df" / subject / f"{capture}_depth.png")
            prepared[subject, capture] = prepare(cloud, cfg, np.random.default_rng(0))[0]
        return prepared[subject, capture]

    rows = []
    for s in subjects:
        for c in captures(s)[1:]:
            for a, b in (("front", c), (c, "front")):
                r = direction(key(s, a), key(s, b), cfg)
                r |= {"kind": "same", "part": part(s), "case": f"{s[8:]} {a}->{b}"}
                rows.append(r)
                print(json.dumps(r), flush=True)
    if not args.skip_different:
        for s in subjects:
            for o in subjects:
                if s == o:
                    continue
                r = direction(key(s, "front"), key(o, "front"), cfg)
                pa, pb = part(s), part(o)
                r |= {"kind": "different", "part": pa if pa == pb else "mixed"}
                r["case"] = f"{s[8:]} front->{o[8:]} front"
                rows.append(r)
                print(json.dumps(r), flush=True)
    print("\n| kind | part | n | accepted | " + " | ".join(STATS) + " |")
    print("|---|---|---|---|" + "---|" * len(STATS))
    for kind in ("same", "different"):
        for pt in ("tuning", "validation", "mixed"):
            g = [r for r in rows if r["kind"] == kind and r["part"] == pt]
            if not g:
                continue
            acc = sum(r["accepted"] for r in g)
            cells = [quantiles([r[k] for r in g]) for k in STATS]
            print(f"| {kind} | {pt} | {len(g)} | {acc} | " + " | ".join(cells) + " |")
    print("\n(each statistic: min / 10 % / median / 90 % / max)")
    wrong = [r for r in rows if r["accepted"] != (r["kind"] == "same")]
    for r in wrong:
        print(f"- wrong: {r['case']} ({r['kind']}, {r['part']}): {r['problem'] or 'accepted'}")
    print(f"\n# {time.perf_counter() - t_start:.0f} s in all")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
