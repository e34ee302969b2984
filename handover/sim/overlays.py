"""What the Meshcat replay shows beyond the geometry: reference, prediction, FoV, guard.

`ReplayOverlays` draws, live and in Meshcat's recording,

- the planner's reference y_m^r over the NMPC's horizon (a path in F_Ht,
  put in W with the person's pose),
- the NMPC's predicted robot path p_WB over the horizon,
- the camera's field-of-view pyramid (19), attached to the robot's camera
  frame S, to a fixed depth,
- the guard cylinder: radius d_g of (11) about the person's trunk axis z_Ht.

Why fixed objects moved by transforms: a Meshcat recording (a
`MeshcatAnimation`) holds only transforms and properties per frame, not
geometry (`SetObject`, `SetLine` are sent once, never animated). So every
overlay is a fixed set of objects made once (at initialization, or on the
first publish that has the input) and moved each publish: a path is N + 1
node spheres and N unit-length cylinders, each posed by `segment_transform`
and stretched by a "scale" property on a child node (Meshcat's set_transform
resets the scale of the node it poses, so the pose and the stretch live on
two nodes); the pyramid and the guard are rigid meshes posed by transforms.
An overlay whose input is missing or non-finite is hidden with the
"visible" property, which the recording also animates.

Recording: Drake's `MeshcatVisualizer` records by calling
`meshcat.SetTransform(path, X, time)` with the context's time, which Meshcat
stores in its current recording (started by `meshcat.StartRecording()` or
`MeshcatVisualizer.StartRecording()`, which forwards to the Meshcat). This
system does the same, so `meshcat.PublishRecording()` then
`meshcat.StaticHtml()` carry its tracks beside the geometry's.

The scene tree names the overlays ("planner_reference", "nmpc_prediction",
"camera_fov", "guard_cylinder") and the viewer's control panel lists them with
a visibility toggle each: that panel is the legend, in the live viewer and in
the saved page alike, so no separate legend is drawn.

`handover.sim.replay_html` reads a saved page back, for tests of a replay.

Wiring (in the Diagram builder, beside the MeshcatVisualizer)::

    overlays = AddReplayOverlays(builder, meshcat, params, camera_config,
                                 nmpc_config.horizon_steps,
                                 nmpc_config.guard_distance)
    builder.Connect(planner.GetOutputPort("reference"),
                    overlays.get_reference_input_port())
    builder.Connect(nmpc.GetOutputPort("predicted_trajectory"),
                    overlays.get_predicted_trajectory_input_port())
    builder.Connect(gtmr.get_state_output_port(), overlays.get_x_r_input_port())
    builder.Connect(human.get_state_output_port(), overlays.get_x_h_input_port())

then, as for the geometry: `visualizer.StartRecording()` (or
`meshcat.StartRecording()`) before the run, `PublishRecording()` after it,
and save `meshcat.StaticHtml()`.
"""

import dataclasses
import logging
import math

import numpy as np
from pydrake.geometry import (Cylinder, Meshcat, Rgba, Sphere, SurfaceTriangle,
                              TriangleSurfaceMesh)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import EventStatus, LeafSystem

from handover.frames import YM_P, YM_SIZE, StateLayout, trunk_to_world
from handover.perception.camera import CameraConfig, fov_angles
from handover.config import require, validate_tree
from handover.robot.model import GtmrParams


from handover.rotations import quat_to_rotation

logger = logging.getLogger(__name__)

#: Names of the overlays, also their group paths under the prefix.
REFERENCE = "planner_reference"
PREDICTION = "nmpc_prediction"
FOV = "camera_fov"
GUARD = "guard_cylinder"
OVERLAYS = (REFERENCE, PREDICTION, FOV, GUARD)

# Shortest drawn segment [m]: a zero scale makes three.js's normal matrix
# singular, so a degenerate segment is drawn this long instead.
_MIN_SEGMENT_LENGTH = 1e-6
_X_H_SIZE = 4  # x_h = [p_WHt (3), ψ_Ht]


