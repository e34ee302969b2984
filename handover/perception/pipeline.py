"""The camera and the ArUco estimator as one pipelined system (not in the
paper): `PerceptionPipeline`, each frame measured while the Diagram goes on.

Why: a frame's render, detection and estimation are half of a run's CPU,
and the person's filter reads a frame's measurement only at the next camera
tick. So at tick k the pipeline stores what frame k needs, its *request*
(`FrameRequest`: the time, the robot's estimate, the crop region, and the
world pose of every SceneGraph frame that carries perception geometry), and
hands it to a `FrameMeasurer`; the `measurement` output is a pure function
of the request, evaluated when first read (the filter's update at tick
k + 1). Where the measurer runs is `camera.pipeline`:

- "main": in this process, when the measurement is first read;
- "worker": in a worker process (`perception.worker`), which measures frame
  k while this process steps the controller and the plant; reading the
  measurement waits for it. At tick k + 1 the pipeline sends frame k + 1's
  request before it reads frame k's measurement, so the worker, when it is
  the slower, goes from one frame to the next without waiting for this
  process (about 0.08 of a real-time factor with VTK).

Both render a replica of the perception scene (`SceneReplica`), built from
one picklable description (`SceneSpec`) of the SceneGraph's perception
geometry, with the same function as `RoiCamera` (`render_region_image`; the
gray frame made of the region alone, `region_to_gray`), and
measure with the same function as `ArucoHumanEstimator` (`measure_frame`):
for a seed, a run's log is the same whichever runs it (tested), and its
measurements are those of `camera.pipeline: none` (`RoiCamera` +
`ArucoHumanEstimator`, each frame measured at its tick) to the estimator's
rounding (tested; the replica draws in its own order).

The replica renders only the part of the region that the scene's geometry
can cover (`SceneReplica.render_visible`: `render_geometry.scene_box` of
the frames' true poses, `roi_camera.rendered_region`), and nothing when no
geometry is in view: the rest is the renderer's clear colour anyway. A
camera simulation's own culling, not an estimate: the frame is the region's
render but for a few pixels on edges (tested), and the estimator still sees
only pixels. It saves the frames the robot spends looking away from the
person (SEARCH) and the empty part of a full frame.
The measurer's log messages travel with the result and are logged when it
is read, in frame order, so the log is the same too.
"""

import collections
import dataclasses
import logging

import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.geometry import (FramePoseVector, GeometryFrame, GeometryInstance, QueryObject,
                              PerceptionProperties, RenderLabel, Rgba, Role, SceneGraph)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder, EventStatus, LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from handover.config import validate_tree
from handover.utils import usable_cores
from handover.faults import STREAM_FRAME_LOSS, STREAM_MARKER_LOSS, BurstSchedule
from handover.human.body import HumanModelConfig
from handover.perception.aruco import _RateLimitedLog, measure_frame
from handover.perception.camera import (RENDER_PIXEL_OFFSET, RENDERER_NAME, CameraConfig,
                                        EnsureRenderer, camera_mount, intrinsics,
                                        renderer_type, with_region_quantum)
from handover.perception.human_filter import (MEASUREMENT_SIZE, HumanFilterStatus,
                                              HumanMeasurement)
from handover.perception.marker_fit import (ArucoEstimatorConfig, MarkerTrunkEstimator,
                                            region_to_gray)
from handover.perception.render_geometry import scene_box, scene_hulls
from handover.perception.roi_camera import (BACKGROUND_RGBA, frame_region, marker_faces_Ht,
                                            region_frame_rgb, render_region_image,
                                            rendered_region)
from handover.robot.model import GtmrParams, state_size

logger = logging.getLogger(__name__)


# -- the perception scene, picklable ---------------------------------------
@dataclasses.dataclass(frozen=True)
class GeometrySpec:
    """One perception geometry: its frame (an index into `SceneSpec.frames`),
    name, shape, pose in the frame, and perception properties as
    (group, name, kind, value) with plain values."""

    frame: int
    name: str
    shape: object
    X_FG: RigidTransform
    properties: tuple


