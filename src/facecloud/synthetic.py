"""Synthetic face scans with ground truth: a procedural face, a virtual range scanner, scan pairs.

The paper's data came from a Minolta VIVID 700 (200 x 200 range images, face at
1.5 m). This module imitates it so every later stage can be measured against
truth:

* :func:`face_mesh` builds a procedural face (mm) whose topology is identical
  for every :class:`Expression`: vertex ``i`` is the same skin point in every
  expression (ground-truth correspondence).
* :func:`render_range_image` rasterises any triangle mesh into a range image
  (vectorised numpy z-buffer, exact perspective-correct barycentrics).
* :func:`scan` turns a range image into a :class:`~facecloud.cloud.PointCloud`
  with noise, outliers and holes, keeping per-point ``face_index`` and
  ``barycentric`` so :func:`surface_points` can say where each scanned skin
  point is in ANY other expression of the same mesh.
* :func:`scan_pair` / :func:`scan_sequence` scan two (or more) expressions
  with random head motions between them and return the true correspondences
  both ways, the true rigid motion and which points the other scan can see.
* ``facecloud synth`` writes such scans and their truth to files.

Frames and units
----------------
*Face frame* (the procedural mesh): millimetres, origin at the head centre
(the rotation centre for head motion), x toward the image right (the
subject's LEFT), y up, z out of the face toward the viewer; the nose tip is
at z ~ 120 mm.

*Camera frame*: OpenCV (x right, y down, z forward), sensor at the origin,
the face at z ~ 1.5 m looking toward -z. Every cloud :func:`scan` returns is
in its camera's frame (``camera.T_cloud_camera`` is the identity).

``T_camera_mesh`` is the rigid 4x4 transform that maps mesh-frame vertices
into the camera frame (``p_camera = R @ p_mesh + t``). For the procedural face
the default is :func:`default_face_pose`. For plain vertex arrays
:func:`render_range_image` and :func:`scan` default to the identity (the
vertices are camera coordinates), while :func:`scan_sequence` / :func:`scan_pair`
default to :func:`pose_in_front`, which centres the mesh 1.5 m in front of the
camera and turns origin-centred y-up models (ICT-FaceKit) to face it.

Landmark names use the subject's anatomy: ``eye_left_*`` is the subject's
left eye, which is at +x in the face frame (the image's right side).
"""

from __future__ import annotations

import dataclasses
import functools
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from os import PathLike
from types import MappingProxyType
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.cloud import Camera, PointCloud, as_points, as_rng
from facecloud.errors import FormatError, InputError

__all__ = [
    "EXPRESSIONS",
    "Expression",
    "FaceMesh",
    "PairTruth",
    "RangeImage",
    "default_camera",
    "default_face_pose",
    "face_mesh",
    "head_motion_transform",
    "load_ict",
    "load_mesh_ply",
    "pose_in_front",
    "render_range_image",
    "scan",
    "scan_pair",
    "scan_sequence",
    "surface_points",
    "true_normals",
]

# ---------------------------------------------------------------------------------
# Face layout (face frame, mm). Thirds: hairline -> brow -> nose base -> chin.
# ---------------------------------------------------------------------------------

Y_TOP, Y_BOT = 88.0, -100.0
Y_EYE, X_EYE, HW_EYE = 12.0, 32.0, 13.5  # eye slit row, eye centre |x|, half-width
Y_MOUTH, X_MOUTH = -56.0, 25.0  # mouth slit row, corner |x|
Y_NOSE_TIP, Y_CHIN, Y_FOREHEAD = -23.0, -84.0, 60.0
EYE_AXES = (HW_EYE + 1.5, 12.0, 12.0)  # eyeball ellipsoid semi-axes
LID_THICKNESS = 1.5
Z_EYE = 64.5  # eyeball centre depth
HINGE_YZ = (-10.0, 0.0)  # jaw hinge axis (parallel to x)
JAW_MAX_DEG = 20.0
FACE_CENTRE = (0.0, -6.0, 80.0)  # neutral vertex centroid, roughly; placed on the optical axis


@dataclass(frozen=True)
class Expression:
    """Expression controls, each in [0, 1] (0 = neutral).

    smile: mouth corners up and outward, cheeks raised, lower lids squint.
    jaw_open: the jaw rotates about its hinge by up to 20 degrees; the lips
        separate and the inner mouth (teeth, tongue, dark cavity) shows.
    brow_raise: brows and forehead skin up, forehead wrinkles, eyes wider.
    eye_close: eyelids close (1 = shut).
    pucker: lips forward and toward the centre.
    frown: inner brows down and together, mouth corners down.
    """

    smile: float = 0.0
    jaw_open: float = 0.0
    brow_raise: float = 0.0
    eye_close: float = 0.0
    pucker: float = 0.0
    frown: float = 0.0

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real):
                raise InputError(
                    f"expression control {f.name!r} must be a number in [0, 1], got {value!r}"
                )
            if not (0.0 <= float(value) <= 1.0):
                raise InputError(f"expression control {f.name!r} must lie in [0, 1], got {value}")
            object.__setattr__(self, f.name, float(value))

    @classmethod
    def of(cls, value: Expression | Mapping[str, float] | str | None) -> Expression:
        """An Expression from itself, a mapping of controls, a preset name, a text like
        ``"smile=0.5,jaw_open=0.3"``, or None (neutral)."""
        if value is None:
            return cls()
        if isinstance(value, Expression):
            return value
        if isinstance(value, str) and "=" in value:
            controls: dict[str, float] = {}
            for item in value.split(","):
                key, sep, number = item.partition("=")
                try:
                    controls[key.strip()] = float(number)
                except ValueError:
                    raise InputError(
                        f"expression text must look like 'smile=0.5,jaw_open=0.3', got {value!r}"
                    ) from None
                if not sep:
                    raise InputError(f"expression item {item!r} needs 'name=value'")
            return cls.of(controls)
        if isinstance(value, str):
            if value not in EXPRESSIONS:
                raise InputError(
                    f"unknown expression preset {value!r}; expected one of {sorted(EXPRESSIONS)}"
                )
            return EXPRESSIONS[value]
        if isinstance(value, Mapping):
            names = {f.name for f in dataclasses.fields(cls)}
            unknown = set(value) - names
            if unknown:
                raise InputError(
                    f"unknown expression controls {sorted(unknown)}; expected some of {sorted(names)}"
                )
            return cls(**value)
        raise InputError(
            f"expression must be an Expression, mapping, preset name or None, got {type(value).__name__}"
        )


EXPRESSIONS: Mapping[str, Expression] = MappingProxyType(
    {
        "neutral": Expression(),
        "smile": Expression(smile=1.0),
        "jaw_open": Expression(jaw_open=1.0),
        "brow_raise": Expression(brow_raise=1.0),
        "eye_close": Expression(eye_close=1.0),
        "pucker": Expression(pucker=1.0),
        "frown": Expression(frown=1.0),
        "surprise": Expression(brow_raise=1.0, jaw_open=0.6),
        "laugh": Expression(smile=1.0, jaw_open=0.5, eye_close=0.3),
    }
)
"""Named presets for :meth:`Expression.of` and the CLI."""


@dataclass(frozen=True, eq=False)
class FaceMesh:
    """A triangle mesh of the procedural face, in the face frame (mm).

    vertices : (V, 3) float64, mm, face frame (y up, z toward the viewer).
    triangles : (F, 3) int64, counter-clockwise seen from outside (normals point out).
    colors : (V, 3) float64 in [0, 1] (skin, red lips, dark brows, eyes, dark mouth).
    landmarks : name -> vertex index: ``eye_{left,right}_{inner,outer}`` (the
        ends of the eye slits), ``mouth_{left,right}`` (the ends of the mouth
        slit), ``nose_tip``, ``chin`` (its most forward point, not the lowest),
        and ``forehead``, ``nose_bridge``, ``upper_lip``, ``lower_lip`` on the
        midline, ``lip_upper_inner`` / ``lip_lower_inner`` the two edges of the
        mouth slit there. Left/right are the subject's (left = +x).
    part : (V,) int8, 0 skin, 1 eyeball, 2 inner mouth (teeth, tongue, cavity).
    expression : the controls that made it.

    ``triangles``, ``colors``, ``landmarks`` and ``part`` are the same for every
    expression at a given resolution; only ``vertices`` change.
    """

    vertices: NDArray[np.float64]
    triangles: NDArray[np.int64]
    colors: NDArray[np.float64]
    landmarks: Mapping[str, int]
    part: NDArray[np.int8]
    expression: Expression = field(default_factory=Expression)

    def landmark_positions(self) -> dict[str, NDArray[np.float64]]:
        """name -> (3,) landmark position in the face frame (mm)."""
        return {k: self.vertices[i].copy() for k, i in self.landmarks.items()}


# ---------------------------------------------------------------------------------
# smooth building blocks
# ---------------------------------------------------------------------------------


def _smoothstep(e0: float, e1: float, x: NDArray[np.float64]) -> NDArray[np.float64]:
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def _g(x: NDArray[np.float64], y: NDArray[np.float64], cx: float, cy: float, sx: float, sy: float):
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def _g2(x, y, cx, cy, sx, sy):
    """Symmetric pair of Gaussians at (+-cx, cy)."""
    return _g(x, y, cx, cy, sx, sy) + _g(x, y, -cx, cy, sx, sy)


