"""A reader for Biovision Hierarchy (BVH) motion files and their forward kinematics (NumPy, host only).

A BVH file has a ``HIERARCHY`` section (a tree of joints, each with an ``OFFSET`` from its parent in the
parent's frame and a list of ``CHANNELS``) and a ``MOTION`` section (``Frames:``, ``Frame Time:``, then one
line of channel values per frame, joints in file order, each joint's channels in the order it lists them).

Conventions (those of the format, as written by MotionBuilder and read by Generative GaitNet):

* Rotation channels are Euler angles in degrees about the joint's *local* axes, composed left to right in
  the listed order: for ``Zrotation Xrotation Yrotation`` the local rotation is ``R = Rz(z) Rx(x) Ry(y)``
  (each factor a right-handed rotation about that axis). A point in the joint frame maps to the parent frame
  as ``p_parent = t + R p``.
* The local translation ``t`` is the joint's ``OFFSET``; position channels, where a joint has them (the
  root), *replace* the offset component they name (the root's ``OFFSET`` is its rest position, and the
  channel values are absolute: adding both would put this file's hips 2 m up).
* Global transforms by forward kinematics: ``G_j = G_parent(j) T_j``, roots relative to the file's world.

Lengths stay in file units in :class:`BvhMotion`'s ``joint_offset`` and ``frames``; the position methods
multiply by :attr:`BvhMotion.scale` (``read_bvh(path, scale=0.01)`` turns this project's centimetres into
metres). Malformed input raises :class:`BvhError` (a ``ValueError``) naming the file and line.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re

import numpy as np

POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
"""Channel names of a translation along the parent frame's x, y, z axes (file units)."""
ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
"""Channel names of a rotation about the joint's local x, y, z axes (degrees)."""
CHANNEL_NAMES = POSITION_CHANNELS + ROTATION_CHANNELS
"""All channel names the reader accepts (case-sensitive, as the format writes them)."""


class BvhError(ValueError):
    """A malformed BVH file; the message names the file and (where it applies) the 1-based line."""

    def __init__(self, path: str, line: int | None, message: str):
        where = f"{path}:{line}" if line is not None else str(path)
        super().__init__(f"{where}: {message}")
        self.path = str(path)
        """The file that failed to parse."""
        self.line = line
        """1-based line of the problem, or None when it concerns the whole file."""


def axis_rotation(axis: int, angle: np.ndarray) -> np.ndarray:
    """Right-handed rotation matrices about coordinate axis ``axis`` (0 = x, 1 = y, 2 = z), [..., 3, 3].

    Args:
        axis: 0, 1 or 2.
        angle: Angles [rad], any shape [...].
    """
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    out = np.zeros(angle.shape + (3, 3))
    i, j = (axis + 1) % 3, (axis + 2) % 3
    out[..., axis, axis] = 1.0
    # Rx: [[1,0,0],[0,c,-s],[0,s,c]]; Ry and Rz are the cyclic permutations (y: z->x, z: x->y).
    out[..., i, i] = c
    out[..., i, j] = -s
    out[..., j, i] = s
    out[..., j, j] = c
    return out


