"""The frames of the paper (II) and the transforms between them, each once.

- World W: z up, gravity −9.81 z. Quaternions Hamilton, stored w first.
- Body B: the multi-rotor, state x_r of (1): p_WB, q_WB, v_WB, w_BB, γ.
- Trunk Ht: the person's (II-C1), at the middle of the shoulder line, x
  forward, z = z_W, so R_WHt = R_z(ψ); state x_h of (4): p_WHt, ψ.
- Shoulder Hs (one per arm, at ± half the shoulder width along y_Ht): x_Hs =
  x_Ht, y_Hs = z_Ht, z_Hs = −y_Ht, so the arm moves in the vertical plane
  x_Hs–y_Hs (`R_HtHs`, `p_HtHs`).
- Camera S: fixed on B at p_BS, R_BS, z_S the optical axis (OpenCV's x right,
  y down).
- Object O: fixed on B at p_BO.

The controller's state x = [x_r, x_h] of (10) (`StateLayout`) carries both
bodies; the transforms below take it with any leading batch axes, so the NMPC
evaluates a horizon in one call, and return their Jacobians w.r.t. x (checked
against finite differences in tests/test_frames.py and
tests/control/test_ocp_terms.py). The motion output y_m (22a) is B's pose and
twist in Ht, laid out by `YM_*`.
"""

import dataclasses

import numpy as np

from handover.rotations import (quat_conjugate, quat_from_yaw, quat_left_matrix,
                                quat_right_matrix, quat_rotate_jacobian,
                                quat_rotate_transpose_jacobian, quat_to_rotation,
                                yaw_rotation, yaw_rotation_derivative)

# Layout of one node of the motion output y_m (22a), 13 values.
YM_P = slice(0, 3)  # Ht_p_B [m]
YM_Q = slice(3, 7)  # Ht_q_B, w first
YM_V = slice(7, 10)  # Ht_v_B [m/s]
YM_W = slice(10, 13)  # Ht_w_B [rad/s]
YM_SIZE = 13

#: R_HtHs, the same for both shoulders: columns x_Hs = x_Ht, y_Hs = z_Ht,
#: z_Hs = −y_Ht.
R_HtHs = np.array([[1.0, 0.0, 0.0],
                   [0.0, 0.0, -1.0],
                   [0.0, 1.0, 0.0]])
SIDES = ("right", "left")


@dataclasses.dataclass(frozen=True)
class StateLayout:
    """Named slices of the controller state x = [x_r, x_h] of (10).

    Args:
        n: the number of actuators (rotors) of the GTMR.
    """

    n: int

    @property
    def nx_r(self) -> int:
        return 13 + self.n

    @property
    def nx(self) -> int:
        return 17 + self.n

    P_WB = slice(0, 3)
    Q_WB = slice(3, 7)
    V_WB = slice(7, 10)
    W_BB = slice(10, 13)

    @property
    def gamma(self) -> slice:
        return slice(13, 13 + self.n)

    @property
    def x_r(self) -> slice:
        return slice(0, 13 + self.n)

    @property
    def x_h(self) -> slice:
        return slice(13 + self.n, 17 + self.n)

    @property
    def p_WHt(self) -> slice:
        return slice(13 + self.n, 16 + self.n)

    @property
    def psi(self) -> int:
        return 16 + self.n


def layout_of(x: np.ndarray) -> StateLayout:
    """The layout of x (..., nx), from its size; raises ValueError below 21."""
    nx = x.shape[-1]
    if nx < 21:
        raise ValueError(f"state size {nx} < 21: x = [x_r (13+n, n >= 4), x_h (4)]")
    return StateLayout(nx - 17)


def zero_jacobian(x: np.ndarray, m: int) -> np.ndarray:
    """Zeros (..., m, nx) for the Jacobian of m outputs w.r.t. x."""
    return np.zeros(x.shape[:-1] + (m, x.shape[-1]))


def transpose(R: np.ndarray) -> np.ndarray:
    """Rᵀ of each matrix of a batch (..., 3, 3)."""
    return np.swapaxes(R, -1, -2)


def matvec(M: np.ndarray, v: np.ndarray) -> np.ndarray:
    """M v for batches of matrices (..., m, k) and vectors (..., k)."""
    # matmul, not einsum: BLAS-backed and ~2x faster on these small batches.
    M = np.asarray(M)
    v = np.asarray(v)
    return (M @ v[..., None])[..., 0]


# --------------------------------------------------------------------------
# B in Ht, eqs. (7)-(9); Ht in S, (19); O in Hs (III-C1).
# --------------------------------------------------------------------------

