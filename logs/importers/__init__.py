"""Importers: third-party recordings -> the log contract (``logs/__init__``), written atomically.

One module per source, each a pure ``read_<source>(path, ...) -> Imported`` (no file written) plus the
shared ``write_imported`` here:

- ``px4``     PX4 ULog (pyulog): sensor_combined, vehicle_magnetometer, GPS, EKF2 reference topics;
- ``rosbag``  ROS 1 ``.bag`` and ROS 2 bag folders (rosbags): Imu / MagneticField / NavSatFix by type;
- ``serial``  the thesis firmware's serial text (mbed, HMC5883L counts, deg/s);
- ``csv``     a delimited text file with explicit units per column;
- ``broad``   BROAD benchmark trials (HDF5, h5py), with the optical truth.

Conventions checked on the way in (``check_imported``): times int64 ns UTC and strictly increasing,
gyro rad/s and magnetic field tesla (the reader's units gate, ``logs.checks.check_units``), the
accelerometer's median |f| either ~g (a ground log) or ~0 (free fall). What each importer assumed
(time source, body / reference frame convention, unit conversions, counts of dropped or malformed
input) goes into a metadata record ``import`` of the written log, so it travels with the data.

Input files are only ever opened for reading; the output must not be the input. Every failure is a
``fusion.errors.LogError`` with one line: the file, the line or field, what was expected, what came.
"""
from __future__ import annotations

import datetime as _dt
import os
import tempfile
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from fusion.atomic import atomic_output
from fusion.errors import ConfigError, LogError
from fusion.types import Measurements

from .. import schemas as S
from ..checks import check_units
from ..mcap_file import McapFile
from ..mcap_walk import scan_mcap
from ..writer import copy_input, write_log

IMPORT_RECORD = "import"


@dataclass(frozen=True)
class ExtraTopic:
    """A topic written beside the contract's (e.g. ``/px4/attitude``): ``fields`` as ``logs.cdr.encode``."""

    topic: str
    schema_name: str
    t_ns: np.ndarray
    frame_id: str
    fields: dict


@dataclass
class Imported:
    """What an importer read: the Measurements, the ``import`` metadata record, extra topics."""

    meas: Measurements
    record: dict                                   # str -> str, written as metadata 'import'
    extra_topics: list = field(default_factory=list)
    warnings: list = field(default_factory=list)


# ----------------------------------------------------------------------------- time

def parse_utc_ns(text: str, option: str = "--start-utc") -> int:
    """ISO-8601 UTC (``2026-06-01T12:00:00Z``; no zone = UTC) -> int64 ns since the Unix epoch."""
    try:
        d = _dt.datetime.fromisoformat(str(text).strip().replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"{option}: expected an ISO-8601 UTC time such as 2026-06-01T12:00:00Z, got {text!r}") from None
    if d.tzinfo is None:
        d = d.replace(tzinfo=_dt.timezone.utc)
    delta = d - _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc)
    return (delta.days * 86_400 + delta.seconds) * 1_000_000_000 + delta.microseconds * 1000


def format_utc(t_ns: int) -> str:
    d = _dt.datetime(1970, 1, 1, tzinfo=_dt.timezone.utc) + _dt.timedelta(microseconds=int(t_ns) // 1000)
    return d.isoformat().replace("+00:00", "Z")


def parse_site(text: str, option: str = "--site"):
    from fusion.types import Site
    parts = str(text).split(",")
    try:
        lat, lon, alt = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"{option}: expected LAT,LON,ALT_M (degrees, degrees, metres), got {text!r}") from None
    return Site(lat, lon, alt)


# ----------------------------------------------------------------------------- checks

def require_file(path, what: str) -> str:
    name = os.fspath(path)
    if not os.path.exists(name):
        raise LogError(f"{name}: expected {what}, got no such file")
    return name


def strictly_increasing(name: str, what: str, t_ns: np.ndarray) -> None:
    d = np.diff(t_ns)
    if np.any(d <= 0):
        i = int(np.nonzero(d <= 0)[0][0])
        raise LogError(f"{name}: {what}: expected strictly increasing times, got sample {i + 1} at "
                       f"{int(t_ns[i + 1])} ns after sample {i} at {int(t_ns[i])} ns")


