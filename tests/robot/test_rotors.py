"""The rotors' limits (20), handover/robot/rotors.py: (20b) from the motor
model γ = c_f ω² with ω̇ bounded (ref. [12]), against hand computations,
finite differences and integration."""

import dataclasses
import unittest

import numpy as np

from handover.robot import rotors
from handover.robot.config import load_robot


def _constant_params():
    """The shipped quadrotor's body with constant rate bounds (±60 N/s), 0-8 N."""
    return dataclasses.replace(load_robot("quadrotor").params(), gamma_min=np.zeros(4),
                               gamma_max=np.full(4, 8.0), gamma_dot_min=np.full(4, -60.0),
                               gamma_dot_max=np.full(4, 60.0), rotor_rate_model="constant")


def _motor_params(**changes):
    """The quadrotor with the motor model: c_f = 1e-5 N/(rad/s)²,
    ω in [150, 900] rad/s, ω̇ in [-3000, 5000] rad/s² (spin-down slower)."""
    c_f, w_min, w_max = 1e-5, 150.0, 900.0
    fields = dict(gamma_min=np.full(4, c_f * w_min ** 2), gamma_max=np.full(4, c_f * w_max ** 2),
                  gamma_dot_min=np.full(4, 2 * c_f * w_max * -3000.0),
                  gamma_dot_max=np.full(4, 2 * c_f * w_max * 5000.0),
                  rotor_rate_model="motor")
    fields.update(changes)
    return dataclasses.replace(_constant_params(), **fields)


def _integrate_thrust(gamma, u, dt, params, steps=20000):
    """γ under the held command u by RK4 on γ̇ = applied_rotor_rate(γ, u)."""
    h = dt / steps
    f = lambda g: rotors.applied_rotor_rate(g, u, params)  # noqa: E731
    g = np.array(gamma, dtype=float)
    for _ in range(steps):
        k1 = f(g)
        k2 = f(g + 0.5 * h * k1)
        k3 = f(g + 0.5 * h * k2)
        k4 = f(g + h * k3)
        g = np.clip(g + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), params.gamma_min, params.gamma_max)
    return g


