"""Same viewpoint: a scan, its prepared cloud and a morph's t = 0 frame, each rendered by ``render``.

Run:  .venv/bin/python benchmarks/bench_viewpoint.py [--only 3GXDQET] [--keep DIR]

For every front -> capture pair of the ten RAP3DF people (``bench_real``'s
``TUNING_SUBJECTS`` and ``VALIDATION_SUBJECTS``, data under FACECLOUD_DATA or
../shared/data): ``facecloud render front_depth.png``, ``facecloud preprocess``
of the front then ``render`` of that PLY, and ``facecloud morph front capture``
(forced: a refused pair still has a t = 0 frame) then ``render frame_0000.ply``,
all through the library calls the CLI makes (:func:`facecloud.render.render_files`,
:class:`facecloud.io.outputs.FrameWriter`), 512 x 512, default view.
Prints per pair the silhouette IoU (non-background pixels) of the prepared
cloud's and the frame's render against the scan's, then per part the minimum
and median. ``--keep DIR`` keeps the three PNGs of each pair side by side.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

from bench_real import DATA, TUNING_SUBJECTS, VALIDATION_SUBJECTS, ten_captures
from facecloud.config import Config, RenderConfig
from facecloud.io import read, write
from facecloud.io.outputs import FrameWriter
from facecloud.pipeline import animate, prepare
from facecloud.render import render_files


def silhouette(png: Path) -> np.ndarray:
    """(H, W) bool: pixels unlike the background (the corner pixel's colour)."""
    img = np.asarray(Image.open(png).convert("RGB"))
    return (img != img[0, 0]).any(axis=2)


def iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def pair(subject: str, capture: str, work: Path, keep: Path | None) -> tuple[float, float]:
    """(IoU prepared vs scan, IoU t = 0 frame vs scan) of one front -> capture morph."""
    folder = DATA / "rap3df" / subject
    scan_path = folder / "front_depth.png"
    settings = RenderConfig()
    scan_png, prep_png, frame_png = work / "scan.png", work / "prep.png", work / "frame.png"
    render_files([scan_path], scan_png, settings)
    front = read(scan_path)
    prep_ply = work / "prep.ply"
    write(prepare(front, Config(), np.random.default_rng(0))[0], prep_ply)
    render_files([prep_ply], prep_png, settings)
    animation = animate([front, read(folder / f"{capture}_depth.png")], Config(), 0, force=True)
    frames = work / "frames"
    with FrameWriter(frames, overwrite=True, motion=animation) as writer:
        writer.write(animation.frame(0.0), 0.0)
    render_files([frames / "frame_0000.ply"], frame_png, settings)
    s = silhouette(scan_png)
    out = iou(s, silhouette(prep_png)), iou(s, silhouette(frame_png))
    if keep is not None:
        keep.mkdir(parents=True, exist_ok=True)
        strip = np.concatenate(
            [np.asarray(Image.open(p).convert("RGB")) for p in (scan_png, prep_png, frame_png)],
            axis=1,
        )
        name = f"{subject.removeprefix('subject_')}_front-{capture}.png"
        Image.fromarray(strip).save(keep / name)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--only", nargs="*", default=[], help="subjects whose name contains one")
    ap.add_argument("--keep", type=Path, default=None, help="folder for the side-by-side PNGs")
    args = ap.parse_args()
    parts = {"tuning": TUNING_SUBJECTS, "validation": VALIDATION_SUBJECTS}
    results: dict[str, list[tuple[float, float]]] = {p: [] for p in parts}
    print("part        pair                          prepared  frame t=0  (silhouette IoU)")
    with tempfile.TemporaryDirectory() as tmp:
        for part, subjects in parts.items():
            for subject in subjects:
                if args.only and not any(o in subject for o in args.only):
                    continue
                if not (DATA / "rap3df" / subject).is_dir():
                    print(f"# {subject}: not found under {DATA / 'rap3df'}", file=sys.stderr)
                    continue
                for capture in ten_captures(subject):
                    r = pair(subject, capture, Path(tmp), args.keep)
                    results[part].append(r)
                    name = f"{subject.removeprefix('subject_')} front->{capture}"
                    print(f"{part:<11} {name:<29} {r[0]:8.3f}  {r[1]:9.3f}", flush=True)
    for part, rs in results.items():
        if rs:
            a = np.asarray(rs)
            print(
                f"{part}: {len(rs)} pairs; prepared min {a[:, 0].min():.3f} median "
                f"{np.median(a[:, 0]):.3f}; frame t=0 min {a[:, 1].min():.3f} median "
                f"{np.median(a[:, 1]):.3f}"
            )


if __name__ == "__main__":
    main()
