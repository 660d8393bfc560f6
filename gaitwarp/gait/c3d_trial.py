"""A C3D marker trial in the model's world frame: Y up, metres, the subject walking along +z.

:func:`read_c3d` reads the ``POINT`` section of a C3D file with ``ezc3d`` (the C++ reader's Python wheel),
converts ``POINT:UNITS`` to metres, marks samples the file flags as invalid (residual < 0, the C3D rule for
missing / occluded points) as NaN, and rotates the lab frame into ours:

* **vertical** (the lab's up axis, usually +Z in C3D): the coordinate axis along which the pelvis markers
  (ASIS/PSIS/SACR) lie highest above the foot markers (HEE/TOE/ANK), if the file has them; otherwise the
  ``POINT:Y_SCREEN`` hint Vicon/Qualisys write (the axis shown upwards); otherwise +Z.
* **forward** (our +z): the horizontal direction of progression of the marker centroid (first to last
  valid frame) if it moves more than :data:`PROGRESSION_MIN` (a walk); otherwise (a standing trial) the
  facing direction, PSIS midpoint -> ASIS midpoint (or heel -> toe).
* **lateral** (our +x) = up x forward, the subject's left, as in the model (right leg at -x). A proper
  rotation, so a right-handed lab frame is never mirrored.

The lab origin is kept (rotated, not moved): the floor stays at y = 0. ``MarkerTrial.lab_to_world`` is the
rotation applied, ``world = lab_to_world @ lab``.

Errors: a missing file raises ``FileNotFoundError``; an unreadable or malformed file, unknown units, no
markers or no frames raise :class:`C3DFileError` (a ``ValueError``) naming the file.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

UNIT_SCALE = {"mm": 1e-3, "cm": 1e-2, "dm": 1e-1, "m": 1.0, "in": 0.0254}
"""Metres per ``POINT:UNITS`` unit (case-insensitive)."""

PROGRESSION_MIN = 0.5
"""Horizontal travel of the marker centroid [m] above which a trial counts as a walk (its progression
direction is the forward axis); below it the facing direction is used."""

_PELVIS = ("LASI", "RASI", "LPSI", "RPSI", "SACR")
_FEET = ("LHEE", "RHEE", "LTOE", "RTOE", "LANK", "RANK")
_AXES = {"X": 0, "Y": 1, "Z": 2}


class C3DFileError(ValueError):
    """A C3D file that cannot be read or interpreted (the message names the file)."""


@dataclasses.dataclass
class MarkerTrial:
    """Marker trajectories of one trial in the model's world frame. F = frames, K = markers."""

    marker_name: list[str]
    """Marker labels as in the file (``POINT:LABELS``), [K]; unlabelled points keep names such as ``*36``."""
    position: np.ndarray
    """Marker positions in world [m] (Y up, the subject progressing / facing along +z, left at +x), NaN where
    the file marks the sample invalid (residual < 0), [F, K, 3], float64."""
    frame_rate: float
    """Sample rate [Hz] (``POINT:RATE``)."""
    first_frame: int
    """Number of the first frame in the capture (C3D header, 0-based as ezc3d reports it)."""
    lab_to_world: np.ndarray
    """Rotation from the lab frame to ours, [3, 3]: ``world = lab_to_world @ lab``."""
    vertical_axis: str
    """The lab axis found to point up, e.g. ``"+Z"``."""
    vertical_source: str
    """How it was found: ``markers`` (pelvis above feet), ``Y_SCREEN`` (file hint), ``default`` or ``given``."""
    forward_source: str
    """How the forward axis was found: ``progression`` (walk), ``facing`` (standing trial) or ``given``."""
    units: str
    """``POINT:UNITS`` of the file (positions here are always metres)."""
    parameters: dict[str, float | list[float]] = dataclasses.field(default_factory=dict)
    """Numeric ``PROCESSING`` parameters of the file (subject measurements as the capture software stores
    them, in its units, usually mm / kg: ``InterAsisDistance``, ``LKneeWidth``, ``MarkerDiameter``, ...)."""
    path: str = ""
    """The file read."""

    @property
    def frame_count(self) -> int:
        return int(self.position.shape[0])

    @property
    def marker_count(self) -> int:
        return len(self.marker_name)

    @property
    def frame_time(self) -> np.ndarray:
        """Time of each frame from the first [s], [F]."""
        return np.arange(self.frame_count) / self.frame_rate

    @property
    def duration(self) -> float:
        """Time from the first to the last frame [s]."""
        return (self.frame_count - 1) / self.frame_rate

    def has(self, name: str) -> bool:
        """True if the trial has a marker of that name with at least one valid sample."""
        return name in self.marker_name and bool(np.isfinite(self.marker(name)).all(-1).any())

    def index(self, name: str) -> int:
        """Column of a marker; raises ``KeyError`` naming the markers the trial has."""
        try:
            return self.marker_name.index(name)
        except ValueError:
            raise KeyError(f"{self.path or 'trial'} has no marker {name!r}; it has {self.marker_name}") from None

    def marker(self, name: str) -> np.ndarray:
        """Trajectory of one marker [m], [F, 3] (NaN where invalid)."""
        return self.position[:, self.index(name)]

    def mean_position(self, names: list[str] | tuple[str, ...]) -> np.ndarray:
        """Per frame, the mean of the listed markers that are valid in that frame (NaN if none), [F, 3]."""
        cols = [self.marker_name.index(n) for n in names if n in self.marker_name]
        if not cols:
            return np.full((self.frame_count, 3), np.nan)
        x = self.position[:, cols]
        ok = np.isfinite(x).all(-1)
        count = ok.sum(1)
        mean = np.where(ok[..., None], x, 0.0).sum(1) / np.maximum(count, 1)[:, None]
        return np.where((count > 0)[:, None], mean, np.nan)


