import dataclasses
import unittest

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder, EventStatus, LeafSystem
import pytest

from handover.config import ConfigError
from handover.robot.model import P_WB, Q_WB, V_WB, W_BB, gamma_slice, hover_state
from handover.robot.plant import GtmrPlant
from handover.robot.estimator import (AddRobotStateEstimation, RobotEstimator,
                                      RobotEstimatorConfig, select_estimate)
from handover.robot.eskf import quat_log_B
from handover.robot.sensors import RobotSensorsConfig
from handover.robot.config import load_robot
from handover.rotations import quat_conjugate, quat_multiply


def doublet(t, t0, T):
    """A torque doublet over [t0, t0 + 2T]: sin, then -sin; and its derivative.

    Its angular rate returns to 0 after T and the angle after 2T.
    """
    s = (t - t0) / T
    if 0.0 <= s < 1.0:
        return np.sin(2 * np.pi * s), 2 * np.pi / T * np.cos(2 * np.pi * s)
    if 1.0 <= s < 2.0:
        return -np.sin(2 * np.pi * s), -2 * np.pi / T * np.cos(2 * np.pi * s)
    return 0.0, 0.0


class Manoeuvre(LeafSystem):
    """u_r = γ̇ of an open-loop manoeuvre from hover: 1 s hover, a yaw swing
    (±0.5 rad), roll and pitch doublets out and back (±0.3 rad, each pair
    returning the speed to ~0), under a climb-and-stop.

    γ(t) = γ_hover + A⁺ Δw(t) with Δw the body-wrench change [f (3), τ (3)],
    so u = A⁺ Δẇ(t).
    """

    T = 0.75  # s, half a doublet

    def __init__(self, params):
        super().__init__()
        self._pinv = np.linalg.pinv(params.allocation)
        J = np.diag(params.inertia)
        # Torque amplitude of a doublet turning by `angle`: angle = A T²/(2π J).
        self._amp = 2 * np.pi * J / self.T**2
        self.DeclareVectorOutputPort("u_r", params.n, self._calc)

    def wrench_rate(self, t):
        T, dw = self.T, np.zeros(6)
        for t0, axis, angle in ((1.0, 2, 0.5), (3.0, 0, 0.3), (3.0 + 2 * T, 0, -0.3),
                                (3.0 + 4 * T, 1, 0.3), (3.0 + 6 * T, 1, -0.3)):
            _, d = doublet(t, t0, T)
            dw[3 + axis] += angle * self._amp[axis] * d
        _, d = doublet(t, 1.0, 4.0)
        dw[2] += 0.75 * d   # N: up 0.5 m/s², then as much down
        return dw

    def _calc(self, context, output):
        output.SetFromVector(self._pinv @ self.wrench_rate(context.get_time()))


class HeldCommand(LeafSystem):
    """u_r held over 10 ms, like the NMPC's (100 Hz, offset 0): at t_k = k/100
    it becomes A cos(2π 2 t_k) on every rotor + B cos(2π 3 t_k) [1, -1, 1, -1]
    (a collective climb and sink under a small yaw swing, γ within its bounds).
    """

    A, B = 25.0, 10.0   # N/s

    def __init__(self):
        super().__init__()
        index = self.DeclareDiscreteState(self.command(0.0))
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=0.01, offset_sec=0.0,
                                                update=self._update)
        self.DeclareStateOutputPort("u_r", index)

    def command(self, t):
        return (self.A * np.cos(2 * np.pi * 2.0 * t) * np.ones(4)
                + self.B * np.cos(2 * np.pi * 3.0 * t) * np.array([1.0, -1.0, 1.0, -1.0]))

    def _update(self, context, discrete_state):
        discrete_state.get_mutable_vector().set_value(self.command(context.get_time()))
        return EventStatus.Succeeded()


