"""The error-state Kalman filter's equations (J. Solà, "Quaternion kinematics
for the error-state Kalman filter", 2017): the IMU propagation and the mocap
correction with its reset, compiled; the `RobotEstimator` system
(estimator.py) runs them.

Error state δx = [δp (3), δv (3), δθ (3, a small rotation in B)], covariance
P (9x9).
"""

import math

import numpy as np

from handover.jit import kernel, solve_spd_into
from handover.rotations import (quat_multiply_into, quat_to_rotation_into,
                                rotation_vector_to_quat_into)

ERROR_SIZE = 9  # [δp, δv, δθ]


def quat_log_B(q: np.ndarray) -> np.ndarray:
    """The rotation vector θ (rad) of a unit quaternion: q = exp(θ/2), |θ| ≤ π
    (`_quat_log_into`)."""
    out = np.empty(3)
    _quat_log_into(np.asarray(q, dtype=np.float64), out)
    return out


@kernel
def _sandwich_into(F, P, out):
    """out = F P Fᵀ (square), skipping F's zeros (F is sparse here)."""
    n = F.shape[0]
    FP = np.zeros((n, n))
    for i in range(n):
        for k in range(n):
            if F[i, k] != 0.0:
                for j in range(n):
                    FP[i, j] += F[i, k] * P[k, j]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += FP[i, k] * F[j, k]
            out[i, j] = s


@kernel
def _eskf_propagate_into(p, v, q, P, w_BB, f_B, dt, gravity, gyro_sigma, accel_sigma,
                         p_out, v_out, q_out, P_out):
    """`eskf_propagate`, compiled: writes p_out, v_out, q_out, P_out."""
    R = np.empty((3, 3))
    quat_to_rotation_into(q, R)
    a = np.empty(3)
    for i in range(3):
        a[i] = R[i, 0] * f_B[0] + R[i, 1] * f_B[1] + R[i, 2] * f_B[2]
    a[2] -= gravity
    for i in range(3):
        p_out[i] = p[i] + v[i] * dt + 0.5 * a[i] * dt * dt
        v_out[i] = v[i] + a[i] * dt
    theta = np.empty(3)
    for i in range(3):
        theta[i] = w_BB[i] * dt
    dq = np.empty(4)
    rotation_vector_to_quat_into(theta, dq)
    quat_multiply_into(q, dq, q_out)
    norm = math.sqrt(q_out[0] ** 2 + q_out[1] ** 2 + q_out[2] ** 2 + q_out[3] ** 2)
    for i in range(4):
        q_out[i] /= norm
    # F = I + [δp += δv dt; δv += -R S(f) δθ dt; δθ <- R(dq)ᵀ δθ].
    F = np.eye(9)
    for i in range(3):
        F[i, 3 + i] = dt
    S = np.zeros((3, 3))  # S(f_B)
    S[0, 1], S[0, 2], S[1, 2] = -f_B[2], f_B[1], -f_B[0]
    S[1, 0], S[2, 0], S[2, 1] = f_B[2], -f_B[1], f_B[0]
    for i in range(3):
        for j in range(3):
            F[3 + i, 6 + j] = -(R[i, 0] * S[0, j] + R[i, 1] * S[1, j] + R[i, 2] * S[2, j]) * dt
    R_dq = np.empty((3, 3))
    quat_to_rotation_into(dq, R_dq)
    for i in range(3):
        for j in range(3):
            F[6 + i, 6 + j] = R_dq[j, i]
    _sandwich_into(F, P, P_out)
    q_v, q_th = (accel_sigma * dt) ** 2, (gyro_sigma * dt) ** 2
    for i in range(3):
        P_out[3 + i, 3 + i] += q_v
        P_out[6 + i, 6 + i] += q_th
    for i in range(9):
        for j in range(i + 1, 9):
            m = 0.5 * (P_out[i, j] + P_out[j, i])
            P_out[i, j] = m
            P_out[j, i] = m


def eskf_propagate(p, v, q, P, w_BB, f_B, dt, gravity, gyro_sigma, accel_sigma):
    """One IMU step of the error-state filter (Solà 2017, eqs. 260 and 269).

    The per-sample noise σ of a sensor sampled every dt is white noise of
    spectral density σ² dt, so over dt it adds (σ dt)² to the velocity
    (accelerometer) and attitude (gyro) error variances. Compiled
    (`_eskf_propagate_into`): the filter runs it at 500 Hz and every reader
    of its state once more.

    Returns:
        (p, v, q, P) at t + dt.
    """
    out = np.empty(3), np.empty(3), np.empty(4), np.empty((ERROR_SIZE, ERROR_SIZE))
    f64 = np.float64
    _eskf_propagate_into(np.asarray(p, f64), np.asarray(v, f64), np.asarray(q, f64),
                         np.ascontiguousarray(P, f64), np.asarray(w_BB, f64),
                         np.asarray(f_B, f64), float(dt), float(gravity), float(gyro_sigma),
                         float(accel_sigma), *out)
    return out


