"""`handover campaign`: many randomized handovers in parallel, and their statistics.

    handover campaign --scenario_file diagrams/paper.yaml [--scenario_name paper]
                      --episodes 100 [--workers N] [--backend local|ray] [--address A]
                      [--family NAME ...] [--ablation prediction|ergonomics|perception ...]
                      [--out DIR]

For each seed s (`--first_seed` … + `--episodes` − 1) and each arm (a family,
and the variant of an ablation), the episode's scenario is a pure function of
(base scenario, `CampaignConfig`, family, variant, s) (`episode_scenario`); it
is written, field by field, to DIR/<family>/<variant>/episode_<s>/scenario.yaml
and run there with `handover.apps.run.run` (no replay by default). Then DIR gets
campaign.csv (a row per episode: seed, the randomized parameters, every metric
of metrics.json, status, error, the replay command) and report.html
(campaign_report.py).

- Parallel: a local process pool ('spawn' context: Drake's threads and a fork
  do not mix; the workers do not import the caller's main script, so a script
  needs no `if __name__ == "__main__":` guard; a worker process runs
  `EPISODES_PER_WORKER` episodes, then a fresh one takes over) or Ray tasks (`--backend ray`,
  an optional dependency, imported only then). The episode function
  (`run_episode`) is the same for both.
- Resumable: an episode whose result.json exists and whose scenario.yaml loads
  as the scenario it would run again is skipped (failures too, unless `--retry_failed`).
  Each result records the code that ran it (`code_version`: the package
  version and git commit); an episode of other code is kept, with a warning,
  and the report says when its rows come from more than one version.
- Failures never stop the campaign: an exception is recorded with its message
  and traceback; a worker process that dies (a segfault) breaks the pool, the
  episodes that were in flight are re-run one by one, alone, and the one whose
  process dies again is recorded as crashed.

Test hook (documented, used by tests/apps/test_campaign.py): `--inject_failure S`
writes seed S's scenario with an invalid field (duration = -1), so loading it
in the worker raises the ConfigError the user would see; `--inject_failure S:exit`
makes the worker process exit abruptly (os._exit) before the run, as a crash
in native code would; `--inject_failure S:demand` fails a real DRAKE_DEMAND in
the worker (non-finite coefficients given to a MathematicalProgram
constraint), which pydrake raises as SystemExit.
"""

import argparse
import concurrent.futures as cf
import contextlib
import copy
import dataclasses
import faulthandler
import json
import logging
import math
import multiprocessing.context
import os
import shlex
import signal
import subprocess
import sys
import time
import traceback
import types
from pathlib import Path

import numpy as np

from handover import __version__, cli
from handover.config import ConfigError, InputError, load_config, require
from handover.faults import FaultBursts
from handover.human.walker import HumanMotionSegment, HumanScript, HumanWaypoint
from handover.sim.scenarios import LoadScenario, RobotStartConfig, Scenario
from handover.utils import atomic_write_text, atomic_writer

logger = logging.getLogger(__name__)

# A constant first word of the campaign's seed sequence, so its draws are not
# the sensors' (robot_sensors.noise_generator seeds (seed, sensor, k)).
CAMPAIGN_STREAM = 0x4A0D0E5

RESULT_FILE = "result.json"
SCENARIO_FILE = "scenario.yaml"
# The Python stacks of a worker that died of a fatal signal in this episode.
NATIVE_CRASH_FILE = "native_crash.txt"
TABLE_FILE = "campaign.csv"
INFO_FILE = "campaign.json"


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
    frame_loss: FaultBursts = dataclasses.field(default_factory=lambda: FaultBursts(
        rate_hz=0.2, duration_s=[0.1, 0.5], probability=0.8))
    marker_loss: FaultBursts = dataclasses.field(default_factory=lambda: FaultBursts(
        rate_hz=0.3, duration_s=[0.2, 1.0], probability=0.5))
    solver_failures: FaultBursts = dataclasses.field(default_factory=lambda: FaultBursts(
        rate_hz=0.2, duration_s=[0.02, 0.1], probability=1.0))

    def validate(self):
        require(math.isfinite(self.noise_scale) and self.noise_scale > 0, "noise_scale",
                self.noise_scale, "a factor > 0")
        for name in ("walk_into_delay", "turn_away_time", "walk_off_delay"):
            _require_range(getattr(self, name), name, 0.0, 600.0, "s")
        for name in ("walk_into_speed", "walk_off_speed"):
            _require_range(getattr(self, name), name, 0.05, 2.0, "m/s")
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
    p_HtB = scenario.start_p_HtB()
    c, s = math.cos(script.initial_yaw), math.sin(script.initial_yaw)
    return np.asarray(script.initial_position, dtype=float) + np.array(
        [c * p_HtB[0] - s * p_HtB[1], s * p_HtB[0] + c * p_HtB[1]])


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
    "marker_dropouts": Family("camera frames and markers lost in bursts",
                              _family_marker_dropouts),
    "solver_failures": Family("NMPC solves failing in bursts (injected)",
                              _family_solver_failures),
}

