"""Rotations and unit quaternions, batched over leading axes, with derivatives.

Conventions (DESIGN.md): Hamilton quaternions stored w first, `q = [w, x, y, z]`;
`quat_to_rotation(q_WB)` is `R_WB`, mapping vectors in B to W. Every function
takes arrays of shape (..., k) and broadcasts over the leading axes, so the
NMPC evaluates a whole horizon in one call. No Drake system lives here.

The products a single state calls most (R(q), p ⊗ q, a × b) are compiled
row kernels (`handover.jit`); their wrappers here broadcast and reshape.
"""

import math

import numpy as np

from handover.jit import kernel


def broadcast_rows(*arrays, sizes):
    """The arrays broadcast over their leading axes, each as contiguous rows
    (-1, size); and the batch shape."""
    arrays = [np.asarray(a, dtype=float) for a in arrays]
    shapes = [a.shape[:-1] for a in arrays]
    batch = shapes[0] if all(s == shapes[0] for s in shapes) else np.broadcast_shapes(*shapes)
    rows = []
    for a, k in zip(arrays, sizes):
        if a.shape[:-1] != batch:
            a = np.broadcast_to(a, batch + (k,))
        rows.append(np.ascontiguousarray(a).reshape(-1, k))
    return rows, batch


def _apply(one, rows, arrays, sizes, out_shape):
    """A compiled kernel over inputs broadcast on their leading axes: `one`
    on single vectors (no reshaping: the plant's case), `rows` on stacks."""
    arrays = [np.asarray(a, dtype=float) for a in arrays]
    if all(a.ndim == 1 for a in arrays):
        out = np.empty(out_shape)
        one(*arrays, out)
        return out
    stacked, batch = broadcast_rows(*arrays, sizes=sizes)
    out = np.empty((stacked[0].shape[0],) + out_shape)
    rows(*stacked, out)
    return out.reshape(batch + out_shape)


@kernel
def cross_into(a, b, out):
    """out = a × b for 3-vectors (the kernel of `cross`)."""
    out[0] = a[1] * b[2] - a[2] * b[1]
    out[1] = a[2] * b[0] - a[0] * b[2]
    out[2] = a[0] * b[1] - a[1] * b[0]


@kernel
def quat_multiply_into(p, q, out):
    """out = p ⊗ q, Hamilton, w first (the kernel of `quat_multiply`)."""
    pw, px, py, pz = p[0], p[1], p[2], p[3]
    qw, qx, qy, qz = q[0], q[1], q[2], q[3]
    out[0] = pw * qw - px * qx - py * qy - pz * qz
    out[1] = pw * qx + px * qw + py * qz - pz * qy
    out[2] = pw * qy - px * qz + py * qw + pz * qx
    out[3] = pw * qz + px * qy - py * qx + pz * qw


@kernel
def quat_to_rotation_into(q, R):
    """R = R(q), the polynomial form (the kernel of `quat_to_rotation`)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    R[0, 0] = 1 - 2 * (y * y + z * z)
    R[0, 1] = 2 * (x * y - w * z)
    R[0, 2] = 2 * (x * z + w * y)
    R[1, 0] = 2 * (x * y + w * z)
    R[1, 1] = 1 - 2 * (x * x + z * z)
    R[1, 2] = 2 * (y * z - w * x)
    R[2, 0] = 2 * (x * z - w * y)
    R[2, 1] = 2 * (y * z + w * x)
    R[2, 2] = 1 - 2 * (x * x + y * y)


@kernel
def rotation_vector_to_quat_into(theta, out):
    """out = exp(θ/2), the unit quaternion of a rotation vector θ (rad), w
    first (the kernel of `rotation_vector_to_quat`)."""
    angle = math.sqrt(theta[0] * theta[0] + theta[1] * theta[1] + theta[2] * theta[2])
    if angle < 1e-12:  # [1, θ/2] normalized: exact to second order
        norm = math.sqrt(1.0 + 0.25 * angle * angle)
        out[0] = 1.0 / norm
        for i in range(3):
            out[1 + i] = 0.5 * theta[i] / norm
        return
    s = math.sin(0.5 * angle) / angle
    out[0] = math.cos(0.5 * angle)
    for i in range(3):
        out[1 + i] = s * theta[i]


@kernel
def quat_rotate_jacobian_into(q, v, J):
    """J = ∂(R(q) v)/∂q (3, 4) of the polynomial R(q) (the kernel of
    `quat_rotate_jacobian`): ∂/∂w = 2 u × v, ∂/∂u = -4 v uᵀ - 2w S(v) +
    2 (u·v) I + 2 u vᵀ, q = [w, u]."""
    w = q[0]
    u0, u1, u2 = q[1], q[2], q[3]
    J[0, 0] = 2.0 * (u1 * v[2] - u2 * v[1])
    J[1, 0] = 2.0 * (u2 * v[0] - u0 * v[2])
    J[2, 0] = 2.0 * (u0 * v[1] - u1 * v[0])
    uv = u0 * v[0] + u1 * v[1] + u2 * v[2]
    u = (u0, u1, u2)
    for i in range(3):
        for j in range(3):
            J[i, 1 + j] = -4.0 * v[i] * u[j] + 2.0 * u[i] * v[j]
        J[i, 1 + i] += 2.0 * uv
    # -2w S(v): S(v)[i, j] = -ε_ijk v_k.
    J[0, 2] += 2.0 * w * v[2]
    J[0, 3] -= 2.0 * w * v[1]
    J[1, 1] -= 2.0 * w * v[2]
    J[1, 3] += 2.0 * w * v[0]
    J[2, 1] += 2.0 * w * v[1]
    J[2, 2] -= 2.0 * w * v[0]


@kernel
def _quat_rotate_jacobian_rows(q, v, J):
    for i in range(q.shape[0]):
        quat_rotate_jacobian_into(q[i], v[i], J[i])


@kernel
def _cross_rows(a, b, out):
    for i in range(a.shape[0]):
        cross_into(a[i], b[i], out[i])


@kernel
def _quat_multiply_rows(p, q, out):
    for i in range(p.shape[0]):
        quat_multiply_into(p[i], q[i], out[i])


@kernel
def _quat_to_rotation_rows(q, R):
    for i in range(q.shape[0]):
        quat_to_rotation_into(q[i], R[i])


def skew(v: np.ndarray) -> np.ndarray:
    """S(v) with S(v) @ u = v × u; (..., 3) -> (..., 3, 3). The paper's S(·)."""
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a × b over the last axis, broadcast; (..., 3) x (..., 3) -> (..., 3).

    Compiled (`cross_into`): np.cross costs tens of microseconds per call on
    the small arrays of a single state, and the plant and filters call it at
    every derivative evaluation.
    """
    return _apply(cross_into, _cross_rows, (a, b), (3, 3), (3,))


def quat_multiply(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Hamilton product p ⊗ q, w first; (..., 4) x (..., 4) -> (..., 4)."""
    return _apply(quat_multiply_into, _quat_multiply_rows, (p, q), (4, 4), (4,))


