"""The ArUco human estimator on frames of the REAL renderer, with the REAL detector."""

import logging
import unittest

import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.math import RotationMatrix
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource
from pydrake.systems.sensors import ImageRgba8U
import pytest

from clone_check import assert_clone_reproduces
from handover.perception.aruco import AddHumanPerception, ArucoHumanEstimator
from handover.perception.camera import AddRobotCamera, CameraConfig
from handover.perception.marker_fit import ArucoEstimatorConfig, rgba_to_gray
from handover.faults import FaultBursts
from handover.robot.model import hover_state
from handover.perception.human_filter import MEASUREMENT_SIZE, HumanMeasurement
from handover.human.body import HumanModelConfig
from handover.human.visual import AddHumanVisual
from handover.human.walker import HumanWalker
from handover.robot.config import AddGtmrVisual, load_robot
from handover.rotations import wrap_angle


class Scene:
    """Robot (hovering, its camera) and person in one SceneGraph; both posed by inputs."""

    def __init__(self, camera: CameraConfig, config: ArucoEstimatorConfig | None = None):
        self.robot = load_robot("quadrotor")
        self.params = self.robot.params()
        self.human = HumanModelConfig()
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        robot_pose = AddGtmrVisual(builder, scene_graph, self.robot)
        visual = AddHumanVisual(builder, scene_graph, self.human)
        self.camera = AddRobotCamera(builder, scene_graph, self.params, camera)
        self.dut = builder.AddSystem(ArucoHumanEstimator(self.params, camera, self.human,
                                                         config))
        builder.Connect(self.camera.color_image, self.dut.get_color_image_input_port())
        builder.ExportInput(robot_pose.get_input_port(), "robot_pose")
        builder.ExportInput(visual.state_input, "human_state")
        builder.ExportInput(visual.hand_target_input, "hand_target")
        builder.ExportInput(self.dut.get_robot_state_input_port(), "robot_state_estimate")
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.dut_context = self.dut.GetMyContextFromRoot(self.context)
        self.diagram.GetInputPort("hand_target").FixValue(self.context, [0.0, 0.0, 0.0, 0.0])

    def pose(self, x_r, x_h, x_r_estimate=None):
        """Poses the robot (true x_r) and the person (x_h); the estimator reads
        x_r_estimate (default: the truth)."""
        x_r = np.asarray(x_r)
        self.diagram.GetInputPort("robot_pose").FixValue(
            self.context, np.concatenate([x_r[3:7], x_r[0:3]]))
        self.diagram.GetInputPort("human_state").FixValue(self.context, x_h)
        self.diagram.GetInputPort("robot_state_estimate").FixValue(
            self.context, x_r if x_r_estimate is None else x_r_estimate)

    def measure(self):
        """Runs the estimator's camera-tick update once; returns the measurement."""
        values = self.dut.EvalUniquePeriodicDiscreteUpdate(self.dut_context)
        return HumanMeasurement(values.get_vector(0).CopyToVector())

    def image(self):
        return self.camera.color_image.Eval(
            self.camera.color_image.get_system().GetMyContextFromRoot(self.context))


def human_in_front(x_r, params, distance, relative_yaw, lateral=0.0):
    """x_h of a person `distance` m in front of the camera (along x_B), turned
    by `relative_yaw` from facing it, shoulders 0.2 m above the camera (which
    is then level with the chest marker, where a handover happens)."""
    yaw_B = 2.0 * np.arctan2(x_r[6], x_r[3])
    R_WB = RotationMatrix.MakeZRotation(yaw_B)
    p_WS = x_r[0:3] + R_WB.matrix() @ params.p_BS
    p = p_WS + R_WB.matrix() @ [distance, lateral, 0.0]
    p[2] = p_WS[2] + 0.2
    return np.array([*p, wrap_angle(yaw_B + np.pi + relative_yaw)])


