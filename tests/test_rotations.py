import unittest

import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.math import RollPitchYaw, RotationMatrix

from handover import rotations as rot


def _random_quats(rng, n):
    return rot.quat_normalize(rng.normal(size=(n, 4)))


class TestRotations(unittest.TestCase):
    def setUp(self):
        self.rng = np.random.default_rng(0)

    def test_rotation_matches_drake(self):
        for q in _random_quats(self.rng, 20):
            R_drake = RotationMatrix(Quaternion(q)).matrix()
            np.testing.assert_allclose(rot.quat_to_rotation(q), R_drake, atol=1e-12)
            np.testing.assert_allclose(rot.rotation_to_quat(R_drake), q, atol=1e-12)

    def test_rotation_to_quat_batched_and_edge_cases(self):
        Rs = [np.eye(3), np.diag([1.0, -1.0, -1.0]), np.diag([-1.0, 1.0, -1.0]),
              np.diag([-1.0, -1.0, 1.0])]
        q = rot.rotation_to_quat(np.stack(Rs))
        np.testing.assert_allclose(rot.quat_to_rotation(q), np.stack(Rs), atol=1e-12)

    def test_product_matches_drake(self):
        p, q = _random_quats(self.rng, 2)
        expected = (Quaternion(p).multiply(Quaternion(q))).wxyz()
        np.testing.assert_allclose(rot.quat_multiply(p, q), expected, atol=1e-12)
        np.testing.assert_allclose(rot.quat_left_matrix(p) @ q, expected, atol=1e-12)
        np.testing.assert_allclose(rot.quat_right_matrix(q) @ p, expected, atol=1e-12)

    def test_skew(self):
        a, b = self.rng.normal(size=(2, 3))
        np.testing.assert_allclose(rot.skew(a) @ b, np.cross(a, b), atol=1e-14)

    def test_rotate_jacobians_against_finite_differences(self):
        q = self.rng.normal(size=4)  # the polynomial's derivative, any q
        v = self.rng.normal(size=3)
        h = 1e-6
        for f, J in [(rot.quat_rotate, rot.quat_rotate_jacobian),
                     (lambda q, v: np.einsum("ji,j->i", rot.quat_to_rotation(q), v),
                      rot.quat_rotate_transpose_jacobian)]:
            fd = np.stack([(f(q + h * e, v) - f(q - h * e, v)) / (2 * h)
                           for e in np.eye(4)], axis=-1)
            np.testing.assert_allclose(J(q, v), fd, atol=1e-8)

    def test_quat_derivative_is_body_rate(self):
        # q(t) = q0 ⊗ exp(t w/2) for constant body rate w.
        q0 = _random_quats(self.rng, 1)[0]
        w = np.array([0.3, -0.2, 0.5])
        h = 1e-6
        dq = np.concatenate([[np.cos(np.linalg.norm(w) * h / 2)],
                             np.sin(np.linalg.norm(w) * h / 2) * w / np.linalg.norm(w)])
        fd = (rot.quat_multiply(q0, dq) - q0) / h
        np.testing.assert_allclose(rot.quat_derivative(q0, w), fd, atol=1e-6)

    def test_yaw(self):
        psi = np.array([-2.0, 0.3, 3.0])
        R = rot.yaw_rotation(psi)
        for k, a in enumerate(psi):
            np.testing.assert_allclose(
                R[k], RotationMatrix(RollPitchYaw(0, 0, a)).matrix(), atol=1e-14)
        np.testing.assert_allclose(rot.quat_to_rotation(rot.quat_from_yaw(psi)), R,
                                   atol=1e-14)
        np.testing.assert_allclose(rot.yaw_of_rotation(R), psi, atol=1e-14)
        h = 1e-7
        fd = (rot.yaw_rotation(psi + h) - rot.yaw_rotation(psi - h)) / (2 * h)
        np.testing.assert_allclose(rot.yaw_rotation_derivative(psi), fd, atol=1e-8)
        np.testing.assert_allclose(rot.wrap_angle(np.array([3 * np.pi, -3.5])),
                                   [-np.pi, -3.5 + 2 * np.pi], atol=1e-14)

    def test_cross(self):
        a, b = self.rng.normal(size=(2, 5, 3))
        np.testing.assert_allclose(rot.cross(a, b), np.cross(a, b), atol=1e-14)
        np.testing.assert_allclose(rot.cross(a[0], b), np.cross(a[0], b), atol=1e-14)

    def test_compiled_kernels_broadcast_like_numpy(self):
        """The compiled products (one state, rows, broadcast, strided views)
        give what numpy's broadcasting would, exactly row by row."""
        q = _random_quats(self.rng, 12).reshape(3, 4, 4)
        p = _random_quats(self.rng, 1)[0]
        a, b = self.rng.normal(size=(2, 3, 4, 3))
        for i in range(3):
            for j in range(4):
                np.testing.assert_array_equal(rot.quat_multiply(p, q)[i, j],
                                              rot.quat_multiply(p, q[i, j]))
                np.testing.assert_array_equal(rot.quat_to_rotation(q)[i, j],
                                              rot.quat_to_rotation(q[i, j]))
                np.testing.assert_array_equal(rot.cross(a[i, j], b)[i, j],
                                              rot.cross(a[i, j], b[i, j]))
        self.assertEqual(rot.quat_multiply(q[:, :1], q).shape, (3, 4, 4))
        strided = np.asarray(q[:, ::2, :])  # a non-contiguous view
        np.testing.assert_array_equal(rot.quat_to_rotation(strided),
                                      rot.quat_to_rotation(strided.copy()))
        self.assertEqual(rot.quat_to_rotation([1, 0, 0, 0]).tolist(), np.eye(3).tolist())
        with self.assertRaises(ValueError):
            rot.cross(a[:, :2], b)  # (3, 2) and (3, 4) do not broadcast
