"""HumanFilter: a Kalman filter on the human's constant-velocity model (Sec. IV-B).

The filter state is x = [p_WHt (3), ψ (1), v_WHt (3), Ω (1)] = [x_h, u_h], the
human state (4) and its input (5). The model is (5) with u_h held constant
between samples, driven by white acceleration (a random walk on u_h): the
standard "white-noise acceleration" model (Bar-Shalom, Li, Kirubarajan,
*Estimation with Applications to Tracking and Navigation*, 2001, Sec. 6.2.2).

ψ is kept unwrapped (continuous across ±π): only the yaw innovation is
wrapped, so the NMPC's prediction ψ + Ω t never jumps by 2π.

Measurements come from the `ArucoHumanEstimator` as a `HumanMeasurement`
vector (layout below), stamped with the capture time, so a measurement held on
the port for several filter ticks is used once.
"""

import dataclasses
import logging
import math

import numpy as np
from pydrake.common.containers import namedview
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from handover.config import require, validate_tree
from handover.jit import all_finite
from handover.rotations import wrap_angle

logger = logging.getLogger(__name__)

#: The measurement vector the filter reads (the ArUco estimator's output).
#: p_WHt (m), psi (rad), valid (1 or 0), n_markers (count), time (s, capture),
#: the measurement's own standard deviations (m, rad; 0 = unknown: the
#: filter's configured values apply, and they are a floor in any case), and
#: an alternative [p_WHt, ψ] explaining the image about as well (alt_valid =
#: 1): the filter uses whichever of the two agrees with its prediction.
HumanMeasurement = namedview(
    "HumanMeasurement", ["p_WHt_x", "p_WHt_y", "p_WHt_z", "psi", "valid",
                         "n_markers", "time", "sigma_position", "sigma_yaw",
                         "alt_valid", "alt_p_WHt_x", "alt_p_WHt_y", "alt_p_WHt_z",
                         "alt_psi"])
MEASUREMENT_SIZE = len(HumanMeasurement._fields)

#: The `status` output: initialized (0/1); time since the last accepted
#: measurement (s, +inf before the first); consecutive and total rejected
#: measurements (gated out); the last normalized innovation squared (NIS);
#: the horizontal drift of the p_WHt estimate since the last accepted
#: measurement (m), and the horizontal velocity estimated right after it
#: (m/s): where a person who walked on, or stopped, may be relative to a
#: coasting estimate (`control.weights.guard_inflation`). Zero before the first.
HumanFilterStatus = namedview(
    "HumanFilterStatus", ["initialized", "time_since_measurement",
                          "consecutive_rejections", "total_rejections", "last_nis",
                          "drift_x", "drift_y", "v_seen_x", "v_seen_y"])

STATE_SIZE = 8  # [p (3), ψ, v (3), Ω]
P_SLICE = slice(0, 3)
PSI_INDEX = 3
V_SLICE = slice(4, 7)
OMEGA_INDEX = 7

# The measurement picks [p, ψ] out of the filter state.
_H = np.hstack([np.eye(4), np.zeros((4, 4))])


