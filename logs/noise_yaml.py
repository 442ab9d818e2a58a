"""The noise file (``fusion-noise/1``): a sensor's characterised noise model as YAML, read into the fields
of ``fusion.noise_file.NoiseModel`` and written from ``fusion.characterize`` results or a model.

The gyro keys are Kalibr's ``imu.yaml`` names, so a Kalibr file reads as a noise file (its
accelerometer keys are kept, its ``rostopic`` ignored) and ours can be handed to Kalibr:

======================================  ==================  ==========================================
key                                     unit                meaning
======================================  ==================  ==========================================
``update_rate``                         Hz                  gyro sample rate (Kalibr)
``gyroscope_noise_density``             rad/s/sqrt(Hz)      white rate noise = angle random walk N (Kalibr)
``gyroscope_random_walk``               rad/s^2/sqrt(Hz)    rate random walk K (Kalibr)
``accelerometer_noise_density``         m/s^2/sqrt(Hz)      (Kalibr; read, never written)
``accelerometer_random_walk``           m/s^3/sqrt(Hz)      (Kalibr; read, never written)
``gyroscope_*_per_axis``                as above            x, y, z values of the two above
``gyroscope_random_walk_status``        -                   per axis 'fit' or 'upper-bound'
``gyroscope_bias_instability_rad_s``    rad/s               Allan minimum / 0.664 (and ``_per_axis_``)
``gyroscope_bias_rad_s``                rad/s               [x, y, z] mean rate at rest of the record
``gyroscope_drift_deg_h``               deg/h               [x, y, z] angle accumulated per hour (thesis)
``magnetometer_update_rate_hz``         Hz                  magnetometer sample rate
``magnetometer_noise_density_T_sqrt_hz``  T/sqrt(Hz)        white noise density (and ``_per_axis_``)
``magnetometer_noise_sigma_T``          T                   per-sample std (and ``_per_axis_``)
``source``, ``*_sensor``                -                   where the numbers came from
======================================  ==================  ==========================================

Kalibr's convention, kept here: each scalar is the mean over the three axes (the estimator's noise
model is isotropic); the per-axis values are kept beside it. The values are the measured ones, not
inflated (Kalibr's users often multiply the Allan values by a safety factor for real data; do that in
the estimator config, not in the measurement record).

The writer is atomic (a temporary file in the target's folder, flushed and fsynced, then
``os.replace``) and writes floats as ``repr`` with a decimal point in the mantissa (PyYAML's YAML 1.1
resolver reads ``1e-05`` as a string). The reader is strict: a key it does not know, a value of the
wrong type or out of range raises ``ConfigError`` naming the file, the key, what was expected and
what arrived; numeric strings (``'1e-05'``, which PyYAML gives for such hand-written numbers) are
accepted as numbers.
"""
from __future__ import annotations

import difflib
import json
import math
from pathlib import Path
from typing import Optional, Sequence, Union

from fusion.atomic import atomic_write_text
from fusion.errors import ConfigError


FORMAT = "fusion-noise/1"
RW_STATUSES = ("fit", "upper-bound")

