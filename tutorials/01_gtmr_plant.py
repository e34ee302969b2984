# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # 1. The GTMR plant: allocation, hover, an open-loop manoeuvre
#
# The robot of the paper (Sec. II-A) is a *generically-tilted multi-rotor*
# (GTMR): one rigid body of mass m and inertia J, pushed by n ≥ 4 rotors
# placed and tilted anyhow. Its state (eq. 1) is
# x_r = [p_B, q_B, v_B, ω_B, γ] ∈ R^(13+n): position, unit quaternion
# (w first), velocity, body rates, and the n rotor thrusts γ. The input is the
# thrust rate, γ̇ = u_r (eq. 2), and the body obeys eq. (3c):
#
#     m p̈ = −m g z_W + R_B G_f γ + (object's weight),
#     J ω̇ = −ω × J ω + G_τ γ + (object's moment).
#
# G_f and G_τ (3 × n) are the *allocation matrices*. This tutorial
#
# 1. loads a robot and prints G_f, G_τ and the rank of [G_f; G_τ];
# 2. computes the hover thrusts and checks them by hand;
# 3. evaluates the `GtmrPlant` system's time derivatives at hover;
# 4. flies the open-loop manoeuvre of `handover demo` and saves the Meshcat
#    replay (`replay.html`, opens offline in a browser).
#
# Run it as a script (`.venv/bin/python tutorials/01_gtmr_plant.py`) or open
# it as a notebook (the `# %%` cells). Outputs go to
# `out/tutorials/01_gtmr_plant/`.

# %%
import json
import os
from pathlib import Path

import numpy as np
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from handover.config import load_config
from handover.apps.gtmr_demo import GtmrDemoScenario, default_scenario_file, run
from handover.robot.model import GRAVITY, gtmr_dynamics, hover_gamma, hover_state
from handover.robot.rotors import rotor_rate_bounds
from handover.robot.plant import GtmrPlant
from handover.robot.config import load_robot
from handover.utils import models_dir
from handover.cli import limit_blas_threads

limit_blas_threads()  # small matrices: one BLAS thread is faster (handover.cli)

# HANDOVER_TUTORIAL_SHORT=1 (the test) flies only the first 2 s of the manoeuvre.
SHORT = os.environ.get("HANDOVER_TUTORIAL_SHORT") == "1"
OUT = Path(os.environ.get("HANDOVER_TUTORIAL_OUT", models_dir().parent / "out" / "tutorials"))
OUT = OUT / "01_gtmr_plant"
OUT.mkdir(parents=True, exist_ok=True)
np.set_printoptions(precision=4, suppress=True)

# %% [markdown]
# ## The allocation matrices G_f, G_τ
#
# A robot is an SDF file (geometry, mass, inertia, one frame `rotor_i` per
# rotor whose +z is the thrust axis) plus a YAML file (spin directions, the
# drag-to-thrust ratio c_i, the thrust limits of eq. 20, the object's mass).
# `load_robot` reads both; `RobotConfig.params()` computes, for rotor i at
# p_i with unit axis a_i (`robot.model.allocation_matrices`),
#
#     G_f[:, i] = a_i,    G_τ[:, i] = p_i × a_i + spin_i c_i a_i.
#
# The paper's quadrotor is *collinear*: every a_i = z_B, so G_f has rank 1
# and [G_f; G_τ] rank 4 — it can push only along z_B and must tilt to move
# sideways. The tilted hexarotor has rank 6: it is *fully actuated*.

# %%
for name in ("quadrotor", "hexarotor"):
    params = load_robot(name).params()
    A = params.allocation  # [G_f; G_τ], 6 x n
    print(f"--- {name}: n = {params.n} rotors, m = {params.mass:.3f} kg, "
          f"object m_o = {params.object_mass} kg")
    print("G_f =\n", params.G_f)
    print("G_tau =\n", params.G_tau)
    print(f"rank G_f = {np.linalg.matrix_rank(params.G_f)}, "
          f"rank [G_f; G_tau] = {np.linalg.matrix_rank(A)}")

# %% [markdown]
# ## Hover
#
# A level hover at rest needs v̇ = 0 and ω̇ = 0 in (3c): the thrusts must
# carry robot *and* object, Σ_i (G_f γ)_z = (m + m_o) g, and cancel the
# object's moment (it hangs on a stick in front, 45° off the arms, IV-B).
# `hover_gamma` solves [G_f; G_τ] γ = wrench (least norm). We check the
# total thrust by hand and that `gtmr_dynamics` (eqs. 2–3) gives ẋ = 0 there.

