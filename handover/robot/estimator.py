"""RobotEstimator: an error-state Kalman filter of the GTMR's pose (Sec. IV-B).

The paper's robot "state estimation [...] is achieved using simulated motion
capture (MoCap) and IMU". This is the classic error-state (multiplicative)
EKF for IMU + pose fusion (J. Solà, "Quaternion kinematics for the
error-state Kalman filter", 2017, Sec. 5 and 6):

- nominal state p_WB, v_WB, q_WB, propagated with the IMU's gyro w_BB and
  specific force f_B (held over an IMU period):
  p += v dt + ½ a dt², v += a dt, a = R_WB f_B - g z_W; q ← q ⊗ exp(w_BB dt);
- error state δx = [δp (3), δv (3), δθ (3, a small rotation in B)], with
  covariance P (9x9), propagated with F = ∂δx⁺/∂δx and the gyro/accelerometer
  white noise;
- correction with each mocap sample z = (p, q_m): innovation [p_m - p,
  Log(q⁻¹ ⊗ q_m)], H = [[I, 0, 0], [0, 0, I]], then δθ folded into q.

The rest of x_r (1): w_BB is the latest gyro reading (the gyro noise,
0.02 rad/s, is far below the rates the NMPC cares about), γ the latest
rotor measurement, brought to the reader's time with the commanded γ̇ when
the optional `u_r` input is connected (see `RobotEstimator`). Sensors have
no bias in this simulation (the paper's noise is white Gaussian), so the
filter estimates none.

The filter's equations are in eskf.py; this module holds the system, its
compiled tick and its state layout. Also here: the switch `ground_truth` / `estimated` (see `select_estimate`)
and `AddRobotStateEstimation`, which adds the sensors and this filter to a
diagram and returns the port the controller should read.
"""

import dataclasses
import logging
import math

import numpy as np
from pydrake.systems.framework import (BasicVector, DiagramBuilder, EventStatus,
                                       LeafSystem, OutputPort)

from handover.config import require, validate_tree
from handover.jit import all_finite, kernel
from handover.robot.eskf import ERROR_SIZE, _eskf_mocap_update_into, _eskf_propagate_into
from handover.robot.model import P_WB, Q_WB, V_WB, W_BB, GtmrParams, gamma_slice, state_size
from handover.robot.rotors import _held_thrust_rows
from handover.robot.sensors import (IMU_SIZE, MOCAP_SIZE, RobotSensors, RobotSensorsConfig,
                                    rotor_measurement_size)

logger = logging.getLogger(__name__)

#: Where a controller's state comes from: the simulator's truth (debugging,
#: comparisons) or the onboard estimate (the paper's setting).
ESTIMATE_SOURCES = ("ground_truth", "estimated")



@dataclasses.dataclass
class RobotEstimatorConfig:
    """Configuration of the `RobotEstimator`.

    The noise figures are what the filter assumes; their defaults are the
    paper's sensor figures (Sec. IV-B), the same as `RobotSensorsConfig`'s
    (see `RobotEstimatorConfig.matching(sensors)`).
    """

    #: Filter rate (Hz): the IMU rate, paper: 500 Hz.
    rate_hz: float = 500.0
    #: Assumed mocap position noise, per axis (m).
    mocap_sigma_position: float = 0.003
    #: Assumed mocap attitude noise, per axis (rad).
    mocap_sigma_attitude: float = 0.03
    #: Assumed gyro noise per sample, per axis (rad/s).
    gyro_sigma: float = 0.02
    #: Assumed accelerometer noise per sample, per axis (m/s²).
    accel_sigma: float = 0.1
    #: Velocity standard deviation at start (m/s): the robot may already move.
    initial_sigma_velocity: float = 0.5

    def validate(self):
        for name in ("rate_hz", "mocap_sigma_position", "mocap_sigma_attitude",
                     "gyro_sigma", "accel_sigma", "initial_sigma_velocity"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, name, value,
                    "a finite number > 0")

    @staticmethod
    def matching(sensors: RobotSensorsConfig) -> "RobotEstimatorConfig":
        """The configuration assuming exactly the sensors' rates and noise."""
        return RobotEstimatorConfig(
            rate_hz=sensors.imu_rate_hz,
            mocap_sigma_position=max(sensors.mocap_sigma_position, 1e-6),
            mocap_sigma_attitude=max(sensors.mocap_sigma_attitude, 1e-6),
            gyro_sigma=max(sensors.gyro_sigma, 1e-6),
            accel_sigma=max(sensors.accel_sigma, 1e-6))


