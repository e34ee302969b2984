"""Low-poly perception geometry: the meshes against the shapes they stand for,
the role swap in a SceneGraph, and a REAL render of both."""

import math
import unittest

import numpy as np
from pydrake.geometry import (Box, ClippingRange, ColorRenderCamera, Cylinder, Ellipsoid,
                              GeometryInstance,
                              MakePhongIllustrationProperties, MakeRenderEngineVtk,
                              PerceptionProperties, RenderCameraCore, RenderEngineVtkParams,
                              Rgba, Role, SceneGraph, Sphere)
from pydrake.math import RigidTransform, RotationMatrix
from pydrake.systems.sensors import CameraInfo

from handover.config import ConfigError
from handover.perception.low_poly import (DEFAULT_TOLERANCE_M, MAX_SUBDIVISIONS,
                                          UseLowPolyPerception, cylinder_obj,
                                          cylinder_sides_for, ellipsoid_obj, icosphere,
                                          icosphere_deviation, low_poly_obj,
                                          sphere_subdivisions_for)


def parse_obj(text):
    """(vertices (V, 3), normals (N, 3), faces [(vertex indices, normal indices)]) 0-based."""
    v, n, f = [], [], []
    for line in text.splitlines():
        kind, *rest = line.split()
        if kind == "v":
            v.append([float(x) for x in rest])
        elif kind == "vn":
            n.append([float(x) for x in rest])
        elif kind == "f":
            pairs = [item.split("//") for item in rest]
            f.append(([int(a) - 1 for a, _ in pairs], [int(b) - 1 for _, b in pairs]))
    return np.array(v), np.array(n), f


def closed_and_outward(test, vertices, faces):
    """Every edge in exactly two faces, in opposite directions; the divergence
    theorem's volume is positive (faces wind counter-clockwise from outside)."""
    edges = {}
    volume = 0.0
    for face in faces:
        for a, b in zip(face, np.roll(face, -1)):
            edges[(a, b)] = edges.get((a, b), 0) + 1
        p0, p1, p2 = vertices[face[0]], vertices[face[1]], vertices[face[2]]
        volume += np.dot(p0, np.cross(p1, p2)) / 6.0
    for (a, b), count in edges.items():
        test.assertEqual(count, 1, f"edge {a}-{b} twice in one direction")
        test.assertEqual(edges.get((b, a)), 1, f"edge {a}-{b} open")
    return volume


def face_plane_distances(vertices, faces):
    """Distance from the origin of each face's plane."""
    out = []
    for face in faces:
        p0, p1, p2 = vertices[face[0]], vertices[face[1]], vertices[face[2]]
        normal = np.cross(p1 - p0, p2 - p0)
        out.append(abs(np.dot(normal / np.linalg.norm(normal), p0)))
    return np.array(out)


