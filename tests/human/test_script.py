"""The scripted walk (human/script.py)."""

import dataclasses
import unittest

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder

from handover.human import script as hs
from handover.human import walker as hw
from handover.config import ConfigError, load_config
from handover.rotations import wrap_angle


def scripted_diagram(script, z0=1.43):
    builder = DiagramBuilder()
    source = builder.AddNamedSystem("script", hs.ScriptedHumanInput(script, z0))
    dut = builder.AddNamedSystem("walker", hw.HumanWalker(source.initial_state()))
    builder.Connect(source.get_u_output_port(), dut.get_u_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    simulator.get_mutable_integrator().set_target_accuracy(1e-9)
    return simulator, source, dut


class TestScript(unittest.TestCase):
    def test_scripted_profile_passes_its_waypoints(self):
        script = hs.fig4_script(start=(-1.0, 0.5), first=(1.0, 0.0), second=(0.0, 2.0))
        simulator, source, dut = scripted_diagram(script)
        arrivals = source.profile.waypoint_arrivals
        self.assertEqual(len(arrivals), 2)
        for t, x_expected in arrivals:
            simulator.AdvanceTo(t)
            x = dut.get_state_output_port().Eval(dut.GetMyContextFromRoot(
                simulator.get_context()))
            np.testing.assert_allclose(x[:2], x_expected[:2], atol=1e-6)
        np.testing.assert_allclose(arrivals[0][1][:2], [1.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(arrivals[1][1][:2], [0.0, 2.0], atol=1e-12)
        # Facing the walking direction on arrival, then turned to final_yaw = 0.
        np.testing.assert_allclose(arrivals[1][1][3], np.arctan2(2.0, -1.0), atol=1e-12)
        simulator.AdvanceTo(source.profile.end_time + 1.0)
        x = dut.get_state_output_port().Eval(dut.GetMyContextFromRoot(simulator.get_context()))
        np.testing.assert_allclose(x, [0.0, 2.0, 1.43, 0.0], atol=1e-6)
        # The walking speed is the waypoint's.
        t_mid = arrivals[0][0] - 0.5
        np.testing.assert_allclose(np.linalg.norm(source.profile.u_h(t_mid)[:2]), 0.6)

    def test_trunk_frame_arc_closes_a_circle(self):
        # Forward at v with yaw rate w: a circle of radius v/w, back after 2π/w.
        v, w = 0.8, 0.5
        script = hs.HumanScript(initial_position=[2.0, 1.0], initial_yaw=0.4, segments=[
            hs.HumanMotionSegment(duration=2 * np.pi / w, velocity=[v, 0, 0], frame="trunk",
                                  yaw_rate=w)])
        simulator, source, dut = scripted_diagram(script)
        profile = source.profile
        for t in np.linspace(0.0, 2 * np.pi / w, 7)[1:]:
            simulator.AdvanceTo(t)
            x = dut.get_state_output_port().Eval(dut.GetMyContextFromRoot(
                simulator.get_context()))
            np.testing.assert_allclose(x, profile.x_h(t - 1e-12), atol=1e-6)
            # On the circle: centre at p0 + (v/w) (−sin ψ0, cos ψ0).
            centre = np.array([2.0, 1.0]) + v / w * np.array([-np.sin(0.4), np.cos(0.4)])
            np.testing.assert_allclose(np.linalg.norm(x[:2] - centre), v / w, atol=1e-6)
        np.testing.assert_allclose(profile.final_state, [2.0, 1.0, 1.43, 0.4 + 2 * np.pi],
                                   atol=1e-12)

    def test_u_h_is_the_derivative_of_the_scripted_state(self):
        script = hs.HumanScript(segments=[
            hs.HumanMotionSegment(duration=2.0, velocity=[0.5, 0.2, 0.0], frame="trunk",
                                  yaw_rate=0.3),
            hs.HumanMotionSegment(duration=1.0, velocity=[-0.3, 0.1, 0.0], yaw_rate=-0.2)],
            waypoints=[hs.HumanWaypoint(position=[1.0, 1.0], speed=0.5)])
        profile = hs.HumanProfile(script, 1.5)
        h = 1e-6
        for t in np.linspace(0.05, profile.end_time - 0.05, 40):
            if any(abs(t - b) < 1e-3 for b in profile.breakpoints):
                continue
            np.testing.assert_allclose((profile.x_h(t + h) - profile.x_h(t - h)) / (2 * h),
                                       profile.u_h(t), atol=1e-7)
        np.testing.assert_allclose(profile.u_h(-1.0), 0.0)
        np.testing.assert_allclose(profile.u_h(profile.end_time + 1.0), 0.0)

    def test_walks_and_turns_ramp_at_the_script_accelerations(self):
        a, alpha, v, rate = 1.5, 4.0, 1.2, 1.0
        script = hs.HumanScript(turn_rate=rate, walk_accel=a, turn_accel=alpha, waypoints=[
            hs.HumanWaypoint(position=[0.0, 3.0], speed=v, wait=0.5),  # turn π/2, walk 3 m
            hs.HumanWaypoint(position=[0.0, 3.3], speed=v, face_direction=False)])  # 0.3 m
        profile = hs.HumanProfile(script, 1.4)
        t = np.arange(0.0, profile.end_time + 0.5, 1e-3)
        u = np.array([profile.u_h(ti) for ti in t])
        # Continuous, with the script's accelerations as bounds (finite differences).
        du = np.diff(u, axis=0) / 1e-3
        self.assertLessEqual(np.max(np.linalg.norm(du[:, :3], axis=1)), a * (1 + 1e-6))
        self.assertLessEqual(np.max(np.abs(du[:, 3])), alpha * (1 + 1e-6))
        self.assertAlmostEqual(np.max(np.linalg.norm(u[:, :3], axis=1)), v, places=3)
        self.assertAlmostEqual(np.max(np.abs(u[:, 3])), rate, places=3)
        # Rest to rest: the trapezoid's times, by hand (a turn of π/2 at 1 rad/s
        # with 4 rad/s² ramps; 3 m at 1.2 m/s with 1.5 m/s² ramps; then a 0.3 m
        # triangle peaking at sqrt(a d)).
        t_turn = (np.pi / 2) / rate + rate / alpha
        t_walk = 3.0 / v + v / a
        (t1, x1), (t2, x2) = profile.waypoint_arrivals
        self.assertAlmostEqual(t1, 0.5 + t_turn + t_walk, places=9)
        self.assertAlmostEqual(t2 - t1, 2.0 * np.sqrt(0.3 / a), places=9)
        np.testing.assert_allclose(x1, [0.0, 3.0, 1.4, np.pi / 2], atol=1e-12)
        np.testing.assert_allclose(x2[:2], [0.0, 3.3], atol=1e-12)
        peak = max(np.linalg.norm(profile.u_h(ti)[:3]) for ti in np.linspace(t1, t2, 201))
        self.assertAlmostEqual(peak, np.sqrt(a * 0.3), places=3)
        # The closed-form state integrates u_h (a simulated walker follows it).
        simulator, source, dut = scripted_diagram(script, 1.4)
        for ti in (0.5 + 0.1, 0.5 + t_turn + 0.3, t1 - 0.2, t2):
            simulator.AdvanceTo(ti)
            x = dut.get_state_output_port().Eval(dut.GetMyContextFromRoot(
                simulator.get_context()))
            np.testing.assert_allclose(x, source.profile.x_h(ti), atol=1e-6)

    def grasped_at(self, script, t_grasp, duration):
        """The walker under `script` when the grasp time reads `t_grasp`."""
        from pydrake.systems.primitives import ConstantVectorSource
        builder = DiagramBuilder()
        source = builder.AddNamedSystem("script", hs.ScriptedHumanInput(script, 1.43))
        dut = builder.AddNamedSystem("walker", hw.HumanWalker(source.initial_state()))
        grasp = builder.AddNamedSystem("grasp", ConstantVectorSource([t_grasp]))
        builder.Connect(grasp.get_output_port(), source.get_grasp_time_input_port())
        builder.Connect(source.get_u_output_port(), dut.get_u_input_port())
        simulator = Simulator(builder.Build())
        simulator.get_mutable_integrator().set_target_accuracy(1e-9)
        context = simulator.get_context()
        state = lambda: dut.get_state_output_port().Eval(dut.GetMyContextFromRoot(context))
        u_h = lambda: source.get_u_output_port().Eval(source.GetMyContextFromRoot(context))
        samples = {}
        for t in sorted(duration):
            simulator.AdvanceTo(t)
            samples[t] = (state().copy(), u_h().copy())
        return source, samples

    def test_u_h_follows_the_grasp_time_read_at_one_time(self):
        # The source keeps its last value: at one time, a grasp time that
        # comes, changes or goes must still give that grasp's walk.
        script = hs.HumanScript(initial_position=[1.0, 2.0], initial_yaw=0.3, waypoints=[
            hs.HumanWaypoint(position=[6.0, 4.0], speed=0.5)], after_grasp=[
            hs.HumanWaypoint(position=[0.0, 1.5], speed=0.8)])

        def u_h(source, context, t_grasp):
            source.get_grasp_time_input_port().FixValue(context, [t_grasp])
            return source.get_u_output_port().Eval(context).copy()

        source = hs.ScriptedHumanInput(script, 1.43)
        context = source.CreateDefaultContext()
        context.SetTime(5.0)
        walking = u_h(source, context, np.nan)
        np.testing.assert_array_equal(walking, source.profile.u_h(5.0))
        for t_grasp in (4.0, 4.5, 4.0):
            fresh = hs.ScriptedHumanInput(script, 1.43)
            fresh_context = fresh.CreateDefaultContext()
            fresh_context.SetTime(5.0)
            expected = u_h(fresh, fresh_context, t_grasp)
            np.testing.assert_array_equal(u_h(source, context, t_grasp), expected)
            self.assertGreater(np.abs(expected - walking).max(), 0.1)
        np.testing.assert_array_equal(u_h(source, context, 6.0), walking)  # not yet
        np.testing.assert_array_equal(u_h(source, context, np.nan), walking)

    def test_after_grasp_walk_starts_at_the_grasp_in_its_trunk_frame(self):
        # Walking at 0.5 m/s, heading 0.38 rad, when the hand takes the object at 4 s;
        # after it: stop, wait 0.5 s, then walk 1.5 m to the left of the trunk
        # at the grasp, and turn back to the yaw then.
        script = hs.HumanScript(initial_position=[1.0, 2.0], initial_yaw=0.3,
                                walk_accel=1.5, turn_accel=4.0, waypoints=[
                                    hs.HumanWaypoint(position=[6.0, 4.0], speed=0.5)],
                                after_grasp=[hs.HumanWaypoint(position=[0.0, 1.5], speed=0.8,
                                                              wait=0.5, final_yaw=0.0)])
        self.assertIsNone(hs.ScriptedHumanInput(dataclasses.replace(script, after_grasp=[]),
                                                1.43).get_grasp_time_input_port())
        t_grasp = 4.0
        source, samples = self.grasped_at(script, t_grasp, [3.9, 4.2, 30.0])
        x_g = source.profile.x_h(t_grasp)
        self.assertGreater(np.linalg.norm(source.profile.u_h(t_grasp)[:2]), 0.4)  # walking
        x_before, u_before = samples[3.9]
        np.testing.assert_allclose(x_before, source.profile.x_h(3.9), atol=1e-6)
        np.testing.assert_allclose(u_before, source.profile.u_h(3.9))
        np.testing.assert_allclose(samples[4.2][1], 0.0)  # stopped, waiting
        # Hand formula: 1.5 m along the trunk's left axis at the grasp.
        psi = x_g[3]
        goal = x_g[:2] + 1.5 * np.array([-np.sin(psi), np.cos(psi)])
        x_end, u_end = samples[30.0]
        np.testing.assert_allclose(x_end[:2], goal, atol=1e-5)
        self.assertAlmostEqual(float(wrap_angle(x_end[3] - psi)), 0.0, delta=1e-5)
        np.testing.assert_allclose(u_end, 0.0)

    def test_no_grasp_plays_the_script_alone(self):
        script = hs.HumanScript(waypoints=[hs.HumanWaypoint(position=[2.0, 0.0], speed=0.8)],
                                after_grasp=[hs.HumanWaypoint(position=[-3.0, 0.0])])
        source, samples = self.grasped_at(script, np.nan, [1.0, 10.0])
        for t, (x, u) in samples.items():
            np.testing.assert_allclose(x, source.profile.x_h(t), atol=1e-6)
            np.testing.assert_allclose(u, source.profile.u_h(t))
        np.testing.assert_allclose(samples[10.0][0][:2], [2.0, 0.0], atol=1e-6)

    def test_null_accelerations_step(self):
        script = hs.HumanScript(walk_accel=None, turn_accel=None, waypoints=[
            hs.HumanWaypoint(position=[2.0, 0.0], speed=0.8)])
        profile = hs.HumanProfile(script, 1.4)
        np.testing.assert_allclose(profile.u_h(1e-6), [0.8, 0.0, 0.0, 0.0])
        self.assertAlmostEqual(profile.end_time, 2.0 / 0.8)

    def test_script_from_yaml_and_validation(self):
        dut = load_config(hs.HumanScript, data="""
initial_position: [0.0, 1.0]
segments:
  - {duration: 2.0, velocity: [0.5, 0.0, 0.0], frame: trunk, yaw_rate: 0.1}
waypoints:
  - {position: [2.0, 2.0], speed: 0.8, wait: 1.0}
  - {position: [0.0, 2.0], speed: 0.8, face_direction: false, final_yaw: 1.57}
""")
        self.assertEqual(len(dut.waypoints), 2)
        self.assertIsNone(dut.waypoints[0].final_yaw)
        np.testing.assert_allclose(hs.HumanProfile(dut, 1.4).waypoint_arrivals[-1][1][:2],
                                   [0.0, 2.0])
        with self.assertRaisesRegex(ConfigError, r"segments\[0\].frame = 'body'"):
            load_config(hs.HumanScript, data="segments: [{frame: body}]\n")
        with self.assertRaisesRegex(ConfigError, r"waypoints\[0\].speed"):
            load_config(hs.HumanScript, data="waypoints: [{position: [1, 1], speed: 0}]\n")
        with self.assertRaisesRegex(ConfigError, "turn_rate"):
            load_config(hs.HumanScript, data="turn_rate: -1\n")
        with self.assertRaisesRegex(ConfigError, "walk_accel = 0"):
            load_config(hs.HumanScript, data="walk_accel: 0\n")
        with self.assertRaisesRegex(ConfigError, "turn_accel"):
            load_config(hs.HumanScript, data="turn_accel: .nan\n")
        self.assertIsNone(load_config(hs.HumanScript, data="walk_accel: null\n").walk_accel)
