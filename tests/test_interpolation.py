"""Paper eq. 2 (interpolation) and eq. 3 (RBF weights)."""

from __future__ import annotations

import numpy as np
import pytest

from facecloud.errors import InputError
from facecloud.interpolation import interpolate, interpolate_normals, rbf_weights


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


def test_t0_is_the_source_and_normalized_t1_the_weighted_mean(rng):
    p = rng.normal(size=(50, 3))
    q = rng.normal(size=(50, 6, 3))
    w, _ = rbf_weights(_unit(rng.normal(size=(50, 3))), _unit(rng.normal(size=(50, 6, 3))))
    np.testing.assert_allclose(w.sum(1), 1.0)
    np.testing.assert_allclose(interpolate(p, q, w, 0.0), p)
    np.testing.assert_allclose(interpolate(p, q, w, 1.0), np.einsum("nk,nkd->nd", w, q))
    half = interpolate(p, q, w, 0.5)
    np.testing.assert_allclose(half, 0.5 * (p + interpolate(p, q, w, 1.0)))


def test_printed_weights_stop_short_of_the_target(rng):
    n = _unit(rng.normal(size=(40, 3)))
    nq = _unit(n[:, None, :] + 0.3 * rng.normal(size=(40, 5, 3)))
    p = np.zeros((40, 3))
    q = np.ones((40, 5, 3))  # every neighbour at (1, 1, 1)
    w_n, h = rbf_weights(n, nq, weights="normalized")
    w_p, _ = rbf_weights(n, nq, h=h, weights="printed")
    np.testing.assert_allclose(interpolate(p, q, w_n, 1.0), 1.0)
    reached = interpolate(p, q, w_p, 1.0)
    assert np.all(reached < 0.999) and np.all(
        reached > 0.0
    )  # phi <= 1: the paper's 1/k sum undershoots


def test_per_neighbour_rbf_favours_agreeing_normals():
    n = np.array([[0.0, 0.0, 1.0]])
    nq = np.array([[[0.0, 0.0, 1.0], [0.0, 1.0, 0.0], [0.0, 0.6, 0.8]]])
    w, h = rbf_weights(n, nq, h=0.5)
    assert h == 0.5
    assert (
        w[0, 0] > w[0, 2] > w[0, 1]
    )  # the printed eq. 3 (sum over j) would give all three the same
    _, h_auto = rbf_weights(n, nq)
    np.testing.assert_allclose(h_auto, np.median(np.linalg.norm(nq - n[:, None], axis=2)))


def test_colour_enters_the_weights():
    f = np.array([[0.0, 0.0, 1.0, 1.0, 0.0, 0.0]])  # normal + red
    fq = np.array([[[0.0, 0.0, 1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0, 0.0, 1.0]]])  # red, blue
    w, _ = rbf_weights(f, fq, h=1.0)
    assert w[0, 0] > 0.9


def test_normals_are_renormalised(rng):
    p = _unit(rng.normal(size=(30, 3)))
    q = _unit(rng.normal(size=(30, 4, 3)))
    w = np.full((30, 4), 0.25)
    for t in (0.0, 0.3, 1.0):
        np.testing.assert_allclose(np.linalg.norm(interpolate_normals(p, q, w, t), axis=1), 1.0)


def test_bad_shapes_and_names_raise():
    with pytest.raises(InputError):
        rbf_weights(np.zeros((3, 3)), np.zeros((4, 2, 3)))
    with pytest.raises(InputError):
        rbf_weights(np.zeros((3, 3)), np.zeros((3, 2, 3)), weights="mean")  # type: ignore[arg-type]
