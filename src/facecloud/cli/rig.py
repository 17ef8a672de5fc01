"""Commands of the expression rig (beyond the paper): ``rig``, ``blend``, ``animate``.

``view RIG`` (the slider page) is the ``view`` command of :mod:`facecloud.cli.images`.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from facecloud.cli._common import (
    PATH,
    ProgressBar,
    app,
    check_out_file,
    config_option,
    force_option,
    pipeline_seed,
    read_settings,
    render_settings,
    report_done,
)
from facecloud.errors import InputError, name_keyframes

CLOUD_SUFFIXES = (".ply", ".pcd", ".npz")
names_option = click.option(
    "--names",
    default=None,
    help="Comma-separated expression names, one per EXPR (default: the file stems).",
)


def _names(names: str | None, files: tuple[Path, ...]) -> list[str]:
    """The expressions' names: ``--names`` or the file stems (``smile.ply`` -> ``smile``)."""
    from facecloud.rig import check_names

    given = (
        [s.strip() for s in names.split(",")]
        if names is not None
        else [p.name.split(".")[0] for p in files]
    )
    try:
        return list(check_names(given, len(files)))
    except InputError as exc:
        hint = "" if names is not None else " (name them with --names smile,jaw_open)"
        raise InputError(f"{'--names' if names is not None else 'EXPR'}: {exc}{hint}") from None


def _build(scans: tuple[Path, ...], names: str | None, config, seed: int, force: bool, bar):
    """A rig from NEUTRAL EXPR... files; an unreliable head motion names the two files."""
    from facecloud.errors import AlignmentError, FaceCloudError
    from facecloud.io import read
    from facecloud.rig import Rig

    if len(scans) < 2:
        raise InputError("a rig needs a NEUTRAL scan and at least one EXPR scan")
    expr_names = _names(names, scans[1:])
    clouds = [read(p) for p in scans]
    try:
        return Rig.build(
            clouds[0],
            clouds[1:],
            config,
            names=expr_names,
            rng=seed,
            force=force,
            progress=bar.task("matching expressions"),
        )
    except AlignmentError as exc:
        text = str(exc)
        for name, path in zip(expr_names, scans[1:], strict=True):
            text = text.replace(f"neutral and {name}: ", f"{scans[0]} and {path}: ")
        raise AlignmentError(text, getattr(exc, "result", None)) from None
    except FaceCloudError as exc:  # "keyframe i" (0: the neutral) named by its file
        raise name_keyframes(exc, list(scans)) from None


@app.command("rig")
@click.argument("scans", nargs=-1, required=True, type=PATH)
@click.option("--out", "-o", type=PATH, required=True, help="The rig to write (.rig.npz).")
@names_option
@config_option
@pipeline_seed
@force_option
def rig_cmd(
    scans: tuple[Path, ...],
    out: Path,
    names: str | None,
    config: Path | None,
    seed: int,
    force: bool,
) -> None:
    """Build an expression rig: every expression scan matched once to the neutral scan.

    SCANS: NEUTRAL EXPR [EXPR...], scans of one face. The rig stores each
    expression's motion of the neutral's points (each capture's head motion
    taken out) and the surface only that expression shows; `blend`,
    `animate` and `view` make new expressions from it (beyond the paper).

    Example: facecloud rig neutral.ply smile.ply jaw_open.ply --out face.rig.npz
    """
    started = time.perf_counter()
    check_out_file(out, "--out", (".npz",))
    cfg = read_settings(config)
    with ProgressBar(sys.stderr.isatty()) as bar:
        rig = _build(scans, names, cfg, seed, force, bar)
    rig.save(out)
    report_done(
        f"wrote {out}: {rig.n_expressions} expressions ({', '.join(rig.names)}), "
        f"{rig.n_neutral} neutral points + {len(rig) - rig.n_neutral} of the expressions",
        started,
    )


def _early_weights(text: str, count: int | None) -> None:
    """Weights checked before any work where that is possible: numbers, the limit, and
    (given ``count``) how many."""
    from facecloud.rig import MAX_WEIGHT, parse_weights

    w = parse_weights(text, [])
    values = list(w.values()) if isinstance(w, dict) else w
    for v in values:
        if not (abs(v) <= MAX_WEIGHT):
            raise InputError(f"--weights: {v:g} is beyond the limit |w| <= {MAX_WEIGHT:g}")
    if count is not None and isinstance(w, list) and len(w) != count:
        raise InputError(f"--weights: expected {count} weights (one per EXPR), got {len(w)}")


_ALL_POINTS = click.option(
    "--all-points",
    is_flag=True,
    help="Files with every rig point and its opacity (0: not shown), as the renderer uses them.",
)


