# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # 2. The person's arm: inverse kinematics, joint torques, the torque map
#
# The NMPC chooses *where* to hand the tool over by the effort the person
# needs to hold it there (Sec. III-C). The receiving arm is a 2-link planar
# arm in the vertical plane through the shoulder (frame Hs: x_Hs forward,
# y_Hs up; the arm moves in the x–y plane of Hs, z_Hs = −y_Ht is the plane's
# normal). For an object O at p_HsO:
#
# * project it onto the arm plane (drop z; its distance to the plane is
#   y_z, eq. 16) and, if unreachable, radially onto the front half-annulus;
# * closed-form elbow-down inverse kinematics q_h = Φ_IK(p), eq. (14);
# * the quasi-static torques τ_h = G_h(q_h) − J_h(q_h)ᵀ f_o, eq. (13)
#   (eq. 6 with q̇ = q̈ = 0, eq. 12), f_o the object's weight — together
#   eq. (15);
# * plus the handover-distance barrier y_ho = b / (d_ho − d_ref), eq. (18).
#
# The arm (IK, torques, workspace) lives in `handover.human.arm`, the ergonomic
# outputs built on it (y_e, the torque map) in `handover.human.ergonomics`
# (pure numpy, batched, with analytic Jacobians the NMPC uses). This tutorial evaluates it at one object
# position, checks the torques against a hand-written moment balance, and
# draws Fig. 6's colour map Σ|τ_h| with that position marked.

# %%
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from handover.human import arm as human_arm  # noqa: E402
from handover.human import ergonomics as human_ergonomics  # noqa: E402
from handover.utils import models_dir  # noqa: E402

SHORT = os.environ.get("HANDOVER_TUTORIAL_SHORT") == "1"
OUT = Path(os.environ.get("HANDOVER_TUTORIAL_OUT", models_dir().parent / "out" / "tutorials"))
OUT = OUT / "02_human_arm"
OUT.mkdir(parents=True, exist_ok=True)
np.set_printoptions(precision=4, suppress=True)

# %% [markdown]
# ## The arm from anthropometry
#
# `HumanBodyConfig` (height, mass, which arm receives) gives the link
# lengths, masses and centres of mass from Winter's anthropometric tables.
# The reachable set is the annulus between |a1 − a2| and a1 + a2; only its
# front half counts (Sec. III-C).

# %%
body = human_arm.HumanBodyConfig(height_m=1.75, mass_kg=75.0, receiving_arm="right")
arm = body.arm()
object_mass = 0.25  # kg, the paper's tool (IV-B)
r_in, r_out = human_arm.workspace_radii(arm)
print(f"a1 = {arm.a1:.3f} m, a2 = {arm.a2:.3f} m, m1 = {arm.m1:.2f} kg, "
      f"m2 = {arm.m2:.2f} kg, c1 = {arm.c1:.3f} m, c2 = {arm.c2:.3f} m")
print(f"workspace annulus: {r_in:.3f} m … {r_out:.3f} m; shoulder width "
      f"{body.shoulder_width_m():.3f} m")

# %% [markdown]
# ## One object position
#
# Choose the object in the *trunk* frame Ht (middle of the shoulders, x
# forward, y left, z up): 55 cm ahead, in front of the right shoulder,
# 25 cm below the shoulder line. The receiving arm's `shoulder_from_trunk`
# moves it into the right shoulder's frame Hs.

# %%
p_HtO = np.array([0.55, -body.shoulder_width_m() / 2, -0.25])  # m, chosen
side = "right"
p_HsO = human_arm.receiving_arm(body, side).shoulder_from_trunk(p_HtO)
print("p_HsO =", p_HsO, "(x forward, y up, z off the arm plane)")

p_plane, _ = human_arm.project_to_workspace(p_HsO[:2], arm)
q, _ = human_arm.inverse_kinematics(p_plane, arm)  # eq. (14)
print(f"IK (14): q1 = {np.degrees(q[0]):.1f}°, q2 = {np.degrees(q[1]):.1f}° (elbow-down q2 ≥ 0)")
np.testing.assert_allclose(human_arm.forward_kinematics(q, arm), p_plane, atol=1e-12)

tau, _ = human_arm.joint_torques(q, object_mass, arm)  # eq. (13)
print(f"τ_h (13) = {tau} N m (shoulder, elbow)")

# %% [markdown]
# **Check by hand.** Holding still, each joint carries the moment of
# everything beyond it: the elbow the forearm (m2 at c2) and the object
# (m_o at a2); the shoulder also the upper arm (m1 at c1) and, at a1, the
# forearm and the object. Gravity is along −y_Hs, so the lever arms are the
# horizontal distances, cos q1 and cos(q1 + q2):

