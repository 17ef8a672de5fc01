"""Stage 6: the frames between two keyframes (paper eq. 2 over time, the rigid motion).

A :class:`Segment` holds one keyframe pair's increments (the local motion's, at t=1, plus
the target points that join the segment) and the rigid motion, and makes the frame at any
local time ``u``: ``T(u) (xyz0 + u d_xyz)``, ``T(u)`` the global motion interpolated from
the identity to ``T_target_source`` (:func:`facecloud.registration.interpolate_rigid`);
with an :class:`Articulation` (beyond the paper) the torso follows its own rigid path.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud
from facecloud.config import MorphConfig
from facecloud.errors import InputError
from facecloud.interpolation import Increments
from facecloud.registration import interpolate_rigid

if TYPE_CHECKING:
    from facecloud.local.blanks import TargetOnly
    from facecloud.local.landing import LocalMap

__all__ = ["FILE_SWAP", "PARTNERS", "Articulation", "Segment"]

PARTNERS = 8
"""The points of the other scan a frame file's point looks at for one holding its place
(:meth:`Segment.shown`)."""
FILE_SWAP = 1e-6
"""The time (fraction of the segment) a swap takes in the frame files: at once, so that no
frame file holds a place's two scans half shown (rendered alone they let the background
through: 2-6 per mille speckle on real captures, against 0-0.05 swapping at once)."""


@dataclass(frozen=True)
class Articulation:
    """The torso's motion relative to the head's through a segment (beyond the paper).

    Attributes
    ----------
    D : (4, 4) float64
        The torso's rigid motion relative to the head's, in the source's head frame
        (:class:`facecloud.registration.head.HeadAndTorso`: ``T_head^-1 T_torso``).
    torso : (m,) float64
        Each segment point's torso share ``a = 1 - w`` in [0, 1], ``w`` its own scan's head
        weight (:func:`facecloud.registration.head.head_weight`).

    A source point ``x`` starts at ``x`` and its torso share ends moved by ``D``; a joined
    target point ``y`` (where it ends) starts with its share moved by ``D^-1``. The
    increments of eq. 2 carry that part in a straight line; :meth:`offsets` is what turns
    the line into the rigid path ``D(u)`` (:func:`facecloud.registration.interpolate_rigid`
    from the identity to ``D``), so that a torso the sensor saw still stays still while the
    head turns: ``a (P(u) b - (1 - u) P(0) b - u P(1) b)`` with ``P(u) = D(u)``, ``b = x``
    for source points and ``P(u) = D(u) D^-1``, ``b = y`` for target points; zero at ``u =
    0`` and ``u = 1``.
    """

    D: NDArray[np.float64]
    torso: NDArray[np.float64]

    def offsets(
        self, base: NDArray[np.float64], n_source: int, u: float, rotate_only: bool = False
    ) -> NDArray[np.float64]:
        """The torso's offsets from the straight line of eq. 2 at local time ``u``.

        Parameters
        ----------
        base : (m, 3) float64
            The source rows' starts, then the target rows' ends, in the source's head
            frame (mm); or their normals with ``rotate_only``.
        n_source : int
            How many of the first rows are source points.
        u : float
            Local time in [0, 1].
        rotate_only : bool
            Apply only the rotation part (for normals).

        Returns
        -------
        (m, 3) float64
            Each row's offset, scaled by its ``torso`` share; zero at ``u = 0`` and
            ``u = 1``.
        """
        D, Di = self.D, np.linalg.inv(self.D)
        Du = interpolate_rigid(D, u)
        out = np.empty_like(base)
        for rows, path, first, last in (
            (slice(0, n_source), Du, np.eye(4), D),
            (slice(n_source, None), Du @ Di, Di, np.eye(4)),
        ):
            M = path - (1.0 - u) * first - u * last  # affine in the points: one product
            b = base[rows]
            out[rows] = b @ M[:3, :3].T + (0.0 if rotate_only else M[:3, 3])
        out *= self.torso[:, None]
        return out


@dataclass(frozen=True)
class Segment(Increments):
    """Everything needed to make the frames between two keyframes (in the source's head frame).

    The frame at local time ``u`` is ``T(u) (xyz0 + u d_xyz)``. The first ``n_source``
    rows are the source points, the rest the target points that join the segment (those
    no source point covers, or with the cross-fade all of them).

    The points, normals, colours and weights are :class:`~facecloud.interpolation.Increments`
    of ``m`` points in the source's head frame (mm).

    Attributes
    ----------
    T_target_source : (4, 4) float64
        The global motion (source's head frame -> target's frame); ``T(u)`` interpolates
        it from the identity.
    n_source : int
        How many of the first rows are source points.
    opacity0, d_opacity : (m,) float64 or None
        The opacity at u=0 and its increment (a point fading in goes 0 -> 1, one fading
        out 1 -> 0); frames then carry an ``opacity`` attribute.
    radius, d_radius : (m,) float64 or None
        Each point's splat radius at u = 0 (mm) and its increment (None: constant), carried
        by the frames as a ``radius`` attribute, ``radius + u d_radius``, which the renderer
        uses instead of sizing splats from the frame's own neighbours (two scans' points
        shown together are twice as dense as either). At its own keyframe's time a point
        has its radius in its own scan (:func:`facecloud.cloud.splat_radii`); toward the
        other's it grows with the stretch of its neighbourhood
        (:func:`facecloud.pair.stretched_radii`), so that splats do not part where the motion
        spreads the points.
    shown0, d_shown : (m,) float64 or None
        The same kind of ramps for a frame *file* (:meth:`shown`), where each place holds
        one scan at a time: with the cross-fade a swapping point swaps at once (over
        :data:`FILE_SWAP`) at its swap time ``sigma`` (not over ``dissolve_time`` at
        ``sigma +- overlap``); a source point with no one to swap with fades out over
        the last ``dissolve_time`` when the target's points swap in, in the frames and
        the files (so that both at u = 1 hold the target's points alone); without the
        cross-fade the opacity ramps themselves.
    articulation : Articulation or None
        A torso moving apart from the head; the frame at ``u`` is then
        ``T(u) (xyz0 + u d_xyz + offsets(u))`` (:class:`Articulation`; normals alike).
    """

    T_target_source: NDArray[np.float64]
    n_source: int
    opacity0: NDArray[np.float64] | None = None
    d_opacity: NDArray[np.float64] | None = None
    radius: NDArray[np.float64] | None = None
    d_radius: NDArray[np.float64] | None = None
    shown0: NDArray[np.float64] | None = None
    d_shown: NDArray[np.float64] | None = None
    articulation: Articulation | None = None

    @classmethod
    def join(
        cls,
        source: PointCloud,
        forward: LocalMap,
        extra: TargetOnly | None,
        T_target_source: NDArray[np.float64],
        vanish: NDArray[np.bool_] | None = None,
        swap: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
        morph: MorphConfig | None = None,
    ) -> Segment:
        """The source's points moved by ``forward``, followed by the target-only points ``extra``.

        With ``morph``'s ``fade_time``, ``dissolve_time`` and ``overlap`` (its
        ``swap_overlap``): a fade takes ``fade_time`` of the segment (in (0, 1]): fading in, the
        opacity is ``clip(u / fade_time)``; fading out, ``clip((1 - u) / fade_time)``.

        ``swap`` (the cross-fade, beyond the paper): swap times in [0, 1] of the
        source points (n,, NaN: the point has no one to swap with and stays) and of
        ``extra``'s (e,) (:func:`facecloud.local.crossfade.swap_field`). Each is mapped to
        ``sigma = overlap + dissolve_time / 2 + tau (1 - 2 overlap - dissolve_time)``;
        a source point that does not vanish fades out over ``dissolve_time``
        centred on ``sigma + overlap``, a covered extra point fades in centred on
        ``sigma - overlap``: each place shows both scans' points for ``2 overlap``
        of the segment (no gap where their swap times differ a little) and the
        frames at u = 0 and u = 1 are exactly the source's and the target's
        points. Requires ``dissolve_time > 0``, ``overlap >= 0`` and
        ``2 overlap + dissolve_time < 1``. The frame files' ramps (``shown0``,
        ``d_shown``): a source point that swaps goes, an extra point comes, at once at
        ``sigma`` (over :data:`FILE_SWAP`), so that where both scans are shown at once
        the file holds the one the swap has reached. When some source points swap,
        those with no one to swap with (that do not vanish) fade out over the last
        ``dissolve_time``, in both ramps: the frame and the file at u = 0 hold exactly
        the source's points, at u = 1 exactly the target's.

        Parameters
        ----------
        source : PointCloud
            The prepared source, ``n`` points with normals, in its head frame (mm).
        forward : LocalMap
            The source points' eq. 2 increments and weights (same frame).
        extra : TargetOnly or None
            The target points that join, ``e`` of them, in the source's head frame.
        T_target_source : (4, 4) float64
            The global motion.
        vanish : (n,) bool, optional
            The source points that fade out; with it the target-only points fade in.
            None (and no ``swap``): no fades, every point opaque.
        swap : ((n,) float64, (e,) float64), optional
            The swap times (see above); None: no cross-fade.
        morph : MorphConfig, optional
            Default ``MorphConfig()``: ``fade_time`` in (0, 1]; ``dissolve_time`` and
            ``swap_overlap`` (``overlap`` above), fractions of the segment used only
            with ``swap``.

        Returns
        -------
        Segment
            ``n + e`` rows; ``opacity0``/``d_opacity``/``shown0``/``d_shown`` None without
            ``vanish`` and ``swap``; ``radius`` and ``articulation`` None.

        Raises
        ------
        InputError
            ``fade_time`` outside (0, 1], or (with ``swap``) ``dissolve_time <= 0``,
            ``overlap < 0`` or ``2 overlap + dissolve_time >= 1``.
        """
        morph = morph or MorphConfig()
        fade_time, dissolve_time, overlap = morph.fade_time, morph.dissolve_time, morph.swap_overlap
        xyz0, d_xyz = source.xyz, forward.d_xyz
        nrm0, d_nrm = source.normals, forward.d_normals
        col0, d_col = source.colors, forward.d_colors
        weight = forward.weight
        if extra is not None:
            xyz0 = np.vstack([xyz0, extra.xyz0])
            d_xyz = np.vstack([d_xyz, extra.d_xyz])
            nrm0 = np.vstack([nrm0, extra.normals0])
            d_nrm = np.vstack([d_nrm, extra.d_normals])
            if col0 is not None:
                col0 = np.vstack([col0, extra.colors0])
                d_col = np.vstack([d_col, extra.d_colors])
            weight = np.concatenate([weight, extra.weight])
        opacity0 = d_opacity = shown0 = d_shown = None
        if vanish is not None or swap is not None:
            n, e = len(source), 0 if extra is None else len(extra.xyz0)
            if not 0.0 < fade_time <= 1.0:
                raise InputError(f"morph.fade_time must lie in (0, 1], got {fade_time}")
            gone = np.zeros(n, bool) if vanish is None else np.asarray(vanish, dtype=bool)
            # fades: out over the last fade_time, in over the first
            opacity0 = np.concatenate([np.where(gone, 1.0 / fade_time, 1.0), np.zeros(e)])
            d_opacity = np.concatenate(
                [np.where(gone, -1.0 / fade_time, 0.0), np.full(e, 1.0 / fade_time)]
            )
            shown0, d_shown = opacity0.copy(), d_opacity.copy()
            if swap is not None:
                if not (
                    dissolve_time > 0.0 and overlap >= 0.0 and 2 * overlap + dissolve_time < 1.0
                ):
                    raise InputError(
                        "morph.dissolve_time must be > 0, morph.swap_overlap >= 0 and "
                        f"2 swap_overlap + dissolve_time < 1, got {dissolve_time} and {overlap}"
                    )
                # a place shows both scans' points for 2 * overlap around its swap time
                m, dt = overlap, dissolve_time
                raw = np.nan_to_num(np.concatenate([swap[0], swap[1]]), nan=0.5)
                sig = m + 0.5 * dt + raw * (1.0 - 2.0 * m - dt)
                out = np.concatenate([~gone & np.isfinite(swap[0]), np.zeros(e, bool)])
                into = np.zeros(n + e, bool)
                if extra is not None:
                    into[n:] = ~extra.uncovered
                opacity0[out] = 0.5 + (sig[out] + m) / dt
                d_opacity[out] = -1.0 / dt
                opacity0[into] = 0.5 - (sig[into] - m) / dt
                d_opacity[into] = 1.0 / dt
                # the files: one scan per place, swapping at sigma
                shown0[out], d_shown[out] = 0.5 + sig[out] / FILE_SWAP, -1.0 / FILE_SWAP
                shown0[into], d_shown[into] = 0.5 - sig[into] / FILE_SWAP, 1.0 / FILE_SWAP
                alone = np.concatenate([~gone & ~np.isfinite(swap[0]), np.zeros(e, bool)])
                if out.any():  # frames and files at u = 1: the target's points alone
                    opacity0[alone], d_opacity[alone] = 1.0 / dt, -1.0 / dt
                    shown0[alone], d_shown[alone] = 1.0 / dt, -1.0 / dt
        return cls(
            xyz0=xyz0,
            d_xyz=d_xyz,
            normals0=nrm0,
            d_normals=d_nrm,
            colors0=col0,
            d_colors=d_col,
            T_target_source=T_target_source,
            n_source=len(source),
            weight=weight,
            opacity0=opacity0,
            d_opacity=d_opacity,
            shown0=shown0,
            d_shown=d_shown,
        )

    def reversed(self) -> Segment:
        """The same segment run backward: the target's points first, in the target's frame.

        ``r.frame(u)`` is ``self.frame(1 - u)`` (positions, normals, colours, opacity; the
        rows reordered: ``self``'s target rows first) and ``r.shown(u)`` is
        ``self.shown(1 - u)`` (except at ``u = 0.5`` exactly, where either scan's points
        take a place first). Exact because ``T(u)`` is the screw motion
        (:func:`facecloud.registration.interpolate_rigid`): ``T^-u = T^(1-u) T^-1``.
        The torso's relative motion becomes ``T D^-1 T^-1`` (:class:`Articulation`).

        Returns
        -------
        Segment
            ``m`` rows in ``self``'s target's frame (``T_target_source`` its inverse),
            ``n_source`` the number of ``self``'s target rows.
        """
        n, m = self.n_source, len(self.xyz0)
        order = np.r_[n:m, 0:n]
        T = np.asarray(self.T_target_source, dtype=np.float64)
        R, t = T[:3, :3], T[:3, 3]

        def back(start, inc, R=None, t=0.0):  # start and increment of the reversed rows
            if start is None or inc is None:
                return None, None
            end, inc = start + inc, -inc
            if R is not None:
                end, inc = end @ R.T + t, inc @ R.T
            return end[order], inc[order]

        xyz0, d_xyz = back(self.xyz0, self.d_xyz, R, t)
        nrm0, d_nrm = back(self.normals0, self.d_normals, R)
        col0, d_col = back(self.colors0, self.d_colors)
        opacity0, d_opacity = back(self.opacity0, self.d_opacity)
        shown0, d_shown = back(self.shown0, self.d_shown)
        radius, d_radius = back(self.radius, self.d_radius)
        if self.radius is not None and self.d_radius is None:  # constant radii
            radius = np.asarray(self.radius)[order]
        articulation = None
        if self.articulation is not None:
            D = T @ np.linalg.inv(self.articulation.D) @ np.linalg.inv(T)
            articulation = Articulation(D, np.asarray(self.articulation.torso)[order])
        return Segment(
            xyz0=xyz0,
            d_xyz=d_xyz,
            normals0=nrm0,
            d_normals=d_nrm,
            colors0=col0,
            d_colors=d_col,
            weight=np.asarray(self.weight)[order],
            T_target_source=np.linalg.inv(T),
            n_source=m - n,
            opacity0=opacity0,
            d_opacity=d_opacity,
            radius=radius,
            d_radius=d_radius,
            shown0=shown0,
            d_shown=d_shown,
            articulation=articulation,
        )

    def shown(self, u: float) -> NDArray[np.float32] | None:
        """Each point's opacity in the frame *file* at local time ``u``.

        ``shown0 + u d_shown``, clipped; then a swapping point the frames still show
        fully (opacity 1, not yet faded) that the file's ramp has taken away stays
        (opacity 1) where none of the other scan's points that the file shows (>= 0.5)
        lies within its ``radius`` (of the :data:`PARTNERS` nearest to it half-way
        through the segment, found once per segment): the file holds one scan per
        place and leaves no gap where the two scans' swaps do not meet. The scan
        whose place it is decides first (the source's for ``u < 0.5``), the other
        fills what is left.

        Parameters
        ----------
        u : float
            Local time in [0, 1].

        Returns
        -------
        (m,) float32 or None
            In [0, 1]; None when the frames do not fade (``shown0`` is None).
        """
        if self.shown0 is None:
            return None
        f = np.clip(self.shown0 + u * self.d_shown, 0.0, 1.0)
        if self.radius is not None and self.opacity0 is not None:
            o = self.opacity0 + u * self.d_opacity  # >= 1: still fully shown
            waiting = np.flatnonzero((o >= 1.0) & (f < 1.0) & (self.d_opacity != 0.0))
            if len(waiting):
                near, a2, ab, b2 = self._partners
                n = self.n_source
                parts = (waiting[waiting < n], waiting[waiting >= n])  # the source's, the target's
                radius = self._radius(u)
                for side in (0, 1) if u < 0.5 else (1, 0):
                    todo = parts[side]
                    if not len(todo):
                        continue
                    # squared distance to each partner at u: |a + u b|^2, a, b their offsets
                    d2 = a2[todo] + u * (2.0 * ab[todo] + u * b2[todo])
                    r2 = (radius[todo] ** 2)[:, None]
                    held = (f[near[todo]] >= 0.5) & (d2 <= r2)
                    f[todo[~held.any(axis=1)]] = 1.0
        return f.astype(np.float32)

    def _radius(self, u: float) -> NDArray[np.float64]:
        """(m,) the splat radii at local time ``u`` (``radius`` must be set)."""
        r = np.asarray(self.radius, dtype=np.float64)
        return r if self.d_radius is None else r + u * np.asarray(self.d_radius)

    @cached_property
    def _bases(self) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """The points and normals :meth:`Articulation.offsets` moves, (m, 3) each: the source
        rows' starts, then the joined target rows' ends (made once per segment)."""
        n = self.n_source
        return tuple(
            np.concatenate([start[:n], start[n:] + inc[n:]])
            for start, inc in ((self.xyz0, self.d_xyz), (self.normals0, self.d_normals))
        )

    @cached_property
    def _partners(self) -> tuple[NDArray[np.int32], ...]:
        """Each point's :data:`PARTNERS` nearest points of the other scan half-way through the
        segment, (m, PARTNERS) int32, and the terms of the squared distance to each at ``u``,
        ``a2 + 2 u ab + u^2 b2`` (m, PARTNERS) float32 (``a``, ``b``: the partner's offset at
        u = 0 and its change over the segment; the rigid motion does not change distances)."""
        from scipy.spatial import cKDTree

        mid = self.xyz0 + 0.5 * self.d_xyz
        n, m = self.n_source, len(mid)
        near = np.zeros((m, PARTNERS), dtype=np.int32)
        for rows, other in ((np.arange(n), np.arange(n, m)), (np.arange(n, m), np.arange(n))):
            if len(other) and len(rows):
                k = min(PARTNERS, len(other))
                _, j = cKDTree(mid[other]).query(mid[rows], k=k, workers=-1)
                j = np.asarray(j).reshape(len(rows), k)
                near[rows] = other[j[:, np.arange(PARTNERS) % k]]
        a = self.xyz0[near] - self.xyz0[:, None, :]
        b = self.d_xyz[near] - self.d_xyz[:, None, :]
        terms = (np.einsum("mkd,mkd->mk", x, y) for x, y in ((a, a), (a, b), (b, b)))
        return (near, *(t.astype(np.float32) for t in terms))

    def frame(self, u: float, stabilize: bool = False) -> PointCloud:
        """The interpolated cloud at local time ``u``: ``T(u) (xyz0 + u d_xyz)``.

        Parameters
        ----------
        u : float
            Local time in [0, 1].
        stabilize : bool
            Leave ``T(u)`` out: the frame stays in the source's head frame.

        Returns
        -------
        PointCloud
            ``m`` points (mm), moved by ``T(u)`` out of the source's head frame (at
            ``u = 1`` into the target's; kept there with ``stabilize``); unit normals,
            colours clipped to [0, 1] (or None), ``opacity`` (float32, below 1/512 set
            to 0) and ``radius`` (float32) attributes when the segment has them, and
            ``layer`` (uint8: 0 for the source's points, 1 for the joined target points)
            when it has joined points; no camera. Arrays read-only.
        """
        # the arrays are made in place and handed to the cloud read-only (no copies)
        xyz = np.multiply(self.d_xyz, u)
        xyz += self.xyz0
        nrm = np.multiply(self.d_normals, u)
        nrm += self.normals0
        if self.articulation is not None and 0.0 < u < 1.0:
            for out, base, rotate in zip((xyz, nrm), self._bases, (False, True), strict=True):
                out += self.articulation.offsets(base, self.n_source, u, rotate_only=rotate)
        nrm /= np.maximum(np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None], 1e-12)
        colors = None
        if self.colors0 is not None:
            colors = np.multiply(self.d_colors, u)
            colors += self.colors0
            np.clip(colors, 0.0, 1.0, out=colors)
        if not stabilize:  # move the arrays, then build the cloud once
            T = interpolate_rigid(self.T_target_source, u)
            xyz = xyz @ T[:3, :3].T
            xyz += T[:3, 3]
            nrm = nrm @ T[:3, :3].T
        attributes = {}
        if self.opacity0 is not None:
            opacity = np.clip(self.opacity0 + u * self.d_opacity, 0.0, 1.0)
            opacity[opacity < 1.0 / 512] = 0.0  # float dust of a ramp's end: not shown at all
            attributes["opacity"] = opacity.astype(np.float32)
        if self.radius is not None:
            attributes["radius"] = self._radius(u).astype(np.float32)
        if len(xyz) > self.n_source:  # which scan a point comes from: the renderer's layers
            layer = np.zeros(len(xyz), np.uint8)
            layer[self.n_source :] = 1
            attributes["layer"] = layer
        for a in (xyz, nrm, colors, *attributes.values()):
            if a is not None:
                a.flags.writeable = False
        return PointCloud(xyz=xyz, normals=nrm, colors=colors, attributes=attributes)
