"""The perception geometry made cheaper to render (not in the paper): the
camera's own parts it can never see removed, and one mesh for the geometry
of a frame that looks alike, instead of one per shape.

A render engine draws each geometry as its own object: on the CPU (Mesa's
llvmpipe) RenderEngineVtk spends some 40-75 µs on each one in view, whatever
its size (measured: 50 small boxes in a 320x240 frame cost 3.7 ms apart and
nothing measurable as one mesh; this project's 2-core machine). The person
carries ~30 perception shapes on a handful of frames, most of them boxes of
a few colours. `UseMergedPerception` replaces, per SceneGraph frame, every
group of opaque, untextured shapes with the same perception properties
(colour, label, ...) by one mesh of their triangles in the frame: the same
surfaces, drawn in one call. The pixels are the same but for a few on edges
the shapes share, within one level (tests/perception/test_render_geometry.py
renders both; the markers' detections and the estimates agree).

What merges: `Box`es and untextured in-memory OBJ meshes (the low-poly
shapes of `perception.low_poly`, which runs first). What stays as it was:
curved shapes not made low-poly, meshes from files (the markers: textured),
translucent colours (their draw order matters), properties this module
cannot compare.

`RemoveUnseenPerception` drops the perception role of the geometry fixed to
the camera's own frame (the robot's body: arms, rotors, propellers) that
lies wholly outside the camera's view: it can never be in a frame, but a
renderer still sets it up every frame (the translucent propellers most).
Each shape is tested by points whose convex hull holds it, against the
view's planes widened by `UNSEEN_MARGIN_PX`; the render engines here cast no
shadows, so what is out of view is in no pixel. (Without the translucent
propellers VTK resolves a few pixels where two surfaces nearly coincide, a
marker's plate on its mount, the other way: ~10 pixels in some frames.)

Both together, on the 600 frames of 20 s of the `paper` run rendered again
alternately (this machine): RenderEngineVtk 10 % less CPU a frame (11.96 ->
10.72 ms), RenderEngineGl 1.5 % (6.18 -> 6.09 ms: its cost is in the
fragments and triangles, not the draws). One atlas for the six textured
markers (tried) took VTK's to 12 % and GL's to 2 %: not kept.

Only the perception role changes: Meshcat draws the shapes.
"""

import dataclasses
import math
import os

import numpy as np
from pydrake.common import MemoryFile
from pydrake.geometry import (Box, Capsule, Convex, Cylinder, Ellipsoid, FrameId,
                              GeometryInstance, InMemoryMesh, Mesh, PerceptionProperties,
                              RenderLabel, Rgba, Role, SceneGraph, Sphere)
from pydrake.math import RigidTransform

from handover.jit import kernel
from handover.perception.low_poly import obj_text, perception_geometries

#: How far outside the image (pixels) a shape must lie, wholly, to be
#: removed as never seen: a margin on the engines' pixel conventions.
UNSEEN_MARGIN_PX = 8.0


def box_triangles(size) -> tuple[np.ndarray, np.ndarray, list]:
    """A box of `size` (x, y, z) centred at the origin as (vertices (24, 3),
    normals (6, 3), triangles [[(vertex, normal) x 3]], 0-based), each face
    flat, counter-clockwise seen from outside: Drake's `Box`."""
    half = 0.5 * np.asarray(size, dtype=float)
    vertices, normals, faces = [], [], []
    for axis in range(3):
        for sign in (-1.0, 1.0):
            n = np.zeros(3)
            n[axis] = sign
            u = np.zeros(3)
            u[(axis + 1) % 3] = 1.0
            w = np.cross(n, u)  # (u, w, n) right-handed: counter-clockwise about n
            base, k = len(vertices), len(normals)
            vertices += [half * (n + a * u + b * w)
                         for a, b in ((-1, -1), (1, -1), (1, 1), (-1, 1))]
            normals.append(n)
            faces += [[(base, k), (base + 1, k), (base + 2, k)],
                      [(base, k), (base + 2, k), (base + 3, k)]]
    return np.array(vertices), np.array(normals), faces


