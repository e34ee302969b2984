"""The robot's onboard camera: configuration, field of view, and the Drake sensor.

Sec. II-B of the paper models the sensor S as a point at O_S with principal
axis z_S and a pyramidal field of view of horizontal and vertical angles
α_h, α_v. Here S is a pinhole camera rendered by Drake's `RgbdSensor` with
`RenderEngineVtk`; `fov_angles(config)` gives the α_h, α_v of THAT camera,
and the NMPC's FoV constraint (19) uses this function, so the constraint and
the image agree by construction.

Frames: Drake's camera frame C has +z forward (optical axis), +x right, +y
down, the OpenCV convention. The robot's S frame (the SDF's `camera` frame,
`GtmrParams.R_BS`) follows the same convention, so the sensor is mounted
with X_BC = X_BS and ArUco poses from OpenCV are poses in S with no flip.
Pixel convention: the configuration's cx, cy and `camera_matrix` are
OpenCV's (centre of pixel (0, 0) at (0, 0); a centred principal point is
((w-1)/2, (h-1)/2)), what `cv2.solvePnP` needs. Drake's CameraInfo documents
the same convention, but RenderEngineVtk (drake 1.51) renders the image half
a pixel up and left of it: a plate on the optical axis of a 320x240 camera
with CameraInfo cx = 159.5 lights pixels 154..164 (centred on 159), not
154..165. So `camera_info` hands Drake cx + 0.5, cy + 0.5
(`DRAKE_RENDER_PIXEL_OFFSET`), and the rendered image then agrees with
`camera_matrix` (tests/perception/test_camera.py checks the edges of a rendered plate
to ±0.2 px).

Anti-aliasing: RenderEngineVtk point-samples each pixel, so straight edges
come out as staircases and sub-pixel cues (a marker's perspective) vanish.
`supersample: k` renders at k times the resolution and block-averages
(`ImageDownsampler`), like a real sensor integrating over its pixels; the
principal point maps as c_render = k c + (k-1)/2. Measured
(tests/perception/test_aruco.py): k = 2 fixes the near-frontal yaw at 2-3 m
(0.5°, 2.6° instead of 25°, 14°) at ~3.5x the render time, but single far
markers (4 m) get worse depth (6-8 cm); the default is 1.

Sampling: the sensor renders when its image port is evaluated. The
`ArucoHumanEstimator` evaluates it in its periodic update at `rate_hz`, so
the camera is sampled at 60 Hz with the robot's estimate of the same
instant; `AddOnboardCamera(..., add_sampler=True)` also adds a ZeroOrderHold
at `rate_hz` for viewers and recorders (a second render per frame when
both are used).
"""

import dataclasses
import logging
import math
from typing import Optional

import cv2
import numpy as np
from pydrake.common.eigen_geometry import Quaternion
from pydrake.common.value import Value
from pydrake.geometry import (ClippingRange, ColorRenderCamera, DepthRange,
                              DepthRenderCamera, FrameId, MakeRenderEngineGl,
                              MakeRenderEngineVtk, RenderCameraCore, RenderEngineGlParams,
                              RenderEngineVtkParams, SceneGraph)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder, LeafSystem
from pydrake.systems.primitives import ZeroOrderHold
from pydrake.systems.sensors import CameraInfo, ImageRgba8U, RgbdSensor

from handover.config import ConfigError, require, validate_tree
from handover.faults import FaultBursts
from handover.perception.low_poly import UseLowPolyPerception
from handover.perception.render_geometry import RemoveUnseenPerception, UseMergedPerception

#: The SceneGraph renderer every onboard camera uses (registered once).
logger = logging.getLogger(__name__)

RENDERER_NAME = "handover_camera"

#: What to add to OpenCV's principal point to get the CameraInfo whose VTK
#: rendering has that principal point (pixels); see the module docstring.
DRAKE_RENDER_PIXEL_OFFSET = 0.5
#: The same per render engine (`renderer_type`): RenderEngineGl renders with
#: VTK's offset (the rendered-plate check of tests/perception/test_camera.py
#: holds to ±0.05 px at 1x on both).
RENDER_PIXEL_OFFSET = {"RenderEngineVtk": DRAKE_RENDER_PIXEL_OFFSET,
                       "RenderEngineGl": DRAKE_RENDER_PIXEL_OFFSET}
