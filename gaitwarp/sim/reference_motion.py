"""The reference gait cycle: the BVH walk retargeted onto the skeleton, made cyclic and symmetric, and a
batched torch lookup ``pose(phase, stride, cadence, scale) -> (joint_q, joint_qd)``.

Retargeting (:meth:`ReferenceMotion.from_bvh`), as Generative GaitNet does it, assumes that the BVH rest
pose (all channels zero) and the skeleton's zero pose agree bone for bone (:func:`bone_direction_check`
measures how well: within a few degrees on the long bones of this model). Then, per frame:

* a body with a ``joint_bvh`` gets the joint rotation ``R = G(parent_bvh)^T G(bvh)``, where G are BVH
  global rotations and parent_bvh is the BVH joint of its nearest skeleton ancestor that has one (bodies
  without a BVH joint keep zero angles);
* ball joints take the intrinsic XYZ Euler angles of R (``R = Rx(q0) Ry(q1) Rz(q2)``, Newton's D6 with
  axes x, y, z); revolute joints the angle of R about their axis (the twist; the off-axis rest is reported
  in :attr:`RetargetReport.revolute_residual_deg`: under 2 deg for the knees and elbows of this walk);
* the root: the BVH world is turned about the vertical so the walk goes along the model's forward axis
  (+z); the hips' horizontal path starts at x = z = 0; the hips' height is scaled by (model pelvis standing
  height) / (BVH rest hip height), the model's height taken from the spec after lowering its feet onto the
  ground (the source file's feet float ~1.5 cm up); orientation is a unit quaternion (x, y, z, w).

The file holds one gait cycle, its frame count taken as the period (132 frames at 120 Hz: T_ref = 1.1 s).
It is made cyclic by a cubic Hermite offset over the last ``blend_frames`` frames, so each coordinate and
its rate run on continuously into the first frame; the root's forward displacement per cycle is the
stride. It is made left/right symmetric by averaging each frame with the mirror image of the frame half a
cycle later (:func:`mirror_joint_q`), clamped to the joint limits, and resampled at ``phase_count`` even
phases. Joint velocities are periodic central differences of the samples.

:meth:`ReferenceMotion.pose` reads the cycle for a batch of agents on their device (no host sync, no
Python loop over agents): periodic linear interpolation in phase (normalised lerp of the root quaternion).
The conditions act as in Generative GaitNet: cadence c scales the cycle frequency (T = T_ref / c, joint
rates x c); stride s scales the forward displacement per cycle (speed x s c); the skeleton's length ratio
L = global x mean(femur, tibia scales) scales the root height, lateral sway and forward displacement. Joint
angles are the reference's whatever the conditions: the policy adapts them.

Phase 0 is the first frame of the file: the left foot in stance, the right in early swing (its knee at
peak flexion). By the ankle's forward speed dropping below 0.5 m/s, the left heel strikes at frame 113
(phase ~0.86) and the right at frame 45 (phase ~0.34); the paper's cycle starts at a left heel strike, a
phase shift the env is free to apply.

Measured on walk.bvh and the packaged model: stride 1.368 m per 1.1 s cycle, 1.243 m/s (DESIGN.md's 1.34
m/s for the healthy reference is not this file's speed); lowest foot corner -1.3 to +3.1 cm over the cycle
(-1.3 cm where the straight toes of the pushing-off foot dip into the ground; with ``extra_bvh=TOE_BVH``
+0.5 to +3.1 cm); the shoulder girdle's +-2.9 deg limits clamp the captured shoulders in every frame.
"""

from __future__ import annotations

import dataclasses
import os
from pathlib import Path

import numpy as np
import torch

from .bvh import BvhMotion, axis_rotation, read_bvh
from .conditions import GAIT_NAMES, Conditions
from .rotations import matrix_to_quat, quat_to_matrix, skew_vector
from .spec import JOINT_DOF_COUNT, JointType, MusculoskeletonSpec

DEFAULT_BVH = Path(__file__).resolve().parents[2] / "assets" / "motion" / "walk.bvh"
"""The healthy walking cycle shipped with the project (``assets/motion/walk.bvh``, from Generative GaitNet)."""

MIRROR = np.diag([-1.0, 1.0, 1.0])
"""The sagittal reflection x -> -x (the model's left/right axis is x, its forward axis +z)."""

TOE_BVH = {"FootThumbR": "Character1_RightToeBase", "FootPinkyR": "Character1_RightToeBase",
           "FootThumbL": "Character1_LeftToeBase", "FootPinkyL": "Character1_LeftToeBase"}
"""Toe bodies -> the walk's toe joints, for ``ReferenceMotion.from_bvh(..., extra_bvh=TOE_BVH)``."""

ROOT_COORDS = 7
"""Root joint coordinates: position (x, y, z) [m], orientation quaternion (x, y, z, w)."""
ROOT_DOFS = 6
"""Root joint velocities: linear (x, y, z) [m/s] and angular (x, y, z) [rad/s], both in world."""


# --- rotations (NumPy, float64) ------------------------------------------------------------------------

def euler_xyz_to_matrix(angles: np.ndarray) -> np.ndarray:
    """``Rx(a0) Ry(a1) Rz(a2)`` (intrinsic XYZ, Newton's D6 ball joint) for angles [rad], [..., 3] -> [..., 3, 3]."""
    angles = np.asarray(angles, dtype=np.float64)
    return axis_rotation(0, angles[..., 0]) @ axis_rotation(1, angles[..., 1]) @ axis_rotation(2, angles[..., 2])


def matrix_to_euler_xyz(rot: np.ndarray) -> np.ndarray:
    """Intrinsic XYZ Euler angles (a0, a1, a2) [rad] with ``R = Rx(a0) Ry(a1) Rz(a2)``, [..., 3, 3] -> [..., 3].

    a1 is in [-pi/2, pi/2]. ``R = Rx Ry Rz`` has R[0, 2] = sin a1, R[1, 2] = -sin a0 cos a1, R[2, 2] =
    cos a0 cos a1, R[0, 1] = -cos a1 sin a2, R[0, 0] = cos a1 cos a2. At gimbal lock (cos a1 ~ 0) a2 is set
    to 0 and a0 read from R = Rx(a0) Ry(+-pi/2), whose column 1 is (0, cos a0, sin a0).
    """
    rot = np.asarray(rot, dtype=np.float64)
    r02 = np.clip(rot[..., 0, 2], -1.0, 1.0)
    cos1 = np.hypot(rot[..., 1, 2], rot[..., 2, 2])
    a1 = np.arctan2(r02, cos1)
    locked = cos1 < 1e-9
    a0 = np.where(locked, np.arctan2(rot[..., 2, 1], rot[..., 1, 1]), np.arctan2(-rot[..., 1, 2], rot[..., 2, 2]))
    a2 = np.where(locked, 0.0, np.arctan2(-rot[..., 0, 1], rot[..., 0, 0]))
    return np.stack([a0, a1, a2], -1)


