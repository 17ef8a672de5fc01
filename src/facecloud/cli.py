"""The ``facecloud`` command line.

Every command is a thin shell around a library function. Heavy imports happen
inside the commands so that ``facecloud --help`` is instant. A
:class:`~facecloud.errors.FaceCloudError` becomes one line on stderr and exit
code 2, never a traceback.
"""

from __future__ import annotations

import contextlib
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import NoReturn

import click

from facecloud.errors import FaceCloudError

_STANDALONE = False  # True when main() runs: this process is the facecloud command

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
        "  facecloud render frames/ --out anim.mp4"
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


@contextlib.contextmanager
def _heavy_imports() -> Iterator[None]:
    """Import with the cyclic garbage collector paused, then freeze what was imported.

    scipy and the pipeline leave ~50k long-lived objects that the collector
    would otherwise traverse again and again while they load (25-140 ms of a
    40k-point ``morph``, BENCHMARK.md); in the ``facecloud`` process itself
    (not when the app runs inside another program, e.g. a test)
    ``gc.freeze`` keeps them out of its way for the rest of the run.
    """
    import gc

    enabled = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        if _STANDALONE:
            gc.freeze()
        if enabled:
            gc.enable()


def _print_json(data: object) -> None:
    click.echo(json.dumps(data, indent=2))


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
    from facecloud.io import read, write

    write(read(src), dst, binary=not ascii_)


