"""Animated USD export (gaitwarp.export.usd_animation): recordings of the simulator written as UsdSkel + curves.

Reference: the recorded host arrays (body_q, waypoint_world, activation); usd-core's own UsdSkel evaluation
(UsdSkel.Cache, SkeletonQuery, SkinningQuery) and validators read the written stage back.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from gaitwarp.export import GaitRecorder, GaitRecording, write_gait_usd
from gaitwarp.export.usd_animation import (MUSCLE_COLOR_ACTIVE, MUSCLE_COLOR_REST, MUSCLE_COLOR_UNKNOWN,
                                           anchored_waypoints, joint_paths, local_transforms)
from gaitwarp.sim.builder import build_model
from gaitwarp.sim.rotations import quat_to_matrix
from gaitwarp.sim.simulator import Simulator

from pxr import Gf, Sdf, Usd, UsdGeom, UsdSkel  # noqa: E402

FPS = 30.0
FRAMES = 20
SUBSTEPS = 4
"""Physics substeps per recorded frame."""
SAMPLED = (0, 7, 13, FRAMES - 1)
"""Frames whose UsdSkel evaluation is checked."""

_XFORM_TOL = 1e-5
"""Joint transforms and skinned points [m and rotation-matrix entries]: the animation is float3/quatf, so
float32 rounding (~6e-8 relative) compounds along chains of up to 7 joints to ~2e-6."""
_POINT_TOL = 1e-6
"""Waypoints [m]: one float32 rounding of coordinates below 2 m."""


@pytest.fixture(scope="module")
def recordings(spec):
    """Two agents, 20 frames at 30 fps, from a random pose under random PD targets and muscle excitations."""
    sim = Simulator(build_model(spec, 2, device="cpu", pd_gain_scale=10.0))
    gen = torch.Generator().manual_seed(3)
    q0 = sim.torch("joint_q").clone()
    q0[:, 7:] += 0.2 * torch.randn(q0[:, 7:].shape, generator=gen)  # joint angles away from zero
    sim.reset(joint_q=q0)
    recorders = [GaitRecorder(sim, a, name=f"sim {a}") for a in range(2)]
    body_q = []
    for _ in range(FRAMES):
        body_q.append(sim.torch("body_q").clone().numpy())
        for r in recorders:
            r.capture()
        sim.torch("joint_target_q")[:, 7:] = 0.4 * torch.randn(sim.torch("joint_target_q")[:, 7:].shape,
                                                             generator=gen)
        sim.torch("muscle_excitation")[:] = torch.rand(sim.torch("muscle_excitation").shape, generator=gen)
        for _ in range(SUBSTEPS):
            sim.step()
    assert not sim.diverged_agents().numel()
    recs = [r.recording(FPS) for r in recorders]
    np.testing.assert_array_equal(recs[1].body_q, np.stack(body_q)[:, 1])  # the recorder's host copies
    return recs


def _written(path):
    return Usd.Stage.Open(str(path))


def _row_matrix(p: np.ndarray, q: np.ndarray) -> np.ndarray:
    """USD row-vector 4x4 of a rigid transform: p' = p R^T + t."""
    m = np.eye(4)
    m[:3, :3] = quat_to_matrix(q).T
    m[3, :3] = p
    return m


def _validation_errors(path) -> list[str]:
    """usd-core's validators, as tests/test_asset.py runs them: the legacy ComplianceChecker if this usd-core has
    it, else the UsdValidation registry (its replacement)."""
    from pxr import UsdUtils

    checker_cls = getattr(UsdUtils, "ComplianceChecker", None)
    if checker_cls is not None:
        checker = checker_cls()
        checker.CheckCompliance(str(path))
        for w in checker.GetWarnings():
            print("ComplianceChecker warning:", w)
        return list(checker.GetErrors())
    from pxr import UsdValidation

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert any(v.GetMetadata().name.startswith("usdSkelValidators:") for v in validators)
    issues = UsdValidation.ValidationContext(validators).Validate(_written(path))
    for issue in issues:
        print("UsdValidation:", issue.GetType(), issue.GetName(), issue.GetMessage())
    return [i.GetMessage() for i in issues if i.GetType() == UsdValidation.ValidationErrorType.Error]


