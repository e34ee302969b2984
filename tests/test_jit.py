"""The compiled helpers of `handover.jit` against numpy's definitions."""

import numpy as np
import pytest

from handover.jit import all_finite, all_within, cholesky_solve_into, solve_spd_into


class TestAllFinite:
    @pytest.mark.parametrize("shape", [(0,), (1,), (4,), (3, 5), (2, 3, 4)])
    def test_equals_numpy_on_every_position_of_a_bad_value(self, shape):
        a = np.arange(float(np.prod(shape))).reshape(shape)
        assert all_finite(a) == bool(np.all(np.isfinite(a)))
        for bad in (np.nan, np.inf, -np.inf):
            for i in range(a.size):
                b = a.copy()
                b.flat[i] = bad
                assert not all_finite(b)

    def test_strided_transposed_and_read_only_views(self):
        a = np.arange(24.0).reshape(4, 6)
        a[3, 5] = np.nan  # outside the strided view below, inside the others
        assert all_finite(a[::2, ::2])
        assert not all_finite(a.T)
        assert not all_finite(a[:, 5])
        view = a[:3]
        view.flags.writeable = False
        assert all_finite(view)

    def test_huge_finite_values_are_finite(self):
        # A sum would overflow; the check must not.
        assert all_finite(np.full(8, np.finfo(float).max))


def test_solve_spd_into_equals_a_dense_solve():
    rng = np.random.default_rng(3)
    M = rng.standard_normal((6, 6))
    A = M @ M.T + 6.0 * np.eye(6)
    b = rng.standard_normal(6)
    out = np.empty(6)
    assert solve_spd_into(A, b, out)
    np.testing.assert_allclose(out, np.linalg.solve(A, b), rtol=1e-12, atol=1e-12)
    assert not solve_spd_into(-A, b, out)  # not positive definite


def test_cholesky_solve_into_equals_a_dense_solve():
    """From LAPACK's factor of the RTI's Hessian size (80 x 80)."""
    rng = np.random.default_rng(4)
    M = rng.standard_normal((80, 80))
    A = M @ M.T + np.eye(80)
    b = rng.standard_normal(80)
    out = np.empty(80)
    cholesky_solve_into(np.linalg.cholesky(A), b, out)
    np.testing.assert_allclose(out, np.linalg.solve(A, b), rtol=1e-9, atol=1e-9)


def test_all_within_is_numpys_test():
    rng = np.random.default_rng(5)
    lo, hi = np.array([-1.0, -np.inf, 0.0]), np.array([1.0, 2.0, np.inf])
    for _ in range(200):
        x = rng.uniform(-3.0, 3.0, 3)
        x[rng.integers(3)] = rng.choice([np.nan, np.inf, -np.inf, 0.5, 1.0, -1.0])
        assert all_within(x, lo, hi) == bool(np.all(lo <= x) and np.all(x <= hi))

