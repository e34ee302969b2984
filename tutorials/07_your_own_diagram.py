# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # 7. Your own diagram: swap the robot, change weights, script the person, add a system
#
# Everything in a run comes from a `Scenario` (YAML or dataclasses) and from
# systems you can wire yourself. This tutorial
#
# 1. swaps the robot for the tilted hexarotor (a different n, G_f, G_τ: the
#    controller and the plant follow, eq. 1–3 are written for any n ≥ 4);
# 2. changes the NMPC's weights W_j of (23a) from YAML;
# 3. scripts the person's walk (`HumanScript`: the u_h of eq. 5 over time);
# 4. builds a small closed loop *from the pieces* — plant, walker, planner,
#    NMPC, with ground-truth states and a fixed phase — and wires in a new
#    system of its own: a `LeafSystem` that computes the planar distance
#    d_hr of eq. (11) and keeps its minimum.

# %%
import os
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from pydrake.systems.analysis import Simulator  # noqa: E402
from pydrake.systems.framework import BasicVector, DiagramBuilder, LeafSystem  # noqa: E402
from pydrake.systems.primitives import ConstantVectorSource, VectorLogSink  # noqa: E402

from handover.control import ocp_terms  # noqa: E402
from handover.perception.camera import fov_angles  # noqa: E402
from handover.robot.model import state_size  # noqa: E402
from handover.robot.plant import GtmrPlant  # noqa: E402
from handover.sim.diagram import MakeHandoverDiagram, robot_initial_state  # noqa: E402
from handover.human.walker import HumanWalker  # noqa: E402
from handover.human.script import (HumanMotionSegment, HumanProfile, HumanScript,  # noqa: E402
                                   HumanWaypoint, ScriptedHumanInput)
from handover.control.nmpc import Nmpc  # noqa: E402
from handover.phases import Phase  # noqa: E402
from handover.task.planner import Planner  # noqa: E402
from handover.sim.scenarios import LoadScenario  # noqa: E402
from handover.utils import diagrams_dir, models_dir  # noqa: E402
from handover.cli import limit_blas_threads  # noqa: E402

limit_blas_threads()  # small matrices: one BLAS thread is faster (handover.cli)

SHORT = os.environ.get("HANDOVER_TUTORIAL_SHORT") == "1"
OUT = Path(os.environ.get("HANDOVER_TUTORIAL_OUT", models_dir().parent / "out" / "tutorials"))
OUT = OUT / "07_your_own_diagram"
OUT.mkdir(parents=True, exist_ok=True)
DURATION = 0.3 if SHORT else 2.0  # simulated seconds of the small closed loop

# %% [markdown]
# ## 1–2. Swap the robot and change the weights, in YAML
#
# A scenario's YAML overrides only what it names; here on top of the
# paper's. `robot: {name: hexarotor}` takes every other robot field from
# `models/robots/hexarotor.yaml`. The NMPC's weights are per phase
# (`NmpcConfig.phase_weights`, `TaskWeights`): naming one field of one phase
# keeps the rest. Bad values fail at load time naming the field.

# %%
paper = diagrams_dir() / "paper.yaml"
scenario = LoadScenario(data="""
robot: {name: hexarotor}
nmpc:
  phase_weights:
    APPROACH: {visibility: 10.0}   # keep the person nearer the image centre
""", defaults=LoadScenario(filename=paper, scenario_name="paper"))
params = scenario.robot.resolved().params()
print(f"robot: {scenario.robot.name}, n = {params.n}, "
      f"rank [G_f; G_τ] = {np.linalg.matrix_rank(params.allocation)}")
print("APPROACH weights:", scenario.nmpc.phase_weights["APPROACH"])
try:
    LoadScenario(data="nmpc: {phase_weights: {APPROACH: {visibility: -1.0}}}")
except Exception as e:  # ConfigError: names the field and the value
    print("bad value ->", type(e).__name__, e)

# The whole handover builds for it as it is (n = 6 everywhere); `run` would fly it.
handover = MakeHandoverDiagram(scenario)
print("the full Diagram:", handover.diagram.get_name(), "with u_r of size",
      handover.system("nmpc").GetOutputPort("u_r").size())

# %% [markdown]
# ## 3. Script the person
#
# A `HumanScript` is constant-velocity segments (in the world or the trunk's
# own axes, with a yaw rate) followed by waypoints to walk to (turning to
# face the way, waiting, turning to a final yaw). `HumanProfile` evaluates it
# in closed form, x_h(t) and u_h(t) — what the `ScriptedHumanInput` system
# feeds the `HumanWalker` (eq. 5). Here: walk an arc for 2 s, then to a point.

# %%
script = HumanScript(
    initial_position=[0.0, 0.0], initial_yaw=0.0, turn_rate=1.0,
    segments=[HumanMotionSegment(duration=2.0, velocity=[0.5, 0.0, 0.0], frame="trunk",
                                 yaw_rate=0.4)],
    waypoints=[HumanWaypoint(position=[0.5, 2.0], speed=0.6, wait=1.0, final_yaw=0.0)])