@dataclasses.dataclass
class BvhMotion:
    """A BVH skeleton and its motion, as stored in the file. J = joints, F = frames, C = channels.

    Joints are in file order (depth first, parents before children), so forward kinematics is one pass.
    """

    path: str
    """The file it was read from."""
    joint_name: list[str]
    """Joint names (ROOT and JOINT entries; End Sites are not joints), [J]."""
    joint_parent: np.ndarray
    """Parent joint index, -1 for a root, [J], int32."""
    joint_offset: np.ndarray
    """``OFFSET`` of each joint from its parent, in the parent frame [file units], [J, 3], float64."""
    joint_channels: list[tuple[str, ...]]
    """Channel names of each joint in file order (e.g. ``("Zrotation", "Xrotation", "Yrotation")``), [J]."""
    joint_channel_start: np.ndarray
    """First column of each joint's channels in :attr:`frames`; joint j owns [start[j], start[j+1]), [J + 1], int32."""
    end_site_joint: np.ndarray
    """Joint each ``End Site`` hangs from, [E], int32."""
    end_site_offset: np.ndarray
    """``OFFSET`` of each End Site from its joint [file units], [E, 3], float64."""
    frame_time: float
    """Time between frames [s]."""
    frames: np.ndarray
    """Raw channel values per frame (file units, degrees), [F, C], float64."""
    scale: float = 1.0
    """Output length unit per file unit, applied by the position methods (0.01: centimetres to metres)."""

    @property
    def joint_count(self) -> int:
        return len(self.joint_name)

    @property
    def frame_count(self) -> int:
        return int(self.frames.shape[0])

    @property
    def channel_count(self) -> int:
        return int(self.frames.shape[1])

    @property
    def frame_rate(self) -> float:
        """Frames per second [Hz]."""
        return 1.0 / self.frame_time

    @property
    def duration(self) -> float:
        """Time from the first to the last frame [s]: (F - 1) x frame_time."""
        return (self.frame_count - 1) * self.frame_time

    def joint_index(self, name: str) -> int:
        """Index of a joint by name; raises ``KeyError`` naming the joints."""
        try:
            return self.joint_name.index(name)
        except ValueError:
            raise KeyError(f"unknown BVH joint {name!r}; {self.path} has {self.joint_name}") from None

    def channel(self, joint: str | int, channel: str) -> np.ndarray:
        """Raw values of one channel of one joint over all frames (file units or degrees), [F]."""
        j = self.joint_index(joint) if isinstance(joint, str) else int(joint)
        names = self.joint_channels[j]
        if channel not in names:
            raise KeyError(f"BVH joint {self.joint_name[j]!r} has channels {names}, not {channel!r}")
        return self.frames[:, self.joint_channel_start[j] + names.index(channel)]

    def local_rotations(self) -> np.ndarray:
        """Local rotation of every joint in every frame, joint frame to parent frame, [F, J, 3, 3].

        ``R = R_c1 R_c2 R_c3`` over the joint's rotation channels in listed order (degrees); identity for a
        joint without rotation channels.
        """
        F, J = self.frame_count, self.joint_count
        out = np.broadcast_to(np.eye(3), (F, J, 3, 3)).copy()
        for j, names in enumerate(self.joint_channels):
            start = int(self.joint_channel_start[j])
            for k, name in enumerate(names):
                if name in ROTATION_CHANNELS:
                    axis = ROTATION_CHANNELS.index(name)
                    out[:, j] = out[:, j] @ axis_rotation(axis, np.radians(self.frames[:, start + k]))
        return out

    def local_translations(self) -> np.ndarray:
        """Local translation of every joint in every frame [scaled units], [F, J, 3]: the offset, with any
        position channel replacing the component it names."""
        F = self.frame_count
        out = np.broadcast_to(self.joint_offset, (F, self.joint_count, 3)).copy()
        for j, names in enumerate(self.joint_channels):
            start = int(self.joint_channel_start[j])
            for k, name in enumerate(names):
                if name in POSITION_CHANNELS:
                    out[:, j, POSITION_CHANNELS.index(name)] = self.frames[:, start + k]
        return out * self.scale

    def root_translation(self) -> np.ndarray:
        """Position of the first root joint in the file's world per frame [scaled units], [F, 3]."""
        return self.local_translations()[:, 0]

    def global_transforms(self) -> tuple[np.ndarray, np.ndarray]:
        """World rotation [F, J, 3, 3] and position [F, J, 3] (scaled units) of every joint, by forward
        kinematics ``G_j = G_parent T_j``."""
        local_rot, local_pos = self.local_rotations(), self.local_translations()
        rot, pos = np.empty_like(local_rot), np.empty_like(local_pos)
        for j, parent in enumerate(self.joint_parent):
            if parent < 0:
                rot[:, j], pos[:, j] = local_rot[:, j], local_pos[:, j]
            else:
                rot[:, j] = rot[:, parent] @ local_rot[:, j]
                pos[:, j] = pos[:, parent] + np.einsum("fab,fb->fa", rot[:, parent], local_pos[:, j])
        return rot, pos

    def global_matrices(self) -> np.ndarray:
        """:meth:`global_transforms` as homogeneous 4x4 matrices, [F, J, 4, 4]."""
        rot, pos = self.global_transforms()
        out = np.zeros(rot.shape[:2] + (4, 4))
        out[..., :3, :3] = rot
        out[..., :3, 3] = pos
        out[..., 3, 3] = 1.0
        return out

    def rest_positions(self) -> np.ndarray:
        """World positions of the joints in the rest pose (offsets only, no channels) [scaled units], [J, 3]."""
        pos = np.zeros((self.joint_count, 3))
        for j, parent in enumerate(self.joint_parent):
            pos[j] = self.joint_offset[j] * self.scale + (pos[parent] if parent >= 0 else 0.0)
        return pos


