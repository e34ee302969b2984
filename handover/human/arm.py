"""The human arm of the paper (Sec. II-C.2 and III-C): a 2-link planar arm per side.

Its parameters (Winter's anthropometry), the shoulder frames, the kinematics
and the elbow-down IK (14), the quasi-static joint torques (6), (12)–(13) and
the front half-annulus workspace. The ergonomic outputs the OCP builds on
them (y_e, c_ho, the torque map) are `handover.human.ergonomics`.

Pure numpy (the workspace projection a compiled row kernel), no Drake system.
Every function broadcasts over leading axes, so the NMPC evaluates a whole
horizon in one call, and returns exact (analytic) derivatives next to the values.

Frames (DESIGN.md). Trunk `Ht`: the middle of the shoulder line, x forward,
z = z_W (so y_Ht points to the person's left). Shoulder `Hs`, one per arm, at
± half the shoulder width along y_Ht (+ left, − right): x_Hs = x_Ht,
y_Hs = z_Ht (up), z_Hs = −y_Ht. The arm moves in the x_Hs–y_Hs plane; "the
arm plane" coordinates below are (x_Hs, y_Hs).

Joint convention (Siciliano et al., Robotics, Sec. 2.9.1): q1 is the angle of
the upper arm from x_Hs, q2 the elbow angle (forearm relative to upper arm),
both counter-clockwise about z_Hs. So

    p = [a1 cos q1 + a2 cos(q1 + q2),  a1 sin q1 + a2 sin(q1 + q2)],

the arm hangs at rest at q = (−π/2, 0), p = (0, −(a1 + a2)), and a human elbow
flexes with q2 ≥ 0 — the "elbow-down" branch of the inverse kinematics (for a
hand in front, the elbow lies below the shoulder–hand line).
"""

import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from handover import frames
from handover.config import ConfigError, require
from handover.jit import kernel

GRAVITY_ACCELERATION = 9.81  # m/s^2, as in DESIGN.md (gravity −9.81 z_W)

# Winter, D. A., "Biomechanics and Motor Control of Human Movement", 4th ed.,
# Wiley 2009. Segment lengths as a fraction of the body height H: Figure 4.1
# (after Drillis & Contini). Segment masses as a fraction of the body mass M and
# centre-of-mass positions as a fraction of the segment length from the
# proximal end: Table 4.1 (after Dempster).
WINTER_UPPER_ARM_LENGTH = 0.186  # ×H, shoulder (glenohumeral) to elbow axis
WINTER_FOREARM_LENGTH = 0.146  # ×H, elbow axis to wrist (ulnar styloid)
WINTER_HAND_LENGTH = 0.108  # ×H, wrist to finger tip
WINTER_SHOULDER_WIDTH = 0.259  # ×H, Figure 4.1
WINTER_SHOULDER_HEIGHT = 0.818  # ×H, Figure 4.1
WINTER_UPPER_ARM_MASS = 0.028  # ×M, Table 4.1 "upper arm"
WINTER_UPPER_ARM_COM = 0.436  # ×segment length from the shoulder, Table 4.1
WINTER_FOREARM_HAND_MASS = 0.022  # ×M, Table 4.1 "forearm and hand"
WINTER_FOREARM_HAND_COM = 0.682  # ×(elbow–ulnar styloid length) from the elbow, Table 4.1

