"""Synthetic scans with their truth, the demo, and many morphs at once on Dask."""

from __future__ import annotations

import re
import sys
from pathlib import Path

import click

from facecloud.cli._common import (
    PATH,
    app,
    check_out_folder,
    config_option,
    print_json,
    read_settings,
    render_settings,
)
from facecloud.errors import InputError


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
    check_out_folder(out, "--out")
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
    print_json({"scans": files, "truth": None if truth is None else str(truth)})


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

    check_out_folder(out, "--out")
    check_frame_folder(out / "frames", overwrite=True)
    if frames < 2:
        raise InputError(f"--frames must be at least 2, got {frames}")
    cfg = read_settings(config)
    render_settings(config, {})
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
