"""The frames and their transforms (handover/frames.py), against Drake's
RigidTransform and hand-computed cases."""

import unittest

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from handover import frames


class TestTrunkFrame(unittest.TestCase):
    def test_trunk_to_world_is_drakes_transform(self):
        rng = np.random.default_rng(3)
        x_h = np.array([[1.0, -2.0, 1.4, 0.7], [-0.3, 0.5, 1.2, -2.9]])
        p_HtP = rng.normal(size=(2, 3))
        p_WP = frames.trunk_to_world(x_h, p_HtP)
        for k in range(2):
            X_WHt = RigidTransform(RotationMatrix.MakeZRotation(x_h[k, 3]), x_h[k, :3])
            np.testing.assert_allclose(p_WP[k], X_WHt @ p_HtP[k], atol=1e-14)
        np.testing.assert_allclose(frames.world_to_trunk(x_h, p_WP), p_HtP, atol=1e-14)

    def test_a_point_ahead_of_a_person_facing_y(self):
        # ψ = 90°: the person faces +y_W, so 1 m ahead (x_Ht) is +1 along y_W.
        x_h = np.array([2.0, 3.0, 1.5, np.pi / 2])
        np.testing.assert_allclose(frames.trunk_to_world(x_h, [1.0, 0.0, 0.0]),
                                   [2.0, 4.0, 1.5], atol=1e-15)


class TestShoulderFrame(unittest.TestCase):
    def test_R_HtHs_axes(self):
        R = frames.R_HtHs
        np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-15)
        np.testing.assert_allclose(np.linalg.det(R), 1.0)
        np.testing.assert_allclose(R[:, 0], [1, 0, 0])  # x_Hs = x_Ht
        np.testing.assert_allclose(R[:, 1], [0, 0, 1])  # y_Hs = z_Ht
        np.testing.assert_allclose(R[:, 2], [0, -1, 0])  # z_Hs = -y_Ht

    def test_shoulders_and_points_in_them(self):
        np.testing.assert_allclose(frames.p_HtHs("left", 0.4), [0, 0.2, 0])
        np.testing.assert_allclose(frames.p_HtHs("right", 0.4), [0, -0.2, 0])
        with self.assertRaisesRegex(ValueError, "side = 'up'"):
            frames.p_HtHs("up", 0.4)
        # 0.5 m ahead and 0.3 m below the right shoulder: x_Hs 0.5, y_Hs −0.3.
        p_HtHs = frames.p_HtHs("right", 0.4)
        np.testing.assert_allclose(
            frames.shoulder_from_trunk(p_HtHs + [0.5, 0.0, -0.3], p_HtHs), [0.5, -0.3, 0.0],
            atol=1e-15)


class TestBatches(unittest.TestCase):
    def test_any_batch_shape_row_by_row(self):
        """The compiled transforms on a (2, 3, nx) batch, u_h broadcast from
        (2, 1, 4), give each row's own result, with the batch's shape."""
        rng = np.random.default_rng(5)
        x = rng.normal(size=(2, 3, 21))
        x[..., 3:7] /= np.linalg.norm(x[..., 3:7], axis=-1, keepdims=True)
        u_h = rng.normal(size=(2, 1, 4))
        p_BS, R_BS = rng.normal(size=3), RotationMatrix.MakeXRotation(0.3).matrix()
        p_HtP = rng.normal(size=3)
        calls = [lambda x, u: frames.trunk_relative_pose(x),
                 lambda x, u: frames.trunk_relative_velocity(x, u),
                 lambda x, u: frames.trunk_in_camera(x, p_BS, R_BS, p_HtP),
                 lambda x, u: frames.object_in_shoulder(x, p_BS, p_HtP, frames.R_HtHs)]
        for call in calls:
            batch = call(x, u_h)
            for i in range(2):
                for j in range(3):
                    for whole, row in zip(batch, call(x[i, j], u_h[i, 0])):
                        self.assertEqual(whole.shape[:2], (2, 3))
                        np.testing.assert_array_equal(whole[i, j], row)


class TestVelocityByPersonInput(unittest.TestCase):
    def test_by_u_h_is_central_differences(self):
        """`trunk_relative_velocity_by_u_h` against central differences of
        `trunk_relative_velocity` in u_h (which it is affine in: a step of 1
        is exact but for rounding), on random states and inputs."""
        rng = np.random.default_rng(11)
        x = rng.normal(size=(5, 21))
        x[:, 3:7] /= np.linalg.norm(x[:, 3:7], axis=-1, keepdims=True)
        u_h = rng.normal(size=4)
        Jv, Jw = frames.trunk_relative_velocity_by_u_h(x)
        self.assertEqual(Jv.shape, (5, 3, 4))
        for j in range(4):
            step = np.zeros(4)
            step[j] = 1.0
            v1, _, w1, _ = frames.trunk_relative_velocity(x, u_h + step)
            v0, _, w0, _ = frames.trunk_relative_velocity(x, u_h - step)
            np.testing.assert_allclose(Jv[:, :, j], (v1 - v0) / 2, atol=1e-12)
            np.testing.assert_allclose(Jw[:, :, j], (w1 - w0) / 2, atol=1e-12)
        # One state without a batch: the same rows.
        np.testing.assert_array_equal(frames.trunk_relative_velocity_by_u_h(x[2])[0], Jv[2])

if __name__ == "__main__":
    unittest.main()