class TestMeshes(unittest.TestCase):
    def test_icosphere(self):
        for k in range(4):
            vertices, faces = icosphere(k)
            self.assertEqual(len(faces), 20 * 4**k)
            self.assertEqual(len(vertices), 10 * 4**k + 2)  # Euler: V - E + F = 2
            np.testing.assert_allclose(np.linalg.norm(vertices, axis=1), 1.0, atol=1e-12)
            volume = closed_and_outward(self, vertices, [list(f) for f in faces])
            self.assertLess(volume, 4.0 / 3.0 * math.pi)  # inscribed
        # Subdivision 2 (the default): every face within 1.8 % of the sphere.
        vertices, faces = icosphere(2)
        self.assertGreater(face_plane_distances(vertices, faces).min(), 1.0 - 0.018)

    def test_tessellation_meets_the_tolerance(self):
        # The coarsest mesh within the tolerance: the icosphere's deviation
        # from the faces' planes (this file's own measure), the prism's from
        # its vertices' angles, each against the next coarser one.
        for k in range(MAX_SUBDIVISIONS + 1):
            vertices, faces = icosphere(k)
            self.assertAlmostEqual(icosphere_deviation(k),
                                   1.0 - face_plane_distances(vertices, faces).min(), places=12)
        rng = np.random.default_rng(5)
        for radius, tolerance in zip(rng.uniform(0.005, 0.2, 200), rng.uniform(2e-4, 0.01, 200)):
            s = sphere_subdivisions_for(radius, tolerance)
            if s < MAX_SUBDIVISIONS:
                self.assertLessEqual(radius * icosphere_deviation(s), tolerance)
            if s > 0:
                self.assertGreater(radius * icosphere_deviation(s - 1), tolerance)
            n = cylinder_sides_for(radius, tolerance)
            self.assertLessEqual(radius * (1.0 - math.cos(math.pi / n)), tolerance + 1e-15)
            if n > 6:
                self.assertGreater(radius * (1.0 - math.cos(math.pi / (n - 1))), tolerance)
            # The meshes made: their faces within the tolerance of the surface.
            v, _, f = parse_obj(low_poly_obj(Sphere(radius), tolerance))
            if s < MAX_SUBDIVISIONS:
                d = face_plane_distances(v, [vs for vs, _ in f])
                self.assertGreaterEqual(d.min(), radius - tolerance - 1e-6)
            v, _, _ = parse_obj(low_poly_obj(Cylinder(radius, 0.3), tolerance))
            rim = v[np.linalg.norm(v[:, :2], axis=1) > 0.5 * radius]
            self.assertEqual(len(rim), 2 * n)
        # The paper's person: the head keeps 320 triangles, 4 cm joints get 80.
        self.assertEqual(sphere_subdivisions_for(0.11375, DEFAULT_TOLERANCE_M), 2)
        self.assertEqual(sphere_subdivisions_for(0.044275, DEFAULT_TOLERANCE_M), 1)

    def test_ellipsoid(self):
        a, b, c = 0.09, 0.075, 0.12
        vertices, normals, faces = parse_obj(ellipsoid_obj(a, b, c, 2))
        np.testing.assert_allclose(
            (vertices[:, 0] / a)**2 + (vertices[:, 1] / b)**2 + (vertices[:, 2] / c)**2, 1.0,
            atol=1e-5)
        # The normal at a vertex is the implicit function's gradient.
        for vs, ns in faces:
            for i, j in zip(vs, ns):
                gradient = vertices[i] / np.array([a, b, c])**2
                np.testing.assert_allclose(normals[j], gradient / np.linalg.norm(gradient),
                                           atol=1e-5)
        volume = closed_and_outward(self, vertices, [vs for vs, _ in faces])
        exact = 4.0 / 3.0 * math.pi * a * b * c
        self.assertLess(volume, exact)
        self.assertGreater(volume, (1.0 - 0.018)**3 * exact)

    def test_cylinder(self):
        r, length, sides = 0.04, 0.5, 24
        vertices, normals, faces = parse_obj(cylinder_obj(r, length, sides))
        rim = vertices[np.abs(np.linalg.norm(vertices[:, :2], axis=1) - r) < 1e-6]
        self.assertEqual(len(rim), 2 * sides)
        np.testing.assert_allclose(np.sort(np.unique(np.round(vertices[:, 2], 9))),
                                   [-0.5 * length, 0.5 * length])
        volume = closed_and_outward(self, vertices, [vs for vs, _ in faces])
        # A regular polygon of `sides` inscribed in the circle, extruded.
        prism = 0.5 * sides * r**2 * math.sin(2 * math.pi / sides) * length
        self.assertAlmostEqual(volume, prism, delta=1e-9)
        np.testing.assert_allclose(np.linalg.norm(normals, axis=1), 1.0, atol=1e-6)


def scene_with(shapes, low_poly: bool):
    """A SceneGraph (VTK renderer) with `shapes` [(shape, X_WG, rgba)] fixed
    in the world; returns (scene_graph, source_id, context)."""
    sg = SceneGraph()
    source = sg.RegisterSource("test")
    frame = sg.world_frame_id()
    for i, (shape, X, rgba) in enumerate(shapes):
        gid = sg.RegisterGeometry(source, frame, GeometryInstance(X, shape, f"g{i}"))
        sg.AssignRole(source, gid, MakePhongIllustrationProperties(rgba))
        perception = PerceptionProperties()
        perception.AddProperty("phong", "diffuse", Rgba(*rgba))
        sg.AssignRole(source, gid, perception)
    if low_poly:
        UseLowPolyPerception(sg, "test")
    sg.AddRenderer("vtk", MakeRenderEngineVtk(RenderEngineVtkParams()))
    return sg, source, sg.CreateDefaultContext()


