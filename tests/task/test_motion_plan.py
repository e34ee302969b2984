import unittest

import numpy as np

from handover import frames
from handover.task import motion_plan as mp
from handover.config import ConfigError, load_config
from handover.rotations import quat_to_rotation


class TestMotionPlan(unittest.TestCase):
    def setUp(self):
        self.config = mp.PlannerConfig()

    def test_waypoints_reach_circle_then_front(self):
        p0 = np.array([-4.0, 1.0, 0.5])  # behind the person, to the left
        w = mp.approach_waypoints(p0, self.config)
        np.testing.assert_allclose(w[0], p0)
        np.testing.assert_allclose(
            w[-1], [self.config.approach_distance, 0.0, self.config.approach_height])
        r = np.hypot(w[1:-1, 0], w[1:-1, 1])
        np.testing.assert_allclose(r, self.config.navigation_radius, atol=1e-12)
        bearings = np.arctan2(w[1:-1, 1], w[1:-1, 0])
        # Start bearing ~166 deg (left, y > 0): round the left side, bearing falling to 0.
        self.assertTrue(np.all(np.diff(np.unwrap(bearings)) < 0))
        self.assertTrue(np.all(w[1:-1, 1] >= -1e-12))
        self.assertAlmostEqual(np.unwrap(bearings)[-1] % (2 * np.pi), 0.0, places=9)

    def test_spline_continuous_at_joints(self):
        w = mp.approach_waypoints(np.array([-4.0, -1.0, 0.2]), self.config)
        plan = mp.MotionPlan(w, t0=2.0, speed=self.config.cruise_speed)
        breaks = np.array(plan._spline.get_segment_times())[1:-1]
        eps = 1e-7
        for tb in breaks:
            p_minus, v_minus = plan.position_velocity([tb - eps])
            p_plus, v_plus = plan.position_velocity([tb + eps])
            np.testing.assert_allclose(p_minus, p_plus, atol=1e-6)
            np.testing.assert_allclose(v_minus, v_plus, atol=1e-5)
        # The velocity is the derivative of the position.
        t = np.linspace(plan.t0 + 0.1, plan.t_end - 0.1, 50)
        h = 1e-5
        p_a, _ = plan.position_velocity(t - h)
        p_b, _ = plan.position_velocity(t + h)
        _, v = plan.position_velocity(t)
        np.testing.assert_allclose(v, (p_b - p_a) / (2 * h), atol=1e-6)
        # Holds at rest outside [t0, t_end] and passes the waypoints.
        p, v = plan.position_velocity([0.0, plan.t_end + 5.0])
        np.testing.assert_allclose(p, w[[0, -1]], atol=1e-12)
        np.testing.assert_allclose(v, 0.0)

    def test_reference_faces_the_person(self):
        w = mp.approach_waypoints(np.array([-3.0, 2.0, 0.0]), self.config)
        plan = mp.MotionPlan(w, t0=0.0, speed=self.config.cruise_speed)
        t = np.linspace(0.0, plan.t_end + 1.0, 300)
        y = plan.reference(t)
        self.assertEqual(y.shape, (300, frames.YM_SIZE))
        R = quat_to_rotation(y[:, frames.YM_Q])
        x_B = R[:, :, 0]
        to_person = -y[:, frames.YM_P] * np.array([1.0, 1.0, 0.0])
        to_person /= np.linalg.norm(to_person, axis=1, keepdims=True)
        np.testing.assert_allclose(x_B, to_person, atol=1e-9)
        # No sign jump in the quaternion from node to node.
        self.assertTrue(np.all(np.einsum("ij,ij->i", y[1:, 3:7], y[:-1, 3:7]) > 0))
        # The yaw rate is the derivative of the yaw.
        psi, psi_dot = mp.facing_yaw(*plan.position_velocity(t))
        dt = t[1] - t[0]
        np.testing.assert_allclose(psi_dot[1:-1], np.gradient(np.unwrap(psi), dt)[1:-1],
                                   atol=2e-2)

    def test_compiled_reference_is_the_numpy_formula(self):
        # `motion_reference`'s kernel against (22a) in numpy: ψ, ψ̇, q_z(ψ),
        # and the hemisphere kept along a path, bit for bit, on paths that
        # cross ψ = ±π (the robot in front, y changing sign).
        from handover.rotations import quat_from_yaw

        def formula(p, v):
            x, y_ = p[..., 0], p[..., 1]
            psi = np.arctan2(-y_, -x)
            psi_dot = (x * v[..., 1] - y_ * v[..., 0]) / np.maximum(x * x + y_ * y_, 1e-9)
            y = np.zeros(p.shape[:-1] + (frames.YM_SIZE,))
            y[..., frames.YM_P] = p
            q = quat_from_yaw(psi)
            if q.ndim == 2 and len(q) > 1:
                flips = np.cumsum(np.einsum("ij,ij->i", q[1:], q[:-1]) < 0) % 2
                q[1:][flips == 1] *= -1.0
            y[..., frames.YM_Q] = q
            y[..., frames.YM_V] = v
            y[..., frames.YM_W.start + 2] = psi_dot
            return y

        rng = np.random.default_rng(3)
        flipped = 0
        for trial in range(300):
            m = int(rng.integers(2, 25))
            p = rng.normal(size=(m, 3))
            if trial % 2:
                p[:, 0] = rng.uniform(0.5, 2.0)
                p[:, 1] = np.linspace(-0.5, 0.5, m) * rng.choice([-1.0, 1.0])
            v = rng.normal(size=(m, 3))
            y = mp.motion_reference(p, v)
            flipped += int(np.any(y[:, 3] < 0))
            self.assertEqual(y.tobytes(), formula(p, v).tobytes())
            self.assertEqual(mp.motion_reference(p[0], v[0]).tobytes(),
                             formula(p[0], v[0]).tobytes())
            self.assertEqual(mp.motion_reference(p[None], v[None]).tobytes(),
                             formula(p[None], v[None]).tobytes())
        self.assertGreater(flipped, 10)  # the hemisphere rule was exercised

    def test_bad_config(self):
        with self.assertRaisesRegex(ConfigError, "approach_distance"):
            load_config(mp.PlannerConfig,
                        data="navigation_radius: 1.0\napproach_distance: 1.5\n")
        with self.assertRaisesRegex(ConfigError, "cruise_speed = -1.0"):
            load_config(mp.PlannerConfig, data="cruise_speed: -1.0\n")
        for field, value in [("search_period", 0.0), ("search_spin_rate", -0.1),
                             ("search_sweep_deg", 200.0)]:
            with self.assertRaisesRegex(ConfigError, f"{field} = {value}"):
                load_config(mp.PlannerConfig, data=f"{field}: {value}\n")


