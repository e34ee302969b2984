"""The `Nmpc` system (control/nmpc.py) in closed loop, and its fallbacks."""

import dataclasses
import unittest

import numpy as np
from pydrake.systems.analysis import ResetIntegratorFromFlags, Simulator
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink
import pytest

from handover import frames
from handover.control import nmpc, ocp, plan_solver, rti, weights
from handover.control import ocp_terms as ot
from handover.faults import STREAM_SOLVER_FAILURE, BurstSchedule, FaultBursts
from handover.robot.model import hover_state, object_weight_O
from handover.robot.rotors import held_rotor_rate_bounds, rotor_rate_bounds
from handover.robot.plant import GtmrPlant
from handover.perception.human_filter import HumanFilterStatus
from handover.human.walker import HumanWalker
from handover.phases import Phase
from handover.robot.config import load_robot
from handover.rotations import quat_multiply, quat_to_rotation, yaw_of_rotation
from ocp_cases import ALPHA_H, ALPHA_V, TARGET, hover_reference, initial_state


class ObjectRelease(LeafSystem):
    """The object's weight at the mount (as the plant's default) until
    `t_release`, then nothing; `grasped` steps from 0 to 1 then."""

    def __init__(self, params, t_release):
        super().__init__()
        self.params, self.t_release = params, t_release
        self.DeclareVectorInputPort("x_r", 13 + params.n)
        self.DeclareVectorOutputPort("object_wrench", 6, self._calc_wrench)
        self.DeclareVectorOutputPort("grasped", 1, self._calc_grasped)

    def _calc_wrench(self, context, output):
        q_WB = self.get_input_port().Eval(context)[3:7]
        f_O = (object_weight_O(q_WB, self.params) if context.get_time() < self.t_release
               else np.zeros(3))
        output.SetFromVector(np.concatenate([f_O, np.zeros(3)]))

    def _calc_grasped(self, context, output):
        output.SetFromVector([float(context.get_time() >= self.t_release)])


class UnseenSince(LeafSystem):
    """A `HumanFilterStatus` source: the person, once seen, unmeasured since
    `t_lost` [s] (at rest, no drift); +inf: measured all the time."""

    def __init__(self, t_lost: float):
        super().__init__()
        self.t_lost = t_lost
        self.DeclareVectorOutputPort("status", len(HumanFilterStatus._fields), self._calc)

    def _calc(self, context, output):
        status = HumanFilterStatus(np.zeros(len(HumanFilterStatus._fields)))
        status.initialized = 1.0
        status.time_since_measurement = max(context.get_time() - self.t_lost, 0.0)
        output.SetFromVector(status[:])


class ClosedLoop:
    """GtmrPlant + HumanWalker + Nmpc with a constant trunk-frame reference."""

    def __init__(self, x0, u_h, reference, phase=Phase.APPROACH, config=None,
                 release_at=None, tell=True, human_status=None, alpha=(ALPHA_H, ALPHA_V)):
        self.params = params = load_robot("quadrotor").params()
        self.cfg = cfg = config or weights.NmpcConfig()
        b = DiagramBuilder()
        self.plant = b.AddNamedSystem("gtmr", GtmrPlant(params))
        human = b.AddNamedSystem("human", HumanWalker(x0[-4:]))
        b.Connect(b.AddSystem(ConstantVectorSource(u_h)).get_output_port(),
                  human.GetInputPort("u_h"))
        self.dut = b.AddNamedSystem("nmpc", nmpc.Nmpc(params, cfg, alpha_h=alpha[0],
                                                     alpha_v=alpha[1], side="right"))
        b.Connect(b.AddSystem(ConstantVectorSource(reference.reshape(-1))).get_output_port(),
                  self.dut.GetInputPort("reference"))
        b.Connect(b.AddSystem(ConstantVectorSource([float(phase)])).get_output_port(),
                  self.dut.GetInputPort("phase"))
        if human_status is not None:  # a status vector or a system that outputs one
            source = (human_status if isinstance(human_status, LeafSystem)
                      else ConstantVectorSource(human_status))
            b.Connect(b.AddSystem(source).get_output_port(),
                      self.dut.GetInputPort("human_status"))
        b.Connect(self.plant.GetOutputPort("state"), self.dut.GetInputPort("x_r"))
        b.Connect(human.GetOutputPort("state"), self.dut.GetInputPort("x_h"))
        b.Connect(human.GetOutputPort("velocity"), self.dut.GetInputPort("u_h"))
        b.Connect(self.dut.GetOutputPort("u_r"), self.plant.GetInputPort("u_r"))
        if release_at is not None:
            # The person takes the object at `release_at`: the wrench on the
            # robot's mount steps to zero; the NMPC is told (tell) or not.
            release = b.AddSystem(ObjectRelease(params, release_at))
            b.Connect(self.plant.GetOutputPort("state"), release.get_input_port())
            b.Connect(release.GetOutputPort("object_wrench"),
                      self.plant.GetInputPort("object_wrench"))
            grasped = (release.GetOutputPort("grasped") if tell else
                       b.AddSystem(ConstantVectorSource([0.0])).get_output_port())
            b.Connect(grasped, self.dut.GetInputPort("object_grasped"))
        dt = cfg.control_period
        self.logs = {}
        for name, port in [("x_r", self.plant.GetOutputPort("state")),
                           ("x_h", human.GetOutputPort("state")),
                           ("u_r", self.dut.GetOutputPort("u_r")),
                           ("X", self.dut.GetOutputPort("predicted_trajectory")),
                           ("U", self.dut.GetOutputPort("predicted_inputs")),
                           ("stats", self.dut.GetOutputPort("solve_stats")),
                           ("saturation", self.plant.GetOutputPort("rotor_saturation"))]:
            sink = b.AddSystem(VectorLogSink(port.size(), publish_period=dt))
            b.Connect(port, sink.get_input_port())
            self.logs[name] = sink
        self.diagram = b.Build()
        self.simulator = Simulator(self.diagram)
        ctx = self.simulator.get_mutable_context()
        self.plant.GetMyMutableContextFromRoot(ctx).SetContinuousState(x0[:-4])
        self.x0 = x0

    def run(self, duration):
        self.simulator.AdvanceTo(duration)
        ctx = self.simulator.get_context()
        out = {k: v.FindLog(ctx).data().T for k, v in self.logs.items()}
        out["t"] = self.logs["x_r"].FindLog(ctx).sample_times()
        out["x"] = np.concatenate([out["x_r"], out["x_h"]], axis=1)
        return out

    def check_bounds(self, test, log, tol=2e-3):
        """γ, γ̇, FoV, (23g) on the true closed loop and on every node of every plan."""
        ev = self.dut.evaluator
        prm = self.params
        N, nx, n = ev.N, ev.nx, ev.nu
        stats = log["stats"]
        status = stats[:, nmpc.SOLVE_STATS.index("status")]
        test.assertTrue(np.all(status == nmpc.STATUS_SOLVED), np.unique(status))
        test.assertTrue(np.all(np.isfinite(log["u_r"])))
        # The applied γ̇ and the true γ.
        gamma = log["x_r"][:, 13:]
        rate_lo, rate_hi = rotor_rate_bounds(gamma, prm)  # (20b) at the true γ
        test.assertTrue(np.all(log["u_r"] >= rate_lo - tol))
        test.assertTrue(np.all(log["u_r"] <= rate_hi + tol))
        test.assertTrue(np.all(gamma >= prm.gamma_min - tol) and
                        np.all(gamma <= prm.gamma_max + tol))
        np.testing.assert_array_equal(log["saturation"][:, :2], 0.0)  # never clamped
        receiving = ev.receiving_arm(self.x0)
        lb = ev.constraint_lower_bounds(Phase.APPROACH)
        c, _ = ev.state_constraints(log["x"], receiving, False)
        # The true trunk in the camera's real FoV (the OCP uses a tightened one).
        p_SHt, _ = frames.trunk_in_camera(log["x"], prm.p_BS, prm.R_BS)
        g, _ = ot.fov_constraints(p_SHt, ALPHA_H, ALPHA_V)
        test.assertGreater(np.min(g), 0.0)
        test.assertGreater(np.min(c[:, ocp.C_HO] - lb[ocp.C_HO]), -tol)
        # Every node of every plan: γ, γ̇, (23g) as the OCP states them; the FoV
        # (19) with the camera's real angles (the OCP's tightening by
        # fov_margin absorbs the RTI's second-order linearization error).
        for X, U in zip(log["X"][1:], log["U"][1:]):
            X = X.reshape(N + 1, nx)
            U = U.reshape(N, n)
            p = ocp.OcpParameters(X[0], np.zeros(4), np.zeros((N + 1, 13)), Phase.APPROACH)
            v = ev.violations(X, U, p)
            for name in ("gamma", "gamma_dot", "c_ho"):
                test.assertLess(v[name], tol, name)
            p_SHt, _ = frames.trunk_in_camera(X[1:], prm.p_BS, prm.R_BS)
            test.assertGreater(np.min(ot.fov_constraints(p_SHt, ALPHA_H, ALPHA_V)[0]), 0.0)


