"""The walker (4)-(5) (human/walker.py)."""

import unittest

import numpy as np
from pydrake.systems.analysis import Simulator

from handover.human import walker as hw
from handover.config import ConfigError


class TestHumanWalker(unittest.TestCase):
    def test_derivatives_are_the_input(self):
        dut = hw.HumanWalker()
        context = dut.CreateDefaultContext()
        u = np.array([0.3, -0.2, 0.05, 0.4])
        dut.get_u_input_port().FixValue(context, u)
        np.testing.assert_allclose(dut.EvalTimeDerivatives(context).CopyToVector(), u)
        np.testing.assert_allclose(dut.get_velocity_output_port().Eval(context), u)
        np.testing.assert_allclose(dut.get_state_output_port().Eval(context),
                                   [0.0, 0.0, 1.43, 0.0])

    def test_integrates_constant_input_exactly(self):
        x0 = np.array([1.0, -2.0, 1.4, 0.3])
        u = np.array([0.5, 0.25, 0.0, -0.2])
        dut = hw.HumanWalker(x0)
        simulator = Simulator(dut)
        dut.get_u_input_port().FixValue(simulator.get_mutable_context(), u)
        simulator.AdvanceTo(7.5)
        x = dut.get_state_output_port().Eval(simulator.get_context())
        np.testing.assert_allclose(x, x0 + 7.5 * u, rtol=0, atol=1e-12)
        X = dut.get_pose_output_port().Eval(simulator.get_context())
        np.testing.assert_allclose(X.translation(), x[:3], atol=1e-12)
        np.testing.assert_allclose(X.rotation().ToRollPitchYaw().vector(), [0, 0, x[3]],
                                   atol=1e-12)

    def test_unconnected_input_stands_still(self):
        dut = hw.HumanWalker()
        np.testing.assert_allclose(
            dut.EvalTimeDerivatives(dut.CreateDefaultContext()).CopyToVector(), 0.0)

    def test_bad_initial_state(self):
        with self.assertRaisesRegex(ConfigError, "initial_state"):
            hw.HumanWalker([0.0, 0.0, float("nan"), 0.0])
