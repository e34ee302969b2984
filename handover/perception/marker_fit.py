"""The frame -> trunk measurement of the ArUco estimator (Sec. IV-B), no Drake system.

`MarkerTrunkEstimator` measures the person's trunk [p_WHt, ψ] in one
grayscale frame, given the camera pose X_WS (`aruco.ArucoHumanEstimator`
runs it at every camera tick):

1. `cv2.aruco.ArucoDetector` finds the markers of the human model's
   dictionary (`human_model.MarkerConfig`) in the rendered image.
2. Corner refinement (`corner_refinement`, default "edges"): each side of a
   detected square is re-located at the 50 % crossing of intensity profiles
   across it, a line is fitted per side, and the corners are the lines'
   intersections (`refine_corners_edges`). Why: the rendered markers are
   small (19 px at 3 m at 640x480) and their edges blurred by texture
   filtering; OpenCV's threshold-based corners sit ~0.5 px inside the black
   square, which makes the marker look small and far: +17 cm depth error at
   3 m, +26 cm at 4 m with CORNER_REFINE_SUBPIX or CONTOUR. The 50 % crossing
   of a symmetric blur is unbiased (measured: ≤ 4 cm at 3 m).
3. Each marker's pose X_SM by `cv2.solvePnPGeneric(..., SOLVEPNP_IPPE_SQUARE)`
   with the camera's own K (`camera.camera_matrix`). Of IPPE's two solutions
   the one whose y_M is nearer the world's up is kept (markers are upright on
   an upright person), which removes the planar-pose flip of small markers.
4. Marker -> trunk by the human model's marker table (X_HtM), camera ->
   world through X_WS (the system's: from the robot's ESTIMATED pose and
   X_BS): one trunk candidate (p_WHt, ψ) per marker; they initialise
5. a joint fit of the 4 trunk coordinates [p_WHt, ψ] (the trunk is upright,
   z_Ht = z_W, Sec. II-C) to all visible markers' corners by Gauss-Newton on
   the reprojection error: the fusion of markers, weighted by what each sees
   (big, frontal markers have big residual gradients; small, oblique ones
   little), and the yaw from the markers' geometry rather than from a
   noisy full 3D marker orientation.

A frame with no marker or no valid fit (reprojection RMS above the gate)
gives None.
"""

import dataclasses
import logging
import math
from typing import NamedTuple

import cv2
import numpy as np
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import ImageRgba8U

from handover.perception.camera import CameraConfig, camera_matrix
from handover.perception.marker_corners import mean_side_px, refine_corners_edges
from handover.perception.trunk_fit import fit_covariance, fit_trunk_starts, trunk_reprojection
from handover.config import require, validate_tree
from handover.human.body import (HumanModelConfig, MarkerPose, aruco_dictionary,
                                  marker_corners_Ht, marker_corners_M, marker_table)
from handover.rotations import wrap_angle, yaw_of_rotation, yaw_rotation

logger = logging.getLogger(__name__)

# Corner noise scale (pixels) of the χ² comparisons between fits (ambiguity,
# alternative): the refined corners' typical error.
PIXEL_NOISE_FLOOR_PX = 0.3
# IPPE poses whose marker y axis is more than this from the world's up are
# dropped: the markers are upright on an upright person (deg).
_MAX_MARKER_TILT_DEG = 35.0
_MIN_UPRIGHT_COS = math.cos(math.radians(_MAX_MARKER_TILT_DEG))

CORNER_REFINEMENTS = ("edges", "subpix", "contour", "apriltag", "none")
_CV_REFINEMENT = {
    "edges": cv2.aruco.CORNER_REFINE_NONE,  # then refine_corners_edges
    "subpix": cv2.aruco.CORNER_REFINE_SUBPIX,
    "contour": cv2.aruco.CORNER_REFINE_CONTOUR,
    "apriltag": cv2.aruco.CORNER_REFINE_APRILTAG,
    "none": cv2.aruco.CORNER_REFINE_NONE,
}


