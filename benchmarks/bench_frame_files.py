"""Frame files that stand alone (issue #26), on the real captures nothing was tuned on.

Cases: the validation subjects of ``bench_real.py`` (``VALIDATION_SUBJECTS``, RAP3DF Kinect v2
captures under ``$FACECLOUD_DATA/rap3df``): ``front -> capture`` for each of a subject's other
captures, and ``front, capture 1, capture 2`` as a 3-keyframe sequence. A pair the rigid stage
refuses (exit 2 of ``facecloud morph``) is morphed with ``force=True`` and marked ``forced``:
what is measured here is the frame files, not the alignment.

Each case is ``animate``-d once (``facecloud.pipeline.animate``, default config, seed 0) and its
frames made as ``facecloud morph`` writes them: ``Animation.frame_file`` (the default files) and
``Animation.frame`` (what ``--all-points`` writes, and what the viewer and ``render`` replay).
Each keyframe is prepared as ``animate`` prepares it (``prepare_keyframes`` with the same seed).

Per keyframe time ``t = k`` (``s`` = keyframe k's raw pixel spacing, ``bench_real.raw_spacing``
of its back-projected depth image; distances in keyframe k's sensor frame, where the frames at
``t = k`` are):

* ``x``: points of the file / points of the prepared keyframe (target <= 1.05); ``x all``:
  the same for the ``--all-points`` file (today's).
* ``off%``: share of the file's points farther than 1.5 s from the raw depth cloud (its
  nearest point), next to the prepared keyframe's own (target: file <= prepared + 0.1).

Over every frame of ``frame_times(K, 30)``:

* ``~0``: points of the files at opacity below 1/255 (in the ``--all-points`` files: what the
  default files must not hold); ``min op``: the smallest opacity in a default file.
* ``double%`` (frames at t = s + 0.35, s + 0.5, s + 0.65 of each segment s, the largest): share
  of the fully shown points (both scans) with a fully shown point of the other scan within
  0.5 s (two scans interleaved on one surface), in the file and in the full frame.
* ``gap%`` (the same frames): share of the full frame's shown points (opacity >= 0.5) with no
  point of the file within 1.5 s.
* ``speckle`` (the same frames): ``bench_real.py``'s speckle (per mille of the face) of the
  file rendered alone (``render``, 512 x 512, keyframe s's camera), next to the full frame's.

``--speed SIZE``: instead, the cost of the files on a synthetic SIZE x SIZE pair (neutral ->
smile, as ``bench_morph.py speed``): 30 frames made (``Animation.frame``) and written with
``write_frames`` as ``--all-points`` files and as default files (``frame_file`` + segments.npz),
alternating, 3 runs each, medians.

Usage::

    .venv/bin/python benchmarks/bench_frame_files.py              # ~4 minutes
    .venv/bin/python benchmarks/bench_frame_files.py --only 3GXDQET --json out.json
    .venv/bin/python benchmarks/bench_frame_files.py --speed 283
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import warnings
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_real import (
    DATA,
    RENDER_SIZE,
    VALIDATION_SUBJECTS,
    per_mille,
    real_keyframe,
    speckle_masks,
)
from facecloud.config import Config
from facecloud.errors import AlignmentError
from facecloud.pipeline import animate, frame_times, prepare_keyframes
from facecloud.render import fit_camera, render

OFF_SPACINGS = 1.5
DUST = 1.0 / 255.0


def captures(subject: str) -> list[str]:
    folder = DATA / "rap3df" / subject
    names = sorted(p.name.removesuffix("_depth.png") for p in folder.glob("*_depth.png"))
    return [n for n in names if n != "front"]


def cases(only: list[str]) -> list[tuple[str, list[str]]]:
    out = []
    for subject in VALIDATION_SUBJECTS:
        if only and not any(o in subject for o in only):
            continue
        others = captures(subject)
        out += [(subject, ["front", c]) for c in others]
        out.append((subject, ["front", *others[:2]]))
    return out


def off_share(xyz: np.ndarray, key) -> float:
    d, _ = key.tree.query(xyz, workers=-1)
    return 100.0 * float(np.mean(d > OFF_SPACINGS * key.spacing)) if len(xyz) else 0.0


def layers(animation, t: float, key) -> tuple[float, ...]:
    """(double% file, double% frame, gap%, speckle file, speckle frame) of the frame at ``t``;
    ``key``: the keyframe starting its segment."""
    s = min(int(np.floor(t)), animation.n_keyframes - 2)
    seg = animation.segments[s]
    full = animation.frame(t)
    o = full.attributes["opacity"]
    f = seg.shown(t - s)
    src = np.arange(len(full)) < seg.n_source

    def doubled(keep: np.ndarray) -> float:
        a, b = np.flatnonzero(keep & src), np.flatnonzero(keep & ~src)
        if not len(a) or not len(b):
            return 0.0
        da, _ = cKDTree(full.xyz[b]).query(full.xyz[a], workers=-1)
        db, _ = cKDTree(full.xyz[a]).query(full.xyz[b], workers=-1)
        close = np.sum(da < 0.5 * key.spacing) + np.sum(db < 0.5 * key.spacing)
        return 100.0 * float(close) / (len(a) + len(b))

    file = animation.frame_file(t, full)
    d, _ = cKDTree(file.xyz).query(full.xyz[o >= 0.5], workers=-1)
    gap = 100.0 * float(np.mean(d > 1.5 * key.spacing))
    cam = fit_camera(key.cloud, width=RENDER_SIZE, height=RENDER_SIZE)
    T = np.linalg.inv(cam.T_cloud_camera)
    z = float(np.median(key.cloud.xyz @ T[2, :3] + T[2, 3]))
    speckle = []
    for cloud in (file, full):
        face, speck, _ = speckle_masks(
            render(cloud, cam, return_alpha=True), key.spacing * cam.fx / z
        )
        speckle.append(per_mille(speck, face))
    return doubled(f >= 1.0), doubled(o >= 1.0), gap, *speckle


def run_case(subject: str, names: list[str], seed: int) -> dict:
    keys = [real_keyframe(subject, n) for n in names]
    clouds = [k.cloud for k in keys]
    config = Config()
    t0 = time.perf_counter()
    forced = False
    try:
        animation = animate(clouds, config, seed)
    except AlignmentError:
        forced = True
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            animation = animate(clouds, config, seed, force=True)
    prepared = [p.cloud for p in prepare_keyframes(clouds, config, np.random.default_rng(seed))]
    row: dict = {
        "case": f"{subject.removeprefix('subject_')} {' -> '.join(names)}",
        "forced": forced,
        "keyframes": [],
    }
    for k, key in enumerate(keys):
        file = animation.frame_file(float(k))
        full = animation.frame(float(k))
        row["keyframes"].append(
            {
                "t": k,
                "prepared": len(prepared[k]),
                "file": len(file),
                "all_points": len(full),
                "x": len(file) / len(prepared[k]),
                "x_all": len(full) / len(prepared[k]),
                "off%_file": off_share(file.xyz, key),
                "off%_prepared": off_share(prepared[k].xyz, key),
                "off%_all_points": off_share(full.xyz, key),
            }
        )
    dust_all = dust_file = 0
    min_op = 1.0
    for t in frame_times(len(keys), 30):
        full = animation.frame(float(t))
        file = animation.frame_file(float(t), full)
        dust_all += int(np.sum(full.attributes["opacity"] < DUST))
        dust_file += int(np.sum(file.attributes["opacity"] < DUST))
        min_op = min(min_op, float(file.attributes["opacity"].min()))
    row |= {"dust_all_points": dust_all, "dust_file": dust_file, "min_opacity_file": min_op}
    mids = [s + u for s in range(len(keys) - 1) for u in (0.35, 0.5, 0.65)]
    measured = [layers(animation, t, keys[int(t)]) for t in mids]
    row["double%_file"] = max(m[0] for m in measured)
    row["double%_all_points"] = min(m[1] for m in measured)
    row["gap%"] = max(m[2] for m in measured)
    row["speckle_file"] = max(m[3] for m in measured)
    row["speckle_all_points"] = max(m[4] for m in measured)
    row["time_s"] = time.perf_counter() - t0
    return row


def speed(size: int) -> None:
    import os
    import tempfile

    from facecloud.io import write_frames
    from facecloud.synthetic import default_camera, scan_pair

    cam = default_camera(size, size, focal=1400.0 * size / 200.0)
    src, tgt, _ = scan_pair("neutral", "smile", head_motion=(10.0, 20.0), rng=1, camera=cam)
    animation = animate([src, tgt], Config(), 1)
    times = np.linspace(0.0, 1.0, 30)
    walls: dict[bool, list[float]] = {True: [], False: []}
    sizes: dict[bool, int] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for run in range(6):
            all_points = run % 2 == 0
            out = Path(tmp) / f"r{run}"
            t0 = time.perf_counter()
            frames = (animation.frame(float(t)) for t in times)
            write_frames(frames, times, out, motion=animation, all_points=all_points)
            walls[all_points].append(time.perf_counter() - t0)
            sizes[all_points] = sum(f.stat().st_size for f in out.iterdir())
    n_all = len(animation.frame(0.5))
    n_own = len(animation.frame_file(0.5))
    for all_points, label in ((True, "--all-points"), (False, "default")):
        print(
            f"{size}x{size}: 30 frames written, {label:12s}: median "
            f"{np.median(walls[all_points]):.2f} s (runs {', '.join(f'{w:.2f}' for w in walls[all_points])}), "
            f"{sizes[all_points] / 1e6:.1f} MB on disk"
        )
    print(f"points at t = 0.5: {n_all} (all points), {n_own} (file); load {os.getloadavg()[0]:.2f}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--only", default="", help="comma-separated substrings of subject names")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", default="")
    p.add_argument("--speed", type=int, default=0, help="the files' cost on SIZE x SIZE scans")
    args = p.parse_args(argv)
    if args.speed:
        speed(args.speed)
        return 0
    only = [s for s in args.only.split(",") if s]
    print(f"# {' '.join(sys.argv)}\n# data {DATA}")
    rows = []
    for subject, names in cases(only):
        rows.append(run_case(subject, names, args.seed))
        r = rows[-1]
        for k in r["keyframes"]:
            print(
                f"{r['case'] + (' (forced)' if r['forced'] else ''):44s} t={k['t']}: "
                f"file {k['file']:6d} / prepared {k['prepared']:6d} = {k['x']:.3f}x "
                f"(all points {k['x_all']:.2f}x); off% file {k['off%_file']:.3f} "
                f"prepared {k['off%_prepared']:.3f} (all points {k['off%_all_points']:.2f})",
                flush=True,
            )
        print(
            f"{'':44s} ~0 points: files {r['dust_file']}, all points {r['dust_all_points']}; "
            f"min opacity {r['min_opacity_file']:.3f}; double% file {r['double%_file']:.2f} "
            f"(all points {r['double%_all_points']:.1f}); gap% {r['gap%']:.3f}; speckle "
            f"{r['speckle_file']:.2f} per mille (all points {r['speckle_all_points']:.2f}); "
            f"{r['time_s']:.0f} s",
            flush=True,
        )
    keys = [k for r in rows for k in r["keyframes"]]
    summary = {
        "cases": len(rows),
        "forced": sum(r["forced"] for r in rows),
        "keyframe_times": len(keys),
        "x_max": max(k["x"] for k in keys),
        "x_all_max": max(k["x_all"] for k in keys),
        "off_excess_max": max(k["off%_file"] - k["off%_prepared"] for k in keys),
        "off_excess_all_points_max": max(k["off%_all_points"] - k["off%_prepared"] for k in keys),
        "dust_file": sum(r["dust_file"] for r in rows),
        "dust_all_points": sum(r["dust_all_points"] for r in rows),
        "min_opacity_file": min(r["min_opacity_file"] for r in rows),
        "double%_file_max": max(r["double%_file"] for r in rows),
        "double%_all_points_min": min(r["double%_all_points"] for r in rows),
        "gap%_max": max(r["gap%"] for r in rows),
        "speckle_file_max": max(r["speckle_file"] for r in rows),
        "speckle_all_points_max": max(r["speckle_all_points"] for r in rows),
    }
    print("\nsummary: " + json.dumps({k: round(v, 4) for k, v in summary.items()}))
    ok = summary["x_max"] <= 1.05 and summary["off_excess_max"] <= 0.1
    ok &= summary["dust_file"] == 0
    print(
        f"targets (x <= 1.05, off% <= prepared + 0.1, no ~0 points): {'met' if ok else 'NOT met'}"
    )
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "summary": summary}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