def untextured_obj_triangles(text: str) -> tuple[np.ndarray, np.ndarray, list] | None:
    """(vertices, normals, faces) of OBJ text whose faces are all `v//vn`, as
    `box_triangles`; None when it has anything else (textures, materials,
    faces without normals), which this module leaves alone."""
    vertices, normals, faces = [], [], []
    for line in text.splitlines():
        fields = line.split()
        if not fields or fields[0].startswith("#"):
            continue
        kind, rest = fields[0], fields[1:]
        if kind == "v" and len(rest) == 3:
            vertices.append([float(x) for x in rest])
        elif kind == "vn" and len(rest) == 3:
            normals.append([float(x) for x in rest])
        elif kind == "f" and all(item.count("/") == 2 and "//" in item for item in rest):
            faces.append([tuple(int(i) - 1 for i in item.split("//")) for item in rest])
        elif kind in ("o", "g", "s"):
            continue
        else:
            return None
    if not faces:
        return None
    return np.array(vertices), np.array(normals), faces


def shape_triangles(shape) -> tuple[np.ndarray, np.ndarray, list] | None:
    """The triangles of `shape` in its geometry frame (`box_triangles`'s
    form), or None if this module does not merge it."""
    if isinstance(shape, Box):
        return box_triangles(shape.size())
    if isinstance(shape, Mesh) and shape.source().is_in_memory():
        mesh = shape.source().in_memory()
        if mesh.supporting_files or mesh.mesh_file.extension() != ".obj":
            return None
        found = untextured_obj_triangles(mesh.mesh_file.contents().decode())
        if found is None:
            return None
        vertices, normals, faces = found
        scale = np.asarray(shape.scale3())
        # A scaled surface's normals scale by the inverse.
        normals = normals / scale
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        return vertices * scale, normals, faces
    return None


def merged_obj(parts) -> str:
    """OBJ text of `parts` [(vertices, normals, faces, X_FG)], each posed in
    the common frame F by its X_FG."""
    points, directions, faces = [], [], []
    v_count = n_count = 0
    for vertices, normals, part_faces, X_FG in parts:
        R, p = X_FG.rotation().matrix(), X_FG.translation()
        points.append(vertices @ R.T + p)
        directions.append(normals @ R.T)
        faces += [[(v + v_count, n + n_count) for v, n in face] for face in part_faces]
        v_count += len(vertices)
        n_count += len(normals)
    return obj_text(np.vstack(points), np.vstack(directions), faces, digits=9)


def _properties_key(properties: PerceptionProperties):
    """A comparable form of `properties`, or None if a value cannot be
    compared here or the colour is translucent."""
    items = []
    for group in sorted(properties.GetGroupNames()):
        for name, value in sorted(properties.GetPropertiesInGroup(group).items()):
            value = value.get_value()
            if (group, name) == ("phong", "diffuse_map"):
                return None  # a texture
            if isinstance(value, Rgba):
                if (group, name) == ("phong", "diffuse") and value.a() < 1.0:
                    return None
                value = ("rgba", value.r(), value.g(), value.b(), value.a())
            elif isinstance(value, RenderLabel):
                value = ("label", int(value))
            elif not isinstance(value, (bool, int, float, str)):
                return None
            items.append((group, name, value))
    return tuple(items)