@pytest.mark.slow
class TestClosedLoop(unittest.TestCase):
    def test_settles_from_perturbed_hover(self):
        params = load_robot("quadrotor").params()
        # 0.5 m off the reference point and 20° off its yaw.
        offset = np.array([0.3, 0.3, 0.0])
        offset *= 0.5 / np.linalg.norm(offset)
        x0 = initial_state(params, TARGET + offset)
        x0[3:7] = hover_state(params, yaw=np.pi + np.radians(20.0))[3:7]
        loop = ClosedLoop(x0, np.zeros(4), hover_reference(20))
        log = loop.run(3.0)
        p_HtB = frames.trunk_relative_pose(log["x"])[0]
        err = np.linalg.norm(p_HtB - TARGET, axis=1)
        yaw = np.degrees(yaw_of_rotation(quat_to_rotation(log["x_r"][:, 3:7])))
        self.assertAlmostEqual(err[0], 0.5, delta=1e-6)
        settled = log["t"] >= 2.5
        self.assertLess(err[settled].max(), 0.03)
        np.testing.assert_allclose(np.abs(yaw[settled]), 180.0, atol=2.0)
        loop.check_bounds(self, log)

    def test_barrier_holds_against_reference_and_walking_person(self):
        params = load_robot("quadrotor").params()
        x0 = initial_state(params, [1.3, 0.0, -0.3])
        # The reference asks for a point well inside the guard distance and the
        # person walks straight at the robot (along x_Ht) at 0.8 m/s.
        loop = ClosedLoop(x0, np.array([0.8, 0.0, 0.0, 0.0]),
                          hover_reference(20, [0.2, 0.0, -0.3]))
        log = loop.run(2.0)
        d = np.linalg.norm(log["x_r"][:, :2] - log["x_h"][:, :2], axis=1)
        d_g = loop.cfg.guard_distance
        self.assertGreater(d.min(), d_g)
        # It was pressed against the barrier (not trivially far away).
        self.assertLess(d[log["t"] > 1.0].min(), d_g + 0.1)
        loop.check_bounds(self, log)

    def test_unseen_person_grows_the_guard(self):
        """The person unmeasured from t = 0 (a still robot hovering 0.8 m from
        where they were last seen): the guard grows at every node as the
        person may have walked at the robot (`guard_inflation_nodes`), and the
        robot backs off ahead of it, to d_g + m_g + the cap, without giving
        the guard up to a relaxation; seen all along, it stays."""
        params = load_robot("quadrotor").params()
        p_HtB = [0.8, 0.0, -0.3]
        x0 = initial_state(params, p_HtB)
        cfg = weights.NmpcConfig()
        col = nmpc.SOLVE_STATS.index
        finals = {}
        for lost in (False, True):
            loop = ClosedLoop(x0, np.zeros(4), hover_reference(20, p_HtB),
                              human_status=UnseenSince(0.0 if lost else np.inf))
            log = loop.run(3.0)
            d = np.linalg.norm(log["x_r"][:, :2] - log["x_h"][:, :2], axis=1)
            self.assertTrue(np.all(np.isfinite(log["u_r"])))
            stats = log["stats"][1:]
            unseen = np.maximum(log["t"][1:] - log["t"][1], 0.0) if lost else 0.0
            inflation = stats[:, col("guard_inflation")]
            np.testing.assert_allclose(inflation, weights.guard_inflation(unseen, cfg),
                                       atol=1e-9)
            if lost:
                # The guard of each sample's update, kept by the true robot.
                grown = cfg.guard_distance + cfg.guard_margin + inflation
                self.assertGreater(np.min(d[1:] - grown), -0.02)
                # Where the growth meets the cap, the robot rides the grown
                # guard at 1.5 m/s and a step or two tip the linearized guard
                # rows (DAQP and Clarabel call them infeasible, OSQP meets
                # them to its tolerance): the robot stays out all the same.
                # One value over the horizon, the guard yielded for 37 steps.
                tier = stats[:, col("relaxation")]
                self.assertLessEqual(np.count_nonzero(
                    tier == rti.RELAXATION_TIERS.index("all")), 3)
            finals[lost] = d[-1]
        np.testing.assert_allclose(finals[False], 0.8, atol=0.03)
        expected = cfg.guard_distance + cfg.guard_margin + cfg.unseen_max_inflation
        self.assertGreater(finals[True], expected - 0.02)
        self.assertLess(finals[True], expected + 0.15)

    def test_reach_lowers_the_ergonomic_cost_within_its_domain(self):
        params = load_robot("quadrotor").params()
        x0 = initial_state(params, [1.05, -0.2, -0.35])
        loop = ClosedLoop(x0, np.zeros(4), hover_reference(20, [1.05, -0.2, -0.35]),
                          phase=Phase.REACH)
        log = loop.run(1.0)
        ev = loop.dut.evaluator
        stats = log["stats"][1:]
        col = nmpc.SOLVE_STATS.index
        self.assertTrue(np.all(stats[:, col("status")] == nmpc.STATUS_SOLVED))
        erg = stats[:, col("cost_ergonomics")]
        self.assertLess(erg[-1], 0.9 * erg[1])  # the object moved to a better place
        receiving = ev.receiving_arm(x0)
        c, _ = ev.state_constraints(log["x"], receiving, False)
        d_ref = loop.cfg.ergonomics.d_ref
        self.assertGreater(np.sqrt(c[:, ocp.C_DHO].min()), d_ref)  # domain of (18)
        self.assertGreater(np.sqrt(c[:, ocp.C_HR].min()), loop.cfg.guard_distance)
        loop.check_bounds(self, log)

    def test_reach_keeps_the_chest_markers_in_the_image(self):
        """REACH from the approach point, with the real camera: the robot
        climbs to bring the object to the hand. Without `marker_in_view` the
        chest's ball leaves the image on the way (the campaigns' lost person);
        with it (the default) the ball stays inside the camera's real FoV on
        the true closed loop, and REACH still ends near the same place."""
        from handover.perception import camera
        from handover.human import body as human_model

        params = load_robot("quadrotor").params()
        alpha = camera.fov_angles(camera.CameraConfig())
        view = human_model.chest_marker_view(human_model.HumanModelConfig())
        lb = ot.fov_ball_lower_bound(view.radius, *alpha)
        margins, finals = {}, {}
        for on in (False, True):
            cfg = weights.NmpcConfig()
            self.assertTrue(cfg.phase_weights["REACH"].marker_in_view)
            weight_sets = dict(cfg.phase_weights)
            weight_sets["REACH"] = dataclasses.replace(weight_sets["REACH"], marker_in_view=on)
            cfg = dataclasses.replace(cfg, phase_weights=weight_sets)
            x0 = initial_state(params, TARGET)
            loop = ClosedLoop(x0, np.zeros(4), hover_reference(20), phase=Phase.REACH,
                              config=cfg, alpha=alpha)
            log = loop.run(2.0)
            status = log["stats"][1:, nmpc.SOLVE_STATS.index("status")]
            self.assertTrue(np.all(status == nmpc.STATUS_SOLVED))
            p_SC, _ = frames.trunk_in_camera(log["x"], params.p_BS, params.R_BS, view.p_HtC)
            margins[on] = np.min(ot.fov_constraints(p_SC, *alpha)[0] - lb)
            finals[on] = frames.trunk_relative_pose(log["x"][-1])[0]
        self.assertLess(margins[False], -0.05)  # the chest left the image
        self.assertGreater(margins[True], 0.0)
        self.assertLess(np.linalg.norm(finals[True] - finals[False]), 0.1)

    def test_retreat_keeps_the_chest_markers_in_the_image(self):
        """RETREAT from 1 m in front, the person walking at the robot at
        0.5 m/s (leave_after_grasp's seed 11): backing away, the robot
        pitches up. Without `marker_in_view` the chest's ball leaves the
        real image (and some QPs relax); with it (the default) it stays
        inside, and every QP is solved unrelaxed."""
        from handover.perception import camera
        from handover.human import body as human_model

        params = load_robot("quadrotor").params()
        alpha = camera.fov_angles(camera.CameraConfig())
        view = human_model.chest_marker_view(human_model.HumanModelConfig())
        lb = ot.fov_ball_lower_bound(view.radius, *alpha)
        margins, solved = {}, {}
        for on in (False, True):
            cfg = weights.NmpcConfig()
            self.assertTrue(cfg.phase_weights["RETREAT"].marker_in_view)
            weight_sets = dict(cfg.phase_weights)
            weight_sets["RETREAT"] = dataclasses.replace(weight_sets["RETREAT"],
                                                         marker_in_view=on)
            cfg = dataclasses.replace(cfg, phase_weights=weight_sets)
            x0 = initial_state(params, [1.0, 0.0, -0.2])
            loop = ClosedLoop(x0, np.array([0.5, 0.0, 0.0, 0.0]),
                              hover_reference(20, [2.5, 0.0, -0.2]), phase=Phase.RETREAT,
                              config=cfg, alpha=alpha)
            log = loop.run(2.0)
            status = log["stats"][1:, nmpc.SOLVE_STATS.index("status")]
            solved[on] = np.all(status == nmpc.STATUS_SOLVED)
            p_SC, _ = frames.trunk_in_camera(log["x"], params.p_BS, params.R_BS, view.p_HtC)
            margins[on] = np.min(ot.fov_constraints(p_SC, *alpha)[0] - lb)
        self.assertLess(margins[False], -0.05)  # the chest left the image
        self.assertGreater(margins[True], 0.0)
        self.assertTrue(solved[True])

    def test_flight_envelope_bounds_tilt_and_rates(self):
        """A reference 3 m to the side: with the envelope open the robot
        throws itself over (≈50°, ≈9 rad/s); with the default one it stays
        within 35° and about 3 rad/s (the bounds hold at the nodes; the true
        motion between them may exceed them slightly), and still arrives."""
        params = load_robot("quadrotor").params()
        x0 = initial_state(params, TARGET)
        goal = TARGET + np.array([0.0, 3.0, 0.0])
        peaks = {}
        for open_envelope in (True, False):
            cfg = (weights.NmpcConfig(tilt_max_deg=90.0, body_rate_max=100.0) if open_envelope
                   else weights.NmpcConfig())
            loop = ClosedLoop(x0, np.zeros(4), hover_reference(20, goal), config=cfg)
            log = loop.run(2.5)
            tilt, rate = ot.tilt_and_rate(log["x_r"])
            peaks[open_envelope] = (np.degrees(tilt.max()), rate.max())
            p_HtB = frames.trunk_relative_pose(log["x"])[0]
            self.assertLess(np.linalg.norm(p_HtB[-1] - goal), 0.05)
        print(f"envelope: open {peaks[True][0]:.1f}°, {peaks[True][1]:.2f} rad/s; "
              f"default {peaks[False][0]:.1f}°, {peaks[False][1]:.2f} rad/s")
        cfg = weights.NmpcConfig()
        self.assertGreater(peaks[True][0], cfg.tilt_max_deg + 5.0)
        self.assertGreater(peaks[True][1], 2 * cfg.body_rate_max)
        self.assertLess(peaks[False][0], cfg.tilt_max_deg + 1.0)
        self.assertLess(peaks[False][1], 1.1 * cfg.body_rate_max)

    def test_search_sweep_is_free_of_the_fov_constraints(self):
        """SEARCH asks for a 1 rad/s yaw turn for 1.5 s: free of (23h)-(23i),
        the camera turns well past its half-angle from the (stale) person;
        with them, as in the other phases, it stops at the edge of the view."""
        params = load_robot("quadrotor").params()
        x0 = initial_state(params, TARGET)
        ref = hover_reference(20)
        ref[:, 12] = 1.0  # Ht_ω_B z [rad/s], the planner's sweep rate
        turned = {}
        for fov_constraints in (False, True):
            cfg = weights.NmpcConfig()
            self.assertFalse(cfg.phase_weights["SEARCH"].fov_constraints)
            cfg.phase_weights["SEARCH"] = dataclasses.replace(
                cfg.phase_weights["SEARCH"], fov_constraints=fov_constraints)
            loop = ClosedLoop(x0, np.zeros(4), ref, phase=Phase.SEARCH, config=cfg)
            log = loop.run(1.5)
            self.assertTrue(np.all(np.isfinite(log["u_r"])))
            # The bearing of the trunk in the camera, from the true states.
            p_SHt, _ = frames.trunk_in_camera(log["x"], params.p_BS, params.R_BS)
            turned[fov_constraints] = np.degrees(
                np.abs(np.arctan2(p_SHt[:, 0], p_SHt[:, 2]))).max()
        half = np.degrees(ALPHA_H) / 2
        print(f"search sweep: trunk bearing up to {turned[False]:.1f}° free, "
              f"{turned[True]:.1f}° with the FoV constraints (half-angle {half:.0f}°)")
        self.assertGreater(turned[False], half + 20.0)
        self.assertLess(turned[True], half)

    def test_object_grasped_input_removes_the_weight_from_the_model(self):
        # Hovering with the 0.25 kg tool, the person takes it at 0.3 s: the
        # thrust and the moment of its weight at p_BO vanish at once. Told
        # (object_grasped), the model drops the weight and the robot stays
        # near the reference; untold, it keeps compensating a weight that is
        # gone and drifts away.
        params = load_robot("quadrotor").params()
        x0 = initial_state(params, TARGET)
        errors = {}
        for tell in (True, False):
            loop = ClosedLoop(x0, np.zeros(4), hover_reference(20), release_at=0.3, tell=tell)
            log = loop.run(2.0)
            p_HtB = frames.trunk_relative_pose(log["x"])[0]
            errors[tell] = np.linalg.norm(p_HtB - TARGET, axis=1)
            carried = log["stats"][:, nmpc.SOLVE_STATS.index("object_carried")]
            self.assertEqual(carried[-1], float(not tell))
            self.assertEqual(carried[1], 1.0)  # [0]: before the first update
            self.assertTrue(np.all(np.isfinite(log["u_r"])))
        print(f"release: worst error told {errors[True].max():.3f} m, "
              f"untold {errors[False].max():.3f} m")
        self.assertLess(errors[True].max(), 0.15)
        self.assertLess(errors[True][-20:].max(), 0.03)  # settled again
        self.assertGreater(errors[False].max(), 2 * errors[True].max())


