import unittest

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem

from handover.config import ConfigError, load_config
from handover.perception.human_filter import (
    MEASUREMENT_SIZE, HumanFilter, HumanFilterConfig, HumanFilterStatus,
    HumanMeasurement, cv_process_noise, cv_transition)
from handover.rotations import wrap_angle

RATE_HZ = 60.0


def walker_truth(t):
    """A person walking at 1 m/s, turning at 0.3 rad/s until 6 s, then straight.

    Returns (x_h, u_h) with ψ unwrapped; ψ starts at 2.9 rad and crosses π.
    """
    v, omega, t_turn, psi0 = 1.0, 0.3, 6.0, 2.9
    if t < t_turn:
        psi, w = psi0 + omega * t, omega
        # ∫ v [cos ψ, sin ψ] dt with ψ linear in t.
        x = v / omega * (np.sin(psi) - np.sin(psi0))
        y = -v / omega * (np.cos(psi) - np.cos(psi0))
    else:
        x_turn, _ = walker_truth(t_turn - 1e-12)
        psi, w = psi0 + omega * t_turn, 0.0
        x = x_turn[0] + v * np.cos(psi) * (t - t_turn)
        y = x_turn[1] + v * np.sin(psi) * (t - t_turn)
    x_h = np.array([x, y, 1.4, psi])
    u_h = np.array([v * np.cos(psi), v * np.sin(psi), 0.0, w])
    return x_h, u_h



def _track(config, duration, seen, pose):
    """A HumanFilter fed a camera measurement at RATE_HZ for `duration` s:
    pose(t) = [p_WHt, ψ], valid while seen(t). Returns (filter, context)."""
    dut = HumanFilter(config)
    context = dut.CreateDefaultContext()
    simulator = Simulator(dut, context)
    m = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
    for k in range(int(duration * RATE_HZ)):
        tk = k / RATE_HZ
        m.time = tk
        m.valid = 1.0 if seen(tk) else 0.0
        m[:4] = pose(tk)
        dut.get_measurement_input_port().FixValue(context, m[:])
        simulator.AdvanceTo((k + 0.5) / RATE_HZ)
    return dut, context

class MeasurementSource(LeafSystem):
    """Noisy camera-rate measurements of `walker_truth`, with gaps and outliers.

    Frame k (time k / RATE_HZ) is missing inside a gap; an outlier frame is
    offset by 1 m in x. Yaw is reported wrapped, as the ArUco estimator does.
    """

    def __init__(self, gaps, outlier_frames, seed=0, n_frames=2000):
        super().__init__()
        rng = np.random.default_rng(seed)
        self._noise = rng.normal(size=(n_frames, 4)) * [0.02, 0.02, 0.02, 0.03]
        self._gaps = gaps
        self._outliers = set(outlier_frames)
        self.DeclareVectorOutputPort("measurement", MEASUREMENT_SIZE, self._calc)

    def _calc(self, context, output: BasicVector):
        k = int(np.floor(context.get_time() * RATE_HZ + 1e-6))
        t_k = k / RATE_HZ
        m = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
        m.time = t_k
        if any(a <= t_k < b for a, b in self._gaps):
            m.valid = 0.0
        else:
            x_h, _ = walker_truth(t_k)
            z = x_h + self._noise[k]
            z[3] = wrap_angle(z[3])
            if k in self._outliers:
                z[0] += 1.0
            m[:4] = z
            m.valid, m.n_markers = 1.0, 2.0
        output.SetFromVector(m[:])