# Discrete state layout: p, v, q (nominal), P (81), w_BB, the IMU sample (6),
# γ (n), then bookkeeping: t_gamma is the time γ refers to, t_rotors the
# last rotor sample used.
_Book = ("t_state", "t_imu", "t_mocap", "initialized", "t_gamma", "t_rotors")
_Blocks = (("p", 3), ("v", 3), ("q", 4), ("P", ERROR_SIZE**2), ("w", 3), ("imu", 6))


def _state_layout(n: int) -> dict:
    """The named slices (blocks) and indices (bookkeeping) of the filter's
    discrete state for n rotors."""
    i, layout = 0, {}
    for name, size in _Blocks + (("gamma", n),):
        layout[name] = slice(i, i + size)
        i += size
    for name in _Book:
        layout[name] = i
        i += 1
    layout["size"] = i
    return layout


# The block offsets, constants of the compiled tick (γ and the bookkeeping follow).
_X0 = _state_layout(0)
_P0, _V0, _Q0, _C0, _W0, _I0, _G0 = (_X0[name].start for name, _ in _Blocks + (("gamma", 0),))
# The bookkeeping's offsets after γ (g0 + n + offset), in `_Book`'s order.
_T_STATE, _T_IMU, _T_MOCAP, _INITIALIZED, _T_GAMMA, _T_ROTORS = (_Book.index(name) for name in (
    "t_state", "t_imu", "t_mocap", "initialized", "t_gamma", "t_rotors"))
# The `state` output's blocks (`robot.model` layout: p, q, v, ω, γ).
_OUT_P, _OUT_Q, _OUT_V, _OUT_W, _OUT_G = P_WB.start, Q_WB.start, V_WB.start, W_BB.start, \
    gamma_slice(0).start


