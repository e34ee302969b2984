"""GtmrPlant: the multi-rotor of Sec. II-A as a Drake system with continuous state.

The dynamics are `robot.model.gtmr_dynamics` (eqs. (2), (3a)–(3c)); this module
only adds what makes the rotors physical and the system wiring.

Physical rotors (controllers must not rely on this; they respect (20) themselves):
- the thrust rate applied is the command clipped to [γ̇_min, γ̇_max], and zero
  for a rotor at a thrust bound whose command pushes out of [γ_min, γ_max];
  the thrust that acts is γ clipped to [γ_min, γ_max];
- a periodic unrestricted update (every `saturation_period`) projects γ back
  into its bounds and q_WB back onto the unit sphere (integration error only),
  and counts the rotors whose command it had to change: the `rotor_saturation`
  output is [count_low, count_high, worst_excess]:
    count_low  — rotor-samples in which the applied rate was above the command
                 (the command asked for less than γ_min, or a faster decrease
                 than γ̇_min allows);
    count_high — rotor-samples in which the applied rate was below the command
                 (more than γ_max, or faster than γ̇_max);
    worst_excess — the largest |commanded − applied| rate seen so far [N/s].
  A count times `saturation_period` is the rotor-time spent saturated [s].
"""

import logging
import math

import numpy as np
from pydrake.systems.framework import BasicVector, EventStatus, LeafSystem

from handover.jit import kernel
from handover.robot.model import (NO_WRENCH, P_WB, Q_WB, GtmrParams, gamma_slice,
                                  gtmr_dynamics_rows, hover_state, robot_state_view)
from handover.robot.rotors import _applied_rotor_rate_rows, applied_rotor_rate

logger = logging.getLogger(__name__)

SATURATION_NAMES = ["count_low", "count_high", "worst_excess"]
# A command is "clamped" when it differs from the applied rate by more than this [N/s]:
# round-off only, so a command sitting exactly on a limit is not counted.
_CLAMP_TOLERANCE = 1e-9
_NO_OBJECT_WRENCH = (np.zeros(3), np.zeros(3))  # (^O f_O, ^O τ_O) of a held object


