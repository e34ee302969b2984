"""The perception geometry made cheaper to render (perception/render_geometry.py):
the merged meshes against the shapes they replace, the view test against a
hand projection, the role changes in a SceneGraph, and REAL renders and
detections of the robot's camera with and without them."""

import math
import unittest

import numpy as np
from pydrake.common import MemoryFile
from pydrake.geometry import (Box, ClippingRange, ColorRenderCamera, GeometryFrame,
                              GeometryInstance,
                              InMemoryMesh, MakePhongIllustrationProperties,
                              MakeRenderEngineVtk, Mesh, PerceptionProperties,
                              RenderCameraCore, RenderEngineVtkParams, RenderLabel, Rgba, Role,
                              SceneGraph, Sphere)
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.sensors import CameraInfo

from handover.config import ConfigError
from handover.human.body import HumanModelConfig
from handover.human.visual import AddHumanVisual
from handover.perception.camera import (AddRobotCamera, CameraConfig, find_body_frame_id,
                                        intrinsics)
from handover.perception.low_poly import ellipsoid_obj
from handover.perception.marker_fit import MarkerTrunkEstimator, rgba_to_gray
from handover.perception.render_geometry import (UNSEEN_MARGIN_PX, RemoveUnseenPerception,
                                                 UseMergedPerception, box_triangles,
                                                 hull_points, merged_obj, outside_view,
                                                 untextured_obj_triangles)
from handover.robot.config import AddGtmrVisual, load_robot
from handover.robot.model import hover_state
from handover.rotations import wrap_angle


def closed_and_outward(test, vertices, faces):
    """Every edge of the triangles `faces` (vertex indices) in exactly two
    faces, in opposite directions; returns the divergence theorem's volume
    (positive when they wind counter-clockwise seen from outside)."""
    edges = {}
    volume = 0.0
    for face in faces:
        for a, b in zip(face, np.roll(face, -1)):
            edges[(a, b)] = edges.get((a, b), 0) + 1
        volume += np.dot(vertices[face[0]], np.cross(vertices[face[1]], vertices[face[2]])) / 6
    for (a, b), count in edges.items():
        test.assertEqual(count, 1, f"edge {a}-{b} twice in one direction")
    return volume


def welded(vertices, faces):
    """The faces' vertex indices with coincident vertices made one."""
    keys = [tuple(np.round(v, 9)) for v in vertices]
    first = {}
    index = [first.setdefault(k, i) for i, k in enumerate(keys)]
    return [[index[v] for v, _ in face] for face in faces]


class TestMeshes(unittest.TestCase):
    def test_box_is_drakes_box(self):
        size = (0.2, 0.3, 0.5)
        vertices, normals, faces = box_triangles(size)
        np.testing.assert_allclose(np.abs(vertices), np.broadcast_to(np.multiply(size, 0.5),
                                                                     vertices.shape))
        volume = closed_and_outward(self, vertices, welded(vertices, faces))
        self.assertAlmostEqual(volume, 0.2 * 0.3 * 0.5, places=12)
        for face in faces:  # each face's normal is its plane's outward normal
            p = vertices[[v for v, _ in face]]
            n = normals[face[0][1]]
            np.testing.assert_allclose(np.cross(p[1] - p[0], p[2] - p[0]) / np.linalg.norm(
                np.cross(p[1] - p[0], p[2] - p[0])), n, atol=1e-12)
            self.assertTrue(all(n_ == face[0][1] for _, n_ in face))

    def test_obj_round_trip_and_what_is_left_alone(self):
        text = ellipsoid_obj(0.1, 0.2, 0.3, 1)
        vertices, normals, faces = untextured_obj_triangles(text)
        X = RigidTransform(RollPitchYaw(0.1, 0.2, 0.3), [1.0, 2.0, 3.0])
        again = untextured_obj_triangles(merged_obj([(vertices, normals, faces, X)]))
        np.testing.assert_allclose(again[0], vertices @ X.rotation().matrix().T
                                   + X.translation(), atol=1e-8)
        np.testing.assert_allclose(again[1], normals @ X.rotation().matrix().T, atol=1e-8)
        self.assertEqual(again[2], faces)
        self.assertIsNone(untextured_obj_triangles("v 0 0 0\nvt 0 0\nf 1/1 1/1 1/1\n"))
        self.assertIsNone(untextured_obj_triangles("mtllib a.mtl\nv 0 0 0\nf 1//1 1//1 1//1\n"))

    def test_hull_points_hold_the_shapes(self):
        np.testing.assert_allclose(np.max(hull_points(Sphere(0.2)), axis=0), [0.2] * 3)
        text = ellipsoid_obj(0.1, 0.2, 0.3, 2)
        mesh = Mesh(InMemoryMesh(mesh_file=MemoryFile(text, ".obj", "e.obj")), 2.0)
        np.testing.assert_allclose(np.max(hull_points(mesh), axis=0), [0.2, 0.4, 0.6],
                                   rtol=1e-6)


