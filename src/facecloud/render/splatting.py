"""Surfel splatting on the CPU: every point an oriented Gaussian disc, EWA-filtered.

The method (Zwicker et al. 2001, "Surface splatting"; Botsch et al. 2005 for
the two-pass visibility) in plain vectorised numpy:

1. Each point is a disc in its tangent plane (normal from the cloud) with a
   support radius ``r`` from its own neighbourhood
   (:func:`~facecloud.render.surfel_radii`) and an object-space Gaussian of
   sigma ``r / 2``; discs that cannot reach the image are culled
   (:func:`_project`).
2. The disc's Gaussian is mapped to the screen through the local Jacobian of
   the perspective projection and convolved with a screen-space low-pass of
   half a pixel (EWA resampling filter): a 2x2 conic per splat. Tiny or
   edge-on splats therefore still cover about one pixel (antialiasing) with a
   weight in proportion to their true footprint (:func:`_footprints`).
3. Splats are grouped by footprint size and rasterised as whole blocks of
   pixel windows at once (:func:`_windows`, :func:`_blocks`, :func:`_rasterise`).
4. Visibility splatting: a depth pass stores, per pixel, the front depth plus
   an offset of one splat radius; the colour pass accumulates only the
   fragments behind no more than that, so overlapping splats of the front
   surface blend while hidden surfaces are rejected (:func:`_visibility_pass`,
   :func:`_accumulate`).
5. Colour is the normalised sum ``sum(w c) / sum(w)`` over the visible
   fragments; the summed weight of all fragments, relative to its typical
   value, gives the coverage (alpha) used to blend the silhouette into the
   background (:func:`_normalise`, :func:`coverage`). A morph frame holds two
   scans of one face, twice the weight where both show it: with ``layers``
   each scan's weight is taken relative to its own typical value and the
   coverages add (:func:`_layered`).
6. Footprints of nearly edge-on discs are tilted back to at most ~73 degrees
   from the view (shading keeps the true normal), so noisy normals cannot
   shrink a splat to a line (:func:`_orient`).

Shading is per splat (Lambert plus a weak Blinn highlight, light fixed to the
camera, :func:`_shade`), so the normalised blend interpolates it smoothly
across splats. Clouds become surfels and images in :mod:`facecloud.render.image`.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.cloud import Camera, as_points
from facecloud.errors import InputError

__all__ = ["coverage", "splat"]

_CUT = 2.0  # kernel support, in object-space sigmas
_LOWPASS = 0.25  # screen-space low-pass variance, pixels^2 (sigma = 0.5 px)
_MAX_HALF = 48  # largest splat window half-size, pixels
_MIN_COS = np.float32(0.3)  # footprints never tilt further than ~73 degrees from the view
_FAR = np.float32(1e30)  # depth of fragments outside every footprint
_FLOOR_W = np.float32(np.exp(-0.5 * _CUT**2))  # the kernel's value at the cut, subtracted
_ZERO = np.float32(0.0)
_LIGHT = np.array([-0.35, -0.45, -1.0]) / np.linalg.norm(
    [-0.35, -0.45, -1.0]
)  # toward the light, camera frame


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
    opacity: ArrayLike | None = None,
    layers: ArrayLike | None = None,
) -> tuple[NDArray[np.float32], ...]:
    """Splat oriented discs into the image of ``camera``: the renderer's core, on plain arrays.

    xyz, normals : (n, 3) float, cloud frame (normals unit length, either sign)
    colors : (n, 3) float in [0, 1]
    radii : (n,) float, disc support radius in the cloud's unit (:func:`~facecloud.render.surfel_radii`)
    depth_offset : visibility-splatting epsilon, in splat radii
    opacity : (n,) float in [0, 1] or None: a pixel's opacity is the largest of
        its visible fragments' (those weighing a quarter of its heaviest or more),
        returned as a fourth channel of ``rgb``; splats below 0.5 do not hide
        what lies behind them (a point fading in or out over a surface)
    layers : (n,) int or None: which surface each point samples (a morph frame's two
        scans); the coverage is then the sum of each layer's own, in units of that
        layer's median weight (see ``weight``), so that where only one scan shows the
        skin it is as covered as in that scan's own render

    Returns
    -------
    rgb : (H, W, 3) float32 in [0, 1] ((H, W, 4) with ``opacity``: the
        pixel's opacity last)
        Normalised colour where any splat landed, 0 elsewhere.
    weight : (H, W) float32
        Coverage: the summed filter weight of all fragments, hidden ones
        included (so a front splat that only grazes a pixel with its tail
        does not open a hole there): about ``1.2`` inside one closed surface
        whatever its sampling density, falling to 0 at the silhouette (see
        :func:`coverage`). With ``layers``: the sum over the layers of each one's
        weight over its median on the pixels it covers (about 1 inside one closed
        layer, 2 where two coincide); a layer covering less than a tenth of the pixels
        the largest covers is measured by the largest's median.
    depth : (H, W) float32, only with ``return_depth``
        Front depth (camera z) plus the visibility offset; inf where empty.

    The steps, in order (module docstring): :func:`_project` (camera frame,
    culling), :func:`_orient` (two-sided normals, shading, footprint tilt),
    :func:`_footprints` (EWA conics), :func:`_windows` (pixel boxes),
    :func:`_visibility_pass` (depth and coverage), :func:`_accumulate` (colour
    of the visible fragments), :func:`_normalise` (images).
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
    if opacity is not None:
        opacity = np.clip(np.asarray(opacity, dtype=np.float64).reshape(-1), 0.0, 1.0)
        if len(opacity) != len(pts):
            raise InputError(f"splat: opacity has {len(opacity)} values for {len(pts)} points")
    if layers is not None:
        layers = np.asarray(layers).reshape(-1)
        if len(layers) != len(pts):
            raise InputError(f"splat: layers has {len(layers)} values for {len(pts)} points")
        _, layers = np.unique(layers, return_inverse=True)
    s = _project(pts, nrm, col, rad, camera, opacity, layers)
    if not len(s.p):
        empty = (np.zeros((H, W, 3), np.float32), np.zeros((H, W), np.float32))
        return (*empty, np.full((H, W), np.inf, np.float32)) if return_depth else empty
    footprint_n, cos, dist, shaded = _orient(s.p, s.n, s.colors, shading)
    fp = _footprints(s.p, footprint_n, s.r, cos, dist, s.fx, s.fy, depth_offset)
    if s.o is not None:  # faint splats do not hide; their opacity is averaged like a colour
        fp = fp._replace(eps=np.where(s.o < 0.5, _FAR, fp.eps).astype(np.float32))
        shaded = np.concatenate([shaded, s.o[:, None]], axis=1).astype(np.float32)
    win = _windows(s.u0, s.v0, fp.va, fp.vc, W, H)
    zbuf, wall, fragments = _visibility_pass(fp, win, W, H, s.layer)
    rgb_sum, wsum = _accumulate(fragments, zbuf, shaded, H * W)
    if s.o is not None:
        rgb_sum[-1] = _most_opaque(fragments, wsum, s.o) * wsum
    image, weight, depth = _normalise(rgb_sum, wsum, wall, zbuf, H, W)
    if return_depth:
        return image, weight, depth
    return image, weight


class _Splats(NamedTuple):
    """The splats left after culling (m of them), in the camera frame, float32 except ``colors``."""

    p: NDArray[np.float32]  # (m, 3) disc centres, camera frame, cloud unit
    n: NDArray[np.float32]  # (m, 3) unit normals, camera frame, either sign
    r: NDArray[np.float32]  # (m,) support radii, cloud unit
    u0: NDArray[np.float32]  # (m,) projected centre, pixel column
    v0: NDArray[np.float32]  # (m,) projected centre, pixel row
    colors: NDArray[np.float64]  # (m, 3) RGB in [0, 1]
    fx: np.float32  # focal lengths, pixels
    fy: np.float32
    o: NDArray[np.float32] | None = None  # (m,) opacity in [0, 1], or None (all opaque)
    layer: NDArray[np.intp] | None = None  # (m,) surface label 0..L-1, or None (one surface)


def _project(
    pts: NDArray[np.float64],
    nrm: NDArray[np.float64],
    col: NDArray[np.float64],
    rad: NDArray[np.float64],
    camera: Camera,
    opacity: NDArray[np.float64] | None = None,
    layers: NDArray[np.intp] | None = None,
) -> _Splats:
    """Step 1: the discs in the camera frame, projected; those that cannot reach the image culled.

    pts, nrm, col : (n, 3) float64, cloud frame; rad : (n,) float64, cloud unit.
    A disc is culled when it lies behind the camera (z at most 1e-6 of the
    farthest |z|) or its projected centre lies farther outside the image than
    its reach (``_CUT`` projected radii plus one pixel).
    """
    W, H = int(camera.width), int(camera.height)
    fx, fy, cx, cy = (np.float32(v) for v in (camera.fx, camera.fy, camera.cx, camera.cy))
    T = np.linalg.inv(camera.T_cloud_camera)
    p = (pts @ T[:3, :3].T + T[:3, 3]).astype(np.float32)
    n = (nrm @ T[:3, :3].T).astype(np.float32)
    r = rad.astype(np.float32)
    z = p[:, 2]
    near = np.float32(1e-6) * max(float(np.abs(z).max(initial=0.0)), 1e-30)
    keep = z > near
    with np.errstate(divide="ignore", invalid="ignore"):
        u0 = fx * p[:, 0] / z + cx
        v0 = fy * p[:, 1] / z + cy
        reach = (max(fx, fy) * r / z) * _CUT + 1.0
    keep &= (u0 > -reach) & (u0 < W - 1 + reach) & (v0 > -reach) & (v0 < H - 1 + reach)
    if opacity is not None:
        keep &= opacity > 0.0
    if not keep.all():
        p, n, r, u0, v0 = p[keep], n[keep], r[keep], u0[keep], v0[keep]
        col = col[keep]
    o = None if opacity is None else opacity[keep].astype(np.float32)
    layer = None if layers is None else layers[keep]
    return _Splats(p, n, r, u0, v0, col, fx, fy, o, layer)


def _orient(
    p: NDArray[np.float32], n: NDArray[np.float32], colors: NDArray[np.float64], shading: bool
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Step 2: normals turned toward the camera, the shaded colours, the footprint normals.

    p, n : (m, 3) float32, camera frame (``n`` is modified in place); colors : (m, 3).
    Returns ``(footprint_n, cos, dist, shaded)``: footprint normals (m, 3),
    the cosine between them and the direction to the camera (m,), at least
    ``_MIN_COS`` (discs nearly edge-on are tilted back toward the viewer, so
    noisy or grazing normals cannot shrink a splat to a line and open holes;
    shading keeps the true normal), the distance to the camera (m,) in the
    cloud's unit, and the shaded RGB (m, 3) in [0, 1] (:func:`_shade`).
    """
    # two-sided: turn every normal toward the camera
    ndp = np.einsum("ij,ij->i", n, p)
    n[ndp > 0] *= -1
    shaded = _shade(p, n, colors.astype(np.float32), shading)
    dist = np.linalg.norm(p, axis=1)
    view = -p / dist[:, None]
    cos = np.einsum("ij,ij->i", n, view)
    steep = cos < _MIN_COS
    if steep.any():
        side = n[steep] - cos[steep, None] * view[steep]
        side /= np.maximum(np.linalg.norm(side, axis=1, keepdims=True), 1e-12)
        n[steep] = side * np.sqrt(1 - _MIN_COS**2) + view[steep] * _MIN_COS
        cos[steep] = _MIN_COS
    return n, cos, dist, shaded


class _Footprints(NamedTuple):
    """Each splat's screen-space footprint (m splats, float32)."""

    z: NDArray[np.float32]  # (m,) centre depth (camera z), cloud unit
    r: NDArray[np.float32]  # (m,) support radius, cloud unit
    qa: NDArray[np.float32]  # (m,) conic: the weight is exp(-q / 2),
    qb: NDArray[np.float32]  # q = qa du^2 + 2 qb du dv + qc dv^2, (du, dv) in pixels
    qc: NDArray[np.float32]
    va: NDArray[np.float32]  # (m,) screen variance along u, pixels^2
    vc: NDArray[np.float32]  # (m,) screen variance along v, pixels^2
    norm: NDArray[np.float32]  # (m,) EWA normalisation of the weight
    gu: NDArray[np.float32]  # (m,) depth change per pixel along u, cloud unit
    gv: NDArray[np.float32]  # (m,) depth change per pixel along v, cloud unit
    eps: NDArray[np.float32]  # (m,) visibility offset, cloud unit


def _footprints(
    p: NDArray[np.float32],
    n: NDArray[np.float32],
    r: NDArray[np.float32],
    cos: NDArray[np.float32],
    dist: NDArray[np.float32],
    fx: np.float32,
    fy: np.float32,
    depth_offset: float,
) -> _Footprints:
    """Step 3: the EWA resampling filter of every disc (Zwicker et al. 2001).

    p, n : (m, 3) float32 centres and footprint normals, camera frame;
    r : (m,) radii; cos, dist : (m,) from :func:`_orient`; fx, fy in pixels;
    depth_offset in radii. The disc's object-space Gaussian (sigma ``r / 2``)
    is mapped through the projection's Jacobian ``J = d(pixel) / d(disc
    coords)`` and convolved with the ``_LOWPASS`` screen filter; the disc's
    plane gives the depth as a linear function of the pixel offset.
    """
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
    return _Footprints(z, r, qa, qb, qc, va, vc, norm, gu, gv, eps)


class _Windows(NamedTuple):
    """Each splat's pixel window: the pixel centres within its ellipse's bounding box (m splats)."""

    c0: NDArray[np.intp]  # (m,) first column
    r0: NDArray[np.intp]  # (m,) first row
    nu: NDArray[np.intp]  # (m,) columns, at least 1
    nv: NDArray[np.intp]  # (m,) rows, at least 1
    fu: NDArray[np.float32]  # (m,) column offset of the first pixel centre from the splat's, pixels
    fv: NDArray[np.float32]  # (m,) row offset, pixels
    inside: NDArray[np.bool_]  # (m,) the whole window lies in the image


def _windows(
    u0: NDArray[np.float32],
    v0: NDArray[np.float32],
    va: NDArray[np.float32],
    vc: NDArray[np.float32],
    W: int,
    H: int,
) -> _Windows:
    """Step 4: pixel windows of ``_CUT`` screen sigmas (``va``, ``vc`` in pixels^2), at most
    ``_MAX_HALF`` pixels each side of the centre ``(u0, v0)``, in a ``W`` x ``H`` image."""
    eu = np.minimum(_CUT * np.sqrt(va), _MAX_HALF)
    ev = np.minimum(_CUT * np.sqrt(vc), _MAX_HALF)
    c0 = np.ceil(u0 - eu).astype(np.intp)
    r0 = np.ceil(v0 - ev).astype(np.intp)
    nu = np.maximum(np.floor(u0 + eu).astype(np.intp) - c0 + 1, 1)
    nv = np.maximum(np.floor(v0 + ev).astype(np.intp) - r0 + 1, 1)
    fu = (c0 - u0).astype(np.float32)  # offset of the window's first pixel centre
    fv = (r0 - v0).astype(np.float32)
    inside = (c0 >= 0) & (c0 + nu <= W) & (r0 >= 0) & (r0 + nv <= H)
    return _Windows(c0, r0, nu, nv, fu, fv, inside)


# one fragment of a splat: (pixel indices (f,), depth, weight, splat indices (b,)), with
# depth and weight (b, rows, cols) float32
_Fragments = tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.float32], NDArray[np.intp]]


