"""An expression rig: new expressions as linear mixes of captured ones (beyond the paper).

Every expression scan ``Q_k`` is matched once to one neutral scan ``P``: the morph's
segment of the pair (:func:`facecloud.pair.segment`, stages 2-6 of
:mod:`facecloud.pipeline`), in the neutral's head frame (each capture's rigid head
motion taken out), with nothing waiting in place (``[morph] hidden_spacings``
infinite: a point a morph holds still while the other scan's surface hides it,
:func:`facecloud.local.blanks.waiting`, moves with the motion found; a mix has no
time to wait in). The rig keeps, in that frame, the neutral's points and each
expression's segment rows (with the cross-fade, ``[morph] crossfade``, every point of
``Q_k``, starting where it lies on the neutral's surface; without, only the surface
the neutral does not show), and per expression every row's increments ``D_k`` (the
eq. 2 increments at t = 1). A blend of weights ``w`` is then::

    X(w) = X0 + sum_k w_k D_k       (positions; normals and colours the same way,
                                     normals renormalised, colours clipped to [0, 1])

Expression k's rows move with its own increments for ``w_k`` and, for every other
expression, with that expression's motion of the neutral surface around their start.
Opacity: each row has, per expression, the segment's frame-file ramp
(:attr:`facecloud.segment.Segment.shown0`, ``d_shown``) read at ``u = w_k`` (rows of
another expression: always 1), and shows the smallest over the expressions. So a
one-hot weight ``w_k = u`` in [0, 1] gives exactly the stabilised morph frame file of
the pair (neutral, ``Q_k``) at ``u`` made with that setting
(:meth:`facecloud.segment.Segment.frame` and :meth:`~facecloud.segment.Segment.shown`,
without the latter's hold of a swapping point that no shown point of the other scan
replaces), but for the neutral's rows that land where the capture's sensor could not
see them (facing away from it, or behind its surface: the far side of a turned head,
skin behind a hand; :func:`_unseen`): those stay shown in their own colour. At
``w_k = 1`` the capture's own points, colours and all, and those rows. Splat radii
grow as the segment's do (:func:`facecloud.pair.stretched_radii`): each row's own scan's
radius plus, per expression, its segment's growth at ``u = w_k`` where positive. The torso's own rigid path
(:class:`facecloud.segment.Articulation`) is left out: it moves on the straight line of
the increments.

Weights may lie outside [0, 1] (exaggerate, invert) up to ``|w| <= MAX_WEIGHT``;
mixes that sum past 1 are allowed.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from facecloud._atomic import atomic_open
from facecloud.cloud import Camera, PointCloud, as_rng, median_spacing, splat_radii
from facecloud.config import Config
from facecloud.errors import InputError

if TYPE_CHECKING:
    from facecloud.segment import Segment

__all__ = ["FORMAT", "MAX_WEIGHT", "Rig", "is_rig_file", "parse_weights", "read_track"]

MAX_WEIGHT = 2.0
"""The largest ``|w_k|`` a blend accepts: beyond it the displacement is extrapolated
too far from anything captured to mean anything (an error, exit code 2 on the command line)."""

FORMAT = "facecloud-rig/2"
"""The ``format`` entry of a saved rig (``.rig.npz``). :meth:`Rig.load` also reads
``facecloud-rig/1`` (opacity from ``owner``, ``vanish`` and ``fade_time``)."""

Progress = Callable[[int, int], object]


@dataclass(frozen=True, eq=False)
class Rig:
    """A neutral scan and K expressions matched to it, in the neutral's head frame (its unit).

    Points: ``m = n_neutral + sum_k e_k`` rows, the neutral's preprocessed points
    first, then each expression's target-only points in the expressions' order.

    Attributes
    ----------
    names : tuple of str
        The K expressions' names.
    xyz0, normals0 : (m, 3) float64
        The points at w = 0 (target-only points where they start in the morph, on or
        behind the neutral's surface) and their normals, neutral's head frame.
    d_xyz, d_normals : (K, m, 3) float64
        Each expression's increments.
    colors0 : (m, 3) float64 in [0, 1] or None
        The colours at w = 0; None when any scan has no colour.
    d_colors : (K, m, 3) float64 or None
        Each expression's colour increments.
    owner : (m,) int64
        -1 for the neutral's points, k for expression k's rows.
    shown0, d_shown : (K, m) float64
        Each row's opacity ramp per expression: ``clip(shown0[k] + w_k d_shown[k], 0, 1)``
        (a point shown whatever ``w_k``: 1 and 0); the blend shows the smallest over k.
    radius : (m,) float64
        Each point's splat radius in its own scan (the rig's unit).
    grow0, d_grow : (K, m) float64
        Each row's splat growth per expression, ``grow0[k] + w_k d_grow[k]`` (its segment's
        radius at ``u = w_k`` less ``radius``); a blend's radius is ``radius`` plus the sum
        of the positive ones.
    T_expression_neutral : (K, 4, 4) float64
        Each capture's rigid head motion (neutral's frame -> expression scan's frame),
        taken out of ``d_xyz``.
    n_neutral : int
        How many of the first rows are the neutral's points.
    camera : Camera or None
        The neutral scan's sensor (a range image's), in the rig's frame, or None: every
        blend carries it, so ``render`` and ``view`` look from it as for a morph frame.
    """

    names: tuple[str, ...]
    xyz0: NDArray[np.float64]
    d_xyz: NDArray[np.float64]
    normals0: NDArray[np.float64]
    d_normals: NDArray[np.float64]
    colors0: NDArray[np.float64] | None
    d_colors: NDArray[np.float64] | None
    owner: NDArray[np.int64]
    shown0: NDArray[np.float64]
    d_shown: NDArray[np.float64]
    radius: NDArray[np.float64]
    grow0: NDArray[np.float64]
    d_grow: NDArray[np.float64]
    T_expression_neutral: NDArray[np.float64]
    n_neutral: int
    camera: Camera | None = None

    @property
    def n_expressions(self) -> int:
        """``K``, the number of expressions."""
        return len(self.names)

    def __len__(self) -> int:
        """``m``, the number of points of every blend."""
        return len(self.xyz0)

    # -- building ---------------------------------------------------------------------

    @classmethod
    def build(
        cls,
        neutral: PointCloud,
        expressions: Sequence[PointCloud],
        config: Config | None = None,
        *,
        names: Sequence[str] | None = None,
        rng: np.random.Generator | int | None = None,
        force: bool = False,
        progress: Progress | None = None,
    ) -> Rig:
        """Match every expression scan to the neutral once and keep the increments.

        Parameters
        ----------
        neutral : PointCloud
            The neutral scan as read (any cloud :func:`facecloud.read` gives), mm.
        expressions : sequence of PointCloud
            At least one expression scan of the same face, the same unit.
        config : Config, optional
            The pipeline's settings, as :func:`facecloud.pair.segment` uses them, but
            for ``[morph] hidden_spacings`` (infinite: nothing waits) and ``stabilize``
            (a rig is in the neutral's head frame). Default ``Config()``.
        names : sequence of str, optional
            One per expression (default ``expr0``, ...): non-empty, distinct, without
            ``,`` ``=`` or spaces, not ``time``.
        rng : numpy.random.Generator or int, optional
            As for :func:`facecloud.pipeline.animate` (the same seed gives the same rig).
        force : bool
            As for :func:`facecloud.global_motion.global_motion`.
        progress : callable, optional
            ``progress(done, total)`` after each expression.

        Returns
        -------
        Rig
            In the prepared neutral's head frame and point order, its camera carried.

        Raises
        ------
        InputError
            No expressions, bad names (:func:`check_names`), or a bad scan or pair (as for
            :func:`facecloud.pipeline.match`), naming the expression.
        AlignmentError
            An unreliable head motion of one capture, naming it, unless ``force``.
        """
        from facecloud.checks import check_pair, check_units
        from facecloud.local.pairing import load_file_landmarks, pair_landmarks
        from facecloud.pipeline import prepare_keyframes

        config = config or Config()
        expressions = list(expressions)
        if not expressions:
            raise InputError("a rig needs at least one expression besides the neutral")
        names = tuple(f"expr{k}" for k in range(len(expressions))) if names is None else names
        names = check_names(names, len(expressions))
        for name, expr in zip(names, expressions, strict=True):
            check_pair(neutral, expr, f"neutral and {name}")
        gen = as_rng(rng)
        config = replace(config, morph=replace(config.morph, hidden_spacings=math.inf))
        lms = load_file_landmarks(config, len(expressions) + 1)
        prepared = prepare_keyframes([neutral, *expressions], config, gen)
        base = prepared[0]
        for name, p in zip(names, prepared[1:], strict=True):
            check_units(base.cloud, p.cloud, f"neutral and {name}", (base.neighbours, p.neighbours))
        parts = []
        for k, (name, p) in enumerate(zip(names, prepared[1:], strict=True)):
            pair = pair_landmarks(
                None if lms is None else [lms[0], lms[k + 1]], (base.landmarks, p.landmarks)
            )
            parts.append(_expression(base, p, config, gen, pair, force, f"neutral and {name}"))
            if progress:
                progress(k + 1, len(expressions))
        return _assemble(base, parts, names)

    # -- blending ---------------------------------------------------------------------

    def weights(self, weights: ArrayLike | Mapping[str, float]) -> NDArray[np.float64]:
        """Checked weights, in the expressions' order.

        Parameters
        ----------
        weights : (K,) array_like or mapping of str to float
            A sequence in the expressions' order, or name -> weight (names not given
            are 0).

        Returns
        -------
        (K,) float64
            Each finite with ``|w| <= MAX_WEIGHT``.

        Raises
        ------
        InputError
            A wrong count, an unknown name, a non-finite weight or ``|w| > MAX_WEIGHT``,
            naming it.
        """
        if isinstance(weights, Mapping):
            unknown = [n for n in weights if n not in self.names]
            if unknown:
                raise InputError(
                    f"unknown expression {unknown[0]!r}; the rig has {', '.join(self.names)}"
                )
            w = np.array([float(weights.get(n, 0.0)) for n in self.names])
        else:
            w = np.atleast_1d(np.asarray(weights, dtype=np.float64))
            if w.shape != (self.n_expressions,):
                raise InputError(
                    f"expected {self.n_expressions} weights ({', '.join(self.names)}), got {w.size}"
                )
        for name, v in zip(self.names, w, strict=True):
            if not np.isfinite(v) or abs(v) > MAX_WEIGHT:
                raise InputError(
                    f"weight of {name!r} is {v:g}; weights must be finite with "
                    f"|w| <= {MAX_WEIGHT:g}"
                )
        return w

    def blend(self, weights: ArrayLike | Mapping[str, float]) -> PointCloud:
        """The cloud of ``X(w) = X0 + sum_k w_k D_k`` (see the module docstring), (m,) points.

        Parameters
        ----------
        weights : (K,) array_like or mapping of str to float
            As for :meth:`weights`.

        Returns
        -------
        PointCloud
            ``m`` points in the neutral's head frame with unit normals, colours clipped to
            [0, 1] (when the scans have them), the rig's camera, and the attributes
            ``opacity`` (m,) float32 in [0, 1] (0: not shown by ``render`` and ``view``)
            and ``radius`` (m,) float32, each point's splat size (:meth:`radii`), as a
            morph frame has (:func:`facecloud.results.shown_points` keeps what a blend file
            holds).

        Raises
        ------
        InputError
            As for :meth:`weights`.
        """
        w = self.weights(weights)
        xyz = self.xyz0.copy()
        nrm = self.normals0.copy()
        col = None if self.colors0 is None else self.colors0.copy()
        for k in np.flatnonzero(w != 0.0):  # a few (m, 3) multiply-adds, not a contraction
            xyz += w[k] * self.d_xyz[k]
            nrm += w[k] * self.d_normals[k]
            if col is not None:
                col += w[k] * self.d_colors[k]
        nrm /= np.maximum(np.sqrt(np.einsum("ij,ij->i", nrm, nrm))[:, None], 1e-12)
        if col is not None:
            np.clip(col, 0.0, 1.0, out=col)
        attributes = {
            "opacity": self.opacity(w).astype(np.float32),
            "radius": self.radii(w).astype(np.float32),
        }
        return PointCloud(
            xyz=xyz, normals=nrm, colors=col, attributes=attributes, camera=self.camera
        )

    def radii(self, weights: ArrayLike) -> NDArray[np.float64]:
        """Each point's splat radius at the weights: ``radius`` plus each expression's
        growth ``grow0[k] + w_k d_grow[k]`` where positive (see the class docstring).

        Parameters
        ----------
        weights : (K,) array_like of float
            Already checked (:meth:`weights`); not checked here.

        Returns
        -------
        (m,) float64
            At least ``radius``.
        """
        w = np.asarray(weights, dtype=np.float64)
        out = self.radius.copy()
        for k in range(len(w)):
            out += np.maximum(self.grow0[k] + w[k] * self.d_grow[k], 0.0)
        return out

    def opacity(self, weights: ArrayLike) -> NDArray[np.float64]:
        """Each point's opacity at the weights (see the module docstring).

        Parameters
        ----------
        weights : (K,) array_like of float
            Already checked (:meth:`weights`); not checked here.

        Returns
        -------
        (m,) float64
            In [0, 1]; values below 1/512 set to 0.
        """
        w = np.asarray(weights, dtype=np.float64)
        out = np.ones(len(self))
        for k in range(len(w)):
            np.minimum(out, self.shown0[k] + w[k] * self.d_shown[k], out=out)
        np.clip(out, 0.0, 1.0, out=out)
        out[out < 1.0 / 512] = 0.0  # float dust of a ramp's end, as a morph frame's
        return out

    # -- files ------------------------------------------------------------------------

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the rig to one uncompressed ``.npz`` (exact: float64), atomically.

        Parameters
        ----------
        path : path
            The file written (temp file, then renamed; the name is used as given).

        Returns
        -------
        Path
            ``path``.
        """
        arrays = {
            "format": np.array(FORMAT),
            "names": np.array(self.names, dtype=str),
            "xyz0": self.xyz0,
            "d_xyz": self.d_xyz,
            "normals0": self.normals0,
            "d_normals": self.d_normals,
            "owner": self.owner,
            "shown0": self.shown0,
            "d_shown": self.d_shown,
            "radius": self.radius,
            "grow0": self.grow0,
            "d_grow": self.d_grow,
            "T_expression_neutral": self.T_expression_neutral,
            "n_neutral": np.array(self.n_neutral),
        }
        if self.colors0 is not None:
            arrays["colors0"], arrays["d_colors"] = self.colors0, self.d_colors
        if self.camera is not None:
            from facecloud.io.outputs import camera_record

            arrays["camera"] = np.array(json.dumps(camera_record(self.camera)))
        path = Path(path)
        with atomic_open(path, "wb") as f:
            np.savez(f, **arrays)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Rig:
        """Read a rig :meth:`save` wrote.

        Parameters
        ----------
        path : path
            A ``.rig.npz`` file.

        Returns
        -------
        Rig
            Its arrays as float64 (``owner`` int64), checked consistent.

        Raises
        ------
        InputError
            Naming the file: missing, not an ``.npz`` with the rig's ``format``, missing
            arrays, a bad camera record, shapes that disagree, non-finite values, bad
            names (or, in a ``facecloud-rig/1`` file, a bad ``fade_time``).
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z.files or str(z["format"]) not in (FORMAT, _FORMAT_1):
                    raise InputError(f"not a facecloud rig (expected format {FORMAT!r})", path)
                a = {k: z[k] for k in z.files}
            if str(a["format"]) == _FORMAT_1:
                a.update(_ramps_of_format_1(a, path))
        except InputError:
            raise
        except FileNotFoundError:
            raise InputError("no such file", path) from None
        except (OSError, ValueError, KeyError) as exc:
            raise InputError(f"not a facecloud rig ({exc})", path) from None
        try:
            camera = None
            if "camera" in a:
                from facecloud.io.outputs import camera_from_record

                camera = camera_from_record(json.loads(str(a["camera"])))
            rig = cls(
                names=tuple(str(n) for n in a["names"]),
                xyz0=a["xyz0"].astype(np.float64),
                d_xyz=a["d_xyz"].astype(np.float64),
                normals0=a["normals0"].astype(np.float64),
                d_normals=a["d_normals"].astype(np.float64),
                colors0=a["colors0"].astype(np.float64) if "colors0" in a else None,
                d_colors=a["d_colors"].astype(np.float64) if "d_colors" in a else None,
                owner=a["owner"].astype(np.int64),
                shown0=a["shown0"].astype(np.float64),
                d_shown=a["d_shown"].astype(np.float64),
                radius=a["radius"].astype(np.float64),
                grow0=a["grow0"].astype(np.float64),
                d_grow=a["d_grow"].astype(np.float64),
                T_expression_neutral=a["T_expression_neutral"].astype(np.float64),
                n_neutral=int(a["n_neutral"]),
                camera=camera,
            )
        except KeyError as exc:
            raise InputError(f"a facecloud rig without {exc.args[0]!r}", path) from None
        except (InputError, ValueError, TypeError) as exc:
            raise InputError(f"not a facecloud rig: its camera ({exc})", path) from None
        problem = rig._problem()
        if problem:
            raise InputError(f"not a valid facecloud rig: {problem}", path)
        return rig

    def _problem(self) -> str | None:
        """What is inconsistent in the arrays, or None."""
        m, K = len(self.xyz0), len(self.names)
        shapes = {
            "xyz0": (self.xyz0, (m, 3)),
            "normals0": (self.normals0, (m, 3)),
            "d_xyz": (self.d_xyz, (K, m, 3)),
            "d_normals": (self.d_normals, (K, m, 3)),
            "owner": (self.owner, (m,)),
            "shown0": (self.shown0, (K, m)),
            "d_shown": (self.d_shown, (K, m)),
            "radius": (self.radius, (m,)),
            "grow0": (self.grow0, (K, m)),
            "d_grow": (self.d_grow, (K, m)),
            "T_expression_neutral": (self.T_expression_neutral, (K, 4, 4)),
        }
        if self.colors0 is not None or self.d_colors is not None:
            if self.colors0 is None or self.d_colors is None:
                return "colors0 and d_colors must come together"
            shapes["colors0"] = (self.colors0, (m, 3))
            shapes["d_colors"] = (self.d_colors, (K, m, 3))
        for name, (arr, shape) in shapes.items():
            if arr.shape != shape:
                return f"{name} has shape {arr.shape}, expected {shape}"
            if arr.dtype.kind == "f" and not np.isfinite(arr).all():
                return f"{name} has nan/inf values"
        if K == 0 or not 0 < self.n_neutral <= m:
            return f"{K} expressions and {self.n_neutral} neutral points of {m}"
        if self.owner.min(initial=-1) < -1 or self.owner.max(initial=-1) >= K:
            return "owner out of range"
        try:
            check_names(self.names, K)
        except InputError as exc:
            return exc.reason
        return None


_FORMAT_1 = "facecloud-rig/1"


def _ramps_of_format_1(a: dict, path: Path) -> dict[str, NDArray[np.float64]]:
    """A ``facecloud-rig/1`` file's opacity as ramps: expression k's own points
    ``clip(w_k / f)``, the neutral points that vanish with it ``clip((1 - w_k) / f)``; no
    splat growth."""
    try:
        owner, vanish, f = a["owner"], a["vanish"].astype(bool), float(a["fade_time"])
    except KeyError as exc:
        raise InputError(f"a facecloud rig without {exc.args[0]!r}", path) from None
    if not 0.0 < f <= 1.0:
        raise InputError(f"not a valid facecloud rig: fade_time {f} not in (0, 1]", path)
    K = len(vanish)
    mine = owner[None, :] == np.arange(K)[:, None]
    shown0 = np.where(mine, 0.0, np.where(vanish, 1.0 / f, 1.0))
    d_shown = np.where(mine, 1.0 / f, np.where(vanish, -1.0 / f, 0.0))
    zero = np.zeros(vanish.shape)  # its splats kept their own scan's radius
    return {"shown0": shown0, "d_shown": d_shown, "grow0": zero, "d_grow": zero}


def _expression(base, expr, config: Config, gen, landmarks, force: bool, what: str) -> _Part:
    """One expression against the neutral (prepared keyframes): the morph's segment of
    the pair (:func:`facecloud.pair.segment`, the same calls, so the same generator gives
    the same result), its rows' splat radii in their own scans and its head motion."""
    from scipy.spatial import cKDTree

    from facecloud.pair import segment

    seg = segment(base, expr, config, None, gen, landmarks, force=force, what=what)
    T = np.asarray(seg.T_target_source, dtype=np.float64)
    n = seg.n_source  # the neutral's rows; the rest are the expression's points at u = 1
    own = splat_radii(expr.cloud, neighbours=expr.neighbours)
    ends = (seg.xyz0[n:] + seg.d_xyz[n:]) @ T[:3, :3].T + T[:3, 3]  # in the capture's frame
    tree = cKDTree(expr.cloud.xyz)
    _, idx = tree.query(ends, workers=-1)
    unseen = _unseen(seg, expr, tree, config.morph.fade_spacings)
    return _Part(T, seg, own[np.asarray(idx, dtype=np.intp)], seg.colors0 is not None, unseen)


