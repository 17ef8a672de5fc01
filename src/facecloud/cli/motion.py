"""Commands of stages 4-6: the global motion, the local motion, the morph."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path

import click

from facecloud.cli._common import (
    EXIT_UNRELIABLE,
    PATH,
    ProgressBar,
    app,
    check_out_file,
    config_option,
    force_option,
    parse_frame_times,
    pipeline_seed,
    print_json,
    read_settings,
    render_settings,
    report_done,
)
from facecloud.errors import FaceCloudError, name_keyframes


@app.command("align")
@click.argument("source", type=PATH)
@click.argument("target", type=PATH)
@click.option("--out", "-o", type=PATH, default=None, help="Also write the JSON here.")
@config_option
@pipeline_seed
@click.option("--force", is_flag=True, help="Exit 0 even when the result is not reliable.")
@click.pass_context
def align_cmd(
    ctx: click.Context,
    source: Path,
    target: Path,
    out: Path | None,
    config: Path | None,
    seed: int,
    force: bool,
) -> None:
    """Global face motion: the rigid T_target_source taking SOURCE onto TARGET, found and
    judged as match and morph do (both scans prepared; robust point-to-plane ICP of the head,
    and of the torso on head-and-shoulders scans).

    Prints JSON: the head's T_target_source (4x4, maps source points into the target
    frame), converged, iterations, fitness, inlier_rmse, the number of
    correspondences, rotation_deg, translation, spacing, restarts; seen_fitness (what
    the fit is judged on in place of fitness, or null) and torso (the torso's own
    motion, the same fields, or null).

    Exit code 3 (after printing and writing the JSON) when the motion is one match
    and morph refuse (colours of different sessions, fitness below [registration]
    min_fitness, inlier RMSE above max_rmse_spacings); --force exits 0. An ICP that
    did not converge to a satisfactory motion is a warning, as for morph.

    Example: facecloud align neutral.ply smile.ply --out T.json
    """
    from facecloud._atomic import atomic_open
    from facecloud.io import read
    from facecloud.pipeline import align

    if out is not None:
        check_out_file(out, "--out")
    clouds = read(source), read(target)
    try:
        motion, problem = align(*clouds, read_settings(config), rng=seed)
    except FaceCloudError as exc:
        raise name_keyframes(exc, [source, target]) from None
    summary = motion.head.to_dict() | {
        "seen_fitness": motion.seen,
        "torso": None if motion.torso is None else motion.torso.to_dict(),
    }
    print_json(summary)
    if out is not None:
        with atomic_open(out, "w") as f:
            f.write(json.dumps(summary, indent=2) + "\n")
    if problem is not None:
        level = "warning" if force else "error"
        click.echo(f"facecloud: {level}: {source} onto {target}: unreliable: {problem}", err=True)
        if not force:
            ctx.exit(EXIT_UNRELIABLE)
    elif not motion.evidence.converged:  # as morph: a satisfactory last motion is used
        click.echo(
            f"facecloud: warning: {source} onto {target}: ICP did not converge in "
            f"{motion.evidence.iterations} iterations; its last motion is satisfactory",
            err=True,
        )


@app.command("match")
@click.argument("source", type=PATH)
@click.argument("target", type=PATH)
@click.option(
    "--out",
    "-o",
    type=PATH,
    required=True,
    help="Output .npz: kept, target_xyz, weight, T_target_source.",
)
@config_option
@pipeline_seed
@force_option
def match_cmd(
    source: Path, target: Path, out: Path, config: Path | None, seed: int, force: bool
) -> None:
    """Where every source point lands on the target (correct corresponding points, paper section 3).

    SOURCE is the scan at t=0, TARGET the scan at t=1. Prints what was written
    on stderr. An unreliable global face motion stops with exit code 2 unless
    --force.

    Example: facecloud match neutral.ply smile.ply --out match.npz
    """
    from facecloud.io import read, write_match
    from facecloud.pipeline import match

    started = time.perf_counter()
    check_out_file(out, "--out", (".npz",))
    cfg = read_settings(config)
    try:
        result = match(read(source), read(target), cfg, rng=seed, force=force)
    except FaceCloudError as exc:
        raise name_keyframes(exc, [source, target]) from None
    write_match(out, result)
    n_kept = int(result.kept.sum())
    report_done(
        f"wrote {out}: {n_kept} of {len(result.kept)} source points matched "
        f"(mean weight {float(result.weight.mean()) if n_kept else 0.0:.2f})",
        started,
    )


@app.command("morph")
@click.argument("keyframes", nargs=-1, required=True, type=PATH)
@click.option(
    "--out",
    "-o",
    type=PATH,
    required=True,
    help="Output folder: PLY frames, frames.json, motion.json.",
)
@click.option(
    "--frames",
    "-n",
    type=int,
    default=None,
    show_default="[morph] frames, 30",
    help="Number of frames, evenly over t in [0, K-1].",
)
@click.option("--at", default=None, help="Comma-separated frame times in [0, K-1], e.g. 0,0.5,1.")
@config_option
@click.option(
    "--render",
    type=PATH,
    multiple=True,
    help="Also render the frames into this .gif/.mp4 (repeat for several); one inside OUT "
    "is written with the frames.",
)
@click.option(
    "--overwrite", is_flag=True, help="Replace --out when it holds an earlier morph's files."
)
@click.option(
    "--all-points",
    is_flag=True,
    help="Frame files with every point of their segment and its opacity ([morph] all_points).",
)
@pipeline_seed
@force_option
def morph_cmd(
    keyframes: tuple[Path, ...],
    out: Path,
    frames: int | None,
    at: str | None,
    config: Path | None,
    render: tuple[Path, ...],
    overwrite: bool,
    all_points: bool,
    seed: int,
    force: bool,
) -> None:
    """Intermediate point clouds through the keyframes (global + local motion, paper eq. 2, 3).

    KEYFRAMES: SOURCE TARGET [MORE...], two or more scans of one face.

    With K keyframes time runs from 0 to K-1; frame t lies between keyframes
    floor(t) and floor(t)+1. Frames are written as they are made (memory does
    not grow with --frames) into a temporary folder that replaces OUT at the
    end; an OUT that is not empty needs --overwrite (and must hold only an
    earlier morph's files). Each --render is rendered as the frames are
    made; one directly inside OUT (--out o/ --render o/anim.gif) is written
    into the temporary folder and so arrives with the frames (and may be
    replaced by --overwrite). Frames that would not fit in the free disk
    space (one frame file per segment measured) stop the command before the
    first frame, exit code 2. A progress bar (frames done / total, time left)
    shows when stderr is a terminal. An unreliable global face motion stops
    with exit code 2 unless --force.

    Each frame file holds the points that frame shows (partly shown ones with
    alpha and opacity; at a keyframe time exactly that prepared keyframe), so
    that it looks right in MeshLab, CloudCompare, Open3D or Blender;
    segments.npz holds every point for the viewer and render. --all-points
    writes every point of the segment into each frame, with its opacity.

    Example: facecloud morph neutral.ply smile.ply --frames 30 --out frames/
    """
    from facecloud.io import read
    from facecloud.io.outputs import check_frame_folder
    from facecloud.pipeline import animate
    from facecloud.results import segments_for

    started = time.perf_counter()
    renders = _render_paths(render, out)
    check_frame_folder(out, overwrite, [inside for _, inside in renders if inside])
    settings = None
    if renders:
        from facecloud.render.animation import ANIMATION_SUFFIXES

        for path, _ in renders:
            check_out_file(path, "--render", ANIMATION_SUFFIXES)
        settings = render_settings(config, {})
    cfg = read_settings(config)
    if all_points:
        cfg.morph.all_points = True
    if frames is None and at is None:
        frames = cfg.morph.frames
    times = parse_frame_times(len(keyframes), frames, at)
    needed = segments_for(times, len(keyframes))
    clouds = [read(p) for p in keyframes]
    with ProgressBar(sys.stderr.isatty()) as bar:
        try:
            animation = animate(
                clouds, cfg, seed, needed, bar.task("aligning + matching"), force=force
            )
        except FaceCloudError as exc:
            raise name_keyframes(exc, list(keyframes)) from None
        sizes = _write_morph(
            animation, times, out, overwrite, renders, settings, bar, cfg.morph.all_points
        )
    lo, hi = min(sizes), max(sizes)
    points = f"{lo} points" if lo == hi else f"{lo}-{hi} points"
    also = f", rendered {', '.join(str(p) for p in render)}" if render else ""
    report_done(f"wrote {len(times)} frames ({points} each) to {out}/{also}", started)


def _render_paths(render: tuple[Path, ...], out: Path) -> list[tuple[Path, str | None]]:
    """Each ``--render`` with its file name when it lies directly in ``out`` (written into the
    frames' temporary folder, so the swap keeps it), else None; a path given twice, or inside
    ``out`` but deeper, is refused before any work."""
    from facecloud.errors import OutputError

    root = Path(os.path.realpath(out))
    seen: dict[Path, Path] = {}
    paths = []
    for path in render:
        where = Path(os.path.realpath(path))
        if where in seen:
            raise OutputError(f"--render given twice ({seen[where]} and {path})", path)
        seen[where] = path
        if where == root:
            raise OutputError("--render is the --out folder; expected a .gif/.mp4 file", path)
        inside = None
        if where.is_relative_to(root):
            if where.parent != root:
                raise OutputError(
                    f"--render inside --out {out} must lie directly in it (or outside it)", path
                )
            inside = where.name
        paths.append((path, inside))
    return paths


def _check_disk_space(animation, times, folder: Path, out: Path, all_points: bool = False) -> None:
    """Refuse (OutputError naming ``out``) frames whose files would not fit in ``folder``'s
    free space. One file per segment is written to ``folder`` and measured, times the
    segment's number of ``times``: with ``all_points`` a frame as it is (every frame file
    of a segment has its size: the same points and properties, so the estimate is exact);
    else the largest file a frame of the segment can be (every point, with ``alpha`` and
    ``opacity``: an upper bound, since a file holds the points its frame shows)."""
    import shutil

    import numpy as np

    from facecloud.errors import OutputError
    from facecloud.io import write
    from facecloud.results import shown_points

    K = animation.n_keyframes
    segment = np.minimum(np.floor(times), K - 2).astype(np.int64)
    need = 0
    probe = folder / ".size-probe.ply"
    for s, count in zip(*np.unique(segment, return_counts=True), strict=True):
        frame = animation.frame(float(times[np.argmax(segment == s)]))
        if not all_points and "opacity" in frame.attributes:
            frame = shown_points(frame, np.ones(len(frame), np.float32))
        write(frame, probe)
        need += probe.stat().st_size * int(count)
        probe.unlink()
    free = shutil.disk_usage(folder).free
    if need > free:
        raise OutputError(
            f"the {len(times)} frames need about {need / 1e9:.3g} GB and {folder.parent} has "
            f"{free / 1e9:.3g} GB free: fewer --frames, or an --out on a larger disk",
            out,
        )


def _write_morph(
    animation, times, out, overwrite, renders, settings, bar, all_points=False
) -> list[int]:
    """Make each frame, write it (and render it, every point) at once
    (:func:`facecloud.io.write_morph`); returns the point counts of the files."""
    from facecloud.io import write_morph

    report = bar.task("frames")

    def sinks(folder: Path) -> list:
        _check_disk_space(animation, times, folder, out, all_points)
        anims = []
        if renders:
            from facecloud.render import AnimationWriter

            anims = [
                AnimationWriter(folder / inside if inside else path, settings)
                for path, inside in renders
            ]
        return [*anims, _Progress(report, len(times))] if report else anims

    also = [inside for _, inside in renders if inside]
    writer = write_morph(
        animation,
        times,
        out,
        overwrite=overwrite,
        all_points=all_points,
        also=also,
        sinks=sinks,
    )
    return writer.points


class _Progress:
    """A frame sink that reports ``report(frames done, total)``."""

    def __init__(self, report, total: int) -> None:
        self.report, self.total, self.done = report, total, 0

    def append(self, cloud) -> None:
        self.done += 1
        self.report(self.done, self.total)