def hovering_inputs(dut, params):
    """x0 hovering at TARGET, and a context of `dut` (an Nmpc) with its
    inputs fixed there: still person, hover reference, APPROACH."""
    x0 = initial_state(params, TARGET)
    ctx = dut.CreateDefaultContext()
    dut.GetInputPort("x_r").FixValue(ctx, x0[:-4])
    dut.GetInputPort("x_h").FixValue(ctx, x0[-4:])
    dut.GetInputPort("u_h").FixValue(ctx, np.zeros(4))
    dut.GetInputPort("reference").FixValue(ctx, hover_reference(20).reshape(-1))
    dut.GetInputPort("phase").FixValue(ctx, [float(Phase.APPROACH)])
    return x0, ctx


class TestContext(unittest.TestCase):
    def test_cloned_context_reproduces_the_next_steps_exactly(self):
        # REACH from a cold start with OSQP: it stalls on the ergonomic
        # terms, so the RTI's QP-solver hold-off (solver state in the
        # Context) is running when the Context is cloned, and the person
        # takes the object between the clone and the end. A copy of the
        # Context alone, simulated by its own Simulator after the first one
        # ran on, must give the same plans bit for bit.
        params = load_robot("quadrotor").params()
        x0 = initial_state(params, [0.9, 0.2, -0.2], np.radians(15))
        loop = ClosedLoop(x0, np.zeros(4), hover_reference(20, [0.9, 0.0, -0.2]),
                          phase=Phase.REACH, release_at=0.35,
                          config=weights.NmpcConfig(qp_solver="osqp"))
        # A fixed step: an error-controlled integrator's step-size guess lives
        # in the Simulator, not the Context.
        ResetIntegratorFromFlags(loop.simulator, "runge_kutta2", 0.002)
        context, dut = loop.simulator.get_context(), loop.dut
        # Cloned at the first update with the hold-off running
        # (the case this test is about), before the release.
        t_clone = 0.01
        while True:
            loop.simulator.AdvanceTo(t_clone)
            mode = nmpc.MODE(*dut.GetMyContextFromRoot(context).get_discrete_state(
                dut._mode_index).value())
            if mode.osqp_holdoff > 0 or t_clone > 0.34:
                break
            t_clone = round(t_clone + 0.01, 2)
        self.assertGreater(mode.osqp_holdoff, 0)
        clone = context.Clone()
        loop.simulator.AdvanceTo(0.6)
        other = Simulator(loop.diagram, clone)
        ResetIntegratorFromFlags(other, "runge_kutta2", 0.002)
        other.AdvanceTo(0.6)
        # The same state, bit for bit; of the statistics, all but the
        # solve's wall and CPU times, which measure the machine.
        timing = [nmpc.SOLVE_STATS.index(k) for k in ("solve_time", "cpu_time")]
        ours, theirs = context, other.get_context()
        np.testing.assert_array_equal(ours.get_continuous_state_vector().CopyToVector(),
                                      theirs.get_continuous_state_vector().CopyToVector())
        for index in (dut._u_index, dut._X_index, dut._U_index, dut._mode_index,
                      dut._stats_index):
            a, b = (dut.GetMyContextFromRoot(c).get_discrete_state(index).CopyToVector()
                    for c in (ours, theirs))
            if index == dut._stats_index:
                a[timing] = b[timing] = 0.0
            np.testing.assert_array_equal(a, b)
        # Logged after the clone (a new Simulator's initialization publishes
        # the clone's time once more).
        for name, sink in loop.logs.items():
            a, b = (sink.FindLog(c).data()[:, sink.FindLog(c).sample_times()
                                           > t_clone + 1e-9]
                    for c in (ours, theirs))
            self.assertEqual(a.shape[1], round((0.6 - t_clone) / 0.01))
            if name == "stats":
                a[timing] = b[timing] = 0.0
            np.testing.assert_array_equal(a, b, name)
        log = loop.logs["stats"].FindLog(context)
        carried = log.data()[nmpc.SOLVE_STATS.index("object_carried"),
                             log.sample_times() > t_clone + 1e-9]
        self.assertEqual((carried[0], carried[-1]), (1.0, 0.0))  # the release, after the clone


