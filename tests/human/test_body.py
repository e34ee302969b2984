import unittest
from pathlib import Path

import cv2
import numpy as np
from pydrake.geometry import (ClippingRange, ColorRenderCamera, DepthRange, DepthRenderCamera,
                              MakeRenderEngineVtk, RenderCameraCore, RenderEngineVtkParams,
                              SceneGraph)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from handover import frames
from handover.human import arm as human_arm
from handover.human import body as hm
from handover.config import ConfigError, load_config
from handover.human.visual import AddHumanVisual
from handover.utils import ConfigureParser, models_dir


def detect(gray, dictionary="DICT_4X4_50"):
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    detector = cv2.aruco.ArucoDetector(hm.aruco_dictionary(dictionary), params)
    corners, ids, _ = detector.detectMarkers(gray)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2) for i, c in zip(ids.ravel(), corners)}


class TestMarkerTable(unittest.TestCase):
    def setUp(self):
        self.config = hm.HumanModelConfig()
        self.config.validate()

    def test_ids_unique_and_faces(self):
        dut = hm.marker_table(self.config)
        ids = [row.id for row in dut]
        self.assertEqual(len(ids), len(set(ids)))
        self.assertEqual([row.face for row in dut], list(hm.MARKER_FACES))
        for row in dut:
            R = row.X_HtM.rotation().matrix()
            np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
            np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
            np.testing.assert_allclose(R[:, 1], [0, 0, 1], atol=1e-12)  # upright
            # The normal points away from the body centre line (outwards).
            p = row.X_HtM.translation()
            self.assertGreater(R[:2, 2] @ p[:2], 0.05)
            self.assertEqual(row.size, self.config.markers.size)

    def test_duplicate_or_bad_ids_fail(self):
        with self.assertRaisesRegex(ConfigError, "markers.ids"):
            load_config(hm.HumanModelConfig, data="markers: {ids: [0, 1, 1, 3, 4, 5]}\n")
        with self.assertRaisesRegex(ConfigError, "markers.ids"):
            load_config(hm.HumanModelConfig, data="markers: {ids: [0, 1, 2, 3, 4, 50]}\n")
        with self.assertRaisesRegex(ConfigError, "markers.dictionary = 'DICT_FOO'"):
            load_config(hm.HumanModelConfig, data="markers: {dictionary: DICT_FOO}\n")
        with self.assertRaisesRegex(ConfigError, "body.height_m"):
            load_config(hm.HumanModelConfig, data="body: {height_m: 4.0}\n")

    def test_a_marker_faces_the_camera_at_every_yaw(self):
        # A camera anywhere around the person, level with the trunk: the angle
        # between its direction (seen from the marker) and some marker's normal.
        normals = np.array([row.X_HtM.rotation().matrix()[:, 2]
                            for row in hm.marker_table(self.config)])
        yaw = np.radians(np.arange(0.0, 360.0, 0.5))
        d = np.stack([np.cos(yaw), np.sin(yaw), np.zeros_like(yaw)], axis=-1)
        best = np.degrees(np.arccos(np.max(d @ normals.T, axis=-1)))
        # Chest plates at ±v from x, back plates at ±v from −x, head plates on
        # ±y: the widest gap is between a chest plate and a head plate.
        v = self.config.markers.v_angle_deg
        np.testing.assert_allclose(best.max(), 0.5 * (90.0 - v), atol=0.5)

    def test_chest_ball_in_the_image_shows_a_whole_chest_plate(self):
        """`chest_marker_view`'s claim: cameras in front of the person, at
        handover range and aimed near the chest; whenever the ball is inside
        the real camera's FoV pyramid, all four corners of at least one chest
        plate (its quiet zone included) project into the image."""
        from handover.perception import camera
        from handover.control import ocp_terms as ot

        cam = camera.CameraConfig()
        K = camera.camera_matrix(cam)
        a_h, a_v = camera.fov_angles(cam)
        view = hm.chest_marker_view(self.config)
        lb = ot.fov_ball_lower_bound(view.radius, a_h, a_v)
        plates = [row for row in hm.marker_table(self.config) if row.face.startswith("chest")]
        corners_M = hm.marker_corners_M(self.config.markers.size
                                        * hm.plate_scale(self.config.markers.dictionary))
        corners_Ht = [(row.X_HtM.rotation().matrix() @ corners_M.T).T
                      + row.X_HtM.translation() for row in plates]
        rng = np.random.default_rng(3)
        shown, trials = 0, 0
        while trials < 300:
            p_HtS = rng.uniform([0.55, -0.5, -0.45], [1.4, 0.5, 0.15])
            look = view.p_HtC - p_HtS
            yaw = np.arctan2(look[1], look[0]) + rng.uniform(-0.5, 0.5)
            pitch = -np.arctan2(look[2], np.hypot(look[0], look[1])) + rng.uniform(-0.4, 0.4)
            z = np.array([np.cos(pitch) * np.cos(yaw), np.cos(pitch) * np.sin(yaw),
                          -np.sin(pitch)])
            x = np.cross(z, [0.0, 0.0, 1.0])
            x /= np.linalg.norm(x)
            R_HtS = np.column_stack([x, np.cross(z, x), z])  # OpenCV: x right, y down
            g, _ = ot.fov_constraints(R_HtS.T @ (view.p_HtC - p_HtS), a_h, a_v)
            if not np.all(g >= lb):
                continue
            trials += 1
            whole = []
            for c_Ht in corners_Ht:
                c_S = (R_HtS.T @ (c_Ht - p_HtS).T).T
                uv = (K @ c_S.T).T
                uv = uv[:, :2] / uv[:, 2:]
                whole.append(bool(np.all(c_S[:, 2] > 0) and np.all(uv >= 0)
                                  and np.all(uv[:, 0] <= cam.width - 1)
                                  and np.all(uv[:, 1] <= cam.height - 1)))
            shown += any(whole)
        self.assertEqual(shown, trials)

    def test_corners_in_opencv_order(self):
        dut = hm.marker_corners_M(0.2)
        np.testing.assert_allclose(dut[0], [-0.1, 0.1, 0])  # top-left
        np.testing.assert_allclose(dut[2], [0.1, -0.1, 0])  # bottom-right

    def test_shipped_images_are_the_cv2_markers(self):
        for marker_id in self.config.markers.ids:
            path = hm.shipped_markers_dir("DICT_4X4_50") / f"marker_{marker_id}.png"
            shipped = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
            np.testing.assert_array_equal(shipped, hm.marker_image("DICT_4X4_50", marker_id))
            self.assertEqual(list(detect(shipped)), [marker_id])
            # The white quiet border is there.
            self.assertTrue(np.all(shipped[:hm.MARKER_TEXTURE_BIT_PIXELS] == 255))

    def test_generated_markers_for_another_dictionary(self):
        import os
        import tempfile
        with tempfile.TemporaryDirectory() as tmp:
            old = os.environ.get("HANDOVER_CACHE")
            os.environ["HANDOVER_CACHE"] = tmp
            try:
                uri = hm.marker_mesh_uri("DICT_5X5_50", 7)
            finally:
                if old is None:
                    del os.environ["HANDOVER_CACHE"]
                else:
                    os.environ["HANDOVER_CACHE"] = old
            self.assertTrue(uri.startswith("file://"))
            png = Path(tmp) / "markers" / "DICT_5X5_50" / "marker_7.png"
            self.assertEqual(list(detect(cv2.imread(str(png), 0), "DICT_5X5_50")), [7])


