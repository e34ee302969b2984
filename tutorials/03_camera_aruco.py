# ---
# jupyter:
#   jupytext:
#     formats: py:percent
# ---

# %% [markdown]
# # 3. The onboard camera and ArUco: see the person, estimate the trunk
#
# The robot knows where the person is only through its front camera
# (Sec. II-B, IV-B): the person wears ArUco markers (chest, back, both sides
# of the head), the camera renders the scene, OpenCV's ArUco detector finds
# the markers, and a fit of the trunk pose [p_Ht, ψ] (eq. 4; the trunk is
# upright) to all visible markers' corners gives one measurement per frame.
# That measurement feeds the human filter whose x_h, u_h the NMPC uses in its
# model (5) and in the field-of-view constraints (19), (23h)–(23i).
#
# This tutorial builds only the scene — no controller: the robot's geometry
# with its camera (Drake's `RgbdSensor`, the real `RenderEngineVtk`), the
# person's geometry, and the `ArucoHumanEstimator` — poses both by fixed
# input values, renders one frame, runs the real detector, and compares the
# estimated trunk pose with the truth. It saves the frame with the markers
# drawn, like the paper's Fig. 3.

# %%
import os
from pathlib import Path

import cv2
import numpy as np
from pydrake.geometry import SceneGraph
from pydrake.systems.framework import DiagramBuilder

from handover.apps import figures
from handover.perception.aruco import ArucoHumanEstimator
from handover.perception.camera import AddRobotCamera, CameraConfig, camera_matrix, fov_angles
from handover.perception.marker_fit import rgba_to_gray
from handover.robot.model import hover_state
from handover.perception.human_filter import HumanMeasurement
from handover.human.body import HumanModelConfig
from handover.human.visual import AddHumanVisual
from handover.robot.config import AddGtmrVisual, load_robot
from handover.rotations import wrap_angle, yaw_rotation
from handover.utils import models_dir

SHORT = os.environ.get("HANDOVER_TUTORIAL_SHORT") == "1"
OUT = Path(os.environ.get("HANDOVER_TUTORIAL_OUT", models_dir().parent / "out" / "tutorials"))
OUT = OUT / "03_camera_aruco"
OUT.mkdir(parents=True, exist_ok=True)
np.set_printoptions(precision=4, suppress=True)

# %% [markdown]
# ## The camera
#
# A pinhole camera in the robot's `camera` frame S (z_S the optical axis
# along x_B; x right, y down, OpenCV's convention, so ArUco poses need no
# flip). `fov_angles` gives α_h, α_v of *this* camera: the NMPC's FoV
# constraint (19) calls the same function, so the constraint and the image
# agree by construction.

# %%
camera_config = CameraConfig()  # 640 x 480, 45° vertical, 60 Hz
alpha_h, alpha_v = fov_angles(camera_config)
print(f"{camera_config.width}x{camera_config.height}, α_h = {np.degrees(alpha_h):.1f}°, "
      f"α_v = {np.degrees(alpha_v):.1f}°")
print("K =\n", camera_matrix(camera_config))

# %% [markdown]
# ## The scene
#
# One SceneGraph holds both bodies. `AddGtmrVisual` registers the robot's
# SDF geometry and returns a pose system (input: [q_WB, p_WB]);
# `AddHumanVisual` registers the person, posed from x_h = [p_Ht, ψ]
# (and a hand target; all zeros lets the arms hang). `AddRobotCamera`
# mounts an RgbdSensor on the robot body at X_BS from the SDF.
# We export the poses as diagram inputs so we can place things by hand.

# %%
robot = load_robot("quadrotor")
params = robot.params()
human = HumanModelConfig()
builder = DiagramBuilder()
scene_graph = builder.AddNamedSystem("scene_graph", SceneGraph())
robot_pose = AddGtmrVisual(builder, scene_graph, robot)
human_visual = AddHumanVisual(builder, scene_graph, human)
camera = AddRobotCamera(builder, scene_graph, params, camera_config)
estimator = builder.AddNamedSystem("aruco_estimator",
                                   ArucoHumanEstimator(params, camera_config, human))
builder.Connect(camera.color_image, estimator.get_color_image_input_port())
builder.ExportInput(robot_pose.get_input_port(), "robot_pose")
builder.ExportInput(human_visual.state_input, "human_state")
builder.ExportInput(human_visual.hand_target_input, "hand_target")
builder.ExportInput(estimator.get_robot_state_input_port(), "robot_state_estimate")
diagram = builder.Build()
context = diagram.CreateDefaultContext()


def place(x_r, x_h):
    """Poses the robot (state x_r) and the person (x_h); the estimator is told
    the true robot state (in the closed loop it gets the robot's estimate)."""
    diagram.GetInputPort("robot_pose").FixValue(context, np.concatenate([x_r[3:7], x_r[0:3]]))
    diagram.GetInputPort("human_state").FixValue(context, x_h)
    diagram.GetInputPort("hand_target").FixValue(context, np.zeros(4))
    diagram.GetInputPort("robot_state_estimate").FixValue(context, x_r)


