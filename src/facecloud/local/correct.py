"""The paper's correct corresponding points (section 3, Figure 3, steps 1-5).

Both clouds in the same frame (the source already moved by the rigid motion of
eq. 1) and the same unit. :func:`correct_correspondences` is steps 1-5 for all
points at once; :func:`correspondences_within` runs them per face-partition label.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import as_points, median_spacing
from facecloud.config import MatchConfig
from facecloud.errors import InputError
from facecloud.local.search import NeighbourIndex, Search, build_index

__all__ = ["Correspondences", "correct_correspondences", "correspondences_within"]


@dataclass(frozen=True)
class Correspondences:
    """Per source point, its corresponding set in the target (paper: ``Q_ij``, j = 1..k).

    index : (n, k) intp
        Target indices of ``Q_ij`` (the k nearest target points of the chosen ``Q_j``).
    chosen : (n,) intp
        The chosen target point (``Q_i'`` after step 3, ``Q_j`` after step 4).
    step : (n,) int8
        How it was found: 3 = mutual check passed, 4 = the reverse-map
        fallback, 0 = neither (plain nearest neighbour kept, ``valid`` False).
    valid : (n,) bool
        ``step > 0``.
    confidence : (n,) float64 in [0, 1]
        1 for a mutual match, decreasing with the step-4 distance ``|P_i - P_j|``
        relative to eps2, 0 for invalid ones.
    """

    index: NDArray[np.intp]
    chosen: NDArray[np.intp]
    step: NDArray[np.int8]
    valid: NDArray[np.bool_]
    confidence: NDArray[np.float64]


def correct_correspondences(
    source_xyz: ArrayLike,
    target_xyz: ArrayLike,
    k: int = 8,
    eps1: float | None = None,
    eps2: float | None = None,
    search: Search = "kdtree",
    source_index: NeighbourIndex | None = None,
    target_index: NeighbourIndex | None = None,
    fallback_candidates: int = 16,
    target_neighbours: ArrayLike | None = None,
) -> Correspondences:
    """The paper's correct corresponding points (section 3, Figure 3), vectorised.

    For every source point ``P_i`` (PC1) in the target's frame:

    1. ``Q_i'`` = nearest point of ``P_i`` in the target (PC2);
    2. ``P_i'`` = nearest point of ``Q_i'`` back in the source;
    3. if ``|P_i - P_i'| <= eps1`` accept ``Q_i'``;
    4. otherwise look among all ``Q_j`` whose nearest source point ``P_j``
       satisfies ``|P_i - P_j| < eps2`` and take the one whose ``P_j`` is
       nearest to ``P_i`` (ties: the ``Q_j`` nearest to its ``P_j``);
    5. the ``k`` nearest target neighbours of the chosen point are ``Q_ij``.

    "For every Q_j" is made efficient with the reverse nearest map: every
    target point is mapped once to its nearest source point (step 2 needs that
    map anyway), the map is grouped by source point (CSR arrays), and for
    ``P_i`` only the ``fallback_candidates`` source points nearest to it
    (within eps2) are visited; their groups hold exactly the ``Q_j`` of step 4.

    Parameters
    ----------
    source_xyz : (n, 3) array_like
        The source's points ``P_i``, in the target's frame, same unit.
    target_xyz : (m, 3) array_like
        The target's points.
    k : int
        Size of each corresponding set, clipped to ``[1, m]``.
    eps1, eps2 : float, optional
        Thresholds in the clouds' unit; default 1.5 and 3 x the source's median
        spacing (the target's when the source has a single point).
    search : "kdtree" | "grid"
        The neighbour search used when indices are not passed in.
    source_index, target_index : NeighbourIndex, optional
        Search structures over ``source_xyz`` and ``target_xyz``; built when not given.
    fallback_candidates : int
        How many source points nearest to ``P_i`` step 4 visits.
    target_neighbours : (m, >= k) int, optional
        Each target point's nearest target points, itself first, ascending
        (the normals stage's plane-fit neighbourhoods): step 5 then looks them
        up instead of searching (ignored with fewer than ``k`` columns).

    Returns
    -------
    Correspondences
        One row per source point; ``index`` is ``(n, k)`` with the clipped ``k``.

    Raises
    ------
    InputError
        A cloud is not ``(n, 3)``, there is no source point or fewer than 2 target
        points, ``target_neighbours`` does not have ``m`` rows, or ``search`` is
        unknown.
    """
    src = as_points(source_xyz, "source xyz")
    tgt = as_points(target_xyz, "target xyz")
    if len(src) < 1 or len(tgt) < 2:
        raise InputError(
            f"need at least 1 source and 2 target points, got {len(src)} and {len(tgt)}"
        )
    spacing = None
    if eps1 is None or eps2 is None or search == "grid":
        spacing = median_spacing(src if len(src) >= 2 else tgt)
    eps1 = 1.5 * spacing if eps1 is None else float(eps1)
    eps2 = 3.0 * spacing if eps2 is None else float(eps2)
    k = int(min(max(k, 1), len(tgt)))
    s_index = source_index if source_index is not None else build_index(src, search, spacing)
    t_index = target_index if target_index is not None else build_index(tgt, search, spacing)

    # step 1 and the reverse nearest map (target -> source), used by steps 2 and 4
    _, q1 = t_index.query(src, 1)
    q1 = _clip_missing(q1[:, 0], len(tgt), t_index, src)
    _, back = s_index.query(tgt, 1)
    back = _clip_missing(back[:, 0], len(src), s_index, tgt)
    # step 2 and 3
    p_prime = back[q1]
    la = np.linalg.norm(src - src[p_prime], axis=1)
    chosen = q1.copy()
    step = np.where(la <= eps1, 3, 0).astype(np.int8)
    confidence = (step == 3).astype(np.float64)

    # step 4 on the rejected points
    todo = np.flatnonzero(step == 0)
    if len(todo):
        rows, best_q, dist = _step4(src, tgt, todo, back, s_index, eps2, fallback_candidates)
        hit = todo[rows]
        chosen[hit] = best_q
        step[hit] = 4
        confidence[hit] = np.clip(1.0 - dist / eps2, 0.05, 1.0)

    # step 5
    if target_neighbours is not None and np.shape(target_neighbours)[1] >= k:
        if len(target_neighbours) != len(tgt):
            raise InputError(
                f"target_neighbours has {len(target_neighbours)} rows for {len(tgt)} target points"
            )
        index = np.asarray(target_neighbours)[chosen, :k]
    else:
        _, index = t_index.query(tgt[chosen], k)
        index = _clip_missing_rows(index, len(tgt), chosen)
    return Correspondences(
        index=index, chosen=chosen, step=step, valid=step > 0, confidence=confidence
    )


def _step4(
    src: NDArray[np.float64],
    tgt: NDArray[np.float64],
    todo: NDArray[np.intp],
    back: NDArray[np.intp],
    s_index: NeighbourIndex,
    eps2: float,
    fallback_candidates: int,
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.float64]]:
    """Step 4 for the source points ``todo``: among the ``Q_j`` whose nearest source point ``P_j``
    lies within ``eps2`` of ``P_i``, the one of the nearest such ``P_j`` (ties: nearest to it).

    ``back`` (m,): each target point's nearest source point. Returns the rows of
    ``todo`` that found one, their ``Q_j`` and the distances ``|P_i - P_j|``.
    """
    order = np.argsort(back, kind="stable")  # target points grouped by their nearest source point
    group_start = np.searchsorted(back[order], np.arange(len(src)))
    group_count = np.bincount(back, minlength=len(src))
    n_cand = int(min(fallback_candidates, len(src)))
    dpj, pj = s_index.query(src[todo], n_cand)
    pj = np.minimum(pj, len(src) - 1)
    usable = (dpj < eps2) & (group_count[pj] > 0)
    has = usable.any(axis=1)
    first = np.argmax(usable, axis=1)  # the nearest usable P_j (query results are ascending)
    rows = np.flatnonzero(has)
    best_p = pj[rows, first[rows]]
    # among the Q_j mapped to that P_j, the one nearest to it
    best_q = _nearest_in_group(best_p, order, group_start, group_count, tgt, src)
    return rows, best_q, dpj[rows, first[rows]]


def _nearest_in_group(
    p: NDArray[np.intp],
    order: NDArray[np.intp],
    start: NDArray[np.intp],
    count: NDArray[np.intp],
    tgt: NDArray[np.float64],
    src: NDArray[np.float64],
) -> NDArray[np.intp]:
    """For each source index in ``p``, the target point of its group nearest to ``src[p]``."""
    c = count[p]
    owner = np.repeat(np.arange(len(p)), c)
    flat = np.repeat(start[p], c) + np.arange(c.sum()) - np.repeat(np.cumsum(c) - c, c)
    q = order[flat]
    d = np.linalg.norm(tgt[q] - src[p[owner]], axis=1)
    srt = np.lexsort((d, owner))
    first = np.searchsorted(owner[srt], np.arange(len(p)))
    return q[srt[first]]


def _clip_missing(
    idx: NDArray[np.intp], n: int, index: NeighbourIndex, pts: NDArray[np.float64]
) -> NDArray[np.intp]:
    """Grid queries with no candidate in their 27 cells return ``n``: an exact search instead."""
    missing = idx >= n
    if missing.any():
        _, fix = cKDTree(index.xyz).query(pts[missing], k=1, workers=-1)
        idx = idx.copy()
        idx[missing] = fix
    return idx


def _clip_missing_rows(
    index: NDArray[np.intp], n: int, chosen: NDArray[np.intp]
) -> NDArray[np.intp]:
    """Missing k-NN slots (grid search, sparse region) repeat the chosen point itself."""
    return np.where(index >= n, chosen[:, None], index)


def correspondences_within(
    src_xyz: NDArray[np.float64],
    tgt_xyz: NDArray[np.float64],
    cfg: MatchConfig,
    spacing: float,
    labels: tuple[NDArray[np.int64], NDArray[np.int64]] | None,
    target_index: NeighbourIndex | None = None,
    target_neighbours: NDArray[np.intp] | None = None,
) -> Correspondences:
    """:func:`correct_correspondences` with ``cfg``'s settings, per partition label if given.

    Parameters
    ----------
    src_xyz : (n, 3) float64
        The source's points, in the target's frame.
    tgt_xyz : (m, 3) float64
        The target's points.
    cfg : MatchConfig
        Its ``k``, ``eps1_spacings``, ``eps2_spacings`` and ``search``.
    spacing : float
        The unit of ``eps1_spacings`` and ``eps2_spacings`` (the clouds' unit per spacing).
    labels : ((n,) int64, (m,) int64) or None
        Face-partition labels of the source and the target: each source point
        matches only target points of its own label (a label the target has at
        most ``k`` points of searches the whole target).
    target_index : NeighbourIndex, optional
        A search structure over all of ``tgt_xyz``; used without ``labels`` when
        ``cfg.search`` is ``"kdtree"``.
    target_neighbours : (m, >= k) intp, optional
        The target's k-NN graph (itself first, ascending); used likewise.

    Returns
    -------
    Correspondences
        One row per source point, indices into all of ``tgt_xyz``.

    Raises
    ------
    InputError
        As :func:`correct_correspondences` (for the whole clouds or one label's part).
    """
    kw = dict(
        k=cfg.k,
        eps1=cfg.eps1_spacings * spacing,
        eps2=cfg.eps2_spacings * spacing,
        search=cfg.search,
    )
    if labels is None:
        if cfg.search == "kdtree":
            kw.update(target_index=target_index, target_neighbours=target_neighbours)
        return correct_correspondences(src_xyz, tgt_xyz, **kw)
    n, k = len(src_xyz), int(min(cfg.k, len(tgt_xyz)))
    index = np.zeros((n, k), dtype=np.intp)
    chosen = np.zeros(n, dtype=np.intp)
    step = np.zeros(n, dtype=np.int8)
    conf = np.zeros(n)
    s_lab, t_lab = labels
    for lab in np.unique(s_lab):
        si, ti = np.flatnonzero(s_lab == lab), np.flatnonzero(t_lab == lab)
        if len(ti) < k + 1:
            ti = np.arange(len(tgt_xyz))  # no such part on the target: search everywhere
        c = correct_correspondences(src_xyz[si], tgt_xyz[ti], **kw)
        index[si], chosen[si], step[si], conf[si] = (
            ti[c.index[:, :k]],
            ti[c.chosen],
            c.step,
            c.confidence,
        )
    return Correspondences(index=index, chosen=chosen, step=step, valid=step > 0, confidence=conf)
