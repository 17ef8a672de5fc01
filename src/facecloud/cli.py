"""The ``facecloud`` command line.

Every command is a thin shell around a library function. Heavy imports happen
inside the commands so that ``facecloud --help`` is instant.

Promises, for every command:

* A :class:`~facecloud.errors.FaceCloudError` (and any error of the operating
  system: a full disk, a permission) becomes one line on stderr,
  ``facecloud: error: ...``, and exit code 2, never a traceback. A warning is
  one line, ``facecloud: warning: ...``.
* Outputs are checked before any work starts (:func:`_out_file`,
  :func:`_out_folder`): a path that is a folder (or, for a folder, a file),
  a folder that cannot be written, an image size beyond
  :data:`facecloud.render.camera.MAX_PIXELS` or a frame rate <= 0 stop the
  command at once. Missing parent folders are created, for every command,
  when the output is written; so a command that fails creates nothing.
* Files are written atomically; a morph folder is written into a temporary
  folder beside ``--out`` and swapped in at the end
  (:class:`~facecloud.io.outputs.FrameWriter`), so it never mixes two runs.

Exit codes: 0 done; 2 bad input, options or outputs (also click's usage
errors), or an unreliable alignment in ``match``/``morph`` (``--force`` goes
on); 3 ``align`` printed a result that did not converge or is not
satisfactory (``--force``: 0); 130 interrupted.
"""

from __future__ import annotations

import json
import os
import re
import sys
import time
from pathlib import Path
from typing import Any

import click

from facecloud.errors import FaceCloudError, InputError, OutputError

EXIT_ERROR = 2
EXIT_UNRELIABLE = 3

PATH = click.Path(path_type=Path)
pipeline_seed = click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed of the preprocessing and registration sampling.",
)
config_option = click.option(
    "--config", "-c", type=PATH, default=None, help="TOML settings (see `facecloud dump-config`)."
)
force_option = click.option(
    "--force",
    is_flag=True,
    help="Go on when the global face motion is unreliable (fitness or RMSE beyond [registration]).",
)


def _version(ctx: click.Context, _param: click.Parameter, value: bool) -> None:
    if value and not ctx.resilient_parsing:
        import facecloud

        click.echo(f"facecloud {facecloud.__version__}")
        ctx.exit()


