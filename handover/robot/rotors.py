"""The rotors' limits (20) as physical rotors and the OCP apply them: the
thrust-rate bounds (20b) as functions of the thrust, the rate a rotor
applies for a command, and the thrust after a held command.

Each is one compiled row kernel (handover/jit.py) behind a numpy wrapper,
shared by the plant, the robot estimator, the NMPC and the metrics; the
numbers are `GtmrParams`'s (γ_min, γ_max, γ̇_min, γ̇_max at γ_max, and
`rotor_rate_model`), built from the robot's YAML by `robot.config`.
"""

import numpy as np

from handover.jit import kernel
from handover.robot.model import GtmrParams


def rotor_rate_scale(gamma: np.ndarray, params: GtmrParams
                     ) -> tuple[np.ndarray, np.ndarray]:
    """s(γ), the thrust-rate bounds (20b) at γ over those at γ_max, and
    d(ln s)/dγ [1/N]; (..., n) each.

    "motor" (the paper's ref. [12], Bicego et al. 2020): γ = c_f ω² and the
    motor's ω̇ ∈ [ω̇_down, ω̇_up], so γ̇ = 2 c_f ω ω̇ = 2 √(c_f γ) ω̇ and the
    bounds are √(γ/γ_max) times those at γ_max. "constant": s = 1. γ is
    taken inside [γ_min, γ_max] (the plant keeps it there; a linear
    prediction may step out), where d(ln s)/dγ is 0. (Compiled: `_rate_scale`.)
    """
    rows, batch = _rotor_rows(params, gamma)
    s, dlns = np.empty_like(rows[0]), np.empty_like(rows[0])
    k = params.kernel_constants
    _rotor_rate_scale_rows(rows[0], k.rotor_limits, k.motor, s, dlns)
    return s.reshape(batch), dlns.reshape(batch)


def rotor_rate_bounds(gamma: np.ndarray, params: GtmrParams
                      ) -> tuple[np.ndarray, np.ndarray]:
    """(γ̇_min(γ), γ̇_max(γ)) [N/s], the thrust-rate bounds (20b) at thrusts γ
    (..., n): `GtmrParams.gamma_dot_min/max` times `rotor_rate_scale`."""
    rows, batch = _rotor_rows(params, gamma)
    lo, hi = np.empty_like(rows[0]), np.empty_like(rows[0])
    k = params.kernel_constants
    _rotor_rate_bounds_rows(rows[0], k.rotor_limits, k.motor, lo, hi)
    return lo.reshape(batch), hi.reshape(batch)


def held_rotor_rate_bounds(gamma: np.ndarray, dt: float, params: GtmrParams
                           ) -> tuple[np.ndarray, np.ndarray]:
    """The commands u [N/s] that meet (20b) all through a hold of dt [s] from
    thrusts γ, (lo, hi) (..., n).

    Held, u moves γ linearly, γ + u t. The bounds grow with γ (s(γ) is
    increasing), so a rising command is bound at the start, u ≤ γ̇_max(γ),
    and a falling one at the end, u ≥ γ̇_min(γ + u dt). For "motor",
    γ̇_min(γ') = L √(γ'/γ_max) with L < 0 gives u² ≤ c (γ + u dt), c = L²/γ_max,
    whose smaller root is the bound. A controller that commands inside these
    never meets the plant's clip (20b).
    """
    lo, hi = rotor_rate_bounds(gamma, params)
    if params.rotor_rate_model == "constant" or dt <= 0.0:
        return lo, hi
    rows, batch = _rotor_rows(params, gamma)
    lo = np.empty_like(rows[0])
    _held_rate_floor_rows(rows[0], float(dt), params.kernel_constants.rotor_limits, lo)
    return lo.reshape(batch), hi


@kernel
def _held_rate_floor(g, dt, g_min, g_max, rate_min):
    """`held_rotor_rate_bounds`' lower bound for one motor-model rotor at
    thrust g: the smaller root of u² = c (g' + u dt), g' = clip(g) (NaN kept)."""
    if g < g_min:
        g = g_min
    elif g > g_max:
        g = g_max
    c = rate_min * rate_min / g_max
    return 0.5 * (c * dt - np.sqrt((c * dt) * (c * dt) + 4.0 * c * g))


