"""The person driven from the Meshcat page (human/live_input.py)."""

import unittest

import numpy as np
from pydrake.geometry import Meshcat
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from clone_check import advance, assert_same, assert_same_traces
from handover.human import live_input as hl
from handover.human import walker as hw
from handover.config import ConfigError


def click(meshcat, button: str) -> None:
    """A click on the page's `button`, the message a browser sends (msgpack of
    {"type": "button", "name": button}; short strings only)."""
    def fixstr(text):
        data = text.encode()
        assert len(data) < 32
        return bytes([0xA0 | len(data)]) + data
    meshcat._InjectWebsocketMessage(bytes([0x82]) + fixstr("type") + fixstr("button")
                                    + fixstr("name") + fixstr(button))


class TestLiveInput(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.meshcat = Meshcat()

    def tearDown(self):
        self.meshcat.DeleteAddedControls()

    def _diagram(self, config=None):
        builder = DiagramBuilder()
        live = builder.AddNamedSystem("live", hl.LiveHumanInput(self.meshcat, config))
        walker = builder.AddNamedSystem("walker", hw.HumanWalker([0.0, 0.0, 1.4, 0.5]))
        builder.Connect(live.get_u_output_port(), walker.get_u_input_port())
        builder.Connect(walker.get_state_output_port(), live.get_state_input_port())
        return builder.Build(), live, walker

    def test_no_gamepad_outputs_zeros(self):
        self.assertIsNone(self.meshcat.GetGamepad().index)
        diagram, live, walker = self._diagram(hl.LiveInputConfig(sliders=False))
        simulator = Simulator(diagram)
        simulator.AdvanceTo(0.5)
        u = live.get_u_output_port().Eval(live.GetMyContextFromRoot(simulator.get_context()))
        np.testing.assert_allclose(u, 0.0)
        x = walker.get_state_output_port().Eval(
            walker.GetMyContextFromRoot(simulator.get_context()))
        np.testing.assert_allclose(x, [0.0, 0.0, 1.4, 0.5])

    def test_sliders_drive_in_the_trunk_frame(self):
        diagram, live, walker = self._diagram()
        simulator = Simulator(diagram)
        simulator.AdvanceTo(0.1)
        u = live.get_u_output_port().Eval(live.GetMyContextFromRoot(simulator.get_context()))
        np.testing.assert_allclose(u, 0.0)  # the sliders start at 0
        self.meshcat.SetSliderValue(hl.LiveHumanInput.SLIDERS[0], 0.6)
        self.meshcat.SetSliderValue(hl.LiveHumanInput.SLIDERS[2], 0.2)

        def u_and_psi(t):
            simulator.AdvanceTo(t)
            context = simulator.get_context()
            u = live.get_u_output_port().Eval(live.GetMyContextFromRoot(context))
            psi = walker.get_state_output_port().Eval(walker.GetMyContextFromRoot(context))[3]
            return u, psi

        # Ramping at the defaults, 1.5 m/s² and 4 rad/s², read every 20 ms from
        # t = 0.12 s: 0.6 m/s after 0.4 s, 0.2 rad/s after 0.05 s.
        u, psi = u_and_psi(0.2)
        self.assertAlmostEqual(float(np.hypot(u[0], u[1])), 1.5 * 0.1, places=9)
        self.assertAlmostEqual(u[3], 0.2, places=9)
        u, psi = u_and_psi(0.6)
        np.testing.assert_allclose(u, [0.6 * np.cos(psi), 0.6 * np.sin(psi), 0.0, 0.2],
                                   atol=1e-12)
        self.assertGreater(psi, 0.5)  # the walker turns

    def test_without_a_ramp_the_sliders_step(self):
        diagram, live, walker = self._diagram(hl.LiveInputConfig(max_accel=None,
                                                                 max_yaw_accel=None))
        simulator = Simulator(diagram)
        simulator.AdvanceTo(0.1)
        self.meshcat.SetSliderValue(hl.LiveHumanInput.SLIDERS[1], -0.5)
        simulator.AdvanceTo(0.125)
        context = simulator.get_context()
        u = live.get_u_output_port().Eval(live.GetMyContextFromRoot(context))
        left = self.meshcat.GetSliderValue(hl.LiveHumanInput.SLIDERS[1])  # on the slider's steps
        self.assertAlmostEqual(left, -0.5, delta=0.02)
        np.testing.assert_allclose(u, [-left * np.sin(0.5), left * np.cos(0.5), 0.0, 0.0],
                                   atol=1e-12)

    def test_the_clicks_acted_on_are_in_the_context(self):
        """The stop button zeroes the sliders once per click. A cloned Context
        taken before the click was acted on acts on it too, on the same page."""
        diagram, live, walker = self._diagram()
        forward = hl.LiveHumanInput.SLIDERS[0]
        context = diagram.CreateDefaultContext()
        Simulator(diagram, context).AdvanceTo(0.1)
        self.meshcat.SetSliderValue(forward, 0.6)
        click(self.meshcat, hl.LiveHumanInput.STOP_BUTTON)
        clone = context.Clone()
        ports = [live.get_u_output_port(), walker.get_state_output_port()]
        trace = advance(diagram, context, 0.2, ports)
        self.assertEqual(self.meshcat.GetSliderValue(forward), 0.0)
        self.meshcat.SetSliderValue(forward, 0.6)  # the page as the original found it
        assert_same_traces(self, trace, advance(diagram, clone, 0.2, ports), ports)
        assert_same(self, context, clone, ports)
        np.testing.assert_array_equal(live.get_u_output_port().Eval(
            live.GetMyContextFromRoot(clone)), 0.0)
        # The click is acted on once: the person walks again.
        self.meshcat.SetSliderValue(forward, 0.6)
        advance(diagram, clone, 0.1)
        self.assertAlmostEqual(self.meshcat.GetSliderValue(forward), 0.6, delta=0.02)
        self.assertGreater(np.linalg.norm(live.get_u_output_port().Eval(
            live.GetMyContextFromRoot(clone))), 0.0)

    def test_max_accel_validation(self):
        with self.assertRaisesRegex(ConfigError, "max_accel = -1"):
            hl.LiveInputConfig(max_accel=-1.0).validate()

    def test_stick_deadzone(self):
        dut = hl.LiveHumanInput(self.meshcat, hl.LiveInputConfig(deadzone=0.2, sliders=False))
        np.testing.assert_allclose([dut._stick(v) for v in (0.1, -0.2, 0.6, -1.0, 3.0)],
                                   [0.0, 0.0, 0.5, -1.0, 1.0])


if __name__ == "__main__":
    unittest.main()
