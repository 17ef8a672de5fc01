"""The paper's density-adaptive grid against an exact k-d tree search."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from conftest import wavy_sheet
from facecloud.cloud import median_spacing
from facecloud.errors import InputError
from facecloud.local.search import GridIndex, KDTreeIndex, build_index


@pytest.mark.parametrize("k", [1, 4, 8])
def test_grid_equals_kdtree_within_the_searched_cells(rng, k):
    xyz = wavy_sheet(rng)
    queries = xyz + rng.normal(0.0, 0.3, xyz.shape)
    cell = 2.5 * median_spacing(xyz)
    d_grid, i_grid = GridIndex(xyz, cell).query(queries, k)
    d_tree, i_tree = cKDTree(xyz).query(queries, k)
    d_tree, i_tree = d_tree.reshape(len(queries), k), i_tree.reshape(len(queries), k)
    exact = d_tree[:, -1] <= cell  # the stated bound: all true neighbours lie in the 27 cells
    assert exact.mean() > 0.99
    np.testing.assert_allclose(d_grid[exact], d_tree[exact], atol=1e-12)
    # indices may only differ where two neighbours are equally far
    same = i_grid[exact] == i_tree[exact]
    assert same.mean() > 0.999


def test_grid_misses_far_points_and_says_so(rng):
    xyz = wavy_sheet(rng, 20)
    grid = GridIndex(xyz, 1.0)
    far = xyz.mean(0) + np.array([[0.0, 0.0, 50.0]])
    d, i = grid.query(far, 3)
    assert np.all(np.isinf(d)) and np.all(i == len(xyz))
    # the wrapper of the paper-faithful path falls back to exact search for step 1 (tested below)
    assert isinstance(build_index(xyz, "grid"), GridIndex)
    assert isinstance(build_index(xyz, "kdtree"), KDTreeIndex)
    with pytest.raises(InputError):
        build_index(xyz, "octree")  # type: ignore[arg-type]
