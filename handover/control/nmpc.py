"""The `Nmpc` LeafSystem of Sec. III: solves the OCP (21)–(23) periodically
(`control.ocp`, by `control.rti` or `control.ipopt`, through
`control.plan_solver`, in this process or a worker) and holds u_r; the
fallbacks when a solve fails."""

import dataclasses
import logging
import time

import numpy as np
from pydrake.systems.framework import EventStatus, LeafSystem

from handover.frames import YM_SIZE
from handover.control.ocp import OcpEvaluator, OcpParameters, SolveResult, shift_plan
from handover.control import ocp_terms as ot
from handover.control.plan_solver import (MODE, REQUEST, REQUEST_NONE_YET, REQUEST_STORED,
                                          PlanRequest, PlanSetup, PlanSolver, SplitSetup,
                                          prepared_values, read_prepared, request_bytes,
                                          request_size, request_token, request_vector)
from handover.control.weights import TASKS, NmpcConfig, guard_inflation_nodes
from handover.faults import STREAM_SOLVER_FAILURE, BurstSchedule
from handover.human import body as human_model
from handover.jit import all_finite
from handover.perception.human_filter import HumanFilterStatus
from handover.phases import Phase
from handover.robot.model import GtmrParams
from handover.robot.rotors import rotor_rate_bounds, within_held_limits
from handover.utils import usable_cores
from handover.workers import ServiceWorker, SharedSlots

logger = logging.getLogger(__name__)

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
    "guard_inflation",  # the hard guard constraint's growth for an unseen person
                        # at node 0, the solve's time [m]
    "relaxation",  # status 1: the rows relaxed (`rti.RELAXATION_TIERS`), else 0
    "object_carried",  # 1: the model carried the object's weight (3c)
)
STATUS_SOLVED, STATUS_RELAXED, STATUS_SHIFTED, STATUS_HOVER = 0, 1, 2, 3

