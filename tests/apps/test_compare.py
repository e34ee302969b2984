"""`handover compare`: two run folders overlaid in one top view, metrics side by side."""

import contextlib
import io
import json
import re
import tempfile
import unittest
from pathlib import Path

import matplotlib.image
import numpy as np

from handover.frames import YM_P, YM_SIZE
from handover.apps import compare
from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.__main__ import main as handover_main
from handover.robot.model import hover_state
from handover.sim.metrics import RunConstants, compute_metrics, derived_series

from handover.phases import Phase
from handover.robot.config import load_robot

GUARD = 0.6  # d_g [m]
REFERENCE_OFFSET_APPROACH = 0.05  # run A: the reference beside the robot in APPROACH [m]
HORIZON_NODES = 4  # N + 1 nodes of the logged reference


def write_run(folder: Path, radius: float, reference_offset: float):
    """A run folder as `handover run` writes it (log.npz, metrics.json), with
    the project's metrics helpers: the robot flies half round a still person at
    `radius`, APPROACH then REACH; in APPROACH the planner's reference is
    `reference_offset` beside it (+y_W), in REACH 1 m off (not counted)."""
    params = load_robot("quadrotor").params()
    ctx = RunConstants(params=params, alpha_h=np.radians(77.0), alpha_v=np.radians(60.0),
                       receiving=human_arm.receiving_arm(human_arm.HumanBodyConfig(), "right"),
                       guard_distance=GUARD, ergonomics=human_ergonomics.ErgonomicsConfig())
    t = np.linspace(0.0, 4.0, 401)
    theta = np.pi - np.pi * t / 4.0
    x_h = np.tile([0.0, 0.0, 1.4, 0.0], (len(t), 1))
    x_r = np.stack([hover_state(params, p_WB=(radius * np.cos(a), radius * np.sin(a), 1.2),
                                yaw=a + np.pi) for a in theta])
    phase = np.where(t < 3.0, Phase.APPROACH, Phase.REACH).astype(float)[:, None]
    # The person faces +x_W at the origin: F_Ht is W shifted up by 1.4 m.
    offset = np.where(t < 3.0, reference_offset, 1.0)
    reference = np.zeros((len(t), HORIZON_NODES * YM_SIZE))
    reference[:, YM_P] = x_r[:, :3] - x_h[:, :3] + offset[:, None] * [0.0, 1.0, 0.0]
    raw = {"t": t, "x_r_true": x_r, "x_r_est": x_r, "x_h_true": x_h, "x_h_est": x_h,
           "u_r": np.zeros((len(t), params.n)), "grasped": (t > 3.5).astype(float)[:, None],
           "object_pose": np.zeros((len(t), 7)), "phase": phase, "reference": reference}
    log = derived_series(raw, ctx)
    folder.mkdir(parents=True)
    np.savez_compressed(folder / "log.npz", **log)
    metrics = compute_metrics(log, ctx, wall_time=1.0)
    (folder / "metrics.json").write_text(json.dumps(metrics))
    return metrics


def run_cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = handover_main(["compare", *map(str, argv)])
    return rc, out.getvalue(), err.getvalue()


class TestCompare(unittest.TestCase):
    def setUp(self):
        self.tmp = tempfile.TemporaryDirectory()
        self.root = Path(self.tmp.name)
        self.dir_a, self.dir_b = self.root / "with_prediction", self.root / "without"
        self.metrics_a = write_run(self.dir_a, radius=1.2,
                                   reference_offset=REFERENCE_OFFSET_APPROACH)
        self.metrics_b = write_run(self.dir_b, radius=0.5, reference_offset=0.2)

    def tearDown(self):
        self.tmp.cleanup()

    def test_png_written_and_table_names_both(self):
        rc, out, _ = run_cli(self.dir_a, self.dir_b, "--labels", "prediction", "u_h=0")
        self.assertEqual(rc, 0)
        dut = self.dir_a / "figures" / "fig4_compare.png"
        self.assertTrue(dut.is_file())
        image = matplotlib.image.imread(dut)
        self.assertGreater(image.shape[0], 100)
        self.assertGreater(float(image[..., :3].std()), 0.05)
        header = out.splitlines()[0]
        self.assertIn("prediction", header)
        self.assertIn("u_h=0", header)
        cells = [re.split(r"\s{2,}", line.strip()) for line in out.splitlines()[2:]
                 if not line.startswith("wrote")]
        rows = {c[0]: c[1:] for c in cells}
        # The values are the runs' own metrics.json ...
        self.assertEqual(rows["min planar distance [m]"],
                         [f"{self.metrics_a['min_planar_distance_m']:.3f}",
                          f"{self.metrics_b['min_planar_distance_m']:.3f}"])
        # ... B flew inside the guard circle (0.5 m < 0.6 m), A did not.
        self.assertEqual(rows["guard kept"], ["yes", "NO"])
        # The reference was 0.05 m and 0.2 m beside the robot in APPROACH.
        self.assertEqual(rows["RMSE robot to reference, APPROACH [m]"], ["0.050", "0.200"])

    def test_out_file_and_default_labels(self):
        target = self.root / "elsewhere" / "both.png"
        rc, out, _ = run_cli(self.dir_a, self.dir_b, "--out", target)
        self.assertEqual(rc, 0)
        self.assertTrue(target.is_file())
        self.assertFalse((self.dir_a / "figures" / "fig4_compare.png").exists())
        self.assertIn("with_prediction", out.splitlines()[0])
        self.assertIn("without", out.splitlines()[0])

    def test_missing_log_names_the_path(self):
        (self.dir_b / "log.npz").unlink()
        rc, _, err = run_cli(self.dir_a, self.dir_b)
        self.assertEqual(rc, 2)
        self.assertIn(str(self.dir_b / "log.npz"), err)
        with self.assertRaisesRegex(FileNotFoundError, "no_such_run"):
            compare.load_run(self.root / "no_such_run")

    def test_without_metrics_json_the_log_gives_the_same_numbers(self):
        (self.dir_b / "metrics.json").unlink()
        dut = compare.key_metrics(compare.load_run(self.dir_b))
        for key in ("success", "min_planar_distance_m", "fov_fraction"):
            self.assertEqual(dut[key], self.metrics_b[key], key)
        self.assertIsNone(dut["guard_distance_m"])

    def test_rmse_needs_an_approach_reference(self):
        log = dict(compare.load_run(self.dir_a).log)
        self.assertAlmostEqual(compare.rmse_to_reference(log), REFERENCE_OFFSET_APPROACH,
                               places=9)
        log["phase"] = np.full_like(log["phase"], float(Phase.REACH))
        self.assertIsNone(compare.rmse_to_reference(log))
        del log["p_W_reference"]
        self.assertIsNone(compare.rmse_to_reference(log))

    def test_same_person_is_drawn_once(self):
        a, b = compare.load_run(self.dir_a), compare.load_run(self.dir_b)
        self.assertTrue(compare.same_person(a.log, b.log))
        moved = dict(b.log, x_h_true=b.log["x_h_true"] + [0.5, 0.0, 0.0, 0.0])
        self.assertFalse(compare.same_person(a.log, moved))


if __name__ == "__main__":
    unittest.main()