def run_estimation(seed, source="estimated", t_final=10.0, accel_source="finite_difference"):
    """The real GtmrPlant (the paper's quadrotor) flown open loop through
    `Manoeuvre`, sensed and estimated; truth and estimate sampled at 100 Hz.

    Without the tool: its weight hangs 6 cm below and 35 cm ahead of B, and
    open loop that tips the robot over within seconds of the first tilt.
    """
    params = dataclasses.replace(load_robot("quadrotor").params(), object_mass=0.0)
    builder = DiagramBuilder()
    plant = builder.AddSystem(GtmrPlant(params))
    manoeuvre = builder.AddSystem(Manoeuvre(params))
    builder.Connect(manoeuvre.get_output_port(), plant.get_u_r_input_port())
    parts = AddRobotStateEstimation(
        builder, plant.get_state_output_port(), params,
        sensors_config=RobotSensorsConfig(random_seed=seed, accel_source=accel_source),
        source=source)
    diagram = builder.Build()
    simulator = Simulator(diagram)
    plant.set_state(plant.GetMyMutableContextFromRoot(simulator.get_mutable_context()),
                    hover_state(params, (0.0, 0.0, 1.0)))
    # The truth's accuracy does not matter here (the sensors sample whatever
    # the plant integrates); a fixed 2 ms RK2 (the IMU period) keeps it fast.
    ResetIntegratorFromFlags(simulator, "runge_kutta2", 2e-3)
    context = simulator.get_mutable_context()
    truth, estimate = [], []
    for k in range(1, int(t_final * 100) + 1):   # compare at 100 Hz
        simulator.AdvanceTo(k / 100.0)
        truth.append(plant.get_state_output_port().Eval(plant.GetMyContextFromRoot(context)))
        estimate.append(parts["x_r"].Eval(
            parts["x_r"].get_system().GetMyContextFromRoot(context)))
    saturation = plant.get_rotor_saturation_output_port().Eval(
        plant.GetMyContextFromRoot(context))
    return np.array(truth), np.array(estimate), dict(parts, saturation=saturation)


def attitude_errors(q_true, q_est):
    return np.array([np.linalg.norm(quat_log_B(quat_multiply(quat_conjugate(a), b)))
                     for a, b in zip(q_true, q_est)])


