"""The NMPC of Sec. III: the OCP (21)–(23) on Drake's MathematicalProgram.

Three layers:

- `OcpEvaluator`: the OCP's functions over a whole horizon at once (numpy,
  analytic Jacobians from `ocp_terms` and `human_arm`): the least-squares
  residuals of (23a), the state constraints (23g)–(23i) plus the barrier
  domains, and the RK4 shooting map (23c).
- Solvers, all through `MathematicalProgram`:
  `RtiSolver`, the default in the closed loop: one Gauss–Newton SQP step per
  control sample (real-time iteration), as a *condensed* QP over the N·n
  inputs only, built once and updated each step, solved by Drake's OSQP
  (default) or Clarabel; and two full nonlinear solves by `IpoptSolver` (cold
  starts and reference solutions): `IpoptSingleShootingSolver` (default,
  preconditioned, converges in tens of iterations) and `IpoptOcpSolver`
  (multiple shooting, the dynamics one vector constraint; L-BFGS stalls on it,
  see the single-shooting docstring).
- `Nmpc`, the LeafSystem that runs one of them periodically.

The OCP (what both solvers solve)
---------------------------------
State x = [x_r, x_h] (10), nx = 17 + n; input u = u_r = γ̇ (2); parameters
per solve: u_h (5) from the human filter, the motion reference y_m^r at
every node ((N+1) x 13, F_Ht, layout of `motion_plan.YM_*`), the phase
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
the relative angular velocity expressed in B (`ocp_terms.trunk_relative_velocity`).
The model carries the object's weight at its mount until the `Nmpc`
system's optional `object_grasped` input says the person holds it.
"""

import dataclasses
import logging
import time

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import (ClarabelSolver, IpoptSolver, MathematicalProgram,
                             OsqpSolver, SolverOptions)
from pydrake.systems.framework import EventStatus, LeafSystem

from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.human import body as human_model
from handover.control import ocp_terms as ot
from handover.config import require
from handover.faults import STREAM_SOLVER_FAILURE, BurstSchedule, FaultBursts
from handover.robot.model import GtmrParams, hover_gamma, leveling_gamma
from handover.perception.human_filter import HumanFilterStatus
from handover.task.motion_plan import YM_Q, YM_SIZE
from handover.phases import Phase

logger = logging.getLogger(__name__)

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
TASKS = ("motion", "safety", "ergonomics", "visibility", "u_r")


@dataclasses.dataclass
class TaskWeights:
    """Diagonal weights W_j of (23a) for one phase (dimensionless multipliers
    of the squared outputs; 0 switches a term off).

    Attributes:
        motion: 13 weights of y_m (22a): Ht_p_B [1/m²] (3), Ht_q_B (4),
            Ht_v_B [s²/m²] (3), Ht_ω_B [s²/rad²] (3).
        safety: weight of y_s (11).
        ergonomics: 5 weights of y_e (22d): τ_h [1/(N m)²] (2), y_z [1/m²], y_ho,
            y_w [1/m²] (the distance out of the arm's reach, not in the paper:
            `human_ergonomics.y_w`).
        visibility: weight of y_v = 1 − cβ (22c).
        u_r: weight of each γ̇ [s²/N²] (the input regularization of (23a)).
        fov_constraints: whether the FoV constraints (23h)-(23i) hold in this
            phase. Off only in SEARCH (not in the paper, whose person is never
            lost): there the person's pose is a stale prediction, and keeping
            it in view would confine the search sweep to the camera's own
            half-angle around the place the person was last seen.
        marker_in_view: whether the chest markers' ball (`human_model.
            chest_marker_view`) must be inside the FoV as well (4 more rows
            of the form (23h)-(23i), not in the paper), where the FoV
            constraints hold. On in REACH, WAIT and TRANSFER, where the robot
            is in front of the person and close: the trunk point (the middle
            of the shoulders) alone let the chest, 0.17 m below it, leave the
            image while the robot climbed into REACH; the camera then lost
            the person for 43 % of REACH (the median of 100 episodes).
    """

    motion: list[float] = dataclasses.field(default_factory=lambda: [0.0] * 13)
    safety: float = 0.0
    ergonomics: list[float] = dataclasses.field(default_factory=lambda: [0.0] * 5)
    visibility: float = 0.0
    u_r: float = 1e-3
    fov_constraints: bool = True
    marker_in_view: bool = False

    def validate(self):
        require(len(self.motion) == 13 and all(np.isfinite(self.motion))
                and min(self.motion) >= 0, "motion", self.motion, "13 weights ≥ 0")
        require(len(self.ergonomics) == 5 and all(np.isfinite(self.ergonomics))
                and min(self.ergonomics) >= 0, "ergonomics", self.ergonomics,
                "5 weights ≥ 0 (τ_h (2), y_z, y_ho, y_w)")
        for name in ("safety", "visibility"):
            v = getattr(self, name)
            require(np.isfinite(v) and v >= 0, name, v, "a weight ≥ 0")
        require(np.isfinite(self.u_r) and self.u_r > 0, "u_r", self.u_r,
                "a weight > 0 (it makes the QP strictly convex)")
        require(isinstance(self.fov_constraints, bool), "fov_constraints",
                self.fov_constraints, "true or false")
        require(isinstance(self.marker_in_view, bool), "marker_in_view",
                self.marker_in_view, "true or false")

    def output_weights(self) -> np.ndarray:
        """The 20 diagonal weights of y (21) in the layout Y_M, Y_S, Y_E, Y_V."""
        return np.concatenate([self.motion, [self.safety], self.ergonomics,
                               [self.visibility]]).astype(float)


def _approach_weights() -> TaskWeights:
    return TaskWeights(motion=[30.0, 30.0, 30.0, 2.0, 2.0, 2.0, 2.0,
                               3.0, 3.0, 3.0, 0.3, 0.3, 0.3],
                       safety=1.0, visibility=3.0, u_r=2e-4)


def _reach_weights() -> TaskWeights:
    # The motion task is off (III-C, IV-D) for position; small weights on the
    # relative velocities only damp the robot while the ergonomic terms choose
    # where it goes (set them to 0 for the paper's exact cost). The attitude
    # keeps its APPROACH weight (level, camera to the person): the paper flies
    # a quadrotor, whose attitude its motion fixes; the fully actuated
    # hexarotor otherwise holds the tool tilted, a rotor at 9.6 N of its 10
    # (8.1 N with the weight). y_z (16) and y_w (out of reach, not in the
    # paper) are weighed so that 0.1 m off the arm's plane or out of its
    # reach costs about what 6 N m of torque saves: without y_w and with y_z
    # at 20, the hexarotor pitched 17° to carry the tool out of reach and
    # down toward the arm's rest (the torques are evaluated at the
    # projection, which that lowers), saturated its rotors and lost the
    # person from view.
    return TaskWeights(motion=[0.0] * 3 + [2.0] * 4 + [1.0, 1.0, 1.0, 0.1, 0.1, 0.1],
                       safety=1.0, ergonomics=[0.05, 0.05, 200.0, 1.0, 200.0],
                       visibility=3.0, u_r=2e-4, marker_in_view=True)


def _hold_weights() -> TaskWeights:
    # WAIT and TRANSFER: the robot holds the object where REACH brought it
    # (the planner holds that relative pose), so it never pushes the object
    # into the hand (III-C); the person's hand comes to it.
    return dataclasses.replace(_approach_weights(), marker_in_view=True)


def _search_weights() -> TaskWeights:
    # SEARCH: the person is lost, or not yet seen, so their estimate is only
    # a prediction: no position or attitude task relative to it; brake to a
    # hover (relative velocities) and follow the planner's yaw sweep (ω_z),
    # free of the FoV constraints on that prediction.
    return TaskWeights(motion=[0.0] * 7 + [3.0, 3.0, 3.0, 0.3, 0.3, 1.0],
                       safety=1.0, visibility=0.0, u_r=2e-4, fov_constraints=False)


def default_phase_weights() -> dict[str, TaskWeights]:
    """One weight set per `Phase` name (III-C): APPROACH motion, safety,
    visibility; REACH ergonomics, safety, visibility, motion pose off; WAIT
    and TRANSFER hold the pose REACH reached; RETREAT as APPROACH (the
    planner's reference moves the robot back); SEARCH velocities and yaw rate
    only (the person's pose is not known)."""
    return {"APPROACH": _approach_weights(), "REACH": _reach_weights(),
            "WAIT": _hold_weights(), "TRANSFER": _hold_weights(),
            "RETREAT": _approach_weights(), "SEARCH": _search_weights()}


