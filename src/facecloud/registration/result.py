"""What :func:`align` returns: the rigid motion and how well it fits (fitness, inlier RMSE);
whether it is good enough to build on (:func:`unreliable`, :func:`colour_problem`,
:func:`face_mesh_problem`; the one
decision on a pair's global motion: :func:`facecloud.global_motion.motion_problem`)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from facecloud.cloud import PointCloud
from facecloud.config import RegistrationConfig
from facecloud.io.rangeimage import captured_colors
from facecloud.registration.icp import Run
from facecloud.registration.motion import rotation_angle_deg
from facecloud.registration.sampling import Source
from facecloud.registration.target import PreparedTarget, workers

__all__ = [
    "RegistrationResult",
    "colour_distance",
    "colour_problem",
    "face_mesh_distance",
    "face_mesh_problem",
    "finish",
    "judged_fitness",
    "rescored",
    "seen_by",
    "seen_fitness",
    "unreliable",
]


@dataclass(frozen=True, eq=False)
class RegistrationResult:
    """The rigid motion found by :func:`align` and how well it fits.

    Attributes
    ----------
    T_target_source : (4, 4) float64
        Maps source points into the target frame: ``x_t = R x_s + t``.
    converged : bool
        The last update fell below ``config.tolerance`` (rotation in radians,
        translation in units of the source sample's RMS radius) before
        ``config.max_iterations``, or ICP settled into a cycle of poses
        (stopped at their mean), or its last poses at the iteration limit lie
        within :data:`~facecloud.registration.icp.SETTLE_SPACINGS` target
        spacings of each other (steps at the sensor's noise).
    iterations : int
        ICP iterations of the returned result's fine stage (with the wide
        rigid kernel: the narrow pass's and the continuation's together).
    fitness : float
        Fraction of ALL source points whose nearest target point, after the
        motion, lies within the final correspondence distance
        ``config.min_correspondence_spacings * spacing``.
    inlier_rmse : float
        Root mean square point-to-plane distance ``(x_s' - q) . n_q`` (``q``
        the nearest target point, ``n_q`` its normal) over the inlier pairs of
        the ICP's source sample (``config.sample_points`` points, same
        threshold as ``fitness``), in the cloud unit; 0 when there are none.
    correspondences : (m, 2) intp
        ``(source index, target index)`` of the ``fitness`` inlier pairs (over
        all source points; ``m / n_source == fitness``).
    spacing : float
        The target's median point spacing, the unit of the thresholds.
    restarts : int
        Extra candidate starts refined because a result was not satisfactory.
    """

    T_target_source: NDArray[np.float64]
    converged: bool
    iterations: int
    fitness: float
    inlier_rmse: float
    correspondences: NDArray[np.intp]
    spacing: float = 0.0
    restarts: int = 0

    @property
    def rotation(self) -> NDArray[np.float64]:
        """(3, 3) the rotation part of ``T_target_source``."""
        return self.T_target_source[:3, :3].copy()

    @property
    def translation(self) -> NDArray[np.float64]:
        """(3,) the translation part of ``T_target_source``, cloud unit."""
        return self.T_target_source[:3, 3].copy()

    @property
    def rotation_deg(self) -> float:
        """Angle of the rotation part, degrees."""
        return rotation_angle_deg(self.T_target_source)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary (the correspondences as a count only).

        Returns
        -------
        dict
            ``T_target_source`` (nested lists), ``converged``, ``iterations``, ``fitness``,
            ``inlier_rmse`` (cloud unit), ``correspondences`` (a count), ``rotation_deg``,
            ``translation`` (cloud unit), ``spacing``, ``restarts``; plain Python types.
        """
        return {
            "T_target_source": self.T_target_source.tolist(),
            "converged": bool(self.converged),
            "iterations": int(self.iterations),
            "fitness": float(self.fitness),
            "inlier_rmse": float(self.inlier_rmse),
            "correspondences": len(self.correspondences),
            "rotation_deg": self.rotation_deg,
            "translation": self.translation.tolist(),
            "spacing": float(self.spacing),
            "restarts": int(self.restarts),
        }


