"""A camera that renders only the region of the frame that can hold the
markers (not in the paper): `RoiCamera`, beside Drake's `RgbdSensor`, which
stays the reference (`CameraConfig.crop.enabled: false`).

The renderer's cost grows with the pixels it renders, and the markers fill
a small part of the frame. From the robot's and the person's estimates at
the frame's time, `facing_marker_points` keeps the markers that face the
camera (a marker seen edge-on or from behind cannot be decoded), and
`marker_region` projects their corners into the image, widens the box by the person's position
uncertainty (`region_uncertainty`) and a margin, and adds the principal point (a camera's
principal point must lie inside its image); the box is rendered through a
`ColorRenderCamera` whose intrinsics are the full camera's shifted by the
box's corner, so its pixels are the full frame's pixels there. The frame
the estimator gets keeps the full size; outside the box it is the
renderer's background colour. When the person is not tracked (never seen,
or unmeasured for `max_unseen_s`) or the box would be most of the frame,
the full frame is rendered.

`marker_region` rounds the box's size up to multiples of the crop's
quantum, the render engine's unless configured (`camera.region_quantum`):
RenderEngineGl keeps a render target per size.
"""

import math

import numpy as np
from pydrake.common.value import AbstractValue, Value
from pydrake.geometry import (ClippingRange, ColorRenderCamera, FrameId, QueryObject,
                              RenderCameraCore, RenderEngineVtkParams)
from pydrake.math import RigidTransform
from pydrake.systems.framework import LeafSystem
from pydrake.systems.sensors import CameraInfo, ImageRgba8U

from handover.config import validate_tree
from handover.jit import all_finite, kernel
from handover.human.body import HumanModelConfig, marker_corners_Ht, marker_table
from handover.perception.camera import (RENDER_PIXEL_OFFSET, RENDERER_NAME, CameraConfig,
                                        camera_in_world, camera_mount, intrinsics,
                                        region_quantum, with_region_quantum)
from handover.perception.human_filter import HumanFilterStatus
from handover.perception.marker_fit import region_overlap
from handover.perception.render_geometry import NOTHING_IN_VIEW, UNBOUNDED
from handover.robot.model import Q_WB, GtmrParams, state_size

#: The background where nothing is rendered: the VTK engine's clear colour.
BACKGROUND_RGBA = np.append(np.round(255 * np.asarray(
    RenderEngineVtkParams().default_clear_color)), 255).astype(np.uint8)
_BACKGROUND_WORD = BACKGROUND_RGBA.view(np.uint32)[0]


def marker_points_Ht(human: HumanModelConfig) -> np.ndarray:
    """Every marker corner of the person's body in the trunk frame, (K, 3) [m]."""
    return np.concatenate([marker_corners_Ht(row) for row in marker_table(human)])


