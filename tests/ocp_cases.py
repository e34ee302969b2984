"""Shared cases of the OCP tests (tests/control): a person standing at the
origin and a robot hovering in front of them."""

import numpy as np

from handover.robot.model import hover_state
from handover.task.motion_plan import motion_reference

ALPHA_H = np.radians(80.0)
ALPHA_V = np.radians(60.0)
SHOULDER_HEIGHT = 1.43  # m, the trunk frame's height in these tests
TARGET = np.array([1.3, 0.0, -0.3])  # Ht_p_B of the hover reference [m]




def hover_reference(N, p_HtB=TARGET):
    p = np.tile(p_HtB, (N + 1, 1))
    return motion_reference(p, np.zeros_like(p))


def initial_state(params, p_HtB, yaw_offset=0.0, x_h=(0.0, 0.0, SHOULDER_HEIGHT, 0.0)):
    """x = [x_r, x_h] with the robot hovering at p_HtB (trunk frame) facing the
    person, its yaw perturbed by yaw_offset."""
    x_h = np.asarray(x_h, dtype=float)
    R = np.array([[np.cos(x_h[3]), -np.sin(x_h[3]), 0], [np.sin(x_h[3]), np.cos(x_h[3]), 0],
                  [0, 0, 1]])
    p_WB = x_h[:3] + R @ np.asarray(p_HtB)
    yaw = x_h[3] + np.arctan2(-p_HtB[1], -p_HtB[0]) + yaw_offset
    return np.concatenate([hover_state(params, p_WB=p_WB, yaw=yaw), x_h])
