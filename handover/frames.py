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

The four transforms of the robot and the person (`trunk_relative_pose`,
`trunk_relative_velocity`, `trunk_in_camera`, `object_in_shoulder`) run on
one node in the supervisor and the planner and on 21 in the NMPC, a few
hundred times per simulated second: each is one compiled row kernel
(`handover.jit`) behind its numpy wrapper, which handles the batch axes.
"""

import dataclasses
import math

import numpy as np

from handover.jit import kernel
from handover.rotations import (broadcast_rows, quat_rotate_jacobian_into,
                                quat_to_rotation_into, yaw_rotation)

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

@kernel
def _trunk_relative_pose_rows(X, h, p, Jp, q, Jq):
    """The kernel of `trunk_relative_pose`; h: where x_h starts in x. The
    Jacobians come in zeroed."""
    for k in range(X.shape[0]):
        x = X[k]
        psi = x[h + 3]
        c, s = math.cos(psi), math.sin(psi)
        d0, d1, d2 = x[0] - x[h], x[1] - x[h + 1], x[2] - x[h + 2]
        # R_z(ψ)ᵀ d and its derivatives.
        p[k, 0] = c * d0 + s * d1
        p[k, 1] = -s * d0 + c * d1
        p[k, 2] = d2
        Jp[k, 0, 0], Jp[k, 0, 1], Jp[k, 1, 0], Jp[k, 1, 1], Jp[k, 2, 2] = c, s, -s, c, 1.0
        Jp[k, 0, h], Jp[k, 0, h + 1], Jp[k, 1, h], Jp[k, 1, h + 1] = -c, -s, s, -c
        Jp[k, 2, h + 2] = -1.0
        Jp[k, 0, h + 3] = -s * d0 + c * d1
        Jp[k, 1, h + 3] = -c * d0 - s * d1
        # q_z(ψ)* ⊗ q_B: q_z(ψ)* = [cos ψ/2, 0, 0, −sin ψ/2], as its left matrix.
        ch, sh = math.cos(0.5 * psi), math.sin(0.5 * psi)
        w, a, b, z = x[3], x[4], x[5], x[6]
        q[k, 0] = ch * w + sh * z
        q[k, 1] = ch * a + sh * b
        q[k, 2] = -sh * a + ch * b
        q[k, 3] = -sh * w + ch * z
        Jq[k, 0, 3], Jq[k, 0, 6], Jq[k, 1, 4], Jq[k, 1, 5] = ch, sh, ch, sh
        Jq[k, 2, 4], Jq[k, 2, 5], Jq[k, 3, 3], Jq[k, 3, 6] = -sh, ch, -sh, ch
        # ∂/∂ψ = (dq_z*/dψ) ⊗ q_B, dq_z*/dψ = [−sin(ψ/2)/2, 0, 0, −cos(ψ/2)/2].
        e0, e3 = -0.5 * sh, -0.5 * ch
        Jq[k, 0, h + 3] = w * e0 - z * e3
        Jq[k, 1, h + 3] = a * e0 - b * e3
        Jq[k, 2, h + 3] = b * e0 + a * e3
        Jq[k, 3, h + 3] = z * e0 + w * e3


def trunk_relative_pose(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray,
                                                np.ndarray]:
    """Ht_p_B and Ht_q_B of eq. (7), with their Jacobians w.r.t. x.

    Ht_p_B = R_Htᵀ (p_B − p_Ht) and Ht_R_B = R_Htᵀ R_B, the latter as the
    quaternion Ht_q_B = q_z(ψ)* ⊗ q_B (R_Ht = R_z(ψ), roll = pitch = 0 (II-C1)).
    (Compiled: `_trunk_relative_pose_rows`.)

    Returns:
        p_HtB (..., 3), J_p (..., 3, nx), q_HtB (..., 4), J_q (..., 4, nx).
    """
    (X,), batch = broadcast_rows(x, sizes=(np.shape(x)[-1],))
    K, nx = X.shape
    p, q = np.empty((K, 3)), np.empty((K, 4))
    J_p, J_q = np.zeros((K, 3, nx)), np.zeros((K, 4, nx))
    _trunk_relative_pose_rows(X, layout_of(X).psi - 3, p, J_p, q, J_q)
    return (p.reshape(batch + (3,)), J_p.reshape(batch + (3, nx)),
            q.reshape(batch + (4,)), J_q.reshape(batch + (4, nx)))


@kernel
def _trunk_relative_velocity_rows(X, U, h, v, Jv, w_out, Jw):
    """The kernel of `trunk_relative_velocity`; U: the rows of u_h. The
    Jacobians come in zeroed."""
    R = np.empty((3, 3))
    J = np.empty((3, 4))
    q_conj = np.empty(4)
    w_Ht = np.zeros(3)
    for k in range(X.shape[0]):
        x, u = X[k], U[k]
        psi = x[h + 3]
        c, s = math.cos(psi), math.sin(psi)
        om = u[3]
        d0, d1 = x[0] - x[h], x[1] - x[h + 1]
        # rel = v_B − v_Ht − S(ω_Ht) d, S(ω_Ht) d = (−Ω d1, Ω d0, 0).
        r0 = x[7] - u[0] - (-om * d1)
        r1 = x[8] - u[1] - om * d0
        r2 = x[9] - u[2]
        v[k, 0] = c * r0 + s * r1
        v[k, 1] = -s * r0 + c * r1
        v[k, 2] = r2
        Jv[k, 0, 7], Jv[k, 0, 8], Jv[k, 1, 7], Jv[k, 1, 8], Jv[k, 2, 9] = c, s, -s, c, 1.0
        # R_zᵀ S(ω_Ht) = [[s Ω, −c Ω, 0], [c Ω, s Ω, 0], 0]: −it for p_B, +it for p_Ht.
        Jv[k, 0, 0], Jv[k, 0, 1] = -(s * om), -(-c * om)
        Jv[k, 1, 0], Jv[k, 1, 1] = -(c * om), -(s * om)
        Jv[k, 0, h], Jv[k, 0, h + 1] = s * om, -c * om
        Jv[k, 1, h], Jv[k, 1, h + 1] = c * om, s * om
        Jv[k, 0, h + 3] = -s * r0 + c * r1
        Jv[k, 1, h + 3] = -c * r0 - s * r1
        # Ht_ω_B = B_ω_B − R_Bᵀ ω_Ht; R_Bᵀ [0, 0, Ω] is Ω times R_B's last row.
        quat_to_rotation_into(x[3:7], R)
        for i in range(3):
            w_out[k, i] = x[10 + i] - R[2, i] * om
            Jw[k, i, 10 + i] = 1.0
        # −∂(R(q)ᵀ ω_Ht)/∂q: ∂(R(q*) ω)/∂q* with its vector columns negated.
        q_conj[0], q_conj[1], q_conj[2], q_conj[3] = x[3], -x[4], -x[5], -x[6]
        w_Ht[2] = om
        quat_rotate_jacobian_into(q_conj, w_Ht, J)
        for i in range(3):
            Jw[k, i, 3] = -J[i, 0]
            for j in range(1, 4):
                Jw[k, i, 3 + j] = J[i, j]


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
    (Compiled: `_trunk_relative_velocity_rows`.)

    Returns:
        v_HtB (..., 3), J_v (..., 3, nx), w_HtB (..., 3), J_w (..., 3, nx).
        u_h is a parameter: no Jacobian w.r.t. it.
    """
    (X, U), batch = broadcast_rows(x, u_h, sizes=(np.shape(x)[-1], 4))
    K, nx = X.shape
    v, w = np.empty((K, 3)), np.empty((K, 3))
    J_v, J_w = np.zeros((K, 3, nx)), np.zeros((K, 3, nx))
    _trunk_relative_velocity_rows(X, U, layout_of(X).psi - 3, v, J_v, w, J_w)
    return (v.reshape(batch + (3,)), J_v.reshape(batch + (3, nx)),
            w.reshape(batch + (3,)), J_w.reshape(batch + (3, nx)))


