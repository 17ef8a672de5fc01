"""Local face motion of one keyframe pair (paper section 3): where every source point lands.

:func:`local_motion` is the stage's entry point. Both clouds are prepared
(normals) and in the source's head frame (the global motion of eq. 1 removed).
In order:

1. constraints: the pair's landmarks, detected or from a file
   (:func:`facecloud.local.partition.constraints`);
2. a first guess of the motion by the configured method (:data:`METHODS`,
   ``MatchConfig.method``): ``"paper"`` none (the correct corresponding points
   alone), ``"patch"`` coarse-to-fine local rigid patches
   (:mod:`facecloud.local.patch`);
3. the correct corresponding points from there (:func:`facecloud.local.landing.local_map`),
   their field smoothed (``MatchConfig.smooth`` sweeps) and searched again;
4. with ``MatchConfig.symmetric`` (beyond the paper), 2-3 the other way too,
   the two fused (:func:`fuse`) and searched once more;
5. eq. 2's increments at t=1 with eq. 3's weights.
"""

from __future__ import annotations

from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud
from facecloud.config import MatchConfig
from facecloud.local.context import Pair
from facecloud.local.field import smooth_field
from facecloud.local.landing import LocalMap, TargetSearch, local_map
from facecloud.local.partition import Constraints, constraints, detected
from facecloud.local.search import KDTreeIndex

__all__ = ["METHODS", "both_ways", "fuse", "local_motion"]

Guess = Callable[
    [
        PointCloud,
        PointCloud,
        MatchConfig,
        Constraints | None,
        float,
        tuple[KDTreeIndex | None, KDTreeIndex],
        tuple[NDArray[np.intp] | None, NDArray[np.intp] | None],
        np.random.Generator | int | None,
    ],
    PointCloud | None,
]
"""(source, target, match settings, constraints, spacing, (the source's k-d tree index or
None, the target's), (their k-NN graphs of the normals stage, or None), rng) -> the
deformed source, or None."""


def _paper(src, tgt, match, cons, spacing, indexes, graphs, rng) -> PointCloud | None:
    """The paper: no guess, the correct corresponding points from the rigidly aligned source."""
    return None


def _patch(src, tgt, match, cons, spacing, indexes, graphs, rng) -> PointCloud | None:
    """Coarse-to-fine local rigid patches, anchored on the trusted landmark pairs."""
    from facecloud.local.patch import carry_field, patch_field
    from facecloud.preprocess import find_boundary

    disp, sample = patch_field(
        src,
        tgt,
        spacing,
        match,
        trees=(None if indexes[0] is None else indexes[0].tree, indexes[1].tree),
        neighbours=graphs,
        rng=rng,
        anchors=None if cons is None else cons.anchors,
        target_border=find_boundary(tgt, depth_jump=10.0 * spacing, tree=indexes[1].tree),
    )
    width = max(match.patch_carry_spacings * spacing, match.patch_carry_min_mm)
    d = carry_field(src.xyz, src.xyz[sample], disp, width=width)
    return src.replace(xyz=src.xyz + d)


METHODS: dict[str, Guess] = {"paper": _paper, "patch": _patch}
"""``MatchConfig.method`` -> the function that guesses the motion before the correct corresponding points."""


def local_motion(pair: Pair) -> tuple[LocalMap, NDArray[np.float64]]:
    """The local motion of the pair's source onto its target (same frame, the rigid motion
    removed).

    With ``match.symmetric`` (beyond the paper) the motion is estimated both
    ways and each source point's guess is :func:`fuse`'s mean of the forward
    landing and the inverse of the backward motion, from which the correct
    corresponding points are searched once more.

    Parameters
    ----------
    pair : Pair
        The source (n points) and the target (m points), with normals, both in the
        source's head frame, same unit (mm for the shipped scanners)
        (:class:`~facecloud.local.context.Pair`). Used: ``match`` (the method,
        :data:`METHODS`, and its settings; ``match.smooth`` sweeps of
        :func:`~facecloud.local.field.smooth_field` between the searches);
        ``detection`` (the face partition's constraints); ``morph`` (eq. 3's width
        ``h``, 0 = from the data, and eq. 2's ``weights``); ``rng`` (the method's
        guess); each side's ``landmarks`` (names missing from them are detected,
        :func:`facecloud.local.partition.constraints`), ``neighbours`` (reused instead
        of searched), ``index`` (built when None) and ``start`` (the searches start
        there, the increments stay relative to the side's cloud).

    Returns
    -------
    LocalMap
        The eq. 2 increments of the source at t=1 (with ``morph.weights``) and
        their confidences.
    (n, 3) float64
        Where every source point is at t=1 with normalised weights (this frame).

    Raises
    ------
    InputError
        ``match.method`` is not in :data:`METHODS`.
    """
    _check_method(pair.match)
    if not pair.match.symmetric:
        return _one_way(pair)[:2]
    with ThreadPoolExecutor(max_workers=2) as pool:
        (fwd, landed, again), (bwd, back, _) = _estimates(pool, pair)
    src, tgt, start = pair.source.cloud, pair.target.cloud, pair.source.start
    guess = fuse(src.xyz, landed, fwd.weight, tgt.xyz, back, bwd.weight, again.spacing)
    # the target's last search is not needed here
    return again((src if start is None else start).replace(xyz=guess))


