"""A scenario's scripted walk of the coworker: `HumanScript` (segments of
constant velocity and yaw rate, and/or waypoints with a speed), compiled to
u_h(t) and x_h(t) in closed form (`HumanProfile`) and played by
`ScriptedHumanInput` into `HumanWalker`'s u_h (5).
"""

import dataclasses
from dataclasses import dataclass, field
from typing import NamedTuple

import numpy as np
from pydrake.systems.framework import LeafSystem

from handover.config import require, validate_tree
from handover.human.walker import P_WHT, PSI, STATE_SIZE
from handover.rotations import wrap_angle


@dataclass
class HumanMotionSegment:
    """A stretch of constant input.

    Attributes:
        duration: s.
        velocity: v_Ht, m/s, 3 numbers. In "world": (x_W, y_W, z_W). In "trunk":
            (forward, left, up) along the trunk's current axes, which turn with
            the yaw rate during the segment (walking on an arc).
        frame: "world" or "trunk".
        yaw_rate: Ω_ψ, rad/s.
    """

    duration: float = 1.0
    velocity: list[float] = field(default_factory=lambda: [0.0, 0.0, 0.0])
    frame: str = "world"
    yaw_rate: float = 0.0

    def validate(self) -> None:
        require(np.isfinite(self.duration) and self.duration >= 0, "duration",
                self.duration, "a duration >= 0 s")
        require(len(self.velocity) == 3 and all(np.isfinite(self.velocity)), "velocity",
                self.velocity, "3 finite numbers (m/s)")
        require(float(np.linalg.norm(self.velocity)) <= 3.0, "velocity", self.velocity,
                "a walking speed <= 3 m/s")
        require(self.frame in ("world", "trunk"), "frame", self.frame, "'world' or 'trunk'")
        require(np.isfinite(self.yaw_rate) and abs(self.yaw_rate) <= 5.0, "yaw_rate",
                self.yaw_rate, "a yaw rate in [-5, 5] rad/s")


@dataclass
class HumanWaypoint:
    """Walk in a straight line to a point, at a speed.

    Attributes:
        position: [x, y] in W, m.
        speed: walking speed, m/s.
        wait: standing still before leaving for this waypoint, s.
        face_direction: first turn in place (at the script's turn_rate) to face
            the walking direction, as people walk forward; False: walk sideways
            or backwards with the current yaw, as (5) allows.
        final_yaw: after arriving, turn in place to this yaw (rad); null keeps it.
    """

    position: list[float] = field(default_factory=lambda: [0.0, 0.0])
    speed: float = 1.0
    wait: float = 0.0
    face_direction: bool = True
    final_yaw: float | None = None

    def validate(self) -> None:
        require(len(self.position) == 2 and all(np.isfinite(self.position)), "position",
                self.position, "[x, y] finite (m)")
        require(np.isfinite(self.speed) and 0.0 < self.speed <= 3.0, "speed", self.speed,
                "a walking speed in (0, 3] m/s")
        require(np.isfinite(self.wait) and self.wait >= 0, "wait", self.wait, "a time >= 0 s")
        require(self.final_yaw is None or np.isfinite(self.final_yaw), "final_yaw",
                self.final_yaw, "a finite angle (rad) or null")


