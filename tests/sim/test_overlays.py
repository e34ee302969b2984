import html as html_lib
import json
import math
import re
import shutil
import subprocess
import tempfile
import unittest
from pathlib import Path

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.geometry import (Meshcat, MeshcatVisualizer, MeshcatVisualizerParams,
                              Sphere)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.multibody.plant import AddMultibodyPlantSceneGraph
from pydrake.multibody.tree import SpatialInertia
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from handover import frames
from handover.frames import YM_P, YM_SIZE
from handover.sim import overlays as ov
from handover.sim import replay_html as rh
from handover.control import ocp_terms as ot
from handover.perception.camera import CameraConfig, camera_matrix, fov_angles
from handover.config import ConfigError, load_config

from handover.robot.config import load_robot

N = 10  # horizon steps of the test runs (K = 11 nodes)
K = N + 1
D_G = 0.45  # guard distance [m]
FPS = 64.0  # the recording's frame rate (MeshcatVisualizer's default 1/64 s)
#: The paths' period; k * PATH is on the 1/30 s period too (PATH = 8/60 s).
PATH = ov.ReplayOverlaysConfig().path_period


def _unit(q):
    q = np.asarray(q, dtype=float)
    return q / np.linalg.norm(q)


def _yaw(psi):
    c, s = math.cos(psi), math.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


