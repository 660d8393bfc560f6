"""Marker inverse kinematics on the skeleton: a torch forward kinematics of the (scaled) model and a batched,
bounded Levenberg-Marquardt solve over all frames at once.

Kinematics (the same as Newton's for the conditioned model, see :mod:`gaitwarp.kernels.conditioning`): body
b has the zero-pose frame (p_b, Q_b) and its joint the world-aligned zero-pose origin j_b; its joint frame
sits at t_p = Q_p^T (j_b - p_p) in the parent body frame and at t_c = Q_b^T (j_b - p_b) in its own, both
scaled per axis by the body scale of the frame they are in (s_p and s_b). With R_b the joint rotation
(ball: Rx(q0) Ry(q1) Rz(q2) about the world-aligned joint frame; revolute: the rotation about its axis),
world rotation and origin of the body frame are::

    W_b = W_p Q_p^T R_b Q_b,    joint_b = P_p + W_p (s_p * t_p),    P_b = joint_b - W_b (s_b * t_c)

and a marker with body-frame position l (reference anatomy, scaled with its body like a muscle anchor) is at
P_b + W_b (s_b * l). At unit scales this is :func:`gaitwarp.sim.reference_motion.body_transforms`.

Unknowns per frame: root position (3) and a rotation vector w with root rotation R0 exp(w) (R0: the pelvis
marker frame of that frame, so w stays small and the parameterisation never meets its singularity), then the
angles of the solved joints (default :data:`LEG_BODIES`: hips 3, knees 1, ankles 3, big toes 1, the little
toes tied to the big ones); the other joints are held at zero. Joint limits are box bounds (projected
steps). The cost is the sum over valid markers of w_k |x_model - x_marker|^2; the Jacobian per frame comes
from forward-mode autograd (``torch.func.vmap(torch.func.jacfwd(...))``), float64 on the CPU, so the result
is deterministic. Frames are independent; after the batched solve, frames whose residual stays well above
the trial's median are solved again warm-started from the previous frame's solution, keeping the better.
"""

from __future__ import annotations

import dataclasses
import time
from typing import TYPE_CHECKING

import numpy as np
import torch

from ..sim.reference_motion import coordinate_layout, matrix_to_rotvec
from ..sim.rotations import matrix_to_quat, quat_to_matrix
from ..sim.spec import JOINT_DOF_COUNT, JointType, MusculoskeletonSpec

if TYPE_CHECKING:
    from .markers import MarkerSet

LEG_BODIES = ("FemurR", "TibiaR", "TalusR", "FootThumbR", "FemurL", "TibiaL", "TalusL", "FootThumbL")
"""Bodies whose joints the IK solves by default (the rest are held at zero)."""

TOE_TIES = {"FootPinkyR": "FootThumbR", "FootPinkyL": "FootThumbL"}
"""Joints that follow another joint's angle (no marker sits on the little toes)."""

SKELETON_SCALE_NAMES = ("global", "FemurL", "FemurR", "TibiaL", "TibiaR", "ArmL", "ArmR", "ForeArmL", "ForeArmR")
"""The skeleton conditions (condition_ranges.csv order): a global scale and one long-axis scale per bone."""

_DTYPE = torch.float64


def body_scale_vectors(spec: MusculoskeletonSpec, scales: dict[str, float] | None) -> np.ndarray:
    """Per-axis scale of each body in its own frame, [B, 3], as the conditioning kernel computes it: the
    ``global`` scale on every body but the head, times a bone's own scale along its long axis (the box's
    longest edge). Missing names mean 1."""
    scales = dict(scales or {})
    unknown = sorted(set(scales) - set(SKELETON_SCALE_NAMES))
    if unknown:
        raise ValueError(f"unknown skeleton scales {unknown}; allowed: {list(SKELETON_SCALE_NAMES)}")
    g = float(scales.get("global", 1.0))
    out = np.ones((spec.body_count, 3))
    for b, name in enumerate(spec.body_name):
        if name != "Head":
            out[b] *= g
        if name in scales:
            out[b, int(np.argmax(spec.body_box_size[b]))] *= float(scales[name])
    return out


