"""A standalone HTML viewer: one offline file (no server, no CDN) that plays the frames in WebGL.

The page (template ``viewer.html``, shipped with the package) is a small
WebGL 1 point viewer written for facecloud: time slider and play button,
orbit (drag) and zoom (wheel), point size, shading on/off.

The data is stored per *piece*: a time span over which every frame has the
same points in the same order, given by its two end states ``a`` (at
``t_a``) and ``b`` (at ``t_b``) in a base frame, and a rigid motion ``M(t)``.
The frame at ``t`` is ``M(t) (a + m (b - a))`` with ``m = (t - t_a) / (t_b - t_a)``
(normals, colours, sprite radii and opacity blended the same way). Pieces:

* of a morph (an :class:`~facecloud.pipeline.Animation`, or a morph folder
  with ``motion.json``, its segments from ``segments.npz`` (:func:`read_animation`)
  or, with ``--all-points`` frames, from each segment's first and last frame): one per segment, the morph's own formula
  (:class:`~facecloud.segment.Segment`): base ``xyz0 + u d_xyz``, ``M`` the
  screw motion ``T(u)`` (``u = t - s``), or the fixed ``T_keyframe0`` of a
  stabilised morph. The page's size does not depend on the number of frames;
  positions are exact at every ``t`` (up to the quantisation below);
* of an expression rig (:class:`~facecloud.rig.Rig`, :func:`rig_viewer_html`): no
  piece; the page holds the rig's points at w = 0 and each expression's increments,
  and blends them for its sliders (one per expression) as :meth:`Rig.blend` does;
* otherwise (plain clouds, a folder without ``motion.json``): one piece per
  pair of consecutive frames with the same point count, ``M`` the identity
  (linear blending between frames; the page grows with the frames).

Encoding (base64 blobs, identical arrays stored once): positions as uint16
per axis relative to the piece's bounding box (error <= extent / 65535:
~3 micrometres on a 200 mm face), colours and opacity as uint8, normals as
int8, sprite radii (the surfel radii of the renderer) as uint8 relative to
the largest. A per-point ``opacity`` attribute in [0, 1] (PLY property
``opacity``) becomes the points' alpha; without it points are opaque.
"""

from __future__ import annotations

import base64
import hashlib
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from facecloud._atomic import atomic_open
from facecloud.cloud import Camera, PointCloud
from facecloud.errors import InputError
from facecloud.io.morph_folder import read_animation, read_motion
from facecloud.registration import interpolate_rigid

if TYPE_CHECKING:
    from facecloud.config import RenderConfig
    from facecloud.results import Animation
    from facecloud.rig import Rig

__all__ = ["rig_viewer_html", "view_files", "viewer_html", "write_viewer"]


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


@dataclass
class Motion:
    """A piece's rigid motion ``M(t) = A T(t - s)``.

    Attributes
    ----------
    s : int
        The segment (its start time).
    T : (4, 4) float64 or None
        ``T(u)`` is the screw motion from the identity to ``T``
        (:func:`facecloud.registration.interpolate_rigid`); None = identity.
    A : (4, 4) float64
        Base frame -> the frames' frame.
    """

    s: int
    T: NDArray[np.float64] | None
    A: NDArray[np.float64]

    def at(self, t: float) -> NDArray[np.float64]:
        """(4, 4) float64: ``M(t)`` at time ``t``."""
        if self.T is None:
            return self.A
        return self.A @ interpolate_rigid(self.T, t - self.s)

    def record(self) -> dict[str, Any]:
        """The page's form: ``s``, the twist ``[omega (3), v (3)]`` of ``T`` (``T = exp`` of it:
        rotation vector ``omega``, translation ``V(omega) v``) and ``A`` column-major (16 floats).
        """
        twist = [0.0] * 6 if self.T is None else _twist(self.T)
        return {"s": self.s, "twist": twist, "A": self.A.T.ravel().tolist()}