def axis_angle_to_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rotation by ``angle`` [rad] ([...]) about the unit ``axis`` ([3]) (Rodrigues), [..., 3, 3]."""
    axis = np.asarray(axis, dtype=np.float64)
    angle = np.asarray(angle, dtype=np.float64)[..., None, None]
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def rotation_angle(rot: np.ndarray) -> np.ndarray:
    """Angle [rad] of rotation matrices, [..., 3, 3] -> [...]: atan2(|skew part| / 2, (trace - 1) / 2), accurate
    near 0 (where arccos of the trace loses half the digits)."""
    w = skew_vector(rot)
    return np.arctan2(0.5 * np.linalg.norm(w, axis=-1), 0.5 * (np.trace(rot, axis1=-2, axis2=-1) - 1.0))


def matrix_to_rotvec(rot: np.ndarray) -> np.ndarray:
    """Rotation vectors (axis x angle) [rad] of rotation matrices (angles < pi), [..., 3, 3] -> [..., 3]."""
    angle = rotation_angle(rot)
    w = skew_vector(rot)
    # w = 2 sin(angle) axis; angle / (2 sin angle) -> 1/2 as angle -> 0.
    factor = np.where(angle > 1e-8, angle / (2.0 * np.sin(np.maximum(angle, 1e-8))), 0.5)
    return w * factor[..., None]


def rotvec_to_matrix(v: np.ndarray) -> np.ndarray:
    """Rotation matrices of rotation vectors [rad], [..., 3] -> [..., 3, 3]."""
    v = np.asarray(v, dtype=np.float64)
    angle = np.linalg.norm(v, axis=-1)
    axis = v / np.maximum(angle, 1e-300)[..., None]
    x, y, z = np.moveaxis(axis, -1, 0)
    zero = np.zeros_like(x)
    k = np.stack([np.stack([zero, -z, y], -1), np.stack([z, zero, -x], -1), np.stack([-y, x, zero], -1)], -2)
    s, c = np.sin(angle)[..., None, None], np.cos(angle)[..., None, None]
    return np.eye(3) + s * k + (1.0 - c) * (k @ k)


# --- the skeleton's coordinates ------------------------------------------------------------------------

def coordinate_layout(spec: MusculoskeletonSpec) -> tuple[np.ndarray, np.ndarray]:
    """First joint coordinate and first DoF of each body's joint in ``joint_q`` / ``joint_qd`` ([B] each, int).

    Joints are in body order (depth first), as :func:`gaitwarp.sim.builder.build_agent` adds them: the
    root's 7 coordinates / 6 DoF first, then 3 per ball joint and 1 per revolute joint.
    """
    dofs = spec.joint_dof_count
    coords = np.where(spec.joint_type == JointType.FREE, ROOT_COORDS, dofs)
    q_start = np.concatenate([[0], np.cumsum(coords)[:-1]]).astype(np.int64)
    qd_start = np.concatenate([[0], np.cumsum(dofs)[:-1]]).astype(np.int64)
    if spec.joint_type[0] != JointType.FREE or np.any(spec.joint_type[1:] == JointType.FREE):
        raise ValueError("the reference motion needs exactly one free joint, on body 0 (the root)")
    return q_start, qd_start


def joint_rotations(spec: MusculoskeletonSpec, joint_q: np.ndarray) -> np.ndarray:
    """Rotation of each body's joint, joint frame (world-aligned at the zero pose) to parent, [..., B, 3, 3].

    The root's is the rotation of its quaternion; ball joints ``Rx(q0) Ry(q1) Rz(q2)``; revolute joints
    the rotation by q about ``joint_axis``.
    """
    joint_q = np.asarray(joint_q, dtype=np.float64)
    q_start, _ = coordinate_layout(spec)
    out = np.empty(joint_q.shape[:-1] + (spec.body_count, 3, 3))
    for b in range(spec.body_count):
        s = q_start[b]
        jt = JointType(spec.joint_type[b])
        if jt == JointType.FREE:
            out[..., b, :, :] = quat_to_matrix(joint_q[..., s + 3:s + 7])
        elif jt == JointType.BALL:
            out[..., b, :, :] = euler_xyz_to_matrix(joint_q[..., s:s + 3])
        else:
            out[..., b, :, :] = axis_angle_to_matrix(spec.joint_axis[b], joint_q[..., s])
    return out


def body_transforms(spec: MusculoskeletonSpec, joint_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of the reference skeleton in NumPy: body rotation [..., B, 3, 3] and origin
    [..., B, 3] in world for joint coordinates [..., C] (the same layout as Newton's ``joint_q``).

    With world-aligned joint frames at the zero pose, the chain rotation of body b is C_b = C_parent R_b
    (C_root = the root quaternion), its joint origin x_b = x_parent + C_parent (j_b - j_parent), its body
    frame rotation C_b Q_b and origin x_b + C_b (p_b - j_b), with (p_b, Q_b) the zero-pose body frame and
    j_b the zero-pose joint origin. The root's body frame is its joint frame.
    """
    joint_q = np.asarray(joint_q, dtype=np.float64)
    rel = joint_rotations(spec, joint_q)
    rest_rot = quat_to_matrix(spec.body_xform[:, 3:])
    chain = np.empty_like(rel)
    origin = np.empty(joint_q.shape[:-1] + (spec.body_count, 3))
    for b in range(spec.body_count):
        p = int(spec.body_parent[b])
        if p < 0:
            # The free joint's child frame is the body frame: body rotation = quaternion, origin = position.
            chain[..., b, :, :] = rel[..., b, :, :] @ rest_rot[b].T
            origin[..., b, :] = joint_q[..., 0:3] - np.einsum("...ij,j->...i", chain[..., b, :, :],
                                                              spec.body_xform[b, :3] - spec.joint_position[b])
            continue
        chain[..., b, :, :] = chain[..., p, :, :] @ rel[..., b, :, :]
        origin[..., b, :] = origin[..., p, :] + np.einsum("...ij,j->...i", chain[..., p, :, :],
                                                          spec.joint_position[b] - spec.joint_position[p])
    body_rot = chain @ rest_rot
    body_pos = origin + np.einsum("...bij,bj->...bi", chain, spec.body_xform[:, :3] - spec.joint_position)
    return body_rot, body_pos


