"""The real-time iteration (RTI) of the OCP: one Gauss–Newton SQP step per
control sample, as a condensed QP solved by DAQP, or Drake's OSQP or Clarabel."""

import copy
import dataclasses
import logging
import math
import time

import daqp
import numpy as np
from pydrake.solvers import ClarabelSolver, MathematicalProgram, OsqpSolver, SolverOptions

from handover import frames
from handover.control import ocp_terms as ot
from handover.control.ocp import (C_DHO, C_ENV, C_FOV, C_HO, C_MFOV, NC, NY, Y_S,
                                  OcpEvaluator, OcpParameters, SolveResult, task_costs)
from handover.human import arm as human_arm
from handover.jit import all_finite, all_within, cholesky_solve_into, kernel
from handover.phases import Phase

logger = logging.getLogger(__name__)

#: What an infeasible RTI QP relaxes, in order (`SolveResult.relaxation`):
#: 1 the FoV rows (the trunk's and the chest markers') to what Δu = 0 keeps,
#: 2 the FoV rows dropped (backing away from a person who walks at the robot
#: needs a pitch that tier 1 forbids), 3 also the flight envelope, 4 also the
#: arm's domain rows (c_ho (23g), d_ho), 5 every row (the guard and the rotor
#: bounds included) to what Δu = 0 keeps. The guard yields only in the last.
RELAXATION_TIERS = ("none", "fov", "fov_dropped", "envelope", "arm", "all")
#: Relaxed bounds sit this far past their values at Δu = 0, so that Δu = 0 is
#: strictly inside them (on them, with many rows, Clarabel stopped on a
#: numerical error in the last tier and the robot hovered into the person).
RELAXATION_SLACK = 1e-6
#: DAQP's exit flag for a QP it proves infeasible (its documented EXIT_INFEASIBLE).
DAQP_INFEASIBLE = -1


@dataclasses.dataclass
class RtiQp:
    """The condensed QP of one RTI step (`RtiSolver._assemble`), over U = Ū + ΔU:
    min ½ Uᵀ Q U + bᵀ U s.t. the γ̇ box and the rows v0 + A_all ΔU within
    `OcpEvaluator.node_bounds`; the plan X = x_affine + G ΔU and the
    residuals r0 + M ΔU (flat over nodes × NY).

    From `RtiSolver.prepare` also the sensitivities to θ = (x0, u_h) (nx +
    4): r0 by M_theta, the rows by A_theta, the states by Theta (N+1, nx,
    nx + 4), and what `feedback` checks the new reference against: √W (sw),
    the linearization's relative quaternions y_q (N+1, 4) and the signs
    chosen for the reference's (signs, (N+1,)); and ∂y_s/∂d_g at the nodes
    (safety_by_guard, (N+1,)) for a change of the guard's inflation. Always
    Q's lower Cholesky factor (Q_factor; None if Q is not positive definite).
    """

    p: OcpParameters
    receiving: human_arm.ReceivingArm
    X_bar: np.ndarray
    U_bar: np.ndarray
    u_bar: np.ndarray
    x_affine: np.ndarray
    G: np.ndarray
    Q: np.ndarray
    b: np.ndarray
    c0: np.ndarray
    r0: np.ndarray
    M: np.ndarray
    su: float
    v0: np.ndarray
    A_all: np.ndarray
    M_theta: np.ndarray | None = None
    A_theta: np.ndarray | None = None
    Theta: np.ndarray | None = None
    sw: np.ndarray | None = None
    y_q: np.ndarray | None = None
    signs: np.ndarray | None = None
    safety_by_guard: np.ndarray | None = None
    Q_factor: np.ndarray | None = None


