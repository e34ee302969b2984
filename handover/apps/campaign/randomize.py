"""What a campaign randomizes: the ranges (`CampaignConfig`, the `campaign:` of
diagrams/campaign.yaml), the robustness families and the ablations, and
`episode_scenario`, the scenario of one episode as a pure function of
(base scenario, config, family, variant, seed).
"""

import copy
import dataclasses
import math
from pathlib import Path

import numpy as np

from handover.frames import trunk_to_world
from handover.config import load_config, require
from handover.faults import FaultBursts
from handover.human.script import HumanMotionSegment, HumanProfile, HumanScript, HumanWaypoint
from handover.sim.scenarios import RobotStartConfig, Scenario

# A constant first word of the campaign's seed sequence, so its draws are not
# the sensors' (robot.sensors.sensor_noise seeds (seed, sensor, block)).
CAMPAIGN_STREAM = 0x4A0D0E5


def _require_range(value, name: str, low: float = -math.inf, high: float = math.inf,
                   unit: str = ""):
    require(len(value) == 2 and all(map(math.isfinite, value)) and value[0] <= value[1]
            and low <= value[0] and value[1] <= high, name, value,
            f"[min, max] with {low} <= min <= max <= {high} {unit}".strip())


def _uniform(rng: np.random.Generator, bounds) -> float:
    return float(rng.uniform(bounds[0], bounds[1]))


# --- the randomization ---------------------------------------------------------

@dataclasses.dataclass
class HumanMotionRanges:
    """The person's random walk: waypoints one after the other, each reached by
    turning to face it and walking, then turning to a random yaw and standing.

    Attributes:
        initial_yaw_deg: [min, max] of ψ_Ht at t = 0 [deg].
        waypoints: [min, max] number of waypoints (integers).
        step_distance: [min, max] length of each walk [m].
        area_radius: the waypoints stay within this distance of the start [m].
        speed: [min, max] walking speed [m/s] (human walking: up to ~1.5).
        wait: [min, max] standing time before each walk [s].
        turn_rate: [min, max] rate of the in-place turns [rad/s].
        final_yaw_deg: [min, max] yaw after each walk, relative to the initial
            yaw [deg] (the person turns back towards where they faced).
    """

    initial_yaw_deg: list[float] = dataclasses.field(default_factory=lambda: [-180.0, 180.0])
    waypoints: list[int] = dataclasses.field(default_factory=lambda: [0, 3])
    step_distance: list[float] = dataclasses.field(default_factory=lambda: [0.5, 2.0])
    area_radius: float = 2.5
    speed: list[float] = dataclasses.field(default_factory=lambda: [0.3, 1.2])
    wait: list[float] = dataclasses.field(default_factory=lambda: [1.0, 6.0])
    turn_rate: list[float] = dataclasses.field(default_factory=lambda: [0.5, 1.5])
    final_yaw_deg: list[float] = dataclasses.field(default_factory=lambda: [-60.0, 60.0])

    def validate(self):
        _require_range(self.initial_yaw_deg, "initial_yaw_deg", -360.0, 360.0, "deg")
        _require_range(self.waypoints, "waypoints", 0, 20)
        require(all(float(n).is_integer() for n in self.waypoints), "waypoints",
                self.waypoints, "integer counts")
        _require_range(self.step_distance, "step_distance", 0.0, 20.0, "m")
        require(math.isfinite(self.area_radius) and self.area_radius > 0, "area_radius",
                self.area_radius, "a radius > 0 m")
        # HumanWaypoint accepts up to 3 m/s; a walking person, up to ~2 m/s.
        _require_range(self.speed, "speed", 0.05, 2.0, "m/s")
        require(self.speed[0] > 0, "speed", self.speed, "speeds > 0 m/s")
        _require_range(self.wait, "wait", 0.0, 600.0, "s")
        _require_range(self.turn_rate, "turn_rate", 0.05, 5.0, "rad/s")
        _require_range(self.final_yaw_deg, "final_yaw_deg", -180.0, 180.0, "deg")

    def sample(self, rng: np.random.Generator, base: HumanScript) -> HumanScript:
        """A random walk: `base` with a drawn initial yaw, turn rate and
        waypoints, and no segments; the rest (the start, how the walks and
        turns ramp) is the base's."""
        p0 = np.asarray(base.initial_position, dtype=float)
        yaw0 = math.radians(_uniform(rng, self.initial_yaw_deg))
        n = int(rng.integers(int(self.waypoints[0]), int(self.waypoints[1]) + 1))
        turn_rate = _uniform(rng, self.turn_rate)
        waypoints = []
        p = p0.copy()
        for _ in range(n):
            step = _uniform(rng, self.step_distance)
            heading = rng.uniform(-math.pi, math.pi)
            d = step * np.array([math.cos(heading), math.sin(heading)])
            if np.linalg.norm(p + d - p0) > self.area_radius:
                d = -d  # walk the other way, back into the area
            q = p + d
            r = np.linalg.norm(q - p0)
            if r > self.area_radius:
                q = p0 + (q - p0) * (self.area_radius / r)
            p = q
            waypoints.append(HumanWaypoint(
                position=[float(q[0]), float(q[1])], speed=_uniform(rng, self.speed),
                wait=_uniform(rng, self.wait), face_direction=True,
                final_yaw=yaw0 + math.radians(_uniform(rng, self.final_yaw_deg))))
        return dataclasses.replace(base, initial_yaw=yaw0, turn_rate=turn_rate, segments=[],
                                   waypoints=waypoints)