script.validate()
z0 = scenario.human.body.shoulder_height_m()
profile = HumanProfile(script, z0)
t_script = np.linspace(0.0, profile.breakpoints[-1], 200)
x_script = np.array([profile.x_h(t) for t in t_script])
fig, ax = plt.subplots(figsize=(5, 5))
ax.plot(x_script[:, 0], x_script[:, 1], "-", color="#d62728")
ax.quiver(x_script[::20, 0], x_script[::20, 1], np.cos(x_script[::20, 3]),
          np.sin(x_script[::20, 3]), color="#d62728", width=0.005)
ax.set_aspect("equal")
ax.grid(alpha=0.3)
ax.set_title(f"scripted walk, {t_script[-1]:.1f} s (arrows: heading ψ)")
ax.set_xlabel("x_W [m]")
ax.set_ylabel("y_W [m]")
fig.savefig(OUT / "human_script.png", dpi=110, bbox_inches="tight")
plt.close(fig)
# The same script in a scenario: `scenario.human_motion = script`, or in YAML
# `human_motion: {segments: [{duration: 2, velocity: [0.5, 0, 0], frame: trunk,
# yaw_rate: 0.4}], waypoints: [...]}`. What the person does once they hold
# the tool is `after_grasp`: waypoints in their trunk frame at that moment
# (forward, left), e.g. `after_grasp: [{position: [0, 2], speed: 1.0,
# face_direction: false}]` steps 2 m to the left without turning; the
# diagram starts it from `ObjectTransfer`'s grasp_time.

# %% [markdown]
# ## 4. A new system, wired into a Diagram built from the pieces
#
# A `LeafSystem` with two named vector inputs (x_r, x_h), one output (d_hr,
# by the same function the NMPC's safety term uses,
# `ocp_terms.planar_distance_squared`), and a discrete state that keeps the
# smallest distance seen, updated periodically. Ports are declared once and
# their handles kept (`get_..._port()`), as every system of the project does.


# %%
class PlanarDistance(LeafSystem):
    """d_hr of eq. (11): the robot's horizontal distance to the trunk axis z_Ht.

    .. pydrake_system::

        name: PlanarDistance
        input_ports:
        - x_r
        - x_h
        output_ports:
        - d_hr
        - min_d_hr

    Args:
        n_rotors: n, for the size of x_r (13 + n).
        period: how often the minimum is updated [s].
    """

    def __init__(self, n_rotors: int, period: float = 0.01):
        super().__init__()
        self._x_r = self.DeclareVectorInputPort("x_r", state_size(n_rotors))
        self._x_h = self.DeclareVectorInputPort("x_h", 4)
        self._d = self.DeclareVectorOutputPort("d_hr", 1, self._calc_distance)
        self._min_index = self.DeclareDiscreteState([np.inf])
        self._min = self.DeclareStateOutputPort("min_d_hr", self._min_index)
        self.DeclarePeriodicDiscreteUpdateEvent(period_sec=period, offset_sec=0.0,
                                                update=self._update_min)

    def get_x_r_input_port(self):
        return self._x_r

    def get_x_h_input_port(self):
        return self._x_h

    def get_d_hr_output_port(self):
        return self._d

    def get_min_d_hr_output_port(self):
        return self._min

    def _distance(self, context) -> float:
        x = np.concatenate([self._x_r.Eval(context), self._x_h.Eval(context)])
        d2, _ = ocp_terms.planar_distance_squared(x)
        return float(np.sqrt(d2))

    def _calc_distance(self, context, output: BasicVector):
        output.SetAtIndex(0, self._distance(context))

    def _update_min(self, context, discrete_state):
        old = context.get_discrete_state(self._min_index).GetAtIndex(0)
        discrete_state.get_mutable_vector(self._min_index).SetAtIndex(
            0, min(old, self._distance(context)))


# %% [markdown]
# The loop: `GtmrPlant` (the hexarotor) ← `Nmpc` ← `Planner`, the person by
# `ScriptedHumanInput` → `HumanWalker`; the controller reads the *true*
# states (no sensors, no camera: fast, and enough to try a controller
# change), and the phase is fixed to APPROACH by a constant source instead
# of the `PhaseSupervisor`. `MakeHandoverDiagram` wires the same systems
# plus perception, supervisor and transfer: read it next.

# %%
nmpc_config = scenario.nmpc_config()
alpha_h, alpha_v = fov_angles(scenario.camera)
builder = DiagramBuilder()
gtmr = builder.AddNamedSystem("gtmr", GtmrPlant(params))
x_h0 = script.initial_state(z0)
human = builder.AddNamedSystem("human", HumanWalker(x_h0))
human_input = builder.AddNamedSystem("human_input", ScriptedHumanInput(script, z0))
builder.Connect(human_input.GetOutputPort("u_h"), human.GetInputPort("u_h"))
phase = builder.AddNamedSystem("phase", ConstantVectorSource([float(Phase.APPROACH)]))
planner = builder.AddNamedSystem("planner", Planner(
    scenario.planner, n_rotors=params.n, horizon_steps=nmpc_config.horizon_steps,
    horizon_time=nmpc_config.horizon_time, period=nmpc_config.control_period))
