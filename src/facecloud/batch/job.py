"""One batch job, run on a Dask worker: read the keyframes, morph, write the job's folder.

A job's folder ``DIR/<name>/`` holds what ``facecloud morph --out`` writes
(``frame_0000.ply`` ..., ``frames.json``, ``motion.json``, ``opacity.npz``, ``segments.npz``), the animations of ``render``,
``viewer.html`` when ``view``, and ``job.json``::

    {"name", "status": "ok" | "failed", "error": one line or null,
     "inputs": [{"path", "sha256"}, ...],   # the keyframes and the files they name
     "spec": {"frames", "at", "seed", "render", "view"}, "config": {every setting},
     "files": [...],
     "seconds": {"check", "read", "morph", "write", "render", "view", "total", "cpu"},
     "worker", "host", "pid", "started" (UTC, ISO 8601), "facecloud": version}

Everything is written into ``DIR/.tmp-<name>-<token>/`` first, which is renamed
onto ``DIR/<name>/`` when complete (an older folder of the job is first renamed
aside, then deleted): a crash, a Ctrl-C or a killed worker leaves either the
old folder or the new one, never half of one; leftover temporary folders are
removed by the next run.

A job whose folder records success with the same fingerprint (the inputs'
sha256 in order, the frame spec, seed, outputs and every setting) and still has
its files is skipped without writing anything. A job's own
:class:`~facecloud.errors.FaceCloudError` (an unreadable scan, an alignment that
fails), or any other error of the computation, is a failure recorded in its
job.json and returned, not raised: it would fail again; so is an input that
cannot be read for its checksum. ``OSError`` and ``MemoryError`` while the job
computes or writes (a full disk, a busy machine) are raised, so that Dask
retries the job (``retries``).
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import time
import uuid
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any

from facecloud.batch.manifest import JOB_FILE, VIEWER, config_from_dict
from facecloud.errors import FaceCloudError, name_keyframes

__all__ = [
    "morph_to_folder",
    "run_job",
    "single_threaded",
    "write_json",
]

TMP_PREFIX = ".tmp-"
OLD_PREFIX = ".old-"
_DEPTH_SUFFIXES = (".png", ".tif", ".tiff")
_DESCRIPTOR_SUFFIXES = (".json", ".toml")


def morph_to_folder(
    keyframes: list[str],
    frames: int | None,
    at: list[float] | None,
    config: Any,
    seed: int,
    folder: Path,
    sinks: Sequence[Any] = (),
) -> tuple[list[float], list[str], dict[str, float]]:
    """Every call of a job into facecloud's pipeline: read the keyframes, morph, write the frames.

    Parameters
    ----------
    keyframes : list of str
        Scan files, in time order (two or more).
    frames : int or None
        N frames evenly over ``[0, K - 1]`` (used when ``at`` is None).
    at : list of float or None
        The frame times.
    config : Config
    seed : int
        As ``facecloud morph --seed``.
    folder : Path
        An existing folder (the job's temporary one): receives ``frame_0000.ply ...``,
        ``frames.json``, ``motion.json`` (and ``opacity.npz``, ``segments.npz``), exactly as
        ``facecloud morph KEYFRAMES --frames N | --at T,... --seed SEED -c ...`` writes them
        (:func:`facecloud.io.write_morph`, one frame at a time: memory does not grow with the
        frame count).
    sinks : sequence
        Objects given each frame in time order by ``append(cloud)`` (every point, as
        rendered).

    Returns
    -------
    times : list of float
    names : list of str
        The frame files' names.
    seconds : dict of str -> float
        ``read``, ``morph`` (matching the segments) and ``write`` (making and writing the
        frames, the sinks' time included).

    Raises
    ------
    FaceCloudError
        What reading and the pipeline raise.
    """
    import numpy as np

    from facecloud.io import read, write_morph
    from facecloud.pipeline import animate
    from facecloud.results import frame_times, segments_for

    clock = time.perf_counter()
    clouds = [read(p) for p in keyframes]
    read_s = time.perf_counter() - clock
    times = frame_times(len(keyframes), frames) if at is None else np.asarray(at, np.float64)
    try:
        animation = animate(clouds, config, seed, segments_for(times, len(keyframes)))
    except FaceCloudError as exc:  # "keyframe i" named by its file
        raise name_keyframes(exc, keyframes) from None
    del clouds
    morph_s = time.perf_counter() - clock - read_s
    writer = write_morph(
        animation,
        times,
        folder,
        in_place=True,
        all_points=config.morph.all_points,
        sinks=lambda _folder: sinks,
    )
    write_s = time.perf_counter() - clock - read_s - morph_s
    return times.tolist(), writer.names, {"read": read_s, "morph": morph_s, "write": write_s}


@contextlib.contextmanager
def single_threaded() -> Iterator[None]:
    """Context manager: numpy's BLAS/OpenMP pools on one thread for the block (threadpoolctl,
    when installed; else nothing changes).

    Dask's nanny already starts every worker process with ``OMP_NUM_THREADS``,
    ``MKL_NUM_THREADS`` and ``OPENBLAS_NUM_THREADS`` = 1 (its
    ``distributed.nanny.pre-spawn-environ``); this also covers workers started without a
    nanny. The pipeline's own threads (k-d tree queries, the two scans of a pair prepared at
    once) are unaffected.
    """
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:
        yield
        return
    with threadpool_limits(limits=1):
        yield


def sha256(path: str | os.PathLike[str]) -> str:
    """The file's SHA-256 as 64 hex digits (read in 1 MiB blocks; ``OSError`` when it cannot be read)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _input_files(spec: dict[str, Any]) -> list[str]:
    """Every file the job reads: the keyframes, the colour image and intrinsics found beside a
    depth image, the files a scan descriptor names, and the landmarks file of the settings."""
    from facecloud.io import find_siblings

    files: list[str] = []
    for key in spec["keyframes"]:
        p = Path(key)
        files.append(str(p))
        suffix = p.suffix.lower()
        if suffix in _DEPTH_SUFFIXES:
            files += [str(s) for s in find_siblings(p) if s is not None]
        elif suffix in _DESCRIPTOR_SUFFIXES:
            files += _descriptor_parts(p)
    marks = spec["config"]["match"]["landmarks"]
    if marks:
        files.append(marks)
    return list(dict.fromkeys(files))