_NUMBER = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def _float(path: str, line: int, token: str) -> float:
    if not _NUMBER.match(token):
        raise BvhError(path, line, f"expected a number, got {token!r}")
    return float(token)


def read_bvh(path: str | os.PathLike, *, scale: float = 1.0) -> BvhMotion:
    """Reads a BVH file.

    Args:
        path: The ``.bvh`` file.
        scale: Output length unit per file unit for the position methods of the result (0.01: cm to m).

    Raises:
        FileNotFoundError: The file does not exist.
        BvhError: The hierarchy or motion section is malformed (unbalanced braces, a missing ``OFFSET``,
            an unknown channel name, a wrong channel count, a frame with the wrong number of values,
            fewer frame lines than ``Frames:`` says, non-numeric values).
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"BVH file not found: {path}")
    if not (scale > 0.0 and math.isfinite(scale)):
        raise ValueError(f"scale must be a positive finite number, got {scale}")
    with open(path, encoding="utf-8", errors="replace") as f:
        lines = f.read().splitlines()

    # Hierarchy: tokens with their 1-based line numbers, up to the MOTION keyword.
    tokens: list[tuple[str, int]] = []
    motion_line = None
    for i, text in enumerate(lines):
        words = text.split()
        if words and words[0] == "MOTION":
            motion_line = i
            break
        tokens.extend((w, i + 1) for w in words)
    if motion_line is None:
        raise BvhError(path, None, "no MOTION section")

    pos = 0

    def take(expected: str | None = None, *, what: str | None = None) -> tuple[str, int]:
        """Next token and its line; ``expected``: the token must be exactly this; ``what``: for messages."""
        nonlocal pos
        if pos >= len(tokens):
            wanted = repr(expected) if expected is not None else (what or "more")
            raise BvhError(path, motion_line + 1, f"hierarchy ends early before MOTION (expected {wanted})")
        tok, line = tokens[pos]
        pos += 1
        if expected is not None and tok != expected:
            raise BvhError(path, line, f"expected {expected!r}, got {tok!r}")
        return tok, line

    def take_offset() -> np.ndarray:
        take("OFFSET")
        values = []
        for _ in range(3):
            tok, line = take(what="an OFFSET value")
            values.append(_float(path, line, tok))
        return np.array(values)

    names: list[str] = []
    parents: list[int] = []
    offsets: list[np.ndarray] = []
    channels: list[tuple[str, ...]] = []
    end_joint: list[int] = []
    end_offset: list[np.ndarray] = []

    def parse_joint(parent: int) -> None:
        name_tok, name_line = take(what="a joint name")
        if name_tok in ("{", "}"):
            raise BvhError(path, name_line, "joint has no name")
        if name_tok in names:
            raise BvhError(path, name_line, f"duplicate joint name {name_tok!r}")
        j = len(names)
        names.append(name_tok)
        parents.append(parent)
        take("{")
        offsets.append(take_offset())
        _, ch_line = take("CHANNELS")
        count_tok = take(what="a channel count")[0]
        if not count_tok.isdigit():
            raise BvhError(path, ch_line, f"CHANNELS count must be an integer, got {count_tok!r}")
        ch = []
        for _ in range(int(count_tok)):
            c, c_line = take(what="a channel name")
            if c not in CHANNEL_NAMES:
                raise BvhError(path, c_line, f"unknown channel {c!r} of joint {name_tok!r}; allowed: {list(CHANNEL_NAMES)}")
            if c in ch:
                raise BvhError(path, c_line, f"channel {c!r} repeated on joint {name_tok!r}")
            ch.append(c)
        channels.append(tuple(ch))
        while True:
            tok, line = take(what="'JOINT', 'End Site' or '}'")
            if tok == "}":
                return
            if tok == "JOINT":
                parse_joint(j)
            elif tok == "End":
                take("Site")
                take("{")
                end_joint.append(j)
                end_offset.append(take_offset())
                take("}")
            else:
                raise BvhError(path, line, f"expected 'JOINT', 'End Site' or '}}' in joint {name_tok!r}, got {tok!r}")

    take("HIERARCHY")
    while pos < len(tokens):
        tok, line = take()
        if tok != "ROOT":
            raise BvhError(path, line, f"expected 'ROOT', got {tok!r}")
        parse_joint(-1)
    if not names:
        raise BvhError(path, motion_line + 1, "the hierarchy has no ROOT joint")

    # Motion: "Frames: F", "Frame Time: t", then F lines of values.
    def header(index: int, label: str) -> str:
        if index >= len(lines):
            raise BvhError(path, index + 1, f"missing {label!r} line")
        text = lines[index].strip()
        if not text.startswith(label):
            raise BvhError(path, index + 1, f"expected {label!r}, got {text[:40]!r}")
        return text[len(label):].strip()

    frames_text = header(motion_line + 1, "Frames:")
    if not frames_text.isdigit():
        raise BvhError(path, motion_line + 2, f"frame count must be a non-negative integer, got {frames_text!r}")
    frame_count = int(frames_text)
    frame_time = _float(path, motion_line + 3, header(motion_line + 2, "Frame Time:"))
    if not frame_time > 0.0:
        raise BvhError(path, motion_line + 3, f"frame time must be positive, got {frame_time}")
    channel_start = np.concatenate([[0], np.cumsum([len(c) for c in channels])]).astype(np.int32)
    C = int(channel_start[-1])
    body = [(i, t) for i, t in enumerate(lines[motion_line + 3:], start=motion_line + 4) if t.strip()]
    if len(body) < frame_count:
        raise BvhError(path, len(lines), f"'Frames: {frame_count}' but only {len(body)} frame lines follow")
    if len(body) > frame_count:
        raise BvhError(path, body[frame_count][0], f"extra line after the {frame_count} frames")
    frames = np.empty((frame_count, C))
    for f, (line, text) in enumerate(body):
        values = text.split()
        if len(values) != C:
            raise BvhError(path, line, f"frame {f} has {len(values)} values, the hierarchy has {C} channels")
        try:
            frames[f] = np.array(values, dtype=np.float64)
        except ValueError:
            bad = next(v for v in values if not _NUMBER.match(v))
            raise BvhError(path, line, f"frame {f}: expected a number, got {bad!r}") from None
    if not np.all(np.isfinite(frames)):
        bad = int(np.flatnonzero(~np.all(np.isfinite(frames), axis=1))[0])
        raise BvhError(path, body[bad][0], f"frame {bad} has a non-finite value")

    return BvhMotion(
        path=path, joint_name=names, joint_parent=np.array(parents, np.int32),
        joint_offset=np.array(offsets, np.float64).reshape(-1, 3), joint_channels=channels,
        joint_channel_start=channel_start, end_site_joint=np.array(end_joint, np.int32),
        end_site_offset=np.array(end_offset, np.float64).reshape(-1, 3), frame_time=frame_time,
        frames=frames, scale=float(scale),
    )