@dataclasses.dataclass
class FamiliesConfig:
    """The parameters of the robustness families (`FAMILIES`).

    Attributes:
        noise_scale: "noise_x3" multiplies every robot-sensor sigma by this.
        walk_into_delay: [min, max] standing time before the person walks at
            the robot's start ("walk_into") [s].
        walk_into_speed: [min, max] its speed [m/s].
        walk_into_overshoot: how far past the robot's start the walk goes [m].
        turn_away_time: [min, max] time at which the person turns ("turn_away") [s].
        turn_away_angle_deg: [min, max] how far they turn (either way) [deg].
        turn_away_rate: [min, max] the turn's yaw rate [rad/s].
        walk_off_delay: [min, max] standing time before walking off ("walk_off") [s].
        walk_off_distance: [min, max] how far they walk off [m].
        walk_off_speed: [min, max] their speed [m/s].
        walk_off_spread_deg: the walk-off direction is away from the robot's
            start, ± this [deg].
        leave_delay: [min, max] standing time after the grasp before the
            person walks off with the object ("leave_after_grasp") [s].
        leave_heading_deg: [min, max] of the walk's direction from the trunk's
            forward axis at the grasp, either way [deg]: 0 walks at the robot
            (it is in front), 90 across its retreat, 180 away, out of the
            camera's view.
        leave_distance: [min, max] how far they walk [m].
        leave_speed: [min, max] their speed [m/s].
        leave_turn_probability: the chance they first turn in place to face
            the way they walk; else they step off sideways or backwards,
            facing as they were, at once (while the robot retreats).
        frame_loss, marker_loss: "marker_dropouts" sets the camera's
            `frame_loss` and `marker_loss` to these (faults.FaultBursts).
        solver_failures: "solver_failures" sets `nmpc.inject_failures` to this;
            bursts longer than nmpc.max_failures control periods reach the
            safe hover.
    """

    noise_scale: float = 3.0
    walk_into_delay: list[float] = dataclasses.field(default_factory=lambda: [0.5, 4.0])
    walk_into_speed: list[float] = dataclasses.field(default_factory=lambda: [0.8, 1.4])
    walk_into_overshoot: float = 1.0
    turn_away_time: list[float] = dataclasses.field(default_factory=lambda: [2.0, 8.0])
    turn_away_angle_deg: list[float] = dataclasses.field(default_factory=lambda: [90.0, 180.0])
    turn_away_rate: list[float] = dataclasses.field(default_factory=lambda: [0.8, 1.5])
    walk_off_delay: list[float] = dataclasses.field(default_factory=lambda: [2.0, 10.0])
    walk_off_distance: list[float] = dataclasses.field(default_factory=lambda: [6.0, 10.0])
    walk_off_speed: list[float] = dataclasses.field(default_factory=lambda: [1.0, 1.5])
    walk_off_spread_deg: float = 60.0
    leave_delay: list[float] = dataclasses.field(default_factory=lambda: [0.0, 1.0])
    leave_heading_deg: list[float] = dataclasses.field(default_factory=lambda: [0.0, 180.0])
    leave_distance: list[float] = dataclasses.field(default_factory=lambda: [2.0, 5.0])
    leave_speed: list[float] = dataclasses.field(default_factory=lambda: [0.6, 1.3])
    leave_turn_probability: float = 0.5
    #: "walk_approach": the walks and turns the person makes from the start
    #: on, while the robot is on its way (IV-C's case for prediction); the
    #: initial pose (and so the robot's start) stays the default draw's. The
    #: paper's walks are 0.5 m/s (diagrams/paper.yaml).
    walk_approach: HumanMotionRanges = dataclasses.field(
        default_factory=lambda: HumanMotionRanges(
            waypoints=[2, 4], step_distance=[1.0, 2.0], area_radius=2.5, speed=[0.3, 0.6],
            wait=[0.0, 1.5], turn_rate=[0.8, 1.5], final_yaw_deg=[-60.0, 60.0]))
    frame_loss: FaultBursts = dataclasses.field(default_factory=lambda: FaultBursts(
        rate_hz=0.2, duration_s=[0.1, 0.5], probability=0.8))
    marker_loss: FaultBursts = dataclasses.field(default_factory=lambda: FaultBursts(
        rate_hz=0.3, duration_s=[0.2, 1.0], probability=0.5))
    solver_failures: FaultBursts = dataclasses.field(default_factory=lambda: FaultBursts(
        rate_hz=0.2, duration_s=[0.02, 0.1], probability=1.0))

    def validate(self):
        require(math.isfinite(self.noise_scale) and self.noise_scale > 0, "noise_scale",
                self.noise_scale, "a factor > 0")
        for name in ("walk_into_delay", "turn_away_time", "walk_off_delay", "leave_delay"):
            _require_range(getattr(self, name), name, 0.0, 600.0, "s")
        for name in ("walk_into_speed", "walk_off_speed", "leave_speed"):
            _require_range(getattr(self, name), name, 0.05, 2.0, "m/s")
        _require_range(self.leave_heading_deg, "leave_heading_deg", 0.0, 180.0, "deg")
        _require_range(self.leave_distance, "leave_distance", 0.0, 100.0, "m")
        require(0.0 <= self.leave_turn_probability <= 1.0, "leave_turn_probability",
                self.leave_turn_probability, "a probability in [0, 1]")
        require(math.isfinite(self.walk_into_overshoot) and self.walk_into_overshoot >= 0,
                "walk_into_overshoot", self.walk_into_overshoot, "a distance >= 0 m")
        _require_range(self.turn_away_angle_deg, "turn_away_angle_deg", 0.0, 360.0, "deg")
        _require_range(self.turn_away_rate, "turn_away_rate", 0.05, 5.0, "rad/s")
        _require_range(self.walk_off_distance, "walk_off_distance", 0.0, 100.0, "m")
        require(math.isfinite(self.walk_off_spread_deg)
                and 0 <= self.walk_off_spread_deg <= 180, "walk_off_spread_deg",
                self.walk_off_spread_deg, "an angle in [0, 180] deg")