class RtiSolver:
    """Real-time iteration: one Gauss–Newton SQP step per call, as a condensed QP.

    Linearization (multiple-shooting RTI, the scheme of the paper's
    MATMPC/acados): around a guess (X̄, Ū) (the previous plan shifted, with
    X̄_0 the measurement), the N RK4 steps and their Jacobians are evaluated
    in one batched call, giving Δx_k+1 = A_k Δx_k + B_k Δu_k + d_k with
    d_k = F(x̄_k, ū_k) − x̄_k+1 and Δx_0 = 0. Condensing eliminates the
    states, Δx_k = g_k + G_k Δu, so the QP is over the N·n inputs only (80
    for N = 20 and a quadrotor): one dense quadratic cost (the Gauss–Newton
    Hessian 2(MᵀM + w_u I), M = ∂r/∂u through G: the cost is least squares,
    so no second derivatives), one dense linear constraint (per block k =
    0..N−1 the NC = 18 state-constraint rows and the n γ rows (23e) of node
    k+1, and the n rotor-rate rows (23f) of u_k, which depend on γ_k
    (`OcpEvaluator.rotor_rate_rows`), all linearized), and the γ̇ box at full
    thrust, the widest (23f) allows. The program is built once; each step updates the three
    bindings' coefficients and gives the shifted previous inputs as the
    initial guess (OSQP warm-starts from it; Clarabel ignores it).

    A step whose unconstrained minimizer meets every row and the box (most
    of them while tracking: no row is active) is solved by that one linear
    solve (`_unconstrained`, from Q's Cholesky factor), exactly the QP's
    solution, and no QP solver runs.

    `solve` is the whole step; `prepare` and `feedback` split it as MATMPC
    and acados do (`NmpcConfig.rti_preparation`): the same QP (`RtiQp`),
    linearized one period ahead and moved to the sample's parameters.

    With DAQP (`NmpcConfig.qp_solver`, the default) the QP's matrices go to
    DAQP directly, every row and the box, started from the active set of the
    shifted plan; the MathematicalProgram then serves Clarabel, which solves
    what DAQP fails on other than a proof of infeasibility.

    With OSQP, rows that cannot be active are dropped before each solve
    (`_necessary_rows`; OSQP's setup grows with every dense row), and the
    dropped rows are checked at the solution: those it violates are added and
    the QP solved again (`_solve_rows`), so the solution is the full QP's.

    When OSQP fails (its ADMM stalls at max_iter on some ill-conditioned
    steps, mostly with the ergonomic terms on, or the QP is infeasible) the
    same QP goes to Clarabel, and Clarabel goes first for the next
    `OSQP_HOLDOFF_STEPS` steps: that count is solver state, passed in and
    returned (`SolveResult.osqp_holdoff`), so the caller's Context holds it.
    An infeasible QP (a linearized constraint cannot be met, e.g. the
    measurement is already outside the FoV) is solved again with rows relaxed
    to their values at Δu = 0 or dropped, tier by tier (`RELAXATION_TIERS`);
    the last tier relaxes every row and is feasible by construction, and the
    guard yields only there, so the robot never gives up the guard to keep
    the person in view.

    The returned X is the QP's linear prediction X̄ + g + G Δu, on which the
    linearized constraints hold; the next step relinearizes around it.

    Args:
        evaluator: the OCP's functions.
    """

    #: Measured on 34 s of `paper` with the true person: 50 steps gave 8.5 ms
    #: a step on average (6 stalls, 885 Clarabel QPs), 10 gave 7.4 ms (12
    #: stalls, 438), 0 gave 7.6 ms (101 stalls): the stalls come in short runs.
    OSQP_HOLDOFF_STEPS = 10
    #: More rows than this left by the ellipsoid test: start from the likely
    #: active ones (`_necessary_rows`).
    MAX_SCREENED_ROWS = 40
    #: Rounds of constraint generation before the QP takes every row (`_solve_rows`).
    MAX_ROW_ROUNDS = 6
    #: DAQP's active-set changes before it gives up (each adds or removes one row).
    DAQP_ITER_LIMIT = 2000
    #: A row this close to a bound [its units] at the unconstrained minimizer
    #: or the warm start goes into DAQP's first QP (`_solve_daqp`). On 300
    #: constrained QPs of `paper` with the RTI split: ~16 of ~420 rows, one
    #: round, and DAQP's solution bit for bit the same as with every row, for
    #: any margin in [0, 0.1] (0 needed up to 4 rounds).
    DAQP_SCREEN_MARGIN = 1e-3
    #: DAQP's own primal feasibility tolerance (its default `primal_tol`):
    #: a dropped row violated by more goes into the next round.
    DAQP_PRIMAL_TOL = 1e-6

    def __init__(self, evaluator: OcpEvaluator):
        self.ev = evaluator
        cfg = evaluator.config
        N, n = evaluator.N, evaluator.nu
        self.nz = N * n
        self._diagonal = np.diag_indices(self.nz)
        self.block = NC + 2 * n  # rows per block, `OcpEvaluator.node_bounds`
        self.n_rows = N * self.block
        # The rows `solve` relaxes when the QP is infeasible, tier by tier
        # (`RELAXATION_TIERS`; each a pair of masks over the n_rows rows: the
        # rows relaxed to their values at Δu = 0, and the rows dropped).
        tiers = len(RELAXATION_TIERS) - 1
        relaxed = np.zeros((tiers, self.block), dtype=bool)
        dropped = np.zeros((tiers, self.block), dtype=bool)
        relaxed[0, C_FOV] = relaxed[0, C_MFOV] = True
        dropped[1:, C_FOV] = dropped[1:, C_MFOV] = True
        relaxed[2:, C_ENV] = True
        relaxed[3:, C_HO] = relaxed[3:, C_DHO] = True
        relaxed[-1] = ~dropped[-1]  # "all"
        self._relaxation_groups = [(np.tile(r, N), np.tile(d, N))
                                   for r, d in zip(relaxed, dropped)]
        self.prog = MathematicalProgram()
        self.u_vars = self.prog.NewContinuousVariables(self.nz, "u")
        self.cost = self.prog.AddQuadraticCost(np.eye(self.nz), np.zeros(self.nz),
                                               self.u_vars, is_convex=True)
        self._cost_coefficients = None  # (Q, b, c) of this step, until `_solve_qp` sets them
        self.constraint = self.prog.AddLinearConstraint(
            np.zeros((self.n_rows, self.nz)), np.full(self.n_rows, -np.inf),
            np.full(self.n_rows, np.inf), self.u_vars)
        prm = evaluator.params
        self.u_lb = np.tile(prm.gamma_dot_min, N)
        self.u_ub = np.tile(prm.gamma_dot_max, N)
        self.box = self.prog.AddBoundingBoxConstraint(self.u_lb, self.u_ub, self.u_vars)
        self.options = SolverOptions()
        tol = cfg.qp_tolerance
        self._daqp = cfg.qp_solver == "daqp"
        if cfg.qp_solver in ("osqp", "daqp"):
            self.solver = OsqpSolver()
            sid = self.solver.solver_id()
            for k, v in (("eps_abs", tol), ("eps_rel", tol), ("max_iter", 1000), ("polishing", 0),
                         ("verbose", 0), ("adaptive_rho_interval", 25)):
                self.options.SetOption(sid, k, v)
        self.fallback_solver = ClarabelSolver()
        self.fallback_options = SolverOptions()
        sid = self.fallback_solver.solver_id()
        for k, v in (("tol_gap_abs", tol), ("tol_gap_rel", tol), ("tol_feas", tol),
                     ("max_iter", 100), ("verbose", False)):
            self.fallback_options.SetOption(sid, k, v)
        if cfg.qp_solver == "clarabel":
            self.solver, self.options = self.fallback_solver, self.fallback_options

    def solve(self, p: OcpParameters, X_guess: np.ndarray, U_guess: np.ndarray,
              osqp_holdoff: int = 0) -> SolveResult:
        """One RTI step from the guess (X̄, Ū); returns the new plan.

        `osqp_holdoff`: steps left in which Clarabel goes first (the previous
        step's `SolveResult.osqp_holdoff`; 0 for a first step)."""
        t0 = time.perf_counter()
        qp = self._assemble(p, X_guess, U_guess)
        if isinstance(qp, SolveResult):
            qp.solve_time, qp.osqp_holdoff = time.perf_counter() - t0, osqp_holdoff
            return qp
        return self._finish(qp, p, osqp_holdoff, t0)

    def prepare(self, p: OcpParameters, X_guess: np.ndarray, U_guess: np.ndarray
                ) -> "RtiQp | None":
        """The RTI's preparation phase (as MATMPC and acados split a step):
        the condensed QP around the guess with X̄_0 = p.x0, a prediction of
        the state at the coming sample, and its sensitivities to x0 and u_h,
        so that `feedback` embeds the measurement when it comes. None if
        the linearization is not finite (the feedback then declines)."""
        qp = self._assemble(p, X_guess, U_guess, sensitivities=True)
        return None if isinstance(qp, SolveResult) else qp

    def feedback(self, qp: "RtiQp | None", p: OcpParameters, osqp_holdoff: int = 0,
                 moved_qp: bool = False) -> "SolveResult | RtiQp | None":
        """The RTI's feedback phase: the QP `prepare` made, moved to the
        parameters p of this sample (x0, u_h and the motion reference enter it
        linearly: r0 + M_θ Δθ − √W Δy_m^r, rows v0 + A_θ Δθ, plan offset
        x̄ + g + Θ Δθ, Δθ = (Δx0, Δu_h)), then solved as `solve` solves its
        QP (`moved_qp`: the moved `RtiQp` instead, for tests). Those vectors
        are the ones `solve` makes at p to O(|Δθ|²) (exactly for a move of
        the person or the reference); the Jacobians (M, Q, the rows' A) stay
        the preparation's: node 0 linearized at x̂0, the velocity rows' at
        û_h, as every RTI split (MATMPC's, acados') keeps them.

        The guard's inflation enters the barrier's residuals by ∂y_s/∂d_g
        and the rows' bounds exactly (they are p's).

        Returns None (the caller takes the full `solve`) when p is not a
        move of the prepared parameters: another phase or receiving arm, or
        a reference quaternion whose sign choice flips."""
        t0 = time.perf_counter()
        if qp is None:
            return None
        q, N = qp.p, self.ev.N
        if (Phase(p.phase) != Phase(q.phase)
                or self.ev.receiving_arm(p.x0).side != qp.receiving.side):
            return None
        d_theta = np.concatenate([p.x0 - q.x0, p.u_h - q.u_h])
        d_inflation = p.inflation_at_nodes(N) - q.inflation_at_nodes(N)
        d_r = np.empty_like(qp.r0)
        reference = np.ascontiguousarray(p.reference, dtype=float)
        if not (all_finite(d_theta) and all_finite(reference) and all_finite(d_inflation)
                and _moved_residuals_into(qp.r0, qp.M_theta, d_theta, qp.sw, reference,
                                          qp.p.reference, qp.y_q, qp.signs,
                                          qp.safety_by_guard, d_inflation, d_r)):
            return None
        moved = copy.copy(qp)  # dataclasses.replace, without its ~40 µs
        moved.r0, moved.c0, moved.b = qp.r0 + d_r, qp.c0 + d_r, qp.b + 2.0 * (qp.M.T @ d_r)
        moved.v0 = qp.v0 + qp.A_theta @ d_theta
        moved.x_affine = qp.x_affine + (qp.Theta @ d_theta)
        if moved_qp:
            return moved
        return self._finish(moved, p, osqp_holdoff, t0)

    def _assemble(self, p: OcpParameters, X_guess: np.ndarray, U_guess: np.ndarray,
                  sensitivities: bool = False) -> "RtiQp | SolveResult":
        """The condensed QP of one step around the guess (`RtiQp`), or the
        failed `SolveResult` of a linearization that is not finite."""
        ev = self.ev
        N, n = ev.N, ev.nu
        receiving = ev.receiving_arm(p.x0)
        # np.clip's own arithmetic, without its ~10 µs of dispatch.
        U_bar = np.minimum(np.maximum(U_guess, ev.params.gamma_dot_min),
                           ev.params.gamma_dot_max)
        lead = ev.n_theta if sensitivities else 0
        # A linearization point far off the dynamics (a diverged guess) can
        # overflow; that is checked below, before anything reaches Drake.
        with np.errstate(over="ignore", invalid="ignore"):
            X_bar, g, G = ev.condense(p.x0, X_guess, U_bar, p.u_h, sensitivities)
            u_bar = U_bar.reshape(-1)

            # Cost: r(ΔU) = r0 + M ΔU over all nodes, in U = Ū + ΔU.
            r_y, J_y, _, su = ev.residuals(X_bar, U_bar, p, receiving)
            M, r0 = ev.condensed_residuals(J_y, r_y, G, g)
            M, r0 = M.reshape(-1, lead + self.nz), r0.reshape(-1)
            M_theta = None
            if sensitivities:
                M_theta = M[:, :lead] + ev.residuals_by_u_h(X_bar, p.phase, lead)
                M = np.ascontiguousarray(M[:, lead:])
            c0 = r0 - M @ u_bar
            Q = M.T @ M
            Q[self._diagonal] += su * su
            Q *= 2.0
            b = 2.0 * (M.T @ c0)

            # Blocks k = 0..N−1: [c(x_k+1) (NC), γ_k+1 (n), r_k (n)] linearized.
            v0, A_all = ev.condensed_rows(X_bar, U_bar, G, g, receiving)
            v0, A_all = v0.reshape(-1), A_all.reshape(self.n_rows, lead + self.nz)
        A_theta = Theta = None
        if sensitivities:
            A_theta, A_all = A_all[:, :lead], np.ascontiguousarray(A_all[:, lead:])
            Theta, G = G[:, :, :lead], np.ascontiguousarray(G[:, :, lead:])
        # Drake's UpdateCoefficients demands finite matrices, and a failed
        # DRAKE_DEMAND is a SystemExit in Python: it would end the run.
        if not (all_finite(Q) and all_finite(b) and all_finite(c0) and all_finite(A_all)
                and all_finite(v0) and (not sensitivities or (
                    all_finite(M_theta) and all_finite(A_theta) and all_finite(Theta)))):
            return SolveResult(False, "non_finite_linearization", 0, X_bar, U_bar, np.nan,
                               {}, 0.0)
        qp = RtiQp(p, receiving, X_bar, U_bar, u_bar, X_bar + g, G, Q, b, c0, r0, M, su,
                   v0, A_all)
        try:
            qp.Q_factor = np.linalg.cholesky(Q)
        except np.linalg.LinAlgError:  # no input weight: `_unconstrained` tries LU
            pass
        if sensitivities:
            qp.M_theta, qp.A_theta, qp.Theta = M_theta, A_theta, Theta
            qp.sw = ev.residual_weights(p.phase)[0]
            cfg = ev.config
            qp.safety_by_guard = ot.safety_output_by_guard(
                X_bar, cfg.guard_distance + p.inflation_at_nodes(N), cfg.epsilon_m,
                cfg.safety_min_gap)
            qp.y_q = np.ascontiguousarray(frames.trunk_relative_pose(X_bar)[2])
            qp.signs = np.empty(N + 1)
            ot._reference_signs_into(np.ascontiguousarray(p.reference[:, 3:7]), qp.y_q,
                                     qp.signs)
        return qp

    def _finish(self, qp: "RtiQp", p: OcpParameters, osqp_holdoff: int, t0: float
                ) -> SolveResult:
        """Solves the step's QP (`RtiQp`) with p's bounds: its solution, or
        the QP relaxed tier by tier (`RELAXATION_TIERS`)."""
        ev = self.ev
        N, n = ev.N, ev.nu
        Q, b, c0, A_all, v0, u_bar = qp.Q, qp.b, qp.c0, qp.A_all, qp.v0, qp.u_bar
        X_bar, U_bar, G, r0, M, su = qp.X_bar, qp.U_bar, qp.G, qp.r0, qp.M, qp.su
        # The program's cost is set when a Drake solver needs it (`_solve_qp`):
        # DAQP reads Q and b directly, and most steps need nothing else.
        self._cost_coefficients = (Q, b, float(c0 @ c0))
        lb, ub = (bound.reshape(-1) for bound in ev.node_bounds(p))
        rows_bar = A_all @ u_bar
        offset = v0 - rows_bar  # row value = offset + A_all U
        rows_lo, rows_hi = lb - offset, ub - offset  # the bounds on A_all U
        holdoff = max(int(osqp_holdoff) - 1, 0)
        # Most steps' QPs have no active row (a tracking step inside its
        # bounds): their solution is the unconstrained minimizer, found in one
        # linear solve, and no QP solver is set up (DAQP's setup alone grows
        # with the ~450 rows).
        u_free = self._minimizer(Q, b, qp.Q_factor)
        rows_free = None if u_free is None else A_all @ u_free
        result = None if u_free is None else self._feasible(u_free, rows_free, rows_lo,
                                                             rows_hi)
        finite = np.isfinite(lb) | np.isfinite(ub)
        kept = int(np.count_nonzero(finite))
        near = () if u_free is None else (rows_free, rows_bar)
        if result is not None:
            pass
        elif self._daqp:
            # The rows near a bound at the unconstrained minimizer or the
            # shifted plan first, then those violated (`_solve_daqp`). A QP
            # DAQP proves infeasible goes straight to the relaxation; one it
            # fails on otherwise goes to Clarabel.
            result, flag, daqp_rows = self._solve_daqp(Q, b, A_all, rows_lo, rows_hi, u_bar,
                                                       near)
            if result is not None:
                kept = daqp_rows
            elif flag != DAQP_INFEASIBLE:
                result = self._solve_qp(A_all[finite], rows_lo[finite], rows_hi[finite], u_bar,
                                        fallback=True)
        else:
            keep = self._necessary_rows(Q, b, u_bar, A_all, v0, lb, ub)
            # After OSQP stalled, Clarabel goes first for a while: the steps
            # where ADMM stalls come in runs (the REACH-like phases).
            first_fallback = osqp_holdoff > 0
            result, keep = self._solve_rows(A_all, rows_lo, rows_hi, keep, u_bar,
                                            fallback=first_fallback)
            if result is None and not first_fallback:
                holdoff = self.OSQP_HOLDOFF_STEPS
            if (result is None and self.solver is not self.fallback_solver
                    and not first_fallback):
                # OSQP's ADMM can stall on ill-conditioned steps (max_iter):
                # the interior-point Clarabel solves the same QP.
                result, keep = self._solve_rows(A_all, rows_lo, rows_hi, keep, u_bar,
                                                fallback=True)
            kept = int(np.count_nonzero(keep))
        relaxed = result is None
        relaxation = 0
        if relaxed:
            # Relax rows to what Δu = 0 achieves, the person's view first,
            # then drop it, then the flight envelope, the arm's domain, then
            # every row (which is feasible by construction), and solve with
            # DAQP or the interior-point Clarabel (robust where OSQP's ADMM
            # converges slowly, e.g. on nearly active relaxed rows). The
            # guard yields last: relaxed with the rest, its rows would follow
            # a do-nothing plan into a person who walks at the robot.
            for relaxation, (group, drop) in enumerate(self._relaxation_groups, start=1):
                lo = np.where(group, np.minimum(lb, v0 - RELAXATION_SLACK), lb)
                hi = np.where(group, np.maximum(ub, v0 + RELAXATION_SLACK), ub)
                lo[drop], hi[drop] = -np.inf, np.inf
                result, flag = None, None
                if self._daqp:
                    result, flag, _ = self._solve_daqp(Q, b, A_all, lo - offset, hi - offset,
                                                       u_bar, near)
                if result is None and flag != DAQP_INFEASIBLE:
                    rows = np.isfinite(lo) | np.isfinite(hi)
                    result = self._solve_qp(A_all[rows], (lo - offset)[rows],
                                            (hi - offset)[rows], u_bar, fallback=True)
                if result is not None:
                    break
        if result is None:
            return SolveResult(False, "qp_failed", 0, X_bar, U_bar, np.nan, {},
                               time.perf_counter() - t0, relaxed, osqp_holdoff=holdoff,
                               rows_kept=kept)
        u_new, status, iters = result
        du = u_new - u_bar
        X = qp.x_affine + G @ du
        U = u_new.reshape(N, n)
        # Cost per task from the Gauss-Newton model of the residuals at the new plan.
        per = task_costs((r0 + M @ du).reshape(N + 1, NY), su * u_new)
        ok = bool(all_finite(X) and all_finite(U))
        margin = _state_row_margin(offset + A_all @ u_new - lb, self.block, NC)
        return SolveResult(ok, status if ok else "non_finite", iters, X, U,
                           sum(per.values()), per, time.perf_counter() - t0, relaxed,
                           margin, relaxation, holdoff,
                           kept if not relaxed else self.n_rows)

    def _solve_rows(self, A, lo, hi, keep, u_guess, fallback=False):
        """The QP over the rows `keep` of lo ≤ A U ≤ hi, with the dropped rows
        its solution violates added, until it violates none: constraint
        generation. A QP over fewer rows is a relaxation of the full one, so
        a solution that meets every row is the full QP's. After
        `MAX_ROW_ROUNDS` rounds, every finite row.

        Returns:
            ((u, status, iterations summed over the rounds) or None, the rows
            of the last QP).
        """
        finite = np.isfinite(lo) | np.isfinite(hi)
        tol = 10 * self.ev.config.qp_tolerance
        iterations = 0
        for _ in range(self.MAX_ROW_ROUNDS):
            result = self._solve_qp(A[keep], lo[keep], hi[keep], u_guess, fallback)
            if result is None:
                return None, keep
            iterations += result[2]
            rows = A @ result[0]
            violated = finite & ~keep & ((rows < lo - tol) | (rows > hi + tol))
            if not np.any(violated):
                return (result[0], result[1], iterations), keep
            keep = keep | violated
            u_guess = result[0]
        result = self._solve_qp(A[finite], lo[finite], hi[finite], u_guess, fallback)
        if result is None:
            return None, finite
        return (result[0], result[1], iterations + result[2]), finite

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

        When the unconstrained optimum Δu = c is far (a large ellipsoid), the
        test keeps most rows (~300 of 520, where a dense QP costs 5-15 ms):
        then only the rows c or Δu = 0 violate are kept, and constraint
        generation (`_solve_rows`) adds the others that bind.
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
        if np.count_nonzero(keep) > self.MAX_SCREENED_ROWS:
            keep = finite & (violated0 | (centre < lb) | (centre > ub))
        if not np.any(keep):
            keep = np.zeros(len(lb), dtype=bool)
            keep[np.argmax(finite) if np.any(finite) else 0] = True
        return keep

    def _minimizer(self, Q, b, factor=None):
        """The minimizer −Q⁻¹ b of ½ uᵀ Q u + bᵀ u, or None if Q is singular.
        `factor`: Q's lower Cholesky factor, if known (the preparation makes
        it), else Q is solved by LU."""
        if factor is not None:
            u = np.empty(len(b))
            cholesky_solve_into(factor, -b, u)
            return u
        try:
            return np.linalg.solve(Q, -b)
        except np.linalg.LinAlgError:  # Q singular (no input weight): a QP solver
            return None

    def _feasible(self, u, rows_u, lo, hi):
        """(u, "unconstrained", 0) if u meets the γ̇ box and lo ≤ rows_u ≤ hi
        (rows_u = A u) exactly, else None."""
        if u is None or not all_within(u, self.u_lb, self.u_ub):  # NaN fails too
            return None
        if all_within(rows_u, lo, hi):
            return u, "unconstrained", 0
        return None

    def _unconstrained(self, Q, b, A, lo, hi, factor=None):
        """The QP's solution when no row is active: the minimizer of
        ½ uᵀ Q u + bᵀ u, if it meets the γ̇ box and lo ≤ A U ≤ hi exactly (a
        convex QP's unconstrained minimizer that is feasible is its
        solution); else None. `factor`: as `_minimizer`'s.

        Returns:
            (u, "unconstrained", 0 iterations) or None.
        """
        u = self._minimizer(Q, b, factor)
        return None if u is None else self._feasible(u, A @ u, lo, hi)

    def _solve_daqp(self, Q, b, A, lo, hi, u_guess, near=()):
        """The QP min ½ uᵀ Q u + bᵀ u over the γ̇ box and lo ≤ A U ≤ hi, by
        DAQP (a dual active-set method for dense QPs), started from the
        active set of `u_guess`. Rows with both bounds infinite are left out.

        `near`: the rows A u at points near the solution (e.g. the
        unconstrained minimizer and `u_guess`). DAQP's setup (the QP made a
        least-distance problem) grows with the rows it is given, ~0.74 ms
        for ~420 rows against ~0.19 ms for ~16, while its iterations grow
        with the active rows; so it first takes only the rows within
        `DAQP_SCREEN_MARGIN` of a bound at one of those points, then the
        rows its solution violates (started from its solution's active set),
        until it violates none: constraint
        generation (a QP over fewer rows is a relaxation of the full one, so
        its solution meeting every row is the full QP's; one it proves
        infeasible proves the full one so). After `MAX_ROW_ROUNDS` rounds,
        every finite row.

        Returns:
            ((u, status, iterations summed over the rounds) or None, DAQP's
            exit flag, the rows of its last QP).
        """
        finite = np.isfinite(lo) | np.isfinite(hi)
        keep = finite
        if len(near):
            close = np.zeros(len(lo), dtype=bool)
            for rows in near:
                close |= ((rows - lo < self.DAQP_SCREEN_MARGIN)
                          | (hi - rows < self.DAQP_SCREEN_MARGIN))
            keep = finite & close
        iterations, start = 0, u_guess
        for round_ in range(self.MAX_ROW_ROUNDS + 1):
            if round_ == self.MAX_ROW_ROUNDS:
                keep = finite
            x, _, flag, info = daqp.solve(
                Q, b, np.ascontiguousarray(A[keep]), np.concatenate([self.u_ub, hi[keep]]),
                np.concatenate([self.u_lb, lo[keep]]), primal_start=start,
                iter_limit=self.DAQP_ITER_LIMIT)
            if flag not in (1, 2) or not all_finite(x):
                logger.debug("RTI QP failed: daqp:%d", flag)
                return None, flag, int(np.count_nonzero(keep))
            iterations += int(info["iterations"])
            if keep is finite:
                break
            rows = A @ x
            violated = finite & ~keep & ((rows < lo - self.DAQP_PRIMAL_TOL)
                                         | (rows > hi + self.DAQP_PRIMAL_TOL))
            if not violated.any():
                break
            keep = keep | violated
            start = x  # the next round from this one's active set
        return (np.asarray(x), f"daqp:{flag}", iterations), flag, int(np.count_nonzero(keep))

    def _solve_qp(self, A, lb, ub, u_guess, fallback=False):
        """Solves the QP with the given constraint rows; (u, status, iters) or None."""
        if self._cost_coefficients is not None:
            Q, b, c = self._cost_coefficients
            self.cost.evaluator().UpdateCoefficients(Q, b, c, is_convex=True)
            self._cost_coefficients = None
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