@dataclasses.dataclass
class ArucoEstimatorConfig:
    """Configuration of the `ArucoHumanEstimator` (its rate is the camera's)."""

    #: How detected corners are refined: "edges" (this module's edge-line
    #: fit, see the module docstring), or OpenCV's "subpix", "contour",
    #: "apriltag", "none".
    corner_refinement: str = "edges"
    #: Pixels per marker bit in the detector's perspective-removed sample of
    #: a candidate (OpenCV's `perspectiveRemovePixelPerCell`, default 4). 8
    #: decodes the head's side plates, seen obliquely at 3.5–4 m, that 4
    #: misses (tests/perception/test_aruco.py, random poses).
    pixels_per_cell: int = 8
    #: Markers whose mean side is shorter than this (pixels) are ignored:
    #: their pose is mostly noise.
    min_marker_side_px: float = 8.0
    #: Gate on the joint fit: RMS reprojection error (pixels) above this
    #: gives no measurement.
    max_reprojection_rms_px: float = 1.5
    #: Measurements farther than this from the camera (m) are rejected.
    max_distance_m: float = 10.0
    #: Gauss-Newton iterations of the joint fit.
    fit_iterations: int = 10
    #: Fits (from different starts) whose summed squared reprojection error
    #: exceeds the best's by less than this many (noise floor)² explain the
    #: frame equally well: if their ψ differ, the frame is ambiguous (see
    #: `MarkerTrunkEstimator._resolve_ambiguity`). Measured at 640x480,
    #: 45° (tests/perception/test_aruco.py): mirror minima of a frontal marker
    #: differ by < 0.1 at 2–4 m; those of a 30°-turned one at 4 m by 0.75–2,
    #: and the lower one is right. Hence 0.5.
    ambiguity_chi2: float = 0.5
    #: A distinct fit (ψ ≥ 5° from the chosen one) whose squared error
    #: exceeds the best's by less than this many (noise floor)² is output as
    #: the measurement's alternative: the filter takes whichever agrees with
    #: its prediction (the mirror pose of a single small marker often fits
    #: the aliased image about as well as the true one).
    alternative_chi2: float = 25.0
    #: Also output `debug_image`: the frame with the markers drawn (Fig. 3).
    debug_image: bool = False
    #: Rate limit of "no measurement" log messages (s).
    log_period_s: float = 2.0

    def validate(self):
        require(self.corner_refinement in CORNER_REFINEMENTS, "corner_refinement",
                self.corner_refinement, f"one of {CORNER_REFINEMENTS}")
        for name in ("min_marker_side_px", "max_reprojection_rms_px", "max_distance_m",
                     "log_period_s", "ambiguity_chi2", "alternative_chi2"):
            value = getattr(self, name)
            require(math.isfinite(value) and value > 0, name, value, "a finite number > 0")
        require(isinstance(self.pixels_per_cell, int) and 2 <= self.pixels_per_cell <= 32,
                "pixels_per_cell", self.pixels_per_cell, "an integer in [2, 32]")
        require(isinstance(self.fit_iterations, int) and 1 <= self.fit_iterations <= 100,
                "fit_iterations", self.fit_iterations, "an integer in [1, 100]")


class _MarkerGeometry(NamedTuple):
    """A marker's constants of the per-frame estimate (`MarkerTrunkEstimator`)."""

    corners_M: np.ndarray  # (4, 3) m, `marker_corners_M`
    corners_Ht: np.ndarray  # (4, 3) m, `marker_corners_Ht`
    X_MHt: RigidTransform  # X_HtM⁻¹
    p_HtM: np.ndarray  # (3,) m


def _read_only(a: np.ndarray) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype=float)
    a.flags.writeable = False
    return a


@dataclasses.dataclass
class TrunkEstimate:
    """One frame's measurement of the trunk."""
    p_WHt: np.ndarray       # (3,) m
    psi: float              # rad, in [-π, π)
    n_markers: int          # markers used in the fit
    rms_px: float           # RMS reprojection error of the fit, pixels
    sigma_position: float   # m, largest standard deviation of p_WHt (the fit's)
    sigma_yaw: float        # rad, standard deviation of ψ (the fit's)
    ids: list               # the marker ids used
    corners: list           # their refined corners, (4, 2) each, pixels
    alternative: np.ndarray | None = None  # [p_WHt, ψ] of the runner-up fit, or None