UNSEEN_FACING_DEG = 75.0
"""a landing whose normal turns farther than this from the ray to the capture's sensor
faces away from it (:func:`facecloud.registration.result.seen_by`'s angle)"""


def _unseen(seg: Segment, expr, tree, fade_spacings: float) -> NDArray[np.bool_]:
    """The neutral's rows of ``seg`` that fade out by ``u = 1`` where the capture's sensor
    could not have seen them, (n,) bool.

    A row counts when its landing at ``u = 1`` (in the capture's frame) lies farther than
    ``fade_spacings`` capture spacings from every capture point and, seen from the
    capture's camera, either faces away (normal more than :data:`UNSEEN_FACING_DEG` from
    the ray to the sensor) or lies behind the capture's surface: it projects onto a pixel
    the capture measured (within 0.75 pixel of a capture point's projection) whose point is
    nearer the sensor by more than ``fade_spacings`` spacings (the far side of a turned
    head, skin behind a hand). A landing facing the sensor that it looked through (a mouth
    that opened) or past (beyond its silhouette) does not count. Without a camera the sensor
    is taken in front of the capture (:func:`_viewpoint`), and behind its surface means the
    capture's surface between the landing and it
    (:func:`facecloud.local.landing.surface_behind`).
    """
    n = seg.n_source
    a, b = _ramps(seg)
    gone = a[:n] + b[:n] <= 0.0
    T = np.asarray(seg.T_target_source, dtype=np.float64)
    end = (seg.xyz0[:n] + seg.d_xyz[:n]) @ T[:3, :3].T + T[:3, 3]
    nrm = (seg.normals0[:n] + seg.d_normals[:n]) @ T[:3, :3].T
    nrm /= np.maximum(np.linalg.norm(nrm, axis=1, keepdims=True), 1e-300)
    spacing = median_spacing(expr.cloud.xyz, neighbours=expr.neighbours)
    i = np.flatnonzero(gone & (tree.query(end, workers=-1)[0] > fade_spacings * spacing))
    out = np.zeros(n, dtype=bool)
    if not len(i):
        return out
    camera = expr.cloud.camera
    eye = _viewpoint(expr.cloud) if camera is None else camera.position
    ray = eye - end[i]
    ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-300)
    away = np.einsum("ij,ij->i", nrm[i], ray) < np.cos(np.radians(UNSEEN_FACING_DEG))
    if camera is None:
        from facecloud.local.landing import surface_behind

        out[i] = away | surface_behind(end[i], nrm[i], tree, spacing, eye, toward=True)
        return out
    from scipy.spatial import cKDTree

    Tc = np.linalg.inv(camera.T_cloud_camera)

    def pixels(p):  # (m, 2) image coordinates, (m,) depth
        c = p @ Tc[:3, :3].T + Tc[:3, 3]
        z = np.maximum(c[:, 2], 1e-9)
        return np.column_stack([camera.fx * c[:, 0] / z, camera.fy * c[:, 1] / z]), c[:, 2]

    (uv, z), (uv_i, z_i) = pixels(expr.cloud.xyz), pixels(end[i])
    d, j = cKDTree(uv).query(uv_i, distance_upper_bound=0.75, workers=-1)
    hit = np.isfinite(d)
    behind = np.zeros(len(i), dtype=bool)
    behind[hit] = z_i[hit] > z[j[hit]] + fade_spacings * spacing
    out[i] = away | behind
    return out