class TestRotorRateBounds(unittest.TestCase):
    """(20b) from the motor model γ = c_f ω², ω̇ bounded (ref. [12])."""

    def test_bounds_by_hand(self):
        p = _motor_params()
        gamma = np.array([0.225, 1.0, 4.0, 8.1])
        lo, hi = rotors.rotor_rate_bounds(gamma, p)
        # γ̇ = 2 c_f ω ω̇ with ω = √(γ / c_f).
        w = np.sqrt(gamma / 1e-5)
        np.testing.assert_allclose(hi, 2e-5 * w * 5000.0, rtol=1e-12)
        np.testing.assert_allclose(lo, 2e-5 * w * -3000.0, rtol=1e-12)
        # Outside [γ_min, γ_max] the bounds of the nearest end.
        lo_out, hi_out = rotors.rotor_rate_bounds(np.array([0.0, 0.1, 9.0, 20.0]), p)
        np.testing.assert_allclose(hi_out, [hi[0], hi[0], hi[3], hi[3]], rtol=1e-12)
        # The constant model: the same bounds at every γ.
        q = _constant_params()
        lo, hi = rotors.rotor_rate_bounds(gamma, q)
        np.testing.assert_array_equal(lo, -60.0)
        np.testing.assert_array_equal(hi, 60.0)

    def test_scale_derivative_matches_finite_differences(self):
        p = _motor_params()
        gamma = np.array([0.3, 1.7, 5.0, 7.9])
        s, dlns = rotors.rotor_rate_scale(gamma, p)
        h = 1e-6
        fd = (np.log(rotors.rotor_rate_scale(gamma + h, p)[0])
              - np.log(rotors.rotor_rate_scale(gamma - h, p)[0])) / (2 * h)
        np.testing.assert_allclose(dlns, fd, rtol=1e-7)
        np.testing.assert_allclose(s, np.sqrt(gamma / 8.1), rtol=1e-12)

    def test_held_thrust_matches_integration(self):
        rng = np.random.default_rng(7)
        for params in (_motor_params(), _constant_params()):
            for _ in range(6):
                gamma = rng.uniform(params.gamma_min[0], params.gamma_max[0], 4)
                # Inside and far outside the bounds, both ways.
                u = rng.choice([-1.0, 1.0], 4) * rng.uniform(0.0, 120.0, 4)
                dt = rng.uniform(0.005, 0.1)
                np.testing.assert_allclose(rotors.held_thrust(gamma, u, dt, params),
                                           _integrate_thrust(gamma, u, dt, params, 4000),
                                           rtol=1e-8, atol=1e-9)

    def test_within_held_limits_is_the_held_bounds_and_the_thrust_range(self):
        """The NMPC's final projection, one compiled call, against its
        definition: `held_rotor_rate_bounds`, met with γ + u dt inside
        [γ_min, γ_max] (shrunk by 1e-6 of the range) where the two meet, then
        a clip; no finite γ: the rate bounds at γ_min. Bit for bit."""
        rng = np.random.default_rng(7)
        for params in (_motor_params(), _constant_params()):
            g_lo, g_hi = params.gamma_min, params.gamma_max
            for _ in range(200):
                # γ inside, and outside on either side (a bad estimate).
                gamma = rng.uniform(g_lo - 1.0, g_hi + 1.0)
                u = rng.uniform(-150.0, 150.0, params.n)
                dt = rng.choice([0.01, 0.05, 0.0])
                lo, hi = rotors.held_rotor_rate_bounds(gamma, dt, params)
                if dt > 0.0 and params.rotor_rate_model == "motor":  # the closed form
                    g = np.clip(gamma, g_lo, g_hi)
                    c = params.gamma_dot_min ** 2 / g_hi
                    np.testing.assert_array_equal(
                        lo, 0.5 * (c * dt - np.sqrt((c * dt) ** 2 + 4.0 * c * g)))
                if dt > 0.0:
                    margin = 1e-6 * (g_hi - g_lo)
                    lo_g, hi_g = (g_lo + margin - gamma) / dt, (g_hi - margin - gamma) / dt
                    meet = np.maximum(lo, lo_g) <= np.minimum(hi, hi_g)
                    lo = np.where(meet, np.maximum(lo, lo_g), lo)
                    hi = np.where(meet, np.minimum(hi, hi_g), hi)
                    np.testing.assert_array_equal(
                        rotors.within_held_limits(u, gamma, dt, params), np.clip(u, lo, hi))
                lo_n, hi_n = rotors.held_rotor_rate_bounds(g_lo, 0.01, params)
                np.testing.assert_array_equal(rotors.within_held_limits(u, None, 0.01, params),
                                              np.clip(u, lo_n, hi_n))

    def test_held_bounds_are_met_through_the_hold(self):
        p = _motor_params()
        gamma = np.array([1.0, 2.0, 4.0, 8.0])  # the holds end above γ_min
        dt = 0.05
        lo, hi = rotors.held_rotor_rate_bounds(gamma, dt, p)
        node_lo, node_hi = rotors.rotor_rate_bounds(gamma, p)
        np.testing.assert_array_equal(hi, node_hi)
        self.assertTrue(np.all(lo > node_lo))  # falling, the bound shrinks on the way
        for u in (lo, hi):
            for t in np.linspace(0.0, dt, 11):
                g = gamma + u * t
                a, b = rotors.rotor_rate_bounds(g, p)
                self.assertTrue(np.all(u >= a - 1e-9) and np.all(u <= b + 1e-9))
        # At the bound, the end of the hold meets γ̇_min exactly: no slack left.
        a, _ = rotors.rotor_rate_bounds(gamma + lo * dt, p)
        np.testing.assert_allclose(lo, a, rtol=1e-12)