def quat_left_matrix(p: np.ndarray) -> np.ndarray:
    """L(p) with p ⊗ q = L(p) @ q; (..., 4) -> (..., 4, 4)."""
    p = np.asarray(p, dtype=float)
    L = np.empty(p.shape[:-1] + (4, 4))
    L[..., 0, 0] = p[..., 0]
    L[..., 0, 1:] = -p[..., 1:]
    L[..., 1:, 0] = p[..., 1:]
    L[..., 1:, 1:] = p[..., 0, None, None] * np.eye(3) + skew(p[..., 1:])
    return L


def quat_right_matrix(q: np.ndarray) -> np.ndarray:
    """Rm(q) with p ⊗ q = Rm(q) @ p; (..., 4) -> (..., 4, 4)."""
    q = np.asarray(q, dtype=float)
    M = np.empty(q.shape[:-1] + (4, 4))
    M[..., 0, 0] = q[..., 0]
    M[..., 0, 1:] = -q[..., 1:]
    M[..., 1:, 0] = q[..., 1:]
    M[..., 1:, 1:] = q[..., 0, None, None] * np.eye(3) - skew(q[..., 1:])
    return M


def rotation_vector_to_quat(theta: np.ndarray) -> np.ndarray:
    """exp(θ/2) as a unit quaternion (w first), for a rotation vector θ (3,) [rad]."""
    out = np.empty(4)
    rotation_vector_to_quat_into(np.asarray(theta, dtype=float), out)
    return out


def quat_conjugate(q: np.ndarray) -> np.ndarray:
    """q* = [w, -x, -y, -z]: the inverse rotation of a unit quaternion."""
    q = np.array(q, dtype=float)
    q[..., 1:] *= -1.0
    return q


def quat_normalize(q: np.ndarray) -> np.ndarray:
    """q / |q|, with w ≥ 0 chosen (q and -q are the same rotation)."""
    q = np.asarray(q, dtype=float)
    q = q / np.linalg.norm(q, axis=-1, keepdims=True)
    return np.where(q[..., :1] < 0.0, -q, q)


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """R(q) for unit q; (..., 4) -> (..., 3, 3).

    The polynomial form (`quat_to_rotation_into`) equals the rotation matrix
    only for |q| = 1; its derivatives (see `quat_rotate_jacobian`) are those
    of this polynomial.
    """
    return _apply(quat_to_rotation_into, _quat_to_rotation_rows, (q,), (4,), (3, 3))


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """The unit quaternion (w ≥ 0) of a rotation matrix; (..., 3, 3) -> (..., 4).

    Shepperd's method: pick the largest of w², x², y², z² to divide by, so the
    result is accurate for every rotation (`_rotation_to_quat_rows`).
    """
    R = np.asarray(R, dtype=float)
    shape = R.shape[:-2]
    q = np.empty((int(np.prod(shape, dtype=int)), 4))
    _rotation_to_quat_rows(np.ascontiguousarray(R).reshape(-1, 3, 3), q)
    return q.reshape(shape + (4,))


