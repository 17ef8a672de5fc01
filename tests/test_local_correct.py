"""The paper's correct corresponding points (Figures 2, 3)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import wavy_sheet
from facecloud.cloud import median_spacing
from facecloud.errors import InputError
from facecloud.local.correct import correct_correspondences


def bump_sheet(
    rng: np.random.Generator, height: float, half: float = 20.0, step: float = 0.5
) -> np.ndarray:
    """A jittered grid sheet; with ``height`` > 0 a tall narrow Gaussian bump (resampled evenly along the surface)."""
    g = np.arange(
        -half, half + 1e-9, step / 4
    )  # dense, then thinned to about ``step`` along the surface
    u, v = np.meshgrid(g, g)
    xy = np.c_[u.ravel(), v.ravel()] + rng.normal(0, step / 20, (u.size, 2))
    z = height * np.exp(-(xy**2).sum(1) / (2 * 3.0**2))
    pts = np.c_[xy, z]
    cell = np.floor(pts / step).astype(
        np.int64
    )  # one point per 3-D cell: even density on the surface
    _, first = np.unique(cell, axis=0, return_index=True)
    return pts[np.sort(first)]


def test_identical_clouds_match_themselves_at_step_3(rng):
    xyz = wavy_sheet(rng, 30)
    for search in ("kdtree", "grid"):
        c = correct_correspondences(xyz, xyz, k=4, search=search)
        assert np.all(c.step == 3)
        np.testing.assert_array_equal(c.chosen, np.arange(len(xyz)))
        np.testing.assert_array_equal(c.index[:, 0], np.arange(len(xyz)))
        assert np.all(c.confidence == 1.0)


def test_steps_1_to_5_on_a_constructed_case():
    # PC1: P0 at the origin, P1 far away. PC2: Q0 beside P0 but nearest to P1's region? Build Figure 3:
    # P_i's nearest Q_i' maps back to another P (mutual check fails), while Q_i (whose nearest P is P_i) exists.
    src = np.array([[0.0, 0, 0], [1.0, 0, 0], [2.0, 0, 0], [3.0, 0, 0]])
    tgt = np.array([[1.0, 0, 0.3], [0.0, 0, 1.1], [2.0, 0, 0.3], [3.0, 0, 0.3]])
    # P0's nearest target is Q0 (dist 1.04) ... whose nearest source is P1 (0.3 away) -> |P0 - P1| = 1 > eps1
    # Q1's nearest source is P0 -> step 4 picks Q1 for P0
    c = correct_correspondences(src, tgt, k=2, eps1=0.5, eps2=0.5)
    assert c.step[0] == 4 and c.chosen[0] == 1
    assert c.step[1] == 3 and c.chosen[1] == 0
    assert set(c.index[0]) == {1, 0}  # step 5: the 2 nearest target points of Q1 (itself and Q0)
    assert 0 < c.confidence[0] <= 1 and c.confidence[1] == 1


def test_figure_2_bump_leaves_no_blank_with_the_corrected_procedure(rng):
    # Figure 2: a flat sheet and a sheet with a tall narrow bump. Plain nearest neighbours
    # send almost no source point onto the bump (a blank in every interpolated frame);
    # the corrected procedure does.
    flat = bump_sheet(rng, 0.0)
    bumpy = bump_sheet(rng, 10.0)
    spacing = median_spacing(bumpy)
    on_bump = bumpy[:, 2] > 3.0
    _, nn = cKDTree(bumpy).query(flat)
    c = correct_correspondences(flat, bumpy, k=4)
    assert np.any(c.step == 4)

    def coverage(landed: np.ndarray) -> float:
        d, _ = cKDTree(landed).query(bumpy[on_bump])
        return float(np.mean(d < 2.0 * spacing))

    cov_nn, cov_corr = coverage(bumpy[nn]), coverage(bumpy[c.chosen])
    assert cov_nn < 0.2
    assert cov_corr > 0.6


def test_bad_input_raises(rng):
    with pytest.raises(InputError):
        correct_correspondences(np.zeros((0, 3)), np.zeros((5, 3)))
    with pytest.raises(InputError):
        correct_correspondences(np.zeros((5, 2)), np.zeros((5, 3)))


def test_given_target_neighbours_give_the_searched_step_5(rng):
    src = wavy_sheet(rng, 30) + np.array([0.4, 0.2, 0.3])
    tgt = wavy_sheet(rng, 32)
    _, graph = cKDTree(tgt).query(tgt, k=16)  # what the normals stage hands over
    searched = correct_correspondences(src, tgt, k=8)
    looked_up = correct_correspondences(src, tgt, k=8, target_neighbours=graph)
    np.testing.assert_array_equal(looked_up.index, searched.index)
    np.testing.assert_array_equal(looked_up.chosen, searched.chosen)
    with pytest.raises(InputError, match="target_neighbours has 1023 rows"):
        correct_correspondences(src, tgt, k=8, target_neighbours=graph[:-1])
