"""Preprocessing: outliers, small clusters, border trimming, crop, uniform density, composition.

Test scans are built here from an analytic surface sampled like a range image
(200x200 pixels, spacing ~1.3 mm at 600 mm, noise 0.15 mm along the ray), with
~0.5% injected outliers: single pixels pushed 3-30 mm along their ray and
small patches floating 10-40 mm in front of the surface.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from facecloud.cloud import Camera, PointCloud
from facecloud.config import PreprocessConfig
from facecloud.errors import InputError
from facecloud.preprocess import (
    crop,
    face_centre,
    find_boundary,
    flying_pixels,
    nearest_neighbours,
    outlier_scores,
    preprocess,
    remove_duplicates,
    remove_nonfinite,
    remove_radius_outliers,
    remove_small_clusters,
    remove_statistical_outliers,
    resample_uniform,
    trim_boundary,
)

SPACING = 1.3
Z0 = 600.0


def dome(x, y):
    """A face-sized bump toward the sensor, mm."""
    return 40.0 * np.exp(-(x**2 + y**2) / (2 * 45.0**2))


def range_scan(size=200, noise=0.15, rng=0, hole=None, height=dome) -> PointCloud:
    """A pinhole range scan of ``z = Z0 - height(x, y)``: pixel attribute, camera at the origin.

    ``hole`` = (row, col, radius) in pixels: those pixels have no depth.
    """
    rng = np.random.default_rng(rng)
    f = Z0 / SPACING
    c = (size - 1) / 2
    rows, cols = np.mgrid[0:size, 0:size]
    u, v = (cols - c) / f, (rows - c) / f
    z = np.full(u.shape, Z0)
    for _ in range(30):  # ray-surface intersection by fixed-point iteration
        z = Z0 - height(z * u, z * v)
    z = z + rng.normal(0.0, noise, z.shape)
    xyz = np.stack([z * u, z * v, z], -1).reshape(-1, 3)
    pix = np.stack([rows, cols], -1).reshape(-1, 2).astype(np.int32)
    keep = np.ones(len(xyz), dtype=bool)
    if hole is not None:
        hr, hc, rad = hole
        keep = (pix[:, 0] - hr) ** 2 + (pix[:, 1] - hc) ** 2 > rad**2
    cam = Camera(f, f, c, c, size, size)
    return PointCloud(xyz[keep], attributes={"pixel": pix[keep]}, camera=cam)


def inject_outliers(cloud: PointCloud, frac=0.005, n_clusters=4, patch=3, rng=1) -> PointCloud:
    """Replace ~``frac`` of the pixels by outliers; adds ``outlier`` (bool) and ``index``."""
    rng = np.random.default_rng(rng)
    xyz = cloud.xyz.copy()
    n = len(xyz)
    bad = np.zeros(n, dtype=bool)
    ray = xyz / np.linalg.norm(xyz, axis=1, keepdims=True)
    m = int(frac * n) - n_clusters * patch * patch
    single = rng.choice(n, m, replace=False)
    xyz[single] += ray[single] * (rng.uniform(3.0, 30.0, m) * rng.choice([-1.0, 1.0], m))[:, None]
    bad[single] = True
    pix = cloud.attributes["pixel"]
    where = {(int(r), int(c)): i for i, (r, c) in enumerate(pix)}
    for _ in range(n_clusters):
        r0, c0 = rng.integers(20, int(pix.max()) + 1 - 20 - patch, 2)
        dz = -rng.uniform(10.0, 40.0)
        for dr in range(patch):
            for dc in range(patch):
                i = where[(int(r0 + dr), int(c0 + dc))]
                xyz[i] = cloud.xyz[i] + ray[i] * dz
                bad[i] = True
    return cloud.replace(xyz=xyz).with_attributes(outlier=bad, index=np.arange(n))


def _mask(kept, n):
    m = np.zeros(n, dtype=bool)
    m[kept] = True
    return m


# -- outliers ---------------------------------------------------------------------------


def test_outliers_removed_clean_points_kept():
    scan = inject_outliers(range_scan())
    bad = scan.attributes["outlier"]
    assert 0.004 < bad.mean() < 0.006
    stat = _mask(remove_statistical_outliers(scan.xyz, k=8, std_ratio=3.0), len(scan))
    clus = _mask(remove_small_clusters(scan.xyz, radius=3 * SPACING, min_points=50), len(scan))
    kept = stat & clus
    assert (~kept[bad]).mean() >= 0.95
    assert (~kept[~bad]).mean() <= 0.02
    # each filter on its own: statistics catch the single floaters, links the patches
    assert (~stat[bad]).mean() >= 0.8 and (~stat[~bad]).mean() <= 0.02
    assert (~clus[~bad]).sum() == 0


def test_unorganised_floaters_removed(rng):
    scan = range_scan(noise=0.15)
    n = len(scan)
    # floating points added off the surface (not replacing pixels), 3-30 mm along the ray
    pick = rng.choice(n, 200, replace=False)
    ray = scan.xyz[pick] / np.linalg.norm(scan.xyz[pick], axis=1, keepdims=True)
    extra = scan.xyz[pick] - ray * rng.uniform(3.0, 30.0, (200, 1))
    xyz = np.vstack([scan.xyz, extra])
    kept = _mask(remove_statistical_outliers(xyz), len(xyz))
    assert (~kept[n:]).mean() >= 0.95
    assert (~kept[:n]).mean() <= 0.02


def test_outlier_scores_are_density_free(rng):
    # the same surface sampled at two densities scores the same: no false outliers where sparse
    a = np.mgrid[0:40:1.0, 0:40:1.0].reshape(2, -1).T
    b = np.mgrid[40:80:2.0, 0:40:2.0].reshape(2, -1).T
    xy = np.vstack([a, b]) + rng.normal(0, 0.05, (len(a) + len(b), 2))
    xyz = np.column_stack([xy, rng.normal(0, 0.05, len(xy))])
    s = outlier_scores(xyz)
    inner = (xy[:, 0] > 3) & (xy[:, 0] < 77) & (np.abs(xy[:, 0] - 40) > 5)
    inner &= (xy[:, 1] > 5) & (xy[:, 1] < 35)
    assert np.abs(s[inner] - 1.0).max() < 0.15
    assert len(remove_statistical_outliers(xyz)) >= 0.98 * len(xyz)


def test_radius_outliers():
    grid = np.mgrid[0:20, 0:20].reshape(2, -1).T.astype(float)
    xyz = np.vstack([np.column_stack([grid, np.zeros(400)]), [[10.0, 10.0, 5.0]]])
    kept = remove_radius_outliers(xyz, radius=1.5, min_neighbors=3)
    assert kept.dtype == np.intp
    assert 400 not in kept and len(kept) == 400
    with pytest.raises(InputError, match="radius"):
        remove_radius_outliers(xyz, radius=0.0, min_neighbors=3)


def test_prebuilt_tree_must_match():
    xyz = np.random.default_rng(0).normal(size=(100, 3))
    with pytest.raises(InputError, match="tree"):
        remove_statistical_outliers(xyz, tree=cKDTree(xyz[:50]))
    np.testing.assert_array_equal(
        remove_statistical_outliers(xyz, tree=cKDTree(xyz)), remove_statistical_outliers(xyz)
    )


# -- uniform density ------------------------------------------------------------------------


def _density_cv(pts, length, width, R=4.0):
    gx, gy = np.meshgrid(np.arange(R, length - R, 2.0), np.arange(R, width - R, 2.0))
    probe = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    counts = cKDTree(pts).query_ball_point(probe, R, return_length=True)
    return counts.std() / counts.mean()


def test_resample_equalises_two_densities(rng):
    # a scan where a 4x denser patch meets the base density (e.g. two overlapping views)
    a = np.mgrid[0:60:1.0, 0:60:1.0].reshape(2, -1).T
    b = np.mgrid[60:120:0.5, 0:60:0.5].reshape(2, -1).T
    xy = np.vstack([a, b]) + rng.normal(0, 0.05, (len(a) + len(b), 2))
    xyz = np.column_stack([xy, rng.normal(0, 0.02, len(xy))])
    kept = resample_uniform(xyz, spacing=1.0, rng=1)
    before, after = _density_cv(xyz, 120, 60), _density_cv(xyz[kept], 120, 60)
    assert after < before / 5  # measured 0.61 -> 0.044
    sparse = kept[xy[kept, 0] < 59.5]
    assert len(sparse) == np.count_nonzero(xy[:, 0] < 59.5)  # the base density is kept whole
    dense = np.count_nonzero(xy[kept, 0] > 60.5) / (59.5 * 60)
    assert 0.85 < dense < 1.15  # ~1 point per spacing^2 (measured 0.98)


def test_resample_density_ramp_and_coverage(rng):
    # random points whose density ramps 1.3 -> 3.8 per mm^2 (a 4x gradient) along x
    length, width = 120.0, 60.0
    n = int(2.5 * length * width)
    x = length * (np.sqrt(1 + 15 * rng.random(n)) - 1) / 3
    xyz = np.column_stack([x, width * rng.random(n), rng.normal(0, 0.02, n)])
    kept = resample_uniform(xyz, spacing=1.0, rng=2)
    assert _density_cv(xyz[kept], length, width) < _density_cv(xyz, length, width) / 2
    d, _ = cKDTree(xyz[kept]).query(xyz)
    assert d.max() <= 1.5 * 1.0  # coverage (Poisson disk: <= 0.7 spacing)
    dd, _ = cKDTree(xyz[kept]).query(xyz[kept], k=2)
    assert dd[:, 1].min() >= 0.7 * 1.0 - 1e-12


def test_resample_equals_sequential_greedy(rng):
    # oracle: one point at a time in the same random priority order
    xyz = rng.random((1500, 3)) * [30.0, 30.0, 0.1]
    kept = resample_uniform(xyz, spacing=1.0, rng=7)
    prio = np.random.default_rng(7).permutation(len(xyz))
    tree = cKDTree(xyz)
    chosen = np.zeros(len(xyz), dtype=bool)
    blocked = np.zeros(len(xyz), dtype=bool)
    for i in np.argsort(-prio):
        if not blocked[i]:
            chosen[i] = True
            blocked[tree.query_ball_point(xyz[i], 0.7 - 1e-12)] = True
    np.testing.assert_array_equal(kept, np.flatnonzero(chosen))


def test_resample_leaves_a_range_scan_alone():
    scan = range_scan()
    kept = resample_uniform(scan.xyz, rng=0)  # default spacing: the scan's own
    assert len(kept) >= 0.99 * len(scan)


# -- boundary ---------------------------------------------------------------------------


def test_trim_boundary_range_image_with_hole():
    scan = range_scan(hole=(100, 100, 15))
    pix = scan.attributes["pixel"]
    width = 2.0 * SPACING
    kept = _mask(trim_boundary(scan, width), len(scan))
    # pixel distance to the image border and to the hole's rim
    to_edge = np.minimum.reduce([pix[:, 0], pix[:, 1], 199 - pix[:, 0], 199 - pix[:, 1]])
    to_hole = np.hypot(pix[:, 0] - 100, pix[:, 1] - 100) - 15
    near = np.minimum(to_edge, to_hole)
    assert not kept[near <= 1].any()  # border rows and the hole's rim are gone
    assert kept[near >= 5].all()  # interior kept
    assert not kept[to_hole < 2].any()


def test_trim_boundary_depth_discontinuity():
    # a 30 mm step across the image: both sides of the jump are unreliable
    def step(x, y):
        return np.where(x > 0, 30.0, 0.0)

    scan = range_scan(height=step, noise=0.05)
    pix = scan.attributes["pixel"]
    edge = find_boundary(scan)
    jump_cols = edge & (pix[:, 0] > 5) & (pix[:, 0] < 194) & (pix[:, 1] > 5) & (pix[:, 1] < 194)
    assert jump_cols.any()
    assert np.all(np.abs(pix[jump_cols, 1] - 99.5) < 3)
    interior = (np.abs(pix[:, 1] - 99.5) > 6) & (np.minimum(pix, 199 - pix).min(axis=1) > 6)
    assert not edge[interior].any()


def test_small_holes_are_not_borders():
    scan = range_scan()
    drop = np.ones(len(scan), dtype=bool)
    drop[[5050, 12345, 20100]] = False  # three dropped pixels
    scan = scan.select(drop)
    kept = trim_boundary(scan, 2.0 * SPACING)
    pix = scan.attributes["pixel"]
    interior = np.minimum(pix, 199 - pix).min(axis=1) >= 4
    assert _mask(kept, len(scan))[interior].all()
    with_holes = trim_boundary(scan, 2.0 * SPACING, min_hole=0)
    assert len(with_holes) < len(kept)


def test_geometric_boundary_of_unorganised_disk(rng):
    # random points on an annulus: inner and outer rims are borders, the middle is not
    n = 12000
    r = np.sqrt(rng.uniform(10.0**2, 40.0**2, n))
    t = rng.uniform(0, 2 * np.pi, n)
    xyz = np.column_stack([r * np.cos(t), r * np.sin(t), rng.normal(0, 0.02, n)])
    cloud = PointCloud(xyz)
    edge = find_boundary(cloud)
    spacing = 40.0 * np.sqrt(np.pi / n)
    rim = (r < 10.0 + 0.3 * spacing) | (r > 40.0 - 0.3 * spacing)
    middle = (r > 10.0 + 4 * spacing) & (r < 40.0 - 4 * spacing)
    assert edge[rim].mean() > 0.8
    assert edge[middle].mean() < 0.01
    kept = _mask(trim_boundary(cloud, 2.0 * spacing), n)
    assert not kept[rim].any()
    assert kept[middle].mean() > 0.98


def test_pixel_attribute_validated():
    scan = range_scan(size=20)
    pix = scan.attributes["pixel"].copy()
    pix[1] = pix[0]
    with pytest.raises(InputError, match="same pixel"):
        find_boundary(scan.with_attributes(pixel=pix))
    pix[1] = (25, 3)
    with pytest.raises(InputError, match="outside"):
        find_boundary(scan.with_attributes(pixel=pix))


# -- crop -----------------------------------------------------------------------------------


def test_face_centre_is_the_nose_despite_floaters(rng):
    scan = range_scan()
    # a few points floating right in front of the sensor must not win
    floaters = np.array([[0.0, 0.0, 100.0], [5.0, 5.0, 200.0]])
    cloud = PointCloud(np.vstack([scan.xyz, floaters]), camera=scan.camera)
    centre = face_centre(cloud)
    assert np.hypot(centre[0], centre[1]) < 3 * SPACING
    assert abs(centre[2] - (Z0 - 40.0)) < 1.0
    kept = crop(cloud, 30.0)
    assert np.all(np.linalg.norm(cloud.xyz[kept] - centre, axis=1) <= 30.0)
    assert len(kept) > 1000 and len(crop(cloud, 0.0)) == len(cloud)


# -- composition ------------------------------------------------------------------------


def test_nonfinite_and_duplicates():
    xyz = np.array([[0, 0, 0], [1, 0, 0], [np.nan, 0, 0], [0, 0, 0], [1, 0, np.inf], [1, 0, 0.0]])
    np.testing.assert_array_equal(remove_nonfinite(xyz), [0, 1, 3, 5])
    np.testing.assert_array_equal(remove_duplicates(xyz[[0, 1, 3, 5]]), [0, 1])
    assert remove_nonfinite(xyz).dtype == remove_duplicates(xyz).dtype == np.intp


def test_filters_share_one_neighbour_table():
    """Given a wider table of the same points, each filter uses its first columns: same result."""
    scan = inject_outliers(range_scan(size=80), n_clusters=1)
    xyz = scan.xyz
    tree = cKDTree(xyz)
    wide = nearest_neighbours(xyz, 16, tree)
    assert wide.distances.shape == wide.indices.shape == (len(xyz), 16)
    assert np.all(np.diff(wide.distances, axis=1) >= 0) and np.all(wide.distances[:, 0] > 0)
    np.testing.assert_array_equal(
        remove_statistical_outliers(xyz, 8, 3.0, tree, neighbours=wide),
        remove_statistical_outliers(xyz, 8, 3.0),
    )
    np.testing.assert_array_equal(
        remove_small_clusters(xyz, 3 * SPACING, 20, neighbours=wide),
        remove_small_clusters(xyz, 3 * SPACING, 20),
    )
    flat = PointCloud(xyz)  # no pixels: the geometric border test
    np.testing.assert_array_equal(
        find_boundary(flat, tree=tree, neighbours=wide), find_boundary(flat)
    )
    with pytest.raises(InputError, match="neighbours"):
        remove_statistical_outliers(xyz, 20, 3.0, neighbours=wide)  # too few columns
    with pytest.raises(InputError, match="valid"):
        find_boundary(scan, valid=np.ones(len(scan), dtype=bool))  # a range image


def test_boundary_ignores_invalid_neighbours_and_trims_a_given_border():
    scan = range_scan(size=60)
    flat = PointCloud(scan.xyz)
    pix = scan.attributes["pixel"]
    # points of the right half that may not serve as neighbours: the left half gets a border there
    valid = pix[:, 1] < 30
    edge = find_boundary(flat, valid=valid)
    assert edge[valid & (pix[:, 1] == 29)].all()
    assert not edge[
        valid & (pix[:, 1] >= 5) & (pix[:, 1] <= 24) & (pix[:, 0] >= 5) & (pix[:, 0] <= 54)
    ].any()
    kept = trim_boundary(flat, 2 * SPACING, boundary=edge)
    np.testing.assert_array_equal(kept, _trim_oracle(flat.xyz, edge, 2 * SPACING))
    np.testing.assert_array_equal(
        trim_boundary(flat, 2 * SPACING),
        trim_boundary(flat, 2 * SPACING, boundary=find_boundary(flat)),
    )


def _trim_oracle(xyz, edge, width):
    d = np.linalg.norm(xyz[:, None, :] - xyz[edge][None, :, :], axis=2).min(axis=1)
    return np.flatnonzero(d > width)


@pytest.mark.parametrize("organised", [True, False])
def test_preprocess_is_the_composition_of_the_public_filters(organised):
    """The default chain, spelled out with the public filters on one tree and one neighbour table."""
    from facecloud.cloud import median_spacing

    scan = inject_outliers(range_scan(size=120, hole=(60, 60, 8)), n_clusters=2)
    cloud = scan if organised else PointCloud(scan.xyz)
    cfg = PreprocessConfig()
    xyz, n = cloud.xyz, len(cloud)
    tree = cKDTree(xyz)
    nb = nearest_neighbours(xyz, 8, tree)
    spacing = median_spacing(xyz, tree)
    good = _mask(remove_statistical_outliers(xyz, 8, cfg.outlier_std, tree, nb), n)
    links = cfg.cluster_link_spacings * spacing
    good &= _mask(
        remove_small_clusters(
            xyz, links, 50, 0.01, tree=tree, neighbours=nb, min_radius=cfg.cluster_link_min_mm
        ),
        n,
    )
    kept = np.flatnonzero(good)
    cur = cloud.select(kept)
    width = cfg.boundary_spacings * spacing
    if organised:  # range images: the flying pixels go, the rest of the border stays
        inner = np.flatnonzero(~flying_pixels(cur, cfg.depth_jump_spacings * spacing))
    else:
        edge = find_boundary(cloud, tree=tree, neighbours=nb, valid=good)[good]
        inner = trim_boundary(cur, width, boundary=edge)
    kept, cur = kept[inner], cur.select(inner)
    kept = kept[resample_uniform(cur.xyz, spacing, rng=3)]
    out, got = preprocess(cloud, cfg, rng=3)
    np.testing.assert_array_equal(got, kept)
    np.testing.assert_array_equal(out.xyz, cloud.xyz[kept])


def test_preprocess_composes_indices():
    scan = inject_outliers(range_scan(hole=(60, 140, 10)))
    nan_xyz = scan.xyz.copy()
    nan_xyz[7] = np.nan
    scan = scan.replace(xyz=nan_xyz)
    # a denser patch: every point of the top-left quarter doubled with a small offset
    quarter = np.flatnonzero((scan.attributes["pixel"] < 100).all(axis=1))
    extra = scan.select(quarter)
    extra = extra.replace(xyz=extra.xyz + np.array([0.45, 0.45, 0.0]))
    cloud = PointCloud(
        np.vstack([scan.xyz, extra.xyz]),
        attributes={"index": np.arange(len(scan) + len(extra))},
        camera=scan.camera,
    )
    cfg = PreprocessConfig(crop_radius=90.0)
    out, kept = preprocess(cloud, cfg, rng=0)
    assert kept.dtype == np.intp and np.all(np.diff(kept) > 0)
    np.testing.assert_array_equal(out.attributes["index"], kept)
    np.testing.assert_array_equal(out.xyz, cloud.xyz[kept])
    assert 7 not in kept
    # the doubled quarter is thinned back to about one point per pixel
    dup = kept[kept >= len(scan)] - len(scan)
    orig = np.flatnonzero(np.isin(quarter, kept))
    pixels = np.union1d(dup, orig)
    assert len(pixels) > 3000
    assert len(dup) + len(orig) < 1.1 * len(pixels)


def test_preprocess_on_scan_with_outliers():
    scan = inject_outliers(range_scan())
    bad = scan.attributes["outlier"]
    out, kept = preprocess(scan, rng=0)
    np.testing.assert_array_equal(out.attributes["index"], kept)
    assert out.attributes["outlier"].sum() <= 0.05 * bad.sum()
    # clean points lost: hardly any (range images keep their border, only mixed pixels go)
    lost = np.count_nonzero(~_mask(kept, len(scan))[~bad]) / np.count_nonzero(~bad)
    assert lost < 0.02


def test_preprocess_switches_off():
    scan = range_scan(size=50)
    cfg = PreprocessConfig(
        outlier_std=0.0, cluster_link_spacings=0.0, boundary_spacings=0.0, resample=False
    )
    out, kept = preprocess(scan, cfg)
    np.testing.assert_array_equal(kept, np.arange(len(scan)))
    assert len(out) == len(scan)


def test_preprocess_rejects_empty():
    with pytest.raises(InputError, match="finite"):
        preprocess(PointCloud(np.full((3, 3), np.nan)))


@pytest.mark.parametrize("seed", [3, 4])
def test_synthetic_face_scan(seed):
    from facecloud import synthetic
    from facecloud.cloud import median_spacing

    scan = synthetic.scan(synthetic.face_mesh(), rng=seed, outlier_fraction=0.005)
    bad = np.asarray(scan.attributes["outlier"], dtype=bool)
    assert bad.sum() > 50
    spacing = median_spacing(scan.xyz)
    kept = _mask(remove_statistical_outliers(scan.xyz), len(scan))
    kept &= _mask(remove_small_clusters(scan.xyz, 3 * spacing), len(scan))
    # measured: 100% and 98.9% removed, 0.09% and 0.11% of clean points lost
    assert (~kept[bad]).mean() >= 0.95
    assert (~kept[~bad]).mean() <= 0.02
    # the whole chain: no outlier survives border trimming and resampling either
    out, _ = preprocess(scan, rng=0)
    assert out.attributes["outlier"].sum() <= 0.05 * bad.sum()
    assert len(out) > 0.85 * len(scan)


def test_preprocess_unorganised_trims_border_when_asked():
    scan = range_scan(hole=(100, 100, 15))
    pix = scan.attributes["pixel"]
    cloud = PointCloud(scan.xyz, attributes={"index": np.arange(len(scan))})  # no pixels, no camera
    out, kept = preprocess(cloud, PreprocessConfig(boundary_spacings=2.0), rng=0)
    np.testing.assert_array_equal(out.attributes["index"], kept)
    to_edge = np.minimum.reduce([pix[:, 0], pix[:, 1], 199 - pix[:, 0], 199 - pix[:, 1]])
    to_hole = np.hypot(pix[:, 0] - 100, pix[:, 1] - 100) - 15
    near = np.minimum(to_edge, to_hole)
    m = _mask(kept, len(scan))
    assert not m[near <= 1].any()
    assert m[near >= 6].mean() > 0.99


def test_progress_bar_gives_same_result():
    scan = inject_outliers(range_scan(size=100), n_clusters=1)
    quiet, kept_quiet = preprocess(scan, rng=5)
    shown, kept_shown = preprocess(scan, rng=5, progress=True)
    np.testing.assert_array_equal(kept_quiet, kept_shown)
    assert len(shown) == len(quiet) < len(scan)


def test_cli_preprocess(tmp_path):
    import json

    from click.testing import CliRunner

    from facecloud import io
    from facecloud.cli import app

    scan = inject_outliers(range_scan(size=100), n_clusters=1)
    src, dst = tmp_path / "scan.npz", tmp_path / "clean.ply"
    io.write(scan, src)
    result = CliRunner().invoke(app, ["preprocess", str(src), str(dst), "--seed", "1"])
    assert result.exit_code == 0, result.output
    report = json.loads(result.output)
    assert report["points_in"] == len(scan) > report["points_out"]
    assert sum(report["removed"].values()) == report["points_in"] - report["points_out"]
    assert report["removed"]["outlier"] > 0
    clean = io.read(dst)
    assert len(clean) == report["points_out"]
    assert clean.normals is not None and "curvature" in clean.attributes
    assert not clean.attributes["outlier"].any()
    missing = CliRunner().invoke(app, ["preprocess", str(tmp_path / "nope.ply"), str(dst)])
    assert isinstance(missing.exception, InputError)


def test_duplicates_dropped_and_small_clouds_kept():
    from facecloud.errors import DegenerateError

    grid = np.column_stack([np.mgrid[0:30, 0:30].reshape(2, -1).T * 1.0, np.zeros(900)])
    single, _ = preprocess(PointCloud(grid), rng=0)
    # each point three times: the duplicates must not cut the neighbour graph apart
    tripled, kept = preprocess(PointCloud(np.repeat(grid, 3, axis=0)), rng=0)
    assert len(tripled) == len(single) == len(np.unique(tripled.xyz, axis=0))
    assert np.all(kept % 3 == 0)  # the first copy of each
    # a cloud smaller than cluster_min_points keeps its (largest) piece
    off = PreprocessConfig(outlier_std=0.0, boundary_spacings=0.0, resample=False)
    small, _ = preprocess(PointCloud(grid[:40]), off)
    assert len(small) == 40
    with pytest.raises(DegenerateError, match="distinct"):
        preprocess(PointCloud(np.zeros((50, 3))))
    line = np.column_stack([np.arange(100.0), np.zeros(100), np.zeros(100)])
    with pytest.raises(DegenerateError, match="border"):  # a line is border everywhere
        preprocess(PointCloud(line), PreprocessConfig(boundary_spacings=2.0))


def test_flying_pixels_at_a_depth_jump_go_and_both_surfaces_stay():
    scan = range_scan(size=60, hole=(30, 30, 6), noise=0.0)
    pix = scan.attributes["pixel"]
    step = pix[:, 1] >= 40  # the right third 80 mm farther: a silhouette in front of a wall
    z = scan.xyz[:, 2:3]
    xyz = scan.xyz.copy()
    xyz[step] *= (z[step] + 80.0) / z[step]
    mixed = (pix[:, 1] == 40) & (pix[:, 0] % 5 == 0)  # every fifth pixel of the edge: half way
    xyz[mixed] *= (z[mixed] + 40.0) / z[mixed]
    scan = scan.replace(xyz=xyz)
    flying = flying_pixels(scan)
    np.testing.assert_array_equal(flying, mixed)  # the rims of both surfaces are not flying
    removed: dict[str, int] = {}
    out, kept = preprocess(scan, PreprocessConfig(resample=False), rng=0, removed=removed)
    assert not np.isin(np.flatnonzero(mixed), kept).any()
    assert removed.get("flying pixels", 0) + removed["outlier"] >= mixed.sum()
    # the image edge, the hole's rim and both sides of the jump are kept
    for rim in (pix[:, 0] == 0, pix[:, 1] == 39, (pix[:, 1] == 41)):
        assert np.isin(np.flatnonzero(rim), kept).mean() > 0.9
    assert sum(removed.values()) == len(scan) - len(out)
    with pytest.raises(InputError, match="range image"):
        flying_pixels(PointCloud(scan.xyz))


def _plane_with_an_island(gap: float, spacing: float = 0.1):
    """A 30 x 30 mm plane sampled every ``spacing`` mm with a hole of radius 1.5 + ``gap``
    and, inside it, a disc of radius 1.5 (an eye in its socket: ~0.8 % of the points), and
    a clump of 20 points 10 mm above the plane (a floater)."""
    g = np.arange(-15.0, 15.0, spacing)
    x, y = (a.ravel() for a in np.meshgrid(g, g))
    r = np.hypot(x, y)
    keep = (r < 1.5) | (r > 1.5 + gap)
    island = r[keep] < 1.5
    xyz = np.c_[x[keep], y[keep], np.zeros(keep.sum())]
    rng = np.random.default_rng(0)
    clump = rng.normal([8.0, 8.0, 10.0], 0.05, (20, 3))
    return np.vstack([xyz, clump]), np.r_[island, np.zeros(20, bool)], len(xyz)


def test_small_clusters_keep_an_island_a_dense_scan_resolves():
    """At 0.1 mm spacing, links of 3 spacings cut a disc 0.9 mm from its surround (the
    synthetic face's eyes at 2M points); with ``min_radius`` 2 mm it stays and the floater
    10 mm away still goes."""
    xyz, island, n_surface = _plane_with_an_island(0.9)
    spacing_links = remove_small_clusters(xyz, 0.3)
    assert not np.isin(np.flatnonzero(island), spacing_links).any()  # the old behaviour
    kept = remove_small_clusters(xyz, 0.3, min_radius=2.0)
    assert np.isin(np.flatnonzero(island), kept).all()
    assert not np.isin(np.arange(n_surface, len(xyz)), kept).any()  # the floater goes
    assert np.isin(np.arange(n_surface), kept).all()


def test_preprocess_keeps_features_at_any_density():
    """The default settings on the island plane at 0.1 mm and at 1 mm spacing: the island
    stays, the floater goes (before: the island went at 0.1 mm)."""
    for spacing in (0.1, 1.0):
        xyz, island, n_surface = _plane_with_an_island(0.9, spacing)
        cfg = PreprocessConfig(boundary_spacings=0.0, resample=False, outlier_std=0.0)
        _, kept = preprocess(PointCloud(xyz), cfg, rng=0)
        assert np.isin(np.flatnonzero(island), kept).all(), spacing
        assert not np.isin(np.arange(n_surface, len(xyz)), kept).any(), spacing


@pytest.mark.parametrize("expression", ["neutral", "jaw_open"])
def test_unorganised_scan_keeps_its_reliable_rim(expression):
    """A virtual face scan saved without pixels or camera (a plain PLY) keeps its reliable
    surface: <= 1 % of the points within 0.5 mm of the true surface go, the rim included
    (a 2-spacing band along the geometric border took 3.9 and 6.8 % of them, points as close to
    the truth as the interior's, issue #22), and the injected outliers still go."""
    from facecloud import synthetic

    mesh = synthetic.face_mesh(synthetic.Expression.of(expression))
    pose = synthetic.default_face_pose()
    scan = synthetic.scan(mesh, T_camera_mesh=pose, rng=4, outlier_fraction=0.005)
    bad = np.asarray(scan.attributes["outlier"], bool)
    vertices = mesh.vertices @ pose[:3, :3].T + pose[:3, 3]
    true = synthetic.surface_points(
        vertices, mesh.triangles, scan.attributes["face_index"], scan.attributes["barycentric"]
    )
    err = np.where(bad | np.isnan(true[:, 0]), np.inf, np.linalg.norm(scan.xyz - true, axis=1))
    reliable = err < 0.5
    plain = PointCloud(scan.xyz)
    _, kept = preprocess(plain, PreprocessConfig(), rng=0)
    lost = reliable.copy()
    lost[kept] = False
    assert lost.sum() <= 0.01 * reliable.sum()
    assert np.isin(np.flatnonzero(bad), kept).mean() <= 0.05
