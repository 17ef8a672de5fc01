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

__all__ = [
    "MAX_PIXELS",
    "SceneBounds",
    "check_image_size",
    "face_down",
    "fit_camera",
    "look_at",
    "shown",
]

MAX_PIXELS = 4096 * 4096
"""Largest image rendered (width x height): the renderer needs about 100 bytes a pixel."""


def check_image_size(
    width: object, height: object, names: tuple[str, str] = ("width", "height")
) -> None:
    """Refuse an image size before anything is allocated.

    Parameters
    ----------
    width, height : int
        Whole pixels, at least 1, at most :data:`MAX_PIXELS` in all.
    names : (str, str)
        Where the two values came from (in messages, e.g. ``"--width"``).

    Raises
    ------
    InputError
        A size that is not a positive whole number, or too many pixels.
    """
    for value, name in ((width, names[0]), (height, names[1])):
        if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 1:
            raise InputError(f"{name} must be a positive whole number of pixels, got {value!r}")
    if int(width) * int(height) > MAX_PIXELS:  # type: ignore[call-overload]
        raise InputError(
            f"{names[0]} x {names[1]} = {width} x {height} is {int(width) * int(height)} pixels "  # type: ignore[call-overload]
            f"(at most {MAX_PIXELS}, e.g. 4096 x 4096: rendering takes about 100 bytes a pixel)"
        )


def _unit(v: NDArray[np.float64]) -> NDArray[np.float64]:
    n = np.linalg.norm(v)
    return v / n if n > 0 else v


