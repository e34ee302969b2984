"""The whole handover: scenarios, the Diagram, and a short run's outputs."""

import copy
import json
import tempfile
import unittest
from pathlib import Path

import numpy as np
import pytest
from pydrake.trajectories import Trajectory

from handover.control.nmpc import SOLVE_STATS
from handover.human.script import HumanWaypoint
from handover.perception.human_filter import HumanMeasurement
from handover.config import ConfigError
from handover.sim.diagram import SUBSYSTEM_NAMES, MakeHandoverDiagram
from handover.sim.scenarios import LoadScenario, replay_periods_off_the_grid, scenario_names
from handover.utils import diagrams_dir

DIAGRAMS = diagrams_dir()
PAPER = DIAGRAMS / "paper.yaml"


class TestScenarios(unittest.TestCase):
    def test_every_scenario_loads(self):
        names = scenario_names(PAPER)
        self.assertTrue({"paper", "paper_no_prediction", "hexarotor", "approach_only",
                         "reach_only"} <= set(names))
        for name in names:
            with self.subTest(name=name):
                scenario = LoadScenario(filename=PAPER, scenario_name=name)
                self.assertGreater(scenario.duration, 0)
        self.assertFalse(LoadScenario(filename=PAPER, scenario_name="paper_no_prediction")
                         .predict_human_motion)
        self.assertEqual(LoadScenario(filename=PAPER, scenario_name="hexarotor").robot.name,
                         "hexarotor")
        true_person = LoadScenario(filename=PAPER, scenario_name="paper_true_person")
        placed = true_person.nmpc_config()
        self.assertEqual((true_person.estimation.human, placed.rti_preparation,
                          placed.solver_process), ("ground_truth", "ahead", "worker"))
        # With the camera its perception worker takes the second core.
        placed = LoadScenario(filename=PAPER, scenario_name="paper").nmpc_config()
        self.assertEqual((placed.rti_preparation, placed.solver_process),
                         ("at_update", "main"))

    def test_start_is_behind_the_person_and_repeatable(self):
        scenario = LoadScenario(filename=PAPER, scenario_name="paper")
        p = scenario.start_p_HtB()
        np.testing.assert_array_equal(p, scenario.start_p_HtB())
        self.assertLess(p[0], 0.0)  # behind: x_Ht < 0
        self.assertTrue(3.0 <= np.hypot(p[0], p[1]) <= 6.0)

    def test_bad_scenario_names_the_field(self):
        with self.assertRaisesRegex(ConfigError, "planner.approach_distance"):
            LoadScenario(data="planner: {approach_distance: 0.3, navigation_radius: 2.0}\n")
        with self.assertRaisesRegex(ConfigError, "stop_at_phase"):
            LoadScenario(data="stop_at_phase: LANDING\n")
        with self.assertRaisesRegex(ConfigError, "robot"):
            LoadScenario(data="estimation: {robot: perfect}\n")