@dataclasses.dataclass
class NmpcConfig:
    """The NMPC of Sec. III (YAML-loadable; `validate()` via load_config).

    Attributes:
        horizon_steps: N, shooting intervals.
        horizon_time: T, the horizon [s]; the RK4 step is T/N.
        control_period: the update period of the `Nmpc` system [s] (100 Hz).
        solver: "rti" (one Gauss–Newton SQP step per sample, the default) or
            "ipopt" (a full nonlinear solve per sample).
        qp_solver: "clarabel" or "osqp", the QP solver of the RTI.
        qp_tolerance: QP solver tolerance (OSQP eps_abs/eps_rel; Clarabel
            tol_gap_abs/rel and tol_feas).
        guard_distance: d_g of (11) [m].
        epsilon_m: ε_m of (11) [m].
        safety_min_gap: below this gap d_hr − d_g, y_s is continued by its
            tangent (ocp_terms.safety_output) [m].
        guard_margin: m_g, the hard constraint keeps d_hr ≥ d_g + m_g [m].
        unseen_accel, unseen_speed, unseen_max_inflation: while the person
            goes unmeasured, the guard grows by `guard_inflation` (not in the
            paper): how fast they may speed up [m/s²] and walk [m/s] away from
            the filter's prediction, and the largest growth [m]. The estimate
            of a person the camera has lost goes on at the velocity last seen;
            they may have started walking at the robot since.
        handover_margin: m_ref, the hard constraint d_ho ≥ d_ref + m_ref when
            y_ho is weighed [m].
        tilt_max_deg, body_rate_max: the flight envelope (not in the paper):
            the body's z axis within tilt_max_deg [deg] of the vertical and
            every body rate within ±body_rate_max [rad/s] at nodes 1..N.
        fov_margin: the OCP's FoV half-angles are α/2 − fov_margin [rad]: a
            tightening (an addition to (23h)-(23i)) that absorbs the RTI's
            linearization error and the motion between nodes, so the true
            trunk stays inside the camera's real FoV.
        phase_weights: `TaskWeights` per `Phase` name; every phase must be present.
        body: the person's anthropometry (arm of (15)–(17)).
        ergonomics: the parameters of (15)–(18).
        ipopt_formulation: "single_shooting" (`IpoptSingleShootingSolver`,
            preconditioned; converges) or "multiple_shooting" (`IpoptOcpSolver`).
        ipopt_tol, ipopt_max_iter, ipopt_max_cpu_time [s]: IPOPT's options.
        max_failures: consecutive failed solves after which the system commands
            a safe hover: γ̇ = hover_gain (γ_level − γ), clipped to the γ̇
            bounds, with γ_level of `gtmr_model.leveling_gamma` (levels the
            robot, stops its rotation and its fall; not in the paper).
        hover_gain: that gain [1/s]; 40 (25 ms) leaves the attitude loop's
            phase margin to the rotor lag.
        level_natural_frequency [rad/s], level_damping, level_climb_damping
            [1/s]: ω_n, ζ and k_v of `gtmr_model.leveling_gamma`.
        cold_start: how the `Nmpc` system makes its first plan (and a new one
            after a safe hover): "rti" (`cold_start_iterations` RTI steps from
            the hover guess) or "ipopt" (a full IPOPT solve; seconds of wall time).
        cold_start_iterations: RTI steps of an "rti" cold start.
        inject_failures: injected solver failures (not in the paper; the
            robustness family `solver_failures`): an update inside a burst
            discards its solve as failed, so the failure handling above runs.
            The default injects nothing.
    """

    horizon_steps: int = 20
    horizon_time: float = 1.0
    control_period: float = 0.01
    solver: str = "rti"
    qp_solver: str = "osqp"
    qp_tolerance: float = 1e-4
    # d_g < d_ref < r (below (18)) with Winter's arm for 1.75 m (r = 0.68 m).
    guard_distance: float = 0.45
    epsilon_m: float = 0.05
    safety_min_gap: float = 0.02
    guard_margin: float = 0.03
    unseen_accel: float = 2.0
    unseen_speed: float = 1.5
    unseen_max_inflation: float = 0.6
    handover_margin: float = 0.02
    fov_margin: float = 0.03
    tilt_max_deg: float = 35.0
    body_rate_max: float = 3.0
    phase_weights: dict[str, TaskWeights] = dataclasses.field(
        default_factory=default_phase_weights)
    body: human_arm.HumanBodyConfig = dataclasses.field(
        default_factory=human_arm.HumanBodyConfig)
    ergonomics: human_ergonomics.ErgonomicsConfig = dataclasses.field(
        default_factory=lambda: human_ergonomics.ErgonomicsConfig(d_ref=0.5))
    ipopt_formulation: str = "single_shooting"
    ipopt_tol: float = 1e-6
    ipopt_max_iter: int = 300
    ipopt_max_cpu_time: float = 30.0
    max_failures: int = 5
    hover_gain: float = 40.0
    level_natural_frequency: float = 6.0
    level_damping: float = 0.8
    level_climb_damping: float = 2.0
    cold_start: str = "rti"
    cold_start_iterations: int = 5
    inject_failures: FaultBursts = dataclasses.field(default_factory=FaultBursts)

    def validate(self):
        require(isinstance(self.horizon_steps, int) and 2 <= self.horizon_steps <= 200,
                "horizon_steps", self.horizon_steps, "an integer in [2, 200]")
        require(np.isfinite(self.horizon_time) and self.horizon_time > 0,
                "horizon_time", self.horizon_time, "> 0 s")
        require(np.isfinite(self.control_period) and 0 < self.control_period
                <= self.horizon_time / self.horizon_steps, "control_period",
                self.control_period, f"in (0, T/N = "
                f"{self.horizon_time / self.horizon_steps}] s")
        require(self.solver in ("rti", "ipopt"), "solver", self.solver,
                "'rti' or 'ipopt'")
        require(self.qp_solver in ("clarabel", "osqp"), "qp_solver", self.qp_solver,
                "'clarabel' or 'osqp'")
        require(0 < self.qp_tolerance < 1e-1, "qp_tolerance", self.qp_tolerance,
                "in (0, 0.1)")
        require(np.isfinite(self.fov_margin) and 0 <= self.fov_margin < 0.3,
                "fov_margin", self.fov_margin, "in [0, 0.3) rad")
        require(np.isfinite(self.tilt_max_deg) and 5.0 <= self.tilt_max_deg <= 90.0,
                "tilt_max_deg", self.tilt_max_deg, "in [5, 90] deg")
        require(np.isfinite(self.body_rate_max) and self.body_rate_max > 0,
                "body_rate_max", self.body_rate_max, "> 0 rad/s")
        for name in ("unseen_accel", "unseen_speed"):
            v = getattr(self, name)
            require(np.isfinite(v) and v > 0, name, v, "a finite value > 0")
        require(np.isfinite(self.unseen_max_inflation) and self.unseen_max_inflation >= 0,
                "unseen_max_inflation", self.unseen_max_inflation, "a distance >= 0 m")
        for name in ("guard_distance", "epsilon_m", "safety_min_gap", "guard_margin",
                     "handover_margin", "ipopt_tol", "ipopt_max_cpu_time",
                     "hover_gain", "level_natural_frequency", "level_damping",
                     "level_climb_damping"):
            v = getattr(self, name)
            require(np.isfinite(v) and v > 0, name, v, "> 0")
        require(self.ipopt_formulation in ("single_shooting", "multiple_shooting"),
                "ipopt_formulation", self.ipopt_formulation,
                "'single_shooting' or 'multiple_shooting'")
        require(isinstance(self.ipopt_max_iter, int) and self.ipopt_max_iter > 0,
                "ipopt_max_iter", self.ipopt_max_iter, "an integer > 0")
        require(self.cold_start in ("rti", "ipopt"), "cold_start", self.cold_start,
                "'rti' or 'ipopt'")
        require(isinstance(self.cold_start_iterations, int)
                and self.cold_start_iterations >= 1, "cold_start_iterations",
                self.cold_start_iterations, "an integer ≥ 1")
        require(isinstance(self.max_failures, int) and self.max_failures >= 1,
                "max_failures", self.max_failures, "an integer ≥ 1")
        missing = [p.name for p in Phase if p.name not in self.phase_weights]
        require(not missing, "phase_weights", sorted(self.phase_weights),
                f"a weight set for every phase (missing {missing})")
        for name, w in self.phase_weights.items():
            require(name in Phase.__members__, "phase_weights", name,
                    f"one of {list(Phase.__members__)}")
            w.validate()
        self.body.validate()
        self.ergonomics.validate()
        human_ergonomics.validate_handover_distances(self.guard_distance,
                                                     self.ergonomics.d_ref, self.body.arm())

    @property
    def step(self) -> float:
        """h = T/N, the shooting interval [s]."""
        return self.horizon_time / self.horizon_steps


def guard_inflation(time_unseen: float, config: NmpcConfig) -> float:
    """How much the hard guard constraint d_hr ≥ d_g + m_g grows [m] when the
    person has gone unmeasured for `time_unseen` [s] (not in the paper).

    A person the camera has lost goes on, to the filter, at the velocity it
    last saw; since then they may have sped up by at most a (unseen_accel)
    to at most v (unseen_speed) relative to it. So the robot keeps the guard
    from everywhere they may be: ½ a t² until t = v / a, then
    v² / (2a) + v (t − v/a), clipped to [0, max]. +inf (never seen) and NaN
    give the max.
    """
    if not np.isfinite(time_unseen):
        return float(config.unseen_max_inflation)
    a, v = config.unseen_accel, config.unseen_speed
    t = max(float(time_unseen), 0.0)
    growth = 0.5 * a * t * t if t <= v / a else 0.5 * v * v / a + v * (t - v / a)
    return float(min(growth, config.unseen_max_inflation))