@dataclasses.dataclass
class CampaignConfig:
    """What a campaign randomizes per episode seed (the `campaign:` of a YAML file).

    Attributes:
        robot_start: ranges of the robot's start behind the person (distance
            [m], bearing in F_Ht [deg], height from the shoulder line [m]);
            drawn here and written into the episode's `robot_start.p_HtB`.
            Its own `p_HtB` must be null.
        human_motion: the person's random walk.
        human_height_m: [min, max] body height [m] (scales the arm, Winter).
        human_mass_kg: [min, max] body mass [kg].
        object_mass_kg: [min, max] the carried object's mass [kg] (the quadrotor
            lifts ~3.2 kg in all; the tool is 0.25 kg in the paper).
        randomize_noise_seed: the episode's `random_seed` (every sensor noise
            draw) is the episode seed; false keeps the base scenario's.
        families: parameters of the robustness families.
    """

    robot_start: RobotStartConfig = dataclasses.field(default_factory=RobotStartConfig)
    human_motion: HumanMotionRanges = dataclasses.field(default_factory=HumanMotionRanges)
    human_height_m: list[float] = dataclasses.field(default_factory=lambda: [1.60, 1.90])
    human_mass_kg: list[float] = dataclasses.field(default_factory=lambda: [55.0, 95.0])
    object_mass_kg: list[float] = dataclasses.field(default_factory=lambda: [0.15, 0.35])
    randomize_noise_seed: bool = True
    families: FamiliesConfig = dataclasses.field(default_factory=FamiliesConfig)

    def validate(self):
        require(self.robot_start.p_HtB is None, "robot_start.p_HtB", self.robot_start.p_HtB,
                "null (the campaign draws the start from the ranges)")
        _require_range(self.human_height_m, "human_height_m", 0.5, 2.5, "m")
        _require_range(self.human_mass_kg, "human_mass_kg", 10.0, 300.0, "kg")
        _require_range(self.object_mass_kg, "object_mass_kg", 0.0, 3.0, "kg")


