"""The musculoskeletal model as a USD asset: writer and loader of ``assets/usd/gaitwarp_model.usda``.

The asset carries two views of the same model:

* the **interchange view**, standard UsdPhysics / UsdGeom schemas that Newton's ``ModelBuilder.add_usd``,
  PhysX and DCC tools read (float32 precision, joint limits in degrees, as UsdPhysics prescribes);
* the **exact view**, ``gaitwarp:`` custom attributes in float64 (radians) from which
  :func:`load_usd_asset` rebuilds the :class:`~gaitwarp.sim.spec.MusculoskeletonSpec` bit for bit.

The loader reads the exact view and checks that the interchange view agrees with it to float32 precision,
so an edit to only one of the two views (e.g. a joint limit changed in a DCC tool) raises
:class:`~gaitwarp.sim.source_xml.ModelFileError` instead of being silently ignored.

Stage metadata: ``upAxis = "Y"``, ``metersPerUnit = 1``, ``kilogramsPerUnit = 1``, ``defaultPrim = "Human"``.
Units everywhere: metres, kilograms, seconds, radians (``gaitwarp:``) / degrees (``physics:*Limit``), newtons.

Schema (B bodies, M muscles, W_m waypoints of muscle m, C condition rows)::

    /Human                                  Xform, defaultPrim
        gaitwarp:schemaVersion      int          1
        gaitwarp:bodyOrder          token[B]     body names in spec order (parents first)
        gaitwarp:muscleOrder        token[M]     muscle names in spec order
    /Human/Bodies/<body>                    Xform + PhysicsRigidBodyAPI + PhysicsMassAPI
                                            (+ PhysicsArticulationRootAPI on the root body)
        xformOp:translate           double3      body origin in world at the zero pose [m]
        xformOp:orient              quatd        body orientation in world at the zero pose
        physics:mass                float        [kg]
        physics:centerOfMass        point3f      (0, 0, 0): the COM is the body origin
        physics:diagonalInertia     float3       principal moments [kg m^2]
        physics:principalAxes       quatf        principal axes in the body frame
        gaitwarp:mass               double       [kg]
        gaitwarp:inertia            matrix3d     inertia about the COM in the body frame [kg m^2]
        gaitwarp:boxSize            double3      full box edge lengths along the body axes [m]
        gaitwarp:contact            bool         the body collides with the ground (feet)
    /Human/Bodies/<body>/Box                Cube (size 1, xformOp:scale = box size); PhysicsCollisionAPI only
                                            when gaitwarp:contact, otherwise a visual shape
    /Human/Joints/<body>                    the joint from the body's parent to <body>:
                                            root: typeless prim (floating base, see below);
                                            ball: PhysicsJoint (generic D6) + PhysicsLimitAPI:transX/Y/Z (locked,
                                            low > high) and :rotX/Y/Z (limits in degrees);
                                            revolute: PhysicsRevoluteJoint
        physics:body0 / body1       rel          parent body / <body>
        physics:localPos0/Rot0      point3f/quatf joint frame in the parent body frame
        physics:localPos1/Rot1      point3f/quatf joint frame in the child body frame
        physics:collisionEnabled    bool         false: a parent and its child never collide
        physics:axis                token        revolute: X, Y or Z (frames rotated so the axis is X when
                                                 the model axis is not +X, +Y or +Z)
        physics:lowerLimit/upperLimit float      revolute limits [deg]
        gaitwarp:jointType          token        free | ball | revolute
        gaitwarp:position           double3      joint origin in world at the zero pose [m]; the joint frame
                                                 is world-aligned there
        gaitwarp:axis               double3      revolute axis in the joint frame (unit), zero otherwise
        gaitwarp:lower / upper      double3      limits per rotational DoF [rad] (ball x, y, z; revolute: [0])
        gaitwarp:kp                 double3      PD stiffness per rotational DoF [N m/rad]
        gaitwarp:damping            double       passive joint damping [N m s/rad]
        gaitwarp:bvh                string       BVH joint the body follows ("" if none)
    /Human/Muscles/<muscle>                 BasisCurves (linear, one curve through the waypoints)
        points                      point3f[W_m] waypoint world positions at the zero pose (display) [m]
        gaitwarp:waypointPositions  double3[W_m] the same, exact [m]
        gaitwarp:waypointBodies     token[W_m]   body each waypoint is attached to (a token list, not a
                                                 relationship: consecutive waypoints often share a body and
                                                 relationship targets cannot repeat)
        gaitwarp:f0                 double       maximum isometric force [N]
        gaitwarp:lm / lt            double       optimal fibre / tendon slack length, fractions of l_mt0
        gaitwarp:pennation          double       pennation angle at optimal fibre length [rad]
        gaitwarp:lmax               double       lmax of the source file
        gaitwarp:type1Fraction      double       slow-twitch fibre fraction
        gaitwarp:lengthRatioRange   double2      muscle_length (contracture) range, (1, 1) if none
        gaitwarp:lengthRatioGroup   string       its muscle group ("" if none)
        gaitwarp:forceRatioRange    double2      muscle_force (weakness) range, (1, 1) if none
        gaitwarp:forceRatioGroup    string       its muscle group ("" if none)
    /Human/Conditions                       Scope
        gaitwarp:order              token[C]     "<kind>:<name>" of every condition_ranges.csv row, in order;
                                                 a muscle row's range lives on its muscle prim
        gaitwarp:<kind>:<name>      double2      (lower, upper) of a gait/skeleton/torsion row
        gaitwarp:<kind>:<name>:group string      its group (only when not empty)

Ranges and all ``gaitwarp:`` numbers are double precision (not float2) so that values such as 0.72 round-trip
exactly.

Floating base: the root body has no physics joint. UsdPhysics has no free joint; a floating articulation is
an articulation whose root body is not jointed to the world. Newton's importer
(``newton/_src/usd/_articulations.py``) then adds the base joint itself: ``add_usd(floating=None or True)``
gives a free joint (``floating=False`` welds the root to the world).
"""

