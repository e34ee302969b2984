import dataclasses
import unittest

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.common.eigen_geometry import Quaternion
from pydrake.multibody.math import SpatialForce, SpatialVelocity
from pydrake.multibody.plant import ExternallyAppliedSpatialForce, MultibodyPlant
from pydrake.multibody.tree import SpatialInertia, RotationalInertia
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import LogVectorOutput
import pytest

from handover.robot import model as gm
from handover.robot import rotors
from handover.robot.plant import GtmrPlant
from handover.robot.config import load_robot
from handover.rotations import quat_conjugate, quat_multiply, quat_normalize, quat_to_rotation


class ThrustProfile(LeafSystem):
    """γ_i(t) = γ0_i + A_i sin(ω_i t) and its derivative u_i(t), both analytic."""

    def __init__(self, gamma0, amplitude, omega):
        super().__init__()
        self.gamma0, self.A, self.w = map(np.asarray, (gamma0, amplitude, omega))
        n = len(gamma0)
        self.DeclareVectorOutputPort("u_r", n, self._calc_u)
        self.DeclareVectorOutputPort("gamma", n, self._calc_gamma)

    def _calc_u(self, context, output):
        t = context.get_time()
        output.SetFromVector(self.A * self.w * np.cos(self.w * t))

    def _calc_gamma(self, context, output):
        t = context.get_time()
        output.SetFromVector(self.gamma0 + self.A * np.sin(self.w * t))


class RotorForces(LeafSystem):
    """The rotor wrench R_WB [G_f γ; G_τ γ] at B and the object's weight at O,
    as spatial forces on a MultibodyPlant body."""

    def __init__(self, params, body):
        super().__init__()
        self.params, self.body_index = params, body.index()
        self.DeclareVectorInputPort("gamma", params.n)
        self.DeclareAbstractInputPort("body_poses", AbstractValue.Make([RigidTransform()]))
        self.DeclareAbstractOutputPort(
            "spatial_forces", lambda: AbstractValue.Make([ExternallyAppliedSpatialForce()]),
            self._calc)

    def _calc(self, context, output):
        gamma = self.get_input_port(0).Eval(context)
        R_WB = self.get_input_port(1).Eval(context)[int(self.body_index)].rotation().matrix()
        p = self.params
        rotors = ExternallyAppliedSpatialForce()
        rotors.body_index = self.body_index
        rotors.p_BoBq_B = np.zeros(3)
        rotors.F_Bq_W = SpatialForce(R_WB @ p.G_tau @ gamma, R_WB @ p.G_f @ gamma)
        weight = ExternallyAppliedSpatialForce()
        weight.body_index = self.body_index
        weight.p_BoBq_B = p.p_BO
        weight.F_Bq_W = SpatialForce(np.zeros(3), [0.0, 0.0, -p.object_mass * p.gravity])
        output.set_value([rotors, weight])


def _set_integrator(simulator, accuracy, max_step=0.01):
    integrator = ResetIntegratorFromFlags(simulator, "runge_kutta5", max_step)
    integrator.set_target_accuracy(accuracy)
    integrator.set_requested_minimum_step_size(1e-7)


def _angle_between(q_a, q_b):
    """The angle of the rotation between unit quaternions [rad], accurate near 0
    (unlike arccos of a trace)."""
    q_a = q_a / np.linalg.norm(q_a, axis=-1, keepdims=True)
    q_err = quat_multiply(quat_conjugate(q_a), q_b)
    return 2.0 * np.arctan2(np.linalg.norm(q_err[..., 1:], axis=-1), np.abs(q_err[..., 0]))


class TestPorts(unittest.TestCase):
    def test_ports_and_default_hover(self):
        params = load_robot("quadrotor").params()
        dut = GtmrPlant(params)
        self.assertEqual(dut.get_u_r_input_port().get_name(), "u_r")
        self.assertEqual(dut.get_u_r_input_port().size(), 4)
        self.assertEqual(dut.get_object_wrench_input_port().size(), 6)
        self.assertEqual(dut.get_state_output_port().size(), 17)
        self.assertEqual(dut.get_pose_output_port().size(), 7)
        self.assertEqual(dut.get_rotor_saturation_output_port().size(), 3)
        context = dut.CreateDefaultContext()
        dut.get_u_r_input_port().FixValue(context, np.zeros(4))
        x = dut.get_state_output_port().Eval(context)
        np.testing.assert_allclose(x, gm.hover_state(params))
        self.assertEqual(dut.StateView(x).q_WB_w, 1.0)
        # Hover with the object's weight (wrench input not connected): at rest.
        np.testing.assert_allclose(dut.EvalTimeDerivatives(context).CopyToVector(), 0.0,
                                   atol=1e-9)
        x[gm.P_WB] = [1.0, 2.0, 3.0]
        x[gm.Q_WB] = [0.0, 0.0, 0.0, 2.0]  # not unit: the pose output normalises
        dut.set_state(context, x)
        np.testing.assert_allclose(dut.get_pose_output_port().Eval(context),
                                   [0, 0, 0, 1, 1, 2, 3])


