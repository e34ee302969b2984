"""ArucoHumanEstimator: the person's trunk pose from the onboard camera (Sec. IV-B).

At every camera frame (1 / CameraConfig.rate_hz) the system hands the
rendered image and the camera pose from the robot's ESTIMATED state to
`marker_fit.MarkerTrunkEstimator` (detection, corner refinement, IPPE, the
joint fit of the trunk to all markers) and holds the result as a
`HumanMeasurement`. `AddHumanPerception` wires the onboard camera, this
estimator and the `HumanFilter`.

A frame with no marker, no valid fit (reprojection RMS above the gate), or
any OpenCV error gives `valid = 0` and no exception; such events are logged
at most once per `log_period_s`.
"""

import logging
import time

import cv2
import numpy as np
from pydrake.common.value import AbstractValue
from pydrake.math import RigidTransform
from pydrake.systems.framework import EventStatus, LeafSystem
from pydrake.systems.sensors import ImageRgba8U

from handover.jit import all_finite
from handover.perception.camera import CameraConfig, camera_in_world, camera_mount
from handover.perception.marker_fit import (ArucoEstimatorConfig, MarkerTrunkEstimator,
                                            rgba_to_gray)
from handover.faults import STREAM_FRAME_LOSS, STREAM_MARKER_LOSS, BurstSchedule
from handover.robot.model import Q_WB, GtmrParams, state_size
from handover.perception.human_filter import MEASUREMENT_SIZE, HumanMeasurement
from handover.human.body import HumanModelConfig

logger = logging.getLogger(__name__)


class _RateLimitedLog:
    """Logs a message kind at most once per period (s), counting the rest.

    Its times and counts (wall clock) decide only which messages reach the
    log, never an output or a state: they may live outside the Context.
    """

    def __init__(self, period_s: float):
        self._period = period_s
        self._last = {}
        self._suppressed = {}

    def __call__(self, level, kind: str, msg: str, *args):
        now = time.monotonic()
        if now - self._last.get(kind, -np.inf) >= self._period:
            n = self._suppressed.pop(kind, 0)
            logger.log(level, msg + (f" ({n} similar suppressed)" if n else ""), *args)
            self._last[kind] = now
        else:
            self._suppressed[kind] = self._suppressed.get(kind, 0) + 1


