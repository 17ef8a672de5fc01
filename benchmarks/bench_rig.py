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
          for ``rig`` also over its neutral points and its expressions' rows apart
* blank%  points of the true surface that the scans saw (the neutral's and those
          of the expressions with a non-zero weight, at their true places in the
          mix) with no shown point within 2.5 spacings

With ``--texture`` every scan carries a skin texture that moves with the skin (per-vertex
colours: a smoothed random grey field, 20 % contrast, on a skin tone; :func:`skin_texture`), as
real captures carry colour: the patch stage's photometric rows then see the skin slide.

Slide (``slide``): how much of the skin's true slide along the surface the mixes need, and
which slide the scans' shapes prefer. Each expression's landings put at a fraction ``f`` of
the true motion and back on the true expression surface (exact closest points; the
neutral scan's noise kept), then: the mixes' accuracy over the neutral points / the
oracle's, each one-hot's correspondence error, and the distortion of each expression's map
over the 8-nearest-neighbour graph of the neutral's clean points where the skin moves > 3 mm
(edge strain, mean ``| |e'| / |e| - 1 |``; ARAP energy, ``sum |e' - R e|^2 / sum |e|^2`` with
each point's best rotation ``R``, what as-rigid-as-possible and embedded-deformation priors
minimise).

Speed: a rig of ~40k points (the same ICT scans at 240 x 240 pixels, focal 1638 px): the median
time of ``Rig.blend``; ``facecloud animate`` of 100, 300 and 1000 frames (wall time,
peak RSS of the command).

Real captures (``real``): the ten RAP3DF people of ``bench_real.py`` (its tuning and
validation parts, reported apart), each a rig of its front (the neutral) and every other
capture. No truth: a one-hot blend at w = 1 against the capture it names, moved into the
neutral's head frame by the rig's head motion (both prepared as the rig prepares them):
of the shown points (opacity >= 0.5), those farther than 1.5 of the capture's spacings from
its points, split in *off* (where the capture's sensor could have seen them) and *filled*
(facing away from it by more than 75 deg, or more than 3 spacings behind the capture's
surface along its rays: :func:`unseen_by`), shares of the shown points; *uncovered*, the
share of the capture's points with no shown point within 2.5 spacings. The blends at 0.5, 1 and 1.3 of each capture, the mix of every
expression at 0.5 and the neutral scan are rendered with the neutral's view (``fit_camera``,
512 x 512), their *speckle* and *gaps* per mille of the face as ``bench_real.py`` counts
them (under-covered pixels in blobs at most 3 raw spacings wide, and wider: cracks, and
tears or missing data), and *missing*, the share of the neutral's render (its silhouette,
holes filled) that the blend's leaves uncovered (a turned capture's far side; also the
face's own change of outline); ``--renders DIR`` keeps the renders, to look at.

Usage::

    .venv/bin/python benchmarks/bench_rig.py real [--only 3GXDQET,...] [--renders DIR]
    .venv/bin/python benchmarks/bench_rig.py quality [--identity shared|held-out] [--texture]
    .venv/bin/python benchmarks/bench_rig.py slide [--identity shared|held-out]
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

from bench_morph import (
    _B,
    DATA,
    apply,
    ict_landmarks,
    skin_texture,
    snap,
    surface_distance,
    warp_identity,
)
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


def scans(warped: bool, seed: int, camera=None, texture: bool = False):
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
        colors=skin_texture(N) if texture else None,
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


def _mean_shown(values: list[float]) -> float:
    """The mean of the values that are not NaN (NaN: nothing of that kind shown), or NaN."""
    shown = [v for v in values if not np.isnan(v)]
    return float(np.mean(shown)) if shown else float("nan")


