"""The transfer the paper leaves to the person: the simulated person takes the object.

`ObjectTransfer` is part of the simulated world, not of the robot: it moves
the receiving hand and decides when the hand holds the object. While the
object hangs on the robot, its weight acts on the robot through the last term
of (3c); once grasped it moves with the hand and the wrench steps to zero,
a disturbance the NMPC must absorb (the paper neglects it, IV-B).
"""

import dataclasses
import logging

import numpy as np
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem
from pydrake.systems.primitives import MatrixGain
from pydrake.systems.rendering import MultibodyPositionToGeometryPose

from handover import frames
from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.config import require, validate_tree
from handover.robot.model import P_WB, Q_WB, GtmrParams, state_size
from handover.phases import Phase
from handover.rotations import quat_to_rotation, rotation_to_quat, yaw_rotation
from handover.utils import ConfigureParser, step_toward

TOOL_MODEL_URL = "package://handover/objects/tool.sdf"

logger = logging.getLogger(__name__)

# Discrete state of ObjectTransfer.
_ATTACHED = 0  # 0: on the robot, 1: in the hand
_HAND = slice(1, 3)  # the receiving hand in the arm plane (x_Hs, y_Hs) [m]
_T_GRASP = 3  # when the hand took the object [s] (NaN before)
_STATE_SIZE = 4


@dataclasses.dataclass
class TransferConfig:
    """How the simulated person reaches for and takes the object."""

    # Speed of the hand along its straight path in the arm plane [m/s]; a
    # natural reaching speed is 0.3–0.6 m/s.
    hand_speed: float = 0.4
    # The hand takes the object when it is this close to the object's
    # projection onto the arm plane [m] ...
    grasp_distance: float = 0.03
    # ... and the object is at most this far from the arm plane (|y_z|, (16))
    # [m]: a hand is ~0.08 m wide and the wrist can bend out of the plane.
    off_plane_tolerance: float = 0.08
    # The person leans (trunk, shoulder) to take an object this far beyond
    # the arm's workspace (radially outside its outer circle) [m]. The
    # paper's OCP leaves the object where the torque, distance (18) and
    # visibility terms balance, which can be a few cm outside the circle:
    # a person leans the few cm rather than wait. 0: the arm only.
    lean_reach: float = 0.08
    # Update period of the hand [s].
    period: float = 0.01

    def validate(self):
        for name in ("hand_speed", "grasp_distance", "off_plane_tolerance", "period"):
            value = getattr(self, name)
            require(value > 0, name, value, "> 0")
        require(0.0 <= self.lean_reach <= 0.3, "lean_reach", self.lean_reach,
                "in [0, 0.3] m")


