"""Campaigns: the randomization, the episode scenario files, the statistics, and
short real campaigns (a 2-process pool; Ray if it is installed).

The simulation is far slower than real time, so the real episodes here last
0.2 s of simulated time; they still run the whole `handover.apps.run.run`.
"""

import argparse
import concurrent.futures as cf
import dataclasses
import importlib.util
import json
import math
import os
import shlex
import signal
import subprocess
import sys
import tempfile
import time
import unittest
from pathlib import Path
from unittest import mock

import numpy as np
import pytest

from handover import cli
from handover.apps.campaign import cli as campaign_cli
from handover.apps.campaign import episodes, executor, report, runner, worker
from handover.apps.campaign.episodes import dump_scenario
from handover.apps.campaign.randomize import (ABLATIONS, FAMILIES, CampaignConfig,
                                              LoadCampaignConfig, episode_parameters,
                                              episode_scenario)
from handover.config import ConfigError, InputError
from handover.human.script import HumanProfile
from handover.sim.scenarios import LoadScenario

ROOT = Path(__file__).resolve().parents[2]
PAPER = ROOT / "diagrams" / "paper.yaml"
CAMPAIGN = ROOT / "diagrams" / "campaign.yaml"
SHORT = 0.2  # s of simulated time per real episode


def _base():
    return LoadScenario(filename=PAPER, scenario_name="paper")


class TestCampaignConfig(unittest.TestCase):
    def test_file_loads_and_validates(self):
        dut = LoadCampaignConfig(filename=CAMPAIGN)
        self.assertIsInstance(dut, CampaignConfig)
        self.assertEqual(dut.robot_start.distance, [3.0, 6.0])

    def test_bad_ranges_name_the_field(self):
        with self.assertRaisesRegex(ConfigError, "human_height_m"):
            LoadCampaignConfig(data="campaign: {human_height_m: [1.9, 1.6]}")
        with self.assertRaisesRegex(ConfigError, "human_motion.speed"):
            LoadCampaignConfig(data="campaign: {human_motion: {speed: [0.5, 4.0]}}")
        with self.assertRaisesRegex(ConfigError, "robot_start.p_HtB"):
            LoadCampaignConfig(data="campaign: {robot_start: {p_HtB: [1, 0, 0]}}")
        with self.assertRaisesRegex(ConfigError, "families.noise_scale"):
            LoadCampaignConfig(data="campaign: {families: {noise_scale: -3}}")