@app.command("dump-config")
@click.option("--out", "-o", type=PATH, default=None, help="Write here instead of stdout.")
def dump_config_cmd(out: Path | None) -> None:
    """Print (or write) the default settings as TOML, ready to edit and pass with --config."""
    from facecloud._atomic import atomic_open
    from facecloud.config import dump_config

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
    in, points out, spacing. Every attribute of SRC is kept for the kept points.

    Example: facecloud preprocess subject/front_depth.png front_clean.ply
    """
    with _heavy_imports():
        from facecloud.cloud import median_spacing
        from facecloud.config import load_config
        from facecloud.io import read, write
        from facecloud.normals import estimate_normals
        from facecloud.preprocess import preprocess

    cfg = load_config(config)
    cloud = read(src)
    clean, _ = preprocess(cloud, cfg.preprocess, rng=seed, progress=progress)
    if normals:
        clean = estimate_normals(clean, k=cfg.normals.k, orientation=cfg.normals.orientation)
    write(clean, dst)
    _print_json(
        {
            "points_in": len(cloud),
            "points_out": len(clean),
            "spacing": median_spacing(clean.xyz) if len(clean) > 1 else None,
        }
    )


@app.command("align")
@click.argument("source", type=PATH)
@click.argument("target", type=PATH)
@click.option("--out", "-o", type=PATH, default=None, help="Also write the JSON here.")
@config_option
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of the source sampling.")
def align_cmd(source: Path, target: Path, out: Path | None, config: Path | None, seed: int) -> None:
    """Global face motion: the rigid T_target_source taking SOURCE onto TARGET (robust point-to-plane ICP).

    Prints JSON: T_target_source (4x4, maps source points into the target
    frame), converged, iterations, fitness, inlier_rmse, the number of
    correspondences, rotation_deg, translation, spacing, restarts.

    Example: facecloud align neutral.ply smile.ply --out T.json
    """
    with _heavy_imports():
        from facecloud._atomic import atomic_open
        from facecloud.config import load_config
        from facecloud.io import read
        from facecloud.registration import align

    cfg = load_config(config).registration
    result = align(read(source), read(target), cfg, rng=seed).to_dict()
    _print_json(result)
    if out is not None:
        with atomic_open(out, "w") as f:
            f.write(json.dumps(result, indent=2) + "\n")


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
def match_cmd(source: Path, target: Path, out: Path, config: Path | None, seed: int) -> None:
    """Where every source point lands on the target (correct corresponding points, paper section 3).

    SOURCE is the scan at t=0, TARGET the scan at t=1.

    Example: facecloud match neutral.ply smile.ply --out match.npz
    """
    with _heavy_imports():
        from facecloud.config import load_config
        from facecloud.io import read
        from facecloud.pipeline import match, write_match

    result = match(read(source), read(target), load_config(config), rng=seed)
    write_match(out, result)


@app.command("morph")
@click.argument("keyframes", nargs=-1, required=True, type=PATH)
@click.option(
    "--out", "-o", type=PATH, required=True, help="Output folder: PLY frames + frames.json."
)
@click.option(
    "--frames", "-n", type=int, default=None, help="Number of frames, evenly over t in [0, K-1]."
)
@click.option("--at", default=None, help="Comma-separated frame times in [0, K-1], e.g. 0,0.5,1.")
@config_option
@click.option("--render", type=PATH, default=None, help="Also render the frames into this video.")
@pipeline_seed
def morph_cmd(
    keyframes: tuple[Path, ...],
    out: Path,
    frames: int | None,
    at: str | None,
    config: Path | None,
    render: Path | None,
    seed: int,
) -> None:
    """Intermediate point clouds through the keyframes (global + local motion, paper eq. 2, 3).

    KEYFRAMES: SOURCE TARGET [MORE...], two or more scans of one face.

    With K keyframes time runs from 0 to K-1; frame t lies between keyframes
    floor(t) and floor(t)+1. A progress bar shows when stderr is a terminal.

    Example: facecloud morph neutral.ply smile.ply --frames 30 --out frames/
    """
    with _heavy_imports():
        from facecloud.config import load_config
        from facecloud.io import read
        from facecloud.pipeline import frame_times, morph, write_frames

    cfg = load_config(config)
    if frames is None and at is None:
        frames = cfg.morph.frames
    times = frame_times(len(keyframes), frames, at)
    clouds = [read(p) for p in keyframes]
    if sys.stderr.isatty():  # rich costs ~50 ms to import: only when someone can see the bar
        from rich.progress import Progress

        with Progress(transient=True) as bar:
            task = bar.add_task("morph", total=None)
            result = morph(
                clouds,
                times,
                cfg,
                progress=lambda done, total: bar.update(task, completed=done, total=total),
                rng=seed,
            )
    else:
        result = morph(clouds, times, cfg, rng=seed)
    write_frames(result, times, out)
    if render is not None:
        try:
            from facecloud.render import AnimationWriter
        except ImportError as exc:
            raise FaceCloudError(
                "--render needs facecloud.render.AnimationWriter, which is not available"
            ) from exc
        with AnimationWriter(render, cfg.render) as writer:
            for cloud in result:
                writer.append(cloud)


@app.command("render")
@click.argument("inputs", nargs=-1, required=True, type=PATH)
@click.option(
    "--out", "-o", type=PATH, required=True, help=".png (one cloud) or .gif/.mp4 (a sequence)."
)
@click.option(
    "--overlay", is_flag=True, help="Paper Fig. 7: source red, target blue, frame(s) black."
)
@click.option("--width", type=int, default=None, help="Image width, pixels.")
@click.option("--height", type=int, default=None, help="Image height, pixels.")
@click.option(
    "--azimuth", type=float, default=None, help="Degrees; positive turns to the face's left."
)
@click.option("--elevation", type=float, default=None, help="Degrees; positive looks from above.")
@click.option(
    "--roll", type=float, default=None, help="Degrees; turns the picture counter-clockwise."
)
@click.option("--fps", type=int, default=None, help="Frames per second of a .gif/.mp4.")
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

    INPUTS: cloud file(s) or a morph output folder (frames.json).

    Examples:

      facecloud render scan.ply --out scan.png --azimuth 30

      facecloud render frames/ --out anim.mp4

      facecloud render neutral.ply smile.ply frame.ply --overlay --out fig7.png
    """
    from facecloud.config import load_config
    from facecloud.render import render_files

    opts = {
        "width": width,
        "height": height,
        "azimuth": azimuth,
        "elevation": elevation,
        "roll": roll,
        "fps": fps,
    }
    render_files(inputs, out, load_config(config).render, overlay=overlay, progress=True, **opts)


