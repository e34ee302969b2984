import unittest

import numpy as np

from handover import frames
from handover.human import arm as ha
from handover.config import ConfigError, load_config
from handover.rotations import wrap_angle
from numerical import numerical_jacobian

G = 9.81


def independent_potential(q, arm):
    """U from 3D geometry: link CoMs built with rotation matrices in F_Hs, gravity
    −9.81 z_W rotated into F_Hs through R_HtHs (not the planar formula of the module)."""
    g_Hs = frames.R_HtHs.T @ np.array([0.0, 0.0, -arm.gravity])
    U = []
    for q1, q2 in np.reshape(q, (-1, 2)):
        def Rz(a):
            return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
        ex = np.array([1.0, 0.0, 0.0])
        p_elbow = Rz(q1) @ (arm.a1 * ex)
        p_com1 = Rz(q1) @ (arm.c1 * ex)
        p_com2 = p_elbow + Rz(q1) @ Rz(q2) @ (arm.c2 * ex)
        U.append(-arm.m1 * g_Hs @ p_com1 - arm.m2 * g_Hs @ p_com2)
    return np.reshape(U, np.shape(q)[:-1])


class TestArmParams(unittest.TestCase):
    def test_winter_values(self):
        dut = ha.arm_params_from_anthropometry(1.80, 80.0, grasp_point_fraction=0.5)
        np.testing.assert_allclose(dut.a1, 0.186 * 1.80, rtol=1e-12)
        np.testing.assert_allclose(dut.a2, (0.146 + 0.5 * 0.108) * 1.80, rtol=1e-12)
        np.testing.assert_allclose([dut.m1, dut.m2], [0.028 * 80, 0.022 * 80], rtol=1e-12)
        np.testing.assert_allclose(dut.c1, 0.436 * 0.186 * 1.80, rtol=1e-12)
        np.testing.assert_allclose(dut.c2, 0.682 * 0.146 * 1.80, rtol=1e-12)

    def test_bad_arm_parameters_fail_clearly(self):
        good = dict(a1=0.3, a2=0.35, m1=2.0, m2=1.6, c1=0.13, c2=0.17)
        for field, value in [("a1", -0.3), ("a2", 0.0), ("m1", float("nan")),
                             ("m2", -1.0), ("c1", 0.5), ("c2", -0.1), ("gravity", 0.0)]:
            with self.assertRaises(ConfigError) as cm:
                ha.ArmParams(**{**good, field: value})
            self.assertIn(f"arm.{field}", str(cm.exception))
            self.assertIn(repr(value), str(cm.exception))
        # a1 = a2 is a valid arm (no inner circle); the shoulder point stays finite.
        equal = ha.ArmParams(**{**good, "a2": 0.3})
        q, dq = ha.inverse_kinematics(np.zeros(2), equal)
        self.assertTrue(np.all(np.isfinite(q)) and np.all(np.isfinite(dq)))
        with self.assertRaisesRegex(ConfigError, "height_m"):
            ha.arm_params_from_anthropometry(17.5, 75.0)

    def test_body_config_yaml_and_validation(self):
        dut = load_config(ha.HumanBodyConfig, data="height_m: 1.6\nmass_kg: 60.0\n"
                          "receiving_arm: left\n")
        np.testing.assert_allclose(dut.shoulder_width_m(), 0.259 * 1.6)
        np.testing.assert_allclose(ha.receiving_arm(dut, "left").p_HtHs,
                                   [0, 0.5 * 0.259 * 1.6, 0])
        np.testing.assert_allclose(ha.receiving_arm(dut, "right").p_HtHs,
                                   [0, -0.5 * 0.259 * 1.6, 0])
        with self.assertRaisesRegex(ConfigError, "receiving_arm = 'up'"):
            load_config(ha.HumanBodyConfig, data="receiving_arm: up\n")
        with self.assertRaisesRegex(ConfigError, "mass_kg"):
            load_config(ha.HumanBodyConfig, data="mass_kg: -3.0\n")
        with self.assertRaisesRegex(ConfigError, "side = 'middle'"):
            ha.receiving_arm(dut, "middle")

    def test_receiving_side(self):
        body = ha.HumanBodyConfig(receiving_arm="auto")
        self.assertEqual(ha.receiving_side(body, np.array([1.0, 0.3, 0.0])), "left")
        self.assertEqual(ha.receiving_side(body, np.array([1.0, -0.3, 0.0])), "right")
        self.assertEqual(ha.receiving_side(ha.HumanBodyConfig(), np.array([1.0, 0.3, 0])),
                         "right")

    def test_receiving_arm_carries_the_shoulder_frame(self):
        body = ha.HumanBodyConfig()
        dut = ha.receiving_arm(body, "right")
        self.assertEqual(dut.arm, body.arm())
        # A point 0.5 m in front of and 0.3 m below the right shoulder.
        p_HtO = dut.p_HtHs + np.array([0.5, 0.0, -0.3])
        np.testing.assert_allclose(dut.shoulder_from_trunk(p_HtO), [0.5, -0.3, 0.0],
                                   atol=1e-15)
        # 0.1 m to the person's left of the shoulder is −0.1 along z_Hs.
        np.testing.assert_allclose(dut.shoulder_from_trunk(dut.p_HtHs + [0, 0.1, 0]),
                                   [0, 0, -0.1], atol=1e-15)
        np.testing.assert_allclose(dut.trunk_from_shoulder(dut.shoulder_from_trunk(p_HtO)),
                                   p_HtO, atol=1e-15)


