"""The human coworker's body: dimensions, the ArUco marker table, the SDF model.

One table, `marker_table(config)`, gives every marker's id and pose X_HtM in the
trunk frame Ht; the body model (`human_sdf`) places the marker plates from the
same table, and the ArUco estimator reads it to turn a detected marker pose
into a trunk pose. No Drake system lives here.

Marker frame M (OpenCV's ArUco convention, so detections need no flip): origin
at the centre of the black square, on its printed face; x_M to the right and
y_M up as seen by someone looking at the marker, z_M out of the face towards
that viewer. The corners, in OpenCV's detection order (top-left, top-right,
bottom-right, bottom-left), are `marker_corners_M(size)`.

Where the markers are: two on the chest and two on the back, each pair on a
shallow V (`MarkerConfig.v_angle_deg`: one flat marker seen face-on has a
mirror pose the image cannot rule out), and one on each side of a head band
(a flat plate over each ear). The side markers sit on the head,
not on the trunk's flanks, because the hanging arms cover the flanks from the
side: with the plates on the head, every camera yaw around the person sees a
marker within 45° of its normal (tested numerically and by rendering).

Body dimensions scale with the height H, after Winter, Biomechanics and Motor
Control of Human Movement, 4th ed., Figure 4.1 (fractions of H). Widths and
depths Winter does not give (trunk depth, limb radii) are set here as
documented fractions of H, for the look only: nothing but the arm lengths and
the shoulder positions enters the controller.
"""

import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
from pydrake.math import RigidTransform, RotationMatrix

from handover import frames
from handover.human import arm as human_arm
from handover.config import require, validate_tree
from handover.human.arm import HumanBodyConfig
from handover.utils import PACKAGE_NAME, models_dir

# Winter, Fig. 4.1: heights above the floor and widths, as fractions of H.
WINTER_CHIN_HEIGHT = 0.870
WINTER_CHEST_HEIGHT = 0.720  # nipple line
WINTER_HIP_HEIGHT = 0.530  # greater trochanter
WINTER_ANKLE_HEIGHT = 0.039
WINTER_HIP_WIDTH = 0.191
WINTER_FOOT_LENGTH = 0.152
WINTER_FOOT_WIDTH = 0.055
WINTER_FOREARM_LENGTH = human_arm.WINTER_FOREARM_LENGTH
WINTER_HAND_LENGTH = human_arm.WINTER_HAND_LENGTH
# Not in Winter's figure: for the look only (fractions of H).
TRUNK_DEPTH = 0.12
HEAD_DEPTH = 0.115
HEAD_WIDTH = 0.09
UPPER_ARM_RADIUS = 0.022
FOREARM_RADIUS = 0.018
LEG_RADIUS = 0.03
NECK_RADIUS = 0.03

# The faces, in the order of MarkerConfig.ids. "chest_left" is the chest V's
# plate on the person's left (+y_Ht); "left"/"right" are the head's sides.
MARKER_FACES = ("chest_left", "chest_right", "back_left", "back_right", "left", "right")
# Clearance between a marker plate and the surface it is on, m (no z-fighting).
MARKER_STANDOFF = 0.002
# The plate is thin: this fraction of its side.
MARKER_THICKNESS_FRACTION = 0.01
# White quiet zone around the black square, in marker bits, each side.
MARKER_QUIET_BITS = 1
# Texels per marker bit. The renderers point-sample each pixel, so a sharp
# edge lands on a pixel boundary whatever its sub-pixel position: edges along
# the pixel rows (an upright marker, a level camera) then err by up to 0.5 px,
# and a far person's depth by up to 9 cm. Bilinear filtering of a 4-texel-a-
# bit texture makes each edge a ramp a quarter of a bit wide (~1 px at 4 m),
# which keeps its sub-pixel position in the grey levels, as a real camera's
# optics and pixel integration do; its 50 % crossing is the edge. Measured on
# 1,400 random poses (tests/perception/test_aruco.py): the depth error's σ
# 1.3 -> 0.6 cm; poses missing ≤ 3 cm / 6 cm / 3° 2 % -> 0.07 %.
MARKER_TEXTURE_BIT_PIXELS = 4