class ObjectTransfer(LeafSystem):
    """The simulated person's receiving hand and where the object is.

    In TRANSFER the hand moves at `hand_speed` straight toward the object's
    point in the arm plane (projected onto the reachable front half-annulus);
    it grasps when within `grasp_distance` with the object near the arm
    plane. Outside TRANSFER, before a grasp, the hand returns to rest. After
    the grasp the hand holds the object where it took it.

    .. pydrake_system::

        name: ObjectTransfer
        input_ports:
        - robot_state
        - human_state
        - phase
        output_ports:
        - hand_target
        - object_pose
        - grasped
        - grasp_time

    - robot_state (13 + n), human_state (4): the TRUE states (this is the world).
    - hand_target (4): [p_W of the hand, valid = 1], for the human's geometry.
    - object_pose (7): [p_WO (3), q_WO (4)].
    - grasped (1): 1 once the hand holds the object (to the plant's
      `object_grasped`: the object's weight leaves the robot then).
    - grasp_time (1): when the hand took it [s], NaN before (for a script's
      `after_grasp` walk).

    Args:
        config: the reach.
        robot: the robot's parameters (p_BO, R_BO, object mass).
        receiving: the receiving arm (`human_arm.receiving_arm`).
    """

    def __init__(self, config: TransferConfig, robot: GtmrParams,
                 receiving: human_arm.ReceivingArm):
        super().__init__()
        validate_tree(config)
        self._config = config
        self._robot = robot
        self._receiving = receiving
        self._arm = receiving.arm
        self._rest = np.array([0.0, -self._arm.reach])
        initial = np.zeros(_STATE_SIZE)
        initial[_HAND] = self._rest
        initial[_T_GRASP] = np.nan
        self._state_index = self.DeclareDiscreteState(initial)
        self._robot_port = self.DeclareVectorInputPort("robot_state", state_size(robot.n))
        self._human_port = self.DeclareVectorInputPort("human_state", 4)
        self._phase_port = self.DeclareVectorInputPort("phase", 1)
        self.DeclarePeriodicDiscreteUpdateEvent(config.period, 0.0, self._update)
        ticket = {self.xd_ticket(), self.all_input_ports_ticket()}
        self.DeclareVectorOutputPort("hand_target", 4, self._calc_hand_target,
                                     prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort("object_pose", 7, self._calc_object_pose,
                                     prerequisites_of_calc=ticket)
        self.DeclareVectorOutputPort("grasped", 1, self._calc_grasped,
                                     prerequisites_of_calc={self.xd_ticket()})
        self.DeclareVectorOutputPort(
            "grasp_time", 1,
            lambda c, o: o.SetAtIndex(0, self._state(c)[_T_GRASP]),
            prerequisites_of_calc={self.xd_ticket()})

    @property
    def side(self) -> str:
        return self._receiving.side

    def object_in_world(self, x_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """p_WO and R_WO while the object is on the robot."""
        R_WB = quat_to_rotation(x_r[Q_WB])
        return x_r[P_WB] + R_WB @ self._robot.p_BO, R_WB @ self._robot.R_BO

    def hand_in_world(self, x_h: np.ndarray, hand: np.ndarray) -> np.ndarray:
        """p_W of the hand at `hand` (x_Hs, y_Hs) in the receiving arm's plane."""
        p_HtH = self._receiving.trunk_from_shoulder([hand[0], hand[1], 0.0])
        return frames.trunk_to_world(x_h, p_HtH)

    def object_in_shoulder(self, x_r: np.ndarray, x_h: np.ndarray) -> np.ndarray:
        """p_HsO of the object on the robot, in the receiving shoulder frame."""
        p_HsO, _ = frames.object_in_shoulder(np.concatenate([x_r, x_h]), self._robot.p_BO,
                                             self._receiving.p_HtHs, frames.R_HtHs)
        return p_HsO

    def hand_goal(self, p_HsO: np.ndarray) -> np.ndarray:
        """Where the hand reaches for the object at p_HsO, (x_Hs, y_Hs) [m]:
        the object itself when it is in the front workspace or at most
        `lean_reach` outside it, else its projection onto the workspace."""
        if human_ergonomics.y_w(p_HsO, self._arm).value <= self._config.lean_reach:
            return np.array(p_HsO[:2], dtype=float)
        goal, _ = human_arm.project_to_workspace(p_HsO[:2], self._arm)
        return goal

    def _update(self, context, discrete_state):
        s = context.get_discrete_state(self._state_index).get_value().copy()
        if s[_ATTACHED] > 0.5:
            return  # the hand holds the object where it took it
        x_r = self._robot_port.Eval(context)
        x_h = self._human_port.Eval(context)
        phase = Phase.from_value(self._phase_port.Eval(context)[0])
        step = self._config.hand_speed * self._config.period
        hand = s[_HAND]
        if phase == Phase.TRANSFER:
            p_HsO = self.object_in_shoulder(x_r, x_h)
            goal = self.hand_goal(p_HsO)
            hand = step_toward(hand, goal, step)
            if (np.linalg.norm(hand - p_HsO[:2]) < self._config.grasp_distance
                    and abs(p_HsO[2]) < self._config.off_plane_tolerance):
                s[_ATTACHED] = 1.0
                s[_T_GRASP] = context.get_time()
                hand = p_HsO[:2].copy()
                logger.info("t = %.2f s: the %s hand took the object", context.get_time(),
                            self._receiving.side)
        else:
            hand = step_toward(hand, self._rest, step)
        s[_HAND] = hand
        discrete_state.get_mutable_vector(self._state_index).SetFromVector(s)

    def _state(self, context) -> np.ndarray:
        return context.get_discrete_state(self._state_index).get_value()

    def _calc_hand_target(self, context, output: BasicVector):
        p_W = self.hand_in_world(self._human_port.Eval(context), self._state(context)[_HAND])
        output.SetFromVector(np.concatenate([p_W, [1.0]]))

    def _calc_object_pose(self, context, output: BasicVector):
        s = self._state(context)
        if s[_ATTACHED] < 0.5:
            p_WO, R_WO = self.object_in_world(self._robot_port.Eval(context))
        else:
            x_h = self._human_port.Eval(context)
            p_WO, R_WO = self.hand_in_world(x_h, s[_HAND]), yaw_rotation(x_h[3])
        output.SetFromVector(np.concatenate([p_WO, rotation_to_quat(R_WO)]))

    def _calc_grasped(self, context, output: BasicVector):
        output.SetAtIndex(0, float(self._state(context)[_ATTACHED] > 0.5))


def AddObjectVisual(builder: DiagramBuilder, scene_graph, object_pose_port,
                    model_url: str = TOOL_MODEL_URL) -> MultibodyPlant:
    """Shows the carried object where `object_pose_port` ([p_WO, q_WO]) says.

    A MultibodyPlant named "object_geometry" holds the tool's geometry only
    (never simulated), like the robot's and the person's geometry plants.

    Returns:
        the geometry plant.
    """
    plant = MultibodyPlant(0.0)
    plant.set_name("object_geometry")
    plant.RegisterAsSourceForSceneGraph(scene_graph)
    ConfigureParser(Parser(plant)).AddModels(url=model_url)
    plant.Finalize()
    # The free body's positions are [q_WO (4), p_WO (3)]: permute [p, q].
    permutation = np.zeros((7, 7))
    permutation[0:4, 3:7] = np.eye(4)
    permutation[4:7, 0:3] = np.eye(3)
    reorder = builder.AddNamedSystem("object_positions", MatrixGain(permutation))
    to_pose = builder.AddNamedSystem("object_to_pose",
                                     MultibodyPositionToGeometryPose(plant))
    builder.Connect(object_pose_port, reorder.get_input_port())
    builder.Connect(reorder.get_output_port(), to_pose.get_input_port())
    builder.Connect(to_pose.get_output_port(),
                    scene_graph.get_source_pose_port(plant.get_source_id()))
    return plant
