import unittest

import numpy as np
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink

from handover.config import ConfigError
from handover.robot.model import (P_WB, Q_WB, V_WB, W_BB, GtmrParams, allocation_matrices,
                                 gamma_slice, hover_state)
from handover.robot.plant import GtmrPlant
from handover.robot.config import load_robot
from handover.robot.sensors import (IMU_SIZE, ImuMeasurement, MocapMeasurement,
                                    RobotSensors, RobotSensorsConfig,
                                    rotor_measurement_view)
from handover.rotations import (quat_conjugate, quat_from_yaw, quat_multiply,
                                quat_to_rotation)


def quad_params() -> GtmrParams:
    """A 1.5 kg collinear quadrotor in X layout, built by hand for these tests."""
    d = 0.2 / np.sqrt(2.0)
    p_BR = np.array([[d, -d, 0], [d, d, 0], [-d, d, 0], [-d, -d, 0]])
    G_f, G_tau = allocation_matrices(p_BR, np.tile([0.0, 0.0, 1.0], (4, 1)),
                                     spin=[1, -1, 1, -1], drag_to_thrust=0.016)
    return GtmrParams(mass=1.5, inertia=np.diag([0.02, 0.02, 0.04]), G_f=G_f,
                      G_tau=G_tau, gamma_min=np.zeros(4), gamma_max=np.full(4, 15.0),
                      gamma_dot_min=np.full(4, -200.0),
                      gamma_dot_max=np.full(4, 200.0))


def run_sensors(config, x, t_final, params=None):
    """RobotSensors on a constant true state x; returns the three logs."""
    params = params or quad_params()
    builder = DiagramBuilder()
    source = builder.AddSystem(ConstantVectorSource(x))
    dut = builder.AddSystem(RobotSensors(params, config))
    builder.Connect(source.get_output_port(), dut.get_state_input_port())
    logs = {}
    for name in ("mocap", "imu", "rotors"):
        port = dut.GetOutputPort(name)
        logs[name] = builder.AddSystem(VectorLogSink(port.size(), publish_period=1e-3))
        builder.Connect(port, logs[name].get_input_port())
    diagram = builder.Build()
    simulator = Simulator(diagram)
    # Just past t_final, so the samples due at t_final are taken and logged.
    simulator.AdvanceTo(t_final + 1.5e-3)
    root = simulator.get_mutable_context()
    result = {}
    for name, log in logs.items():
        result[name] = log.FindLog(root).data().T.copy()
    return result


def unique_samples(data, time_column):
    """Rows of a log with distinct sample stamps."""
    _, first = np.unique(data[:, time_column], return_index=True)
    return data[np.sort(first)]