RENDERERS = ("vtk", "gl", "auto")
#: `CropConfig.quantum_px` per render engine, when the configuration leaves it
#: to the engine (its docstring says why), and for an engine not named here.
REGION_QUANTUM_PX = {"RenderEngineVtk": 4, "RenderEngineGl": 32}
DEFAULT_REGION_QUANTUM_PX = 32
#: Where the frames are measured (`CameraConfig.pipeline`).
PIPELINES = ("none", "main", "worker")


@dataclasses.dataclass
class CropConfig:
    """Rendering only the part of the frame that can hold the markers (not in
    the paper; `perception.roi_camera`). The frame keeps its size, intrinsics
    and rate; outside the region it is the renderer's background colour.

    Attributes:
        enabled: crop (the default); false: Drake's full-frame `RgbdSensor`,
            the reference (`camera: {crop: {enabled: false}}`).
        margin_px: added around the projected markers on every side (pixels);
            it also keeps the border of the region, where VTK's anti-aliasing
            differs from the full frame, off the markers.
        position_sigma_m: the person's position uncertainty assumed while
            tracking (m); projected, it widens the region. The filter tracks
            to ~1 cm within 3 m (Fig. 5). With `margin_px` it covers how far
            the markers' image boxes, placed by the robot's and the person's
            estimates, lie from where the true poses put them: at most 16 px
            in the paper's run while tracking (8 px beyond 2.5 m, where the
            pad is mostly the margin).
        unseen_speed: how fast that uncertainty grows while the person goes
            unmeasured beyond `tracking_latency_frames` (m/s).
        tracking_latency_frames: how old the newest measurement is while
            tracking (camera frames): the pipeline measures a frame while the
            next is taken, so at a frame's time the newest measurement is
            one or two frames old. The filter predicts the person to the
            frame's time, so up to this age the uncertainty is tracking's
            (`position_sigma_m`), and it and the turn grow only beyond.
        max_unseen_s: unmeasured for longer than this, the full frame (s).
        facing_min_cos: a marker whose normal makes an angle with the line
            of sight whose cosine is below this (about 84° for 0.1) is left
            out of the region: ArUco cannot decode it, and the markers on the
            sides of the head and on the back would otherwise stretch the
            region over most of the frame.
        unseen_turn_rate: how fast the person's yaw may have turned while
            unmeasured (rad/s): it widens that angle, so a marker that turned
            towards the camera is still in the region.
        quantum_px: the region's width and height are multiples of this
            (pixels); None (the default): the render engine's
            (`region_quantum`): 4 for RenderEngineVtk, whose passes
            (anti-aliasing among them) run over every pixel of the region,
            so that its cost is the region's area, and which keeps nothing
            per size; 32 for RenderEngineGl, whose cost is the pixels the
            geometry covers (which the quantum does not change) and which
            keeps a render target for each size it has rendered (~0.5 MB a
            size, measured).
        full_fraction: a region this large a fraction of the frame is
            rendered as the full frame.
    """

    enabled: bool = True
    margin_px: float = 12.0
    position_sigma_m: float = 0.01
    unseen_speed: float = 1.5
    tracking_latency_frames: float = 2.0
    max_unseen_s: float = 0.5
    facing_min_cos: float = 0.1
    unseen_turn_rate: float = 2.0
    quantum_px: int | None = None
    full_fraction: float = 1.0

    def validate(self):
        require(isinstance(self.enabled, bool), "enabled", self.enabled, "true or false")
        for name in ("margin_px", "position_sigma_m", "unseen_speed",
                     "tracking_latency_frames", "max_unseen_s", "unseen_turn_rate"):
            value = getattr(self, name)
            require(math.isfinite(value) and value >= 0, name, value, "a finite value >= 0")
        require(math.isfinite(self.facing_min_cos) and -1 <= self.facing_min_cos < 1,
                "facing_min_cos", self.facing_min_cos, "a cosine in [-1, 1) (-1: every marker)")
        require(self.quantum_px is None or (isinstance(self.quantum_px, int)
                                            and 1 <= self.quantum_px <= 256),
                "quantum_px", self.quantum_px,
                "an integer in [1, 256] (pixels), or null (the render engine's)")
        require(math.isfinite(self.full_fraction) and 0 < self.full_fraction <= 1,
                "full_fraction", self.full_fraction, "a fraction in (0, 1]")


