"""The source sample (facecloud.registration.sampling): normal-space sampling."""

from __future__ import annotations

import numpy as np

from facecloud.registration import normal_space_sample


def test_normal_space_sample_favours_rare_orientations(rng):
    # 95% of normals face +z, 5% face +x: an even draw over orientations takes far more +x
    n = np.zeros((4000, 3))
    n[:3800, 2] = 1
    n[3800:, 0] = 1
    n += rng.normal(scale=0.01, size=n.shape)
    pick = normal_space_sample(n, 400, rng)
    assert len(pick) == len(np.unique(pick)) == 400
    assert np.mean(pick >= 3800) > 0.3
    assert np.array_equal(normal_space_sample(n, 10_000, rng), np.arange(4000))