def _skel_query(stage, root_path: str):
    cache = UsdSkel.Cache()
    root = UsdSkel.Root(stage.GetPrimAtPath(f"{root_path}/Body"))
    assert root
    cache.Populate(root, Usd.PrimDefaultPredicate)
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(f"{root_path}/Body/Skeleton"))
    query = cache.GetSkelQuery(skel)
    assert query and query.GetAnimQuery()
    (binding,) = cache.ComputeSkelBindings(root, Usd.PrimDefaultPredicate)
    return query, binding


# ---------------------------------------------------------------------------------------------------------------
# One recording
# ---------------------------------------------------------------------------------------------------------------


def test_recording_moves(spec, recordings):
    rec = recordings[0]
    assert rec.frame_count == FRAMES and rec.name == "sim 0"
    assert rec.waypoint_world.shape == (FRAMES, 1250, 3) and rec.activation.shape == (FRAMES, 304)
    # Joints turn by far more than float32 noise between frames, so the comparisons below mean something.
    _, quat = local_transforms(spec, rec.body_q)
    turn = 2.0 * np.arccos(np.clip(np.abs(np.sum(quat[1:] * quat[:-1], -1)), 0.0, 1.0))  # [rad] per frame
    assert turn.max() > 0.05
    assert np.ptp(rec.activation, axis=0).max() > 0.5


def test_stage_metadata_and_layout(tmp_path, spec, recordings):
    path = tmp_path / "walk.usda"
    write_gait_usd(path, spec, recordings[:1])
    assert sorted(os.listdir(tmp_path)) == ["walk.usda"], "temporary file left behind"
    stage = _written(path)
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert stage.GetTimeCodesPerSecond() == FPS and stage.GetFramesPerSecond() == FPS
    assert (stage.GetStartTimeCode(), stage.GetEndTimeCode()) == (0.0, FRAMES - 1)
    assert stage.GetDefaultPrim().GetPath() == "/World"
    assert stage.GetPrimAtPath("/World/Ground").IsA(UsdGeom.Mesh)
    root = "/World/sim_0"  # "sim 0" made a valid identifier
    assert stage.GetPrimAtPath(root).GetAttribute("gaitwarp:frameCount").Get() == FRAMES
    assert stage.GetPrimAtPath(f"{root}/Body").IsA(UsdSkel.Root)
    skel = UsdSkel.Skeleton(stage.GetPrimAtPath(f"{root}/Body/Skeleton"))
    joints = list(skel.GetJointsAttr().Get())
    assert joints == joint_paths(spec)
    assert joints[0] == "Pelvis" and "Pelvis/FemurR" in joints and "Pelvis/FemurR/TibiaR" in joints
    anim = UsdSkel.Animation(stage.GetPrimAtPath(f"{root}/Body/Animation"))
    assert list(anim.GetJointsAttr().Get()) == joints
    assert anim.GetTranslationsAttr().GetNumTimeSamples() == FRAMES
    assert anim.GetRotationsAttr().GetNumTimeSamples() == FRAMES
    assert UsdSkel.BindingAPI(skel.GetPrim()).GetAnimationSourceRel().GetTargets() == [anim.GetPath()]
    meshes = [p for p in stage.Traverse() if p.IsA(UsdGeom.Mesh) and p.HasAPI(UsdSkel.BindingAPI)]
    assert [p.GetName() for p in meshes] == spec.body_name
    curves = [p for p in stage.Traverse() if p.IsA(UsdGeom.BasisCurves)]
    assert len(curves) == spec.muscle_count == 304
    assert [p.GetName() for p in curves] == spec.muscle_name