@dataclasses.dataclass
class OcpParameters:
    """What changes between solves (the parameters p of (23c)).

    Attributes:
        x0: the measured controller state x(t) (nx,) (23b).
        u_h: the human input (4,) of (5) [m/s, rad/s].
        reference: y_m^r at nodes 0..N, (N+1, 13).
        phase: selects the weight set.
        guard_inflation: added to d_g + m_g in the hard guard constraint [m]
            (`guard_inflation`; 0: the OCP of the paper).
    """

    x0: np.ndarray
    u_h: np.ndarray
    reference: np.ndarray
    phase: Phase
    guard_inflation: float = 0.0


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
        config.validate()
        if side is not None:
            require(side in human_arm.SIDES, "side", side, f"one of {human_arm.SIDES}")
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
        self._carried_params = params  # with the object at its mount
        self._free_params = dataclasses.replace(params, object_mass=0.0)
        self.config = config
        self.alpha_h = float(alpha_h)
        self.alpha_v = float(alpha_v)
        self.layout = ot.StateLayout(params.n)
        self.N = config.horizon_steps
        self.h = config.step
        self.nx = self.layout.nx
        self.nu = params.n
        self.arm = config.body.arm()
        self.c_ho_min = human_ergonomics.c_ho_lower_bound(self.arm)
        self.gamma_hover = hover_gamma(params)
        self.normalize = True
        self._geometry_key = None
        self._geometry_value = None
        self._frames = {}  # side -> (p_HtHs, R_HtHs)

    def set_object_carried(self, carried: bool) -> None:
        """The model carries the object (its weight at p_BO, (3c)) or not
        (after the person took it); also sets γ_hover."""
        params = self._carried_params if carried else self._free_params
        if params is not self.params:
            self.params = params
            self.gamma_hover = hover_gamma(params)

    @property
    def object_carried(self) -> bool:
        return self.params is self._carried_params

    # ---- weights and sides ---------------------------------------------------

    def weights(self, phase: Phase) -> TaskWeights:
        return self.config.phase_weights[Phase(phase).name]

    def receiving_frame(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(p_HtHs, R_HtHs) of the receiving arm, chosen from the robot's
        position at x0 when the configuration says "auto" (fixed per solve)."""
        side = self.side
        if side is None:
            body = self.config.body
            p_HtB = (ot.trunk_relative_pose(x0)[0] if body.receiving_arm == "auto"
                     else None)
            side = human_arm.receiving_side(body, p_HtB)
        frame = self._frames.get(side)
        if frame is None:
            frame = self._frames[side] = (human_arm.p_HtHs(side, self.config.body),
                                          human_arm.rotation_HtHs(side))
        return frame

    # ---- model ---------------------------------------------------------------

    def shoot(self, X: np.ndarray, U: np.ndarray, u_h: np.ndarray, jacobian=True):
        """F(x_k, u_k) for k = 0..N−1 at once (the RK4 map (23c)).

        Returns:
            F (N, nx), and with `jacobian` A (N, nx, nx), B (N, nx, n).
        """
        return ot.rk4_step(X[:-1], U, u_h, self.h, self.params, self.normalize, jacobian)

    def condense(self, x0: np.ndarray, X_bar: np.ndarray, U_bar: np.ndarray,
                 u_h: np.ndarray):
        """The linearized shooting map around (X̄, Ū), states eliminated.

        All N RK4 steps and Jacobians in one batched call; with
        d_k = F(x̄_k, ū_k) − x̄_k+1 and Δx_0 = 0 (X̄_0 := x0),
        Δx_k = g_k + G_k Δu, g_k+1 = A_k g_k + d_k, G_k+1 = A_k G_k + [.. B_k ..].

        Returns:
            X̄ (N+1, nx) with X̄_0 = x0, g (N+1, nx), G (N+1, nx, N·n).
        """
        N, n, nx = self.N, self.nu, self.nx
        X_bar = np.array(X_bar, dtype=float)
        X_bar[0] = x0
        F, A, B = self.shoot(X_bar, U_bar, u_h)
        d = F - X_bar[1:]
        g = np.zeros((N + 1, nx))
        G = np.zeros((N + 1, nx, N * n))
        for k in range(N):
            g[k + 1] = A[k] @ g[k] + d[k]
            if k:
                G[k + 1, :, :k * n] = A[k] @ G[k, :, :k * n]
            G[k + 1, :, k * n:(k + 1) * n] = B[k]
        return X_bar, g, G

    def simulate(self, x0: np.ndarray, U: np.ndarray, u_h: np.ndarray) -> np.ndarray:
        """The states (N+1, nx) from x0 under U (single shooting)."""
        X = np.empty((U.shape[0] + 1, self.nx))
        X[0] = x0
        for k in range(U.shape[0]):
            X[k + 1] = ot.rk4_step(X[k], U[k], u_h, self.h, self.params, True, False)
        return X

    # ---- cost ----------------------------------------------------------------

    def _geometry(self, X: np.ndarray, frame):
        """(S_p_Ht, ∂/∂x), (Hs_p_O, ∂/∂x) and (S_p_C, ∂/∂x) (the chest markers'
        centre) at the nodes X, shared by the outputs and the constraints
        (memoized on the last X and frame)."""
        key = (X.shape, X.tobytes(), frame[0].tobytes())
        if self._geometry_key != key:
            self._geometry_value = (
                ot.trunk_in_camera(X, self.params.p_BS, self.params.R_BS),
                ot.object_in_shoulder(X, self.params.p_BO, *frame),
                ot.trunk_in_camera(X, self.params.p_BS, self.params.R_BS,
                                   self.marker_view.p_HtC))
            self._geometry_key = key
        return self._geometry_value

    def outputs(self, X: np.ndarray, u_h: np.ndarray, frame, jacobian=True,
                ergonomics=True, guard_inflation: float = 0.0):
        """y (21) at every node: (K, 20) and ∂y/∂x (K, 20, nx).

        With `ergonomics` False, y_e (whose weights are then all zero) is left
        at 0 and not evaluated: the inverse kinematics is the costliest term.
        `guard_inflation` (`OcpParameters`) grows d_g of the barrier (11) as
        it grows the hard guard constraint, so a robot inside the grown guard
        is pushed out, not only kept from coming closer.
        """
        cfg = self.config
        K = X.shape[0]
        y = np.empty((K, NY))
        J = np.empty((K, NY, self.nx)) if jacobian else None
        camera, (p_HsO, J_O), _ = self._geometry(X, frame)
        y_m, J_m = ot.motion_output(X, u_h)
        y[:, Y_M] = y_m
        y_s, J_s = ot.safety_output(X, cfg.guard_distance + guard_inflation,
                                    cfg.epsilon_m, cfg.safety_min_gap)
        y[:, Y_S] = y_s
        if ergonomics:
            y_e, dy_e = human_ergonomics.ergonomic_outputs(p_HsO, self.params.object_mass,
                                                           self.arm, cfg.ergonomics)
            y[:, Y_E] = y_e
        else:
            y[:, Y_E] = 0.0
        y_v, J_v, _ = ot.visibility_output(X, self.params.p_BS, self.params.R_BS, camera)
        y[:, Y_V] = y_v
        if jacobian:
            J[:, Y_M] = J_m
            J[:, Y_S] = J_s
            J[:, Y_E] = dy_e @ J_O if ergonomics else 0.0
            J[:, Y_V] = J_v
        return y, J

    def output_references(self, y: np.ndarray, reference: np.ndarray) -> np.ndarray:
        """y^r (K, 20): the motion reference (quaternion sign aligned with the
        prediction) and 0 for y_s, y_e, y_v (III-E)."""
        ref = np.zeros_like(y)
        ref[:, Y_M] = reference
        ref[:, YM_Q] = ot.align_quaternion_reference(reference[:, YM_Q], y[:, YM_Q])
        return ref

    def residuals(self, X, U, p: OcpParameters, frame, jacobian=True):
        """The least-squares residuals of (23a): cost = ‖r_y‖² + ‖r_u‖².

        Returns:
            r_y (N+1, 20) = √W (y − y^r), J_y (N+1, 20, nx), r_u (N, n) = √w_u u,
            √w_u (scalar).
        """
        w = self.weights(p.phase)
        sw = np.sqrt(w.output_weights())
        y, J = self.outputs(X, p.u_h, frame, jacobian,
                            ergonomics=bool(np.any(sw[Y_E] > 0)),
                            guard_inflation=p.guard_inflation)
        r_y = sw * (y - self.output_references(y, p.reference))
        J_y = sw[None, :, None] * J if jacobian else None
        su = np.sqrt(w.u_r)
        return r_y, J_y, su * U, su

    def cost(self, X, U, p: OcpParameters, frame=None) -> tuple[float, dict]:
        """(23a) and its value per task (dict TASKS -> float)."""
        frame = self.receiving_frame(p.x0) if frame is None else frame
        r_y, _, r_u, _ = self.residuals(X, U, p, frame, jacobian=False)
        per = {"motion": float(np.sum(r_y[:, Y_M] ** 2)),
               "safety": float(np.sum(r_y[:, Y_S] ** 2)),
               "ergonomics": float(np.sum(r_y[:, Y_E] ** 2)),
               "visibility": float(np.sum(r_y[:, Y_V] ** 2)),
               "u_r": float(np.sum(r_u ** 2))}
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
        lb[C_HR] = (cfg.guard_distance + cfg.guard_margin + guard_inflation) ** 2
        uses_ho = self.weights(phase).ergonomics[3] > 0.0
        lb[C_DHO] = (cfg.ergonomics.d_ref + cfg.handover_margin) ** 2 if uses_ho \
            else -np.inf
        lb[C_ENV] = [np.cos(np.radians(cfg.tilt_max_deg))] + [-cfg.body_rate_max] * 6
        return lb

    def _fov_angles(self) -> tuple[float, float]:
        """The OCP's FoV angles: the camera's, less 2 `fov_margin` [rad]."""
        m = 2 * self.config.fov_margin
        return self.alpha_h - m, self.alpha_v - m

    def state_constraints(self, X: np.ndarray, frame, jacobian=True):
        """c(x) (K, NC) ≥ lb at every node, and ∂c/∂x (K, NC, nx).

        Rows: FoV (23h)-(23i) in product form (4), c_ho (23g), d_hr² (domain
        of (11)), d_ho² (domain of (18)), the chest markers' centre in the FoV
        (4, the same pyramid), the flight envelope (7). All smooth everywhere.
        """
        K = X.shape[0]
        c = np.empty((K, NC))
        J = np.empty((K, NC, self.nx)) if jacobian else None
        (p_SHt, J_S), (p_HsO, J_O), (p_SC, J_C) = self._geometry(X, frame)
        g, G = ot.fov_constraints(p_SHt, *self._fov_angles())
        c[:, C_FOV] = g
        c[:, C_MFOV] = ot.fov_constraints(p_SC, *self._fov_angles())[0]
        v, dv = human_ergonomics.c_ho(p_HsO)
        c[:, C_HO] = v
        d2, J_d2 = ot.planar_distance_squared(X)
        c[:, C_HR] = d2
        d, dd = human_ergonomics.handover_distance(p_HsO)
        c[:, C_DHO] = d * d
        e, J_e = ot.flight_envelope(X)
        c[:, C_ENV] = e
        if jacobian:
            J[:, C_ENV] = J_e
            J[:, C_FOV] = G @ J_S
            J[:, C_MFOV] = G @ J_C
            J[:, C_HO] = np.einsum("ki,kij->kj", dv, J_O)
            J[:, C_HR] = J_d2
            J[:, C_DHO] = np.einsum("ki,kij->kj", 2.0 * d[:, None] * dd, J_O)
        return c, J

    def violations(self, X: np.ndarray, U: np.ndarray, p: OcpParameters) -> dict:
        """The largest violation (≥ 0) of each constraint group over nodes 1..N."""
        frame = self.receiving_frame(p.x0)
        c, _ = self.state_constraints(X[1:], frame, jacobian=False)
        lb = self.constraint_lower_bounds(p.phase, p.guard_inflation)
        G = X[1:, self.layout.gamma]
        prm = self.params
        viol = np.maximum(lb - c, 0.0)
        return {"fov": float(viol[:, C_FOV].max()), "c_ho": float(viol[:, C_HO].max()),
                "marker_fov": float(viol[:, C_MFOV].max()),
                "guard": float(viol[:, C_HR].max()), "d_ho": float(viol[:, C_DHO].max()),
                "tilt": float(viol[:, C_ENV.start].max()),
                "body_rate": float(viol[:, C_ENV.start + 1:C_ENV.stop].max()),
                "gamma": float(max(np.max(prm.gamma_min - G), np.max(G - prm.gamma_max),
                                   0.0)),
                "gamma_dot": float(max(np.max(prm.gamma_dot_min - U),
                                       np.max(U - prm.gamma_dot_max), 0.0))}

    def hover_guess(self, x0: np.ndarray, u_h: np.ndarray) -> tuple[np.ndarray,
                                                                   np.ndarray]:
        """An initial guess: γ held (γ̇ = 0), simulated."""
        U = np.zeros((self.N, self.nu))
        X = self.simulate(x0, U, u_h)
        return X, U

    def level_gamma(self, x_r: np.ndarray) -> np.ndarray:
        """`gtmr_model.leveling_gamma` with this OCP's model and gains."""
        cfg = self.config
        return leveling_gamma(x_r, self.params, natural_frequency=cfg.level_natural_frequency,
                              damping=cfg.level_damping,
                              climb_damping=cfg.level_climb_damping)

    def leveling_guess(self, x0: np.ndarray, u_h: np.ndarray) -> tuple[np.ndarray,
                                                                      np.ndarray]:
        """An initial guess: the safe hover's closed loop, simulated (γ̇ =
        hover_gain (γ_level − γ) within its bounds, `gtmr_model.leveling_gamma`).
        From a level hover it is `hover_guess`; from a tilted, turning robot it
        stays near a hover, where holding γ diverges within the horizon and
        the first QPs, linearized there, are relaxed far off (a campaign
        episode then flew into the floor and to 0.30 m of the person)."""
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
                           prm.gamma_dot_min, prm.gamma_dot_max)
            X[k + 1] = ot.rk4_step(X[k], U[k], u_h, self.h, prm, True, False)
        return X, U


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
        relaxation: the index in `RELAXATION_TIERS` of the rows relaxed
            (0: none).
        min_margin: the smallest c − lb of the state constraints over nodes
            1..N (RTI: of the linearized rows at the solution); < 0: violated.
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


