"""The handover's phase machine (III-C, IV; TRANSFER and RETREAT go past the paper).

Pure logic with no Drake system, so each transition is tested alone; the
`PhaseSupervisor` system feeds it observations and keeps it in abstract state.

    APPROACH ──in front, settled──> REACH ──object in the workspace──> WAIT
                                      │  (or near it, after reach_stall_time)
        ▲  ▲                          │ person walks away / timeout     │ waited
        │  └──────────────────────────┴─────────────────────────────────┤
        │                                                              ▼
     SEARCH <──person unseen > lost_timeout (any phase)               TRANSFER
        │ seen again ──> APPROACH, or RETREAT once     grasped + hold   │
        │                 it has begun                                  │
        └──────────────────────────────────────────── RETREAT <────────┘

RETREAT too gives way to SEARCH when the person is lost: its plan is relative
to the person's estimate, which goes stale, so a robot retreating blind may fly
at a person who walked off unseen (campaign seed 28 came 0.456 m from one,
d_g = 0.45 m). SEARCH holds the robot where it is and turns it to look; seen
again, the robot retreats from where the person now is.

Every transition waits for its condition to hold for `dwell_time` without a
break (hysteresis in time), and the conditions to leave a phase are looser
than those to enter it (hysteresis in space), so a state on a boundary does
not chatter.

REACH ends when the NMPC has brought the object into the arm's workspace. For a
short, heavy person the ergonomic optimum of (15)-(18) can settle just outside
it: the torques (evaluated at the projection onto the workspace) pull the
object down toward the arm's rest as hard as y_w pulls it in, and the hard
d_ho ≥ d_ref + m_ref keeps it from coming closer (a few cm out, for a person
of about 1.6 m and 90 kg). After
`reach_stall_time` in REACH the supervisor therefore accepts an object within
`reach_stall_tolerance` of the workspace, which a person reaches by leaning
(not in the paper); WAIT entered that way stays while the object stays that
near.
"""

import dataclasses
import logging

from handover.config import require, validate_tree
from handover.phases import Phase

logger = logging.getLogger(__name__)


@dataclasses.dataclass
class SupervisorConfig:
    """Thresholds and timeouts of the phase machine. SI units."""

    # Enter REACH within this distance of the approach point [m] ...
    reach_enter_distance: float = 0.25
    # ... and leave REACH/WAIT for APPROACH beyond this one [m] (> enter).
    reach_exit_distance: float = 0.8
    # Relative speed of the robot below which it counts as settled [m/s].
    settle_speed: float = 0.25
    # How long a transition's condition must hold without a break [s].
    dwell_time: float = 0.5
    # REACH that does not bring the object into the workspace in this time
    # goes back to APPROACH, which replans [s].
    reach_timeout: float = 25.0
    # After this long in REACH, an object within `reach_stall_tolerance` of the
    # workspace (and near the arm's plane) is accepted: the NMPC's optimum has
    # settled there, and the person leans to take it [s] (< reach_timeout; a
    # REACH that ends normally lasts 1-2 s).
    reach_stall_time: float = 5.0
    # ... within this distance of the front half-annulus [m] (≥
    # workspace_tolerance; below the 8 cm a person leans, transfer.lean_reach).
    reach_stall_tolerance: float = 0.06
    # How long the robot waits, still, before the person reaches [s].
    wait_before_transfer: float = 1.0
    # TRANSFER that does not end in a grasp in this time goes to RETREAT [s].
    transfer_timeout: float = 8.0
    # After the grasp the robot holds still this long before retreating [s].
    release_hold: float = 0.5
    # A person faster than this is walking away (REACH, WAIT, TRANSFER) [m/s].
    walk_away_speed: float = 0.3
    # No valid camera measurement of the person for this long -> SEARCH [s].
    lost_timeout: float = 1.5
    # The object counts as in the receiving arm's workspace within this
    # distance of its front half-annulus [m]: the wrist and the shoulder girdle
    # reach a little beyond the 2-link arm's a1 + a2, and the ergonomic
    # optimum of (15)-(18) lies on the outer circle when d_ref is near r.
    workspace_tolerance: float = 0.04
    # ... and within this distance of the arm's plane, |y_z| of (16) [m].
    workspace_plane_tolerance: float = 0.08

    def validate(self):
        for name in ("reach_enter_distance", "settle_speed", "dwell_time",
                     "reach_timeout", "reach_stall_time", "transfer_timeout",
                     "walk_away_speed", "lost_timeout", "workspace_plane_tolerance"):
            value = getattr(self, name)
            require(value > 0, name, value, "> 0")
        for name in ("wait_before_transfer", "release_hold", "workspace_tolerance"):
            value = getattr(self, name)
            require(value >= 0, name, value, ">= 0")
        require(self.reach_stall_time < self.reach_timeout, "reach_stall_time",
                self.reach_stall_time, f"< reach_timeout = {self.reach_timeout} s")
        require(self.reach_stall_tolerance >= self.workspace_tolerance,
                "reach_stall_tolerance", self.reach_stall_tolerance,
                f">= workspace_tolerance = {self.workspace_tolerance} m")
        require(self.reach_exit_distance > self.reach_enter_distance,
                "reach_exit_distance", self.reach_exit_distance,
                f"> reach_enter_distance = {self.reach_enter_distance} m (hysteresis)")