class TestOutsideView(unittest.TestCase):
    def test_against_the_projection(self):
        camera = CameraConfig()
        fx, fy, cx, cy = intrinsics(camera)
        W, H, near = camera.width, camera.height, camera.clip_near

        def view(points):
            return outside_view(np.asarray(points, dtype=float), fx, fy, cx, cy, W, H, near)

        rng = np.random.default_rng(3)
        for _ in range(200):
            # A point that projects into the image, in front: in view.
            z = rng.uniform(near + 0.01, 5.0)
            u, v = rng.uniform(0, W - 1), rng.uniform(0, H - 1)
            p = [(u - cx) * z / fx, (v - cy) * z / fy, z]
            self.assertFalse(view([p]))
            # Beyond the left edge by more than the margin: out.
            u_out = -0.5 - (UNSEEN_MARGIN_PX + 1.0) - rng.uniform(0, 100)
            self.assertTrue(view([[(u_out - cx) * z / fx, p[1], z]]))
        self.assertTrue(view([[0.0, 0.0, 0.5 * near], [0.1, 0.0, -1.0]]))  # behind the near plane
        # One point either side of the left edge: the hull crosses it.
        z = 2.0
        left = (-50.0 - cx) * z / fx
        self.assertTrue(view([[left, 0.0, z], [left, 0.1, z]]))
        self.assertFalse(view([[left, 0.0, z], [0.0, 0.0, z]]))
        # Either side of the camera, beside it: no one plane has both out.
        self.assertFalse(view([[-1.0, 0.0, 0.01], [1.0, 0.0, 0.01], [0.0, 0.0, 3.0]]))


def scene_with(shapes, source="test"):
    """A SceneGraph with `shapes` [(shape, X_WG, rgba, label)] fixed in the world."""
    sg = SceneGraph()
    source_id = sg.RegisterSource(source)
    for i, (shape, X, rgba, label) in enumerate(shapes):
        gid = sg.RegisterGeometry(source_id, sg.world_frame_id(),
                                  GeometryInstance(X, shape, f"g{i}"))
        sg.AssignRole(source_id, gid, MakePhongIllustrationProperties(rgba))
        perception = PerceptionProperties()
        perception.AddProperty("phong", "diffuse", Rgba(*rgba))
        perception.AddProperty("label", "id", RenderLabel(label))
        sg.AssignRole(source_id, gid, perception)
    return sg


def render(sg, X_WC=RigidTransform(), size=(320, 240)):
    """A VTK colour image (H, W, 4) of `sg` from a camera at X_WC."""
    sg.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    context = sg.CreateDefaultContext()
    query = sg.get_query_output_port().Eval(context)
    w, h = size
    core = RenderCameraCore("vtk", CameraInfo(w, h, 300.0, 300.0, w / 2 - 0.5, h / 2 - 0.5),
                            ClippingRange(0.05, 10.0), RigidTransform())
    image = query.RenderColorImage(ColorRenderCamera(core, False), sg.world_frame_id(), X_WC)
    return np.asarray(image.data).copy()


def perceived(sg):
    inspector = sg.model_inspector()
    return {inspector.GetName(g): g for g in inspector.GetAllGeometryIds(Role.kPerception)}