class TestGeometry(unittest.TestCase):
    def setUp(self):
        self.rng = np.random.default_rng(7)

    def test_reference_in_world_inverts_eq7(self):
        n = 4
        reference = self.rng.normal(size=(K, YM_SIZE))
        x_h = self.rng.normal(size=(K, 4))
        dut = ov.reference_in_world(reference.ravel(), x_h)
        # eq. (7) through the OCP's own function: Ht_p_B of the mapped points.
        x = np.zeros((K, 17 + n))
        x[:, 0:3] = dut
        x[:, 3] = 1.0
        x[:, 13 + n:] = x_h
        p_HtB = frames.trunk_relative_pose(x)[0]
        np.testing.assert_allclose(p_HtB, reference[:, YM_P], atol=1e-12)
        # One pose for all nodes is the same as that pose repeated.
        np.testing.assert_allclose(ov.reference_in_world(reference, x_h[0]),
                                   ov.reference_in_world(reference, np.tile(x_h[0], (K, 1))))
        # By hand, node 3.
        k = 3
        np.testing.assert_allclose(
            dut[k], x_h[k, :3] + _yaw(x_h[k, 3]) @ reference[k, YM_P], atol=1e-12)

    def test_segment_transform_joins_the_ends(self):
        pairs = [(self.rng.normal(size=3), self.rng.normal(size=3)) for _ in range(20)]
        pairs += [((0, 0, 1.0), (0, 0, 0.0)), ((0, 0, 0.0), (0, 0, 2.0)),
                  ((1.0, 2.0, 3.0), (1.0, 2.0, 3.0 - 1e-7))]
        for p_a, p_b in pairs:
            X, length = ov.segment_transform(p_a, p_b)
            np.testing.assert_allclose(length, np.linalg.norm(np.subtract(p_b, p_a)))
            np.testing.assert_allclose(X @ np.array([0, 0, -0.5 * length]), p_a, atol=1e-12)
            np.testing.assert_allclose(X @ np.array([0, 0, 0.5 * length]), p_b, atol=1e-12)
            self.assertTrue(X.rotation().IsValid())
        # A path's segments are its pairs' (a repeated node included).
        path = np.array([p for pair in pairs for p in pair], dtype=float)
        for k, (X, length) in enumerate(ov.path_segments(path)):
            X_k, length_k = ov.segment_transform(path[k], path[k + 1])
            self.assertEqual(length, length_k)
            np.testing.assert_array_equal(X.GetAsMatrix4(), X_k.GetAsMatrix4())
        X, length = ov.segment_transform((1.0, 2.0, 3.0), (1.0, 2.0, 3.0))
        self.assertEqual(length, 0.0)
        np.testing.assert_allclose(X.GetAsMatrix4(), RigidTransform([1.0, 2.0, 3.0]).GetAsMatrix4())

    def test_camera_pose_is_the_mount_composed_with_the_body_pose(self):
        params = load_robot("quadrotor").params()
        q = _unit([0.9, 0.1, -0.2, 0.3])
        x_r = np.concatenate([[1.0, -2.0, 1.5], q, np.zeros(6), np.ones(params.n)])
        X_WB = RigidTransform(Quaternion(q), x_r[:3])
        X_BS = RigidTransform(RotationMatrix(params.R_BS), params.p_BS)
        expected = (X_WB @ X_BS).GetAsMatrix4()
        dut = ov.camera_pose(x_r, params.p_BS, params.R_BS)
        np.testing.assert_allclose(dut.GetAsMatrix4(), expected, atol=1e-12)
        # A slightly non-unit quaternion is the same attitude.
        x_r[3:7] *= 1.3
        np.testing.assert_allclose(ov.camera_pose(x_r, params.p_BS, params.R_BS).GetAsMatrix4(),
                                   expected, atol=1e-12)
        for bad in ([0.0, 0.0, 0.0, 0.0], [np.nan, 0.0, 0.0, 1.0]):
            x_r[3:7] = bad
            with self.assertRaisesRegex(ValueError, "q_WB"):
                ov.camera_pose(x_r, params.p_BS, params.R_BS)

    def test_fov_pyramid_edges_are_the_image_corners_and_constraint_19(self):
        for config in (CameraConfig(), CameraConfig(width=320, height=240, fov_y_deg=45.0)):
            alpha_h, alpha_v = fov_angles(config)
            V = ov.fov_pyramid_vertices(alpha_h, alpha_v, 1.5)
            np.testing.assert_allclose(V[0], 0.0)
            np.testing.assert_allclose(V[1:, 2], 1.5)
            # The corners project (OpenCV pinhole) to the image's outer pixel edges.
            uv = (camera_matrix(config) @ V[1:].T).T
            uv = uv[:, :2] / uv[:, 2:]
            w, h = config.width, config.height
            np.testing.assert_allclose(
                uv, [[w - 0.5, h - 0.5], [-0.5, h - 0.5], [-0.5, -0.5], [w - 0.5, -0.5]],
                atol=1e-9)
            # Points just inside the drawn pyramid satisfy the NMPC's FoV
            # constraints (19); just outside, one of them fails.
            for corner in V[1:]:
                for scale, inside in ((0.99, True), (1.01, False)):
                    p = np.array([scale * corner[0], scale * corner[1], corner[2]])
                    g = ot.fov_constraints(p, alpha_h, alpha_v)[0]
                    self.assertEqual(bool(np.all(g >= 0)), inside)
            mesh = ov.fov_pyramid_mesh(alpha_h, alpha_v, 1.5)
            self.assertEqual(mesh.num_triangles(), 4)
            self.assertEqual(mesh.num_vertices(), 5)

    def test_guard_transform_spans_the_trunk_axis(self):
        x_h = np.array([0.4, -1.2, 1.43, 0.7])
        X = ov.guard_transform(x_h, 1.43, 0.35)
        height = 1.43 + 0.35
        np.testing.assert_allclose(X @ np.array([0, 0, -0.5 * height]), [0.4, -1.2, 0.0],
                                   atol=1e-12)
        np.testing.assert_allclose(X @ np.array([0, 0, 0.5 * height]), [0.4, -1.2, 1.78],
                                   atol=1e-12)