# ablation name -> (variant folder, transform)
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
    return scenario


def episode_parameters(scenario: Scenario) -> dict:
    """The randomized quantities of an episode, read back from its scenario."""
    from handover.human.walker import HumanProfile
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
        "noise_seed": scenario.random_seed,
        "mocap_sigma_position_m": sensors.mocap_sigma_position,
        "predict_human_motion": scenario.predict_human_motion,
        "estimation": f"{scenario.estimation.robot}/{scenario.estimation.human}",
        "duration_s": scenario.duration,
    }


# --- the scenario file of an episode ----------------------------------------------

def dump_scenario(scenario: Scenario, name: str) -> str:
    """The scenario as YAML, every field written (Drake's yaml_dump_typed), under
    the key `name`, so `LoadScenario(data=..., scenario_name=name)` reads it back."""
    from pydrake.common.yaml import yaml_dump_typed
    header = ("# Written by `handover campaign`: every field of the episode's scenario.\n"
              f"# Replay: handover run --scenario_file <this file> --scenario_name {name}\n")
    return header + yaml_dump_typed(scenario, schema=Scenario, child_name=name)


@dataclasses.dataclass(frozen=True)
class Episode:
    """One episode of a campaign (what the parent knows before running it)."""

    family: str
    variant: str
    seed: int
    out_dir: Path
    scenario_name: str
    scenario_yaml: str
    params: dict

    @property
    def arm(self) -> str:
        return f"{self.family}/{self.variant}"

    def task(self, meshcat: bool, inject: str | None) -> dict:
        """What the worker needs (plain data: picklable, Ray-serializable)."""
        return {"family": self.family, "variant": self.variant, "seed": self.seed,
                "out_dir": str(self.out_dir), "scenario_name": self.scenario_name,
                "scenario_yaml": self.scenario_yaml, "meshcat": meshcat, "inject": inject}


def replay_command(scenario_file: Path, scenario_name: str, seed: int,
                   out: Path | None = None) -> str:
    """The `handover run` command line that replays an episode."""
    cmd = ["handover", "run", "--scenario_file", str(scenario_file),
           "--scenario_name", scenario_name, "--seed", str(seed)]
    if out is not None:
        cmd += ["--out", str(out)]
    return shlex.join(cmd)


