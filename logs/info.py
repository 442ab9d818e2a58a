"""``log_info``: what is in an MCAP log (topics, rates, gaps, NaNs, metadata) and whether its units
look right; ``format_info``: the same as a plain-text table.

Units checks (warnings here; ``read_log`` raises only for the wider gate in ``logs.checks``):

- magnetometer: the median |B| over complete rows, read as tesla, should be 15-70 uT (the
  geomagnetic field). Otherwise a warning names the likely unit (``guess_mag_unit``: gauss ~0.15-0.7,
  microtesla ~15-70, milligauss ~150-700, nanotesla ~15000-70000) or, for a value still in tesla's
  range, says the sensor is disturbed, uncalibrated or normalised.
- gyro: the 99th percentile of |omega| should be below 35 rad/s (~2000 deg/s). A second, softer
  check flags deg/s in a log taken at rest: when the mean rate vector is above 0.1 rad/s (5.7 deg/s,
  far above any MEMS bias) and nearly constant (the per-axis standard deviations, combined, are
  under a tenth of it), the values are probably deg/s from a static sensor; a log spinning at a
  steady rate trips it too, which is why it is only a warning.
"""
from __future__ import annotations

import datetime as _dt
import math
from typing import Optional

import numpy as np

from fusion.errors import LogError
from fusion.gaps import gap_steps
from fusion.types import Orbit

from . import schemas as S
from .cdr import FAST_SCHEMAS, decode
from .checks import (GYRO_P99_MAX_RAD_S, MAG_EARTH_T, MAG_GATE_T, earth_field_text, guess_mag_unit, gyro_p99_rad_s,
                     mag_median_T, orbit_field_scale, saturation, valid_rows)
from .mcap_scan import damage_warning
from .mcap_walk import scan_mcap
from .payloads import Payloads
from .topics import find_role_topic

STATIC_DEG_S_MEAN_RAD_S = 0.1
STATIC_DEG_S_SPREAD_RATIO = 0.1


def _iso_utc(t_ns: Optional[int]) -> Optional[str]:
    if t_ns is None:
        return None
    seconds, ns = divmod(int(t_ns), 1_000_000_000)
    stamp = _dt.datetime.fromtimestamp(seconds, tz=_dt.timezone.utc)
    return stamp.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns // 1_000_000:03d}Z"


def _finite_or_none(x) -> Optional[float]:
    return float(x) if x is not None and math.isfinite(x) else None


def _timing(stamp_ns: np.ndarray) -> dict:
    """First/last stamp, mean rate, largest step and the gaps among the steps (``fusion.gaps``)."""
    out = {"first_stamp_ns": None, "last_stamp_ns": None, "span_s": 0.0, "rate_hz": None,
           "median_period_s": None, "largest_gap_s": None, "gaps": 0, "duplicate_stamps": 0}
    if stamp_ns.size == 0:
        return out
    t = np.sort(stamp_ns)
    out["first_stamp_ns"], out["last_stamp_ns"] = int(t[0]), int(t[-1])
    out["span_s"] = (int(t[-1]) - int(t[0])) * 1e-9
    if t.size < 2:
        return out
    dt_s = np.diff(t) * 1e-9
    out["duplicate_stamps"] = int(np.sum(dt_s == 0))
    if out["span_s"] > 0:
        out["rate_hz"] = (t.size - 1) / out["span_s"]
    median = float(np.median(dt_s))
    out["median_period_s"] = median
    out["largest_gap_s"] = float(dt_s.max())
    out["gaps"] = int(len(gap_steps(np.diff(t), median * 1e9))) if median > 0 else 0
    return out


