"""The procedural face's layout and its smooth fields over the material plane (mm, face frame).

The face frame: millimetres, origin at the head centre, x toward the image
right (the subject's LEFT), y up, z out of the face toward the viewer.

Layout constants (mm): ``Y_TOP`` / ``Y_BOT`` the hairline and below the chin;
``Y_EYE`` the eye slits' row, ``X_EYE`` each eye centre's ``|x|``, ``HW_EYE``
a slit's half-width; ``Y_MOUTH`` the mouth slit's row, ``X_MOUTH`` its corners'
``|x|``; ``Y_NOSE_TIP``, ``Y_CHIN``, ``Y_FOREHEAD`` midline heights;
``EYE_AXES`` the eyeball ellipsoid's semi-axes, centred at depth ``Z_EYE``;
``LID_THICKNESS``; ``HINGE_YZ`` the jaw hinge axis (parallel to x) and
``JAW_MAX_DEG`` its largest rotation; ``FACE_CENTRE`` the neutral vertex
centroid, roughly, which :func:`~facecloud.synthetic.default_face_pose` puts
on the optical axis.

The fields take material coordinates ``x, y`` (arrays of one shape, mm) and
return arrays of that shape: :func:`skull` the depth z of the hard surface,
:func:`soft_tissue` the depth the skin adds on top, :func:`half_width` the
outline, and the building blocks :func:`smoothstep`, :func:`gauss`,
:func:`gauss_pair`, :func:`lip_envelope`, :func:`nasolabial`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

# Face layout (face frame, mm). Thirds: hairline -> brow -> nose base -> chin.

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


def smoothstep(e0: float, e1: float, x: NDArray[np.float64]) -> NDArray[np.float64]:
    """The cubic step ``3t^2 - 2t^3`` of ``t = (x - e0) / (e1 - e0)`` clipped to [0, 1].

    Parameters
    ----------
    e0, e1 : float
        Where the step starts (0) and ends (1); ``e1 < e0`` gives a falling step.
    x : array

    Returns
    -------
    array of x's shape, float64 in [0, 1]
    """
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def gauss(
    x: NDArray[np.float64], y: NDArray[np.float64], cx: float, cy: float, sx: float, sy: float
):
    """Unit-height 2-d Gaussian at (cx, cy) with standard deviations (sx, sy), mm.

    Parameters
    ----------
    x, y : arrays of one shape
        Material coordinates (mm, face frame).
    cx, cy, sx, sy : float

    Returns
    -------
    array of that shape, float64 in (0, 1]
    """
    return np.exp(-0.5 * (((x - cx) / sx) ** 2 + ((y - cy) / sy) ** 2))


def gauss_pair(x, y, cx, cy, sx, sy):
    """Symmetric pair of :func:`gauss` bumps at (+-cx, cy); same arguments, same shape out
    (float64 in (0, 2]).
    """
    return gauss(x, y, cx, cy, sx, sy) + gauss(x, y, -cx, cy, sx, sy)


def half_width(y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Half-width of the face outline at height ``y``: forehead, temples, jaw to chin.

    Parameters
    ----------
    y : array_like
        Material height (mm, face frame).

    Returns
    -------
    array of y's shape, float64
        mm.
    """
    y = np.asarray(y, dtype=np.float64)
    top = 68.0 * np.sqrt(np.clip(1.0 - ((y - 40.0) / 75.0) ** 2, 0.0, None))
    bottom = 24.0 + 44.0 * np.sin(0.5 * np.pi * np.clip((y - Y_BOT) / 70.0, 0.0, 1.0))
    return np.where(y > 40.0, top, np.where(y < Y_BOT + 70.0, bottom, 68.0))


