"""Typed, nested configuration with defaults, loadable from TOML and dumpable.

One dataclass per pipeline stage, in the order data flows. ``facecloud
dump-config`` writes the defaults; ``--config FILE`` reads a file where any
table or key may be left out. Lengths given as ``*_spacings`` are multiples of
the cloud's median point spacing, so the defaults fit any unit and scanner.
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


def setting(default: Any, doc: str, allowed: str | None = None) -> Any:
    """A config field with its one-line description, the comment ``facecloud dump-config`` prints,
    and the interval of its allowed values (each element's, for a tuple), in interval notation:
    ``"[0, inf)"``, ``"(0, 1]"``; None = any value of its type. Checked when a config loads
    (:func:`config_from_dict`, :func:`load_config`)."""
    if allowed is not None:
        _interval(allowed)  # a typo in a declaration fails at import
    return field(default=default, metadata={"doc": doc, "allowed": allowed})


def _interval(spec: str) -> tuple[float, float, bool, bool]:
    """``"[lo, hi)"`` -> (lo, hi, lo included, hi included)."""
    m = re.fullmatch(r"([\[(])\s*(\S+?)\s*,\s*(\S+?)\s*([\])])", spec)
    if m is None:
        raise ValueError(f"not an interval: {spec!r}")
    return float(m[2]), float(m[3]), m[1] == "[", m[4] == "]"


def allowed_text(spec: str) -> str:
    """How a message says the interval ``spec``: ``">= 0"``, ``"> 0"``, ``"in (0, 1]"``."""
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

    The ``[preprocess]`` table. Each field's meaning, unit and allowed values are its
    :func:`setting` (the comments ``facecloud dump-config`` prints); values are checked
    when a config loads (:func:`config_from_dict`), not on construction.
    How the defaults were chosen: docs/experiments/preprocess.md.
    """

    outlier_k: int = setting(
        8,
        "neighbours per point of the local outlier score, count (the cluster links always use 8)",
        allowed="[1, inf)",
    )
    outlier_std: float = setting(
        3.0,
        "drop points whose local outlier score (mean neighbour distance over that of the neighbours) exceeds median + outlier_std robust std; 0 = off",
        allowed="[0, inf)",
    )
    cluster_link_spacings: float = setting(
        3.0,
        "points closer than this many spacings are linked; 0 = no small-cluster removal",
        allowed="[0, inf)",
    )
    cluster_link_min_mm: float = setting(
        2.0,
        "... and at least this, mm: a dense scan's pieces closer than this stay one (a 0.1 mm scan's eyes are 0.9 mm from the lids of the synthetic face); 0 = spacings only",
        allowed="[0, inf)",
    )
    cluster_min_fraction: float = setting(
        0.01,
        "drop linked pieces with fewer than this fraction of the points (or than cluster_min_points)",
        allowed="[0, 1]",
    )
    cluster_min_points: int = setting(
        50,
        "drop linked pieces with fewer than this many points (or than cluster_min_fraction)",
        allowed="[0, inf)",
    )
    boundary_spacings: float = setting(
        0.0,
        "unorganised clouds: also trim points within this many spacings of the geometric border; 0 = keep them (on virtual scans saved without pixels the border is as reliable as the interior, 0.12 mm to the truth)",
        allowed="[0, inf)",
    )
    flying_pixels: bool = setting(
        True,
        "range images: drop the flying pixels, mixed measurements on neither side of a depth discontinuity",
    )
    range_boundary_spacings: float = setting(
        0.0,
        "range images: also trim points within this many spacings of a hole, the image edge or a depth discontinuity; 0 = keep them",
        allowed="[0, inf)",
    )
    depth_jump_spacings: float = setting(
        10.0,
        "a range-image neighbour farther than this many spacings in depth marks a discontinuity (10 ~ an 84 degree slope)",
        allowed="(0, inf)",
    )
    boundary_min_hole: int = setting(
        9, "range-image holes smaller than this many pixels are not borders", allowed="[0, inf)"
    )
    crop_radius: float = setting(
        0.0,
        "keep only points within this distance (cloud unit) of the face centre (0 = no crop)",
        allowed="[0, inf)",
    )
    resample: bool = setting(
        True, "thin oversampled regions by Poisson-disk selection of real points"
    )
    spacing: float = setting(
        0.0,
        "target spacing for density-uniform resampling, in the cloud's unit; 0 = the scan's own median spacing",
        allowed="[0, inf)",
    )
    denoise: Literal["auto", "on", "off"] = setting(
        "auto",
        "move each point along its sensor ray onto its neighbours' bilateral plane (depth noise, quantisation steps; facecloud.preprocess.denoise); auto = when the surface noise exceeds denoise_auto_spacings",
    )
    denoise_auto_spacings: float = setting(
        0.2,
        "'auto' denoises when neighbours lie off their fitted plane by more than this many spacings (median; Kinect v2 captures 0.39, structured light and the synthetic scans 0.09)",
        allowed="[0, inf)",
    )
    denoise_iterations: int = setting(
        1,
        "denoising passes (0 = off; 2 part the splats of a turned Kinect head at the rim)",
        allowed="[0, inf)",
    )


@dataclass
class NormalsConfig:
    """Stage 3: normals by local plane fitting (Hoppe 1992).

    The ``[normals]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load).
    """

    k: int = setting(16, "neighbours of each local plane fit (count)", allowed="[3, inf)")
    orientation: Literal["auto", "viewpoint", "propagate", "none"] = setting(
        "auto",
        "normal signs: 'viewpoint' toward the sensor (needs a camera), 'propagate' Hoppe's spanning tree, 'auto' the first that applies, 'none' as fitted",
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
        40, "fine-stage ICP iterations at most (count)", allowed="[1, inf)"
    )
    tolerance: float = setting(
        1e-5,
        "stop when a step turns by less than this (rad) and moves by less than this times the sample's RMS radius",
        allowed="[0, inf)",
    )
    max_correspondence_spacings: float = setting(
        8.0,
        "fine stage's first correspondence distance (target spacings); shrinks to the minimum",
        allowed="(0, inf)",
    )
    min_correspondence_spacings: float = setting(
        1.5,
        "final correspondence distance (target spacings); also the fitness threshold",
        allowed="(0, inf)",
    )
    shrink: float = setting(
        0.7,
        "factor on the correspondence distance per iteration, down to the minimum (in (0, 1])",
        allowed="(0, 1]",
    )
    sample_points: int = setting(4000, "source points ICP iterates on (count)", allowed="[6, inf)")
    denoise_k: int = setting(
        16,
        "pairs are compared as means of this many neighbours on both clouds (count); 1 = raw points",
        allowed="[1, inf)",
    )
    sampling: Literal["uniform", "normal_space"] = setting(
        "uniform",
        "how the source points are chosen: uniformly, or spread over normal directions (Rusinkiewicz & Levoy 2001)",
    )
    kernel: Literal["tukey", "none"] = setting(
        "tukey", "robust kernel on the point-to-plane residuals, scale from their MAD"
    )
    rigid_weighting: bool = setting(
        True,
        "fine stage: also weight by kernels of neighbour-averaged residuals (favours the skin that did not move)",
    )
    smoothing_k: int = setting(
        16,
        "sample neighbours the narrow rigid kernel averages residuals over (count)",
        allowed="[1, inf)",
    )
    rigid_quantile: float = setting(
        0.25,
        "quantile of the averaged residuals the rigid kernels' scale comes from (0.5 = MAD; lower tolerates more moving skin)",
        allowed="(0, 1]",
    )
    rigid_width: float = setting(
        3.0,
        "the narrow rigid kernel (Tukey) cuts off at this many robust standard deviations",
        allowed="(0, inf)",
    )
    rigid_wide_k: int = setting(
        256,
        "> smoothing_k: a wide rigid kernel also averages over patches of about this many sample points (count); 0 = off",
        allowed="[0, inf)",
    )
    rigid_wide_width: float = setting(
        4.0,
        "the wide rigid kernel cuts off at this many robust standard deviations of the wide averages",
        allowed="(0, inf)",
    )
    rigid_wide_floor: float = setting(
        0.2, "floor of the wide kernel's weights (0 = may zero a point; 1 = off)", allowed="[0, 1]"
    )
    rigid_wide_border_floor: float = setting(
        0.3,
        "floor of the border weighting (share of the narrow weight left in a point's wide patches, over its 90th percentile); 1 = off",
        allowed="[0, 1]",
    )
    rigid_wide_max_change_deg: float = setting(
        0.3,
        "the wide kernel's result is dropped for the narrow one when it turned it by more than this (degrees)",
        allowed="[0, inf]",
    )
    max_normal_angle_deg: float = setting(
        60.0,
        "reject pairs whose normals differ by more than this (degrees, sign ignored)",
        allowed="[0, 180]",
    )
    degenerate_ratio: float = setting(
        1e-3,
        "smallest / largest eigenvalue of the radius-normalised 6x6 system below this = degenerate geometry (ratio)",
        allowed="[0, 1]",
    )
    initial: Literal["centroid", "identity"] = setting(
        "centroid", "first start: source centroid onto target centroid, or the identity"
    )
    min_fitness: float = setting(
        0.5,
        "a result with a lower fitness (fraction of source points) is not satisfactory: try another start",
        allowed="[0, 1]",
    )
    max_rmse_spacings: float = setting(
        0.8,
        "a result with a larger inlier RMSE (target spacings) is not satisfactory: try another start",
        allowed="(0, inf)",
    )
    max_colour_distance: float = setting(
        0.24,
        "scans whose colour histograms differ by more are refused as different people or sessions (total variation of 8^3 RGB bins, 0-1; 1 = off; scans without colour: not judged)",
        allowed="[0, 1]",
    )
    max_restarts: int = setting(
        4,
        "extra starts (principal axes, head turns, nods) refined at most (count)",
        allowed="[0, inf)",
    )
    restart_angle_deg: float = setting(
        25.0,
        "step of the head-turn starts and angle of the nod starts (degrees)",
        allowed="(0, 180]",
    )
    restart_turns: int = setting(
        3,
        "head-turn starts per side, about the vertical axis the face curves around, at 1, 2, ... times restart_angle_deg (count; large head turns)",
        allowed="[1, inf)",
    )


@dataclass
class MatchConfig:
    """Stage 5: local face motion, correct corresponding points (paper section 3).

    The ``[match]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load).
    """

    k: int = setting(
        8,
        "corresponding points per source point (paper: Kd-nearest neighbours of Qj)",
        allowed="[1, inf)",
    )
    eps1_spacings: float = setting(
        2.0, "mutual-check threshold eps1, in spacings", allowed="(0, inf)"
    )
    eps2_spacings: float = setting(3.0, "fallback threshold eps2, in spacings", allowed="(0, inf)")
    search: Literal["grid", "kdtree"] = setting(
        "kdtree",
        "neighbour search: 'grid' the paper's density-adaptive grid, 'kdtree' scipy's cKDTree (the same neighbours where the grid's bound holds, faster)",
    )
    method: Literal["paper", "patch"] = setting(
        "patch",
        "first guess of the motion before the correct corresponding points: 'paper' none, 'patch' coarse-to-fine local rigid patches",
    )
    patch_sample: int = setting(
        2000, "method 'patch': source points the field is estimated on", allowed="[3, inf)"
    )
    patch_iterations: int = setting(
        5, "method 'patch': point-to-plane iterations per patch size", allowed="[1, inf)"
    )
    patch_color: float = setting(
        2e5,
        "method 'patch': weight of the photometric rows (Park et al. 2017) when both clouds have colours, relative to point-to-plane rows, times spacing**2 (0 = geometry only)",
        allowed="[0, inf)",
    )
    anchor: float = setting(
        20.0,
        "method 'patch': weight of the landmark anchors (detected mouth landmarks that the scans show, landmarks from a file) at the coarse patch sizes, relative to what an average sample's rows weigh (0 = off)",
        allowed="[0, inf)",
    )
    partition: bool = setting(
        False,
        "constrain correspondences to matching face partitions (eyes, mouth, rest) and pin the landmarks",
    )
    smooth: int = setting(
        20,
        "neighbour-averaging sweeps over the matched displacement field before the final search (0 = off)",
        allowed="[0, inf)",
    )
    symmetric: bool = setting(
        True,
        "estimate the motion both ways and land each source point at the confidence-weighted mean of the forward field and the inverse of the backward one, then search again (beyond the paper; false = the forward field alone, half the time)",
    )
    landmarks: str = setting(
        "",
        "JSON file of landmarks per keyframe (see README); names it lacks are detected; '' = detect all",
    )
    gap_spacings: float = setting(
        3.0,
        "a landing point farther than this many spacings from the target hangs over a gap (an opening or a hole)",
        allowed="[0, inf)",
    )
    hole_far_spacings: float = setting(
        10.0,
        "a point landing farther than this many spacings over a hole of missing data keeps the field's guess",
        allowed="[0, inf)",
    )
    smooth_k: int = setting(
        16, "neighbours of each point in the smoothing sweeps", allowed="[1, inf)"
    )
    landing_eps_spacings: float = setting(
        0.05,
        "eq. 3's weights are multiplied by 1 / (d^2 + eps^2), d a corresponding point's distance to where the point lands, in spacings: a point landing on a target point takes its normal and colour (a scan matched to itself is itself); 0 = eq. 3 alone",
        allowed="[0, inf)",
    )
    patch_levels_mm: tuple[float, ...] = setting(
        (60.0, 40.0, 25.0, 15.0),
        "method 'patch': patch radii, coarse to fine, mm",
        allowed="(0, inf)",
    )
    patch_damping: float = setting(
        3e-3,
        "method 'patch': Levenberg damping of each patch's 6x6 system, relative to its trace",
        allowed="[0, inf)",
    )
    patch_momentum: float = setting(
        0.8,
        "method 'patch': fraction of a patch's previous step added to the next (within a level)",
        allowed="[0, 1]",
    )
    patch_neighbours: int = setting(
        6, "method 'patch': patches blended at each point", allowed="[1, inf)"
    )
    patch_normal_agreement: float = setting(
        0.6,
        "method 'patch': a sample's pair counts only when the normals' cosine exceeds this",
        allowed="[-1, 1]",
    )
    patch_carry_spacings: float = setting(
        4.0,
        "method 'patch': width of the Gaussian that carries the sampled field to every point, in spacings ...",
        allowed="(0, inf)",
    )
    patch_carry_min_mm: float = setting(5.0, "... and at least this, mm", allowed="[0, inf)")
    anchor_min_radius_mm: float = setting(
        40.0,
        "method 'patch': anchors pull at the patch radii at least this large, mm",
        allowed="[0, inf)",
    )
    anchor_nose_agree_mm: float = setting(
        10.0,
        "detected anchors are used only when the two scans' nose tips are within this, mm",
        allowed="[0, inf)",
    )
    anchor_reach_mm: float = setting(
        50.0, "a detected anchor pair moving farther than this is not used, mm", allowed="[0, inf)"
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
        "off",
        "landmarks from the colour of range-image scans (MediaPipe's face mesh, the extra facecloud[landmarks]): 'auto' when the scans have colour and the extra is installed, 'on' = required (an error otherwise), 'off' = geometry only",
    )
    colour_dense: bool = setting(
        True,
        "colour landmarks: the lips', eyes', brows' and nose's face-mesh points also anchor the local motion (not only the 9 named landmarks)",
    )
    central_mm: float = setting(
        70.0,
        "the nose tip is searched within this lateral distance of the scan's median point, mm",
        allowed="(0, inf)",
    )
    crease_radius_mm: float = setting(
        3.0, "neighbourhood of the crease depth test (at least 3 spacings), mm", allowed="(0, inf)"
    )
    refine_mm: float = setting(
        6.0,
        "each eye and mouth corner: the most creased point within this distance of its prior place, mm",
        allowed="(0, inf)",
    )
    behind_mm: float = setting(
        3.0,
        "corner candidates at most this far behind their neighbourhood's skin plane (not the eyeball or the mouth seen through its opening), mm",
        allowed="[0, inf)",
    )
    mouth_hole_mm: tuple[float, float, float] = setting(
        (-70.0, -15.0, 45.0),
        "'fissure': where the mouth's opening is searched: up min, up max, |lateral| max",
    )
    eye_hole_mm: tuple[float, float, float, float] = setting(
        (15.0, 50.0, 5.0, 62.0), "'fissure': where an eye's opening is searched (per side)"
    )
    min_hole_span_mm: float = setting(
        12.0,
        "'fissure': an opening spans at least this laterally, mm (drop-outs are smaller)",
        allowed="[0, inf)",
    )
    straddle_mm: float = setting(
        5.0,
        "'fissure': the mouth's opening reaches at least this far across the mid-plane on both sides, mm",
        allowed="[0, inf)",
    )
    level_weight: float = setting(
        0.5,
        "'fissure': mm of lateral reach traded per mm of height difference to the other mouth corner",
        allowed="[0, inf)",
    )
    asymmetry_mm: float = setting(
        8.0,
        "'fissure': a mouth corner may reach at most this much farther out than the other, mm",
        allowed="[0, inf)",
    )
    crease_step_mm: float = setting(1.0, "following a crease outward: step, mm", allowed="(0, inf)")
    crease_band_mm: float = setting(
        2.0, "following a crease outward: search radius of each step, mm", allowed="(0, inf)"
    )
    crease_max_mm: float = setting(
        8.0, "following a crease outward: at most this far, mm", allowed="[0, inf)"
    )
    crease_min_spacings: float = setting(
        0.45,
        "following a crease outward: while at least this many spacings below its neighbours' mean",
        allowed="[0, inf)",
    )
    crease_seat_mm: float = setting(
        5.0,
        "following a crease outward: the start moves onto the crease within this, mm",
        allowed="[0, inf)",
    )
    lip_band_mm: float = setting(
        3.0,
        "the lips' inner edges: rim points within this of the corners' mid-line, mm",
        allowed="(0, inf)",
    )
    lip_gap_mm: float = setting(
        2.0,
        "the lips' inner edges: a step in height along the mid-line at least this wide is the opening, mm",
        allowed="[0, inf)",
    )
    lip_reach_mm: float = setting(
        30.0,
        "the lips' inner edges: the rim is followed this far below the corners' window, mm",
        allowed="[0, inf)",
    )


@dataclass
class MorphConfig:
    """Stage 6: RBF interpolation (paper eq. 2, 3) into intermediate clouds.

    The ``[morph]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load).
    """

    frames: int = setting(
        30,
        "frames written by morph when neither --frames nor --at is given (count)",
        allowed="[2, inf)",
    )
    weights: Literal["normalized", "printed"] = setting(
        "normalized",
        "'printed' is eq. 2 exactly as in the paper (1/k sum), which does not reach the target at t=1",
    )
    h: float = setting(
        0.0,
        "RBF width h of eq. 3, in units of the feature difference (0 = from the data: the median)",
        allowed="[0, inf)",
    )
    stabilize: bool = setting(False, "frames in the source's head frame (no rigid motion)")
    blank_spacings: float = setting(
        1.3,
        "target points with no source point within this many spacings at t=1 join the frames (no blanks)",
        allowed="[0, inf)",
    )
    hidden_spacings: float = setting(
        10.0,
        "a target point that no source point reaches, hidden from the source's sensor by source surface farther than this many spacings, waits in place (with or without the cross-fade)",
        allowed="[0, inf)",
    )
    lift_spacings: float = setting(
        1.0,
        "a target-only point whose start lies farther than this many spacings off the source's surface starts on that surface instead",
        allowed="[0, inf)",
    )
    fade_spacings: float = setting(
        2.0,
        "a source point landing farther than this many spacings from the target at t=1 fades out, target-only points fade in (frames carry an 'opacity' attribute); 0 = no fades",
        allowed="[0, inf)",
    )
    fade_time: float = setting(
        0.25,
        "a fade takes this fraction of the segment: target-only points are fully shown from u = fade_time on, vanishing source points fade over the last fade_time (1 = across the whole segment)",
        allowed="(0, 1]",
    )
    crossfade: bool = setting(
        True,
        "every target point joins the segment (moving backward along its own local motion onto the source) and each point swaps with the other scan's at a time of its own: A -> B at t and B -> A at 1 - t show the same points, and the frame at a keyframe is that keyframe's own points (false: only the target points no source point covers join)",
    )
    dissolve_time: float = setting(
        0.05,
        "crossfade: each point's fade takes this fraction of the segment",
        allowed="(0, 1)",
    )
    all_points: bool = setting(
        False,
        "frame files hold every point of their segment with its opacity (the same points in the same order through a segment, as the viewer and render replay them) instead of only the points each frame shows (morph --all-points)",
    )
    swap_overlap: float = setting(
        0.3,
        "crossfade: each place shows both scans' points for twice this fraction of the segment around its swap time (a smooth random field over the face), so that the two never leave a gap",
        allowed="[0, 0.5)",
    )


@dataclass
class RenderConfig:
    """Stage 7: surfel (splat) rendering (facecloud.render): image size, view, frame rate, look.

    The ``[render]`` table; fields as :class:`PreprocessConfig`'s (documented by their
    :func:`setting`, checked on load).
    """

    width: int = setting(512, "image width, pixels")
    height: int = setting(512, "image height, pixels")
    azimuth: float = setting(0.0, "degrees, positive turns the camera to the face's left")
    elevation: float = setting(0.0, "degrees, positive looks from above")
    roll: float = setting(
        0.0, "degrees, turns the picture counter-clockwise (for data whose up is not -y)"
    )
    fps: int = setting(
        15, "frames per second of animations and of the HTML viewer's playback", allowed="[1, inf)"
    )
    radius_scale: float = setting(
        1.0,
        "factor on each surfel's radius (its mean distance to 6 neighbours), unitless",
        allowed="(0, inf)",
    )
    shading: bool = setting(True, "Lambert + weak highlight; false gives the flat point colours")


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
    """A :class:`Config` from nested tables (any subset of ``dump-config``'s), checked strictly.

    Raises :class:`~facecloud.errors.InputError` for an unknown table or key, a wrong type, a
    value outside its declared range (:func:`setting`) or a broken condition between two
    settings of one table, naming the key and what is allowed.
    """
    return _build(Config, data, "")


def load_config(path: str | Path | None = None) -> Config:
    """The defaults, overridden by the TOML file at ``path`` when given."""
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


def dump_config(config: Config | None = None) -> str:
    """The configuration as TOML text (the defaults when ``config`` is None), each key under its comment."""
    config = config or Config()
    out = [
        "# facecloud settings: every table and key may be left out (the default is used).",
        "# Pass a file with --config FILE. Lengths named *_spacings are multiples of the",
        "# scan's median point spacing; *_mm are millimetres, *_deg degrees.",
    ]
    for section in dataclasses.fields(config):
        table = getattr(config, section.name)
        out += ["", f"[{section.name}]"]
        for f in dataclasses.fields(table):
            allowed = f.metadata.get("allowed")
            rule = f" (allowed: {allowed_text(allowed).removeprefix('in ')})" if allowed else ""
            out.append(f"# {f.metadata['doc']}{rule}")
            out.append(f"{f.name} = {_toml(getattr(table, f.name))}")
    return "\n".join(out) + "\n"


def _toml(value: Any) -> str:
    """One TOML value on one line (tuples as arrays)."""
    if isinstance(value, tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    return tomli_w.dumps({"v": value})[len("v = ") :].rstrip("\n")