def _visibility_pass(
    fp: _Footprints, win: _Windows, W: int, H: int, layer: NDArray[np.intp] | None = None
) -> tuple[NDArray[np.float32], NDArray[np.float32], list[_Fragments]]:
    """Step 5: rasterise every splat; per pixel, the front depth and the coverage.

    Returns ``(zbuf, wall, fragments)``: ``zbuf`` (H*W + 1,) float32 the
    smallest ``depth + eps`` of the fragments inside a footprint (inf where
    none, ``_FAR`` or more where only outside ones), ``wall`` (H*W + 1,)
    float32 the summed weight of every fragment, hidden or not (with ``layer``,
    the splats' labels (m,): each layer's sum over its median, :func:`_layered`), and
    the fragments, block by block, for :func:`_accumulate`. Index ``H*W`` is a
    spare pixel collecting the fragments that fall off the image.
    """
    zbuf = np.full(H * W + 1, np.inf, np.float32)
    n_layers = 1 if layer is None else int(layer.max(initial=0)) + 1
    wall = np.zeros((n_layers, H * W + 1), np.float32)  # coverage: every fragment, hidden or not
    fragments = []
    for m, ou, ov in _blocks(win.nu, win.nv):
        pix, depth, w, front = _rasterise(fp, win, m, ou, ov, W, H)
        np.minimum.at(zbuf, pix, front.ravel())
        if layer is None:
            np.add.at(wall[0], pix, w.ravel())
        else:  # one flat index per (layer, pixel)
            at = np.broadcast_to(layer[m, None, None] * (H * W + 1), w.shape).ravel() + pix
            np.add.at(wall.reshape(-1), at, w.ravel())
        fragments.append((pix, depth, w, m))
    return zbuf, (wall[0] if layer is None else _layered(wall)), fragments