from __future__ import annotations

import math
import os
import re
import tempfile

import numpy as np

from .rotations import matrix_to_quat, quat_conj, quat_mul, quat_rotate
from .source_xml import ModelFileError
from .spec import JOINT_DOF_COUNT, ConditionRange, JointType, MusculoskeletonSpec

SCHEMA_VERSION = 1
"""Version of the layout above, stored as ``gaitwarp:schemaVersion`` on ``/Human``."""

ROOT_PATH = "/Human"
BODIES_PATH = ROOT_PATH + "/Bodies"
JOINTS_PATH = ROOT_PATH + "/Joints"
MUSCLES_PATH = ROOT_PATH + "/Muscles"
CONDITIONS_PATH = ROOT_PATH + "/Conditions"

_JOINT_TOKENS = {JointType.FREE: "free", JointType.BALL: "ball", JointType.REVOLUTE: "revolute"}
_TOKEN_JOINTS = {v: k for k, v in _JOINT_TOKENS.items()}
_MUSCLE_KINDS = {"muscle_length": "lengthRatio", "muscle_force": "forceRatio"}
_MUSCLE_PARAMS = (  # (spec field, attribute)
    ("muscle_f0", "f0"), ("muscle_lm", "lm"), ("muscle_lt", "lt"), ("muscle_pennation", "pennation"),
    ("muscle_lmax", "lmax"), ("muscle_type1_fraction", "type1Fraction"),
)
_ROT_DOFS = ("rotX", "rotY", "rotZ")
_TRANS_DOFS = ("transX", "transY", "transZ")
_COORDINATE_AXES = {"X": np.array([1.0, 0.0, 0.0]), "Y": np.array([0.0, 1.0, 0.0]), "Z": np.array([0.0, 0.0, 1.0])}

# Agreement required between the float32 interchange view and the float64 exact view.
_POSITION_TOL = 1e-5
"""[m]"""
_ANGLE_TOL_DEG = 1e-3
"""[deg]"""
_AXIS_TOL = 1e-5
"""unit-vector components"""
_REL_TOL = 1e-5
"""relative, for mass and inertia"""


def default_asset_path() -> str:
    """Path of the model asset: ``$GAITWARP_ASSET`` if set, else ``<repo>/assets/usd/gaitwarp_model.usda``."""
    env = os.environ.get("GAITWARP_ASSET")
    if env:
        return env
    package_dir = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # .../gaitwarp
    return os.path.join(os.path.dirname(package_dir), "assets", "usd", "gaitwarp_model.usda")


# ---------------------------------------------------------------------------------------------------------------
# Rotations (quaternions x, y, z, w as in the spec)
# ---------------------------------------------------------------------------------------------------------------


def _quat_from_x_to(axis: np.ndarray) -> np.ndarray:
    """Shortest-arc rotation taking +X onto the unit vector ``axis``."""
    x = _COORDINATE_AXES["X"]
    c = float(np.dot(x, axis))
    if c < -1.0 + 1e-12:
        return np.array([0.0, 1.0, 0.0, 0.0])  # half turn about Y
    v = np.cross(x, axis)
    q = np.array([v[0], v[1], v[2], 1.0 + c])
    return q / np.linalg.norm(q)


def _revolute_frame(axis: np.ndarray) -> tuple[str, np.ndarray]:
    """UsdPhysics axis token and the rotation of the joint frame that makes the model axis that token."""
    for token, e in _COORDINATE_AXES.items():
        if np.array_equal(axis, e):
            return token, np.array([0.0, 0.0, 0.0, 1.0])
    return "X", _quat_from_x_to(axis)