class TestDerivatives(unittest.TestCase):
    def setUp(self):
        self.rng = np.random.default_rng(1)

    def test_calls_the_model(self):
        for name in ("quadrotor", "hexarotor"):
            params = load_robot(name).params()
            dut = GtmrPlant(params)
            context = dut.CreateDefaultContext()
            x = self.rng.normal(size=gm.state_size(params.n))
            x[gm.Q_WB] = quat_normalize(x[gm.Q_WB])
            x[gm.gamma_slice(params.n)] = self.rng.uniform(1.0, 5.0, params.n)
            u = self.rng.uniform(-25.0, 25.0, params.n)  # inside (20b) at γ ≥ 1 N
            dut.set_state(context, x)
            dut.get_u_r_input_port().FixValue(context, u)
            np.testing.assert_allclose(dut.EvalTimeDerivatives(context).CopyToVector(),
                                       gm.gtmr_dynamics(x, u, params), atol=1e-12)
            wrench = self.rng.normal(size=6)
            dut.get_object_wrench_input_port().FixValue(context, wrench)
            np.testing.assert_allclose(
                dut.EvalTimeDerivatives(context).CopyToVector(),
                gm.gtmr_dynamics(x, u, params, wrench[:3], wrench[3:]), atol=1e-12)

    def test_zero_object_wrench_removes_the_weight(self):
        params = load_robot("quadrotor").params()
        dut = GtmrPlant(params)
        context = dut.CreateDefaultContext()
        dut.get_u_r_input_port().FixValue(context, np.zeros(4))
        dut.get_object_wrench_input_port().FixValue(context, np.zeros(6))
        xdot = dut.EvalTimeDerivatives(context).CopyToVector()
        np.testing.assert_allclose(xdot[gm.V_WB], [0, 0, 0.25 * 9.81 / 1.2], atol=1e-12)

    def test_a_grasped_object_leaves_the_robot(self):
        # At the hover thrust with the tool (level): at rest while carried; held by
        # another, its 0.25 kg weight gone, the robot accelerates up by m_o g / m
        # (and pitches: the thrusts balanced the tool's moment too).
        params = load_robot("quadrotor").params()
        dut = GtmrPlant(params)
        context = dut.CreateDefaultContext()
        dut.get_u_r_input_port().FixValue(context, np.zeros(4))
        for grasped, a_z in ((0.0, 0.0), (1.0, 0.25 * 9.81 / 1.2)):
            dut.get_object_grasped_input_port().FixValue(context, [grasped])
            xdot = dut.EvalTimeDerivatives(context).CopyToVector()
            np.testing.assert_allclose(xdot[gm.V_WB], [0, 0, a_z], atol=1e-12)
        x = dut.get_state(context)
        np.testing.assert_allclose(xdot, gm.gtmr_dynamics(x, np.zeros(4), params, np.zeros(3),
                                                          np.zeros(3)), atol=1e-12)


