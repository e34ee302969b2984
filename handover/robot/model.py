"""The generically-tilted multi-rotor (GTMR) model of the paper, Sec. II-A.

Pure numpy, no Drake system: the plant (`robot.plant.GtmrPlant`), the NMPC's
prediction model and the tests all call these functions, so eqs. (1)–(3)
live here once.

State (1), `x = [p_WB (3), q_WB (4, w first), v_WB (3), w_BB (3), γ (n)]`:
position of the body origin B (= its centre of mass) in W, the unit
quaternion of R_WB, the velocity of B in W, the body rates of B in W
expressed in B, and the n actuator forces (rotor thrusts) [N]. Input
`u = γ̇` (n) [N/s], eq. (2).

Every function broadcasts over leading axes: `x` of shape (..., 13 + n) and
`u` of shape (..., n) give results of shape (..., ·), so a whole NMPC
horizon is one call.

Quaternion note: R(q) is the polynomial of `rotations.quat_to_rotation`,
which is a rotation only for |q| = 1. The dynamics are that polynomial
extension (no normalisation inside), and the analytic Jacobian is its exact
derivative, so finite differences agree with it everywhere.
"""

import dataclasses
import functools
from typing import NamedTuple

import numpy as np

from handover.jit import kernel
from handover.rotations import (cross, cross_into, quat_multiply_into, quat_rotate_jacobian_into,
                                quat_to_rotation, quat_to_rotation_into, yaw_of_rotation,
                                yaw_rotation)

# Named slices of the state (1).
P_WB = slice(0, 3)
Q_WB = slice(3, 7)
V_WB = slice(7, 10)
W_BB = slice(10, 13)
RIGID_BODY_SIZE = 13

GRAVITY = 9.81  # m/s^2, standard gravity rounded as in the paper's models.
Z_W = np.array([0.0, 0.0, 1.0])
#: How the thrust-rate bounds (20b) depend on the thrust (`robot.rotors.rotor_rate_scale`).
ROTOR_RATE_MODELS = ("constant", "motor")

#: Names of the 13 rigid-body entries of the state (1); γ names follow.
STATE_NAMES = (["p_WB_x", "p_WB_y", "p_WB_z", "q_WB_w", "q_WB_x", "q_WB_y", "q_WB_z",
                "v_WB_x", "v_WB_y", "v_WB_z", "w_BB_x", "w_BB_y", "w_BB_z"])


def gamma_slice(n: int) -> slice:
    """The slice of γ (the n rotor thrusts) in the state (1)."""
    return slice(RIGID_BODY_SIZE, RIGID_BODY_SIZE + n)


def state_size(n: int) -> int:
    """13 + n, the size of the state (1)."""
    return RIGID_BODY_SIZE + n


def robot_state_names(n: int) -> list[str]:
    """Names of the state (1) for `namedview`: STATE_NAMES then gamma_0 … gamma_{n-1}."""
    return list(STATE_NAMES) + [f"gamma_{i}" for i in range(n)]


def input_names(n: int) -> list[str]:
    """Names of the input u_r = γ̇ (2): gamma_dot_0 … gamma_dot_{n-1}."""
    return [f"gamma_dot_{i}" for i in range(n)]


@functools.cache
def robot_state_view(n: int):
    """A `namedview` class of the state (1) for n rotors (x.p_WB_x, x.gamma_0, …)."""
    from pydrake.common.containers import namedview  # a plain helper, no system
    return namedview(f"GtmrState{n}", robot_state_names(n))


class KernelConstants(NamedTuple):
    """A robot's constants as the compiled dynamics read them (contiguous)."""
    J: np.ndarray
    J_inv: np.ndarray
    G_f: np.ndarray
    G_tau: np.ndarray
    weight_W: np.ndarray  # the object's weight in W, [0, 0, -m_o g] [N]
    R_BO: np.ndarray
    p_BO: np.ndarray
    # The rotors' limits (20): [γ_min, γ_max, γ̇_min, γ̇_max] (4, n), and
    # whether the rate bounds follow the motor model (`robot.rotors.rotor_rate_scale`).
    rotor_limits: np.ndarray
    motor: bool


