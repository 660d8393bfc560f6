"""Tests of the model's USD asset (gaitwarp.sim.usd_asset, scripts/convert_model.py, assets/usd/).

Reference: the source XML/CSV in ``<repo>/../shared/model`` read by gaitwarp.sim.source_xml; the asset's
UsdPhysics view is checked with usd-core's own parser/validators and with Newton's ``ModelBuilder.add_usd``.
"""

from __future__ import annotations

import copy
import dataclasses
import math
import os
import re
import shutil
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from gaitwarp.sim.source_xml import ModelFileError, read_source_model
from gaitwarp.sim.spec import ConditionRange, JointType, MusculoskeletonSpec
from gaitwarp.sim.usd_asset import default_asset_path, load_usd_asset, write_usd_asset

import pxr  # noqa: E402,F401
from pxr import Sdf, Usd, UsdGeom, UsdPhysics, Vt  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SOURCE = REPO / ".." / "shared" / "model"
PACKAGED = REPO / "assets" / "usd" / "gaitwarp_model.usda"

_POS_TOL = 1e-9
"""Body and joint frames [m]: the asset stores them as double3."""
_WAYPOINT_TOL = 1e-6
"""Waypoint positions [m]."""
_QUAT_ROUNDING_TOL = 1e-15
"""Body quaternions even in the exact comparison: they are computed from the source's rotation matrices (a
square root and divisions), whose last bit varies between NumPy builds (1 ulp seen, 2.2e-16)."""
_FLOAT32_DEG_TOL = 1e-4
"""UsdPhysics limits are float32 degrees: 92 deg * 2^-24 ~ 6e-6 deg."""
_FLOAT32_TOL = 1e-6
"""Newton's float32 arrays against float64 spec values of order 1 (m, rad, unit quaternions)."""


@pytest.fixture(scope="module")
def source_spec() -> MusculoskeletonSpec:
    return read_source_model(str(SOURCE / "skeleton_v11.xml"), str(SOURCE / "muscle_v6.xml"),
                             str(SOURCE / "condition_ranges.csv"))


@pytest.fixture(scope="module")
def packaged_spec() -> MusculoskeletonSpec:
    return load_usd_asset(str(PACKAGED))


