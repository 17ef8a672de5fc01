"""Commands of stage 7: renders and the HTML viewer."""

from __future__ import annotations

import time
from pathlib import Path

import click

from facecloud.cli._common import (
    PATH,
    app,
    check_out_file,
    config_option,
    file_size,
    render_settings,
    report_done,
)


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

    started = time.perf_counter()
    check_out_file(out, "--out", IMAGE_SUFFIXES + ANIMATION_SUFFIXES)
    given = {
        "width": width,
        "height": height,
        "azimuth": azimuth,
        "elevation": elevation,
        "roll": roll,
        "fps": fps,
    }
    settings = render_settings(config, given)
    render_files(inputs, out, settings, overlay=overlay, progress=True)
    report_done(f"wrote {out} ({settings.width} x {settings.height}, {file_size(out)})", started)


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
    not grow with the frames). Or one expression rig (`facecloud rig`): one
    slider per expression, the blend computed in the page.

    Time slider and play button, drag to orbit, wheel to zoom, point size.

    Examples:

      facecloud view frames/ --out viewer.html

      facecloud view face.rig.npz --out rig.html
    """
    from facecloud.render import view_files

    started = time.perf_counter()
    check_out_file(out, "--out", (".html", ".htm"))
    settings = render_settings(config, {"fps": fps, "roll": roll})
    view_files(inputs, out, settings, progress=True)
    report_done(f"wrote {out} ({file_size(out)})", started)
