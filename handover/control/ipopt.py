"""Full nonlinear solves of the OCP by Drake's `IpoptSolver`: cold starts
and reference solutions (`IpoptSingleShootingSolver`, the default, and
`IpoptOcpSolver`, multiple shooting)."""

import logging
import time

import numpy as np
from pydrake.autodiffutils import ExtractGradient, ExtractValue, InitializeAutoDiff
from pydrake.solvers import IpoptSolver, MathematicalProgram, SolverOptions

from handover.control.ocp import NC, OcpEvaluator, OcpParameters, SolveResult
from handover.control.weights import NmpcConfig

logger = logging.getLogger(__name__)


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
    domains are one more vector constraint, and the rotor rates (23f) at γ_k
    (`OcpEvaluator.rotor_rate_rows`) one more; (23b), (23e) and (23f)'s
    envelope (at full thrust) are bounding boxes. Drake gives IPOPT no Hessian, so it runs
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
        self._receiving = None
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
        self.rates = prog.AddConstraint(self._rate_constraints, np.tile(prm.gamma_dot_min, N),
                                        np.tile(prm.gamma_dot_max, N), self.z_vars,
                                        description="rotor_rates")
        self.rates.evaluator().SetGradientSparsityPattern(self._rate_pattern())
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

    def _values(self, z) -> tuple[bool, np.ndarray, np.ndarray]:
        """(whether IPOPT asks for gradients (AutoDiffXd z), X, U) at z."""
        autodiff = z.dtype == object
        zv = ExtractValue(z).reshape(-1) if autodiff else np.asarray(z, dtype=float)
        return (autodiff, *self.unpack(zv))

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

    def _rate_pattern(self):
        ev = self.ev
        gam = range(ev.nx)[ev.layout.gamma]
        return [(k * ev.nu + i, index) for k in range(ev.N) for i in range(ev.nu)
                for index in (self._x_index(k, gam[i]), self._u_index(k, i))]

    # ---- the functions IPOPT calls ------------------------------------------

    def _cost(self, z):
        autodiff, X, U = self._values(z)
        r_y, J_y, r_u, su = self.ev.residuals(X, U, self._p, self._receiving, autodiff)
        value = np.sum(r_y ** 2) + np.sum(r_u ** 2)
        if not autodiff:
            return value
        self.evaluations += 1
        grad = np.concatenate([2.0 * np.einsum("ki,kij->kj", r_y, J_y).reshape(-1),
                               2.0 * su * r_u.reshape(-1)])
        return _autodiff_output(z, np.array([value]), grad[None, :], self._eye).reshape(-1)[0]

    def _dynamics(self, z):
        autodiff, X, U = self._values(z)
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
        autodiff, X, _ = self._values(z)
        ev = self.ev
        N, nx = ev.N, ev.nx
        c, Jc = ev.state_constraints(X[1:], self._receiving, autodiff)
        if not autodiff:
            return c.reshape(-1)
        J = np.zeros((N, NC, self.nz))
        for k in range(N):
            J[k, :, (k + 1) * nx:(k + 2) * nx] = Jc[k]
        return _autodiff_output(z, c.reshape(-1), J.reshape(N * NC, self.nz), self._eye)

    def _rate_constraints(self, z):
        autodiff, X, U = self._values(z)
        ev = self.ev
        N, n = ev.N, ev.nu
        r, dr_du, dr_dg = ev.rotor_rate_rows(X, U)
        if not autodiff:
            return r.reshape(-1)
        J = np.zeros((N, n, self.nz))
        gam = np.arange(ev.nx)[ev.layout.gamma]
        for k in range(N):
            J[k, np.arange(n), [self._x_index(k, i) for i in gam]] = dr_dg[k]
            J[k, np.arange(n), [self._u_index(k, j) for j in range(n)]] = dr_du[k]
        return _autodiff_output(z, r.reshape(-1), J.reshape(N * n, self.nz), self._eye)

    # ---- solve ---------------------------------------------------------------

    def solve(self, p: OcpParameters, X_guess: np.ndarray, U_guess: np.ndarray
              ) -> SolveResult:
        """A full IPOPT solve from the guess (X, U)."""
        t0 = time.perf_counter()
        ev = self.ev
        self._p = p
        self._receiving = ev.receiving_arm(p.x0)
        self.evaluations = 0
        self.x0_box.evaluator().set_bounds(p.x0, p.x0)
        lb = ev.state_lower_bounds(p).reshape(-1)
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
        cost, per = ev.cost(X, U, p, self._receiving) if np.all(np.isfinite(z)) else (np.nan, {})
        return SolveResult(ok, f"ipopt:{status}", self.evaluations, X, U, cost, per,
                           time.perf_counter() - t0)


class IpoptSingleShootingSolver:
    """The full nonlinear OCP (23) by `IpoptSolver`, preconditioned single shooting.

    Decision variables: the N·n inputs only; the states are the RK4
    simulation from x(t) (so (23b), (23c) hold exactly at every iterate). One
    cost (23a) and one vector constraint (the rows of
    `OcpEvaluator.node_bounds`: per node 1..N the NC = 18 state-constraint
    rows and γ (23e), and the rotor rates (23f) at γ_k) with analytic gradients through the sensitivities G of
    `OcpEvaluator.condense`, evaluated once per iterate and cached (IPOPT
    asks for the cost and the constraints at the same point).

    Preconditioning: Drake's IPOPT has no Hessian, and limited-memory
    quasi-Newton is hopeless on this problem's raw conditioning (the first
    inputs move the whole trajectory, the last ones almost nothing; the
    Gauss–Newton Hessian spans ~8 decades). So IPOPT works on w = Lᵀ u, with
    L Lᵀ the Gauss–Newton Hessian 2(MᵀM + w_u I) at the initial guess; in w
    the Hessian starts as the identity. The γ̇ box at full thrust (the
    envelope of (23f)) becomes the linear constraint γ̇_min ≤ L⁻ᵀ w ≤ γ̇_max.
    The OCP is unchanged.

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
        self.rows = N * (NC + 2 * n)
        self.cost = prog.AddCost(self._cost, self.w_vars, description="ocp_cost")
        self.constraint = prog.AddConstraint(
            self._constraints, np.zeros(self.rows), np.full(self.rows, np.inf),
            self.w_vars, description="state_constraints")
        self._eye = {}
        self._cache_key = None
        self._cache = None
        self._p = None
        self._receiving = None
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
        r_y, _, r_u, _ = ev.residuals(X, U, p, self._receiving, jacobian=False)
        c, _ = ev.state_constraints(X[1:], self._receiving, jacobian=False)
        r, _, _ = ev.rotor_rate_rows(X, U)
        cons = np.concatenate([c, X[1:, ev.layout.gamma], r], axis=1).reshape(-1)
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
        r_y, J_y, r_u, su = ev.residuals(X, U, p, self._receiving)
        value = float(np.sum(r_y ** 2) + np.sum(r_u ** 2))
        M = (J_y @ G).reshape(-1, self.nz)
        grad_u = 2.0 * (M.T @ r_y.reshape(-1)) + 2.0 * su * r_u.reshape(-1)
        # Single shooting: X is U's simulation, so the rows are at Δx = 0.
        cons, J_cons = ev.condensed_rows(X, U, G, np.zeros_like(X), self._receiving)
        cons, J_cons = cons.reshape(-1), J_cons.reshape(self.rows, -1)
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
        self._receiving = ev.receiving_arm(p.x0)
        self.evaluations = 0
        lb, ub = ev.node_bounds(p)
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
        cost, per = ev.cost(X, U, p, self._receiving)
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
