"""Images of point clouds: surfels from a :class:`~facecloud.cloud.PointCloud`, splatted and composed.

:func:`render` draws one cloud, :func:`render_overlay` the paper's Figure 7.
Each fills in what the cloud lacks (normals by plane fits, radii from the
neighbour spacing, colour :data:`SKIN`), splats the discs with
:func:`~facecloud.render.splatting.splat` and blends the result over the
background by coverage.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import Camera, PointCloud, radii_from_distances, surfel_radii
from facecloud.errors import InputError
from facecloud.render.splatting import coverage, splat

__all__ = [
    "CRACK_PX",
    "OVERLAY_COLORS",
    "SKIN",
    "fill_cracks",
    "render",
    "render_overlay",
    "surfel_radii",
]

SKIN = (0.86, 0.69, 0.58)
"""RGB in [0, 1] of points without colour: a neutral skin tone."""


def _surfels(
    cloud: PointCloud, camera: Camera, radius_scale: float
) -> tuple[NDArray, NDArray, NDArray]:
    """Normals, colours and radii of a cloud, filling in what it lacks."""
    n = len(cloud)
    tree = cKDTree(cloud.xyz) if n > 1 else None
    normals, radii = cloud.normals, None
    if "radius" in cloud.attributes:
        radii = np.asarray(cloud.attributes["radius"], dtype=np.float64) * radius_scale
    if normals is None and n >= 3:
        from facecloud.normals import fit_planes

        normals, _, nb = fit_planes(cloud.xyz, k=10, tree=tree)
        if radii is None and nb.shape[1] >= 3:  # the same neighbours give the radii: one query
            nb = nb[:, :7]
            d = np.linalg.norm(cloud.xyz[nb] - cloud.xyz[:, None, :], axis=2)
            radii = radius_scale * radii_from_distances(np.sort(d, axis=1))
    elif normals is None:  # one or two points: discs facing the camera
        normals = np.tile(camera.T_cloud_camera[:3, 2], (n, 1))
    if radii is None:
        radii = surfel_radii(cloud.xyz, scale=radius_scale, tree=tree)
    colors = cloud.colors if cloud.colors is not None else np.tile(SKIN, (len(cloud), 1))
    return normals, colors, radii


def _compose(
    rgb: NDArray[np.float32],
    weight: NDArray[np.float32],
    background: Sequence[float],
    return_alpha: bool,
    opacity: NDArray[np.float32] | None = None,
    reference: float | None = None,
) -> NDArray[np.uint8]:
    """The 8-bit image: colour over ``background`` by coverage (times ``opacity`` (H, W) if
    given; ``reference`` as for :func:`~facecloud.render.splatting.coverage`)."""
    alpha = coverage(weight, reference)
    if opacity is None:
        rgb, alpha = fill_cracks(rgb, alpha)
    else:  # the opacity fills the cracks as the colour does
        both, alpha = fill_cracks(np.concatenate([rgb, opacity[..., None]], axis=2), alpha)
        rgb, alpha = both[..., :3], alpha * both[..., 3]
    bg = np.asarray(background, dtype=np.float32).reshape(3)
    out = rgb * alpha[..., None] + bg * (1.0 - alpha[..., None])
    img = np.rint(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)
    if return_alpha:
        a = np.rint(alpha * 255.0).astype(np.uint8)
        img = np.concatenate([img, a[..., None]], axis=2)
    return img


CRACK_PX = 3
"""Cracks narrower than about twice this many pixels are filled (:func:`fill_cracks`)."""


def fill_cracks(
    rgb: NDArray[np.float32], alpha: NDArray[np.float32], radius: int = CRACK_PX
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Close the narrow cracks where splats parted: screen-space hole filling.

    Parameters
    ----------
    rgb : (H, W, c) float32
        Channels (colour, and opacity when frames fade) from :func:`~facecloud.render.splat`.
    alpha : (H, W) float32
        Coverage in [0, 1].
    radius : int
        The covered mask (alpha >= 0.5) is closed morphologically with a square of
        ``2 * radius + 1`` pixels; ``<= 0`` changes nothing.

    Returns
    -------
    rgb : (H, W, c) float32
    alpha : (H, W) float32
        Under-covered pixels (alpha < 0.75) inside the closed mask take the alpha-weighted
        mean of their 5 x 5 neighbourhood and full coverage; holes wider than about
        ``2 * radius`` pixels (missing data) and the outline stay as they are. The inputs
        are returned unchanged when there is nothing to fill.
    """
    from scipy import ndimage

    covered = alpha >= 0.5
    if radius <= 0 or not covered.any():
        return rgb, alpha
    # only the covered region's bounding box can hold a crack
    rs, cs = np.nonzero(covered.any(axis=1))[0], np.nonzero(covered.any(axis=0))[0]
    r0, r1, c0, c1 = rs[0], rs[-1] + 1, cs[0], cs[-1] + 1
    box = covered[r0:r1, c0:c1].view(np.uint8)
    size = 2 * radius + 1
    grown = ndimage.maximum_filter(box, size=size, mode="constant", cval=0)
    closed = ndimage.minimum_filter(grown, size=size, mode="constant", cval=0).astype(bool)
    rows, cols = np.nonzero(closed & (alpha[r0:r1, c0:c1] < 0.75))
    if not len(rows):
        return rgb, alpha
    rows, cols = rows + r0, cols + c0
    # the alpha-weighted 5 x 5 mean at the crack pixels only
    H, W = alpha.shape
    dr, dc = (o.ravel() - 2 for o in np.mgrid[0:5, 0:5])
    rr, cc = rows[:, None] + dr, cols[:, None] + dc
    inside = (rr >= 0) & (rr < H) & (cc >= 0) & (cc < W)
    rr, cc = np.clip(rr, 0, H - 1), np.clip(cc, 0, W - 1)
    a = alpha[rr, cc] * inside
    weight = a.sum(axis=1)
    mean = np.einsum("nk,nkc->nc", a, rgb[rr, cc]) / np.maximum(weight, 1e-6)[:, None]
    rgb, alpha = rgb.copy(), alpha.copy()
    rgb[rows, cols] = mean
    alpha[rows, cols] = 1.0
    return rgb, alpha


