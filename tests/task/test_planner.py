import copy
import unittest

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from handover.frames import YM_SIZE
from handover.task.motion_plan import PlannerConfig, search_yaw
from handover.phases import Phase
from handover.task.planner import Planner, _PlanState
from handover.task.motion_plan import MotionPlan
from handover.rotations import quat_from_yaw, yaw_rotation

N, T, n = 10, 1.0, 4


def _robot_state(p_WB, yaw):
    x = np.zeros(13 + n)
    x[0:3] = p_WB
    x[3:7] = quat_from_yaw(yaw)
    return x



class TestPlanState(unittest.TestCase):
    def test_a_copy_shares_the_plan_and_not_the_held_attitude(self):
        plan = MotionPlan(np.array([[1.0, 0.0, 0.0], [0.5, 0.0, 0.0]]), 0.0, 0.5)
        s = _PlanState(plan=plan, phase=Phase.WAIT, hold_q_HtB=np.array([1.0, 0, 0, 0]))
        c = copy.deepcopy(s)
        self.assertIs(c.plan, plan)  # immutable, shared
        c.hold_q_HtB[0] = 0.0
        self.assertEqual(s.hold_q_HtB[0], 1.0)
        self.assertEqual((c.phase, c.replans, c.search_t0), (s.phase, s.replans, s.search_t0))