def code_version() -> str:
    """The code that runs here: the package version, and when the package is a
    git checkout its commit (+".dirty" with uncommitted changes to tracked
    files), e.g. "0.1.0+gee664ac1f2b3.dirty". Computed once per process."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        root = Path(__file__).resolve().parents[2]
        version = __version__
        try:
            def git(*args):
                return subprocess.run(["git", "-C", str(root), *args], capture_output=True,
                                      text=True, timeout=10, check=True).stdout.strip()
            if Path(git("rev-parse", "--show-toplevel")).resolve() == root:
                version += "+g" + git("rev-parse", "--short=12", "HEAD")
                if git("status", "--porcelain", "--untracked-files=no"):
                    version += ".dirty"
        except (OSError, subprocess.SubprocessError):
            pass  # an installed package, or no git: the version alone
        _CODE_VERSION = version
    return _CODE_VERSION


_CODE_VERSION = None


# --- running one episode (in a worker) ---------------------------------------------

# One thread per worker: the workers are the parallelism. LP_NUM_THREADS is
# Mesa llvmpipe's (the camera's renderer): two workers rendering with one
# thread each render ~7 % faster than with two each on this 2-core machine.
# They are in the worker's environment from its start (`_worker_environment`):
# unpickling the initializer imports this module, so pydrake (its libgomp)
# and cv2 (its own OpenBLAS) are loaded, and have read them, before
# `_worker_init` runs. A variable the user set is kept.
WORKER_THREAD_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
                     "MKL_NUM_THREADS": "1", "LP_NUM_THREADS": "1"}

# Episodes a worker process runs before a fresh one replaces it. Each
# episode's Diagram stays alive in its process (pydrake keeps a Diagram with
# Python LeafSystems from being collected, ~25 MB an episode: a worker grew
# from 1.0 to 1.7 GB in 50 minutes), and whatever else a long-lived process
# accumulates goes with it.
EPISODES_PER_WORKER = 12


def _worker_init():
    # Ctrl-C in a terminal reaches every process of its group: the workers
    # leave it to the parent, which stops scheduling and decides what to keep.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    for var, value in WORKER_THREAD_ENV.items():
        os.environ.setdefault(var, value)
    logging.basicConfig(level=logging.WARNING,
                        format="%(levelname)s %(name)s [episode worker]: %(message)s")


def _end_state(log_file: Path) -> dict:
    """How the run ended, from its log.npz: final phase and planar distance."""
    from handover.phases import Phase
    with np.load(log_file) as log:
        if len(log["t"]) == 0:
            return {}
        return {"final_phase": Phase.from_value(log["phase"][-1, 0]).name,
                "final_planar_distance_m": float(log["d_hr"][-1])}


def _fail_a_drake_demand():
    """The test hook "demand": what the NMPC once did in a campaign episode."""
    from pydrake.solvers import MathematicalProgram
    prog = MathematicalProgram()
    x = prog.NewContinuousVariables(1)
    constraint = prog.AddLinearConstraint(np.eye(1), [0.0], [1.0], x)
    constraint.evaluator().UpdateCoefficients(np.full((1, 1), np.inf), [0.0], [1.0])


@contextlib.contextmanager
def native_traceback(out_dir: Path):
    """While an episode runs: if its process dies of a fatal signal (SIGSEGV,
    or SIGABRT from glibc's heap checks), faulthandler writes every thread's
    Python stack to out_dir/NATIVE_CRASH_FILE. Appended, so the trace of a
    worker that died survives the episode's re-run alone; the file is removed
    when it stayed empty. (Two campaign workers have died so, of "free():
    corrupted unsorted chunks" and "malloc(): unsorted double linked list
    corrupted", their episodes passing when re-run.)"""
    out_dir.mkdir(parents=True, exist_ok=True)
    path = out_dir / NATIVE_CRASH_FILE
    was_enabled = faulthandler.is_enabled()  # pytest's, in a test run in-process
    with open(path, "a") as f:
        faulthandler.enable(file=f, all_threads=True)
        try:
            yield path
        finally:
            faulthandler.disable()
            if was_enabled:
                faulthandler.enable(file=sys.__stderr__, all_threads=True)
    if path.stat().st_size == 0:
        path.unlink()


def run_episode(task: dict) -> dict:
    """Runs one episode (the function the pool and Ray both run). Never raises
    for a failing episode: the result says `status` "ok" or "failed" with the
    error and its traceback."""
    if task.get("inject") == "exit":
        os._exit(70)  # the test hook: a worker dying as a native crash would
    from handover.apps.run import run
    wall0, cpu0 = time.perf_counter(), time.process_time()
    result = {"family": task["family"], "variant": task["variant"], "seed": task["seed"],
              "pid": os.getpid(), "host": os.uname().nodename, "status": "ok",
              "error": "", "traceback": "", "code_version": code_version()}
    try:
        if task.get("inject") == "demand":
            _fail_a_drake_demand()
        scenario = LoadScenario(data=task["scenario_yaml"],
                                scenario_name=task["scenario_name"])
        out = Path(task["out_dir"])
        with native_traceback(out):
            run(scenario=scenario, out_dir=out, meshcat=task["meshcat"], progress=False)
        result.update(_end_state(out / "log.npz"))
    except (Exception, SystemExit) as e:  # every failure is recorded; the campaign goes on
        # SystemExit: pydrake raises it for a failed DRAKE_DEMAND. Uncaught,
        # the pool hands it to the parent, which exits (the whole campaign).
        result.update(status="failed", error=f"{type(e).__name__}: {e}",
                      traceback=traceback.format_exc())
        logger.warning("episode %s/%s seed %d failed: %s", task["family"], task["variant"],
                       task["seed"], result["error"])
    result.update(wall_s=time.perf_counter() - wall0, cpu_s=time.process_time() - cpu0,
                  finished=time.time())
    return result


def _crashed(task: dict, why: str) -> dict:
    return {"family": task["family"], "variant": task["variant"], "seed": task["seed"],
            "pid": None, "host": None, "status": "crashed", "error": why,
            "traceback": "", "wall_s": None, "cpu_s": None, "finished": time.time(),
            "code_version": code_version()}


# --- backends -----------------------------------------------------------------

@contextlib.contextmanager
def _main_module_hidden():
    """While a worker process starts: a stand-in `__main__` with no file and no
    spec, so 'spawn' tells the child to import no main module.

    'spawn' runs the parent's main script again in every child (as
    `__mp_main__`, spawn.get_preparation_data), so a script that calls
    `run_campaign` without an `if __name__ == "__main__":` guard started a
    campaign again in each worker, which died. The workers need none of it:
    the initializer and the episode function are this module's."""
    main = sys.modules.get("__main__")
    sys.modules["__main__"] = types.ModuleType("__main__")
    try:
        yield
    finally:
        if main is None:
            del sys.modules["__main__"]
        else:
            sys.modules["__main__"] = main


@contextlib.contextmanager
def _worker_environment():
    """While a worker process starts: `WORKER_THREAD_ENV` in os.environ, for
    the variables the user did not set; os.environ is restored after."""
    added = [var for var in WORKER_THREAD_ENV if var not in os.environ]
    os.environ.update({var: WORKER_THREAD_ENV[var] for var in added})
    try:
        yield
    finally:
        for var in added:
            os.environ.pop(var, None)


class _SpawnProcessWithoutMain(multiprocessing.context.SpawnProcess):
    """A 'spawn' process whose child does not import the parent's main script
    and starts with `WORKER_THREAD_ENV`."""

    def start(self):
        with _main_module_hidden(), _worker_environment():
            super().start()


class _SpawnContextWithoutMain(multiprocessing.context.SpawnContext):
    """The 'spawn' context of the campaign's pool (processes: `_SpawnProcessWithoutMain`).
    'spawn', not 'fork': Drake's threads and a fork do not mix."""

    Process = _SpawnProcessWithoutMain


SPAWN_CONTEXT = _SpawnContextWithoutMain()


def _terminate_workers(pool: cf.ProcessPoolExecutor) -> None:
    """Kills a pool's worker processes at once (their episodes are abandoned)."""
    if hasattr(pool, "terminate_workers"):  # Python >= 3.14
        pool.terminate_workers()
        return
    for process in list((getattr(pool, "_processes", None) or {}).values()):
        with contextlib.suppress(Exception):
            process.terminate()


def _pool_pass(tasks: list[dict], workers: int, on_result, stop=None) -> tuple[list, list]:
    """Runs tasks in one process pool until done, until the pool breaks, until
    it has started `workers * EPISODES_PER_WORKER` of them (so its processes
    are replaced) or until `stop.requested` (then the episodes in flight
    finish, no new one starts). A KeyboardInterrupt (a second Ctrl-C) kills
    the workers and propagates: the episodes in flight are abandoned,
    unrecorded.

    Returns (suspects, unsubmitted): the tasks in flight when a worker died,
    and those not started yet.
    """
    queue = list(tasks)
    inflight = {}
    suspects = []
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=SPAWN_CONTEXT,
                                  initializer=_worker_init)
    stopping = lambda: stop is not None and stop.requested  # noqa: E731
    budget = workers * EPISODES_PER_WORKER
    try:
        while queue or inflight:
            while (queue and len(inflight) < workers and not suspects and not stopping()
                   and budget > 0):
                task = queue.pop(0)
                inflight[pool.submit(run_episode, task)] = task
                budget -= 1
            if not inflight:
                break
            # A timeout, so that a Ctrl-C stops scheduling within a second.
            done, _ = cf.wait(inflight, timeout=0.5, return_when=cf.FIRST_COMPLETED)
            for future in done:
                task = inflight.pop(future)
                try:
                    on_result(future.result())
                except cf.process.BrokenProcessPool:
                    suspects.append(task)
            if suspects:  # the pool is broken: collect the rest of the flight
                for future, task in inflight.items():
                    try:
                        on_result(future.result())
                    except cf.process.BrokenProcessPool:
                        suspects.append(task)
                inflight.clear()
                break
    except KeyboardInterrupt:
        _terminate_workers(pool)
        raise
    finally:  # on an interrupt too: what has not started is not started
        pool.shutdown(wait=True, cancel_futures=True)
    return suspects, queue


def run_local(tasks: list[dict], workers: int, on_result, stop=None) -> None:
    """Runs the tasks in a local 'spawn' process pool of `workers` processes.

    A worker that dies takes the pool down; the episodes then in flight are
    re-run alone, each in a fresh one-process pool, and the one that dies
    again is recorded as crashed; the others go on in a fresh pool. A pool
    runs at most `EPISODES_PER_WORKER` episodes a worker, then a fresh pool
    takes the rest. Once `stop.requested`, no new episode starts (`_pool_pass`).
    """
    queue = list(tasks)
    while queue and not (stop is not None and stop.requested):
        suspects, queue = _pool_pass(queue, workers, on_result, stop)
        if suspects:
            logger.warning("a worker process died with %s in flight; each is re-run alone "
                           "(a Python stack, if the process died of a signal, is in its "
                           "folder's %s)", ", ".join(
                               f"{t['family']}/{t['variant']} seed {t['seed']}"
                               for t in suspects), NATIVE_CRASH_FILE)
        for task in suspects:
            if stop is not None and stop.requested:
                break
            again, _ = _pool_pass([task], 1, on_result)
            for t in again:
                logger.error("episode %s/%s seed %d: its worker process died",
                             t["family"], t["variant"], t["seed"])
                on_result(_crashed(t, "the worker process died (a crash in native code "
                                      "or os._exit; rerun it alone to see why)"))


def import_ray():
    """Ray, or an error that says how to get it (it is an optional extra)."""
    try:
        import ray
    except ImportError as e:
        raise RuntimeError("--backend ray needs Ray, an optional dependency: "
                           "pip install 'ray>=2.9' (or the project's [ray] extra)") from e
    return ray


def run_ray(tasks: list[dict], workers: int, on_result, address: str | None = None,
            stop=None) -> None:
    """Runs the tasks as Ray tasks (`ray.init(address=address)`; None starts a
    local instance with `workers` CPUs). On a cluster, every node needs this
    package installed and `--out` on a file system all nodes share. Once
    `stop.requested`, the tasks not yet finished are cancelled (Ray queued
    them all at once, so there is no "in flight" to wait for)."""
    ray = import_ray()
    started = not ray.is_initialized()
    if started:
        kwargs = dict(address=address, include_dashboard=False, log_to_driver=False,
                      runtime_env={"env_vars": dict(WORKER_THREAD_ENV)})
        if address is None:
            kwargs["num_cpus"] = workers
        ray.init(**kwargs)
    try:
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_episode)
        refs = {remote.remote(task): task for task in tasks}
        while refs:
            if stop is not None and stop.requested:
                for ref in refs:
                    ray.cancel(ref, force=True)
                break
            done, _ = ray.wait(list(refs), num_returns=1, timeout=0.5)
            for ref in done:
                task = refs.pop(ref)
                try:
                    on_result(ray.get(ref))
                except ray.exceptions.RayError as e:
                    on_result(_crashed(task, f"{type(e).__name__}: {e}"))
    finally:
        if started:
            ray.shutdown()