def person_in_front(x_r, distance, turned_deg, lateral=0.0):
    """x_h of a person `distance` m ahead of the camera, turned by `turned_deg`
    from facing it, shoulders 0.2 m above the camera (chest marker level)."""
    yaw_B = 2.0 * np.arctan2(x_r[6], x_r[3])
    R_WB = yaw_rotation(yaw_B)
    p_WS = x_r[0:3] + R_WB @ params.p_BS
    p = p_WS + R_WB @ [distance, lateral, 0.0]
    p[2] = p_WS[2] + 0.2
    return np.array([*p, wrap_angle(yaw_B + np.pi + np.radians(turned_deg))])


# %% [markdown]
# ## Render one frame, detect, estimate
#
# The robot hovers at 1.2 m heading 20°; the person stands 2 m ahead, turned
# 35° so the camera sees the chest *and* a head marker. Evaluating the
# sensor's `color_image` port renders with VTK.
#
# The estimator's pipeline, step by step (`marker_fit.MarkerTrunkEstimator`, reachable
# as `estimator.pipeline`): `detect` (cv2.aruco + an edge-based corner
# refinement), then `estimate_from_detections` — per marker the two IPPE
# planar poses, then a Gauss–Newton fit of the four trunk coordinates to all
# corners (reprojection error), with σ's from the fit's covariance.

# %%
x_r = hover_state(params, p_WB=(0.0, 0.0, 1.2), yaw=np.radians(20.0))
x_h_true = person_in_front(x_r, 2.0, 35.0, lateral=0.15)
place(x_r, x_h_true)
image = camera.color_image.Eval(camera.sensor.GetMyContextFromRoot(context))
gray = rgba_to_gray(image)
pipeline = estimator.pipeline
found = pipeline.detect(gray)
print("markers found (id: corners in px):")
for marker_id, corners in found.items():
    print(f"  {marker_id}: {corners.round(1).tolist()}")
estimate = pipeline.estimate_from_detections(found, estimator.X_WS(x_r))
assert estimate is not None, "no trunk estimate from this frame"
e_p = np.linalg.norm(estimate.p_WHt - x_h_true[:3])
e_psi = np.degrees(wrap_angle(estimate.psi - x_h_true[3]))
print(f"true     p_Ht = {x_h_true[:3]}, ψ = {np.degrees(x_h_true[3]):.2f}°")
print(f"estimate p_Ht = {estimate.p_WHt}, ψ = {np.degrees(estimate.psi):.2f}°  "
      f"({estimate.n_markers} markers, reprojection RMS {estimate.rms_px:.2f} px)")
print(f"error: {100 * e_p:.1f} cm (σ {100 * estimate.sigma_position:.1f} cm), "
      f"{e_psi:+.2f}° (σ {np.degrees(estimate.sigma_yaw):.2f}°)")

# %% [markdown]
# ## The same through the system
#
# In a Diagram the `ArucoHumanEstimator` does exactly this in a periodic
# discrete update at the camera's 60 Hz and holds a `HumanMeasurement`
# (p_WHt, ψ, valid, n_markers, time, σ's, a runner-up "mirror" fit the
# filter may prefer). One update, evaluated by hand:

# %%
estimator_context = estimator.GetMyContextFromRoot(context)
values = estimator.EvalUniquePeriodicDiscreteUpdate(estimator_context)
m = HumanMeasurement(values.get_vector(0).CopyToVector())
print(f"measurement: valid {m.valid:.0f}, p = {np.array(m[0:3])}, ψ = {np.degrees(m.psi):.2f}°,"
      f" markers {m.n_markers:.0f}")
np.testing.assert_allclose(np.array(m[0:3]), estimate.p_WHt, atol=1e-9)

# %% [markdown]
# ## Save the frame with the markers drawn (Fig. 3)

# %%
rgb = np.ascontiguousarray(np.asarray(image.data)[:, :, :3])
ids = np.array(list(found), dtype=np.int32).reshape(-1, 1)
cv2.aruco.drawDetectedMarkers(rgb, [found[i].reshape(1, 4, 2).astype(np.float32)
                                    for i in ids[:, 0]], ids)
path = figures.fig3_camera(rgb, OUT / "camera_frame.png",
                           f"onboard camera: {len(found)} markers, error {100 * e_p:.1f} cm, "
                           f"{e_psi:+.1f}°")
print("wrote", path)

# %% [markdown]
# ## Accuracy against distance
#
# Markers shrink with distance (a 14 cm marker is ~19 px wide at 3 m), so
# the estimate degrades — Fig. 5 of the paper shows the same: noisy far
# away, good close up. A small sweep (skipped in short mode):

# %%
distances = (1.3, 2.0) if SHORT else (1.0, 1.5, 2.0, 3.0, 4.0)
print(" d [m]  markers  position error [cm]  yaw error [deg]")
for d in distances:
    x_h = person_in_front(x_r, d, 35.0, lateral=0.15)
    place(x_r, x_h)
    frame = camera.color_image.Eval(camera.sensor.GetMyContextFromRoot(context))
    est = pipeline.estimate(rgba_to_gray(frame), estimator.X_WS(x_r))
    if est is None:
        print(f" {d:4.1f}   none")
        continue
    print(f" {d:4.1f}   {est.n_markers:5d}   {100 * np.linalg.norm(est.p_WHt - x_h[:3]):12.1f}"
          f"   {np.degrees(wrap_angle(est.psi - x_h[3])):+14.2f}")