class TestMerge(unittest.TestCase):
    BLUE, RED, GLASS = [0.2, 0.35, 0.65, 1.0], [0.9, 0.1, 0.1, 1.0], [0.5, 0.5, 1.0, 0.4]

    def shapes(self):
        sphere = Mesh(InMemoryMesh(mesh_file=MemoryFile(ellipsoid_obj(0.05, 0.05, 0.05, 2),
                                                        ".obj", "sphere.obj")))
        return [(Box(0.2, 0.3, 0.1), RigidTransform([-0.2, 0.0, 1.5]), self.BLUE, 1),
                (Box(0.1, 0.1, 0.1), RigidTransform(RollPitchYaw(0.3, 0.5, 0.1),
                                                    [0.15, 0.1, 1.4]), self.BLUE, 1),
                (sphere, RigidTransform([0.0, -0.15, 1.3]), self.BLUE, 1),
                (Box(0.1, 0.1, 0.1), RigidTransform([0.25, -0.1, 1.6]), self.RED, 1),
                (Box(0.1, 0.1, 0.1), RigidTransform([-0.25, -0.1, 1.6]), self.BLUE, 2),
                (Box(0.1, 0.1, 0.1), RigidTransform([0.0, 0.2, 1.2]), self.GLASS, 1),
                (Box(0.1, 0.1, 0.1), RigidTransform([0.0, 0.25, 1.7]), self.GLASS, 1),
                (Sphere(0.05), RigidTransform([0.1, -0.2, 1.5]), self.BLUE, 1)]

    def test_one_mesh_per_look_the_rest_kept(self):
        sg = scene_with(self.shapes())
        # The three blue shapes of label 1 merge; red, label 2, the
        # translucent ones and Drake's (not low-poly) sphere stay.
        self.assertEqual(UseMergedPerception(sg, "test"), 3)
        self.assertEqual(UseMergedPerception(sg), 0)
        names = perceived(sg)
        self.assertEqual(sorted(names), ["g0_merged_3", "g3", "g4", "g5", "g6", "g7"])
        inspector = sg.model_inspector()
        merged = names["g0_merged_3"]
        props = inspector.GetPerceptionProperties(merged)
        diffuse = props.GetProperty("phong", "diffuse")
        np.testing.assert_allclose([diffuse.r(), diffuse.g(), diffuse.b(), diffuse.a()],
                                   self.BLUE, atol=1e-7)
        self.assertEqual(int(props.GetProperty("label", "id")), 1)
        self.assertEqual(inspector.GetFrameId(merged), sg.world_frame_id())
        illustrated = inspector.GetAllGeometryIds(Role.kIllustration)
        self.assertEqual(len(illustrated), 8)  # Meshcat draws every shape as it was
        with self.assertRaisesRegex(ConfigError, "source_name.*'nobody'"):
            UseMergedPerception(sg, "nobody")

    def test_the_same_pixels(self):
        """A REAL render of the scene, merged and not, from three viewpoints:
        the same image but for a few pixels on shared edges, within a level."""
        for X_WC in (RigidTransform(), RigidTransform(RollPitchYaw(0.1, -0.2, 0.05),
                                                      [0.1, -0.05, 0.2]),
                     RigidTransform(RollPitchYaw(0.0, 0.3, 0.0), [-0.4, 0.0, 0.3])):
            original = render(scene_with(self.shapes()), X_WC)
            sg = scene_with(self.shapes())
            UseMergedPerception(sg)
            merged = render(sg, X_WC)
            differ = np.any(original != merged, axis=2)
            self.assertGreater(np.count_nonzero(original[..., :3] != original[0, 0, :3]), 5000)
            self.assertLessEqual(np.count_nonzero(differ), 10)
            self.assertLessEqual(int(np.max(np.abs(original.astype(int) - merged))), 1)


class RobotCamera:
    """The robot and the person in one SceneGraph with the robot's camera
    (an RgbdSensor), its perception geometry as `config` makes it."""

    def __init__(self, config: CameraConfig):
        robot = load_robot("quadrotor")
        self.params = robot.params()
        human = HumanModelConfig()
        builder = DiagramBuilder()
        self.scene_graph = builder.AddSystem(SceneGraph())
        robot_pose = AddGtmrVisual(builder, self.scene_graph, robot)
        visual = AddHumanVisual(builder, self.scene_graph, human)
        self.camera = AddRobotCamera(builder, self.scene_graph, self.params, config)
        for name, port in [("robot_pose", robot_pose.get_input_port()),
                           ("human_state", visual.state_input),
                           ("hand_target", visual.hand_target_input)]:
            builder.ExportInput(port, name)
        self.diagram = builder.Build()
        self.context = self.diagram.CreateDefaultContext()
        self.estimator = MarkerTrunkEstimator(human, config)

    def image(self, x_r, x_h):
        d, ctx = self.diagram, self.context
        d.GetInputPort("robot_pose").FixValue(ctx, np.concatenate([x_r[3:7], x_r[0:3]]))
        d.GetInputPort("hand_target").FixValue(ctx, np.zeros(4))
        d.GetInputPort("human_state").FixValue(ctx, x_h)
        sensor_ctx = self.camera.sensor.GetMyContextFromRoot(ctx)
        return np.array(self.camera.color_image.Eval(sensor_ctx).data)


