"""Simulated robot sensors: motion capture, IMU and rotor thrusts (Sec. IV-B).

One system, `RobotSensors`, samples the true GTMR state at three rates and
adds Gaussian noise with the paper's figures (defaults of
`RobotSensorsConfig`, each with its source).

Repeatability: the noise of sample k of sensor s is row k mod B of a block
of standard normals drawn from `numpy.random.default_rng((random_seed, s,
k // B))` (`sensor_noise`), a generator seeded by the configuration's seed,
the sensor and the sample's block only. The outputs are
therefore a pure function of (seed, time, true state): two runs with the same
seed give identical measurements, whatever the contexts, simulators or step
sizes, and no generator state hides outside the Context.

Accelerometer: it measures the specific force in B, f_B = R_WBᵀ (a_WB + g z_W)
(the reaction of everything but gravity). `accel_source` chooses how a_WB is
found:
- "model": v̇ of `robot.model.gtmr_dynamics` at the sampled state (exact for
  the paper's model (3c) with the object's weight; v̇ does not depend on u_r);
- "finite_difference": (v(t_k) - v(t_{k-1})) / Δt from the last two samples,
  i.e. the mean acceleration over the IMU period (what a real IMU's
  delta-velocity reports), rotated into B at the mid-period attitude; it also
  sees forces outside the model (a person pulling on the object, thrust
  clipped at its bounds), at the price of half a period of lag.
"""

import dataclasses
import functools
import math

import numpy as np
from pydrake.common.containers import namedview
from pydrake.systems.framework import EventStatus, LeafSystem

from handover.config import require, validate_tree
from handover.jit import kernel
from handover.robot.model import (P_WB, Q_WB, V_WB, W_BB, GtmrParams, gamma_slice,
                                 gtmr_dynamics, state_size)
from handover.rotations import (quat_multiply, quat_to_rotation_into,
                                rotation_vector_to_quat)

#: mocap output: p_WB (m), q_WB (w first; same hemisphere as the true q), and
#: the sample time (s).
MocapMeasurement = namedview(
    "MocapMeasurement", ["p_WB_x", "p_WB_y", "p_WB_z", "q_WB_w", "q_WB_x",
                         "q_WB_y", "q_WB_z", "time"])
#: imu output: gyro w_BB (rad/s), specific force f_B (m/s²), sample time (s).
ImuMeasurement = namedview(
    "ImuMeasurement", ["w_BB_x", "w_BB_y", "w_BB_z", "f_B_x", "f_B_y", "f_B_z",
                       "time"])
MOCAP_SIZE = len(MocapMeasurement._fields)
IMU_SIZE = len(ImuMeasurement._fields)


@functools.cache
def rotor_measurement_view(n: int):
    """The `namedview` class `RotorMeasurement{n}` of the rotors output:
    measured γ (N) as gamma_0 … gamma_{n-1}, then the sample time (s).

    The time tells a reader how old γ is: γ changes fast (γ̇ = u_r, eq. (2),
    tens of N/s), so a consumer can bring it to its own time (`RobotEstimator`).
    """
    return namedview(f"RotorMeasurement{n}", [f"gamma_{i}" for i in range(n)] + ["time"])


def rotor_measurement_size(n: int) -> int:
    """Size of the rotors output for n rotors: n thrusts and the sample time."""
    return n + 1

# Sensor ids in the noise seeds; fixed forever so that seeds keep meaning.
_MOCAP, _IMU, _ROTORS = 0, 1, 2

ACCEL_SOURCES = ("model", "finite_difference")


@dataclasses.dataclass
class RobotSensorsConfig:
    """Rates and noise of the simulated robot sensors.

    Source of the defaults: the paper, Sec. IV-B: "simulated motion capture
    (MoCap) and IMU, whose respective frequencies are 50Hz and 500Hz. The
    rotor positions are retrieved at 100Hz. A Gaussian noise is applied on
    each of these simulated measurements, with respective standard deviations
    of 0.003m, 0.02rad/s and 0.1m/s², and 0.03rad."
    """

    #: Seed of every noise sample (see the module docstring).
    random_seed: int = 0
    #: Motion-capture rate (Hz), paper: 50 Hz.
    mocap_rate_hz: float = 50.0
    #: Motion-capture position noise, per axis (m), paper: 0.003 m.
    mocap_sigma_position: float = 0.003
    #: Motion-capture attitude noise, per axis of a small rotation applied in B
    #: (rad), paper: 0.03 rad.
    mocap_sigma_attitude: float = 0.03
    #: IMU rate (Hz), paper: 500 Hz.
    imu_rate_hz: float = 500.0
    #: Gyroscope noise, per axis (rad/s), paper: 0.02 rad/s.
    gyro_sigma: float = 0.02
    #: Accelerometer noise, per axis (m/s²), paper: 0.1 m/s².
    accel_sigma: float = 0.1
    #: How the accelerometer finds a_WB: "finite_difference" (default: it
    #: sees every force the plant applies, the person's pull on the object,
    #: the thrust clipped at its bounds) or "model" (gtmr_dynamics with the
    #: object's weight only).
    accel_source: str = "finite_difference"
    #: Rotor-thrust measurement rate (Hz), paper: 100 Hz.
    rotor_rate_hz: float = 100.0
    #: Rotor-thrust noise, per rotor (N). The paper gives no figure for the
    #: rotor measurements; 0 reads γ exactly.
    rotor_sigma: float = 0.0

    def validate(self):
        require(isinstance(self.random_seed, int) and self.random_seed >= 0,
                "random_seed", self.random_seed, "an integer ≥ 0")
        for name in ("mocap_rate_hz", "imu_rate_hz", "rotor_rate_hz"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, name, value,
                    "a finite rate > 0 Hz")
        for name in ("mocap_sigma_position", "mocap_sigma_attitude", "gyro_sigma",
                     "accel_sigma", "rotor_sigma"):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0, name, value,
                    "a finite standard deviation ≥ 0")
        require(self.accel_source in ACCEL_SOURCES, "accel_source",
                self.accel_source, f"one of {ACCEL_SOURCES}")