class TestModelFiles(unittest.TestCase):
    def test_every_model_file_loads(self):
        files = sorted((models_dir() / "human").rglob("*.sdf"))
        self.assertTrue(files)
        for f in files:
            plant = MultibodyPlant(0.0)
            scene_graph = SceneGraph()  # kept alive: the plant points at it
            plant.RegisterAsSourceForSceneGraph(scene_graph)
            parser = ConfigureParser(Parser(plant))
            parser.AddModels(str(f))
            plant.Finalize()
            self.assertEqual(plant.num_positions(), 7 + 4, f)
        objs = sorted((models_dir() / "human").rglob("*.obj"))
        self.assertGreaterEqual(len(objs), 4)
        for f in objs:
            text = f.read_text()
            mtl = f.parent / text.split("mtllib ")[1].split()[0]
            png = f.parent / mtl.read_text().split("map_Kd ")[1].split()[0]
            self.assertTrue(png.is_file(), png)
            self.assertEqual(text.count("\nv "), 8)

    def test_shipped_sdf_is_the_generated_default(self):
        shipped = (models_dir() / "human" / "human.sdf").read_text()
        self.assertEqual(shipped, hm.human_sdf(hm.HumanModelConfig()))

    def test_arm_joints_follow_human_arm_kinematics(self):
        # The SDF's shoulder/elbow angles are q_h of human_arm: the grasp frame of
        # the plant lands where forward_kinematics says, in the shoulder frame.
        config = hm.HumanModelConfig()
        plant = MultibodyPlant(0.0)
        scene_graph = SceneGraph()  # kept alive: the plant points at it
        plant.RegisterAsSourceForSceneGraph(scene_graph)
        hm.AddHumanModel(plant, config)
        plant.Finalize()
        ctx = plant.CreateDefaultContext()
        X_WHt = RigidTransform(RotationMatrix.MakeZRotation(0.7), [1.0, 2.0, 1.4])
        plant.SetFreeBodyPose(ctx, plant.GetBodyByName("trunk"), X_WHt)
        arm = config.body.arm()
        rng = np.random.default_rng(0)
        for side in frames.SIDES:
            q = rng.uniform([-2, 0], [2, 2.5])
            plant.GetJointByName(f"{side}_shoulder").set_angle(ctx, q[0])
            plant.GetJointByName(f"{side}_elbow").set_angle(ctx, q[1])
            p_W = plant.GetFrameByName(f"{side}_grasp").CalcPoseInWorld(ctx).translation()
            p_Ht = X_WHt.inverse() @ p_W
            p_Hs = human_arm.receiving_arm(config.body, side).shoulder_from_trunk(p_Ht)
            np.testing.assert_allclose(p_Hs[:2], human_arm.forward_kinematics(q, arm),
                                       atol=1e-9)
            np.testing.assert_allclose(p_Hs[2], 0.0, atol=1e-9)

    def test_plant_gravity_matches_human_arm(self):
        # Drake's MultibodyPlant, from the SDF's Winter masses: its generalized
        # gravity forces on the shoulder and elbow are −G_h(q) of eq. (6).
        config = hm.HumanModelConfig()
        plant = MultibodyPlant(0.0)
        scene_graph = SceneGraph()
        plant.RegisterAsSourceForSceneGraph(scene_graph)
        hm.AddHumanModel(plant, config)
        plant.Finalize()
        ctx = plant.CreateDefaultContext()
        plant.SetFreeBodyPose(ctx, plant.GetBodyByName("trunk"),
                              RigidTransform(RotationMatrix.MakeZRotation(-1.1), [0, 0, 1.4]))
        arm = config.body.arm()
        rng = np.random.default_rng(5)
        for _ in range(10):
            for side in frames.SIDES:
                q = rng.uniform(-np.pi, np.pi, 2)
                shoulder = plant.GetJointByName(f"{side}_shoulder")
                elbow = plant.GetJointByName(f"{side}_elbow")
                shoulder.set_angle(ctx, q[0])
                elbow.set_angle(ctx, q[1])
                tau_g = plant.CalcGravityGeneralizedForces(ctx)
                np.testing.assert_allclose(
                    [tau_g[shoulder.velocity_start()], tau_g[elbow.velocity_start()]],
                    -human_arm.gravity_torques(q, arm).value, atol=1e-9)


