"""``facecloud batch`` on Dask against the same jobs one after another in one process.

Data: ``--jobs`` synthetic scan pairs (``facecloud.synthetic.scan_sequence``,
200 x 200 range images, ~19k points each; neutral -> a preset expression, seed
= the job's index, random head motion), one job each with ``--frames`` frames,
written as PLY with a manifest (not timed).

* ``local``: wall time of ``facecloud batch MANIFEST --out DIR --workers N``
  (a fresh process: imports, LocalCluster start and stop, every job) against
  ``bench_batch.py sequential`` (a fresh process that reads, morphs and writes
  the same jobs one after another, as ``facecloud morph`` does, BLAS on one
  thread as the CLI sets it), ``--repeat`` times, interleaved; then checks that
  both wrote byte-identical frames. Throughput ratio = sequential / batch.
  Also the CPU seconds of each side (the command and the worker processes it
  started): the baseline already uses ~1.2 cores (the pipeline prepares the
  two scans of a pair at once and queries k-d trees on every core), so on 2
  cores the ratio cannot pass about 2 x sequential wall / its CPU.
* ``cluster``: starts a scheduler and two workers by hand (``dask scheduler``,
  ``dask worker`` x 2, one thread each, on 127.0.0.1), waits for them, and
  times ``facecloud batch MANIFEST --out DIR --scheduler tcp://127.0.0.1:PORT``
  (cluster start not timed); checks the frames against the sequential run's.

The machine's load average is printed before and after: with other work
running, both sides slow down and the ratio is not trustworthy.

Usage::

    .venv/bin/python benchmarks/bench_batch.py local [--jobs 16] [--frames 30] [--workers 2] [--repeat 1]
    .venv/bin/python benchmarks/bench_batch.py cluster [--jobs 16] [--frames 30]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import resource
import shutil
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

EXPRESSIONS = ("smile", "jaw_open", "surprise", "brow_raise", "pucker", "frown", "laugh")
ROOT = Path(__file__).resolve().parents[1]


def make_data(folder: Path, jobs: int, frames: int) -> Path:
    """Scan pairs and the manifest in ``folder``; returns the manifest's path."""
    import tomli_w

    from facecloud.io import write
    from facecloud.synthetic import scan_sequence

    entries = []
    for i in range(jobs):
        expression = EXPRESSIONS[i % len(EXPRESSIONS)]
        a, b = folder / f"p{i:02d}_neutral.ply", folder / f"p{i:02d}_{expression}.ply"
        if not (a.exists() and b.exists()):
            clouds, _ = scan_sequence(["neutral", expression], rng=i)
            write(clouds[0], a)
            write(clouds[1], b)
        entries.append({"name": f"p{i:02d}", "keyframes": [a.name, b.name]})
    path = folder / "manifest.toml"
    path.write_text(tomli_w.dumps({"defaults": {"frames": frames}, "job": entries}))
    return path


def sequential(manifest: Path, out: Path) -> None:
    """The jobs one after another in this process: read, morph, write (as ``facecloud morph``)."""
    from facecloud.batch import load_manifest
    from facecloud.batch.job import morph_to_folder
    from facecloud.config import config_from_dict

    for job in load_manifest(manifest).jobs:
        folder = out / job.name
        folder.mkdir(parents=True)
        morph_to_folder(
            job.keyframes, job.frames, None, config_from_dict(job.config), job.seed, folder
        )


DASK_YAML = """\
# as docs/batch.md recommends for workers that run facecloud jobs
distributed:
  nanny:
    pre-spawn-environ:
      MALLOC_TRIM_THRESHOLD_: null
"""


def _env(**extra: str) -> dict[str, str]:
    src = str(ROOT / "src")
    path = os.environ.get("PYTHONPATH")
    return {**os.environ, "PYTHONPATH": src if not path else f"{src}{os.pathsep}{path}", **extra}


def _worker_env() -> dict[str, str | None]:
    return {k: os.environ.get(k) for k in ("OPENBLAS_NUM_THREADS", "MALLOC_TRIM_THRESHOLD_")}


def _cpu() -> float:
    """CPU seconds (user + system) of this process's finished descendants: the command, and
    the worker processes a LocalCluster in it started and waited for."""
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _timed(cmd: list[str]) -> tuple[float, float]:
    """(wall seconds, CPU seconds) of running ``cmd``."""
    cpu, start = _cpu(), time.perf_counter()
    res = subprocess.run(cmd, env=_env(), capture_output=True, text=True)
    seconds = time.perf_counter() - start
    if res.returncode != 0:
        sys.exit(f"failed ({res.returncode}): {' '.join(cmd)}\n{res.stderr[-3000:]}")
    return seconds, _cpu() - cpu