class TestDiagram(unittest.TestCase):
    def connections(self, handover):
        return {
            (out_sys.get_name(), out_sys.get_output_port(out_i).get_name(),
             in_sys.get_name(), in_sys.get_input_port(in_i).get_name())
            for (in_sys, in_i), (out_sys, out_i) in handover.diagram.connection_map().items()}

    def test_builds_with_the_named_subsystems(self):
        scenario = LoadScenario(filename=PAPER, scenario_name="paper")
        scenario.camera.pipeline = "main"  # no worker for a Diagram never run
        handover = MakeHandoverDiagram(scenario)
        for name in SUBSYSTEM_NAMES:
            self.assertTrue(handover.diagram.HasSubsystemNamed(name), name)
        n = handover.params.n
        self.assertEqual(handover.system("gtmr").GetInputPort("u_r").size(), n)
        self.assertEqual(handover.system("nmpc").GetOutputPort("u_r").size(), n)
        # The NMPC drives the plant; the camera's pipeline feeds the person's filter.
        connections = self.connections(handover)
        self.assertIn(("nmpc", "u_r", "gtmr", "u_r"), connections)
        self.assertIn(("scene_graph", "query", "perception", "geometry_query"), connections)
        self.assertIn(("perception", "measurement", "human_filter", "measurement"),
                      connections)
        self.assertIn(("transfer", "grasped", "nmpc", "object_grasped"), connections)
        self.assertIn(("nmpc", "u_r", "robot_estimator", "u_r"), connections)
        pipeline = handover.perception()
        self.assertTrue(pipeline.enabled)
        self.assertEqual(handover.render_engine, "RenderEngineVtk")
        self.assertAlmostEqual(
            pipeline.GetUniquePeriodicDiscreteUpdateAttribute().period_sec(),
            1.0 / scenario.camera.rate_hz)

    def test_the_camera_and_the_estimator_as_two_systems(self):
        scenario = LoadScenario(filename=PAPER, scenario_name="paper")
        scenario.camera.pipeline = "none"
        handover = MakeHandoverDiagram(scenario)
        self.assertIsNone(handover.perception())
        connections = self.connections(handover)
        self.assertIn(("camera", "color_image", "aruco_estimator", "color_image"), connections)
        self.assertIn(("aruco_estimator", "measurement", "human_filter", "measurement"),
                      connections)
        aruco = handover.system("aruco_estimator")
        self.assertTrue(aruco.enabled)
        self.assertAlmostEqual(aruco.GetUniquePeriodicDiscreteUpdateAttribute().period_sec(),
                               1.0 / scenario.camera.rate_hz)

    def test_true_person_samples_no_camera(self):
        # The controller on the true person: the camera is never sampled (no
        # periodic event), so nothing is rendered for nothing, and no worker starts.
        scenario = LoadScenario(filename=PAPER, scenario_name="paper")
        scenario.estimation.human = "ground_truth"
        with self.assertLogs("handover.sim.diagram", level="INFO") as logs:
            handover = MakeHandoverDiagram(scenario)
        # The free core takes the NMPC's work ahead ("auto"), and the log says so.
        self.assertTrue(any("the RTI's preparation in a worker" in line
                            for line in logs.output), logs.output)
        ahead = copy.deepcopy(scenario)
        ahead.nmpc.compute_ahead = True
        with self.assertLogs("handover.sim.diagram", level="INFO") as logs:
            MakeHandoverDiagram(ahead)
        self.assertTrue(any("the solves one period ahead in a worker" in line
                            for line in logs.output), logs.output)
        pipeline = handover.perception()
        self.assertFalse(pipeline.enabled)
        self.assertIsNone(pipeline._measurer)
        self.assertEqual(handover.render_engine, "none")
        self.assertIsNone(pipeline.GetUniquePeriodicDiscreteUpdateAttribute())
        context = pipeline.CreateDefaultContext()
        m = HumanMeasurement(pipeline.get_measurement_output_port().Eval(context))
        self.assertEqual(m.valid, 0.0)
        scenario.camera.pipeline = "none"
        aruco = MakeHandoverDiagram(scenario).system("aruco_estimator")
        self.assertFalse(aruco.enabled)
        self.assertIsNone(aruco.GetUniquePeriodicDiscreteUpdateAttribute())


