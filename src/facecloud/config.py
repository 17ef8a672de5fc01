"""Typed, nested configuration with defaults, loadable from TOML and dumpable.

One dataclass per pipeline stage, in the order data flows, one TOML table each.
Settings come in two tiers (:func:`setting`'s ``internal``): the ~30 a user tunes,
which ``facecloud dump-config`` writes, and each method's internals, which
``dump-config --all`` adds after each table's user settings, grouped by method.
Both tiers are keys of the same flat table (``[match] patch_sample``), so a file of
either dump, or written before the tiers, loads. ``--config FILE`` reads a file where
any table or key may be left out. Lengths given as ``*_spacings`` are multiples of
the cloud's median point spacing, so the defaults fit any unit and scanner; ``*_mm``
are millimetres (anatomical sizes of a face scanned in mm), ``*_deg`` degrees.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import tomli_w

from facecloud.errors import InputError

__all__ = [
    "Config",
    "LandmarkConfig",
    "MatchConfig",
    "MorphConfig",
    "NormalsConfig",
    "PreprocessConfig",
    "RegistrationConfig",
    "RenderConfig",
    "config_from_dict",
    "dump_config",
    "load_config",
]


def setting(
    default: Any, doc: str, allowed: str | None = None, *, internal: str | None = None
) -> Any:
    """A config field: its default, its help line, its allowed values and its tier.

    Parameters
    ----------
    default : bool, int, float, str or tuple
        The value used when a file leaves the key out.
    doc : str
        One line saying what the setting does and its unit: the comment ``facecloud
        dump-config`` prints above the key (the allowed interval is appended to it).
    allowed : str or None, optional
        The interval of its allowed values (each element's, for a tuple) in interval
        notation, ``"[0, inf)"``, ``"(0, 1]"``; None = any value of its type. Checked when
        a config loads (:func:`config_from_dict`, :func:`load_config`).
    internal : str or None, optional
        None: a setting a user tunes, printed by ``facecloud dump-config``. A group name:
        an internal of one method, printed by ``dump-config --all`` under the group's
        heading (:data:`_INTERNALS`) in the same table. Either way the key is read from its
        table, ``[match] patch_sample``; the tier changes only what the dump shows.

    Returns
    -------
    dataclasses.Field
        A dataclass field with ``metadata`` keys ``"doc"``, ``"allowed"``, ``"internal"``.

    Raises
    ------
    ValueError
        ``allowed`` is not an interval or ``doc`` is not one line (at import, where the
        setting is declared).
    """
    if allowed is not None:
        _interval(allowed)  # a typo in a declaration fails at import
    if "\n" in doc:
        raise ValueError(f"a setting's help is one line: {doc!r}")
    return field(default=default, metadata={"doc": doc, "allowed": allowed, "internal": internal})


def _interval(spec: str) -> tuple[float, float, bool, bool]:
    """``"[lo, hi)"`` -> (lo, hi, lo included, hi included)."""
    m = re.fullmatch(r"([\[(])\s*(\S+?)\s*,\s*(\S+?)\s*([\])])", spec)
    if m is None:
        raise ValueError(f"not an interval: {spec!r}")
    return float(m[2]), float(m[3]), m[1] == "[", m[4] == "]"


def allowed_text(spec: str) -> str:
    """How a message says an interval of allowed values.

    Parameters
    ----------
    spec : str
        An interval as :func:`setting` takes it, ``"[0, inf)"``, ``"(0, 1]"``.

    Returns
    -------
    str
        ``">= 0"``, ``"> 0"`` for an interval open above, else ``"in (0, 1]"``.

    Raises
    ------
    ValueError
        ``spec`` is not an interval.
    """
    _, hi, lo_in, _ = _interval(spec)
    if math.isinf(hi):
        return f"{'>=' if lo_in else '>'} {spec[1:].split(',')[0].strip()}"
    return f"in {spec}"


def _in_interval(value: float, spec: str) -> bool:
    lo, hi, lo_in, hi_in = _interval(spec)
    above = value >= lo if lo_in else value > lo
    below = value <= hi if hi_in else value < hi
    return bool(above and below)  # NaN is in no interval


@dataclass
class PreprocessConfig:
    """Stage 2: refinement and uniformity according to local density (facecloud.preprocess).

    The ``[preprocess]`` table. Each field's meaning, unit, allowed values and tier are its
    :func:`setting` (the comments ``facecloud dump-config [--all]`` prints); values are
    checked when a config loads (:func:`config_from_dict`), not on construction.
    How the defaults were chosen: docs/experiments/preprocess.md.
    """

    outlier_k: int = setting(
        8,
        "neighbours of the local outlier score, count (the small-piece links always use 8)",
        allowed="[1, inf)",
        internal="outliers",
    )
    outlier_std: float = setting(
        3.0,
        "drop points whose outlier score exceeds the median by this many robust std; 0 = off",
        allowed="[0, inf)",
    )
    cluster_link_spacings: float = setting(
        3.0,
        "points closer than this many spacings are one piece; 0 = no small-piece removal",
        allowed="[0, inf)",
        internal="outliers",
    )
    cluster_link_min_mm: float = setting(
        2.0,
        "... and at least this, mm (so a dense scan's eyes stay one with the lids); 0 = spacings only",
        allowed="[0, inf)",
        internal="outliers",
    )
    cluster_min_fraction: float = setting(
        0.01,
        "drop pieces with fewer than this fraction of the points (or than cluster_min_points)",
        allowed="[0, 1]",
        internal="outliers",
    )
    cluster_min_points: int = setting(
        50,
        "drop pieces with fewer than this many points (or than cluster_min_fraction)",
        allowed="[0, inf)",
        internal="outliers",
    )
    boundary_spacings: float = setting(
        0.0,
        "clouds without pixels: trim points within this many spacings of the border; 0 = keep them",
        allowed="[0, inf)",
        internal="border",
    )
    flying_pixels: bool = setting(
        True,
        "range images: drop flying pixels (mixed depths at a discontinuity)",
        internal="border",
    )
    range_boundary_spacings: float = setting(
        0.0,
        "range images: trim points within this many spacings of a hole, edge or depth jump; 0 = keep",
        allowed="[0, inf)",
    )
    depth_jump_spacings: float = setting(
        10.0,
        "range images: a neighbour more than this many spacings away in depth is a jump (10 ~ 84 deg)",
        allowed="(0, inf)",
        internal="border",
    )
    boundary_min_hole: int = setting(
        9,
        "range images: holes smaller than this many pixels are not borders",
        allowed="[0, inf)",
        internal="border",
    )
    crop_radius: float = setting(
        0.0,
        "keep only points within this distance of the face centre, in the cloud's unit; 0 = no crop",
        allowed="[0, inf)",
    )
    resample: bool = setting(
        True, "thin oversampled regions to a uniform density (Poisson-disk choice of real points)"
    )
    spacing: float = setting(
        0.0,
        "point spacing to resample to, in the cloud's unit; 0 = the scan's own median spacing",
        allowed="[0, inf)",
    )
    denoise: Literal["auto", "on", "off"] = setting(
        "auto",
        "move points along their sensor rays onto a bilateral plane: 'on', 'off', 'auto' = when noisy",
    )
    denoise_auto_spacings: float = setting(
        0.2,
        "'auto' denoises when the median distance off the local planes exceeds this many spacings",
        allowed="[0, inf)",
        internal="denoise",
    )
    denoise_iterations: int = setting(
        1,
        "denoising passes, count; 0 = off",
        allowed="[0, inf)",
        internal="denoise",
    )


@dataclass
class NormalsConfig:
    """Stage 3: normals by local plane fitting (Hoppe 1992).

    The ``[normals]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load).
    """

    k: int = setting(16, "neighbours of each local plane fit, count", allowed="[3, inf)")
    orientation: Literal["auto", "viewpoint", "propagate", "none"] = setting(
        "auto",
        "normal signs: 'viewpoint' toward the sensor, 'propagate' spanning tree, 'auto' first that applies, 'none'",
    )


@dataclass
class RegistrationConfig:
    """Stage 4: global face motion, robust point-to-plane ICP (paper eq. 1, facecloud.registration).

    The ``[registration]`` table; fields as :class:`PreprocessConfig`'s (documented by
    their :func:`setting`, checked on load). Distances ``*_spacings`` are multiples of the
    target's median point spacing. Settings :func:`facecloud.registration.align` cannot
    run with are also refused there (:func:`facecloud.registration.starts.check_config`).
    How the defaults were chosen: docs/experiments/registration.md.
    """

    max_iterations: int = setting(
        40, "ICP iterations of the fine stage at most, count", allowed="[1, inf)"
    )
    tolerance: float = setting(
        1e-5,
        "stop when a step turns less than this, rad, and moves less than this times the sample's radius",
        allowed="[0, inf)",
        internal="icp",
    )
    max_correspondence_spacings: float = setting(
        8.0,
        "first pair distance of the fine stage, target spacings; shrinks to the minimum",
        allowed="(0, inf)",
        internal="icp",
    )
    min_correspondence_spacings: float = setting(
        1.5,
        "final pair distance, target spacings; also the fitness threshold",
        allowed="(0, inf)",
        internal="icp",
    )
    shrink: float = setting(
        0.7,
        "factor on the pair distance per iteration, down to the minimum",
        allowed="(0, 1]",
        internal="icp",
    )
    sample_points: int = setting(
        4000, "source points ICP iterates on, count", allowed="[6, inf)", internal="icp"
    )
    denoise_k: int = setting(
        16,
        "pairs compare means of this many neighbours on both clouds, count; 1 = raw points",
        allowed="[1, inf)",
        internal="icp",
    )
    sampling: Literal["uniform", "normal_space"] = setting(
        "uniform",
        "source points chosen 'uniform'ly or spread over normal directions ('normal_space')",
        internal="icp",
    )
    kernel: Literal["tukey", "none"] = setting(
        "tukey",
        "'tukey' robust kernel on the point-to-plane residuals, scale from their MAD; 'none' = least squares",
        internal="icp",
    )
    rigid_weighting: bool = setting(
        True,
        "fine stage: also weight pairs toward the skin that did not move (neighbour-averaged residuals)",
        internal="rigid",
    )
    smoothing_k: int = setting(
        16,
        "sample neighbours the narrow rigid kernel averages residuals over, count",
        allowed="[1, inf)",
        internal="rigid",
    )
    rigid_quantile: float = setting(
        0.25,
        "quantile of the averaged residuals that scales the rigid kernels (0.5 = MAD)",
        allowed="(0, 1]",
        internal="rigid",
    )
    rigid_width: float = setting(
        3.0,
        "the narrow rigid kernel (Tukey) cuts off at this many robust std",
        allowed="(0, inf)",
        internal="rigid",
    )
    rigid_wide_k: int = setting(
        256,
        "> smoothing_k: a wide rigid kernel averages over about this many sample points, count; 0 = off",
        allowed="[0, inf)",
        internal="rigid",
    )
    rigid_wide_width: float = setting(
        4.0,
        "the wide rigid kernel cuts off at this many robust std of the wide averages",
        allowed="(0, inf)",
        internal="rigid",
    )
    rigid_wide_floor: float = setting(
        0.2,
        "least weight the wide kernel gives, fraction; 0 = may zero a point, 1 = off",
        allowed="[0, 1]",
        internal="rigid",
    )
    rigid_wide_border_floor: float = setting(
        0.3,
        "least weight of the border weighting (narrow weight left in the wide patches), fraction; 1 = off",
        allowed="[0, 1]",
        internal="rigid",
    )
    rigid_wide_max_change_deg: float = setting(
        0.3,
        "keep the narrow kernel's result when the wide one turns it by more than this, degrees",
        allowed="[0, inf]",
        internal="rigid",
    )
    max_normal_angle_deg: float = setting(
        60.0,
        "reject pairs whose normals differ by more than this, degrees (sign ignored)",
        allowed="[0, 180]",
        internal="icp",
    )
    degenerate_ratio: float = setting(
        1e-3,
        "smallest / largest eigenvalue of the normalised 6x6 system below this = degenerate geometry",
        allowed="[0, 1]",
        internal="icp",
    )
    initial: Literal["centroid", "identity"] = setting(
        "centroid",
        "first start: 'centroid' (source centroid onto target centroid) or 'identity'",
        internal="starts",
    )
    min_fitness: float = setting(
        0.5,
        "try another start when the fitness (fraction of source points paired) is lower",
        allowed="[0, 1]",
    )
    max_rmse_spacings: float = setting(
        0.8,
        "try another start when the inlier RMSE is larger, target spacings",
        allowed="(0, inf)",
        internal="starts",
    )
    max_colour_distance: float = setting(
        0.24,
        "colour histograms' total variation above this = another person or session, refused; 1 = off",
        allowed="[0, 1]",
    )
    max_face_mesh_mm: float = setting(
        45.0,
        "head motions leaving the colour face meshes farther apart (median, mm) are wrong, refused; 0 = off",
        allowed="[0, inf)",
    )
    max_restarts: int = setting(
        4,
        "extra starts (principal axes, head turns, nods) tried at most, count",
        allowed="[0, inf)",
    )
    restart_angle_deg: float = setting(
        25.0,
        "step of the head-turn starts and angle of the nod starts, degrees",
        allowed="(0, 180]",
        internal="starts",
    )
    restart_turns: int = setting(
        3,
        "head-turn starts per side, at 1, 2, ... times restart_angle_deg, count",
        allowed="[1, inf)",
        internal="starts",
    )
    head_turns: bool = setting(
        True,
        "head fit, colour on both scans: also refine the head-turn starts, keep the pose the target's sensor sees best",
        internal="starts",
    )


@dataclass
class MatchConfig:
    """Stage 5: local face motion, correct corresponding points (paper section 3).

    The ``[match]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load).
    """

    k: int = setting(
        8,
        "corresponding points per source point, count: the paper's Kd nearest neighbours of Qj",
        allowed="[1, inf)",
    )
    eps1_spacings: float = setting(
        2.0,
        "mutual-check threshold eps1 of the correct corresponding points, spacings",
        allowed="(0, inf)",
        internal="correct",
    )
    eps2_spacings: float = setting(
        3.0,
        "fallback threshold eps2 of the correct corresponding points, spacings",
        allowed="(0, inf)",
        internal="correct",
    )
    search: Literal["grid", "kdtree"] = setting(
        "kdtree",
        "neighbour search: 'grid' the paper's density-adaptive grid, 'kdtree' a k-d tree",
        internal="correct",
    )
    method: Literal["paper", "patch"] = setting(
        "patch",
        "first guess of the local motion: 'patch' coarse-to-fine rigid patches, 'paper' none",
    )
    patch_sample: int = setting(
        2000,
        "source points the patch field is estimated on, count",
        allowed="[3, inf)",
        internal="patch",
    )
    patch_iterations: int = setting(
        5, "point-to-plane iterations per patch size, count", allowed="[1, inf)", internal="patch"
    )
    patch_color: float = setting(
        2e5,
        "weight of the colour rows against the point-to-plane rows, times spacing**2; 0 = geometry only",
        allowed="[0, inf)",
        internal="patch",
    )
    anchor: float = setting(
        20.0,
        "weight of the landmark anchors at the coarse patch sizes, relative to a sample's rows; 0 = off",
        allowed="[0, inf)",
        internal="patch",
    )
    partition: bool = setting(
        False,
        "pair points only within matching face parts (eyes, mouth, rest) and pin the landmarks",
    )
    smooth: int = setting(
        20,
        "neighbour-averaging sweeps over the matched displacements before the final search; 0 = off",
        allowed="[0, inf)",
        internal="correct",
    )
    symmetric: bool = setting(
        True,
        "estimate the motion both ways and average each with the other's inverse; false = forward only",
    )
    landmarks: str = setting(
        "",
        "JSON file of landmarks per keyframe (see README); names it lacks are detected; '' = detect all",
    )
    gap_spacings: float = setting(
        3.0,
        "a point landing farther than this many spacings from the target hangs over a gap",
        allowed="[0, inf)",
        internal="correct",
    )
    hole_step_spacings: float = setting(
        1.0,
        "a point over a hole moves at most this many spacings from the rim's plane to the field's guess",
        allowed="[0, inf)",
        internal="correct",
    )
    hole_far_spacings: float = setting(
        10.0,
        "a point landing farther than this many spacings over a hole keeps the field's guess",
        allowed="[0, inf)",
        internal="correct",
    )
    smooth_k: int = setting(
        16,
        "neighbours of each point in the smoothing sweeps, count",
        allowed="[1, inf)",
        internal="correct",
    )
    landing_eps_spacings: float = setting(
        0.05,
        "eps, spacings, of eq. 3's extra factor 1 / (d^2 + eps^2), d = distance to the landing; 0 = off",
        allowed="[0, inf)",
        internal="correct",
    )
    patch_levels_mm: tuple[float, ...] = setting(
        (60.0, 40.0, 25.0, 15.0),
        "patch radii, coarse to fine, mm",
        allowed="(0, inf)",
        internal="patch",
    )
    patch_damping: float = setting(
        3e-3,
        "Levenberg damping of each patch's 6x6 system, relative to its trace",
        allowed="[0, inf)",
        internal="patch",
    )
    patch_momentum: float = setting(
        0.8,
        "fraction of a patch's previous step added to the next (within a level)",
        allowed="[0, 1]",
        internal="patch",
    )
    patch_neighbours: int = setting(
        6, "patches blended at each point, count", allowed="[1, inf)", internal="patch"
    )
    patch_normal_agreement: float = setting(
        0.6,
        "a sample's pair counts only when the normals' cosine exceeds this",
        allowed="[-1, 1]",
        internal="patch",
    )
    patch_carry_spacings: float = setting(
        4.0,
        "width of the Gaussian that carries the sampled field to every point, spacings ...",
        allowed="(0, inf)",
        internal="patch",
    )
    patch_carry_min_mm: float = setting(
        5.0, "... and at least this, mm", allowed="[0, inf)", internal="patch"
    )
    anchor_min_radius_mm: float = setting(
        40.0,
        "anchors pull at the patch radii at least this large, mm",
        allowed="[0, inf)",
        internal="patch",
    )
    anchor_nose_agree_mm: float = setting(
        10.0,
        "detected anchors are used only when the two nose tips are within this, mm",
        allowed="[0, inf)",
        internal="patch",
    )
    anchor_reach_mm: float = setting(
        50.0,
        "a detected anchor pair moving farther than this is not used, mm",
        allowed="[0, inf)",
        internal="patch",
    )
    anchor_colour: float = setting(
        5.0,
        "weight of the colour face mesh's anchors (as anchor's); 0 = none",
        allowed="[0, inf)",
        internal="patch",
    )
    anchor_view_deg: float = setting(
        35.0,
        "colour anchors only when the sensors saw the face from directions at most this far apart, deg",
        allowed="(0, 180]",
        internal="patch",
    )


@dataclass
class LandmarkConfig:
    """Stage 5: landmarks from curvature discontinuities (eye and mouth corners, lips; facecloud.local.landmarks).

    The ``[landmarks]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load). Windows are relative to the nose tip in the face
    frame, mm: (up min, up max, |lateral| min, |lateral| max) unless said otherwise; an
    adult face in mm is assumed.
    """

    colour: Literal["auto", "on", "off"] = setting(
        "auto",
        "landmarks from a colour scan's face (MediaPipe, extra [landmarks]): 'auto' (if installed), 'on' or 'off'",
    )
    colour_dense: bool = setting(
        True,
        "colour landmarks: the face mesh's lip, eye, brow and nose points also anchor the motion",
        internal="colour",
    )
    central_mm: float = setting(
        70.0,
        "the nose tip is searched within this lateral distance of the scan's median point, mm",
        allowed="(0, inf)",
        internal="corners",
    )
    crease_radius_mm: float = setting(
        3.0,
        "neighbourhood of the crease depth test (at least 3 spacings), mm",
        allowed="(0, inf)",
        internal="corners",
    )
    refine_mm: float = setting(
        6.0,
        "each eye and mouth corner: the most creased point within this of its first place, mm",
        allowed="(0, inf)",
        internal="corners",
    )
    behind_mm: float = setting(
        3.0,
        "corner candidates lie at most this far behind their skin plane, mm",
        allowed="[0, inf)",
        internal="corners",
    )
    mouth_hole_mm: tuple[float, float, float] = setting(
        (-70.0, -15.0, 45.0),
        "where the mouth's opening is searched: up min, up max, |lateral| max, mm",
        internal="fissure",
    )
    eye_hole_mm: tuple[float, float, float, float] = setting(
        (15.0, 50.0, 5.0, 62.0),
        "where an eye's opening is searched, per side: up min, up max, |lateral| min, |lateral| max, mm",
        internal="fissure",
    )
    min_hole_span_mm: float = setting(
        12.0,
        "an opening spans at least this laterally, mm",
        allowed="[0, inf)",
        internal="fissure",
    )
    straddle_mm: float = setting(
        5.0,
        "the mouth's opening reaches at least this far across the mid-plane on both sides, mm",
        allowed="[0, inf)",
        internal="fissure",
    )
    level_weight: float = setting(
        0.5,
        "mm of lateral reach traded per mm of height difference to the other mouth corner",
        allowed="[0, inf)",
        internal="fissure",
    )
    asymmetry_mm: float = setting(
        8.0,
        "a mouth corner may reach at most this much farther out than the other, mm",
        allowed="[0, inf)",
        internal="fissure",
    )
    crease_step_mm: float = setting(
        1.0, "following a crease outward: step, mm", allowed="(0, inf)", internal="crease"
    )
    crease_band_mm: float = setting(
        2.0,
        "following a crease outward: search radius of each step, mm",
        allowed="(0, inf)",
        internal="crease",
    )
    crease_max_mm: float = setting(
        8.0,
        "following a crease outward: at most this far, mm",
        allowed="[0, inf)",
        internal="crease",
    )
    crease_min_spacings: float = setting(
        0.45,
        "following a crease outward: while at least this many spacings below its neighbours' mean",
        allowed="[0, inf)",
        internal="crease",
    )
    crease_seat_mm: float = setting(
        5.0,
        "following a crease outward: the start moves onto the crease within this, mm",
        allowed="[0, inf)",
        internal="crease",
    )
    lip_band_mm: float = setting(
        3.0,
        "the lips' inner edges: rim points within this of the corners' mid-line, mm",
        allowed="(0, inf)",
        internal="lips",
    )
    lip_gap_mm: float = setting(
        2.0,
        "the lips' inner edges: a height step along the mid-line at least this wide is the opening, mm",
        allowed="[0, inf)",
        internal="lips",
    )
    lip_reach_mm: float = setting(
        30.0,
        "the lips' inner edges: the rim is followed this far below the corners' window, mm",
        allowed="[0, inf)",
        internal="lips",
    )


@dataclass
class MorphConfig:
    """Stage 6: RBF interpolation (paper eq. 2, 3) into intermediate clouds.

    The ``[morph]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load).
    """

    frames: int = setting(
        30,
        "frames written by morph when neither --frames nor --at is given, count",
        allowed="[2, inf)",
    )
    weights: Literal["normalized", "printed"] = setting(
        "normalized",
        "eq. 2's weights: 'normalized' (t=1 lands on the target) or 'printed' (1/k, as in the paper)",
    )
    h: float = setting(
        0.0,
        "RBF width h of eq. 3, in units of the feature difference; 0 = the data's median",
        allowed="[0, inf)",
    )
    stabilize: bool = setting(False, "frames in the source's head frame (no rigid head motion)")
    blank_spacings: float = setting(
        1.3,
        "target points farther than this many spacings from every landed source point join the frames",
        allowed="[0, inf)",
        internal="blanks",
    )
    hidden_spacings: float = setting(
        10.0,
        "an unreached target point behind source surface more than this many spacings away waits in place",
        allowed="[0, inf)",
        internal="blanks",
    )
    lift_spacings: float = setting(
        1.0,
        "a target-only point starting farther than this many spacings off the source starts on it",
        allowed="[0, inf)",
        internal="blanks",
    )
    fade_spacings: float = setting(
        2.0,
        "source points landing over this many spacings from the target fade out, target-only ones in; 0 = off",
        allowed="[0, inf)",
        internal="fades",
    )
    fade_time: float = setting(
        0.25,
        "fraction of a segment a point's fade in or out takes; 1 = the whole segment",
        allowed="(0, 1]",
    )
    crossfade: bool = setting(
        True,
        "all target points join, the scans swapping place by place; false = only those no source point covers",
    )
    dissolve_time: float = setting(
        0.05,
        "crossfade: each point's fade takes this fraction of the segment",
        allowed="(0, 1)",
        internal="crossfade",
    )
    all_points: bool = setting(
        False,
        "frame files hold every point of their segment with its opacity, not only the shown ones (morph --all-points)",
    )
    swap_overlap: float = setting(
        0.3,
        "crossfade: each place shows both scans for twice this fraction of the segment around its swap",
        allowed="[0, 0.5)",
        internal="crossfade",
    )


@dataclass
class RenderConfig:
    """Stage 7: surfel (splat) rendering (facecloud.render): image size, view, frame rate, look.

    The ``[render]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load).
    """

    width: int = setting(512, "image width, pixels (> 0, checked when rendering)")
    height: int = setting(512, "image height, pixels (> 0, checked when rendering)")
    azimuth: float = setting(0.0, "camera turn toward the face's left, degrees")
    elevation: float = setting(0.0, "camera height, degrees; positive looks from above")
    roll: float = setting(
        0.0, "picture turn counter-clockwise, degrees (for data whose up is not -y)"
    )
    fps: int = setting(
        15, "frames per second of animations and of the viewer's playback", allowed="[1, inf)"
    )
    radius_scale: float = setting(
        1.0,
        "factor on each splat's radius (its mean distance to 6 neighbours)",
        allowed="(0, inf)",
    )
    shading: bool = setting(
        True, "Lambert shading with a weak highlight; false = the flat point colours"
    )


@dataclass
class Config:
    """Every stage's settings: one table per stage, in the order data flows.

    Attributes
    ----------
    preprocess : PreprocessConfig
    normals : NormalsConfig
    registration : RegistrationConfig
    match : MatchConfig
    landmarks : LandmarkConfig
    morph : MorphConfig
    render : RenderConfig

    ``Config()`` is the defaults; :func:`load_config` and :func:`config_from_dict` build
    one from TOML tables, checked; :func:`dump_config` writes one back.
    """

    preprocess: PreprocessConfig = field(default_factory=PreprocessConfig)
    normals: NormalsConfig = field(default_factory=NormalsConfig)
    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    match: MatchConfig = field(default_factory=MatchConfig)
    landmarks: LandmarkConfig = field(default_factory=LandmarkConfig)
    morph: MorphConfig = field(default_factory=MorphConfig)
    render: RenderConfig = field(default_factory=RenderConfig)


def _check(value: Any, hint: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if origin is Literal:
        if value not in typing.get_args(hint):
            raise InputError(f"{where} must be one of {list(typing.get_args(hint))}, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        fixed = not (len(args) == 2 and args[1] is Ellipsis)
        if not isinstance(value, list | tuple) or (fixed and len(value) != len(args)) or not value:
            size = f"{len(args)} numbers" if fixed else "a non-empty array of numbers"
            raise InputError(f"{where} must be {size}, got {value!r}")
        return tuple(
            _check(v, args[i if fixed else 0], f"{where}[{i}]") for i, v in enumerate(value)
        )
    if hint is float and isinstance(value, int | float) and not isinstance(value, bool):
        return float(value)
    if hint in (int, str, bool) and type(value) is hint:
        return value
    if isinstance(hint, types.UnionType | type) and isinstance(value, hint):
        return value
    raise InputError(f"{where} must be {getattr(hint, '__name__', hint)}, got {value!r}")


_REMOVED = {
    ("landmarks", "method"): (
        "fissure",
        "landmarks always come from the openings the scan shows ('fissure'); "
        "'prior', 'refine' and 'crease' measured worse (docs/experiments/benchmark-local-motion.md)",
    ),
    ("landmarks", "eye_window_mm"): ([18.0, 48.0, 8.0, 60.0], "only method 'crease' used it"),
    ("landmarks", "mouth_window_mm"): ([-50.0, -18.0, 8.0, 40.0], "only method 'crease' used it"),
    ("morph", "extras"): (
        "field",
        "target-only points always start where the motion around them puts them ('field'); "
        "'project' measured worse (docs/experiments/benchmark-local-motion.md)",
    ),
}
"""(table, key) -> (the value that still loads, why): removed settings. A file with the
behaviour left (the old default, as ``dump-config`` wrote it) still loads; any other value
is refused with the reason."""


def _without_removed(data: dict[str, Any], where: str) -> dict[str, Any]:
    """``data`` without the :data:`_REMOVED` keys of table ``where``; raises InputError
    for a removed value."""
    out = dict(data)
    for (table, name), (kept, why) in _REMOVED.items():
        if table == where and name in out and _plain(out.pop(name)) != kept:
            raise InputError(f"[{where}] {name} = {data[name]!r} was removed: {why}")
    return out


def _plain(value: Any) -> Any:
    """A TOML value as :data:`_REMOVED` compares it (arrays as lists)."""
    return list(value) if isinstance(value, list | tuple) else value


def _build(cls: type, data: dict[str, Any], where: str) -> Any:
    data = _without_removed(data, where)
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        close = difflib.get_close_matches(unknown[0], names, n=1)
        hint = f" (did you mean {close[0] if where else f'[{close[0]}]'}?)" if close else ""
        if not where:  # the top level holds the tables
            raise InputError(
                f"unknown table(s) {', '.join(f'[{u}]' for u in unknown)}{hint}; the tables "
                f"are {', '.join(f'[{f.name}]' for f in dataclasses.fields(cls))}"
            )
        raise InputError(f"unknown setting(s) in [{where}]: {', '.join(unknown)}{hint}")
    allowed = {f.name: f.metadata.get("allowed") for f in dataclasses.fields(cls)}
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        if dataclasses.is_dataclass(hint):
            if not isinstance(value, dict):
                raise InputError(f"[{name}] must be a table")
            kwargs[name] = _build(hint, value, name)
        else:
            key = f"[{where}] {name}" if where else name
            kwargs[name] = _check(value, hint, key)
            if allowed[name] is not None:
                _check_range(kwargs[name], allowed[name], key)
    built = cls(**kwargs)
    for fields, holds, rule in _RELATIONS.get(cls, ()):
        if not holds(built):
            given = ", ".join(f"{f} = {getattr(built, f)!r}" for f in fields)
            raise InputError(f"[{where}] needs {rule}, got {given}")
    return built


def _check_range(value: Any, spec: str, where: str) -> None:
    for i, v in enumerate(value) if isinstance(value, tuple) else [(None, value)]:
        if not _in_interval(v, spec):
            at = where if i is None else f"{where}[{i}]"
            raise InputError(f"{at} must be {allowed_text(spec)}, got {v!r}")


_RELATIONS: dict[type, list[tuple[tuple[str, ...], Any, str]]] = {
    RegistrationConfig: [
        (
            ("min_correspondence_spacings", "max_correspondence_spacings"),
            lambda c: c.min_correspondence_spacings <= c.max_correspondence_spacings,
            "min_correspondence_spacings <= max_correspondence_spacings",
        )
    ],
    MorphConfig: [
        (
            ("swap_overlap", "dissolve_time"),
            lambda c: 2 * c.swap_overlap + c.dissolve_time < 1,
            "2 swap_overlap + dissolve_time < 1",
        )
    ],
}
"""Conditions between the settings of one table, checked after their ranges when a config loads."""


def config_from_dict(data: dict[str, Any]) -> Config:
    """A :class:`Config` from nested tables, checked strictly.

    Parameters
    ----------
    data : dict
        Table name -> {key: value}, any subset of the tables and keys ``facecloud
        dump-config --all`` prints, as :func:`tomllib.loads` reads them (arrays may be
        lists or tuples, ints stand for floats). A left-out table or key keeps its default.
        A removed key (:data:`_REMOVED`) at the value that is left is ignored.

    Returns
    -------
    Config
        The defaults overridden by ``data``.

    Raises
    ------
    facecloud.errors.InputError
        An unknown table or key, a wrong type, a value outside its declared range
        (:func:`setting`), a broken condition between two settings of one table, or a
        removed option's other value; the one-line message names the key and what is
        allowed.
    """
    return _build(Config, data, "")


def load_config(path: str | Path | None = None) -> Config:
    """The defaults, overridden by a TOML settings file.

    Parameters
    ----------
    path : str, Path or None, optional
        A TOML file with any subset of the tables and keys of ``facecloud dump-config
        --all`` (the output of ``dump-config`` and of ``dump-config --all`` both load);
        None = the defaults.

    Returns
    -------
    Config
        ``Config()`` overridden by the file's values.

    Raises
    ------
    facecloud.errors.InputError
        Naming ``path``: the file does not exist, is not valid UTF-8 TOML, or holds a
        setting :func:`config_from_dict` refuses.
    """
    if path is None:
        return Config()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError("config file not found", path) from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise InputError(f"not valid TOML: {exc}", path) from None
    try:
        return _build(Config, data, "")
    except InputError as exc:
        raise InputError(exc.reason, path) from None


_INTERNALS: dict[tuple[str, str], str] = {
    ("preprocess", "outliers"): "outliers and small pieces",
    ("preprocess", "border"): "flying pixels and borders",
    ("preprocess", "denoise"): "denoising",
    ("registration", "icp"): "the ICP iterations",
    ("registration", "rigid"): "weighting toward the skin that did not move",
    ("registration", "starts"): "the starts tried",
    ("match", "correct"): "the correct corresponding points (paper section 3) and the landing",
    ("match", "patch"): "method 'patch', the coarse-to-fine rigid patches",
    ("landmarks", "colour"): "colour landmarks",
    ("landmarks", "corners"): "the nose tip and the eye and mouth corners",
    ("landmarks", "fissure"): "the eyes' and the mouth's openings",
    ("landmarks", "crease"): "following a crease outward",
    ("landmarks", "lips"): "the lips' inner edges",
    ("morph", "blanks"): "target points that no source point covers",
    ("morph", "fades"): "fades",
    ("morph", "crossfade"): "the crossfade",
}
"""(table, group of :func:`setting`'s ``internal``) -> what the group's heading in
``dump-config --all`` says."""

_HEADER = [
    "# Any table or key may be left out (its default is used); pass a file with --config FILE.",
    "# Lengths named *_spacings are multiples of the scan's median point spacing;",
    "# *_mm are millimetres, *_deg degrees; other units are said in each comment.",
]


def dump_config(config: Config | None = None, *, internals: bool = False) -> str:
    """The settings as TOML text, each key under a one-line comment.

    Parameters
    ----------
    config : Config or None, optional
        The settings to write; None = the defaults.
    internals : bool, optional
        False (``facecloud dump-config``): the settings a user tunes, plus any internal
        whose value differs from its default. True (``dump-config --all``): every
        setting; each table's internals follow its user settings, grouped by method under
        a ``# --- [table] internals: ... ---`` heading.

    Returns
    -------
    str
        TOML, one table per stage, in :class:`Config`'s order; each key's comment is its
        :func:`setting` help with the allowed values. ``load_config`` of it gives
        ``config`` back in both forms.
    """
    config = config or Config()
    default = Config()
    if internals:
        out = [
            "# facecloud settings, all of them: each table's internals follow its user settings."
        ]
    else:
        out = ["# facecloud settings a user tunes; `facecloud dump-config --all` lists every one."]
    out += _HEADER
    for section in dataclasses.fields(config):
        table, base = getattr(config, section.name), getattr(default, section.name)
        fields = dataclasses.fields(table)
        out += ["", f"[{section.name}]"]
        out += _entries(table, [f for f in fields if f.metadata["internal"] is None])
        groups = dict.fromkeys(f.metadata["internal"] for f in fields if f.metadata["internal"])
        for group in groups:
            shown = [
                f
                for f in fields
                if f.metadata["internal"] == group
                and (internals or getattr(table, f.name) != getattr(base, f.name))
            ]
            if shown:
                heading = _INTERNALS[section.name, group]
                out += ["", f"# --- [{section.name}] internals: {heading} ---"]
                out += _entries(table, shown)
    return "\n".join(out) + "\n"


def _entries(table: Any, fields: list[dataclasses.Field]) -> list[str]:
    """Each field of ``table`` as its comment line and its ``key = value`` line."""
    out = []
    for f in fields:
        allowed = f.metadata["allowed"]
        rule = f" (allowed: {allowed_text(allowed).removeprefix('in ')})" if allowed else ""
        out.append(f"# {f.metadata['doc']}{rule}")
        out.append(f"{f.name} = {_toml(getattr(table, f.name))}")
    return out


def _toml(value: Any) -> str:
    """One TOML value on one line (tuples as arrays)."""
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return tomli_w.dumps({"v": value})[len("v = ") :].rstrip("\n")
