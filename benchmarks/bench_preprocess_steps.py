"""What each preprocessing step removes, on virtual scans (truth known) and on real Kinect captures.

Virtual scans (``facecloud.synthetic.scan``, 200 x 200, 0.5 % injected outliers): each
scan point carries its true surface point (``face_index`` + ``barycentric``), so a point's
error is its distance to the true surface. Per step: the points removed, how many were
injected outliers, and how many clean points with an error below 0.5 mm (reliable surface)
went with them.

Real captures (``../shared/data/rap3df``, or ``$FACECLOUD_DATA``): no truth; per step the
share of the raw points removed, and ``rawcov``: the share of the raw depth cloud within one
raw spacing of a kept point (1 - that is the surface preprocessing lost).

Two settings: ``flying`` (the default: range images lose only their flying pixels, on
neither side of a depth discontinuity) and ``band`` (a band of 2 spacings along every
hole, the image edge and every depth discontinuity, the former default).

Usage::

    .venv/bin/python benchmarks/bench_preprocess_steps.py
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from facecloud import synthetic
from facecloud.config import PreprocessConfig
from facecloud.io import read
from facecloud.preprocess import preprocess

DATA = Path(
    os.environ.get("FACECLOUD_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)
SETTINGS = {
    "flying": PreprocessConfig(),
    "band": PreprocessConfig(flying_pixels=False, range_boundary_spacings=2.0),
}


def virtual(setting: str, seeds: range) -> dict[str, float]:
    """Sums over virtual scans of the removed points per step, split by truth."""
    out: dict[str, float] = {"points": 0, "outliers": 0, "reliable": 0}
    for seed in seeds:
        mesh = synthetic.face_mesh(
            synthetic.Expression.of(["neutral", "smile", "jaw_open"][seed % 3])
        )
        pose = synthetic.default_face_pose()
        scan = synthetic.scan(mesh, T_camera_mesh=pose, rng=seed, outlier_fraction=0.005)
        bad = np.asarray(scan.attributes["outlier"], bool)
        vertices = mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
        true = synthetic.surface_points(
            vertices, mesh.triangles, scan.attributes["face_index"], scan.attributes["barycentric"]
        )
        err = np.where(bad | np.isnan(true[:, 0]), np.inf, np.linalg.norm(scan.xyz - true, axis=1))
        reliable = err < 0.5
        marks = {"index": np.arange(len(scan))}
        cloud = scan.with_attributes(**marks)
        removed: dict[str, int] = {}
        # one step at a time: which points does each remove (the same chain, cumulatively)
        before = np.arange(len(scan))
        for step, cfg in _chain(SETTINGS[setting]):
            kept = preprocess(cloud, cfg, rng=0, removed=removed)[1]
            gone = np.setdiff1d(before, kept)
            out[f"{step} removed"] = out.get(f"{step} removed", 0) + len(gone)
            out[f"{step} outliers"] = out.get(f"{step} outliers", 0) + int(bad[gone].sum())
            out[f"{step} reliable"] = out.get(f"{step} reliable", 0) + int(reliable[gone].sum())
            before = kept
        out["points"] += len(scan)
        out["outliers"] += int(bad.sum())
        out["reliable"] += int(reliable.sum())
    return out


def _chain(full: PreprocessConfig):
    """The cumulative configs: outliers only, + border step, + resampling (the full chain)."""
    import dataclasses

    none = dataclasses.replace(
        full,
        flying_pixels=False,
        range_boundary_spacings=0.0,
        boundary_spacings=0.0,
        resample=False,
    )
    border = dataclasses.replace(full, resample=False)
    return [("outliers", none), ("border", border), ("resample", full)]


def real(setting: str) -> list[tuple[str, int, dict[str, int], float]]:
    rows = []
    for depth in sorted((DATA / "rap3df").glob("subject_*/*_depth.png")):
        cloud = read(depth)
        removed: dict[str, int] = {}
        clean, _ = preprocess(cloud, SETTINGS[setting], rng=0, removed=removed)
        d, _ = cKDTree(cloud.xyz).query(cloud.xyz, k=2)
        s = float(np.median(d[:, 1]))
        near, _ = cKDTree(clean.xyz).query(cloud.xyz)
        rows.append(
            (
                f"{depth.parent.name[8:]} {depth.stem[:-6]}",
                len(cloud),
                removed,
                float(np.mean(near <= s)),
            )
        )
    return rows


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument(
        "--seeds", type=int, default=6, help="virtual scans (neutral, smile, jaw_open, ...)"
    )
    args = p.parse_args()
    print("## Virtual scans (truth known)\n")
    print("| setting | step | removed % of points | of them outliers | reliable surface lost % |")
    print("|---|---|---|---|---|")
    for setting in SETTINGS:
        v = virtual(setting, range(args.seeds))
        for step in ("outliers", "border", "resample"):
            print(
                f"| {setting} | {step} | {100 * v[f'{step} removed'] / v['points']:.2f} "
                f"| {v[f'{step} outliers']:.0f} of {v['outliers']:.0f} "
                f"| {100 * v[f'{step} reliable'] / v['reliable']:.2f} |"
            )
    print("\n## Real captures (rap3df)\n")
    print("| setting | capture | raw points | removed per step (% of raw) | rawcov % |")
    print("|---|---|---|---|---|")
    for setting in SETTINGS:
        for name, n, removed, cov in real(setting):
            steps = ", ".join(f"{k} {100 * v / n:.1f}" for k, v in removed.items() if v)
            print(f"| {setting} | {name} | {n} | {steps} | {100 * cov:.1f} |")


if __name__ == "__main__":
    main()
