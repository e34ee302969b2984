"""Benchmark: time per camera frame of render + detect + estimate (Sec. IV-B).

    handover bench perception [--frames 60] [--width 640] ...

Builds the robot (its onboard camera) and the person in one SceneGraph with
the real RenderEngineVtk, poses the person at a sweep of distances (1-4 m)
and relative yaws (±60°) in front of the hovering robot, and times, per
frame:
- render: the RgbdSensor's colour image (a fresh render: the pose changes);
- detect: RGBA -> gray, cv2.aruco detection, corner refinement;
- estimate: IPPE_SQUARE per marker and the joint trunk fit;
- total: the three.
Also the render's CPU time (all of the process's threads: Mesa's llvmpipe
rasterizes on `LP_NUM_THREADS` threads, by default one per core), and what
the camera at `rate_hz` then costs per simulated second (core-seconds): the
floor a run's real-time factor cannot beat on a machine of that many cores.
`--scene empty` renders the same camera with no geometry (the per-pixel
cost of a frame), `--scene markers` only the markers.
Prints median and p95 of each (ms), and a last line of JSON with the same.
The numbers depend on the machine and its load; this is not a test.
"""

import argparse
import json
import os
import sys
import time

import numpy as np
from pydrake.geometry import Role, SceneGraph
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.framework import DiagramBuilder

from handover import cli
from handover.perception.camera import AddRobotCamera, CameraConfig, CropConfig
from handover.perception.marker_fit import (ArucoEstimatorConfig, MarkerTrunkEstimator,
                                            rgba_to_gray)
from handover.robot.model import hover_state
from handover.human.body import HumanModelConfig
from handover.human.visual import AddHumanVisual
from handover.robot.config import AddGtmrVisual, load_robot
from handover.rotations import wrap_angle


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--frames", type=cli.int_at_least(1), default=60,
                        help="frames to time")
    parser.add_argument("--width", type=cli.int_at_least(16), default=CameraConfig.width)
    parser.add_argument("--height", type=cli.int_at_least(16), default=CameraConfig.height)
    parser.add_argument("--fov_y_deg", type=float, default=CameraConfig.fov_y_deg)
    parser.add_argument("--robot", default="quadrotor")
    parser.add_argument("--corner_refinement", default=ArucoEstimatorConfig.corner_refinement)
    parser.add_argument("--supersample", type=cli.int_at_least(1),
                        default=CameraConfig.supersample)
    parser.add_argument("--scene", choices=SCENES, default="full",
                        help="what the camera sees: full (robot and person), markers, empty")


SCENES = ("full", "markers", "empty")


def _keep_only(scene_graph, context, keep):
    """Removes the perception role of every geometry for which keep(name) is false."""
    inspector = scene_graph.model_inspector()
    sg_context = scene_graph.GetMyMutableContextFromRoot(context)
    for gid in inspector.GetAllGeometryIds():
        if inspector.GetPerceptionProperties(gid) is None or keep(inspector.GetName(gid)):
            continue
        source = next(s for s in inspector.GetAllSourceIds() if inspector.BelongsToSource(gid, s))
        scene_graph.RemoveRole(sg_context, source, gid, Role.kPerception)


