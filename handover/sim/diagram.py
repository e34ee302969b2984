"""`MakeHandoverDiagram`: every system of the handover wired as the paper's Fig. 2.

```
 human_input ──> human (HumanWalker) ──x_h true──────────────────────────┐
                   │                                                     │
                   └──> human geometry ──> scene_graph <── robot geometry, object
                                               │                  ▲
                                    camera (RgbdSensor on the body)       │
                                               │ image            │
                              aruco_estimator ──> human_filter ──(x_h, u_h est.)
                                                                  │
 gtmr (x_r) ──> robot_sensors ──> robot_estimator ──(x_r est.)     │
   ▲  ▲                                                           │
   │  └── transfer (the person takes the object: object wrench)    │
   │ u_r = γ̇           planner (y_m ref in F_Ht) ──> nmpc <───────┘
   └──────────────────────────────────────────────────── nmpc
                       supervisor: SEARCH → APPROACH → REACH → WAIT → TRANSFER → RETREAT
```

The subsystem names `gtmr`, `human`, `camera`, `aruco_estimator`,
`human_filter`, `robot_sensors`, `robot_estimator`, `planner`, `supervisor`
and `nmpc` are an interface: scripts and tests find the systems by them.
"""

import dataclasses
import logging
import math
from typing import NamedTuple

import numpy as np
from pydrake.geometry import Meshcat, MeshcatVisualizer, MeshcatVisualizerParams, Role, SceneGraph
from pydrake.systems.framework import Diagram, DiagramBuilder
from pydrake.systems.primitives import ConstantVectorSource

from handover.config import validate_tree
from handover.perception.aruco import ArucoHumanEstimator
from handover.perception.camera import (AddRobotCamera, EnsureRenderer, UseCheaperPerception,
                                        camera_mount, find_body_frame_id,
                                        fov_angles, renderer_type)
from handover.perception.pipeline import PerceptionPipeline
from handover.perception.roi_camera import RoiCamera
from handover.robot.model import GtmrParams, hover_state
from handover.robot.plant import GtmrPlant
from handover.perception.human_filter import HumanFilter, HumanFilterStatus
from handover.human.arm import receiving_arm
from handover.human.body import chest_marker_view
from handover.human.visual import AddHumanVisual
from handover.human.walker import HumanWalker
from handover.human.script import ScriptedHumanInput
from handover.human.live_input import LiveHumanInput
from handover.sim.overlays import AddReplayOverlays
from handover.sim.metrics import RunConstants
from handover.control.nmpc import Nmpc
from handover.task.planner import Planner
from handover.sim.recorder import AddRecorder, Recorder
from handover.robot.estimator import AddRobotStateEstimation, select_estimate
from handover.robot.config import AddGtmrVisual
from handover.frames import trunk_to_world
from handover.sim.scenarios import Scenario, replay_periods_off_the_grid
from handover.task.supervisor import PhaseSupervisor
from handover.human.transfer import AddObjectVisual, ObjectTransfer

logger = logging.getLogger(__name__)

#: The named subsystems of the default Diagram; with `camera.pipeline: none`
#: (or the full-frame camera), "camera" and "aruco_estimator" in place of
#: "perception" (a `PerceptionPipeline`).
SUBSYSTEM_NAMES = ("gtmr", "human", "perception", "human_filter", "robot_sensors",
                   "robot_estimator", "planner", "supervisor", "nmpc")


