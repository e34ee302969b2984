"""Every tutorial runs, in short mode, as a plain script, and writes its outputs.

Each tutorial is run as a subprocess (`python tutorials/0N_*.py`, as a
newcomer would) with HANDOVER_TUTORIAL_SHORT=1 (short simulated durations,
coarse grids) and HANDOVER_TUTORIAL_OUT pointing into a temporary folder.
"""

import json
import os
import subprocess
import sys
import tempfile
import unittest
from pathlib import Path

import numpy as np
import pytest

from handover.apps.campaign import report
from handover.sim.replay_html import recorded_tracks
from handover.utils import models_dir

ROOT = models_dir().parent
TUTORIALS = ROOT / "tutorials"

# Tutorial -> the files (relative to its output folder) it must write.
EXPECTED = {
    "01_gtmr_plant": ["replay.html", "thrusts.png", "summary.json"],
    "02_human_arm": ["torque_map.png"],
    "03_camera_aruco": ["camera_frame.png"],
    "04_one_nmpc_solve": ["predicted_path.png", "weights_compared.png"],
    "05_closed_loop_approach": ["topview.png", "tracking.png", "prediction/log.npz",
                                "no_prediction/log.npz", "prediction/metrics.json"],
    "06_whole_handover": ["replay.html", "metrics.json", "log.npz", "log_fields.png",
                          "figures/fig4_topview.png"],
    "07_your_own_diagram": ["human_script.png", "my_approach.png", "my_approach.dot"],
    "08_campaign": ["randomization.png", "paired.png", "campaign/campaign.csv",
                    "campaign/report.html"],
}
TIMEOUT_S = 400  # per tutorial, on a loaded machine


@pytest.mark.slow
class TestTutorials(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        cls.tmp = tempfile.TemporaryDirectory()
        cls.out = Path(cls.tmp.name)

    @classmethod
    def tearDownClass(cls):
        cls.tmp.cleanup()

    def run_tutorial(self, name: str) -> Path:
        """Runs tutorials/<name>.py in short mode; returns its output folder."""
        env = dict(os.environ, HANDOVER_TUTORIAL_SHORT="1",
                   HANDOVER_TUTORIAL_OUT=str(self.out), MPLBACKEND="Agg")
        proc = subprocess.run([sys.executable, str(TUTORIALS / f"{name}.py")], cwd=ROOT,
                              env=env, capture_output=True, text=True, timeout=TIMEOUT_S)
        self.assertEqual(proc.returncode, 0,
                         f"{name} failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
        folder = self.out / name
        for relative in EXPECTED[name]:
            path = folder / relative
            self.assertTrue(path.is_file(), f"{name} did not write {relative}")
            self.assertGreater(path.stat().st_size, 100, f"{name}: {relative} is empty")
        return folder

    def test_every_tutorial_is_tested_and_in_percent_format(self):
        found = sorted(p.stem for p in TUTORIALS.glob("[0-9][0-9]_*.py"))
        self.assertEqual(found, sorted(EXPECTED))
        for name in found:
            text = (TUTORIALS / f"{name}.py").read_text()
            self.assertGreaterEqual(text.count("\n# %% [markdown]"), 2, name)
            self.assertGreaterEqual(text.count("\n# %%\n"), 2, name)
            self.assertNotIn("sys.path", text, name)

    def test_01_gtmr_plant(self):
        folder = self.run_tutorial("01_gtmr_plant")
        summary = json.loads((folder / "summary.json").read_text())
        self.assertEqual(summary["simulated_time_s"], 2.0)  # the short run
        tracks = recorded_tracks((folder / "replay.html").read_text())
        self.assertTrue(any(p.endswith("quadrotor/body") for p in tracks.tracks))

    def test_02_human_arm(self):
        self.run_tutorial("02_human_arm")

    def test_03_camera_aruco(self):
        self.run_tutorial("03_camera_aruco")

    def test_04_one_nmpc_solve(self):
        self.run_tutorial("04_one_nmpc_solve")

    def test_05_closed_loop_approach(self):
        folder = self.run_tutorial("05_closed_loop_approach")
        for run in ("prediction", "no_prediction"):
            log = np.load(folder / run / "log.npz")
            self.assertAlmostEqual(float(log["t"][-1]), 0.3, places=6)
            self.assertTrue(np.all(np.isfinite(log["u_r"])))

    def test_06_whole_handover(self):
        folder = self.run_tutorial("06_whole_handover")
        metrics = json.loads((folder / "metrics.json").read_text())
        self.assertAlmostEqual(metrics["sim_time_s"], 0.3, places=6)
        tracks = recorded_tracks((folder / "replay.html").read_text())
        self.assertTrue(any(p.endswith("quadrotor/body") for p in tracks.tracks))

    def test_07_your_own_diagram(self):
        folder = self.run_tutorial("07_your_own_diagram")
        dot = (folder / "my_approach.dot").read_text()
        self.assertIn("planar_distance", dot)  # the new system is wired in

    def test_08_campaign(self):
        folder = self.run_tutorial("08_campaign")
        rows = report.load_table(folder / "campaign" / "campaign.csv")
        # 2 seeds x (baseline, no_prediction), all run by the pool from a script
        # without a __main__ guard
        self.assertEqual(sorted((r["variant"], r["seed"]) for r in rows),
                         [("baseline", 0), ("baseline", 1),
                          ("no_prediction", 0), ("no_prediction", 1)])
        self.assertTrue(all(r["status"] == "ok" for r in rows), rows)
        self.assertTrue(all(r["predict_human_motion"] == (r["variant"] == "baseline")
                            for r in rows))


if __name__ == "__main__":
    unittest.main()