def foot_corners(spec: MusculoskeletonSpec, body_rot: np.ndarray, body_pos: np.ndarray) -> np.ndarray:
    """World positions of the 8 box corners of every contact (foot) body, [..., feet, 8, 3]."""
    feet = np.flatnonzero(spec.body_contact)
    signs = np.array([[sx, sy, sz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)], dtype=np.float64)
    local = signs[None] * (spec.body_box_size[feet] / 2.0)[:, None]  # [feet, 8, 3]
    return body_pos[..., feet, None, :] + np.einsum("...fij,fkj->...fki", body_rot[..., feet, :, :], local)


def side_foot_heights(spec: MusculoskeletonSpec, joint_q: np.ndarray) -> dict[str, np.ndarray]:
    """``"L"`` / ``"R"`` -> height [m] of that side's lowest foot-box corner (its contact bodies) for joint
    coordinates [..., C], [...]."""
    corners = foot_corners(spec, *body_transforms(spec, joint_q))[..., 1].min(-1)  # [..., feet]
    names = [spec.body_name[b] for b in np.flatnonzero(spec.body_contact)]
    return {side: corners[..., [k for k, name in enumerate(names) if name.endswith(side)]].min(-1)
            for side in ("L", "R")}


def lowest_foot_height(spec: MusculoskeletonSpec, joint_q: np.ndarray) -> np.ndarray:
    """Height [m] of the lowest foot-box corner for joint coordinates [..., C], [...]."""
    return foot_corners(spec, *body_transforms(spec, joint_q))[..., 1].min(axis=(-2, -1))


def standing_root_height(spec: MusculoskeletonSpec) -> float:
    """Root (pelvis) height [m] of the zero pose lowered so its lowest foot-box corner is at y = 0
    (as :func:`gaitwarp.sim.builder.build_model` stands every agent)."""
    q = np.zeros(_coord_count(spec))
    q[0:3] = spec.body_xform[0, :3]
    q[6] = 1.0
    return float(spec.body_xform[0, 1] - lowest_foot_height(spec, q))


def _coord_count(spec: MusculoskeletonSpec) -> int:
    return int(spec.dof_count + 1)


def mirror_name(name: str, names: list[str]) -> str:
    """The left/right counterpart of a body or muscle name among ``names`` (``FemurL`` <-> ``FemurR``,
    ``L_Soleus`` <-> ``R_Soleus``), or the name itself for one on the midline."""
    for image in (name[:-1] + {"L": "R", "R": "L"}.get(name[-1:], name[-1:]),
                  {"L_": "R_", "R_": "L_"}.get(name[:2], name[:2]) + name[2:]):
        if image != name and image in names:
            return image
    return name


def mirror_index(names: list[str]) -> np.ndarray:
    """Index of each name's left/right counterpart among ``names`` (:func:`mirror_name`), [len(names)] int."""
    return np.array([names.index(mirror_name(name, names)) for name in names], dtype=np.int64)


def mirror_body_map(spec: MusculoskeletonSpec) -> np.ndarray:
    """Index of each body's mirror image (left <-> right by :func:`mirror_name`), [B], int.

    Raises ``ValueError`` if a mirrored pair's joint origins are not reflections of each other (x -> -x)
    within 1 mm, or a self-mirrored body's joint is off the midline.
    """
    out = mirror_index(list(spec.body_name))
    reflected = spec.joint_position[out] @ MIRROR
    bad = np.flatnonzero(np.linalg.norm(reflected - spec.joint_position, axis=1) > 1e-3)
    if bad.size:
        raise ValueError(f"bodies {[spec.body_name[b] for b in bad]} have no mirror image across x = 0")
    return out


def mirror_joint_q(spec: MusculoskeletonSpec, joint_q: np.ndarray) -> np.ndarray:
    """The pose reflected through the sagittal plane x = 0 (left and right swapped), [..., C] -> [..., C].

    A reflection S = diag(-1, 1, 1) maps a rotation R to S R S = Q R Q with Q = -S = Rx(pi), i.e. a rotation
    by the same angle about the axis Q n = (nx, -ny, -nz). Hence: root position x -> -x; root quaternion
    (x, y, z, w) -> (x, -y, -z, w); a ball joint's Rx(a) Ry(b) Rz(c) -> Rx(a) Ry(-b) Rz(-c) (taken from the
    mirror body); a revolute angle keeps its sign when Q maps the mirror body's axis onto the body's axis
    (knees, toes: axis x) and flips it when onto its negative (elbows: axis y).
    """
    joint_q = np.asarray(joint_q, dtype=np.float64)
    if not np.allclose(spec.body_xform[0, 3:], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
        raise NotImplementedError("mirror_joint_q assumes the root body frame is world-aligned at the zero pose")
    mirror = mirror_body_map(spec)
    q_start, _ = coordinate_layout(spec)
    out = np.empty_like(joint_q)
    out[..., 0:3] = joint_q[..., 0:3] * np.array([-1.0, 1.0, 1.0])
    out[..., 3:7] = joint_q[..., 3:7] * np.array([1.0, -1.0, -1.0, 1.0])
    q_flip = -MIRROR
    for b in range(1, spec.body_count):
        m, s, sm = mirror[b], q_start[b], q_start[mirror[b]]
        jt = JointType(spec.joint_type[b])
        if JointType(spec.joint_type[m]) != jt:
            raise ValueError(f"{spec.body_name[b]} and its mirror {spec.body_name[m]} have different joint types")
        if jt == JointType.BALL:
            out[..., s:s + 3] = joint_q[..., sm:sm + 3] * np.array([1.0, -1.0, -1.0])
        else:
            sign = float(np.dot(q_flip @ spec.joint_axis[m], spec.joint_axis[b]))
            if abs(abs(sign) - 1.0) > 1e-6:
                raise ValueError(f"revolute axes of {spec.body_name[b]} and {spec.body_name[m]} are not mirror images")
            out[..., s] = joint_q[..., sm] * np.sign(sign)
    return out


def mirror_dof_map(spec: MusculoskeletonSpec) -> tuple[np.ndarray, np.ndarray]:
    """The mirror image of a vector over the rotational DoFs (joint coordinates without the root's 7, the same as
    DoFs without the root's 6) as a signed permutation: ``mirrored[..., i] = sign[i] * x[..., source[i]]``, read
    off :func:`mirror_joint_q`. Returns (source [D - 6] int, sign [D - 6] of +-1.0)."""
    matrix = mirror_joint_q(spec, np.eye(_coord_count(spec)))[7:, 7:].T  # row i: output i's signed source
    source = np.abs(matrix).argmax(1)
    return source, matrix[np.arange(len(source)), source]


# --- retargeting ---------------------------------------------------------------------------------------

@dataclasses.dataclass
class BoneCheck:
    """One bone of the skeleton compared with the BVH rest pose."""

    body: str
    """Child body whose joint ends the bone."""
    parent: str
    """Nearest ancestor body with a BVH joint, where the bone starts."""
    model_vector: np.ndarray
    """Joint-to-joint vector of the skeleton at the zero pose [m], [3]."""
    bvh_vector: np.ndarray
    """The same vector in the BVH rest pose [m] (sum of offsets from parent_bvh to bvh), [3]."""

    @property
    def angle_deg(self) -> float:
        """Angle between the two directions [deg]."""
        a, b = self.model_vector, self.bvh_vector
        cos = np.dot(a, b) / max(np.linalg.norm(a) * np.linalg.norm(b), 1e-12)
        return float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))

    @property
    def length_ratio(self) -> float:
        """Skeleton bone length / BVH bone length."""
        return float(np.linalg.norm(self.model_vector) / max(np.linalg.norm(self.bvh_vector), 1e-12))


