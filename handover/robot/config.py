"""Robot configuration: the model file and the YAML, into `GtmrParams` and geometry.

One source of truth for each number:
- the SDF model (`models/robots/<name>.sdf`) holds geometry and inertia: the
  body link's `<inertial>` (mass, inertia about the centre of mass, which is
  the origin of B), one frame `rotor_i` per rotor whose +z axis is the thrust
  axis and whose origin is the hub, a `camera` frame S and an `object` frame O
  at the tip of the stick, and the visual geometry;
- the YAML robot configuration (`models/robots/<name>.yaml`, or inline in a
  scenario) holds what an SDF cannot say: the model URL, spin directions,
  drag-to-thrust ratios, the rotors' limits (a motor model or constant
  bounds, `RobotConfig.rotor_model`), the object's mass.

G_f and G_τ are computed from these by `robot.model.allocation_matrices`, never
typed in. The SDF is read with Drake's Parser into a MultibodyPlant (so frame
poses mean exactly what Drake and the renderer see); before that, the body's
`<inertial>` block is checked by hand, because Drake's parser replaces an
invalid inertia by a default one with only a warning.
"""

import dataclasses
import functools
import logging
import re
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.multibody.parsing import Parser
from pydrake.multibody.plant import MultibodyPlant
from pydrake.systems.framework import DiagramBuilder
from pydrake.systems.rendering import MultibodyPositionToGeometryPose

from handover.config import ConfigError, ConfigFileError, load_config, require
from handover.robot.model import GtmrParams, allocation_matrices, hover_gamma
from handover.utils import ConfigureParser, models_dir, resolve_package_url

logger = logging.getLogger(__name__)

ROTOR_FRAME = re.compile(r"rotor_(\d+)$")
CAMERA_FRAME = "camera"
OBJECT_FRAME = "object"
MIN_ROTORS = 4  # n ≥ 4, Sec. II-A.

#: Per-rotor lists, by the rotor model (`RobotConfig.rotor_model`) they belong to.
_COMMON_FIELDS = ("spin", "drag_to_thrust")
_LIMIT_FIELDS = {
    "motor": ("thrust_coefficient", "omega_min", "omega_max", "omega_dot_min",
              "omega_dot_max"),
    "constant": ("gamma_min", "gamma_max", "gamma_dot_min", "gamma_dot_max"),
}
ROTOR_MODELS = tuple(_LIMIT_FIELDS)


@dataclasses.dataclass(frozen=True)
class RobotModel:
    """What the SDF says about the robot (read by `read_robot_model`).

    Attributes:
        model_name: the SDF model's name.
        body_name: the one link, the body B.
        mass: [kg]; inertia: (3, 3) about the CoM in B [kg m^2].
        p_BR: rotor hubs in B, (n, 3) [m]; axes_B: thrust axes in B, (n, 3).
        p_BS, R_BS: the camera frame S in B; p_BO, R_BO: the object frame O in B.
    """
    model_name: str
    body_name: str
    mass: float
    inertia: np.ndarray
    p_BR: np.ndarray
    axes_B: np.ndarray
    p_BS: np.ndarray
    R_BS: np.ndarray
    p_BO: np.ndarray
    R_BO: np.ndarray

    @property
    def n(self) -> int:
        return self.p_BR.shape[0]


