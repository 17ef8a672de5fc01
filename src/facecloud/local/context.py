"""The facts the local-motion stages share about one keyframe pair, built once per pair.

A :class:`Side` is one prepared keyframe in the pair's working frame (the source's head
frame: the global motion of eq. 1 removed): its cloud, the normals stage's k-NN graph,
its k-d tree index, its median spacing, its landmarks and where the global motion puts
its points. A :class:`Pair` is the two sides with the settings of the stages
(:func:`facecloud.local.local_motion`, :func:`facecloud.local.motion.both_ways`,
:func:`facecloud.local.blanks.target_only`, :func:`facecloud.local.blanks.backward`);
:meth:`Pair.swapped` is the same pair seen from the target (the backward motion).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from functools import cached_property
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud, median_spacing
from facecloud.config import Config, LandmarkConfig, MatchConfig, MorphConfig
from facecloud.local.search import KDTreeIndex

if TYPE_CHECKING:
    from facecloud.registration.head import HeadAndTorso

__all__ = ["Pair", "Side"]

Landmarks = dict[str, NDArray[np.float64]]


@dataclass(frozen=True, eq=False)
class Side:
    """One keyframe of a pair, in the pair's working frame.

    Attributes
    ----------
    cloud : PointCloud
        The prepared keyframe (``n`` points, with normals), in the source's head frame, mm.
    neighbours : (n, k) intp or None
        The normals stage's k-NN graph (the point itself first, ascending), or None
        (searched where needed).
    landmarks : dict or None
        ``name -> (3,) float64`` in this frame (from a file, or
        :class:`~facecloud.local.colour.ColourLandmarks`), or None.
    start : PointCloud or None
        ``cloud``'s points (same order) where the global motion puts them when it is not
        one rigid motion (:meth:`facecloud.registration.head.HeadAndTorso.starts`), or None.
    index : KDTreeIndex or None
        A k-d tree index of ``cloud.xyz``, or None (each stage builds what it needs).
    """

    cloud: PointCloud
    neighbours: NDArray[np.intp] | None = None
    landmarks: Landmarks | None = None
    start: PointCloud | None = None
    index: KDTreeIndex | None = None

    @cached_property
    def spacing(self) -> float:
        """The cloud's median spacing (:func:`facecloud.cloud.median_spacing`, from
        ``neighbours`` when given), in its unit."""
        return median_spacing(self.cloud.xyz, neighbours=self.neighbours)


@dataclass(frozen=True, eq=False)
class Pair:
    """A keyframe pair and the local-motion stages' settings.

    Attributes
    ----------
    source, target : Side
        The two keyframes, both in the source's head frame.
    match : MatchConfig
        The local motion's method and correspondence settings.
    detection : LandmarkConfig
        Landmark detection (the face partition's constraints).
    morph : MorphConfig
        Eq. 3's width ``h``, eq. 2's ``weights`` and the blanks' thresholds.
    rng : numpy.random.Generator, int or None
        Randomness of the local motion (:func:`facecloud.cloud.as_rng`).
    """

    source: Side
    target: Side
    match: MatchConfig
    detection: LandmarkConfig
    morph: MorphConfig
    rng: np.random.Generator | int | None = None

    @classmethod
    def of(
        cls,
        source: PointCloud,
        target: PointCloud,
        config: Config,
        rng: np.random.Generator | int | None = None,
        landmarks: tuple[Landmarks, Landmarks] | None = None,
        neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] | None = None,
    ) -> Pair:
        """The pair of two clouds already in one frame (no global motion to remove).

        Parameters
        ----------
        source, target : PointCloud
            With normals, in one frame and unit.
        config : Config
            Its ``match``, ``landmarks`` and ``morph`` sections.
        rng : numpy.random.Generator, int or None
            As :attr:`rng`.
        landmarks : (dict, dict), optional
            The source's and the target's, in this frame.
        neighbours : (graph, graph), optional
            The source's and the target's k-NN graphs (each ``(n, k) intp`` or None).

        Returns
        -------
        Pair
            No starts, no indexes.
        """
        lm = landmarks or (None, None)
        nb = neighbours or (None, None)
        return cls(
            Side(source, nb[0], lm[0]),
            Side(target, nb[1], lm[1]),
            config.match,
            config.landmarks,
            config.morph,
            rng,
        )

    @classmethod
    def in_head_frame(
        cls,
        source: PointCloud,
        target: PointCloud,
        T_target_source: NDArray[np.float64],
        config: Config,
        rng: np.random.Generator | int | None = None,
        landmarks: tuple[Landmarks, Landmarks] | None = None,
        neighbours: tuple[NDArray[np.intp] | None, NDArray[np.intp] | None] | None = None,
        motion: HeadAndTorso | None = None,
    ) -> Pair:
        """A prepared keyframe pair moved into the source's head frame.

        The target is moved by ``T_target_source``'s inverse, so are its landmarks
        (:func:`facecloud.local.pairing.landmarks_in`); colours are dropped from both
        unless both have them.

        Parameters
        ----------
        source, target : PointCloud
            The prepared pair (normals present), each in its own frame, mm.
        T_target_source : (4, 4) float64
            The head's rigid motion, source's frame -> target's.
        config, rng
            As for :meth:`of`.
        landmarks : (dict, dict), optional
            The source's and the target's, each in its own cloud's frame.
        neighbours : (graph, graph), optional
            As for :meth:`of`.
        motion : HeadAndTorso, optional
            The global motion ``T_target_source`` came from; its
            :meth:`~facecloud.registration.head.HeadAndTorso.starts` become the sides'
            ``start``.

        Returns
        -------
        Pair
            In the source's head frame, without indexes.
        """
        from facecloud.local.pairing import landmarks_in  # (imports the registration)

        T_source_target = np.linalg.inv(T_target_source)
        tgt = target.transform(T_source_target)
        if (source.colors is None) != (tgt.colors is None):
            source, tgt = source.replace(colors=None), tgt.replace(colors=None)
        pair = cls.of(
            source, tgt, config, rng, landmarks_in(landmarks, T_source_target), neighbours
        )
        if motion is None:
            return pair
        s0, s1 = motion.starts(source, tgt)
        return replace(
            pair, source=replace(pair.source, start=s0), target=replace(pair.target, start=s1)
        )

    @property
    def landmarks(self) -> tuple[Landmarks, Landmarks] | None:
        """(source's, target's) landmarks, or None when neither side has any."""
        if self.source.landmarks is None and self.target.landmarks is None:
            return None
        return self.source.landmarks, self.target.landmarks

    @property
    def neighbours(self) -> tuple[NDArray[np.intp] | None, NDArray[np.intp] | None]:
        """(source's, target's) k-NN graphs."""
        return self.source.neighbours, self.target.neighbours

    def indexed(self, indexes: tuple[KDTreeIndex, KDTreeIndex]) -> Pair:
        """This pair with the sides' k-d tree indexes (source's, target's)."""
        return replace(
            self,
            source=replace(self.source, index=indexes[0]),
            target=replace(self.target, index=indexes[1]),
        )

    def swapped(self, rng: np.random.Generator | int | None = None) -> Pair:
        """The pair seen from the target (source and target exchanged), drawing from ``rng``."""
        return replace(self, source=self.target, target=self.source, rng=rng)