def LoadCampaignConfig(*, filename: str | Path | None = None, data: str | None = None,
                       name: str | None = "campaign") -> CampaignConfig:
    """Loads and validates a `CampaignConfig` (the `name` key of the YAML)."""
    return load_config(CampaignConfig, filename=filename, data=data, name=name,
                       defaults=CampaignConfig())


# --- families and ablations ------------------------------------------------------

def _robot_start_in_world(scenario: Scenario) -> np.ndarray:
    """The robot's start p_WB (x, y) from the script's initial pose and p_HtB."""
    script = scenario.human_motion
    x_h = [*script.initial_position, 0.0, script.initial_yaw]
    return trunk_to_world(x_h, scenario.start_p_HtB())[:2]


def _family_noise_x3(scenario, cfg: FamiliesConfig, rng):
    sensors = scenario.estimation.robot_sensors
    k = cfg.noise_scale
    sensors = dataclasses.replace(
        sensors, mocap_sigma_position=k * sensors.mocap_sigma_position,
        mocap_sigma_attitude=k * sensors.mocap_sigma_attitude,
        gyro_sigma=k * sensors.gyro_sigma, accel_sigma=k * sensors.accel_sigma,
        rotor_sigma=k * sensors.rotor_sigma)
    return dataclasses.replace(scenario, estimation=dataclasses.replace(
        scenario.estimation, robot_sensors=sensors))


def _family_walk_into(scenario, cfg: FamiliesConfig, rng):
    script = scenario.human_motion
    p0 = np.asarray(script.initial_position, dtype=float)
    p_robot = _robot_start_in_world(scenario)
    u = (p_robot - p0) / np.linalg.norm(p_robot - p0)
    goal = p_robot + cfg.walk_into_overshoot * u
    return dataclasses.replace(scenario, human_motion=dataclasses.replace(
        script, segments=[], waypoints=[HumanWaypoint(
            position=[float(goal[0]), float(goal[1])], speed=_uniform(rng, cfg.walk_into_speed),
            wait=_uniform(rng, cfg.walk_into_delay), face_direction=True, final_yaw=None)]))


def _family_turn_away(scenario, cfg: FamiliesConfig, rng):
    script = scenario.human_motion
    t_turn = _uniform(rng, cfg.turn_away_time)
    angle = math.radians(_uniform(rng, cfg.turn_away_angle_deg))
    rate = _uniform(rng, cfg.turn_away_rate) * (1.0 if rng.random() < 0.5 else -1.0)
    return dataclasses.replace(scenario, human_motion=dataclasses.replace(
        script, waypoints=[], segments=[
            HumanMotionSegment(duration=t_turn, velocity=[0.0, 0.0, 0.0], frame="world",
                               yaw_rate=0.0),
            HumanMotionSegment(duration=angle / abs(rate), velocity=[0.0, 0.0, 0.0],
                               frame="world", yaw_rate=rate)]))


def _family_walk_off(scenario, cfg: FamiliesConfig, rng):
    script = scenario.human_motion
    p0 = np.asarray(script.initial_position, dtype=float)
    away = p0 - _robot_start_in_world(scenario)
    heading = math.atan2(away[1], away[0]) + math.radians(
        rng.uniform(-cfg.walk_off_spread_deg, cfg.walk_off_spread_deg))
    goal = p0 + _uniform(rng, cfg.walk_off_distance) * np.array(
        [math.cos(heading), math.sin(heading)])
    return dataclasses.replace(scenario, human_motion=dataclasses.replace(
        script, segments=[], waypoints=[HumanWaypoint(
            position=[float(goal[0]), float(goal[1])], speed=_uniform(rng, cfg.walk_off_speed),
            wait=_uniform(rng, cfg.walk_off_delay), face_direction=True, final_yaw=None)]))


