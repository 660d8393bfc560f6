"""Gaits as animated USD an artist can open: a UsdSkel skeleton with joint animation, the body boxes skinned
rigidly to their joints, each muscle a BasisCurves coloured by its activation, and a ground plane.

A :class:`GaitRecording` holds one walk as host NumPy arrays: world body poses per frame, and optionally the
muscle waypoints and activations. It comes from a simulation (:class:`GaitRecorder` copies one agent per
frame from :class:`~gaitwarp.sim.simulator.Simulator`'s torch views) or from joint coordinates of an imported
or reference gait (:meth:`GaitRecording.from_joint_q`). :func:`write_gait_usd` writes several recordings side
by side into one stage.

Conventions are those of the model asset (:mod:`gaitwarp.sim.usd_asset`): ``upAxis = "Y"``,
``metersPerUnit = 1``, the body and muscle names of the spec as prim names. Time: ``timeCodesPerSecond =
framesPerSecond`` = the highest recording rate (``time_codes_per_second`` overrides it); frame k of a
recording captured at ``fps`` is authored at time code ``k * timeCodesPerSecond / fps`` (0, 1, 2, ... when
the rates agree); ``startTimeCode = 0``, ``endTimeCode`` = the last frame of the longest recording. A
shorter recording holds its last frame.

Layout (R recordings named ``<rec>``, B bodies, M muscles, W_m waypoints of muscle m)::

    /World                                  Xform, defaultPrim
    /World/Ground                           Mesh: a quad at y = 0 under every walk (+ 1 m), grey, double-sided
    /World/<rec>                            Xform: xformOp:translate = the recording's offset
        gaitwarp:fps                double       capture rate [frames/s]
        gaitwarp:frameCount         int          frames in the recording
    /World/<rec>/Body                       SkelRoot
    /World/<rec>/Body/Skeleton              Skeleton + SkelBindingAPI
        joints                      token[B]     body paths along body_parent: "Pelvis", "Pelvis/FemurR", ...
        bindTransforms              matrix4d[B]  zero-pose body frames in skeleton space (= world, no offset)
        restTransforms              matrix4d[B]  zero-pose body frames relative to the parent body
        skel:animationSource        rel          -> /World/<rec>/Body/Animation
    /World/<rec>/Body/Animation             SkelAnimation
        joints                      token[B]     as the skeleton's
        translations                float3[B]    time-sampled: body origin in its parent body's frame [m]
                                                 (the root's in skeleton space)
        rotations                   quatf[B]     time-sampled: body orientation relative to the parent body
                                                 (signs kept continuous in time for interpolation)
        scales                      half3[B]     (1, 1, 1), one default value (the bodies do not scale)
    /World/<rec>/Body/Meshes/<body>         Mesh + SkelBindingAPI: the body's box (trimesh, 12 triangles,
                                            unshared vertices with face normals, subdivisionScheme none),
                                            points in the body frame, skinned rigidly to its joint:
        skel:skeleton               rel          -> /World/<rec>/Body/Skeleton
        skel:joints                 token[1]     the body's joint path
        primvars:skel:jointIndices  int[1]       [0], constant interpolation (rigid)
        primvars:skel:jointWeights  float[1]     [1], constant interpolation
        primvars:skel:geomBindTransform matrix4d the body's bind transform, so a point p of the box lands at
                                                 p * (body's animated skeleton-space transform)
    /World/<rec>/Muscles/<muscle>           BasisCurves (linear, one curve through the muscle's waypoints)
        points                      point3f[W_m] time-sampled waypoint positions [m] (skeleton space)
        extent                      float3[2]    time-sampled, padded by half the width
        widths                      float[1]     constant interpolation [m]; time-sampled as
                                                 muscle_width * (1 + muscle_width_gain * activation)
                                                 when the recording has activations
        primvars:displayColor       color3f[1]   constant interpolation; time-sampled, blue (activation 0)
                                                 to red (1) when the recording has activations

USD matrices act on row vectors (``p' = p M``, the translation in the last row); quaternions are stored
(x, y, z, w) here and ``Gf.Quatf(w, x, y, z)`` in USD, whose memory layout is (x, y, z, w) as well.
The box meshes are the simulator's collision boxes (``spec.body_box_size`` or the recorded, conditioned
sizes), not bone meshes: the project has none.
"""

