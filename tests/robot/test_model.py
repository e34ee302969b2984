import unittest

import numpy as np

from handover.robot import model as gm
from handover.rotations import quat_multiply, quat_normalize, quat_to_rotation, skew

ARM = 0.25  # m
C = 0.016  # m, drag-to-thrust ratio


def _x_quadrotor(object_mass=0.25, p_BO=(0.35, 0.0, -0.06)):
    """A hand-built X quadrotor: arms at ±45°, ±135°, thrust along z_B."""
    angles = np.deg2rad([45.0, 135.0, -135.0, -45.0])
    p_BR = ARM * np.stack([np.cos(angles), np.sin(angles), np.zeros(4)], axis=-1)
    axes = np.tile([0.0, 0.0, 1.0], (4, 1))
    spin = np.array([1.0, -1.0, 1.0, -1.0])
    G_f, G_tau = gm.allocation_matrices(p_BR, axes, spin, C)
    return gm.GtmrParams(
        mass=1.2, inertia=np.diag([0.0096, 0.011, 0.0183]), G_f=G_f, G_tau=G_tau,
        gamma_min=np.zeros(4), gamma_max=np.full(4, 8.0), gamma_dot_min=np.full(4, -60.0),
        gamma_dot_max=np.full(4, 60.0), p_BO=np.array(p_BO), object_mass=object_mass)


def _tilted_hexarotor(tilt_deg=25.0):
    angles = np.deg2rad(30.0 + 60.0 * np.arange(6))
    tilt = np.deg2rad(tilt_deg) * np.array([1, -1, 1, -1, 1, -1])
    radial = np.stack([np.cos(angles), np.sin(angles), np.zeros(6)], axis=-1)
    tangential = np.stack([-np.sin(angles), np.cos(angles), np.zeros(6)], axis=-1)
    # Rotating z_B about the arm axis (radial) by the tilt angle.
    axes = np.cos(tilt)[:, None] * [0.0, 0.0, 1.0] - np.sin(tilt)[:, None] * tangential
    G_f, G_tau = gm.allocation_matrices(0.3 * radial, axes, [1, -1, 1, -1, 1, -1], 0.016)
    rng = np.random.default_rng(3)
    M = rng.normal(size=(3, 3))
    return gm.GtmrParams(
        mass=2.0, inertia=np.diag([0.028, 0.03, 0.053]) + 1e-3 * (M @ M.T), G_f=G_f,
        G_tau=G_tau, gamma_min=np.zeros(6), gamma_max=np.full(6, 10.0),
        gamma_dot_min=np.full(6, -60.0), gamma_dot_max=np.full(6, 60.0),
        p_BO=np.array([0.5, 0.1, -0.06]), R_BO=quat_to_rotation(quat_normalize([1, .2, -.1, .3])),
        object_mass=0.25)


def _random_states(rng, params, batch):
    x = rng.normal(size=batch + (gm.state_size(params.n),))
    x[..., gm.Q_WB] = quat_normalize(x[..., gm.Q_WB])
    x[..., gm.gamma_slice(params.n)] = rng.uniform(0.0, 8.0, size=batch + (params.n,))
    return x


class TestLayout(unittest.TestCase):
    def test_slices_and_names(self):
        self.assertEqual(gm.state_size(6), 19)
        self.assertEqual(gm.gamma_slice(6), slice(13, 19))
        names = gm.robot_state_names(4)
        self.assertEqual(len(names), 17)
        self.assertEqual(names[gm.Q_WB.start], "q_WB_w")
        self.assertEqual(names[gm.W_BB.stop - 1], "w_BB_z")
        self.assertEqual(names[13:], ["gamma_0", "gamma_1", "gamma_2", "gamma_3"])
        view = gm.robot_state_view(4)(np.arange(17.0))
        self.assertEqual(view.gamma_2, 15.0)
        self.assertEqual(view.v_WB_x, 7.0)


