"""The calibration file: YAML, versioned, with values, their σ and where they came from.

Layout (``version: 1``; meanings of every value in hw_docs/frames.md §7, the procedure in hw_docs/calibration.md)::

    version: 1
    radars:
      H:
        rx_phase_offset_rad: 0.412
        range_bias_m: 0.137
        R_body_from_radar: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
        lever_arm_m: [0.03, 0.04, 0.01]
        latency_s: 0.0
      V: {...}
    imu_time_offset_s: 0.0042
    heading_deg: 73.5              # or null where not calibrated
    imu_noise:                     # optional (`mifly calibrate imu`, hw_docs/fusion.md §3.2): all four, or none
      gyro_noise_density: 5.0e-4   # rad/s/√Hz
      accel_noise_density: 4.0e-3  # m/s²/√Hz
      gyro_bias_walk: 2.0e-5       # rad/s²/√Hz
      accel_bias_walk: 2.0e-4      # m/s³/√Hz
    sigma:                         # optional; 1-σ per parameter, names as in `mifly calibrate solve --json`
      H.rx_phase_offset_rad: 0.003
      H.R_body_from_radar: 0.05    # one angle, degrees
    provenance:                    # optional
      recordings: [step1.mcap, ...]
      date: "2026-12-15T10:00:00+00:00"
      tool_version: "0.1.0"
      residuals: {...}
      imu_noise: {...}             # with an imu_noise block: the still recording, per-axis values, Allan summary

A file without ``imu_noise`` (every file written before it existed) loads as before; adding an optional block does
not change the version (the rule of hw_docs/recording-format.md §7: only a changed meaning or encoding of an
existing field does). An older mifly refuses a file with the block, naming it as an unknown field.

:func:`load_calibration` is what ``mifly run``, ``mifly localize`` and ``mifly rehearse`` call; every problem with
a file raises :class:`CalibrationFileError` (a ValueError) whose message names the file and the field.
"""
from __future__ import annotations

import datetime as _dt
import math
import os
import re
from dataclasses import dataclass, field

import numpy as np
import yaml

from mifly.core.calibration_record import IMU_NOISE_NAMES, Calibration, RadarCalibration
from mifly.core.frames import RADAR_NAMES

__all__ = ["FILE_VERSION", "CalibrationFile", "CalibrationFileError", "load_calibration", "load_calibration_file",
           "save_calibration", "calibration_text", "tool_version", "PARAMETER_NAMES"]

FILE_VERSION = 1


class NumberLoader(yaml.SafeLoader):
    """YAML's safe loader that also reads the numbers people write as numbers: PyYAML follows YAML 1.1, where
    ``1.0e9`` and ``1e-3`` (no sign in the exponent, or no point) are text; YAML 1.2 and every other reader call them
    numbers. Every YAML file a person writes for this project is read with it (calibration, site)."""


NumberLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*(?:\.[0-9_]*)?|\.[0-9_]+)[eE][-+]?[0-9]+$"),
    list("-+0123456789."))

#: Names of the calibrated parameters (as in the file's ``sigma`` map and the solver's JSON output).
PARAMETER_NAMES = tuple(f"{r}.{p}" for r in RADAR_NAMES for p in ("rx_phase_offset_rad", "range_bias_m",
                                                                  "R_body_from_radar", "latency_s")) \
    + ("imu_time_offset_s", "heading_deg")

_RADAR_FIELDS = ("rx_phase_offset_rad", "range_bias_m", "R_body_from_radar", "lever_arm_m", "latency_s")
_TOP_FIELDS = ("version", "radars", "imu_time_offset_s", "heading_deg", "imu_noise", "sigma", "provenance")


class CalibrationFileError(ValueError):
    """A calibration file that cannot be used; the message names the file and the offending field."""


@dataclass(frozen=True, eq=False)
class CalibrationFile:
    """A loaded calibration file: the record, the σ per parameter (may be empty) and the provenance."""

    calibration: Calibration
    sigma: dict = field(default_factory=dict)
    provenance: dict = field(default_factory=dict)


def tool_version() -> str:
    """The installed mifly package version ("unknown" when running from a bare source tree)."""
    try:
        from importlib.metadata import version
        return version("mifly")
    except Exception:  # noqa: BLE001 - metadata missing is not an error for a file writer
        return "unknown"