def _ray_episode(task: dict) -> dict:
    _worker_init()
    return run_episode(task)


# --- the campaign ----------------------------------------------------------------

def plan_episodes(base: Scenario, config: CampaignConfig, out_dir: Path, seeds,
                  families=("default",), ablations=(), inject: dict | None = None
                  ) -> list[Episode]:
    """Every episode of a campaign: seeds × families × (baseline + ablations)."""
    for name in ablations:
        require(name in ABLATIONS, "ablation", name, f"one of {sorted(ABLATIONS)}")
    inject = inject or {}
    variants = [BASELINE] + [ABLATIONS[a][0] for a in ablations]
    episodes = []
    for family in families:
        for variant in variants:
            for seed in seeds:
                scenario = episode_scenario(base, config, seed, family=family,
                                            variant=variant)
                params = episode_parameters(scenario)
                name = f"episode_{seed:04d}"
                if inject.get(seed) == "raise":
                    scenario = dataclasses.replace(scenario, duration=-1.0)
                episodes.append(Episode(
                    family=family, variant=variant, seed=int(seed),
                    out_dir=Path(out_dir) / family / variant / name, scenario_name=name,
                    scenario_yaml=dump_scenario(scenario, name), params=params))
    return episodes


def _is_done(ep: Episode, retry_failed: bool) -> bool:
    result_file = ep.out_dir / RESULT_FILE
    scenario_file = ep.out_dir / SCENARIO_FILE
    if not (result_file.is_file() and scenario_file.is_file()):
        return False
    if _scenario_changed(ep):
        return False
    try:
        result = json.loads(result_file.read_text())
    except json.JSONDecodeError:
        return False
    if result.get("status") == "ok":
        return (ep.out_dir / "metrics.json").is_file()
    return not retry_failed


