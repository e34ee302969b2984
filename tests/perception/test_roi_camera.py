"""The cropping camera (perception/roi_camera.py): its region holds every
marker that faces the camera, and its frames give the same detections and estimates as Drake's
RgbdSensor on the same scenes."""

import dataclasses
import unittest

import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder

from handover.human.body import HumanModelConfig, marker_table
from handover.human.visual import AddHumanVisual
from handover.config import ConfigError, validate_tree
from handover.perception.camera import (REGION_QUANTUM_PX, AddRobotCamera, CameraConfig,
                                        CropConfig, find_body_frame_id, intrinsics,
                                        region_quantum, with_region_quantum)
from handover.perception.human_filter import HumanFilterStatus
from handover.perception.marker_fit import MarkerTrunkEstimator, rgba_to_gray
from handover.perception.render_geometry import NOTHING_IN_VIEW, UNBOUNDED
from handover.perception.roi_camera import (BACKGROUND_RGBA, RoiCamera, facing_marker_points,
                                            marker_faces_Ht, marker_points_Ht, marker_region,
                                            region_from_edges, region_render_camera,
                                            region_uncertainty, rendered_region)
from handover.robot.config import AddGtmrVisual, load_robot
from handover.robot.model import hover_state
from handover.rotations import wrap_angle

CROP = CameraConfig(crop=CropConfig(enabled=True))


def person_ahead(X_WS: RigidTransform, distance: float, lateral: float, yaw: float):
    """x_h of a person `distance` ahead of the camera, facing it turned by `yaw`."""
    p = X_WS.translation()
    return np.array([p[0] + distance, p[1] + lateral, p[2] + 0.2, wrap_angle(np.pi + yaw)])


class TestRegionQuantum(unittest.TestCase):
    def test_the_engines_unless_configured(self):
        crop = CropConfig()
        self.assertIsNone(crop.quantum_px)
        self.assertEqual(region_quantum(crop, "RenderEngineVtk"),
                         REGION_QUANTUM_PX["RenderEngineVtk"])
        self.assertEqual(region_quantum(crop, "RenderEngineGl"),
                         REGION_QUANTUM_PX["RenderEngineGl"])
        self.assertEqual(region_quantum(crop, "none"), 32)
        self.assertEqual(region_quantum(CropConfig(quantum_px=16), "RenderEngineVtk"), 16)
        self.assertEqual(with_region_quantum(CROP, "RenderEngineVtk").crop.quantum_px, 4)
        self.assertIsNone(CROP.crop.quantum_px)  # not changed
        for bad in (0, 257, 8.5, "32"):
            with self.assertRaisesRegex(ConfigError, "quantum_px"):
                validate_tree(CropConfig(quantum_px=bad))

    def test_a_finer_quantum_renders_no_more(self):
        rng = np.random.default_rng(9)
        points = marker_points_Ht(HumanModelConfig())
        X_WS = RigidTransform(RotationMatrix.MakeYRotation(np.pi / 2)
                              @ RotationMatrix.MakeZRotation(-np.pi / 2), [0, 0, 1.6])
        coarse, fine = (dataclasses.replace(CROP, crop=CropConfig(quantum_px=q))
                        for q in (32, 4))
        for _ in range(30):
            x_h = person_ahead(X_WS, rng.uniform(0.8, 4.0), rng.uniform(-0.5, 0.5),
                               rng.uniform(-1.0, 1.0))
            a = marker_region(coarse, X_WS, x_h, points, 0.03)
            b = marker_region(fine, X_WS, x_h, points, 0.03)
            self.assertLessEqual(b[2] * b[3], a[2] * a[3])
            self.assertLessEqual(b[2], a[2])
            self.assertLessEqual(b[3], a[3])