class GtmrPlant(LeafSystem):
    """The GTMR, state (1) = [p_WB, q_WB, v_WB, w_BB, γ], input u_r = γ̇, eq. (2).

    .. pydrake_system::

        name: GtmrPlant
        input_ports:
        - u_r
        - object_wrench (optional)
        - object_grasped (optional)
        output_ports:
        - state
        - pose
        - rotor_saturation

    - `u_r` (n): the commanded thrust rates γ̇ [N/s].
    - `object_wrench` (6): [^O f_O, ^O τ_O], the force [N] and moment [N m] on
      the carried object, in O, weight included (3c). Not connected: the
      object's weight acts at its mount, unless `object_grasped` says another
      holds it.
    - `object_grasped` (1): 1 when someone else holds the object (its weight
      leaves the robot: no wrench from O), else 0; not connected: 0. The
      person's hand says so (`human.transfer.ObjectTransfer`'s `grasped`):
      a flag of its discrete state, so Drake caches it between the hand's
      updates, where a wrench in O would be computed again at each
      derivative (it turns with the robot).
    - `state` (13 + n): the continuous state (1); names in `robot.model.robot_state_names`.
    - `pose` (7): [q_WB (unit, w first), p_WB], the generalized positions of a
      free body, as `robot.config.AddGtmrVisual`'s pose system takes them.
    - `rotor_saturation` (3): [count_low, count_high, worst_excess], see the module doc.

    The default state is a level hover at the origin (`robot.model.hover_state`).

    Args:
        params: the robot (`robot.config.RobotConfig.params()`).
        saturation_period: period of the projection and counting update [s];
            0 disables it (and the projection).
        physical_limits: False applies u_r and γ as they are (for tests of the
            bare model); True keeps γ inside its bounds as described above.
    """

    def __init__(self, params: GtmrParams, *, saturation_period: float = 0.01,
                 physical_limits: bool = True):
        super().__init__()
        if saturation_period < 0.0:
            raise ValueError(f"saturation_period = {saturation_period} must be >= 0 [s]")
        self._params = params
        self._physical_limits = physical_limits
        n = params.n
        self._n = n
        self._state_index = self.DeclareContinuousState(BasicVector(hover_state(params)))
        self._saturation_index = self.DeclareDiscreteState(len(SATURATION_NAMES))
        self._u_port = self.DeclareVectorInputPort("u_r", n)
        self._wrench_port = self.DeclareVectorInputPort("object_wrench", 6)
        self._grasped_port = self.DeclareVectorInputPort("object_grasped", 1)
        self._state_port = self.DeclareStateOutputPort("state", self._state_index)
        self._pose_port = self.DeclareVectorOutputPort(
            "pose", 7, self._calc_pose, prerequisites_of_calc={self.xc_ticket()})
        self._saturation_port = self.DeclareStateOutputPort(
            "rotor_saturation", self._saturation_index)
        if saturation_period > 0.0:
            self.DeclarePeriodicUnrestrictedUpdateEvent(
                period_sec=saturation_period, offset_sec=0.0, update=self._project_and_count)

    # Accessors.
    @property
    def params(self) -> GtmrParams:
        return self._params

    @property
    def StateView(self):
        """The `namedview` class of the state (x.p_WB_x, …, x.gamma_0)."""
        return robot_state_view(self._n)

    def get_u_r_input_port(self):
        return self._u_port

    def get_object_grasped_input_port(self):
        return self._grasped_port

    def get_object_wrench_input_port(self):
        return self._wrench_port

    def get_state_output_port(self):
        return self._state_port

    def get_pose_output_port(self):
        return self._pose_port

    def get_rotor_saturation_output_port(self):
        return self._saturation_port

    def get_state(self, context) -> np.ndarray:
        """The state (1) in `context` (a copy)."""
        return context.get_continuous_state_vector().CopyToVector()

    def set_state(self, context, x) -> None:
        """Sets the state (1) in `context`."""
        context.SetContinuousState(np.asarray(x, dtype=float))

    # The physics.
    def applied_rate(self, gamma: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The thrust rate the rotors apply for command u at thrusts γ [N/s]."""
        if not self._physical_limits:
            return u
        return applied_rotor_rate(gamma, u, self._params)

    def _object_wrench(self, context):
        if self._wrench_port.HasValue(context):
            wrench = self._wrench_port.Eval(context)
            return wrench[:3], wrench[3:]
        if self._grasped_port.HasValue(context) and self._grasped_port.Eval(context)[0] > 0.5:
            return _NO_OBJECT_WRENCH
        return None, None  # the object's weight, in gtmr_dynamics

    def DoCalcTimeDerivatives(self, context, derivatives):
        # One compiled call, `_plant_derivative_into`: the integrator asks for
        # ~1,000 derivatives per simulated second.
        x = context.get_continuous_state_vector().CopyToVector()
        u = np.asarray(self._u_port.Eval(context), dtype=float)
        f_O_O, tau_O_O = self._object_wrench(context)
        weight = f_O_O is None
        p, k = self._params, self._params.kernel_constants
        xdot = np.empty_like(x)
        _plant_derivative_into(
            x, u, self._physical_limits, weight,
            NO_WRENCH if weight else np.asarray(f_O_O, dtype=float).reshape(1, 3),
            NO_WRENCH if tau_O_O is None else np.asarray(tau_O_O, dtype=float).reshape(1, 3),
            p.mass, p.gravity, k.J, k.J_inv, k.G_f, k.G_tau, k.weight_W, k.R_BO, k.p_BO,
            k.rotor_limits, k.motor, xdot)
        derivatives.get_mutable_vector().SetFromVector(xdot)

    def _calc_pose(self, context, output):
        x = context.get_continuous_state_vector().CopyToVector()
        q = x[Q_WB]
        output.SetFromVector(np.concatenate([q / np.linalg.norm(q), x[P_WB]]))

    def _project_and_count(self, context, state):
        x = context.get_continuous_state_vector().CopyToVector()
        u = self._u_port.Eval(context)
        G = gamma_slice(self._n)  # a view: the kernel clips x's γ in place
        counts = context.get_discrete_state(self._saturation_index).CopyToVector()
        if self._physical_limits:
            k = self._params.kernel_constants
            _count_and_clip_into(x[G], np.asarray(u, dtype=float), k.rotor_limits, k.motor,
                                 _CLAMP_TOLERANCE, counts)
        # Integration error only: (3b) keeps |q| = 1 exactly in continuous time.
        # Plain division (no sign flip), so q stays continuous in time.
        x[Q_WB] /= np.linalg.norm(x[Q_WB])
        state.get_mutable_continuous_state().SetFromVector(x)
        state.get_mutable_discrete_state(self._saturation_index).SetFromVector(counts)
        return EventStatus.Succeeded()


@kernel
def _plant_derivative_into(x, u, physical_limits, weight, f_O_O, tau_O_O, mass, gravity,
                           J, J_inv, G_f, G_tau, weight_W, R_BO, p_BO, rotor_limits, motor,
                           xdot):
    """The plant's ẋ of state x at command u into xdot: with
    `physical_limits`, the rotors apply `applied_rotor_rate` of the thrusts
    as integrated and the dynamics see them within [γ_min, γ_max] (20a);
    then `gtmr_dynamics` (2), (3). The same row kernels as those functions."""
    n = u.shape[0]
    nx = x.shape[0]
    gamma = x[nx - n:].copy().reshape(1, n)
    rate = np.empty((1, n))
    if physical_limits:
        _applied_rotor_rate_rows(gamma, u.reshape(1, n), rotor_limits, motor, rate)
        x = x.copy()
        for j in range(n):  # np.clip(γ, γ_min, γ_max), NaN kept
            x[nx - n + j] = _clipped_thrust(gamma[0, j], rotor_limits, j)
    else:
        rate[0, :] = u
    gtmr_dynamics_rows(x.reshape(1, nx), rate, weight, f_O_O, tau_O_O, mass, gravity, J,
                       J_inv, G_f, G_tau, weight_W, R_BO, p_BO, xdot.reshape(1, nx))


@kernel
def _count_and_clip_into(gamma, u, rotor_limits, motor, tolerance, counts):
    """`GtmrPlant`'s saturation count and γ projection, compiled: the excess
    e = u − `applied_rotor_rate`(γ, u) counted into counts (below −tolerance,
    above tolerance, the largest |e| so far; a NaN |e| leaves the largest
    as it is), then γ clipped to [γ_min, γ_max] in place (NaN kept)."""
    n = u.shape[0]
    rate = np.empty((1, n))
    _applied_rotor_rate_rows(gamma.copy().reshape(1, n), u.copy().reshape(1, n),
                             rotor_limits, motor, rate)
    largest = 0.0
    for j in range(n):
        e = u[j] - rate[0, j]
        if e < -tolerance:
            counts[0] += 1.0
        if e > tolerance:
            counts[1] += 1.0
        a = abs(e)
        if a > largest or math.isnan(a):  # np.max: NaN wins
            largest = a
    if largest > counts[2]:
        counts[2] = largest
    for j in range(n):
        gamma[j] = _clipped_thrust(gamma[j], rotor_limits, j)


@kernel
def _clipped_thrust(g, rotor_limits, j):
    """Rotor j's thrust g clipped to [γ_min, γ_max] (20a), as np.clip (NaN kept)."""
    if g < rotor_limits[0, j]:
        g = rotor_limits[0, j]
    if g > rotor_limits[1, j]:
        g = rotor_limits[1, j]
    return g
