"""A Plug-in-Gait lower-body marker set on the skeleton, and its calibration from a static trial.

Marker placement (:func:`plug_in_gait_marker_set`): each marker is attached to one body and placed at the
zero pose from the model's own landmarks (its joint origins, body boxes, and the muscle origins that set the
pelvis's tilt), then stored in that body's frame for the reference anatomy (it scales with its body, like a
muscle anchor). Sides: the model's left is +x, forward +z, up +y; ``lat`` below is +x for L and -x for R, r
the marker radius (marker centres sit one radius off the skin). HJC/KJC/AJC are the hip, knee and ankle joint
origins of the model.

=========  ===========  ============================================================================
marker     body         placement (why)
=========  ===========  ============================================================================
ASI        Pelvis       ASIS: Harrington et al. (2007) inverted on the model: pelvis width PW (inter-ASIS) =
                        (HJC half width - 7.3 mm) / 0.33, depth PD = 0.62 PW (adult ASIS-PSIS depth; the
                        sample subject has 0.61); ASIS = HJC + 0.33 PW + 7.3 mm lateral, 0.30 PW + 10.9 mm
                        up, 0.24 PD + 9.9 mm forward along the Plug-in-Gait pelvis axes, which the zero
                        pose tilts anteriorly (front down) by T = 11.5 deg (``pelvis_zero_pose_tilt``,
                        from the model's muscle origins at the ASIS and PSIS): at the pelvis box's front
                        corners (x = +-PW/2), within 1 mm of the sartorius origin's height
PSI        Pelvis       PSIS: PD behind the ASIS along that frame's sagittal axis, so PD cos T behind and
                        PD sin T above them (the zero pose has Plug-in-Gait pelvic tilt T), +-0.2 PW from
                        the midline (inter-PSIS ~ 0.4 PW)
SACR       Pelvis       midpoint of the PSIS
THI        Femur        thigh wand: 2/3 of the way from HJC to KJC, lateral femur-box face + r (refined)
KNE        Femur        lateral epicondyle: KJC + lat (knee width / 2 + r), knee width = tibia box width
KNM        Femur        medial epicondyle (static only): KJC - lat (knee width / 2 + r)
HFB        Tibia        fibula head: 5.5 cm below KJC, lateral (refined)
TUB        Tibia        tibial tuberosity: 7 cm below KJC on the tibia box front (refined)
SHN        Tibia        shin: half way KJC -> AJC on the tibia box front (refined)
TIB        Tibia        shank wand: 2/3 of the way KJC -> AJC, lateral tibia-box face + r (refined)
ANK        Tibia        lateral malleolus: AJC + lat (ankle width / 2 + r), ankle width = talus box width
MMA        Tibia        medial malleolus (static only): AJC - lat (ankle width / 2 + r)
HEE        Talus        heel: back face of the talus box - r, 2 cm above its sole, mid-width
TOE        Talus        2nd metatarsal head: 60/40 between the big/little toe joints, 1 cm behind them,
                        on the dorsum (2.2 cm above the sole + r): the foot is rigid up to the toe joints
CPG        Talus        calcaneus wand: 3 cm behind the heel, 6 cm above the sole (refined)
PCA        Talus        posterior calcaneus (static only): back face - r, 4.5 cm above the sole (refined)
STL        Talus        sustentaculum tali: medial face + r, 2.5 cm above the sole, 1 cm behind AJC
LCA        Talus        lateral calcaneus: lateral face + r, 2 cm above the sole, 3 cm in front of the heel
P1M        Talus        1st metatarsal base: dorsomedial, 6 cm behind the big toe joint (refined)
D1M        Talus        1st metatarsal head (static only): medial, at the big toe joint (refined)
P5M        Talus        5th metatarsal base: lateral face + r, 7 cm behind the little toe joint (refined)
D5M        Talus        5th metatarsal head: lateral, at the little toe joint (refined)
HLX        FootThumb    hallux: 3 cm in front of the big toe joint, on top of the toe box + r
=========  ===========  ============================================================================

The Plug-in-Gait anatomical markers (ASIS, PSIS, SACR, KNE, KNM, ANK, MMA, HEE, TOE) define the skeleton:
their calibration prior is tight (1 cm). Wand and Oxford-foot markers ("refined") sit wherever the clinician
put them: their prior is loose (10 cm), so the static trial places them.

Calibration (:func:`calibrate_skeleton`) of a static standing trial (median frame):

(a) Joint centres from the markers alone: HJC by Harrington et al. (2007) (J Biomech 40:595-602; pelvis
    frame: origin mid-ASIS, lateral ASIS->ASIS, up = (mid-PSIS -> mid-ASIS) x lateral; offsets x = -0.24 PD
    - 9.9 mm, y = -0.30 PW - 10.9 mm, z = +-(0.33 PW + 7.3 mm)); KJC = mid(KNE, KNM) and AJC = mid(ANK, MMA)
    where the medial markers exist (unlabelled points 6-16 cm medial of a KNE at its height are taken as
    KNM), else the lateral marker moved medially by half the ``PROCESSING`` knee/ankle width + r (Plug-in
    Gait's rule) or by the model's. Segment lengths: femur |HJC - KJC|, tibia |KJC - AJC|, pelvis width
    |LASI - RASI|. Scales: global = subject / model pelvis width; femur and tibia = subject length / (model
    length x global), solved exactly for a long-axis scale. These *measured* scales pose the model for the
    IK. The *condition* scales are clipped to the model's condition ranges: global first, then each bone
    against the clipped global (so the clipped skeleton's bone lengths stay as close as the ranges allow).
    Arms stay 1 (no arm markers).
(b) Marker offsets refined by least squares: IK of the static frame with the anatomical markers only, then
    every marker's offset is moved to its measured position in its body frame, pulled back towards the
    nominal placement by its prior (MAP with sigma_obs = 5 mm); three rounds. This fixes the wand and foot
    markers, which the nominal placement can only guess, and removes the subject's marker placement bias
    from the dynamic IK residuals.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from ..sim.reference_motion import axis_angle_to_matrix
from ..sim.rotations import quat_to_matrix
from ..sim.spec import MusculoskeletonSpec
from .angles import pelvis_zero_pose_tilt
from .c3d_trial import MarkerTrial
from .marker_ik import LEG_BODIES, MarkerIK, SkeletonKinematics, body_scale_vectors

ANATOMICAL_SIGMA = 0.01
"""Calibration prior of an anatomical (Plug-in-Gait landmark) marker's offset [m]."""
FREE_SIGMA = 0.10
"""Calibration prior of a wand / cluster / foot marker's offset [m]."""
OBSERVATION_SIGMA = 0.005
"""Measurement noise of a static marker position (skin, placement) [m]."""
FLOOR_WEIGHT = 10.0
"""IK weight of each foot-sole corner's height target in the static trial (vs 1 for a marker)."""

