"""The joint fit of an upright trunk θ = [p_WHt, ψ] to marker corners
(step 5 of `marker_fit`): the reprojection error and its Jacobian, and a
Levenberg-Marquardt on it, compiled (handover/jit.py)."""

import numpy as np
from pydrake.math import RigidTransform

from handover.jit import kernel, solve_spd_into

# Corner noise floor (pixels) of the fit's covariance: the render is aliased
# (texture edges quantized to pixels, errors correlated along an edge), so a
# fit's own residual understates its error; with 0.6 px the reported σ_ψ
# covers the near-frontal errors seen in tests/perception/test_aruco.py.
COVARIANCE_PIXEL_SIGMA = 0.6


def trunk_reprojection(theta: np.ndarray, K: np.ndarray, X_SW: RigidTransform,
                       points_Ht: np.ndarray, uv: np.ndarray, jacobian: bool = False):
    """Reprojection residuals of an upright trunk θ = [p_WHt (3), ψ] and their Jacobian.

    p_S = R_SW (p_WHt + R_z(ψ) p_Ht) + p_SW, uv' = (K p_S)[:2] / z_S;
    r = uv' - uv, flattened (2N,). ∂uv'/∂p_S = [[fx/z, 0, -fx x/z²],
    [0, fy/z, -fy y/z²]] (K upper triangular with zero skew), ∂p_S/∂p_WHt =
    R_SW, ∂p_S/∂ψ = R_SW R_z'(ψ) p_Ht. (Compiled: `_reprojection_into`.)

    Returns:
        (r, J (2N, 4) or None); r is None when a point is not in front of
        the camera (z_S ≤ 1 mm).
    """
    points_Ht, uv = _contiguous(points_Ht), _contiguous(uv)
    r, J = np.empty(2 * len(uv)), np.empty((2 * len(uv), 4))
    if not _reprojection_into(np.asarray(theta, dtype=float), _intrinsics(K),
                              _contiguous(X_SW.rotation().matrix()),
                              _contiguous(X_SW.translation()), points_Ht, uv, jacobian, r, J):
        return None, None
    return r, (J if jacobian else None)


def _contiguous(a) -> np.ndarray:
    return np.ascontiguousarray(a, dtype=float)