def _principal_inertia(inertia: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Principal moments and principal axes (quaternion in the body frame) of a symmetric inertia."""
    if np.count_nonzero(inertia - np.diag(np.diag(inertia))) == 0:
        return np.diag(inertia).copy(), np.array([0.0, 0.0, 0.0, 1.0])
    moments, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0.0:
        axes[:, 2] *= -1.0
    return moments, matrix_to_quat(axes)


# ---------------------------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------------------------


def _check_writable(spec: MusculoskeletonSpec) -> None:
    from pxr import Sdf

    for kind, names in (("body", spec.body_name), ("muscle", spec.muscle_name)):
        for name in names:
            if not Sdf.Path.IsValidIdentifier(name):
                raise ValueError(f"{kind} name {name!r} is not a valid USD prim name (letters, digits, '_')")
        if len(set(names)) != len(names):
            raise ValueError(f"{kind} names are not unique")
    if spec.body_count == 0 or spec.joint_type[0] != JointType.FREE:
        raise NotImplementedError("the USD asset needs a floating base: body 0 with a free joint")
    for i in range(1, spec.body_count):
        jtype = JointType(spec.joint_type[i])
        if jtype == JointType.FREE:
            raise NotImplementedError(f"body {spec.body_name[i]!r}: only the root may have a free joint")
        if not 0 <= spec.body_parent[i] < i:
            raise ValueError(f"body {spec.body_name[i]!r}: parent {spec.body_parent[i]} is not a body before it")
        if jtype == JointType.BALL and np.any(spec.joint_lower[i] >= spec.joint_upper[i]):
            # UsdPhysics reads lower >= upper as a locked axis: Newton would drop the DoF.
            raise NotImplementedError(f"body {spec.body_name[i]!r}: a ball joint axis with lower >= upper "
                                      f"({spec.joint_lower[i]}, {spec.joint_upper[i]}) cannot be a D6 axis")
    for i in range(spec.body_count):
        ndof = JOINT_DOF_COUNT[JointType(spec.joint_type[i])] if i else 0
        extra = np.concatenate([spec.joint_lower[i, ndof:], spec.joint_upper[i, ndof:], spec.joint_kp[i, ndof:]])
        if np.any(extra != 0.0):
            raise ValueError(f"body {spec.body_name[i]!r}: joint_lower/upper/kp entries past its {ndof} DoF must be 0")
        if spec.joint_type[i] == JointType.REVOLUTE:
            if abs(np.linalg.norm(spec.joint_axis[i]) - 1.0) > 1e-9:
                raise ValueError(f"body {spec.body_name[i]!r}: joint_axis {spec.joint_axis[i]} is not a unit vector")
        elif np.any(spec.joint_axis[i] != 0.0):
            raise ValueError(f"body {spec.body_name[i]!r}: joint_axis must be 0 for a non-revolute joint")
    keys = [(r.kind, r.name) for r in spec.condition_ranges]
    if len(set(keys)) != len(keys):
        raise ValueError("condition_ranges has duplicate (kind, name) entries")
    for r in spec.condition_ranges:
        if r.kind in _MUSCLE_KINDS:
            if r.name not in spec.muscle_name:
                raise ValueError(f"condition {r.kind}:{r.name}: unknown muscle")
        elif r.kind not in ("gait", "skeleton", "torsion"):
            raise ValueError(f"condition kind {r.kind!r} is not one of gait, skeleton, torsion, "
                             f"{', '.join(_MUSCLE_KINDS)}")
        elif not Sdf.Path.IsValidNamespacedIdentifier(f"{r.kind}:{r.name}"):
            raise ValueError(f"condition {r.kind}:{r.name} is not a valid USD attribute name")


def _custom(prim, name: str, type_name, value) -> None:
    prim.CreateAttribute(f"gaitwarp:{name}", type_name, custom=True).Set(value)


def write_usd_asset(spec: MusculoskeletonSpec, path: str) -> None:
    """Writes the model as an ASCII USD stage (``.usda``), atomically, in the layout of this module's docstring.

    Args:
        spec: The model, e.g. from :func:`gaitwarp.sim.source_xml.read_source_model`.
        path: Output file; must end in ``.usda``. Written to a temporary file in the same folder, then renamed.

    Raises:
        ValueError: A name that is not a valid USD identifier, or a broken body tree.
        NotImplementedError: A model that this layout cannot express (no floating base, a locked ball axis).
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdPhysics, Vt

    path = os.fspath(path)
    if not path.endswith(".usda"):
        raise ValueError(f"{path}: the asset must be an ASCII USD file ending in .usda")
    _check_writable(spec)
    T = Sdf.ValueTypeNames

    stage = Usd.Stage.CreateInMemory()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    UsdPhysics.SetStageKilogramsPerUnit(stage, 1.0)
    human = UsdGeom.Xform.Define(stage, ROOT_PATH).GetPrim()
    stage.SetDefaultPrim(human)
    stage.SetMetadata("comment", "gaitwarp musculoskeletal model; written by scripts/convert_model.py "
                      "(schema: gaitwarp/sim/usd_asset.py)")
    _custom(human, "schemaVersion", T.Int, SCHEMA_VERSION)
    _custom(human, "bodyOrder", T.TokenArray, Vt.TokenArray(spec.body_name))
    _custom(human, "muscleOrder", T.TokenArray, Vt.TokenArray(spec.muscle_name))

    # Bodies: siblings in world space at the zero pose, as UsdPhysics expects (no body nesting).
    UsdGeom.Scope.Define(stage, BODIES_PATH)
    body_paths = []
    for i, name in enumerate(spec.body_name):
        pos, quat = spec.body_xform[i, :3], spec.body_xform[i, 3:]
        xform = UsdGeom.Xform.Define(stage, f"{BODIES_PATH}/{name}")
        prim = xform.GetPrim()
        body_paths.append(prim.GetPath())
        xform.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*pos))
        xform.AddOrientOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Quatd(quat[3], *quat[:3]))
        UsdPhysics.RigidBodyAPI.Apply(prim)
        if i == 0:
            # Floating base: the UsdPhysics spec puts ArticulationRootAPI on the root *body* of a floating
            # articulation (on an ancestor or the world joint only for fixed bases). Newton's importer
            # handles both; with the root body it finds the same 23 bodies / 22 joints and, since no joint
            # connects the root to the world, adds a free base joint (_articulations.py, floating=None).
            UsdPhysics.ArticulationRootAPI.Apply(prim)
        mass_api = UsdPhysics.MassAPI.Apply(prim)
        moments, axes = _principal_inertia(spec.body_inertia[i])
        mass_api.CreateMassAttr(float(spec.body_mass[i]))
        mass_api.CreateCenterOfMassAttr(Gf.Vec3f(0.0, 0.0, 0.0))
        mass_api.CreateDiagonalInertiaAttr(Gf.Vec3f(*moments))
        mass_api.CreatePrincipalAxesAttr(Gf.Quatf(axes[3], *axes[:3]))
        _custom(prim, "mass", T.Double, float(spec.body_mass[i]))
        _custom(prim, "inertia", T.Matrix3d, Gf.Matrix3d(*spec.body_inertia[i].ravel().tolist()))
        _custom(prim, "boxSize", T.Double3, Gf.Vec3d(*spec.body_box_size[i]))
        _custom(prim, "contact", T.Bool, bool(spec.body_contact[i]))
        cube = UsdGeom.Cube.Define(stage, f"{BODIES_PATH}/{name}/Box")
        cube.CreateSizeAttr(1.0)
        cube.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(-0.5), Gf.Vec3f(0.5)]))
        cube.AddScaleOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*spec.body_box_size[i]))
        if spec.body_contact[i]:
            UsdPhysics.CollisionAPI.Apply(cube.GetPrim())

    # Joints: one prim per body (joint from its parent), frames at joint_position, world-aligned at zero pose.
    UsdGeom.Scope.Define(stage, JOINTS_PATH)
    for i, name in enumerate(spec.body_name):
        jtype = JointType(spec.joint_type[i])
        joint_path = f"{JOINTS_PATH}/{name}"
        if jtype == JointType.FREE:
            prim = stage.DefinePrim(joint_path)  # typeless: no physics joint, see "Floating base"
        else:
            parent = int(spec.body_parent[i])
            if jtype == JointType.REVOLUTE:
                token, frame = _revolute_frame(spec.joint_axis[i])
                joint = UsdPhysics.RevoluteJoint.Define(stage, joint_path)
                joint.CreateAxisAttr(token)
                joint.CreateLowerLimitAttr(math.degrees(spec.joint_lower[i, 0]))
                joint.CreateUpperLimitAttr(math.degrees(spec.joint_upper[i, 0]))
            else:
                frame = np.array([0.0, 0.0, 0.0, 1.0])
                joint = UsdPhysics.Joint.Define(stage, joint_path)
                for dof in _TRANS_DOFS:  # low > high: locked (UsdPhysics LimitAPI)
                    limit = UsdPhysics.LimitAPI.Apply(joint.GetPrim(), dof)
                    limit.CreateLowAttr(1.0)
                    limit.CreateHighAttr(-1.0)
                for k, dof in enumerate(_ROT_DOFS):
                    limit = UsdPhysics.LimitAPI.Apply(joint.GetPrim(), dof)
                    limit.CreateLowAttr(math.degrees(spec.joint_lower[i, k]))
                    limit.CreateHighAttr(math.degrees(spec.joint_upper[i, k]))
            prim = joint.GetPrim()
            joint.CreateBody0Rel().SetTargets([body_paths[parent]])
            joint.CreateBody1Rel().SetTargets([body_paths[i]])
            joint.CreateCollisionEnabledAttr(False)
            for side, body in ((0, parent), (1, i)):
                p, q = spec.body_xform[body, :3], spec.body_xform[body, 3:]
                local_pos = quat_rotate(quat_conj(q), spec.joint_position[i] - p)
                local_rot = quat_mul(quat_conj(q), frame)
                pos_attr = joint.CreateLocalPos0Attr() if side == 0 else joint.CreateLocalPos1Attr()
                rot_attr = joint.CreateLocalRot0Attr() if side == 0 else joint.CreateLocalRot1Attr()
                pos_attr.Set(Gf.Vec3f(*local_pos))
                rot_attr.Set(Gf.Quatf(local_rot[3], *local_rot[:3]))
        _custom(prim, "jointType", T.Token, _JOINT_TOKENS[jtype])
        _custom(prim, "position", T.Double3, Gf.Vec3d(*spec.joint_position[i]))
        _custom(prim, "axis", T.Double3, Gf.Vec3d(*spec.joint_axis[i]))
        _custom(prim, "lower", T.Double3, Gf.Vec3d(*spec.joint_lower[i]))
        _custom(prim, "upper", T.Double3, Gf.Vec3d(*spec.joint_upper[i]))
        _custom(prim, "kp", T.Double3, Gf.Vec3d(*spec.joint_kp[i]))
        _custom(prim, "damping", T.Double, float(spec.joint_damping[i]))
        _custom(prim, "bvh", T.String, spec.joint_bvh[i])

    # Muscles.
    muscle_ranges: dict[tuple[str, str], ConditionRange] = {
        (r.kind, r.name): r for r in spec.condition_ranges if r.kind in _MUSCLE_KINDS
    }
    UsdGeom.Scope.Define(stage, MUSCLES_PATH)
    for m, name in enumerate(spec.muscle_name):
        start, end = int(spec.muscle_waypoint_start[m]), int(spec.muscle_waypoint_start[m + 1])
        points = spec.waypoint_position[start:end]
        curves = UsdGeom.BasisCurves.Define(stage, f"{MUSCLES_PATH}/{name}")
        curves.CreateTypeAttr(UsdGeom.Tokens.linear)
        curves.CreateCurveVertexCountsAttr(Vt.IntArray([end - start]))
        curves.CreatePointsAttr(Vt.Vec3fArray([Gf.Vec3f(*p) for p in points]))
        curves.CreateExtentAttr(Vt.Vec3fArray([Gf.Vec3f(*points.min(axis=0)), Gf.Vec3f(*points.max(axis=0))]))
        curves.CreateWidthsAttr(Vt.FloatArray([0.004]))
        curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
        curves.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(0.8, 0.1, 0.1)]))
        prim = curves.GetPrim()
        _custom(prim, "waypointPositions", T.Double3Array, Vt.Vec3dArray([Gf.Vec3d(*p) for p in points]))
        _custom(prim, "waypointBodies", T.TokenArray,
                Vt.TokenArray([spec.body_name[b] for b in spec.waypoint_body[start:end]]))
        for field, attr in _MUSCLE_PARAMS:
            _custom(prim, attr, T.Double, float(getattr(spec, field)[m]))
        for kind, attr in _MUSCLE_KINDS.items():
            r = muscle_ranges.get((kind, name))
            _custom(prim, f"{attr}Range", T.Double2, Gf.Vec2d(r.lower, r.upper) if r else Gf.Vec2d(1.0, 1.0))
            _custom(prim, f"{attr}Group", T.String, r.group if r else "")

    # Condition ranges: the CSV order, with the non-muscle values here.
    conditions = UsdGeom.Scope.Define(stage, CONDITIONS_PATH).GetPrim()
    _custom(conditions, "order", T.TokenArray, Vt.TokenArray([f"{r.kind}:{r.name}" for r in spec.condition_ranges]))
    for r in spec.condition_ranges:
        if r.kind not in _MUSCLE_KINDS:
            _custom(conditions, f"{r.kind}:{r.name}", T.Double2, Gf.Vec2d(r.lower, r.upper))
            if r.group:
                _custom(conditions, f"{r.kind}:{r.name}:group", T.String, r.group)

    export_layer_atomically(stage.GetRootLayer(), path)


