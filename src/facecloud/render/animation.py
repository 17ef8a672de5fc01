"""Images and animations on disk: PNG, GIF and MP4, always written atomically.

A sequence is rendered with ONE camera (fitted to all frames, or to the first
frame when frames arrive one by one) so the animation does not jitter.
MP4 goes through the static ffmpeg that the PyPI package ``imageio-ffmpeg``
ships (``pip install 'facecloud[render]'``); GIF through Pillow.
"""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path
from types import TracebackType
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from facecloud._atomic import atomic_path
from facecloud._progress import track
from facecloud.cloud import Camera, PointCloud
from facecloud.errors import InputError, optional_import

if TYPE_CHECKING:
    from facecloud.config import RenderConfig
    from facecloud.render.camera import SceneBounds

__all__ = [
    "ANIMATION_SUFFIXES",
    "AnimationWriter",
    "read_sequence",
    "render_files",
    "write_animation",
    "write_image",
]

ANIMATION_SUFFIXES = (".gif", ".mp4")
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")


def write_image(image: NDArray[np.uint8], path: str | os.PathLike[str]) -> Path:
    """Write an image by its suffix (PNG, JPEG, TIFF, BMP), atomically.

    Parameters
    ----------
    image : (H, W, 3 | 4) uint8
    path : path
        One of :data:`IMAGE_SUFFIXES`.

    Returns
    -------
    Path
        ``path``.

    Raises
    ------
    InputError
        Another suffix.
    """
    import imageio.v3 as iio

    path = Path(path)
    if path.suffix.lower() not in IMAGE_SUFFIXES:
        raise InputError(
            f"image suffix must be one of {', '.join(IMAGE_SUFFIXES)}, got {path.suffix!r}", path
        )
    with atomic_path(path) as tmp:
        iio.imwrite(tmp, np.ascontiguousarray(image), extension=path.suffix.lower())
    return path


def read_sequence(
    inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
) -> list[tuple[float, Path]]:
    """Expand inputs into ``(t, path)`` frames, in order.

    Parameters
    ----------
    inputs : path or sequence of paths
        Cloud files, and/or morph output folders holding ``frames.json`` =
        ``{"frames": [{"t": float, "path": "file.ply"}, ...]}`` (paths relative to the
        folder, inside it: an absolute path or one through ``..`` is refused).

    Returns
    -------
    list of (float, Path)
        A folder's frames with their ``t``; plain files get ``t`` evenly spaced in [0, 1]
        over the whole list.

    Raises
    ------
    InputError
        No inputs, a missing input, a folder without a valid ``frames.json``, an empty frames
        list, a frame path that leaves its folder.
    """
    items = [inputs] if isinstance(inputs, str | os.PathLike) else list(inputs)
    if not items:
        raise InputError("no input clouds given")
    out: list[tuple[float | None, Path]] = []
    for item in items:
        p = Path(item)
        if p.is_dir():
            index = p / "frames.json"
            if not index.is_file():
                raise InputError("folder has no frames.json (expected a morph output folder)", p)
            try:
                data = json.loads(index.read_text(encoding="utf-8"))
                frames = data["frames"]
                raw = [(float(f["t"]), str(f["path"])) for f in frames]
            except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                raise InputError(f"not valid JSON: {exc}", index) from None
            except (KeyError, TypeError, ValueError):
                raise InputError(
                    'expected {"frames": [{"t": float, "path": "file.ply"}, ...]}', index
                ) from None
            entries = [(t, _inside(p, rel, index)) for t, rel in raw]
            if not entries:
                raise InputError("frames list is empty", index)
            out.extend(entries)
        elif p.is_file():
            out.append((None, p))
        else:
            raise InputError("no such file or folder", p)
    n = len(out)
    return [
        (t if t is not None else (i / (n - 1) if n > 1 else 0.0), path)
        for i, (t, path) in enumerate(out)
    ]


