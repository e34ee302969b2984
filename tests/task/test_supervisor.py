import unittest

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from handover.human import arm as human_arm
from handover.robot.model import hover_state
from handover.perception.human_filter import HumanFilterStatus
from handover.task.motion_plan import PlannerConfig
from handover.task.phase_logic import SupervisorConfig
from handover.phases import Phase
from handover.robot.config import load_robot
from handover.rotations import yaw_rotation
from handover.task.supervisor import PhaseSupervisor


class TestPhaseSupervisor(unittest.TestCase):
    def setUp(self):
        self.params = load_robot("quadrotor").params()
        self.body = human_arm.HumanBodyConfig()
        self.planner = PlannerConfig()
        self.x_h = np.array([0.5, 1.0, self.body.shoulder_height_m(), -0.7])

    def make(self, p_HtB, u_h=np.zeros(4), seen_ago=0.0, initialized=1.0):
        yaw = self.x_h[3] + np.pi
        x_r = hover_state(self.params, p_WB=self.x_h[:3] + yaw_rotation(self.x_h[3]) @ p_HtB,
                          yaw=yaw)
        status = np.zeros(len(HumanFilterStatus._fields))
        status[0], status[1] = initialized, seen_ago
        builder = DiagramBuilder()
        dut = builder.AddSystem(PhaseSupervisor(SupervisorConfig(), self.planner,
                                                self.params,
                                                human_arm.receiving_arm(self.body, "right")))
        for name, value in [("x_r", x_r), ("x_h", self.x_h), ("u_h", u_h),
                            ("human_filter_status", status), ("grasped", [0.0])]:
            src = builder.AddSystem(ConstantVectorSource(np.asarray(value, float)))
            builder.Connect(src.get_output_port(), dut.GetInputPort(name))
        simulator = Simulator(builder.Build())
        return dut, simulator

    def phase_after(self, duration, **kwargs):
        dut, simulator = self.make(**kwargs)
        simulator.AdvanceTo(duration)
        context = dut.GetMyContextFromRoot(simulator.get_context())
        return Phase.from_value(dut.GetOutputPort("phase").Eval(context)[0]), dut, context

    def test_in_front_goes_to_reach(self):
        p_app = np.array([self.planner.approach_distance, 0.0, self.planner.approach_height])
        phase, dut, context = self.phase_after(2.0, p_HtB=p_app)
        self.assertEqual(phase, Phase.REACH)
        obs = dut.observe(context)
        self.assertAlmostEqual(obs.distance_to_approach_point, 0.0, places=9)
        self.assertFalse(obs.object_in_workspace)  # 1.3 m away: out of reach

    def test_behind_stays_in_approach(self):
        phase, _, _ = self.phase_after(2.0, p_HtB=np.array([-3.0, 0.0, 0.0]))
        self.assertEqual(phase, Phase.APPROACH)

    def test_lost_person_searches(self):
        phase, _, _ = self.phase_after(2.0, p_HtB=np.array([-3.0, 0.0, 0.0]), seen_ago=5.0)
        self.assertEqual(phase, Phase.SEARCH)

    def test_starts_searching_until_the_person_is_seen(self):
        phase, _, _ = self.phase_after(0.1, p_HtB=np.array([-3.0, 0.0, 0.0]),
                                       seen_ago=np.inf, initialized=0.0)
        self.assertEqual(phase, Phase.SEARCH)
        phase, dut, context = self.phase_after(1.0, p_HtB=np.array([-3.0, 0.0, 0.0]))
        self.assertEqual(phase, Phase.APPROACH)
        self.assertEqual([h[1:] for h in dut.phase_state(context).history],
                         [(Phase.SEARCH, Phase.APPROACH)])

    def test_object_in_workspace_observed(self):
        # The robot placed so its object is 0.45 m in front of the right shoulder.
        p_HsO = np.array([0.45, -0.15, 0.0])
        p_HtO = human_arm.receiving_arm(self.body, "right").trunk_from_shoulder(p_HsO)
        p_HtB = p_HtO - yaw_rotation(np.pi) @ self.params.p_BO
        dut, simulator = self.make(p_HtB=p_HtB)
        obs = dut.observe(dut.GetMyContextFromRoot(simulator.get_context()))
        self.assertTrue(obs.object_in_workspace)
        # Just outside the outer circle, within the tolerance: still in; beyond: out.
        r = self.body.arm().reach
        tol = SupervisorConfig().workspace_tolerance
        for extra, expected in [(0.5 * tol, True), (2.0 * tol, False)]:
            direction = np.array([0.6, -0.8, 0.0])
            p_HsO = (r + extra) * direction
            p_HtO = human_arm.receiving_arm(self.body, "right").trunk_from_shoulder(p_HsO)
            p_HtB = p_HtO - yaw_rotation(np.pi) @ self.params.p_BO
            dut, simulator = self.make(p_HtB=p_HtB)
            obs = dut.observe(dut.GetMyContextFromRoot(simulator.get_context()))
            self.assertEqual(obs.object_in_workspace, expected, extra)

    def test_observation_equals_the_frames_and_ergonomics_functions(self):
        # The observation's compiled geometry against the functions it stands
        # for, bit for bit, at random relative poses, velocities and yaws.
        from handover import frames
        from handover.human import ergonomics
        receiving = human_arm.receiving_arm(self.body, "right")
        dut, simulator = self.make(p_HtB=np.array([1.0, 0.2, 0.3]))
        context = dut.GetMyContextFromRoot(simulator.get_context())
        rng = np.random.default_rng(7)
        config = SupervisorConfig()
        for _ in range(200):
            x_h = np.array([*rng.uniform(-3, 3, 2), self.body.shoulder_height_m(),
                            rng.uniform(-np.pi, np.pi)])
            x_r = hover_state(self.params, p_WB=x_h[:3] + rng.uniform(-1.5, 1.5, 3),
                              yaw=rng.uniform(-np.pi, np.pi))
            x_r[7:13] = rng.uniform(-1, 1, 6)  # v_WB, w_BB
            u_h = rng.uniform(-1, 1, 4)
            dut.GetInputPort("x_r").FixValue(context, x_r)
            dut.GetInputPort("x_h").FixValue(context, x_h)
            dut.GetInputPort("u_h").FixValue(context, u_h)
            obs = dut.observe(context)
            x = np.concatenate([x_r, x_h])
            p_HtB = frames.trunk_relative_pose(x)[0]
            v_HtB = frames.trunk_relative_velocity(x, u_h)[0]
            p_HsO, _ = frames.object_in_shoulder(x, self.params.p_BO, receiving.p_HtHs,
                                                 frames.R_HtHs)
            y_w = float(ergonomics.y_w(p_HsO, receiving.arm).value)
            in_plane = abs(float(ergonomics.y_z(p_HsO).value)) < config.workspace_plane_tolerance
            p_app = np.array([self.planner.approach_distance, 0.0,
                              self.planner.approach_height])
            self.assertEqual(obs.distance_to_approach_point,
                             float(np.linalg.norm(p_HtB - p_app)))
            self.assertEqual(obs.relative_speed, float(np.linalg.norm(v_HtB)))
            self.assertEqual(obs.human_speed, float(np.linalg.norm(u_h[:2])))
            self.assertEqual(obs.object_in_workspace,
                             y_w <= config.workspace_tolerance and in_plane)
            self.assertEqual(obs.object_near_workspace,
                             y_w <= config.reach_stall_tolerance and in_plane)
            self.assertEqual(obs.retreat_done, bool(
                np.hypot(p_HtB[0], p_HtB[1]) > self.planner.retreat_distance - 0.2))