@kernel
def _estimator_update_into(x, mocap, imu, rotors, u_r, has_u_r, t, n, sigmas, gravity,
                           limits, motor):
    """`RobotEstimator`'s tick on its discrete state x (`_state_layout`, in
    place), compiled: the mocap sample (start or correction), the IMU and
    rotor samples, γ advanced with the command u_r (if has_u_r), the
    propagation to t. sigmas: the `RobotEstimatorConfig` noise figures
    (mocap position, attitude, initial velocity, gyro, accelerometer)."""
    g0 = _G0
    t_state, t_imu, t_mocap, initialized, t_gamma, t_rotors = (
        g0 + n + _T_STATE, g0 + n + _T_IMU, g0 + n + _T_MOCAP, g0 + n + _INITIALIZED,
        g0 + n + _T_GAMMA, g0 + n + _T_ROTORS)
    p, v, q = x[_P0:_P0 + 3].copy(), x[_V0:_V0 + 3].copy(), x[_Q0:_Q0 + 4].copy()
    P = x[_C0:_C0 + ERROR_SIZE * ERROR_SIZE].copy().reshape(ERROR_SIZE, ERROR_SIZE)
    q_m = mocap[3:7].copy()
    q_norm = math.sqrt(q_m[0] ** 2 + q_m[1] ** 2 + q_m[2] ** 2 + q_m[3] ** 2)
    if all_finite(mocap) and abs(q_norm - 1.0) < 0.1 and mocap[7] > x[t_mocap]:
        x[t_mocap] = mocap[7]
        for i in range(4):
            q_m[i] /= q_norm
        if not x[initialized]:
            p, v, q = mocap[0:3].copy(), np.zeros(3), q_m
            P = np.zeros((ERROR_SIZE, ERROR_SIZE))
            for i in range(3):
                P[i, i] = sigmas[0] ** 2
                P[3 + i, 3 + i] = sigmas[2] ** 2
                P[6 + i, 6 + i] = sigmas[1] ** 2
            x[initialized] = 1.0
            x[t_state] = t
        else:
            p_new, v_new, q_new = np.empty(3), np.empty(3), np.empty(4)
            P_new = np.empty((ERROR_SIZE, ERROR_SIZE))
            _eskf_mocap_update_into(p, v, q, P, mocap[0:3].copy(), q_m, sigmas[0], sigmas[1],
                                    p_new, v_new, q_new, P_new)
            p, v, q, P = p_new, v_new, q_new, P_new
    if all_finite(imu) and imu[6] > x[t_imu]:
        x[t_imu] = imu[6]
        x[_I0:_I0 + 6] = imu[0:6]
    if all_finite(rotors) and rotors[n] > x[t_rotors]:
        x[g0:g0 + n] = rotors[0:n]
        x[t_gamma] = rotors[n]
        x[t_rotors] = rotors[n]
    if has_u_r and t > x[t_gamma] > -np.inf:
        # The command read now is the one held since the last tick.
        gamma = x[g0:g0 + n].copy().reshape(1, n)
        out = np.empty((1, n))
        _held_thrust_rows(gamma, u_r.copy().reshape(1, n), t - x[t_gamma], limits, motor, out)
        x[g0:g0 + n] = out[0]
        x[t_gamma] = t
    if x[initialized]:
        dt = t - x[t_state]
        if dt > 0.0 and math.isfinite(x[t_imu]):
            p_new, v_new, q_new = np.empty(3), np.empty(3), np.empty(4)
            P_new = np.empty((ERROR_SIZE, ERROR_SIZE))
            _eskf_propagate_into(p, v, q, P, x[_I0:_I0 + 3].copy(),
                                 x[_I0 + 3:_I0 + 6].copy(), dt, gravity, sigmas[3],
                                 sigmas[4], p_new, v_new, q_new, P_new)
            p, v, q, P = p_new, v_new, q_new, P_new
        x[_W0:_W0 + 3] = x[_I0:_I0 + 3]
        x[t_state] = t
    x[_P0:_P0 + 3], x[_V0:_V0 + 3], x[_Q0:_Q0 + 4] = p, v, q
    x[_C0:_C0 + ERROR_SIZE * ERROR_SIZE] = P.reshape(ERROR_SIZE * ERROR_SIZE)


@kernel
def _estimator_state_into(x, u_r, has_u_r, t, n, gravity, limits, motor, out):
    """`RobotEstimator`'s `state` output at time t from its discrete state x
    (`_state_layout`), compiled: p, v, q propagated from the last tick with
    the last IMU sample (no covariance), γ advanced with the command u_r (if
    has_u_r), as `_estimator_update_into` does at a tick; writes out (13 + n,
    `robot.model` layout)."""
    g0 = _G0
    t_state, initialized, t_gamma = g0 + n + _T_STATE, g0 + n + _INITIALIZED, g0 + n + _T_GAMMA
    p, v, q = x[_P0:_P0 + 3].copy(), x[_V0:_V0 + 3].copy(), x[_Q0:_Q0 + 4].copy()
    dt = t - x[t_state]
    if x[initialized] != 0.0 and dt > 0.0:
        # Extrapolated to the reader's time: a consumer ticking with the
        # filter reads its pre-update state, one IMU period old.
        p_new, v_new, q_new = np.empty(3), np.empty(3), np.empty(4)
        P_new = np.empty((ERROR_SIZE, ERROR_SIZE))
        _eskf_propagate_into(p, v, q, np.zeros((ERROR_SIZE, ERROR_SIZE)),
                             x[_I0:_I0 + 3].copy(), x[_I0 + 3:_I0 + 6].copy(), dt, gravity,
                             0.0, 0.0, p_new, v_new, q_new, P_new)
        p, v, q = p_new, v_new, q_new
    out[_OUT_P:_OUT_P + 3], out[_OUT_Q:_OUT_Q + 4], out[_OUT_V:_OUT_V + 3] = p, q, v
    out[_OUT_W:_OUT_W + 3] = x[_W0:_W0 + 3]
    out[_OUT_G:_OUT_G + n] = x[g0:g0 + n]
    dt = t - x[t_gamma]
    if has_u_r and math.isfinite(dt) and dt > 0.0:
        gamma = x[g0:g0 + n].copy().reshape(1, n)
        held = np.empty((1, n))
        _held_thrust_rows(gamma, u_r.copy().reshape(1, n), dt, limits, motor, held)
        out[_OUT_G:_OUT_G + n] = held[0]