class TestAllocation(unittest.TestCase):
    def test_x_quadrotor_by_hand(self):
        dut = _x_quadrotor()
        a = ARM / np.sqrt(2.0)
        # Thrust f along z_B at p = (px, py, 0): moment p × f z = (py f, -px f, 0),
        # plus the drag reaction spin c f z.
        G_f_expected = np.array([[0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1]], float)
        G_tau_expected = np.array([[a, a, -a, -a],
                                   [-a, a, a, -a],
                                   [C, -C, C, -C]])
        np.testing.assert_allclose(dut.G_f, G_f_expected, atol=1e-15)
        np.testing.assert_allclose(dut.G_tau, G_tau_expected, atol=1e-15)
        self.assertEqual(np.linalg.matrix_rank(dut.allocation), 4)

    def test_tilted_hexarotor_rank_6(self):
        dut = _tilted_hexarotor()
        self.assertEqual(np.linalg.matrix_rank(dut.allocation, tol=1e-6), 6)
        self.assertGreater(np.linalg.svd(dut.allocation, compute_uv=False)[-1], 0.05)
        # Untilted, the same hexarotor is collinear: rank 4.
        self.assertEqual(np.linalg.matrix_rank(_tilted_hexarotor(0.0).allocation), 4)

    def test_general_rotor_column(self):
        p, a = np.array([0.1, -0.2, 0.05]), np.array([0.3, 0.4, 0.866])
        G_f, G_tau = gm.allocation_matrices(p[None], a[None], [-1.0], [0.02])
        a_unit = a / np.linalg.norm(a)
        np.testing.assert_allclose(G_f[:, 0], a_unit, atol=1e-15)
        np.testing.assert_allclose(G_tau[:, 0], np.cross(p, a_unit) - 0.02 * a_unit, atol=1e-15)


