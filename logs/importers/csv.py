"""A delimited text file with an explicit unit per column -> the log contract (converted to SI).

``columns`` names the file's columns in order, each ``name:unit`` (``-`` or ``skip`` ignores a column)::

    t:s,gx:rad/s,gy:rad/s,gz:rad/s,mx:uT,my:uT,mz:uT[,ax:m/s2,ay:m/s2,az:m/s2]

Required: ``t``, ``gx gy gz``, ``mx my mz``; optional: ``ax ay az`` (all three or none). Every row is one
gyro and one magnetometer sample at ``t``. Accepted units (``UNITS``): time s, ms, us, ns; rate rad/s,
deg/s, mrad/s; field T, mT, uT, nT, G, mG; specific force m/s2 (m/s^2), g (9.80665 m/s^2), mg. An unknown
unit raises ConfigError listing the accepted ones.

Time: values from 946684800 s (2000-01-01) on are taken as Unix time (UTC); smaller ones as seconds since
the start, added to ``start_utc`` (default ``DEFAULT_START_UTC``, recorded). ``start_utc`` given with Unix
times is an error (ambiguous). Times must increase strictly.

Parsing: the delimiter is ``,`` ``;`` tab or whitespace, detected from the first data line (or given).
Lines starting with ``#`` and leading lines whose first field is not a number (a header) are skipped and
counted. An empty field or ``nan`` is NaN ("not measured": the estimators skip NaN magnetometer rows and
drop NaN gyro rows). Anything else that is not a number, or a row with the wrong number of fields, raises
LogError naming the file, the line, the column and what was expected.
"""
from __future__ import annotations

import math
import os
import re
from typing import Optional

import numpy as np

from fusion.constants import G0_M_S2
from fusion.errors import ConfigError, LogError
from fusion.types import Measurements, Site

from . import Imported, check_imported, format_utc, parse_utc_ns

DEFAULT_START_UTC = "2026-06-01T00:00:00Z"
UNIX_2000_S = 946_684_800.0
UNITS: dict[str, dict[str, float]] = {
    "time": {"s": 1.0, "ms": 1e-3, "us": 1e-6, "ns": 1e-9},
    "rate": {"rad/s": 1.0, "deg/s": math.pi / 180.0, "mrad/s": 1e-3},
    "field": {"T": 1.0, "mT": 1e-3, "uT": 1e-6, "nT": 1e-9, "G": 1e-4, "mG": 1e-7},
    "accel": {"m/s2": 1.0, "m/s^2": 1.0, "g": G0_M_S2, "mg": G0_M_S2 * 1e-3},
}
KINDS = {"t": "time", "gx": "rate", "gy": "rate", "gz": "rate", "mx": "field", "my": "field", "mz": "field",
         "ax": "accel", "ay": "accel", "az": "accel"}
SKIP = ("-", "skip")
REQUIRED = ("t", "gx", "gy", "gz", "mx", "my", "mz")


def parse_columns(spec: str) -> list[tuple[Optional[str], float, str]]:
    """``name:unit,...`` -> [(name or None for skipped, SI factor, unit)] (module docstring)."""
    out: list = []
    seen = set()
    for i, item in enumerate(str(spec).split(","), start=1):
        item = item.strip()
        if item in SKIP:
            out.append((None, 1.0, ""))
            continue
        if ":" not in item:
            raise ConfigError(f"--columns item {i} {item!r}: expected NAME:UNIT (e.g. gx:deg/s) or '-' to skip")
        name, unit = (x.strip() for x in item.split(":", 1))
        if name not in KINDS:
            raise ConfigError(f"--columns item {i}: unknown column name {name!r}; expected one of {sorted(KINDS)} or '-'")
        if name in seen:
            raise ConfigError(f"--columns: column {name!r} given twice")
        seen.add(name)
        units = UNITS[KINDS[name]]
        if unit not in units:
            raise ConfigError(f"--columns {name}:{unit}: unknown {KINDS[name]} unit {unit!r}; accepted: "
                              f"{', '.join(units)}")
        out.append((name, units[unit], unit))
    missing = [n for n in REQUIRED if n not in seen]
    if missing:
        raise ConfigError(f"--columns: expected columns {list(REQUIRED)} (ax, ay, az optional), missing {missing}")
    acc = [n for n in ("ax", "ay", "az") if n in seen]
    if acc and len(acc) != 3:
        raise ConfigError(f"--columns: expected all of ax, ay, az or none, got {acc}")
    return out


def _splitter(line: str, delimiter: Optional[str]):
    if delimiter is not None:
        d = "\t" if delimiter in ("\\t", "tab") else delimiter
        return lambda s: s.split(d)
    for d in (",", ";", "\t"):
        if d in line:
            return lambda s, d=d: s.split(d)
    return lambda s: re.split(r"\s+", s.strip())