@pytest.mark.slow
class TestShortRun(unittest.TestCase):
    """A short run of the paper's scenario writes every output."""

    @classmethod
    def setUpClass(cls):
        from handover.apps.run import run
        cls.tmp = tempfile.TemporaryDirectory()
        cls.out = Path(cls.tmp.name)
        scenario = LoadScenario(filename=PAPER, scenario_name="paper",
                                defaults=None)
        scenario.duration = 1.0
        cls.scenario = scenario
        cls.metrics = run(scenario=scenario, out_dir=cls.out, meshcat=True, progress=False)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_outputs_exist(self):
        for name in ("replay.html", "log.npz", "metrics.json", "figures/fig4_topview.png",
                     "figures/fig5_human_estimate.png", "figures/fig6_torque_map.png",
                     "figures/fig7_visibility.png", "figures/fig2_diagram.dot"):
            self.assertTrue((self.out / name).is_file(), name)

    def test_metrics_fields(self):
        m = json.loads((self.out / "metrics.json").read_text())
        for key in ("success", "handover_time_s", "min_planar_distance_m", "guard_distance_m",
                    "rotor_force_violations", "rotor_rate_violations", "fov_fraction",
                    "mean_c_beta", "rmse_human_position_m", "rmse_robot_position_m",
                    "nmpc_ms_median", "nmpc_ms_p95", "nmpc_ms_max", "nmpc_failures",
                    "sim_time_s", "wall_time_s", "real_time_factor", "cpu_s_per_sim_s",
                    "render_engine", "nmpc_solver_process", "nmpc_rti_preparation"):
            self.assertIn(key, m)
        self.assertAlmostEqual(m["sim_time_s"], 1.0, places=6)
        self.assertEqual(m["render_engine"], "RenderEngineVtk")
        self.assertEqual(m["nmpc_solver_process"], "main")
        self.assertEqual(m["nmpc_rti_preparation"], "at_update")
        self.assertGreater(m["cpu_s_per_sim_s"], 0.0)

    def test_log_fields_and_a_metric_recomputed(self):
        log = np.load(self.out / "log.npz")
        t = log["t"]
        self.assertGreaterEqual(len(t), 100)  # >= 100 Hz over 1 s
        np.testing.assert_allclose(np.diff(t), 0.01, atol=1e-9)
        for key in ("x_r_true", "x_r_est", "x_h_true", "x_h_est", "u_h_est", "gamma", "u_r",
                    "p_WO", "phase", "c_beta", "d_hr", "tau_h", "nmpc_stats"):
            self.assertEqual(len(log[key]), len(t), key)
        # The smallest planar distance, by hand from the true positions.
        d = np.hypot(*(log["x_r_true"][:, 0:2] - log["x_h_true"][:, 0:2]).T)
        m = json.loads((self.out / "metrics.json").read_text())
        self.assertAlmostEqual(m["min_planar_distance_m"], float(d.min()), places=9)
        self.assertTrue(np.all(np.isfinite(log["u_r"])))
        # The estimator carries γ by the command between rotor samples: the
        # estimate is the truth up to floating point (no rotor clamped).
        if m["plant_clamp_count"] == 0:
            np.testing.assert_allclose(log["x_r_est"][:, 13:], log["x_r_true"][:, 13:],
                                       atol=1e-6)

    def test_metrics_derived_again_from_the_log(self):
        """`recompute_metrics` on a copy of the run's folder, metrics.json
        stripped of a metric and one changed: it writes the run's own metrics
        again, every key equal."""
        import shutil
        from handover.apps.run import recompute_metrics
        original = json.loads((self.out / "metrics.json").read_text())
        with tempfile.TemporaryDirectory() as tmp:
            shutil.copy(self.out / "log.npz", tmp)
            stale = dict(original)
            del stale["human_error_by_distance"]
            stale["min_planar_distance_m"] = -1.0
            (Path(tmp) / "metrics.json").write_text(json.dumps(stale))
            again = recompute_metrics(tmp, self.scenario)
            self.assertEqual(json.loads((Path(tmp) / "metrics.json").read_text()), again)
        self.assertEqual(again, original)

    def test_replay_has_the_recording(self):
        from handover.sim.replay_html import recorded_tracks
        tracks = recorded_tracks((self.out / "replay.html").read_text())
        log = np.load(self.out / "log.npz")
        # The robot body moves in the recording as it moved in the run.
        body = [p for p in tracks.tracks if p.endswith("quadrotor/body")]
        self.assertEqual(len(body), 1, sorted(tracks.tracks))
        keys = tracks.keys(body[0], "position")
        self.assertGreater(len(keys), 20)  # ~30 frames a second
        for frame, value in keys[5::10]:
            k = int(round(frame / tracks.fps / 0.01))
            np.testing.assert_allclose(value, log["x_r_true"][k, 0:3], atol=0.02)
        self.assertTrue(any("nmpc_prediction" in p for p in tracks.tracks))


