"""What the colour landmarks cost a morph (#23): the same pair morphed with ``[landmarks] colour``
``"auto"`` and ``"off"`` in alternating rounds, in one process.

The pair is ``bench_morph.py speed``'s: two 283 x 283 synthetic range scans with colour
(neutral -> smile, 10 deg / 20 mm head motion, ~38k points each), the library's ``morph``
into 30 frames. Needs the ``landmarks`` extra (MediaPipe); without it both configs run the
shape-only path and the difference is noise. Prints each round's times, the medians and the
median of the per-round differences (a busy machine moves both alike).

Usage::

    .venv/bin/python benchmarks/bench_colour_cost.py [--rounds 6]
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from facecloud.config import Config
from facecloud.local.colour import available
from facecloud.pipeline import morph
from facecloud.synthetic import default_camera, scan_pair


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=6)
    args = ap.parse_args(argv)
    cam = default_camera(283, 283, focal=1400 * 283 / 200.0)
    src, tgt, _ = scan_pair("neutral", "smile", head_motion=(10.0, 20.0), rng=1, camera=cam)
    times = np.linspace(0.0, 1.0, 30)
    configs = {}
    for colour in ("auto", "off"):
        configs[colour] = Config()
        configs[colour].landmarks.colour = colour
        morph([src, tgt], times, configs[colour], rng=1)  # warm: imports, MediaPipe's graph
    took: dict[str, list[float]] = {c: [] for c in configs}
    for _ in range(args.rounds):
        for colour, cfg in configs.items():
            t0 = time.perf_counter()
            morph([src, tgt], times, cfg, rng=1)
            took[colour].append(time.perf_counter() - t0)
    print(f"# {len(src)} + {len(tgt)} points, 30 frames; landmarks extra installed: {available()}")
    for colour, ts in took.items():
        print(
            f"{colour}: " + " ".join(f"{t:.2f}" for t in ts) + f" s, median {np.median(ts):.3f} s"
        )
    diff = np.subtract(took["auto"], took["off"])
    print(f"auto - off per round: median {np.median(diff):+.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
