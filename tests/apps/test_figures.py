import tempfile
import unittest
from pathlib import Path

import matplotlib.image
import numpy as np

from handover.apps import figures
from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.robot.model import hover_state
from handover.sim.metrics import RunConstants, derived_series
from handover.phases import Phase
from handover.robot.config import load_robot


def _log():
    """A robot flying round a still person, phases in order."""
    params = load_robot("quadrotor").params()
    t = np.linspace(0.0, 4.0, 401)
    theta = np.pi - np.pi * t / 4.0
    x_h = np.array([0.0, 0.0, 1.4, 0.0])
    x_r = np.stack([hover_state(params, p_WB=(1.2 * np.cos(a), 1.2 * np.sin(a), 1.2),
                                yaw=a + np.pi) for a in theta])
    phase = np.select([t < 2, t < 3, t < 3.5], [Phase.APPROACH, Phase.REACH, Phase.WAIT],
                      Phase.TRANSFER).astype(float)[:, None]
    return params, {
        "t": t, "x_r_true": x_r, "x_r_est": x_r, "x_h_true": np.tile(x_h, (len(t), 1)),
        "x_h_est": np.tile(x_h, (len(t), 1)) + 0.01, "u_r": np.zeros((len(t), 4)),
        "grasped": np.zeros((len(t), 1)), "object_pose": np.zeros((len(t), 7)),
        "phase": phase, "p_W_reference": x_r[:, :3] + 0.05,
    }


class TestFigures(unittest.TestCase):
    def test_every_figure_is_a_picture(self):
        params, raw = _log()
        body = human_arm.HumanBodyConfig()
        ctx = RunConstants(params=params, alpha_h=1.3, alpha_v=1.0,
                           receiving=human_arm.receiving_arm(body, "right"),
                           guard_distance=0.6, ergonomics=human_ergonomics.ErgonomicsConfig())
        log = derived_series(raw, ctx)
        with tempfile.TemporaryDirectory() as d:
            d = Path(d)
            paths = [
                figures.fig3_camera(np.zeros((48, 64, 3), np.uint8), d / "fig3.png"),
                figures.fig4_topview([(log, "a"), (log, "b")], d / "fig4.png"),
                figures.fig5_human_estimate(log, d / "fig5.png"),
                figures.fig6_torque_map(log, body, params.object_mass, d / "fig6.png",
                                        optimum=([0.5, -0.25, 0.0], 12.0)),
                figures.fig7_visibility(log, d / "fig7.png"),
            ]
            for p in paths:
                image = matplotlib.image.imread(p)
                self.assertGreater(image.shape[0], 100, p)
                # Not a blank page: the picture varies.
                self.assertGreater(float(image[..., :3].std()), 0.05, p)
