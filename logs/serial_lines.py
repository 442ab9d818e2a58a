"""Line formats of a live serial stream (``fusion live --serial``): one text line -> one gyro + magnetometer
sample in SI units. Knows nothing about ports or clocks (``fusion/live/serial.py`` does).

- ``thesis``: the thesis firmware's printf line, parsed by ``logs.importers.serial.parse_line`` (the same
  regular expression as ``fusion import serial``): the ``Z: f`` printf bug gives a NaN z rate (an error
  unless ``gyro_z_fill_deg_s`` is given), the magnetometer values labelled mG are the HMC5883L's raw
  counts (1090 LSB/gauss, register B = 0x20) unless ``mag_units='mG'``, the rates are deg/s.
- ``csv``: a header line naming the columns and their units, then one comma-separated sample a line::

      t_s,gx_rad_s,gy_rad_s,gz_rad_s,mx_T,my_T,mz_T
      0.050,0.0012,-0.0031,0.0004,2.31e-5,-4.1e-6,3.87e-5

  Columns ``gx gy gz`` (units ``rad_s`` or ``deg_s``) and ``mx my mz`` (``T``, ``uT``, ``nT``, ``gauss``,
  ``mG``) are required, in any order; others (a device time ``t_s``, a temperature, ...) are ignored:
  samples are stamped on arrival with the host clock. A header may come again at any time (a device
  reset reprints it) and replaces the previous one; a data line before any header is malformed.

``LineParser.parse`` never raises on bad input: it returns ``OK``, ``BLANK``, ``HEADER`` or
``MALFORMED``; the one error is the thesis's ``Z: f`` without a fill value (``GyroZMissing``), since
without a z rate no sample can be integrated.
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np

from fusion.errors import ConfigError, LogError

from .importers.serial import (EXPECTED, HMC5883L_LSB_PER_GAUSS, MAG_UNITS, T_PER_GAUSS, T_PER_MILLIGAUSS,
                               parse_line)

FORMATS = ("thesis", "csv")
OK, BLANK, HEADER, MALFORMED = "ok", "blank", "header", "malformed"
GYRO_UNITS_RAD_S = {"rad_s": 1.0, "deg_s": math.pi / 180.0}
MAG_UNITS_T = {"T": 1.0, "uT": 1e-6, "nT": 1e-9, "gauss": T_PER_GAUSS, "mG": T_PER_MILLIGAUSS}
CSV_GYRO = ("gx", "gy", "gz")
CSV_MAG = ("mx", "my", "mz")
CSV_EXAMPLE = "t_s,gx_rad_s,gy_rad_s,gz_rad_s,mx_T,my_T,mz_T"


class GyroZMissing(LogError):
    """The thesis firmware printed ``Z: f`` and no ``--gyro-z-fill`` was given."""


@dataclass(frozen=True)
class ParsedLine:
    kind: str                                   # OK | BLANK | HEADER | MALFORMED
    omega_body_rad_s: Optional[tuple] = None       # (x, y, z) rad/s, plain floats
    b_body_T: Optional[tuple] = None               # (x, y, z) T
    gyro_z_filled: bool = False                 # the z rate was the firmware's 'f', replaced by the fill


class ThesisLines:
    """The thesis firmware's line (module docstring)."""

    name = "thesis"
    sensor_profile = {"gyro": "mpu6050", "mag": "hmc5883l"}

    def __init__(self, mag_units: str = "counts", gyro_z_fill_deg_s: Optional[float] = None):
        if mag_units not in MAG_UNITS:
            raise ConfigError(f"--mag-units: expected one of {MAG_UNITS}, got {mag_units!r}")
        if gyro_z_fill_deg_s is not None and not math.isfinite(gyro_z_fill_deg_s):
            raise ConfigError(f"--gyro-z-fill: expected a rate in deg/s, got {gyro_z_fill_deg_s!r}")
        self.mag_units = mag_units
        self.gyro_z_fill_deg_s = gyro_z_fill_deg_s
        self._mag_scale_T = (T_PER_GAUSS / HMC5883L_LSB_PER_GAUSS) if mag_units == "counts" else T_PER_MILLIGAUSS
        self.units = ("gyro deg/s -> rad/s; magnetometer " +
                      ("HMC5883L raw counts (labelled mG) / 1090 LSB/gauss * 1e-4 T/gauss" if mag_units == "counts"
                       else "mG as labelled, * 1e-7 T/mG"))

    def parse(self, line: str) -> ParsedLine:
        if not line.strip():
            return ParsedLine(BLANK)
        v = parse_line(line)
        if v is None:
            return ParsedLine(MALFORMED)
        mx, my, mz, gx, gy, gz = v
        filled = False
        if math.isnan(gz):
            if self.gyro_z_fill_deg_s is None:
                raise GyroZMissing(
                    "the firmware prints the z rate as 'Z: f' (its format string misses a %): expected a number; "
                    "pass --gyro-z-fill 0 (assumes no rotation about z: the attitude about body z is then held by "
                    "the magnetometer alone)")
            gz, filled = self.gyro_z_fill_deg_s, True
        # plain floats, no numpy per line: a board's line is parsed by the reader thread between two reads,
        # on the path of its latency (the session makes the arrays once per block); math.radians multiplies
        # by the same pi / 180 as np.radians
        s = self._mag_scale_T
        omega = (math.radians(gx), math.radians(gy), math.radians(gz))
        b = (mx * s, my * s, mz * s)
        if not all(map(math.isfinite, omega + b)):
            return ParsedLine(MALFORMED)
        return ParsedLine(OK, omega, b, filled)

    @staticmethod
    def expected() -> str:
        return EXPECTED