from __future__ import annotations

import dataclasses
import os
from collections.abc import Sequence

import numpy as np

from ..sim.muscle_layout import compute_anchors
from ..sim.rotations import matrix_to_quat, quat_conj, quat_mul, quat_rotate, quat_to_matrix
from ..sim.spec import MusculoskeletonSpec
from ..sim.usd_asset import export_layer_atomically

WORLD_PATH = "/World"
"""The stage's default prim; recordings and the ground plane live under it."""
GROUND_PATH = WORLD_PATH + "/Ground"

MUSCLE_COLOR_REST = (0.1, 0.25, 1.0)
"""displayColor of a muscle at activation 0 (blue), linear RGB."""
MUSCLE_COLOR_ACTIVE = (1.0, 0.1, 0.05)
"""displayColor of a muscle at activation 1 (red); linear interpolation in between."""
MUSCLE_COLOR_UNKNOWN = (0.75, 0.35, 0.35)
"""displayColor of the muscles of a recording without activations."""
BODY_COLOR = (0.85, 0.8, 0.7)
"""displayColor of the body boxes (bone white)."""
GROUND_COLOR = (0.5, 0.5, 0.5)
"""displayColor of the ground plane."""
GROUND_MARGIN = 1.0
"""Ground plane extends this far [m] beyond every recorded body origin (in x and z)."""

_EXTENSIONS = (".usda", ".usdc", ".usd")


@dataclasses.dataclass
class GaitRecording:
    """One walk as host arrays: T = frames, B = bodies, W = waypoints, M = muscles of the spec it is written with.

    Frame k is at time k / fps [s].
    """

    body_q: np.ndarray
    """World body frames per frame: position [m] and unit quaternion (x, y, z, w), [T, B, 7], float64."""
    fps: float
    """Capture rate [frames/s], > 0."""
    name: str = "gait"
    """Prim name of the recording (made a valid, unique USD identifier by :func:`write_gait_usd`)."""
    waypoint_world: np.ndarray | None = None
    """Muscle waypoints in world [m], [T, W, 3], float64; None: placed on the bodies by the reference anchors
    (:func:`gaitwarp.sim.muscle_layout.compute_anchors`), which is exact for the reference anatomy only."""
    activation: np.ndarray | None = None
    """Muscle activations in [0, 1], [T, M], float64; None: no activation colouring."""
    body_box_size: np.ndarray | None = None
    """Full box edge lengths per body [m], [B, 3], float64 (a conditioned agent's); None: the spec's."""

    @property
    def frame_count(self) -> int:
        """Number of frames T."""
        return int(self.body_q.shape[0])

    @property
    def duration(self) -> float:
        """Time from the first to the last frame [s]."""
        return (self.frame_count - 1) / self.fps

    @classmethod
    def from_joint_q(cls, spec: MusculoskeletonSpec, joint_q: np.ndarray, fps: float, name: str = "gait", *,
                     activation: np.ndarray | None = None) -> GaitRecording:
        """A recording of joint coordinates (an imported trial, a reference cycle) by forward kinematics.

        Args:
            spec: The skeleton (reference anatomy).
            joint_q: Joint coordinates per frame in Newton's ``joint_q`` layout, [T, C]
                (e.g. :attr:`gaitwarp.sim.reference_motion.ReferenceMotion.joint_q`).
            fps: Frame rate [frames/s].
            name: Prim name.
            activation: Optional muscle activations, [T, M].

        Returns:
            The recording; its waypoints are left to the reference anchors (``waypoint_world = None``).
        """
        from ..sim.reference_motion import body_transforms

        joint_q = np.asarray(joint_q, dtype=np.float64)
        if joint_q.ndim != 2:
            raise ValueError(f"joint_q has shape {joint_q.shape}, expected [frames, coords]")
        rot, pos = body_transforms(spec, joint_q)
        body_q = np.concatenate([pos, matrix_to_quat(rot)], axis=-1)
        return cls(body_q=body_q, fps=float(fps), name=name,
                   activation=None if activation is None else np.asarray(activation, dtype=np.float64))

    def validate(self, spec: MusculoskeletonSpec) -> None:
        """Raises ``ValueError`` naming the field if a shape does not fit ``spec`` or a value is not finite."""
        T, B = self.frame_count, spec.body_count
        expected = {"body_q": (T, B, 7), "waypoint_world": (T, spec.waypoint_count, 3),
                    "activation": (T, spec.muscle_count), "body_box_size": (B, 3)}
        if self.body_q.ndim != 3 or T < 1:
            raise ValueError(f"recording {self.name!r}: body_q has shape {self.body_q.shape}, expected "
                             f"[frames >= 1, {B}, 7]")
        for field, shape in expected.items():
            value = getattr(self, field)
            if value is None:
                continue
            if value.shape != shape:
                raise ValueError(f"recording {self.name!r}: {field} has shape {value.shape}, expected {shape} "
                                 f"(frames, bodies {B}, waypoints {spec.waypoint_count}, muscles {spec.muscle_count})")
            if not np.all(np.isfinite(value)):
                raise ValueError(f"recording {self.name!r}: {field} has non-finite values")
        if not (np.isfinite(self.fps) and self.fps > 0.0):
            raise ValueError(f"recording {self.name!r}: fps {self.fps} must be > 0")
        norms = np.linalg.norm(self.body_q[..., 3:], axis=-1)
        if np.any(np.abs(norms - 1.0) > 1e-3):
            raise ValueError(f"recording {self.name!r}: body_q quaternions are not unit (|q| in "
                             f"[{norms.min():.4g}, {norms.max():.4g}])")