@dataclasses.dataclass
class CameraConfig:
    """The onboard camera: image size, intrinsics, clipping, rate.

    Intrinsics: give the vertical field of view `fov_y_deg` (square pixels,
    centred principal point), or all four of fx, fy, cx, cy (pixels), which
    then take precedence.
    """

    #: Image width (pixels).
    width: int = 640
    #: Image height (pixels).
    height: int = 480
    #: Vertical field of view (degrees), used when fx..cy are not all given.
    #: 45° x 58° at 640x480 (see the note below on marker accuracy).
    fov_y_deg: float = 45.0
    #: Focal lengths and principal point (pixels), OpenCV convention (centre
    #: of pixel (0, 0) at (0, 0)). None: derived from fov_y_deg.
    fx: Optional[float] = None
    fy: Optional[float] = None
    cx: Optional[float] = None
    cy: Optional[float] = None
    #: Near and far clipping planes (m).
    clip_near: float = 0.05
    clip_far: float = 30.0
    #: Frame rate (Hz), paper Sec. IV-B: 60 Hz.
    rate_hz: float = 60.0
    #: Render at this many times the resolution and average each k x k block
    #: (a real sensor integrates light over each pixel; VTK point-samples,
    #: so edges are aliased and sub-pixel cues vanish). 1: plain rendering;
    #: 2 costs ~3-4x the render time (bench_perception).
    supersample: int = 1
    #: Injected faults (not in the paper; the robustness family
    #: `marker_dropouts`): frames lost in bursts (the estimator gets a blank
    #: frame, nothing is rendered) ...
    frame_loss: FaultBursts = dataclasses.field(default_factory=FaultBursts)
    #: ... and markers lost in bursts (occluded, blurred: each detected marker
    #: of a frame in a burst is dropped with the burst's probability).
    marker_loss: FaultBursts = dataclasses.field(default_factory=FaultBursts)
    #: Render only the region that can hold the markers (`CropConfig`).
    crop: CropConfig = dataclasses.field(default_factory=CropConfig)
    #: The render engine: "auto" (the default: RenderEngineGl when an X
    #: display opens, e.g. Xvfb, else RenderEngineVtk; the log and
    #: metrics.json say which), "vtk" (renders headless) or "gl" (needs a
    #: display; about half VTK's CPU a frame). Their pixels differ (VTK
    #: anti-aliases), so a seed's run differs slightly between them.
    renderer: str = "auto"
    #: Give the renderers low-poly meshes of the curved shapes (spheres,
    #: ellipsoids, cylinders) registered before the camera
    #: (`perception.low_poly`): a cropped frame of the person renders in ~30 %
    #: less time; Meshcat still draws Drake's shapes.
    low_poly_geometry: bool = True
    #: How far (m) a low-poly mesh may lie inside its shape's surface
    #: (`perception.low_poly`): 3 mm, ~1.7 px at 1 m, keeps the paper scene's
    #: head at 320 triangles and makes its joints 80 and its limbs 8-10 sides
    #: (RenderEngineGl transforms every triangle of the scene at each frame,
    #: whatever region it renders).
    low_poly_tolerance_m: float = 0.003
    #: Give the renderers one mesh per frame for its opaque, untextured
    #: shapes of one colour, after the low-poly ones
    #: (`perception.render_geometry`): the same pixels, but a few on shared
    #: edges, in fewer draws.
    merged_geometry: bool = True
    #: Take from the renderers the robot's parts the camera, fixed on its
    #: body, can never see (`perception.render_geometry`). With
    #: `merged_geometry`: a VTK frame of the paper run in 10 % less CPU.
    remove_unseen_geometry: bool = True
    #: Where the cropped frames are rendered, detected and estimated, by the
    #: `PerceptionPipeline` (`perception.pipeline`) from each frame's request:
    #: "worker" (the default; a worker process beside the run, this process
    #: with fewer than 2 cores) or "main" (this process; the same log bit for
    #: bit); "none": the `RoiCamera` and the `ArucoHumanEstimator`, each frame
    #: at its tick. Drake's RgbdSensor (crop disabled) measures at its tick.
    pipeline: str = "worker"

    def validate(self):
        for name in ("width", "height"):
            value = getattr(self, name)
            require(isinstance(value, int) and 16 <= value <= 8192, name, value,
                    "an integer number of pixels in [16, 8192]")
        explicit = [self.fx, self.fy, self.cx, self.cy]
        require(all(v is None for v in explicit) or all(v is not None for v in explicit),
                "fx, fy, cx, cy", explicit, "all four given, or none (use fov_y_deg)")
        if self.fx is None:
            require(math.isfinite(self.fov_y_deg) and 1.0 <= self.fov_y_deg <= 170.0,
                    "fov_y_deg", self.fov_y_deg, "degrees in [1, 170]")
        else:
            for name in ("fx", "fy"):
                value = getattr(self, name)
                require(math.isfinite(value) and value > 0, name, value,
                        "a focal length > 0 pixels")
            require(0 < self.cx < self.width - 1, "cx", self.cx,
                    f"inside the image, (0, {self.width - 1})")
            require(0 < self.cy < self.height - 1, "cy", self.cy,
                    f"inside the image, (0, {self.height - 1})")
        require(math.isfinite(self.clip_near) and self.clip_near > 0, "clip_near",
                self.clip_near, "a distance > 0 m")
        require(math.isfinite(self.clip_far) and self.clip_far > self.clip_near,
                "clip_far", self.clip_far, f"a distance > clip_near = {self.clip_near} m")
        require(math.isfinite(self.rate_hz) and self.rate_hz > 0, "rate_hz",
                self.rate_hz, "a rate > 0 Hz")
        require(isinstance(self.supersample, int) and 1 <= self.supersample <= 4,
                "supersample", self.supersample, "an integer in [1, 4]")
        require(isinstance(self.low_poly_geometry, bool), "low_poly_geometry",
                self.low_poly_geometry, "true or false")
        require(math.isfinite(self.low_poly_tolerance_m)
                and 0 < self.low_poly_tolerance_m <= 0.05, "low_poly_tolerance_m",
                self.low_poly_tolerance_m, "a distance in (0, 0.05] m")
        require(isinstance(self.merged_geometry, bool), "merged_geometry",
                self.merged_geometry, "true or false")
        require(isinstance(self.remove_unseen_geometry, bool), "remove_unseen_geometry",
                self.remove_unseen_geometry, "true or false")
        require(self.renderer in RENDERERS, "renderer", self.renderer, f"one of {RENDERERS}")
        require(self.pipeline in PIPELINES, "pipeline", self.pipeline, f"one of {PIPELINES}")
        require(not self.crop.enabled or self.supersample == 1, "crop.enabled",
                self.crop.enabled, "false with supersample > 1 (cropping renders at 1x)")


