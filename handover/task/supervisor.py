"""The `PhaseSupervisor` system: which phase of the handover the robot is in."""

import copy
import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from handover import frames
from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.robot.model import GtmrParams, state_size
from handover.perception.human_filter import HumanFilterStatus
from handover.task.motion_plan import PlannerConfig
from handover.task.phase_logic import Observation, PhaseLogic, PhaseState, SupervisorConfig
from handover.phases import Phase

logger = logging.getLogger(__name__)


class PhaseSupervisor(LeafSystem):
    """Feeds the phase machine of `phase_logic` with the robot's estimates.

    What it observes, all from the robot's own estimates except `grasped`:

    - the distance to the approach point (`approach_distance` in front of the
      trunk at `approach_height`) and the relative speed, in F_Ht;
    - the person's speed, from the human filter's u_h;
    - the time since the camera last saw the person (filter status; infinite
      before the first measurement, so a run starts in SEARCH and goes to
      APPROACH once the person is seen: the plan is made from a real estimate);
    - whether the object is within `workspace_tolerance` of the receiving
      arm's front workspace and within `workspace_plane_tolerance` of its plane,
      and whether it is within `reach_stall_tolerance` (a stalled REACH
      accepts that, phase_logic's docstring);
    - `grasped`: whether the person holds the object. A real robot would sense
      the release through its rotor loads (a wrench observer, as the paper
      suggests); here the flag comes from the simulated world.

    .. pydrake_system::

        name: PhaseSupervisor
        input_ports:
        - x_r
        - x_h
        - u_h
        - human_filter_status
        - grasped
        output_ports:
        - phase
        - done

    `phase` is a `Phase` value; `done` is 1 once RETREAT has reached its end.

    Args:
        config: the machine's thresholds.
        planner: the approach point and retreat distance.
        robot: p_BO, for where the object is.
        receiving: the receiving arm (`human_arm.receiving_arm`).
        period: update period [s].
    """

    def __init__(self, config: SupervisorConfig, planner: PlannerConfig,
                 robot: GtmrParams, receiving: human_arm.ReceivingArm, *,
                 period: float = 0.02):
        super().__init__()
        self._logic = PhaseLogic(config)
        self._robot = robot
        self._receiving = receiving
        self._arm = receiving.arm
        self._p_approach = np.array([planner.approach_distance, 0.0,
                                     planner.approach_height])
        self._retreat_distance = planner.retreat_distance
        self._config = config
        n = robot.n
        self._x_r_port = self.DeclareVectorInputPort("x_r", state_size(n))
        self._x_h_port = self.DeclareVectorInputPort("x_h", 4)
        self._u_h_port = self.DeclareVectorInputPort("u_h", 4)
        self._status_port = self.DeclareVectorInputPort(
            "human_filter_status", len(HumanFilterStatus._fields))
        self._grasped_port = self.DeclareVectorInputPort("grasped", 1)
        self._state_index = self.DeclareAbstractState(
            AbstractValue.Make(PhaseState(phase=Phase.SEARCH)))
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self.DeclareVectorOutputPort("phase", 1, self._calc_phase,
                                     prerequisites_of_calc={self.all_state_ticket()})
        self.DeclareVectorOutputPort("done", 1, self._calc_done,
                                     prerequisites_of_calc={self.all_state_ticket()})

    def observe(self, context) -> Observation:
        """The observation of this instant (see the class docstring)."""
        t = context.get_time()
        x_r = self._x_r_port.Eval(context)
        x_h = self._x_h_port.Eval(context)
        u_h = self._u_h_port.Eval(context)
        x = np.concatenate([x_r, x_h])
        p_HtB, _, _, _ = frames.trunk_relative_pose(x)
        v_HtB, _, _, _ = frames.trunk_relative_velocity(x, u_h)
        status = HumanFilterStatus(self._status_port.Eval(context))
        seen = (float(status.time_since_measurement) if status.initialized > 0.5
                else float("inf"))
        p_HsO, _ = frames.object_in_shoulder(
            x, self._robot.p_BO, self._receiving.p_HtHs, frames.R_HtHs)
        # Out of reach in the arm plane (y_w) and off the plane (y_z, (16)).
        y_w = float(human_ergonomics.y_w(p_HsO, self._arm).value)
        in_plane = (abs(human_ergonomics.y_z(p_HsO).value)
                    < self._config.workspace_plane_tolerance)
        in_ws = bool(y_w <= self._config.workspace_tolerance and in_plane)
        near_ws = bool(y_w <= self._config.reach_stall_tolerance and in_plane)
        return Observation(
            t=t,
            distance_to_approach_point=float(np.linalg.norm(p_HtB - self._p_approach)),
            relative_speed=float(np.linalg.norm(v_HtB)),
            human_speed=float(np.linalg.norm(u_h[:2])),
            time_since_seen=seen,
            object_in_workspace=in_ws,
            object_near_workspace=near_ws,
            grasped=bool(self._grasped_port.Eval(context)[0] > 0.5)
            if self._grasped_port.HasValue(context) else False,
            retreat_done=bool(np.hypot(p_HtB[0], p_HtB[1])
                              > self._retreat_distance - 0.2))

    def _update(self, context, state):
        s = copy.deepcopy(context.get_abstract_state(self._state_index).get_value())
        self._logic.step(s, self.observe(context))
        state.get_mutable_abstract_state(self._state_index).set_value(s)
        return EventStatus.Succeeded()

    def phase_state(self, context) -> PhaseState:
        """The machine's state (phase, history of transitions)."""
        return context.get_abstract_state(self._state_index).get_value()

    def _calc_phase(self, context, output: BasicVector):
        output.SetAtIndex(0, float(self.phase_state(context).phase))

    def _calc_done(self, context, output: BasicVector):
        output.SetAtIndex(0, float(self.phase_state(context).done))
