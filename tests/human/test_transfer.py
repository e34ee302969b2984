import unittest

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from handover import frames
from handover.human import arm as human_arm
from handover.robot.model import hover_state
from handover.phases import Phase
from handover.robot.config import load_robot
from handover.rotations import quat_from_yaw, yaw_rotation
from handover.human.transfer import ObjectTransfer, TransferConfig, step_toward


class TestObjectTransfer(unittest.TestCase):
    def setUp(self):
        self.params = load_robot("quadrotor").params()
        self.body = human_arm.HumanBodyConfig()
        self.x_h = np.array([1.0, -0.5, self.body.shoulder_height_m(), 0.4])

    def robot_state_with_object_at(self, p_HsO, side="right"):
        """The robot level, facing the person, with its object at p_HsO."""
        R_WHt = yaw_rotation(self.x_h[3])
        p_HtO = human_arm.receiving_arm(self.body, side).trunk_from_shoulder(p_HsO)
        yaw = self.x_h[3] + np.pi
        R_WB = yaw_rotation(yaw)
        p_WB = self.x_h[:3] + R_WHt @ p_HtO - R_WB @ self.params.p_BO
        return hover_state(self.params, p_WB=p_WB, yaw=yaw)

    def simulate(self, x_r, phase, duration):
        builder = DiagramBuilder()
        dut = builder.AddSystem(ObjectTransfer(TransferConfig(), self.params,
                                               human_arm.receiving_arm(self.body, "right")))
        for name, value in [("robot_state", x_r), ("human_state", self.x_h),
                            ("phase", [float(phase)])]:
            src = builder.AddSystem(ConstantVectorSource(np.asarray(value, float)))
            builder.Connect(src.get_output_port(), dut.GetInputPort(name))
        simulator = Simulator(builder.Build())
        context = dut.GetMyContextFromRoot(simulator.get_mutable_context())
        out = lambda name: dut.GetOutputPort(name).Eval(context).copy()
        before = {name: out(name) for name in ("grasped", "grasp_time", "object_pose")}
        simulator.AdvanceTo(duration)
        after = {name: out(name)
                 for name in ("grasped", "grasp_time", "hand_target", "object_pose")}
        return dut, before, after

    def test_hand_takes_the_object(self):
        p_HsO = np.array([0.45, -0.1, 0.02])  # in reach, 2 cm off the arm plane
        x_r = self.robot_state_with_object_at(p_HsO)
        dut, before, after = self.simulate(x_r, Phase.TRANSFER, 3.0)
        # Before: on the robot (its weight acts there: the plant's default
        # (3c) term); after: in the hand (to the plant's object_grasped).
        p_WO_robot, _ = dut.object_in_world(x_r)
        np.testing.assert_allclose(before["object_pose"][:3], p_WO_robot, atol=1e-12)
        self.assertEqual(before["grasped"][0], 0.0)
        self.assertEqual(after["grasped"][0], 1.0)
        # When: NaN before; after, a tick of the hand's update within the run.
        self.assertTrue(np.isnan(before["grasp_time"][0]))
        self.assertTrue(0.0 < after["grasp_time"][0] < 3.0)
        self.assertAlmostEqual(after["grasp_time"][0] / TransferConfig().period,
                               round(after["grasp_time"][0] / TransferConfig().period))
        np.testing.assert_allclose(after["object_pose"][:3], after["hand_target"][:3])
        # The hand is in its arm plane, at the object's in-plane point.
        np.testing.assert_allclose(after["hand_target"][:3],
                                   p_WO_robot - yaw_rotation(self.x_h[3]) @
                                   frames.R_HtHs @ [0, 0, p_HsO[2]], atol=1e-9)

    def test_no_grasp_out_of_plane_or_outside_transfer(self):
        _, _, after = self.simulate(self.robot_state_with_object_at(
            np.array([0.45, -0.1, 0.2])), Phase.TRANSFER, 3.0)
        self.assertEqual(after["grasped"][0], 0.0)
        _, _, after = self.simulate(self.robot_state_with_object_at(
            np.array([0.45, -0.1, 0.0])), Phase.WAIT, 3.0)
        self.assertEqual(after["grasped"][0], 0.0)
        arm = self.body.arm()
        rest_W = self.x_h[:3] + yaw_rotation(self.x_h[3]) @ (
            frames.p_HtHs("right", self.body.shoulder_width_m()) + frames.R_HtHs @ [0, -arm.reach, 0])
        np.testing.assert_allclose(after["hand_target"][:3], rest_W, atol=1e-12)

    def test_the_person_leans_a_few_cm_beyond_the_arm(self):
        # Radially outside the outer circle (the arm's reach) by 5 cm: taken
        # by leaning (lean_reach 8 cm); by 15 cm: the hand stops on the circle.
        arm = self.body.arm()
        direction = np.array([0.8, -0.6])
        lean = TransferConfig().lean_reach
        for beyond, taken in ((0.5 * lean, 1.0), (lean + 0.07, 0.0)):
            p_HsO = np.array([*((arm.reach + beyond) * direction), 0.0])
            _, _, after = self.simulate(self.robot_state_with_object_at(p_HsO),
                                        Phase.TRANSFER, 4.0)
            self.assertEqual(after["grasped"][0], taken, f"{beyond} m beyond the reach")
            if not taken:
                p_W_circle = self.x_h[:3] + yaw_rotation(self.x_h[3]) @ (
                    frames.p_HtHs("right", self.body.shoulder_width_m())
                    + frames.R_HtHs @ [*(arm.reach * direction), 0.0])
                np.testing.assert_allclose(after["hand_target"][:3], p_W_circle, atol=1e-9)

    def test_step_toward(self):
        p = step_toward(np.zeros(2), np.array([3.0, 4.0]), 1.0)
        np.testing.assert_allclose(p, [0.6, 0.8])
        np.testing.assert_allclose(step_toward(p, np.array([0.6, 0.9]), 1.0), [0.6, 0.9])


class TestObjectVisual(unittest.TestCase):
    def test_object_geometry_follows_the_pose(self):
        from pydrake.geometry import SceneGraph
        from handover.human.transfer import AddObjectVisual
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        pose = np.array([0.3, -0.2, 1.1, *quat_from_yaw(0.7)])
        src = builder.AddSystem(ConstantVectorSource(pose))
        plant = AddObjectVisual(builder, scene_graph, src.get_output_port())
        diagram = builder.Build()
        context = diagram.CreateDefaultContext()
        query = scene_graph.get_query_output_port().Eval(
            scene_graph.GetMyContextFromRoot(context))
        inspector = query.inspector()
        frame = plant.GetBodyFrameIdOrThrow(plant.GetBodyByName("tool").index())
        X_WO = query.GetPoseInWorld(frame)
        np.testing.assert_allclose(X_WO.translation(), pose[:3], atol=1e-12)
        np.testing.assert_allclose(X_WO.rotation().matrix(), yaw_rotation(0.7), atol=1e-12)
        self.assertEqual(len(inspector.GetGeometries(frame)), 2)
