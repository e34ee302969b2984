"""The NMPC's configuration: the weights W_j of (23a) per phase and `NmpcConfig`.

The weight sets say which tasks of Sec. III are on in each phase (III-C);
`NmpcConfig` holds the OCP's horizon, its constraint parameters and the
`Nmpc` system's solver and fallback settings; `guard_inflation` grows the
guard constraint for a person the camera has lost.
"""

import dataclasses
import math

import numpy as np

from handover.config import require
from handover.faults import FaultBursts
from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.jit import kernel
from handover.phases import Phase

#: The tasks of (23a), in the order of their cost terms.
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
            constraints hold. On in REACH, WAIT, TRANSFER and RETREAT, where
            the robot is in front of the person and close: there the trunk
            point (the middle of the shoulders) alone in view lets the chest
            markers, 0.17 m below it, leave the image as the robot climbs or
            pitches up to back away (RESULTS.md).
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
    # hexarotor would otherwise tilt to hold the tool, near its rotors' limit.
    # y_z (16) and y_w (out of reach, not in the paper) are weighed so that
    # 0.1 m off the arm's plane or out of its reach costs about what 6 N m of
    # torque saves: lighter, the torques (evaluated at the projection onto the
    # workspace) pull the tool out of reach and down toward the arm's rest.
    return TaskWeights(motion=[0.0] * 3 + [2.0] * 4 + [1.0, 1.0, 1.0, 0.1, 0.1, 0.1],
                       safety=1.0, ergonomics=[0.05, 0.05, 200.0, 1.0, 200.0],
                       visibility=3.0, u_r=2e-4, marker_in_view=True)


def _hold_weights() -> TaskWeights:
    # WAIT and TRANSFER: the robot holds the object where REACH brought it
    # (the planner holds that relative pose), so it never pushes the object
    # into the hand (III-C); the person's hand comes to it.
    return dataclasses.replace(_approach_weights(), marker_in_view=True)


def _retreat_weights() -> TaskWeights:
    # As APPROACH, but the chest markers stay in view: backing away from a
    # person who walks at it, the robot pitches up, and the plates, 0.17 m
    # below the trunk point, leave the bottom of the image (leave_after_grasp
    # seed 11 lost the person so and came 0.10 m from them; RESULTS.md). In
    # APPROACH the rows are left off: far from the person they cannot bind,
    # and near it they made 3 % of APPROACH's QPs infeasible, each a step
    # toward the relaxation that lets the guard yield.
    return dataclasses.replace(_approach_weights(), marker_in_view=True)


def _search_weights() -> TaskWeights:
    # SEARCH: the person is lost, or not yet seen, so their estimate is only
    # a prediction: no horizontal position or attitude task relative to it;
    # brake to a hover (relative velocities), go to the planner's height
    # (where the camera sees the chest plates whole: `search_waypoints`) and
    # follow its yaw sweep (ω_z), free of the FoV constraints on that
    # prediction.
    return TaskWeights(motion=[0.0, 0.0, 30.0] + [0.0] * 4 + [3.0, 3.0, 3.0, 0.3, 0.3, 1.0],
                       safety=1.0, visibility=0.0, u_r=2e-4, fov_constraints=False)


def default_phase_weights() -> dict[str, TaskWeights]:
    """One weight set per `Phase` name (III-C): APPROACH motion, safety,
    visibility; REACH ergonomics, safety, visibility, motion pose off; WAIT
    and TRANSFER hold the pose REACH reached; RETREAT as APPROACH (the
    planner's reference moves the robot back) with the chest markers in view;
    SEARCH velocities, yaw rate and height only (the person's pose is not
    known)."""
    return {"APPROACH": _approach_weights(), "REACH": _reach_weights(),
            "WAIT": _hold_weights(), "TRANSFER": _hold_weights(),
            "RETREAT": _retreat_weights(), "SEARCH": _search_weights()}