def _check_cloud(cloud: PointCloud, what: str = "cloud") -> None:
    if not isinstance(cloud, PointCloud):
        raise InputError(f"render: {what} must be a PointCloud, got {type(cloud).__name__}")
    if len(cloud) == 0:
        raise InputError(f"render: {what} is empty (0 points); nothing to draw")
    bad = ~np.isfinite(cloud.xyz).all(axis=1)
    if bad.any():
        raise InputError(
            f"render: {what} xyz has {int(bad.sum())} point(s) with nan/inf coordinates "
            f"(first at index {int(np.argmax(bad))}); expected finite positions"
        )


def render(
    cloud: PointCloud,
    camera: Camera | None = None,
    *,
    width: int = 512,
    height: int = 512,
    azimuth: float = 0.0,
    elevation: float = 0.0,
    roll: float = 0.0,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    radius_scale: float = 1.0,
    shading: bool = True,
    return_alpha: bool = False,
) -> NDArray[np.uint8]:
    """Render a cloud as shaded surfels.

    Parameters
    ----------
    cloud : PointCloud
        Non-empty, finite. Points without colour are drawn in :data:`SKIN`; without normals,
        normals are fitted (k=10 plane fits). A per-point ``opacity`` attribute in [0, 1]
        (morph frames: points fading in or out) scales each surfel's weight; points at 0 are
        left out. A ``layer`` attribute (a morph frame's: which of its two scans a point
        comes from) makes the coverage the sum of each layer's own (see
        :func:`~facecloud.render.splatting.splat`): where one scan alone shows the skin, it
        is as covered as in that scan's render.
    camera : Camera, optional
        The exact camera (its own width and height; the view arguments are then ignored).
        Default: :func:`fit_camera` on the cloud, i.e. the view of the scan's own sensor
        (``cloud.camera``) or a front view of the face.
    width, height : int
        Pixels, without ``camera``.
    azimuth, elevation, roll : float
        Degrees, without ``camera`` (:func:`fit_camera`).
    background : (3,) float
        RGB in [0, 1] behind the surface; the silhouette is blended into it by coverage
        (antialiasing).
    radius_scale : float
        Multiplies the discs' radii (from the neighbour spacing, or the cloud's ``radius``
        attribute when it has one).
    shading : bool
        Lambert + weak highlight with a light beside the camera; off gives the flat point
        colours.
    return_alpha : bool
        Also the coverage, as a fourth channel.

    Returns
    -------
    (H, W, 3) or (H, W, 4) uint8
        RGB (RGBA with ``return_alpha``). Deterministic: the same input gives the same bytes.

    Raises
    ------
    InputError
        Not a PointCloud, an empty one, non-finite coordinates, a bad image size.
    """
    from facecloud.render.camera import fit_camera

    _check_cloud(cloud)
    if camera is None:
        camera = fit_camera(
            cloud, width=width, height=height, azimuth=azimuth, elevation=elevation, roll=roll
        )
    opacity = cloud.attributes.get("opacity")
    if opacity is not None:  # the invisible points neither draw nor size their neighbours' discs
        cloud = cloud.select(np.asarray(opacity) > 0.0)
        opacity = cloud.attributes["opacity"]
        if len(cloud) == 0:
            return _compose(
                np.zeros((camera.height, camera.width, 3), np.float32),
                np.zeros((camera.height, camera.width), np.float32),
                background,
                return_alpha,
            )
    normals, colors, radii = _surfels(cloud, camera, radius_scale)
    layers = cloud.attributes.get("layer")
    if layers is not None and np.min(layers) == np.max(layers):
        layers = None  # one layer: the plain coverage
    rgb, weight = splat(
        cloud.xyz, normals, colors, radii, camera, shading=shading, opacity=opacity, layers=layers
    )
    reference = None if layers is None else 1.0  # a layered weight counts closed layers
    if opacity is not None:
        return _compose(rgb[..., :3], weight, background, return_alpha, rgb[..., 3], reference)
    return _compose(rgb, weight, background, return_alpha, reference=reference)