def test_joint_transforms_match_recording(tmp_path, spec, recordings):
    rec = recordings[0]
    path = tmp_path / "walk.usdc"
    write_gait_usd(path, spec, [rec], offsets=[(0.5, 0.0, -2.0)])
    assert Sdf.Layer.FindOrOpen(str(path)).GetFileFormat().formatId == "usdc"
    stage = _written(path)
    query, _ = _skel_query(stage, "/World/sim_0")
    assert list(query.GetJointOrder()) == joint_paths(spec)
    for f in SAMPLED:
        expected = np.stack([_row_matrix(*np.split(x, [3])) for x in rec.body_q[f]])
        skel_space = np.array(query.ComputeJointSkelTransforms(Usd.TimeCode(f)))
        np.testing.assert_allclose(skel_space, expected, rtol=0, atol=_XFORM_TOL, err_msg=f"frame {f}")
        world = np.array(query.ComputeJointWorldTransforms(UsdGeom.XformCache(Usd.TimeCode(f))))
        expected[:, 3, :3] += (0.5, 0.0, -2.0)  # the recording's offset
        np.testing.assert_allclose(world, expected, rtol=0, atol=_XFORM_TOL, err_msg=f"frame {f} (world)")
    # Rest pose = bind pose = the spec's zero pose.
    bind = np.stack([_row_matrix(*np.split(x, [3])) for x in spec.body_xform])
    rest = np.array(query.ComputeJointSkelTransforms(Usd.TimeCode(0), True))
    np.testing.assert_allclose(rest, bind, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(query.GetJointWorldBindTransforms()), bind, rtol=0, atol=1e-12)


def test_skinned_boxes_follow_bodies(tmp_path, spec, recordings):
    rec = recordings[0]
    path = tmp_path / "walk.usda"
    write_gait_usd(path, spec, [rec])
    stage = _written(path)
    query, binding = _skel_query(stage, "/World/sim_0")
    targets = {t.GetPrim().GetName(): t for t in binding.GetSkinningTargets()}
    assert sorted(targets) == sorted(spec.body_name)
    for f in SAMPLED:
        time = Usd.TimeCode(f)
        skinning = query.ComputeSkinningTransforms(time)
        for b, name in enumerate(spec.body_name):
            target = targets[name]
            assert target.IsRigidlyDeformed(), name
            local = np.array(UsdGeom.Mesh(target.GetPrim()).GetPointsAttr().Get(time), dtype=np.float64)
            # The mesh is the body's box: its points are the 8 corners +-size/2 in the body frame.
            half = rec.body_box_size[b] / 2.0
            corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
            np.testing.assert_allclose(np.unique(local, axis=0), corners, rtol=0, atol=1e-7, err_msg=name)
            if f == 0:  # counter-clockwise triangles (USD's rightHanded default) facing out, flat normals
                tri = local.reshape(-1, 3, 3)
                face_normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
                assert np.all(np.sum(face_normal * tri.mean(axis=1), -1) > 0.0), name
                normals = np.array(UsdGeom.Mesh(target.GetPrim()).GetNormalsAttr().Get()).reshape(-1, 3, 3)
                np.testing.assert_allclose(normals, np.repeat((face_normal / np.linalg.norm(
                    face_normal, axis=-1, keepdims=True))[:, None], 3, axis=1), atol=1e-6, err_msg=name)
            skinned = UsdGeom.Mesh(target.GetPrim()).GetPointsAttr().Get(time)
            assert target.ComputeSkinnedPoints(skinning, skinned, time), name
            expected = local @ quat_to_matrix(rec.body_q[f, b, 3:]).T + rec.body_q[f, b, :3]
            np.testing.assert_allclose(np.array(skinned), expected, rtol=0, atol=_XFORM_TOL, err_msg=f"{name} {f}")
    # Healthy agent: the recorded box sizes are the spec's.
    np.testing.assert_allclose(rec.body_box_size, spec.body_box_size, rtol=1e-6)


