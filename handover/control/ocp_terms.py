"""The terms of the OCP of Sec. III (pure math, batched, analytic Jacobians).

Every function takes the controller state x = [x_r, x_h] of (10), shape
(..., nx) with nx = 17 + n, and broadcasts over the leading axes, so the NMPC
evaluates a whole horizon (N + 1 nodes) in one call. Jacobians are returned
with respect to the full x, shape (..., m, nx), and every one of them is
checked against finite differences in tests/control/test_ocp_terms.py.
Most are written once as a compiled kernel of one state (`*_into`, `handover.jit`),
which these functions loop over the rows and `control.ocp` calls inside its
horizon kernels.

Layout of x (`frames.StateLayout`): p_WB 0:3, q_WB 3:7 (w first), v_WB
7:10, w_BB 10:13, γ 13:13+n (the robot state of (1)), then the human state
(4): p_WHt 13+n:16+n, ψ_Ht 16+n. The frame transforms these terms are built
on (B in Ht (7)–(9), Ht in S, O in Hs) are in `handover.frames`.

No Drake system lives here.
"""

import math

import numpy as np

from handover.config import require
from handover.frames import (layout_of, matvec, trunk_in_camera,
                             trunk_relative_pose, trunk_relative_velocity)
from handover.jit import kernel, scalar_rows
from handover.robot.model import NO_WRENCH, gtmr_dynamics_rows, gtmr_jacobian_rows


# --------------------------------------------------------------------------
# Motion task in the trunk frame, eqs. (7)-(9).
# --------------------------------------------------------------------------