def calibration_text(calibration: Calibration, sigma: dict | None = None, provenance: dict | None = None) -> str:
    """``calibration`` (with optional σ and provenance) as the text of a version-1 YAML file.

    ``provenance`` gets ``date`` (UTC, ISO 8601) and ``tool_version`` filled in when missing.
    """
    if not isinstance(calibration, Calibration):
        raise ValueError(f"calibration must be a Calibration, got {type(calibration).__name__}")
    d = calibration.to_dict()
    doc = {"version": FILE_VERSION, "radars": d["radars"], "imu_time_offset_s": d["imu_time_offset_s"],
           "heading_deg": d["heading_deg"]}
    if calibration.imu_noise is not None:
        doc["imu_noise"] = {k: calibration.imu_noise[k] for k in IMU_NOISE_NAMES}
    if sigma:
        doc["sigma"] = {str(k): _plain(v) for k, v in sigma.items()}
        _check_sigma(doc["sigma"], "calibration")
    prov = dict(provenance or {})
    prov.setdefault("date", _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"))
    prov.setdefault("tool_version", tool_version())
    doc["provenance"] = _plain(prov)
    return ("# MiFly calibration (hw_docs/calibration.md); values in SI units, sigma = 1-σ "
            "(rotations: one angle in degrees)\n" + yaml.safe_dump(doc, sort_keys=False, default_flow_style=None,
                                                                  width=120))


def save_calibration(path, calibration: Calibration, sigma: dict | None = None,
                     provenance: dict | None = None) -> None:
    """Write :func:`calibration_text` to ``path``: through a temporary file beside it, renamed into place (a
    failed write leaves the old file). A ``path`` that exists and is not a regular file (a directory, a device
    node) is refused with ValueError, never renamed over. The command line writes through ``mifly.cli.outputs``."""
    import stat
    import tempfile

    text = calibration_text(calibration, sigma, provenance)
    path = os.path.realpath(os.fspath(path))
    if os.path.lexists(path) and not stat.S_ISREG(os.stat(path).st_mode):
        raise ValueError(f"path {path} exists and is not a regular file: not written over")
    fd, tmp = tempfile.mkstemp(prefix=".mifly-", suffix=".yaml", dir=os.path.dirname(path) or ".")
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    finally:
        if os.path.lexists(tmp):
            os.unlink(tmp)


def load_calibration(path) -> Calibration:
    """The :class:`Calibration` held in the file at ``path`` (raises :class:`CalibrationFileError`)."""
    return load_calibration_file(path).calibration


def load_calibration_file(path) -> CalibrationFile:
    """Load and validate a calibration file: record, σ and provenance (raises :class:`CalibrationFileError`)."""
    where = os.fspath(path)
    try:
        with open(path, "r", encoding="utf-8") as f:
            text = f.read()
    except OSError as exc:
        raise CalibrationFileError(f"{where}: cannot read calibration file: {exc.strerror or exc}") from None
    try:
        doc = yaml.load(text, Loader=NumberLoader)  # noqa: S506 - a SafeLoader subclass
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise CalibrationFileError(f"{where}: not valid YAML{at}") from None
    return parse_calibration_document(doc, where)


def parse_calibration_document(doc, where: str = "calibration") -> CalibrationFile:
    """Validate an already-parsed document (a dict) as :func:`load_calibration_file` does."""
    def fail(field_name: str, msg: str):
        raise CalibrationFileError(f"{where}: {field_name}: {msg}")

    if not isinstance(doc, dict):
        raise CalibrationFileError(f"{where}: not a calibration file (expected a mapping with 'version: "
                                   f"{FILE_VERSION}' at the top)")
    unknown = sorted(set(map(str, doc)) - set(_TOP_FIELDS))
    if unknown:
        fail(unknown[0], f"unknown field (allowed: {', '.join(_TOP_FIELDS)})")
    if "version" not in doc:
        fail("version", "missing")
    if doc["version"] != FILE_VERSION or isinstance(doc["version"], bool):
        fail("version", f"unsupported version {doc['version']!r} (this tool reads version {FILE_VERSION})")
    radars = doc.get("radars")
    if not isinstance(radars, dict):
        fail("radars", "missing or not a mapping of H and V")
    for n in RADAR_NAMES:
        if n not in radars:
            fail(f"radars.{n}", "missing")
    extra = sorted(set(map(str, radars)) - set(RADAR_NAMES))
    if extra:
        fail(f"radars.{extra[0]}", f"unknown radar (allowed: {', '.join(RADAR_NAMES)})")
    cal_radars = {}
    for n in RADAR_NAMES:
        r = radars[n]
        base = f"radars.{n}"
        if not isinstance(r, dict):
            fail(base, "must be a mapping")
        extra = sorted(set(map(str, r)) - set(_RADAR_FIELDS))
        if extra:
            fail(f"{base}.{extra[0]}", f"unknown field (allowed: {', '.join(_RADAR_FIELDS)})")
        kw = {}
        for key in ("rx_phase_offset_rad", "range_bias_m", "latency_s"):
            if key in r:
                kw[key] = _number(r[key], f"{base}.{key}", fail)
        for key, shape in (("R_body_from_radar", (3, 3)), ("lever_arm_m", (3,))):
            if key not in r:
                fail(f"{base}.{key}", "missing")
            kw[key] = _array(r[key], f"{base}.{key}", shape, fail)
        if "rx_phase_offset_rad" not in kw:
            fail(f"{base}.rx_phase_offset_rad", "missing")
        if "range_bias_m" not in kw:
            fail(f"{base}.range_bias_m", "missing")
        try:
            cal_radars[n] = RadarCalibration(**kw)
        except ValueError as exc:
            name = next((k for k in _RADAR_FIELDS if str(exc).startswith(k)), "")
            fail(f"{base}.{name}" if name else base, str(exc)[len(name):].strip() if name else str(exc))
    if "imu_time_offset_s" not in doc:
        fail("imu_time_offset_s", "missing")
    offset = _number(doc["imu_time_offset_s"], "imu_time_offset_s", fail)
    heading = doc.get("heading_deg")
    if heading is not None:
        heading = _number(heading, "heading_deg", fail)
    imu_noise = _imu_noise_block(doc.get("imu_noise"), fail)
    try:
        cal = Calibration(radars=cal_radars, imu_time_offset_s=offset, heading_deg=heading, imu_noise=imu_noise)
    except ValueError as exc:
        name = next((k for k in ("imu_time_offset_s", "heading_deg") if str(exc).startswith(k)), "calibration")
        fail(name, str(exc)[len(name):].strip() if name != "calibration" else str(exc))
    sigma = doc.get("sigma") or {}
    if not isinstance(sigma, dict):
        fail("sigma", "must be a mapping of parameter name to 1-σ value")
    _check_sigma(sigma, where)
    prov = doc.get("provenance") or {}
    if not isinstance(prov, dict):
        fail("provenance", "must be a mapping")
    if "recordings" in prov and not (isinstance(prov["recordings"], list)
                                     and all(isinstance(x, str) for x in prov["recordings"])):
        fail("provenance.recordings", "must be a list of file names")
    if "imu_noise" in prov and not isinstance(prov["imu_noise"], dict):
        fail("provenance.imu_noise", "must be a mapping")
    return CalibrationFile(calibration=cal, sigma={str(k): float(v) for k, v in sigma.items()}, provenance=prov)


def _imu_noise_block(block, fail) -> dict | None:
    """The ``imu_noise`` block's four numbers (None when absent), each checked against the filter's own limits."""
    if block is None:
        return None
    from mifly.core.ekf.config import IMU_NOISE_FIELDS

    if not isinstance(block, dict):
        fail("imu_noise", f"must be a mapping of {', '.join(IMU_NOISE_NAMES)}")
    unknown = sorted(set(map(str, block)) - set(IMU_NOISE_NAMES))
    if unknown:
        fail(f"imu_noise.{unknown[0]}", f"unknown field (allowed: {', '.join(IMU_NOISE_NAMES)})")
    out = {}
    for name in IMU_NOISE_NAMES:
        unit, hi = IMU_NOISE_FIELDS[name]
        if name not in block:
            fail(f"imu_noise.{name}", f"missing ({unit}; the block holds all four numbers or is left out)")
        v = _number(block[name], f"imu_noise.{name}", fail)
        if not 0 < v <= hi:
            fail(f"imu_noise.{name}", f"must be > 0 and <= {hi:g} ({unit}), got {v!r}")
        out[name] = v
    return out


def _check_sigma(sigma: dict, where: str) -> None:
    for k, v in sigma.items():
        if k not in PARAMETER_NAMES:
            raise CalibrationFileError(f"{where}: sigma.{k}: unknown parameter (allowed: "
                                       f"{', '.join(PARAMETER_NAMES)})")
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) or v < 0:
            raise CalibrationFileError(f"{where}: sigma.{k}: must be a finite number >= 0, got {v!r}")


