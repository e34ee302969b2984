"""The OCP of Sec. III, (21)–(23), over a whole horizon: `OcpEvaluator`.

`OcpEvaluator` evaluates the OCP's functions for all nodes at once (analytic
Jacobians from `ocp_terms` and the arm's ergonomics; the outputs and the
constraints in compiled kernels over the horizon, on the same per-state
kernels as the terms' own functions; the condensing's loops in
`control.condensing`): the
least-squares residuals of (23a), the state constraints (23g)–(23i) with the
barrier domains and the flight envelope, and the RK4 shooting map (23c).
The solvers use it: `control.rti.RtiSolver` (one condensed Gauss–Newton QP
per control sample, the default in the closed loop) and `control.ipopt`
(full nonlinear solves by IPOPT, for cold starts and reference solutions);
`control.nmpc.Nmpc` is the LeafSystem that runs them.

The OCP (what both solvers solve)
---------------------------------
State x = [x_r, x_h] (10), nx = 17 + n; input u = u_r = γ̇ (2); parameters
per solve: u_h (5) from the human filter, the motion reference y_m^r at
every node ((N+1) x 13, F_Ht, layout of `frames.YM_*`), the phase
(which selects the weight set). Nodes k = 0..N, step h = T/N, RK4.

    min  Σ_k Σ_j ‖y_j,k − y_j,k^r‖²_Wj + Σ_k ‖u_k‖²_Wu                 (23a)
    s.t. x_0 = x(t)                                                    (23b)
         x_k+1 = RK4(x_k, u_k; u_h)  (q renormalized, see rk4_step)    (23c)
         γ_min ≤ γ_k ≤ γ_max,        k = 1..N                          (23e)
         γ̇_min ≤ u_k ≤ γ̇_max,        k = 0..N−1                        (23f)
         c_ho,k ≥ (a1 − a2)²,        k = 1..N                          (23g)
         FoV in product form ≥ 0,    k = 1..N, not in SEARCH           (23h)-(23i)
         d_hr,k² ≥ (d_g + m_g)²,     k = 1..N        (addition: domain of (11))
         d_ho,k² ≥ (d_ref + m_ref)², k = 1..N, when the phase weighs y_ho
                                                      (addition: domain of (18))
         tilt_k ≤ tilt_max, |ω_k| ≤ ω_max, k = 1..N  (addition: flight envelope)

Node 0 is the measured state: its constraints cannot be changed by any
input, so they are not imposed (imposing them would make the problem
infeasible whenever the measurement is slightly outside).

Outputs y = [y_m (13), y_s, y_e (5), y_v] (21), 20 per node: y_m (22a) by
eqs. (7)–(9) with the reference quaternion's sign chosen closest to the
prediction (q and −q are the same attitude); y_s (11); y_e (22d) =
human_ergonomics.ergonomic_outputs of the object in the receiving shoulder frame;
y_v = 1 − cβ (22c). References of y_s, y_e, y_v are 0 (III-E).

Additions to the paper, documented here: the barrier domain constraints
above (the paper's cost alone cannot keep a solver's iterates inside
d_hr > d_g), the flight envelope (`ocp_terms.flight_envelope`: tilt and
body rates bounded, so the robot never throws itself over chasing a
reference that a turning person swings by meters), the FoV written as four
linear inequalities in S_p_Ht
(`ocp_terms.fov_constraints`) and tightened by `NmpcConfig.fov_margin`, and
off in SEARCH (`TaskWeights.fov_constraints`: the lost person's estimate is
stale, and keeping it in view would pin the search sweep to it), and
small relative-velocity weights in the REACH-like phases (see
`default_phase_weights`). The motion task's Ht_ω_B is what (8b) computes:
the relative angular velocity expressed in B (`frames.trunk_relative_velocity`).
The model carries the object's weight at its mount until the `Nmpc`
system's optional `object_grasped` input says the person holds it.
"""

import dataclasses

import numpy as np

from handover import frames
from handover.frames import YM_Q, YM_V, YM_W
from handover.control import ocp_terms as ot
from handover.control.condensing import (condense_into, condensed_residuals_into,
                                         condensed_rows_into)
from handover.control.weights import TASKS, NmpcConfig, TaskWeights
from handover.config import require, validate_tree
from handover.jit import kernel
from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.human import body as human_model
from handover.phases import Phase
from handover.robot.model import GtmrParams, hover_gamma, leveling_gamma
from handover.robot.rotors import rotor_rate_bounds, rotor_rate_scale