nmpc = builder.AddNamedSystem("nmpc", Nmpc(params, nmpc_config, alpha_h=alpha_h,
                                           alpha_v=alpha_v, side="right"))
for system in (planner, nmpc):
    builder.Connect(gtmr.get_state_output_port(), system.GetInputPort("x_r"))
    builder.Connect(human.GetOutputPort("state"), system.GetInputPort("x_h"))
    builder.Connect(human.GetOutputPort("velocity"), system.GetInputPort("u_h"))
    builder.Connect(phase.get_output_port(), system.GetInputPort("phase"))
builder.Connect(planner.GetOutputPort("reference"), nmpc.GetInputPort("reference"))
builder.Connect(nmpc.get_u_r_output_port(), gtmr.get_u_r_input_port())
distance = builder.AddNamedSystem("planar_distance", PlanarDistance(params.n))
builder.Connect(gtmr.get_state_output_port(), distance.get_x_r_input_port())
builder.Connect(human.GetOutputPort("state"), distance.get_x_h_input_port())
sinks = {}
for name, port in (("d_hr", distance.get_d_hr_output_port()),
                   ("x_r", gtmr.get_state_output_port()),
                   ("x_h", human.GetOutputPort("state"))):
    sinks[name] = builder.AddNamedSystem(f"log_{name}", VectorLogSink(port.size(), 0.01))
    builder.Connect(port, sinks[name].get_input_port())
diagram = builder.Build()
diagram.set_name("my_approach")
(OUT / "my_approach.dot").write_text(diagram.GetGraphvizString(max_depth=1))

simulator = Simulator(diagram)
context = simulator.get_mutable_context()
# The robot starts where the scenario puts it (a random place behind the person).
x_r0 = robot_initial_state(params, x_h0, scenario.start_p_HtB())
gtmr.set_state(gtmr.GetMyMutableContextFromRoot(context), x_r0)
simulator.AdvanceTo(DURATION)

logs = {name: sink.FindLog(context) for name, sink in sinks.items()}
t = logs["d_hr"].sample_times()
d_hr = logs["d_hr"].data()[0]
min_d = distance.get_min_d_hr_output_port().Eval(distance.GetMyContextFromRoot(context))[0]
print(f"simulated {t[-1]:.2f} s: d_hr from {d_hr[0]:.3f} to {d_hr[-1]:.3f} m, "
      f"min {min_d:.3f} m (the logger's own minimum; d_g = {nmpc_config.guard_distance} m)")
np.testing.assert_allclose(min_d, d_hr.min(), atol=0.05)  # sampled at the same rate

fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4.5))
a0.plot(t, d_hr, label="d_hr (PlanarDistance)")
a0.axhline(nmpc_config.guard_distance, color="r", ls="--", label="d_g")
a0.set_xlabel("t [s]")
a0.set_ylabel("[m]")
a0.legend(fontsize=8)
a0.grid(alpha=0.3)
x_r, x_h = logs["x_r"].data().T, logs["x_h"].data().T
a1.plot(x_r[:, 0], x_r[:, 1], label="hexarotor")
a1.plot(x_h[:, 0], x_h[:, 1], color="#d62728", label="person")
a1.plot(x_r[0, 0], x_r[0, 1], "s")
a1.plot(x_h[0, 0], x_h[0, 1], "o", color="#d62728")
a1.set_aspect("equal")
a1.grid(alpha=0.3)
a1.legend(fontsize=8)
a1.set_title("top view")
fig.tight_layout()
fig.savefig(OUT / "my_approach.png", dpi=110)
plt.close(fig)
print("wrote", OUT / "my_approach.png", "and", OUT / "my_approach.dot")

# %% [markdown]
# **What you see.** The person walks an arc, turning at 0.4 rad/s. The
# motion task lives in the trunk frame F_Ht, so the whole relative path
# turns with them: 4.5 m behind, a turn of 0.4 rad/s swings the robot's
# reference sideways at ~1.8 m/s, and the robot follows the *rotating*
# frame before it closes in. That is the relative formulation at work
# (Sec. III-A); with a longer `DURATION` the robot reaches the navigation
# circle and comes round to the front.
#
# **Next:** connect `distance.get_d_hr_output_port()` to your own
# supervisor, swap `Nmpc` for a controller of yours with the same ports
# (x_r, x_h, u_h, reference, phase → u_r), or run the full handover with the
# scenario above: `handover.apps.run.run(scenario=scenario, out_dir=...)`.