class TestKinematics(unittest.TestCase):
    def setUp(self):
        self.arm = ha.HumanBodyConfig().arm()
        self.rng = np.random.default_rng(1)

    def test_ik_of_fk_is_identity_on_elbow_down_half(self):
        q = np.stack([self.rng.uniform(-np.pi, np.pi, 500),
                      self.rng.uniform(1e-3, np.pi - 1e-3, 500)], axis=-1)
        dut, _ = ha.inverse_kinematics(ha.forward_kinematics(q, self.arm), self.arm)
        np.testing.assert_allclose(wrap_angle(dut[:, 0] - q[:, 0]), 0.0, atol=1e-9)
        np.testing.assert_allclose(dut[:, 1], q[:, 1], atol=1e-7)

    def test_elbow_down_means_elbow_below_the_shoulder_hand_line(self):
        p = np.array([[0.4, 0.1], [0.5, -0.2], [0.3, 0.4]])
        q, _ = ha.inverse_kinematics(p, self.arm)
        elbow = ha.elbow_position(q, self.arm)
        # The elbow is on the clockwise side of the shoulder→hand ray (below it for
        # a hand in front): cross(p, elbow) < 0.
        cross = p[:, 0] * elbow[:, 1] - p[:, 1] * elbow[:, 0]
        self.assertTrue(np.all(cross < 0), cross)
        self.assertTrue(np.all(q[:, 1] > 0))

    def test_fk_of_ik_is_identity_across_workspace(self):
        r_in, r_out = self.arm.inner_radius, self.arm.reach
        rho = self.rng.uniform(r_in + 1e-4, r_out - 1e-4, 1000)
        th = self.rng.uniform(-np.pi, np.pi, 1000)
        p = np.stack([rho * np.cos(th), rho * np.sin(th)], axis=-1)
        q, _ = ha.inverse_kinematics(p, self.arm)
        np.testing.assert_allclose(ha.forward_kinematics(q, self.arm), p, atol=1e-12)

    def test_hanging_configuration(self):
        q, _ = ha.inverse_kinematics(np.array([0.0, -self.arm.reach]), self.arm)
        np.testing.assert_allclose(q, [-np.pi / 2, 0.0], atol=1e-7)

    def test_ik_never_fails_outside(self):
        p = np.array([[2.0, 0.0], [0.0, 0.0], [0.001, 0.0], [-1.0, -3.0]])
        q, dq = ha.inverse_kinematics(p, self.arm)
        self.assertTrue(np.all(np.isfinite(q)) and np.all(np.isfinite(dq)))
        np.testing.assert_allclose(q[0], [0.0, 0.0], atol=1e-12)  # straight, on the ray

    def test_jacobians_match_finite_differences(self):
        q = np.stack([self.rng.uniform(-np.pi, np.pi, 50),
                      self.rng.uniform(0.2, np.pi - 0.2, 50)], axis=-1)
        for qi in q:
            np.testing.assert_allclose(
                ha.arm_jacobian(qi, self.arm),
                numerical_jacobian(lambda x: ha.forward_kinematics(x, self.arm), qi),
                atol=1e-8)
            p = ha.forward_kinematics(qi, self.arm)
            _, dq = ha.inverse_kinematics(p, self.arm)
            np.testing.assert_allclose(
                dq, numerical_jacobian(lambda x: ha.inverse_kinematics(x, self.arm).q, p,
                                       h=1e-7), rtol=1e-5, atol=1e-5)
        # The clipped branch (hand beyond reach): only q1 moves, with atan2.
        p = np.array([0.9, -0.5])
        _, dq = ha.inverse_kinematics(p, self.arm, elbow_min=0.1)
        np.testing.assert_allclose(
            dq, numerical_jacobian(
                lambda x: ha.inverse_kinematics(x, self.arm, elbow_min=0.1).q, p), atol=1e-8)