@kernel
def _quat_log_into(q, out):
    """θ = Log(q) into out: q = exp(θ/2) with the shorter rotation (|θ| ≤ π)."""
    sign = -1.0 if q[0] < 0.0 else 1.0  # the shorter of the two rotations
    w = sign * q[0]
    s = math.sqrt(q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    scale = 2.0 * sign if s < 1e-12 else 2.0 * sign * math.atan2(s, w) / s
    for i in range(3):
        out[i] = scale * q[1 + i]


@kernel
def _eskf_mocap_update_into(p, v, q, P, p_meas, q_meas, sigma_position, sigma_attitude,
                            p_out, v_out, q_out, P_out):
    """`eskf_mocap_update`, compiled: writes p_out, v_out, q_out, P_out.

    H selects δp and δθ (error indices 0-2, 6-8), so H P Hᵀ, P Hᵀ and K H are
    index selections; S is solved by its Cholesky factor."""
    idx = np.array([0, 1, 2, 6, 7, 8])
    r = np.array([sigma_position ** 2] * 3 + [sigma_attitude ** 2] * 3)
    nu = np.empty(6)
    for i in range(3):
        nu[i] = p_meas[i] - p[i]
    q_conj = np.array([q[0], -q[1], -q[2], -q[3]])
    dq = np.empty(4)
    quat_multiply_into(q_conj, q_meas, dq)
    log = np.empty(3)
    _quat_log_into(dq, log)
    nu[3:6] = log
    S = np.empty((6, 6))
    for a in range(6):
        for b in range(6):
            S[a, b] = P[idx[a], idx[b]]
        S[a, a] += r[a]
    K = np.empty((ERROR_SIZE, 6))  # K = P Hᵀ S⁻¹, row by row
    row = np.empty(6)
    for i in range(ERROR_SIZE):
        for a in range(6):
            row[a] = P[i, idx[a]]
        solve_spd_into(S, row, K[i])
    dx = np.zeros(ERROR_SIZE)
    for i in range(ERROR_SIZE):
        for a in range(6):
            dx[i] += K[i, a] * nu[a]
    # Joseph form: (I − K H) P (I − K H)ᵀ + K R Kᵀ.
    A = np.eye(ERROR_SIZE)
    for i in range(ERROR_SIZE):
        for a in range(6):
            A[i, idx[a]] -= K[i, a]
    P1 = np.empty((ERROR_SIZE, ERROR_SIZE))
    _sandwich_into(A, P, P1)
    for i in range(ERROR_SIZE):
        for j in range(ERROR_SIZE):
            for a in range(6):
                P1[i, j] += K[i, a] * r[a] * K[j, a]
    for i in range(3):
        p_out[i] = p[i] + dx[i]
        v_out[i] = v[i] + dx[3 + i]
    dq_fold = np.empty(4)
    rotation_vector_to_quat_into(dx[6:9], dq_fold)
    quat_multiply_into(q, dq_fold, q_out)
    norm = math.sqrt(q_out[0] ** 2 + q_out[1] ** 2 + q_out[2] ** 2 + q_out[3] ** 2)
    for i in range(4):
        q_out[i] /= norm
    # Reset Jacobian G = I − S(δθ/2) on the attitude block (Solà eq. 287).
    G = np.eye(ERROR_SIZE)
    h0, h1, h2 = 0.5 * dx[6], 0.5 * dx[7], 0.5 * dx[8]
    G[6, 7], G[6, 8], G[7, 8] = h2, -h1, h0
    G[7, 6], G[8, 6], G[8, 7] = -h2, h1, -h0
    _sandwich_into(G, P1, P_out)
    for i in range(ERROR_SIZE):
        for j in range(i + 1, ERROR_SIZE):
            m = 0.5 * (P_out[i, j] + P_out[j, i])
            P_out[i, j] = m
            P_out[j, i] = m


def eskf_mocap_update(p, v, q, P, p_meas, q_meas, sigma_position, sigma_attitude):
    """The mocap correction of the error-state filter (Solà 2017, eqs. 274-278:
    innovation [p_m − p, Log(q⁻¹ ⊗ q_m)], H = [[I, 0, 0], [0, 0, I]], the
    Joseph form), then the error reset (eq. 287). Compiled
    (`_eskf_mocap_update_into`).

    Returns:
        (p, v, q, P) corrected.
    """
    out = np.empty(3), np.empty(3), np.empty(4), np.empty((ERROR_SIZE, ERROR_SIZE))
    f64 = np.float64
    _eskf_mocap_update_into(np.asarray(p, f64), np.asarray(v, f64), np.asarray(q, f64),
                            np.ascontiguousarray(P, f64), np.asarray(p_meas, f64),
                            np.asarray(q_meas, f64), float(sigma_position),
                            float(sigma_attitude), *out)
    return out