@dataclasses.dataclass
class RobotConfig:
    """A multi-rotor: its model file and the numbers the model file cannot hold.

    Every field but `name` may be left out (None); it is then taken from the
    robot named `name` (`models/robots/<name>.yaml`). So a scenario may write
    `robot: {name: hexarotor, object_mass: 0.5}`. Lists have one entry per
    rotor, in the order of the SDF's frames rotor_0 … rotor_{n-1}.

    Attributes:
        name: the robot, `models/robots/<name>.yaml` supplies omitted fields.
        model: URL of the SDF (`package://handover/robots/<name>.sdf`).
        spin: ±1 per rotor: +1 for a propeller turning clockwise seen from
            above, whose reaction moment on the body is along +thrust axis.
        drag_to_thrust: c_i, drag moment over thrust per rotor [m].
        rotor_model: how the rotors' limits (20) are given:
            "motor" (the default; the model of the paper's ref. [12], Bicego
            et al. 2020): γ = c_f ω², ω ∈ [ω_min, ω_max] gives (20a) and
            ω̇ ∈ [ω̇_min, ω̇_max] gives the thrust-rate bounds (20b) as
            functions of γ, 2 √(c_f γ) ω̇ (`robot.rotors.rotor_rate_bounds`);
            "constant": the thrust and thrust-rate bounds as numbers
            (gamma_min … gamma_dot_max), the same at every γ.
        thrust_coefficient: c_f per rotor [N/(rad/s)^2] ("motor").
        omega_min, omega_max: propeller speed bounds per rotor [rad/s]
            ("motor"; ω_min > 0, an idling motor).
        omega_dot_min, omega_dot_max: the motor's angular-acceleration
            bounds per rotor [rad/s^2], spin-down (< 0) and spin-up (> 0)
            ("motor").
        gamma_min, gamma_max: thrust bounds per rotor [N], (20a) ("constant";
            with "motor" they follow from ω and must be left out).
        gamma_dot_min, gamma_dot_max: thrust-rate bounds per rotor [N/s],
            (20b) ("constant"; likewise).
        object_mass: the carried object, m_o [kg]; 0.25 in the paper.
    """
    name: str = "quadrotor"
    model: str | None = None
    spin: list[float] | None = None
    drag_to_thrust: list[float] | None = None
    rotor_model: str | None = None
    thrust_coefficient: list[float] | None = None
    omega_min: list[float] | None = None
    omega_max: list[float] | None = None
    omega_dot_min: list[float] | None = None
    omega_dot_max: list[float] | None = None
    gamma_min: list[float] | None = None
    gamma_max: list[float] | None = None
    gamma_dot_min: list[float] | None = None
    gamma_dot_max: list[float] | None = None
    object_mass: float | None = None

    def _needed(self) -> list[str]:
        """The fields this configuration's rotor model needs."""
        limits = _LIMIT_FIELDS.get(self.rotor_model, ())
        return ["model", "rotor_model", *_COMMON_FIELDS, *limits, "object_mass"]

    def resolved(self) -> "RobotConfig":
        """This configuration with every omitted field taken from `name`'s preset."""
        missing = [f for f in self._needed() if getattr(self, f) is None]
        if self.rotor_model is not None and not missing:
            return self
        preset_file = models_dir() / "robots" / f"{self.name}.yaml"
        require(preset_file.is_file(), "name", self.name,
                f"one of the robots {known_robots()} (or every field given: "
                f"{missing} were left out)")
        preset = load_config(RobotConfig, filename=preset_file)
        return dataclasses.replace(
            preset, **{f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                       if getattr(self, f.name) is not None})

    def validate(self) -> None:
        """Raises ConfigError naming the field and value of the first bad entry."""
        cfg = self.resolved()
        model = cfg.read_model()
        n = model.n
        require(cfg.rotor_model in ROTOR_MODELS, "rotor_model", cfg.rotor_model,
                f"one of {ROTOR_MODELS}")
        for name in cfg._needed()[2:-1]:
            value = getattr(cfg, name)
            require(value is not None, name, value,
                    f"a list of {n} numbers (rotor_model: {cfg.rotor_model})")
            require(len(value) == n, name, value,
                    f"{n} entries, one per rotor frame of {cfg.model}")
            require(all(np.isfinite(value)), name, value, "finite numbers")
        for i, s in enumerate(cfg.spin):
            require(s in (1.0, -1.0), f"spin[{i}]", s, "+1 or -1")
        for i, c in enumerate(cfg.drag_to_thrust):
            require(c >= 0.0, f"drag_to_thrust[{i}]", c, "a ratio >= 0 [m]")
        if cfg.rotor_model == "motor":
            for name in _LIMIT_FIELDS["constant"]:
                require(getattr(cfg, name) is None, name, getattr(cfg, name),
                        "left out with rotor_model: motor (it follows from c_f and ω; "
                        "or set rotor_model: constant)")
            for i, c in enumerate(cfg.thrust_coefficient):
                require(c > 0.0, f"thrust_coefficient[{i}]", c, "> 0 [N/(rad/s)^2]")
            for i, (lo, hi) in enumerate(zip(cfg.omega_min, cfg.omega_max)):
                require(lo > 0.0, f"omega_min[{i}]", lo,
                        "> 0 [rad/s] (an idling motor; at ω = 0 no thrust rate is possible)")
                require(lo <= hi, f"omega_min[{i}]", lo, f"<= omega_max[{i}] = {hi} [rad/s]")
            for i, (lo, hi) in enumerate(zip(cfg.omega_dot_min, cfg.omega_dot_max)):
                require(lo < 0.0, f"omega_dot_min[{i}]", lo, "< 0 [rad/s^2] (spin-down)")
                require(hi > 0.0, f"omega_dot_max[{i}]", hi, "> 0 [rad/s^2] (spin-up)")
        else:
            for i, (lo, hi) in enumerate(zip(cfg.gamma_min, cfg.gamma_max)):
                require(lo <= hi, f"gamma_min[{i}]", lo, f"<= gamma_max[{i}] = {hi} [N]")
            for i, (lo, hi) in enumerate(zip(cfg.gamma_dot_min, cfg.gamma_dot_max)):
                require(lo < 0.0, f"gamma_dot_min[{i}]", lo, "< 0 [N/s]")
                require(hi > 0.0, f"gamma_dot_max[{i}]", hi, "> 0 [N/s]")
        require(np.isfinite(cfg.object_mass) and cfg.object_mass >= 0.0, "object_mass",
                cfg.object_mass, "a mass >= 0 [kg]")
        # The robot must be able to carry its tool: level hover inside the thrust bounds.
        params = cfg.params()
        try:
            gamma = hover_gamma(params)
        except ValueError as e:
            raise ConfigError("model", cfg.model, f"a rotor layout that can hover ({e})")
        bound = "omega_max" if cfg.rotor_model == "motor" else "gamma_max"
        for i, g in enumerate(gamma):
            require(params.gamma_min[i] <= g <= params.gamma_max[i], f"{bound}[{i}]",
                    getattr(cfg, bound)[i], f"room for the hover thrust {g:.3f} N (object "
                    f"included) within [gamma_min, gamma_max] = [{params.gamma_min[i]:.3f}, "
                    f"{params.gamma_max[i]:.3f}] N")

    @property
    def n(self) -> int:
        """The number of rotors (rotor frames of the model)."""
        return self.resolved().read_model().n

    def model_path(self) -> Path:
        """The SDF file; ConfigError naming `model` if it does not exist."""
        url = self.resolved().model
        try:
            return resolve_package_url(url)
        except FileNotFoundError as e:
            raise ConfigError("model", url, f"an existing model file ({e})") from None

    def read_model(self) -> RobotModel:
        """Geometry and inertia from the SDF (cached per file and modification time)."""
        path = self.model_path()
        return _read_robot_model_cached(str(path), path.stat().st_mtime_ns)

    def params(self) -> GtmrParams:
        """Everything the dynamics (2)–(3) need."""
        cfg = self.resolved()
        model = cfg.read_model()
        G_f, G_tau = allocation_matrices(model.p_BR, model.axes_B, cfg.spin,
                                         cfg.drag_to_thrust)
        return GtmrParams(
            mass=model.mass, inertia=model.inertia, G_f=G_f, G_tau=G_tau,
            **rotor_limits(cfg),
            p_BO=model.p_BO, R_BO=model.R_BO, object_mass=cfg.object_mass,
            p_BS=model.p_BS, R_BS=model.R_BS)


