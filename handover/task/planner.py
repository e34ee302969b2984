"""The `Planner` system: the motion reference y_m^r over the NMPC's horizon (IV-A)."""

import dataclasses
import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from handover.config import validate_tree
from handover import frames
from handover.frames import YM_Q, YM_SIZE
from handover.task.motion_plan import (MotionPlan, PlannerConfig, approach_waypoints,
                                       motion_reference, retreat_waypoints,
                                       search_waypoints, search_yaw)
from handover.phases import Phase
from handover.rotations import quat_from_yaw, quat_multiply

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class _PlanState:
    plan: MotionPlan | None = None
    phase: Phase | None = None
    replans: int = 0
    # WAIT and TRANSFER hold the relative attitude REACH reached (Ht_q_B),
    # not the camera-facing one of the plan: the tool sits on a stick, so a
    # turn of the body moves it (the hexarotor's 30° stick by 8 cm, out of
    # the arm's plane).
    hold_q_HtB: np.ndarray | None = None
    # When the current SEARCH began [s] (the time origin of `search_yaw`).
    search_t0: float = 0.0

    def __deepcopy__(self, memo):
        # Drake copies this abstract state at each update: the plan is never
        # changed once made (`MotionPlan.__deepcopy__`), the rest are numbers
        # but for the held attitude, copied.
        return dataclasses.replace(self, hold_q_HtB=None if self.hold_q_HtB is None
                                   else np.array(self.hold_q_HtB))