def marker_faces_Ht(human: HumanModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Every marker's corners (M, 4, 3) and normal z_M (M, 3) in the trunk frame."""
    rows = marker_table(human)
    return (np.stack([marker_corners_Ht(row) for row in rows]),
            np.stack([row.X_HtM.rotation().matrix()[:, 2] for row in rows]))


@kernel
def _facing_markers_into(x_h, p_WS, corners_Ht, normals_Ht, cos_limit, keep):
    """`facing_marker_points`'s test per marker into keep (M,): the cosine
    between the marker's normal and its centre's line of sight to p_WS at
    least cos_limit."""
    c, s = math.cos(x_h[3]), math.sin(x_h[3])
    ctr = np.empty(3)
    for m in range(corners_Ht.shape[0]):
        ctr[:] = 0.0
        for k in range(corners_Ht.shape[1]):
            for i in range(3):
                ctr[i] += corners_Ht[m, k, i]
        ctr /= corners_Ht.shape[1]
        # p_WC = p_WHt + R_z(ψ) ctr; the sight line p_WS − p_WC; n_W = R_z(ψ) n.
        d0 = p_WS[0] - (x_h[0] + c * ctr[0] - s * ctr[1])
        d1 = p_WS[1] - (x_h[1] + s * ctr[0] + c * ctr[1])
        d2 = p_WS[2] - (x_h[2] + ctr[2])
        n = normals_Ht[m]
        dot = (c * n[0] - s * n[1]) * d0 + (s * n[0] + c * n[1]) * d1 + n[2] * d2
        keep[m] = dot / max(math.sqrt(d0 * d0 + d1 * d1 + d2 * d2), 1e-9) >= cos_limit


@kernel
def _image_box_into(x_h, R_WS, p_WS, points_Ht, fx, fy, cx, cy, clip_near, box):
    """The image box of `points_Ht` (K, 3) of a person at x_h, seen by the
    camera at (R_WS, p_WS), into box = [u_min, u_max, v_min, v_max, z_min]
    (pixels, m); False when a point is not finite or not beyond clip_near."""
    c, s = math.cos(x_h[3]), math.sin(x_h[3])
    box[0], box[2], box[4] = np.inf, np.inf, np.inf
    box[1], box[3] = -np.inf, -np.inf
    for k in range(points_Ht.shape[0]):
        p = points_Ht[k]
        # p_S = R_WSᵀ (p_WHt + R_z(ψ) p − p_WS).
        w0 = x_h[0] + c * p[0] - s * p[1] - p_WS[0]
        w1 = x_h[1] + s * p[0] + c * p[1] - p_WS[1]
        w2 = x_h[2] + p[2] - p_WS[2]
        x = R_WS[0, 0] * w0 + R_WS[1, 0] * w1 + R_WS[2, 0] * w2
        y = R_WS[0, 1] * w0 + R_WS[1, 1] * w1 + R_WS[2, 1] * w2
        z = R_WS[0, 2] * w0 + R_WS[1, 2] * w1 + R_WS[2, 2] * w2
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)
                and z > clip_near):
            return False
        u, v = fx * x / z + cx, fy * y / z + cy
        box[0], box[1] = min(box[0], u), max(box[1], u)
        box[2], box[3] = min(box[2], v), max(box[3], v)
        box[4] = min(box[4], z)
    return True


def facing_marker_points(x_h: np.ndarray, p_WS: np.ndarray, corners_Ht: np.ndarray,
                         normals_Ht: np.ndarray, min_cos: float,
                         widen: float = 0.0) -> np.ndarray:
    """The corners (K, 3) in the trunk frame of the markers of a person at x_h
    that face a camera at p_WS: the cosine of the angle between a marker's
    normal and its line of sight to the camera at least `min_cos`, the angle
    limit first widened by `widen` (rad; an unmeasured person may have
    turned). (0, 3) when none does. (Compiled: `_facing_markers_into`; at
    60 Hz numpy's calls on these few points cost ~0.1 ms a frame.)"""
    limit = math.acos(float(np.clip(min_cos, -1.0, 1.0))) + widen
    if limit >= math.pi:
        return corners_Ht.reshape(-1, 3)
    keep = np.empty(len(corners_Ht), dtype=np.bool_)
    _facing_markers_into(np.asarray(x_h, dtype=float), np.asarray(p_WS, dtype=float),
                         np.ascontiguousarray(corners_Ht, dtype=float),
                         np.ascontiguousarray(normals_Ht, dtype=float), math.cos(limit), keep)
    return corners_Ht[keep].reshape(-1, 3)


def marker_region(camera: CameraConfig, X_WS: RigidTransform, x_h: np.ndarray,
                  points_Ht: np.ndarray, spread_m: float) -> tuple[int, int, int, int] | None:
    """The region (x0, y0, w, h) of the image (pixels) that holds `points_Ht`
    of a person at x_h, seen by the camera at X_WS, each point known to
    `spread_m`; None: render the full frame (no point, a point behind the
    camera, or a region of at least `crop.full_fraction` of the frame).

    The region holds the principal point, its size is a multiple of the
    crop's quantum (`camera.region_quantum`: `crop.quantum_px`, resolved
    for the engine by `with_region_quantum`), and it lies inside the
    image. (The projection
    compiled: `_image_box_into`.)
    """
    crop = camera.crop
    if len(points_Ht) == 0:
        return None
    fx, fy, cx, cy = intrinsics(camera)
    box = np.empty(5)
    if not _image_box_into(np.asarray(x_h, dtype=float), X_WS.rotation().matrix(),
                           X_WS.translation(), np.ascontiguousarray(points_Ht, dtype=float),
                           fx, fy, cx, cy, float(camera.clip_near), box):
        return None
    u_min, u_max, v_min, v_max, z_min = box.tolist()
    pad_u = crop.margin_px + fx * spread_m / z_min
    pad_v = crop.margin_px + fy * spread_m / z_min
    region = region_from_edges(camera, u_min - pad_u, u_max + pad_u, v_min - pad_v,
                               v_max + pad_v)
    if region is None or region[2] * region[3] >= (
            crop.full_fraction * camera.width * camera.height):
        return None
    return region