@pytest.mark.slow
class TestScriptedHandover(unittest.TestCase):
    """Issue 6: the whole sequence in closed loop, on the real plant and solvers.

    The `reach_only` scenario (the robot starts in front of a standing
    person) on true states, so the camera is not sampled: the perception
    chain has its own tests, and this one stays under a minute. Once they
    hold the object the person walks 1.5 m straight at the retreating robot
    (the script's `after_grasp`).
    """

    WALK_AFTER_GRASP_M = 1.5

    @classmethod
    def setUpClass(cls):
        from handover.apps.run import run
        cls.tmp = tempfile.TemporaryDirectory()
        cls.out = Path(cls.tmp.name)
        scenario = LoadScenario(filename=PAPER, scenario_name="reach_only")
        scenario.estimation.human = "ground_truth"
        scenario.estimation.robot = "ground_truth"
        scenario.duration = 30.0  # ends at the end of RETREAT (stop_when_done)
        scenario.human_motion.after_grasp = [HumanWaypoint(
            position=[cls.WALK_AFTER_GRASP_M, 0.0], speed=0.8, wait=0.3)]
        cls.metrics = run(scenario=scenario, out_dir=cls.out, meshcat=False, progress=False)
        cls.log = dict(np.load(cls.out / "log.npz"))

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def test_phases_in_order(self):
        from handover.phases import Phase
        phases = [Phase(int(p)) for p in self.log["phase"][:, 0]]
        firsts = {}
        for k, p in enumerate(phases):
            firsts.setdefault(p, k)
        order = [Phase.APPROACH, Phase.REACH, Phase.WAIT, Phase.TRANSFER, Phase.RETREAT]
        for p in order:
            self.assertIn(p, firsts, p.name)
        self.assertEqual(sorted(order, key=firsts.get), order)
        self.assertEqual(phases[-1], Phase.RETREAT)
        # After TRANSFER began, never back to the earlier phases.
        after = set(phases[firsts[Phase.TRANSFER]:])
        self.assertLessEqual(after, {Phase.TRANSFER, Phase.RETREAT})

    def test_object_in_the_hand_and_its_weight_off_the_robot(self):
        self.assertTrue(self.metrics["success"])
        self.assertEqual(self.log["grasped"][-1, 0], 1.0)
        # The object stayed with the hand while the robot retreated: at the
        # end it is far from where the robot carries it.
        from handover.robot.config import load_robot
        from handover.rotations import quat_to_rotation
        params = load_robot("quadrotor").params()
        x_r = self.log["x_r_true"][-1]
        p_WO_mount = x_r[0:3] + quat_to_rotation(x_r[3:7]) @ params.p_BO
        self.assertGreater(np.linalg.norm(self.log["p_WO"][-1] - p_WO_mount), 0.2)
        # The weight left the robot: it hovers on the thrust of its own mass.
        gamma = self.log["gamma"][-1]
        np.testing.assert_allclose(gamma.sum(), params.mass * params.gravity, rtol=0.03)

    def test_the_person_walks_at_the_robot_after_the_grasp(self):
        k = int(np.argmax(self.log["grasped"][:, 0] > 0.5))
        x_h = self.log["x_h_true"]
        walked = x_h[-1, :2] - x_h[k, :2]
        # Forward along the trunk at the grasp, where the robot was.
        forward = np.array([np.cos(x_h[k, 3]), np.sin(x_h[k, 3])])
        np.testing.assert_allclose(walked, self.WALK_AFTER_GRASP_M * forward, atol=0.01)
        self.assertGreater(forward @ (self.log["x_r_true"][k, :2] - x_h[k, :2]), 0.5)

    def test_safe_and_within_limits(self):
        m = self.metrics
        self.assertGreaterEqual(m["min_planar_distance_m"], m["guard_distance_m"])
        self.assertEqual(m["rotor_force_violations"], 0)
        self.assertEqual(m["rotor_rate_violations"], 0)
        self.assertTrue(np.all(np.isfinite(self.log["u_r"])))