def run(*, frames: int, camera: CameraConfig, robot_name: str = "quadrotor",
        config: ArucoEstimatorConfig | None = None, scene: str = "full") -> dict:
    """Times `frames` frames; returns {stage: [seconds per frame]} and accuracy."""
    if scene not in SCENES:
        raise ValueError(f"scene = {scene!r} is invalid: expected one of {SCENES}")
    robot = load_robot(robot_name)
    params = robot.params()
    human = HumanModelConfig()
    builder = DiagramBuilder()
    scene_graph = builder.AddSystem(SceneGraph())
    robot_pose = AddGtmrVisual(builder, scene_graph, robot)
    visual = AddHumanVisual(builder, scene_graph, human)
    onboard = AddRobotCamera(builder, scene_graph, params, camera)
    builder.ExportInput(robot_pose.get_input_port(), "robot_pose")
    builder.ExportInput(visual.state_input, "human_state")
    builder.ExportInput(visual.hand_target_input, "hand_target")
    diagram = builder.Build()
    context = diagram.CreateDefaultContext()
    if scene != "full":
        _keep_only(scene_graph, context, lambda name: scene == "markers" and "marker" in name)
    sensor_context = onboard.color_image.get_system().GetMyContextFromRoot(context)
    pipeline = MarkerTrunkEstimator(human, camera, config)

    # Level hover, yaw 0: X_WB is a pure translation.
    x_r = hover_state(params, p_WB=(0.0, 0.0, 1.6), yaw=0.0)
    diagram.GetInputPort("robot_pose").FixValue(context, np.concatenate([x_r[3:7], x_r[0:3]]))
    diagram.GetInputPort("hand_target").FixValue(context, np.zeros(4))
    X_WS = RigidTransform(RotationMatrix(), x_r[0:3]) @ onboard.X_BS
    rng = np.random.default_rng(0)
    times = {"render": [], "render_cpu": [], "detect": [], "estimate": [], "total": []}
    errors = {"position_m": [], "yaw_rad": [], "valid": []}
    for k in range(frames + 1):
        distance = rng.uniform(1.0, 4.0)
        yaw = np.radians(rng.uniform(-60.0, 60.0))
        p_WS = X_WS.translation()
        x_h = np.array([p_WS[0] + distance, p_WS[1] + rng.uniform(-0.2, 0.2),
                        p_WS[2] + 0.2, wrap_angle(np.pi + yaw)])
        diagram.GetInputPort("human_state").FixValue(context, x_h)
        t0, c0 = time.perf_counter(), time.process_time()
        image = onboard.color_image.Eval(sensor_context)
        t1, c1 = time.perf_counter(), time.process_time()
        gray = rgba_to_gray(image)
        found = pipeline.detect(gray)
        t2 = time.perf_counter()
        estimate = pipeline.estimate_from_detections(found, X_WS)
        t3 = time.perf_counter()
        if k == 0:
            continue  # the first render builds the VTK pipeline
        for name, dt in (("render", t1 - t0), ("render_cpu", c1 - c0), ("detect", t2 - t1),
                         ("estimate", t3 - t2), ("total", t3 - t0)):
            times[name].append(dt)
        errors["valid"].append(estimate is not None)
        if estimate is not None:
            errors["position_m"].append(float(np.linalg.norm(estimate.p_WHt - x_h[:3])))
            errors["yaw_rad"].append(abs(float(wrap_angle(estimate.psi - x_h[3]))))
    return dict(times=times, errors=errors)


def main(args) -> int:
    # Drake's full-frame RgbdSensor (AddRobotCamera): no crop.
    camera = CameraConfig(width=args.width, height=args.height, fov_y_deg=args.fov_y_deg,
                          supersample=args.supersample, crop=CropConfig(enabled=False))
    config = ArucoEstimatorConfig(corner_refinement=args.corner_refinement)
    result = run(frames=args.frames, camera=camera, robot_name=args.robot, config=config,
                 scene=args.scene)
    summary = {"resolution": [args.width, args.height], "fov_y_deg": args.fov_y_deg,
               "supersample": args.supersample, "scene": args.scene,
               "frames": args.frames, "corner_refinement": args.corner_refinement}
    print(f"perception benchmark: {args.frames} frames at {args.width}x{args.height}, "
          f"fov_y {args.fov_y_deg}°, supersample {args.supersample}, scene {args.scene}, "
          "person at 1-4 m, yaw ±60°")
    for name, values in result["times"].items():
        ms = 1000.0 * np.array(values)
        median, p95 = float(np.median(ms)), float(np.percentile(ms, 95))
        summary[f"{name}_ms_median"] = round(median, 2)
        summary[f"{name}_ms_p95"] = round(p95, 2)
        print(f"  {name:10s} median {median:7.2f} ms   p95 {p95:7.2f} ms")
    cpu = float(np.median(result["times"]["render_cpu"]))
    summary["camera_core_s_per_sim_s"] = round(cpu * camera.rate_hz, 3)
    print(f"  the camera at {camera.rate_hz:g} Hz renders for "
          f"{summary['camera_core_s_per_sim_s']:.2f} core-s per simulated second "
          f"({os.cpu_count()} cores here)")
    e = result["errors"]
    summary["valid_fraction"] = float(np.mean(e["valid"]))
    if e["position_m"]:
        summary["position_error_cm_median"] = round(100 * float(np.median(e["position_m"])), 2)
        summary["yaw_error_deg_median"] = round(float(np.degrees(np.median(e["yaw_rad"]))), 2)
    print(f"  measurements: {100 * summary['valid_fraction']:.0f}% of frames")
    print(json.dumps(summary))
    return 0


if __name__ == "__main__":
    from handover.cli import limit_blas_threads

    limit_blas_threads()
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_arguments(parser)
    sys.exit(main(parser.parse_args()))
