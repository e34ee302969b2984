"""The NMPC's configuration and weights (control/weights.py)."""

import dataclasses
import unittest

import numpy as np
from pydrake.systems.analysis import Simulator

from handover.control import ocp, weights
from handover.config import ConfigError, validate_tree
from handover.perception.human_filter import (MEASUREMENT_SIZE, HumanFilter,
                                              HumanFilterStatus, HumanMeasurement)
from handover.phases import Phase
from handover.task.phase_logic import SupervisorConfig
from handover.robot.config import load_robot
from ocp_cases import ALPHA_H, ALPHA_V


class TestConfig(unittest.TestCase):
    def test_defaults_validate(self):
        weights.NmpcConfig().validate()

    def test_bad_values_name_the_field(self):
        for field, value in [("horizon_steps", 1), ("solver", "snopt"),
                             ("qp_solver", "gurobi"), ("control_period", 0.2),
                             ("guard_distance", -1.0), ("tilt_max_deg", 120.0),
                             ("body_rate_max", 0.0)]:
            with self.assertRaises(ConfigError) as cm:
                dataclasses.replace(weights.NmpcConfig(), **{field: value}).validate()
            self.assertIn(field, str(cm.exception))
        weight_sets = weights.default_phase_weights()
        del weight_sets["REACH"]
        with self.assertRaises(ConfigError) as cm:
            weights.NmpcConfig(phase_weights=weight_sets).validate()
        self.assertIn("REACH", str(cm.exception))
        bad = weights.default_phase_weights()
        bad["APPROACH"].motion = [1.0] * 12
        with self.assertRaises(ConfigError) as cm:
            validate_tree(weights.NmpcConfig(phase_weights=bad))
        self.assertIn("phase_weights.APPROACH.motion", str(cm.exception))


def _lost_walker(stop: bool, duration: float = 2.8, rate_hz: float = 60.0):
    """A `HumanFilter` tracking a person walking at 1 m/s along x, lost from
    view at t = 2 s; unseen, they brake at 2 m/s² to a stop (stop) or walk on.
    Returns rows (time unseen, true p_xy, estimated p_xy, status) at each tick
    after the loss."""
    filt = HumanFilter()
    context = filt.CreateDefaultContext()
    simulator = Simulator(filt, context)
    t_lost, v, a = 2.0, 1.0, 2.0

    def truth(t):
        if t <= t_lost:
            return np.array([v * t, 0.0])
        s = t - t_lost
        if stop:
            s_b = min(s, v / a)
            return np.array([v * t_lost + v * s_b - 0.5 * a * s_b**2, 0.0])
        return np.array([v * t, 0.0])

    m = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
    rows = []
    for k in range(int((t_lost + duration) * rate_hz)):
        tk = k / rate_hz
        m.time, m.valid = tk, float(tk < t_lost)
        m[:4] = [*truth(tk), 1.4, 0.0]
        filt.get_measurement_input_port().FixValue(context, m[:])
        simulator.AdvanceTo((k + 0.5) / rate_hz)
        t = context.get_time()
        if t > t_lost + 0.05:
            status = HumanFilterStatus(filt.get_status_output_port().Eval(context).copy())
            rows.append((status.time_since_measurement, truth(t),
                         filt.get_x_h_output_port().Eval(context)[:2].copy(), status))
    return rows