@pytest.mark.slow
class TestAgainstMultibodyPlant(unittest.TestCase):
    """The same rigid body in Drake's MultibodyPlant, pushed by the same rotor
    forces (and the object's weight at O) as externally applied spatial forces."""

    def _fly(self, robot, amplitude, omega, duration=2.0):
        params = load_robot(robot).params()
        gamma0 = gm.hover_gamma(params)
        x0 = gm.hover_state(params, p_WB=[0.5, -0.3, 1.0], yaw=0.4)
        w0 = np.array([0.3, -0.2, 0.5])
        v0 = np.array([0.2, 0.1, -0.1])
        x0[gm.W_BB], x0[gm.V_WB] = w0, v0

        builder = DiagramBuilder()
        profile = builder.AddSystem(ThrustProfile(gamma0, amplitude, omega))
        dut = builder.AddSystem(GtmrPlant(params))
        builder.Connect(profile.GetOutputPort("u_r"), dut.get_u_r_input_port())
        log = LogVectorOutput(dut.get_state_output_port(), builder, 0.01)
        sat_log = LogVectorOutput(dut.get_rotor_saturation_output_port(), builder, 0.1)
        diagram = builder.Build()
        simulator = Simulator(diagram)
        dut.set_state(dut.GetMyMutableContextFromRoot(simulator.get_mutable_context()), x0)
        _set_integrator(simulator, 1e-11)
        simulator.AdvanceTo(duration)
        x_dut = log.FindLog(simulator.get_context())
        saturation = sat_log.FindLog(simulator.get_context()).data()[:, -1]

        builder = DiagramBuilder()
        plant = builder.AddSystem(MultibodyPlant(time_step=0.0))
        body = plant.AddRigidBody("body", SpatialInertia.MakeFromCentralInertia(
            params.mass, np.zeros(3), RotationalInertia(*np.diag(params.inertia),
                                                         params.inertia[0, 1],
                                                         params.inertia[0, 2],
                                                         params.inertia[1, 2])))
        plant.mutable_gravity_field().set_gravity_vector([0, 0, -params.gravity])
        plant.Finalize()
        profile2 = builder.AddSystem(ThrustProfile(gamma0, amplitude, omega))
        forces = builder.AddSystem(RotorForces(params, body))
        builder.Connect(profile2.GetOutputPort("gamma"), forces.get_input_port(0))
        builder.Connect(plant.get_body_poses_output_port(), forces.get_input_port(1))
        builder.Connect(forces.get_output_port(),
                        plant.get_applied_spatial_force_input_port())
        mbp_log = LogVectorOutput(plant.get_state_output_port(), builder, 0.01)
        diagram = builder.Build()
        simulator = Simulator(diagram)
        plant_context = plant.GetMyMutableContextFromRoot(simulator.get_mutable_context())
        R_WB = RotationMatrix(Quaternion(x0[gm.Q_WB]))
        plant.SetFreeBodyPose(plant_context, body, RigidTransform(R_WB, x0[gm.P_WB]))
        plant.SetFreeBodySpatialVelocity(plant_context, body, SpatialVelocity(R_WB @ w0, v0))
        _set_integrator(simulator, 1e-11)
        simulator.AdvanceTo(duration)
        x_mbp = mbp_log.FindLog(simulator.get_context())
        return params, x_dut, x_mbp, saturation

    def _compare(self, robot, amplitude, omega, min_angle, min_distance):
        params, dut_log, mbp_log, saturation = self._fly(robot, amplitude, omega)
        np.testing.assert_allclose(dut_log.sample_times(), mbp_log.sample_times())
        x = dut_log.data().T
        s = mbp_log.data().T
        self.assertEqual(len(x), 201)
        p_err = np.linalg.norm(x[:, gm.P_WB] - s[:, 4:7], axis=1)
        angle_err = _angle_between(x[:, gm.Q_WB], s[:, 0:4])
        np.testing.assert_array_less(p_err, 1e-6)
        np.testing.assert_array_less(angle_err, 1e-6)
        # The manoeuvre is not trivial: it turns and travels.
        turned = _angle_between(x[0, gm.Q_WB], x[:, gm.Q_WB])
        self.assertGreater(turned.max(), min_angle)
        self.assertGreater(np.linalg.norm(x[-1, gm.P_WB] - x[0, gm.P_WB]), min_distance)
        # And the rotors stayed inside their limits (no clamp changed anything).
        gamma = x[:, gm.gamma_slice(params.n)]
        self.assertTrue(np.all(gamma > params.gamma_min) and np.all(gamma < params.gamma_max))
        np.testing.assert_array_equal(saturation, [0.0, 0.0, 0.0])

    def test_quadrotor_manoeuvre(self):
        self._compare("quadrotor", amplitude=[0.4, -0.25, 0.3, 0.2],
                      omega=[4.0, 5.0, 6.0, 3.0], min_angle=1.0, min_distance=1.0)

    def test_hexarotor_manoeuvre(self):
        self._compare("hexarotor", amplitude=[0.5, -0.3, 0.4, 0.2, -0.4, 0.3],
                      omega=[4.0, 5.0, 6.0, 3.0, 7.0, 2.0], min_angle=1.0, min_distance=1.0)