def test_muscle_curves_follow_waypoints(tmp_path, spec, recordings):
    rec = recordings[0]
    path = tmp_path / "walk.usda"
    write_gait_usd(path, spec, [rec], muscle_width=0.005, muscle_width_gain=1.0)
    stage = _written(path)
    starts = spec.muscle_waypoint_start
    rest, active = np.array(MUSCLE_COLOR_REST), np.array(MUSCLE_COLOR_ACTIVE)
    for m, name in enumerate(spec.muscle_name):
        curves = UsdGeom.BasisCurves(stage.GetPrimAtPath(f"/World/sim_0/Muscles/{name}"))
        assert curves.GetTypeAttr().Get() == UsdGeom.Tokens.linear
        assert list(curves.GetCurveVertexCountsAttr().Get()) == [starts[m + 1] - starts[m]]
        assert curves.GetPointsAttr().GetNumTimeSamples() == FRAMES
        color = curves.GetDisplayColorPrimvar()
        assert color.GetInterpolation() == UsdGeom.Tokens.constant
        for f in SAMPLED:
            time = Usd.TimeCode(f)
            points = np.array(curves.GetPointsAttr().Get(time))
            np.testing.assert_allclose(points, rec.waypoint_world[f, starts[m]:starts[m + 1]], rtol=0,
                                       atol=_POINT_TOL, err_msg=f"{name} frame {f}")
            a = rec.activation[f, m]
            np.testing.assert_allclose(np.array(color.Get(time))[0], (1 - a) * rest + a * active, atol=1e-6,
                                       err_msg=name)
            assert curves.GetWidthsAttr().Get(time)[0] == pytest.approx(0.005 * (1 + a), rel=1e-6)
            lo, hi = np.array(curves.GetExtentAttr().Get(time))
            assert np.all(points >= lo) and np.all(points <= hi)
    # Colours change with activation: the muscle whose activation varies most goes from bluish to reddish.
    m = int(np.argmax(np.ptp(rec.activation, axis=0)))
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath(f"/World/sim_0/Muscles/{spec.muscle_name[m]}"))
    color = curves.GetDisplayColorPrimvar()
    f_lo, f_hi = int(np.argmin(rec.activation[:, m])), int(np.argmax(rec.activation[:, m]))
    c_lo, c_hi = np.array(color.Get(Usd.TimeCode(f_lo)))[0], np.array(color.Get(Usd.TimeCode(f_hi)))[0]
    assert c_hi[0] - c_lo[0] > 0.4 and c_lo[2] - c_hi[2] > 0.4


def test_usd_validators(tmp_path, spec, recordings):
    for name in ("walk.usda", "walk.usdc"):
        path = tmp_path / name
        write_gait_usd(path, spec, recordings)
        assert _validation_errors(path) == [], name


# ---------------------------------------------------------------------------------------------------------------
# Several recordings side by side; imported gaits
# ---------------------------------------------------------------------------------------------------------------


def test_two_recordings_side_by_side(tmp_path, spec, recordings):
    from gaitwarp.sim.reference_motion import ReferenceMotion

    # The reference walk (an imported trial: joint coordinates at 120 Hz, no muscles recorded) beside agent 1
    # (30 fps): the stage runs at 120 time codes per second, agent 1's frame k at time code 4 k.
    reference = ReferenceMotion.from_bvh(spec)
    trial = GaitRecording.from_joint_q(spec, reference.joint_q[:40], 120.0, "trial")
    path = tmp_path / "both.usda"
    write_gait_usd(path, spec, [trial, recordings[1]], spacing=1.5)
    stage = _written(path)
    assert stage.GetTimeCodesPerSecond() == 120.0
    assert stage.GetEndTimeCode() == max(39.0, (FRAMES - 1) * 4.0)
    for root, rec, step, offset in (("/World/trial", trial, 1, 0.0), ("/World/sim_1", recordings[1], 4, 1.5)):
        assert UsdGeom.Xformable(stage.GetPrimAtPath(root)).GetLocalTransformation().ExtractTranslation() == \
            Gf.Vec3d(offset, 0.0, 0.0)
        query, _ = _skel_query(stage, root)
        for f in (0, 5, rec.frame_count - 1):
            xfc = UsdGeom.XformCache(Usd.TimeCode(f * step))
            world = np.array(query.ComputeJointWorldTransforms(xfc))
            expected = np.stack([_row_matrix(*np.split(x, [3])) for x in rec.body_q[f]])
            expected[:, 3, 0] += offset
            np.testing.assert_allclose(world, expected, rtol=0, atol=_XFORM_TOL, err_msg=f"{root} frame {f}")
    # The trial has no activations: one constant colour; its muscles ride on the bodies (reference anchors).
    name = spec.muscle_name[0]
    curves = UsdGeom.BasisCurves(stage.GetPrimAtPath(f"/World/trial/Muscles/{name}"))
    assert curves.GetDisplayColorPrimvar().GetAttr().GetNumTimeSamples() == 0
    np.testing.assert_allclose(curves.GetDisplayColorAttr().Get()[0], MUSCLE_COLOR_UNKNOWN, atol=1e-7)
    s, e = spec.muscle_waypoint_start[:2]
    np.testing.assert_allclose(np.array(curves.GetPointsAttr().Get(Usd.TimeCode(10))),
                               anchored_waypoints(spec, trial.body_q[10])[s:e], rtol=0, atol=_POINT_TOL)
    # The ground is under both walks.
    lo, hi = np.array(UsdGeom.Mesh(stage.GetPrimAtPath("/World/Ground")).GetExtentAttr().Get())
    for rec, off in ((trial, 0.0), (recordings[1], 1.5)):
        xz = rec.body_q[..., [0, 2]] + (off, 0.0)
        assert np.all(xz >= lo[[0, 2]]) and np.all(xz <= hi[[0, 2]])
    assert lo[1] == hi[1] == 0.0
    assert _validation_errors(path) == []


