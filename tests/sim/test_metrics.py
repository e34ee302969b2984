import unittest

import numpy as np

from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.robot.model import hover_state
from handover.sim.metrics import (DISTANCE_BIN_EDGES_M, RunConstants, attitude_error,
                                  bound_violations, compute_metrics, derived_series)
from handover.robot.config import load_robot
from handover.rotations import quat_from_yaw, quat_multiply


class TestMetrics(unittest.TestCase):
    def setUp(self):
        self.params = load_robot("quadrotor").params()
        self.body = human_arm.HumanBodyConfig()
        self.ctx = RunConstants(params=self.params, alpha_h=np.radians(77.0),
                                alpha_v=np.radians(60.0),
                                receiving=human_arm.receiving_arm(self.body, "right"),
                                guard_distance=0.6,
                                ergonomics=human_ergonomics.ErgonomicsConfig())

    def synthetic_log(self):
        """The person still at the origin; the robot flies in from 3 m to 1 m in
        front of them, facing them, at their shoulder height."""
        t = np.linspace(0.0, 2.0, 201)
        n = self.params.n
        x_h = np.array([0.0, 0.0, 1.4, 0.0])
        d = 3.0 - t
        x_r = np.stack([hover_state(self.params, p_WB=(di, 0.0, 1.4), yaw=np.pi) for di in d])
        x_r_est = x_r.copy()
        x_r_est[:, 0] += 0.01  # 1 cm bias
        x_h_est = np.tile(x_h, (len(t), 1))
        x_h_est[:, 3] = np.radians(2.0)  # 2 deg bias
        grasped = (t > 1.5).astype(float)[:, None]
        return {
            "t": t, "x_r_true": x_r, "x_r_est": x_r_est,
            "x_h_true": np.tile(x_h, (len(t), 1)), "x_h_est": x_h_est,
            "u_r": np.zeros((len(t), n)), "grasped": grasped,
            "object_pose": np.zeros((len(t), 7)),
            "saturation": np.zeros((len(t), 3)),
        }

    def test_derived_series_against_hand_values(self):
        log = derived_series(self.synthetic_log(), self.ctx)
        # Straight in front, at the camera's height offset only: d_hr = distance.
        np.testing.assert_allclose(log["d_hr"], 3.0 - log["t"], atol=1e-12)
        # The camera looks straight at the trunk but for its mount offset: cβ
        # from the offset p_BS by hand.
        d = 3.0 - log["t"]
        p_BS = self.params.p_BS
        # Trunk in B: (d, 0, 0) (B faces -x_W, so x_B points at the trunk).
        rel = np.stack([d - p_BS[0], -p_BS[1] + 0 * d, -p_BS[2] + 0 * d], axis=1)
        np.testing.assert_allclose(log["c_beta"], rel[:, 0] / np.linalg.norm(rel, axis=1),
                                   atol=1e-12)
        self.assertTrue(np.all(log["in_fov"] == 1.0))

    def test_reference_in_world(self):
        raw = self.synthetic_log()
        T = len(raw["t"])
        raw["x_h_est"][:, 3] = np.pi / 2  # the person faces +y
        raw["reference"] = np.zeros((T, 13 * 3))
        raw["reference"][:, 0:3] = [1.0, 0.0, -0.3]  # 1 m in front, 0.3 m below
        log = derived_series(raw, self.ctx)
        expected = raw["x_h_est"][:, :3] + np.array([0.0, 1.0, -0.3])
        np.testing.assert_allclose(log["p_W_reference"], expected, atol=1e-12)

    def test_metrics(self):
        log = derived_series(self.synthetic_log(), self.ctx)
        m = compute_metrics(log, self.ctx, wall_time=4.0)
        self.assertTrue(m["success"])
        self.assertAlmostEqual(m["handover_time_s"], 1.51, places=9)
        self.assertAlmostEqual(m["min_planar_distance_m"], 1.0, places=9)
        self.assertEqual(m["guard_violations"], 0)
        self.assertAlmostEqual(m["rmse_robot_position_m"], 0.01, places=9)
        self.assertAlmostEqual(m["rmse_human_yaw_deg"], 2.0, places=9)
        self.assertAlmostEqual(m["rmse_human_position_m"], 0.0, places=12)
        self.assertAlmostEqual(m["real_time_factor"], 0.5, places=12)
        self.assertEqual(m["fov_fraction"], 1.0)
        self.assertEqual(m["rotor_force_violations"], 0)
        # Level hover at 1.4 m: no tilt, no body rate.
        self.assertAlmostEqual(m["max_tilt_deg"], 0.0, places=5)
        self.assertEqual(m["max_body_rate_rad_s"], 0.0)
        self.assertAlmostEqual(m["min_height_m"], 1.4, places=12)
        # Tilted 20° about x_W at one sample, rolling at 2 rad/s, 0.3 m deep.
        raw = self.synthetic_log()
        q = raw["x_r_true"][50, 3:7]
        raw["x_r_true"][50, 3:7] = quat_multiply(
            [np.cos(np.radians(10.0)), np.sin(np.radians(10.0)), 0.0, 0.0], q)
        raw["x_r_true"][50, 10] = 2.0
        raw["x_r_true"][60, 2] = -0.3
        m = compute_metrics(derived_series(raw, self.ctx), self.ctx, wall_time=4.0)
        self.assertAlmostEqual(m["max_tilt_deg"], 20.0, places=6)
        self.assertEqual(m["max_body_rate_rad_s"], 2.0)
        self.assertAlmostEqual(m["min_height_m"], -0.3, places=12)

    def test_estimate_error_by_distance(self):
        """Fig. 5 binned: errors of 1 cm while the camera is within 2 m of the
        trunk, 3 cm (and 4°) beyond; samples before the first measurement and
        while the filter coasts do not count."""
        raw = self.synthetic_log()
        T = len(raw["t"])
        # The camera's distance to the trunk by hand (B faces -x_W: R_WB = R_z(π)).
        p_WS = raw["x_r_true"][:, 0:3] + np.array([-1.0, -1.0, 1.0]) * self.params.p_BS
        d = np.linalg.norm(raw["x_h_true"][:, 0:3] - p_WS, axis=1)
        far = d >= 2.0
        raw["x_h_est"] = raw["x_h_true"].copy()
        raw["x_h_est"][:, 1] = np.where(far, 0.03, 0.01)
        raw["x_h_est"][:, 3] = np.where(far, np.radians(4.0), 0.0)
        status = np.zeros((T, 5))
        status[:, 0] = 1.0
        status[:10, 0] = 0.0  # not yet measured: left out
        status[10:20, 1] = 0.5  # coasting, unmeasured for 0.5 s: left out
        raw["x_h_est"][:20, 1] = 1.0
        raw["human_filter_status"] = status
        log = derived_series(raw, self.ctx)
        np.testing.assert_allclose(log["d_camera"], d, atol=1e-12)
        m = compute_metrics(log, self.ctx)["human_error_by_distance"]
        edges = np.array(m["edges_m"])
        self.assertEqual(m["edges_m"], list(DISTANCE_BIN_EDGES_M))
        for i, n in enumerate(m["count"]):
            inside = (d[20:] >= edges[i]) & (d[20:] < edges[i + 1])
            self.assertEqual(n, int(inside.sum()))
            if n == 0:
                self.assertIsNone(m["position_rmse_m"][i])
                continue
            lo_far, hi_far = edges[i] >= 2.0, edges[i + 1] <= 2.0
            if lo_far:
                self.assertAlmostEqual(m["position_rmse_m"][i], 0.03, places=12)
                self.assertAlmostEqual(m["yaw_rmse_deg"][i], 4.0, places=9)
            elif hi_far:
                self.assertAlmostEqual(m["position_rmse_m"][i], 0.01, places=12)
                self.assertAlmostEqual(m["yaw_rmse_deg"][i], 0.0, places=12)
        binned = (d[20:] >= edges[0]) & (d[20:] < edges[-1])
        self.assertEqual(sum(m["count"]), int(np.sum(binned)))

    def test_constrained_torque_optimum_by_hand(self):
        """A nearly massless arm (a1 = 0.4, a2 = 0.3 m) holding 1 kg: τ_s = m g x
        and τ_e = m g (x − x_elbow), so Σ|τ_h| ≥ m g x, equal where the
        forearm is vertical. With d_ho ≥ x_min = 0.35 m the least allowed is
        m g x_min, with the elbow at (x_min, ±√(a1² − x_min²)) and the tool a2
        above or below it (a grid point within a step of one of the four). A guard the tool cannot keep leaves nothing."""
        import dataclasses
        from handover.sim.metrics import constrained_torque_optimum
        arm = human_arm.ArmParams(a1=0.4, a2=0.3, m1=1e-9, m2=1e-9, c1=0.0, c2=0.0)
        params = dataclasses.replace(self.params, object_mass=1.0, p_BO=np.zeros(3))
        receiving = human_arm.ReceivingArm(side="right", arm=arm,
                                           p_HtHs=np.array([0.0, -0.2, 0.0]))
        erg = human_ergonomics.ErgonomicsConfig(d_ref=0.33)
        ctx = RunConstants(params=params, alpha_h=np.radians(170.0),
                           alpha_v=np.radians(170.0), receiving=receiving,
                           guard_distance=0.05, ergonomics=erg, handover_margin=0.02)
        x_h = np.array([1.0, 2.0, 1.4, 0.7])
        opt = constrained_torque_optimum(x_h, ctx, resolution=0.0025)
        g = arm.gravity
        self.assertAlmostEqual(opt.p_HsO[0], 0.35, places=12)
        self.assertLess(opt.sum_abs_tau_Nm - g * 0.35, 0.01 * g)  # within the grid's step
        self.assertGreaterEqual(opt.sum_abs_tau_Nm, g * 0.35 - 1e-9)
        y_elbow = np.sqrt(0.4**2 - 0.35**2)
        vertical = [s1 * y_elbow + s2 * 0.3 for s1 in (-1, 1) for s2 in (-1, 1)]
        self.assertLess(min(abs(opt.p_HsO[1] - y) for y in vertical), 0.01, opt.p_HsO)
        # The tool's planar distance to the trunk axis is at most |p_HtHs| +
        # reach: a guard beyond it allows no point.
        far = dataclasses.replace(ctx, guard_distance=1.0)
        self.assertIsNone(constrained_torque_optimum(x_h, far))
        # The level robot at the yaw found has its camera on the trunk.
        fov = dataclasses.replace(ctx, alpha_h=np.radians(40.0), alpha_v=np.radians(40.0))
        narrow = constrained_torque_optimum(x_h, fov)
        self.assertIsNotNone(narrow)
        self.assertGreaterEqual(narrow.sum_abs_tau_Nm, opt.sum_abs_tau_Nm - 1e-9)

    def test_an_empty_log_has_metrics(self):
        # A live run stopped before its first sample (Ctrl-C on a loaded machine).
        raw = {k: v[:0] for k, v in self.synthetic_log().items()}
        m = compute_metrics(derived_series(raw, self.ctx), self.ctx, wall_time=1.0)
        self.assertFalse(m["success"])
        self.assertEqual(m["guard_violations"], 0)
        self.assertIsNone(m["fov_fraction"])
        self.assertTrue(np.isnan(m["rmse_robot_position_m"]))

    def test_unseen_fraction_near(self):
        """Counted over REACH, WAIT and TRANSFER only, unseen after 0.1 s."""
        from handover.sim.metrics import unseen_fraction_near
        from handover.phases import Phase

        phase = np.array([Phase.APPROACH] * 4 + [Phase.REACH] * 4 + [Phase.WAIT] * 2
                         + [Phase.RETREAT] * 2, dtype=float)[:, None]
        status = np.zeros((12, 5))
        status[:, 1] = [5.0, 5.0, 5.0, 5.0, 0.0, 0.05, 0.2, 0.3, 0.1, 1.0, 9.0, 9.0]
        log = {"phase": phase, "human_filter_status": status}
        self.assertAlmostEqual(unseen_fraction_near(log), 3 / 6)
        log["phase"] = np.full((12, 1), float(Phase.APPROACH))
        self.assertIsNone(unseen_fraction_near(log))
        self.assertIsNone(unseen_fraction_near({"phase": phase}))

    def test_reach_time(self):
        from handover.phases import Phase
        from handover.sim.metrics import reach_time
        t = np.arange(0.0, 1.0, 0.01)
        phase = np.full((len(t), 1), float(Phase.APPROACH))
        self.assertIsNone(reach_time({"t": t, "phase": phase}))
        phase[37:] = float(Phase.REACH)
        phase[60:] = float(Phase.WAIT)
        self.assertAlmostEqual(reach_time({"t": t, "phase": phase}), 0.37, places=12)

    def test_approach_path_rmse(self):
        """Ht_p_B against the reference's node 0, over APPROACH only, in the
        person's TRUE frame."""
        from handover.sim.metrics import approach_path_rmse
        from handover.phases import Phase

        raw = self.synthetic_log()
        T = len(raw["t"])
        # The person faces +y, so the robot at (d, 0) in W is at (0, -d) in F_Ht
        # and 0 m above the trunk point.
        raw["x_h_true"][:, 3] = np.pi / 2
        d = raw["x_r_true"][:, 0]
        raw["reference"] = np.zeros((T, 13 * 3))
        raw["reference"][:, 0:3] = np.stack([0.3 + 0 * d, -d, 0.4 + 0 * d], axis=1)
        phase = np.full(T, float(Phase.APPROACH))
        phase[100:] = float(Phase.REACH)  # a 5 m error, outside APPROACH
        raw["reference"][100:, 0] = 5.0
        raw["phase"] = phase[:, None]
        # A 0.3 m error along x_Ht and 0.4 m along z_Ht: 0.5 m.
        self.assertAlmostEqual(approach_path_rmse(raw), 0.5, places=9)
        m = compute_metrics(derived_series(raw, self.ctx), self.ctx, wall_time=4.0)
        self.assertAlmostEqual(m["approach_path_rmse_m"], 0.5, places=9)
        raw["phase"][:] = float(Phase.REACH)
        self.assertIsNone(approach_path_rmse(raw))
        del raw["reference"]
        self.assertIsNone(approach_path_rmse(raw))

    def test_approach_replans(self):
        """Jumps of the reference past `REPLAN_JUMP_M` within APPROACH: the
        plan's own motion (5 mm a sample) is not one, a jump at a phase change
        is not one."""
        from handover.sim.metrics import REPLAN_JUMP_M, approach_replans
        from handover.phases import Phase

        T = 300
        reference = np.zeros((T, 13 * 3))
        reference[:, 0] = 3.0 - 0.005 * np.arange(T)  # cruising at 0.5 m/s
        reference[100:, 1] += 1.1  # two replans: the robot 1.1 m off, then 0.3 m
        reference[180:, 1] -= 0.3
        reference[250:, 2] += 2.0  # at APPROACH -> REACH
        phase = np.full((T, 1), float(Phase.APPROACH))
        phase[250:] = float(Phase.REACH)
        log = {"reference": reference, "phase": phase}
        self.assertEqual(approach_replans(log), 2)
        self.assertGreater(0.3, REPLAN_JUMP_M)
        phase[:] = float(Phase.SEARCH)
        self.assertEqual(approach_replans(log), 0)
        self.assertIsNone(approach_replans({"phase": phase}))

    def test_bound_violations_and_attitude_error(self):
        v = np.array([[0.0, 1.0], [2.5, 0.0], [0.0, -1.2]])
        count, worst = bound_violations(v, np.array([-1.0, -1.0]), np.array([2.0, 2.0]), 1e-9)
        self.assertEqual(count, 2)
        self.assertAlmostEqual(worst, 0.5)
        self.assertAlmostEqual(float(attitude_error(quat_from_yaw(0.2), quat_from_yaw(-0.3))),
                               0.5, places=12)


class TestNmpcTiming(unittest.TestCase):
    def test_failures_count_failed_updates_not_the_initial_state(self):
        from handover.control.nmpc import SOLVE_STATS
        from handover.apps.run import nmpc_timing

        stats = np.zeros((6, len(SOLVE_STATS)))  # row 0: before the first update
        col = SOLVE_STATS.index
        stats[1:, col("success")] = [1, 0, 0, 1, 1]
        stats[1:, col("failures")] = [0, 1, 2, 0, 0]
        stats[1:, col("solve_time")] = [0.004, 0.010, 0.0, 0.002, 0.006]
        m = nmpc_timing({"nmpc_stats": stats})
        self.assertEqual(m["nmpc_failures"], 2)
        self.assertAlmostEqual(m["nmpc_ms_median"], 5.0)  # 2, 4, 6, 10 ms
        self.assertAlmostEqual(m["nmpc_ms_max"], 10.0)