@pytest.mark.slow
class TestLongIntegration(unittest.TestCase):
    def test_quaternion_stays_unit_over_60_s(self):
        """Torque-free tumbling for 60 s. With the plant's projection (default, every
        10 ms) and Drake's default integrator; and without it, where (3b) alone keeps
        |q| = 1 up to the integrator's accuracy. Samples fall between projections.
        The rigid body also keeps its angular momentum (in W) and kinetic energy."""
        base = load_robot("hexarotor").params()
        params = dataclasses.replace(base, object_mass=0.0)
        for saturation_period, accuracy in ((0.01, None), (0.0, 1e-9)):
            builder = DiagramBuilder()
            dut = builder.AddSystem(GtmrPlant(params, saturation_period=saturation_period,
                                              physical_limits=False))
            zero = builder.AddSystem(_Zero(params.n))
            builder.Connect(zero.get_output_port(), dut.get_u_r_input_port())
            log = LogVectorOutput(dut.get_state_output_port(), builder, 0.0997)
            diagram = builder.Build()
            simulator = Simulator(diagram)
            if accuracy is not None:
                _set_integrator(simulator, accuracy, max_step=0.1)
            context = dut.GetMyMutableContextFromRoot(simulator.get_mutable_context())
            x0 = np.zeros(gm.state_size(params.n))
            x0[gm.Q_WB] = quat_normalize([0.3, -0.5, 0.2, 0.7])
            x0[gm.W_BB] = [2.0, -3.0, 1.5]  # rad/s, near the unstable middle axis too
            dut.set_state(context, x0)
            simulator.AdvanceTo(60.0)
            x = log.FindLog(simulator.get_context()).data().T
            self.assertGreater(len(x), 600)
            np.testing.assert_allclose(np.linalg.norm(x[:, gm.Q_WB], axis=1), 1.0, atol=1e-6)
            R = quat_to_rotation(x[:, gm.Q_WB])
            w = x[:, gm.W_BB]
            L_W = np.einsum("kij,jl,kl->ki", R, params.inertia, w)
            energy = 0.5 * np.einsum("ki,ij,kj->k", w, params.inertia, w)
            np.testing.assert_allclose(L_W, np.broadcast_to(L_W[0], L_W.shape), atol=2e-4)
            np.testing.assert_allclose(energy, energy[0], rtol=1e-3)
            # It tumbled: the body rates changed direction.
            self.assertGreater(np.ptp(w[:, 0]), 1.0)


class _Zero(LeafSystem):
    def __init__(self, n):
        super().__init__()
        self.DeclareVectorOutputPort("zero", n, lambda c, o: o.SetFromVector(np.zeros(n)))