@dataclasses.dataclass
class HumanFilterConfig:
    """Configuration of the `HumanFilter`.

    Noise densities follow the white-noise acceleration model: the
    acceleration's power spectral density q, so that over dt the velocity
    variance grows by q dt.
    """

    #: Filter update rate (Hz); 60 Hz = the camera rate (Sec. IV-B).
    rate_hz: float = 60.0
    #: Horizontal acceleration PSD (m²/s³). A walking person changes speed by
    #: ~1 m/s within ~1–2 s (q ≈ 0.5–1); smaller q, smoother u_h, more lag.
    accel_psd_xy: float = 0.5
    #: Vertical acceleration PSD (m²/s³); the trunk height barely changes.
    accel_psd_z: float = 0.05
    #: Yaw angular-acceleration PSD (rad²/s³); with 0.03 rad yaw noise, 1.0
    #: gives a yaw rate noisy by ~0.2 rad/s, 0.1 by ~0.08 rad/s (the rate
    #: feeds the NMPC's prediction of ψ over its horizon: smooth matters).
    yaw_accel_psd: float = 0.1
    #: Measurement standard deviation of each p_WHt coordinate (m); the ArUco
    #: estimate's error at 1–4 m (tests/perception/test_aruco.py: ≤ 3–6 cm).
    #: A floor: a measurement reporting a larger sigma_position uses that.
    sigma_position: float = 0.02
    #: Measurement standard deviation of ψ (rad), ≈ 1.7°; a floor, as above
    #: (a frontal far marker reports a large σ_ψ).
    sigma_yaw: float = 0.03
    #: Gate: a measurement whose normalized innovation squared νᵀS⁻¹ν exceeds
    #: this is rejected. 18.47 is the chi-square 99.9% quantile with 4 DOF.
    gate_chi2: float = 18.47
    #: Initial velocity standard deviation at a (re)start (m/s): a brisk walk.
    initial_sigma_velocity: float = 1.5
    #: Initial yaw-rate standard deviation at a (re)start (rad/s).
    initial_sigma_yaw_rate: float = 1.0
    #: Restart from the next measurement when none was accepted for this
    #: long (s): the prediction is then worthless.
    reset_after_s: float = 3.0
    #: Coasting: once no measurement was accepted for this long (s), the
    #: velocity estimate decays with time constant `coast_velocity_tau_s`, so a
    #: person lost from view is predicted to stop (within v τ) rather than to
    #: walk on forever at the last velocity.
    coast_after_s: float = 0.5
    coast_velocity_tau_s: float = 1.0
    #: The yaw rate coasts sooner and faster: once no measurement was accepted
    #: for `coast_yaw_after_s` (s) it decays with `coast_yaw_rate_tau_s` (s).
    #: A person's turn lasts under a second; extrapolated for longer, it spins
    #: the estimated trunk frame, and a robot holding its pose in that frame
    #: (WAIT) orbits the stale position, possibly into the path of a person
    #: it cannot see; coasting, the yaw estimate drifts by at most
    #: Ω (after + τ) ≈ 0.2 rad at 0.6 rad/s.
    coast_yaw_after_s: float = 0.1
    coast_yaw_rate_tau_s: float = 0.25
    #: Restart from the next measurement after this many consecutive gated
    #: measurements: the measurements agree with each other, not the filter.
    reset_after_rejections: int = 15

    def validate(self):
        for name in ("rate_hz", "accel_psd_xy", "accel_psd_z", "yaw_accel_psd",
                     "sigma_position", "sigma_yaw", "gate_chi2",
                     "initial_sigma_velocity", "initial_sigma_yaw_rate",
                     "reset_after_s", "coast_after_s", "coast_velocity_tau_s",
                     "coast_yaw_after_s", "coast_yaw_rate_tau_s"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, name, value,
                    "a finite number > 0")
        require(int(self.reset_after_rejections) == self.reset_after_rejections
                and self.reset_after_rejections >= 1, "reset_after_rejections",
                self.reset_after_rejections, "an integer ≥ 1")


def cv_transition(dt: float) -> np.ndarray:
    """F(dt): the constant-velocity model (5) integrated over dt with u_h constant.

    x_h(t + dt) = x_h(t) + dt u_h, u_h(t + dt) = u_h(t); x = [x_h, u_h] (8).
    """
    F = np.eye(STATE_SIZE)
    F[0:4, 4:8] = dt * np.eye(4)
    return F


def cv_process_noise(dt: float, config: HumanFilterConfig) -> np.ndarray:
    """Q(dt) of the white-noise acceleration model on (5), x = [x_h, u_h] (8).

    For each coordinate with PSD q: Q = q [[dt³/3, dt²/2], [dt²/2, dt]].
    """
    q = np.array([config.accel_psd_xy, config.accel_psd_xy, config.accel_psd_z,
                  config.yaw_accel_psd])
    Q = np.zeros((STATE_SIZE, STATE_SIZE))
    Q[0:4, 0:4] = np.diag(q * dt**3 / 3.0)
    Q[0:4, 4:8] = np.diag(q * dt**2 / 2.0)
    Q[4:8, 0:4] = Q[0:4, 4:8]
    Q[4:8, 4:8] = np.diag(q * dt)
    return Q