class TestRobotSensors(unittest.TestCase):
    def setUp(self):
        self.params = quad_params()
        x = hover_state(self.params, p_WB=(1.0, -2.0, 1.5), yaw=0.7)
        x[W_BB] = [0.1, -0.2, 0.3]
        self.x = x

    def test_rates_and_noise_statistics(self):
        config = RobotSensorsConfig(random_seed=3, rotor_sigma=0.05)
        logs = run_sensors(config, self.x, t_final=2.0)
        mocap = unique_samples(logs["mocap"], -1)
        imu = unique_samples(logs["imu"], -1)
        # Stamps at the configured rates, from t = 0.
        np.testing.assert_allclose(mocap[:, -1], np.arange(101) / 50.0, atol=1e-9)
        np.testing.assert_allclose(imu[:, -1], np.arange(1001) / 500.0, atol=1e-9)
        rotors = unique_samples(logs["rotors"], -1)
        np.testing.assert_allclose(rotors[:, -1], np.arange(201) / 100.0, atol=1e-9)
        rotor_changes = np.count_nonzero(np.any(np.diff(logs["rotors"], axis=0) != 0, axis=1))
        self.assertEqual(rotor_changes, 200)
        # Mocap noise: position and attitude (as a rotation vector in B).
        e_p = mocap[:, 0:3] - self.x[P_WB]
        q_err = quat_multiply(quat_conjugate(self.x[Q_WB]), mocap[:, 3:7])
        np.testing.assert_allclose(np.linalg.norm(mocap[:, 3:7], axis=1), 1.0, atol=1e-12)
        e_theta = 2.0 * q_err[:, 1:] * np.sign(q_err[:, :1])
        for e, sigma in ((e_p, 0.003), (e_theta, 0.03)):
            np.testing.assert_allclose(e.mean(axis=0), 0.0, atol=4 * sigma / np.sqrt(len(e)))
            np.testing.assert_allclose(e.std(axis=0), sigma, rtol=0.2)
        # IMU: the gyro reads w_BB; hovering, the accelerometer reads R_WBᵀ g z_W.
        g_B = quat_to_rotation(self.x[Q_WB]).T @ [0.0, 0.0, 9.81]
        for e, sigma in ((imu[:, 0:3] - self.x[W_BB], 0.02), (imu[:, 3:6] - g_B, 0.1)):
            np.testing.assert_allclose(e.mean(axis=0), 0.0, atol=4 * sigma / np.sqrt(len(e)))
            np.testing.assert_allclose(e.std(axis=0), sigma, rtol=0.1)
        e_gamma = rotors[:, :-1] - self.x[gamma_slice(4)]
        np.testing.assert_allclose(e_gamma.mean(), 0.0, atol=4 * 0.05 / np.sqrt(e_gamma.size))
        np.testing.assert_allclose(e_gamma.std(), 0.05, rtol=0.2)

    def test_noise_is_a_pure_function_of_seed_sensor_and_sample(self):
        from handover.robot import sensors
        ks = [0, 1, sensors.NOISE_BLOCK - 1, sensors.NOISE_BLOCK, 5 * sensors.NOISE_BLOCK + 3]
        first = [sensors.sensor_noise(7, 1, k, 6).copy() for k in ks]
        sensors._noise_block.cache_clear()
        again = [sensors.sensor_noise(7, 1, k, 6) for k in reversed(ks)][::-1]
        for a, b in zip(first, again):
            np.testing.assert_array_equal(a, b)
        self.assertFalse(np.allclose(first[2], first[3]))  # across a block boundary
        self.assertFalse(np.allclose(sensors.sensor_noise(7, 2, 0, 6), first[0]))  # sensors
        self.assertFalse(np.allclose(sensors.sensor_noise(8, 1, 0, 6), first[0]))  # seeds
        # White: standard normal, uncorrelated from sample to sample, also
        # across the blocks' boundaries.
        z = np.array([sensors.sensor_noise(3, 1, k, 6) for k in range(4 * sensors.NOISE_BLOCK)])
        np.testing.assert_allclose(z.mean(axis=0), 0.0, atol=4 / np.sqrt(len(z)))
        np.testing.assert_allclose(z.std(axis=0), 1.0, rtol=0.06)
        lag1 = np.mean(z[1:] * z[:-1], axis=0)
        np.testing.assert_allclose(lag1, 0.0, atol=4 / np.sqrt(len(z)))
        with self.assertRaises(ValueError):
            sensors.sensor_noise(3, 1, 0, 6)[0] = 1.0  # the memo cannot be changed

    def test_same_seed_same_outputs(self):
        a = run_sensors(RobotSensorsConfig(random_seed=11), self.x, t_final=0.3)
        b = run_sensors(RobotSensorsConfig(random_seed=11), self.x, t_final=0.3)
        c = run_sensors(RobotSensorsConfig(random_seed=12), self.x, t_final=0.3)
        for name in ("mocap", "imu"):
            np.testing.assert_array_equal(a[name], b[name])
            self.assertFalse(np.allclose(a[name][:, :-1], c[name][:, :-1]))

    def test_accelerometer_is_specific_force(self):
        # Tilted, spinning, with unbalanced thrusts: independently of the
        # dynamics' code, the specific force in B is G_f γ / m (no object).
        x = self.x.copy()
        x[Q_WB] = quat_multiply(quat_from_yaw(0.7), [np.cos(0.2), np.sin(0.2), 0.0, 0.0])
        x[gamma_slice(4)] = [3.0, 4.0, 5.0, 2.5]
        x[V_WB] = [1.0, 2.0, -0.5]
        zero = RobotSensorsConfig(mocap_sigma_position=0.0, mocap_sigma_attitude=0.0,
                                  gyro_sigma=0.0, accel_sigma=0.0)
        dut = RobotSensors(self.params, zero)
        context = dut.CreateDefaultContext()
        dut.get_state_input_port().FixValue(context, x)
        Simulator(dut, context).Initialize()
        imu = ImuMeasurement(dut.get_imu_output_port().Eval(context))
        np.testing.assert_allclose(imu[3:6], self.params.G_f @ x[gamma_slice(4)] / 1.5,
                                   atol=1e-12)
        np.testing.assert_allclose(imu[0:3], x[W_BB], atol=1e-12)
        mocap = MocapMeasurement(dut.get_mocap_output_port().Eval(context))
        np.testing.assert_allclose(mocap[0:7], x[0:7], atol=1e-12)
        self.assertEqual(IMU_SIZE, 7)
        # The rotors: γ exactly (no noise by default), then the sample time.
        self.assertEqual(dut.get_rotors_output_port().size(), 4 + 1)
        rotors = rotor_measurement_view(4)(dut.get_rotors_output_port().Eval(context))
        np.testing.assert_array_equal(rotors[:-1], x[gamma_slice(4)])
        self.assertEqual(rotors.gamma_3, 2.5)
        self.assertEqual(rotors.time, 0.0)

    def test_finite_difference_accelerometer_matches_model(self):
        # The real plant with unbalanced thrust ramps (it tilts, spins and
        # accelerates): the finite-difference accelerometer (mean over the
        # last IMU period, at the mid-period attitude) and the model's
        # instantaneous v̇ differ by about ḟ_B Δt / 2, far below the 0.1 m/s²
        # noise while |ω| ≤ 5 rad/s (the first 0.4 s; 9.7 rad/s at 0.5 s).
        params = load_robot("quadrotor").params()
        builder = DiagramBuilder()
        plant = builder.AddSystem(GtmrPlant(params))
        u = builder.AddSystem(ConstantVectorSource([4.0, -3.0, 2.0, -1.0]))
        builder.Connect(u.get_output_port(), plant.get_u_r_input_port())
        quiet = dict(mocap_sigma_position=0.0, mocap_sigma_attitude=0.0, gyro_sigma=0.0,
                     accel_sigma=0.0)
        logs = []
        for source in ("model", "finite_difference"):
            dut = builder.AddSystem(RobotSensors(params, RobotSensorsConfig(
                accel_source=source, **quiet)))
            builder.Connect(plant.get_state_output_port(), dut.get_state_input_port())
            log = builder.AddSystem(VectorLogSink(IMU_SIZE, publish_period=2e-3))
            builder.Connect(dut.get_imu_output_port(), log.get_input_port())
            logs.append(log)
        diagram = builder.Build()
        simulator = Simulator(diagram)
        simulator.AdvanceTo(0.5)
        root = simulator.get_mutable_context()
        model, fd = (log.FindLog(root).data().T for log in logs)
        self.assertGreater(np.abs(model[:, 3:5]).max(), 0.5)  # it does tilt
        early = model[:, -1] <= 0.4
        self.assertGreater(np.abs(model[early, 0:3]).max(), 3.0)  # it spins
        np.testing.assert_allclose(fd[early][5:, 3:6], model[early][5:, 3:6], atol=0.02)
        np.testing.assert_allclose(fd[:, 0:3], model[:, 0:3], atol=1e-12)

    def test_config_errors(self):
        with self.assertRaises(ConfigError) as cm:
            RobotSensors(self.params, RobotSensorsConfig(imu_rate_hz=0.0))
        self.assertEqual(cm.exception.field, "imu_rate_hz")
        with self.assertRaises(ConfigError) as cm:
            RobotSensorsConfig(accel_source="magic").validate()
        self.assertIn("magic", str(cm.exception))


if __name__ == "__main__":
    unittest.main()