def rotor_limits(cfg: RobotConfig) -> dict:
    """The `GtmrParams` fields of the rotors' limits (20) from a resolved
    configuration: γ_min, γ_max, γ̇_min, γ̇_max (at γ_max) and the rate model.

    "motor": γ = c_f ω² gives γ_min = c_f ω_min², γ_max = c_f ω_max², and
    γ̇ = 2 c_f ω ω̇ at ω_max gives the rate bounds at full thrust,
    2 c_f ω_max ω̇_min and 2 c_f ω_max ω̇_max (`robot.rotors.rotor_rate_bounds`
    scales them by √(γ/γ_max)).
    """
    if cfg.rotor_model == "constant":
        return dict(gamma_min=np.array(cfg.gamma_min), gamma_max=np.array(cfg.gamma_max),
                    gamma_dot_min=np.array(cfg.gamma_dot_min),
                    gamma_dot_max=np.array(cfg.gamma_dot_max), rotor_rate_model="constant")
    c_f = np.array(cfg.thrust_coefficient)
    w_min, w_max = np.array(cfg.omega_min), np.array(cfg.omega_max)
    return dict(gamma_min=c_f * w_min ** 2, gamma_max=c_f * w_max ** 2,
                gamma_dot_min=2.0 * c_f * w_max * np.array(cfg.omega_dot_min),
                gamma_dot_max=2.0 * c_f * w_max * np.array(cfg.omega_dot_max),
                rotor_rate_model="motor")