@dataclasses.dataclass(frozen=True)
class SceneSpec:
    """What a camera can see: the frames that carry perception geometry (by
    name, "<source>/<frame>"), their geometry, and the camera's frame (an
    index into `frames`). Picklable: it builds a worker's replica."""

    frames: tuple[str, ...]
    geometries: tuple[GeometrySpec, ...]
    camera_frame: int

    def hulls(self):
        """The geometries' `render_geometry.scene_hulls` (None: unbounded)."""
        return scene_hulls((g.frame, g.shape, g.X_FG) for g in self.geometries)


def _plain_property(group: str, name: str, value):
    if isinstance(value, Rgba):
        return group, name, "rgba", (value.r(), value.g(), value.b(), value.a())
    if isinstance(value, RenderLabel):
        return group, name, "label", int(value)
    if isinstance(value, (bool, int, float, str)):
        return group, name, "value", value
    raise TypeError(f"perception property ({group!r}, {name!r}) of type "
                    f"{type(value).__name__} cannot be replicated (perception.pipeline)")


def _drake_properties(properties) -> PerceptionProperties:
    out = PerceptionProperties()
    for group, name, kind, value in properties:
        if kind == "rgba":
            value = Rgba(*value)
        elif kind == "label":
            value = RenderLabel(value)
        out.AddProperty(group, name, value)
    return out


def perception_scene_spec(scene_graph: SceneGraph, camera_frame_id) -> tuple[SceneSpec, tuple]:
    """The `SceneSpec` of `scene_graph`'s perception geometry (registered
    so far) and of the camera's frame `camera_frame_id`, and the FrameIds of
    its frames in `scene_graph` (in `SceneSpec.frames` order).

    Raises:
        TypeError: a perception property this module cannot replicate.
    """
    inspector = scene_graph.model_inspector()
    frame_ids, geometries = [], []

    def index(frame_id) -> int:
        if frame_id not in frame_ids:
            frame_ids.append(frame_id)
        return frame_ids.index(frame_id)

    for geometry_id in inspector.GetAllGeometryIds(Role.kPerception):
        props = inspector.GetPerceptionProperties(geometry_id)
        plain = tuple(_plain_property(group, name, value.get_value())
                      for group in sorted(props.GetGroupNames())
                      for name, value in sorted(props.GetPropertiesInGroup(group).items()))
        geometries.append(GeometrySpec(
            frame=index(inspector.GetFrameId(geometry_id)), name=inspector.GetName(geometry_id),
            shape=inspector.GetShape(geometry_id),
            X_FG=inspector.GetPoseInFrame(geometry_id), properties=plain))
    camera = index(camera_frame_id)
    names = tuple(f"{inspector.GetOwningSourceName(f)}/{inspector.GetName(f)}"
                  for f in frame_ids)
    return (SceneSpec(frames=names, geometries=tuple(geometries), camera_frame=camera),
            tuple(frame_ids))


class SceneReplica:
    """The perception scene of a `SceneSpec` in a SceneGraph of its own, its
    frames posed from a request; renders through `render_region_image`.

    Args:
        spec: the scene.
        camera: the camera (size, intrinsics, clipping).
        renderer: "vtk", "gl" or "auto" (`camera.renderer`).
    """

    def __init__(self, spec: SceneSpec, camera: CameraConfig, renderer: str = "vtk"):
        self._camera = camera
        builder = DiagramBuilder()
        scene_graph = builder.AddSystem(SceneGraph())
        # The engine first: it then draws the geometry in the spec's order, in
        # every process. Where two surfaces interpenetrate (the elbow's sphere
        # and the forearm), the pixels on their crease go to the one drawn
        # first, so the order is part of the image.
        EnsureRenderer(scene_graph, kind=renderer)
        self.engine = renderer_type(scene_graph)
        self._offset = RENDER_PIXEL_OFFSET[self.engine]
        source = scene_graph.RegisterSource("perception_replica")
        self._frame_ids = [scene_graph.RegisterFrame(source, GeometryFrame(name))
                           for name in spec.frames]
        for g in spec.geometries:
            geometry_id = scene_graph.RegisterGeometry(
                source, self._frame_ids[g.frame], GeometryInstance(g.X_FG, g.shape, g.name))
            scene_graph.AssignRole(source, geometry_id, _drake_properties(g.properties))
        self._camera_frame = self._frame_ids[spec.camera_frame]
        self._scene_graph = scene_graph
        self._diagram = builder.Build()
        self._context = self._diagram.CreateDefaultContext()
        self._sg_context = scene_graph.GetMyContextFromRoot(self._context)
        self._pose_port = scene_graph.get_source_pose_port(source)
        self._poses = FramePoseVector()
        self._camera_index = spec.camera_frame
        self._region_camera = with_region_quantum(camera, self.engine)
        self._hulls = spec.hulls()

    def render(self, poses: np.ndarray, X_PS: RigidTransform, region) -> ImageRgba8U:
        """The image of `region` (x0, y0, w, h) of the camera at X_PS on the
        camera's frame (`render_region_image`), the frames at `poses` ((F,
        12): each X_WF as R row-major, then p)."""
        self._poses.clear()
        for frame_id, row in zip(self._frame_ids, poses):
            self._poses.set_value(frame_id, pose_from_row(row))
        self._pose_port.FixValue(self._sg_context, self._poses)
        query = self._scene_graph.get_query_output_port().Eval(self._sg_context)
        return render_region_image(query, self._camera, RENDERER_NAME, self._offset,
                                   self._camera_frame, X_PS, region)

    def render_visible(self, poses: np.ndarray, X_PS: RigidTransform, region):
        """(rendered, image): the part of `region` that the scene's geometry
        can cover (`roi_camera.rendered_region` of `render_geometry.scene_box`)
        and its image (`render`); (None, None) when no geometry can be in
        the region: its pixels are the clear colour. Pasted into `region`
        (`region_to_gray`, `region_frame_rgb`), the frame is `render`'s of
        `region` (tests/perception/test_pipeline.py)."""
        rendered = visible_region(self._hulls, self._camera_index, self._region_camera, poses,
                                  X_PS, region)
        if rendered is None:
            return None, None
        return rendered, self.render(poses, X_PS, rendered)


