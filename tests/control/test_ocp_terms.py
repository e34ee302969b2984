import unittest

import numpy as np

from handover import frames
from handover.robot import model as gm
from handover.control import ocp_terms as ot
from handover import rotations as rot
from numerical import fd_jacobian

N_ROTORS = 4
NX = 17 + N_ROTORS


def random_states(rng, m, n=N_ROTORS):
    """m random controller states x = [x_r, x_h] (unit quaternions)."""
    L = frames.StateLayout(n)
    x = rng.normal(size=(m, L.nx))
    x[:, L.Q_WB] = rot.quat_normalize(x[:, L.Q_WB])
    x[:, L.P_WB] *= 2.0
    x[:, L.gamma] = rng.uniform(2.0, 6.0, size=(m, n))
    x[:, L.psi] = rng.uniform(-np.pi, np.pi, size=m)
    return x


def quadrotor_params(object_mass=0.25):
    """A hand-built X quadrotor (thrust along z_B, arms at ±45°, ±135°)."""
    angles = np.deg2rad([45.0, 135.0, -135.0, -45.0])
    p_BR = 0.25 * np.stack([np.cos(angles), np.sin(angles), np.zeros(4)], axis=-1)
    G_f, G_tau = gm.allocation_matrices(p_BR, np.tile([0.0, 0.0, 1.0], (4, 1)),
                                        [1.0, -1.0, 1.0, -1.0], 0.016)
    return gm.GtmrParams(
        mass=1.2, inertia=np.diag([0.0096, 0.011, 0.0183]), G_f=G_f, G_tau=G_tau,
        gamma_min=np.zeros(4), gamma_max=np.full(4, 8.0),
        gamma_dot_min=np.full(4, -60.0), gamma_dot_max=np.full(4, 60.0),
        p_BO=np.array([0.35, 0.0, -0.06]), object_mass=object_mass)




class TestMotionOutputs(unittest.TestCase):
    def setUp(self):
        self.rng = np.random.default_rng(1)
        self.x = random_states(self.rng, 5)
        self.u_h = self.rng.normal(size=(5, 4))

    def test_relative_pose_matches_definition(self):
        L = frames.StateLayout(N_ROTORS)
        p, _, q, _ = frames.trunk_relative_pose(self.x)
        for i in range(5):
            R_Ht = rot.yaw_rotation(self.x[i, L.psi])
            R_B = rot.quat_to_rotation(self.x[i, L.Q_WB])
            np.testing.assert_allclose(
                p[i], R_Ht.T @ (self.x[i, 0:3] - self.x[i, L.p_WHt]), atol=1e-12)
            np.testing.assert_allclose(rot.quat_to_rotation(q[i]), R_Ht.T @ R_B,
                                       atol=1e-12)

    def test_relative_velocity_is_time_derivative_of_relative_pose(self):
        # Independent check of (8a), (8b): move the robot and the person along
        # their velocities for a small dt and difference (7).
        L = frames.StateLayout(N_ROTORS)
        dt = 1e-6
        for i in range(5):
            x, u_h = self.x[i], self.u_h[i]
            x2 = x.copy()
            x2[L.P_WB] += dt * x[L.V_WB]
            x2[L.Q_WB] += dt * rot.quat_derivative(x[L.Q_WB], x[L.W_BB])
            x2[L.p_WHt] += dt * u_h[0:3]
            x2[L.psi] += dt * u_h[3]
            xm = x.copy()
            xm[L.P_WB] -= dt * x[L.V_WB]
            xm[L.Q_WB] -= dt * rot.quat_derivative(x[L.Q_WB], x[L.W_BB])
            xm[L.p_WHt] -= dt * u_h[0:3]
            xm[L.psi] -= dt * u_h[3]
            p2, _, q2, _ = frames.trunk_relative_pose(x2)
            pm, _, qm, _ = frames.trunk_relative_pose(xm)
            v, _, w, _ = frames.trunk_relative_velocity(x, u_h)
            # (8a) is Ht_v_B = d/dt(Ht_p_B).
            np.testing.assert_allclose(v, (p2 - pm) / (2 * dt), atol=1e-6)
            # (8b): S(w) = Ht_R_Bᵀ d/dt(Ht_R_B).
            Rdot = (rot.quat_to_rotation(q2) - rot.quat_to_rotation(qm)) / (2 * dt)
            _, _, q, _ = frames.trunk_relative_pose(x)
            S = rot.quat_to_rotation(q).T @ Rdot
            np.testing.assert_allclose(S, rot.skew(w), atol=1e-6)

    def test_relative_angular_velocity_matches_eq_8b_literally(self):
        L = frames.StateLayout(N_ROTORS)
        for i in range(5):
            x, u_h = self.x[i], self.u_h[i]
            R_Ht = rot.yaw_rotation(x[L.psi])
            R_B = rot.quat_to_rotation(x[L.Q_WB])
            w_Ht = np.array([0.0, 0.0, u_h[3]])
            w_HtW = R_Ht.T @ (-w_Ht)  # (9)
            w_B = R_B @ x[L.W_BB]  # world-frame body rate
            S = (R_Ht.T @ R_B).T @ (rot.skew(w_HtW) @ R_Ht.T @ R_B
                                    + R_Ht.T @ (rot.skew(w_B) @ R_B))  # (8b)
            _, _, w, _ = frames.trunk_relative_velocity(x, u_h)
            np.testing.assert_allclose(rot.skew(w), S, atol=1e-12)

    def test_motion_output_jacobian(self):
        y, J = ot.motion_output(self.x, self.u_h)
        self.assertEqual(y.shape, (5, 13))
        for i in range(5):
            J_fd = fd_jacobian(lambda x: ot.motion_output(x, self.u_h[i])[0], self.x[i])
            np.testing.assert_allclose(J[i], J_fd, atol=1e-7)

    def test_align_quaternion_reference(self):
        q = rot.quat_normalize(self.rng.normal(size=(3, 4)))
        ref = np.stack([q[0], -q[1], q[2] * 0.9])
        out = ot.align_quaternion_reference(ref, q)
        np.testing.assert_allclose(out, np.stack([q[0], q[1], q[2] * 0.9]))