class TestGuardInflation(unittest.TestCase):
    def test_covers_a_lost_person_who_stopped_or_walked_on(self):
        """The grown guard, from the filter's own status, holds the person at
        every tick of a loss, if they braked to a stop (the coasting estimate
        drifts ~1 m past them), and until they are declared lost (SEARCH) if
        they walked on; the inflation from the time unseen alone does not
        cover the stopped person."""
        cfg = weights.NmpcConfig()
        lost_timeout = SupervisorConfig().lost_timeout
        for stop in (True, False):
            rows = _lost_walker(stop, duration=4.0 if stop else lost_timeout)
            errors = np.array([np.linalg.norm(p - p_hat) for _, p, p_hat, _ in rows])
            grown = np.array([weights.guard_inflation(
                s.time_since_measurement, cfg, (s.drift_x, s.drift_y),
                (s.v_seen_x, s.v_seen_y)) for *_, s in rows])
            np.testing.assert_array_less(errors, grown + 1e-9, err_msg=f"stop={stop}")
            # The status's drift is the estimate's move since the last sighting.
            _, _, p_hat, s = rows[-1]
            np.testing.assert_allclose([s.v_seen_x, s.v_seen_y], [1.0, 0.0], atol=0.05)
            np.testing.assert_allclose(p_hat - [s.drift_x, s.drift_y], [2.0, 0.0], atol=0.05)
            if stop:
                self.assertGreater(errors.max(), 0.9)  # the estimate coasted on
                # The time alone, under a cap below the coasting drift (which
                # reaches 1.5 v_seen, past the default cap above 1.1 m/s).
                low = dataclasses.replace(cfg, unseen_max_inflation=0.6)
                by_time = np.array([weights.guard_inflation(s.time_since_measurement, low)
                                    for *_, s in rows])
                self.assertTrue(np.any(errors > by_time))

    def test_hypotheses_by_hand(self):
        cfg = weights.NmpcConfig(unseen_accel=2.0, unseen_speed=1.5, unseen_max_inflation=0.6)
        # 2 s unseen at 1 m/s, the estimate coasted 1.5 m: walked on, 0.6 +
        # |2 - 1.5|; stopped in 0.5 s after 0.25 m, |0.25 - 1.5| = 1.25.
        self.assertAlmostEqual(weights.guard_inflation(2.0, cfg, (1.5, 0.0), (1.0, 0.0)), 1.25)
        # An estimate that stopped early: walked on, 0.6 + |2 - 0.5|, capped.
        self.assertAlmostEqual(weights.guard_inflation(2.0, cfg, (0.0, 0.5), (0.0, 1.0)), 0.6)
        self.assertAlmostEqual(weights.guard_inflation(0.6, cfg, (0.0, 0.55), (0.0, 1.0)), 0.41)
        # Not coasting yet (drift = v t): the time-only growth, ½ a t².
        self.assertAlmostEqual(weights.guard_inflation(0.3, cfg, (0.3, 0.0), (1.0, 0.0)), 0.09)


    def test_inflation_at_the_nodes(self):
        """Node k has the inflation of a person unseen until kh later, at most
        as long again as they have been unseen, the estimate moved by u_h (5);
        vectorized as the scalar function."""
        cfg = weights.NmpcConfig()
        N, h = cfg.horizon_steps, cfg.step
        drift, v_seen, v_est = np.array([0.3, -0.1]), np.array([0.8, 0.2]), np.array([0.5, 0.0])
        by_hand = lambda s, t: weights.guard_inflation(s, cfg, drift + (s - t) * v_est, v_seen)
        # Lost for a second: the whole horizon grows.
        nodes = weights.guard_inflation_nodes(1.0, cfg, drift, v_seen, v_est)
        self.assertEqual(nodes.shape, (N + 1,))
        np.testing.assert_allclose(nodes, [by_hand(1.0 + k * h, 1.0) for k in range(N + 1)])
        self.assertEqual(nodes[0], weights.guard_inflation(1.0, cfg, drift, v_seen))
        self.assertEqual(nodes[-1], cfg.unseen_max_inflation)  # 2 s: capped
        # Between two frames (10 ms): held from 20 ms on, ~0.4 mm.
        nodes = weights.guard_inflation_nodes(0.01, cfg)
        np.testing.assert_allclose(nodes[1:], weights.guard_inflation(0.02, cfg))
        self.assertLess(nodes.max(), 1e-3)
        # 0.2 s: grows to 0.4 s by node 4, then held.
        nodes = weights.guard_inflation_nodes(0.2, cfg, drift, v_seen, v_est)
        np.testing.assert_allclose(nodes[:5], [by_hand(0.2 + k * h, 0.2) for k in range(5)])
        np.testing.assert_allclose(nodes[5:], by_hand(0.4, 0.2))
        # A solve one period ahead: the nodes from then, the drift moved on.
        ahead = weights.guard_inflation_nodes(0.5, cfg, drift, v_seen, v_est, lead=0.01)
        np.testing.assert_allclose(ahead, weights.guard_inflation_nodes(
            0.51, cfg, drift + 0.01 * v_est, v_seen, v_est))
        # Never seen, or not finite: the cap at every node.
        for t in (np.inf, np.nan):
            np.testing.assert_array_equal(weights.guard_inflation_nodes(t, cfg),
                                          cfg.unseen_max_inflation)
        # The vector form is the scalar one.
        t = np.linspace(0.0, 3.0, 31)
        d = np.stack([0.4 * t, -0.1 * t], axis=1)
        np.testing.assert_allclose(weights.guard_inflation(t, cfg, d, v_seen),
                                   [weights.guard_inflation(a, cfg, b, v_seen)
                                    for a, b in zip(t, d)])

    def test_grows_as_a_person_speeding_up_to_a_walk_up_to_its_max(self):
        cfg = weights.NmpcConfig(unseen_accel=2.0, unseen_speed=1.5, unseen_max_inflation=0.6)
        self.assertEqual(weights.guard_inflation(0.0, cfg), 0.0)
        self.assertAlmostEqual(weights.guard_inflation(0.5, cfg), 0.25)  # ½ a t²
        # Past v/a = 0.75 s (0.5625 m) at v.
        self.assertAlmostEqual(weights.guard_inflation(0.76, cfg), 0.5625 + 0.015)
        # Continuous and nondecreasing.
        t = np.linspace(0.0, 2.0, 2001)
        g = np.array([weights.guard_inflation(x, cfg) for x in t])
        self.assertTrue(np.all(np.diff(g) >= 0.0))
        self.assertLess(np.max(np.diff(g)), 1.5 * 0.001 + 1e-12)
        self.assertEqual(weights.guard_inflation(5.0, cfg), 0.6)
        self.assertEqual(weights.guard_inflation(np.inf, cfg), 0.6)  # never seen
        self.assertEqual(weights.guard_inflation(np.nan, cfg), 0.6)
        off = weights.NmpcConfig(unseen_max_inflation=0.0)
        self.assertEqual(weights.guard_inflation(np.inf, off), 0.0)
        bad_drift = weights.guard_inflation(0.5, cfg, drift=(np.nan, 0.0))
        self.assertEqual(bad_drift, 0.6)
        # The bound it moves: (d_g + m_g + inflation)².
        ev = ocp.OcpEvaluator(load_robot("quadrotor").params(), cfg, ALPHA_H, ALPHA_V, "right")
        lb = ev.constraint_lower_bounds(Phase.APPROACH, 0.3)
        self.assertAlmostEqual(np.sqrt(lb[ocp.C_HR]),
                               cfg.guard_distance + cfg.guard_margin + 0.3)
        with self.assertRaisesRegex(ConfigError, "unseen_speed"):
            weights.NmpcConfig(unseen_speed=-1.0).validate()