# %%
g = arm.gravity
c1, c12 = np.cos(q[0]), np.cos(q[0] + q[1])
tau_elbow = g * (arm.m2 * arm.c2 + object_mass * arm.a2) * c12
tau_shoulder = g * ((arm.m1 * arm.c1 + (arm.m2 + object_mass) * arm.a1) * c1
                    + (arm.m2 * arm.c2 + object_mass * arm.a2) * c12)
print(f"by hand: τ = [{tau_shoulder:.4f}, {tau_elbow:.4f}] N m")
np.testing.assert_allclose(tau, [tau_shoulder, tau_elbow], rtol=1e-12)

# %% [markdown]
# The NMPC's ergonomic output y_e = [τ_h, y_z, y_ho] (eq. 22d) at this
# position, with the default d_ref of the controller (0.5 m). y_ho is large
# when the object is only a little farther than d_ref from the shoulder's
# vertical line and small far away: squared in the cost, it keeps the object
# out beyond d_ref while the torques pull it in.

# %%
erg = human_ergonomics.ErgonomicsConfig(d_ref=0.5)
y_e, dy_e = human_ergonomics.ergonomic_outputs(p_HsO, object_mass, arm, erg)
print(f"y_e (22d) = τ_h {y_e[:2]}, y_z {y_e[2]:.3f} m, y_ho {y_e[3]:.4f}")
print("∂y_e/∂p_HsO (analytic, what the NMPC linearizes) =\n", dy_e)

# %% [markdown]
# ## The torque map (Fig. 6's colour map)
#
# `torque_map` evaluates Σ|τ_h| = |τ1| + |τ2| on a grid of the arm plane.
# The global minima are the arm hanging down (τ ≈ 0): the paper rules them
# out with y_ho and the visibility task, so the robot settles at a low-effort
# place *in front*. The white circles bound the workspace; the red cross is
# our object, the star the least-effort point in front beyond d_ref.

# %%
resolution = 0.02 if SHORT else 0.005  # m
r = arm.reach
tmap = human_ergonomics.torque_map(arm, object_mass, x_range=(0.0, r + 0.05),
                                   y_range=(-r - 0.05, r + 0.05), resolution=resolution)
X, Y = np.meshgrid(tmap.x, tmap.y)
d_ho = np.abs(X)  # in the plane (z = 0) the distance to y_Hs is |x|
candidates = tmap.reachable & (d_ho > erg.d_ref)
i_best = np.unravel_index(np.argmin(np.where(candidates, tmap.total, np.inf)),
                          tmap.total.shape)
print(f"least Σ|τ_h| in front beyond d_ref: {tmap.total[i_best]:.2f} N m at "
      f"x = {tmap.x[i_best[1]]:.2f}, y = {tmap.y[i_best[0]]:.2f} m; "
      f"at our object: {np.abs(tau).sum():.2f} N m")

fig, ax = plt.subplots(figsize=(6.5, 6.0))
mesh = ax.pcolormesh(tmap.x, tmap.y, np.where(tmap.reachable, tmap.total, np.nan),
                     shading="auto", cmap="viridis")
fig.colorbar(mesh, ax=ax, label="Σ|τ_h| [N m]")
theta = np.linspace(-np.pi / 2, np.pi / 2, 100)
for radius in (r_in, r_out):
    ax.plot(radius * np.cos(theta), radius * np.sin(theta), "w-", lw=0.8)
ax.axvline(erg.d_ref, color="w", ls=":", lw=1.0, label="d_ref")
elbow = human_arm.elbow_position(q, arm)
ax.plot([0, elbow[0], p_plane[0]], [0, elbow[1], p_plane[1]], "-o", color="#ffb000",
        lw=2.5, ms=4, label="arm at q_h = Φ_IK(p_O)")
ax.plot(*p_plane, "x", color="#ff4d4d", ms=12, mew=3, label="object p_O (chosen)")
ax.plot(tmap.x[i_best[1]], tmap.y[i_best[0]], "*", color="w", ms=14,
        label="least effort beyond d_ref")
ax.set_aspect("equal")
ax.set_xlabel("x_Hs [m] (forward)")
ax.set_ylabel("y_Hs [m] (up)")
ax.set_title("right arm: Σ|τ_h| to hold a 0.25 kg object (eqs. 13–15)")
ax.legend(loc="upper right", fontsize=8, facecolor="0.75")
path = OUT / "torque_map.png"
fig.savefig(path, dpi=120, bbox_inches="tight")
plt.close(fig)
print("wrote", path)

# %% [markdown]
# **Try:** a heavier tool (`object_mass = 1.0`) moves the low-effort region
# closer to the body; a point outside the annulus (e.g. p_HtO x = 1.0) is
# projected radially onto the outer circle by `project_to_workspace`, which is
# how the NMPC sees the torques while it is still far away.
