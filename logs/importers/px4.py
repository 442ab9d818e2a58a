"""PX4 ULog -> the log contract (pyulog), with the onboard EKF2 estimates as reference topics.

Topics read (instance ``multi_id == 0`` of each, as PX4's own tools do):

- ``sensor_combined``: ``gyro_rad[0..2]`` rad/s at ``timestamp`` (the gyro sample time) -> ``/imu``
  ``angular_velocity``; ``accelerometer_m_s2[0..2]`` (specific force, m/s^2) -> ``linear_acceleration``
  (its own sample time is ``timestamp + accelerometer_timestamp_relative``, a few ms away; kept on the
  gyro stamp). Old logs (before PX4 v1.10 or so) also carry ``magnetometer_ga[0..2]`` here.
- ``vehicle_magnetometer``: ``magnetometer_ga[0..2]`` gauss -> tesla (x 1e-4) at ``timestamp_sample``
  (else ``timestamp``) -> ``/mag``; without it, ``sensor_combined.magnetometer_ga`` at
  ``timestamp + magnetometer_timestamp_relative``.
- ``vehicle_gps_position`` (else ``sensor_gps``): fixes with ``fix_type >= 3`` -> ``/gnss`` NavSatFix
  (``latitude_deg`` / ``longitude_deg`` / ``altitude_ellipsoid_m``, or the older integer ``lat`` / ``lon``
  in 1e-7 deg and ``alt_ellipsoid`` in mm; MSL altitude only when no ellipsoid height is logged, recorded).
- ``vehicle_attitude``: ``q[0..3]`` (Hamilton w, x, y, z, body FRD -> NED) -> ``/px4/attitude``
  geometry_msgs/QuaternionStamped, frame_id 'ned' (EKF2's estimate: a reference, not truth).
- ``estimator_sensor_bias``: ``gyro_bias[0..2]`` rad/s -> ``/px4/gyro_bias`` Vector3Stamped (body);
  else ``estimator_states.states[10..12]``: rad/s in PX4 >= v1.14; older EKF2 kept a delta-angle bias
  (rad per filter step), divided here by the filter period ``EKF2_PREDICT_US`` (default 10 ms) when
  ``ver_sw_release`` says < v1.14 (recorded in the ``import`` record; a log without a version is taken
  as rad/s, with a warning).
- ``vehicle_attitude_groundtruth`` (simulated logs): ``q`` -> ``/truth/attitude`` (frame 'ned').

Frames: PX4's body frame is FRD (x forward, y right, z down) and its navigation frame NED; our
``R_ned_body`` with body = FRD is then exactly PX4's ``q``. The accelerometer reads about
[0, 0, -9.8] at rest (specific force points up = -z).

Time: PX4 stamps are microseconds since boot. The UTC epoch added to them is, in this order,
``start_utc`` (the ``--start-utc`` option: the first sample's UTC time), the GPS time (median of
``time_utc_usec - timestamp`` over the GPS messages that carry one), or the ULog header's start time
when it is itself a plausible UTC epoch (SITL logs count from the Unix epoch). Without any of them
LogError asks for ``--start-utc``. The choice is recorded (``time_source``). Samples whose stamp does
not increase are dropped and counted.
"""
from __future__ import annotations

import os
from typing import Optional

import numpy as np

from fusion.errors import LogError
from fusion.types import GnssTrack, Measurements, Site, Truth

from . import (ExtraTopic, Imported, S, check_imported, format_utc, parse_utc_ns, quaternion_fields,
               vec3_stamped_fields)

T_PER_GAUSS = 1e-4
UTC_PLAUSIBLE_US = 946_684_800_000_000          # 2000-01-01 in microseconds: later header stamps are UTC
RELATIVE_TIMESTAMP_INVALID = 2147483647         # PX4's marker for "no sample" in *_timestamp_relative
TOPIC_PX4_ATTITUDE = "/px4/" + S.REFERENCE_ATTITUDE      # read back as Measurements.reference
TOPIC_PX4_GYRO_BIAS = "/px4/" + S.REFERENCE_GYRO_BIAS
_TOPICS = ["sensor_combined", "vehicle_magnetometer", "vehicle_gps_position", "sensor_gps", "vehicle_attitude",
           "estimator_sensor_bias", "estimator_states", "vehicle_attitude_groundtruth"]


def _dataset(ulog, name: str):
    for d in ulog.data_list:
        if d.name == name and d.multi_id == 0:
            return d
    return None


