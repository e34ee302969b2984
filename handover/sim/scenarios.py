"""Scenarios: everything a run needs, one typed dataclass loaded from YAML.

A scenario file holds one or more named scenarios (YAML anchors and merge
keys keep the variants short); `LoadScenario` reads one by name with Drake's
`yaml_load_typed` and validates every field, so bad input fails at load time
with a message naming the field, the value and what would be valid.
"""

import dataclasses
import math
from pathlib import Path

import numpy as np

from handover.human import arm as human_arm
from handover.human import ergonomics as human_ergonomics
from handover.perception.camera import CameraConfig
from handover.config import ConfigFileError, load_config, parse_yaml, require
from handover.perception.human_filter import HumanFilterConfig
from handover.human.body import HumanModelConfig
from handover.human.script import HumanScript
from handover.sim.overlays import ReplayOverlaysConfig
from handover.task.motion_plan import PlannerConfig
from handover.control.weights import NmpcConfig
from handover.task.phase_logic import SupervisorConfig
from handover.phases import Phase
from handover.robot.estimator import ESTIMATE_SOURCES, RobotEstimatorConfig
from handover.robot.sensors import RobotSensorsConfig
from handover.robot.config import RobotConfig
from handover.human.transfer import TransferConfig


@dataclasses.dataclass
class RobotStartConfig:
    """Where the robot starts: a random place behind the person (IV-B).

    Drawn once per run from the scenario's `random_seed`, relative to the
    person's initial pose; the robot starts hovering, level, its camera (x_B)
    facing the person's trunk.

    Attributes:
        distance: [min, max] horizontal distance from the trunk axis [m].
        bearing_deg: [min, max] bearing in F_Ht [deg]; 180 is right behind.
        height: [min, max] height of O_B relative to the trunk (shoulder line) [m].
        p_HtB: if given, [x, y, z] in F_Ht [m], instead of the random draw.
    """

    distance: list[float] = dataclasses.field(default_factory=lambda: [3.0, 6.0])
    bearing_deg: list[float] = dataclasses.field(default_factory=lambda: [135.0, 225.0])
    height: list[float] = dataclasses.field(default_factory=lambda: [-0.4, 0.4])
    p_HtB: list[float] | None = None

    def validate(self):
        for name in ("distance", "bearing_deg", "height"):
            value = getattr(self, name)
            require(len(value) == 2 and value[0] <= value[1] and all(map(math.isfinite, value)),
                    name, value, "[min, max] with min <= max")
        require(self.distance[0] > 0, "distance", self.distance, "distances > 0 m")
        require(self.p_HtB is None or (len(self.p_HtB) == 3
                                       and all(map(math.isfinite, self.p_HtB))),
                "p_HtB", self.p_HtB, "null or [x, y, z] in m")

    def sample(self, rng: np.random.Generator) -> np.ndarray:
        """p_HtB of the start: the fixed one, or a draw from the ranges."""
        if self.p_HtB is not None:
            return np.array(self.p_HtB, dtype=float)
        d = rng.uniform(*self.distance)
        bearing = math.radians(rng.uniform(*self.bearing_deg))
        z = rng.uniform(*self.height)
        return np.array([d * math.cos(bearing), d * math.sin(bearing), z])


@dataclasses.dataclass
class EstimationConfig:
    """How the robot knows itself and the person (IV-B).

    Attributes:
        robot: "estimated" (sensors and RobotEstimator) or "ground_truth".
        human: "estimated" (camera, ArUco, HumanFilter) or "ground_truth" (the
            controller gets the true person; the camera is then not sampled).
        robot_sensors: rates and noise of mocap, IMU and rotor sensors.
        robot_estimator: the robot's filter; null: matched to the sensors.
        human_filter: the person's Kalman filter.
    """

    robot: str = "estimated"
    human: str = "estimated"
    robot_sensors: RobotSensorsConfig = dataclasses.field(default_factory=RobotSensorsConfig)
    robot_estimator: RobotEstimatorConfig | None = None
    human_filter: HumanFilterConfig = dataclasses.field(default_factory=HumanFilterConfig)

    def validate(self):
        for name in ("robot", "human"):
            value = getattr(self, name)
            require(value in ESTIMATE_SOURCES, name, value, f"one of {ESTIMATE_SOURCES}")


@dataclasses.dataclass
class VisualizationConfig:
    """What the Meshcat replay records.

    Attributes:
        meshcat: record a replay (replay.html) of the run.
        publish_period: the replay's frame period for the geometry [s].
        overlays: the planner's reference, the NMPC's prediction, the camera's
            FoV and the guard cylinder (handover.sim.overlays).
    """

    meshcat: bool = True
    publish_period: float = 1.0 / 30.0
    overlays: ReplayOverlaysConfig = dataclasses.field(default_factory=ReplayOverlaysConfig)

    def validate(self):
        require(self.publish_period > 0, "publish_period", self.publish_period, "> 0 s")