def shift_plan(X: np.ndarray, U: np.ndarray, evaluator: OcpEvaluator,
               u_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plan shifted by one node: drop node 0, repeat the last input, and
    extend the states by linear extrapolation of the last interval.

    The new last node is only a linearization point (the RTI's defect term
    accounts for the model's value there), so an RK4 step (1.5 ms of the
    per-step budget) is not spent on it.
    """
    U2 = np.concatenate([U[1:], U[-1:]], axis=0)
    x_last = 2.0 * X[-1] - X[-2]
    return np.concatenate([X[1:], x_last[None]], axis=0), U2


class RtiSolver:
    """Real-time iteration: one Gauss–Newton SQP step per call, as a condensed QP.

    (Class attribute OSQP_HOLDOFF_STEPS: after OSQP fails a step, that many
    steps go to Clarabel first.)

    Linearization (multiple-shooting RTI, as in the paper's MATMPC/acados
    scheme): around a guess (X̄, Ū) (the previous plan shifted by one node,
    with X̄_0 replaced by the measurement), all N RK4 steps and their
    Jacobians are evaluated in ONE batched call, giving
        Δx_k+1 = A_k Δx_k + B_k Δu_k + d_k,   d_k = F(x̄_k, ū_k) − x̄_k+1,
    Δx_0 = 0. Condensing eliminates the states: Δx_k = g_k + G_k Δu with
    G_k (nx, N·n) built by a short recursion, so the QP is over the N·n
    inputs only (80 for N = 20 and a quadrotor): one dense quadratic cost
    (Gauss–Newton Hessian 2(MᵀM + w_u I), M = ∂r/∂u through G; the cost is
    least squares, so no second derivatives), one dense linear constraint
    (γ bounds and the 7 state constraints per node, linearized), and the
    γ̇ box: three bindings to update, whatever N. (A sparse multiple-shooting
    QP with per-node bindings was not built for comparison.) Rows that
    cannot be active are dropped before each solve (`_necessary_rows`):
    OSQP's setup grows with every dense row.

    Per-step cost on this 2-core machine (bench_nmpc, APPROACH, CPU time):
    ~7 ms median, of which the batched RK4 + Jacobians ~2.6 ms (4 calls of
    gtmr_dynamics and 1 of its Jacobian at ~0.3 / 0.7 ms each), outputs and
    constraints ~1.5 ms, the QP (OSQP) ~1.5 ms after screening. With the
    ergonomic terms on (REACH), OSQP's ADMM stalls at max_iter on most steps
    and Clarabel solves them (~18 ms a step).

    The program is built once; each step updates the cost with
    `UpdateCoefficients`, the linear constraint with `UpdateCoefficients`
    (A, lb, ub), and gives the shifted previous inputs as the initial guess
    (OSQP warm-starts from it; Clarabel, an interior-point method, ignores it).

    When OSQP fails (its ADMM stalls at max_iter on some ill-conditioned
    steps, or the QP is infeasible) the same QP goes to Clarabel. Infeasible
    QP (a linearized state constraint cannot be met, e.g. the measurement is
    already outside the FoV): the QP is solved again by Clarabel with rows
    relaxed to their values at Δu = 0, tier by tier (`RELAXATION_TIERS`):
    the FoV rows, then also the flight envelope, then the arm's domain, then
    every row, which is feasible by construction; the result says `relaxed`
    and which tier.

    The returned X is the QP's (linear) prediction X̄ + g + G Δu, on which
    the linearized constraints hold; the next step relinearizes around it.

    Args:
        evaluator: the OCP's functions.
    """

    OSQP_HOLDOFF_STEPS = 50

    def __init__(self, evaluator: OcpEvaluator):
        self.ev = evaluator
        cfg = evaluator.config
        N, n = evaluator.N, evaluator.nu
        self.nz = N * n
        self.n_rows = N * (NC + n)
        # The rows `solve` relaxes when the QP is infeasible, tier by tier
        # (`RELAXATION_TIERS`; each a mask over the n_rows rows).
        per_node = np.zeros((len(RELAXATION_TIERS) - 1, NC + n), dtype=bool)
        per_node[:, C_FOV] = per_node[:, C_MFOV] = True
        per_node[1:, C_ENV] = True
        per_node[2:, C_HO] = per_node[2:, C_DHO] = True
        per_node[-1] = True  # "all"
        self._relaxation_groups = [np.tile(row, N) for row in per_node]
        self.prog = MathematicalProgram()
        self.u_vars = self.prog.NewContinuousVariables(self.nz, "u")
        self.cost = self.prog.AddQuadraticCost(np.eye(self.nz), np.zeros(self.nz),
                                               self.u_vars, is_convex=True)
        self.constraint = self.prog.AddLinearConstraint(
            np.zeros((self.n_rows, self.nz)), np.full(self.n_rows, -np.inf),
            np.full(self.n_rows, np.inf), self.u_vars)
        prm = evaluator.params
        self.u_lb = np.tile(prm.gamma_dot_min, N)
        self.u_ub = np.tile(prm.gamma_dot_max, N)
        self.box = self.prog.AddBoundingBoxConstraint(self.u_lb, self.u_ub, self.u_vars)
        self.options = SolverOptions()
        tol = cfg.qp_tolerance
        if cfg.qp_solver == "osqp":
            self.solver = OsqpSolver()
            sid = self.solver.solver_id()
            for k, v in (("eps_abs", tol), ("eps_rel", tol), ("max_iter", 1000), ("polishing", 0),
                         ("verbose", 0), ("adaptive_rho_interval", 25)):
                self.options.SetOption(sid, k, v)
        self.rows_kept = self.n_rows  # after `_necessary_rows`, last step
        self._osqp_holdoff = 0  # steps left before OSQP is tried first again
        self.fallback_solver = ClarabelSolver()
        self.fallback_options = SolverOptions()
        sid = self.fallback_solver.solver_id()
        for k, v in (("tol_gap_abs", tol), ("tol_gap_rel", tol), ("tol_feas", tol),
                     ("max_iter", 100), ("verbose", False)):
            self.fallback_options.SetOption(sid, k, v)
        if cfg.qp_solver == "clarabel":
            self.solver, self.options = self.fallback_solver, self.fallback_options

    def linearize(self, p: OcpParameters, X_bar: np.ndarray, U_bar: np.ndarray):
        """The condensed dynamics at (X̄, Ū); see `OcpEvaluator.condense`."""
        return self.ev.condense(p.x0, X_bar, U_bar, p.u_h)

    def solve(self, p: OcpParameters, X_guess: np.ndarray, U_guess: np.ndarray
              ) -> SolveResult:
        """One RTI step from the guess (X̄, Ū); returns the new plan."""
        t0 = time.perf_counter()
        ev = self.ev
        N, n = ev.N, ev.nu
        frame = ev.receiving_frame(p.x0)
        U_bar = np.clip(U_guess, ev.params.gamma_dot_min, ev.params.gamma_dot_max)
        # A linearization point far off the dynamics (a diverged guess) can
        # overflow; that is checked below, before anything reaches Drake.
        with np.errstate(over="ignore", invalid="ignore"):
            X_bar, g, G = self.linearize(p, X_guess, U_bar)
            u_bar = U_bar.reshape(-1)

            # Cost: r(ΔU) = r0 + M ΔU over all nodes, in U = Ū + ΔU.
            r_y, J_y, _, su = ev.residuals(X_bar, U_bar, p, frame)
            M = (J_y @ G).reshape(-1, self.nz)
            r0 = (r_y + np.einsum("kij,kj->ki", J_y, g)).reshape(-1)
            c0 = r0 - M @ u_bar
            Q = 2.0 * (M.T @ M + su * su * np.eye(self.nz))
            b = 2.0 * (M.T @ c0)

            # Constraints at nodes 1..N: [c (NC), γ (n)] linearized.
            c, J_c = ev.state_constraints(X_bar, frame)  # shares the outputs' geometry
            c, J_c = c[1:], J_c[1:]
            gam = ev.layout.gamma
            lb_c = ev.constraint_lower_bounds(p.phase, p.guard_inflation)
            Gk = G[1:]
            A_c = (J_c @ Gk)
            v_c = c + np.einsum("kij,kj->ki", J_c, g[1:])  # value at ΔU = 0
            A_g = Gk[:, gam, :]
            v_g = X_bar[1:, gam] + g[1:, gam]
            A_all = np.concatenate([A_c, A_g], axis=1).reshape(self.n_rows, self.nz)
            v0 = np.concatenate([v_c, v_g], axis=1).reshape(-1)
        # Drake's UpdateCoefficients demands finite matrices, and a failed
        # DRAKE_DEMAND is a SystemExit in Python: it would end the run.
        if not all(np.all(np.isfinite(a)) for a in (Q, b, c0, A_all, v0)):
            return SolveResult(False, "non_finite_linearization", 0, X_bar, U_bar, np.nan,
                               {}, time.perf_counter() - t0)
        self.cost.evaluator().UpdateCoefficients(Q, b, float(c0 @ c0), is_convex=True)
        lb = np.concatenate([np.broadcast_to(lb_c, (N, NC)),
                             np.broadcast_to(ev.params.gamma_min, (N, n))],
                            axis=1).reshape(-1)
        ub = np.concatenate([np.full((N, NC), np.inf),
                             np.broadcast_to(ev.params.gamma_max, (N, n))],
                            axis=1).reshape(-1)
        offset = v0 - A_all @ u_bar  # row value = offset + A_all U
        keep = self._necessary_rows(Q, b, u_bar, A_all, v0, lb, ub)
        self.rows_kept = int(np.count_nonzero(keep))
        A_k, lb_k, ub_k = A_all[keep], (lb - offset)[keep], (ub - offset)[keep]
        # After OSQP stalled, Clarabel goes first for a while (REACH-like
        # steps, with the ergonomic terms on, are where ADMM stalls in runs).
        first_fallback = self._osqp_holdoff > 0
        self._osqp_holdoff = max(self._osqp_holdoff - 1, 0)
        result = self._solve_qp(A_k, lb_k, ub_k, u_bar, fallback=first_fallback)
        if result is None and not first_fallback:
            self._osqp_holdoff = self.OSQP_HOLDOFF_STEPS
        if result is not None and not np.all(keep):
            # Verify the dropped rows (the screening's premise, Δu = 0
            # feasible, may not hold; see `_necessary_rows`).
            rows = offset + A_all @ result[0]
            tol = 10 * self.ev.config.qp_tolerance
            if np.any((rows < lb - tol) | (rows > ub + tol)):
                keep = np.isfinite(lb) | np.isfinite(ub)
                self.rows_kept = int(np.count_nonzero(keep))
                A_k, lb_k, ub_k = A_all[keep], (lb - offset)[keep], (ub - offset)[keep]
                result = self._solve_qp(A_k, lb_k, ub_k, u_bar, fallback=first_fallback)
        if result is None and self.solver is not self.fallback_solver and not first_fallback:
            # OSQP's ADMM can stall on ill-conditioned steps (max_iter): the
            # interior-point Clarabel solves the same QP.
            result = self._solve_qp(A_k, lb_k, ub_k, u_bar, fallback=True)
        relaxed = result is None
        relaxation = 0
        if relaxed:
            # Relax rows to what Δu = 0 achieves, the person's view first,
            # then the flight envelope, the arm's domain, then every row
            # (which is feasible by construction), and solve with the
            # interior-point Clarabel (robust where OSQP's ADMM converges
            # slowly, e.g. on nearly active relaxed rows). The guard yields
            # last: all at once, as before, let a robot chasing a person who
            # walked off fly through them (0.32 m, campaign seed 40), the
            # guard's rows relaxed to a do-nothing plan that was inside it.
            for relaxation, group in enumerate(self._relaxation_groups, start=1):
                lo = np.where(group, np.minimum(lb, v0), lb)
                hi = np.where(group, np.maximum(ub, v0), ub)
                result = self._solve_qp(A_all, lo - offset, hi - offset, u_bar,
                                        fallback=True)
                if result is not None:
                    break
        if result is None:
            return SolveResult(False, "qp_failed", 0, X_bar, U_bar, np.nan, {},
                               time.perf_counter() - t0, relaxed)
        u_new, status, iters = result
        du = u_new - u_bar
        X = X_bar + g + G @ du
        U = u_new.reshape(N, n)
        # Cost per task from the Gauss-Newton model of the residuals at the new plan.
        r_new = (r0 + M @ du).reshape(N + 1, NY)
        per = {"motion": float(np.sum(r_new[:, Y_M] ** 2)),
               "safety": float(np.sum(r_new[:, Y_S] ** 2)),
               "ergonomics": float(np.sum(r_new[:, Y_E] ** 2)),
               "visibility": float(np.sum(r_new[:, Y_V] ** 2)),
               "u_r": float(su * su * np.sum(u_new ** 2))}
        ok = bool(np.all(np.isfinite(X)) and np.all(np.isfinite(U)))
        rows = (offset + A_all @ u_new - lb).reshape(N, NC + n)[:, :NC]
        margin = float(np.min(rows[np.isfinite(rows)]))
        return SolveResult(ok, status if ok else "non_finite", iters, X, U,
                           sum(per.values()), per, time.perf_counter() - t0, relaxed,
                           margin, relaxation)

    def _necessary_rows(self, Q, b, u_bar, A, v0, lb, ub) -> np.ndarray:
        """The constraint rows that may be active at the QP's solution.

        OSQP's setup cost grows with each dense row (~11 µs a row here), and
        most rows are far from active. When Δu = 0 is feasible, the optimum
        Δu* has q(Δu*) ≤ q(0) = 0 for q(Δu) = ½ Δuᵀ Q Δu + gᵀ Δu, g = Q ū + b,
        so it lies in the ellipsoid ½ (Δu − c)ᵀ Q (Δu − c) ≤ ½ cᵀ Q c,
        c = −Q⁻¹ g. A row v0 + a Δu ∈ [lb, ub] that holds over the whole
        ellipsoid (a c ± √(a Q⁻¹ aᵀ) √(cᵀ Q c) inside the bounds) is
        redundant: the QP without it has the same solution. Rows with both
        bounds infinite are always dropped; rows violated at Δu = 0 are
        always kept. When Δu = 0 is not feasible (a constraint active at
        the previous plan, linearization error) the ellipsoid test is only a
        good guess, so `solve` checks the dropped rows at the solution and
        re-solves with every row if one is violated: the QP solution is
        exact either way (the reduced QP is a relaxation whose solution is
        feasible for the full one).
        """
        finite = np.isfinite(lb) | np.isfinite(ub)
        violated0 = (v0 < lb) | (v0 > ub)
        try:
            L = np.linalg.cholesky(Q)
        except np.linalg.LinAlgError:
            return finite
        g = Q @ u_bar + b
        L_inv = np.linalg.solve(L, np.eye(len(g)))  # one factorization, 3 uses
        y = L_inv @ g
        c = -(L_inv.T @ y)
        radius = np.sqrt(max(float(y @ y), 0.0))  # √(cᵀ Q c) = |L⁻¹ g|
        W = L_inv @ A.T  # L⁻¹ aᵀ per column
        spread = np.sqrt(np.sum(W * W, axis=0)) * radius
        centre = v0 + A @ c
        # A small safety factor on the spread for rounding.
        redundant = (centre - 1.001 * spread >= lb) & (centre + 1.001 * spread <= ub)
        keep = finite & (~redundant | violated0)
        if not np.any(keep):
            keep = np.zeros(len(lb), dtype=bool)
            keep[np.argmax(finite) if np.any(finite) else 0] = True
        return keep

    def _solve_qp(self, A, lb, ub, u_guess, fallback=False):
        """Solves the QP with the given constraint rows; (u, status, iters) or None."""
        self.constraint.evaluator().UpdateCoefficients(A, lb, ub)
        solver, options = ((self.fallback_solver, self.fallback_options) if fallback
                           else (self.solver, self.options))
        result = solver.Solve(self.prog, u_guess, options)
        details = result.get_solver_details()
        if isinstance(solver, OsqpSolver):
            iters, status = int(details.iter), f"osqp:{details.status_val}"
        else:
            iters, status = int(details.iterations), f"clarabel:{details.status}"
        if not result.is_success():
            logger.debug("RTI QP failed: %s", status)
            return None
        u = result.GetSolution(self.u_vars)
        if not np.all(np.isfinite(u)):
            return None
        return u, status, iters


def _autodiff_output(z, value: np.ndarray, J: np.ndarray, eye_cache: dict):
    """value (m,) with gradient J (m, nz) w.r.t. the binding's variables, as
    Drake wants from a Python cost/constraint called with AutoDiffXd.

    Drake seeds the binding's variables with the identity gradient, so
    J @ ExtractGradient(z) is J; the product (with a 500-column identity
    ~10 ms) is only done when the seed is something else.
    """
    dz = ExtractGradient(z)
    nz = dz.shape[0]
    eye = eye_cache.get(nz)
    if eye is None:
        eye = eye_cache[nz] = np.eye(nz)
    if not (dz.shape == eye.shape and np.array_equal(dz, eye)):
        J = J @ dz
    if not np.all(np.isfinite(J)):
        # A non-finite Jacobian entry crashes IPOPT's linear solver; a
        # non-finite value alone makes IPOPT back off its step.
        logger.debug("non-finite Jacobian entries replaced by 0")
        J = np.nan_to_num(J, nan=0.0, posinf=0.0, neginf=0.0)
    return InitializeAutoDiff(np.atleast_1d(value), np.atleast_2d(J))


class IpoptOcpSolver:
    """The full nonlinear OCP (23) by `IpoptSolver`, multiple shooting.

    Decision variables z = [x_0..x_N, u_0..u_N−1]. One Python cost over all
    of z evaluates (23a) for the whole horizon with numpy and returns its
    analytic gradient; the dynamics (23c) are ONE vector constraint over all
    of z with its analytic Jacobian (declared sparse: each block row touches
    x_k, u_k, x_k+1 only); the state constraints (23g)-(23i) and the barrier
    domains are one more vector constraint; (23b), (23e), (23f) are bounding
    boxes updated with `set_bounds`. Drake gives IPOPT no Hessian, so it runs
    limited-memory quasi-Newton: tol, max_iter and max_cpu_time come from the
    configuration, and every solve gets an initial guess.

    Args:
        evaluator: the OCP's functions.
    """

    def __init__(self, evaluator: OcpEvaluator):
        self.ev = ev = evaluator
        cfg = ev.config
        N, n, nx = ev.N, ev.nu, ev.nx
        self.prog = prog = MathematicalProgram()
        # Vectors reshaped (not NewContinuousVariables(rows, cols), which orders
        # a matrix column-major in the program), so z's order is the program's.
        self.X_vars = prog.NewContinuousVariables((N + 1) * nx, "x").reshape(N + 1, nx)
        self.U_vars = prog.NewContinuousVariables(N * n, "u").reshape(N, n)
        self.z_vars = np.concatenate([self.X_vars.reshape(-1), self.U_vars.reshape(-1)])
        self.nz = self.z_vars.size
        self._eye = {}
        self._p = None  # the parameters of the current solve
        self._frame = None
        self.evaluations = 0
        self.x0_box = prog.AddBoundingBoxConstraint(np.zeros(nx), np.zeros(nx),
                                                    self.X_vars[0])
        gam = ev.layout.gamma
        prm = ev.params
        prog.AddBoundingBoxConstraint(np.tile(prm.gamma_min, N), np.tile(prm.gamma_max, N),
                                      self.X_vars[1:, gam].reshape(-1))
        prog.AddBoundingBoxConstraint(np.tile(prm.gamma_dot_min, N),
                                      np.tile(prm.gamma_dot_max, N),
                                      self.U_vars.reshape(-1))
        self.cost = prog.AddCost(self._cost, self.z_vars, description="ocp_cost")
        self.dynamics = prog.AddConstraint(self._dynamics, np.zeros(N * nx),
                                           np.zeros(N * nx), self.z_vars,
                                           description="rk4_dynamics")
        self.dynamics.evaluator().SetGradientSparsityPattern(self._dynamics_pattern())
        self.state = prog.AddConstraint(self._state_constraints, np.zeros(N * NC),
                                        np.full(N * NC, np.inf), self.z_vars,
                                        description="state_constraints")
        self.state.evaluator().SetGradientSparsityPattern(self._state_pattern())
        self.solver = IpoptSolver()
        self.options = _ipopt_options(self.solver, cfg)

    # ---- index helpers --------------------------------------------------------

    def _x_index(self, k: int, i: int) -> int:
        return k * self.ev.nx + i

    def _u_index(self, k: int, j: int) -> int:
        return (self.ev.N + 1) * self.ev.nx + k * self.ev.nu + j

    def unpack(self, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        ev = self.ev
        nX = (ev.N + 1) * ev.nx
        return z[:nX].reshape(ev.N + 1, ev.nx), z[nX:].reshape(ev.N, ev.nu)

    def _dynamics_pattern(self):
        ev = self.ev
        pattern = []
        for k in range(ev.N):
            for i in range(ev.nx):
                row = k * ev.nx + i
                pattern += [(row, self._x_index(k, j)) for j in range(ev.nx)]
                pattern.append((row, self._x_index(k + 1, i)))
                pattern += [(row, self._u_index(k, j)) for j in range(ev.nu)]
        return pattern

    def _state_pattern(self):
        ev = self.ev
        return [(k * NC + r, self._x_index(k + 1, j)) for k in range(ev.N)
                for r in range(NC) for j in range(ev.nx)]

    # ---- the functions IPOPT calls ------------------------------------------

    def _cost(self, z):
        autodiff = z.dtype == object
        zv = ExtractValue(z).reshape(-1) if autodiff else np.asarray(z, dtype=float)
        X, U = self.unpack(zv)
        r_y, J_y, r_u, su = self.ev.residuals(X, U, self._p, self._frame, autodiff)
        value = np.sum(r_y ** 2) + np.sum(r_u ** 2)
        if not autodiff:
            return value
        self.evaluations += 1
        grad = np.concatenate([2.0 * np.einsum("ki,kij->kj", r_y, J_y).reshape(-1),
                               2.0 * su * r_u.reshape(-1)])
        return _autodiff_output(z, np.array([value]), grad[None, :], self._eye).reshape(-1)[0]

    def _dynamics(self, z):
        autodiff = z.dtype == object
        zv = ExtractValue(z).reshape(-1) if autodiff else np.asarray(z, dtype=float)
        X, U = self.unpack(zv)
        ev = self.ev
        N, nx, n = ev.N, ev.nx, ev.nu
        if not autodiff:
            F = ev.shoot(X, U, self._p.u_h, jacobian=False)
            return (X[1:] - F).reshape(-1)
        F, A, B = ev.shoot(X, U, self._p.u_h)
        value = (X[1:] - F).reshape(-1)
        J = np.zeros((N, nx, self.nz))
        nX = (N + 1) * nx
        for k in range(N):
            J[k, :, k * nx:(k + 1) * nx] = -A[k]
            J[k, :, (k + 1) * nx:(k + 2) * nx] = np.eye(nx)
            J[k, :, nX + k * n:nX + (k + 1) * n] = -B[k]
        return _autodiff_output(z, value, J.reshape(N * nx, self.nz), self._eye)

    def _state_constraints(self, z):
        autodiff = z.dtype == object
        zv = ExtractValue(z).reshape(-1) if autodiff else np.asarray(z, dtype=float)
        X, _ = self.unpack(zv)
        ev = self.ev
        N, nx = ev.N, ev.nx
        c, Jc = ev.state_constraints(X[1:], self._frame, autodiff)
        if not autodiff:
            return c.reshape(-1)
        J = np.zeros((N, NC, self.nz))
        for k in range(N):
            J[k, :, (k + 1) * nx:(k + 2) * nx] = Jc[k]
        return _autodiff_output(z, c.reshape(-1), J.reshape(N * NC, self.nz), self._eye)

    # ---- solve ---------------------------------------------------------------

    def solve(self, p: OcpParameters, X_guess: np.ndarray, U_guess: np.ndarray
              ) -> SolveResult:
        """A full IPOPT solve from the guess (X, U)."""
        t0 = time.perf_counter()
        ev = self.ev
        self._p = p
        self._frame = ev.receiving_frame(p.x0)
        self.evaluations = 0
        self.x0_box.evaluator().set_bounds(p.x0, p.x0)
        lb = np.tile(ev.constraint_lower_bounds(p.phase, p.guard_inflation), ev.N)
        self.state.evaluator().UpdateLowerBound(lb)
        X_guess = np.array(X_guess, dtype=float)
        X_guess[0] = p.x0
        U_guess = np.clip(U_guess, ev.params.gamma_dot_min, ev.params.gamma_dot_max)
        guess = np.concatenate([X_guess.reshape(-1), U_guess.reshape(-1)])
        try:
            result = self.solver.Solve(self.prog, guess, self.options)
        except RuntimeError as e:  # an evaluation raised: report, never crash
            logger.warning("IPOPT raised: %s", e)
            return SolveResult(False, f"ipopt_error: {e}", self.evaluations, X_guess,
                               U_guess, np.nan, {}, time.perf_counter() - t0)
        z = result.GetSolution(self.z_vars)
        X, U = self.unpack(z)
        status = result.get_solver_details().ConvertStatusToString()
        ok = bool(result.is_success() and np.all(np.isfinite(z)))
        cost, per = ev.cost(X, U, p, self._frame) if np.all(np.isfinite(z)) else (np.nan, {})
        return SolveResult(ok, f"ipopt:{status}", self.evaluations, X, U, cost, per,
                           time.perf_counter() - t0)


class IpoptSingleShootingSolver:
    """The full nonlinear OCP (23) by `IpoptSolver`, preconditioned single shooting.

    Decision variables: the N·n inputs only; the states are the RK4
    simulation from x(t) (so (23b), (23c) hold exactly at every iterate). One
    cost (23a) and one vector constraint ([the 7 state constraints, γ] at
    nodes 1..N) with analytic gradients through the sensitivities G of
    `OcpEvaluator.condense`, evaluated once per iterate and cached (IPOPT
    asks for the cost and the constraints at the same point).

    Preconditioning: Drake's IPOPT has no Hessian, and limited-memory
    quasi-Newton is hopeless on this problem's raw conditioning (the first
    inputs move the whole trajectory, the last ones almost nothing; the
    Gauss–Newton Hessian spans ~8 decades). So IPOPT works on w = Lᵀ u, with
    L Lᵀ the Gauss–Newton Hessian 2(MᵀM + w_u I) at the initial guess; in w
    the Hessian starts as the identity. The γ̇ box (23f) becomes the linear
    constraint γ̇_min ≤ L⁻ᵀ w ≤ γ̇_max. The OCP is unchanged.

    Why it exists beside `IpoptOcpSolver`: the multiple-shooting problem
    (521 variables, 420 equality constraints for N = 20) gets its cost within
    0.02 % of the optimum after ~150 quasi-Newton iterations, then wanders
    until max_iter / max_cpu_time without meeting IPOPT's tolerance.
    `NmpcConfig.ipopt_formulation` picks one; both solve the same OCP.
    """

    def __init__(self, evaluator: OcpEvaluator):
        self.ev = ev = evaluator
        cfg = ev.config
        N, n = ev.N, ev.nu
        self.nz = N * n
        self.prog = prog = MathematicalProgram()
        self.w_vars = prog.NewContinuousVariables(self.nz, "w")
        prm = ev.params
        self.box = prog.AddLinearConstraint(np.eye(self.nz), np.tile(prm.gamma_dot_min, N),
                                            np.tile(prm.gamma_dot_max, N), self.w_vars)
        self.rows = N * (NC + n)
        self.cost = prog.AddCost(self._cost, self.w_vars, description="ocp_cost")
        self.constraint = prog.AddConstraint(
            self._constraints, np.zeros(self.rows), np.full(self.rows, np.inf),
            self.w_vars, description="state_constraints")
        self._eye = {}
        self._cache_key = None
        self._cache = None
        self._p = None
        self._frame = None
        self._T = np.eye(self.nz)  # u = T w, T = L⁻ᵀ
        self.evaluations = 0
        self.solver = IpoptSolver()
        self.options = _ipopt_options(self.solver, cfg)

    def _value(self, w: np.ndarray):
        """(cost, constraints) without derivatives: IPOPT's line-search trials."""
        if w.tobytes() == self._cache_key:
            return self._cache[2], self._cache[4]
        ev, p = self.ev, self._p
        U = (self._T @ w).reshape(ev.N, ev.nu)
        X = ev.simulate(p.x0, U, p.u_h)
        r_y, _, r_u, _ = ev.residuals(X, U, p, self._frame, jacobian=False)
        c, _ = ev.state_constraints(X[1:], self._frame, jacobian=False)
        cons = np.concatenate([c, X[1:, ev.layout.gamma]], axis=1).reshape(-1)
        return float(np.sum(r_y ** 2) + np.sum(r_u ** 2)), cons

    def _evaluate(self, w: np.ndarray):
        key = w.tobytes()
        if key == self._cache_key:
            return self._cache
        ev, p = self.ev, self._p
        N, n = ev.N, ev.nu
        u = self._T @ w
        U = u.reshape(N, n)
        X = ev.simulate(p.x0, U, p.u_h)
        _, _, G = ev.condense(p.x0, X, U, p.u_h)
        r_y, J_y, r_u, su = ev.residuals(X, U, p, self._frame)
        value = float(np.sum(r_y ** 2) + np.sum(r_u ** 2))
        M = (J_y @ G).reshape(-1, self.nz)
        grad_u = 2.0 * (M.T @ r_y.reshape(-1)) + 2.0 * su * r_u.reshape(-1)
        c, J_c = ev.state_constraints(X[1:], self._frame)
        gam = ev.layout.gamma
        Gk = G[1:]
        A_c = (J_c @ Gk)
        cons = np.concatenate([c, X[1:, gam]], axis=1).reshape(-1)
        J_cons = np.concatenate([A_c, Gk[:, gam, :]], axis=1).reshape(self.rows, -1)
        self._cache_key = key
        self._cache = (X, U, value, grad_u @ self._T, cons, J_cons @ self._T, M, su)
        return self._cache

    def _cost(self, w):
        if w.dtype != object:
            return self._value(np.asarray(w, dtype=float))[0]
        self.evaluations += 1
        _, _, value, grad, *_ = self._evaluate(ExtractValue(w).reshape(-1))
        return _autodiff_output(w, np.array([value]), grad[None, :],
                                self._eye).reshape(-1)[0]

    def _constraints(self, w):
        if w.dtype != object:
            return self._value(np.asarray(w, dtype=float))[1]
        cache = self._evaluate(ExtractValue(w).reshape(-1))
        return _autodiff_output(w, cache[4], cache[5], self._eye)

    def solve(self, p: OcpParameters, X_guess: np.ndarray, U_guess: np.ndarray
              ) -> SolveResult:
        """A full IPOPT solve from the guess U (X_guess is not needed)."""
        t0 = time.perf_counter()
        ev = self.ev
        N, n = ev.N, ev.nu
        self._p = p
        self._frame = ev.receiving_frame(p.x0)
        self.evaluations = 0
        lb_c = ev.constraint_lower_bounds(p.phase, p.guard_inflation)
        lb = np.concatenate([np.broadcast_to(lb_c, (N, NC)),
                             np.broadcast_to(ev.params.gamma_min, (N, n))], axis=1)
        ub = np.concatenate([np.full((N, NC), np.inf),
                             np.broadcast_to(ev.params.gamma_max, (N, n))], axis=1)
        self.constraint.evaluator().UpdateLowerBound(lb.reshape(-1))
        self.constraint.evaluator().UpdateUpperBound(ub.reshape(-1))
        u0 = np.clip(U_guess, ev.params.gamma_dot_min, ev.params.gamma_dot_max).reshape(-1)
        # The preconditioner at the guess: u = T w, T = L⁻ᵀ, L Lᵀ = GN Hessian.
        self._T = np.eye(self.nz)
        self._cache_key = None
        *_, M, su = self._evaluate(u0)
        H = 2.0 * (M.T @ M + su * su * np.eye(self.nz))
        L = np.linalg.cholesky(H)
        self._T = np.linalg.solve(L.T, np.eye(self.nz))
        self._cache_key = None
        self.box.evaluator().UpdateCoefficients(
            self._T, np.tile(ev.params.gamma_dot_min, N), np.tile(ev.params.gamma_dot_max, N))
        w0 = L.T @ u0
        try:
            result = self.solver.Solve(self.prog, w0, self.options)
        except RuntimeError as e:  # an evaluation raised: report, never crash
            logger.warning("IPOPT raised: %s", e)
            U = u0.reshape(N, n)
            return SolveResult(False, f"ipopt_error: {e}", self.evaluations,
                               ev.simulate(p.x0, U, p.u_h), U, np.nan, {},
                               time.perf_counter() - t0)
        w = result.GetSolution(self.w_vars)
        finite = bool(np.all(np.isfinite(w)))
        ok = bool(result.is_success() and finite)
        U = (self._T @ w).reshape(N, n) if finite else u0.reshape(N, n)
        X = ev.simulate(p.x0, U, p.u_h)
        cost, per = ev.cost(X, U, p, self._frame)
        status = result.get_solver_details().ConvertStatusToString()
        return SolveResult(ok, f"ipopt:{status}", self.evaluations, X, U, cost, per,
                           time.perf_counter() - t0)