def _vec(d, fmt: str, n: int = 3) -> np.ndarray:
    return np.stack([np.asarray(d.data[fmt.format(i)], dtype=float) for i in range(n)], axis=1)


def _increasing(t_us: np.ndarray) -> np.ndarray:
    """Mask keeping samples whose stamp is later than every earlier kept stamp."""
    keep = np.ones(len(t_us), dtype=bool)
    if len(t_us) > 1:
        run_max = np.maximum.accumulate(t_us)
        keep[1:] = t_us[1:] > run_max[:-1]
    return keep


def _sample_time_us(d) -> np.ndarray:
    """``timestamp_sample`` where the topic has one and it is set (non-zero), else ``timestamp``."""
    t = np.asarray(d.data["timestamp"], dtype=np.int64)
    if "timestamp_sample" in d.data:
        ts = np.asarray(d.data["timestamp_sample"], dtype=np.int64)
        t = np.where(ts > 0, ts, t)
    return t


def _need(name: str, d, fields: list[str], topic: str) -> None:
    missing = [f for f in fields if f not in d.data]
    if missing:
        raise LogError(f"{name}: topic {topic!r}: expected fields {fields}, missing {missing}; "
                       f"got {sorted(d.data)[:12]}...")


def _version(ulog) -> Optional[tuple[int, int]]:
    v = ulog.msg_info_dict.get("ver_sw_release")
    if not isinstance(v, (int, np.integer)) or v == 0:
        return None
    return int((v >> 24) & 0xFF), int((v >> 16) & 0xFF)