class HandoverDiagram(NamedTuple):
    """What `MakeHandoverDiagram` built."""

    diagram: Diagram
    scenario: Scenario
    params: GtmrParams
    side: str  # the receiving arm
    x_r0: np.ndarray  # the robot's initial state
    x_h0: np.ndarray  # the person's initial state
    recorder: Recorder
    constants: RunConstants  # to read the log with (metrics.py)
    camera_engine: str | None  # the camera's render engine; None: the pipeline's
    meshcat_visualizer: MeshcatVisualizer | None

    def system(self, name: str):
        """The subsystem named `name` (see SUBSYSTEM_NAMES)."""
        return self.diagram.GetSubsystemByName(name)

    @property
    def render_engine(self) -> str:
        """The render engine of the camera's frames, e.g. "RenderEngineVtk";
        "none" when nothing is rendered (the true person). A worker's is known
        once it has started (this waits for it)."""
        if self.camera_engine is not None:
            return self.camera_engine
        return self.perception().render_engine

    def perception(self):
        """The `PerceptionPipeline` ("perception"), or None: the camera and
        the `ArucoHumanEstimator` ("camera", "aruco_estimator") measure."""
        return (self.system("perception") if self.diagram.HasSubsystemNamed("perception")
                else None)

    def _with_workers(self) -> list:
        """The systems that may compute in a worker process: the
        `PerceptionPipeline` (`camera.pipeline: worker`) and the `Nmpc`
        (`nmpc.solver_process: worker`)."""
        return [s for s in (self.perception(), self.system("nmpc")) if s is not None]

    def start_workers(self) -> None:
        """Starts the worker processes, if any, and waits until they are
        ready (a run's timing then leaves their start-up out)."""
        for system in self._with_workers():
            system.start()

    def worker_cpu_seconds(self) -> float:
        """The worker processes' CPU time so far [s], as they last reported."""
        return sum(system.cpu_seconds() for system in self._with_workers())

    def close(self) -> None:
        """Stops the worker processes, if any (they also stop at exit)."""
        for system in self._with_workers():
            system.close()


def robot_initial_state(params: GtmrParams, x_h0: np.ndarray,
                        p_HtB0: np.ndarray) -> np.ndarray:
    """A level hover at p_HtB0 from the person, the camera (x_B) facing the trunk."""
    p_WB = trunk_to_world(x_h0, p_HtB0)
    yaw = math.atan2(x_h0[1] - p_WB[1], x_h0[0] - p_WB[0])
    return hover_state(params, p_WB=p_WB, yaw=yaw)


def run_constants(scenario: Scenario) -> RunConstants:
    """The constants a run's log is read with (`sim.metrics`), from its
    scenario alone: the robot, the camera's FoV, the receiving arm, the guard
    and the ergonomics (the same the Diagram's systems get)."""
    nmpc_config = scenario.nmpc_config()
    alpha_h, alpha_v = fov_angles(scenario.camera)
    return RunConstants(params=scenario.robot.resolved().params(), alpha_h=alpha_h,
                        alpha_v=alpha_v,
                        receiving=receiving_arm(scenario.human.body, scenario.receiving_side()),
                        guard_distance=nmpc_config.guard_distance,
                        ergonomics=nmpc_config.ergonomics,
                        guard_margin=nmpc_config.guard_margin,
                        handover_margin=nmpc_config.handover_margin,
                        fov_margin=nmpc_config.fov_margin)


