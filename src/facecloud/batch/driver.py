"""The Dask driver of ``facecloud batch``: submit the jobs, follow them, write the report.

One Dask task per job (:func:`facecloud.batch.job.run_job`); a task gets the
job's paths and settings (a few kB), reads its scans on the worker and returns
a small summary, so no array goes through the scheduler. Without a client or
scheduler address, a ``LocalCluster`` of worker processes is started for the
run (``workers`` x ``threads_per_worker``, default one single-threaded worker
per core) and closed after it.

A worker that dies (killed, out of memory) costs the jobs it was running: the
scheduler runs them again elsewhere, up to ``distributed.scheduler.allowed-failures``
(default 3) deaths per job, then the job fails with ``KilledWorker``. A job
that raises ``OSError`` or ``MemoryError`` is retried ``retries`` times. A job's
own error (an unreadable scan, an alignment that fails) is recorded at once.

``DIR/report.json`` (written atomically at the end, also after Ctrl-C)::

    {"manifest", "out", "facecloud", "started", "seconds", "scheduler", "workers",
     "counts": {"ok", "skipped", "failed", "not run"},
     "jobs": [{"name", "status", "error", "seconds", "worker", "host", "pid", "started"}, ...]}

in manifest order; ``status`` is "ok", "skipped" (up to date), "failed" (with
the one-line ``error``) or "not run" (interrupted).
"""

from __future__ import annotations

import contextlib
import logging
import os
import shutil
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from facecloud.batch.job import OLD_PREFIX, TMP_PREFIX, one_line, run_job
from facecloud.batch.manifest import REPORT, Manifest, load_manifest
from facecloud.errors import FaceCloudError

__all__ = ["BatchReport", "local_cluster", "run"]

STATUSES = ("ok", "skipped", "failed", "not run")
LOCK = ".facecloud-batch.lock"


@dataclass
class BatchReport:
    """What a run did.

    Attributes
    ----------
    path : Path
        ``OUT/report.json``.
    jobs : list of dict
        One summary per job, manifest order: name, status (``"ok"``, ``"skipped"``,
        ``"failed"``, ``"not run"``), error, seconds, worker, host, pid, started.
    seconds : float
        Wall time of the run.
    data : dict
        What ``report.json`` holds.
    """

    path: Path
    jobs: list[dict[str, Any]]
    seconds: float
    data: dict[str, Any] = field(repr=False, default_factory=dict)

    @property
    def counts(self) -> dict[str, int]:
        """dict of str -> int: the number of jobs of each status (:data:`STATUSES`)."""
        return {s: sum(j["status"] == s for j in self.jobs) for s in STATUSES}

    @property
    def exit_code(self) -> int:
        """int: 0 when every job succeeded (or was up to date), else 1."""
        c = self.counts
        return 0 if c["failed"] == 0 and c["not run"] == 0 else 1


def _distributed() -> Any:
    try:
        import distributed
    except ImportError as exc:
        raise FaceCloudError(
            "facecloud batch runs on Dask, which is not installed: "
            "pip install 'facecloud[batch]' (or 'dask[distributed]')"
        ) from exc
    return distributed


def _cores() -> int:
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        return os.cpu_count() or 1