ONE_WAY_AT_A_TIME = 2_500_000
"""Above this many points in a pair (source + target), :func:`both_ways` runs the two
directions one after the other: a 2M + 2M pair peaked at 8.7 GB with both at once
(BENCHMARK.md, "Large pairs")."""


def both_ways(
    pair: Pair,
) -> tuple[tuple[LocalMap, NDArray[np.float64]], tuple[LocalMap, NDArray[np.float64]]]:
    """The local motion of the pair's source onto its target and that of the target onto
    the source.

    With ``match.symmetric`` (beyond the paper) each is :func:`fuse`'s mean of its
    own estimate and the inverse of the other, from which the correct corresponding
    points are searched once more: one motion, seen from either end. The two
    directions run in two threads, one after the other above
    :data:`ONE_WAY_AT_A_TIME` points (the same results either way).

    Parameters
    ----------
    pair : Pair
        As for :func:`local_motion` (the backward direction is :meth:`Pair.swapped
        <facecloud.local.context.Pair.swapped>`); the sides' k-d tree indexes are
        built when None.

    Returns
    -------
    ((LocalMap, (n, 3) float64), (LocalMap, (m, 3) float64))
        ``((forward, landed), (backward, back))``: the increments of the source's
        points toward the target and where they are at t=1, then those of the
        target's points toward the source (all in this frame).

    Raises
    ------
    InputError
        ``match.method`` is not in :data:`METHODS`.
    """
    _check_method(pair.match)
    src, tgt = pair.source.cloud, pair.target.cloud
    # k-d tree queries release the GIL: two directions at once, unless that would hold two
    # directions' working arrays at once for a large pair (the same results either way)
    workers = 1 if len(src) + len(tgt) > ONE_WAY_AT_A_TIME else 2
    with ThreadPoolExecutor(max_workers=workers) as pool:
        (fwd, landed, again_f), (bwd, back, again_b) = _estimates(pool, pair)
        if not pair.match.symmetric:
            return (fwd, landed), (bwd, back)

        def fused(again, cloud, start, own, own_w, other, there, there_w):
            guess = fuse(cloud.xyz, own, own_w, other.xyz, there, there_w, again.spacing)
            return again((cloud if start is None else start).replace(xyz=guess))

        s0, s1 = pair.source.start, pair.target.start
        f = pool.submit(fused, again_f, src, s0, landed, fwd.weight, tgt, back, bwd.weight)
        b = pool.submit(fused, again_b, tgt, s1, back, bwd.weight, src, landed, fwd.weight)
        return f.result(), b.result()


def _check_method(match: MatchConfig) -> None:
    if match.method not in METHODS:
        from facecloud.errors import InputError

        raise InputError(f"match.method must be one of {sorted(METHODS)}, got {match.method!r}")


def _estimates(pool, pair: Pair):
    """:func:`_one_way` of the pair and of the pair swapped, in ``pool``'s two threads.

    The sides' indexes are built when None. With ``match.symmetric`` each stops before
    its last search (``final=False``), which comes after :func:`fuse`.
    """
    from facecloud.cloud import as_rng

    gen_f, gen_b = as_rng(pair.rng).spawn(2)  # one generator per direction: the threads interleave
    final = not pair.match.symmetric
    if pair.source.index is None or pair.target.index is None:
        pair = pair.indexed(
            tuple(pool.map(KDTreeIndex, (pair.source.cloud.xyz, pair.target.cloud.xyz)))
        )
    src, tgt = pair.source, pair.target
    trees = src.index.tree, tgt.index.tree
    found = detected(
        src.cloud, tgt.cloud, pair.match, pair.detection, pair.landmarks, trees
    )  # once, for both directions
    ways = [(replace(pair, rng=gen_f), found), (pair.swapped(gen_b), _swapped(found))]
    return list(pool.map(lambda way: _one_way(*way, final=final), ways))