def test_anchored_waypoints_match_simulator(spec, recordings):
    # A healthy agent's simulated waypoints are the reference anchors carried by the bodies.
    rec = recordings[0]
    np.testing.assert_allclose(anchored_waypoints(spec, rec.body_q), rec.waypoint_world, rtol=0, atol=1e-5)


def test_local_transforms_compose_back(spec, recordings):
    rec = recordings[0]
    pos, quat = local_transforms(spec, rec.body_q)
    world = np.empty_like(rec.body_q)
    for b in range(spec.body_count):  # X_world(b) = X_world(parent) X_local(b)
        p = spec.body_parent[b]
        if p < 0:
            world[:, b] = np.concatenate([pos[:, b], quat[:, b]], -1)
            continue
        rot = quat_to_matrix(world[:, p, 3:])
        world[:, b, :3] = world[:, p, :3] + np.einsum("tij,tj->ti", rot, pos[:, b])
        world[:, b, 3:] = _quat_mul(world[:, p, 3:], quat[:, b])
    np.testing.assert_allclose(world[..., :3], rec.body_q[..., :3], atol=1e-6)
    np.testing.assert_allclose(np.abs(np.sum(world[..., 3:] * rec.body_q[..., 3:], -1)), 1.0, atol=1e-6)


def _quat_mul(a, b):
    ax, ay, az, aw = np.moveaxis(a, -1, 0)
    bx, by, bz, bw = np.moveaxis(b, -1, 0)
    return np.stack([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz], -1)


# ---------------------------------------------------------------------------------------------------------------
# Bad input
# ---------------------------------------------------------------------------------------------------------------


def test_bad_input(tmp_path, spec, recordings):
    rec = recordings[0]
    with pytest.raises(ValueError, match="extension"):
        write_gait_usd(tmp_path / "walk.obj", spec, [rec])
    with pytest.raises(ValueError, match="no recordings"):
        write_gait_usd(tmp_path / "walk.usda", spec, [])
    with pytest.raises(ValueError, match="not unique"):
        write_gait_usd(tmp_path / "walk.usda", spec, [rec, rec])
    with pytest.raises(ValueError, match="offsets"):
        write_gait_usd(tmp_path / "walk.usda", spec, recordings, offsets=np.zeros((3, 3)))
    bad = GaitRecording(body_q=rec.body_q, fps=FPS, name="bad", activation=rec.activation[:, :10])
    with pytest.raises(ValueError, match="activation has shape"):
        write_gait_usd(tmp_path / "walk.usda", spec, [bad])
    with pytest.raises(ValueError, match="fps"):
        write_gait_usd(tmp_path / "walk.usda", spec, [GaitRecording(body_q=rec.body_q, fps=0.0)])
    assert os.listdir(tmp_path) == []