@dataclass(frozen=True)
class ArmParams:
    """A 2-link planar arm. Link 1 the upper arm, link 2 forearm + hand.

    Validated on construction (ConfigError names the field and the value).

    Attributes:
        a1: upper-arm length, shoulder to elbow, m.
        a2: elbow to the grasp point (the hand that receives the object), m.
        m1: upper-arm mass, kg.
        m2: forearm + hand mass, kg.
        c1: upper-arm centre of mass from the shoulder, along the link, m.
        c2: forearm + hand centre of mass from the elbow, along the link, m.
        gravity: gravity acceleration, m/s^2.
    """

    a1: float
    a2: float
    m1: float
    m2: float
    c1: float
    c2: float
    gravity: float = GRAVITY_ACCELERATION

    def __post_init__(self):
        for name in ("a1", "a2", "m1", "m2", "gravity"):
            value = getattr(self, name)
            require(np.isfinite(value) and value > 0, f"arm.{name}", value,
                    "a finite number > 0")
        require(np.isfinite(self.c1) and 0.0 <= self.c1 <= self.a1, "arm.c1", self.c1,
                f"a centre of mass on the upper arm, 0 <= c1 <= a1 = {self.a1}")
        require(np.isfinite(self.c2) and 0.0 <= self.c2 <= self.a2, "arm.c2", self.c2,
                f"a centre of mass on the forearm, 0 <= c2 <= a2 = {self.a2}")

    @property
    def reach(self) -> float:
        """r = a1 + a2, the outer radius of the workspace, m."""
        return self.a1 + self.a2

    @property
    def inner_radius(self) -> float:
        """|a1 − a2|, the inner radius of the workspace, m."""
        return abs(self.a1 - self.a2)


def arm_params_from_anthropometry(height_m: float, mass_kg: float,
                                  grasp_point_fraction: float = 0.5,
                                  gravity: float = GRAVITY_ACCELERATION) -> ArmParams:
    """The arm of a person of this height and mass, from Winter's tables.

    Winter, Biomechanics and Motor Control of Human Movement, 4th ed.: lengths
    from Figure 4.1 (× height), masses and centres of mass from Table 4.1
    ("upper arm"; "forearm and hand", CoM 0.682 of the elbow–wrist length from
    the elbow). The grasp point is `grasp_point_fraction` of the hand length
    past the wrist (0.5: the middle of the palm/fingers, where a tool handle sits).

    Raises:
        ConfigError: height, mass or the fraction out of range.
    """
    require(np.isfinite(height_m) and 0.5 <= height_m <= 2.5, "height_m", height_m,
            "a body height in [0.5, 2.5] m")
    require(np.isfinite(mass_kg) and 10.0 <= mass_kg <= 300.0, "mass_kg", mass_kg,
            "a body mass in [10, 300] kg")
    require(np.isfinite(grasp_point_fraction) and 0.0 <= grasp_point_fraction <= 1.0,
            "grasp_point_fraction", grasp_point_fraction, "a fraction in [0, 1]")
    upper_arm = WINTER_UPPER_ARM_LENGTH * height_m
    forearm = WINTER_FOREARM_LENGTH * height_m
    hand = WINTER_HAND_LENGTH * height_m
    return ArmParams(
        a1=upper_arm,
        a2=forearm + grasp_point_fraction * hand,
        m1=WINTER_UPPER_ARM_MASS * mass_kg,
        m2=WINTER_FOREARM_HAND_MASS * mass_kg,
        c1=WINTER_UPPER_ARM_COM * upper_arm,
        c2=WINTER_FOREARM_HAND_COM * forearm,
        gravity=gravity)