NY = 20  # outputs per node: y_m 13, y_s 1, y_e 5, y_v 1 (21)
Y_M = slice(0, 13)
Y_S = 13
Y_E = slice(14, 19)
Y_V = 19
NC = 11 + ot.ENVELOPE_ROWS  # per node: FoV 4, c_ho, d_hr², d_ho², marker FoV 4, envelope 7
C_FOV = slice(0, 4)
C_HO, C_HR, C_DHO = 4, 5, 6
C_MFOV = slice(7, 11)  # the chest markers' ball in the FoV (`TaskWeights.marker_in_view`)
C_ENV = slice(11, 11 + ot.ENVELOPE_ROWS)  # tilt, ±ω_B (`ocp_terms.flight_envelope`)
# The slices' starts and the tasks' places in `TASKS`, for the compiled kernels.
Y_E_START, C_MFOV_START, C_ENV_START = Y_E.start, C_MFOV.start, C_ENV.start
_T_MOTION, _T_SAFETY, _T_ERGONOMICS, _T_VISIBILITY, _T_INPUT = (
    TASKS.index(t) for t in ("motion", "safety", "ergonomics", "visibility", "u_r"))


@dataclasses.dataclass
class OcpParameters:
    """What changes between solves (the parameters p of (23c)).

    Attributes:
        x0: the measured controller state x(t) (nx,) (23b).
        u_h: the human input (4,) of (5) [m/s, rad/s].
        reference: y_m^r at nodes 0..N, (N+1, 13).
        phase: selects the weight set.
        guard_inflation: added to d_g + m_g in the hard guard constraint [m]
            and to d_g in the barrier (11): one value, or one per node 0..N
            (N+1,) (`weights.guard_inflation_nodes`); 0: the OCP of the paper.
    """

    x0: np.ndarray
    u_h: np.ndarray
    reference: np.ndarray
    phase: Phase
    guard_inflation: float | np.ndarray = 0.0

    def inflation_at_nodes(self, N: int) -> np.ndarray:
        """`guard_inflation` at nodes 0..N, (N+1,) (read-only)."""
        inflation = np.empty(N + 1)
        inflation[:] = self.guard_inflation  # broadcasts as np.broadcast_to would, cheaper
        inflation.flags.writeable = False
        return inflation


def task_costs(r_y: np.ndarray, r_u: np.ndarray) -> dict[str, float]:
    """(23a) per task (`TASKS`) from the residuals r_y (K, NY) of the outputs
    and r_u of the inputs (the RTI logs it at every step: one compiled pass)."""
    sums = np.zeros(len(TASKS))
    _task_sums_into(np.ascontiguousarray(r_y, dtype=float).reshape(-1, NY),
                    np.ascontiguousarray(r_u, dtype=float).reshape(-1), sums)
    return dict(zip(TASKS, sums.tolist()))


@kernel
def _task_sums_into(r_y, r_u, sums):
    """The squares of `task_costs` summed per task, in `TASKS`' order."""
    for k in range(r_y.shape[0]):
        for i in range(NY):
            task = (_T_MOTION if i < Y_S else _T_SAFETY if i == Y_S
                    else _T_VISIBILITY if i == Y_V else _T_ERGONOMICS)
            sums[task] += r_y[k, i] * r_y[k, i]
    for v in r_u:
        sums[_T_INPUT] += v * v