class TestSafetyAndVisibility(unittest.TestCase):
    def setUp(self):
        self.rng = np.random.default_rng(2)
        self.x = random_states(self.rng, 6)
        self.R_BS = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
        self.p_BS = np.array([0.1, 0.0, 0.02])

    def test_safety_value_and_jacobian(self):
        L = frames.StateLayout(N_ROTORS)
        d_g, eps, gap = 0.6, 0.05, 0.05
        y, J = ot.safety_output(self.x, d_g, eps, gap)
        for i in range(6):
            d = np.linalg.norm(self.x[i, 0:2] - self.x[i, L.p_WHt][:2])
            if d - d_g > gap:
                np.testing.assert_allclose(y[i], eps / (d - d_g), rtol=1e-12)
            J_fd = fd_jacobian(lambda x: ot.safety_output(x, d_g, eps, gap)[0],
                               self.x[i])
            np.testing.assert_allclose(J[i], J_fd[0], atol=1e-6)

    def test_safety_by_guard_is_central_differences(self):
        """`safety_output_by_guard` against central differences of
        `safety_output` in d_g, on either side of the tangent's switch."""
        L = frames.StateLayout(N_ROTORS)
        x = np.tile(self.x[0], (4, 1))
        x[:, L.p_WHt] = 0.0
        x[:, 0:3] = np.array([[r, 0.0, 0.0] for r in [0.3, 0.63, 0.7, 1.5]])
        slope = ot.safety_output_by_guard(x, 0.6, 0.05, 0.05)
        h = 1e-6
        fd = (ot.safety_output(x, 0.6 + h, 0.05, 0.05)[0]
              - ot.safety_output(x, 0.6 - h, 0.05, 0.05)[0]) / (2 * h)
        np.testing.assert_allclose(slope, fd, rtol=1e-6)
        np.testing.assert_allclose(ot.safety_output_by_guard(x, [0.6, 0.5, 0.6, 0.6], 0.05,
                                                             0.05)[1],
                                   0.05 / 0.13 ** 2, rtol=1e-12)  # d_g per state

    def test_safety_is_finite_and_increasing_inside_guard(self):
        L = frames.StateLayout(N_ROTORS)
        x = np.tile(self.x[0], (5, 1))
        x[:, L.p_WHt] = 0.0
        x[:, 0:3] = np.array([[r, 0.0, 0.0] for r in [0.0, 0.3, 0.6, 0.64, 0.7]])
        y, J = ot.safety_output(x, 0.6, 0.05, 0.05)
        self.assertTrue(np.all(np.isfinite(y)) and np.all(np.isfinite(J)))
        self.assertTrue(np.all(np.diff(y) < 0))  # bigger as the robot comes in
        # C¹ at the switch gap = min_gap.
        xs = np.tile(x[0], (2, 1))
        xs[:, 0] = [0.65 - 1e-7, 0.65 + 1e-7]
        ys, Js = ot.safety_output(xs, 0.6, 0.05, 0.05)
        np.testing.assert_allclose(ys[0], ys[1], atol=1e-5)
        np.testing.assert_allclose(Js[0], Js[1], atol=1e-4)

    def test_planar_distance_jacobian(self):
        for i in range(6):
            _, J = ot.planar_distance_squared(self.x[i])
            J_fd = fd_jacobian(lambda x: ot.planar_distance_squared(x)[0], self.x[i])
            np.testing.assert_allclose(J, J_fd[0], atol=1e-6)

    def test_trunk_in_camera_and_cosine(self):
        L = frames.StateLayout(N_ROTORS)
        p, J = frames.trunk_in_camera(self.x, self.p_BS, self.R_BS)
        yv, Jv, c = ot.visibility_output(self.x, self.p_BS, self.R_BS)
        for i in range(6):
            x = self.x[i]
            R_WB = rot.quat_to_rotation(x[L.Q_WB])
            p_WS = x[0:3] + R_WB @ self.p_BS
            R_WS = R_WB @ self.R_BS
            expected = R_WS.T @ (x[L.p_WHt] - p_WS)
            np.testing.assert_allclose(p[i], expected, atol=1e-12)
            cos = expected @ (R_WS.T @ (R_WS[:, 2])) / np.linalg.norm(expected)
            np.testing.assert_allclose(c[i], cos, atol=1e-12)
            np.testing.assert_allclose(
                J[i], fd_jacobian(lambda x: frames.trunk_in_camera(x, self.p_BS,
                                                               self.R_BS)[0], x),
                atol=1e-7)
            np.testing.assert_allclose(
                Jv[i], fd_jacobian(lambda x: ot.visibility_output(
                    x, self.p_BS, self.R_BS)[0], x)[0], atol=1e-7)

    def test_point_on_trunk_in_camera(self):
        """A point fixed on the trunk (R_z(ψ) Ht_p_P from p_Ht): the hand
        formula, and the Jacobian by finite differences (ψ included)."""
        L = frames.StateLayout(N_ROTORS)
        p_HtP = np.array([0.15, -0.05, -0.17])
        p, J = frames.trunk_in_camera(self.x, self.p_BS, self.R_BS, p_HtP)
        for i in range(6):
            x = self.x[i]
            R_WB = rot.quat_to_rotation(x[L.Q_WB])
            R_WS = R_WB @ self.R_BS
            p_WP = x[L.p_WHt] + rot.yaw_rotation(x[L.psi]) @ p_HtP
            np.testing.assert_allclose(p[i], R_WS.T @ (p_WP - x[0:3] - R_WB @ self.p_BS),
                                       atol=1e-12)
            J_fd = fd_jacobian(lambda x: frames.trunk_in_camera(x, self.p_BS, self.R_BS,
                                                            p_HtP)[0], x)
            np.testing.assert_allclose(J[i], J_fd, atol=1e-7)
            self.assertGreater(np.abs(J[i][:, L.psi]).max(), 1e-3)  # ψ moves the point

    def test_fov_ball_bound_keeps_the_whole_ball_inside(self):
        """G_i · p ≥ r |G_i| for all four rows iff every point of the ball of
        radius r about p is inside the pyramid: sampled on the sphere, and the
        sphere's point farthest out of a failing row is outside."""
        a_h, a_v, r = np.radians(58.0), np.radians(45.0), 0.13
        lb = ot.fov_ball_lower_bound(r, a_h, a_v)
        dirs = self.rng.normal(size=(2000, 3))
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        centres = self.rng.uniform([-0.6, -0.5, 0.1], [0.6, 0.5, 1.5], size=(300, 3))
        g, G = ot.fov_constraints(centres, a_h, a_v)
        ok = np.all(g >= lb, axis=1)
        self.assertTrue(0 < ok.sum() < len(centres))
        for c, inside, gi in zip(centres, ok, g):
            sphere = c + r * dirs
            if inside:
                self.assertGreaterEqual(ot.fov_constraints(sphere, a_h, a_v)[0].min(), -1e-12)
            else:
                i = int(np.argmin(gi - lb))
                worst = c - r * G[i] / np.linalg.norm(G[i])
                self.assertLess(ot.fov_constraints(worst, a_h, a_v)[0][i], 0.0)
        np.testing.assert_array_equal(ot.fov_ball_lower_bound(0.0, a_h, a_v), 0.0)
        with self.assertRaisesRegex(Exception, "radius"):
            ot.fov_ball_lower_bound(-0.1, a_h, a_v)

    def test_fov_product_form_matches_ratio_form(self):
        a_h, a_v = np.radians(80.0), np.radians(60.0)
        pts = self.rng.normal(size=(200, 3))
        g, G = ot.fov_constraints(pts, a_h, a_v)
        inside = np.all(g >= 0, axis=-1)
        with np.errstate(divide="ignore"):
            ratio = ((pts[:, 2] > 0) & (np.abs(pts[:, 0] / pts[:, 2]) <= np.tan(a_h / 2))
                     & (np.abs(pts[:, 1] / pts[:, 2]) <= np.tan(a_v / 2)))
        np.testing.assert_array_equal(inside, ratio)
        self.assertTrue(0 < inside.sum() < 200)
        np.testing.assert_allclose(G @ pts[0], g[0])

    def test_object_in_shoulder(self):
        L = frames.StateLayout(N_ROTORS)
        p_BO = np.array([0.3, 0.3, -0.05])
        p_HtHs = np.array([0.0, -0.2, 0.0])
        R_HtHs = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
        p, J = frames.object_in_shoulder(self.x, p_BO, p_HtHs, R_HtHs)
        for i in range(6):
            x = self.x[i]
            p_WO = x[0:3] + rot.quat_to_rotation(x[L.Q_WB]) @ p_BO
            R_WHs = rot.yaw_rotation(x[L.psi]) @ R_HtHs
            p_WHs = x[L.p_WHt] + rot.yaw_rotation(x[L.psi]) @ p_HtHs
            np.testing.assert_allclose(p[i], R_WHs.T @ (p_WO - p_WHs), atol=1e-12)
            np.testing.assert_allclose(
                J[i], fd_jacobian(lambda x: frames.object_in_shoulder(
                    x, p_BO, p_HtHs, R_HtHs)[0], x), atol=1e-7)


    def test_flight_envelope(self):
        """c_0 is z_W · z_B of the rotation matrix (an independent formula);
        the rates are ±W_BB; the Jacobian is the finite differences'."""
        L = frames.StateLayout(N_ROTORS)
        c, J = ot.flight_envelope(self.x)
        self.assertEqual(c.shape, (len(self.x), ot.ENVELOPE_ROWS))
        for i in range(6):
            x = self.x[i]
            R = rot.quat_to_rotation(x[L.Q_WB])
            self.assertAlmostEqual(c[i, 0], R[2, 2], places=12)
            np.testing.assert_allclose(c[i, 1:4], x[L.W_BB])
            np.testing.assert_allclose(c[i, 4:7], -x[L.W_BB])
            np.testing.assert_allclose(
                J[i], fd_jacobian(lambda x: ot.flight_envelope(x)[0], x), atol=1e-7)
        # A 30° roll (about x_W) with body rates (1, -2.5, 0.5): tilt 30°, rate 2.5.
        x = self.x[0].copy()
        x[L.Q_WB] = [np.cos(np.radians(15.0)), np.sin(np.radians(15.0)), 0.0, 0.0]
        x[L.W_BB] = [1.0, -2.5, 0.5]
        tilt, rate = ot.tilt_and_rate(x)
        self.assertAlmostEqual(np.degrees(tilt), 30.0, places=9)
        self.assertAlmostEqual(rate, 2.5)


