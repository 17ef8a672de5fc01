"""The procedural face: expression controls, the mesh, and how an expression moves its vertices.

:func:`face_mesh` returns a :class:`FaceMesh` in the face frame (mm; x toward
the subject's left, y up, z toward the viewer) whose topology depends only on
the resolution (:mod:`facecloud.synthetic.topology`): vertex ``i`` is the same
skin point in every :class:`Expression`, the ground-truth correspondence.
"""

from __future__ import annotations

import dataclasses
import math
import numbers
from collections.abc import Mapping
from dataclasses import dataclass, field
from types import MappingProxyType

import numpy as np
from numpy.typing import NDArray

from facecloud.errors import InputError
from facecloud.synthetic.shape import (
    HINGE_YZ,
    HW_EYE,
    JAW_MAX_DEG,
    X_EYE,
    X_MOUTH,
    Y_EYE,
    Y_MOUTH,
    gauss,
    gauss_pair,
    lip_envelope,
    nasolabial,
    skull,
    smoothstep,
    soft_tissue,
)
from facecloud.synthetic.topology import face_topology, readonly


@dataclass(frozen=True)
class Expression:
    """Expression controls, each in [0, 1] (0 = neutral).

    Attributes
    ----------
    smile : float
        Mouth corners up and outward, cheeks raised, lower lids squint.
    jaw_open : float
        The jaw rotates about its hinge by up to 20 degrees; the lips separate and the inner
        mouth (teeth, tongue, dark cavity) shows.
    brow_raise : float
        Brows and forehead skin up, forehead wrinkles, eyes wider.
    eye_close : float
        Eyelids close (1 = shut).
    pucker : float
        Lips forward and toward the centre.
    frown : float
        Inner brows down and together, mouth corners down.

    Raises
    ------
    InputError
        A control that is not a number in [0, 1].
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
        """An Expression from any of the forms the API and CLI accept.

        Parameters
        ----------
        value : Expression, mapping, str or None
            An Expression (returned as it is), a mapping of controls, a preset name from
            :data:`EXPRESSIONS`, a text like ``"smile=0.5,jaw_open=0.3"``, or None (neutral).

        Returns
        -------
        Expression

        Raises
        ------
        InputError
            An unknown preset or control, malformed text, a value out of [0, 1], another type.
        """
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
    """A triangle mesh of the procedural face, in the face frame (mm, y up, z toward the viewer).

    Attributes
    ----------
    vertices : (V, 3) float64
        mm, face frame.
    triangles : (F, 3) int64
        Counter-clockwise seen from outside (normals point out).
    colors : (V, 3) float64
        In [0, 1] (skin, red lips, dark brows, eyes, dark mouth).
    landmarks : mapping of str -> int
        Vertex indices: ``eye_{left,right}_{inner,outer}`` (the ends of the eye slits),
        ``mouth_{left,right}`` (the ends of the mouth slit), ``nose_tip``, ``chin`` (its most
        forward point, not the lowest), and ``forehead``, ``nose_bridge``, ``upper_lip``,
        ``lower_lip`` on the midline, ``lip_upper_inner`` / ``lip_lower_inner`` the two edges
        of the mouth slit there. Left/right are the subject's (left = +x).
    part : (V,) int8
        0 skin, 1 eyeball, 2 inner mouth (teeth, tongue, cavity).
    expression : Expression
        The controls that made it.

    Notes
    -----
    ``triangles``, ``colors``, ``landmarks`` and ``part`` are the same for every expression at
    a given resolution; only ``vertices`` change.
    """

    vertices: NDArray[np.float64]
    triangles: NDArray[np.int64]
    colors: NDArray[np.float64]
    landmarks: Mapping[str, int]
    part: NDArray[np.int8]
    expression: Expression = field(default_factory=Expression)

    def landmark_positions(self) -> dict[str, NDArray[np.float64]]:
        """dict of str -> (3,) float64: each landmark's position in the face frame (mm), copies."""
        return {k: self.vertices[i].copy() for k, i in self.landmarks.items()}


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
    c_left = gauss(x0, y0, X_MOUTH, Y_MOUTH, 11.0, 10.0)
    c_right = gauss(x0, y0, -X_MOUTH, Y_MOUTH, 11.0, 10.0)
    corners = c_left + c_right
    if e.smile:
        s = e.smile
        dx += 5.5 * s * (c_left - c_right)
        dy += 5.0 * s * corners + 3.0 * s * gauss_pair(x0, y0, 38.0, -25.0, 16.0, 14.0)
        dz += 3.5 * s * gauss_pair(x0, y0, 36.0, -30.0, 13.0, 11.0) - 2.0 * s * nasolabial(x0, y0)
        dz += 1.0 * s * gauss_pair(x0, y0, 30.0, 2.0, 10.0, 5.0)  # cheeks push the lower lids
    if e.brow_raise:
        b = e.brow_raise
        above = smoothstep(Y_EYE + 6.0, Y_EYE + 14.0, y0)
        lift = np.clip(gauss_pair(x0, y0, 28.0, 30.0, 26.0, 16.0), 0.0, 1.0) * above
        dy += 7.0 * b * lift
        band = (
            smoothstep(40.0, 46.0, y0)
            * smoothstep(80.0, 68.0, y0)
            * smoothstep(50.0, 30.0, np.abs(x0))
        )
        dz += 0.35 * b * band * np.sin((y0 - 40.0) * 2.0 * np.pi / 8.0)
    if e.frown:
        f = e.frown
        above = smoothstep(Y_EYE + 6.0, Y_EYE + 14.0, y0)
        i_left = gauss(x0, y0, 18.0, 28.0, 11.0, 9.0) * above
        i_right = gauss(x0, y0, -18.0, 28.0, 11.0, 9.0) * above
        dx -= 3.0 * f * (i_left - i_right)
        dy -= 3.0 * f * (i_left + i_right)
        dz -= 0.8 * f * gauss_pair(x0, y0, 5.0, 28.0, 1.8, 6.0)
        dz += 1.2 * f * gauss(x0, y0, 0.0, 26.0, 8.0, 5.0)
        dy -= 4.0 * f * corners
    if e.pucker:
        p = e.pucker
        mouth = gauss(x0, y0, 0.0, Y_MOUTH, 20.0, 14.0)
        dx -= 0.35 * p * x0 * mouth
        dz += 6.0 * p * lip_envelope(x0) * np.exp(-0.5 * ((y0 - Y_MOUTH) / 8.0) ** 2)
    return dx, dy, dz