def _layered(wall: NDArray[np.float32]) -> NDArray[np.float32]:
    """(size,) the layers' summed weights (L, size) each over its median on the pixels it
    covers (the spare last pixel left out); a layer covering less than a tenth of what the
    largest covers takes the largest's median."""
    covered = (wall[:, :-1] > 0).sum(axis=1)
    largest = int(np.argmax(covered))
    if covered[largest] == 0:
        return wall.sum(axis=0)

    def median(k: int) -> float:
        row = wall[k, :-1]
        return float(np.median(row[row > 0]))

    ref = median(largest)
    out = np.zeros(wall.shape[1], np.float32)
    for k in range(len(wall)):
        if covered[k] == 0:
            continue
        m = median(k) if 10 * covered[k] >= covered[largest] else ref
        out += wall[k] / np.float32(m)
    return out


def _blocks(
    nu: NDArray[np.intp], nv: NDArray[np.intp]
) -> Iterator[tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.intp]]]:
    """Splats grouped by window size ``nu`` x ``nv`` (m,), in blocks of at most ~2e6 fragments.

    Yields ``(members, ou, ov)``: the splat indices of a block (b,) and the
    column (nu,) and row (nv,) offsets of its windows' pixels.
    """
    key = nu.astype(np.int64) * (2 * _MAX_HALF + 2) + nv
    order = np.argsort(key, kind="stable")
    bounds = np.flatnonzero(np.diff(key[order])) + 1
    for members in np.split(order, bounds):
        a, b = int(nu[members[0]]), int(nv[members[0]])
        ou = np.arange(a, dtype=np.intp)
        ov = np.arange(b, dtype=np.intp)
        step = max(1, 2_000_000 // (a * b))  # bounded memory
        for lo in range(0, len(members), step):
            yield members[lo : lo + step], ou, ov


def _rasterise(
    fp: _Footprints,
    win: _Windows,
    m: NDArray[np.intp],
    ou: NDArray[np.intp],
    ov: NDArray[np.intp],
    W: int,
    H: int,
) -> tuple[NDArray[np.intp], NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """The fragments of the splats ``m`` (b,), whose windows are ``len(ov)`` x ``len(ou)`` pixels.

    Returns ``(pix, depth, w, front)``: pixel index (b * rows * cols,) into
    the flat image (``H*W`` off the image); depth (camera z, clamped to one
    radius off the centre's), filter weight (0 beyond ``_CUT`` sigmas) and
    depth-pass value ``depth + eps`` (``_FAR`` added outside the footprint),
    each (b, rows, cols) float32.
    """
    du = win.fu[m, None, None] + ou.astype(np.float32)[None, None, :]  # (m, 1, a)
    dv = win.fv[m, None, None] + ov.astype(np.float32)[None, :, None]  # (m, b, 1)
    q = (fp.qa[m, None, None] * du * du + fp.qc[m, None, None] * dv * dv) + (
        2 * fp.qb[m, None, None] * du
    ) * dv
    w = np.exp(-0.5 * q)
    w -= _FLOOR_W
    np.maximum(w, _ZERO, out=w)  # the cut: 0 beyond _CUT sigmas
    w *= fp.norm[m, None, None]
    rr = fp.r[m, None, None]
    depth = fp.gu[m, None, None] * du + fp.gv[m, None, None] * dv
    np.minimum(depth, rr, out=depth)
    np.maximum(depth, -rr, out=depth)
    depth += fp.z[m, None, None]
    # depth pass value; fragments outside the footprint pushed out of reach
    front = depth + fp.eps[m, None, None]
    front += (w <= 0) * _FAR
    pix = (win.r0[m, None, None] + ov[None, :, None]) * W + (
        win.c0[m, None, None] + ou[None, None, :]
    )
    if not win.inside[m].all():
        cols = win.c0[m, None, None] + ou[None, None, :]
        rows = win.r0[m, None, None] + ov[None, :, None]
        off = (cols < 0) | (cols >= W) | (rows < 0) | (rows >= H)
        pix = np.where(off, H * W, pix)  # fragments off the image land in one spare pixel
    return pix.ravel(), depth, w, front


def _accumulate(
    fragments: list[_Fragments], zbuf: NDArray[np.float32], shaded: NDArray[np.float32], size: int
) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """Step 6: the weighted colour sums of the visible fragments (within eps of the front).

    Returns ``(rgb_sum, wsum)``, (c, size + 1) and (size + 1,) float32, with
    ``c`` the channels of ``shaded`` (m, c) and ``size`` = H*W pixels plus the
    spare one. Zeroes the hidden fragments' weights in place.
    """
    rgb_sum = np.zeros((shaded.shape[1], size + 1), np.float32)
    wsum = np.zeros(size + 1, np.float32)
    for pix, depth, w, m in fragments:
        w *= depth <= zbuf[pix].reshape(depth.shape)  # visibility: within eps of the front
        np.add.at(wsum, pix, w.ravel())
        for c in range(shaded.shape[1]):
            np.add.at(rgb_sum[c], pix, (w * shaded[m, c, None, None]).ravel())
    return rgb_sum, wsum


def _most_opaque(
    fragments: list[_Fragments], wsum: NDArray[np.float32], o: NDArray[np.float32]
) -> NDArray[np.float32]:
    """(size + 1,) per pixel the largest opacity among its visible fragments that weigh at least
    a quarter of its heaviest one: a pixel an opaque splat covers is opaque, whatever fainter
    splats of another layer (a point swapping out) lie on it too. After :func:`_accumulate`."""
    heaviest = np.zeros(len(wsum), np.float32)
    for pix, _, w, _ in fragments:
        np.maximum.at(heaviest, pix, w.ravel())
    top = np.zeros(len(wsum), np.float32)
    for pix, _, w, m in fragments:
        counts = (w > 0) & (w >= 0.25 * heaviest[pix].reshape(w.shape))
        np.maximum.at(top, pix, np.where(counts, o[m, None, None], 0.0).ravel())
    return top


def _normalise(
    rgb_sum: NDArray[np.float32],
    wsum: NDArray[np.float32],
    wall: NDArray[np.float32],
    zbuf: NDArray[np.float32],
    H: int,
    W: int,
) -> tuple[NDArray[np.float32], NDArray[np.float32], NDArray[np.float32]]:
    """Step 7: the images of :func:`splat` from the sums (the spare pixel dropped).

    Returns ``(rgb, weight, depth)``: ``rgb_sum / wsum`` (H, W, c) where
    ``wsum > 0``, else 0; the coverage ``wall`` (H, W); the front depth
    ``zbuf`` (H, W), inf where no footprint landed (modifies ``zbuf``).
    """
    zbuf[zbuf >= 0.5 * _FAR] = np.inf
    rgb_sum, wsum = rgb_sum[:, :-1], wsum[:-1]
    c = rgb_sum.shape[0]
    image = np.zeros((H * W, c), np.float32)
    hit = np.flatnonzero(wsum > 0)
    image[hit] = (rgb_sum[:, hit] / wsum[hit]).T
    image = image.reshape(H, W, c)
    weight = wall[:-1].reshape(H, W)
    return image, weight, zbuf[:-1].reshape(H, W)


def coverage(weight: NDArray[np.float32], reference: float | None = None) -> NDArray[np.float32]:
    """Alpha from the summed splat weight of :func:`splat`.

    Parameters
    ----------
    weight : (H, W) float32
        Summed weight per pixel (0 where nothing landed).
    reference : float, optional
        The weight inside one closed surface; default its median over the covered pixels
        (1 for a layered :func:`splat`'s weight).

    Returns
    -------
    (H, W) float32
        In [0, 1]: full where the weight reaches half the reference, proportionally less
        toward the silhouette, 0 where nothing landed.
    """
    covered = weight[weight > 0]
    if not covered.size:
        return np.zeros_like(weight)
    ref = 0.5 * (float(np.median(covered)) if reference is None else reference)
    return np.clip(weight / ref, 0.0, 1.0).astype(np.float32)