class GaitRecorder:
    """Copies one agent's frames from a :class:`~gaitwarp.sim.simulator.Simulator` to the host.

    Each :meth:`capture` is a host copy (a device sync): call it between control steps, not inside a
    captured graph.

    Args:
        sim: The simulator.
        agent: Agent index in [0, agent_count).
        name: Prim name of the recording; ``f"agent{agent}"`` if None.
        muscles: Record waypoints and activations (False: poses only; waypoints then follow the reference
            anchors when written).
        refresh_muscles: Re-evaluate the muscle paths (:meth:`Simulator.eval_muscles`) before copying, so the
            waypoints belong to the current poses: :meth:`Simulator.step` evaluates them at the start of the
            substep, one substep before the poses it leaves. It does not change the dynamics (every step
            re-evaluates them first).
    """

    def __init__(self, sim, agent: int, *, name: str | None = None, muscles: bool = True,
                 refresh_muscles: bool = True):
        A = sim.msm.agent_count
        if not 0 <= agent < A:
            raise ValueError(f"agent {agent} is not in [0, {A - 1}]")
        self.sim = sim
        self.agent = int(agent)
        self.name = f"agent{agent}" if name is None else name
        self.muscles = muscles
        self.refresh_muscles = refresh_muscles
        self._body_q: list[np.ndarray] = []
        self._waypoints: list[np.ndarray] = []
        self._activation: list[np.ndarray] = []
        self._box_size: np.ndarray | None = None

    @property
    def frame_count(self) -> int:
        """Frames captured so far."""
        return len(self._body_q)

    def _host(self, name: str) -> np.ndarray:
        return self.sim.torch(name)[self.agent].detach().to("cpu").numpy().astype(np.float64)

    def capture(self) -> None:
        """Appends the agent's current body poses (and waypoints and activations) as one frame."""
        if self._box_size is None:
            # Box sizes of this agent's (possibly conditioned) shapes: Newton box scale = half extents.
            msm = self.sim.msm
            shapes = self.agent * msm.shape_count + msm.reference.body_shape.numpy()
            self._box_size = 2.0 * msm.model.shape_scale.numpy()[shapes].astype(np.float64)
        self._body_q.append(self._host("body_q"))
        if self.muscles:
            if self.refresh_muscles:
                self.sim.eval_muscles()
            self._waypoints.append(self._host("waypoint_world"))
            self._activation.append(self._host("activation"))

    def clear(self) -> None:
        """Forgets the captured frames."""
        self._body_q.clear()
        self._waypoints.clear()
        self._activation.clear()

    def recording(self, fps: float, name: str | None = None) -> GaitRecording:
        """The frames captured so far as a recording at ``fps`` [frames/s] (copies; capturing may go on)."""
        if not self._body_q:
            raise ValueError("no frames captured yet: call capture() first")
        return GaitRecording(
            body_q=np.stack(self._body_q), fps=float(fps), name=self.name if name is None else name,
            waypoint_world=np.stack(self._waypoints) if self.muscles else None,
            activation=np.stack(self._activation) if self.muscles else None,
            body_box_size=self._box_size.copy(),
        )


