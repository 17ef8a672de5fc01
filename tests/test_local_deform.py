"""Method "deform": the embedded deformation graph."""

from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

from facecloud.local.deform import fit_deformation


def test_deformation_pins_landmarks_and_fits_the_surface():
    rng = np.random.default_rng(0)
    g = np.arange(-30.0, 30.0 + 1e-9, 1.0)
    u, v = np.meshgrid(g, g)
    xy = np.c_[u.ravel(), v.ravel()] + rng.uniform(-0.2, 0.2, (u.size, 2))
    z0 = 40.0 - (xy**2).sum(1) / 80.0
    src = np.c_[xy, z0]
    tgt = np.c_[xy, z0 + 4.0 * np.exp(-((xy - [5.0, 0.0]) ** 2).sum(1) / (2 * 8.0**2))]
    n = np.tile([0.0, 0.0, 1.0], (len(src), 1))
    top = np.argsort(np.linalg.norm(xy - [5.0, 0.0], axis=1))[:1]
    side = np.argsort(np.linalg.norm(xy - [-25.0, 20.0], axis=1))[:1]
    # the bump's top is pinned 4 mm up, a far point is pinned 2 mm sideways (tangentially)
    slid = np.argsort(np.linalg.norm(xy - (xy[side] + [2.0, 0.0]), axis=1))[:1]
    pins = (np.r_[top, side], np.vstack([tgt[top], tgt[slid]]))
    before = cKDTree(tgt).query(src)[0].mean()
    free, _ = fit_deformation(src, n, tgt, n, sample_points=1500, rng=0).apply(src)
    assert cKDTree(tgt).query(free)[0].mean() < 0.25 * before
    graph = fit_deformation(src, n, tgt, n, sample_points=1500, landmarks=pins, rng=0)
    moved, moved_n = graph.apply(src, n)
    assert cKDTree(tgt).query(moved)[0].mean() < 0.7 * before  # the slide costs some fit
    assert np.linalg.norm(moved[pins[0]] - pins[1], axis=1).max() < 0.5
    np.testing.assert_allclose(np.linalg.norm(moved_n, axis=1), 1.0)
    same = fit_deformation(src, n, src, n, sample_points=1500, rng=0)
    assert np.abs(same.apply(src)[0] - src).max() < 0.1  # a cloud onto itself: (almost) no motion