def _power_of_two_multiple(period: float, of: float) -> bool:
    """Whether period == 2^j * of exactly, j >= 0."""
    m = period / of
    return m >= 1.0 and math.frexp(m)[0] == 0.5 and period == m * of


def replay_periods_off_the_grid(scenario) -> list[tuple[str, float]]:
    """The replay's periods (the geometry's frames, the overlays') that are
    not a power-of-two multiple of the camera's or the controller's period,
    as (name, period [s]).

    A periodic event ends the integrator's step at its time. A replay period
    P = 2^j Q of a period Q the run has anyway has its times k P = (2^j k) Q
    bit for bit (scaling by 2 is exact), so recording the replay changes no
    step and the run is the same with or without it. Any other period adds
    times (some only an ulp from the others'), and the closed loop, with the
    camera in it, makes those steps into a visibly different run.
    """
    grids = (1.0 / scenario.camera.rate_hz, scenario.nmpc.control_period)
    vis = scenario.visualization
    off = []
    for name, period in (("visualization.publish_period", vis.publish_period),
                         ("visualization.overlays.publish_period", vis.overlays.publish_period),
                         ("visualization.overlays.path_period", vis.overlays.path_period)):
        if not any(_power_of_two_multiple(period, q) for q in grids):
            off.append((name, period))
    return off


@dataclasses.dataclass
class SimulationConfig:
    """How the continuous states are integrated.

    Attributes:
        integrator: a Drake scheme (`GetIntegrationSchemes()`); the default
            fixed-step second-order Runge-Kutta is accurate to well under a
            millimetre for this plant at 2 ms and costs two derivative
            evaluations a step (error-controlled RK3 costs about four).
        max_step: the (largest) step [s]; 2 ms is the IMU's period, so the
            500 Hz events fall on step boundaries.
    """

    integrator: str = "runge_kutta2"
    max_step: float = 0.002

    def validate(self):
        from pydrake.systems.analysis import GetIntegrationSchemes
        require(self.integrator in GetIntegrationSchemes(), "integrator", self.integrator,
                f"one of {GetIntegrationSchemes()}")
        require(0 < self.max_step <= 0.01, "max_step", self.max_step, "in (0, 0.01] s")