OVERLAY_COLORS = ((0.9, 0.08, 0.08), (0.1, 0.25, 0.95), (0.06, 0.06, 0.06))
"""Source red, target blue, interpolated frame black (the paper's Figure 7)."""


def render_overlay(
    source: PointCloud,
    target: PointCloud,
    frame: PointCloud | None = None,
    camera: Camera | None = None,
    *,
    width: int = 512,
    height: int = 512,
    azimuth: float = 0.0,
    elevation: float = 0.0,
    roll: float = 0.0,
    colors: Sequence[Sequence[float]] = OVERLAY_COLORS,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    radius_scale: float = 1.0,
    shading: bool = True,
) -> NDArray[np.uint8]:
    """The paper's Figure 7: source in red, target in blue, an interpolated frame in black.

    Parameters
    ----------
    source, target : PointCloud
    frame : PointCloud, optional
        All in one frame; non-empty, finite.
    camera : Camera, optional
        Default: :func:`fit_camera` on all the clouds with the view arguments.
    width, height, azimuth, elevation, roll
        As for :func:`render`.
    colors : sequence of (3,) float
        RGB in [0, 1] of source, target, frame (:data:`OVERLAY_COLORS`).
    background, radius_scale, shading
        As for :func:`render`.

    Returns
    -------
    (H, W, 3) uint8

    Raises
    ------
    InputError
        As for :func:`render`, naming the cloud.

    Notes
    -----
    Each cloud is splatted on its own; every pixel then shows the nearest of the three
    surfaces, in its colour. Where two surfaces coincide (within half a splat radius) the
    frame wins over the target and the target over the source, so red shows only where the
    source lies in front of the others and blue where the target does.
    """
    from facecloud.render.camera import fit_camera

    clouds = [source, target] + ([] if frame is None else [frame])
    for c, what in zip(clouds, ("source", "target", "frame"), strict=False):
        _check_cloud(c, what)
    if camera is None:
        camera = fit_camera(
            clouds, width=width, height=height, azimuth=azimuth, elevation=elevation, roll=roll
        )
    layers = []
    for cloud, color in zip(clouds, colors, strict=False):
        normals, _, radii = _surfels(cloud, camera, radius_scale)
        flat = np.tile(np.asarray(color, dtype=np.float64).reshape(3), (len(cloud), 1))
        layers.append(
            (
                splat(cloud.xyz, normals, flat, radii, camera, shading=shading, return_depth=True),
                radii,
            )
        )
    bias = 0.5 * float(np.median(np.concatenate([r for _, r in layers])))
    front = np.stack(
        [np.where(w > 0, d, np.inf) - k * bias for k, ((_, w, d), _) in enumerate(layers)]
    )
    pick = np.argmin(front, axis=0)
    rgb = np.choose(pick[..., None], [rgb for (rgb, _, _), _ in layers])
    weight = np.choose(pick, [w for (_, w, _), _ in layers])
    return _compose(rgb.astype(np.float32), weight.astype(np.float32), background, False)