@dataclass
class Piece:
    """Frames ``t_lo <= t <= t_hi`` as ``M(t) (a + m (b - a))``, ``m = (t - t_a) / (t_b - t_a)``
    (0 when ``t_b == t_a``).

    Attributes
    ----------
    k : int
        The index of the first frame (of the page's list) the piece shows; it shows every
        frame up to the next piece's ``k``, its time clamped to ``t_lo``..``t_hi``.
    t_lo, t_hi, t_a, t_b : float
    a, b : PointCloud
        The ends, in the base frame, same points in the same order.
    motion : Motion or None
        None: the ends are in the frames' frame.
    alpha : ((m,) float64, (m,) float64) or None
        The opacity at ``t_a`` and ``t_b`` before clipping to [0, 1] (a morph segment's own
        ramps, :class:`~facecloud.segment.Segment`), blended and then clipped; None:
        the ends' ``opacity`` attributes.
    """

    k: int
    t_lo: float
    t_hi: float
    t_a: float
    t_b: float
    a: PointCloud
    b: PointCloud
    motion: Motion | None = None
    alpha: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None
    """The opacity at ``t_a`` and ``t_b`` before clipping to [0, 1] (a morph segment's own
    ramps, :class:`~facecloud.segment.Segment`), blended and then clipped; None: the
    ends' ``opacity`` attributes."""

    def frame(self, t: float) -> PointCloud:
        """The frame at ``t`` (clamped to the piece's span): a PointCloud of the blended positions
        and renormalised normals, moved by ``motion``.
        """
        t = min(max(t, min(self.t_lo, self.t_hi)), max(self.t_lo, self.t_hi))
        m = (t - self.t_a) / (self.t_b - self.t_a) if self.t_b > self.t_a else 0.0
        xyz = self.a.xyz + m * (self.b.xyz - self.a.xyz)
        nrm = _normals(self.a) + m * (_normals(self.b) - _normals(self.a))
        nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-12)
        cloud = PointCloud(xyz, normals=nrm)
        return cloud if self.motion is None else cloud.transform(self.motion.at(t))


def _twist(T: NDArray[np.float64]) -> list[float]:
    from scipy.spatial.transform import Rotation

    omega = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    th = float(np.linalg.norm(omega))
    W = np.array(
        [[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]]
    )
    if th < 1e-6:
        V = np.eye(3) + 0.5 * W + W @ W / 6.0
    else:
        V = np.eye(3) + (1 - np.cos(th)) / th**2 * W + (th - np.sin(th)) / th**3 * (W @ W)
    v = np.linalg.solve(V, T[:3, 3])
    return [*map(float, omega), *map(float, v)]


def _normals(cloud: PointCloud) -> NDArray[np.float64]:
    if cloud.normals is not None:
        return cloud.normals
    if len(cloud) < 3:
        return np.tile([0.0, 0.0, -1.0], (len(cloud), 1))
    from facecloud.normals import fit_planes

    return fit_planes(cloud.xyz, k=10)[0]  # the viewer shades two-sided: sign does not matter


# -- pieces from the three kinds of input ----------------------------------------------


ARTICULATED_PIECES = 8
"""Pieces a segment with a torso moving apart from the head is cut into: the page blends
each linearly, which follows the torso's rigid path (``Segment.articulation``) within
``1 - cos(angle / 16)`` of its radius (0.1 mm for a 30 deg turn at 200 mm)."""


