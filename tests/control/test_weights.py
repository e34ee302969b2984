"""The NMPC's configuration and weights (control/weights.py)."""

import dataclasses
import unittest

import numpy as np

from handover.control import ocp, weights
from handover.config import ConfigError, validate_tree
from handover.phases import Phase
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


class TestGuardInflation(unittest.TestCase):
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
        # The bound it moves: (d_g + m_g + inflation)².
        ev = ocp.OcpEvaluator(load_robot("quadrotor").params(), cfg, ALPHA_H, ALPHA_V, "right")
        lb = ev.constraint_lower_bounds(Phase.APPROACH, 0.3)
        self.assertAlmostEqual(np.sqrt(lb[ocp.C_HR]),
                               cfg.guard_distance + cfg.guard_margin + 0.3)
        with self.assertRaisesRegex(ConfigError, "unseen_speed"):
            weights.NmpcConfig(unseen_speed=-1.0).validate()
