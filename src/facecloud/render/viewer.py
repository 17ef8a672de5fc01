"""A standalone HTML viewer: one offline file (no server, no CDN) that plays the frames in WebGL.

The page (template ``viewer.html``, shipped with the package) is a small
WebGL 1 point viewer written for facecloud: time slider and play button,
orbit (drag) and zoom (wheel), point size, shading on/off. Frame data is
embedded as base64:

* positions as uint16 per axis, relative to the bounding box of all frames
  (error <= extent / 65535: ~3 micrometres on a 200 mm face);
* colours as uint8, normals as int8, sprite radii (the surfel radii of the
  renderer) as uint8 relative to the largest;
* identical arrays (a colour or normal field that does not change) are stored once.

When every frame has the same number of points (a morph sequence: point i is
the same skin point in every frame), the viewer interpolates between frames
for smooth playback.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from facecloud._atomic import atomic_open
from facecloud.cloud import PointCloud
from facecloud.errors import InputError

if TYPE_CHECKING:
    from facecloud.config import RenderConfig

__all__ = ["view_files", "viewer_html", "write_viewer"]


class _Blobs:
    """Base64 blobs, deduplicated by content."""

    def __init__(self) -> None:
        self.items: list[str] = []
        self._index: dict[bytes, int] = {}

    def add(self, arr: NDArray) -> int:
        raw = np.ascontiguousarray(arr).tobytes()
        key = hashlib.sha1(raw).digest()
        if key not in self._index:
            self._index[key] = len(self.items)
            self.items.append(base64.b64encode(raw).decode("ascii"))
        return self._index[key]


def _normals(cloud: PointCloud) -> NDArray[np.float64]:
    if cloud.normals is not None:
        return cloud.normals
    if len(cloud) < 3:
        return np.tile([0.0, 0.0, -1.0], (len(cloud), 1))
    from facecloud.normals import fit_planes

    return fit_planes(cloud.xyz, k=10)[0]  # the viewer shades two-sided: sign does not matter


def viewer_html(
    frames: Sequence[PointCloud],
    times: Sequence[float] | None = None,
    *,
    title: str = "facecloud viewer",
    fps: float = 15.0,
    background: Sequence[float] = (0.125, 0.133, 0.145),
    azimuth: float = 0.0,
    elevation: float = 0.0,
    roll: float = 0.0,
) -> str:
    """The viewer page as a string (see :func:`write_viewer`).

    Raises :class:`~facecloud.errors.InputError` when there are no frames, a
    frame is empty, not a PointCloud or not finite, or ``times`` does not
    match the frames.
    """
    frames = list(frames)
    times = _check_frames(frames, times)
    lo = np.min([c.xyz.min(axis=0) for c in frames], axis=0)
    hi = np.max([c.xyz.max(axis=0) for c in frames], axis=0)
    size = np.maximum(hi - lo, 1e-12)
    blobs = _Blobs()
    entries, r_max = _encode_frames(frames, times, lo, size, blobs)
    data = {
        "frames": entries,
        "blobs": blobs.items,
        "bbox_min": lo.tolist(),
        "bbox_size": size.tolist(),
        "interpolate": len({len(c) for c in frames}) == 1 and len(frames) > 1,
        "radius_max": r_max,
        "fps": float(fps),
        "background": [float(v) for v in background],
        "view": _initial_view(frames, lo, hi, azimuth, elevation, roll),
    }
    text = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    template = (
        resources.files("facecloud.render").joinpath("viewer.html").read_text(encoding="utf-8")
    )
    safe_title = title.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    return template.replace("__FACECLOUD_TITLE__", safe_title).replace("__FACECLOUD_DATA__", text)


def _check_frames(frames: list[PointCloud], times: Sequence[float] | None) -> Sequence[float]:
    """The frames' times (default evenly spaced in [0, 1]) after checking the frames."""
    if not frames:
        raise InputError("viewer: no frames given")
    for i, c in enumerate(frames):
        if not isinstance(c, PointCloud) or len(c) == 0:
            raise InputError(f"viewer: frame {i} is empty or not a PointCloud")
        if not np.isfinite(c.xyz).all():
            raise InputError(
                f"viewer: frame {i} has nan/inf coordinates; expected finite positions"
            )
    if times is None:
        times = [i / (len(frames) - 1) if len(frames) > 1 else 0.0 for i in range(len(frames))]
    if len(times) != len(frames):
        raise InputError(f"viewer: {len(times)} times for {len(frames)} frames")
    return times