def pieces_of_animation(animation: Animation, times: Sequence[float]) -> list[Piece]:
    """One piece per segment the ``times`` fall in, from the segment itself (exact at every t;
    a segment with an articulation: ``ARTICULATED_PIECES`` pieces, each exact at its ends).

    Parameters
    ----------
    animation : Animation
    times : sequence of float
        Non-decreasing, in ``[0, K - 1]``.

    Returns
    -------
    list of Piece

    Raises
    ------
    InputError
        Decreasing times, or a segment needed that was not computed.
    """
    from facecloud.results import segments_for

    K = animation.n_keyframes
    ts = np.asarray(times, dtype=np.float64)
    if np.any(np.diff(ts) < 0):
        raise InputError("viewer: the frame times of an Animation must not decrease")
    of = np.minimum(np.floor(ts).astype(int), K - 2)
    out = []
    for s in segments_for(ts, K):
        seg = animation.segments[s]
        if seg is None:
            raise InputError(f"viewer: segment {s} (keyframes {s} and {s + 1}) was not computed")
        a, b = seg.frame(0.0, stabilize=True), seg.frame(1.0, stabilize=True)
        if animation.stabilize:
            motion = Motion(s, None, np.asarray(animation.T_keyframe0[s], float))
        else:
            motion = Motion(s, np.asarray(seg.T_target_source, float), np.eye(4))
        sensor = None
        if animation.camera is not None:  # the frames' sensor, into the base frame
            sensor = animation.camera.transformed(np.linalg.inv(motion.at(float(s))))
        n = 1 if seg.articulation is None else ARTICULATED_PIECES
        u = ts - s
        sub = np.minimum(np.floor(np.clip(u, 0.0, 1.0) * n).astype(int), n - 1)
        for j in sorted(set(sub[of == s].tolist())):
            k = int(np.flatnonzero((of == s) & (sub == j))[0])
            lo, hi = j / n, (j + 1) / n
            if n > 1:
                a, b = seg.frame(lo, stabilize=True), seg.frame(hi, stabilize=True)
            alpha = None
            if seg.opacity0 is not None:
                alpha = (seg.opacity0 + lo * seg.d_opacity, seg.opacity0 + hi * seg.d_opacity)
            if animation.camera is not None:
                a = a.replace(camera=sensor)
            out.append(Piece(k, s + lo, s + hi, s + lo, s + hi, a, b, motion, alpha))
    return out


def pieces_of_frames(frames: Sequence[PointCloud], times: Sequence[float]) -> list[Piece]:
    """Pieces of plain frames: consecutive frames with the same point count blend linearly; a
    frame unlike both its neighbours shows as a still.

    Parameters
    ----------
    frames : sequence of PointCloud
    times : sequence of float
        One per frame.

    Returns
    -------
    list of Piece
    """
    out: list[Piece] = []
    n = len(frames)
    for i in range(n):
        t = float(times[i])
        if i + 1 < n and len(frames[i + 1]) == len(frames[i]):
            t1 = float(times[i + 1])
            out.append(Piece(i, t, t1, t, t1, frames[i], frames[i + 1]))
        elif i == 0 or len(frames[i - 1]) != len(frames[i]):
            out.append(Piece(i, t, t, t, t, frames[i], frames[i]))
    return out


def pieces_of_morph_folder(
    entries: list[tuple[float, Path]], motion: dict[str, Any], read: Any
) -> list[Piece] | None:
    """One piece per segment of a morph folder written with ``all_points``, from its first and
    last frame, the motion undone.

    Parameters
    ----------
    entries : list of (float, Path)
        The folder's frames (:func:`~facecloud.render.read_sequence`).
    motion : dict
        The folder's ``motion.json`` as read here: ``keyframes``, ``stabilize``,
        ``segments`` {s: (T_target_source, T_keyframe0)} and optional ``opacity`` ramps.
    read : callable
        Path -> PointCloud.

    Returns
    -------
    list of Piece or None
        None when the folder does not fit ``motion`` (times outside ``[0, K - 1]`` or
        decreasing, a segment missing, point counts differing).
    """
    K = motion["keyframes"]
    ts = np.asarray([t for t, _ in entries], dtype=np.float64)
    if np.any(np.diff(ts) < 0) or ts.min() < 0 or ts.max() > K - 1:
        return None
    of = np.minimum(np.floor(ts).astype(int), K - 2)
    out = []
    for s in sorted(set(of.tolist())):
        if s not in motion["segments"]:
            return None
        T, A = motion["segments"][s]
        mo = Motion(s, None, A) if motion["stabilize"] else Motion(s, T, np.eye(4))
        idx = np.flatnonzero(of == s)
        ends = []
        for i in (idx[0], idx[-1]):
            ends.append(read(entries[i][1]).transform(np.linalg.inv(mo.at(float(ts[i])))))
        if len(ends[0]) != len(ends[1]):
            return None
        t_a, t_b = float(ts[idx[0]]), float(ts[idx[-1]])
        alpha = None
        ramp = motion.get("opacity", {}).get(s)
        if ramp is not None and len(ramp[0]) == len(ends[0]):  # the segment's own ramps
            alpha = (ramp[0] + (t_a - s) * ramp[1], ramp[0] + (t_b - s) * ramp[1])
        out.append(Piece(int(idx[0]), t_a, float(s + 1), t_a, t_b, ends[0], ends[1], mo, alpha))
    return out


