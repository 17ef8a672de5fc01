"""The target cloud, prepared once: kd-tree, median spacing, lazy normals, filtered points, rim flags.

Also the input checks both clouds share (:func:`checked_xyz`, :func:`unit`)
and the kd-tree thread rule (:func:`workers`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud
from facecloud.errors import DegenerateError, InputError
from facecloud.normals import smallest_eigenvector

__all__ = ["PreparedTarget", "checked_xyz", "prepare_target", "unit", "workers"]


def workers(m: int) -> int:
    """``workers=`` for a kd-tree query of ``m`` points.

    Parameters
    ----------
    m : int
        The number of query points.

    Returns
    -------
    int
        -1 (all cores) above 20 000 points, else 1.
    """
    # cKDTree starts threads per call: worth it only for large queries
    return -1 if m > 20_000 else 1


@dataclass(frozen=True, eq=False)
class PreparedTarget:
    """A target cloud with what every ICP iteration needs: kd-tree, spacing, lazy normals.

    Build it with :func:`prepare_target` and pass it to :func:`align` instead
    of a :class:`PointCloud` when aligning several sources to one target
    (its ``denoise_k`` then overrides the config's, for both clouds).
    Normals (when the cloud has none) and the rim flags are computed on first
    use, only for the target points that get matched: ICP touches a few
    thousand of them, not the whole scan.

    Attributes
    ----------
    xyz : (n, 3) float64
        The target's points, its own frame (cloud unit).
    tree : scipy.spatial.cKDTree
        Of ``xyz``.
    spacing : float
        The median nearest-neighbour distance (over a probe of about 5000 points), > 0;
        the unit of the ICP's thresholds.
    k : int
        Neighbours of the lazy plane fits.
    denoise_k : int
        Neighbours of the denoising filter (1: the raw points).
    """

    xyz: NDArray[np.float64]
    tree: cKDTree
    spacing: float
    k: int
    denoise_k: int
    _normals: NDArray[np.float64]  # (n, 3), nan = not computed yet
    _centres: NDArray[np.float64]  # (n, 3) neighbourhood means, valid where _boundary >= 0
    _boundary: NDArray[np.int8]  # (n,), -1 unknown, 0 interior, 1 rim

    def __len__(self) -> int:
        """``n``, the target's point count."""
        return len(self.xyz)

    def normals_at(self, idx: NDArray[np.intp]) -> NDArray[np.float64]:
        """Unit normals of target points ``idx``: the cloud's own, else Hoppe plane fits over
        ``k`` neighbours (arbitrary sign), computed on first use.

        Parameters
        ----------
        idx : (m,) intp
            Indices into :attr:`xyz`.

        Returns
        -------
        (m, 3) float64
        """
        self._fill(idx)
        return self._normals[idx]

    def centres_at(self, idx: NDArray[np.intp]) -> NDArray[np.float64]:
        """Target points ``idx`` after the denoising filter (mean of ``denoise_k`` neighbours).

        Parameters
        ----------
        idx : (m,) intp
            Indices into :attr:`xyz`.

        Returns
        -------
        (m, 3) float64
            Target frame (cloud unit).
        """
        self._fill(idx)
        return self._centres[idx]

    def is_boundary(self, idx: NDArray[np.intp]) -> NDArray[np.bool_]:
        """Whether target points ``idx`` lie on the scan's rim (or a hole's).

        A point is on the rim when its ``k`` neighbours' mean lies, in its tangent plane,
        farther than 0.35 times their mean distance from it.

        Parameters
        ----------
        idx : (m,) intp
            Indices into :attr:`xyz`.

        Returns
        -------
        (m,) bool
        """
        self._fill(idx)
        return self._boundary[idx] == 1

    def _fill(self, idx: NDArray[np.intp]) -> None:
        todo = np.unique(idx[self._boundary[idx] < 0])
        if not len(todo):
            return
        k = min(max(self.k, self.denoise_k), len(self.xyz))
        dist, nb = self.tree.query(self.xyz[todo], k=k, workers=workers(len(todo)))
        dist, nb = dist.reshape(len(todo), k), nb.reshape(len(todo), k)
        P = self.xyz[nb[:, : self.k]]
        mean = P.mean(axis=1)
        if np.isnan(self._normals[todo[0], 0]):
            Q = P - mean[:, None]
            self._normals[todo] = smallest_eigenvector(np.einsum("mki,mkj->mij", Q, Q))[1]
        self._centres[todo] = self.xyz[nb[:, : max(self.denoise_k, 1)]].mean(axis=1)
        n = self._normals[todo]
        off = mean - self.xyz[todo]
        off -= np.einsum("ij,ij->i", off, n)[:, None] * n
        # an interior point sits amid its neighbours; a rim point has them all on one side
        rim = np.linalg.norm(off, axis=1) > 0.35 * dist[:, : self.k].mean(axis=1)
        self._boundary[todo] = rim.astype(np.int8)


def prepare_target(target: PointCloud, k: int = 16, denoise_k: int = 16) -> PreparedTarget:
    """kd-tree and median spacing of ``target``; its normals when present, else fitted lazily over ``k`` neighbours.

    Normal signs do not matter for the point-to-plane metric.

    Parameters
    ----------
    target : PointCloud
        The fixed cloud, its own frame.
    k : int
        Neighbours of the lazy plane fits.
    denoise_k : int
        ICP matches against the mean of each target point's ``denoise_k`` nearest
        neighbours (the source gets the same filter, so the filter's shrinkage on curved
        skin cancels); 1 = the raw points.

    Returns
    -------
    PreparedTarget

    Raises
    ------
    InputError
        Not a non-empty, finite PointCloud (:func:`checked_xyz`), or normals that are
        zero or not finite.
    DegenerateError
        The points coincide (median spacing 0), also for a single point.
    """
    xyz = checked_xyz(target, "target")
    tree = cKDTree(xyz)
    if target.normals is not None:
        normals = unit(np.asarray(target.normals, dtype=np.float64), "target normals")
    else:
        normals = np.full((len(xyz), 3), np.nan)
    probe = xyz[:: max(1, len(xyz) // 5000)]
    d, _ = tree.query(probe, k=min(2, len(xyz)), workers=workers(len(probe)))
    spacing = float(np.median(d[:, -1])) if len(xyz) > 1 else 0.0
    if not spacing > 0:
        raise DegenerateError("target points coincide (median spacing 0): nothing to align to")
    return PreparedTarget(
        xyz,
        tree,
        spacing,
        k,
        int(denoise_k),
        normals,
        np.empty_like(xyz),
        np.full(len(xyz), -1, np.int8),
    )


def checked_xyz(cloud: PointCloud, name: str) -> NDArray[np.float64]:
    """``cloud.xyz``, checked.

    Parameters
    ----------
    cloud : PointCloud
        The cloud.
    name : str
        Names it in the message (``"source"``, ``"target"``).

    Returns
    -------
    (n, 3) float64
        ``cloud.xyz`` itself (not a copy).

    Raises
    ------
    InputError
        Not a PointCloud, empty, or with non-finite rows (naming the first).
    """
    if not isinstance(cloud, PointCloud):
        raise InputError(f"{name} must be a PointCloud, got {type(cloud).__name__}")
    xyz = cloud.xyz
    if len(xyz) == 0:
        raise InputError(f"{name} cloud is empty: xyz has 0 points")
    bad = ~np.all(np.isfinite(xyz), axis=1)
    if bad.any():
        raise InputError(
            f"{name} xyz has {int(bad.sum())} non-finite rows (first at index {int(np.argmax(bad))}); expected finite coordinates"
        )
    return xyz


def unit(n: NDArray[np.float64], name: str) -> NDArray[np.float64]:
    """Rows of ``n`` scaled to unit length.

    Parameters
    ----------
    n : (m, 3) float64
        Vectors (normals).
    name : str
        Names them in the message.

    Returns
    -------
    (m, 3) float64
        A new array of unit rows.

    Raises
    ------
    InputError
        A row whose length is zero or not finite.
    """
    norm = np.linalg.norm(n, axis=1)
    if not np.all(np.isfinite(norm)) or np.any(norm == 0):
        raise InputError(f"{name} must be finite and non-zero")
    return n / norm[:, None]