# %%
params = load_robot("quadrotor").params()
gamma = hover_gamma(params)
print("hover thrusts γ [N]:", gamma)
print(f"Σ γ = {gamma.sum():.4f} N; (m + m_o) g = "
      f"{(params.mass + params.object_mass) * GRAVITY:.4f} N")
print("bounds (20a):", params.gamma_min, "…", params.gamma_max)
# The thrust-rate bounds (20b) follow the motor model (γ = c_f ω², ω̇ bounded):
# they grow with √γ, so at hover they differ per rotor.
print("rate bounds (20b) at hover [N/s]:", *rotor_rate_bounds(gamma, params))
x_hover = hover_state(params, p_WB=(0.0, 0.0, 1.5))
xdot = gtmr_dynamics(x_hover, np.zeros(params.n), params)
print("max |ẋ| at hover with u_r = 0:", np.abs(xdot).max())
assert np.abs(xdot).max() < 1e-9

# %% [markdown]
# ## The same numbers through the Drake system
#
# `GtmrPlant` wraps `gtmr_dynamics` as a LeafSystem with continuous state
# (input port `u_r`, outputs `state`, `pose`, `rotor_saturation`). Wiring a
# constant u_r = 0 and asking the Diagram for its time derivatives is the
# standard way to check a plant (`EvalTimeDerivatives`). Now perturb one
# thrust by +0.1 N: the body gets a linear and an angular acceleration, the
# columns of G_f and G_τ of that rotor divided by m and J.

# %%
builder = DiagramBuilder()
plant = builder.AddNamedSystem("gtmr", GtmrPlant(params))
zero = builder.AddNamedSystem("u_r", ConstantVectorSource(np.zeros(params.n)))
builder.Connect(zero.get_output_port(), plant.get_u_r_input_port())
diagram = builder.Build()
context = diagram.CreateDefaultContext()
plant_context = plant.GetMyMutableContextFromRoot(context)
x = x_hover.copy()
x[13] += 0.1  # γ_0 + 0.1 N
plant.set_state(plant_context, x)
xdot = diagram.EvalTimeDerivatives(context).CopyToVector()
view = plant.StateView(xdot)  # namedview: xdot.v_WB_z is dv_z/dt, etc.
print(f"v̇_z = {view.v_WB_z:.4f} m/s² (0.1 / m = {0.1 / params.mass:.4f})")
print("ω̇_B =", xdot[10:13], " J⁻¹ G_τ[:, 0] 0.1 =",
      params.inertia_inv @ params.G_tau[:, 0] * 0.1)

# %% [markdown]
# ## An open-loop manoeuvre, recorded in Meshcat
#
# `handover.apps.gtmr_demo` computes a thrust-rate profile u_r(t) *before* the
# run, from the model alone: it scripts an attitude (pitch to accelerate,
# pitch back to brake, yaw turns), inverts (3c) for the body wrench and the
# allocation for γ(t), and feeds γ̇ to the plant with no feedback. Hover 1 s,
# a leg forward, turn round, a leg back, turn round, hover: 11 s. The robot
# returns to within millimetres of its start — the model and the plant are
# the same equations. `run` records the flight in Meshcat and writes
# `replay.html`, `thrusts.png` (γ against its bounds) and `summary.json`.

# %%
scenario = load_config(GtmrDemoScenario, filename=default_scenario_file(),
                       name="gtmr_quadrotor")
if SHORT:
    scenario.duration = 2.0  # hover, then the start of the first leg
summary = run(scenario=scenario, out_dir=OUT)
print(json.dumps({k: summary[k] for k in ("simulated_time_s", "end_distance_from_start_m",
                                          "farthest_from_start_m", "max_tilt_deg",
                                          "gamma_range_N")}, indent=1))
print(f"open {OUT / 'replay.html'} in a browser (it plays itself; offline).")

# %% [markdown]
# **Try:** `name="gtmr_hexarotor"` flies the tilted hexarotor through the
# same script; `scenario.tilt_max_deg = 25` makes the legs faster — watch
# `thrusts.png` approach γ_max.
