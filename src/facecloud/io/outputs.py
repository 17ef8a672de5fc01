"""The pipeline's outputs: a match (``.npz``) and morph frames (PLY + ``frames.json``), written atomically.

A morph folder holds ``frame_0000.ply`` ... (binary PLY), ``frames.json`` =
``{"frames": [{"t": <float>, "path": "<file name>"}, ...]}`` (plus ``"camera"``,
:func:`camera_record`, when the first frame carries the sensor camera, as a
morph's frames do: keyframe 0's, in the frames' frame, also in each PLY's
``comment facecloud camera``) and, when the
writer was given the animation, ``motion.json`` (each segment's rigid motion,
what :func:`facecloud.render.write_viewer` needs to interpolate any ``t``) and,
when the frames fade, ``opacity.npz`` (each segment's opacity ramps).

Frame files of an animation stand alone (:meth:`~facecloud.results.Animation.frame_file`:
the points each frame shows, partly shown ones with ``alpha`` and ``opacity``); the
full point set the viewer and ``render`` replay is then ``segments.npz``
(:func:`segment_record`). With ``all_points`` the frame files hold every point
with its opacity (the same points in the same order through a segment) and there
is no ``segments.npz``.

:class:`FrameWriter` streams: each frame is written as it is made (memory
independent of the frame count) into a fresh temporary folder beside the
output folder, which replaces the output folder only when every file is
written. An interrupted or failed run leaves the previous folder (or none),
never a mixture of two runs.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import socket
import tempfile
from collections import deque
from collections.abc import Callable, Iterable
from concurrent.futures import Future, ThreadPoolExecutor
from os import PathLike
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud._atomic import atomic_open
from facecloud.cloud import Camera, PointCloud
from facecloud.errors import OutputError
from facecloud.io._common import dangling
from facecloud.io.formats import write

if TYPE_CHECKING:
    from facecloud.results import Animation, MatchResult

__all__ = [
    "FrameWriter",
    "camera_from_record",
    "camera_record",
    "check_frame_folder",
    "check_writable_parent",
    "motion_record",
    "remove_stale_parts",
    "segment_record",
    "write_frames",
    "write_match",
    "write_morph",
]

INDEX = "frames.json"
MOTION = "motion.json"
OPACITY = "opacity.npz"
SEGMENTS = "segments.npz"
OWNER = ".facecloud-owner"
"""Inside a :class:`FrameWriter`'s temporary folder: ``{"pid", "host"}`` of the writing process
(removed before the folder is published), how :func:`remove_stale_parts` knows a leftover."""
_MORPH_FILE = re.compile(r"frame_\d{4,}\.ply|frames\.json|motion\.json|opacity\.npz|segments\.npz")


def write_match(path: str | PathLike[str], result: MatchResult) -> None:
    """Write a match as ``.npz``, atomically.

    Parameters
    ----------
    path : path
    result : MatchResult
        Stored as ``kept`` (n_source,) bool, ``target_xyz`` (n_kept, 3) float64 (target
        frame), ``weight`` (n_kept,) float64 and ``T_target_source`` (4, 4) float64.
    """
    with atomic_open(path, "wb") as f:
        np.savez(
            f,
            kept=result.kept,
            target_xyz=result.target_xyz,
            weight=result.weight,
            T_target_source=result.T_target_source,
        )


def check_frame_folder(
    out_dir: str | PathLike[str], overwrite: bool = False, also: Iterable[str] = ()
) -> Path:
    """Refuse an output folder a morph cannot be written to, before any work.

    Parameters
    ----------
    out_dir : path
        Must not be a file; its nearest existing ancestor must be a writable folder (missing
        folders are created when the frames are written).
    overwrite : bool
        An existing folder must be empty, or, with ``overwrite``, hold only a morph's own
        files (``frame_NNNN.ply``, ``frames.json``, ``motion.json``, ``opacity.npz``,
        ``segments.npz``) and the names ``also``; a folder with anything else in it is never
        replaced.
    also : iterable of str
        File names the run itself writes into the folder (renders).

    Returns
    -------
    Path
        ``out_dir``.

    Raises
    ------
    OutputError
        Naming the folder.
    """
    also = set(also)
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise OutputError("is a file, not a folder (the morph writes a folder of frames)", out)
    check_writable_parent(out)
    if out.is_dir():
        entries = sorted(p.name for p in out.iterdir())
        if entries and not overwrite:
            raise OutputError(
                f"folder is not empty ({len(entries)} entries, e.g. {entries[0]}); "
                "--overwrite (overwrite=True) replaces an earlier morph's folder",
                out,
            )
        foreign = [n for n in entries if not _MORPH_FILE.fullmatch(n) and n not in also]
        if foreign:
            raise OutputError(
                f"folder holds files that are not a morph's output (e.g. {foreign[0]}); "
                "not replacing it: choose another --out",
                out,
            )
    return out


def check_writable_parent(path: Path) -> None:
    """Refuse an output path whose folders cannot be created or written.

    Parameters
    ----------
    path : path
        The nearest existing ancestor must be a folder this process may create files in
        (probed with a real file); neither ``path`` nor a missing folder on the way may be a
        symbolic link that leads nowhere (a loop, or a missing target).

    Raises
    ------
    OutputError
        Naming ``path``.
    """
    path = Path(path)
    if path.is_symlink() and not path.exists():
        raise OutputError(f"is {dangling(path)}; remove it or choose another path", path)
    parent = path.absolute().parent
    while not parent.exists():
        if parent.is_symlink():
            raise OutputError(f"{parent} is {dangling(parent)}: cannot create folders in it", path)
        parent = parent.parent
    if not parent.is_dir():
        raise OutputError(f"{parent} is a file, not a folder", path)
    try:  # a real probe: permissions, read-only mounts, immutable folders, root alike
        fd, probe = tempfile.mkstemp(prefix=".facecloud-probe.", dir=parent)
    except OSError as exc:
        raise OutputError(f"cannot write in {parent} ({exc.strerror or exc})", path) from None
    os.close(fd)
    os.unlink(probe)


class FrameWriter:
    """Write morph frames one by one into ``out_dir``; the folder appears complete or not at all.

    Use as a context manager::

        with FrameWriter("frames/", motion=animation) as frames:
            for t in times:
                frames.write(animation.frame(t), t)

    Parameters
    ----------
    out_dir : path
        The morph folder. Frames go to ``frame_0000.ply``, ``frame_0001.ply``, ... (binary
        PLY, the bytes :func:`facecloud.io.write` gives) in a temporary folder
        ``.<name>.XXXX.part`` beside it.
    overwrite : bool
        As for :func:`check_frame_folder` (checked on entry; an existing non-empty folder is
        refused without it).
    motion : Animation, optional
        Each frame written (``motion.frame(t)``) goes to its file as
        :meth:`~facecloud.results.Animation.frame_file` makes it (the points it shows);
        ``motion.json``, ``opacity.npz`` (when frames fade) and ``segments.npz`` (the full
        point set) are written at the end.
    workers : int
        Frames written at once on threads (at most ``2 * workers`` frames in memory).
    in_place : bool
        Write straight into ``out_dir``, an existing folder the caller owns and will publish
        itself (e.g. a batch job's temporary folder); nothing is swapped.
    all_points : bool
        With ``motion``: the frame files as given (every point, with its opacity) and no
        ``segments.npz``.
    also : iterable of str
        Names of other files the caller writes into :attr:`folder` (renders), allowed in an
        existing ``out_dir`` with ``overwrite``.

    Attributes
    ----------
    names : list of str
        Frame file names written.
    points : list of int
        Their point counts.
    times : list of float
    camera : Camera or None
        The first frame's (what ``frames.json`` records).

    Raises
    ------
    OutputError
        On entry, for an ``out_dir`` that :func:`check_frame_folder` refuses (or, with
        ``in_place``, that is not a folder).

    Notes
    -----
    When the block ends cleanly ``frames.json`` (and the ``motion`` files) are written and
    the temporary folder replaces ``out_dir``; when it raises (the command line turns SIGINT
    and SIGTERM into an exception too), the temporary folder is removed and ``out_dir`` is
    left as it was. A process killed outright leaves its temporary folder: the next writer of
    ``out_dir`` removes it on entry (:func:`remove_stale_parts`).
    """

    def __init__(
        self,
        out_dir: str | PathLike[str],
        *,
        overwrite: bool = False,
        motion: Animation | None = None,
        workers: int = 4,
        in_place: bool = False,
        all_points: bool = False,
        also: Iterable[str] = (),
    ) -> None:
        self.out = Path(out_dir)
        self.all_points = all_points
        self.also = tuple(also)
        self.in_place = in_place
        self.overwrite = overwrite
        self.motion = motion
        self.workers = max(1, int(workers))
        self.names: list[str] = []
        self.points: list[int] = []
        self.times: list[float] = []
        self.camera: Camera | None = None
        self._tmp: Path | None = None
        self._pool: ThreadPoolExecutor | None = None
        self._jobs: deque[Future[None]] = deque()

    def __enter__(self) -> FrameWriter:
        if self.in_place:
            if not self.out.is_dir():
                raise OutputError("is not a folder to write frames into", self.out)
            self._tmp = self.out
            self._pool = ThreadPoolExecutor(max_workers=self.workers)
            return self
        check_frame_folder(self.out, self.overwrite, self.also)
        self.out.absolute().parent.mkdir(parents=True, exist_ok=True)
        remove_stale_parts(self.out)
        self._tmp = Path(
            tempfile.mkdtemp(prefix=f".{self.out.name}.", suffix=".part", dir=self.out.parent)
        )
        os.chmod(self._tmp, 0o777 & ~_umask())  # mkdtemp makes 0700; give the usual folder mode
        (self._tmp / OWNER).write_text(
            json.dumps({"pid": os.getpid(), "host": socket.gethostname()}), encoding="utf-8"
        )
        # a few files at once: each write ends in an fsync that waits for the disk, and
        # numpy's copies and the system calls release the GIL (30 frames of 37k points:
        # 0.11-0.13 s instead of 0.27-0.29 s one after the other, loaded machine)
        self._pool = ThreadPoolExecutor(max_workers=self.workers)
        return self

    @property
    def folder(self) -> Path:
        """Path: where the files are being written inside the block (the temporary folder, which
        becomes ``out_dir``): a file written here is published with the frames. RuntimeError
        outside the block.
        """
        if self._tmp is None:
            raise RuntimeError("FrameWriter.folder outside its with-block")
        return self._tmp

    def write(self, cloud: PointCloud, t: float) -> str:
        """Queue ``cloud`` as the next frame, at time ``t``.

        Parameters
        ----------
        cloud : PointCloud
            The frame (with ``motion``, every point: its file holds what
            :meth:`~facecloud.results.Animation.frame_file` keeps, unless ``all_points``).
        t : float
            Its time, recorded in ``frames.json``.

        Returns
        -------
        str
            Its file name, ``frame_NNNN.ply``.

        Raises
        ------
        RuntimeError
            Outside the with-block.
        """
        if self._tmp is None or self._pool is None:
            raise RuntimeError("FrameWriter.write outside its with-block")
        name = f"frame_{len(self.names):04d}.ply"
        while len(self._jobs) >= 2 * self.workers:  # bounded: wait for the oldest write
            self._jobs.popleft().result()
        if self.motion is not None and not self.all_points:
            cloud = self.motion.frame_file(float(t), cloud)
        self._jobs.append(self._pool.submit(write, cloud, self._tmp / name))
        if not self.names:
            self.camera = cloud.camera
        self.names.append(name)
        self.points.append(len(cloud))
        self.times.append(float(t))
        return name

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        try:
            if exc_type is None:
                self._finish()
        except BaseException:
            self._abort()
            raise
        if exc_type is not None:
            self._abort()

    def _finish(self) -> None:
        assert self._tmp is not None and self._pool is not None
        while self._jobs:
            self._jobs.popleft().result()
        self._pool.shutdown()
        index: dict[str, object] = {
            "frames": [{"t": t, "path": n} for t, n in zip(self.times, self.names, strict=True)]
        }
        if self.camera is not None:
            index["camera"] = camera_record(self.camera)
        with atomic_open(self._tmp / INDEX, "w") as f:
            json.dump(index, f, indent=1)
        if self.motion is not None:
            with atomic_open(self._tmp / MOTION, "w") as f:
                json.dump(motion_record(self.motion), f, indent=1)
            ramps = opacity_record(self.motion)
            if ramps:
                with atomic_open(self._tmp / OPACITY, "wb") as f:
                    np.savez(f, **ramps)
            if not self.all_points:
                with atomic_open(self._tmp / SEGMENTS, "wb") as f:
                    np.savez(f, **segment_record(self.motion))
        if not self.in_place:
            (self._tmp / OWNER).unlink()
            _swap_in(self._tmp, self.out)
        self._tmp = None

    def _abort(self) -> None:
        for job in self._jobs:
            job.cancel()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
        self._jobs.clear()
        if self._tmp is not None and not self.in_place:
            shutil.rmtree(self._tmp, ignore_errors=True)
        self._tmp = None


def camera_record(camera: Camera) -> dict:
    """``frames.json``'s ``"camera"``: a JSON-ready dict.

    Parameters
    ----------
    camera : Camera

    Returns
    -------
    dict
        ``fx``, ``fy``, ``cx``, ``cy`` (pixels), ``width``, ``height``, ``T_cloud_camera``
        (4x4 nested list: camera -> the frames' frame, OpenCV axes, mm).
    """
    return {
        "fx": float(camera.fx),
        "fy": float(camera.fy),
        "cx": float(camera.cx),
        "cy": float(camera.cy),
        "width": int(camera.width),
        "height": int(camera.height),
        "T_cloud_camera": np.asarray(camera.T_cloud_camera, float).tolist(),
    }


def camera_from_record(record: dict) -> Camera:
    """The camera of a :func:`camera_record`.

    Parameters
    ----------
    record : dict

    Returns
    -------
    Camera

    Raises
    ------
    KeyError, TypeError, ValueError
        A record that is not one; :class:`~facecloud.errors.InputError` for a camera that
        cannot be (size or focal length not > 0, a pose that is not 4x4).
    """
    return Camera(
        fx=float(record["fx"]),
        fy=float(record["fy"]),
        cx=float(record["cx"]),
        cy=float(record["cy"]),
        width=int(record["width"]),
        height=int(record["height"]),
        T_cloud_camera=np.asarray(record["T_cloud_camera"], dtype=np.float64),
    )


def motion_record(animation: Animation) -> dict:
    """What ``motion.json`` holds: the rigid motion of each computed segment's frames.

    Parameters
    ----------
    animation : Animation

    Returns
    -------
    dict
        ``{"keyframes": K, "stabilize": bool, "segments": [{"segment": s,
        "T_target_source": 4x4, "T_keyframe0": 4x4}, ...]}`` for every computed segment
        ``s`` (keyframes ``s``, ``s + 1``), and ``"landmarks"``: where each keyframe's
        came from (:attr:`Animation.landmarks <facecloud.results.Animation>`; left out when
        not known). A frame at time ``t`` of segment ``s``
        (``u = t - s``) is ``T_keyframe0 @ (xyz0 + u d_xyz)`` with ``stabilize``, else
        ``T(u) (xyz0 + u d_xyz)``, ``T(u)`` the screw motion from the identity to
        ``T_target_source`` (:func:`facecloud.registration.interpolate_rigid`).
    """
    segments = []
    for s, seg in enumerate(animation.segments):
        if seg is None:
            continue
        segments.append(
            {
                "segment": s,
                "T_target_source": np.asarray(seg.T_target_source, float).tolist(),
                "T_keyframe0": np.asarray(animation.T_keyframe0[s], float).tolist(),
            }
        )
    record = {
        "keyframes": animation.n_keyframes,
        "stabilize": bool(animation.stabilize),
        "segments": segments,
    }
    if animation.landmarks:
        record["landmarks"] = list(animation.landmarks)
    return record


def opacity_record(animation: Animation) -> dict[str, NDArray[np.float32]]:
    """What ``opacity.npz`` holds: each fading segment's opacity ramps.

    Parameters
    ----------
    animation : Animation

    Returns
    -------
    dict of str -> (m,) float32
        For each segment ``s`` whose frames carry an opacity, ``s{s}_o0`` and ``s{s}_d``: the
        opacity at ``u = t - s`` is ``clip(o0 + u d, 0, 1)`` (the segment's points in the
        frames' order); empty when no frame fades.
    """
    out = {}
    for s, seg in enumerate(animation.segments):
        if seg is not None and seg.opacity0 is not None:
            out[f"s{s}_o0"] = np.asarray(seg.opacity0, np.float32)
            out[f"s{s}_d"] = np.asarray(seg.d_opacity, np.float32)
    return out


def segment_record(animation: Animation) -> dict[str, NDArray]:
    """What ``segments.npz`` holds: each computed segment's full point set.

    Parameters
    ----------
    animation : Animation

    Returns
    -------
    dict of str -> array
        Per segment ``s``, the :class:`~facecloud.segment.Segment`'s arrays as
        ``s{s}_<field>``: ``xyz0``, ``d_xyz`` (m, 3) float64 and, when present, the file
        ramps ``shown0``, ``d_shown`` (m,) float64; ``normals0``, ``d_normals`` and, when
        present, ``colors0``, ``d_colors`` (m, 3) float32, ``weight`` and, when present,
        ``radius``, ``d_radius`` (m,) float32; ``n_source`` () int64; with an articulation
        (:class:`~facecloud.segment.Articulation`) ``D`` (4, 4) and ``torso`` (m,)
        float64. With ``motion.json`` and
        ``opacity.npz`` it gives back every frame
        (:func:`facecloud.io.morph_folder.read_animation`).
    """
    out: dict[str, NDArray] = {}
    exact = ("xyz0", "d_xyz", "shown0", "d_shown")
    rest = ("normals0", "d_normals", "colors0", "d_colors", "weight", "radius", "d_radius")
    for s, seg in enumerate(animation.segments):
        if seg is None:
            continue
        for name in (*exact, *rest):
            value = getattr(seg, name)
            if value is not None:
                dtype = np.float64 if name in exact else np.float32
                out[f"s{s}_{name}"] = np.asarray(value, dtype)
        out[f"s{s}_n_source"] = np.asarray(seg.n_source, np.int64)
        if seg.articulation is not None:
            out[f"s{s}_D"] = np.asarray(seg.articulation.D, np.float64)
            out[f"s{s}_torso"] = np.asarray(seg.articulation.torso, np.float64)
    return out


def remove_stale_parts(out_dir: str | PathLike[str]) -> list[Path]:
    """Remove the temporary folders an earlier :class:`FrameWriter` of ``out_dir`` left when its
    process was killed (SIGKILL, a power cut).

    Parameters
    ----------
    out_dir : path

    Returns
    -------
    list of Path
        The folders removed: only ``.<name>.XXXX.part`` beside ``out_dir`` that belong to
        this user and hold the writer's owner record (``.facecloud-owner``) naming this host
        and a process that no longer runs. A folder of a run still going (this process's
        too), of another host or of anything else is kept.
    """
    out = Path(out_dir)
    parent = out.absolute().parent
    pattern = re.compile(re.escape(f".{out.name}.") + r"[A-Za-z0-9_]+\.part")
    removed = []
    try:
        entries = list(parent.iterdir())
    except OSError:
        return removed
    for entry in entries:
        if pattern.fullmatch(entry.name) and _is_stale(entry):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry)
    return removed


def _is_stale(folder: Path) -> bool:
    """``folder`` is a :class:`FrameWriter` temporary folder of this user whose process is gone."""
    try:
        if folder.is_symlink() or not folder.is_dir() or folder.stat().st_uid != os.getuid():
            return False
        owner = json.loads((folder / OWNER).read_text(encoding="utf-8"))
        pid, host = int(owner["pid"]), str(owner["host"])
    except (OSError, ValueError, KeyError, TypeError):
        return False
    if host != socket.gethostname() or pid <= 0 or pid == os.getpid():
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    except OSError:  # alive, another user's
        return False
    return False


def _swap_in(tmp: Path, out: Path) -> None:
    """Move the finished folder ``tmp`` onto ``out`` (replacing an old morph folder there)."""
    if not out.exists():
        os.replace(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".old", dir=out.parent))
    os.rmdir(old)
    os.replace(out, old)
    try:
        os.replace(tmp, out)
    except BaseException:
        os.replace(old, out)
        raise
    shutil.rmtree(old, ignore_errors=True)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_frames(
    frames: Iterable[PointCloud],
    times: ArrayLike,
    out_dir: str | PathLike[str],
    *,
    overwrite: bool = True,
    motion: Animation | None = None,
    all_points: bool = False,
) -> list[str]:
    """Write given frames as binary PLY ``frame_0000.ply`` ... and ``frames.json`` (a
    :class:`FrameWriter`).

    Parameters
    ----------
    frames : iterable of PointCloud
        Any iterable (a generator streams).
    times : (n,) array_like of float
        One per frame.
    out_dir : path
    overwrite : bool
        Replace an earlier morph's folder (:func:`check_frame_folder`); default True here,
        for library use.
    motion, all_points
        As for :class:`FrameWriter`.

    Returns
    -------
    list of str
        The file names.

    Raises
    ------
    OutputError
        ``out_dir`` cannot hold a morph; ValueError when ``frames`` and ``times`` differ in
        length.
    """
    ts = np.atleast_1d(np.asarray(times, dtype=np.float64))
    with FrameWriter(out_dir, overwrite=overwrite, motion=motion, all_points=all_points) as writer:
        for cloud, t in zip(frames, ts, strict=True):
            writer.write(cloud, float(t))
    return writer.names


def write_morph(
    animation: Animation,
    times: ArrayLike,
    out_dir: str | PathLike[str],
    *,
    overwrite: bool = False,
    in_place: bool = False,
    all_points: bool = False,
    also: Iterable[str] = (),
    sinks: Callable[[Path], Iterable[Any]] | None = None,
) -> FrameWriter:
    """Make the frames of ``animation`` at ``times`` and write each as it is made: what
    ``facecloud morph``, a batch job and the demo write (a :class:`FrameWriter` with ``motion``).

    Parameters
    ----------
    animation : Animation
        The morph (:func:`facecloud.pipeline.animate`); frame ``i`` is
        ``animation.frame(times[i])``, its file :meth:`~facecloud.results.Animation.frame_file`
        (``all_points``: the frame as made).
    times : (n,) float
        Frame times in ``[0, K - 1]``, in the order the files are numbered.
    out_dir : path
        The morph folder (see the module docstring for its files).
    overwrite, in_place, all_points, also
        As for :class:`FrameWriter`.
    sinks : callable, optional
        Called once with :attr:`FrameWriter.folder` before the first frame; returns the
        objects each frame is also given to, in time order, by ``sink.append(cloud)``
        (every point, as :meth:`~facecloud.results.Animation.frame` makes it). Sinks
        that are context managers (:class:`facecloud.render.AnimationWriter`) are entered
        there and exited before the folder is published, so a file one writes into the
        folder arrives with the frames. An error raised by ``sinks`` or a sink leaves
        ``out_dir`` as it was.

    Returns
    -------
    FrameWriter
        The closed writer: ``names``, ``points`` (point count of each file), ``times`` and
        ``camera`` of the frames written.

    Raises
    ------
    OutputError
        ``out_dir`` cannot hold a morph (:func:`check_frame_folder`).
    """
    ts = np.atleast_1d(np.asarray(times, dtype=np.float64))
    writer = FrameWriter(
        out_dir,
        overwrite=overwrite,
        motion=animation,
        in_place=in_place,
        all_points=all_points,
        also=also,
    )
    with writer, contextlib.ExitStack() as stack:
        outs = [] if sinks is None else list(sinks(writer.folder))
        for sink in outs:
            if isinstance(sink, contextlib.AbstractContextManager):
                stack.enter_context(sink)
        for t in ts:
            cloud = animation.frame(float(t))
            writer.write(cloud, float(t))
            for sink in outs:
                sink.append(cloud)
    return writer