class TestStatics(unittest.TestCase):
    def setUp(self):
        self.arm = ha.HumanBodyConfig().arm()
        self.rng = np.random.default_rng(2)

    def test_gravity_is_gradient_of_independent_potential(self):
        q = np.stack([self.rng.uniform(-np.pi, np.pi, 40),
                      self.rng.uniform(-np.pi, np.pi, 40)], axis=-1)
        dut, dG = ha.gravity_torques(q, self.arm)
        for qi, Gi, dGi in zip(q, dut, dG):
            grad = numerical_jacobian(
                lambda x: independent_potential(x, self.arm)[..., None], qi)[0]
            np.testing.assert_allclose(Gi, grad, atol=1e-8)
            np.testing.assert_allclose(
                dGi, numerical_jacobian(lambda x: ha.gravity_torques(x, self.arm).value, qi),
                atol=1e-7)
        np.testing.assert_allclose(ha.potential_energy(q, self.arm),
                                   independent_potential(q, self.arm), atol=1e-12)

    def test_horizontal_straight_arm_with_object_at_hand(self):
        arm = ha.ArmParams(a1=0.30, a2=0.35, m1=2.0, m2=1.5, c1=0.13, c2=0.17)
        m_o = 0.25
        # By hand: the arm straight forward (q = 0). Moments about the shoulder of
        # the upper arm (m1 g at c1), the forearm (m2 g at a1 + c2) and the object
        # (m_o g at a1 + a2); about the elbow, forearm (c2) and object (a2).
        tau1 = G * (2.0 * 0.13 + 1.5 * (0.30 + 0.17) + 0.25 * (0.30 + 0.35))
        tau2 = G * (1.5 * 0.17 + 0.25 * 0.35)
        dut, _ = ha.joint_torques(np.array([0.0, 0.0]), m_o, arm)
        np.testing.assert_allclose(dut, [tau1, tau2], rtol=0, atol=1e-9)
        # The same arm pointing backwards (q1 = π): the torques change sign.
        dut, _ = ha.joint_torques(np.array([np.pi, 0.0]), m_o, arm)
        np.testing.assert_allclose(dut, [-tau1, -tau2], rtol=0, atol=1e-9)
        # Hanging: no torque at all.
        dut, _ = ha.joint_torques(np.array([-np.pi / 2, 0.0]), m_o, arm)
        np.testing.assert_allclose(dut, [0.0, 0.0], atol=1e-12)

    def test_torque_is_gradient_of_potential_with_object(self):
        # τ_h = ∂/∂q (U_arm + m_o g y_hand): the object's weight as a potential.
        m_o = 0.7

        def U(q):
            return (independent_potential(q, self.arm)
                    + m_o * self.arm.gravity * ha.forward_kinematics(q, self.arm)[..., 1])
        for qi in np.stack([self.rng.uniform(-3, 3, 20), self.rng.uniform(0, 3, 20)], -1):
            tau, dtau = ha.joint_torques(qi, m_o, self.arm)
            np.testing.assert_allclose(tau, numerical_jacobian(lambda x: U(x)[..., None],
                                                               qi)[0], atol=1e-8)
            np.testing.assert_allclose(
                dtau, numerical_jacobian(lambda x: ha.joint_torques(x, m_o, self.arm).value,
                                         qi), atol=1e-7)


