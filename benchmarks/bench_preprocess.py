"""Benchmark: load + preprocess + normals, on a 200x200 face scan and on a 1M-point cloud.

Times are wall clock (``perf_counter``), best of ``--repeat``; "CPU s" is
``process_time`` (user + system of all threads: with 2 KD-tree workers it can
exceed wall time on an idle machine, and it is the fairer number when the
machine is shared). Each case runs in a fresh subprocess, so its peak resident memory
(``resource.getrusage(RUSAGE_SELF).ru_maxrss``: the whole process, Python and
imports included) belongs to that case alone. The input is written to a
temporary directory first (never into the repository) and read back with
``facecloud.io.read``, so "load" is the real file reader.

Cases:

* ``face200``: ``facecloud.synthetic.scan(face_mesh())``, 200x200 pixels,
  ~19k points, spacing ~1.1 mm, with its outliers and holes.
* ``range1M``: an analytic dome sampled as a 1000x1000 range image (1M points,
  spacing 1.3 mm, noise 0.15 mm): pixel-grid border, normals toward the sensor.
* ``cloud1M``: the same points without pixels or camera: geometric border
  detection and Hoppe propagation (the unorganised worst case).

Usage::

    .venv/bin/python benchmarks/bench_preprocess.py            # all cases, 3 repeats
    .venv/bin/python benchmarks/bench_preprocess.py --cases face200 --repeat 5
    .venv/bin/python benchmarks/bench_preprocess.py --format npz
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

CASES = ("face200", "range1M", "cloud1M")


def dome_scan(
    size: int, spacing: float = 1.3, z0: float = 600.0, noise: float = 0.15, seed: int = 0
):
    """A pinhole range scan (size x size pixels) of a 40 mm Gaussian dome, mm."""
    from facecloud.cloud import Camera, PointCloud

    rng = np.random.default_rng(seed)
    f = z0 / spacing
    c = (size - 1) / 2
    rows, cols = np.mgrid[0:size, 0:size]
    u, v = (cols - c) / f, (rows - c) / f
    width = 0.35 * size * spacing
    z = np.full(u.shape, z0)
    for _ in range(30):
        z = z0 - 40.0 * np.exp(-((z * u) ** 2 + (z * v) ** 2) / (2 * width**2))
    z = z + rng.normal(0.0, noise, z.shape)
    xyz = np.stack([z * u, z * v, z], -1).reshape(-1, 3)
    pix = np.stack([rows, cols], -1).reshape(-1, 2).astype(np.int32)
    return PointCloud(xyz, attributes={"pixel": pix}, camera=Camera(f, f, c, c, size, size))


def make_input(case: str, folder: Path, fmt: str) -> Path:
    from facecloud import io

    if case == "face200":
        from facecloud import synthetic

        cloud = synthetic.scan(synthetic.face_mesh(), rng=0)
    else:
        cloud = dome_scan(1000)
        if case == "cloud1M":
            from facecloud.cloud import PointCloud

            cloud = PointCloud(cloud.xyz)
    path = folder / f"{case}.{fmt}"
    io.write(cloud, path)
    return path


def _timed(times: dict[str, float], name: str, fn, *args, **kwargs):
    """``fn(*args, **kwargs)``, its wall and CPU time stored in ``times``."""
    t, c = time.perf_counter(), time.process_time()
    result = fn(*args, **kwargs)
    times[name] = time.perf_counter() - t
    times[f"{name}_cpu"] = time.process_time() - c
    return result


def child(path: Path, repeat: int) -> dict:
    """Run in a fresh process: time the stages, report the best of ``repeat`` and peak RSS."""
    t0 = time.perf_counter()
    from facecloud import io
    from facecloud.normals import estimate_normals
    from facecloud.preprocess import preprocess

    t_import = time.perf_counter() - t0
    rss_import = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    best: dict[str, float] = {}
    for _ in range(repeat):
        times: dict[str, float] = {}
        cloud = _timed(times, "load", io.read, path)
        clean, _kept = _timed(times, "preprocess", preprocess, cloud, rng=0)
        with_normals = _timed(times, "normals", estimate_normals, clean)
        times["total"] = times["load"] + times["preprocess"] + times["normals"]
        times["total_cpu"] = times["load_cpu"] + times["preprocess_cpu"] + times["normals_cpu"]
        for key, value in times.items():
            best[key] = min(best.get(key, np.inf), value)
    return {
        "points_in": len(cloud),
        "points_out": len(with_normals),
        "orientation": "viewpoint" if clean.camera is not None else "propagate",
        "import_s": t_import,
        "rss_after_import_mb": rss_import / 1024,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        **{f"{k}_s": v for k, v in best.items()},
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--cases", nargs="+", choices=CASES, default=list(CASES))
    parser.add_argument("--repeat", type=int, default=3, help="best of N runs per case")
    parser.add_argument("--format", choices=("ply", "npz"), default="ply")
    parser.add_argument("--json", action="store_true", help="print JSON instead of a table")
    parser.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.repeat)))
        return
    rows = {}
    with tempfile.TemporaryDirectory(prefix="bench_preprocess_") as tmp:
        for case in args.cases:
            path = make_input(case, Path(tmp), args.format)
            out = subprocess.run(
                [sys.executable, __file__, "--child", str(path), "--repeat", str(args.repeat)],
                check=True,
                capture_output=True,
                text=True,
            )
            rows[case] = json.loads(out.stdout.strip().splitlines()[-1])
    if args.json:
        print(json.dumps(rows, indent=2))
        return
    load = os.getloadavg()
    print(
        f"load average {load[0]:.2f} {load[1]:.2f} {load[2]:.2f}, {os.cpu_count()} cpus, format {args.format}, best of {args.repeat}"
    )
    print(
        "| case | points in -> out | orientation | load s | preprocess s | normals s "
        "| total s | total CPU s | peak RSS MB |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for case, r in rows.items():
        print(
            f"| {case} | {r['points_in']} -> {r['points_out']} | {r['orientation']} "
            f"| {r['load_s']:.3f} | {r['preprocess_s']:.3f} | {r['normals_s']:.3f} "
            f"| {r['total_s']:.3f} | {r['total_cpu_s']:.3f} | {r['peak_rss_mb']:.0f} |"
        )


if __name__ == "__main__":
    main()