def _half_width(y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Half-width (mm) of the face outline at height y: forehead, temples, jaw to chin."""
    y = np.asarray(y, dtype=np.float64)
    top = 68.0 * np.sqrt(np.clip(1.0 - ((y - 40.0) / 75.0) ** 2, 0.0, None))
    bottom = 24.0 + 44.0 * np.sin(0.5 * np.pi * np.clip((y - Y_BOT) / 70.0, 0.0, 1.0))
    return np.where(y > 40.0, top, np.where(y < Y_BOT + 70.0, bottom, 68.0))


def _skull(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Depth z (mm) of the hard, non-moving face surface: head form, brow ridge, sockets, nose,
    cheekbones, chin bone, and the closed eyelids lying on the eyeballs."""
    yt = np.clip((y - 30.0) / 58.0, 0.0, None)
    yb = np.clip((30.0 - y) / 130.0, 0.0, None)
    c = 92.0 - 26.0 * yt**2 - 12.0 * yb**2
    a = 1.08 * _half_width(np.clip(y, Y_BOT, Y_TOP)) + 4.0
    z = c * np.sqrt(np.clip(1.0 - (x / a) ** 2, 1e-4, None))
    z = z - 12.0 * _g2(x, y, X_EYE, Y_EYE, 15.0, 11.0)  # eye sockets
    z = z + 6.0 * _g2(x, y, 30.0, 27.0, 20.0, 6.5) + 3.0 * _g(x, y, 0.0, 22.0, 10.0, 7.0)  # brows
    z = z + 5.0 * _g2(x, y, 46.0, -6.0, 13.0, 10.0)  # cheekbones
    z = z + 6.0 * _g(x, y, 0.0, Y_CHIN, 15.0, 9.0)  # chin
    z = z + _nose(x, y)
    # closed lids: the lid surface is the eyeball ellipsoid grown by the lid thickness
    ax, ay, az = (s + LID_THICKNESS for s in EYE_AXES)
    for sx in (-1.0, 1.0):
        q = 1.0 - ((x - sx * X_EYE) / ax) ** 2 - ((y - Y_EYE) / ay) ** 2
        lid = Z_EYE + az * np.sqrt(np.clip(q, 0.0, None))
        lid = np.where(q > 0.0, lid, -1e3)
        z = _smooth_max(z, lid, 1.5)
    return z


def _smooth_max(a: NDArray[np.float64], b: NDArray[np.float64], k: float) -> NDArray[np.float64]:
    m = np.maximum(a, b)
    return m + k * np.log(np.exp((a - m) / k) + np.exp((b - m) / k))


def _nose(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    rise = _smoothstep(24.0, Y_NOSE_TIP, y)  # 0 at the bridge top, 1 at the tip
    end = _smoothstep(Y_NOSE_TIP - 2.0, Y_NOSE_TIP - 18.0, y)  # the nose ends under the tip
    top = _smoothstep(30.0, 16.0, y)  # the bridge starts between the brows
    height = (4.0 * top + 15.0 * rise**1.4) * (1.0 - end)
    width = 5.5 + 4.0 * rise
    ridge = height * np.exp(-0.5 * (x / width) ** 2)
    tip = 10.0 * _g(x, y, 0.0, Y_NOSE_TIP - 1.0, 7.5, 7.5)
    alae = 6.0 * _g2(x, y, 12.5, -29.0, 5.5, 5.0)
    return ridge + tip + alae


def _lip_envelope(x: NDArray[np.float64]) -> NDArray[np.float64]:
    t = np.clip(1.0 - (x / (X_MOUTH + 2.0)) ** 2, 0.0, None)
    return t**1.5


def _soft(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Soft tissue carried by the skin (mm added to the skull depth): lips, muzzle, cheeks, grooves."""
    ex = _lip_envelope(x)
    upper = 5.5 * ex * np.exp(-0.5 * ((y - Y_MOUTH - 4.5) / 3.6) ** 2)
    lower = 6.0 * ex * np.exp(-0.5 * ((y - Y_MOUTH + 5.0) / 4.3) ** 2)
    line = -1.2 * ex * np.exp(-0.5 * ((y - Y_MOUTH) / 1.1) ** 2)
    muzzle = 9.0 * _g(x, y, 0.0, Y_MOUTH + 2.0, 24.0, 17.0)
    philtrum = -1.0 * np.exp(-0.5 * (x / 2.5) ** 2) * _smoothstep(Y_MOUTH + 6.0, Y_MOUTH + 10.0, y)
    philtrum = philtrum * _smoothstep(-33.0, -38.0, y)
    cheeks = 4.0 * _g2(x, y, 38.0, -30.0, 14.0, 12.0)
    sulcus = -2.0 * _g(x, y, 0.0, Y_MOUTH - 14.0, 13.0, 3.0)
    return upper + lower + line + muzzle + philtrum + cheeks - 1.2 * _nasolabial(x, y) + sulcus


def _nasolabial(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit-depth groove along the nasolabial folds (ala -> beside the mouth corner)."""
    ax_, ay_, bx, by = 17.0, -30.0, 31.0, -62.0
    px, py = np.abs(x) - ax_, y - ay_
    dx, dy = bx - ax_, by - ay_
    t = np.clip((px * dx + py * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    d2 = (px - t * dx) ** 2 + (py - t * dy) ** 2
    fade = np.sin(np.pi * t) ** 2
    return np.exp(-0.5 * d2 / 2.5**2) * fade


# ---------------------------------------------------------------------------------
# topology (cached per resolution)
# ---------------------------------------------------------------------------------


@dataclass(frozen=True, eq=False)
class _Topology:
    x0: NDArray[np.float64]  # (S,) skin material coordinates (rest, closed lids, closed mouth)
    y0: NDArray[np.float64]
    side: NDArray[np.int8]  # (S,) +1 upper copy on a slit row, -1 lower copy, 0 otherwise
    extra_rest: NDArray[np.float64]  # (E, 3) rest positions of eyeballs + inner mouth
    extra_jaw: NDArray[np.float64]  # (E,) jaw weight of the extra vertices (0 or 1)
    triangles: NDArray[np.int64]
    colors: NDArray[np.float64]
    part: NDArray[np.int8]
    landmarks: Mapping[str, int]
    row_step: float


def _readonly(a: NDArray[Any]) -> NDArray[Any]:
    a.flags.writeable = False
    return a


def _grid_triangles(rows: int, cols: int, offset: int = 0) -> NDArray[np.int64]:
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (i * cols + j).ravel() + offset
    b, c = a + 1, a + cols
    d = c + 1
    return np.concatenate([np.column_stack([a, b, c]), np.column_stack([b, d, c])])


@functools.lru_cache(maxsize=8)
def _topology(resolution: int) -> _Topology:
    if not (isinstance(resolution, int | np.integer) and 40 <= resolution <= 2000):
        raise InputError(
            f"resolution must be an integer number of grid rows in [40, 2000], got {resolution!r}"
        )
    # rows: uniform in y, with the mouth and eye slit rows landing exactly on grid rows
    target = (Y_TOP - Y_BOT) / (resolution - 1)
    n_between = max(2, round((Y_EYE - Y_MOUTH) / target))
    h = (Y_EYE - Y_MOUTH) / n_between
    k_lo = math.floor((Y_BOT - Y_MOUTH) / h + 1e-9)
    k_hi = math.ceil((Y_TOP - Y_MOUTH) / h - 1e-9)
    ys = Y_MOUTH + h * np.arange(k_lo, k_hi + 1)
    ys[-k_lo] = Y_MOUTH  # exactly: the lids and the jaw test y0 == Y_EYE / Y_MOUTH
    ys[n_between - k_lo] = Y_EYE
    rows = len(ys)
    cols = 2 * round(0.5 * (2 * 68.0 / h)) + 1  # odd: a centre column at x = 0
    u = np.linspace(-1.0, 1.0, cols)
    Y, U = np.meshgrid(ys, u, indexing="ij")
    X = U * _half_width(Y)
    x0, y0 = X.ravel().copy(), Y.ravel().copy()
    side = np.zeros(x0.shape, np.int8)
    tris = _grid_triangles(rows, cols)

    def slit(row: int, in_slit: NDArray[np.bool_]) -> None:
        nonlocal x0, y0, side, tris
        cols_in = np.flatnonzero(in_slit)
        orig = row * cols + cols_in
        dup = len(x0) + np.arange(len(cols_in))
        x0 = np.concatenate([x0, x0[orig]])
        y0 = np.concatenate([y0, y0[orig]])
        side = np.concatenate([side, np.full(len(cols_in), -1, np.int8)])
        side[orig] = 1
        remap = np.arange(len(x0))
        remap[orig] = dup
        # triangles of the quads below the slit row take the lower copies
        below = np.all(tris // cols <= row, axis=1) & np.any(tris // cols == row - 1, axis=1)
        below &= np.all(tris < rows * cols, axis=1)
        tris[below] = remap[tris[below]]

    r_mouth = int(np.argmin(np.abs(ys - Y_MOUTH)))
    r_eye = int(np.argmin(np.abs(ys - Y_EYE)))
    xm = X[r_mouth]
    # the slit's two copies of the mid-line vertex: the upper lip's inner edge and the lower's
    in_mouth = np.abs(xm) < X_MOUTH
    lip_lower_inner = len(x0) + int(np.searchsorted(np.flatnonzero(in_mouth), cols // 2))
    slit(r_mouth, in_mouth)
    xe = X[r_eye]
    slit(r_eye, np.abs(np.abs(xe) - X_EYE) < HW_EYE)

    lm: dict[str, int] = {}
    mouth_cols = np.flatnonzero(np.abs(xm) < X_MOUTH)
    lm["mouth_right"] = r_mouth * cols + mouth_cols[0] - 1
    lm["mouth_left"] = r_mouth * cols + mouth_cols[-1] + 1
    for name, sx in (("right", -1.0), ("left", 1.0)):
        eye_cols = np.flatnonzero(np.abs(xe - sx * X_EYE) < HW_EYE)
        first, last = r_eye * cols + eye_cols[0] - 1, r_eye * cols + eye_cols[-1] + 1
        inner, outer = (last, first) if sx < 0 else (first, last)
        lm[f"eye_{name}_inner"], lm[f"eye_{name}_outer"] = int(inner), int(outer)
    centre = cols // 2

    def at_centre(y: float) -> int:
        r = int(np.argmin(np.abs(ys - y)))
        return r * cols + centre

    zc = _skull(X[:, centre], Y[:, centre]) + _soft(X[:, centre], Y[:, centre])
    window = (ys > -35) & (ys < -10)
    lm["nose_tip"] = int(np.flatnonzero(window)[np.argmax(zc[window])] * cols + centre)
    lm["chin"] = at_centre(Y_CHIN)
    lm["forehead"] = at_centre(Y_FOREHEAD)
    lm["nose_bridge"] = at_centre(Y_EYE + 4.0)
    lm["upper_lip"] = at_centre(Y_MOUTH + 5.0)
    lm["lower_lip"] = at_centre(Y_MOUTH - 5.0)
    lm["lip_upper_inner"] = r_mouth * cols + centre
    lm["lip_lower_inner"] = lip_lower_inner
    lm = {k: int(v) for k, v in lm.items()}

    n_skin = len(x0)
    skin_colors = _skin_colors(x0, y0)
    parts = [np.zeros(n_skin, np.int8)]
    tri_list = [tris]
    rest_list, jaw_list, color_list = [], [], [skin_colors]
    offset = n_skin

    def add_patch(
        p: NDArray[np.float64], col: NDArray[np.float64], jaw: float, part: int, r: int, c: int
    ):
        nonlocal offset
        rest_list.append(p.reshape(-1, 3))
        color_list.append(col.reshape(-1, 3))
        jaw_list.append(np.full(r * c, jaw))
        parts.append(np.full(r * c, part, np.int8))
        tri_list.append(_grid_triangles(r, c, offset))
        offset += r * c

    # eyeballs: ellipsoid caps, parametrised by angles so the grid stays even
    ne = max(12, resolution // 5)
    ang = np.radians(np.linspace(-78.0, 78.0, ne))
    A, B = np.meshgrid(ang, ang, indexing="ij")  # A: vertical, B: horizontal
    d = np.stack([np.tan(B), np.tan(A), np.ones_like(A)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    for sx in (-1.0, 1.0):
        p = d * np.asarray(EYE_AXES) + np.array([sx * X_EYE, Y_EYE, Z_EYE])
        off_axis = np.degrees(np.arccos(np.clip(d[..., 2], -1, 1)))
        col = np.empty(p.shape)
        col[:] = (0.93, 0.92, 0.88)
        iris = _smoothstep(27.0, 25.0, off_axis)[..., None]
        pupil = _smoothstep(11.0, 9.5, off_axis)[..., None]
        col = col * (1 - iris) + np.array([0.30, 0.20, 0.12]) * iris
        col = col * (1 - pupil) + np.array([0.03, 0.03, 0.03]) * pupil
        add_patch(p, col, 0.0, 1, ne, ne)

    # inner mouth: surfaces behind the closed lips, seen only when the jaw opens
    def behind_skin(xs, ys_, depth):
        return _skull(xs, ys_) + _soft(xs, ys_) - depth

    nm = max(8, resolution // 16)
    nw = max(16, resolution // 4)

    def strip(x_half, y_lo, y_hi, depth, arch, nr, nc):
        yy, xx = np.meshgrid(
            np.linspace(y_lo, y_hi, nr), np.linspace(-x_half, x_half, nc), indexing="ij"
        )
        zz = behind_skin(xx, yy, depth) - arch * (xx / x_half) ** 2
        return np.stack([xx, yy, zz], axis=-1)

    teeth = np.array([0.93, 0.90, 0.80])
    p = strip(19.0, Y_MOUTH - 1.5, Y_MOUTH + 7.0, 5.0, 4.0, nm, nw)
    add_patch(p, np.broadcast_to(teeth, p.shape), 0.0, 2, nm, nw)
    p = strip(18.0, Y_MOUTH - 8.0, Y_MOUTH + 0.5, 6.0, 4.0, nm, nw)
    add_patch(p, np.broadcast_to(teeth * 0.95, p.shape), 1.0, 2, nm, nw)
    p = strip(21.0, Y_MOUTH - 16.0, Y_MOUTH - 3.0, 13.0, 5.0, nm, nw)
    add_patch(p, np.broadcast_to(np.array([0.62, 0.26, 0.28]), p.shape), 1.0, 2, nm, nw)
    # the dark cavity: deep in the middle, curving forward to the cheeks' inside at the sides
    yy, xx = np.meshgrid(
        np.linspace(Y_MOUTH - 28.0, Y_MOUTH + 9.0, 2 * nm), np.linspace(-34, 34, nw), indexing="ij"
    )
    zz = np.minimum(35.0 + 40.0 * (xx / 34.0) ** 4, behind_skin(xx, yy, 9.0))
    p = np.stack([xx, yy, zz], axis=-1)
    add_patch(p, np.broadcast_to(np.array([0.10, 0.025, 0.025]), p.shape), 0.0, 2, 2 * nm, nw)

    # cached and shared by every mesh of this resolution: read-only
    return _Topology(
        x0=_readonly(x0),
        y0=_readonly(y0),
        side=_readonly(side),
        extra_rest=_readonly(np.concatenate(rest_list)),
        extra_jaw=_readonly(np.concatenate(jaw_list)),
        triangles=_readonly(np.concatenate(tri_list).astype(np.int64)),
        colors=_readonly(np.clip(np.concatenate(color_list), 0.0, 1.0)),
        part=_readonly(np.concatenate(parts)),
        landmarks=MappingProxyType(lm),
        row_step=h,
    )


def _skin_colors(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    base = np.array([0.86, 0.67, 0.56])
    # slight, deterministic low-frequency variation
    var = 0.025 * np.sin(0.11 * x + 0.07 * y + 1.3) + 0.02 * np.sin(0.05 * x - 0.13 * y + 0.4)
    col = base[None, :] * (1.0 + var)[:, None]
    blush = _g2(x, y, 40.0, -22.0, 14.0, 11.0)[:, None]
    col = col + blush * np.array([0.04, -0.04, -0.03])
    # lips: vermilion between the borders above and below the mouth line
    ex = _smoothstep(X_MOUTH + 1.0, X_MOUTH - 2.0, np.abs(x))
    top = (
        Y_MOUTH
        + 7.0
        + 1.2 * np.exp(-0.5 * ((np.abs(x) - 5.0) / 3.0) ** 2)
        - 3.0 * (x / X_MOUTH) ** 2
    )
    bot = Y_MOUTH - 9.5 + 4.0 * (x / X_MOUTH) ** 2
    lips = ex * _smoothstep(top + 0.6, top - 0.6, y) * _smoothstep(bot - 0.6, bot + 0.6, y)
    col = col * (1 - lips[:, None]) + np.array([0.72, 0.35, 0.37]) * lips[:, None]
    # brows: an arched dark band above each eye
    ax_ = np.abs(x)
    arch = 28.0 + 3.5 * np.exp(-0.5 * ((ax_ - 33.0) / 10.0) ** 2) - 0.04 * (ax_ - 33.0)
    thick = 3.2 - 1.8 * _smoothstep(30.0, 50.0, ax_)
    brow = _smoothstep(thick + 0.8, thick - 0.8, np.abs(y - arch)) * _smoothstep(11.0, 19.0, ax_)
    brow = brow * _smoothstep(52.0, 47.0, ax_)
    col = col * (1 - 0.85 * brow[:, None]) + 0.85 * brow[:, None] * np.array([0.25, 0.18, 0.13])
    # lash lines along the eye slits, nostrils
    lash = _smoothstep(HW_EYE, HW_EYE - 2.0, np.abs(ax_ - X_EYE)) * _smoothstep(
        1.6, 0.4, np.abs(y - Y_EYE)
    )
    col = col * (1 - 0.8 * lash[:, None]) + 0.8 * lash[:, None] * np.array([0.15, 0.1, 0.08])
    nostril = np.clip(1.3 * _g2(x, y, 6.5, -33.0, 2.6, 1.8), 0.0, 1.0)
    col = col * (1 - nostril[:, None]) + nostril[:, None] * np.array([0.3, 0.16, 0.14])
    return col


# ---------------------------------------------------------------------------------
# the face
# ---------------------------------------------------------------------------------


def _lid_opening(x0, y0, side, e: Expression):
    """Eyelids slide over the eyeball from the closed rest shape: returns new y (mm)."""
    opening = 1.0 - e.eye_close
    h_up = opening * (4.8 + 1.6 * e.brow_raise - 0.6 * e.frown)
    h_lo = opening * (2.8 - 1.2 * e.smile)
    d_up, d_lo = 9.0, 7.0
    y1 = y0.copy()
    for sx in (-1.0, 1.0):
        s = (x0 - sx * X_EYE) / HW_EYE
        f = np.clip(1.0 - s * s, 0.0, None)
        # upper lid peaks a little toward the nose, like a real eye
        f = f * (1.0 + 0.12 * np.clip(-sx * s, -1, 1))
        upper = (y0 > Y_EYE) | ((y0 == Y_EYE) & (side > 0))
        lower = (y0 < Y_EYE) | ((y0 == Y_EYE) & (side < 0))
        tu = np.clip(1.0 - (y0 - Y_EYE) / d_up, 0.0, None)
        tl = np.clip(1.0 - (Y_EYE - y0) / d_lo, 0.0, None)
        y1 = y1 + np.where(upper, h_up * f * tu, 0.0) - np.where(lower, h_lo * f * tl, 0.0)
    return y1


def _expression_field(x0, y0, e: Expression):
    """Tangential skin motion (dx, dy) and normal bulge dz (mm) of the expression at material points."""
    dx = np.zeros_like(x0)
    dy = np.zeros_like(x0)
    dz = np.zeros_like(x0)
    # left-minus-right pairs give smooth odd (mirror-symmetric) sideways motion, 0 on the midline
    c_left = _g(x0, y0, X_MOUTH, Y_MOUTH, 11.0, 10.0)
    c_right = _g(x0, y0, -X_MOUTH, Y_MOUTH, 11.0, 10.0)
    corners = c_left + c_right
    if e.smile:
        s = e.smile
        dx += 5.5 * s * (c_left - c_right)
        dy += 5.0 * s * corners + 3.0 * s * _g2(x0, y0, 38.0, -25.0, 16.0, 14.0)
        dz += 3.5 * s * _g2(x0, y0, 36.0, -30.0, 13.0, 11.0) - 2.0 * s * _nasolabial(x0, y0)
        dz += 1.0 * s * _g2(x0, y0, 30.0, 2.0, 10.0, 5.0)  # cheeks push the lower lids
    if e.brow_raise:
        b = e.brow_raise
        above = _smoothstep(Y_EYE + 6.0, Y_EYE + 14.0, y0)
        lift = np.clip(_g2(x0, y0, 28.0, 30.0, 26.0, 16.0), 0.0, 1.0) * above
        dy += 7.0 * b * lift
        band = (
            _smoothstep(40.0, 46.0, y0)
            * _smoothstep(80.0, 68.0, y0)
            * _smoothstep(50.0, 30.0, np.abs(x0))
        )
        dz += 0.35 * b * band * np.sin((y0 - 40.0) * 2.0 * np.pi / 8.0)
    if e.frown:
        f = e.frown
        above = _smoothstep(Y_EYE + 6.0, Y_EYE + 14.0, y0)
        i_left = _g(x0, y0, 18.0, 28.0, 11.0, 9.0) * above
        i_right = _g(x0, y0, -18.0, 28.0, 11.0, 9.0) * above
        dx -= 3.0 * f * (i_left - i_right)
        dy -= 3.0 * f * (i_left + i_right)
        dz -= 0.8 * f * _g2(x0, y0, 5.0, 28.0, 1.8, 6.0)
        dz += 1.2 * f * _g(x0, y0, 0.0, 26.0, 8.0, 5.0)
        dy -= 4.0 * f * corners
    if e.pucker:
        p = e.pucker
        mouth = _g(x0, y0, 0.0, Y_MOUTH, 20.0, 14.0)
        dx -= 0.35 * p * x0 * mouth
        dz += 6.0 * p * _lip_envelope(x0) * np.exp(-0.5 * ((y0 - Y_MOUTH) / 8.0) ** 2)
    return dx, dy, dz


def _jaw_weight(x0, y0, side):
    """How much of the jaw rotation each skin point takes: 1 on the chin and lower lip, 0 above
    the mouth. Toward the corners the lower lip takes less (the opening tapers to the corners);
    beyond them the weight passes 1 -> 0.5 -> 0 across the mouth line over a band that widens
    toward the ears, so the cheeks stretch smoothly (C1)."""
    d = Y_MOUTH - y0  # > 0 below the mouth line
    q = _smoothstep(X_MOUTH - 16.0, X_MOUTH, np.abs(x0))
    band = 9.0 + 0.9 * np.clip(np.abs(x0) - X_MOUTH + 3.0, 0.0, None)
    t = np.clip(np.abs(d) / band, 0.0, 1.0)
    e = (1.0 - t) ** 3
    below = (d > 0) | ((d == 0) & (side < 0))
    return np.where(below, 1.0 - 0.5 * q * e, 0.5 * q * e)


def _rotate_jaw(
    p: NDArray[np.float64], w: NDArray[np.float64], theta: float
) -> NDArray[np.float64]:
    if theta == 0.0:
        return p
    a = w * theta
    c, s = np.cos(a), np.sin(a)
    hy, hz = HINGE_YZ
    y, z = p[:, 1] - hy, p[:, 2] - hz
    out = p.copy()
    out[:, 1] = hy + c * y - s * z
    out[:, 2] = hz + s * y + c * z
    return out


def face_mesh(
    expression: Expression | Mapping[str, float] | str | None = None, resolution: int = 240
) -> FaceMesh:
    """The procedural face in the face frame (mm), with the given expression.

    expression : :class:`Expression`, a mapping of its controls, a preset name
        from :data:`EXPRESSIONS`, or None (neutral).
    resolution : rows of the skin grid over the face's 188 mm height (240 gives
        a ~0.8 mm grid, ~51k vertices, ~99k triangles).

    The face is ~188 mm tall (hairline to below the chin) and ~136 mm wide.
    Topology, colours and landmarks depend only on ``resolution``: vertex i is
    the same skin point in every expression. The mouth and eyes are slits in
    the skin grid (duplicated vertices), so ``jaw_open`` separates the lips and
    shows an inner mouth that the closed lips hide, and ``eye_close`` slides
    the lids over the eyeballs.
    """
    e = Expression.of(expression)
    topo = _topology(int(resolution))
    x0, y0, side = topo.x0, topo.y0, topo.side
    y1 = _lid_opening(x0, y0, side, e)
    dx, dy, dz = _expression_field(x0, y0, e)
    x2, y2 = x0 + dx, y1 + dy
    z2 = _skull(x2, y2) + _soft(x0, y0) + dz
    skin = np.column_stack([x2, y2, z2])
    theta = math.radians(JAW_MAX_DEG) * e.jaw_open
    skin = _rotate_jaw(skin, _jaw_weight(x0, y0, side), theta)
    extra = _rotate_jaw(topo.extra_rest, topo.extra_jaw, theta)
    vertices = np.concatenate([skin, extra])
    return FaceMesh(
        vertices=_readonly(vertices),
        triangles=topo.triangles,
        colors=topo.colors,
        landmarks=topo.landmarks,
        part=topo.part,
        expression=e,
    )


# ---------------------------------------------------------------------------------
# the virtual range scanner
# ---------------------------------------------------------------------------------


def default_camera(width: int = 200, height: int = 200, focal: float = 1400.0) -> Camera:
    """The virtual Minolta VIVID 700: a ``width`` x ``height`` pinhole (pixels).

    With ``focal`` = 1400 px the procedural face at 1.5 m spans ~176 x 127
    pixels (~1.07 mm per pixel). OpenCV convention; pixel (row, col) has its
    centre at image coordinates (u, v) = (col, row), so the principal point is
    the image centre ((width - 1) / 2, (height - 1) / 2).
    """
    return Camera(
        fx=float(focal),
        fy=float(focal),
        cx=(width - 1) / 2.0,
        cy=(height - 1) / 2.0,
        width=int(width),
        height=int(height),
    )


def default_face_pose(distance: float = 1500.0) -> NDArray[np.float64]:
    """``T_camera_mesh`` of the procedural face: upright, looking at the camera, centred on the
    optical axis with its vertex centroid ``distance`` mm away (the nose tip ~40 mm nearer).

    Face frame (y up, z toward the viewer) -> camera frame (y down, z forward) is a
    180-degree turn about x.
    """
    T = np.diag([1.0, -1.0, -1.0, 1.0])
    cx, cy, cz = FACE_CENTRE
    T[:3, 3] = (-cx, cy, distance + cz)
    return T


def pose_in_front(
    vertices: ArrayLike,
    distance: float = 1500.0,
    *,
    frame: Literal["auto", "y_up", "camera"] = "auto",
    roll: float = 0.0,
) -> NDArray[np.float64]:
    """A ``T_camera_mesh`` that puts the mesh's vertex centroid at (0, 0, ``distance``).

    frame : how the mesh is oriented. ``"y_up"`` (ICT-FaceKit, the procedural
        face): y up, the face looking toward +z; it is turned 180 degrees about
        x. ``"camera"`` (Spacetime Faces): already a camera frame with the face
        looking toward -z; only translated (and rolled). ``"auto"``: "camera"
        when the centroid is more than 300 units in front of the origin (a
        capture frame), else "y_up" (a model centred near its origin).
    roll : degrees about the optical axis, applied last; positive turns the
        image x axis toward y (clockwise on screen). The Spacetime Faces meshes
        lie on their side (chin toward +x): ``frame="camera", roll=90`` stands
        them upright.
    """
    v = as_points(vertices, "vertices")
    if frame == "auto":
        frame = "camera" if v.mean(axis=0)[2] > 300.0 else "y_up"
    if frame == "y_up":
        R = np.diag([1.0, -1.0, -1.0])
    elif frame == "camera":
        R = np.eye(3)
    else:
        raise InputError(f"frame must be 'auto', 'y_up' or 'camera', got {frame!r}")
    a = math.radians(roll)
    Rz = np.array(
        [[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]]
    )
    R = Rz @ R
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.array([0.0, 0.0, distance]) - R @ v.mean(axis=0)
    return T


@dataclass(frozen=True, eq=False)
class RangeImage:
    """The result of :func:`render_range_image`, all (H, W) in the camera's pixel grid.

    depth : (H, W) float64, z in the camera frame (mm), nan where no triangle was hit.
    color : (H, W, 3) float64 in [0, 1] interpolated vertex colours, or None.
    face_index : (H, W) int64, the triangle seen at the pixel centre, -1 for none.
    barycentric : (H, W, 3) float64, exact (perspective-correct) barycentric
        coordinates of the hit point in that triangle; 0 where no hit.
    camera : the camera that made it.
    """

    depth: NDArray[np.float64]
    color: NDArray[np.float64] | None
    face_index: NDArray[np.int64]
    barycentric: NDArray[np.float64]
    camera: Camera

    @property
    def valid(self) -> NDArray[np.bool_]:
        """(H, W) True where a triangle was hit."""
        return self.face_index >= 0

    def points(self) -> NDArray[np.float64]:
        """(H, W, 3) camera-frame positions of the hits (nan where none)."""
        return _backproject(self.camera, self.depth)


def _backproject(camera: Camera, depth: NDArray[np.float64]) -> NDArray[np.float64]:
    rows, cols = np.indices(depth.shape)
    x = (cols - camera.cx) / camera.fx * depth
    y = (rows - camera.cy) / camera.fy * depth
    return np.stack([x, y, depth], axis=-1)


def _as_transform(T: ArrayLike | None, name: str) -> NDArray[np.float64]:
    if T is None:
        return np.eye(4)
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"{name} must be a finite 4x4 transform, got shape {T.shape}")
    return T


def _as_triangles(triangles: ArrayLike, n_vertices: int) -> NDArray[np.int64]:
    tri = np.asarray(triangles)
    if tri.ndim != 2 or tri.shape[1] != 3 or not np.issubdtype(tri.dtype, np.integer):
        raise InputError(f"triangles must be an (F, 3) integer array, got {tri.shape} {tri.dtype}")
    tri = tri.astype(np.int64, copy=False)
    if tri.size and (tri.min() < 0 or tri.max() >= n_vertices):
        raise InputError(
            f"triangles index vertices outside [0, {n_vertices}), got [{tri.min()}, {tri.max()}]"
        )
    return tri


def render_range_image(
    vertices: ArrayLike,
    triangles: ArrayLike,
    camera: Camera | None = None,
    colors: ArrayLike | None = None,
    T_camera_mesh: ArrayLike | None = None,
    *,
    max_candidates: int = 4_000_000,
) -> RangeImage:
    """Rasterise a triangle mesh into a range image (vectorised numpy z-buffer).

    vertices : (V, 3) float, mesh frame (any unit; mm here).
    triangles : (F, 3) int vertex indices.
    camera : pinhole camera (default :func:`default_camera`); its own
        ``T_cloud_camera`` is ignored here.
    colors : (V, 3) in [0, 1] or None.
    T_camera_mesh : 4x4 mapping mesh coordinates into the camera frame
        (default identity: the vertices are already camera coordinates).
    max_candidates : triangle/pixel pairs tested per chunk (memory bound).

    Each pixel centre's ray is tested against every triangle whose projected
    bounding box contains it; the nearest hit wins. Triangles are two-sided and
    ones with a vertex at or behind the sensor plane are skipped (no clipping).
    """
    cam = default_camera() if camera is None else camera
    if not isinstance(cam, Camera):
        raise InputError(f"camera must be a facecloud.cloud.Camera, got {type(cam).__name__}")
    V = as_points(vertices, "vertices")
    tri = _as_triangles(triangles, len(V))
    T = _as_transform(T_camera_mesh, "T_camera_mesh")
    P = V @ T[:3, :3].T + T[:3, 3]
    H, W = cam.height, cam.width
    with np.errstate(divide="ignore", invalid="ignore"):
        u = cam.fx * P[:, 0] / P[:, 2] + cam.cx
        v = cam.fy * P[:, 1] / P[:, 2] + cam.cy
    z = P[:, 2]
    # vertices at or behind the sensor plane poison their triangles (nan fails every test below)
    bad = ~((z > 1e-9) & np.isfinite(u) & np.isfinite(v))
    u[bad] = np.nan
    v[bad] = np.nan
    tz = z[tri]
    tu, tv = u[tri], v[tri]
    # column-wise min/max: much faster than .min(axis=1) on (F, 3)
    c_lo = np.ceil(np.minimum(np.minimum(tu[:, 0], tu[:, 1]), tu[:, 2])).clip(0, None)
    c_hi = np.floor(np.maximum(np.maximum(tu[:, 0], tu[:, 1]), tu[:, 2])).clip(None, W - 1)
    r_lo = np.ceil(np.minimum(np.minimum(tv[:, 0], tv[:, 1]), tv[:, 2])).clip(0, None)
    r_hi = np.floor(np.maximum(np.maximum(tv[:, 0], tv[:, 1]), tv[:, 2])).clip(None, H - 1)
    with np.errstate(invalid="ignore"):
        ok = (c_hi >= c_lo) & (r_hi >= r_lo)
    area = (tu[:, 1] - tu[:, 0]) * (tv[:, 2] - tv[:, 0]) - (tu[:, 2] - tu[:, 0]) * (
        tv[:, 1] - tv[:, 0]
    )
    ok &= np.abs(area) > 1e-14
    ids = np.flatnonzero(ok)
    nc = (c_hi[ids] - c_lo[ids] + 1).astype(np.int64)
    nr = (r_hi[ids] - r_lo[ids] + 1).astype(np.int64)
    counts = nc * nr
    best_pix = [np.empty(0, np.int64)]
    best_depth = [np.empty(0)]
    best_face = [np.empty(0, np.int64)]
    best_bary = [np.empty((0, 3))]
    cum = np.cumsum(counts)
    start = 0
    while start < len(ids):
        base = cum[start - 1] if start else 0
        stop = int(np.searchsorted(cum, base + max_candidates, side="right"))
        stop = max(stop, start + 1)
        sl = slice(start, stop)
        f = np.repeat(ids[sl], counts[sl])
        first = np.repeat(np.cumsum(counts[sl]) - counts[sl], counts[sl])
        k = np.arange(len(f)) - first
        ncf = np.repeat(nc[sl], counts[sl])
        col = c_lo[f].astype(np.int64) + k % ncf
        row = r_lo[f].astype(np.int64) + k // ncf
        pu, pv = col.astype(np.float64), row.astype(np.float64)
        u0, v0 = tu[f, 0], tv[f, 0]
        du1, dv1 = tu[f, 1] - u0, tv[f, 1] - v0
        du2, dv2 = tu[f, 2] - u0, tv[f, 2] - v0
        a = area[f]
        b1 = ((pu - u0) * dv2 - du2 * (pv - v0)) / a
        b2 = (du1 * (pv - v0) - (pu - u0) * dv1) / a
        b0 = 1.0 - b1 - b2
        eps = -1e-12
        inside = (b0 >= eps) & (b1 >= eps) & (b2 >= eps)
        f, row, col = f[inside], row[inside], col[inside]
        bs = np.column_stack([b0[inside], b1[inside], b2[inside]]).clip(0.0, None)
        # perspective correction: screen-space weights / z, renormalised
        wz = bs / tz[f]
        s = wz.sum(1)
        depth = 1.0 / s
        bary = wz * depth[:, None]
        pix = row * W + col
        sel = _nearest_per_pixel(pix, depth, H * W)
        best_pix.append(pix[sel])
        best_depth.append(depth[sel])
        best_face.append(f[sel])
        best_bary.append(bary[sel])
        start = stop
    pix = np.concatenate(best_pix)
    depth = np.concatenate(best_depth)
    sel = _nearest_per_pixel(pix, depth, H * W)
    out_depth = np.full(H * W, np.nan)
    out_face = np.full(H * W, -1, np.int64)
    out_bary = np.zeros((H * W, 3))
    out_depth[pix[sel]] = depth[sel]
    out_face[pix[sel]] = np.concatenate(best_face)[sel]
    out_bary[pix[sel]] = np.concatenate(best_bary)[sel]
    color = None
    if colors is not None:
        C = as_points(colors, "colors")
        if len(C) != len(V):
            raise InputError(f"colors has {len(C)} rows but vertices has {len(V)}")
        color = np.zeros((H * W, 3))
        hit = out_face >= 0
        color[hit] = np.einsum("nk,nkc->nc", out_bary[hit], C[tri[out_face[hit]]])
        color = color.clip(0.0, 1.0).reshape(H, W, 3)
    return RangeImage(
        depth=out_depth.reshape(H, W),
        color=color,
        face_index=out_face.reshape(H, W),
        barycentric=out_bary.reshape(H, W, 3),
        camera=dataclasses.replace(cam, T_cloud_camera=np.eye(4)),
    )


def _nearest_per_pixel(
    pix: NDArray[np.int64], depth: NDArray[np.float64], n_pixels: int
) -> NDArray[np.int64]:
    """Indices of the smallest depth for each distinct pixel (ties: the lowest index)."""
    if len(pix) == 0:
        return np.empty(0, np.int64)
    zbuf = np.full(n_pixels, np.inf)
    np.minimum.at(zbuf, pix, depth)
    cand = np.flatnonzero(depth == zbuf[pix])
    first = np.full(n_pixels, len(depth), np.int64)
    np.minimum.at(first, pix[cand], cand)
    return first[first < len(depth)]


# ---------------------------------------------------------------------------------
# scans and ground truth
# ---------------------------------------------------------------------------------


def surface_points(
    vertices: ArrayLike, triangles: ArrayLike, face_index: ArrayLike, barycentric: ArrayLike
) -> NDArray[np.float64]:
    """(n, 3) the points given by (triangle, barycentric) on a mesh with these vertices.

    Pass another expression's vertices (same topology) to find where each
    scanned skin point went, in that mesh's frame. Rows with ``face_index`` < 0
    (outliers, no hit) are nan.
    """
    V = as_points(vertices, "vertices")
    tri = _as_triangles(triangles, len(V))
    fi = np.asarray(face_index, dtype=np.int64).ravel()
    bc = as_points(barycentric, "barycentric")
    if len(bc) != len(fi):
        raise InputError(f"barycentric has {len(bc)} rows but face_index has {len(fi)}")
    if fi.size and fi.max() >= len(tri):
        raise InputError(f"face_index refers to triangle {fi.max()} but the mesh has {len(tri)}")
    ok = fi >= 0
    out = np.full((len(fi), 3), np.nan)
    out[ok] = np.einsum("nk,nkc->nc", bc[ok], V[tri[fi[ok]]])
    return out


def _vertex_normals(V: NDArray[np.float64], tri: NDArray[np.int64]) -> NDArray[np.float64]:
    fn = np.cross(V[tri[:, 1]] - V[tri[:, 0]], V[tri[:, 2]] - V[tri[:, 0]])  # area-weighted
    idx = tri.T.ravel()
    vn = np.column_stack(
        [np.bincount(idx, np.tile(fn[:, c], 3), minlength=len(V)) for c in range(3)]
    )
    n = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, n, out=np.zeros_like(vn), where=n > 0)


def true_normals(
    vertices: ArrayLike,
    triangles: ArrayLike,
    face_index: ArrayLike,
    barycentric: ArrayLike,
    *,
    smooth: bool = True,
    viewpoint: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """(n, 3) unit surface normals at the given (triangle, barycentric) points.

    smooth : interpolate area-weighted vertex normals (True) or use the flat
        triangle normal (False).
    viewpoint : (3,) if given, normals are flipped to face it (e.g. the sensor
        at the origin of the camera frame, with camera-frame vertices).
        Otherwise their sign follows the triangle winding (outward for the
        procedural face). Rows with ``face_index`` < 0 are nan.
    """
    V = as_points(vertices, "vertices")
    tri = _as_triangles(triangles, len(V))
    fi = np.asarray(face_index, dtype=np.int64).ravel()
    bc = as_points(barycentric, "barycentric")
    ok = fi >= 0
    out = np.full((len(fi), 3), np.nan)
    t = tri[fi[ok]]
    if smooth:
        vn = _vertex_normals(V, tri)
        n = np.einsum("nk,nkc->nc", bc[ok], vn[t])
    else:
        n = np.cross(V[t[:, 1]] - V[t[:, 0]], V[t[:, 2]] - V[t[:, 0]])
    n /= np.linalg.norm(n, axis=1, keepdims=True).clip(1e-300, None)
    if viewpoint is not None:
        p = np.einsum("nk,nkc->nc", bc[ok], V[t])
        flip = np.einsum("nc,nc->n", n, np.asarray(viewpoint, dtype=np.float64) - p) < 0
        n[flip] *= -1.0
    out[ok] = n
    return out


def _cut_holes(valid: NDArray[np.bool_], holes: int, rng: np.random.Generator) -> NDArray[np.bool_]:
    """Remove ``holes`` random blobs (radius 2.5-6 px, wobbly outline) from the valid mask."""
    _H, W = valid.shape
    keep = valid.copy()
    rows, cols = np.indices(valid.shape)
    for _ in range(holes):
        cand = np.flatnonzero(keep)
        if len(cand) == 0:
            break
        c = cand[rng.integers(len(cand))]
        r0, c0 = divmod(int(c), W)
        radius = rng.uniform(2.5, 6.0)
        phase, k = rng.uniform(0, 2 * np.pi), rng.integers(2, 5)
        dr, dc = rows - r0, cols - c0
        ang = np.arctan2(dr, dc)
        reach = radius * (1.0 + 0.15 * np.sin(k * ang + phase))
        keep &= (dr * dr + dc * dc) > reach * reach
    return keep


def _unpack_mesh(
    mesh_or_vertices: FaceMesh | ArrayLike,
    triangles: ArrayLike | None,
    colors: ArrayLike | None,
    T_camera_mesh: ArrayLike | None,
):
    if isinstance(mesh_or_vertices, FaceMesh):
        m = mesh_or_vertices
        V, tri = m.vertices, m.triangles
        col = m.colors if colors is None else colors
        T = default_face_pose() if T_camera_mesh is None else T_camera_mesh
    else:
        if triangles is None:
            raise InputError("scan of a vertex array needs triangles (or pass a FaceMesh)")
        V, tri, col, T = mesh_or_vertices, triangles, colors, T_camera_mesh
    V = as_points(V, "vertices")
    return V, _as_triangles(tri, len(V)), col, _as_transform(T, "T_camera_mesh")


def scan(
    mesh_or_vertices: FaceMesh | ArrayLike,
    triangles: ArrayLike | None = None,
    *,
    camera: Camera | None = None,
    T_camera_mesh: ArrayLike | None = None,
    noise: float = 0.15,
    outlier_fraction: float = 0.003,
    holes: int = 2,
    max_incidence: float | None = None,
    rng: np.random.Generator | int | None = None,
    colors: ArrayLike | None = None,
) -> PointCloud:
    """A virtual range scan of a mesh: one point per hit pixel, in the camera frame (mm).

    mesh_or_vertices : a :class:`FaceMesh` (placed by :func:`default_face_pose`
        unless ``T_camera_mesh`` is given) or (V, 3) vertices with ``triangles``
        (placed by ``T_camera_mesh``, default identity).
    noise : std (mm) of Gaussian noise along each pixel's viewing ray.
    outlier_fraction : about this fraction of the points is replaced by
        outliers floating 4-40 mm in front of or behind the surface along the
        same ray (``outlier`` attribute True, ``face_index`` -1).
    holes : number of small random blobs of pixels removed.
    max_incidence : if given (degrees), pixels whose surface is seen at a larger
        angle from its normal are dropped, like a real scanner's grazing-angle
        dropouts (ragged silhouettes, missing nose sides). Default: keep all.
    rng : the randomness (Generator, seed or None).

    The cloud carries ``camera`` (identity pose), ``colors`` when the mesh has
    colours, and attributes ``pixel`` (n, 2) int32 (row, col), ``face_index``
    (n,) int64, ``barycentric`` (n, 3) float64 and ``outlier`` (n,) bool.
    Points are in row-major pixel order. With noise=0 and no outliers each
    point equals :func:`surface_points` of the scanned mesh's camera-frame
    vertices.
    """
    if not (noise >= 0 and math.isfinite(noise)):
        raise InputError(f"noise must be a finite std >= 0 (mm), got {noise}")
    if not (0.0 <= outlier_fraction <= 0.5):
        raise InputError(f"outlier_fraction must lie in [0, 0.5], got {outlier_fraction}")
    if holes < 0:
        raise InputError(f"holes must be >= 0, got {holes}")
    gen = as_rng(rng)
    V, tri, col, T = _unpack_mesh(mesh_or_vertices, triangles, colors, T_camera_mesh)
    return _scan(V, tri, col, T, camera, noise, outlier_fraction, int(holes), gen, max_incidence)[0]


def _scan(
    V, tri, col, T, camera, noise, outlier_fraction, holes, gen, max_incidence=None
) -> tuple[PointCloud, RangeImage]:
    ri = render_range_image(V, tri, camera, colors=col, T_camera_mesh=T)
    cam = ri.camera
    valid = ri.valid
    if max_incidence is not None:
        if not (0.0 < max_incidence <= 90.0):
            raise InputError(f"max_incidence must be in (0, 90] degrees, got {max_incidence}")
        Vc = _apply(T, V)
        fi = ri.face_index[valid]
        t = tri[fi]
        n = np.cross(Vc[t[:, 1]] - Vc[t[:, 0]], Vc[t[:, 2]] - Vc[t[:, 0]])
        p = ri.points()[valid]
        cos = np.abs(np.einsum("nc,nc->n", n, p)) / (
            np.linalg.norm(n, axis=1) * np.linalg.norm(p, axis=1)
        ).clip(1e-300, None)
        valid = valid.copy()
        valid[valid] = cos >= math.cos(math.radians(max_incidence))
    keep = _cut_holes(valid, holes, gen)
    rows, cols = np.nonzero(keep)
    z = ri.depth[rows, cols]
    ray = np.column_stack([(cols - cam.cx) / cam.fx, (rows - cam.cy) / cam.fy, np.ones(len(z))])
    xyz = ray * z[:, None]
    unit = ray / np.linalg.norm(ray, axis=1, keepdims=True)
    n = len(xyz)
    if noise > 0:
        xyz = xyz + unit * gen.normal(0.0, noise, n)[:, None]
    face = ri.face_index[rows, cols].copy()
    bary = ri.barycentric[rows, cols].copy()
    outlier = np.zeros(n, bool)
    n_out = round(outlier_fraction * n)
    if n_out:
        idx = gen.choice(n, size=n_out, replace=False)
        offset = gen.uniform(4.0, 40.0, n_out) * gen.choice([-1.0, 1.0], n_out)
        xyz[idx] += unit[idx] * offset[:, None]
        outlier[idx] = True
        face[idx] = -1
        bary[idx] = 0.0
    cloud = PointCloud(
        xyz=xyz,
        colors=None if ri.color is None else ri.color[rows, cols],
        attributes={
            "pixel": np.column_stack([rows, cols]).astype(np.int32),
            "face_index": face,
            "barycentric": bary,
            "outlier": outlier,
        },
        camera=cam,
    )
    return cloud, ri


def head_motion_transform(
    degrees: float, mm: float, centre: ArrayLike, rng: np.random.Generator | int | None = None
) -> NDArray[np.float64]:
    """A random rigid motion: rotation by U(0, ``degrees``) about a random axis through
    ``centre`` (3,), then a translation of U(0, ``mm``) in a random direction."""
    gen = as_rng(rng)
    axis = gen.normal(size=3)
    axis /= np.linalg.norm(axis)
    angle = math.radians(gen.uniform(0.0, degrees))
    K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    R = np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * K @ K
    direction = gen.normal(size=3)
    direction /= np.linalg.norm(direction)
    t = direction * gen.uniform(0.0, mm)
    c = np.asarray(centre, dtype=np.float64)
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = c - R @ c + t
    return T


@dataclass(frozen=True, eq=False)
class PairTruth:
    """Ground truth of a :func:`scan_pair`. Source arrays are in the source scan's (camera)
    frame, target arrays in the target scan's frame; mm.

    T_target_source : (4, 4) the true head motion: maps source-scan coordinates of
        a rigid (skull) point to its target-scan coordinates.
    T_source_target : (4, 4) its inverse.
    source_in_target : (n_source, 3) where each source point's skin point is in
        the target scan (nan for outliers).
    target_in_source : (n_target, 3) where each target point's skin point is in
        the source scan (nan for outliers).
    source_vertices, target_vertices : (V, 3) the two meshes in their scan frames.
    triangles : (F, 3) shared topology.
    source_visible_in_target : (n_source,) bool, True where the source point's skin
        point is seen by the target scan's sensor (inside the image, not occluded;
        the random holes do not count). False marks the paper's "blank" case from
        the other side: e.g. lips that an open mouth hides.
    target_visible_in_source : (n_target,) bool, the same for target points: False
        for the inner mouth of an open-mouth target when the source mouth is shut.
    source_landmarks, target_landmarks : name -> (3,) landmark positions in each
        scan's frame (empty for meshes without landmarks).
    """

    T_target_source: NDArray[np.float64]
    T_source_target: NDArray[np.float64]
    source_in_target: NDArray[np.float64]
    target_in_source: NDArray[np.float64]
    source_vertices: NDArray[np.float64]
    target_vertices: NDArray[np.float64]
    triangles: NDArray[np.int64]
    source_visible_in_target: NDArray[np.bool_]
    target_visible_in_source: NDArray[np.bool_]
    source_landmarks: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)
    target_landmarks: Mapping[str, NDArray[np.float64]] = field(default_factory=dict)

    def to_dict(self) -> dict[str, NDArray[Any]]:
        """Plain arrays (landmarks as ``source_landmark_<name>`` / ``target_landmark_<name>``)."""
        out: dict[str, NDArray[Any]] = {
            f.name: np.asarray(getattr(self, f.name))
            for f in dataclasses.fields(self)
            if not f.name.endswith("_landmarks")
        }
        for side in ("source", "target"):
            for name, p in getattr(self, f"{side}_landmarks").items():
                out[f"{side}_landmark_{name}"] = np.asarray(p)
        return out

    def correspondence_error(self, predicted_source_in_target: ArrayLike) -> NDArray[np.float64]:
        """(n_source,) distance (mm) from predicted to true target positions (nan for outliers)."""
        p = as_points(predicted_source_in_target, "predicted_source_in_target")
        if len(p) != len(self.source_in_target):
            raise InputError(
                f"predicted has {len(p)} rows, the source scan has {len(self.source_in_target)} points"
            )
        return np.linalg.norm(p - self.source_in_target, axis=1)


def _apply(T: NDArray[np.float64], p: NDArray[np.float64]) -> NDArray[np.float64]:
    return p @ T[:3, :3].T + T[:3, 3]


def _visible(ri: RangeImage, points: NDArray[np.float64], tol: float = 1.5) -> NDArray[np.bool_]:
    """(n,) True where camera-frame ``points`` are what the range image saw: the depth of a pixel
    in the 3 x 3 block around the projection is within ``tol`` mm of the point's depth."""
    cam = ri.camera
    out = np.zeros(len(points), bool)
    ok = np.all(np.isfinite(points), axis=1) & (points[:, 2] > 0)
    p = points[ok]
    col = np.rint(cam.fx * p[:, 0] / p[:, 2] + cam.cx).astype(np.int64)
    row = np.rint(cam.fy * p[:, 1] / p[:, 2] + cam.cy).astype(np.int64)
    best = np.full(len(p), np.inf)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            r, c = row + dr, col + dc
            inside = (r >= 0) & (r < cam.height) & (c >= 0) & (c < cam.width)
            d = np.full(len(p), np.nan)
            d[inside] = ri.depth[r[inside], c[inside]]
            best = np.fmin(best, np.abs(d - p[:, 2]))
    out[np.flatnonzero(ok)] = best < tol
    return out


FaceInput = Expression | Mapping[str, float] | str | FaceMesh | ArrayLike | None


def scan_sequence(
    faces: list[FaceInput] | tuple[FaceInput, ...],
    triangles: ArrayLike | None = None,
    *,
    head_motion: tuple[float, float] | ArrayLike = (5.0, 10.0),
    rng: np.random.Generator | int | None = None,
    camera: Camera | None = None,
    T_camera_mesh: ArrayLike | None = None,
    head_centre: ArrayLike | None = None,
    colors: ArrayLike | None = None,
    landmarks: Mapping[str, int] | None = None,
    resolution: int = 240,
    noise: float = 0.15,
    outlier_fraction: float = 0.003,
    holes: int = 2,
    max_incidence: float | None = None,
) -> tuple[list[PointCloud], list[PairTruth]]:
    """Scan several expressions of one face, the head moving rigidly between scans.

    faces : expressions of the procedural face (:class:`Expression`, mapping,
        preset name, None) or :class:`FaceMesh` objects; or (V, 3) vertex arrays
        of a real mesh, all sharing ``triangles`` (Spacetime Faces, ICT-FaceKit in mm).
    head_motion : (degrees, mm): every scan after the first gets its own random
        motion away from the first scan's head pose (rotation up to ``degrees``
        about a random axis through the head centre, translation up to ``mm``);
        or a list of 4x4 camera-frame motions, one per later scan; or one 4x4
        when there are two faces. (0, 0) keeps the head still.
    T_camera_mesh : the first scan's head pose (default :func:`default_face_pose`
        for the procedural face, ``pose_in_front(vertices)`` for arrays, which
        faces ICT-FaceKit (y up) and Spacetime Faces (a capture frame) toward
        the camera; pass ``pose_in_front(v, roll=90)`` to stand Spacetime upright).
    head_centre : (3,) mesh-frame rotation centre (default: the face frame's
        origin for the procedural face; the first mesh's centroid pushed 80 mm
        away from the camera for arrays).
    landmarks : name -> vertex index for arrays (the procedural face has its own).
    noise, outlier_fraction, holes, max_incidence : as in :func:`scan`.

    All clouds are in the same fixed camera's frame. Returns ``(clouds, truths)``
    where ``truths[k]`` relates ``clouds[k]`` (source) to ``clouds[k + 1]`` (target).
    """
    gen = as_rng(rng)
    if not (noise >= 0 and math.isfinite(noise)):
        raise InputError(f"noise must be a finite std >= 0 (mm), got {noise}")
    if not (0.0 <= outlier_fraction <= 0.5):
        raise InputError(f"outlier_fraction must lie in [0, 0.5], got {outlier_fraction}")
    if len(faces) < 2:
        raise InputError(f"need at least two faces to scan, got {len(faces)}")

    def as_mesh(x: FaceInput) -> FaceMesh | None:
        if isinstance(x, FaceMesh):
            return x
        if x is None or isinstance(x, Expression | Mapping | str):
            return face_mesh(x, resolution=resolution)
        return None

    meshes = [as_mesh(f) for f in faces]
    procedural = [m is not None for m in meshes]
    if any(procedural) and not all(procedural):
        raise InputError("faces must all be procedural faces or all be vertex arrays")
    if all(procedural):
        tri = meshes[0].triangles
        for m in meshes[1:]:
            if m.triangles.shape != tri.shape or not np.array_equal(m.triangles, tri):
                raise InputError("the FaceMesh objects have different topology (resolution)")
        Vs = [m.vertices for m in meshes]
        col = meshes[0].colors if colors is None else colors
        lm = dict(meshes[0].landmarks) if landmarks is None else dict(landmarks)
        P = (
            default_face_pose()
            if T_camera_mesh is None
            else _as_transform(T_camera_mesh, "T_camera_mesh")
        )
        centre_mesh = np.zeros(3) if head_centre is None else np.asarray(head_centre, float)
        centre = _apply(P, centre_mesh[None])[0]
    else:
        if triangles is None:
            raise InputError("scanning vertex arrays needs their shared triangles")
        Vs = [as_points(f, f"vertices of face {k}") for k, f in enumerate(faces)]
        for k, V in enumerate(Vs[1:], 1):
            if V.shape != Vs[0].shape:
                raise InputError(f"face {k} has vertices {V.shape}, face 0 has {Vs[0].shape}")
        tri = _as_triangles(triangles, len(Vs[0]))
        col = colors
        lm = {} if landmarks is None else dict(landmarks)
        P = (
            pose_in_front(Vs[0])
            if T_camera_mesh is None
            else _as_transform(T_camera_mesh, "T_camera_mesh")
        )
        if head_centre is None:
            centre = _apply(P, Vs[0].mean(axis=0)[None])[0]
            centre = centre + 80.0 * centre / np.linalg.norm(centre)
        else:
            centre = _apply(P, np.asarray(head_centre, float)[None])[0]
    n_later = len(faces) - 1
    hm = np.asarray(head_motion, dtype=np.float64)
    if hm.shape == (2,):
        motions = [
            head_motion_transform(float(hm[0]), float(hm[1]), centre, gen) for _ in range(n_later)
        ]
    elif hm.shape == (4, 4) and n_later == 1:
        motions = [hm]
    elif hm.shape == (n_later, 4, 4):
        motions = list(hm)
    else:
        raise InputError(
            f"head_motion must be (degrees, mm), or {n_later} 4x4 transform(s), got shape {hm.shape}"
        )
    Ms = [np.eye(4), *(_as_transform(M, "head_motion") for M in motions)]
    clouds, images, cams = [], [], []
    for V, M in zip(Vs, Ms, strict=True):
        cloud, ri = _scan(
            V, tri, col, M @ P, camera, noise, outlier_fraction, int(holes), gen, max_incidence
        )
        clouds.append(cloud)
        images.append(ri)
        cams.append(_apply(M @ P, V))
    truths = []
    for k in range(n_later):
        src, tgt = clouds[k], clouds[k + 1]
        Vs_cam, Vt_cam = cams[k], cams[k + 1]
        M = Ms[k + 1] @ np.linalg.inv(Ms[k])
        s_in_t = surface_points(
            Vt_cam, tri, src.attributes["face_index"], src.attributes["barycentric"]
        )
        t_in_s = surface_points(
            Vs_cam, tri, tgt.attributes["face_index"], tgt.attributes["barycentric"]
        )
        truths.append(
            PairTruth(
                T_target_source=M,
                T_source_target=np.linalg.inv(M),
                source_in_target=s_in_t,
                target_in_source=t_in_s,
                source_vertices=Vs_cam,
                target_vertices=Vt_cam,
                triangles=tri,
                source_visible_in_target=_visible(images[k + 1], s_in_t),
                target_visible_in_source=_visible(images[k], t_in_s),
                source_landmarks={n: Vs_cam[i].copy() for n, i in lm.items()},
                target_landmarks={n: Vt_cam[i].copy() for n, i in lm.items()},
            )
        )
    return clouds, truths


def scan_pair(
    source: FaceInput,
    target: FaceInput,
    triangles: ArrayLike | None = None,
    *,
    head_motion: tuple[float, float] | ArrayLike = (5.0, 10.0),
    rng: np.random.Generator | int | None = None,
    camera: Camera | None = None,
    T_camera_mesh: ArrayLike | None = None,
    head_centre: ArrayLike | None = None,
    colors: ArrayLike | None = None,
    landmarks: Mapping[str, int] | None = None,
    resolution: int = 240,
    noise: float = 0.15,
    outlier_fraction: float = 0.003,
    holes: int = 2,
    max_incidence: float | None = None,
) -> tuple[PointCloud, PointCloud, PairTruth]:
    """Scan two expressions of one face, the head moved rigidly between them.

    source, target : as the faces of :func:`scan_sequence` (procedural
        expressions or FaceMesh objects, or two vertex arrays with ``triangles``).
    head_motion : (degrees, mm) for a random motion (rotation up to ``degrees``
        about a random axis through the head centre, translation up to ``mm``),
        or a 4x4 ``T_target_source`` in the camera frame.
    T_camera_mesh : the source's pose; the target is at ``T_target_source @ T_camera_mesh``.
    The other options are those of :func:`scan_sequence` and :func:`scan`.

    Both clouds are in the same fixed camera's frame. Returns
    ``(source_cloud, target_cloud, truth)``; swap the roles with
    ``truth.target_in_source`` and ``truth.T_source_target``.
    """
    clouds, truths = scan_sequence(
        [source, target],
        triangles,
        head_motion=head_motion,
        rng=rng,
        camera=camera,
        T_camera_mesh=T_camera_mesh,
        head_centre=head_centre,
        colors=colors,
        landmarks=landmarks,
        resolution=resolution,
        noise=noise,
        outlier_fraction=outlier_fraction,
        holes=holes,
        max_incidence=max_incidence,
    )
    return clouds[0], clouds[1], truths[0]


# ---------------------------------------------------------------------------------
# the shared real meshes
# ---------------------------------------------------------------------------------


def load_mesh_ply(path: str | PathLike[str]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(vertices (V, 3) float64, triangles (F, 3) int64) of a triangle-mesh PLY (e.g. Spacetime Faces, mm)."""
    from plyfile import PlyData

    try:
        ply = PlyData.read(str(path))
        v = ply["vertex"]
        V = np.column_stack([np.asarray(v[k], dtype=np.float64) for k in ("x", "y", "z")])
        faces = ply["face"].data
        name = "vertex_indices" if "vertex_indices" in faces.dtype.names else "vertex_index"
        F = np.vstack(faces[name]).astype(np.int64)
    except (OSError, KeyError, ValueError) as exc:
        raise FormatError(f"not a readable triangle-mesh PLY ({exc})", path) from exc
    if F.ndim != 2 or F.shape[1] != 3:
        raise FormatError(f"faces must be triangles, got {F.shape[1:]} indices per face", path)
    return V, F


def load_ict(
    path: str | PathLike[str], expression: str | int | None = None
) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """(vertices in mm, triangles) of the ICT-FaceKit face region npz, neutral or one expression.

    The file is in cm (scaled by 10 here), y up, the face looking toward +z:
    place it with ``pose_in_front(vertices, frame="y_up")``. ``expression`` is
    a name from the file's ``expression_names`` or an index.
    """
    try:
        with np.load(path) as d:
            tri = d["triangles"].astype(np.int64)
            if expression is None:
                V = d["neutral"]
            else:
                names = [str(n) for n in d["expression_names"]]
                if isinstance(expression, str):
                    if expression not in names:
                        raise InputError(
                            f"expression {expression!r} not in expression_names {names}", path
                        )
                    expression = names.index(expression)
                V = d["expressions"][int(expression)]
    except (OSError, KeyError, ValueError) as exc:
        raise FormatError(f"not an ICT face-region npz ({exc})", path) from exc
    return 10.0 * np.asarray(V, dtype=np.float64), tri
