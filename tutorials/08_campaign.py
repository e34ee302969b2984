# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # 8. A campaign: randomized episodes, an ablation, and their statistics
#
# One run of the handover proves little: the same weights can hand over from
# one start and stall from another. A *campaign* runs many episodes, each a
# pure function of (base scenario, randomization, family, variant, seed)
# (`handover.apps.campaign.randomize.episode_scenario`), in parallel, and
# writes a table (`campaign.csv`, a row per episode) and a report
# (`report.html`).
#
# This tutorial
# 1. draws the randomization of `diagrams/campaign.yaml` for many seeds
#    without simulating anything, and plots it;
# 2. narrows one range in Python, the way you would for a study of your own;
# 3. runs a small campaign with the prediction ablation (the paper's Sec.
#    IV-C claim: without human-motion prediction the robot lags its relative
#    path) — every seed twice, with and without prediction;
# 4. reads the table back and compares the two arms seed by seed.
#
# The command line does the same (and resumes an interrupted campaign):
#
#     .venv/bin/handover campaign --scenario_file diagrams/paper.yaml --episodes 100 \
#         --workers 2 --ablation prediction --out out/campaign
#
# **Time.** An episode (it ends after the retreat, ~40 s simulated) takes
# about 2 wall minutes on one core here, so the full mode of this tutorial
# (4 seeds × 2 arms, 2 workers) took 7.6 minutes (2026-12-18); the short mode
# (the test suite's) simulates 1.5 s per episode.

# %%
import dataclasses
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from handover.apps.campaign import randomize, report, runner  # noqa: E402
from handover.sim.scenarios import LoadScenario  # noqa: E402
from handover.utils import models_dir  # noqa: E402

SHORT = os.environ.get("HANDOVER_TUTORIAL_SHORT") == "1"
ROOT = models_dir().parent
OUT = Path(os.environ.get("HANDOVER_TUTORIAL_OUT", ROOT / "out" / "tutorials"))
OUT = OUT / "08_campaign"
OUT.mkdir(parents=True, exist_ok=True)
SEEDS = 2 if SHORT else 4
DURATION = 1.5 if SHORT else None  # simulated seconds per episode; None: the scenario's

# %% [markdown]
# ## The randomization
#
# `diagrams/campaign.yaml` holds the ranges (a `CampaignConfig`): the robot's
# start anywhere behind the person (3–6 m, bearing 135–225° in the trunk
# frame F_Ht, a range of heights), the person's height and mass (which scale
# the arm, Winter's tables), the object's mass, a random walk of 0–3
# waypoints with turns, and the sensor-noise seed. Drawing an episode costs
# no simulation, so we can look at a few hundred of them.

# %%
base = LoadScenario(filename=ROOT / "diagrams" / "paper.yaml", scenario_name="paper")
config = randomize.LoadCampaignConfig(filename=ROOT / "diagrams" / "campaign.yaml")
params = [randomize.episode_parameters(randomize.episode_scenario(base, config, seed))
          for seed in range(300)]

fig, axes = plt.subplots(1, 3, figsize=(13, 4))
ax = axes[0]
sc = ax.scatter([p["start_x_m"] for p in params], [p["start_y_m"] for p in params],
                c=[p["start_z_m"] for p in params], s=8, cmap="viridis")
ax.plot(0, 0, "ko")
ax.annotate("person", (0, 0), (-1.6, 0.3))
ax.set(xlabel="x in F_Ht [m] (the person faces +x)", ylabel="y in F_Ht [m]",
       title="robot starts (300 seeds)", aspect="equal")
fig.colorbar(sc, ax=ax, label="height from the shoulder line [m]")
axes[1].hist([p["human_height_m"] for p in params], bins=15)
axes[1].set(xlabel="person's height [m]", ylabel="episodes", title="the person")
axes[2].hist([p["human_path_m"] for p in params], bins=15)
top_speed = max(p["human_max_speed_mps"] for p in params)
axes[2].set(xlabel="walked path [m]", ylabel="episodes",
            title=f"the walk (max speed ≤ {top_speed:.2f} m/s)")
fig.tight_layout()
fig.savefig(OUT / "randomization.png", dpi=110)
print("start distances: %.2f-%.2f m" % (min(p["start_distance_m"] for p in params),
                                        max(p["start_distance_m"] for p in params)))

# %% [markdown]
# Every family and variant of a seed shares its start, person and object:
# the draws come from one generator seeded by the episode seed, in a fixed
# order, so an ablation compares the same episode with one thing changed.

