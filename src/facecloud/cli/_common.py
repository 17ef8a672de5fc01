"""What every command shares: options, the checks made before any work, the progress bar."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import click

from facecloud.errors import InputError, OutputError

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


ORDER = (
    "info", "convert", "dump-config", "preprocess",  # stages 1-3
    "align", "match", "morph",  # stages 4-6
    "rig", "blend", "animate",  # the expression rig (beyond the paper)
    "render", "view",  # stage 7
    "synth", "demo", "batch",
)  # fmt: skip
"""How ``facecloud --help`` lists the commands: in the pipeline's order."""


class Stopped(BaseException):
    """The run was stopped by signal ``signum`` (SIGINT: Ctrl-C, SIGTERM); exit ``128 + signum``.

    A BaseException, so that it unwinds every ``with`` block (temporary files and folders are
    removed) and no ``except Exception`` swallows it; not a KeyboardInterrupt, which click
    would turn into "Aborted!" and exit code 1.
    """

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class _InOrder(click.Group):
    """Commands listed in :data:`ORDER` (the pipeline's), not alphabetically; a Ctrl-C inside
    a command becomes :class:`Stopped`."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        rank = {name: i for i, name in enumerate(ORDER)}
        return sorted(self.commands, key=lambda name: (rank.get(name, len(ORDER)), name))

    def invoke(self, ctx: click.Context) -> Any:
        import signal

        try:
            return super().invoke(ctx)
        except KeyboardInterrupt:
            raise Stopped(signal.SIGINT) from None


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


def check_out_file(path: Path, option: str, suffixes: tuple[str, ...] | None = None) -> Path:
    """An output file this command can write: not a folder, the right suffix, and its nearest
    existing folder writable (missing folders are created when the file is written)."""
    from facecloud.io.outputs import check_writable_parent

    if path.is_dir():
        raise OutputError(f"{option} is a folder; expected a file name", path)
    if suffixes is not None and path.suffix.lower() not in suffixes:
        raise OutputError(f"{option} must end in {', '.join(suffixes)}, got {path.suffix!r}", path)
    check_writable_parent(path)
    if path.suffix.lower() == ".mp4":
        from facecloud.errors import optional_import

        optional_import("imageio_ffmpeg", "facecloud[render]")
    return path


def check_out_folder(path: Path, option: str) -> Path:
    """An output folder: not a file, itself or its nearest existing parent writable."""
    from facecloud.io.outputs import check_writable_parent

    if path.exists() and not path.is_dir():
        raise OutputError(f"{option} is a file; expected a folder", path)
    check_writable_parent(path / "probe" if path.is_dir() else path)
    return path


def read_settings(path: Path | None):
    """The settings of ``-c FILE`` (the defaults without it); a folder or missing file: one line."""
    from facecloud.config import load_config

    if path is not None and path.is_dir():
        raise InputError("-c/--config is a folder; expected a TOML file", path)
    return load_config(path)


def render_settings(config: Path | None, given: dict[str, Any]):
    """The ``[render]`` settings of ``config`` with the options ``given`` (None = not given),
    checked: image size (:func:`~facecloud.render.camera.check_image_size`) and fps > 0,
    each named as the user gave it (``--width`` or ``[render] width``)."""
    import dataclasses

    from facecloud.render.camera import check_image_size

    settings = dataclasses.replace(
        read_settings(config).render, **{k: v for k, v in given.items() if v is not None}
    )

    def name(key: str) -> str:
        return f"--{key}" if given.get(key) is not None else f"[render] {key}"

    check_image_size(settings.width, settings.height, (name("width"), name("height")))
    if not settings.fps > 0:
        raise InputError(
            f"{name('fps')} must be a positive number of frames a second, got {settings.fps}"
        )
    return settings


def print_json(data: object) -> None:
    click.echo(json.dumps(data, indent=2))


def report_done(message: str, started: float) -> None:
    """The one line a command prints on success: what it wrote and how long it took."""
    click.echo(f"{message} in {time.perf_counter() - started:.1f} s", err=True)


def file_size(path: Path) -> str:
    """A file's size for a person: ``"812 kB"``, ``"3.3 MB"`` (powers of 1000)."""
    size = path.stat().st_size
    if size < 1000:
        return f"{size} B"
    return f"{size / 1000:.0f} kB" if size < 1_000_000 else f"{size / 1e6:.1f} MB"


# -- commands ---------------------------------------------------------------------------


class ProgressBar:
    """A rich progress bar on stderr (done / total, elapsed, time left) when ``show``;
    :meth:`task` gives the ``progress(done, total)`` callback of one stage (None when hidden)."""

    def __init__(self, show: bool) -> None:
        self.show = show
        self.progress: Any = None

    def __enter__(self) -> ProgressBar:
        if self.show:  # rich costs ~50 ms to import: only when someone can see the bar
            from facecloud._progress import progress_bar

            self.progress = progress_bar()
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


def parse_frame_times(n_keyframes: int, frames: int | None = None, at: str | None = None):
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
    from facecloud.results import frame_times

    return frame_times(n_keyframes, frames)
