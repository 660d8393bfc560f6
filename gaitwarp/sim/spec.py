"""The musculoskeletal model as plain NumPy arrays: one agent, the reference anatomy, the zero pose.

This is the single in-memory form of the model. It is read from the project's USD asset
(:mod:`gaitwarp.sim.usd_asset`), written to it by ``scripts/convert_model.py`` from the source XML
(:mod:`gaitwarp.sim.source_xml`), and turned into a batched Newton model by :mod:`gaitwarp.sim.builder`.
World frame: Y up, metres, kilograms, radians. Bodies are stored in depth-first order (parents first).
"""

from __future__ import annotations

import dataclasses
import enum

import numpy as np


class JointType(enum.IntEnum):
    """Joint connecting a body to its parent."""

    FREE = 0
    """6 DoF root joint (3 translations, 3 rotations)."""
    BALL = 1
    """3 rotational DoF about the joint frame's x, y, z axes, each with limits."""
    REVOLUTE = 2
    """1 rotational DoF about ``joint_axis``."""


JOINT_DOF_COUNT = {JointType.FREE: 6, JointType.BALL: 3, JointType.REVOLUTE: 1}


@dataclasses.dataclass
class ConditionRange:
    """Valid range of one anatomy or gait condition (from condition_ranges.csv)."""

    kind: str
    """One of ``gait``, ``skeleton``, ``torsion``, ``muscle_length``, ``muscle_force``."""
    name: str
    """Condition name: ``stride``/``cadence``, a skeleton scale name, a femur name, or a muscle name."""
    lower: float
    """Smallest valid value (ratio, or rad for torsion)."""
    upper: float
    """Largest valid value."""
    group: str = ""
    """Muscle group the condition belongs to (muscle conditions only)."""


@dataclasses.dataclass
class MusculoskeletonSpec:
    """One reference agent: skeleton, muscles and the valid condition ranges.

    Shapes use B = body_count (23), M = muscle_count (304), W = waypoint_count (1250).
    """

    body_name: list[str]
    """Body names, [B]."""
    body_parent: np.ndarray
    """Parent body index, -1 for the root, [B], int32."""
    body_xform: np.ndarray
    """Body frame in world at the zero pose: position [m] and unit quaternion (x, y, z, w), [B, 7], float64."""
    body_mass: np.ndarray
    """Body mass [kg], [B], float64."""
    body_inertia: np.ndarray
    """Rotational inertia about the COM in the body frame [kg m^2], [B, 3, 3], float64."""
    body_box_size: np.ndarray
    """Full edge lengths of the body's box along its body-frame axes [m], [B, 3], float64."""
    body_contact: np.ndarray
    """True for bodies whose shape collides with the ground (the feet), [B], bool."""
    joint_type: np.ndarray
    """:class:`JointType` of the joint from parent to body, [B], int32."""
    joint_position: np.ndarray
    """Joint origin in world at the zero pose [m] (the joint frame is world-aligned there), [B, 3]."""
    joint_axis: np.ndarray
    """Rotation axis of a revolute joint in the joint frame (unit), zero otherwise, [B, 3]."""
    joint_lower: np.ndarray
    """Lower angle limit per rotational DoF [rad] (ball: x, y, z; revolute: first entry), [B, 3]."""
    joint_upper: np.ndarray
    """Upper angle limit per rotational DoF [rad], [B, 3]."""
    joint_kp: np.ndarray
    """PD stiffness per rotational DoF from the skeleton file [N m/rad], [B, 3]."""
    joint_damping: np.ndarray
    """Passive joint damping [N m s/rad], [B]."""
    joint_bvh: list[str]
    """Name of the BVH joint the body follows ("" if none), [B]."""
    muscle_name: list[str]
    """Musculotendon unit names, [M]."""
    muscle_f0: np.ndarray
    """Maximum isometric force [N], [M]."""
    muscle_lm: np.ndarray
    """Optimal fibre length as a fraction of the rest path length l_mt0, [M]."""
    muscle_lt: np.ndarray
    """Tendon slack length as a fraction of l_mt0, [M]."""
    muscle_pennation: np.ndarray
    """Pennation angle at optimal fibre length [rad], [M]."""
    muscle_lmax: np.ndarray
    """``lmax`` attribute of the source file (kept, not used by the Hill model), [M]."""
    muscle_type1_fraction: np.ndarray
    """Fraction of slow-twitch fibres (for metabolic cost), [M]."""
    muscle_waypoint_start: np.ndarray
    """First waypoint of each muscle; muscle m owns [start[m], start[m+1]), [M + 1], int32."""
    waypoint_body: np.ndarray
    """Body each waypoint is attached to in the source file, [W], int32."""
    waypoint_position: np.ndarray
    """Waypoint position in world at the zero pose [m], [W, 3]."""
    condition_ranges: list[ConditionRange]
    """Valid ranges of all conditions, in the order of condition_ranges.csv."""

    @property
    def body_count(self) -> int:
        return len(self.body_name)

    @property
    def muscle_count(self) -> int:
        return len(self.muscle_name)

    @property
    def waypoint_count(self) -> int:
        return int(self.waypoint_position.shape[0])

    @property
    def joint_dof_count(self) -> np.ndarray:
        """Number of DoF of each body's parent joint, [B], int32."""
        return np.array([JOINT_DOF_COUNT[JointType(t)] for t in self.joint_type], dtype=np.int32)

    @property
    def dof_count(self) -> int:
        return int(self.joint_dof_count.sum())

    @property
    def joint_dof_names(self) -> list[str]:
        """A name per DoF of joint_qd after the free root's six: the child body's, with the axis (x, y, z) of a
        ball joint's, [D - 6]."""
        names = []
        for b in range(1, self.body_count):
            count = int(self.joint_dof_count[b])
            names += [self.body_name[b]] if count == 1 else [f"{self.body_name[b]}.{'xyz'[k]}" for k in range(count)]
        return names

    @property
    def total_mass(self) -> float:
        return float(self.body_mass.sum())

    def body_index(self, name: str) -> int:
        """Index of a body by name; raises ``KeyError`` naming the valid bodies."""
        try:
            return self.body_name.index(name)
        except ValueError:
            raise KeyError(f"unknown body {name!r}; bodies are {self.body_name}") from None

    def muscle_index(self, name: str) -> int:
        """Index of a muscle by name; raises ``KeyError`` if it is not in the model."""
        try:
            return self.muscle_name.index(name)
        except ValueError:
            raise KeyError(f"unknown muscle {name!r}; the model has {self.muscle_count} muscles "
                           f"(e.g. {self.muscle_name[:3]})") from None


def box_inertia(mass: float, size: np.ndarray) -> np.ndarray:
    """Inertia of a solid box about its centre, [3, 3]: I_xx = m (y^2 + z^2) / 12, etc."""
    x, y, z = size
    return np.diag([y * y + z * z, x * x + z * z, x * x + y * y]) * (mass / 12.0)
