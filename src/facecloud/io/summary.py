"""``describe``: the facts about a cloud that ``facecloud info`` prints."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from facecloud.cloud import PointCloud, median_spacing

__all__ = ["describe"]


def describe(cloud: PointCloud, path: str | Path | None = None) -> dict[str, Any]:
    """A JSON-ready summary of ``cloud`` (what ``facecloud info`` prints).

    Parameters
    ----------
    cloud : PointCloud
    path : path, optional
        Recorded as ``file``.

    Returns
    -------
    dict
        ``file`` (when ``path`` is given), ``points``, ``bounds`` (``min``/``max`` per axis,
        the cloud's unit; None when empty), ``extent`` (max - min), ``median_spacing``
        (:func:`~facecloud.cloud.median_spacing`, None below 2 points), ``normals`` and
        ``colors`` (bool), ``attributes`` (name -> dtype and per-point shape), ``camera``
        (fx, fy, cx, cy, width, height and the sensor position in the cloud frame, or None).

    Raises
    ------
    InputError
        Two or more points that all coincide (no spacing).
    """
    out: dict[str, Any] = {}
    if path is not None:
        out["file"] = str(path)
    n = len(cloud)
    out["points"] = n
    if n:
        lo, hi = cloud.xyz.min(axis=0), cloud.xyz.max(axis=0)
        out["bounds"] = {"min": lo.tolist(), "max": hi.tolist()}
        out["extent"] = (hi - lo).tolist()
    else:
        out["bounds"] = None
        out["extent"] = None
    out["median_spacing"] = median_spacing(cloud.xyz) if n >= 2 else None
    out["normals"] = cloud.normals is not None
    out["colors"] = cloud.colors is not None
    out["attributes"] = {
        name: {"dtype": str(v.dtype), "shape": list(v.shape[1:])}
        for name, v in cloud.attributes.items()
    }
    cam = cloud.camera
    out["camera"] = (
        None
        if cam is None
        else {
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "width": cam.width,
            "height": cam.height,
            "position": np.round(cam.position, 9).tolist(),
        }
    )
    return out