def region_from_edges(camera: CameraConfig, lo_u: float, hi_u: float, lo_v: float,
                      hi_v: float, cover: bool = False) -> tuple[int, int, int, int] | None:
    """The region (x0, y0, w, h) about the image box [lo_u, hi_u] x
    [lo_v, hi_v] (pixels; pixel i spans [i - 0.5, i + 0.5]) that holds the
    principal point's two pixels on each axis (a camera's principal point
    must lie inside its image), its size a multiple of the crop's quantum
    (`region_quantum`), inside the image; None if the box misses the image.

    The region is centred on the box, to the nearest pixel; it may then miss
    half a pixel at one end of the box, unless `cover`: every pixel the box
    touches is in the region (it grows by a quantum where needed)."""
    quantum = region_quantum(camera.crop)
    _, _, cx, cy = intrinsics(camera)
    lo_u, hi_u = min(lo_u, cx - 1.0), max(hi_u, cx + 1.0)
    lo_v, hi_v = min(lo_v, cy - 1.0), max(hi_v, cy + 1.0)
    region = []
    for lo, hi, size, c in ((lo_u, hi_u, camera.width, cx), (lo_v, hi_v, camera.height, cy)):
        lo, hi = max(lo, -0.5), min(hi, size - 0.5)
        if hi <= lo:
            return None
        must = ([math.floor(lo + 0.5), math.ceil(hi - 0.5)] if cover else [])
        must += [math.floor(c - 0.5), math.ceil(c + 0.5)]
        first, last = max(min(must), 0), min(max(must), size - 1)
        extent = min(quantum * math.ceil((hi - lo) / quantum), size)
        while True:
            start = min(max(int(round(0.5 * (lo + hi) - 0.5 * extent)), 0), size - extent)
            if (start <= first and last < start + extent) or extent == size:
                break
            extent = min(extent + quantum, size)
        region += [start, extent]
    x0, w, y0, h = region
    return x0, y0, w, h


def rendered_region(camera: CameraConfig, region, box) -> tuple[int, int, int, int] | None:
    """What a camera must render of `region` (x0, y0, w, h) for the frame to
    be the renderer's there: its part that the scene's geometry can cover
    (`render_geometry.scene_box`'s `box`), with the principal point and the
    crop's quantum (`region_from_edges`); `region` itself when the box is
    `UNBOUNDED`; None when nothing is in view or the box misses the region
    (the region is the clear colour)."""
    if box == NOTHING_IN_VIEW:
        return None
    x0, y0, w, h = (int(v) for v in region)
    if box == UNBOUNDED:
        return x0, y0, w, h
    u_lo, u_hi, v_lo, v_hi = box
    lo_u, hi_u = max(u_lo, x0 - 0.5), min(u_hi, x0 + w - 0.5)
    lo_v, hi_v = max(v_lo, y0 - 0.5), min(v_hi, y0 + h - 0.5)
    if hi_u <= lo_u or hi_v <= lo_v:
        return None
    culled = region_from_edges(camera, lo_u, hi_u, lo_v, hi_v, cover=True)
    if culled is None or culled[2] * culled[3] >= w * h:
        return x0, y0, w, h
    return culled