# ---------------------------------------------------------------------------------------------------------------
# Geometry helpers (NumPy, batched over leading axes; quaternions x, y, z, w)
# ---------------------------------------------------------------------------------------------------------------


def _row_matrices(pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
    """USD (row-vector) 4x4 matrices of rigid transforms, [..., 4, 4], float64: p' = p R^T + t."""
    out = np.zeros(pos.shape[:-1] + (4, 4))
    out[..., :3, :3] = np.swapaxes(quat_to_matrix(quat), -1, -2)
    out[..., 3, :3] = pos
    out[..., 3, 3] = 1.0
    return out


def local_transforms(spec: MusculoskeletonSpec, body_q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Body frames relative to their parent body (the root's: world), from world frames.

    Args:
        spec: Gives ``body_parent``.
        body_q: World frames, [..., B, 7] (position, quaternion x, y, z, w).

    Returns:
        Translations [..., B, 3] [m] and unit quaternions [..., B, 4] (x, y, z, w).
    """
    pos = body_q[..., :3]
    quat = body_q[..., 3:] / np.linalg.norm(body_q[..., 3:], axis=-1, keepdims=True)
    parent = np.asarray(spec.body_parent)
    has_parent = (parent >= 0)[:, None]
    parent_conj = quat_conj(quat[..., np.maximum(parent, 0), :])
    # X_local = X_parent^-1 X_child: q_p* q_c, and the child origin seen from the parent: q_p* (p_c - p_p).
    local_quat = np.where(has_parent, quat_mul(parent_conj, quat), quat)
    local_pos = np.where(has_parent, quat_rotate(parent_conj, pos - pos[..., np.maximum(parent, 0), :]), pos)
    return local_pos, local_quat


def joint_paths(spec: MusculoskeletonSpec) -> list[str]:
    """UsdSkel joint paths of the bodies: ``"Pelvis"``, ``"Pelvis/FemurR"``, ..., [B]."""
    paths: list[str] = []
    for b, name in enumerate(spec.body_name):
        p = int(spec.body_parent[b])
        if p >= b:
            raise ValueError(f"body {name!r}: parent {p} must come before it (depth-first body order)")
        paths.append(name if p < 0 else f"{paths[p]}/{name}")
    return paths


def anchored_waypoints(spec: MusculoskeletonSpec, body_q: np.ndarray) -> np.ndarray:
    """Waypoints of the reference anatomy carried by the bodies, [..., W, 3] [m] for world frames [..., B, 7].

    The same blend as the simulator's ``eval_waypoints`` with unit body scale: sum_k w_k (R_k l_k + p_k).
    """
    anchors = compute_anchors(spec)
    body = np.maximum(anchors.body, 0)  # unused second anchors have weight 0
    rot = quat_to_matrix(body_q[..., 3:])  # [..., B, 3, 3]
    world = np.einsum("...wkij,wkj->...wki", rot[..., body, :, :], anchors.local) + body_q[..., body, :3]
    return np.einsum("...wki,wk->...wi", world, anchors.weight)


def _box_mesh(size: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A box centred on the body origin: points [36, 3], face vertex indices [36], vertex normals [36, 3].

    trimesh's box (outward, counter-clockwise triangles) with its vertices unshared, so each face is shaded
    flat by its own normals.
    """
    import trimesh

    box = trimesh.creation.box(extents=np.asarray(size, dtype=np.float64))
    points = box.vertices[box.faces].reshape(-1, 3)
    normals = np.repeat(box.face_normals, 3, axis=0)
    return points, np.arange(points.shape[0], dtype=np.int32), normals


def _identifier(name: str) -> str:
    from pxr import Tf

    return Tf.MakeValidIdentifier(name)


# ---------------------------------------------------------------------------------------------------------------
# Writer
# ---------------------------------------------------------------------------------------------------------------


def write_gait_usd(path: str | os.PathLike, spec: MusculoskeletonSpec, recordings: Sequence[GaitRecording], *,
                   offsets: np.ndarray | Sequence | None = None, spacing: float = 1.0,
                   muscle_width: float = 0.004, muscle_width_gain: float = 1.0,
                   time_codes_per_second: float | None = None) -> None:
    """Writes recordings side by side as one animated USD stage, atomically (see the module docstring).

    Args:
        path: Output file: ``.usda`` (text), ``.usdc`` or ``.usd`` (binary crate). Written to a temporary
            file in the same folder, then renamed.
        spec: The model the recordings belong to (bodies, parents, box sizes, muscle names and waypoints).
        recordings: One or more recordings; their names become prim names (made valid identifiers; they must
            then be unique).
        offsets: Translation of each recording [m], [R, 3], or x offsets [R]; default
            ``(i * spacing, 0, 0)`` for recording i.
        spacing: Distance [m] between neighbouring recordings along x when ``offsets`` is None.
        muscle_width: Curve width of an inactive muscle [m].
        muscle_width_gain: Extra width at full activation, as a fraction of ``muscle_width`` (0: constant width).
        time_codes_per_second: Stage time codes per second; default the highest recording fps.

    Raises:
        ValueError: No recordings, a wrong extension, shapes that do not fit ``spec``, duplicate names, or
            offsets of the wrong shape.
    """
    from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel, Vt

    path = os.fspath(path)
    ext = os.path.splitext(path)[1].lower()
    if ext not in _EXTENSIONS:
        raise ValueError(f"{path}: extension {ext!r} is not one of {', '.join(_EXTENSIONS)}")
    recordings = list(recordings)
    if not recordings:
        raise ValueError("no recordings to write")
    for rec in recordings:
        rec.validate(spec)
    names = [_identifier(rec.name) for rec in recordings]
    if len(set(names)) != len(names):
        raise ValueError(f"recording names {[r.name for r in recordings]} are not unique as USD identifiers {names}")
    R = len(recordings)
    if offsets is None:
        offsets = np.stack([np.arange(R) * float(spacing), np.zeros(R), np.zeros(R)], axis=-1)
    offsets = np.asarray(offsets, dtype=np.float64)
    if offsets.shape == (R,):
        offsets = np.stack([offsets, np.zeros(R), np.zeros(R)], axis=-1)
    if offsets.shape != (R, 3):
        raise ValueError(f"offsets has shape {offsets.shape}, expected ({R}, 3) or ({R},)")
    if muscle_width <= 0.0 or muscle_width_gain < 0.0:
        raise ValueError(f"muscle_width {muscle_width} must be > 0 and muscle_width_gain {muscle_width_gain} >= 0")
    tcps = float(time_codes_per_second or max(rec.fps for rec in recordings))
    end_time = max((rec.frame_count - 1) * tcps / rec.fps for rec in recordings)

    stage = Usd.Stage.CreateInMemory()
    layer = stage.GetRootLayer()
    UsdGeom.SetStageUpAxis(stage, UsdGeom.Tokens.y)
    UsdGeom.SetStageMetersPerUnit(stage, 1.0)
    stage.SetTimeCodesPerSecond(tcps)
    stage.SetFramesPerSecond(tcps)
    stage.SetStartTimeCode(0.0)
    stage.SetEndTimeCode(end_time)
    world = UsdGeom.Xform.Define(stage, WORLD_PATH)
    stage.SetDefaultPrim(world.GetPrim())
    stage.SetMetadata("comment", f"gaitwarp gait animation: {', '.join(names)} "
                                 "(layout: gaitwarp/export/usd_animation.py)")

    joints = Vt.TokenArray(joint_paths(spec))
    bind = _row_matrices(spec.body_xform[:, :3], spec.body_xform[:, 3:])
    rest_pos, rest_quat = local_transforms(spec, spec.body_xform)
    rest = _row_matrices(rest_pos, rest_quat)
    starts = np.asarray(spec.muscle_waypoint_start)
    half_width = 0.5 * muscle_width * (1.0 + muscle_width_gain)

    # Ground: under every recorded body origin, with a margin.
    all_pos = np.concatenate([(rec.body_q[..., :3] + off).reshape(-1, 3) for rec, off in zip(recordings, offsets)])
    lo, hi = all_pos.min(axis=0) - GROUND_MARGIN, all_pos.max(axis=0) + GROUND_MARGIN
    ground = UsdGeom.Mesh.Define(stage, GROUND_PATH)
    ground_points = np.array([[lo[0], 0.0, lo[2]], [lo[0], 0.0, hi[2]], [hi[0], 0.0, hi[2]], [hi[0], 0.0, lo[2]]])
    ground.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(ground_points.astype(np.float32)))
    ground.CreateFaceVertexCountsAttr(Vt.IntArray([4]))
    ground.CreateFaceVertexIndicesAttr(Vt.IntArray([0, 1, 2, 3]))  # counter-clockwise seen from +y
    ground.CreateNormalsAttr(Vt.Vec3fArray([Gf.Vec3f(0.0, 1.0, 0.0)] * 4))
    ground.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
    ground.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([ground_points.min(0), ground_points.max(0)])
                                                    .astype(np.float32)))
    ground.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
    ground.CreateDoubleSidedAttr(True)
    ground.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*GROUND_COLOR)]))

    for rec, name, offset in zip(recordings, names, offsets):
        samples: list[tuple[Sdf.Path, np.ndarray, list]] = []  # (attribute, time codes, per-frame Vt values)
        T = rec.frame_count
        times = np.arange(T) * (tcps / rec.fps)
        root_path = f"{WORLD_PATH}/{name}"
        root = UsdGeom.Xform.Define(stage, root_path)
        root.AddTranslateOp(UsdGeom.XformOp.PrecisionDouble).Set(Gf.Vec3d(*offset))
        root.GetPrim().CreateAttribute("gaitwarp:fps", Sdf.ValueTypeNames.Double, custom=True).Set(float(rec.fps))
        root.GetPrim().CreateAttribute("gaitwarp:frameCount", Sdf.ValueTypeNames.Int, custom=True).Set(T)

        # Skeleton and animation.
        UsdSkel.Root.Define(stage, f"{root_path}/Body")
        skel_path = f"{root_path}/Body/Skeleton"
        anim_path = f"{root_path}/Body/Animation"
        skeleton = UsdSkel.Skeleton.Define(stage, skel_path)
        skeleton.CreateJointsAttr(joints)
        skeleton.CreateJointNamesAttr(Vt.TokenArray(spec.body_name))
        skeleton.CreateBindTransformsAttr(Vt.Matrix4dArray.FromNumpy(bind))
        skeleton.CreateRestTransformsAttr(Vt.Matrix4dArray.FromNumpy(rest))
        UsdSkel.BindingAPI.Apply(skeleton.GetPrim()).CreateAnimationSourceRel().SetTargets([Sdf.Path(anim_path)])
        anim = UsdSkel.Animation.Define(stage, anim_path)
        anim.CreateJointsAttr(joints)
        anim.CreateScalesAttr(Vt.Vec3hArray.FromNumpy(np.ones((spec.body_count, 3), np.float16)))
        local_pos, local_quat = local_transforms(spec, rec.body_q)
        if T > 1:
            # q and -q are one rotation; keep neighbouring samples in one hemisphere so interpolation between
            # time samples takes the short way.
            flips = np.cumprod(np.where(np.sum(local_quat[1:] * local_quat[:-1], -1) < 0.0, -1.0, 1.0), axis=0)
            local_quat[1:] *= flips[..., None]
        translations = np.ascontiguousarray(local_pos, dtype=np.float32)
        rotations = np.ascontiguousarray(local_quat, dtype=np.float32)
        samples.append((anim.CreateTranslationsAttr().GetPath(), times,
                        [Vt.Vec3fArray.FromNumpy(translations[t]) for t in range(T)]))
        samples.append((anim.CreateRotationsAttr().GetPath(), times,
                        [Vt.QuatfArray.FromNumpy(rotations[t]) for t in range(T)]))
        box_size = spec.body_box_size if rec.body_box_size is None else rec.body_box_size

        # Bodies: boxes in the body frame, rigidly skinned to their joint (geomBindTransform = bind transform).
        UsdGeom.Scope.Define(stage, f"{root_path}/Body/Meshes")
        for b, body in enumerate(spec.body_name):
            points, indices, normals = _box_mesh(box_size[b])
            mesh = UsdGeom.Mesh.Define(stage, f"{root_path}/Body/Meshes/{body}")
            mesh.CreatePointsAttr(Vt.Vec3fArray.FromNumpy(points.astype(np.float32)))
            mesh.CreateFaceVertexCountsAttr(Vt.IntArray([3] * (len(indices) // 3)))
            mesh.CreateFaceVertexIndicesAttr(Vt.IntArray.FromNumpy(indices))
            mesh.CreateNormalsAttr(Vt.Vec3fArray.FromNumpy(normals.astype(np.float32)))
            mesh.SetNormalsInterpolation(UsdGeom.Tokens.vertex)
            mesh.CreateExtentAttr(Vt.Vec3fArray.FromNumpy(np.stack([points.min(0), points.max(0)]).astype(np.float32)))
            mesh.CreateSubdivisionSchemeAttr(UsdGeom.Tokens.none)
            mesh.CreateDisplayColorAttr(Vt.Vec3fArray([Gf.Vec3f(*BODY_COLOR)]))
            binding = UsdSkel.BindingAPI.Apply(mesh.GetPrim())
            binding.CreateSkeletonRel().SetTargets([Sdf.Path(skel_path)])
            binding.CreateJointsAttr(Vt.TokenArray([joints[b]]))
            binding.CreateJointIndicesPrimvar(constant=True, elementSize=1).Set(Vt.IntArray([0]))
            binding.CreateJointWeightsPrimvar(constant=True, elementSize=1).Set(Vt.FloatArray([1.0]))
            binding.CreateGeomBindTransformAttr(Gf.Matrix4d(*bind[b].ravel().tolist()))

        # Muscles: curves through the waypoints, coloured (and thickened) by activation.
        waypoints = rec.waypoint_world if rec.waypoint_world is not None else anchored_waypoints(spec, rec.body_q)
        waypoints = np.ascontiguousarray(waypoints, dtype=np.float32)  # [T, W, 3]
        if rec.activation is not None:
            a = np.clip(rec.activation, 0.0, 1.0)[..., None]  # [T, M, 1]
            colors = np.ascontiguousarray((1.0 - a) * np.array(MUSCLE_COLOR_REST) + a * np.array(MUSCLE_COLOR_ACTIVE),
                                          dtype=np.float32)
            widths = np.ascontiguousarray(muscle_width * (1.0 + muscle_width_gain * a), dtype=np.float32)
        lo = np.minimum.reduceat(waypoints, starts[:-1], axis=1) - half_width  # [T, M, 3]
        hi = np.maximum.reduceat(waypoints, starts[:-1], axis=1) + half_width
        extents = np.ascontiguousarray(np.stack([lo, hi], axis=2), dtype=np.float32)  # [T, M, 2, 3]
        UsdGeom.Scope.Define(stage, f"{root_path}/Muscles")
        for m, muscle in enumerate(spec.muscle_name):
            s, e = int(starts[m]), int(starts[m + 1])
            curves = UsdGeom.BasisCurves.Define(stage, f"{root_path}/Muscles/{muscle}")
            curves.CreateTypeAttr(UsdGeom.Tokens.linear)
            curves.CreateCurveVertexCountsAttr(Vt.IntArray([e - s]))
            curves.SetWidthsInterpolation(UsdGeom.Tokens.constant)
            color = curves.CreateDisplayColorPrimvar(UsdGeom.Tokens.constant)
            samples.append((curves.CreatePointsAttr().GetPath(), times,
                            [Vt.Vec3fArray.FromNumpy(waypoints[t, s:e]) for t in range(T)]))
            samples.append((curves.CreateExtentAttr().GetPath(), times,
                            [Vt.Vec3fArray.FromNumpy(extents[t, m]) for t in range(T)]))
            if rec.activation is None:
                curves.CreateWidthsAttr(Vt.FloatArray([muscle_width]))
                color.Set(Vt.Vec3fArray([Gf.Vec3f(*MUSCLE_COLOR_UNKNOWN)]))
            else:
                samples.append((curves.CreateWidthsAttr().GetPath(), times,
                                [Vt.FloatArray.FromNumpy(widths[t, m]) for t in range(T)]))
                samples.append((color.GetAttr().GetPath(), times,
                                [Vt.Vec3fArray.FromNumpy(colors[t, m:m + 1]) for t in range(T)]))

        # Time samples straight into the layer in one change block: 3x faster than UsdAttribute.Set per sample
        # (0.15 s against 0.45 s for 300 frames x 304 curves), which resolves the attribute and notifies each time.
        with Sdf.ChangeBlock():
            for attr_path, attr_times, values in samples:
                for t, value in zip(attr_times, values):
                    layer.SetTimeSample(attr_path, float(t), value)

    export_layer_atomically(layer, path)
