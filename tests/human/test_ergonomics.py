import unittest

import numpy as np

from handover.config import ConfigError, load_config
from handover.human import arm as ha
from handover.human import ergonomics as he
from numerical import numerical_jacobian


class TestHandoverDistances(unittest.TestCase):
    def test_d_g_below_d_ref_below_the_reach(self):
        arm = ha.HumanBodyConfig(height_m=1.6, mass_kg=60.0).arm()
        with self.assertRaisesRegex(ConfigError, "d_ref"):
            he.validate_handover_distances(0.3, 0.8, arm)
        with self.assertRaisesRegex(ConfigError, "d_ref"):
            he.validate_handover_distances(0.3, 0.2, arm)
        he.validate_handover_distances(0.2, 0.4, arm)


class TestErgonomicOutputs(unittest.TestCase):
    def setUp(self):
        self.arm = ha.HumanBodyConfig().arm()
        self.rng = np.random.default_rng(4)

    def test_values(self):
        erg = he.ErgonomicsConfig(b=0.02, d_ref=0.3)
        p_HsO = np.array([0.5, -0.2, 0.1])
        dut, _ = he.ergonomic_outputs(p_HsO, 0.25, self.arm, erg)
        q, _ = ha.inverse_kinematics(p_HsO[:2], self.arm)
        tau, _ = ha.joint_torques(q, 0.25, self.arm)
        np.testing.assert_allclose(dut[:2], tau, atol=1e-12)
        np.testing.assert_allclose(dut[2], 0.1)
        np.testing.assert_allclose(dut[3], 0.02 / (np.hypot(0.5, 0.1) - 0.3), rtol=1e-12)
        self.assertEqual(dut[4], 0.0)  # in reach (0.54 m < a1 + a2): y_w = 0
        # Outside the reach: the torques of the projected point.
        far = np.array([2.0, -1.0, 0.0])
        dut, _ = he.ergonomic_outputs(far, 0.25, self.arm, erg)
        # y_w: how far beyond the arm's full reach a1 + a2, radially.
        np.testing.assert_allclose(dut[4], np.hypot(2.0, -1.0) - (self.arm.a1 + self.arm.a2),
                                   rtol=1e-12)
        # Behind the shoulder, within reach: the distance to the front half-plane.
        behind, _ = he.ergonomic_outputs(np.array([-0.2, -0.4, 0.0]), 0.25, self.arm, erg)
        np.testing.assert_allclose(behind[4], 0.2, rtol=1e-12)
        r_out = ha.workspace_radii(self.arm, erg.elbow_margin)[1]
        q, _ = ha.inverse_kinematics(far[:2] / np.linalg.norm(far[:2]) * r_out, self.arm)
        np.testing.assert_allclose(dut[:2], ha.joint_torques(q, 0.25, self.arm).value,
                                   atol=1e-9)
        np.testing.assert_allclose(q[1], erg.elbow_margin, atol=1e-6)

    def test_barrier_outside_its_domain_is_finite_and_c1(self):
        erg = he.ErgonomicsConfig(b=0.02, d_ref=0.3, barrier_min_gap=0.01)
        d = np.linspace(0.0, 1.0, 1001)
        p = np.stack([d, np.zeros_like(d), np.zeros_like(d)], axis=-1)
        dut, grad = he.y_ho(p, erg)
        self.assertTrue(np.all(np.isfinite(dut)) and np.all(np.isfinite(grad)))
        self.assertTrue(np.all(np.diff(dut) < 0))  # decreasing in d_ho everywhere
        np.testing.assert_allclose(he.y_ho(np.array([0.3, 0, 0]), erg).value, 2 * 0.02 / 0.01)
        for e in (0.01 - 1e-7, 0.01 + 1e-7):  # value and slope continuous at the gap
            v, g = he.y_ho(np.array([0.3 + e, 0.0, 0.0]), erg)
            np.testing.assert_allclose(v, 2.0, rtol=1e-4)
            np.testing.assert_allclose(g[0], -0.02 / 0.01 ** 2, rtol=1e-4)

    def test_outputs_finite_everywhere(self):
        erg = he.ErgonomicsConfig(projection_smoothing=0.03)
        p = np.concatenate([self.rng.normal(scale=2.0, size=(2000, 3)),
                            np.zeros((1, 3)), np.array([[0.0, -0.5, 0.0], [-1, 0, 0]])])
        for cfg in (erg, he.ErgonomicsConfig()):
            y, J = he.ergonomic_outputs(p, 0.25, self.arm, cfg)
            self.assertEqual(y.shape, (p.shape[0], 5))
            self.assertEqual(J.shape, (p.shape[0], 5, 3))
            self.assertTrue(np.all(np.isfinite(y)) and np.all(np.isfinite(J)))

    def test_derivatives_match_finite_differences(self):
        n = 60
        rho = self.rng.uniform(0.1, 1.5, n)
        th = self.rng.uniform(-np.pi / 2 + 0.05, np.pi / 2 - 0.05, n)
        pts = np.stack([rho * np.cos(th), rho * np.sin(th),
                        self.rng.uniform(-0.3, 0.3, n)], axis=-1)
        pts = np.concatenate([pts, [[-0.3, -0.3, 0.2], [0.35, 0.0, 0.0]]])
        for cfg in (he.ErgonomicsConfig(), he.ErgonomicsConfig(projection_smoothing=0.05)):
            r_in, r_out = ha.workspace_radii(self.arm, cfg.elbow_margin)
            for p in pts:
                if min(abs(np.linalg.norm(p[:2]) - r)
                       for r in (r_out, self.arm.a1 + self.arm.a2)) < 1e-3:
                    continue  # the exact projections' kinks (τ_h's, y_w's)
                y, J = he.ergonomic_outputs(p, 0.25, self.arm, cfg)
                J_fd = numerical_jacobian(
                    lambda x: he.ergonomic_outputs(x, 0.25, self.arm, cfg).value, p, h=1e-7)
                np.testing.assert_allclose(J, J_fd, rtol=1e-5, atol=1e-5, err_msg=str(p))
        for p in pts:
            v, g = he.c_ho(p)
            np.testing.assert_allclose(v, p[0] ** 2 + p[1] ** 2)
            np.testing.assert_allclose(
                g, numerical_jacobian(lambda x: he.c_ho(x).value[..., None], p)[0], atol=1e-8)
        self.assertAlmostEqual(he.c_ho_lower_bound(self.arm),
                               (self.arm.a1 - self.arm.a2) ** 2)

    def test_batched_equals_one_by_one(self):
        erg = he.ErgonomicsConfig(projection_smoothing=0.03)
        p = self.rng.normal(scale=0.6, size=(3, 5, 3))
        y, J = he.ergonomic_outputs(p, 0.25, self.arm, erg)
        for idx in np.ndindex(3, 5):
            yi, Ji = he.ergonomic_outputs(p[idx], 0.25, self.arm, erg)
            np.testing.assert_allclose(y[idx], yi, atol=1e-14)
            np.testing.assert_allclose(J[idx], Ji, atol=1e-14)

    def test_config_validation(self):
        with self.assertRaisesRegex(ConfigError, "elbow_margin"):
            load_config(he.ErgonomicsConfig, data="elbow_margin: 2.0\n")
        with self.assertRaisesRegex(ConfigError, "b = -1.0"):
            load_config(he.ErgonomicsConfig, data="b: -1.0\n")