class MarkerTrunkEstimator:
    """The frame -> trunk measurement pipeline, no Drake system (see module docstring).

    Args:
        human: the human model (marker table and dictionary).
        camera: the camera (its K).
        config: the estimator's configuration (validated here).
    """

    def __init__(self, human: HumanModelConfig, camera: CameraConfig,
                 config: ArucoEstimatorConfig | None = None):
        self.config = config if config is not None else ArucoEstimatorConfig()
        validate_tree(self.config)
        validate_tree(human)
        validate_tree(camera)
        self.camera = camera
        self.K = camera_matrix(camera)
        self.table: dict[int, MarkerPose] = {row.id: row for row in marker_table(human)}
        # Per marker, what every frame that sees it reads: its corners in M
        # (IPPE's object points) and in Ht (the joint fit's), X_MHt, p_HtM.
        self._geometry = {row.id: _MarkerGeometry(
            _read_only(marker_corners_M(row.size)), _read_only(marker_corners_Ht(row)),
            row.X_HtM.inverse(), _read_only(row.X_HtM.translation()))
            for row in self.table.values()}
        dictionary = aruco_dictionary(human.markers.dictionary)
        self._bits = dictionary.markerSize + 2
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = _CV_REFINEMENT[self.config.corner_refinement]
        params.perspectiveRemovePixelPerCell = self.config.pixels_per_cell
        self.detector = cv2.aruco.ArucoDetector(dictionary, params)

    def detect(self, gray: np.ndarray, region: tuple[int, int, int, int] | None = None
               ) -> dict[int, np.ndarray]:
        """Marker id -> refined corners (4, 2) in the frame's pixels, for the
        table's markers only. With `region` (x0, y0, w, h), only that part of
        the frame is searched (where `RoiCamera` rendered)."""
        if region is not None:
            x0, y0, w, h = (int(v) for v in region)
            found = self.detect(np.ascontiguousarray(gray[y0:y0 + h, x0:x0 + w]))
            return {i: c + (x0, y0) for i, c in found.items()}
        corners, ids, _ = self.detector.detectMarkers(gray)
        found = {}
        if ids is None:
            return found
        for c, marker_id in zip(corners, ids.ravel()):
            marker_id = int(marker_id)
            if marker_id not in self.table or marker_id in found:
                continue  # not ours, or a duplicate (a false positive)
            c = c.reshape(4, 2).astype(np.float64)
            if mean_side_px(c) < self.config.min_marker_side_px:
                continue
            if self.config.corner_refinement == "edges":
                c = refine_corners_edges(gray, c, self._bits)
            found[marker_id] = c
        return found

    def marker_candidates(self, marker_id: int, corners: np.ndarray,
                          X_WS: RigidTransform) -> list:
        """One marker's trunk candidates [(p_WHt, ψ, IPPE reprojection error)].

        IPPE_SQUARE returns the two planar poses that explain a square's
        image (sorted by reprojection error); a small or frontal marker
        cannot tell them apart, so both are kept (the joint fit decides), but
        a pose whose y_M is far from the world's up is dropped (markers are
        upright on an upright person).
        """
        geometry = self._geometry[marker_id]
        n, rvecs, tvecs, errors = cv2.solvePnPGeneric(
            geometry.corners_M, corners.astype(np.float64), self.K, None,
            flags=cv2.SOLVEPNP_IPPE_SQUARE)
        out = []
        for k in range(n):
            if tvecs[k].ravel()[2] <= 0.0:
                continue
            X_SM = RigidTransform(RotationMatrix(cv2.Rodrigues(rvecs[k])[0]), tvecs[k].ravel())
            X_WM = X_WS @ X_SM
            R_WHt = (X_WM @ geometry.X_MHt).rotation().matrix()
            if R_WHt[2, 2] < _MIN_UPRIGHT_COS:
                continue  # z_Ht · z_W: this pose tilts the upright trunk
            psi = float(yaw_of_rotation(R_WHt))
            p_WHt = X_WM.translation() - yaw_rotation(psi) @ geometry.p_HtM
            out.append((p_WHt, psi, float(np.ravel(errors)[k])))
        return out

    def estimate(self, gray: np.ndarray, X_WS: RigidTransform) -> TrunkEstimate | None:
        """The trunk measurement of one grayscale frame, or None.

        Every marker's IPPE candidates start a joint fit (plus their
        area-weighted mean); the fit with the least reprojection error wins.
        """
        return self.estimate_from_detections(self.detect(gray), X_WS)

    def estimate_from_detections(self, found: dict, X_WS: RigidTransform
                                 ) -> TrunkEstimate | None:
        """`estimate` after `detect`: markers (id -> corners) to the trunk, or None.

        If the joint fit misses the reprojection gate, the marker that fits
        worst (occluded, or badly refined) is dropped and the rest refitted.
        """
        markers = {}
        for marker_id, corners in found.items():
            candidates = self.marker_candidates(marker_id, corners, X_WS)
            if candidates:
                markers[marker_id] = (corners, candidates)
        while markers:
            estimate, per_marker_rms = self._fit_markers(markers, X_WS)
            if estimate is not None or len(markers) == 1 or per_marker_rms is None:
                return estimate
            worst = max(per_marker_rms, key=per_marker_rms.get)
            logger.debug("ArucoHumanEstimator: dropping marker %d (RMS %.2f px)", worst,
                         per_marker_rms[worst])
            del markers[worst]
        return None

    def _fit_markers(self, markers: dict, X_WS: RigidTransform):
        """The joint fit on `markers` (id -> (corners, IPPE candidates)).

        Returns:
            (TrunkEstimate or None, {id: RMS px at the fit} or None).
        """
        starts, points_Ht, uv, used, weights, best = [], [], [], [], [], []
        for marker_id, (corners, candidates) in markers.items():
            used.append(marker_id)
            points_Ht.append(self._geometry[marker_id].corners_Ht)
            uv.append(corners)
            starts += [np.concatenate([c[0], [c[1]]]) for c in candidates]
            best.append(candidates[0])
            weights.append(abs(cv2.contourArea(corners.astype(np.float32))))
        if len(best) > 1:
            w = np.array(weights) / np.sum(weights)
            p0 = np.sum([wi * c[0] for wi, c in zip(w, best)], axis=0)
            psi0 = math.atan2(sum(wi * math.sin(c[1]) for wi, c in zip(w, best)),
                              sum(wi * math.cos(c[1]) for wi, c in zip(w, best)))
            starts.append(np.concatenate([p0, [psi0]]))
        points_Ht, uv = np.vstack(points_Ht), np.vstack(uv)
        # Starts that are the same pose (several markers agreeing) fit once.
        distinct = []
        for start in starts:
            if all(np.linalg.norm(start[:3] - d[:3]) > 0.01
                   or abs(wrap_angle(start[3] - d[3])) > math.radians(1.0) for d in distinct):
                distinct.append(start)
        fits = fit_trunk_starts(self.K, X_WS, points_Ht, uv, distinct,
                                self.config.fit_iterations)
        theta, rms, cov = self._resolve_ambiguity(fits, len(uv))
        if not np.all(np.isfinite(theta)):
            return None, None
        r, _ = trunk_reprojection(theta, self.K, X_WS.inverse(), points_Ht, uv)
        per_marker_rms = None if r is None else {
            marker_id: float(np.sqrt(np.mean(r.reshape(-1, 8)[i] ** 2) * 2))
            for i, marker_id in enumerate(used)}
        alternative = self._alternative(fits, theta, rms, len(uv))
        distance = np.linalg.norm(theta[:3] - X_WS.translation())
        if not (np.all(np.isfinite(cov)) and rms <= self.config.max_reprojection_rms_px
                and distance <= self.config.max_distance_m):
            return None, per_marker_rms
        # A frontal, far marker leaves ψ nearly unobservable (its image
        # changes with cos ψ): the fit's σ_ψ says so, and the filter uses it.
        return TrunkEstimate(
            p_WHt=theta[:3].copy(), psi=float(wrap_angle(theta[3])), n_markers=len(used),
            rms_px=rms, sigma_position=float(np.sqrt(np.max(np.diag(cov)[:3]))),
            sigma_yaw=float(np.sqrt(cov[3, 3])), ids=used,
            corners=list(uv.reshape(-1, 4, 2)), alternative=alternative), per_marker_rms

    def _alternative(self, fits: list, theta: np.ndarray, rms: float, n_points: int):
        """The best fit whose ψ differs from θ's by ≥ 5° and that is within
        `alternative_chi2` of the best; [p_WHt, ψ] or None."""
        floor2 = PIXEL_NOISE_FLOOR_PX**2
        best_rms = min((f[1] for f in fits if np.isfinite(f[1])), default=np.inf)
        others = [f for f in fits if np.isfinite(f[1])
                  and abs(wrap_angle(f[0][3] - theta[3])) >= math.radians(5.0)
                  and n_points * (f[1]**2 - best_rms**2) / floor2 < self.config.alternative_chi2
                  and f[1] <= self.config.max_reprojection_rms_px]
        if not others:
            return None
        f = min(others, key=lambda f: f[1])
        return np.concatenate([f[0][:3], [wrap_angle(f[0][3])]])


    def _resolve_ambiguity(self, fits: list, n_points: int):
        """(θ, rms, covariance) from the multi-start fits ((θ, rms, J) each,
        `trunk_fit.fit_trunk_starts`; the covariance is the best fit's).

        Fits whose squared error exceeds the best's by less than
        `ambiguity_chi2` (in units of the pixel noise floor) explain the
        image as well; if they disagree in ψ (a frontal or far marker: two
        mirror-image minima about the line of sight), the measurement is
        their mean, and σ_ψ (and σ_p) cover their spread: the midpoint of
        mirror minima is the frontal pose, and the filter learns how little
        this frame says about ψ.
        """
        fits = [f for f in fits if np.isfinite(f[1])]
        if not fits:
            return np.full(4, np.nan), np.inf, np.full((4, 4), np.inf)
        best = min(fits, key=lambda f: f[1])
        floor2 = PIXEL_NOISE_FLOOR_PX**2
        near = [f for f in fits
                if n_points * (f[1]**2 - best[1]**2) / floor2 < self.config.ambiguity_chi2]
        distinct = []
        for f in sorted(near, key=lambda f: f[1]):
            if all(abs(wrap_angle(f[0][3] - g[0][3])) > math.radians(1.0) for g in distinct):
                distinct.append(f)
        if len(distinct) == 1:
            return best[0], best[1], fit_covariance(best[1], best[2])
        psis = np.array([f[0][3] for f in distinct])
        psi = math.atan2(np.mean(np.sin(psis)), np.mean(np.cos(psis)))
        spread = np.max(np.abs(wrap_angle(psis - psi)))
        p = np.mean([f[0][:3] for f in distinct], axis=0)
        spread_p = np.max([np.linalg.norm(f[0][:3] - p) for f in distinct])
        cov = np.array(fit_covariance(best[1], best[2]), dtype=float)
        cov[3, 3] = max(cov[3, 3], spread**2)
        for i in range(3):
            cov[i, i] = max(cov[i, i], spread_p**2)
        return np.concatenate([p, [psi]]), best[1], cov