@pytest.mark.slow
class TestFallbacks(unittest.TestCase):
    def test_failed_solves_shift_then_hover_never_nan(self):
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(max_failures=3)
        dut = nmpc.Nmpc(params, cfg, alpha_h=ALPHA_H, alpha_v=ALPHA_V, side="right")
        x0, ctx = hovering_inputs(dut, params)
        sim = Simulator(dut, ctx)
        sim.AdvanceTo(0.045)  # updates at 0, 0.01, .., 0.04 done
        col = nmpc.SOLVE_STATS.index
        stats = dut.GetOutputPort("solve_stats").Eval(ctx)
        self.assertEqual(stats[col("status")], nmpc.STATUS_SOLVED)
        plan_U = dut.GetOutputPort("predicted_inputs").Eval(ctx).reshape(20, 4)
        # The person estimate becomes NaN: no solve is possible.
        bad = x0[-4:].copy()
        bad[0] = np.nan
        dut.GetInputPort("x_h").FixValue(ctx, bad)
        statuses, u = [], []
        for i in range(5):
            sim.AdvanceTo(0.045 + 0.01 * (i + 1))  # the update at 0.05 + 0.01 i
            stats = dut.GetOutputPort("solve_stats").Eval(ctx)
            statuses.append(stats[col("status")])
            u.append(dut.GetOutputPort("u_r").Eval(ctx).copy())
            self.assertEqual(stats[col("success")], 0.0)
        self.assertEqual(statuses, [nmpc.STATUS_SHIFTED] * 2 + [nmpc.STATUS_HOVER] * 3)
        self.assertTrue(np.all(np.isfinite(u)))
        # The first fallback applies the previous plan shifted by one node.
        np.testing.assert_allclose(u[0], plan_U[1])
        # The hover command drives γ toward hover thrust within the γ̇ bounds.
        ev = dut.evaluator
        expected = np.clip(cfg.hover_gain * (ev.gamma_hover - x0[13:17]),
                           *held_rotor_rate_bounds(x0[13:17], cfg.control_period, params))
        np.testing.assert_allclose(u[-1], expected)
        # Good inputs again: it recovers with a fresh cold start.
        dut.GetInputPort("x_h").FixValue(ctx, x0[-4:])
        sim.AdvanceTo(0.12)
        stats = dut.GetOutputPort("solve_stats").Eval(ctx)
        self.assertEqual(stats[col("status")], nmpc.STATUS_SOLVED)

    def test_safe_hover_levels_a_tumbling_robot(self):
        """No solve possible (the person's estimate is NaN) while the robot is
        rolled 40° and turning at (4, −1, 0.5) rad/s: the fallback levels it
        and stops it within 1 s, keeping its height to 0.1 m; hover thrust
        held open loop from the same state turns it past 60° within 1 s."""
        params = load_robot("quadrotor").params()
        x0 = initial_state(params, TARGET)
        x_r0 = x0[:-4].copy()
        x_r0[3:7] = quat_multiply([np.cos(np.radians(20.0)), np.sin(np.radians(20.0)),
                                   0.0, 0.0], x_r0[3:7])
        x_r0[10:13] = [4.0, -1.0, 0.5]
        bad = x0[-4:].copy()
        bad[0] = np.nan
        finals = {}
        for fallback in (True, False):
            b = DiagramBuilder()
            plant = b.AddSystem(GtmrPlant(params))
            if fallback:
                dut = b.AddSystem(nmpc.Nmpc(params, weights.NmpcConfig(), alpha_h=ALPHA_H,
                                          alpha_v=ALPHA_V, side="right"))
                for name, v in [("x_h", bad), ("u_h", np.zeros(4)),
                                ("reference", hover_reference(20).reshape(-1)),
                                ("phase", [float(Phase.APPROACH)])]:
                    b.Connect(b.AddSystem(ConstantVectorSource(np.asarray(v, float)))
                              .get_output_port(), dut.GetInputPort(name))
                b.Connect(plant.GetOutputPort("state"), dut.GetInputPort("x_r"))
                b.Connect(dut.GetOutputPort("u_r"), plant.GetInputPort("u_r"))
            else:
                b.Connect(b.AddSystem(ConstantVectorSource(np.zeros(4))).get_output_port(),
                          plant.GetInputPort("u_r"))
            sink = b.AddSystem(VectorLogSink(plant.GetOutputPort("state").size(),
                                             publish_period=0.01))
            b.Connect(plant.GetOutputPort("state"), sink.get_input_port())
            sim = Simulator(b.Build())
            plant.GetMyMutableContextFromRoot(sim.get_mutable_context()).SetContinuousState(
                x_r0)
            sim.AdvanceTo(1.0)
            x = sink.FindLog(sim.get_context()).data().T
            self.assertTrue(np.all(np.isfinite(x)))
            tilt, rate = ot.tilt_and_rate(x)
            finals[fallback] = (np.degrees(tilt), rate, x[:, 2] - x_r0[2])
        tilt, rate, dz = finals[True]
        self.assertLess(tilt[-1], 2.0)
        self.assertLess(rate[-1], 0.1)
        self.assertGreater(dz.min(), -0.1)
        self.assertGreater(finals[False][0].max(), 60.0)

    def test_cold_start_guess_levels_the_robot(self):
        """The cold start's guess is the safe hover's closed loop: from a level
        hover it is the held-γ guess; from a robot rolled 40° and turning at
        4 rad/s its tilt comes down over the horizon, where holding γ rolls
        the robot on past 90°."""
        params = load_robot("quadrotor").params()
        ev = ocp.OcpEvaluator(params, weights.NmpcConfig(), ALPHA_H, ALPHA_V, side="right")
        x0 = initial_state(params, TARGET)
        for a, b in zip(ev.leveling_guess(x0, np.zeros(4)), ev.hover_guess(x0, np.zeros(4))):
            np.testing.assert_allclose(a, b, atol=1e-9)
        x0[3:7] = quat_multiply([np.cos(np.radians(20.0)), np.sin(np.radians(20.0)),
                                 0.0, 0.0], x0[3:7])
        x0[10:13] = [4.0, -1.0, 0.5]
        tilt_level = np.degrees(ot.tilt_and_rate(ev.leveling_guess(x0, np.zeros(4))[0])[0])
        tilt_held = np.degrees(ot.tilt_and_rate(ev.hover_guess(x0, np.zeros(4))[0])[0])
        self.assertLessEqual(tilt_level.max(), tilt_level[0] + 1e-9)
        self.assertLess(tilt_level[-1], 2.0)
        self.assertGreater(tilt_held.max(), 90.0)

    def test_diverged_guess_fails_the_step_not_the_run(self):
        """A linearization point far off the dynamics overflows; the RTI step
        reports it (before Drake's UpdateCoefficients, whose failed
        DRAKE_DEMAND on non-finite matrices is a SystemExit in pydrake)."""
        params = load_robot("quadrotor").params()
        ev = ocp.OcpEvaluator(params, weights.NmpcConfig(), ALPHA_H, ALPHA_V, side="right")
        x0 = initial_state(params, TARGET)
        p = ocp.OcpParameters(x0, np.zeros(4), hover_reference(ev.N), Phase.APPROACH)
        X, U = ev.hover_guess(x0, np.zeros(4))
        X[1:, 7:13] = 1e200  # velocities of a diverged plan
        rti_solver = rti.RtiSolver(ev)
        r = rti_solver.solve(p, X, U)
        self.assertFalse(r.success)
        self.assertEqual(r.status, "non_finite_linearization")
        # The same solver then solves from a sound guess.
        self.assertTrue(rti_solver.solve(p, *ev.hover_guess(x0, np.zeros(4))).success)

    def test_injected_failures_follow_their_bursts(self):
        """`inject_failures`: every update inside a burst fails (shifted plan,
        then the safe hover), every other solves; u_r stays finite."""
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(max_failures=3, inject_failures=FaultBursts(
            rate_hz=4.0, duration_s=[0.02, 0.08], start_after_s=0.05))
        dut = nmpc.Nmpc(params, cfg, alpha_h=ALPHA_H, alpha_v=ALPHA_V, side="right", seed=2)
        x0, ctx = hovering_inputs(dut, params)
        schedule = BurstSchedule(cfg.inject_failures, 2, STREAM_SOLVER_FAILURE)
        windows = [w for w in schedule.windows() if w[0] < 1.0]
        self.assertGreater(len(windows), 1)
        col = nmpc.SOLVE_STATS.index
        sim = Simulator(dut, ctx)
        failed, statuses = [], []
        for k in range(100):
            sim.AdvanceTo(0.01 * k + 0.005)  # the update at 0.01 k is done
            stats = dut.GetOutputPort("solve_stats").Eval(ctx)
            self.assertTrue(np.all(np.isfinite(dut.GetOutputPort("u_r").Eval(ctx))))
            failed.append(stats[col("success")] == 0.0)
            statuses.append(stats[col("status")])
        expected = [schedule.active(0.01 * k) for k in range(100)]
        self.assertEqual(failed, expected)
        self.assertIn(nmpc.STATUS_SHIFTED, statuses)
        # Seed 2 has a burst of 6 updates (0.73-0.78 s): past max_failures.
        longest = max(sum(a <= 0.01 * k < b for k in range(100)) for a, b in windows)
        self.assertGreaterEqual(longest, cfg.max_failures)
        self.assertIn(nmpc.STATUS_HOVER, statuses)

    def test_infeasible_linearization_is_relaxed_not_failed(self):
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig()
        ev = ocp.OcpEvaluator(params, cfg, ALPHA_H, ALPHA_V, side="right")
        # Facing away from the person: the FoV cannot be met within one step.
        x0 = initial_state(params, TARGET, yaw_offset=np.pi)
        p = ocp.OcpParameters(x0, np.zeros(4), hover_reference(20), Phase.APPROACH)
        r = rti.RtiSolver(ev).solve(p, *ev.hover_guess(x0, np.zeros(4)))
        self.assertTrue(r.success)
        self.assertTrue(r.relaxed)
        self.assertTrue(np.all(np.isfinite(r.U)))