@dataclass
class HumanBodyConfig:
    """The coworker's anthropometry (YAML-loadable; `validate()` via load_config).

    Attributes:
        height_m: body height, m.
        mass_kg: body mass, kg.
        shoulder_width: distance between the two shoulder joints, m; 0 derives it
            from the height (Winter Fig. 4.1: 0.259 × height).
        receiving_arm: "right", "left", or "auto" (the arm on the side the robot
            comes from, see `receiving_side`).
        grasp_point_fraction: where the object sits in the hand, as a fraction of
            the hand length past the wrist (sets a2).
    """

    height_m: float = 1.75
    mass_kg: float = 75.0
    shoulder_width: float = 0.0
    receiving_arm: str = "right"
    grasp_point_fraction: float = 0.5

    def validate(self) -> None:
        """Raises ConfigError naming the first field out of range."""
        require(np.isfinite(self.height_m) and 0.5 <= self.height_m <= 2.5,
                "height_m", self.height_m, "a body height in [0.5, 2.5] m")
        require(np.isfinite(self.mass_kg) and 10.0 <= self.mass_kg <= 300.0,
                "mass_kg", self.mass_kg, "a body mass in [10, 300] kg")
        require(np.isfinite(self.shoulder_width) and 0.0 <= self.shoulder_width <= 1.0,
                "shoulder_width", self.shoulder_width,
                "0 (derived from the height) or a width in (0, 1] m")
        require(self.receiving_arm in ("right", "left", "auto"), "receiving_arm",
                self.receiving_arm, "'right', 'left' or 'auto'")
        require(np.isfinite(self.grasp_point_fraction)
                and 0.0 <= self.grasp_point_fraction <= 1.0,
                "grasp_point_fraction", self.grasp_point_fraction, "a fraction in [0, 1]")

    def shoulder_width_m(self) -> float:
        """The configured shoulder width, or Winter's 0.259 × height, m."""
        if self.shoulder_width > 0.0:
            return self.shoulder_width
        return WINTER_SHOULDER_WIDTH * self.height_m

    def shoulder_height_m(self) -> float:
        """Height of the shoulder line (the trunk frame) above the floor, m (Winter Fig. 4.1)."""
        return WINTER_SHOULDER_HEIGHT * self.height_m

    def arm(self) -> ArmParams:
        """Both arms are the same: Winter's arm for this height and mass."""
        return arm_params_from_anthropometry(self.height_m, self.mass_kg,
                                             self.grasp_point_fraction)


def receiving_side(body: HumanBodyConfig, p_HtB: np.ndarray | None = None) -> str:
    """Which arm receives: the configured one, or for "auto" the side the robot is on.

    Args:
        body: the configuration.
        p_HtB: the robot position in the trunk frame (needed for "auto"); y > 0 is
            the person's left.
    """
    if body.receiving_arm != "auto":
        return body.receiving_arm
    if p_HtB is None:
        return "right"
    return "left" if float(np.asarray(p_HtB)[1]) > 0.0 else "right"


# --- the receiving arm ---------------------------------------------------------

@dataclass(frozen=True)
class ReceivingArm:
    """The arm that takes the object: its side, its segments and its shoulder
    frame Hs in the trunk frame (`frames.R_HtHs`, `frames.p_HtHs`).

    Built once per run (`receiving_arm`) and passed to each system that reads
    the object in the shoulder frame (the transfer, the supervisor, metrics).
    """

    side: str
    arm: ArmParams
    p_HtHs: np.ndarray  # [m]

    @property
    def R_HtHs(self) -> np.ndarray:
        return frames.R_HtHs

    def shoulder_from_trunk(self, p_HtO: np.ndarray) -> np.ndarray:
        """Hs_p_O of points Ht_p_O (..., 3) [m]."""
        return frames.shoulder_from_trunk(p_HtO, self.p_HtHs)

    def trunk_from_shoulder(self, p_HsO: np.ndarray) -> np.ndarray:
        """Ht_p_O = Ht_p_Hs + R_HtHs Hs_p_O of points (..., 3) [m]."""
        return self.p_HtHs + np.asarray(p_HsO, dtype=float) @ frames.R_HtHs.T


def receiving_arm(body: HumanBodyConfig, side: str) -> ReceivingArm:
    """The `side` arm of `body` ("right" or "left") as a `ReceivingArm`."""
    require(side in frames.SIDES, "side", side, f"one of {frames.SIDES}")
    return ReceivingArm(side, body.arm(), frames.p_HtHs(side, body.shoulder_width_m()))


# --- kinematics ---------------------------------------------------------------

def forward_kinematics(q: np.ndarray, arm: ArmParams) -> np.ndarray:
    """The grasp point in the arm plane (x_Hs, y_Hs), the forward map that Φ_IK of
    (14) inverts; q (..., 2) -> p (..., 2), m."""
    q = np.asarray(q, dtype=float)
    q1, q12 = q[..., 0], q[..., 0] + q[..., 1]
    return np.stack([arm.a1 * np.cos(q1) + arm.a2 * np.cos(q12),
                     arm.a1 * np.sin(q1) + arm.a2 * np.sin(q12)], axis=-1)