@dataclass
class HumanScript:
    """The scripted motion of the coworker (YAML-loadable, validated).

    The segments run first, then the waypoints; after the last the person
    stands still. Everything is open loop in time, from the initial pose here
    (the walker must start there: `initial_state(z)`), but `after_grasp`,
    which starts when the person takes the object.

    Attributes:
        initial_position: [x, y] of the trunk in W at t = 0, m.
        initial_yaw: ψ_Ht at t = 0, rad.
        turn_rate: rate of the in-place turns of the waypoints, rad/s.
        walk_accel: the waypoints' walks speed up from standing and slow down
            to it at this acceleration (a trapezoidal speed profile), m/s²;
            null: the speed steps, as a joystick's command would (the
            segments' inputs always step).
        turn_accel: the same for the in-place turns' yaw rate, rad/s².
        segments: constant-input stretches.
        waypoints: points to walk to, in order.
        after_grasp: what the person does once their hand has taken the
            object (`ObjectTransfer`'s grasp_time), in place of what is left
            of the segments and waypoints: waypoints whose `position` is
            (forward, left) in the trunk frame at the grasp [m] and whose
            `final_yaw` is relative to the yaw then [rad]. A person still
            walking at the grasp stops at once. Empty: the script alone, open
            loop in time.

    A person's trunk cannot step its velocity: in gait initiation the walking
    speed is reached by the end of the first or second step, within about
    0.6–1 s (Jian, Winter et al., Gait & Posture 1 (1993) 9–22), a mean
    acceleration of about 1–2 m/s² at 1.2 m/s; 1.5 m/s² and 4 rad/s² stay
    within what the controller assumes of a person it cannot see
    (`NmpcConfig.unseen_accel`, 2 m/s²). The dataclass's default is null
    (steps); diagrams/paper.yaml ramps them: a step of the velocity is a
    person no estimator can follow, who may reach the guard before the
    filter sees them move (RESULTS.md).
    """

    initial_position: list[float] = field(default_factory=lambda: [0.0, 0.0])
    initial_yaw: float = 0.0
    turn_rate: float = 1.0
    walk_accel: float | None = None
    turn_accel: float | None = None
    segments: list[HumanMotionSegment] = field(default_factory=list)
    waypoints: list[HumanWaypoint] = field(default_factory=list)
    after_grasp: list[HumanWaypoint] = field(default_factory=list)

    def validate(self) -> None:
        require(len(self.initial_position) == 2 and all(np.isfinite(self.initial_position)),
                "initial_position", self.initial_position, "[x, y] finite (m)")
        require(np.isfinite(self.initial_yaw), "initial_yaw", self.initial_yaw,
                "a finite angle (rad)")
        require(np.isfinite(self.turn_rate) and 0.0 < self.turn_rate <= 5.0, "turn_rate",
                self.turn_rate, "a rate in (0, 5] rad/s")
        require(self.walk_accel is None or (np.isfinite(self.walk_accel)
                                            and self.walk_accel > 0.0),
                "walk_accel", self.walk_accel, "an acceleration > 0 m/s² or null (steps)")
        require(self.turn_accel is None or (np.isfinite(self.turn_accel)
                                            and self.turn_accel > 0.0),
                "turn_accel", self.turn_accel, "an acceleration > 0 rad/s² or null (steps)")

    def initial_state(self, z: float) -> np.ndarray:
        """x_h(0) = [x, y, z, ψ] with the trunk at height z (the shoulder height), m."""
        return np.array([*self.initial_position, z, self.initial_yaw], dtype=float)


class _Piece(NamedTuple):
    t0: float
    t1: float
    x0: np.ndarray  # x_h at t0
    velocity: np.ndarray  # (3,) in `frame`, at t0
    trunk_frame: bool
    yaw_rate: float  # at t0
    accel: np.ndarray | None = None  # (3,) world frame; world-frame pieces only
    yaw_accel: float = 0.0


def trapezoid_profile(distance: float, speed: float, accel: float | None
                      ) -> tuple[float, float, float]:
    """A rest-to-rest move over `distance` at most at `speed`, speeding up and
    slowing down at `accel` (None: at once): (ramp time, cruise time, peak
    speed). A move too short to reach `speed` is a triangle (cruise 0)."""
    if accel is None:
        return 0.0, distance / speed, speed
    if distance >= speed * speed / accel:
        return speed / accel, (distance - speed * speed / accel) / speed, speed
    peak = float(np.sqrt(accel * distance))
    return peak / accel, 0.0, peak