# key -> (kind, unit for messages and comments, NoiseModel field, comment). kinds: 'pos' (> 0),
# 'num' (any finite), 'vec3pos', 'vec3', 'status3', 'str'.
_KEYS: dict[str, tuple[str, str, Optional[str], str]] = {
    "format": ("str", "", None, "file format"),
    "source": ("str", "", "source", "the log the numbers came from"),
    "gyroscope_sensor": ("str", "", "gyro_sensor", "gyro profile / part"),
    "update_rate": ("pos", "Hz", "gyro_rate_hz", "gyro sample rate (Kalibr)"),
    "gyroscope_noise_density": ("pos", "rad/s/sqrt(Hz)", "gyro_noise_density_rad_s_sqrt_hz",
                                "white rate noise = angle random walk, mean of axes (Kalibr)"),
    "gyroscope_random_walk": ("pos", "rad/s^2/sqrt(Hz)", "gyro_random_walk_rad_s2_sqrt_hz",
                              "rate random walk, mean of axes (Kalibr)"),
    "gyroscope_noise_density_per_axis": ("vec3pos", "rad/s/sqrt(Hz)",
                                         "gyro_noise_density_per_axis_rad_s_sqrt_hz", "x, y, z"),
    "gyroscope_random_walk_per_axis": ("vec3pos", "rad/s^2/sqrt(Hz)",
                                       "gyro_random_walk_per_axis_rad_s2_sqrt_hz", "x, y, z"),
    "gyroscope_random_walk_status": ("status3", "", "gyro_random_walk_status",
                                     "x, y, z: 'upper-bound' = record too short to show the walk"),
    "gyroscope_bias_instability_rad_s": ("pos", "rad/s", "gyro_bias_instability_rad_s",
                                         "Allan minimum / 0.664, mean of axes"),
    "gyroscope_bias_instability_per_axis_rad_s": ("vec3pos", "rad/s", "gyro_bias_instability_per_axis_rad_s",
                                                  "x, y, z"),
    "gyroscope_bias_rad_s": ("vec3", "rad/s", "gyro_bias_rad_s", "x, y, z mean rate at rest (this record)"),
    "gyroscope_drift_deg_h": ("vec3", "deg/h", "gyro_drift_deg_h",
                              "x, y, z angle accumulated at rest per hour of record"),
    "accelerometer_noise_density": ("pos", "m/s^2/sqrt(Hz)", "accel_noise_density_m_s2_sqrt_hz", "(Kalibr)"),
    "accelerometer_random_walk": ("pos", "m/s^3/sqrt(Hz)", "accel_random_walk_m_s3_sqrt_hz", "(Kalibr)"),
    "rostopic": ("str", "", None, "(Kalibr; ignored)"),
    "magnetometer_sensor": ("str", "", "mag_sensor", "magnetometer profile / part"),
    "magnetometer_update_rate_hz": ("pos", "Hz", "mag_rate_hz", "magnetometer sample rate"),
    "magnetometer_noise_density_T_sqrt_hz": ("pos", "T/sqrt(Hz)", "mag_noise_density_T_sqrt_hz",
                                             "white noise density, mean of axes"),
    "magnetometer_noise_density_per_axis_T_sqrt_hz": ("vec3pos", "T/sqrt(Hz)",
                                                      "mag_noise_density_per_axis_T_sqrt_hz", "x, y, z"),
    "magnetometer_noise_sigma_T": ("pos", "T", "mag_noise_sigma_T", "per-sample std, mean of axes"),
    "magnetometer_noise_sigma_per_axis_T": ("vec3pos", "T", "mag_noise_sigma_per_axis_T", "x, y, z"),
}
_NOISE_KEYS = ("gyroscope_noise_density", "gyroscope_random_walk", "gyroscope_noise_density_per_axis",
               "gyroscope_random_walk_per_axis", "magnetometer_noise_sigma_T",
               "magnetometer_noise_sigma_per_axis_T", "magnetometer_noise_density_T_sqrt_hz",
               "magnetometer_noise_density_per_axis_T_sqrt_hz")
# scalar = mean of the per-axis list when a file gives only the list
_MEAN_OF = {"gyroscope_noise_density": "gyroscope_noise_density_per_axis",
            "gyroscope_random_walk": "gyroscope_random_walk_per_axis",
            "gyroscope_bias_instability_rad_s": "gyroscope_bias_instability_per_axis_rad_s",
            "magnetometer_noise_density_T_sqrt_hz": "magnetometer_noise_density_per_axis_T_sqrt_hz",
            "magnetometer_noise_sigma_T": "magnetometer_noise_sigma_per_axis_T"}


# ----------------------------------------------------------------------------- writing

def _num(v: float) -> str:
    """repr of a finite float with a '.' in the mantissa (PyYAML's YAML 1.1 float rule)."""
    s = repr(float(v))
    mant, e, exp = s.partition("e")
    if "." not in mant:
        mant += ".0"
    return mant + e + exp


def _value_text(kind: str, v) -> str:
    if kind == "str":
        return json.dumps(str(v), ensure_ascii=False)
    if kind == "status3":
        return "[" + ", ".join(str(x) for x in v) + "]"
    if kind in ("vec3", "vec3pos"):
        return "[" + ", ".join(_num(x) for x in v) + "]"
    return _num(v)


