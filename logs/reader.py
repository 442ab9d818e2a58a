"""MCAP (ROS 2, CDR) -> ``Measurements`` / ``Estimate``: the log contract (``logs/__init__``) read into
arrays.

The file is walked once (``logs.mcap_walk``: framing, damage, resource bounds), the topics found and
decoded (``logs.topics``), the samples ordered and checked (``logs.checks``: stamps, values,
saturation, the units gate), then put together here with the log's metadata (site, orbit, sensor
profile), GNSS track, truth and reference. ``logs.stream.LogStream`` reads the same part by part.
"""
from __future__ import annotations

import math
from typing import Optional

import numpy as np

from fusion.errors import ConfigError, LogError
from fusion.types import (REFERENCE_FRAMES, Estimate, GnssTrack, Measurements, Orbit, Reference, Site, Truth)

from . import schemas as S
from .checks import (GYRO_EAGER_FIELDS, GYRO_FIELDS, TRUTH_QUAT_NORM_TOL, check_units, gyro_rows, mag_rows, ordered_by_stamp,
                     require_stamps, saturation, timing_notes)
from .mcap_scan import McapScan, damage_warning
from .mcap_walk import scan_mcap
from .topics import decode_topic, find_role_topic, topic_list


def _float_value(path: str, record: str, values: dict, key: str) -> float:
    if key not in values:
        raise LogError(f"{path}: metadata {record!r}: expected key {key!r}, got keys {sorted(values)}")
    try:
        return float(values[key])
    except ValueError:
        raise LogError(f"{path}: metadata {record!r}: expected a number for {key!r}, got {values[key]!r}") from None


def site_from_metadata(path: str, values: dict) -> Site:
    lat, lon, alt = (_float_value(path, "site", values, k) for k in ("lat_deg", "lon_deg", "alt_m"))
    try:
        return Site(lat_deg=lat, lon_deg=lon, alt_m=alt)
    except ConfigError as exc:
        raise LogError(f"{path}: metadata 'site': {exc}") from None


def orbit_from_metadata(path: str, values: dict) -> Orbit:
    for key in ("tle_line1", "tle_line2"):
        if key not in values:
            raise LogError(f"{path}: metadata 'orbit': expected key {key!r}, got keys {sorted(values)}")
    line1, line2 = values["tle_line1"].rstrip(), values["tle_line2"].rstrip()
    if not (line1.startswith("1 ") and line2.startswith("2 ")):
        raise LogError(f"{path}: metadata 'orbit': expected TLE lines starting '1 ' and '2 ', "
                       f"got {line1[:10]!r}... and {line2[:10]!r}...")
    return Orbit(tle_line1=line1, tle_line2=line2)