class ArucoHumanEstimator(LeafSystem):
    """Measures the trunk's p_WHt and ψ from the onboard camera's frames (Sec. IV-B).

    At each camera tick (1 / camera.rate_hz, offset 0) it evaluates the
    `color_image` input (the RgbdSensor renders then: the camera is sampled
    at that instant) and the robot's estimated state, and stores a
    `HumanMeasurement` stamped with that instant (see `MarkerTrunkEstimator`
    for the pipeline). The camera pose is X_WS = X_WB(estimate) X_BS.

    .. pydrake_system::

        name: ArucoHumanEstimator
        input_ports:
        - color_image
        - robot_state
        - region (optional)
        output_ports:
        - measurement
        - debug_image

    - color_image: ImageRgba8U, the onboard camera's (`camera.AddRobotCamera`).
    - robot_state (13 + n): the robot's ESTIMATED state (`RobotEstimator`),
      only p_WB and q_WB are read.
    - region (4, optional): [x0, y0, w, h] of the frame the camera rendered
      (`RoiCamera`); the markers are searched there only. Not connected: the
      whole frame.
    - measurement (14): `human_filter.HumanMeasurement` [p_WHt, ψ, valid,
      n_markers, time, sigma_position, sigma_yaw, alt_valid, alt p_WHt, alt ψ];
      valid = 0 when no marker gave a measurement; the sigmas are the fit's
      own standard deviations; the alternative is the runner-up (mirror) fit.
    - debug_image (only with config.debug_image): the last frame with the
      detected markers and their ids drawn (cv2.aruco.drawDetectedMarkers).

    Args:
        params: the robot (n, and the camera mount p_BS, R_BS).
        camera: the camera configuration (K and rate).
        human: the human model (markers).
        config: the estimator's configuration.
        enabled: False declares no camera tick: the camera is never sampled
            (nothing is rendered) and `measurement` stays "no measurement".
            For runs whose controller uses the true person
            (`estimation.human: ground_truth`), where the frames would be
            rendered for nothing (rendering is most of a run's time).
        seed: seeds the injected faults of `camera.frame_loss` and
            `camera.marker_loss` (the scenario's random_seed).
    """

    def __init__(self, params: GtmrParams, camera: CameraConfig,
                 human: HumanModelConfig | None = None,
                 config: ArucoEstimatorConfig | None = None, enabled: bool = True,
                 seed: int = 0):
        super().__init__()
        human = human if human is not None else HumanModelConfig()
        self._pipeline = MarkerTrunkEstimator(human, camera, config)
        self._config = self._pipeline.config
        self._camera = camera
        self._X_BS = camera_mount(params)
        # Outside the Context: it rate-limits log messages, never changes an output.
        self._log = _RateLimitedLog(self._config.log_period_s)
        self._frame_loss = BurstSchedule(camera.frame_loss, seed, STREAM_FRAME_LOSS)
        self._marker_loss = BurstSchedule(camera.marker_loss, seed, STREAM_MARKER_LOSS)
        self._image_port = self.DeclareAbstractInputPort(
            "color_image", AbstractValue.Make(ImageRgba8U(camera.width, camera.height)))
        self._state_port = self.DeclareVectorInputPort("robot_state", state_size(params.n))
        self._region_port = self.DeclareVectorInputPort("region", 4)
        initial = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
        initial.time = -np.inf
        self._measurement_index = self.DeclareDiscreteState(initial[:])
        period = 1.0 / camera.rate_hz
        self._debug_index = None
        self.enabled = bool(enabled)
        if self._config.debug_image:
            self._debug_index = self.DeclareAbstractState(
                AbstractValue.Make(ImageRgba8U(camera.width, camera.height)))
            if self.enabled:
                self.DeclarePeriodicUnrestrictedUpdateEvent(
                    period_sec=period, offset_sec=0.0, update=self._unrestricted_update)
            self._debug_port = self.DeclareStateOutputPort("debug_image", self._debug_index)
        elif self.enabled:
            self.DeclarePeriodicDiscreteUpdateEvent(
                period_sec=period, offset_sec=0.0, update=self._discrete_update)
        self._measurement_port = self.DeclareStateOutputPort(
            "measurement", self._measurement_index)

    @property
    def pipeline(self) -> MarkerTrunkEstimator:
        return self._pipeline

    def get_color_image_input_port(self):
        return self._image_port

    def get_robot_state_input_port(self):
        return self._state_port

    def get_measurement_output_port(self):
        return self._measurement_port

    def get_debug_image_output_port(self):
        if self._debug_index is None:
            raise RuntimeError("ArucoHumanEstimator: debug_image is off in its config")
        return self._debug_port

    def X_WS(self, robot_state: np.ndarray) -> RigidTransform:
        """The camera pose from a robot state (13 + n)."""
        return camera_in_world(robot_state, self._X_BS)

    def _frame(self, context) -> ImageRgba8U:
        """The camera's frame at this time (rendered when the port is evaluated)."""
        return self._image_port.Eval(context)

    def _measure(self, context):
        """(HumanMeasurement vector, gray frame or None, estimate or None)."""
        region = (self._region_port.Eval(context)
                  if self._region_port.HasValue(context) else None)
        return measure_frame(self._pipeline, self._frame_loss, self._marker_loss, self._log,
                             context.get_time(), self._state_port.Eval(context), self._X_BS,
                             lambda: rgba_to_gray(self._frame(context)), region)

    def _discrete_update(self, context, discrete_state):
        m, _, _ = self._measure(context)
        discrete_state.get_mutable_vector(self._measurement_index).set_value(m)
        return EventStatus.Succeeded()

    def _unrestricted_update(self, context, state):
        m, gray, estimate = self._measure(context)
        state.get_mutable_discrete_state(self._measurement_index).set_value(m)
        image = ImageRgba8U(self._camera.width, self._camera.height)
        try:
            rgb = np.ascontiguousarray(
                np.asarray(self._frame(context).data)[:, :, :3])
            if estimate is not None:
                corners = [c.reshape(1, 4, 2).astype(np.float32) for c in estimate.corners]
                ids = np.array(estimate.ids[:len(corners)], dtype=np.int32).reshape(-1, 1)
                cv2.aruco.drawDetectedMarkers(rgb, corners, ids)
            image.mutable_data[:, :, :3] = rgb
            image.mutable_data[:, :, 3] = 255
        except (cv2.error, ValueError) as e:
            self._log(logging.WARNING, "debug", "ArucoHumanEstimator: debug image failed "
                      "(%s)", e)
        state.get_mutable_abstract_state(self._debug_index).set_value(image)
        return EventStatus.Succeeded()