def quality(identity: str, texture: bool = False) -> dict:
    warped, seed = IDENTITIES[identity]
    clouds, N, D, tri, P = scans(warped, seed, texture=texture)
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
                # NaN where none is shown (a one-hot blend shows the expression's scan)
                row[method]["acc_neutral_points"] = (
                    float(np.mean(dist[~own])) if (~own).any() else float("nan")
                )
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
            f"its {r['own_shown']} rows of the expressions {own_acc} mm",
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
                        "acc_neutral_points": _mean_shown(
                            [r["rig"]["acc_neutral_points"] for r in sel]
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
        "texture": texture,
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


def closest_on_triangles(p, a, b, c):
    """The closest point to ``p`` on each triangle ``(a, b, c)`` (arrays (..., 3); Ericson 2004, 5.1.5)."""

    def dot(u, v):
        return np.einsum("...d,...d->...", u, v)

    ab, ac = b - a, c - a
    d1, d2 = dot(ab, p - a), dot(ac, p - a)
    d3, d4 = dot(ab, p - b), dot(ac, p - b)
    d5, d6 = dot(ab, p - c), dot(ac, p - c)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    denom = np.maximum(va + vb + vc, 1e-300)
    out = a + (vb / denom)[..., None] * ab + (vc / denom)[..., None] * ac  # inside
    # the edges, then the corners, each overriding what it covers
    s = (d4 - d3) / np.maximum((d4 - d3) + (d5 - d6), 1e-300)
    out = np.where(
        ((va <= 0) & (d4 >= d3) & (d5 >= d6))[..., None], b + s[..., None] * (c - b), out
    )
    s = d2 / np.maximum(d2 - d6, 1e-300)
    out = np.where(((vb <= 0) & (d2 >= 0) & (d6 <= 0))[..., None], a + s[..., None] * ac, out)
    s = d1 / np.maximum(d1 - d3, 1e-300)
    out = np.where(((vc <= 0) & (d1 >= 0) & (d3 <= 0))[..., None], a + s[..., None] * ab, out)
    out = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, out)
    return np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, out)


