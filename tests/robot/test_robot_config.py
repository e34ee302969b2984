import tempfile
import unittest
from pathlib import Path

import numpy as np
from pydrake.geometry import (ClippingRange, ColorRenderCamera, DepthRange, DepthRenderCamera,
                              MakeRenderEngineVtk, RenderCameraCore, RenderEngineVtkParams,
                              Role, SceneGraph)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource
from pydrake.systems.sensors import CameraInfo, RgbdSensor

from handover.config import ConfigError, load_config
from handover.robot.model import hover_gamma
from handover.robot.config import AddGtmrVisual, RobotConfig, load_robot, read_robot_model
from handover.utils import models_dir

QUAD_SDF = models_dir() / "robots" / "quadrotor.sdf"


def constant(**lists):
    """YAML of the quadrotor with constant rotor bounds (20), the model kind
    beside the motor's; `lists` replace entries."""
    fields = dict(gamma_min=[0.2] * 4, gamma_max=[8] * 4, gamma_dot_min=[-60] * 4,
                  gamma_dot_max=[60] * 4) | lists
    return "rotor_model: constant\n" + "".join(f"{k}: {v}\n" for k, v in fields.items())


class TestShippedRobots(unittest.TestCase):
    def test_quadrotor_allocation_by_hand(self):
        dut = load_robot("quadrotor").params()
        # Arms of 0.23 m at ±45°, ±135°; hubs at z = 0.03 m (z does not enter the
        # moment of a thrust along z_B); c = 0.016 m; spins [+1, -1, +1, -1].
        a = 0.23 / np.sqrt(2.0)
        c = 0.016
        np.testing.assert_allclose(dut.G_f, [[0, 0, 0, 0], [0, 0, 0, 0], [1, 1, 1, 1]],
                                   atol=1e-12)
        np.testing.assert_allclose(dut.G_tau, [[a, a, -a, -a], [-a, a, a, -a], [c, -c, c, -c]],
                                   atol=1e-9)
        self.assertEqual(dut.n, 4)
        np.testing.assert_allclose(dut.mass, 1.2, rtol=1e-12)
        np.testing.assert_allclose(dut.inertia, np.diag([0.0096, 0.0096, 0.0183]), rtol=1e-12)
        np.testing.assert_allclose(dut.object_mass, 0.25)
        np.testing.assert_allclose(dut.gamma_max, [8.0] * 4)

    def test_hexarotor_rank_6(self):
        dut = load_robot("hexarotor").params()
        self.assertEqual(dut.n, 6)
        sigma = np.linalg.svd(dut.allocation, compute_uv=False)
        self.assertEqual(np.linalg.matrix_rank(dut.allocation), 6)
        self.assertGreater(sigma[-1], 0.1)
        # Each thrust axis is z_B tilted by 25° about its arm (radial) axis.
        model = load_robot("hexarotor").read_model()
        radial = model.p_BR[:, :2] / np.linalg.norm(model.p_BR[:, :2], axis=1, keepdims=True)
        np.testing.assert_allclose(model.axes_B[:, 2], np.cos(np.deg2rad(25.0)), atol=1e-9)
        np.testing.assert_allclose(np.sum(model.axes_B[:, :2] * radial, axis=1), 0.0, atol=1e-9)
        np.testing.assert_allclose(np.linalg.norm(model.p_BR[:, :2], axis=1), 0.3, atol=1e-9)

    def test_frames_camera_and_object(self):
        for name in ("quadrotor", "hexarotor"):
            dut = load_robot(name).params()
            # OpenCV camera: z_S along x_B, x_S = -y_B, y_S = -z_B.
            np.testing.assert_allclose(dut.R_BS, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
            self.assertGreater(dut.p_BS[0], 0.1)
            self.assertGreater(dut.p_BO[0], dut.p_BS[0])  # the tool is ahead of the camera
        quad = load_robot("quadrotor").read_model()
        arm_angles = np.rad2deg(np.arctan2(quad.p_BR[:, 1], quad.p_BR[:, 0]))
        stick_angle = np.rad2deg(np.arctan2(quad.p_BO[1], quad.p_BO[0]))
        np.testing.assert_allclose(np.min(np.abs(arm_angles - stick_angle)), 45.0, atol=1e-9)

    def test_hover_inside_limits(self):
        for name in ("quadrotor", "hexarotor"):
            params = load_robot(name).params()
            gamma = hover_gamma(params)
            self.assertTrue(np.all(gamma > params.gamma_min) and np.all(gamma < params.gamma_max))

    def test_partial_config_takes_the_rest_from_the_named_robot(self):
        dut = load_config(RobotConfig, data="name: hexarotor\nobject_mass: 0.5\n").resolved()
        self.assertEqual(dut.object_mass, 0.5)
        self.assertEqual(dut.model, "package://handover/robots/hexarotor.sdf")
        self.assertEqual(dut.n, 6)


class TestBadConfiguration(unittest.TestCase):
    def setUp(self):
        self._tmp = tempfile.TemporaryDirectory()
        self.tmp = Path(self._tmp.name)

    def tearDown(self):
        self._tmp.cleanup()

    def _sdf(self, old, new, name="bad.sdf"):
        text = QUAD_SDF.read_text()
        self.assertIn(old, text)
        path = self.tmp / name
        path.write_text(text.replace(old, new))
        return path

    def _load(self, yaml):
        return load_config(RobotConfig, data=yaml)

    def assert_error(self, yaml, field, value):
        with self.assertRaises(ConfigError) as cm:
            self._load(yaml)
        self.assertIn(field, cm.exception.field)
        self.assertEqual(cm.exception.value, value)
        self.assertIn(field, str(cm.exception))

    def test_fewer_than_four_rotors(self):
        path = self._sdf("rotor_3", "spare_3")
        self.assert_error(f"model: {path}\nspin: [1, -1, 1]\n", "rotor frames (n)", 3)

    def test_mass_not_positive(self):
        for mass in ("0", "-1.2"):
            path = self._sdf("<mass>1.2</mass>", f"<mass>{mass}</mass>")
            self.assert_error(f"model: {path}\n", "<mass>", float(mass))

    def test_inertia_not_positive_definite(self):
        path = self._sdf("<izz>0.0183</izz>", "<izz>-0.0183</izz>")
        with self.assertRaisesRegex(ConfigError, r"<inertia>.*'izz': -0\.0183.*positive definite"):
            self._load(f"model: {path}\n")
        path = self._sdf("<ixy>0</ixy>", "<ixy>0.05</ixy>")
        with self.assertRaisesRegex(ConfigError, r"<inertia>.*'ixy': 0\.05"):
            self._load(f"model: {path}\n")

    def test_limits_out_of_order(self):
        self.assert_error("omega_min: [125, 900, 125, 125]\n", "omega_min[1]", 900.0)
        self.assert_error("omega_min: [125, 0, 125, 125]\n", "omega_min[1]", 0.0)
        self.assert_error("thrust_coefficient: [1.25e-5, 0, 1.25e-5, 1.25e-5]\n",
                          "thrust_coefficient[1]", 0.0)
        self.assert_error(constant(gamma_min=[0.2, 9.0, 0.2, 0.2]), "gamma_min[1]", 9.0)

    def test_rotor_models(self):
        self.assert_error("rotor_model: propeller\n", "rotor_model", "propeller")
        # With the motor model γ's bounds follow from ω: one source for each number.
        self.assert_error("gamma_max: [8, 8, 8, 8]\n", "gamma_max", [8.0] * 4)
        # Constant bounds need all four lists.
        self.assert_error("rotor_model: constant\n", "gamma_min", None)
        dut = self._load(constant()).params()
        self.assertEqual(dut.rotor_rate_model, "constant")
        np.testing.assert_array_equal(dut.gamma_dot_max, 60.0)
        np.testing.assert_array_equal(dut.gamma_min, 0.2)
        # The shipped motor model: (20a) and (20b) at γ_max from c_f, ω and ω̇.
        dut = load_robot("quadrotor").params()
        self.assertEqual(dut.rotor_rate_model, "motor")
        np.testing.assert_allclose(dut.gamma_min, 1.25e-5 * 125.0 ** 2)
        np.testing.assert_allclose(dut.gamma_max, 1.25e-5 * 800.0 ** 2)
        np.testing.assert_allclose(dut.gamma_dot_max, 2 * 1.25e-5 * 800.0 * 4500.0)
        np.testing.assert_allclose(dut.gamma_dot_min, -2 * 1.25e-5 * 800.0 * 4500.0)

    def test_missing_model_file(self):
        for url in ("package://handover/robots/nope.sdf", str(self.tmp / "nope.sdf")):
            self.assert_error(f"model: {url}\n", "model", url)

    def test_per_rotor_lists_of_wrong_length(self):
        self.assert_error("spin: [1, -1, 1]\n", "spin", [1.0, -1.0, 1.0])
        self.assert_error("omega_dot_max: [4500.0]\n", "omega_dot_max", [4500.0])

    def test_bad_spin_and_limits(self):
        self.assert_error("spin: [1, -1, 2, -1]\n", "spin[2]", 2.0)
        self.assert_error("omega_dot_min: [-4500, 1, -4500, -4500]\n", "omega_dot_min[1]", 1.0)
        self.assert_error(constant(gamma_dot_min=[-60, 1, -60, -60]), "gamma_dot_min[1]",
                          1.0)
        self.assert_error("object_mass: -0.25\n", "object_mass", -0.25)
        self.assert_error("drag_to_thrust: [0.016, -0.01, 0.016, 0.016]\n",
                          "drag_to_thrust[1]", -0.01)

    def test_cannot_carry_the_tool(self):
        # Hover needs 4.88 N on the front rotors with the 0.25 kg tool;
        # c_f 560² = 3.92 N.
        self.assert_error("omega_max: [560, 800, 800, 800]\n", "omega_max[0]", 560.0)
        self.assert_error(constant(gamma_max=[4, 8, 8, 8]),
                          "gamma_max[0]", 4.0)

    def test_unknown_robot(self):
        with self.assertRaisesRegex(FileNotFoundError, "'nope'.*quadrotor"):
            load_robot("nope")
        self.assert_error("name: nope\n", "name", "nope")

    def test_frame_missing(self):
        path = self._sdf('<frame name="camera"', '<frame name="kamera"')
        text = path.read_text().replace('relative_to="camera"', 'relative_to="kamera"')
        path.write_text(text)
        with self.assertRaisesRegex(ConfigError, "frame name='camera'"):
            read_robot_model(path)

    def test_scenario_prefix(self):
        import dataclasses

        @dataclasses.dataclass
        class Scenario:
            robot: RobotConfig = dataclasses.field(default_factory=RobotConfig)

        with self.assertRaisesRegex(ConfigError, r"robot\.object_mass = -1\.0"):
            load_config(Scenario, data="robot: {object_mass: -1.0}\n")


class TestGeometry(unittest.TestCase):
    def test_registered_for_illustration_and_perception(self):
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        dut = AddGtmrVisual(builder, scene_graph, load_robot("quadrotor"))
        AddGtmrVisual(builder, scene_graph, load_robot("hexarotor"), name="second_robot")
        self.assertEqual(dut.get_input_port().size(), 7)
        inspector = scene_graph.model_inspector()
        sources = {inspector.GetName(s) for s in inspector.GetAllSourceIds()}
        self.assertTrue({"robot_geometry", "second_robot"} <= sources)
        ids = inspector.GetAllGeometryIds()
        illustration = [g for g in ids if inspector.GetIllustrationProperties(g) is not None]
        perception = [g for g in ids if inspector.GetPerceptionProperties(g) is not None]
        # Quadrotor: hull, 4 arms, 4 motors, 4 propellers, camera (3), stick (2); the tool
        # is its own model (objects/tool.sdf), not the robot's.
        self.assertEqual(inspector.NumGeometriesWithRole(Role.kIllustration), 18 + 24)
        self.assertEqual(len(illustration), len(perception))

    def test_camera_sees_the_robot(self):
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
        to_pose = AddGtmrVisual(builder, scene_graph, load_robot("quadrotor"))
        # The robot 1 m up, at the origin; the camera 1.5 m above it, looking down.
        pose = builder.AddSystem(ConstantVectorSource([1.0, 0, 0, 0, 0, 0, 1.0]))
        builder.Connect(pose.get_output_port(), to_pose.get_input_port())
        core = RenderCameraCore("vtk", CameraInfo(160, 120, np.pi / 3), ClippingRange(0.05, 10),
                                RigidTransform())
        X_WC = RigidTransform(RollPitchYaw(np.pi, 0, 0), [0, 0, 2.5])
        sensor = builder.AddSystem(RgbdSensor(
            scene_graph.world_frame_id(), X_WC, ColorRenderCamera(core),
            DepthRenderCamera(core, DepthRange(0.05, 10))))
        builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
        diagram = builder.Build()
        context = diagram.CreateDefaultContext()
        depth = sensor.depth_image_32F_output_port().Eval(
            sensor.GetMyContextFromRoot(context)).data[..., 0]
        hit = np.isfinite(depth)
        # Hull and propeller discs (~0.25 m^2) in a 2.3 m x 1.7 m view; the nearest
        # surface is the camera housing's top, 0.065 m above B.
        self.assertGreater(hit.mean(), 0.04)
        self.assertLess(hit.mean(), 0.3)
        np.testing.assert_allclose(depth[hit].min(), 1.5 - 0.065, atol=0.005)

    def test_onboard_camera_does_not_see_its_own_robot(self):
        # A 640x480 camera with a 50° vertical field of view at S (the project's camera
        # has 45°), looking along x_B: no propeller, stick or tool in its image.
        for name in ("quadrotor", "hexarotor"):
            robot = load_robot(name)
            params = robot.params()
            builder = DiagramBuilder()
            scene_graph = builder.AddSystem(SceneGraph())
            scene_graph.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
            to_pose = AddGtmrVisual(builder, scene_graph, robot)
            pose = builder.AddSystem(ConstantVectorSource([1.0, 0, 0, 0, 0, 0, 1.0]))
            builder.Connect(pose.get_output_port(), to_pose.get_input_port())
            inspector = scene_graph.model_inspector()
            body = [f for f in inspector.GetAllFrameIds()
                    if inspector.GetName(f) == f"{name}::body"]
            self.assertEqual(len(body), 1)
            core = RenderCameraCore("vtk", CameraInfo(640, 480, np.deg2rad(50.0)),
                                    ClippingRange(0.01, 10), RigidTransform())
            X_BS = RigidTransform(RotationMatrix(params.R_BS), params.p_BS)
            sensor = builder.AddSystem(RgbdSensor(
                body[0], X_BS, ColorRenderCamera(core), DepthRenderCamera(core, DepthRange(0.01, 10))))
            builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
            diagram = builder.Build()
            context = diagram.CreateDefaultContext()
            depth = sensor.depth_image_32F_output_port().Eval(
                sensor.GetMyContextFromRoot(context)).data[..., 0]
            self.assertEqual(np.isfinite(depth).sum(), 0, name)