def _frames_digest(out: Path) -> dict[str, str]:
    return {
        str(p.relative_to(out)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(out.glob("*/frame*"))
    }


def _facecloud() -> list[str]:
    return [sys.executable, "-m", "facecloud"]


def _load() -> str:
    one, five, fifteen = os.getloadavg()
    return f"load average {one:.2f} {five:.2f} {fifteen:.2f} on {os.cpu_count()} cores"


def bench_local(args: argparse.Namespace, work: Path) -> dict:
    manifest = make_data(work, args.jobs, args.frames)
    rows = []
    print(_load(), flush=True)
    for r in range(args.repeat):
        for d in ("seq", "batch"):
            shutil.rmtree(work / d, ignore_errors=True)
        seq, seq_cpu = _timed(
            [sys.executable, __file__, "sequential", str(manifest), str(work / "seq")]
        )
        batch, batch_cpu = _timed(
            [*_facecloud(), "batch", str(manifest), "--out", str(work / "batch"),
             "--workers", str(args.workers)]
        )  # fmt: skip
        same = _frames_digest(work / "seq") == _frames_digest(work / "batch")
        rows.append(
            {"sequential_s": seq, "sequential_cpu_s": seq_cpu, "batch_s": batch,
             "batch_cpu_s": batch_cpu, "ratio": seq / batch, "same": same}
        )  # fmt: skip
        print(
            f"round {r + 1}: sequential {seq:6.1f} s (CPU {seq_cpu:6.1f} s), "
            f"batch ({args.workers} workers) {batch:6.1f} s (CPU {batch_cpu:6.1f} s), "
            f"ratio {seq / batch:.2f}x, frames identical: {same}; {_load()}",
            flush=True,
        )
    report = json.loads((work / "batch" / "report.json").read_text())
    wall = sorted(j["seconds"]["total"] for j in report["jobs"])
    cpu = sorted(j["seconds"]["cpu"] for j in report["jobs"])
    print(
        f"batch per job (last round): median {wall[len(wall) // 2]:.2f} s, CPU median "
        f"{cpu[len(cpu) // 2]:.2f} s, sum {sum(cpu):.1f} s of the run's {rows[-1]['batch_cpu_s']:.1f} s"
    )
    return {"rows": rows, "jobs": args.jobs, "frames": args.frames, "workers": args.workers}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def bench_cluster(args: argparse.Namespace, work: Path) -> dict:
    from distributed import Client

    manifest = make_data(work, args.jobs, args.frames)
    dask = [str(Path(sys.executable).with_name("dask"))]
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    (work / "dask").mkdir(exist_ok=True)
    (work / "dask" / "facecloud.yaml").write_text(DASK_YAML)
    env = _env(DASK_CONFIG=str(work / "dask"))
    log = open(work / "cluster.log", "w")  # noqa: SIM115 - closed in finally
    procs = [
        subprocess.Popen(
            [*dask, "scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"],
            env=env, stdout=log, stderr=subprocess.STDOUT,
        )
    ]  # fmt: skip
    try:
        for _ in range(2):
            procs.append(
                subprocess.Popen(
                    [*dask, "worker", address, "--nthreads", "1", "--no-dashboard"],
                    env=env, stdout=log, stderr=subprocess.STDOUT,
                )
            )  # fmt: skip
        with Client(address, timeout=60) as c:
            c.wait_for_workers(2, timeout=120)
            print(f"worker environment: {c.run(_worker_env)}")
        print(f"cluster: scheduler {address} + 2 workers (pids {[p.pid for p in procs]})")
        print(_load(), flush=True)
        shutil.rmtree(work / "cluster", ignore_errors=True)
        seconds, _ = _timed(
            [*_facecloud(), "batch", str(manifest), "--out", str(work / "cluster"),
             "--scheduler", address]
        )  # fmt: skip
        report = json.loads((work / "cluster" / "report.json").read_text())
        workers = sorted({j["worker"] for j in report["jobs"]})
        print(f"facecloud batch --scheduler {address}: {seconds:.1f} s, {report['counts']}, "
              f"jobs ran on {workers}; {_load()}")  # fmt: skip
        if not (work / "seq").is_dir():
            _timed([sys.executable, __file__, "sequential", str(manifest), str(work / "seq")])
        same = _frames_digest(work / "seq") == _frames_digest(work / "cluster")
        print(f"frames identical to the sequential run's: {same}")
        return {"seconds": seconds, "workers": workers, "same": same, "counts": report["counts"]}
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=30)
            except subprocess.TimeoutExpired:
                p.kill()
        log.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="mode", required=True)
    for name in ("local", "cluster"):
        p = sub.add_parser(name)
        p.add_argument("--jobs", type=int, default=16)
        p.add_argument("--frames", type=int, default=30)
        p.add_argument("--workers", type=int, default=2)
        p.add_argument("--repeat", type=int, default=1)
        p.add_argument("--work", type=Path, default=None, help="Keep data and outputs here.")
        p.add_argument("--json", type=Path, default=None, help="Also write the numbers here.")
    p = sub.add_parser("sequential", help="(internal) the one-process baseline")
    p.add_argument("manifest", type=Path)
    p.add_argument("out", type=Path)
    args = parser.parse_args()
    if args.mode == "sequential":
        os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # as the facecloud command does
        os.environ.setdefault("MKL_NUM_THREADS", "1")
        sequential(args.manifest, args.out)
        return
    work = args.work or Path(tempfile.mkdtemp(prefix="bench_batch_"))
    work.mkdir(parents=True, exist_ok=True)
    result = (bench_local if args.mode == "local" else bench_cluster)(args, work)
    result["load_after"] = os.getloadavg()
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))
    if args.work is None:
        shutil.rmtree(work, ignore_errors=True)


if __name__ == "__main__":
    main()
