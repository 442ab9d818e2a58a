"""``Measurements`` / ``Estimate`` -> MCAP (ROS 2, CDR), atomically (``fusion.atomic``) and
deterministically (``logs.mcap_file``).

Topics written by ``write_log`` (frame_id ``body`` for sensor messages):
``/imu`` Imu (orientation unknown: ``orientation_covariance[0] = -1``; ``linear_acceleration`` when
``meas.accel_body_m_s2`` is given, else ``linear_acceleration_covariance[0] = -1``), ``/mag``
MagneticField (tesla, NaN rows kept), ``/gnss`` NavSatFix (when ``meas.gnss``), ``/truth/attitude``
QuaternionStamped (frame_id = truth frame), ``/truth/angular_velocity`` and ``/truth/gyro_bias``
Vector3Stamped (frame_id ``body``), ``/truth/magnetic_field_ref`` Vector3Stamped (frame_id = truth
frame); metadata records ``site``, ``orbit``, ``sensor_profile`` and the caller's extra records.

Topics written by ``write_fused`` (see ``logs/__init__``): ``/fusion/imu``, ``/fusion/gyro_bias``,
``/fusion/gyro_bias_sigma``, ``/fusion/attitude_sigma_ref``, ``/tf`` (reference -> ``body``), and from a
``FusedExtras``: ``/fusion/mag_residual``, ``/fusion/attitude_error``, ``/tf`` reference -> ``body_truth``
(and ``/truth/gyro_bias`` when no input log is copied); a metadata record ``fusion`` (``estimator``,
``frame``, ``has_omega``). ``fused_messages`` gives the same messages one by one, for the live stream.
"""
from __future__ import annotations

import dataclasses
import os
import tempfile
from typing import Optional

import numpy as np

from fusion.atomic import atomic_output
from fusion.errors import ConfigError, LogError
from fusion.types import REFERENCE_FRAMES, Estimate, FusedExtras, Measurements

from . import schemas as S
from .cdr import Derived, derived_fields, encode
from .mcap_file import McapFile, Series
from .mcap_walk import scan_mcap

# Input topics not copied by write_fused(copy_from=...): the new estimate replaces them.
FUSED_TOPICS = (S.TOPIC_FUSED_IMU, S.TOPIC_FUSED_BIAS, S.TOPIC_FUSED_BIAS_SIGMA, S.TOPIC_FUSED_ATT_SIGMA,
                S.TOPIC_FUSED_MAG_RESIDUAL, S.TOPIC_FUSED_ATT_ERROR)
# Every topic write_fused / fused_messages can write, with its type (the live stream advertises these)
FUSED_SCHEMAS = {S.TOPIC_TF: S.TF_MESSAGE, S.TOPIC_FUSED_IMU: S.IMU, S.TOPIC_FUSED_BIAS: S.VECTOR3_STAMPED,
                 S.TOPIC_FUSED_BIAS_SIGMA: S.VECTOR3_STAMPED, S.TOPIC_FUSED_ATT_SIGMA: S.VECTOR3_STAMPED,
                 S.TOPIC_FUSED_MAG_RESIDUAL: S.MAG_RESIDUAL, S.TOPIC_FUSED_ATT_ERROR: S.ATTITUDE_ERROR,
                 S.TOPIC_TRUTH_BIAS: S.VECTOR3_STAMPED}
TRUTH_ONLY_TOPICS = (S.TOPIC_FUSED_ATT_ERROR, S.TOPIC_TRUTH_BIAS)    # written only when the input has truth


def _float_str(x: float) -> str:
    return repr(float(x))            # shortest string that reads back to the same float


def _ros_xyzw(q_wxyz: np.ndarray) -> np.ndarray:
    return np.ascontiguousarray(np.asarray(q_wxyz, dtype=np.float64)[:, [1, 2, 3, 0]])