def visible_region(hulls, camera_index: int, camera: CameraConfig, poses: np.ndarray,
                   X_PS: RigidTransform, region) -> tuple[int, int, int, int] | None:
    """What `SceneReplica.render_visible` renders of `region` (x0, y0, w, h)
    for the frames at `poses` (F, 12) and the camera at X_PS on frame
    `camera_index`: `roi_camera.rendered_region` of `render_geometry.
    scene_box`; None: nothing. `hulls`: the scene's `scene_hulls` (None: the
    whole region); `camera`: with its crop's quantum resolved."""
    if hulls is None:
        return tuple(int(v) for v in region)
    X_WS = pose_from_row(poses[camera_index]) @ X_PS
    box = scene_box(hulls, poses, X_WS, intrinsics(camera), camera.width, camera.height,
                    camera.clip_near)
    return rendered_region(camera, region, box)


def pose_to_row(X: RigidTransform) -> np.ndarray:
    """X as 12 numbers, R row-major then p: exact (a quaternion would round R)."""
    return np.concatenate([X.rotation().matrix().ravel(), X.translation()])


def pose_from_row(row: np.ndarray) -> RigidTransform:
    """The inverse of `pose_to_row`."""
    row = np.asarray(row, dtype=float)
    return RigidTransform(RotationMatrix(row[:9].reshape(3, 3)), row[9:12])


# -- the request -----------------------------------------------------------
class FrameRequest:
    """The layout of a frame's request vector: [t, requested, x_r (13 + n),
    region (4), the frames' poses (F x 12)]; `requested` = 0: no frame (before
    the first tick), whose measurement is "none yet" (time -inf)."""

    def __init__(self, n_rotors: int, n_frames: int):
        self.n_state = state_size(n_rotors)
        self.n_frames = n_frames
        start = 2
        self.x_r = slice(start, start + self.n_state)
        self.region = slice(self.x_r.stop, self.x_r.stop + 4)
        self.poses = slice(self.region.stop, self.region.stop + 12 * n_frames)
        self.size = self.poses.stop

    def empty(self) -> np.ndarray:
        return np.zeros(self.size)


def no_measurement() -> np.ndarray:
    """The measurement before the first frame: invalid, time -inf."""
    m = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
    m.time = -np.inf
    return np.array(m[:])


@dataclasses.dataclass
class PerceptionSetup:
    """Everything a `FrameMeasurer` needs, picklable (a worker builds its own
    from it)."""

    spec: SceneSpec
    camera: CameraConfig
    human: HumanModelConfig
    aruco: ArucoEstimatorConfig
    X_BS: RigidTransform
    n_rotors: int
    seed: int


