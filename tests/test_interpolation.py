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


def test_indexed_features_give_the_gathered_weights_in_blocks(rng, monkeypatch):
    """``index`` reads the corresponding points' features from the target's rows: the same
    weights, bit for bit, as the gathered (n, k, f) array, also across row blocks."""
    import facecloud.interpolation as interpolation

    monkeypatch.setattr(interpolation, "_ROWS", 7)  # 100 rows: 15 blocks, the last partial
    fp = rng.normal(size=(100, 6))
    ft = rng.normal(size=(40, 6))
    idx = rng.integers(0, 40, size=(100, 5))
    for weights in ("normalized", "printed"):
        w, h = rbf_weights(fp, ft, 0.0, weights, index=idx)
        w_ref, h_ref = rbf_weights(fp, ft[idx], 0.0, weights)
        assert h == h_ref and np.array_equal(w, w_ref)
    x = np.linalg.norm(ft[idx] - fp[:, None, :], axis=2)  # eq. 3 written out
    phi = np.exp(-2.0 * x**2 / np.median(x) ** 2)
    w, _ = rbf_weights(fp, ft, index=idx)
    np.testing.assert_allclose(w, phi / phi.sum(axis=1, keepdims=True), rtol=1e-12)
    with pytest.raises(InputError, match="index must lie"):
        rbf_weights(fp, ft, index=np.full((100, 5), 40))
    with pytest.raises(InputError, match=r"\(n, k\) index"):
        rbf_weights(fp, ft, index=idx[:50])
    with pytest.raises(InputError, match="differ"):
        rbf_weights(fp, ft[:, :3], index=idx)
