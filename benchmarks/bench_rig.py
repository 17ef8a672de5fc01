"""The expression rig (issue #24): blends against the truth, and speed.

Quality: ICT-FaceKit (cm -> mm) scanned with the virtual range scanner
(:func:`facecloud.synthetic.scan_sequence`: 200 x 200, noise 0.15 mm, 0.3 %
outliers, 2 holes): the neutral and three expressions, each expression scan with
its own random head motion (up to 10 deg / 20 mm) away from the neutral's. The
expressions are linear blendshapes (``smile`` = mouthSmile_L + mouthSmile_R,
``jaw_open`` = jawOpen, ``brows_up`` = browInnerUp_L/R + browOuterUp_L/R), so any
mix has an exact true surface: the neutral mesh plus the weighted deltas, in the
neutral scan's frame. Two identities, reported apart: ``shared`` (ICT's generic
face: the one the project's suite uses) and ``held-out`` (the face through
``bench_morph.warp_identity``, a proxy for a person nobody tuned on; its
blendshapes are the warped expressions, mixed linearly).

Mixes: two halves (smile + jaw, jaw + brows), three at once, an exaggeration
(smile 1.3x), each one-hot; and apart (group ``half``, not in ``all``) each expression
alone at 0.5, the morph's half-way frame, which tells the local motion's share of a
mix's error from the mixing's. Methods:

* ``rig``     facecloud.Rig.build + blend (default settings, seed 0)
* ``oracle``  the neutral's preprocessed points at their true places in the mix: each
              scanned point moved by the true motion of its skin point (so it keeps
              the scan's noise, as every method that shows scanned points does)
* ``nn``      facecloud's rigid motion of each capture, then each neutral point's
              nearest expression point (the increments blended the same way)

Metrics (mm, lower is better):

* acc     mean distance of the shown points (opacity >= 0.5) to the true surface after
          a rigid snap onto it (as ``bench_morph``'s frames; printed in brackets and
          stored as ``acc_unsnapped``: without it, the capture's rigid error included);
          for ``rig`` also over its neutral points and its expression-only points apart
* blank%  points of the true surface that the scans saw (the neutral's and those
          of the expressions with a non-zero weight, at their true places in the
          mix) with no shown point within 2.5 spacings

Speed: a rig of ~40k points (the same ICT scans at 240 x 240 pixels, focal 1638 px): the median
time of ``Rig.blend``; ``facecloud animate`` of 100, 300 and 1000 frames (wall time,
peak RSS of the command).

Usage::

    .venv/bin/python benchmarks/bench_rig.py quality [--identity shared|held-out]
    .venv/bin/python benchmarks/bench_rig.py speed
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.spatial import cKDTree

from bench_morph import _B, DATA, apply, ict_landmarks, snap, surface_distance, warp_identity
from facecloud.cloud import as_rng, median_spacing
from facecloud.config import Config
from facecloud.global_motion import head_transform
from facecloud.pipeline import prepare_keyframes
from facecloud.rig import Rig
from facecloud.synthetic import default_camera, pose_in_front, scan_sequence, surface_points

EXPRESSIONS = {
    "smile": ("mouthSmile_L", "mouthSmile_R"),
    "jaw_open": ("jawOpen",),
    "brows_up": ("browInnerUp_L", "browInnerUp_R", "browOuterUp_L", "browOuterUp_R"),
}
MIXES = {
    "halves smile+jaw": ("halves", (0.5, 0.5, 0.0)),
    "halves jaw+brows": ("halves", (0.0, 0.5, 0.5)),
    "three at once": ("three", (0.6, 0.4, 0.7)),
    "smile 1.3x": ("exaggerate", (1.3, 0.0, 0.0)),
    "one-hot smile": ("one-hot", (1.0, 0.0, 0.0)),
    "one-hot jaw_open": ("one-hot", (0.0, 1.0, 0.0)),
    "one-hot brows_up": ("one-hot", (0.0, 0.0, 1.0)),
    # not mixes: one expression at half weight, the morph's frame at u = 0.5 (the same
    # increments), to tell the local motion's share from the mixing's
    "half smile": ("half", (0.5, 0.0, 0.0)),
    "half jaw_open": ("half", (0.0, 0.5, 0.0)),
    "half brows_up": ("half", (0.0, 0.0, 0.5)),
}
IDENTITIES = {"shared": (False, 500), "held-out": (True, 501)}


def blendshapes(warped: bool) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(neutral (V, 3), deltas (K, V, 3), triangles) in mm, y up; ``warped``: the
    held-out identity (each blendshape through :func:`warp_identity`)."""
    d = np.load(DATA / "ict_facekit" / "ict_face_region_expressions.npz")
    names = [str(n) for n in d["expression_names"]]
    N = d["neutral"] * 10.0
    shapes = [
        N + sum(d["expressions"][names.index(c)] * 10.0 - N for c in channels)
        for channels in EXPRESSIONS.values()
    ]
    if warped:
        N, shapes = warp_identity(N), [warp_identity(S) for S in shapes]
    return N, np.stack([S - N for S in shapes]), d["triangles"]