class TestConfig(unittest.TestCase):
    def test_defaults_and_yaml(self):
        ov.ReplayOverlaysConfig().validate()
        dut = load_config(ov.ReplayOverlaysConfig, data="""
publish_period: 0.05
show_fov: false
fov_depth: 2.0
prediction: {rgba: [0, 1, 0, 0.5], node_radius: 0.0, segment_radius: 0.01}
""")
        self.assertEqual(dut.publish_period, 0.05)
        self.assertFalse(dut.show_fov)
        self.assertEqual(dut.prediction.rgba, [0, 1, 0, 0.5])
        self.assertEqual(dut.reference.rgba, ov.ReplayOverlaysConfig().reference.rgba)

    def test_bad_values_name_the_field(self):
        cases = {
            "publish_period": "publish_period: 0.0",
            "path_period": "path_period: 5.0",
            "prefix": "prefix: overlays",
            "reference_human": "reference_human: future",
            "fov_depth": "fov_depth: -1.0",
            "guard_rgba": "guard_rgba: [1, 0, 0]",
            "prediction.rgba": "prediction: {rgba: [2, 0, 0, 1]}",
            "reference.node_radius, segment_radius":
                "reference: {node_radius: 0.0, segment_radius: 0.0}",
        }
        for field, text in cases.items():
            with self.subTest(field=field):
                with self.assertRaises(ConfigError) as cm:
                    load_config(ov.ReplayOverlaysConfig, data=text)
                self.assertEqual(cm.exception.field, field)

    def test_bad_constructor_arguments(self):
        params = load_robot("quadrotor").params()
        with self.assertRaises(ConfigError):
            ov.ReplayOverlays(None, params, CameraConfig(), 0, D_G)
        with self.assertRaises(ConfigError):
            ov.ReplayOverlays(None, params, CameraConfig(), N, -0.1)


def _linear(v0, v1, duration):
    """A TrajectorySource from v0 at t = 0 to v1 at t = duration, linear."""
    v0, v1 = np.asarray(v0, dtype=float), np.asarray(v1, dtype=float)
    return TrajectorySource(PiecewisePolynomial.FirstOrderHold(
        [0.0, duration], np.column_stack([v0, v1])))


class _RunHarness:
    """Short runs recorded in one shared Meshcat (a mixin of the TestCases below)."""

    @classmethod
    def setUpClass(cls):
        cls.meshcat = Meshcat()
        cls.params = load_robot("quadrotor").params()
        cls.n = cls.params.n

    def setUp(self):
        self.meshcat.Delete()
        self.meshcat.DeleteRecording()

    def _inputs(self, duration):
        """Moving inputs: their values at t = 0 and t = duration (linear between)."""
        rng = np.random.default_rng(3)
        nx = 17 + self.n
        x_h = (np.array([0.5, 0.2, 1.43, 0.3]), np.array([1.5, -0.3, 1.43, 1.1]))
        reference = rng.normal(scale=0.8, size=(K, YM_SIZE))
        reference2 = reference + rng.normal(scale=0.2, size=(K, YM_SIZE))
        q = _unit([0.95, 0.05, 0.0, 0.3])
        x_r = (np.concatenate([[2.0, 1.0, 1.2], q, np.zeros(6), np.ones(self.n)]),
               np.concatenate([[1.0, 2.0, 1.4], q, np.zeros(6), np.ones(self.n)]))
        predicted = []
        for i in range(2):
            X = np.zeros((K, nx))
            X[:, 0:3] = x_r[i][:3] + np.outer(np.linspace(0, 1, K), [0.5, -0.2, 0.1 * i])
            X[:, 3] = 1.0
            # The predicted person walks over the horizon, away from the current x_h.
            X[:, 13 + self.n:] = x_h[i] + np.outer(np.linspace(0, 1, K), [0.4, 0.3, 0.0, 0.5])
            predicted.append(X.ravel())
        return dict(reference=(reference.ravel(), reference2.ravel()), x_h=x_h, x_r=x_r,
                    predicted_trajectory=tuple(predicted))

    def _build(self, connect, duration, config=None, with_visualizer=False):
        builder = DiagramBuilder()
        visualizer = None
        if with_visualizer:
            plant, scene_graph = AddMultibodyPlantSceneGraph(builder, 0.0)
            body = plant.AddRigidBody("ball", SpatialInertia.SolidSphereWithMass(1.0, 0.1))
            plant.RegisterVisualGeometry(body, RigidTransform(), Sphere(0.1), "ball",
                                         [1, 0, 0, 1])
            plant.Finalize()
            visualizer = MeshcatVisualizer.AddToBuilder(
                builder, scene_graph, self.meshcat, MeshcatVisualizerParams())
        dut = ov.AddReplayOverlays(builder, self.meshcat, self.params, CameraConfig(), N,
                                   D_G, config)
        inputs = self._inputs(duration)
        for name in connect:
            source = builder.AddSystem(_linear(*inputs[name], duration))
            builder.Connect(source.get_output_port(), dut.GetInputPort(name))
        diagram = builder.Build()
        return Simulator(diagram), dut, visualizer, inputs

    @staticmethod
    def _at(values, t, duration):
        v0, v1 = values
        return v0 + (t / duration) * (v1 - v0)


