import copy
import dataclasses
import unittest

from handover.config import ConfigError, load_config
from handover.task.phase_logic import Observation, PhaseLogic, PhaseState, SupervisorConfig
from handover.phases import Phase

DT = 0.02


def _far(t):
    return Observation(t=t, distance_to_approach_point=3.0, relative_speed=0.6,
                       human_speed=0.0, time_since_seen=0.0,
                       object_in_workspace=False, grasped=False)


class TestPhaseState(unittest.TestCase):
    def test_a_copy_is_equal_and_independent(self):
        """Drake copies the state at each update (deepcopy): the copy must not
        share the history it appends to."""
        s = PhaseState(phase=Phase.REACH, entered_at=2.0, history=[(2.0, Phase.APPROACH,
                                                                    Phase.REACH)])
        c = copy.deepcopy(s)
        self.assertEqual(c, s)
        c.history.append((3.0, Phase.REACH, Phase.WAIT))
        c.phase = Phase.WAIT
        self.assertEqual(len(s.history), 1)
        self.assertEqual(s.phase, Phase.REACH)


class TestPhaseLogic(unittest.TestCase):
    def setUp(self):
        self.config = SupervisorConfig()
        self.dut = PhaseLogic(self.config)

    def run_until(self, s, t0, duration, make_obs):
        t = t0
        while t < t0 + duration - 1e-9:
            self.dut.step(s, make_obs(t))
            t += DT
        return t

    def test_nominal_sequence(self):
        s = PhaseState()
        t = self.run_until(s, 0.0, 2.0, _far)
        self.assertEqual(s.phase, Phase.APPROACH)
        in_front = lambda t: dataclasses.replace(
            _far(t), distance_to_approach_point=0.1, relative_speed=0.05)
        t = self.run_until(s, t, 1.0, in_front)
        self.assertEqual(s.phase, Phase.REACH)
        in_ws = lambda t: dataclasses.replace(in_front(t), object_in_workspace=True)
        t = self.run_until(s, t, 1.0, in_ws)
        self.assertEqual(s.phase, Phase.WAIT)
        t = self.run_until(s, t, 2.0, in_ws)
        self.assertEqual(s.phase, Phase.TRANSFER)
        grasped = lambda t: dataclasses.replace(in_ws(t), grasped=True)
        t = self.run_until(s, t, 1.0, grasped)
        self.assertEqual(s.phase, Phase.RETREAT)
        self.run_until(s, t, 0.1, lambda t: dataclasses.replace(grasped(t),
                                                                retreat_done=True))
        self.assertTrue(s.done)
        self.assertEqual([h[2] for h in s.history],
                         [Phase.REACH, Phase.WAIT, Phase.TRANSFER, Phase.RETREAT])

    def test_no_chatter_on_the_boundary(self):
        s = PhaseState()
        # The distance dithers across the REACH entry threshold every step.
        d_in, d_out = 0.9 * self.config.reach_enter_distance, \
            1.1 * self.config.reach_enter_distance
        obs = lambda t: dataclasses.replace(
            _far(t), distance_to_approach_point=d_in if round(t / DT) % 2 else d_out,
            relative_speed=0.0)
        self.run_until(s, 0.0, 5.0, obs)
        self.assertEqual(s.phase, Phase.APPROACH)
        self.assertEqual(s.history, [])
        # Once in REACH, a distance between the entry and exit thresholds stays.
        s = PhaseState(phase=Phase.REACH)
        mid = 0.5 * (self.config.reach_enter_distance + self.config.reach_exit_distance)
        self.run_until(s, 0.0, 5.0, lambda t: dataclasses.replace(
            _far(t), distance_to_approach_point=mid, relative_speed=0.0))
        self.assertEqual(s.phase, Phase.REACH)

    def test_walk_away_during_wait(self):
        s = PhaseState(phase=Phase.WAIT)
        walking = lambda t: dataclasses.replace(
            _far(t), distance_to_approach_point=0.1, human_speed=0.8,
            object_in_workspace=True)
        self.run_until(s, 0.0, 0.3, walking)
        self.assertEqual(s.phase, Phase.WAIT)  # dwell not yet over
        self.run_until(s, 0.3, 0.5, walking)
        self.assertEqual(s.phase, Phase.APPROACH)

    def test_lost_person_searches_then_returns(self):
        s = PhaseState(phase=Phase.REACH)
        lost = lambda t: dataclasses.replace(
            _far(t), distance_to_approach_point=0.1, time_since_seen=t)
        t = self.run_until(s, 0.0, self.config.lost_timeout + 0.1, lost)
        self.assertEqual(s.phase, Phase.SEARCH)
        self.run_until(s, t, 1.0, lambda t: _far(t))
        self.assertEqual(s.phase, Phase.APPROACH)

    def test_a_person_lost_during_the_retreat_is_searched_for(self):
        """RETREAT's plan is relative to a stale estimate once the person is
        lost: the robot searches, then retreats again, and the run is done
        only after a retreat that sees them."""
        s = PhaseState(phase=Phase.TRANSFER)
        grasped = lambda t: dataclasses.replace(_far(t), grasped=True)
        t = self.run_until(s, 0.0, self.config.release_hold + 2 * DT, grasped)
        self.assertEqual(s.phase, Phase.RETREAT)
        t_lost = t
        lost = lambda t: dataclasses.replace(grasped(t), time_since_seen=t - t_lost)
        t = self.run_until(s, t, self.config.lost_timeout + 0.1, lost)
        self.assertEqual(s.phase, Phase.SEARCH)
        self.assertFalse(s.done)
        # Not done while searching, even where a retreat would be.
        t = self.run_until(s, t, 0.5, lambda t: dataclasses.replace(lost(t), retreat_done=True))
        self.assertFalse(s.done)
        t = self.run_until(s, t, 1.0, grasped)
        self.assertEqual(s.phase, Phase.RETREAT)  # not APPROACH: the tool is handed over
        self.run_until(s, t, 0.1, lambda t: dataclasses.replace(grasped(t), retreat_done=True))
        self.assertTrue(s.done)
        self.assertEqual([h[2] for h in s.history],
                         [Phase.RETREAT, Phase.SEARCH, Phase.RETREAT])

    def test_reach_timeout_replans(self):
        s = PhaseState(phase=Phase.REACH)
        self.run_until(s, 0.0, self.config.reach_timeout + 1.0, lambda t: dataclasses.replace(
            _far(t), distance_to_approach_point=0.1, relative_speed=0.0))
        self.assertEqual(s.phase, Phase.APPROACH)

    def test_stalled_reach_accepts_an_object_near_the_workspace(self):
        # A short, heavy person: the NMPC's optimum settles just out of reach.
        c = self.config
        near = lambda t: dataclasses.replace(
            _far(t), distance_to_approach_point=0.1, relative_speed=0.02,
            object_near_workspace=True)
        s = PhaseState(phase=Phase.REACH)
        t = self.run_until(s, 0.0, c.reach_stall_time, near)
        self.assertEqual(s.phase, Phase.REACH)  # not before the stall time ...
        t = self.run_until(s, t, c.dwell_time + 4 * DT, near)
        self.assertEqual(s.phase, Phase.WAIT)  # ... then after the dwell
        self.assertTrue(s.leaning)
        self.assertGreater(s.history[-1][0], c.reach_stall_time + c.dwell_time - 1e-9)
        # That WAIT stays while the object stays near, and goes on to TRANSFER.
        t = self.run_until(s, t, c.wait_before_transfer + c.dwell_time + 4 * DT, near)
        self.assertEqual(s.phase, Phase.TRANSFER)
        # Farther than the stall tolerance, REACH runs to its timeout.
        s = PhaseState(phase=Phase.REACH)
        self.run_until(s, 0.0, c.reach_timeout + 1.0, lambda t: dataclasses.replace(
            near(t), object_near_workspace=False))
        self.assertEqual([h[2] for h in s.history], [Phase.APPROACH])
        # A WAIT entered the stalled way goes back to REACH once the object is
        # no longer near.
        s = PhaseState(phase=Phase.REACH)
        t = self.run_until(s, 0.0, c.reach_stall_time + c.dwell_time + 4 * DT, near)
        self.assertEqual(s.phase, Phase.WAIT)
        self.run_until(s, t, c.dwell_time + 4 * DT, lambda t: dataclasses.replace(
            near(t), object_near_workspace=False))
        self.assertEqual(s.phase, Phase.REACH)
        self.assertFalse(s.leaning)

    def test_a_wait_entered_in_the_workspace_keeps_the_strict_rule(self):
        # Entered the normal way, WAIT leaves when the object leaves the
        # workspace, even while it stays near it (the rule is only for stalls).
        s = PhaseState(phase=Phase.REACH)
        inside = lambda t: dataclasses.replace(
            _far(t), distance_to_approach_point=0.1, relative_speed=0.02,
            object_in_workspace=True, object_near_workspace=True)
        t = self.run_until(s, 0.0, 1.0, inside)
        self.assertEqual(s.phase, Phase.WAIT)
        self.assertFalse(s.leaning)
        self.run_until(s, t, 0.8, lambda t: dataclasses.replace(
            inside(t), object_in_workspace=False))
        self.assertEqual(s.phase, Phase.REACH)

    def test_bad_config(self):
        with self.assertRaisesRegex(ConfigError, "reach_stall_time = 30.0"):
            load_config(SupervisorConfig, data="reach_stall_time: 30.0\n")
        with self.assertRaisesRegex(ConfigError, "reach_stall_tolerance = 0.01"):
            load_config(SupervisorConfig, data="reach_stall_tolerance: 0.01\n")
        with self.assertRaisesRegex(ConfigError, "reach_exit_distance = 0.1"):
            load_config(SupervisorConfig, data="reach_exit_distance: 0.1\n")
        with self.assertRaisesRegex(ConfigError, "dwell_time = 0.0"):
            load_config(SupervisorConfig, data="dwell_time: 0.0\n")
