# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # 5. The closed-loop approach, with and without human-motion prediction
#
# The NMPC's model contains the person: the state x = [x_r, x_h] (eq. 10)
# includes the trunk, propagated over the horizon by the constant-velocity
# model ẋ_h = u_h (eq. 5), with u_h from the human filter as a parameter of
# (23c). And the motion task is expressed in the trunk frame F_Ht (eqs.
# 7–9, 22a). Together: when the person walks, the controller *predicts*
# where they will be and keeps its relative path — Sec. IV-C, Fig. 4. The
# paper's orange run sets u_h = 0 in the controller: it then learns about the
# motion only from the next measurement, lags behind the relative path, and
# flies closer to the person.
#
# This tutorial runs the whole closed loop twice (`handover.apps.run.run`, the
# Diagram of Fig. 2: plant, sensors, estimators, planner, supervisor, NMPC)
# from the `approach_only` scenario, with the person walking from t = 0, and
# overlays the two runs.
#
# **Time.** The closed loop is currently much slower than real time (tens
# of wall seconds per simulated second on a loaded machine), so the default
# here is 2 s of simulated time per run — enough to see the lag. For the
# paper's whole approach run, from the checkout:
#
#     .venv/bin/python -m handover run --scenario_name approach_only --out out/approach
#     .venv/bin/python -m handover run --scenario_name paper_no_prediction \
#         --scenario_text '{stop_at_phase: REACH}' --out out/approach_no_prediction
#
# or set `DURATION = None` below (the scenario's own duration).

# %%
import dataclasses
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from handover import frames  # noqa: E402
from handover.apps import figures
from handover.rotations import yaw_rotation  # noqa: E402
from handover.apps.run import run  # noqa: E402
from handover.sim.scenarios import LoadScenario  # noqa: E402
from handover.utils import diagrams_dir, models_dir  # noqa: E402
from handover.cli import limit_blas_threads  # noqa: E402

limit_blas_threads()  # small matrices: one BLAS thread is faster (handover.cli)

SHORT = os.environ.get("HANDOVER_TUTORIAL_SHORT") == "1"
OUT = Path(os.environ.get("HANDOVER_TUTORIAL_OUT", models_dir().parent / "out" / "tutorials"))
OUT = OUT / "05_closed_loop_approach"
OUT.mkdir(parents=True, exist_ok=True)
DURATION = 0.3 if SHORT else 2.0  # simulated seconds per run; None: the scenario's

# %% [markdown]
# ## The scenario
#
# Start from `approach_only` of `diagrams/paper.yaml` (the paper's run that
# stops when REACH begins) and override, in YAML as a scenario file would:
#
# * the robot starts beside the person, on its left (p_HtB fixed instead of
#   the random draw), so the approach round the navigation circle begins at
#   once;
# * the person walks forward (+x_W) at 0.5 m/s from t = 0;
# * ground-truth estimates of robot and person, to isolate the effect of the
#   prediction from the perception's noise (tutorial 6 runs the real chain).

# %%
paper = diagrams_dir() / "paper.yaml"
base = LoadScenario(filename=paper, scenario_name="approach_only")
scenario = LoadScenario(data="""
robot_start: {p_HtB: [-0.5, 2.2, -0.1]}
estimation: {robot: ground_truth, human: ground_truth}
human_motion:
  initial_position: [0.0, 0.0]
  initial_yaw: 0.0
  segments: [{duration: 20.0, velocity: [0.5, 0.0, 0.0], frame: world}]
  waypoints: []
""", defaults=base)
if DURATION is not None:
    scenario = dataclasses.replace(scenario, duration=DURATION)
variants = {
    "with prediction": scenario,
    "u_h = 0 (no prediction)": dataclasses.replace(scenario, predict_human_motion=False),
}

# %% [markdown]
# ## Run both
#
# `run` builds the Diagram (`MakeHandoverDiagram`), simulates, and writes
# `log.npz`, `metrics.json` and `figures/` to its folder (no Meshcat replay
# here: `meshcat=False` is faster; tutorial 6 shows the replay).

# %%
logs = {}
for label, s in variants.items():
    folder = OUT / ("prediction" if s.predict_human_motion else "no_prediction")
    metrics = run(scenario=s, out_dir=folder, meshcat=False, progress=not SHORT)
    logs[label] = dict(np.load(folder / "log.npz"))
    print(f"{label}: simulated {metrics['sim_time_s']:.2f} s in {metrics['wall_time_s']:.1f} s"
          f" wall; min planar distance {metrics['min_planar_distance_m']:.3f} m; "
          f"NMPC median {metrics['nmpc_ms_median']:.0f} ms/step")

# %% [markdown]
# ## Compare
#
# The log's `reference` channel holds the planner's y_m^r at every node;
# its node 0 (first 13 numbers) is the reference of *now*, in F_Ht. The
# robot's position in F_Ht follows from the true states by eq. (7)
# (`frames.trunk_relative_pose`). Their distance is the relative tracking
# error; the planar distance d_hr of (11) is in the log as `d_hr`.
# For the top view (Fig. 4) we also put the reference into W with the
# person's true pose.


# %%
def tracking(log):
    x = np.concatenate([log["x_r_true"], log["x_h_true"]], axis=1)
    p_HtB = frames.trunk_relative_pose(x)[0]
    p_ref = log["reference"][:, 0:3]
    log["p_W_reference"] = (log["x_h_true"][:, None, 0:3]
                            + np.einsum("kij,kj->ki", yaw_rotation(log["x_h_true"][:, 3]),
                                        p_ref)[:, None, :])[:, 0]
    return np.linalg.norm(p_HtB - p_ref, axis=1)


fig, (a0, a1) = plt.subplots(2, 1, figsize=(7, 5.5), sharex=True)
for label, log in logs.items():
    err = tracking(log)
    print(f"{label:>24}: relative tracking error mean {err.mean():.3f} m, "
          f"final {err[-1]:.3f} m; d_hr min {log['d_hr'].min():.3f} m")
    a0.plot(log["t"], err, label=label)
    a1.plot(log["t"], log["d_hr"], label=label)
a0.set_ylabel("|Ht_p_B − y_m^r| [m]")
a1.set_ylabel("d_hr [m]")
a1.set_xlabel("t [s]")
for ax in (a0, a1):
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "tracking.png", dpi=110)
plt.close(fig)
path = figures.fig4_topview([(log, label) for label, log in logs.items()],
                            OUT / "topview.png")
print("wrote", path, "and", OUT / "tracking.png")

# %% [markdown]
# **Reading the figures.** `topview.png` is Fig. 4: the dashed line is the
# reference of the first run placed in W, squares are starts, triangles ends,
# the red line the person. With prediction the robot's relative error stays
# smaller: its model moves the person along the horizon, so the planned
# relative path is already where the person will be. With u_h = 0 the
# controller's person stands still over every horizon; the robot falls
# behind a walking person and is corrected only by the next measurement.
#
# **Try:** a person who turns (`segments: [{duration: 5, velocity: [0.4, 0, 0],
# frame: trunk, yaw_rate: 0.4}]`) walks on an arc; the difference grows.