class HumanProfile:
    """A compiled `HumanScript`: u_h(t) and x_h(t) in closed form.

    Pieces of constant input or, for the waypoints' walks and turns, of
    constant acceleration (`HumanScript.walk_accel`, `turn_accel`); a
    trunk-frame velocity with a yaw rate integrates to an arc, exactly.
    """

    def __init__(self, script: HumanScript, z0: float):
        validate_tree(script)
        self.waypoint_arrivals: list[tuple[float, np.ndarray]] = []
        self._pieces: list[_Piece] = []
        self._t = 0.0
        self._x = script.initial_state(z0)
        for s in script.segments:
            self._add(s.duration, s.velocity, s.frame == "trunk", s.yaw_rate)
        for w in script.waypoints:
            if w.wait > 0:
                self._add(w.wait, [0, 0, 0], False, 0.0)
            delta = np.asarray(w.position, dtype=float) - self._x[:2]
            dist = float(np.linalg.norm(delta))
            if dist > 1e-9:
                if w.face_direction:
                    self._turn_to(np.arctan2(delta[1], delta[0]), script.turn_rate,
                                  script.turn_accel)
                    delta = np.asarray(w.position, dtype=float) - self._x[:2]
                self._walk(delta / dist, dist, w.speed, script.walk_accel)
                self._x[:2] = w.position  # remove round-off from the closed form
            self.waypoint_arrivals.append((self._t, self._x.copy()))
            if w.final_yaw is not None:
                self._turn_to(w.final_yaw, script.turn_rate, script.turn_accel)
        self.end_time = self._t
        self.final_state = self._x.copy()

    def _turn_to(self, yaw: float, rate: float, accel: float | None) -> None:
        dpsi = float(wrap_angle(yaw - self._x[PSI]))
        if abs(dpsi) > 1e-12:
            sign, psi_end = float(np.sign(dpsi)), self._x[PSI] + dpsi
            ramp, cruise, peak = trapezoid_profile(abs(dpsi), rate, accel)
            zero = [0.0, 0.0, 0.0]
            self._add(ramp, zero, False, 0.0, yaw_accel=sign * (accel or 0.0))
            self._add(cruise, zero, False, sign * peak)
            self._add(ramp, zero, False, sign * peak, yaw_accel=-sign * (accel or 0.0))
            if accel is not None:  # steps keep the old closed form, bit for bit
                self._x[PSI] = psi_end  # remove round-off from the closed form

    def _walk(self, direction: np.ndarray, distance: float, speed: float,
              accel: float | None) -> None:
        """Rest to rest along `direction` (a unit (2,) in W), trapezoidal speed."""
        ramp, cruise, peak = trapezoid_profile(distance, speed, accel)
        e = np.array([*direction, 0.0])
        self._add(ramp, 0.0 * e, False, 0.0, accel=(accel or 0.0) * e)
        self._add(cruise, peak * e, False, 0.0)
        self._add(ramp, peak * e, False, 0.0, accel=-(accel or 0.0) * e)

    def _add(self, duration, velocity, trunk_frame, yaw_rate, *, accel=None,
             yaw_accel: float = 0.0) -> None:
        if duration <= 0:
            return
        assert accel is None or not trunk_frame  # arcs have constant input
        piece = _Piece(self._t, self._t + duration, self._x.copy(),
                       np.asarray(velocity, dtype=float), bool(trunk_frame), float(yaw_rate),
                       None if accel is None else np.asarray(accel, dtype=float),
                       float(yaw_accel))
        self._pieces.append(piece)
        self._x = self._state_in(piece, duration)
        self._t = piece.t1

    @staticmethod
    def _state_in(piece: _Piece, tau: float) -> np.ndarray:
        x0, v, w = piece.x0, piece.velocity, piece.yaw_rate
        x = x0.copy()
        psi0 = x0[PSI]
        x[PSI] = psi0 + w * tau + 0.5 * piece.yaw_accel * tau * tau
        if not piece.trunk_frame:
            x[P_WHT] += v * tau
            if piece.accel is not None:
                x[P_WHT] += 0.5 * piece.accel * tau * tau
            return x
        # ∫ R_z(ψ0 + w s) ds over [0, τ] applied to the trunk-frame velocity.
        if abs(w) < 1e-9:
            Ic, Is = tau * np.cos(psi0), tau * np.sin(psi0)
        else:
            Ic = (np.sin(psi0 + w * tau) - np.sin(psi0)) / w
            Is = -(np.cos(psi0 + w * tau) - np.cos(psi0)) / w
        x[0] += v[0] * Ic - v[1] * Is
        x[1] += v[0] * Is + v[1] * Ic
        x[2] += v[2] * tau
        return x

    def _piece_at(self, t: float) -> _Piece | None:
        for p in self._pieces:
            if p.t0 <= t < p.t1:
                return p
        return None

    def u_h(self, t: float) -> np.ndarray:
        """u_h(t) = [v_WHt, Ω_ψ] (world frame); zero before 0 and after the end."""
        p = self._piece_at(t)
        if p is None:
            return np.zeros(STATE_SIZE)
        tau = t - p.t0
        v = p.velocity
        if p.trunk_frame:
            psi = p.x0[PSI] + p.yaw_rate * tau
            c, s = np.cos(psi), np.sin(psi)
            v = np.array([c * v[0] - s * v[1], s * v[0] + c * v[1], v[2]])
        elif p.accel is not None:
            v = v + p.accel * tau
        return np.array([*v, p.yaw_rate + p.yaw_accel * tau])

    def x_h(self, t: float) -> np.ndarray:
        """x_h(t) of the script, in closed form."""
        if not self._pieces or t < 0:
            return self._pieces[0].x0.copy() if self._pieces else self.final_state.copy()
        p = self._piece_at(t)
        if p is None:
            return self.final_state.copy()
        return self._state_in(p, t - p.t0)

    @property
    def breakpoints(self) -> list[float]:
        """The times where u_h jumps or its slope does, s (for simulations that
        want to step on them)."""
        return [p.t0 for p in self._pieces] + [self.end_time]