def _ros_xyzw_rows(q_wxyz) -> Derived:
    """``_ros_xyzw`` computed a chunk's rows at a time by the encoder (no (n, 4) copy of the topic)."""
    q = np.asarray(q_wxyz, dtype=np.float64)
    return Derived(lambda idx: q[idx][:, [1, 2, 3, 0]], len(q))


def _sigma_rows(cov_n33) -> Derived:
    """The square roots of the diagonal of (n, 3, 3) covariances, a chunk's rows at a time (a negative
    variance shows as NaN)."""
    cov = np.asarray(cov_n33)

    def fn(idx):
        var = np.diagonal(cov[idx], axis1=1, axis2=2)
        return np.sqrt(np.where(var >= 0.0, var, np.nan))
    return Derived(fn, len(cov))


def _unknown_cov() -> np.ndarray:
    """A covariance with element 0 = -1: 'this quantity is not provided' (sensor_msgs); one row, which the
    encoder broadcasts over the messages (``logs.cdr.EncodedTopic``: no (n, 9) array per topic)."""
    cov = np.zeros(9)
    cov[0] = -1.0
    return cov


def _metadata_records(meas: Measurements, extra: Optional[dict]) -> list[tuple[str, dict]]:
    records: list[tuple[str, dict]] = []
    if meas.site is not None:
        records.append(("site", {"lat_deg": _float_str(meas.site.lat_deg), "lon_deg": _float_str(meas.site.lon_deg),
                                 "alt_m": _float_str(meas.site.alt_m)}))
    if meas.orbit is not None:
        records.append(("orbit", {"tle_line1": meas.orbit.tle_line1, "tle_line2": meas.orbit.tle_line2}))
    if meas.sensor_profile:
        records.append(("sensor_profile", {str(k): str(v) for k, v in meas.sensor_profile.items()}))
    names = {name for name, _ in records}
    for name, values in (extra or {}).items():
        if name in names:
            raise ConfigError(f"metadata record {name!r}: expected a name other than {sorted(names)} "
                              f"(those come from the Measurements), got it in metadata=")
        if not isinstance(values, dict):
            raise ConfigError(f"metadata record {name!r}: expected a dict of str -> str, got {type(values).__name__}")
        records.append((str(name), {str(k): str(v) for k, v in values.items()}))
    return records


# ---------------------------------------------------------------------------------------------