def _viewpoint(cloud: PointCloud) -> NDArray[np.float64]:
    """Where a scan without a camera was most likely seen from, (3,): in front of it along
    the mean of its normals (which face the sensor) at 5 bounding-sphere radii, as
    :func:`facecloud.render.fit_camera` places its view."""
    from facecloud.render.camera import fit_camera

    return fit_camera(cloud, width=64, height=64).position


class _Part(NamedTuple):
    """One expression matched to the neutral (see :func:`_expression`)."""

    T: NDArray[np.float64]  # (4, 4) the capture's head motion, neutral -> expression scan
    segment: Segment  # the morph's segment neutral -> expression, in the neutral's head frame
    radii: NDArray[np.float64]  # (e,) the expression's rows' splat radii in their own scan
    colours: bool  # both scans have colour
    unseen: NDArray[np.bool_]  # (n,) the neutral's rows kept where the capture could not see


def _ramps(seg: Segment) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A segment's frame-file opacity ramps (``shown0``, ``d_shown``; all ones without fades)."""
    if seg.shown0 is None:
        m = len(seg.xyz0)
        return np.ones(m), np.zeros(m)
    return np.asarray(seg.shown0, dtype=np.float64), np.asarray(seg.d_shown, dtype=np.float64)


def _assemble(base, parts: list[_Part], names) -> Rig:
    """The rig's arrays from each expression's segment (see :func:`_expression`).

    The neutral's rows take each expression's increments and file ramps of its segment's
    neutral rows (but the rows :func:`_unseen` finds: always shown, their colour kept);
    expression k's rows take its segment's other rows (increments, ramps) for k, and for
    every other expression the inverse-distance mean of the increments of the 8 nearest
    neutral points around their start (positions and normals; their colour stays their
    own; always shown as far as that expression goes)."""
    from scipy.spatial import cKDTree

    neutral = base.cloud
    n, K = len(neutral), len(parts)
    colours = neutral.colors is not None and all(p.colours for p in parts)
    sizes = [len(p.segment.xyz0) - n for p in parts]
    m = n + sum(sizes)
    xyz0 = np.empty((m, 3))
    nrm0 = np.empty((m, 3))
    col0 = np.empty((m, 3)) if colours else None
    d_xyz = np.zeros((K, m, 3))
    d_nrm = np.zeros((K, m, 3))
    d_col = np.zeros((K, m, 3)) if colours else None
    owner = np.full(m, -1, dtype=np.int64)
    shown0, d_shown = np.ones((K, m)), np.zeros((K, m))
    grow0, d_grow = np.zeros((K, m)), np.zeros((K, m))
    radius = np.empty(m)
    xyz0[:n], nrm0[:n] = neutral.xyz, neutral.normals
    if colours:
        col0[:n] = neutral.colors
    radius[:n] = splat_radii(neutral, neighbours=base.neighbours)
    tree = cKDTree(neutral.xyz)
    spacing = median_spacing(neutral.xyz, neighbours=base.neighbours)
    at = n
    for k, p in enumerate(parts):
        seg, a, b = p.segment, *_ramps(p.segment)
        d_xyz[k, :n], d_nrm[k, :n] = seg.d_xyz[:n], seg.d_normals[:n]
        if colours:  # what the capture could not see keeps the neutral's colour
            d_col[k, :n] = np.where(p.unseen[:, None], 0.0, seg.d_colors[:n])
        shown0[k, :n], d_shown[k, :n] = a[:n], b[:n]
        shown0[k, :n][p.unseen], d_shown[k, :n][p.unseen] = 1.0, 0.0
        rows = slice(at, at + sizes[k])
        at += sizes[k]
        xyz0[rows], nrm0[rows] = seg.xyz0[n:], seg.normals0[n:]
        d_xyz[k, rows], d_nrm[k, rows] = seg.d_xyz[n:], seg.d_normals[n:]
        if colours:
            col0[rows], d_col[k, rows] = seg.colors0[n:], seg.d_colors[n:]
        shown0[k, rows], d_shown[k, rows] = a[n:], b[n:]
        owner[rows] = k
        radius[rows] = p.radii
        if seg.radius is not None:  # the cross-fade's radii: r0 + u d_radius
            r0 = np.asarray(seg.radius, dtype=np.float64)
            dr = np.zeros_like(r0) if seg.d_radius is None else np.asarray(seg.d_radius)
            grow0[k, :n], d_grow[k, :n] = r0[:n] - radius[:n], dr[:n]
            grow0[k, rows], d_grow[k, rows] = r0[n:] - radius[rows], dr[n:]
    for k in range(K):  # each expression's rows under the others' motion of the neutral
        rows = np.flatnonzero(owner == k)
        if not len(rows):
            continue
        dist, nb = tree.query(xyz0[rows], k=min(8, n), workers=-1)
        dist, nb = dist.reshape(len(rows), -1), nb.reshape(len(rows), -1)
        w_nb = 1.0 / np.maximum(dist, 1e-3 * spacing)
        w_nb /= w_nb.sum(axis=1, keepdims=True)
        for j in range(K):
            if j != k:
                d_xyz[j, rows] = np.einsum("nk,nkd->nd", w_nb, d_xyz[j, :n][nb])
                d_nrm[j, rows] = np.einsum("nk,nkd->nd", w_nb, d_nrm[j, :n][nb])
    T = np.stack([np.asarray(p.T, dtype=np.float64) for p in parts])
    return Rig(
        names=tuple(names),
        xyz0=xyz0,
        d_xyz=d_xyz,
        normals0=nrm0,
        d_normals=d_nrm,
        colors0=col0,
        d_colors=d_col,
        owner=owner,
        shown0=shown0,
        d_shown=d_shown,
        radius=radius,
        grow0=grow0,
        d_grow=d_grow,
        T_expression_neutral=T,
        n_neutral=n,
        camera=base.cloud.camera,
    )