def _axis_token(axis: int, sign: float) -> str:
    return ("+" if sign > 0 else "-") + "XYZ"[axis]


def _parse_axis(token: str, what: str) -> tuple[int, float]:
    t = token.strip().upper()
    if len(t) == 1:
        t = "+" + t
    if len(t) != 2 or t[0] not in "+-" or t[1] not in _AXES:
        raise ValueError(f"{what} {token!r} is not one of +X, -X, +Y, -Y, +Z, -Z")
    return _AXES[t[1]], 1.0 if t[0] == "+" else -1.0


def _group_mean(position: np.ndarray, names: list[str], group: tuple[str, ...]) -> np.ndarray:
    cols = [names.index(n) for n in group if n in names]
    if not cols:
        return np.full(3, np.nan)
    return np.nanmean(position[:, cols].reshape(-1, 3), axis=0) if np.isfinite(position[:, cols]).any() else \
        np.full(3, np.nan)


def _detect_vertical(position: np.ndarray, names: list[str], params: dict) -> tuple[np.ndarray, str, str]:
    """Unit up vector in lab coordinates (a signed coordinate axis), its token and how it was found."""
    up = _group_mean(position, names, _PELVIS) - _group_mean(position, names, _FEET)
    if np.all(np.isfinite(up)):
        axis = int(np.argmax(np.abs(up)))
        others = np.delete(np.abs(up), axis)
        if abs(up[axis]) > 0.3 and abs(up[axis]) > 2.0 * others.max():
            v = np.zeros(3)
            v[axis] = np.sign(up[axis])
            return v, _axis_token(axis, up[axis]), "markers"
    hint = params.get("Y_SCREEN")
    if isinstance(hint, str):
        try:
            axis, sign = _parse_axis(hint, "POINT:Y_SCREEN")
            v = np.zeros(3)
            v[axis] = sign
            return v, _axis_token(axis, sign), "Y_SCREEN"
        except ValueError:
            pass
    return np.array([0.0, 0.0, 1.0]), "+Z", "default"


def _horizontal(v: np.ndarray, up: np.ndarray) -> np.ndarray:
    return v - np.dot(v, up) * up


def _detect_forward(position: np.ndarray, names: list[str], up: np.ndarray, path: str) -> tuple[np.ndarray, str]:
    """Unit horizontal forward vector in lab coordinates and how it was found."""
    valid = np.isfinite(position).all(-1)  # [F, K]
    # Centroid of the markers valid in every frame where possible (so markers dropping out do not move it).
    always = valid.all(0)
    cols = np.flatnonzero(always) if always.any() else np.flatnonzero(valid.any(0))
    centroid = np.nanmean(position[:, cols], axis=1)
    ok = np.flatnonzero(np.isfinite(centroid).all(-1))
    if ok.size >= 2:
        travel = _horizontal(centroid[ok[-1]] - centroid[ok[0]], up)
        if np.linalg.norm(travel) > PROGRESSION_MIN:
            return travel / np.linalg.norm(travel), "progression"
    for front, back in ((("LASI", "RASI"), ("LPSI", "RPSI")), (("LASI", "RASI"), ("SACR",)),
                        (("LTOE", "RTOE"), ("LHEE", "RHEE"))):
        f = _horizontal(_group_mean(position, names, front) - _group_mean(position, names, back), up)
        if np.all(np.isfinite(f)) and np.linalg.norm(f) > 0.05:
            return f / np.linalg.norm(f), "facing"
    raise C3DFileError(f"{path}: cannot tell the walking / facing direction (the markers travel less than "
                       f"{PROGRESSION_MIN} m and there are no ASIS/PSIS or HEE/TOE markers); pass forward=")


