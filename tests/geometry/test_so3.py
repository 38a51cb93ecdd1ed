"""endoar.geometry.so3 against scipy's Rotation (the reference), from 0 to pi."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from endoar.geometry.so3 import exp_so3, exp_so3_one, log_so3, skew


def test_exp_and_log_agree_with_scipy_from_zero_to_pi(rng):
    axes = rng.normal(size=(200, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.r_[0.0, 1e-12, 1e-9, 1e-6, rng.uniform(0, np.pi, 192), np.pi - 1e-4, np.pi - 1e-7, np.pi - 1e-3,
                   np.pi - 2e-3]
    w = axes * angles[:, None]
    ref = Rotation.from_rotvec(w).as_matrix()
    assert np.abs(exp_so3(w) - ref).max() < 1e-12
    assert max(np.abs(exp_so3_one(v) - r).max() for v, r in zip(w, ref)) < 1e-12
    for v, r in zip(w, ref):
        back = log_so3(r)
        assert np.abs(Rotation.from_rotvec(back).as_matrix() - r).max() < 1e-9  # (the sign of v at pi is free)
        if np.linalg.norm(v) < np.pi - 1e-3:
            assert np.abs(back - v).max() < 1e-9


def test_skew_is_the_cross_product(rng):
    a, b = rng.normal(size=(10, 3)), rng.normal(size=(10, 3))
    assert np.allclose(np.einsum("nij,nj->ni", skew(a), b), np.cross(a, b), atol=1e-14)
    assert np.allclose(skew(a[0]) @ b[0], np.cross(a[0], b[0]))


def test_left_jacobian_is_the_derivative_of_exp_and_its_inverse_inverts(rng):
    from endoar.geometry.so3 import left_jacobian_inverse_so3, left_jacobian_so3

    for w in (rng.normal(size=3), np.array([1e-9, 0.0, 0.0]), 2.5 * np.array([0.6, 0.0, 0.8])):
        jl = left_jacobian_so3(w)
        eps = 1e-6
        for k in range(3):
            dw = np.zeros(3)
            dw[k] = eps
            # exp(w + dw) exp(w)^T = exp(J_l dw): its rotation vector, divided by eps, is the k-th column of J_l
            numeric = log_so3(exp_so3(w + dw) @ exp_so3(w).T) / eps
            assert np.allclose(numeric, jl[:, k], atol=1e-5)
        assert np.allclose(left_jacobian_inverse_so3(w) @ jl, np.eye(3), atol=1e-9)
    batch = rng.normal(size=(5, 3))
    assert np.allclose(left_jacobian_so3(batch), [left_jacobian_so3(v) for v in batch])
