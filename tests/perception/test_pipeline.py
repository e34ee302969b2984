"""The pipelined camera (perception/pipeline.py, perception/worker.py): the
replica renders the SceneGraph's frames, the pipeline measures what the
RoiCamera and the ArucoHumanEstimator measure, a frame's measurement is
read at the next tick, and a run's log is the same whether the frames are
measured in this process or in the worker, also when the worker dies."""

import dataclasses
import os
import pickle
import signal
import unittest

import numpy as np
import pytest
from pydrake.math import RigidTransform, RollPitchYaw, RotationMatrix
from pydrake.systems.framework import EventStatus
from pydrake.systems.sensors import ImageRgba8U

from handover.config import ConfigError
from handover.perception.camera import CameraConfig, find_body_frame_id, intrinsics
from handover.perception.human_filter import HumanMeasurement
from handover.perception.pipeline import (FrameMeasurer, PerceptionPipeline, SceneReplica,
                                          perception_scene_spec, pose_from_row, pose_to_row)
from handover.perception.marker_fit import (ArucoEstimatorConfig, MarkerTrunkEstimator,
                                            region_to_gray, rgba_to_gray)
from handover.perception.render_geometry import (NOTHING_IN_VIEW, UNBOUNDED, scene_box,
                                                 scene_hulls)
from handover.perception import worker as perception_worker
from handover.perception.roi_camera import BACKGROUND_RGBA, region_frame_rgb
from handover.control.nmpc import SOLVE_STATS
from handover.config import validate_tree
from handover.sim.scenarios import LoadScenario
from handover.utils import diagrams_dir

PAPER = diagrams_dir() / "paper.yaml"


def paper(pipeline: str, duration: float):
    scenario = LoadScenario(filename=PAPER, scenario_name="paper")
    scenario.camera = dataclasses.replace(scenario.camera, pipeline=pipeline)
    scenario.duration = duration
    return scenario


def run_log(scenario, during=None):
    """The log of `scenario` run to its duration; `during(session, t)` is
    called at each monitor step."""
    from handover.apps.run import build_session

    session = build_session(scenario, meshcat=None, progress=False)
    try:
        if during is not None:
            def monitor(root_context):
                during(session, root_context)
                return EventStatus.DidNothing()
            session.simulator.set_monitor(monitor)
        session.simulator.Initialize()
        session.simulator.AdvanceTo(scenario.duration)
        return session.handover.recorder.arrays(session.simulator.get_context())
    finally:
        session.handover.close()


def assert_same_log(test, a: dict, b: dict):
    """Every channel bit for bit; of the NMPC's statistics, all but its
    measured times."""
    test.assertEqual(a.keys(), b.keys())
    timing = [SOLVE_STATS.index("solve_time"), SOLVE_STATS.index("cpu_time")]
    for name in a:
        x, y = np.array(a[name]), np.array(b[name])
        if name == "nmpc_stats":
            x[:, timing] = y[:, timing] = 0.0
        np.testing.assert_array_equal(x, y, name)


class TestConfig(unittest.TestCase):
    def test_an_unknown_pipeline_names_the_field(self):
        with self.assertRaises(ConfigError) as caught:
            validate_tree(CameraConfig(pipeline="gpu"))
        self.assertIn("pipeline", str(caught.exception))
        self.assertIn("gpu", str(caught.exception))

    def test_poses_travel_exactly(self):
        rng = np.random.default_rng(0)
        from pydrake.math import RigidTransform, RotationMatrix
        from pydrake.common.eigen_geometry import Quaternion
        q = rng.normal(size=4)
        X = RigidTransform(RotationMatrix(Quaternion(q / np.linalg.norm(q))), rng.normal(size=3))
        Y = pose_from_row(pose_to_row(X))
        np.testing.assert_array_equal(X.GetAsMatrix34(), Y.GetAsMatrix34())