def same_run_in_the_worker(test, **config):
    """The closed loop with the work ahead in the worker process, against it
    in this process: the same log, bit for bit (the solve times aside),
    also when the worker dies halfway (then this process solves, and says
    so)."""
    x0 = initial_state(load_robot("quadrotor").params(), [1.5, 0.3, -0.2], np.radians(10))
    logs = []
    for where in ("main", "worker"):
        cfg = weights.NmpcConfig(solver_process=where, **config)
        loop = ClosedLoop(x0, np.array([0.2, 0.0, 0.0, 0.0]),
                          hover_reference(20, [1.0, 0.0, -0.2]), config=cfg)
        try:
            loop.dut.start()
            test.assertEqual(loop.dut.solver_process, where)
            loop.run(0.5)
            if where == "worker":
                worker = loop.dut._worker
                test.assertGreater(worker.answered, 10)  # the worker solved
                with test.assertLogs("handover.workers", "ERROR") as said:
                    worker._process.kill()
                    loop.run(1.0)
                test.assertIn("computing in this process", said.output[0])
                test.assertEqual(loop.dut.solver_process, "main")
            logs.append(loop.run(1.0))
        finally:
            loop.dut.close()
    stats = [nmpc.SOLVE_STATS.index(c) for c in ("solve_time", "cpu_time")]
    for key in logs[0]:
        a, b = logs[0][key], logs[1][key]
        if key == "stats":
            a, b = np.delete(a, stats, axis=1), np.delete(b, stats, axis=1)
        np.testing.assert_array_equal(a, b, key)
    test.assertTrue(np.all(logs[0]["stats"][:, nmpc.SOLVE_STATS.index("status")]
                           == nmpc.STATUS_SOLVED))


