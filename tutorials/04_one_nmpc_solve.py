# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # 4. One NMPC solve: the cost terms, the predicted path, what each weight does
#
# The controller (Sec. III) solves, every 10 ms, the optimal control problem
# (23): over N shooting intervals of a horizon T, with the state
# x = [x_r, x_h] (eq. 10) propagated by RK4 on the robot's model (2)–(3)
# *and* the person's constant-velocity model (5),
#
#     min Σ_k Σ_j ‖y_j,k − y_j,k^r‖²_Wj + Σ_k ‖u_k‖²_Wu            (23a)
#
# where the outputs are y = [y_m, y_s, y_e, y_v] (eq. 21): the motion task in
# the trunk frame (22a, via eqs. 7–9), the safety barrier (11), the
# ergonomics (22d: τ_h of eq. 15, y_z of 16, y_ho of 18) and the visibility
# 1 − cβ (22c); subject to thrust and thrust-rate bounds (23e)–(23f), the
# inner circle of the arm's workspace (23g) and the camera's FoV (23h)–(23i).
#
# Here we solve it *once*, on a fixed state, outside any Diagram:
# `OcpEvaluator` holds the OCP's functions; `RtiSolver` does one
# Gauss–Newton SQP step (a condensed QP) per call — the real-time iteration
# the closed loop uses; iterating it to convergence gives the full solution.
# Then we change the weights W_j and look at what changes.

# %%
import dataclasses
import os
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from handover import frames  # noqa: E402
from handover.human import ergonomics as human_ergonomics  # noqa: E402
from handover.control.ipopt import IpoptSingleShootingSolver  # noqa: E402
from handover.control.ocp import OcpEvaluator, OcpParameters  # noqa: E402
from handover.control.rti import RtiSolver  # noqa: E402
from handover.control.weights import NmpcConfig, default_phase_weights  # noqa: E402
from handover.control import ocp_terms as ot  # noqa: E402
from handover.perception.camera import CameraConfig, fov_angles  # noqa: E402
from handover.sim.diagram import robot_initial_state  # noqa: E402
from handover.task.motion_plan import MotionPlan, PlannerConfig, approach_waypoints  # noqa: E402
from handover.phases import Phase  # noqa: E402
from handover.robot.config import load_robot  # noqa: E402
from handover.rotations import quat_from_yaw, quat_multiply  # noqa: E402
from handover.utils import models_dir  # noqa: E402
from handover.cli import limit_blas_threads  # noqa: E402

limit_blas_threads()  # small matrices: one BLAS thread is faster (handover.cli)

SHORT = os.environ.get("HANDOVER_TUTORIAL_SHORT") == "1"
OUT = Path(os.environ.get("HANDOVER_TUTORIAL_OUT", models_dir().parent / "out" / "tutorials"))
OUT = OUT / "04_one_nmpc_solve"
OUT.mkdir(parents=True, exist_ok=True)
np.set_printoptions(precision=3, suppress=True)

# %% [markdown]
# ## The fixed state and the parameters of the solve
#
# The person stands at the origin (shoulders at 1.43 m), facing +x, and
# walks forward at 0.3 m/s: that u_h is the parameter p of (23c), so the
# prediction moves the person along the horizon. The robot hovers 2.5 m away,
# behind and to the left (p_HtB in the trunk frame), its camera turned 20°
# away from the person (still inside the FoV). The motion reference y_m^r comes from the planner's spline
# (Sec. IV-A: onto the navigation circle, round to the front), sampled at the
# N + 1 nodes — it lives in F_Ht, so it walks with the person.

# %%
params = load_robot("quadrotor").params()
alpha_h, alpha_v = fov_angles(CameraConfig())
config = NmpcConfig()  # N = 20, T = 1 s, the default weights per phase
N, h = config.horizon_steps, config.step
x_h0 = np.array([0.0, 0.0, 1.43, 0.0])
u_h = np.array([0.3, 0.0, 0.0, 0.0])  # m/s forward, no turning
p_HtB0 = np.array([-1.5, 2.0, -0.1])
x_r0 = robot_initial_state(params, x_h0, p_HtB0)  # level hover, camera on the trunk
x_r0[3:7] = quat_multiply(quat_from_yaw(np.radians(20.0)), x_r0[3:7])  # turn it 20° away
x0 = np.concatenate([x_r0, x_h0])
plan = MotionPlan(approach_waypoints(p_HtB0, PlannerConfig()), 0.0, 0.6)
reference = plan.reference(h * np.arange(N + 1))  # (N+1, 13), layout frames.YM_*
print(f"N = {N}, T = {config.horizon_time} s, nx = {x0.size}; "
      f"reference from {reference[0, :3]} to {reference[-1, :3]} (F_Ht, m)")