def _quat_sign_aligned(q: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """q with the sign of each row flipped to match ref (q and -q are the same rotation)."""
    sign = np.where(np.sum(q * ref, axis=-1, keepdims=True) < 0.0, -1.0, 1.0)
    return q * sign


def assert_spec_equal(actual: MusculoskeletonSpec, expected: MusculoskeletonSpec, *, exact: bool) -> None:
    """Field-by-field comparison; ``exact=False`` uses the tolerances of the asset's contract."""
    pos_tol = 0.0 if exact else _POS_TOL
    wp_tol = 0.0 if exact else _WAYPOINT_TOL
    for field in dataclasses.fields(MusculoskeletonSpec):
        a, e = getattr(actual, field.name), getattr(expected, field.name)
        if field.name == "body_xform":
            np.testing.assert_allclose(a[:, :3], e[:, :3], rtol=0, atol=pos_tol, err_msg="body position")
            q = a[:, 3:] if exact else _quat_sign_aligned(a[:, 3:], e[:, 3:])
            np.testing.assert_allclose(q, e[:, 3:], rtol=0, atol=_QUAT_ROUNDING_TOL if exact else pos_tol,
                                       err_msg="body quaternion")
        elif field.name == "joint_position":
            np.testing.assert_allclose(a, e, rtol=0, atol=pos_tol, err_msg=field.name)
        elif field.name == "waypoint_position":
            np.testing.assert_allclose(a, e, rtol=0, atol=wp_tol, err_msg=field.name)
        elif isinstance(e, np.ndarray):
            assert a.dtype == e.dtype, field.name
            assert a.shape == e.shape, field.name
            if e.dtype.kind == "f" and not exact:
                np.testing.assert_allclose(a, e, rtol=1e-12, atol=1e-15, err_msg=field.name)
            else:
                np.testing.assert_array_equal(a, e, err_msg=field.name)
        else:
            assert a == e, field.name  # names, bvh names, condition ranges (order, values and groups)


# ---------------------------------------------------------------------------------------------------------------
# (a)-(c) the packaged asset
# ---------------------------------------------------------------------------------------------------------------


def test_packaged_asset_counts(packaged_spec, source_spec):
    assert PACKAGED.is_file()
    assert PACKAGED.stat().st_size < 5 * 1024 * 1024
    s = packaged_spec
    assert (s.body_count, s.dof_count, s.muscle_count, s.waypoint_count) == (23, 56, 304, 1250)
    assert s.total_mass == pytest.approx(72.9, rel=1e-12)
    assert s.total_mass == source_spec.total_mass
    assert len(s.condition_ranges) == len(source_spec.condition_ranges) == 279


def test_packaged_asset_matches_source(packaged_spec, source_spec):
    assert_spec_equal(packaged_spec, source_spec, exact=False)


def test_packaged_asset_is_up_to_date(tmp_path, packaged_spec, source_spec):
    fresh = tmp_path / "fresh.usda"
    write_usd_asset(source_spec, str(fresh))
    fresh_spec = load_usd_asset(str(fresh))
    assert_spec_equal(fresh_spec, packaged_spec, exact=True)
    # The exact view is float64 throughout: the round trip is bit for bit.
    assert_spec_equal(fresh_spec, source_spec, exact=True)
    assert sorted(os.listdir(tmp_path)) == ["fresh.usda"], "temporary file left behind"


def test_default_asset_path(monkeypatch, tmp_path):
    monkeypatch.delenv("GAITWARP_ASSET", raising=False)
    assert Path(default_asset_path()).resolve() == PACKAGED.resolve()
    other = tmp_path / "other.usda"
    shutil.copy(PACKAGED, other)
    monkeypatch.setenv("GAITWARP_ASSET", str(other))
    assert default_asset_path() == str(other)
    assert load_usd_asset().body_count == 23


def test_convert_script(tmp_path):
    out = tmp_path / "model.usda"
    result = subprocess.run([sys.executable, str(REPO / "scripts" / "convert_model.py"), "--out", str(out)],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    line = result.stdout.strip()
    assert "\n" not in line
    for text in ("23 bodies", "56 DoF", "304 muscles", "1250 waypoints", "72.900 kg", "KiB"):
        assert text in line, line
    assert_spec_equal(load_usd_asset(str(out)), load_usd_asset(str(PACKAGED)), exact=True)


def test_general_revolute_axis(tmp_path, source_spec):
    # Axes that are not +X/+Y/+Z rotate the joint frames so that the UsdPhysics axis is X.
    spec = copy.deepcopy(source_spec)
    knee, elbow = spec.body_index("TibiaR"), spec.body_index("ForeArmL")
    spec.joint_axis[knee] = np.array([0.3, 0.0, -0.9]) / np.linalg.norm([0.3, 0.0, -0.9])
    spec.joint_axis[elbow] = np.array([-1.0, 0.0, 0.0])
    path = tmp_path / "axes.usda"
    write_usd_asset(spec, str(path))
    assert_spec_equal(load_usd_asset(str(path)), spec, exact=True)
    stage = Usd.Stage.Open(str(path))
    for body in ("TibiaR", "ForeArmL"):
        joint = UsdPhysics.RevoluteJoint(stage.GetPrimAtPath(f"/Human/Joints/{body}"))
        assert joint.GetAxisAttr().Get() == "X"
    model, builder = _newton_import(path)
    axes = _newton_world_joint_axes(model, builder)
    for i in (knee, elbow):
        np.testing.assert_allclose(axes[spec.body_name[i]], spec.joint_axis[i], atol=_FLOAT32_TOL,
                                   err_msg=spec.body_name[i])


def test_condition_ranges_round_trip(tmp_path, source_spec):
    # Order, groups on non-muscle rows, and an explicit (1, 1) muscle row all survive.
    spec = copy.deepcopy(source_spec)
    rng = np.random.default_rng(0)
    spec.condition_ranges = [spec.condition_ranges[k] for k in rng.permutation(len(spec.condition_ranges))]
    spec.condition_ranges[0] = dataclasses.replace(spec.condition_ranges[0], group="custom group")
    listed = {r.name for r in spec.condition_ranges if r.kind == "muscle_force"}
    unlisted = next(n for n in spec.muscle_name if n not in listed)
    spec.condition_ranges.insert(5, ConditionRange("muscle_force", unlisted, 1.0, 1.0, ""))
    path = tmp_path / "conditions.usda"
    write_usd_asset(spec, str(path))
    assert_spec_equal(load_usd_asset(str(path)), spec, exact=True)


def test_write_rejects_unsupported(tmp_path, source_spec):
    with pytest.raises(ValueError, match=r"\.usda"):
        write_usd_asset(source_spec, str(tmp_path / "model.usdc"))
    spec = copy.deepcopy(source_spec)
    hip = spec.body_index("FemurR")
    spec.joint_upper[hip, 1] = spec.joint_lower[hip, 1]
    with pytest.raises(NotImplementedError, match="FemurR"):
        write_usd_asset(spec, str(tmp_path / "locked.usda"))
    spec = copy.deepcopy(source_spec)
    spec.body_name[3] = "Talus R"
    with pytest.raises(ValueError, match="Talus R"):
        write_usd_asset(spec, str(tmp_path / "name.usda"))
    assert os.listdir(tmp_path) == []


# ---------------------------------------------------------------------------------------------------------------
# (d) usd-core: schemas, UsdPhysics parser, validators
# ---------------------------------------------------------------------------------------------------------------


def test_usd_schemas(packaged_spec):
    spec = packaged_spec
    stage = Usd.Stage.Open(str(PACKAGED))
    assert UsdGeom.GetStageUpAxis(stage) == UsdGeom.Tokens.y
    assert UsdGeom.GetStageMetersPerUnit(stage) == 1.0
    assert UsdPhysics.GetStageKilogramsPerUnit(stage) == 1.0
    assert stage.GetDefaultPrim().GetPath() == "/Human"

    prims = list(stage.Traverse())
    bodies = [p for p in prims if p.HasAPI(UsdPhysics.RigidBodyAPI)]
    assert [p.GetName() for p in bodies] == spec.body_name
    assert all(p.HasAPI(UsdPhysics.MassAPI) for p in bodies)
    assert [str(p.GetPath()) for p in prims if p.HasAPI(UsdPhysics.ArticulationRootAPI)] == ["/Human/Bodies/Pelvis"]
    for i, p in enumerate(bodies):
        mass = UsdPhysics.MassAPI(p)
        assert mass.GetMassAttr().Get() == pytest.approx(spec.body_mass[i], rel=1e-7)
        np.testing.assert_allclose(mass.GetDiagonalInertiaAttr().Get(), np.diag(spec.body_inertia[i]), rtol=1e-7)
        world = UsdGeom.Xformable(p).ComputeLocalToWorldTransform(Usd.TimeCode.Default())
        np.testing.assert_allclose(world.ExtractTranslation(), spec.body_xform[i, :3], atol=1e-12)
    colliders = [p.GetParent().GetName() for p in prims if p.HasAPI(UsdPhysics.CollisionAPI)]
    assert colliders == [n for n, c in zip(spec.body_name, spec.body_contact) if c]
    assert len(colliders) == 6

    for i, name in enumerate(spec.body_name):
        prim = stage.GetPrimAtPath(f"/Human/Joints/{name}")
        jtype = JointType(spec.joint_type[i])
        if jtype == JointType.FREE:
            assert not prim.IsA(UsdPhysics.Joint)  # floating base: no joint to the world
            continue
        joint = UsdPhysics.Joint(prim)
        assert joint.GetBody0Rel().GetTargets() == [f"/Human/Bodies/{spec.body_name[spec.body_parent[i]]}"]
        assert joint.GetBody1Rel().GetTargets() == [f"/Human/Bodies/{name}"]
        if jtype == JointType.REVOLUTE:
            assert prim.GetTypeName() == "PhysicsRevoluteJoint"
            rev = UsdPhysics.RevoluteJoint(prim)
            assert rev.GetLowerLimitAttr().Get() == pytest.approx(math.degrees(spec.joint_lower[i, 0]),
                                                                  abs=_FLOAT32_DEG_TOL)
            assert rev.GetUpperLimitAttr().Get() == pytest.approx(math.degrees(spec.joint_upper[i, 0]),
                                                                  abs=_FLOAT32_DEG_TOL)
        else:
            assert prim.GetTypeName() == "PhysicsJoint"
            for dof in ("transX", "transY", "transZ"):
                limit = UsdPhysics.LimitAPI(prim, dof)
                assert limit.GetLowAttr().Get() > limit.GetHighAttr().Get()  # locked
            for k, dof in enumerate(("rotX", "rotY", "rotZ")):
                limit = UsdPhysics.LimitAPI(prim, dof)
                assert limit.GetLowAttr().Get() == pytest.approx(math.degrees(spec.joint_lower[i, k]),
                                                                 abs=_FLOAT32_DEG_TOL)
                assert limit.GetHighAttr().Get() == pytest.approx(math.degrees(spec.joint_upper[i, k]),
                                                                  abs=_FLOAT32_DEG_TOL)

    muscles = [p for p in prims if p.IsA(UsdGeom.BasisCurves)]
    assert [p.GetName() for p in muscles] == spec.muscle_name
    curves = UsdGeom.BasisCurves(muscles[0])
    assert curves.GetTypeAttr().Get() == UsdGeom.Tokens.linear
    assert list(curves.GetCurveVertexCountsAttr().Get()) == [int(np.diff(spec.muscle_waypoint_start)[0])]


def test_usd_physics_parser():
    # The parser that Newton (and other UsdPhysics consumers) build on.
    stage = Usd.Stage.Open(str(PACKAGED))
    load = getattr(UsdPhysics, "UsdPhysicsLoadStageFromPrimRange", None) or UsdPhysics.LoadUsdPhysicsFromRange
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        parsed = load(stage, ["/"])
    counts = {str(k).split(".")[-1]: len(v[0]) for k, v in parsed.items()}
    assert counts == {"RigidBody": 23, "Articulation": 1, "RevoluteJoint": 8, "D6Joint": 14, "CubeShape": 6}
    _, (art,) = parsed[UsdPhysics.ObjectType.Articulation]
    assert len(art.articulatedBodies) == 23 and len(art.articulatedJoints) == 22
    for desc in parsed[UsdPhysics.ObjectType.D6Joint][1]:
        assert desc.isValid
        limits = {str(l.first).split(".")[-1]: (l.second.lower, l.second.upper) for l in desc.jointLimits}
        assert sorted(limits) == ["RotX", "RotY", "RotZ", "TransX", "TransY", "TransZ"]
        assert all(lo > hi for k, (lo, hi) in limits.items() if k.startswith("Trans"))
        assert all(lo < hi for k, (lo, hi) in limits.items() if k.startswith("Rot"))


def test_usd_validators():
    stage = Usd.Stage.Open(str(PACKAGED))
    from pxr import UsdUtils

    checker_cls = getattr(UsdUtils, "ComplianceChecker", None)
    if checker_cls is not None:  # usd-core < 26: the legacy checker
        checker = checker_cls()
        checker.CheckCompliance(str(PACKAGED))
        assert checker.GetErrors() == []
        for w in checker.GetWarnings():
            print("ComplianceChecker warning:", w)
        return
    from pxr import UsdValidation  # its replacement (usdchecker's framework), incl. usdPhysicsValidators:*

    validators = UsdValidation.ValidationRegistry().GetOrLoadAllValidators()
    assert any(v.GetMetadata().name.startswith("usdPhysicsValidators:") for v in validators)
    issues = UsdValidation.ValidationContext(validators).Validate(stage)
    for issue in issues:
        print("UsdValidation:", issue.GetType(), issue.GetName(), issue.GetMessage())
    errors = [i.GetMessage() for i in issues if i.GetType() == UsdValidation.ValidationErrorType.Error]
    assert errors == []


# ---------------------------------------------------------------------------------------------------------------
# (e) Newton's importer
# ---------------------------------------------------------------------------------------------------------------


def _newton_import(path: Path):
    import newton
    builder = newton.ModelBuilder(up_axis=newton.Axis.Y)
    with warnings.catch_warnings():
        warnings.simplefilter("error", newton.NewtonWarning if hasattr(newton, "NewtonWarning") else UserWarning)
        builder.add_usd(str(path))  # floating=None: a free joint for the unjointed root body
    return builder.finalize(device="cpu"), builder


def _quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    u, w = q[:3], q[3]
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


def _quat_mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    (ax, ay, az, aw), (bx, by, bz, bw) = a, b
    return np.array([aw * bx + ax * bw + ay * bz - az * by, aw * by - ax * bz + ay * bw + az * bx,
                     aw * bz + ax * by - ay * bx + az * bw, aw * bw - ax * bx - ay * by - az * bz])


def _newton_world_joint_axes(model, builder) -> dict[str, np.ndarray]:
    """World axis of each revolute joint at the zero pose: R(parent body) R(joint_X_p) axis."""
    body_q = model.body_q.numpy().astype(np.float64)
    x_p = model.joint_X_p.numpy().astype(np.float64)
    axes = model.joint_axis.numpy().astype(np.float64)
    qd_start = model.joint_qd_start.numpy()
    out = {}
    for j, label in enumerate(builder.joint_label):
        if int(builder.joint_type[j]) == 1:  # newton.JointType.REVOLUTE
            q = _quat_mul(body_q[builder.joint_parent[j], 3:], x_p[j, 3:])
            out[label.rsplit("/", 1)[-1]] = _quat_rotate(q, axes[qd_start[j]])
    return out


@pytest.fixture(scope="module")
def newton_model():
    return _newton_import(PACKAGED)


def test_newton_import_counts(newton_model, packaged_spec):
    import newton

    model, builder = newton_model
    assert model.body_count == 23
    assert model.joint_count == 23
    assert model.joint_dof_count == 56
    assert model.joint_coord_count == 57  # free joint: 7 coordinates (position + quaternion)
    assert model.articulation_count == 1
    assert float(model.body_mass.numpy().astype(np.float64).sum()) == pytest.approx(72.9, rel=1e-6)
    types = [newton.JointType(int(t)) for t in builder.joint_type]
    assert types.count(newton.JointType.FREE) == 1 and types[0] == newton.JointType.FREE
    assert types.count(newton.JointType.D6) == 14
    assert types.count(newton.JointType.REVOLUTE) == 8
    dof_dim = model.joint_dof_dim.numpy()
    qd_start = model.joint_qd_start.numpy()
    axes = model.joint_axis.numpy()
    for j, t in enumerate(types):
        if t == newton.JointType.D6:  # 0 linear + 3 angular DoF about the joint frame's X, Y, Z, in that order
            assert tuple(dof_dim[j]) == (0, 3), builder.joint_label[j]
            np.testing.assert_array_equal(axes[qd_start[j]:qd_start[j] + 3], np.eye(3), err_msg=builder.joint_label[j])
    # No drives: the PD gains stay in gaitwarp:kp (our controller), not Newton's joint targets.
    assert not np.any(model.joint_target_ke.numpy())


def test_newton_import_matches_spec(newton_model, packaged_spec):
    import newton

    model, builder = newton_model
    spec = packaged_spec
    # Newton orders bodies by its own DFS (children by prim path); map by label.
    names = [label.rsplit("/", 1)[-1] for label in builder.body_label]
    assert sorted(names) == sorted(spec.body_name)
    order = np.array([names.index(n) for n in spec.body_name])
    np.testing.assert_allclose(model.body_mass.numpy()[order], spec.body_mass, rtol=1e-7)
    np.testing.assert_allclose(model.body_inertia.numpy()[order], spec.body_inertia, rtol=1e-6, atol=1e-12)
    np.testing.assert_allclose(model.body_com.numpy(), 0.0)
    state = model.state()
    newton.eval_fk(model, model.joint_q, model.joint_qd, state)
    body_q = state.body_q.numpy().astype(np.float64)[order]
    np.testing.assert_allclose(body_q[:, :3], spec.body_xform[:, :3], atol=_FLOAT32_TOL, err_msg="FK position")
    np.testing.assert_allclose(_quat_sign_aligned(body_q[:, 3:], spec.body_xform[:, 3:]), spec.body_xform[:, 3:],
                               atol=_FLOAT32_TOL, err_msg="FK orientation")

    lower, upper = model.joint_limit_lower.numpy(), model.joint_limit_upper.numpy()
    qd_start = model.joint_qd_start.numpy()
    for j, label in enumerate(builder.joint_label):
        if j == 0:
            continue  # the free base joint Newton added (label "joint_1")
        i = spec.body_index(label.rsplit("/", 1)[-1])
        n = 3 if spec.joint_type[i] == JointType.BALL else 1
        s = qd_start[j]
        np.testing.assert_allclose(lower[s:s + n], spec.joint_lower[i, :n], atol=_FLOAT32_TOL, err_msg=label)
        np.testing.assert_allclose(upper[s:s + n], spec.joint_upper[i, :n], atol=_FLOAT32_TOL, err_msg=label)
        assert spec.body_name[spec.body_parent[i]] == names[builder.joint_parent[j]]
    for name, axis in _newton_world_joint_axes(model, builder).items():
        np.testing.assert_allclose(axis, spec.joint_axis[spec.body_index(name)], atol=_FLOAT32_TOL, err_msg=name)

    flags = np.array(builder.shape_flags)
    collide = (flags & int(newton.ShapeFlags.COLLIDE_SHAPES)) != 0
    shape_body = [names[b] for b in builder.shape_body]
    assert sorted(np.array(shape_body)[collide]) == sorted(n for n, c in zip(spec.body_name, spec.body_contact) if c)


# ---------------------------------------------------------------------------------------------------------------
# (f) bad input
# ---------------------------------------------------------------------------------------------------------------


def _edited_copy(tmp_path: Path, edit) -> str:
    path = tmp_path / "edited.usda"
    shutil.copy(PACKAGED, path)
    stage = Usd.Stage.Open(str(path))
    edit(stage)
    stage.Save()
    return str(path)


def test_missing_file(tmp_path):
    path = str(tmp_path / "nope.usda")
    with pytest.raises(ModelFileError, match="nope.usda: file not found"):
        load_usd_asset(path)


def test_malformed_file(tmp_path):
    path = tmp_path / "garbage.usda"
    path.write_text("#usda 1.0\ndef Xform \"Human\" {\n    this is not usd ((\n")
    with pytest.raises(ModelFileError, match=r"garbage\.usda: unreadable or malformed USD"):
        load_usd_asset(str(path))
    path.write_bytes(b"\x00\x01 not a usd file at all")
    with pytest.raises(ModelFileError, match=r"garbage\.usda"):
        load_usd_asset(str(path))


def _attr(stage, prim, name):
    return stage.GetPrimAtPath(prim).GetAttribute(name)


def _retype_kp(stage):
    prim = stage.GetPrimAtPath("/Human/Joints/TibiaR")
    prim.RemoveProperty("gaitwarp:kp")
    prim.CreateAttribute("gaitwarp:kp", Sdf.ValueTypeNames.DoubleArray, custom=True).Set(Vt.DoubleArray([300.0, 0.0]))


_MUSCLE = "/Human/Muscles/L_Gluteus_Maximus"
_BAD_EDITS = {
    "unknown waypoint body": (
        lambda st: _attr(st, _MUSCLE, "gaitwarp:waypointBodies").Set(
            Vt.TokenArray(["Tail"] + list(_attr(st, _MUSCLE, "gaitwarp:waypointBodies").Get())[1:])),
        rf"{_MUSCLE}\.gaitwarp:waypointBodies: unknown body 'Tail'"),
    "waypoint bodies too short": (
        lambda st: _attr(st, _MUSCLE, "gaitwarp:waypointBodies").Set(
            Vt.TokenArray(list(_attr(st, _MUSCLE, "gaitwarp:waypointBodies").Get())[1:])),
        rf"{_MUSCLE}\.gaitwarp:waypointBodies: \d+ entries, but gaitwarp:waypointPositions has"),
    "wrong-length double3": (
        _retype_kp,
        r"/Human/Joints/TibiaR\.gaitwarp:kp: has shape \(2,\), expected 3"),
    "non-finite": (
        lambda st: _attr(st, _MUSCLE, "gaitwarp:f0").Set(float("nan")),
        rf"{_MUSCLE}\.gaitwarp:f0: non-finite"),
    "missing prim": (
        lambda st: st.RemovePrim("/Human/Joints/TibiaL"),
        r"/Human/Joints/TibiaL: prim missing"),
    "missing attribute": (
        lambda st: st.GetPrimAtPath(_MUSCLE).RemoveProperty("gaitwarp:lm"),
        rf"{_MUSCLE}\.gaitwarp:lm: attribute missing"),
    "unlisted body": (
        lambda st: st.DefinePrim("/Human/Bodies/Tail", "Xform"),
        r"/Human/Bodies: children \['Tail'\]"),
    "interchange limit edited alone": (
        lambda st: _attr(st, "/Human/Joints/TibiaR", "physics:upperLimit").Set(90.0),
        r"/Human/Joints/TibiaR\.physics:upperLimit: limit \[deg\]: exact value .* disagree"),
    "unknown condition muscle": (
        lambda st: _attr(st, "/Human/Conditions", "gaitwarp:order").Set(
            Vt.TokenArray(list(_attr(st, "/Human/Conditions", "gaitwarp:order").Get()) + ["muscle_force:L_Tail"])),
        r"/Human/Conditions\.gaitwarp:order: entry 'muscle_force:L_Tail': unknown muscle"),
    "wrong up axis": (
        lambda st: UsdGeom.SetStageUpAxis(st, UsdGeom.Tokens.z),
        r"stage: upAxis 'Z', expected 'Y'"),
}


@pytest.mark.parametrize("case", list(_BAD_EDITS))
def test_bad_asset(tmp_path, case):
    edit, message = _BAD_EDITS[case]
    path = _edited_copy(tmp_path, edit)
    with pytest.raises(ModelFileError) as info:
        load_usd_asset(path)
    text = str(info.value)
    assert text.startswith(f"{path}: "), text
    assert re.search(message, text), text
    assert isinstance(info.value, ValueError)