class RobotEstimator(LeafSystem):
    """Error-state EKF on mocap + IMU; the x_r (1) estimate for the NMPC (Sec. IV-B).

    At every tick (1/rate_hz) it applies a mocap sample that arrived since
    the last tick (at the filter's current time: with the sensors' and the
    filter's clocks aligned, that is the sample's own time), then propagates
    to the tick's time with the latest IMU sample. It starts from the first
    valid mocap sample (zero velocity); until then `state` is the rest state
    at the origin and `initialized` is 0. A non-finite sample is ignored.

    Rotor thrusts γ: the rotors are sampled at 100 Hz and γ̇ reaches tens of
    N/s, so the last sample is up to a sensor period (+ one tick) old: a
    reader ticking with the sensor (the NMPC at 100 Hz, offset 0) reads the
    previous tick's sample, 10-12 ms stale (up to 0.6 N off in the closed
    loop). But the robot knows the command it gives its rotors, and
    γ̇ = u_r (eq. (2)): with the optional `u_r` input connected (the
    controller's held command), γ is kept with the time t_γ it refers to; a
    new sample (newer than the last used) resets it to the measured γ at its
    sample time, each tick advances it to the tick's time with the u_r it
    reads (the command held since the previous tick), and `state`
    extrapolates it to the reader's time: γ + u_r (t - t_γ). The rate and
    the result are clipped to the rotor bounds (20), as the rotors do
    (`robot.plant`). Limit: exact when u_r has been constant since t_γ, i.e.
    when the command changes only on this filter's ticks (the NMPC at
    100 Hz, offset 0, is on the 500 Hz grid) and the rotors follow it
    (rotor noise aside); otherwise it is off by the command's change times
    the time since that change. Not connected: γ is the last sample as it
    is (the previous behaviour).

    .. pydrake_system::

        name: RobotEstimator
        input_ports:
        - mocap
        - imu
        - rotors
        - u_r (optional)
        output_ports:
        - state
        - covariance
        - initialized

    - mocap (8), imu (7), rotors (n + 1): the `RobotSensors` outputs.
    - u_r (n): the commanded γ̇ (N/s) the rotors receive, held between the
      controller's ticks (the NMPC's `u_r`). Optional, see above.
    - state (13 + n): [p_WB, q_WB, v_WB, w_BB, γ], `robot.model` layout,
      predicted from the last update to the reader's time with the last IMU
      sample (and γ with u_r).
    - covariance (81): the 9x9 covariance of [δp, δv, δθ (in B)], row-major.
    - initialized (1): 1 once the first mocap sample has been used.

    Args:
        params: the robot (n and gravity).
        config: the `RobotEstimatorConfig` (validated here).
    """

    def __init__(self, params: GtmrParams, config: RobotEstimatorConfig | None = None):
        super().__init__()
        self._params = params
        self._config = config if config is not None else RobotEstimatorConfig()
        validate_tree(self._config)
        n = params.n
        self._n = n
        self._mocap_port = self.DeclareVectorInputPort("mocap", MOCAP_SIZE)
        self._imu_port = self.DeclareVectorInputPort("imu", IMU_SIZE)
        self._rotors_port = self.DeclareVectorInputPort("rotors", rotor_measurement_size(n))
        self._u_r_port = self.DeclareVectorInputPort("u_r", n)
        # Named slices of the discrete state.
        self._s = _state_layout(n)
        self._sigmas = np.array([self._config.mocap_sigma_position,
                                 self._config.mocap_sigma_attitude,
                                 self._config.initial_sigma_velocity,
                                 self._config.gyro_sigma, self._config.accel_sigma])
        self._no_command = np.zeros(n)
        initial = np.zeros(self._s["size"])
        initial[self._s["q"]] = [1.0, 0.0, 0.0, 0.0]
        initial[self._s["P"]] = np.eye(ERROR_SIZE).ravel()
        for name in ("t_imu", "t_mocap", "t_gamma", "t_rotors"):
            initial[self._s[name]] = -np.inf
        self._index = self.DeclareDiscreteState(initial)
        self.DeclarePeriodicDiscreteUpdateEvent(
            period_sec=1.0 / self._config.rate_hz, offset_sec=0.0, update=self._update)
        ticket = {self.discrete_state_ticket(self._index)}
        self._state_port = self.DeclareVectorOutputPort(
            "state", state_size(n), self._calc_state, prerequisites_of_calc=ticket | {
                self._u_r_port.ticket()})
        self._covariance_port = self.DeclareVectorOutputPort(
            "covariance", ERROR_SIZE**2, self._calc_covariance,
            prerequisites_of_calc=ticket)
        self._initialized_port = self.DeclareVectorOutputPort(
            "initialized", 1, self._calc_initialized, prerequisites_of_calc=ticket)

    @property
    def config(self) -> RobotEstimatorConfig:
        return self._config

    def get_mocap_input_port(self):
        return self._mocap_port

    def get_imu_input_port(self):
        return self._imu_port

    def get_rotors_input_port(self):
        return self._rotors_port

    def get_u_r_input_port(self):
        return self._u_r_port

    def get_state_output_port(self):
        return self._state_port

    def get_covariance_output_port(self):
        return self._covariance_port

    def get_initialized_output_port(self):
        return self._initialized_port

    def SetInitialEstimate(self, context, x_r: np.ndarray, t: float = 0.0) -> None:
        """Starts the filter at a known state (the robot was on mocap before
        the run began), so consumers never read the uninitialized origin.

        The covariance is the mocap's for pose, `initial_sigma_velocity` for
        velocity; the next samples update it as usual.
        """
        cfg, s = self._config, self._s
        x_r = np.asarray(x_r, dtype=float)
        x = np.array(context.get_discrete_state(self._index).get_value())
        x[s["p"]], x[s["v"]] = x_r[P_WB], x_r[V_WB]
        x[s["q"]] = x_r[Q_WB] / np.linalg.norm(x_r[Q_WB])
        x[s["w"]] = x_r[W_BB]
        x[s["gamma"]] = x_r[gamma_slice(self._n)]
        x[s["t_gamma"]] = t
        x[s["P"]] = np.diag([cfg.mocap_sigma_position**2] * 3
                            + [cfg.initial_sigma_velocity**2] * 3
                            + [cfg.mocap_sigma_attitude**2] * 3).ravel()
        x[s["initialized"]] = 1.0
        x[s["t_state"]] = t
        context.SetDiscreteState(self._index, x)

    def _update(self, context, discrete_state):
        # One compiled tick (`_estimator_update_into`): at 500 Hz, numpy's
        # per-call overhead on these 3- to 9-element arrays cost ~0.1 ms a tick.
        x = np.array(context.get_discrete_state(self._index).get_value())
        u_r = self._commanded_rate(context)
        k = self._params.kernel_constants
        _estimator_update_into(
            x, np.asarray(self._mocap_port.Eval(context), dtype=float),
            np.asarray(self._imu_port.Eval(context), dtype=float),
            np.asarray(self._rotors_port.Eval(context), dtype=float),
            self._no_command if u_r is None else np.asarray(u_r, dtype=float),
            u_r is not None, context.get_time(), self._n, self._sigmas,
            float(self._params.gravity), k.rotor_limits, k.motor)
        discrete_state.get_mutable_vector(self._index).set_value(x)
        return EventStatus.Succeeded()

    def _calc_state(self, context, output: BasicVector):
        # One compiled call (`_estimator_state_into`): read at every NMPC step
        # and camera frame.
        u_r = self._commanded_rate(context)
        k = self._params.kernel_constants
        out = np.empty(state_size(self._n))
        _estimator_state_into(
            np.asarray(context.get_discrete_state(self._index).get_value()),
            self._no_command if u_r is None else np.asarray(u_r, dtype=float),
            u_r is not None, context.get_time(), self._n, float(self._params.gravity),
            k.rotor_limits, k.motor, out)
        output.SetFromVector(out)

    def _commanded_rate(self, context):
        """u_r (N/s), or None when not connected or not finite (then γ is not
        extrapolated)."""
        if not self._u_r_port.HasValue(context):
            return None
        u_r = self._u_r_port.Eval(context)
        return u_r if all_finite(u_r) else None

    def _calc_covariance(self, context, output: BasicVector):
        output.SetFromVector(context.get_discrete_state(self._index).get_value()[self._s["P"]])

    def _calc_initialized(self, context, output: BasicVector):
        output.SetFromVector(
            [context.get_discrete_state(self._index).get_value()[self._s["initialized"]]])