class TestEpisodeScenario(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.base = _base()
        cls.config = CampaignConfig()

    def test_pure_function_of_base_config_seed(self):
        base_before = dataclasses.replace(self.base)
        a = episode_scenario(self.base, self.config, 11)
        b = episode_scenario(_base(), CampaignConfig(), 11)
        self.assertEqual(a, b)
        self.assertEqual(self.base, base_before)  # the base is not changed
        self.assertNotEqual(a, episode_scenario(self.base, self.config, 12))
        self.assertEqual(a.random_seed, 11)

    def test_draws_within_the_ranges(self):
        cfg = self.config
        hm = cfg.human_motion
        for seed in range(40):
            s = episode_scenario(self.base, cfg, seed)
            p = np.array(s.robot_start.p_HtB)
            d = math.hypot(p[0], p[1])
            bearing = math.degrees(math.atan2(p[1], p[0])) % 360.0
            self.assertTrue(3.0 <= d <= 6.0, d)
            self.assertTrue(135.0 <= bearing <= 225.0, bearing)  # behind the person
            self.assertTrue(-0.4 <= p[2] <= 0.4)
            self.assertTrue(1.6 <= s.human.body.height_m <= 1.9)
            self.assertTrue(55.0 <= s.human.body.mass_kg <= 95.0)
            self.assertTrue(0.15 <= s.robot.object_mass <= 0.35)
            w = s.human_motion.waypoints
            self.assertTrue(0 <= len(w) <= 3)
            for wp in w:
                self.assertLessEqual(np.linalg.norm(wp.position), hm.area_radius + 1e-9)
                self.assertTrue(hm.speed[0] <= wp.speed <= hm.speed[1])
            # The script the walker compiles is valid; the robot starts where
            # the scenario says (start_p_HtB is the campaign's draw).
            HumanProfile(s.human_motion, 1.4)
            np.testing.assert_allclose(s.start_p_HtB(), p)
            # The walks ramp as the base scenario's script says.
            self.assertEqual((s.human_motion.walk_accel, s.human_motion.turn_accel),
                             (self.base.human_motion.walk_accel,
                              self.base.human_motion.turn_accel))
        steps = dataclasses.replace(self.base, human_motion=dataclasses.replace(
            self.base.human_motion, walk_accel=None, turn_accel=None))
        s = episode_scenario(steps, cfg, 3)
        self.assertIsNone(s.human_motion.walk_accel)
        self.assertIsNone(s.human_motion.turn_accel)

    def test_episodes_start_no_worker_processes(self):
        # The pool's episodes take the cores; the same logs in this process.
        base = dataclasses.replace(
            self.base, camera=dataclasses.replace(self.base.camera, pipeline="worker"),
            nmpc=dataclasses.replace(self.base.nmpc, compute_ahead=True,
                                     solver_process="worker"))
        s = episode_scenario(base, self.config, 4)
        self.assertEqual((s.camera.pipeline, s.nmpc.solver_process), ("main", "main"))
        self.assertTrue(s.nmpc.compute_ahead)
        # "auto" too, with the true person (the perception ablation's arm).
        base = dataclasses.replace(self.base, estimation=dataclasses.replace(
            self.base.estimation, human="ground_truth"))
        s = episode_scenario(base, self.config, 4)
        self.assertEqual((s.nmpc_config().solver_process, s.nmpc_config().rti_preparation),
                         ("main", "at_update"))

    def test_variants_share_the_draws_and_switch_one_thing(self):
        base = episode_scenario(self.base, self.config, 5)
        expect = {
            "no_prediction": lambda s: s.predict_human_motion is False,
            "no_ergonomics": lambda s: all(w.ergonomics[:2] == [0.0, 0.0]
                                           for w in s.nmpc.phase_weights.values()),
            "ground_truth": lambda s: (s.estimation.robot, s.estimation.human)
            == ("ground_truth", "ground_truth"),
        }
        self.assertEqual(set(expect), {v for v, _ in ABLATIONS.values()})
        for variant, check in expect.items():
            dut = episode_scenario(self.base, self.config, 5, variant=variant)
            self.assertTrue(check(dut), variant)
            self.assertFalse(check(base), variant)
            self.assertEqual(dut.robot_start, base.robot_start)
            self.assertEqual(dut.human, base.human)
            self.assertEqual(dut.human_motion, base.human_motion)
        reach = episode_scenario(self.base, self.config, 5, variant="no_ergonomics")
        # y_z and y_ho stay: only the torque terms are off.
        self.assertEqual(reach.nmpc.phase_weights["REACH"].ergonomics[2:],
                         base.nmpc.phase_weights["REACH"].ergonomics[2:])

    def test_families(self):
        cfg = self.config.families
        base = episode_scenario(self.base, self.config, 3)
        noisy = episode_scenario(self.base, self.config, 3, family="noise_x3")
        a, b = base.estimation.robot_sensors, noisy.estimation.robot_sensors
        for name in ("mocap_sigma_position", "mocap_sigma_attitude", "gyro_sigma",
                     "accel_sigma"):
            np.testing.assert_allclose(getattr(b, name), 3.0 * getattr(a, name))
        self.assertEqual(noisy.robot_start, base.robot_start)

        # The robot's start in W, by hand from ψ0 and p_HtB.
        psi = base.human_motion.initial_yaw
        p = base.start_p_HtB()
        p_WB = np.array([math.cos(psi) * p[0] - math.sin(psi) * p[1],
                         math.sin(psi) * p[0] + math.cos(psi) * p[1]])
        into = episode_scenario(self.base, self.config, 3, family="walk_into")
        (goal,) = into.human_motion.waypoints
        goal = np.array(goal.position)
        np.testing.assert_allclose(goal, p_WB * (1 + cfg.walk_into_overshoot
                                                 / np.linalg.norm(p_WB)), atol=1e-12)

        away = episode_scenario(self.base, self.config, 3, family="walk_off")
        (goal,) = away.human_motion.waypoints
        cos = np.dot(goal.position, -p_WB) / (np.linalg.norm(goal.position)
                                              * np.linalg.norm(p_WB))
        self.assertGreaterEqual(cos, math.cos(math.radians(cfg.walk_off_spread_deg)) - 1e-12)
        self.assertTrue(cfg.walk_off_distance[0] <= np.linalg.norm(goal.position)
                        <= cfg.walk_off_distance[1])

        # leave_after_grasp: the default draw's walk, then a walk from the
        # grasp in the family's ranges; over 20 seeds both ways and both
        # halves (at the robot, away).
        headings, turns = [], []
        for seed in range(20):
            plain = episode_scenario(self.base, self.config, seed)
            leave = episode_scenario(self.base, self.config, seed, family="leave_after_grasp")
            self.assertEqual(leave.human_motion.waypoints, plain.human_motion.waypoints)
            self.assertEqual(plain.human_motion.after_grasp, [])
            (w,) = leave.human_motion.after_grasp
            self.assertTrue(cfg.leave_distance[0] - 1e-9 <= np.linalg.norm(w.position)
                            <= cfg.leave_distance[1] + 1e-9)
            self.assertTrue(cfg.leave_speed[0] <= w.speed <= cfg.leave_speed[1])
            self.assertTrue(cfg.leave_delay[0] <= w.wait <= cfg.leave_delay[1])
            headings.append(math.degrees(math.atan2(w.position[1], w.position[0])))
            turns.append(w.face_direction)
        self.assertTrue(min(headings) < -90 < 0 < 90 < max(headings), headings)
        self.assertTrue(any(turns) and not all(turns), turns)

        turn = episode_scenario(self.base, self.config, 3, family="turn_away")
        profile = HumanProfile(turn.human_motion, 1.4)
        turned = abs(profile.final_state[3] - turn.human_motion.initial_yaw)
        self.assertTrue(math.radians(90) - 1e-9 <= turned <= math.pi + 1e-9, turned)
        stand, rotate = turn.human_motion.segments
        self.assertTrue(cfg.turn_away_time[0] <= stand.duration <= cfg.turn_away_time[1])

        # walk_approach: the default draw's start and the robot's, then 2-4
        # walks in the family's ranges; on 20 seeds the person is walking a
        # good part of the first 15 s, the time the robot is on its way.
        ranges = cfg.walk_approach
        moving = []
        for seed in range(20):
            plain = episode_scenario(self.base, self.config, seed)
            walk = episode_scenario(self.base, self.config, seed, family="walk_approach")
            script = walk.human_motion
            self.assertEqual(script.initial_position, plain.human_motion.initial_position)
            self.assertEqual(script.initial_yaw, plain.human_motion.initial_yaw)
            self.assertEqual(walk.robot_start, plain.robot_start)
            self.assertTrue(2 <= len(script.waypoints) <= 4)
            previous = np.array(script.initial_position)
            for w in script.waypoints:
                self.assertTrue(ranges.speed[0] <= w.speed <= ranges.speed[1])
                self.assertTrue(ranges.wait[0] <= w.wait <= ranges.wait[1])
                step = np.linalg.norm(np.array(w.position) - previous)
                self.assertLessEqual(step, ranges.step_distance[1] + 1e-9)
                self.assertLessEqual(np.linalg.norm(np.array(w.position)
                                                    - script.initial_position),
                                     ranges.area_radius + 1e-9)
                previous = np.array(w.position)
            profile = HumanProfile(script, 1.4)
            t = np.arange(0.0, 15.0, 0.1)
            speed = np.array([np.linalg.norm(profile.u_h(ti)[0:2]) for ti in t])
            moving.append(np.mean(speed > 0.1))
        self.assertGreater(np.median(moving), 0.4, moving)

        drop = episode_scenario(self.base, self.config, 3, family="marker_dropouts")
        self.assertEqual(drop.camera.frame_loss, cfg.frame_loss)
        self.assertEqual(drop.camera.marker_loss, cfg.marker_loss)
        self.assertTrue(drop.camera.frame_loss.enabled and drop.camera.marker_loss.enabled)
        self.assertFalse(drop.nmpc.inject_failures.enabled)
        fail = episode_scenario(self.base, self.config, 3, family="solver_failures")
        self.assertEqual(fail.nmpc.inject_failures, cfg.solver_failures)
        self.assertTrue(fail.nmpc.inject_failures.enabled)
        self.assertFalse(fail.camera.frame_loss.enabled)
        # The default family injects nothing.
        default = episode_scenario(self.base, self.config, 3)
        self.assertFalse(default.camera.frame_loss.enabled or default.camera.marker_loss.enabled
                         or default.nmpc.inject_failures.enabled)
        with self.assertRaisesRegex(ConfigError, "family"):
            episode_scenario(self.base, self.config, 3, family="nope")

    def test_scenario_file_round_trip(self):
        for family in FAMILIES:
            for variant in ("baseline", "no_prediction", "no_ergonomics", "ground_truth"):
                dut = episode_scenario(self.base, self.config, 9, family=family,
                                       variant=variant)
                text = dump_scenario(dut, "episode_0009")
                self.assertEqual(LoadScenario(data=text, scenario_name="episode_0009"), dut)

    def test_replay_command_loads_the_same_scenario(self):
        from handover.apps import run as run_module
        dut = episode_scenario(self.base, self.config, 4, family="walk_into")
        with tempfile.TemporaryDirectory() as tmp:
            f = Path(tmp) / "scenario.yaml"
            f.write_text(dump_scenario(dut, "episode_0004"))
            cmd = shlex.split(episodes.replay_command(f, "episode_0004", 4, Path(tmp) / "r"))
            self.assertEqual(cmd[:2], ["handover", "run"])
            parser = argparse.ArgumentParser()
            run_module.add_arguments(parser)
            scenario, name = cli.load_scenario_from_args(parser.parse_args(cmd[2:]))
            self.assertEqual(name, "episode_0004")
            self.assertEqual(scenario, dut)
            # The file's one scenario is also the default of `handover run`.
            scenario, _ = cli.load_scenario_from_args(parser.parse_args(
                ["--scenario_file", str(f)]))
            self.assertEqual(scenario, dut)

    def test_parameters_read_back(self):
        s = episode_scenario(self.base, self.config, 8)
        dut = episode_parameters(s)
        p = s.robot_start.p_HtB
        np.testing.assert_allclose(dut["start_distance_m"], math.hypot(p[0], p[1]))
        np.testing.assert_allclose(dut["human_height_m"], s.human.body.height_m)
        self.assertEqual(dut["noise_seed"], 8)


class TestPlan(unittest.TestCase):
    def test_arms_folders_and_resume_rules(self):
        base = dataclasses.replace(_base(), duration=SHORT)
        with tempfile.TemporaryDirectory() as tmp:
            dut = episodes.plan_episodes(base, CampaignConfig(), Path(tmp), [3, 4],
                                         families=["default", "walk_off"],
                                         ablations=["prediction"], inject={4: "raise"})
            self.assertEqual([(e.family, e.variant, e.seed) for e in dut], [
                (f, v, s) for f in ("default", "walk_off")
                for v in ("baseline", "no_prediction") for s in (3, 4)])
            ep = dut[0]
            self.assertEqual(ep.out_dir, Path(tmp) / "default/baseline/episode_0003")
            # The injected seed's file holds the invalid field; its parameters
            # are those of the valid draw.
            with self.assertRaisesRegex(ConfigError, "duration"):
                LoadScenario(data=dut[1].scenario_yaml, scenario_name="episode_0004")
            self.assertEqual(dut[1].params["duration_s"], SHORT)
            with self.assertRaisesRegex(ConfigError, "ablation"):
                episodes.plan_episodes(base, CampaignConfig(), Path(tmp), [3],
                                       ablations=["nope"])
            # Resume rules: done = a result and the same scenario file.
            ep.out_dir.mkdir(parents=True)
            self.assertFalse(episodes._is_done(ep, retry_failed=False))
            (ep.out_dir / "scenario.yaml").write_text(ep.scenario_yaml)
            (ep.out_dir / "result.json").write_text(json.dumps({"status": "failed"}))
            self.assertTrue(episodes._is_done(ep, retry_failed=False))
            self.assertFalse(episodes._is_done(ep, retry_failed=True))
            (ep.out_dir / "result.json").write_text(json.dumps({"status": "ok"}))
            self.assertFalse(episodes._is_done(ep, retry_failed=False))  # no metrics.json
            (ep.out_dir / "metrics.json").write_text("{}")
            self.assertTrue(episodes._is_done(ep, retry_failed=False))
            self.assertFalse(episodes._scenario_changed(ep))
            # A file of older code, without a field this code added (it loads
            # the default), holds the same scenario.
            older = "\n".join(line for line in ep.scenario_yaml.splitlines()
                              if "reach_stall_time" not in line)
            self.assertNotEqual(older, ep.scenario_yaml)
            (ep.out_dir / "scenario.yaml").write_text(older)
            self.assertFalse(episodes._scenario_changed(ep))
            self.assertTrue(episodes._is_done(ep, retry_failed=False))
            (ep.out_dir / "scenario.yaml").write_text("not: [a scenario")  # unreadable
            self.assertTrue(episodes._scenario_changed(ep))
            (ep.out_dir / "scenario.yaml").write_text(dut[2].scenario_yaml)  # changed
            self.assertTrue(episodes._scenario_changed(ep))
            self.assertFalse(episodes._is_done(ep, retry_failed=False))


class TestCodeVersion(unittest.TestCase):
    def test_version_and_commit(self):
        from handover import __version__
        dut = episodes.code_version()
        self.assertTrue(dut.startswith(__version__), dut)
        git = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"],
                             capture_output=True, text=True)
        if git.returncode == 0:  # a checkout (CI clones one): its commit
            self.assertTrue(dut.startswith(f"{__version__}+g{git.stdout.strip()[:12]}"), dut)

    def test_seed_ranges(self):
        self.assertEqual(episodes._seed_ranges([5, 0, 2, 1, 7, 8]), "0-2, 5, 7-8")
        self.assertEqual(episodes._seed_ranges([3]), "3")


