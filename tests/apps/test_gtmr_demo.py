import base64
import re
import tempfile
import unittest
from pathlib import Path

import numpy as np

from handover.config import ConfigError, load_config
from handover.apps.gtmr_demo import (GtmrDemoScenario, attitude_profile, default_scenario_file,
                                feedforward_thrusts, run)
from handover.robot.model import hover_gamma
from handover.robot.rotors import rotor_rate_bounds
from handover.rotations import quat_to_rotation, yaw_of_rotation


def _scenario(name, **overrides):
    scenario = load_config(GtmrDemoScenario, filename=default_scenario_file(), name=name)
    for key, value in overrides.items():
        setattr(scenario, key, value)
    return scenario


class TestScenarios(unittest.TestCase):
    def test_both_scenarios_load(self):
        for name, robot in (("gtmr_quadrotor", "quadrotor"), ("gtmr_hexarotor", "hexarotor")):
            dut = _scenario(name)
            self.assertEqual(dut.robot.resolved().name, robot)
            self.assertEqual(dut.manoeuvre_time(), 11.0)

    def test_bad_scenario(self):
        with self.assertRaisesRegex(ConfigError, r"tilt_max_deg = 60\.0"):
            load_config(GtmrDemoScenario, data="tilt_max_deg: 60.0\n")
        with self.assertRaisesRegex(ConfigError, r"robot\.omega_min\[0\]"):
            load_config(GtmrDemoScenario, data="robot: {omega_min: [900, 125, 125, 125]}\n")


class TestFeedforward(unittest.TestCase):
    def test_attitude_script(self):
        dut = _scenario("gtmr_quadrotor")
        t = np.array([0.0, 1.0 + 0.5, 3.0, 4.25, 5.5, 11.0])
        R = quat_to_rotation(attitude_profile(dut, t))
        pitch = np.rad2deg(np.arcsin(-R[:, 2, 0]))
        # Peak pitch a quarter into the first leg; level between legs and at the end.
        np.testing.assert_allclose(pitch, [0.0, 12.0, 0.0, 0.0, 0.0, 0.0], atol=1e-9)
        np.testing.assert_allclose(np.rad2deg(yaw_of_rotation(R[[0, 3, 4, 5]])),
                                   [0.0, 90.0, 180.0, 0.0], atol=1e-9)

    def test_thrusts_start_at_hover_and_stay_in_bounds(self):
        for name in ("gtmr_quadrotor", "gtmr_hexarotor"):
            scenario = _scenario(name)
            params = scenario.robot.resolved().params()
            dut = feedforward_thrusts(params, scenario)
            t = np.linspace(0.0, dut.end_time(), 1101)
            gamma = np.array([dut.value(ti).ravel() for ti in t])
            np.testing.assert_allclose(gamma[0], hover_gamma(params), atol=1e-12)
            np.testing.assert_allclose(gamma[-1], hover_gamma(params), atol=1e-3)
            self.assertTrue(np.all(gamma > params.gamma_min) and np.all(gamma < params.gamma_max))
            u_r = dut.derivative(1)
            u = np.array([u_r.value(ti).ravel() for ti in t])
            lo, hi = rotor_rate_bounds(gamma, params)  # (20b) at the planned γ
            self.assertTrue(np.all(u > lo) and np.all(u < hi))


class TestRun(unittest.TestCase):
    def test_short_run_writes_a_replay_with_an_animation(self):
        scenario = _scenario("gtmr_quadrotor", duration=2.0)
        with tempfile.TemporaryDirectory() as tmp:
            summary = run(scenario=scenario, out_dir=Path(tmp))
            html = (Path(tmp) / "replay.html").read_text()
            self.assertTrue((Path(tmp) / "thrusts.png").is_file())
        blobs = [base64.b64decode(b) for b in re.findall(r'base64,([A-Za-z0-9+/=]+)"\)', html)]
        animations = [b for b in blobs if b"set_animation" in b[:40]]
        self.assertEqual(len(animations), 1)
        self.assertIn(b"/drake/visualizer/quadrotor/body", animations[0])
        self.assertEqual(summary["simulated_time_s"], 2.0)
        # 1 s hover then the start of the first leg: pitched forward, moving on +x.
        self.assertGreater(summary["max_tilt_deg"], 5.0)
        self.assertEqual(summary["rotor_saturation"]["count_high"], 0.0)

    def test_whole_manoeuvre_returns_open_loop(self):
        summary = run(scenario=_scenario("gtmr_quadrotor"))
        self.assertLess(summary["end_distance_from_start_m"], 0.05)
        self.assertGreater(summary["farthest_from_start_m"], 0.5)
        np.testing.assert_allclose(summary["altitude_range_m"], [1.5, 1.5], atol=0.01)
        np.testing.assert_allclose(summary["max_tilt_deg"], 12.0, atol=0.1)
        self.assertEqual(summary["rotor_saturation"]["count_low"], 0.0)