def AddHumanPerception(builder, scene_graph, params: GtmrParams, robot_state,
                       *, camera: CameraConfig | None = None,
                       human: HumanModelConfig | None = None,
                       aruco_config: ArucoEstimatorConfig | None = None,
                       filter_config=None, source: str = "estimated",
                       true_x_h=None, true_u_h=None,
                       geometry_source_name: str = "robot_geometry") -> dict:
    """Adds the onboard camera, the `ArucoHumanEstimator` and the `HumanFilter`.

    The camera goes on the robot body registered by `robot.config.AddGtmrVisual`
    (source `geometry_source_name`); the estimator reads its image and
    `robot_state` (the robot's ESTIMATED state, e.g. `AddRobotStateEstimation`'s
    "x_r" in "estimated" mode); the filter reads the measurements.

    Args:
        builder, scene_graph: the diagram under construction.
        params: the robot (camera mount, n).
        robot_state: the output port of the robot state the estimator uses.
        camera, human, aruco_config: defaults when None.
        filter_config: a `HumanFilterConfig`, or None for the default.
        source: "estimated" (x_h, u_h from the filter) or "ground_truth"
            (from `true_x_h`, `true_u_h`: the walker's `state`, `velocity`).

    Returns:
        dict with "camera" (`camera.OnboardCamera`), "estimator", "filter",
        and the ports "x_h", "u_h" a controller should read.
    """
    from handover.perception.camera import AddRobotCamera
    from handover.perception.human_filter import HumanFilter
    from handover.robot.estimator import select_estimate

    camera = camera if camera is not None else CameraConfig()
    human = human if human is not None else HumanModelConfig()
    onboard = AddRobotCamera(builder, scene_graph, params, camera,
                             geometry_source_name=geometry_source_name)
    estimator = builder.AddNamedSystem(
        "aruco_human_estimator", ArucoHumanEstimator(params, camera, human, aruco_config))
    human_filter = builder.AddNamedSystem("human_filter", HumanFilter(filter_config))
    builder.Connect(onboard.color_image, estimator.get_color_image_input_port())
    builder.Connect(robot_state, estimator.get_robot_state_input_port())
    builder.Connect(estimator.get_measurement_output_port(),
                    human_filter.get_measurement_input_port())
    if source == "ground_truth" and (true_x_h is None or true_u_h is None):
        raise ValueError("AddHumanPerception: source='ground_truth' needs true_x_h and "
                         "true_u_h (the walker's state and velocity ports)")
    x_h = select_estimate(source, ground_truth=true_x_h or human_filter.get_x_h_output_port(),
                          estimated=human_filter.get_x_h_output_port())
    u_h = select_estimate(source, ground_truth=true_u_h or human_filter.get_u_h_output_port(),
                          estimated=human_filter.get_u_h_output_port())
    return dict(camera=onboard, estimator=estimator, filter=human_filter, x_h=x_h, u_h=u_h)


def measure_frame(pipeline: MarkerTrunkEstimator, frame_loss: BurstSchedule,
                  marker_loss: BurstSchedule, log, t: float, robot_state: np.ndarray,
                  X_BS: RigidTransform, frame, region=None):
    """One camera frame's measurement (Sec. IV-B): the frame taken at t from
    `frame()` (called only when the frame is not lost), detected (inside
    `region` when given), the injected faults applied, and the trunk
    estimated with the camera pose X_WS = X_WB(robot_state) X_BS.

    `ArucoHumanEstimator` and the perception pipeline
    (`perception.pipeline`) measure every frame through this one function.

    Args:
        pipeline: detection and estimation.
        frame_loss, marker_loss: the injected faults' schedules.
        log: log(level, kind, message, *args), e.g. a `_RateLimitedLog`.
        t: the frame's time (s); its index is round(t · rate_hz).
        robot_state (13 + n): the robot's estimated state.
        X_BS: the camera's mount on the robot body.
        frame: () -> the rendered frame as 8-bit gray (height, width) (`rgba_to_gray`).
        region: [x0, y0, w, h] the camera rendered, or None (the whole frame).

    Returns:
        (HumanMeasurement vector, gray frame or None, estimate or None); a
        frame that fails gives valid = 0, never an exception.
    """
    camera = pipeline.camera
    m = HumanMeasurement(np.zeros(MEASUREMENT_SIZE))
    m.time = t
    gray, estimate = None, None
    try:
        state = robot_state
        if not (all_finite(np.asarray(state, dtype=float))
                and np.linalg.norm(state[Q_WB]) > 0.5):
            log(logging.WARNING, "state", "ArucoHumanEstimator: no valid robot "
                "pose at t=%.3f s; no measurement", t)
            return m[:], gray, estimate
        k = int(round(t * camera.rate_hz))  # the frame's index
        if frame_loss.faulty(t, k):
            # A lost frame: nothing rendered, a blank image to the detector.
            log(logging.WARNING, "frame_loss", "ArucoHumanEstimator: frame "
                "lost at t=%.3f s (injected); a blank frame", t)
            gray = np.zeros((camera.height, camera.width), np.uint8)
        else:
            gray = frame()
        found = pipeline.detect(gray, region)
        lost = marker_loss.faulty_subset(t, k, found)
        if lost:
            log(logging.WARNING, "marker_loss", "ArucoHumanEstimator: markers "
                "%s lost at t=%.3f s (injected)", sorted(lost), t)
            found = {i: c for i, c in found.items() if i not in lost}
        estimate = pipeline.estimate_from_detections(found, camera_in_world(state, X_BS))
    except (cv2.error, np.linalg.LinAlgError, ValueError) as e:
        log(logging.WARNING, "error", "ArucoHumanEstimator: frame at t=%.3f s "
            "failed (%s); no measurement", t, e)
        estimate = None
    if estimate is None:
        log(logging.DEBUG, "none", "ArucoHumanEstimator: no marker measurement "
            "at t=%.3f s", t)
    else:
        m[0:3] = estimate.p_WHt
        m.psi = estimate.psi
        m.valid = 1.0
        m.n_markers = estimate.n_markers
        m.sigma_position = estimate.sigma_position
        m.sigma_yaw = estimate.sigma_yaw
        if estimate.alternative is not None:
            m.alt_valid = 1.0
            m[-4:] = estimate.alternative
    return m[:], gray, estimate