class RoiCamera(LeafSystem):
    """The onboard camera rendering only the markers' region of each frame.

    .. pydrake_system::

        name: RoiCamera
        input_ports:
        - geometry_query
        - x_r
        - x_h
        - human_status
        output_ports:
        - color_image
        - region

    - `geometry_query`: SceneGraph's query object (what is rendered).
    - `x_r` (13 + n): the robot's state estimate; `x_h` (4), `human_status`
      (5): the person's filter's estimate and status, which place the region.
    - `color_image`: the full-size frame, rendered inside the region.
    - `region` (4): [x0, y0, w, h] of the region rendered (pixels); the
      whole frame when the full frame was rendered.

    Args:
        params: the robot (its camera pose X_BS from p_BS, R_BS).
        camera: the camera (size, intrinsics, clipping, `crop`).
        human: the person's model (its markers).
        parent_frame_id: the robot body's SceneGraph frame.
        engine: that engine's type (`camera.renderer_type`).
        renderer: the render engine's name in SceneGraph.
    """

    def __init__(self, params: GtmrParams, camera: CameraConfig, human: HumanModelConfig,
                 parent_frame_id: FrameId, engine: str = "RenderEngineVtk",
                 renderer: str = RENDERER_NAME):
        super().__init__()
        self._offset = RENDER_PIXEL_OFFSET[engine]
        validate_tree(camera)
        validate_tree(human)
        self._camera = with_region_quantum(camera, engine)
        self._parent = parent_frame_id
        self._renderer = renderer
        self._X_BS = camera_mount(params)
        self._corners_Ht, self._normals_Ht = marker_faces_Ht(human)
        self._query_port = self.DeclareAbstractInputPort(
            "geometry_query", AbstractValue.Make(QueryObject()))
        self._x_r_port = self.DeclareVectorInputPort("x_r", state_size(params.n))
        self._x_h_port = self.DeclareVectorInputPort("x_h", 4)
        self._status_port = self.DeclareVectorInputPort(
            "human_status", len(HumanFilterStatus._fields))
        self._image_port = self.DeclareAbstractOutputPort(
            "color_image", lambda: Value(ImageRgba8U(camera.width, camera.height)),
            self._calc_image)
        self._region_port = self.DeclareVectorOutputPort("region", 4, self._calc_region)

    def color_image_output_port(self):
        return self._image_port

    def get_region_output_port(self):
        return self._region_port

    @property
    def X_BS(self) -> RigidTransform:
        return self._X_BS

    def region(self, context) -> tuple[int, int, int, int]:
        """The region this frame renders: the markers' or the whole frame."""
        return frame_region(self._camera, self._X_BS, self._corners_Ht, self._normals_Ht,
                            self._x_r_port.Eval(context), self._x_h_port.Eval(context),
                            self._status_port.Eval(context))

    def _calc_image(self, context, output):
        # The region port's value is cached: the estimator reading it too
        # does not project the markers again.
        region = [int(v) for v in self._region_port.Eval(context)]
        render_region(self._query_port.Eval(context), self._camera, self._renderer,
                      self._offset, self._parent, self._X_BS, region,
                      output.get_mutable_value())

    def _calc_region(self, context, output):
        output.SetFromVector(np.asarray(self.region(context), dtype=float))


def region_uncertainty(camera: CameraConfig, unseen_s: float) -> tuple[float, float]:
    """(spread_m, widen_rad): how far the person's markers may be from
    where the filter's estimate puts them (m), and how far the person may
    have turned (rad), when the newest measurement is `unseen_s` old: the
    tracking uncertainty (`crop.position_sigma_m`), grown at
    `crop.unseen_speed` and `crop.unseen_turn_rate` for the time beyond the
    pipeline's latency (`crop.tracking_latency_frames` of the camera's
    frames)."""
    crop = camera.crop
    beyond = max(float(unseen_s) - crop.tracking_latency_frames / camera.rate_hz, 0.0)
    return crop.position_sigma_m + crop.unseen_speed * beyond, crop.unseen_turn_rate * beyond