def _scenario_changed(ep: Episode) -> bool:
    """Whether the episode's folder holds a scenario other than the one it would
    run: compared as loaded `Scenario` values, so a field this code added
    (written now, absent from an older file, which loads its default) or a
    change of layout alone does not count; what the code does is
    `code_version`'s to say."""
    scenario_file = ep.out_dir / SCENARIO_FILE
    if not scenario_file.is_file():
        return False
    saved = scenario_file.read_text()
    if saved == ep.scenario_yaml:
        return False
    try:
        return (LoadScenario(data=saved, scenario_name=ep.scenario_name)
                != LoadScenario(data=ep.scenario_yaml, scenario_name=ep.scenario_name))
    except Exception:  # unreadable, or the scenario it would run is invalid: changed
        return True


def _warn_other_code(kept: list[Episode]) -> None:
    """One warning for the kept episodes that other code ran. They are kept:
    most commits do not change what an episode does; a new --out runs all."""
    other = {}
    for ep in kept:
        ran_with = json.loads((ep.out_dir / RESULT_FILE).read_text()).get("code_version")
        if ran_with != code_version():
            other.setdefault(ran_with or "unknown", []).append(ep.seed)
    for version, seeds in other.items():
        logger.warning("%d episodes kept from code %s (this is %s), seeds %s; a new --out "
                       "folder runs them with this code", len(seeds), version,
                       code_version(), _seed_ranges(seeds))


