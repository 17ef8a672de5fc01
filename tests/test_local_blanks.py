"""No blanks: where the target-only points start."""

from __future__ import annotations

import numpy as np

from conftest import dome, on_dome
from facecloud.cloud import PointCloud
from facecloud.config import MatchConfig, MorphConfig
from facecloud.local.blanks import field_start
from facecloud.normals import estimate_normals


def test_target_only_points_start_on_the_source_surface_unless_hidden_far_behind_it(rng):
    """The field's start off the source's surface is lifted onto it; a cavity far behind waits."""
    view = [0, 0, 500]
    src = estimate_normals(PointCloud(dome(rng)), orientation="viewpoint", viewpoint=view)
    g = np.arange(-4.0, 4.0 + 1e-9, 1.0)
    u, v = (a.ravel() for a in np.meshgrid(g, g))
    skin = np.column_stack([u + 10.0, v, np.sqrt(50.0**2 - (u + 10.0) ** 2 - v**2)])
    pressed = skin - [0.0, 0.0, 2.0]  # target-only skin 2 mm behind the source's (lips pressed)
    cavity = np.column_stack([u - 10.0, v, np.full(u.size, 30.0)])  # ~19 mm behind the skin
    extra = PointCloud(
        np.vstack([pressed, cavity]),
        normals=np.tile([0.0, 0.0, 1.0], (2 * u.size, 1)),
    )
    # the field's guess: the pressed skin 3 mm off the source's surface, the cavity in place
    guess = extra.xyz + np.vstack([np.tile([0.0, 0.0, -1.0], (u.size, 1)), np.zeros_like(cavity)])
    start = field_start(extra, src, guess, MatchConfig(), MorphConfig(), 1.0)
    assert on_dome(start[: u.size]).max() < 0.1  # lifted onto the source's surface...
    # ...straight "above" themselves (tangential position kept)
    assert np.abs(start[: u.size, :2] - pressed[:, :2]).max() < 1.0
    np.testing.assert_allclose(start[u.size :], cavity)  # hidden by the skin: waits in place