HARRINGTON = dict(ap_pd=-0.24, ap_c=-0.0099, si_pw=-0.30, si_c=-0.0109, ml_pw=0.33, ml_c=0.0073)
"""Harrington et al. 2007 HJC regression (metres): AP = -0.24 PD - 9.9 mm, SI = -0.30 PW - 10.9 mm,
ML = 0.33 PW + 7.3 mm, from the mid-ASIS in the pelvis frame."""
PELVIS_DEPTH_RATIO = 0.62
"""Model pelvis depth (mid-ASIS to mid-PSIS) / pelvis width used to place the model's PSIS markers."""

MEDIAL_ALIASES = {"KNM": ("KNM", "MKNE", "KNEM", "MFC", "MEPI", "MKN"), "MMA": ("MMA", "MED", "MMAL")}
"""Trial labels accepted for the medial markers (after the side letter)."""


@dataclasses.dataclass
class MarkerSet:
    """Markers on the skeleton. K = markers."""

    marker_name: list[str]
    """Marker names (side letter + Plug-in-Gait / Oxford-foot name), [K]."""
    marker_body: np.ndarray
    """Body each marker is attached to, [K], int32."""
    marker_local: np.ndarray
    """Position in its body's frame for the reference anatomy [m], [K, 3] (multiplied by the body's
    per-axis scale on a scaled skeleton)."""
    marker_anatomical: np.ndarray
    """True for markers on palpated landmarks that define the skeleton (tight calibration prior), [K]."""
    marker_sigma: np.ndarray
    """Calibration prior of the offset [m], [K]."""
    marker_weight: np.ndarray
    """IK weight (1 = full), [K]."""
    marker_note: list[str]
    """Placement rule of each marker, [K]."""

    @property
    def marker_count(self) -> int:
        return len(self.marker_name)

    def index(self, name: str) -> int:
        """Row of a marker; raises ``KeyError`` naming the markers of the set."""
        try:
            return self.marker_name.index(name)
        except ValueError:
            raise KeyError(f"marker set has no marker {name!r}; it has {self.marker_name}") from None

    def replace(self, **changes) -> MarkerSet:
        """A copy with some fields replaced (arrays copied)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(changes)
        return MarkerSet(**{k: (np.array(v) if isinstance(v, np.ndarray) else list(v)) for k, v in fields.items()})

    def world_positions(self, spec: MusculoskeletonSpec) -> np.ndarray:
        """Positions at the reference zero pose in world [m], [K, 3]."""
        rot = quat_to_matrix(spec.body_xform[self.marker_body, 3:])
        return spec.body_xform[self.marker_body, :3] + np.einsum("kij,kj->ki", rot, self.marker_local)


# --- nominal placement -------------------------------------------------------------------------------------

def _box(spec: MusculoskeletonSpec, name: str) -> tuple[np.ndarray, np.ndarray]:
    """Lower and upper corner of a body's box at the zero pose (world; the boxes are near axis-aligned)."""
    b = spec.body_index(name)
    rot = np.abs(quat_to_matrix(spec.body_xform[b, 3:]))
    half = rot @ (spec.body_box_size[b] / 2.0)
    return spec.body_xform[b, :3] - half, spec.body_xform[b, :3] + half


