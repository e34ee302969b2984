"""`handover demo`: the GTMR hovering, then flying a short open-loop manoeuvre.

The plant alone, before any controller (tutorial 01 runs it): the robot of
the scenario (the paper's quadrotor by default) hovers with its tool, flies a
leg forward and stops, turns round on the spot, flies forward back to the
start, turns round again and hovers — all open loop, from a thrust-rate
profile u_r(t) computed before the run. The run is recorded in Meshcat and saved as `out/<scenario>/replay.html`
(it opens offline), with `thrusts.png` (γ(t) against its bounds).

The feedforward: the attitude is scripted, R_WB(t) = R_z(ψ(t)) R_y(θ(t)), with
a pitch doublet (accelerate, brake) for each leg and smooth yaw turns between
them (legs fly forward: a roll would turn the tool's weight into a yaw moment
that a quadrotor's drag torques can barely hold); the collective thrust keeps the altitude; the body wrench follows from
`robot.model.gtmr_dynamics` itself (ẋ is affine in γ, so the wrench needed is
the wanted acceleration minus ẋ at γ = 0), then γ from the allocation
[G_f; G_τ] (least squares), and u_r = dγ/dt of a C2 spline through γ.

The script `diagrams/gtmr_demo.py` is this module's `main`.
"""

import argparse
import dataclasses
import json
import logging
from pathlib import Path

import numpy as np
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Rgba, SceneGraph
from pydrake.systems.analysis import Simulator
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.primitives import LogVectorOutput, TrajectorySource
from pydrake.trajectories import PiecewisePolynomial

from handover import cli
from handover.config import load_config, require, validate_tree
from handover.robot.model import (P_WB, Q_WB, GtmrParams, gamma_slice, gtmr_dynamics,
                                 hover_gamma, state_size)
from handover.robot.plant import GtmrPlant
from handover.robot.config import AddGtmrVisual, RobotConfig
from handover.rotations import quat_conjugate, quat_from_yaw, quat_multiply, quat_to_rotation
from handover.utils import diagrams_dir

logger = logging.getLogger(__name__)

DEFAULT_SCENARIO_NAME = "gtmr_quadrotor"


def default_scenario_file() -> Path:
    """diagrams/gtmr_demo.yaml of the checkout (beside models/)."""
    return diagrams_dir() / "gtmr_demo.yaml"


@dataclasses.dataclass
class GtmrDemoScenario:
    """The open-loop GTMR demo.

    Attributes:
        robot: the multi-rotor (see `robot.config.RobotConfig`).
        p_WB_start: where it hovers at the start and end [m].
        heading_start_deg: its initial yaw ψ [deg]; the first leg flies that way.
        hover_time: hover before and after the manoeuvre [s].
        leg_time: one leg, accelerating then braking [s].
        turn_time: one turn on the spot [s].
        tilt_max_deg: the largest pitch during a leg [deg].
        turn_deg: the yaw of the turn after each leg [deg]; 180 flies back to the start.
        duration: simulated time [s]; None for the whole manoeuvre (longer: it hovers).
        sample_time: time grid of the feedforward profile [s].
        frames_per_second: of the Meshcat recording [1/s].
    """
    robot: RobotConfig = dataclasses.field(default_factory=RobotConfig)
    p_WB_start: list[float] = dataclasses.field(default_factory=lambda: [0.0, 0.0, 1.5])
    heading_start_deg: float = 0.0
    hover_time: float = 1.0
    leg_time: float = 2.0
    turn_time: float = 2.5
    tilt_max_deg: float = 12.0
    turn_deg: float = 180.0
    duration: float | None = None
    sample_time: float = 0.002
    frames_per_second: float = 30.0

    def validate(self) -> None:
        require(len(self.p_WB_start) == 3, "p_WB_start", self.p_WB_start, "3 numbers [m]")
        for name in ("hover_time", "leg_time", "turn_time", "frames_per_second"):
            value = getattr(self, name)
            require(value > 0.0, name, value, "> 0")
        require(0.0 < self.tilt_max_deg <= 35.0, "tilt_max_deg", self.tilt_max_deg,
                "in (0, 35] deg")
        require(0.0 < self.sample_time <= 0.01, "sample_time", self.sample_time,
                "in (0, 0.01] s")
        require(self.duration is None or self.duration > 0.0, "duration", self.duration,
                "> 0 [s] or null")

    def manoeuvre_time(self) -> float:
        """Hover, leg, turn, leg, turn, hover [s]."""
        return 2 * self.hover_time + 2 * self.leg_time + 2 * self.turn_time

    def run_time(self) -> float:
        return self.manoeuvre_time() if self.duration is None else self.duration


def _bump(s: np.ndarray) -> np.ndarray:
    """sin⁴(π s) on [0, 1], zero outside: smooth, its first three derivatives vanish
    at both ends, so γ (which follows the angular acceleration) is C1."""
    inside = (s > 0.0) & (s < 1.0)
    return np.where(inside, np.sin(np.pi * np.clip(s, 0.0, 1.0)) ** 4, 0.0)