def known_robots() -> list[str]:
    """The robots of `models/robots/` (their names)."""
    return sorted(p.stem for p in (models_dir() / "robots").glob("*.yaml"))


def load_robot(name_or_file: str | Path) -> RobotConfig:
    """Loads and validates a robot: a name in `models/robots/` or a YAML file.

    Raises:
        ConfigFileError (a FileNotFoundError): no such robot or file.
        ConfigError: a bad value, naming the field and the value.
    """
    text = str(name_or_file)
    if text.endswith((".yaml", ".yml")) or "/" in text:
        filename = Path(text)
    else:
        filename = models_dir() / "robots" / f"{text}.yaml"
        if not filename.is_file():
            raise ConfigFileError(f"robot {text!r} not found; known robots: "
                                  f"{known_robots()}")
    return load_config(RobotConfig, filename=filename).resolved()


def _check_inertial_xml(path: Path) -> str:
    """Checks the model's one link's <inertial> by hand; returns the link's name.

    Drake's parser would silently replace a non-positive mass or a
    non-physical inertia by defaults, so these fail here, naming the element.
    """
    where = f"{path.name}"
    try:
        root = ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ConfigError("model", str(path), f"a well-formed SDF file ({e})") from None
    links = root.findall("./model/link")
    require(len(links) == 1, f"{where} <link>", [ln.get("name") for ln in links],
            "exactly one link, the body B")
    link = links[0]
    name = link.get("name")
    field = f"{where} <link name='{name}'><inertial>"
    inertial = link.find("inertial")
    require(inertial is not None, field, None, "an <inertial> element (mass and inertia)")
    pose = inertial.find("pose")
    pose_values = [float(v) for v in pose.text.split()] if pose is not None and pose.text else []
    require(not any(pose_values), field + "<pose>", pose_values,
            "zeros or absent: the centre of mass is the origin of B, axes of B")
    mass_element = inertial.find("mass")
    mass = float(mass_element.text) if mass_element is not None else float("nan")
    require(np.isfinite(mass) and mass > 0.0, field + "<mass>", mass, "a mass > 0 [kg]")
    entries = {}
    for key in ("ixx", "iyy", "izz", "ixy", "ixz", "iyz"):
        element = inertial.find(f"inertia/{key}")
        entries[key] = float(element.text) if element is not None else 0.0
    inertia = np.array([[entries["ixx"], entries["ixy"], entries["ixz"]],
                        [entries["ixy"], entries["iyy"], entries["iyz"]],
                        [entries["ixz"], entries["iyz"], entries["izz"]]])
    eig = np.linalg.eigvalsh(inertia)
    require(np.all(np.isfinite(eig)) and eig[0] > 0.0, field + "<inertia>", entries,
            "a positive definite inertia matrix [kg m^2]")
    require(eig[0] + eig[1] >= eig[2] * (1.0 - 1e-12), field + "<inertia>", entries,
            "principal moments satisfying the triangle inequality (a physical body)")
    return name


def _make_model_plant(path: Path, scene_graph: SceneGraph | None = None,
                      name: str = "robot_geometry") -> MultibodyPlant:
    """A MultibodyPlant holding the robot model (and its geometry, if scene_graph)."""
    plant = MultibodyPlant(time_step=0.0)
    plant.set_name(name)
    if scene_graph is not None:
        plant.RegisterAsSourceForSceneGraph(scene_graph)
    ConfigureParser(Parser(plant)).AddModels(str(path))
    plant.Finalize()
    return plant