@dataclasses.dataclass
class RetargetReport:
    """How well the BVH fits the skeleton, from :meth:`ReferenceMotion.from_bvh`."""

    bones: list[BoneCheck]
    """Rest-pose bone directions, skeleton vs BVH (every body with a BVH joint and a BVH ancestor)."""
    revolute_residual_deg: dict[str, np.ndarray]
    """Per revolute body with a BVH joint: the rotation left after taking out the twist about the joint
    axis (off-axis rotation) per source frame [deg], [F]."""
    clamp_count: dict[str, np.ndarray]
    """Per body: how many cycle frames had each of its rotational DoF outside the joint limits (clamped),
    [dofs], int. Counted on the symmetric cycle (before resampling)."""
    frame_count: int
    """Frames per cycle the counts refer to."""
    heading_offset_deg: float
    """Yaw applied to the BVH world so the walk goes along the model's forward axis [deg]."""
    rest_forward_angle_deg: float
    """Angle between the BVH rest pose's foot direction and its walking direction [deg]."""
    cyclic_gap: np.ndarray
    """Jump from the last frame (extrapolated one frame) to the first before blending, per coordinate, [C]."""
    height_scale: float
    """Model pelvis standing height / BVH rest hip height."""
    symmetry_gap_deg: dict[str, float]
    """Per ball/revolute body: RMS difference [deg] between the source frames and the mirror image half a
    cycle later (how asymmetric the capture was), before symmetrisation."""
    foot_clearance: np.ndarray
    """Height of the lowest foot-box corner per phase sample at scale 1 [m], [P] (0: on the ground)."""
    body_bvh: list[str]
    """The BVH joint each body followed ("" if none), [B]."""

    def summary(self) -> str:
        """A human-readable digest of the checks."""
        lines = ["bone directions (skeleton vs BVH rest): angle [deg], length ratio"]
        for c in self.bones:
            lines.append(f"  {c.parent:>10s} -> {c.body:<10s} {c.angle_deg:6.2f}  {c.length_ratio:5.3f}")
        lines.append("revolute residual (off-axis rotation) [deg]: max / mean")
        for name, r in self.revolute_residual_deg.items():
            lines.append(f"  {name:<10s} {r.max():6.2f} / {r.mean():6.2f}")
        lines.append(f"clamped (DoF x frames, of {self.frame_count} frames)")
        for name, c in self.clamp_count.items():
            if c.any():
                lines.append(f"  {name:<10s} {c.tolist()}")
        lines.append(f"heading offset {self.heading_offset_deg:.2f} deg, rest-forward vs walk "
                     f"{self.rest_forward_angle_deg:.2f} deg, height scale {self.height_scale:.4f}")
        lines.append(f"lowest foot corner over the cycle [m]: {self.foot_clearance.min():.4f} .. "
                     f"{self.foot_clearance.max():.4f}")
        return "\n".join(lines)


def body_bvh_names(spec: MusculoskeletonSpec, extra_bvh: dict[str, str] | None = None) -> list[str]:
    """The BVH joint each body follows: ``spec.joint_bvh``, overridden by ``extra_bvh`` (body -> BVH joint)."""
    names = list(spec.joint_bvh)
    for body, joint in (extra_bvh or {}).items():
        names[spec.body_index(body)] = joint
    return names


def _parent_bvh(spec: MusculoskeletonSpec, body_bvh: list[str]) -> list[int]:
    """For each body, the nearest strict ancestor body with a BVH joint (-1 if none)."""
    out = []
    for b in range(spec.body_count):
        p = int(spec.body_parent[b])
        while p >= 0 and not body_bvh[p]:
            p = int(spec.body_parent[p])
        out.append(p)
    return out


def bone_direction_check(spec: MusculoskeletonSpec, bvh: BvhMotion,
                         body_bvh: list[str] | None = None) -> list[BoneCheck]:
    """Skeleton zero-pose joint-to-joint vectors vs the BVH rest pose, for every body with a BVH joint whose
    nearest ancestor with a BVH joint exists (lengths in metres if ``bvh.scale`` converts to metres).

    Args:
        spec: The skeleton.
        bvh: The motion (its rest pose: offsets only).
        body_bvh: BVH joint per body (:func:`body_bvh_names`); ``spec.joint_bvh`` if None.
    """
    body_bvh = list(spec.joint_bvh) if body_bvh is None else body_bvh
    rest = bvh.rest_positions()
    out = []
    for b, p in enumerate(_parent_bvh(spec, body_bvh)):
        if not body_bvh[b] or p < 0:
            continue
        jb, jp = bvh.joint_index(body_bvh[b]), bvh.joint_index(body_bvh[p])
        out.append(BoneCheck(spec.body_name[b], spec.body_name[p], spec.joint_position[b] - spec.joint_position[p],
                             rest[jb] - rest[jp]))
    return out