def _smoothstep(s: np.ndarray) -> np.ndarray:
    """0 → 1 on [0, 1] with zero 1st–3rd derivatives at the ends (7th order)."""
    s = np.clip(s, 0.0, 1.0)
    return s ** 4 * (35.0 - 84.0 * s + 70.0 * s ** 2 - 20.0 * s ** 3)


def attitude_profile(scenario: GtmrDemoScenario, t: np.ndarray) -> np.ndarray:
    """q_WB(t) of the scripted manoeuvre, (len(t), 4): R_z(ψ) R_y(θ)."""
    h, L, T = scenario.hover_time, scenario.leg_time, scenario.turn_time
    tilt = np.deg2rad(scenario.tilt_max_deg)
    psi0 = np.deg2rad(scenario.heading_start_deg)
    turn = np.deg2rad(scenario.turn_deg)
    # A pitch doublet per leg, nose down then up: accelerate forward, brake.
    theta = np.zeros_like(t)
    psi = np.full_like(t, psi0)
    for k in range(2):
        t_leg = h + k * (L + T)
        s = 2.0 * (t - t_leg) / L
        theta += tilt * (_bump(s) - _bump(s - 1.0))
        psi += turn * _smoothstep((t - t_leg - L) / T)
    half = 0.5 * theta
    q_pitch = np.stack([np.cos(half), 0.0 * half, np.sin(half), 0.0 * half], axis=-1)
    return quat_multiply(quat_from_yaw(psi), q_pitch)


def feedforward_thrusts(params: GtmrParams, scenario: GtmrDemoScenario) -> PiecewisePolynomial:
    """γ(t) that flies the scripted attitude at constant altitude, as a C2 spline (n rows)."""
    dt = scenario.sample_time
    t = np.arange(0.0, scenario.manoeuvre_time() + dt / 2, dt)
    q = attitude_profile(scenario, t)
    # ω_B = 2 vec(q* ⊗ q̇), inverse of (3b); ω̇_B by differences again.
    q_dot = np.gradient(q, dt, axis=0)
    w_B = 2.0 * quat_multiply(quat_conjugate(q), q_dot)[:, 1:]
    w_dot = np.gradient(w_B, dt, axis=0)
    x = np.zeros((len(t), state_size(params.n)))
    x[:, Q_WB] = q
    x[:, 10:13] = w_B
    # ẋ is affine in γ: ẋ(γ) = ẋ(0) + [R G_f γ / m; J⁻¹ G_τ γ].
    xdot0 = gtmr_dynamics(x, np.zeros(params.n), params)
    R = quat_to_rotation(q)
    # Collective thrust along z_B holding the altitude: (R z_B)_z T / m = -v̇_z(γ = 0).
    thrust = -params.mass * xdot0[:, 9] / R[:, 2, 2]
    f_B = np.zeros((len(t), 3))
    f_B[:, 2] = thrust
    tau_B = (w_dot - xdot0[:, 10:13]) @ params.inertia.T
    wrench = np.concatenate([f_B, tau_B], axis=1)
    gamma = np.linalg.lstsq(params.allocation, wrench.T, rcond=None)[0]
    # Start exactly at the hover solution (the differences above are O(dt²) off).
    gamma += (hover_gamma(params) - gamma[:, 0])[:, None]
    return PiecewisePolynomial.CubicWithContinuousSecondDerivatives(t, gamma)


def _load_scenario(args) -> GtmrDemoScenario:
    scenario = load_config(GtmrDemoScenario, filename=args.scenario_file,
                           name=args.scenario_name)
    if args.scenario_text:
        scenario = load_config(GtmrDemoScenario, data=args.scenario_text, defaults=scenario,
                               source="--scenario_text")
    if args.duration is not None:
        scenario = dataclasses.replace(scenario, duration=args.duration)
        validate_tree(scenario)
    return scenario