def _entries_from_result(res: dict) -> dict:
    ch = res.get("channel") if isinstance(res, dict) else None
    if ch == "gyro":
        need = ("rate_hz", "noise_density_rad_s_sqrt_hz", "rate_random_walk_rad_s2_sqrt_hz",
                "bias_instability_rad_s", "bias_rad_s", "drift_deg_h", "rw_status")
    elif ch == "mag":
        need = ("rate_hz", "noise_density_T_sqrt_hz", "noise_sigma_T")
    else:
        raise ConfigError(f"write_noise_file: expected characterize results with channel 'gyro' or 'mag', "
                          f"got {type(res).__name__} with channel {ch!r}")
    missing = [k for k in need if k not in res]
    if missing:
        raise ConfigError(f"write_noise_file: {ch} result lacks keys {missing}; expected the dict "
                          f"fusion.characterize.characterize returns")

    def mean(xs):
        return sum(float(x) for x in xs) / len(xs)

    if ch == "gyro":
        return {
            "gyroscope_sensor": res.get("sensor_profile", ""),
            "update_rate": res["rate_hz"],
            "gyroscope_noise_density": mean(res["noise_density_rad_s_sqrt_hz"]),
            "gyroscope_random_walk": mean(res["rate_random_walk_rad_s2_sqrt_hz"]),
            "gyroscope_noise_density_per_axis": res["noise_density_rad_s_sqrt_hz"],
            "gyroscope_random_walk_per_axis": res["rate_random_walk_rad_s2_sqrt_hz"],
            "gyroscope_random_walk_status": res["rw_status"],
            "gyroscope_bias_instability_rad_s": mean(res["bias_instability_rad_s"]),
            "gyroscope_bias_instability_per_axis_rad_s": res["bias_instability_rad_s"],
            "gyroscope_bias_rad_s": res["bias_rad_s"],
            "gyroscope_drift_deg_h": res["drift_deg_h"],
        }
    return {
        "magnetometer_sensor": res.get("sensor_profile", ""),
        "magnetometer_update_rate_hz": res["rate_hz"],
        "magnetometer_noise_density_T_sqrt_hz": mean(res["noise_density_T_sqrt_hz"]),
        "magnetometer_noise_density_per_axis_T_sqrt_hz": res["noise_density_T_sqrt_hz"],
        "magnetometer_noise_sigma_T": mean(res["noise_sigma_T"]),
        "magnetometer_noise_sigma_per_axis_T": res["noise_sigma_T"],
    }


def noise_file_text(result: Union[dict, Sequence[dict]]) -> str:
    """The YAML text ``write_noise_file`` writes for one characterize result or several (at most one
    per channel)."""
    results = [result] if isinstance(result, dict) else list(result)
    if not results:
        raise ConfigError("write_noise_file: expected at least one characterize result, got none")
    channels = [r.get("channel") if isinstance(r, dict) else None for r in results]
    if len(set(channels)) != len(channels):
        raise ConfigError(f"write_noise_file: expected at most one result per channel, got channels {channels}")
    entries: dict = {"format": FORMAT,
                     "source": "; ".join(dict.fromkeys(str(r.get("source", "")) for r in results))}
    for r in results:
        entries.update(_entries_from_result(r))
    return _entries_text(entries, "Measured values, not inflated.")


def _entries_text(entries: dict, what: str) -> str:
    for key, v in entries.items():
        _check_value(key, v, "(result)")
    lines = ["# Sensor noise model (fusion.characterize -> fusion.noise_file). SI units, stated per key.",
             "# Kalibr imu.yaml names for the gyro; each scalar is the mean over the x, y, z axes (Kalibr's",
             f"# convention), the per-axis values follow. {what}",
             "# Use: fusion run --noise FILE (estimator noise) and fusion simulate --noise FILE (sensor)."]
    for key, v in entries.items():
        kind, unit, _, what = _KEYS[key]
        lines.append("")
        lines.append(f"# {'[' + unit + '] ' if unit else ''}{what}")
        lines.append(f"{key}: {_value_text(kind, v)}")
    return "\n".join(lines) + "\n"


def noise_model_text(model) -> str:
    """The YAML text of a ``fusion.noise_file.NoiseModel``'s present values (a sensor's known
    specification, e.g. a simulator's truth, rather than a ``characterize`` result); ``write_noise_model``
    writes it."""
    entries: dict = {"format": FORMAT}
    for key, (_, _, attr, _) in _KEYS.items():
        v = getattr(model, attr) if attr else None
        if v is not None and v != "":
            entries[key] = v
    if len(entries) == 1 or all(k in ("format", "source") or k.endswith("_sensor") for k in entries):
        raise ConfigError("write_noise_model: expected a NoiseModel with at least one noise value, got none")
    return _entries_text(entries, "A sensor's specified values (see source), not measured here.")


def write_noise_model(path, model) -> None:
    """Write ``model`` (a ``fusion.noise_file.NoiseModel``) as a noise file, atomically (as ``write_noise_file``)."""
    atomic_write_text(path, noise_model_text(model), "noise file")


