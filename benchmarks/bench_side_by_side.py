"""Two or more checkouts' 40k-point morph into 30 frames, side by side ("no slower than today").

The pair is ``bench_morph.py speed``'s (two 283 x 283 synthetic range scans with colour,
neutral -> smile, 10 deg / 20 mm head motion, ~38k points each), the library's ``morph``
into 30 frames. Each round runs every checkout in a fresh process, one after the other
(``PYTHONPATH=<checkout>/src``, this interpreter): a warm-up morph, then ``--runs`` timed
ones. The machine's speed drifts between minutes, so rounds alternate and the medians are
over all rounds. A checkout is ``PATH`` or ``PATH:COLOUR`` (``[landmarks] colour``:
``auto``, ``on`` or ``off``; default: that checkout's own default).

Usage::

    git worktree add /tmp/old 02ee9be
    .venv/bin/python benchmarks/bench_side_by_side.py /tmp/old . .:off --rounds 6 --runs 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
from pathlib import Path


def child(runs: int, colour: str) -> None:
    """Inside the checkout's process: print the timed runs' seconds on one line."""
    import time

    import numpy as np

    import facecloud
    from facecloud.config import Config
    from facecloud.pipeline import morph
    from facecloud.synthetic import default_camera, scan_pair

    here = Path(facecloud.__file__).resolve()
    if Path(os.environ["PYTHONPATH"]).resolve() not in here.parents:
        raise SystemExit(f"facecloud imported from {here}, not from {os.environ['PYTHONPATH']}")
    cam = default_camera(283, 283, focal=1400 * 283 / 200.0)
    src, tgt, _ = scan_pair("neutral", "smile", head_motion=(10.0, 20.0), rng=1, camera=cam)
    times = np.linspace(0.0, 1.0, 30)
    config = Config()
    if colour:
        config.landmarks.colour = colour
    morph([src, tgt], times, config, rng=1)  # warm: imports, MediaPipe's graph
    took = []
    for _ in range(runs):
        t0 = time.perf_counter()
        morph([src, tgt], times, config, rng=1)
        took.append(time.perf_counter() - t0)
    print(" ".join(f"{t:.4f}" for t in took))


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("checkouts", nargs="*", help="PATH or PATH:COLOUR (two or more)")
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--runs", type=int, default=3, help="timed morphs per process")
    ap.add_argument("--child", nargs=2, metavar=("RUNS", "COLOUR"), help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.child:
        child(int(args.child[0]), args.child[1])
        return 0
    if len(args.checkouts) < 2:
        ap.error("give two or more checkouts")
    specs = []
    for spec in args.checkouts:
        path, _, colour = spec.partition(":")
        src = Path(path).resolve() / "src"
        if not (src / "facecloud").is_dir():
            ap.error(f"{spec}: no src/facecloud under {path}")
        specs.append((spec, src, colour))
    took: dict[str, list[float]] = {spec: [] for spec, _, _ in specs}
    for r in range(args.rounds):
        for spec, src, colour in specs:
            env = dict(os.environ, PYTHONPATH=str(src))
            out = subprocess.run(
                [sys.executable, __file__, "--child", str(args.runs), colour],
                env=env,
                capture_output=True,
                text=True,
                check=True,
            )
            ts = [float(t) for t in out.stdout.split()]
            took[spec] += ts
            print(f"round {r + 1} {spec}: " + " ".join(f"{t:.2f}" for t in ts), flush=True)
    print(f"# load average at end {os.getloadavg()[0]:.2f}")
    for spec, ts in took.items():
        print(
            f"{spec}: median {statistics.median(ts):.3f} s over {len(ts)} runs "
            f"({min(ts):.2f}-{max(ts):.2f})"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