def fuse(
    source_xyz: NDArray[np.float64],
    landed: NDArray[np.float64],
    weight: NDArray[np.float64],
    target_xyz: NDArray[np.float64],
    back: NDArray[np.float64],
    back_weight: NDArray[np.float64],
    spacing: float,
    reach_spacings: float = 2.0,
) -> NDArray[np.float64]:
    """The forward landing averaged with the inverse of the backward motion.

    At a source point the inverse of the backward motion is the inverse-distance
    mean of ``target_xyz - back`` over the 8 backward landings nearest to it (their
    confidence too); the two estimates are averaged, weighted by confidence (each
    clipped to ``[1e-3, 1]``). Where no backward landing lies within
    ``reach_spacings * spacing`` (skin only the source shows) the forward landing
    stays. All points in one frame, one unit.

    Parameters
    ----------
    source_xyz : (n, 3) float64
        The source's points.
    landed : (n, 3) float64
        Where they land on the target (the forward motion at t=1).
    weight : (n,) float64
        The forward confidences, in [0, 1].
    target_xyz : (m, 3) float64
        The target's points.
    back : (m, 3) float64
        Where they land on the source's surface (the backward motion at t=1).
    back_weight : (m,) float64
        The backward confidences, in [0, 1].
    spacing : float
        The unit of ``reach_spacings`` (the source's median spacing).
    reach_spacings : float
        How near a backward landing must be to count, in spacings.

    Returns
    -------
    (n, 3) float64
        The fused landing of every source point.
    """
    k = min(8, len(back))
    dist, j = cKDTree(back).query(source_xyz, k=k, workers=-1)
    dist, j = dist.reshape(len(source_xyz), k), j.reshape(len(source_xyz), k)
    w = 1.0 / np.maximum(dist, 1e-3 * spacing)
    w /= w.sum(axis=1, keepdims=True)
    inverse = source_xyz + np.einsum("nk,nkd->nd", w, (target_xyz - back)[j])
    wf = np.clip(weight, 1e-3, 1.0)
    wb = np.clip(np.einsum("nk,nk->n", w, back_weight[j]), 1e-3, 1.0)
    a = np.where(dist[:, 0] <= reach_spacings * spacing, wf / (wf + wb), 1.0)[:, None]
    return a * landed + (1.0 - a) * inverse


def _swapped(pair):
    return None if pair is None else (pair[1], pair[0])


@dataclass(frozen=True)
class _Search:
    """The last search of :func:`_one_way`: its clouds and settings, run from a guess (a
    deformed source, or None for the source itself)."""

    src: PointCloud
    tgt: PointCloud
    match: MatchConfig
    h: float
    weights: str
    search: TargetSearch

    @property
    def spacing(self) -> float:
        return self.search.spacing

    def __call__(self, deformed: PointCloud | None) -> tuple[LocalMap, NDArray[np.float64]]:
        src, tgt, match, h, search = self.src, self.tgt, self.match, self.h, self.search
        fwd = local_map(src, tgt, match, h, self.weights, deformed=deformed, search=search)
        if self.weights == "normalized":
            return fwd, src.xyz + fwd.d_xyz
        landing = local_map(src, tgt, match, h, deformed=deformed, search=search)
        return fwd, src.xyz + landing.d_xyz


def _one_way(pair: Pair, found=None, final=True):
    """The motion of the pair's source onto its target alone: (increments, landing (n, 3),
    :class:`_Search`).

    With ``final`` the last search's. Without it, when the field is smoothed, the
    smoothed field's landing and the map it was smoothed from (whose ``weight``
    are the confidences): the estimate :func:`fuse` averages before the last search.
    ``found``: the pair's detected landmarks (:func:`~facecloud.local.partition.detected`).
    The target's index is built when None, the source's is not.
    """
    src, tgt, match, rng = pair.source.cloud, pair.target.cloud, pair.match, pair.rng
    source_index = pair.source.index
    index = KDTreeIndex(tgt.xyz) if pair.target.index is None else pair.target.index
    source_tree = None if source_index is None else source_index.tree
    sp = pair.source.spacing
    cons = constraints(
        src,
        tgt,
        match,
        pair.detection,
        pair.landmarks,
        found,
        source_tree,
        target_tree=index.tree,
        spacings=(sp, pair.target.spacing),
    )
    nb_src, nb_tgt = pair.neighbours
    start = pair.source.start
    guess = METHODS[match.method]
    if start is None:
        deformed = guess(src, tgt, match, cons, sp, (source_index, index), (nb_src, nb_tgt), rng)
    else:  # the method's guess from the start (its own source index and graph: the points moved)
        deformed = guess(start, tgt, match, cons, sp, (None, index), (None, nb_tgt), rng)
        deformed = start if deformed is None else deformed
    labels = None if cons is None else cons.labels
    search = TargetSearch(sp, labels, index, nb_tgt)
    h = pair.morph.h
    if match.smooth > 0:
        # smooth the field of landing points over the source's neighbour graph
        # (confidence-weighted), then search again from the smoothed positions
        first = local_map(
            src.replace(colors=None),
            tgt.replace(colors=None),
            match,
            h,
            deformed=deformed,
            search=search,
        )
        d = smooth_field(src.xyz, first.d_xyz, first.weight, match.smooth, nb_src, k=match.smooth_k)
        deformed = src.replace(
            xyz=src.xyz + d, normals=src.normals if deformed is None else deformed.normals
        )
    again = _Search(src, tgt, match, h, pair.morph.weights, search)
    if not final and match.smooth > 0:
        return first, deformed.xyz, again
    fwd, landed = again(deformed)
    return fwd, landed, again