def _horizontal_unit(v: np.ndarray, what: str) -> np.ndarray:
    h = np.array([v[0], 0.0, v[2]])
    n = np.linalg.norm(h)
    if n < 1e-6:
        raise ValueError(f"{what} has no horizontal direction")
    return h / n


def _model_forward(spec: MusculoskeletonSpec) -> np.ndarray:
    """The skeleton's facing direction: heel (foot body with contact children) to toes, horizontal unit."""
    vecs = [spec.body_xform[c, :3] - spec.body_xform[p, :3] for c, p in enumerate(spec.body_parent)
            if p >= 0 and spec.body_contact[c] and spec.body_contact[p]]
    if not vecs:
        raise ValueError("the skeleton has no foot bodies with contact children to define its forward direction")
    return _horizontal_unit(np.mean(vecs, axis=0), "the skeleton's heel-to-toe direction")


def _bvh_rest_forward(spec: MusculoskeletonSpec, bvh: BvhMotion, body_bvh: list[str]) -> np.ndarray:
    """The BVH rest pose's facing direction: from each foot joint the skeleton follows to its farthest BVH
    child (the toe; rigs hang helper joints such as ``R_Talus_RIGMESH`` off the foot too)."""
    rest = bvh.rest_positions()
    vecs = []
    for b in range(spec.body_count):
        if spec.body_contact[b] and body_bvh[b]:
            j = bvh.joint_index(body_bvh[b])
            kids = np.flatnonzero(bvh.joint_parent == j)
            if kids.size:
                k = kids[np.argmax(np.linalg.norm(bvh.joint_offset[kids], axis=1))]
                vecs.append(rest[k] - rest[j])
    if not vecs:
        raise ValueError("no BVH foot joint with children to define the BVH's forward direction")
    return _horizontal_unit(np.mean(vecs, axis=0), "the BVH heel-to-toe direction")


def _yaw(angle: float) -> np.ndarray:
    return axis_rotation(1, np.float64(angle))


def _hermite_blend(x: np.ndarray, gap: np.ndarray, slope_gap: np.ndarray, blend: int) -> np.ndarray:
    """Adds to the last ``blend`` frames of x ([F, ...]) the cubic offset d(u), u = (n - (F - blend)) / blend,
    with d(0) = d'(0) = 0, d(1) = gap, d'(1) = slope_gap (per frame), so the extrapolated frame F meets
    frame 0 in value and rate."""
    F = x.shape[0]
    u = (np.arange(F - blend, F) - (F - blend)) / blend
    h_pos = 3 * u**2 - 2 * u**3
    h_vel = (u**3 - u**2) * blend
    shape = (blend,) + (1,) * (x.ndim - 1)
    out = x.copy()
    out[F - blend:] += h_pos.reshape(shape) * gap + h_vel.reshape(shape) * slope_gap
    return out


def _normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def _align_signs(q: np.ndarray) -> np.ndarray:
    """Quaternions [N, 4] with signs flipped so consecutive ones have a positive dot product."""
    q = q.copy()
    for i in range(1, q.shape[0]):
        if np.dot(q[i], q[i - 1]) < 0.0:
            q[i] = -q[i]
    return q


def _sample_cycle(q: np.ndarray, stride: float, times: np.ndarray) -> np.ndarray:
    """Periodic linear interpolation of cycle frames q ([N, C], root z progressing by ``stride`` per cycle)
    at fractional frame times in [0, N) ([P]); normalised lerp of the root quaternion."""
    N = q.shape[0]
    nxt = np.roll(q, -1, axis=0)
    nxt[-1, 2] += stride
    whole = np.floor(times)
    i0 = whole.astype(np.int64) % N
    w = (times - whole)[:, None]
    a, b = q[i0].copy(), nxt[i0].copy()
    # Times past the end of the cycle are later cycles: one stride further on each.
    cycles = np.floor_divide(whole, N)
    a[:, 2] += cycles * stride
    b[:, 2] += cycles * stride
    quat_b = np.where(np.sum(a[:, 3:7] * b[:, 3:7], -1, keepdims=True) < 0.0, -b[:, 3:7], b[:, 3:7])
    out = a + w * (b - a)
    out[:, 3:7] = _normalize(a[:, 3:7] + w * (quat_b - a[:, 3:7]))
    return out


