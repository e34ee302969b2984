"""The RTI (control/rti.py) and IPOPT (control/ipopt.py) solvers on the same
OCP."""

import unittest

import numpy as np
import pytest
from pydrake.autodiffutils import ExtractGradient, InitializeAutoDiff

from handover.control import ipopt, ocp, plan_solver, rti, weights
from handover.human import arm as human_arm
from handover.phases import Phase
from handover.robot.config import load_robot
from handover.robot.rotors import rotor_rate_bounds
from handover.workers import SharedSlots
from numerical import fd_jacobian
from ocp_cases import ALPHA_H, ALPHA_V, hover_reference, initial_state


class TestRtiFeedback(unittest.TestCase):
    """The RTI split into preparation and feedback (`RtiSolver.prepare`,
    `feedback`) against the whole step (`solve`) at the same parameters."""

    def setUp(self):
        params = load_robot("quadrotor").params()
        self.ev = ocp.OcpEvaluator(params, weights.NmpcConfig(), ALPHA_H, ALPHA_V,
                                   side="right")
        self.solver = rti.RtiSolver(self.ev)
        x0 = initial_state(params, [1.8, 0.5, -0.25], np.radians(20))
        u_h = np.array([0.3, 0.1, 0.0, 0.05])
        self.p = ocp.OcpParameters(x0, u_h, hover_reference(self.ev.N, [1.8, 0.5, -0.25]),
                                   Phase.APPROACH)
        X, U = self.ev.hover_guess(x0, u_h)
        for _ in range(25):  # a converged plan: the step's ΔU near 0
            r = self.solver.solve(self.p, X, U)
            X, U = r.X, r.U
        self.X, self.U = X, U

    def moved(self, eps):
        """self.p with x0, u_h, the reference and the guard's inflation moved
        by eps along fixed directions."""
        rng = np.random.default_rng(2)
        p = self.p
        x0 = p.x0 + eps * rng.normal(size=p.x0.shape)
        x0[3:7] /= np.linalg.norm(x0[3:7])
        return ocp.OcpParameters(x0, p.u_h + eps * rng.normal(size=4),
                                 p.reference + eps * rng.normal(size=p.reference.shape),
                                 p.phase, eps * rng.uniform(0.0, 5.0, size=self.ev.N + 1))

    def test_feedback_without_a_move_is_the_whole_step(self):
        """Prepared at p and fed back p: the whole step's plan, bit for bit."""
        whole = self.solver.solve(self.p, self.X, self.U)
        split = self.solver.feedback(self.solver.prepare(self.p, self.X, self.U), self.p)
        np.testing.assert_array_equal(split.U, whole.U)
        np.testing.assert_array_equal(split.X, whole.X)
        self.assertEqual(split.cost, whole.cost)
        self.assertEqual(split.status, whole.status)

    def test_feedback_moves_the_qp_to_second_order(self):
        """Prepared at a p̂ off by ε and fed back p: the QP's residuals, rows
        and plan offset are those of the whole step at p to O(ε²) (ratio of
        the errors at ε and ε/2 near 4), exactly for a move of the person or
        of the reference (both enter linearly). The QP's matrices stay the
        preparation's, as in any RTI split (MATMPC's, acados'): its plan is
        then within a fraction of what the stale QP at p̂ gives."""
        whole = self.solver._assemble(self.p, self.X, self.U)
        whole_step = self.solver.solve(self.p, self.X, self.U)
        errors, plan, stale = [], [], []
        for eps in (4e-3, 2e-3):
            p_hat = self.moved(eps)
            prepared = self.solver.prepare(p_hat, self.X, self.U)
            moved = self.solver.feedback(prepared, self.p, moved_qp=True)
            errors.append([np.abs(getattr(moved, f) - getattr(whole, f)).max()
                           for f in ("r0", "v0", "x_affine")])
            split = self.solver.feedback(prepared, self.p)
            self.assertEqual(split.status, whole_step.status)
            plan.append(np.abs(split.U - whole_step.U).max())
            stale.append(np.abs(self.solver.solve(p_hat, self.X, self.U).U
                                - whole_step.U).max())
        for before, after in zip(*errors):
            self.assertGreater(before / after, 3.5)
            self.assertLess(before / after, 4.5)
        self.assertLess(plan[0], 0.25 * stale[0])
        self.assertLess(plan[1], 0.6 * plan[0])
        # The person's state and the reference: linear past node 0 (whose
        # residuals no input changes), so exact there.
        p = self.p
        x0 = p.x0.copy()
        x0[-4:] += 0.05
        p_hat = ocp.OcpParameters(x0, p.u_h, p.reference + 0.01, p.phase)
        moved = self.solver.feedback(self.solver.prepare(p_hat, self.X, self.U), p,
                                     moved_qp=True)
        np.testing.assert_allclose(moved.r0[ocp.NY:], whole.r0[ocp.NY:], atol=1e-8)
        for f in ("v0", "x_affine", "b"):
            np.testing.assert_allclose(getattr(moved, f), getattr(whole, f), atol=1e-8,
                                       err_msg=f)

    def test_a_preparation_through_shared_slots_feeds_back_the_same(self):
        """`write_prepared` then `read_prepared` (the NMPC worker's way to
        the Diagram's process): the same feedback, bit for bit; a slot
        written since for another request reads as None."""
        slots = SharedSlots(plan_solver.prepared_values(self.ev))
        self.addCleanup(slots.close)
        qp = self.solver.prepare(self.moved(1e-3), self.X, self.U)
        plan_solver.write_prepared(slots, 1, qp, 12345.0)
        read = plan_solver.read_prepared(slots, 1, 12345.0, self.ev)
        for field in ("G", "Q", "M", "A_all", "M_theta", "A_theta", "Theta", "Q_factor",
                      "safety_by_guard", "signs"):
            np.testing.assert_array_equal(getattr(read, field), getattr(qp, field), field)
        self.assertEqual(read.receiving.side, qp.receiving.side)
        a, b = self.solver.feedback(qp, self.p), self.solver.feedback(read, self.p)
        np.testing.assert_array_equal(a.U, b.U)
        np.testing.assert_array_equal(a.X, b.X)
        self.assertEqual(a.cost_terms, b.cost_terms)
        plan_solver.write_prepared(slots, 1, qp, 678.0)
        self.assertIsNone(plan_solver.read_prepared(slots, 1, 12345.0, self.ev))

    def test_feedback_declines_what_it_cannot_embed(self):
        """Another phase, the other receiving arm, a reference quaternion
        that changes hemisphere, no preparation: None (the caller solves
        whole)."""
        qp = self.solver.prepare(self.p, self.X, self.U)
        self.assertIsNone(self.solver.feedback(
            qp, ocp.OcpParameters(**{**vars(self.p), "phase": Phase.REACH})))
        flipped = self.p.reference.copy()
        flipped[4, 3:7] *= -1.0
        self.assertIsNone(self.solver.feedback(
            qp, ocp.OcpParameters(**{**vars(self.p), "reference": flipped})))
        self.assertIsNone(self.solver.feedback(None, self.p))
        body = human_arm.HumanBodyConfig(receiving_arm="auto")
        auto = ocp.OcpEvaluator(self.ev.params, weights.NmpcConfig(body=body), ALPHA_H,
                                ALPHA_V)
        solver = rti.RtiSolver(auto)
        x0 = self.p.x0.copy()
        x0[1] = 0.5  # the robot on the person's left
        qp = solver.prepare(ocp.OcpParameters(**{**vars(self.p), "x0": x0}), self.X, self.U)
        x0[1] = -0.5
        self.assertNotEqual(auto.receiving_arm(x0).side, qp.receiving.side)
        self.assertIsNone(solver.feedback(qp, ocp.OcpParameters(**{**vars(self.p), "x0": x0})))


