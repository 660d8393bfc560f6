"""Reader of the source model files (Generative GaitNet's skeleton / muscle XML and condition ranges CSV).

Only ``scripts/convert_model.py`` and the tests use this: the package itself loads the USD asset.
"""

from __future__ import annotations

import csv
import os
import xml.etree.ElementTree as ET

import numpy as np

from .rotations import matrix_to_quat
from .spec import ConditionRange, JointType, MusculoskeletonSpec, box_inertia

_JOINT_TYPES = {"Free": JointType.FREE, "Ball": JointType.BALL, "Revolute": JointType.REVOLUTE}
_CONDITION_KINDS = ("gait", "skeleton", "torsion", "muscle_length", "muscle_force")


class ModelFileError(ValueError):
    """A model file is missing, malformed, or refers to something that does not exist."""


def _floats(text: str | None, count: int, where: str) -> np.ndarray:
    if text is None:
        raise ModelFileError(f"{where}: attribute missing (expected {count} numbers)")
    try:
        values = np.array([float(v) for v in text.split()], dtype=np.float64)
    except ValueError:
        raise ModelFileError(f"{where}: {text!r} is not a list of {count} numbers") from None
    if values.shape != (count,) or not np.all(np.isfinite(values)):
        raise ModelFileError(f"{where}: {text!r} must be {count} finite numbers")
    return values


def _attr(element: ET.Element, name: str, where: str) -> str:
    value = element.get(name)
    if value is None:
        raise ModelFileError(f"{where}: missing attribute {name!r}")
    return value


def orthonormalize(rotation: np.ndarray) -> np.ndarray:
    """Nearest rotation matrix (polar decomposition through the SVD) of a 3x3 matrix."""
    u, _, vt = np.linalg.svd(rotation)
    r = u @ vt
    if np.linalg.det(r) < 0.0:
        u[:, -1] *= -1.0
        r = u @ vt
    return r


def _parse_xml(path: str) -> ET.Element:
    if not os.path.isfile(path):
        raise ModelFileError(f"{path}: file not found")
    try:
        return ET.parse(path).getroot()
    except ET.ParseError as e:
        raise ModelFileError(f"{path}: malformed XML ({e})") from None


def read_condition_ranges(path: str) -> list[ConditionRange]:
    """Reads condition_ranges.csv (columns kind, name, min, max, group)."""
    if not os.path.isfile(path):
        raise ModelFileError(f"{path}: file not found")
    ranges = []
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        missing = {"kind", "name", "min", "max"} - set(reader.fieldnames or [])
        if missing:
            raise ModelFileError(f"{path}: missing columns {sorted(missing)}")
        for line, row in enumerate(reader, start=2):
            if row["kind"] not in _CONDITION_KINDS:
                raise ModelFileError(f"{path}:{line}: kind {row['kind']!r} is not one of {_CONDITION_KINDS}")
            try:
                lower, upper = float(row["min"]), float(row["max"])
            except ValueError:
                raise ModelFileError(f"{path}:{line}: min/max {row['min']!r}/{row['max']!r} are not numbers") from None
            if not lower <= upper:
                raise ModelFileError(f"{path}:{line}: min {lower} > max {upper} for {row['name']!r}")
            ranges.append(ConditionRange(row["kind"], row["name"], lower, upper, row.get("group") or ""))
    return ranges


