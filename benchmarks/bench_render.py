"""Rendering speed: ms per 512x512 frame for ~40k surfels (synthetic face scan).

Run:  .venv/bin/python benchmarks/bench_render.py [--repeat 15] [--points 40000]

Times (median and min of --repeat runs, after one warm-up):

* splat      the core on prepared surfels (normals + radii given)
* render     render() on a cloud with normals: + kNN radii, camera fit, compositing
* no-normals render() on a raw scan: + k=10 plane-fit normals
* animation  AnimationWriter, 10 frames to mp4 (per frame, incl. encoding)

Prints the machine load (1-minute average) before and after.
"""

from __future__ import annotations

import argparse
import math
import os
import tempfile
import time
from pathlib import Path

import numpy as np

from facecloud import synthetic as S
from facecloud.config import RenderConfig
from facecloud.normals import estimate_normals
from facecloud.render import AnimationWriter, fit_camera, render, splat, surfel_radii
from facecloud.render.image import SKIN


def timed(fn, repeat: int) -> tuple[float, float, float]:
    """Median and min wall time, and median CPU time of this process (ms): on a shared
    machine the CPU time shows the work, the wall time what a user waits."""
    fn()  # warm-up
    wall, cpu = [], []
    for _ in range(repeat):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return 1000 * float(np.median(wall)), 1000 * float(np.min(wall)), 1000 * float(np.median(cpu))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--points", type=int, default=40000, help="about this many points in the scan")
    ap.add_argument("--size", type=int, default=512)
    args = ap.parse_args()
    print(f"load before: {os.getloadavg()[0]:.2f} (1-min average, {os.cpu_count()} cores)")

    # the virtual scanner at 200x200 sees ~19.5k points of the face; scale the focal length for more
    k = math.sqrt(args.points / 19500.0)
    side = round(200 * k)
    cam = S.default_camera(side, side, focal=1400.0 * k)
    raw = S.scan(S.face_mesh(), camera=cam, rng=0, outlier_fraction=0.0, holes=0)
    cloud = estimate_normals(raw, k=16)
    n = len(cloud)
    view = fit_camera(cloud, width=args.size, height=args.size)
    radii = surfel_radii(cloud.xyz)
    colors = cloud.colors if cloud.colors is not None else np.tile(SKIN, (n, 1))
    print(f"{n} points, {args.size}x{args.size}, repeat {args.repeat}")

    rows = [
        ("splat", lambda: splat(cloud.xyz, cloud.normals, colors, radii, view)),
        ("render", lambda: render(cloud, width=args.size, height=args.size)),
        ("no-normals", lambda: render(raw, width=args.size, height=args.size)),
    ]
    for name, fn in rows:
        med, best, cpu = timed(fn, args.repeat)
        print(
            f"{name:11s} wall median {med:7.1f} ms   min {best:7.1f} ms   cpu median {cpu:7.1f} ms"
        )

    with tempfile.TemporaryDirectory() as tmp:
        frames = [cloud.transform(np.eye(4))] * 10
        t = time.perf_counter()
        size = RenderConfig(width=args.size, height=args.size)
        with AnimationWriter(Path(tmp) / "a.mp4", size) as anim:
            for c in frames:
                anim.append(c)
        per = 1000 * (time.perf_counter() - t) / len(frames)
        print(f"{'animation':11s} {per:7.1f} ms per frame (10 frames to mp4, incl. encoding)")
    print(f"load after: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