def check_names(names: Sequence[str], count: int) -> tuple[str, ...]:
    """``names`` as a tuple, checked.

    Parameters
    ----------
    names : sequence of str
        The expressions' names (each turned into ``str``).
    count : int
        How many there must be.

    Returns
    -------
    tuple of str
        ``names``, unchanged.

    Raises
    ------
    InputError
        Not ``count`` of them, or a name that is empty, ``time`` (a track's time column),
        has ``,`` ``=`` or white space, or is given twice.
    """
    names = tuple(str(n) for n in names)
    if len(names) != count:
        raise InputError(f"expected {count} expression names, got {len(names)}: {', '.join(names)}")
    for name in names:
        if not name or name == "time" or any(c in name for c in ",= \t\n"):
            raise InputError(
                f"expression name {name!r} must be non-empty, not 'time', without ',', '=' or spaces"
            )
    if len(set(names)) != len(names):
        dup = next(n for n in names if names.count(n) > 1)
        raise InputError(f"expression name {dup!r} is given twice")
    return names


def parse_weights(text: str, names: Sequence[str]) -> dict[str, float] | list[float]:
    """Parse ``--weights``: ``0.6,0.4,0`` (the expressions' order) or ``smile=0.6,jaw_open=0.4``
    (by name, the others 0). The values are checked by :meth:`Rig.weights`, not here.

    Parameters
    ----------
    text : str
        The option's value; empty items are skipped.
    names : sequence of str
        The rig's expression names (only used in the error message).

    Returns
    -------
    dict of str to float, or list of float
        By name when every item is ``name=value``, else in order.

    Raises
    ------
    InputError
        Empty, names given for some items only, a name given twice, or a value that is
        not a number.
    """
    items = [s.strip() for s in text.split(",") if s.strip()]
    if not items:
        raise InputError("--weights is empty; expected e.g. 0.6,0.4 or smile=0.6")
    named = ["=" in s for s in items]
    if any(named) and not all(named):
        raise InputError(f"--weights {text!r}: give all weights by name or none")
    try:
        if all(named):
            out: dict[str, float] = {}
            for s in items:
                key, value = (p.strip() for p in s.split("=", 1))
                if key in out:
                    raise InputError(f"--weights: {key!r} is given twice")
                out[key] = float(value)
            return out
        return [float(s) for s in items]
    except ValueError:
        raise InputError(
            f"--weights {text!r}: expected numbers, e.g. 0.6,0.4 or "
            f"{names[0] if names else 'smile'}=0.6"
        ) from None