def model_pelvis_geometry(spec: MusculoskeletonSpec) -> dict[str, float]:
    """Pelvis width and depth [m] that make Harrington's regression give the model's hip joint centres."""
    hjc = spec.joint_position[spec.body_index("FemurL")]
    hjc_r = spec.joint_position[spec.body_index("FemurR")]
    half = 0.5 * abs(hjc[0] - hjc_r[0])
    pw = (half - HARRINGTON["ml_c"]) / HARRINGTON["ml_pw"]
    return dict(width=pw, depth=PELVIS_DEPTH_RATIO * pw)


def _nominal(spec: MusculoskeletonSpec, r: float) -> list[tuple[str, str, bool, np.ndarray, str]]:
    """(name, body, anatomical, world position at the zero pose, note) of every marker."""
    out = []
    geo = model_pelvis_geometry(spec)
    pw, pd = geo["width"], geo["depth"]
    h = HARRINGTON
    mid_hjc = 0.5 * (spec.joint_position[spec.body_index("FemurL")] + spec.joint_position[spec.body_index("FemurR")])
    # The regression's offsets are along the Plug-in-Gait pelvis axes: at the zero pose the model's axes turned
    # front-down about the lateral axis by the pelvis's tilt (columns: lateral-left, up, forward).
    axes = axis_angle_to_matrix(np.array([1.0, 0.0, 0.0]), pelvis_zero_pose_tilt(spec))
    # Mid-ASIS from the HJC (inverse of the regression; HJC = mid-ASIS + axes @ offsets).
    mid_asis = mid_hjc - axes @ np.array([0.0, h["si_pw"] * pw + h["si_c"], h["ap_pd"] * pd + h["ap_c"]])
    mid_psis = mid_asis - pd * axes[:, 2]
    psis_half = 0.2 * pw
    for side, lat in (("L", 1.0), ("R", -1.0)):
        x = np.array([lat, 0.0, 0.0])
        hjc = spec.joint_position[spec.body_index(f"Femur{side}")]
        kjc = spec.joint_position[spec.body_index(f"Tibia{side}")]
        ajc = spec.joint_position[spec.body_index(f"Talus{side}")]
        thumb = spec.joint_position[spec.body_index(f"FootThumb{side}")]
        pinky = spec.joint_position[spec.body_index(f"FootPinky{side}")]
        f_lo, f_hi = _box(spec, f"Femur{side}")
        t_lo, t_hi = _box(spec, f"Tibia{side}")
        a_lo, a_hi = _box(spec, f"Talus{side}")
        h_lo, h_hi = _box(spec, f"FootThumb{side}")
        knee_half = 0.5 * spec.body_box_size[spec.body_index(f"Tibia{side}")][0]
        ankle_half = 0.5 * spec.body_box_size[spec.body_index(f"Talus{side}")][0]
        femur_lat = f_hi[0] if lat > 0 else -f_lo[0]  # |x| of the lateral femur face
        tibia_lat = t_hi[0] if lat > 0 else -t_lo[0]
        talus_lat = a_hi[0] if lat > 0 else -a_lo[0]
        talus_med = a_lo[0] if lat > 0 else -a_hi[0]
        sole, back = a_lo[1], a_lo[2]
        talus_mid = 0.5 * (a_lo[0] + a_hi[0])

        def at(px, py, pz):
            return np.array([px, py, pz], dtype=np.float64)

        out += [
            (f"{side}ASI", "Pelvis", True, mid_asis + x * pw / 2, "Harrington inverse, front corner"),
            (f"{side}PSI", "Pelvis", True, mid_psis + x * psis_half,
             "PD behind ASIS along the tilted pelvis axis, 0.2 PW lateral"),
            (f"{side}THI", f"Femur{side}", False, at(lat * (femur_lat + r), *(kjc + (hjc - kjc) / 3.0)[1:]),
             "lateral thigh, lower third"),
            (f"{side}KNE", f"Femur{side}", True, kjc + x * (knee_half + r), "lateral epicondyle"),
            (f"{side}KNM", f"Femur{side}", True, kjc - x * (knee_half + r), "medial epicondyle"),
            (f"{side}HFB", f"Tibia{side}", False, at(lat * (tibia_lat - 0.005 + r), kjc[1] - 0.055, kjc[2] - 0.015),
             "fibula head"),
            (f"{side}TUB", f"Tibia{side}", False, at(kjc[0] - lat * 0.01, kjc[1] - 0.07, t_hi[2] + r),
             "tibial tuberosity"),
            (f"{side}SHN", f"Tibia{side}", False, at(*((kjc + ajc) / 2.0)[:2], t_hi[2] + r), "shin, mid tibia"),
            (f"{side}TIB", f"Tibia{side}", False,
             at(lat * (tibia_lat + r), *(kjc + (ajc - kjc) * 2.0 / 3.0)[1:]), "lateral shank, lower third"),
            (f"{side}ANK", f"Tibia{side}", True, ajc + x * (ankle_half + r), "lateral malleolus"),
            (f"{side}MMA", f"Tibia{side}", True, ajc - x * (ankle_half + r), "medial malleolus"),
            (f"{side}HEE", f"Talus{side}", True, at(talus_mid, sole + 0.02, back - r), "heel, back of the talus box"),
            (f"{side}TOE", f"Talus{side}", True,
             at(0.6 * thumb[0] + 0.4 * pinky[0], sole + 0.022 + r, 0.5 * (thumb[2] + pinky[2]) - 0.01),
             "2nd metatarsal head, dorsum"),
            (f"{side}CPG", f"Talus{side}", False, at(talus_mid, sole + 0.06, back - 0.03), "calcaneus wand"),
            (f"{side}PCA", f"Talus{side}", False, at(talus_mid, sole + 0.045, back - r), "posterior calcaneus"),
            (f"{side}STL", f"Talus{side}", False, at(lat * (talus_med - r), sole + 0.025, ajc[2] - 0.01),
             "sustentaculum tali, medial"),
            (f"{side}LCA", f"Talus{side}", False, at(lat * (talus_lat + r), sole + 0.02, back + 0.03),
             "lateral calcaneus"),
            (f"{side}P1M", f"Talus{side}", False, at(thumb[0] - lat * 0.01, sole + 0.045, thumb[2] - 0.06),
             "1st metatarsal base, dorsomedial"),
            (f"{side}D1M", f"Talus{side}", False, at(thumb[0] - lat * (0.02 + r), sole + 0.02, thumb[2]),
             "1st metatarsal head, medial"),
            (f"{side}P5M", f"Talus{side}", False, at(lat * (talus_lat + r), sole + 0.02, pinky[2] - 0.07),
             "5th metatarsal base, lateral"),
            (f"{side}D5M", f"Talus{side}", False, at(pinky[0] + lat * (0.02 + r), sole + 0.02, pinky[2]),
             "5th metatarsal head, lateral"),
            (f"{side}HLX", f"FootThumb{side}", False, at(thumb[0], h_hi[1] + r, thumb[2] + 0.03), "hallux"),
        ]
    out.append(("SACR", "Pelvis", True, mid_psis, "mid PSIS"))
    return out