def elbow_position(q: np.ndarray, arm: ArmParams) -> np.ndarray:
    """The elbow in the arm plane; q (..., 2) -> (..., 2), m."""
    q = np.asarray(q, dtype=float)
    return arm.a1 * np.stack([np.cos(q[..., 0]), np.sin(q[..., 0])], axis=-1)


def arm_jacobian(q: np.ndarray, arm: ArmParams) -> np.ndarray:
    """J_h = ∂p/∂q of the grasp point, as in (6) and (13); q (..., 2) -> (..., 2, 2).
    (Compiled: `_arm_statics_rows`.)"""
    return _arm_statics(q, arm)[2]


class IkResult(NamedTuple):
    q: np.ndarray  # (..., 2) joint angles, rad
    dq_dp: np.ndarray  # (..., 2, 2)


def inverse_kinematics(p: np.ndarray, arm: ArmParams, elbow_min: float = 0.0,
                       elbow_max: float = np.pi) -> IkResult:
    """Closed-form elbow-down IK of the 2-link arm, eq. (14): q_h = Φ_IK(p).

    Elbow-down is q2 ∈ [0, π] (the human elbow flexes one way; for a hand in
    front, the elbow lies below the shoulder–hand line). Siciliano et al.,
    Sec. 2.12.1: c2 = (|p|² − a1² − a2²)/(2 a1 a2), q2 = acos(c2),
    q1 = atan2(y, x) − atan2(a2 sin q2, a1 + a2 cos q2).

    Never fails: q2 is clipped to [elbow_min, elbow_max] (points the arm cannot
    reach get the nearest elbow angle and the right direction; FK(q) then lies
    on the circle of that elbow angle, on the ray of p). A point at the shoulder
    (|p| = 0) has the direction "down" (x = 0, y < 0).

    Returns:
        q (..., 2), and dq/dp (..., 2, 2): J_h(q)⁻¹ where the elbow angle is
        free; where it is clipped (or sin q2 ≈ 0), q2 is constant and only
        q1 = atan2(y, x) − const varies.
    """
    p = np.asarray(p, dtype=float)
    rows = np.ascontiguousarray(p).reshape(-1, 2)
    q, dq = np.empty(rows.shape), np.empty((rows.shape[0], 2, 2))
    # The arm's constants as numpy formed them (a1 ** 2, (2 a1) a2, ...), so
    # the compiled rows are its values bit for bit.
    _inverse_kinematics_rows(rows, arm.a1, arm.a2, arm.a1 ** 2, arm.a2 ** 2,
                             2.0 * arm.a1 * arm.a2, arm.a1 * arm.a2,
                             float(np.cos(elbow_max)), float(np.cos(elbow_min)), q, dq)
    return IkResult(q.reshape(p.shape), dq.reshape(p.shape + (2,)))


@kernel
def _inverse_kinematics_rows(p, a1, a2, a1_sq, a2_sq, two_a1a2, a1a2, c2_lo, c2_hi, q, dq):
    """`inverse_kinematics` of each row p[i] into q[i], dq[i] (the compiled
    form: one call in place of ~40 numpy calls, ~50 µs, on one point)."""
    for i in range(p.shape[0]):
        x, y = p[i, 0], p[i, 1]
        rho2 = x * x + y * y
        at_origin = rho2 < 1e-24
        if at_origin:
            x, y, rho2 = 0.0, -1e-12, 1e-24
        c2_raw = (rho2 - a1_sq - a2_sq) / two_a1a2
        c2 = c2_lo if c2_raw < c2_lo else (c2_hi if c2_raw > c2_hi else c2_raw)
        q2 = math.acos(c2)
        s2 = math.sin(q2)
        q1 = math.atan2(y, x) - math.atan2(a2 * s2, a1 + a2 * c2)
        q[i, 0], q[i, 1] = q1, q2
        det = a1a2 * s2  # det J_h
        free = c2_raw > c2_lo and c2_raw < c2_hi and abs(det) > 1e-12 and not at_origin
        if free:
            # J⁻¹ = adj(J)/det where the elbow is free.
            s1, c1 = math.sin(q1), math.cos(q1)
            s12, c12 = math.sin(q1 + q2), math.cos(q1 + q2)
            dq[i, 0, 0] = a2 * c12 / det
            dq[i, 0, 1] = a2 * s12 / det
            dq[i, 1, 0] = -(a1 * c1 + a2 * c12) / det
            dq[i, 1, 1] = -(a1 * s1 + a2 * s12) / det
        else:
            # Clipped elbow: dq1/dp = ∂atan2(y, x)/∂p, dq2/dp = 0.
            dq[i, 0, 0] = 0.0 if at_origin else -y / rho2
            dq[i, 0, 1] = 0.0 if at_origin else x / rho2
            dq[i, 1, 0], dq[i, 1, 1] = 0.0, 0.0


