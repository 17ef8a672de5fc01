"""The pipeline's outputs: a match (``.npz``) and morph frames (PLY + ``frames.json``), written atomically."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from os import PathLike
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from facecloud._atomic import atomic_open
from facecloud.cloud import PointCloud
from facecloud.io.formats import write

if TYPE_CHECKING:
    from facecloud.pipeline import MatchResult

__all__ = ["write_frames", "write_match"]


def write_match(path: str | PathLike[str], result: MatchResult) -> None:
    """Write a :class:`MatchResult` as ``.npz`` (kept, target_xyz, weight, T_target_source), atomically."""
    with atomic_open(path, "wb") as f:
        np.savez(
            f,
            kept=result.kept,
            target_xyz=result.target_xyz,
            weight=result.weight,
            T_target_source=result.T_target_source,
        )


def write_frames(
    frames: list[PointCloud], times: ArrayLike, out_dir: str | PathLike[str]
) -> list[str]:
    """Binary PLY frames ``frame_0000.ply`` ... and ``frames.json`` in ``out_dir``, all atomic.

    ``frames.json`` is ``{"frames": [{"t": <float>, "path": "<file name>"}, ...]}``.
    Returns the file names.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = [f"frame_{i:04d}.ply" for i in range(len(frames))]
    # a few files at once: each write ends in an fsync that waits for the disk, and
    # numpy's copies and the system calls release the GIL (30 frames of 37k points:
    # 0.11-0.13 s instead of 0.27-0.29 s one after the other, loaded machine)
    with ThreadPoolExecutor(max_workers=4) as pool:
        jobs = [
            pool.submit(write, cloud, out / name) for cloud, name in zip(frames, names, strict=True)
        ]
        try:
            for job in jobs:
                job.result()
        except BaseException:
            for job in jobs:
                job.cancel()
            raise
    index = {
        "frames": [
            {"t": float(t), "path": n} for t, n in zip(np.atleast_1d(times), names, strict=True)
        ]
    }
    with atomic_open(out / "frames.json", "w") as f:
        json.dump(index, f, indent=1)
    return names
