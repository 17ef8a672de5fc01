"""Where a command's memory peaks: its resident set size sampled with the main thread's stack.

Runs one ``facecloud`` command in this process (as ``facecloud`` would: one BLAS thread,
the same click app) while a thread samples the resident set size (``/proc/self/statm``,
Linux) every ``--every`` seconds together with the facecloud frames of every thread's stack.
Prints the largest samples with their stacks, then a timeline (one line per ``--step`` s)::

    .venv/bin/python benchmarks/mem_trace.py -- morph a.ply b.ply --frames 5 --out o/

Sizes are bytes (10^9 = GB). Sampling costs a few per cent of the run; a peak shorter than
``--every`` can be missed (``benchmarks/bench_cli.py`` reports the true peak, from ``wait4``).
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import traceback


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def _frames(frame, depth: int) -> list[str]:
    stack = traceback.extract_stack(frame)
    ours = [f"{s.filename.split('facecloud/')[-1]}:{s.lineno} {s.name}" for s in stack
            if "facecloud" in s.filename]  # fmt: skip
    return ours[-depth:]


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--every", type=float, default=0.2, help="sampling interval, s")
    p.add_argument("--step", type=float, default=5.0, help="timeline interval, s")
    p.add_argument("--top", type=int, default=5, help="largest samples shown")
    p.add_argument("command", nargs=argparse.REMAINDER, help="-- then the facecloud command")
    args = p.parse_args()
    command = args.command[1:] if args.command[:1] == ["--"] else args.command
    if not command:
        p.error("give the facecloud command after --")

    from facecloud.cli import _one_blas_thread, app

    _one_blas_thread()
    main_id, samples, done = threading.get_ident(), [], threading.Event()

    def sample() -> None:
        while not done.is_set():
            frames = sys._current_frames()
            stacks = [_frames(f, 6 if tid == main_id else 4) for tid, f in frames.items()
                      if tid != threading.get_ident()]  # fmt: skip
            samples.append((time.perf_counter(), _rss(), [s for s in stacks if s]))
            done.wait(args.every)

    sampler = threading.Thread(target=sample, daemon=True)
    t0 = time.perf_counter()
    sampler.start()
    try:
        app.main(args=command, prog_name="facecloud", standalone_mode=False)
    finally:
        done.set()
        sampler.join()
        print(f"# {' '.join(command)}: {time.perf_counter() - t0:.1f} s")
        for t, rss, stacks in sorted(samples, key=lambda s: -s[1])[: args.top]:
            print(f"{t - t0:8.1f} s  {rss / 1e9:6.3f} GB")
            for stack in stacks:
                print("           " + " > ".join(stack))
        last = -float("inf")
        for t, rss, stacks in samples:
            if t - last >= args.step:
                last = t
                where = stacks[0][-1] if stacks else ""
                print(f"T {t - t0:7.1f} s  {rss / 1e9:6.3f} GB  {where}")


if __name__ == "__main__":
    main()