def trunk_relative_pose(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                np.ndarray]:
    """Ht_p_B and Ht_q_B of eq. (7), with their Jacobians w.r.t. x.

    Ht_p_B = R_Htᵀ (p_B − p_Ht) and Ht_R_B = R_Htᵀ R_B, the latter as the
    quaternion Ht_q_B = q_z(ψ)* ⊗ q_B (R_Ht = R_z(ψ), roll = pitch = 0 (II-C1)).

    Returns:
        p_HtB (..., 3), J_p (..., 3, nx), q_HtB (..., 4), J_q (..., 4, nx).
    """
    x = np.asarray(x, dtype=float)
    L = layout_of(x)
    psi = x[..., L.psi]
    Rz = yaw_rotation(psi)
    dRz = yaw_rotation_derivative(psi)
    d = x[..., L.P_WB] - x[..., L.p_WHt]
    p_HtB = matvec(transpose(Rz), d)
    J_p = zero_jacobian(x, 3)
    J_p[..., :, L.P_WB] = transpose(Rz)
    J_p[..., :, L.p_WHt] = -transpose(Rz)
    J_p[..., :, L.psi] = matvec(transpose(dRz), d)

    q_B = x[..., L.Q_WB]
    qz_conj = quat_conjugate(quat_from_yaw(psi))
    q_HtB = matvec(quat_left_matrix(qz_conj), q_B)
    dqz_conj = np.zeros(psi.shape + (4,))
    dqz_conj[..., 0] = -0.5 * np.sin(0.5 * psi)
    dqz_conj[..., 3] = -0.5 * np.cos(0.5 * psi)
    J_q = zero_jacobian(x, 4)
    J_q[..., :, L.Q_WB] = quat_left_matrix(qz_conj)
    J_q[..., :, L.psi] = matvec(quat_right_matrix(q_B), dqz_conj)
    return p_HtB, J_p, q_HtB, J_q