def write_log(path, meas: Measurements, *, metadata: Optional[dict] = None) -> None:
    """Write ``meas`` as an input log (topics in the module docstring), atomically."""
    records = _metadata_records(meas, metadata)
    with atomic_output(path, "MCAP output", LogError) as stream:
        out = McapFile(stream)
        orientation = np.array([0.0, 0.0, 0.0, 1.0])  # identity (every message), flagged unknown by the covariance
        imu_fields = dict(orientation=orientation, orientation_covariance=_unknown_cov(),
                          angular_velocity=meas.omega_body_rad_s)
        if meas.accel_body_m_s2 is not None:
            imu_fields["linear_acceleration"] = meas.accel_body_m_s2
        else:
            imu_fields["linear_acceleration_covariance"] = _unknown_cov()
        out.topic(S.TOPIC_IMU, S.IMU, meas.gyro_t_ns, S.BODY_FRAME_ID, **imu_fields)
        out.topic(S.TOPIC_MAG, S.MAGNETIC_FIELD, meas.mag_t_ns, S.BODY_FRAME_ID, magnetic_field=meas.b_body_T)
        if meas.gnss is not None:
            g = meas.gnss
            out.topic(S.TOPIC_GNSS, S.NAV_SAT_FIX, g.t_ns, S.BODY_FRAME_ID,
                      status=np.zeros(len(g.t_ns), dtype=np.int8),              # STATUS_FIX
                      service=np.ones(len(g.t_ns), dtype=np.uint16),            # SERVICE_GPS
                      latitude=g.lat_deg, longitude=g.lon_deg, altitude=g.alt_m)  # covariance type UNKNOWN
        if meas.truth is not None:
            tr = meas.truth
            out.topic(S.TOPIC_TRUTH_ATTITUDE, S.QUATERNION_STAMPED, tr.attitude_t_ns, tr.frame,
                      quaternion=_ros_xyzw(tr.q_ref_body_wxyz))
            if tr.rate_t_ns is not None:
                out.topic(S.TOPIC_TRUTH_RATE, S.VECTOR3_STAMPED, tr.rate_t_ns, S.BODY_FRAME_ID,
                          vector=tr.omega_body_rad_s)
            if tr.bias_t_ns is not None:
                out.topic(S.TOPIC_TRUTH_BIAS, S.VECTOR3_STAMPED, tr.bias_t_ns, S.BODY_FRAME_ID,
                          vector=tr.gyro_bias_body_rad_s)
            if tr.field_t_ns is not None:
                out.topic(S.TOPIC_TRUTH_FIELD, S.VECTOR3_STAMPED, tr.field_t_ns, tr.frame, vector=tr.b_ref_T)
        if meas.reference is not None:
            ref = meas.reference
            prefix = next((p for p, n in S.REFERENCE_SOURCES.items() if n == ref.name), None)
            if prefix is None:
                raise ConfigError(f"reference {ref.name!r}: expected one of the names {list(S.REFERENCE_SOURCES.values())}")
            if ref.attitude_t_ns is not None:
                out.topic(prefix + S.REFERENCE_ATTITUDE, S.QUATERNION_STAMPED, ref.attitude_t_ns, ref.frame,
                          quaternion=_ros_xyzw(ref.q_ref_body_wxyz))
            if ref.bias_t_ns is not None:
                out.topic(prefix + S.REFERENCE_GYRO_BIAS, S.VECTOR3_STAMPED, ref.bias_t_ns, S.BODY_FRAME_ID,
                          vector=ref.gyro_bias_body_rad_s)
        for name, values in records:
            out.add_metadata(name, values)
        out.finish()


def write_fused(path, est: Estimate, *, copy_from: Optional[str] = None, dense: Optional[Estimate] = None,
                extras: Optional[FusedExtras] = None) -> None:
    """Write ``est`` as the output topics (``logs/__init__``), atomically. With ``dense`` (the attitude at
    every gyro sample, ``fusion.estimators.dense``), ``/fusion/imu`` and ``/tf`` carry its rows and the bias
    topics stay at the estimator's epochs. With ``extras`` (``fusion.output_extras``), the diagnostic
    topics too (module docstring).

    With ``copy_from``, every schema, channel, message, metadata record and attachment of that
    input log is copied too (so one file shows input and estimate), except input channels on the
    ``/fusion/*`` topics, and, when the input is itself a fused log (it has a ``fusion`` metadata
    record), its ``/tf`` channel and ``fusion`` record: the new estimate replaces them. A
    truncated input is copied as far as it is intact. The input is only ever opened for reading;
    ``path`` must not be the input.
    """
    if est.frame not in REFERENCE_FRAMES:
        raise ConfigError(f"estimate frame: expected one of {REFERENCE_FRAMES}, got {est.frame!r}")
    scan = None
    if copy_from is not None:
        if os.path.exists(os.fspath(path)) and os.path.exists(os.fspath(copy_from)) \
                and os.path.samefile(os.fspath(path), os.fspath(copy_from)):
            raise LogError(f"{os.fspath(path)}: expected an output path other than the input copy_from, "
                           f"got the same file")
        # the input's chunks copied as they are (no decompress, decode, encode, compress), but those with a
        # topic the new estimate replaces (FUSED_TOPICS; /tf of a fused input): those message by message
        scan = scan_mcap(copy_from, keep_all=True, raw_chunks=True, raw_exclude_topics=FUSED_TOPICS + (S.TOPIC_TF,))
    with atomic_output(path, "MCAP output", LogError) as stream:
        out = McapFile(stream, profile=(scan.header.profile if scan is not None and scan.header else S.PROFILE))
        if scan is not None:
            copy_input(out, scan)
        _fused_topics(out, est.frame, est.t_ns, est.q_ref_body_wxyz, est.gyro_bias_body_rad_s, est.cov_att_rad2,
                      est.cov_bias_rad2_s2, est.omega_body_rad_s, dense=dense, extras=extras,
                      truth_bias=scan is None or S.TOPIC_TRUTH_BIAS not in scan.topics())
        fusion_record = {"estimator": str(est.estimator), "frame": est.frame,
                         "has_omega": "true" if est.omega_body_rad_s is not None else "false",
                         "attitude_rows": "every gyro sample" if dense is not None and not
                         dense.diagnostics.get("output_rate_hz") else (f"{dense.diagnostics['output_rate_hz']:g} Hz"
                                                                       if dense is not None else "estimator epochs")}
        if scan is not None and scan.truncated:
            fusion_record["input_truncated"] = "true"
        out.add_metadata("fusion", fusion_record)
        out.finish()