@functools.lru_cache(maxsize=16)
def _read_robot_model_cached(path_str: str, mtime_ns: int) -> RobotModel:
    del mtime_ns  # part of the cache key only: an edited file is read again
    return read_robot_model(Path(path_str))


def read_robot_model(path: Path) -> RobotModel:
    """Reads mass, inertia, rotor frames, camera and object frames from an SDF.

    Raises:
        ConfigError: naming the element and value (mass ≤ 0, inertia not
            positive definite, fewer than 4 rotor frames, a missing frame…).
    """
    body_name = _check_inertial_xml(path)
    plant = _make_model_plant(path)
    body = plant.GetBodyByName(body_name)
    mass = body.default_mass()
    inertia = body.default_rotational_inertia().CopyToFullMatrix3()
    require(body.default_com().dot(body.default_com()) == 0.0, f"{path.name} centre of mass",
            body.default_com(), "the origin of B")
    frames = {}
    for index in plant.GetFrameIndices(body.model_instance()):
        frame = plant.get_frame(index)
        match = ROTOR_FRAME.match(frame.name())
        if match:
            frames[int(match.group(1))] = frame
    n = len(frames)
    require(n >= MIN_ROTORS, f"{path.name} rotor frames (n)", n,
            f"n >= {MIN_ROTORS} frames named rotor_0 … rotor_(n-1)")
    require(sorted(frames) == list(range(n)), f"{path.name} rotor frames",
            sorted(frames), f"rotor_0 … rotor_{n - 1} without gaps")

    def pose_in_body(frame_name, frame=None):
        frame = frame or (plant.GetFrameByName(frame_name)
                          if plant.HasFrameNamed(frame_name) else None)
        require(frame is not None, f"{path.name} <frame name='{frame_name}'>", None,
                "a frame of the model")
        require(frame.body().index() == body.index(), f"{path.name} frame {frame_name}",
                frame.body().name(), f"attached to the body {body_name}")
        return frame.GetFixedPoseInBodyFrame()

    X_BR = [pose_in_body(f"rotor_{i}", frames[i]) for i in range(n)]
    X_BS = pose_in_body(CAMERA_FRAME)
    X_BO = pose_in_body(OBJECT_FRAME)
    return RobotModel(
        model_name=plant.GetModelInstanceName(body.model_instance()), body_name=body_name,
        mass=mass, inertia=inertia,
        p_BR=np.array([X.translation() for X in X_BR]),
        axes_B=np.array([X.rotation().matrix()[:, 2] for X in X_BR]),
        p_BS=X_BS.translation(), R_BS=X_BS.rotation().matrix(),
        p_BO=X_BO.translation(), R_BO=X_BO.rotation().matrix())


def AddGtmrVisual(builder: DiagramBuilder, scene_graph: SceneGraph, robot: RobotConfig,
                  name: str = "robot_geometry") -> MultibodyPositionToGeometryPose:
    """Registers the robot's visual geometry with `scene_graph`; returns the pose system.

    A MultibodyPlant named `name` (not added to the diagram) holds the model's
    geometry, as in underactuated's quadrotor examples; the returned
    MultibodyPositionToGeometryPose (added to `builder`) takes that plant's
    positions — the free body's [q_WB (w first), p_WB], i.e. GtmrPlant's
    `pose` output — and drives SceneGraph. The visuals have illustration and
    perception roles, so Meshcat and RgbdSensor both see them.

    Args:
        builder: the diagram builder holding `scene_graph`.
        scene_graph: where the geometry goes.
        robot: the robot configuration.
        name: the geometry plant's name (the SceneGraph source name), unique
            per SceneGraph.

    Returns:
        The pose system; connect GtmrPlant's `pose` output to its input port.
    """
    plant = _make_model_plant(robot.model_path(), scene_graph, name)
    require(plant.num_positions() == 7, f"{robot.model} positions", plant.num_positions(),
            "7: one free body")
    to_pose = builder.AddSystem(MultibodyPositionToGeometryPose(plant))
    to_pose.set_name(f"{name}_pose")
    builder.Connect(to_pose.get_output_port(),
                    scene_graph.get_source_pose_port(plant.get_source_id()))
    # pydrake keeps `plant` alive as long as `to_pose` (keep_alive in the binding).
    return to_pose