class TestWalkerDrivesBody(unittest.TestCase):
    def test_scene_graph_poses_follow_the_walker(self):
        from pydrake.systems.analysis import Simulator

        from handover.human.walker import HumanWalker
        from handover.human.script import ScriptedHumanInput, fig4_script

        config = hm.HumanModelConfig()
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        visual = AddHumanVisual(builder, scene_graph, config)
        script = ScriptedHumanInput(fig4_script(), config.body.shoulder_height_m())
        builder.AddSystem(script)
        walker = builder.AddSystem(HumanWalker(script.initial_state()))
        builder.Connect(script.get_u_output_port(), walker.get_u_input_port())
        builder.Connect(walker.get_state_output_port(), visual.state_input)
        diagram = builder.Build()
        simulator = Simulator(diagram)
        t_arrive = script.profile.waypoint_arrivals[0][0]
        simulator.AdvanceTo(t_arrive - 1.0)  # walking
        context = simulator.get_context()
        x_h = walker.get_state_output_port().Eval(walker.GetMyContextFromRoot(context))
        query = scene_graph.get_query_output_port().Eval(
            scene_graph.GetMyContextFromRoot(context))
        plant = visual.plant
        for body, X_expected in [
                ("trunk", RigidTransform(RotationMatrix.MakeZRotation(x_h[3]), x_h[:3]))]:
            frame_id = plant.GetBodyFrameIdOrThrow(plant.GetBodyByName(body).index())
            X = query.GetPoseInWorld(frame_id)
            np.testing.assert_allclose(X.GetAsMatrix4(), X_expected.GetAsMatrix4(), atol=1e-12)
        # Hanging arms: each grasp point straight below its shoulder, a1 + a2 down.
        arm = config.body.arm()
        for side in frames.SIDES:
            body = plant.GetBodyByName(f"{side}_forearm")
            X_WF = query.GetPoseInWorld(plant.GetBodyFrameIdOrThrow(body.index()))
            p_W = X_WF @ np.array([arm.a2, 0.0, 0.0])
            p_shoulder = x_h[:3] + RotationMatrix.MakeZRotation(x_h[3]) @ frames.p_HtHs(
                side, config.body.shoulder_width_m())
            np.testing.assert_allclose(p_W, p_shoulder - [0, 0, arm.reach], atol=1e-12)
        self.assertEqual(scene_graph.model_inspector().GetName(plant.get_source_id()),
                         "human_geometry")