def UseMergedPerception(scene_graph: SceneGraph, source_name: str | None = None) -> int:
    """Merges, per frame, the perception shapes of the SceneGraph source
    `source_name` (None: of every source) registered so far that have the
    same perception properties into one mesh (see the module docstring): each
    loses its perception role to the mesh, on the same frame, with their
    properties. Call it on the SceneGraph model (before a Context is made),
    after `UseLowPolyPerception`; a second call merges nothing more. Returns
    how many shapes were merged (into fewer meshes)."""
    inspector = scene_graph.model_inspector()
    groups: dict = {}  # (source, frame, properties) -> [(geometry, triangles)]
    for geometry_id, source in perception_geometries(scene_graph, source_name):
        key = _properties_key(inspector.GetPerceptionProperties(geometry_id))
        triangles = shape_triangles(inspector.GetShape(geometry_id))
        if key is None or triangles is None:
            continue
        groups.setdefault((source, inspector.GetFrameId(geometry_id), key), []).append(
            (geometry_id, triangles))
    merged = 0
    for (source, frame_id, _), members in groups.items():
        if len(members) < 2:
            continue
        first = members[0][0]
        name = f"{inspector.GetName(first)}_merged_{len(members)}"
        properties = PerceptionProperties(inspector.GetPerceptionProperties(first))
        text = merged_obj([(v, n, f, inspector.GetPoseInFrame(g))
                           for g, (v, n, f) in members])
        mesh = Mesh(InMemoryMesh(mesh_file=MemoryFile(text, ".obj", f"{name}.obj")))
        for geometry_id, _ in members:
            scene_graph.RemoveRole(source, geometry_id, Role.kPerception)
        new_id = scene_graph.RegisterGeometry(source, frame_id,
                                              GeometryInstance(RigidTransform(), mesh, name))
        scene_graph.AssignRole(source, new_id, properties)
        merged += len(members)
    return merged


def _box_corners(half) -> np.ndarray:
    a, b, c = (float(v) for v in half)
    return np.array([[x, y, z] for x in (-a, a) for y in (-b, b) for z in (-c, c)])


def _obj_vertices(text: str) -> np.ndarray | None:
    points = [[float(v) for v in line.split()[1:4]] for line in text.splitlines()
              if line.startswith("v ")]
    return np.array(points) if points else None


def hull_points(shape) -> np.ndarray | None:
    """Points (K, 3) in the geometry's frame whose convex hull holds `shape`,
    or None if this module cannot tell (a mesh it cannot read)."""
    if isinstance(shape, Box):
        return _box_corners(0.5 * np.asarray(shape.size()))
    if isinstance(shape, Sphere):
        return _box_corners([shape.radius()] * 3)
    if isinstance(shape, Ellipsoid):
        return _box_corners([shape.a(), shape.b(), shape.c()])
    if isinstance(shape, Cylinder):
        r = shape.radius()
        return _box_corners([r, r, 0.5 * shape.length()])
    if isinstance(shape, Capsule):
        r = shape.radius()
        return _box_corners([r, r, 0.5 * shape.length() + r])
    if isinstance(shape, (Mesh, Convex)):
        source = shape.source()
        if source.is_in_memory():
            mesh = source.in_memory().mesh_file
            text = mesh.contents().decode() if mesh.extension() == ".obj" else None
        elif os.path.splitext(str(source.path()))[1].lower() == ".obj":
            with open(source.path()) as f:
                text = f.read()
        else:
            text = None
        points = None if text is None else _obj_vertices(text)
        return None if points is None else points * np.asarray(shape.scale3())
    return None


def outside_view(p_S: np.ndarray, fx: float, fy: float, cx: float, cy: float, width: int,
                 height: int, clip_near: float, margin_px: float = UNSEEN_MARGIN_PX) -> bool:
    """Whether the convex hull of the points p_S (K, 3) in the camera frame S
    (z forward, x right, y down) lies wholly outside the camera's view:
    behind its near plane, or beyond one edge of the image widened by
    `margin_px` (each a half-space of the view's frustum; all points outside
    one of them: the hull is). Pixel i spans [i - 0.5, i + 0.5]. (Compiled:
    `_outside_view_of`, which `scene_box` uses too.)"""
    return bool(_outside_view_of(np.ascontiguousarray(p_S, dtype=float), float(fx), float(fy),
                                 float(cx), float(cy), float(width), float(height),
                                 float(clip_near), float(margin_px)))


