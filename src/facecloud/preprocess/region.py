"""Step 4 of preprocessing: crop to the face region around a robust centre."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud
from facecloud.errors import InputError
from facecloud.preprocess.outliers import Kept, keep_all

__all__ = ["crop", "face_centre"]


def face_centre(cloud: PointCloud, k: int = 32, tree: cKDTree | None = None) -> NDArray[np.float64]:
    """A robust face centre.

    Parameters
    ----------
    cloud : PointCloud
    k : int
        Neighbourhood of the median filter.
    tree : cKDTree, optional
        Built on the cloud's points.

    Returns
    -------
    (3,) float64
        Cloud frame and unit. With a camera: the point nearest the sensor (the nose tip of a
        face turned toward it) after a median filter over each point's ``k`` neighbours: the
        winner is the neighbourhood with the nearest median, and the centre the point
        realising that median, so clumps of fewer than ``k / 2`` stray points in front of
        the face cannot win. Without a camera (or ``k`` points or fewer): the
        coordinate-wise median of the points.

    Raises
    ------
    InputError
        An empty cloud.
    """
    pts = cloud.xyz
    if len(pts) == 0:
        raise InputError("cannot find the centre of an empty cloud")
    if cloud.camera is None or len(pts) <= k:
        return np.median(pts, axis=0)
    dist = np.linalg.norm(pts - cloud.camera.position, axis=1)
    tree = cKDTree(pts) if tree is None else tree
    _, idx = tree.query(pts, k=k, workers=-1)
    med = np.partition(dist[idx], k // 2, axis=1)[:, k // 2]
    best = int(np.argmin(med))
    at_median = idx[best, np.argsort(dist[idx[best]])[k // 2]]  # the neighbour realising it
    return pts[at_median].copy()


def crop(
    cloud: PointCloud, radius: float, centre: ArrayLike | None = None, tree: cKDTree | None = None
) -> Kept:
    """Indices of the points within ``radius`` of ``centre``.

    Parameters
    ----------
    cloud : PointCloud
    radius : float
        Cloud unit; ``<= 0`` keeps everything.
    centre : (3,) array_like, optional
        Cloud frame; default :func:`face_centre`.
    tree : cKDTree, optional
        Built on the cloud's points.

    Returns
    -------
    (m,) intp
        Ascending.
    """
    if radius <= 0:
        return keep_all(len(cloud))
    c = (
        face_centre(cloud, tree=tree)
        if centre is None
        else np.asarray(centre, dtype=np.float64).reshape(3)
    )
    return np.flatnonzero(np.linalg.norm(cloud.xyz - c, axis=1) <= radius).astype(np.intp)