def same_value(a, b) -> bool:
    """Deep equality of state values: numpy arrays bit for bit, objects
    (a plan in abstract state) by their attributes."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return np.array_equal(a, b)
    if type(a) is not type(b):
        return False
    if isinstance(a, (list, tuple)):
        return len(a) == len(b) and all(same_value(x, y) for x, y in zip(a, b))
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(same_value(a[k], b[k]) for k in a)
    if isinstance(a, Trajectory):
        times = a.get_segment_times()
        return times == b.get_segment_times() and all(
            np.array_equal(a.value(t), b.value(t)) for t in times)
    if hasattr(a, "__dict__"):
        return same_value(vars(a), vars(b))
    return a == b


@pytest.mark.slow
class TestContextHoldsTheRun(unittest.TestCase):
    def test_a_cloned_context_reproduces_the_whole_handover_diagram(self):
        # The paper's scenario, camera and ArUco in the loop: advanced 0.6 s,
        # cloned, and the original and the clone each run 0.3 s more in a
        # Simulator of their own, the original first. Every system's state
        # and the signals that close the loop must agree bit for bit, step by
        # step; only the NMPC's measured solve times may differ.
        from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator

        from clone_check import advance
        from handover.control.nmpc import SOLVE_STATS
        from handover.sim.diagram import SetInitialStates

        scenario = LoadScenario(filename=PAPER, scenario_name="paper")
        scenario.camera.pipeline = "main"  # a worker would give the same
        handover = MakeHandoverDiagram(scenario)
        diagram, sim = handover.diagram, scenario.simulation

        def configure(simulator):
            ResetIntegratorFromFlags(simulator, sim.integrator, sim.max_step)

        context = diagram.CreateDefaultContext()
        SetInitialStates(handover, context)
        simulator = Simulator(diagram, context)
        configure(simulator)
        simulator.AdvanceTo(0.6)
        clone = context.Clone()
        ports = [handover.system("nmpc").GetOutputPort("u_r"),
                 handover.perception().get_measurement_output_port(),
                 handover.system("human_filter").get_x_h_output_port(),
                 handover.system("supervisor").GetOutputPort("phase"),
                 handover.system("planner").GetOutputPort("reference")]
        trace = advance(diagram, context, 0.3, ports, configure)
        trace_clone = advance(diagram, clone, 0.3, ports, configure)
        self.assertGreater(len(trace), 100)
        self.assertEqual([t for t, _ in trace], [t for t, _ in trace_clone])
        for (t, a), (_, b) in zip(trace, trace_clone):
            for port, value_a, value_b in zip(ports, a, b):
                np.testing.assert_array_equal(value_a, value_b,
                                              f"{port.get_name()} at t = {t}")
        # The camera saw the person in the compared steps (the estimator's
        # state moved), so the perception loop is part of what is compared.
        measured = [values[1] for _, values in trace]
        self.assertTrue(any(np.all(np.isfinite(m)) for m in measured))
        # The end state of every system, abstract state included.
        nmpc = handover.system("nmpc")
        timing = [SOLVE_STATS.index("solve_time"), SOLVE_STATS.index("cpu_time")]
        for system in diagram.GetSystems():
            ours, theirs = (system.GetMyContextFromRoot(c) for c in (context, clone))
            name = system.get_name()
            np.testing.assert_array_equal(ours.get_continuous_state_vector().CopyToVector(),
                                          theirs.get_continuous_state_vector().CopyToVector(),
                                          name)
            for i in range(ours.num_discrete_state_groups()):
                a, b = (c.get_discrete_state(i).CopyToVector() for c in (ours, theirs))
                if system is nmpc and i == nmpc._stats_index:
                    a[timing] = b[timing] = 0.0
                np.testing.assert_array_equal(a, b, f"{name}, discrete group {i}")
            for i in range(ours.num_abstract_states()):
                self.assertTrue(same_value(ours.get_abstract_state(i).get_value(),
                                           theirs.get_abstract_state(i).get_value()), name)


@pytest.mark.slow
class TestCroppedCamera(unittest.TestCase):
    def test_the_paper_scenario_runs_on_the_cropping_camera(self):
        # The same loop with `camera.crop` on: the estimator measures the
        # person from the cropped frames, and the regions are crops.
        from pydrake.systems.framework import EventStatus

        from handover.apps.run import build_session

        scenario = LoadScenario(data="{camera: {crop: {enabled: true}}, duration: 3.0}",
                                defaults=LoadScenario(filename=PAPER, scenario_name="paper"))
        session = build_session(scenario, meshcat=None, progress=False)
        pipeline = session.handover.perception()
        areas, valid = [], []

        def monitor(root_context):
            context = pipeline.GetMyContextFromRoot(root_context)
            region = pipeline.get_region_output_port().Eval(context)
            areas.append(region[2] * region[3])
            valid.append(pipeline.get_measurement_output_port().Eval(context)[4] > 0.5)
            return EventStatus.DidNothing()

        session.simulator.set_monitor(monitor)
        session.simulator.AdvanceTo(scenario.duration)
        self.assertGreater(np.mean(valid), 0.5)
        self.assertLess(np.median(areas), 0.5 * 640 * 480)

    def test_the_regions_hold_the_markers_where_the_true_poses_put_them(self):
        # The crop is placed from the robot's and the person's estimates; at
        # close range (`reach_only`: the approach from 1.3 m in front of the
        # person, then the reach to ~0.9 m), the markers the true poses put
        # in the image must lie inside it, or the pad
        # (`crop.position_sigma_m`, `margin_px`) is too tight.
        from handover.apps.run import run
        from handover.perception.camera import camera_in_world, camera_matrix, camera_mount
        from handover.perception.roi_camera import (facing_marker_points, frame_region,
                                                    marker_faces_Ht)
        from handover.perception.trunk_fit import trunk_reprojection
        from handover.robot.config import load_robot

        scenario = LoadScenario(data="{duration: 8.5}", defaults=LoadScenario(
            filename=PAPER, scenario_name="reach_only"))
        with tempfile.TemporaryDirectory() as tmp:
            run(scenario=scenario, out_dir=Path(tmp), meshcat=False, progress=False)
            log = dict(np.load(Path(tmp) / "log.npz"))
        camera = scenario.camera
        K = camera_matrix(camera)
        X_BS = camera_mount(load_robot(scenario.robot.name).params())
        corners, normals = marker_faces_Ht(scenario.human)
        checked, closest = 0, np.inf
        for k in range(len(log["t"])):
            region = frame_region(camera, X_BS, corners, normals, log["x_r_est"][k],
                                  log["x_h_est"][k], log["human_filter_status"][k])
            if tuple(region) == (0, 0, camera.width, camera.height):
                continue  # not tracked: the full frame
            x_h = log["x_h_true"][k]
            X_WS = camera_in_world(log["x_r_true"][k], X_BS)
            # The markers ArUco decodes (facing the camera well), truly placed.
            points = facing_marker_points(x_h, X_WS.translation(), corners, normals, 0.3)
            uv, _ = trunk_reprojection(x_h, K, X_WS.inverse(), points, np.zeros((len(points), 2)))
            self.assertIsNotNone(uv)  # in front of the camera
            u, v = uv.reshape(-1, 2).T
            in_image = ((-0.5 <= u) & (u <= camera.width - 0.5)
                        & (-0.5 <= v) & (v <= camera.height - 0.5))
            x0, y0, w, h = region
            inside = (x0 - 0.5 <= u) & (u <= x0 + w - 0.5) & (y0 - 0.5 <= v) & (v <= y0 + h - 0.5)
            self.assertTrue(np.all(inside | ~in_image), (log["t"][k], region))
            checked += 1
            closest = min(closest, np.linalg.norm(log["x_r_true"][k, :2] - x_h[:2]))
        self.assertGreater(checked, 600)  # most of the 850 samples were tracked
        self.assertLess(closest, 1.0)


class TestReplayChangesNothing(unittest.TestCase):
    """Recording the Meshcat replay is an observation: the run's log is the
    same, bit for bit, with or without it (its periods fall on the times the
    run steps to anyway, `replay_periods_off_the_grid`)."""

    @staticmethod
    def log(scenario, meshcat):
        from pydrake.geometry import Meshcat

        from handover.apps.run import build_session, simulate
        session = build_session(scenario, meshcat=Meshcat() if meshcat else None,
                                progress=False)
        try:
            simulate(session, scenario.duration)
            return session.handover.recorder.arrays(session.simulator.get_context())
        finally:
            session.handover.close()

    def test_the_periods_on_the_grid(self):
        scenario = LoadScenario(filename=PAPER, scenario_name="paper")
        self.assertEqual(replay_periods_off_the_grid(scenario), [])
        scenario.visualization.overlays.path_period = 0.1
        self.assertEqual(replay_periods_off_the_grid(scenario),
                         [("visualization.overlays.path_period", 0.1)])
        scenario.camera.rate_hz = 50.0  # 1/30 s is no multiple of 1/50 s, nor of 0.01 s
        self.assertEqual(len(replay_periods_off_the_grid(scenario)), 3)
        scenario.visualization.publish_period = 2.0 / 50.0
        scenario.visualization.overlays.publish_period = 0.04  # 4 x 0.01 s
        self.assertEqual(replay_periods_off_the_grid(scenario),
                         [("visualization.overlays.path_period", 0.1)])

    def test_the_same_log_with_and_without_the_replay(self):
        scenario = LoadScenario(data="{estimation: {human: ground_truth}, duration: 1.5}",
                                defaults=LoadScenario(filename=PAPER, scenario_name="paper"))
        without = self.log(scenario, meshcat=False)
        with_replay = self.log(scenario, meshcat=True)
        self.assertEqual(sorted(without), sorted(with_replay))
        for log in (without, with_replay):  # what the clock measured aside
            log["nmpc_stats"] = np.delete(log["nmpc_stats"], [
                SOLVE_STATS.index("solve_time"), SOLVE_STATS.index("cpu_time")], axis=1)
        for key in without:
            np.testing.assert_array_equal(with_replay[key], without[key], err_msg=key)
        # A period off the grid (0.1 s, the default before) splits steps: the
        # same run then differs, which this test would see.
        scenario.visualization.overlays.path_period = 0.1
        off = self.log(scenario, meshcat=True)
        self.assertFalse(np.array_equal(off["x_r_true"], without["x_r_true"]))