@contextlib.contextmanager
def _connect(
    client: Any, scheduler: str | None, workers: int | None, threads: int | None
) -> Iterator[tuple[Any, str]]:
    """The client to use and a description of the cluster for the log."""
    if client is not None:
        if scheduler is not None or workers is not None or threads is not None:
            raise FaceCloudError("give a client, or scheduler / workers / threads_per_worker")
        yield client, f"scheduler {client.scheduler.address}"
        return
    distributed = _distributed()
    if scheduler is not None:
        if workers is not None or threads is not None:
            raise FaceCloudError(
                "--workers and --threads-per-worker size a local cluster; with --scheduler "
                "the cluster's own workers run the jobs"
            )
        try:
            with distributed.Client(scheduler) as c:
                yield c, f"scheduler {scheduler}"
        except (OSError, TimeoutError) as exc:
            raise FaceCloudError(f"cannot reach the Dask scheduler {scheduler}: {exc}") from exc
        return
    threads = threads or 1
    if threads < 1 or (workers is not None and workers < 1):
        raise FaceCloudError("--workers and --threads-per-worker must be at least 1")
    workers = workers or max(1, _cores() // threads)
    with local_cluster(workers, threads) as cluster, distributed.Client(cluster) as c:
        yield c, f"local cluster of {workers} worker process(es) x {threads} thread(s)"


# what facecloud's LocalCluster changes in Dask's settings (see local_cluster)
LOCAL_SETTINGS = {
    "distributed.nanny.pre-spawn-environ.MALLOC_TRIM_THRESHOLD_": None,
    "distributed.worker.profile.enabled": False,
    "distributed.admin.tick.interval": "1s",
    "distributed.admin.system-monitor.interval": "5s",
    "distributed.worker.memory.monitor-interval": "1s",
}


def local_cluster(workers: int, threads_per_worker: int = 1) -> Any:
    """The ``LocalCluster`` facecloud starts, dashboard on a free port.

    Parameters
    ----------
    workers : int
        Processes, each with a nanny that restarts it when it dies.
    threads_per_worker : int

    Returns
    -------
    distributed.LocalCluster

    Raises
    ------
    FaceCloudError
        Dask (``distributed``) is not installed.

    Notes
    -----
    Settings (:data:`LOCAL_SETTINGS`) differ from Dask's defaults for throughput:

    * Dask's nanny starts workers with ``OMP_NUM_THREADS``, ``MKL_NUM_THREADS``,
      ``OPENBLAS_NUM_THREADS`` = 1 (kept) and ``MALLOC_TRIM_THRESHOLD_=65536``
      (dropped, unless set in the environment): with it glibc maps and unmaps
      every large array afresh, which cost a 19k-point 30-frame job ~0.45 s of
      system time (0.05 s without), ~20 % of its CPU.
    * No statistical profiler (sampling every 10 ms), the event loop's tick
      every 1 s (not 20 ms), the system monitor every 5 s (not 0.5 s), the
      memory monitor every 1 s (not 0.1 s): an idle 2-worker cluster used ~19 %
      of a core for them, ~2.5 % with these. The dashboard's profile page
      stays empty; to profile, start a cluster and pass ``scheduler``.
    """
    import dask

    distributed = _distributed()
    with dask.config.set(LOCAL_SETTINGS), _workers_ignore_ctrl_c():
        return distributed.LocalCluster(
            n_workers=workers,
            threads_per_worker=threads_per_worker,
            processes=True,
            dashboard_address=":0",
            # Dask's own log lines (a closing comm, the tasks Ctrl-C cancels, the nannies
            # killing busy workers) are not facecloud's output: a job's failure, a dead
            # worker's included, is its line and its entry in report.json
            silence_logs=logging.CRITICAL,
            preload=["facecloud.batch._worker"],  # Ctrl-C: the driver's, not the workers'
        )


@contextlib.contextmanager
def _workers_ignore_ctrl_c() -> Iterator[None]:
    """SIGINT ignored while the local cluster starts its worker processes, which inherit
    that (Python keeps an ignored SIGINT ignored): a Ctrl-C on the terminal reaches the
    whole process group, and is only the driver's, which cancels the jobs and closes the
    cluster. The price: a Ctrl-C during the start (a second or two) is ignored (blocking
    it instead does not keep it: Dask's threads take and drop it). Workers restarted later
    ignore it by their preload (:mod:`facecloud.batch._worker`)."""
    import signal

    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)


@contextlib.contextmanager
def _lock(out: Path) -> Iterator[None]:
    """Hold ``out/.facecloud-batch.lock`` for the run: two runs into one folder would
    remove each other's temporary folders."""
    try:
        import fcntl
    except ImportError:  # not on a POSIX system: no lock
        yield
        return
    with open(out / LOCK, "w") as f:
        try:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            raise FaceCloudError(
                f"another facecloud batch is writing into {out} (it holds {out / LOCK})"
            ) from None
        yield


