"""The scan's border is carried by the motion of the rest of the face."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from facecloud.cloud import median_spacing
from facecloud.config import Config, MatchConfig
from facecloud.local.border import interior
from facecloud.pipeline import match, prepare
from facecloud.synthetic import scan_pair


def test_interior_leaves_out_a_band_along_holes_and_the_edge():
    src, _, _ = scan_pair("neutral", "smile", head_motion=(3.0, 4.0), rng=5)
    cloud, _ = prepare(src, Config(), np.random.default_rng(0))
    spacing = median_spacing(cloud.xyz)
    inner = interior(cloud, spacing, MatchConfig())
    assert 0.6 < inner.mean() < 0.99
    pix = cloud.attributes["pixel"]
    # the first row of the image that has points is border
    top = pix[:, 0] == pix[:, 0].min()
    assert not inner[top].any()
    assert interior(cloud, spacing, MatchConfig(border_spacings=0.0)).all()


def test_border_points_land_on_the_target_and_follow_the_face():
    src, tgt, truth = scan_pair("neutral", "jaw_open", head_motion=(4.0, 6.0), rng=8)
    config = Config()
    result = match(src, tgt, config, rng=0)
    prepared = src.select(result.kept)
    spacing = median_spacing(prepared.xyz)
    inner = interior(prepared, spacing, config.match)
    assert (~inner).sum() > 500
    # the border lands on the target's surface about as closely as the interior...
    d, _ = cKDTree(tgt.xyz).query(result.target_xyz)
    assert np.median(d[~inner]) < 2.0 * np.median(d[inner])
    # ...and follows the face: its correspondences within a few times the interior's
    # (measured 2.6 against 1.0 mm; nearest neighbours are ~6 mm off on this pair)
    true = truth.source_in_target[result.kept]
    ok = np.all(np.isfinite(true), axis=1) & ~np.asarray(prepared.attributes["outlier"], bool)
    err = np.linalg.norm(result.target_xyz - true, axis=1)
    assert err[ok & ~inner].mean() < 3.0 * err[ok & inner].mean()
