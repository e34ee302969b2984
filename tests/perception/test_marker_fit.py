"""The marker geometry of the ArUco estimator: corner refinement, the trunk's
reprojection and its fit, the pipeline on frames with nothing to see."""

import unittest

from matplotlib.path import Path

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from handover.config import ConfigError
from handover.human.body import HumanModelConfig, marker_corners_M, marker_table
from handover.perception.camera import CameraConfig, camera_matrix
from handover.perception.marker_corners import mean_side_px, refine_corners_edges
from handover.perception.marker_fit import ArucoEstimatorConfig, MarkerTrunkEstimator
from handover.perception.trunk_fit import fit_trunk, trunk_reprojection


class TestMeanSide(unittest.TestCase):
    def test_is_numpys_mean_of_the_side_lengths_bit_for_bit(self):
        """The detector's size gate and the refinement's reach: the mean of
        the four sides' lengths, as numpy computes it."""
        rng = np.random.default_rng(7)
        for _ in range(500):
            c = rng.uniform(-300.0, 700.0, size=(4, 2)) * rng.uniform(0.001, 1.0)
            self.assertEqual(mean_side_px(c),
                             np.mean(np.linalg.norm(c - np.roll(c, -1, axis=0), axis=1)))
        square = np.array([[0.0, 0.0], [3.0, 0.0], [3.0, 4.0], [0.0, 4.0]])
        self.assertEqual(mean_side_px(square), 3.5)


class TestMarkerFit(unittest.TestCase):
    def test_edge_refinement_recovers_synthetic_square(self):
        # A blurred synthetic square with known sub-pixel corners.
        bits = 6
        truth = np.array([[300.3, 200.6], [340.8, 201.2], [340.1, 241.9], [299.7, 241.3]])
        img = np.full((480, 640), 255.0)
        yy, xx = np.mgrid[0:480, 0:640]
        # Area coverage of the black square (8x8 supersampling): an
        # anti-aliased edge, the case the 50 % crossing is exact for.
        path = Path(truth)
        sub = (np.arange(8) + 0.5) / 8 - 0.5
        cover = np.zeros((480, 640))
        for dy in sub:
            for dx in sub:
                pts = np.column_stack([(xx + dx).ravel(), (yy + dy).ravel()])
                cover += path.contains_points(pts).reshape(480, 640)
        img -= 255.0 * cover / 64.0
        gray = img.astype(np.uint8)
        start = truth + np.array([[0.6, -0.4], [-0.5, 0.5], [0.4, -0.6], [-0.3, 0.4]])
        refined = refine_corners_edges(gray, start, bits)
        # The 50 % crossing of a bilinearly interpolated, area-sampled slanted
        # edge is off by up to ~0.15 px (the edge's sub-pixel phase); the
        # start was 0.5-0.7 px off.
        np.testing.assert_allclose(refined, truth, atol=0.2)

    def test_reprojection_jacobian_and_fit(self):
        # Analytic Jacobian vs central differences; the fit recovers θ from
        # exact projections of two markers' corners.
        K = camera_matrix(CameraConfig())
        X_WS = RigidTransform(RotationMatrix(np.column_stack([[0, -1, 0], [0, 0, -1], [1, 0, 0]]))
                              @ RotationMatrix.MakeXRotation(0.1), [0.0, 0.0, 1.6])
        table = marker_table(HumanModelConfig())
        points_Ht = np.vstack([row.X_HtM.multiply(marker_corners_M(row.size).T).T
                               for row in table[:1] + table[3:]])
        theta = np.array([2.5, 0.2, 1.75, np.pi + 0.5])
        X_SW = X_WS.inverse()
        zero = np.zeros((len(points_Ht), 2))
        r, J = trunk_reprojection(theta, K, X_SW, points_Ht, zero, jacobian=True)
        J_fd = np.empty_like(J)
        for i in range(4):
            d = np.zeros(4)
            d[i] = 1e-6
            J_fd[:, i] = (trunk_reprojection(theta + d, K, X_SW, points_Ht, zero)[0]
                          - trunk_reprojection(theta - d, K, X_SW, points_Ht, zero)[0]) / 2e-6
        np.testing.assert_allclose(J, J_fd, rtol=1e-5, atol=1e-4)
        uv = r.reshape(-1, 2)
        fit, rms, cov = fit_trunk(K, X_WS, points_Ht, uv, theta + [0.1, -0.05, 0.03, 0.2])
        np.testing.assert_allclose(fit, theta, atol=1e-7)
        self.assertLess(rms, 1e-6)
        self.assertTrue(np.all(np.linalg.eigvalsh(cov) > 0))

    def test_config_errors(self):
        with self.assertRaises(ConfigError) as cm:
            ArucoEstimatorConfig(corner_refinement="magic").validate()
        self.assertEqual(cm.exception.field, "corner_refinement")

    def test_frames_with_no_marker(self):
        """Black, white, noise, a tiny frame: no measurement and no exception."""
        camera = CameraConfig()
        dut = MarkerTrunkEstimator(HumanModelConfig(), camera)
        X_WS = RigidTransform(RotationMatrix(np.column_stack([[0, -1, 0], [0, 0, -1],
                                                              [1, 0, 0]])), [0.0, 0.0, 1.6])
        h, w = camera.height, camera.width
        rng = np.random.default_rng(0)
        frames = {"black": np.zeros((h, w), np.uint8),
                  "white": np.full((h, w), 255, np.uint8),
                  "noise": rng.integers(0, 256, (h, w), dtype=np.uint8),
                  "tiny": np.zeros((2, 2), np.uint8)}
        for name, gray in frames.items():
            self.assertIsNone(dut.estimate(gray, X_WS), name)


if __name__ == "__main__":
    unittest.main()