@dataclass
class MarkerConfig:
    """The ArUco markers the person wears (YAML-loadable).

    Attributes:
        dictionary: an OpenCV ArUco dictionary name, e.g. "DICT_4X4_50".
        size: side of the black square (what cv2 pose estimation calls the marker
            length), m.
        ids: the marker id of each face, in the order of `MARKER_FACES`:
            chest_left, chest_right, back_left, back_right, left, right.
        v_angle_deg: the chest's (and back's) two plates form a ridge (a
            shallow "V" seen from above): each plate's normal is turned this
            far from the trunk's x (chest) or −x (back) towards its side, deg.
            Why: a single flat marker seen near face-on has a mirror pose
            that the aliased image cannot rule out (yaw errors of 15-25° at
            2-4 m); two plates at different angles are never coplanar, so the
            upright-trunk fit to both is well-posed at every frontal view.
    """

    dictionary: str = "DICT_4X4_50"
    size: float = 0.14
    ids: list[int] = field(default_factory=lambda: [0, 1, 2, 3, 4, 5])
    v_angle_deg: float = 25.0
    roll_deg: float = 0.0

    def validate(self) -> None:
        import cv2

        require(self.dictionary.startswith("DICT_") and hasattr(cv2.aruco, self.dictionary),
                "dictionary", self.dictionary, "an OpenCV ArUco dictionary name such as "
                "'DICT_4X4_50'")
        require(np.isfinite(self.size) and 0.02 <= self.size <= 0.3, "size", self.size,
                "a marker side in [0.02, 0.3] m")
        require(len(self.ids) == len(MARKER_FACES), "ids", self.ids,
                f"{len(MARKER_FACES)} ids, for {MARKER_FACES}")
        require(len(set(self.ids)) == len(self.ids), "ids", self.ids, "unique ids")
        n = aruco_dictionary(self.dictionary).bytesList.shape[0]
        require(all(0 <= int(i) < n for i in self.ids), "ids", self.ids,
                f"ids in [0, {n}) for {self.dictionary}")
        require(np.isfinite(self.v_angle_deg) and 10.0 <= self.v_angle_deg <= 40.0,
                "v_angle_deg", self.v_angle_deg, "an angle in [10, 40] deg")
        require(np.isfinite(self.roll_deg) and 0.0 <= self.roll_deg <= 30.0,
                "roll_deg", self.roll_deg, "an angle in [0, 30] deg")


@dataclass
class HumanModelConfig:
    """The coworker as the cameras and Meshcat see them (YAML-loadable).

    Attributes:
        body: anthropometry (also sets the arm model).
        markers: the ArUco markers.
        name: the model instance name in the geometry plant.
    """

    body: HumanBodyConfig = field(default_factory=HumanBodyConfig)
    markers: MarkerConfig = field(default_factory=MarkerConfig)
    name: str = "human"

    def validate(self) -> None:
        require(self.name.isidentifier(), "name", self.name, "an identifier")
        plate = plate_extent(self.markers)
        require(plate < HEAD_DEPTH * self.body.height_m * 1.2, "markers.size",
                self.markers.size, "a marker whose plate fits the side of the head "
                f"(< {HEAD_DEPTH * self.body.height_m * 1.2:.3f} m with its border)")
        d = body_dimensions(self.body)
        half_span = (plate_extent(self.markers)
                     * math.cos(math.radians(self.markers.v_angle_deg)))
        # A plate may overhang the trunk's side by an upper arm's radius: it
        # sits in front of the chest, clear of the arm hanging beside it.
        limit = 0.5 * d.trunk_width + UPPER_ARM_RADIUS
        require(half_span <= limit, "markers.size", self.markers.size,
                f"two plates side by side across the chest (each {half_span:.3f} m wide at "
                f"{self.markers.v_angle_deg}°; at most {limit:.3f} m for a trunk "
                f"{d.trunk_width:.3f} m wide)")


class BodyDimensions(NamedTuple):
    """Derived dimensions of the body, m. Heights are above the floor."""

    height: float
    shoulder_height: float
    shoulder_width: float
    chest_height: float
    hip_height: float
    ankle_height: float
    chin_height: float
    trunk_width: float
    trunk_depth: float
    head_depth: float
    head_width: float
    head_height: float
    hip_width: float
    foot_length: float
    foot_width: float
    upper_arm_radius: float
    forearm_radius: float
    forearm_length: float
    hand_length: float
    leg_radius: float
    neck_radius: float


