"""The NMPC's solves, wherever they run: `PlanSolver` (the OCPs with and
without the object and their solvers) solves a `PlanRequest`; with
`nmpc.compute_ahead` a request is also a vector in the `Nmpc`'s Context
(`request_vector`) and bytes (`request_bytes`, `PlanSolver.request_of`), which
is what the NMPC worker (`plan_service`, on `workers.ServiceWorker`) receives.
With `nmpc.rti_preparation: ahead` the same request asks for the RTI's
preparation (`PlanSolver.prepare`; in the worker, `split_service`, written
to shared memory: `write_prepared`, `read_prepared`), and the update makes
the feedback from it (`PlanSolver.split_step`)."""

import collections
import dataclasses
import hashlib
import logging
import time
from typing import NamedTuple

import numpy as np

from handover.frames import YM_SIZE
from handover.control.ipopt import IpoptOcpSolver, IpoptSingleShootingSolver
from handover.control.ocp import NC, NY, OcpEvaluator, OcpParameters, SolveResult, shift_plan_by
from handover.control.rti import RtiQp, RtiSolver
from handover.control.weights import NmpcConfig
from handover.human import body as human_model
from handover.phases import Phase
from handover.robot.model import GtmrParams
from handover.workers import SharedSlots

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
        self._prepared = collections.OrderedDict()  # `prepare`'s QPs by request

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

    #: Preparations kept for the feedback that asks for them (`split_step`).
    KEPT_PREPARATIONS = 4

    def prepare(self, request: bytes):
        """The RTI's preparation (`RtiSolver.prepare`) of a stored request
        (`request_bytes`: the parameters predicted for the coming sample and
        the plan of the update that made it), kept for `split_step`; None
        when there is nothing to prepare (a cold start is due, or it raised)."""
        if request in self._prepared:
            return self._prepared[request]
        planned = self.request_of(request)
        qp = None
        if planned.initialized:
            cfg = self.config
            X_g, U_g = shift_plan_by(planned.X_prev, planned.U_prev,
                                     cfg.control_period / cfg.step)
            try:
                qp = self._rti[planned.carried].prepare(planned.p, X_g, U_g)
            except (RuntimeError, ValueError, np.linalg.LinAlgError) as e:
                logger.warning("t = %.3f s: the RTI's preparation raised %s: %s", planned.t,
                               type(e).__name__, e)
        self._prepared[request] = qp
        while len(self._prepared) > self.KEPT_PREPARATIONS:
            self._prepared.popitem(last=False)
        return qp

    def split_step(self, qp, request: PlanRequest) -> SolveResult | None:
        """The update's solve with the RTI split: the feedback of the
        preparation `qp` (`prepare`'s, or read from the worker's slot) at
        the request's parameters, or the whole step (`plan`) where it
        declines (its phase, receiving arm or reference hemisphere is not
        the sample's; nothing prepared) or raises."""
        result = None
        try:
            result = self._rti[request.carried].feedback(qp, request.p, request.holdoff)
        except (RuntimeError, ValueError, np.linalg.LinAlgError, SystemExit) as e:
            logger.warning("t = %.3f s: the RTI's feedback raised %s: %s", request.t,
                           type(e).__name__, e)
        return result if result is not None else self.plan(request)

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
        return _logged(package, lambda: solver.plan(solver.request_of(request)))

    return serve


class SplitSetup(NamedTuple):
    """The NMPC worker's setup with `rti_preparation: ahead`: the OCPs' and
    the slots the preparations are written to (`write_prepared`)."""

    plan: PlanSetup
    slots: SharedSlots


def split_service(setup: SplitSetup):
    """The NMPC worker's service with `rti_preparation: ahead`: a stored
    request (`request_bytes`) to its preparation (`PlanSolver.prepare`)
    written to the next of the shared slots (`write_prepared`), replied as
    (the slot's index, or None when there is nothing to prepare; the log
    records; the CPU time [s]). The feedback runs in the Diagram's process."""
    solver = PlanSolver(setup.plan)
    package = logging.getLogger("handover")
    written = [0]

    def prepare(request: bytes):
        qp = solver.prepare(request)
        if qp is None:
            return None
        slot = written[0] % setup.slots.slots
        written[0] += 1
        write_prepared(setup.slots, slot, qp, request_token(request))
        return slot

    def serve(request: bytes):
        return _logged(package, lambda: prepare(request))

    return serve


def request_token(request: bytes) -> float:
    """A number naming a request (48 bits of its hash: exact in a float),
    which a slot holds with the preparation written for it."""
    return float(int.from_bytes(hashlib.blake2b(request, digest_size=6).digest(), "little"))