def lab_rotation(up: np.ndarray, forward: np.ndarray) -> np.ndarray:
    """Rotation lab -> world with world +y = ``up``, +z = ``forward`` (made horizontal), +x = up x forward."""
    up = np.asarray(up, dtype=np.float64)
    up = up / np.linalg.norm(up)
    fwd = _horizontal(np.asarray(forward, dtype=np.float64), up)
    n = np.linalg.norm(fwd)
    if n < 1e-9:
        raise ValueError("forward direction is parallel to the vertical")
    fwd = fwd / n
    return np.stack([np.cross(up, fwd), up, fwd])


def read_c3d(path: str | os.PathLike, *, vertical: str | None = None, forward: str | None = None) -> MarkerTrial:
    """Reads the marker trajectories of a C3D file into our world frame (see the module docstring).

    Args:
        path: The C3D file.
        vertical: Override the detected lab up axis (``"+Z"``, ``"+Y"``, ...).
        forward: Override the detected forward axis (a lab axis token such as ``"-Y"``).

    Returns:
        The trial: positions [F, K, 3] in metres, NaN for invalid samples.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"C3D file not found: {path}")
    try:
        import ezc3d
    except ImportError as e:  # pragma: no cover - dependency missing
        raise ImportError("reading C3D files needs ezc3d (pip install 'ezc3d>=1.5')") from e
    try:
        c3d = ezc3d.c3d(path)
    except Exception as e:  # ezc3d raises OSError/RuntimeError with its own message
        raise C3DFileError(f"{path}: not a readable C3D file ({e})") from e

    point = c3d["parameters"].get("POINT", {})
    try:
        data = np.asarray(c3d["data"]["points"], dtype=np.float64)  # [4, K, F]
        residual = np.asarray(c3d["data"]["meta_points"]["residuals"], dtype=np.float64)  # [1, K, F]
    except KeyError as e:
        raise C3DFileError(f"{path}: no POINT data ({e})") from e
    if data.ndim != 3 or data.shape[1] == 0 or data.shape[2] == 0:
        raise C3DFileError(f"{path}: no marker samples (POINT data shape {data.shape})")
    K = data.shape[1]
    labels = list(point.get("LABELS", {}).get("value", []))
    # Long label lists continue in LABELS2, LABELS3, ...
    for k in range(2, 10):
        labels += list(point.get(f"LABELS{k}", {}).get("value", []))
    labels = [str(s).strip() for s in labels[:K]]
    if len(labels) < K:
        labels += [f"*{i}" for i in range(len(labels), K)]
    units_list = point.get("UNITS", {}).get("value", ["mm"])
    units = str(units_list[0]).strip() if len(units_list) else "mm"
    if units.lower() not in UNIT_SCALE:
        raise C3DFileError(f"{path}: POINT:UNITS {units!r} is not one of {sorted(UNIT_SCALE)}")
    rate = float(np.asarray(point.get("RATE", {}).get("value", [c3d["header"]["points"]["frame_rate"]]))[0])
    if not rate > 0.0:
        raise C3DFileError(f"{path}: POINT:RATE {rate} must be > 0")

    lab = np.transpose(data[:3], (2, 1, 0)) * UNIT_SCALE[units.lower()]  # [F, K, 3]
    invalid = (np.transpose(residual[0], (1, 0)) < 0.0) | ~np.isfinite(lab).all(-1)
    lab = np.where(invalid[..., None], np.nan, lab)

    hints = {"Y_SCREEN": str(point["Y_SCREEN"]["value"][0]) if len(point.get("Y_SCREEN", {}).get("value", []))
             else None}
    if vertical is not None:
        axis, sign = _parse_axis(vertical, "vertical")
        up = np.zeros(3)
        up[axis] = sign
        v_token, v_source = _axis_token(axis, sign), "given"
    else:
        up, v_token, v_source = _detect_vertical(lab, labels, hints)
    if forward is not None:
        axis, sign = _parse_axis(forward, "forward")
        fwd = np.zeros(3)
        fwd[axis] = sign
        if abs(np.dot(fwd, up)) > 0.5:
            raise ValueError(f"forward {forward!r} is the vertical axis {v_token}")
        f_source = "given"
    else:
        fwd, f_source = _detect_forward(lab, labels, up, path)
    rot = lab_rotation(up, fwd)
    world = lab @ rot.T

    params: dict[str, float | list[float]] = {}
    for name, entry in c3d["parameters"].get("PROCESSING", {}).items():
        value = entry.get("value") if isinstance(entry, dict) else None
        try:
            arr = np.asarray(value, dtype=np.float64).ravel()
        except (TypeError, ValueError):
            continue
        if arr.size == 1:
            params[name] = float(arr[0])
        elif arr.size > 1:
            params[name] = arr.tolist()
    return MarkerTrial(marker_name=labels, position=world, frame_rate=rate,
                       first_frame=int(c3d["header"]["points"]["first_frame"]), lab_to_world=rot,
                       vertical_axis=v_token, vertical_source=v_source, forward_source=f_source, units=units,
                       parameters=params, path=path)
