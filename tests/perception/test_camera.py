import json
import math
import os
import shutil
import subprocess
import sys
import time
import unittest
from pathlib import Path

import numpy as np
from pydrake.geometry import (Box, GeometryInstance, PerceptionProperties, RenderLabel, Rgba,
                              SceneGraph)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from handover.perception.camera import (RENDERER_NAME, AddRobotCamera, CameraConfig,
                                        CropConfig, camera_matrix, fov_angles, intrinsics)
from handover.config import ConfigError
from handover.robot.config import AddGtmrVisual, load_robot
from handover.rotations import quat_from_yaw


def add_green_plate(scene_graph, source, X_WP, name, size=0.1):
    """An anchored green square plate (normal z_P) at X_WP, with a perception role."""
    gid = scene_graph.RegisterAnchoredGeometry(
        source, GeometryInstance(X_WP, Box(size, size, 0.002), name))
    props = PerceptionProperties()
    props.AddProperty("phong", "diffuse", Rgba(0.0, 1.0, 0.0, 1.0))
    props.AddProperty("label", "id", RenderLabel(1))
    scene_graph.AssignRole(source, gid, props)
    return gid


class TestCameraConfig(unittest.TestCase):
    def test_fov_from_fov_y(self):
        dut = CameraConfig(width=640, height=480, fov_y_deg=60.0)
        alpha_h, alpha_v = fov_angles(dut)
        self.assertAlmostEqual(math.degrees(alpha_v), 60.0, places=9)
        f = 240.0 / math.tan(math.radians(30.0))
        self.assertAlmostEqual(alpha_h, 2 * math.atan(320.0 / f), places=12)
        np.testing.assert_allclose(camera_matrix(dut),
                                   [[f, 0, 319.5], [0, f, 239.5], [0, 0, 1]])

    def test_fov_explicit_off_centre(self):
        # Principal point 20 px right of centre: the symmetric pyramid of (19)
        # reaches the nearer (right) edge, 300 px away.
        dut = CameraConfig(width=640, height=480, fx=500.0, fy=510.0, cx=339.5, cy=239.5)
        alpha_h, alpha_v = fov_angles(dut)
        self.assertAlmostEqual(alpha_h, 2 * math.atan(300.0 / 500.0), places=12)
        self.assertAlmostEqual(alpha_v, 2 * math.atan(240.0 / 510.0), places=12)
        self.assertEqual(intrinsics(dut), (500.0, 510.0, 339.5, 239.5))

    def test_errors(self):
        for kwargs, field in ((dict(width=0), "width"), (dict(fov_y_deg=0.0), "fov_y_deg"),
                              (dict(fx=500.0), "fx, fy, cx, cy"),
                              (dict(clip_far=0.01), "clip_far"), (dict(rate_hz=-1.0), "rate_hz"),
                              (dict(fx=500.0, fy=500.0, cx=700.0, cy=200.0), "cx"),
                              (dict(low_poly_tolerance_m=0.0), "low_poly_tolerance_m")):
            with self.assertRaises(ConfigError, msg=str(kwargs)) as cm:
                CameraConfig(**kwargs).validate()
            self.assertEqual(cm.exception.field, field)


