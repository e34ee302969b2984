"""A test helper: Jacobians by central differences, to check analytic ones."""

import numpy as np


def numerical_jacobian(f, x, h=1e-6):
    """Central differences of f: (..., n) -> (..., m) at x (..., n) -> (..., m, n)."""
    x = np.asarray(x, dtype=float)
    cols = []
    for i in range(x.shape[-1]):
        dx = np.zeros(x.shape[-1])
        dx[i] = h
        cols.append((np.asarray(f(x + dx)) - np.asarray(f(x - dx))) / (2 * h))
    return np.stack(cols, axis=-1)


def fd_jacobian(f, x, h=1e-6):
    """`numerical_jacobian` of f at one point x (n,), its output flattened:
    (m, n) for any output shape, (1, n) for a scalar."""
    return numerical_jacobian(lambda x: np.atleast_1d(f(x)).reshape(-1), x, h)