class _Records:
    """A log function that keeps the messages (level, kind, message, args)
    for the reader of the result, in place of logging them."""

    def __init__(self):
        self.items = []

    def __call__(self, level, kind, msg, *args):
        self.items.append((level, kind, msg, args))


class FrameMeasurer:
    """Measures frames from their requests (render, detect, estimate), in
    whichever process holds it; keeps the last few rendered frames (RGB) for
    `image` (Fig. 3)."""

    KEPT_IMAGES = 4

    def __init__(self, setup: PerceptionSetup):
        self.setup = setup
        camera = setup.camera
        self.layout = FrameRequest(setup.n_rotors, len(setup.spec.frames))
        self.replica = SceneReplica(setup.spec, camera, camera.renderer)
        self.estimator = MarkerTrunkEstimator(setup.human, camera, setup.aruco)
        self._frame_loss = BurstSchedule(camera.frame_loss, setup.seed, STREAM_FRAME_LOSS)
        self._marker_loss = BurstSchedule(camera.marker_loss, setup.seed, STREAM_MARKER_LOSS)
        # The last few frames' region images, for `image`.
        self._images = collections.OrderedDict()  # frame time -> (region, image)

    @property
    def engine(self) -> str:
        return self.replica.engine

    def measure(self, request: np.ndarray) -> tuple[np.ndarray, list]:
        """(HumanMeasurement vector, log records) of a request."""
        layout = self.layout
        if request[1] < 0.5:
            return no_measurement(), []
        t = float(request[0])
        region = [int(v) for v in request[layout.region]]
        poses = request[layout.poses].reshape(-1, 12)
        X_PS, camera = self.setup.X_BS, self.setup.camera

        def frame():
            # Only what can hold geometry is rendered and converted: the rest
            # is the background's gray.
            rendered, image = self.replica.render_visible(poses, X_PS, region)
            self._images[t] = (region, rendered, image)
            while len(self._images) > self.KEPT_IMAGES:
                self._images.popitem(last=False)
            return region_to_gray(image, rendered, camera.width, camera.height, BACKGROUND_RGBA,
                                  within=region)

        records = _Records()
        m, _, _ = measure_frame(self.estimator, self._frame_loss, self._marker_loss, records,
                                t, request[layout.x_r], X_PS, frame, region)
        return np.asarray(m), records.items

    def image(self, t: float) -> np.ndarray | None:
        """The RGB frame rendered for the request at time t, if still kept."""
        kept = self._images.get(t)
        if kept is None:
            return None
        region, rendered, image = kept
        return region_frame_rgb(self.setup.camera, rendered, image, within=region)


class InProcessMeasurer:
    """`camera.pipeline: main`: frames measured in this process, when read."""

    def __init__(self, setup: PerceptionSetup):
        self._measurer = FrameMeasurer(setup)
        self.engine = self._measurer.engine

    def start(self) -> None:
        """Nothing to start."""

    def submit(self, request: np.ndarray) -> None:
        """Nothing to do ahead: `result` measures."""

    def result(self, request: np.ndarray) -> tuple[np.ndarray, list]:
        return self._measurer.measure(request)

    def image(self, t: float) -> np.ndarray | None:
        return self._measurer.image(t)

    def cpu_seconds(self) -> float:
        """CPU time spent outside this process (none)."""
        return 0.0

    #: Wall time spent waiting for another process's results, and how often.
    wait_s = 0.0
    waits = 0

    def close(self) -> None:
        pass