def read_source_model(skeleton_path: str, muscle_path: str, ranges_path: str) -> MusculoskeletonSpec:
    """Reads the skeleton XML, the muscle XML and the condition ranges CSV into a spec."""
    root = _parse_xml(skeleton_path)
    nodes = root.findall("Node")
    if not nodes:
        raise ModelFileError(f"{skeleton_path}: no <Node> elements under <{root.tag}>")
    names = [_attr(n, "name", f"{skeleton_path}: <Node>") for n in nodes]
    index = {n: i for i, n in enumerate(names)}
    B = len(nodes)
    body_parent = np.full(B, -1, np.int32)
    body_xform = np.zeros((B, 7))
    body_mass = np.zeros(B)
    body_inertia = np.zeros((B, 3, 3))
    body_size = np.zeros((B, 3))
    body_contact = np.zeros(B, bool)
    joint_type = np.zeros(B, np.int32)
    joint_pos = np.zeros((B, 3))
    joint_axis = np.zeros((B, 3))
    joint_lower = np.zeros((B, 3))
    joint_upper = np.zeros((B, 3))
    joint_kp = np.zeros((B, 3))
    joint_damping = np.zeros(B)
    joint_bvh = []
    for i, node in enumerate(nodes):
        where = f"{skeleton_path}: Node {names[i]!r}"
        parent = _attr(node, "parent", where)
        if parent != "None":
            if parent not in index or index[parent] >= i:
                raise ModelFileError(f"{where}: parent {parent!r} is not a body defined before it")
            body_parent[i] = index[parent]
        elif i != 0:
            raise ModelFileError(f"{where}: only the first node may be the root (parent='None')")
        body = node.find("Body")
        joint = node.find("Joint")
        if body is None or joint is None:
            raise ModelFileError(f"{where}: needs a <Body> and a <Joint>")
        bt, jt = body.find("Transformation"), joint.find("Transformation")
        if bt is None or jt is None:
            raise ModelFileError(f"{where}: <Body> and <Joint> need a <Transformation>")
        rot = orthonormalize(_floats(bt.get("linear"), 9, f"{where} Body linear").reshape(3, 3))
        body_xform[i, :3] = _floats(bt.get("translation"), 3, f"{where} Body translation")
        body_xform[i, 3:] = matrix_to_quat(rot)
        body_mass[i] = float(_floats(body.get("mass"), 1, f"{where} Body mass")[0])
        if body_mass[i] <= 0.0:
            raise ModelFileError(f"{where}: Body mass {body_mass[i]} must be > 0 kg")
        body_size[i] = _floats(body.get("size"), 3, f"{where} Body size")
        body_inertia[i] = box_inertia(body_mass[i], body_size[i])
        body_contact[i] = body.get("contact", "Off") == "On"
        jtype = _attr(joint, "type", where)
        if jtype not in _JOINT_TYPES:
            raise ModelFileError(f"{where}: Joint type {jtype!r} is not one of {sorted(_JOINT_TYPES)}")
        joint_type[i] = _JOINT_TYPES[jtype]
        if (joint_type[i] == JointType.FREE) != (i == 0):
            raise ModelFileError(f"{where}: the root and only the root has a Free joint")
        joint_pos[i] = _floats(jt.get("translation"), 3, f"{where} Joint translation")
        ndof = {JointType.FREE: 0, JointType.BALL: 3, JointType.REVOLUTE: 1}[JointType(joint_type[i])]
        if ndof:
            joint_lower[i, :ndof] = _floats(joint.get("lower"), ndof, f"{where} Joint lower")
            joint_upper[i, :ndof] = _floats(joint.get("upper"), ndof, f"{where} Joint upper")
            if np.any(joint_lower[i] > joint_upper[i]):
                raise ModelFileError(f"{where}: Joint lower {joint_lower[i, :ndof]} exceeds upper {joint_upper[i, :ndof]}")
            kp = joint.get("kp")
            joint_kp[i, :ndof] = _floats(kp, ndof, f"{where} Joint kp") if kp is not None else 100.0
        if joint_type[i] == JointType.REVOLUTE:
            axis = _floats(joint.get("axis"), 3, f"{where} Joint axis")
            joint_axis[i] = axis / np.linalg.norm(axis)
        joint_damping[i] = float(joint.get("damping", 0.0))
        joint_bvh.append(joint.get("bvh", ""))

    mroot = _parse_xml(muscle_path)
    units = mroot.findall("Unit")
    if not units:
        raise ModelFileError(f"{muscle_path}: no <Unit> elements under <{mroot.tag}>")
    muscle_name, starts, wp_body, wp_pos = [], [0], [], []
    params = {k: [] for k in ("f0", "lm", "lt", "pen_angle", "lmax", "type1_fraction")}
    for unit in units:
        name = _attr(unit, "name", f"{muscle_path}: <Unit>")
        where = f"{muscle_path}: Unit {name!r}"
        if name in muscle_name:
            raise ModelFileError(f"{where}: duplicate muscle name")
        muscle_name.append(name)
        for k in params:
            default = "0.5" if k == "type1_fraction" else None
            value = unit.get(k, default)
            params[k].append(float(_floats(value, 1, f"{where} {k}")[0]))
        if params["f0"][-1] <= 0.0 or params["lm"][-1] <= 0.0 or params["lt"][-1] < 0.0:
            raise ModelFileError(f"{where}: f0 > 0 N, lm > 0 and lt >= 0 required")
        waypoints = unit.findall("Waypoint")
        if len(waypoints) < 2:
            raise ModelFileError(f"{where}: needs at least 2 <Waypoint>, has {len(waypoints)}")
        for w in waypoints:
            body_name = _attr(w, "body", where)
            if body_name not in index:
                raise ModelFileError(f"{where}: Waypoint body {body_name!r} is not a skeleton body {names}")
            wp_body.append(index[body_name])
            wp_pos.append(_floats(w.get("p"), 3, f"{where} Waypoint p"))
        starts.append(len(wp_body))

    ranges = read_condition_ranges(ranges_path)
    for r in ranges:
        if r.kind.startswith("muscle_") and r.name not in muscle_name:
            raise ModelFileError(f"{ranges_path}: unknown muscle {r.name!r} in {r.kind}")
    return MusculoskeletonSpec(
        body_name=names, body_parent=body_parent, body_xform=body_xform, body_mass=body_mass,
        body_inertia=body_inertia, body_box_size=body_size, body_contact=body_contact, joint_type=joint_type,
        joint_position=joint_pos, joint_axis=joint_axis, joint_lower=joint_lower, joint_upper=joint_upper,
        joint_kp=joint_kp, joint_damping=joint_damping, joint_bvh=joint_bvh, muscle_name=muscle_name,
        muscle_f0=np.array(params["f0"]), muscle_lm=np.array(params["lm"]), muscle_lt=np.array(params["lt"]),
        muscle_pennation=np.array(params["pen_angle"]), muscle_lmax=np.array(params["lmax"]),
        muscle_type1_fraction=np.array(params["type1_fraction"]),
        muscle_waypoint_start=np.array(starts, np.int32), waypoint_body=np.array(wp_body, np.int32),
        waypoint_position=np.array(wp_pos), condition_ranges=ranges,
    )