def write_noise_file(path, result: Union[dict, Sequence[dict]]) -> None:
    """Write the noise file for one ``characterize`` result or a sequence of them (gyro and/or mag),
    atomically (``fusion.atomic``: a temporary file in the target's folder, fsynced, then ``os.replace``)."""
    atomic_write_text(path, noise_file_text(result), "noise file")


# ----------------------------------------------------------------------------- reading

def _as_number(v):
    if isinstance(v, bool):
        return None
    if isinstance(v, (int, float)):
        return float(v)
    if isinstance(v, str):
        try:
            return float(v.strip())
        except ValueError:
            return None
    return None


def _check_value(key: str, v, where: str):
    kind, unit, _, _ = _KEYS[key]
    u = f" [{unit}]" if unit else ""
    if kind == "str":
        if not isinstance(v, str):
            raise ConfigError(f"noise file {where}: key {key!r}: expected a string, got {v!r}")
        return v
    if kind in ("pos", "num"):
        x = _as_number(v)
        if x is None or not math.isfinite(x) or (kind == "pos" and not x > 0):
            what = "a finite number > 0" if kind == "pos" else "a finite number"
            raise ConfigError(f"noise file {where}: key {key!r}: expected {what}{u}, got {v!r}")
        return x
    if kind == "status3":
        if not (isinstance(v, (list, tuple)) and len(v) == 3 and all(s in RW_STATUSES for s in v)):
            raise ConfigError(f"noise file {where}: key {key!r}: expected 3 of {list(RW_STATUSES)} (x, y, z), "
                              f"got {v!r}")
        return tuple(str(s) for s in v)
    xs = [_as_number(x) for x in v] if isinstance(v, (list, tuple)) else None
    ok = xs is not None and len(xs) == 3 and all(x is not None and math.isfinite(x) for x in xs)
    if ok and kind == "vec3pos":
        ok = all(x > 0 for x in xs)
    if not ok:
        what = "3 finite numbers > 0" if kind == "vec3pos" else "3 finite numbers"
        raise ConfigError(f"noise file {where}: key {key!r}: expected a list of {what}{u} (x, y, z), got {v!r}")
    return tuple(xs)


def read_noise_fields(path) -> dict:
    """Read and validate a noise file (ours or a Kalibr ``imu.yaml``): the ``NoiseModel`` fields it gives
    (``path`` included); ``fusion.noise_file.read_noise_file`` makes the model of them."""
    import yaml

    where = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise ConfigError(f"noise file {where}: expected a readable UTF-8 YAML file, got "
                          f"{type(e).__name__}: {getattr(e, 'strerror', None) or e}") from None
    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        at = f" at line {mark.line + 1}, column {mark.column + 1}" if mark is not None else ""
        problem = getattr(e, "problem", None) or type(e).__name__
        raise ConfigError(f"noise file {where}: expected YAML, got a syntax error{at} ({problem})") from None
    if not isinstance(doc, dict):
        raise ConfigError(f"noise file {where}: expected a mapping of keys to values, got "
                          f"{type(doc).__name__} {doc!r:.60}")
    fields = {}
    for key, v in doc.items():
        if not isinstance(key, str) or key not in _KEYS:
            near = difflib.get_close_matches(str(key), list(_KEYS), n=1)
            hint = f" (did you mean {near[0]!r}?)" if near else f"; known keys: {', '.join(_KEYS)}"
            raise ConfigError(f"noise file {where}: unknown key {key!r}{hint}")
        if key == "format":
            if v != FORMAT:
                raise ConfigError(f"noise file {where}: key 'format': expected {FORMAT!r}, got {v!r}")
            continue
        value = _check_value(key, v, where)
        if _KEYS[key][2] is not None:
            fields[_KEYS[key][2]] = value
    for scalar, per_axis in _MEAN_OF.items():
        f_s, f_a = _KEYS[scalar][2], _KEYS[per_axis][2]
        if f_s not in fields and f_a in fields:
            fields[f_s] = sum(fields[f_a]) / 3.0
    if not any(k in doc for k in _NOISE_KEYS):
        raise ConfigError(f"noise file {where}: expected at least one noise value "
                          f"({', '.join(_NOISE_KEYS[:2])}, magnetometer_noise_sigma_T, ...), got keys {sorted(doc)}")
    return dict(path=where, **fields)