class TestRobotCamera(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.plain = RobotCamera(CameraConfig(merged_geometry=False,
                                             remove_unseen_geometry=False))
        cls.cheap = RobotCamera(CameraConfig())

    def test_the_robots_parts_are_out_of_view_and_removed(self):
        inspector = self.cheap.scene_graph.model_inspector()
        body = find_body_frame_id(self.cheap.scene_graph, "robot_geometry")
        on_body = [g for g in inspector.GetAllGeometryIds(Role.kPerception)
                   if inspector.GetFrameId(g) == body]
        self.assertEqual(on_body, [])
        plain = self.plain.scene_graph.model_inspector()
        plain_body = find_body_frame_id(self.plain.scene_graph, "robot_geometry")
        self.assertGreater(len([g for g in plain.GetAllGeometryIds(Role.kPerception)
                                if plain.GetFrameId(g) == plain_body]), 10)
        # And a part in view stays: a box 1 m ahead of the camera.
        sg = SceneGraph()
        source = sg.RegisterSource("robot")
        frame = sg.RegisterFrame(source, GeometryFrame("body"))
        X_PS = self.cheap.camera.X_BS
        for name, p_S in (("ahead", [0.0, 0.0, 1.0]), ("behind", [0.0, 0.0, -0.5]),
                          ("beside", [3.0, 0.0, 0.5])):
            X_PG = X_PS @ RigidTransform(p_S)
            gid = sg.RegisterGeometry(source, frame, GeometryInstance(X_PG, Box(0.1, 0.1, 0.1),
                                                                      name))
            sg.AssignRole(source, gid, PerceptionProperties())
        camera = CameraConfig()
        removed = RemoveUnseenPerception(sg, frame, X_PS, intrinsics(camera), camera.width,
                                         camera.height, camera.clip_near)
        self.assertEqual(removed, 2)
        self.assertEqual(sorted(perceived(sg)), ["ahead"])

    def test_same_detections_and_estimates(self):
        """Random poses of the person ahead of the hovering robot: the cheaper
        geometry's frames give the same markers, corners within 0.05 px and
        the same estimates (1 mm, 0.06°) as the shapes as registered."""
        params = self.cheap.params
        rng = np.random.default_rng(11)
        x_r = hover_state(params, p_WB=(0.0, 0.0, 1.6), yaw=0.0)
        X_WS = RigidTransform(RotationMatrix(), x_r[0:3]) @ self.cheap.camera.X_BS
        p = X_WS.translation()
        seen = 0
        for _ in range(8):
            yaw = np.radians(rng.uniform(-60, 60))
            x_h = np.array([p[0] + rng.uniform(1.0, 4.0), p[1] + rng.uniform(-0.4, 0.4),
                            p[2] + 0.2, wrap_angle(np.pi + yaw)])
            a, b = self.plain.image(x_r, x_h), self.cheap.image(x_r, x_h)
            self.assertLess(np.count_nonzero(np.any(a != b, axis=2)), 0.001 * a[..., 0].size)
            found_a = self.plain.estimator.detect(rgba_to_gray(a))
            found_b = self.cheap.estimator.detect(rgba_to_gray(b))
            self.assertEqual(sorted(found_a), sorted(found_b))
            for i in found_a:
                np.testing.assert_allclose(found_b[i], found_a[i], atol=0.05)
            ea = self.plain.estimator.estimate_from_detections(found_a, X_WS)
            eb = self.cheap.estimator.estimate_from_detections(found_b, X_WS)
            self.assertEqual(ea is None, eb is None)
            if ea is not None:
                seen += 1
                np.testing.assert_allclose(eb.p_WHt, ea.p_WHt, atol=1e-3)
                self.assertLess(abs(wrap_angle(eb.psi - ea.psi)), math.radians(0.06))
        self.assertGreaterEqual(seen, 6)


if __name__ == "__main__":
    unittest.main()