@pytest.mark.slow
class TestReplicaAndPipeline(unittest.TestCase):
    """On the paper scenario's own SceneGraph, stepped along a run."""

    def setUp(self):
        cls = self  # a session of its own: each test steps it forward
        from handover.apps.run import build_session
        cls.scenario = paper("none", 2.0)
        cls.session = build_session(cls.scenario, meshcat=None, progress=False)
        handover = cls.session.handover
        cls.scene_graph = handover.diagram.GetSubsystemByName("scene_graph")
        cls.camera = handover.system("camera")
        cls.aruco = handover.system("aruco_estimator")
        cls.camera_frame = find_body_frame_id(cls.scene_graph, "robot_geometry")
        cls.spec, cls.frame_ids = perception_scene_spec(cls.scene_graph, cls.camera_frame)
        cls.session.simulator.Initialize()

    def scene_at(self, t: float):
        """The RoiCamera's frame, its region, the frames' poses and the
        estimator's inputs at time t of the run."""
        self.session.simulator.AdvanceTo(t)
        root = self.session.simulator.get_context()
        ctx = self.camera.GetMyContextFromRoot(root)
        image = np.array(self.camera.color_image_output_port().Eval(ctx).data)
        region = [int(v) for v in self.camera.get_region_output_port().Eval(ctx)]
        query = self.camera.GetInputPort("geometry_query").Eval(ctx)
        poses = np.array([pose_to_row(query.GetPoseInWorld(f)) for f in self.frame_ids])
        x_r = self.aruco.get_robot_state_input_port().Eval(
            self.aruco.GetMyContextFromRoot(root))
        return image, region, poses, np.array(x_r)

    def test_the_spec_pickles_and_the_replica_renders_the_scene(self):
        spec = pickle.loads(pickle.dumps(self.spec))
        self.assertEqual(spec.frames, self.spec.frames)
        replica = SceneReplica(spec, self.scenario.camera, "vtk")
        camera = self.scenario.camera
        for t in (0.4, 1.0, 1.6):
            image, region, poses, _ = self.scene_at(t)
            crop = replica.render(poses, self.camera.X_BS, region)
            self.assertEqual((crop.width(), crop.height()), tuple(region[2:]))
            out = region_frame_rgb(camera, region, crop)
            differ = np.abs(image[:, :, :3].astype(int) - out.astype(int)).max(axis=2) > 0
            # The same pixels but where interpenetrating surfaces meet: those
            # go to the surface drawn first, and the SceneGraph's engine draws
            # in its own order (a few pixels of the forearm's crease).
            self.assertLess(np.count_nonzero(differ), 40, t)
            drawn = np.any(out != BACKGROUND_RGBA[:3], axis=2)
            self.assertGreater(np.count_nonzero(drawn), 2000, t)  # the person, not a blank
            # The gray of the region alone is the full frame's gray, bit for bit.
            full = ImageRgba8U(camera.width, camera.height)
            full.mutable_data[:] = BACKGROUND_RGBA
            x0, y0, w, h = region
            full.mutable_data[y0:y0 + h, x0:x0 + w] = np.asarray(crop.data)
            np.testing.assert_array_equal(
                region_to_gray(crop, region, camera.width, camera.height, BACKGROUND_RGBA),
                rgba_to_gray(full))
            self.assertLess(w * h, camera.width * camera.height)  # a crop, not the frame

    def test_the_scene_box_holds_every_drawn_pixel(self):
        # The replica renders the full frame from cameras turned at random
        # about the robot's: every pixel the renderer draws lies in
        # `scene_box`, and a frame with nothing in view is the clear colour.
        camera = self.scenario.camera
        replica = SceneReplica(self.spec, camera, "vtk")
        hulls = scene_hulls((g.frame, g.shape, g.X_FG) for g in self.spec.geometries)
        self.assertIsNotNone(hulls)
        _, _, poses, _ = self.scene_at(1.0)
        X_WP = pose_from_row(poses[self.spec.camera_frame])
        rng = np.random.default_rng(3)
        seen = {"box": 0, "nothing": 0}
        for k in range(24):
            turn = RotationMatrix(RollPitchYaw(rng.uniform(-0.3, 0.3), rng.uniform(-1.2, 1.2),
                                               rng.uniform(-0.3, 0.3)))
            X_PS = RigidTransform(turn @ self.camera.X_BS.rotation(),
                                  self.camera.X_BS.translation())
            box = scene_box(hulls, poses, X_WP @ X_PS, intrinsics(camera), camera.width,
                            camera.height, camera.clip_near)
            image = replica.render(poses, X_PS, (0, 0, camera.width, camera.height))
            drawn = np.any(np.asarray(image.data)[:, :, :3] != BACKGROUND_RGBA[:3], axis=2)
            if box == NOTHING_IN_VIEW:
                seen["nothing"] += 1
                self.assertFalse(drawn.any(), k)
                continue
            self.assertNotEqual(box, UNBOUNDED)
            seen["box"] += 1
            v, u = np.nonzero(drawn)
            self.assertTrue(len(u) > 0, k)
            self.assertTrue(u.min() - 0.5 >= box[0] and u.max() + 0.5 <= box[1]
                            and v.min() - 0.5 >= box[2] and v.max() + 0.5 <= box[3],
                            (k, box, (u.min(), u.max(), v.min(), v.max())))
        self.assertGreater(seen["box"], 3)
        self.assertGreater(seen["nothing"], 3)

    def test_what_the_replica_leaves_out_is_the_clear_colour(self):
        # `render_visible` renders only what the geometry can cover: pasted
        # into the region, the frame is the region's own render but for a few
        # pixels on edges (VTK's crop rounds its projection and anti-aliases
        # its border differently), and the marker detections are the same.
        camera = self.scenario.camera
        replica = SceneReplica(self.spec, camera, "vtk")
        estimator = MarkerTrunkEstimator(self.scenario.human, camera, ArucoEstimatorConfig())
        for t in (0.4, 1.0, 1.6):
            _, region, poses, _ = self.scene_at(t)
            full_region = (0, 0, camera.width, camera.height)
            for which in (region, full_region):
                rendered, image = replica.render_visible(poses, self.camera.X_BS, which)
                self.assertIsNotNone(rendered)
                self.assertLessEqual(rendered[2] * rendered[3], which[2] * which[3], (t, which))
                if which == full_region:  # the person fills a part of the frame
                    self.assertLess(rendered[2] * rendered[3], 0.6 * which[2] * which[3], t)
                ours = region_to_gray(image, rendered, camera.width, camera.height,
                                      BACKGROUND_RGBA, within=which)
                reference = region_to_gray(replica.render(poses, self.camera.X_BS, which),
                                           which, camera.width, camera.height,
                                           BACKGROUND_RGBA)
                # (The markers' crop of today's regions differs from the full
                # frame by 20-60 pixels on these frames.)
                self.assertLess(np.count_nonzero(ours != reference), 80, (t, which))
                a, b = estimator.detect(ours, which), estimator.detect(reference, which)
                self.assertEqual(sorted(a), sorted(b), (t, which))
                self.assertGreaterEqual(len(a), 1, t)
                for i in a:
                    np.testing.assert_allclose(a[i], b[i], atol=0.05)
        # Turned away from the person: nothing rendered, nothing to draw.
        X_PS = RigidTransform(self.camera.X_BS.rotation() @ RotationMatrix.MakeXRotation(np.pi),
                              self.camera.X_BS.translation())
        rendered, image = replica.render_visible(poses, X_PS, full_region)
        self.assertIsNone(rendered)
        self.assertIsNone(image)
        drawn = np.asarray(replica.render(poses, X_PS, full_region).data)[:, :, :3]
        self.assertTrue(np.all(drawn == BACKGROUND_RGBA[:3]))

    def test_the_pipeline_measures_what_the_estimator_measures(self):
        measurer = FrameMeasurer(PerceptionPipeline(
            self.session.handover.params, self.scenario.camera, self.scenario.human,
            self.scene_graph, self.camera_frame, enabled=False).setup)
        layout = measurer.layout
        measured = 0
        for t in (0.5, 0.9, 1.3, 1.7):
            _, region, poses, x_r = self.scene_at(t)
            request = layout.empty()
            request[0], request[1] = t, 1.0
            request[layout.x_r], request[layout.region] = x_r, region
            request[layout.poses] = poses.ravel()
            ours_vector, _ = measurer.measure(request)
            theirs_vector, _, _ = self.aruco._measure(self.aruco.GetMyContextFromRoot(
                self.session.simulator.get_context()))
            ours, theirs = HumanMeasurement(ours_vector), HumanMeasurement(theirs_vector)
            self.assertEqual(ours.valid, theirs.valid, t)
            self.assertEqual(ours.n_markers, theirs.n_markers, t)
            self.assertEqual(ours.time, theirs.time)
            if ours.valid:
                measured += 1
                np.testing.assert_allclose(ours_vector[:4], theirs_vector[:4], atol=2e-4)
        self.assertGreaterEqual(measured, 3)