class TestRenderedMarkers(unittest.TestCase):
    """A real RenderEngineVtk frame of the body; the real cv2.aruco detector."""

    @classmethod
    def setUpClass(cls):
        cls.config = hm.HumanModelConfig()
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
        cls.visual = AddHumanVisual(builder, scene_graph, cls.config)
        builder.ExportInput(cls.visual.state_input, "human_state")
        builder.ExportInput(cls.visual.hand_target_input, "hand_target")
        cls.info = CameraInfo(640, 480, np.radians(60.0))
        core = RenderCameraCore("vtk", cls.info, ClippingRange(0.05, 20.0), RigidTransform())
        # The camera 2 m in front of the origin along x_W, level with the shoulders,
        # looking back along −x_W (OpenCV axes: x right, y down, z forward).
        h = cls.config.body.shoulder_height_m()
        R_WS = RotationMatrix(np.column_stack([[0, 1, 0], [0, 0, -1], [-1, 0, 0]]))
        cls.X_WS = RigidTransform(R_WS, [2.0, 0.0, h])
        cls.sensor = builder.AddSystem(RgbdSensor(
            scene_graph.model_inspector().world_frame_id(), cls.X_WS,
            ColorRenderCamera(core, False), DepthRenderCamera(core, DepthRange(0.06, 15.0))))
        builder.Connect(scene_graph.get_query_output_port(), cls.sensor.query_object_input_port())
        cls.diagram = builder.Build()
        cls.context = cls.diagram.CreateDefaultContext()
        cls.h = h

    def render(self, psi, hand_target=(0, 0, 0, 0)):
        self.diagram.get_input_port(0).FixValue(self.context, [0.0, 0.0, self.h, psi])
        self.diagram.get_input_port(1).FixValue(self.context, list(hand_target))
        image = self.sensor.color_image_output_port().Eval(
            self.sensor.GetMyContextFromRoot(self.context))
        return np.array(image.data)[:, :, :3].copy()

    def test_markers_detected_at_every_yaw_with_the_table_pose(self):
        K = self.info.intrinsic_matrix()
        table = {row.id: row for row in hm.marker_table(self.config)}
        for psi in np.radians(np.arange(0.0, 360.0, 15.0)):
            rgb = self.render(psi)
            found = detect(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
            X_WHt = RigidTransform(RotationMatrix.MakeZRotation(psi), [0, 0, self.h])
            checked = 0
            for marker_id, corners in found.items():
                self.assertIn(marker_id, table)
                row = table[marker_id]
                X_SM_true = self.X_WS.inverse() @ X_WHt @ row.X_HtM
                p_true = X_SM_true.translation()
                # Obliquity: the angle between the marker's normal and its line of sight.
                z_M_in_S = X_SM_true.rotation().matrix()[:, 2]
                obliquity = np.degrees(np.arccos(-z_M_in_S @ p_true / np.linalg.norm(p_true)))
                if obliquity > 50.0:
                    continue  # seen edge-on: detected, but its pose is not checked
                checked += 1
                # Both IPPE solutions: near face-on a single small marker's
                # mirror pose fits the aliased corners as well (the estimator
                # resolves it by fusing plates); the table pose must be one.
                n, rvecs, tvecs, _ = cv2.solvePnPGeneric(
                    hm.marker_corners_M(row.size), corners, K, None,
                    flags=cv2.SOLVEPNP_IPPE_SQUARE)
                self.assertGreaterEqual(n, 1)
                tvec = tvecs[0]
                # The detector's corners of a ~20-30 px marker sit ~0.3 px inside the
                # black square, so the marker looks small and far: measured 2 % deep
                # face-on, up to 6 % at 45° (the render's own scale is exact, checked
                # on a 1280 px frame: 155 px plate, 155.2 expected). Face-on: across
                # the image to 1 cm, in depth to 5 %; oblique: 7 % of the distance.
                msg = f"marker {marker_id} at yaw {np.degrees(psi):.0f}°"
                if obliquity <= 20.0:
                    np.testing.assert_allclose(tvec.ravel()[:2], p_true[:2], atol=0.01,
                                               err_msg=msg)
                    np.testing.assert_allclose(tvec.ravel()[2], p_true[2], rtol=0.05,
                                               err_msg=msg)
                self.assertLess(np.linalg.norm(tvec.ravel() - p_true),
                                0.07 * np.linalg.norm(p_true), msg)
                angles = []
                for rvec in rvecs:
                    R_err = (RotationMatrix(cv2.Rodrigues(rvec)[0]).inverse()
                             @ X_SM_true.rotation())
                    angles.append(np.degrees(np.arccos(
                        np.clip((np.trace(R_err.matrix()) - 1) / 2, -1, 1))))
                self.assertLess(min(angles), 10.0, msg)
            # At every yaw some marker faces the camera within 50° and is detected.
            self.assertGreaterEqual(checked, 1, f"no marker at yaw {np.degrees(psi):.0f}°")

    def test_reaching_arm_moves_in_the_image(self):
        hanging = self.render(0.0)
        p_W = np.array([0.5, -0.2266, self.h - 0.2])  # in front of the right shoulder
        reaching = self.render(0.0, (*p_W, 1.0))
        changed = np.any(np.abs(hanging.astype(int) - reaching.astype(int)) > 30, axis=-1)
        self.assertGreater(changed.sum(), 500)
        q = self.visual.positions.arm_angles(np.array([0, 0, self.h, 0.0]), (*p_W, 1.0))
        np.testing.assert_allclose(q["left"], [-np.pi / 2, 0.0])
        p_Hs = human_arm.receiving_arm(self.config.body, "right").shoulder_from_trunk(
            p_W - [0, 0, self.h])
        np.testing.assert_allclose(
            human_arm.forward_kinematics(q["right"], self.config.body.arm()), p_Hs[:2],
            atol=1e-9)


if __name__ == "__main__":
    unittest.main()