def _check_rgba(name: str, value) -> None:
    ok = (isinstance(value, (list, tuple)) and len(value) == 4
          and all(isinstance(c, (int, float)) and 0.0 <= c <= 1.0 for c in value))
    require(ok, name, value, "[r, g, b, a], each in [0, 1]")


@dataclasses.dataclass
class PathStyle:
    """How one horizon path is drawn."""

    #: Colour and opacity [r, g, b, a], each in [0, 1].
    rgba: list[float] = dataclasses.field(default_factory=lambda: [0.2, 0.4, 1.0, 0.9])
    #: Radius of the sphere at each node [m]; 0: no node spheres.
    node_radius: float = 0.02
    #: Radius of the cylinder between consecutive nodes [m]; 0: no segments.
    segment_radius: float = 0.006

    def validate(self):
        """Raises ConfigError naming the first field out of range."""
        _check_rgba("rgba", self.rgba)
        for name in ("node_radius", "segment_radius"):
            value = getattr(self, name)
            require(math.isfinite(value) and 0.0 <= value <= 0.5, name, value,
                    "a radius in [0, 0.5] m")
        require(self.node_radius > 0 or self.segment_radius > 0,
                "node_radius, segment_radius", (self.node_radius, self.segment_radius),
                "at least one > 0 (else nothing is drawn: turn the overlay off instead)")


@dataclasses.dataclass
class ReplayOverlaysConfig:
    """Which overlays `ReplayOverlays` draws, and how."""

    #: Time between two drawn frames of the FoV pyramid and the guard [s], the
    #: rate of a MeshcatVisualizer's frames (1/30 s).
    publish_period: float = 1.0 / 30.0
    #: Time between two drawn frames of the horizon paths [s]. Each path frame
    #: is ~5 kB of the replay (N = 20), so 8/60 s: about 75 kB per second of
    #: run for both paths; the viewer interpolates between frames. Eight
    #: camera periods, as 1/30 s is two: a period that is a power-of-two
    #: multiple of one the run has anyway falls on that one's times exactly
    #: (in floating point too), so recording adds no time step
    #: (`sim.scenarios.replay_periods_off_the_grid`). 0.1 s fell an ulp off
    #: the 2 ms steps' times, split them, and the replayed run differed
    #: from the run without a replay: by 1e-16 at first, by 1.2 s in the
    #: paper run's handover time at the end.
    path_period: float = 8.0 / 60.0
    #: Absolute Meshcat path under which the overlays live.
    prefix: str = "/drake/overlays"
    #: Draw the planner's reference path.
    show_reference: bool = True
    #: Draw the NMPC's predicted robot path.
    show_prediction: bool = True
    #: Draw the camera's FoV pyramid.
    show_fov: bool = True
    #: Draw the guard cylinder.
    show_guard: bool = True
    #: The person's pose that puts reference node k in W: "predicted" uses the
    #: NMPC's predicted x_h at node k (what the OCP's motion output (7)-(9)
    #: compares the robot with) when `predicted_trajectory` is connected and
    #: finite, else the `x_h` input; "current" always uses the `x_h` input.
    reference_human: str = "predicted"
    #: Style of the reference path.
    reference: PathStyle = dataclasses.field(
        default_factory=lambda: PathStyle(rgba=[0.15, 0.45, 1.0, 0.9]))
    #: Style of the predicted path.
    prediction: PathStyle = dataclasses.field(
        default_factory=lambda: PathStyle(rgba=[1.0, 0.5, 0.0, 0.9]))
    #: Depth of the FoV pyramid along z_S [m].
    fov_depth: float = 1.5
    #: Colour of the pyramid's faces (translucent).
    fov_rgba: list[float] = dataclasses.field(
        default_factory=lambda: [1.0, 0.85, 0.1, 0.15])
    #: Colour of the pyramid's edges; alpha 0: no edges.
    fov_edge_rgba: list[float] = dataclasses.field(
        default_factory=lambda: [0.8, 0.65, 0.0, 0.8])
    #: Colour of the guard cylinder (translucent).
    guard_rgba: list[float] = dataclasses.field(
        default_factory=lambda: [1.0, 0.15, 0.15, 0.15])
    #: The cylinder reaches this far below O_Ht [m] (the shoulder line is about
    #: 1.43 m above the floor for a 1.75 m person).
    guard_below_trunk: float = 1.43
    #: ... and this far above O_Ht [m] (over the head).
    guard_above_trunk: float = 0.35

    def validate(self):
        """Raises ConfigError naming the first field out of range."""
        for name in ("publish_period", "path_period"):
            value = getattr(self, name)
            require(math.isfinite(value) and 1e-3 <= value <= 1.0, name, value,
                    "a period in [0.001, 1] s")
        require(isinstance(self.prefix, str) and self.prefix.startswith("/")
                and len(self.prefix) > 1 and not self.prefix.endswith("/"),
                "prefix", self.prefix, "an absolute Meshcat path like '/drake/overlays'")
        require(self.reference_human in ("predicted", "current"), "reference_human",
                self.reference_human, "'predicted' or 'current'")
        require(math.isfinite(self.fov_depth) and 0.0 < self.fov_depth <= 30.0,
                "fov_depth", self.fov_depth, "a depth in (0, 30] m")
        for name in ("fov_rgba", "fov_edge_rgba", "guard_rgba"):
            _check_rgba(name, getattr(self, name))
        require(math.isfinite(self.guard_below_trunk) and self.guard_below_trunk >= 0,
                "guard_below_trunk", self.guard_below_trunk, ">= 0 m")
        require(math.isfinite(self.guard_above_trunk) and self.guard_above_trunk >= 0,
                "guard_above_trunk", self.guard_above_trunk, ">= 0 m")
        require(self.guard_below_trunk + self.guard_above_trunk > 0,
                "guard_below_trunk + guard_above_trunk",
                self.guard_below_trunk + self.guard_above_trunk, "> 0 m (a height)")