def solve(config, phase=Phase.APPROACH, x0=x0, reference=reference, iterations=None):
    """RTI iterated to convergence from a hover guess; returns (result, evaluator, p)."""
    ev = OcpEvaluator(params, config, alpha_h, alpha_v, side="right")
    p = OcpParameters(x0, u_h, reference, phase)
    X, U = ev.hover_guess(x0, u_h)
    rti = RtiSolver(ev)
    for _ in range(iterations or (8 if SHORT else 25)):
        result = rti.solve(p, X, U)
        assert result.success, result.status
        step = np.abs(result.U - U).max()
        X, U = result.X, result.U
        if step < 1e-3:
            break
    # The plan's true (nonlinear) cost: simulate the inputs and evaluate (23a).
    X_true = ev.simulate(x0, result.U, u_h)
    cost, per = ev.cost(X_true, result.U, p)
    return dataclasses.replace(result, X=X_true, cost=cost, cost_terms=per), ev, p


t0 = time.perf_counter()
result, ev, p = solve(config)
print(f"converged RTI: {time.perf_counter() - t0:.2f} s wall; one RTI step takes "
      f"{1e3 * result.solve_time:.1f} ms")
print(f"cost (23a) = {result.cost:.3f}:",
      {k: round(v, 4) for k, v in result.cost_terms.items()})
print("largest constraint violation per group:",
      {k: f"{v:.1e}" for k, v in ev.violations(result.X, result.U, p).items()})

# %% [markdown]
# The APPROACH weights (III-C): motion, safety and visibility on; the
# ergonomic terms off (their cost is 0 above). Each `TaskWeights` lists the
# diagonal of W_j; `NmpcConfig.phase_weights` holds one set per phase.

# %%
for phase in ("APPROACH", "REACH"):
    print(phase, config.phase_weights[phase])

# %% [markdown]
# ## The predicted path
#
# Left: in the trunk frame F_Ht, where the reference lives. Right: the top
# view in the world, with the person's predicted walk (the x_h part of the
# predicted state). The robot does not fly the reference's shape in W: it
# flies it *relative to the moving person*. Third panel: cβ over the
# horizon — the camera, turned 20° away at the start, comes back to the
# person.


# %%
def relative_path(X):
    return frames.trunk_relative_pose(X)[0]  # Ht_p_B at every node (7)


def plot_paths(results, path):
    fig, (a0, a1, a2) = plt.subplots(1, 3, figsize=(16, 5.2))
    a0.plot(reference[:, 0], reference[:, 1], "--", color="#8ecae6", lw=2, label="y_m^r")
    for label, (res, _ev, _p) in results.items():
        rel = relative_path(res.X)
        a0.plot(rel[:, 0], rel[:, 1], ".-", label=label)
        a1.plot(res.X[:, 0], res.X[:, 1], ".-", label=label)
        c_beta = ot.visibility_output(res.X, params.p_BS, params.R_BS)[2]
        a2.plot(h * np.arange(N + 1), c_beta, ".-", label=label)
    x_h = results[next(iter(results))][0].X[:, -4:]
    a1.plot(x_h[:, 0], x_h[:, 1], "-", color="#d62728", lw=2, label="person (predicted)")
    for ax, title, xl, yl in ((a0, "in F_Ht (relative)", "x_Ht [m]", "y_Ht [m]"),
                              (a1, "top view in W", "x_W [m]", "y_W [m]")):
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.set_title(title)
        ax.set_xlabel(xl)
        ax.set_ylabel(yl)
        ax.legend(fontsize=7, loc="best")
    a2.set_title("visibility cβ along the horizon (1: trunk on the optical axis)")
    a2.set_xlabel("t [s] (node time)")
    a2.set_ylabel("cβ")
    a2.grid(alpha=0.3)
    a2.legend(fontsize=7, loc="best")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


print("wrote", plot_paths({"default weights": (result, ev, p)}, OUT / "predicted_path.png"))

# %% [markdown]
# ## What each weight does
#
# Re-solve from the same state with one weight changed, and compare:
#
# * **attitude 0** — the motion task's quaternion weights off: only the
#   visibility term (and the velocity terms) turns the camera back to the
#   person;
# * **attitude 0, visibility 0** — now nothing turns the camera to the
#   person: cβ (1 = the trunk on the optical axis) stays low along the
#   horizon; only the FoV *constraint* (23h)–(23i), which is not a weight,
#   keeps the trunk in the image.
# * **motion ×0.1** — the reference is only loosely tracked: larger
#   distance to y_m^r.
# * **u_r ×100** — thrust rates cost more: gentler rotor commands, slower
#   response.
#
# Printed per variant: the mean distance of the predicted path to the
# reference, the mean cβ and its value at the last node, the largest |γ̇|, and the cost per term.


