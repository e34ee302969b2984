"""Low-poly perception geometry (not in the paper): the renderers get the
person's and the tool's curved shapes as meshes of a few dozen to a few
hundred triangles.

Drake's render engines tessellate each `Sphere` and `Ellipsoid` into ~4,900
triangles and each `Cylinder` finely too; on the CPU (Mesa's llvmpipe) the
person's four spheres and one ellipsoid then cost more than the rest of a
cropped frame: measured in a paper run, a 192x192 crop of the person took
14 ms of wall time with Drake's shapes and 3.4 ms with none of them
(RenderEngineVtk, this project's 2-core machine). RenderEngineGl transforms
every triangle of the scene whatever part of the frame it renders, so its
cropped frames cost ~0.65 µs a triangle.

Each shape gets the coarsest mesh whose surface lies within `tolerance_m`
of the shape's (`DEFAULT_TOLERANCE_M`, 3 mm: ~1.7 px at 1 m, well inside
how far a body of spheres and cylinders is from a person's outline; the
markers, flat plates, are meshes already, and boxes are exact): icospheres
(`icosphere_deviation`: 20·4^s triangles, within 20.5, 6.6, 1.8, 0.45 % of
the radius for s = 0..3) scaled to an ellipsoid's radii (the largest
radius sets s), and prisms of `cylinder_sides_for` sides (within
r (1 − cos(π/n))), both with smooth normals. The paper scene's head (11 cm)
gets s = 2 (320 triangles), the shoulders and elbows (4 cm) s = 1 (80), the
limbs 8-10 sides: 1,080 triangles for the person and the tool (the markers
aside), against 2,608 with s = 2 and 24 sides throughout.

Only the perception role changes: the shapes keep their illustration role
(Meshcat draws Drake's), and the mesh takes the shape's perception
properties (colour, label).
"""

import math

import numpy as np
from pydrake.common import MemoryFile
from pydrake.geometry import (Cylinder, Ellipsoid, GeometryInstance, InMemoryMesh, Mesh,
                              PerceptionProperties, Role,
                              SceneGraph, Sphere)

from handover.config import require


def icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit icosphere: (vertices (V, 3) on the unit sphere, faces (F, 3),
    counter-clockwise seen from outside); F = 20·4^subdivisions."""
    t = (1.0 + math.sqrt(5.0)) / 2.0
    v = [(-1, t, 0), (1, t, 0), (-1, -t, 0), (1, -t, 0), (0, -1, t), (0, 1, t),
         (0, -1, -t), (0, 1, -t), (t, 0, -1), (t, 0, 1), (-t, 0, -1), (-t, 0, 1)]
    vertices = [np.array(p, dtype=float) / np.linalg.norm(p) for p in v]
    faces = [(0, 11, 5), (0, 5, 1), (0, 1, 7), (0, 7, 10), (0, 10, 11), (1, 5, 9),
             (5, 11, 4), (11, 10, 2), (10, 7, 6), (7, 1, 8), (3, 9, 4), (3, 4, 2),
             (3, 2, 6), (3, 6, 8), (3, 8, 9), (4, 9, 5), (2, 4, 11), (6, 2, 10),
             (8, 6, 7), (9, 8, 1)]
    for _ in range(subdivisions):
        midpoint: dict[tuple[int, int], int] = {}

        def middle(a: int, b: int) -> int:
            key = (min(a, b), max(a, b))
            if key not in midpoint:
                p = vertices[a] + vertices[b]
                vertices.append(p / np.linalg.norm(p))
                midpoint[key] = len(vertices) - 1
            return midpoint[key]

        refined = []
        for a, b, c in faces:
            ab, bc, ca = middle(a, b), middle(b, c), middle(c, a)
            refined += [(a, ab, ca), (b, bc, ab), (c, ca, bc), (ab, bc, ca)]
        faces = refined
    return np.array(vertices), np.array(faces)


def ellipsoid_obj(a: float, b: float, c: float, subdivisions: int) -> str:
    """OBJ text of an ellipsoid with semi-axes (a, b, c) along x, y, z (m):
    an icosphere scaled, with the ellipsoid's normals (x/a², y/b², z/c²)."""
    unit, faces = icosphere(subdivisions)
    radii = np.array([a, b, c])
    points = unit * radii
    normals = unit / radii
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    return obj_text(points, normals, [[(i, i) for i in f] for f in faces])