def intrinsics(config: CameraConfig) -> tuple[float, float, float, float]:
    """(fx, fy, cx, cy) in pixels, explicit or from the vertical field of view."""
    if config.fx is not None:
        return float(config.fx), float(config.fy), float(config.cx), float(config.cy)
    f = 0.5 * config.height / math.tan(0.5 * math.radians(config.fov_y_deg))
    return f, f, 0.5 * config.width - 0.5, 0.5 * config.height - 0.5


def camera_matrix(config: CameraConfig) -> np.ndarray:
    """K (3x3), for OpenCV: [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
    fx, fy, cx, cy = intrinsics(config)
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def camera_info(config: CameraConfig, engine: str = "RenderEngineVtk") -> CameraInfo:
    """The CameraInfo of the RENDER: its image, once block-averaged by
    `supersample` (k), has the intrinsics `camera_matrix`.

    Low-resolution pixel i covers render pixels k i … k i + k - 1, centred at
    k i + (k - 1)/2: so f_render = k f and c_render = k c + (k - 1)/2; then
    the principal point is shifted by the render `engine`'s
    `RENDER_PIXEL_OFFSET` (see the module docstring).
    """
    offset = RENDER_PIXEL_OFFSET[engine]
    k = config.supersample
    fx, fy, cx, cy = intrinsics(config)
    return CameraInfo(k * config.width, k * config.height, k * fx, k * fy,
                      k * cx + 0.5 * (k - 1) + offset, k * cy + 0.5 * (k - 1) + offset)


class ImageDownsampler(LeafSystem):
    """Averages each k x k block of an RGBA image (cv2.INTER_AREA, exact for integer k).

    .. pydrake_system::

        name: ImageDownsampler
        input_ports:
        - image_in
        output_ports:
        - image_out

    Args:
        factor: k (≥ 1).
        width, height: the OUTPUT size (pixels).
    """

    def __init__(self, factor: int, width: int, height: int):
        super().__init__()
        self._k, self._w, self._h = factor, width, height
        self._in = self.DeclareAbstractInputPort(
            "image_in", Value(ImageRgba8U(factor * width, factor * height)))
        self.DeclareAbstractOutputPort(
            "image_out", lambda: Value(ImageRgba8U(width, height)), self._calc)

    def _calc(self, context, output):
        data = np.asarray(self._in.Eval(context).data)
        small = cv2.resize(data, (self._w, self._h), interpolation=cv2.INTER_AREA)
        output.get_mutable_value().mutable_data[:] = small.reshape(self._h, self._w, 4)


def region_quantum(crop: "CropConfig", engine: str | None = None) -> int:
    """The crop's size quantum [px]: `crop.quantum_px`, or when that is None
    the engine's (`REGION_QUANTUM_PX`; engine as `renderer_type` names it)."""
    if crop.quantum_px is not None:
        return int(crop.quantum_px)
    return REGION_QUANTUM_PX.get(engine, DEFAULT_REGION_QUANTUM_PX)