def mag_units_warning(topic: str, median_T: Optional[float], orbit: Optional[Orbit] = None) -> Optional[str]:
    """A warning when the median |B| read as tesla is not the Earth's field (in orbit: at the orbit's
    altitudes, ``checks.orbit_field_scale``), naming the likely unit; None when it is."""
    if median_T is None:
        return f"topic {topic!r}: no complete magnetometer sample (all NaN): units not checked"
    lo_f, hi_f = orbit_field_scale(orbit)
    # a consumer magnetometer's noise (up to ~0.5 uT per axis) adds to |B| in quadrature: nothing on the ground,
    # but at geostationary altitude (~100-250 nT) it is most of the measured magnitude
    top = math.hypot(MAG_EARTH_T[1] * hi_f, math.sqrt(3.0) * 0.5e-6)
    if MAG_EARTH_T[0] * lo_f <= median_T <= top:
        return None
    earth = "the " + earth_field_text(orbit)
    guess = guess_mag_unit(median_T / hi_f if median_T > top else median_T / lo_f)
    if guess:
        return f"topic {topic!r}: median |B| = {median_T:.6g} read as tesla is not {earth}; {guess}"
    if MAG_GATE_T[0] * lo_f <= median_T <= MAG_GATE_T[1] * hi_f:
        return (f"topic {topic!r}: median |B| = {median_T * 1e6:.4g} uT is outside {earth}: "
                f"a disturbed, uncalibrated or normalised magnetometer?")
    return f"topic {topic!r}: median |B| = {median_T:.6g} is not tesla and matches no known unit"


def gyro_units_warnings(topic: str, omega_body_rad_s: np.ndarray) -> list[str]:
    warnings = []
    p99 = gyro_p99_rad_s(omega_body_rad_s)
    if p99 is None:
        return [f"topic {topic!r}: no finite gyro sample"]
    if p99 >= GYRO_P99_MAX_RAD_S:
        warnings.append(f"topic {topic!r}: 99th-percentile |omega| = {p99:.4g} rad/s is above "
                        f"{GYRO_P99_MAX_RAD_S:g} rad/s (2000 deg/s); looks like deg/s: multiply by pi/180")
        return warnings
    ok = valid_rows(omega_body_rad_s)              # finite and within VALUE_LIMIT: no overflow below
    mean = np.mean(omega_body_rad_s[ok], axis=0)
    spread = float(np.linalg.norm(np.std(omega_body_rad_s[ok], axis=0)))
    mean_norm = float(np.linalg.norm(mean))
    if mean_norm > STATIC_DEG_S_MEAN_RAD_S and spread < STATIC_DEG_S_SPREAD_RATIO * mean_norm:
        warnings.append(f"topic {topic!r}: nearly constant rate |mean omega| = {mean_norm:.4g} rad/s "
                        f"({math.degrees(mean_norm):.4g} deg/s); if the sensor was at rest the values are "
                        f"probably deg/s: multiply by pi/180")
    return warnings


# The fields log_info decodes besides the header stamps: the magnetometer's and the gyro's values (units).
_INFO_FIELDS = {S.IMU: ("angular_velocity",), S.MAGNETIC_FIELD: ("magnetic_field",)}


