"""The border of a scan is carried along: its motion comes from the rest of the face.

A range sensor measures least reliably where it sees the border of a surface:
the image edge, holes, depth discontinuities. Preprocessing keeps those points
(the frames show the whole scan); the motion, though, is estimated without
them: :func:`interior` says which points take part, and :func:`carry_border`
moves the border points with the motion of the interior around them, landed
on the target's surface like every other point.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud
from facecloud.config import MatchConfig, MorphConfig
from facecloud.local.landing import LocalMap, local_map
from facecloud.local.patch import carry_field
from facecloud.preprocess import trim_boundary

__all__ = ["carry_border", "interior"]


def interior(cloud: PointCloud, spacing: float, match: MatchConfig) -> NDArray[np.bool_]:
    """(n,) True for the points farther than ``match.border_spacings * spacing`` from the scan's border.

    The border: for a range image (``pixel`` attribute) holes, the image edge and
    depth jumps over 10 spacings; otherwise the geometric border
    (:func:`facecloud.preprocess.find_boundary`). All True when
    ``border_spacings`` is 0 or the interior would hold fewer than half the points.
    """
    inner = np.ones(len(cloud), dtype=bool)
    if match.border_spacings <= 0 or len(cloud) < 16:
        return inner
    kept = trim_boundary(cloud, match.border_spacings * spacing, depth_jump=10.0 * spacing)
    if len(kept) < len(cloud) // 2:
        return inner
    inner[:] = False
    inner[kept] = True
    return inner


def carry_border(
    source: PointCloud,
    target: PointCloud,
    inner: NDArray[np.bool_],
    forward: LocalMap,
    landed: NDArray[np.float64],
    match: MatchConfig,
    morph: MorphConfig,
    spacing: float,
) -> tuple[LocalMap, NDArray[np.float64]]:
    """The local motion of every source point, from that of the interior ``inner`` (n,).

    ``forward`` and ``landed`` (m, 3): the interior points' eq. 2 increments and
    landing (normalised weights). A border point is first moved by the
    interior's displacement around it (Gaussian-weighted over its 8 nearest
    interior points, width ``match.patch_carry_spacings`` spacings, at least
    ``match.patch_carry_min_mm``), then its correct corresponding points are
    searched from there and it lands on the ``target`` (same frame; the whole
    target, border included). Returns the increments and landings of all n
    points, in the source's order.
    """
    n = len(source)
    border = np.flatnonzero(~inner)
    if not len(border):
        return forward, landed
    src_in = source.xyz[inner]
    width = max(match.patch_carry_spacings * spacing, match.patch_carry_min_mm)
    moved = source.xyz[border] + carry_field(source.xyz[border], src_in, landed - src_in, width)
    edge = source.select(border)
    carried = edge.replace(xyz=moved)
    part = local_map(edge, target, match, morph.h, morph.weights, deformed=carried, spacing=spacing)
    land = part
    if morph.weights != "normalized":
        land = local_map(edge, target, match, morph.h, deformed=carried, spacing=spacing)

    def joined(a: NDArray[np.float64] | None, b: NDArray[np.float64] | None):
        if a is None or b is None:
            return None
        out = np.empty((n, *a.shape[1:]), dtype=np.float64)
        out[inner], out[border] = a, b
        return out

    full = LocalMap(
        d_xyz=joined(forward.d_xyz, part.d_xyz),
        d_normals=joined(forward.d_normals, part.d_normals),
        d_colors=joined(forward.d_colors, part.d_colors),
        weight=joined(forward.weight, part.weight),
    )
    return full, joined(landed, edge.xyz + land.d_xyz)