def write_recording(path, meas: Measurements, fused_path, *, metadata: Optional[dict] = None) -> None:
    """An input log (``write_log``: the measurements, their site and metadata) and every message and
    record of the fused file at ``fused_path`` (``FusedStreamWriter``'s output) in one file, atomically:
    what ``fusion live --serial --record`` leaves, so that ``fusion run`` can estimate the session again
    and ``fusion report`` can show it. ``fused_path`` is only read."""
    folder = os.path.dirname(os.path.abspath(os.fspath(path)))
    if not os.path.isdir(folder):
        raise ConfigError(f"{os.fspath(path)}: expected an existing output folder, got none at {folder}")
    fd, stage = tempfile.mkstemp(dir=folder, prefix="." + os.path.basename(os.fspath(path)) + ".", suffix=".stage")
    os.close(fd)
    try:
        write_log(stage, meas, metadata=metadata)
        inputs, fused = scan_mcap(stage, keep_all=True), scan_mcap(fused_path, keep_all=True)
        with atomic_output(path, "MCAP output", LogError) as stream:
            out = McapFile(stream)
            copy_input(out, inputs)
            copy_input(out, fused, keep_fused=True)
            out.finish()
    finally:
        if os.path.exists(stage):
            os.unlink(stage)


def _fused_topics(out, frame: str, t_ns, q_ref_body_wxyz, gyro_bias_body_rad_s, cov_att_rad2,
                  cov_bias_rad2_s2, omega_body_rad_s=None, dense: Optional[Estimate] = None,
                  extras: Optional[FusedExtras] = None, truth_bias: bool = True) -> None:
    """The output topics (``logs/__init__``) of K estimate epochs (``/fusion/imu``, ``/tf``: dense's rows),
    and the extras' diagnostic topics (``truth_bias``: also ``/truth/gyro_bias`` when they have it)."""
    t_att, q_att, cov_att, om = t_ns, q_ref_body_wxyz, cov_att_rad2, omega_body_rad_s
    if dense is not None:
        t_att, q_att, cov_att, om = dense.t_ns, dense.q_ref_body_wxyz, dense.cov_att_rad2, dense.omega_body_rad_s
    ka = len(t_att)
    q_xyzw = _ros_xyzw_rows(q_att)       # encoded a chunk at a time: the estimate's arrays are all that is held
    omega = om if om is not None else np.zeros(3)          # broadcast over the rows by the encoder
    out.topic(S.TOPIC_FUSED_IMU, S.IMU, t_att, frame,
              orientation=q_xyzw, orientation_covariance=np.asarray(cov_att).reshape(ka, 9),
              angular_velocity=omega, angular_velocity_covariance=_unknown_cov(),
              linear_acceleration_covariance=_unknown_cov())
    out.topic(S.TOPIC_FUSED_BIAS, S.VECTOR3_STAMPED, t_ns, S.BODY_FRAME_ID, vector=gyro_bias_body_rad_s)
    var = np.diagonal(np.asarray(cov_bias_rad2_s2), axis1=1, axis2=2)
    sigma = np.sqrt(np.where(var >= 0.0, var, np.nan))      # a negative variance shows as NaN
    out.topic(S.TOPIC_FUSED_BIAS_SIGMA, S.VECTOR3_STAMPED, t_ns, S.BODY_FRAME_ID, vector=sigma)
    out.topic(S.TOPIC_FUSED_ATT_SIGMA, S.VECTOR3_STAMPED, t_att, frame,          # for a Plot panel (the layout)
              vector=_sigma_rows(np.asarray(cov_att).reshape(ka, 3, 3)))
    out.topic(S.TOPIC_TF, S.TF_MESSAGE, t_att, frame, child_frame_id=S.BODY_FRAME_ID, rotation=q_xyzw)
    if extras is not None:
        _extra_topics(out, frame, extras, truth_bias)