# %%
with_p = randomize.episode_scenario(base, config, 7)
without_p = randomize.episode_scenario(base, config, 7, variant="no_prediction")
assert np.array_equal(with_p.start_p_HtB(), without_p.start_p_HtB())
assert with_p.predict_human_motion and not without_p.predict_human_motion
print("seed 7 starts at p_HtB =", np.round(with_p.start_p_HtB(), 3),
      "with and without prediction")

# %% [markdown]
# ## Your own ranges
#
# A `CampaignConfig` is a dataclass: replace the fields your study varies
# (`dataclasses.replace`, which leaves the loaded one as it was). Here the
# robot starts closer (3–4 m), so the tutorial's episodes reach the person
# sooner. (In a YAML file, the same is
# `robot_start: {distance: [3.0, 4.0], ...}` under `campaign:`; load it with
# `--campaign_file`.)

# %%
near = dataclasses.replace(
    config, robot_start=dataclasses.replace(config.robot_start, distance=[3.0, 4.0]))
near.validate()
if DURATION is not None:
    base = dataclasses.replace(base, duration=DURATION)

# %% [markdown]
# ## Run it
#
# `run_campaign` runs every (variant, seed) in a process pool (`workers`
# processes; `backend="ray"` runs the same episode function as Ray tasks),
# skips episodes already in the folder, records a crashed episode as a failure
# and goes on, then writes `campaign.csv`, `campaign.json` and `report.html`.
# It returns the report's summary: per arm (family/variant) the counts, the
# success rate with its Wilson interval and each metric's distribution; the
# targets of issue 9; the paired ablations; the worst episodes. (A script
# needs no `if __name__ == "__main__":` guard: the workers do not import it.)

# %%
summary = runner.run_campaign(base=base, config=near, out_dir=OUT / "campaign",
                              episodes=SEEDS, ablations=["prediction"], workers=2)
for arm, s in summary["arms"].items():
    lo, hi = s["success_ci95"]
    print(f"{arm}: {s['successes']}/{s['episodes']} handed over (95 % CI [{lo:.2f}, {hi:.2f}]),"
          f" {s['guard_violation_samples']} samples inside the guard")
# (In the short mode no episode lasts long enough to hand over.)
for name, target in summary["targets"].items():
    verdict = {True: "PASS", False: "FAIL", None: "n/a"}[target["pass"]]
    print(f"{name:>16}: {verdict:4}  {target['target']}")

# %% [markdown]
# ## Read the table
#
# `campaign.csv` has a row per episode: its identity (family, variant, seed),
# the randomized parameters, every metric of the episode's `metrics.json`,
# its status and the command that replays it. `report.load_table`
# reads it back with numbers as numbers.

# %%
rows = report.load_table(OUT / "campaign" / "campaign.csv")
print(f"{'variant':>14} {'seed':>4} {'status':>7} {'phase':>8} {'handover':>8} "
      f"{'min d [m]':>9} {'FoV':>5}")
for r in rows:
    print(f"{r['variant']:>14} {r['seed']:>4} {r['status']:>7} {str(r['final_phase']):>8} "
          f"{str(r['success']):>8} {r['min_planar_distance_m']:9.3f} "
          f"{r['fov_fraction']:5.2f}")
print("replay the first:", rows[0]["replay"])

# %% [markdown]
# Paired by seed: the mean difference (no prediction − baseline) of the main
# metrics over the seeds both arms completed. With a handful of seeds this
# shows a direction, not a statistic; the report's intervals need tens.

# %%
for entry in report.paired_ablations(rows):
    print({k: (round(v, 3) if isinstance(v, float) else v) for k, v in entry.items()})

by = {(r["variant"], r["seed"]): r for r in rows}
seeds = sorted({r["seed"] for r in rows})
fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
for ax, key, label in ((axes[0], "min_planar_distance_m", "smallest distance [m]"),
                       (axes[1], "fov_fraction", "trunk in the FoV [fraction]")):
    for k, variant in enumerate(("baseline", "no_prediction")):
        ax.bar(np.arange(len(seeds)) + 0.4 * k - 0.2,
               [by[(variant, s)][key] for s in seeds], width=0.4, label=variant)
    ax.set(xticks=range(len(seeds)), xticklabels=[f"seed {s}" for s in seeds], ylabel=label)
axes[0].axhline(rows[0]["guard_distance_m"], color="r", lw=1, label="guard distance")
axes[0].legend(fontsize=8)
fig.tight_layout()
fig.savefig(OUT / "paired.png", dpi=110)
print("wrote", OUT / "randomization.png", OUT / "paired.png",
      OUT / "campaign" / "report.html")