def scans(warped: bool, seed: int, camera=None):
    """The neutral + three expression scans of one identity, and what the truth needs."""
    N, D, tri = blendshapes(warped)
    P = pose_in_front(N, frame="y_up")
    clouds, _ = scan_sequence(
        [N, *(N + D)],
        tri,
        head_motion=(10.0, 20.0),
        rng=seed,
        T_camera_mesh=P,
        landmarks=ict_landmarks(),
        camera=camera,
    )
    return clouds, N, D, tri, P


def nn_increments(base, prepared, config, seed) -> np.ndarray:
    """(K, n, 3) the ICP + nearest-neighbour increments of the neutral's points."""
    gen = as_rng(seed)
    out = []
    for p in prepared:
        T = head_transform(base.cloud, p.cloud, config, gen, force=True)
        _, j = cKDTree(p.cloud.xyz).query(apply(T, base.cloud.xyz), workers=-1)
        out.append(apply(np.linalg.inv(T), p.cloud.xyz[j]) - base.cloud.xyz)
    return np.stack(out)


def quality(identity: str) -> dict:
    warped, seed = IDENTITIES[identity]
    clouds, N, D, tri, P = scans(warped, seed)
    config = Config()
    t0 = time.perf_counter()
    rig = Rig.build(clouds[0], clouds[1:], config, names=list(EXPRESSIONS), rng=0)
    build_s = time.perf_counter() - t0
    # the rig's neutral points, with their scan attributes (the same preparation)
    prepared = prepare_keyframes(clouds, config, as_rng(0))
    base = prepared[0].cloud
    n = rig.n_neutral
    assert np.array_equal(base.xyz, rig.xyz0[:n])
    spacing = median_spacing(base.xyz)
    nn = nn_increments(prepared[0], prepared[1:], config, 0)
    sources = [(c.attributes["face_index"], c.attributes["barycentric"]) for c in clouds]
    V0 = apply(P, N)  # the neutral mesh in its scan's frame
    rows = []
    for mix, (group, w) in MIXES.items():
        w = np.asarray(w)
        V = apply(P, N + np.tensordot(w, D, axes=1))  # the true surface, neutral's frame
        touched = np.unique(np.concatenate([f[f >= 0] for f, _ in sources]))
        faces = V[tri[touched]]
        tree = cKDTree(np.einsum("bk,fkd->fbd", _B, faces).reshape(-1, 3))
        seen = []
        for k, (f, b) in enumerate(sources):
            if k == 0 or w[k - 1] != 0:
                ok = f >= 0
                seen.append(surface_points(V, tri, f[ok], b[ok]))
        seen = np.vstack(seen)
        # the oracle: each scanned neutral point moved by its skin point's true motion
        skin = (V0, base.attributes["face_index"], base.attributes["barycentric"])
        motion = surface_points(V, tri, *skin[1:]) - surface_points(skin[0], tri, *skin[1:])
        good = np.isfinite(motion).all(axis=1)
        outs = {}
        blend = rig.blend(w)
        shown = np.asarray(blend.attributes["opacity"]) >= 0.5
        outs["rig"] = blend.xyz[shown]
        own = (rig.owner >= 0)[shown]  # the expressions' own points among those shown
        outs |= {
            "oracle": base.xyz[good] + motion[good],
            "nn": (base.xyz + np.tensordot(w, nn, axes=1)),
        }
        row = {"mix": mix, "group": group, "weights": w.tolist()}
        for method, pts in outs.items():
            raw = float(np.mean(surface_distance(pts, tree, faces)))
            pts = apply(snap(pts, tree), pts)  # as bench_morph's frames: a rigid snap first
            acc = float(np.mean(surface_distance(pts, tree, faces)))
            d, _ = cKDTree(pts).query(seen, workers=-1)
            row[method] = {
                "acc": acc,
                "acc_unsnapped": raw,
                "blank%": float(np.mean(d > 2.5 * spacing) * 100),
            }
            if method == "rig":  # the neutral's points and the expressions' own, apart
                dist = surface_distance(pts, tree, faces)
                row[method]["acc_neutral_points"] = float(np.mean(dist[~own]))
                row[method]["acc_own_points"] = float(np.mean(dist[own])) if own.any() else None
                row[method]["own_shown"] = int(own.sum())
        rows.append(row)
        print(
            f"{identity:8s} {mix:18s} "
            + "  ".join(
                f"{m} {row[m]['acc']:.3f} ({row[m]['acc_unsnapped']:.3f}) mm {row[m]['blank%']:5.2f} %"
                for m in ("rig", "oracle", "nn")
            ),
            flush=True,
        )
        r = row["rig"]
        own_acc = "-" if r["acc_own_points"] is None else f"{r['acc_own_points']:.3f}"
        print(
            f"{'':8s} {'':18s} rig's neutral points {r['acc_neutral_points']:.3f} mm, "
            f"its {r['own_shown']} expression-only points {own_acc} mm",
            flush=True,
        )
    summary = {}
    for group in ("all", "one-hot", "half"):  # "all": the mixes (not "half")
        sel = [r for r in rows if r["group"] == group or (group == "all" and r["group"] != "half")]
        s = {}
        for method in ("rig", "oracle", "nn"):
            s[method] = {
                "acc": float(np.mean([r[method]["acc"] for r in sel])),
                **(
                    {
                        "acc_neutral_points": float(
                            np.mean([r["rig"]["acc_neutral_points"] for r in sel])
                        )
                    }
                    if method == "rig"
                    else {}
                ),
                "acc_unsnapped": float(np.mean([r[method]["acc_unsnapped"] for r in sel])),
                "blank%": float(np.mean([r[method]["blank%"] for r in sel])),
            }
        for method in ("rig", "nn"):
            s[f"{method}/oracle"] = {
                "acc": s[method]["acc"] / s["oracle"]["acc"],
                "acc_unsnapped": s[method]["acc_unsnapped"] / s["oracle"]["acc_unsnapped"],
                "blank%": s[method]["blank%"] / max(s["oracle"]["blank%"], 1e-9),
                "worst acc": max(r[method]["acc"] / r["oracle"]["acc"] for r in sel),
            }
        summary[group] = s
    out = {
        "identity": identity,
        "points": len(rig),
        "neutral_points": n,
        "spacing": spacing,
        "build_s": build_s,
        "mixes": rows,
        "summary": summary,
    }
    for group, s in summary.items():
        print(
            f"{identity:8s} {group:8s} rig/oracle acc {s['rig/oracle']['acc']:.3f}x "
            f"(unsnapped {s['rig/oracle']['acc_unsnapped']:.3f}x; its neutral points "
            f"{s['rig']['acc_neutral_points'] / s['oracle']['acc']:.3f}x) "
            f"(worst {s['rig/oracle']['worst acc']:.3f}x) blanks {s['rig/oracle']['blank%']:.2f}x; "
            f"nn/oracle acc {s['nn/oracle']['acc']:.3f}x blanks {s['nn/oracle']['blank%']:.2f}x",
            flush=True,
        )
    return out