def _family_leave_after_grasp(scenario, cfg: FamiliesConfig, rng):
    heading = math.radians(_uniform(rng, cfg.leave_heading_deg)) * (
        1.0 if rng.random() < 0.5 else -1.0)
    distance = _uniform(rng, cfg.leave_distance)
    leave = HumanWaypoint(
        position=[distance * math.cos(heading), distance * math.sin(heading)],
        speed=_uniform(rng, cfg.leave_speed), wait=_uniform(rng, cfg.leave_delay),
        face_direction=bool(rng.random() < cfg.leave_turn_probability), final_yaw=None)
    return dataclasses.replace(scenario, human_motion=dataclasses.replace(
        scenario.human_motion, after_grasp=[leave]))


def _family_walk_approach(scenario, cfg: FamiliesConfig, rng):
    script = scenario.human_motion
    yaw0 = math.degrees(script.initial_yaw)
    ranges = dataclasses.replace(cfg.walk_approach, initial_yaw_deg=[yaw0, yaw0])
    walks = dataclasses.replace(ranges.sample(rng, script), initial_yaw=script.initial_yaw)
    return dataclasses.replace(scenario, human_motion=walks)


def _family_marker_dropouts(scenario, cfg: FamiliesConfig, rng):
    camera = dataclasses.replace(scenario.camera, frame_loss=copy.deepcopy(cfg.frame_loss),
                                 marker_loss=copy.deepcopy(cfg.marker_loss))
    return dataclasses.replace(scenario, camera=camera)


def _family_solver_failures(scenario, cfg: FamiliesConfig, rng):
    nmpc = dataclasses.replace(scenario.nmpc,
                               inject_failures=copy.deepcopy(cfg.solver_failures))
    return dataclasses.replace(scenario, nmpc=nmpc)


@dataclasses.dataclass(frozen=True)
class Family:
    """A named kind of episode: a transform (scenario, FamiliesConfig, rng) ->
    scenario of the randomized scenario."""

    description: str
    transform: object


FAMILIES = {
    "default": Family("the default randomization", lambda s, cfg, rng: s),
    "noise_x3": Family("every robot-sensor sigma x noise_scale (3)", _family_noise_x3),
    "walk_into": Family("the person walks at the robot's start and past it",
                        _family_walk_into),
    "turn_away": Family("the person turns away (90-180 deg) mid-approach", _family_turn_away),
    "walk_off": Family("the person walks off, away from the robot", _family_walk_off),
    "leave_after_grasp": Family("the person walks off with the object right after taking "
                                "it: at the robot, across its retreat or away",
                                _family_leave_after_grasp),
    "walk_approach": Family("the person walks and turns while the robot approaches "
                            "(2-4 walks of 1-2 m at 0.3-0.6 m/s, short waits)",
                            _family_walk_approach),
    "marker_dropouts": Family("camera frames and markers lost in bursts",
                              _family_marker_dropouts),
    "solver_failures": Family("NMPC solves failing in bursts (injected)",
                              _family_solver_failures),
}


def _no_prediction(s: Scenario) -> Scenario:
    return dataclasses.replace(s, predict_human_motion=False)


def _no_ergonomics(s: Scenario) -> Scenario:
    # Only the arm-torque weights τ_h of y_e (15)-(17): y_z and y_ho still bring
    # the object to the hand, so the variant measures what the torque terms add.
    weights = {name: dataclasses.replace(w, ergonomics=[0.0, 0.0, *w.ergonomics[2:]])
               for name, w in s.nmpc.phase_weights.items()}
    return dataclasses.replace(s, nmpc=dataclasses.replace(s.nmpc, phase_weights=weights))


def _ground_truth(s: Scenario) -> Scenario:
    return dataclasses.replace(s, estimation=dataclasses.replace(
        s.estimation, robot="ground_truth", human="ground_truth"))


# ablation name -> (variant folder, transform)
ABLATIONS = {
    "prediction": ("no_prediction", _no_prediction),
    "ergonomics": ("no_ergonomics", _no_ergonomics),
    "perception": ("ground_truth", _ground_truth),
}
BASELINE = "baseline"