def _ipopt_options(solver: IpoptSolver, cfg: NmpcConfig) -> SolverOptions:
    options = SolverOptions()
    sid = solver.solver_id()
    options.SetOption(sid, "tol", cfg.ipopt_tol)
    options.SetOption(sid, "max_iter", cfg.ipopt_max_iter)
    options.SetOption(sid, "max_cpu_time", cfg.ipopt_max_cpu_time)
    options.SetOption(sid, "print_level", 0)
    options.SetOption(sid, "mu_strategy", "adaptive")
    return options


def shift_plan_by(X: np.ndarray, U: np.ndarray, fraction: float, evaluator: OcpEvaluator,
                  u_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The plan advanced by `fraction` of a shooting interval (the control
    period over h), for warm starts when the control rate is faster than the
    node spacing: linear interpolation between nodes (fraction = 1 is exactly
    the one-node `shift_plan`). Quaternions interpolated linearly: this is
    only a linearization point, and the RK4 map renormalizes."""
    s = float(np.clip(fraction, 0.0, 1.0))
    if s == 0.0:
        return np.array(X), np.array(U)
    X1, U1 = shift_plan(X, U, evaluator, u_h)
    return (1.0 - s) * X + s * X1, (1.0 - s) * U + s * U1


#: Layout of the `solve_stats` output port of `Nmpc`.
SOLVE_STATS = (
    "solve_time",  # wall time of the last update's solve [s]
    "success",  # 1: the plan applied is this update's solution; 0: a fallback
    "status",  # 0 solved, 1 solved with relaxed state constraints (RTI),
               # 2 failed: previous plan shifted, 3 safe hover
    "iterations",  # solver iterations (RTI: QP iterations; IPOPT: gradient evaluations)
    "cost",  # (23a) of the plan (RTI: its Gauss-Newton model)
    "cost_motion", "cost_safety", "cost_ergonomics", "cost_visibility", "cost_u_r",
    "failures",  # consecutive failed updates
    "phase",  # the phase whose weights were used
    "min_constraint_margin",  # smallest c − lb over nodes 1..N of the plan (FoV
                              # rows scaled per metre of depth; < 0: violated)
    "cpu_time",  # CPU time of the updating thread during the solve [s] (BLAS
                 # runs in it: handover limits BLAS to one thread); on a loaded
                 # machine the honest measure of the work done
    "guard_inflation",  # the hard guard constraint's growth for an unseen person [m]
    "relaxation",  # status 1: the rows relaxed (`RELAXATION_TIERS`), else 0
)
#: What an infeasible RTI QP relaxes, in order (`SolveResult.relaxation`):
#: 1 the FoV rows (the trunk's and the chest markers'), 2 also the flight
#: envelope, 3 also the arm's domain rows (c_ho (23g), d_ho), 4 every row
#: (the guard and the rotor bounds included).
RELAXATION_TIERS = ("none", "fov", "envelope", "arm", "all")
STATUS_SOLVED, STATUS_RELAXED, STATUS_SHIFTED, STATUS_HOVER = 0, 1, 2, 3


class Nmpc(LeafSystem):
    """The NMPC of Sec. III: solves the OCP (21)-(23) periodically, holds u_r.

    .. pydrake_system::

        name: Nmpc
        input_ports:
        - x_r
        - x_h
        - u_h
        - reference
        - phase
        - object_grasped (optional)
        - human_status (optional)
        output_ports:
        - u_r
        - predicted_trajectory
        - predicted_inputs
        - solve_stats

    - `x_r` (13 + n): the robot state (1) (estimate or truth).
    - `x_h` (4): the person [p_WHt, ψ] (4); `u_h` (4): their velocity (5).
    - `reference` ((N+1)·13): y_m^r (22a) at the N + 1 nodes, node-major
      (`motion_plan.YM_*` per node).
    - `phase` (1): a `Phase` value; selects the weight set.
    - `object_grasped` (1, optional): 1 once the person holds the object
      (e.g. `ObjectTransfer`'s `grasped`): the model then drops the object's
      weight from (3c). Not connected: the robot carries it.
    - `human_status` (5, optional): `HumanFilter`'s status; its
      time_since_measurement (how long the person has gone unmeasured [s])
      grows the hard guard constraint by `guard_inflation`. Not connected:
      it never grows.
    - `u_r` (n): γ̇ [N/s], held between updates (discrete state).
    - `predicted_trajectory` ((N+1)·nx): the plan's states x = [x_r, x_h],
      node-major, to draw.
    - `predicted_inputs` (N·n): the plan's inputs u_0..u_N−1, node-major.
    - `solve_stats` (len(SOLVE_STATS)): see `SOLVE_STATS`.

    Every `control_period` it solves with `config.solver` ("rti": one
    Gauss–Newton step, warm-started from its previous plan advanced by one
    control period; "ipopt": a full solve from the same guess). Failure (no
    solution, non-finite numbers, or non-finite inputs) applies the previous
    plan shifted instead, and after `max_failures` in a row a safe hover:
    γ̇ = clip(gain (γ_hover − γ), γ̇ bounds), logged and reported in
    `solve_stats`; the next successful solve (from a fresh cold start)
    resumes. u_r is never NaN.

    The solver objects (the QP or NLP, built once) are workspace held by the
    system; everything a step depends on (u_r, the plan, the failure count)
    lives in the discrete state, so a Context holds the whole controller.

    Args:
        params: the robot (`robots.RobotConfig.params()`).
        config: the NMPC configuration.
        alpha_h, alpha_v: the camera's FoV angles [rad] (`camera.fov_angles`).
        side: the receiving arm (see `OcpEvaluator`).
        seed: seeds `config.inject_failures` (the scenario's random_seed).
        marker_view: the chest markers' ball (see `OcpEvaluator`).
    """

    def __init__(self, params: GtmrParams, config: NmpcConfig, *, alpha_h: float,
                 alpha_v: float, side: str | None = None, seed: int = 0,
                 marker_view: human_model.MarkerView | None = None):
        super().__init__()
        self.ev = OcpEvaluator(params, config, alpha_h, alpha_v, side, marker_view)
        self.config = config
        self._injected = BurstSchedule(config.inject_failures, seed, STREAM_SOLVER_FAILURE)
        ev = self.ev
        N, n, nx = ev.N, ev.nu, ev.nx
        self._rti = RtiSolver(ev)
        self._ipopt = None  # built on first use (a second NLP costs memory)
        self._x_r_port = self.DeclareVectorInputPort("x_r", 13 + n)
        self._x_h_port = self.DeclareVectorInputPort("x_h", 4)
        self._u_h_port = self.DeclareVectorInputPort("u_h", 4)
        self._reference_port = self.DeclareVectorInputPort("reference", (N + 1) * YM_SIZE)
        self._phase_port = self.DeclareVectorInputPort("phase", 1)
        self._grasped_port = self.DeclareVectorInputPort("object_grasped", 1)
        self._unseen_port = self.DeclareVectorInputPort("human_status",
                                                        len(HumanFilterStatus._fields))
        self._u_index = self.DeclareDiscreteState(n)
        self._X_index = self.DeclareDiscreteState((N + 1) * nx)
        self._U_index = self.DeclareDiscreteState(N * n)
        # [initialized (0/1), consecutive failures]
        self._mode_index = self.DeclareDiscreteState(2)
        self._stats_index = self.DeclareDiscreteState(len(SOLVE_STATS))
        self._u_r_port = self.DeclareStateOutputPort("u_r", self._u_index)
        self._trajectory_port = self.DeclareStateOutputPort("predicted_trajectory",
                                                            self._X_index)
        self._inputs_port = self.DeclareStateOutputPort("predicted_inputs", self._U_index)
        self._stats_port = self.DeclareStateOutputPort("solve_stats", self._stats_index)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=config.control_period,
                                                offset_sec=0.0, update=self._update)

    # Port accessors.
    def get_x_r_input_port(self):
        return self._x_r_port

    def get_x_h_input_port(self):
        return self._x_h_port

    def get_u_h_input_port(self):
        return self._u_h_port

    def get_reference_input_port(self):
        return self._reference_port

    def get_phase_input_port(self):
        return self._phase_port

    def get_object_grasped_input_port(self):
        return self._grasped_port

    def get_human_status_input_port(self):
        return self._unseen_port

    def get_u_r_output_port(self):
        return self._u_r_port

    def get_predicted_trajectory_output_port(self):
        return self._trajectory_port

    def get_predicted_inputs_output_port(self):
        return self._inputs_port

    def get_solve_stats_output_port(self):
        return self._stats_port

    @property
    def evaluator(self) -> OcpEvaluator:
        return self.ev

    def _solver(self, kind: str):
        if kind == "rti":
            return self._rti
        if self._ipopt is None:
            self._ipopt = (IpoptSingleShootingSolver(self.ev)
                           if self.config.ipopt_formulation == "single_shooting"
                           else IpoptOcpSolver(self.ev))
        return self._ipopt

    def _cold_start(self, p: OcpParameters) -> SolveResult:
        X, U = self.ev.leveling_guess(p.x0, p.u_h)
        if self.config.cold_start == "ipopt":
            return self._solver("ipopt").solve(p, X, U)
        t0 = time.perf_counter()
        result = None
        for _ in range(self.config.cold_start_iterations):
            result = self._rti.solve(p, X, U)
            if not result.success:
                break
            # Each iteration from the simulated inputs (single shooting): from
            # a hard start the QP's linear prediction can be far off the
            # dynamics, and linearizing around it again can diverge (a
            # campaign episode overflowed in the cold start after a safe
            # hover).
            U = result.U
            X = result.X = self.ev.simulate(p.x0, U, p.u_h)
            if not np.all(np.isfinite(X)):
                result.success, result.status = False, "non_finite_simulation"
                break
        result.solve_time = time.perf_counter() - t0
        return result

    def _update(self, context, discrete_state):
        ev, cfg = self.ev, self.config
        N, n, nx = ev.N, ev.nu, ev.nx
        x_r = self._x_r_port.Eval(context)
        x_h = self._x_h_port.Eval(context)
        u_h = self._u_h_port.Eval(context)
        reference = self._reference_port.Eval(context).reshape(N + 1, YM_SIZE)
        initialized, failures = context.get_discrete_state(self._mode_index).value()
        X_prev = context.get_discrete_state(self._X_index).value().reshape(N + 1, nx)
        U_prev = context.get_discrete_state(self._U_index).value().reshape(N, n)
        try:
            phase = Phase.from_value(self._phase_port.Eval(context)[0])
        except ValueError as e:
            logger.warning("%s; using APPROACH weights", e)
            phase = Phase.APPROACH
        if self._grasped_port.HasValue(context):
            grasped = self._grasped_port.Eval(context)[0]
            # Deterministic from the input: the model follows the port each update.
            ev.set_object_carried(not (np.isfinite(grasped) and grasped > 0.5))
        x0 = np.concatenate([x_r, x_h])
        inputs_ok = bool(np.all(np.isfinite(x0)) and np.all(np.isfinite(u_h))
                         and np.all(np.isfinite(reference)))
        result, p = None, None
        cpu0 = time.thread_time()  # process_time costs ~2 ms with many threads
        if inputs_ok:
            inflation = 0.0
            if self._unseen_port.HasValue(context):
                status = HumanFilterStatus(self._unseen_port.Eval(context))
                inflation = guard_inflation(float(status.time_since_measurement), cfg)
            p = OcpParameters(x0, u_h, reference, phase, inflation)
            try:
                if initialized < 0.5:
                    result = self._cold_start(p)
                else:
                    fraction = cfg.control_period / ev.h
                    X_g, U_g = shift_plan_by(X_prev, U_prev, fraction, ev, u_h)
                    result = self._solver(cfg.solver).solve(p, X_g, U_g)
            except (RuntimeError, ValueError, np.linalg.LinAlgError, SystemExit) as e:
                # SystemExit: pydrake raises it for a failed DRAKE_DEMAND inside
                # a solver call; a failing solver must not end the run.
                logger.warning("t = %.3f s: NMPC solve raised %s: %s", context.get_time(),
                               type(e).__name__, e)
                result = None
        else:
            logger.warning("t = %.3f s: non-finite NMPC inputs; not solving",
                           context.get_time())
        ok = (result is not None and result.success and np.all(np.isfinite(result.U))
              and np.all(np.isfinite(result.X)))
        k = int(round(context.get_time() / cfg.control_period))
        injected = ok and self._injected.faulty(context.get_time(), k)
        if injected:
            ok = False
        stats = np.zeros(len(SOLVE_STATS))
        if ok:
            failures = 0
            X, U = result.X, result.U
            u_r = U[0]
            status = STATUS_RELAXED if result.relaxed else STATUS_SOLVED
            initialized = 1.0
        else:
            failures += 1
            if failures >= cfg.max_failures or initialized < 0.5:
                if np.all(np.isfinite(x_r)):
                    # Level the robot and stop its rotation (a PD through the
                    # rotors), not open-loop hover thrust, which let a robot
                    # tilted and turning when planning failed fall over.
                    gamma = x_r[ev.layout.gamma]
                    target = ev.level_gamma(x_r)
                else:
                    gamma = target = ev.gamma_hover
                u_r = np.clip(cfg.hover_gain * (target - gamma),
                              ev.params.gamma_dot_min, ev.params.gamma_dot_max)
                # Once per hover: when it begins, or when a cold start fails.
                if failures == cfg.max_failures or (initialized < 0.5 and failures == 1):
                    logger.warning("t = %.3f s: %d failed NMPC solves: safe hover",
                                   context.get_time(), int(failures))
                status = STATUS_HOVER
                initialized = 0.0  # the next solve is a cold start
                X, U = X_prev, np.zeros((N, n))
            else:
                X, U = shift_plan(X_prev, U_prev, ev, u_h)
                u_r = U[0]
                status = STATUS_SHIFTED
                logger.info("t = %.3f s: NMPC solve failed (%s): previous plan shifted",
                            context.get_time(), "injected" if injected else
                            None if result is None else result.status)
        if not np.all(np.isfinite(u_r)):  # never output NaN
            u_r = np.zeros(n)
        u_r = self._within_rotor_limits(u_r, x_r)
        if not (np.all(np.isfinite(X)) and np.all(np.isfinite(U))):
            X, U = np.zeros((N + 1, nx)), np.zeros((N, n))
            initialized = 0.0
        stats[SOLVE_STATS.index("solve_time")] = 0.0 if result is None else result.solve_time
        stats[SOLVE_STATS.index("cpu_time")] = time.thread_time() - cpu0
        stats[SOLVE_STATS.index("success")] = float(ok)
        stats[SOLVE_STATS.index("status")] = status
        stats[SOLVE_STATS.index("failures")] = failures
        stats[SOLVE_STATS.index("phase")] = int(phase)
        stats[SOLVE_STATS.index("guard_inflation")] = 0.0 if p is None else p.guard_inflation
        if result is not None:
            stats[SOLVE_STATS.index("iterations")] = result.iterations
            if ok:
                stats[SOLVE_STATS.index("cost")] = result.cost
                stats[SOLVE_STATS.index("relaxation")] = result.relaxation
                for task in TASKS:
                    stats[SOLVE_STATS.index(f"cost_{task}")] = result.cost_terms.get(task, 0.0)
                margin = result.min_margin
                if not np.isfinite(margin):
                    margin = self._margin(result.X, p)
                stats[SOLVE_STATS.index("min_constraint_margin")] = margin
        stats = np.nan_to_num(stats, nan=0.0, posinf=1e300, neginf=-1e300)
        discrete_state.get_mutable_vector(self._u_index).SetFromVector(u_r)
        discrete_state.get_mutable_vector(self._X_index).SetFromVector(X.reshape(-1))
        discrete_state.get_mutable_vector(self._U_index).SetFromVector(U.reshape(-1))
        discrete_state.get_mutable_vector(self._mode_index).SetFromVector(
            [initialized, failures])
        discrete_state.get_mutable_vector(self._stats_index).SetFromVector(stats)
        return EventStatus.Succeeded()

    def _within_rotor_limits(self, u_r: np.ndarray, x_r: np.ndarray) -> np.ndarray:
        """u_r projected onto (23f), and onto what keeps γ in (23e) while it is
        held for one control period, from the γ in x_r.

        The QP meets its bounds only to its tolerance (~1e-4 in u) and the
        plan's γ is a linear prediction: this final clip keeps the true
        rotors inside [γ_min, γ_max] (the plant's clamp is for commands that
        ask for more, not for the controller to rely on). Where the two
        intervals do not meet (γ already outside, e.g. a bad estimate), (23f)
        wins.
        """
        prm = self.evaluator.params
        lo, hi = np.asarray(prm.gamma_dot_min, float), np.asarray(prm.gamma_dot_max, float)
        gamma = x_r[self.evaluator.layout.gamma] if np.all(np.isfinite(x_r)) else None
        if gamma is not None:
            dt = self.config.control_period
            margin = 1e-6 * (np.asarray(prm.gamma_max) - np.asarray(prm.gamma_min))
            lo_g = (np.asarray(prm.gamma_min) + margin - gamma) / dt
            hi_g = (np.asarray(prm.gamma_max) - margin - gamma) / dt
            ok = (np.maximum(lo, lo_g) <= np.minimum(hi, hi_g))
            lo = np.where(ok, np.maximum(lo, lo_g), lo)
            hi = np.where(ok, np.minimum(hi, hi_g), hi)
        return np.clip(u_r, lo, hi)

    def _margin(self, X, p: OcpParameters) -> float:
        c, _ = self.ev.state_constraints(X[1:], self.ev.receiving_frame(p.x0), False)
        m = c - self.ev.constraint_lower_bounds(p.phase, p.guard_inflation)
        return float(np.min(m[np.isfinite(m)]))
