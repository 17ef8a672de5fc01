"""The ``facecloud`` command line.

Every command is a thin shell around a library function. Heavy imports happen
inside the commands so that ``facecloud --help`` is instant. A
:class:`~facecloud.errors.FaceCloudError` becomes one line on stderr and exit
code 2, never a traceback.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from facecloud import __version__
from facecloud.errors import FaceCloudError

app = typer.Typer(
    name="facecloud",
    help=(
        "3D facial-expression animation straight from point clouds.\n\n"
        "Examples:\n\n"
        "  facecloud demo --out demo_out\n\n"
        "  facecloud info scan.ply\n\n"
        "  facecloud align neutral.ply smile.ply --out T.json\n\n"
        "  facecloud morph neutral.ply smile.ply --frames 30 --out frames/\n\n"
        "  facecloud render frames/ --out anim.mp4"
    ),
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
    rich_markup_mode=None,
)

ConfigOption = Annotated[
    Path | None,
    typer.Option(
        "--config", "-c", help="TOML settings (see `facecloud dump-config`).", exists=False
    ),
]


def _version(value: bool) -> None:
    if value:
        typer.echo(f"facecloud {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: Annotated[
        bool,
        typer.Option(
            "--version", callback=_version, is_eager=True, help="Print the version and exit."
        ),
    ] = False,
) -> None:
    """3D facial-expression animation straight from point clouds."""


def _print_json(data: object) -> None:
    typer.echo(json.dumps(data, indent=2))


@app.command()
def info(
    files: Annotated[list[Path], typer.Argument(help="Cloud files or range images (depth PNG).")],
) -> None:
    """Point count, bounds, median spacing and attributes of each FILE.

    Example: facecloud info scan.ply subject/front_depth.png
    """
    from facecloud.io import describe, read

    out = [describe(read(f), f) for f in files]
    _print_json(out[0] if len(out) == 1 else out)


@app.command("dump-config")
def dump_config_cmd(
    out: Annotated[
        Path | None, typer.Option("--out", "-o", help="Write here instead of stdout.")
    ] = None,
) -> None:
    """Print (or write) the default settings as TOML, ready to edit and pass with --config."""
    from facecloud._atomic import atomic_open
    from facecloud.config import dump_config

    text = dump_config()
    if out is None:
        typer.echo(text, nl=False)
    else:
        with atomic_open(out, "w") as f:
            f.write(text)


def main() -> None:
    """Entry point: run the app, turning facecloud's own errors into exit code 2."""
    try:
        app()
    except FaceCloudError as exc:
        typer.echo(f"facecloud: error: {exc}", err=True)
        sys.exit(2)
    except KeyboardInterrupt:
        typer.echo("facecloud: interrupted", err=True)
        sys.exit(130)


if __name__ == "__main__":
    main()