@kernel
def _outside_view_of(p_S, fx, fy, cx, cy, width, height, clip_near, margin_px) -> bool:
    """`outside_view` of the points p_S (K, 3)."""
    u_lo, u_hi = -0.5 - margin_px, width - 0.5 + margin_px
    v_lo, v_hi = -0.5 - margin_px, height - 0.5 + margin_px
    out0 = out1 = out2 = out3 = out4 = True
    for k in range(p_S.shape[0]):
        x, y, z = p_S[k, 0], p_S[k, 1], p_S[k, 2]
        # u = fx x / z + cx >= u_lo  <=>  fx x + (cx - u_lo) z >= 0, for z > 0.
        out0 &= z - clip_near < 0.0
        out1 &= fx * x + (cx - u_lo) * z < 0.0
        out2 &= (u_hi - cx) * z - fx * x < 0.0
        out3 &= fy * y + (cy - v_lo) * z < 0.0
        out4 &= (v_hi - cy) * z - fy * y < 0.0
    return out0 or out1 or out2 or out3 or out4


def RemoveUnseenPerception(scene_graph: SceneGraph, camera_frame_id: FrameId,
                           X_PS: RigidTransform, intrinsics: tuple[float, float, float, float],
                           width: int, height: int, clip_near: float) -> int:
    """Removes the perception role of every geometry fixed to the camera's
    frame `camera_frame_id` (P; the camera S is at X_PS on it) that lies
    wholly outside the view of a camera with `intrinsics` (fx, fy, cx, cy;
    pixels), image size and near plane: it can never be in a frame (see the
    module docstring). A geometry whose extent this module cannot tell is
    kept. Call it on the SceneGraph model, for the only camera that renders
    this geometry, whose engine casts no shadows. Returns how many it
    removed."""
    inspector = scene_graph.model_inspector()
    X_SP = X_PS.inverse()
    removed = 0
    for geometry_id, source in perception_geometries(scene_graph):
        if inspector.GetFrameId(geometry_id) != camera_frame_id:
            continue
        points = hull_points(inspector.GetShape(geometry_id))
        if points is None:
            continue
        X_SG = X_SP @ inspector.GetPoseInFrame(geometry_id)
        p_S = points @ X_SG.rotation().matrix().T + X_SG.translation()
        if outside_view(p_S, *intrinsics, width, height, clip_near):
            scene_graph.RemoveRole(source, geometry_id, Role.kPerception)
            removed += 1
    return removed


# -- what a frame can show: the image box of the geometry in view ----------
#: `scene_box`'s answers besides a box.
NOTHING_IN_VIEW, UNBOUNDED = 0, 2


@dataclasses.dataclass(frozen=True)
class SceneHulls:
    """The perception geometry as hull points for `scene_box`: geometry g's
    points (`hull_points`, in its frame's coordinates) are
    points_F[starts[g]:starts[g + 1]], its frame is frames[g] (an index into
    the poses `scene_box` gets)."""

    points_F: np.ndarray  # (P, 3) [m]
    starts: np.ndarray  # (G + 1,)
    frames: np.ndarray  # (G,)


def scene_hulls(geometries) -> SceneHulls | None:
    """The `SceneHulls` of `geometries`, each (frame index, shape, X_FG);
    None if the extent of one of them cannot be told (`hull_points`): then
    no box can be bounded."""
    points, starts, frames = [], [0], []
    for frame, shape, X_FG in geometries:
        p_G = hull_points(shape)
        if p_G is None:
            return None
        points.append(p_G @ X_FG.rotation().matrix().T + X_FG.translation())
        starts.append(starts[-1] + len(p_G))
        frames.append(frame)
    return SceneHulls(np.concatenate(points) if points else np.zeros((0, 3)),
                      np.asarray(starts, dtype=np.int64), np.asarray(frames, dtype=np.int64))