def read_px4(path, *, start_utc: Optional[str] = None, site: Optional[Site] = None) -> Imported:
    """Read a ULog (module docstring) into Measurements and the EKF2 reference topics."""
    from pyulog import ULog
    name = os.fspath(path)
    if not os.path.exists(name):
        raise LogError(f"{name}: expected a PX4 ULog file, got no such file")
    try:
        # our own handle, closed on every path: pyulog opens a file name itself and leaves it open when parsing
        # raises (a ResourceWarning that pytest reports as an unraisable exception)
        with open(name, "rb") as handle:
            ulog = ULog(handle, _TOPICS)
    except Exception as exc:   # pyulog raises ULogException, struct.error, IndexError... on bad input
        raise LogError(f"{name}: expected a PX4 ULog file (pyulog), got an unreadable file: "
                       f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}") from None
    record: dict = {"importer": "px4", "source": os.path.basename(name), "instances": "multi_id 0",
                    "body_frame": "FRD (x forward, y right, z down)", "reference_frame": "ned",
                    "units": "gyro rad/s, accelerometer m/s^2 (specific force), magnetometer gauss -> T (x 1e-4)"}
    warnings: list[str] = []

    sc = _dataset(ulog, "sensor_combined")
    if sc is None:
        raise LogError(f"{name}: expected topic 'sensor_combined' (gyro, accelerometer), got topics "
                       f"{sorted({d.name for d in ulog.data_list})}")
    _need(name, sc, ["timestamp", "gyro_rad[0]", "gyro_rad[1]", "gyro_rad[2]"], "sensor_combined")
    t_g_us = np.asarray(sc.data["timestamp"], dtype=np.int64)
    keep = _increasing(t_g_us)
    record["gyro_dropped_not_increasing"] = str(int((~keep).sum()))
    gyro = _vec(sc, "gyro_rad[{}]")[keep]
    accel = _vec(sc, "accelerometer_m_s2[{}]")[keep] if "accelerometer_m_s2[0]" in sc.data else None
    t_g_us = t_g_us[keep]

    vm = _dataset(ulog, "vehicle_magnetometer")
    if vm is not None:
        _need(name, vm, ["timestamp", "magnetometer_ga[0]"], "vehicle_magnetometer")
        t_m_us = _sample_time_us(vm)
        mag_ga = _vec(vm, "magnetometer_ga[{}]")
        record["mag_topic"] = "vehicle_magnetometer"
    elif "magnetometer_ga[0]" in sc.data:
        t_m_us = np.asarray(sc.data["timestamp"], dtype=np.int64)
        if "magnetometer_timestamp_relative" in sc.data:
            rel = np.asarray(sc.data["magnetometer_timestamp_relative"], dtype=np.int64)
            ok = rel != RELATIVE_TIMESTAMP_INVALID
            t_m_us = np.where(ok, t_m_us + rel, -1)
        mag_ga = _vec(sc, "magnetometer_ga[{}]")
        valid = t_m_us >= 0
        t_m_us, mag_ga = t_m_us[valid], mag_ga[valid]
        record["mag_topic"] = "sensor_combined.magnetometer_ga (old log)"
    else:
        raise LogError(f"{name}: expected a magnetometer: topic 'vehicle_magnetometer' or "
                       f"'sensor_combined.magnetometer_ga', got topics {sorted({d.name for d in ulog.data_list})}")
    keep = _increasing(t_m_us)
    record["mag_dropped_not_increasing"] = str(int((~keep).sum()))
    t_m_us, mag_ga = t_m_us[keep], mag_ga[keep]

    # ---- time base
    gps = _dataset(ulog, "vehicle_gps_position") or _dataset(ulog, "sensor_gps")
    gps_offset_us = None
    if gps is not None and "time_utc_usec" in gps.data:
        tu = np.asarray(gps.data["time_utc_usec"], dtype=np.int64)
        ts = np.asarray(gps.data["timestamp"], dtype=np.int64)
        ok = tu > UTC_PLAUSIBLE_US
        if ok.any():
            gps_offset_us = int(np.median(tu[ok] - ts[ok]))
    header_us = int(ulog.start_timestamp)
    if start_utc is not None:
        offset_us = parse_utc_ns(start_utc) // 1000 - int(t_g_us[0])
        record["time_source"] = "option --start-utc (UTC of the first gyro sample)"
        if gps_offset_us is not None and abs(gps_offset_us - offset_us) > 1_000_000:
            warnings.append(f"--start-utc differs from the log's GPS time by {(offset_us - gps_offset_us) * 1e-6:+.1f} s")
    elif gps_offset_us is not None:
        offset_us = gps_offset_us
        record["time_source"] = f"GPS time ({gps.name}.time_utc_usec - timestamp, median)"
    elif header_us > UTC_PLAUSIBLE_US:
        offset_us = 0
        record["time_source"] = "ULog header start time (already UTC microseconds: a SITL log)"
    else:
        raise LogError(f"{name}: expected a UTC time base (GPS time_utc_usec, or a header start time after 2000), "
                       f"got header start {header_us} us since boot and no GPS time; pass --start-utc "
                       f"(the UTC time of the first sample, e.g. 2024-03-18T14:49:10Z)")

    def ns(t_us):
        return (np.asarray(t_us, dtype=np.int64) + offset_us) * 1000

    # ---- GNSS
    gnss = None
    if gps is not None and "fix_type" in gps.data:
        fix = np.asarray(gps.data["fix_type"]) >= 3
        d = gps.data
        if "latitude_deg" in d:
            lat, lon = np.asarray(d["latitude_deg"], float), np.asarray(d["longitude_deg"], float)
            alt_key = "altitude_ellipsoid_m" if "altitude_ellipsoid_m" in d else "altitude_msl_m"
            alt = np.asarray(d[alt_key], float)
        else:
            lat, lon = np.asarray(d["lat"], float) * 1e-7, np.asarray(d["lon"], float) * 1e-7
            alt_key = "alt_ellipsoid" if "alt_ellipsoid" in d else "alt"
            alt = np.asarray(d[alt_key], float) * 1e-3
        t_fix = _sample_time_us(gps)
        ok = fix & np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt) & _increasing(t_fix)
        record["gnss_fixes"] = f"{int(ok.sum())} of {len(fix)} ({gps.name}, fix_type >= 3, height {alt_key})"
        if "msl" in alt_key or alt_key == "alt":
            warnings.append("GPS height is above mean sea level (no ellipsoid height logged): off by the geoid, tens of m")
        if ok.any():
            gnss = GnssTrack(ns(t_fix[ok]), lat[ok], lon[ok], alt[ok])
    if gnss is not None:
        record["site_source"] = "GNSS track"
    elif site is not None:
        record["site_source"] = "option --site"
    else:
        record["site_source"] = "none (pass --site to fusion run)"
        warnings.append("no GPS fix and no --site: `fusion run` needs --site LAT,LON,ALT_M for the reference field")

    # ---- EKF2 reference topics and simulated truth
    extra: list[ExtraTopic] = []
    att = _dataset(ulog, "vehicle_attitude")
    if att is not None:
        t_a = _sample_time_us(att)
        q = _vec(att, "q[{}]", 4)
        ok = _increasing(t_a) & np.all(np.isfinite(q), axis=1) & (np.linalg.norm(q, axis=1) > 0.5)
        q = q[ok] / np.linalg.norm(q[ok], axis=1, keepdims=True)
        extra.append(ExtraTopic(TOPIC_PX4_ATTITUDE, S.QUATERNION_STAMPED, ns(t_a[ok]), "ned", quaternion_fields(q)))
        record["px4_attitude"] = "vehicle_attitude.q (EKF2, body FRD -> NED)"
    bias = _dataset(ulog, "estimator_sensor_bias")
    if bias is not None and "gyro_bias[0]" in bias.data:
        t_b = _sample_time_us(bias)
        b = _vec(bias, "gyro_bias[{}]")
        record["px4_gyro_bias"] = "estimator_sensor_bias.gyro_bias (rad/s)"
    else:
        st = _dataset(ulog, "estimator_states")
        b = t_b = None
        if st is not None and "states[12]" in st.data:
            t_b = _sample_time_us(st)
            b = _vec(st, "states[{}]", 13)[:, 10:13]
            ver = _version(ulog)
            if ver is not None and ver < (1, 14):
                period_s = float(ulog.initial_parameters.get("EKF2_PREDICT_US", 10000)) * 1e-6
                b = b / period_s
                record["px4_gyro_bias"] = (f"estimator_states.states[10:13] / {period_s:g} s (delta-angle bias of "
                                           f"EKF2 before v1.14; log v{ver[0]}.{ver[1]})")
            elif ver is not None:
                record["px4_gyro_bias"] = "estimator_states.states[10:13] (rad/s, EKF2 v1.14 and later)"
            else:
                record["px4_gyro_bias"] = ("estimator_states.states[10:13] taken as rad/s (no ver_sw_release: "
                                           "the PX4 version, and so the unit, is unknown)")
                warnings.append("no PX4 version in the log (ver_sw_release): /px4/gyro_bias is estimator_states."
                                "states[10:13] taken as rad/s; before PX4 v1.14 EKF2 logged a delta-angle bias "
                                "there, smaller by the filter period EKF2_PREDICT_US (~100 times)")
    if b is not None:
        ok = _increasing(t_b) & np.all(np.isfinite(b), axis=1)
        extra.append(ExtraTopic(TOPIC_PX4_GYRO_BIAS, S.VECTOR3_STAMPED, ns(t_b[ok]), S.BODY_FRAME_ID,
                                vec3_stamped_fields(b[ok])))
    truth = None
    gt = _dataset(ulog, "vehicle_attitude_groundtruth")
    if gt is not None:
        t_t = np.asarray(gt.data["timestamp"], dtype=np.int64)
        q = _vec(gt, "q[{}]", 4)
        ok = _increasing(t_t) & np.all(np.isfinite(q), axis=1) & (np.linalg.norm(q, axis=1) > 0.5)
        truth = Truth(frame="ned", attitude_t_ns=ns(t_t[ok]),
                      q_ref_body_wxyz=q[ok] / np.linalg.norm(q[ok], axis=1, keepdims=True))
        record["truth"] = "vehicle_attitude_groundtruth.q (simulator, body FRD -> NED)"

    meas = Measurements(gyro_t_ns=ns(t_g_us), omega_body_rad_s=gyro, mag_t_ns=ns(t_m_us), b_body_T=mag_ga * T_PER_GAUSS,
                        accel_body_m_s2=accel, site=site if gnss is None else None, gnss=gnss, truth=truth,
                        source=name, sensor_profile={"gyro": "px4", "mag": "px4"})
    warnings += check_imported(name, meas)
    record["start_utc"] = format_utc(int(meas.gyro_t_ns[0]))
    for key in ("EKF2_MAG_DECL", "EKF2_DECL_TYPE", "SENS_BOARD_ROT"):
        if key in ulog.initial_parameters:
            record[f"param_{key}"] = repr(ulog.initial_parameters[key])
    for key in ("ver_hw", "sys_name", "ver_sw"):
        if key in ulog.msg_info_dict:
            record[key] = str(ulog.msg_info_dict[key])
    return Imported(meas, record, extra, warnings)


def read_reference(path) -> dict:
    """The ``/px4/attitude`` and ``/px4/gyro_bias`` reference topics of an imported log:
    ``{'attitude': (t_ns, q_ned_body_wxyz), 'gyro_bias': (t_ns, bias_body_rad_s)}`` (absent keys left out).
    The same series as ``logs.reader.read_log(path).reference``."""
    from ..reader import read_reference_only
    ref = read_reference_only(path)
    out = {}
    if ref is not None and ref.attitude_t_ns is not None:
        out["attitude"] = (ref.attitude_t_ns, ref.q_ref_body_wxyz)
    if ref is not None and ref.bias_t_ns is not None:
        out["gyro_bias"] = (ref.bias_t_ns, ref.gyro_bias_body_rad_s)
    return out