class OcpEvaluator:
    """The OCP's functions over a whole horizon, with analytic Jacobians.

    Args:
        params: the robot (GtmrParams); its p_BS, R_BS place the camera, its
            p_BO and object_mass the object.
        config: the NMPC configuration.
        alpha_h, alpha_v: the camera's horizontal and vertical FoV angles [rad]
            (take them from `camera.fov_angles`, one source).
        side: the receiving arm, "right" or "left"; None: from the
            configuration's `body.receiving_arm` (for "auto", per solve from the
            robot's side at x(t)).
        marker_view: the chest markers' ball of `TaskWeights.marker_in_view`
            (`human_model.chest_marker_view` of the person's model); None:
            that of the default markers on `config.body`.
    """

    def __init__(self, params: GtmrParams, config: NmpcConfig, alpha_h: float,
                 alpha_v: float, side: str | None = None,
                 marker_view: human_model.MarkerView | None = None):
        validate_tree(config)
        if side is not None:
            require(side in frames.SIDES, "side", side, f"one of {frames.SIDES}")
        self.side = side
        lo = 2 * config.fov_margin
        require(np.isfinite(alpha_h) and lo < alpha_h < np.pi, "alpha_h", alpha_h,
                f"in (2 fov_margin = {lo}, π) rad")
        require(np.isfinite(alpha_v) and lo < alpha_v < np.pi, "alpha_v", alpha_v,
                f"in (2 fov_margin = {lo}, π) rad")
        if marker_view is None:
            marker_view = human_model.chest_marker_view(
                human_model.HumanModelConfig(body=config.body))
        p_HtC = np.asarray(marker_view.p_HtC, dtype=float)
        require(p_HtC.shape == (3,) and np.all(np.isfinite(p_HtC)), "marker_view.p_HtC",
                marker_view.p_HtC, "a point (3,) in the trunk frame, m")
        require(np.isfinite(marker_view.radius) and marker_view.radius >= 0,
                "marker_view.radius", marker_view.radius, "a radius ≥ 0 m")
        self.marker_view = human_model.MarkerView(p_HtC, float(marker_view.radius))
        self.params = params
        self.config = config
        self.alpha_h = float(alpha_h)
        self.alpha_v = float(alpha_v)
        self.layout = frames.StateLayout(params.n)
        self.N = config.horizon_steps
        self.h = config.step
        self.nx = self.layout.nx
        self.nu = params.n
        self._arms = {s: human_arm.receiving_arm(config.body, s) for s in frames.SIDES}
        self.arm = self._arms["right"].arm  # both arms are the same
        self.c_ho_min = human_ergonomics.c_ho_lower_bound(self.arm)
        self.gamma_hover = hover_gamma(params)
        self.normalize = True
        # ∂F/∂u_h of the shooting map (23c): ẋ_h = u_h held over the step and
        # the robot's dynamics free of x_h, so RK4 moves x_h by exactly h u_h.
        self._state_by_u_h = np.zeros((self.nx, 4))
        self._state_by_u_h[self.layout.psi - 3:self.layout.psi + 1] = self.h * np.eye(4)
        #: The parameters θ = (x0, u_h) the RTI's preparation carries
        #: sensitivities to (`condense`'s leading columns of G).
        self.n_theta = self.nx + 4
        self._geometry_key = None
        self._geometry_value = None
        self._bounds_key = None
        self._residual_weights = {}  # `residual_weights`' values per weights
        self._bounds_value = None

    def without_object(self) -> "OcpEvaluator":
        """The same OCP for the robot after the person took the object: its
        weight at p_BO is gone from (3c) (object_mass 0)."""
        return OcpEvaluator(dataclasses.replace(self.params, object_mass=0.0), self.config,
                            self.alpha_h, self.alpha_v, self.side, self.marker_view)

    # ---- weights and sides ---------------------------------------------------

    def weights(self, phase: Phase) -> TaskWeights:
        return self.config.phase_weights[Phase(phase).name]

    def arm_for(self, side: str) -> human_arm.ReceivingArm:
        """The receiving arm of a side ("right" or "left")."""
        return self._arms[side]

    def receiving_arm(self, x0: np.ndarray) -> human_arm.ReceivingArm:
        """The receiving arm: this evaluator's side, or for "auto" in the
        configuration the side the robot is on at x0 (fixed per solve)."""
        side = self.side
        if side is None:
            body = self.config.body
            p_HtB = (frames.trunk_relative_pose(x0)[0] if body.receiving_arm == "auto"
                     else None)
            side = human_arm.receiving_side(body, p_HtB)
        return self._arms[side]

    # ---- model ---------------------------------------------------------------

    def shoot(self, X: np.ndarray, U: np.ndarray, u_h: np.ndarray, jacobian=True):
        """F(x_k, u_k) for k = 0..N−1 at once (the RK4 map (23c)).

        Returns:
            F (N, nx), and with `jacobian` A (N, nx, nx), B (N, nx, n).
        """
        return ot.rk4_step(X[:-1], U, u_h, self.h, self.params, self.normalize, jacobian)

    def condense(self, x0: np.ndarray, X_bar: np.ndarray, U_bar: np.ndarray,
                 u_h: np.ndarray, sensitivities: bool = False):
        """The linearized shooting map around (X̄, Ū), states eliminated.

        All N RK4 steps and Jacobians in one batched call; with
        d_k = F(x̄_k, ū_k) − x̄_k+1 and Δx_0 = 0 (X̄_0 := x0),
        Δx_k = g_k + G_k Δu, g_k+1 = A_k g_k + d_k, G_k+1 = A_k G_k + [.. B_k ..].

        With `sensitivities` (the RTI's preparation one period ahead,
        `RtiSolver.prepare`), G has nx + 4 leading columns Θ_k = ∂x_k/∂(x0,
        u_h): Θ_0 = [I 0], Θ_k+1 = A_k Θ_k + [0 ∂F/∂u_h]; the products of
        `condensed_residuals` and `condensed_rows` then carry them too.

        Returns:
            X̄ (N+1, nx) with X̄_0 = x0, g (N+1, nx), G (N+1, nx, [nx + 4 +] N·n).
        """
        N, n, nx = self.N, self.nu, self.nx
        X_bar = np.array(X_bar, dtype=float)
        X_bar[0] = x0
        F, A, B = self.shoot(X_bar, U_bar, u_h)
        g = np.zeros((N + 1, nx))
        lead = self.n_theta if sensitivities else 0
        G = np.zeros((N + 1, nx, lead + N * n))
        if sensitivities:
            G[0, :, :nx] = np.eye(nx)  # Θ_0 = [I 0]
        condense_into(A, B, F - X_bar[1:], g, G, lead, self._state_by_u_h)
        return X_bar, g, G

    def simulate(self, x0: np.ndarray, U: np.ndarray, u_h: np.ndarray) -> np.ndarray:
        """The states (N+1, nx) from x0 under U (single shooting)."""
        X = np.empty((U.shape[0] + 1, self.nx))
        X[0] = x0
        for k in range(U.shape[0]):
            X[k + 1] = ot.rk4_step(X[k], U[k], u_h, self.h, self.params, True, False)
        return X

    # ---- cost ----------------------------------------------------------------

    def _geometry(self, X: np.ndarray, receiving):
        """(S_p_Ht, ∂/∂x), (Hs_p_O, ∂/∂x) and (S_p_C, ∂/∂x) (the chest markers'
        centre) at the nodes X, shared by the outputs and the constraints
        (memoized on the last X and receiving)."""
        key = (X.shape, X.tobytes(), receiving.side)
        if self._geometry_key != key:
            self._geometry_value = (
                frames.trunk_in_camera(X, self.params.p_BS, self.params.R_BS),
                frames.object_in_shoulder(X, self.params.p_BO, receiving.p_HtHs,
                                          frames.R_HtHs),
                frames.trunk_in_camera(X, self.params.p_BS, self.params.R_BS,
                                   self.marker_view.p_HtC))
            self._geometry_key = key
        return self._geometry_value

    def outputs(self, X: np.ndarray, u_h: np.ndarray, receiving, jacobian=True,
                ergonomics=True, guard_inflation: float | np.ndarray = 0.0):
        """y (21) at every node: (K, 20) and ∂y/∂x (K, 20, nx).

        With `ergonomics` False, y_e (whose weights are then all zero) is left
        at 0 and not evaluated: the inverse kinematics is the costliest term.
        `guard_inflation` (`OcpParameters`; one value or one per node of X)
        grows d_g of the barrier (11) as it grows the hard guard constraint,
        so a robot inside the grown guard is pushed out, not only kept from
        coming closer.
        """
        cfg = self.config
        camera, (p_HsO, J_O), _ = self._geometry(X, receiving)
        X = np.ascontiguousarray(X, dtype=float)
        K = X.shape[0]
        y = np.empty((K, NY))
        J = np.empty((K, NY, self.nx))
        # Rows filled by assignment, which broadcasts as np.broadcast_to would
        # (a few µs against ~20 for broadcast_to and a copy).
        U_h = np.empty((K, 4))
        U_h[:] = u_h
        d_g = np.empty(K)
        d_g[:] = cfg.guard_distance + np.asarray(guard_inflation, dtype=float)
        _output_rows(X, U_h, self.layout.psi - 3, camera[0], camera[1], d_g, cfg.epsilon_m,
                     cfg.safety_min_gap, y, J)
        if ergonomics:
            y_e, dy_e = human_ergonomics.ergonomic_outputs(p_HsO, self.params.object_mass,
                                                           self.arm, cfg.ergonomics)
            y[:, Y_E] = y_e
            J[:, Y_E] = dy_e @ J_O
        return y, (J if jacobian else None)

    def output_references(self, y: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """y^r (K, 20): the motion reference (quaternion sign aligned with the
        prediction) and 0 for y_s, y_e, y_v (III-E)."""
        ref = np.zeros_like(y)
        ref[:, Y_M] = reference
        ref[:, YM_Q] = ot.align_quaternion_reference(reference[:, YM_Q], y[:, YM_Q])
        return ref

    def residuals(self, X, U, p: OcpParameters, receiving, jacobian=True):
        """The least-squares residuals of (23a): cost = ‖r_y‖² + ‖r_u‖².

        Returns:
            r_y (N+1, 20) = √W (y − y^r), J_y (N+1, 20, nx), r_u (N, n) = √w_u u,
            √w_u (scalar).
        """
        sw, ergonomics, su = self.residual_weights(p.phase)
        y, J = self.outputs(X, p.u_h, receiving, jacobian, ergonomics=ergonomics,
                            guard_inflation=p.guard_inflation)
        # r_y = √W (y − y^r) (`output_references`) and J_y = √W J in one
        # compiled pass: the RTI asks at every step.
        r_y = np.empty_like(y)
        J_y = np.empty_like(J) if jacobian else _NO_JACOBIAN
        _weighted_residuals_into(y, J if jacobian else _NO_JACOBIAN,
                                 np.ascontiguousarray(p.reference, dtype=float), sw, r_y, J_y)
        return r_y, (J_y if jacobian else None), su * U, su

    def residuals_by_u_h(self, X: np.ndarray, phase: Phase, lead: int) -> np.ndarray:
        """∂r_y/∂u_h held X fixed ((K·NY, lead), the last 4 columns; the others 0):
        √W times the motion task's velocity rows by u_h
        (`frames.trunk_relative_velocity_by_u_h`; no other output depends on u_h)."""
        sw = self.residual_weights(phase)[0]
        Jv, Jw = frames.trunk_relative_velocity_by_u_h(X)
        out = np.zeros((X.shape[0], NY, lead))
        out[:, YM_V, lead - 4:] = Jv * sw[YM_V, None]
        out[:, YM_W, lead - 4:] = Jw * sw[YM_W, None]
        return out.reshape(-1, lead)

    def residual_weights(self, phase: Phase) -> tuple[np.ndarray, bool, float]:
        """(√W (NY,) of (23a) (read-only), whether y_e is weighed, √w_u) of
        the phase's `TaskWeights`, kept per their values."""
        w = self.weights(phase)
        key = (tuple(w.motion), w.safety, tuple(w.ergonomics), w.visibility, w.u_r)
        value = self._residual_weights.get(key)
        if value is None:
            sw = np.sqrt(w.output_weights())
            sw.flags.writeable = False
            value = self._residual_weights[key] = (sw, bool(np.any(sw[Y_E] > 0)),
                                                   np.sqrt(w.u_r))
        return value

    def condensed_residuals(self, J_y: np.ndarray, r_y: np.ndarray, G: np.ndarray,
                            g: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The residuals of (23a) over the condensed states x_k = x̄_k + g_k +
        G_k ΔU (`condense`), linearized: r_y,k + J_y,k Δx_k = r0_k + M_k ΔU.

        Returns:
            M (N+1, 20, N·n) and r0 (N+1, 20).
        """
        K = J_y.shape[0]
        M = np.empty((K, NY, G.shape[2]))
        r0 = np.empty((K, NY))
        condensed_residuals_into(np.ascontiguousarray(J_y), np.ascontiguousarray(r_y), G, g,
                                  self.nu, M, r0)
        return M, r0

    def cost(self, X, U, p: OcpParameters, receiving=None) -> tuple[float, dict]:
        """(23a) and its value per task (dict TASKS -> float)."""
        receiving = self.receiving_arm(p.x0) if receiving is None else receiving
        r_y, _, r_u, _ = self.residuals(X, U, p, receiving, jacobian=False)
        per = task_costs(r_y, r_u)
        return sum(per.values()), per

    # ---- constraints -----------------------------------------------------------

    def constraint_lower_bounds(self, phase: Phase, guard_inflation: float = 0.0
                                ) -> np.ndarray:
        """lb (NC,) of `state_constraints` c ≥ lb; the FoV rows are −∞ where the
        phase's `fov_constraints` is off, the marker FoV rows also where its
        `marker_in_view` is off, the d_ho row unless the phase weighs y_ho; the
        guard row is (d_g + m_g + guard_inflation)²."""
        cfg = self.config
        w = self.weights(phase)
        lb = np.zeros(NC)
        if not w.fov_constraints:
            lb[C_FOV] = -np.inf
        if w.fov_constraints and w.marker_in_view:
            lb[C_MFOV] = ot.fov_ball_lower_bound(self.marker_view.radius,
                                                 *self._fov_angles())
        else:
            lb[C_MFOV] = -np.inf
        lb[C_HO] = self.c_ho_min
        lb[C_HR] = self.guard_lower_bound(guard_inflation)
        uses_ho = self.weights(phase).ergonomics[3] > 0.0
        lb[C_DHO] = (cfg.ergonomics.d_ref + cfg.handover_margin) ** 2 if uses_ho \
            else -np.inf
        lb[C_ENV] = [np.cos(np.radians(cfg.tilt_max_deg))] + [-cfg.body_rate_max] * 6
        return lb

    def guard_lower_bound(self, guard_inflation: float | np.ndarray = 0.0):
        """The guard row's bound (23g): (d_g + m_g + guard_inflation)² [m²]
        (one per value of `guard_inflation`)."""
        cfg = self.config
        return (cfg.guard_distance + cfg.guard_margin + guard_inflation) ** 2

    def state_lower_bounds(self, p: OcpParameters) -> np.ndarray:
        """lb (N, NC) of `state_constraints` at nodes 1..N: the phase's
        `constraint_lower_bounds`, the guard row's at each node's inflation
        (`OcpParameters.guard_inflation`); read-only."""
        return self.node_bounds(p)[0][:, :NC]

    def node_bounds(self, p: OcpParameters) -> tuple[np.ndarray, np.ndarray]:
        """(lb, ub), each (N, NC + 2n), of the rows of block k = 0..N−1:
        [c(x_k+1) (NC), γ_k+1 (n), r_k (n)]: `constraint_lower_bounds` (c has
        no upper bound), (23e) at nodes 1..N, and (23f) at nodes 0..N−1 as
        `rotor_rate_rows`."""
        # They change only with the phase and the guard's inflation, which
        # grows with the time the person is unseen (at nearly every step):
        # the phase's are kept, the guard's column filled in; read-only (the
        # RTI asks at every step).
        phase = Phase(p.phase)
        inflation = p.inflation_at_nodes(self.N)[1:]
        if self._bounds_key is None or self._bounds_key[0] != phase:
            N, n = self.N, self.nu
            prm = self.params
            lb = np.concatenate([np.broadcast_to(self.constraint_lower_bounds(phase), (N, NC)),
                                 np.broadcast_to(prm.gamma_min, (N, n)),
                                 np.broadcast_to(prm.gamma_dot_min, (N, n))], axis=1)
            ub = np.concatenate([np.full((N, NC), np.inf),
                                 np.broadcast_to(prm.gamma_max, (N, n)),
                                 np.broadcast_to(prm.gamma_dot_max, (N, n))], axis=1)
            lb.flags.writeable = ub.flags.writeable = False
            self._bounds_key, self._bounds_value = (phase, bytes(N * 8)), (lb, ub)
        key = inflation.tobytes()
        if self._bounds_key[1] != key:
            lb = self._bounds_value[0].copy()
            lb[:, C_HR] = self.guard_lower_bound(inflation)
            lb.flags.writeable = False
            self._bounds_key, self._bounds_value = (phase, key), (lb, self._bounds_value[1])
        return self._bounds_value

    def rotor_rate_rows(self, X: np.ndarray, U: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(23f), γ̇_min(γ_k) ≤ u_k ≤ γ̇_max(γ_k) at nodes k = 0..N−1, as
        r_k = u_k / s(γ_k) ∈ [γ̇_min, γ̇_max] (the bounds at γ_max; s from
        `robot.rotors.rotor_rate_scale`: for the motor model √(γ/γ_max), so the
        rows are the bounds (20b) exactly, divided by s > 0).

        Returns:
            (r (N, n) [N/s], ∂r/∂u (N, n) [the diagonal], ∂r/∂γ (N, n)).
        """
        s, dlns = rotor_rate_scale(X[:-1, self.layout.gamma], self.params)
        r = U / s
        return r, 1.0 / s, -r * dlns

    def condensed_rows(self, X: np.ndarray, U: np.ndarray, G: np.ndarray, g: np.ndarray,
                       receiving) -> tuple[np.ndarray, np.ndarray]:
        """The constraint rows of the condensed QP, linearized in U = Ū + ΔU
        through the states x_k = x̄_k + g_k + G_k ΔU (`condense`; Δx_0 = 0, so
        node 0's rotor-rate rows are linear in u_0): per block k = 0..N−1 the
        rows of `node_bounds`, [c(x_k+1) (NC), γ_k+1 (n) (23e), r_k (n)
        (23f, `rotor_rate_rows`)].

        Returns:
            the rows' values at ΔU = 0 (N, NC + 2n) and ∂/∂U (N, NC + 2n, N·n).
        """
        c, J_c = self.state_constraints(X, receiving)  # shares the outputs' geometry
        N, n = self.N, self.nu
        value = np.empty((N, NC + 2 * n))
        A = np.empty((N, NC + 2 * n, G.shape[2]))
        k = self.params.kernel_constants
        condensed_rows_into(c, J_c, G, g, np.ascontiguousarray(X, dtype=float),
                             np.ascontiguousarray(U, dtype=float), self.layout.gamma.start,
                             k.rotor_limits, k.motor, value, A)
        return value, A

    def _fov_angles(self) -> tuple[float, float]:
        """The OCP's FoV angles: the camera's, less 2 `fov_margin` [rad]."""
        m = 2 * self.config.fov_margin
        return self.alpha_h - m, self.alpha_v - m

    def state_constraints(self, X: np.ndarray, receiving, jacobian=True):
        """c(x) (K, NC) ≥ lb at every node, and ∂c/∂x (K, NC, nx).

        Rows: FoV (23h)-(23i) in product form (4), c_ho (23g), d_hr² (domain
        of (11)), d_ho² (domain of (18)), the chest markers' centre in the FoV
        (4, the same pyramid), the flight envelope (7). All smooth everywhere.
        """
        (p_SHt, J_S), (p_HsO, J_O), (p_SC, J_C) = self._geometry(X, receiving)
        K = X.shape[0]
        c = np.empty((K, NC))
        J = np.empty((K, NC, self.nx))
        _constraint_rows(np.ascontiguousarray(X, dtype=float), self.layout.psi - 3,
                         *self._fov_angles(), p_SHt, J_S, p_HsO, J_O, p_SC, J_C, c, J)
        return c, (J if jacobian else None)

    def violations(self, X: np.ndarray, U: np.ndarray, p: OcpParameters) -> dict:
        """The largest violation (≥ 0) of each constraint group over nodes 1..N
        (the rotor rates (23f), [N/s], over nodes 0..N−1)."""
        receiving = self.receiving_arm(p.x0)
        c, _ = self.state_constraints(X[1:], receiving, jacobian=False)
        lb = self.state_lower_bounds(p)
        G = X[1:, self.layout.gamma]
        prm = self.params
        viol = np.maximum(lb - c, 0.0)
        rate_lo, rate_hi = rotor_rate_bounds(X[:-1, self.layout.gamma], prm)
        return {"fov": float(viol[:, C_FOV].max()), "c_ho": float(viol[:, C_HO].max()),
                "marker_fov": float(viol[:, C_MFOV].max()),
                "guard": float(viol[:, C_HR].max()), "d_ho": float(viol[:, C_DHO].max()),
                "tilt": float(viol[:, C_ENV.start].max()),
                "body_rate": float(viol[:, C_ENV.start + 1:C_ENV.stop].max()),
                "gamma": float(max(np.max(prm.gamma_min - G), np.max(G - prm.gamma_max),
                                   0.0)),
                "gamma_dot": float(max(np.max(rate_lo - U), np.max(U - rate_hi), 0.0))}

    def hover_guess(self, x0: np.ndarray, u_h: np.ndarray) -> tuple[np.ndarray,
                                                                   np.ndarray]:
        """An initial guess: γ held (γ̇ = 0), simulated."""
        U = np.zeros((self.N, self.nu))
        X = self.simulate(x0, U, u_h)
        return X, U

    def level_gamma(self, x_r: np.ndarray) -> np.ndarray:
        """`robot.model.leveling_gamma` with this OCP's model and gains."""
        cfg = self.config
        return leveling_gamma(x_r, self.params, natural_frequency=cfg.level_natural_frequency,
                              damping=cfg.level_damping,
                              climb_damping=cfg.level_climb_damping)

    def leveling_guess(self, x0: np.ndarray, u_h: np.ndarray) -> tuple[np.ndarray,
                                                                      np.ndarray]:
        """An initial guess: the safe hover's closed loop, simulated (γ̇ =
        hover_gain (γ_level − γ) within its bounds, `robot.model.leveling_gamma`).
        From a level hover it is `hover_guess`; from a tilted, turning robot it
        stays near a hover, where holding γ diverges within the horizon and
        the first QPs, linearized there, would be relaxed far off."""
        lay, prm = self.layout, self.params
        X = np.empty((self.N + 1, self.nx))
        U = np.empty((self.N, self.nu))
        X[0] = x0
        # The gain over a step h held constant: γ closes 1 − exp(−k h) of its
        # error, as the continuous loop would (k h = 2 would overshoot).
        gain = -np.expm1(-self.config.hover_gain * self.h) / self.h
        for k in range(self.N):
            x_r = X[k, lay.x_r]
            U[k] = np.clip(gain * (self.level_gamma(x_r) - x_r[lay.gamma]),
                           *rotor_rate_bounds(x_r[lay.gamma], prm))
            X[k + 1] = ot.rk4_step(X[k], U[k], u_h, self.h, prm, True, False)
        return X, U


#: The Jacobian argument of `_weighted_residuals_into` when there is none.
_NO_JACOBIAN = np.zeros((0, NY, 0))


@kernel
def _weighted_residuals_into(y, J, reference, sw, r_y, J_y):
    """`OcpEvaluator.residuals`' r_y = √W (y − y^r) (K, NY) from y (K, NY) and
    y_m^r (K, 13), y^r as `OcpEvaluator.output_references` makes it (the
    quaternion's sign that of y's hemisphere, 0 past y_m), and J_y = √W J
    (K, NY, nx) when J has rows (the same products as numpy's)."""
    K, ny = y.shape
    for k in range(K):
        sign = ot.quaternion_reference_sign(reference[k, 3:7], y[k, 3:7])
        for i in range(ny):
            ref = 0.0
            if i < 13:
                ref = reference[k, i]
                if 3 <= i < 7:
                    ref = sign * ref
            r_y[k, i] = sw[i] * (y[k, i] - ref)
            if J.shape[0] > 0:
                for j in range(J.shape[2]):
                    J_y[k, i, j] = sw[i] * J[k, i, j]


@kernel
def _output_rows(X, U_h, h, p_S, J_S, d_g, epsilon_m, min_gap, y, J):
    """`OcpEvaluator.outputs` at the nodes X (K, nx), u_h rows U_h (K, 4), but
    y_e: y_m (22a) by eqs. (7)–(9), y_s (11) with d_g (K,) per node, y_v (22c)
    from the trunk in the camera (p_S (K, 3), J_S (K, 3, nx)), into y (K, NY)
    and J (K, NY, nx);
    y_e's rows are left 0. h: where x_h starts in x. The same kernels as
    `frames.trunk_relative_pose`, `frames.trunk_relative_velocity`,
    `ocp_terms.safety_output` and `ocp_terms.visibility_output`."""
    K, nx = X.shape
    p, q, v, w = np.empty((K, 3)), np.empty((K, 4)), np.empty((K, 3)), np.empty((K, 3))
    Jp, Jq = np.zeros((K, 3, nx)), np.zeros((K, 4, nx))
    Jv, Jw = np.zeros((K, 3, nx)), np.zeros((K, 3, nx))
    frames._trunk_relative_pose_rows(X, h, p, Jp, q, Jq)
    frames._trunk_relative_velocity_rows(X, U_h, h, v, Jv, w, Jw)
    dc = np.empty(3)
    for k in range(K):
        for i in range(3):
            y[k, i], y[k, 7 + i], y[k, 10 + i] = p[k, i], v[k, i], w[k, i]
            J[k, i, :], J[k, 7 + i, :], J[k, 10 + i, :] = Jp[k, i], Jv[k, i], Jw[k, i]
        for i in range(4):
            y[k, 3 + i] = q[k, i]
            J[k, 3 + i, :] = Jq[k, i]
        y[k, Y_S] = ot.safety_output_into(X[k], h, d_g[k], epsilon_m, min_gap, J[k, Y_S])
        y[k, Y_E_START:Y_V] = 0.0
        J[k, Y_E_START:Y_V, :] = 0.0
        y[k, Y_V] = ot.visibility_output_into(p_S[k], J_S[k], dc, J[k, Y_V])[0]


@kernel
def _constraint_rows(X, h, alpha_h, alpha_v, p_S, J_S, p_O, J_O, p_C, J_C, c, J):
    """`OcpEvaluator.state_constraints` at the nodes X (K, nx) from the trunk
    and the chest markers' centre in the camera (p_S, J_S; p_C, J_C) and the
    object in the shoulder (p_O, J_O), into c (K, NC) and J (K, NC, nx), by
    the kernels of `ocp_terms.fov_constraints`, `human.ergonomics.c_ho`,
    `ocp_terms.planar_distance_squared`, `human.ergonomics.handover_distance`
    and `ocp_terms.flight_envelope`."""
    K, nx = X.shape
    G = np.empty((4, 3))
    ot.fov_matrix_into(alpha_h, alpha_v, G)
    grad = np.empty(3)
    for k in range(K):
        for i in range(4):
            c[k, i] = G[i, 0] * p_S[k, 0] + G[i, 1] * p_S[k, 1] + G[i, 2] * p_S[k, 2]
            c[k, C_MFOV_START + i] = (G[i, 0] * p_C[k, 0] + G[i, 1] * p_C[k, 1]
                                      + G[i, 2] * p_C[k, 2])
            for j in range(nx):
                J[k, i, j] = (G[i, 0] * J_S[k, 0, j] + G[i, 1] * J_S[k, 1, j]
                              + G[i, 2] * J_S[k, 2, j])
                J[k, C_MFOV_START + i, j] = (G[i, 0] * J_C[k, 0, j] + G[i, 1] * J_C[k, 1, j]
                                             + G[i, 2] * J_C[k, 2, j])
        c[k, C_HO] = human_ergonomics.c_ho_into(p_O[k], grad)
        for j in range(nx):
            J[k, C_HO, j] = grad[0] * J_O[k, 0, j] + grad[1] * J_O[k, 1, j] \
                + grad[2] * J_O[k, 2, j]
        c[k, C_HR] = ot.planar_distance_squared_into(X[k], h, J[k, C_HR])
        d = human_ergonomics.handover_distance_into(p_O[k], grad)
        c[k, C_DHO] = d * d
        for j in range(nx):
            J[k, C_DHO, j] = 2.0 * d * (grad[0] * J_O[k, 0, j] + grad[1] * J_O[k, 1, j]
                                        + grad[2] * J_O[k, 2, j])
        ot.flight_envelope_into(X[k], c[k, C_ENV_START:], J[k, C_ENV_START:])


@dataclasses.dataclass
class SolveResult:
    """One solve of the OCP.

    Attributes:
        success: the solver converged (RTI: the QP was solved, possibly with
            relaxed state constraints, see `relaxed`).
        status: a short solver status string.
        iterations: solver iterations (QP iterations for RTI).
        X: (N+1, nx) predicted states; U: (N, n) inputs.
        cost: (23a) at (X, U); cost_terms: per task.
        solve_time: wall time of the whole step [s].
        relaxed: RTI only: the QP was infeasible and was re-solved with the
            state constraints relaxed to what the linearization point allows.
        relaxation: the index in `rti.RELAXATION_TIERS` of the rows relaxed
            (0: none).
        min_margin: the smallest c − lb of the state constraints over nodes
            1..N (RTI: of the linearized rows at the solution); < 0: violated.
        osqp_holdoff: RTI only: the solver state for the next step (how many
            steps Clarabel goes first after OSQP failed); the caller keeps it
            (`Nmpc` in its discrete state) and passes it back.
        rows_kept: RTI only: the constraint rows of the QP after screening.
    """

    success: bool
    status: str
    iterations: int
    X: np.ndarray
    U: np.ndarray
    cost: float
    cost_terms: dict
    solve_time: float
    relaxed: bool = False
    min_margin: float = np.nan
    relaxation: int = 0
    osqp_holdoff: int = 0
    rows_kept: int = 0


def shift_plan(X: np.ndarray, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plan shifted by one node: drop node 0, repeat the last input, and
    extend the states by linear extrapolation of the last interval.

    The new last node is only a linearization point (the RTI's defect term
    accounts for the model's value there), so an RK4 step (1.5 ms of the
    per-step budget) is not spent on it.
    """
    U2 = np.concatenate([U[1:], U[-1:]], axis=0)
    x_last = 2.0 * X[-1] - X[-2]
    return np.concatenate([X[1:], x_last[None]], axis=0), U2


def shift_plan_by(X: np.ndarray, U: np.ndarray, fraction: float
                  ) -> tuple[np.ndarray, np.ndarray]:
    """The plan advanced by `fraction` of a shooting interval (the control
    period over h), for warm starts when the control rate is faster than the
    node spacing: linear interpolation between nodes (fraction = 1 is exactly
    the one-node `shift_plan`). Quaternions interpolated linearly: this is
    only a linearization point, and the RK4 map renormalizes."""
    s = float(np.clip(fraction, 0.0, 1.0))
    if s == 0.0:
        return np.array(X), np.array(U)
    X1, U1 = shift_plan(X, U)
    return (1.0 - s) * X + s * X1, (1.0 - s) * U + s * U1

