"""Host-side derivation of the muscle path anchors and of the sparse moment-arm structure (NumPy, once).

Anchors: the first and last waypoint of a muscle are fixed on their body. An intermediate waypoint
closer than :data:`BLEND_RADIUS` to the joint origin of the nearest body is attached to that body and
to its parent, with weights proportional to 1/sqrt(distance to each body's joint origin), normalised
(the rule of the Generative GaitNet / MASS code this model comes from), so the path follows both bones.

Moment arms: a muscle is an internal force, so its generalized force on a DoF is non-zero only if the
DoF's joint separates some of its anchor bodies from others. Those (muscle, DoF) pairs are the
non-zeros of J^T; they are listed once per model (CSR by muscle) and shared by all agents.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from .rotations import quat_to_matrix
from .spec import MusculoskeletonSpec

BLEND_RADIUS = 0.08
"""Distance to a joint origin [m] under which an intermediate waypoint is blended over two bodies."""


@dataclasses.dataclass
class MuscleAnchors:
    """Each waypoint as a weighted sum of up to two body-fixed points; W = waypoint count."""

    body: np.ndarray
    """Anchor bodies, [W, 2], int32; the second is -1 for a single-body anchor."""
    weight: np.ndarray
    """Anchor weights summing to 1, [W, 2], float64 (0 for an unused second anchor)."""
    local: np.ndarray
    """Anchor position in each anchor body's frame at the zero pose [m], [W, 2, 3], float64."""


def compute_anchors(spec: MusculoskeletonSpec) -> MuscleAnchors:
    """Anchors of every waypoint of the reference model (see the module docstring for the rule)."""
    W = spec.waypoint_count
    rot = quat_to_matrix(spec.body_xform[:, 3:])
    pos = spec.body_xform[:, :3]
    body = np.full((W, 2), -1, np.int32)
    weight = np.zeros((W, 2))
    local = np.zeros((W, 2, 3))
    starts = spec.muscle_waypoint_start

    def to_local(b, p):
        return rot[b].T @ (p - pos[b])

    for m in range(spec.muscle_count):
        for w in range(starts[m], starts[m + 1]):
            p = spec.waypoint_position[w]
            dist = np.linalg.norm(spec.joint_position - p, axis=1)
            nearest = int(np.argmin(dist))
            end_point = w == starts[m] or w == starts[m + 1] - 1
            if not end_point and dist[nearest] < BLEND_RADIUS:
                pair = [nearest]
                if spec.body_parent[nearest] >= 0:
                    pair.append(int(spec.body_parent[nearest]))
                wts = np.array([1.0 / np.sqrt(dist[b]) for b in pair])
                wts /= wts.sum()
            else:
                pair, wts = [int(spec.waypoint_body[w])], np.array([1.0])
            for k, b in enumerate(pair):
                body[w, k], weight[w, k], local[w, k] = b, wts[k], to_local(b, p)
    return MuscleAnchors(body, weight, local)


def body_ancestor_masks(spec: MusculoskeletonSpec) -> np.ndarray:
    """Bit b' of entry b is set when body b' is b itself or one of its ancestors, [B], int64."""
    masks = np.zeros(spec.body_count, np.int64)
    for b in range(spec.body_count):
        masks[b] = 1 << b
        p = spec.body_parent[b]
        if p >= 0:
            masks[b] |= masks[p]
    return masks


@dataclasses.dataclass
class MomentArmLayout:
    """Non-zeros of J^T, grouped by muscle (CSR); N = non-zero count, D = DoF count of one agent."""

    muscle_dof_start: np.ndarray
    """Muscle m's entries are [start[m], start[m+1]), [M + 1], int32."""
    entry_muscle: np.ndarray
    """Muscle of each entry, [N], int32."""
    entry_dof: np.ndarray
    """Agent-local DoF of each entry, [N], int32."""
    dof_body: np.ndarray
    """Child body of the joint each DoF belongs to, [D], int32."""


def compute_moment_arm_layout(spec: MusculoskeletonSpec, anchors: MuscleAnchors) -> MomentArmLayout:
    """Lists the (muscle, DoF) pairs whose joint lies between some anchor bodies of the muscle."""
    masks = body_ancestor_masks(spec)
    dof_body = np.repeat(np.arange(spec.body_count, dtype=np.int32), spec.joint_dof_count)
    starts, muscles, dofs = [0], [], []
    for m in range(spec.muscle_count):
        w0, w1 = spec.muscle_waypoint_start[m], spec.muscle_waypoint_start[m + 1]
        bodies = sorted({int(b) for b in anchors.body[w0:w1].ravel() if b >= 0})
        for d, c in enumerate(dof_body):
            moved = [(masks[b] >> c) & 1 for b in bodies]
            # A joint moves the muscle only if it moves some anchor bodies and not others.
            if any(moved) and not all(moved):
                muscles.append(m)
                dofs.append(d)
        starts.append(len(dofs))
    return MomentArmLayout(np.array(starts, np.int32), np.array(muscles, np.int32), np.array(dofs, np.int32),
                           dof_body)