def _extra_topics(out, frame: str, x: FusedExtras, truth_bias: bool) -> None:
    if x.mag_t_ns is not None:
        r = np.asarray(x.mag_residual_body_T, dtype=np.float64)
        norm = np.linalg.norm(r, axis=1)
        out.topic(S.TOPIC_FUSED_MAG_RESIDUAL, S.MAG_RESIDUAL, x.mag_t_ns, S.BODY_FRAME_ID, residual_tesla=r,
                  norm_tesla=norm, normalized=norm / x.mag_sigma_T if x.mag_sigma_T > 0 else np.full(len(r), np.nan))
    if x.truth_t_ns is not None:
        out.topic(S.TOPIC_TF, S.TF_MESSAGE, x.truth_t_ns, frame, child_frame_id=S.TRUTH_BODY_FRAME_ID,
                  rotation=_ros_xyzw_rows(x.truth_q_ref_body_wxyz))
    if x.error_t_ns is not None:
        e = np.asarray(x.error_rotvec_ref_rad, dtype=np.float64)
        angle = np.linalg.norm(e, axis=1)
        out.topic(S.TOPIC_FUSED_ATT_ERROR, S.ATTITUDE_ERROR, x.error_t_ns, frame, rotation_vector_rad=e,
                  angle_rad=angle, angle_deg=np.degrees(angle))
    if truth_bias and x.truth_bias_t_ns is not None:
        out.topic(S.TOPIC_TRUTH_BIAS, S.VECTOR3_STAMPED, x.truth_bias_t_ns, S.BODY_FRAME_ID,
                  vector=x.truth_gyro_bias_body_rad_s)


class _Messages:
    """Collects what ``_fused_topics`` writes as single messages instead of a file (the live stream)."""

    def __init__(self):
        self.items: list = []

    def topic(self, topic: str, schema_name: str, stamp_ns, frame_id: str, **fields) -> None:
        stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
        payloads = encode(schema_name, stamp_ns, frame_id, **derived_fields(fields))
        self.items += [(topic, schema_name, int(t), p) for t, p in zip(stamp_ns.tolist(), payloads)]


def fused_messages(frame: str, t_ns, q_ref_body_wxyz, gyro_bias_body_rad_s, cov_att_rad2, cov_bias_rad2_s2,
                   omega_body_rad_s=None, extras: Optional[FusedExtras] = None) -> list[tuple[str, str, int, bytes]]:
    """The messages ``write_fused`` writes for these estimate rows and extras, as ``(topic, schema name,
    log_time_ns, CDR payload)`` in topic order: the live stream publishes exactly what a file holds
    (the schema text of each is ``logs.schemas.MSGDEF_TEXT[schema name]``, encoding ``ros2msg``)."""
    m = _Messages()
    _fused_topics(m, frame, np.asarray(t_ns, dtype=np.int64), q_ref_body_wxyz, gyro_bias_body_rad_s, cov_att_rad2,
                  cov_bias_rad2_s2, omega_body_rad_s, extras=extras)
    return m.items


