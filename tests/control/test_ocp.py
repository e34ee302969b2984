"""The OCP's functions over a horizon (control/ocp.py): Jacobians against
finite differences, costs, constraints."""

import copy
import dataclasses
import unittest

import numpy as np

from handover import frames
from handover.control import ocp, weights
from handover.control import ocp_terms as ot
from handover.config import ConfigError
from handover.human import ergonomics as human_ergonomics
from handover.phases import Phase
from handover.robot.config import load_robot
from handover.robot.rotors import rotor_rate_bounds
from numerical import fd_jacobian
from ocp_cases import ALPHA_H, ALPHA_V, hover_reference, initial_state


class TestEvaluator(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.params = load_robot("quadrotor").params()
        cls.cfg = weights.NmpcConfig(horizon_steps=6, horizon_time=0.3)
        cls.dut = ocp.OcpEvaluator(cls.params, cls.cfg, ALPHA_H, ALPHA_V, side="right")

    def setUp(self):
        rng = np.random.default_rng(4)
        self.x0 = initial_state(self.params, [0.9, -0.2, -0.35], 0.2)
        self.x0[7:13] += rng.normal(scale=0.2, size=6)
        self.u_h = np.array([0.3, -0.1, 0.0, 0.2])
        self.U = rng.normal(scale=5.0, size=(6, 4))
        self.X = self.dut.simulate(self.x0, self.U, self.u_h)
        self.ref = hover_reference(6, [1.0, 0.1, -0.3])

    def test_residual_jacobian_all_tasks(self):
        dut = self.dut
        receiving = dut.receiving_arm(self.x0)
        for phase in (Phase.APPROACH, Phase.REACH):
            p = ocp.OcpParameters(self.x0, self.u_h, self.ref, phase)
            _, J, _, _ = dut.residuals(self.X, self.U, p, receiving)
            for k in (0, 3, 6):
                f = lambda x: dut.residuals(np.vstack([x[None]] * 7), self.U, p, receiving,
                                            False)[0][k]
                np.testing.assert_allclose(J[k], fd_jacobian(f, self.X[k]), atol=1e-6)
        # REACH weighs every ergonomic output: their rows are not zero, but
        # y_w's where the object is in reach (y_w = 0 and flat there).
        p = ocp.OcpParameters(self.x0, self.u_h, self.ref, Phase.REACH)
        r, J, _, _ = dut.residuals(self.X, self.U, p, receiving)
        rows = np.abs(J[:, ocp.Y_E]).sum(axis=-1)
        self.assertTrue(np.all(rows[:, :4] > 0))
        y_w = r[:, ocp.Y_E][:, 4]
        np.testing.assert_array_equal(rows[:, 4] > 0, y_w != 0)

    def test_residuals_are_the_weighted_outputs_less_their_references(self):
        """r_y = √W (y − y^r) and J_y = √W ∂y/∂x, y^r from `output_references`
        (the reference quaternion flipped into y's hemisphere where it is
        not), bit for bit; the weights follow a change of the phase's."""
        dut = ocp.OcpEvaluator(self.params, self.cfg, ALPHA_H, ALPHA_V, side="right")
        receiving = dut.receiving_arm(self.x0)
        ref = self.ref.copy()
        ref[::2, frames.YM_Q] *= -1.0  # every other node's in the other hemisphere
        for phase in (Phase.APPROACH, Phase.REACH):
            p = ocp.OcpParameters(self.x0, self.u_h, ref, phase)
            w = dut.weights(phase)
            sw = np.sqrt(w.output_weights())
            y, J = dut.outputs(self.X, self.u_h, receiving,
                               ergonomics=bool(np.any(sw[ocp.Y_E] > 0)))
            r_y, J_y, r_u, su = dut.residuals(self.X, self.U, p, receiving)
            np.testing.assert_array_equal(r_y, sw * (y - dut.output_references(y, ref)))
            np.testing.assert_array_equal(J_y, sw[None, :, None] * J)
            self.assertEqual(su, np.sqrt(w.u_r))
            np.testing.assert_array_equal(r_u, su * self.U)
            r_y2, J_none, _, _ = dut.residuals(self.X, self.U, p, receiving, jacobian=False)
            np.testing.assert_array_equal(r_y2, r_y)
            self.assertIsNone(J_none)
        flipped = dut.output_references(y, ref)[:, frames.YM_Q]
        self.assertTrue(np.all(np.sum(flipped * y[:, frames.YM_Q], axis=-1) >= 0))
        # The weights are kept per their values: a changed weight is seen.
        cfg = copy.deepcopy(self.cfg)  # its weights are changed below
        dut = ocp.OcpEvaluator(self.params, cfg, ALPHA_H, ALPHA_V, side="right")
        p = ocp.OcpParameters(self.x0, self.u_h, ref, Phase.APPROACH)
        r0 = dut.residuals(self.X, self.U, p, receiving)[0]
        cfg.phase_weights["APPROACH"].motion[0] *= 4.0
        r1 = dut.residuals(self.X, self.U, p, receiving)[0]
        np.testing.assert_array_equal(r1[:, 0], 2.0 * r0[:, 0])
        np.testing.assert_array_equal(r1[:, 1:], r0[:, 1:])

    def test_node_bounds_follow_the_phase_and_the_guards_inflation(self):
        """Each call's (lb, ub) are the phase's bounds at that inflation,
        whatever came before (the evaluator keeps the phase's and fills in
        the guard's column), and read-only."""
        dut = ocp.OcpEvaluator(self.params, self.cfg, ALPHA_H, ALPHA_V, side="right")
        prm, N, n = self.params, dut.N, dut.nu
        for phase, inflation in [(Phase.APPROACH, 0.0), (Phase.APPROACH, 0.07),
                                 (Phase.APPROACH, 0.2), (Phase.REACH, 0.2),
                                 (Phase.REACH, 0.0), (Phase.APPROACH, 0.0)]:
            p = ocp.OcpParameters(self.x0, self.u_h, self.ref, phase, guard_inflation=inflation)
            lb, ub = dut.node_bounds(p)
            c_lb = dut.constraint_lower_bounds(phase, inflation)
            self.assertEqual(c_lb[ocp.C_HR], (self.cfg.guard_distance + self.cfg.guard_margin
                                              + inflation) ** 2)
            np.testing.assert_array_equal(lb, np.hstack([
                np.tile(c_lb, (N, 1)), np.tile(prm.gamma_min, (N, 1)),
                np.tile(prm.gamma_dot_min, (N, 1))]))
            np.testing.assert_array_equal(ub, np.hstack([
                np.full((N, ocp.NC), np.inf), np.tile(prm.gamma_max, (N, 1)),
                np.tile(prm.gamma_dot_max, (N, 1))]))
            self.assertFalse(lb.flags.writeable or ub.flags.writeable)
            self.assertEqual(lb.shape, (N, ocp.NC + 2 * n))
        # One inflation per node 0..N: the guard column of node k+1's block
        # has node k+1's, the barrier of (11) each node's d_g.
        nodes = np.linspace(0.0, 0.4, N + 1)
        p = ocp.OcpParameters(self.x0, self.u_h, self.ref, Phase.REACH, guard_inflation=nodes)
        lb, _ = dut.node_bounds(p)
        np.testing.assert_allclose(np.sqrt(lb[:, ocp.C_HR]),
                                   self.cfg.guard_distance + self.cfg.guard_margin + nodes[1:])
        np.testing.assert_array_equal(dut.state_lower_bounds(p), lb[:, :ocp.NC])
        receiving = dut.receiving_arm(self.x0)
        y, _ = dut.outputs(self.X, self.u_h, receiving, ergonomics=False, guard_inflation=nodes)
        for k in (0, N // 2, N):
            y_k, _ = ot.safety_output(self.X[k:k + 1], self.cfg.guard_distance + nodes[k],
                                      self.cfg.epsilon_m, self.cfg.safety_min_gap)
            self.assertAlmostEqual(y[k, ocp.Y_S], y_k[0], places=12)

    def test_state_constraint_jacobian(self):
        dut = self.dut
        receiving = dut.receiving_arm(self.x0)
        c, J = dut.state_constraints(self.X, receiving)
        for k in (1, 4):
            f = lambda x: dut.state_constraints(x[None], receiving, False)[0][0]
            np.testing.assert_allclose(J[k], fd_jacobian(f, self.X[k]), atol=1e-6)

    def test_horizon_kernels_give_the_terms_own_functions(self):
        # The outputs and constraints are compiled over the horizon: each row
        # is the function of its term, (21) and (23g)-(23i).
        dut, X, cfg, prm = self.dut, self.X, self.cfg, self.params
        receiving = dut.receiving_arm(self.x0)
        close = dict(rtol=1e-12, atol=1e-12)
        y, J = dut.outputs(X, self.u_h, receiving, ergonomics=False, guard_inflation=0.05)
        y_m, J_m = ot.motion_output(X, self.u_h)
        y_s, J_s = ot.safety_output(X, cfg.guard_distance + 0.05, cfg.epsilon_m,
                                    cfg.safety_min_gap)
        y_v, J_v, _ = ot.visibility_output(X, prm.p_BS, prm.R_BS)
        for rows, (value, jac) in ((ocp.Y_M, (y_m, J_m)), (ocp.Y_S, (y_s, J_s)),
                                   (ocp.Y_V, (y_v, J_v))):
            np.testing.assert_allclose(y[:, rows], value, **close)
            np.testing.assert_allclose(J[:, rows], jac, **close)
        np.testing.assert_array_equal(y[:, ocp.Y_E], 0.0)
        c, J = dut.state_constraints(X, receiving)
        p_S, J_S = frames.trunk_in_camera(X, prm.p_BS, prm.R_BS)
        p_C, J_C = frames.trunk_in_camera(X, prm.p_BS, prm.R_BS, dut.marker_view.p_HtC)
        p_O, J_O = frames.object_in_shoulder(X, prm.p_BO, receiving.p_HtHs, frames.R_HtHs)
        for rows, p_, J_ in ((ocp.C_FOV, p_S, J_S), (ocp.C_MFOV, p_C, J_C)):
            g, G = ot.fov_constraints(p_, *dut._fov_angles())
            np.testing.assert_allclose(c[:, rows], g, **close)
            np.testing.assert_allclose(J[:, rows], G @ J_, **close)
        v, dv = human_ergonomics.c_ho(p_O)
        d, dd = human_ergonomics.handover_distance(p_O)
        d2, J_d2 = ot.planar_distance_squared(X)
        e, J_e = ot.flight_envelope(X)
        for row, value, jac in ((ocp.C_HO, v, np.einsum("ki,kij->kj", dv, J_O)),
                                (ocp.C_HR, d2, J_d2),
                                (ocp.C_DHO, d * d, np.einsum("ki,kij->kj", 2 * d[:, None] * dd,
                                                             J_O)),
                                (ocp.C_ENV, e, J_e)):
            np.testing.assert_allclose(c[:, row], value, **close)
            np.testing.assert_allclose(J[:, row], jac, **close)

    def test_marker_rows_hold_only_near_the_person(self):
        """The chest markers' FoV rows bound c in REACH, WAIT, TRANSFER and
        RETREAT (the ball's bound of `fov_ball_lower_bound`), are free
        elsewhere, and are the chest centre's FoV rows (a point 0.17 m below
        the trunk's)."""
        dut = self.dut
        for phase in Phase:
            lb = dut.constraint_lower_bounds(phase)[ocp.C_MFOV]
            if phase in (Phase.REACH, Phase.WAIT, Phase.TRANSFER, Phase.RETREAT):
                np.testing.assert_allclose(lb, ot.fov_ball_lower_bound(
                    dut.marker_view.radius, *dut._fov_angles()))
                self.assertGreater(lb.min(), 0.1)
            else:
                self.assertTrue(np.all(lb == -np.inf), phase)
        c, _ = dut.state_constraints(self.X, dut.receiving_arm(self.x0), False)
        p_SC, _ = frames.trunk_in_camera(self.X, self.params.p_BS, self.params.R_BS,
                                     dut.marker_view.p_HtC)
        np.testing.assert_allclose(c[:, ocp.C_MFOV],
                                   ot.fov_constraints(p_SC, *dut._fov_angles())[0])
        with self.assertRaises(ConfigError) as cm:
            dataclasses.replace(weights.default_phase_weights()["REACH"],
                                marker_in_view="yes").validate()
        self.assertIn("marker_in_view", str(cm.exception))

    def test_condensed_sensitivities_match_simulation(self):
        dut = self.dut
        X_bar, g, G = dut.condense(self.x0, self.X, self.U, self.u_h)
        np.testing.assert_allclose(g, 0.0, atol=1e-12)  # on a simulated trajectory
        J_fd = fd_jacobian(lambda u: dut.simulate(self.x0, u.reshape(6, 4), self.u_h)
                           .reshape(-1), self.U.reshape(-1), h=1e-5)
        np.testing.assert_allclose(G.reshape(-1, 24), J_fd, atol=1e-6)
        # Off the trajectory, the defects enter g.
        X_off = self.X + 0.01
        _, g2, _ = dut.condense(self.x0, X_off, self.U, self.u_h)
        self.assertGreater(np.abs(g2).max(), 1e-3)

    def test_rotor_rate_rows_are_the_bounds_and_their_derivatives(self):
        """(23f): r_k = u_k / s(γ_k) within [γ̇_min, γ̇_max] is γ̇_min(γ_k) ≤ u_k ≤
        γ̇_max(γ_k); through the condensed states, ∂r/∂U by finite differences
        of the simulation (what the RTI and IPOPT's single shooting use)."""
        dut, prm = self.dut, self.params
        gam = dut.layout.gamma
        r, _, _ = dut.rotor_rate_rows(self.X, self.U)
        lo, hi = rotor_rate_bounds(self.X[:-1, gam], prm)
        np.testing.assert_allclose(r, self.U * prm.gamma_dot_max / hi, rtol=1e-12)
        inside = (r >= prm.gamma_dot_min) & (r <= prm.gamma_dot_max)
        np.testing.assert_array_equal(inside, (self.U >= lo) & (self.U <= hi))

    def test_condensed_rows_are_the_linearized_node_rows(self):
        """`condensed_rows` (what the RTI and IPOPT's single shooting
        constrain): on a simulated plan (g = 0) the values are the rows
        [c(x_k+1), γ_k+1, r_k] and ∂/∂U their finite differences through the
        simulation; off the dynamics (g ≠ 0) the values are each row's own
        linearization, c + ∂c/∂x g, γ + g_γ, r + ∂r/∂γ g_γ, in numpy."""
        dut = self.dut
        receiving = dut.receiving_arm(self.x0)
        gam, N, n, block = dut.layout.gamma, dut.N, dut.nu, ocp.NC + 2 * dut.nu

        def node_rows(X, U):
            c, _ = dut.state_constraints(X[1:], receiving, jacobian=False)
            return np.concatenate([c, X[1:, gam], dut.rotor_rate_rows(X, U)[0]], axis=1)

        _, g, G = dut.condense(self.x0, self.X, self.U, self.u_h)
        v, A = dut.condensed_rows(self.X, self.U, G, np.zeros_like(g), receiving)
        self.assertEqual(A.shape, (N, block, N * n))
        np.testing.assert_allclose(v, node_rows(self.X, self.U), rtol=1e-13, atol=1e-13)

        def rows(u):
            U = u.reshape(N, n)
            return node_rows(dut.simulate(self.x0, U, self.u_h), U).reshape(-1)

        np.testing.assert_allclose(A.reshape(N * block, N * n),
                                   fd_jacobian(rows, self.U.reshape(-1), h=1e-5), atol=2e-6)
        r_A = A[:, ocp.NC + n:]
        self.assertGreater(np.abs(r_A[3, :, :3 * n]).max(), 1e-3)  # r_k through γ_k
        np.testing.assert_array_equal(A[2, :, 3 * n:], 0.0)  # no input after node k

        X_bar = self.X + np.random.default_rng(7).normal(scale=0.05, size=self.X.shape)
        X_bar[0] = self.x0
        X_bar, g, G = dut.condense(self.x0, X_bar, self.U, self.u_h)
        self.assertGreater(np.abs(g).max(), 1e-3)
        v, A = dut.condensed_rows(X_bar, self.U, G, g, receiving)
        c, J_c = dut.state_constraints(X_bar, receiving)
        r, dr_du, dr_dg = dut.rotor_rate_rows(X_bar, self.U)
        np.testing.assert_allclose(v[:, :ocp.NC], c[1:] + np.einsum("kij,kj->ki", J_c[1:], g[1:]),
                                   rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(A[:, :ocp.NC], J_c[1:] @ G[1:], rtol=1e-12, atol=1e-12)
        np.testing.assert_array_equal(v[:, ocp.NC:ocp.NC + n], X_bar[1:, gam] + g[1:, gam])
        np.testing.assert_array_equal(A[:, ocp.NC:ocp.NC + n], G[1:, gam])
        np.testing.assert_allclose(v[:, ocp.NC + n:], r + dr_dg * g[:-1, gam], rtol=1e-14)
        expected = dr_dg[:, :, None] * G[:-1, gam]
        for k in range(N):
            expected[k, :, k * n:(k + 1) * n] += np.diag(dr_du[k])
        np.testing.assert_allclose(A[:, ocp.NC + n:], expected, rtol=1e-14, atol=1e-14)

    def test_condensed_residuals_are_the_residuals_through_the_states(self):
        """M_k = J_y,k G_k and r0_k = r_y,k + J_y,k g_k (`condensed_residuals`)
        against numpy's products, off the dynamics (g ≠ 0) and in a phase
        with every output weighed."""
        dut = self.dut
        receiving = dut.receiving_arm(self.x0)
        X_bar = self.X + np.random.default_rng(8).normal(scale=0.05, size=self.X.shape)
        X_bar, g, G = dut.condense(self.x0, X_bar, self.U, self.u_h)
        p = ocp.OcpParameters(self.x0, self.u_h, self.ref, Phase.REACH)
        r_y, J_y, _, _ = dut.residuals(X_bar, self.U, p, receiving)
        M, r0 = dut.condensed_residuals(J_y, r_y, G, g)
        np.testing.assert_allclose(M, J_y @ G, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(r0, r_y + np.einsum("kij,kj->ki", J_y, g), rtol=1e-12,
                                   atol=1e-12)
        self.assertGreater(np.abs(M).max(), 1e-2)

    def test_cost_per_task_sums(self):
        p = ocp.OcpParameters(self.x0, self.u_h, self.ref, Phase.APPROACH)
        total, per = self.dut.cost(self.X, self.U, p)
        self.assertEqual(set(per), set(weights.TASKS))
        np.testing.assert_allclose(total, sum(per.values()))
        self.assertEqual(per["ergonomics"], 0.0)  # off in APPROACH
        self.assertGreater(per["motion"], 0.0)
        # Each task's squares, from its slice of the outputs.
        r_y = np.random.default_rng(3).normal(size=(7, ocp.NY))
        r_u = np.arange(24.0)
        per = ocp.task_costs(r_y, r_u)
        for task, part in (("motion", r_y[:, ocp.Y_M]), ("safety", r_y[:, ocp.Y_S]),
                           ("ergonomics", r_y[:, ocp.Y_E]), ("visibility", r_y[:, ocp.Y_V]),
                           ("u_r", r_u)):
            np.testing.assert_allclose(per[task], np.sum(part ** 2), rtol=1e-13)