class TestWilson(unittest.TestCase):
    def test_bounds_solve_the_score_equation(self):
        z = 1.959964
        for k, n in [(0, 10), (5, 10), (10, 10), (19, 20), (95, 100), (1, 3)]:
            lo, hi = report.wilson_interval(k, n)
            # The Wilson bounds are the roots p of (p̂ − p)² = z² p (1 − p) / n.
            ph = k / n
            roots = np.sort(np.roots([1 + z * z / n, -(2 * ph + z * z / n), ph * ph]).real)
            np.testing.assert_allclose([lo, hi], roots, atol=1e-12)
            self.assertTrue(lo <= ph <= hi)
        # k = 0: the upper bound is (z²/n) / (1 + z²/n).
        np.testing.assert_allclose(report.wilson_interval(0, 10)[1],
                                   (z * z / 10) / (1 + z * z / 10))
        self.assertEqual(report.wilson_interval(0, 0), (0.0, 1.0))


def _row(seed, variant="baseline", status="ok", success=True, d=1.0, g=0.45, viol=0,
         phase="RETREAT", family="default", z_min=1.0):
    return {"family": family, "variant": variant, "seed": seed, "status": status,
            "min_height_m": z_min if status == "ok" else None,
            "error": "" if status == "ok" else "boom", "success": success if status == "ok"
            else None, "min_planar_distance_m": d if status == "ok" else None,
            "guard_distance_m": g if status == "ok" else None,
            "guard_violations": viol if status == "ok" else None,
            "final_phase": phase if status == "ok" else None,
            "final_planar_distance_m": d + 0.5 if status == "ok" else None,
            "handover_time_s": 20.0 + seed if success else None,
            "fov_fraction": 0.9, "real_time_factor": 0.05, "nmpc_ms_median": 30.0 + seed,
            "replay": f"handover run --scenario_file x/episode_{seed:04d}/scenario.yaml"}