# -- the system ------------------------------------------------------------
class PerceptionPipeline(LeafSystem):
    """The onboard camera and the ArUco estimator in one system, each frame
    measured from its request while the Diagram goes on (see the module
    docstring).

    .. pydrake_system::

        name: PerceptionPipeline
        input_ports:
        - geometry_query
        - x_r
        - x_h
        - human_status
        output_ports:
        - measurement
        - delivered_measurement
        - region

    - `geometry_query`: SceneGraph's query object: the world poses of the
      frames the camera can see, at the tick.
    - `x_r` (13 + n): the robot's state estimate (the camera pose of the
      estimate and of the crop); `x_h` (4), `human_status` (9): the person's
      filter's, which place the crop (`roi_camera.frame_region`).
    - `measurement` (14): the `HumanMeasurement` of the last frame requested
      (the same as `ArucoHumanEstimator`'s): reading it waits for the
      measurer. The person's filter reads it at the next tick.
    - `delivered_measurement` (14): the frame before's, kept in the state at
      each tick: read it where waiting is not wanted (the app's monitor).
    - `region` (4): [x0, y0, w, h] the last frame renders (pixels).

    Args:
        params: the robot (n, the camera mount p_BS, R_BS).
        camera: the camera (size, intrinsics, rate, crop, faults, pipeline).
        human: the person's model (the markers).
        scene_graph: the SceneGraph whose perception geometry (registered
            before this) the camera sees.
        camera_frame_id: the robot body's frame in it.
        aruco: the estimator's configuration.
        enabled: False: no camera tick (nothing is measured, no worker).
        seed: seeds the injected faults (the scenario's random_seed).
        measurer: "main" or "worker" (default: `camera.pipeline`'s, "main"
            for "none").
    """

    def __init__(self, params: GtmrParams, camera: CameraConfig, human: HumanModelConfig,
                 scene_graph: SceneGraph, camera_frame_id,
                 aruco: ArucoEstimatorConfig | None = None, enabled: bool = True,
                 seed: int = 0, measurer: str | None = None):
        super().__init__()
        validate_tree(camera)
        validate_tree(human)
        aruco = aruco if aruco is not None else ArucoEstimatorConfig()
        validate_tree(aruco)
        if aruco.debug_image:
            raise ValueError("PerceptionPipeline: aruco.debug_image needs "
                             "camera.pipeline = 'none' (the ArucoHumanEstimator)")
        if measurer is None:
            measurer = "worker" if camera.pipeline == "worker" else "main"
        if measurer not in ("main", "worker"):
            raise ValueError(f"PerceptionPipeline: measurer = {measurer!r}: expected "
                             "'main' or 'worker'")
        self._camera = camera
        self._camera_for_regions = None  # `_region_camera`
        X_BS = camera_mount(params)
        self._X_BS = X_BS
        spec, self._frame_ids = perception_scene_spec(scene_graph, camera_frame_id)
        self.setup = PerceptionSetup(spec=spec, camera=camera, human=human, aruco=aruco,
                                     X_BS=X_BS, n_rotors=params.n, seed=int(seed))
        self.layout = FrameRequest(params.n, len(spec.frames))
        self._corners_Ht, self._normals_Ht = marker_faces_Ht(human)
        self._log = _RateLimitedLog(aruco.log_period_s)
        self.enabled = bool(enabled)
        self.measurer_kind = measurer
        self._measurer = None
        if self.enabled and measurer == "worker" and usable_cores() < 2:
            logger.info("PerceptionPipeline: %d core usable: the frames are measured in "
                        "this process", usable_cores())
            measurer = self.measurer_kind = "main"
        if self.enabled:
            if measurer == "worker":
                from handover.perception.worker import WorkerMeasurer
                self._measurer = WorkerMeasurer(self.setup)
            else:
                self._measurer = InProcessMeasurer(self.setup)
                logger.info("camera frames rendered by %s, measured in this process",
                            self._measurer.engine)

        self._query_port = self.DeclareAbstractInputPort(
            "geometry_query", AbstractValue.Make(QueryObject()))
        self._x_r_port = self.DeclareVectorInputPort("x_r", state_size(params.n))
        self._x_h_port = self.DeclareVectorInputPort("x_h", 4)
        self._status_port = self.DeclareVectorInputPort(
            "human_status", len(HumanFilterStatus._fields))
        initial = np.concatenate([self.layout.empty(), no_measurement()])
        self._state_index = self.DeclareDiscreteState(initial)
        self._delivered = slice(self.layout.size, self.layout.size + MEASUREMENT_SIZE)
        if self.enabled:
            self.DeclarePeriodicDiscreteUpdateEvent(
                period_sec=1.0 / camera.rate_hz, offset_sec=0.0, update=self._update)
        self._measurement_port = self.DeclareVectorOutputPort(
            "measurement", MEASUREMENT_SIZE, self._calc_measurement,
            prerequisites_of_calc={self.xd_ticket()})
        self._delivered_port = self.DeclareVectorOutputPort(
            "delivered_measurement", MEASUREMENT_SIZE, self._calc_delivered,
            prerequisites_of_calc={self.xd_ticket()})
        self._region_port = self.DeclareVectorOutputPort(
            "region", 4, self._calc_region, prerequisites_of_calc={self.xd_ticket()})

    # -- ports ----------------------------------------------------------------
    def get_measurement_output_port(self):
        return self._measurement_port

    def get_delivered_measurement_output_port(self):
        return self._delivered_port

    def get_region_output_port(self):
        return self._region_port

    @property
    def render_engine(self) -> str:
        """The render engine of the replica that measures the frames."""
        return self._measurer.engine if self._measurer is not None else "none"

    def request(self, context) -> np.ndarray:
        """The request of the last frame (`FrameRequest`)."""
        return context.get_discrete_state(self._state_index).get_value()[:self.layout.size]

    def delivered_image(self, context) -> np.ndarray | None:
        """The RGB frame of `delivered_measurement`, if the measurer still keeps it."""
        t = float(HumanMeasurement(self._delivered_port.Eval(context)).time)
        if self._measurer is None or not np.isfinite(t):
            return None
        return self._measurer.image(t)

    def cpu_seconds(self) -> float:
        """CPU seconds the measurer spent in other processes."""
        return self._measurer.cpu_seconds() if self._measurer is not None else 0.0

    def worker_parts(self) -> tuple[dict, dict] | None:
        """(CPU seconds, calls) by part of the frames measured in the worker,
        if it times them (`worker.PROFILE_ENV`); else None."""
        if self.measurer_kind != "worker" or self._measurer is None:
            return None
        return self._measurer.parts()

    def waited(self) -> tuple[float, int]:
        """(wall seconds, times) this process waited for the worker's results."""
        if self._measurer is None:
            return 0.0, 0
        return self._measurer.wait_s, self._measurer.waits

    def start(self) -> None:
        """Starts the worker, if any, and waits until it is ready (else the
        first frame does: a Diagram that is never run starts none)."""
        if self._measurer is not None:
            self._measurer.start()

    def close(self) -> None:
        """Stops the worker, if any (also at exit)."""
        if self._measurer is not None:
            self._measurer.close()

    # -- update and outputs -----------------------------------------------------
    def _make_request(self, context) -> np.ndarray:
        layout = self.layout
        request = layout.empty()
        request[0] = context.get_time()
        request[1] = 1.0
        x_r = self._x_r_port.Eval(context)
        request[layout.x_r] = x_r
        request[layout.region] = frame_region(
            self._region_camera(), self._X_BS, self._corners_Ht, self._normals_Ht, x_r,
            self._x_h_port.Eval(context), self._status_port.Eval(context))
        query = self._query_port.Eval(context)
        poses = request[layout.poses].reshape(-1, 12)
        for row, frame_id in zip(poses, self._frame_ids):
            row[:] = pose_to_row(query.GetPoseInWorld(frame_id))
        return request

    def _region_camera(self) -> CameraConfig:
        """The camera the regions are computed with: the crop's quantum the
        measuring render engine's (`camera.with_region_quantum`; asking the
        worker's engine waits for the worker to start)."""
        if self._camera_for_regions is None:
            self._camera_for_regions = with_region_quantum(self._camera, self.render_engine)
        return self._camera_for_regions

    def _update(self, context, discrete_state):
        # Frame k is sent before frame k - 1's result is waited for (here, and
        # in the person's filter, which is updated after this system): a
        # worker slower than this process finds it queued when frame k - 1 ends.
        request = self._make_request(context)
        self._measurer.submit(request)
        delivered = self._measurement_port.Eval(context)  # frame k - 1's
        discrete_state.get_mutable_vector(self._state_index).set_value(
            np.concatenate([request, delivered]))
        return EventStatus.Succeeded()

    def _calc_measurement(self, context, output):
        request = self.request(context)
        if request[1] < 0.5 or self._measurer is None:
            output.SetFromVector(no_measurement())
            return
        m, records = self._measurer.result(request)
        for level, kind, msg, args in records:
            self._log(level, kind, msg, *args)
        output.SetFromVector(m)

    def _calc_delivered(self, context, output):
        output.SetFromVector(
            context.get_discrete_state(self._state_index).get_value()[self._delivered])

    def _calc_region(self, context, output):
        request = self.request(context)
        if request[1] < 0.5:
            output.SetFromVector([0.0, 0.0, self._camera.width, self._camera.height])
        else:
            output.SetFromVector(request[self.layout.region])
