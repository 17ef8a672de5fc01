"""Surface noise along the sensor's rays (beyond the paper): depth noise and quantisation steps.

A depth camera's points scatter along its rays (Kinect v2: 4-8 mm depth steps on a face
at 1-1.4 m), which a surfel render shows as lumps and terraces. :func:`denoise` moves
each point along its ray onto the plane its neighbours fit, the neighbours weighted
bilaterally (Fleishman et al. 2003, for points): a Gaussian in their distance (width
``spatial`` spacings) times one in their offset from the point's tangent plane (width
``range_`` times the cloud's noise scale), so that a step of the surface (a lip, a nose
side) is not smoothed across. Moving along the ray keeps every point in its pixel: the
sampling does not part, and the frame of a keyframe still shows the scan's own points
(at most ``max_move`` noise scales from where the sensor saw them). Without a camera
the points move along their normals.

:func:`noise_scale` measures the noise: the median offset of a point's neighbours from
its fitted plane, in units of the median spacing (Kinect v2 captures 0.39; structured
light and the synthetic scans 0.09), which ``[preprocess] denoise = "auto"`` compares
with ``denoise_auto_spacings``.

Unlike the other preprocessing steps this one moves points and needs the planes the
normals stage fits, so :func:`preprocess` (which only selects) leaves it to its callers:
:func:`planes` (for :func:`facecloud.keyframe.prepare_keyframe` and ``facecloud
preprocess``) fits the normals, denoises when :func:`noisy`, and fits them again on the
moved points.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud, surfel_radii
from facecloud.config import PreprocessConfig
from facecloud.errors import InputError
from facecloud.normals import Orientation, normals_and_neighbours

__all__ = ["denoise", "noise_scale", "noisy", "planes"]


def noise_scale(
    xyz: NDArray[np.float64],
    normals: NDArray[np.float64],
    neighbours: NDArray[np.intp],
    sample: int = 2000,
) -> tuple[float, float]:
    """The spacing and surface noise of a cloud, from its plane fits.

    Parameters
    ----------
    xyz, normals : (n, 3) float64
        Points and their unit normals.
    neighbours : (n, k) intp
        The normals stage's k-NN graph (the point itself first).
    sample : int
        At most this many points are measured (evenly strided).

    Returns
    -------
    spacing : float
        Median distance to the nearest other point, cloud unit.
    noise : float
        Median absolute offset of the other neighbours from the point's tangent plane, cloud
        unit.
    """
    at = np.arange(0, len(xyz), max(1, len(xyz) // sample))
    off = xyz[neighbours[at, 1:]] - xyz[at, None, :]
    return _scales(off[:, 0], np.einsum("nkd,nd->nk", off, normals[at]))


def _scales(nearest: NDArray[np.float64], h: NDArray[np.float64]) -> tuple[float, float]:
    """``(spacing, noise)`` from each point's offset (m, 3) to its nearest other neighbour
    and the components ``h`` (m, k) of its offsets to its other neighbours along its normal."""
    return float(np.median(np.linalg.norm(nearest, axis=1))), float(np.median(np.abs(h)))


_ROWS = 1 << 16  # points at a time: no (n, k, 3) array of a 2M-point scan's offsets


def denoise(
    cloud: PointCloud,
    neighbours: NDArray[np.intp],
    iterations: int = 1,
    spatial: float = 2.0,
    range_: float = 2.0,
    max_move: float = 4.0,
) -> PointCloud:
    """``cloud`` with each point moved along its sensor ray onto its neighbours' bilateral plane.

    Parameters
    ----------
    cloud : PointCloud
        With normals.
    neighbours : (n, k >= 4) intp
        Its k-NN graph (the point itself first), e.g.
        :func:`facecloud.normals.normals_and_neighbours`'.
    iterations : int
        Passes over that graph and those tangent planes; the noise scale is re-measured
        each pass. ``<= 0`` returns ``cloud`` as it is.
    spatial : float
        Width of the Gaussian in neighbour distance, in median spacings.
    range_ : float
        Width of the Gaussian in offset from the tangent plane, in noise scales
        (:func:`noise_scale`).
    max_move : float
        No point moves more than this many times the first pass's noise scale in all.

    Returns
    -------
    PointCloud
        The same points in the same order, every attribute kept, normals dropped (fit them
        again on the moved points). The ray is the camera's (from ``cloud.camera``'s
        position), else the point's normal; the move along a ray seen at a grazing angle is
        that of a ray at 72 deg (cosine floored at 0.3).

    Raises
    ------
    InputError
        No normals, or ``neighbours`` not ``(n, >= 4)``.
    """
    if cloud.normals is None:
        raise InputError("denoise needs normals (run the normals stage first)")
    x = np.array(cloud.xyz, dtype=np.float64)
    normals = np.asarray(cloud.normals, dtype=np.float64)
    nb = np.asarray(neighbours, dtype=np.intp)
    if nb.shape[0] != len(x) or nb.ndim != 2 or nb.shape[1] < 4:
        raise InputError(f"neighbours must be ({len(x)}, >= 4), got {nb.shape}")
    if iterations <= 0:
        return cloud
    x0, budget = x.copy(), None
    eye = None if cloud.camera is None else np.asarray(cloud.camera.position, dtype=np.float64)
    blocks = [slice(lo, lo + _ROWS) for lo in range(0, len(x), _ROWS)]
    for _ in range(iterations):
        h, d2, nearest = np.empty(nb.shape), np.empty(nb.shape), np.empty((len(x), 3))
        for b in blocks:
            off = x[nb[b]] - x[b, None, :]  # (rows, k, 3), the point itself first
            h[b] = np.einsum("nkd,nd->nk", off, normals[b])  # offsets from its tangent plane
            d2[b] = np.einsum("nkd,nkd->nk", off, off)
            nearest[b] = off[:, 1]
        spacing, noise = _scales(nearest, h[:, 1:])
        if not (noise > 0 and spacing > 0):
            break
        budget = max_move * noise if budget is None else budget
        along = np.empty(len(x))  # to the plane, along the normal
        for b in blocks:
            w = np.exp(
                -d2[b] / (2.0 * (spatial * spacing) ** 2)
                - h[b] ** 2 / (2.0 * (range_ * noise) ** 2)
            )
            along[b] = np.einsum("nk,nk->n", w, h[b]) / w.sum(axis=1)
        if eye is None:
            ray, move = normals, along
        else:
            ray = x - eye
            ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-300)
            cos = np.einsum("nd,nd->n", normals, ray)
            move = along / np.where(cos < 0, np.minimum(cos, -0.3), np.maximum(cos, 0.3))
        x = x + ray * move[:, None]
        shift = x - x0
        length = np.linalg.norm(shift, axis=1)
        over = length > budget
        x[over] = x0[over] + shift[over] * (budget / length[over])[:, None]
    return cloud.replace(xyz=x, normals=None)


def noisy(cloud: PointCloud, neighbours: NDArray[np.intp], config: PreprocessConfig) -> bool:
    """Whether ``config.denoise`` asks to denoise this cloud.

    Parameters
    ----------
    cloud : PointCloud
        With normals (without: False).
    neighbours : (n, k) intp
        Its k-NN graph (the point itself first).
    config : PreprocessConfig

    Returns
    -------
    bool
        ``denoise = "on"``, or ``"auto"`` and a :func:`noise_scale` noise above
        ``denoise_auto_spacings`` spacings; False with ``"off"`` or no iterations.
    """
    if config.denoise == "off" or config.denoise_iterations <= 0 or cloud.normals is None:
        return False
    if config.denoise == "on":
        return True
    spacing, noise = noise_scale(cloud.xyz, cloud.normals, neighbours)
    return noise > config.denoise_auto_spacings * spacing


def planes(
    cloud: PointCloud, config: PreprocessConfig, k: int = 16, orientation: Orientation = "auto"
) -> tuple[PointCloud, NDArray[np.intp], bool]:
    """The normals stage on a preprocessed cloud, denoised between two plane fits when
    :func:`noisy`.

    Parameters
    ----------
    cloud : PointCloud
    config : PreprocessConfig
        ``denoise``, ``denoise_auto_spacings``, ``denoise_iterations``.
    k, orientation
        As for :func:`facecloud.normals.normals_and_neighbours`.

    Returns
    -------
    cloud : PointCloud
        With normals and the ``curvature`` attribute (of the moved points when denoised).
        A denoised cloud also carries each point's splat radius where the sensor saw it
        (the ``radius`` attribute, :func:`facecloud.cloud.surfel_radii` of the points
        before they moved): denoising draws neighbours together along the rays, and discs
        sized on the moved points part where the scan is sparse (hair seen at a grazing
        angle), which the scan's own discs cover.
    neighbours : (n, k) intp
        Its k-NN graph.
    denoised : bool

    Raises
    ------
    InputError
        As for :func:`facecloud.normals.estimate_normals`.
    """
    fitted, graph = normals_and_neighbours(cloud, k=k, orientation=orientation)
    if not noisy(fitted, graph, config):
        return fitted, graph, False
    radius = surfel_radii(fitted.xyz, neighbours=graph)
    moved = denoise(fitted, graph, iterations=config.denoise_iterations)
    fitted, graph = normals_and_neighbours(moved, k=k, orientation=orientation)
    return fitted.with_attributes(radius=radius), graph, True