@pytest.mark.slow
class TestRobotEstimator(unittest.TestCase):
    def test_hover_and_manoeuvre_rmse(self):
        truth, est, parts = run_estimation(seed=5)
        # The plant never saturated: the manoeuvre is what was commanded.
        np.testing.assert_array_equal(parts["saturation"][:2], 0.0)
        # The manoeuvre is not trivial: tilts of ~14°, a 23° yaw swing, 2 m/s.
        q = truth[:, Q_WB]
        z_B_z = 1.0 - 2.0 * (q[:, 1]**2 + q[:, 2]**2)  # (R_WB)_zz
        self.assertGreater(np.degrees(np.arccos(np.clip(z_B_z, -1, 1))).max(), 12.0)
        self.assertGreater(np.degrees(2 * np.arcsin(np.abs(q[:, 3]))).max(), 20.0)
        self.assertGreater(np.abs(truth[:, V_WB]).max(), 1.5)
        e_p = np.linalg.norm(est[:, P_WB] - truth[:, P_WB], axis=1)
        e_th = attitude_errors(truth[:, Q_WB], est[:, Q_WB])
        rmse_p = np.sqrt(np.mean(e_p**2))
        rmse_th = np.degrees(np.sqrt(np.mean(e_th**2)))
        print(f"robot estimator: position RMSE {1000 * rmse_p:.2f} mm, "
              f"attitude RMSE {rmse_th:.3f} deg, max {1000 * e_p.max():.1f} mm, "
              f"{np.degrees(e_th.max()):.2f} deg")
        self.assertLessEqual(rmse_p, 0.01)
        self.assertLessEqual(rmse_th, 1.0)
        # The filter beats raw mocap (σ 0.03 rad ≈ 2.98° RMS over 3 axes).
        self.assertLess(rmse_th, 1.0)
        e_v = np.linalg.norm(est[:, V_WB] - truth[:, V_WB], axis=1)
        self.assertLess(np.sqrt(np.mean(e_v**2)), 0.05)
        np.testing.assert_allclose(est[:, W_BB], truth[:, W_BB], atol=5 * 0.02 + 0.02)
        # γ is the rotor measurement held over its 10 ms period (+ one 2 ms
        # filter tick): off by at most what γ changes in 12 ms.
        gamma = truth[:, gamma_slice(4)]
        change_10ms = np.abs(np.diff(gamma, axis=0)).max()  # truth logged at 100 Hz
        np.testing.assert_array_less(np.abs(est[:, gamma_slice(4)] - gamma),
                                     1.2 * change_10ms + 1e-9)
        np.testing.assert_allclose(np.linalg.norm(est[:, Q_WB], axis=1), 1.0, atol=1e-9)

    def test_ground_truth_switch(self):
        truth, est, parts = run_estimation(seed=5, source="ground_truth", t_final=0.5)
        np.testing.assert_array_equal(truth, est)
        self.assertEqual(parts["x_r"].get_name(), "state")
        with self.assertRaises(ConfigError) as cm:
            select_estimate("truth", ground_truth=parts["x_r"],
                            estimated=parts["estimator"].get_state_output_port())
        self.assertEqual(cm.exception.field, "estimate_source")

    def test_model_accelerometer_too(self):
        # The "model" accelerometer (v̇ of gtmr_dynamics) gives the same quality.
        truth, est, _ = run_estimation(seed=6, t_final=5.0, accel_source="model")
        e_p = np.linalg.norm(est[:, P_WB] - truth[:, P_WB], axis=1)
        e_th = attitude_errors(truth[:, Q_WB], est[:, Q_WB])
        self.assertLessEqual(np.sqrt(np.mean(e_p**2)), 0.01)
        self.assertLessEqual(np.degrees(np.sqrt(np.mean(e_th**2))), 1.0)

    def test_repeatable(self):
        _, a, _ = run_estimation(seed=1, t_final=0.3)
        _, b, _ = run_estimation(seed=1, t_final=0.3)
        _, c, _ = run_estimation(seed=2, t_final=0.3)
        np.testing.assert_array_equal(a, b)
        self.assertFalse(np.allclose(a, c))

    def test_gamma_brought_to_the_readers_time(self):
        # The real plant under a command held over 10 ms, as the NMPC's is;
        # two sensor + estimator sets on it, one told the command, one not.
        params = dataclasses.replace(load_robot("quadrotor").params(), object_mass=0.0)
        builder = DiagramBuilder()
        plant = builder.AddSystem(GtmrPlant(params))
        command = builder.AddSystem(HeldCommand())
        builder.Connect(command.get_output_port(), plant.get_u_r_input_port())
        told = AddRobotStateEstimation(builder, plant.get_state_output_port(), params,
                                       prefix="told", u_r=command.get_output_port())
        blind = AddRobotStateEstimation(builder, plant.get_state_output_port(), params,
                                        prefix="blind")
        simulator = Simulator(builder.Build())
        context = simulator.get_mutable_context()
        plant.set_state(plant.GetMyMutableContextFromRoot(context),
                        hover_state(params, (0.0, 0.0, 1.0)))

        def read(port):
            return port.Eval(port.get_system().GetMyContextFromRoot(context))

        errors = {"told": [], "blind": [], "told_between": []}
        held = []
        for k in range(1, 101):
            # At a 100 Hz tick, before its events: what the NMPC reads.
            simulator.AdvanceTo(k / 100.0)
            gamma = read(plant.get_state_output_port())[gamma_slice(4)]
            for name, parts in (("told", told), ("blind", blind)):
                errors[name].append(gamma - read(parts["x_r"])[gamma_slice(4)])
            held.append(read(command.get_output_port()))
            # 1 ms later, the command has changed but the filter has not yet
            # had the new sample (its next tick is at 2 ms): any other reader.
            simulator.AdvanceTo(k / 100.0 + 0.001)
            gamma = read(plant.get_state_output_port())[gamma_slice(4)]
            errors["told_between"].append(gamma - read(told["x_r"])[gamma_slice(4)])
        errors = {name: np.array(e) for name, e in errors.items()}
        held = np.array(held)
        # The command is tens of N/s and changes every tick; the rotors follow
        # it (no clamp), so γ̇ = u_r exactly.
        self.assertGreater(np.abs(held).max(), 30.0)
        self.assertTrue(np.all(np.any(np.diff(held, axis=0) != 0.0, axis=1)))
        saturation = read(plant.get_rotor_saturation_output_port())
        np.testing.assert_array_equal(saturation[:2], 0.0)
        # Told the command: exact at the ticks and between them (rotor noise 0).
        np.testing.assert_array_less(np.abs(errors["told"]), 1e-6)
        np.testing.assert_array_less(np.abs(errors["told_between"]), 1e-6)
        # Not told: the sample of the previous tick, 10 ms old, off by what
        # the held command adds in 10 ms (the hand formula u Δt): > 0.1 N.
        np.testing.assert_allclose(errors["blind"], held * 0.01, atol=1e-6)
        self.assertGreater(np.abs(errors["blind"]).max(), 0.3)

    def test_gamma_extrapolation_respects_rotor_bounds(self):
        # The estimator alone: one rotor sample at t = 0, a command held since;
        # at 50 ms, γ + u Δt with u and the result inside (20), as the rotors do.
        params = load_robot("quadrotor").params()
        dut = RobotEstimator(params)
        context = dut.CreateDefaultContext()
        x_r = hover_state(params, (0.0, 0.0, 1.0))
        dut.GetInputPort("mocap").FixValue(context, np.concatenate([x_r[0:7], [0.0]]))
        dut.GetInputPort("imu").FixValue(context, [0.0, 0.0, 0.0, 0.0, 0.0, 9.81, 0.0])
        gamma_0 = np.array([3.0, 7.5, 0.5, 4.0])
        dut.GetInputPort("rotors").FixValue(context, np.concatenate([gamma_0, [0.0]]))
        u = np.array([20.0, 20.0, -20.0, 100.0])   # N/s
        dut.get_u_r_input_port().FixValue(context, u)
        simulator = Simulator(dut, context)
        simulator.AdvanceTo(0.05)
        self.assertEqual(dut.get_initialized_output_port().Eval(context)[0], 1.0)
        gamma = dut.get_state_output_port().Eval(context)[gamma_slice(4)]
        # By hand, from the quadrotor's motor (c_f = 1.25e-5 N/(rad/s)², ω in
        # [125, 800] rad/s, ω̇ ≤ 4500 rad/s²): 3 + 20·0.05 (20 N/s is inside
        # the bound at 3 N, 2 √(c_f 3) 4500 = 55 N/s); 7.5 + 1 clipped at
        # c_f 800² = 8; 0.5 - 1 clipped at c_f 125²; and 100 N/s is beyond the
        # bound at 4 N (63.6 N/s) all through, so the motor spins up at
        # 4500 rad/s² from √(4 / c_f): γ = c_f (ω_0 + 4500·0.05)².
        c_f = 1.25e-5
        w = np.sqrt(4.0 / c_f) + 4500.0 * 0.05
        np.testing.assert_allclose(gamma, [4.0, 8.0, c_f * 125.0 ** 2, c_f * w ** 2],
                                   rtol=1e-12)

    def test_set_initial_estimate(self):
        params = load_robot("quadrotor").params()
        dut = RobotEstimator(params)
        context = dut.CreateDefaultContext()
        self.assertEqual(dut.get_initialized_output_port().Eval(context)[0], 0.0)
        x_r = hover_state(params, p_WB=(-3.0, 2.0, 1.2), yaw=0.8)
        dut.SetInitialEstimate(context, x_r)
        self.assertEqual(dut.get_initialized_output_port().Eval(context)[0], 1.0)
        np.testing.assert_allclose(dut.get_state_output_port().Eval(context), x_r,
                                   atol=1e-12)

    def test_quat_log(self):
        theta = np.array([0.3, -1.2, 2.0])
        angle = np.linalg.norm(theta)
        q = np.concatenate([[np.cos(angle / 2)], np.sin(angle / 2) * theta / angle])
        np.testing.assert_allclose(quat_log_B(q), theta, atol=1e-12)
        np.testing.assert_allclose(quat_log_B(-q), theta, atol=1e-12)

    def test_mocap_update_is_the_kalman_update_with_reset(self):
        """The compiled correction against its equations written with
        matrices: K = P Hᵀ (H P Hᵀ + R)⁻¹, δx = K ν with ν = [p_m − p,
        Log(q⁻¹ ⊗ q_m)], the Joseph form, δθ folded into q, and the reset
        G = I − S(δθ/2) on the attitude block (Solà 2017, eqs. 274-287);
        also with q_m in the other hemisphere (−q_m is the same attitude)."""
        from handover.robot.eskf import eskf_mocap_update
        from handover.rotations import rotation_vector_to_quat, skew
        rng = np.random.default_rng(5)
        s_p, s_th = 0.003, 0.03
        H = np.zeros((6, 9))
        H[0:3, 0:3] = H[3:6, 6:9] = np.eye(3)
        R = np.diag([s_p**2] * 3 + [s_th**2] * 3)
        for flip in (1.0, -1.0):
            A = rng.normal(size=(9, 9))
            P = 1e-3 * A @ A.T + 1e-4 * np.eye(9)
            p, v = rng.normal(size=3), rng.normal(size=3)
            q = rng.normal(size=4)
            q /= np.linalg.norm(q)
            p_m = p + 0.01 * rng.normal(size=3)
            q_m = quat_multiply(q, rotation_vector_to_quat(0.05 * rng.normal(size=3)))
            p1, v1, q1, P1 = eskf_mocap_update(p, v, q, P, p_m, flip * q_m, s_p, s_th)
            nu = np.concatenate([p_m - p, quat_log_B(quat_multiply(quat_conjugate(q), q_m))])
            K = P @ H.T @ np.linalg.inv(H @ P @ H.T + R)
            dx = K @ nu
            I_KH = np.eye(9) - K @ H
            P_joseph = I_KH @ P @ I_KH.T + K @ R @ K.T
            G = np.eye(9)
            G[6:9, 6:9] -= skew(0.5 * dx[6:9])
            np.testing.assert_allclose(p1, p + dx[0:3], atol=1e-14)
            np.testing.assert_allclose(v1, v + dx[3:6], atol=1e-14)
            q_ref = quat_multiply(q, rotation_vector_to_quat(dx[6:9]))
            np.testing.assert_allclose(q1, q_ref / np.linalg.norm(q_ref), atol=1e-14)
            np.testing.assert_allclose(P1, G @ P_joseph @ G.T, atol=1e-15)
            np.testing.assert_array_equal(P1, P1.T)

    def test_propagation_against_kinematics_and_finite_differences(self):
        """One IMU step: the nominal state is constant-acceleration kinematics
        and q ⊗ exp(ω dt) (Drake's AngleAxis); the covariance is F P Fᵀ + Q
        with F the finite-difference Jacobian of that map in the error state
        (δp, δv, δθ; q_true = q ⊗ exp(δθ)), to first order in dt as Solà's,
        and Q the noise (σ dt)²."""
        from pydrake.common.eigen_geometry import AngleAxis, Quaternion
        from handover.robot.eskf import eskf_propagate
        from handover.rotations import quat_to_rotation, rotation_vector_to_quat
        rng = np.random.default_rng(4)
        p, v = rng.normal(size=3), rng.normal(size=3)
        q = quat_multiply([1.0, 0.0, 0.0, 0.0], rng.normal(size=4))
        q /= np.linalg.norm(q)
        A = rng.normal(size=(9, 9))
        P = A @ A.T
        w, f = np.array([0.4, -0.7, 1.1]), np.array([0.3, -0.2, 9.6])
        dt, g, s_g, s_a = 0.002, 9.81, 0.02, 0.1
        p1, v1, q1, P1 = eskf_propagate(p, v, q, P, w, f, dt, g, s_g, s_a)
        a = quat_to_rotation(q) @ f - [0.0, 0.0, g]
        np.testing.assert_allclose(p1, p + v * dt + 0.5 * a * dt**2, atol=1e-15)
        np.testing.assert_allclose(v1, v + a * dt, atol=1e-15)
        step = AngleAxis(np.linalg.norm(w) * dt, w / np.linalg.norm(w)).quaternion().wxyz()
        np.testing.assert_allclose(q1, (Quaternion(q).multiply(Quaternion(step))).wxyz(),
                                   atol=1e-15)
        np.testing.assert_allclose(rotation_vector_to_quat(w * dt), step, atol=1e-15)

        def nominal(dx):
            q_true = quat_multiply(q, rotation_vector_to_quat(dx[6:9]))
            return eskf_propagate(p + dx[0:3], v + dx[3:6], q_true, P, w, f, dt, g, 0, 0)[:3]

        h = 1e-6
        F = np.empty((9, 9))
        for k in range(9):
            cols = []
            for sign in (1.0, -1.0):
                pk, vk, qk = nominal(sign * h * np.eye(9)[k])
                cols.append(np.concatenate([pk - p1, vk - v1,
                                            quat_log_B(quat_multiply(quat_conjugate(q1), qk))]))
            F[:, k] = (cols[0] - cols[1]) / (2 * h)
        # Solà's F (eq. 269) leaves out δp's second-order term in δθ, the
        # block −½ R S(f) dt² of the exact Jacobian:
        R = quat_to_rotation(q)
        S_f = np.array([[0, -f[2], f[1]], [f[2], 0, -f[0]], [-f[1], f[0], 0]])
        np.testing.assert_allclose(F[0:3, 6:9], -0.5 * R @ S_f * dt**2, atol=1e-9)
        F[0:3, 6:9] = 0.0
        Q = np.diag([0.0] * 3 + [(s_a * dt) ** 2] * 3 + [(s_g * dt) ** 2] * 3)
        np.testing.assert_allclose(P1, F @ P @ F.T + Q, atol=1e-8 * np.abs(P).max())
        np.testing.assert_array_equal(P1, P1.T)

    def test_config_error(self):
        with self.assertRaises(ConfigError) as cm:
            RobotEstimator(load_robot("quadrotor").params(),
                           RobotEstimatorConfig(gyro_sigma=0.0))
        self.assertEqual(cm.exception.field, "gyro_sigma")


if __name__ == "__main__":
    unittest.main()