# -- the page ---------------------------------------------------------------------------


def viewer_html(
    frames: Sequence[PointCloud] | Animation,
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

    Parameters
    ----------
    frames, times, title, fps, azimuth, elevation, roll
        As for :func:`write_viewer`.
    background : (3,) float
        RGB in [0, 1] of the page behind the face.

    Returns
    -------
    str
        A self-contained HTML document.

    Raises
    ------
    InputError
        No frames, a frame that is empty, not a PointCloud or not finite, ``times`` that do
        not match the frames, or a frame rate that is not positive.
    """
    if not (np.isfinite(fps) and fps > 0):
        raise InputError(f"viewer: fps must be > 0, got {fps}")
    if _is_animation(frames):
        if times is None:
            raise InputError("viewer: an Animation needs the frame times")
        times = [float(t) for t in times]
        pieces = pieces_of_animation(frames, times)  # type: ignore[arg-type]
    else:
        frames = list(frames)  # type: ignore[arg-type]
        times = _check_frames(frames, times)
        pieces = pieces_of_frames(frames, times)
    return _page(pieces, times, title, fps, background, azimuth, elevation, roll)


def _is_animation(obj: object) -> bool:
    return hasattr(obj, "segments") and hasattr(obj, "T_keyframe0")


def _page(
    pieces: list[Piece],
    times: Sequence[float],
    title: str,
    fps: float,
    background: Sequence[float],
    azimuth: float,
    elevation: float,
    roll: float,
) -> str:
    """The HTML of ``pieces`` played over the frame ``times``."""
    for p in pieces:
        for end in (p.a, p.b):
            if not np.isfinite(end.xyz).all():
                raise InputError(
                    "viewer: a frame has nan/inf coordinates; expected finite positions"
                )
    blobs = _Blobs()
    radii = [[surfel(p.a), surfel(p.b)] for p in pieces]
    r_max = max(float(max(ra.max(), rb.max())) for ra, rb in radii) or 1.0
    # pieces without motion (plain frames) share one box, so a frame common to two pieces
    # is stored once; a morph's pieces each get their own (base frames differ)
    plain = [c.xyz for p in pieces if p.motion is None for c in (p.a, p.b)]
    box = None
    if plain:
        lo_all = np.min([x.min(axis=0) for x in plain], axis=0)
        hi_all = np.max([x.max(axis=0) for x in plain], axis=0)
        box = (lo_all, np.maximum(hi_all - lo_all, 1e-12))
    entries = [
        _encode(p, r, r_max, blobs, None if p.motion is not None else box)
        for p, r in zip(pieces, radii, strict=True)
    ]
    ends = [p.frame(t) for p in pieces for t in {p.t_lo, p.t_hi}]
    lo = np.min([c.xyz.min(axis=0) for c in ends], axis=0)
    hi = np.max([c.xyz.max(axis=0) for c in ends], axis=0)
    data = {
        "times": [float(t) for t in times],
        "pieces": entries,
        "blobs": blobs.items,
        "interpolate": any(p.t_b > p.t_a for p in pieces),
        "alpha": any(e["alpha"] is not None for e in entries),
        "radius_max": r_max,
        "fps": float(fps),
        "background": [float(v) for v in background],
        "view": _initial_view(ends, lo, hi, azimuth, elevation, roll, _sensor(pieces[0])),
    }
    return _fill(data, title)


def _fill(data: dict[str, Any], title: str) -> str:
    """The template ``viewer.html`` with the page's data and title; a rig's page (``data``
    has ``rig``) also with the code of its sliders (``viewer_rig.js``)."""
    text = json.dumps(data, separators=(",", ":")).replace("</", "<\\/")
    files = resources.files("facecloud.render")
    template = files.joinpath("viewer.html").read_text(encoding="utf-8")
    rig_code = "  const rig = null;\n  function rigControls() {}"
    if data.get("rig") is not None:
        rig_code = files.joinpath("viewer_rig.js").read_text(encoding="utf-8").rstrip("\n")
    safe_title = title.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
    page = template.replace("__FACECLOUD_RIG_CODE__", rig_code)
    return page.replace("__FACECLOUD_TITLE__", safe_title).replace("__FACECLOUD_DATA__", text)


def surfel(cloud: PointCloud) -> NDArray[np.float64]:
    """Sprite radius per point, the renderer's surfel radius.

    Parameters
    ----------
    cloud : PointCloud

    Returns
    -------
    (n,) float64
        Cloud unit: the cloud's own ``radius`` attribute when it has one (a cross-fade's
        points, sized in their own scan), else :func:`~facecloud.cloud.surfel_radii` (one
        point: 1% of its extent, at least 0.01).
    """
    from facecloud.cloud import splat_radii

    if len(cloud) > 1 or "radius" in cloud.attributes:
        return splat_radii(cloud)
    return np.full(1, 0.01 * max(float(np.ptp(cloud.xyz, axis=0).max()), 1.0))


def _encode(
    p: Piece,
    radii: list[NDArray[np.float64]],
    r_max: float,
    blobs: _Blobs,
    box: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> dict[str, Any]:
    """The page's entry of one piece: its span, box (``(lo, size)``, default the piece's own
    bounding box), motion and the blob indices of both ends."""
    from facecloud.render.image import SKIN

    if box is None:
        lo = np.minimum(p.a.xyz.min(axis=0), p.b.xyz.min(axis=0))
        size = np.maximum(np.maximum(p.a.xyz.max(axis=0), p.b.xyz.max(axis=0)) - lo, 1e-12)
    else:
        lo, size = box
    skin = np.tile(np.rint(np.asarray(SKIN) * 255).astype(np.uint8), (len(p.a), 1))
    ends = []
    for cloud in (p.a, p.b):
        col = skin if cloud.colors is None else np.rint(cloud.colors * 255.0).astype(np.uint8)
        ends.append(
            {
                "pos": blobs.add(np.rint((cloud.xyz - lo) / size * 65535.0).astype("<u2")),
                "col": blobs.add(col),
                "nrm": blobs.add(
                    np.clip(np.rint(_normals(cloud) * 127.0), -127, 127).astype(np.int8)
                ),
                "alpha": _opacity(cloud, blobs),
            }
        )
    has_alpha = ends[0]["alpha"] is not None or ends[1]["alpha"] is not None
    alpha_box = None
    if p.alpha is not None:  # the ramps themselves, as uint16 over their range
        a_lo = float(min(p.alpha[0].min(), p.alpha[1].min()))
        a_size = max(float(max(p.alpha[0].max(), p.alpha[1].max())) - a_lo, 1e-12)
        for e, v in zip(ends, p.alpha, strict=True):
            e["alpha"] = blobs.add(np.rint((v - a_lo) / a_size * 65535.0).astype("<u2"))
        has_alpha, alpha_box = True, [a_lo, a_size]
    elif has_alpha:  # one end without opacity: opaque there
        ones = blobs.add(np.full(len(p.a), 255, np.uint8))
        for e in ends:
            e["alpha"] = ones if e["alpha"] is None else e["alpha"]
    return {
        "k": p.k,
        "t_lo": p.t_lo,
        "t_hi": p.t_hi,
        "t_a": p.t_a,
        "t_b": p.t_b,
        "n": len(p.a),
        "lo": lo.tolist(),
        "size": size.tolist(),
        "pos": [e["pos"] for e in ends],
        "col": [e["col"] for e in ends],
        "nrm": [e["nrm"] for e in ends],
        "rad": [
            blobs.add(np.clip(np.rint(r / r_max * 255.0), 1, 255).astype(np.uint8)) for r in radii
        ],
        "alpha": [e["alpha"] for e in ends] if has_alpha else None,
        "alpha_box": alpha_box,
        "motion": None if p.motion is None else p.motion.record(),
    }


def _opacity(cloud: PointCloud, blobs: _Blobs) -> int | None:
    """Blob of the ``opacity`` attribute as uint8 (0 = invisible), or None when there is none."""
    if "opacity" not in cloud.attributes:
        return None
    a = np.asarray(cloud.attributes["opacity"], dtype=np.float64).reshape(len(cloud), -1)[:, 0]
    a = np.where(np.isfinite(a), a, 1.0)
    return blobs.add(np.rint(np.clip(a, 0.0, 1.0) * 255.0).astype(np.uint8))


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
    return [float(t) for t in times]


def _sensor(piece: Piece) -> Camera | None:
    """The sensor of the piece's first frame (its ``a``'s camera), in the frames' frame, or None."""
    camera = piece.a.camera
    if camera is None or piece.motion is None:
        return camera
    return camera.transformed(piece.motion.at(piece.t_a))