def _descriptor_parts(path: Path) -> list[str]:
    import tomllib

    try:
        text = path.read_text(encoding="utf-8")
        data = tomllib.loads(text) if path.suffix.lower() == ".toml" else json.loads(text)
    except (OSError, ValueError):
        return []  # reading the keyframe reports it
    if not isinstance(data, dict):
        return []
    parts = [
        path.parent / v
        for k, v in data.items()
        if k in ("depth", "color", "intrinsics") and isinstance(v, str)
    ]
    return [str(p) for p in parts if p.is_file()]


def _fingerprint(spec: dict[str, Any], inputs: list[dict[str, str]]) -> dict[str, Any]:
    """What decides a job's output: the inputs' checksums (not their paths), frames, settings."""
    return {
        "sha256": [i["sha256"] for i in inputs],
        "spec": {k: spec[k] for k in ("frames", "at", "seed", "render", "view")},
        "config": spec["config"],
    }


def _previous(folder: Path) -> dict[str, Any] | None:
    try:
        return json.loads((folder / JOB_FILE).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None


def _up_to_date(folder: Path, record: dict[str, Any] | None, fp: dict[str, Any]) -> bool:
    if not isinstance(record, dict) or record.get("status") != "ok":
        return False
    try:
        same = _fingerprint({**record["spec"], "config": record["config"]}, record["inputs"]) == fp
    except (KeyError, TypeError):
        return False
    return same and all((folder / f).is_file() for f in record.get("files", ()))


def _worker_address() -> str | None:
    try:
        from distributed import get_worker

        return get_worker().address
    except (ImportError, ValueError):
        return None


def _announce(topic: str | None, name: str) -> None:
    """Tell the client that the job started (its progress counts running jobs)."""
    if topic is None:
        return
    with contextlib.suppress(ImportError, ValueError):
        from distributed import get_worker

        get_worker().log_event(topic, {"job": name, "event": "start"})


def one_line(exc: BaseException) -> str:
    """The error as one line: facecloud's own messages as they are, others prefixed with their
    type; whitespace runs (newlines) become single spaces; never empty.
    """
    text = str(exc) if isinstance(exc, FaceCloudError) else f"{type(exc).__name__}: {exc}"
    return " ".join(text.split()) or type(exc).__name__


def run_job(spec: dict[str, Any], out: str, topic: str | None = None) -> dict[str, Any]:
    """Run one job into ``out/<name>/`` (on a worker).

    Parameters
    ----------
    spec : dict
        :meth:`facecloud.batch.Job.spec`.
    out : str
        The run's output folder.
    topic : str, optional
        The Dask event topic the start is announced on.

    Returns
    -------
    dict
        A small summary for the report: name, status (``"ok"``, ``"skipped"``,
        ``"failed"``), error, seconds, worker, host, pid, started.

    Raises
    ------
    OSError, MemoryError
        Only these, so that Dask retries the job (see the module docstring); any other
        failure is recorded in the job's folder and returned.
    """
    clock = (time.perf_counter(), time.process_time())
    name = spec["name"]
    out_dir = Path(out)
    final = out_dir / name
    who = {
        "worker": _worker_address(),
        "host": socket.gethostname(),
        "pid": os.getpid(),
        "started": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
    }
    _announce(topic, name)
    summary: dict[str, Any] = {"name": name, "status": None, "error": None, **who}
    with single_threaded():
        try:
            inputs = [{"path": p, "sha256": sha256(p)} for p in _input_files(spec)]
        except OSError as exc:  # a keyframe gone or unreadable since the manifest was checked
            return _fail(spec, out_dir, None, exc, _stop({}, clock), who)
        fp = _fingerprint(spec, inputs)
        seconds = {"check": time.perf_counter() - clock[0]}
        if _up_to_date(final, _previous(final), fp):
            return {**summary, "status": "skipped", "seconds": _stop(seconds, clock)}
        return _attempt(spec, out_dir, inputs, seconds, who, clock)


def _stop(seconds: dict[str, float], clock: tuple[float, float]) -> dict[str, float]:
    """``seconds`` with the job's ``total`` wall time and ``cpu`` time (the worker process's
    CPU seconds meanwhile: with several threads per worker, other jobs' too)."""
    seconds["total"] = time.perf_counter() - clock[0]
    seconds["cpu"] = time.process_time() - clock[1]
    return seconds


def _record(
    spec: dict[str, Any],
    inputs: Any,
    seconds: dict[str, float],
    who: dict[str, Any],
    status: str,
    error: str | None,
    files: list[str],
) -> dict[str, Any]:
    import facecloud

    return {
        "name": spec["name"],
        "status": status,
        "error": error,
        "inputs": inputs,
        "spec": {k: spec[k] for k in ("frames", "at", "seed", "render", "view")},
        "config": spec["config"],
        "keyframes": spec["keyframes"],
        "files": files,
        "seconds": seconds,
        **who,
        "facecloud": facecloud.__version__,
    }


def _attempt(
    spec: dict[str, Any],
    out: Path,
    inputs: list[dict[str, str]],
    seconds: dict[str, float],
    who: dict[str, Any],
    clock: tuple[float, float],
) -> dict[str, Any]:
    """Compute the job into a temporary folder and rename it into place."""
    tmp = _new_tmp(out, spec["name"])
    try:
        try:
            files = _outputs(spec, tmp, seconds)
        except (OSError, MemoryError):
            raise
        except Exception as exc:  # the job's own failure: recorded, not retried
            shutil.rmtree(tmp, ignore_errors=True)
            return _fail(spec, out, inputs, exc, _stop(seconds, clock), who)
        record = _record(spec, inputs, _stop(seconds, clock), who, "ok", None, files)
        write_json(tmp / JOB_FILE, record)
        _install(tmp, out / spec["name"])
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {k: record[k] for k in ("name", "status", "error", "seconds", *who)}


def _outputs(spec: dict[str, Any], tmp: Path, seconds: dict[str, float]) -> list[str]:
    """Frames, animations and viewer into ``tmp``; returns the file names written."""
    cfg = config_from_dict(spec["config"])
    with contextlib.ExitStack() as stack:
        writers = [stack.enter_context(w) for w in _animation_writers(spec, tmp, cfg)]
        renders = _Renders(writers)
        _, names, steps = morph_to_folder(
            spec["keyframes"],
            spec["frames"],
            spec["at"],
            cfg,
            spec["seed"],
            tmp,
            [renders] if writers else [],
        )
        seconds.update(steps)
        start = time.perf_counter()
    if writers:
        # + closing (encoding) them
        seconds["render"] = renders.seconds + time.perf_counter() - start
    # opacity.npz when the frames fade (morph.crossfade, morph.fade_spacings), segments.npz
    # unless morph.all_points
    ramps = [f for f in ("opacity.npz", "segments.npz") if (tmp / f).is_file()]
    files = [*names, "frames.json", "motion.json", *ramps, *spec["render"]]
    if spec["view"]:
        start = time.perf_counter()
        _viewer(spec["name"], tmp, cfg)
        seconds["view"] = time.perf_counter() - start
        files.append(VIEWER)
    return files


class _Renders:
    """A frame sink rendering each frame once into every animation of a job (one settings)."""

    def __init__(self, writers: list[Any]) -> None:
        self.writers = writers
        self.seconds = 0.0

    def append(self, cloud: Any) -> None:
        start = time.perf_counter()
        image = self.writers[0].append(cloud)
        for w in self.writers[1:]:
            w.append_image(image)
        self.seconds += time.perf_counter() - start


def _animation_writers(spec: dict[str, Any], tmp: Path, cfg: Any) -> list[Any]:
    if not spec["render"]:
        return []
    try:
        from facecloud.render import AnimationWriter
    except ImportError as exc:
        raise FaceCloudError(
            "render needs facecloud.render.AnimationWriter, which is not available"
        ) from exc
    return [AnimationWriter(tmp / r, cfg.render) for r in spec["render"]]


def _viewer(name: str, folder: Path, cfg: Any) -> None:
    """``viewer.html`` of the frames in ``folder``, as ``facecloud view DIR/<name>/`` writes it:
    every point of the morph (``segments.npz``), or with ``[morph] all_points`` the frame files."""
    from facecloud.io import read
    from facecloud.io.morph_folder import read_animation
    from facecloud.render import read_sequence, write_viewer

    frames = read_sequence([folder])
    animation = read_animation(folder)
    write_viewer(
        [read(p) for _, p in frames] if animation is None else animation,
        folder / VIEWER,
        [t for t, _ in frames],
        title=f"facecloud: {name}",
        fps=cfg.render.fps,
        azimuth=cfg.render.azimuth,
        elevation=cfg.render.elevation,
        roll=cfg.render.roll,
    )


def _fail(
    spec: dict[str, Any],
    out: Path,
    inputs: Any,
    exc: BaseException,
    seconds: dict[str, float],
    who: dict[str, Any],
) -> dict[str, Any]:
    """Record the failure: the job's folder becomes one holding only its job.json."""
    error = one_line(exc)
    tmp = _new_tmp(out, spec["name"])
    try:
        write_json(tmp / JOB_FILE, _record(spec, inputs, seconds, who, "failed", error, []))
        _install(tmp, out / spec["name"])
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return {"name": spec["name"], "status": "failed", "error": error, "seconds": seconds, **who}


def _new_tmp(out: Path, name: str) -> Path:
    out.mkdir(parents=True, exist_ok=True)
    tmp = out / f"{TMP_PREFIX}{name}-{uuid.uuid4().hex[:12]}"
    tmp.mkdir()
    return tmp


def write_json(path: Path, data: dict[str, Any]) -> None:
    """Write ``data`` to ``path`` as JSON (indent 1, a final newline), atomically: a job's
    ``job.json`` and the run's ``report.json``.
    """
    from facecloud._atomic import atomic_open

    with atomic_open(path, "w") as f:
        f.write(json.dumps(data, indent=1) + "\n")


def _install(tmp: Path, final: Path) -> None:
    """Rename the complete folder ``tmp`` onto ``final``, replacing an older one."""
    old = None
    if final.exists():
        old = final.with_name(f"{OLD_PREFIX}{final.name}-{uuid.uuid4().hex[:12]}")
        os.rename(final, old)
    os.rename(tmp, final)
    _fsync_dir(final.parent)
    if old is not None:
        shutil.rmtree(old, ignore_errors=True)


def _fsync_dir(folder: Path) -> None:
    with contextlib.suppress(OSError):  # not every system can open a folder
        fd = os.open(folder, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)