def plug_in_gait_marker_set(spec: MusculoskeletonSpec, *, marker_radius: float = 0.007) -> MarkerSet:
    """The nominal marker set on ``spec`` (see the module docstring's table).

    Args:
        spec: The skeleton.
        marker_radius: Marker radius [m] (14 mm markers by default; the trial's ``MarkerDiameter`` / 2 when
            calibrating).
    """
    if not 0.0 <= marker_radius < 0.05:
        raise ValueError(f"marker_radius must be in [0, 0.05) m, got {marker_radius}")
    rows = _nominal(spec, marker_radius)
    names, bodies, local, anat, notes = [], [], [], [], []
    for name, body, anatomical, world, note in rows:
        b = spec.body_index(body)
        rot = quat_to_matrix(spec.body_xform[b, 3:])
        names.append(name)
        bodies.append(b)
        local.append(rot.T @ (world - spec.body_xform[b, :3]))
        anat.append(anatomical)
        notes.append(note)
    anat = np.array(anat, bool)
    return MarkerSet(marker_name=names, marker_body=np.array(bodies, np.int32), marker_local=np.array(local),
                     marker_anatomical=anat, marker_sigma=np.where(anat, ANATOMICAL_SIGMA, FREE_SIGMA),
                     marker_weight=np.ones(len(names)), marker_note=notes)


# --- calibration -------------------------------------------------------------------------------------------