class TestReport(unittest.TestCase):
    def test_summary_targets_worst_and_html(self):
        rows = [_row(s) for s in range(18)]
        rows += [_row(18, success=False, d=0.40, viol=3, phase="TRANSFER"),
                 _row(19, status="crashed")]
        rows += [_row(s, variant="no_prediction", d=0.8) for s in range(20)]
        # A robot that fell 40 m below the floor, 8 m from the person, in SEARCH:
        # by distance and phase a safe end, but not a safe robot.
        rows += [_row(3, family="solver_failures", success=False, d=8.0, phase="SEARCH",
                      z_min=-40.0)]
        info = {"invocations": [{"episodes_run": 40, "wall_s": 100.0, "workers": 2,
                                 "cpu_count": 2, "episode_cpu_s": 190.0,
                                 "worker_pids": [11, 12]}]}
        with tempfile.TemporaryDirectory() as tmp:
            report.write_table(rows, Path(tmp) / "campaign.csv")
            dut = report.write_report(tmp, info=info)
            arm = dut["arms"]["default/baseline"]
            self.assertEqual((arm["episodes"], arm["successes"], arm["crashed"]), (20, 18, 1))
            np.testing.assert_allclose(arm["success_ci95"],
                                       report.wilson_interval(18, 20))
            self.assertEqual(arm["guard_violation_samples"], 3)
            self.assertEqual(arm["failed_handovers_not_ended_safe"], 1)
            self.assertEqual(arm["episodes_below_floor"], 0)
            fell = dut["arms"]["solver_failures/baseline"]
            self.assertEqual((fell["failed_handovers_not_ended_safe"],
                              fell["episodes_below_floor"]), (1, 1))
            t = dut["targets"]
            self.assertEqual(t["ends_safe"]["value"], 2)  # seed 18 close, seed 3 fell
            self.assertFalse(t["ends_safe"]["pass"])
            self.assertFalse(t["success_default"]["pass"])  # 18/20 = 90 % < 95 %
            self.assertFalse(t["guard_violations"]["pass"])
            self.assertTrue(t["uses_cores"]["pass"])  # 1.9 CPU-s/s on 2 cores
            self.assertEqual([w["seed"] for w in dut["worst"][:2]], [19, 18])
            (ab,) = dut["ablations"]
            # Seeds 0-18 completed in both arms (19 crashed in the baseline).
            self.assertEqual((ab["paired_seeds"], ab["successes_baseline"],
                              ab["successes_variant"]), (19, 18, 19))
            np.testing.assert_allclose(ab["mean_diff_min_planar_distance_m"],
                                       (18 * (0.8 - 1.0) + (0.8 - 0.40)) / 19)
            page = (Path(tmp) / "report.html").read_text()
            self.assertIn("episode_0019/scenario.yaml", page)
            for src in dut["images"]:
                self.assertIn(src, page)
                self.assertEqual((Path(tmp) / src).read_bytes()[:4], b"\x89PNG")
            self.assertIn("plots/min_planar_distance_m.png", dut["images"])
            self.assertIn("plots/paired_default_no_prediction_min_planar_distance_m.png",
                          dut["images"])


    def test_paired_difference_stats_by_hand(self):
        # Every seed up by 1: the mean and the whole interval are 1; 6 of 6
        # up has the sign test's p = 2 / 2^6.
        st = report.paired_difference_stats([1.0] * 6)
        self.assertEqual((st["n"], st["mean"], st["ci95"], st["median"]), (6, 1.0, [1.0, 1.0], 1.0))
        self.assertEqual((st["positive"], st["negative"]), (6, 0))
        self.assertAlmostEqual(st["sign_p"], 2.0 / 64.0, places=15)
        # 7 up, 3 down, 2 ties: p = 2 Σ_{i<=3} C(10, i) / 2^10.
        d = [1.0, 2.0, 0.5, 3.0, 1.0, 2.0, 1.5, -1.0, -0.5, -2.0, 0.0, 0.0]
        st = report.paired_difference_stats(d)
        self.assertAlmostEqual(st["sign_p"], 2 * (1 + 10 + 45 + 120) / 1024, places=15)
        self.assertAlmostEqual(st["mean"], np.mean(d), places=15)
        lo, hi = st["ci95"]
        self.assertLess(lo, st["mean"])
        self.assertGreater(hi, st["mean"])
        # The interval is that of the mean: about ±1.96 s/√n for these 12.
        half = 1.96 * np.std(d) / np.sqrt(len(d))
        self.assertAlmostEqual(hi - lo, 2 * half, delta=0.25 * half)
        self.assertEqual(report.paired_difference_stats(d), st)  # the same every time
        self.assertIsNone(report.paired_difference_stats([])["mean"])

    def test_error_by_distance_pools_the_episodes(self):
        """Two episodes: bin 0 has 10 samples at 2 cm and 30 at 4 cm, pooled
        √((10·4 + 30·16)/40) cm; bin 1 only the first episode's; bin 2 none."""
        rows = [_row(0), _row(1), _row(2, status="crashed")]
        for r, counts, errs in ((rows[0], (10, 5, 0), (0.02, 0.01, None)),
                                (rows[1], (30, 0, 0), (0.04, None, None))):
            metric = {"edges_m": [1.0, 2.0, 3.0, 4.0], "count": list(counts),
                      "position_rmse_m": list(errs),
                      "yaw_rmse_deg": [None if e is None else 100 * e for e in errs]}
            episodes._flatten(report.ERROR_BY_DISTANCE, metric, r)
        self.assertIn("human_error_by_distance_count_2", rows[0])
        with tempfile.TemporaryDirectory() as tmp:
            report.write_table(rows, Path(tmp) / "campaign.csv")
            dut = report.write_report(tmp, info={})
        bins = dut["error_by_distance"]
        self.assertEqual([(b["from_m"], b["to_m"], b["samples"], b["episodes"]) for b in bins],
                         [(1.0, 2.0, 40, 2), (2.0, 3.0, 5, 1), (3.0, 4.0, 0, 0)])
        self.assertAlmostEqual(bins[0]["position_rmse_m"],
                               np.sqrt((10 * 0.02**2 + 30 * 0.04**2) / 40), places=12)
        self.assertAlmostEqual(bins[1]["yaw_rmse_deg"], 1.0, places=12)
        self.assertIsNone(bins[2]["position_rmse_m"])
        self.assertIn("plots/error_by_distance.png", dut["images"])