def xyzw_to_wxyz(q_xyzw: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(q_xyzw[:, [3, 0, 1, 2]])


def single_frame(path: str, topic: str, frame_ids: np.ndarray) -> str:
    frames = sorted(set(frame_ids.tolist()))
    if len(frames) != 1 or frames[0] not in REFERENCE_FRAMES:
        raise LogError(f"{path}: topic {topic!r}: expected header.frame_id one of {REFERENCE_FRAMES}, got {frames}")
    return frames[0]


def _read_truth(scan: McapScan, notes: dict) -> Optional[Truth]:
    topics = scan.topics()
    if S.TOPIC_TRUTH_ATTITUDE not in topics:
        present = [t for t in (S.TOPIC_TRUTH_RATE, S.TOPIC_TRUTH_BIAS, S.TOPIC_TRUTH_FIELD) if t in topics]
        if present:
            notes.setdefault("warnings", []).append(
                f"{scan.path}: truth topics {present} without {S.TOPIC_TRUTH_ATTITUDE}: truth ignored")
        return None
    att = decode_topic(scan, S.TOPIC_TRUTH_ATTITUDE, S.QUATERNION_STAMPED, "truth")
    keep = ordered_by_stamp(att, "truth_attitude", notes, scan.path, S.TOPIC_TRUTH_ATTITUDE)
    require_stamps(scan.path, S.TOPIC_TRUTH_ATTITUDE, "truth", keep)
    frame = single_frame(scan.path, S.TOPIC_TRUTH_ATTITUDE, att["frame_id"])
    with np.errstate(all="ignore"):
        norm = np.linalg.norm(att["quaternion"][keep], axis=1)
    bad = ~(np.abs(norm - 1.0) <= TRUTH_QUAT_NORM_TOL)
    if bad.any():
        k = int(np.argmax(bad))
        raise LogError(f"{scan.path}: topic {S.TOPIC_TRUTH_ATTITUDE!r}: expected unit quaternions "
                       f"(|q| = 1 +- {TRUTH_QUAT_NORM_TOL:g}), got {int(bad.sum())} others, the first |q| = "
                       f"{float(norm[k]):.6g} at sample {k}")
    series = {}
    for topic, key in ((S.TOPIC_TRUTH_RATE, "rate"), (S.TOPIC_TRUTH_BIAS, "bias"), (S.TOPIC_TRUTH_FIELD, "field")):
        if topic not in topics:
            series[key] = (None, None)
            continue
        d = decode_topic(scan, topic, S.VECTOR3_STAMPED, "truth")
        if key == "field" and single_frame(scan.path, topic, d["frame_id"]) != frame:
            raise LogError(f"{scan.path}: topic {topic!r}: expected frame_id {frame!r} "
                           f"(as {S.TOPIC_TRUTH_ATTITUDE}), got {sorted(set(d['frame_id'].tolist()))}")
        k = ordered_by_stamp(d, f"truth_{key}", notes, scan.path, topic)
        require_stamps(scan.path, topic, "truth", k)
        series[key] = (d["stamp_ns"][k], np.ascontiguousarray(d["vector"][k]))
    return Truth(frame=frame, attitude_t_ns=att["stamp_ns"][keep],
                 q_ref_body_wxyz=xyzw_to_wxyz(att["quaternion"][keep]),
                 rate_t_ns=series["rate"][0], omega_body_rad_s=series["rate"][1],
                 bias_t_ns=series["bias"][0], gyro_bias_body_rad_s=series["bias"][1],
                 field_t_ns=series["field"][0], b_ref_T=series["field"][1])


def _read_reference(scan: McapScan, notes: dict) -> Optional[Reference]:
    """Another estimator's output in the log (``logs.schemas.REFERENCE_SOURCES``, e.g. PX4's EKF2), the
    first source present. Quaternions not of unit norm or not finite are dropped and counted
    (``notes['reference_invalid']``): a reference is compared against, never trusted blindly."""
    topics = scan.topics()
    for prefix, name in S.REFERENCE_SOURCES.items():
        t_att, t_bias = prefix + S.REFERENCE_ATTITUDE, prefix + S.REFERENCE_GYRO_BIAS
        if t_att not in topics and t_bias not in topics:
            continue
        kw, bad = {}, 0
        frame = "ned"
        if t_att in topics:
            d = decode_topic(scan, t_att, S.QUATERNION_STAMPED, "reference")
            k = ordered_by_stamp(d, "reference_attitude", notes, scan.path, t_att)
            q = xyzw_to_wxyz(d["quaternion"][k])
            n = np.linalg.norm(q, axis=1)
            ok = np.isfinite(n) & (np.abs(n - 1.0) < TRUTH_QUAT_NORM_TOL)
            bad += int((~ok).sum())
            if ok.any():
                ids = sorted(set(d["frame_id"][k][ok].tolist()))
                frame = ids[0] if len(ids) == 1 else repr(ids)
                kw.update(attitude_t_ns=d["stamp_ns"][k][ok], q_ref_body_wxyz=q[ok] / n[ok, None])
        if t_bias in topics:
            d = decode_topic(scan, t_bias, S.VECTOR3_STAMPED, "reference")
            k = ordered_by_stamp(d, "reference_bias", notes, scan.path, t_bias)
            v = d["vector"][k]
            ok = np.all(np.isfinite(v), axis=1)
            bad += int((~ok).sum())
            if ok.any():
                kw.update(bias_t_ns=d["stamp_ns"][k][ok], gyro_bias_body_rad_s=v[ok])
        notes["reference_invalid"] = bad
        if not kw:
            notes.setdefault("warnings", []).append(f"{scan.path}: reference topics under {prefix!r} hold no valid sample")
            return None
        if frame not in REFERENCE_FRAMES:
            notes.setdefault("warnings", []).append(f"{scan.path}: topic {t_att!r}: expected frame_id one of "
                                                    f"{REFERENCE_FRAMES}, got {frame!r}: reference ignored")
            return None
        return Reference(name=name, frame=frame, **kw)
    return None


def read_reference_only(path) -> Optional[Reference]:
    """Only the reference series of a log (``Measurements.reference``), without the sensors."""
    return _read_reference(scan_mcap(path), {})


def read_gnss(scan: McapScan, topic: str, notes: dict) -> Optional[GnssTrack]:
    d = decode_topic(scan, topic, S.NAV_SAT_FIX, "gnss")
    keep = ordered_by_stamp(d, "gnss", notes, scan.path, topic)
    lat, lon, alt = d["latitude"][keep], d["longitude"][keep], d["altitude"][keep]
    fix = (d["status"][keep] >= 0) & np.isfinite(lat) & np.isfinite(lon) & np.isfinite(alt)
    notes["gnss_no_fix"] = int((~fix).sum())
    if not fix.any():
        notes.setdefault("warnings", []).append(f"{scan.path}: topic {topic!r}: no NavSatFix with a fix")
        return None
    return GnssTrack(t_ns=d["stamp_ns"][keep][fix], lat_deg=lat[fix], lon_deg=lon[fix], alt_m=alt[fix])



def read_log(path, *, imu_topic: Optional[str] = None, mag_topic: Optional[str] = None,
             gnss_topic: Optional[str] = None, site: Optional[Site] = None,
             scan: Optional[McapScan] = None, orbit: Optional[Orbit] = None) -> Measurements:
    """Read an input log (the log contract in ``logs/__init__``) into ``Measurements``.

    ``notes`` keys: ``topics`` (role -> topic), ``gyro_duplicates``, ``mag_duplicates``, ``mag_nan``
    (magnetometer rows with a NaN component, kept), ``gyro_nan``, ``<role>_stamp_from_log_time``,
    ``<role>_out_of_order``, ``<role>_invalid_stamps``, ``gyro_backwards`` / ``mag_backwards``,
    ``gyro_gaps`` / ``mag_gaps`` ([start_s, length_s] each) with ``*_gap_count``, ``gyro_invalid``,
    ``mag_invalid``, ``mag_zero``, ``gyro_saturated`` and ``gyro_saturation_level_rad_s`` (module
    docstring), ``gnss_no_fix``, ``truncated`` (bool), ``summary_missing`` (bool),
    ``scenario`` (the metadata record, when present), ``site_source``, ``orbit_source`` ('argument',
    'metadata' or None), ``warnings`` (list of str). ``orbit``: the orbit, replacing the metadata's.
    Raises LogError / LogUnitsError with one line naming the file, what was expected and what came.
    ``scan``: this file's ``scan_mcap`` already made (a caller reading one file twice walks it once).
    """
    # the gyro's topic (the one named, else the default name) decoded chunk by chunk while scanning: its
    # payloads are the bulk of a log (~120 MiB an hour of 100 Hz Imu) and never exist at once. A gyro found by
    # its schema under another name is decoded after the scan, from its kept payloads, as before.
    scan = scan_mcap(path, eager={imu_topic or S.TOPIC_IMU: GYRO_EAGER_FIELDS}) if scan is None else scan
    notes: dict = {"truncated": scan.truncated, "summary_missing": not scan.footer, "warnings": []}
    warning = damage_warning(scan)
    if warning:
        notes["warnings"].append(warning)
    gyro_topic = find_role_topic(scan, "gyro", imu_topic)
    mag_topic_ = find_role_topic(scan, "mag", mag_topic)
    gnss_topic_ = find_role_topic(scan, "gnss", gnss_topic, required=False)
    notes["topics"] = {"gyro": gyro_topic, "mag": mag_topic_, "gnss": gnss_topic_}

    imu = decode_topic(scan, gyro_topic, S.IMU, "gyro", fields=GYRO_FIELDS)
    for cd in scan.topics()[gyro_topic]:          # decoded: the largest topic's bytes are not needed again
        cd.payloads.clear()
    keep = ordered_by_stamp(imu, "gyro", notes, scan.path, gyro_topic)
    require_stamps(scan.path, gyro_topic, "gyro", keep)
    gyro_t_ns, omega, notes["gyro_invalid"], notes["gyro_nan"], accel = gyro_rows(imu, keep)
    del imu, keep                                 # the decoded fields (~45 MiB an hour): copied out above
    timing_notes(gyro_t_ns, "gyro", notes)
    n_sat, level = saturation(omega)
    notes["gyro_saturated"], notes["gyro_saturation_level_rad_s"] = n_sat, level
    if n_sat:
        notes["warnings"].append(
            f"{scan.path}: topic {gyro_topic!r}: {n_sat} gyro samples sit at the clip level |omega| = {level:.6g} rad/s "
            f"({math.degrees(level):.4g} deg/s) on some axis: the sensor saturated there")

    mag = decode_topic(scan, mag_topic_, S.MAGNETIC_FIELD, "mag", fields=("magnetic_field",))
    keep = ordered_by_stamp(mag, "mag", notes, scan.path, mag_topic_)
    require_stamps(scan.path, mag_topic_, "mag", keep)
    mag_t_ns, b_body_T, notes["mag_invalid"], notes["mag_zero"], notes["mag_nan"] = mag_rows(mag, keep)
    timing_notes(mag_t_ns, "mag", notes)
    if notes["mag_nan"] == len(mag_t_ns):
        notes["warnings"].append(f"{scan.path}: topic {mag_topic_!r}: every magnetometer sample is NaN")

    meta = scan.metadata_dict()
    notes["orbit_source"] = "argument" if orbit is not None else None
    if orbit is None and "orbit" in meta:
        orbit = orbit_from_metadata(scan.path, meta["orbit"])
        notes["orbit_source"] = "metadata"
    check_units(scan.path, gyro_topic, omega, mag_topic_, b_body_T, orbit)

    site_ = site
    notes["site_source"] = "argument" if site is not None else None
    if site_ is None and "site" in meta:
        site_ = site_from_metadata(scan.path, meta["site"])
        notes["site_source"] = "metadata"
    if "scenario" in meta:
        notes["scenario"] = meta["scenario"]
    gnss = read_gnss(scan, gnss_topic_, notes) if gnss_topic_ else None
    truth = _read_truth(scan, notes)
    reference = _read_reference(scan, notes)
    return Measurements(gyro_t_ns=gyro_t_ns, omega_body_rad_s=omega, mag_t_ns=mag_t_ns, b_body_T=b_body_T,
                        accel_body_m_s2=accel, site=site_, orbit=orbit, gnss=gnss, truth=truth, reference=reference,
                        source=scan.path, sensor_profile=dict(meta.get("sensor_profile", {})), notes=notes)


def read_fused(path, *, scan: Optional[McapScan] = None) -> Estimate:
    """Read ``write_fused``'s topics back into an ``Estimate``.

    Lossy where the log is: ``cov_bias_rad2_s2`` is diagonal (only sigmas are logged);
    ``omega_body_rad_s`` is None when the estimate had none (metadata ``fusion.has_omega``);
    ``filtered`` is not logged. ``diagnostics['epoch_t_ns']``: the estimator's epochs (the bias
    topic's stamps; with the attitude at every gyro sample, the rows at those stamps are the epochs'
    own estimates). ``scan``: as in ``read_log``.
    """
    scan = scan_mcap(path) if scan is None else scan
    topics = scan.topics()
    for topic in (S.TOPIC_FUSED_IMU, S.TOPIC_FUSED_BIAS, S.TOPIC_FUSED_BIAS_SIGMA):
        if topic not in topics:
            raise LogError(f"{scan.path}: expected a fused log with topic {topic!r}, got topics {topic_list(scan)}")
    notes: dict = {}
    imu = decode_topic(scan, S.TOPIC_FUSED_IMU, S.IMU, "fused")
    keep = ordered_by_stamp(imu, "fused", notes, scan.path, S.TOPIC_FUSED_IMU)
    t_ns = imu["stamp_ns"][keep]
    frame = single_frame(scan.path, S.TOPIC_FUSED_IMU, imu["frame_id"])
    vectors = {}
    epoch_t_ns = None
    meta = scan.metadata_dict().get("fusion", {})
    dense = meta.get("attitude_rows", "estimator epochs") != "estimator epochs"
    for topic in (S.TOPIC_FUSED_BIAS, S.TOPIC_FUSED_BIAS_SIGMA):
        d = decode_topic(scan, topic, S.VECTOR3_STAMPED, "fused")
        k = ordered_by_stamp(d, "fused", notes, scan.path, topic)
        tb = d["stamp_ns"][k]
        epoch_t_ns = tb if epoch_t_ns is None else epoch_t_ns
        if dense and len(tb) and tb[0] <= t_ns[0] + 1:
            # the attitude at every gyro sample, the bias at the estimator's epochs: held from the last epoch
            # (an epoch after the last gyro sample, e.g. the MEKF's last magnetometer update, is not needed)
            j = np.clip(np.searchsorted(tb, t_ns, side="right") - 1, 0, len(tb) - 1)
            vectors[topic] = np.ascontiguousarray(d["vector"][k][j])
            continue
        if not np.array_equal(tb, t_ns):
            raise LogError(f"{scan.path}: topic {topic!r}: expected the stamps of {S.TOPIC_FUSED_IMU} "
                           f"({len(t_ns)} messages), got {len(k)} messages with other stamps")
        vectors[topic] = np.ascontiguousarray(d["vector"][k])
    sigma = vectors[S.TOPIC_FUSED_BIAS_SIGMA]
    cov_bias = np.zeros((len(t_ns), 3, 3))
    cov_bias[:, [0, 1, 2], [0, 1, 2]] = sigma ** 2
    omega = np.ascontiguousarray(imu["angular_velocity"][keep]) if meta.get("has_omega", "true") == "true" else None
    return Estimate(estimator=meta.get("estimator", ""), frame=frame, t_ns=t_ns,
                    q_ref_body_wxyz=xyzw_to_wxyz(imu["orientation"][keep]),
                    gyro_bias_body_rad_s=vectors[S.TOPIC_FUSED_BIAS],
                    cov_att_rad2=np.ascontiguousarray(imu["orientation_covariance"][keep]).reshape(-1, 3, 3),
                    cov_bias_rad2_s2=cov_bias, omega_body_rad_s=omega,
                    diagnostics={"source": scan.path, "metadata": dict(meta),
                                 "epoch_t_ns": np.ascontiguousarray(epoch_t_ns, dtype=np.int64)})