class TestRenderedRegion(unittest.TestCase):
    """`region_from_edges` and `rendered_region`: what a frame renders of a
    region, given where its scene's geometry can be."""

    def test_the_region_covers_the_box_and_the_principal_point(self):
        fx, fy, cx, cy = intrinsics(CROP)
        rng = np.random.default_rng(7)
        for k in range(3000):
            camera = with_region_quantum(CROP, ("RenderEngineVtk", "RenderEngineGl")[k % 2])
            quantum = camera.crop.quantum_px
            # Half-pixel edges (a region's own) and any others.
            u = np.sort(rng.uniform(-60, 700, 2))
            v = np.sort(rng.uniform(-60, 540, 2))
            if k % 3 == 0:
                u, v = np.round(u) + 0.5, np.round(v) + 0.5
            region = region_from_edges(camera, u[0], u[1], v[0], v[1], cover=True)
            if u[1] < -0.5 or u[0] > CROP.width - 0.5 or v[1] < -0.5 or v[0] > CROP.height - 0.5:
                continue  # misses the image, but for the principal point
            x0, y0, w, h = region
            self.assertTrue(0 <= x0 and x0 + w <= CROP.width and 0 <= y0
                            and y0 + h <= CROP.height, region)
            for extent, full in ((w, CROP.width), (h, CROP.height)):
                self.assertTrue(extent % quantum == 0 or extent == full, region)
            # Every pixel the box touches (in the image) is in the region.
            for lo, hi, start, extent, size in ((u[0], u[1], x0, w, CROP.width),
                                                (v[0], v[1], y0, h, CROP.height)):
                first = max(int(np.floor(lo + 0.5)), 0)
                last = min(int(np.ceil(hi - 0.5)), size - 1)
                self.assertLessEqual(start, first, (lo, hi, region))
                self.assertGreaterEqual(start + extent - 1, last, (lo, hi, region))
            # Drake accepts its render camera (the principal point inside).
            region_render_camera(camera, "r", 0.5, region)

    def test_what_a_region_renders(self):
        camera = with_region_quantum(CROP, "RenderEngineVtk")
        region = (200, 100, 320, 240)
        self.assertIsNone(rendered_region(camera, region, NOTHING_IN_VIEW))
        self.assertEqual(rendered_region(camera, region, UNBOUNDED), region)
        # A box beside the region: nothing of it can be drawn there.
        self.assertIsNone(rendered_region(camera, region, (540.0, 600.0, 120.0, 200.0)))
        # A box inside: its part of the region, with the principal point.
        x0, y0, w, h = rendered_region(camera, region, (400.0, 480.0, 150.0, 200.0))
        self.assertTrue(x0 <= 319 and x0 + w >= 481 and y0 <= 150 and y0 + h >= 240)
        self.assertLess(w * h, region[2] * region[3])
        # A box holding the region: the region.
        self.assertEqual(rendered_region(camera, region, (-100.0, 900.0, -50.0, 600.0)),
                         region)