def speed() -> dict:
    camera = default_camera(240, 240, 1400.0 * 1.17)
    clouds = scans(False, 500, camera)[0]
    t0 = time.perf_counter()
    rig = Rig.build(clouds[0], clouds[1:], names=list(EXPRESSIONS), rng=0)
    build_s = time.perf_counter() - t0
    w = np.array([0.6, 0.4, 0.7])
    rig.blend(w)
    times = []
    for i in range(50):
        t = time.perf_counter()
        rig.blend(w * (1 + 0.01 * i))
        times.append(time.perf_counter() - t)
    out = {
        "points": len(rig),
        "build_s": build_s,
        "blend_ms_median": 1000 * float(np.median(times)),
        "blend_ms_max": 1000 * float(np.max(times)),
    }
    print(
        f"rig of {len(rig)} points, built in {build_s:.1f} s; blend median "
        f"{out['blend_ms_median']:.1f} ms, max {out['blend_ms_max']:.1f} ms",
        flush=True,
    )
    with tempfile.TemporaryDirectory(dir=os.environ.get("TMPDIR")) as tmp:
        tmp = Path(tmp)
        rig.save(tmp / "face.rig.npz")
        for frames in (100, 300, 1000):
            tau = np.linspace(0.0, 1.0, frames)
            track = tmp / f"track{frames}.csv"
            lines = ["time,smile,jaw_open,brows_up"] + [
                f"{t:.4f},{np.sin(np.pi * t):.4f},{0.5 * t:.4f},{1.3 * (1 - t):.4f}" for t in tau
            ]
            track.write_text("\n".join(lines) + "\n")
            cmd = [
                "/usr/bin/time",
                "-f",
                "%M",
                sys.executable,
                "-m",
                "facecloud",
                "animate",
                str(tmp / "face.rig.npz"),
                "--track",
                str(track),
                "--out",
                str(tmp / f"frames{frames}"),
            ]
            t = time.perf_counter()
            run = subprocess.run(cmd, capture_output=True, text=True)
            wall = time.perf_counter() - t
            assert run.returncode == 0, run.stderr
            rss_mb = int(run.stderr.strip().splitlines()[-1]) / 1024  # GNU time: peak RSS, KiB
            out[f"animate_{frames}_s"] = wall
            out[f"animate_{frames}_peak_rss_mb"] = rss_mb
            print(f"animate {frames} frames: {wall:.2f} s, peak RSS {rss_mb:.0f} MB", flush=True)
            shutil.rmtree(tmp / f"frames{frames}")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("what", choices=("quality", "speed"))
    ap.add_argument("--identity", choices=tuple(IDENTITIES), default=None)
    ap.add_argument("--json", type=Path, default=None, help="Also write the results here.")
    args = ap.parse_args()
    if args.what == "quality":
        ids = [args.identity] if args.identity else list(IDENTITIES)
        result = [quality(i) for i in ids]
    else:
        result = speed()
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