@dataclasses.dataclass
class Scenario:
    """One run of the handover. Every field has a default: the paper's setting.

    Attributes:
        random_seed: seeds the robot's start, the sensor noise and every other
            draw of the run, so a run repeats exactly (it replaces
            `estimation.robot_sensors.random_seed`).
        duration: the longest the run lasts [s] (it ends earlier when the
            robot has retreated, if `stop_when_done`).
        stop_when_done: end the run when RETREAT has reached its end.
        stop_at_phase: end the run when this phase (a `Phase` name) begins,
            e.g. "REACH" for the approach alone; null: never.
        robot: the multi-rotor and its carried object.
        robot_start: where it starts.
        human: the person's body and markers.
        human_motion: the person's scripted walking.
        human_input: "scripted" (`human_motion`) or "live" (Meshcat controls).
        camera: the onboard camera (its FoV is the NMPC's, (19)).
        estimation: sensors and filters.
        planner: the approach path (IV-A).
        supervisor: the phase machine.
        transfer: how the person takes the object.
        nmpc: the controller (III). Its `body` is `human.body` when the
            Diagram is built (the person has one body); a different
            `nmpc.body` is an error, not silently replaced.
        predict_human_motion: false gives the NMPC u_h = 0 (Fig. 4, orange).
        visualization: the replay.
        simulation: the integrator.
    """

    random_seed: int = 0
    duration: float = 60.0
    stop_when_done: bool = True
    stop_at_phase: str | None = None
    robot: RobotConfig = dataclasses.field(default_factory=RobotConfig)
    robot_start: RobotStartConfig = dataclasses.field(default_factory=RobotStartConfig)
    human: HumanModelConfig = dataclasses.field(default_factory=HumanModelConfig)
    human_motion: HumanScript = dataclasses.field(default_factory=HumanScript)
    human_input: str = "scripted"
    camera: CameraConfig = dataclasses.field(default_factory=CameraConfig)
    estimation: EstimationConfig = dataclasses.field(default_factory=EstimationConfig)
    planner: PlannerConfig = dataclasses.field(default_factory=PlannerConfig)
    supervisor: SupervisorConfig = dataclasses.field(default_factory=SupervisorConfig)
    transfer: TransferConfig = dataclasses.field(default_factory=TransferConfig)
    nmpc: NmpcConfig = dataclasses.field(default_factory=NmpcConfig)
    predict_human_motion: bool = True
    visualization: VisualizationConfig = dataclasses.field(
        default_factory=VisualizationConfig)
    simulation: SimulationConfig = dataclasses.field(default_factory=SimulationConfig)

    def validate(self):
        require(isinstance(self.random_seed, int) and self.random_seed >= 0, "random_seed",
                self.random_seed, "an integer >= 0")
        require(self.duration > 0, "duration", self.duration, "> 0 s")
        require(self.human_input in ("scripted", "live"), "human_input", self.human_input,
                "'scripted' or 'live'")
        require(self.stop_at_phase is None or self.stop_at_phase in Phase.__members__,
                "stop_at_phase", self.stop_at_phase, f"null or one of {list(Phase.__members__)}")
        d_g = self.nmpc.guard_distance
        require(self.planner.navigation_radius > d_g + self.nmpc.guard_margin,
                "planner.navigation_radius", self.planner.navigation_radius,
                f"> nmpc.guard_distance + guard_margin = {d_g + self.nmpc.guard_margin} m")
        require(self.planner.approach_distance > d_g + self.nmpc.guard_margin,
                "planner.approach_distance", self.planner.approach_distance,
                f"> nmpc.guard_distance + guard_margin = {d_g + self.nmpc.guard_margin} m")
        require(self.robot_start.distance[0] > d_g + self.nmpc.guard_margin,
                "robot_start.distance", self.robot_start.distance,
                f"starting beyond nmpc.guard_distance + guard_margin = "
                f"{d_g + self.nmpc.guard_margin} m")
        human_ergonomics.validate_handover_distances(d_g, self.nmpc.ergonomics.d_ref,
                                                     self.human.body.arm())
        # The person has one body, `human.body`; the NMPC gets it (nmpc_config).
        require(self.nmpc.body in (human_arm.HumanBodyConfig(), self.human.body), "nmpc.body",
                self.nmpc.body, "left out: the NMPC uses human.body (set the person's "
                "body there)")

    def nmpc_config(self) -> NmpcConfig:
        """The NMPC's configuration with the scenario's one body of the person,
        its "auto" placement decided (`NmpcConfig.placed`): with the true
        person no perception worker takes the second core, so the RTI's
        preparation runs there."""
        return dataclasses.replace(self.nmpc, body=self.human.body).placed(
            free_core=self.estimation.human == "ground_truth")

    def receiving_side(self) -> str:
        """The arm that receives: configured, or for "auto" the side the robot
        starts on (decided once, so the NMPC and the person agree)."""
        return human_arm.receiving_side(self.human.body, self.start_p_HtB())

    def start_p_HtB(self) -> np.ndarray:
        """The robot's start in F_Ht (the draw of `robot_start` for this seed)."""
        return self.robot_start.sample(np.random.default_rng(self.random_seed))


def LoadScenario(*, filename: str | Path | None = None, data: str | None = None,
                 scenario_name: str | None = None,
                 defaults: Scenario | None = None, source: str | None = None) -> Scenario:
    """Loads and validates a `Scenario` (manipulation's `LoadScenario`).

    Args:
        filename: a YAML file, or
        data: YAML text.
        scenario_name: the top-level key of the scenario; None: the root.
        defaults: the values of omitted fields (default: `Scenario()`).
        source: where `data` came from, for messages (e.g. "--scenario_text").

    Raises:
        ConfigFileError (a FileNotFoundError; a missing file, YAML syntax, an
        unknown key or scenario, a wrong type), ConfigError (an invalid value,
        naming the field and the value); both `InputError`s.
    """
    return load_config(Scenario, filename=filename, data=data, name=scenario_name,
                       defaults=defaults if defaults is not None else Scenario(),
                       source=source)


def scenario_names(filename: str | Path) -> list[str]:
    """The scenarios of a file (its top-level keys that are not anchors' hosts,
    i.e. not starting with an underscore).

    Raises:
        ConfigFileError: the file is missing, is not YAML, or is not a mapping.
    """
    if not Path(filename).is_file():
        raise ConfigFileError("no such scenario file").with_source(str(filename))
    try:
        data = parse_yaml(Path(filename).read_text()) or {}
    except ConfigFileError as e:
        raise e.with_source(str(filename))
    if not isinstance(data, dict):
        raise ConfigFileError(f"holds a {type(data).__name__}, not a mapping of "
                              f"scenarios").with_source(str(filename))
    return [k for k in data if not str(k).startswith("_")]