class TestOnboardCamera(unittest.TestCase):
    def test_render_projects_like_opencv(self):
        for supersample in (1, 2):
            with self.subTest(supersample=supersample):
                self.check_render_projects_like_opencv(supersample)

    def check_render_projects_like_opencv(self, supersample):
        """Plates seen by the real renderer land where `camera_matrix` projects them.

        A fronto-parallel plate's image is the rectangle between the
        projections of its edges, and the renderer lights the pixels whose
        centres fall inside. If the render were K's projection shifted by δ
        pixels, each plate's first and last lit pixels bound δ; over plates
        at several sub-pixel positions the bounds must hold δ = 0 and be
        tight. This also checks the S frame: +x_S right, +y_S down.
        """
        robot = load_robot("quadrotor")
        params = robot.params()
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        to_pose = AddGtmrVisual(builder, scene_graph, robot)
        yaw, p_WB = 0.4, np.array([1.0, 2.0, 1.5])
        pose = builder.AddSystem(ConstantVectorSource(np.concatenate([quat_from_yaw(yaw), p_WB])))
        builder.Connect(pose.get_output_port(), to_pose.get_input_port())
        config = CameraConfig(width=320, height=240, fov_y_deg=60.0, supersample=supersample,
                              crop=CropConfig(enabled=False))
        dut = AddRobotCamera(builder, scene_graph, params, config, add_sampler=True)
        X_WS = RigidTransform(RotationMatrix.MakeZRotation(yaw), p_WB) @ dut.X_BS
        rng = np.random.default_rng(4)
        # Plates 2 m ahead on a 3x3 grid, jittered by fractions of a pixel.
        plates = [np.array([x, y, 2.0]) + [*rng.uniform(-0.005, 0.005, 2), 0.0]
                  for x in (-0.5, 0.0, 0.5) for y in (-0.35, 0.0, 0.25)]
        source = scene_graph.RegisterSource("test_plates")
        for i, p_SP in enumerate(plates):
            add_green_plate(scene_graph, source, X_WS @ RigidTransform(p_SP), f"plate_{i}")
        self.assertTrue(scene_graph.HasRenderer(RENDERER_NAME))
        diagram = builder.Build()
        context = diagram.CreateDefaultContext()
        image = dut.color_image.Eval(dut.color_image.get_system().GetMyContextFromRoot(context))
        rgba = np.array(image.data, copy=True).reshape(240, 320, 4)
        # Green: the robot's own tool (red) is in view, bottom centre.
        green = (rgba[..., 1] > 150) & (rgba[..., 0] < 80) & (rgba[..., 2] < 80)
        # Coverage from the red channel: background (light blue) 204, plate
        # (lit green) its interior's value.
        r_plate = np.median(rgba[..., 0][green])
        coverage = np.clip((204.0 - rgba[..., 0]) / (204.0 - r_plate), 0.0, 1.0) * (
            rgba[..., 1] > 150)
        K = camera_matrix(config)
        delta_lo, delta_hi = np.full(2, -np.inf), np.full(2, np.inf)
        centroid_errors = []
        for p_SP in plates:
            lo = K @ (p_SP - [0.05, 0.05, 0.0])
            hi = K @ (p_SP + [0.05, 0.05, 0.0])
            lo, hi = lo[:2] / lo[2], hi[:2] / hi[2]
            # This plate's pixels: those inside its bounding box grown by 2 px.
            u0, v0 = np.floor(lo).astype(int) - 2
            u1, v1 = np.ceil(hi).astype(int) + 2
            v, u = np.nonzero(green[v0:v1 + 1, u0:u1 + 1])
            self.assertGreater(len(u), 50)
            if supersample > 1:
                # Block-averaged: edge pixels are blends, so check the coverage
                # centroid and area. 2x2 samples per pixel put each edge on a
                # half-pixel grid: a centroid is good to 1/4 px, their mean
                # over the plates' random phases much better; the area to a
                # quarter pixel along the perimeter (~10 %).
                c = coverage[v0:v1 + 1, u0:u1 + 1]
                vv, uu = np.mgrid[v0:v1 + 1, u0:u1 + 1]
                centroid = np.array([np.sum(c * uu), np.sum(c * vv)]) / c.sum()
                centre = K @ p_SP
                np.testing.assert_allclose(centroid, centre[:2] / centre[2], atol=0.25)
                centroid_errors.append(centroid - centre[:2] / centre[2])
                np.testing.assert_allclose(c.sum(), np.prod(hi - lo), rtol=0.12)
                continue
            first = np.array([u.min() + u0, v.min() + v0])
            last = np.array([u.max() + u0, v.max() + v0])
            # Lit iff lo + δ ≤ centre ≤ hi + δ.
            delta_lo = np.maximum(delta_lo, np.maximum(first - 1 - lo, last - hi))
            delta_hi = np.minimum(delta_hi, np.minimum(first - lo, last + 1 - hi))
        if supersample > 1:
            np.testing.assert_allclose(np.mean(centroid_errors, axis=0), 0.0, atol=0.08)
        else:
            np.testing.assert_array_less(delta_lo, 0.05)
            np.testing.assert_array_less(-0.05, delta_hi)
            np.testing.assert_array_less(delta_hi - delta_lo, 0.45)
        # +x_S right, +y_S down: the plate at (+0.5, +0.25) m is right of and
        # below the centre, around pixel (211.5, 145.5).
        self.assertTrue(green[142:150, 208:216].all())
        # The sampled image has the configured size.
        sampled = dut.sampled_image.Eval(diagram.GetSubsystemContext(
            dut.sampled_image.get_system(), context))
        self.assertEqual((sampled.width(), sampled.height()), (320, 240))
        self.assertEqual((image.width(), image.height()), (320, 240))