@pytest.mark.slow
class TestSolversAgree(unittest.TestCase):
    """On a fixed state, RTI iterated to convergence and IPOPT agree."""

    def test_rti_converged_equals_ipopt(self):
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(qp_tolerance=1e-8, ipopt_tol=1e-8)
        ev = ocp.OcpEvaluator(params, cfg, ALPHA_H, ALPHA_V, side="right")
        x0 = initial_state(params, [1.8, 0.5, -0.25], np.radians(20))
        u_h = np.array([0.3, 0.0, 0.0, 0.0])
        p = ocp.OcpParameters(x0, u_h, hover_reference(cfg.horizon_steps), Phase.APPROACH)
        X, U = ev.hover_guess(x0, u_h)
        rti_solver = rti.RtiSolver(ev)
        for _ in range(25):
            r = rti_solver.solve(p, X, U)
            self.assertTrue(r.success)
            self.assertFalse(r.relaxed)
            step = np.abs(r.U - U).max()
            X, U = r.X, r.U
        self.assertLess(step, 1e-3)  # converged
        # The plan is (near) dynamically consistent at convergence.
        np.testing.assert_allclose(ev.simulate(x0, U, u_h), X, atol=1e-4)
        rti_cost = ev.cost(X, U, p)[0]
        ip = ipopt.IpoptSingleShootingSolver(ev).solve(p, *ev.hover_guess(x0, u_h))
        self.assertTrue(ip.success, ip.status)
        np.testing.assert_allclose(ip.cost, rti_cost, rtol=0.01)
        for name, v in ev.violations(ip.X, ip.U, p).items():
            self.assertLess(v, 1e-5, name)
        for name, v in ev.violations(X, U, p).items():
            self.assertLess(v, 1e-5, name)

    def test_infeasible_qp_relaxes_the_view_before_the_guard(self):
        """An infeasible QP relaxes its rows tier by tier (`RELAXATION_TIERS`),
        nested, the guard and the rotor bounds in the last tier only. Facing
        90° away from the person, only the FoV is out of reach: the plan
        relaxes it alone and keeps the guard and the envelope. A person
        walking at the retreating robot (level with their shoulders) from
        0.9 m at 0.7 m/s: backing away
        needs a pitch that the view relaxed to Δu = 0 forbids, so the view is
        dropped and the guard holds. A person rushing at the robot from
        0.6 m at 1.8 m/s leaves no plan outside the guard: every row is
        relaxed. Each with DAQP (which proves the QP infeasible) and with
        OSQP and Clarabel."""
        params = load_robot("quadrotor").params()
        ev = ocp.OcpEvaluator(params, weights.NmpcConfig(), ALPHA_H, ALPHA_V, side="right")
        groups = rti.RtiSolver(ev)._relaxation_groups
        self.assertEqual(len(groups), len(rti.RELAXATION_TIERS) - 1)
        masks = [relaxed | dropped for relaxed, dropped in groups]
        for inner, outer in zip(masks, masks[1:]):
            self.assertTrue(np.all(outer[inner]))  # nested
        per_node = [m.reshape(ev.N, -1) for m in masks]
        self.assertTrue(np.all(per_node[0][:, ocp.C_FOV]) and np.all(per_node[0][:, ocp.C_MFOV]))
        self.assertFalse(np.any(groups[0][1]))  # the first tier drops nothing
        for m in per_node[:-1]:
            self.assertFalse(np.any(m[:, ocp.C_HR]))  # the guard ...
            self.assertFalse(np.any(m[:, ocp.NC:]))  # ... and γ only in the last
        self.assertTrue(np.all(masks[-1]))
        cases = [("fov", [1.3, 0.0, -0.3], np.radians(90.0), [0.0, 0.0, 0.0, 0.0],
                  Phase.APPROACH),
                 ("fov_dropped", [0.9, 0.0, 0.0], 0.0, [0.7, 0.0, 0.0, 0.0], Phase.RETREAT),
                 ("all", [0.6, 0.0, -0.3], 0.0, [1.8, 0.0, 0.0, 0.0], Phase.APPROACH)]
        for qp_solver in ("daqp", "osqp"):
            ev = ocp.OcpEvaluator(params, weights.NmpcConfig(qp_solver=qp_solver), ALPHA_H,
                                  ALPHA_V, side="right")
            for tier, p_HtB, yaw, u_h, phase in cases:
                with self.subTest(qp_solver=qp_solver, tier=tier):
                    x0 = initial_state(params, p_HtB, yaw)
                    u_h = np.array(u_h)
                    p = ocp.OcpParameters(x0, u_h, hover_reference(ev.N, p_HtB), phase)
                    r = rti.RtiSolver(ev).solve(p, *ev.hover_guess(x0, u_h))
                    self.assertTrue(r.success and r.relaxed, tier)
                    self.assertEqual(rti.RELAXATION_TIERS[r.relaxation], tier)
                    v = ev.violations(r.X, r.U, p)
                    if tier == "all":
                        self.assertGreater(v["guard"], 0.1)
                        continue
                    self.assertGreater(max(v["fov"], v["marker_fov"]), 0.1)
                    for name in ("guard", "tilt", "body_rate", "gamma", "c_ho"):
                        self.assertLess(v[name], 1e-6, name)

    def test_daqp_proves_an_infeasible_qp_infeasible(self):
        """DAQP's exit flag on a QP no input meets (the guard's rows demand
        more than the γ̇ box allows) is `DAQP_INFEASIBLE`, which sends the QP
        straight to the relaxation; on a feasible one, the solution meets
        every row."""
        params = load_robot("quadrotor").params()
        ev = ocp.OcpEvaluator(params, weights.NmpcConfig(), ALPHA_H, ALPHA_V, side="right")
        solver = rti.RtiSolver(ev)
        nz = solver.nz
        rng = np.random.default_rng(4)
        A = rng.normal(size=(30, nz))
        Q, b = 2.0 * np.eye(nz), np.zeros(nz)
        reach = np.abs(A) @ np.maximum(np.abs(solver.u_lb), np.abs(solver.u_ub))
        lo = np.full(30, -np.inf)
        lo[0] = reach[0] + 1.0  # beyond what the box can give
        result, flag, _ = solver._solve_daqp(Q, b, A, lo, np.full(30, np.inf), np.zeros(nz))
        self.assertIsNone(result)
        self.assertEqual(flag, rti.DAQP_INFEASIBLE)
        lo[0] = 0.5 * reach[0]
        result, flag, _ = solver._solve_daqp(Q, b, A, lo, np.full(30, np.inf), np.zeros(nz))
        self.assertIn(flag, (1, 2))
        u = result[0]
        self.assertGreaterEqual(A[0] @ u, lo[0] - 1e-6)
        self.assertTrue(np.all(u >= solver.u_lb - 1e-9) and np.all(u <= solver.u_ub + 1e-9))

    def test_daqp_on_the_rows_near_a_bound_is_daqp_on_every_row(self):
        """`_solve_daqp` with `near` points: it starts from the rows near a
        bound there and adds those its solution violates; the solution is
        the QP's over every row, also when the first rows miss active ones,
        and an infeasible QP is still proved so."""
        params = load_robot("quadrotor").params()
        ev = ocp.OcpEvaluator(params, weights.NmpcConfig(), ALPHA_H, ALPHA_V, side="right")
        solver = rti.RtiSolver(ev)
        nz = solver.nz
        rng = np.random.default_rng(8)
        for k in range(20):
            # A point inside the γ̇ box meets every row; the unconstrained
            # minimizer, off it, cuts six rows.
            inside = solver.u_lb + (solver.u_ub - solver.u_lb) * rng.uniform(0.3, 0.7, nz)
            target = inside + 0.1 * (solver.u_ub - solver.u_lb) * rng.uniform(-1, 1, nz)
            L = rng.normal(size=(nz, nz)) / np.sqrt(nz)
            Q = L @ L.T + np.eye(nz)
            b = -Q @ target
            A = rng.normal(size=(300, nz))
            rows, at_inside = A @ target, A @ inside
            lo = np.minimum(rows, at_inside) - rng.uniform(0.5, 50.0, 300)
            hi = np.maximum(rows, at_inside) + rng.uniform(0.5, 50.0, 300)
            cut = rng.choice(300, 6, replace=False)
            for i in cut:
                if rows[i] > at_inside[i]:
                    hi[i] = 0.5 * (rows[i] + at_inside[i])
                else:
                    lo[i] = 0.5 * (rows[i] + at_inside[i])
            hi[rng.choice(300, 40, replace=False)] = np.inf
            guess = np.clip(target, solver.u_lb, solver.u_ub)
            every, flag, n_every = solver._solve_daqp(Q, b, A, lo, hi, guess)
            self.assertIn(flag, (1, 2))
            self.assertEqual(n_every, 300)
            # Near the minimizer, or (k odd) near a point that sees none of
            # the cut rows: constraint generation finds them.
            near = (rows,) if k % 2 == 0 else (A @ (target + 100.0),)
            ours, flag, n_ours = solver._solve_daqp(Q, b, A, lo, hi, guess, near)
            self.assertIn(flag, (1, 2))
            self.assertLess(n_ours, 300)
            np.testing.assert_allclose(ours[0], every[0], atol=1e-7)
            value = A @ ours[0]
            self.assertTrue(np.all(value >= lo - 1e-6) and np.all(value <= hi + 1e-6))
        lo[cut[0]] = (np.abs(A[cut[0]]) @ np.maximum(np.abs(solver.u_lb), np.abs(solver.u_ub))
                      + 1.0)
        result, flag, _ = solver._solve_daqp(Q, b, A, lo, hi, guess, (rows,))
        self.assertIsNone(result)
        self.assertEqual(flag, rti.DAQP_INFEASIBLE)

    def test_unconstrained_minimizer_only_when_it_meets_every_row(self):
        """`_unconstrained`: the minimizer of ½ uᵀQu + bᵀu when it meets the
        γ̇ box and every row, else None (a QP solver's work); and an RTI step
        it solves equals DAQP's solution of the same QP."""
        params = load_robot("quadrotor").params()
        ev = ocp.OcpEvaluator(params, weights.NmpcConfig(), ALPHA_H, ALPHA_V, side="right")
        solver = rti.RtiSolver(ev)
        nz = solver.nz
        rng = np.random.default_rng(5)
        target = rng.uniform(-20.0, 20.0, nz)
        Q, b = 2.0 * np.eye(nz), -2.0 * target
        A = rng.normal(size=(40, nz))
        lo, hi = A @ target - 1.0, A @ target + 1.0
        lo[3] = -np.inf
        u, status, iterations = solver._unconstrained(Q, b, A, lo, hi)
        np.testing.assert_allclose(u, target, rtol=1e-12)
        self.assertEqual((status, iterations), ("unconstrained", 0))
        hi[7] = A[7] @ target - 1e-9  # one row binds
        self.assertIsNone(solver._unconstrained(Q, b, A, lo, hi))
        hi[7] = np.inf
        far = target.copy()
        far[5] = solver.u_ub[5] + 1.0  # outside the box
        self.assertIsNone(solver._unconstrained(Q, -2.0 * far, A, np.full(40, -np.inf),
                                                np.full(40, np.inf)))
        self.assertIsNone(solver._unconstrained(np.zeros((nz, nz)), b, A, lo, hi))  # singular

        x0 = initial_state(params, [1.8, 0.5, -0.25], np.radians(20))
        u_h = np.array([0.3, 0.0, 0.0, 0.0])
        p = ocp.OcpParameters(x0, u_h, hover_reference(ev.N, [1.8, 0.5, -0.25]),
                              Phase.APPROACH)
        X, U = ev.hover_guess(x0, u_h)
        daqp_only = rti.RtiSolver(ev)
        daqp_only._feasible = lambda *args: None
        statuses = set()
        for _ in range(8):
            r1, r2 = solver.solve(p, X, U), daqp_only.solve(p, X, U)
            self.assertTrue(r1.success and r2.success)
            statuses.add(r1.status)
            self.assertTrue(r2.status.startswith("daqp:"))
            np.testing.assert_allclose(r1.U, r2.U, rtol=1e-8, atol=1e-8)
            X, U = r1.X, r1.U
        self.assertIn("unconstrained", statuses)

    def test_row_screening_keeps_the_qp_solution(self):
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(qp_tolerance=1e-8, qp_solver="osqp")  # DAQP takes every row
        ev = ocp.OcpEvaluator(params, cfg, ALPHA_H, ALPHA_V, side="right")
        x0 = initial_state(params, [1.8, 0.5, -0.25], np.radians(20))
        u_h = np.array([0.3, 0.0, 0.0, 0.0])
        p = ocp.OcpParameters(x0, u_h, hover_reference(20), Phase.APPROACH)
        screened = rti.RtiSolver(ev)
        full = rti.RtiSolver(ev)
        full._necessary_rows = lambda Q, b, u, A, v0, lb, ub: np.isfinite(lb) | np.isfinite(ub)
        for solver in (screened, full):  # every step through the screening
            solver._unconstrained = lambda *args: None
        X, U = ev.hover_guess(x0, u_h)
        kept = []
        for _ in range(6):
            r1 = screened.solve(p, X, U)
            r2 = full.solve(p, X, U)
            self.assertTrue(r1.success and r2.success)
            np.testing.assert_allclose(r1.U, r2.U, rtol=1e-5, atol=1e-3)
            kept.append((r1.rows_kept, r2.rows_kept))
            X, U = r1.X, r1.U
        self.assertLess(min(k for k, _ in kept), min(k for _, k in kept))  # rows were dropped

    def test_constraint_generation_gives_the_full_qps_solution(self):
        """`_solve_rows` from a working set that misses the binding rows: it
        adds them until its solution meets every row, and that is the
        solution of the QP over all rows (a least-distance QP, min |u − u*|²
        over random half-spaces, half of which u* violates)."""
        params = load_robot("quadrotor").params()
        ev = ocp.OcpEvaluator(params, weights.NmpcConfig(qp_tolerance=1e-8), ALPHA_H,
                              ALPHA_V, side="right")
        rng = np.random.default_rng(3)
        for _ in range(3):
            solver = rti.RtiSolver(ev)
            nz = solver.nz
            target = rng.uniform(-40.0, 40.0, nz)
            solver.cost.evaluator().UpdateCoefficients(2.0 * np.eye(nz), -2.0 * target,
                                                       float(target @ target),
                                                       is_convex=True)
            A = rng.normal(size=(60, nz))
            lo = np.full(60, -np.inf)
            hi = A @ target + rng.uniform(-40.0, 40.0, 60)  # u* violates half the rows
            lo[::7], hi[::7] = -np.inf, np.inf  # rows no solution needs
            keep = np.zeros(60, dtype=bool)
            keep[1] = True
            (u, _, iters), used = solver._solve_rows(A, lo, hi, keep, np.zeros(nz))
            (u_full, _, _), _ = solver._solve_rows(A, lo, hi, np.isfinite(hi), np.zeros(nz))
            np.testing.assert_allclose(u, u_full, atol=1e-4)
            self.assertTrue(np.all(A @ u <= hi + 1e-5))
            # Rows were added, and the QP never needed every row.
            self.assertTrue(1 < np.count_nonzero(used) < np.count_nonzero(np.isfinite(hi)))
            self.assertFalse(np.any(used[::7]))  # never the rows without bounds

    def test_rotor_rate_bounds_hold_at_every_node(self):
        """(23f) with the motor model's γ-dependent bounds: from thrusts far
        below hover (1 N; the robot falls), the rotors spin up as fast as
        their motors allow at their γ, below the envelope at full thrust and
        below the old constant 60 N/s; the converged RTI plan meets the bound
        at every node, node 0 (exact in the QP) at every iterate."""
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(qp_tolerance=1e-8)
        ev = ocp.OcpEvaluator(params, cfg, ALPHA_H, ALPHA_V, side="right")
        gam = ev.layout.gamma
        x0 = initial_state(params, [1.8, 0.5, -0.25], np.radians(20))
        x0[gam] = 1.0
        u_h = np.zeros(4)
        p = ocp.OcpParameters(x0, u_h, hover_reference(cfg.horizon_steps), Phase.APPROACH)
        X, U = ev.hover_guess(x0, u_h)
        solver = rti.RtiSolver(ev)
        lo0, hi0 = rotor_rate_bounds(x0[gam], params)
        for _ in range(25):
            r = solver.solve(p, X, U)
            self.assertTrue(r.success)
            self.assertTrue(np.all(r.U[0] <= hi0 + 1e-6) and np.all(r.U[0] >= lo0 - 1e-6))
            step = np.abs(r.U - U).max()
            X, U = r.X, r.U
        self.assertLess(step, 1e-3)
        self.assertFalse(r.relaxed)
        lo, hi = rotor_rate_bounds(X[:-1, gam], params)
        self.assertLess(ev.violations(X, U, p)["gamma_dot"], 1e-5)
        self.assertGreater(np.max(U / hi), 0.999)  # active
        self.assertLess(U.max(), 55.0)  # the bound at γ, not 60 N/s nor the envelope
        self.assertLess(U.max(), 0.7 * params.gamma_dot_max.min())

    def test_multiple_shooting_rate_rows_jacobian(self):
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(horizon_steps=4, horizon_time=0.2)
        ev = ocp.OcpEvaluator(params, cfg, ALPHA_H, ALPHA_V, side="right")
        dut = ipopt.IpoptOcpSolver(ev)
        rng = np.random.default_rng(5)
        x0 = initial_state(params, [1.8, 0.5, -0.25], 0.2)
        U = rng.normal(scale=10.0, size=(4, 4))
        z = np.concatenate([ev.simulate(x0, U, np.zeros(4)).reshape(-1), U.reshape(-1)])
        J = ExtractGradient(dut._rate_constraints(InitializeAutoDiff(z)))
        np.testing.assert_allclose(J, fd_jacobian(dut._rate_constraints, z, h=1e-6), atol=1e-6)
        pattern = np.zeros_like(J, dtype=bool)
        pattern[tuple(np.array(dut._rate_pattern()).T)] = True
        self.assertFalse(np.any(J[~pattern]))

    def test_multiple_shooting_ipopt_matches_single_shooting(self):
        # Short horizon: Drake's IPOPT (L-BFGS) converges on the multiple-
        # shooting problem there; at N = 20 it stalls (IpoptSingleShootingSolver).
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(horizon_steps=4, horizon_time=0.2, ipopt_max_iter=400)
        ev = ocp.OcpEvaluator(params, cfg, ALPHA_H, ALPHA_V, side="right")
        x0 = initial_state(params, [1.8, 0.5, -0.25], np.radians(20))
        u_h = np.array([0.3, 0.0, 0.0, 0.0])
        p = ocp.OcpParameters(x0, u_h, hover_reference(4), Phase.APPROACH)
        ms = ipopt.IpoptOcpSolver(ev).solve(p, *ev.hover_guess(x0, u_h))
        ss = ipopt.IpoptSingleShootingSolver(ev).solve(p, *ev.hover_guess(x0, u_h))
        self.assertTrue(ms.success, ms.status)
        self.assertTrue(ss.success, ss.status)
        np.testing.assert_allclose(ms.cost, ss.cost, rtol=1e-4)
        np.testing.assert_allclose(ms.X[0], x0)  # (23b)
        np.testing.assert_allclose(ev.simulate(x0, ms.U, u_h), ms.X, atol=1e-6)  # (23c)