class TestPlanner(unittest.TestCase):
    def make(self, x_r, x_h, u_h=np.zeros(4), phase=Phase.APPROACH):
        builder = DiagramBuilder()
        dut = builder.AddSystem(Planner(PlannerConfig(), n_rotors=n, horizon_steps=N,
                                        horizon_time=T))
        self.sources = {}
        for name, value in [("x_r", x_r), ("x_h", x_h), ("u_h", u_h),
                            ("phase", [float(phase)])]:
            src = builder.AddSystem(ConstantVectorSource(np.asarray(value, float)))
            builder.Connect(src.get_output_port(), dut.GetInputPort(name))
            self.sources[name] = src
        diagram = builder.Build()
        self.simulator = Simulator(diagram)
        self.simulator.Initialize()
        return diagram, dut, self.simulator.get_mutable_context()

    def set_source(self, diagram, context, name, value):
        src = self.sources[name]
        src.get_mutable_source_value(
            src.GetMyMutableContextFromRoot(context)).SetFromVector(
                np.asarray(value, float))

    def test_reference_shape_and_start(self):
        x_h = np.array([1.0, 2.0, 1.4, 0.3])
        p_WB = x_h[:3] + yaw_rotation(0.3) @ np.array([-4.0, 0.5, -0.4])
        diagram, dut, context = self.make(_robot_state(p_WB, 0.0), x_h)
        y = dut.get_output_port().Eval(dut.GetMyContextFromRoot(context))
        self.assertEqual(y.shape, ((N + 1) * YM_SIZE,))
        y = y.reshape(N + 1, YM_SIZE)
        # Node 0 is the robot's own relative position (the plan starts there).
        np.testing.assert_allclose(y[0, 0:3], [-4.0, 0.5, -0.4], atol=1e-9)

    def test_reference_moves_with_the_person(self):
        x_h = np.array([0.0, 0.0, 1.4, 0.0])
        p_rel = np.array([-3.0, -1.0, -0.3])
        x_r = _robot_state(x_h[:3] + p_rel, 0.5)
        # Run A: the person stands still.
        diagram, dut, context = self.make(x_r, x_h)
        self.simulator.AdvanceTo(1.0)
        y_a = dut.get_output_port().Eval(dut.GetMyContextFromRoot(context)).copy()
        # Run B: at 0.5 s the person has walked 2 m and turned 90 degrees, and the
        # robot, rigidly with them, keeps its relative pose.
        diagram, dut, context = self.make(x_r, x_h)
        self.simulator.AdvanceTo(0.5)
        x_h2 = np.array([2.0, 1.0, 1.4, np.pi / 2])
        p_WB2 = x_h2[:3] + yaw_rotation(x_h2[3]) @ p_rel
        self.set_source(diagram, context, "x_h", x_h2)
        self.set_source(diagram, context, "x_r", _robot_state(p_WB2, 0.5 + np.pi / 2))
        self.simulator.AdvanceTo(1.0)
        dut_context = dut.GetMyContextFromRoot(context)
        y_b = dut.get_output_port().Eval(dut_context)
        # The same reference in F_Ht, so it moved with the person in W.
        np.testing.assert_allclose(y_b, y_a, atol=1e-12)
        self.assertEqual(dut.replans(dut_context), 0)

    def test_replans_when_far_off(self):
        x_h = np.array([0.0, 0.0, 1.4, 0.0])
        diagram, dut, context = self.make(_robot_state([-3.0, 0.0, 1.1], 0.0), x_h)
        dut_context = dut.GetMyContextFromRoot(context)
        # The person turns on the spot by 180 degrees: the robot is now in front
        # of them in F_Ht, far from the plan's point behind them.
        self.set_source(diagram, context, "x_h", [0.0, 0.0, 1.4, np.pi])
        self.simulator.AdvanceTo(0.05)
        self.assertEqual(dut.replans(dut_context), 1)
        y = dut.get_output_port().Eval(dut_context).reshape(N + 1, YM_SIZE)
        np.testing.assert_allclose(y[0, 0:3], [3.0, 0.0, -0.3], atol=5e-3)

    def test_search_holds_and_fast_starts_are_capped(self):
        # The run's first SEARCH, before any measurement, holds where the
        # robot is (0.5 m above approach_height here).
        x_h = np.array([0.0, 0.0, 1.4, 0.0])
        diagram, dut, context = self.make(_robot_state([-3.0, 0.0, 1.6], 0.0), x_h,
                                          phase=Phase.SEARCH)
        y = dut.get_output_port().Eval(dut.GetMyContextFromRoot(context)).reshape(N + 1,
                                                                                 YM_SIZE)
        np.testing.assert_allclose(y[:, 0:3], np.tile([-3.0, 0.0, 0.2], (N + 1, 1)),
                                   atol=1e-12)
        np.testing.assert_allclose(y[:, 7:10], 0.0)
        # A robot moving away at 4 m/s: the new plan starts at the cruise speed.
        x_r = _robot_state([-3.0, 0.0, 1.1], 0.0)
        x_r[7:10] = [-4.0, 0.0, 0.0]
        diagram, dut, context = self.make(x_r, x_h)
        y = dut.get_output_port().Eval(dut.GetMyContextFromRoot(context)).reshape(N + 1,
                                                                                 YM_SIZE)
        np.testing.assert_allclose(np.linalg.norm(y[0, 7:10]), PlannerConfig().cruise_speed,
                                   rtol=1e-9)


    def test_search_turns_from_its_own_start(self):
        """The yaw rate of the SEARCH reference follows `search_yaw` from the
        moment SEARCH began, not from t = 0: a sweep, then a steady turn."""
        x_h = np.array([0.0, 0.0, 1.4, 0.0])
        diagram, dut, context = self.make(_robot_state([-2.0, 0.0, 1.1], 0.0), x_h)
        dut_context = dut.GetMyContextFromRoot(context)
        self.simulator.AdvanceTo(1.0)
        self.set_source(diagram, context, "phase", [float(Phase.SEARCH)])
        cfg = PlannerConfig()
        node_t = np.arange(N + 1) * T / N
        for tau in (1.5, 7.0):  # in the sweep, in the turn
            self.simulator.AdvanceTo(1.0 + tau)
            y = dut.get_output_port().Eval(dut_context).reshape(N + 1, YM_SIZE)
            # SEARCH began at the first update after 1.0 s (period 0.02 s).
            _, rate = search_yaw(tau + node_t, cfg)
            np.testing.assert_allclose(y[:, 12], rate, atol=0.02)
            np.testing.assert_allclose(y[:, 7:10], 0.0)  # holds its place
        np.testing.assert_allclose(y[:, 12], cfg.search_spin_rate)


    def test_the_kept_reference_is_the_plans_at_each_time_and_phase(self):
        """`reference` keeps its last value for the same time and plan state:
        it must still follow the time, the phase (SEARCH's yaw) and a new
        plan, whatever the inputs do between reads."""
        x_h = np.array([0.0, 0.0, 1.4, 0.0])
        diagram, dut, context = self.make(_robot_state([-3.0, 0.0, 1.1], 0.0), x_h)
        dut_context = dut.GetMyContextFromRoot(context)

        def check():
            s = dut_context.get_abstract_state(0).get_value()
            y = dut.get_output_port().Eval(dut_context)
            expected = dut._plan_reference(s, dut_context.get_time())
            np.testing.assert_array_equal(y, expected)
            return y.copy()

        y0 = check()
        # The same time and plan, another robot state: the same reference.
        self.set_source(diagram, context, "x_r", _robot_state([-2.5, 0.3, 1.2], 0.4))
        np.testing.assert_array_equal(check(), y0)
        self.simulator.AdvanceTo(0.3)
        self.assertFalse(np.array_equal(check(), y0))  # time moved on
        self.set_source(diagram, context, "phase", [float(Phase.SEARCH)])
        self.simulator.AdvanceTo(0.31)
        y_search = check()  # a new plan (SEARCH's) and its yaw
        self.set_source(diagram, context, "phase", [float(Phase.APPROACH)])
        self.simulator.AdvanceTo(0.33)
        self.assertFalse(np.array_equal(check(), y_search))

    def test_search_after_a_loss_goes_to_the_approach_height(self):
        """A person lost with the robot 0.5 m above `approach_height` (REACH
        lifts it so, and the image's bottom edge then cuts the chest plates):
        SEARCH's reference descends to that height at the robot's place, and
        holds it."""
        x_h = np.array([0.0, 0.0, 1.4, 0.0])
        diagram, dut, context = self.make(_robot_state([0.8, 0.0, 1.6], np.pi), x_h,
                                          phase=Phase.REACH)
        dut_context = dut.GetMyContextFromRoot(context)
        self.simulator.AdvanceTo(0.5)
        self.set_source(diagram, context, "phase", [float(Phase.SEARCH)])
        self.simulator.AdvanceTo(0.55)
        y = dut.get_output_port().Eval(dut_context).reshape(N + 1, YM_SIZE)
        self.assertAlmostEqual(y[0, 2], 0.2, delta=0.02)  # starts where the robot is
        self.assertLess(y[1, 9], -0.05)  # going down
        self.simulator.AdvanceTo(4.0)
        y = dut.get_output_port().Eval(dut_context).reshape(N + 1, YM_SIZE)
        approach_height = PlannerConfig().approach_height
        np.testing.assert_allclose(y[:, 0:3], np.tile([0.8, 0.0, approach_height],
                                                      (N + 1, 1)), atol=1e-9)
        np.testing.assert_allclose(y[:, 7:10], 0.0, atol=1e-9)