@dataclasses.dataclass(frozen=True, eq=False)
class GtmrParams:
    """Everything the dynamics (2)–(3) need, as numpy arrays (SI units).

    Built by `handover.robot.config.RobotConfig.params()` from the model file and
    the robot configuration; tests may build it by hand.

    Attributes:
        mass: m of (3c), the robot without the carried object [kg].
        inertia: J (3x3) about the centre of mass (origin of B), in B [kg m^2].
        G_f: force allocation matrix (3 x n), thrusts [N] -> force in B [N].
        G_tau: moment allocation matrix (3 x n), thrusts [N] -> moment in B [N m].
        gamma_min, gamma_max: thrust bounds (n,) [N], (20a).
        gamma_dot_min, gamma_dot_max: thrust-rate bounds (n,) [N/s], (20b),
            at full thrust γ_max (the widest); `robot.rotors.rotor_rate_bounds` gives them
            at any γ.
        rotor_rate_model: how the thrust-rate bounds (20b) depend on γ:
            "constant" (everywhere [γ̇_min, γ̇_max]) or "motor" (γ = c_f ω²
            with the motor's ω̇ bounded, so the bounds scale as √(γ/γ_max);
            the model of the paper's ref. [12]). See `robot.rotors`.
        p_BO: position of the object frame O in B (3,) [m].
        R_BO: orientation of O in B (3x3).
        object_mass: m_o, the carried object [kg]; its weight acts through the
            last term of (3c) unless another wrench on O is given.
        p_BS: position of the camera frame S in B (3,) [m].
        R_BS: orientation of S in B (3x3): z_S optical axis along x_B, x_S right
            (= -y_B), y_S down (= -z_B), OpenCV convention.
        gravity: g [m/s^2].
    """
    mass: float
    inertia: np.ndarray
    G_f: np.ndarray
    G_tau: np.ndarray
    gamma_min: np.ndarray
    gamma_max: np.ndarray
    gamma_dot_min: np.ndarray
    gamma_dot_max: np.ndarray
    rotor_rate_model: str = "constant"
    p_BO: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    R_BO: np.ndarray = dataclasses.field(default_factory=lambda: np.eye(3))
    object_mass: float = 0.0
    p_BS: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(3))
    R_BS: np.ndarray = dataclasses.field(
        default_factory=lambda: np.array([[0.0, 0.0, 1.0],
                                          [-1.0, 0.0, 0.0],
                                          [0.0, -1.0, 0.0]]))
    gravity: float = GRAVITY

    def __post_init__(self):
        # Frozen arrays: a GtmrParams is shared between systems; nobody may
        # change it under another's feet.
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if isinstance(value, (np.ndarray, list, tuple)):
                array = np.array(value, dtype=float)
                array.flags.writeable = False
                object.__setattr__(self, f.name, array)
        n = self.G_f.shape[-1]
        shapes = dict(inertia=(3, 3), G_f=(3, n), G_tau=(3, n), gamma_min=(n,),
                      gamma_max=(n,), gamma_dot_min=(n,), gamma_dot_max=(n,),
                      p_BO=(3,), R_BO=(3, 3), p_BS=(3,), R_BS=(3, 3))
        for name, shape in shapes.items():
            if getattr(self, name).shape != shape:
                raise ValueError(f"GtmrParams.{name} has shape "
                                 f"{getattr(self, name).shape}, expected {shape}")
        if self.rotor_rate_model not in ROTOR_RATE_MODELS:
            raise ValueError(f"GtmrParams.rotor_rate_model is {self.rotor_rate_model!r}, "
                             f"expected one of {ROTOR_RATE_MODELS}")
        object.__setattr__(self, "_inertia_inv", np.linalg.inv(self.inertia))
        # What the compiled dynamics read, as contiguous arrays, made once.
        object.__setattr__(self, "_kernel_constants", KernelConstants(
            J=np.ascontiguousarray(self.inertia), J_inv=np.ascontiguousarray(self._inertia_inv),
            G_f=np.ascontiguousarray(self.G_f), G_tau=np.ascontiguousarray(self.G_tau),
            weight_W=np.array([0.0, 0.0, -self.object_mass * self.gravity]),
            R_BO=np.ascontiguousarray(self.R_BO), p_BO=np.ascontiguousarray(self.p_BO),
            rotor_limits=np.array([self.gamma_min, self.gamma_max, self.gamma_dot_min,
                                   self.gamma_dot_max]),
            motor=self.rotor_rate_model == "motor"))

    @property
    def n(self) -> int:
        """The number of rotors."""
        return self.G_f.shape[1]

    @property
    def inertia_inv(self) -> np.ndarray:
        """J⁻¹ (3x3), computed once."""
        return self._inertia_inv

    @property
    def kernel_constants(self) -> "KernelConstants":
        """The arrays the compiled dynamics read (contiguous), made once."""
        return self._kernel_constants

    @property
    def allocation(self) -> np.ndarray:
        """[G_f; G_tau] (6 x n), thrusts -> body wrench [force; moment] in B."""
        return np.vstack([self.G_f, self.G_tau])