def with_region_quantum(camera: "CameraConfig", engine: str) -> "CameraConfig":
    """`camera` with its crop's quantum resolved for the render engine
    (`region_quantum`): what the region of each frame is computed with."""
    return dataclasses.replace(camera, crop=dataclasses.replace(
        camera.crop, quantum_px=region_quantum(camera.crop, engine)))


def fov_angles(config: CameraConfig) -> tuple[float, float]:
    """(α_h, α_v) of Sec. II-B (rad): the full angles of the FoV pyramid (19).

    The pyramid of (19) is symmetric about z_S. With an off-centre principal
    point the half-angle is that to the NEARER image edge (the symmetric
    pyramid that fits inside the image), so "inside (19)" means "in the
    image". Pixel extents are to the outer pixel edges (-0.5 and w - 0.5).
    """
    validate_tree(config)
    fx, fy, cx, cy = intrinsics(config)
    half_x = min(cx + 0.5, config.width - 0.5 - cx)
    half_y = min(cy + 0.5, config.height - 0.5 - cy)
    return 2.0 * math.atan(half_x / fx), 2.0 * math.atan(half_y / fy)


def EnsureRenderer(scene_graph: SceneGraph, name: str = RENDERER_NAME,
                   kind: str = "vtk") -> str:
    """Adds the render engine `name` unless present: `kind` "vtk"
    (RenderEngineVtk), "gl" (RenderEngineGl, needs an X display) or "auto"
    (GL if a display opens, else VTK). Returns `name`.

    Raises:
        ConfigError: `kind` "gl" and no display could be opened.
    """
    if scene_graph.HasRenderer(name):
        return name
    require(kind in RENDERERS, "renderer", kind, f"one of {RENDERERS}")
    if kind in ("gl", "auto"):
        try:
            scene_graph.AddRenderer(name, MakeRenderEngineGl(RenderEngineGlParams()))
            return name
        except RuntimeError as e:
            if kind == "gl":
                raise ConfigError("camera.renderer", kind,
                                  f"a display for RenderEngineGl ({e})") from None
            logger.info("no display for RenderEngineGl (%s): RenderEngineVtk renders", e)
    scene_graph.AddRenderer(name, MakeRenderEngineVtk(RenderEngineVtkParams()))
    return name