def skull(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Depth of the hard, non-moving face surface: head form, brow ridge, sockets, nose,
    cheekbones, chin bone, and the closed eyelids lying on the eyeballs.

    Parameters
    ----------
    x, y : arrays of one shape
        Material coordinates (mm, face frame).

    Returns
    -------
    array of that shape, float64
        z, mm, face frame.
    """
    yt = np.clip((y - 30.0) / 58.0, 0.0, None)
    yb = np.clip((30.0 - y) / 130.0, 0.0, None)
    c = 92.0 - 26.0 * yt**2 - 12.0 * yb**2
    a = 1.08 * half_width(np.clip(y, Y_BOT, Y_TOP)) + 4.0
    z = c * np.sqrt(np.clip(1.0 - (x / a) ** 2, 1e-4, None))
    z = z - 12.0 * gauss_pair(x, y, X_EYE, Y_EYE, 15.0, 11.0)  # eye sockets
    z = (
        z + 6.0 * gauss_pair(x, y, 30.0, 27.0, 20.0, 6.5) + 3.0 * gauss(x, y, 0.0, 22.0, 10.0, 7.0)
    )  # brows
    z = z + 5.0 * gauss_pair(x, y, 46.0, -6.0, 13.0, 10.0)  # cheekbones
    z = z + 6.0 * gauss(x, y, 0.0, Y_CHIN, 15.0, 9.0)  # chin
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
    """Log-sum-exp maximum of a and b, rounded over a width ~k."""
    m = np.maximum(a, b)
    return m + k * np.log(np.exp((a - m) / k) + np.exp((b - m) / k))


def _nose(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Depth (mm) the nose adds: the ridge from the bridge to the tip, the tip, the alae."""
    rise = smoothstep(24.0, Y_NOSE_TIP, y)  # 0 at the bridge top, 1 at the tip
    end = smoothstep(Y_NOSE_TIP - 2.0, Y_NOSE_TIP - 18.0, y)  # the nose ends under the tip
    top = smoothstep(30.0, 16.0, y)  # the bridge starts between the brows
    height = (4.0 * top + 15.0 * rise**1.4) * (1.0 - end)
    width = 5.5 + 4.0 * rise
    ridge = height * np.exp(-0.5 * (x / width) ** 2)
    tip = 10.0 * gauss(x, y, 0.0, Y_NOSE_TIP - 1.0, 7.5, 7.5)
    alae = 6.0 * gauss_pair(x, y, 12.5, -29.0, 5.5, 5.0)
    return ridge + tip + alae


def lip_envelope(x: NDArray[np.float64]) -> NDArray[np.float64]:
    """The lips' weight across the face.

    Parameters
    ----------
    x : array
        Material x (mm).

    Returns
    -------
    array of x's shape, float64 in [0, 1]
        1 on the midline, falling to 0 just beyond the mouth corners.
    """
    t = np.clip(1.0 - (x / (X_MOUTH + 2.0)) ** 2, 0.0, None)
    return t**1.5


def soft_tissue(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Soft tissue carried by the skin: lips, muzzle, cheeks, grooves.

    Parameters
    ----------
    x, y : arrays of one shape
        Material coordinates (mm, face frame).

    Returns
    -------
    array of that shape, float64
        mm added to the :func:`skull` depth.
    """
    ex = lip_envelope(x)
    upper = 5.5 * ex * np.exp(-0.5 * ((y - Y_MOUTH - 4.5) / 3.6) ** 2)
    lower = 6.0 * ex * np.exp(-0.5 * ((y - Y_MOUTH + 5.0) / 4.3) ** 2)
    line = -1.2 * ex * np.exp(-0.5 * ((y - Y_MOUTH) / 1.1) ** 2)
    muzzle = 9.0 * gauss(x, y, 0.0, Y_MOUTH + 2.0, 24.0, 17.0)
    philtrum = -1.0 * np.exp(-0.5 * (x / 2.5) ** 2) * smoothstep(Y_MOUTH + 6.0, Y_MOUTH + 10.0, y)
    philtrum = philtrum * smoothstep(-33.0, -38.0, y)
    cheeks = 4.0 * gauss_pair(x, y, 38.0, -30.0, 14.0, 12.0)
    sulcus = -2.0 * gauss(x, y, 0.0, Y_MOUTH - 14.0, 13.0, 3.0)
    return upper + lower + line + muzzle + philtrum + cheeks - 1.2 * nasolabial(x, y) + sulcus


def nasolabial(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Unit-depth groove along the nasolabial folds (ala -> beside the mouth corner).

    Parameters
    ----------
    x, y : arrays of one shape
        Material coordinates (mm, face frame).

    Returns
    -------
    array of that shape, float64 in [0, 1]
    """
    ax_, ay_, bx, by = 17.0, -30.0, 31.0, -62.0
    px, py = np.abs(x) - ax_, y - ay_
    dx, dy = bx - ax_, by - ay_
    t = np.clip((px * dx + py * dy) / (dx * dx + dy * dy), 0.0, 1.0)
    d2 = (px - t * dx) ** 2 + (py - t * dy) ** 2
    fade = np.sin(np.pi * t) ** 2
    return np.exp(-0.5 * d2 / 2.5**2) * fade
