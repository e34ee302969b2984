import unittest

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, Integrator

from clone_check import advance, assert_clone_reproduces
from handover.sim.recorder import AddRecorder, Recorder


class TestRecorder(unittest.TestCase):
    def _diagram(self):
        """A ramp (an integrator of 1) on channel "a", nothing on "b"."""
        builder = DiagramBuilder()
        one = builder.AddSystem(ConstantVectorSource(np.array([1.0, 2.0])))
        ramp = builder.AddSystem(Integrator(2))
        builder.Connect(one.get_output_port(), ramp.get_input_port())
        dut = AddRecorder(builder, {"a": ramp.get_output_port(), "b": 1}, period=0.1)
        return builder.Build(), dut

    def test_samples_at_rate_and_nan_when_unconnected(self):
        diagram, dut = self._diagram()
        self.assertEqual(dut.num_input_ports(), 1)  # "b" has no port
        simulator = Simulator(diagram)
        simulator.AdvanceTo(1.0)
        log = dut.arrays(simulator.get_context())
        self.assertEqual(list(log), ["t", "a", "b"])
        np.testing.assert_allclose(log["t"], np.arange(11) * 0.1, atol=1e-12)
        np.testing.assert_allclose(log["a"], np.outer(log["t"], [1.0, 2.0]), atol=1e-12)
        self.assertEqual(log["b"].shape, (11, 1))
        self.assertTrue(np.all(np.isnan(log["b"])))

    def test_empty_log_has_the_channels_shapes(self):
        dut = Recorder({"a": 2, "b": 3}, period=0.1, nan_channels={"b"})
        log = dut.arrays(dut.CreateDefaultContext())
        self.assertEqual({k: v.shape for k, v in log.items()},
                         {"t": (0,), "a": (0, 2), "b": (0, 3)})
        with self.assertRaisesRegex(ValueError, "period = 0"):
            Recorder({"a": 1}, period=0.0)
        with self.assertRaisesRegex(ValueError, r"\['c'\] are not channels"):
            Recorder({"a": 1}, nan_channels={"c"})

    def test_the_log_is_in_the_context(self):
        """A cloned Context carries the log so far and records on its own; the
        original and the clone, advanced alike, hold the same log."""
        diagram, dut = self._diagram()
        context = diagram.CreateDefaultContext()
        simulator = Simulator(diagram, context)
        simulator.AdvanceTo(0.5)
        clone = context.Clone()
        advance(diagram, clone, 0.3)
        self.assertEqual(len(dut.arrays(context)["t"]), 6)  # the original did not move
        original, clone = assert_clone_reproduces(
            self, diagram, diagram.CreateDefaultContext(), t_split=0.5, duration=0.3)
        a, b = dut.arrays(original), dut.arrays(clone)
        self.assertEqual(a.keys(), b.keys())
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
        self.assertAlmostEqual(a["t"][-1], 0.8, places=12)


if __name__ == "__main__":
    unittest.main()