def body_dimensions(body: HumanBodyConfig) -> BodyDimensions:
    """The body's dimensions from its height (Winter Fig. 4.1, plus the look-only fractions)."""
    H = body.height_m
    w = body.shoulder_width_m()
    r_arm = UPPER_ARM_RADIUS * H
    return BodyDimensions(
        height=H,
        shoulder_height=body.shoulder_height_m(),
        shoulder_width=w,
        chest_height=WINTER_CHEST_HEIGHT * H,
        hip_height=WINTER_HIP_HEIGHT * H,
        ankle_height=WINTER_ANKLE_HEIGHT * H,
        chin_height=WINTER_CHIN_HEIGHT * H,
        # The trunk stops short of the hanging arms (centred at ± w/2).
        trunk_width=max(w - 2.0 * r_arm - 0.02, 0.5 * w),
        trunk_depth=TRUNK_DEPTH * H,
        head_depth=HEAD_DEPTH * H,
        head_width=HEAD_WIDTH * H,
        head_height=(1.0 - WINTER_CHIN_HEIGHT) * H,
        hip_width=WINTER_HIP_WIDTH * H,
        foot_length=WINTER_FOOT_LENGTH * H,
        foot_width=WINTER_FOOT_WIDTH * H,
        upper_arm_radius=r_arm,
        forearm_radius=FOREARM_RADIUS * H,
        forearm_length=WINTER_FOREARM_LENGTH * H,
        hand_length=WINTER_HAND_LENGTH * H,
        leg_radius=LEG_RADIUS * H,
        neck_radius=NECK_RADIUS * H)


# --- ArUco -------------------------------------------------------------------

def aruco_dictionary(name: str):
    """The cv2.aruco dictionary of this name (e.g. "DICT_4X4_50")."""
    import cv2

    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))


def plate_scale(dictionary: str) -> float:
    """Side of the white plate / side of the black square (the quiet zone included)."""
    bits = aruco_dictionary(dictionary).markerSize + 2  # data bits + the black border
    return (bits + 2 * MARKER_QUIET_BITS) / bits


def plate_extent(markers: MarkerConfig) -> float:
    """Width (= height) of a marker's plate, rolled by `roll_deg` in its plane, m."""
    a = math.radians(markers.roll_deg)
    return markers.size * plate_scale(markers.dictionary) * (math.cos(a) + math.sin(a))


def marker_corners_M(size: float) -> np.ndarray:
    """The black square's corners in M, OpenCV's order (TL, TR, BR, BL); (4, 3), m.

    These are the object points of cv2.solvePnP(..., flags=SOLVEPNP_IPPE_SQUARE).
    """
    h = 0.5 * size
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


class MarkerPose(NamedTuple):
    """One row of the marker table."""

    id: int
    face: str  # one of MARKER_FACES
    X_HtM: RigidTransform  # the marker frame in the trunk frame
    size: float  # side of the black square, m


def marker_corners_Ht(row: MarkerPose) -> np.ndarray:
    """A marker's corners in the trunk frame, OpenCV's order; (4, 3), m."""
    return row.X_HtM.multiply(marker_corners_M(row.size).T).T


def _R_from_normal(n_Ht: np.ndarray, roll: float = 0.0) -> RotationMatrix:
    """R_HtM for a marker facing n (z_M = n), upright (y_M = z_Ht, x_M = y_M × z_M)
    then turned by `roll` (rad) about z_M."""
    z = np.asarray(n_Ht, dtype=float)
    y = np.array([0.0, 0.0, 1.0])
    return RotationMatrix(np.column_stack([np.cross(y, z), y, z])) @ RotationMatrix.MakeZRotation(
        roll)


