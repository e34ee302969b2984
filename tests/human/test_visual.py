import unittest

import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder

from clone_check import assert_clone_reproduces
from handover import frames
from handover.human.body import HumanModelConfig, joint_name
from handover.human.visual import AddHumanVisual
from handover.human.walker import HumanWalker
from handover.human.script import ScriptedHumanInput, fig4_script


class TestHumanBodyPositions(unittest.TestCase):
    def setUp(self):
        self.config = HumanModelConfig()
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        self.visual = AddHumanVisual(builder, scene_graph, self.config)
        self.script = builder.AddSystem(
            ScriptedHumanInput(fig4_script(), self.config.body.shoulder_height_m()))
        self.walker = builder.AddSystem(HumanWalker(self.script.initial_state()))
        builder.Connect(self.script.get_u_output_port(), self.walker.get_u_input_port())
        builder.Connect(self.walker.get_state_output_port(), self.visual.state_input)
        self.diagram = builder.Build()
        self.dut = self.visual.positions

    def test_positions_are_the_plants_for_the_pose_and_angles(self):
        """The plant's positions set through its own Context (free body pose,
        joint angles) equal the output, bit for bit."""
        plant = self.visual.plant
        instance = plant.GetModelInstanceByName(self.config.name)
        plant_context = plant.CreateDefaultContext()
        context = self.dut.CreateDefaultContext()
        for x_h, target in [([0.3, -0.2, 1.4, 2.9], None),
                            ([1.0, 0.5, 1.4, -7.0], [1.5, 0.1, 1.3, 1.0])]:
            self.dut.get_state_input_port().FixValue(context, x_h)
            if target is not None:
                self.dut.get_hand_target_input_port().FixValue(context, target)
            q = self.dut.arm_angles(np.array(x_h), target)
            plant.SetFreeBodyPose(plant_context, plant.GetBodyByName("trunk", instance),
                                  RigidTransform(RotationMatrix.MakeZRotation(x_h[3]),
                                                 x_h[:3]))
            for side in frames.SIDES:
                for j, joint in enumerate(("shoulder", "elbow")):
                    plant.GetJointByName(joint_name(side, joint), instance).set_angle(
                        plant_context, q[side][j])
            np.testing.assert_array_equal(
                self.dut.get_positions_output_port().Eval(context),
                plant.GetPositions(plant_context))

    def test_a_cloned_context_reproduces_the_next_steps(self):
        assert_clone_reproduces(self, self.diagram, self.diagram.CreateDefaultContext(),
                                t_split=4.5, duration=0.5,
                                ports=[self.dut.get_positions_output_port(),
                                       self.dut.get_arm_angles_output_port()])


if __name__ == "__main__":
    unittest.main()