def measurement_covariance(config: HumanFilterConfig, sigma_position: float = 0.0,
                           sigma_yaw: float = 0.0) -> np.ndarray:
    """R of the [p_WHt, ψ] measurement (4x4): the configured standard
    deviations, or the measurement's own where larger."""
    s_p = max(config.sigma_position, sigma_position if np.isfinite(sigma_position) else 0.0)
    s_y = max(config.sigma_yaw, sigma_yaw if np.isfinite(sigma_yaw) else 0.0)
    return np.diag([s_p**2] * 3 + [s_y**2])


def kf_predict(x: np.ndarray, P: np.ndarray, dt: float,
               config: HumanFilterConfig) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman prediction of (x, P) over dt ≥ 0 on the model (5)."""
    if dt <= 0.0:
        return x.copy(), P.copy()
    F = cv_transition(dt)
    return F @ x, F @ P @ F.T + cv_process_noise(dt, config)


def kf_innovation(x: np.ndarray, P: np.ndarray, z: np.ndarray,
                  R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """ν = z - Hx with the yaw part wrapped, and S = H P Hᵀ + R."""
    nu = z - _H @ x
    nu[3] = wrap_angle(nu[3])
    return nu, _H @ P @ _H.T + R


def kf_update(x: np.ndarray, P: np.ndarray, nu: np.ndarray,
              S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The Kalman correction with innovation ν and its covariance S (Joseph form)."""
    K = np.linalg.solve(S, _H @ P).T  # P Hᵀ S⁻¹ (S, P symmetric)
    x = x + K @ nu
    I_KH = np.eye(STATE_SIZE) - K @ _H
    R = S - _H @ P @ _H.T
    P = I_KH @ P @ I_KH.T + K @ R @ K.T
    return x, 0.5 * (P + P.T)


def kf_initial_covariance(config: HumanFilterConfig) -> np.ndarray:
    """P at a (re)start: the measurement's variance, a walker's velocity spread."""
    return np.diag([config.sigma_position**2] * 3 + [config.sigma_yaw**2]
                   + [config.initial_sigma_velocity**2] * 2
                   + [(0.1 * config.initial_sigma_velocity)**2]
                   + [config.initial_sigma_yaw_rate**2])


# Layout of the discrete state: filter mean and covariance, then bookkeeping.
_X = slice(0, STATE_SIZE)
_P = slice(STATE_SIZE, STATE_SIZE + STATE_SIZE**2)
_BOOK = STATE_SIZE + STATE_SIZE**2
_Book = namedview("_Book", ["t_state", "t_last_accepted", "t_last_stamp",
                            "initialized", "consecutive_rejections",
                            "total_rejections", "last_nis",
                            "p_seen_x", "p_seen_y", "v_seen_x", "v_seen_y"])
_DISCRETE_SIZE = _BOOK + len(_Book._fields)


def _remember_seen(book, x: np.ndarray):
    """Keeps the horizontal position and velocity right after an accepted
    measurement, from which the status tells how far a coasting estimate drifted."""
    book.p_seen_x, book.p_seen_y = x[0], x[1]
    book.v_seen_x, book.v_seen_y = x[4], x[5]