def marker_table(config: HumanModelConfig) -> tuple[MarkerPose, ...]:
    """THE marker table: every marker's id and pose X_HtM in the trunk frame.

    Chest and back: two plates each, at chest height (Winter's nipple line),
    forming a ridge along the trunk's centre line (`chest_ridge`): each
    plate's outer edge touches the trunk's face, its normal is turned
    `markers.v_angle_deg` towards its side. Left and right: on plates over
    the ears, at the head's centre.
    """
    d = body_dimensions(config.body)
    chest_z = d.chest_height - d.shoulder_height
    head_z = d.chin_height + 0.5 * d.head_height - d.shoulder_height
    side = 0.5 * d.head_width + head_plate_thickness(config) + MARKER_STANDOFF
    plate = plate_extent(config.markers)
    front = 0.5 * d.trunk_depth + MARKER_STANDOFF
    c, s = math.cos(math.radians(config.markers.v_angle_deg)), math.sin(
        math.radians(config.markers.v_angle_deg))
    # A plate's centre is half a plate from the ridge, along the plate.
    x_c, y_c = front + 0.5 * plate * s, 0.5 * plate * c
    placements = {
        "chest_left": ([c, s, 0.0], [x_c, y_c, chest_z]),
        "chest_right": ([c, -s, 0.0], [x_c, -y_c, chest_z]),
        "back_left": ([-c, s, 0.0], [-x_c, y_c, chest_z]),
        "back_right": ([-c, -s, 0.0], [-x_c, -y_c, chest_z]),
        "left": ([0.0, 1.0, 0.0], [0.0, side, head_z]),
        "right": ([0.0, -1.0, 0.0], [0.0, -side, head_z]),
    }
    rows = []
    for face, marker_id in zip(MARKER_FACES, config.markers.ids):
        n, p = placements[face]
        R = _R_from_normal(n, math.radians(config.markers.roll_deg))
        rows.append(MarkerPose(int(marker_id), face, RigidTransform(R, p), config.markers.size))
    return tuple(rows)


class MarkerView(NamedTuple):
    """What the NMPC keeps in the camera's image at handover range (not in
    the paper; `nmpc.TaskWeights.marker_in_view`)."""

    p_HtC: np.ndarray  # the centre between the chest's two plates, in Ht, m
    radius: float  # the ball about p_HtC kept inside the FoV, m


def chest_marker_view(config: HumanModelConfig) -> MarkerView:
    """The chest markers as a ball for the FoV: the centre of the two chest
    plates (`marker_table`) and the radius of one plate's circumscribed
    circle (its quiet zone included).

    Why this ball: a plate is wholly in the image only if all of it is, and
    ArUco detects nothing less. When the ball is inside the image, the
    vertical extent of both plates is, and of the two plates (each reaching
    from the centre line to one side), the one that points towards the
    image's centre is wholly inside: at least one marker can be detected.
    """
    chest = [m.X_HtM.translation() for m in marker_table(config)
             if m.face.startswith("chest")]
    return MarkerView(np.mean(chest, axis=0), plate_extent(config.markers) / math.sqrt(2.0))


def head_plate_thickness(config: HumanModelConfig) -> float:
    """Thickness of the ear plates that carry the side markers, m."""
    return 0.01 * config.body.height_m


def marker_image(dictionary: str, marker_id: int) -> np.ndarray:
    """The marker's texture: cv2.aruco.generateImageMarker with a white quiet zone.

    Returns a (N, N) uint8 image, N = (bits + 2 quiet bits) × MARKER_TEXTURE_BIT_PIXELS.
    """
    import cv2

    aruco = aruco_dictionary(dictionary)
    bits = aruco.markerSize + 2
    px = MARKER_TEXTURE_BIT_PIXELS
    inner = cv2.aruco.generateImageMarker(aruco, int(marker_id), bits * px, borderBits=1)
    q = MARKER_QUIET_BITS * px
    return cv2.copyMakeBorder(inner, q, q, q, q, cv2.BORDER_CONSTANT, value=255)


def _marker_obj_text(texture_name: str, thickness: float) -> str:
    """A unit plate: front face (z = 0, normal +z) textured, the rest white.

    UVs: the front face maps the whole image, upright for a viewer on +z (image
    top at +y); every other face samples the image's white corner.
    """
    h, t = 0.5, thickness
    v = [(-h, -h, 0), (h, -h, 0), (h, h, 0), (-h, h, 0),
         (-h, -h, -t), (h, -h, -t), (h, h, -t), (-h, h, -t)]
    lines = ["# ArUco marker plate, generated by handover.human.body",
             f"mtllib {texture_name.replace('.png', '.mtl')}"]
    lines += [f"v {x:.6f} {y:.6f} {z:.6f}" for x, y, z in v]
    lines += ["vt 0 0", "vt 1 0", "vt 1 1", "vt 0 1", "vt 0.001 0.999"]
    lines += ["vn 0 0 1", "vn 0 0 -1", "vn 1 0 0", "vn -1 0 0", "vn 0 1 0", "vn 0 -1 0"]
    lines += ["usemtl marker"]
    lines += ["f 1/1/1 2/2/1 3/3/1", "f 1/1/1 3/3/1 4/4/1"]
    w = 5  # the white corner texel
    for (a, b, c, d), n in [((6, 5, 8, 7), 2), ((2, 6, 7, 3), 3), ((5, 1, 4, 8), 4),
                            ((4, 3, 7, 8), 5), ((5, 6, 2, 1), 6)]:
        lines += [f"f {a}/{w}/{n} {b}/{w}/{n} {c}/{w}/{n}", f"f {a}/{w}/{n} {c}/{w}/{n} {d}/{w}/{n}"]
    return "\n".join(lines) + "\n"


