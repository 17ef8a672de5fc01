"""Paper eq. 1 (facecloud.registration.system): the normal equations, their solve, the robust kernels."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from facecloud.errors import InputError
from facecloud.registration import normal_equations, point_to_plane_system, robust_weights
from facecloud.registration.system import TUKEY_C

# -- eq. (1): the normal equations ----------------------------------------------------------


def _energy(x: np.ndarray, p, q, n, w) -> float:
    """The exact (non-linearised) point-to-plane energy after the motion x = (omega, t)."""
    R = Rotation.from_rotvec(x[:3]).as_matrix()
    r = np.einsum("ij,ij->i", p @ R.T + x[3:] - q, n)
    return float(np.sum(w * r * r))


def test_normal_equations_match_explicit_loops(rng):
    m = 25
    p, q = rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = rng.uniform(0.1, 2.0, m)
    C, b = point_to_plane_system(p, q, n, w)
    C_ref, b_ref = np.zeros((6, 6)), np.zeros(6)
    for i in range(m):
        a = [
            p[i][1] * n[i][2] - p[i][2] * n[i][1],
            p[i][2] * n[i][0] - p[i][0] * n[i][2],
            p[i][0] * n[i][1] - p[i][1] * n[i][0],
            *n[i],
        ]
        r = sum((p[i][k] - q[i][k]) * n[i][k] for k in range(3))
        for u in range(6):
            b_ref[u] -= w[i] * a[u] * r
            for v in range(6):
                C_ref[u, v] += w[i] * a[u] * a[v]
    np.testing.assert_allclose(C, C_ref, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(b, b_ref, rtol=1e-12, atol=1e-12)
    assert np.allclose(C, C.T)


def test_normal_equations_are_the_energy_derivatives(rng):
    """b = -grad E / 2 at x = 0 (any residuals); C = Hessian / 2 where residuals vanish."""
    m = 30
    p = rng.normal(size=(m, 3))
    n = rng.normal(size=(m, 3))
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    w = rng.uniform(0.5, 1.5, m)
    q = p + rng.normal(size=(m, 3))
    _, b = point_to_plane_system(p, q, n, w)
    h = 1e-6
    grad = np.array(
        [(_energy(h * e, p, q, n, w) - _energy(-h * e, p, q, n, w)) / (2 * h) for e in np.eye(6)]
    )
    np.testing.assert_allclose(b, -grad / 2, rtol=1e-6, atol=1e-6)

    # zero residual: q offset from p only tangentially
    tang = np.cross(n, rng.normal(size=(m, 3)))
    q0 = p + tang
    C0, b0 = point_to_plane_system(p, q0, n, w)
    np.testing.assert_allclose(b0, 0.0, atol=1e-12)
    h = 1e-4
    H = np.zeros((6, 6))
    for i, ei in enumerate(np.eye(6)):
        for j, ej in enumerate(np.eye(6)):
            H[i, j] = (
                _energy(h * (ei + ej), p, q0, n, w)
                - _energy(h * (ei - ej), p, q0, n, w)
                - _energy(h * (ej - ei), p, q0, n, w)
                + _energy(-h * (ei + ej), p, q0, n, w)
            ) / (4 * h * h)
    np.testing.assert_allclose(C0, H / 2, rtol=1e-4, atol=1e-5)


def test_grouped_systems_are_the_single_systems_of_each_group(rng):
    """Per-node systems (rows with any directions, a row in several groups, each group's
    twist about its own centre) sum the same rows as one system over each group's rows."""
    m, g = 60, 4
    p, d = rng.normal(size=(m, 3)), rng.normal(size=(m, 3))
    r, w = rng.normal(size=m), rng.uniform(0.0, 2.0, m)
    groups = rng.integers(0, g, m)
    C, b = normal_equations(p, d, r, w, groups=groups, n_groups=g)
    assert C.shape == (g, 6, 6) and b.shape == (g, 6)
    for k in range(g):
        Ck, bk = normal_equations(p[groups == k], d[groups == k], r[groups == k], w[groups == k])
        np.testing.assert_allclose(C[k], Ck, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(b[k], bk, rtol=1e-12, atol=1e-12)
    # a row serving k groups with its own weight in each, each group's twist about its centre
    gk = np.stack([groups, (groups + 1) % g], axis=1)
    wk = rng.uniform(0.0, 2.0, (m, 2))
    centres = rng.normal(size=(g, 3)) * 5.0
    C, b = normal_equations(p, d, r, wk, groups=gk, n_groups=g, centres=centres)
    for k in range(g):
        row, col = np.nonzero(gk == k)
        Ck, bk = normal_equations(p[row] - centres[k], d[row], r[row], wk[row, col])
        np.testing.assert_allclose(C[k], Ck, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(b[k], bk, rtol=1e-10, atol=1e-10)
    with pytest.raises(InputError, match="centres need groups"):
        normal_equations(p, d, r, w, centres=centres)
    # point to plane is the case d = n, r = (p - q) . n
    q = rng.normal(size=(m, 3))
    n = d / np.linalg.norm(d, axis=1, keepdims=True)
    C1, b1 = point_to_plane_system(p, q, n, w)
    C2, b2 = normal_equations(p, n, np.einsum("ij,ij->i", p - q, n), w)
    assert np.array_equal(C1, C2) and np.array_equal(b1, b2)


def test_tukey_weights_are_even_in_the_residual(rng):
    """Tukey of |r| / c equals Tukey of the signed r / c, bit for bit (the patches' old form)."""
    r = rng.normal(size=500) * 3.0
    s = 0.7
    u = r / (TUKEY_C * s)
    signed = np.where(np.abs(u) < 1.0, (1.0 - u * u) ** 2, 0.0)
    assert np.array_equal(robust_weights(r, "tukey", s), signed)


def test_robust_weights_downweight_outliers():
    r = np.r_[np.random.default_rng(3).normal(scale=0.1, size=200), 5.0, -8.0]
    w = robust_weights(r, "tukey")
    assert np.all((w >= 0) & (w <= 1))
    assert w[-2:].max() < 0.1 * np.median(w[:200])
    assert np.all(robust_weights(r, "none") == 1)
    assert np.all(robust_weights(r, "tukey")[-2:] == 0)
    with pytest.raises(InputError):
        robust_weights(r, "bogus")


@pytest.mark.parametrize("n", [1, 2, 3, 10, 1001, 3000])
def test_linear_quantile_is_numpys_to_the_last_bit(n):
    """The ICP's quantile (one partition) gives np.quantile's value exactly, so that the
    robust scales, and every motion, are the same as with np.quantile."""
    from facecloud.registration.system import linear_quantile

    rng = np.random.default_rng(n)
    for q in (0.0, 0.1, 0.25, 1 / 3, 0.5, 0.75, 0.9, 1.0):
        for _ in range(20):
            x = np.abs(rng.normal(size=n)) * rng.uniform(0.01, 100.0)
            assert linear_quantile(x, q) == float(np.quantile(x, q))
