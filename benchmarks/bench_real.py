"""Frames checked against the scans themselves, without ground truth (issues #11 and #12).

Cases: the shared real Kinect v2 captures (``rap3df``): ``subject_1NDPQ4Y`` front -> each
other capture, front/KL9LA8B/5I0DNMN as a 3-keyframe sequence, ``subject_07RI3W42UF``
front -> each pose; and synthetic pairs and a sequence (``facecloud.synthetic``). Every
pair is morphed both ways (A -> B and B -> A). ``--held-out``: instead of the real pairs
from front, 7 pairs between the other captures (``HELD_OUT``), which nothing was chosen on.

Only facecloud's public API makes the frames (``facecloud.io.read``,
``facecloud.pipeline.morph`` / ``prepare`` / ``frame_times``, ``facecloud.render.render`` /
``fit_camera``, ``facecloud.config.Config``, ``facecloud.synthetic``). What the frames are
measured against is computed here: each real keyframe's depth cloud is back-projected by
this script from ``<capture>_depth.png`` + ``<capture>_intrinsics.json`` (pinhole,
``depth_unit_m``); a synthetic keyframe's depth cloud is the virtual scanner's own output.

Definitions (``s`` = the keyframe's raw pixel spacing; frames with a per-point
``opacity`` (or ``alpha``) attribute in [0, 1] count each point by it, a point "shows" at
opacity >= 0.5):

* raw spacing ``s``: median distance from each point of the depth cloud (every valid
  pixel, depth > 0, back-projected) to its nearest other point: an adjacent pixel's
  (2.5 mm on subject_1NDPQ4Y at ~0.9 m, 3.7 mm on subject_07RI3W42UF at ~1.35 m,
  ~1.3 mm on the synthetic scans).
* stray %: share of the frame at t = k (a keyframe time) farther than 3 s from keyframe
  k's depth cloud (nearest depth point); ``off`` = the largest such distance (mm).
  Frames are compared in the keyframe's own frame (morph's frames at t = k are in
  keyframe k's sensor frame).
* coverage %: share of ``prepare(keyframe)``'s points with a shown frame point within
  1 s. ``rawcov``: share of the depth cloud within 1 s of a shown frame point, and
  the same for ``prepare(keyframe)`` (the frame covers the scan as the preprocessed
  keyframe does when the two are equal).
* jump (sequences), at an interior keyframe k: the mean of the two directed mean
  nearest-neighbour distances between the frames at k - 0.02 and k + 0.02, in s.
  Next to it ``motion``: the per-point distance the points travel in that 0.04 of
  time, from inside each segment (mean |x(k-0.02) - x(k-0.04)| over segment k-1's
  points + mean |x(k+0.04) - x(k+0.02)| over segment k's, in s: time is linear within a
  segment); and ``nn0.04``: the same nearest-neighbour distance over 0.04 of time inside
  one segment (k-0.06 vs k-0.02, k+0.02 vs k+0.06, mean), what a jump-free crossing
  of a keyframe would show. Also the point counts at k -/+ 0.02 and the centroid's
  jump (mm), and whether ``--frames 30`` contains every keyframe time.
* identity: ``morph([A, A])`` at t = 0, 0.25, 0.5, 0.75, 1, on the first keyframe of
  every case (``--identity all``: on every keyframe). ``disp``: mean per-point distance
  of the frame at t from the frame at 0 (same points, same order within a segment), in
  s, the largest over t; ``dmax`` the largest single one (mm); ``off``: mean distance of
  the frame's points to A's depth cloud (s), largest over t; colour: mean over points
  of the mean absolute RGB change from the frame at 0 (levels of 255), largest over t,
  and its largest single value; ``extra``: frame points beyond ``prepare(A)``'s.
* speckle: each frame at t = 0, 0.5, 1 rendered (``render``, 512 x 512, the camera that
  ``fit_camera`` gives the keyframe's own scan: A's for t <= 0.5, B's after), and each
  scan rendered with that same camera. On the coverage alpha the face is the alpha >=
  0.5 mask with its enclosed holes filled, eroded by 2 pixels (the antialiased
  silhouette is not a hole); its pixels with alpha below 0.75 (background showing
  through by more than a quarter) form blobs. A blob no wider than 3 raw spacings (no
  pixel of it more than 1.5 s, in pixels at the scan's median depth, from covered
  skin) is speckle: cracks where splats part. Wider blobs are gaps: missing data in a
  scan, tears in a frame. Both per thousand face pixels (per mille). The speckle
  ratio divides a frame's by the scan's (at t = 0.5 the mean of both scans'), the
  scan's floored at 0.1 per mille (#22's 0.01 % of the silhouette), and takes the
  largest of the three. (Scan renders have 0-0.6 per mille, ~0-35 pixels; without a
  floor the ratio of a frame with a few stray pixels over a scan with none is
  infinite. With it, "2x" means at most 0.2 per mille, ~15 pixels, where the scans
  are clean.)
* the two scans at half-way (#23): in the frame at t = 0.5 (every row), the source's points
  moved forward half-way and the target's moved backward half-way, where both show the face
  (a point's nearest of the other scan within ``AGREE_SPACINGS`` = 3 s): their symmetric
  mean distance (s) and colour difference (levels), and the share of points so paired.
  One face from both scans gives the sampling's distance and the captures' own colour
  difference; a mouth that cross-fades (an open smile on a closed one) gives more of both.
  The same over the mouth and the eyes alone (the source's and the target's points within
  0.75 of a feature's width of its centre, from MediaPipe's face mesh on each scan's colour,
  whatever the config: :func:`features`; skipped without the landmarks extra).
* symmetry (#12): the frame at t = 0.5 of A -> B and that of B -> A. Distance: the mean of
  the two directed mean nearest-neighbour distances, in the pair's mean s; colour: the
  same over |RGB difference to the nearest point| (mean of the three channels, levels of
  255). ``rigid``: the distance left after a rigid snap of one onto the other (trimmed
  point-to-point ICP) and that snap's angle (deg): the part of the disagreement that is
  the two rigid estimates. ``floor``: the same distance between the frame at t = 0 of
  A -> B and the frame at t = 1 of B -> A, which both show keyframe A (A's own points;
  with ``[morph] crossfade = false``, B's points landed on A plus A's target-only
  points): what the metric gives for two faithful frames of one surface (0 when both
  hold the same points). With the cross-fade (the default) B -> A is A -> B reversed
  (:meth:`facecloud.segment.Segment.reversed`): every one of these is then 0 to rounding,
  a check that the reversal holds; with ``[morph] crossfade = false`` they compare two
  motions estimated apart.

Targets (the issues): stray <= 0.1 % on every pair, jump <= 0.6 s, identity <= 0.02 s
(colour: unchanged, shown as <= 0.5 levels), speckle <= 2x the scans', symmetry <= 0.5 s
and 5 levels (#12: with colour landmarks on). Times printed are wall times on whatever
the machine is doing; the quality numbers do not depend on them.

Usage::

    .venv/bin/python benchmarks/bench_real.py      # everything: ~100 s of CPU (more wall on a busy machine)
    .venv/bin/python benchmarks/bench_real.py --only 1NDPQ4Y --skip speckle,identity
    .venv/bin/python benchmarks/bench_real.py --pairs "07RI3W42UF front->left" --renders out/
    (--renders also writes *_speckle.png: speckle pixels in red, gaps in blue)
    .venv/bin/python benchmarks/bench_real.py --no-synthetic --json real.json
    .venv/bin/python benchmarks/bench_real.py --suite ten --no-synthetic --skip identity \
        --only 3GXDQET,3OF2MLZ,5HNLC4F,6BPKZTY --renders out/   # the validation part, ~4 min

``--suite ten``: the ten RAP3DF people (``TUNING_SUBJECTS``, ``VALIDATION_SUBJECTS``): every
front <-> capture pair both ways, the sequence front / first / second capture (by name) of
each, and every ordered pair of two people's fronts (``morph`` should refuse them: the table
says which it did not); the summary reports the two parts apart.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from facecloud.cloud import PointCloud
from facecloud.config import Config, load_config
from facecloud.errors import AlignmentError
from facecloud.io import read
from facecloud.pipeline import animate, frame_times, morph, prepare
from facecloud.render import fit_camera, render


def _data_dir() -> Path:
    if "FACECLOUD_DATA" in os.environ:
        return Path(os.environ["FACECLOUD_DATA"])
    here = Path(__file__).resolve()
    # ../shared/data of the repository, or of the folder holding a worktree
    for root in (here.parents[2], here.parents[3]):
        if (root / "shared" / "data").is_dir():
            return root / "shared" / "data"
    return here.parents[2] / "shared" / "data"


DATA = _data_dir()
CONFIG = Config()
"""the configuration every morph and prepare runs with (``--config``)"""
STRAY_SPACINGS = 3.0
COVER_SPACINGS = 1.0
JUMP_DT = 0.02
IDENTITY_TS = (0.0, 0.25, 0.5, 0.75, 1.0)
RENDER_SIZE = 512
SPECKLE_ALPHA = 0.75
SPECKLE_ERODE = 2
SPECKLE_WIDTH = 1.5  # raw spacings: wider blobs are gaps, not speckle
SPECKLE_FLOOR = 0.1  # per mille: #22's floor, 0.01 % of the silhouette
AGREE_SPACINGS = 3.0  # two_scans: a point's partner of the other scan lies within this
FEATURE_CACHE: dict = {}  # keyframe name -> its colour landmarks (features)
TARGETS = {
    "stray%": 0.1,
    "jump": 0.6,
    "identity": 0.02,
    "identity_colour": 0.5,
    "speckle_ratio": 2.0,
    "sym": 0.5,
    "sym_colour": 5.0,
}
REAL = {
    "subject_1NDPQ4Y": {
        "pairs": [("front", c) for c in ("0Z4ARAV", "5I0DNMN", "KL9LA8B", "PKHOTG9")],
        "sequences": [("front", "KL9LA8B", "5I0DNMN")],
    },
    "subject_07RI3W42UF": {
        "pairs": [("front", p) for p in ("up", "down", "left", "right", "burned")],
        "sequences": [],
    },
}
HELD_OUT = {
    # pairs between the captures other than front (``--held-out``): nothing was chosen on them
    "subject_1NDPQ4Y": [
        ("0Z4ARAV", "5I0DNMN"),
        ("KL9LA8B", "PKHOTG9"),
        ("0Z4ARAV", "KL9LA8B"),
        ("5I0DNMN", "PKHOTG9"),
    ],
    "subject_07RI3W42UF": [("up", "down"), ("down", "left"), ("up", "right")],
}
# The ten shared RAP3DF people in two parts. Nothing is chosen or tuned on VALIDATION: it is
# run to report, and its frames are rendered and looked at before a change is called better.
TUNING_SUBJECTS = (
    "subject_1NDPQ4Y",
    "subject_07RI3W42UF",
    "subject_0SZZJUV",
    "subject_1F6XI0Y",
    "subject_2S1OM9A",
    "subject_2XUNTVA",
)
VALIDATION_SUBJECTS = (
    "subject_3GXDQET",
    "subject_3OF2MLZ",
    "subject_5HNLC4F",
    "subject_6BPKZTY",
)
SYNTHETIC_PAIRS = [("neutral", "smile", 11), ("neutral", "jaw_open", 12)]
SYNTHETIC_SEQUENCES = [(("neutral", "smile", "jaw_open"), 13)]


# -- keyframes and what they are measured against ----------------------------------------


@dataclass
class Keyframe:
    """A morph input and, computed here, the depth cloud it is measured against."""

    name: str
    cloud: PointCloud  # what morph gets
    depth_xyz: np.ndarray  # (m, 3) the depth cloud, mm, the keyframe's sensor frame
    depth_rgb: np.ndarray | None  # (m, 3) in [0, 1]
    spacing: float  # raw pixel spacing s, mm
    tree: cKDTree = field(init=False)

    def __post_init__(self) -> None:
        self.tree = cKDTree(self.depth_xyz)


def raw_spacing(xyz: np.ndarray) -> float:
    """Median distance from each depth-cloud point to its nearest other point (mm).

    On a range image that neighbour is an adjacent pixel's point. (The median over
    all adjacent valid pixel pairs is not used: on the rap3df captures, whose depth
    comes in 4 mm steps, about half of those pairs straddle a step, and that median
    falls by chance at 2.5 or at 4.7 mm on captures of the same person.)
    """
    d, _ = cKDTree(xyz).query(xyz, k=2, workers=-1)
    return float(np.median(d[:, 1]))


def back_project(depth_png: Path) -> tuple[np.ndarray, np.ndarray | None, float]:
    """(xyz mm, rgb in [0, 1] or None, raw spacing) of a range image, from its files alone."""
    import imageio.v3 as iio

    stem = depth_png.name.removesuffix("depth.png")
    intr = json.loads((depth_png.parent / f"{stem}intrinsics.json").read_text())
    depth = np.asarray(iio.imread(depth_png)).astype(np.float64)
    z = depth * float(intr.get("depth_unit_m", 0.001)) * 1000.0
    rows, cols = np.nonzero(z > 0)
    zv = z[rows, cols]
    xyz = np.column_stack(
        [(cols - intr["cx"]) * zv / intr["fx"], (rows - intr["cy"]) * zv / intr["fy"], zv]
    )
    rgb = None
    color = depth_png.parent / f"{stem}color.png"
    if color.exists():
        rgb = np.asarray(iio.imread(color))[rows, cols, :3].astype(np.float64) / 255.0
    return xyz, rgb, raw_spacing(xyz)


def real_keyframe(subject: str, capture: str) -> Keyframe:
    path = DATA / "rap3df" / subject / f"{capture}_depth.png"
    xyz, rgb, s = back_project(path)
    return Keyframe(f"{subject.removeprefix('subject_')} {capture}", read(path), xyz, rgb, s)


def synthetic_keyframes(expressions: tuple[str, ...], seed: int) -> list[Keyframe]:
    from facecloud.synthetic import scan_sequence

    clouds, _ = scan_sequence(list(expressions), head_motion=(10.0, 20.0), rng=seed)
    out = []
    for e, c in zip(expressions, clouds, strict=True):
        s = raw_spacing(c.xyz)
        out.append(Keyframe(f"synthetic-s{seed} {e}", c, c.xyz.copy(), c.colors, s))
    return out


# -- measurements -----------------------------------------------------------------------


def shown(frame: PointCloud) -> np.ndarray:
    """(n,) weight of each frame point: its opacity when the frame carries one, else 1."""
    for key in ("opacity", "alpha"):
        if key in frame.attributes:
            return np.clip(np.asarray(frame.attributes[key], dtype=np.float64).reshape(-1), 0, 1)
    return np.ones(len(frame))


def wmean(x: np.ndarray, w: np.ndarray) -> float:
    return float(np.sum(x * w) / max(np.sum(w), 1e-300))


def stray(frame: PointCloud, key: Keyframe) -> dict:
    d, _ = key.tree.query(frame.xyz, workers=-1)
    w = shown(frame)
    far = d > STRAY_SPACINGS * key.spacing
    return {
        "stray%": 100.0 * wmean(far, w),
        "off_max_mm": float(d[w > 0].max()) if (w > 0).any() else 0.0,
        "n": len(frame),
    }


def coverage(frame: PointCloud, key: Keyframe, prepared: PointCloud) -> dict:
    pts = frame.xyz[shown(frame) >= 0.5]
    if len(pts) == 0:
        return {"cov%": 0.0, "rawcov%": 0.0, "rawcov_prep%": float("nan")}
    r = COVER_SPACINGS * key.spacing
    d_prep, _ = cKDTree(pts).query(prepared.xyz, workers=-1)
    d_raw, _ = cKDTree(pts).query(key.depth_xyz, workers=-1)
    d_raw_prep, _ = cKDTree(prepared.xyz).query(key.depth_xyz, workers=-1)
    return {
        "cov%": 100.0 * float(np.mean(d_prep <= r)),
        "rawcov%": 100.0 * float(np.mean(d_raw <= r)),
        "rawcov_prep%": 100.0 * float(np.mean(d_raw_prep <= r)),
    }


def nn_both(a: PointCloud, b: PointCloud) -> tuple[float, float]:
    """Symmetric nearest-neighbour distance (mean of the two directed means, opacity-weighted)
    and the same for the colours (mean absolute RGB difference to the nearest point, levels)."""
    wa, wb = shown(a), shown(b)
    da, ia = cKDTree(b.xyz).query(a.xyz, workers=-1)
    db, ib = cKDTree(a.xyz).query(b.xyz, workers=-1)
    dist = 0.5 * (wmean(da, wa) + wmean(db, wb))
    col = float("nan")
    if a.colors is not None and b.colors is not None:
        ca = np.abs(a.colors - b.colors[ia]).mean(axis=1) * 255.0
        cb = np.abs(b.colors - a.colors[ib]).mean(axis=1) * 255.0
        col = 0.5 * (wmean(ca, wa) + wmean(cb, wb))
    return dist, col


def rigid_snap(a: np.ndarray, b: np.ndarray, iterations: int = 15) -> tuple[np.ndarray, float]:
    """Trimmed point-to-point ICP of ``b`` onto ``a`` from identity: (moved b, angle deg)."""
    tree = cKDTree(a)
    R, t = np.eye(3), np.zeros(3)
    for _ in range(iterations):
        moved = b @ R.T + t
        d, j = tree.query(moved, workers=-1)
        ok = d <= np.quantile(d, 0.9)
        p, q = moved[ok], a[j[ok]]
        cp, cq = p.mean(0), q.mean(0)
        U, _, Vt = np.linalg.svd((p - cp).T @ (q - cq))
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(Vt.T @ U.T))])
        dR = Vt.T @ D @ U.T
        R, t = dR @ R, dR @ t + cq - dR @ cp
    angle = float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))
    return b @ R.T + t, angle


def speckle_masks(image_rgba: np.ndarray, spacing_px: float) -> tuple[np.ndarray, ...]:
    """(face, speckle, gaps) boolean masks of an RGBA render (see the module's definitions).

    Under-covered face pixels (alpha < SPECKLE_ALPHA) that are narrow (no pixel of the
    blob farther than SPECKLE_WIDTH raw spacings from covered skin) are speckle; wider
    blobs are gaps (holes in the data, tears).
    """
    alpha = image_rgba[..., 3].astype(np.float64) / 255.0
    face = ndimage.binary_fill_holes(alpha >= 0.5)
    face = ndimage.binary_erosion(face, iterations=SPECKLE_ERODE)
    holes = face & (alpha < SPECKLE_ALPHA)
    labels, n = ndimage.label(holes)
    if n == 0:
        return face, holes, holes
    depth = ndimage.distance_transform_edt(holes)
    widest = np.asarray(ndimage.maximum(depth, labels, np.arange(1, n + 1)))
    wide = np.concatenate([[False], widest > SPECKLE_WIDTH * spacing_px])[labels]
    return face, holes & ~wide, wide


def per_mille(mask: np.ndarray, face: np.ndarray) -> float:
    return 1000.0 * float(mask.sum()) / max(int(face.sum()), 1)


class Renders:
    """Scan and frame renders with a keyframe's own camera; PNGs kept in ``out`` if given."""

    def __init__(self, out: Path | None) -> None:
        self.out = out
        self.scan_cache: dict[str, tuple[float, float]] = {}
        if out:
            out.mkdir(parents=True, exist_ok=True)

    def _render(self, cloud: PointCloud, key: Keyframe, label: str) -> tuple[float, float]:
        """(speckle, gaps) per mille of a render of ``cloud`` with ``key``'s camera."""
        cam = fit_camera(key.cloud, width=RENDER_SIZE, height=RENDER_SIZE)
        T = np.linalg.inv(cam.T_cloud_camera)
        z = float(np.median(key.cloud.xyz @ T[2, :3] + T[2, 3]))
        spacing_px = key.spacing * cam.fx / z
        image = render(cloud, cam, return_alpha=True)
        face, speck, gaps = speckle_masks(image, spacing_px)
        if self.out:
            import imageio.v3 as iio

            name = label.replace(" ", "_").replace("->", "-").replace("/", "-")
            iio.imwrite(self.out / f"{name}.png", image[..., :3])
            marked = image[..., :3].copy()
            marked[speck] = (255, 0, 0)
            marked[gaps] = (0, 0, 255)
            iio.imwrite(self.out / f"{name}_speckle.png", marked)
        return per_mille(speck, face), per_mille(gaps, face)

    def scan(self, key: Keyframe) -> tuple[float, float]:
        if key.name not in self.scan_cache:
            self.scan_cache[key.name] = self._render(key.cloud, key, f"scan {key.name}")
        return self.scan_cache[key.name]

    def frame(self, frame: PointCloud, key: Keyframe, label: str) -> tuple[float, float]:
        return self._render(frame, key, label)


# -- cases ------------------------------------------------------------------------------


class Prepared:
    """``prepare(keyframe)`` once per keyframe (the preprocessed keyframe of ``coverage``)."""

    def __init__(self, seed: int) -> None:
        self.seed = seed
        self.cache: dict[str, PointCloud] = {}

    def __call__(self, key: Keyframe) -> PointCloud:
        if key.name not in self.cache:
            self.cache[key.name] = prepare(key.cloud, CONFIG, np.random.default_rng(self.seed))[0]
        return self.cache[key.name]


def at_keyframe(frame: PointCloud, key: Keyframe, prepared: Prepared) -> dict:
    return stray(frame, key) | coverage(frame, key, prepared(key))


def run_direction(
    a: Keyframe, b: Keyframe, args, prepared, renders
) -> tuple[dict, tuple[PointCloud, PointCloud, PointCloud]]:
    """A -> B at t = 0, 0.5, 1: strays and coverage at both ends, speckle; the three frames."""
    t0 = time.perf_counter()
    animation = animate([a.cloud, b.cloud], CONFIG, rng=args.seed)
    f0, half, f1 = (animation.frame(t) for t in (0.0, 0.5, 1.0))
    row = {"time_s": time.perf_counter() - t0, "n_source": animation.segments[0].n_source}
    row["t0"] = at_keyframe(f0, a, prepared)
    row["t1"] = at_keyframe(f1, b, prepared)
    if renders is not None:
        label = f"{a.name}->{b.name}"
        scans = (renders.scan(a), renders.scan(b))
        shots = {
            "t0": renders.frame(f0, a, f"{label} t0"),
            "t0.5": renders.frame(half, a, f"{label} t0.5"),
            "t1": renders.frame(f1, b, f"{label} t1"),
        }
        for i, what in enumerate(("speckle", "gaps")):
            row[what] = {"scan_a": scans[0][i], "scan_b": scans[1][i]}
            row[what] |= {k: v[i] for k, v in shots.items()}
        sp = row["speckle"]
        ref = {"t0": sp["scan_a"], "t0.5": 0.5 * (sp["scan_a"] + sp["scan_b"]), "t1": sp["scan_b"]}
        sp["ratio_max"] = max(sp[k] / max(v, SPECKLE_FLOOR) for k, v in ref.items())
    return row, (f0, half, f1)


def symmetry(fwd: PointCloud, bwd: PointCloud, spacing: float) -> dict:
    dist, col = nn_both(fwd, bwd)
    moved, angle = rigid_snap(fwd.xyz, bwd.xyz)
    rigid, _ = nn_both(fwd.replace(colors=None), bwd.replace(xyz=moved, colors=None))
    return {
        "sym": dist / spacing,
        "sym_colour": col,
        "sym_rigid": rigid / spacing,
        "snap_deg": angle,
    }


def two_scans(
    half: PointCloud, n_source: int, spacing: float, masks: tuple[np.ndarray, np.ndarray] | None
) -> dict:
    """The two scans' points in one half-way frame (every row, shown or not): the source's
    moved forward half-way, the target's backward. Where both show the face (a point's
    nearest of the other scan within ``AGREE_SPACINGS``), the symmetric mean distance
    (in ``spacing``) and colour difference (levels) between them, and the share of points
    that have a partner: one face from both scans, or two (a mouth that cross-fades).
    ``masks``: (source rows, target rows) of the mouth and eyes (:func:`features`): the
    same over those rows (partners from every row) as ``feat``, ``feat_colour``."""
    parts = (np.arange(n_source), np.arange(n_source, len(half)))
    two, two_colour, paired = _agree(half, parts, None, spacing)
    out = {"two": two, "two_colour": two_colour, "two_paired": paired}
    feat = (float("nan"),) * 2 if masks is None else _agree(half, parts, masks, spacing)[:2]
    return out | {"feat": feat[0], "feat_colour": feat[1]}


def _agree(half: PointCloud, parts, keep, spacing: float) -> tuple[float, float, float]:
    """(distance in ``spacing``, colour levels, share paired) of :func:`two_scans`, each the
    mean of the two directions; ``keep``: (source, target) row masks of the points asked."""
    dist, colour, paired = [], [], []
    for side, (mine, other) in enumerate((parts, parts[::-1])):
        if keep is not None:
            mine = mine[keep[side]]
        d, j = cKDTree(half.xyz[other]).query(half.xyz[mine], workers=-1)
        near = d <= AGREE_SPACINGS * spacing
        paired.append(float(np.mean(near)))
        dist.append(float(np.mean(d[near])) / spacing)
        if half.colors is not None:
            c = half.colors
            colour.append(
                float(np.mean(np.abs(c[mine][near] - c[other][j[near]]).mean(axis=1))) * 255.0
            )
    return (
        float(np.mean(dist)),
        float(np.mean(colour)) if colour else float("nan"),
        float(np.mean(paired)),
    )


FEATURES = {
    "mouth": ("mouth_left", "mouth_right", "lip_upper_inner", "lip_lower_inner"),
    "eye right": ("eye_right_outer", "eye_right_inner"),
    "eye left": ("eye_left_inner", "eye_left_outer"),
}


def features(key: Keyframe, xyz: np.ndarray, cache: dict) -> np.ndarray | None:
    """(n,) bool: the points ``xyz`` (the keyframe's prepared points, its frame) within
    0.75 of a feature's width of its centre, for the mouth and the eyes (FEATURES), from
    MediaPipe's face mesh on the keyframe's colour (whatever the config; the landmarks
    extra); None without a face found."""
    from facecloud.config import LandmarkConfig
    from facecloud.local.colour import available, detect_colour_landmarks

    if key.name not in cache:
        marks = None
        if available() and key.cloud.colors is not None:
            marks = detect_colour_landmarks(key.cloud, LandmarkConfig(colour="on"))
        cache[key.name] = marks
    marks = cache[key.name]
    if marks is None:
        return None
    keep = np.zeros(len(xyz), bool)
    for names in FEATURES.values():
        if not all(n in marks for n in names[:2]):
            continue
        pts = np.array([marks[n] for n in names if n in marks])
        width = np.linalg.norm(np.asarray(marks[names[0]]) - np.asarray(marks[names[1]]))
        keep |= np.linalg.norm(xyz - pts.mean(axis=0), axis=1) <= 0.75 * width
    return keep if keep.any() else None


def run_pair(a: Keyframe, b: Keyframe, args, prepared, renders) -> dict:
    row = {"pair": f"{a.name}->{b.name.split()[-1]}", "spacing_a": a.spacing}
    row["spacing_b"] = b.spacing
    row["n_a"], row["n_b"] = len(a.cloud), len(b.cloud)
    row["fwd"], ab = run_direction(a, b, args, prepared, renders)
    row["bwd"], ba = run_direction(b, a, args, prepared, renders)
    if "symmetry" not in args.skip:
        row |= symmetry(ab[1], ba[1], 0.5 * (a.spacing + b.spacing))
        n = row["fwd"]["n_source"]
        masks = features(a, ab[0].xyz[:n], FEATURE_CACHE), features(b, ab[2].xyz[n:], FEATURE_CACHE)
        masks = None if masks[0] is None or masks[1] is None else masks
        row |= two_scans(ab[1], n, 0.5 * (a.spacing + b.spacing), masks)
        # the metric's floor: A -> B at t=0 and B -> A at t=1 both show keyframe A
        floor, floor_colour = nn_both(ab[0], ba[2])
        row |= {"sym_floor": floor / a.spacing, "sym_floor_colour": floor_colour}
    return row


def run_sequence(keys: list[Keyframe], args, prepared) -> dict:
    """Strays at every keyframe time, the jump at every interior one."""
    K = len(keys)
    steps = (-3, -2, -1, 0, 1, 2, 3)
    times = sorted(
        {float(k) for k in range(K)} | {k + i * JUMP_DT for k in range(1, K - 1) for i in steps}
    )
    t0 = time.perf_counter()
    frames = morph([k.cloud for k in keys], times, CONFIG, rng=args.seed)
    frames = dict(zip(times, frames, strict=True))
    row = {
        "sequence": "/".join(k.name if i == 0 else k.name.split()[-1] for i, k in enumerate(keys))
    }
    row["time_s"] = time.perf_counter() - t0
    for k in range(K):
        row[f"t{k}"] = at_keyframe(frames[float(k)], keys[k], prepared)
    for k in range(1, K - 1):
        row[f"jump{k}"] = jump(lambda i, k=k: frames[k + i * JUMP_DT], keys[k].spacing)
    grid = frame_times(K, 30)
    row["frames30_has_keyframes"] = bool(all(np.isclose(grid, k).any() for k in range(K)))
    return row


def jump(at, spacing: float) -> dict:
    """The keyframe crossing at ``at(0)``; ``at(i)`` is the frame i * JUMP_DT after it."""
    before, after = at(-1), at(1)
    dist, _ = nn_both(before, after)
    prev = np.linalg.norm(at(-1).xyz - at(-2).xyz, axis=1)  # same segment, same points
    nxt = np.linalg.norm(at(2).xyz - at(1).xyz, axis=1)
    inside = 0.5 * (nn_both(at(-3), at(-1))[0] + nn_both(at(1), at(3))[0])
    return {
        "jump": dist / spacing,
        "motion": (wmean(prev, shown(at(-1))) + wmean(nxt, shown(at(1)))) / spacing,
        "nn0.04": inside / spacing,
        "n_before": len(before),
        "n_at": len(at(0)),
        "n_after": len(after),
        "centroid_jump_mm": float(np.linalg.norm(after.xyz.mean(0) - before.xyz.mean(0))),
    }


def run_identity(a: Keyframe, args, prepared) -> dict:
    """``morph([A, A])``: how far points and colours move from the frame at t = 0 and from A."""
    t0 = time.perf_counter()
    frames = morph([a.cloud, a.cloud], list(IDENTITY_TS), CONFIG, rng=args.seed)
    row = {"scan": a.name, "time_s": time.perf_counter() - t0}
    first = frames[0]
    disp, dmax, off, col, cmax = [], [], [], [], []
    for f in frames:
        d = np.linalg.norm(f.xyz - first.xyz, axis=1)
        disp.append(float(d.mean()) / a.spacing)
        dmax.append(float(d.max()))
        off.append(float(a.tree.query(f.xyz, workers=-1)[0].mean()) / a.spacing)
        if f.colors is not None:
            c = np.abs(f.colors - first.colors).mean(axis=1) * 255.0
            col.append(float(c.mean()))
            cmax.append(float(c.max()))
    row |= {"disp": max(disp), "dmax_mm": max(dmax), "off": max(off), "off_t0": off[0]}
    row |= {"colour": max(col, default=float("nan")), "colour_max": max(cmax, default=float("nan"))}
    if a.depth_rgb is not None and first.colors is not None:
        _, j = a.tree.query(first.xyz, workers=-1)
        row["colour_t0_vs_scan"] = float(np.abs(first.colors - a.depth_rgb[j]).mean() * 255.0)
    row["extra"] = len(first) - len(prepared(a))
    row["per_t"] = {
        f"{t:g}": {"disp": d, "colour": c}
        for t, d, c in zip(IDENTITY_TS, disp, col or [float("nan")] * len(disp), strict=True)
    }
    return row


# -- the suite --------------------------------------------------------------------------


def cases(args) -> tuple[list, list, list]:
    """(pairs, sequences, identity scans) as Keyframe tuples, filtered by --only / --pairs."""
    cache: dict[tuple, Keyframe] = {}

    def real(subject: str, capture: str) -> Keyframe:
        if (subject, capture) not in cache:
            cache[subject, capture] = real_keyframe(subject, capture)
        return cache[subject, capture]

    def wanted(name: str) -> bool:
        if args.pairs:
            return name in args.pairs
        return not args.only or any(o in name for o in args.only)

    pairs, seqs = [], []
    if not args.no_real and args.suite == "ten":
        for subject in (*TUNING_SUBJECTS, *VALIDATION_SUBJECTS):
            if not (DATA / "rap3df" / subject).is_dir():
                print(f"# {subject}: not found under {DATA / 'rap3df'}, skipped", flush=True)
                continue
            short = subject.removeprefix("subject_")
            others = ten_captures(subject)
            for c in others:
                if wanted(f"{short} front->{c}"):
                    pairs.append((real(subject, "front"), real(subject, c)))
            if len(others) >= 2 and wanted(f"{short} front/{others[0]}/{others[1]}"):
                seqs.append([real(subject, c) for c in ("front", others[0], others[1])])
    elif not args.no_real:
        for subject, spec in REAL.items():
            if not (DATA / "rap3df" / subject).is_dir():
                print(f"# {subject}: not found under {DATA / 'rap3df'}, skipped", flush=True)
                continue
            short = subject.removeprefix("subject_")
            for a, b in HELD_OUT[subject] if args.held_out else spec["pairs"]:
                if wanted(f"{short} {a}->{b}"):
                    pairs.append((real(subject, a), real(subject, b)))
            for s in [] if args.held_out else spec["sequences"]:
                if wanted(f"{short} {'/'.join(s)}"):
                    seqs.append([real(subject, c) for c in s])
    if not args.no_synthetic:
        for a, b, seed in SYNTHETIC_PAIRS:
            if wanted(f"synthetic-s{seed} {a}->{b}"):
                pairs.append(tuple(synthetic_keyframes((a, b), seed)))
        for exprs, seed in SYNTHETIC_SEQUENCES:
            if wanted(f"synthetic-s{seed} {'/'.join(exprs)}"):
                seqs.append(synthetic_keyframes(exprs, seed))
    scans: dict[str, Keyframe] = {}
    for group in [*pairs, *seqs]:
        for k in group if args.identity == "all" else group[:1]:
            scans.setdefault(k.name, k)
    return pairs, seqs, list(scans.values())


def ten_captures(subject: str) -> list[str]:
    """A subject's captures other than ``front``, sorted by name (``--suite ten``)."""
    names = (
        p.name.removesuffix("_depth.png") for p in (DATA / "rap3df" / subject).glob("*_depth.png")
    )
    return sorted(n for n in names if n != "front")


def different_people(args) -> list[tuple[str, str]]:
    """Every ordered pair of two people's fronts (``--suite ten``), filtered by --only."""
    subjects = [
        s for s in (*TUNING_SUBJECTS, *VALIDATION_SUBJECTS) if (DATA / "rap3df" / s).is_dir()
    ]
    subjects = [s for s in subjects if not args.only or any(o in s for o in args.only)]
    return [(a, b) for a in subjects for b in subjects if a != b]


def part_of(name: str) -> str:
    """'synthetic', 'tuning', 'validation' (the ten-subject suite's parts) or 'real'."""
    if name.startswith("synthetic"):
        return "synthetic"
    subject = "subject_" + name.split()[0]
    if subject in VALIDATION_SUBJECTS:
        return "validation"
    if subject in TUNING_SUBJECTS:
        return "tuning"
    return "real"


def fmt(x: float, digits: int = 2) -> str:
    return "-" if x is None or (isinstance(x, float) and np.isnan(x)) else f"{x:.{digits}f}"


def run_different(args) -> list[dict]:
    """``morph`` of every ordered pair of two people's fronts: refused (AlignmentError) or not."""
    rows = []
    for a, b in different_people(args):
        t0 = time.perf_counter()
        ka, kb = real_keyframe(a, "front"), real_keyframe(b, "front")
        row = {"pair": f"{a.removeprefix('subject_')}->{b.removeprefix('subject_')}"}
        pa, pb = part_of(ka.name), part_of(kb.name)
        row["part"] = pa if pa == pb else "mixed"
        try:
            morph([ka.cloud, kb.cloud], [0.5], CONFIG, rng=args.seed)
            row["refused"], row["why"] = False, ""
        except AlignmentError as exc:
            row["refused"], row["why"] = True, str(exc)
        row["time_s"] = time.perf_counter() - t0
        print(
            f"# different people {row['pair']}: {'refused' if row['refused'] else 'ACCEPTED'}",
            flush=True,
        )
        rows.append(row)
    return rows


def print_different(rows: list[dict]) -> None:
    print("\n## Different people's fronts (should be refused)\n")
    print("| part | pairs | refused | accepted (the pairs) |")
    print("|---|---|---|---|")
    for part in ("tuning", "validation", "mixed"):
        g = [r for r in rows if r["part"] == part]
        if g:
            acc = [r["pair"] for r in g if not r["refused"]]
            print(f"| {part} | {len(g)} | {len(g) - len(acc)} | {', '.join(acc) or '-'} |")


def print_pairs(rows: list[dict]) -> None:
    print("\n## Keyframe times, pairs (each way)\n")
    print(
        "| pair | way | pts a/b | stray% t=0 | stray% t=1 | off max mm t=0/t=1 | cov% t=0/t=1 "
        "| rawcov% frame/prep t=0 | speckle per mille t=0/0.5/1 (scans a/b) | ratio "
        "| gaps per mille t=0/0.5/1 (scans a/b) |"
    )
    print("|---|---|---|---|---|---|---|---|---|---|---|")

    def shots(d: dict | None) -> str:
        if d is None:
            return "-"
        return f"{d['t0']:.1f} / {d['t0.5']:.1f} / {d['t1']:.1f} ({d['scan_a']:.1f} / {d['scan_b']:.1f})"

    for r in rows:
        for way in ("fwd", "bwd"):
            d = r[way]
            sp = d.get("speckle")
            ratio = "-" if sp is None else f"{sp['ratio_max']:.1f}x"
            print(
                f"| {r['pair']} | {'A->B' if way == 'fwd' else 'B->A'} | {d['t0']['n']}/{d['t1']['n']} "
                f"| {d['t0']['stray%']:.2f} | {d['t1']['stray%']:.2f} "
                f"| {d['t0']['off_max_mm']:.1f} / {d['t1']['off_max_mm']:.1f} "
                f"| {d['t0']['cov%']:.1f} / {d['t1']['cov%']:.1f} "
                f"| {d['t0']['rawcov%']:.1f} / {d['t0']['rawcov_prep%']:.1f} | {shots(sp)} | {ratio} "
                f"| {shots(d.get('gaps'))} |"
            )
    if any("sym" in r for r in rows):
        print("\n## Half-way frames of A->B and B->A (#12)\n")
        print(
            "| pair | s mm a/b | distance (s) | colour (levels) | after rigid snap (s) | snap (deg) "
            "| floor: keyframe A both ways (s) | floor colour (levels) "
            "| two scans: distance (s) | colour (levels) | paired | mouth, eyes: distance (s) "
            "| colour (levels) |"
        )
        print("|---|---|---|---|---|---|---|---|---|---|---|---|---|")
        for r in rows:
            if "sym" in r:
                print(
                    f"| {r['pair']} | {r['spacing_a']:.2f}/{r['spacing_b']:.2f} | {r['sym']:.2f} "
                    f"| {fmt(r['sym_colour'], 1)} | {r['sym_rigid']:.2f} | {r['snap_deg']:.2f} "
                    f"| {r['sym_floor']:.2f} | {fmt(r['sym_floor_colour'], 1)} "
                    f"| {r['two']:.2f} | {fmt(r['two_colour'], 1)} | {r['two_paired']:.2f} "
                    f"| {fmt(r['feat'])} | {fmt(r['feat_colour'], 1)} |"
                )


def print_sequences(rows: list[dict]) -> None:
    print("\n## Sequences: keyframe times and interior keyframes\n")
    print(
        "| sequence | stray% per keyframe | cov% per keyframe | jump (s) | motion (s) "
        "| nn0.04 (s) | points k-/k/k+ | centroid jump mm | --frames 30 has keyframes |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        K = sum(1 for k in r if k.startswith("t") and k[1:].isdigit())
        for k in range(1, K - 1):
            j = r[f"jump{k}"]
            print(
                f"| {r['sequence']} (k={k}) | "
                + " / ".join(f"{r[f't{i}']['stray%']:.2f}" for i in range(K))
                + " | "
                + " / ".join(f"{r[f't{i}']['cov%']:.1f}" for i in range(K))
                + f" | {j['jump']:.2f} | {j['motion']:.2f} | {j['nn0.04']:.2f} "
                f"| {j['n_before']}/{j['n_at']}/{j['n_after']} | {j['centroid_jump_mm']:.2f} "
                f"| {'yes' if r['frames30_has_keyframes'] else 'no'} |"
            )


def print_identity(rows: list[dict]) -> None:
    print("\n## Identity: morph [A, A]\n")
    print(
        "| scan | disp (s) | max mm | off A (s) | colour (levels) | colour max | frame t=0 vs scan colour | extra points |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['scan']} | {r['disp']:.3f} | {r['dmax_mm']:.2f} | {r['off']:.3f} "
            f"| {fmt(r['colour'])} | {fmt(r['colour_max'], 1)} "
            f"| {fmt(r.get('colour_t0_vs_scan', float('nan')))} | {r['extra']} |"
        )


def summary(pairs: list[dict], seqs: list[dict], ident: list[dict]) -> dict:
    """Per group (real, synthetic): each metric's mean and worst, with its target."""

    group = part_of
    vals: dict[str, dict[str, list[float]]] = {}

    def add(g: str, key: str, v: float) -> None:
        if v is not None and not (isinstance(v, float) and np.isnan(v)):
            vals.setdefault(g, {}).setdefault(key, []).append(float(v))

    for r in pairs:
        g = group(r["pair"])
        for way in ("fwd", "bwd"):
            add(g, "stray% t=0", r[way]["t0"]["stray%"])
            add(g, "stray% t=1", r[way]["t1"]["stray%"])
            add(g, "cov% (keyframe times)", r[way]["t0"]["cov%"])
            add(g, "cov% (keyframe times)", r[way]["t1"]["cov%"])
            if "speckle" in r[way]:
                add(g, "speckle ratio", r[way]["speckle"]["ratio_max"])
                for t in ("t0", "t0.5", "t1"):
                    add(g, "speckle per mille (frames)", r[way]["speckle"][t])
                    add(g, "gaps per mille (frames)", r[way]["gaps"][t])
                for k in ("scan_a", "scan_b"):
                    add(g, "speckle per mille (scans)", r[way]["speckle"][k])
                    add(g, "gaps per mille (scans)", r[way]["gaps"][k])
        if "sym" in r:
            add(g, "symmetry (s)", r["sym"])
            add(g, "symmetry colour (levels)", r["sym_colour"])
            add(g, "symmetry after rigid snap (s)", r["sym_rigid"])
            add(g, "symmetry floor: keyframe A both ways (s)", r["sym_floor"])
            add(g, "symmetry floor colour (levels)", r["sym_floor_colour"])
            add(g, "half-way, the two scans: distance (s)", r["two"])
            add(g, "half-way, the two scans: colour (levels)", r["two_colour"])
            add(g, "half-way, the two scans: share paired", r["two_paired"])
            if np.isfinite(r["feat"]):
                add(g, "half-way, the two scans, mouth and eyes: distance (s)", r["feat"])
                add(g, "half-way, the two scans, mouth and eyes: colour (levels)", r["feat_colour"])
    for r in seqs:
        g = group(r["sequence"])
        K = sum(1 for k in r if k.startswith("t") and k[1:].isdigit())
        add(g, "stray% t=0", r["t0"]["stray%"])
        for k in range(1, K):
            add(g, "stray% t=1", r[f"t{k}"]["stray%"])  # any later keyframe
        for k in range(K):
            add(g, "cov% (keyframe times)", r[f"t{k}"]["cov%"])
        for k in range(1, K - 1):
            add(g, "jump (s)", r[f"jump{k}"]["jump"])
            add(g, "jump: motion (s)", r[f"jump{k}"]["motion"])
            add(g, "jump: nn0.04 (s)", r[f"jump{k}"]["nn0.04"])
    for r in ident:
        g = group(r["scan"])
        add(g, "identity disp (s)", r["disp"])
        add(g, "identity colour (levels)", r["colour"])
    target = {
        "stray% t=0": TARGETS["stray%"],
        "stray% t=1": TARGETS["stray%"],
        "jump (s)": TARGETS["jump"],
        "identity disp (s)": TARGETS["identity"],
        "identity colour (levels)": TARGETS["identity_colour"],
        "speckle ratio": TARGETS["speckle_ratio"],
        "symmetry (s)": TARGETS["sym"],
        "symmetry colour (levels)": TARGETS["sym_colour"],
    }
    worst_is_min = {"cov% (keyframe times)", "half-way, the two scans: share paired"}
    out = {}
    for g, d in vals.items():
        for key, v in d.items():
            worst = min(v) if key in worst_is_min else max(v)
            out.setdefault(key, {"target": target.get(key)})[g] = {
                "mean": float(np.mean(v)),
                "worst": float(worst),
                "n": len(v),
            }
    return out


def print_summary(summ: dict) -> None:
    groups = [
        g
        for g in ("real", "tuning", "validation", "synthetic")
        if any(g in d for d in summ.values())
    ]
    real = [g for g in groups if g != "synthetic"]
    if not groups:
        return
    print("\n## Means against the targets\n")
    print(
        "| metric | "
        + " | ".join(f"{g} mean | {g} worst" for g in groups)
        + " | target | "
        + " | ".join(f"{g} met" for g in real)
        + " |"
    )
    print("|---|" + "---|---|" * len(groups) + "---|" + "---|" * len(real))
    for key, d in summ.items():
        cells = []
        for g in groups:
            v = d.get(g)
            cells += ["-", "-"] if v is None else [f"{v['mean']:.3f}", f"{v['worst']:.3f}"]
        t = d["target"]
        met = []
        for g in real:
            if t is None or g not in d:
                met.append("-")
                continue
            # stray: on every pair (the worst); the others: the mean
            v = d[g]["worst"] if key.startswith("stray") else d[g]["mean"]
            met.append("yes" if v <= t else "no")
        print(
            f"| {key} | "
            + " | ".join(cells)
            + f" | {'-' if t is None else f'<= {t:g}'} | "
            + " | ".join(met)
            + " |"
        )


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--only", default="", help="comma-separated substrings of case names to run")
    p.add_argument(
        "--pairs",
        default="",
        help="comma-separated exact case names, e.g. '1NDPQ4Y front->KL9LA8B'",
    )
    p.add_argument(
        "--skip", default="", help="any of: pairs,sequences,identity,speckle,symmetry,different"
    )
    p.add_argument(
        "--held-out",
        action="store_true",
        help="the real pairs between captures other than front instead (HELD_OUT; no sequences)",
    )
    p.add_argument(
        "--suite",
        choices=["shared", "ten"],
        default="shared",
        help="real cases: the two shared subjects' pairs (REAL, default) or the ten people's "
        "suite (every front <-> capture pair both ways, one front/c1/c2 sequence each, every "
        "ordered pair of two people's fronts, which should be refused; tuning and validation "
        "parts reported apart)",
    )
    p.add_argument("--no-real", action="store_true")
    p.add_argument("--no-synthetic", action="store_true")
    p.add_argument("--seed", type=int, default=0, help="rng of morph and prepare")
    p.add_argument(
        "--identity",
        choices=["first", "all"],
        default="first",
        help="morph [A, A] on the first keyframe of every case (default) or on every keyframe",
    )
    p.add_argument("--renders", default="", help="write every render as PNG into this folder")
    p.add_argument("--json", default="")
    p.add_argument(
        "--config",
        default="",
        help="a facecloud TOML config for every morph (default: the defaults)",
    )
    args = p.parse_args(argv)
    global CONFIG
    CONFIG = load_config(args.config or None)
    args.only = [s for s in args.only.split(",") if s]
    args.pairs = [s.strip() for s in args.pairs.split(",") if s.strip()]
    args.skip = {s for s in args.skip.split(",") if s}
    print(f"# {' '.join(sys.argv)}\n# data {DATA}; load average at start {os.getloadavg()[0]:.2f}")
    t_start = time.perf_counter()
    pair_keys, seq_keys, scans = cases(args)
    prepared = Prepared(args.seed)
    renders = (
        None if "speckle" in args.skip else Renders(Path(args.renders) if args.renders else None)
    )
    pairs, seqs, ident, refused = [], [], [], []
    if "pairs" not in args.skip:
        for a, b in pair_keys:
            try:
                pairs.append(run_pair(a, b, args, prepared, renders))
            except AlignmentError as exc:  # what `facecloud morph` stops on with exit code 2
                refused.append(f"{a.name}->{b.name.split()[-1]}: {exc}")
                print(f"# refused: {refused[-1]}", flush=True)
                continue
            print(
                f"# {pairs[-1]['pair']}: {pairs[-1]['fwd']['time_s'] + pairs[-1]['bwd']['time_s']:.1f} s of morph",
                flush=True,
            )
        print_pairs(pairs)
    different = []
    if args.suite == "ten" and not args.no_real and "different" not in args.skip:
        different = run_different(args)
    if "sequences" not in args.skip:
        for keys in seq_keys:
            try:
                seqs.append(run_sequence(keys, args, prepared))
            except AlignmentError as exc:
                refused.append(f"{keys[0].name} sequence: {exc}")
                print(f"# refused: {refused[-1]}", flush=True)
        print_sequences(seqs)
    if "identity" not in args.skip:
        for a in scans:
            ident.append(run_identity(a, args, prepared))
        print_identity(ident)
    summ = summary(pairs, seqs, ident)
    print_summary(summ)
    if refused:
        print(f"\n{len(refused)} pair(s) refused by the rigid stage (not in the tables):")
        for line in refused:
            print(f"- {line}")
    print(
        f"\n# {time.perf_counter() - t_start:.0f} s in all; load average at end {os.getloadavg()[0]:.2f} "
        "(times depend on the machine's load, the quality numbers do not)"
    )
    if different:
        print_different(different)
    if args.json:
        out = {"pairs": pairs, "sequences": seqs, "identity": ident, "summary": summ}
        out["different"] = different
        out["refused"] = refused
        out["settings"] = {"seed": args.seed, "data": str(DATA), "targets": TARGETS}
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
