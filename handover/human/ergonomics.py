"""The ergonomic outputs of the OCP (Sec. III-C): what the NMPC asks of the person's arm.

y_e = [τ_h, y_z, y_ho, y_w] of (22d) with the torques (15), the distance to
the arm plane (16) and the handover-distance barrier (18); the workspace
constraint c_ho (17), (23g); the paper's check d_g < d_ref < r below (18); and
the map of Σ|τ_h| over the arm plane that Fig. 6 draws.

The arm itself (its parameters, kinematics, IK (14), joint torques (13) and
workspace) is `handover.human.arm`; this module composes it. Every function
takes the object's position p_HsO in the receiving shoulder's frame F_Hs
(x_Hs forward, y_Hs up, the arm plane z_Hs = 0; see arm.py), broadcasts over
leading axes and returns exact derivatives next to the values.
"""

import math
from dataclasses import dataclass

import numpy as np

from handover.config import ConfigError, require
from handover.jit import kernel, scalar_rows
from handover.human.arm import (ArmParams, VectorWithJacobian, _project_to_workspace_rows,
                                in_front_workspace, inverse_kinematics, joint_torques,
                                project_to_workspace, workspace_radii)


@dataclass
class ErgonomicsConfig:
    """Parameters of the ergonomic outputs y_e (eqs. (15)–(18)). YAML-loadable.

    Attributes:
        b: scaling of the handover-distance barrier y_ho (18), m (y_ho is unitless).
        d_ref: desired handover distance d_ref of (18), m; must satisfy
            d_g < d_ref < r (`validate_handover_distances`).
        elbow_margin: the projection keeps the elbow angle in
            [elbow_margin, π − elbow_margin], rad: a straight or fully folded elbow
            is an IK singularity (dq/dp unbounded), so the outer circle used is
            the one the hand reaches with the elbow bent by this margin.
        projection_smoothing: width w of the smooth radial saturation onto the
            outer circle, m (0: the paper's exact radial projection). See
            `project_to_workspace`. With 0, ∂τ_h/∂p jumps at the outer circle from
            its largest value (the IK is near-singular with the elbow almost
            straight) to zero radially outside; w of a few cm makes it C¹ and
            keeps a small inward pull outside the workspace.
        barrier_min_gap: y_ho is b/(d_ho − d_ref) for d_ho − d_ref ≥ this gap, m,
            and its tangent line below it, so it stays finite everywhere.
    """

    b: float = 0.01
    d_ref: float = 0.4
    elbow_margin: float = 0.05
    projection_smoothing: float = 0.0
    barrier_min_gap: float = 0.01

    def validate(self) -> None:
        """Raises ConfigError naming the first field out of range."""
        require(np.isfinite(self.b) and self.b > 0, "b", self.b, "a number > 0 (m)")
        require(np.isfinite(self.d_ref) and self.d_ref > 0, "d_ref", self.d_ref,
                "a distance > 0 (m)")
        require(np.isfinite(self.elbow_margin) and 0.0 <= self.elbow_margin < 0.5,
                "elbow_margin", self.elbow_margin, "an angle in [0, 0.5) rad")
        require(np.isfinite(self.projection_smoothing)
                and 0.0 <= self.projection_smoothing <= 0.2,
                "projection_smoothing", self.projection_smoothing, "a width in [0, 0.2] m")
        require(np.isfinite(self.barrier_min_gap) and self.barrier_min_gap > 0,
                "barrier_min_gap", self.barrier_min_gap, "a distance > 0 (m)")


def validate_handover_distances(d_g: float, d_ref: float, arm: ArmParams) -> None:
    """The paper's requirement below (18): d_g < d_ref < r, r = a1 + a2.

    Raises:
        ConfigError: naming d_ref (or d_g) and the valid range.
    """
    require(np.isfinite(d_g) and d_g > 0, "d_g", d_g, "a guard distance > 0 (m)")
    require(np.isfinite(d_ref) and d_g < d_ref < arm.reach, "d_ref", d_ref,
            f"d_g = {d_g} < d_ref < r = a1 + a2 = {arm.reach:.4f} m")


# --- the ergonomic outputs y_e ------------------------------------------------

def torques_at_object(p_HsO: np.ndarray, object_mass: float, arm: ArmParams,
                      erg: ErgonomicsConfig) -> VectorWithJacobian:
    """τ_h for the hand at the object, eq. (15): τ_h(Φ_IK(proj(p_HsO))), and ∂τ_h/∂p_HsO.

    The object (..., 3) in F_Hs is projected onto the arm plane (drop z), onto
    the front half-annulus (`project_to_workspace`), then through the IK (14) to
    the torques (13). Returns (..., 2) and (..., 2, 3).
    """
    p_HsO = np.asarray(p_HsO, dtype=float)
    p_proj, dproj = project_to_workspace(p_HsO[..., :2], arm, erg.elbow_margin,
                                         erg.projection_smoothing)
    q, dq_dp = inverse_kinematics(p_proj, arm)
    tau, dtau_dq = joint_torques(q, object_mass, arm)
    dtau = np.zeros(p_HsO.shape[:-1] + (2, 3))
    dtau[..., :, :2] = dtau_dq @ dq_dp @ dproj
    return VectorWithJacobian(tau, dtau)