@kernel
def _held_rate_floor_rows(gamma, dt, limits, lo):
    for i in range(gamma.shape[0]):
        for j in range(gamma.shape[1]):
            lo[i, j] = _held_rate_floor(gamma[i, j], dt, limits[0, j], limits[1, j],
                                        limits[2, j])


def within_held_limits(u: np.ndarray, gamma: np.ndarray | None, dt: float,
                       params: GtmrParams) -> np.ndarray:
    """A command u [N/s] (n,) projected onto the bounds that hold all through
    a hold of dt [s] from thrusts γ (n,): (20b) as `held_rotor_rate_bounds`,
    and (20a), γ + u dt within [γ_min, γ_max] shrunk by 1e-6 of the range at
    each end. Where the two intervals do not meet (γ already outside, e.g. a
    bad estimate), (20b) wins. gamma None (no finite γ): the rate bounds at
    γ_min, the narrowest, and no thrust rows.

    The NMPC's last step before its command leaves (`Nmpc`); one compiled
    call, the same arithmetic as those functions'."""
    k = params.kernel_constants
    out = np.empty(params.n)
    finite = gamma is not None
    g = np.asarray(params.gamma_min if gamma is None else gamma, dtype=float)
    _within_held_limits_into(np.asarray(u, dtype=float), g, finite, float(dt), k.rotor_limits,
                             k.motor, out)
    return out


@kernel
def _within_held_limits_into(u, gamma, thrust_rows, dt, limits, motor, out):
    for j in range(u.shape[0]):
        g_min, g_max = limits[0, j], limits[1, j]
        s = _rate_scale(gamma[j], g_min, g_max, motor)
        lo, hi = limits[2, j] * s, limits[3, j] * s
        if motor and dt > 0.0:  # `held_rotor_rate_bounds`
            lo = _held_rate_floor(gamma[j], dt, g_min, g_max, limits[2, j])
        if thrust_rows:
            margin = 1e-6 * (g_max - g_min)
            lo_g = (g_min + margin - gamma[j]) / dt
            hi_g = (g_max - margin - gamma[j]) / dt
            lo2, hi2 = max(lo, lo_g), min(hi, hi_g)
            if lo2 <= hi2:
                lo, hi = lo2, hi2
        out[j] = min(max(u[j], lo), hi)


def held_thrust(gamma: np.ndarray, u: np.ndarray, dt: float, params: GtmrParams
                ) -> np.ndarray:
    """γ after a command u [N/s] held for dt [s] from thrusts γ [N], as the
    rotors apply it (eq. (2) with the limits (20), `applied_rotor_rate`),
    in closed form; (..., n).

    "constant": γ + clip(u) dt. "motor": where u is outside the bounds
    (20b), the motor is at its ω̇ bound, so ω, i.e. √γ, moves linearly:
    d√γ/dt = B / (2 √γ_max) for the bound B (γ̇_min or γ̇_max at γ_max).
    Rising, the bound grows with γ: a saturated command desaturates once
    γ̇_max(γ) = u, an unsaturated one stays so. Falling, the bound shrinks:
    an unsaturated command saturates once γ̇_min(γ) = u, a saturated one
    stays so. Monotone in time, so (20a) is a clamp of the end value.
    """
    rows, batch = _rotor_rows(params, gamma, u)
    out = np.empty_like(rows[0])
    k = params.kernel_constants
    _held_thrust_rows(rows[0], rows[1], float(dt), k.rotor_limits, k.motor, out)
    return out.reshape(batch)


def applied_rotor_rate(gamma: np.ndarray, u: np.ndarray, params: GtmrParams) -> np.ndarray:
    """The thrust rate physical rotors apply for the command u = γ̇ at thrusts γ
    [N/s]: u inside [γ̇_min(γ), γ̇_max(γ)] (20b, `rotor_rate_bounds`), and none
    that pushes γ past [γ_min, γ_max] (20a); (..., n)."""
    rows, batch = _rotor_rows(params, gamma, u)
    out = np.empty_like(rows[0])
    k = params.kernel_constants
    _applied_rotor_rate_rows(rows[0], rows[1], k.rotor_limits, k.motor, out)
    return out.reshape(batch)