class TestReplayOverlays(_RunHarness, unittest.TestCase):
    """Recordings read back from StaticHtml."""

    def test_recording_holds_every_overlay_at_the_inputs_mapped_to_the_world(self):
        duration = 3.0
        simulator, dut, visualizer, inputs = self._build(
            ("reference", "predicted_trajectory", "x_r", "x_h"), duration,
            with_visualizer=True)
        visualizer.StartRecording()  # Meshcat's recording, shared with the overlays
        simulator.AdvanceTo(duration)
        visualizer.StopRecording()
        visualizer.PublishRecording()
        html = self.meshcat.StaticHtml()

        objects = {c["path"] for c in rh.static_html_commands(html)
                   if c["type"] == "set_object"}
        for overlay in (ov.REFERENCE, ov.PREDICTION):
            for k in range(K):
                self.assertIn(dut.node_path(overlay, k), objects)
            for k in range(N):
                self.assertIn(dut.segment_path(overlay, k) + "/unit", objects)
            self.assertNotIn(dut.segment_path(overlay, N) + "/unit", objects)
        for part in ((ov.FOV, "faces"), (ov.FOV, "edges"), (ov.GUARD, "cylinder")):
            self.assertIn(dut.path(*part), objects)

        rec = rh.recorded_tracks(html)
        self.assertEqual(rec.fps, FPS)
        # The geometry's tracks are in the same recording.
        self.assertTrue(any(p.startswith("/drake/visualizer/") for p in rec.tracks))
        # Keys all along the run: the paths every 8/60 s, FoV and guard every 1/30 s.
        self.assertGreaterEqual(len(rec.keys(dut.node_path(ov.PREDICTION, 0), "position")),
                                int(duration / PATH))
        self.assertGreaterEqual(len(rec.keys(dut.path(ov.GUARD), "position")), 90)

        n = self.n
        for t in (k * PATH for k in (2, 5, 8, 17)):  # on both periods, t * 64 not an integer
            with self.subTest(t=t):
                x_h = self._at(inputs["x_h"], t, duration)
                x_r = self._at(inputs["x_r"], t, duration)
                X = self._at(inputs["predicted_trajectory"], t, duration).reshape(K, -1)
                y = self._at(inputs["reference"], t, duration).reshape(K, YM_SIZE)
                # Prediction: p_WB of each node; segments join consecutive nodes.
                for k in range(K):
                    np.testing.assert_allclose(
                        rec.value_at(dut.node_path(ov.PREDICTION, k), "position", t),
                        X[k, 0:3], atol=1e-9)
                for k in range(N):
                    path = dut.segment_path(ov.PREDICTION, k)
                    np.testing.assert_allclose(rec.value_at(path, "position", t),
                                               0.5 * (X[k, 0:3] + X[k + 1, 0:3]), atol=1e-9)
                    np.testing.assert_allclose(
                        rec.value_at(path + "/unit", "scale", t)[2],
                        np.linalg.norm(X[k + 1, 0:3] - X[k, 0:3]), atol=1e-9)
                # Reference: node k in W with the PREDICTED person of node k.
                for k in range(K):
                    x_hk = X[k, 13 + n:]
                    expected = x_hk[:3] + _yaw(x_hk[3]) @ y[k, YM_P]
                    np.testing.assert_allclose(
                        rec.value_at(dut.node_path(ov.REFERENCE, k), "position", t),
                        expected, atol=1e-9)
                # FoV: at O_S, attitude R_WS (three.js quaternion x, y, z, w).
                R_WB = Quaternion(_unit(x_r[3:7])).rotation()
                np.testing.assert_allclose(rec.value_at(dut.path(ov.FOV), "position", t),
                                           x_r[:3] + R_WB @ self.params.p_BS, atol=1e-9)
                qx, qy, qz, qw = rec.value_at(dut.path(ov.FOV), "quaternion", t)
                np.testing.assert_allclose(Quaternion(qw, qx, qy, qz).rotation(),
                                           R_WB @ self.params.R_BS, atol=1e-9)
                # Guard: on the trunk axis.
                np.testing.assert_allclose(
                    rec.value_at(dut.path(ov.GUARD), "position", t),
                    x_h[:3] + [0.0, 0.0, 0.5 * (0.35 - 1.43)], atol=1e-9)
                for overlay in ov.OVERLAYS:
                    self.assertIs(rec.value_at(dut.path(overlay), "visible", t), True)

    def test_reference_with_the_current_person(self):
        duration = 1.0
        config = ov.ReplayOverlaysConfig(reference_human="current")
        simulator, dut, _, inputs = self._build(
            ("reference", "predicted_trajectory", "x_h"), duration, config)
        self.meshcat.StartRecording(FPS)
        simulator.AdvanceTo(duration)
        self.meshcat.StopRecording()
        self.meshcat.PublishRecording()
        rec = rh.recorded_tracks(self.meshcat.StaticHtml())
        t = 5 * PATH
        x_h = self._at(inputs["x_h"], t, duration)
        y = self._at(inputs["reference"], t, duration).reshape(K, YM_SIZE)
        for k in (0, 5, N):
            np.testing.assert_allclose(
                rec.value_at(dut.node_path(ov.REFERENCE, k), "position", t),
                x_h[:3] + _yaw(x_h[3]) @ y[k, YM_P], atol=1e-9)

    def test_missing_inputs_draw_only_what_they_can(self):
        cases = {
            (): (),
            ("x_h",): (ov.GUARD,),
            ("reference",): (),
            ("reference", "x_h"): (ov.REFERENCE, ov.GUARD),
            ("predicted_trajectory",): (ov.PREDICTION,),
            ("reference", "predicted_trajectory"): (ov.REFERENCE, ov.PREDICTION),
            ("x_r",): (ov.FOV,),
        }
        for connect, drawn in cases.items():
            with self.subTest(connect=connect):
                self.meshcat.Delete()
                self.meshcat.DeleteRecording()
                simulator, dut, _, _ = self._build(connect, 0.5)
                self.meshcat.StartRecording(FPS)
                simulator.AdvanceTo(0.5)
                self.meshcat.StopRecording()
                self.meshcat.PublishRecording()
                html = self.meshcat.StaticHtml()
                objects = {c["path"] for c in rh.static_html_commands(html)
                           if c["type"] == "set_object"}
                for overlay in ov.OVERLAYS:
                    made = any(p.startswith(dut.path(overlay) + "/") for p in objects)
                    self.assertEqual(made, overlay in drawn, overlay)

    def test_overlays_switched_off_are_not_drawn(self):
        config = ov.ReplayOverlaysConfig(show_reference=False, show_fov=False)
        simulator, dut, _, _ = self._build(
            ("reference", "predicted_trajectory", "x_r", "x_h"), 0.5, config)
        simulator.AdvanceTo(0.5)
        html = self.meshcat.StaticHtml()
        objects = {c["path"] for c in rh.static_html_commands(html) if c["type"] == "set_object"}
        for overlay, drawn in ((ov.REFERENCE, False), (ov.FOV, False),
                               (ov.PREDICTION, True), (ov.GUARD, True)):
            self.assertEqual(any(p.startswith(dut.path(overlay) + "/") for p in objects), drawn)

    def test_non_finite_input_hides_its_overlay_and_logs_once(self):
        builder = DiagramBuilder()
        dut = ov.AddReplayOverlays(builder, self.meshcat, self.params, CameraConfig(), N, D_G)
        diagram = builder.Build()
        simulator = Simulator(diagram)
        context = dut.GetMyContextFromRoot(simulator.get_mutable_context())
        x_r = np.concatenate([[1.0, 0.0, 1.0], [1.0, 0, 0, 0], np.zeros(6), np.ones(self.n)])
        x_h = np.array([0.0, 0.0, 1.43, 0.0])
        bad_x_r = x_r.copy()
        bad_x_r[0] = np.nan
        zero_q = x_r.copy()
        zero_q[3:7] = 0.0
        dut.get_x_r_input_port().FixValue(context, x_r)
        dut.get_x_h_input_port().FixValue(context, x_h)
        self.meshcat.StartRecording(FPS)
        simulator.AdvanceTo(0.5)
        with self.assertLogs(ov.logger, "WARNING") as logs:
            dut.get_x_r_input_port().FixValue(context, bad_x_r)
            simulator.AdvanceTo(1.0)
            dut.get_x_r_input_port().FixValue(context, zero_q)
            simulator.AdvanceTo(1.5)
        self.assertEqual(len(logs.records), 1)
        self.assertIn(ov.FOV, logs.output[0])
        dut.get_x_r_input_port().FixValue(context, x_r)
        simulator.AdvanceTo(2.0)
        self.meshcat.StopRecording()
        self.meshcat.PublishRecording()
        rec = rh.recorded_tracks(self.meshcat.StaticHtml())
        for t, visible in ((0.3, True), (0.7, False), (1.3, False), (1.7, True)):
            self.assertIs(rec.value_at(dut.path(ov.FOV), "visible", t), visible, t)
            self.assertIs(rec.value_at(dut.path(ov.GUARD), "visible", t), True, t)
        # Hidden frames keep the last good pose (no NaN ever reaches Meshcat).
        for frame, value in rec.keys(dut.path(ov.FOV), "position"):
            self.assertTrue(np.all(np.isfinite(value)), frame)


    def test_zero_prediction_is_hidden_and_the_reference_uses_x_h(self):
        builder = DiagramBuilder()
        dut = ov.AddReplayOverlays(builder, self.meshcat, self.params, CameraConfig(), N, D_G)
        simulator = Simulator(builder.Build())
        context = dut.GetMyContextFromRoot(simulator.get_mutable_context())
        reference = np.zeros((K, YM_SIZE))
        reference[:, 0] = np.linspace(2.0, 1.3, K)
        x_h = np.array([1.0, 2.0, 1.43, 0.5 * np.pi])
        dut.get_reference_input_port().FixValue(context, reference.ravel())
        dut.get_x_h_input_port().FixValue(context, x_h)
        dut.get_predicted_trajectory_input_port().FixValue(context,
                                                           np.zeros(K * (17 + self.n)))
        self.meshcat.StartRecording(FPS)
        # All zeros is the Nmpc's state before its first solve: hidden, silently.
        with self.assertNoLogs(ov.logger, "WARNING"):
            simulator.AdvanceTo(0.5)
        self.meshcat.StopRecording()
        self.meshcat.PublishRecording()
        html = self.meshcat.StaticHtml()
        objects = {c["path"] for c in rh.static_html_commands(html) if c["type"] == "set_object"}
        self.assertFalse(any(p.startswith(dut.path(ov.PREDICTION)) for p in objects))
        rec = rh.recorded_tracks(html)
        # ψ = 90°: x_Ht is y_W, so node k is (1, 2 + x_k, 1.43).
        for k in (0, N):
            np.testing.assert_allclose(
                rec.value_at(dut.node_path(ov.REFERENCE, k), "position", 2 * PATH),
                [1.0, 2.0 + reference[k, 0], 1.43], atol=1e-12)