def export_layer_atomically(layer, path: str) -> None:
    """Exports a USD layer to ``path`` through a temporary file in the same folder and a rename, so a
    reader never sees a half-written file (the format follows the temporary name's extension)."""
    folder = os.path.dirname(os.path.abspath(path))
    ext = os.path.splitext(path)[1] or ".usda"
    fd, tmp = tempfile.mkstemp(prefix="." + os.path.basename(path) + ".", suffix=".tmp" + ext, dir=folder)
    os.close(fd)
    try:
        if not layer.Export(tmp):
            raise OSError(f"{tmp}: USD export failed")
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.remove(tmp)
        raise


# ---------------------------------------------------------------------------------------------------------------
# Loader
# ---------------------------------------------------------------------------------------------------------------


class _Reader:
    """Typed attribute reads that raise :class:`ModelFileError` naming the file, prim and attribute."""

    def __init__(self, path: str, stage):
        self.path = path
        self.stage = stage

    def error(self, where: str, message: str) -> ModelFileError:
        """The error to raise for ``where`` (a prim path, ``prim.attribute`` or ``stage``)."""
        return ModelFileError(f"{self.path}: {where}: {message}")

    def prim(self, prim_path: str):
        """The prim at ``prim_path``; raises if it is missing."""
        prim = self.stage.GetPrimAtPath(prim_path)
        if not prim or not prim.IsValid():
            raise self.error(prim_path, "prim missing")
        return prim

    def raw(self, prim, name: str):
        """The attribute's value; raises if the attribute is missing or has no value."""
        where = f"{prim.GetPath()}.{name}"
        attr = prim.GetAttribute(name)
        if not attr:
            raise self.error(where, "attribute missing")
        value = attr.Get()
        if value is None:
            raise self.error(where, "attribute has no value")
        return value

    def array(self, prim, name: str, shape: tuple[int | None, ...]) -> np.ndarray:
        """Finite float64 array of the given shape (None = any length)."""
        value = self.raw(prim, name)
        where = f"{prim.GetPath()}.{name}"
        try:
            if hasattr(value, "GetReal"):  # Gf.Quat*: (w, x, y, z) -> (x, y, z, w)
                arr = np.array([*value.GetImaginary(), value.GetReal()], dtype=np.float64)
            else:
                arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.error(where, f"{type(value).__name__} value is not numeric") from None
        if arr.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, arr.shape)):
            want = "x".join("N" if s is None else str(s) for s in shape) or "a scalar"
            raise self.error(where, f"has shape {arr.shape or 'scalar'}, expected {want}")
        if not np.all(np.isfinite(arr)):
            raise self.error(where, f"non-finite value(s) {arr.ravel()[~np.isfinite(arr.ravel())][:3]}")
        return arr

    def scalar(self, prim, name: str) -> float:
        """A finite number."""
        return float(self.array(prim, name, ()))

    def text(self, prim, name: str) -> str:
        """A string or token."""
        value = self.raw(prim, name)
        if not isinstance(value, str):
            raise self.error(f"{prim.GetPath()}.{name}", f"expected a string/token, got {type(value).__name__}")
        return value

    def texts(self, prim, name: str) -> list[str]:
        """A string[] or token[] array."""
        value = self.raw(prim, name)
        items = list(value) if not isinstance(value, str) else None
        if items is None or not all(isinstance(v, str) for v in items):
            raise self.error(f"{prim.GetPath()}.{name}", "expected a token[] / string[] array")
        return items

    def flag(self, prim, name: str) -> bool:
        """A bool."""
        value = self.raw(prim, name)
        if not isinstance(value, bool):
            raise self.error(f"{prim.GetPath()}.{name}", f"expected a bool, got {type(value).__name__}")
        return value

    def target(self, prim, name: str) -> str:
        """The single target path of a relationship."""
        rel = prim.GetRelationship(name)
        targets = rel.GetTargets() if rel else []
        if len(targets) != 1:
            raise self.error(f"{prim.GetPath()}.{name}", f"expected one target, got {[str(t) for t in targets]}")
        return str(targets[0])

    def agree(self, where: str, exact, interchange, tol: float, what: str) -> None:
        """Raises unless the interchange (float32) value matches the exact one within ``tol``."""
        if not np.allclose(exact, interchange, rtol=0.0, atol=tol):
            raise self.error(where, f"{what}: exact value {np.round(exact, 9).tolist()} and interchange value "
                                    f"{np.round(interchange, 9).tolist()} disagree (edit both, or regenerate "
                                    f"with scripts/convert_model.py)")