def cylinder_obj(radius: float, length: float, sides: int) -> str:
    """OBJ text of a cylinder along z, centred at the origin (Drake's
    `Cylinder`): `sides` flat side faces with smooth normals, flat caps."""
    angles = 2.0 * np.pi * np.arange(sides) / sides
    ring = np.column_stack([radius * np.cos(angles), radius * np.sin(angles)])
    h = 0.5 * length
    points = np.vstack([np.column_stack([ring, np.full(sides, -h)]),
                        np.column_stack([ring, np.full(sides, h)]),
                        [[0.0, 0.0, -h], [0.0, 0.0, h]]])
    side_normals = np.column_stack([np.cos(angles), np.sin(angles), np.zeros(sides)])
    normals = np.vstack([side_normals, [[0.0, 0.0, -1.0], [0.0, 0.0, 1.0]]])
    down, up = sides, sides + 1  # normal indices of the caps
    bottom_centre, top_centre = 2 * sides, 2 * sides + 1
    faces = []
    for i in range(sides):
        j = (i + 1) % sides
        faces.append([(i, i), (j, j), (sides + j, j)])
        faces.append([(i, i), (sides + j, j), (sides + i, i)])
        faces.append([(bottom_centre, down), (j, down), (i, down)])
        faces.append([(top_centre, up), (sides + i, up), (sides + j, up)])
    return obj_text(points, normals, faces)


def obj_text(points: np.ndarray, normals: np.ndarray, faces, digits: int = 7) -> str:
    """OBJ text: faces are lists of (vertex, normal) indices, 0-based; the
    coordinates to `digits` significant digits."""
    f = f".{digits}g"
    lines = [f"v {x:{f}} {y:{f}} {z:{f}}" for x, y, z in points]
    lines += [f"vn {x:{f}} {y:{f}} {z:{f}}" for x, y, z in normals]
    lines += ["f " + " ".join(f"{v + 1}//{n + 1}" for v, n in face) for face in faces]
    return "\n".join(lines) + "\n"


#: The largest distance from a curved shape's surface to its low-poly mesh
#: (m) by default (`CameraConfig.low_poly_tolerance_m`; the module docstring).
DEFAULT_TOLERANCE_M = 0.003
#: The finest meshes `tolerance_m` can ask for.
MAX_SUBDIVISIONS, MAX_SIDES = 4, 256
_MIN_SIDES = 6


def icosphere_deviation(subdivisions: int) -> float:
    """The largest distance from the unit sphere to the faces of
    `icosphere(subdivisions)` (each face's plane is nearest the centre at
    its inner point; the vertices are on the sphere)."""
    vertices, faces = icosphere(subdivisions)
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    normal = np.cross(b - a, c - a)
    normal /= np.linalg.norm(normal, axis=1, keepdims=True)
    return float(1.0 - np.min(np.abs(np.einsum("ij,ij->i", normal, a))))


_ICOSPHERE_DEVIATION = [icosphere_deviation(s) for s in range(MAX_SUBDIVISIONS + 1)]


def sphere_subdivisions_for(radius: float, tolerance_m: float) -> int:
    """The fewest icosphere subdivisions whose mesh of a sphere of `radius`
    (m) lies within `tolerance_m` of it (at most `MAX_SUBDIVISIONS`)."""
    for s, deviation in enumerate(_ICOSPHERE_DEVIATION):
        if radius * deviation <= tolerance_m:
            return s
    return MAX_SUBDIVISIONS


def cylinder_sides_for(radius: float, tolerance_m: float) -> int:
    """The fewest sides n (at least 6, at most `MAX_SIDES`) of a prism
    inscribed in a cylinder of `radius` (m) within `tolerance_m` of it:
    r (1 − cos(π/n)) ≤ tolerance_m."""
    if tolerance_m >= radius:
        return _MIN_SIDES
    n = math.ceil(math.pi / math.acos(1.0 - tolerance_m / radius) - 1e-9)
    return int(min(max(n, _MIN_SIDES), MAX_SIDES))