def renderer_type(scene_graph: SceneGraph, name: str = RENDERER_NAME) -> str:
    """The class of the render engine `name`, e.g. "RenderEngineVtk" (for the
    log and metrics.json: which renderer made the frames)."""
    return scene_graph.GetRendererTypeName(name).rsplit("::", 1)[-1]


def camera_in_world(robot_state: np.ndarray, X_BS: RigidTransform) -> RigidTransform:
    """X_WS = X_WB X_BS from a robot state (p_WB, q_WB w first; q normalized)."""
    q = np.asarray(robot_state[3:7], dtype=float)
    q = q / np.linalg.norm(q)
    return RigidTransform(Quaternion(q), np.asarray(robot_state[0:3])) @ X_BS


def find_body_frame_id(scene_graph: SceneGraph, source_name: str,
                       body_name: str = "body") -> FrameId:
    """The SceneGraph frame of body `body_name` registered by source `source_name`.

    E.g. the robot body registered by `robot.config.AddGtmrVisual` (source
    "robot_geometry", frame "<model>::body").

    Raises:
        ValueError: no such frame, or more than one; the message lists the
            frames found.
    """
    inspector = scene_graph.model_inspector()
    candidates = [f for f in inspector.GetAllFrameIds()
                  if inspector.GetOwningSourceName(f) == source_name
                  and inspector.GetName(f).split("::")[-1] == body_name]
    if len(candidates) != 1:
        names = [(inspector.GetOwningSourceName(f), inspector.GetName(f))
                 for f in inspector.GetAllFrameIds()]
        raise ValueError(f"find_body_frame_id: {len(candidates)} frames named "
                         f"{body_name!r} of source {source_name!r}; frames: {names}")
    return candidates[0]


@dataclasses.dataclass
class OnboardCamera:
    """What `AddOnboardCamera` added.

    Attributes:
        sensor: the RgbdSensor (its `color_image` port renders on demand, at
            supersample x the configured resolution).
        color_image: the port the ArUco estimator reads: the sensor's, or the
            downsampler's when supersample > 1 (the configured resolution).
        sampled_image: the ZeroOrderHold's image port at rate_hz, or None.
        config: the camera configuration.
        X_BS: the camera's pose in its parent frame (the robot body B).
    """
    sensor: RgbdSensor
    color_image: object
    sampled_image: object
    config: CameraConfig
    X_BS: RigidTransform


def camera_mount(params) -> RigidTransform:
    """X_BS: the robot's camera in its body frame (`GtmrParams.p_BS`, `R_BS`,
    read from the SDF's `camera` frame)."""
    return RigidTransform(RotationMatrix(np.asarray(params.R_BS)), np.asarray(params.p_BS))


def UseCheaperPerception(scene_graph: SceneGraph, config: CameraConfig,
                         camera_frame_id: FrameId, X_PS: RigidTransform) -> None:
    """Gives the renderers the cheaper copies of the perception geometry
    registered so far that `config` asks for, for the one camera `config`
    at X_PS on the frame `camera_frame_id`: low-poly curved shapes
    (`low_poly_geometry`), the camera's own parts it cannot see removed
    (`remove_unseen_geometry`), then one mesh per frame and look
    (`merged_geometry`; `perception.render_geometry`). Only the perception
    role changes."""
    if config.low_poly_geometry:
        UseLowPolyPerception(scene_graph, tolerance_m=config.low_poly_tolerance_m)
    if config.remove_unseen_geometry:
        RemoveUnseenPerception(scene_graph, camera_frame_id, X_PS, intrinsics(config),
                               config.width, config.height, config.clip_near)
    if config.merged_geometry:
        UseMergedPerception(scene_graph)


