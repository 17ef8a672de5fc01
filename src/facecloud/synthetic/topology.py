"""The procedural face's topology: one triangle mesh per resolution, shared by every expression.

:func:`face_topology` builds (and caches) what does not change with the
expression: the skin grid's material coordinates with the mouth and eye slits
cut into it, the eyeballs and the inner mouth (teeth, tongue, dark cavity) at
rest, the triangles, the colours, the part labels and the landmark indices.
:func:`~facecloud.synthetic.face_mesh` moves the vertices for an expression.

Vertex order: the skin grid row by row (bottom to top, left to right), then
the slits' lower copies (mouth, then eyes), then the extra patches (right
eyeball, left eyeball, upper teeth, lower teeth, tongue, cavity), each a grid.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from facecloud.errors import InputError
from facecloud.synthetic.shape import (
    EYE_AXES,
    HW_EYE,
    X_EYE,
    X_MOUTH,
    Y_BOT,
    Y_CHIN,
    Y_EYE,
    Y_FOREHEAD,
    Y_MOUTH,
    Y_TOP,
    Z_EYE,
    gauss_pair,
    half_width,
    skull,
    smoothstep,
    soft_tissue,
)

PART_SKIN, PART_EYEBALL, PART_INNER_MOUTH = 0, 1, 2
"""Values of :attr:`FaceMesh.part <facecloud.synthetic.FaceMesh.part>`."""


@dataclass(frozen=True, eq=False)
class Topology:
    """What every mesh of one resolution shares (all arrays read-only).

    Attributes
    ----------
    x0, y0 : (S,) float64
        Skin material coordinates (mm, face frame): the rest shape with closed lids and a
        closed mouth.
    side : (S,) int8
        +1 for the upper copy of a vertex on a slit row, -1 for the lower copy, 0 otherwise.
    extra_rest : (E, 3) float64
        Rest positions of the eyeballs and the inner mouth (mm, face frame).
    extra_jaw : (E,) float64
        Jaw weight of the extra vertices (0 or 1).
    triangles : (F, 3) int64
        Over the S + E vertices.
    colors : (S + E, 3) float64
        In [0, 1].
    part : (S + E,) int8
        :data:`PART_SKIN`, :data:`PART_EYEBALL` or :data:`PART_INNER_MOUTH`.
    landmarks : mapping of str -> int
        Vertex indices (see :class:`~facecloud.synthetic.FaceMesh`).
    row_step : float
        The skin grid's row spacing (mm).
    """

    x0: NDArray[np.float64]
    y0: NDArray[np.float64]
    side: NDArray[np.int8]
    extra_rest: NDArray[np.float64]
    extra_jaw: NDArray[np.float64]
    triangles: NDArray[np.int64]
    colors: NDArray[np.float64]
    part: NDArray[np.int8]
    landmarks: Mapping[str, int]
    row_step: float


def readonly(a: NDArray[Any]) -> NDArray[Any]:
    """``a`` itself (any ndarray), made read-only (it is cached or shared); returns it."""
    a.flags.writeable = False
    return a


def grid_triangles(rows: int, cols: int, offset: int = 0) -> NDArray[np.int64]:
    """Triangles of a row-major vertex grid.

    Parameters
    ----------
    rows, cols : int
        Grid size (>= 2 each for any triangle).
    offset : int
        Index of the grid's first vertex.

    Returns
    -------
    (2 (rows - 1) (cols - 1), 3) int64
        All upper-left halves of the quads, then all lower-right halves.
    """
    i, j = np.meshgrid(np.arange(rows - 1), np.arange(cols - 1), indexing="ij")
    a = (i * cols + j).ravel() + offset
    b, c = a + 1, a + cols
    d = c + 1
    return np.concatenate([np.column_stack([a, b, c]), np.column_stack([b, d, c])])


@functools.lru_cache(maxsize=8)
def face_topology(resolution: int) -> Topology:
    """The shared topology of the procedural face (cached).

    Parameters
    ----------
    resolution : int
        Skin grid rows, in [40, 2000].

    Returns
    -------
    Topology

    Raises
    ------
    InputError
        ``resolution`` not an integer in [40, 2000].
    """
    if not (isinstance(resolution, int | np.integer) and 40 <= resolution <= 2000):
        raise InputError(
            f"resolution must be an integer number of grid rows in [40, 2000], got {resolution!r}"
        )
    ys, h = _row_heights(resolution)
    X, Y = _skin_grid(ys, h)
    rows, cols = X.shape
    r_mouth = int(np.argmin(np.abs(ys - Y_MOUTH)))
    r_eye = int(np.argmin(np.abs(ys - Y_EYE)))
    lm = _landmarks(X, Y, ys, r_mouth, r_eye)
    skin = _Skin(
        X.ravel().copy(), Y.ravel().copy(), np.zeros(X.size, np.int8), grid_triangles(rows, cols)
    )
    skin = _cut_slit(skin, rows, cols, r_mouth, np.abs(X[r_mouth]) < X_MOUTH)
    skin = _cut_slit(skin, rows, cols, r_eye, np.abs(np.abs(X[r_eye]) - X_EYE) < HW_EYE)
    x0, y0 = skin.x0, skin.y0
    n_skin = len(x0)
    parts = [np.zeros(n_skin, np.int8)]
    tri_list = [skin.triangles]
    rest_list, jaw_list, color_list = [], [], [skin_colors(x0, y0)]
    offset = n_skin
    for p, col, jaw, part in [*_eyeballs(resolution), *_inner_mouth(resolution)]:
        r, c = p.shape[:2]
        rest_list.append(p.reshape(-1, 3))
        color_list.append(col.reshape(-1, 3))
        jaw_list.append(np.full(r * c, jaw))
        parts.append(np.full(r * c, part, np.int8))
        tri_list.append(grid_triangles(r, c, offset))
        offset += r * c
    # cached and shared by every mesh of this resolution: read-only
    return Topology(
        x0=readonly(x0),
        y0=readonly(y0),
        side=readonly(skin.side),
        extra_rest=readonly(np.concatenate(rest_list)),
        extra_jaw=readonly(np.concatenate(jaw_list)),
        triangles=readonly(np.concatenate(tri_list).astype(np.int64)),
        colors=readonly(np.clip(np.concatenate(color_list), 0.0, 1.0)),
        part=readonly(np.concatenate(parts)),
        landmarks=MappingProxyType(lm),
        row_step=h,
    )


def _row_heights(resolution: int) -> tuple[NDArray[np.float64], float]:
    """(R,) skin grid row heights (mm, bottom to top) and their spacing: about ``resolution``
    rows over ``Y_BOT`` .. ``Y_TOP``, uniform in y, with the mouth and eye slit rows landing
    exactly on ``Y_MOUTH`` and ``Y_EYE``."""
    target = (Y_TOP - Y_BOT) / (resolution - 1)
    n_between = max(2, round((Y_EYE - Y_MOUTH) / target))
    h = (Y_EYE - Y_MOUTH) / n_between
    k_lo = math.floor((Y_BOT - Y_MOUTH) / h + 1e-9)
    k_hi = math.ceil((Y_TOP - Y_MOUTH) / h - 1e-9)
    ys = Y_MOUTH + h * np.arange(k_lo, k_hi + 1)
    ys[-k_lo] = Y_MOUTH  # exactly: the lids and the jaw test y0 == Y_EYE / Y_MOUTH
    ys[n_between - k_lo] = Y_EYE
    return ys, h


def _skin_grid(
    ys: NDArray[np.float64], h: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(X, Y), each (R, C): the skin grid's material coordinates (mm). Each row spans the face
    outline at its height (:func:`half_width`) with C odd columns (one at x = 0), about ``h``
    apart at the widest row."""
    cols = 2 * round(0.5 * (2 * 68.0 / h)) + 1  # odd: a centre column at x = 0
    u = np.linspace(-1.0, 1.0, cols)
    Y, U = np.meshgrid(ys, u, indexing="ij")
    X = U * half_width(Y)
    return X, Y