@dataclasses.dataclass
class NmpcConfig:
    """The NMPC of Sec. III (YAML-loadable; `validate()` via load_config).

    Attributes:
        horizon_steps: N, shooting intervals.
        horizon_time: T, the horizon [s]; the RK4 step is T/N.
        control_period: the update period of the `Nmpc` system [s] (100 Hz).
        solver: "rti" (one Gauss–Newton SQP step per sample, the default) or
            "ipopt" (a full nonlinear solve per sample).
        qp_solver: "daqp", "osqp" or "clarabel", the QP solver of the RTI.
            DAQP (a dual active-set method for small dense QPs, warm-started
            from the shifted plan's active set) is the fastest here and
            proves infeasibility, which sends a QP straight to the
            relaxation; Clarabel solves what it fails on otherwise.
        qp_tolerance: QP solver tolerance (OSQP eps_abs/eps_rel; Clarabel
            tol_gap_abs/rel and tol_feas; DAQP keeps its own primal 1e-6).
        guard_distance: d_g of (11) [m].
        epsilon_m: ε_m of (11) [m].
        safety_min_gap: below this gap d_hr − d_g, y_s is continued by its
            tangent (ocp_terms.safety_output) [m].
        guard_margin: m_g, the hard constraint keeps d_hr ≥ d_g + m_g [m].
        unseen_accel, unseen_speed, unseen_max_inflation: while the person
            goes unmeasured, the guard grows by `guard_inflation` (not in the
            paper): how fast they may speed up or brake [m/s²] and walk [m/s]
            away from the filter's prediction, and the largest growth of the
            walked-on hypothesis [m]. The estimate of a person the camera has
            lost goes on at the velocity last seen, then coasts to a stop; they
            may have started walking at the robot, or stopped, since. The cap,
            1.7 m, is g(t) at the supervisor's lost_timeout (1.5 s): a person
            lost at close range (the chest markers leave the frame's bottom
            within ~0.7 m) may have walked at the robot all that time, and
            with the 0.6 m of before the guard held about an estimate that
            had fallen behind by more (campaign seed 91, 0.76 m).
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
            bounds, with γ_level of `robot.model.leveling_gamma` (levels the
            robot, stops its rotation and its fall; not in the paper).
        hover_gain: that gain [1/s]; 40 (25 ms) leaves the attitude loop's
            phase margin to the rotor lag.
        level_natural_frequency [rad/s], level_damping, level_climb_damping
            [1/s]: ω_n, ζ and k_v of `robot.model.leveling_gamma`.
        cold_start: how the `Nmpc` system makes its first plan (and a new one
            after a safe hover): "rti" (`cold_start_iterations` RTI steps from
            the hover guess) or "ipopt" (a full IPOPT solve; seconds of wall time).
        cold_start_iterations: RTI steps of an "rti" cold start.
        inject_failures: injected solver failures (not in the paper; the
            robustness family `solver_failures`): an update inside a burst
            discards its solve as failed, so the failure handling above runs.
            The default injects nothing.
        compute_ahead: solve one control period ahead (not in the paper): the
            update at t_k applies the command solved at t_k−1 for t_k (held
            within the rotor limits at t_k) and solves for t_k+1, from the
            estimate at t_k moved one period by the OCP's model (RK4 (23c))
            under that command. A real controller's computation delay of one
            period, compensated as RTI controllers do; what lets the solve
            run beside the simulated period. Off: each update applies its own
            solve at once, as the paper's.
        rti_preparation: when the RTI linearizes and condenses: "at_update"
            (each update's whole step at its own sample, `RtiSolver.solve`),
            "ahead" (the split of MATMPC, the paper's toolbox, and acados:
            the preparation during the period before the sample, around the
            state predicted for it as `compute_ahead` predicts it, and at the
            update the feedback, which embeds the measured x0, u_h and
            reference and solves the QP: `RtiSolver.prepare`, `feedback`) or
            "auto" (the default: "ahead" where the solver process is a worker,
            else "at_update"; `placed`). With "ahead" the command is the
            sample's, as "at_update"'s, from Jacobians one period older; an
            update whose phase, guard inflation, receiving arm or object
            state changed takes the whole step.
        solver_process: where the work ahead of an update runs (not in the
            paper): "main" (the Diagram's process), "worker" (a worker
            process, during the period before that update:
            `workers.ServiceWorker`): `compute_ahead`'s solves, or with
            rti_preparation "ahead" the preparation (its QP back through
            shared memory, `workers.SharedSlots`; the feedback stays in the
            Diagram's process, at the update), or "auto" (the default: a
            worker where a core is free of the camera, i.e. with the true
            person, whose run has no perception worker; else "main";
            `placed`). The same results either way; "worker" needs one of
            the two, and falls back to "main" on one usable core or when
            the worker fails (logged).
    """

    horizon_steps: int = 20
    horizon_time: float = 1.0
    control_period: float = 0.01
    solver: str = "rti"
    qp_solver: str = "daqp"
    qp_tolerance: float = 1e-4
    # d_g < d_ref < r (below (18)) with Winter's arm for 1.75 m (r = 0.68 m).
    guard_distance: float = 0.45
    epsilon_m: float = 0.05
    safety_min_gap: float = 0.02
    guard_margin: float = 0.03
    unseen_accel: float = 2.0
    unseen_speed: float = 1.5
    # g(lost_timeout = 1.5 s) = ½ v²/a + v (1.5 − v/a) = 1.69 m at a = 2, v = 1.5.
    unseen_max_inflation: float = 1.7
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
    compute_ahead: bool = False
    rti_preparation: str = "auto"
    solver_process: str = "auto"

    def validate(self):
        require(isinstance(self.compute_ahead, bool), "compute_ahead", self.compute_ahead,
                "true or false")
        require(self.rti_preparation in ("at_update", "ahead", "auto"), "rti_preparation",
                self.rti_preparation, "'at_update', 'ahead' or 'auto'")
        require(self.rti_preparation != "ahead" or (
            self.solver == "rti" and not self.compute_ahead), "rti_preparation",
                self.rti_preparation, "'at_update' or 'auto' unless the solver is 'rti' and "
                "compute_ahead is false (the split prepares the RTI's own step)")
        require(self.solver_process in ("main", "worker", "auto"), "solver_process",
                self.solver_process, "'main', 'worker' or 'auto'")
        require(self.solver_process != "worker" or self.compute_ahead
                or (self.rti_preparation != "at_update" and self.solver == "rti"),
                "solver_process",
                self.solver_process, "'main' or 'auto' unless compute_ahead is true or "
                "rti_preparation is 'ahead' or 'auto' (a worker works during the period "
                "ahead)")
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
        require(self.qp_solver in ("daqp", "osqp", "clarabel"), "qp_solver",
                self.qp_solver, "'daqp', 'osqp' or 'clarabel'")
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
        human_ergonomics.validate_handover_distances(self.guard_distance,
                                                     self.ergonomics.d_ref, self.body.arm())

    def placed(self, free_core: bool) -> "NmpcConfig":
        """This configuration with its "auto" `solver_process` and
        `rti_preparation` decided (the others kept): a worker where
        `free_core` (no perception worker takes the second core: the true
        person) and the worker has work ahead of the update (the split, or
        `compute_ahead`); the split where the worker prepares it.

        In the Diagram's process the split costs more CPU than the whole
        step (its sensitivities, ~0.5 ms a step) and gains nothing; in a
        worker it takes the linearization off the Diagram's process."""
        splittable = self.solver == "rti" and not self.compute_ahead
        process = self.solver_process
        if process == "auto":
            ahead = self.compute_ahead or (splittable and self.rti_preparation != "at_update")
            process = "worker" if free_core and ahead else "main"
        preparation = self.rti_preparation
        if preparation == "auto":
            preparation = "ahead" if process == "worker" and splittable else "at_update"
        return dataclasses.replace(self, solver_process=process, rti_preparation=preparation)

    @property
    def step(self) -> float:
        """h = T/N, the shooting interval [s]."""
        return self.horizon_time / self.horizon_steps