class TestPhysicalRotors(unittest.TestCase):
    def _run(self, u, gamma0, duration=0.5, period=0.002):
        params = load_robot("quadrotor").params()
        dut = GtmrPlant(params, saturation_period=period)
        context = dut.CreateDefaultContext()
        x = gm.hover_state(params)
        x[gm.gamma_slice(4)] = gamma0
        dut.set_state(context, x)
        dut.get_u_r_input_port().FixValue(context, u)
        simulator = Simulator(dut, context)
        simulator.AdvanceTo(duration)
        return params, dut, context

    def test_thrust_stays_in_bounds_and_clamps_are_counted(self):
        # Rotor 0 pushed up at 40 N/s from 7 N (inside (20b) there, 84 N/s):
        # hits 8 N after 0.025 s, then held. Rotor 1 pulled down at 100 N/s
        # from 2 N: beyond the bound (45 N/s at 2 N), so the motor spins down
        # at its limit to γ_min, then held. Rotors 2, 3 unchanged.
        u = np.array([40.0, -100.0, 0.0, 0.0])
        params, dut, context = self._run(u, [7.0, 2.0, 3.0, 3.0])
        gamma = dut.get_state(context)[gm.gamma_slice(4)]
        np.testing.assert_allclose(gamma, [8.0, params.gamma_min[1], 3.0, 3.0], atol=1e-12)
        low, high, worst = dut.get_rotor_saturation_output_port().Eval(context)
        # 250 samples at 500 Hz (t = 0, 0.002, …, 0.498): rotor 1 is clamped in every
        # one (rate limit, then bound) -> 250 low; rotor 0 from t = 0.025 s on -> ~238 high.
        self.assertEqual(low, 250)
        self.assertEqual(high, 250 - 13)
        self.assertEqual(worst, 100.0)

    def test_rate_within_limits_is_applied_exactly(self):
        params = load_robot("quadrotor").params()
        dut = GtmrPlant(params)
        # The quadrotor's motor at 3 N: 2 √(c_f 3 N) 4500 rad/s², c_f = 1.25e-5.
        bound = 2.0 * np.sqrt(1.25e-5 * 3.0) * 4500.0
        np.testing.assert_allclose(dut.applied_rate(np.full(4, 3.0), [54.0, -54.0, 56.0, -56.0]),
                                   [54.0, -54.0, bound, -bound], rtol=1e-12)
        self.assertTrue(54.0 < bound < 56.0)
        # At a thrust bound only the way back in.
        at_bounds = np.array([params.gamma_max[0], params.gamma_min[1], params.gamma_max[2],
                              params.gamma_min[3]])
        np.testing.assert_allclose(dut.applied_rate(at_bounds, [1.0, -1.0, -1.0, 1.0]),
                                   [0, 0, -1.0, 1.0])

    def test_saturating_manoeuvre_never_exceeds_the_rate_bounds(self):
        # Full up, full down, beyond (20b) all the time: the thrust follows the
        # motor's ω̇ limit, √γ linear in time, never faster than γ̇(γ).
        params = load_robot("quadrotor").params()
        dut = GtmrPlant(params)
        context = dut.CreateDefaultContext()
        x = gm.hover_state(params)
        gamma0 = np.array([0.5, 2.0, 4.0, 7.5])
        x[gm.gamma_slice(4)] = gamma0
        dut.set_state(context, x)
        simulator = Simulator(dut, context)
        period, t, expected = 0.002, 0.0, gamma0
        for u in ([300.0, 300.0, -300.0, -300.0], [-300.0, 300.0, 300.0, -300.0]):
            dut.get_u_r_input_port().FixValue(context, u)
            previous = dut.get_state(context)[gm.gamma_slice(4)].copy()
            for _ in range(40):
                t += period
                simulator.AdvanceTo(t)
                gamma = dut.get_state(context)[gm.gamma_slice(4)].copy()
                rate = (gamma - previous) / period
                # γ is monotone over the step: its bounds are widest at its ends.
                lo = np.minimum(*(rotors.rotor_rate_bounds(g, params)[0] for g in (gamma, previous)))
                hi = np.maximum(*(rotors.rotor_rate_bounds(g, params)[1] for g in (gamma, previous)))
                self.assertTrue(np.all(rate <= hi + 1e-6) and np.all(rate >= lo - 1e-6),
                                (t, rate, lo, hi))
                previous = gamma
            expected = rotors.held_thrust(expected, np.array(u), 40 * period, params)
            # The closed form against the integrator (its error, ~1e-5).
            np.testing.assert_allclose(gamma, expected, rtol=1e-4)
        self.assertTrue(np.all(gamma >= params.gamma_min) and np.all(gamma <= params.gamma_max))

    def test_no_clamp_no_count(self):
        params, dut, context = self._run(np.array([5.0, -5.0, 5.0, -5.0]),
                                         [3.0, 3.0, 3.0, 3.0], duration=0.2)
        np.testing.assert_array_equal(dut.get_rotor_saturation_output_port().Eval(context),
                                      [0, 0, 0])
        np.testing.assert_allclose(dut.get_state(context)[gm.gamma_slice(4)],
                                   [4.0, 2.0, 4.0, 2.0], atol=1e-9)


class TestSaturationCount(unittest.TestCase):
    def test_compiled_count_and_clip_equal_the_formula(self):
        # `_count_and_clip_into` against its formula in numpy: e = u − the
        # applied rate, counted below −tol and above tol, the largest |e|
        # kept, γ clipped to its bounds; on commands and thrusts drawn inside
        # and far outside the rotors' limits.
        from handover.robot.plant import _CLAMP_TOLERANCE, _count_and_clip_into
        params = load_robot("quadrotor").params()
        k = params.kernel_constants
        rng = np.random.default_rng(3)
        counts, expected = np.zeros(3), np.zeros(3)
        clamped = 0
        for _ in range(300):
            gamma = rng.uniform(params.gamma_min - 1.0, params.gamma_max + 1.0)
            u = rng.uniform(-400.0, 400.0, 4) * rng.choice([0.01, 1.0], 4)
            excess = u - rotors.applied_rotor_rate(gamma, u, params)
            expected[0] += np.count_nonzero(excess < -_CLAMP_TOLERANCE)
            expected[1] += np.count_nonzero(excess > _CLAMP_TOLERANCE)
            expected[2] = max(expected[2], float(np.max(np.abs(excess))))
            clipped = np.clip(gamma, params.gamma_min, params.gamma_max)
            clamped += np.count_nonzero(clipped != gamma)
            _count_and_clip_into(gamma, u, k.rotor_limits, k.motor, _CLAMP_TOLERANCE, counts)
            np.testing.assert_array_equal(gamma, clipped)
            np.testing.assert_array_equal(counts, expected)
        self.assertGreater(expected[0], 50)
        self.assertGreater(expected[1], 50)
        self.assertGreater(clamped, 50)