def run(*, scenario: GtmrDemoScenario, out_dir: Path | None = None,
        meshcat: Meshcat | None = None) -> dict:
    """Builds the diagram, flies the scenario, saves the replay; returns a summary.

    Args:
        scenario: the demo.
        out_dir: where `replay.html`, `thrusts.png`, `summary.json` go; None: nowhere.
        meshcat: a Meshcat to draw in (one is made if None and out_dir is given).

    Returns:
        A dict of figures: the end position's distance from the start [m], the
        largest tilt [deg], the rotors' saturation counts, the thrust range [N].
    """
    robot = scenario.robot.resolved()
    params = robot.params()
    gamma_traj = feedforward_thrusts(params, scenario)
    u_traj = gamma_traj.derivative(1)
    T_end = gamma_traj.end_time()

    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    plant = builder.AddNamedSystem("gtmr", GtmrPlant(params))
    source = builder.AddNamedSystem("u_r_feedforward", TrajectorySource(u_traj))
    # After the manoeuvre, u_r holds its last value (zero): a hover.
    builder.Connect(source.get_output_port(), plant.get_u_r_input_port())
    to_pose = AddGtmrVisual(builder, scene_graph, robot)
    builder.Connect(plant.get_pose_output_port(), to_pose.get_input_port())
    state_log = LogVectorOutput(plant.get_state_output_port(), builder,
                                1.0 / scenario.frames_per_second)
    saturation_log = LogVectorOutput(plant.get_rotor_saturation_output_port(), builder, 0.1)
    if meshcat is None and out_dir is not None:
        meshcat = Meshcat()
    visualizer = None
    if meshcat is not None:
        visualizer = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat,
            MeshcatVisualizerParams(publish_period=1.0 / scenario.frames_per_second))
    diagram = builder.Build()
    diagram.set_name("gtmr_demo")

    simulator = Simulator(diagram)
    context = simulator.get_mutable_context()
    x0 = np.zeros(state_size(params.n))
    x0[P_WB] = scenario.p_WB_start
    x0[Q_WB] = quat_from_yaw(np.deg2rad(scenario.heading_start_deg))
    x0[gamma_slice(params.n)] = gamma_traj.value(0.0).ravel()
    plant.set_state(plant.GetMyMutableContextFromRoot(context), x0)
    if meshcat is not None:
        start = np.array(scenario.p_WB_start)
        meshcat.SetCameraPose(start + [-0.9, -1.5, 0.5], start + [0.5, 0.0, -0.1])
        visualizer.StartRecording(set_transforms_while_recording=False)
    simulator.AdvanceTo(scenario.run_time())
    if meshcat is not None:
        visualizer.StopRecording()
        visualizer.PublishRecording()

    log = state_log.FindLog(context)
    x = log.data().T
    p = x[:, P_WB]
    R = quat_to_rotation(x[:, Q_WB])
    tilt = np.rad2deg(np.arccos(np.clip(R[:, 2, 2], -1.0, 1.0)))
    gamma = x[:, gamma_slice(params.n)]
    saturation = saturation_log.FindLog(context).data()[:, -1]
    summary = dict(
        scenario_robot=robot.name,
        simulated_time_s=float(log.sample_times()[-1]),
        manoeuvre_time_s=float(T_end),
        end_distance_from_start_m=float(np.linalg.norm(p[-1] - p[0])),
        farthest_from_start_m=float(np.max(np.linalg.norm(p - p[0], axis=1))),
        altitude_range_m=[float(p[:, 2].min()), float(p[:, 2].max())],
        max_tilt_deg=float(tilt.max()),
        gamma_range_N=[float(gamma.min()), float(gamma.max())],
        gamma_bounds_N=[float(params.gamma_min.min()), float(params.gamma_max.max())],
        rotor_saturation=dict(zip(["count_low", "count_high", "worst_excess_N_per_s"],
                                  map(float, saturation))),
    )
    logger.info("GTMR demo: %s", summary)
    if out_dir is not None:
        out_dir = Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        meshcat.SetLine("flown_path", p.T.copy(), 2.0, Rgba(0.1, 0.6, 0.2, 1.0))
        (out_dir / "replay.html").write_text(meshcat.StaticHtml())
        (out_dir / "summary.json").write_text(json.dumps(summary, indent=2))
        _plot_thrusts(log.sample_times(), gamma, params, out_dir / "thrusts.png")
        summary["replay"] = str(out_dir / "replay.html")
    return summary


def _plot_thrusts(t, gamma, params, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for i in range(gamma.shape[1]):
        ax.plot(t, gamma[:, i], label=f"γ_{i}")
    ax.axhline(params.gamma_max.max(), color="k", ls="--", lw=0.8, label="γ_max, γ_min")
    ax.axhline(params.gamma_min.min(), color="k", ls="--", lw=0.8)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("thrust [N]")
    ax.legend(ncol=4, fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The demo's command-line options (hardware_sim style)."""
    parser.add_argument("--out", default="out",
                        help="output folder; the replay goes to <out>/<scenario_name>/")
    parser.add_argument("--scenario_file", default=str(default_scenario_file()),
                        help="YAML file of scenarios (default: diagrams/gtmr_demo.yaml)")
    parser.add_argument("--scenario_name", default=DEFAULT_SCENARIO_NAME,
                        help="which scenario of the file")
    parser.add_argument("--scenario_text", default="",
                        help="YAML text overriding fields of the scenario, e.g. "
                             "'{tilt_max_deg: 8}'")
    parser.add_argument("--duration", type=cli.positive_seconds, default=None,
                        help="simulated time [s] (default: the whole manoeuvre)")


def main(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(levelname)s %(name)s: %(message)s")
    scenario = _load_scenario(args)  # an InputError ends the command (handover.__main__)
    out_dir = cli.check_output_folder(Path(args.out) / args.scenario_name)
    summary = run(scenario=scenario, out_dir=out_dir)
    print(json.dumps(summary, indent=2))
    return 0