# --- torch rotations (vmap / forward-AD safe) ------------------------------------------------------------

def _axis_rot(k: int, a: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(a), torch.sin(a)
    o, z = torch.ones_like(a), torch.zeros_like(a)
    if k == 0:
        rows = [[o, z, z], [z, c, -s], [z, s, c]]
    elif k == 1:
        rows = [[c, z, s], [z, o, z], [-s, z, c]]
    else:
        rows = [[c, -s, z], [s, c, z], [z, z, o]]
    return torch.stack([torch.stack(r, -1) for r in rows], -2)


def euler_xyz_matrix(angles: torch.Tensor) -> torch.Tensor:
    """``Rx(a0) Ry(a1) Rz(a2)`` for angles [..., 3] -> [..., 3, 3] (the ball joint)."""
    return _axis_rot(0, angles[..., 0]) @ _axis_rot(1, angles[..., 1]) @ _axis_rot(2, angles[..., 2])


def _skew(v: torch.Tensor) -> torch.Tensor:
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    o = torch.zeros_like(x)
    return torch.stack([torch.stack([o, -z, y], -1), torch.stack([z, o, -x], -1), torch.stack([-y, x, o], -1)], -2)


def rotvec_matrix(v: torch.Tensor) -> torch.Tensor:
    """Rotation matrices of rotation vectors [..., 3] -> [..., 3, 3] (Rodrigues, Taylor series near 0)."""
    t2 = (v * v).sum(-1)
    small = t2 < 1e-12
    t2s = torch.where(small, torch.ones_like(t2), t2)
    t = torch.sqrt(t2s)
    a = torch.where(small, 1.0 - t2 / 6.0, torch.sin(t) / t)
    b = torch.where(small, 0.5 - t2 / 24.0, (1.0 - torch.cos(t)) / t2s)
    k = _skew(v)
    eye = torch.eye(3, dtype=v.dtype, device=v.device)
    return eye + a[..., None, None] * k + b[..., None, None] * (k @ k)


def _kabsch(local: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """R, p minimising sum |p + R local_k - world_k|^2 (points [N, 3], N >= 3)."""
    cl, cw = local.mean(0), world.mean(0)
    h = (local - cl).T @ (world - cw)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    rot = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return rot, cw - rot @ cl


class SkeletonKinematics:
    """Torch forward kinematics of the skeleton with per-body scales (float64, CPU unless told).

    Args:
        spec: The skeleton.
        scales: Skeleton scales by condition name (``global``, ``FemurL``, ...); 1 where missing.
        device: Torch device of the tensors.
    """

    def __init__(self, spec: MusculoskeletonSpec, scales: dict[str, float] | None = None, *,
                 device: str | torch.device = "cpu"):
        self.spec = spec
        self.device = torch.device(device)
        self.scales = {n: float(v) for n, v in (scales or {}).items()}
        B = spec.body_count
        rest = quat_to_matrix(spec.body_xform[:, 3:])
        q_start, _ = coordinate_layout(spec)
        self.q_start = q_start
        self.coord_count = int(spec.dof_count + 1)
        t_p = np.zeros((B, 3))
        t_c = np.zeros((B, 3))
        parent_rest_t = np.tile(np.eye(3), (B, 1, 1))
        for b in range(B):
            p = int(spec.body_parent[b])
            t_c[b] = rest[b].T @ (spec.joint_position[b] - spec.body_xform[b, :3])
            if p >= 0:
                t_p[b] = rest[p].T @ (spec.joint_position[b] - spec.body_xform[p, :3])
                parent_rest_t[b] = rest[p].T
        scale = body_scale_vectors(spec, self.scales)

        def t(x):
            return torch.as_tensor(np.ascontiguousarray(x), dtype=_DTYPE, device=self.device)

        self.rest_rot = t(rest)
        self.parent_rest_t = t(parent_rest_t)
        self.scale = t(scale)
        parent_scale = np.where(spec.body_parent[:, None] >= 0, scale[np.maximum(spec.body_parent, 0)], 1.0)
        self.offset_parent = t(t_p * parent_scale)
        """Joint origin in the parent body frame, scaled by the parent's scale, [B, 3]."""
        self.offset_child = t(t_c * scale)
        """Joint origin in the body's own frame, scaled by its scale, [B, 3]."""
        self.axis_skew = t(np.stack([_np_skew(a) for a in spec.joint_axis]))

    def chain(self, bodies) -> list[int]:
        """The listed bodies and all their ancestors, in body order (parents first)."""
        out = set()
        for b in bodies:
            b = int(b)
            while b >= 0 and b not in out:
                out.add(b)
                b = int(self.spec.body_parent[b])
        return sorted(out)

    def body_transforms(self, root_pos: torch.Tensor, root_rot: torch.Tensor, angles: torch.Tensor,
                        bodies: list[int] | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """World rotation [..., N, 3, 3] and origin [..., N, 3] of the body frames.

        Args:
            root_pos: Root (pelvis) body origin [m], [..., 3] (= joint_q[..., 0:3]).
            root_rot: Root body rotation, [..., 3, 3].
            angles: The other joint coordinates [rad], [..., C - 7] (= joint_q[..., 7:]).
            bodies: Bodies to compute, closed under parents and in body order (:meth:`chain`); all (N = B)
                if None.
        """
        bodies = list(range(self.spec.body_count)) if bodies is None else bodies
        rots: dict[int, torch.Tensor] = {}
        pos: dict[int, torch.Tensor] = {}
        eye = torch.eye(3, dtype=angles.dtype, device=angles.device)
        for b in bodies:
            p = int(self.spec.body_parent[b])
            if p < 0:
                rots[b], pos[b] = root_rot, root_pos
                continue
            s = int(self.q_start[b]) - 7
            if JointType(self.spec.joint_type[b]) == JointType.BALL:
                rel = euler_xyz_matrix(angles[..., s:s + 3])
            else:
                a, k = angles[..., s], self.axis_skew[b]
                rel = eye + torch.sin(a)[..., None, None] * k + (1.0 - torch.cos(a))[..., None, None] * (k @ k)
            w_p = rots[p]
            w_b = w_p @ (self.parent_rest_t[b] @ rel @ self.rest_rot[b])
            joint = pos[p] + (w_p @ self.offset_parent[b].unsqueeze(-1)).squeeze(-1)
            rots[b] = w_b
            pos[b] = joint - (w_b @ self.offset_child[b].unsqueeze(-1)).squeeze(-1)
        return torch.stack([rots[b] for b in bodies], -3), torch.stack([pos[b] for b in bodies], -2)

    def joint_q_transforms(self, joint_q: np.ndarray | torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """:meth:`body_transforms` from Newton-layout joint coordinates [..., C] (root quaternion x, y, z, w)."""
        q = torch.as_tensor(np.asarray(joint_q), dtype=_DTYPE, device=self.device)
        rot = torch.as_tensor(quat_to_matrix(np.asarray(q[..., 3:7].cpu())), dtype=_DTYPE, device=self.device)
        return self.body_transforms(q[..., 0:3], rot, q[..., 7:])

    def marker_positions(self, joint_q: np.ndarray, marker_set: MarkerSet) -> np.ndarray:
        """World positions [m] of the markers of ``marker_set`` for joint coordinates [..., C], [..., K, 3]."""
        with torch.no_grad():
            rot, pos = self.joint_q_transforms(joint_q)
            body = torch.as_tensor(marker_set.marker_body, dtype=torch.long, device=self.device)
            local = torch.as_tensor(marker_set.marker_local, dtype=_DTYPE, device=self.device) * self.scale[body]
            x = pos[..., body, :] + (rot[..., body, :, :] @ local.unsqueeze(-1)).squeeze(-1)
        return x.cpu().numpy()


def _np_skew(a: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])


@dataclasses.dataclass
class IKResult:
    """Marker IK of a trial. F = frames, K = markers of the marker set, C = joint coordinates (57)."""

    joint_q: np.ndarray
    """Joint coordinates per frame in Newton's layout, [F, C]: root position [m], root quaternion (x, y, z, w),
    joint angles [rad] (unsolved joints 0)."""
    marker_name: list[str]
    """The marker set's names, [K]."""
    marker_residual: np.ndarray
    """Model minus measured marker position [m], NaN where the marker is missing or unused, [F, K, 3]."""
    marker_rms_mm: dict[str, float]
    """RMS distance over the frames where a marker is present, per marker with data [mm]."""
    frame_rms_mm: np.ndarray
    """RMS marker distance per frame over its used markers [mm], [F]."""
    iterations: int
    """Levenberg-Marquardt iterations of the batched solve."""
    resolved_frames: list[int]
    """Frames solved again from the previous frame's solution (and improved by it)."""
    seconds: float
    """Wall time of the solve [s]."""
    scales: dict[str, float]
    """The skeleton scales the model was posed with."""

    @property
    def mean_rms_mm(self) -> float:
        """Mean over markers of :attr:`marker_rms_mm` [mm]."""
        return float(np.mean(list(self.marker_rms_mm.values())))

    @property
    def total_rms_mm(self) -> float:
        """RMS over all used marker samples [mm]."""
        d = np.linalg.norm(self.marker_residual, axis=-1)
        return float(np.sqrt(np.nanmean(d * d)) * 1000.0)


class MarkerIK:
    """Batched marker IK of one skeleton (scaled) and marker set.

    Args:
        spec: The skeleton.
        marker_set: Markers on it (:class:`gaitwarp.gait.markers.MarkerSet`).
        scales: Skeleton scales (by condition name) the model is posed with.
        solve_bodies: Bodies whose joints are unknowns; the others stay at ``fixed_angles`` (zero).
        tied: Body -> body whose joint angles it copies (same joint type).
        axis_weight: Per marker and world axis, a weight multiplying ``marker_weight`` ([K, 3], ones if None):
            e.g. (0, 1, 0) for a point that only has a target height (a foot-sole point on the floor).
        device: Torch device (the CPU by default; float64 throughout).
    """

    def __init__(self, spec: MusculoskeletonSpec, marker_set: MarkerSet, scales: dict[str, float] | None = None, *,
                 solve_bodies: tuple[str, ...] | list[str] = LEG_BODIES, tied: dict[str, str] | None = None,
                 axis_weight: np.ndarray | None = None, device: str | torch.device = "cpu"):
        self.spec = spec
        self.marker_set = marker_set
        self.kin = SkeletonKinematics(spec, scales, device=device)
        self.device = self.kin.device
        tied = dict(TOE_TIES if tied is None else tied)
        C = self.kin.coord_count
        columns: list[tuple[int, int]] = []  # (body, dof) of each unknown angle
        col_of: dict[tuple[int, int], int] = {}
        for name in solve_bodies:
            b = spec.body_index(name)
            jt = JointType(spec.joint_type[b])
            if jt == JointType.FREE:
                raise ValueError(f"{name!r} is the root; its 6 DoF are always solved")
            for k in range(JOINT_DOF_COUNT[jt]):
                col_of[(b, k)] = len(columns)
                columns.append((b, k))
        select = np.zeros((C - 7, len(columns)))
        lower = np.full(6 + len(columns), -np.inf)
        upper = np.full(6 + len(columns), np.inf)
        for (b, k), c in col_of.items():
            select[self.kin.q_start[b] - 7 + k, c] = 1.0
            lower[6 + c], upper[6 + c] = spec.joint_lower[b, k], spec.joint_upper[b, k]
        for name, leader in tied.items():
            b, lb = spec.body_index(name), spec.body_index(leader)
            if spec.joint_type[b] != spec.joint_type[lb]:
                raise ValueError(f"tied joints {name!r} and {leader!r} have different types")
            for k in range(JOINT_DOF_COUNT[JointType(spec.joint_type[b])]):
                if (lb, k) in col_of:
                    select[self.kin.q_start[b] - 7 + k, col_of[(lb, k)]] = 1.0
        self.column_body = [spec.body_name[b] for b, _ in columns]
        """Body of each unknown joint angle."""
        self.select = torch.as_tensor(select, dtype=_DTYPE, device=self.device)
        # Bounds of the unknowns; a tied follower's limits may be tighter than its leader's.
        for name, leader in tied.items():
            b, lb = spec.body_index(name), spec.body_index(leader)
            for k in range(JOINT_DOF_COUNT[JointType(spec.joint_type[b])]):
                if (lb, k) in col_of:
                    c = 6 + col_of[(lb, k)]
                    lower[c] = max(lower[c], spec.joint_lower[b, k])
                    upper[c] = min(upper[c], spec.joint_upper[b, k])
        self.lower = torch.as_tensor(lower, dtype=_DTYPE, device=self.device)
        self.upper = torch.as_tensor(upper, dtype=_DTYPE, device=self.device)
        self.unknown_count = 6 + len(columns)
        body = np.asarray(marker_set.marker_body, dtype=np.int64)
        self._chain = self.kin.chain(body)
        row = {b: i for i, b in enumerate(self._chain)}
        self._body = torch.as_tensor([row[int(b)] for b in body], dtype=torch.long, device=self.device)
        self._local = (torch.as_tensor(np.asarray(marker_set.marker_local), dtype=_DTYPE, device=self.device)
                       * self.kin.scale[torch.as_tensor(body, device=self.device)])
        axis_weight = np.ones((len(body), 3)) if axis_weight is None else np.asarray(axis_weight, dtype=np.float64)
        if axis_weight.shape != (len(body), 3):
            raise ValueError(f"axis_weight has shape {axis_weight.shape}, expected ({len(body)}, 3)")
        self._axis_weight = axis_weight * np.asarray(marker_set.marker_weight, dtype=np.float64)[:, None]
        self._weight = torch.as_tensor(self._axis_weight, dtype=_DTYPE, device=self.device)

    # --- the model -------------------------------------------------------------------------------------
    def _angles(self, x: torch.Tensor) -> torch.Tensor:
        return (self.select @ x[..., 6:].unsqueeze(-1)).squeeze(-1)

    def _markers(self, x: torch.Tensor, rot0: torch.Tensor) -> torch.Tensor:
        rot = rot0 @ rotvec_matrix(x[..., 3:6])
        w, p = self.kin.body_transforms(x[..., 0:3], rot, self._angles(x), self._chain)
        return p[..., self._body, :] + (w[..., self._body, :, :] @ self._local.unsqueeze(-1)).squeeze(-1)

    def _residual(self, x: torch.Tensor, rot0: torch.Tensor, obs: torch.Tensor, sw: torch.Tensor) -> torch.Tensor:
        return ((self._markers(x, rot0) - obs) * sw).reshape(*x.shape[:-1], -1)

    def _jacobian(self, x, rot0, obs, sw):
        return torch.func.vmap(torch.func.jacfwd(self._residual, argnums=0))(x, rot0, obs, sw)

    # --- the solve -------------------------------------------------------------------------------------
    def trial_markers(self, names: list[str], position: np.ndarray) -> np.ndarray:
        """Positions [F, K, 3] of the marker set's markers taken from a trial's columns (NaN if absent)."""
        out = np.full((position.shape[0], len(self.marker_set.marker_name), 3), np.nan)
        index = {n: i for i, n in enumerate(names)}
        for k, name in enumerate(self.marker_set.marker_name):
            if name in index:
                out[:, k] = position[:, index[name]]
        return out

    def initial_root(self, obs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Per frame, the root rotation [F, 3, 3] and position [F, 3] that fit the pelvis markers (Kabsch);
        frames with fewer than 3 pelvis markers copy the nearest frame that has them."""
        F = obs.shape[0]
        pelvis = np.flatnonzero(np.asarray(self.marker_set.marker_body) == 0)
        local = (self._local[torch.as_tensor(pelvis, device=self.device)]).cpu().numpy()
        rot = np.tile(np.eye(3), (F, 1, 1))
        pos = np.tile(self.spec.body_xform[0, :3], (F, 1))
        ok = np.zeros(F, bool)
        for f in range(F):
            valid = np.isfinite(obs[f, pelvis]).all(-1)
            if valid.sum() >= 3:
                rot[f], pos[f] = _kabsch(local[valid], obs[f, pelvis[valid]])
                ok[f] = True
        if ok.any() and not ok.all():
            good = np.flatnonzero(ok)
            nearest = good[np.argmin(np.abs(np.arange(F)[:, None] - good[None]), axis=1)]
            rot, pos = rot[nearest], pos[nearest]
        elif not ok.any():
            # No pelvis: centre on the markers, facing +z.
            centre = np.nanmean(obs, axis=1)
            pos = np.where(np.isfinite(centre), centre, pos)
        return rot, pos

    def _lm(self, x, rot0, obs, sw, max_iterations, tolerance):
        F = x.shape[0]
        lam = torch.full((F,), 1e-3, dtype=_DTYPE, device=self.device)
        r = self._residual(x, rot0, obs, sw)
        cost = (r * r).sum(-1)
        active = torch.ones(F, dtype=torch.bool, device=self.device)
        eye = torch.eye(self.unknown_count, dtype=_DTYPE, device=self.device)
        it = 0
        for it in range(1, max_iterations + 1):
            J = self._jacobian(x, rot0, obs, sw)
            H = J.transpose(-1, -2) @ J
            g = (J.transpose(-1, -2) @ r.unsqueeze(-1)).squeeze(-1)
            diag = torch.diagonal(H, dim1=-2, dim2=-1)
            A = H + lam[:, None, None] * (torch.diag_embed(diag) + 1e-9 * eye)
            step = -torch.linalg.solve(A, g.unsqueeze(-1)).squeeze(-1)
            x_new = torch.maximum(torch.minimum(x + step, self.upper), self.lower)
            r_new = self._residual(x_new, rot0, obs, sw)
            cost_new = (r_new * r_new).sum(-1)
            better = (cost_new < cost) & active
            decrease = torch.where(better, (cost - cost_new) / cost.clamp_min(1e-30), torch.zeros_like(cost))
            moved = torch.linalg.vector_norm(x_new - x, dim=-1)
            x = torch.where(better[:, None], x_new, x)
            r = torch.where(better[:, None], r_new, r)
            cost = torch.where(better, cost_new, cost)
            lam = torch.where(better, (lam / 3.0).clamp_min(1e-9), (lam * 4.0).clamp_max(1e9))
            done = (better & ((decrease < tolerance) | (moved < 1e-9))) | (lam >= 1e9)
            active = active & ~done
            if not bool(active.any()):
                break
        return x, cost, it

    def solve(self, names: list[str], position: np.ndarray, *, max_iterations: int = 100,
              tolerance: float = 1e-10, resolve_factor: float = 4.0, num_threads: int | None = 1) -> IKResult:
        """IK of every frame of a trial.

        Args:
            names: Marker names of the trial's columns, [K_trial].
            position: Marker positions [m], [F, K_trial, 3], NaN where missing.
            max_iterations: Levenberg-Marquardt iterations at most.
            tolerance: Relative cost decrease below which a frame has converged.
            resolve_factor: Frames whose cost per marker exceeds this factor times the trial's median (twice
                the median RMS for 4) are solved again from the previous frame's solution.
            num_threads: Torch intra-op threads during the solve (restored after; None leaves torch's
                setting). The tensors are small (frames x unknowns x 3 x 3), so more threads only add
                synchronisation: on a loaded 2-core machine the 205-frame walk took 27 s with 2 threads and
                0.7 s with 1.
        """
        previous = torch.get_num_threads()
        if num_threads is not None:
            torch.set_num_threads(num_threads)
        try:
            return self._solve(names, position, max_iterations=max_iterations, tolerance=tolerance,
                               resolve_factor=resolve_factor)
        finally:
            torch.set_num_threads(previous)

    def _solve(self, names: list[str], position: np.ndarray, *, max_iterations: int, tolerance: float,
               resolve_factor: float) -> IKResult:
        t0 = time.perf_counter()
        obs_np = self.trial_markers(names, np.asarray(position, dtype=np.float64))
        valid = np.isfinite(obs_np).all(-1)
        F = obs_np.shape[0]
        rot0_np, pos0 = self.initial_root(obs_np)
        obs = torch.as_tensor(np.where(valid[..., None], obs_np, 0.0), dtype=_DTYPE, device=self.device)
        sw = torch.sqrt(torch.as_tensor(valid, dtype=_DTYPE, device=self.device)[..., None] * self._weight)
        rot0 = torch.as_tensor(rot0_np, dtype=_DTYPE, device=self.device)
        x = torch.zeros((F, self.unknown_count), dtype=_DTYPE, device=self.device)
        x[:, 0:3] = torch.as_tensor(pos0, dtype=_DTYPE, device=self.device)
        x = torch.maximum(torch.minimum(x, self.upper), self.lower)
        x, cost, iterations = self._lm(x, rot0, obs, sw, max_iterations, tolerance)

        # Warm start from the previous frame where a frame got stuck well above the trial's typical cost.
        resolved = []
        used = sw.gt(0).any(-1).sum(-1).clamp_min(1).to(_DTYPE)
        per_marker = cost / used
        limit = torch.clamp(resolve_factor * per_marker.median(), min=per_marker.median() + 1e-6)
        for f in range(1, F):
            if per_marker[f] <= limit:
                continue
            # The previous frame's pose, expressed in this frame's root parameterisation.
            prev_rot = rot0[f - 1] @ rotvec_matrix(x[f - 1, 3:6])
            rel = rot0[f].T @ prev_rot
            w = torch.as_tensor(matrix_to_rotvec(rel.cpu().numpy()), dtype=_DTYPE, device=self.device)
            xs = x[f - 1].clone()
            xs[3:6] = w
            xf, cf, _ = self._lm(xs[None], rot0[f:f + 1], obs[f:f + 1], sw[f:f + 1], max_iterations, tolerance)
            if cf[0] < cost[f]:
                x[f], cost[f] = xf[0], cf[0]
                per_marker[f] = cf[0] / used[f]
                resolved.append(f)

        with torch.no_grad():
            model = self._markers(x, rot0).cpu().numpy()
            rot = (rot0 @ rotvec_matrix(x[:, 3:6])).cpu().numpy()
            angles = self._angles(x).cpu().numpy()
        joint_q = np.zeros((F, self.kin.coord_count))
        joint_q[:, 0:3] = x[:, 0:3].cpu().numpy()
        joint_q[:, 3:7] = matrix_to_quat(rot)
        joint_q[:, 7:] = angles
        used_np = valid & (self._axis_weight > 0).any(-1)[None]
        residual = np.where(used_np[..., None], np.where(self._axis_weight[None] > 0, model - obs_np, 0.0), np.nan)
        dist2 = np.sum(residual ** 2, -1)
        rms = {}
        for k, name in enumerate(self.marker_set.marker_name):
            if used_np[:, k].any():
                rms[name] = float(np.sqrt(np.nanmean(dist2[:, k])) * 1000.0)
        with np.errstate(invalid="ignore"):
            frame_rms = np.sqrt(np.nanmean(np.where(used_np, dist2, np.nan), axis=1)) * 1000.0
        return IKResult(joint_q=joint_q, marker_name=list(self.marker_set.marker_name), marker_residual=residual,
                        marker_rms_mm=rms, frame_rms_mm=frame_rms, iterations=iterations, resolved_frames=resolved,
                        seconds=time.perf_counter() - t0, scales=dict(self.kin.scales))