class TestWorkspace(unittest.TestCase):
    def setUp(self):
        self.arm = ha.HumanBodyConfig().arm()
        self.rng = np.random.default_rng(3)

    def _front_points(self, rho_lo, rho_hi, n=300):
        rho = self.rng.uniform(rho_lo, rho_hi, n)
        th = self.rng.uniform(-np.pi / 2 + 0.01, np.pi / 2 - 0.01, n)
        return np.stack([rho * np.cos(th), rho * np.sin(th)], axis=-1)

    def test_inside_unchanged_outside_on_outer_circle(self):
        for margin in (0.0, 0.05):
            r_in, r_out = ha.workspace_radii(self.arm, margin)
            p = self._front_points(r_in + 1e-3, r_out - 1e-3)
            dut, J = ha.project_to_workspace(p, self.arm, margin)
            np.testing.assert_allclose(dut, p, atol=1e-15)
            np.testing.assert_allclose(J, np.broadcast_to(np.eye(2), J.shape), atol=1e-15)
            p = self._front_points(r_out + 1e-3, 5.0)
            dut, _ = ha.project_to_workspace(p, self.arm, margin)
            np.testing.assert_allclose(np.linalg.norm(dut, axis=-1), r_out, atol=1e-12)
            cross = dut[:, 0] * p[:, 1] - dut[:, 1] * p[:, 0]
            np.testing.assert_allclose(cross, 0.0, atol=1e-12)  # same ray
            self.assertTrue(np.all(np.sum(dut * p, axis=-1) > 0))  # not the opposite ray
        np.testing.assert_allclose(ha.workspace_radii(self.arm, 0.0),
                                   [abs(self.arm.a1 - self.arm.a2), self.arm.reach],
                                   atol=1e-12)

    def test_behind_the_shoulder_and_inner_circle(self):
        r_in, r_out = ha.workspace_radii(self.arm)
        dut, _ = ha.project_to_workspace(np.array([[-0.3, -0.4], [-0.3, 0.9], [-0.2, 0.0],
                                                    [0.0, 0.0], [0.01, 0.0]]), self.arm)
        np.testing.assert_allclose(dut[0], [0.0, -0.4], atol=1e-15)
        np.testing.assert_allclose(dut[1], [0.0, r_out], atol=1e-12)
        np.testing.assert_allclose(dut[2], [0.0, -r_in], atol=1e-12)  # at the shoulder: down
        np.testing.assert_allclose(dut[3], [0.0, -r_in], atol=1e-12)
        np.testing.assert_allclose(dut[4], [r_in, 0.0], atol=1e-12)
        self.assertTrue(np.all(ha.in_front_workspace(dut, self.arm)))

    def test_smoothed_projection(self):
        w = 0.05
        r_in, r_out = ha.workspace_radii(self.arm, 0.05)
        p = self._front_points(r_in + 1e-3, r_out - w - 1e-3)
        dut, _ = ha.project_to_workspace(p, self.arm, 0.05, smoothing=w)
        np.testing.assert_allclose(dut, p, atol=1e-15)
        rho = np.linspace(r_out - w, 20.0, 2000)
        p = np.stack([rho, np.zeros_like(rho)], axis=-1)
        dut, J = ha.project_to_workspace(p, self.arm, 0.05, smoothing=w)
        rho_p = dut[:, 0]
        self.assertTrue(np.all(np.diff(rho_p) > 0))  # strictly increasing
        self.assertTrue(np.all(rho_p < r_out))
        np.testing.assert_allclose(rho_p[-1], r_out, atol=1e-5)
        np.testing.assert_allclose(J[0], np.eye(2), atol=1e-12)  # C¹ at r_out − w
        with self.assertRaisesRegex(ConfigError, "smoothing"):
            ha.project_to_workspace(p, self.arm, 0.0, smoothing=1.0)

    def test_projection_jacobian_matches_finite_differences(self):
        pts = np.concatenate([self._front_points(0.05, 0.6, 40),
                              self._front_points(0.7, 2.0, 40),
                              np.array([[-0.3, -0.4], [-0.5, 1.2], [0.01, 0.005]])])
        for margin, w in ((0.0, 0.0), (0.05, 0.0), (0.05, 0.05)):
            for p in pts:
                _, J = ha.project_to_workspace(p, self.arm, margin, w)
                J_fd = numerical_jacobian(
                    lambda x: ha.project_to_workspace(x, self.arm, margin, w).value, p)
                np.testing.assert_allclose(J, J_fd, atol=1e-7, err_msg=f"{p}, {margin}, {w}")


if __name__ == "__main__":
    unittest.main()