def rgba_to_gray(image: ImageRgba8U) -> np.ndarray:
    """A Drake RGBA image as an 8-bit grayscale numpy array."""
    return cv2.cvtColor(np.asarray(image.data), cv2.COLOR_RGBA2GRAY)


def region_to_gray(image: ImageRgba8U | None, region, width: int, height: int,
                   background_rgba: np.ndarray, within=None) -> np.ndarray:
    """The 8-bit gray frame (height, width) whose `region` (x0, y0, w, h) is
    the RGBA `image` (w x h) and whose rest is `background_rgba`: what
    `rgba_to_gray` gives of the full frame with that background, converting
    only the region's pixels (the conversion is per pixel). With `within`
    (x0, y0, w, h), only the image's pixels inside it are kept; `image`
    None: the background alone."""
    background = cv2.cvtColor(np.asarray(background_rgba, np.uint8).reshape(1, 1, 4),
                              cv2.COLOR_RGBA2GRAY)[0, 0]
    gray = np.full((height, width), background, np.uint8)
    if image is not None:
        frame_part, image_part = region_overlap(region, within)
        gray[frame_part] = cv2.cvtColor(np.ascontiguousarray(np.asarray(image.data)[image_part]),
                                        cv2.COLOR_RGBA2GRAY)
    return gray


def region_overlap(region, within=None) -> tuple[tuple[slice, slice], tuple[slice, slice]]:
    """(rows, columns) slices of a frame and of the image of `region`
    (x0, y0, w, h) that cover their overlap with `within` (x0, y0, w, h;
    None: the whole region); empty slices if they do not overlap."""
    x0, y0, w, h = (int(v) for v in region)
    a0, b0, a1, b1 = x0, y0, x0 + w, y0 + h
    if within is not None:
        u0, v0, uw, vh = (int(v) for v in within)
        a0, b0, a1, b1 = max(a0, u0), max(b0, v0), min(a1, u0 + uw), min(b1, v0 + vh)
    a1, b1 = max(a1, a0), max(b1, b0)
    return ((slice(b0, b1), slice(a0, a1)),
            (slice(b0 - y0, b1 - y0), slice(a0 - x0, a1 - x0)))