# Seeks the saved page's animation and reports poses relative to /drake (Drake's
# world: the viewer's root turns z-up into three.js's y-up above /drake).
_PROBE = """
<script>
function probe() {
  const T = MeshCat.THREE;
  const find = (p) => viewer.scene_tree.find(p.split('/').filter(s => s)).object;
  if (typeof viewer === 'undefined' || !viewer.animator.duration) {
    setTimeout(probe, 100);
    return;
  }
  const out = {duration: viewer.animator.duration};
  try {
    viewer.animator.pause();
    viewer.animator.seek(%(time)r);
    const drake = find('/drake');
    drake.updateMatrixWorld(true);
    const inv = new T.Matrix4().copy(drake.matrixWorld).invert();
    for (const path of %(paths)s) {
      const o = find(path);
      const m = new T.Matrix4().multiplyMatrices(inv, o.matrixWorld);
      const p = new T.Vector3(), q = new T.Quaternion(), s = new T.Vector3();
      m.decompose(p, q, s);
      let visible = true;
      for (let a = o; a; a = a.parent) visible = visible && a.visible;
      out[path] = {position: p.toArray(), scale: s.toArray(), visible: visible};
    }
  } catch (e) {
    out.error = String(e);
  }
  document.body.setAttribute('data-probe', JSON.stringify(out));
}
setTimeout(probe, 100);
</script>
"""