class Planner(LeafSystem):
    """Samples a relative motion plan at every shooting node of the NMPC.

    The plan is a `MotionPlan` in F_Ht (motion_plan.py). It is made

    - on entering APPROACH (and at the start, unless the run starts in
      SEARCH): from the robot's current relative position and velocity (capped
      at the cruise speed) round the navigation circle to the front;
    - on entering RETREAT: straight back out to `retreat_distance`;
    - during APPROACH, again when the robot is farther than `replan_distance`
      from the reference point of now. Because the plan is relative, the
      person walking or turning moves it with them and needs no replanning;
      this rule catches the cases where the robot cannot keep up — the person
      turned on the spot by a large angle, or the safety barrier pushed the
      robot off the path.

    In SEARCH (the person lost from view) the reference holds the robot's
    relative position at rest, brought to `approach_height` after a loss
    (`motion_plan.search_waypoints`), and turns the yaw to find them: one
    sweep about the heading at which they were lost, then a turn on the spot
    (`motion_plan.search_yaw`; the NMPC's SEARCH weights track only the
    height and the rates, and its FoV constraints are off there). In REACH the motion
    task is off (III-C) and the reference holds the plan's end; on entering
    WAIT it holds the relative pose (position and attitude) REACH reached,
    through TRANSFER.

    .. pydrake_system::

        name: Planner
        input_ports:
        - x_r
        - x_h
        - u_h
        - phase
        output_ports:
        - reference

    `reference` is y_m^r of (22a) at the N + 1 nodes t + k T / N, flattened
    node-major ((N + 1) * 13, layout frames.YM_*).

    Args:
        config: the path's parameters.
        n_rotors: n, for the size of the `x_r` port (13 + n).
        horizon_steps: N of the NMPC.
        horizon_time: T of the NMPC [s].
        period: how often the plan is checked [s].
    """

    def __init__(self, config: PlannerConfig, *, n_rotors: int, horizon_steps: int,
                 horizon_time: float, period: float = 0.02):
        super().__init__()
        validate_tree(config)
        self._config = config
        self._n = n_rotors
        self._node_dt = horizon_time / horizon_steps
        self._N = horizon_steps
        self._x_r_port = self.DeclareVectorInputPort("x_r", 13 + n_rotors)
        self._x_h_port = self.DeclareVectorInputPort("x_h", 4)
        self._u_h_port = self.DeclareVectorInputPort("u_h", 4)
        self._phase_port = self.DeclareVectorInputPort("phase", 1)
        self._state_index = self.DeclareAbstractState(AbstractValue.Make(_PlanState()))
        self.DeclareInitializationUnrestrictedUpdateEvent(self._update)
        self.DeclarePeriodicUnrestrictedUpdateEvent(period, 0.0, self._update)
        self._last_reference = None  # (plan, (time, rest of the state), y_m^r): _calc_reference
        self._reference_port = self.DeclareVectorOutputPort(
            "reference", (horizon_steps + 1) * YM_SIZE, self._calc_reference,
            prerequisites_of_calc={self.all_sources_ticket()})

    def _relative(self, context) -> tuple[np.ndarray, np.ndarray]:
        p_HtB, v_HtB, _ = self._relative_pose(context)
        return p_HtB, v_HtB

    def _relative_pose(self, context) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(Ht_p_B, Ht_v_B, Ht_q_B) of the robot now."""
        x = np.concatenate([self._x_r_port.Eval(context), self._x_h_port.Eval(context)])
        u_h = self._u_h_port.Eval(context)
        p_HtB, _, q_HtB, _ = frames.trunk_relative_pose(x)
        v_HtB, _, _, _ = frames.trunk_relative_velocity(x, u_h)
        return p_HtB, v_HtB, q_HtB

    def _update(self, context, state):
        s = context.get_abstract_state(self._state_index).get_value()
        phase = Phase.from_value(self._phase_port.Eval(context)[0])
        t = context.get_time()
        p_HtB, v_HtB, q_HtB = self._relative_pose(context)
        new = dataclasses.replace(s, phase=phase)
        entered = phase != s.phase
        if phase not in (Phase.WAIT, Phase.TRANSFER):
            new.hold_q_HtB = None
        if phase == Phase.SEARCH and (entered or s.plan is None):
            new.plan = self._search_plan(p_HtB, t, lost=s.phase is not None)
            new.search_t0 = t
        elif entered and phase == Phase.WAIT:
            # Hold the object where REACH brought it; TRANSFER keeps this plan.
            new.plan = MotionPlan(p_HtB[None, :], t, self._config.cruise_speed)
            q = np.asarray(q_HtB, dtype=float)
            new.hold_q_HtB = q / np.linalg.norm(q)
        elif s.plan is None or (entered and phase == Phase.APPROACH):
            new.plan = self._plan(approach_waypoints(p_HtB, self._config), t, v_HtB)
        elif entered and phase == Phase.RETREAT:
            new.plan = self._plan(retreat_waypoints(p_HtB, self._config), t, v_HtB)
        elif phase == Phase.APPROACH:
            p_ref, _ = s.plan.position_velocity([t])
            if np.linalg.norm(p_ref[0] - p_HtB) > self._config.replan_distance:
                logger.info("t = %.2f s: robot %.2f m off the reference, replanning",
                            t, np.linalg.norm(p_ref[0] - p_HtB))
                new.plan = self._plan(approach_waypoints(p_HtB, self._config), t, v_HtB)
                new.replans = s.replans + 1
        state.get_mutable_abstract_state(self._state_index).set_value(new)
        return EventStatus.Succeeded()

    def _search_plan(self, p_HtB: np.ndarray, t: float, lost: bool) -> MotionPlan:
        """SEARCH's plan: to `approach_height` where the robot is when the
        person was lost (`motion_plan.search_waypoints`); the run's first
        SEARCH, before any measurement, holds where the robot starts."""
        points = search_waypoints(p_HtB, self._config) if lost else p_HtB[None, :]
        return MotionPlan(points, t, self._config.cruise_speed)

    def _plan(self, waypoints: np.ndarray, t: float, v_HtB: np.ndarray) -> MotionPlan:
        """A plan from the robot's relative position and velocity.

        The start velocity keeps the reference continuous with the robot's
        motion, but only up to the cruise speed: a cubic spline that starts
        faster than it cruises overshoots its first leg (a robot thrown off
        its path would be sent farther off).
        """
        speed = float(np.linalg.norm(v_HtB))
        cap = self._config.cruise_speed
        v_start = v_HtB if speed <= cap else v_HtB * (cap / speed)
        return MotionPlan(waypoints, t, cap, v_start=v_start)

    def _calc_reference(self, context, output: BasicVector):
        s = context.get_abstract_state(self._state_index).get_value()
        now = context.get_time()
        if s.plan is None:  # before the initialization event has run
            t = now + self._node_dt * np.arange(self._N + 1)
            p_HtB, _ = self._relative(context)
            output.SetFromVector(motion_reference(
                np.tile(p_HtB, (len(t), 1)), np.zeros((len(t), 3))).reshape(-1))
            return
        # With a plan the reference is a function of the time and the plan
        # state alone, but Drake's cache of this port also hangs on the
        # inputs (for the case above), which change between the NMPC's read
        # and the recorder's at the same time: the last value is kept here.
        key = (now, s.phase, s.search_t0,
               None if s.hold_q_HtB is None else tuple(s.hold_q_HtB))
        last = self._last_reference
        if last is None or last[0] is not s.plan or last[1] != key:  # a plan is never changed
            last = self._last_reference = (s.plan, key, self._plan_reference(s, now))
        output.SetFromVector(last[2])

    def _plan_reference(self, s: _PlanState, now: float) -> np.ndarray:
        """y_m^r at the N + 1 nodes from `now`, flattened, from the plan state."""
        t = now + self._node_dt * np.arange(self._N + 1)
        y = s.plan.reference(t)
        if s.phase == Phase.SEARCH:
            y = self._search_reference(y, t - s.search_t0)
        elif s.hold_q_HtB is not None:
            y = y.copy()
            y[:, YM_Q] = s.hold_q_HtB
        return y.reshape(-1)

    def _search_reference(self, y, tau):
        """Adds `search_yaw` at the times tau since SEARCH began to the yaw of
        a held reference."""
        offset, rate = search_yaw(np.maximum(tau, 0.0), self._config)
        y = y.copy()
        y[:, YM_Q] = quat_multiply(quat_from_yaw(offset), y[:, YM_Q])
        y[:, 12] += rate
        return y

    def replans(self, context) -> int:
        """How many times the plan was remade during APPROACH (for logs)."""
        return context.get_abstract_state(self._state_index).get_value().replans