def _inside(folder: Path, rel: str, index: Path) -> Path:
    """``folder / rel`` for a frames.json entry, refusing paths that leave the folder."""
    from pathlib import PurePosixPath, PureWindowsPath

    parts = PurePosixPath(rel.replace("\\", "/")).parts
    if not rel or PurePosixPath(rel).is_absolute() or PureWindowsPath(rel).drive or ".." in parts:
        raise InputError(
            f"frame path {rel!r} leaves the folder (expected a file name inside it)", index
        )
    return folder / rel


def _even(image: NDArray[np.uint8], background: NDArray[np.uint8]) -> NDArray[np.uint8]:
    """Pad to even width and height (yuv420p needs them) with the background colour."""
    h, w = image.shape[:2]
    if h % 2 == 0 and w % 2 == 0:
        return image
    out = np.empty((h + h % 2, w + w % 2, 3), np.uint8)
    out[:] = background
    out[:h, :w] = image[..., :3]
    return out


class AnimationWriter:
    """Render clouds one by one into a GIF or MP4, written atomically when closed.

    Use as a context manager::

        with AnimationWriter("anim.mp4", config) as anim:
            for cloud in frames:
                anim.append(cloud)

    Parameters
    ----------
    path : path
        ``.gif`` (Pillow) or ``.mp4`` (H.264 through imageio-ffmpeg, ``facecloud[render]``).
    config : RenderConfig, optional
        Frame rate, image size, view and the look of the surfels (default: its defaults).
    camera : Camera, optional
        Fixed for the whole animation; default :func:`~facecloud.render.fit_camera` on the
        first cloud appended with the config's view, with a wider ``margin``.
    margin : float
        Fraction of the bounding sphere added around the first cloud, so later frames that
        move stay in view.
    background : (3,) float
        RGB in [0, 1] behind the surface (:func:`~facecloud.render.render`), also the padding
        of odd-sized MP4 frames.

    Attributes
    ----------
    count : int
        Frames added.

    Raises
    ------
    InputError
        A suffix other than .gif/.mp4, or a frame rate that is not positive.

    Notes
    -----
    ``add`` is ``append``. If the block raises, no file is left behind.
    """

    def __init__(
        self,
        path: str | os.PathLike[str],
        config: RenderConfig | None = None,
        *,
        camera: Camera | None = None,
        margin: float = 0.15,
        background: Sequence[float] = (1.0, 1.0, 1.0),
    ) -> None:
        self.config = _settings(config)
        self.path = Path(path)
        self.suffix = self.path.suffix.lower()
        if self.suffix not in ANIMATION_SUFFIXES:
            raise InputError(
                f"animation suffix must be .gif or .mp4, got {self.path.suffix!r}", self.path
            )
        fps = self.config.fps
        if not fps > 0:
            raise InputError(f"fps must be > 0, got {fps}")
        self.fps = float(fps)
        self.camera = camera
        self.margin = margin
        self.background = background
        self._stack: contextlib.ExitStack | None = None
        self._tmp: Path | None = None
        self._spool: Any = None  # GIF: rendered frames wait on disk, not in memory
        self._shape: tuple[int, ...] | None = None
        self._ffmpeg: Any = None
        self.count = 0
        bg = np.asarray(background, dtype=np.float64)
        self._bg = np.rint(np.clip(bg, 0, 1) * 255).astype(np.uint8)

    def __enter__(self) -> AnimationWriter:
        self.open()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if exc_type is None:
            self.close()
        else:
            self._abort(exc_type, exc, tb)

    def open(self) -> None:
        """Start writing (done by ``with``); the file appears only on :meth:`close`.

        Raises
        ------
        FaceCloudError
            MP4 without ``imageio-ffmpeg`` installed.
        """
        if self._stack is not None:
            return
        if self.suffix == ".mp4":
            optional_import("imageio_ffmpeg", "facecloud[render]")
        self._stack = contextlib.ExitStack()
        self._tmp = self._stack.enter_context(atomic_path(self.path))

    def append(self, cloud: PointCloud) -> NDArray[np.uint8]:
        """Render ``cloud`` as the next frame.

        Parameters
        ----------
        cloud : PointCloud
            In the frame the camera looks at (the first one fixes the camera when none was given).

        Returns
        -------
        (H, W, 3) uint8
            The image added.

        Raises
        ------
        InputError
            The first cloud is empty (no camera to fit); as for :meth:`append_image`.
        """
        if self.camera is None:
            if not len(cloud):
                raise InputError("render: the first frame is empty (0 points); nothing to draw")
            self.camera = _fit_camera(cloud, self.config, margin=self.margin)
        image = _render(cloud, self.camera, self.config, self.background)
        self.append_image(image)
        return image

    add = append  # the name the morph command uses

    def append_image(self, image: NDArray[np.uint8]) -> None:
        """Add an already rendered frame.

        Parameters
        ----------
        image : (H, W, 3 | 4) uint8
            Alpha is dropped; MP4 frames are padded to even sizes.

        Raises
        ------
        InputError
            A GIF frame of another size than the first.
        """
        self.open()
        image = np.ascontiguousarray(np.asarray(image, dtype=np.uint8)[..., :3])
        if self.suffix == ".gif":
            if self._spool is None:
                import tempfile

                # lives across append calls; closed by close() or _abort()
                self._spool = tempfile.TemporaryFile(  # noqa: SIM115
                    dir=self.path.parent, prefix=".gif-frames."
                )
                self._shape = image.shape
            if image.shape != self._shape:
                raise InputError(
                    f"animation frames differ in size: {image.shape} after {self._shape}", self.path
                )
            self._spool.write(image.tobytes())
        else:
            image = _even(image, self._bg)
            if self._ffmpeg is None:
                import imageio_ffmpeg

                h, w = image.shape[:2]
                self._ffmpeg = imageio_ffmpeg.write_frames(
                    str(self._tmp),
                    (w, h),
                    fps=self.fps,
                    codec="libx264",
                    pix_fmt_in="rgb24",
                    pix_fmt_out="yuv420p",
                    quality=8,
                    macro_block_size=1,
                    ffmpeg_log_level="error",
                )
                self._ffmpeg.send(None)
            self._ffmpeg.send(image)
        self.count += 1

    def close(self) -> Path:
        """Finish the file and move it into place (done by ``with``).

        Returns
        -------
        Path
            The animation's path.

        Raises
        ------
        InputError
            No frame was added (nothing is written).
        """
        if self._stack is None:
            self.open()
        if self.count == 0:
            self._abort(None, None, None)
            raise InputError("animation has no frames", self.path)
        try:
            if self.suffix == ".gif":
                self._write_gif()
            elif self._ffmpeg is not None:
                self._ffmpeg.close()
                self._ffmpeg = None
        except BaseException as exc:
            self._abort(type(exc), exc, exc.__traceback__)
            raise
        assert self._stack is not None
        stack, self._stack = self._stack, None
        stack.close()
        return self.path

    def _write_gif(self) -> None:
        """Encode the spooled frames with Pillow, the bytes ``imageio.v3.imwrite`` gives for a
        stack of them (Pillow keeps each frame as an 8-bit palette image until the end)."""
        from PIL import Image

        assert self._shape is not None and self._tmp is not None
        nbytes = int(np.prod(self._shape))
        spool, shape, count = self._spool, self._shape, self.count

        def images():
            spool.seek(0)
            for _ in range(count):
                yield Image.fromarray(np.frombuffer(spool.read(nbytes), np.uint8).reshape(shape))

        frames = images()
        first = next(frames)
        options: dict[str, Any] = {"format": "GIF", "duration": 1000.0 / self.fps, "loop": 0}
        if count > 1:
            options.update(save_all=True, append_images=frames)
        with open(self._tmp, "wb") as f:
            first.save(f, **options)
        self._close_spool()

    def _close_spool(self) -> None:
        if self._spool is not None:
            with contextlib.suppress(OSError):
                self._spool.close()
            self._spool = None

    def _abort(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._ffmpeg is not None:
            with contextlib.suppress(Exception):
                self._ffmpeg.close()
            self._ffmpeg = None
        self._close_spool()
        if self._stack is not None:
            stack, self._stack = self._stack, None
            # hand the failure to atomic_path so it removes the temporary file
            with contextlib.suppress(BaseException):
                stack.__exit__(exc_type or RuntimeError, exc or RuntimeError("aborted"), tb)


def write_animation(
    clouds: Iterable[PointCloud],
    path: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
    config: RenderConfig | None = None,
    *,
    camera: Camera | None = None,
    background: Sequence[float] = (1.0, 1.0, 1.0),
    progress: bool = False,
) -> Path | list[Path]:
    """Render a sequence of clouds into a GIF or MP4 with one camera fitted to all frames.

    Parameters
    ----------
    clouds : iterable of PointCloud
        At least one.
    path : path or sequence of paths
        ``.gif`` / ``.mp4``; a list (e.g. ``["anim.gif", "anim.mp4"]``) renders every frame
        once and writes it to each file.
    config : RenderConfig, optional
        Default: its defaults.
    camera : Camera, optional
        Replaces the fitted one.
    background : (3,) float
        As for :class:`AnimationWriter`.
    progress : bool
        A rich progress bar over the frames.

    Returns
    -------
    Path or list of Path
        The path (the list of paths for a list).

    Raises
    ------
    InputError
        No frames, and as for :class:`AnimationWriter`.
    """
    paths = [Path(path)] if isinstance(path, str | os.PathLike) else [Path(p) for p in path]
    frames = list(clouds)
    if not frames:
        raise InputError("animation has no frames", paths[0] if paths else None)
    settings = _settings(config)
    if camera is None:
        camera = _fit_camera(frames, settings)
    with contextlib.ExitStack() as stack:
        writers = [
            stack.enter_context(AnimationWriter(p, settings, camera=camera, background=background))
            for p in paths
        ]
        for cloud in track(frames, "rendering", progress):
            image = _render(cloud, camera, settings, background)
            for w in writers:
                w.append_image(image)
    return paths[0] if isinstance(path, str | os.PathLike) else paths


def _settings(config: RenderConfig | None) -> RenderConfig:
    """``config``, or the defaults of :class:`~facecloud.config.RenderConfig`."""
    from facecloud.config import RenderConfig

    return config if config is not None else RenderConfig()


def _view(config: RenderConfig) -> dict[str, Any]:
    """The image size and view of ``config``, as keywords of :func:`~facecloud.render.fit_camera`."""
    return {
        "width": config.width,
        "height": config.height,
        "azimuth": config.azimuth,
        "elevation": config.elevation,
        "roll": config.roll,
    }


def _fit_camera(
    clouds: PointCloud | Sequence[PointCloud] | SceneBounds,
    config: RenderConfig,
    margin: float = 0.05,
) -> Camera:
    """:func:`~facecloud.render.fit_camera` with the size and view of ``config``."""
    from facecloud.render.camera import fit_camera

    return fit_camera(clouds, **_view(config), margin=margin)


def _render(
    cloud: PointCloud, camera: Camera, config: RenderConfig, background: Sequence[float]
) -> NDArray[np.uint8]:
    """:func:`~facecloud.render.render` with the surfel look of ``config``."""
    from facecloud.render.image import render

    return render(
        cloud,
        camera,
        background=background,
        radius_scale=config.radius_scale,
        shading=config.shading,
    )


def render_files(
    inputs: Sequence[str | os.PathLike[str]],
    out: str | os.PathLike[str],
    config: RenderConfig | None = None,
    *,
    overlay: bool = False,
    progress: bool = False,
) -> Path:
    """What ``facecloud render`` does: read the inputs, render, write ``out`` by its suffix.

    Parameters
    ----------
    inputs : sequence of paths
        Cloud files and/or morph output folders (:func:`read_sequence`); a folder's frames
        with every point (from its ``segments.npz`` when it has one).
    out : path
        ``.png`` (one cloud; with ``overlay`` SOURCE TARGET [FRAME], or a folder's first, last
        and middle frame) or ``.gif`` / ``.mp4`` (the whole sequence; with ``overlay`` every
        frame in black over the first (red) and the last (blue)).
    config : RenderConfig, optional
        Default: its defaults. The overlay uses its size, view and frame rate; the surfel look
        (``radius_scale``, ``shading``) applies to plain renderings only.
    overlay : bool
    progress : bool
        A progress bar.

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    InputError
        Another suffix, a frame rate that is not positive, and what reading the inputs raises.

    Notes
    -----
    A sequence streams: its frames are read once for the camera (one view fitted to all of
    them, :class:`~facecloud.render.camera.SceneBounds`) and once more to render, one at a
    time (memory independent of the frame count).
    """
    from facecloud.render.camera import SceneBounds
    from facecloud.render.image import render_overlay

    out = Path(out)
    suffix = out.suffix.lower()
    if suffix not in IMAGE_SUFFIXES + ANIMATION_SUFFIXES:
        raise InputError(
            f"output suffix must be .png (one cloud) or .gif/.mp4 (a sequence), got {out.suffix!r}",
            out,
        )
    settings = _settings(config)
    paths = _frame_sources(inputs)
    if suffix in IMAGE_SUFFIXES:
        return write_image(_image(paths, out, settings, overlay), out)
    if not settings.fps > 0:
        raise InputError(f"fps must be > 0, got {settings.fps}")
    bounds = SceneBounds()
    for p in track(paths, "reading", progress and len(paths) > 1):
        bounds.add(p())
    camera = _fit_camera(bounds, settings)
    source = target = None
    if overlay:
        source, target = paths[0](), paths[-1]()
    with AnimationWriter(out, settings, camera=camera) as anim:
        for p in track(paths, "rendering", progress):
            cloud = p()
            if overlay:
                anim.append_image(render_overlay(source, target, cloud, camera))
            else:
                anim.append_image(_render(cloud, camera, settings, (1.0, 1.0, 1.0)))
    return out


def _frame_sources(
    inputs: str | os.PathLike[str] | Sequence[str | os.PathLike[str]],
) -> list[Callable[[], PointCloud]]:
    """One loader per frame of :func:`read_sequence`, in order: a morph folder's frames with
    every point (from its ``segments.npz``, :func:`~facecloud.io.morph_folder.read_animation`,
    when it has one: what its frame files were made from; colours in the files' 8 bits),
    any other frame read from its file."""
    from facecloud.io import read
    from facecloud.io.morph_folder import read_animation

    items = [inputs] if isinstance(inputs, str | os.PathLike) else list(inputs)
    animations = {Path(i): read_animation(i) for i in items if Path(i).is_dir()}
    out: list[Callable[[], PointCloud]] = []
    for t, path in read_sequence(items):
        animation = animations.get(path.parent)
        if animation is None:
            out.append(lambda path=path: read(path))
        else:
            out.append(lambda t=t, animation=animation: _eight_bit(animation.frame(t)))
    return out


def _eight_bit(cloud: PointCloud) -> PointCloud:
    """``cloud`` with its colours rounded to 1/255, as a PLY holds them."""
    if cloud.colors is None:
        return cloud
    return cloud.replace(colors=np.round(cloud.colors * 255.0) / 255.0)


def _image(
    paths: list[Callable[[], PointCloud]], out: Path, config: RenderConfig, overlay: bool
) -> NDArray[np.uint8]:
    """The one image of :func:`render_files`: ``paths[0]``, or with ``overlay``
    SOURCE TARGET [FRAME] (a longer sequence: first, last and middle); reads only those."""
    from facecloud.render.image import render, render_overlay

    if overlay:
        if len(paths) < 2:
            raise InputError("--overlay needs SOURCE TARGET [FRAME] (or a morph folder)")
        if len(paths) == 3:
            picked = paths
        else:
            picked = [paths[0], paths[-1]] + ([paths[len(paths) // 2]] if len(paths) > 3 else [])
        clouds = [p() for p in picked]
        frame = clouds[2] if len(clouds) == 3 else None
        return render_overlay(clouds[0], clouds[1], frame, **_view(config))
    if len(paths) != 1:
        raise InputError(
            f"a {out.suffix.lower()} image holds one cloud, got {len(paths)}; "
            "write .gif or .mp4 for a sequence",
            out,
        )
    return render(
        paths[0](), **_view(config), radius_scale=config.radius_scale, shading=config.shading
    )