def _clean(out: Path) -> None:
    """Remove the temporary folders an earlier, interrupted run left in ``out``."""
    for entry in out.iterdir():
        if entry.name.startswith((TMP_PREFIX, OLD_PREFIX)) and entry.is_dir():
            shutil.rmtree(entry, ignore_errors=True)


def run(
    manifest: str | os.PathLike[str] | Manifest,
    out: str | os.PathLike[str],
    client: Any = None,
    config: Any = None,
    *,
    scheduler: str | None = None,
    workers: int | None = None,
    threads_per_worker: int | None = None,
    retries: int = 2,
    progress: bool | None = None,
    log: Callable[[str], None] | None = None,
) -> BatchReport:
    """Run every job of ``manifest`` on Dask into ``out/<name>/``; write ``out/report.json``.

    Parameters
    ----------
    manifest : path or Manifest
        A manifest file (see :mod:`facecloud.batch.manifest`) or a :class:`Manifest` from
        ``load_manifest(path, out, config)``.
    out : path
        The output folder (created; one run at a time holds its lock file).
    client : distributed.Client, optional
        To run on; else ``scheduler``, the address of a running scheduler; default a
        ``LocalCluster`` for the run (:func:`local_cluster`).
    config : Config, path or dict, optional
        The settings under the manifest's, as for ``load_manifest``.
    scheduler : str, optional
    workers : int, optional
        Local cluster: processes (default one per core).
    threads_per_worker : int, optional
        Local cluster: threads each (default 1).
    retries : int
        Extra attempts of a job that raised ``OSError`` / ``MemoryError``.
    progress : bool, optional
        A progress bar on stderr (default: when stderr is a terminal); otherwise a line per
        finished job goes to ``log``.
    log : callable, optional
        Takes each line (default: none).

    Returns
    -------
    BatchReport
        ``exit_code`` 0 = all ok, 1 = some failed. Jobs whose folder is up to date are
        skipped (see :mod:`facecloud.batch.job`).

    Raises
    ------
    ManifestError
        Every problem of the manifest, before anything runs.
    FaceCloudError
        Dask is missing, the scheduler cannot be reached, or another run holds ``out``.
    """
    out = Path(out).absolute()
    if not isinstance(manifest, Manifest):
        manifest = load_manifest(manifest, out, config)
    if client is None:
        _distributed()  # the missing extra is reported before anything is written
    if progress is None:
        import sys

        progress = sys.stderr.isatty()
    out.mkdir(parents=True, exist_ok=True)
    with _lock(out):
        cluster = (client, scheduler, workers, threads_per_worker)
        return _run(manifest, out, cluster, retries, progress, log)


def _run(
    manifest: Manifest,
    out: Path,
    cluster: tuple[Any, str | None, int | None, int | None],
    retries: int,
    progress: bool,
    log: Callable[[str], None] | None,
) -> BatchReport:
    """:func:`run` with ``out``'s lock held; ``cluster``: ``(client, scheduler, workers,
    threads_per_worker)`` as given to :func:`run`."""
    client, scheduler = cluster[:2]
    _clean(out)
    start, started = time.perf_counter(), time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    results: dict[str, dict[str, Any]] = {}
    info: dict[str, Any] = {}
    try:
        with _connect(*cluster) as (c, where):
            info["scheduler"] = c.scheduler.address
            info["workers"] = len(c.nthreads())
            with _follower(progress, log, len(manifest.jobs)) as follow:
                follow.log(
                    f"batch: {len(manifest.jobs)} jobs on a {where} ({info['workers']} workers now)"
                )
                _submit_and_wait(c, manifest, out, retries, results, follow)
        complete = True
    except BaseException:
        complete = False
        raise
    finally:
        report = _report(manifest, out, results, info, started, time.perf_counter() - start)
        if complete or (client is None and scheduler is None):
            _clean(out)  # an interrupted local cluster is closed: no worker writes any more
    if log is not None and not progress:
        n = report.counts
        log(
            f"batch: {n['ok']} ok, {n['skipped']} up to date, {n['failed']} failed "
            f"in {report.seconds:.1f} s; report: {report.path}"
        )
    return report