def _jaw_weight(x0, y0, side):
    """How much of the jaw rotation each skin point takes: 1 on the chin and lower lip, 0 above
    the mouth. Toward the corners the lower lip takes less (the opening tapers to the corners);
    beyond them the weight passes 1 -> 0.5 -> 0 across the mouth line over a band that widens
    toward the ears, so the cheeks stretch smoothly (C1)."""
    d = Y_MOUTH - y0  # > 0 below the mouth line
    q = smoothstep(X_MOUTH - 16.0, X_MOUTH, np.abs(x0))
    band = 9.0 + 0.9 * np.clip(np.abs(x0) - X_MOUTH + 3.0, 0.0, None)
    t = np.clip(np.abs(d) / band, 0.0, 1.0)
    e = (1.0 - t) ** 3
    below = (d > 0) | ((d == 0) & (side < 0))
    return np.where(below, 1.0 - 0.5 * q * e, 0.5 * q * e)


def _rotate_jaw(
    p: NDArray[np.float64], w: NDArray[np.float64], theta: float
) -> NDArray[np.float64]:
    """(n, 3) points ``p`` each rotated by ``w * theta`` radians (w (n,) weights) about the jaw
    hinge, the x-parallel axis through ``HINGE_YZ``; ``p`` itself when ``theta`` is 0."""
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

    Parameters
    ----------
    expression : Expression, mapping, str or None
        As for :meth:`Expression.of` (None: neutral).
    resolution : int
        Rows of the skin grid over the face's 188 mm height (240 gives a ~0.8 mm grid, ~51k
        vertices, ~99k triangles).

    Returns
    -------
    FaceMesh
        ~188 mm tall (hairline to below the chin) and ~136 mm wide. Topology, colours and
        landmarks depend only on ``resolution``: vertex i is the same skin point in every
        expression. The mouth and eyes are slits in the skin grid (duplicated vertices), so
        ``jaw_open`` separates the lips and shows an inner mouth that the closed lips hide,
        and ``eye_close`` slides the lids over the eyeballs.

    Raises
    ------
    InputError
        As for :meth:`Expression.of`.
    """
    e = Expression.of(expression)
    topo = face_topology(int(resolution))
    x0, y0, side = topo.x0, topo.y0, topo.side
    y1 = _lid_opening(x0, y0, side, e)
    dx, dy, dz = _expression_field(x0, y0, e)
    x2, y2 = x0 + dx, y1 + dy
    z2 = skull(x2, y2) + soft_tissue(x0, y0) + dz
    skin = np.column_stack([x2, y2, z2])
    theta = math.radians(JAW_MAX_DEG) * e.jaw_open
    skin = _rotate_jaw(skin, _jaw_weight(x0, y0, side), theta)
    extra = _rotate_jaw(topo.extra_rest, topo.extra_jaw, theta)
    vertices = np.concatenate([skin, extra])
    return FaceMesh(
        vertices=readonly(vertices),
        triangles=topo.triangles,
        colors=topo.colors,
        landmarks=topo.landmarks,
        part=topo.part,
        expression=e,
    )