def episode_scenario(base: Scenario, config: CampaignConfig, seed: int, *,
                     family: str = "default", variant: str = BASELINE) -> Scenario:
    """The scenario of one episode: a pure function of its arguments.

    The draws come from `numpy.random.default_rng((CAMPAIGN_STREAM, seed))` in
    a fixed order (start, body, object, walk, then the family's), so every
    family and variant of a seed shares the start, the person and the object.

    Raises:
        ConfigError: an unknown family or variant.
    """
    require(family in FAMILIES, "family", family, f"one of {sorted(FAMILIES)}")
    fam = FAMILIES[family]
    variants = {BASELINE: None, **{v: t for v, t in ABLATIONS.values()}}
    require(variant in variants, "variant", variant, f"one of {sorted(variants)}")
    require(isinstance(seed, (int, np.integer)) and seed >= 0, "seed", seed,
            "an integer >= 0")
    rng = np.random.default_rng((CAMPAIGN_STREAM, int(seed)))
    base = copy.deepcopy(base)  # the episode shares no mutable part with the caller's
    p_HtB = config.robot_start.sample(rng)
    body = dataclasses.replace(base.human.body, height_m=_uniform(rng, config.human_height_m),
                               mass_kg=_uniform(rng, config.human_mass_kg))
    object_mass = _uniform(rng, config.object_mass_kg)
    script = config.human_motion.sample(rng, base.human_motion)
    scenario = dataclasses.replace(
        base,
        random_seed=int(seed) if config.randomize_noise_seed else base.random_seed,
        robot=dataclasses.replace(base.robot, object_mass=object_mass),
        robot_start=dataclasses.replace(base.robot_start,
                                        p_HtB=[float(v) for v in p_HtB]),
        human=dataclasses.replace(base.human, body=body),
        human_motion=script)
    scenario = fam.transform(scenario, config.families, rng)
    if variants[variant] is not None:
        scenario = variants[variant](scenario)
    # The pool's episodes already take the cores: no worker processes of
    # their own (the log is the same).
    if scenario.camera.pipeline == "worker":
        scenario = dataclasses.replace(scenario, camera=dataclasses.replace(
            scenario.camera, pipeline="main"))
    if scenario.nmpc.solver_process != "main":
        scenario = dataclasses.replace(scenario, nmpc=dataclasses.replace(
            scenario.nmpc, solver_process="main"))
    return scenario


def episode_parameters(scenario: Scenario) -> dict:
    """The randomized quantities of an episode, read back from its scenario."""
    p = scenario.start_p_HtB()
    script = scenario.human_motion
    profile = HumanProfile(script, 0.0)
    speeds = [w.speed for w in script.waypoints] + [
        float(np.linalg.norm(s.velocity)) for s in script.segments]
    path = 0.0
    prev = np.asarray(script.initial_position, dtype=float)
    for w in script.waypoints:
        path += float(np.linalg.norm(np.asarray(w.position) - prev))
        prev = np.asarray(w.position, dtype=float)
    sensors = scenario.estimation.robot_sensors
    return {
        "start_x_m": float(p[0]), "start_y_m": float(p[1]), "start_z_m": float(p[2]),
        "start_distance_m": float(math.hypot(p[0], p[1])),
        "start_bearing_deg": float(math.degrees(math.atan2(p[1], p[0])) % 360.0),
        "human_height_m": scenario.human.body.height_m,
        "human_mass_kg": scenario.human.body.mass_kg,
        "object_mass_kg": scenario.robot.object_mass if scenario.robot.object_mass
        is not None else scenario.robot.resolved().object_mass,
        "human_initial_yaw_deg": math.degrees(script.initial_yaw),
        "human_waypoints": len(script.waypoints),
        "human_segments": len(script.segments),
        "human_path_m": path,
        "human_max_speed_mps": max(speeds, default=0.0),
        "human_motion_end_s": profile.end_time,
        # The first walk after the grasp, from the trunk's forward axis then.
        "leave_heading_deg": math.degrees(math.atan2(script.after_grasp[0].position[1],
                                                     script.after_grasp[0].position[0]))
        if script.after_grasp else math.nan,
        "leave_speed_mps": script.after_grasp[0].speed if script.after_grasp else math.nan,
        "noise_seed": scenario.random_seed,
        "mocap_sigma_position_m": sensors.mocap_sigma_position,
        "predict_human_motion": scenario.predict_human_motion,
        "estimation": f"{scenario.estimation.robot}/{scenario.estimation.human}",
        "duration_s": scenario.duration,
    }


