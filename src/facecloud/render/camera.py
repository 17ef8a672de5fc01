"""Virtual cameras for rendering: look-at, orbit, and a view fitted to a face.

All cameras are :class:`facecloud.cloud.Camera` (OpenCV convention: x right,
y down, z forward; pixel centres at integer coordinates), with
``T_cloud_camera`` placing the camera in the cloud's frame.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.cloud import Camera, PointCloud, as_points
from facecloud.errors import InputError

__all__ = ["bounding_sphere", "fit_camera", "look_at"]


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def look_at(
    position: ArrayLike, target: ArrayLike, down: ArrayLike = (0.0, 1.0, 0.0)
) -> NDArray[np.float64]:
    """(4, 4) ``T_cloud_camera`` of a camera at ``position`` looking at ``target``.

    ``down`` (3,) is the cloud-frame direction that should point down the image
    (OpenCV's +y); it only needs to be roughly perpendicular to the view.
    """
    c = np.asarray(position, dtype=np.float64).reshape(3)
    z = _unit(np.asarray(target, dtype=np.float64).reshape(3) - c)
    if not np.linalg.norm(z):
        raise InputError("look_at: camera position equals its target")
    d = np.asarray(down, dtype=np.float64).reshape(3)
    x = np.cross(d, z)
    if np.linalg.norm(x) < 1e-9 * max(np.linalg.norm(d), 1.0):  # down parallel to view
        x = np.cross(np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0]), z)
    x = _unit(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, y, z, c
    return T


def bounding_sphere(xyz: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """Centre (3,) and radius of a sphere holding every point (centre of the bounding box)."""
    pts = as_points(xyz)
    if not len(pts):
        raise InputError("cannot fit a view to an empty cloud")
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    radius = float(np.sqrt(((pts - centre) ** 2).sum(axis=1).max()))
    return centre, max(radius, 1e-9)


def fit_camera(
    clouds: PointCloud | Sequence[PointCloud],
    *,
    width: int = 512,
    height: int = 512,
    azimuth: float = 0.0,
    elevation: float = 0.0,
    sensor: Camera | None = None,
    down: ArrayLike | None = None,
    margin: float = 0.05,
    roll: float = 0.0,
) -> Camera:
    """A camera whose view holds the bounding sphere of ``clouds``, orbited by azimuth/elevation.

    Viewing direction, in order of preference:

    1. ``sensor`` (default: the first cloud's ``camera``): the camera sits on the
       line from the cloud centre to the sensor, at the sensor's distance, with
       the sensor's image "down"; only the zoom is refitted (a sensor image is
       mostly background).
    2. the mean of the normals (outward, toward the viewer): the camera sits in
       front of the face at 5 sphere radii;
    3. the scan convention: the face looks toward -z, so the camera looks along +z.

    ``roll`` (degrees) turns the picture counter-clockwise about the view axis
    (for data whose "up" is not the frame's -y).
    ``down`` (3,) overrides the image-down direction (default: the sensor's +y,
    else the cloud frame's +y, which is down in a scan's OpenCV frame).
    ``azimuth`` (degrees) moves the camera toward its right, i.e. toward the
    face's left side; ``elevation`` (degrees) raises it to look from above. The
    orbit is about the sphere centre. ``margin`` is the free border, as a
    fraction of the sphere.
    """
    seq = [clouds] if isinstance(clouds, PointCloud) else list(clouds)
    if not seq or not any(len(c) for c in seq):
        raise InputError("cannot fit a view to an empty cloud")
    xyz = np.concatenate([c.xyz for c in seq if len(c)])
    centre, radius = bounding_sphere(xyz)
    if radius <= 1e-9 * max(1.0, float(np.abs(centre).max())):  # one point: a unit-radius view
        radius = 1.0
    if sensor is None:
        sensor = seq[0].camera
    back, dist, default_down = _view_direction(seq, centre, radius, sensor)
    d = default_down if down is None else np.asarray(down, dtype=np.float64).reshape(3)
    T = _orbit(centre, dist, back, d, azimuth, elevation, roll)
    half_angle = np.arcsin(min(radius * (1.0 + margin) / dist, 0.999))
    f = 0.5 * min(width, height) / np.tan(half_angle)
    return Camera(
        fx=f,
        fy=f,
        cx=(width - 1) / 2.0,
        cy=(height - 1) / 2.0,
        width=int(width),
        height=int(height),
        T_cloud_camera=T,
    )


def _view_direction(
    seq: list[PointCloud], centre: NDArray[np.float64], radius: float, sensor: Camera | None
) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
    """Where the un-orbited camera sits: ``(back, dist, down)``.

    ``back`` (3,) unit, from the sphere ``centre`` toward the camera; ``dist``
    its distance (cloud unit, at least 5 sphere radii); ``down`` (3,) the
    default image-down direction. In order of preference: toward ``sensor``,
    along the mean normal of ``seq``, toward -z (see :func:`fit_camera`).
    """
    default_down = np.array([0.0, 1.0, 0.0])
    if sensor is not None:
        to_cam = sensor.position - centre
        dist = float(np.linalg.norm(to_cam))
        back = _unit(to_cam) if dist > radius * 1.01 else -sensor.T_cloud_camera[:3, 2]
        dist = max(dist, 5.0 * radius)
        default_down = sensor.T_cloud_camera[:3, 1].copy()
    else:
        dist = 5.0 * radius
        nsum = sum(
            (c.normals.sum(axis=0) for c in seq if c.normals is not None and len(c)), np.zeros(3)
        )
        count = sum(len(c) for c in seq if c.normals is not None)
        mean_n = nsum / max(count, 1)
        back = _unit(mean_n) if np.linalg.norm(mean_n) > 0.2 else np.array([0.0, 0.0, -1.0])
    return back, dist, default_down


def _orbit(
    centre: NDArray[np.float64],
    dist: float,
    back: NDArray[np.float64],
    down: NDArray[np.float64],
    azimuth: float,
    elevation: float,
    roll: float,
) -> NDArray[np.float64]:
    """(4, 4) ``T_cloud_camera`` of the camera at ``centre + dist * back`` looking at
    ``centre`` with image-down ``down``, orbited by ``azimuth`` and ``elevation`` and
    rolled by ``roll`` (degrees, see :func:`fit_camera`)."""
    # orbit in the un-orbited camera's own axes: right = x, up = -y
    base = look_at(centre + dist * back, centre, down)
    right, up = base[:3, 0], -base[:3, 1]
    az, el = np.radians(azimuth), np.radians(np.clip(elevation, -89.0, 89.0))
    b = np.cos(az) * back + np.sin(az) * right
    b = np.cos(el) * b + np.sin(el) * up
    T = look_at(centre + dist * b, centre, _orbit_down(b, base))
    if roll:
        c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
        x, y = T[:3, 0].copy(), T[:3, 1].copy()
        T[:3, 0], T[:3, 1] = c * x + s * y, -s * x + c * y
    return T


def _orbit_down(back: NDArray[np.float64], base: NDArray[np.float64]) -> NDArray[np.float64]:
    """The image-down vector after orbiting: the base camera's down, kept perpendicular to the view."""
    down = base[:3, 1]
    down = down - (down @ back) * back
    return down if np.linalg.norm(down) > 1e-9 else base[:3, 2]