class TestMarkerRegion(unittest.TestCase):
    def setUp(self):
        self.points = marker_points_Ht(HumanModelConfig())
        self.X_WS = RigidTransform(RotationMatrix.MakeYRotation(np.pi / 2)
                                   @ RotationMatrix.MakeZRotation(-np.pi / 2), [0, 0, 1.6])

    def test_the_region_holds_every_marker_and_the_principal_point(self):
        fx, fy, cx, cy = intrinsics(CROP)
        rng = np.random.default_rng(4)
        for k in range(60):
            engine = ("RenderEngineVtk", "RenderEngineGl", None)[k % 3]
            camera = with_region_quantum(CROP, engine)
            quantum = camera.crop.quantum_px
            x_h = person_ahead(self.X_WS, rng.uniform(1.5, 4.0), rng.uniform(-0.6, 0.6),
                               rng.uniform(-1.0, 1.0))
            region = marker_region(camera, self.X_WS, x_h, self.points, 0.1)
            self.assertIsNotNone(region)
            x0, y0, w, h = region
            self.assertTrue(0 <= x0 and x0 + w <= CROP.width and 0 <= y0
                            and y0 + h <= CROP.height, region)
            for extent, full in ((w, CROP.width), (h, CROP.height)):
                self.assertTrue(extent % quantum == 0 or extent == full)
            p_S = self.X_WS.inverse().multiply(
                (x_h[:3] + (RotationMatrix.MakeZRotation(x_h[3]).matrix()
                            @ self.points.T).T).T).T
            u, v = fx * p_S[:, 0] / p_S[:, 2] + cx, fy * p_S[:, 1] / p_S[:, 2] + cy
            inside_u = (u >= x0 - 0.5) & (u <= x0 + w - 0.5)
            inside_v = (v >= y0 - 0.5) & (v <= y0 + h - 0.5)
            # Every marker corner that is in the image is in the region.
            in_image = (u >= -0.5) & (u <= CROP.width - 0.5) & (v >= -0.5) & (
                v <= CROP.height - 0.5)
            self.assertTrue(np.all((inside_u & inside_v) | ~in_image))
            self.assertTrue(x0 < cx < x0 + w - 1 and y0 < cy < y0 + h - 1)

    def test_the_uncertainty_grows_beyond_the_pipelines_latency(self):
        crop = CropConfig(position_sigma_m=0.03, unseen_speed=1.5, unseen_turn_rate=2.0,
                          tracking_latency_frames=2.0)
        camera = CameraConfig(rate_hz=60.0, crop=crop)
        # Tracking at the camera's rate (the newest measurement one or two
        # frames old): the tracking uncertainty alone.
        for frames in (0, 1, 2):
            self.assertEqual(region_uncertainty(camera, frames / 60.0), (0.03, 0.0))
        spread, widen = region_uncertainty(camera, 2 / 60 + 0.2)
        self.assertAlmostEqual(spread, 0.03 + 1.5 * 0.2)
        self.assertAlmostEqual(widen, 2.0 * 0.2)
        # The latency is in frames: at 30 Hz two frames are 67 ms.
        slow = dataclasses.replace(camera, rate_hz=30.0)
        self.assertEqual(region_uncertainty(slow, 2 / 30), (0.03, 0.0))
        self.assertAlmostEqual(region_uncertainty(slow, 0.1)[0], 0.03 + 1.5 * (0.1 - 2 / 30))
        # No latency configured: growth from the measurement's time.
        none = dataclasses.replace(camera, crop=dataclasses.replace(
            crop, tracking_latency_frames=0.0))
        self.assertAlmostEqual(region_uncertainty(none, 0.02)[0], 0.03 + 1.5 * 0.02)
        with self.assertRaisesRegex(ConfigError, "tracking_latency_frames"):
            CropConfig(tracking_latency_frames=-1.0).validate()

    def test_full_frame_when_near_or_behind(self):
        near = person_ahead(self.X_WS, 0.6, 0.0, 0.0)  # fills most of the frame
        x0, y0, w, h = marker_region(CROP, self.X_WS, near, self.points, 0.1)
        self.assertGreater(w * h, 0.6 * CROP.width * CROP.height)
        most = CameraConfig(crop=CropConfig(full_fraction=0.6))
        self.assertIsNone(marker_region(most, self.X_WS, near, self.points, 0.1))
        behind = person_ahead(self.X_WS, -2.0, 0.0, 0.0)
        self.assertIsNone(marker_region(CROP, self.X_WS, behind, self.points, 0.1))
        self.assertIsNone(marker_region(CROP, self.X_WS, near, np.zeros((0, 3)), 0.1))
        # Not finite: the full frame, never a region computed from NaN.
        for bad in (np.nan, np.inf):
            x_h = near.copy()
            x_h[0] = bad
            self.assertIsNone(marker_region(CROP, self.X_WS, x_h, self.points, 0.1))

    def test_only_the_markers_facing_the_camera(self):
        human = HumanModelConfig()
        corners, normals = marker_faces_Ht(human)
        faces = [row.face for row in marker_table(human)]
        p_WS = self.X_WS.translation()

        def kept(x_h, widen=0.0):
            points = facing_marker_points(x_h, p_WS, corners, normals, 0.1, widen)
            return {face for face, c in zip(faces, corners)
                    if any(np.allclose(c[0], p) for p in points)}

        # Facing the camera: the chest plates; the ears' plates are edge-on.
        self.assertEqual(kept(person_ahead(self.X_WS, 2.5, 0.0, 0.0)),
                         {"chest_left", "chest_right"})
        # Turned 90° to the right (yaw -90°), the person shows the camera the
        # left side of the head.
        turned = kept(person_ahead(self.X_WS, 2.5, 0.0, -np.pi / 2))
        self.assertIn("left", turned)
        self.assertNotIn("right", turned)
        # Seen from behind, the back.
        self.assertEqual(kept(person_ahead(self.X_WS, 2.5, 0.0, np.pi)) & {
            "chest_left", "chest_right"}, set())
        # Unmeasured long enough to have turned anywhere: every marker.
        self.assertEqual(kept(person_ahead(self.X_WS, 2.5, 0.0, 0.0), widen=np.pi),
                         set(faces))
        # The region of the facing markers is smaller than that of all of them.
        x_h = person_ahead(self.X_WS, 2.0, 0.3, 0.2)
        facing = facing_marker_points(x_h, p_WS, corners, normals, 0.1)
        _, _, w1, h1 = marker_region(CROP, self.X_WS, x_h, facing, 0.03)
        _, _, w2, h2 = marker_region(CROP, self.X_WS, x_h, self.points, 0.03)
        self.assertLess(w1 * h1, w2 * h2)


