"""The motion reference of Sec. IV-A, in the human trunk frame F_Ht (pure math).

A C2 cubic spline through waypoints: from the robot's start, radially onto a
navigation circle around z_Ht, round the circle toward the person's front,
then in to the approach distance in front of them. Because the path lives in
F_Ht it follows the person's walking and turning with no replanning (Fig. 4).

The reference y_m^r of (22a) at a time t is the spline's position and velocity
in F_Ht, the attitude that points the front camera (x_B) at the trunk with
roll = pitch = 0, and the matching yaw rate. No Drake system lives here; the
`Planner` system (planner.py) holds a `MotionPlan` and samples it per node.
"""

import dataclasses
import math

import numpy as np
from pydrake.trajectories import PiecewisePolynomial

from handover.config import require
from handover.jit import kernel
from handover.frames import YM_P, YM_Q, YM_SIZE, YM_V, YM_W
from handover.rotations import wrap_angle



@dataclasses.dataclass
class PlannerConfig:
    """The approach path of Sec. IV-A. Distances in F_Ht, horizontal unless named."""

    # Radius of the navigation circle around z_Ht [m]: not so close it scares,
    # not so far the intent is unclear (IV-A). Must exceed the guard distance.
    navigation_radius: float = 2.0
    # Final horizontal distance in front of the trunk, along x_Ht [m].
    approach_distance: float = 1.3
    # Height of O_B above O_Ht at the end of the approach [m] (negative: below
    # the shoulder line, so the object comes at a reachable height).
    approach_height: float = -0.3
    # Speed along the path [m/s].
    cruise_speed: float = 0.6
    # Spacing of the waypoints on the navigation circle [deg].
    arc_step_deg: float = 20.0
    # Replan when the robot is farther than this from the current reference
    # point [m] (it was pushed off the path, e.g. by the safety barrier).
    replan_distance: float = 1.0
    # Distance from the trunk axis of the retreat point, in front [m].
    retreat_distance: float = 2.5
    # SEARCH (the person lost from view), `search_yaw`: first one sweep of
    # the yaw by ±search_sweep_deg over search_period [s] about the heading
    # at which they were lost (they are most likely near there), then a turn
    # on the spot at search_spin_rate [rad/s], so a person anywhere around is
    # found: at 0.5 rad/s a turn takes 12.6 s, and a point stays in a 58° FoV
    # for 2 s. 0 sweeps forever.
    search_sweep_deg: float = 45.0
    search_period: float = 6.0
    search_spin_rate: float = 0.5

    def validate(self):
        require(self.navigation_radius > 0, "navigation_radius", self.navigation_radius,
                "> 0 m")
        require(0 < self.approach_distance <= self.navigation_radius,
                "approach_distance", self.approach_distance,
                f"in (0, navigation_radius = {self.navigation_radius}] m")
        require(self.cruise_speed > 0, "cruise_speed", self.cruise_speed, "> 0 m/s")
        require(0 < self.arc_step_deg <= 90, "arc_step_deg", self.arc_step_deg,
                "in (0, 90] deg")
        require(self.replan_distance > 0, "replan_distance", self.replan_distance,
                "> 0 m")
        require(self.retreat_distance > self.approach_distance, "retreat_distance",
                self.retreat_distance,
                f"> approach_distance = {self.approach_distance} m")
        require(math.isfinite(self.search_sweep_deg) and 0 <= self.search_sweep_deg
                <= 180, "search_sweep_deg", self.search_sweep_deg, "in [0, 180] deg")
        require(math.isfinite(self.search_period) and self.search_period > 0,
                "search_period", self.search_period, "> 0 s")
        require(math.isfinite(self.search_spin_rate) and 0 <= self.search_spin_rate
                <= 3.0, "search_spin_rate", self.search_spin_rate, "in [0, 3] rad/s")


def search_yaw(tau: np.ndarray, config: PlannerConfig) -> tuple[np.ndarray, np.ndarray]:
    """The yaw offset [rad] and yaw rate [rad/s] of the SEARCH reference at
    times tau [s] since SEARCH began (not in the paper, whose person is never
    lost): one sweep A sin(2π τ/P) (A = search_sweep_deg, P = search_period),
    then a steady turn at search_spin_rate ω, in the direction the sweep
    ends in. The offset is the integral of the rate (continuous at τ = P);
    with ω = 0 the sweep repeats.
    """
    tau = np.asarray(tau, dtype=float)
    a, period, spin = (math.radians(config.search_sweep_deg), config.search_period,
                       config.search_spin_rate)
    w = 2 * np.pi / period
    sweeping = (tau < period) | (spin == 0.0)
    offset = np.where(sweeping, a * np.sin(w * tau), spin * (tau - period))
    rate = np.where(sweeping, a * w * np.cos(w * tau), spin)
    return offset, rate