class FusedStreamWriter:
    """``write_fused``'s output topics written as the estimates come (a day-long run keeps no history):
    ``append`` one epoch at a time, with its diagnostic rows (``extras``: a ``FusedExtras`` of that
    update, ``fusion.output_extras.update_extras``) when given, so the file has ``write_fused``'s
    diagnostic topics too (/fusion/mag_residual, /fusion/attitude_error, /tf ``body_truth``,
    /truth/gyro_bias); every ``flush_every`` epochs they go out as chunks. The file is built under a
    temporary name in the target folder and renamed into place by ``close()`` (atomic, as every
    output); ``abort()`` (or an exception) leaves nothing at ``path``. No input messages are copied
    (``write_fused(copy_from=...)`` would need the whole input; ``write_recording`` joins one later)."""

    def __init__(self, path, estimator: str, frame: str, *, flush_every: int = 3600):
        if frame not in REFERENCE_FRAMES:
            raise ConfigError(f"estimate frame: expected one of {REFERENCE_FRAMES}, got {frame!r}")
        self.path, self.estimator, self.frame, self.flush_every = os.fspath(path), estimator, frame, int(flush_every)
        self._cm = atomic_output(path, "MCAP output", LogError)
        self._out = McapFile(self._cm.__enter__())
        self._rows: list = []
        self._extras: list[FusedExtras] = []
        self._dense: list = []           # attitude rows at gyro samples (append_attitude_rows), in time order
        self.dense_rows = 0
        self._dense_pending = 0
        self.epochs = 0
        self._open = True

    def append(self, t_ns: int, q_ref_body_wxyz, gyro_bias_body_rad_s, cov_att_rad2, cov_bias_rad2_s2,
               omega_body_rad_s=None, extras: Optional[FusedExtras] = None) -> None:
        self._rows.append((int(t_ns), np.asarray(q_ref_body_wxyz, float), np.asarray(gyro_bias_body_rad_s, float),
                           np.asarray(cov_att_rad2, float), np.asarray(cov_bias_rad2_s2, float),
                           np.zeros(3) if omega_body_rad_s is None else np.asarray(omega_body_rad_s, float)))
        if extras is not None:
            self._extras.append(extras)
        self.epochs += 1
        if len(self._rows) >= self.flush_every or self._dense_pending >= 20 * self.flush_every:
            self._flush()

    def append_attitude_rows(self, t_ns, q_ref_body_wxyz, cov_att_rad2, omega_body_rad_s) -> None:
        """The attitude at gyro samples between the epochs (``fusion live``'s per-sample estimate), n rows in
        time order: ``/fusion/imu`` and ``/tf`` then carry these rows and the epochs' own (an epoch's row
        replaces a row given here at its stamp), as ``write_fused`` with ``dense``; the bias topics stay at
        the epochs. Give them before the epoch that follows them (``append``)."""
        t_ns = np.asarray(t_ns, dtype=np.int64).reshape(-1)
        if len(t_ns):
            self._dense.append((t_ns, np.asarray(q_ref_body_wxyz, float).reshape(-1, 4),
                                np.asarray(cov_att_rad2, float).reshape(-1, 3, 3),
                                np.asarray(omega_body_rad_s, float).reshape(-1, 3)))
            self.dense_rows += len(t_ns)
            self._dense_pending += len(t_ns)

    def _flush(self) -> None:
        if not self._rows:
            return
        cols = list(zip(*self._rows))
        extras = _joined_extras(self._extras)
        dense = None
        if self._dense:
            from types import SimpleNamespace
            t_e = np.array(cols[0], dtype=np.int64)
            t, q, c, w = (np.concatenate(x) for x in zip(*self._dense))
            keep = ~np.isin(t, t_e)
            t = np.concatenate([t[keep], t_e])
            order = np.argsort(t, kind="stable")
            dense = SimpleNamespace(t_ns=t[order], q_ref_body_wxyz=np.concatenate([q[keep], np.stack(cols[1])])[order],
                                    cov_att_rad2=np.concatenate([c[keep], np.stack(cols[3])])[order],
                                    omega_body_rad_s=np.concatenate([w[keep], np.stack(cols[5])])[order])
        self._rows, self._extras, self._dense, self._dense_pending = [], [], [], 0
        _fused_topics(self._out, self.frame, np.array(cols[0], dtype=np.int64), np.stack(cols[1]),
                      np.stack(cols[2]), np.stack(cols[3]), np.stack(cols[4]), np.stack(cols[5]), dense=dense,
                      extras=extras)
        self._out.flush()

    def close(self) -> str:
        """Finish the file and rename it into place; returns the path."""
        self._flush()
        self._out.add_metadata("fusion", {"estimator": str(self.estimator), "frame": self.frame,
                                          "has_omega": "true", "streamed": "true",
                                          "attitude_rows": "every gyro sample" if self.dense_rows
                                          else "estimator epochs"})
        self._out.finish()
        self._open = False
        self._cm.__exit__(None, None, None)
        return self.path

    def abort(self) -> None:
        """Drop the partial file (nothing is left at ``path``)."""
        if self._open:
            self._open = False
            self._cm.__exit__(RuntimeError, RuntimeError("aborted"), None)