class TestArucoEstimator(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.camera = CameraConfig()  # the configured default: 640x480
        cls.scene = Scene(cls.camera)

    def render_grid(self, distances, yaws_deg):
        """Measures the person at each (distance, relative yaw); returns rows of
        (distance, yaw_deg, position error, yaw error (deg), n_markers, σ_p, σ_ψ (deg))."""
        scene = self.scene
        x_r = hover_state(scene.params, p_WB=(0.5, -1.0, 1.6), yaw=0.3)
        rows = []
        for distance in distances:
            for yaw_deg in yaws_deg:
                x_h = human_in_front(x_r, scene.params, distance, np.radians(yaw_deg),
                                     lateral=0.1 * np.sign(yaw_deg))
                scene.pose(x_r, x_h)
                m = scene.measure()
                self.assertEqual(m.valid, 1.0, f"no measurement at {distance} m, {yaw_deg}°")
                e_p = np.linalg.norm(np.array(m[0:3]) - x_h[0:3])
                e_psi = np.degrees(abs(wrap_angle(m.psi - x_h[3])))
                rows.append((distance, yaw_deg, e_p, e_psi, m.n_markers,
                             m.sigma_position, np.degrees(m.sigma_yaw)))
                print(f"aruco {distance:.0f} m {yaw_deg:+3d}°: position error "
                      f"{100 * e_p:.1f} cm (σ {100 * m.sigma_position:.1f}), yaw error "
                      f"{e_psi:.2f}° (σ {np.degrees(m.sigma_yaw):.2f}), "
                      f"{m.n_markers:.0f} marker(s)")
        return rows

    def test_rendered_poses(self):
        """Distance 1-4 m, relative yaw -60..60 deg: trunk position ≤ 3 cm within
        3 m and ≤ 6 cm at 4 m, yaw ≤ 3° (issue 4), near-frontal views included
        (the chest's two angled plates make them well-posed)."""
        rows = self.render_grid((1.0, 2.0, 3.0, 4.0), (-60, -45, -30, -15, 0, 15, 30, 45, 60))
        for distance, yaw_deg, e_p, e_psi, n, s_p, s_psi in rows:
            bound = 0.03 if distance <= 3.0 else 0.06
            self.assertLessEqual(e_p, bound, f"{distance} m, {yaw_deg}°")
            self.assertLessEqual(e_psi, 3.0, f"{distance} m, {yaw_deg}°")

    def test_random_poses(self):
        """Poses drawn at random over the whole range (issue 20): distance
        1-4 m, relative yaw ±60°, lateral offset up to 0.3 of the distance
        (the person anywhere across the frame), shoulders ±0.2 m off the
        camera's height, the robot at any yaw: trunk position ≤ 3 cm within
        3 m and ≤ 6 cm to 4 m, yaw ≤ 3°, at every pose."""
        scene = self.scene
        rng = np.random.default_rng(2026)
        misses = []
        for _ in range(100):
            distance = rng.uniform(1.0, 4.0)
            yaw_deg = rng.uniform(-60.0, 60.0)
            lateral = rng.uniform(-0.3, 0.3) * distance
            x_r = hover_state(scene.params, p_WB=(0.5, -1.0, 1.6), yaw=rng.uniform(-np.pi, np.pi))
            x_h = human_in_front(x_r, scene.params, distance, np.radians(yaw_deg), lateral)
            x_h[2] += rng.uniform(-0.2, 0.2)
            scene.pose(x_r, x_h)
            m = scene.measure()
            where = f"{distance:.2f} m, {yaw_deg:+.0f}°, lateral {lateral:+.2f} m"
            if m.valid != 1.0:
                misses.append(f"{where}: no measurement")
                continue
            e_p = np.linalg.norm(np.array(m[0:3]) - x_h[0:3])
            e_psi = np.degrees(abs(wrap_angle(m.psi - x_h[3])))
            if e_p > (0.03 if distance <= 3.0 else 0.06) or e_psi > 3.0:
                misses.append(f"{where}: {100 * e_p:.1f} cm, {e_psi:.1f}°")
        self.assertEqual(misses, [])

    def test_badly_fitting_marker_is_dropped(self):
        # 2 m, turned 30°: both chest plates and the head's side plate are
        # seen. Shift the head marker's corners by 6 px (as a partial
        # occlusion or a bad corner refinement would): the joint fit misses
        # the gate, that marker is dropped and the chest plates measure.
        scene = self.scene
        x_r = hover_state(scene.params, p_WB=(0.5, -1.0, 1.6), yaw=0.3)
        x_h = human_in_front(x_r, scene.params, 2.0, np.radians(-30.0), lateral=-0.1)
        scene.pose(x_r, x_h)
        pipeline = scene.dut.pipeline
        found = pipeline.detect(rgba_to_gray(scene.image()))
        self.assertEqual(sorted(found), [0, 1, 4])
        clean = pipeline.estimate_from_detections(found, scene.dut.X_WS(x_r))
        self.assertEqual(sorted(clean.ids), [0, 1, 4])
        found[4] = found[4] + np.array([6.0, 0.0])
        estimate = pipeline.estimate_from_detections(found, scene.dut.X_WS(x_r))
        self.assertIsNotNone(estimate)
        self.assertEqual(sorted(estimate.ids), [0, 1])
        np.testing.assert_allclose(estimate.p_WHt, x_h[:3], atol=0.03)
        self.assertLess(abs(wrap_angle(estimate.psi - x_h[3])), np.radians(3.0))

    def test_uses_the_estimated_robot_pose(self):
        # The estimate is 5 cm off along y_W: so is the measurement (camera ->
        # world goes through the ESTIMATED pose).
        scene = self.scene
        x_r = hover_state(scene.params, p_WB=(0.0, 0.0, 1.6), yaw=0.0)
        x_h = human_in_front(x_r, scene.params, 2.0, np.radians(45.0))
        x_r_estimate = x_r.copy()
        x_r_estimate[1] += 0.05
        scene.pose(x_r, x_h)
        truth_based = scene.measure()
        scene.pose(x_r, x_h, x_r_estimate)
        m = scene.measure()
        np.testing.assert_allclose(np.array(m[0:3]) - truth_based[0:3], [0.0, 0.05, 0.0],
                                   atol=1e-9)

    def test_no_marker_frames(self):
        """The person out of view, a black image, a NaN robot state: no
        measurement and no exception."""
        scene = self.scene
        x_r = hover_state(scene.params, p_WB=(0.0, 0.0, 1.6), yaw=0.0)
        # The person far to the side: out of the camera's view.
        scene.pose(x_r, human_in_front(x_r, scene.params, 2.0, 0.0, lateral=3.0))
        m = scene.measure()
        self.assertEqual(m.valid, 0.0)
        self.assertTrue(np.all(np.isfinite(m[:])))
        h, w = self.camera.height, self.camera.width
        # Through the system with a black image on its input.
        dut = scene.dut
        context = dut.CreateDefaultContext()
        dut.get_color_image_input_port().FixValue(context, ImageRgba8U(w, h))
        dut.get_robot_state_input_port().FixValue(context, x_r)
        m = HumanMeasurement(dut.EvalUniquePeriodicDiscreteUpdate(context)
                             .get_vector(0).CopyToVector())
        self.assertEqual(m.valid, 0.0)
        # A NaN robot state: no measurement, no exception.
        dut.get_robot_state_input_port().FixValue(context, np.full(x_r.size, np.nan))
        with self.assertLogs("handover.perception.aruco", logging.WARNING):
            m = HumanMeasurement(dut.EvalUniquePeriodicDiscreteUpdate(context)
                                 .get_vector(0).CopyToVector())
        self.assertEqual(m.valid, 0.0)
        self.assertEqual(MEASUREMENT_SIZE, 14)


class TestInjectedFaults(unittest.TestCase):
    """Frames and markers lost in bursts (the `marker_dropouts` family)."""

    def measure_at(self, camera: CameraConfig, t: float):
        scene = Scene(camera)
        x_r = hover_state(scene.params, p_WB=(0.5, -1.0, 1.6), yaw=0.3)
        # 2 m, turned 30°: markers 0, 1 (chest plates) and 4 (head side) seen.
        scene.pose(x_r, human_in_front(x_r, scene.params, 2.0, np.radians(-30.0),
                                       lateral=-0.1))
        scene.context.SetTime(t)
        return scene

    def test_lost_frames_and_markers(self):
        # A burst from a few ms after `start_after_s` for 60 s, so t = 1 s is in it.
        burst = dict(rate_hz=100.0, duration_s=[60.0, 60.0], start_after_s=0.5)
        scene = self.measure_at(CameraConfig(), 1.0)
        self.assertEqual(scene.measure().n_markers, 3)

        scene = self.measure_at(CameraConfig(frame_loss=FaultBursts(**burst)), 1.0)
        with self.assertLogs("handover.perception.aruco", logging.WARNING) as logs:
            m = scene.measure()
        self.assertEqual(m.valid, 0.0)
        self.assertTrue(np.all(np.isfinite(m[:])))
        self.assertIn("frame lost", "".join(logs.output))
        # Before the burst the same estimator measures.
        scene.context.SetTime(0.4)
        self.assertEqual(scene.measure().valid, 1.0)

        scene = self.measure_at(CameraConfig(marker_loss=FaultBursts(**burst)), 1.0)
        with self.assertLogs("handover.perception.aruco", logging.WARNING) as logs:
            self.assertEqual(scene.measure().valid, 0.0)
        self.assertIn("markers [0, 1, 4] lost", "".join(logs.output))

        # Half of the markers on average: over frames of a burst, some
        # frames measure with fewer markers, and never with more.
        scene = self.measure_at(CameraConfig(marker_loss=FaultBursts(
            **burst, probability=0.5)), 1.0)
        counts = []
        for k in range(12):
            scene.context.SetTime(1.0 + k / 60.0)
            m = scene.measure()
            counts.append(m.n_markers if m.valid else 0)
        self.assertTrue(set(counts) <= {0, 1, 2, 3}, counts)
        self.assertLess(np.mean(counts), 3.0)
        self.assertGreater(np.mean(counts), 0.0)


class TestClonedContext(unittest.TestCase):
    def test_a_cloned_context_reproduces_the_next_frames(self):
        """Markers lost at random (each frame's draw from the seed and the
        frame's index): the original and a clone, advanced alike, measure
        alike; the rate-limited log, outside the Context, changes nothing."""
        burst = FaultBursts(rate_hz=100.0, duration_s=[60.0, 60.0], probability=0.5)
        scene = Scene(CameraConfig(width=320, height=240, marker_loss=burst))
        x_r = hover_state(scene.params, p_WB=(0.5, -1.0, 1.6), yaw=0.3)
        scene.pose(x_r, human_in_front(x_r, scene.params, 1.5, np.radians(-30.0),
                                       lateral=-0.1))
        with self.assertLogs("handover.perception.aruco", logging.WARNING) as logs:
            _, clone = assert_clone_reproduces(
                self, scene.diagram, scene.context, t_split=0.2, duration=0.1,
                ports=[scene.dut.get_measurement_output_port()])
        self.assertIn("lost", "".join(logs.output))
        self.assertAlmostEqual(HumanMeasurement(scene.dut.get_measurement_output_port().Eval(
            scene.dut.GetMyContextFromRoot(clone))).time, 0.3, places=9)


class TestDebugImage(unittest.TestCase):
    def test_debug_image_draws_markers(self):
        camera = CameraConfig(width=320, height=240)
        scene = Scene(camera, ArucoEstimatorConfig(debug_image=True))
        x_r = hover_state(scene.params, p_WB=(0.0, 0.0, 1.6), yaw=0.0)
        scene.pose(x_r, human_in_front(x_r, scene.params, 1.2, 0.0))
        # The camera tick at t = 0 runs when the simulator passes it.
        Simulator(scene.diagram, scene.context).AdvanceTo(1e-3)
        debug = scene.dut.get_debug_image_output_port().Eval(scene.dut_context)
        raw = np.asarray(scene.image().data)[:, :, :3]
        drawn = np.asarray(debug.data)[:, :, :3]
        m = HumanMeasurement(scene.dut_context.get_discrete_state(0).get_value())
        self.assertEqual(m.valid, 1.0)
        # drawDetectedMarkers paints green borders: pixels changed, green ones.
        changed = np.any(drawn != raw, axis=-1)
        self.assertGreater(changed.sum(), 50)
        self.assertGreater(np.sum(drawn[changed][:, 1] > 200), 20)
        self.assertEqual(rgba_to_gray(debug).shape, (240, 320))


@pytest.mark.slow
class TestPerceptionChain(unittest.TestCase):
    def test_walking_person_tracked_in_a_diagram(self):
        """Walker -> body geometry -> onboard camera -> ArUco -> filter, simulated.

        The person, 2.5 m in front of a hovering robot and turned 30° from it,
        walks sideways at 0.3 m/s while turning at -0.15 rad/s, so that it
        passes through the near-frontal views whose single-frame yaw is weak
        and the 20-30° views where a lone chest marker's mirror pose competes
        (the filter picks the hypothesis that agrees with its prediction).
        After 1 s the filter's x_h is within 5 cm and 6° (measured: 1.4 cm,
        5.1° while near-frontal), its v within 0.15 m/s, its Ω within
        0.25 rad/s and 0.05 rad/s on average (3 s, 180 rendered frames)."""
        robot = load_robot("quadrotor")
        params = robot.params()
        human = HumanModelConfig()
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        robot_pose = AddGtmrVisual(builder, scene_graph, robot)
        x_r = hover_state(params, p_WB=(0.0, 0.0, 1.6), yaw=0.0)
        p_WS = x_r[0:3] + params.p_BS
        x_h0 = np.array([p_WS[0] + 2.5, p_WS[1], p_WS[2] + 0.2, np.pi + np.radians(30.0)])
        u_h = np.array([0.0, 0.3, 0.0, -0.15])
        walker = builder.AddSystem(HumanWalker(x_h0))
        builder.Connect(builder.AddSystem(ConstantVectorSource(u_h)).get_output_port(),
                        walker.get_u_input_port())
        visual = AddHumanVisual(builder, scene_graph, human)
        builder.Connect(walker.get_state_output_port(), visual.state_input)
        builder.Connect(builder.AddSystem(ConstantVectorSource(np.zeros(4))).get_output_port(),
                        visual.hand_target_input)
        builder.Connect(builder.AddSystem(ConstantVectorSource(
            np.concatenate([x_r[3:7], x_r[0:3]]))).get_output_port(), robot_pose.get_input_port())
        state = builder.AddSystem(ConstantVectorSource(x_r))  # perfect robot estimate
        dut = AddHumanPerception(builder, scene_graph, params, state.get_output_port(),
                                 human=human)
        diagram = builder.Build()
        simulator = Simulator(diagram)
        context = simulator.get_mutable_context()
        rows = []
        for k in range(1, 31):
            simulator.AdvanceTo(0.1 * k)
            x_true = walker.get_state_output_port().Eval(walker.GetMyContextFromRoot(context))
            rows.append((0.1 * k, x_true.copy(),
                         dut["x_h"].Eval(dut["filter"].GetMyContextFromRoot(context)).copy(),
                         dut["u_h"].Eval(dut["filter"].GetMyContextFromRoot(context)).copy()))
        omega = np.array([u[3] for t, _, _, u in rows if t >= 1.0])
        print("chain: yaw rate estimate", np.round(omega, 3))
        for t, x_true, x_est, u_est in rows:
            if t < 1.0:
                continue
            np.testing.assert_array_less(np.linalg.norm(x_est[:3] - x_true[:3]), 0.05, f"t={t}")
            self.assertLess(np.degrees(abs(wrap_angle(x_est[3] - x_true[3]))), 6.0, f"t={t}")
            np.testing.assert_allclose(u_est[:3], u_h[:3], atol=0.15, err_msg=f"t={t}")
            # Ω: the yaw biases of near-frontal frames show up as rate errors.
            np.testing.assert_allclose(u_est[3], u_h[3], atol=0.25, err_msg=f"t={t}")
        np.testing.assert_allclose(omega.mean(), u_h[3], atol=0.05)
        status = dut["filter"].get_status_output_port().Eval(
            dut["filter"].GetMyContextFromRoot(context))
        self.assertEqual(status[0], 1.0)


if __name__ == "__main__":
    unittest.main()