class TestWaitHoldsThePose(unittest.TestCase):
    make = TestPlanner.make
    set_source = TestPlanner.set_source

    def test_wait_holds_position_and_attitude_reached(self):
        # The robot in front, turned 0.2 rad away from facing the person and
        # rolled a little: WAIT's reference is that pose, position AND
        # attitude (the tool sits on a stick: turning would move it).
        x_h = np.array([0.5, -0.2, 1.4, 0.4])
        p_rel = np.array([1.0, 0.1, -0.3])
        facing = x_h[3] + np.pi
        x_r = _robot_state(x_h[:3] + yaw_rotation(x_h[3]) @ p_rel, facing + 0.2)
        roll = np.array([np.cos(0.05), np.sin(0.05), 0.0, 0.0])
        from handover.rotations import quat_multiply
        x_r[3:7] = quat_multiply(x_r[3:7], roll)
        diagram, dut, context = self.make(x_r, x_h, phase=Phase.REACH)
        self.simulator.AdvanceTo(0.05)
        self.set_source(diagram, context, "phase", [float(Phase.WAIT)])
        self.simulator.AdvanceTo(0.1)
        y = dut.get_output_port().Eval(dut.GetMyContextFromRoot(context)).reshape(N + 1,
                                                                                 YM_SIZE)
        np.testing.assert_allclose(y[:, 0:3], np.tile(p_rel, (N + 1, 1)), atol=1e-9)
        q_HtB = quat_multiply(quat_from_yaw(-x_h[3]), x_r[3:7])
        q_HtB *= np.sign(q_HtB[0] * y[0, 3])
        np.testing.assert_allclose(y[:, 3:7], np.tile(q_HtB, (N + 1, 1)), atol=1e-9)
        # Back in APPROACH the camera-facing attitude of the plan returns.
        self.set_source(diagram, context, "phase", [float(Phase.APPROACH)])
        self.simulator.AdvanceTo(0.15)
        y = dut.get_output_port().Eval(dut.GetMyContextFromRoot(context)).reshape(N + 1,
                                                                                 YM_SIZE)
        self.assertGreater(np.abs(np.abs(y[0, 3:7] @ q_HtB) - 1.0), 1e-3)