def motion_output(x: np.ndarray, u_h: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """y_m of eq. (22a) = [Ht_p_B, Ht_q_B, Ht_v_B, Ht_ω_B], eqs. (7)-(9).

    Returns:
        y_m (..., 13) in the layout of frames.YM_*, J (..., 13, nx).
    """
    p, Jp, q, Jq = trunk_relative_pose(x)
    v, Jv, w, Jw = trunk_relative_velocity(x, u_h)
    return (np.concatenate([p, q, v, w], axis=-1),
            np.concatenate([Jp, Jq, Jv, Jw], axis=-2))


def align_quaternion_reference(q_ref: np.ndarray, q: np.ndarray) -> np.ndarray:
    """q_ref or −q_ref, whichever is closer to q (both are the same attitude).

    The motion task (22a) compares quaternions component-wise, so without
    this a reference of −q for an attitude q would be a 180° error.
    """
    q_ref, q = np.asarray(q_ref, dtype=float), np.asarray(q, dtype=float)
    shape = np.broadcast_shapes(q_ref.shape, q.shape)
    rows = [np.ascontiguousarray(np.broadcast_to(a, shape)).reshape(-1, 4) for a in (q_ref, q)]
    signs = np.empty(rows[0].shape[0])
    _reference_signs_into(*rows, signs)
    return signs.reshape(shape[:-1] + (1,)) * q_ref


@kernel
def quaternion_reference_sign(q_ref, q) -> float:
    """+1 or −1, whichever brings q_ref (4,) into q's hemisphere: the sign of
    `align_quaternion_reference` (the sum of q_ref·q in numpy's order)."""
    dot = 0.0
    for i in range(4):
        dot += q_ref[i] * q[i]
    return -1.0 if dot < 0.0 else 1.0


@kernel
def _reference_signs_into(q_ref, q, out):
    """`quaternion_reference_sign` of each row of q_ref, q (K, 4) into out (K,)."""
    for k in range(q_ref.shape[0]):
        out[k] = quaternion_reference_sign(q_ref[k], q[k])


# --------------------------------------------------------------------------
# Safety, eq. (11).
# --------------------------------------------------------------------------

@kernel
def planar_distance_squared_into(x, ih, J):
    """d_hr² of one state x (nx,) and its gradient into J (nx,): the kernel
    of `planar_distance_squared`; ih: where p_WHt starts in x."""
    dx, dy = x[0] - x[ih], x[1] - x[ih + 1]
    J[:] = 0.0
    J[0], J[1] = 2.0 * dx, 2.0 * dy
    J[ih], J[ih + 1] = -2.0 * dx, -2.0 * dy
    return dx * dx + dy * dy


@kernel
def _barrier(d2, d_g, epsilon_m, min_gap):
    """(y_s, the gap g its slope is taken at, d_hr) of (11) from d_hr²: ε_m / g
    above min_gap, its tangent at min_gap below (`safety_output`); dy_s/dd_hr
    = −ε_m / g², dy_s/dd_g = ε_m / g²."""
    d = math.sqrt(d2 if not d2 < 1e-12 else 1e-12)  # NaN kept
    gap = d - d_g
    if gap >= min_gap:
        return epsilon_m / gap, gap, d
    return epsilon_m / min_gap - epsilon_m / min_gap ** 2 * (gap - min_gap), min_gap, d


@kernel
def safety_output_into(x, ih, d_g, epsilon_m, min_gap, J):
    """y_s of one state x (nx,) and its gradient into J (nx,): the kernel of
    `safety_output`, which documents it."""
    d2 = planar_distance_squared_into(x, ih, J)
    y, g, d = _barrier(d2, d_g, epsilon_m, min_gap)
    scale = -epsilon_m / g ** 2 / (2.0 * d)  # the same expression at min_gap for the tangent
    for j in range(J.shape[0]):
        J[j] *= scale
    return y


@kernel
def _planar_distance_squared_rows(X, ih, d2, J):
    for k in range(X.shape[0]):
        d2[k] = planar_distance_squared_into(X[k], ih, J[k])


@kernel
def _safety_output_rows(X, ih, d_g, epsilon_m, min_gap, y, J):
    for k in range(X.shape[0]):
        y[k] = safety_output_into(X[k], ih, d_g, epsilon_m, min_gap, J[k])


def planar_distance_squared(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """d_hr² of (11): squared x-y distance between O_B and the axis z_Ht.

    Smooth everywhere (unlike d_hr at 0), so the barrier's domain is kept by
    the constraint d_hr² ≥ (d_g + margin)² on this value.
    (Compiled: `planar_distance_squared_into`.)

    Returns:
        d2 (...), J (..., nx).
    """
    x = np.asarray(x, dtype=float)
    return scalar_rows(_planar_distance_squared_rows, x, layout_of(x).p_WHt.start)


def safety_output(x: np.ndarray, d_g: float, epsilon_m: float,
                  min_gap: float) -> tuple[np.ndarray, np.ndarray]:
    """y_s = ε_m / (d_hr − d_g), eq. (11), with its Jacobian w.r.t. x.

    The barrier is only defined for d_hr > d_g. The OCP keeps every free node
    there by a hard constraint, but the measured node 0 and trial points of a
    solver may not be; so below a gap g = d_hr − d_g < min_gap, y_s continues
    as its tangent line at min_gap (C¹, finite, still increasing as the gap
    closes). Above min_gap this is exactly (11). d_hr is floored at 1e-6 m.
    (Compiled: `safety_output_into`.)

    Args:
        d_g: the guard distance [m].
        epsilon_m: the scale ε_m [m].
        min_gap: the gap below which the tangent continuation is used [m].

    Returns:
        y_s (...), J (..., nx).
    """
    x = np.asarray(x, dtype=float)
    return scalar_rows(_safety_output_rows, x, layout_of(x).p_WHt.start, float(d_g),
                       float(epsilon_m), float(min_gap))


@kernel
def _safety_by_guard_rows(d2, d_g, epsilon_m, min_gap, out):
    for k in range(d2.shape[0]):
        g = _barrier(d2[k], d_g[k], epsilon_m, min_gap)[1]
        out[k] = epsilon_m / g ** 2


def safety_output_by_guard(x: np.ndarray, d_g, epsilon_m: float,
                           min_gap: float) -> np.ndarray:
    """∂y_s/∂d_g of `safety_output` (11) at x (..., nx), d_g one value or one
    per state: ε_m / g² at the gap g of `_barrier` (the tangent's slope below
    min_gap). How a grown guard (`OcpParameters.guard_inflation`) moves
    the barrier's residual (the RTI's feedback, `RtiSolver.feedback`)."""
    d2 = np.ascontiguousarray(planar_distance_squared(x)[0], dtype=float)
    rows = d2.reshape(-1)
    d_g = np.broadcast_to(np.asarray(d_g, dtype=float), d2.shape).reshape(-1)
    out = np.empty(rows.shape[0])
    _safety_by_guard_rows(rows, np.ascontiguousarray(d_g), float(epsilon_m), float(min_gap),
                          out)
    return out.reshape(d2.shape)


# --------------------------------------------------------------------------
# Visibility: the trunk in the camera frame, (19), (22c).
# --------------------------------------------------------------------------

@kernel
def visibility_cosine_into(p, dc):
    """cβ of one S_p_Ht (3,) and its gradient into dc (3,): the kernel of
    `visibility_cosine`."""
    r = math.sqrt(p[0] * p[0] + p[1] * p[1] + p[2] * p[2])
    r = r if not r < 1e-6 else 1e-6  # NaN kept
    c = p[2] / r
    for i in range(3):
        dc[i] = -c * p[i] / r ** 2
    dc[2] += 1.0 / r
    return c


@kernel
def _visibility_cosine_rows(P, c, dc):
    for k in range(P.shape[0]):
        c[k] = visibility_cosine_into(P[k], dc[k])


def visibility_cosine(p_SHt: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """cβ, the cosine between S_p_Ht and z_S (III-D); its gradient w.r.t. S_p_Ht.

    cβ = z / |S_p_Ht|. The norm is floored at 1e-6 m (the trunk at the
    camera's centre) so it is defined everywhere.
    (Compiled: `visibility_cosine_into`.)

    Returns:
        c_beta (...), dc (..., 3).
    """
    return scalar_rows(_visibility_cosine_rows, p_SHt)


def visibility_output(x: np.ndarray, p_BS: np.ndarray, R_BS: np.ndarray,
                      camera=None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """y_v = 1 − cβ, eq. (22c), with its Jacobian w.r.t. x
    (compiled: `visibility_output_into`).

    Args:
        camera: `trunk_in_camera(x, p_BS, R_BS)` if already computed.

    Returns:
        y_v (...), J (..., nx), c_beta (...).
    """
    p, Jp = trunk_in_camera(x, p_BS, R_BS) if camera is None else camera
    p, Jp = np.asarray(p, dtype=float), np.asarray(Jp, dtype=float)
    batch, nx = p.shape[:-1], Jp.shape[-1]
    P = np.ascontiguousarray(p).reshape(-1, 3)
    JP = np.ascontiguousarray(Jp).reshape(-1, 3, nx)
    y, c, J = np.empty(P.shape[0]), np.empty(P.shape[0]), np.empty((P.shape[0], nx))
    _visibility_output_rows(P, JP, y, c, J)
    return y.reshape(batch), J.reshape(batch + (nx,)), c.reshape(batch)


@kernel
def visibility_output_into(p, Jp, dc, J):
    """(y_v, cβ) of one S_p_Ht (3,) whose Jacobian is Jp (3, nx), and
    ∂y_v/∂x into J (nx,): the kernel of `visibility_output`; dc (3,) is
    scratch."""
    c = visibility_cosine_into(p, dc)
    for j in range(J.shape[0]):
        J[j] = -(dc[0] * Jp[0, j] + dc[1] * Jp[1, j] + dc[2] * Jp[2, j])
    return 1.0 - c, c


@kernel
def _visibility_output_rows(P, JP, y, c, J):
    dc = np.empty(3)
    for k in range(P.shape[0]):
        y[k], c[k] = visibility_output_into(P[k], JP[k], dc, J[k])


@kernel
def fov_matrix_into(alpha_h, alpha_v, G):
    """G (4, 3) of `fov_constraints`' rows g = G S_p_Ht (the kernel that
    writes the pyramid, for every caller)."""
    th, tv = math.tan(0.5 * alpha_h), math.tan(0.5 * alpha_v)
    G[:] = 0.0
    G[0, 0], G[0, 2] = -1.0, th
    G[1, 0], G[1, 2] = 1.0, th
    G[2, 1], G[2, 2] = -1.0, tv
    G[3, 1], G[3, 2] = 1.0, tv


def fov_constraints(p_SHt: np.ndarray, alpha_h: float, alpha_v: float) -> tuple[
        np.ndarray, np.ndarray]:
    """The field of view (19), (23h)-(23i), in product form: g ≥ 0.

    |x/z| ≤ tan(α_h/2) and |y/z| ≤ tan(α_v/2) are, with z > 0 (the trunk in
    front of the camera), the four linear inequalities
        tan(α_h/2) z − x ≥ 0,  tan(α_h/2) z + x ≥ 0,
        tan(α_v/2) z − y ≥ 0,  tan(α_v/2) z + y ≥ 0,
    which are smooth and defined everywhere, and which together imply z ≥ 0
    (the ratio form is undefined at z = 0 and admits the trunk behind the
    camera). Pyramid of half-angles α/2 < 90° (G from `fov_matrix_into`).

    Returns:
        g (..., 4), dg/dS_p_Ht (4, 3) (constant).
    """
    G = np.empty((4, 3))
    fov_matrix_into(float(alpha_h), float(alpha_v), G)
    return matvec(G, np.asarray(p_SHt, dtype=float)), G


def fov_ball_lower_bound(radius: float, alpha_h: float, alpha_v: float) -> np.ndarray:
    """The lower bounds (4,) of `fov_constraints` that keep a ball, not only
    its centre, inside the FoV pyramid (not in the paper).

    Row i of the product form is G_i · p ≥ 0, a plane through the camera's
    centre with normal G_i; the ball of radius r about p is on its inner side
    when G_i · p ≥ r |G_i|, with |G_i| = sqrt(1 + tan²(α/2)) = 1 / cos(α/2).
    Still linear in p. Why: a marker is a patch, not a point; ArUco finds it
    only when all of it is in the image, and at handover range a 0.14 m
    marker spans 10–20° of a 45° image.

    Args:
        radius: r [m], ≥ 0.
        alpha_h, alpha_v: the FoV angles the pyramid has [rad].
    """
    require(np.isfinite(radius) and radius >= 0.0, "radius", radius, "a radius ≥ 0 m")
    ch, cv = np.cos(0.5 * alpha_h), np.cos(0.5 * alpha_v)
    return radius * np.array([1.0 / ch, 1.0 / ch, 1.0 / cv, 1.0 / cv])


ENVELOPE_ROWS = 7  # tilt, then ±ω_B (3 + 3)


@kernel
def flight_envelope_into(x, c, J):
    """`flight_envelope` of one state x (nx,) into c (7,) and J (7, nx)."""
    qx, qy = x[4], x[5]
    c[0] = 1.0 - 2.0 * (qx * qx + qy * qy)
    J[:, :] = 0.0
    J[0, 4], J[0, 5] = -4.0 * qx, -4.0 * qy
    for i in range(3):
        c[1 + i], c[4 + i] = x[10 + i], -x[10 + i]
        J[1 + i, 10 + i], J[4 + i, 10 + i] = 1.0, -1.0


@kernel
def _flight_envelope_rows(X, c, J):
    for k in range(X.shape[0]):
        flight_envelope_into(X[k], c[k], J[k])


def flight_envelope(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The flight envelope's state functions (not in the paper), c ≥ lb:

        c_0 = z_W · z_B = 1 − 2 (q_x² + q_y²)  ≥ cos(tilt_max),
        c_1..3 = W_BB,  c_4..6 = −W_BB       ≥ −ω_max,

    the tilt of the body's z axis from the vertical, and the body rates. Near
    a person the robot must not throw itself over: a person turning at
    1.5 rad/s 4.8 m away swings the trunk-frame reference by meters in a
    second, which the unbounded OCP chases at any tilt.
    Smooth everywhere (c_0 is exact for a unit quaternion, which RK4 keeps).
    (Compiled: `flight_envelope_into`.)

    Args:
        x: states (..., nx) in the layout of `StateLayout` (only q and ω read).

    Returns:
        c (..., 7), dc/dx (..., 7, nx).
    """
    x = np.asarray(x, dtype=float)
    X = np.ascontiguousarray(x).reshape(-1, x.shape[-1])  # x_r alone will do
    c, J = np.empty((X.shape[0], ENVELOPE_ROWS)), np.empty((X.shape[0], ENVELOPE_ROWS,
                                                             X.shape[1]))
    _flight_envelope_rows(X, c, J)
    shape = np.shape(x)[:-1]
    return c.reshape(shape + (ENVELOPE_ROWS,)), J.reshape(shape + (ENVELOPE_ROWS,
                                                                   X.shape[1]))


def tilt_and_rate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The tilt [rad] and the largest body rate |ω_i| [rad/s] of
    `flight_envelope`, for logs and metrics."""
    c, _ = flight_envelope(x)
    return np.arccos(np.clip(c[..., 0], -1.0, 1.0)), np.max(np.abs(c[..., 1:4]), axis=-1)


# --------------------------------------------------------------------------
# The combined model (10) and its RK4 discretization (23c).
# --------------------------------------------------------------------------

def combined_dynamics(x: np.ndarray, u: np.ndarray, u_h: np.ndarray,
                      params) -> np.ndarray:
    """ẋ of x = [x_r, x_h], eq. (10): the GTMR (2), (3) and the person (5).

    The robot part is `robot.model.gtmr_dynamics` (the object's weight acting);
    the human part is ẋ_h = u_h, a parameter of each solve (from the human
    filter), so the person's future poses are predicted over the horizon.

    Args:
        x: (..., 17 + n); u: u_r (..., n); u_h: (..., 4); params: GtmrParams.
    """
    from handover.robot.model import gtmr_dynamics
    x = np.asarray(x, dtype=float)
    L = layout_of(x)
    xr_dot = gtmr_dynamics(x[..., L.x_r], u, params)
    batch = np.broadcast_shapes(xr_dot.shape[:-1], np.shape(u_h)[:-1])
    return np.concatenate([np.broadcast_to(xr_dot, batch + (L.nx_r,)),
                           np.broadcast_to(u_h, batch + (4,))], axis=-1)


def combined_dynamics_jacobian(x: np.ndarray, u: np.ndarray,
                               params) -> tuple[np.ndarray, np.ndarray]:
    """A = ∂ẋ/∂x (..., nx, nx) and B = ∂ẋ/∂u (..., nx, n) of `combined_dynamics`.

    The human block is zero: ẋ_h = u_h does not depend on x or u_r.
    """
    from handover.robot.model import gtmr_dynamics_jacobian
    x = np.asarray(x, dtype=float)
    L = layout_of(x)
    A_r, B_r = gtmr_dynamics_jacobian(x[..., L.x_r], u, params)
    batch = A_r.shape[:-2]
    A = np.zeros(batch + (L.nx, L.nx))
    A[..., :L.nx_r, :L.nx_r] = A_r
    B = np.zeros(batch + (L.nx, L.n))
    B[..., :L.nx_r, :] = B_r
    return A, B


@kernel
def rk4_rows(x, u, u_h, h, normalize, n, mass, gravity, J, J_inv, G_f, G_tau, weight_W, R_BO,
             p_BO, x_next, A_d, B_d, jacobian):
    """One RK4 step of x = [x_r, x_h] (x_r by (3c) with the object's weight,
    ẋ_h = u_h held), row by row, with its Jacobians propagated through the
    four stages (∂k_i/∂x = A(x_i) ∂x_i/∂x) and, with `normalize`, q_WB
    projected onto |q| = 1 at the end (its Jacobian (I − q̂ q̂ᵀ)/|q|
    applied): the kernel of `control.ocp_terms.rk4_step`, which documents it.

    x (N, 17 + n), u (N, n), u_h (N, 4); writes x_next (N, 17 + n) and, with
    `jacobian`, A_d (N, nx, nx) and B_d (N, nx, n), which must be zero on
    entry.
    """
    nr = 13 + n
    nx = nr + 4
    k = np.empty((4, 1, nr))
    xs = np.empty((4, 1, nr))
    A = np.zeros((4, 1, nr, nr))
    Bs = np.zeros((4, 1, nr, n))
    coef_in = (0.0, 0.5, 0.5, 1.0)
    coef_out = (1.0, 2.0, 2.0, 1.0)
    dx_dx = np.empty((nr, nr))
    dx_du = np.empty((nr, n))
    dk_dx = np.empty((nr, nr))
    dk_du = np.empty((nr, n))
    sum_dx = np.empty((nr, nr))
    sum_du = np.empty((nr, n))
    for r in range(x.shape[0]):
        ur = u[r:r + 1]
        for i in range(4):
            for j in range(nr):
                xs[i, 0, j] = x[r, j] + (coef_in[i] * h * k[i - 1, 0, j] if i else 0.0)
            gtmr_dynamics_rows(xs[i], ur, True, NO_WRENCH, NO_WRENCH, mass, gravity,
                                J, J_inv, G_f, G_tau, weight_W, R_BO, p_BO, k[i])
        for j in range(nr):
            x_next[r, j] = x[r, j] + (h / 6.0) * (k[0, 0, j] + 2.0 * k[1, 0, j]
                                                 + 2.0 * k[2, 0, j] + k[3, 0, j])
        for j in range(4):  # ẋ_h = u_h at every stage
            uj = u_h[r, j]
            x_next[r, nr + j] = x[r, nr + j] + (h / 6.0) * (uj + 2.0 * uj + 2.0 * uj + uj)
        if jacobian:
            for i in range(4):
                A[i, 0, :, :] = 0.0
                Bs[i, 0, :, :] = 0.0
                gtmr_jacobian_rows(xs[i], n, mass, J, J_inv, G_f, G_tau, weight_W, p_BO,
                                    A[i], Bs[i])
            dk_dx[:, :] = A[0, 0]
            dk_du[:, :] = Bs[0, 0]
            sum_dx[:, :] = dk_dx
            sum_du[:, :] = dk_du
            for i in range(1, 4):
                c = coef_in[i] * h
                for a in range(nr):
                    for b in range(nr):
                        dx_dx[a, b] = c * dk_dx[a, b] + (1.0 if a == b else 0.0)
                    for b in range(n):
                        dx_du[a, b] = c * dk_du[a, b]
                Ai = A[i, 0]
                # A(x) is sparse (p on v; q on q, ω; v on q, γ; ω on q, ω, γ):
                # only its nonzeros multiply.
                for a in range(nr):
                    for b in range(nr):
                        dk_dx[a, b] = 0.0
                    for b in range(n):
                        dk_du[a, b] = Bs[i, 0, a, b]
                    for m in range(nr):
                        am = Ai[a, m]
                        if am != 0.0:
                            for b in range(nr):
                                dk_dx[a, b] += am * dx_dx[m, b]
                            for b in range(n):
                                dk_du[a, b] += am * dx_du[m, b]
                for a in range(nr):
                    for b in range(nr):
                        sum_dx[a, b] += coef_out[i] * dk_dx[a, b]
                    for b in range(n):
                        sum_du[a, b] += coef_out[i] * dk_du[a, b]
            for a in range(nx):
                A_d[r, a, a] = 1.0
            for a in range(nr):
                for b in range(nr):
                    A_d[r, a, b] += (h / 6.0) * sum_dx[a, b]
                for b in range(n):
                    B_d[r, a, b] = (h / 6.0) * sum_du[a, b]
        if normalize:
            q = x_next[r, 3:7]
            norm = math.sqrt(q[0] ** 2 + q[1] ** 2 + q[2] ** 2 + q[3] ** 2)
            qh = np.empty(4)
            for j in range(4):
                qh[j] = q[j] / norm
            if jacobian:
                # Rows of q: P J with P = (I − q̂ q̂ᵀ)/|q|.
                rows_A = np.empty((4, nx))
                rows_B = np.empty((4, n))
                for a in range(4):
                    for b in range(nx):
                        s = A_d[r, 3 + a, b]
                        for m in range(4):
                            s -= qh[a] * qh[m] * A_d[r, 3 + m, b]
                        rows_A[a, b] = s / norm
                    for b in range(n):
                        s = B_d[r, 3 + a, b]
                        for m in range(4):
                            s -= qh[a] * qh[m] * B_d[r, 3 + m, b]
                        rows_B[a, b] = s / norm
                for a in range(4):
                    for b in range(nx):
                        A_d[r, 3 + a, b] = rows_A[a, b]
                    for b in range(n):
                        B_d[r, 3 + a, b] = rows_B[a, b]
            for j in range(4):
                x_next[r, 3 + j] = qh[j]


def rk4_step(x: np.ndarray, u: np.ndarray, u_h: np.ndarray, h: float, params,
             normalize: bool = True, jacobian: bool = True):
    """One explicit 4th-order Runge–Kutta step of (10), the map f of (23c).

    u_r and u_h are held over the step. The Jacobians are propagated through
    the four stages analytically (∂k_i/∂x = A(x_i) ∂x_i/∂x, ...), not by
    differencing. Compiled row by row (`rk4_rows`, on the row
    kernels of `gtmr_dynamics` and its Jacobian): the NMPC steps its whole
    horizon at every solve.

    Quaternion drift: with `normalize` (the default in the OCP) q_WB is
    renormalized at the end of each step and the Jacobian includes that
    projection, so f is the exact discrete map and every predicted node
    has a unit quaternion (in the multiple-shooting IPOPT problem this holds
    at every feasible point, too). RK4 drifts |q| by O((h|ω|)⁵) per step
    (~1e-5 at h = 0.05 s, |ω| = 1 rad/s), so the projection is a small
    correction; its role is to stop the drift accumulating.

    Args:
        x: (..., nx); u: (..., n); u_h: (..., 4); h: the step [s].

    Returns:
        x_next (..., nx), and if `jacobian`: A_d = ∂x_next/∂x (..., nx, nx),
        B_d = ∂x_next/∂u (..., nx, n).
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    u_h = np.asarray(u_h, dtype=float)
    L = layout_of(x)
    n, nx = L.n, L.nx
    if x.ndim == u.ndim == u_h.ndim == 1 and (x.flags.c_contiguous and u.flags.c_contiguous
                                              and u_h.flags.c_contiguous):
        # One state (the NMPC's prediction, every update): a row each, no
        # copy; read-only, as `broadcast_to`'s rows below (one compiled kernel).
        batch, rows = (), [x[None], u[None], u_h[None]]
        for row in rows:
            row.flags.writeable = False
    elif (x.ndim == u.ndim == 2 and u_h.ndim == 1 and len(x) == len(u)
          and x.flags.c_contiguous and u.flags.c_contiguous):
        # The NMPC's horizon (N states, N inputs, one u_h, every update): the
        # rows broadcasting would make, without its ~50 µs of machinery.
        batch = x.shape[:1]
        rows = [x.view(), u.view(), np.empty((len(x), len(u_h)))]
        rows[2][:] = u_h
        for row in rows[:2]:
            row.flags.writeable = False
    else:
        batch = np.broadcast_shapes(x.shape[:-1], u.shape[:-1], u_h.shape[:-1])
        rows = [np.ascontiguousarray(np.broadcast_to(a, batch + (a.shape[-1],))).reshape(
            -1, a.shape[-1]) for a in (x, u, u_h)]
    count = rows[0].shape[0]
    x_next = np.empty((count, nx))
    A_d = np.zeros((count, nx, nx) if jacobian else (1, 1, 1))
    B_d = np.zeros((count, nx, n) if jacobian else (1, 1, 1))
    k = params.kernel_constants
    rk4_rows(*rows, float(h), bool(normalize), n, params.mass, params.gravity, k.J, k.J_inv,
             k.G_f, k.G_tau, k.weight_W, k.R_BO, k.p_BO, x_next, A_d, B_d, bool(jacobian))
    x_next = x_next.reshape(batch + (nx,))
    if not jacobian:
        return x_next
    return x_next, A_d.reshape(batch + (nx, nx)), B_d.reshape(batch + (nx, n))