def _number(v, name: str, fail) -> float:
    if isinstance(v, str):
        fail(name, f"must be a number, got the text {v!r} (write it as digits, e.g. 0.012 or 1.2e-2, unquoted)")
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        fail(name, f"must be a number, got {v!r}")
    if not math.isfinite(v):
        fail(name, f"must be finite, got {v!r}")
    return float(v)


def _array(v, name: str, shape: tuple, fail) -> np.ndarray:
    def numeric(x):
        return not isinstance(x, bool) and isinstance(x, (int, float))

    ok = isinstance(v, list) and len(v) == shape[0]
    if ok and len(shape) == 2:
        ok = all(isinstance(row, list) and len(row) == shape[1] and all(numeric(x) for x in row) for row in v)
    elif ok:
        ok = all(numeric(x) for x in v)
    if not ok:
        fail(name, f"must be a {'×'.join(map(str, shape))} list of numbers, got {v!r}")
    a = np.asarray(v, dtype=float)
    if not np.all(np.isfinite(a)):
        fail(name, "contains NaN or infinite values")
    return a


def _plain(v):
    """numpy scalars/arrays → plain Python for YAML."""
    if isinstance(v, dict):
        return {str(k): _plain(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_plain(x) for x in v]
    if isinstance(v, np.ndarray):
        return _plain(v.tolist())
    if isinstance(v, np.generic):
        return v.item()
    return v