@kernel
def _rotation_to_quat_rows(R, q):
    """`rotation_to_quat` of each R[i] into q[i], then normalized with w ≥ 0
    (`quat_normalize`'s arithmetic: the norm summed in order)."""
    for i in range(R.shape[0]):
        r = R[i]
        tr = r[0, 0] + r[1, 1] + r[2, 2]
        k, best = 0, tr
        for j in range(3):  # the first largest, as np.argmax
            if r[j, j] > best:
                k, best = j + 1, r[j, j]
        out = q[i]
        if k == 0:
            s = 2.0 * math.sqrt(1.0 + tr)
            out[0], out[1] = 0.25 * s, (r[2, 1] - r[1, 2]) / s
            out[2], out[3] = (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s
        elif k == 1:
            s = 2.0 * math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2])
            out[0], out[1] = (r[2, 1] - r[1, 2]) / s, 0.25 * s
            out[2], out[3] = (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s
        elif k == 2:
            s = 2.0 * math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2])
            out[0], out[1] = (r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s
            out[2], out[3] = 0.25 * s, (r[1, 2] + r[2, 1]) / s
        else:
            s = 2.0 * math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1])
            out[0], out[1] = (r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s
            out[2], out[3] = (r[1, 2] + r[2, 1]) / s, 0.25 * s
        norm = math.sqrt(out[0] * out[0] + out[1] * out[1] + out[2] * out[2]
                         + out[3] * out[3])
        sign = -1.0 if out[0] / norm < 0.0 else 1.0
        for j in range(4):
            out[j] = sign * (out[j] / norm)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """R(q) @ v, batched; (..., 4), (..., 3) -> (..., 3)."""
    return np.einsum("...ij,...j->...i", quat_to_rotation(q), v)


def quat_rotate_jacobian(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """∂(R(q) v)/∂q of the polynomial R(q); (..., 4), (..., 3) -> (..., 3, 4).

    With q = [w, u]: R v = (1 - 2|u|²) v + 2w (u × v) + 2 u (u·v), so
    ∂/∂w = 2 u × v and ∂/∂u = -4 v uᵀ - 2w S(v) + 2 (u·v) I + 2 u vᵀ
    (`quat_rotate_jacobian_into`).
    """
    return _apply(quat_rotate_jacobian_into, _quat_rotate_jacobian_rows, (q, v), (4, 3), (3, 4))


def quat_rotate_transpose_jacobian(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """∂(R(q)ᵀ v)/∂q of the polynomial R(q); (..., 4), (..., 3) -> (..., 3, 4)."""
    J = quat_rotate_jacobian(quat_conjugate(q), v)
    J[..., :, 1:] *= -1.0
    return J


def quat_derivative(q: np.ndarray, w_B: np.ndarray) -> np.ndarray:
    """q̇ = ½ q ⊗ [0, w_B], eq. (3b), with w_B the body rates in B."""
    w_B = np.asarray(w_B, dtype=float)
    zero = np.zeros(w_B.shape[:-1] + (1,))
    return 0.5 * quat_multiply(q, np.concatenate([zero, w_B], axis=-1))


def yaw_rotation(psi: np.ndarray) -> np.ndarray:
    """R_z(ψ), the rotation by ψ about z; (...) -> (..., 3, 3)."""
    psi = np.asarray(psi, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    R = np.zeros(psi.shape + (3, 3))
    R[..., 0, 0], R[..., 0, 1] = c, -s
    R[..., 1, 0], R[..., 1, 1] = s, c
    R[..., 2, 2] = 1.0
    return R


def yaw_rotation_derivative(psi: np.ndarray) -> np.ndarray:
    """dR_z(ψ)/dψ = S(z) R_z(ψ); (...) -> (..., 3, 3)."""
    psi = np.asarray(psi, dtype=float)
    c, s = np.cos(psi), np.sin(psi)
    D = np.zeros(psi.shape + (3, 3))
    D[..., 0, 0], D[..., 0, 1] = -s, -c
    D[..., 1, 0], D[..., 1, 1] = c, -s
    return D


def quat_from_yaw(psi: np.ndarray) -> np.ndarray:
    """The quaternion of R_z(ψ); (...) -> (..., 4)."""
    psi = np.asarray(psi, dtype=float)
    q = np.zeros(psi.shape + (4,))
    q[..., 0] = np.cos(0.5 * psi)
    q[..., 3] = np.sin(0.5 * psi)
    return q


def yaw_of_rotation(R: np.ndarray) -> np.ndarray:
    """ψ of the roll-pitch-yaw (z-y-x) angles of R; (..., 3, 3) -> (...)."""
    R = np.asarray(R, dtype=float)
    return np.arctan2(R[..., 1, 0], R[..., 0, 0])


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """a wrapped to [-π, π)."""
    return (np.asarray(a, dtype=float) + np.pi) % (2.0 * np.pi) - np.pi
