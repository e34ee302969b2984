"""Low-poly perception geometry (not in the paper): the renderers get the
person's and the tool's curved shapes as meshes of a few hundred triangles.

Drake's render engines tessellate each `Sphere` and `Ellipsoid` into ~4,900
triangles and each `Cylinder` finely too; on the CPU (Mesa's llvmpipe) the
person's four spheres and one ellipsoid then cost more than the rest of a
cropped frame: measured in a paper run, a 192x192 crop of the person took
14 ms of wall time with Drake's shapes and 3.4 ms with none of them
(RenderEngineVtk, this project's 2-core machine). The meshes here are
icospheres (`sphere_subdivisions` 2: 320 triangles, every face within 1.8 %
of the radius) scaled to the ellipsoid's radii, and cylinders of
`cylinder_sides` sides (24: within 0.9 % of the radius), both with smooth
normals; a 10 cm head's outline is then off by ≤ 1.8 mm, ~1 px at 1 m. The markers'
plates are meshes already, and boxes are exact.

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


def low_poly_obj(shape, sphere_subdivisions: int = 2, cylinder_sides: int = 24) -> str | None:
    """The OBJ text of a low-poly copy of `shape`, or None if it is not curved
    (Sphere, Ellipsoid, Cylinder are)."""
    if isinstance(shape, Sphere):
        r = shape.radius()
        return ellipsoid_obj(r, r, r, sphere_subdivisions)
    if isinstance(shape, Ellipsoid):
        return ellipsoid_obj(shape.a(), shape.b(), shape.c(), sphere_subdivisions)
    if isinstance(shape, Cylinder):
        return cylinder_obj(shape.radius(), shape.length(), cylinder_sides)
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
                         sphere_subdivisions: int = 2, cylinder_sides: int = 24) -> int:
    """Gives the renderers low-poly meshes for the curved perception geometry
    of the SceneGraph source `source_name` (None: of every source) registered
    so far (see the module docstring): each Sphere, Ellipsoid and Cylinder
    loses its perception role to a mesh on the same frame and pose, with its
    perception properties. Call it on the SceneGraph model (before a Context
    is made); a second call finds nothing left to replace. Returns how many
    shapes were replaced."""
    require(isinstance(sphere_subdivisions, int) and 0 <= sphere_subdivisions <= 4,
            "sphere_subdivisions", sphere_subdivisions, "an integer in [0, 4]")
    require(isinstance(cylinder_sides, int) and 6 <= cylinder_sides <= 256,
            "cylinder_sides", cylinder_sides, "an integer in [6, 256]")
    inspector = scene_graph.model_inspector()
    replaced = 0
    for geometry_id, source in perception_geometries(scene_graph, source_name):
        text = low_poly_obj(inspector.GetShape(geometry_id), sphere_subdivisions,
                            cylinder_sides)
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