class _InOrder(click.Group):
    """Commands listed in the order they are defined (the pipeline's), not alphabetically."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return list(self.commands)


@click.group(
    cls=_InOrder,
    name="facecloud",
    help=(
        "3D facial-expression animation straight from point clouds.\n\n"
        "\b\nExamples:\n\n"
        "  facecloud demo --out demo_out\n\n"
        "  facecloud info scan.ply\n\n"
        "  facecloud align neutral.ply smile.ply --out T.json\n\n"
        "  facecloud morph neutral.ply smile.ply --frames 30 --out frames/\n\n"
        "  facecloud render frames/ --out anim.mp4\n\n"
        "Exit codes: 0 done, 2 bad input/options/outputs or an unreliable alignment "
        "(--force goes on), 3 align: not converged or not satisfactory."
    ),
    no_args_is_help=True,
)
@click.option(
    "--version",
    is_flag=True,
    expose_value=False,
    is_eager=True,
    callback=_version,
    help="Print the version and exit.",
)
def app() -> None:
    """3D facial-expression animation straight from point clouds."""


# -- checks before any work -------------------------------------------------------------


def _out_file(path: Path, option: str, suffixes: tuple[str, ...] | None = None) -> Path:
    """An output file this command can write: not a folder, the right suffix, and its nearest
    existing folder writable (missing folders are created when the file is written)."""
    from facecloud.io.outputs import check_writable_parent

    if path.is_dir():
        raise OutputError(f"{option} is a folder; expected a file name", path)
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise OutputError(f"{option} must end in {', '.join(suffixes)}, got {path.suffix!r}", path)
    check_writable_parent(path)
    if path.suffix.lower() == ".mp4":
        from facecloud.cloud import _optional_import

        _optional_import("imageio_ffmpeg", "facecloud[render]")
    return path


def _out_folder(path: Path, option: str) -> Path:
    """An output folder: not a file, itself or its nearest existing parent writable."""
    from facecloud.io.outputs import check_writable_parent

    if path.exists() and not path.is_dir():
        raise OutputError(f"{option} is a file; expected a folder", path)
    check_writable_parent(path / "probe" if path.is_dir() else path)
    return path


def _config(path: Path | None):
    """The settings of ``-c FILE`` (the defaults without it); a folder or missing file: one line."""
    from facecloud.config import load_config

    if path is not None and path.is_dir():
        raise InputError("-c/--config is a folder; expected a TOML file", path)
    return load_config(path)


def _render_settings(config: Path | None, given: dict[str, Any]):
    """The ``[render]`` settings of ``config`` with the options ``given`` (None = not given),
    checked: image size (:func:`~facecloud.render.camera.check_image_size`) and fps > 0,
    each named as the user gave it (``--width`` or ``[render] width``)."""
    import dataclasses

    from facecloud.render.camera import check_image_size

    settings = dataclasses.replace(
        _config(config).render, **{k: v for k, v in given.items() if v is not None}
    )

    def name(key: str) -> str:
        return f"--{key}" if given.get(key) is not None else f"[render] {key}"

    check_image_size(settings.width, settings.height, (name("width"), name("height")))
    if not settings.fps > 0:
        raise InputError(
            f"{name('fps')} must be a positive number of frames a second, got {settings.fps}"
        )
    return settings


def _print_json(data: object) -> None:
    click.echo(json.dumps(data, indent=2))


def _done(message: str, started: float) -> None:
    """The one line a command prints on success: what it wrote and how long it took."""
    click.echo(f"{message} in {time.perf_counter() - started:.1f} s", err=True)


# -- commands ---------------------------------------------------------------------------


@app.command()
@click.argument("files", nargs=-1, required=True, type=PATH)
def info(files: tuple[Path, ...]) -> None:
    """Point count, bounds, median spacing and attributes of each FILE.

    Example: facecloud info scan.ply subject/front_depth.png
    """
    from facecloud.io import describe, read

    out = [describe(read(f), f) for f in files]
    _print_json(out[0] if len(out) == 1 else out)


@app.command("convert")
@click.argument("src", type=PATH)
@click.argument("dst", type=PATH)
@click.option("--ascii", "ascii_", is_flag=True, help="Text PLY/PCD instead of binary.")
def convert_cmd(src: Path, dst: Path, ascii_: bool) -> None:
    """Convert SRC to DST (format from the extension), keeping every attribute.

    Example: facecloud convert subject/front_depth.png front.ply
    """
    from facecloud.io import WRITE_EXTENSIONS, read, write

    _out_file(dst, "DST", WRITE_EXTENSIONS)
    write(read(src), dst, binary=not ascii_)


@app.command("dump-config")
@click.option("--out", "-o", type=PATH, default=None, help="Write here instead of stdout.")
def dump_config_cmd(out: Path | None) -> None:
    """Print (or write) the default settings as TOML, ready to edit and pass with --config."""
    from facecloud._atomic import atomic_open
    from facecloud.config import dump_config

    if out is not None:
        _out_file(out, "--out")
    text = dump_config()
    if out is None:
        click.echo(text, nl=False)
    else:
        with atomic_open(out, "w") as f:
            f.write(text)


@app.command("preprocess")
@click.argument("src", type=PATH)
@click.argument("dst", type=PATH)
@config_option
@click.option(
    "--normals/--no-normals",
    default=True,
    show_default=True,
    help="Also estimate oriented normals.",
)
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Seed of the Poisson-disk order."
)
@click.option("--progress", is_flag=True, help="Show a progress bar.")
def preprocess_cmd(
    src: Path, dst: Path, config: Path | None, normals: bool, seed: int, progress: bool
) -> None:
    """Clean SRC (outliers, small clusters, border, crop, uniform density) into DST.

    Normals (Hoppe plane fit, toward the sensor or propagated) and the
    ``curvature`` attribute are added unless --no-normals. Prints JSON: points
    in, points out, how many points each step removed, spacing. Every attribute
    of SRC is kept for the kept points.

    Example: facecloud preprocess subject/front_depth.png front_clean.ply
    """
    from facecloud.cloud import median_spacing
    from facecloud.io import WRITE_EXTENSIONS, read, write
    from facecloud.normals import estimate_normals
    from facecloud.preprocess import preprocess

    _out_file(dst, "DST", WRITE_EXTENSIONS)
    cfg = _config(config)
    cloud = read(src)
    removed: dict[str, int] = {}
    clean, _ = preprocess(cloud, cfg.preprocess, rng=seed, progress=progress, removed=removed)
    if normals:
        clean = estimate_normals(clean, k=cfg.normals.k, orientation=cfg.normals.orientation)
    write(clean, dst)
    _print_json(
        {
            "points_in": len(cloud),
            "points_out": len(clean),
            "removed": {step: n for step, n in removed.items() if n},
            "spacing": median_spacing(clean.xyz) if len(clean) > 1 else None,
        }
    )


@app.command("align")
@click.argument("source", type=PATH)
@click.argument("target", type=PATH)
@click.option("--out", "-o", type=PATH, default=None, help="Also write the JSON here.")
@config_option
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the source sampling.")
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
    """Global face motion: the rigid T_target_source taking SOURCE onto TARGET (robust point-to-plane ICP).

    Prints JSON: T_target_source (4x4, maps source points into the target
    frame), converged, iterations, fitness, inlier_rmse, the number of
    correspondences, rotation_deg, translation, spacing, restarts.

    Exit code 3 (after printing and writing the JSON) when ICP did not converge
    or the fit is not satisfactory (fitness below [registration] min_fitness,
    inlier RMSE above max_rmse_spacings); --force exits 0.

    Example: facecloud align neutral.ply smile.ply --out T.json
    """
    from facecloud._atomic import atomic_open
    from facecloud.io import read
    from facecloud.pipeline import alignment_problem
    from facecloud.registration import align

    if out is not None:
        _out_file(out, "--out")
    cfg = _config(config).registration
    result = align(read(source), read(target), cfg, rng=seed)
    summary = result.to_dict()
    _print_json(summary)
    if out is not None:
        with atomic_open(out, "w") as f:
            f.write(json.dumps(summary, indent=2) + "\n")
    problem = alignment_problem(result, cfg)
    if problem is None and not result.converged:
        problem = f"ICP did not converge in {result.iterations} iterations"
    if problem is not None:
        level = "warning" if force else "error"
        click.echo(f"facecloud: {level}: {source} onto {target}: unreliable: {problem}", err=True)
        if not force:
            ctx.exit(EXIT_UNRELIABLE)


def _name_keyframes(exc: FaceCloudError, names: list[Path]) -> FaceCloudError:
    """An alignment error of "keyframes i and j" (or "source and target") naming the files."""
    from facecloud.errors import AlignmentError

    text = str(exc)
    m = re.match(r"keyframes (\d+) and (\d+): ", text)
    if m:
        text = f"{names[int(m[1])]} and {names[int(m[2])]}: " + text[m.end() :]
    elif text.startswith("source and target: "):
        text = f"{names[0]} and {names[1]}: " + text[len("source and target: ") :]
    return AlignmentError(text, getattr(exc, "result", None))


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
    from facecloud.errors import AlignmentError
    from facecloud.io import read, write_match
    from facecloud.pipeline import match

    started = time.perf_counter()
    _out_file(out, "--out", (".npz",))
    cfg = _config(config)
    try:
        result = match(read(source), read(target), cfg, rng=seed, force=force)
    except AlignmentError as exc:
        raise _name_keyframes(exc, [source, target]) from None
    write_match(out, result)
    n_kept = int(result.kept.sum())
    _done(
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
    "--render", type=PATH, default=None, help="Also render the frames into this .gif/.mp4."
)
@click.option(
    "--overwrite", is_flag=True, help="Replace --out when it holds an earlier morph's files."
)
@pipeline_seed
@force_option
def morph_cmd(
    keyframes: tuple[Path, ...],
    out: Path,
    frames: int | None,
    at: str | None,
    config: Path | None,
    render: Path | None,
    overwrite: bool,
    seed: int,
    force: bool,
) -> None:
    """Intermediate point clouds through the keyframes (global + local motion, paper eq. 2, 3).

    KEYFRAMES: SOURCE TARGET [MORE...], two or more scans of one face.

    With K keyframes time runs from 0 to K-1; frame t lies between keyframes
    floor(t) and floor(t)+1. Frames are written as they are made (memory does
    not grow with --frames) into a temporary folder that replaces OUT at the
    end; an OUT that is not empty needs --overwrite (and must hold only an
    earlier morph's files). A progress bar (frames done / total, time left)
    shows when stderr is a terminal. An unreliable global face motion stops
    with exit code 2 unless --force.

    Example: facecloud morph neutral.ply smile.ply --frames 30 --out frames/
    """
    from facecloud.errors import AlignmentError
    from facecloud.io import read
    from facecloud.io.outputs import check_frame_folder
    from facecloud.pipeline import animate, segments_for

    started = time.perf_counter()
    check_frame_folder(out, overwrite)
    settings = None
    if render is not None:
        from facecloud.render.animation import ANIMATION_SUFFIXES

        _out_file(render, "--render", ANIMATION_SUFFIXES)
        settings = _render_settings(config, {})
    cfg = _config(config)
    if frames is None and at is None:
        frames = cfg.morph.frames
    times = _frame_times(len(keyframes), frames, at)
    needed = segments_for(times, len(keyframes))
    clouds = [read(p) for p in keyframes]
    with _Bar(sys.stderr.isatty()) as bar:
        try:
            animation = animate(
                clouds, cfg, seed, needed, bar.task("aligning + matching"), force=force
            )
        except AlignmentError as exc:
            raise _name_keyframes(exc, list(keyframes)) from None
        sizes = _write_morph(animation, times, out, overwrite, render, settings, bar)
    lo, hi = min(sizes), max(sizes)
    points = f"{lo} points" if lo == hi else f"{lo}-{hi} points"
    also = f", rendered {render}" if render is not None else ""
    _done(f"wrote {len(times)} frames ({points} each) to {out}/{also}", started)


def _write_morph(animation, times, out, overwrite, render, settings, bar) -> list[int]:
    """Make each frame, write it (and render it) at once; returns the point counts."""
    import contextlib

    from facecloud.io.outputs import FrameWriter

    sizes = []
    report = bar.task("frames")
    with contextlib.ExitStack() as stack:
        writer = stack.enter_context(FrameWriter(out, overwrite=overwrite, motion=animation))
        anim = None
        if render is not None:
            from facecloud.render import AnimationWriter

            anim = stack.enter_context(AnimationWriter(render, settings))
        for i, t in enumerate(times):
            cloud = animation.frame(float(t))
            writer.write(cloud, float(t))
            if anim is not None:
                anim.append(cloud)
            sizes.append(len(cloud))
            if report:
                report(i + 1, len(times))
    return sizes


class _Bar:
    """A rich progress bar on stderr (done / total, elapsed, time left) when ``show``;
    :meth:`task` gives the ``progress(done, total)`` callback of one stage (None when hidden)."""

    def __init__(self, show: bool) -> None:
        self.show = show
        self.progress: Any = None

    def __enter__(self) -> _Bar:
        if self.show:  # rich costs ~50 ms to import: only when someone can see the bar
            from rich.console import Console
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                TextColumn,
                TimeElapsedColumn,
                TimeRemainingColumn,
            )

            self.progress = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                TextColumn("left"),
                TimeRemainingColumn(),
                console=Console(stderr=True),
                transient=True,
            )
            self.progress.__enter__()
        return self

    def __exit__(self, *exc: object) -> None:
        if self.progress is not None:
            self.progress.__exit__(*exc)

    def task(self, label: str):
        if self.progress is None:
            return None
        task = self.progress.add_task(label, total=None)

        def update(done: int, total: int) -> None:
            self.progress.update(task, completed=done, total=total)

        return update


@app.command("render")
@click.argument("inputs", nargs=-1, required=True, type=PATH)
@click.option(
    "--out", "-o", type=PATH, required=True, help=".png (one cloud) or .gif/.mp4 (a sequence)."
)
@click.option(
    "--overlay", is_flag=True, help="Paper Fig. 7: source red, target blue, frame(s) black."
)
@click.option(
    "--width",
    type=int,
    default=None,
    show_default="[render] width, 512",
    help="Image width, pixels.",
)
@click.option(
    "--height",
    type=int,
    default=None,
    show_default="[render] height, 512",
    help="Image height, pixels.",
)
@click.option(
    "--azimuth",
    type=float,
    default=None,
    show_default="[render] azimuth, 0",
    help="Degrees; positive turns to the face's left.",
)
@click.option(
    "--elevation",
    type=float,
    default=None,
    show_default="[render] elevation, 0",
    help="Degrees; positive looks from above.",
)
@click.option(
    "--roll",
    type=float,
    default=None,
    show_default="[render] roll, 0",
    help="Degrees; turns the picture counter-clockwise.",
)
@click.option(
    "--fps",
    type=int,
    default=None,
    show_default="[render] fps, 15",
    help="Frames per second of a .gif/.mp4.",
)
@config_option
def render_cmd(
    inputs: tuple[Path, ...],
    out: Path,
    overlay: bool,
    width: int | None,
    height: int | None,
    azimuth: float | None,
    elevation: float | None,
    roll: float | None,
    fps: int | None,
    config: Path | None,
) -> None:
    """Surfel-render clouds to an image or an animation (one fixed camera for a sequence).

    INPUTS: cloud file(s) or a morph output folder (frames.json). A face
    without a sensor camera is shown upright (its long axis, signed by the
    nose); --roll turns it further. A sequence shows a progress bar.

    Examples:

      facecloud render scan.ply --out scan.png --azimuth 30

      facecloud render frames/ --out anim.mp4

      facecloud render neutral.ply smile.ply frame.ply --overlay --out fig7.png
    """
    from facecloud.render import render_files
    from facecloud.render.animation import ANIMATION_SUFFIXES, IMAGE_SUFFIXES

    _out_file(out, "--out", IMAGE_SUFFIXES + ANIMATION_SUFFIXES)
    given = {
        "width": width,
        "height": height,
        "azimuth": azimuth,
        "elevation": elevation,
        "roll": roll,
        "fps": fps,
    }
    settings = _render_settings(config, given)
    render_files(inputs, out, settings, overlay=overlay, progress=True)


@app.command("view")
@click.argument("inputs", nargs=-1, required=True, type=PATH)
@click.option("--out", "-o", type=PATH, required=True, help="The .html file to write.")
@click.option(
    "--fps",
    type=int,
    default=None,
    show_default="[render] fps, 15",
    help="Playback speed, frames per second.",
)
@click.option(
    "--roll",
    type=float,
    default=None,
    show_default="[render] roll, 0",
    help="Initial view: degrees, turns the picture counter-clockwise.",
)
@config_option
def view_cmd(
    inputs: tuple[Path, ...], out: Path, fps: int | None, roll: float | None, config: Path | None
) -> None:
    """Write ONE standalone HTML file (offline, no server) that plays the frames in WebGL.

    INPUTS: a morph output folder (frames.json) or cloud files. A morph
    folder with motion.json is stored once per segment (the page's size does
    not grow with the frames).

    Time slider and play button, drag to orbit, wheel to zoom, point size.

    Example: facecloud view frames/ --out viewer.html
    """
    from facecloud.render import view_files

    _out_file(out, "--out", (".html", ".htm"))
    settings = _render_settings(config, {"fps": fps, "roll": roll})
    view_files(inputs, out, settings, progress=True)


@app.command("synth")
@click.argument("expressions", nargs=-1, required=True)
@click.option(
    "--out",
    "-o",
    type=PATH,
    required=True,
    help="Output folder: one scan per expression + truth.npz.",
)
@click.option(
    "--seed",
    type=int,
    default=0,
    show_default=True,
    help="Seed of noise, outliers, holes and head motion.",
)
@click.option(
    "--noise", type=float, default=0.15, show_default=True, help="Noise std along the ray, mm."
)
@click.option(
    "--head-deg",
    type=float,
    default=5.0,
    show_default=True,
    help="Max head rotation of each later scan, degrees.",
)
@click.option(
    "--head-mm",
    type=float,
    default=10.0,
    show_default=True,
    help="Max head translation of each later scan, mm.",
)
@click.option(
    "--format",
    "fmt",
    default="ply",
    show_default=True,
    help="Scan file extension: ply, pcd or npz.",
)
def synth_cmd(
    expressions: tuple[str, ...],
    out: Path,
    seed: int,
    noise: float,
    head_deg: float,
    head_mm: float,
    fmt: str,
) -> None:
    """Synthetic 200x200 range scans of the procedural face, with ground truth.

    EXPRESSIONS: presets (neutral smile jaw_open brow_raise eye_close pucker
    frown surprise laugh) or controls like 'smile=0.5,jaw_open=0.3'.

    Writes OUT/00_<name>.<fmt>, 01_..., one per EXPRESSION (mm, camera frame,
    attributes pixel, face_index, barycentric, outlier), and OUT/truth.npz:
    'triangles', 'scan<k>_vertices' (each scan's mesh in its camera frame) and,
    for each consecutive pair k -> k+1, the arrays of synthetic.PairTruth
    prefixed 'pair<k>_' (T_target_source, source_in_target, target_in_source,
    visibility, landmarks). Prints the files as JSON.

    Example: facecloud synth neutral smile jaw_open --out scans/
    """
    from facecloud.io import write
    from facecloud.synthetic import Expression, scan_sequence, write_truth

    if fmt not in ("ply", "pcd", "npz"):
        raise InputError(f"--format must be ply, pcd or npz, got {fmt!r}")
    _out_folder(out, "--out")
    faces = [Expression.of(e) for e in expressions]
    if len(faces) == 1:
        faces.append(faces[0])  # scan_sequence needs two; only the first is written
    clouds, truths = scan_sequence(faces, head_motion=(head_deg, head_mm), rng=seed, noise=noise)
    out.mkdir(parents=True, exist_ok=True)
    files = []
    for k, (text, cloud) in enumerate(zip(expressions, clouds, strict=False)):
        slug = re.sub(r"[^A-Za-z0-9_.-]+", "_", text).strip("_") or "face"
        path = out / f"{k:02d}_{slug}.{fmt}"
        write(cloud, path)
        files.append({"file": str(path), "points": len(cloud)})
    truths = truths[: len(expressions) - 1]
    truth = write_truth(out / "truth.npz", truths) if truths else None
    _print_json({"scans": files, "truth": None if truth is None else str(truth)})


@app.command()
@click.option(
    "--out", "-o", type=PATH, default=Path("demo_out"), show_default=True, help="Output folder."
)
@click.option(
    "--frames",
    type=int,
    default=30,
    show_default=True,
    help="Frames through the three keyframes.",
)
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the synthetic scans.")
@config_option
def demo(out: Path, frames: int, seed: int, config: Path | None) -> None:
    """The whole pipeline on built-in synthetic scans (needs no data).

    Scans the procedural face with three expressions (neutral, smile, surprise)
    as 200x200 range images, reads them back, preprocesses, estimates normals,
    aligns, matches, morphs through the three keyframes and renders: frames,
    an animation and viewer.html in OUT (OUT/frames is replaced).

    Example: facecloud demo --out demo_out
    """
    from facecloud.demo import run_demo
    from facecloud.io.outputs import check_frame_folder

    _out_folder(out, "--out")
    check_frame_folder(out / "frames", overwrite=True)
    if frames < 2:
        raise InputError(f"--frames must be at least 2, got {frames}")
    cfg = _config(config)
    _render_settings(config, {})
    result = run_demo(
        out,
        frames=frames,
        rng=seed,
        config=cfg,
        log=lambda m: click.echo(m, err=True),
    )
    for name, seconds in result.seconds.items():
        click.echo(f"  {name:<22} {seconds:6.2f} s", err=True)
    click.echo(
        f"wrote {len(result.files)} files to {out}/ ; open {out / 'viewer.html'} in a browser",
        err=True,
    )


@app.command("batch")
@click.argument("manifest", type=PATH)
@click.option(
    "--out", "-o", type=PATH, required=True, help="Output folder: DIR/<job>/ + report.json."
)
@click.option(
    "--scheduler",
    default=None,
    help="Address of a running Dask scheduler, e.g. tcp://10.0.0.5:8786 "
    "(default: a local cluster on this machine).",
)
@click.option(
    "--workers",
    type=click.IntRange(min=1),
    default=None,
    help="Worker processes of the local cluster (default: one per core).",
)
@click.option(
    "--threads-per-worker",
    type=click.IntRange(min=1),
    default=None,
    help="Jobs at once in each local worker (default 1).",
)
@config_option
def batch_cmd(
    manifest: Path,
    out: Path,
    scheduler: str | None,
    workers: int | None,
    threads_per_worker: int | None,
    config: Path | None,
) -> None:
    """Morph every job of MANIFEST (TOML/JSON) on Dask into OUT/<name>/; resumable.

    Jobs whose OUT/<name>/job.json records success with the same inputs and
    settings are skipped. Writes OUT/report.json. Exit code 0: every job ok;
    1: some failed; 2: a bad manifest (every problem listed, nothing run).
    Needs facecloud[batch]; the manifest format is in docs/batch.md.

    Examples:

      facecloud batch scans.toml --out frames/

      facecloud batch scans.toml --out frames/ --scheduler tcp://10.0.0.5:8786
    """
    from facecloud.batch import run

    report = run(
        manifest,
        out,
        config=config,
        scheduler=scheduler,
        workers=workers,
        threads_per_worker=threads_per_worker,
        log=lambda line: click.echo(line, err=True),
    )
    sys.exit(report.exit_code)


def _frame_times(n_keyframes: int, frames: int | None = None, at: str | None = None):
    """Frame times from ``--frames N`` (evenly over [0, K-1], both ends included) or ``--at T1,T2,...``."""
    import numpy as np

    if (frames is None) == (at is None):
        raise InputError("give exactly one of --frames N or --at T1,T2,...")
    if at is not None:
        try:
            return np.array([float(x) for x in at.split(",") if x.strip()], dtype=np.float64)
        except ValueError:
            raise InputError(f"--at must be comma-separated numbers, got {at!r}") from None
    if frames < 2:
        raise InputError(f"--frames must be at least 2, got {frames}")
    from facecloud.pipeline import frame_times

    return frame_times(n_keyframes, frames)


def _one_line_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` of the command line: ``facecloud: warning: <message>``, one line."""
    text = " ".join(str(message).split())
    click.echo(f"facecloud: warning: {text}", err=True)


def main() -> None:
    """Entry point: run the app, turning facecloud's own errors into one line and exit code 2."""
    import warnings

    _one_blas_thread()
    warnings.showwarning = _one_line_warning
    try:
        app.main(prog_name="facecloud")
    except FaceCloudError as exc:
        _fail(str(exc))
    except OSError as exc:  # a full disk, a permission, a path that vanished: still one line
        where = f"{exc.filename}: " if exc.filename else ""
        _fail(f"{where}{exc.strerror or exc}")
    except MemoryError:
        _fail("out of memory (a smaller --width/--height, fewer points or frames may fit)")
    except KeyboardInterrupt:
        click.echo("facecloud: interrupted", err=True)
        sys.exit(130)


def _fail(message: str) -> None:
    click.echo(f"facecloud: error: {' '.join(message.split())}", err=True)
    sys.exit(EXIT_ERROR)


def _one_blas_thread() -> None:
    """Run numpy's BLAS on one thread in this process, unless the user chose otherwise.

    OpenBLAS starts a thread per core when numpy loads and spins them between
    calls; facecloud's matrix products are small ((n, 3) @ (3, 3), 6x6 solves)
    and its parallel work is its own (k-d tree workers, thread pools), which
    the spinning threads compete with: a 40k-point ``morph`` used 0.2-0.3 s
    more CPU with two BLAS threads, for the same wall time on an idle machine
    (BENCHMARK.md). Must run before numpy is imported (``import facecloud``
    does not import it).
    """
    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


if __name__ == "__main__":
    main()