# --- statics ------------------------------------------------------------------

def potential_energy(q: np.ndarray, arm: ArmParams) -> np.ndarray:
    """U(q), J, of the two links in gravity (−y_Hs); its gradient is G_h of (6).

    q (..., 2) -> (...).
    """
    q = np.asarray(q, dtype=float)
    y1 = arm.c1 * np.sin(q[..., 0])
    y2 = arm.a1 * np.sin(q[..., 0]) + arm.c2 * np.sin(q[..., 0] + q[..., 1])
    return arm.gravity * (arm.m1 * y1 + arm.m2 * y2)


class VectorWithJacobian(NamedTuple):
    value: np.ndarray  # (..., n)
    jacobian: np.ndarray  # (..., n, m)


def gravity_torques(q: np.ndarray, arm: ArmParams) -> VectorWithJacobian:
    """G_h(q) = ∂U/∂q of eq. (6), N m, and dG_h/dq; q (..., 2) -> (..., 2), (..., 2, 2).

    Gravity acts along −y_Hs (y_Hs = z_Ht = z_W), so with k1 = m1 c1 + m2 a1 and
    k2 = m2 c2: G1 = g (k1 cos q1 + k2 cos(q1+q2)), G2 = g k2 cos(q1+q2).
    (Compiled: `_arm_statics_rows`.)
    """
    G, dG, _ = _arm_statics(q, arm)
    return VectorWithJacobian(G, dG)


def _arm_statics(q: np.ndarray, arm: ArmParams) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(G_h, dG_h/dq, J_h) at q (..., 2): `_arm_statics_rows` over q's rows."""
    q = np.asarray(q, dtype=float)
    rows = np.ascontiguousarray(q).reshape(-1, 2)
    K = rows.shape[0]
    G, dG, J = np.empty((K, 2)), np.empty((K, 2, 2)), np.empty((K, 2, 2))
    _arm_statics_rows(rows, *_statics_constants(arm), G, dG, J)
    return G.reshape(q.shape), dG.reshape(q.shape + (2,)), J.reshape(q.shape + (2,))


def _statics_constants(arm: ArmParams) -> tuple[float, ...]:
    """The arm's constants of `_arm_statics_rows`, formed in the order of
    their written-out expressions (g k2 is (g k2), not g (k2 ·)), so the
    compiled rows equal them bit for bit."""
    g = arm.gravity
    k1 = arm.m1 * arm.c1 + arm.m2 * arm.a1
    k2 = arm.m2 * arm.c2
    return arm.a1, arm.a2, g, k1, k2, g * k2, -g, -g * k2


@kernel
def _arm_statics_rows(q, a1, a2, g, k1, k2, g_k2, neg_g, neg_g_k2, G, dG, J):
    """G_h (6), dG_h/dq and J_h of each row q[i] into G[i], dG[i], J[i]:
    one compiled call in place of ~30 numpy calls on a few angles."""
    for i in range(q.shape[0]):
        s1, c1 = math.sin(q[i, 0]), math.cos(q[i, 0])
        s12, c12 = math.sin(q[i, 0] + q[i, 1]), math.cos(q[i, 0] + q[i, 1])
        G[i, 0] = g * (k1 * c1 + k2 * c12)
        G[i, 1] = g_k2 * c12
        dG[i, 0, 0] = neg_g * (k1 * s1 + k2 * s12)
        dG[i, 0, 1] = neg_g_k2 * s12
        dG[i, 1, 0] = neg_g_k2 * s12
        dG[i, 1, 1] = neg_g_k2 * s12
        J[i, 0, 0] = -a1 * s1 - a2 * s12
        J[i, 0, 1] = -a2 * s12
        J[i, 1, 0] = a1 * c1 + a2 * c12
        J[i, 1, 1] = a2 * c12