class CsvLines:
    """A header naming columns and units, then comma-separated samples (module docstring)."""

    name = "csv"
    sensor_profile = {"gyro": "serial-csv", "mag": "serial-csv"}   # unknown sensor: stock profiles stand in

    def __init__(self):
        self.columns: Optional[dict] = None     # role -> (index, scale to SI)
        self.header: Optional[str] = None
        self.units = "from the header"
        self.headers_seen = 0

    @staticmethod
    def _header(fields: list[str]) -> Optional[dict]:
        cols = {}
        for i, f in enumerate(fields):
            name, _, unit = f.strip().partition("_")
            if name in CSV_GYRO:
                if unit not in GYRO_UNITS_RAD_S:
                    raise LogError(f"csv header column {f.strip()!r}: expected a gyro unit "
                                   f"{'|'.join(GYRO_UNITS_RAD_S)}, got {unit!r}")
                cols[name] = (i, GYRO_UNITS_RAD_S[unit])
            elif name in CSV_MAG:
                if unit not in MAG_UNITS_T:
                    raise LogError(f"csv header column {f.strip()!r}: expected a magnetometer unit "
                                   f"{'|'.join(MAG_UNITS_T)}, got {unit!r}")
                cols[name] = (i, MAG_UNITS_T[unit])
        missing = [c for c in CSV_GYRO + CSV_MAG if c not in cols]
        if missing and len(missing) < 6:
            raise LogError(f"csv header {','.join(fields)!r}: expected columns {', '.join(CSV_GYRO + CSV_MAG)} "
                           f"with units (e.g. {CSV_EXAMPLE!r}), got none for {', '.join(missing)}")
        return cols if not missing else None

    def parse(self, line: str) -> ParsedLine:
        text = line.strip()
        if not text:
            return ParsedLine(BLANK)
        fields = text.split(",")
        if any(c.isalpha() and c not in "eE" for c in text.replace("nan", "").replace("inf", "")):
            try:
                cols = self._header(fields)
            except LogError:
                return ParsedLine(MALFORMED)      # a garbled header is noise, not a reason to stop
            if cols is None:
                return ParsedLine(MALFORMED)
            self.columns, self.header = cols, text
            self.headers_seen += 1
            self.units = "; ".join(f.strip() for f in fields)
            return ParsedLine(HEADER)
        if self.columns is None:
            return ParsedLine(MALFORMED)
        try:
            vals = [float(fields[self.columns[c][0]]) * self.columns[c][1] for c in CSV_GYRO + CSV_MAG]
        except (ValueError, IndexError):
            return ParsedLine(MALFORMED)
        if not all(map(math.isfinite, vals)) or len(fields) != self._width():
            return ParsedLine(MALFORMED)
        return ParsedLine(OK, tuple(vals[:3]), tuple(vals[3:]))

    def _width(self) -> int:
        return len(self.header.split(","))

    @staticmethod
    def expected() -> str:
        return f"a header such as {CSV_EXAMPLE!r}, then one comma-separated sample a line"


def line_parser(fmt: str, *, mag_units: str = "counts", gyro_z_fill_deg_s: Optional[float] = None):
    """The parser of ``--format`` ``fmt``."""
    if fmt == "thesis":
        return ThesisLines(mag_units=mag_units, gyro_z_fill_deg_s=gyro_z_fill_deg_s)
    if fmt == "csv":
        if gyro_z_fill_deg_s is not None:
            raise ConfigError("--gyro-z-fill: applies to --format thesis (its 'Z: f'), got it with --format csv")
        return CsvLines()
    raise ConfigError(f"--format: expected one of {', '.join(FORMATS)}, got {fmt!r}")