@kernel
def _trunk_relative_velocity_by_u_h_rows(X, h, Jv, Jw):
    """The kernel of `trunk_relative_velocity_by_u_h`: ∂/∂u_h of
    `_trunk_relative_velocity_rows`' v and w, into Jv, Jw (K, 3, 4)."""
    R = np.empty((3, 3))
    for k in range(X.shape[0]):
        x = X[k]
        c, s = math.cos(x[h + 3]), math.sin(x[h + 3])
        d0, d1 = x[0] - x[h], x[1] - x[h + 1]
        # r = v_B − v_Ht − S(ω_Ht) d: ∂r/∂v_Ht = −I, ∂r/∂Ω = (d1, −d0, 0); v = R_zᵀ r.
        Jv[k, 0, 0], Jv[k, 0, 1], Jv[k, 0, 2], Jv[k, 0, 3] = -c, -s, 0.0, c * d1 - s * d0
        Jv[k, 1, 0], Jv[k, 1, 1], Jv[k, 1, 2], Jv[k, 1, 3] = s, -c, 0.0, -s * d1 - c * d0
        Jv[k, 2, 0], Jv[k, 2, 1], Jv[k, 2, 2], Jv[k, 2, 3] = 0.0, 0.0, -1.0, 0.0
        quat_to_rotation_into(x[3:7], R)
        for i in range(3):  # w = B_ω_B − R_Bᵀ [0, 0, Ω]
            Jw[k, i, 0] = Jw[k, i, 1] = Jw[k, i, 2] = 0.0
            Jw[k, i, 3] = -R[2, i]