def approach_waypoints(p_HtB0: np.ndarray, config: PlannerConfig) -> np.ndarray:
    """Waypoints (k, 3) in F_Ht from the start p_HtB0 to the front of the person.

    Radially from the start onto the navigation circle (keeping the start's
    bearing), round the circle by the shorter way to the front (bearing 0 along
    x_Ht), then straight in to `approach_distance`. The height goes from the
    start's to `approach_height` on the first leg and stays there.
    """
    p0 = np.asarray(p_HtB0, dtype=float)
    R = config.navigation_radius
    h = config.approach_height
    bearing0 = math.atan2(p0[1], p0[0])
    points = [p0]
    if abs(math.hypot(p0[0], p0[1]) - R) > 0.05 * R:
        points.append(np.array([R * math.cos(bearing0), R * math.sin(bearing0), h]))
    arc = wrap_angle(0.0 - bearing0)
    steps = int(math.ceil(abs(arc) / math.radians(config.arc_step_deg)))
    for i in range(1, steps + 1):
        theta = bearing0 + arc * i / steps
        points.append(np.array([R * math.cos(theta), R * math.sin(theta), h]))
    points.append(np.array([config.approach_distance, 0.0, h]))
    return _drop_repeats(np.stack(points))


def retreat_waypoints(p_HtB0: np.ndarray, config: PlannerConfig) -> np.ndarray:
    """Waypoints (k, 3) straight back out, in front of the person, to safety."""
    p0 = np.asarray(p_HtB0, dtype=float)
    goal = np.array([config.retreat_distance, 0.0, p0[2]])
    return _drop_repeats(np.stack([p0, goal]))


def search_waypoints(p_HtB0: np.ndarray, config: PlannerConfig) -> np.ndarray:
    """Waypoints (k, 3) in F_Ht of a SEARCH after the person was lost: down (or
    up) to `approach_height` where the robot is (not in the paper, whose
    person is never lost). There the camera is level with the chest plates,
    which are whole in the image from ~0.5 m; from the height REACH lifts the
    robot to, the image's bottom edge cuts them (leave_after_grasp seed 11
    turned for 53 s 0.8 m from the person and found nothing; RESULTS.md).
    SEARCH's weights track only this height and the rates."""
    p0 = np.asarray(p_HtB0, dtype=float)
    return _drop_repeats(np.stack([p0, np.array([p0[0], p0[1], config.approach_height])]))


def _drop_repeats(points: np.ndarray, tol: float = 1e-3) -> np.ndarray:
    keep = [0] + [i for i in range(1, len(points))
                  if np.linalg.norm(points[i] - points[i - 1]) > tol]
    return points[keep]