class HumanFilter(LeafSystem):
    """Kalman filter estimating x_h = [p_WHt, ψ] and u_h = [v_WHt, Ω] (Sec. IV-B).

    Every 1/rate_hz it predicts to the current time on (5) and, when a new
    measurement arrived (valid and stamped later than the last one used),
    gates it by its normalized innovation squared and corrects. Outputs are
    the estimate extrapolated to the output's time (so they are exact between
    ticks, too). Before the first measurement `x_h`, `u_h` are zero and
    `status.initialized` is 0. A restart (from the measurement, with zero
    velocity) happens on the first measurement, after `reset_after_s` without
    an accepted measurement, or after `reset_after_rejections` gated ones.

    .. pydrake_system::

        name: HumanFilter
        input_ports:
        - measurement
        output_ports:
        - x_h
        - u_h
        - covariance
        - status
        - received_measurement

    - measurement (14): a `HumanMeasurement` [p_WHt (3), ψ, valid, n_markers,
      time, sigma_position, sigma_yaw, alt_valid, alt p_WHt (3), alt ψ].
    - x_h (4): [p_WHt (m), ψ (rad, unwrapped)].
    - u_h (4): [v_WHt (m/s), Ω (rad/s)].
    - covariance (64): the 8x8 covariance of [x_h, u_h], row-major.
    - status (9): a `HumanFilterStatus`.
    - received_measurement (14): the measurement read at the last tick (its
      `time` says which frame; "none yet" before the first), kept in the
      state: what a log of the camera records without making the camera's
      measurer hurry.

    Args:
        config: the `HumanFilterConfig` (validated here).
    """

    def __init__(self, config: HumanFilterConfig | None = None):
        super().__init__()
        self._config = config if config is not None else HumanFilterConfig()
        validate_tree(self._config)
        self._period = 1.0 / self._config.rate_hz
        self._last_prediction = None  # ((time, state bytes), (x, P, book)): _predicted
        self._measurement_port = self.DeclareVectorInputPort(
            "measurement", MEASUREMENT_SIZE)
        initial = np.zeros(_DISCRETE_SIZE)
        initial[_P] = kf_initial_covariance(self._config).ravel()
        book = _Book(initial[_BOOK:])
        book.t_last_accepted = -np.inf
        book.t_last_stamp = -np.inf
        self._state_index = self.DeclareDiscreteState(initial)
        none_yet = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
        none_yet.time = -np.inf
        self._received_index = self.DeclareDiscreteState(none_yet[:])
        self.DeclarePeriodicDiscreteUpdateEvent(
            period_sec=self._period, offset_sec=0.0, update=self._update)
        self._x_h_port = self.DeclareVectorOutputPort(
            "x_h", 4, self._calc_x_h, prerequisites_of_calc={self.xd_ticket()})
        self._u_h_port = self.DeclareVectorOutputPort(
            "u_h", 4, self._calc_u_h, prerequisites_of_calc={self.xd_ticket()})
        self._covariance_port = self.DeclareVectorOutputPort(
            "covariance", STATE_SIZE**2, self._calc_covariance,
            prerequisites_of_calc={self.xd_ticket()})
        self._status_port = self.DeclareVectorOutputPort(
            "status", len(HumanFilterStatus._fields), self._calc_status,
            prerequisites_of_calc={self.xd_ticket()})
        self._received_port = self.DeclareStateOutputPort(
            "received_measurement", self._received_index)

    @property
    def config(self) -> HumanFilterConfig:
        return self._config

    def get_measurement_input_port(self):
        return self._measurement_port

    def get_x_h_output_port(self):
        return self._x_h_port

    def get_u_h_output_port(self):
        return self._u_h_port

    def get_covariance_output_port(self):
        return self._covariance_port

    def get_status_output_port(self):
        return self._status_port

    def get_received_measurement_output_port(self):
        return self._received_port

    # -- update ---------------------------------------------------------------
    def _restart(self, z: np.ndarray, t: float):
        x = np.zeros(STATE_SIZE)
        x[0:4] = z
        return x, kf_initial_covariance(self._config)

    def _update(self, context, discrete_state):
        cfg = self._config
        t = context.get_time()
        s = np.array(context.get_discrete_state(self._state_index).get_value())
        x, P = s[_X].copy(), s[_P].reshape(STATE_SIZE, STATE_SIZE).copy()
        book = _Book(s[_BOOK:])

        m = None
        if self._measurement_port.HasValue(context):
            m = HumanMeasurement(self._measurement_port.Eval(context))
            discrete_state.get_mutable_vector(self._received_index).set_value(m[:])
        fresh = (m is not None and m.valid > 0.5 and m.time > book.t_last_stamp
                 and all_finite(np.asarray(m[:4], dtype=float)))
        if fresh:
            book.t_last_stamp = m.time
            # Apply the measurement at its capture time when it is not older
            # than the filter's state, else (out of sequence) at the state's time.
            t_meas = min(max(m.time, book.t_state), t)
            z = np.array(m[:4], dtype=float)
            stale = (t_meas - book.t_last_accepted > cfg.reset_after_s)
            too_many = book.consecutive_rejections >= cfg.reset_after_rejections
            if not book.initialized or stale or too_many:
                if book.initialized:
                    logger.warning(
                        "HumanFilter restart at t=%.3f s (%s)", t,
                        "no measurement for %.2f s" % (t_meas - book.t_last_accepted)
                        if stale else
                        "%d consecutive rejections" % book.consecutive_rejections)
                if book.initialized:
                    # Keep ψ continuous across a restart: unwrap to the old ψ.
                    z[3] = x[PSI_INDEX] + wrap_angle(z[3] - x[PSI_INDEX])
                x, P = self._restart(z, t_meas)
                book.initialized = 1.0
                book.t_last_accepted = t_meas
                book.consecutive_rejections = 0
                book.last_nis = 0.0
                _remember_seen(book, x)
            else:
                x, P = kf_predict(x, P, t_meas - book.t_state, cfg)
                R = measurement_covariance(cfg, m.sigma_position, m.sigma_yaw)
                nu, S = kf_innovation(x, P, z, R)
                nis = float(nu @ np.linalg.solve(S, nu))
                alt = np.array(m[-4:], dtype=float)
                if m.alt_valid > 0.5 and np.all(np.isfinite(alt)):
                    # The runner-up hypothesis: take it if it fits the
                    # prediction better (nearest-neighbour association).
                    nu_alt, S_alt = kf_innovation(x, P, alt, R)
                    nis_alt = float(nu_alt @ np.linalg.solve(S_alt, nu_alt))
                    if nis_alt < nis:
                        nu, S, nis = nu_alt, S_alt, nis_alt
                book.last_nis = nis
                if nis <= cfg.gate_chi2:
                    x, P = kf_update(x, P, nu, S)
                    book.t_last_accepted = t_meas
                    book.consecutive_rejections = 0
                    _remember_seen(book, x)
                else:
                    book.consecutive_rejections += 1
                    book.total_rejections += 1
                    logger.debug("HumanFilter gated a measurement at t=%.3f s "
                                 "(NIS %.1f > %.1f)", t, nis, cfg.gate_chi2)
            book.t_state = t_meas
        if book.initialized:
            dt = t - book.t_state
            x, P = kf_predict(x, P, dt, cfg)
            unseen = t - book.t_last_accepted
            if unseen > cfg.coast_after_s:
                x[V_SLICE] *= math.exp(-dt / cfg.coast_velocity_tau_s)
            if unseen > cfg.coast_yaw_after_s:
                x[OMEGA_INDEX] *= math.exp(-dt / cfg.coast_yaw_rate_tau_s)
        book.t_state = t
        s[_X] = x
        s[_P] = P.ravel()
        discrete_state.get_mutable_vector(self._state_index).set_value(s)
        return EventStatus.Succeeded()

    # -- outputs --------------------------------------------------------------
    def _predicted(self, context):
        """(x, P, book) extrapolated from the state's time to the context's
        (read-only: four outputs read the one prediction, kept for the last
        state and time)."""
        s = context.get_discrete_state(self._state_index).get_value()
        key = (context.get_time(), s.tobytes())
        if self._last_prediction is not None and self._last_prediction[0] == key:
            return self._last_prediction[1]
        x, P = s[_X].copy(), s[_P].reshape(STATE_SIZE, STATE_SIZE).copy()
        book = _Book(s[_BOOK:].copy())
        if book.initialized:
            x, P = kf_predict(x, P, context.get_time() - book.t_state, self._config)
        x.flags.writeable = P.flags.writeable = False
        self._last_prediction = (key, (x, P, book))
        return x, P, book

    def _calc_x_h(self, context, output: BasicVector):
        x, _, _ = self._predicted(context)
        output.SetFromVector(x[0:4])

    def _calc_u_h(self, context, output: BasicVector):
        x, _, _ = self._predicted(context)
        output.SetFromVector(x[4:8])

    def _calc_covariance(self, context, output: BasicVector):
        _, P, _ = self._predicted(context)
        output.SetFromVector(P.ravel())

    def _calc_status(self, context, output: BasicVector):
        x, _, book = self._predicted(context)
        status = HumanFilterStatus(np.zeros(len(HumanFilterStatus._fields)))
        status.initialized = book.initialized
        status.time_since_measurement = (
            context.get_time() - book.t_last_accepted if book.initialized
            else np.inf)
        status.consecutive_rejections = book.consecutive_rejections
        status.total_rejections = book.total_rejections
        status.last_nis = book.last_nis
        if book.initialized:
            status.drift_x = x[0] - book.p_seen_x
            status.drift_y = x[1] - book.p_seen_y
            status.v_seen_x, status.v_seen_y = book.v_seen_x, book.v_seen_y
        output.SetFromVector(status[:])