def _submit_and_wait(
    client: Any,
    manifest: Manifest,
    out: Path,
    retries: int,
    results: dict[str, dict[str, Any]],
    follow: _Follower,
) -> None:
    distributed = _distributed()
    run_id = uuid.uuid4().hex[:12]
    topic = f"facecloud-batch-{run_id}"
    client.subscribe_topic(topic, lambda event: follow.started(event[1]["job"]))
    futures = {
        client.submit(
            run_job,
            job.spec(),
            str(out),
            topic,
            key=f"facecloud-batch-{job.name}-{run_id}",
            pure=False,
            retries=retries,
        ): job.name
        for job in manifest.jobs
    }
    try:
        for future in distributed.as_completed(futures):
            name = futures[future]
            try:
                summary = future.result()
            except Exception as exc:  # a dead worker (KilledWorker), or retries used up
                summary = {"name": name, "status": "failed", "error": one_line(exc)}
            results[name] = summary
            follow.finished(summary)
    except BaseException:
        client.cancel(list(futures))
        raise
    finally:
        with contextlib.suppress(Exception):
            client.unsubscribe_topic(topic)


def _report(
    manifest: Manifest,
    out: Path,
    results: dict[str, dict[str, Any]],
    info: dict[str, Any],
    started: str,
    seconds: float,
) -> BatchReport:
    import facecloud
    from facecloud.batch.job import write_json

    jobs = [
        results.get(j.name, {"name": j.name, "status": "not run", "error": None})
        for j in manifest.jobs
    ]
    data = {
        "manifest": str(manifest.path),
        "out": str(out),
        "facecloud": facecloud.__version__,
        "started": started,
        "seconds": seconds,
        "scheduler": info.get("scheduler"),
        "workers": info.get("workers"),
        "counts": {s: sum(j["status"] == s for j in jobs) for s in STATUSES},
        "jobs": jobs,
    }
    write_json(out / REPORT, data)
    return BatchReport(out / REPORT, jobs, seconds, data)


class _Follower:
    """Counts jobs as they start and finish; shows them as a rich bar or as log lines."""

    def __init__(self, bar: Any, log: Callable[[str], None] | None, total: int):
        self.bar, self._log, self.total = bar, log, total
        self.task = None if bar is None else bar.add_task("batch", total=total, status="")
        self.running: set[str] = set()
        self.counts = dict.fromkeys(STATUSES, 0)
        self.lock = threading.Lock()
        self._refresh()

    def log(self, line: str) -> None:
        if self.bar is not None:
            self.bar.console.print(line, markup=False, highlight=False)
        elif self._log is not None:
            self._log(line)

    def started(self, name: str) -> None:
        """Called from Dask's event thread when a worker starts the job ``name``."""
        with self.lock:
            self.running.add(name)
        self._refresh()

    def finished(self, summary: dict[str, Any]) -> None:
        with self.lock:
            self.running.discard(summary["name"])
            self.counts[summary["status"]] += 1
            done = self.counts["ok"] + self.counts["skipped"] + self.counts["failed"]
        self._refresh()
        status = summary["status"]
        line = f"[{done:>{len(str(self.total))}}/{self.total}] {status:<7} {summary['name']}"
        if status == "failed":
            line += f": {summary['error']}"
        elif "seconds" in summary:
            line += f"  {summary['seconds'].get('total', 0.0):.1f} s  {summary.get('worker')}"
        if self.bar is None or status == "failed":
            self.log(line)

    def _refresh(self) -> None:
        if self.bar is None:
            return
        with self.lock:
            c, running = self.counts, len(self.running)
            done = c["ok"] + c["skipped"] + c["failed"]
            text = (
                f"ok {c['ok']}  up to date {c['skipped']}  failed {c['failed']}  running {running}"
            )
        self.bar.update(self.task, completed=done, status=text)


@contextlib.contextmanager
def _follower(progress: bool, log: Callable[[str], None] | None, total: int) -> Iterator[_Follower]:
    if not progress:
        yield _Follower(None, log, total)
        return
    from facecloud._progress import progress_bar

    with progress_bar("batch", status=True, eta_label="ETA", transient=False) as bar:
        follow = _Follower(bar, log, total)
        yield follow