def log_info(path) -> dict:
    """Describe an MCAP log; JSON-serialisable (no NaN: missing numbers are None).

    Keys: ``file``, ``size_bytes``, ``profile``, ``library``, ``truncated``, ``summary_missing``,
    ``span`` (``start_ns``, ``end_ns``, ``start_utc``, ``end_utc``, ``duration_s``), ``topics``
    (topic -> ``schema``, ``message_encoding``, ``count``, ``stamp_source`` ('header' or
    'log_time'), ``first_stamp_ns``, ``last_stamp_ns``, ``span_s``, ``rate_hz``, ``median_period_s``,
    ``largest_gap_s``, ``gaps`` (``fusion.gaps``: steps > 0.5 s and 10 median periods), ``duplicate_stamps``, and for
    MagneticField ``nan_count`` (messages with a NaN component)), ``roles`` (gyro/mag/gnss ->
    topic or None), ``units`` (``mag_median_T``, ``mag_median_uT``, ``gyro_p99_rad_s``,
    ``gyro_median_rad_s``), ``metadata`` (name -> {key: value}), ``warnings`` (list of str).
    Raises LogError only when the file is not an MCAP at all.
    """
    scan = scan_mcap(path)
    warnings: list[str] = []
    w = damage_warning(scan)
    if w:
        warnings.append(w)
    topics: dict = {}
    decoded: dict = {}
    for topic, cds in sorted(scan.topics().items()):
        schema_names = sorted({cd.schema.name if cd.schema is not None else "" for cd in cds})
        schema_name = S.canonical_schema_name(schema_names[0]) if len(schema_names) == 1 else ""
        log_times = np.concatenate([cd.log_time_ns.array() for cd in cds])
        entry = {"schema": ", ".join(schema_names) or None,
                 "message_encoding": ", ".join(sorted({cd.channel.message_encoding for cd in cds})),
                 "count": int(log_times.size), "stamp_source": "log_time"}
        stamps = log_times
        if (schema_name in FAST_SCHEMAS and log_times.size
                and all(cd.channel.message_encoding == S.MESSAGE_ENCODING for cd in cds)):
            payloads = Payloads()
            for cd in cds:
                for block in cd.payloads.blocks():
                    payloads.add_block(*block)
            try:   # only what is used below (the stamps, the field, the rate): an Imu decoded whole is 37 float64 each
                d = decode(schema_name, payloads, fields=_INFO_FIELDS.get(schema_name, ()))
            except ValueError as exc:
                detail = (str(exc).splitlines() or [""])[0][:300]
                warnings.append(f"topic {topic!r}: cannot decode as {schema_name} ({detail}); timing from log_time")
            else:
                stamps = np.where(d["stamp_ns"] == 0, log_times, d["stamp_ns"])
                entry["stamp_source"] = "header"
                decoded[topic] = d
                if schema_name == S.MAGNETIC_FIELD:
                    entry["nan_count"] = int(np.any(np.isnan(d["magnetic_field"]), axis=1).sum())
        entry.update(_timing(stamps))
        for key in ("rate_hz", "median_period_s", "largest_gap_s"):
            entry[key] = _finite_or_none(entry[key])
        topics[topic] = entry

    roles: dict = {}
    for role in ("gyro", "mag", "gnss"):
        try:
            roles[role] = find_role_topic(scan, role, required=False)
        except LogError as exc:              # two candidates: read_log needs the topic argument
            roles[role] = None
            warnings.append(str(exc))
            continue
        if roles[role] is None and role != "gnss":
            arg = "imu_topic" if role == "gyro" else "mag_topic"
            warnings.append(f"no {role} topic found: read_log needs one (or {arg}=)")
    units: dict = {"mag_median_T": None, "mag_median_uT": None, "gyro_p99_rad_s": None, "gyro_median_rad_s": None,
                   "gyro_saturated_count": None, "gyro_saturation_level_rad_s": None}
    mag_topic = roles["mag"]
    if mag_topic in decoded and "magnetic_field" in decoded[mag_topic]:
        median = mag_median_T(decoded[mag_topic]["magnetic_field"])
        units["mag_median_T"] = median
        units["mag_median_uT"] = median * 1e6 if median is not None else None
        meta = scan.metadata_dict().get("orbit") or {}
        orbit = Orbit(meta["tle_line1"], meta["tle_line2"]) if {"tle_line1", "tle_line2"} <= set(meta) else None
        w = mag_units_warning(mag_topic, median, orbit)
        if w:
            warnings.append(w)
    gyro_topic = roles["gyro"]
    if gyro_topic in decoded and "angular_velocity" in decoded[gyro_topic]:
        omega = decoded[gyro_topic]["angular_velocity"]
        units["gyro_p99_rad_s"] = gyro_p99_rad_s(omega)
        ok = valid_rows(omega)
        if ok.any():
            units["gyro_median_rad_s"] = float(np.median(np.linalg.norm(omega[ok], axis=1)))
        warnings.extend(gyro_units_warnings(gyro_topic, omega))
        n_sat, level = saturation(omega)
        units["gyro_saturated_count"], units["gyro_saturation_level_rad_s"] = n_sat, level
        if n_sat:
            warnings.append(f"topic {gyro_topic!r}: {n_sat} samples ({100.0 * n_sat / len(omega):.2g} %) at a clip "
                            f"level ({math.degrees(level):.4g} deg/s): the gyro saturated there (fusion run widens "
                            f"its covariance across them)")
    firsts = [e["first_stamp_ns"] for e in topics.values() if e["first_stamp_ns"] is not None]
    lasts = [e["last_stamp_ns"] for e in topics.values() if e["last_stamp_ns"] is not None]
    start, end = (min(firsts), max(lasts)) if firsts else (None, None)
    return {
        "file": scan.path,
        "size_bytes": scan.size_bytes,
        "profile": scan.header.profile if scan.header else None,
        "library": scan.header.library if scan.header else None,
        "truncated": scan.truncated,
        "summary_missing": not scan.footer,
        "span": {"start_ns": start, "end_ns": end, "start_utc": _iso_utc(start), "end_utc": _iso_utc(end),
                 "duration_s": (end - start) * 1e-9 if firsts else 0.0},
        "topics": topics,
        "roles": roles,
        "units": units,
        "metadata": scan.metadata_dict(),
        "warnings": warnings,
    }