@dataclasses.dataclass
class Observation:
    """What the supervisor knows at one instant, from the robot's estimates."""

    t: float  # [s]
    # Distance of the robot from the approach point, in F_Ht [m].
    distance_to_approach_point: float
    # Speed of the robot relative to the person, in F_Ht [m/s].
    relative_speed: float
    # Speed of the person [m/s].
    human_speed: float
    # Time since the last valid measurement of the person [s].
    time_since_seen: float
    # The object is inside the receiving arm's front workspace (and near its plane).
    object_in_workspace: bool
    # The person's hand holds the object.
    grasped: bool
    # The retreat path has been flown to its end.
    retreat_done: bool = False
    # The object is within `reach_stall_tolerance` of the workspace (and near
    # its plane): a person leaning reaches it.
    object_near_workspace: bool = False


@dataclasses.dataclass
class PhaseState:
    """The machine's memory: the phase, since when, and the pending condition."""

    phase: Phase = Phase.APPROACH
    entered_at: float = 0.0
    # The candidate next phase and since when its condition has held.
    pending: Phase | None = None
    pending_since: float = 0.0
    # Transitions taken, (t, from, to), for the logs and tests.
    history: list = dataclasses.field(default_factory=list)
    done: bool = False
    # WAIT was entered from a stalled REACH with the object only near the
    # workspace: it stays while the object stays near.
    leaning: bool = False

    @property
    def retreating(self) -> bool:
        """RETREAT has begun: a SEARCH returns to it, not to APPROACH."""
        return any(to == Phase.RETREAT for _, _, to in self.history)

    def __deepcopy__(self, memo):
        # Drake copies the Supervisor's abstract state at each of its updates;
        # every field but the history is immutable, and the history's entries
        # are tuples: a new list of them is a deep copy, ~20x cheaper than
        # the generic one.
        return dataclasses.replace(self, history=list(self.history))


class PhaseLogic:
    """Steps a `PhaseState` with `Observation`s. See the module docstring."""

    def __init__(self, config: SupervisorConfig):
        validate_tree(config)
        self.config = config

    def candidate(self, s: PhaseState, o: Observation) -> Phase | None:
        """The phase the observation asks for now (before dwell), or None."""
        c = self.config
        in_phase = o.t - s.entered_at
        if o.time_since_seen > c.lost_timeout:
            return Phase.SEARCH if s.phase != Phase.SEARCH else None
        if s.phase == Phase.SEARCH:
            back = Phase.RETREAT if s.retreating else Phase.APPROACH
            return back if o.time_since_seen < c.dwell_time else None
        walked_away = (o.human_speed > c.walk_away_speed
                       or o.distance_to_approach_point > c.reach_exit_distance)
        if s.phase == Phase.APPROACH:
            settled = (o.distance_to_approach_point < c.reach_enter_distance
                       and o.relative_speed < c.settle_speed
                       and o.human_speed < c.walk_away_speed)
            return Phase.REACH if settled else None
        if s.phase == Phase.REACH:
            if walked_away or in_phase > c.reach_timeout:
                return Phase.APPROACH
            stalled_near = in_phase > c.reach_stall_time and o.object_near_workspace
            return Phase.WAIT if o.object_in_workspace or stalled_near else None
        if s.phase == Phase.WAIT:
            if walked_away:
                return Phase.APPROACH
            if not (o.object_in_workspace or (s.leaning and o.object_near_workspace)):
                return Phase.REACH
            return Phase.TRANSFER if in_phase > c.wait_before_transfer else None
        if s.phase == Phase.TRANSFER:
            if o.grasped:
                return Phase.RETREAT
            if in_phase > c.transfer_timeout:
                return Phase.RETREAT
            return Phase.APPROACH if o.human_speed > c.walk_away_speed else None
        return None  # RETREAT ends the run

    def step(self, s: PhaseState, o: Observation) -> PhaseState:
        """Advances the machine in place and returns it."""
        c = self.config
        if s.phase == Phase.RETREAT and o.retreat_done:
            s.done = True
        want = self.candidate(s, o)
        if want is None:
            s.pending = None
            return s
        if s.pending != want:
            s.pending, s.pending_since = want, o.t
        # Losing the person acts at once; after a grasp the robot holds still
        # for `release_hold`; every other transition dwells.
        if want == Phase.SEARCH:
            hold = 0.0
        elif s.phase == Phase.TRANSFER and o.grasped:
            hold = c.release_hold
        else:
            hold = c.dwell_time
        if o.t - s.pending_since >= hold:
            leaning = (s.phase == Phase.REACH and want == Phase.WAIT
                       and not o.object_in_workspace)
            logger.info("t = %.2f s: phase %s -> %s%s", o.t, s.phase.name, want.name,
                        " (REACH stalled with the object %.0f cm or less out of reach: "
                        "the person leans)" % (100 * c.reach_stall_tolerance)
                        if leaning else "")
            s.history.append((o.t, s.phase, want))
            s.leaning = leaning  # read only in WAIT
            s.phase, s.entered_at, s.pending = want, o.t, None
        return s