class TestSearchYaw(unittest.TestCase):
    def test_one_sweep_then_a_steady_turn(self):
        cfg = mp.PlannerConfig(search_sweep_deg=45.0, search_period=6.0,
                               search_spin_rate=0.5)
        dt = 1e-3
        tau = np.arange(0.0, 20.0, dt)
        offset, rate = mp.search_yaw(tau, cfg)
        # The offset is the integral of the rate (trapezoid; the rate steps
        # from A 2π/P to ω at P, which costs the rule half a step there).
        integral = np.concatenate([[0.0], np.cumsum(0.5 * (rate[1:] + rate[:-1]) * dt)])
        np.testing.assert_allclose(offset, integral, atol=dt)
        sweep = tau < 6.0
        self.assertAlmostEqual(np.degrees(offset[sweep].max()), 45.0, places=3)
        self.assertAlmostEqual(np.degrees(offset[sweep].min()), -45.0, places=3)
        np.testing.assert_allclose(rate[~sweep], 0.5)
        # One whole turn 2π / ω after the sweep.
        self.assertAlmostEqual(float(mp.search_yaw(6.0 + 2 * np.pi / 0.5, cfg)[0]),
                               2 * np.pi, places=9)

    def test_no_spin_repeats_the_sweep(self):
        cfg = mp.PlannerConfig(search_spin_rate=0.0)
        a, _ = mp.search_yaw(np.array([1.3]), cfg)
        b, _ = mp.search_yaw(np.array([1.3 + 3 * cfg.search_period]), cfg)
        np.testing.assert_allclose(a, b, atol=1e-12)
        self.assertLessEqual(np.abs(mp.search_yaw(np.linspace(0, 60, 999), cfg)[0]).max(),
                             np.radians(cfg.search_sweep_deg) + 1e-12)