def _fmt(x, spec: str) -> str:
    return "-" if x is None else format(x, spec)


def _table(header: list[str], rows: list[list[str]], right: set) -> list[str]:
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h) for i, h in enumerate(header)]
    def line(cells):
        return "  ".join(c.rjust(w) if i in right else c.ljust(w) for i, (c, w) in enumerate(zip(cells, widths))).rstrip()
    return [line(header), line(["-" * w for w in widths])] + [line(r) for r in rows]


def format_info(info: dict, *, max_value_chars: int = 60) -> str:
    """``log_info``'s dict as plain text (aligned columns, no colour: readable without a TTY)."""
    lines = [f"file:     {info['file']} ({info['size_bytes']} bytes)",
             f"profile:  {info['profile'] or '-'}   library: {info['library'] or '-'}"
             + ("   TRUNCATED" if info["truncated"] else "") + ("   (no summary)" if info["summary_missing"] else "")]
    span = info["span"]
    lines.append(f"span:     {span['start_utc'] or '-'} .. {span['end_utc'] or '-'}  ({span['duration_s']:.3f} s)")
    lines.append("")
    start = span["start_ns"]
    rows = []
    for topic, e in info["topics"].items():
        first = None if e["first_stamp_ns"] is None or start is None else (e["first_stamp_ns"] - start) * 1e-9
        last = None if e["last_stamp_ns"] is None or start is None else (e["last_stamp_ns"] - start) * 1e-9
        rows.append([topic, e["schema"] or "-", str(e["count"]), _fmt(e["rate_hz"], ".2f"), _fmt(first, ".3f"),
                     _fmt(last, ".3f"), _fmt(e["largest_gap_s"], ".3f"), str(e["gaps"]),
                     str(e["nan_count"]) if "nan_count" in e else "-", e["stamp_source"]])
    lines += _table(["topic", "schema", "messages", "rate Hz", "first s", "last s", "max gap s", "gaps>5x",
                     "NaN", "time"], rows, right={2, 3, 4, 5, 6, 7, 8})
    lines.append("")
    roles = info["roles"]
    lines.append("roles:    " + "   ".join(f"{r}={roles.get(r) or '-'}" for r in ("gyro", "mag", "gnss")))
    u = info["units"]
    lines.append(f"units:    mag median |B| = {_fmt(u['mag_median_uT'], '.4g')} uT"
                 f"   gyro |omega| median = {_fmt(u['gyro_median_rad_s'], '.4g')} rad/s,"
                 f" p99 = {_fmt(u['gyro_p99_rad_s'], '.4g')} rad/s")
    if info["metadata"]:
        lines.append("metadata:")
        for name, values in info["metadata"].items():
            items = []
            for k, v in values.items():
                v = v.replace("\n", "\\n")
                items.append(f"{k}={v if len(v) <= max_value_chars else v[:max_value_chars] + '...'}")
            lines.append(f"  {name}: " + ", ".join(items))
    if info["warnings"]:
        lines.append("warnings:")
        lines += [f"  - {w}" for w in info["warnings"]]
    return "\n".join(lines) + "\n"
