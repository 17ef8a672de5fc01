"""Speed of the synthetic face and the virtual range scanner (facecloud.synthetic).

Cases (all 200 x 200 range images, default camera, face at ~1.5 m):

* ``face_mesh``  building the procedural face (51k vertices, 99k triangles at the
  default resolution 240): ``cold`` includes the cached topology, ``warm`` is
  one more expression of the same resolution.
* ``render``     :func:`render_range_image` of the procedural face, the Spacetime
  Faces neutral mesh (14k triangles) and the ICT-FaceKit face region (18k).
* ``scan``       :func:`scan` of the procedural face (render + noise, outliers, holes).
* ``scan_pair``  :func:`scan_pair` neutral -> smile, both scans + the truth both ways.

Each timing is the median of ``--repeats`` runs in one process.

Usage::

    .venv/bin/python benchmarks/bench_synthetic.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

import numpy as np

from facecloud import synthetic as syn
from facecloud.io import load_ict, load_mesh_ply
from facecloud.synthetic.topology import face_topology

DATA = Path(
    os.environ.get("FACECLOUD_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data")
)


def timed(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    r = args.repeats
    rows = []

    def cold():
        face_topology.cache_clear()
        syn.face_mesh("smile")

    rows.append(("face_mesh cold (topology + smile)", timed(cold, r), ""))
    syn.face_mesh()
    m = syn.face_mesh("smile")
    rows.append(("face_mesh warm (smile)", timed(lambda: syn.face_mesh("smile"), r), ""))
    pose = syn.default_face_pose()
    ri = syn.render_range_image(m.vertices, m.triangles, colors=m.colors, T_camera_mesh=pose)
    rows.append(
        (
            f"render procedural ({len(m.triangles)} tris, {ri.valid.sum()} hits)",
            timed(
                lambda: syn.render_range_image(
                    m.vertices, m.triangles, colors=m.colors, T_camera_mesh=pose
                ),
                r,
            ),
            "",
        )
    )
    st = DATA / "spacetime_faces" / "neutral.ply"
    if st.exists():
        V, F = load_mesh_ply(st)
        T = syn.pose_in_front(V, roll=90.0)
        ri = syn.render_range_image(V, F, T_camera_mesh=T)
        rows.append(
            (
                f"render spacetime ({len(F)} tris, {ri.valid.sum()} hits)",
                timed(lambda: syn.render_range_image(V, F, T_camera_mesh=T), r),
                "",
            )
        )
    ict = DATA / "ict_facekit" / "ict_face_region_expressions.npz"
    if ict.exists():
        Vi, Fi = load_ict(ict)
        Ti = syn.pose_in_front(Vi)
        ri = syn.render_range_image(Vi, Fi, T_camera_mesh=Ti)
        rows.append(
            (
                f"render ict ({len(Fi)} tris, {ri.valid.sum()} hits)",
                timed(lambda: syn.render_range_image(Vi, Fi, T_camera_mesh=Ti), r),
                "",
            )
        )
    c = syn.scan(m, rng=0)
    rows.append((f"scan procedural ({len(c)} points)", timed(lambda: syn.scan(m, rng=0), r), ""))
    rows.append(
        (
            "scan_pair neutral -> smile",
            timed(lambda: syn.scan_pair("neutral", "smile", rng=0), r),
            "",
        )
    )
    # accuracy of the ground truth (not timed)
    clean = syn.scan(m, noise=0.0, outlier_fraction=0.0, holes=0)
    Vc = m.vertices @ pose[:3, :3].T + pose[:3, 3]
    a = clean.attributes
    err = np.abs(
        syn.surface_points(Vc, m.triangles, a["face_index"], a["barycentric"]) - clean.xyz
    ).max()
    print(f"load: {os.getloadavg()[0]:.2f} (1-min average), repeats {r}\n")
    print("| case | median time |")
    print("|---|---|")
    for name, t, _ in rows:
        print(f"| {name} | {t * 1000:.0f} ms |")
    print(f"\nsurface_points vs noiseless scan: max |error| = {err:.2e} mm")


if __name__ == "__main__":
    main()