class TestRoiCameraAgainstRgbdSensor(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        robot = load_robot("quadrotor")
        cls.params = params = robot.params()
        human = HumanModelConfig()
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        robot_pose = AddGtmrVisual(builder, scene_graph, robot)
        visual = AddHumanVisual(builder, scene_graph, human)
        cls.sensor = AddRobotCamera(builder, scene_graph, params, CameraConfig())
        cls.dut = builder.AddSystem(RoiCamera(params, CROP, human, find_body_frame_id(
            scene_graph, "robot_geometry")))
        builder.Connect(scene_graph.get_query_output_port(),
                        cls.dut.GetInputPort("geometry_query"))
        for name, port in [("robot_pose", robot_pose.get_input_port()),
                           ("human_state", visual.state_input),
                           ("hand_target", visual.hand_target_input)]:
            builder.ExportInput(port, name)
        for name in ("x_r", "x_h", "human_status"):
            builder.ExportInput(cls.dut.GetInputPort(name), f"roi_{name}")
        cls.diagram = builder.Build()
        cls.context = cls.diagram.CreateDefaultContext()
        cls.x_r = hover_state(params, p_WB=(0.0, 0.0, 1.6), yaw=0.0)
        cls.X_WS = RigidTransform(RotationMatrix(), cls.x_r[0:3]) @ cls.sensor.X_BS
        cls.pipeline = MarkerTrunkEstimator(human, CameraConfig())

    def frames(self, x_h, tracked=True):
        ctx, d = self.context, self.diagram
        d.GetInputPort("robot_pose").FixValue(ctx, np.concatenate([self.x_r[3:7],
                                                                  self.x_r[0:3]]))
        d.GetInputPort("hand_target").FixValue(ctx, np.zeros(4))
        d.GetInputPort("human_state").FixValue(ctx, x_h)
        d.GetInputPort("roi_x_r").FixValue(ctx, self.x_r)
        d.GetInputPort("roi_x_h").FixValue(ctx, x_h)
        status = np.zeros(len(HumanFilterStatus._fields))
        status[0] = 1.0 if tracked else 0.0
        d.GetInputPort("roi_human_status").FixValue(ctx, status)
        reference = self.sensor.color_image.Eval(
            self.sensor.sensor.GetMyContextFromRoot(ctx))
        dut_ctx = self.dut.GetMyContextFromRoot(ctx)
        image = self.dut.color_image_output_port().Eval(dut_ctx)
        region = self.dut.get_region_output_port().Eval(dut_ctx)
        return np.array(reference.data), np.array(image.data), region

    def test_same_detections_and_estimates_as_the_full_frame(self):
        rng = np.random.default_rng(7)
        cropped = 0
        # Up to ±85°: the markers the crop leaves out as facing away (beyond
        # ~84°) are not detected in the full frame either.
        for _ in range(10):
            x_h = person_ahead(self.X_WS, rng.uniform(1.2, 4.0), rng.uniform(-0.3, 0.3),
                               np.radians(rng.uniform(-85, 85)))
            reference, image, region = self.frames(x_h)
            cropped += region[2] * region[3] < CROP.width * CROP.height
            x0, y0, w, h = (int(v) for v in region)
            outside = np.ones(image.shape[:2], dtype=bool)
            outside[y0:y0 + h, x0:x0 + w] = False
            self.assertTrue(np.all(image[outside] == BACKGROUND_RGBA))  # the clear colour
            found_ref = self.pipeline.detect(rgba_to_gray(reference))
            # Searched in the region only, as the estimator does.
            found = self.pipeline.detect(rgba_to_gray(image), tuple(region))
            self.assertEqual(sorted(found), sorted(found_ref))
            for i in found:
                np.testing.assert_allclose(found[i], found_ref[i], atol=0.05)
            a = self.pipeline.estimate_from_detections(found_ref, self.X_WS)
            b = self.pipeline.estimate_from_detections(found, self.X_WS)
            self.assertEqual(a is None, b is None)
            if a is not None:
                np.testing.assert_allclose(b.p_WHt, a.p_WHt, atol=1e-3)
                self.assertLess(abs(wrap_angle(b.psi - a.psi)), 1e-3)
        self.assertGreaterEqual(cropped, 8)  # the crop was used, not the full frame

    def test_a_person_not_tracked_gets_the_full_frame(self):
        x_h = person_ahead(self.X_WS, 2.5, 0.1, 0.3)
        reference, image, region = self.frames(x_h, tracked=False)
        np.testing.assert_array_equal(region, [0, 0, CROP.width, CROP.height])
        np.testing.assert_array_equal(image, reference)


if __name__ == "__main__":
    unittest.main()