def run(dut, source, t_final):
    """Simulates source -> dut; returns times, x_h, u_h, status rows at 60 Hz."""
    builder = DiagramBuilder()
    builder.AddSystem(source)
    builder.AddSystem(dut)
    builder.Connect(source.get_output_port(), dut.get_measurement_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    context = dut.GetMyContextFromRoot(simulator.get_mutable_context())
    rows = []
    for k in range(int(round(t_final * RATE_HZ)) + 1):
        # Half a period after each tick: the outputs extrapolate to that time.
        t = (k + 0.5) / RATE_HZ
        simulator.AdvanceTo(t)
        rows.append((t, dut.get_x_h_output_port().Eval(context).copy(),
                     dut.get_u_h_output_port().Eval(context).copy(),
                     dut.get_status_output_port().Eval(context).copy(),
                     dut.get_covariance_output_port().Eval(context).copy()))
    return rows


class TestHumanFilterMath(unittest.TestCase):
    def test_process_noise_matches_integral(self):
        # Q(dt) = ∫_0^dt F(s) G Qc Gᵀ F(s)ᵀ ds, G injecting acceleration into u_h.
        config = HumanFilterConfig(accel_psd_xy=0.7, accel_psd_z=0.1, yaw_accel_psd=2.0)
        dt = 0.05
        Qc = np.diag([0.7, 0.7, 0.1, 2.0])
        G = np.vstack([np.zeros((4, 4)), np.eye(4)])
        s = np.linspace(0.0, dt, 2001)
        integrand = np.stack([cv_transition(si) @ G @ Qc @ G.T @ cv_transition(si).T
                              for si in s])
        expected = np.trapezoid(integrand, s, axis=0)
        np.testing.assert_allclose(cv_process_noise(dt, config), expected,
                                   rtol=1e-6, atol=1e-12)

    def test_config_errors_name_field(self):
        with self.assertRaises(ConfigError) as cm:
            HumanFilter(HumanFilterConfig(sigma_yaw=-1.0))
        self.assertEqual(cm.exception.field, "sigma_yaw")
        with self.assertRaises(ConfigError) as cm:
            HumanFilterConfig(reset_after_rejections=0).validate()
        self.assertEqual(cm.exception.field, "reset_after_rejections")


class TestHumanFilter(unittest.TestCase):
    def test_uninitialized_outputs(self):
        dut = HumanFilter()
        context = dut.CreateDefaultContext()
        m = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))  # valid = 0
        dut.get_measurement_input_port().FixValue(context, m[:])
        status = HumanFilterStatus(dut.get_status_output_port().Eval(context))
        self.assertEqual(status.initialized, 0.0)
        np.testing.assert_allclose(dut.get_x_h_output_port().Eval(context), 0.0)
        self.assertTrue(np.all(np.isfinite(dut.get_covariance_output_port().Eval(context))))

    def test_walker_with_gaps_and_wrap(self):
        gaps = [(2.5, 3.5), (8.0, 9.0)]
        dut = HumanFilter()
        rows = run(dut, MeasurementSource(gaps, outlier_frames=[]), t_final=12.0)
        t = np.array([r[0] for r in rows])
        x_h = np.array([r[1] for r in rows])
        u_h = np.array([r[2] for r in rows])
        truth = [walker_truth(ti) for ti in t]
        x_true = np.array([a for a, _ in truth])
        u_true = np.array([b for _, b in truth])
        e_p = np.linalg.norm(x_h[:, :3] - x_true[:, :3], axis=1)
        # ψ is unwrapped: compared with the continuous truth, no 2π jumps, and
        # the truth crosses π at 0.8 s.
        e_psi = np.abs(x_h[:, 3] - x_true[:, 3])
        self.assertTrue(np.any(x_h[:, 3] > np.pi + 0.5))
        settled = t > 1.0
        in_gap = np.array([any(a <= ti < b for a, b in gaps) for ti in t])
        self.assertLess(e_psi[settled & ~in_gap].max(), 0.1)
        # Bounded while blind for 1 s (turning at 0.3 m/s² centripetal).
        self.assertLess(e_p[settled & in_gap].max(), 0.35)
        self.assertLess(e_psi[settled & in_gap].max(), 0.4)
        # Recovered 0.5 s after measurements return, and afterwards.
        for _, b in gaps:
            after = (t >= b + 0.5) & (t < b + 1.5)
            self.assertLess(e_p[after].max(), 0.06, f"gap ending at {b} s")
            self.assertLess(e_psi[after].max(), 0.06, f"gap ending at {b} s")
        # Velocity converges to the true u_h on the straight segment: no bias,
        # and a noise (RMS) well below the 1 m/s walking speed.
        late = (t > 10.0)
        e_u = u_h[late] - u_true[late]
        np.testing.assert_allclose(e_u.mean(axis=0), 0.0, atol=0.05)
        np.testing.assert_array_less(np.sqrt(np.mean(e_u**2, axis=0)),
                                     [0.12, 0.12, 0.05, 0.15])
        # During a turn the yaw rate is tracked too.
        turning = (t > 4.0) & (t < 6.0)
        np.testing.assert_allclose(u_h[turning, 3].mean(), 0.3, atol=0.05)
        status = HumanFilterStatus(rows[-1][3])
        self.assertEqual(status.initialized, 1.0)
        self.assertEqual(status.total_rejections, 0.0)
        # Covariance: symmetric, positive definite, grew during a gap.
        P_end = rows[-1][4].reshape(8, 8)
        np.testing.assert_allclose(P_end, P_end.T, atol=1e-12)
        self.assertTrue(np.all(np.linalg.eigvalsh(P_end) > 0))
        k_gap_end = np.searchsorted(t, 8.99)
        self.assertGreater(rows[k_gap_end][4][0], 10 * P_end[0, 0])
        gap_status = HumanFilterStatus(rows[k_gap_end][3])
        self.assertGreater(gap_status.time_since_measurement, 0.95)

    def test_outliers_rejected(self):
        outliers = list(range(60, 600, 37))  # 1 m off, every ~0.6 s
        dut = HumanFilter()
        rows = run(dut, MeasurementSource([], outlier_frames=outliers), t_final=10.0)
        t = np.array([r[0] for r in rows])
        x_h = np.array([r[1] for r in rows])
        x_true = np.array([walker_truth(ti)[0] for ti in t])
        e_p = np.linalg.norm(x_h[:, :3] - x_true[:, :3], axis=1)
        self.assertLess(e_p[t > 1.0].max(), 0.06)
        status = HumanFilterStatus(rows[-1][3])
        self.assertEqual(status.total_rejections, len(outliers))

    def test_yaw_wrap_innovation(self):
        # A state at ψ = π - 0.01 and a measurement at -π + 0.01: the
        # innovation is +0.02 rad, not -2π + 0.02.
        dut = HumanFilter()
        context = dut.CreateDefaultContext()
        m = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
        m[:4] = [0.0, 0.0, 1.4, np.pi - 0.01]
        m.valid, m.time = 1.0, 0.0
        dut.get_measurement_input_port().FixValue(context, m[:])
        simulator = Simulator(dut, context)
        simulator.AdvanceTo(0.5 / RATE_HZ)
        for k in range(1, 30):
            m.time = k / RATE_HZ
            m.psi = wrap_angle(np.pi - 0.01 + 0.02 * min(k, 1))
            dut.get_measurement_input_port().FixValue(context, m[:])
            simulator.AdvanceTo((k + 0.5) / RATE_HZ)
        psi = dut.get_x_h_output_port().Eval(context)[3]
        self.assertAlmostEqual(psi, np.pi + 0.01, delta=0.01)
        status = HumanFilterStatus(dut.get_status_output_port().Eval(context))
        self.assertEqual(status.total_rejections, 0.0)

    def test_alternative_hypothesis_and_sigmas(self):
        # A still person at ψ = 0.3. Frames 20..40 report the mirror pose
        # (ψ = -0.3) first and the truth as the alternative: the filter takes
        # the alternative. Frames 50..70 report ψ = 1.0 with σ_ψ = 10 rad:
        # the filter barely moves.
        dut = HumanFilter()
        context = dut.CreateDefaultContext()
        simulator = Simulator(dut, context)
        m = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
        truth = np.array([1.0, 2.0, 1.4, 0.3])
        for k in range(80):
            m[:] = 0.0
            m.time, m.valid = k / RATE_HZ, 1.0
            m[:4] = truth
            if 20 <= k < 40:
                m.psi = -0.3
                m.alt_valid = 1.0
                m[-4:] = truth
            if 50 <= k < 70:
                m.psi, m.sigma_yaw = 1.0, 10.0
            dut.get_measurement_input_port().FixValue(context, m[:])
            simulator.AdvanceTo((k + 0.5) / RATE_HZ)
            if k in (39, 69):
                psi = dut.get_x_h_output_port().Eval(context)[3]
                self.assertAlmostEqual(psi, 0.3, delta=0.01 if k == 39 else 0.02, msg=f"k={k}")
        status = HumanFilterStatus(dut.get_status_output_port().Eval(context))
        self.assertEqual(status.total_rejections, 0.0)

    def test_restart_after_long_loss(self):
        # The person "teleports" 5 m while unseen for 4 s: the filter restarts.
        dut, context = _track(
            HumanFilterConfig(reset_after_s=3.0), 6.0,
            seen=lambda tk: not 1.0 <= tk < 5.0,
            pose=lambda tk: [0.0, 0.0, 1.4, 0.0] if tk < 1.0 else [5.0, 0.0, 1.4, 0.0])
        np.testing.assert_allclose(dut.get_x_h_output_port().Eval(context),
                                   [5.0, 0.0, 1.4, 0.0], atol=1e-3)
        np.testing.assert_allclose(dut.get_u_h_output_port().Eval(context), 0.0,
                                   atol=1e-2)


    def test_coasting_stops_a_lost_person(self):
        # Walking at 1 m/s along x, then unseen for 5 s: the prediction goes on
        # for coast_after_s, then slows with tau, so it stops within v (c + tau)
        # of the last sighting instead of 5 m farther.
        cfg = HumanFilterConfig(coast_after_s=0.5, coast_velocity_tau_s=1.0)
        t_lost = 2.0
        dut, context = _track(cfg, 7.0, seen=lambda tk: tk < t_lost,
                              pose=lambda tk: [min(tk, t_lost), 0.0, 1.4, 0.0])
        x_h = dut.get_x_h_output_port().Eval(context)
        u_h = dut.get_u_h_output_port().Eval(context)
        travelled = x_h[0] - t_lost
        self.assertLess(travelled, 1.0 * (cfg.coast_after_s + cfg.coast_velocity_tau_s) + 0.1)
        self.assertGreater(travelled, 1.0 * cfg.coast_after_s - 0.1)
        self.assertLess(np.linalg.norm(u_h[:3]), 0.02)

    def test_a_lost_person_stops_turning_soon(self):
        # Turning at 0.6 rad/s, then unseen for 3 s: the yaw estimate turns on
        # for coast_yaw_after_s, then the rate decays with its tau, so the yaw
        # moves by at most Ω (after + τ) past the last sighting (1.8 rad
        # without coasting), and the rate ends near 0.
        cfg = HumanFilterConfig()
        omega, t_lost = 0.6, 2.0
        dut, context = _track(cfg, 5.0, seen=lambda tk: tk < t_lost,
                              pose=lambda tk: [0.0, 0.0, 1.4, omega * min(tk, t_lost)])
        turned = dut.get_x_h_output_port().Eval(context)[3] - omega * t_lost
        bound = omega * (cfg.coast_yaw_after_s + cfg.coast_yaw_rate_tau_s)
        self.assertLess(turned, bound + 0.05)
        self.assertGreater(turned, 0.5 * omega * cfg.coast_yaw_after_s)
        self.assertLess(abs(dut.get_u_h_output_port().Eval(context)[3]), 0.01)
        with self.assertRaisesRegex(ConfigError, "coast_yaw_rate_tau_s"):
            load_config(HumanFilterConfig, data="coast_yaw_rate_tau_s: 0\n")


if __name__ == "__main__":
    unittest.main()
