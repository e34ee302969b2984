"""The coworker's body in the SceneGraph: what the cameras and Meshcat see.

A MultibodyPlant named "human_geometry" holds the body's geometry only (it is
never simulated: it is not added to the Diagram, so its state is never
integrated); `HumanBodyPositions` maps the walker's state and the arm angles to
that plant's positions and `MultibodyPositionToGeometryPose` turns them into
SceneGraph poses. The robot's "robot_geometry" plant shares the same SceneGraph.
"""

import logging
from typing import NamedTuple

import numpy as np
from pydrake.math import RotationMatrix
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import LeafSystem
from pydrake.systems.rendering import MultibodyPositionToGeometryPose

from handover.config import validate_tree
from handover.frames import SIDES, world_to_trunk
from handover.human import arm as human_arm
from handover.human.body import AddHumanModel, HumanModelConfig, joint_name
from handover.human.walker import PSI, STATE_SIZE

logger = logging.getLogger(__name__)

HANGING_Q = np.array([-np.pi / 2, 0.0])  # q_h of an arm at rest (straight down)
HAND_TARGET_SIZE = 4  # [p_W of the hand target (3), valid flag (> 0.5 = valid)]


class HumanBodyPositions(LeafSystem):
    """Maps the walker's state and a hand target to the geometry plant's positions.

    Both arms hang (q_h = (−π/2, 0)) unless `hand_target` is valid: then the
    receiving arm (the configured side; "auto": the target's side) reaches for
    the target with the elbow-down IK of `human_arm`, after projecting the target
    onto its shoulder plane and front half-annulus. Unconnected `hand_target`
    means hanging.

    .. pydrake_system::

        name: HumanBodyPositions
        input_ports:
        - state
        - hand_target
        output_ports:
        - positions
        - arm_angles

    `arm_angles` is [q_right (2), q_left (2)], rad.

    Args:
        plant: the finalized geometry plant holding the body.
        config: the body.
    """

    def __init__(self, plant: MultibodyPlant, config: HumanModelConfig):
        super().__init__()
        self.plant = plant  # keeps the geometry holder alive with the Diagram
        self._config = config
        self._arms = {side: human_arm.receiving_arm(config.body, side) for side in SIDES}
        instance = plant.GetModelInstanceByName(config.name)
        # Where x_h and the arm angles go in the plant's positions, filled in a
        # vector (no plant Context kept and written here: state outside the Context).
        trunk = plant.GetBodyByName("trunk", instance)
        self._trunk_q = slice(trunk.floating_positions_start(),
                              trunk.floating_positions_start() + 7)  # [q_WHt, p_WHt]
        self._joint_q = {(side, j): plant.GetJointByName(
            joint_name(side, j), instance).position_start()
            for side in SIDES for j in ("shoulder", "elbow")}
        self._default_q = plant.GetPositions(plant.CreateDefaultContext())
        self._state_port = self.DeclareVectorInputPort("state", STATE_SIZE)
        self._target_port = self.DeclareVectorInputPort("hand_target", HAND_TARGET_SIZE)
        self._positions_port = self.DeclareVectorOutputPort(
            "positions", plant.num_positions(), self._calc_positions)
        self._angles_port = self.DeclareVectorOutputPort("arm_angles", 4, self._calc_angles)

    def get_state_input_port(self):
        return self._state_port

    def get_hand_target_input_port(self):
        return self._target_port

    def get_positions_output_port(self):
        return self._positions_port

    def get_arm_angles_output_port(self):
        return self._angles_port

    def arm_angles(self, x_h, hand_target=None) -> dict:
        """q_h per side for this state and target (see the class docstring)."""
        q = {side: HANGING_Q.copy() for side in SIDES}
        if hand_target is None or not hand_target[3] > 0.5:
            return q
        p_W = np.asarray(hand_target[:3], dtype=float)
        if not np.all(np.isfinite(p_W)):
            logger.warning("hand target %s is not finite; the arms hang", p_W)
            return q
        p_HtT = world_to_trunk(x_h, p_W)
        receiving = self._arms[human_arm.receiving_side(self._config.body, p_HtT)]
        p_HsT = receiving.shoulder_from_trunk(p_HtT)
        p_plane, _ = human_arm.project_to_workspace(p_HsT[:2], receiving.arm)
        q[receiving.side] = human_arm.inverse_kinematics(p_plane, receiving.arm).q
        return q

    def _eval(self, context):
        x_h = self._state_port.Eval(context)
        target = self._target_port.Eval(context) if self._target_port.HasValue(context) else None
        return x_h, self.arm_angles(x_h, target)

    def _calc_positions(self, context, output):
        x_h, q = self._eval(context)
        positions = self._default_q.copy()
        q_WHt = RotationMatrix.MakeZRotation(x_h[PSI]).ToQuaternion().wxyz()
        positions[self._trunk_q] = np.concatenate([q_WHt, x_h[:3]])
        for side in SIDES:
            positions[self._joint_q[(side, "shoulder")]] = q[side][0]
            positions[self._joint_q[(side, "elbow")]] = q[side][1]
        output.SetFromVector(positions)

    def _calc_angles(self, context, output):
        _, q = self._eval(context)
        output.SetFromVector(np.concatenate([q["right"], q["left"]]))


class HumanVisual(NamedTuple):
    """What `AddHumanVisual` added (keep the handles)."""

    plant: MultibodyPlant  # the geometry holder, "human_geometry"
    positions: HumanBodyPositions
    to_pose: MultibodyPositionToGeometryPose
    state_input: object  # InputPort: x_h (4)
    hand_target_input: object  # InputPort: [p_W (3), valid]


def AddHumanVisual(builder, scene_graph, config: HumanModelConfig | None = None,
                   name: str = "human_geometry") -> HumanVisual:
    """Adds the coworker's body to `scene_graph`, posed from x_h (and a hand target).

    Connect the walker's `state` to `state_input`; optionally a hand target to
    `hand_target_input` (else the arms hang).

    Args:
        builder: the DiagramBuilder holding `scene_graph`.
        scene_graph: the SceneGraph (shared with the robot's geometry).
        config: the body (default HumanModelConfig()).
        name: the geometry plant's name, the SceneGraph source name (unique).
    """
    config = config or HumanModelConfig()
    validate_tree(config)
    plant = MultibodyPlant(time_step=0.0)
    plant.set_name(name)
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    AddHumanModel(plant, config)
    plant.Finalize()
    positions = builder.AddNamedSystem(f"{name}_positions", HumanBodyPositions(plant, config))
    to_pose = builder.AddNamedSystem(f"{name}_to_pose", MultibodyPositionToGeometryPose(plant))
    builder.Connect(positions.get_positions_output_port(), to_pose.get_input_port())
    builder.Connect(to_pose.get_output_port(), scene_graph.get_source_pose_port(
        plant.get_source_id()))
    return HumanVisual(plant, positions, to_pose, positions.get_state_input_port(),
                       positions.get_hand_target_input_port())