def _limits(spec: MusculoskeletonSpec) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper limits of every joint coordinate (root: unbounded), [C] each."""
    C = _coord_count(spec)
    lo, hi = np.full(C, -np.inf), np.full(C, np.inf)
    q_start, _ = coordinate_layout(spec)
    for b in range(1, spec.body_count):
        n = JOINT_DOF_COUNT[JointType(spec.joint_type[b])]
        lo[q_start[b]:q_start[b] + n] = spec.joint_lower[b, :n]
        hi[q_start[b]:q_start[b] + n] = spec.joint_upper[b, :n]
    return lo, hi


def retarget_frames(spec: MusculoskeletonSpec, bvh: BvhMotion, body_bvh: list[str] | None = None
                    ) -> tuple[np.ndarray, dict]:
    """Joint coordinates of every BVH frame on the skeleton (before blending/symmetry/clamping), [F, C],
    and diagnostics (residuals, heading, height scale, the extrapolated frame F's root position).

    Root x, z relative to the first frame, along the model's forward axis; see the module docstring.

    Args:
        spec: The skeleton.
        bvh: The motion, lengths in metres (``read_bvh(path, scale=0.01)`` for centimetres).
        body_bvh: BVH joint per body (:func:`body_bvh_names`); ``spec.joint_bvh`` if None.
    """
    body_bvh = list(spec.joint_bvh) if body_bvh is None else body_bvh
    rot_g, pos_g = bvh.global_transforms()
    F = bvh.frame_count
    missing = sorted({n for n in body_bvh if n} - set(bvh.joint_name))
    if missing:
        raise ValueError(f"{bvh.path} lacks the BVH joints {missing} the skeleton follows")
    if not body_bvh[0]:
        raise ValueError(f"the root body {spec.body_name[0]!r} has no BVH joint to follow")
    root_j = bvh.joint_index(body_bvh[0])
    q_start, _ = coordinate_layout(spec)
    q = np.zeros((F, _coord_count(spec)))

    # Heading: turn the BVH world about y so the cycle's horizontal root displacement (first frame to the
    # frame after the last, extrapolated) points along the model's forward axis.
    root = pos_g[:, root_j]
    root_next = root[-1] + (root[-1] - root[-2])
    walk = _horizontal_unit(root_next - root[0], "the BVH root displacement over the cycle")
    forward = _model_forward(spec)
    # Yaw psi about +y maps (x, z) -> (x cos + z sin, -x sin + z cos); solve Ry(psi) walk = forward.
    heading = float(np.arctan2(walk[2] * forward[0] - walk[0] * forward[2],
                               walk[0] * forward[0] + walk[2] * forward[2]))
    W = _yaw(heading)
    rest_forward = _bvh_rest_forward(spec, bvh, body_bvh)
    rest_angle = float(np.degrees(np.arccos(np.clip(np.dot(rest_forward, walk), -1.0, 1.0))))

    # Root position: horizontal path from the first frame; height scaled to the model's standing height.
    rest_hip_height = float(bvh.rest_positions()[root_j, 1])
    height_scale = standing_root_height(spec) / rest_hip_height
    rel = (root - root[0]) @ W.T
    q[:, 0] = rel[:, 0]
    q[:, 1] = root[:, 1] * height_scale
    q[:, 2] = rel[:, 2]
    rest_pelvis = quat_to_matrix(spec.body_xform[0, 3:])
    q[:, 3:7] = matrix_to_quat(W @ rot_g[:, root_j] @ rest_pelvis)
    next_rel = (root_next - root[0]) @ W.T

    residual = {}
    for b, p in enumerate(_parent_bvh(spec, body_bvh)):
        if b == 0 or not body_bvh[b]:
            continue
        g = rot_g[:, bvh.joint_index(body_bvh[b])]
        r = g if p < 0 else np.swapaxes(rot_g[:, bvh.joint_index(body_bvh[p])], -1, -2) @ g
        s = q_start[b]
        if spec.joint_type[b] == JointType.BALL:
            q[:, s:s + 3] = matrix_to_euler_xyz(r)
        else:
            # Twist about the axis: the angle of R's image of a perpendicular unit u in the plane (u, a x u).
            axis = spec.joint_axis[b] / np.linalg.norm(spec.joint_axis[b])
            u = np.cross(axis, np.eye(3)[np.argmin(np.abs(axis))])
            u /= np.linalg.norm(u)
            v = np.cross(axis, u)
            ru = r @ u
            angle = np.arctan2(ru @ v, ru @ u)
            q[:, s] = angle
            left = r @ np.swapaxes(axis_angle_to_matrix(axis, angle), -1, -2)
            residual[spec.body_name[b]] = np.degrees(rotation_angle(left))
    info = dict(residual=residual, heading=heading, rest_angle=rest_angle, height_scale=height_scale,
                next_root=np.array([next_rel[0], root_next[1] * height_scale, next_rel[2]]))
    return q, info


# --- the reference cycle -------------------------------------------------------------------------------

@dataclasses.dataclass
class ReferenceMotion:
    """One symmetric, cyclic reference gait cycle on the skeleton, sampled at P even phases.

    Shapes: P = phase_count, C = joint coordinates (57), D = DoF (56). Sample k is at phase k / P.
    """

    spec: MusculoskeletonSpec = dataclasses.field(repr=False)
    """The skeleton the cycle was retargeted onto."""
    joint_q: np.ndarray
    """Joint coordinates per phase sample, [P, C], float64: root x, z relative to the cycle start [m]
    (z grows by about ``stride_length`` over the cycle), root height [m], root quaternion (x, y, z, w),
    joint angles [rad] within the limits."""
    joint_qd: np.ndarray
    """Joint velocities per phase sample at stride = cadence = scale = 1, [P, D], float64: root linear
    (world, [m/s]) and angular (world, [rad/s]) velocity, joint angle rates [rad/s]."""
    stride_length: float
    """Forward root displacement per cycle of the reference [m]."""
    cycle_duration_ref: float
    """Duration of the reference cycle [s] (frames per cycle x frame time)."""
    report: RetargetReport
    """The retargeting checks."""
    _cache: dict = dataclasses.field(default_factory=dict, repr=False)

    @property
    def phase_count(self) -> int:
        return int(self.joint_q.shape[0])

    @property
    def reference_speed(self) -> float:
        """Mean forward speed of the reference [m/s]: stride_length / cycle_duration_ref."""
        return self.stride_length / self.cycle_duration_ref

    # --- construction ------------------------------------------------------------------------------------
    @classmethod
    def from_bvh(cls, spec: MusculoskeletonSpec, bvh_path: str | os.PathLike = DEFAULT_BVH, *,
                 phase_count: int | None = None, bvh_scale: float = 0.01, blend_frames: int = 12,
                 symmetric: bool = True, extra_bvh: dict[str, str] | None = None) -> ReferenceMotion:
        """Retargets a BVH gait cycle onto ``spec`` (see the module docstring).

        Args:
            spec: The skeleton (e.g. :func:`gaitwarp.sim.usd_asset.load_usd_asset`).
            bvh_path: A BVH file holding one gait cycle (its frame count is the period).
            phase_count: Number of even phase samples P; the frame count if None.
            bvh_scale: Metres per BVH length unit (0.01: centimetres).
            blend_frames: Frames at the end of the cycle over which it is blended into the first frame.
            symmetric: Average each frame with the mirror of the frame half a cycle later.
            extra_bvh: More body -> BVH joint pairs on top of ``spec.joint_bvh``, e.g. :data:`TOE_BVH` (the
                skeleton file leaves the toes unmapped, so they stay straight while the captured toes
                extend by up to 42 deg at push-off).
        """
        bvh = read_bvh(bvh_path, scale=bvh_scale)
        N = bvh.frame_count
        if N < 4:
            raise ValueError(f"{bvh.path}: a gait cycle needs at least 4 frames, got {N}")
        if not 1 <= blend_frames <= N // 2:
            raise ValueError(f"blend_frames must be in [1, {N // 2}], got {blend_frames}")
        if phase_count is None:
            phase_count = N
        if phase_count < 4:
            raise ValueError(f"phase_count must be >= 4, got {phase_count}")
        body_bvh = body_bvh_names(spec, extra_bvh)
        q, info = retarget_frames(spec, bvh, body_bvh)
        stride = float(info["next_root"][2])

        # Cyclic: blend coordinates (root z without its progression, the root rotation as a rotation
        # vector) so that the extrapolated frame N meets frame 0 in value and rate.
        q[:, 3:7] = _align_signs(q[:, 3:7])
        rot = quat_to_matrix(q[:, 3:7])
        flat = q.copy()
        flat[:, 3:6] = 0.0  # root rotation handled separately
        flat[:, 6] = 0.0
        ext = flat[-1] + (flat[-1] - flat[-2])
        ext[0:3] = info["next_root"]
        ext[2] -= stride  # frame N is frame 0 one stride on
        gap = flat[0] - ext
        slope_gap = (flat[1] - flat[0]) - (flat[-1] - flat[-2])
        cyclic_gap = gap.copy()
        flat = _hermite_blend(flat, gap, slope_gap, blend_frames)
        # Root rotation: left-multiplied rotation-vector offset, the same Hermite profile.
        r_ext = rotvec_to_matrix(matrix_to_rotvec(rot[-1] @ rot[-2].T)) @ rot[-1]
        rgap = matrix_to_rotvec(rot[0] @ r_ext.T)
        rslope = matrix_to_rotvec(rot[1] @ rot[0].T) - matrix_to_rotvec(rot[-1] @ rot[-2].T)
        offsets = _hermite_blend(np.zeros((N, 3)), rgap, rslope, blend_frames)
        rot = rotvec_to_matrix(offsets) @ rot
        cyclic_gap[3:6] = rgap
        cyclic_gap[6] = 0.0
        q = flat
        q[:, 3:7] = _align_signs(matrix_to_quat(rot))

        # Symmetric: average with the mirror image half a cycle later (lateral x about the mean path).
        names = spec.body_name
        q_start, _ = coordinate_layout(spec)
        half = _sample_cycle(q, stride, np.arange(N) + N / 2.0)
        half[:, 2] -= stride / 2.0
        x_mid = q[:, 0].mean()
        half[:, 0] -= x_mid
        mirrored = mirror_joint_q(spec, half)
        mirrored[:, 0] += x_mid
        sym_gap = {}
        for b in range(1, spec.body_count):
            n = JOINT_DOF_COUNT[JointType(spec.joint_type[b])]
            s = q_start[b]
            sym_gap[names[b]] = float(np.degrees(np.sqrt(np.mean((q[:, s:s + n] - mirrored[:, s:s + n]) ** 2))))
        if symmetric:
            quat_m = np.where(np.sum(q[:, 3:7] * mirrored[:, 3:7], -1, keepdims=True) < 0.0, -mirrored[:, 3:7],
                              mirrored[:, 3:7])
            avg = 0.5 * (q + mirrored)
            avg[:, 3:7] = _normalize(q[:, 3:7] + quat_m)
            q = avg
        q[:, 0] -= q[0, 0]
        q[:, 2] -= q[0, 2]

        # Joint limits.
        lo, hi = _limits(spec)
        outside = (q < lo) | (q > hi)
        clamp_count = {}
        for b in range(1, spec.body_count):
            n = JOINT_DOF_COUNT[JointType(spec.joint_type[b])]
            clamp_count[names[b]] = outside[:, q_start[b]:q_start[b] + n].sum(0)
        q = np.clip(q, lo, hi)

        # Resample at P even phases; periodic central differences for the velocities.
        samples = _sample_cycle(q, stride, np.arange(phase_count) * (N / phase_count))
        samples[:, 3:7] = _align_signs(samples[:, 3:7])
        T = N * bvh.frame_time
        qd = _cycle_velocities(spec, samples, stride, T)
        bones = bone_direction_check(spec, bvh, body_bvh)
        report = RetargetReport(
            bones=bones, revolute_residual_deg=info["residual"], clamp_count=clamp_count, frame_count=N,
            heading_offset_deg=float(np.degrees(info["heading"])), rest_forward_angle_deg=info["rest_angle"],
            cyclic_gap=cyclic_gap, height_scale=info["height_scale"], symmetry_gap_deg=sym_gap,
            foot_clearance=lowest_foot_height(spec, samples), body_bvh=body_bvh)
        return cls(spec=spec, joint_q=samples, joint_qd=qd, stride_length=stride, cycle_duration_ref=T, report=report)

    def with_coordinates(self, spec: MusculoskeletonSpec, joint_q: np.ndarray) -> ReferenceMotion:
        """The same cycle (stride, duration) with other joint coordinates per phase sample, [P, C]: clamped to
        the joint limits, its velocities (periodic central differences) and foot clearance recomputed."""
        if joint_q.shape != self.joint_q.shape:
            raise ValueError(f"joint_q must have the cycle's shape {self.joint_q.shape}, got {joint_q.shape}")
        lo, hi = _limits(spec)
        q = np.clip(joint_q, lo, hi)
        report = dataclasses.replace(self.report, foot_clearance=lowest_foot_height(spec, q))
        return dataclasses.replace(self, joint_q=q, joint_qd=_cycle_velocities(spec, q, self.stride_length,
                                                                                 self.cycle_duration_ref),
                                   report=report, _cache={})

    def derived(self, key: str, make) -> ReferenceMotion:
        """The cycle ``make()`` derives from this one (e.g. its normative version), made once per ``key`` and
        kept with this cycle: environments built on one reference share it."""
        key = ("derived", key)
        if key not in self._cache:
            self._cache[key] = make()
        return self._cache[key]

    # --- timing and speed --------------------------------------------------------------------------------
    def heel_strike_phase(self, spec: MusculoskeletonSpec, side: str, samples: int = 200) -> float:
        """Phase in [0, 1) at which the heel of one leg ("L" or "R") strikes the ground in the reference cycle,
        by the method of Zeni et al. 2008 (the heel is farthest ahead of the pelvis at heel strike)."""
        if side not in ("L", "R"):
            raise ValueError(f"side must be 'L' or 'R', got {side!r}")
        phase = torch.arange(samples, dtype=torch.float32) / samples
        q, _ = self.pose(phase)
        _, origin = body_transforms(spec, q.numpy())
        ahead = origin[:, spec.body_index("Talus" + side), 2] - origin[:, 0, 2]
        return float(np.argmax(ahead)) / samples

    def cycle_duration(self, cadence: float | torch.Tensor = 1.0) -> float | torch.Tensor:
        """Cycle duration [s] at a cadence ratio: T_ref / cadence."""
        return self.cycle_duration_ref / cadence

    def speed(self, stride: float | torch.Tensor = 1.0, cadence: float | torch.Tensor = 1.0,
              scale: float | torch.Tensor = 1.0) -> float | torch.Tensor:
        """Mean forward speed [m/s]: stride_length x stride x scale / (T_ref / cadence), with ``scale`` the
        skeleton's length ratio (global x mean femur/tibia scale)."""
        return self.reference_speed * stride * cadence * scale

    # --- batched lookup ----------------------------------------------------------------------------------
    def _tables(self, device: torch.device) -> dict[str, torch.Tensor]:
        """The samples as float32 tensors on ``device`` (copied once per device, then reused)."""
        key = str(device)
        if key not in self._cache:
            q = self.joint_q
            q_next = np.roll(q, -1, axis=0)
            q_next[-1, 2] += self.stride_length
            # Nearest quaternion sign for the lerp towards the next sample.
            dots = np.sum(q[:, 3:7] * q_next[:, 3:7], -1, keepdims=True)
            q_next[:, 3:7] *= np.where(dots < 0.0, -1.0, 1.0)
            qd = self.joint_qd

            def t(x):
                return torch.as_tensor(np.ascontiguousarray(x), dtype=torch.float32, device=device)

            self._cache[key] = dict(q=t(q), dq=t(q_next - q), qd=t(qd), dqd=t(np.roll(qd, -1, axis=0) - qd))
        return self._cache[key]

    def pose(self, phase: torch.Tensor, stride: torch.Tensor | None = None, cadence: torch.Tensor | None = None,
             global_scale: torch.Tensor | None = None, leg_scale: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, torch.Tensor]:
        """Reference joint coordinates and velocities of a batch of agents, on ``phase``'s device.

        Args:
            phase: Gait phase in cycles, [A]: the fractional part picks the pose, the integer part counts
                whole cycles (each adds one stride to the root's forward position), so an agent's phase can
                simply accumulate ``dt / cycle_duration(cadence)``.
            stride: Stride ratio to the reference, [A] (1 if None).
            cadence: Cadence ratio to the reference, [A] (1 if None).
            global_scale: The skeleton's global length scale, [A] (1 if None).
            leg_scale: Mean of the femur and tibia length scales (both legs), [A] (1 if None); see
                :func:`leg_scale`. The length ratio L = global_scale x leg_scale.

        Returns:
            ``joint_q`` [A, C]: root x, z from the start of cycle 0 scaled by L (z also by stride), root height
            x L, root quaternion (x, y, z, w), joint angles; ``joint_qd`` [A, D]: root linear velocity (x, y
            scaled by L x cadence, z by stride x L x cadence), root angular velocity and joint rates x cadence.
        """
        tables = self._tables(phase.device)
        phase = phase.to(torch.float32)
        ones = torch.ones_like(phase)
        stride = ones if stride is None else stride.to(phase)
        cadence = ones if cadence is None else cadence.to(phase)
        length = ((ones if global_scale is None else global_scale.to(phase))
                  * (ones if leg_scale is None else leg_scale.to(phase)))
        P = self.phase_count
        cycles = torch.floor(phase)
        x = (phase - cycles) * P
        i0f = torch.floor(x)
        w = (x - i0f).unsqueeze(-1)
        i0 = i0f.long().clamp_(0, P - 1)  # x can round to P when phase is just below an integer
        q = tables["q"][i0] + w * tables["dq"][i0]
        qd = tables["qd"][i0] + w * tables["dqd"][i0]
        quat = q[:, 3:7] / torch.linalg.vector_norm(q[:, 3:7], dim=-1, keepdim=True)
        forward = stride * length
        root = torch.stack([q[:, 0] * length, q[:, 1] * length, (q[:, 2] + cycles * self.stride_length) * forward], -1)
        joint_q = torch.cat([root, quat, q[:, 7:]], -1)
        lin = torch.stack([qd[:, 0] * length, qd[:, 1] * length, qd[:, 2] * forward], -1) * cadence.unsqueeze(-1)
        joint_qd = torch.cat([lin, qd[:, 3:] * cadence.unsqueeze(-1)], -1)
        return joint_q, joint_qd

    def pose_for_conditions(self, phase: torch.Tensor, conditions: Conditions, skeleton_names: list[str]
                            ) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`pose` with stride, cadence and length scales read from per-agent :class:`Conditions`
        (``skeleton_names``: ``ConditionLayout.skeleton_names``)."""
        gait = conditions.gait
        stride, cadence = gait[:, GAIT_NAMES.index("stride")], gait[:, GAIT_NAMES.index("cadence")]
        global_scale = conditions.skeleton[:, skeleton_names.index("global")]
        return self.pose(phase, stride, cadence, global_scale, leg_scale(conditions.skeleton, skeleton_names))


def _cycle_velocities(spec: MusculoskeletonSpec, q: np.ndarray, stride: float, duration: float) -> np.ndarray:
    """Periodic central differences of cycle samples q ([P, C]) over a cycle of ``duration`` [s], [P, D]:
    root linear velocity (z unwrapped by ``stride``), root angular velocity in world from the quaternions
    (log(R_{k+1} R_{k-1}^T) / 2 dt), joint angle rates."""
    P = q.shape[0]
    dt = duration / P
    nxt, prv = np.roll(q, -1, axis=0), np.roll(q, 1, axis=0)
    nxt[-1, 2] += stride
    prv[0, 2] -= stride
    out = np.empty((P, spec.dof_count))
    out[:, 0:3] = (nxt[:, 0:3] - prv[:, 0:3]) / (2 * dt)
    r_n, r_p = quat_to_matrix(nxt[:, 3:7]), quat_to_matrix(prv[:, 3:7])
    out[:, 3:6] = matrix_to_rotvec(r_n @ np.swapaxes(r_p, -1, -2)) / (2 * dt)
    out[:, 6:] = (nxt[:, 7:] - prv[:, 7:]) / (2 * dt)
    return out


def leg_scale(skeleton: torch.Tensor, skeleton_names: list[str]) -> torch.Tensor:
    """Mean femur/tibia length scale of each agent (both legs), [A], from the skeleton conditions [A, S].

    The pelvis height and step length scale with the leg length; femur (0.40 m) and tibia (0.46 m) are of
    similar length, so their plain mean is used (the hip-to-ankle length ratio differs from it by < 0.4 %
    over the condition ranges).
    """
    cols = [skeleton_names.index(n) for n in ("FemurL", "FemurR", "TibiaL", "TibiaR")]
    return skeleton[:, cols].mean(-1)
