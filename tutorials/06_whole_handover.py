# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # 6. The whole handover, and how to read its replay, metrics and log
#
# `handover.apps.run.run` is what `handover run` does: build the Diagram of the
# paper's Fig. 2 (`MakeHandoverDiagram`: the GTMR plant, the walking person,
# the robot's sensors and estimator, the onboard camera → ArUco → human
# filter, the planner, the phase supervisor, the NMPC, the object transfer),
# simulate it, and write
#
# * `replay.html` — the Meshcat recording (opens offline, plays itself),
# * `metrics.json` — what the run achieved, one number per field,
# * `log.npz` — the time series at 100 Hz,
# * `figures/` — the paper's Fig. 2–7 drawn from this run.
#
# The `paper` scenario is Sec. IV: the collinear quadrotor with its 0.25 kg
# tool starts at a random place behind the person (from `random_seed`),
# APPROACH round the navigation circle to the front (IV-A, IV-C) while the
# person makes the two displacements of Fig. 4, then REACH with the ergonomic
# terms (IV-D), WAIT, TRANSFER (the person takes the tool), RETREAT.
#
# **Time.** The closed loop is currently much slower than real time (tens of
# wall seconds per simulated second on a loaded machine), so this tutorial
# simulates only the first 2 s (0.3 s in short mode): the outputs have every
# field, but the robot is still at the start of its approach. The whole run
# (80 s of simulated time at most; it ends when RETREAT is done):
#
#     .venv/bin/python -m handover run --scenario_name paper --out out/paper
#
# or set `DURATION = None` below.

# %%
import dataclasses
import json
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from handover.apps.figures import shade_phases  # noqa: E402
from handover.perception.human_filter import HumanMeasurement  # noqa: E402
from handover.control.nmpc import SOLVE_STATS  # noqa: E402
from handover.phases import Phase  # noqa: E402
from handover.apps.run import run  # noqa: E402
from handover.sim.scenarios import LoadScenario  # noqa: E402
from handover.utils import diagrams_dir, models_dir  # noqa: E402
from handover.cli import limit_blas_threads  # noqa: E402

limit_blas_threads()  # small matrices: one BLAS thread is faster (handover.cli)

SHORT = os.environ.get("HANDOVER_TUTORIAL_SHORT") == "1"
OUT = Path(os.environ.get("HANDOVER_TUTORIAL_OUT", models_dir().parent / "out" / "tutorials"))
OUT = OUT / "06_whole_handover"
OUT.mkdir(parents=True, exist_ok=True)
DURATION = 0.3 if SHORT else 2.0  # simulated seconds; None: the scenario's (80 s at most)

# %% [markdown]
# ## Run
#
# A scenario is a typed dataclass (`handover.sim.scenarios.Scenario`) loaded
# from YAML; every field not in the file keeps its default. `run` prints a
# progress line (sim time, real-time factor, phase) on stderr.

# %%
scenario = LoadScenario(filename=diagrams_dir() / "paper.yaml",
                        scenario_name="paper")
if DURATION is not None:
    scenario = dataclasses.replace(scenario, duration=DURATION)
print(f"seed {scenario.random_seed}: the robot starts at p_HtB = {scenario.start_p_HtB()} m "
      f"(trunk frame; x < 0 is behind), receiving arm: {scenario.receiving_side()}")
metrics = run(scenario=scenario, out_dir=OUT, meshcat=True, progress=not SHORT)
print("wrote", sorted(p.name for p in OUT.iterdir()))

# %% [markdown]
# ## replay.html
#
# Open `out/tutorials/06_whole_handover/replay.html` in a browser (no server
# needed). It plays the recording; the control panel (top right) has
# *Animations* (play, pause, the time slider, speed) and the scene tree,
# where each overlay can be toggled — the panel is the legend:
#
# * `planner_reference` (blue): y_m^r over the NMPC's horizon, put in W with
#   the person's predicted poses;
# * `nmpc_prediction` (orange): the NMPC's predicted robot path;
# * `camera_fov`: the camera's FoV pyramid (19), hidden while undefined;
# * `guard_cylinder`: radius d_g (11) round the person's trunk axis.
#
# Drag to orbit, scroll to zoom, right-drag to pan.
#
# ## metrics.json
#
# One value per field, computed from the log with the same functions the
# controller uses (`handover.sim.metrics`):

# %%
MEANING = {
    "success": "the person holds the object at the end of the run",
    "handover_time_s": "when the person first grasped it [s] (null: never)",
    "min_planar_distance_m": "smallest d_hr, the robot's horizontal distance to the trunk "
                             "axis (11) [m]",
    "guard_distance_m": "d_g of (11) [m]",
    "guard_violations": "samples with d_hr < d_g",
    "rotor_force_violations": "samples with a thrust γ outside [γ_min, γ_max] (20a)",
    "rotor_force_worst_excess_N": "largest such excess [N]",
    "rotor_rate_violations": "samples with a command u_r outside the rate bounds (20b)",
    "rotor_rate_worst_excess_N_per_s": "largest such excess [N/s]",
    "plant_clamp_count": "rotor-samples in which the plant had to clamp a command",
    "fov_fraction": "fraction of samples with the true trunk inside the FoV (19)",
    "mean_c_beta": "mean cβ (1: trunk on the optical axis), Fig. 7",
    "tau_h_at_transfer_Nm": "the receiving arm's joint torques (15) at the grasp [N m]",
    "sum_abs_tau_at_transfer_Nm": "their Σ|τ_h| [N m]",
    "best_sum_abs_tau_in_workspace_Nm": "the least Σ|τ_h| anywhere in the front workspace "
                                        "(the torque map's minimum: the arm hanging) [N m]",
    "rmse_human_position_m": "RMS error of the estimated trunk position (Fig. 5) [m]",
    "rmse_human_yaw_deg": "RMS error of the estimated trunk yaw [deg]",
    "rmse_robot_position_m": "RMS error of the robot's position estimate [m]",
    "rmse_robot_attitude_deg": "RMS error of its attitude estimate [deg]",
    "sim_time_s": "simulated time [s]",
    "wall_time_s": "wall-clock time of the simulation [s]",
    "real_time_factor": "sim_time_s / wall_time_s",
    "nmpc_ms_median": "NMPC time per control step, median [ms]",
    "nmpc_ms_p95": "… 95th percentile [ms]",
    "nmpc_ms_max": "… largest [ms]",
    "nmpc_failures": "logged samples whose NMPC update fell back (shifted plan or hover)",
    "scenario_seed": "the scenario's random_seed",
}
saved = json.loads((OUT / "metrics.json").read_text())
for key, value in saved.items():
    shown = f"{value:.4g}" if isinstance(value, float) else json.dumps(value)
    print(f"{key:>34} = {shown:<12} {MEANING.get(key, '')}")