class MotionPlan:
    """A C2 cubic spline through waypoints in F_Ht, timed at a cruise speed.

    Position, velocity and acceleration are continuous at every waypoint
    joint (Drake's `CubicWithContinuousSecondDerivatives`). Before `t0` the
    plan holds the start; after its end it holds the last point at rest.

    Args:
        waypoints: (k, 3) positions Ht_p_B [m].
        t0: the time the plan starts [s].
        speed: the cruise speed that sets each segment's duration [m/s].
        v_start: Ht_v_B at t0 [m/s] (continuity with the robot's motion).
    """

    def __init__(self, waypoints: np.ndarray, t0: float, speed: float,
                 v_start: np.ndarray | None = None):
        waypoints = np.asarray(waypoints, dtype=float)
        if waypoints.ndim != 2 or waypoints.shape[1] != 3:
            raise ValueError(f"waypoints must be (k, 3), got {waypoints.shape}")
        self.waypoints = waypoints
        self.t0 = float(t0)
        v_start = np.zeros(3) if v_start is None else np.asarray(v_start, float)
        if len(waypoints) == 1:
            self._spline = None
            self.t_end = self.t0
            return
        lengths = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        # The first and last legs accelerate from and to rest: give them time.
        durations = lengths / speed
        durations[0] *= 1.5
        durations[-1] *= 1.5
        breaks = self.t0 + np.concatenate([[0.0], np.cumsum(durations)])
        self._spline = PiecewisePolynomial.CubicWithContinuousSecondDerivatives(
            breaks, waypoints.T, v_start.reshape(3, 1), np.zeros((3, 1)))
        self._spline_dot = self._spline.derivative(1)
        self.t_end = float(breaks[-1])

    def position_velocity(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Ht_p_B and Ht_v_B at the times t (m,) -> (m, 3), (m, 3)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self._spline is None:
            return (np.tile(self.waypoints[0], (len(t), 1)), np.zeros((len(t), 3)))
        tc = np.clip(t, self.t0, self.t_end)
        p = self._spline.vector_values(tc).T
        v = self._spline_dot.vector_values(tc).T
        v[(t < self.t0) | (t > self.t_end)] = 0.0
        return p, v

    def __deepcopy__(self, memo):
        # A plan never changes after it is made (a new plan replaces it), so
        # copies share it: Drake copies the Planner's abstract state, which
        # holds one, at each of its updates.
        return self

    def reference(self, t: np.ndarray) -> np.ndarray:
        """y_m^r (22a) at the times t: (m,) -> (m, 13), see `motion_reference`."""
        p, v = self.position_velocity(t)
        return motion_reference(p, v)

    def closest_time(self, p_HtB: np.ndarray, samples: int = 200) -> float:
        """The plan time whose position is nearest p_HtB (sampled)."""
        t = np.linspace(self.t0, self.t_end, samples)
        p, _ = self.position_velocity(t)
        return float(t[np.argmin(np.linalg.norm(p - p_HtB, axis=1))])


def facing_yaw(p_HtB: np.ndarray, v_HtB: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The yaw of B in F_Ht that points x_B (the camera) at O_Ht, and its rate.

    ψ = atan2(-y, -x), ψ̇ = (x ẏ - y ẋ) / (x² + y²); (m, 3), (m, 3) -> (m,), (m,).
    (Compiled: `_facing_yaw_of`, which `motion_reference` uses too.)
    """
    p = np.asarray(p_HtB, dtype=float)
    v = np.broadcast_to(np.asarray(v_HtB, dtype=float), p.shape)
    psi, psi_dot = np.empty(p.shape[:-1]), np.empty(p.shape[:-1])
    _facing_yaw_rows(np.ascontiguousarray(p).reshape(-1, 3),
                     np.ascontiguousarray(v).reshape(-1, 3), psi.reshape(-1),
                     psi_dot.reshape(-1))
    return psi, psi_dot


@kernel
def _facing_yaw_of(x, y, vx, vy):
    """(ψ, ψ̇) of `facing_yaw` for one relative position (x, y) and velocity."""
    r2 = max(x * x + y * y, 1e-9)
    return math.atan2(-y, -x), (x * vy - y * vx) / r2


@kernel
def _facing_yaw_rows(P, V, psi, psi_dot):
    for k in range(P.shape[0]):
        psi[k], psi_dot[k] = _facing_yaw_of(P[k, 0], P[k, 1], V[k, 0], V[k, 1])


def motion_reference(p_HtB: np.ndarray, v_HtB: np.ndarray) -> np.ndarray:
    """y_m^r (22a) from positions and velocities in F_Ht: (m, 3), (m, 3) -> (m, 13).

    Attitude: roll = pitch = 0 and the yaw of `facing_yaw`, so the camera faces
    the person; angular velocity: that yaw's rate about z_Ht. Along a path
    (p_HtB of shape (m, 3)), consecutive quaternions are kept in one
    hemisphere (q and -q are one attitude), so the reference has no sign jump
    where ψ wraps at ±π (the robot in front). Compiled
    (`_motion_reference_rows`): the planner samples it at every NMPC step.
    """
    p = np.asarray(p_HtB, dtype=float)
    v = np.broadcast_to(np.asarray(v_HtB, dtype=float), p.shape)
    y = np.zeros(p.shape[:-1] + (YM_SIZE,))
    _motion_reference_rows(np.ascontiguousarray(p).reshape(-1, 3),
                           np.ascontiguousarray(v).reshape(-1, 3), p.ndim == 2,
                           y.reshape(-1, YM_SIZE))
    return y


@kernel
def _motion_reference_rows(P, V, along_path, y):
    """The rows of `motion_reference` into y (m, 13) (zero on entry): ψ, ψ̇ of
    `facing_yaw`, q = q_z(ψ); with `along_path`, q_k negated when an odd number
    of consecutive pairs up to k (of the unnegated q) has a negative dot
    product."""
    flip = False
    qw_prev, qz_prev = 1.0, 0.0
    for k in range(P.shape[0]):
        psi, psi_dot = _facing_yaw_of(P[k, 0], P[k, 1], V[k, 0], V[k, 1])
        qw, qz = math.cos(0.5 * psi), math.sin(0.5 * psi)  # q_z(ψ), as quat_from_yaw
        if along_path and k > 0 and qw * qw_prev + qz * qz_prev < 0:
            flip = not flip
        qw_prev, qz_prev = qw, qz
        sign = -1.0 if flip else 1.0
        for i in range(3):
            y[k, i] = P[k, i]
            y[k, 7 + i] = V[k, i]
        y[k, 3] = sign * qw
        y[k, 4] = sign * 0.0  # -0.0 when negated, as numpy's q *= -1 gives
        y[k, 5] = sign * 0.0
        y[k, 6] = sign * qz
        y[k, 12] = psi_dot
    return y