if __name__ == "__main__":
    unittest.main()


GL_CHECK = r"""
import json, sys
import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder
from handover.human.body import HumanModelConfig
from handover.human.visual import AddHumanVisual
from handover.perception.camera import AddRobotCamera, CameraConfig, renderer_type
from handover.perception.marker_fit import MarkerTrunkEstimator, rgba_to_gray
from handover.robot.config import AddGtmrVisual, load_robot
from handover.robot.model import hover_state

robot = load_robot("quadrotor"); params = robot.params(); human = HumanModelConfig()
camera = CameraConfig(renderer=sys.argv[1])
b = DiagramBuilder(); sg = b.AddSystem(SceneGraph())
pose = AddGtmrVisual(b, sg, robot); visual = AddHumanVisual(b, sg, human)
onboard = AddRobotCamera(b, sg, params, camera)
for name, port in [("pose", pose.get_input_port()), ("x_h", visual.state_input),
                   ("hand", visual.hand_target_input)]:
    b.ExportInput(port, name)
d = b.Build(); ctx = d.CreateDefaultContext()
x_r = hover_state(params, p_WB=(0.0, 0.0, 1.6), yaw=0.0)
d.GetInputPort("pose").FixValue(ctx, np.concatenate([x_r[3:7], x_r[0:3]]))
d.GetInputPort("hand").FixValue(ctx, np.zeros(4))
X_WS = RigidTransform(RotationMatrix(), x_r[0:3]) @ onboard.X_BS
p = X_WS.translation()
pipeline = MarkerTrunkEstimator(human, camera)
errors = []
for distance, yaw in [(1.5, 0.0), (2.5, 0.5), (3.0, -0.6)]:
    x_h = np.array([p[0] + distance, p[1], p[2] + 0.2, np.pi + yaw])
    d.GetInputPort("x_h").FixValue(ctx, x_h)
    image = onboard.color_image.Eval(onboard.sensor.GetMyContextFromRoot(ctx))
    estimate = pipeline.estimate_from_detections(pipeline.detect(rgba_to_gray(image)), X_WS)
    errors.append(None if estimate is None else float(np.linalg.norm(estimate.p_WHt - x_h[:3])))
print(json.dumps({"engine": renderer_type(sg), "errors": errors}))
"""


def run_gl_check(renderer: str, env: dict) -> subprocess.CompletedProcess:
    """GL_CHECK in a process of its own: VTK and GL engines in one process
    can fail on an X server, and a failed GL set-up must not touch this one."""
    return subprocess.run([sys.executable, "-c", GL_CHECK, renderer], env=env,
                          capture_output=True, text=True, timeout=300)


class TestRenderEngineGl(unittest.TestCase):
    def test_gl_without_a_display_is_a_clear_error_and_auto_falls_back(self):
        env = {k: v for k, v in os.environ.items() if k != "DISPLAY"}
        failed = run_gl_check("gl", env)
        self.assertNotEqual(failed.returncode, 0)
        self.assertIn("camera.renderer = 'gl' is invalid: expected a display", failed.stderr)
        auto = run_gl_check("auto", env)
        self.assertEqual(auto.returncode, 0, auto.stderr[-2000:])
        self.assertEqual(json.loads(auto.stdout.splitlines()[-1])["engine"],
                         "RenderEngineVtk")

    @unittest.skipUnless(shutil.which("Xvfb"), "needs Xvfb for a virtual display (optional)")
    def test_gl_on_a_virtual_display_measures_the_person(self):
        number = 90 + os.getpid() % 9
        xvfb = subprocess.Popen(["Xvfb", f":{number}", "-screen", "0", "800x600x24"],
                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            socket = Path(f"/tmp/.X11-unix/X{number}")
            for _ in range(600):  # until the server listens (at most a minute)
                if socket.exists() or xvfb.poll() is not None:
                    break
                time.sleep(0.1)
            self.assertTrue(socket.exists(), "Xvfb did not start")
            done = run_gl_check("auto", dict(os.environ, DISPLAY=f":{number}"))
        finally:
            xvfb.terminate()
            xvfb.wait()
        self.assertEqual(done.returncode, 0, done.stderr[-2000:])
        result = json.loads(done.stdout.splitlines()[-1])
        self.assertEqual(result["engine"], "RenderEngineGl")
        self.assertTrue(all(e is not None and e < 0.03 for e in result["errors"]), result)