# ---------------------------------------------------------------------------
# Pure geometry (tested alone).


def reference_in_world(reference: np.ndarray, x_h: np.ndarray) -> np.ndarray:
    """Node positions of the reference in W: p_W = p_WHt + R_z(ψ) Ht_p_B.

    The inverse of eq. (7)'s Ht_p_B = R_z(ψ)ᵀ (p_WB − p_WHt).

    Args:
        reference: y_m^r, (K, 13) or flat (K * 13,), layout frames.YM_*.
        x_h: the person's pose [p_WHt, ψ], (4,) for every node or (K, 4) per node.

    Returns:
        (K, 3) positions in W [m].
    """
    y = np.asarray(reference, dtype=float).reshape(-1, YM_SIZE)
    x_h = np.broadcast_to(np.asarray(x_h, dtype=float), (y.shape[0], _X_H_SIZE))
    return trunk_to_world(x_h, y[:, YM_P])


def predicted_nodes(predicted: np.ndarray, n: int) -> np.ndarray:
    """The predicted controller states x of (10), (K, 17 + n), from the flat
    node-major vector."""
    return np.asarray(predicted, dtype=float).reshape(-1, StateLayout(n).nx)


def segment_transform(p_a: np.ndarray, p_b: np.ndarray) -> tuple[RigidTransform, float]:
    """The pose of a unit cylinder (axis z_C, centred) stretched to join p_a and p_b.

    Returns:
        (X_WC, L): C at the midpoint with z_C along p_b − p_a, and L = |p_b − p_a|,
        so that X_WC · (0, 0, ∓L/2) = p_a, p_b once the cylinder is scaled by L
        along z_C. A degenerate segment (L < 1e-9 m) gets R_WC = I.
    """
    return path_segments(np.array([p_a, p_b], dtype=float))[0]


def path_segments(p: np.ndarray) -> list[tuple[RigidTransform, float]]:
    """`segment_transform` of each pair of consecutive nodes of a path p
    (K + 1, 3): K (X_WC, L), the differences, lengths and midpoints in one
    numpy pass (the replay poses two paths of N segments at each draw)."""
    p = np.asarray(p, dtype=float)
    d = p[1:] - p[:-1]
    lengths = np.sqrt(np.einsum("ij,ij->i", d, d))
    middles = 0.5 * (p[1:] + p[:-1])
    segments = []
    for p_a, d_k, length, middle in zip(p[:-1], d, lengths.tolist(), middles):
        if length < 1e-9:
            segments.append((RigidTransform(p_a), 0.0))
        else:
            segments.append((RigidTransform(RotationMatrix.MakeFromOneVector(d_k / length, 2),
                                            middle), length))
    return segments