def _tf_message(error: Exception) -> str:
    """The parser's own words from a ``Tf.ErrorException`` (drops the C++ location and namespaces)."""
    text = str(error).strip()
    match = re.search(r" : '(.*)'$", text, re.DOTALL)
    text = match.group(1) if match else text
    return re.sub(r"pxrInternal_v\w+?__pxrReserved__(::|_)", "", " ".join(text.split()))


def _open_stage(path: str):
    from pxr import Sdf, Tf, Usd

    if not os.path.isfile(path):
        raise ModelFileError(f"{path}: file not found")
    try:
        # OpenAsAnonymous reads the file afresh (no layer-registry cache of an earlier version of the file).
        layer = Sdf.Layer.OpenAsAnonymous(path)
        stage = Usd.Stage.Open(layer) if layer is not None else None
    except Tf.ErrorException as e:
        raise ModelFileError(f"{path}: unreadable or malformed USD ({_tf_message(e)})") from None
    if stage is None:
        raise ModelFileError(f"{path}: unreadable or malformed USD")
    return stage


def load_usd_asset(path: str | None = None) -> MusculoskeletonSpec:
    """Loads the model from the USD asset written by :func:`write_usd_asset`.

    Args:
        path: The ``.usda`` file; default :func:`default_asset_path` (``$GAITWARP_ASSET`` or the packaged asset).

    Returns:
        The spec, identical to the one the asset was written from.

    Raises:
        ModelFileError: Missing or malformed file, missing prim or attribute, wrong array size, unknown body,
            non-finite number, or an interchange (UsdPhysics) value that disagrees with its exact copy.
    """
    from pxr import UsdGeom, UsdPhysics

    path = os.fspath(path) if path is not None else default_asset_path()
    stage = _open_stage(path)
    r = _Reader(path, stage)

    # Stage metadata: the loader does no unit conversion.
    if UsdGeom.GetStageUpAxis(stage) != UsdGeom.Tokens.y:
        raise r.error("stage", f"upAxis {UsdGeom.GetStageUpAxis(stage)!r}, expected 'Y'")
    for what, value in (("metersPerUnit", UsdGeom.GetStageMetersPerUnit(stage)),
                        ("kilogramsPerUnit", UsdPhysics.GetStageKilogramsPerUnit(stage))):
        if value != 1.0:
            raise r.error("stage", f"{what} {value}, expected 1")

    human = r.prim(ROOT_PATH)
    version = int(r.scalar(human, "gaitwarp:schemaVersion"))
    if version != SCHEMA_VERSION:
        raise r.error(f"{ROOT_PATH}.gaitwarp:schemaVersion", f"{version}, this loader reads {SCHEMA_VERSION}")
    body_name = r.texts(human, "gaitwarp:bodyOrder")
    muscle_name = r.texts(human, "gaitwarp:muscleOrder")
    for kind, names, folder in (("body", body_name, BODIES_PATH), ("muscle", muscle_name, MUSCLES_PATH)):
        if not names:
            raise r.error(f"{ROOT_PATH}.gaitwarp:{kind}Order", "empty")
        if len(set(names)) != len(names):
            raise r.error(f"{ROOT_PATH}.gaitwarp:{kind}Order", "names are not unique")
        children = {c.GetName() for c in r.prim(folder).GetChildren()}
        if children != set(names):
            raise r.error(folder, f"children {sorted(children ^ set(names))[:5]} are not both prims and listed in "
                                  f"{ROOT_PATH}.gaitwarp:{kind}Order")
    body_index = {n: i for i, n in enumerate(body_name)}
    body_paths = {f"{BODIES_PATH}/{n}": i for i, n in enumerate(body_name)}

    B = len(body_name)
    body_xform = np.zeros((B, 7))
    body_mass = np.zeros(B)
    body_inertia = np.zeros((B, 3, 3))
    body_size = np.zeros((B, 3))
    body_contact = np.zeros(B, bool)
    for i, name in enumerate(body_name):
        prim = r.prim(f"{BODIES_PATH}/{name}")
        where = str(prim.GetPath())
        if not prim.HasAPI(UsdPhysics.RigidBodyAPI) or not prim.HasAPI(UsdPhysics.MassAPI):
            raise r.error(where, "needs PhysicsRigidBodyAPI and PhysicsMassAPI")
        ops = [op.GetOpName() for op in UsdGeom.Xformable(prim).GetOrderedXformOps()]
        if ops != ["xformOp:translate", "xformOp:orient"]:
            raise r.error(where, f"xformOpOrder {ops}, expected ['xformOp:translate', 'xformOp:orient']")
        body_xform[i, :3] = r.array(prim, "xformOp:translate", (3,))
        quat = r.array(prim, "xformOp:orient", (4,))
        if abs(np.linalg.norm(quat) - 1.0) > 1e-9:
            raise r.error(f"{where}.xformOp:orient", f"quaternion {quat} is not unit")
        body_xform[i, 3:] = quat
        body_mass[i] = r.scalar(prim, "gaitwarp:mass")
        if body_mass[i] <= 0.0:
            raise r.error(f"{where}.gaitwarp:mass", f"{body_mass[i]} must be > 0 kg")
        body_inertia[i] = r.array(prim, "gaitwarp:inertia", (3, 3))
        body_size[i] = r.array(prim, "gaitwarp:boxSize", (3,))
        body_contact[i] = r.flag(prim, "gaitwarp:contact")
        # Interchange view.
        r.agree(f"{where}.physics:mass", 1.0, r.scalar(prim, "physics:mass") / body_mass[i], _REL_TOL,
                "mass (ratio to gaitwarp:mass)")
        moments, axes = _principal_inertia(body_inertia[i])
        scale = max(float(np.max(np.abs(moments))), 1e-30)
        r.agree(f"{where}.physics:diagonalInertia", moments / scale,
                r.array(prim, "physics:diagonalInertia", (3,)) / scale, _REL_TOL, "principal moments")
        q_axes = r.array(prim, "physics:principalAxes", (4,))
        r.agree(f"{where}.physics:principalAxes", 1.0, abs(float(np.dot(q_axes, axes))), _REL_TOL,
                "principal axes (|dot| of quaternions)")
        cube = r.prim(f"{where}/Box")
        has_collision = cube.HasAPI(UsdPhysics.CollisionAPI)
        if has_collision != body_contact[i]:
            raise r.error(f"{where}/Box", f"PhysicsCollisionAPI {'present' if has_collision else 'absent'} but "
                                          f"{where}.gaitwarp:contact is {bool(body_contact[i])}")

    body_parent = np.full(B, -1, np.int32)
    joint_type = np.zeros(B, np.int32)
    joint_pos = np.zeros((B, 3))
    joint_axis = np.zeros((B, 3))
    joint_lower = np.zeros((B, 3))
    joint_upper = np.zeros((B, 3))
    joint_kp = np.zeros((B, 3))
    joint_damping = np.zeros(B)
    joint_bvh = []
    for i, name in enumerate(body_name):
        prim = r.prim(f"{JOINTS_PATH}/{name}")
        where = str(prim.GetPath())
        token = r.text(prim, "gaitwarp:jointType")
        if token not in _TOKEN_JOINTS:
            raise r.error(f"{where}.gaitwarp:jointType", f"{token!r} is not one of {sorted(_TOKEN_JOINTS)}")
        jtype = _TOKEN_JOINTS[token]
        if (jtype == JointType.FREE) != (i == 0):
            raise r.error(f"{where}.gaitwarp:jointType", "the root body and only the root body is 'free'")
        joint_type[i] = jtype
        joint_pos[i] = r.array(prim, "gaitwarp:position", (3,))
        joint_axis[i] = r.array(prim, "gaitwarp:axis", (3,))
        joint_lower[i] = r.array(prim, "gaitwarp:lower", (3,))
        joint_upper[i] = r.array(prim, "gaitwarp:upper", (3,))
        joint_kp[i] = r.array(prim, "gaitwarp:kp", (3,))
        joint_damping[i] = r.scalar(prim, "gaitwarp:damping")
        joint_bvh.append(r.text(prim, "gaitwarp:bvh"))
        if np.any(joint_lower[i] > joint_upper[i]):
            raise r.error(where, f"gaitwarp:lower {joint_lower[i]} exceeds gaitwarp:upper {joint_upper[i]}")
        ndof = JOINT_DOF_COUNT[jtype] if jtype != JointType.FREE else 0
        if np.any(joint_lower[i, ndof:] != 0.0) or np.any(joint_upper[i, ndof:] != 0.0) or \
                np.any(joint_kp[i, ndof:] != 0.0):
            raise r.error(where, f"a {token} joint has {ndof} rotational DoF; gaitwarp:lower/upper/kp entries "
                                 f"past {ndof} must be 0")

        if jtype == JointType.FREE:
            if prim.IsA(UsdPhysics.Joint):
                raise r.error(where, "the floating base must not be a physics joint (Newton adds the free joint)")
            if np.any(joint_axis[i] != 0.0):
                raise r.error(f"{where}.gaitwarp:axis", "must be (0, 0, 0) for a free joint")
            continue
        expected_type = UsdPhysics.RevoluteJoint if jtype == JointType.REVOLUTE else UsdPhysics.Joint
        if not prim.IsA(expected_type) or (jtype == JointType.BALL and prim.GetTypeName() != "PhysicsJoint"):
            raise r.error(where, f"a {token} joint must be a "
                                 f"{'PhysicsRevoluteJoint' if jtype == JointType.REVOLUTE else 'PhysicsJoint'}, "
                                 f"is {prim.GetTypeName() or 'typeless'}")
        child_path = r.target(prim, "physics:body1")
        if child_path != f"{BODIES_PATH}/{name}":
            raise r.error(f"{where}.physics:body1", f"targets {child_path}, expected {BODIES_PATH}/{name}")
        parent_path = r.target(prim, "physics:body0")
        if parent_path not in body_paths:
            raise r.error(f"{where}.physics:body0", f"{parent_path} is not a body {list(body_paths)[:3]}...")
        body_parent[i] = body_paths[parent_path]
        if body_parent[i] >= i:
            raise r.error(f"{where}.physics:body0", f"parent {parent_path} must come before {name} in "
                                                    f"{ROOT_PATH}.gaitwarp:bodyOrder")

        # Interchange view: frames, axis and limits.
        frame = np.array([0.0, 0.0, 0.0, 1.0])
        if jtype == JointType.REVOLUTE:
            norm = np.linalg.norm(joint_axis[i])
            if abs(norm - 1.0) > 1e-9:
                raise r.error(f"{where}.gaitwarp:axis", f"{joint_axis[i]} is not a unit vector")
            axis_token = r.text(prim, "physics:axis")
            if axis_token not in _COORDINATE_AXES:
                raise r.error(f"{where}.physics:axis", f"{axis_token!r} is not one of X, Y, Z")
            q_parent = body_xform[body_parent[i], 3:]
            rot0 = r.array(prim, "physics:localRot0", (4,))
            world_axis = quat_rotate(q_parent, quat_rotate(rot0 / np.linalg.norm(rot0), _COORDINATE_AXES[axis_token]))
            r.agree(f"{where}.physics:axis", joint_axis[i], world_axis, _AXIS_TOL, "joint axis (in the joint frame)")
            limits = [("physics:lowerLimit", joint_lower[i, 0]), ("physics:upperLimit", joint_upper[i, 0])]
            frame = _revolute_frame(joint_axis[i])[1]
        else:
            if np.any(joint_axis[i] != 0.0):
                raise r.error(f"{where}.gaitwarp:axis", "must be (0, 0, 0) for a ball joint")
            for dof in _TRANS_DOFS:
                if not prim.HasAPI(UsdPhysics.LimitAPI, dof):
                    raise r.error(where, f"needs PhysicsLimitAPI:{dof} (locked, low > high)")
                low, high = r.scalar(prim, f"limit:{dof}:physics:low"), r.scalar(prim, f"limit:{dof}:physics:high")
                if not low > high:
                    raise r.error(f"{where}.limit:{dof}", f"low {low} <= high {high}: a ball joint has no translation")
            limits = []
            for k, dof in enumerate(_ROT_DOFS):
                if not prim.HasAPI(UsdPhysics.LimitAPI, dof):
                    raise r.error(where, f"needs PhysicsLimitAPI:{dof}")
                limits += [(f"limit:{dof}:physics:low", joint_lower[i, k]), (f"limit:{dof}:physics:high",
                                                                            joint_upper[i, k])]
        for attr, exact in limits:
            r.agree(f"{where}.{attr}", math.degrees(exact), r.scalar(prim, attr), _ANGLE_TOL_DEG, "limit [deg]")
        for side, body in ((0, int(body_parent[i])), (1, i)):
            p, q = body_xform[body, :3], body_xform[body, 3:]
            local_pos = r.array(prim, f"physics:localPos{side}", (3,))
            local_rot = r.array(prim, f"physics:localRot{side}", (4,))
            r.agree(f"{where}.physics:localPos{side}", joint_pos[i], p + quat_rotate(q, local_pos),
                    _POSITION_TOL, "joint origin in world [m]")
            expected_rot = quat_mul(quat_conj(q), frame)
            r.agree(f"{where}.physics:localRot{side}", 1.0, abs(float(np.dot(local_rot, expected_rot))), _AXIS_TOL,
                    "joint frame (|dot| with the world-aligned frame)")

    # Muscles.
    M = len(muscle_name)
    params = {field: np.zeros(M) for field, _ in _MUSCLE_PARAMS}
    starts, wp_body, wp_pos = [0], [], []
    muscle_range: dict[tuple[str, str], tuple[np.ndarray, str]] = {}
    for m, name in enumerate(muscle_name):
        prim = r.prim(f"{MUSCLES_PATH}/{name}")
        where = str(prim.GetPath())
        positions = r.array(prim, "gaitwarp:waypointPositions", (None, 3))
        bodies = r.texts(prim, "gaitwarp:waypointBodies")
        if len(positions) < 2:
            raise r.error(f"{where}.gaitwarp:waypointPositions", f"{len(positions)} waypoints, need at least 2")
        if len(bodies) != len(positions):
            raise r.error(f"{where}.gaitwarp:waypointBodies", f"{len(bodies)} entries, but "
                                                              f"gaitwarp:waypointPositions has {len(positions)}")
        for b in bodies:
            if b not in body_index:
                raise r.error(f"{where}.gaitwarp:waypointBodies", f"unknown body {b!r}; bodies are {body_name}")
        counts = r.array(prim, "curveVertexCounts", (1,))
        if int(counts[0]) != len(positions):
            raise r.error(f"{where}.curveVertexCounts", f"{int(counts[0])}, but gaitwarp:waypointPositions has "
                                                        f"{len(positions)} points")
        r.agree(f"{where}.points", positions, r.array(prim, "points", (len(positions), 3)), _POSITION_TOL,
                "waypoint positions [m]")
        wp_body += [body_index[b] for b in bodies]
        wp_pos.append(positions)
        starts.append(len(wp_body))
        for field, attr in _MUSCLE_PARAMS:
            params[field][m] = r.scalar(prim, f"gaitwarp:{attr}")
        if params["muscle_f0"][m] <= 0.0 or params["muscle_lm"][m] <= 0.0 or params["muscle_lt"][m] < 0.0:
            raise r.error(where, "gaitwarp:f0 > 0 N, gaitwarp:lm > 0 and gaitwarp:lt >= 0 required")
        for kind, attr in _MUSCLE_KINDS.items():
            value = r.array(prim, f"gaitwarp:{attr}Range", (2,))
            muscle_range[(kind, name)] = (value, r.text(prim, f"gaitwarp:{attr}Group"))

    # Condition ranges in their stored order.
    conditions = r.prim(CONDITIONS_PATH)
    ranges: list[ConditionRange] = []
    listed = set()
    for key in r.texts(conditions, "gaitwarp:order"):
        kind, sep, name = key.partition(":")
        if not sep or not name:
            raise r.error(f"{CONDITIONS_PATH}.gaitwarp:order", f"entry {key!r} is not '<kind>:<name>'")
        if key in listed:
            raise r.error(f"{CONDITIONS_PATH}.gaitwarp:order", f"entry {key!r} appears twice")
        listed.add(key)
        if kind in _MUSCLE_KINDS:
            if (kind, name) not in muscle_range:
                raise r.error(f"{CONDITIONS_PATH}.gaitwarp:order", f"entry {key!r}: unknown muscle {name!r}")
            value, group = muscle_range[(kind, name)]
        elif kind in ("gait", "skeleton", "torsion"):
            value = r.array(conditions, f"gaitwarp:{key}", (2,))
            group_attr = conditions.GetAttribute(f"gaitwarp:{key}:group")
            group = r.text(conditions, f"gaitwarp:{key}:group") if group_attr else ""
        else:
            raise r.error(f"{CONDITIONS_PATH}.gaitwarp:order", f"entry {key!r}: kind {kind!r} is not one of "
                                                              f"gait, skeleton, torsion, {', '.join(_MUSCLE_KINDS)}")
        if not value[0] <= value[1]:
            raise r.error(key, f"lower {value[0]} > upper {value[1]}")
        ranges.append(ConditionRange(kind, name, float(value[0]), float(value[1]), group))
    for (kind, name), (value, group) in muscle_range.items():
        if f"{kind}:{name}" not in listed and (np.any(value != 1.0) or group):
            attr = _MUSCLE_KINDS[kind]
            raise r.error(f"{MUSCLES_PATH}/{name}.gaitwarp:{attr}Range", f"{value.tolist()} / group {group!r} set, "
                          f"but {kind}:{name} is not in {CONDITIONS_PATH}.gaitwarp:order")

    return MusculoskeletonSpec(
        body_name=body_name, body_parent=body_parent, body_xform=body_xform, body_mass=body_mass,
        body_inertia=body_inertia, body_box_size=body_size, body_contact=body_contact, joint_type=joint_type,
        joint_position=joint_pos, joint_axis=joint_axis, joint_lower=joint_lower, joint_upper=joint_upper,
        joint_kp=joint_kp, joint_damping=joint_damping, joint_bvh=joint_bvh, muscle_name=muscle_name,
        muscle_f0=params["muscle_f0"], muscle_lm=params["muscle_lm"], muscle_lt=params["muscle_lt"],
        muscle_pennation=params["muscle_pennation"], muscle_lmax=params["muscle_lmax"],
        muscle_type1_fraction=params["muscle_type1_fraction"],
        muscle_waypoint_start=np.array(starts, np.int32), waypoint_body=np.array(wp_body, np.int32),
        waypoint_position=np.concatenate(wp_pos, axis=0), condition_ranges=ranges,
    )