def _initial_view(
    frames: list[PointCloud],
    lo: NDArray[np.float64],
    hi: NDArray[np.float64],
    azimuth: float,
    elevation: float,
    roll: float,
    sensor: Camera | None = None,
) -> dict[str, Any]:
    """The page's first view: the renderer's fitted camera
    (:func:`~facecloud.render.fit_camera`, with ``sensor``: the frames' sensor), the page's
    eye on the line from the box centre to that camera with its image "up", at the distance
    where the bounding box ``lo``..``hi`` fills the page's 30 degree field of view."""
    from facecloud.render.camera import fit_camera

    cam = fit_camera(frames, azimuth=azimuth, elevation=elevation, roll=roll, sensor=sensor)
    centre = 0.5 * (lo + hi)
    radius = float(np.linalg.norm(hi - lo) / 2)
    back = cam.position - centre
    back = back / np.linalg.norm(back) if np.linalg.norm(back) > 0 else -cam.T_cloud_camera[:3, 2]
    up = -cam.T_cloud_camera[:3, 1]
    up = up - (up @ back) * back
    up = up / max(float(np.linalg.norm(up)), 1e-12)
    distance = radius / np.tan(np.radians(15.0)) * 1.05  # the page's 30 degree field of view
    return {
        "centre": centre.tolist(),
        "back": back.tolist(),
        "up": up.tolist(),
        "distance": float(distance),
        "radius": radius,
    }