def prepared_layout(N: int, n: int, nx: int, lead: int
                    ) -> list[tuple[str, tuple[int, ...]]]:
    """The fields of a `rti.RtiQp` from `RtiSolver.prepare` in a slot, and
    their shapes, for N nodes, n inputs, nx states and `lead` parameters θ
    (`OcpEvaluator.n_theta`); each starts on a 64-byte boundary."""
    K, nz = N + 1, N * n
    R, rows = K * NY, N * (NC + 2 * n)
    return [("token", (1,)), ("x0", (nx,)), ("u_h", (4,)), ("reference", (K, YM_SIZE)),
            ("inflation", (K,)), ("phase", (1,)), ("right_arm", (1,)), ("su", (1,)),
            ("factored", (1,)), ("X_bar", (K, nx)), ("U_bar", (N, n)),
            ("x_affine", (K, nx)), ("G", (K, nx, nz)), ("Q", (nz, nz)), ("b", (nz,)),
            ("c0", (R,)), ("r0", (R,)), ("M", (R, nz)), ("v0", (rows,)),
            ("A_all", (rows, nz)), ("M_theta", (R, lead)), ("A_theta", (rows, lead)),
            ("Theta", (K, nx, lead)), ("sw", (NY,)), ("y_q", (K, 4)), ("signs", (K,)),
            ("safety_by_guard", (K,)), ("Q_factor", (nz, nz))]


def _slot_fields(slots: SharedSlots, index: int, dims: tuple[int, int, int, int]
                 ) -> dict[str, np.ndarray]:
    """Views of slot `index` by `prepared_layout(*dims)`, made once (kept in
    `slots.views`: a slot is read at every update)."""
    fields = slots.views.get((index, dims))
    if fields is None:
        slot, fields, start = slots.slot(index), {}, 0
        for name, shape in prepared_layout(*dims):
            size = int(np.prod(shape))
            fields[name] = slot[start:start + size].reshape(shape)
            start += -(-size // 8) * 8
        slots.views[(index, dims)] = fields
    return fields


def prepared_values(ev: OcpEvaluator) -> int:
    """The floats a slot needs for the preparations of the OCP `ev`."""
    return sum(-(-int(np.prod(shape)) // 8) * 8
               for _, shape in prepared_layout(*_dims(ev)))


def _dims(ev: OcpEvaluator) -> tuple[int, int, int, int]:
    """`prepared_layout`'s dimensions for the OCP `ev`."""
    return ev.N, ev.nu, ev.nx, ev.n_theta


def write_prepared(slots: SharedSlots, index: int, qp: RtiQp, token: float) -> None:
    """Writes a prepared `RtiQp` into slot `index`, its token last (a reader
    that finds another token finds another request's preparation)."""
    fields = _slot_fields(slots, index, (*qp.U_bar.shape, *qp.Theta.shape[1:]))
    fields["token"][0] = np.nan
    p = qp.p
    fields["x0"][:], fields["u_h"][:], fields["reference"][:] = p.x0, p.u_h, p.reference
    fields["inflation"][:] = p.inflation_at_nodes(len(p.reference) - 1)
    fields["phase"][0] = int(p.phase)
    fields["right_arm"][0] = float(qp.receiving.side == "right")
    fields["su"][0] = qp.su
    fields["factored"][0] = float(qp.Q_factor is not None)
    for name in ("X_bar", "U_bar", "x_affine", "G", "Q", "b", "c0", "r0", "M", "v0", "A_all",
                 "M_theta", "A_theta", "Theta", "sw", "y_q", "signs", "safety_by_guard"):
        fields[name][...] = getattr(qp, name)
    if qp.Q_factor is not None:
        fields["Q_factor"][...] = qp.Q_factor
    fields["token"][0] = token


def read_prepared(slots: SharedSlots, index: int, token: float, ev: OcpEvaluator
                  ) -> RtiQp | None:
    """The `RtiQp` slot `index` holds, as views of it; None if its token is
    not `token` (the slot was written again since)."""
    fields = _slot_fields(slots, index, _dims(ev))
    if fields["token"][0] != token:
        return None
    p = OcpParameters(fields["x0"], fields["u_h"], fields["reference"],
                      Phase.from_value(fields["phase"][0]), fields["inflation"])
    side = "right" if fields["right_arm"][0] > 0.5 else "left"
    qp = RtiQp(p, ev.arm_for(side), fields["X_bar"], fields["U_bar"],
               fields["U_bar"].reshape(-1), fields["x_affine"], fields["G"], fields["Q"],
               fields["b"], fields["c0"], fields["r0"], fields["M"], float(fields["su"][0]),
               fields["v0"], fields["A_all"], fields["M_theta"], fields["A_theta"],
               fields["Theta"], fields["sw"], fields["y_q"], fields["signs"],
               fields["safety_by_guard"])
    if fields["factored"][0] > 0.5:
        qp.Q_factor = fields["Q_factor"]
    return qp


def _logged(package, work):
    """(work(), the log records it made as (logger, level, message), its CPU
    time [s]): a worker's reply."""
    records = _Records()
    level, propagate = package.level, package.propagate
    package.addHandler(records)
    package.setLevel(logging.DEBUG)  # the caller's logging filters them
    package.propagate = False
    try:
        cpu0 = time.thread_time()
        result = work()
        return result, records.items, time.thread_time() - cpu0
    finally:
        package.removeHandler(records)
        package.setLevel(level)
        package.propagate = propagate


class _Records(logging.Handler):
    """Keeps the records it is given as (logger, level, message)."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.items = []

    def emit(self, record):
        self.items.append((record.name, record.levelno, record.getMessage()))