class TestModel(unittest.TestCase):
    def setUp(self):
        self.rng = np.random.default_rng(3)
        self.params = quadrotor_params()
        self.x = random_states(self.rng, 4)
        self.x[:, 7:13] *= 0.5
        self.u = self.rng.normal(size=(4, 4)) * 10.0
        self.u_h = self.rng.normal(size=(4, 4)) * 0.5

    def test_combined_dynamics(self):
        L = frames.StateLayout(4)
        xdot = ot.combined_dynamics(self.x, self.u, self.u_h, self.params)
        np.testing.assert_allclose(xdot[:, L.x_r], gm.gtmr_dynamics(
            self.x[:, L.x_r], self.u, self.params))
        np.testing.assert_allclose(xdot[:, L.x_h], self.u_h)
        A, B = ot.combined_dynamics_jacobian(self.x, self.u, self.params)
        for i in range(4):
            np.testing.assert_allclose(A[i], fd_jacobian(
                lambda x: ot.combined_dynamics(x, self.u[i], self.u_h[i], self.params),
                self.x[i]), atol=1e-6)
            np.testing.assert_allclose(B[i], fd_jacobian(
                lambda u: ot.combined_dynamics(self.x[i], u, self.u_h[i], self.params),
                self.u[i]), atol=1e-6)

    def test_rk4_of_one_state_equals_its_row_of_a_batch(self):
        # The one-state path (no broadcast) gives the batch's values bit for
        # bit, and leaves its inputs writable.
        for normalize in (False, True):
            xn, A, B = ot.rk4_step(self.x, self.u, self.u_h, 0.05, self.params, normalize)
            for i in range(4):
                x, u, u_h = self.x[i].copy(), self.u[i].copy(), self.u_h[i].copy()
                one = ot.rk4_step(x, u, u_h, 0.05, self.params, normalize)
                for a, b in zip(one, (xn[i], A[i], B[i])):
                    np.testing.assert_array_equal(a, b)
                np.testing.assert_array_equal(ot.rk4_step(
                    x, u, u_h, 0.05, self.params, normalize, jacobian=False), xn[i])
                self.assertTrue(x.flags.writeable and u.flags.writeable)

    def test_rk4_jacobians_match_finite_differences(self):
        h = 0.05
        for normalize in (False, True):
            xn, A, B = ot.rk4_step(self.x, self.u, self.u_h, h, self.params, normalize)
            np.testing.assert_allclose(xn, ot.rk4_step(
                self.x, self.u, self.u_h, h, self.params, normalize, jacobian=False))
            for i in range(4):
                f_x = lambda x: ot.rk4_step(x, self.u[i], self.u_h[i], h, self.params,
                                            normalize, jacobian=False)
                f_u = lambda u: ot.rk4_step(self.x[i], u, self.u_h[i], h, self.params,
                                            normalize, jacobian=False)
                np.testing.assert_allclose(A[i], fd_jacobian(f_x, self.x[i]), atol=1e-6)
                np.testing.assert_allclose(B[i], fd_jacobian(f_u, self.u[i]), atol=1e-6)

    def test_rk4_is_fourth_order_and_human_is_exact(self):
        L = frames.StateLayout(4)
        x0, u, u_h = self.x[0], self.u[0], self.u_h[0]

        def integrate(h, steps):
            x = x0
            for _ in range(steps):
                x = ot.rk4_step(x, u, u_h, h, self.params, False, jacobian=False)
            return x

        fine = integrate(0.2 / 256, 256)
        e1 = np.linalg.norm(integrate(0.1, 2) - fine)
        e2 = np.linalg.norm(integrate(0.05, 4) - fine)
        self.assertGreater(e1 / e2, 12.0)  # 16 for a 4th-order method
        np.testing.assert_allclose(integrate(0.05, 4)[L.x_h], x0[L.x_h] + 0.2 * u_h,
                                   atol=1e-12)

    def test_rk4_normalization_keeps_unit_quaternion(self):
        L = frames.StateLayout(4)
        xn, _, _ = ot.rk4_step(self.x, self.u, self.u_h, 0.05, self.params)
        np.testing.assert_allclose(np.linalg.norm(xn[:, L.Q_WB], axis=-1), 1.0,
                                   atol=1e-14)
        raw = ot.rk4_step(self.x, self.u, self.u_h, 0.05, self.params, False,
                          jacobian=False)
        np.testing.assert_allclose(xn, raw, atol=1e-4)  # |ω| ~ 1 rad/s here


if __name__ == "__main__":
    unittest.main()