#: Samples per block of `sensor_noise` (~1 s of the IMU).
NOISE_BLOCK = 512


@functools.lru_cache(maxsize=16)
def _noise_block(seed: int, sensor: int, block: int, size: int) -> np.ndarray:
    rows = np.random.default_rng((seed, sensor, block)).standard_normal((NOISE_BLOCK, size))
    rows.flags.writeable = False
    return rows


def sensor_noise(seed: int, sensor: int, k: int, size: int) -> np.ndarray:
    """`size` standard normals for sample k of `sensor`: a function of its
    arguments only (row k mod `NOISE_BLOCK` of the block k // NOISE_BLOCK).

    A generator per block, not per sample: seeding one costs ~70 µs, which at
    the IMU's 500 Hz was a tenth of the sensors' time; the blocks met last are
    kept (a memo of a pure function, not state).
    """
    block, row = divmod(int(k), NOISE_BLOCK)
    return _noise_block(int(seed), int(sensor), block, int(size))[row]


_Q0, _V0, _W0 = Q_WB.start, V_WB.start, W_BB.start


@kernel
def _imu_sample_into(x, old, z, a_model, use_model, t, gyro_sigma, accel_sigma, gravity,
                     new, record):
    """`RobotSensors`' IMU sample (see `_sample_imu`), compiled: writes the
    measurement new [w, f, t] and the record [v, t, q] of this sample (old:
    the previous sample's record). The accelerometer
    measures the specific force f_B = R_WBᵀ (a_WB + g z_W) (m/s²); a_WB is
    a_model, v̇ of the model, when use_model, else the finite difference of v
    over the period, in the mid-period attitude."""
    q = x[_Q0:_Q0 + 4].copy()
    norm = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
    for i in range(4):
        q[i] /= norm
    a = np.empty(3)
    q_f = q.copy()
    if use_model:
        a[:] = a_model
    else:
        dt = t - old[3]
        for i in range(3):
            a[i] = (x[_V0 + i] - old[i]) / dt
        q_old = old[4:8]
        sign = 1.0 if (q_old[0] * q[0] + q_old[1] * q[1] + q_old[2] * q[2]
                       + q_old[3] * q[3]) >= 0.0 else -1.0
        for i in range(4):
            q_f[i] = q[i] + sign * q_old[i]
    norm = math.sqrt(q_f[0] ** 2 + q_f[1] ** 2 + q_f[2] ** 2 + q_f[3] ** 2)
    for i in range(4):
        q_f[i] /= norm
    R = np.empty((3, 3))
    quat_to_rotation_into(q_f, R)
    a[2] += gravity
    for i in range(3):
        new[i] = x[_W0 + i] + gyro_sigma * z[i]
        new[3 + i] = (R[0, i] * a[0] + R[1, i] * a[1] + R[2, i] * a[2]
                      + accel_sigma * z[3 + i])
        record[i] = x[_V0 + i]
    new[IMU_SIZE - 1] = t
    record[3] = t
    record[4:8] = q