def guard_inflation(time_unseen, config: NmpcConfig, drift=(0.0, 0.0), v_seen=(0.0, 0.0)):
    """How much the hard guard constraint d_hr ≥ d_g + m_g grows [m] when the
    person has gone unmeasured for `time_unseen` [s] (not in the paper).

    The robot keeps the guard from two hypotheses about the unseen person,
    both relative to the filter's estimate, which has drifted by `drift`
    (horizontal, [m]) since the last accepted measurement, when the velocity
    was `v_seen` [m/s] (`HumanFilterStatus` drift_*, v_seen_*):

    - walked on: at v_seen, give or take a speed-up by at most a
      (unseen_accel) to at most v (unseen_speed) relative to it, which
      reaches g(t) = ½ a t² until t = v / a, then v² / (2a) + v (t − v/a):
      within g of v_seen t, itself ‖v_seen t − drift‖ from the estimate.
      This one is capped at unseen_max_inflation: a person out of view for
      long may be anywhere, and the robot does not flee without bound; the
      cap covers a person who walked at the robot for as long as the
      supervisor waits before it searches (`SupervisorConfig.lost_timeout`);
    - stopped: braked at a from v_seen, so ‖v_seen‖ t_b − ½ a t_b² along it,
      t_b = min(t, ‖v_seen‖ / a). The filter's coasting estimate drifts on
      after the person stops (up to ~1.5 ‖v_seen‖, `HumanFilterConfig`
      coast_*), so this distance is not capped: the guard covers a person
      who stopped, however far the estimate went.

    The inflation is the larger of the two. A person braking more gently, or
    not at all, is between them on a segment, inside the grown guard (a disc
    is convex) while the walked-on hypothesis is under its cap. While the
    estimate walks on (no coasting yet), the stopped hypothesis is within g
    and the inflation is min(g, max). +inf (never seen) and NaN give the max.

    Vectorized: `time_unseen` (K,) with `drift` (K, 2) or (2,) gives (K,)
    (`guard_inflation_nodes`); a scalar time gives a float.
    """
    t = np.asarray(time_unseen, dtype=float)
    drift = np.ascontiguousarray(np.broadcast_to(np.asarray(drift, dtype=float),
                                                 t.shape + (2,))).reshape(-1, 2)
    v_seen = np.asarray(v_seen, dtype=float)
    out = np.empty(drift.shape[0])
    for k, t_k in enumerate(t.reshape(-1)):
        out[k] = _inflation(t_k, drift[k, 0], drift[k, 1], v_seen[0], v_seen[1],
                            config.unseen_accel, config.unseen_speed,
                            config.unseen_max_inflation)
    return float(out[0]) if t.ndim == 0 else out.reshape(t.shape)