@pytest.mark.slow
class TestPipelinedRuns(unittest.TestCase):
    def test_a_frame_is_read_at_the_next_tick(self):
        # The filter gets frame k's measurement at tick k + 1 (the
        # ArucoHumanEstimator's timing); the pipeline's state keeps frame k - 1's.
        seen = []

        def during(session, root):
            pipeline = session.handover.perception()
            ctx = pipeline.GetMyContextFromRoot(root)
            t = root.get_time()
            now = HumanMeasurement(pipeline.get_measurement_output_port().Eval(ctx))
            before = HumanMeasurement(pipeline.get_delivered_measurement_output_port().Eval(ctx))
            seen.append((t, float(now.time), float(before.time)))

        run_log(paper("main", 0.3), during)
        period = 1.0 / 60.0
        for t, now, before in seen:
            if t > 2 * period:
                self.assertLessEqual(now, t + 1e-12)
                self.assertGreater(now, t - period - 1e-9)
                self.assertAlmostEqual(before, now - period, places=9)

    def test_a_frame_is_sent_before_the_frame_before_is_read(self):
        # So that a worker slower than this process finds frame k queued when
        # it ends frame k - 1: at each tick the request goes out first, then
        # the filter and the pipeline read the frame before's measurement.
        calls = []

        def during(session, root):
            measurer = session.handover.perception()._measurer
            if not calls:
                submit, result = measurer.submit, measurer.result

                def recorded(kind, function):
                    def call(request):
                        calls.append((kind, float(request[0])))
                        return function(request)
                    return call
                measurer.submit = recorded("submit", submit)
                measurer.result = recorded("result", result)
                calls.append(("start", root.get_time()))

        run_log(paper("main", 0.3), during)
        sent = {t: i for i, (kind, t) in enumerate(calls) if kind == "submit"}
        first_read = {}
        for i, (kind, t) in enumerate(calls):
            if kind == "result":
                first_read.setdefault(t, i)
        times = sorted(sent)
        self.assertGreater(len(times), 10)
        for before, frame in zip(times, times[1:]):
            if before in first_read:
                self.assertLess(sent[frame], first_read[before], (frame, calls[-20:]))

    def test_the_worker_gives_the_same_log_as_this_process(self):
        # Also across OpenCV's thread counts: the worker detects on one
        # thread (`worker.limit_opencv_threads`), this process on its pool.
        in_process = run_log(paper("main", 0.8))
        in_worker = run_log(paper("worker", 0.8))
        assert_same_log(self, in_process, in_worker)
        valid = in_process["measurement"][:, 4] > 0.5
        self.assertGreater(np.mean(valid), 0.4)

    def test_a_dead_worker_is_replaced_by_this_process(self):
        # The worker is killed mid-run: the run goes on, says so, and its log is
        # the same as if the frames had been measured here from the start.
        killed = []

        def during(session, root):
            if root.get_time() > 0.4 and not killed:
                measurer = session.handover.perception()._measurer
                os.kill(measurer.pid, signal.SIGKILL)
                killed.append(root.get_time())

        with self.assertLogs("handover.workers", level="ERROR") as logs:
            in_worker = run_log(paper("worker", 0.8), during)
        self.assertTrue(killed)
        self.assertIn("perception worker", "\n".join(logs.output))
        self.assertIn("computing in this process", "\n".join(logs.output))
        assert_same_log(self, run_log(paper("main", 0.8)), in_worker)

    def test_a_worker_whose_run_ended_exits_quietly(self):
        """The run's pipe closes while the worker measures a frame (a run that
        ended, or was stopped): the worker exits with status 0 and prints no
        traceback (it died on a BrokenPipeError)."""
        import socket
        import subprocess
        import sys
        from multiprocessing.connection import Connection
        from pathlib import Path

        from handover.apps.run import build_session

        session = build_session(paper("main", 0.1), meshcat=None, progress=False)
        try:
            session.simulator.AdvanceTo(0.1)
            pipeline = session.handover.perception()
            request = pipeline.request(pipeline.GetMyContextFromRoot(
                session.simulator.get_context())).copy()
            setup = pipeline.setup
        finally:
            session.handover.close()
        self.assertGreater(request[1], 0.5)  # a frame to measure
        ours, theirs = socket.socketpair()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join([str(Path(__file__).resolve().parents[2])]
                                            + env.get("PYTHONPATH", "").split(os.pathsep))
        worker = subprocess.Popen(
            [sys.executable, "-m", "handover.workers", str(theirs.fileno())],
            pass_fds=[theirs.fileno()], stdin=subprocess.DEVNULL, stderr=subprocess.PIPE,
            env=env)
        theirs.close()
        connection = Connection(ours.detach())
        connection.send(("handover.perception.worker:perception_service", setup, 0.0))
        self.assertEqual(connection.recv()[0], "ready")
        connection.send_bytes(perception_worker.MEASURE + request.tobytes())
        connection.close()
        _, stderr = worker.communicate(timeout=60)
        self.assertEqual(worker.returncode, 0)
        self.assertNotIn(b"Traceback", stderr)

    def test_debug_images_need_the_estimator(self):
        scenario = paper("main", 0.1)
        from handover.sim.diagram import MakeHandoverDiagram
        handover = MakeHandoverDiagram(scenario)
        with self.assertRaises(ValueError) as caught:
            PerceptionPipeline(handover.params, scenario.camera, scenario.human,
                               handover.diagram.GetSubsystemByName("scene_graph"),
                               find_body_frame_id(handover.diagram.GetSubsystemByName(
                                   "scene_graph"), "robot_geometry"),
                               aruco=ArucoEstimatorConfig(debug_image=True))
        self.assertIn("debug_image", str(caught.exception))

class TestOpenCvThreads(unittest.TestCase):
    def setUp(self):
        import cv2
        self.addCleanup(cv2.setNumThreads, cv2.getNumThreads())

    def test_the_worker_detects_on_one_thread(self):
        from unittest import mock
        from handover.perception import worker
        with mock.patch.dict(os.environ):
            os.environ.pop(worker.OPENCV_THREADS_ENV, None)
            self.assertEqual(worker.limit_opencv_threads(), 1)

    def test_a_thread_count_the_user_set_is_kept(self):
        import cv2
        from unittest import mock
        from handover.perception import worker
        cv2.setNumThreads(2)
        with mock.patch.dict(os.environ, {worker.OPENCV_THREADS_ENV: "2"}):
            self.assertEqual(worker.limit_opencv_threads(), 2)


if __name__ == "__main__":
    unittest.main()