def look_at(
    position: ArrayLike, target: ArrayLike, down: ArrayLike = (0.0, 1.0, 0.0)
) -> NDArray[np.float64]:
    """The pose of a camera at ``position`` looking at ``target``.

    Parameters
    ----------
    position, target : (3,) array_like
        Cloud frame.
    down : (3,) array_like
        The cloud-frame direction that should point down the image (OpenCV's +y); it only
        needs to be roughly perpendicular to the view (parallel: another axis is taken).

    Returns
    -------
    (4, 4) float64
        ``T_cloud_camera``: camera (OpenCV axes, z along the view) -> cloud frame.

    Raises
    ------
    InputError
        ``position`` equals ``target``.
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


def _bounding_sphere(xyz: ArrayLike) -> tuple[NDArray[np.float64], float]:
    """Centre (3,) and radius of a sphere holding every point (centre of the bounding box)."""
    pts = as_points(xyz)
    if not len(pts):
        raise InputError("cannot fit a view to an empty cloud")
    centre = 0.5 * (pts.min(axis=0) + pts.max(axis=0))
    radius = float(np.sqrt(((pts - centre) ** 2).sum(axis=1).max()))
    return centre, max(radius, 1e-9)


class SceneBounds:
    """What :func:`fit_camera` needs of a sequence, gathered one cloud at a time.

    For a sequence too long to hold (``render DIR``): :meth:`add` each cloud, then pass the
    bounds to :func:`fit_camera` instead of the clouds; memory is independent of the frame
    count (per cloud, the few points of its convex hull that can be farthest from any
    centre). The camera is the one :func:`fit_camera` fits to the whole list.

    Attributes
    ----------
    lo, hi : (3,) float64 or None
        Bounding box of the shown points added (:func:`shown`), cloud frame.
    far : list of (m, 3) float64
        Per cloud, its hull points.
    normal_sum : (3,) float64
    normal_count : int
        Sum and count of the normals added.
    sensor : Camera or None
        The first cloud's camera.
    first : PointCloud or None
        The first non-empty cloud.
    n_clouds : int
    """

    def __init__(self) -> None:
        self.lo: NDArray[np.float64] | None = None
        self.hi: NDArray[np.float64] | None = None
        self.far: list[NDArray[np.float64]] = []
        self.normal_sum = np.zeros(3)
        self.normal_count = 0
        self.sensor: Camera | None = None
        self.first: PointCloud | None = None
        self.n_clouds = 0

    def add(self, cloud: PointCloud) -> None:
        """Take ``cloud``'s shown extent, normals and (for the first cloud) camera and shape into
        account.
        """
        if self.n_clouds == 0:
            self.sensor = cloud.camera
        self.n_clouds += 1
        if cloud.normals is not None and len(cloud):
            self.normal_sum = self.normal_sum + cloud.normals.sum(axis=0)
        if cloud.normals is not None:
            self.normal_count += len(cloud)
        if not len(cloud):
            return
        if self.first is None:
            self.first = cloud
        xyz = shown(cloud)
        lo, hi = xyz.min(axis=0), xyz.max(axis=0)
        self.lo = lo if self.lo is None else np.minimum(self.lo, lo)
        self.hi = hi if self.hi is None else np.maximum(self.hi, hi)
        self.far.append(_hull_points(xyz))

    def sphere(self) -> tuple[NDArray[np.float64], float]:
        """Centre (3,) float64 and radius (float, >= 1e-9) of a sphere about the bounding box's
        centre holding every shown point added.

        Raises
        ------
        InputError
            No point was added.
        """
        if self.lo is None or self.hi is None:
            raise InputError("cannot fit a view to an empty cloud")
        centre = 0.5 * (self.lo + self.hi)
        pts = np.concatenate(self.far)
        radius = float(np.sqrt(((pts - centre) ** 2).sum(axis=1).max()))
        return centre, max(radius, 1e-9)


def shown(cloud: PointCloud) -> NDArray[np.float64]:
    """The points a render shows, what a view is fitted to.

    Parameters
    ----------
    cloud : PointCloud

    Returns
    -------
    (m, 3) float64
        Those with ``opacity`` > 0 (every point when the cloud has no ``opacity`` attribute or
        none is shown).
    """
    if "opacity" not in cloud.attributes or not len(cloud):
        return cloud.xyz
    a = np.asarray(cloud.attributes["opacity"]).reshape(len(cloud), -1)[:, 0]
    keep = a > 0.0  # as the renderer selects (facecloud.render.image.render)
    return cloud.xyz[keep] if keep.any() else cloud.xyz


def _hull_points(xyz: NDArray[np.float64]) -> NDArray[np.float64]:
    """The points that can be the farthest from some centre: the convex hull's vertices
    (and the points Qhull found on its facets); all points when there is no hull (flat)."""
    if len(xyz) < 16:
        return xyz
    from scipy.spatial import ConvexHull, QhullError

    try:
        hull = ConvexHull(xyz, qhull_options="Qc")
    except (QhullError, ValueError):
        return xyz
    keep = np.union1d(hull.vertices, hull.coplanar[:, 0] if len(hull.coplanar) else [])
    return xyz[keep.astype(np.intp)]


def fit_camera(
    clouds: PointCloud | Sequence[PointCloud] | SceneBounds,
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
    """A camera whose view holds the shown points of ``clouds``, orbited by azimuth/elevation.

    Parameters
    ----------
    clouds : PointCloud, sequence of PointCloud, or SceneBounds
        Points at ``opacity`` 0 are left out (:func:`shown`).
    width, height : int
        Image size, pixels (:func:`check_image_size`).
    azimuth : float
        Degrees; moves the camera toward its right, i.e. toward the face's left side.
    elevation : float
        Degrees; raises it to look from above. The orbit is about the sphere centre.
    sensor : Camera, optional
        Default: the first cloud's ``camera``.
    down : (3,) array_like, optional
        Overrides the image-down direction (cloud frame).
    margin : float
        Free border, as a fraction of the bounding sphere.
    roll : float
        Degrees; turns the picture counter-clockwise about the view axis.

    Returns
    -------
    Camera
        ``width`` x ``height``, ``T_cloud_camera`` in the clouds' frame.

    Raises
    ------
    InputError
        No points, or a bad image size.

    Notes
    -----
    Viewing direction, in order of preference:

    1. ``sensor``: the camera IS the sensor (its position and orientation; orbited about the
       sphere centre when asked); only the focal length and principal point are refitted,
       so the points' extent in its image fills the picture. A scan, its prepared cloud and
       a morph frame carrying the same sensor are seen from the same place, and points
       stray in depth (along the rays) do not move the view. When a point lies behind the
       sensor: the camera sits on the line from the centre to the sensor, at least 5 sphere
       radii away, with the sensor's image "down", and the zoom holds the bounding sphere.
    2. the mean of the normals (outward, toward the viewer): the camera sits in front of
       the face at 5 sphere radii;
    3. the scan convention: the face looks toward -z, so the camera looks along +z.

    Image "down" (without ``sensor``): the cloud frame's +y (down in a scan's OpenCV
    frame), unless the face's own long axis (its principal axis across the view, a face
    being taller than wide) lies along another axis of the cloud frame: then that axis,
    signed by the nose (:func:`face_down`), so a face captured sideways is upright.
    """
    check_image_size(width, height)
    if isinstance(clouds, SceneBounds):
        bounds = clouds
        if bounds.first is None:
            raise InputError("cannot fit a view to an empty cloud")
        centre, radius = bounds.sphere()
        nsum, count, first = bounds.normal_sum, bounds.normal_count, bounds.first
        if sensor is None:
            sensor = bounds.sensor
        extreme = np.concatenate(bounds.far)
    else:
        seq = [clouds] if isinstance(clouds, PointCloud) else list(clouds)
        if not seq or not any(len(c) for c in seq):
            raise InputError("cannot fit a view to an empty cloud")
        xyz = np.concatenate([shown(c) for c in seq if len(c)])
        centre, radius = _bounding_sphere(xyz)
        nsum = sum(
            (c.normals.sum(axis=0) for c in seq if c.normals is not None and len(c)), np.zeros(3)
        )
        count = sum(len(c) for c in seq if c.normals is not None)
        first = next(c for c in seq if len(c))
        if sensor is None:
            sensor = seq[0].camera
        extreme = xyz
    if sensor is not None:
        pose = _orbit_pose(_turned(sensor.T_cloud_camera, down), centre, azimuth, elevation, roll)
        exact = _sensor_view(pose, extreme, width, height, margin)
        if exact is not None:
            return exact
    if radius <= 1e-9 * max(1.0, float(np.abs(centre).max())):  # one point: a unit-radius view
        radius = 1.0
    back, dist, default_down = _view_direction(nsum, count, centre, radius, sensor)
    if down is not None:
        d = np.asarray(down, dtype=np.float64).reshape(3)
    elif sensor is None:
        d = face_down(first.xyz, back, default_down)
    else:
        d = default_down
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


def _turned(T_cloud_camera: NDArray[np.float64], down: ArrayLike | None) -> NDArray[np.float64]:
    """(4, 4) the pose turned about its view axis so that image-down is ``down`` (3,) made
    perpendicular to the view (unchanged without ``down`` or when it is along the view)."""
    T = np.asarray(T_cloud_camera, dtype=np.float64).copy()
    if down is None:
        return T
    z = T[:3, 2]
    d = np.asarray(down, dtype=np.float64).reshape(3)
    y = d - (d @ z) * z
    if np.linalg.norm(y) < 1e-9 * max(np.linalg.norm(d), 1.0):
        return T
    y = _unit(y)
    T[:3, 0], T[:3, 1] = np.cross(y, z), y
    return T


def _orbit_pose(
    T_cloud_camera: NDArray[np.float64],
    centre: NDArray[np.float64],
    azimuth: float,
    elevation: float,
    roll: float,
) -> NDArray[np.float64]:
    """(4, 4) the camera pose ``T_cloud_camera`` orbited about ``centre`` (3,), degrees as in
    :func:`fit_camera`: ``azimuth`` about the camera's up axis (toward its right),
    then ``elevation`` (clipped to +-89) about its right axis (toward its up), then
    ``roll`` about its view axis (the picture turns counter-clockwise)."""
    from scipy.spatial.transform import Rotation

    T = np.asarray(T_cloud_camera, dtype=np.float64).copy()
    up = -T[:3, 1]
    R = Rotation.from_rotvec(np.radians(azimuth) * _unit(up)).as_matrix()
    right = R @ T[:3, 0]
    el = np.radians(np.clip(elevation, -89.0, 89.0))
    R = Rotation.from_rotvec(-el * _unit(right)).as_matrix() @ R
    T[:3, :3] = R @ T[:3, :3]
    T[:3, 3] = centre + R @ (T[:3, 3] - centre)
    if roll:
        c, s = np.cos(np.radians(roll)), np.sin(np.radians(roll))
        x, y = T[:3, 0].copy(), T[:3, 1].copy()
        T[:3, 0], T[:3, 1] = c * x + s * y, -s * x + c * y
    return T


def _sensor_view(
    T_cloud_camera: NDArray[np.float64],
    xyz: NDArray[np.float64],
    width: int,
    height: int,
    margin: float,
) -> Camera | None:
    """A camera at the pose ``T_cloud_camera`` with intrinsics fitted to ``xyz`` (n, 3,
    cloud frame), or None.

    The points are projected from the pose (normalised image coordinates
    ``x / z``, ``y / z``); the circle round their bounding box, grown by
    ``margin`` of its radius, is scaled into the picture's shorter side and
    centred (one focal length for both axes: about the scale of a view fitted
    to the bounding sphere, without the depth). ``xyz`` needs only the points
    that can be extreme in an image (a convex hull's vertices, :class:`SceneBounds`).
    None when a point lies behind or nearly at the sensor (z below 1 % of the
    points' farthest depth), or the box is degenerate.
    """
    T = np.linalg.inv(T_cloud_camera)
    p = xyz @ T[:3, :3].T + T[:3, 3]
    z = p[:, 2]
    if not len(z) or z.min() <= 0.01 * z.max():
        return None
    u, v = p[:, 0] / z, p[:, 1] / z
    lo, hi = np.array([u.min(), v.min()]), np.array([u.max(), v.max()])
    size = np.maximum(hi - lo, 1e-9 * max(1.0, float(np.abs(hi).max())))
    f = float(min(width, height) / (np.hypot(*size) * (1.0 + margin)))
    mid = 0.5 * (lo + hi)
    return Camera(
        fx=f,
        fy=f,
        cx=(width - 1) / 2.0 - f * float(mid[0]),
        cy=(height - 1) / 2.0 - f * float(mid[1]),
        width=int(width),
        height=int(height),
        T_cloud_camera=T_cloud_camera,
    )


def _view_direction(
    normal_sum: NDArray[np.float64],
    normal_count: int,
    centre: NDArray[np.float64],
    radius: float,
    sensor: Camera | None,
) -> tuple[NDArray[np.float64], float, NDArray[np.float64]]:
    """Where the un-orbited camera sits: ``(back, dist, down)``.

    ``back`` (3,) unit, from the sphere ``centre`` toward the camera; ``dist``
    its distance (cloud unit, at least 5 sphere radii); ``down`` (3,) the
    default image-down direction. In order of preference: toward ``sensor``,
    along the mean normal (``normal_sum / normal_count``), toward -z (see
    :func:`fit_camera`).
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
        mean_n = normal_sum / max(normal_count, 1)
        back = _unit(mean_n) if np.linalg.norm(mean_n) > 0.2 else np.array([0.0, 0.0, -1.0])
    return back, dist, default_down


ANISOTROPY = 1.2
"""A face's long axis counts when its variance across the view exceeds the short axis's by this factor."""


def face_down(
    xyz: ArrayLike, back: ArrayLike, default: ArrayLike = (0.0, 1.0, 0.0)
) -> NDArray[np.float64]:
    """The image-down direction for a face without a sensor: ``default`` or a cloud-frame axis.

    Parameters
    ----------
    xyz : (n, 3) array_like
        The face, mm (a subsample is used).
    back : (3,) array_like
        Unit, from the face toward the viewer.
    default : (3,) array_like
        The down used so far (+y).

    Returns
    -------
    (3,) float64
        ``default``, or a signed cloud-frame axis.

    Notes
    -----
    The face's long axis is its first principal axis across the view (faces are taller than
    wide; the variance ratio must exceed :data:`ANISOTROPY`), snapped to the nearest
    cloud-frame axis. When that is ``default``'s axis, or the cue below is ambiguous (or
    fewer than 50 points), ``default`` is returned unchanged (the scans of a camera frame
    keep exactly their view). Otherwise the axis is signed by the nose: the nasal ridge runs
    up from the tip (the midline stands out of the cheeks above the tip, not below it),
    measured 10 and 15 mm from the tip; both must agree.
    """
    pts = as_points(xyz)
    back = _unit(np.asarray(back, dtype=np.float64).reshape(3))
    default = np.asarray(default, dtype=np.float64).reshape(3)
    if len(pts) < 50:
        return default
    pts = pts[:: max(1, len(pts) // 20000)]
    q = pts - pts.mean(axis=0)
    flat = q - np.outer(q @ back, back)
    w, V = np.linalg.eigh(np.cov(flat.T))
    if w[1] <= 0 or w[2] < ANISOTROPY * w[1]:
        return default
    long_axis = V[:, 2]
    axes = np.eye(3)
    across = axes - np.outer(axes @ back, back)
    score = np.abs(across @ long_axis) / np.maximum(np.linalg.norm(across, axis=1), 1e-12)
    k = int(np.argmax(score))
    if abs(default[k]) == np.linalg.norm(default) or score[k] < 0.9:
        return default
    up = _nose_up(q, back, axes[k])
    if up == 0:
        return default
    return -up * axes[k]


def _nose_up(q: NDArray[np.float64], back: NDArray[np.float64], axis: NDArray[np.float64]) -> int:
    """+1 when ``axis`` points up the face (from the nose tip toward the forehead), -1 down, 0 unsure.

    ``q`` (n, 3): points minus their mean, mm; ``back`` toward the viewer.
    """
    from scipy.spatial import cKDTree

    v_dir = _unit(axis - (axis @ back) * back)
    lateral = np.cross(back, v_dir)
    depth, v, lat = q @ back, q @ v_dir, q @ lateral
    central = np.flatnonzero(
        (np.abs(lat - np.median(lat)) < 60.0) & (np.abs(v - np.median(v)) < 60.0)
    )
    if len(central) < 12:
        return 0
    _, nb = cKDTree(q).query(q[central], k=12)
    tip = central[int(np.argmax(depth[nb].mean(axis=1)))]

    def ridge(offset: float) -> float:
        band = np.abs(v - (v[tip] + offset)) < 3.0
        d_lat = np.abs(lat - lat[tip])
        mid, side = band & (d_lat < 3.0), band & (np.abs(d_lat - 15.0) < 3.0)
        if mid.sum() < 1 or side.sum() < 2:
            return np.nan
        return float(np.median(depth[mid]) - np.median(depth[side]))

    votes = [ridge(+d) - ridge(-d) for d in (10.0, 15.0)]
    if not all(np.isfinite(votes)) or min(abs(x) for x in votes) < 2.0:
        return 0
    signs = {int(np.sign(x)) for x in votes}
    return signs.pop() if len(signs) == 1 else 0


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