@kernel
def _state_row_margin(slack, block: int, nc: int) -> float:
    """The least finite value of the state-constraint rows (the first `nc`
    of each `block`) of the rows' slack over their lower bounds (n_rows,):
    the plan's margin; +inf if none is finite."""
    margin = np.inf
    for start in range(0, slack.shape[0], block):
        for i in range(start, start + nc):
            v = slack[i]
            if math.isfinite(v) and v < margin:
                margin = v
    return margin


@kernel
def _moved_residuals_into(r0, M_theta, d_theta, sw, reference, reference_hat, y_q, signs,
                          safety_by_guard, d_inflation, d_r) -> bool:
    """`RtiSolver.feedback`'s change of the residuals r0 (K·NY,): M_theta Δθ,
    −√W (y^r − ŷ^r) on y_m's rows, the reference quaternions with the
    signs the preparation chose, and √W_s ∂y_s/∂d_g Δd_g on y_s's (the
    guard's inflation per node), into d_r. False (d_r unusable) if a node's
    new reference quaternion would take the other sign
    (`ocp_terms.quaternion_reference_sign` against y_q)."""
    K = reference.shape[0]
    ny = r0.shape[0] // K
    for k in range(K):
        sign = ot.quaternion_reference_sign(reference[k, 3:7], y_q[k])
        if sign != signs[k]:
            return False
        for i in range(ny):
            row = k * ny + i
            v = 0.0
            for j in range(d_theta.shape[0]):
                v += M_theta[row, j] * d_theta[j]
            if i < 13:
                d_ref = reference[k, i] - reference_hat[k, i]
                if 3 <= i < 7:
                    d_ref = sign * d_ref
                v -= sw[i] * d_ref
            elif i == Y_S:
                v += sw[i] * safety_by_guard[k] * d_inflation[k]
            d_r[row] = v
    return True