def read_track(
    path: str | os.PathLike[str], rig: Rig
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A weight track: a CSV with a header, a ``time`` column and one column per expression
    name (any order; expressions without a column stay 0).

    Blank lines are skipped.

    Parameters
    ----------
    path : path
        A UTF-8 CSV file.
    rig : Rig
        Its expression names and weight checks apply.

    Returns
    -------
    times : (f,) float64
        In the file's row order, finite and not decreasing.
    weights : (f, K) float64
        In the rig's expressions' order.

    Raises
    ------
    InputError
        Naming the file: missing or not text, empty, no ``time`` column, an unknown column
        (naming it and the rig's expressions), a column given twice, no rows, a row with
        another cell count, a cell that is not a number, a weight :meth:`Rig.weights`
        refuses (naming its line), or times that are not finite or decrease.
    """
    path = Path(path)
    try:
        with open(path, newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except FileNotFoundError:
        raise InputError("no such file", path) from None
    except UnicodeDecodeError:
        raise InputError("not a text CSV file", path) from None
    rows = [r for r in rows if any(c.strip() for c in r)]
    if not rows:
        raise InputError("empty track; expected a header: time,<expression>,...", path)
    header = [c.strip() for c in rows[0]]
    if "time" not in header:
        raise InputError(f"no 'time' column (header: {','.join(header)})", path)
    for name in header:
        if name != "time" and name not in rig.names:
            raise InputError(
                f"unknown column {name!r}: the rig's expressions are {', '.join(rig.names)}", path
            )
    if len(set(header)) != len(header):
        raise InputError("a column is given twice", path)
    if len(rows) < 2:
        raise InputError("no rows after the header", path)
    col = {name: i for i, name in enumerate(header)}
    times = np.empty(len(rows) - 1)
    weights = np.zeros((len(rows) - 1, rig.n_expressions))
    for r, row in enumerate(rows[1:]):
        line = r + 2
        if len(row) != len(header):
            raise InputError(f"line {line} has {len(row)} cells, the header {len(header)}", path)
        try:
            times[r] = float(row[col["time"]])
            for k, name in enumerate(rig.names):
                if name in col:
                    weights[r, k] = float(row[col[name]])
        except ValueError:
            raise InputError(f"line {line}: a cell is not a number", path) from None
        try:
            rig.weights(weights[r])
        except InputError as exc:
            raise InputError(f"line {line}: {exc.reason}", path) from None
    if not np.isfinite(times).all() or np.any(np.diff(times) < 0):
        raise InputError("the time column must be finite and not decrease", path)
    return times, weights


def is_rig_file(path: str | os.PathLike[str]) -> bool:
    """Whether ``path`` is a file :meth:`Rig.save` wrote.

    Parameters
    ----------
    path : path
        Any path.

    Returns
    -------
    bool
        True for an existing ``.npz`` file whose ``format`` entry is :data:`FORMAT` (or
        the older ``facecloud-rig/1``); False otherwise (also when it cannot be read).
    """
    path = Path(path)
    if not path.is_file() or path.suffix.lower() != ".npz":
        return False
    try:
        with np.load(path, allow_pickle=False) as z:
            return "format" in z.files and str(z["format"]) in (FORMAT, _FORMAT_1)
    except (OSError, ValueError):
        return False
