"""The compiler of the inner loops: numba's `njit`, one configuration.

The plant's derivative, the rotations and the object's wrench run
thousands of times per simulated second on one state each; numpy's per-call
overhead on arrays of 3 and 4 elements made them cost ~130 µs a call where
the arithmetic takes well under one (`handover bench loop`). Each such
equation is written once, as a loop over rows compiled here, and the numpy
wrappers that the plant, the NMPC and the tests call reshape their batches
to rows.

`cache=True`: the machine code is kept in __pycache__ beside the module, so
only the first run after a change compiles (a few seconds). No `fastmath`:
IEEE arithmetic, so the results are the plain floating-point ones.
"""

import math

import numba
import numpy as np

#: The decorator of every compiled kernel.
kernel = numba.njit(cache=True, nogil=True)


@kernel
def all_finite(a) -> bool:
    """np.all(np.isfinite(a)) for an array of any shape, without numpy's
    per-call overhead (~3 µs against ~0.3 µs): the control loop checks its
    inputs and plans at every step."""
    for value in a.flat:
        if not math.isfinite(value):
            return False
    return True


def scalar_rows(rows_kernel, x, *args) -> tuple[np.ndarray, np.ndarray]:
    """A kernel that writes one value and its gradient per row, over x
    (..., m): calls rows_kernel(X, *args, value, gradient) on x as contiguous
    rows (-1, m) and returns value (...) and gradient (..., m)."""
    x = np.asarray(x, dtype=float)
    X = np.ascontiguousarray(x).reshape(-1, x.shape[-1])
    value, gradient = np.empty(X.shape[0]), np.empty(X.shape)
    rows_kernel(X, *args, value, gradient)
    return value.reshape(x.shape[:-1]), gradient.reshape(x.shape)


@kernel
def solve_spd_into(A, b, out):
    """out = A⁻¹ b for a small symmetric positive definite A (n x n), by its
    Cholesky factor A = L Lᵀ; False (out unset) if A is not positive
    definite. Loops, not LAPACK: numba's linear algebra needs SciPy."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            v = A[i, j]
            for m in range(j):
                v -= L[i, m] * L[j, m]
            if i == j:
                if v <= 0.0:
                    return False
                L[i, i] = np.sqrt(v)
            else:
                L[i, j] = v / L[j, j]
    cholesky_solve_into(L, b, out)
    return True


@kernel
def cholesky_solve_into(L, b, out):
    """out = (L Lᵀ)⁻¹ b from the lower Cholesky factor L (n x n) of a
    symmetric positive definite matrix: the two triangular substitutions."""
    n = L.shape[0]
    y = np.zeros(n)
    for i in range(n):
        v = b[i]
        for m in range(i):
            v -= L[i, m] * y[m]
        y[i] = v / L[i, i]
    for i in range(n - 1, -1, -1):
        v = y[i]
        for m in range(i + 1, n):
            v -= L[m, i] * out[m]
        out[i] = v / L[i, i]


@kernel
def all_within(x, lo, hi) -> bool:
    """np.all(lo <= x) and np.all(x <= hi) over 1-D arrays of one length
    (False for a NaN anywhere), without numpy's per-call overhead."""
    for i in range(x.shape[0]):
        if not (lo[i] <= x[i] <= hi[i]):
            return False
    return True