def _intrinsics(K: np.ndarray) -> np.ndarray:
    """[fx, fy, cx, cy] of K (upper triangular, zero skew)."""
    return np.array([K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dtype=float)


@kernel
def _reprojection_into(theta, k, R_SW, p_SW, points, uv, jacobian, r, J):
    """`trunk_reprojection` into r (2N,) and, with `jacobian`, J (2N, 4);
    False when a point is not in front of the camera."""
    fx, fy, cx, cy = k[0], k[1], k[2], k[3]
    c, s = np.cos(theta[3]), np.sin(theta[3])
    for i in range(points.shape[0]):
        px, py, pz = points[i, 0], points[i, 1], points[i, 2]
        # p_W = p_WHt + R_z(ψ) p_Ht, and its ψ-derivative R_z'(ψ) p_Ht.
        w0, w1, w2 = theta[0] + c * px - s * py, theta[1] + s * px + c * py, theta[2] + pz
        d0, d1 = -s * px - c * py, c * px - s * py
        x = R_SW[0, 0] * w0 + R_SW[0, 1] * w1 + R_SW[0, 2] * w2 + p_SW[0]
        y = R_SW[1, 0] * w0 + R_SW[1, 1] * w1 + R_SW[1, 2] * w2 + p_SW[1]
        z = R_SW[2, 0] * w0 + R_SW[2, 1] * w1 + R_SW[2, 2] * w2 + p_SW[2]
        if z <= 1e-3:
            return False
        r[2 * i] = fx * x / z + cx - uv[i, 0]
        r[2 * i + 1] = fy * y / z + cy - uv[i, 1]
        if jacobian:
            a0, a2 = fx / z, -fx * x / (z * z)
            b1, b2 = fy / z, -fy * y / (z * z)
            for j in range(3):
                J[2 * i, j] = a0 * R_SW[0, j] + a2 * R_SW[2, j]
                J[2 * i + 1, j] = b1 * R_SW[1, j] + b2 * R_SW[2, j]
            dx = R_SW[0, 0] * d0 + R_SW[0, 1] * d1
            dy = R_SW[1, 0] * d0 + R_SW[1, 1] * d1
            dz = R_SW[2, 0] * d0 + R_SW[2, 1] * d1
            J[2 * i, 3] = a0 * dx + a2 * dz
            J[2 * i + 1, 3] = b1 * dy + b2 * dz
    return True


@kernel
def _fit_trunk_into(k, R_SW, p_SW, points, uv, theta, iterations, r, J):
    """The Levenberg-Marquardt of `fit_trunk` from θ (in place); r and J at
    the result. False if the start is behind the camera."""
    m = r.shape[0]
    if not _reprojection_into(theta, k, R_SW, p_SW, points, uv, True, r, J):
        return False
    r_new, J_new = np.empty(m), np.empty((m, 4))
    trial, step = np.empty(4), np.empty(4)
    A, g = np.empty((4, 4)), np.empty(4)
    cost = 0.0
    for i in range(m):
        cost += r[i] * r[i]
    lam = 1e-3
    for _ in range(iterations):
        for a in range(4):
            g[a] = 0.0
            for i in range(m):
                g[a] += J[i, a] * r[i]
            for b in range(4):
                v = 0.0
                for i in range(m):
                    v += J[i, a] * J[i, b]
                A[a, b] = v
        # Levenberg-Marquardt damping keeps far, ill-conditioned fits stable.
        for a in range(4):
            A[a, a] += lam * (A[a, a] + 1e-9)
        solved = solve_spd_into(A, g, step)
        accepted = False
        if solved:
            for a in range(4):
                trial[a] = theta[a] - step[a]
            if _reprojection_into(trial, k, R_SW, p_SW, points, uv, True, r_new, J_new):
                cost_new = 0.0
                for i in range(m):
                    cost_new += r_new[i] * r_new[i]
                accepted = cost_new < cost
        if accepted:
            theta[:] = trial
            r[:] = r_new
            J[:, :] = J_new
            cost = cost_new
            lam = max(lam * 0.3, 1e-7)
            if (np.sqrt(step[0] ** 2 + step[1] ** 2 + step[2] ** 2) < 1e-6
                    and abs(step[3]) < 1e-7):
                break
        else:
            lam *= 10.0
            if lam > 1e6:
                break
    return True


def fit_trunk(K: np.ndarray, X_WS: RigidTransform, points_Ht: np.ndarray,
              uv: np.ndarray, theta0: np.ndarray, iterations: int = 10):
    """Levenberg-Marquardt on the reprojection error of an upright trunk
    (`trunk_reprojection`; compiled, `_fit_trunk_into`).

    Args:
        K: camera matrix; X_WS: the camera pose in W.
        points_Ht: marker corners in Ht, (N, 3); uv: their detections, (N, 2).
        theta0: the initial guess θ = [p_WHt, ψ] (4,).
        iterations: the maximum number of steps.

    Returns:
        (θ, RMS reprojection error in pixels, covariance of θ (4x4)): the
        covariance is σ² (JᵀJ)⁻¹ with σ the RMS error, floored at
        `COVARIANCE_PIXEL_SIGMA` (aliasing of the render); RMS is inf (and the
        covariance inf) if a point falls behind the camera.
    """
    theta, rms, J = fit_trunk_jacobian(K, X_WS, points_Ht, uv, theta0, iterations)
    return theta, rms, fit_covariance(rms, J)


def fit_trunk_jacobian(K: np.ndarray, X_WS: RigidTransform, points_Ht: np.ndarray,
                       uv: np.ndarray, theta0: np.ndarray, iterations: int = 10):
    """`fit_trunk` with the residuals' Jacobian J (2N, 4) at θ in place of
    the covariance (None where the fit failed): `fit_covariance` makes it,
    for the fits that need one (of a frame's several starts, one does)."""
    return fit_trunk_starts(K, X_WS, points_Ht, uv, [theta0], iterations)[0]


def fit_trunk_starts(K: np.ndarray, X_WS: RigidTransform, points_Ht: np.ndarray,
                     uv: np.ndarray, starts, iterations: int = 10) -> list:
    """`fit_trunk_jacobian` from each θ0 of `starts` on the same corners:
    [(θ, rms, J or None)], one per start (the camera and the points made
    contiguous once for all of them)."""
    X_SW = X_WS.inverse()
    k, R_SW, p_SW = (_intrinsics(K), _contiguous(X_SW.rotation().matrix()),
                     _contiguous(X_SW.translation()))
    points_Ht, uv = _contiguous(points_Ht), _contiguous(uv)
    fits = []
    for theta0 in starts:
        theta = np.array(theta0, dtype=float)
        r, J = np.empty(2 * len(uv)), np.empty((2 * len(uv), 4))
        if not _fit_trunk_into(k, R_SW, p_SW, points_Ht, uv, theta, int(iterations), r, J):
            fits.append((theta, np.inf, None))
            continue
        fits.append((theta, float(np.sqrt(np.sum(r**2) / (r.size / 2))), J))
    return fits


def fit_covariance(rms: float, J: np.ndarray | None) -> np.ndarray:
    """The covariance of a fit's θ (4x4), σ² (JᵀJ)⁻¹ with σ = max(rms,
    `COVARIANCE_PIXEL_SIGMA`), from `fit_trunk_jacobian`'s rms and J; inf
    for a failed fit or a singular JᵀJ."""
    if J is None:
        return np.full((4, 4), np.inf)
    sigma = max(rms, COVARIANCE_PIXEL_SIGMA)
    try:
        return sigma**2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        return np.full((4, 4), np.inf)