def AddOnboardCamera(builder: DiagramBuilder, scene_graph: SceneGraph,
                     config: CameraConfig, *, parent_frame_id: FrameId,
                     X_BS: RigidTransform, name: str = "onboard_camera",
                     add_sampler: bool = False) -> OnboardCamera:
    """Adds an RgbdSensor mounted at X_BS on the frame `parent_frame_id`.

    The color camera's frame is S (z forward, x right, y down: Drake's and
    OpenCV's convention, the robot's S frame); the depth camera shares it
    (RgbdSensor requires one; its range is the clipping range, shrunk by 1%).
    The perception geometry registered so far is made cheaper to render as
    `config` says (`UseCheaperPerception`).

    Args:
        builder: the diagram builder holding `scene_graph`.
        scene_graph: the SceneGraph; `RENDERER_NAME` is added if missing.
        config: the camera (validated here).
        parent_frame_id: the robot body's SceneGraph frame
            (`find_body_frame_id`).
        X_BS: the camera's pose in the body frame (`GtmrParams.p_BS, R_BS`,
            read from the SDF's `camera` frame).
        name: the sensor's system name.
        add_sampler: also add a ZeroOrderHold at rate_hz (f"{name}_sampler").

    Returns:
        An `OnboardCamera`.
    """
    validate_tree(config)
    UseCheaperPerception(scene_graph, config, parent_frame_id, X_BS)
    renderer = EnsureRenderer(scene_graph, kind=config.renderer)
    clipping = ClippingRange(config.clip_near, config.clip_far)
    core = RenderCameraCore(renderer, camera_info(config, renderer_type(scene_graph, renderer)),
                            clipping, RigidTransform())
    color = ColorRenderCamera(core, show_window=False)
    depth = DepthRenderCamera(core, DepthRange(config.clip_near * 1.01,
                                               config.clip_far * 0.99))
    sensor = builder.AddNamedSystem(name, RgbdSensor(parent_frame_id, X_BS, color, depth))
    builder.Connect(scene_graph.get_query_output_port(), sensor.query_object_input_port())
    color_image = sensor.color_image_output_port()
    if config.supersample > 1:
        downsampler = builder.AddNamedSystem(f"{name}_downsampler", ImageDownsampler(
            config.supersample, config.width, config.height))
        builder.Connect(color_image, downsampler.get_input_port())
        color_image = downsampler.get_output_port()
    sampled = None
    if add_sampler:
        zoh = builder.AddNamedSystem(f"{name}_sampler", ZeroOrderHold(
            period_sec=1.0 / config.rate_hz,
            abstract_model_value=Value(ImageRgba8U(config.width, config.height))))
        builder.Connect(color_image, zoh.get_input_port())
        sampled = zoh.get_output_port()
    return OnboardCamera(sensor=sensor, color_image=color_image,
                         sampled_image=sampled, config=config, X_BS=X_BS)


def AddRobotCamera(builder: DiagramBuilder, scene_graph: SceneGraph, params,
                   config: CameraConfig, *, geometry_source_name: str = "robot_geometry",
                   body_name: str = "body", name: str = "onboard_camera",
                   add_sampler: bool = False) -> OnboardCamera:
    """`AddOnboardCamera` on the robot body registered by `robot.config.AddGtmrVisual`.

    Args:
        params: the robot's `GtmrParams` (X_BS from its p_BS, R_BS).
        geometry_source_name: the `name` given to AddGtmrVisual.
        Others: as `AddOnboardCamera`.
    """
    frame_id = find_body_frame_id(scene_graph, geometry_source_name, body_name)
    X_BS = camera_mount(params)
    return AddOnboardCamera(builder, scene_graph, config, parent_frame_id=frame_id,
                            X_BS=X_BS, name=name, add_sampler=add_sampler)
