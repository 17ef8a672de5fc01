"""The thin composition of the stages: :func:`match` (one pair) and :func:`morph` (an animation).

Per keyframe pair (source ``P``, target ``Q``)::

    prepare      preprocess (outliers, uniform density) + normals, each one call
    align        global face motion T_target_source (ICP, eq. 1)
    local map    (default) coarse-to-fine rigid patches (facecloud.deformation,
                 MatchConfig.method = "patch") move the source first; then the
                 correct corresponding points (paper steps 1-5) from there, the
                 matched field smoothed (MatchConfig.smooth) and searched again;
                 alternatives: "paper" (no deformation), "deform" (an embedded
                 deformation graph); face partitions + pinned landmarks
                 (MatchConfig.partition / .landmarks)
    interpolate  eq. 2 / eq. 3 -> per point a displacement in the source's head frame;
                 the landing point is snapped onto the target's local tangent plane
    no blanks    target surface no source point reaches joins, moving backward by (1 - t)

Why these defaults (numbers in BENCHMARK.md): the rigid patches give the lowest
correspondence error of the variants measured at ~0.6 s extra for a 40k pair;
"paper" (+ smoothing) is the fastest that still beats plain nearest
neighbours; the deformation graph sits between them in quality and takes
seconds; detected landmarks are not accurate enough to help, so the
partition is off unless landmarks are given.

A frame at local time ``u`` in [0, 1] is ``T(u) (P + u D)`` where ``T(u)`` is
the rigid motion interpolated from identity to ``T_target_source`` and ``D``
the local displacement of eq. 2; with ``MorphConfig.stabilize`` the frames stay
in the source's head frame (``T(u)`` left out; later segments are brought into
keyframe 0's frame).

Several keyframes ``C_0 .. C_{K-1}``: time runs from 0 to K-1; frame time
``t`` belongs to segment ``s = min(floor(t), K-2)`` at local time ``u = t - s``.
Within one segment the point count and order are constant (source points
first, then the target points no source point covers); they change between
segments.
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial import cKDTree

from facecloud import registration
from facecloud.cloud import PointCloud, as_rng, median_spacing
from facecloud.config import Config, MatchConfig, MorphConfig
from facecloud.correspondence import Correspondences, KDTreeIndex, correct_correspondences
from facecloud.errors import InputError
from facecloud.interpolation import interpolate, interpolate_normals, land_on_surface, rbf_weights
from facecloud.normals import normals_and_neighbours
from facecloud.partition import LANDMARKS
from facecloud.preprocess import preprocess

__all__ = ["MatchResult", "Segment", "local_motion", "match", "morph", "prepare", "segment"]

Landmarks = dict[str, NDArray[np.float64]]


@dataclass(frozen=True)
class MatchResult:
    """Where every kept source point lands on the target.

    kept : (n_source,) bool
        Source points (in the input's order) that survived preprocessing.
    target_xyz : (n_kept, 3) float64
        Where each kept source point lands, in the TARGET's frame.
    weight : (n_kept,) float64 in [0, 1]
        Confidence of the correspondence (1 = mutual match).
    T_target_source : (4, 4) float64
        The global face motion (rigid), source -> target frame.
    """

    kept: NDArray[np.bool_]
    target_xyz: NDArray[np.float64]
    weight: NDArray[np.float64]
    T_target_source: NDArray[np.float64]


@dataclass(frozen=True)
class Segment:
    """Everything needed to make the frames between two keyframes (in the source's head frame).

    ``xyz0``/``normals0``/``colors0`` (m, .) are the frame at u=0 and
    ``d_xyz``/``d_normals``/``d_colors`` the eq. 2 increments, so the frame at
    ``u`` is ``T(u) (xyz0 + u d_xyz)``. The first ``n_source`` rows are the
    source points, the rest the target points no source point covers.
    """

    xyz0: NDArray[np.float64]
    d_xyz: NDArray[np.float64]
    normals0: NDArray[np.float64]
    d_normals: NDArray[np.float64]
    colors0: NDArray[np.float64] | None
    d_colors: NDArray[np.float64] | None
    T_target_source: NDArray[np.float64]
    n_source: int
    weight: NDArray[np.float64]

    def frame(self, u: float, stabilize: bool = False) -> PointCloud:
        """The interpolated cloud at local time ``u`` in [0, 1]."""
        xyz = self.xyz0 + u * self.d_xyz
        nrm = self.normals0 + u * self.d_normals
        nrm /= np.maximum(np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None], 1e-12)
        colors = None
        if self.colors0 is not None:
            colors = np.clip(self.colors0 + u * self.d_colors, 0.0, 1.0)
        if not stabilize:  # move the arrays, then build the cloud once
            T = registration.interpolate_rigid(self.T_target_source, u)
            xyz = xyz @ T[:3, :3].T + T[:3, 3]
            nrm = nrm @ T[:3, :3].T
        return PointCloud(xyz=xyz, normals=nrm, colors=colors)


# -- stages -------------------------------------------------------------------------


def prepare(
    cloud: PointCloud, config: Config, rng: np.random.Generator | None = None
) -> tuple[PointCloud, NDArray[np.bool_]]:
    """Preprocess and estimate normals (stages 2-3); returns the cloud and ``kept`` (input order)."""
    cloud, kept, _ = _prepare(cloud, config, rng)
    return cloud, kept


def _prepare(
    cloud: PointCloud, config: Config, rng: np.random.Generator | None = None
) -> tuple[PointCloud, NDArray[np.bool_], NDArray[np.intp] | None]:
    """:func:`prepare` and the plane fits' k-NN graph (None when the cloud brought normals)."""
    if len(cloud) < 10:
        raise InputError(f"a keyframe needs at least 10 points, got {len(cloud)}")
    kept = np.zeros(len(cloud), dtype=bool)
    cloud, index = preprocess(cloud, config.preprocess, rng=rng)
    kept[index] = True
    neighbours = None
    if cloud.normals is None or "curvature" not in cloud.attributes:
        cloud, neighbours = normals_and_neighbours(
            cloud, k=config.normals.k, orientation=config.normals.orientation
        )
    return cloud, kept, neighbours


def _prepare_all(
    clouds: list[PointCloud], config: Config, rng: np.random.Generator
) -> list[tuple[PointCloud, NDArray[np.bool_], NDArray[np.intp] | None]]:
    """:func:`_prepare` for every keyframe, two at a time.

    The k-d tree queries and most array work release the GIL, so two threads
    overlap on two cores. Each keyframe draws from its own generator spawned
    from ``rng``: the result does not depend on the order the threads run.
    """
    rngs = rng.spawn(len(clouds))
    with ThreadPoolExecutor(max_workers=2) as pool:
        return list(pool.map(lambda c, g: _prepare(c, config, g), clouds, rngs))


def align(
    source: PointCloud, target: PointCloud, config: Config, rng: np.random.Generator | None = None
) -> NDArray[np.float64]:
    """Global face motion ``T_target_source`` (4, 4): the registration stage (eq. 1)."""
    result = registration.align(source, target, config.registration, rng=rng)
    return np.asarray(result.T_target_source, dtype=np.float64)


@dataclass(frozen=True)
class LocalMap:
    """Eq. 2 at t=1 for every point of one cloud toward another (same frame)."""

    d_xyz: NDArray[np.float64]
    d_normals: NDArray[np.float64]
    d_colors: NDArray[np.float64] | None
    weight: NDArray[np.float64]


def local_map(
    src: PointCloud,
    tgt: PointCloud,
    match_config: MatchConfig,
    morph_config: MorphConfig,
    guess: NDArray[np.float64] | None = None,
    deformed: PointCloud | None = None,
    labels: tuple[NDArray[np.int64], NDArray[np.int64]] | None = None,
    spacing: float | None = None,
    target_index: KDTreeIndex | None = None,
    target_neighbours: NDArray[np.intp] | None = None,
) -> LocalMap:
    """Correct corresponding points + RBF weights -> the eq. 2 increments of ``src`` toward ``tgt``.

    Both clouds in the same frame with normals. ``guess`` (n, 3): where each
    source point should land tangentially (its normal offset is snapped to the
    target's tangent plane). ``deformed``: the source after a non-rigid
    deformation (same points): correspondences are searched from it and it is
    the guess. ``labels`` (source, target): correspondences only within equal
    labels (face partition). ``target_index`` (a k-d tree of ``tgt.xyz``) and
    ``target_neighbours`` (its k-NN graph, the point itself first) are built
    or searched here when not given.
    """
    if spacing is None:
        spacing = median_spacing(src.xyz if len(src) >= 2 else tgt.xyz)
    probe = src if deformed is None else deformed
    if target_index is None:
        target_index = KDTreeIndex(tgt.xyz)
    corr = _correspondences(
        probe.xyz, tgt.xyz, match_config, spacing, labels, target_index, target_neighbours
    )
    if deformed is not None:
        guess = deformed.xyz
    idx = corr.index
    qx, qn = tgt.xyz[idx], tgt.normals[idx]  # (n, k, 3) the corresponding sets, gathered once
    use_color = src.colors is not None and tgt.colors is not None
    qc = tgt.colors[idx] if use_color else None
    fp = probe.normals if not use_color else np.hstack([probe.normals, src.colors])
    fq = qn if not use_color else np.concatenate([qn, qc], axis=2)
    w_norm, h = rbf_weights(fp, fq, morph_config.h, "normalized")
    if guess is None:
        # a mutual match: project P itself (removes the half-spacing discretisation);
        # a step-4 match: the weighted mean of the Q_ij (the point moved away on purpose)
        guess = np.where((corr.step == 3)[:, None], src.xyz, np.einsum("nk,nkd->nd", w_norm, qx))
    q = land_on_surface(qx, w_norm, qn, guess)
    # points left hanging over a gap of the target: an opening (surface behind it,
    # e.g. the inside of an opening mouth) must not be hidden, so those land on its rim
    tree = target_index.tree
    landed = np.einsum("nk,nkd->nd", w_norm, q)
    gap = tree.query(landed, k=1, workers=-1)[0]
    hang = np.flatnonzero(gap > 3.0 * spacing)
    opening = np.zeros(len(q), dtype=bool)
    if len(hang):
        view = None if src.camera is None else src.camera.position
        opening[hang] = _surface_behind(
            landed[hang], probe.normals[hang], tree, spacing, view, gap=gap[hang]
        )
        if opening.any():
            q = land_on_surface(qx, w_norm, qn, guess, opening=opening)
        # far over a hole of missing data the rim's tangent plane, extrapolated, leaves
        # the surface (ICT jawOpen: 3 % of the points, ~10 mm off): those keep the guess,
        # the (smoothed) field's own extrapolation of the motion around them
        far = hang[~opening[hang] & (gap[hang] > _HOLE_FAR_SPACINGS * spacing)]
        if len(far):
            short = np.asarray(guess)[far] - np.einsum("nk,nkd->nd", w_norm[far], q[far])
            q[far] += short[:, None, :]
    w = w_norm if morph_config.weights == "normalized" else rbf_weights(fp, fq, h, "printed")[0]
    d_xyz = interpolate(src.xyz, q, w, 1.0) - src.xyz
    d_nrm = interpolate_normals(src.normals, qn, w, 1.0) - src.normals
    d_col = None
    if use_color:
        d_col = interpolate(src.colors, qc, w, 1.0) - src.colors
        # over a hole of missing data the target has no colour to give: the rim's
        # (a brow, a lip) would smear across it, so those points keep their own
        fill = hang[~opening[hang]]
        d_col[fill] = 0.0
    # normal compatibility lowers the confidence of matches that face another way
    facing = np.clip(np.einsum("nd,nd->n", probe.normals, tgt.normals[corr.chosen]), 0.0, 1.0)
    return LocalMap(d_xyz=d_xyz, d_normals=d_nrm, d_colors=d_col, weight=corr.confidence * facing)


# a point landing this many spacings over a hole of the target keeps its guess (local_map);
# target-only points: hidden behind the source's surface only when it is this far, and
# lifted onto the source surface when their start is this far off it (_extras_start)
_HOLE_FAR_SPACINGS = 10.0
_HIDDEN_SPACINGS = 10.0
_OFF_SOURCE_SPACINGS = 1.0


def _surface_behind(
    xyz: NDArray[np.float64],
    normals: NDArray[np.float64],
    tree: cKDTree,
    spacing: float,
    viewpoint: NDArray[np.float64] | None = None,
    depth_spacings: float = 80.0,
    toward: bool = False,
    gap: NDArray[np.float64] | None = None,
) -> NDArray[np.bool_]:
    """(n,) True where the cloud in ``tree`` has surface behind ``xyz``, up to ``depth_spacings``.

    Behind = away from ``viewpoint`` along the viewing ray when the sensor is
    known, else along ``-normals``; probed every 2 spacings, a hit within 1.5
    spacings of a probe. Over an opening (a mouth whose inside the scan sees)
    there is surface behind; over a hole of missing data there is not.
    ``gap`` (n,): how far each point is from the cloud. A point over the middle
    of a wide gap looks through it with a wider beam (half the gap), starting
    twice the gap behind, so that the rim of a plain hole is not taken for
    surface behind: a mouth's inside trimmed at its depth steps (a ring of no
    data between the lips and the cavity) is still seen through the gap.
    """
    if viewpoint is None:
        away = -normals
    else:
        away = xyz - viewpoint
        away /= np.maximum(np.linalg.norm(away, axis=1, keepdims=True), 1e-300)
    if toward:  # in front instead: between the points and the sensor
        away = -away
    depths = np.arange(2.0, depth_spacings, 2.0) * spacing
    probes = xyz[None, :, :] + depths[:, None, None] * away[None, :, :]  # (depths, n, 3)
    gap = np.zeros(len(xyz)) if gap is None else np.asarray(gap, dtype=np.float64)
    beam = np.maximum(1.5 * spacing, 0.5 * gap)
    d, _ = tree.query(probes.reshape(-1, 3), k=1, workers=-1, distance_upper_bound=beam.max())
    hit = d.reshape(len(depths), len(xyz)) <= beam[None, :]
    hit &= depths[:, None] >= 2.0 * gap[None, :]
    return hit.any(axis=0)


def _correspondences(
    src_xyz: NDArray[np.float64],
    tgt_xyz: NDArray[np.float64],
    cfg: MatchConfig,
    spacing: float,
    labels: tuple[NDArray[np.int64], NDArray[np.int64]] | None,
    target_index: KDTreeIndex | None = None,
    target_neighbours: NDArray[np.intp] | None = None,
) -> Correspondences:
    """:func:`correct_correspondences`, run per partition label when ``labels`` are given.

    ``target_index`` and ``target_neighbours`` (over all of ``tgt_xyz``) serve
    the search without labels, when it uses a k-d tree.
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


def segment(
    source: PointCloud,
    target: PointCloud,
    config: Config | None = None,
    T_target_source: ArrayLike | None = None,
    rng: np.random.Generator | int | None = None,
    landmarks: tuple[Landmarks, Landmarks] | None = None,
    neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] | None = None,
) -> Segment:
    """One keyframe pair, prepared clouds (normals present) -> a :class:`Segment`.

    ``landmarks``: (source's, target's), each in its own cloud's frame.
    ``neighbours``: (source's, target's) k-NN graphs from the normals stage
    (the point itself first), reused instead of searched again.
    """
    config = config or Config()
    T = (
        align(source, target, config, as_rng(rng))
        if T_target_source is None
        else np.asarray(T_target_source, float)
    )
    T_source_target = np.linalg.inv(T)
    tgt = target.transform(T_source_target)  # work in the source's head frame
    if (source.colors is None) != (target.colors is None):
        source, tgt = source.replace(colors=None), tgt.replace(colors=None)
    fwd, landed = local_motion(
        source, tgt, config, rng, _landmarks_in(landmarks, T_source_target), neighbours
    )
    # no blanks: target points no source point reaches at u=1 join the segment
    spacing = median_spacing(tgt.xyz, neighbours=None if neighbours is None else neighbours[1])
    landed_tree = cKDTree(landed)
    d, _ = landed_tree.query(tgt.xyz, k=1, workers=-1)
    uncovered = np.flatnonzero(d > config.morph.blank_spacings * spacing)
    xyz0, d_xyz = source.xyz, fwd.d_xyz
    nrm0, d_nrm = source.normals, fwd.d_normals
    col0, d_col = source.colors, fwd.d_colors
    weight = fwd.weight
    if len(uncovered):
        extra = tgt.select(uncovered)
        if config.morph.extras == "field":
            # they ride backward with the motion of the surface around them: the
            # displacement of the nearest landed source points (inverse-distance mean)
            dist, nb = landed_tree.query(extra.xyz, k=min(8, len(landed)), workers=-1)
            dist, nb = dist.reshape(len(extra), -1), nb.reshape(len(extra), -1)
            w_nb = 1.0 / np.maximum(dist, 1e-3 * spacing)
            w_nb /= w_nb.sum(axis=1, keepdims=True)
            start = extra.xyz - np.einsum("nk,nkd->nd", w_nb, (landed - source.xyz)[nb])
            start = _extras_start(extra, source, start, config, spacing)
            n_start = extra.normals
            c_start = extra.colors
            w_extra = 0.5 * np.einsum("nk,nk->n", w_nb, fwd.weight[nb])
        else:
            # they start straight "above" themselves on the source surface: each keeps its
            # tangential position and is snapped onto the source's local tangent plane
            back = local_map(
                extra,
                source,
                _backward_match(config.match),
                MorphConfig(h=config.morph.h),
                guess=extra.xyz,
                spacing=spacing,
            )
            start = extra.xyz + back.d_xyz
            n_start = extra.normals + back.d_normals
            n_start /= np.maximum(np.linalg.norm(n_start, axis=1, keepdims=True), 1e-12)
            c_start = None if col0 is None else extra.colors + back.d_colors
            w_extra = back.weight
        # at u=0 at their start, at u=1 on their own place: moved backward by (1 - u)
        xyz0 = np.vstack([xyz0, start])
        d_xyz = np.vstack([d_xyz, extra.xyz - start])
        nrm0 = np.vstack([nrm0, n_start])
        d_nrm = np.vstack([d_nrm, extra.normals - n_start])
        if col0 is not None:
            col0 = np.vstack([col0, c_start])
            d_col = np.vstack([d_col, extra.colors - c_start])
        weight = np.concatenate([weight, w_extra])
    return Segment(
        xyz0=xyz0,
        d_xyz=d_xyz,
        normals0=nrm0,
        d_normals=d_nrm,
        colors0=col0,
        d_colors=d_col,
        T_target_source=T,
        n_source=len(source),
        weight=weight,
    )


def _extras_start(
    extra: PointCloud,
    source: PointCloud,
    start: NDArray[np.float64],
    config: Config,
    spacing: float,
) -> NDArray[np.float64]:
    """Where target-only points start (u=0), given where the field around them puts them.

    Those the source's own surface hides from its sensor (the inside of a mouth that
    opens) wait where they are and are uncovered, but only when that surface is more
    than ``_HIDDEN_SPACINGS`` away: skin that moved a little behind the source's surface
    (lips pressed back) rides like the rest. A start more than ``_OFF_SOURCE_SPACINGS``
    off the source's surface is wrong (the field around the point did not follow it,
    e.g. skin sliding sideways): such a point starts straight "above" itself on the
    source surface instead, as with ``MorphConfig.extras = "project"``, when that
    move is at most twice the field's own plus 3 spacings.
    """
    tree = cKDTree(source.xyz)
    # toward the sensor: its position when known, else along the normals (which face it)
    hidden = _surface_behind(
        extra.xyz,
        extra.normals,
        tree,
        spacing,
        None if source.camera is None else source.camera.position,
        toward=True,
    )
    hidden &= tree.query(extra.xyz, k=1, workers=-1)[0] > _HIDDEN_SPACINGS * spacing
    start = np.where(hidden[:, None], extra.xyz, start)
    j = tree.query(start, k=1, workers=-1)[1]
    off = np.abs(np.einsum("nd,nd->n", start - source.xyz[j], source.normals[j]))
    lift = np.flatnonzero(~hidden & (off > _OFF_SOURCE_SPACINGS * spacing))
    if len(lift):
        back = local_map(
            extra.select(lift),
            source,
            _backward_match(config.match),
            MorphConfig(h=config.morph.h),
            guess=extra.xyz[lift],
            spacing=spacing,
        )
        # ...unless that move is much longer than the field's own (a far, wrong part of
        # the source: 5 points of the synthetic surprise were lifted ~90 mm)
        reach = np.linalg.norm(extra.xyz[lift] - start[lift], axis=1)
        ok = np.linalg.norm(back.d_xyz, axis=1) <= 2.0 * reach + 3.0 * spacing
        start[lift[ok]] = extra.xyz[lift[ok]] + back.d_xyz[ok]
    return start


def _landmarks_in(
    landmarks: tuple[Landmarks, Landmarks] | None, T_source_target: NDArray[np.float64]
) -> tuple[Landmarks, Landmarks] | None:
    """The target's landmarks moved into the source's head frame."""
    if landmarks is None:
        return None
    R, t = T_source_target[:3, :3], T_source_target[:3, 3]
    return landmarks[0], {k: R @ np.asarray(v) + t for k, v in landmarks[1].items()}


def _load_landmarks(config: Config, n: int) -> list[Landmarks] | None:
    if not config.match.landmarks:
        return None
    from facecloud.partition import load_landmarks

    return load_landmarks(config.match.landmarks, n)


# detected anchors are trusted only when the two scans' nose tips agree (after the rigid
# motion; they do within 0.5-4 mm on the benchmark pairs, while on real Kinect scans whose
# detection failed they were 60-160 mm apart) and a pair moves at most this far (a jaw opened
# wide moves the lower lip ~40 mm)
_NOSE_AGREE_MM = 10.0
_ANCHOR_REACH_MM = 50.0


def _anchored(
    name: str,
    given: tuple[set[str], set[str]],
    seen: tuple[set[str], set[str]],
    noses_agree: bool,
    moved: float,
) -> bool:
    """Whether a landmark pair is trusted to anchor the local motion.

    ``given``: the names a landmark file gave for (source, target); ``seen``:
    the detected names each scan shows (:attr:`facecloud.partition.Landmarks.observed`);
    ``noses_agree``: the two nose tips within ``_NOSE_AGREE_MM``; ``moved``:
    how far the pair moves. Landmarks from a file always anchor. Of the
    detected ones only the lips' inner edges, when either scan shows the
    mouth's rim (an open mouth or a slit; a closed mouth's mid-line crease
    then matches it), the nose tips agree and the pair moves at most
    ``_ANCHOR_REACH_MM``: they show how far a jaw opened. Detected mouth
    corners do not (one read 30 mm off a smiling ICT mouth; over 24 pairs the
    lips alone gave 1.99 mm against 2.09 with the corners), nor eye corners
    (an eye corner read off opening lids was 13 mm off) or the nose tip
    (BENCHMARK.md).
    """
    if name in given[0] and name in given[1]:
        return True
    return (
        name.startswith("lip_")
        and (name in seen[0] or name in seen[1])
        and noses_agree
        and moved <= _ANCHOR_REACH_MM
    )


def local_motion(
    src: PointCloud,
    tgt: PointCloud,
    config: Config,
    rng: np.random.Generator | int | None = None,
    landmarks: tuple[Landmarks, Landmarks] | None = None,
    neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] | None = None,
) -> tuple[LocalMap, NDArray[np.float64]]:
    """The forward local motion of ``src`` onto ``tgt`` (same frame, the rigid motion removed).

    ``MatchConfig.method == "deform"`` first fits an embedded deformation
    graph and searches the correspondences from the deformed source;
    ``"patch"`` (the default) the local rigid patches of
    :mod:`facecloud.deformation`, anchored on the landmark pairs
    :func:`_anchored` trusts (``MatchConfig.anchor``). With
    ``MatchConfig.partition`` (or ``landmarks`` given: name -> (3,) in this
    same frame, missing names detected) correspondences stay within matching
    face partitions and the deformation pins the landmarks. Returns the eq. 2
    increments (with the configured weights) and where every point is at u=1
    with normalised weights (n, 3). ``neighbours``: as :func:`segment`'s.
    """
    deformed = None
    labels = None
    pins = None
    anchors = None
    use_anchors = config.match.method == "patch" and config.match.anchor > 0
    if config.match.partition or landmarks is not None or use_anchors:
        from facecloud.partition import Landmarks as Found
        from facecloud.partition import detect_landmarks, landmark_points, partition

        given = landmarks or ({}, {})

        def detect(cloud: PointCloud, marks: Landmarks) -> Found:
            return detect_landmarks(cloud) if any(k not in marks for k in LANDMARKS) else Found()

        with ThreadPoolExecutor(max_workers=2) as pool:  # the two scans at once
            founds = list(pool.map(detect, (src, tgt), given))
        lm, seen = [], []
        for marks, found in zip(given, founds, strict=True):
            lm.append(
                {k: np.asarray(marks.get(k, found.get(k)), dtype=np.float64) for k in LANDMARKS}
            )
            seen.append(set(found.observed))
        if config.match.partition or landmarks is not None:
            labels = (
                partition(src, lm[0]).astype(np.int64),
                partition(tgt, lm[1]).astype(np.int64),
            )
        idx = landmark_points(src, lm[0])
        pins = (idx, np.array([lm[1][k] for k in LANDMARKS]))
        names = (set(given[0]), set(given[1]))
        noses = float(np.linalg.norm(lm[0]["nose_tip"] - lm[1]["nose_tip"])) <= _NOSE_AGREE_MM
        keep = [
            i
            for i, k in enumerate(LANDMARKS)
            if _anchored(
                k, names, (seen[0], seen[1]), noses, float(np.linalg.norm(lm[1][k] - lm[0][k]))
            )
        ]
        if use_anchors and keep:
            anchors = (idx[keep], pins[1][keep])
    if config.match.method == "deform":
        from facecloud.correspondence import fit_deformation

        graph = fit_deformation(
            src.xyz, src.normals, tgt.xyz, tgt.normals, rng=rng, landmarks=pins, labels=labels
        )
        xyz, nrm = graph.apply(src.xyz, src.normals)
        deformed = src.replace(xyz=xyz, normals=nrm)
    nb_src, nb_tgt = neighbours or (None, None)
    sp = median_spacing(src.xyz, neighbours=nb_src)
    index = KDTreeIndex(tgt.xyz)  # the target's tree, searched by every pass below
    shared = dict(labels=labels, spacing=sp, target_index=index, target_neighbours=nb_tgt)
    if config.match.method == "patch":
        from facecloud.deformation import carry_field, patch_field

        disp, sample = patch_field(
            src.xyz,
            src.normals,
            tgt.xyz,
            tgt.normals,
            sp,
            sample=config.match.patch_sample,
            iterations=config.match.patch_iterations,
            rng=rng,
            source_colors=src.colors,
            target_colors=tgt.colors,
            color_weight=config.match.patch_color,
            anchors=anchors,
            anchor_weight=config.match.anchor,
            target_tree=index.tree,
        )
        d = carry_field(src.xyz, src.xyz[sample], disp, width=max(4.0 * sp, 5.0))
        deformed = src.replace(xyz=src.xyz + d)
    if config.match.smooth > 0:
        # smooth the field of landing points over the source's neighbour graph
        # (confidence-weighted), then search again from the smoothed positions
        first = local_map(
            src.replace(colors=None),
            tgt.replace(colors=None),
            config.match,
            MorphConfig(h=config.morph.h),
            deformed=deformed,
            **shared,
        )
        d = _smooth_field(src.xyz, first.d_xyz, first.weight, config.match.smooth, nb_src)
        deformed = src.replace(
            xyz=src.xyz + d, normals=src.normals if deformed is None else deformed.normals
        )
    fwd = local_map(src, tgt, config.match, config.morph, deformed=deformed, **shared)
    if config.morph.weights == "normalized":
        return fwd, src.xyz + fwd.d_xyz
    plain = MorphConfig(h=config.morph.h)
    landing = local_map(src, tgt, config.match, plain, deformed=deformed, **shared)
    return fwd, src.xyz + landing.d_xyz


def _backward_match(cfg: MatchConfig) -> MatchConfig:
    return MatchConfig(
        k=cfg.k, eps1_spacings=cfg.eps1_spacings, eps2_spacings=cfg.eps2_spacings, search=cfg.search
    )


# -- public API ---------------------------------------------------------------------


def match(
    source: PointCloud,
    target: PointCloud,
    config: Config | None = None,
    rng: np.random.Generator | int | None = None,
) -> MatchResult:
    """Where every (kept) source point lands on the target, in the target's frame.

    ``rng`` drives the random parts of preprocessing and registration (seed for repeatable runs).
    """
    config = config or Config()
    gen = as_rng(rng)
    _check_pair(source, target)
    (src, kept, nb_src), (tgt, _, nb_tgt) = _prepare_all([source, target], config, gen)
    _check_units(src, tgt, neighbours=(nb_src, nb_tgt))
    T = align(src, tgt, config, gen)
    tgt_s = tgt.transform(np.linalg.inv(T))
    if (src.colors is None) != (tgt_s.colors is None):
        src, tgt_s = src.replace(colors=None), tgt_s.replace(colors=None)
    lms = _load_landmarks(config, 2)
    pair = None if lms is None else (lms[0], lms[1])
    fwd, landed = local_motion(
        src, tgt_s, config, gen, _landmarks_in(pair, np.linalg.inv(T)), (nb_src, nb_tgt)
    )
    return MatchResult(
        kept=kept,
        target_xyz=landed @ T[:3, :3].T + T[:3, 3],
        weight=np.clip(fwd.weight, 0.0, 1.0),
        T_target_source=T,
    )


def morph(
    clouds: list[PointCloud],
    times: ArrayLike,
    config: Config | None = None,
    progress: Any = None,
    rng: np.random.Generator | int | None = None,
) -> list[PointCloud]:
    """Intermediate clouds through the keyframes ``clouds`` at ``times`` in [0, K-1].

    ``progress``: optional callable ``progress(done, total)`` called as work
    advances (the CLI passes a rich progress bar). ``rng`` drives the random
    parts of preprocessing and registration (seed for repeatable runs).
    """
    config = config or Config()
    gen = as_rng(rng)
    if len(clouds) < 2:
        raise InputError(f"morph needs at least 2 keyframes, got {len(clouds)}")
    times = np.atleast_1d(np.asarray(times, dtype=np.float64))
    K = len(clouds)
    if times.size == 0:
        raise InputError("no frame times given")
    if not np.all(np.isfinite(times)) or times.min() < 0 or times.max() > K - 1:
        raise InputError(
            f"frame times must lie in [0, {K - 1}] for {K} keyframes, got {times.min()}..{times.max()}"
        )
    for i in range(K - 1):
        _check_pair(clouds[i], clouds[i + 1], f"keyframes {i} and {i + 1}")
    lms = _load_landmarks(config, K)
    prepared, _, graphs = zip(*_prepare_all(clouds, config, gen), strict=True)
    for i in range(K - 1):
        _check_units(prepared[i], prepared[i + 1], f"keyframes {i} and {i + 1}", graphs[i : i + 2])
    seg_of = np.minimum(np.floor(times).astype(int), K - 2)
    needed = sorted(set(seg_of.tolist()))
    total = len(needed) + len(times)
    done = 0
    segments: dict[int, Segment] = {}
    # head frame of keyframe s expressed in keyframe 0's frame (for stabilised output)
    T0: list[NDArray[np.float64]] = [np.eye(4)]
    for s in range(max(needed) + 1):
        if s in needed or config.morph.stabilize:
            pair = None if lms is None else (lms[s], lms[s + 1])
            segments[s] = segment(
                prepared[s],
                prepared[s + 1],
                config,
                rng=gen,
                landmarks=pair,
                neighbours=(graphs[s], graphs[s + 1]),
            )
            T0.append(T0[-1] @ np.linalg.inv(segments[s].T_target_source))
        if s in needed:
            done += 1
            if progress:
                progress(done, total)
    frames = []
    for t, s in zip(times, seg_of, strict=True):
        cloud = segments[s].frame(float(t - s), stabilize=config.morph.stabilize)
        if config.morph.stabilize and s > 0:
            cloud = cloud.transform(T0[s])
        frames.append(cloud)
        done += 1
        if progress:
            progress(done, total)
    return frames


# -- checks and helpers ---------------------------------------------------------------


def _smooth_field(
    xyz: NDArray[np.float64],
    d: NDArray[np.float64],
    weight: NDArray[np.float64],
    iterations: int,
    neighbours: NDArray[np.intp] | None = None,
    k: int = 16,
) -> NDArray[np.float64]:
    """Confidence-weighted neighbour averaging of a displacement field (Jacobi sweeps, sparse).

    Over the ``k`` nearest neighbours of every point (itself included), taken
    from ``neighbours`` (the normals stage's graph) when it has as many.
    """
    from scipy.sparse import csr_matrix

    n = len(xyz)
    k = min(k, n)
    if neighbours is not None and neighbours.shape == (n, k):
        nb = neighbours
    else:
        _, nb = cKDTree(xyz).query(xyz, k=k, workers=-1)
    w = np.maximum(weight, 0.05)[nb]
    w /= w.sum(axis=1, keepdims=True)
    W = csr_matrix((w.ravel(), nb.ravel(), np.arange(0, n * k + 1, k)), shape=(n, n))
    out = np.asarray(d, dtype=np.float64)
    for _ in range(iterations):
        out = W @ out
    return out


def _check_pair(a: PointCloud, b: PointCloud, what: str = "source and target") -> None:
    for name, c in (("first", a), ("second", b)):
        if not isinstance(c, PointCloud):
            raise InputError(f"{what}: the {name} is not a PointCloud but {type(c).__name__}")
        if len(c) == 0:
            raise InputError(f"{what}: the {name} cloud is empty")
        if not np.all(np.isfinite(c.xyz)):
            raise InputError(f"{what}: the {name} cloud has non-finite coordinates")


def _check_units(
    a: PointCloud,
    b: PointCloud,
    what: str = "source and target",
    neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] = (None, None),
) -> None:
    """Same unit: spacings and extents within a factor 3 (mm vs cm differ by 10)."""
    sa = median_spacing(a.xyz, neighbours=neighbours[0])
    sb = median_spacing(b.xyz, neighbours=neighbours[1])
    ea = np.linalg.norm(np.ptp(a.xyz, axis=0))
    eb = np.linalg.norm(np.ptp(b.xyz, axis=0))
    ratio = max(ea, eb) / max(min(ea, eb), 1e-300)
    if ratio > 3.0 or max(sa, sb) / max(min(sa, sb), 1e-300) > 5.0:
        raise InputError(
            f"{what} look like different units: extents {ea:.4g} vs {eb:.4g}, "
            f"spacings {sa:.4g} vs {sb:.4g} (expected the same unit, e.g. both mm)"
        )


# -- files ----------------------------------------------------------------------------


def write_match(path: str | Any, result: MatchResult) -> None:
    """Write a :class:`MatchResult` as ``.npz`` (kept, target_xyz, weight, T_target_source), atomically."""
    from facecloud._atomic import atomic_open

    with atomic_open(path, "wb") as f:
        np.savez(
            f,
            kept=result.kept,
            target_xyz=result.target_xyz,
            weight=result.weight,
            T_target_source=result.T_target_source,
        )


def write_frames(frames: list[PointCloud], times: ArrayLike, out_dir: str | Any) -> list[str]:
    """Binary PLY frames ``frame_0000.ply`` ... and ``frames.json`` in ``out_dir``, all atomic.

    ``frames.json`` is ``{"frames": [{"t": <float>, "path": "<file name>"}, ...]}``.
    Returns the file names.
    """
    import json
    from concurrent.futures import ThreadPoolExecutor
    from pathlib import Path

    from facecloud._atomic import atomic_open
    from facecloud.io import write

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    names = [f"frame_{i:04d}.ply" for i in range(len(frames))]
    # a few files at once: each write ends in an fsync that waits for the disk, and
    # numpy's copies and the system calls release the GIL (30 frames of 37k points:
    # 0.11-0.13 s instead of 0.27-0.29 s one after the other, loaded machine)
    with ThreadPoolExecutor(max_workers=4) as pool:
        jobs = [
            pool.submit(write, cloud, out / name) for cloud, name in zip(frames, names, strict=True)
        ]
        try:
            for job in jobs:
                job.result()
        except BaseException:
            for job in jobs:
                job.cancel()
            raise
    index = {
        "frames": [
            {"t": float(t), "path": n} for t, n in zip(np.atleast_1d(times), names, strict=True)
        ]
    }
    with atomic_open(out / "frames.json", "w") as f:
        json.dump(index, f, indent=1)
    return names


def frame_times(
    n_keyframes: int, frames: int | None = None, at: str | None = None
) -> NDArray[np.float64]:
    """Frame times from ``--frames N`` (evenly over [0, K-1], both ends included) or ``--at T1,T2,...``."""
    if (frames is None) == (at is None):
        raise InputError("give exactly one of --frames N or --at T1,T2,...")
    if at is not None:
        try:
            return np.array([float(x) for x in at.split(",") if x.strip()], dtype=np.float64)
        except ValueError:
            raise InputError(f"--at must be comma-separated numbers, got {at!r}") from None
    if frames < 2:
        raise InputError(f"--frames must be at least 2, got {frames}")
    return np.linspace(0.0, n_keyframes - 1.0, frames)