@dataclasses.dataclass
class SkeletonCalibration:
    """Result of :func:`calibrate_skeleton` on a static trial."""

    scales: dict[str, float]
    """Skeleton condition scales clipped to the model's ranges (all 9 names; arms 1)."""
    scales_measured: dict[str, float]
    """Scales that fit the subject's marker geometry (the IK poses this skeleton)."""
    clipped: dict[str, tuple[float, float]]
    """Scales the ranges clipped: name -> (value needed, clipped value). A bone's needed value is taken
    against the *clipped* global scale (e.g. FemurL 1.12 with global 1.0), so it differs from
    ``scales_measured`` (1.05 against the measured global 1.07)."""
    segment_length: dict[str, float]
    """Subject lengths from the static markers [m]: ``FemurL/R`` (HJC-KJC), ``TibiaL/R`` (KJC-AJC),
    ``pelvis_width`` (ASIS-ASIS), ``pelvis_depth`` (mid-ASIS to mid-PSIS), ``hip_width`` (HJC-HJC)."""
    model_segment_length: dict[str, float]
    """The same lengths of the reference model [m]."""
    joint_centres: dict[str, np.ndarray]
    """Static joint centres from the markers [m] (world): ``LHJC``, ``RHJC``, ``LKJC``, ... ``RAJC``."""
    joint_centre_source: dict[str, str]
    """How each knee / ankle centre was found (``medial marker``, ``PROCESSING width``, ``model width``)."""
    marker_set: MarkerSet
    """The marker set with refined offsets."""
    nominal_marker_set: MarkerSet
    """The marker set before refinement."""
    static_joint_q: np.ndarray
    """The calibrated standing pose (IK of the static median frame), [C]."""
    static_rms_mm: dict[str, float]
    """Static residual per marker after refinement [mm]."""
    static_rms_nominal_mm: dict[str, float]
    """Static residual per marker with the nominal offsets (anatomical-marker IK) [mm]."""
    offset_change_mm: dict[str, float]
    """How far refinement moved each marker from its nominal placement [mm]."""
    relabelled: dict[str, str]
    """Trial labels taken as model markers: trial label -> marker name (e.g. ``*42`` -> ``RKNM``)."""

    @property
    def length_ratio(self) -> float:
        """Measured skeleton length ratio L = global x mean(femur, tibia scales), as ReferenceMotion uses it."""
        return _length_ratio(self.scales_measured)

    @property
    def length_ratio_clipped(self) -> float:
        """L of the clipped (condition) scales."""
        return _length_ratio(self.scales)

    def summary(self) -> str:
        """A readable digest of the calibration."""
        lines = ["segment lengths [m] subject / model:"]
        for k, v in self.segment_length.items():
            lines.append(f"  {k:<13s} {v:.4f} / {self.model_segment_length.get(k, float('nan')):.4f}")
        lines.append("scales measured -> condition:")
        for k in self.scales:
            flag = "  (clipped)" if k in self.clipped else ""
            lines.append(f"  {k:<9s} {self.scales_measured.get(k, 1.0):.4f} -> {self.scales[k]:.4f}{flag}")
        lines.append("static residual [mm] nominal -> refined, offset change [mm]:")
        for k, v in self.static_rms_mm.items():
            lines.append(f"  {k:<5s} {self.static_rms_nominal_mm.get(k, float('nan')):6.1f} -> {v:5.1f}"
                         f"   moved {self.offset_change_mm.get(k, 0.0):5.1f}")
        return "\n".join(lines)


def _length_ratio(scales: dict[str, float]) -> float:
    legs = [scales.get(n, 1.0) for n in ("FemurL", "FemurR", "TibiaL", "TibiaR")]
    return float(scales.get("global", 1.0) * np.mean(legs))


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def pelvis_frame(lasi, rasi, lpsi, rpsi) -> tuple[np.ndarray, np.ndarray]:
    """Origin (mid-ASIS) and axes (columns: lateral-left, up, forward) of the marker pelvis frame."""
    origin = 0.5 * (lasi + rasi)
    lateral = _unit(lasi - rasi)
    back = 0.5 * (lpsi + rpsi)
    up = _unit(np.cross(origin - back, lateral))
    forward = np.cross(lateral, up)
    return origin, np.stack([lateral, up, forward], -1)


def harrington_hjc(lasi, rasi, lpsi, rpsi) -> dict[str, np.ndarray]:
    """Hip joint centres ``LHJC``, ``RHJC`` [m] by Harrington et al. 2007 from the four pelvis markers."""
    origin, axes = pelvis_frame(lasi, rasi, lpsi, rpsi)
    pw = float(np.linalg.norm(lasi - rasi))
    pd = float(np.linalg.norm(origin - 0.5 * (lpsi + rpsi)))
    h = HARRINGTON
    out = {}
    for side, lat in (("L", 1.0), ("R", -1.0)):
        local = np.array([lat * (h["ml_pw"] * pw + h["ml_c"]), h["si_pw"] * pw + h["si_c"],
                          h["ap_pd"] * pd + h["ap_c"]])
        out[f"{side}HJC"] = origin + axes @ local
    return out