class TestNativeTraceback(unittest.TestCase):
    def test_a_fatal_signal_leaves_the_python_stack_in_the_episode_folder(self):
        """A process aborting (what glibc's heap checks do) inside
        `native_traceback` writes its stack there; a normal end leaves no file."""
        code = ("import os, sys\nfrom pathlib import Path\n"
                "from handover.apps.campaign.worker import native_traceback\n"
                "def deep_in_the_episode():\n    os.abort()\n"
                "with native_traceback(Path(sys.argv[1])):\n"
                "    if sys.argv[2] == 'abort':\n        deep_in_the_episode()\n")
        with tempfile.TemporaryDirectory() as tmp:
            for mode in ("ok", "abort"):
                out = Path(tmp) / mode
                proc = subprocess.run([sys.executable, "-c", code, str(out), mode],
                                      capture_output=True, text=True, timeout=60)
                crash = out / worker.NATIVE_CRASH_FILE
                if mode == "ok":
                    self.assertEqual(proc.returncode, 0, proc.stderr)
                    self.assertFalse(crash.exists())
                else:
                    self.assertNotEqual(proc.returncode, 0)
                    text = crash.read_text()
                    self.assertIn("Fatal Python error: Aborted", text)
                    self.assertIn("deep_in_the_episode", text)