def _encode_frames(
    frames: list[PointCloud],
    times: Sequence[float],
    lo: NDArray[np.float64],
    size: NDArray[np.float64],
    blobs: _Blobs,
) -> tuple[list[dict], float]:
    """The page's frame entries (t, n and the blob indices of pos, col, nrm, rad) and the
    largest sprite radius (cloud unit).

    lo, size : (3,) bounding box of all frames (corner, extent), cloud unit.
    """
    from facecloud.render.image import SKIN, surfel_radii

    skin = None
    entries: list[dict] = []
    radii: list[NDArray[np.float64]] = []
    for t, cloud in zip(times, frames, strict=True):
        q = np.rint((cloud.xyz - lo) / size * 65535.0).astype("<u2")
        if cloud.colors is not None:
            col = np.rint(cloud.colors * 255.0).astype(np.uint8)
        else:
            skin = (
                skin
                if skin is not None and len(skin) == len(cloud)
                else np.tile(np.rint(np.asarray(SKIN) * 255).astype(np.uint8), (len(cloud), 1))
            )
            col = skin
        nrm = np.clip(np.rint(_normals(cloud) * 127.0), -127, 127).astype(np.int8)
        radii.append(
            surfel_radii(cloud.xyz) if len(cloud) > 1 else np.full(1, 0.01 * float(size.max()))
        )
        entries.append(
            {
                "t": float(t),
                "n": len(cloud),
                "pos": blobs.add(q),
                "col": blobs.add(col),
                "nrm": blobs.add(nrm),
            }
        )
    # sprite radius per point (the surfel radius, so sparse regions get bigger sprites), uint8
    # relative to the largest
    r_max = max(float(r.max()) for r in radii) or 1.0
    for entry, r in zip(entries, radii, strict=True):
        entry["rad"] = blobs.add(np.clip(np.rint(r / r_max * 255.0), 1, 255).astype(np.uint8))
    return entries, r_max


def _initial_view(
    frames: list[PointCloud],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    azimuth: float,
    elevation: float,
    roll: float,
) -> dict[str, Any]:
    """The page's first view: in front of the face, the same choice as the renderer's fitted
    camera (:func:`~facecloud.render.fit_camera`), at the distance where the bounding box
    ``lo``..``hi`` fills the page's 30 degree field of view."""
    from facecloud.render.camera import fit_camera

    cam = fit_camera(frames, azimuth=azimuth, elevation=elevation, roll=roll)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(hi - lo) / 2)
    back = -cam.T_cloud_camera[:3, 2]
    up = -cam.T_cloud_camera[:3, 1]
    distance = radius / np.tan(np.radians(15.0)) * 1.05  # the page's 30 degree field of view
    return {
        "centre": centre.tolist(),
        "back": back.tolist(),
        "up": up.tolist(),
        "distance": float(distance),
        "radius": radius,
    }


def write_viewer(
    frames: Sequence[PointCloud],
    path: str | os.PathLike[str],
    times: Sequence[float] | None = None,
    *,
    title: str = "facecloud viewer",
    fps: float = 15.0,
    azimuth: float = 0.0,
    elevation: float = 0.0,
    roll: float = 0.0,
) -> Path:
    """Write ONE standalone HTML file that plays ``frames`` (opens from disk, works offline).

    frames : clouds in playback order; ``times`` their t values (default evenly
        spaced in [0, 1]), shown next to the slider.
    Size: about 13 bytes per point per frame (base64 of 10 bytes), less when
    colours or normals repeat. ``azimuth``, ``elevation``, ``roll`` (degrees)
    set the initial view as in :func:`~facecloud.render.fit_camera`. Returns the path.
    """
    html = viewer_html(
        frames, times, title=title, fps=fps, azimuth=azimuth, elevation=elevation, roll=roll
    )
    path = Path(path)
    with atomic_open(path, "w") as f:
        f.write(html)
    return path


def view_files(
    inputs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    config: RenderConfig | None = None,
    *,
    progress: bool = False,
) -> Path:
    """What ``facecloud view`` does: read a morph folder (``frames.json``) or cloud files, write the page.

    config : a :class:`~facecloud.config.RenderConfig` (default: its defaults);
        the page plays at its ``fps`` and opens with its ``azimuth``,
        ``elevation`` and ``roll`` (degrees, as for :func:`~facecloud.render.fit_camera`).
    Returns ``out``; raises :class:`~facecloud.errors.InputError` unless it ends in .html/.htm.
    """
    from facecloud.config import RenderConfig
    from facecloud.io import read
    from facecloud.render.animation import _progress, read_sequence

    settings = config if config is not None else RenderConfig()
    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise InputError(f"viewer output must be .html, got {out.suffix!r}", out)
    frames = read_sequence(inputs)
    clouds = [read(p) for _, p in _progress(frames, "reading", progress)]
    title = f"facecloud: {Path(inputs[0]).name}" if len(inputs) == 1 else "facecloud viewer"
    return write_viewer(
        clouds,
        out,
        [t for t, _ in frames],
        title=title,
        fps=settings.fps,
        azimuth=settings.azimuth,
        elevation=settings.elevation,
        roll=settings.roll,
    )
