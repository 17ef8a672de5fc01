"""What the pipeline returns and :mod:`facecloud.io` writes: a match, and an animation that
makes the frame at any time (with the frame times a morph of K keyframes needs).

Below :mod:`facecloud.pipeline` (which computes them) and above :mod:`facecloud.interpolation`
(whose :class:`~facecloud.segment.Segment` makes each frame).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud.checks import check_times
from facecloud.cloud import Camera, PointCloud
from facecloud.errors import InputError
from facecloud.segment import Segment

__all__ = ["SHOWN", "Animation", "MatchResult", "frame_times", "segments_for", "shown_points"]

SHOWN = 0.02
"""A frame file (:meth:`Animation.frame_file`) holds the points shown at least this much
(opacity): below it a point adds under 5 of 255 levels wherever it is drawn."""


@dataclass(frozen=True)
class MatchResult:
    """Where every kept source point lands on the target (:func:`facecloud.pipeline.match`).

    Attributes
    ----------
    kept : (n_source,) bool
        Source points (in the input's order) that survived preprocessing.
    target_xyz : (n_kept, 3) float64
        Where each kept source point lands, in the TARGET's frame (mm).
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
class Animation:
    """The segments between consecutive keyframes; :meth:`frame` makes the cloud at any time.

    Attributes
    ----------
    segments : tuple of Segment or None
        ``K - 1`` of them: ``segments[s]`` joins keyframes ``s`` and ``s + 1`` (None where
        it was not computed).
    T_keyframe0 : tuple of (4, 4) float64
        ``T_keyframe0[s]`` maps keyframe ``s``'s head frame into keyframe 0's (used with
        ``stabilize``).
    stabilize : bool
        Frames stay in the source's head frame, later segments brought into keyframe 0's.
    camera : Camera or None
        Keyframe 0's sensor, in the frames' frame (keyframe 0's; every frame carries it,
        so a frame is seen from where its scans were), or None.
    landmarks : tuple of str
        Where each keyframe's landmarks came from: ``"file"`` (``[match] landmarks``),
        ``"colour"`` (MediaPipe's face mesh on its colour, ``[landmarks] colour`` with the
        extra installed) or ``"shape"`` (neither: what the motion detects in the shape);
        empty when not known.
    """

    segments: tuple[Segment | None, ...]
    T_keyframe0: tuple[NDArray[np.float64], ...]
    stabilize: bool = False
    camera: Camera | None = None
    landmarks: tuple[str, ...] = ()

    @property
    def n_keyframes(self) -> int:
        """``K``: one more than the segments."""
        return len(self.segments) + 1

    def frame(self, t: float) -> PointCloud:
        """The cloud at time ``t`` in [0, K-1]: segment ``min(floor(t), K-2)`` at ``u = t - s``.

        Parameters
        ----------
        t : float
            Frame time in ``[0, K - 1]``.

        Returns
        -------
        PointCloud
            Every point of the segment, in the segment's order
            (:meth:`~facecloud.segment.Segment.frame`), with its ``opacity`` when the
            frames fade: what the renderer and the viewer show (see :meth:`frame_file` for
            what a frame file holds). In keyframe 0's frame with ``stabilize``, else segment
            ``s``'s own path (``T(u)`` from keyframe ``s``'s head frame); carries
            ``camera`` when known.

        Raises
        ------
        InputError
            ``t`` not finite or outside ``[0, K - 1]``, or its segment was not computed.
        """
        s, seg = self._segment_at(t)
        cloud = seg.frame(float(t - s), stabilize=self.stabilize)
        if self.stabilize and s > 0:
            cloud = cloud.transform(self.T_keyframe0[s])
        return cloud if self.camera is None else cloud.replace(camera=self.camera)

    def frame_file(self, t: float, frame: PointCloud | None = None) -> PointCloud:
        """The frame at ``t`` as it stands alone in a file: only the points it shows.

        Parameters
        ----------
        t : float
            Frame time in ``[0, K - 1]``.
        frame : PointCloud, optional
            :meth:`frame` at ``t`` when already made.

        Returns
        -------
        PointCloud
            The points whose file opacity (:meth:`~facecloud.segment.Segment.shown`: one
            scan per place, each keyframe time exactly that prepared keyframe's points) is
            at least :data:`SHOWN`, as :func:`shown_points` gives them. A frame that does
            not fade is returned as it is.

        Raises
        ------
        InputError
            As for :meth:`frame`, or ``frame`` has not the segment's point count.
        """
        s, seg = self._segment_at(t)
        cloud = self.frame(t) if frame is None else frame
        shown = seg.shown(float(t - s))
        if shown is None:
            return cloud
        if len(shown) != len(cloud):
            raise InputError(
                f"frame_file: the frame at t = {t} has {len(cloud)} points, its segment {len(shown)}"
            )
        return shown_points(cloud, shown)

    def _segment_at(self, t: float) -> tuple[int, Segment]:
        """The segment ``s = min(floor(t), K-2)`` of time ``t``, checked."""
        K = self.n_keyframes
        if not (np.isfinite(t) and 0.0 <= t <= K - 1):
            raise InputError(f"frame time must lie in [0, {K - 1}] for {K} keyframes, got {t}")
        s = min(int(np.floor(t)), K - 2)
        seg = self.segments[s]
        if seg is None:
            raise InputError(f"segment {s} (keyframes {s} and {s + 1}) was not computed")
        return s, seg


def shown_points(cloud: PointCloud, opacity: ArrayLike) -> PointCloud:
    """``cloud`` as it stands alone in a file: the points shown at least :data:`SHOWN`.

    Parameters
    ----------
    cloud : PointCloud
        ``n`` points, any frame.
    opacity : (n,) array_like
        Each point's opacity, compared with :data:`SHOWN` in its own dtype.

    Returns
    -------
    PointCloud
        The points whose opacity is at least :data:`SHOWN` (same order), with it as
        ``opacity`` (float32) and, when the cloud has colours, as ``alpha`` (uint8,
        0-255; the first attribute, so that a PLY holds it next to red, green, blue),
        then the cloud's other attributes (``radius``).

    Raises
    ------
    InputError
        ``opacity`` is not one value per point.
    """
    opacity = np.asarray(opacity)  # compared in its own dtype (float32 for a segment)
    if opacity.shape != (len(cloud),):
        raise InputError(f"shown_points: {len(cloud)} points, {opacity.shape} opacities")
    keep = np.flatnonzero(opacity >= SHOWN)
    kept = cloud.select(keep)
    shown = opacity[keep].astype(np.float32)
    shown.flags.writeable = False
    head = {"opacity": shown}
    if kept.colors is not None:
        alpha = np.rint(shown * 255.0).astype(np.uint8)
        alpha.flags.writeable = False
        head = {"alpha": alpha, **head}
    rest = {k: v for k, v in kept.attributes.items() if k not in ("alpha", "opacity")}
    return kept.replace(attributes={**head, **rest})


def segments_for(times: ArrayLike, n_keyframes: int) -> list[int]:
    """The segments (keyframe pairs ``s``, ``s + 1``) that frames at ``times`` need, sorted.

    Parameters
    ----------
    times : (n,) array_like of float
        Frame times in ``[0, K - 1]``.
    n_keyframes : int
        ``K``.

    Returns
    -------
    list of int
        The distinct ``s = min(floor(t), K - 2)``, ascending.

    Raises
    ------
    InputError
        Fewer than 2 keyframes, no times, or a time outside [0, K-1].
    """
    t = check_times(times, n_keyframes)
    return sorted(set(np.minimum(np.floor(t).astype(int), n_keyframes - 2).tolist()))


def frame_times(n_keyframes: int, n_frames: int) -> NDArray[np.float64]:
    """``n_frames`` times over [0, K-1] (K = ``n_keyframes``) that include every keyframe time.

    The ``n_frames - 1`` intervals are shared out over the ``K - 1`` segments as
    evenly as they go (the earlier segments get one more when they do not divide
    evenly); within a segment the times are evenly spaced.

    Parameters
    ----------
    n_keyframes : int
        ``K``.
    n_frames : int
        At least ``max(2, K)``.

    Returns
    -------
    (n_frames,) float64
        Ascending, from 0 to ``K - 1``.

    Raises
    ------
    InputError
        ``n_frames < max(2, K)``.
    """
    K = int(n_keyframes)
    if n_frames < max(2, K):
        raise InputError(f"need at least {max(2, K)} frames for {K} keyframes, got {n_frames}")
    per, extra = divmod(n_frames - 1, K - 1)
    counts = [per + (s < extra) for s in range(K - 1)]
    times = [np.linspace(s, s + 1.0, n + 1)[:-1] for s, n in enumerate(counts)]
    return np.concatenate([*times, [K - 1.0]])