def _seed_ranges(seeds) -> str:
    """[0, 1, 2, 5] -> "0-2, 5"."""
    seeds, parts = sorted(set(seeds)), []
    for s in seeds:
        if parts and s == parts[-1][1] + 1:
            parts[-1][1] = s
        else:
            parts.append([s, s])
    return ", ".join(f"{a}-{b}" if b > a else f"{a}" for a, b in parts)


def _write_json(path: Path, data) -> None:
    atomic_write_text(path, json.dumps(data, indent=2) + "\n")  # whole or absent


def _flatten(prefix: str, value, out: dict) -> None:
    if isinstance(value, (list, tuple)):
        for i, v in enumerate(value):
            _flatten(f"{prefix}_{i}", v, out)
    else:
        out[prefix] = value


def table_rows(episodes: list[Episode]) -> list[dict]:
    """A row per episode: identity, parameters, every metric, status, error, replay."""
    rows = []
    for ep in episodes:
        row = {"family": ep.family, "variant": ep.variant, "seed": ep.seed}
        row.update(ep.params)
        result_file = ep.out_dir / RESULT_FILE
        result = json.loads(result_file.read_text()) if result_file.is_file() else {
            "status": "not_run", "error": ""}
        row["status"] = result.get("status")
        row["error"] = result.get("error", "")
        for key in ("final_phase", "final_planar_distance_m", "wall_s", "cpu_s", "pid",
                    "code_version"):
            row[key] = result.get(key)
        metrics_file = ep.out_dir / "metrics.json"
        if result.get("status") == "ok" and metrics_file.is_file():
            for key, value in json.loads(metrics_file.read_text()).items():
                _flatten(key, value, row)
        row["out_dir"] = str(ep.out_dir)
        row["replay"] = replay_command(ep.out_dir / SCENARIO_FILE, ep.scenario_name, ep.seed,
                                       ep.out_dir / "replay")
        rows.append(row)
    return rows