def trunk_relative_velocity_by_u_h(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """∂/∂u_h of `trunk_relative_velocity`'s Ht_v_B and Ht_ω_B (both affine in
    u_h), (..., 3, 4) each: what a change of the person's velocity does to
    the motion task (the RTI's feedback, `RtiSolver.feedback`)."""
    x = np.asarray(x, dtype=float)
    X = np.ascontiguousarray(x).reshape(-1, x.shape[-1])
    Jv, Jw = np.empty((X.shape[0], 3, 4)), np.empty((X.shape[0], 3, 4))
    _trunk_relative_velocity_by_u_h_rows(X, layout_of(X).psi - 3, Jv, Jw)
    batch = x.shape[:-1]
    return Jv.reshape(batch + (3, 4)), Jw.reshape(batch + (3, 4))


@kernel
def _trunk_in_camera_rows(X, h, p_BS, R_SB, p_HtP, with_point, p, J):
    """The kernel of `trunk_in_camera` (`with_point`: p_HtP is used). J
    comes in zeroed."""
    R = np.empty((3, 3))
    A = np.empty((3, 3))
    JR = np.empty((3, 4))
    q_conj = np.empty(4)
    d = np.empty(3)
    e = np.empty(3)
    for k in range(X.shape[0]):
        x = X[k]
        psi = x[h + 3]
        c, s = math.cos(psi), math.sin(psi)
        for i in range(3):
            d[i] = x[h + i] - x[i]
        if with_point:
            d[0] += c * p_HtP[0] - s * p_HtP[1]
            d[1] += s * p_HtP[0] + c * p_HtP[1]
            d[2] += p_HtP[2]
        quat_to_rotation_into(x[3:7], R)
        # e = R_Bᵀ d − p_BS; A = R_SB R_Bᵀ.
        for i in range(3):
            e[i] = R[0, i] * d[0] + R[1, i] * d[1] + R[2, i] * d[2] - p_BS[i]
        for i in range(3):
            p[k, i] = R_SB[i, 0] * e[0] + R_SB[i, 1] * e[1] + R_SB[i, 2] * e[2]
            for j in range(3):
                A[i, j] = R_SB[i, 0] * R[j, 0] + R_SB[i, 1] * R[j, 1] + R_SB[i, 2] * R[j, 2]
                J[k, i, h + j] = A[i, j]
                J[k, i, j] = -A[i, j]
        # R_SB ∂(R(q)ᵀ d)/∂q, the latter ∂(R(q*) d)/∂q* with its vector columns negated.
        q_conj[0], q_conj[1], q_conj[2], q_conj[3] = x[3], -x[4], -x[5], -x[6]
        quat_rotate_jacobian_into(q_conj, d, JR)
        for j in range(1, 4):
            for i in range(3):
                JR[i, j] = -JR[i, j]
        for i in range(3):
            for j in range(4):
                J[k, i, 3 + j] = (R_SB[i, 0] * JR[0, j] + R_SB[i, 1] * JR[1, j]
                                  + R_SB[i, 2] * JR[2, j])
        if with_point:
            # A (dR_z/dψ) Ht_p_P.
            g0, g1 = -s * p_HtP[0] - c * p_HtP[1], c * p_HtP[0] - s * p_HtP[1]
            for i in range(3):
                J[k, i, h + 3] = A[i, 0] * g0 + A[i, 1] * g1


def trunk_in_camera(x: np.ndarray, p_BS: np.ndarray, R_BS: np.ndarray,
                    p_HtP: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """S_p_Ht = R_BSᵀ (R_WBᵀ (p_Ht − p_B) − p_BS), the trunk seen by the sensor S.

    With `p_HtP`, the same for a point P fixed on the trunk (e.g. the chest
    markers' centre, `human_model.chest_marker_view`): p_Ht becomes
    p_Ht + R_z(ψ) Ht_p_P, which also depends on the person's yaw ψ.
    (Compiled: `_trunk_in_camera_rows`.)

    Returns:
        p_SHt (..., 3) (or p_SP), J (..., 3, nx).
    """
    (X,), batch = broadcast_rows(x, sizes=(np.shape(x)[-1],))
    K, nx = X.shape
    p, J = np.empty((K, 3)), np.zeros((K, 3, nx))
    point = np.zeros(3) if p_HtP is None else np.asarray(p_HtP, dtype=float)
    _trunk_in_camera_rows(X, layout_of(X).psi - 3, np.asarray(p_BS, dtype=float),
                          np.ascontiguousarray(np.asarray(R_BS, dtype=float).T), point,
                          p_HtP is not None, p, J)
    return p.reshape(batch + (3,)), J.reshape(batch + (3, nx))


@kernel
def _object_in_shoulder_rows(X, h, p_BO, p_HtHs, R_HsHt, p, J):
    """The kernel of `object_in_shoulder`. J comes in zeroed."""
    R = np.empty((3, 3))
    A = np.empty((3, 3))
    JR = np.empty((3, 4))
    d = np.empty(3)
    e = np.empty(3)
    for k in range(X.shape[0]):
        x = X[k]
        psi = x[h + 3]
        c, s = math.cos(psi), math.sin(psi)
        quat_to_rotation_into(x[3:7], R)
        for i in range(3):
            d[i] = x[i] + (R[i, 0] * p_BO[0] + R[i, 1] * p_BO[1] + R[i, 2] * p_BO[2]) - x[h + i]
        # e = R_z(ψ)ᵀ d − Ht_p_Hs; A = R_HsHt R_z(ψ)ᵀ.
        e[0] = c * d[0] + s * d[1] - p_HtHs[0]
        e[1] = -s * d[0] + c * d[1] - p_HtHs[1]
        e[2] = d[2] - p_HtHs[2]
        # dR_zᵀ/dψ d = (−s d0 + c d1, −c d0 − s d1, 0).
        f0, f1 = -s * d[0] + c * d[1], -c * d[0] - s * d[1]
        quat_rotate_jacobian_into(x[3:7], p_BO, JR)
        for i in range(3):
            p[k, i] = R_HsHt[i, 0] * e[0] + R_HsHt[i, 1] * e[1] + R_HsHt[i, 2] * e[2]
            A[i, 0] = R_HsHt[i, 0] * c - R_HsHt[i, 1] * s
            A[i, 1] = R_HsHt[i, 0] * s + R_HsHt[i, 1] * c
            A[i, 2] = R_HsHt[i, 2]
            for j in range(3):
                J[k, i, j] = A[i, j]
                J[k, i, h + j] = -A[i, j]
            for j in range(4):
                J[k, i, 3 + j] = A[i, 0] * JR[0, j] + A[i, 1] * JR[1, j] + A[i, 2] * JR[2, j]
            J[k, i, h + 3] = R_HsHt[i, 0] * f0 + R_HsHt[i, 1] * f1


def object_in_shoulder(x: np.ndarray, p_BO: np.ndarray, p_HtHs: np.ndarray,
                       R_HtHs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Hs_p_O, the object in the receiving arm's shoulder frame (III-C1).

    p_WO = p_B + R_WB B_p_O; Ht_p_O = R_Htᵀ (p_WO − p_Ht) ("rototranslations
    similar to (7)"); Hs_p_O = R_HtHsᵀ (Ht_p_O − Ht_p_Hs).
    (Compiled: `_object_in_shoulder_rows`.)

    Returns:
        p_HsO (..., 3), J (..., 3, nx).
    """
    (X,), batch = broadcast_rows(x, sizes=(np.shape(x)[-1],))
    K, nx = X.shape
    p, J = np.empty((K, 3)), np.zeros((K, 3, nx))
    _object_in_shoulder_rows(X, layout_of(X).psi - 3, np.asarray(p_BO, dtype=float),
                             np.asarray(p_HtHs, dtype=float),
                             np.ascontiguousarray(np.asarray(R_HtHs, dtype=float).T), p, J)
    return p.reshape(batch + (3,)), J.reshape(batch + (3, nx))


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