@kernel
def _inflation(t, dx, dy, vx, vy, a, v, cap):
    """`guard_inflation` of one time t [s], drift (dx, dy) [m], v_seen (vx, vy)
    [m/s], with unseen_accel a, unseen_speed v and the cap [m]."""
    if not (math.isfinite(t) and math.isfinite(dx) and math.isfinite(dy)
            and math.isfinite(vx) and math.isfinite(vy)):
        return cap
    t = max(t, 0.0)
    growth = 0.5 * a * t * t if t <= v / a else 0.5 * v * v / a + v * (t - v / a)
    walked_on = min(growth + math.hypot(vx * t - dx, vy * t - dy), cap)
    speed = math.hypot(vx, vy)
    sx = sy = 0.0
    if speed > 0.0:
        t_b = min(t, speed / a)
        along = (speed * t_b - 0.5 * a * t_b * t_b) / speed
        sx, sy = vx * along, vy * along
    return max(walked_on, math.hypot(sx - dx, sy - dy))


@kernel
def _inflation_nodes_into(t_unseen, lead, h, dx, dy, vx, vy, ex, ey, a, v, cap, out):
    """`guard_inflation_nodes` into out (N+1,): node k at s_k = t_0 +
    min(kh, t_0), t_0 = t_unseen + lead, the drift moved by (s_k − t_unseen)
    times the estimate's velocity (ex, ey)."""
    t0 = t_unseen + lead
    for k in range(out.shape[0]):
        if not math.isfinite(t0):
            out[k] = _inflation(t0, dx, dy, vx, vy, a, v, cap)
            continue
        s = t0 + min(k * h, max(t0, 0.0))
        m = s - t_unseen
        out[k] = _inflation(s, dx + m * ex, dy + m * ey, vx, vy, a, v, cap)


def guard_inflation_nodes(time_unseen: float, config: NmpcConfig, drift=(0.0, 0.0),
                          v_seen=(0.0, 0.0), v_estimate=(0.0, 0.0), lead: float = 0.0
                          ) -> np.ndarray:
    """The guard's inflation at the OCP's nodes 0..N (N+1,) [m], for a solve
    `lead` [s] after the time the person has been unmeasured `time_unseen`
    [s] for (not in the paper; `compute_ahead` solves one period ahead).

    Node k lies kh after the solve's time t_0 = time_unseen + lead. The plan
    prepares for the inflation to grow while the person stays unseen
    (`guard_inflation`): with one value over the horizon, a robot on the
    guard meets a bound at node 1 that grows faster than any command can
    follow, and the guard yields to a relaxation. The person is taken to stay
    unseen for as long again as they have been, at most to the node: node k
    has the inflation at s_k = t_0 + min(kh, t_0), held after, so a person
    between two frames (t_0 of a few ms) barely grows the plan's guard and one
    lost for a second grows it at every node. The estimate moves on by the
    OCP's constant-velocity model (5) at `v_estimate` (u_h's horizontal
    part), the drift with it.
    """
    out = np.empty(config.horizon_steps + 1)
    _inflation_nodes_into(float(time_unseen), float(lead), config.step, float(drift[0]),
                          float(drift[1]), float(v_seen[0]), float(v_seen[1]),
                          float(v_estimate[0]), float(v_estimate[1]), config.unseen_accel,
                          config.unseen_speed, config.unseen_max_inflation, out)
    return out