def _bone_scale(spec: MusculoskeletonSpec, body: str, child: str, length: float, global_scale: float) -> float:
    """Long-axis scale s of ``body`` making |joint(child) - joint(body)| = length at the given global scale."""
    b, c = spec.body_index(body), spec.body_index(child)
    rot = quat_to_matrix(spec.body_xform[b, 3:])
    v = rot.T @ (spec.joint_position[c] - spec.joint_position[b])
    k = int(np.argmax(spec.body_box_size[b]))
    rest = float(v @ v - v[k] ** 2)
    s2 = ((length / global_scale) ** 2 - rest) / (v[k] ** 2)
    return float(np.sqrt(max(s2, 1e-6)))


def _scale_ranges(spec: MusculoskeletonSpec) -> dict[str, tuple[float, float]]:
    return {r.name: (r.lower, r.upper) for r in spec.condition_ranges if r.kind == "skeleton"}


def _static_frame(trial: MarkerTrial) -> np.ndarray:
    """Per marker, the median position over its valid frames [m], [K, 3] (NaN if never valid)."""
    out = np.full((trial.marker_count, 3), np.nan)
    for k in range(trial.marker_count):
        x = trial.position[:, k]
        ok = np.isfinite(x).all(-1)
        if ok.any():
            out[k] = np.median(x[ok], axis=0)
    return out


def _relabel(trial: MarkerTrial, frame: np.ndarray, marker_set: MarkerSet) -> tuple[list[str], dict[str, str]]:
    """Trial names mapped onto the marker set: medial aliases, and unlabelled medial knee markers."""
    names = list(trial.marker_name)
    relabelled = {}
    wanted = set(marker_set.marker_name)
    for i, n in enumerate(names):
        if n in wanted:
            continue
        for model, aliases in MEDIAL_ALIASES.items():
            for side in "LR":
                if n in (side + a for a in aliases) and f"{side}{model}" in wanted and f"{side}{model}" not in names:
                    relabelled[n] = f"{side}{model}"
                    names[i] = f"{side}{model}"
    # Unlabelled points next to a knee: the medial epicondyle markers (6-16 cm medial, within 6 cm height).
    for side, lat in (("L", 1.0), ("R", -1.0)):
        target, lateral = f"{side}KNM", f"{side}KNE"
        if target in names or target not in wanted or lateral not in names:
            continue
        kne = frame[names.index(lateral)]
        best, best_d = None, np.inf
        for i, n in enumerate(names):
            if n in wanted or not np.all(np.isfinite(frame[i])):
                continue
            d = frame[i] - kne
            medial = -lat * d[0]
            if 0.06 <= np.linalg.norm(d) <= 0.16 and medial > 0.05 and abs(d[1]) < 0.06 and np.linalg.norm(d) < best_d:
                best, best_d = i, np.linalg.norm(d)
        if best is not None:
            relabelled[names[best]] = target
            names[best] = target
    return names, relabelled


def sole_points(spec: MusculoskeletonSpec, body: str) -> np.ndarray:
    """The 4 lowest box corners of a body at the zero pose, in its body frame [m], [4, 3]."""
    b = spec.body_index(body)
    rot = quat_to_matrix(spec.body_xform[b, 3:])
    signs = np.array([[sx, sy, sz] for sz in (-1, 1) for sy in (-1, 1) for sx in (-1, 1)], dtype=np.float64)
    local = signs * (spec.body_box_size[b] / 2.0)
    height = (local @ rot.T)[:, 1]
    return local[np.argsort(height, kind="stable")[:4]]