@pytest.mark.slow
class TestWorkersSkipTheMainScript(unittest.TestCase):
    # A script without an `if __name__ == "__main__":` guard: under plain
    # 'spawn', each child runs it again (it writes its line again, then its
    # own Process.start() raises in the bootstrapping child, exit code 1).
    SCRIPT = """
import sys, time
from pathlib import Path
from handover.apps.campaign import executor
with open(sys.argv[1], "a") as f:
    f.write("ran\\n")
if sys.argv[2] == "campaign":
    context = executor.SPAWN_CONTEXT
else:
    context = executor.multiprocessing.get_context("spawn")
p = context.Process(target=time.sleep, args=(0.0,))
p.start()
p.join()
print("child exit code", p.exitcode)
sys.exit(p.exitcode)
"""

    def run_script(self, context: str) -> tuple[int, list[str]]:
        with tempfile.TemporaryDirectory() as tmp:
            script, marker = Path(tmp) / "unguarded.py", Path(tmp) / "ran.txt"
            script.write_text(self.SCRIPT)
            proc = subprocess.run([sys.executable, str(script), str(marker), context],
                                  capture_output=True, text=True, timeout=120, cwd=ROOT)
            return proc.returncode, marker.read_text().splitlines()

    def test_an_unguarded_script_runs_once(self):
        code, lines = self.run_script("campaign")
        self.assertEqual((code, lines), (0, ["ran"]))
        code, lines = self.run_script("spawn")  # what the context fixes
        self.assertEqual((code, lines), (1, ["ran", "ran"]))

    def test_main_module_is_restored(self):
        main = sys.modules["__main__"]
        with executor._main_module_hidden():
            self.assertIsNot(sys.modules["__main__"], main)
            self.assertIsNone(sys.modules["__main__"].__spec__)
        self.assertIs(sys.modules["__main__"], main)