# %%
def with_weights(**changes):
    """The config with the APPROACH weights changed (TaskWeights field -> value)."""
    weights = default_phase_weights()
    weights["APPROACH"] = dataclasses.replace(weights["APPROACH"], **changes)
    return dataclasses.replace(config, phase_weights=weights)


base = config.phase_weights["APPROACH"]
variants = {
    "default weights": config,
    "attitude 0": with_weights(motion=base.motion[:3] + [0.0] * 4 + base.motion[7:]),
    "attitude 0, vis. 0": with_weights(motion=base.motion[:3] + [0.0] * 4 + base.motion[7:],
                                       visibility=0.0),
    "motion x0.1": with_weights(motion=[0.1 * w for w in base.motion]),
    "u_r x100": with_weights(u_r=100 * base.u_r),
}
results = {"default weights": (result, ev, p)}
results.update({k: solve(c) for k, c in variants.items() if k != "default weights"})
print(f"{'variant':>18} {'|p - p_ref| [m]':>16} {'mean cβ':>8} {'cβ at N':>8} {'max|γ̇| [N/s]':>14}  cost terms")
for label, (res, _ev, _p) in results.items():
    err = np.linalg.norm(relative_path(res.X) - reference[:, :3], axis=1).mean()
    c_beta = ot.visibility_output(res.X, params.p_BS, params.R_BS)[2]
    print(f"{label:>18} {err:16.3f} {c_beta.mean():8.4f} {c_beta[-1]:8.4f} {np.abs(res.U).max():14.2f}  "
          f"{ {k: round(v, 3) for k, v in res.cost_terms.items()} }")
print("wrote", plot_paths(results, OUT / "weights_compared.png"))

# %% [markdown]
# ## The ergonomic terms (REACH)
#
# In REACH the motion task's pose weights are 0 (III-C, IV-D) and the
# ergonomic outputs y_e take over: they pull the object O (on its stick in
# front of the robot) to where the person's arm holds it with little torque
# (tutorial 2), while y_ho keeps it beyond d_ref and the safety barrier keeps
# the robot beyond d_g. Start the robot in front of the person, at the end of
# the approach, and compare the sum of joint torques at the last node with
# the ergonomic weights on and off.

# %%
p_HtB_front = np.array([1.3, -0.1, -0.3])
x0_front = np.concatenate([robot_initial_state(params, x_h0, p_HtB_front), x_h0])
hold = MotionPlan(p_HtB_front[None, :], 0.0, 0.6).reference(h * np.arange(N + 1))
no_erg = dataclasses.replace(
    config, phase_weights={**default_phase_weights(),
                           "REACH": dataclasses.replace(config.phase_weights["REACH"],
                                                        ergonomics=[0.0] * 5)})
arm = config.body.arm()
for label, cfg in (("ergonomics on", config), ("ergonomics off", no_erg)):
    res, ev_r, p_r = solve(cfg, Phase.REACH, x0=x0_front, reference=hold)
    receiving = ev_r.receiving_arm(x0_front)
    p_HsO = frames.object_in_shoulder(res.X, params.p_BO, receiving.p_HtHs, frames.R_HtHs)[0]
    tau = human_ergonomics.torques_at_object(p_HsO, params.object_mass, arm,
                                             config.ergonomics)[0]
    print(f"{label:>15}: object at the last node p_HsO = {p_HsO[-1]}, "
          f"Σ|τ_h| {np.abs(tau[0]).sum():.2f} -> {np.abs(tau[-1]).sum():.2f} N m")

# %% [markdown]
# ## Cross-check with IPOPT
#
# The same OCP solved by Drake's `IpoptSolver` (`IpoptSingleShootingSolver`:
# the inputs as decision variables, the states simulated, analytic
# gradients); `NmpcConfig(solver="ipopt")` would use it in the closed loop.
# It reaches the cost of the converged RTI, in seconds instead of a few tens
# of milliseconds per RTI step (skipped in short mode).

# %%
if not SHORT:
    t0 = time.perf_counter()
    ipopt = IpoptSingleShootingSolver(ev).solve(p, *ev.hover_guess(x0, u_h))
    print(f"IPOPT: {ipopt.status}, cost {ipopt.cost:.5f} (RTI {result.cost:.5f}), "
          f"{time.perf_counter() - t0:.1f} s wall")