def low_poly_obj(shape, tolerance_m: float = DEFAULT_TOLERANCE_M,
                 sphere_subdivisions: int | None = None,
                 cylinder_sides: int | None = None) -> str | None:
    """The OBJ text of a low-poly copy of `shape` within `tolerance_m` (m) of
    it (`sphere_subdivisions_for`, `cylinder_sides_for`; a count given
    instead is used as it is), or None if it is not curved (Sphere,
    Ellipsoid, Cylinder are)."""
    if isinstance(shape, (Sphere, Ellipsoid)):
        radii = ((shape.radius(),) * 3 if isinstance(shape, Sphere)
                 else (shape.a(), shape.b(), shape.c()))
        s = (sphere_subdivisions if sphere_subdivisions is not None
             else sphere_subdivisions_for(max(radii), tolerance_m))
        return ellipsoid_obj(*radii, s)
    if isinstance(shape, Cylinder):
        n = (cylinder_sides if cylinder_sides is not None
             else cylinder_sides_for(shape.radius(), tolerance_m))
        return cylinder_obj(shape.radius(), shape.length(), n)
    return None


def perception_geometries(scene_graph: SceneGraph, source_name: str | None = None) -> list:
    """[(GeometryId, its SourceId)] of the perception geometry registered so
    far by the SceneGraph source `source_name` (None: every source), for the
    functions that change it (a list: they change roles as they go).

    Raises:
        ConfigError: no source of that name.
    """
    inspector = scene_graph.model_inspector()
    sources = {inspector.GetName(s): s for s in inspector.GetAllSourceIds()}
    if source_name is not None:
        require(source_name in sources, "source_name", source_name,
                f"a SceneGraph source, one of {sorted(sources)}")
    chosen = list(sources.values()) if source_name is None else [sources[source_name]]
    out = []
    for geometry_id in inspector.GetAllGeometryIds(Role.kPerception):
        owner = [s for s in chosen if inspector.BelongsToSource(geometry_id, s)]
        if owner:
            out.append((geometry_id, owner[0]))
    return out


def UseLowPolyPerception(scene_graph: SceneGraph, source_name: str | None = None,
                         tolerance_m: float = DEFAULT_TOLERANCE_M,
                         sphere_subdivisions: int | None = None,
                         cylinder_sides: int | None = None) -> int:
    """Gives the renderers low-poly meshes for the curved perception geometry
    of the SceneGraph source `source_name` (None: of every source) registered
    so far (see the module docstring): each Sphere, Ellipsoid and Cylinder
    loses its perception role to a mesh within `tolerance_m` (m) of it (or
    of `sphere_subdivisions`, `cylinder_sides` when given), on the same
    frame and pose, with its perception properties. Call it on the
    SceneGraph model (before a Context is made); a second call finds
    nothing left to replace. Returns how many shapes were replaced."""
    require(math.isfinite(tolerance_m) and 0 < tolerance_m <= 0.05, "tolerance_m",
            tolerance_m, "a distance in (0, 0.05] m")
    require(sphere_subdivisions is None or (isinstance(sphere_subdivisions, int)
                                            and 0 <= sphere_subdivisions <= MAX_SUBDIVISIONS),
            "sphere_subdivisions", sphere_subdivisions, f"an integer in [0, {MAX_SUBDIVISIONS}]")
    require(cylinder_sides is None or (isinstance(cylinder_sides, int)
                                       and _MIN_SIDES <= cylinder_sides <= MAX_SIDES),
            "cylinder_sides", cylinder_sides, f"an integer in [{_MIN_SIDES}, {MAX_SIDES}]")
    inspector = scene_graph.model_inspector()
    replaced = 0
    for geometry_id, source in perception_geometries(scene_graph, source_name):
        text = low_poly_obj(inspector.GetShape(geometry_id), tolerance_m,
                            sphere_subdivisions, cylinder_sides)
        if text is None:
            continue
        name = inspector.GetName(geometry_id)
        # A copy: the inspector's reference dies with the role.
        properties = PerceptionProperties(inspector.GetPerceptionProperties(geometry_id))
        mesh = Mesh(InMemoryMesh(mesh_file=MemoryFile(text, ".obj", f"{name}_low_poly.obj")))
        instance = GeometryInstance(inspector.GetPoseInFrame(geometry_id), mesh,
                                    f"{name}_low_poly")
        frame_id = inspector.GetFrameId(geometry_id)
        scene_graph.RemoveRole(source, geometry_id, Role.kPerception)
        new_id = scene_graph.RegisterGeometry(source, frame_id, instance)
        scene_graph.AssignRole(source, new_id, properties)
        replaced += 1
    return replaced