def object_weight(object_mass: float, arm: ArmParams) -> np.ndarray:
    """f_o of (6) and (13), the object's weight in the arm plane: (0, −m_o g), N."""
    return np.array([0.0, -float(object_mass) * arm.gravity])


def joint_torques(q: np.ndarray, object_mass: float, arm: ArmParams) -> VectorWithJacobian:
    """The quasi-static joint torques τ_h = G_h(q) − J_h(q)ᵀ f_o, eq. (13), and dτ_h/dq.

    (6) with q̈ = q̇ = 0 (12); f_o the object's weight (0, −m_o g) at the hand.
    q (..., 2) -> τ_h (..., 2) N m, dτ_h/dq (..., 2, 2).
    """
    q = np.asarray(q, dtype=float)
    G, dG, J = _arm_statics(q, arm)
    f_o = object_weight(object_mass, arm)
    tau = G - np.einsum("...ji,j->...i", J, f_o)
    # ∂(Jᵀ f_o)/∂q: with f_o = (0, f_y), (Jᵀ f_o)_i = J[1, i] f_y, and
    # ∂J[1, 0]/∂q = J[0, :], ∂J[1, 1]/∂q = (J[0, 1], J[0, 1]).
    f_y = f_o[1]
    dJtf = np.empty(q.shape[:-1] + (2, 2))
    dJtf[..., 0, :] = f_y * J[..., 0, :]
    dJtf[..., 1, 0] = f_y * J[..., 0, 1]
    dJtf[..., 1, 1] = f_y * J[..., 0, 1]
    return VectorWithJacobian(tau, dG - dJtf)


# --- the workspace ------------------------------------------------------------

def workspace_radii(arm: ArmParams, elbow_margin: float = 0.0) -> tuple[float, float]:
    """(inner, outer) radii of the annulus the hand reaches with q2 in [m, π − m], m.

    Sec. III-C.1: the workspace of (15); with m = 0 the inner radius |a1 − a2| is
    the bound of (17).
    """
    def radius(q2):
        return float(np.sqrt(arm.a1 ** 2 + arm.a2 ** 2 + 2 * arm.a1 * arm.a2 * np.cos(q2)))
    return radius(np.pi - elbow_margin), radius(elbow_margin)