def frame_region(camera: CameraConfig, X_BS: RigidTransform, corners_Ht: np.ndarray,
                 normals_Ht: np.ndarray, x_r: np.ndarray, x_h: np.ndarray,
                 status: np.ndarray) -> tuple[int, int, int, int]:
    """The region (x0, y0, w, h) a frame renders, from the estimates at its
    time: the facing markers' (`facing_marker_points`, `marker_region`), or
    the whole frame when the person is not tracked (never seen, or unmeasured
    for `crop.max_unseen_s`) or the robot's pose is not valid.

    Args:
        camera: the camera (size, intrinsics, `crop`).
        X_BS: the camera's mount on the robot body.
        corners_Ht, normals_Ht: the markers' corners and normals in the trunk
            frame (`marker_faces_Ht`).
        x_r (13 + n): the robot's state estimate.
        x_h (4): the person's estimate; status: its `HumanFilterStatus` vector.
    """
    crop = camera.crop
    status = HumanFilterStatus(status)
    full = (0, 0, camera.width, camera.height)
    unseen = float(status.time_since_measurement)
    if status.initialized < 0.5 or not unseen <= crop.max_unseen_s:
        return full
    q = np.asarray(x_r[Q_WB], dtype=float)
    if not (all_finite(np.asarray(x_r, dtype=float)) and np.linalg.norm(q) > 0.5):
        return full
    X_WS = camera_in_world(x_r, X_BS)
    spread, widen = region_uncertainty(camera, unseen)
    points = facing_marker_points(x_h, X_WS.translation(), corners_Ht, normals_Ht,
                                  crop.facing_min_cos, widen)
    found = marker_region(camera, X_WS, x_h, points, spread)
    return full if found is None else found


def region_render_camera(camera: CameraConfig, renderer: str, offset: float,
                         region) -> ColorRenderCamera:
    """The render camera whose image is the full frame's pixels
    [y0, y0 + h) x [x0, x0 + w) of `region` (x0, y0, w, h); `offset`: the
    engine's `RENDER_PIXEL_OFFSET`."""
    x0, y0, w, h = region
    fx, fy, cx, cy = intrinsics(camera)
    info = CameraInfo(w, h, fx, fy, cx - x0 + offset, cy - y0 + offset)
    core = RenderCameraCore(renderer, info, ClippingRange(camera.clip_near, camera.clip_far),
                            RigidTransform())
    return ColorRenderCamera(core, False)


def render_region_image(query: QueryObject, camera: CameraConfig, renderer: str,
                        offset: float, parent_frame_id: FrameId, X_PS: RigidTransform,
                        region) -> ImageRgba8U:
    """The image (w x h) of `region` (x0, y0, w, h) of the camera mounted at
    X_PS on `parent_frame_id`: the full frame's pixels there."""
    return query.RenderColorImage(region_render_camera(camera, renderer, offset, region),
                                  parent_frame_id, X_PS)


def render_region(query: QueryObject, camera: CameraConfig, renderer: str, offset: float,
                  parent_frame_id: FrameId, X_PS: RigidTransform, region,
                  frame: ImageRgba8U) -> None:
    """Renders `region` (x0, y0, w, h) of the camera mounted at X_PS on
    `parent_frame_id` into `frame` (full size); the rest of `frame` is the
    background colour (`RoiCamera`'s image; `render_region_image` renders
    the region alone, for the perception pipeline's replica)."""
    x0, y0, w, h = region
    image = render_region_image(query, camera, renderer, offset, parent_frame_id, X_PS, region)
    data = frame.mutable_data
    if (w, h) != (camera.width, camera.height):
        # One 32-bit word a pixel: ~50x faster than broadcasting 4 bytes.
        data.view(np.uint32).fill(_BACKGROUND_WORD)
    data[y0:y0 + h, x0:x0 + w] = np.asarray(image.data)


def region_frame_rgb(camera: CameraConfig, region, image: ImageRgba8U | None,
                     within=None) -> np.ndarray:
    """The full frame (H, W, 3) of a region's image (`render_region_image`):
    the background colour outside it (what `render_region` makes). With
    `within` (x0, y0, w, h), only the image's pixels inside it are kept;
    `image` None: the background alone."""
    frame = np.empty((camera.height, camera.width, 3), np.uint8)
    frame[:] = BACKGROUND_RGBA[:3]
    if image is not None:
        frame_part, image_part = region_overlap(region, within)
        frame[frame_part] = np.asarray(image.data)[image_part][:, :, :3]
    return frame