def _rotor_rows(params: GtmrParams, *arrays):
    """The arrays (..., n) broadcast to one shape, as contiguous (-1, n) rows;
    and that shape."""
    arrays = [np.asarray(a, dtype=float) for a in arrays]
    n = params.n
    if all(a.shape == (n,) for a in arrays):  # one state: the plant's, the estimator's
        return [a.reshape(1, n) for a in arrays], (n,)
    shape = np.broadcast_shapes(*(a.shape for a in arrays), (n,))
    rows = [np.ascontiguousarray(np.broadcast_to(a, shape)).reshape(-1, params.n)
            for a in arrays]
    return rows, shape


@kernel
def _rate_scale(g, g_min, g_max, motor):
    """s(γ) of `rotor_rate_scale` for one rotor."""
    if not motor:
        return 1.0
    return np.sqrt(min(max(g, g_min), g_max) / g_max)


@kernel
def rate_scale_log_slope(g, g_min, g_max, motor):
    """(s(γ), d(ln s)/dγ) of `rotor_rate_scale` for one rotor (for kernels)."""
    return (_rate_scale(g, g_min, g_max, motor),
            0.5 / g if motor and g_min < g < g_max else 0.0)


@kernel
def _rotor_rate_scale_rows(gamma, limits, motor, s, dlns):
    for i in range(gamma.shape[0]):
        for j in range(gamma.shape[1]):
            s[i, j], dlns[i, j] = rate_scale_log_slope(gamma[i, j], limits[0, j], limits[1, j],
                                                       motor)


@kernel
def _rotor_rate_bounds_rows(gamma, limits, motor, lo, hi):
    for i in range(gamma.shape[0]):
        for j in range(gamma.shape[1]):
            s = _rate_scale(gamma[i, j], limits[0, j], limits[1, j], motor)
            lo[i, j] = limits[2, j] * s
            hi[i, j] = limits[3, j] * s


@kernel
def _applied_rotor_rate_rows(gamma, u, limits, motor, out):
    for i in range(gamma.shape[0]):
        for j in range(gamma.shape[1]):
            g = gamma[i, j]
            s = _rate_scale(g, limits[0, j], limits[1, j], motor)
            rate = min(max(u[i, j], limits[2, j] * s), limits[3, j] * s)
            if (g >= limits[1, j] and rate > 0.0) or (g <= limits[0, j] and rate < 0.0):
                rate = 0.0
            out[i, j] = rate


@kernel
def _held_thrust_rows(gamma, u, dt, limits, motor, out):
    for i in range(gamma.shape[0]):
        for j in range(gamma.shape[1]):
            g_min, g_max, d_min, d_max = limits[0, j], limits[1, j], limits[2, j], limits[3, j]
            g0 = min(max(gamma[i, j], g_min), g_max)
            c = u[i, j]
            if not motor:
                g = g0 + min(max(c, d_min), d_max) * dt
            else:
                root_max = np.sqrt(g_max)
                up, down = d_max / (2.0 * root_max), d_min / (2.0 * root_max)
                r0 = np.sqrt(g0)
                if c >= 0.0:
                    # Saturated until √γ = c / (2 up), where γ̇_max(γ) = c; linear after.
                    r_free = c / (2.0 * up)
                    t_sat = (r_free - r0) / up if r_free > r0 else 0.0
                    if dt <= t_sat:
                        g = (r0 + up * dt) ** 2
                    else:
                        g = max(r0, r_free) ** 2 + c * (dt - t_sat)
                else:
                    # Linear until √γ = c / (2 down), where γ̇_min(γ) = c; saturated after.
                    r_sat = c / (2.0 * down)
                    t_free = (g0 - r_sat ** 2) / -c if r_sat <= r0 else 0.0
                    if dt <= t_free:
                        g = g0 + c * dt
                    else:
                        g = max(min(r0, r_sat) + down * (dt - t_free), 0.0) ** 2
            out[i, j] = min(max(g, g_min), g_max)
