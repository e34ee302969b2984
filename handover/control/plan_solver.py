"""The NMPC's solves, wherever they run: `PlanSolver` (the OCPs with and
without the object and their solvers) solves a `PlanRequest`; with
`nmpc.compute_ahead` a request is also a vector in the `Nmpc`'s Context
(`request_vector`) and bytes (`request_bytes`, `PlanSolver.request_of`), which
is what the NMPC worker (`plan_service`, on `workers.ServiceWorker`) receives."""

import collections
import dataclasses
import logging
import time
from typing import NamedTuple

import numpy as np

from handover.frames import YM_SIZE
from handover.control.ipopt import IpoptOcpSolver, IpoptSingleShootingSolver
from handover.control.ocp import OcpEvaluator, OcpParameters, SolveResult, shift_plan_by
from handover.control.rti import RtiSolver
from handover.control.weights import NmpcConfig
from handover.human import body as human_model
from handover.phases import Phase
from handover.robot.model import GtmrParams

logger = logging.getLogger(__name__)

#: The header of `compute_ahead`'s request in the discrete state, before the
#: OcpParameters' x0, u_h, reference and guard inflation at nodes 0..N [m]:
#: whether there is one (`REQUEST_*`), the time of the update that made it
#: [s], whether the robot carries the object, and the phase.
REQUEST = ("stored", "t", "carried", "phase")
REQUEST_NONE_YET, REQUEST_STORED, REQUEST_NOT_FINITE = 0.0, 1.0, 2.0

#: The `Nmpc`'s mode in its discrete state: whether its plan is a warm start
#: (0/1), the consecutive failed updates, and the RTI's `osqp_holdoff`.
MODE = collections.namedtuple("MODE", ["initialized", "failures", "osqp_holdoff"])


class PlanSetup(NamedTuple):
    """What builds the NMPC's OCPs and their solvers (`PlanSolver`); the
    arguments of `Nmpc` of the same names. Picklable: a worker builds its own."""

    params: GtmrParams
    config: NmpcConfig
    alpha_h: float
    alpha_v: float
    side: str | None
    marker_view: human_model.MarkerView | None


@dataclasses.dataclass
class PlanRequest:
    """One solve of the NMPC (`PlanSolver.plan`).

    Attributes:
        t: the time of the update that asked for it [s] (for the log).
        carried: the robot carries the object (3c).
        p: the OCP's parameters.
        initialized: the previous plan is a warm start (else a cold start).
        holdoff: the RTI's `osqp_holdoff`.
        X_prev, U_prev: the previous plan (N+1, nx), (N, n).
    """

    t: float
    carried: bool
    p: OcpParameters
    initialized: bool
    holdoff: int
    X_prev: np.ndarray
    U_prev: np.ndarray


class PlanSolver:
    """The NMPC's OCPs, with and without the object, and their solvers
    (workspace: a solve depends only on its `PlanRequest`)."""

    def __init__(self, setup: PlanSetup):
        ev = OcpEvaluator(setup.params, setup.config, setup.alpha_h, setup.alpha_v,
                          setup.side, setup.marker_view)
        #: Keyed by whether the robot carries the object.
        self.evaluators = {True: ev, False: ev.without_object()}
        self.config = setup.config
        self._rti = {carried: RtiSolver(e) for carried, e in self.evaluators.items()}
        self._ipopt = {}  # built on first use (an NLP costs memory)

    def request_of(self, request: bytes) -> PlanRequest:
        """The `PlanRequest` of `request_bytes` (a stored request)."""
        ev = self.evaluators[True]
        N, nx, n = ev.N, ev.nx, ev.nu
        values = np.frombuffer(request, dtype=float).copy()  # the parts are views of it
        head, (x0, u_h, reference, inflation, mode, X, U) = values[:len(REQUEST)], _split(
            values[len(REQUEST):], (nx, 4, (N + 1) * YM_SIZE, N + 1, len(MODE._fields),
                                    (N + 1) * nx, N * n))
        p = OcpParameters(x0, u_h, reference.reshape(N + 1, YM_SIZE),
                          Phase.from_value(head[3]), inflation)
        mode = MODE(*mode)
        return PlanRequest(float(head[1]), bool(head[2] > 0.5), p, mode.initialized > 0.5,
                           int(mode.osqp_holdoff), X.reshape(N + 1, nx), U.reshape(N, n))

    def _solve(self, kind: str, carried: bool, p: OcpParameters, X, U, holdoff: int):
        if kind == "rti":
            return self._rti[carried].solve(p, X, U, holdoff)
        solver = self._ipopt.get(carried)
        if solver is None:
            ev = self.evaluators[carried]
            solver = self._ipopt[carried] = (
                IpoptSingleShootingSolver(ev)
                if self.config.ipopt_formulation == "single_shooting" else IpoptOcpSolver(ev))
        result = solver.solve(p, X, U)
        result.osqp_holdoff = holdoff  # untouched by IPOPT
        return result

    def _cold_start(self, carried: bool, p: OcpParameters, holdoff: int) -> SolveResult:
        ev = self.evaluators[carried]
        X, U = ev.leveling_guess(p.x0, p.u_h)
        if self.config.cold_start == "ipopt":
            return self._solve("ipopt", carried, p, X, U, holdoff)
        t0 = time.perf_counter()
        result = None
        for _ in range(self.config.cold_start_iterations):
            result = self._solve("rti", carried, p, X, U, holdoff)
            holdoff = result.osqp_holdoff
            if not result.success:
                break
            # Each iteration from the simulated inputs (single shooting): from
            # a hard start the QP's linear prediction can be far off the
            # dynamics, and linearizing around it again can diverge.
            U = result.U
            X = result.X = ev.simulate(p.x0, U, p.u_h)
            if not np.all(np.isfinite(X)):
                result.success, result.status = False, "non_finite_simulation"
                break
        result.solve_time = time.perf_counter() - t0
        return result

    def plan(self, request: PlanRequest) -> SolveResult | None:
        """The request's solve: a cold start, or a warm start from the previous
        plan advanced by one control period; None when the solver raised."""
        cfg, carried, p = self.config, request.carried, request.p
        holdoff = request.holdoff
        try:
            if not request.initialized:
                return self._cold_start(carried, p, holdoff)
            X_g, U_g = shift_plan_by(request.X_prev, request.U_prev,
                                     cfg.control_period / cfg.step)
            return self._solve(cfg.solver, carried, p, X_g, U_g, holdoff)
        except (RuntimeError, ValueError, np.linalg.LinAlgError, SystemExit) as e:
            # SystemExit: pydrake raises it for a failed DRAKE_DEMAND inside a
            # solver call; a failing solver must not end the run.
            logger.warning("t = %.3f s: NMPC solve raised %s: %s", request.t,
                           type(e).__name__, e)
            return None