def project_to_workspace(p: np.ndarray, arm: ArmParams, elbow_margin: float = 0.0,
                         smoothing: float = 0.0) -> VectorWithJacobian:
    """The closest reachable point of the FRONT half-annulus (Sec. III-C.1), and its Jacobian.

    Steps, each with its exact derivative:
    1. Behind the shoulder (x < 0): x is clamped to 0, keeping the height y. The
       paper keeps only the front half of the annulus; clamping x is the nearest
       point of the front half-plane, is continuous across x = 0, and keeps the
       height, so the torques still see (and can reduce) how high the object is.
       (Mirroring to the front would reward a point behind the back as much as
       the same point in front.)
    2. Radially (along the ray from the shoulder) onto the annulus
       [r_in, r_out] = `workspace_radii(arm, elbow_margin)`: a point outside
       lands on the outer circle, a point inside the inner circle on the inner
       circle (the inner circle is kept out by constraint (17); this clamp only
       keeps the IK defined during infeasible solver iterates). A point exactly
       at the shoulder goes "down", (0, −r_in).
    3. Smoothing (smoothing = w > 0, optional): the outer clamp is replaced by a
       C² saturation of the radius, ρ' = ρ for ρ ≤ r_out − w and
       ρ' = r_s + w u/√(1+u²), u = (ρ − r_s)/w, r_s = r_out − w, beyond: ρ' < r_out
       tends to r_out far away, and its slope (1+u²)^(−3/2) stays > 0, so the
       torques keep a (small) radial gradient outside the workspace, where the
       exact projection has none.

    Args:
        p: points in the arm plane (x_Hs, y_Hs), (..., 2), m.
        arm: the arm.
        elbow_margin: rad, sets the radii (see ergonomics.ErgonomicsConfig.elbow_margin).
        smoothing: w, m (0 = exact projection).

    Returns:
        p_proj (..., 2) and dp_proj/dp (..., 2, 2).
    """
    p = np.asarray(p, dtype=float)
    r_in, r_out = workspace_radii(arm, elbow_margin)
    if not (0.0 <= smoothing < r_out - r_in):
        raise ConfigError("smoothing", smoothing, f"a width in [0, {r_out - r_in:.4f}) m")
    # Compiled: the supervisor and the object's transfer project one point
    # at every step, where numpy's ~25 calls on 2-vectors cost ~0.1 ms.
    rows = np.ascontiguousarray(p).reshape(-1, 2)
    p_proj = np.empty(rows.shape)
    J = np.empty((rows.shape[0], 2, 2))
    _project_to_workspace_rows(rows, r_in, r_out, float(smoothing), p_proj, J)
    return VectorWithJacobian(p_proj.reshape(p.shape), J.reshape(p.shape + (2,)))


@kernel
def _project_to_workspace_rows(p, r_in, r_out, smoothing, p_proj, J):
    """`project_to_workspace` of each row p[i] (x_Hs, y_Hs) onto the annulus
    [r_in, r_out] (steps 1–3 there), into p_proj[i] and J[i] = ∂p_proj/∂p."""
    r_s = r_out - smoothing
    for i in range(p.shape[0]):
        behind = p[i, 0] < 0.0
        u0, u1 = (0.0 if behind else p[i, 0]), p[i, 1]
        rho = math.sqrt(u0 * u0 + u1 * u1)
        at_origin = rho < 1e-12
        safe_rho = 1.0 if at_origin else rho
        n0, n1 = (0.0, -1.0) if at_origin else (u0 / safe_rho, u1 / safe_rho)
        # The radius map ρ -> ρ' and its slope.
        if rho > r_s:
            if smoothing > 0.0:
                s = (rho - r_s) / smoothing
                rho_p = r_s + smoothing * s / math.sqrt(1.0 + s * s)
                drho_p = (1.0 + s * s) ** -1.5
            else:
                rho_p, drho_p = r_out, 0.0
        else:
            rho_p, drho_p = rho, 1.0
        if rho < r_in:
            rho_p, drho_p = r_in, 0.0
        p_proj[i, 0], p_proj[i, 1] = rho_p * n0, rho_p * n1
        # d(ρ' n)/du = ρ'(ρ) n nᵀ + (ρ'/ρ)(I − n nᵀ); du/dp drops x behind.
        if at_origin:
            J[i, :, :] = 0.0
            continue
        scale = rho_p / safe_rho
        m00, m01, m11 = n0 * n0, n0 * n1, n1 * n1
        J[i, 0, 0] = 0.0 if behind else drho_p * m00 + scale * (1.0 - m00)
        J[i, 1, 0] = 0.0 if behind else drho_p * m01 + scale * (0.0 - m01)
        J[i, 0, 1] = drho_p * m01 + scale * (0.0 - m01)
        J[i, 1, 1] = drho_p * m11 + scale * (1.0 - m11)


def in_front_workspace(p: np.ndarray, arm: ArmParams, elbow_margin: float = 0.0) -> np.ndarray:
    """True where p (..., 2) lies in the front half-annulus (x ≥ 0, r_in ≤ |p| ≤ r_out)
    of Sec. III-C.1."""
    p = np.asarray(p, dtype=float)
    r_in, r_out = workspace_radii(arm, elbow_margin)
    rho = np.linalg.norm(p, axis=-1)
    return (p[..., 0] >= 0.0) & (rho >= r_in) & (rho <= r_out)