def check_imported(source: str, meas: Measurements) -> list[str]:
    """The contract's checks on freshly converted data (raise LogError / LogUnitsError); warnings out."""
    strictly_increasing(source, "gyro", meas.gyro_t_ns)
    strictly_increasing(source, "magnetometer", meas.mag_t_ns)
    if len(meas.gyro_t_ns) and int(meas.gyro_t_ns[0]) < 0:
        raise LogError(f"{source}: expected times after 1970 (ns since the Unix epoch), got {int(meas.gyro_t_ns[0])}")
    check_units(source, "gyro", meas.omega_body_rad_s, "magnetometer", meas.b_body_T, meas.orbit)
    warnings = []
    if meas.accel_body_m_s2 is not None:
        a = meas.accel_body_m_s2[np.all(np.isfinite(meas.accel_body_m_s2), axis=1)]
        if len(a):
            med = float(np.median(np.linalg.norm(a, axis=1)))
            if not (med < 2.0 or 7.0 < med < 13.0):
                raise LogError(f"{source}: accelerometer: expected specific force in m/s^2 (median |f| ~9.8 on the "
                               f"ground, ~0 in free fall), got median |f| = {med:.4g}"
                               + ("; looks like g: multiply by 9.80665" if 0.7 < med < 1.3 else ""))
    return warnings


# ----------------------------------------------------------------------------- writing

def write_imported(path, imported: Imported, *, source_path: Optional[str] = None) -> None:
    """Write ``imported`` as a contract log at ``path`` atomically (``logs.writer.write_log``), with its
    ``import`` metadata record and extra topics. ``path`` must not be the input file."""
    out = os.fspath(path)
    if source_path is not None and os.path.exists(out) and os.path.exists(source_path) \
            and os.path.samefile(out, source_path):
        raise LogError(f"{out}: expected an output path other than the input, got the input itself")
    metadata = {IMPORT_RECORD: {str(k): str(v) for k, v in imported.record.items()}}
    if not imported.extra_topics:
        write_log(out, imported.meas, metadata=metadata)
        return
    # write_log's topics first (into a hidden temp file beside the target), then one atomic copy that
    # adds the extra topics: whatever write_log writes is kept as it is
    folder = os.path.dirname(os.path.abspath(out))
    if not os.path.isdir(folder):
        raise LogError(f"{out}: expected an existing output folder, got no folder {folder!r}")
    fd, tmp = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(out) + ".", suffix=".stage")
    os.close(fd)
    try:
        write_log(tmp, imported.meas, metadata=metadata)
        scan = scan_mcap(tmp, keep_all=True)
        with atomic_output(out, "MCAP output", LogError) as stream:
            mf = McapFile(stream)
            copy_input(mf, scan)
            for x in imported.extra_topics:
                if len(x.t_ns):
                    mf.topic(x.topic, x.schema_name, x.t_ns, x.frame_id, **x.fields)
            mf.finish()
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def summary_lines(imported: Imported, out_path: str) -> list[str]:
    """What the CLI prints after an import."""
    m = imported.meas
    span = (int(m.gyro_t_ns[-1]) - int(m.gyro_t_ns[0])) * 1e-9 if len(m.gyro_t_ns) > 1 else 0.0
    lines = [f"wrote {out_path}: {len(m.gyro_t_ns)} gyro, {len(m.mag_t_ns)} magnetometer samples over {span:.1f} s"
             + (", accelerometer" if m.accel_body_m_s2 is not None else "")
             + (f", {len(m.gnss.t_ns)} GNSS fixes" if m.gnss is not None else "")
             + (", truth" if m.truth is not None else "")
             + "".join(f", {x.topic}" for x in imported.extra_topics)]
    rec = imported.record
    for key in ("time_source", "start_utc", "site_source", "body_frame", "reference_frame"):
        if key in rec:
            lines.append(f"  {key}: {rec[key]}")
    for w in imported.warnings:
        lines.append(f"  warning: {w}")
    return lines


def vec3_stamped_fields(v: np.ndarray) -> dict:
    return {"vector": np.ascontiguousarray(v, dtype=float)}


def quaternion_fields(q_wxyz: np.ndarray) -> dict:
    q = np.asarray(q_wxyz, dtype=float)
    return {"quaternion": np.ascontiguousarray(q[:, [1, 2, 3, 0]])}


__all__ = ["Imported", "ExtraTopic", "write_imported", "check_imported", "parse_utc_ns", "format_utc",
           "parse_site", "IMPORT_RECORD", "S"]
