"""The command line's resource promises: peak memory of ``morph`` against the frame count,
and the size of ``view``'s page against the frame count.

A pair of virtual range scans of the procedural face (``facecloud.synthetic.scan_pair``,
``--size`` x ``--size`` pixels; 290 gives about 40k points a scan) is written as PLY;
then, each in a fresh process as a user runs it:

* ``facecloud morph a.ply b.ply --frames N --out DIR`` for each N of ``--frames``: wall
  time (from the parent), peak RSS of the child (``wait4``), the folder's size on disk
  (deleted after each run unless ``--keep``);
* ``facecloud view DIR --out v.html`` of a morph folder of each N of ``--viewer``: the
  page's size (one piece per segment: it should not grow with N).

Usage::

    .venv/bin/python benchmarks/bench_cli.py [--size 290] [--frames 30 300 3000] [--viewer 30 300] [--head-motion 10 20]
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def run(args: list[str]) -> tuple[float, float, str]:
    """(wall s, peak RSS MB, stderr) of ``facecloud ARGS`` in a fresh process."""
    t0 = time.perf_counter()
    proc = subprocess.Popen(
        [sys.executable, "-m", "facecloud", *args],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    err = proc.stderr.read().decode() if proc.stderr else ""
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - t0
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"facecloud {' '.join(args)} failed:\n{err}")
    return wall, usage.ru_maxrss / 1024.0, err


def folder_mb(path: Path) -> float:
    return sum(p.stat().st_size for p in path.iterdir()) / 2**20


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--size", type=int, default=290, help="scan width and height, pixels")
    p.add_argument("--frames", type=int, nargs="*", default=[30, 300, 3000])
    p.add_argument("--viewer", type=int, nargs="*", default=[30, 300])
    p.add_argument("--keep", default="", help="work in this folder and keep it")
    p.add_argument(
        "--head-motion", type=float, nargs=2, default=[10.0, 20.0], metavar=("DEG", "MM"),
        help="the target scan's head motion (scan_pair's head_motion)",
    )  # fmt: skip
    args = p.parse_args()

    from facecloud.io import write
    from facecloud.synthetic import default_camera, scan_pair

    work = Path(args.keep or tempfile.mkdtemp(prefix="bench_cli."))
    work.mkdir(parents=True, exist_ok=True)
    cam = default_camera(args.size, args.size, focal=1400.0 * args.size / 200.0)
    src, tgt, _ = scan_pair(
        "neutral", "smile", head_motion=tuple(args.head_motion), rng=1, camera=cam
    )
    a, b = work / "a.ply", work / "b.ply"
    write(src, a)
    write(tgt, b)
    print(
        f"{args.size}x{args.size} scans: {len(src)} and {len(tgt)} points; "
        f"load {os.getloadavg()[0]:.2f}",
        flush=True,
    )
    try:
        for n in sorted(set(args.frames) | set(args.viewer)):
            out = work / f"frames_{n}"
            wall, peak, err = run(["morph", str(a), str(b), "--frames", str(n), "--out", str(out)])
            line = err.strip().splitlines()[-1] if err.strip() else ""
            if n in args.frames:
                print(
                    f"morph --frames {n:>5}: {wall:6.1f} s wall, peak RSS {peak:6.0f} MB, "
                    f"{folder_mb(out):7.1f} MB on disk  ({line})",
                    flush=True,
                )
            if n in args.viewer:
                page = work / f"viewer_{n}.html"
                wall, peak, _ = run(["view", str(out), "--out", str(page)])
                print(
                    f"view of {n:>5} frames: {page.stat().st_size / 2**20:6.2f} MB page, "
                    f"{wall:.1f} s wall, peak RSS {peak:.0f} MB",
                    flush=True,
                )
            if not args.keep:
                shutil.rmtree(out)
        print(f"load {os.getloadavg()[0]:.2f}")
    finally:
        if not args.keep:
            shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
