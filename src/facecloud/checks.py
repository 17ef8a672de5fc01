"""What the pipeline checks of its inputs before any work: a pair of clouds, millimetres,
one unit, frame times. Each raises :class:`~facecloud.errors.InputError` naming the problem."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.cloud import PointCloud, median_spacing
from facecloud.errors import InputError

__all__ = [
    "MAX_FACE_MM",
    "MIN_FACE_MM",
    "check_millimetres",
    "check_pair",
    "check_times",
    "check_units",
]


def check_pair(a: PointCloud, b: PointCloud, what: str = "source and target") -> None:
    """Require two non-empty PointClouds with finite coordinates.

    Parameters
    ----------
    a, b : PointCloud
        The pair.
    what : str
        Names them in the message.

    Raises
    ------
    InputError
        Either is not a PointCloud, is empty, or has a non-finite coordinate.
    """
    for name, c in (("first", a), ("second", b)):
        if not isinstance(c, PointCloud):
            raise InputError(f"{what}: the {name} is not a PointCloud but {type(c).__name__}")
        if len(c) == 0:
            raise InputError(f"{what}: the {name} cloud is empty")
        if not np.all(np.isfinite(c.xyz)):
            raise InputError(f"{what}: the {name} cloud has non-finite coordinates")


MIN_FACE_MM = 50.0
"""A keyframe whose bulk (the 2-98 percentile box of its points) spans less than this
diagonally cannot be a face in millimetres (one in mm spans 100-300; in cm 15-40, in metres
0.15-0.4): :func:`check_millimetres` refuses it."""

MAX_FACE_MM = 20_000.0
"""A keyframe whose bulk spans more than this (20 m) diagonally cannot be a face scan in
millimetres (one in micrometres spans 1e5-3e5): :func:`check_millimetres` refuses it."""

_UNITS = (
    (3.0, "metres", "1000", ""),
    (MIN_FACE_MM, "centimetres or inches", "10", " (inches: 25.4)"),
)
"""(spans under this, the unit they look like, the factor to mm, another unit's factor)."""


def check_millimetres(cloud: PointCloud) -> None:
    """Refuse a keyframe that is not the size of a face in millimetres.

    The ``*_mm`` settings (patch radii, landmark windows) assume a face scanned in mm: a
    face in cm spans ~25 units, where a 25 mm patch covers the whole face (correspondences
    on the Spacetime pairs 1.3-1.6x as far off at 1/10 scale), and a face in metres ~0.2.

    Parameters
    ----------
    cloud : PointCloud
        One keyframe as read; only its finite points count (fewer than 2: not judged).

    Raises
    ------
    InputError
        With the span, the unit it looks like and the fix (``facecloud convert --scale
        1000`` for metres, ``10`` for cm, ``0.001`` for micrometres) when the 2-98
        percentile box of the points is under :data:`MIN_FACE_MM` or over
        :data:`MAX_FACE_MM` across (outliers do not count).
    """
    finite = cloud.xyz[np.all(np.isfinite(cloud.xyz), axis=1)]
    if len(finite) < 2:
        return
    lo, hi = np.percentile(finite, [2.0, 98.0], axis=0)
    span = float(np.linalg.norm(hi - lo))
    if MIN_FACE_MM <= span <= MAX_FACE_MM:
        return
    unit, factor, other = next(
        ((u, f, o) for below, u, f, o in _UNITS if span < below), ("micrometres", "0.001", "")
    )
    raise InputError(
        f"looks like {unit}, not millimetres: the points span {span:.3g} units (a face in "
        f"mm spans 100-300) and lie {median_spacing(finite[:20000]):.3g} apart; the *_mm "
        f"settings assume mm: scale it by {factor}{other} (facecloud convert --scale {factor} "
        "IN OUT)"
    )


def check_units(
    a: PointCloud,
    b: PointCloud,
    what: str = "source and target",
    neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] = (None, None),
) -> None:
    """Require one unit: extents within a factor 3 and median spacings within a factor 5
    (mm vs cm differ by 10).

    Parameters
    ----------
    a, b : PointCloud
        The pair (usually prepared).
    what : str
        Names them in the message.
    neighbours : (graph, graph)
        Each cloud's k-NN graph (``(n, k) intp``, the point itself first) or None, for
        the spacings.

    Raises
    ------
    InputError
        The bounding-box diagonals differ by more than 3 times or the spacings by more
        than 5 times.
    """
    sa = median_spacing(a.xyz, neighbours=neighbours[0])
    sb = median_spacing(b.xyz, neighbours=neighbours[1])
    ea = np.linalg.norm(np.ptp(a.xyz, axis=0))
    eb = np.linalg.norm(np.ptp(b.xyz, axis=0))
    ratio = max(ea, eb) / max(min(ea, eb), 1e-300)
    if ratio > 3.0 or max(sa, sb) / max(min(sa, sb), 1e-300) > 5.0:
        raise InputError(
            f"{what} look like different units: extents {ea:.4g} vs {eb:.4g}, "
            f"spacings {sa:.4g} vs {sb:.4g} (expected the same unit, e.g. both mm)"
        )


def check_times(times: ArrayLike, K: int) -> NDArray[np.float64]:
    """The frame times of a morph of ``K`` keyframes, checked.

    Parameters
    ----------
    times : array_like of float
        A scalar or ``(n,)``.
    K : int
        The number of keyframes.

    Returns
    -------
    (n,) float64
        Each in ``[0, K - 1]``.

    Raises
    ------
    InputError
        ``K < 2``, no times, or a time not finite or outside ``[0, K - 1]``.
    """
    if K < 2:
        raise InputError(f"morph needs at least 2 keyframes, got {K}")
    times = np.atleast_1d(np.asarray(times, dtype=np.float64))
    if times.size == 0:
        raise InputError("no frame times given")
    if not np.all(np.isfinite(times)) or times.min() < 0 or times.max() > K - 1:
        raise InputError(
            f"frame times must lie in [0, {K - 1}] for {K} keyframes, got {times.min()}..{times.max()}"
        )
    return times