def allocation_matrices(p_BR: np.ndarray, axes_B: np.ndarray, spin: np.ndarray,
                        drag_to_thrust: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """G_f and G_τ of (3c) from the rotor layout.

    Rotor i at p_i (in B) pushes γ_i along its unit thrust axis a_i, and its
    spinning propeller's drag exerts a reaction moment c_i γ_i along ±a_i:

        G_f[:, i] = a_i,    G_τ[:, i] = p_i × a_i + spin_i c_i a_i.

    Sign convention of `spin`: spin_i = +1 for a propeller turning clockwise
    seen from above (from the tip of a_i looking back at the rotor), i.e. its
    angular velocity is along -a_i; the motor's reaction on the body is then
    along +a_i (the body is pushed counter-clockwise). spin_i = -1 is the
    counter-clockwise propeller.

    Args:
        p_BR: rotor centres in B, (n, 3) [m].
        axes_B: thrust axes in B, (n, 3), normalised here.
        spin: ±1 per rotor, (n,).
        drag_to_thrust: c_i = (drag moment)/(thrust) per rotor, (n,) [m].

    Returns:
        (G_f, G_tau), each (3, n).
    """
    p_BR = np.asarray(p_BR, dtype=float).reshape(-1, 3)
    axes = np.asarray(axes_B, dtype=float).reshape(-1, 3)
    axes = axes / np.linalg.norm(axes, axis=-1, keepdims=True)
    n = p_BR.shape[0]
    spin = np.broadcast_to(np.asarray(spin, dtype=float), (n,))
    c = np.broadcast_to(np.asarray(drag_to_thrust, dtype=float), (n,))
    G_f = axes.T.copy()
    G_tau = (cross(p_BR, axes) + (spin * c)[:, None] * axes).T
    return G_f, G_tau


def object_weight_O(q_WB: np.ndarray, params: GtmrParams) -> np.ndarray:
    """^O f_O = R_WOᵀ (-m_o g z_W), R_WO = R_WB R_BO: the object's weight in O."""
    weight_B = _rotate_transpose(quat_to_rotation(q_WB), _weight_W(params))
    return weight_B @ params.R_BO  # R_BOᵀ v for row vectors


def object_wrench_B(q_WB: np.ndarray, params: GtmrParams, f_O_O: np.ndarray | None = None,
                    tau_O_O: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The last term of eq. (3c): the wrench on the carried object O, moved to B.

    f_W = R_WO ^O f_O (force in W), τ_B = S(^B p_O) ^B R_O ^O f_O + ^B R_O ^O τ_O
    (moment about B, in B). With `f_O_O` None the object's weight acts,
    ^O f_O = R_WOᵀ (-m_o g z_W); then f_W = -m_o g z_W exactly and
    τ_B = S(^B p_O) R_WBᵀ (-m_o g z_W) (R_BO R_BOᵀ = I taken exactly).

    Args:
        q_WB: (..., 4).
        params: the robot.
        f_O_O: force on the object, in O (..., 3) [N]; None: its weight.
        tau_O_O: moment on the object about O, in O (..., 3) [N m]; None: zero.

    Returns:
        (f_W (..., 3), tau_B (..., 3)).
    """
    return _object_wrench(quat_to_rotation(q_WB), params, f_O_O, tau_O_O)


def _weight_W(params: GtmrParams) -> np.ndarray:
    return np.array([0.0, 0.0, -params.object_mass * params.gravity])


def _rotate_transpose(R: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rᵀ v for stacks: (..., 3, 3), (..., 3) -> (..., 3)."""
    return np.einsum("...ji,...j->...i", R, v)


@kernel
def _matvec_into(M, v, out):
    """out = M v (M (r, c), v (c,))."""
    for i in range(M.shape[0]):
        s = 0.0
        for j in range(M.shape[1]):
            s += M[i, j] * v[j]
        out[i] = s


@kernel
def _object_wrench_into(R_WB, weight, f_O_O, tau_O_O, weight_W, R_BO, p_BO, f_W, tau_B):
    """The last term of (3c) for one state (see `object_wrench_B`): with
    `weight`, ^O f_O is the object's weight and f_W = weight_W exactly; else
    f_B = ^B R_O ^O f_O, f_W = R_WB f_B and τ_B adds ^B R_O ^O τ_O."""
    f_B = np.empty(3)
    if weight:
        for i in range(3):
            f_W[i] = weight_W[i]
            f_B[i] = R_WB[0, i] * weight_W[0] + R_WB[1, i] * weight_W[1] + R_WB[2, i] * weight_W[2]
    else:
        _matvec_into(R_BO, f_O_O, f_B)
        _matvec_into(R_WB, f_B, f_W)
    cross_into(p_BO, f_B, tau_B)
    if not weight:
        tau = np.empty(3)
        _matvec_into(R_BO, tau_O_O, tau)
        for i in range(3):
            tau_B[i] += tau[i]


@kernel
def _object_wrench_rows(R_WB, weight, f_O_O, tau_O_O, weight_W, R_BO, p_BO, f_W, tau_B):
    for r in range(R_WB.shape[0]):
        _object_wrench_into(R_WB[r], weight, f_O_O[r], tau_O_O[r], weight_W, R_BO, p_BO,
                            f_W[r], tau_B[r])


#: The kernels' wrench rows when the object's weight acts (not read).
NO_WRENCH = np.zeros((1, 3))


def _wrench_rows(params, f_O_O, tau_O_O, batch):
    """(weight?, ^O f_O rows, ^O τ_O rows, batch) for the kernels."""
    if f_O_O is None:
        return True, NO_WRENCH, NO_WRENCH, batch
    tau = np.zeros(3) if tau_O_O is None else tau_O_O
    f, tau = np.asarray(f_O_O, dtype=float), np.asarray(tau, dtype=float)
    batch = np.broadcast_shapes(batch, f.shape[:-1], tau.shape[:-1])
    return (False,
            np.ascontiguousarray(np.broadcast_to(f, batch + (3,)).reshape(-1, 3)),
            np.ascontiguousarray(np.broadcast_to(tau, batch + (3,)).reshape(-1, 3)), batch)


def _object_wrench(R_WB, params, f_O_O, tau_O_O):
    """`object_wrench_B` with R_WB = R(q) already computed (the one implementation)."""
    R_WB = np.asarray(R_WB, dtype=float)
    weight, f, tau, batch = _wrench_rows(params, f_O_O, tau_O_O, R_WB.shape[:-2])
    R = np.ascontiguousarray(np.broadcast_to(R_WB, batch + (3, 3)).reshape(-1, 3, 3))
    rows = R.shape[0]
    if weight:
        f = tau = np.zeros((rows, 3))
    f_W, tau_B = np.empty((rows, 3)), np.empty((rows, 3))
    k = params.kernel_constants
    _object_wrench_rows(R, weight, f, tau, k.weight_W, k.R_BO, k.p_BO, f_W, tau_B)
    return f_W.reshape(batch + (3,)), tau_B.reshape(batch + (3,))


@kernel
def gtmr_dynamics_rows(x, u, weight, f_O_O, tau_O_O, mass, gravity, J, J_inv, G_f, G_tau,
                        weight_W, R_BO, p_BO, xdot):
    """`gtmr_dynamics` row by row: x (N, 13 + n), u (N, n), the object's
    wrench rows (N or 1, 3) unless `weight`; writes xdot (N, 13 + n)."""
    n = u.shape[1]
    R = np.empty((3, 3))
    f_W, tau_obj_B = np.empty(3), np.empty(3)
    w_quat, q_dot = np.zeros(4), np.empty(4)
    thrust_B, thrust_W, Jw, w_x_Jw, torque = (np.empty(3), np.empty(3), np.empty(3),
                                              np.empty(3), np.empty(3))
    for r in range(x.shape[0]):
        q, w, gamma = x[r, 3:7], x[r, 10:13], x[r, 13:13 + n]
        quat_to_rotation_into(q, R)
        k = 0 if weight else r
        _object_wrench_into(R, weight, f_O_O[k], tau_O_O[k], weight_W, R_BO, p_BO, f_W,
                            tau_obj_B)
        _matvec_into(G_f, gamma, thrust_B)
        _matvec_into(R, thrust_B, thrust_W)
        _matvec_into(J, w, Jw)
        cross_into(w, Jw, w_x_Jw)
        _matvec_into(G_tau, gamma, torque)
        for i in range(3):
            torque[i] = -w_x_Jw[i] + torque[i] + tau_obj_B[i]
        w_quat[1], w_quat[2], w_quat[3] = w[0], w[1], w[2]
        quat_multiply_into(q, w_quat, q_dot)
        for i in range(3):
            xdot[r, i] = x[r, 7 + i]
        for i in range(4):
            xdot[r, 3 + i] = 0.5 * q_dot[i]
        for i in range(3):
            xdot[r, 7 + i] = (thrust_W[i] + f_W[i]) / mass
        xdot[r, 9] = -gravity + xdot[r, 9]
        _matvec_into(J_inv, torque, xdot[r, 10:13])
        for i in range(n):
            xdot[r, 13 + i] = u[r, i]


def gtmr_dynamics(x: np.ndarray, u: np.ndarray, params: GtmrParams,
                  f_O_O: np.ndarray | None = None,
                  tau_O_O: np.ndarray | None = None) -> np.ndarray:
    """ẋ of the GTMR: eqs. (2), (3a), (3b), (3c), batched over leading axes.

        ṗ = v,  q̇ = ½ q ⊗ [0; ω],  γ̇ = u_r,
        m v̇ = -m g z_W + R_WB G_f γ + R_WO ^O f_O,
        J ω̇ = -ω × J ω + G_τ γ + S(^B p_O) ^B R_O ^O f_O + ^B R_O ^O τ_O.

    m is the robot's mass without the object; the object's weight enters only
    through the last term (see `object_wrench_B`). Compiled row by row
    (`gtmr_dynamics_rows`): the plant calls it on one state a thousand
    times per simulated second, the NMPC on its horizon's stages.

    Args:
        x: state (1), (..., 13 + n).
        u: u_r = γ̇, (..., n) [N/s].
        params: the robot.
        f_O_O, tau_O_O: wrench on the object in O, (..., 3) each; None: its weight.

    Returns:
        ẋ, shape broadcast of x and u, (..., 13 + n).
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    n = params.n
    nx = state_size(n)
    k = params.kernel_constants
    if (x.ndim == 1 and u.ndim == 1 and (f_O_O is None or np.ndim(f_O_O) == 1)
            and (tau_O_O is None or np.ndim(tau_O_O) == 1)):  # the plant's call: one row
        weight = f_O_O is None
        f = NO_WRENCH if weight else np.asarray(f_O_O, dtype=float).reshape(1, 3)
        tau = NO_WRENCH if tau_O_O is None else np.asarray(tau_O_O, dtype=float).reshape(1, 3)
        xdot = np.empty((1, nx))
        gtmr_dynamics_rows(x.reshape(1, nx), u.reshape(1, n), weight, f, tau,
                            params.mass, params.gravity, k.J, k.J_inv, k.G_f, k.G_tau,
                            k.weight_W, k.R_BO, k.p_BO, xdot)
        return xdot[0]
    batch = x.shape[:-1] if x.shape[:-1] == u.shape[:-1] else np.broadcast_shapes(
        x.shape[:-1], u.shape[:-1])
    weight, f, tau, batch = _wrench_rows(params, f_O_O, tau_O_O, batch)
    if x.shape[:-1] != batch:
        x = np.broadcast_to(x, batch + (nx,))
    if u.shape[:-1] != batch:
        u = np.broadcast_to(u, batch + (n,))
    x = np.ascontiguousarray(x).reshape(-1, nx)
    u = np.ascontiguousarray(u).reshape(-1, n)
    xdot = np.empty((x.shape[0], nx))
    gtmr_dynamics_rows(x, u, weight, f, tau, params.mass, params.gravity, k.J, k.J_inv,
                        k.G_f, k.G_tau, k.weight_W, k.R_BO, k.p_BO, xdot)
    return xdot.reshape(batch + (nx,))


@kernel
def gtmr_jacobian_rows(x, n, mass, J, J_inv, G_f, G_tau, weight_W, p_BO, A, B):
    """`gtmr_dynamics_jacobian` row by row: x (N, 13 + n); writes A (N, nx,
    nx) and B (N, nx, n), zero outside the blocks set here."""
    R = np.empty((3, 3))
    thrust_B, Jw = np.empty(3), np.empty(3)
    dthrust = np.empty((3, 4))
    q_conj, dweight = np.empty(4), np.empty((3, 4))
    S_pO = np.zeros((3, 3))
    S_pO[0, 1], S_pO[0, 2], S_pO[1, 2] = -p_BO[2], p_BO[1], -p_BO[0]
    S_pO[1, 0], S_pO[2, 0], S_pO[2, 1] = p_BO[2], -p_BO[1], p_BO[0]
    M = np.empty((3, 3))
    for r in range(x.shape[0]):
        q, w, gamma = x[r, 3:7], x[r, 10:13], x[r, 13:13 + n]
        Ar = A[r]
        for i in range(3):
            Ar[i, 7 + i] = 1.0
        # q̇ = ½ q ⊗ [0; ω]: ∂/∂q = ½ Rm([0; ω]), ∂/∂ω = ½ L(q)[:, 1:].
        wx, wy, wz = w[0], w[1], w[2]
        Ar[3, 4], Ar[3, 5], Ar[3, 6] = -0.5 * wx, -0.5 * wy, -0.5 * wz
        Ar[4, 3], Ar[5, 3], Ar[6, 3] = 0.5 * wx, 0.5 * wy, 0.5 * wz
        Ar[4, 5], Ar[4, 6] = 0.5 * wz, -0.5 * wy
        Ar[5, 4], Ar[5, 6] = -0.5 * wz, 0.5 * wx
        Ar[6, 4], Ar[6, 5] = 0.5 * wy, -0.5 * wx
        qw, qx, qy, qz = q[0], q[1], q[2], q[3]
        Ar[3, 10], Ar[3, 11], Ar[3, 12] = -0.5 * qx, -0.5 * qy, -0.5 * qz
        Ar[4, 10], Ar[4, 11], Ar[4, 12] = 0.5 * qw, -0.5 * qz, 0.5 * qy
        Ar[5, 10], Ar[5, 11], Ar[5, 12] = 0.5 * qz, 0.5 * qw, -0.5 * qx
        Ar[6, 10], Ar[6, 11], Ar[6, 12] = -0.5 * qy, 0.5 * qx, 0.5 * qw
        # v̇: ∂/∂q = ∂(R(q) G_f γ)/∂q / m, ∂/∂γ = R(q) G_f / m.
        _matvec_into(G_f, gamma, thrust_B)
        quat_rotate_jacobian_into(q, thrust_B, dthrust)
        quat_to_rotation_into(q, R)
        for i in range(3):
            for j in range(4):
                Ar[7 + i, 3 + j] = dthrust[i, j] / mass
            for k in range(n):
                s = 0.0
                for j in range(3):
                    s += R[i, j] * G_f[j, k]
                Ar[7 + i, 13 + k] = s / mass
        # ω̇: ∂/∂ω = J⁻¹ (S(Jω) − S(ω) J).
        _matvec_into(J, w, Jw)
        for j in range(3):  # M = S(Jω) − S(ω) J, column by column
            e0, e1, e2 = J[0, j], J[1, j], J[2, j]
            M[0, j] = -(wy * e2 - wz * e1)
            M[1, j] = -(wz * e0 - wx * e2)
            M[2, j] = -(wx * e1 - wy * e0)
        M[0, 1] += -Jw[2]
        M[0, 2] += Jw[1]
        M[1, 0] += Jw[2]
        M[1, 2] += -Jw[0]
        M[2, 0] += -Jw[1]
        M[2, 1] += Jw[0]
        for i in range(3):
            for j in range(3):
                Ar[10 + i, 10 + j] = (J_inv[i, 0] * M[0, j] + J_inv[i, 1] * M[1, j]
                                      + J_inv[i, 2] * M[2, j])
        # ∂ω̇/∂q = J⁻¹ S(p_BO) ∂(R(q)ᵀ weight_W)/∂q; R(q)ᵀ v = R(q*) v, and the
        # conjugate flips the vector part's columns.
        q_conj[0], q_conj[1], q_conj[2], q_conj[3] = qw, -qx, -qy, -qz
        quat_rotate_jacobian_into(q_conj, weight_W, dweight)
        for i in range(3):
            for j in range(1, 4):
                dweight[i, j] = -dweight[i, j]
        for i in range(3):
            for j in range(4):
                s = 0.0
                for k in range(3):
                    t = 0.0
                    for m in range(3):
                        t += S_pO[k, m] * dweight[m, j]
                    s += J_inv[i, k] * t
                Ar[10 + i, 3 + j] = s
            for k in range(n):
                s = 0.0
                for j in range(3):
                    s += J_inv[i, j] * G_tau[j, k]
                Ar[10 + i, 13 + k] = s
        for k in range(n):
            B[r, 13 + k, k] = 1.0


def gtmr_dynamics_jacobian(x: np.ndarray, u: np.ndarray,
                           params: GtmrParams) -> tuple[np.ndarray, np.ndarray]:
    """A = ∂ẋ/∂x and B = ∂ẋ/∂u of `gtmr_dynamics` with the object's weight.

    Analytic and exact (the weight's moment depends on q and is included):
        ∂q̇/∂q = ½ Rm([0; ω]), ∂q̇/∂ω = ½ L(q)[:, 1:],
        ∂v̇/∂q = (1/m) ∂(R(q) G_f γ)/∂q, ∂v̇/∂γ = (1/m) R(q) G_f,
        ∂ω̇/∂ω = J⁻¹ (S(Jω) - S(ω) J),
        ∂ω̇/∂q = J⁻¹ S(^B p_O) ∂(R(q)ᵀ (-m_o g z_W))/∂q, ∂ω̇/∂γ = J⁻¹ G_τ.
    Compiled row by row (`gtmr_jacobian_rows`).

    Args:
        x: (..., 13 + n); u: (..., n) (ẋ is affine in u, so only its batch shape matters).

    Returns:
        (A (..., 13+n, 13+n), B (..., 13+n, n)).
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    n = params.n
    nx = state_size(n)
    batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1])
    if x.shape[:-1] != batch:
        x = np.broadcast_to(x, batch + (nx,))
    rows = np.ascontiguousarray(x).reshape(-1, nx)
    A = np.zeros((rows.shape[0], nx, nx))
    B = np.zeros((rows.shape[0], nx, n))
    k = params.kernel_constants
    gtmr_jacobian_rows(rows, n, params.mass, k.J, k.J_inv, k.G_f, k.G_tau, k.weight_W,
                        k.p_BO, A, B)
    return A.reshape(batch + (nx, nx)), B.reshape(batch + (nx, n))


def hover_gamma(params: GtmrParams) -> np.ndarray:
    """γ for a level hover (R_WB = I, at rest) with the object's weight at its mount.

    The minimum-norm solution of [G_f; G_τ] γ = [(m + m_o) g z_B; -S(^B p_O)(-m_o g z_B)],
    i.e. zero v̇ and ω̇ in (3c).

    Raises:
        ValueError: the robot cannot hover level (the wrench is outside the
            range of the allocation), naming the residual.
    """
    g = params.gravity
    force_B = (params.mass + params.object_mass) * g * Z_W
    torque_B = -cross(params.p_BO, -params.object_mass * g * Z_W)
    wrench = np.concatenate([force_B, torque_B])
    gamma, *_ = np.linalg.lstsq(params.allocation, wrench, rcond=None)
    residual = np.linalg.norm(params.allocation @ gamma - wrench)
    if residual > 1e-9 * max(1.0, np.linalg.norm(wrench)):
        raise ValueError(f"the robot cannot hover level: allocation residual "
                         f"{residual:.3g} N (wrench {wrench.tolist()})")
    return gamma


def leveling_gamma(x: np.ndarray, params: GtmrParams, *, natural_frequency: float = 6.0,
                   damping: float = 0.8, climb_damping: float = 2.0) -> np.ndarray:
    """γ that levels the robot, keeping its heading, and stops its rotation,
    with the weights compensated: the NMPC's fallback when it cannot plan
    (not in the paper; open-loop hover thrust lets a tilted, turning robot
    fall over).

    The torque is a PD on the geometric attitude error to the level
    attitude of the same yaw, e_R = ½ vee(R_dᵀ R − Rᵀ R_d) (Lee, Leok and
    McClamroch, CDC 2010), through (3c):
        τ = J (−ω_n² e_R − 2 ζ ω_n ω) + ω × J ω − τ_object,
    its yaw part scaled down to what the rotors' bounds leave,
    and the force in B is the weight with a vertical damping,
    (m + m_o) (g − k_v v_z) R_WBᵀ z_W, its z_B part divided by cos(tilt) (at
    most 2x) so that a quadrotor, which has only that part, keeps its height
    while it levels. γ is the minimum-norm least-squares solution of
    [G_f; G_τ] γ = [f; τ] without the yaw torque, clipped to its bounds, plus
    as much of the yaw torque's solution as the bounds leave room for.

    Args:
        x: the robot's state (1), (13 + n,).
        params: the robot (its object's weight included, as carried).
        natural_frequency, damping: ω_n [rad/s] and ζ of the attitude loop.
        climb_damping: k_v [1/s].
    """
    x = np.asarray(x, dtype=float)
    q, w = x[Q_WB], x[W_BB]
    R = quat_to_rotation(q)
    R_d = yaw_rotation(yaw_of_rotation(R))
    E = R_d.T @ R - R.T @ R_d
    e_R = 0.5 * np.array([E[2, 1], E[0, 2], E[1, 0]])
    J = params.inertia
    _, tau_obj_B = _object_wrench(R, params, None, None)
    tau = (J @ (-natural_frequency ** 2 * e_R - 2 * damping * natural_frequency * w)
           + cross(w, J @ w) - tau_obj_B)
    g = params.gravity
    # Weight, and a vertical damping a_z = −k_v v_z so that a fall is braked.
    a_z = g - climb_damping * x[V_WB][2]
    f_B = (params.mass + params.object_mass) * a_z * (R.T @ Z_W)
    f_B[2] /= max(R[2, 2], 0.5) ** 2  # z_B part: m g cos θ -> m g / cos θ
    # Yaw comes last: a multi-rotor's yaw authority is weak (drag torques),
    # and the tool's weight, tilted, has a moment about z_B that would take
    # every rotor to a bound and leave none for roll and pitch.
    A = params.allocation
    gamma, *_ = np.linalg.lstsq(A, np.concatenate([f_B, tau[:2], [0.0]]), rcond=None)
    d_yaw, *_ = np.linalg.lstsq(A, np.array([0.0] * 5 + [tau[2]]), rcond=None)
    gamma = np.clip(gamma, params.gamma_min, params.gamma_max)
    room = np.where(d_yaw > 0, params.gamma_max - gamma, params.gamma_min - gamma)
    with np.errstate(divide="ignore", invalid="ignore"):
        limits = np.where(np.abs(d_yaw) > 1e-12, room / d_yaw, np.inf)
    scale = float(np.clip(np.min(limits), 0.0, 1.0))
    return np.clip(gamma + scale * d_yaw, params.gamma_min, params.gamma_max)


def hover_state(params: GtmrParams, p_WB=(0.0, 0.0, 0.0), yaw: float = 0.0) -> np.ndarray:
    """The state (1) of a level hover at p_WB with heading `yaw` [rad] and γ = hover_gamma."""
    x = np.zeros(state_size(params.n))
    x[P_WB] = p_WB
    x[Q_WB] = [np.cos(0.5 * yaw), 0.0, 0.0, np.sin(0.5 * yaw)]
    x[gamma_slice(params.n)] = hover_gamma(params)
    return x