def after_grasp_script(script: HumanScript, x_g) -> HumanScript:
    """`script.after_grasp` as a script of its own, from the pose x_g =
    [x, y, z, ψ] at the grasp: its waypoints taken from the trunk frame then
    to W, its final yaws made absolute."""
    x, y, psi = float(x_g[0]), float(x_g[1]), float(x_g[PSI])
    c, s = np.cos(psi), np.sin(psi)
    waypoints = [dataclasses.replace(
        w, position=[x + c * w.position[0] - s * w.position[1],
                     y + s * w.position[0] + c * w.position[1]],
        final_yaw=None if w.final_yaw is None else psi + w.final_yaw)
        for w in script.after_grasp]
    return dataclasses.replace(script, initial_position=[x, y], initial_yaw=psi,
                               segments=[], waypoints=waypoints, after_grasp=[])


class ScriptedHumanInput(LeafSystem):
    """u_h(t) from a `HumanScript`: open loop in time, and, once the person
    has taken the object, its `after_grasp` walk from the pose then.

    .. pydrake_system::

        name: ScriptedHumanInput
        input_ports:
        - grasp_time (only with an after_grasp walk)
        output_ports:
        - u_h
        - scripted_state

    `grasp_time` is `ObjectTransfer`'s (NaN before the grasp). `scripted_state`
    is the script's own x_h(t) (closed form), for checks and plots; after the
    grasp, the after-grasp walk's from the script's pose at the grasp.

    Args:
        script: the script.
        z0: the trunk height, m (the body's shoulder height).
    """

    def __init__(self, script: HumanScript, z0: float):
        super().__init__()
        self.profile = HumanProfile(script, z0)
        self._script = script
        self._after: tuple[float, HumanProfile] | None = None  # (grasp time, its walk)
        self._last = None  # ((quantity, t, grasp time or None), value): _profile_at
        prerequisites = {self.time_ticket()}
        self._grasp_port = None
        if script.after_grasp:
            self._grasp_port = self.DeclareVectorInputPort("grasp_time", 1)
            prerequisites.add(self._grasp_port.ticket())
        self._u_port = self.DeclareVectorOutputPort(
            "u_h", STATE_SIZE, lambda c, o: o.SetFromVector(self._profile_at(c, "u_h")),
            prerequisites_of_calc=prerequisites)
        self._x_port = self.DeclareVectorOutputPort(
            "scripted_state", STATE_SIZE,
            lambda c, o: o.SetFromVector(self._profile_at(c, "x_h")),
            prerequisites_of_calc=prerequisites)

    def _profile_at(self, context, quantity: str) -> np.ndarray:
        """u_h or x_h at the context's time, from the script or, after the
        grasp, from its after-grasp walk (a pure function of the grasp time,
        so the walk compiled for the last grasp time is kept)."""
        t = context.get_time()
        after = None  # the grasp time, once the after-grasp walk runs
        if self._grasp_port is not None:
            t_grasp = float(self._grasp_port.Eval(context)[0])
            after = t_grasp if np.isfinite(t_grasp) and t >= t_grasp else None
        # A pure function of (t, after): the integrator asks again at each
        # step's start for the time its last stage asked (~1,000 a second).
        key = (quantity, t, after)
        if self._last is not None and self._last[0] == key:
            return self._last[1]
        if after is None:
            value = getattr(self.profile, quantity)(t)
        else:
            if self._after is None or self._after[0] != after:
                x_g = self.profile.x_h(after)
                self._after = (after, HumanProfile(
                    after_grasp_script(self._script, x_g), float(x_g[2])))
            value = getattr(self._after[1], quantity)(t - after)
        self._last = (key, value)
        return value

    def get_u_output_port(self):
        return self._u_port

    def get_scripted_state_output_port(self):
        return self._x_port

    def get_grasp_time_input_port(self):
        """The input port of the grasp time; None without an after_grasp walk."""
        return self._grasp_port

    def initial_state(self) -> np.ndarray:
        return self.profile.x_h(0.0)


def fig4_script(start=(0.0, 0.0), first=(1.5, 0.5), second=(0.5, 1.5), *,
                speed: float = 0.6, first_wait: float = 4.0,
                second_wait: float = 4.0) -> HumanScript:
    """The two displacements of the paper's Fig. 4 (IV-C), as a script.

    The person stands at `start`, walks to `first` (the red star), waits, walks
    to `second` (the red triangle), each time turning to face the way they walk
    and then back to face where they started facing. Distances in m; the paper
    gives no numbers, so these are of the figure's scale.
    """
    return HumanScript(
        initial_position=list(start), initial_yaw=0.0, turn_rate=1.0,
        waypoints=[HumanWaypoint(position=list(first), speed=speed, wait=first_wait,
                                 final_yaw=0.0),
                   HumanWaypoint(position=list(second), speed=speed, wait=second_wait,
                                 final_yaw=0.0)])
