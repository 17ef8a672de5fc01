"""Surfel splatting on the CPU: every point an oriented Gaussian disc, EWA-filtered.

The method (Zwicker et al. 2001, "Surface splatting"; Botsch et al. 2005 for
the two-pass visibility) in plain vectorised numpy:

1. Each point is a disc in its tangent plane (normal from the cloud) with a
   support radius ``r`` from its own neighbourhood (:func:`surfel_radii`) and
   an object-space Gaussian of sigma ``r / 2``.
2. The disc's Gaussian is mapped to the screen through the local Jacobian of
   the perspective projection and convolved with a screen-space low-pass of
   half a pixel (EWA resampling filter): a 2x2 conic per splat. Tiny or
   edge-on splats therefore still cover about one pixel (antialiasing) with a
   weight in proportion to their true footprint.
3. Splats are grouped by footprint size and rasterised as whole blocks of
   pixel windows at once.
4. Visibility splatting: a depth pass stores, per pixel, the front depth plus
   an offset of one splat radius; the colour pass accumulates only the
   fragments behind no more than that, so overlapping splats of the front
   surface blend while hidden surfaces are rejected.
5. Colour is the normalised sum ``sum(w c) / sum(w)`` over the visible
   fragments; the summed weight of all fragments, relative to its typical
   value, gives the coverage (alpha) used to blend the silhouette into the
   background.
6. Footprints of nearly edge-on discs are tilted back to at most ~73 degrees
   from the view (shading keeps the true normal), so noisy normals cannot
   shrink a splat to a line.

Shading is per splat (Lambert plus a weak Blinn highlight, light fixed to the
camera), so the normalised blend interpolates it smoothly across splats.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import Camera, PointCloud, as_points
from facecloud.errors import InputError

__all__ = ["SKIN", "render", "render_overlay", "splat", "surfel_radii"]

SKIN = (0.86, 0.69, 0.58)
"""RGB in [0, 1] of points without colour: a neutral skin tone."""

_CUT = 2.0  # kernel support, in object-space sigmas
_LOWPASS = 0.25  # screen-space low-pass variance, pixels^2 (sigma = 0.5 px)
_MAX_HALF = 48  # largest splat window half-size, pixels
_MIN_COS = np.float32(0.3)  # footprints never tilt further than ~73 degrees from the view
_FAR = np.float32(1e30)  # depth of fragments outside every footprint
_LIGHT = np.array([-0.35, -0.45, -1.0]) / np.linalg.norm(
    [-0.35, -0.45, -1.0]
)  # toward the light, camera frame


def surfel_radii(
    xyz: ArrayLike, k: int = 6, scale: float = 1.0, tree: cKDTree | None = None
) -> NDArray[np.float64]:
    """Support radius of each point's disc: ``scale`` times its mean distance to ``k`` neighbours.

    xyz : (n, 3) float
    Returns (n,) float64 in the cloud's unit. On a regular grid of spacing h,
    k=6 gives about 1.14 h: discs overlap enough to close the surface, and a
    sparse region gets larger discs than a dense one. Two caps: at most 3x the
    distance to the second neighbour (a small isolated clump, whose nearest
    points are close but the rest far, stays small) and at most 4x the median
    radius (a lone outlier does not become a blob).
    """
    pts = as_points(xyz)
    n = len(pts)
    if n < 2:
        return np.ones(n)
    k = int(min(max(k, 2), n - 1))
    tree = cKDTree(pts) if tree is None else tree
    d, _ = tree.query(pts, k=k + 1, workers=-1)
    return scale * _radii_from_distances(d)


def _radii_from_distances(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """:func:`surfel_radii` from sorted neighbour distances ``d`` (n, k+1), column 0 the point itself."""
    r = d[:, 1:].mean(axis=1)
    if d.shape[1] > 2:
        second = d[:, 2]
        r = np.where(second > 0, np.minimum(r, 3.0 * second), r)
    med = float(np.median(r))
    if med <= 0:  # duplicated points
        med = float(r.max()) or 1.0
        r = np.where(r > 0, r, med)
    return np.minimum(r, 4.0 * med)


def _shade(
    p: NDArray[np.float32], n: NDArray[np.float32], rgb: NDArray[np.float32], shading: bool
) -> NDArray[np.float32]:
    """Per-splat colour: Lambert (ambient 0.3) plus a weak Blinn highlight, headlight-style."""
    if not shading:
        return rgb
    light = _LIGHT.astype(np.float32)
    view = -p / np.linalg.norm(p, axis=1, keepdims=True)
    ndl = np.clip(n @ light, 0.0, 1.0)
    half = light + view
    half /= np.linalg.norm(half, axis=1, keepdims=True)
    c = np.clip(np.einsum("ij,ij->i", n, half), 0.0, 1.0)
    c8 = c * c
    c8 *= c8
    c8 *= c8
    spec = c8 * c8 * c8  # c ** 24 by squaring (pow is slow)
    out = rgb * (0.3 + 0.7 * ndl)[:, None] + (0.12 * spec)[:, None]
    return np.clip(out, 0.0, 1.0).astype(np.float32)


def splat(
    xyz: ArrayLike,
    normals: ArrayLike,
    colors: ArrayLike,
    radii: ArrayLike,
    camera: Camera,
    *,
    shading: bool = True,
    depth_offset: float = 1.0,
    return_depth: bool = False,
) -> tuple[NDArray[np.float32], ...]:
    """Splat oriented discs into the image of ``camera``: the renderer's core, on plain arrays.

    xyz, normals : (n, 3) float, cloud frame (normals unit length, either sign)
    colors : (n, 3) float in [0, 1]
    radii : (n,) float, disc support radius in the cloud's unit (:func:`surfel_radii`)
    depth_offset : visibility-splatting epsilon, in splat radii

    Returns
    -------
    rgb : (H, W, 3) float32 in [0, 1]
        Normalised colour where any splat landed, 0 elsewhere.
    weight : (H, W) float32
        Coverage: the summed filter weight of all fragments, hidden ones
        included (so a front splat that only grazes a pixel with its tail
        does not open a hole there): about ``1.2`` inside one closed surface
        whatever its sampling density, falling to 0 at the silhouette (see
        :func:`coverage`).
    depth : (H, W) float32, only with ``return_depth``
        Front depth (camera z) plus the visibility offset; inf where empty.
    """
    pts = as_points(xyz)
    nrm = as_points(normals, "normals")
    col = as_points(colors, "colors")
    rad = np.asarray(radii, dtype=np.float64).reshape(-1)
    if not (len(pts) == len(nrm) == len(col) == len(rad)):
        raise InputError(
            f"splat: xyz, normals, colors, radii lengths differ: {len(pts)}, {len(nrm)}, {len(col)}, {len(rad)}"
        )
    W, H = int(camera.width), int(camera.height)
    fx, fy, cx, cy = (np.float32(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy))
    T = np.linalg.inv(camera.T_cloud_camera)
    p = (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    n = (nrm @ T[:3, :3].T).astype(np.float32)
    r = rad.astype(np.float32)

    # cull: behind the camera, or projected centre far outside the image
    z = p[:, 2]
    near = np.float32(1e-6) * max(float(np.abs(z).max(initial=0.0)), 1e-30)
    keep = z > near
    with np.errstate(divide="ignore", invalid="ignore"):
        u0 = fx * p[:, 0] / z + cx
        v0 = fy * p[:, 1] / z + cy
        reach = (max(fx, fy) * r / z) * _CUT + 1.0
    keep &= (u0 > -reach) & (u0 < W - 1 + reach) & (v0 > -reach) & (v0 < H - 1 + reach)
    if not keep.all():
        p, n, r, u0, v0 = p[keep], n[keep], r[keep], u0[keep], v0[keep]
        col = col[keep]
    rgb_sum = np.zeros((3, H * W), np.float32)
    wsum = np.zeros(H * W, np.float32)
    if not len(p):
        empty = (rgb_sum.T.reshape(H, W, 3), wsum.reshape(H, W))
        return (*empty, np.full((H, W), np.inf, np.float32)) if return_depth else empty

    # two-sided: turn every normal toward the camera
    ndp = np.einsum("ij,ij->i", n, p)
    n[ndp > 0] *= -1
    shaded = _shade(p, n, col.astype(np.float32), shading)
    # footprint normal: tilted toward the viewer where the disc is nearly edge-on, so
    # noisy or grazing normals cannot shrink a splat to a line and open holes
    dist = np.linalg.norm(p, axis=1)
    view = -p / dist[:, None]
    cos = np.einsum("ij,ij->i", n, view)
    steep = cos < _MIN_COS
    if steep.any():
        side = n[steep] - cos[steep, None] * view[steep]
        side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
        n[steep] = side * np.sqrt(1 - _MIN_COS**2) + view[steep] * _MIN_COS
        cos[steep] = _MIN_COS

    # tangent basis (t1, t2) of each disc
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    iz = 1.0 / z
    helper = np.zeros_like(n)
    helper[np.abs(n[:, 0]) < 0.9, 0] = 1.0
    helper[np.abs(n[:, 0]) >= 0.9, 1] = 1.0
    t1 = np.cross(n, helper)
    t1 /= np.linalg.norm(t1, axis=1, keepdims=True)
    t2 = np.cross(n, t1)
    # J = d(pixel) / d(disc coords): projection Jacobian times the tangent basis
    j11 = fx * iz * (t1[:, 0] - x * iz * t1[:, 2])
    j12 = fx * iz * (t2[:, 0] - x * iz * t2[:, 2])
    j21 = fy * iz * (t1[:, 1] - y * iz * t1[:, 2])
    j22 = fy * iz * (t2[:, 1] - y * iz * t2[:, 2])
    s2 = (0.5 * r) ** 2  # object-space variance
    va = s2 * (j11 * j11 + j12 * j12) + _LOWPASS
    vb = s2 * (j11 * j21 + j12 * j22)
    vc = s2 * (j21 * j21 + j22 * j22) + _LOWPASS
    vdet = va * vc - vb * vb
    qa, qb, qc = vc / vdet, -vb / vdet, va / vdet
    # EWA normalisation: screen integral of a splat = its projected object-space kernel
    norm = (s2 * np.abs(j11 * j22 - j12 * j21) / np.sqrt(vdet)).astype(np.float32)
    # plane depth as a linear function of the pixel offset (grazing angles clamped)
    ndd = -cos * dist * iz  # n . (p / z), negative
    gu = -z * n[:, 0] / (fx * ndd)
    gv = -z * n[:, 1] / (fy * ndd)
    eps = np.float32(depth_offset) * r

    # pixel window of each splat: the pixel centres within the ellipse's bounding box
    eu = np.minimum(_CUT * np.sqrt(va), _MAX_HALF)
    ev = np.minimum(_CUT * np.sqrt(vc), _MAX_HALF)
    c0 = np.ceil(u0 - eu).astype(np.intp)
    r0 = np.ceil(v0 - ev).astype(np.intp)
    nu = np.maximum(np.floor(u0 + eu).astype(np.intp) - c0 + 1, 1)
    nv = np.maximum(np.floor(v0 + ev).astype(np.intp) - r0 + 1, 1)
    fu = (c0 - u0).astype(np.float32)  # offset of the window's first pixel centre
    fv = (r0 - v0).astype(np.float32)
    inside = (c0 >= 0) & (c0 + nu <= W) & (r0 >= 0) & (r0 + nv <= H)
    floor_w = np.float32(np.exp(-0.5 * _CUT**2))
    zero = np.float32(0.0)
    outside = H * W  # fragments off the image land in one spare pixel

    key = nu.astype(np.int64) * (2 * _MAX_HALF + 2) + nv
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    zbuf = np.full(H * W + 1, np.inf, np.float32)
    wall = np.zeros(H * W + 1, np.float32)  # coverage: every fragment, hidden or not
    fragments = []
    for members in np.split(order, bounds):
        a, b = int(nu[members[0]]), int(nv[members[0]])
        ou = np.arange(a, dtype=np.intp)
        ov = np.arange(b, dtype=np.intp)
        step = max(1, 2_000_000 // (a * b))  # bounded memory
        for lo in range(0, len(members), step):
            m = members[lo : lo + step]
            du = fu[m, None, None] + ou.astype(np.float32)[None, None, :]  # (m, 1, a)
            dv = fv[m, None, None] + ov.astype(np.float32)[None, :, None]  # (m, b, 1)
            q = (qa[m, None, None] * du * du + qc[m, None, None] * dv * dv) + (
                2 * qb[m, None, None] * du
            ) * dv
            w = np.exp(-0.5 * q)
            w -= floor_w
            np.maximum(w, zero, out=w)  # the cut: 0 beyond _CUT sigmas
            w *= norm[m, None, None]
            rr = r[m, None, None]
            depth = gu[m, None, None] * du + gv[m, None, None] * dv
            np.minimum(depth, rr, out=depth)
            np.maximum(depth, -rr, out=depth)
            depth += z[m, None, None]
            # depth pass value; fragments outside the footprint pushed out of reach
            front = depth + eps[m, None, None]
            front += (w <= 0) * _FAR
            pix = (r0[m, None, None] + ov[None, :, None]) * W + (
                c0[m, None, None] + ou[None, None, :]
            )
            if not inside[m].all():
                cols = c0[m, None, None] + ou[None, None, :]
                rows = r0[m, None, None] + ov[None, :, None]
                off = (cols < 0) | (cols >= W) | (rows < 0) | (rows >= H)
                pix = np.where(off, outside, pix)
            pix = pix.ravel()
            np.minimum.at(zbuf, pix, front.ravel())
            np.add.at(wall, pix, w.ravel())
            fragments.append((pix, depth, w, m))
    rgb_sum = np.zeros((3, H * W + 1), np.float32)
    wsum = np.zeros(H * W + 1, np.float32)
    for pix, depth, w, m in fragments:
        w *= depth <= zbuf[pix].reshape(depth.shape)  # visibility: within eps of the front
        np.add.at(wsum, pix, w.ravel())
        for c in range(3):
            np.add.at(rgb_sum[c], pix, (w * shaded[m, c, None, None]).ravel())
    zbuf[zbuf >= 0.5 * _FAR] = np.inf
    rgb_sum, wsum = rgb_sum[:, :-1], wsum[:-1]
    image = np.zeros((H * W, 3), np.float32)
    hit = np.flatnonzero(wsum > 0)
    image[hit] = (rgb_sum[:, hit] / wsum[hit]).T
    image = image.reshape(H, W, 3)
    weight = wall[:-1].reshape(H, W)
    if return_depth:
        return image, weight, zbuf[:-1].reshape(H, W)
    return image, weight


def coverage(weight: NDArray[np.float32]) -> NDArray[np.float32]:
    """(H, W) alpha in [0, 1] from the summed splat weight of :func:`splat`.

    Full where the weight reaches half its median over the covered pixels
    (a closed surface sits near the median), proportionally less toward the
    silhouette, 0 where nothing landed.
    """
    covered = weight[weight > 0]
    if not covered.size:
        return np.zeros_like(weight)
    ref = 0.5 * float(np.median(covered))
    return np.clip(weight / ref, 0.0, 1.0).astype(np.float32)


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
            radii = radius_scale * _radii_from_distances(np.sort(d, axis=1))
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
) -> NDArray[np.uint8]:
    alpha = coverage(weight)
    bg = np.asarray(background, dtype=np.float32).reshape(3)
    out = rgb * alpha[..., None] + bg * (1.0 - alpha[..., None])
    img = np.rint(np.clip(out, 0.0, 1.0) * 255.0).astype(np.uint8)
    if return_alpha:
        a = np.rint(alpha * 255.0).astype(np.uint8)
        img = np.concatenate([img, a[..., None]], axis=2)
    return img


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
    """Render a cloud as shaded surfels: an ``(H, W, 3)`` uint8 RGB image (``(H, W, 4)`` RGBA with ``return_alpha``).

    camera : the exact camera to use (its own width and height; ``azimuth``
        and ``elevation`` are then ignored). Default: :func:`fit_camera` on the
        cloud, i.e. the view of the scan's own sensor (``cloud.camera``) or a
        front view of the face, orbited by ``azimuth``/``elevation`` degrees
        and turned counter-clockwise by ``roll`` degrees,
        ``width`` x ``height`` pixels.
    background : RGB in [0, 1] behind the surface; the silhouette is blended
        into it by coverage (antialiasing); alpha gives that coverage.
    radius_scale : multiplies the discs' radii (from the neighbour spacing,
        or the cloud's ``radius`` attribute when it has one).
    shading : Lambert + weak highlight with a light beside the camera; off
        gives the flat point colours.

    Points without colour are drawn in :data:`SKIN`; without normals, normals
    are fitted (k=10 plane fits). Deterministic: the same input gives the same
    bytes.
    """
    from facecloud.render.camera import fit_camera

    _check_cloud(cloud)
    if camera is None:
        camera = fit_camera(
            cloud, width=width, height=height, azimuth=azimuth, elevation=elevation, roll=roll
        )
    normals, colors, radii = _surfels(cloud, camera, radius_scale)
    rgb, weight = splat(cloud.xyz, normals, colors, radii, camera, shading=shading)
    return _compose(rgb, weight, background, return_alpha)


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

    Each cloud is splatted on its own; every pixel then shows the nearest of
    the three surfaces, in its colour (shaded by default so the shape shows).
    Where two surfaces coincide (within half a splat radius) the frame wins
    over the target and the target over the source, so red shows only where
    the source lies in front of the others and blue where the target does.
    The camera is fitted to all clouds. Returns ``(H, W, 3)`` uint8.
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
