"""Reading a morph folder back: what :mod:`facecloud.io.outputs` wrote (``frames.json``'s
camera, ``motion.json``, ``opacity.npz``, ``segments.npz``), as the
:class:`~facecloud.results.Animation` that makes every frame again."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import Camera
from facecloud.errors import InputError
from facecloud.results import Animation
from facecloud.segment import Articulation, Segment

__all__ = ["read_animation", "read_camera", "read_motion", "read_ramps"]


def read_motion(folder: Path) -> dict[str, Any] | None:
    """``motion.json`` of a morph folder (see :func:`facecloud.io.outputs.motion_record`), or None."""
    path = folder / "motion.json"
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        K = int(data["keyframes"])
        stabilize = bool(data["stabilize"])
        segs = {
            int(e["segment"]): (
                np.asarray(e["T_target_source"], float).reshape(4, 4),
                np.asarray(e["T_keyframe0"], float).reshape(4, 4),
            )
            for e in data["segments"]
        }
        landmarks = tuple(str(x) for x in data.get("landmarks", ()))
    except (json.JSONDecodeError, UnicodeDecodeError, KeyError, TypeError, ValueError):
        raise InputError(
            'expected {"keyframes": K, "stabilize": bool, "segments": [{"segment": s, '
            '"T_target_source": 4x4, "T_keyframe0": 4x4}, ...]}',
            path,
        ) from None
    if K < 2 or any(not np.isfinite(T).all() or not np.isfinite(A).all() for T, A in segs.values()):
        raise InputError("keyframes must be >= 2 and the transforms finite", path)
    return {
        "keyframes": K,
        "stabilize": stabilize,
        "segments": segs,
        "opacity": read_ramps(folder),
        "landmarks": landmarks,
    }


def read_ramps(folder: Path) -> dict[int, tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """``opacity.npz`` of a morph folder (see :func:`facecloud.io.outputs.opacity_record`):
    segment -> (o0, d); empty when there is none."""
    path = folder / "opacity.npz"
    if not path.is_file():
        return {}
    try:
        with np.load(path, allow_pickle=False) as z:
            keys = [k[1:-3] for k in z.files if k.startswith("s") and k.endswith("_o0")]
            return {
                int(k): (z[f"s{k}_o0"].astype(np.float64), z[f"s{k}_d"].astype(np.float64))
                for k in keys
            }
    except (OSError, ValueError, KeyError) as exc:
        raise InputError(f"not a morph's opacity ramps ({exc})", path) from None


def read_animation(folder: str | os.PathLike[str]) -> Animation | None:
    """The :class:`~facecloud.results.Animation` a morph folder was written from.

    Parameters
    ----------
    folder : path
        A morph folder: ``segments.npz`` with ``motion.json`` and ``opacity.npz``
        (:func:`facecloud.io.outputs.segment_record`).

    Returns
    -------
    Animation or None
        Every point of every segment the folder holds (positions and file ramps as computed,
        float64; the other arrays within float32); None when the folder has no
        ``segments.npz`` (frames written with ``all_points``, or not a morph's folder).

    Raises
    ------
    InputError
        Naming the file, when ``segments.npz`` or ``motion.json`` is not a morph's.
    """
    from facecloud.results import Animation
    from facecloud.segment import Segment

    folder = Path(folder)
    path = folder / "segments.npz"
    if not path.is_file():
        return None
    motion = read_motion(folder)
    if motion is None:
        raise InputError("a morph folder's segments.npz needs its motion.json", path)
    K = motion["keyframes"]
    segments: list[Segment | None] = [None] * (K - 1)
    T0 = [np.eye(4)] * (K - 1)
    try:
        with np.load(path, allow_pickle=False) as z:
            for s in sorted({int(k[1:].split("_", 1)[0]) for k in z.files}):
                if not 0 <= s < K - 1 or s not in motion["segments"]:
                    raise ValueError(f"segment {s} is not one of motion.json's")
                T, T0[s] = motion["segments"][s]

                def get(name, s=s, z=z):
                    key = f"s{s}_{name}"
                    return z[key].astype(np.float64) if key in z.files else None

                ramp = motion["opacity"].get(s)
                D, torso = get("D"), get("torso")
                segments[s] = Segment(
                    xyz0=get("xyz0"),
                    d_xyz=get("d_xyz"),
                    normals0=get("normals0"),
                    d_normals=get("d_normals"),
                    colors0=get("colors0"),
                    d_colors=get("d_colors"),
                    T_target_source=T,
                    n_source=int(z[f"s{s}_n_source"]),
                    weight=get("weight"),
                    opacity0=None if ramp is None else ramp[0],
                    d_opacity=None if ramp is None else ramp[1],
                    radius=get("radius"),
                    d_radius=get("d_radius"),
                    shown0=get("shown0"),
                    d_shown=get("d_shown"),
                    articulation=None if D is None else Articulation(D.reshape(4, 4), torso),
                )
                _check_segment(segments[s])
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as exc:
        raise InputError(f"not a morph's segments ({exc})", path) from None
    return Animation(
        tuple(segments),
        tuple(T0),
        stabilize=motion["stabilize"],
        camera=read_camera(folder),
        landmarks=motion["landmarks"],
    )


def read_camera(folder: Path) -> Camera | None:
    """The frames' sensor camera ``frames.json`` records (``"camera"``), or None."""
    from facecloud.io.outputs import INDEX, camera_from_record

    path = folder / INDEX
    try:
        record = json.loads(path.read_text(encoding="utf-8")).get("camera")
        return None if record is None else camera_from_record(record)
    except (OSError, ValueError, KeyError, TypeError, AttributeError, InputError) as exc:
        raise InputError(f"not a morph's frame index: its camera ({exc})", path) from None


def _check_segment(seg: Any) -> None:
    """Every array of a segment read back has one row per point (ValueError otherwise)."""
    m = len(seg.xyz0)
    for name in ("d_xyz", "normals0", "d_normals", "colors0", "d_colors"):
        v = getattr(seg, name)
        if v is not None and v.shape != (m, 3):
            raise ValueError(f"{name} has shape {v.shape}, expected ({m}, 3)")
    for name in ("weight", "opacity0", "d_opacity", "radius", "d_radius", "shown0", "d_shown"):
        v = getattr(seg, name)
        if v is not None and v.shape != (m,):
            raise ValueError(f"{name} has shape {v.shape}, expected ({m},)")
    if seg.xyz0.shape != (m, 3) or not np.isfinite(seg.xyz0).all():
        raise ValueError("xyz0 is not (m, 3) finite")
    if seg.articulation is not None and seg.articulation.torso.shape != (m,):
        raise ValueError(f"torso has shape {seg.articulation.torso.shape}, expected ({m},)")
