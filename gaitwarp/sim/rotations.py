"""Rotation helpers in NumPy (and a few in torch, for the environment's per-step work), batched over leading axes;
quaternions are (x, y, z, w) as in Newton and the spec; +y is up."""

from __future__ import annotations

import numpy as np
import torch


def quat_to_matrix(q: np.ndarray) -> np.ndarray:
    """Rotation matrix of unit quaternions (x, y, z, w), [..., 4] -> [..., 3, 3]."""
    x, y, z, w = np.moveaxis(np.asarray(q, dtype=np.float64), -1, 0)
    return np.stack([
        np.stack([1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)], -1),
        np.stack([2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)], -1),
        np.stack([2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)], -1),
    ], -2)


def matrix_to_quat(rot: np.ndarray) -> np.ndarray:
    """Unit quaternions (x, y, z, w) with w >= 0 of rotation matrices, [..., 3, 3] -> [..., 4] (Shepperd's method)."""
    rot = np.asarray(rot, dtype=np.float64)
    m = rot.reshape(-1, 3, 3)
    out = np.empty((m.shape[0], 4))
    tr = np.trace(m, axis1=1, axis2=2)
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2]], -1)
    case = np.where(tr > diag.max(-1), 3, np.argmax(diag, -1))
    for k in range(4):
        sel = case == k
        if not sel.any():
            continue
        r = m[sel]
        if k == 3:
            s = 2.0 * np.sqrt(1.0 + tr[sel])
            q = np.concatenate([skew_vector(r) / s[:, None], s[:, None] / 4], -1)
        else:
            i, j, l = k, (k + 1) % 3, (k + 2) % 3
            s = 2.0 * np.sqrt(np.maximum(1.0 + r[:, i, i] - r[:, j, j] - r[:, l, l], 1e-300))
            q = np.empty((r.shape[0], 4))
            q[:, i] = s / 4
            q[:, j] = (r[:, j, i] + r[:, i, j]) / s
            q[:, l] = (r[:, l, i] + r[:, i, l]) / s
            q[:, 3] = (r[:, l, j] - r[:, j, l]) / s
        out[sel] = q
    out *= np.where(out[:, 3:] < 0.0, -1.0, 1.0)
    return (out / np.linalg.norm(out, axis=1, keepdims=True)).reshape(rot.shape[:-2] + (4,))


def skew_vector(rot: np.ndarray) -> np.ndarray:
    """(R32 - R23, R13 - R31, R21 - R12) = 2 sin(angle) axis, [..., 3, 3] -> [..., 3]."""
    return np.stack([rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0],
                     rot[..., 1, 0] - rot[..., 0, 1]], -1)


def quat_conj(q: np.ndarray) -> np.ndarray:
    """Conjugate (= inverse for unit quaternions), [..., 4]."""
    return q * np.array([-1.0, -1.0, -1.0, 1.0])


def quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a b of quaternions, [..., 4]."""
    av, aw = a[..., :3], a[..., 3:]
    bv, bw = b[..., :3], b[..., 3:]
    # (a_v, a_w)(b_v, b_w) = (a_w b_v + b_w a_v + a_v x b_v, a_w b_w - a_v . b_v)
    return np.concatenate([aw * bv + bw * av + np.cross(av, bv),
                           aw * bw - np.sum(av * bv, axis=-1, keepdims=True)], axis=-1)


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotates vectors v [..., 3] by unit quaternions q [..., 4]."""
    qv, qw = q[..., :3], q[..., 3:]
    # v' = v + 2 w (q_v x v) + 2 q_v x (q_v x v)
    t = 2.0 * np.cross(qv, v)
    return v + qw * t + np.cross(qv, t)


def torch_quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Rotates v [..., 3] by unit quaternions q [..., 4] (x, y, z, w)."""
    xyz, w = q[..., :3], q[..., 3:4]
    t = 2.0 * torch.cross(xyz, v, dim=-1)
    return v + w * t + torch.cross(xyz, t, dim=-1)


def torch_quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices [..., 3, 3] of unit quaternions (x, y, z, w)."""
    x, y, z, w = q.unbind(-1)
    return torch.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w),
        2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w),
        2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y),
    ], dim=-1).view(*q.shape[:-1], 3, 3)


def torch_heading(q: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """(cos, sin) of the heading (yaw about +y) of unit quaternions q [A, 4], each [A]: where their +z faces."""
    forward = torch.zeros_like(q[..., :3])  # made on q's device: no host-to-device copy per step
    forward[..., 2] = 1.0
    forward = torch_quat_rotate(q, forward)
    yaw = torch.atan2(forward[..., 0], forward[..., 2])
    return torch.cos(yaw), torch.sin(yaw)


def torch_to_heading_frame(v: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotates world vectors v [A, ..., 3] by -yaw about +y (``cos``, ``sin`` [A] from :func:`torch_heading`)."""
    c, s = cos.view(-1, *([1] * (v.ndim - 2))), sin.view(-1, *([1] * (v.ndim - 2)))
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    return torch.stack([c * x - s * z, y, s * x + c * z], dim=-1)