class TestDynamics(unittest.TestCase):
    def setUp(self):
        self.rng = np.random.default_rng(0)

    def test_hover_zero_derivatives(self):
        for dut_params in (_x_quadrotor(), _tilted_hexarotor()):
            gamma = gm.hover_gamma(dut_params)
            for yaw in (0.0, 1.2):
                x = gm.hover_state(dut_params, p_WB=[1.0, -2.0, 1.5], yaw=yaw)
                np.testing.assert_allclose(x[gm.gamma_slice(dut_params.n)], gamma)
                xdot = gm.gtmr_dynamics(x, np.zeros(dut_params.n), dut_params)
                np.testing.assert_allclose(xdot, 0.0, atol=1e-9)

    def test_leveling_gamma(self):
        """At a level hover it is hover_gamma; rolled, pitched or turning, the
        angular acceleration it gives in (3c) opposes the tilt and the rate,
        and the heading is left alone."""
        for dut_params in (_x_quadrotor(), _tilted_hexarotor()):
            x = gm.hover_state(dut_params, p_WB=[0.0, 0.0, 1.5], yaw=0.7)
            np.testing.assert_allclose(gm.leveling_gamma(x, dut_params),
                                       gm.hover_gamma(dut_params), atol=1e-9)
            for axis in range(2):  # 10° about x_B, then y_B
                y = x.copy()
                dq = np.zeros(4)
                dq[0], dq[1 + axis] = np.cos(np.radians(5.0)), np.sin(np.radians(5.0))
                y[gm.Q_WB] = quat_normalize(quat_multiply(x[gm.Q_WB], dq))
                y[gm.gamma_slice(dut_params.n)] = gm.leveling_gamma(y, dut_params)
                w_dot = gm.gtmr_dynamics(y, np.zeros(dut_params.n), dut_params)[gm.W_BB]
                self.assertLess(w_dot[axis], 0.0)
                self.assertLess(abs(w_dot[2]), 1e-6 + 0.01 * abs(w_dot[axis]))
            # Rolled 40° with the tool: its weight's moment about z_B must not
            # take every rotor to a bound (yaw comes last), and the roll is
            # still corrected.
            y = x.copy()
            y[gm.Q_WB] = quat_normalize(quat_multiply(
                x[gm.Q_WB], [np.cos(np.radians(20.0)), np.sin(np.radians(20.0)), 0, 0]))
            gamma = gm.leveling_gamma(y, dut_params)
            at_bound = ((gamma <= dut_params.gamma_min + 1e-9)
                        | (gamma >= dut_params.gamma_max - 1e-9))
            self.assertFalse(np.all(at_bound), gamma)
            y[gm.gamma_slice(dut_params.n)] = gamma
            self.assertLess(gm.gtmr_dynamics(y, np.zeros(dut_params.n),
                                             dut_params)[gm.W_BB][0], 0.0)
            z = x.copy()  # level, rolling at 2 rad/s: braked
            z[gm.W_BB] = [2.0, 0.0, 0.0]
            z[gm.gamma_slice(dut_params.n)] = gm.leveling_gamma(z, dut_params)
            self.assertLess(gm.gtmr_dynamics(z, np.zeros(dut_params.n),
                                             dut_params)[gm.W_BB][0], 0.0)

    def test_hover_gamma_quadrotor_by_hand(self):
        params = _x_quadrotor(object_mass=0.25, p_BO=(0.35, 0.0, -0.06))
        # Total thrust carries robot and object; the object's pitch moment
        # 0.35 * m_o g is balanced by the front pair pushing harder.
        W = (1.2 + 0.25) * 9.81
        delta = 0.35 * 0.25 * 9.81 / (4 * ARM / np.sqrt(2.0))
        np.testing.assert_allclose(gm.hover_gamma(params),
                                   W / 4 + delta * np.array([1, -1, -1, 1]), atol=1e-12)

    def test_without_object_weight_the_robot_falls_less(self):
        params = _x_quadrotor()
        x = gm.hover_state(params)
        # The same hover thrust with an explicit zero wrench: the robot accelerates
        # up by m_o g / m and pitches back (the object's moment is gone).
        xdot = gm.gtmr_dynamics(x, np.zeros(4), params, f_O_O=np.zeros(3), tau_O_O=np.zeros(3))
        np.testing.assert_allclose(xdot[gm.V_WB], [0, 0, 0.25 * 9.81 / 1.2], atol=1e-12)
        tau = -np.cross(params.p_BO, [0, 0, -0.25 * 9.81])
        np.testing.assert_allclose(xdot[gm.W_BB], np.linalg.solve(params.inertia, tau),
                                   atol=1e-12)

    def test_explicit_weight_equals_default(self):
        params = _tilted_hexarotor()
        x = _random_states(self.rng, params, (5,))
        q = x[..., gm.Q_WB]
        R_WO = quat_to_rotation(q) @ params.R_BO
        f_O_O = np.einsum("...ji,j->...i", R_WO, [0, 0, -0.25 * 9.81])
        u = self.rng.normal(size=(5, 6))
        np.testing.assert_allclose(gm.gtmr_dynamics(x, u, params, f_O_O=f_O_O),
                                   gm.gtmr_dynamics(x, u, params), atol=1e-12)

    def test_object_wrench_formula(self):
        params = _tilted_hexarotor()
        q = quat_normalize(self.rng.normal(size=4))
        f, tau = self.rng.normal(size=(2, 3))
        f_W, tau_B = gm.object_wrench_B(q, params, f, tau)
        R_WB = quat_to_rotation(q)
        np.testing.assert_allclose(f_W, R_WB @ params.R_BO @ f, atol=1e-12)
        expected = skew(params.p_BO) @ params.R_BO @ f + params.R_BO @ tau
        np.testing.assert_allclose(tau_B, expected, atol=1e-12)

    def test_rigid_body_terms_by_hand(self):
        params = _tilted_hexarotor()
        x = _random_states(self.rng, params, ())
        u = self.rng.normal(size=6)
        xdot = gm.gtmr_dynamics(x, u, params)
        q, v, w, gamma = x[3:7], x[7:10], x[10:13], x[13:]
        R = quat_to_rotation(q)
        m, J = params.mass, params.inertia
        weight = np.array([0, 0, -0.25 * 9.81])
        np.testing.assert_allclose(xdot[0:3], v)
        wq = np.array([-q[1:] @ w, *(q[0] * w + np.cross(q[1:], w))]) * 0.5
        np.testing.assert_allclose(xdot[3:7], wq, atol=1e-14)
        np.testing.assert_allclose(
            xdot[7:10], [0, 0, -9.81] + (R @ params.G_f @ gamma + weight) / m, atol=1e-12)
        torque = (-np.cross(w, J @ w) + params.G_tau @ gamma
                  + np.cross(params.p_BO, R.T @ weight))
        np.testing.assert_allclose(xdot[10:13], np.linalg.solve(J, torque), atol=1e-12)
        np.testing.assert_allclose(xdot[13:], u)

    def test_batched_equals_loop(self):
        params = _tilted_hexarotor()
        x = _random_states(self.rng, params, (3, 4))
        u = self.rng.normal(size=(3, 4, 6))
        xdot = gm.gtmr_dynamics(x, u, params)
        A, B = gm.gtmr_dynamics_jacobian(x, u, params)
        self.assertEqual(xdot.shape, (3, 4, 19))
        self.assertEqual(A.shape, (3, 4, 19, 19))
        self.assertEqual(B.shape, (3, 4, 19, 6))
        for i in range(3):
            for j in range(4):
                np.testing.assert_allclose(xdot[i, j], gm.gtmr_dynamics(x[i, j], u[i, j], params))
                A_ij, _ = gm.gtmr_dynamics_jacobian(x[i, j], u[i, j], params)
                np.testing.assert_allclose(A[i, j], A_ij)
        # One u broadcast over a batch of states.
        np.testing.assert_allclose(gm.gtmr_dynamics(x, u[0, 0], params)[2, 3],
                                   gm.gtmr_dynamics(x[2, 3], u[0, 0], params))
        # A wrench per state, or one for all; the one-state path is the same kernel.
        f, tau = self.rng.normal(size=(2, 3, 4, 3))
        xdot = gm.gtmr_dynamics(x, u, params, f, tau)
        one_f = gm.gtmr_dynamics(x, u, params, f[1, 2])
        for i in range(3):
            for j in range(4):
                np.testing.assert_array_equal(
                    xdot[i, j], gm.gtmr_dynamics(x[i, j], u[i, j], params, f[i, j], tau[i, j]))
                np.testing.assert_array_equal(
                    one_f[i, j], gm.gtmr_dynamics(x[i, j], u[i, j], params, f[1, 2]))
        # A strided view of states is read as its values.
        np.testing.assert_array_equal(gm.gtmr_dynamics(x[:, ::2], u[:, ::2], params),
                                      gm.gtmr_dynamics(x[:, ::2].copy(), u[:, ::2].copy(),
                                                       params))

    def test_jacobian_matches_finite_differences(self):
        for params in (_x_quadrotor(), _tilted_hexarotor()):
            n, nx = params.n, gm.state_size(params.n)
            x = _random_states(self.rng, params, (7,))
            u = self.rng.normal(size=(7, n))
            A, B = gm.gtmr_dynamics_jacobian(x, u, params)
            h = 1e-6
            # Central differences, all states of the batch at once.
            A_fd = np.empty_like(A)
            for k in range(nx):
                dx = np.zeros(nx)
                dx[k] = h
                A_fd[..., k] = (gm.gtmr_dynamics(x + dx, u, params)
                                - gm.gtmr_dynamics(x - dx, u, params)) / (2 * h)
            B_fd = np.empty_like(B)
            for k in range(n):
                du = np.zeros(n)
                du[k] = h
                B_fd[..., k] = (gm.gtmr_dynamics(x, u + du, params)
                                - gm.gtmr_dynamics(x, u - du, params)) / (2 * h)
            np.testing.assert_allclose(A, A_fd, atol=1e-6)
            np.testing.assert_allclose(B, B_fd, atol=1e-8)
            # The object's moment makes ∂ω̇/∂q non-zero: the test exercises it.
            self.assertGreater(np.abs(A[..., gm.W_BB, gm.Q_WB]).max(), 1.0)

    def test_hover_unreachable_raises(self):
        params = _x_quadrotor(p_BO=(0.3, 0.0, -0.06))
        # A quadrotor whose rotors all sit at x = 0 cannot balance the object's moment.
        G_f, G_tau = gm.allocation_matrices(
            [[0, .2, 0], [0, -.2, 0], [0, .3, 0], [0, -.3, 0]], np.tile([0, 0, 1.0], (4, 1)),
            [1, -1, -1, 1], C)
        bad = gm.GtmrParams(**{**{f: getattr(params, f) for f in (
            "mass", "inertia", "gamma_min", "gamma_max", "gamma_dot_min", "gamma_dot_max",
            "p_BO", "object_mass")}, "G_f": G_f, "G_tau": G_tau})
        with self.assertRaisesRegex(ValueError, "cannot hover"):
            gm.hover_gamma(bad)

    def test_params_are_read_only_and_checked(self):
        dut = _x_quadrotor()
        with self.assertRaises(ValueError):
            dut.G_f[0, 0] = 1.0
        with self.assertRaisesRegex(ValueError, "gamma_max"):
            gm.GtmrParams(mass=1.0, inertia=np.eye(3), G_f=dut.G_f, G_tau=dut.G_tau,
                          gamma_min=np.zeros(4), gamma_max=np.zeros(3),
                          gamma_dot_min=np.zeros(4), gamma_dot_max=np.zeros(4))