def finish(
    run: Run,
    src_xyz: NDArray[np.float64],
    sample: Source,
    tgt: PreparedTarget,
    cfg: RegistrationConfig,
    restarts: int,
) -> RegistrationResult:
    """The result of ``run``: fitness and correspondences over all source points ``src_xyz`` (n, 3),
    the inlier RMSE over the ICP's ``sample``.

    Parameters
    ----------
    run : Run
        A finished ICP run; its ``T`` is ``T_target_source``.
    src_xyz : (n, 3) float64
        All source points, source's frame (cloud unit).
    sample : Source
        The ICP's source sample (its ``raw`` points, source's frame).
    tgt : PreparedTarget
        The target, its k-d tree, normals and median spacing.
    cfg : RegistrationConfig
        ``min_correspondence_spacings`` sets the inlier distance.
    restarts : int
        Stored in the result.

    Returns
    -------
    RegistrationResult
        With ``fitness``, ``correspondences`` and ``inlier_rmse`` as described there.
    """
    # the RMSE on the sample's inliers: their target normals are already known
    return RegistrationResult(
        run.T,
        run.converged,
        run.iterations,
        *_scores(run.T, src_xyz, sample.raw, tgt, cfg),
        restarts=restarts,
    )


def _scores(
    T: NDArray[np.float64],
    src_xyz: NDArray[np.float64],
    rmse_xyz: NDArray[np.float64],
    tgt: PreparedTarget,
    cfg: RegistrationConfig,
) -> tuple[float, float, NDArray[np.intp], float]:
    """(fitness, inlier_rmse, correspondences, spacing) of motion ``T``: the fitness and
    correspondences over all of ``src_xyz``, the point-to-plane RMSE over the inliers of
    ``rmse_xyz`` (both (n, 3), source's frame), within ``min_correspondence_spacings``."""
    d_end = cfg.min_correspondence_spacings * tgt.spacing
    R, t = T[:3, :3], T[:3, 3]
    dist, j = tgt.tree.query(
        src_xyz @ R.T + t, distance_upper_bound=d_end, workers=workers(len(src_xyz))
    )
    ok = np.isfinite(dist)
    idx = np.flatnonzero(ok)
    Xs = rmse_xyz @ R.T + t
    ds, js = tgt.tree.query(Xs, distance_upper_bound=d_end, workers=workers(len(Xs)))
    oks = np.isfinite(ds)
    r = np.einsum("ij,ij->i", Xs[oks] - tgt.xyz[js[oks]], tgt.normals_at(js[oks]))
    return (
        len(idx) / len(src_xyz) if len(src_xyz) else 0.0,
        float(np.sqrt(np.mean(r * r))) if len(r) else 0.0,
        np.column_stack([idx, j[ok]]).astype(np.intp),
        tgt.spacing,
    )


