"""The `PhaseSupervisor` system: which phase of the handover the robot is in."""

import copy
import logging
import math

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from handover import frames
from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.jit import kernel
from handover.robot.model import GtmrParams, state_size
from handover.perception.human_filter import HumanFilterStatus
from handover.task.motion_plan import PlannerConfig
from handover.task.phase_logic import Observation, PhaseLogic, PhaseState, SupervisorConfig
from handover.phases import Phase

logger = logging.getLogger(__name__)

#: The layout of `_observation_geometry_into`'s output.
_P_HTB, _V_HTB, _Y_W, _Y_Z = slice(0, 3), slice(3, 6), 6, 7


@kernel
def _observation_geometry_into(x, u_h, h, p_BO, p_HtHs, R_HsHt, r_in, r_out, out):
    """The geometry the supervisor observes, into out (8): Ht_p_B (7), Ht_v_B
    (8a), y_w and y_z (16) of Hs_p_O; x = [x_r, x_h], x_h at h.

    The kernels of `frames.trunk_relative_pose`, `trunk_relative_velocity`,
    `object_in_shoulder` and `ergonomics.y_w` on one row, so the values are
    theirs bit for bit: one call at 100 Hz in place of ~30 numpy calls
    (~100 µs a tick).
    """
    X = x.reshape(1, -1)
    nx = X.shape[1]
    p, q = np.empty((1, 3)), np.empty((1, 4))
    Jp, Jq = np.zeros((1, 3, nx)), np.zeros((1, 4, nx))
    frames._trunk_relative_pose_rows(X, h, p, Jp, q, Jq)
    v, w = np.empty((1, 3)), np.empty((1, 3))
    Jv, Jw = np.zeros((1, 3, nx)), np.zeros((1, 3, nx))
    frames._trunk_relative_velocity_rows(X, u_h.reshape(1, -1), h, v, Jv, w, Jw)
    o, Jo = np.empty((1, 3)), np.zeros((1, 3, nx))
    frames._object_in_shoulder_rows(X, h, p_BO, p_HtHs, R_HsHt, o, Jo)
    for i in range(3):
        out[i], out[3 + i] = p[0, i], v[0, i]
    out[6] = human_ergonomics.y_w_into(o[0], r_in, r_out, np.empty(3))
    out[7] = o[0, 2]


def _norm(*v: float) -> float:
    """|v| summed in order: np.linalg.norm's value on 2- and 3-vectors."""
    return math.sqrt(sum(c * c for c in v))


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
        self._p_approach = np.array([planner.approach_distance, 0.0,
                                     planner.approach_height])
        self._retreat_distance = planner.retreat_distance
        self._config = config
        # What `_observation_geometry_into` takes, converted once.
        self._p_BO = np.asarray(robot.p_BO, dtype=float)
        self._p_HtHs = np.asarray(receiving.p_HtHs, dtype=float)
        self._R_HsHt = np.ascontiguousarray(np.asarray(frames.R_HtHs, dtype=float).T)
        self._r_in, self._r_out = human_arm.workspace_radii(receiving.arm)
        self._geometry = np.empty(8)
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
        x = np.concatenate([self._x_r_port.Eval(context), self._x_h_port.Eval(context)])
        u_h = np.asarray(self._u_h_port.Eval(context), dtype=float)
        g = self._geometry
        _observation_geometry_into(x, u_h, frames.layout_of(x).psi - 3, self._p_BO,
                                   self._p_HtHs, self._R_HsHt, self._r_in, self._r_out, g)
        p_HtB, v_HtB, y_w, y_z = g[_P_HTB], g[_V_HTB], float(g[_Y_W]), float(g[_Y_Z])
        status = HumanFilterStatus(self._status_port.Eval(context))
        seen = (float(status.time_since_measurement) if status.initialized > 0.5
                else float("inf"))
        # Out of reach in the arm plane (y_w) and off the plane (y_z, (16)).
        in_plane = abs(y_z) < self._config.workspace_plane_tolerance
        in_ws = bool(y_w <= self._config.workspace_tolerance and in_plane)
        near_ws = bool(y_w <= self._config.reach_stall_tolerance and in_plane)
        a = self._p_approach
        return Observation(
            t=t,
            distance_to_approach_point=_norm(p_HtB[0] - a[0], p_HtB[1] - a[1],
                                             p_HtB[2] - a[2]),
            relative_speed=_norm(*v_HtB),
            human_speed=_norm(u_h[0], u_h[1]),
            time_since_seen=seen,
            object_in_workspace=in_ws,
            object_near_workspace=near_ws,
            grasped=bool(self._grasped_port.Eval(context)[0] > 0.5)
            if self._grasped_port.HasValue(context) else False,
            retreat_done=bool(math.hypot(p_HtB[0], p_HtB[1])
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