@app.command("view")
@click.argument("inputs", nargs=-1, required=True, type=PATH)
@click.option("--out", "-o", type=PATH, required=True, help="The .html file to write.")
@click.option("--fps", type=int, default=None, help="Playback speed, frames per second.")
@click.option(
    "--roll",
    type=float,
    default=None,
    help="Initial view: degrees, turns the picture counter-clockwise.",
)
@config_option
def view_cmd(
    inputs: tuple[Path, ...], out: Path, fps: int | None, roll: float | None, config: Path | None
) -> None:
    """Write ONE standalone HTML file (offline, no server) that plays the frames in WebGL.

    INPUTS: a morph output folder (frames.json) or cloud files.

    Time slider and play button, drag to orbit, wheel to zoom, point size.

    Example: facecloud view frames/ --out viewer.html
    """
    from facecloud.config import load_config
    from facecloud.render import view_files

    cfg = load_config(config).render
    view_files(
        inputs,
        out,
        fps=fps or cfg.fps,
        progress=True,
        azimuth=cfg.azimuth,
        elevation=cfg.elevation,
        roll=cfg.roll if roll is None else roll,
    )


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
    import re

    import numpy as np

    from facecloud._atomic import atomic_open
    from facecloud.errors import InputError
    from facecloud.io import write
    from facecloud.synthetic import Expression, scan_sequence

    if fmt not in ("ply", "pcd", "npz"):
        raise InputError(f"--format must be ply, pcd or npz, got {fmt!r}")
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
    arrays = {}
    for k, t in enumerate(truths[: len(expressions) - 1]):
        pair = t.to_dict()
        arrays["triangles"] = pair.pop("triangles")
        arrays[f"scan{k}_vertices"] = pair.pop("source_vertices")
        arrays[f"scan{k + 1}_vertices"] = pair.pop("target_vertices")
        arrays.update({f"pair{k}_{name}": v for name, v in pair.items()})
    if arrays:
        with atomic_open(out / "truth.npz", "wb") as f:
            np.savez(f, **arrays)
    _print_json({"scans": files, "truth": str(out / "truth.npz") if arrays else None})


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
    an animation and viewer.html in OUT.

    Example: facecloud demo --out demo_out
    """
    from facecloud.config import load_config
    from facecloud.demo import run_demo

    result = run_demo(
        out,
        frames=frames,
        rng=seed,
        config=load_config(config),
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


def main() -> None:
    """Entry point: run the app, turning facecloud's own errors into exit code 2."""
    global _STANDALONE
    _STANDALONE = True
    _one_blas_thread()
    try:
        app.main(prog_name="facecloud")
    except FaceCloudError as exc:
        click.echo(f"facecloud: error: {exc}", err=True)
        _exit(2)
    except KeyboardInterrupt:
        click.echo("facecloud: interrupted", err=True)
        _exit(130)
    except SystemExit as exc:
        _exit(exc.code)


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
    import os

    for var in ("OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        os.environ.setdefault(var, "1")


def _exit(code: int | str | None) -> NoReturn:
    """Exit without the interpreter's teardown when nothing is left to do.

    Every output file is closed and renamed by now; tearing down the
    interpreter with numpy and scipy loaded takes another ~0.1-0.2 s after a
    40k-point morph (BENCHMARK.md). The exit handlers (``atexit``) still run
    and the standard streams are flushed. With other threads still alive, or
    under a profiler or tracer (they write their report at teardown), the
    normal exit runs.
    """
    import atexit
    import os
    import threading

    if code is None:
        code = 0
    elif not isinstance(code, int):  # sys.exit("message"): print it, exit 1
        click.echo(str(code), err=True)
        code = 1
    if threading.active_count() > 1 or sys.getprofile() or sys.gettrace():
        sys.exit(code)
    atexit._run_exitfuncs()
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # closed stream or broken pipe
            stream.flush()
    os._exit(code)


if __name__ == "__main__":
    main()
