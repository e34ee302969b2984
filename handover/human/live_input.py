"""A person drives the coworker from the Meshcat page: `LiveHumanInput`, with a
gamepad (`Meshcat.GetGamepad`) or on-page sliders, as the paper's human is
driven by a joystick; its output is `HumanWalker`'s u_h (5).
"""

import logging
from dataclasses import dataclass

import numpy as np
from pydrake.systems.framework import LeafSystem

from handover.config import require, validate_tree
from handover.human.walker import PSI, STATE_SIZE
from handover.utils import step_toward

logger = logging.getLogger(__name__)


@dataclass
class LiveInputConfig:
    """Live driving of the coworker (YAML-loadable).

    Attributes:
        max_speed: speed at full stick / slider, m/s.
        max_yaw_rate: yaw rate at full stick / slider, rad/s.
        deadzone: stick values below this magnitude read as 0.
        period: how often the page is read, s.
        sliders: add on-page sliders (forward, left, yaw rate) and a stop button.
        max_accel: the person's velocity follows the stick or sliders at most
            this fast, m/s² (as a script's `HumanScript.walk_accel`: a trunk
            cannot step its velocity); null: at once.
        max_yaw_accel: the same for the yaw rate, rad/s².
    """

    max_speed: float = 1.2
    max_yaw_rate: float = 1.0
    deadzone: float = 0.1
    period: float = 0.02
    sliders: bool = True
    max_accel: float | None = 1.5
    max_yaw_accel: float | None = 4.0

    def validate(self) -> None:
        require(np.isfinite(self.max_speed) and 0 < self.max_speed <= 3, "max_speed",
                self.max_speed, "a speed in (0, 3] m/s")
        require(np.isfinite(self.max_yaw_rate) and 0 < self.max_yaw_rate <= 5,
                "max_yaw_rate", self.max_yaw_rate, "a rate in (0, 5] rad/s")
        require(0 <= self.deadzone < 1, "deadzone", self.deadzone, "a value in [0, 1)")
        require(np.isfinite(self.period) and 0 < self.period <= 0.5, "period", self.period,
                "a period in (0, 0.5] s")
        for name in ("max_accel", "max_yaw_accel"):
            value = getattr(self, name)
            require(value is None or (np.isfinite(value) and value > 0), name, value,
                    "an acceleration > 0 or null (at once)")



class LiveHumanInput(LeafSystem):
    """u_h from a gamepad on the Meshcat page, or from on-page sliders.

    Gamepad (standard mapping): left stick up/down = forward/backward, left
    stick left/right = sideways, right stick left/right = turn. Velocities are
    in the trunk frame and rotated to the world with the walker's yaw. With no
    gamepad connected, the sliders (if any) are read; with neither, u_h = 0.

    .. pydrake_system::

        name: LiveHumanInput
        input_ports:
        - state
        output_ports:
        - u_h

    Args:
        meshcat: the Meshcat instance whose page drives the person.
        config: speeds, deadzone, period.
    """

    SLIDERS = ("human forward (m/s)", "human left (m/s)", "human yaw rate (rad/s)")
    STOP_BUTTON = "Stop the human"

    def __init__(self, meshcat, config: LiveInputConfig | None = None):
        super().__init__()
        self._meshcat = meshcat
        self._config = config or LiveInputConfig()
        validate_tree(self._config)
        c = self._config
        if c.sliders:
            for name, top in zip(self.SLIDERS, (c.max_speed, c.max_speed, c.max_yaw_rate)):
                meshcat.AddSlider(name, -top, top, top / 50.0, 0.0)
            meshcat.AddButton(self.STOP_BUTTON)
        # The command in the trunk frame: forward, left (m/s), yaw rate (rad/s),
        # following the page's at most at max_accel, max_yaw_accel.
        self._command_index = self.DeclareDiscreteState(3)
        # The stop button's clicks already acted on (a new one zeroes the sliders).
        self._stop_clicks_index = self.DeclareDiscreteState(1)
        self.DeclarePeriodicDiscreteUpdateEvent(c.period, 0.0, self._read_page)
        self._state_port = self.DeclareVectorInputPort("state", STATE_SIZE)
        self._u_port = self.DeclareVectorOutputPort("u_h", STATE_SIZE, self._calc_u)

    def get_state_input_port(self):
        return self._state_port

    def get_u_output_port(self):
        return self._u_port

    def _stick(self, value: float) -> float:
        value = float(np.clip(value, -1.0, 1.0))
        dz = self._config.deadzone
        if abs(value) <= dz:
            return 0.0
        return np.sign(value) * (abs(value) - dz) / (1.0 - dz)

    def command_from_page(self, stop_clicks: int = 0) -> tuple[np.ndarray, int]:
        """[forward, left, yaw rate] from the gamepad, else the sliders, else
        zeros; and the stop button's click count. A count other than
        `stop_clicks` (those already acted on) zeroes the sliders first."""
        c = self._config
        try:
            pad = self._meshcat.GetGamepad()
            if pad.index is not None and len(pad.axes) >= 3:
                axes = list(pad.axes)
                return np.array([-self._stick(axes[1]) * c.max_speed,
                                 -self._stick(axes[0]) * c.max_speed,
                                 -self._stick(axes[2]) * c.max_yaw_rate]), stop_clicks
            if c.sliders:
                clicks = self._meshcat.GetButtonClicks(self.STOP_BUTTON)
                if clicks != stop_clicks:
                    for name in self.SLIDERS:
                        self._meshcat.SetSliderValue(name, 0.0)
                return (np.array([self._meshcat.GetSliderValue(n) for n in self.SLIDERS]),
                        clicks)
        except RuntimeError as e:  # a slider deleted by someone else: stand still
            logger.warning("live human input unreadable (%s); standing still", e)
        return np.zeros(3), stop_clicks

    def _read_page(self, context, discrete_state):
        seen = int(context.get_discrete_state(self._stop_clicks_index).GetAtIndex(0))
        command, clicks = self.command_from_page(seen)
        discrete_state.get_mutable_vector(self._stop_clicks_index).SetAtIndex(0, clicks)
        if not np.all(np.isfinite(command)):
            command = np.zeros(3)
        c = self._config
        now = context.get_discrete_state(self._command_index).value()
        v = command[:2] if c.max_accel is None else step_toward(
            now[:2], command[:2], c.max_accel * c.period)
        w = command[2:] if c.max_yaw_accel is None else step_toward(
            now[2:], command[2:], c.max_yaw_accel * c.period)
        discrete_state.set_value(self._command_index, np.concatenate([v, w]))

    def _calc_u(self, context, output):
        forward, left, yaw_rate = context.get_discrete_state(self._command_index).value()
        psi = self._state_port.Eval(context)[PSI] if self._state_port.HasValue(context) else 0.0
        c, s = np.cos(psi), np.sin(psi)
        output.SetFromVector([c * forward - s * left, s * forward + c * left, 0.0, yaw_rate])