def y_z(p_HsO: np.ndarray) -> VectorWithJacobian:
    """y_z = z of p_HsO, the object's distance to the arm plane, eq. (16); (...,), (..., 3)."""
    p_HsO = np.asarray(p_HsO, dtype=float)
    grad = np.zeros(p_HsO.shape)
    grad[..., 2] = 1.0
    return VectorWithJacobian(p_HsO[..., 2].copy(), grad)


def y_w(p_HsO: np.ndarray, arm: ArmParams) -> VectorWithJacobian:
    """y_w, the object's distance in the arm plane to the front workspace, m:
    |(x, y) − proj(x, y)| with the exact projection of `project_to_workspace`
    (0 inside the half-annulus); (...,), (..., 3).

    NOT IN THE PAPER: the in-plane complement of y_z (16). The torques (15)
    are evaluated at the projection, so outside the outer circle they do not
    grow with the distance, and lowering the object outside the circle lowers
    its projection toward the arm's rest (the torque minimum): without y_w a
    robot free to tilt (the hexarotor) can lower the tool out of reach. y_w makes
    "out of reach" cost what "out of the plane" costs through y_z. Its square
    (the cost) is C¹; the gradient is the unit vector away from the
    workspace, and 0 inside. (Compiled: `y_w_into`.)
    """
    r_in, r_out = workspace_radii(arm)
    return VectorWithJacobian(*scalar_rows(_y_w_rows, p_HsO, r_in, r_out))


@kernel
def y_w_into(p, r_in, r_out, grad):
    """y_w of one p_HsO (3,), its gradient into grad (3,): the kernel of
    `y_w`, the workspace's annulus [r_in, r_out] (`arm.workspace_radii`)."""
    proj, J = np.empty((1, 2)), np.empty((1, 2, 2))
    _project_to_workspace_rows(p[:2].copy().reshape(1, 2), r_in, r_out, 0.0, proj, J)
    e0, e1 = p[0] - proj[0, 0], p[1] - proj[0, 1]
    d = math.sqrt(e0 * e0 + e1 * e1)
    # Inside, the projection returns the point up to rounding: exactly 0.
    outside = d > 1e-12
    grad[0] = e0 / d if outside else 0.0
    grad[1] = e1 / d if outside else 0.0
    grad[2] = 0.0
    return d if outside else 0.0


@kernel
def _y_w_rows(P, r_in, r_out, d, grad):
    for k in range(P.shape[0]):
        d[k] = y_w_into(P[k], r_in, r_out, grad[k])


@kernel
def handover_distance_into(p, grad):
    """d_h,o of one p_HsO (3,) and its gradient into grad (3,): the kernel of
    `handover_distance`."""
    d = math.hypot(p[0], p[2])
    on_axis = not d > 1e-12
    grad[0] = 0.0 if on_axis else p[0] / d
    grad[1] = 0.0
    grad[2] = 0.0 if on_axis else p[2] / d
    return d


@kernel
def _handover_distance_rows(P, d, grad):
    for k in range(P.shape[0]):
        d[k] = handover_distance_into(P[k], grad[k])


def handover_distance(p_HsO: np.ndarray) -> VectorWithJacobian:
    """d_h,o of (18), the horizontal distance from the object to the y_Hs axis (the
    vertical line through the shoulder): √(x² + z²) in F_Hs, m, and its gradient (..., 3).

    On the axis itself the gradient is set to 0 (the distance has no gradient there).
    (Compiled: `handover_distance_into`.)
    """
    return VectorWithJacobian(*scalar_rows(_handover_distance_rows, p_HsO))


def y_ho(p_HsO: np.ndarray, erg: ErgonomicsConfig) -> VectorWithJacobian:
    """The handover-distance barrier y_ho = b / (d_ho − d_ref), eq. (18); (...,), (..., 3).

    Minimizing y_ho² keeps d_ho > d_ref (it grows without bound as d_ho → d_ref
    from above) while the torques pull the object in. Domain: d_ho > d_ref.
    Because the NMPC evaluates it along whole trajectories, it stays finite
    everywhere: for a gap e = d_ho − d_ref below δ = erg.barrier_min_gap it is
    the tangent line at δ, y_ho = b/δ − b/δ² (e − δ) (C¹, still decreasing in e,
    so its square keeps pushing the object out; at e = 0 it is 2b/δ).
    """
    delta = erg.barrier_min_gap
    # The constants as the written-out form takes them: b/δ, b/δ², −b, −b/δ².
    # (Compiled: `_y_ho_rows`.)
    return VectorWithJacobian(*scalar_rows(
        _y_ho_rows, p_HsO, erg.d_ref, delta, erg.b, erg.b / delta, erg.b / delta ** 2,
        -erg.b, -erg.b / delta ** 2))