def write_table(rows: list[dict], path: Path) -> None:
    """campaign.csv: the union of the rows' columns, in first-seen order."""
    import csv
    columns = []
    for row in rows:
        columns += [k for k in row if k not in columns]
    with atomic_writer(path, "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=columns, restval="")
        writer.writeheader()
        for row in rows:
            writer.writerow({k: ("" if v is None else v) for k, v in row.items()})


def run_campaign(*, base: Scenario, config: CampaignConfig, out_dir: str | Path,
                 episodes: int, first_seed: int = 0, families=("default",), ablations=(),
                 workers: int | None = None, backend: str = "local",
                 address: str | None = None, meshcat: bool = False,
                 retry_failed: bool = False, inject_failure: dict | None = None,
                 base_description: dict | None = None, stop=None) -> dict:
    """Runs (or resumes) a campaign into `out_dir`; writes campaign.csv,
    campaign.json and report.html. Returns the report's summary
    (`campaign_report.write_report`: per-arm statistics, targets, paired
    ablations, worst episodes).

    Args:
        base: the scenario every episode randomizes.
        config: the randomization.
        out_dir: the campaign folder.
        episodes: how many seeds, from `first_seed`.
        families: names in `FAMILIES`.
        ablations: names in `ABLATIONS`; each seed also runs each variant.
        workers: parallel episodes (default: the machine's CPU count).
        backend: "local" (process pool) or "ray".
        address: the Ray cluster (None: a local instance).
        meshcat: record replay.html in each episode folder.
        retry_failed: re-run the episodes recorded as failed.
        inject_failure: test hook, {seed: "raise" | "exit" | "demand"} (module
            docstring).
        base_description: how the base was given (file, name), for the report.
        stop: a `cli.StopRequest`: once requested, no new episode starts, the
            ones in flight finish, and the outputs cover what finished (a
            KeyboardInterrupt, its second Ctrl-C, abandons those in flight).
            The summary then says `interrupted`; running the campaign again
            into `out_dir` resumes it.
    """
    require(episodes >= 1, "episodes", episodes, "an integer >= 1")
    require(backend in ("local", "ray"), "backend", backend, "'local' or 'ray'")
    workers = workers or os.cpu_count() or 1
    require(workers >= 1, "workers", workers, "an integer >= 1")
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    inject_failure = inject_failure or {}
    seeds = list(range(first_seed, first_seed + episodes))
    plan = plan_episodes(base, config, out_dir, seeds, families, ablations, inject_failure)
    todo, kept = [], []
    for ep in plan:
        (kept if _is_done(ep, retry_failed) else todo).append(ep)
    logger.info("campaign %s: %d episodes, %d to run, %d already done", out_dir, len(plan),
                len(todo), len(plan) - len(todo))
    changed = [ep.seed for ep in todo if _scenario_changed(ep)]
    if changed:
        logger.warning("%d episodes in %s ran another scenario (the base, the ranges or "
                       "the code's defaults changed); running them again: seeds %s",
                       len(changed), out_dir, _seed_ranges(changed))
    _warn_other_code(kept)
    by_key = {(ep.family, ep.variant, ep.seed): ep for ep in todo}
    tasks = []
    for ep in todo:
        ep.out_dir.mkdir(parents=True, exist_ok=True)
        (ep.out_dir / RESULT_FILE).unlink(missing_ok=True)
        (ep.out_dir / SCENARIO_FILE).write_text(ep.scenario_yaml)
        kind = inject_failure.get(ep.seed)
        tasks.append(ep.task(meshcat, kind if kind in ("exit", "demand") else None))
    count = {"done": 0}

    def on_result(result: dict):
        ep = by_key[(result["family"], result["variant"], result["seed"])]
        _write_json(ep.out_dir / RESULT_FILE, result)
        count["done"] += 1
        elapsed = time.perf_counter() - wall0
        left = elapsed / count["done"] * (len(tasks) - count["done"])
        logger.info("[%d/%d] %s seed %d: %s %s (%.0f min left at this pace)", count["done"],
                    len(tasks), ep.arm, ep.seed, result["status"],
                    result.get("error", "")[:200], left / 60.0)

    wall0 = time.perf_counter()
    started = time.time()
    abandoned = False
    try:
        if tasks:
            if backend == "ray":
                run_ray(tasks, workers, on_result, address, stop)
            else:
                run_local(tasks, workers, on_result, stop)
    except KeyboardInterrupt:  # a second Ctrl-C: the episodes in flight are dropped
        abandoned = True
    wall = time.perf_counter() - wall0
    result_files = [by_key[(t["family"], t["variant"], t["seed"])].out_dir / RESULT_FILE
                    for t in tasks]
    results = [json.loads(f.read_text()) for f in result_files if f.is_file()]
    info_file = out_dir / INFO_FILE
    info = json.loads(info_file.read_text()) if info_file.is_file() else {"invocations": []}
    info.update(base=base_description or {}, config=dataclasses.asdict(config),
                families=list(families), ablations=list(ablations), seeds=seeds)
    interrupted = abandoned or (stop is not None and stop.requested)
    info["invocations"].append({
        "started": started, "wall_s": wall, "backend": backend, "workers": workers,
        "cpu_count": os.cpu_count(), "episodes_run": len(results),
        "episodes_planned": len(tasks), "interrupted": interrupted,
        "episode_wall_s": sum(r["wall_s"] or 0.0 for r in results),
        "episode_cpu_s": sum(r["cpu_s"] or 0.0 for r in results),
        "worker_pids": sorted({r["pid"] for r in results if r.get("pid") is not None}),
    })
    _write_json(info_file, info)
    summary = write_outputs(out_dir, plan, info)
    summary["interrupted"] = interrupted
    summary["episodes_done"] = len(plan) - len(tasks) + len(results)
    summary["episodes_planned"] = len(plan)
    return summary


def write_outputs(out_dir: Path, plan: list[Episode], info: dict) -> dict:
    """campaign.csv and report.html of the planned episodes (those not run yet
    are rows of status "not_run"); returns the report's summary."""
    from handover.apps import campaign_report
    rows = table_rows(plan)
    write_table(rows, out_dir / TABLE_FILE)
    return campaign_report.write_report(out_dir, rows=rows, info=info)


# --- the command -------------------------------------------------------------------

def _parse_inject(values) -> dict:
    inject = {}
    for v in values or []:
        seed, _, kind = v.partition(":")
        kind = kind or "raise"
        if not seed.isdigit() or kind not in ("raise", "exit", "demand"):
            raise ConfigError("--inject_failure", v,
                              "SEED or SEED:raise, SEED:exit, SEED:demand")
        inject[int(seed)] = kind
    return inject


def add_arguments(parser: argparse.ArgumentParser):
    cli.add_scenario_arguments(
        parser, seed=False,
        duration_help="simulated seconds per episode (default: the scenario's)")
    parser.add_argument("--campaign_file", default="diagrams/campaign.yaml",
                        help="YAML with the randomization ranges (default: %(default)s)")
    parser.add_argument("--campaign_name", default="campaign",
                        help="its key (default: %(default)s)")
    parser.add_argument("--episodes", type=cli.int_at_least(1), default=100,
                        help="seeds (default: 100)")
    parser.add_argument("--first_seed", type=cli.int_at_least(0), default=0,
                        help="the first seed")
    parser.add_argument("--workers", type=cli.int_at_least(1), default=None,
                        help="parallel episodes (default: the CPU count)")
    parser.add_argument("--backend", choices=("local", "ray"), default="local")
    parser.add_argument("--address", default=None,
                        help="Ray cluster address (default: a local Ray instance)")
    parser.add_argument("--family", action="append", default=None, choices=list(FAMILIES),
                        help=f"episode family, repeatable: {', '.join(FAMILIES)} "
                             "(default: default)")
    parser.add_argument("--ablation", action="append", default=None, choices=sorted(ABLATIONS),
                        help="also run every seed with this variant, repeatable")
    parser.add_argument("--out", default=None,
                        help="campaign folder (default: out/campaign_<scenario_name>)")
    parser.add_argument("--meshcat", action="store_true",
                        help="record replay.html in every episode (large)")
    parser.add_argument("--retry_failed", action="store_true",
                        help="re-run episodes recorded as failed")
    parser.add_argument("--report_only", action="store_true",
                        help="only rewrite campaign.csv and report.html from DIR")
    parser.add_argument("--inject_failure", action="append", default=None,
                        metavar="SEED[:raise|exit|demand]",
                        help="test hook: make this seed's episode fail (see the module doc)")
    parser.add_argument("--quiet", action="store_true", help="warnings only")


def main(args) -> int:
    logging.basicConfig(level=logging.WARNING if args.quiet else logging.INFO,
                        format="%(levelname)s %(name)s: %(message)s")
    base, name = cli.load_scenario_from_args(args)
    config = LoadCampaignConfig(filename=args.campaign_file, name=args.campaign_name)
    out = cli.check_output_folder(args.out or f"out/campaign_{name}")
    families = args.family or ["default"]
    inject = _parse_inject(args.inject_failure)
    if args.report_only:
        if not (out / INFO_FILE).is_file():
            raise InputError(f"--out {str(out)!r}: no campaign there (no {INFO_FILE}); "
                             f"--report_only rewrites the report of a campaign that ran")
        seeds = range(args.first_seed, args.first_seed + args.episodes)
        plan = plan_episodes(base, config, out, seeds, families, args.ablation or [], inject)
        info_file = out / INFO_FILE
        info = json.loads(info_file.read_text()) if info_file.is_file() else {}
        summary = write_outputs(out, plan, info)
    else:
        with cli.StopRequest("no new episodes; the ones in flight finish and are kept "
                             "(Ctrl-C again to drop them now)") as stop:
            summary = run_campaign(
                base=base, config=config, out_dir=out, episodes=args.episodes,
                first_seed=args.first_seed, families=families,
                ablations=args.ablation or [], workers=args.workers,
                backend=args.backend, address=args.address, meshcat=args.meshcat,
                retry_failed=args.retry_failed, inject_failure=inject, stop=stop,
                base_description={"scenario_file": args.scenario_file,
                                  "scenario_name": name,
                                  "scenario_text": args.scenario_text,
                                  "duration": base.duration})
    print(json.dumps(summary["targets"], indent=2))
    print(f"wrote {out}/{TABLE_FILE}, {out}/report.html")
    if summary.get("interrupted"):
        print(f"interrupted: {summary['episodes_done']} of {summary['episodes_planned']} "
              f"episodes done and kept; run the same command again (same --out {out}) to "
              f"run the rest", file=sys.stderr)
        return cli.EXIT_INTERRUPTED
    return 0