def rescored(
    result: RegistrationResult,
    src_xyz: NDArray[np.float64],
    tgt: PreparedTarget,
    cfg: RegistrationConfig,
) -> RegistrationResult:
    """``result``'s motion judged over other source points ``src_xyz`` (n, 3; source's
    frame), as :func:`finish` judges a run: ``fitness`` and ``correspondences`` over all of
    them, ``inlier_rmse`` over an even subsample of about ``config.sample_points``. The
    pose, convergence, iterations and restarts stay ``result``'s."""
    few = src_xyz[:: max(1, len(src_xyz) // max(cfg.sample_points, 1))]
    fitness, rmse, pairs, spacing = _scores(result.T_target_source, src_xyz, few, tgt, cfg)
    return dataclasses.replace(
        result, fitness=fitness, inlier_rmse=rmse, correspondences=pairs, spacing=spacing
    )


def unreliable(
    result: RegistrationResult, config: RegistrationConfig, seen: float | None = None
) -> str | None:
    """Why a registration result is too poor to build on, or None when it is satisfactory.

    The one decision on a global face motion: the restarts of
    :func:`~facecloud.registration.align` run while it is not None, and ``morph``,
    ``match``, ``align`` and ``batch`` refuse on it (exit 2, unless ``--force``), there
    with ``seen``, the fitness :func:`judged_fitness` gives (over the source points the
    target's sensor sees), in place of ``result.fitness``.
    Satisfactory: ``fitness >= config.min_fitness`` and ``inlier_rmse <=
    config.max_rmse_spacings`` target spacings. Measured over same-face and
    different-person pairs of the ten RAP3DF people: ``benchmarks/bench_acceptance.py``
    (BENCHMARK.md).

    Parameters
    ----------
    result : RegistrationResult
        The fit judged.
    config : RegistrationConfig
        ``min_fitness`` and ``max_rmse_spacings``.
    seen : float, optional
        :func:`judged_fitness`'s value, judged in place of ``result.fitness``.

    Returns
    -------
    str or None
        The problems joined by ``"; "``, each naming its value and the ``[registration]``
        setting; None when satisfactory.
    """
    rmse = result.inlier_rmse / max(result.spacing, 1e-300)
    problems = []
    fitness, name = (result.fitness, "fitness") if seen is None else (seen, "seen fitness")
    if fitness < config.min_fitness:
        problems.append(f"{name} {fitness:.2f} < [registration] min_fitness {config.min_fitness:g}")
    if rmse > config.max_rmse_spacings:
        problems.append(
            f"inlier RMSE {rmse:.2f} spacings > [registration] max_rmse_spacings "
            f"{config.max_rmse_spacings:g}"
        )
    return "; ".join(problems) or None


COLOUR_BINS = 8
"""bins per RGB channel of :func:`colour_distance`'s histograms"""


def colour_distance(a: NDArray[np.float64] | None, b: NDArray[np.float64] | None) -> float:
    """Total-variation distance between two scans' colour histograms, in [0, 1]; NaN when
    either has no colour.

    Each histogram has ``COLOUR_BINS`` bins per channel over every point, normalised to
    sum 1; the distance is half the sum of the absolute differences (0 = the same
    distribution, 1 = disjoint). It measures the capture session (skin, hair, clothes,
    light) rather than the face's shape: over the ten RAP3DF people's prepared scans,
    same-face pairs 0.06-0.22, two people's fronts 0.22-0.74
    (``benchmarks/bench_acceptance.py --appearance``).

    Parameters
    ----------
    a, b : (n, 3), (m, 3) float64 or None
        RGB in [0, 1] (clipped) of each scan's points.

    Returns
    -------
    float
        In [0, 1]; NaN when either is None or empty.
    """
    if a is None or b is None or not len(a) or not len(b):
        return float("nan")
    edges = [(0.0, 1.0)] * 3
    ha, _ = np.histogramdd(np.clip(a, 0.0, 1.0), bins=COLOUR_BINS, range=edges)
    hb, _ = np.histogramdd(np.clip(b, 0.0, 1.0), bins=COLOUR_BINS, range=edges)
    return float(0.5 * np.abs(ha / ha.sum() - hb / hb.sum()).sum())


def seen_by(
    target: PointCloud, xyz: NDArray[np.float64], normals: NDArray[np.float64] | None
) -> NDArray[np.bool_]:
    """Which points the target's sensor would see on its scan.

    Parameters
    ----------
    target : PointCloud
        The scan; its ``camera`` (pinhole, ``T_cloud_camera``) is used.
    xyz : (m, 3) float64
        Points in the target's frame.
    normals : (m, 3) float64 or None
        Their unit normals (target's frame); None: the facing test is skipped.

    Returns
    -------
    (m,) bool
        Facing the sensor (normal within 75 deg of the ray back to it) and projecting
        within 1.5 pixels of a target point's pixel; all True without a camera.
    """
    from scipy.spatial import cKDTree

    if target.camera is None:
        return np.ones(len(xyz), dtype=bool)
    cam = target.camera
    T = np.linalg.inv(cam.T_cloud_camera)

    def uv(p):
        c = p @ T[:3, :3].T + T[:3, 3]
        z = np.maximum(c[:, 2], 1e-9)
        return np.column_stack([cam.fx * c[:, 0] / z + cam.cx, cam.fy * c[:, 1] / z + cam.cy])

    d, _ = cKDTree(uv(target.xyz)).query(uv(xyz), distance_upper_bound=1.5, workers=-1)
    ok = np.isfinite(d)
    if normals is not None:
        ray = cam.position - xyz
        ray /= np.maximum(np.linalg.norm(ray, axis=1, keepdims=True), 1e-300)
        ok &= np.einsum("ij,ij->i", normals, ray) >= np.cos(np.radians(75.0))
    return ok


def seen_fitness(
    result: RegistrationResult,
    source: PointCloud,
    target: PointCloud,
    config: RegistrationConfig,
    tree=None,
) -> float:
    """The share of the moved source points the target's sensor sees (:func:`seen_by`) that
    lie within ``config.min_correspondence_spacings`` target spacings of a target point.

    A head turned 40 deg shows the target's sensor a cheek the source's never saw: over
    every source point the fitness of a right motion falls with the turn, over the points
    the target could show it does not.

    Parameters
    ----------
    result : RegistrationResult
        Its ``T_target_source`` and ``spacing`` are used.
    source : PointCloud
        The cloud ``result`` moved, source's frame (normals used when present).
    target : PointCloud
        The cloud it was moved onto, target's frame; its ``camera`` decides what is seen.
    config : RegistrationConfig
        ``min_correspondence_spacings`` sets the distance.
    tree : scipy.spatial.cKDTree, optional
        Of ``target.xyz``; built when not given.

    Returns
    -------
    float
        In [0, 1]; ``result.fitness`` when the target has no camera or sees none of the
        moved points.
    """
    from scipy.spatial import cKDTree

    if target.camera is None:
        return result.fitness
    T = result.T_target_source
    moved = source.xyz @ T[:3, :3].T + T[:3, 3]
    normals = None if source.normals is None else source.normals @ T[:3, :3].T
    seen = seen_by(target, moved, normals)
    if not seen.any():
        return result.fitness
    tree = cKDTree(target.xyz) if tree is None else tree
    d_end = config.min_correspondence_spacings * result.spacing
    d, _ = tree.query(moved[seen], distance_upper_bound=d_end, workers=-1)
    return float(np.isfinite(d).mean())


def judged_fitness(
    result: RegistrationResult,
    source: PointCloud,
    target: PointCloud,
    config: RegistrationConfig,
    tree=None,
    face: float | None = None,
) -> float | None:
    """The fitness a motion is judged on in place of ``result.fitness``, or None (judge
    ``result.fitness``): the one rule of :func:`unreliable`'s ``seen``.

    With colour on both scans (whose session :func:`colour_distance` judges) and
    ``result.fitness`` below ``config.min_fitness``, the :func:`seen_fitness`: the head is
    judged on what the target's sensor could show of it; with ``face``, the higher of that
    and ``face``. Without colour the whole fit is the only evidence that the scans show one
    face, and stays.

    Parameters
    ----------
    result, source, target, config, tree
        As for :func:`seen_fitness`.
    face : float, optional
        The :func:`seen_fitness` over the head's face alone (its points near the colour
        face mesh: the skin, where long hair and its holes lower the head's), at the pose
        the frames use (:func:`~facecloud.registration.head.head_and_torso`).

    Returns
    -------
    float or None
        In [0, 1], or None when ``result.fitness`` is judged.
    """
    if result.fitness >= config.min_fitness or source.colors is None or target.colors is None:
        return None
    seen = seen_fitness(result, source, target, config, tree)
    return seen if face is None else max(seen, face)


def colour_problem(
    source: PointCloud, target: PointCloud, config: RegistrationConfig
) -> str | None:
    """Why two scans do not look like one person in one session, or None.

    Parameters
    ----------
    source, target : PointCloud
        The two scans; their ``colors`` are compared.
    config : RegistrationConfig
        ``max_colour_distance`` is the threshold.

    Returns
    -------
    str or None
        A one-line reason when their
        :func:`~facecloud.registration.result.colour_distance` is above
        ``config.max_colour_distance``; None otherwise, and when either has no colour.
    """
    d = colour_distance(captured_colors(source), captured_colors(target))
    if not d > config.max_colour_distance:  # NaN: no colour on one
        return None
    return (
        f"colour histograms {d:.2f} apart > [registration] max_colour_distance "
        f"{config.max_colour_distance:g}"
    )


MIN_FACE_MESH = 10
"""face-mesh points both scans must have lifted for :func:`face_mesh_distance`"""


def face_mesh_distance(
    T_target_source: NDArray[np.float64], source_mesh: Any, target_mesh: Any
) -> tuple[float, int] | None:
    """How far apart a head motion leaves the two scans' colour face meshes.

    Parameters
    ----------
    T_target_source : (4, 4) float64
        The head's motion, source's frame -> target's.
    source_mesh, target_mesh : ColourLandmarks or None
        Each scan's colour landmarks (:class:`~facecloud.local.colour.ColourLandmarks`,
        own frame, mm): their face-mesh points ``dense`` and MediaPipe ``dense_index``.

    Returns
    -------
    (float, int) or None
        The median distance (mm) between the target's face-mesh points and the source's
        moved by the motion, over the indices both lifted, and how many; None when either
        has no face mesh or they share fewer than :data:`MIN_FACE_MESH` points.
    """
    meshes = source_mesh, target_mesh
    if any(getattr(m, "dense", None) is None for m in meshes):
        return None
    common, ia, ib = np.intersect1d(
        source_mesh.dense_index, target_mesh.dense_index, return_indices=True
    )
    if len(common) < MIN_FACE_MESH:
        return None
    T = np.asarray(T_target_source, dtype=np.float64)
    moved = source_mesh.dense[ia] @ T[:3, :3].T + T[:3, 3]
    return float(np.median(np.linalg.norm(moved - target_mesh.dense[ib], axis=1))), len(common)


def face_mesh_problem(
    T_target_source: NDArray[np.float64],
    source_mesh: Any,
    target_mesh: Any,
    config: RegistrationConfig,
) -> str | None:
    """Why the head's motion contradicts the faces themselves, or None.

    The colour face meshes (MediaPipe on each scan's colour, lifted to 3D) are the same
    anatomy on both scans: a right head motion leaves them 3-35 mm apart (expressions,
    turned faces' lifting errors), a wrong one (ICP's pose of a head that turned
    60-80 deg between the scans, which slides the surfaces for more overlap) 52-153 mm
    (``benchmarks/bench_acceptance.py --poses``, BENCHMARK.md). Judged above
    ``config.max_face_mesh_mm`` (0: off); None without a face mesh on both
    (:func:`face_mesh_distance`).

    Parameters
    ----------
    T_target_source : (4, 4) float64
        The head's motion, source's frame -> target's.
    source_mesh, target_mesh : ColourLandmarks or None
        As for :func:`face_mesh_distance`.
    config : RegistrationConfig
        ``max_face_mesh_mm``.

    Returns
    -------
    str or None
        The problem, naming the distance and the ``[registration]`` setting.
    """
    if config.max_face_mesh_mm <= 0:
        return None
    found = face_mesh_distance(T_target_source, source_mesh, target_mesh)
    if found is None or found[0] <= config.max_face_mesh_mm:
        return None
    return (
        f"the head's motion leaves the colour face meshes {found[0]:.0f} mm apart (median of "
        f"{found[1]} points) > [registration] max_face_mesh_mm {config.max_face_mesh_mm:g}: "
        "a wrong pose, the head turned too far between the scans (a keyframe between them helps)"
    )