def request_size(nx: int, N: int) -> int:
    """The values of a request state (`request_vector`) for nx states, N nodes."""
    return len(REQUEST) + nx + 4 + (N + 1) * YM_SIZE + N + 1


def request_vector(size: int, t: float, carried: bool, p: OcpParameters | None) -> np.ndarray:
    """A request state of `size` values (`REQUEST` header, then x0, u_h, the
    reference, the guard inflation at nodes 0..N), made at time t; p None:
    the inputs were not finite (nothing to solve)."""
    vector = np.zeros(size)
    vector[:len(REQUEST)] = (REQUEST_NOT_FINITE, t, float(carried), 0.0)
    if p is not None:
        N = p.reference.shape[0] - 1
        vector[:len(REQUEST)] = (REQUEST_STORED, t, float(carried), int(p.phase))
        vector[len(REQUEST):] = np.concatenate([p.x0, p.u_h, p.reference.reshape(-1),
                                                p.inflation_at_nodes(N)])
    return vector


def _split(values: np.ndarray, sizes) -> list[np.ndarray]:
    """`values` cut into consecutive views of `sizes` (which sum to its length)."""
    parts, start = [], 0
    for size in sizes:
        parts.append(values[start:start + size])
        start += size
    if start != len(values):
        raise ValueError(f"a request of {len(values)} values, not {start}")
    return parts


def request_bytes(vector, mode, X_prev, U_prev) -> bytes:
    """A `compute_ahead` request as the bytes the NMPC worker receives (and
    that name it): the request state (`request_vector`), the mode, the
    previous plan: everything its solve depends on (`PlanSolver.request_of` reads it back)."""
    return b"".join(np.ascontiguousarray(a, dtype=float).tobytes()
                    for a in (vector, mode, X_prev, U_prev))


def plan_service(setup: PlanSetup):
    """The NMPC worker's service (`workers.ServiceWorker`): `request_bytes`
    to (its `PlanSolver.plan`, the log records the solve made as (logger,
    level, message), the solve's CPU time [s])."""
    solver = PlanSolver(setup)
    package = logging.getLogger("handover")

    def serve(request: bytes):
        records = _Records()
        level, propagate = package.level, package.propagate
        package.addHandler(records)
        package.setLevel(logging.DEBUG)  # the caller's logging filters them
        package.propagate = False
        try:
            cpu0 = time.thread_time()
            result = solver.plan(solver.request_of(request))
            return result, records.items, time.thread_time() - cpu0
        finally:
            package.removeHandler(records)
            package.setLevel(level)
            package.propagate = propagate

    return serve


class _Records(logging.Handler):
    """Keeps the records it is given as (logger, level, message)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.items = []

    def emit(self, record):
        self.items.append((record.name, record.levelno, record.getMessage()))