def camera_pose(x_r: np.ndarray, p_BS: np.ndarray, R_BS: np.ndarray) -> RigidTransform:
    """X_WS from the robot state (p_WB 0:3, q_WB 3:7 w first) and the mount X_BS.

    q_WB is normalized first (the state's quaternion may drift slightly).

    Raises:
        ValueError: q_WB is non-finite or far from unit (|q| outside [0.5, 2]).
    """
    x_r = np.asarray(x_r, dtype=float)
    q = x_r[3:7]
    norm = float(np.linalg.norm(q))
    if not np.all(np.isfinite(x_r[:7])) or not 0.5 <= norm <= 2.0:
        raise ValueError(f"x_r: q_WB = {q} is not a unit quaternion")
    R_WB = quat_to_rotation(q / norm)
    p_WS = x_r[0:3] + R_WB @ np.asarray(p_BS, dtype=float)
    R_WS = R_WB @ np.asarray(R_BS, dtype=float)
    return RigidTransform(RotationMatrix.ProjectToRotationMatrix(R_WS), p_WS)


def fov_pyramid_vertices(alpha_h: float, alpha_v: float, depth: float) -> np.ndarray:
    """The FoV pyramid of (19) in S: apex O_S, then the 4 base corners at z_S = depth.

    α_h, α_v are the full angles (camera.fov_angles); x_S right, y_S down.
    Corners in the order (+x, +y), (−x, +y), (−x, −y), (+x, −y).

    Returns:
        (5, 3) vertices [m].
    """
    hx = depth * math.tan(0.5 * alpha_h)
    hy = depth * math.tan(0.5 * alpha_v)
    return np.array([[0.0, 0.0, 0.0],
                     [hx, hy, depth], [-hx, hy, depth], [-hx, -hy, depth], [hx, -hy, depth]])


def fov_pyramid_mesh(alpha_h: float, alpha_v: float, depth: float) -> TriangleSurfaceMesh:
    """The four side faces (open base) of the FoV pyramid of (19) as a mesh in S."""
    V = fov_pyramid_vertices(alpha_h, alpha_v, depth)
    faces = [SurfaceTriangle(0, 1 + i, 1 + (i + 1) % 4) for i in range(4)]
    return TriangleSurfaceMesh(faces, list(V))


def guard_transform(x_h: np.ndarray, below: float, above: float) -> RigidTransform:
    """Pose of the guard cylinder (radius d_g of (11), axis z, centred): on the trunk
    axis z_Ht through p_WHt, from `below` under O_Ht to `above` over it, turned by ψ."""
    x_h = np.asarray(x_h, dtype=float)
    centre = x_h[:3] + np.array([0.0, 0.0, 0.5 * (above - below)])
    return RigidTransform(RotationMatrix.MakeZRotation(float(x_h[3])), centre)


# ---------------------------------------------------------------------------
# The system.