def trunk_relative_velocity(x: np.ndarray, u_h: np.ndarray) -> tuple[
        np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Ht_v_B of eq. (8a) and Ht_ω_B of eqs. (8b), (9), with Jacobians w.r.t. x.

    The trunk's velocities come from the human input of (5): v_Ht = u_h[0:3],
    ω_Ht = [0, 0, Ω_ψ] with Ω_ψ = u_h[3].

    (8a): Ht_v_B = R_Htᵀ (v_B − v_Ht − S(ω_Ht) R_Ht Ht_p_B).
    (8b), (9): S(Ht_ω_B) = Ht_R_Bᵀ [S(Ht_ω_W) R_Htᵀ R_B + R_Htᵀ S(ω_B) R_B] with
    Ht_ω_W = −R_Htᵀ ω_Ht. Expanding, S(Ht_ω_B) = R_Bᵀ S(ω_B − ω_Ht) R_B, so
    Ht_ω_B = R_Bᵀ (ω_B − ω_Ht) = B_ω_B − R_Bᵀ ω_Ht: the angular velocity of B
    relative to Ht, *expressed in B* (that is what (8b) computes, whatever its
    name suggests). With roll = pitch = 0 its z component is ψ̇_B − Ω_ψ, as in
    the planner's reference. The test checks this form against (8b) literally.

    Returns:
        v_HtB (..., 3), J_v (..., 3, nx), w_HtB (..., 3), J_w (..., 3, nx).
        u_h is a parameter: no Jacobian w.r.t. it.
    """
    x = np.asarray(x, dtype=float)
    u_h = np.asarray(u_h, dtype=float)
    L = layout_of(x)
    psi = x[..., L.psi]
    Rz = yaw_rotation(psi)
    dRz = yaw_rotation_derivative(psi)
    w_Ht = np.zeros(np.broadcast_shapes(psi.shape, u_h.shape[:-1]) + (3,))
    w_Ht[..., 2] = u_h[..., 3]
    S_w = np.zeros(w_Ht.shape + (3,))
    S_w[..., 0, 1] = -w_Ht[..., 2]
    S_w[..., 1, 0] = w_Ht[..., 2]
    d = x[..., L.P_WB] - x[..., L.p_WHt]
    rel = x[..., L.V_WB] - u_h[..., 0:3] - matvec(S_w, d)
    v_HtB = matvec(transpose(Rz), rel)
    J_v = zero_jacobian(x, 3)
    RzT_Sw = transpose(Rz) @ S_w
    J_v[..., :, L.V_WB] = transpose(Rz)
    J_v[..., :, L.P_WB] = -RzT_Sw
    J_v[..., :, L.p_WHt] = RzT_Sw
    J_v[..., :, L.psi] = matvec(transpose(dRz), rel)

    q_B = x[..., L.Q_WB]
    R_B = quat_to_rotation(q_B)
    w_HtB = x[..., L.W_BB] - matvec(transpose(R_B), w_Ht)
    J_w = zero_jacobian(x, 3)
    J_w[..., :, L.W_BB] = np.eye(3)
    J_w[..., :, L.Q_WB] = -quat_rotate_transpose_jacobian(q_B, w_Ht)
    return v_HtB, J_v, w_HtB, J_w


def trunk_in_camera(x: np.ndarray, p_BS: np.ndarray, R_BS: np.ndarray,
                    p_HtP: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """S_p_Ht = R_BSᵀ (R_WBᵀ (p_Ht − p_B) − p_BS), the trunk seen by the sensor S.

    With `p_HtP`, the same for a point P fixed on the trunk (e.g. the chest
    markers' centre, `human_model.chest_marker_view`): p_Ht becomes
    p_Ht + R_z(ψ) Ht_p_P, which also depends on the person's yaw ψ.

    Returns:
        p_SHt (..., 3) (or p_SP), J (..., 3, nx).
    """
    x = np.asarray(x, dtype=float)
    L = layout_of(x)
    q_B = x[..., L.Q_WB]
    R_B = quat_to_rotation(q_B)
    d = x[..., L.p_WHt] - x[..., L.P_WB]
    if p_HtP is not None:
        psi = x[..., L.psi]
        p_HtP = np.asarray(p_HtP, dtype=float)
        d = d + matvec(yaw_rotation(psi), p_HtP)
    R_SB = np.asarray(R_BS, dtype=float).T
    p_SHt = matvec(R_SB, matvec(transpose(R_B), d) - p_BS)
    J = zero_jacobian(x, 3)
    A = R_SB @ transpose(R_B)
    J[..., :, L.p_WHt] = A
    J[..., :, L.P_WB] = -A
    J[..., :, L.Q_WB] = R_SB @ quat_rotate_transpose_jacobian(q_B, d)
    if p_HtP is not None:
        J[..., :, L.psi] = matvec(A, matvec(yaw_rotation_derivative(psi), p_HtP))
    return p_SHt, J


def object_in_shoulder(x: np.ndarray, p_BO: np.ndarray, p_HtHs: np.ndarray,
                       R_HtHs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hs_p_O, the object in the receiving arm's shoulder frame (III-C1).

    p_WO = p_B + R_WB B_p_O; Ht_p_O = R_Htᵀ (p_WO − p_Ht) ("rototranslations
    similar to (7)"); Hs_p_O = R_HtHsᵀ (Ht_p_O − Ht_p_Hs).

    Returns:
        p_HsO (..., 3), J (..., 3, nx).
    """
    x = np.asarray(x, dtype=float)
    L = layout_of(x)
    psi = x[..., L.psi]
    Rz = yaw_rotation(psi)
    dRz = yaw_rotation_derivative(psi)
    q_B = x[..., L.Q_WB]
    p_BO = np.asarray(p_BO, dtype=float)
    d = x[..., L.P_WB] + matvec(quat_to_rotation(q_B), p_BO) - x[..., L.p_WHt]
    R_HsHt = np.asarray(R_HtHs, dtype=float).T
    p_HsO = matvec(R_HsHt, matvec(transpose(Rz), d) - p_HtHs)
    A = R_HsHt @ transpose(Rz)
    J = zero_jacobian(x, 3)
    J[..., :, L.P_WB] = A
    J[..., :, L.p_WHt] = -A
    J[..., :, L.Q_WB] = A @ quat_rotate_jacobian(q_B, p_BO)
    J[..., :, L.psi] = matvec(R_HsHt @ transpose(dRz), d)
    return p_HsO, J


# --------------------------------------------------------------------------
# The trunk frame in the world, and the shoulders in the trunk.
# --------------------------------------------------------------------------

def trunk_to_world(x_h: np.ndarray, p_HtP: np.ndarray) -> np.ndarray:
    """p_WP = p_WHt + R_z(ψ) Ht_p_P for points fixed on the trunk; x_h (..., 4)
    = [p_WHt, ψ], p_HtP (..., 3) broadcast against it."""
    x_h = np.asarray(x_h, dtype=float)
    return x_h[..., :3] + matvec(yaw_rotation(x_h[..., 3]), np.asarray(p_HtP, dtype=float))


def world_to_trunk(x_h: np.ndarray, p_WP: np.ndarray) -> np.ndarray:
    """Ht_p_P = R_z(ψ)ᵀ (p_WP − p_WHt), the inverse of `trunk_to_world`."""
    x_h = np.asarray(x_h, dtype=float)
    return matvec(transpose(yaw_rotation(x_h[..., 3])), np.asarray(p_WP, dtype=float)
                  - x_h[..., :3])


def p_HtHs(side: str, shoulder_width: float) -> np.ndarray:
    """The shoulder joint Hs of the `side` arm in the trunk frame: (0, ±w/2, 0)
    [m], + for the left arm (y_Ht points to the person's left)."""
    if side not in SIDES:
        raise ValueError(f"side = {side!r}: expected one of {SIDES}")
    half = 0.5 * float(shoulder_width)
    return np.array([0.0, half if side == "left" else -half, 0.0])


def shoulder_from_trunk(p_HtO: np.ndarray, p_HtHs: np.ndarray) -> np.ndarray:
    """Hs_p_O = R_HtHsᵀ (Ht_p_O − Ht_p_Hs); (..., 3) -> (..., 3)."""
    return (np.asarray(p_HtO, dtype=float) - p_HtHs) @ R_HtHs  # row form of Rᵀ v
