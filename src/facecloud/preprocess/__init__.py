"""Stage 2: refinement and uniformity according to local density.

The paper preprocesses each scan "for refinement and uniformities according
to local density" before registration. Here that is a chain of small free
functions, each of which returns the KEPT INDICES into its input (never
averaged points), so normals, colours, pixels and any attribute stay in step:

0. :func:`remove_nonfinite`, :func:`remove_duplicates`: non-finite points
   and exact duplicates (the first copy is kept).
1. :func:`remove_statistical_outliers`: floating points, judged against the
   local density (a point's mean neighbour distance relative to that of its
   neighbours, see :func:`outlier_scores`), so a sparser region (grazing
   angle, farther away) is not mistaken for noise.
2. :func:`remove_small_clusters`: isolated clumps of points that are dense
   among themselves (speckle, hair, dust) and escape 1.
3. range images: :func:`flying_pixels`, mixed measurements on neither side
   of a depth jump, and optionally a band along holes, the image edge and
   depth jumps (:func:`trim_boundary`); unorganised clouds: optionally a band
   along the geometric border (:func:`trim_boundary`, off by default).
4. :func:`crop`: the face region around a robust centre (optional).
5. :func:`resample_uniform`: a maximal Poisson-disk subset of the real input
   points, so oversampled regions are thinned to the target spacing and
   sparse ones are left alone.

Steps 0-2 live in ``outliers``, 3 in ``boundary``, 4 in ``region``, 5 in
``resample``. The one step that moves points, a depth camera's noise taken off its
rays, needs the normals stage's planes and lives in ``denoise`` (run by
:func:`facecloud.keyframe.prepare_keyframe` and ``facecloud preprocess``). :func:`preprocess` composes them with one
:class:`~facecloud.config.PreprocessConfig` and returns the cleaned cloud and
the indices of the kept points in the INPUT cloud; steps 0-3 share one k-d
tree and one :func:`nearest_neighbours` table. :func:`remove_radius_outliers`
is the classic fixed-radius alternative to 1.

Units: lengths are in the cloud's unit (mm for scanners); ``*_spacings`` in the
config are multiples of the scan's median point spacing. How the defaults were
chosen: docs/experiments/preprocess.md.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud, median_spacing
from facecloud.config import PreprocessConfig
from facecloud.errors import DegenerateError, InputError
from facecloud.preprocess.boundary import find_boundary, flying_pixels, trim_boundary
from facecloud.preprocess.outliers import (
    Kept,
    Neighbours,
    nearest_neighbours,
    outlier_scores,
    remove_duplicates,
    remove_nonfinite,
    remove_radius_outliers,
    remove_small_clusters,
    remove_statistical_outliers,
)
from facecloud.preprocess.region import crop, face_centre
from facecloud.preprocess.resample import POISSON_RADIUS, resample_uniform

__all__ = [
    "POISSON_RADIUS",
    "Kept",
    "Neighbours",
    "crop",
    "face_centre",
    "find_boundary",
    "flying_pixels",
    "nearest_neighbours",
    "outlier_scores",
    "preprocess",
    "remove_duplicates",
    "remove_nonfinite",
    "remove_radius_outliers",
    "remove_small_clusters",
    "remove_statistical_outliers",
    "resample_uniform",
    "trim_boundary",
]


def preprocess(
    cloud: PointCloud,
    config: PreprocessConfig | None = None,
    rng: np.random.Generator | int | None = None,
    progress: bool = False,
    removed: dict[str, int] | None = None,
) -> tuple[PointCloud, Kept]:
    """Clean a scan: outliers, small clusters, border, crop, uniform density.

    Parameters
    ----------
    cloud : PointCloud
        A scan (a range image's ``pixel`` attribute and camera select the pixel-grid border
        tests); at least 2 finite points.
    config : PreprocessConfig, optional
        Default: its defaults. Lengths given in spacings are multiples of the median spacing
        of the cloud the filters judge (finite points, duplicates removed); ``crop_radius``
        and ``spacing`` are in the cloud's unit.
    rng : numpy.random.Generator, int or None
        The random order of the Poisson-disk resampling.
    progress : bool
        A progress bar on stderr (worth it from about a million points).
    removed : dict, optional
        Filled with how many points each step removed (``"non-finite"``, ``"duplicate"``,
        ``"outlier"``, ``"small cluster"``, ``"flying pixels"``, ``"border"``, ``"crop"``,
        ``"resample"``).

    Returns
    -------
    cleaned : PointCloud
        ``cloud.select(kept)`` (``cloud`` itself when nothing was removed).
    kept : (m,) intp
        Ascending indices into the INPUT cloud.

    Raises
    ------
    InputError
        Fewer than 2 finite points.
    DegenerateError
        A step would leave no point, fewer than 4 distinct points, or all points coincide.

    Notes
    -----
    Non-finite points go first, exact duplicates next (the first of each set is kept). The
    statistical and the cluster filter both judge the same cloud (a point goes when either
    rejects it), and the geometric border of an unorganised cloud is found on that cloud too,
    the rejected points not counting as neighbours; border trimming, crop and resampling then
    follow one after the other.
    """
    cfg = config or PreprocessConfig()
    sel = _Selection(cloud, removed)
    with _steps(4, progress) as step:
        spacing, edge = _remove_outliers(sel, cfg)
        step("outliers")
        if edge is not None:
            sel.keep(
                trim_boundary(sel.cloud, cfg.boundary_spacings * spacing, boundary=edge), "border"
            )
        elif "pixel" in sel.cloud.attributes:
            jump = cfg.depth_jump_spacings * spacing
            if cfg.flying_pixels:
                flying = flying_pixels(sel.cloud, jump)
                sel.keep(np.flatnonzero(~flying).astype(np.intp), "flying pixels")
            if cfg.range_boundary_spacings > 0:
                width = cfg.range_boundary_spacings * spacing
                kept = trim_boundary(
                    sel.cloud, width, depth_jump=jump, min_hole=cfg.boundary_min_hole
                )
                sel.keep(kept, "border")
        step("boundary")
        if cfg.crop_radius > 0:
            sel.keep(crop(sel.cloud, cfg.crop_radius), "crop")
        if cfg.resample:
            target = cfg.spacing if cfg.spacing > 0 else spacing
            sel.keep(resample_uniform(sel.cloud.xyz, target, rng=rng), "resample")
        step("resample")
    kept = sel.kept
    return (cloud if len(kept) == len(cloud) else cloud.select(kept)), kept


class _Selection:
    """The cloud being cleaned and the indices of its points in the input cloud.

    The steps see a light cloud (xyz, the ``pixel`` attribute, the camera);
    the full one is selected once at the end. Starts from the finite points.
    """

    def __init__(self, cloud: PointCloud, removed: dict[str, int] | None = None) -> None:
        self.removed = {} if removed is None else removed
        kept = remove_nonfinite(cloud.xyz)
        self.removed["non-finite"] = len(cloud) - len(kept)
        if len(kept) < 2:
            raise InputError(f"need at least 2 finite points to preprocess, got {len(kept)}")
        light = {"pixel": cloud.attributes["pixel"]} if "pixel" in cloud.attributes else {}
        self.cloud = PointCloud(cloud.xyz, attributes=light, camera=cloud.camera)
        if len(kept) < len(cloud):
            self.cloud = self.cloud.select(kept)
        self.kept = kept

    def keep(self, sub: Kept, stage: str, record: bool = True) -> None:
        """Keep the points ``sub`` (m,) of the current cloud; DegenerateError when none.

        ``record``: add the points dropped to ``removed[stage]``.
        """
        if len(sub) == 0:
            raise DegenerateError(
                f"preprocess: the {stage} step removed all {len(self.cloud)} points "
                "(not a surface scan? the [preprocess] settings of `facecloud dump-config --all` switch steps off)"
            )
        if record:
            self.removed[stage] = self.removed.get(stage, 0) + len(self.cloud) - len(sub)
        if len(sub) < len(self.cloud):
            self.cloud, self.kept = self.cloud.select(sub), self.kept[sub]


def _remove_outliers(
    sel: _Selection, cfg: PreprocessConfig
) -> tuple[float, NDArray[np.bool_] | None]:
    """Steps 0-2 on one k-d tree and one neighbour table, plus the geometric border.

    Drops duplicates, statistical outliers and small clusters from ``sel``.
    Returns ``(spacing, edge)``: the median spacing (cloud unit) of the cloud
    the filters judged, and the border flags (m,) of the points kept, found
    from the same neighbour table (None for a range image, or when border
    trimming is off).
    """
    cur = sel.cloud
    tree = cKDTree(cur.xyz)
    n = len(cur)
    k = min(cfg.outlier_k, n - 1)
    clean = k >= 2 and (cfg.outlier_std > 0 or cfg.cluster_link_spacings > 0)
    # an unorganised cloud finds its border from the same neighbour query
    geometric = cfg.boundary_spacings > 0 and "pixel" not in cur.attributes and n > 4
    if not (clean or geometric):
        return _spacing(cur.xyz, tree), None
    nb = nearest_neighbours(cur.xyz, min(max(k, 8), n - 1), tree)
    if nb.distances[:, 0].min() == 0:
        # exact duplicates fill neighbour lists and cut the cluster graph: first of each
        sel.keep(remove_duplicates(cur.xyz), "duplicate")
        cur = sel.cloud
        if len(cur) < 4:
            raise DegenerateError(f"only {len(cur)} distinct points: nothing to preprocess")
        n, tree = len(cur), cKDTree(cur.xyz)
        k = min(k, n - 1)
        nb = nearest_neighbours(cur.xyz, min(max(k, 8), n - 1), tree)
    spacing = _spacing(cur.xyz, tree)
    good = np.ones(n, dtype=bool)
    if clean and cfg.outlier_std > 0:
        good = _mask(remove_statistical_outliers(cur.xyz, k, cfg.outlier_std, tree, nb), n)
    removed = {"outlier": int(n - good.sum())}
    if clean and cfg.cluster_link_spacings > 0:
        # 8 links per point connect a surface; more only cost time
        big = remove_small_clusters(
            cur.xyz,
            cfg.cluster_link_spacings * spacing,
            cfg.cluster_min_points,
            cfg.cluster_min_fraction,
            k=8,
            tree=tree,
            neighbours=nb,
            min_radius=cfg.cluster_link_min_mm,
        )
        removed["small cluster"] = int(good.sum()) - int((good & _mask(big, n)).sum())
        good &= _mask(big, n)
    edge = find_boundary(cur, tree=tree, neighbours=nb, valid=good)[good] if geometric else None
    sel.keep(np.flatnonzero(good).astype(np.intp), "outlier", record=False)
    sel.removed.update(removed)
    return spacing, edge


def _mask(kept: Kept, n: int) -> NDArray[np.bool_]:
    out = np.zeros(n, dtype=bool)
    out[kept] = True
    return out


def _spacing(pts: NDArray[np.float64], tree: cKDTree) -> float:
    """Median nearest-neighbour distance (duplicates ignored); DegenerateError on a single spot."""
    try:
        return median_spacing(pts, tree)
    except InputError:
        raise DegenerateError(
            f"all {len(pts)} points coincide: no spacing to preprocess with"
        ) from None


@contextlib.contextmanager
def _steps(total: int, enabled: bool) -> Iterator[Any]:
    """A progress bar of ``total`` steps on stderr (:func:`facecloud._progress.progress_bar`,
    a no-op unless ``enabled``); yields ``advance(label)``."""
    if not enabled:
        yield lambda description: None
        return
    from facecloud._progress import progress_bar

    with progress_bar() as bar:
        task = bar.add_task("preprocess", total=total)

        def advance(description: str) -> None:
            bar.update(task, advance=1, description=description)

        yield advance