@pytest.mark.slow
class TestRealCampaign(unittest.TestCase):
    """A real campaign through the command: 2 workers, 2 episodes of the real
    run(), one scenario made invalid and one worker that dies; then a resume."""

    def test_pool_failures_and_resume(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "c"
            parser = argparse.ArgumentParser()
            campaign_cli.add_arguments(parser)
            args = parser.parse_args([
                "--scenario_file", str(PAPER), "--scenario_name", "paper",
                "--campaign_file", str(CAMPAIGN), "--episodes", "5", "--workers", "2",
                "--duration", str(SHORT), "--out", str(out), "--quiet",
                "--inject_failure", "2", "--inject_failure", "3:exit",
                "--inject_failure", "4:demand"])
            self.assertEqual(campaign_cli.main(args), 0)
            rows = {r["seed"]: r for r in report.load_table(out / "campaign.csv")}
            self.assertEqual([rows[s]["status"] for s in range(5)],
                             ["ok", "ok", "failed", "crashed", "failed"])
            self.assertIn("duration", rows[2]["error"])
            # A failed DRAKE_DEMAND (pydrake's SystemExit) is a failed episode,
            # not the end of the campaign.
            self.assertIn("SystemExit", rows[4]["error"])
            self.assertIn("IsFinite", rows[4]["error"])
            result2 = json.loads((out / "default/baseline/episode_0002/result.json")
                                 .read_text())
            self.assertIn("ConfigError", result2["traceback"])
            # 2 worker processes ran the 2 episodes (whether they overlap in
            # time depends on the machine's load, so it is not asserted).
            r0, r1 = (json.loads((out / f"default/baseline/episode_000{s}/result.json")
                                 .read_text()) for s in (0, 1))
            self.assertNotEqual(r0["pid"], r1["pid"])
            # The table holds every metric of metrics.json for a completed episode.
            metrics = json.loads((out / "default/baseline/episode_0000/metrics.json")
                                 .read_text())
            np.testing.assert_allclose(rows[0]["min_planar_distance_m"],
                                       metrics["min_planar_distance_m"])
            for key in metrics:  # lists and dicts are a column per item
                self.assertTrue(key in rows[0] or any(c.startswith(f"{key}_") for c in rows[0]),
                                key)
            np.testing.assert_allclose(rows[0]["sim_time_s"], SHORT, atol=0.02)
            # The saved scenario is the one that ran, and the replay command loads it.
            saved = LoadScenario(filename=out / "default/baseline/episode_0001/scenario.yaml",
                                 scenario_name="episode_0001")
            self.assertEqual(saved, episode_scenario(
                dataclasses.replace(_base(), duration=SHORT), CampaignConfig(), 1))
            self.assertIn("--seed 1", rows[1]["replay"])
            self.assertTrue((out / "report.html").is_file())
            self.assertIn("episode_0003", (out / "report.html").read_text())

            # Every result says which code ran it.
            self.assertEqual({rows[s]["code_version"] for s in range(5)},
                             {episodes.code_version()})

            # Resume: nothing runs again, and an episode that other code ran is
            # kept, with one warning naming its seed and that code.
            result0 = out / "default/baseline/episode_0000/result.json"
            old = dict(json.loads(result0.read_text()), code_version="0.0.9+gdeadbeef0000")
            result0.write_text(json.dumps(old))
            stamp = result0.stat().st_mtime_ns
            with self.assertLogs("handover.apps.campaign", "WARNING") as logs:
                self.assertEqual(campaign_cli.main(args), 0)
            (warning,) = [m for m in logs.output if "kept from code" in m]
            self.assertIn("1 episodes kept from code 0.0.9+gdeadbeef0000", warning)
            self.assertIn("seeds 0;", warning)
            info = json.loads((out / "campaign.json").read_text())
            self.assertEqual([i["episodes_run"] for i in info["invocations"]], [5, 0])
            self.assertEqual(result0.stat().st_mtime_ns, stamp)
            page = (out / "report.html").read_text()
            self.assertIn("0.0.9+gdeadbeef0000 (1 episodes)", page)
            self.assertIn("more than one version of the code", page)

            # A metric missing from an episode (added since it ran) comes back
            # from its log with --report_only --recompute_metrics; alone, the
            # flag is an error that names it.
            metrics_file = out / "default/baseline/episode_0001/metrics.json"
            stale = json.loads(metrics_file.read_text())
            del stale["human_error_by_distance"]
            metrics_file.write_text(json.dumps(stale))
            rewrite = parser.parse_args(args_list := [
                "--scenario_file", str(PAPER), "--scenario_name", "paper",
                "--campaign_file", str(CAMPAIGN), "--episodes", "5", "--duration", str(SHORT),
                "--out", str(out), "--quiet", "--report_only", "--recompute_metrics"])
            self.assertEqual(campaign_cli.main(rewrite), 0)
            again = {r["seed"]: r for r in report.load_table(out / "campaign.csv")}
            self.assertEqual(again[1]["human_error_by_distance_count_0"],
                             rows[1]["human_error_by_distance_count_0"])
            with self.assertRaisesRegex(InputError, "--recompute_metrics"):
                campaign_cli.main(parser.parse_args(
                    [a for a in args_list if a != "--report_only"]))


def _start_environment() -> dict:
    """The environment this process started with (not os.environ, which code
    may have changed since)."""
    raw = Path("/proc/self/environ").read_bytes().split(b"\0")
    return dict(item.decode().split("=", 1) for item in raw if b"=" in item)


@pytest.mark.slow
class TestWorkerProcesses(unittest.TestCase):
    @unittest.skipUnless(Path("/proc/self/environ").is_file(), "needs Linux's /proc")
    def test_workers_start_with_one_thread_each(self):
        """The thread limits are in the worker's environment when it starts,
        before pydrake and cv2 load (they read them once)."""
        user_set = {var: os.environ[var] for var in worker.WORKER_THREAD_ENV
                    if var in os.environ}
        with cf.ProcessPoolExecutor(1, mp_context=executor.SPAWN_CONTEXT,
                                    initializer=worker.worker_init) as pool:
            env = pool.submit(_start_environment).result(timeout=300)
        for var, value in worker.WORKER_THREAD_ENV.items():
            self.assertEqual(env.get(var), user_set.get(var, value), var)
        # The parent's environment is as it was.
        self.assertEqual({v: os.environ[v] for v in worker.WORKER_THREAD_ENV
                          if v in os.environ}, user_set)

    def test_a_fresh_process_after_episodes_per_worker(self):
        with tempfile.TemporaryDirectory() as tmp, \
                mock.patch.object(executor, "EPISODES_PER_WORKER", 1):
            out = Path(tmp) / "c"
            runner.run_campaign(base=dataclasses.replace(_base(), duration=SHORT),
                                config=CampaignConfig(), out_dir=out, episodes=2,
                                workers=1)
            pids = [json.loads((out / f"default/baseline/episode_000{s}"
                                / episodes.RESULT_FILE).read_text())["pid"] for s in (0, 1)]
            self.assertNotEqual(pids[0], pids[1])


class _PoolBrokenAtSecondSubmit:
    """A process pool whose worker died between a wait and the next submit:
    the first task completes, the second `submit` raises BrokenProcessPool
    (the race a fast machine hits in test_pool_failures_and_resume)."""

    def __init__(self, *args, **kwargs):
        self.submitted = 0

    def submit(self, fn, task):
        self.submitted += 1
        if self.submitted > 1:
            raise cf.process.BrokenProcessPool("a child process terminated abruptly")
        future = cf.Future()
        future.set_result({"seed": task["seed"]})
        return future

    def shutdown(self, wait=True, cancel_futures=False):
        pass


class TestPoolPass(unittest.TestCase):
    def test_a_pool_broken_at_submit_loses_no_task(self):
        tasks = [{"family": "default", "variant": "baseline", "seed": s} for s in range(3)]
        results = []
        with mock.patch.object(executor.cf, "ProcessPoolExecutor", _PoolBrokenAtSecondSubmit):
            suspects, unsubmitted = executor._pool_pass(tasks, 1, results.append)
        self.assertEqual(results, [{"seed": 0}])
        self.assertEqual(suspects, [])  # nothing was in flight when it broke
        self.assertEqual([t["seed"] for t in unsubmitted], [1, 2])  # run by the next pool


class StopAfterFirstResult:
    """A Ctrl-C handler's stand-in whose request comes when the campaign's
    first result is recorded (not after some seconds: the machine's speed
    must not matter)."""

    def __init__(self, out: Path):
        self._out = out

    @property
    def requested(self) -> bool:
        return any(self._out.glob(f"*/*/*/{episodes.RESULT_FILE}"))


@pytest.mark.slow
class TestInterruptedCampaign(unittest.TestCase):
    """Ctrl-C in a campaign: what finished is kept and reported; a resume runs
    the rest; a half-written episode is never counted as finished."""

    def campaign_args(self, out: Path, episodes: int, workers: int) -> list[str]:
        return ["--scenario_file", str(PAPER), "--scenario_name", "paper",
                "--campaign_file", str(CAMPAIGN), "--episodes", str(episodes),
                "--workers", str(workers), "--duration", str(SHORT), "--out", str(out),
                "--quiet"]

    def test_stop_keeps_what_finished_and_resume_runs_the_rest(self):
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "c"
            kwargs = dict(base=dataclasses.replace(_base(), duration=SHORT),
                          config=CampaignConfig(), out_dir=out, episodes=2, workers=1)
            summary = runner.run_campaign(**kwargs, stop=StopAfterFirstResult(out))
            self.assertTrue(summary["interrupted"])
            self.assertEqual((summary["episodes_done"], summary["episodes_planned"]), (1, 2))
            rows = {r["seed"]: r for r in report.load_table(out / "campaign.csv")}
            self.assertEqual([rows[0]["status"], rows[1]["status"]], ["ok", "not_run"])
            self.assertTrue((out / "report.html").is_file())
            # What a kill during episode 1 could leave: its metrics, a temporary
            # result file; no result.json, so it is not finished.
            ep1 = out / "default/baseline/episode_0001"
            (ep1 / "metrics.json").write_text("{}")
            (ep1 / ".result.json.1.0.tmp").write_text('{"status": "ok"')
            result0 = out / "default/baseline/episode_0000" / episodes.RESULT_FILE
            stamp = result0.stat().st_mtime_ns
            summary = runner.run_campaign(**kwargs)
            self.assertFalse(summary["interrupted"])
            info = json.loads((out / "campaign.json").read_text())
            self.assertEqual([i["episodes_run"] for i in info["invocations"]], [1, 1])
            self.assertEqual([i["interrupted"] for i in info["invocations"]], [True, False])
            self.assertEqual(result0.stat().st_mtime_ns, stamp)  # not run again
            rows = report.load_table(out / "campaign.csv")
            self.assertEqual([r["status"] for r in rows], ["ok", "ok"])

    def test_ctrl_c_in_a_terminal(self):
        """A real SIGINT to the command's process group, as a terminal sends it
        to every process of the campaign, once the first episode has finished."""
        with tempfile.TemporaryDirectory() as tmp:
            out = Path(tmp) / "c"
            cmd = [sys.executable, "-m", "handover", "campaign",
                   *self.campaign_args(out, episodes=5, workers=2)]
            proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                    text=True, start_new_session=True)
            try:
                deadline = time.monotonic() + 600  # a bound on a stuck run, not a speed
                while (not any(out.glob(f"*/*/*/{episodes.RESULT_FILE}"))
                       and proc.poll() is None and time.monotonic() < deadline):
                    time.sleep(0.05)
                os.killpg(proc.pid, signal.SIGINT)
                _, err = proc.communicate(timeout=600)
            finally:
                if proc.poll() is None:
                    os.killpg(proc.pid, signal.SIGKILL)
            self.assertEqual(proc.returncode, 130, err)
            self.assertIn("run the same command again", err)
            self.assertNotIn("Traceback", err)
            rows = report.load_table(out / "campaign.csv")
            done = [r for r in rows if r["status"] == "ok"]
            rest = [r for r in rows if r["status"] == "not_run"]
            self.assertEqual(len(done) + len(rest), 5, [r["status"] for r in rows])
            self.assertGreaterEqual(len(done), 1)
            self.assertGreaterEqual(len(rest), 1)  # each episode takes seconds
            for r in done:  # the episodes in flight at Ctrl-C finished, whole
                self.assertTrue((Path(r["out_dir"]) / "metrics.json").is_file())
            for r in rest:
                self.assertFalse((Path(r["out_dir"]) / episodes.RESULT_FILE).exists())
            self.assertIn("episode_0000", (out / "report.html").read_text())
            # The same command resumes: it runs only the rest.
            again = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
            self.assertEqual(again.returncode, 0, again.stderr)
            info = json.loads((out / "campaign.json").read_text())
            self.assertEqual([i["episodes_run"] for i in info["invocations"]],
                             [len(done), len(rest)])