class ReplayOverlays(LeafSystem):
    """Draws the horizon paths, the camera's FoV and the guard in a Meshcat, recorded.

    .. pydrake_system::

        name: ReplayOverlays
        input_ports:
        - reference
        - predicted_trajectory
        - x_r
        - x_h

    - `reference`: y_m^r at the N + 1 nodes, flattened node-major
      ((N + 1) * 13, F_Ht, layout frames.YM_*), the Planner's output.
    - `predicted_trajectory`: the NMPC's predicted x = [x_r, x_h] at the N + 1
      nodes, flattened node-major ((N + 1) * (17 + n)).
    - `x_r`: the robot state (13 + n): p_WB 0:3, q_WB 3:7 (w first), ...
    - `x_h`: the person's state [p_WHt (3), ψ] (4).

    Every input is optional: the overlays that need a missing input are not
    drawn (reference: `reference` and `x_h` or a valid prediction;
    prediction: `predicted_trajectory`; FoV: `x_r`; guard: `x_h`). A
    non-finite input, or a q_WB that is not near unit (in x_r, or at any node
    of the prediction, e.g. all zeros before the NMPC's first solve), hides
    its overlays from that frame on until it is valid again, logged once per
    overlay.

    The system has no state and no outputs; it publishes the FoV and the
    guard every `config.publish_period`, the two paths every
    `config.path_period`, everything on forced publishes and at
    initialization (which deletes `config.prefix` and makes the objects
    again). Times in the recording are the context's time, as for
    MeshcatVisualizer.

    Args:
        meshcat: the Meshcat to draw in (the one the MeshcatVisualizer uses,
            so one recording holds both).
        params: the robot; its n and camera mount p_BS, R_BS.
        camera: the onboard camera; its FoV angles from `camera.fov_angles`.
        horizon_steps: N, the NMPC's number of shooting intervals.
        guard_distance: d_g of (11), the guard cylinder's radius [m].
        config: what to draw; None for the defaults.
    """

    def __init__(self, meshcat: Meshcat, params: GtmrParams, camera: CameraConfig,
                 horizon_steps: int, guard_distance: float,
                 config: ReplayOverlaysConfig | None = None):
        super().__init__()
        config = config if config is not None else ReplayOverlaysConfig()
        validate_tree(config)
        require(isinstance(horizon_steps, int) and horizon_steps >= 1, "horizon_steps",
                horizon_steps, "an integer >= 1")
        require(math.isfinite(guard_distance) and guard_distance > 0, "guard_distance",
                guard_distance, "a distance > 0 m")
        self._meshcat = meshcat
        self._config = config
        self._n = params.n
        self._layout = StateLayout(params.n)
        self._K = horizon_steps + 1
        self._p_BS = np.array(params.p_BS, dtype=float)
        self._R_BS = np.array(params.R_BS, dtype=float)
        self._alpha_h, self._alpha_v = fov_angles(camera)
        self._guard_distance = float(guard_distance)

        self._reference_port = self.DeclareVectorInputPort("reference", self._K * YM_SIZE)
        self._predicted_port = self.DeclareVectorInputPort(
            "predicted_trajectory", self._K * self._layout.nx)
        self._x_r_port = self.DeclareVectorInputPort("x_r", self._layout.nx_r)
        self._x_h_port = self.DeclareVectorInputPort("x_h", _X_H_SIZE)

        self.DeclarePeriodicPublishEvent(config.publish_period, 0.0, self._publish_frames)
        self.DeclarePeriodicPublishEvent(config.path_period, 0.0, self._publish_paths)
        self.DeclareForcedPublishEvent(self._publish_all)
        self.DeclareInitializationPublishEvent(self._initialize)

        enabled = {REFERENCE: config.show_reference, PREDICTION: config.show_prediction,
                   FOV: config.show_fov, GUARD: config.show_guard}
        self._enabled = tuple(name for name in OVERLAYS if enabled[name])
        # Side effects on the Meshcat are outside the Context, as in Drake's
        # MeshcatVisualizer: which objects exist, and which warnings were given.
        self._created: set[str] = set()
        self._warned: set[str] = set()
        self._node_paths = {o: [self.node_path(o, k) for k in range(self._K)]
                            for o in (REFERENCE, PREDICTION)}
        self._segment_paths = {o: [self.segment_path(o, k) for k in range(self._K - 1)]
                               for o in (REFERENCE, PREDICTION)}
        self._unit_paths = {o: [p + "/unit" for p in self._segment_paths[o]]
                            for o in (REFERENCE, PREDICTION)}

    # Ports.
    def get_reference_input_port(self):
        return self._reference_port

    def get_predicted_trajectory_input_port(self):
        return self._predicted_port

    def get_x_r_input_port(self):
        return self._x_r_port

    def get_x_h_input_port(self):
        return self._x_h_port

    # Paths.
    def path(self, overlay: str, *parts: str) -> str:
        """The Meshcat path of an overlay (one of OVERLAYS) or of a part of it."""
        return "/".join((self._config.prefix, overlay) + parts)

    def node_path(self, overlay: str, k: int) -> str:
        """Path of node k's sphere of a horizon path."""
        return self.path(overlay, f"node_{k:03d}")

    def segment_path(self, overlay: str, k: int) -> str:
        """Path of the segment from node k to k + 1 (posed by segment_transform;
        its child "unit" carries the stretch as the "scale" property)."""
        return self.path(overlay, f"segment_{k:03d}")

    @property
    def num_nodes(self) -> int:
        """K = N + 1, the nodes of each horizon path."""
        return self._K

    # Objects.
    def _style(self, overlay: str) -> PathStyle:
        return self._config.reference if overlay == REFERENCE else self._config.prediction

    def _make(self, overlay: str) -> None:
        cfg = self._config
        mc = self._meshcat
        if overlay in (REFERENCE, PREDICTION):
            style = self._style(overlay)
            rgba = Rgba(*style.rgba)
            for k in range(self._K):
                if style.node_radius > 0:
                    mc.SetObject(self.node_path(overlay, k), Sphere(style.node_radius), rgba)
                if style.segment_radius > 0 and k < self._K - 1:
                    mc.SetObject(self.segment_path(overlay, k) + "/unit",
                                 Cylinder(style.segment_radius, 1.0), rgba)
        elif overlay == FOV:
            mc.SetObject(self.path(FOV, "faces"),
                         fov_pyramid_mesh(self._alpha_h, self._alpha_v, cfg.fov_depth),
                         Rgba(*cfg.fov_rgba))
            if cfg.fov_edge_rgba[3] > 0:
                V = fov_pyramid_vertices(self._alpha_h, self._alpha_v, cfg.fov_depth)
                start = np.column_stack([V[0]] * 4 + [V[1], V[2], V[3], V[4]])
                end = np.column_stack([V[1], V[2], V[3], V[4], V[2], V[3], V[4], V[1]])
                mc.SetLineSegments(self.path(FOV, "edges"), start, end, 2.0,
                                   Rgba(*cfg.fov_edge_rgba))
        elif overlay == GUARD:
            height = cfg.guard_below_trunk + cfg.guard_above_trunk
            mc.SetObject(self.path(GUARD, "cylinder"),
                         Cylinder(self._guard_distance, height), Rgba(*cfg.guard_rgba))
        self._created.add(overlay)

    def _initialize(self, context):
        self._meshcat.Delete(self._config.prefix)
        self._created.clear()
        return self._publish_all(context)

    # Inputs.
    def _warn_once(self, overlay: str, problem: str) -> None:
        if overlay not in self._warned:
            self._warned.add(overlay)
            logger.warning("%s: %s; hiding the overlay while so (logged once)", overlay,
                           problem)

    def _finite(self, overlay: str, value: np.ndarray, what: str, log: bool = True) -> bool:
        if np.all(np.isfinite(value)):
            return True
        if log:
            self._warn_once(overlay, f"input {what} is not finite")
        return False

    def _prediction(self, context, overlay: str, log: bool = True) -> np.ndarray | None:
        if not self._predicted_port.HasValue(context):
            return None
        X = predicted_nodes(self._predicted_port.Eval(context), self._n)
        if not self._finite(overlay, X, "predicted_trajectory", log):
            return None
        if not np.any(X):  # the Nmpc's state before its first solve: nothing to draw
            return None
        # A real prediction has unit q_WB at every node (the RK4 renormalizes);
        # anything else (e.g. zeros before the first solve) is no prediction.
        norms = np.linalg.norm(X[:, self._layout.Q_WB], axis=1)
        if not np.all((norms > 0.5) & (norms < 2.0)):
            if log:
                self._warn_once(overlay, "input predicted_trajectory has no unit q_WB "
                                f"(|q| from {norms.min():.3g} to {norms.max():.3g})")
            return None
        return X

    def _x_h(self, context, overlay: str) -> np.ndarray | None:
        if not self._x_h_port.HasValue(context):
            return None
        x_h = np.asarray(self._x_h_port.Eval(context), dtype=float)
        return x_h if self._finite(overlay, x_h, "x_h") else None

    def _reference_nodes(self, context) -> np.ndarray | None:
        if not self._reference_port.HasValue(context):
            return None
        reference = np.asarray(self._reference_port.Eval(context), dtype=float)
        if not self._finite(REFERENCE, reference, "reference"):
            return None
        human = None
        if self._config.reference_human == "predicted":
            # A bad prediction is not a bad reference: fall back to x_h quietly.
            X = self._prediction(context, REFERENCE, log=False)
            if X is not None:
                human = X[:, self._layout.x_h]
        if human is None:
            human = self._x_h(context, REFERENCE)
        if human is None:
            return None
        return reference_in_world(reference, human)

    def _prediction_nodes(self, context) -> np.ndarray | None:
        X = self._prediction(context, PREDICTION)
        return None if X is None else X[:, self._layout.P_WB]

    def _camera(self, context) -> RigidTransform | None:
        if not self._x_r_port.HasValue(context):
            return None
        x_r = np.asarray(self._x_r_port.Eval(context), dtype=float)
        try:
            return camera_pose(x_r, self._p_BS, self._R_BS)
        except ValueError as e:
            self._warn_once(FOV, f"input {e}")
            return None

    def _guard(self, context) -> RigidTransform | None:
        x_h = self._x_h(context, GUARD)
        if x_h is None:
            return None
        cfg = self._config
        return guard_transform(x_h, cfg.guard_below_trunk, cfg.guard_above_trunk)

    # Drawing.
    def _draw_path(self, overlay: str, p: np.ndarray, t: float) -> None:
        mc = self._meshcat
        style = self._style(overlay)
        if style.node_radius > 0:
            # A sphere needs no attitude: the position property alone is half
            # the recording of a full transform.
            for path, p_k in zip(self._node_paths[overlay], p.tolist()):
                mc.SetProperty(path, "position", p_k, t)
        if style.segment_radius > 0:
            for path, unit, (X, length) in zip(self._segment_paths[overlay],
                                               self._unit_paths[overlay], path_segments(p)):
                mc.SetTransform(path, X, t)
                mc.SetProperty(unit, "scale", [1.0, 1.0, max(length, _MIN_SEGMENT_LENGTH)], t)

    def _draw(self, overlay: str, value, t: float) -> None:
        """Poses an overlay (value: path nodes or a pose), or hides it (None)."""
        if value is None:
            if overlay in self._created:
                self._meshcat.SetProperty(self.path(overlay), "visible", False, t)
            return
        if overlay not in self._created:
            self._make(overlay)
        if overlay in (REFERENCE, PREDICTION):
            self._draw_path(overlay, value, t)
        else:
            self._meshcat.SetTransform(self.path(overlay), value, t)
        self._meshcat.SetProperty(self.path(overlay), "visible", True, t)

    def _publish_paths(self, context):
        t = context.get_time()
        if REFERENCE in self._enabled:
            self._draw(REFERENCE, self._reference_nodes(context), t)
        if PREDICTION in self._enabled:
            self._draw(PREDICTION, self._prediction_nodes(context), t)
        return EventStatus.Succeeded()

    def _publish_frames(self, context):
        t = context.get_time()
        if FOV in self._enabled:
            self._draw(FOV, self._camera(context), t)
        if GUARD in self._enabled:
            self._draw(GUARD, self._guard(context), t)
        return EventStatus.Succeeded()

    def _publish_all(self, context):
        self._publish_paths(context)
        return self._publish_frames(context)


def AddReplayOverlays(builder, meshcat: Meshcat, params: GtmrParams, camera: CameraConfig,
                      horizon_steps: int, guard_distance: float,
                      config: ReplayOverlaysConfig | None = None,
                      name: str = "replay_overlays") -> ReplayOverlays:
    """Adds a `ReplayOverlays` named `name` to `builder`; the caller connects its inputs."""
    return builder.AddNamedSystem(
        name, ReplayOverlays(meshcat, params, camera, horizon_steps, guard_distance, config))