# %% [markdown]
# ## log.npz
#
# A NumPy archive: `t` (T,) at 100 Hz and one (T, size) array per channel.
# Recorded from the Diagram's ports: `x_r_true`, `x_r_est` (state (1),
# 13 + n), `x_h_true`, `x_h_est` ([p_Ht, ψ], (4)), `u_h_true`, `u_h_est`
# ((5)), `u_r` (the command γ̇), `phase` (a `Phase` value), `object_pose`
# ([p_WO, q_WO]), `grasped`, `measurement` (the ArUco estimator's
# `HumanMeasurement`, as the person's filter last received it), `nmpc_stats` (columns `nmpc.SOLVE_STATS`),
# `saturation` (the plant's clamp counters), `reference` (y_m^r at the
# N + 1 nodes, node-major). Derived from the true states
# (`metrics.derived_series`): `c_beta`, `in_fov`, `d_hr`, `p_HsO` (the object
# in the receiving shoulder frame), `tau_h` ((15)), `gamma` (the thrusts),
# `p_WO`.

# %%
log = np.load(OUT / "log.npz")
for key in log.files:
    print(f"{key:>12} {log[key].shape}")
t = log["t"]
stats = log["nmpc_stats"]
solve_ms = 1e3 * stats[:, SOLVE_STATS.index("solve_time")]
status = stats[:, SOLVE_STATS.index("status")]
m = HumanMeasurement(log["measurement"][-1])  # the named view of one row
print(f"last measurement: valid {m.valid:.0f}, {m.n_markers:.0f} markers, "
      f"p = {np.array(m[0:3]).round(3)}; phases seen: "
      f"{sorted({Phase(int(p)).name for p in log['phase'][:, 0]})}")

# %% [markdown]
# A few fields against time, the background coloured by phase
# (`figures.shade_phases`): the thrusts against their bounds (20a), the
# distance d_hr against d_g, the estimated and true x of the trunk, and
# the NMPC's time per step (the RTI step; failures marked).

# %%
params = scenario.robot.resolved().params()
fig, axes = plt.subplots(4, 1, figsize=(8, 9), sharex=True)
for ax in axes:
    shade_phases(ax, t, log["phase"][:, 0])
    ax.grid(alpha=0.3)
axes[0].plot(t, log["gamma"])
for bound in (params.gamma_min.min(), params.gamma_max.max()):
    axes[0].axhline(bound, color="k", ls="--", lw=0.8)
axes[0].set_ylabel("γ [N]")
axes[1].plot(t, log["d_hr"], label="d_hr")
axes[1].axhline(saved["guard_distance_m"], color="r", ls="--", label="d_g")
axes[1].set_ylabel("[m]")
axes[1].legend(fontsize=8)
axes[2].plot(t, log["x_h_true"][:, 0], "k--", label="x_Ht true")
axes[2].plot(t, log["x_h_est"][:, 0], label="x_Ht estimated")
axes[2].set_ylabel("[m]")
axes[2].legend(fontsize=8)
axes[3].plot(t, solve_ms, label="NMPC step")
bad = status >= 2
axes[3].plot(t[bad], solve_ms[bad], "rx", label="fallback (shifted / hover)")
axes[3].set_ylabel("[ms]")
axes[3].set_xlabel("t [s]")
axes[3].legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "log_fields.png", dpi=110)
plt.close(fig)
print("wrote", OUT / "log_fields.png")

# %% [markdown]
# **Reading it.** The run starts in SEARCH (the person not yet seen) and
# switches to APPROACH once the filter has them. In the first few tenths of
# a second the trunk estimate can be far off: at this writing the camera's
# first frame (t = 0) is read with the robot estimator's pose before its
# first mocap sample, and the human filter takes ~0.3 s to discard that start
# (it logs a restart); from then on it follows the truth within a few cm.
# `rmse_human_position_m` of a short run is dominated by that start.

# %% [markdown]
# ## figures/
#
# `fig2_diagram.dot` (and `.svg` when Graphviz is installed) — the Diagram;
# `fig3_camera.png` — the camera frame with the most markers;
# `fig4_topview.png` — robot and person from above; `fig5_human_estimate.png`
# — estimated vs true trunk; `fig6_torque_map.png` — the object over the
# torque map during REACH/WAIT/TRANSFER (empty in a short run);
# `fig7_visibility.png` — cβ over time.

# %%
print(sorted(p.name for p in (OUT / "figures").iterdir()))