def select_estimate(source: str, *, ground_truth: OutputPort,
                    estimated: OutputPort) -> OutputPort:
    """The port a consumer reads: the truth or the estimate, by `source`.

    The one switch between `ground_truth` (debugging, comparisons) and
    `estimated` (the paper's setting), for the robot's x_r and the human's
    x_h, u_h alike.

    Raises:
        ConfigError: `source` is not one of ESTIMATE_SOURCES.
    """
    require(source in ESTIMATE_SOURCES, "estimate_source", source,
            f"one of {ESTIMATE_SOURCES}")
    if ground_truth.size() != estimated.size():
        raise ValueError(f"select_estimate: ports {ground_truth.get_name()!r} "
                         f"({ground_truth.size()}) and {estimated.get_name()!r} "
                         f"({estimated.size()}) differ in size")
    return ground_truth if source == "ground_truth" else estimated


def AddRobotStateEstimation(builder: DiagramBuilder, true_state: OutputPort,
                            params: GtmrParams, *,
                            sensors_config: RobotSensorsConfig | None = None,
                            estimator_config: RobotEstimatorConfig | None = None,
                            source: str = "estimated",
                            prefix: str = "robot",
                            u_r: OutputPort | None = None) -> dict:
    """Adds `RobotSensors` and `RobotEstimator` on `true_state` (the plant's `state`).

    Args:
        builder: the diagram builder.
        true_state: the GTMR plant's state output (13 + n).
        params: the robot.
        sensors_config: sensor rates, noise and seed; default: the paper's.
        estimator_config: default: `RobotEstimatorConfig.matching(sensors_config)`.
        source: "ground_truth" or "estimated": which state `x_r` is.
        prefix: system names are f"{prefix}_sensors", f"{prefix}_estimator".
        u_r: the commanded γ̇ (n) to connect to the estimator's `u_r` input
            (γ brought to the reader's time, see `RobotEstimator`); None leaves
            it unconnected (it can be connected later, `get_u_r_input_port`).

    Returns:
        dict with "sensors", "estimator" (the systems) and "x_r" (the port to read).
    """
    require(source in ESTIMATE_SOURCES, "estimate_source", source,
            f"one of {ESTIMATE_SOURCES}")
    sensors_config = sensors_config if sensors_config is not None else RobotSensorsConfig()
    if estimator_config is None:
        estimator_config = RobotEstimatorConfig.matching(sensors_config)
    sensors = builder.AddNamedSystem(f"{prefix}_sensors", RobotSensors(params, sensors_config))
    estimator = builder.AddNamedSystem(f"{prefix}_estimator",
                                       RobotEstimator(params, estimator_config))
    builder.Connect(true_state, sensors.get_state_input_port())
    builder.Connect(sensors.get_mocap_output_port(), estimator.get_mocap_input_port())
    builder.Connect(sensors.get_imu_output_port(), estimator.get_imu_input_port())
    builder.Connect(sensors.get_rotors_output_port(), estimator.get_rotors_input_port())
    if u_r is not None:
        builder.Connect(u_r, estimator.get_u_r_input_port())
    x_r = select_estimate(source, ground_truth=true_state,
                          estimated=estimator.get_state_output_port())
    return dict(sensors=sensors, estimator=estimator, x_r=x_r)
