"""Reading speed: facecloud.io.read against plyfile / Open3D / trimesh on the same files.

Run: .venv/bin/python benchmarks/bench_io.py [--points 1000000] [--repeat 5]

Files: the spacetime neutral face (450 kB ascii PLY, 7118 vertices + faces)
from ../shared/data (FACECLOUD_DATA overrides), a rap3df range image, and
synthetic 1M-point clouds (xyz + normals + rgb) written by facecloud in a
temporary folder. Reported: median wall time of ``--repeat`` runs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
import warnings
from collections.abc import Callable
from pathlib import Path

import numpy as np

from facecloud.cloud import PointCloud
from facecloud.io import read, write

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("FACECLOUD_DATA", ROOT.parent / "shared" / "data"))


def _median_ms(fn: Callable[[], object], repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return 1000.0 * statistics.median(times)


def _peers(path: Path) -> dict[str, Callable[[], object]]:
    out: dict[str, Callable[[], object]] = {}
    ext = path.suffix
    if ext == ".ply":
        import plyfile

        out["plyfile"] = lambda: np.array(
            plyfile.PlyData.read(str(path))["vertex"].data
        )  # copy: force the read
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import open3d as o3d
        if ext in (".ply", ".pcd", ".xyz"):
            out["open3d"] = lambda: np.asarray(o3d.io.read_point_cloud(str(path)).points)
    except ImportError:
        pass
    try:
        import trimesh

        if ext == ".ply":
            out["trimesh"] = lambda: trimesh.load(str(path), process=False)
    except ImportError:
        pass
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--points", type=int, default=1_000_000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args()
    rng = np.random.default_rng(0)
    n = args.points
    normals = rng.normal(size=(n, 3))
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    cloud = PointCloud(
        xyz=rng.normal(size=(n, 3)) * 100 + [0, 0, 1200], normals=normals, colors=rng.random((n, 3))
    )
    print(f"load: {os.getloadavg()[0]:.2f} (1-min average, 2 cores)")
    print("| file | size | facecloud.io.read | peers |")
    print("|---|---|---|---|")
    with tempfile.TemporaryDirectory() as d:
        files = []
        st = DATA / "spacetime_faces" / "neutral.ply"
        if st.exists():
            files.append((st, "spacetime neutral, ascii PLY, 7118 v + faces"))
        rap = DATA / "rap3df" / "subject_1NDPQ4Y" / "front_depth.png"
        if rap.exists():
            files.append((rap, "rap3df front, 119x149 depth + colour PNG"))
        for name, binary, label in [
            ("big_bin.ply", True, f"{n:,} pts xyz+n+rgb, binary PLY"),
            ("big_asc.ply", False, f"{n:,} pts xyz+n+rgb, ascii PLY"),
            ("big_bin.pcd", True, f"{n:,} pts xyz+n+rgb, binary PCD"),
            ("big.xyz", True, f"{n:,} pts xyz+n+rgb, XYZ text"),
            ("big.npz", True, f"{n:,} pts xyz+n+rgb, NPZ"),
        ]:
            p = Path(d) / name
            t = time.perf_counter()
            write(cloud, p, binary=binary)
            print(f"<!-- wrote {name} in {1000 * (time.perf_counter() - t):.0f} ms -->")
            files.append((p, label))
        for path, label in files:
            ours = _median_ms(lambda path=path: read(path), args.repeat)
            peers = ", ".join(
                f"{k} {_median_ms(f, args.repeat):.0f} ms" for k, f in _peers(path).items()
            )
            size = path.stat().st_size
            print(f"| {label} | {size / 1e6:.3g} MB | {ours:.1f} ms | {peers or '-'} |")


if __name__ == "__main__":
    main()