class _Skin(NamedTuple):
    """The skin mesh while the slits are cut: (S,) material coordinates, side, (F, 3) triangles."""

    x0: NDArray[np.float64]
    y0: NDArray[np.float64]
    side: NDArray[np.int8]
    triangles: NDArray[np.int64]


def _cut_slit(skin: _Skin, rows: int, cols: int, row: int, in_slit: NDArray[np.bool_]) -> _Skin:
    """Cut a slit along grid row ``row`` where ``in_slit`` (C,) is True.

    Each vertex there gets a lower copy appended (``side`` -1; the original
    becomes the upper copy, ``side`` +1) and the triangles of the quads below
    the row switch to the lower copies, so the two lips (or lids) can part.
    ``rows`` x ``cols`` is the skin grid; vertices beyond it (earlier copies)
    are left alone. ``skin.side`` and ``skin.triangles`` are updated in place.
    """
    x0, y0, side, tris = skin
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
    return _Skin(x0, y0, side, tris)


def _landmarks(
    X: NDArray[np.float64],
    Y: NDArray[np.float64],
    ys: NDArray[np.float64],
    r_mouth: int,
    r_eye: int,
) -> dict[str, int]:
    """name -> vertex index of the landmarks (see :class:`~facecloud.synthetic.FaceMesh`), from
    the (R, C) skin grid before the slits are cut; ``lip_lower_inner`` is the mouth slit's
    lower copy of the midline vertex, which :func:`_cut_slit` appends after the grid."""
    rows, cols = X.shape
    xm = X[r_mouth]
    # the slit's two copies of the mid-line vertex: the upper lip's inner edge and the lower's
    in_mouth = np.abs(xm) < X_MOUTH
    lip_lower_inner = rows * cols + int(np.searchsorted(np.flatnonzero(in_mouth), cols // 2))
    xe = X[r_eye]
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

    zc = skull(X[:, centre], Y[:, centre]) + soft_tissue(X[:, centre], Y[:, centre])
    window = (ys > -35) & (ys < -10)
    lm["nose_tip"] = int(np.flatnonzero(window)[np.argmax(zc[window])] * cols + centre)
    lm["chin"] = at_centre(Y_CHIN)
    lm["forehead"] = at_centre(Y_FOREHEAD)
    lm["nose_bridge"] = at_centre(Y_EYE + 4.0)
    lm["upper_lip"] = at_centre(Y_MOUTH + 5.0)
    lm["lower_lip"] = at_centre(Y_MOUTH - 5.0)
    lm["lip_upper_inner"] = r_mouth * cols + centre
    lm["lip_lower_inner"] = lip_lower_inner
    return {k: int(v) for k, v in lm.items()}


_Patch = tuple[NDArray[np.float64], NDArray[np.float64], float, int]
"""An extra surface: (r, c, 3) rest positions of a vertex grid, (r, c, 3) colours, jaw
weight, part."""


def _eyeballs(resolution: int) -> list[_Patch]:
    """The right and left eyeballs: ellipsoid caps (``EYE_AXES`` about (+-X_EYE, Y_EYE, Z_EYE)),
    parametrised by angles so the grid stays even, white with a brown iris and a black pupil."""
    ne = max(12, resolution // 5)
    ang = np.radians(np.linspace(-78.0, 78.0, ne))
    A, B = np.meshgrid(ang, ang, indexing="ij")  # A: vertical, B: horizontal
    d = np.stack([np.tan(B), np.tan(A), np.ones_like(A)], axis=-1)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    patches = []
    for sx in (-1.0, 1.0):
        p = d * np.asarray(EYE_AXES) + np.array([sx * X_EYE, Y_EYE, Z_EYE])
        off_axis = np.degrees(np.arccos(np.clip(d[..., 2], -1, 1)))
        col = np.empty(p.shape)
        col[:] = (0.93, 0.92, 0.88)
        iris = smoothstep(27.0, 25.0, off_axis)[..., None]
        pupil = smoothstep(11.0, 9.5, off_axis)[..., None]
        col = col * (1 - iris) + np.array([0.30, 0.20, 0.12]) * iris
        col = col * (1 - pupil) + np.array([0.03, 0.03, 0.03]) * pupil
        patches.append((p, col, 0.0, PART_EYEBALL))
    return patches


def _inner_mouth(resolution: int) -> list[_Patch]:
    """Surfaces behind the closed lips, seen only when the jaw opens: upper teeth, lower teeth
    and tongue (the last two move with the jaw), and the dark cavity."""

    def behind_skin(xs, ys_, depth):
        return skull(xs, ys_) + soft_tissue(xs, ys_) - depth

    nm = max(8, resolution // 16)
    nw = max(16, resolution // 4)

    def strip(x_half, y_lo, y_hi, depth, arch, nr, nc):
        yy, xx = np.meshgrid(
            np.linspace(y_lo, y_hi, nr), np.linspace(-x_half, x_half, nc), indexing="ij"
        )
        zz = behind_skin(xx, yy, depth) - arch * (xx / x_half) ** 2
        return np.stack([xx, yy, zz], axis=-1)

    patches = []
    teeth = np.array([0.93, 0.90, 0.80])
    p = strip(19.0, Y_MOUTH - 1.5, Y_MOUTH + 7.0, 5.0, 4.0, nm, nw)
    patches.append((p, np.broadcast_to(teeth, p.shape), 0.0, PART_INNER_MOUTH))
    p = strip(18.0, Y_MOUTH - 8.0, Y_MOUTH + 0.5, 6.0, 4.0, nm, nw)
    patches.append((p, np.broadcast_to(teeth * 0.95, p.shape), 1.0, PART_INNER_MOUTH))
    p = strip(21.0, Y_MOUTH - 16.0, Y_MOUTH - 3.0, 13.0, 5.0, nm, nw)
    patches.append(
        (p, np.broadcast_to(np.array([0.62, 0.26, 0.28]), p.shape), 1.0, PART_INNER_MOUTH)
    )
    # the dark cavity: deep in the middle, curving forward to the cheeks' inside at the sides
    yy, xx = np.meshgrid(
        np.linspace(Y_MOUTH - 28.0, Y_MOUTH + 9.0, 2 * nm), np.linspace(-34, 34, nw), indexing="ij"
    )
    zz = np.minimum(35.0 + 40.0 * (xx / 34.0) ** 4, behind_skin(xx, yy, 9.0))
    p = np.stack([xx, yy, zz], axis=-1)
    patches.append(
        (p, np.broadcast_to(np.array([0.10, 0.025, 0.025]), p.shape), 0.0, PART_INNER_MOUTH)
    )
    return patches


def skin_colors(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Colours of the skin at material points.

    Parameters
    ----------
    x, y : (S,) float64
        Material coordinates (mm, face frame).

    Returns
    -------
    (S, 3) float64
        Unclipped, about [0, 1]: skin tone with a slight low-frequency variation and blush,
        red lips, dark brows, lash lines along the eye slits, dark nostrils.
    """
    base = np.array([0.86, 0.67, 0.56])
    # slight, deterministic low-frequency variation
    var = 0.025 * np.sin(0.11 * x + 0.07 * y + 1.3) + 0.02 * np.sin(0.05 * x - 0.13 * y + 0.4)
    col = base[None, :] * (1.0 + var)[:, None]
    blush = gauss_pair(x, y, 40.0, -22.0, 14.0, 11.0)[:, None]
    col = col + blush * np.array([0.04, -0.04, -0.03])
    # lips: vermilion between the borders above and below the mouth line
    ex = smoothstep(X_MOUTH + 1.0, X_MOUTH - 2.0, np.abs(x))
    top = (
        Y_MOUTH
        + 7.0
        + 1.2 * np.exp(-0.5 * ((np.abs(x) - 5.0) / 3.0) ** 2)
        - 3.0 * (x / X_MOUTH) ** 2
    )
    bot = Y_MOUTH - 9.5 + 4.0 * (x / X_MOUTH) ** 2
    lips = ex * smoothstep(top + 0.6, top - 0.6, y) * smoothstep(bot - 0.6, bot + 0.6, y)
    col = col * (1 - lips[:, None]) + np.array([0.72, 0.35, 0.37]) * lips[:, None]
    # brows: an arched dark band above each eye
    ax_ = np.abs(x)
    arch = 28.0 + 3.5 * np.exp(-0.5 * ((ax_ - 33.0) / 10.0) ** 2) - 0.04 * (ax_ - 33.0)
    thick = 3.2 - 1.8 * smoothstep(30.0, 50.0, ax_)
    brow = smoothstep(thick + 0.8, thick - 0.8, np.abs(y - arch)) * smoothstep(11.0, 19.0, ax_)
    brow = brow * smoothstep(52.0, 47.0, ax_)
    col = col * (1 - 0.85 * brow[:, None]) + 0.85 * brow[:, None] * np.array([0.25, 0.18, 0.13])
    # lash lines along the eye slits, nostrils
    lash = smoothstep(HW_EYE, HW_EYE - 2.0, np.abs(ax_ - X_EYE)) * smoothstep(
        1.6, 0.4, np.abs(y - Y_EYE)
    )
    col = col * (1 - 0.8 * lash[:, None]) + 0.8 * lash[:, None] * np.array([0.15, 0.1, 0.08])
    nostril = np.clip(1.3 * gauss_pair(x, y, 6.5, -33.0, 2.6, 1.8), 0.0, 1.0)
    col = col * (1 - nostril[:, None]) + nostril[:, None] * np.array([0.3, 0.16, 0.14])
    return col