#: How long the NMPC worker and the Diagram's process wait for each other's
#: next message without sleeping [s] (`workers.ServiceWorker`'s spin_s): a
#: period's simulation and solve take ~2-4 ms each. Measured, 8 s of the true
#: person's `paper`: the worker's solve 3.05 -> 2.03 ms (median) with 5 ms.
WORKER_SPIN_S = 0.005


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
      (`frames.YM_*` per node).
    - `phase` (1): a `Phase` value; selects the weight set.
    - `object_grasped` (1, optional): 1 once the person holds the object
      (e.g. `ObjectTransfer`'s `grasped`): the model then drops the object's
      weight from (3c). Not connected: the robot carries it.
    - `human_status` (9, optional): `HumanFilter`'s status; its
      time_since_measurement (how long the person has gone unmeasured [s]),
      the estimate's drift since and the velocity then grow the hard guard
      constraint, at each node by `weights.guard_inflation_nodes` (once the
      filter is initialized). Not connected: it never grows.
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

    The solver objects (the QP or NLP, built once, one set for the robot
    with the object and one without) are workspace held by the system;
    everything a step depends on (u_r, the plan, whether the last plan is a
    warm start, the failure count, the RTI's QP-solver hold-off) lives in the
    discrete state, and the object's weight follows the `object_grasped`
    input at each update, so a Context holds the whole controller: a cloned
    Context reproduces the next steps exactly.

    With `config.compute_ahead`, each update applies the solve of the
    request the last one made (the first solves its own), then makes the
    next request: the OCP from the state predicted one period on under the
    command applied now (`NmpcConfig.compute_ahead`). The request waits in
    the discrete state too (`REQUEST`), and the solve's handling (failures,
    hover, stats) is the applying update's. With `config.solver_process`
    "worker" the request is solved in a worker process
    (`workers.ServiceWorker`, `plan_service`) during the period; the update
    takes its answer, or solves it here when the worker does not have it
    (not yet ready, or given up): the same result either way.

    With `config.rti_preparation` "ahead" (MATMPC's and acados' split of
    the RTI), each update makes the feedback (`RtiSolver.feedback`) of the
    preparation the last one asked for (in the worker with
    `solver_process` "worker", its QP read from shared memory), at this
    update's inputs, then asks for the next preparation; the same request
    state and fallbacks.

    Args:
        params: the robot (`robot.config.RobotConfig.params()`).
        config: the NMPC configuration.
        alpha_h, alpha_v: the camera's FoV angles [rad] (`camera.fov_angles`).
        side: the receiving arm (see `OcpEvaluator`).
        seed: seeds `config.inject_failures` (the scenario's random_seed).
        marker_view: the chest markers' ball (see `OcpEvaluator`).
        worker_spin_s: with `config.solver_process` "worker", how long it
            and this process wait for each other without sleeping [s]
            (`WORKER_SPIN_S`; 0 when no core is free for it, e.g. beside the
            perception worker).
    """

    def __init__(self, params: GtmrParams, config: NmpcConfig, *, alpha_h: float,
                 alpha_v: float, side: str | None = None, seed: int = 0,
                 marker_view: human_model.MarkerView | None = None,
                 worker_spin_s: float | None = None):
        super().__init__()
        # "auto" placements not decided by the scenario (`Scenario.nmpc_config`)
        # are this process's whole step.
        config = config.placed(free_core=False)
        self.setup = PlanSetup(params, config, alpha_h, alpha_v, side, marker_view)
        self._solver = PlanSolver(self.setup)
        # Keyed by whether the robot carries the object (`object_grasped`).
        self._evaluators = self._solver.evaluators
        ev = self._evaluators[True]
        self.config = config
        self._injected = BurstSchedule(config.inject_failures, seed, STREAM_SOLVER_FAILURE)
        N, n, nx = ev.N, ev.nu, ev.nx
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
        self._mode_index = self.DeclareDiscreteState(len(MODE._fields))
        self._stats_index = self.DeclareDiscreteState(len(SOLVE_STATS))
        # `compute_ahead`: the next update's solve, asked for by this one (in
        # the Context, so a clone goes on the same).
        self._request_size = request_size(nx, N)
        self._request_index = None
        self._worker = None
        self._slots = None
        update = self._update
        split = config.rti_preparation == "ahead"
        if config.compute_ahead or split:
            self._request_index = self.DeclareDiscreteState(self._request_size)
            update = self._update_split if split else self._update_ahead
            if config.solver_process == "worker":
                if usable_cores() < 2:
                    logger.info("Nmpc: %d core usable: solving in this process",
                                usable_cores())
                else:
                    service, setup = "plan_service", self.setup
                    if split:  # the preparations come back through shared memory
                        self._slots = SharedSlots(prepared_values(ev))
                        service, setup = "split_service", SplitSetup(self.setup, self._slots)
                    self._worker = ServiceWorker(
                        "NMPC worker", f"handover.control.plan_solver:{service}", setup,
                        spin_s=WORKER_SPIN_S if worker_spin_s is None else worker_spin_s)
        self._u_r_port = self.DeclareStateOutputPort("u_r", self._u_index)
        self._trajectory_port = self.DeclareStateOutputPort("predicted_trajectory",
                                                            self._X_index)
        self._inputs_port = self.DeclareStateOutputPort("predicted_inputs", self._U_index)
        self._stats_port = self.DeclareStateOutputPort("solve_stats", self._stats_index)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=config.control_period,
                                                offset_sec=0.0, update=update)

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
        """The OCP of the robot carrying the object."""
        return self._evaluators[True]

    def evaluator_for(self, object_carried: bool) -> OcpEvaluator:
        """The OCP with or without the object's weight (3c)."""
        return self._evaluators[bool(object_carried)]

    def _update(self, context, discrete_state):
        t = context.get_time()
        mode, X_prev, U_prev = self._plan_state(context)
        x_r = self._x_r_port.Eval(context)
        carried = self._object_carried(context)
        cpu0 = time.thread_time()  # process_time costs ~2 ms with many threads
        p = self._parameters(context, x_r)
        result = None
        if p is None:
            logger.warning("t = %.3f s: non-finite NMPC inputs; not solving", t)
        else:
            result = self._solver.plan(PlanRequest(t, carried, p, mode.initialized > 0.5,
                                                   int(mode.osqp_holdoff), X_prev, U_prev))
        u_r, X, U, mode, status, ok = self._outcome(t, carried, x_r, result, mode, X_prev,
                                                    U_prev)
        stats = self._solve_stats(carried, result if ok else None, result, p, status,
                                  mode.failures, cpu0)
        self._write(discrete_state, u_r, X, U, mode, stats)
        return EventStatus.Succeeded()

    def _update_ahead(self, context, discrete_state):
        """`compute_ahead`'s update at t_k: applies the solve of the request the
        update at t_k-1 made (the first update solves its own), then makes the
        request for t_k+1 (in the worker, solved from now on).

        Ordered for the worker: this update's inputs are read before its
        answer is waited for, and the next request goes out before the
        stats are made."""
        t = context.get_time()
        mode, X_prev, U_prev = self._plan_state(context)
        x_r = self._x_r_port.Eval(context)
        carried_next = self._object_carried(context)
        p_now = self._parameters(context, x_r)
        p_next = self._ahead(p_now, context)
        stored = context.get_discrete_state(self._request_index).value()
        if stored[0] == REQUEST_NONE_YET:
            stored = request_vector(self._request_size, t, carried_next, p_now)
        carried = bool(stored[2] > 0.5)
        result, planned, cpu = None, None, 0.0
        if stored[0] == REQUEST_STORED:
            request = request_bytes(stored, mode, X_prev, U_prev)
            planned = self._solver.request_of(request)
            result, cpu = self._collect(request, planned)
        else:
            logger.warning("t = %.3f s: non-finite NMPC inputs at t = %.3f s; not solving",
                           t, stored[1])
        cpu0 = time.thread_time() - cpu
        # The failure handling and its log at this update, which applies the solve.
        u_r, X, U, mode, status, ok = self._outcome(t, carried, x_r, result, mode, X_prev,
                                                    U_prev)
        vector = self._ask_ahead(t, p_next, u_r, carried_next, mode, X, U)
        p = None if planned is None else planned.p
        stats = self._solve_stats(carried, result if ok else None, result, p, status,
                                  mode.failures, cpu0)
        self._write(discrete_state, u_r, X, U, mode, stats)
        discrete_state.get_mutable_vector(self._request_index).SetFromVector(vector)
        return EventStatus.Succeeded()

    def _update_split(self, context, discrete_state):
        """`rti_preparation: ahead`'s update at t_k: the feedback of the
        preparation the update at t_k-1 asked for, at this sample's
        parameters (the whole step where there is none or it declines:
        `PlanSolver.split_step`), then the request for t_k+1's preparation
        (in the worker, prepared from now on).

        Ordered for the worker as `_update_ahead`."""
        t = context.get_time()
        mode, X_prev, U_prev = self._plan_state(context)
        x_r = self._x_r_port.Eval(context)
        carried = self._object_carried(context)
        cpu0 = time.thread_time()
        p = self._parameters(context, x_r)
        p_next = self._ahead(p, context)
        stored = context.get_discrete_state(self._request_index).value()
        result, cpu = None, 0.0
        now = PlanRequest(t, carried, p, mode.initialized > 0.5, int(mode.osqp_holdoff),
                          X_prev, U_prev)
        if p is None:
            logger.warning("t = %.3f s: non-finite NMPC inputs; not solving", t)
        elif (stored[0] == REQUEST_STORED and now.initialized
              and bool(stored[REQUEST.index("carried")] > 0.5) == carried):
            qp, cpu = self._preparation(request_bytes(stored, mode, X_prev, U_prev), carried)
            result = self._solver.split_step(qp, now)
        else:
            result = self._solver.plan(now)
        cpu0 -= cpu
        u_r, X, U, mode, status, ok = self._outcome(t, carried, x_r, result, mode, X_prev,
                                                    U_prev)
        vector = self._ask_ahead(t, p_next, u_r, carried, mode, X, U)
        stats = self._solve_stats(carried, result if ok else None, result, p, status,
                                  mode.failures, cpu0)
        self._write(discrete_state, u_r, X, U, mode, stats)
        discrete_state.get_mutable_vector(self._request_index).SetFromVector(vector)
        return EventStatus.Succeeded()

    def _ask_ahead(self, t: float, p_next, u_r, carried: bool, mode: "MODE", X, U
                   ) -> np.ndarray:
        """The request state for the next update (its solve or preparation),
        from the parameters p_next moved one period on under the command
        u_r applied now (`_predicted`; None: not finite, nothing asked), and
        sent to the worker, if it is ready, with the plan (X, U) it starts from."""
        if p_next is not None:
            p_next = self._predicted(p_next, u_r, carried)
        vector = request_vector(self._request_size, t, carried, p_next)
        if p_next is not None and self._worker is not None and self._worker.ready():
            self._worker.submit(request_bytes(vector, mode, X, U))
        return vector

    def _preparation(self, request: bytes, carried: bool):
        """The preparation of a stored request and the CPU time [s] the worker
        spent on it: the worker's, read from its slot (no copy), or made here
        (0: counted by the caller's clock) while the worker starts, after it
        was given up, or when its slot holds another request's since (a
        cloned Context asking again)."""
        if self._worker is not None and self._worker.ready():
            slot, records, cpu = self._worker.result(request)
            for name, level, message in records:
                logging.getLogger(name).log(level, "%s", message)
            if slot is None:
                return None, cpu  # nothing to prepare (here neither)
            qp = read_prepared(self._slots, slot, request_token(request),
                               self._evaluators[carried])
            if qp is not None:
                return qp, cpu
        return self._solver.prepare(request), 0.0

    def _plan_state(self, context) -> tuple["MODE", np.ndarray, np.ndarray]:
        """The mode and the previous plan (X (N+1, nx), U (N, n)) in the Context."""
        ev = self.evaluator
        mode = MODE(*context.get_discrete_state(self._mode_index).value())
        X_prev = context.get_discrete_state(self._X_index).value().reshape(ev.N + 1, ev.nx)
        U_prev = context.get_discrete_state(self._U_index).value().reshape(ev.N, ev.nu)
        return mode, X_prev, U_prev

    def _outcome(self, t: float, carried: bool, x_r, result, mode: "MODE", X_prev, U_prev):
        """What a solve (`result` at time t; None: none) makes of the NMPC's
        state: (u_r to apply, the plan X and U, the mode, the status, whether
        the plan is the solve's); the failure handling of the class docstring."""
        cfg, ev = self.config, self._evaluators[carried]
        N, n, nx = ev.N, ev.nu, ev.nx
        ok = (result is not None and result.success and all_finite(result.U)
              and all_finite(result.X))
        injected = ok and self._injected.faulty(t, int(round(t / cfg.control_period)))
        ok = ok and not injected
        holdoff = mode.osqp_holdoff if result is None else result.osqp_holdoff
        initialized, failures = mode.initialized, mode.failures
        if ok:
            failures, initialized = 0, 1.0
            X, U = result.X, result.U
            u_r = U[0]
            status = STATUS_RELAXED if result.relaxed else STATUS_SOLVED
        else:
            failures += 1
            if failures >= cfg.max_failures or initialized < 0.5:
                u_r = self._safe_hover(ev, x_r)
                # Once per hover: when it begins, or when a cold start fails.
                if failures == cfg.max_failures or (initialized < 0.5 and failures == 1):
                    logger.warning("t = %.3f s: %d failed NMPC solves: safe hover",
                                   t, int(failures))
                status = STATUS_HOVER
                initialized = 0.0  # the next solve is a cold start
                X, U = X_prev, np.zeros((N, n))
            else:
                X, U = shift_plan(X_prev, U_prev)
                u_r = U[0]
                status = STATUS_SHIFTED
                logger.info("t = %.3f s: NMPC solve failed (%s): previous plan shifted", t,
                            "injected" if injected else
                            None if result is None else result.status)
        if not all_finite(u_r):  # never output NaN
            u_r = np.zeros(n)
        u_r = self._within_rotor_limits(ev, u_r, x_r)
        if not (all_finite(X) and all_finite(U)):
            X, U = np.zeros((N + 1, nx)), np.zeros((N, n))
            initialized = 0.0
        return u_r, X, U, MODE(initialized, failures, holdoff), status, ok

    def _solve_stats(self, carried: bool, solved, result, p, status: int, failures: int,
                     cpu0: float) -> np.ndarray:
        """The `solve_stats` of an update (`_stats`) with the solve's time
        and iterations (`result`, None: no solve), finite. cpu0:
        `time.thread_time()` at the start of the update's work."""
        stats = self._stats(self._evaluators[carried], solved, p, status, failures, carried,
                            time.thread_time() - cpu0)
        if result is not None:
            stats[SOLVE_STATS.index("solve_time")] = result.solve_time
            stats[SOLVE_STATS.index("iterations")] = result.iterations
        if not all_finite(stats):
            stats = np.nan_to_num(stats, nan=0.0, posinf=1e300, neginf=-1e300)
        return stats

    def _write(self, discrete_state, u_r, X, U, mode: "MODE", stats) -> None:
        discrete_state.get_mutable_vector(self._u_index).SetFromVector(u_r)
        discrete_state.get_mutable_vector(self._X_index).SetFromVector(X.reshape(-1))
        discrete_state.get_mutable_vector(self._U_index).SetFromVector(U.reshape(-1))
        discrete_state.get_mutable_vector(self._mode_index).SetFromVector(mode)
        discrete_state.get_mutable_vector(self._stats_index).SetFromVector(stats)

    # -- compute_ahead's request, in the Context ------------------------------
    def _collect(self, request: bytes, planned: PlanRequest
                 ) -> tuple[SolveResult | None, float]:
        """The request's solve and its CPU time [s]: the worker's when it has
        the request, else solved here (the same result); `planned` is the
        request read back (`PlanSolver.request_of`)."""
        if self._worker is not None and self._worker.has(request):
            result, records, cpu = self._worker.result(request)
            for name, level, message in records:
                logging.getLogger(name).log(level, "%s", message)
            return result, cpu
        cpu0 = time.thread_time()
        result = self._solver.plan(planned)
        return result, time.thread_time() - cpu0

    # -- the worker -------------------------------------------------------------
    @property
    def rti_preparation(self) -> str:
        """"ahead" (the RTI split) or "at_update" (`NmpcConfig.rti_preparation`,
        "auto" decided)."""
        return self.config.rti_preparation

    @property
    def solver_process(self) -> str:
        """Where the solves run: "worker" (`NmpcConfig.solver_process`, while
        the worker runs) or "main"."""
        return "worker" if self._worker is not None and self._worker.in_worker else "main"

    def start(self) -> None:
        """Starts the worker, if any, and waits until it is ready (else the
        first update starts it, and solves here until it is)."""
        if self._worker is not None:
            self._worker.start()

    def cpu_seconds(self) -> float:
        """CPU seconds the solves spent in the worker process (0 without one),
        as it last reported."""
        return self._worker.cpu_seconds() if self._worker is not None else 0.0

    def close(self) -> None:
        """Stops the worker, if any (also at exit)."""
        if self._worker is not None:
            self._worker.close()
        if self._slots is not None:
            self._slots.close()

    def _predicted(self, p: OcpParameters, u_r: np.ndarray, carried: bool) -> OcpParameters:
        """p with x0 moved one control period by the OCP's model (the RK4
        map (23c), the person by u_h) under the command u_r (`compute_ahead`);
        p itself if that is not finite."""
        x1 = ot.rk4_step(p.x0, u_r, p.u_h, self.config.control_period,
                         self._evaluators[carried].params, True, False)
        return dataclasses.replace(p, x0=x1) if all_finite(x1) else p

    def _object_carried(self, context) -> bool:
        """Whether the model carries the object, from `object_grasped` (carried
        when it is not connected)."""
        if not self._grasped_port.HasValue(context):
            return True
        grasped = self._grasped_port.Eval(context)[0]
        return not (np.isfinite(grasped) and grasped > 0.5)

    def _parameters(self, context, x_r: np.ndarray) -> OcpParameters | None:
        """This update's OCP parameters from the inputs (`_ahead`: for a
        solve one period from now); None if any input is not finite."""
        N = self.config.horizon_steps
        x0 = np.concatenate([x_r, self._x_h_port.Eval(context)])
        u_h = self._u_h_port.Eval(context)
        reference = self._reference_port.Eval(context).reshape(N + 1, YM_SIZE)
        if not (all_finite(x0) and all_finite(u_h) and all_finite(reference)):
            return None
        try:
            phase = Phase.from_value(self._phase_port.Eval(context)[0])
        except ValueError as e:
            logger.warning("%s; using APPROACH weights", e)
            phase = Phase.APPROACH
        return OcpParameters(x0, u_h, reference, phase, self._inflation(context, u_h, 0.0))

    def _inflation(self, context, u_h: np.ndarray, lead: float):
        """The guard's inflation at the nodes for a solve `lead` [s] from now
        (`weights.guard_inflation_nodes`), or 0: no `human_status`, or the
        filter not yet initialized (before its first measurement its
        estimate is its zero, no sighting a person could have walked on from)."""
        status = (HumanFilterStatus(self._unseen_port.Eval(context))
                  if self._unseen_port.HasValue(context) else None)
        if status is None or status.initialized <= 0.5:
            return 0.0
        return guard_inflation_nodes(
            float(status.time_since_measurement), self.config,
            (status.drift_x, status.drift_y), (status.v_seen_x, status.v_seen_y), u_h[:2],
            lead)

    def _ahead(self, p: OcpParameters | None, context) -> OcpParameters | None:
        """p with the guard's inflation for a solve one control period from
        now (what `_parameters` with that lead gives, its inputs read once)."""
        if p is None:
            return None
        return dataclasses.replace(p, guard_inflation=self._inflation(
            context, p.u_h, self.config.control_period))

    def _safe_hover(self, ev: OcpEvaluator, x_r: np.ndarray) -> np.ndarray:
        """γ̇ = clip(hover_gain (γ_level − γ), (23f)): levels the robot and stops
        its rotation through the rotors (open-loop hover thrust lets a robot
        that is tilted and turning when planning fails fall over)."""
        if np.all(np.isfinite(x_r)):
            gamma, target = x_r[ev.layout.gamma], ev.level_gamma(x_r)
        else:
            gamma = target = ev.gamma_hover
        return np.clip(self.config.hover_gain * (target - gamma),
                       *rotor_rate_bounds(gamma, ev.params))

    def _stats(self, ev: OcpEvaluator, solved: SolveResult | None, p, status: int,
               failures: int, carried: bool, cpu_time: float) -> np.ndarray:
        """The `solve_stats` vector; the cost and margin columns from `solved`,
        the plan applied (None: a fallback was applied)."""
        stats = np.zeros(len(SOLVE_STATS))
        col = SOLVE_STATS.index
        stats[col("cpu_time")] = cpu_time
        stats[col("success")] = float(solved is not None)
        stats[col("status")] = status
        stats[col("failures")] = failures
        stats[col("object_carried")] = float(carried)
        if p is not None:
            stats[col("phase")] = int(p.phase)
            stats[col("guard_inflation")] = p.inflation_at_nodes(ev.N)[0]
        if solved is not None:
            stats[col("cost")] = solved.cost
            stats[col("relaxation")] = solved.relaxation
            for task in TASKS:
                stats[col(f"cost_{task}")] = solved.cost_terms.get(task, 0.0)
            margin = solved.min_margin
            if not np.isfinite(margin):
                c, _ = ev.state_constraints(solved.X[1:], ev.receiving_arm(p.x0), False)
                m = c - ev.state_lower_bounds(p)
                margin = float(np.min(m[np.isfinite(m)]))
            stats[col("min_constraint_margin")] = margin
        return stats

    def _within_rotor_limits(self, ev: OcpEvaluator, u_r: np.ndarray, x_r: np.ndarray
                             ) -> np.ndarray:
        """u_r projected onto (23f) and (23e) all through its hold of one
        control period, from the γ in x_r.

        The QP meets its bounds only to its tolerance (~1e-4 in u), the plan's
        γ is a linear prediction, and (23f) binds at the nodes while a held
        command moves γ, and with it the bounds (20b): this final clip keeps
        the true rotors inside [γ̇_min(γ), γ̇_max(γ)] and [γ_min, γ_max] over
        the hold (`robot.rotors.held_rotor_rate_bounds`; the plant's clamp is
        for commands that ask for more, not for the controller to rely on).
        Where the two intervals do not meet (γ already outside, e.g. a bad
        estimate), (23f) wins. Without a finite γ, the rate bounds at γ_min
        (the narrowest).
        """
        gamma = x_r[ev.layout.gamma] if all_finite(x_r) else None
        return within_held_limits(u_r, gamma, self.config.control_period, ev.params)