def write_marker_assets(folder: Path, dictionary: str, marker_id: int) -> Path:
    """Writes marker_<id>.png/.mtl/.obj into `folder`; returns the .obj path."""
    import cv2

    folder.mkdir(parents=True, exist_ok=True)
    stem = f"marker_{int(marker_id)}"
    # Three channels: RenderEngineGl drops one-channel textures (the marker
    # renders white); RenderEngineVtk renders both the same.
    cv2.imwrite(str(folder / f"{stem}.png"),
                cv2.cvtColor(marker_image(dictionary, marker_id), cv2.COLOR_GRAY2BGR))
    (folder / f"{stem}.mtl").write_text(
        "# ArUco marker material, generated by handover.human.body\n"
        "newmtl marker\nKa 1 1 1\nKd 1 1 1\nKs 0 0 0\nNs 1\nillum 1\n"
        f"map_Kd {stem}.png\n")
    obj = folder / f"{stem}.obj"
    obj.write_text(_marker_obj_text(f"{stem}.png", MARKER_THICKNESS_FRACTION))
    return obj


def shipped_markers_dir(dictionary: str) -> Path:
    """models/human/markers/<dictionary>/, where the shipped marker meshes live."""
    return models_dir() / "human" / "markers" / dictionary


def marker_mesh_uri(dictionary: str, marker_id: int) -> str:
    """The URI of a marker plate mesh: shipped under models/ if there, else generated.

    Markers not shipped (another dictionary or id) are generated once into a
    cache folder ($HANDOVER_CACHE or ~/.cache/handover/markers/<dictionary>/).
    """
    shipped = shipped_markers_dir(dictionary) / f"marker_{int(marker_id)}.obj"
    if shipped.is_file():
        return f"package://{PACKAGE_NAME}/human/markers/{dictionary}/{shipped.name}"
    cache = Path(os.environ.get("HANDOVER_CACHE", Path.home() / ".cache" / "handover"))
    folder = cache / "markers" / dictionary
    obj = folder / f"marker_{int(marker_id)}.obj"
    if not obj.is_file():
        obj = write_marker_assets(folder, dictionary, marker_id)
    return obj.resolve().as_uri()


# --- the SDF model -----------------------------------------------------------

_SKIN = "0.87 0.72 0.60 1"
_SHIRT = "0.20 0.35 0.65 1"
_TROUSERS = "0.25 0.25 0.28 1"
_SHOES = "0.10 0.10 0.10 1"
_BAND = "0.15 0.15 0.15 1"


def _pose(xyz, rpy=(0.0, 0.0, 0.0)) -> str:
    return " ".join(f"{v:.12g}" for v in (*xyz, *rpy))


def _visual(name, pose, geometry, rgba=None) -> str:
    material = f"<material><diffuse>{rgba}</diffuse></material>" if rgba else ""
    return (f'      <visual name="{name}"><pose>{pose}</pose>'
            f"<geometry>{geometry}</geometry>{material}</visual>\n")


def _box(x, y, z) -> str:
    return f"<box><size>{x:.6f} {y:.6f} {z:.6f}</size></box>"


def _cylinder(radius, length) -> str:
    return f"<cylinder><radius>{radius:.6f}</radius><length>{length:.6f}</length></cylinder>"


def _rpy_of(R: RotationMatrix) -> tuple[float, float, float]:
    from pydrake.math import RollPitchYaw

    return tuple(RollPitchYaw(R).vector())


def link_name(side: str, segment: str) -> str:
    """Names in the SDF: link_name("right", "upper_arm") = "right_upper_arm"."""
    return f"{side}_{segment}"


def joint_name(side: str, joint: str) -> str:
    """joint_name("left", "shoulder") = "left_shoulder", "elbow" likewise."""
    return f"{side}_{joint}"