def closest_on_mesh(V, tri, x, k: int = 12) -> np.ndarray:
    """Each point of ``x`` (n, 3) moved to its closest point on the mesh ``(V, tri)`` (among
    the triangles of its ``k`` nearest dense samples)."""
    faces = V[tri]
    _, j = cKDTree(np.einsum("bk,fkd->fbd", _B, faces).reshape(-1, 3)).query(x, k=k, workers=-1)
    f = faces[j // len(_B)]  # (n, k, 3, 3)
    p = np.broadcast_to(x[:, None], (*f.shape[:2], 3))
    q = closest_on_triangles(p, f[..., 0, :], f[..., 1, :], f[..., 2, :])
    return q[np.arange(len(x)), np.argmin(np.linalg.norm(q - p, axis=2), axis=1)]


def distortion(p: np.ndarray, q: np.ndarray, nb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per point of the map ``p -> q`` over the graph ``nb`` (n, k): (edge strain, ARAP energy)."""
    E0, E = p[nb] - p[:, None], q[nb] - q[:, None]
    L0 = np.linalg.norm(E0, axis=2)
    strain = np.abs(np.linalg.norm(E, axis=2) / L0 - 1.0).mean(axis=1)
    U, _, Vt = np.linalg.svd(np.einsum("nki,nkj->nij", E0, E))  # best rotation R = V U^T
    Vt[:, 2] *= np.sign(np.linalg.det(U @ Vt))[:, None]
    R = np.einsum("nji,nkj->nik", Vt, U)
    arap = np.sum(np.linalg.norm(E - np.einsum("nij,nkj->nki", R, E0), axis=2) ** 2, axis=1)
    return strain, arap / np.sum(L0**2, axis=1)


SLIDES = (1.0, 0.95, 0.9, 0.85, 0.8, 0.67, 0.5, 0.0)


def slide(identity: str) -> dict:
    warped, seed = IDENTITIES[identity]
    clouds, N, D, tri, P = scans(warped, seed)
    base = prepare_keyframes(clouds, Config(), as_rng(0))[0].cloud
    f_idx, bary = base.attributes["face_index"], base.attributes["barycentric"]
    clean = surface_points(apply(P, N), tri, f_idx, bary)
    ok = np.isfinite(clean).all(axis=1)
    clean, noise = clean[ok], base.xyz[ok] - clean[ok]
    surfaces = [apply(P, N + D[k]) for k in range(len(EXPRESSIONS))]
    motion = [surface_points(V, tri, f_idx[ok], bary[ok]) - clean for V in surfaces]
    _, nb = cKDTree(clean).query(clean, k=9)
    nb = nb[:, 1:]
    mixes = {m: np.asarray(w) for m, (g, w) in MIXES.items() if g != "half"}
    refs = {}
    for mix, w in mixes.items():
        V = apply(P, N + np.tensordot(w, D, axes=1))
        faces = V[tri]
        refs[mix] = (cKDTree(np.einsum("bk,fkd->fbd", _B, faces).reshape(-1, 3)), faces)
    rows = []
    for f in SLIDES:
        land = [
            clean + m if f == 1.0 else closest_on_mesh(V, tri, clean + f * m)
            for V, m in zip(surfaces, motion, strict=True)
        ]
        row = {"f": f}
        for name, m, q in zip(EXPRESSIONS, motion, land, strict=True):
            moving = np.linalg.norm(m, axis=1) > 3.0
            strain, arap = distortion(clean, q, nb)
            err = np.linalg.norm(q - clean - m, axis=1)
            row[name] = {
                "corr": float(err.mean()),
                "corr_moving": float(err[moving].mean()),
                "strain%": float(100 * strain[moving].mean()),
                "arap%": float(100 * arap[moving].mean()),
            }
        accs = []
        for mix, w in mixes.items():
            tree, faces = refs[mix]
            for pts in (
                clean + noise + sum(wk * (q - clean) for wk, q in zip(w, land, strict=True)),
                clean + noise + sum(wk * m for wk, m in zip(w, motion, strict=True)),
            ):
                accs.append(
                    float(np.mean(surface_distance(apply(snap(pts, tree), pts), tree, faces)))
                )
        row["mixes/oracle"] = float(np.mean(accs[0::2]) / np.mean(accs[1::2]))
        rows.append(row)
        print(
            f"{identity:8s} f {f:.2f}: mixes / oracle {row['mixes/oracle']:.3f}x; "
            + "; ".join(
                f"{n} corr {row[n]['corr_moving']:.2f} mm, strain {row[n]['strain%']:.1f} %, "
                f"ARAP {row[n]['arap%']:.2f} %"
                for n in EXPRESSIONS
            ),
            flush=True,
        )
    return {"identity": identity, "rows": rows}


def unseen_by(capture, T, x, normals, spacing: float) -> np.ndarray:
    """Which points ``x`` (neutral's head frame, (m, 3), with unit ``normals``) the
    capture's sensor could not have seen once moved by ``T`` (neutral -> capture): facing
    it at more than 75 deg, or projecting within 1.5 pixels of a capture point more than
    3 ``spacing`` nearer to the sensor (behind the capture's surface)."""
    cam = capture.camera
    p = apply(T, x)
    ray = cam.position - p
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    facing = np.einsum("ij,ij->i", normals @ T[:3, :3].T, ray) >= np.cos(np.radians(75.0))
    Tc = np.linalg.inv(cam.T_cloud_camera)

    def uvz(q):
        c = apply(Tc, q)
        return np.column_stack([cam.fx * c[:, 0] / c[:, 2], cam.fy * c[:, 1] / c[:, 2]]), c[:, 2]

    (uv_c, z_c), (uv_x, z_x) = uvz(capture.xyz), uvz(p)
    d, j = cKDTree(uv_c).query(uv_x, distance_upper_bound=1.5, workers=-1)
    hit = np.isfinite(d)
    behind = np.zeros(len(x), dtype=bool)
    behind[hit] = z_x[hit] > z_c[j[hit]] + 3.0 * spacing
    return ~facing | behind


def real(only: str, renders: Path | None) -> dict:
    """The one-hot blends of rigs of the RAP3DF people against their captures, and the
    blends' renders (see the module docstring); returns {"rows": [...] (per capture),
    "blends": [...] (per render), "parts": {part: means}}."""
    import imageio.v3 as iio

    import facecloud
    from bench_real import (
        RENDER_SIZE,
        TUNING_SUBJECTS,
        VALIDATION_SUBJECTS,
        per_mille,
        speckle_masks,
    )
    from facecloud.render import fit_camera, render
    from facecloud.results import shown_points

    rows, blends = [], []
    for subject in (*TUNING_SUBJECTS, *VALIDATION_SUBJECTS):
        folder = DATA / "rap3df" / subject
        if not folder.is_dir() or (only and not any(o in subject for o in only.split(","))):
            continue
        part = "validation" if subject in VALIDATION_SUBJECTS else "tuning"
        names = sorted(p.name[: -len("_depth.png")] for p in folder.glob("*_depth.png"))
        names = [n for n in names if n != "front"]
        scans = [facecloud.read(folder / f"{n}_depth.png") for n in ("front", *names)]
        config = Config()
        rig = Rig.build(scans[0], scans[1:], config, names=names, rng=0, force=True)
        prepared = prepare_keyframes(scans, config, as_rng(0))
        for k, name in enumerate(names):
            capture = prepared[k + 1].cloud
            y = apply(np.linalg.inv(rig.T_expression_neutral[k]), capture.xyz)
            s = median_spacing(capture.xyz)
            blend = rig.blend(np.eye(len(names))[k])
            on = np.asarray(blend.attributes["opacity"]) >= 0.5
            x = blend.xyz[on]
            away = cKDTree(y).query(x, workers=-1)[0] > 1.5 * s
            hid = unseen_by(capture, rig.T_expression_neutral[k], x, blend.normals[on], s)
            off = float(np.mean(away & ~hid) * 100)
            filled = float(np.mean(away & hid) * 100)
            uncovered = float(np.mean(cKDTree(x).query(y, workers=-1)[0] > 2.5 * s) * 100)
            rows.append(
                {
                    "subject": subject[8:],
                    "capture": name,
                    "part": part,
                    "off%": off,
                    "filled%": filled,
                    "uncovered%": uncovered,
                    "shown": len(x),
                    "capture_points": len(y),
                }
            )
            print(
                f"{part:10s} {subject[8:]:10s} {name:8s} shown {len(x):6d} (capture {len(y):6d}): "
                f"off {off:5.2f} %  filled {filled:5.2f} %  uncovered {uncovered:5.2f} %",
                flush=True,
            )
        # the blends' renders against the neutral scan's (bench_real.py's speckle and gaps)
        neutral = prepared[0].cloud
        cam = fit_camera(neutral, width=RENDER_SIZE, height=RENDER_SIZE)
        Tc = np.linalg.inv(cam.T_cloud_camera)
        spacing_px = (
            median_spacing(neutral.xyz)
            * cam.fx
            / float(np.median(neutral.xyz @ Tc[2, :3] + Tc[2, 3]))
        )
        eye = np.eye(len(names))
        weights = {"scan": None, "all_0.5": np.full(len(names), 0.5)}
        weights |= {f"{n}_{w:g}": w * eye[k] for k, n in enumerate(names) for w in (0.5, 1, 1.3)}
        for label, w in weights.items():
            if w is None:
                cloud = neutral
            else:
                cloud = rig.blend(w)
                cloud = shown_points(cloud, cloud.attributes["opacity"])
            image = render(cloud, cam, return_alpha=True)
            face, speck, gaps = speckle_masks(image, spacing_px)
            if w is None:
                scan_face = face
            kind = label if label in ("scan", "all_0.5") else "w=" + label.rsplit("_", 1)[1]
            blends.append(
                {
                    "subject": subject[8:],
                    "part": part,
                    "blend": label,
                    "kind": kind,
                    "speckle": per_mille(speck, face),
                    "gaps": per_mille(gaps, face),
                    "missing": per_mille(scan_face & (image[..., 3] < 128), scan_face),
                }
            )
            if renders is not None:
                renders.mkdir(parents=True, exist_ok=True)
                iio.imwrite(renders / f"{subject[8:]}_{label}.png", image[..., :3])
    parts = {}
    for part in ("tuning", "validation"):
        sel = [r for r in rows if r["part"] == part]
        if not sel:
            continue
        keys = ("off%", "filled%", "uncovered%")
        parts[part] = {k: float(np.mean([r[k] for r in sel])) for k in keys}
        worst = max(r["off%"] for r in sel)
        print(
            f"{part:10s} {len(sel)} captures: off {parts[part]['off%']:.2f} % (worst "
            f"{worst:.2f}), filled {parts[part]['filled%']:.2f} % (most "
            f"{max(r['filled%'] for r in sel):.2f}), uncovered {parts[part]['uncovered%']:.2f} %"
        )
        for kind in ("scan", "w=0.5", "w=1", "w=1.3", "all_0.5"):
            sel = [b for b in blends if b["part"] == part and b["kind"] == kind]
            sp, gp = [b["speckle"] for b in sel], [b["gaps"] for b in sel]
            ms = [b["missing"] for b in sel]
            parts[part][kind] = {
                "speckle": float(np.mean(sp)),
                "gaps": float(np.mean(gp)),
                "missing": float(np.mean(ms)),
            }
            print(
                f"{part:10s} {kind:8s} renders ({len(sel)}): speckle {np.mean(sp):.3f} per mille "
                f"(worst {max(sp):.3f}), gaps {np.mean(gp):.2f} (worst {max(gp):.2f}), "
                f"missing {np.mean(ms):.1f} (worst {max(ms):.1f})"
            )
    return {"rows": rows, "blends": blends, "parts": parts}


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
    ap.add_argument("what", choices=("quality", "slide", "speed", "real"))
    ap.add_argument("--only", default="", help="real: comma-separated subject ids")
    ap.add_argument("--renders", type=Path, default=None, help="real: render blends here")
    ap.add_argument("--identity", choices=tuple(IDENTITIES), default=None)
    ap.add_argument("--texture", action="store_true", help="quality: scans with a skin texture")
    ap.add_argument("--json", type=Path, default=None, help="Also write the results here.")
    args = ap.parse_args()
    ids = [args.identity] if args.identity else list(IDENTITIES)
    if args.what == "quality":
        result = [quality(i, args.texture) for i in ids]
    elif args.what == "slide":
        result = [slide(i) for i in ids]
    elif args.what == "real":
        result = real(args.only, args.renders)
    else:
        result = speed()
    if args.json:
        args.json.write_text(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