@kernel
def _scene_box_into(points_F, starts, frames, poses, R_WS, p_WS, fx, fy, cx, cy, width,
                    height, clip_near, margin_px, box) -> int:
    """`scene_box`'s test and box (u_lo, u_hi, v_lo, v_hi) into box."""
    box[0], box[2] = np.inf, np.inf
    box[1], box[3] = -np.inf, -np.inf
    p_S = np.empty((points_F.shape[0], 3))
    any_in_view = False
    for g in range(frames.shape[0]):
        pose = poses[frames[g]]
        a, b = starts[g], starts[g + 1]
        behind = False
        for k in range(a, b):
            p = points_F[k]
            w0 = pose[0] * p[0] + pose[1] * p[1] + pose[2] * p[2] + pose[9] - p_WS[0]
            w1 = pose[3] * p[0] + pose[4] * p[1] + pose[5] * p[2] + pose[10] - p_WS[1]
            w2 = pose[6] * p[0] + pose[7] * p[1] + pose[8] * p[2] + pose[11] - p_WS[2]
            x = R_WS[0, 0] * w0 + R_WS[1, 0] * w1 + R_WS[2, 0] * w2
            y = R_WS[0, 1] * w0 + R_WS[1, 1] * w1 + R_WS[2, 1] * w2
            z = R_WS[0, 2] * w0 + R_WS[1, 2] * w1 + R_WS[2, 2] * w2
            if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(z)):
                return UNBOUNDED
            p_S[k, 0], p_S[k, 1], p_S[k, 2] = x, y, z
            behind |= z <= clip_near
        if _outside_view_of(p_S[a:b], fx, fy, cx, cy, width, height, clip_near, margin_px):
            continue
        if behind:  # in view and across the near plane: its image is not bounded
            return UNBOUNDED
        any_in_view = True
        for k in range(a, b):
            u = fx * p_S[k, 0] / p_S[k, 2] + cx
            v = fy * p_S[k, 1] / p_S[k, 2] + cy
            box[0], box[1] = min(box[0], u), max(box[1], u)
            box[2], box[3] = min(box[2], v), max(box[3], v)
    if not any_in_view:
        return NOTHING_IN_VIEW
    box[0] -= margin_px
    box[1] += margin_px
    box[2] -= margin_px
    box[3] += margin_px
    return 1


def scene_box(hulls: SceneHulls, poses: np.ndarray, X_WS: RigidTransform,
              intrinsics: tuple[float, float, float, float], width: int, height: int,
              clip_near: float, margin_px: float = UNSEEN_MARGIN_PX):
    """Where in the image the perception geometry can be: the box
    (u_lo, u_hi, v_lo, v_hi) (pixels, pixel i spanning [i - 0.5, i + 0.5])
    that holds the projection of every geometry in view, widened by
    `margin_px`; `NOTHING_IN_VIEW` when every geometry lies wholly outside
    the view (`outside_view`'s test, on its hull points); `UNBOUNDED` when a
    geometry in view reaches behind the near plane (or a pose is not finite).

    A pixel outside the box is the renderer's clear colour: no surface can
    cover it (the render engines here cast no shadows and draw no
    background but the clear colour), so a camera need not render it.

    Args:
        hulls: the scene's `scene_hulls`.
        poses (F, 12): each frame's X_WF as R row-major, then p
            (`pipeline.pose_to_row`).
        X_WS: the camera's pose.
        intrinsics: (fx, fy, cx, cy) [pixels].
    """
    box = np.empty(4)
    fx, fy, cx, cy = intrinsics
    answer = _scene_box_into(hulls.points_F, hulls.starts, hulls.frames,
                             np.ascontiguousarray(poses, dtype=float),
                             np.ascontiguousarray(X_WS.rotation().matrix()),
                             np.ascontiguousarray(X_WS.translation()), float(fx), float(fy),
                             float(cx), float(cy), float(width), float(height),
                             float(clip_near), float(margin_px), box)
    return tuple(box.tolist()) if answer == 1 else answer