def MakeHandoverDiagram(scenario: Scenario, meshcat: Meshcat | None = None
                        ) -> HandoverDiagram:
    """Builds the whole handover for `scenario`.

    Args:
        scenario: a validated scenario (`LoadScenario`).
        meshcat: where to draw; None: no visualization (the run is faster).
            Needed for `human_input: live`.

    Returns:
        A `HandoverDiagram`; set the initial states with `SetInitialStates`.
    """
    validate_tree(scenario)
    if scenario.human_input == "live" and meshcat is None:
        raise ValueError("human_input = 'live' needs a Meshcat to read the controls from")
    builder = DiagramBuilder()
    scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
    robot = scenario.robot.resolved()
    constants = run_constants(scenario)
    params = constants.params
    n = params.n
    body = scenario.human.body
    # The arm that takes the object, once for every system that needs it.
    receiving = constants.receiving
    side = receiving.side
    nmpc_config = scenario.nmpc_config()
    if scenario.nmpc.solver_process == "auto":
        work = ("the solves one period ahead" if nmpc_config.compute_ahead
                else "the RTI's preparation")
        logger.info("NMPC: %s (nmpc.solver_process: auto)",
                    f"the true person leaves a core free: {work} in a worker"
                    if nmpc_config.solver_process == "worker" else "solving in this process")
    alpha_h, alpha_v = constants.alpha_h, constants.alpha_v

    # The robot and its geometry.
    gtmr = builder.AddNamedSystem("gtmr", GtmrPlant(params))
    robot_pose = AddGtmrVisual(builder, scene_graph, robot)
    builder.Connect(gtmr.GetOutputPort("pose"), robot_pose.get_input_port())

    # The person, their input and geometry.
    x_h0 = scenario.human_motion.initial_state(body.shoulder_height_m())
    human = builder.AddNamedSystem("human", HumanWalker(x_h0))
    if scenario.human_input == "scripted":
        human_input = builder.AddNamedSystem(
            "human_input", ScriptedHumanInput(scenario.human_motion, x_h0[2]))
    else:
        human_input = builder.AddNamedSystem("human_input", LiveHumanInput(meshcat))
        builder.Connect(human.GetOutputPort("state"), human_input.GetInputPort("state"))
    builder.Connect(human_input.GetOutputPort("u_h"), human.GetInputPort("u_h"))
    human_visual = AddHumanVisual(builder, scene_graph, scenario.human)
    builder.Connect(human.GetOutputPort("state"), human_visual.state_input)

    # The world's side of the transfer: the object and the person's hand.
    transfer = builder.AddNamedSystem(
        "transfer", ObjectTransfer(scenario.transfer, params, receiving))
    builder.Connect(gtmr.GetOutputPort("state"), transfer.GetInputPort("robot_state"))
    builder.Connect(human.GetOutputPort("state"), transfer.GetInputPort("human_state"))
    builder.Connect(transfer.GetOutputPort("grasped"), gtmr.GetInputPort("object_grasped"))
    builder.Connect(transfer.GetOutputPort("hand_target"), human_visual.hand_target_input)
    AddObjectVisual(builder, scene_graph, transfer.GetOutputPort("object_pose"))
    if scenario.human_input == "scripted" and scenario.human_motion.after_grasp:
        builder.Connect(transfer.GetOutputPort("grasp_time"),
                        human_input.get_grasp_time_input_port())

    # The robot knows itself through its sensors (IV-B).
    est = scenario.estimation
    robot_est = AddRobotStateEstimation(
        builder, gtmr.GetOutputPort("state"), params,
        sensors_config=dataclasses.replace(est.robot_sensors,
                                           random_seed=scenario.random_seed),
        estimator_config=est.robot_estimator, source=est.robot, prefix="robot")
    x_r = robot_est["x_r"]

    # ... and the person through its camera (II-B, IV-B).
    measuring = est.human == "estimated"  # on the true person, frames for nothing
    camera_frame = find_body_frame_id(scene_graph, "robot_geometry")
    pipeline = None
    if scenario.camera.crop.enabled:
        UseCheaperPerception(scene_graph, scenario.camera, camera_frame,
                             camera_mount(params))
    if scenario.camera.crop.enabled and scenario.camera.pipeline != "none":
        # The camera and the estimator as one system, each frame measured
        # from its request (in this process or a worker).
        pipeline = builder.AddNamedSystem("perception", PerceptionPipeline(
            params, scenario.camera, scenario.human, scene_graph, camera_frame,
            enabled=measuring, seed=scenario.random_seed))
        builder.Connect(scene_graph.get_query_output_port(),
                        pipeline.GetInputPort("geometry_query"))
        measurement = pipeline.get_measurement_output_port()
    else:
        if scenario.camera.crop.enabled:  # only the markers' region of each frame
            EnsureRenderer(scene_graph, kind=scenario.camera.renderer)
            camera = builder.AddNamedSystem("camera", RoiCamera(
                params, scenario.camera, scenario.human, camera_frame,
                engine=renderer_type(scene_graph)))
            builder.Connect(scene_graph.get_query_output_port(),
                            camera.GetInputPort("geometry_query"))
            camera_image = camera.color_image_output_port()
        else:  # Drake's RgbdSensor, the reference
            camera_image = AddRobotCamera(builder, scene_graph, params, scenario.camera,
                                          name="camera").color_image
        aruco = builder.AddNamedSystem(
            "aruco_estimator", ArucoHumanEstimator(
                params, scenario.camera, scenario.human, enabled=measuring,
                seed=scenario.random_seed))
        builder.Connect(camera_image, aruco.get_color_image_input_port())
        builder.Connect(robot_est["estimator"].get_state_output_port(),
                        aruco.get_robot_state_input_port())
        measurement = aruco.get_measurement_output_port()
        engine = renderer_type(scene_graph)
    human_filter = builder.AddNamedSystem("human_filter", HumanFilter(est.human_filter))
    builder.Connect(measurement, human_filter.get_measurement_input_port())
    x_h = select_estimate(est.human, ground_truth=human.GetOutputPort("state"),
                          estimated=human_filter.get_x_h_output_port())
    u_h = select_estimate(est.human, ground_truth=human.GetOutputPort("velocity"),
                          estimated=human_filter.get_u_h_output_port())
    if est.human == "ground_truth":
        seen = np.zeros(len(HumanFilterStatus._fields))
        seen[0] = 1.0  # initialized, seen now: the truth is always known
        status = builder.AddNamedSystem("human_always_seen",
                                        ConstantVectorSource(seen)).get_output_port()
    else:
        status = human_filter.get_status_output_port()
    crop_inputs = [("x_r", robot_est["estimator"].get_state_output_port()),
                   ("x_h", human_filter.get_x_h_output_port()),
                   ("human_status", human_filter.get_status_output_port())]
    if pipeline is not None:
        for name, port in crop_inputs:
            builder.Connect(port, pipeline.GetInputPort(name))
    elif scenario.camera.crop.enabled:
        for name, port in crop_inputs:
            builder.Connect(port, camera.GetInputPort(name))
        builder.Connect(camera.get_region_output_port(), aruco.GetInputPort("region"))

    # The task: phases, the motion reference, the controller.
    supervisor = builder.AddNamedSystem("supervisor", PhaseSupervisor(
        scenario.supervisor, scenario.planner, params, receiving,
        period=nmpc_config.control_period))
    for name, port in [("x_r", x_r), ("x_h", x_h), ("u_h", u_h),
                       ("human_filter_status", status),
                       ("grasped", transfer.GetOutputPort("grasped"))]:
        builder.Connect(port, supervisor.GetInputPort(name))
    planner = builder.AddNamedSystem("planner", Planner(
        scenario.planner, n_rotors=n, horizon_steps=nmpc_config.horizon_steps,
        horizon_time=nmpc_config.horizon_time, period=nmpc_config.control_period))
    for name, port in [("x_r", x_r), ("x_h", x_h), ("u_h", u_h),
                       ("phase", supervisor.GetOutputPort("phase"))]:
        builder.Connect(port, planner.GetInputPort(name))
    # The NMPC worker's spin takes a core: none is free beside the perception worker.
    perception_worker = (pipeline is not None and pipeline.enabled
                         and pipeline.measurer_kind == "worker")
    nmpc = builder.AddNamedSystem("nmpc", Nmpc(
        params, nmpc_config, alpha_h=alpha_h, alpha_v=alpha_v, side=side,
        seed=scenario.random_seed, marker_view=chest_marker_view(scenario.human),
        worker_spin_s=0.0 if perception_worker else None))
    if scenario.predict_human_motion:
        nmpc_u_h = u_h
    else:  # the paper's orange run of Fig. 4: no prediction of the person
        nmpc_u_h = builder.AddNamedSystem(
            "no_prediction", ConstantVectorSource(np.zeros(4))).get_output_port()
    for name, port in [("x_r", x_r), ("x_h", x_h), ("u_h", nmpc_u_h),
                       ("reference", planner.GetOutputPort("reference")),
                       ("phase", supervisor.GetOutputPort("phase"))]:
        builder.Connect(port, nmpc.GetInputPort(name))
    # The model drops the object's weight from (3c) once the person holds it
    # (the same signal the supervisor's TRANSFER -> RETREAT uses).
    builder.Connect(transfer.GetOutputPort("grasped"), nmpc.GetInputPort("object_grasped"))
    builder.Connect(status, nmpc.GetInputPort("human_status"))
    builder.Connect(nmpc.GetOutputPort("u_r"), gtmr.GetInputPort("u_r"))
    # The robot knows its command: the estimator carries γ forward by it
    # between rotor samples (γ̇ = u_r, eq. (2)), so the NMPC's x0 is not stale.
    builder.Connect(nmpc.GetOutputPort("u_r"), robot_est["estimator"].get_u_r_input_port())
    builder.Connect(supervisor.GetOutputPort("phase"), transfer.GetInputPort("phase"))

    # What the run keeps (log.npz).
    channels = {
        "x_r_true": gtmr.GetOutputPort("state"), "x_r_est": x_r,
        "x_h_true": human.GetOutputPort("state"), "u_h_true": human.GetOutputPort("velocity"),
        "x_h_est": x_h, "u_h_est": u_h,
        "u_r": nmpc.GetOutputPort("u_r"), "phase": supervisor.GetOutputPort("phase"),
        "object_pose": transfer.GetOutputPort("object_pose"),
        "grasped": transfer.GetOutputPort("grasped"),
        # What the filter received: reading the camera's measurement at a
        # camera tick would make the perception worker's frame due at once.
        "measurement": human_filter.get_received_measurement_output_port(),
        "nmpc_stats": nmpc.GetOutputPort("solve_stats"),
        "saturation": gtmr.GetOutputPort("rotor_saturation"),
        "reference": planner.GetOutputPort("reference"),
        "human_filter_status": status,
    }
    recorder = AddRecorder(builder, channels, period=0.01)

    visualizer = None
    if meshcat is not None:
        for name, period in replay_periods_off_the_grid(scenario):
            logger.warning("%s = %.6g s is not a power-of-two multiple of the camera's or the "
                           "NMPC's period: recording the replay adds time steps, and the run "
                           "differs from one without it", name, period)
        visualizer = MeshcatVisualizer.AddToBuilder(
            builder, scene_graph, meshcat, MeshcatVisualizerParams(
                role=Role.kIllustration,
                publish_period=scenario.visualization.publish_period))
        overlays = AddReplayOverlays(builder, meshcat, params, scenario.camera,
                                     nmpc_config.horizon_steps, nmpc_config.guard_distance,
                                     config=scenario.visualization.overlays)
        builder.Connect(planner.GetOutputPort("reference"),
                        overlays.get_reference_input_port())
        builder.Connect(nmpc.GetOutputPort("predicted_trajectory"),
                        overlays.get_predicted_trajectory_input_port())
        builder.Connect(gtmr.GetOutputPort("state"), overlays.get_x_r_input_port())
        builder.Connect(human.GetOutputPort("state"), overlays.get_x_h_input_port())

    diagram = builder.Build()
    diagram.set_name("handover")
    x_r0 = robot_initial_state(params, x_h0, scenario.start_p_HtB())
    if pipeline is None:
        logger.info("camera frames rendered by %s", engine)
    else:  # the worker says its engine when it has started
        engine = None if measuring else "none"
    return HandoverDiagram(diagram=diagram, scenario=scenario, params=params, side=side,
                           x_r0=x_r0, x_h0=x_h0, recorder=recorder,
                           constants=constants, camera_engine=engine,
                           meshcat_visualizer=visualizer)


def SetInitialStates(handover: HandoverDiagram, context) -> None:
    """Puts the robot and the person where the scenario starts them, and starts
    the robot's estimator at the robot's state."""
    gtmr = handover.system("gtmr")
    gtmr.GetMyMutableContextFromRoot(context).SetContinuousState(handover.x_r0)
    human = handover.system("human")
    human.GetMyMutableContextFromRoot(context).SetContinuousState(handover.x_h0)
    # The robot knows where it starts (it was on mocap before the run began);
    # the person it has still to find (the filter starts empty: SEARCH).
    estimator = handover.system("robot_estimator")
    estimator.SetInitialEstimate(estimator.GetMyMutableContextFromRoot(context),
                                 handover.x_r0, context.get_time())
