"""The demo: the whole pipeline on synthetic range scans that facecloud makes itself.

It needs no data: :mod:`facecloud.synthetic` scans the procedural face with
three expressions (neutral, smile, surprise) like the paper's 200 x 200 range
camera, with noise, outliers, holes and a small head motion between scans.
The scans are written as range images (:func:`facecloud.io.write_range_image`:
float depth TIFF in mm, colour PNG, intrinsics JSON) and read back through the
acquisition stage, so the demo runs exactly what a user's scans would go
through::

    out/scans/<name>_depth.tiff, <name>_color.png, <name>_intrinsics.json
    out/clouds/<name>.ply           preprocessed, with normals (stages 1-3)
    out/frames/frame_*.ply          the morph through the three keyframes (4-6)
    out/frames/frames.json, motion.json
    out/frame.png                   the middle frame, surfel-rendered (7)
    out/overlay.png                 source red, target blue, middle frame black
    out/morph.gif (and .mp4 with imageio-ffmpeg)
    out/viewer.html                 standalone interactive viewer
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from facecloud.config import Config
from facecloud.io.outputs import write_morph

__all__ = ["DemoResult", "run_demo"]

DEMO_EXPRESSIONS = ("neutral", "smile", "surprise")


@dataclass
class DemoResult:
    """What the demo wrote and how long each step took.

    Attributes
    ----------
    out : Path
        The output folder.
    files : list of Path
        Every file written.
    seconds : dict of str -> float
        Wall time per step ("scan + read", "preprocess + normals", "morph", "render").
    """

    out: Path
    files: list[Path] = field(default_factory=list)
    seconds: dict[str, float] = field(default_factory=dict)


def run_demo(
    out: str | Path,
    frames: int = 30,
    rng: int = 0,
    config: Config | None = None,
    log: Callable[[str], None] = lambda _msg: None,
) -> DemoResult:
    """Run the whole pipeline on synthetic scans and write everything to ``out`` (module
    docstring).

    Parameters
    ----------
    out : path
        The output folder (its ``frames/`` is replaced).
    frames : int
        Frames of the morph through the three keyframes.
    rng : int
        Seed of the scans (noise, outliers, holes, head motion) and of the morph.
    config : Config, optional
        The pipeline's settings (default :class:`~facecloud.config.Config`).
    log : callable
        Called with one line of progress per stage.

    Returns
    -------
    DemoResult

    Raises
    ------
    FaceCloudError
        What the pipeline raises (not with the defaults).
    """
    from facecloud import io, pipeline, render, synthetic

    config = config or Config()
    out = Path(out)
    result = DemoResult(out=out)
    clock = time.perf_counter()

    def step(name: str) -> None:
        nonlocal clock
        now = time.perf_counter()
        result.seconds[name] = now - clock
        clock = now

    # 1. acquisition: scan the procedural face, write range images, read them back
    scans, _ = synthetic.scan_sequence(list(DEMO_EXPRESSIONS), head_motion=(4.0, 8.0), rng=rng)
    scan_dir = out / "scans"
    scan_dir.mkdir(parents=True, exist_ok=True)
    depth_paths = [
        io.write_range_image(s, scan_dir / f"{n}_depth.tiff")
        for s, n in zip(scans, DEMO_EXPRESSIONS, strict=True)
    ]
    keyframes = [io.read(p) for p in depth_paths]
    result.files += depth_paths
    log(
        f"scanned {len(keyframes)} expressions: " + ", ".join(f"{len(c)} points" for c in keyframes)
    )
    step("scan + read")

    # 2-3. preprocessing and normals, written for inspection
    cloud_dir = out / "clouds"
    prepared = [pipeline.prepare(cloud, config)[0] for cloud in keyframes]
    for name, cloud in zip(DEMO_EXPRESSIONS, prepared, strict=True):
        path = cloud_dir / f"{name}.ply"
        io.write(cloud, path)
        result.files.append(path)
    step("preprocess + normals")

    # 4-6. global + local motion and interpolation through the keyframes
    times = pipeline.frame_times(len(keyframes), frames)
    needed = pipeline.segments_for(times, len(keyframes))
    animation = pipeline.animate(keyframes, config, rng, needed)
    frame_dir = out / "frames"
    morphed: list = []  # every frame, kept: the renders below use them
    names = write_morph(
        animation, times, frame_dir, overwrite=True, sinks=lambda _: [morphed]
    ).names
    result.files += [frame_dir / n for n in names]
    result.files += [frame_dir / "frames.json", frame_dir / "motion.json"]
    log(f"morphed {len(morphed)} frames through {len(keyframes)} keyframes -> {frame_dir}")
    step("morph")

    # 7. rendering: a still, the paper's Figure 7 overlay, an animation, the viewer
    mid = morphed[len(morphed) // 4]
    still = render.render(mid)
    result.files.append(render.write_image(still, out / "frame.png"))
    overlay = render.render_overlay(prepared[0], prepared[1], mid)
    result.files.append(render.write_image(overlay, out / "overlay.png"))
    animations = [out / "morph.gif"]
    try:
        import imageio_ffmpeg  # noqa: F401

        animations.append(out / "morph.mp4")
    except ImportError:
        log("imageio-ffmpeg not installed: writing the GIF only (pip install 'facecloud[render]')")
    render.write_animation(morphed, animations, config.render)  # one rendering pass, both files
    result.files += animations
    viewer = out / "viewer.html"
    render.write_viewer(animation, viewer, times=times)  # each segment once
    result.files.append(viewer)
    step("render")
    return result