def _rod_inertial(mass: float, com: float, length: float, radius: float) -> str:
    """The arm link's Winter mass at its Winter centre of mass (x along the link),
    with a uniform rod's inertia: the masses make the plant's gravity forces
    those of `human_arm` (tested), the inertia is only plausible."""
    i_axial = 0.5 * mass * radius ** 2
    i_cross = mass * (3 * radius ** 2 + length ** 2) / 12.0
    return (f"      <inertial><pose>{_pose((com, 0.0, 0.0))}</pose><mass>{mass:.12g}</mass>"
            f"<inertia><ixx>{i_axial:.12g}</ixx><iyy>{i_cross:.12g}</iyy>"
            f"<izz>{i_cross:.12g}</izz><ixy>0</ixy><ixz>0</ixz><iyz>0</iyz></inertia>"
            "</inertial>\n")


def human_sdf(config: HumanModelConfig) -> str:
    """The SDF of the body: a floating trunk (frame Ht) and per side a revolute
    shoulder and elbow whose angles are q_h of `human_arm` (q = 0: arm forward
    along x_Hs; axes z_Hs). Visual geometry only (no collision): the plant holding
    it is a geometry holder. The arm links carry Winter's masses at Winter's
    centres of mass, so the plant's gravity forces can check `human_arm`; the
    trunk's 1 kg is a placeholder (it is never simulated).
    """
    validate_tree(config)
    d = body_dimensions(config.body)
    arm = config.body.arm()
    H = d.height
    sh = d.shoulder_height
    out = ['<?xml version="1.0"?>\n<sdf version="1.9">\n',
           f'  <model name="{config.name}">\n',
           '    <link name="trunk">\n',
           "      <inertial><mass>1.0</mass></inertial>\n"]
    trunk_h = sh - d.hip_height
    out.append(_visual("torso", _pose((0, 0, -0.5 * trunk_h)),
                       _box(d.trunk_depth, d.trunk_width, trunk_h), _SHIRT))
    # Shoulder caps bridge the trunk and the arms.
    for side in frames.SIDES:
        y = frames.p_HtHs(side, config.body.shoulder_width_m())[1]
        out.append(_visual(f"{side}_shoulder_cap", _pose((0, y, 0)),
                           f"<sphere><radius>{d.upper_arm_radius * 1.15:.6f}</radius></sphere>",
                           _SHIRT))
    neck_len = d.chin_height - sh + 0.02 * H
    out.append(_visual("neck", _pose((0, 0, 0.5 * neck_len)),
                       _cylinder(d.neck_radius, neck_len), _SKIN))
    head_z = d.chin_height + 0.5 * d.head_height - sh
    out.append(_visual("head", _pose((0, 0, head_z)),
                       f"<ellipsoid><radii>{0.5 * d.head_depth:.6f} {0.5 * d.head_width:.6f} "
                       f"{0.5 * d.head_height:.6f}</radii></ellipsoid>", _SKIN))
    # The ear plates (a head band) that carry the side markers.
    plate_side = plate_extent(config.markers)
    t = head_plate_thickness(config)
    for side, sign in (("left", 1.0), ("right", -1.0)):
        out.append(_visual(f"{side}_ear_plate",
                           _pose((0, sign * (0.5 * d.head_width + 0.5 * t), head_z)),
                           _box(plate_side * 1.05, t, plate_side * 1.05), _BAND))
    out.append(_visual("head_band", _pose((0, 0, head_z + 0.25 * d.head_height)),
                       _box(0.25 * d.head_depth, d.head_width + 2 * t, 0.01 * H), _BAND))
    # Legs (one cylinder hip to ankle each) and feet, fixed to the trunk: the
    # walker glides, which is all (5) models.
    leg_len = d.hip_height - d.ankle_height
    for side, sign in (("left", 1.0), ("right", -1.0)):
        y = sign * 0.25 * d.hip_width
        out.append(_visual(f"{side}_leg", _pose((0, y, d.ankle_height + 0.5 * leg_len - sh)),
                           _cylinder(d.leg_radius, leg_len), _TROUSERS))
        out.append(_visual(f"{side}_foot",
                           _pose((0.25 * d.foot_length, y, 0.5 * d.ankle_height - sh)),
                           _box(d.foot_length, d.foot_width, d.ankle_height), _SHOES))
    # The chest's and back's ridges: a block behind each V plate, down into
    # the torso, so the plates do not float.
    plate_side = config.markers.size * plate_scale(config.markers.dictionary)
    depth = plate_extent(config.markers) * math.sin(math.radians(config.markers.v_angle_deg)) + 0.01
    t = plate_side * MARKER_THICKNESS_FRACTION
    for row in marker_table(config):
        if row.face.startswith(("chest", "back")):
            X = row.X_HtM @ RigidTransform([0.0, 0.0, -t - 0.5 * depth])
            out.append(_visual(f"{row.face}_mount",
                               _pose(X.translation(), _rpy_of(X.rotation())),
                               _box(plate_side, plate_side, depth), _BAND))
    # Markers: thin textured plates, posed from THE marker table.
    for row in marker_table(config):
        uri = marker_mesh_uri(config.markers.dictionary, row.id)
        s = row.size * plate_scale(config.markers.dictionary)
        pose = _pose(row.X_HtM.translation(), _rpy_of(row.X_HtM.rotation()))
        out.append(f'      <visual name="marker_{row.face}_{row.id}"><pose>{pose}</pose>'
                   f"<geometry><mesh><uri>{uri}</uri><scale>{s:.6f} {s:.6f} {s:.6f}</scale>"
                   "</mesh></geometry></visual>\n")
    out.append("    </link>\n")

    # The arms: shoulder frame Hs = (R_HtHs, p_HtHs), rpy (π/2, 0, 0) (DESIGN.md).
    rpy_Hs = _rpy_of(RotationMatrix(frames.R_HtHs))
    for side in frames.SIDES:
        upper, fore = link_name(side, "upper_arm"), link_name(side, "forearm")
        p = frames.p_HtHs(side, config.body.shoulder_width_m())
        out.append(f'    <link name="{upper}">\n'
                   f'      <pose relative_to="trunk">{_pose(p, rpy_Hs)}</pose>\n'
                   + _rod_inertial(arm.m1, arm.c1, arm.a1, d.upper_arm_radius))
        out.append(_visual("upper_arm", _pose((0.5 * arm.a1, 0, 0), (0, np.pi / 2, 0)),
                           _cylinder(d.upper_arm_radius, arm.a1), _SHIRT))
        out.append(_visual("elbow", _pose((arm.a1, 0, 0)),
                           f"<sphere><radius>{d.forearm_radius * 1.2:.6f}</radius></sphere>",
                           _SHIRT))
        out.append("    </link>\n")
        out.append(f'    <joint name="{joint_name(side, "shoulder")}" type="revolute">\n'
                   f"      <parent>trunk</parent><child>{upper}</child>\n"
                   "      <axis><xyz>0 0 1</xyz></axis>\n    </joint>\n")
        out.append(f'    <link name="{fore}">\n'
                   f'      <pose relative_to="{upper}">{_pose((arm.a1, 0, 0))}</pose>\n'
                   + _rod_inertial(arm.m2, arm.c2, arm.a2, d.forearm_radius))
        out.append(_visual("forearm", _pose((0.5 * d.forearm_length, 0, 0), (0, np.pi / 2, 0)),
                           _cylinder(d.forearm_radius, d.forearm_length), _SKIN))
        out.append(_visual("hand", _pose((d.forearm_length + 0.45 * d.hand_length, 0, 0)),
                           _box(0.9 * d.hand_length, 0.45 * d.hand_length, 0.2 * d.hand_length),
                           _SKIN))
        out.append("    </link>\n")
        out.append(f'    <frame name="{side}_grasp" attached_to="{fore}">'
                   f"<pose>{_pose((arm.a2, 0, 0))}</pose></frame>\n")
        out.append(f'    <joint name="{joint_name(side, "elbow")}" type="revolute">\n'
                   f"      <parent>{upper}</parent><child>{fore}</child>\n"
                   "      <axis><xyz>0 0 1</xyz></axis>\n    </joint>\n")
    out.append("  </model>\n</sdf>\n")
    return "".join(out)


def AddHumanModel(plant, config: HumanModelConfig):
    """Parses the body into `plant` (not finalized); returns its ModelInstanceIndex."""
    from pydrake.multibody.parsing import Parser

    from handover.utils import ConfigureParser

    parser = Parser(plant)
    ConfigureParser(parser)
    (instance,) = parser.AddModelsFromString(human_sdf(config), "sdf")
    return instance
