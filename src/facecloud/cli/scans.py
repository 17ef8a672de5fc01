"""Commands of stages 1-3: read and convert scans, the settings, preprocessing."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import click

from facecloud.cli._common import (
    PATH,
    app,
    check_out_file,
    config_option,
    print_json,
    read_settings,
    report_done,
)


@app.command()
@click.argument("files", nargs=-1, required=True, type=PATH)
def info(files: tuple[Path, ...]) -> None:
    """Point count, bounds, median spacing and attributes of each FILE.

    A FILE of 10 points or more that is not the size of a face in mm (match, morph
    and rig refuse it) gets a warning: the unit it looks like, the factor for
    convert --scale.

    Example: facecloud info scan.ply subject/front_depth.png
    """
    from facecloud.checks import check_millimetres
    from facecloud.errors import InputError
    from facecloud.io import describe, read

    out = []
    for f in files:
        cloud = read(f)
        out.append(describe(cloud, f))
        try:
            if len(cloud) >= 10:  # as few as a keyframe may have
                check_millimetres(cloud)
        except InputError as exc:
            click.echo(f"facecloud: warning: {f}: {exc}", err=True)
    print_json(out[0] if len(out) == 1 else out)


@app.command("convert")
@click.argument("src", type=PATH)
@click.argument("dst", type=PATH)
@click.option("--ascii", "ascii_", is_flag=True, help="Text PLY/PCD instead of binary.")
@click.option(
    "--scale",
    type=float,
    default=None,
    help="Multiply the coordinates by this (1000: metres to mm); attributes keep their values.",
)
def convert_cmd(src: Path, dst: Path, ascii_: bool, scale: float | None) -> None:
    """Convert SRC to DST (format from the extension), keeping every attribute.

    --scale multiplies the points (and a sensor camera's position) by a factor: a scan in
    metres becomes one in millimetres, the unit match and morph expect.

    Examples:

      facecloud convert subject/front_depth.png front.ply

      facecloud convert scan_in_metres.ply scan_mm.ply --scale 1000
    """
    import math

    from facecloud.errors import InputError
    from facecloud.io import WRITE_EXTENSIONS, read, write

    started = time.perf_counter()
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise InputError(f"--scale must be a positive number, got {scale}")
    check_out_file(dst, "DST", WRITE_EXTENSIONS)
    cloud = read(src)
    if scale is not None:
        cloud = cloud.scaled(scale)
    write(cloud, dst, binary=not ascii_)
    report_done(f"wrote {dst}: {len(cloud)} points", started)


@app.command("dump-config")
@click.option("--out", "-o", type=PATH, default=None, help="Write here instead of stdout.")
@click.option(
    "--all",
    "all_",
    is_flag=True,
    help="Every setting: also each method's internals, after each table's user settings.",
)
def dump_config_cmd(out: Path | None, all_: bool) -> None:
    """Print (or write) the default settings as TOML, ready to edit and pass with --config.

    Without --all: the settings a user tunes (about 30). With --all: every setting,
    each table's internals grouped by method under a heading. Every key is listed under
    a one-line comment saying what it does, its unit and the values it may take; both
    outputs load back, and a file passed with --config may leave out any table or key.

    Examples:

      facecloud dump-config --out settings.toml

      facecloud dump-config --all --out every-setting.toml
    """
    from facecloud._atomic import atomic_open
    from facecloud.config import dump_config

    if out is not None:
        check_out_file(out, "--out")
    text = dump_config(internals=all_)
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
@click.option(
    "--progress/--no-progress",
    default=None,
    help="Show a progress bar on stderr [default: when stderr is a terminal].",
)
def preprocess_cmd(
    src: Path, dst: Path, config: Path | None, normals: bool, seed: int, progress: bool | None
) -> None:
    """Clean SRC (outliers, small clusters, border, crop, uniform density, depth noise) into DST.

    Normals (Hoppe plane fit, toward the sensor or propagated) and the
    ``curvature`` attribute are added unless --no-normals. A noisy scan (a depth
    camera's, [preprocess] denoise) has its points moved along the sensor's rays
    onto their neighbours' planes. Prints JSON: points in, points out, how many
    points each step removed, whether it was denoised, spacing. Every attribute
    of SRC is kept for the kept points.

    Example: facecloud preprocess subject/front_depth.png front_clean.ply
    """
    from facecloud.cloud import median_spacing
    from facecloud.io import WRITE_EXTENSIONS, read, write
    from facecloud.preprocess import preprocess
    from facecloud.preprocess.denoise import planes

    check_out_file(dst, "DST", WRITE_EXTENSIONS)
    cfg = read_settings(config)
    cloud = read(src)
    if progress is None:
        progress = sys.stderr.isatty()
    removed: dict[str, int] = {}
    clean, _ = preprocess(cloud, cfg.preprocess, rng=seed, progress=progress, removed=removed)
    denoised = False
    if normals or cfg.preprocess.denoise != "off":
        fitted, _, denoised = planes(clean, cfg.preprocess, cfg.normals.k, cfg.normals.orientation)
        clean = fitted if normals else clean.replace(xyz=fitted.xyz)
        if "radius" in fitted.attributes:  # a denoised scan's discs, sized where it was seen
            clean = clean.with_attributes(radius=fitted.attributes["radius"])
    write(clean, dst)
    print_json(
        {
            "points_in": len(cloud),
            "points_out": len(clean),
            "removed": {step: n for step, n in removed.items() if n},
            "denoised": denoised,
            "spacing": median_spacing(clean.xyz) if len(clean) > 1 else None,
        }
    )