def _is_number(text: str) -> bool:
    try:
        float(text)
        return True
    except ValueError:
        return False


def read_csv(path, columns: str, *, start_utc: Optional[str] = None, site: Optional[Site] = None,
             delimiter: Optional[str] = None) -> Imported:
    """Read a delimited text file with explicit column units (module docstring)."""
    cols = parse_columns(columns)
    name = os.fspath(path)
    if not os.path.exists(name):
        raise LogError(f"{name}: expected a delimited text file, got no such file")
    with open(name, "r", encoding="utf-8", errors="replace", newline="") as fh:
        lines = fh.read().splitlines()
    split = None
    header = comments = 0
    data: list[list[float]] = []
    line_of: list[int] = []
    n_nan = 0
    for lineno, line in enumerate(lines, start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            comments += 1
            continue
        if split is None:
            split = _splitter(s, delimiter)
        fields = [f.strip() for f in split(s)]
        if not data and not _is_number(fields[0]):
            header += 1
            continue
        if len(fields) != len(cols):
            raise LogError(f"{name}:{lineno}: expected {len(cols)} fields ({columns}), got {len(fields)}: {s[:80]!r}")
        row = []
        for j, (text, (cname, factor, unit)) in enumerate(zip(fields, cols), start=1):
            if cname is None:
                continue
            if text == "" or text.lower() == "nan":
                row.append(math.nan)
                n_nan += 1
                continue
            try:
                row.append(float(text) * factor)
            except ValueError:
                raise LogError(f"{name}:{lineno}: column {j} ({cname}, {unit}): expected a number, got {text!r}") from None
        data.append(row)
        line_of.append(lineno)
    if not data:
        raise LogError(f"{name}: expected data rows ({columns}), got none ({header} header and {comments} comment lines)")
    names = [c[0] for c in cols if c[0] is not None]
    a = np.asarray(data, dtype=float)
    col = {n: a[:, i] for i, n in enumerate(names)}
    t_s = col["t"]
    bad_t = np.nonzero(~np.isfinite(t_s))[0]
    if len(bad_t):
        raise LogError(f"{name}:{line_of[bad_t[0]]}: column t: expected a time, got an empty field or nan")
    absolute = float(t_s[0]) >= UNIX_2000_S
    if absolute and start_utc is not None:
        raise ConfigError(f"--start-utc: the times of {name} are already Unix times (first {t_s[0]:.3f} s); "
                          f"expected relative times with --start-utc, or no --start-utc")
    t0_ns = 0 if absolute else parse_utc_ns(start_utc if start_utc is not None else DEFAULT_START_UTC)
    # integer nanoseconds: whole seconds and the fraction separately (float64 Unix seconds keep ~0.2 us)
    whole = np.floor(t_s)
    t_ns = t0_ns + whole.astype(np.int64) * 1_000_000_000 + np.rint((t_s - whole) * 1e9).astype(np.int64)
    d = np.diff(t_ns)
    if np.any(d <= 0):
        i = int(np.nonzero(d <= 0)[0][0])
        raise LogError(f"{name}:{line_of[i + 1]}: column t: expected times increasing strictly, got "
                       f"{t_s[i + 1]!r} after {t_s[i]!r} (line {line_of[i]})")
    omega = np.column_stack([col["gx"], col["gy"], col["gz"]])
    b = np.column_stack([col["mx"], col["my"], col["mz"]])
    accel = np.column_stack([col["ax"], col["ay"], col["az"]]) if "ax" in col else None
    record = {"importer": "csv", "source": os.path.basename(name), "columns": columns,
              "rows": str(len(a)), "header_lines": str(header), "comment_lines": str(comments),
              "nan_fields": str(n_nan),
              "time_source": "Unix times in column t" if absolute else
              ("option --start-utc + relative t" if start_utc is not None else
               f"default start {DEFAULT_START_UTC} + relative t (the file carries no date)"),
              "site_source": "option --site" if site is not None else "none (pass --site to fusion run)",
              "units": "converted to rad/s, T, m/s^2 as given in --columns",
              "body_frame": "the file's axes", "reference_frame": "choose at run time"}
    meas = Measurements(gyro_t_ns=t_ns, omega_body_rad_s=np.ascontiguousarray(omega), mag_t_ns=t_ns.copy(),
                        b_body_T=np.ascontiguousarray(b), accel_body_m_s2=accel, site=site, source=name)
    warnings = check_imported(name, meas)
    if site is None:
        warnings.append("no --site: `fusion run` needs --site LAT,LON,ALT_M for the reference field")
    record["start_utc"] = format_utc(int(t_ns[0]))
    return Imported(meas, record, [], warnings)