class RobotSensors(LeafSystem):
    """Motion capture, IMU and rotor-thrust measurements of the GTMR (Sec. IV-B).

    Each sensor samples the `state` input periodically (its own rate, first
    sample at t = 0, also taken at initialization so outputs are valid from
    the start) and holds the noisy sample on its output, with the sample's
    time (readers between samples know how old it is).

    .. pydrake_system::

        name: RobotSensors
        input_ports:
        - state
        output_ports:
        - mocap
        - imu
        - rotors

    - state (13 + n): the true GTMR state (1), `robot.model` layout.
    - mocap (8): a `MocapMeasurement` [p_WB, q_WB, time].
    - imu (7): an `ImuMeasurement` [w_BB, f_B, time].
    - rotors (n + 1): a `rotor_measurement_view(n)` [γ (N), time (s)].

    Args:
        params: the robot (its n, and for the "model" accelerometer its
            dynamics and gravity).
        config: the `RobotSensorsConfig` (validated here).
    """

    def __init__(self, params: GtmrParams, config: RobotSensorsConfig | None = None):
        super().__init__()
        self._params = params
        self._config = config if config is not None else RobotSensorsConfig()
        validate_tree(self._config)
        n = params.n
        self._n = n
        self._state_port = self.DeclareVectorInputPort("state", state_size(n))
        self._mocap_index = self.DeclareDiscreteState(MOCAP_SIZE)
        # IMU discrete state: the measurement (7), the `imu` output as it is
        # (a state output port: no Python callback at each of its 500 reads
        # a second); and the last sample's record for the finite-difference
        # accelerometer, [true v_WB (3), its time, q_WB (4)].
        imu_initial = np.zeros(IMU_SIZE)
        imu_initial[IMU_SIZE - 1] = -np.inf  # no sample yet
        self._imu_index = self.DeclareDiscreteState(imu_initial)
        record_initial = np.zeros(8)
        record_initial[3] = -np.inf
        self._imu_record_index = self.DeclareDiscreteState(record_initial)
        self._no_accel = np.zeros(3)
        rotors_initial = np.zeros(rotor_measurement_size(n))
        rotors_initial[-1] = -np.inf  # no sample yet
        self._rotors_index = self.DeclareDiscreteState(rotors_initial)
        cfg = self._config
        for period, update in ((1.0 / cfg.mocap_rate_hz, self._sample_mocap),
                               (1.0 / cfg.imu_rate_hz, self._sample_imu),
                               (1.0 / cfg.rotor_rate_hz, self._sample_rotors)):
            self.DeclarePeriodicDiscreteUpdateEvent(
                period_sec=period, offset_sec=0.0, update=update)
            self.DeclareInitializationDiscreteUpdateEvent(update=update)
        self._mocap_port = self.DeclareStateOutputPort("mocap", self._mocap_index)
        self._imu_port = self.DeclareStateOutputPort("imu", self._imu_index)
        self._rotors_port = self.DeclareStateOutputPort("rotors", self._rotors_index)

    @property
    def config(self) -> RobotSensorsConfig:
        return self._config

    def get_state_input_port(self):
        return self._state_port

    def get_mocap_output_port(self):
        return self._mocap_port

    def get_imu_output_port(self):
        return self._imu_port

    def get_rotors_output_port(self):
        return self._rotors_port

    @staticmethod
    def _index(t: float, rate_hz: float) -> int:
        return int(round(t * rate_hz))

    def _sample_mocap(self, context, discrete_state):
        cfg = self._config
        t = context.get_time()
        x = self._state_port.Eval(context)
        z = sensor_noise(cfg.random_seed, _MOCAP, self._index(t, cfg.mocap_rate_hz), 6)
        m = MocapMeasurement(np.zeros(MOCAP_SIZE))
        m[0:3] = x[P_WB] + cfg.mocap_sigma_position * z[0:3]
        q = x[Q_WB] / np.linalg.norm(x[Q_WB])
        dtheta_B = cfg.mocap_sigma_attitude * z[3:6]
        m[3:7] = quat_multiply(q, rotation_vector_to_quat(dtheta_B))
        m.time = t
        discrete_state.get_mutable_vector(self._mocap_index).set_value(m[:])
        return EventStatus.Succeeded()

    def _sample_imu(self, context, discrete_state):
        cfg = self._config
        t = context.get_time()
        x = np.asarray(self._state_port.Eval(context), dtype=float)
        old = context.get_discrete_state(self._imu_record_index).get_value()
        t_prev = old[3]
        use_model = cfg.accel_source == "model" or not t > t_prev > -np.inf
        # v̇ does not depend on u_r in (3c): evaluate with u = 0. Also the
        # finite difference's first sample (no previous velocity). Else the
        # mean acceleration over the period, expressed in the body's
        # mid-period attitude (else a spinning body's f_B lags by ω Δt).
        a_model = (gtmr_dynamics(x, np.zeros(self._n), self._params)[V_WB] if use_model
                   else self._no_accel)
        z = sensor_noise(cfg.random_seed, _IMU, self._index(t, cfg.imu_rate_hz), 6)
        new, record = np.empty(IMU_SIZE), np.empty(8)
        _imu_sample_into(x, np.asarray(old), z, a_model, use_model, t, cfg.gyro_sigma,
                         cfg.accel_sigma, float(self._params.gravity), new, record)
        discrete_state.get_mutable_vector(self._imu_index).set_value(new)
        discrete_state.get_mutable_vector(self._imu_record_index).set_value(record)
        return EventStatus.Succeeded()

    def _sample_rotors(self, context, discrete_state):
        cfg = self._config
        t = context.get_time()
        x = self._state_port.Eval(context)
        z = sensor_noise(cfg.random_seed, _ROTORS, self._index(t, cfg.rotor_rate_hz), self._n)
        m = np.zeros(rotor_measurement_size(self._n))
        m[:-1] = x[gamma_slice(self._n)] + cfg.rotor_sigma * z
        m[-1] = t
        discrete_state.get_mutable_vector(self._rotors_index).set_value(m)
        return EventStatus.Succeeded()