def _joined_extras(items: list) -> Optional[FusedExtras]:
    """The diagnostic rows of several updates as one ``FusedExtras`` (each series joined in order)."""
    if not items:
        return None
    kw: dict = {}
    for f in dataclasses.fields(FusedExtras):
        if f.name == "mag_sigma_T":
            continue
        parts = [getattr(x, f.name) for x in items if getattr(x, f.name) is not None]
        if parts:
            kw[f.name] = np.concatenate(parts)
    return FusedExtras(mag_sigma_T=items[-1].mag_sigma_T, **kw)


def copy_input(out: McapFile, scan, *, keep_fused: bool = False) -> None:
    """Every schema, channel, message, metadata record and attachment of ``scan`` into ``out``; unless
    ``keep_fused``, the output topics (``FUSED_TOPICS``; of a fused input also ``/tf`` and its ``fusion``
    record) are left out, for the new estimate to replace."""
    meta_names = {name for name, _ in scan.metadata}
    was_fused = "fusion" in meta_names and not keep_fused
    dropped = (set(FUSED_TOPICS) if not keep_fused else set()) | ({S.TOPIC_TF} if was_fused else set())
    schema_ids = {0: 0}
    for sid, schema in sorted(scan.schemas.items()):
        schema_ids[sid] = out.register_schema(schema.name, schema.encoding, schema.data)
    raw = scan.raw_chunks or []
    if raw and (dropped - scan.raw_exclude_topics):
        raise ValueError(f"copy_input: chunks kept whole by a scan that did not exclude {sorted(dropped)}")
    for cid, cd in sorted(scan.channels.items()):
        ch = cd.channel
        if ch.topic in dropped or ch.schema_id not in schema_ids:
            continue
        # with chunks copied whole (their Message records name the input's ids) every channel keeps its id
        new_id = out.register_channel(ch.topic, ch.message_encoding, schema_ids[ch.schema_id], ch.metadata,
                                      channel_id=cid if scan.raw_chunks is not None else None)
        if cd.log_time_ns:
            out.series.append(Series(new_id, cd.log_time_ns.array(), cd.payloads, cd.publish_time_ns.array(),
                                      cd.sequence.array()))
    for name, values in scan.metadata:
        if not (was_fused and name == "fusion"):
            out.add_metadata(name, values)
    out.raw_chunks.extend(raw)
    out.attachments.extend(scan.attachments)
