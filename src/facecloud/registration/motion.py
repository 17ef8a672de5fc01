"""Rigid motions as 4x4 matrices: the in-between frames of the global motion, angles, clean-up."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from facecloud.errors import InputError

__all__ = ["interpolate_rigid", "orthonormalize", "rotation_angle_deg", "translation"]


def interpolate_rigid(
    T: ArrayLike, t: float, *, center: ArrayLike | None = None
) -> NDArray[np.float64]:
    """The rigid motion a fraction ``t`` of the way from identity to ``T`` (4, 4).

    Default: the **screw motion** (exponential map of SE(3)): ``exp(t log T)``.
    Every point turns about one fixed axis at constant angular velocity while
    sliding along it, and the path does not depend on where the coordinate
    origin is (a scan's origin is the sensor, a metre from the face, where a
    "rotate about the origin, translate linearly" path would swing the face
    sideways).

    With ``center`` (3,), e.g. the source face's centroid: that point moves
    on a straight line while the rotation is slerped about it (also constant
    angular velocity).

    ``t = 0`` gives the identity and ``t = 1`` gives ``T`` exactly; other
    ``t`` (also outside [0, 1]) extrapolate along the same motion.

    Parameters
    ----------
    T : (4, 4) array_like
        A finite rigid motion (its rotation part a proper rotation).
    t : float
        The fraction of the way.
    center : (3,) array_like, optional
        The point that moves on a straight line, in ``T``'s source frame (same unit).

    Returns
    -------
    (4, 4) float64
        A new array (also for ``t = 1``).

    Raises
    ------
    InputError
        ``T`` is not a finite 4x4.
    """
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise InputError(f"T must be a finite 4x4 transform, got shape {T.shape}")
    t = float(t)
    if t == 0.0:
        return np.eye(4)
    if t == 1.0:
        return T.copy()
    omega = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    out = np.eye(4)
    out[:3, :3] = Rotation.from_rotvec(t * omega).as_matrix()
    if center is not None:
        c = np.asarray(center, dtype=np.float64).reshape(3)
        moved = T[:3, :3] @ c + T[:3, 3]
        ct = c + t * (moved - c)
        out[:3, 3] = ct - out[:3, :3] @ c
        return out
    u = np.linalg.solve(_left_jacobian(omega), T[:3, 3])  # log: translation part of the twist
    out[:3, 3] = _left_jacobian(t * omega) @ (t * u)
    return out


def _left_jacobian(omega: NDArray[np.float64]) -> NDArray[np.float64]:
    """V(omega) of the SE(3) exponential: exp((omega, u)) has translation V u."""
    th = float(np.linalg.norm(omega))
    W = np.array(
        [[0.0, -omega[2], omega[1]], [omega[2], 0.0, -omega[0]], [-omega[1], omega[0], 0.0]]
    )
    if th < 1e-6:
        return np.eye(3) + 0.5 * W + W @ W / 6.0
    return np.eye(3) + (1 - np.cos(th)) / th**2 * W + (th - np.sin(th)) / th**3 * (W @ W)


def rotation_angle_deg(T: ArrayLike) -> float:
    """Angle of the rotation part of a 4x4 (or 3x3) transform.

    Parameters
    ----------
    T : (4, 4) or (3, 3) array_like
        Its upper-left 3x3 is taken as a rotation.

    Returns
    -------
    float
        Degrees in [0, 180].
    """
    R = np.asarray(T, dtype=np.float64)[:3, :3]
    return float(np.degrees(np.linalg.norm(Rotation.from_matrix(R).as_rotvec())))


def orthonormalize(T: NDArray[np.float64]) -> NDArray[np.float64]:
    """Nearest proper rotation (SVD polar factor) with the translation kept.

    Parameters
    ----------
    T : (4, 4) float64
        A near-rigid transform (the bottom row is ignored).

    Returns
    -------
    (4, 4) float64
        A new rigid transform, ``det(R) = +1``, bottom row ``(0, 0, 0, 1)``.
    """
    U, _, Vt = np.linalg.svd(T[:3, :3])
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    out = np.eye(4)
    out[:3, :3] = R
    out[:3, 3] = T[:3, 3]
    return out


def translation(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """The transform that translates by ``t``.

    Parameters
    ----------
    t : (3,) float64
        The translation (any unit).

    Returns
    -------
    (4, 4) float64
        Identity rotation, translation ``t``.
    """
    T = np.eye(4)
    T[:3, 3] = t
    return T