class TestTorqueMap(unittest.TestCase):
    def setUp(self):
        self.arm = ha.HumanBodyConfig().arm()

    def test_torque_map_minimum_at_hanging_configuration(self):
        dut = he.torque_map(self.arm, 0.25, resolution=0.005)
        r = self.arm.reach
        X, Y = np.meshgrid(dut.x, dut.y)
        inside = dut.reachable
        # The hanging configuration (0, −r) is a grid point; Σ|τ| = 0 there, the
        # global minimum of the map over the front half-annulus.
        i, j = np.argmin(np.abs(dut.y + r)), np.argmin(np.abs(dut.x))
        np.testing.assert_allclose([dut.x[j], dut.y[i]], [0.0, -r], atol=1e-12)
        self.assertTrue(inside[i, j])
        # (acos near 1 resolves q2 to ~1e-8 rad on the outer circle: 1e-6 N m.)
        np.testing.assert_allclose(dut.total[i, j], 0.0, atol=1e-6)
        self.assertLessEqual(dut.total[i, j], dut.total[inside].min() + 1e-9)
        # Away from the vertical through the shoulder the torques are positive,
        # and over the lower half (not near the inner circle) the minimum is the
        # hanging point.
        far = inside & (X > 0.05)
        self.assertGreater(dut.total[far].min(), 0.1)
        lower = inside & (Y < 0) & (np.hypot(X, Y) > 0.5 * r)
        k = np.argmin(np.where(lower, dut.total, np.inf))
        np.testing.assert_allclose([X.flat[k], Y.flat[k]], [0.0, -r], atol=1e-12)


if __name__ == "__main__":
    unittest.main()