class TestComputeAhead(unittest.TestCase):
    def test_applies_the_solve_asked_for_at_the_last_update(self):
        # Two updates of an NMPC that solves one period ahead, against one
        # that does not: the first update solves for itself and asks for the
        # next one's solve, from the state moved one period under the command
        # it applies; the second applies that solve (held within the rotor
        # limits now), which equals, bit for bit, the other NMPC's fed the
        # predicted state.
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(compute_ahead=True)
        dut = nmpc.Nmpc(params, cfg, alpha_h=ALPHA_H, alpha_v=ALPHA_V, side="right")
        x0, ctx = hovering_inputs(dut, params)
        x0 = x0.copy()
        x0[13:17] *= 1.02  # off hover: the prediction moves
        dut.GetInputPort("x_r").FixValue(ctx, x0[:-4])
        u = dut.GetOutputPort("u_r")
        # The periodic update's callback, called as the Simulator would.
        state = dut.AllocateDiscreteVariables()
        dut._update_ahead(ctx, state)
        ctx.SetDiscreteState(state)
        first = u.Eval(ctx).copy()
        # The request: the state the first update predicts for the second.
        x1 = ot.rk4_step(x0, first, np.zeros(4), cfg.control_period,
                         dut.evaluator.params, True, False)
        request = ctx.get_discrete_state(dut._request_index).value()
        self.assertEqual(request[0], nmpc.REQUEST_STORED)
        h = len(plan_solver.REQUEST)
        np.testing.assert_array_equal(request[h:h + len(x1)], x1)
        ref = nmpc.Nmpc(params, dataclasses.replace(cfg, compute_ahead=False),
                        alpha_h=ALPHA_H, alpha_v=ALPHA_V, side="right")
        _, ref_ctx = hovering_inputs(ref, params)
        ref.GetInputPort("x_r").FixValue(ref_ctx, x1[:-4])
        ref.GetInputPort("x_h").FixValue(ref_ctx, x1[-4:])
        for index in (dut._X_index, dut._U_index, dut._mode_index):
            ref_ctx.get_mutable_discrete_state(index).SetFromVector(
                ctx.get_discrete_state(index).value())
        ctx.SetTime(cfg.control_period)
        ref_ctx.SetTime(cfg.control_period)
        ref_state = ref.AllocateDiscreteVariables()
        ref._update(ref_ctx, ref_state)
        dut._update_ahead(ctx, state)
        ctx.SetDiscreteState(state)
        ref_ctx.SetDiscreteState(ref_state)
        for port in ("predicted_trajectory", "predicted_inputs"):
            np.testing.assert_array_equal(dut.GetOutputPort(port).Eval(ctx),
                                          ref.GetOutputPort(port).Eval(ref_ctx))
        U0 = ref.GetOutputPort("predicted_inputs").Eval(ref_ctx)[:params.n]
        np.testing.assert_array_equal(u.Eval(ctx), dut._within_rotor_limits(
            dut.evaluator, U0, x0[:-4]))
        self.assertFalse(np.array_equal(u.Eval(ctx), first))

    def test_the_worker_gives_the_same_run_and_a_dead_worker_is_replaced(self):
        same_run_in_the_worker(self, compute_ahead=True)

    def test_off_by_default_and_validated(self):
        self.assertFalse(weights.NmpcConfig().compute_ahead)
        self.assertEqual(weights.NmpcConfig().solver_process, "auto")
        # "auto" undecided by a scenario: the whole step in this process.
        dut = nmpc.Nmpc(load_robot("quadrotor").params(), weights.NmpcConfig(),
                        alpha_h=ALPHA_H, alpha_v=ALPHA_V, side="right")
        self.assertIsNone(dut._request_index)
        self.assertEqual((dut.solver_process, dut.rti_preparation), ("main", "at_update"))
        with self.assertRaisesRegex(Exception, "compute_ahead"):
            weights.NmpcConfig(compute_ahead="yes").validate()
        with self.assertRaisesRegex(Exception, "solver_process.*'gpu'"):
            weights.NmpcConfig(compute_ahead=True, solver_process="gpu").validate()
        with self.assertRaisesRegex(Exception, "solver_process.*compute_ahead"):
            weights.NmpcConfig(solver_process="worker", rti_preparation="at_update").validate()
        with self.assertRaisesRegex(Exception, "solver_process.*compute_ahead"):
            weights.NmpcConfig(solver_process="worker", solver="ipopt").validate()



