"""Smoothing of the matched displacement field."""

from __future__ import annotations

import numpy as np

from conftest import cap
from facecloud.local.field import smooth_field


def test_smoothing_keeps_a_constant_field_and_damps_noise(rng):
    xyz = cap(rng, half=15.0)
    const = np.tile([1.0, -2.0, 0.5], (len(xyz), 1))
    np.testing.assert_allclose(smooth_field(xyz, const, rng.uniform(0, 1, len(xyz)), 10), const)
    noisy = const + rng.normal(0, 1.0, const.shape)
    smooth = smooth_field(xyz, noisy, np.ones(len(xyz)), 10)
    assert np.std(smooth - const) < 0.3 * np.std(noisy - const)