class TestRayOptional(unittest.TestCase):
    def test_missing_ray_gives_a_clear_error(self):
        import sys
        saved = sys.modules.get("ray", "absent")
        sys.modules["ray"] = None  # `import ray` raises ImportError, as if not installed
        try:
            with self.assertRaisesRegex(RuntimeError, r"pip install 'ray>=2.9'"):
                executor.import_ray()
        finally:
            if saved == "absent":
                del sys.modules["ray"]
            else:
                sys.modules["ray"] = saved


@unittest.skipUnless(importlib.util.find_spec("ray"), "ray is not installed (optional)")
class TestRayBackend(unittest.TestCase):
    def test_local_ray_instance_runs_the_episode(self):
        with tempfile.TemporaryDirectory() as tmp:
            summary = runner.run_campaign(
                base=dataclasses.replace(_base(), duration=SHORT), config=CampaignConfig(),
                out_dir=tmp, episodes=1, first_seed=5, workers=1, backend="ray")
            rows = report.load_table(Path(tmp) / "campaign.csv")
            self.assertEqual([(r["seed"], r["status"]) for r in rows], [(5, "ok")])
            np.testing.assert_allclose(rows[0]["sim_time_s"], SHORT, atol=0.02)
            self.assertEqual(summary["targets"]["no_crash"]["value"], 0)


if __name__ == "__main__":
    unittest.main()