class TestRtiSplit(unittest.TestCase):
    """`rti_preparation: ahead`: the RTI's preparation one period ahead, its
    feedback at the update."""

    def test_the_update_feeds_back_the_preparation_of_the_last(self):
        # Two updates: the first solves whole (nothing prepared yet) and asks
        # for the preparation around the state it predicts for the second;
        # the second applies that preparation's feedback at its own inputs,
        # bit for bit what the RTI gives for them, which is near, and not,
        # the whole step at those inputs.
        params = load_robot("quadrotor").params()
        cfg = weights.NmpcConfig(rti_preparation="ahead")
        dut = nmpc.Nmpc(params, cfg, alpha_h=ALPHA_H, alpha_v=ALPHA_V, side="right")
        x0, ctx = hovering_inputs(dut, params)
        x0 = x0.copy()
        x0[13:17] *= 1.02  # off hover: the plan moves
        dut.GetInputPort("x_r").FixValue(ctx, x0[:-4])
        state = dut.AllocateDiscreteVariables()
        dut._update_split(ctx, state)
        ctx.SetDiscreteState(state)
        first = dut.GetOutputPort("u_r").Eval(ctx).copy()
        request = ctx.get_discrete_state(dut._request_index).value()
        self.assertEqual(request[0], nmpc.REQUEST_STORED)
        X1 = dut.GetOutputPort("predicted_trajectory").Eval(ctx).reshape(21, -1)
        U1 = dut.GetOutputPort("predicted_inputs").Eval(ctx).reshape(20, -1)
        # The second sample: the robot a little off the prediction.
        x1 = ot.rk4_step(x0, first, np.zeros(4), cfg.control_period, dut.evaluator.params,
                         True, False)
        measured = x1.copy()
        measured[7:10] += [0.01, -0.02, 0.005]
        dut.GetInputPort("x_r").FixValue(ctx, measured[:-4])
        dut.GetInputPort("x_h").FixValue(ctx, measured[-4:])
        ctx.SetTime(cfg.control_period)
        dut._update_split(ctx, state)
        ctx.SetDiscreteState(state)
        # By hand: prepare at the prediction, feed back the measurement.
        solver = rti.RtiSolver(dut.evaluator)
        reference = hover_reference(20)
        X_g, U_g = ocp.shift_plan_by(X1, U1, cfg.control_period / cfg.step)
        qp = solver.prepare(ocp.OcpParameters(x1, np.zeros(4), reference, Phase.APPROACH),
                            X_g, U_g)
        p = ocp.OcpParameters(measured, np.zeros(4), reference, Phase.APPROACH)
        split = solver.feedback(qp, p)
        np.testing.assert_array_equal(
            dut.GetOutputPort("predicted_inputs").Eval(ctx), split.U.reshape(-1))
        whole = solver.solve(p, X_g, U_g)
        self.assertFalse(np.array_equal(split.U, whole.U))
        np.testing.assert_allclose(split.U, whole.U, atol=0.05 * np.abs(whole.U).max())

    def test_the_worker_gives_the_same_run_and_a_dead_worker_is_replaced(self):
        same_run_in_the_worker(self, rti_preparation="ahead")

    def test_validated(self):
        self.assertEqual(weights.NmpcConfig().rti_preparation, "auto")
        weights.NmpcConfig(rti_preparation="ahead", solver_process="worker").validate()
        for bad, said in (({"rti_preparation": "soon"}, "rti_preparation.*'soon'"),
                          ({"rti_preparation": "ahead", "compute_ahead": True},
                           "rti_preparation.*compute_ahead"),
                          ({"rti_preparation": "ahead", "solver": "ipopt"},
                           "rti_preparation.*'rti'")):
            with self.assertRaisesRegex(Exception, said):
                weights.NmpcConfig(**bad).validate()

    def test_auto_places_the_split_in_a_worker_only_where_a_core_is_free(self):
        for given, free_core, expected in (
                ({}, True, ("worker", "ahead")),
                ({}, False, ("main", "at_update")),
                ({"compute_ahead": True}, True, ("worker", "at_update")),
                ({"compute_ahead": True}, False, ("main", "at_update")),
                ({"solver": "ipopt"}, True, ("main", "at_update")),
                ({"solver_process": "main"}, True, ("main", "at_update")),
                ({"rti_preparation": "at_update"}, True, ("main", "at_update")),
                ({"rti_preparation": "ahead"}, False, ("main", "ahead")),
                ({"solver_process": "worker"}, False, ("worker", "ahead")),
                ({"solver_process": "worker", "rti_preparation": "ahead"}, True,
                 ("worker", "ahead"))):
            with self.subTest(given=given, free_core=free_core):
                cfg = weights.NmpcConfig(**given)
                cfg.validate()
                placed = cfg.placed(free_core)
                placed.validate()
                self.assertEqual((placed.solver_process, placed.rti_preparation), expected)
                self.assertEqual(dataclasses.replace(placed, solver_process="x",
                                                     rti_preparation="y"),
                                 dataclasses.replace(cfg, solver_process="x",
                                                     rti_preparation="y"))
                self.assertEqual(placed.placed(not free_core), placed)  # decided once


if __name__ == "__main__":
    unittest.main()