@unittest.skipUnless(shutil.which("chromium"), "needs a headless chromium to play the page")
class TestReplayInBrowser(_RunHarness, unittest.TestCase):
    """The saved page played by Meshcat's own viewer (three.js) in headless chromium."""

    def test_the_page_plays_the_overlays_at_the_recorded_poses(self):
        duration = 1.0
        simulator, dut, _, inputs = self._build(
            ("reference", "predicted_trajectory", "x_h"), duration)
        # x_r fixed: good until 0.5 s, then NaN (the FoV hides, with a warning).
        context = dut.GetMyContextFromRoot(simulator.get_mutable_context())
        x_r = inputs["x_r"][0].copy()
        dut.get_x_r_input_port().FixValue(context, x_r)
        self.meshcat.StartRecording(FPS)
        simulator.AdvanceTo(0.5)
        x_r[:] = np.nan
        dut.get_x_r_input_port().FixValue(context, x_r)
        with self.assertLogs(ov.logger, "WARNING"):
            simulator.AdvanceTo(duration)
        self.meshcat.StopRecording()
        self.meshcat.PublishRecording()
        html = self.meshcat.StaticHtml()

        t = 5 * PATH  # published at 2/3 s, keyed at frame floor(2/3 * 64) = 42
        frame_time = math.floor(t * FPS) / FPS
        node = dut.node_path(ov.PREDICTION, 3)
        unit = dut.segment_path(ov.PREDICTION, 3) + "/unit"
        reference = dut.node_path(ov.REFERENCE, 5)
        guard = dut.path(ov.GUARD, "cylinder")
        fov = dut.path(ov.FOV, "faces")
        paths = [node, unit, reference, guard, fov]
        page = html.replace("</body>", _PROBE % dict(time=frame_time, paths=json.dumps(paths))
                            + "</body>")
        with tempfile.TemporaryDirectory() as tmp:
            file = Path(tmp) / "replay.html"
            file.write_text(page)
            result = subprocess.run(
                ["chromium", "--headless=new", "--no-sandbox", "--disable-gpu",
                 "--enable-unsafe-swiftshader", "--use-angle=swiftshader",
                 f"--user-data-dir={tmp}/profile", "--virtual-time-budget=20000",
                 "--dump-dom", file.as_uri()],
                capture_output=True, text=True, timeout=90)
        found = re.search(r'data-probe="([^"]*)"', result.stdout)
        self.assertIsNotNone(found, result.stderr[-2000:])
        out = json.loads(html_lib.unescape(found.group(1)))
        self.assertNotIn("error", out)
        self.assertAlmostEqual(out["duration"], duration, delta=2 / FPS)

        X = self._at(inputs["predicted_trajectory"], t, duration).reshape(K, -1)
        y = self._at(inputs["reference"], t, duration).reshape(K, YM_SIZE)
        x_h = self._at(inputs["x_h"], t, duration)
        # three.js works in float32.
        np.testing.assert_allclose(out[node]["position"], X[3, 0:3], atol=1e-5)
        np.testing.assert_allclose(out[unit]["position"], 0.5 * (X[3, 0:3] + X[4, 0:3]),
                                   atol=1e-5)
        np.testing.assert_allclose(out[unit]["scale"],
                                   [1, 1, np.linalg.norm(X[4, 0:3] - X[3, 0:3])], atol=1e-5)
        x_h5 = X[5, 13 + self.n:]
        np.testing.assert_allclose(out[reference]["position"],
                                   x_h5[:3] + _yaw(x_h5[3]) @ y[5, YM_P], atol=1e-5)
        np.testing.assert_allclose(out[guard]["position"],
                                   x_h[:3] + [0.0, 0.0, 0.5 * (0.35 - 1.43)], atol=1e-5)
        for path in (node, unit, reference, guard):
            self.assertTrue(out[path]["visible"], path)
        self.assertFalse(out[fov]["visible"])


if __name__ == "__main__":
    unittest.main()