@app.command("blend")
@click.argument("inputs", nargs=-1, required=True, type=PATH)
@click.option(
    "--weights",
    "-w",
    required=True,
    help="0.6,0.4,0 (the expressions' order) or smile=0.6,jaw_open=0.4 (others 0); |w| <= 2.",
)
@click.option("--out", "-o", type=PATH, required=True, help="The blended cloud (.ply/.pcd/.npz).")
@click.option("--render", type=PATH, default=None, help="Also render it into this .png.")
@_ALL_POINTS
@names_option
@config_option
@pipeline_seed
@force_option
def blend_cmd(
    inputs: tuple[Path, ...],
    weights: str,
    out: Path,
    render: Path | None,
    all_points: bool,
    names: str | None,
    config: Path | None,
    seed: int,
    force: bool,
) -> None:
    """A new expression: the weighted mix of the captured ones, in the neutral's head pose.

    INPUTS: a rig (`facecloud rig`), or NEUTRAL EXPR [EXPR...] (the rig is
    built on the fly). Weights outside [0, 1] exaggerate or invert, up to
    |w| <= 2; mixes may sum past 1. Like a morph frame, the file holds the
    points the blend shows, with `alpha` and `opacity` (partly shown points)
    and `radius`; --all-points writes every rig point (the neutral's first).

    Examples:

      facecloud blend face.rig.npz --weights smile=0.6,jaw_open=0.4 --out blend.ply

      facecloud blend neutral.ply smile.ply --weights 1.3 --out big_smile.ply --render big.png
    """
    from facecloud.io import write
    from facecloud.results import SHOWN, shown_points
    from facecloud.rig import Rig, is_rig_file, parse_weights

    started = time.perf_counter()
    check_out_file(out, "--out", CLOUD_SUFFIXES)
    settings = None
    if render is not None:
        from facecloud.render.animation import IMAGE_SUFFIXES

        check_out_file(render, "--render", IMAGE_SUFFIXES)
        settings = render_settings(config, {})
    one_rig = len(inputs) == 1
    if one_rig and not is_rig_file(inputs[0]):
        raise InputError(
            "expected a rig (.rig.npz from `facecloud rig`) or NEUTRAL EXPR... scans", inputs[0]
        )
    if one_rig and names is not None:
        raise InputError("--names names the EXPR scans; a rig has its names already")
    _early_weights(weights, None if one_rig else len(inputs) - 1)
    cfg = read_settings(config)
    with ProgressBar(sys.stderr.isatty()) as bar:
        rig = Rig.load(inputs[0]) if one_rig else _build(inputs, names, cfg, seed, force, bar)
    try:
        w = rig.weights(parse_weights(weights, rig.names))
    except InputError as exc:
        raise InputError(f"--weights: {exc.reason}") from None
    cloud = rig.blend(w)
    written = cloud if all_points else shown_points(cloud, cloud.attributes["opacity"])
    write(written, out)
    also = ""
    if render is not None:
        from facecloud.render import render_files

        render_files([out], render, settings)
        also = f", rendered {render}"
    shown = int((cloud.attributes["opacity"] >= SHOWN).sum())
    report_done(f"wrote {out}: {len(written)} points ({shown} shown){also}", started)


@app.command("animate")
@click.argument("rig_path", metavar="RIG", type=PATH)
@click.option(
    "--track",
    "-t",
    type=PATH,
    required=True,
    help="CSV: a time column and one column per expression name (weights).",
)
@click.option(
    "--out", "-o", type=PATH, required=True, help="Output folder: PLY frames, frames.json."
)
@click.option(
    "--render", type=PATH, default=None, help="Also render the frames into this .gif/.mp4."
)
@click.option(
    "--overwrite", is_flag=True, help="Replace --out when it holds an earlier run's frames."
)
@_ALL_POINTS
@config_option
def animate_cmd(
    rig_path: Path,
    track: Path,
    out: Path,
    render: Path | None,
    overwrite: bool,
    all_points: bool,
    config: Path | None,
) -> None:
    """Frames of a rig driven by a track of weights over time (one frame per CSV row).

    RIG: a rig from `facecloud rig`. The track's columns are `time` and the
    rig's expression names (any order; an expression without a column stays
    0), so a face tracker's blendshape track fits when the names match; an
    unknown column stops with exit code 2 and names it. Frames stream to a
    temporary folder that replaces OUT at the end (memory does not grow with
    the frame count); frames.json holds each frame's time. Each file holds
    the points its frame shows (--all-points: every rig point, as for blend).

    Example: facecloud animate face.rig.npz --track weights.csv --out frames/ --render anim.mp4
    """
    import contextlib

    from facecloud.io.outputs import FrameWriter, check_frame_folder
    from facecloud.results import shown_points
    from facecloud.rig import Rig, read_track

    started = time.perf_counter()
    check_frame_folder(out, overwrite)
    settings = None
    if render is not None:
        from facecloud.render.animation import ANIMATION_SUFFIXES

        check_out_file(render, "--render", ANIMATION_SUFFIXES)
        settings = render_settings(config, {})
    rig = Rig.load(rig_path)
    times, weights = read_track(track, rig)
    with ProgressBar(sys.stderr.isatty()) as bar, contextlib.ExitStack() as stack:
        report = bar.task("frames")
        writer = stack.enter_context(FrameWriter(out, overwrite=overwrite))
        anim = None
        if render is not None:
            from facecloud.render import AnimationWriter

            anim = stack.enter_context(AnimationWriter(render, settings))
        for i, (t, w) in enumerate(zip(times, weights, strict=True)):
            cloud = rig.blend(w)
            opacity = cloud.attributes["opacity"]
            writer.write(cloud if all_points else shown_points(cloud, opacity), float(t))
            if anim is not None:
                anim.append(cloud)
            if report:
                report(i + 1, len(times))
    also = f", rendered {render}" if render is not None else ""
    lo, hi = min(writer.points), max(writer.points)
    points = f"{lo} points" if lo == hi else f"{lo}-{hi} points"
    report_done(f"wrote {len(times)} frames ({points} each) to {out}/{also}", started)