def calibrate_skeleton(static: MarkerTrial, spec: MusculoskeletonSpec, *, marker_set: MarkerSet | None = None,
                       refine: bool = True, rounds: int = 3, flat_feet: bool = True,
                       floor_height: float = 0.0) -> SkeletonCalibration:
    """Skeleton scales and marker offsets from a static standing trial (see the module docstring).

    Args:
        static: The static trial (:func:`gaitwarp.gait.c3d_trial.read_c3d`).
        spec: The skeleton.
        marker_set: Nominal markers; :func:`plug_in_gait_marker_set` with the trial's marker radius if None.
        refine: Refine the marker offsets (b); False keeps the nominal ones.
        rounds: Rounds of IK + offset update.
        flat_feet: The subject stands with the feet flat on the floor: the static IK also puts the 4 sole
            corners of each talus box at ``floor_height`` (height targets of weight :data:`FLOOR_WEIGHT`), so
            the refined heel / toe markers encode "foot flat" rather than the nominal marker heights.
        floor_height: Height of the lab floor in the trial [m].

    Raises:
        ValueError: if the trial lacks the markers the scales need (LASI, RASI, LPSI, RPSI, L/RKNE, L/RANK), or
            the measured geometry is implausible (scales outside [0.5, 2]: wrong units or labels).
    """
    diameter = static.parameters.get("MarkerDiameter")
    radius = 0.5 * float(diameter) * 1e-3 if isinstance(diameter, float) and 0.0 < diameter < 60.0 else 0.007
    nominal = marker_set if marker_set is not None else plug_in_gait_marker_set(spec, marker_radius=radius)
    frame = _static_frame(static)
    names, relabelled = _relabel(static, frame, nominal)
    need = ["LASI", "RASI", "LPSI", "RPSI", "LKNE", "RKNE", "LANK", "RANK"]
    missing = [n for n in need if n not in names or not np.all(np.isfinite(frame[names.index(n)]))]
    if missing:
        raise ValueError(f"{static.path or 'static trial'}: calibration needs the markers {need}; missing {missing}")

    def m(n):
        return frame[names.index(n)] if n in names and np.all(np.isfinite(frame[names.index(n)])) else None

    centres = harrington_hjc(m("LASI"), m("RASI"), m("LPSI"), m("RPSI"))
    _, axes = pelvis_frame(m("LASI"), m("RASI"), m("LPSI"), m("RPSI"))
    source = {}
    for side, lat in (("L", 1.0), ("R", -1.0)):
        lateral_dir = lat * axes[:, 0]
        for centre, outer, inner, width_key, body in (("KJC", "KNE", "KNM", "KneeWidth", f"Tibia{side}"),
                                                      ("AJC", "ANK", "MMA", "AnkleWidth", f"Talus{side}")):
            if m(side + inner) is not None:
                centres[side + centre] = 0.5 * (m(side + outer) + m(side + inner))
                source[side + centre] = "medial marker"
                continue
            width = static.parameters.get(side + width_key)
            if isinstance(width, float) and width > 0.0:
                half, source[side + centre] = 0.5e-3 * width, "PROCESSING width"
            else:
                half, source[side + centre] = 0.5 * spec.body_box_size[spec.body_index(body)][0], "model width"
            centres[side + centre] = m(side + outer) - lateral_dir * (half + radius)

    lengths = {
        "FemurL": float(np.linalg.norm(centres["LHJC"] - centres["LKJC"])),
        "FemurR": float(np.linalg.norm(centres["RHJC"] - centres["RKJC"])),
        "TibiaL": float(np.linalg.norm(centres["LKJC"] - centres["LAJC"])),
        "TibiaR": float(np.linalg.norm(centres["RKJC"] - centres["RAJC"])),
        "pelvis_width": float(np.linalg.norm(m("LASI") - m("RASI"))),
        "pelvis_depth": float(np.linalg.norm(0.5 * (m("LASI") + m("RASI")) - 0.5 * (m("LPSI") + m("RPSI")))),
        "hip_width": float(np.linalg.norm(centres["LHJC"] - centres["RHJC"])),
    }
    jp = spec.joint_position
    nominal_world = nominal.world_positions(spec)
    geo = model_pelvis_geometry(spec)
    model_lengths = {
        "FemurL": float(np.linalg.norm(jp[spec.body_index("FemurL")] - jp[spec.body_index("TibiaL")])),
        "FemurR": float(np.linalg.norm(jp[spec.body_index("FemurR")] - jp[spec.body_index("TibiaR")])),
        "TibiaL": float(np.linalg.norm(jp[spec.body_index("TibiaL")] - jp[spec.body_index("TalusL")])),
        "TibiaR": float(np.linalg.norm(jp[spec.body_index("TibiaR")] - jp[spec.body_index("TalusR")])),
        "pelvis_width": float(np.linalg.norm(nominal_world[nominal.index("LASI")]
                                             - nominal_world[nominal.index("RASI")])),
        "pelvis_depth": geo["depth"],
        "hip_width": float(np.linalg.norm(jp[spec.body_index("FemurL")] - jp[spec.body_index("FemurR")])),
    }
    children = {"FemurL": "TibiaL", "FemurR": "TibiaR", "TibiaL": "TalusL", "TibiaR": "TalusR"}

    def bone_scales(g):
        return {b: _bone_scale(spec, b, c, lengths[b], g) for b, c in children.items()}

    g = lengths["pelvis_width"] / model_lengths["pelvis_width"]
    measured = {"global": g, **bone_scales(g)}
    bad = {k: v for k, v in measured.items() if not 0.5 <= v <= 2.0}
    if bad:
        raise ValueError(f"{static.path or 'static trial'}: implausible skeleton scales {bad} (lengths {lengths}); "
                         f"check the units and marker labels")
    ranges = _scale_ranges(spec)
    lo, hi = ranges.get("global", (0.0, np.inf))
    g_c = float(np.clip(g, lo, hi))
    clipped_scales = {"global": g_c}
    for b, s in bone_scales(g_c).items():
        lo, hi = ranges.get(b, (0.0, np.inf))
        clipped_scales[b] = float(np.clip(s, lo, hi))
    scales = {name: clipped_scales.get(name, 1.0) for name in ranges}
    for name in ranges:
        measured.setdefault(name, 1.0)
    clipped = {}
    for name in ranges:
        reference = measured["global"] if name == "global" else bone_scales(g_c).get(name, 1.0)
        if abs(reference - scales[name]) > 1e-12:
            clipped[name] = (float(reference), scales[name])

    # (b) Static pose and marker offsets, on the measured skeleton.
    static_bodies = tuple(b for b in LEG_BODIES if not b.startswith("FootThumb"))  # toes flat when standing
    kin = SkeletonKinematics(spec, measured)
    body_scale = body_scale_vectors(spec, measured)
    current = nominal.replace()
    anat = nominal.marker_anatomical.astype(np.float64)

    # Foot-sole corners with a height target only (the feet flat on the floor).
    soles = [(f"{side}SOLE{i}", spec.body_index(f"Talus{side}"), p) for side in "LR"
             for i, p in enumerate(sole_points(spec, f"Talus{side}"))] if flat_feet else []
    sole_names = [n for n, _, _ in soles]
    names_aug = names + sole_names
    frame_aug = np.concatenate([frame, np.tile([0.0, floor_height, 0.0], (len(soles), 1))], 0)

    def pose(ms, weights):
        ms = ms.replace(marker_weight=weights)
        axis = np.ones((ms.marker_count, 3))
        if soles:
            ms = ms.replace(marker_name=ms.marker_name + sole_names,
                            marker_body=np.concatenate([ms.marker_body, [b for _, b, _ in soles]]).astype(np.int32),
                            marker_local=np.concatenate([ms.marker_local, [p for _, _, p in soles]]),
                            marker_anatomical=np.concatenate([ms.marker_anatomical, np.zeros(len(soles), bool)]),
                            marker_sigma=np.concatenate([ms.marker_sigma, np.zeros(len(soles))]),
                            marker_weight=np.concatenate([ms.marker_weight, np.full(len(soles), FLOOR_WEIGHT)]),
                            marker_note=ms.marker_note + ["sole corner on the floor"] * len(soles))
            axis = np.concatenate([axis, np.tile([0.0, 1.0, 0.0], (len(soles), 1))])
        ik = MarkerIK(spec, ms, measured, solve_bodies=static_bodies, tied={}, axis_weight=axis)
        return ik.solve(names_aug, frame_aug[None])

    result = pose(current, anat)
    nominal_rms = _rms_all(kin, result.joint_q[0], current, names, frame)
    if refine:
        for _ in range(max(rounds, 1)):
            rot, pos = (t.cpu().numpy() for t in kin.joint_q_transforms(result.joint_q[0]))
            local = current.marker_local.copy()
            for k, name in enumerate(current.marker_name):
                if name not in names or not np.all(np.isfinite(frame[names.index(name)])):
                    continue
                b = int(current.marker_body[k])
                observed = rot[b].T @ (frame[names.index(name)] - pos[b]) / body_scale[b]
                w_obs, w_prior = OBSERVATION_SIGMA ** -2, float(current.marker_sigma[k]) ** -2
                local[k] = (w_obs * observed + w_prior * nominal.marker_local[k]) / (w_obs + w_prior)
            current = current.replace(marker_local=local)
            result = pose(current, anat)
    static_rms = _rms_all(kin, result.joint_q[0], current, names, frame)
    moved = (current.marker_local - nominal.marker_local) * body_scale[current.marker_body]
    change = {n: float(np.linalg.norm(moved[k]) * 1000.0) for k, n in enumerate(current.marker_name) if n in static_rms}
    return SkeletonCalibration(scales=scales, scales_measured={k: float(v) for k, v in measured.items()},
                               clipped=clipped, segment_length=lengths, model_segment_length=model_lengths,
                               joint_centres=centres, joint_centre_source=source, marker_set=current,
                               nominal_marker_set=nominal, static_joint_q=result.joint_q[0],
                               static_rms_mm=static_rms, static_rms_nominal_mm=nominal_rms, offset_change_mm=change,
                               relabelled=relabelled)


def _rms_all(kin: SkeletonKinematics, joint_q: np.ndarray, ms: MarkerSet, names: list[str], frame: np.ndarray
             ) -> dict[str, float]:
    """Distance [mm] of every marker of the set that the static frame has, model vs measured."""
    x = kin.marker_positions(joint_q, ms)
    out = {}
    for k, n in enumerate(ms.marker_name):
        if n in names and np.all(np.isfinite(frame[names.index(n)])):
            out[n] = float(np.linalg.norm(x[k] - frame[names.index(n)]) * 1000.0)
    return out