def write_viewer(
    frames: Sequence[PointCloud] | Animation,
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

    Parameters
    ----------
    frames : sequence of PointCloud or Animation
        Clouds in playback order, or the :class:`~facecloud.pipeline.Animation` that makes
        them (then ``times`` is required and the page stores each segment once: its size does
        not depend on the number of frames).
    path : path
        Written atomically.
    times : sequence of float, optional
        The frames' t values (default evenly spaced in [0, 1]), shown next to the slider.
    title : str
    fps : float
        Playback rate, > 0.
    azimuth, elevation, roll : float
        Degrees: the initial view, as in :func:`~facecloud.render.fit_camera`.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InputError
        As for :func:`viewer_html`.

    Notes
    -----
    Size: about 20 bytes per point per piece (base64 of both ends), less when colours or
    normals repeat; clouds without an Animation make one piece per frame.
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
    """What ``facecloud view`` does: read a morph folder (``frames.json``), cloud files or a rig,
    write the page.

    Parameters
    ----------
    inputs : sequence of paths
        A morph folder is played with the morph's own motion and every point: from
        ``segments.npz`` (:func:`read_animation`), else (frames written with ``all_points``)
        from two frames per segment (its first and last) and ``motion.json``; otherwise every
        frame is read. One expression rig (a ``.npz`` :meth:`facecloud.rig.Rig.save` wrote)
        makes the rig's page instead (:func:`rig_viewer_html`: one slider per expression).
    out : path
        ``.html`` / ``.htm``, written atomically.
    config : RenderConfig, optional
        Default: its defaults; the page plays at its ``fps`` and opens with its ``azimuth``,
        ``elevation`` and ``roll``.
    progress : bool
        A progress bar while frames are read.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    InputError
        Another suffix, a frame rate that is not positive, and what reading the inputs raises.
    """
    from facecloud._progress import track
    from facecloud.config import RenderConfig
    from facecloud.io import read
    from facecloud.render.animation import read_sequence

    settings = config if config is not None else RenderConfig()
    out = Path(out)
    if out.suffix.lower() not in (".html", ".htm"):
        raise InputError(f"viewer output must be .html, got {out.suffix!r}", out)
    if not settings.fps > 0:
        raise InputError(f"fps must be > 0, got {settings.fps}")
    from facecloud.rig import Rig, is_rig_file

    if len(inputs) == 1 and is_rig_file(inputs[0]):  # one slider per expression
        html = rig_viewer_html(
            Rig.load(inputs[0]),
            title=f"facecloud: {Path(inputs[0]).name}",
            azimuth=settings.azimuth,
            elevation=settings.elevation,
            roll=settings.roll,
        )
        with atomic_open(out, "w") as f:
            f.write(html)
        return out
    entries = read_sequence(inputs)
    times = [t for t, _ in entries]
    pieces = None
    if len(inputs) == 1 and Path(inputs[0]).is_dir():
        animation = read_animation(inputs[0])
        if animation is not None:
            pieces = pieces_of_animation(animation, times)
        elif (motion := read_motion(Path(inputs[0]))) is not None:
            pieces = pieces_of_morph_folder(entries, motion, read)
    if pieces is None:
        clouds = [read(p) for _, p in track(entries, "reading", progress)]
        times = _check_frames(clouds, times)
        pieces = pieces_of_frames(clouds, times)
    title = f"facecloud: {Path(inputs[0]).name}" if len(inputs) == 1 else "facecloud viewer"
    html = _page(
        pieces,
        times,
        title,
        settings.fps,
        (0.125, 0.133, 0.145),
        settings.azimuth,
        settings.elevation,
        settings.roll,
    )
    with atomic_open(out, "w") as f:
        f.write(html)
    return out


# -- the expression rig's page ------------------------------------------------------------


def rig_viewer_html(
    rig: Rig,
    *,
    title: str = "facecloud rig",
    background: Sequence[float] = (0.125, 0.133, 0.145),
    azimuth: float = 0.0,
    elevation: float = 0.0,
    roll: float = 0.0,
) -> str:
    """The viewer page of an expression rig: one slider per expression.

    Parameters
    ----------
    rig : Rig
    title : str
    background : (3,) float
        RGB in [0, 1] behind the face.
    azimuth, elevation, roll : float
        Degrees: the initial view, as in :func:`~facecloud.render.fit_camera`.

    Returns
    -------
    str
        A self-contained HTML document; each slider runs from -MAX_WEIGHT to MAX_WEIGHT
        (:data:`facecloud.rig.MAX_WEIGHT`), the blend computed in the browser as
        :meth:`~facecloud.rig.Rig.blend` does (positions, renormalised normals, clipped
        colours, opacity).

    Notes
    -----
    Stored once, whatever the number of frames anyone plays: positions at w = 0 as float32,
    each expression's position increments as int16 over their largest magnitude (error <=
    max |d| / 65534), normals and their increments as int8 (increments over 2), colours as
    uint8 and their increments as int8 (over 1), the opacity ramps (``shown0``, ``d_shown``)
    and the splat radii with their growth (``radius``, ``grow0``, ``d_grow``) as float32; the
    page draws the radii as uint8 relative to the largest any weights within the limit give.
    """
    from facecloud.rig import MAX_WEIGHT

    blobs = _Blobs()
    m, K = len(rig), rig.n_expressions

    def scaled(d: NDArray[np.float64]) -> tuple[int, float]:
        s = float(np.abs(d).max()) or 1.0
        return blobs.add(np.rint(d / s * 32767.0).astype("<i2")), s

    d_pos = [scaled(rig.d_xyz[k]) for k in range(K)]
    from facecloud.render.image import SKIN

    col0 = np.tile(np.asarray(SKIN, float), (m, 1)) if rig.colors0 is None else rig.colors0
    # the largest radius any weights within the sliders' limit give (the uint8 radii's unit)
    reach = np.maximum(rig.grow0 + MAX_WEIGHT * np.abs(rig.d_grow), 0.0).sum(axis=0)
    r_max = float((rig.radius + reach).max()) or 1.0
    entry = {
        "names": list(rig.names),
        "limit": MAX_WEIGHT,
        "n": m,
        "xyz0": blobs.add(rig.xyz0.astype("<f4")),
        "d_xyz": [b for b, _ in d_pos],
        "d_xyz_scale": [s for _, s in d_pos],
        "nrm0": blobs.add(np.clip(np.rint(rig.normals0 * 127.0), -127, 127).astype(np.int8)),
        "d_nrm": [
            blobs.add(np.clip(np.rint(rig.d_normals[k] / 2.0 * 127.0), -127, 127).astype(np.int8))
            for k in range(K)
        ],
        "col0": blobs.add(np.rint(np.clip(col0, 0.0, 1.0) * 255.0).astype(np.uint8)),
        "d_col": None
        if rig.d_colors is None
        else [
            blobs.add(np.clip(np.rint(rig.d_colors[k] * 127.0), -127, 127).astype(np.int8))
            for k in range(K)
        ],
        "shown0": [blobs.add(rig.shown0[k].astype("<f4")) for k in range(K)],
        "d_shown": [blobs.add(rig.d_shown[k].astype("<f4")) for k in range(K)],
        "rad": blobs.add(rig.radius.astype("<f4")),
        "grow0": [blobs.add(rig.grow0[k].astype("<f4")) for k in range(K)],
        "d_grow": [blobs.add(rig.d_grow[k].astype("<f4")) for k in range(K)],
    }
    ends = [rig.blend(np.zeros(K))] + [rig.blend(np.eye(K)[k]) for k in range(K)]
    shown = [c.select(np.asarray(c.attributes["opacity"]) > 0) for c in ends]
    lo = np.min([c.xyz.min(axis=0) for c in shown], axis=0)
    hi = np.max([c.xyz.max(axis=0) for c in shown], axis=0)
    data = {
        "times": [0.0],
        "pieces": [],
        "rig": entry,
        "blobs": blobs.items,
        "interpolate": False,
        "alpha": True,
        "radius_max": r_max,
        "fps": 15.0,
        "background": [float(v) for v in background],
        "view": _initial_view(shown, lo, hi, azimuth, elevation, roll, rig.camera),
    }
    return _fill(data, title)