class TestRoleSwap(unittest.TestCase):
    def test_curved_shapes_swapped_boxes_kept(self):
        shapes = [(Sphere(0.1), RigidTransform(), [1, 0, 0, 1]),
                  (Ellipsoid(0.1, 0.2, 0.3), RigidTransform([1, 0, 0]), [0, 1, 0, 1]),
                  (Cylinder(0.05, 0.4), RigidTransform([2, 0, 0]), [0, 0, 1, 1]),
                  (Box(0.1, 0.1, 0.1), RigidTransform([3, 0, 0]), [1, 1, 0, 1])]
        sg, _, _ = scene_with(shapes, low_poly=False)
        self.assertEqual(UseLowPolyPerception(sg, "test"), 3)
        self.assertEqual(UseLowPolyPerception(sg), 0)  # nothing left
        inspector = sg.model_inspector()
        perceived = inspector.GetAllGeometryIds(Role.kPerception)
        kinds = sorted(type(inspector.GetShape(g)).__name__ for g in perceived)
        self.assertEqual(kinds, ["Box", "Mesh", "Mesh", "Mesh"])
        for g in perceived:  # same colour and pose as the shape it stands for
            shape, X, rgba = shapes[int(inspector.GetName(g)[1])]
            diffuse = inspector.GetPerceptionProperties(g).GetProperty("phong", "diffuse")
            np.testing.assert_allclose([diffuse.r(), diffuse.g(), diffuse.b()], rgba[:3])
            np.testing.assert_allclose(inspector.GetPoseInFrame(g).GetAsMatrix4(),
                                       X.GetAsMatrix4())
        illustrated = inspector.GetAllGeometryIds(Role.kIllustration)
        self.assertEqual(sorted(type(inspector.GetShape(g)).__name__ for g in illustrated),
                         ["Box", "Cylinder", "Ellipsoid", "Sphere"])

    def test_unknown_source_is_a_clear_error(self):
        sg, _, _ = scene_with([], low_poly=False)
        with self.assertRaisesRegex(ConfigError, "source_name.*'nobody'"):
            UseLowPolyPerception(sg, "nobody")
        with self.assertRaisesRegex(ConfigError, "cylinder_sides"):
            UseLowPolyPerception(sg, "test", cylinder_sides=3)
        with self.assertRaisesRegex(ConfigError, "tolerance_m.*-0.001"):
            UseLowPolyPerception(sg, "test", tolerance_m=-0.001)


class TestRendered(unittest.TestCase):
    def test_silhouettes_match_drakes_shapes(self):
        """An ellipsoid and a lying cylinder 1 m in front of a 320x240 camera:
        the low-poly silhouettes cover the same pixels but for a few on the
        outline (the mesh is inscribed, within `DEFAULT_TOLERANCE_M` = 3 mm of
        the surface: < 1 px here)."""
        R_lying = RotationMatrix.MakeYRotation(math.pi / 2)
        shapes = [(Ellipsoid(0.09, 0.075, 0.12), RigidTransform([-0.12, 0.0, 1.0]),
                   [0.9, 0.7, 0.6, 1]),
                  (Cylinder(0.04, 0.2), RigidTransform(R_lying, [0.12, 0.0, 1.0]),
                   [0.2, 0.35, 0.65, 1])]
        masks = []
        for low_poly in (False, True):
            sg, _, context = scene_with(shapes, low_poly)
            query = sg.get_query_output_port().Eval(context)
            core = RenderCameraCore("vtk", CameraInfo(320, 240, 300.0, 300.0, 160.0, 120.0),
                                    ClippingRange(0.05, 10.0), RigidTransform())
            image = query.RenderColorImage(ColorRenderCamera(core, False),
                                           sg.world_frame_id(), RigidTransform())
            rgb = np.asarray(image.data)[:, :, :3].astype(int)
            background = rgb[0, 0]
            masks.append(np.any(np.abs(rgb - background) > 30, axis=2))
        drake, low = masks
        self.assertGreater(drake.sum(), 3000)
        iou = np.logical_and(drake, low).sum() / np.logical_or(drake, low).sum()
        self.assertGreater(iou, 0.97)
        # What differs lies on the outline: within a pixel of Drake's edge.
        outline = drake ^ np.roll(drake, 1, 0) | drake ^ np.roll(drake, 1, 1)
        near = outline | np.roll(outline, 1, 0) | np.roll(outline, -1, 0) \
            | np.roll(outline, 1, 1) | np.roll(outline, -1, 1)
        self.assertFalse(np.any((drake ^ low) & ~near))


if __name__ == "__main__":
    unittest.main()