@kernel
def _y_ho_rows(P, d_ref, delta, b, b_delta, b_delta2, neg_b, neg_b_delta2, value, grad):
    """`y_ho` of each row P[k] into value[k], grad[k]."""
    dd = np.empty(3)
    for k in range(P.shape[0]):
        e = handover_distance_into(P[k], dd) - d_ref
        if e >= delta:
            value[k] = b / e
            slope = neg_b / (e * e)
        else:  # NaN too, as the written-out form
            value[k] = b_delta - b_delta2 * (e - delta)
            slope = neg_b_delta2
        for i in range(3):
            grad[k, i] = slope * dd[i]


def ergonomic_outputs(p_HsO: np.ndarray, object_mass: float, arm: ArmParams,
                      erg: ErgonomicsConfig) -> VectorWithJacobian:
    """y_e = [τ_h (2), y_z, y_ho, y_w] of eq. (22d), from eqs. (15), (16), (18), and
    ∂y_e/∂p_HsO; y_w (`y_w`, the distance out of reach in the arm plane) is
    not in the paper.

    Args:
        p_HsO: the object in the receiving arm's shoulder frame, (..., 3), m.
        object_mass: m_o, kg.
        arm: the arm.
        erg: the ergonomics parameters.

    Returns:
        y_e (..., 5) and ∂y_e/∂p_HsO (..., 5, 3). Finite for every finite input.
    """
    p_HsO = np.asarray(p_HsO, dtype=float)
    tau, dtau = torques_at_object(p_HsO, object_mass, arm, erg)
    z, dz = y_z(p_HsO)
    ho, dho = y_ho(p_HsO, erg)
    w, dw = y_w(p_HsO, arm)
    value = np.concatenate([tau, z[..., None], ho[..., None], w[..., None]], axis=-1)
    jac = np.concatenate([dtau, dz[..., None, :], dho[..., None, :], dw[..., None, :]],
                         axis=-2)
    return VectorWithJacobian(value, jac)


@kernel
def c_ho_into(p, grad):
    """c_ho of one p_HsO (3,) and its gradient into grad (3,): the kernel of `c_ho`."""
    grad[0], grad[1], grad[2] = 2.0 * p[0], 2.0 * p[1], 0.0
    return p[0] * p[0] + p[1] * p[1]


@kernel
def _c_ho_rows(P, v, grad):
    for k in range(P.shape[0]):
        v[k] = c_ho_into(P[k], grad[k])


def c_ho(p_HsO: np.ndarray) -> VectorWithJacobian:
    """c_ho = x² + y² of p_HsO (the squared norm in the arm plane), eqs. (17), (23g).

    The constraint is c_ho ≥ (a1 − a2)² (`c_ho_lower_bound`). Returns (...,), (..., 3).
    (Compiled: `c_ho_into`.)
    """
    return VectorWithJacobian(*scalar_rows(_c_ho_rows, p_HsO))


def c_ho_lower_bound(arm: ArmParams) -> float:
    """(a1 − a2)², the lower bound of constraints (17), (23g), m²."""
    return (arm.a1 - arm.a2) ** 2


# --- the torque map of Fig. 6 -------------------------------------------------

@dataclass(frozen=True)
class TorqueMap:
    """Σ|τ_h| of (15) over a grid of the arm plane (Fig. 6's colour map).

    Attributes:
        x: (nx,) grid abscissae along x_Hs, m.
        y: (ny,) grid ordinates along y_Hs, m.
        total: (ny, nx) Σ|τ_h| at the projected point, N m (rows are y).
        reachable: (ny, nx) True where the point itself is in the front half-annulus.
    """

    x: np.ndarray
    y: np.ndarray
    total: np.ndarray
    reachable: np.ndarray


def torque_map(arm: ArmParams, object_mass: float, x_range=(0.0, None), y_range=(None, None),
               resolution: float = 0.01) -> TorqueMap:
    """Σ|τ_h| over a grid of the arm plane: (15) with the exact projection, no margin.

    |τ1| + |τ2| of (13) at the elbow-down IK (14) of each point's projection
    onto the front half-annulus (`project_to_workspace`).

    Args:
        arm: the arm.
        object_mass: m_o, kg.
        x_range, y_range: (min, max) in m; None entries default to ±(a1 + a2)
            (x from 0: the front half).
        resolution: grid step, m.
    """
    r = arm.reach
    x0 = 0.0 if x_range[0] is None else x_range[0]
    x1 = r if x_range[1] is None else x_range[1]
    y0 = -r if y_range[0] is None else y_range[0]
    y1 = r if y_range[1] is None else y_range[1]
    if not (resolution > 0):
        raise ConfigError("resolution", resolution, "a grid step > 0 (m)")
    x = np.arange(x0, x1 + 0.5 * resolution, resolution)
    y = np.arange(y0, y1 + 0.5 * resolution, resolution)
    P = np.stack(np.meshgrid(x, y), axis=-1)
    p_proj, _ = project_to_workspace(P, arm)
    q, _ = inverse_kinematics(p_proj, arm)
    tau, _ = joint_torques(q, object_mass, arm)
    return TorqueMap(x, y, np.abs(tau).sum(axis=-1), in_front_workspace(P, arm))
