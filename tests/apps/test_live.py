"""`handover live`: the Diagram in real time, the person on the page's controls.

Each run simulates under a second of the `paper` scenario (the camera renders
and the NMPC solves, so even that takes several seconds on this machine).
"""

import contextlib
import io
import json
import tempfile
import unittest
from pathlib import Path

import numpy as np
import pytest

from handover import cli
from handover.apps import live
from handover.__main__ import main as handover_main
from handover.human.live_input import LiveHumanInput, LiveInputConfig
from handover.sim.replay_html import recorded_tracks
from handover.sim.scenarios import LoadScenario
from handover.utils import diagrams_dir
from interrupts import SigintAt

PAPER = diagrams_dir() / "paper.yaml"
SIGINT_AT = 1.0  # s of simulated time


class TestPace(unittest.TestCase):
    def test_the_pace_in_one_line(self):
        self.assertIn("kept pace", live.pace_message(1.0))
        self.assertIn("kept pace", live.pace_message(0.97))
        behind = live.pace_message(0.25)
        self.assertIn("ran behind the wall clock: real-time factor 0.25", behind)
        self.assertIn("one simulated second took 4.0 s", behind)
        self.assertIn("unknown", live.pace_message(None))


@pytest.mark.slow
class TestLive(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.out = Path(self.tmp.name)

    def tearDown(self):
        self.tmp.cleanup()

    def test_duration_flag_writes_the_replay(self):
        stdout = io.StringIO()
        with contextlib.redirect_stdout(stdout):
            rc = handover_main(["live", "--scenario_file", str(PAPER), "--scenario_name",
                                "paper", "--duration", "0.5", "--quiet",
                                "--out", str(self.out)])
        self.assertEqual(rc, 0)
        self.assertIn("http://localhost:", stdout.getvalue())
        for name in ("replay.html", "log.npz", "metrics.json", "figures/fig4_topview.png"):
            self.assertTrue((self.out / name).is_file(), name)
        m = json.loads((self.out / "metrics.json").read_text())
        self.assertAlmostEqual(m["sim_time_s"], 0.5, places=6)
        # It says whether it kept pace, as its metrics measured.
        self.assertIn(live.pace_message(m["real_time_factor"]), stdout.getvalue())
        # The replay holds the recording: the robot's body moves in it as in the log.
        tracks = recorded_tracks((self.out / "replay.html").read_text())
        body = [p for p in tracks.tracks if p.endswith("quadrotor/body")]
        self.assertEqual(len(body), 1, sorted(tracks.tracks))
        log = np.load(self.out / "log.npz")
        keys = tracks.keys(body[0], "position")
        self.assertGreater(len(keys), 10)  # 30 frames a second over 0.5 s
        frame, value = keys[-1]
        k = int(round(frame / tracks.fps / 0.01))
        np.testing.assert_allclose(value, log["x_r_true"][k, 0:3], atol=0.02)

    def test_page_drives_the_person_and_ctrl_c_saves(self):
        scenario = live.live_scenario(
            LoadScenario(filename=PAPER, scenario_name="paper"), duration=None)
        speed = 0.6  # m/s forward, on the page's slider
        with cli.StopRequest() as stop:
            dut = live.start(scenario, progress=False)
            self.assertIsInstance(dut.handover.system("human_input"), LiveHumanInput)
            self.assertEqual(dut.simulator.get_target_realtime_rate(), 1.0)
            dut.meshcat.SetSliderValue(LiveHumanInput.SLIDERS[0], speed)
            # A real Ctrl-C once 1 s is simulated (the run itself would never
            # end): when it comes depends on the simulated time, not on how
            # fast this machine runs.
            dut = dut._replace(monitor=SigintAt(dut.monitor, SIGINT_AT))
            m = live.finish(dut, self.out, stop)
        self.assertTrue(stop.requested)
        self.assertTrue(m["interrupted"])
        self.assertTrue((self.out / "replay.html").is_file())
        log = np.load(self.out / "log.npz")
        t = log["t"]
        self.assertGreaterEqual(t[-1], SIGINT_AT)
        self.assertLess(t[-1], SIGINT_AT + 0.05)  # it stopped at the next step
        self.assertAlmostEqual(m["sim_time_s"], t[-1], places=9)
        # The person faces +x_W and speeds up to the slider's speed at
        # LiveInputConfig.max_accel (1.5 m/s²), the page read every 20 ms from
        # t = 0 (the sample at t = 0 is logged before that read): 0.03 m/s a
        # read, 0.6 m/s from 0.4 s on; the trunk moves as ∫ u_h.
        config = LiveInputConfig()
        u = log["u_h_true"][:, 0]
        self.assertEqual(u[0], 0.0)
        self.assertTrue(np.all(np.diff(u) >= -1e-12))
        self.assertLessEqual(np.max(np.diff(u)), config.max_accel * config.period + 1e-9)
        late = t > speed / config.max_accel + 0.05
        self.assertGreater(np.count_nonzero(late), 10)
        np.testing.assert_allclose(u[late], speed, atol=1e-9)
        ramp = speed ** 2 / (2 * config.max_accel)  # the distance lost to the ramp
        np.testing.assert_allclose(log["x_h_true"][late, 0] - log["x_h_true"][0, 0],
                                   speed * t[late] - ramp, atol=0.02)


if __name__ == "__main__":
    unittest.main()
