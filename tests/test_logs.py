"""logs/: the MCAP log contract (read_log, write_log, write_fused, read_fused, log_info).

Authorities: mcap_ros2's own CDR encoder/decoder and writer, mcap's own readers, and two real ROS 2
recordings (../shared/data/ros2_mcap, converted by rosbags). Values round-trip exactly (float64
in, the same float64 out), so comparisons are exact, not toleranced.
"""
from __future__ import annotations

import ast
import dataclasses
import hashlib
import io
import json
import math
import struct
import zlib
from pathlib import Path

import numpy as np
import pytest
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, MessageIndex
from mcap.writer import CompressionType
from mcap.writer import Writer as McapWriter
from mcap_ros2._dynamic import generate_dynamic, serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer as Ros2Writer

import logs.mcap_file
import logs.mcap_walk
import logs.writer
import logs.topics
from fusion.errors import ConfigError, LogError, LogUnitsError
from fusion.types import Estimate, FusedExtras, GnssTrack, Measurements, Orbit, Site, Truth
from logs import format_info, log_info, read_fused, read_log, write_fused, write_log
from logs import cdr
from logs import schemas as S
from logs.mcap_walk import scan_mcap

REPO = Path(__file__).resolve().parents[1]
ROS2_DATA = REPO.parent / "shared" / "data" / "ros2_mcap"
T0_NS = 1_700_000_000_123_456_789          # 2023-11-14, an arbitrary UTC epoch with odd nanoseconds
TLE1 = "1 25544U 98067A   23318.50000000  .00016717  00000-0  30151-3 0  9990"
TLE2 = "2 25544  51.6416 247.4627 0006703 130.5360 325.0288 15.50377579425000"


def _times(n: int, period_ns: int, t0_ns: int = T0_NS) -> np.ndarray:
    return t0_ns + np.arange(n, dtype=np.int64) * period_ns


def _unit_quats(rng, n: int) -> np.ndarray:
    q = rng.normal(size=(n, 4))
    return q / np.linalg.norm(q, axis=1, keepdims=True)


def make_measurements(rng: np.random.Generator, *, n_gyro: int = 400, n_mag: int = 40, full: bool = True,
                      b_scale: float = 1.0) -> Measurements:
    """Gyro at 100 Hz, mag at 10 Hz (two NaN rows), and with ``full`` everything else the contract has."""
    b = rng.normal(size=(n_mag, 3)) * 2e-5 + np.array([2e-5, 0.0, 4e-5])
    b[[3, 7]] = np.nan
    b[5, 1] = np.nan                        # one NaN component still counts as a NaN row
    kwargs = {}
    if full:
        n_t = 20
        kwargs = dict(
            accel_body_m_s2=rng.normal(size=(n_gyro, 3)),
            site=Site(lat_deg=52.2053, lon_deg=0.1218, alt_m=20.5),
            orbit=Orbit(TLE1, TLE2),
            gnss=GnssTrack(_times(5, 1_000_000_000), rng.uniform(-60, 60, 5), rng.uniform(-180, 180, 5),
                           rng.uniform(4e5, 5e5, 5)),
            truth=Truth("ned", _times(n_t, 200_000_000), _unit_quats(rng, n_t),
                        _times(n_t, 200_000_000), rng.normal(size=(n_t, 3)),
                        _times(n_t - 5, 200_000_000), rng.normal(size=(n_t - 5, 3)) * 1e-3,
                        _times(n_t, 200_000_000), rng.normal(size=(n_t, 3)) * 3e-5),
            sensor_profile={"gyro": "mpu6050", "mag": "hmc5883l"},
        )
    return Measurements(gyro_t_ns=_times(n_gyro, 10_000_000), omega_body_rad_s=rng.normal(size=(n_gyro, 3)) * 0.1,
                        mag_t_ns=_times(n_mag, 100_000_000), b_body_T=b * b_scale, **kwargs)


def make_estimate(rng: np.random.Generator, k: int = 30, *, frame: str = "eci", omega: bool = True) -> Estimate:
    a = rng.normal(size=(k, 3, 3)) * 1e-2
    c = rng.normal(size=(k, 3, 3)) * 1e-4
    return Estimate(estimator="isam2", frame=frame, t_ns=_times(k, 100_000_000),
                    q_ref_body_wxyz=_unit_quats(rng, k), gyro_bias_body_rad_s=rng.normal(size=(k, 3)) * 1e-3,
                    cov_att_rad2=a @ a.transpose(0, 2, 1), cov_bias_rad2_s2=c @ c.transpose(0, 2, 1),
                    omega_body_rad_s=rng.normal(size=(k, 3)) if omega else None)


def _sha256(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def read_ros2_messages(path, topics=None):
    """mcap_ros2's own decoding of every message: [(channel, message, ros_msg)] in log-time order."""
    with open(path, "rb") as fh:
        reader = make_reader(fh, decoder_factories=[DecoderFactory()])
        return [(c, m, d) for _, c, m, d in reader.iter_decoded_messages(topics=topics)]


def _stamp(t_ns: int) -> dict:
    return {"sec": t_ns // 1_000_000_000, "nanosec": t_ns % 1_000_000_000}


@pytest.fixture
def rng():
    return np.random.default_rng(1124)


@pytest.fixture
def log_path(tmp_path, rng):
    path = tmp_path / "sim.mcap"
    meas = make_measurements(rng)
    write_log(path, meas, metadata={"scenario": {"name": "tumble", "seed": "7"}})
    return path, meas


# ---------------------------------------------------------------------------------------------
# Round trips

def assert_measurements_equal(got: Measurements, want: Measurements) -> None:
    np.testing.assert_array_equal(got.gyro_t_ns, want.gyro_t_ns)
    np.testing.assert_array_equal(got.omega_body_rad_s, want.omega_body_rad_s)
    np.testing.assert_array_equal(got.mag_t_ns, want.mag_t_ns)
    np.testing.assert_array_equal(got.b_body_T, want.b_body_T)          # NaN rows in the same places
    if want.accel_body_m_s2 is None:
        assert got.accel_body_m_s2 is None
    else:
        np.testing.assert_array_equal(got.accel_body_m_s2, want.accel_body_m_s2)
    assert got.site == want.site and got.orbit == want.orbit
    assert got.sensor_profile == want.sensor_profile
    if want.gnss is None:
        assert got.gnss is None
    else:
        for name in ("t_ns", "lat_deg", "lon_deg", "alt_m"):
            np.testing.assert_array_equal(getattr(got.gnss, name), getattr(want.gnss, name))
    if want.truth is None:
        assert got.truth is None
    else:
        assert got.truth.frame == want.truth.frame
        for name in ("attitude_t_ns", "q_ref_body_wxyz", "rate_t_ns", "omega_body_rad_s", "bias_t_ns",
                     "gyro_bias_body_rad_s", "field_t_ns", "b_ref_T"):
            np.testing.assert_array_equal(getattr(got.truth, name), getattr(want.truth, name), err_msg=name)


def test_write_read_round_trip_is_exact(log_path):
    path, meas = log_path
    got = read_log(path)
    assert_measurements_equal(got, meas)
    assert got.source == str(path)
    assert got.notes["mag_nan"] == 3
    assert got.notes["topics"] == {"gyro": "/imu", "mag": "/mag", "gnss": "/gnss"}
    assert got.notes["scenario"] == {"name": "tumble", "seed": "7"}
    assert got.notes["gyro_duplicates"] == 0 and got.notes["truncated"] is False
    assert got.notes["warnings"] == []


def test_minimal_log_round_trip_has_no_optional_parts(tmp_path, rng):
    meas = make_measurements(rng, full=False)
    write_log(tmp_path / "m.mcap", meas)
    got = read_log(tmp_path / "m.mcap")
    assert_measurements_equal(got, meas)
    assert got.accel_body_m_s2 is None and got.truth is None and not got.has_position


def test_site_argument_overrides_metadata(log_path):
    path, _ = log_path
    site = Site(lat_deg=-33.9, lon_deg=18.4, alt_m=5.0)
    got = read_log(path, site=site)
    assert got.site == site and got.notes["site_source"] == "argument"


def test_quaternions_are_xyzw_on_the_wire(log_path):
    """The scalar goes last in ROS: decode /truth/attitude with mcap_ros2 and compare to our _wxyz."""
    path, meas = log_path
    _, _, msg = read_ros2_messages(path, topics=["/truth/attitude"])[0]
    np.testing.assert_array_equal([msg.quaternion.w, msg.quaternion.x, msg.quaternion.y, msg.quaternion.z],
                                  meas.truth.q_ref_body_wxyz[0])
    assert msg.header.frame_id == "ned"


@pytest.mark.parametrize("omega", [True, False])
def test_write_fused_round_trip(tmp_path, rng, omega):
    est = make_estimate(rng, omega=omega)
    write_fused(tmp_path / "f.mcap", est)
    got = read_fused(tmp_path / "f.mcap")
    assert got.estimator == "isam2" and got.frame == "eci"
    np.testing.assert_array_equal(got.t_ns, est.t_ns)
    np.testing.assert_array_equal(got.q_ref_body_wxyz, est.q_ref_body_wxyz)
    np.testing.assert_array_equal(got.gyro_bias_body_rad_s, est.gyro_bias_body_rad_s)
    np.testing.assert_array_equal(got.cov_att_rad2, est.cov_att_rad2)
    # only sigmas are logged: the read-back bias covariance is the diagonal, to the last bit of sqrt^2
    var = np.diagonal(est.cov_bias_rad2_s2, axis1=1, axis2=2)
    np.testing.assert_array_equal(np.diagonal(got.cov_bias_rad2_s2, axis1=1, axis2=2), np.sqrt(var) ** 2)
    np.testing.assert_allclose(np.diagonal(got.cov_bias_rad2_s2, axis1=1, axis2=2), var, rtol=1e-15)
    if omega:
        np.testing.assert_array_equal(got.omega_body_rad_s, est.omega_body_rad_s)
    else:
        assert got.omega_body_rad_s is None


def test_read_fused_dense_rows_hold_the_bias_when_the_last_epoch_is_after_the_last_row(tmp_path, rng):
    """A filter's last epoch (a magnetometer update) can come after the last gyro sample: the dense attitude
    rows still read back, each with the bias of the last epoch at or before it."""
    import dataclasses as dc
    est = make_estimate(rng, k=10)                                   # epochs every 100 ms
    t_dense = est.t_ns[0] + np.arange(0, 880_000_000, 20_000_000)    # ends 20 ms before the last epoch (900 ms)
    n = len(t_dense)
    dense = dc.replace(est, t_ns=t_dense, q_ref_body_wxyz=_unit_quats(rng, n),
                       gyro_bias_body_rad_s=np.zeros((n, 3)), cov_att_rad2=np.tile(np.eye(3) * 1e-6, (n, 1, 1)),
                       cov_bias_rad2_s2=np.tile(np.eye(3) * 1e-8, (n, 1, 1)), omega_body_rad_s=np.zeros((n, 3)))
    write_fused(tmp_path / "f.mcap", est, dense=dense)
    got = read_fused(tmp_path / "f.mcap")
    np.testing.assert_array_equal(got.t_ns, t_dense)
    j = np.searchsorted(est.t_ns, t_dense, side="right") - 1
    np.testing.assert_array_equal(got.gyro_bias_body_rad_s, est.gyro_bias_body_rad_s[j])


def test_write_fused_topics_as_foxglove_sees_them(tmp_path, rng):
    """Decode every output message with mcap_ros2 and check the contract's fields."""
    est = make_estimate(rng, k=5, frame="enu")
    write_fused(tmp_path / "f.mcap", est)
    by_topic: dict = {}
    for channel, message, ros_msg in read_ros2_messages(tmp_path / "f.mcap"):
        by_topic.setdefault(channel.topic, []).append(ros_msg)
        assert message.log_time == message.publish_time
        stamp = ros_msg.transforms[0].header.stamp if channel.topic == "/tf" else ros_msg.header.stamp
        assert message.log_time == stamp.sec * 1_000_000_000 + stamp.nanosec
    assert sorted(by_topic) == ["/fusion/attitude_sigma_ref", "/fusion/gyro_bias", "/fusion/gyro_bias_sigma", "/fusion/imu", "/tf"]
    imu = by_topic["/fusion/imu"][2]
    assert imu.header.frame_id == "enu"
    o = imu.orientation
    np.testing.assert_array_equal([o.w, o.x, o.y, o.z], est.q_ref_body_wxyz[2])
    np.testing.assert_array_equal(imu.orientation_covariance, est.cov_att_rad2[2].ravel())
    assert imu.angular_velocity_covariance[0] == -1 and imu.linear_acceleration_covariance[0] == -1
    tf = by_topic["/tf"][2].transforms
    assert len(tf) == 1 and tf[0].header.frame_id == "enu" and tf[0].child_frame_id == "body"
    r, tr = tf[0].transform.rotation, tf[0].transform.translation
    np.testing.assert_array_equal([r.w, r.x, r.y, r.z], est.q_ref_body_wxyz[2])
    assert (tr.x, tr.y, tr.z) == (0.0, 0.0, 0.0)
    sigma = by_topic["/fusion/gyro_bias_sigma"][2].vector
    np.testing.assert_array_equal([sigma.x, sigma.y, sigma.z], np.sqrt(np.diag(est.cov_bias_rad2_s2[2])))


def test_write_fused_copy_from_keeps_input_and_input_untouched(log_path, tmp_path, rng):
    path, meas = log_path
    before = _sha256(path)
    assert_measurements_equal(read_log(path), meas)
    assert _sha256(path) == before                                   # read_log never writes
    est = make_estimate(rng)
    out = tmp_path / "sim.fused.mcap"
    write_fused(out, est, copy_from=str(path))
    assert _sha256(path) == before                                   # nor does write_fused(copy_from=)
    assert_measurements_equal(read_log(out), meas)                   # /fusion/imu is not a gyro candidate
    np.testing.assert_array_equal(read_fused(out).q_ref_body_wxyz, est.q_ref_body_wxyz)
    info = log_info(out)
    assert set(info["metadata"]) == {"site", "orbit", "sensor_profile", "scenario", "fusion"}
    # a second run on the fused file replaces the estimate instead of stacking a second one
    est2 = make_estimate(rng)
    out2 = tmp_path / "again.mcap"
    write_fused(out2, est2, copy_from=str(out))
    info2 = log_info(out2)
    assert info2["topics"]["/tf"]["count"] == len(est2.t_ns)
    assert info2["topics"]["/fusion/imu"]["count"] == len(est2.t_ns)
    np.testing.assert_array_equal(read_fused(out2).q_ref_body_wxyz, est2.q_ref_body_wxyz)
    with pytest.raises(LogError, match="output path other than the input"):
        write_fused(path, est, copy_from=str(path))
    assert _sha256(path) == before


# ---------------------------------------------------------------------------------------------
# Our CDR against mcap_ros2's

def _random_fields(rng, schema_name: str, n: int) -> dict:
    if schema_name == S.IMU:
        return {name: rng.normal(size=(n, k)) for name, k in
                (("orientation", 4), ("orientation_covariance", 9), ("angular_velocity", 3),
                 ("angular_velocity_covariance", 9), ("linear_acceleration", 3),
                 ("linear_acceleration_covariance", 9))}
    if schema_name == S.MAGNETIC_FIELD:
        return {"magnetic_field": rng.normal(size=(n, 3)), "magnetic_field_covariance": rng.normal(size=(n, 9))}
    if schema_name == S.NAV_SAT_FIX:
        return {"status": rng.integers(-1, 3, n), "service": rng.integers(0, 16, n), "latitude": rng.normal(size=n),
                "longitude": rng.normal(size=n), "altitude": rng.normal(size=n),
                "position_covariance": rng.normal(size=(n, 9)), "position_covariance_type": rng.integers(0, 4, n)}
    if schema_name == S.QUATERNION_STAMPED:
        return {"quaternion": rng.normal(size=(n, 4))}
    if schema_name == S.VECTOR3_STAMPED:
        return {"vector": rng.normal(size=(n, 3))}
    if schema_name == S.MAG_RESIDUAL:
        return {"residual_tesla": rng.normal(size=(n, 3)), "norm_tesla": rng.normal(size=n),
                "normalized": rng.normal(size=n)}
    if schema_name == S.ATTITUDE_ERROR:
        return {"rotation_vector_rad": rng.normal(size=(n, 3)), "angle_rad": rng.normal(size=n),
                "angle_deg": rng.normal(size=n)}
    return {"translation": rng.normal(size=(n, 3)), "rotation": rng.normal(size=(n, 4))}


def _ros_to_row(schema_name: str, msg) -> dict:
    return cdr._row_from_ros(schema_name, msg)      # field extraction only; the bytes were decoded by mcap_ros2


@pytest.mark.parametrize("schema_name", sorted(cdr.LAYOUT_SPECS))
@pytest.mark.parametrize("frame_id", ["body", "", "ardrone_base_link", "ab"])   # string lengths shift alignment
def test_our_cdr_matches_mcap_ros2_both_ways(rng, schema_name, frame_id):
    n = 4
    t = _times(n, 12_345_678)
    fields = _random_fields(rng, schema_name, n)
    ours = cdr.encode(schema_name, t, frame_id, child_frame_id="body", **fields)
    decoder = generate_dynamic(schema_name, S.MSGDEF_TEXT[schema_name])[schema_name]
    encoder = serialize_dynamic(schema_name, S.MSGDEF_TEXT[schema_name])[schema_name]
    ours_decoded = cdr.decode(schema_name, ours)
    for i in range(n):
        msg = decoder(ours[i])                                  # mcap_ros2 reads our bytes ...
        row = _ros_to_row(schema_name, msg)
        assert row["stamp_ns"] == t[i] and row["frame_id"] == frame_id
        for name, value in fields.items():
            np.testing.assert_array_equal(row[name], value[i], err_msg=name)
        theirs = encoder(msg)                                   # ... and writes the very same bytes
        assert theirs == ours[i]
        assert cdr.decode(schema_name, [theirs])["stamp_ns"][0] == t[i]
    for name, value in fields.items():                           # our decoder reads our bytes
        np.testing.assert_array_equal(ours_decoded[name], value, err_msg=name)
    assert list(ours_decoded["frame_id"]) == [frame_id] * n


def test_decoder_handles_mixed_frame_ids_and_falls_back_for_big_endian(rng):
    t = _times(6, 1_000)
    f = _random_fields(rng, S.VECTOR3_STAMPED, 6)
    payloads = cdr.encode(S.VECTOR3_STAMPED, t[:3], "a", vector=f["vector"][:3]) + \
        cdr.encode(S.VECTOR3_STAMPED, t[3:5], "frame_two", vector=f["vector"][3:5])
    # a big-endian CDR message (representation id 00 00) takes the mcap_ros2 fallback
    be = struct.pack(">HHiiI", 0, 0, int(t[5] // 10**9), int(t[5] % 10**9), 2) + b"b\x00" + b"\x00" * 2 + \
        struct.pack(">ddd", *f["vector"][5])
    d = cdr.decode(S.VECTOR3_STAMPED, payloads + [be])
    np.testing.assert_array_equal(d["vector"], f["vector"])
    np.testing.assert_array_equal(d["stamp_ns"], t)
    assert list(d["frame_id"]) == ["a"] * 3 + ["frame_two"] * 2 + ["b"]


def test_decode_of_some_fields_gives_the_full_decode_of_those(rng):
    """read_log decodes only the fields it uses; they are the full decode's, bit for bit, also for a
    row that needs the mcap_ros2 fallback (a big-endian payload)."""
    t = _times(6, 10_000_000)
    f = _random_fields(rng, S.IMU, 6)
    payloads = cdr.encode(S.IMU, t, "body", **f)
    full = cdr.decode(S.IMU, payloads)
    some = cdr.decode(S.IMU, payloads, fields=("angular_velocity",))
    assert set(some) == {"stamp_ns", "stamp_ok", "angular_velocity"}
    for name in some:
        np.testing.assert_array_equal(some[name], full[name])
    v = _random_fields(rng, S.VECTOR3_STAMPED, 3)["vector"]
    be = struct.pack(">HHiiI", 0, 0, int(t[2] // 10**9), int(t[2] % 10**9), 2) + b"b\x00" + b"\x00" * 2 + \
        struct.pack(">ddd", *v[2])                # representation id 00 00: CDR big-endian, the fallback
    vec = cdr.encode(S.VECTOR3_STAMPED, t[:2], "a", vector=v[:2]) + [be]
    d = cdr.decode(S.VECTOR3_STAMPED, vec, fields=("vector",))
    assert set(d) == {"stamp_ns", "stamp_ok", "vector"}
    np.testing.assert_array_equal(d["vector"], v)
    np.testing.assert_array_equal(d["stamp_ns"], t[:3])
    with pytest.raises(KeyError, match="no fields"):
        cdr.decode(S.IMU, payloads, fields=("angular_rate",))


def _write_with_mcap_ros2(path, *, imu_topics=("/imu",), mag_topic="/mag", stamps=None, rng=None,
                          frame_id="imu_link", compression=CompressionType.ZSTD):
    """A log written by mcap_ros2's own Writer (its own CDR encoder). Returns the values written."""
    rng = rng or np.random.default_rng(5)
    stamps = _times(30, 10_000_000) if stamps is None else stamps
    n = len(stamps)
    omega = rng.normal(size=(n, 3))
    acc = rng.normal(size=(n, 3))
    b = rng.normal(size=(n, 3)) * 3e-5
    b[4] = np.nan
    with open(path, "wb") as fh:
        w = Ros2Writer(fh, compression=compression)
        imu_schema = w.register_msgdef(S.IMU, S.MSGDEF_TEXT[S.IMU])
        mag_schema = w.register_msgdef(S.MAGNETIC_FIELD, S.MSGDEF_TEXT[S.MAGNETIC_FIELD])
        fix_schema = w.register_msgdef(S.NAV_SAT_FIX, S.MSGDEF_TEXT[S.NAV_SAT_FIX])
        for i, t in enumerate(stamps.tolist()):
            log_time = T0_NS + i                         # distinct from the stamps on purpose
            for topic in imu_topics:
                w.write_message(topic, imu_schema, {
                    "header": {"stamp": _stamp(t), "frame_id": frame_id},
                    "orientation": {"x": 0.0, "y": 0.0, "z": 0.0, "w": 1.0},
                    "orientation_covariance": [-1.0] + [0.0] * 8,
                    "angular_velocity": dict(zip("xyz", omega[i].tolist())),
                    "linear_acceleration": dict(zip("xyz", acc[i].tolist())),
                }, log_time=log_time)
            w.write_message(mag_topic, mag_schema, {"header": {"stamp": _stamp(t), "frame_id": frame_id},
                                                    "magnetic_field": dict(zip("xyz", b[i].tolist()))},
                            log_time=log_time)
        w.write_message("/fix", fix_schema, {"header": {"stamp": _stamp(int(stamps[0])), "frame_id": "gps"},
                                             "status": {"status": 0, "service": 1}, "latitude": 47.5,
                                             "longitude": 8.25, "altitude": 400.125}, log_time=T0_NS)
        w.add_metadata("site", {"lat_deg": "47.5", "lon_deg": "8.25", "alt_m": "400"})
        w.add_metadata("sensor_profile", {"gyro": "bmi088", "mag": "rm3100"})
        w.finish()
    return omega, acc, b


@pytest.mark.parametrize("compression", [CompressionType.ZSTD, CompressionType.LZ4, CompressionType.NONE])
def test_file_written_by_mcap_ros2_writer_is_read_exactly(tmp_path, compression):
    path = tmp_path / "foreign.mcap"
    stamps = _times(30, 10_000_000)
    omega, acc, b = _write_with_mcap_ros2(path, imu_topics=("/sensors/gyro",), mag_topic="/sensors/compass",
                                          stamps=stamps, compression=compression)
    m = read_log(path)                                 # topics found by schema: no /imu, /mag, /gnss
    assert m.notes["topics"] == {"gyro": "/sensors/gyro", "mag": "/sensors/compass", "gnss": "/fix"}
    np.testing.assert_array_equal(m.gyro_t_ns, stamps)        # header.stamp, not log_time
    np.testing.assert_array_equal(m.omega_body_rad_s, omega)
    np.testing.assert_array_equal(m.accel_body_m_s2, acc)
    np.testing.assert_array_equal(m.b_body_T, b)
    assert m.notes["mag_nan"] == 1
    assert m.site == Site(47.5, 8.25, 400.0)
    assert m.sensor_profile == {"gyro": "bmi088", "mag": "rm3100"}
    np.testing.assert_array_equal(m.gnss.alt_m, [400.125])


def test_order_duplicates_and_zero_stamps(tmp_path):
    """Sorted by header.stamp; a repeated stamp keeps the first message; stamp 0 -> log_time."""
    stamps = _times(8, 10_000_000)[[0, 2, 1, 3, 3, 4, 6, 5]]
    stamps[5] = 0                                   # this message's log_time is T0_NS + 5
    path = tmp_path / "odd.mcap"
    omega, _, _ = _write_with_mcap_ros2(path, stamps=stamps)
    m = read_log(path)
    assert m.notes["gyro_duplicates"] == 1 and m.notes["mag_duplicates"] == 1
    assert m.notes["gyro_stamp_from_log_time"] == 1
    assert m.notes["gyro_out_of_order"] >= 2
    assert np.all(np.diff(m.gyro_t_ns) > 0)
    expected_t = np.sort(np.unique(np.where(stamps == 0, T0_NS + 5, stamps)))
    np.testing.assert_array_equal(m.gyro_t_ns, expected_t)
    i_dup = int(np.searchsorted(m.gyro_t_ns, stamps[3]))
    np.testing.assert_array_equal(m.omega_body_rad_s[i_dup], omega[3])      # the first of the two


def test_our_file_is_valid_for_mcap_readers(log_path):
    """mcap's seeking reader (summary, chunk indexes), its CRC-checking stream reader, and the footer CRC."""
    path, meas = log_path
    data = path.read_bytes()
    reader = make_reader(io.BytesIO(data), validate_crcs=True)
    summary = reader.get_summary()
    counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
    assert counts["/imu"] == len(meas.gyro_t_ns) and counts["/mag"] == len(meas.mag_t_ns)
    assert counts["/truth/gyro_bias"] == len(meas.truth.bias_t_ns)
    assert summary.statistics.message_start_time == T0_NS
    assert reader.get_header().library == logs.mcap_file.LIBRARY
    times = [m.log_time for _, _, m in reader.iter_messages()]
    assert times == sorted(times) and len(times) == summary.statistics.message_count
    assert [md.name for md in reader.iter_metadata()] == ["site", "orbit", "sensor_profile", "scenario"]
    n_stream = sum(1 for _ in NonSeekingReader(io.BytesIO(data), validate_crcs=True).iter_messages())
    assert n_stream == summary.statistics.message_count
    # Footer: summary_start u64, summary_offset_start u64, summary_crc u32 over summary .. offset_start
    footer_at = len(data) - 8 - (1 + 8 + 20)
    summary_start = int.from_bytes(data[footer_at + 9:footer_at + 17], "little")
    crc = int.from_bytes(data[footer_at + 25:footer_at + 29], "little")
    assert crc == zlib.crc32(data[summary_start:footer_at + 25])
    # every MessageIndex entry points at a Message record of its channel with its log_time
    # (Foxglove's indexed reader relies on them; mcap's Python reader does not read them)
    n_indexed = 0
    for ci in summary.chunk_indexes:
        stream = ReadDataStream(io.BytesIO(data[ci.chunk_start_offset + 9:ci.chunk_start_offset + ci.chunk_length]))
        records = zstandard.decompress(Chunk.read(stream).data, max_output_size=ci.uncompressed_size)
        for channel_id, offset in ci.message_index_offsets.items():
            index = MessageIndex.read(ReadDataStream(io.BytesIO(data[offset + 9:])))
            assert index.channel_id == channel_id
            for log_time, at in index.records:
                opcode, _, cid, _, t = struct.unpack_from("<BQHIQ", records, at)
                assert (opcode, cid, t) == (Opcode.MESSAGE, channel_id, log_time)
                n_indexed += 1
    assert n_indexed == summary.statistics.message_count


def test_determinism_same_input_same_bytes(tmp_path, rng):
    meas = make_measurements(rng)
    est = make_estimate(rng)
    write_log(tmp_path / "a.mcap", meas, metadata={"scenario": {"seed": "1"}})
    write_log(tmp_path / "b.mcap", meas, metadata={"scenario": {"seed": "1"}})
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()
    write_fused(tmp_path / "fa.mcap", est, copy_from=str(tmp_path / "a.mcap"))
    write_fused(tmp_path / "fb.mcap", est, copy_from=str(tmp_path / "a.mcap"))
    assert (tmp_path / "fa.mcap").read_bytes() == (tmp_path / "fb.mcap").read_bytes()


def _records(path) -> list:
    """(opcode, body length) of the file's top-level records, framing walked by hand (MCAP spec)."""
    data = Path(path).read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        out.append((opcode, length))
        pos += 9 + length
    return out


def _decoded_topics(path) -> dict:
    """topic -> every array decode_topic gives, plus the MCAP publish times and sequence numbers."""
    scan = scan_mcap(path, keep_all=True)
    out = {}
    for topic, cds in scan.topics().items():
        d = logs.topics.decode_topic(scan, topic, cds[0].schema_name, "test")
        d["publish_time_ns"] = np.concatenate([cd.publish_time_ns.array() for cd in cds])
        d["sequence"] = np.concatenate([cd.sequence.array() for cd in cds])
        out[topic] = d
    return out


def test_log_written_read_and_rewritten_decodes_to_identical_arrays(tmp_path, rng, monkeypatch):
    """write_log -> read_log -> write_log -> read_log, and a fused copy of a fused copy: every array equal
    to the bit (assert_array_equal: NaN rows in the same places). Small chunks, so that every topic spans
    many chunks and the payload blocks of several chunks are joined."""
    monkeypatch.setattr(logs.mcap_file, "CHUNK_SIZE_BYTES", 16 * 1024)     # ~45 Imu messages a chunk
    meas = make_measurements(rng, n_gyro=3000, n_mag=300)
    write_log(tmp_path / "a.mcap", meas)
    first = read_log(tmp_path / "a.mcap")
    assert_measurements_equal(first, meas)
    write_log(tmp_path / "b.mcap", first)
    assert_measurements_equal(read_log(tmp_path / "b.mcap"), first)
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()   # no metadata lost here

    est = make_estimate(rng, k=300)
    dense = make_estimate(rng, k=3000)
    dense = Estimate(estimator="isam2", frame="eci", t_ns=meas.gyro_t_ns, q_ref_body_wxyz=dense.q_ref_body_wxyz,
                     gyro_bias_body_rad_s=dense.gyro_bias_body_rad_s, cov_att_rad2=dense.cov_att_rad2,
                     cov_bias_rad2_s2=dense.cov_bias_rad2_s2, omega_body_rad_s=dense.omega_body_rad_s)
    write_fused(tmp_path / "f1.mcap", est, copy_from=str(tmp_path / "a.mcap"), dense=dense)
    write_fused(tmp_path / "f2.mcap", est, copy_from=str(tmp_path / "f1.mcap"), dense=dense)
    one, two = _decoded_topics(tmp_path / "f1.mcap"), _decoded_topics(tmp_path / "f2.mcap")
    assert set(one) == set(two) and len(one["/fusion/imu"]["stamp_ns"]) == 3000
    for topic in one:
        assert set(one[topic]) == set(two[topic]), topic
        for name in one[topic]:
            np.testing.assert_array_equal(one[topic][name], two[topic][name], err_msg=f"{topic} {name}")
    assert_measurements_equal(read_log(tmp_path / "f2.mcap"), meas)
    # the input's chunks are copied whole, so in file order they come before the estimate's chunks and
    # overlap them in time: a reader playing by log time (mcap's indexed reader, as Foxglove's and
    # ros2 bag's do, through the chunk indexes) merges them; in file order each channel stays in order
    n_all = sum(len(d["stamp_ns"]) for d in two.values())
    with open(tmp_path / "f2.mcap", "rb") as fh:
        times = [m.log_time for _, _, m in make_reader(fh).iter_messages(log_time_order=True)]
    assert len(times) == n_all and times == sorted(times)
    with open(tmp_path / "f2.mcap", "rb") as fh:
        per_channel: dict = {}
        for _, ch, m in NonSeekingReader(fh).iter_messages(log_time_order=False):
            per_channel.setdefault(ch.topic, []).append(m.log_time)
    assert sum(map(len, per_channel.values())) == n_all
    for topic, t in per_channel.items():
        assert t == sorted(t), topic


def _chunk_records(path) -> list[bytes]:
    """The bytes of every top-level Chunk record of the file (framing walked by hand, MCAP spec)."""
    data = Path(path).read_bytes()
    pos, out = 8, []
    while pos + 9 <= len(data) - 8:
        opcode, length = struct.unpack_from("<BQ", data, pos)
        if opcode == Opcode.CHUNK:
            out.append(data[pos:pos + 9 + length])
        pos += 9 + length
    return out


def test_write_fused_copies_the_input_chunks_whole(tmp_path, rng, monkeypatch):
    """write_fused(copy_from=) copies every chunk of a plain input byte for byte (nothing decompressed or
    compressed again) and indexes it anew: mcap's CRC-checking readers and our MessageIndex check accept
    the file and every input message decodes as before. A fused input's chunks hold /fusion/* and /tf,
    which the new estimate replaces: those are walked message by message (and left out) instead."""
    monkeypatch.setattr(logs.mcap_file, "CHUNK_SIZE_BYTES", 16 * 1024)     # many chunks in each file
    meas = make_measurements(rng, n_gyro=3000, n_mag=300)
    write_log(tmp_path / "a.mcap", meas)
    est = make_estimate(rng, k=300)
    write_fused(tmp_path / "f1.mcap", est, copy_from=str(tmp_path / "a.mcap"))
    inputs, fused = _chunk_records(tmp_path / "a.mcap"), _chunk_records(tmp_path / "f1.mcap")
    assert len(inputs) > 10 and fused[:len(inputs)] == inputs
    scan = scan_mcap(tmp_path / "f1.mcap", keep_all=True, raw_chunks=True,
                     raw_exclude_topics=logs.writer.FUSED_TOPICS + (S.TOPIC_TF,))
    assert len(scan.raw_chunks) == len(inputs)            # ours hold /fusion/* and /tf: walked, not kept
    data = (tmp_path / "f1.mcap").read_bytes()
    summary = make_reader(io.BytesIO(data), validate_crcs=True).get_summary()
    for ci in summary.chunk_indexes:                       # each MessageIndex entry names its message
        records = zstandard.decompress(Chunk.read(ReadDataStream(io.BytesIO(
            data[ci.chunk_start_offset + 9:ci.chunk_start_offset + ci.chunk_length]))).data,
            max_output_size=ci.uncompressed_size)
        n = 0
        for channel_id, offset in ci.message_index_offsets.items():
            index = MessageIndex.read(ReadDataStream(io.BytesIO(data[offset + 9:])))
            for log_time, at in index.records:
                opcode, _, cid, _, t = struct.unpack_from("<BQHIQ", records, at)
                assert (opcode, cid, t) == (Opcode.MESSAGE, channel_id, log_time)
                n += 1
        pos, n_records = 0, 0                              # and every message of the chunk is indexed
        while pos < len(records):
            n_records += 1
            pos += 9 + struct.unpack_from("<BQ", records, pos)[1]
        assert n == n_records
    n_stream = sum(1 for _ in NonSeekingReader(io.BytesIO(data), validate_crcs=True).iter_messages())
    assert n_stream == summary.statistics.message_count == sum(summary.statistics.channel_message_counts.values())
    assert_measurements_equal(read_log(tmp_path / "f1.mcap"), meas)
    np.testing.assert_array_equal(read_fused(tmp_path / "f1.mcap").q_ref_body_wxyz, est.q_ref_body_wxyz)
    # a fused input: the chunks of its old estimate (/fusion/*, /tf) are walked and left out, its copied
    # input chunks are copied whole again
    est2 = make_estimate(rng, k=200)                       # another estimate: none of its chunks is f1's
    write_fused(tmp_path / "f2.mcap", est2, copy_from=str(tmp_path / "f1.mcap"))
    assert set(_chunk_records(tmp_path / "f2.mcap")) & set(fused) == set(inputs)
    info = log_info(tmp_path / "f2.mcap")
    assert info["topics"]["/fusion/imu"]["count"] == len(est2.t_ns) and info["topics"]["/imu"]["count"] == 3000
    np.testing.assert_array_equal(read_fused(tmp_path / "f2.mcap").q_ref_body_wxyz, est2.q_ref_body_wxyz)


def test_chunks_read_from_their_index_match_the_record_walk(multi_chunk_log, monkeypatch):
    """The vectorised chunk read (message offsets from the MessageIndex records) gives what the
    record-by-record walk gives, and is not taken when the index does not tile the chunk."""
    path, _ = multi_chunk_log
    calls = {"walk": 0}
    walk = logs.mcap_walk._walk_records

    def counting_walk(*args):
        calls["walk"] += 1
        return walk(*args)

    def columns(scan):
        return {cid: (cd.log_time_ns.array().tolist(), cd.publish_time_ns.array().tolist(),
                      cd.sequence.array().tolist(), list(cd.payloads)) for cid, cd in scan.channels.items()}

    monkeypatch.setattr(logs.mcap_walk, "_walk_records", counting_walk)
    fast = scan_mcap(path, keep_all=True)
    n_chunks = sum(1 for r in _records(path) if r[0] == Opcode.CHUNK)
    assert n_chunks > 20 and calls["walk"] == 0                          # every chunk read from its index
    imu = next(cd for cd in fast.channels.values() if cd.channel.topic == "/imu")
    assert len(imu.payloads.blocks()) == n_chunks < len(imu.payloads) / 20   # a block a chunk, not one a message

    offsets = logs.mcap_walk._indexed_message_offsets
    for name, hint in (("no index", lambda buf, end: None),
                       ("an index missing a message", lambda buf, end: (lambda o: None if o is None else o[:-1])(
                           offsets(buf, end))),
                       ("an index with a bogus offset", lambda buf, end: (lambda o: None if o is None else np.sort(
                           np.append(o, o[-1] + 1)))(offsets(buf, end)))):
        calls["walk"] = 0
        monkeypatch.setattr(logs.mcap_walk, "_indexed_message_offsets", hint)
        slow = scan_mcap(path, keep_all=True)
        assert calls["walk"] == n_chunks, name
        assert columns(slow) == columns(fast), name
    monkeypatch.setattr(logs.mcap_walk, "_indexed_message_offsets", offsets)


def test_logs_imports_no_estimator_or_cli():
    # the shared vocabulary, the one atomic writer (fusion.atomic: plain file plumbing, no format) and the
    # one definition of a gap (fusion.gaps, numpy only); not the package root `fusion`, whose __init__
    # reaches fusion.api and so logs/ again (an import cycle); fusion.heap (ctypes only: the writer gives its
    # freed chunk buffers back to the system, issue #17); fusion.constants (numbers only: GM for the units gate's
    # orbit radius); fusion.saturation (numpy only: the one definition of a clipped gyro sample, as fusion.gaps)
    allowed = {"fusion.types", "fusion.errors", "fusion.units", "fusion.atomic", "fusion.version", "fusion.gaps",
               "fusion.heap", "fusion.constants", "fusion.saturation"}
    for path in (REPO / "logs").glob("*.py"):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
                [node.module] if isinstance(node, ast.ImportFrom) and node.module and node.level == 0 else []
            for name in names:
                if name.split(".")[0] in ("fusion", "factors"):
                    assert name in allowed, f"{path.name} imports {name}"


# ---------------------------------------------------------------------------------------------
# Real ROS 2 recordings

REAL = [
    ("ardrone_imu_ros2.mcap", "/ardrone/imu", "/ardrone/mag", 4308, 4308, 0, 92.4),
    ("phidgets_imu_upside_down_ros2.mcap", "/imu/data_raw", "/imu/mag", 13964, 13964, 6990, 56.2),
]


@pytest.mark.parametrize("name, gyro, mag, n_gyro, n_mag, n_nan, span_s", REAL)
def test_real_ros2_logs(name, gyro, mag, n_gyro, n_mag, n_nan, span_s):
    path = ROS2_DATA / name
    if not path.exists():
        pytest.skip(f"real ROS 2 data not found at {path} (shared/data is beside the repo)")
    before = _sha256(path)
    m = read_log(path)
    assert _sha256(path) == before
    assert m.notes["topics"] == {"gyro": gyro, "mag": mag, "gnss": None}
    assert len(m.gyro_t_ns) == n_gyro and len(m.mag_t_ns) == n_mag
    assert m.notes["mag_nan"] == n_nan and m.notes["gyro_duplicates"] == 0
    assert (m.gyro_t_ns[-1] - m.gyro_t_ns[0]) * 1e-9 == pytest.approx(span_s, abs=0.05)
    assert m.accel_body_m_s2 is not None
    info = log_info(path)
    json.dumps(info, allow_nan=False)
    assert info["topics"][gyro]["count"] == n_gyro and info["topics"][mag]["nan_count"] == n_nan
    assert info["span"]["duration_s"] == pytest.approx(span_s, abs=0.05)
    text = format_info(info)
    assert gyro in text and mag in text and str(n_gyro) in text


def test_real_ardrone_magnetometer_is_normalised_not_geomagnetic():
    """Its |B| is exactly 100 uT at every sample (a direction scaled to 1e-4 T, not a measured field):
    inside read_log's gate, outside 15-70 uT, so log_info warns."""
    path = ROS2_DATA / "ardrone_imu_ros2.mcap"
    if not path.exists():
        pytest.skip(f"real ROS 2 data not found at {path}")
    m = read_log(path)
    np.testing.assert_allclose(np.linalg.norm(m.b_body_T, axis=1), 1e-4, rtol=1e-7)
    info = log_info(path)
    assert any("100 uT is outside the geomagnetic 15-70 uT" in w for w in info["warnings"])


@pytest.mark.parametrize("name", [r[0] for r in REAL])
def test_our_record_walk_matches_mcap_library(name):
    path = ROS2_DATA / name
    if not path.exists():
        pytest.skip(f"real ROS 2 data not found at {path}")
    ours = scan_mcap(path, keep_all=True)
    theirs: dict = {}
    with open(path, "rb") as fh:
        for _, channel, message in NonSeekingReader(fh).iter_messages(log_time_order=False):
            theirs.setdefault(channel.topic, []).append((message.log_time, message.publish_time, message.data))
    got = {cd.channel.topic: list(zip(cd.log_time_ns, cd.publish_time_ns, cd.payloads))
           for cd in ours.channels.values()}
    assert got == theirs
    assert ours.footer and not ours.truncated


# ---------------------------------------------------------------------------------------------
# Errors: one line, file named, expected and got

def test_error_nonexistent_file(tmp_path):
    with pytest.raises(LogError, match=r"nope\.mcap: expected an MCAP file, got no such file"):
        read_log(tmp_path / "nope.mcap")


def test_error_not_an_mcap(tmp_path):
    p = tmp_path / "notes.txt"
    p.write_text("timestamp,gx,gy,gz\n")
    with pytest.raises(LogError, match=r"notes\.txt: expected an MCAP file .* not an MCAP \(bad magic\)"):
        read_log(p)
    with pytest.raises(LogError, match="bad magic"):
        log_info(p)


@pytest.fixture
def multi_chunk_log(tmp_path, rng, monkeypatch):
    monkeypatch.setattr(logs.mcap_file, "CHUNK_SIZE_BYTES", 16 * 1024)     # ~45 Imu messages a chunk
    meas = make_measurements(rng, n_gyro=1000, n_mag=100, full=False)
    path = tmp_path / "chunks.mcap"
    write_log(path, meas)
    return path, meas


def test_truncated_in_first_chunk_is_a_log_error(multi_chunk_log, tmp_path):
    path, _ = multi_chunk_log
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:3000])
    with pytest.raises(LogError, match=r"cut\.mcap: truncated or corrupt MCAP \(.*\): .*gyro"):
        read_log(cut)
    cut.write_bytes(path.read_bytes()[:5])
    with pytest.raises(LogError, match="truncated or corrupt MCAP"):
        read_log(cut)


def test_truncated_mid_file_keeps_the_intact_chunks(multi_chunk_log, tmp_path):
    path, meas = multi_chunk_log
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:len(data) // 2])
    m = read_log(cut)
    assert m.notes["truncated"] is True and m.notes["summary_missing"] is True
    assert "truncated or corrupt MCAP" in m.notes["warnings"][0]
    n = len(m.gyro_t_ns)
    assert 0.3 * len(meas.gyro_t_ns) < n < 0.6 * len(meas.gyro_t_ns)
    np.testing.assert_array_equal(m.gyro_t_ns, meas.gyro_t_ns[:n])          # a clean prefix
    np.testing.assert_array_equal(m.omega_body_rad_s, meas.omega_body_rad_s[:n])
    assert log_info(cut)["truncated"] is True


def test_summary_cut_reads_everything(multi_chunk_log, tmp_path):
    path, meas = multi_chunk_log
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[:-40])              # footer and magic gone, data complete
    m = read_log(cut)
    assert m.notes["truncated"] is False and m.notes["summary_missing"] is True
    np.testing.assert_array_equal(m.omega_body_rad_s, meas.omega_body_rad_s)


def test_corrupt_chunk_stops_at_the_damage(multi_chunk_log, tmp_path):
    path, meas = multi_chunk_log
    data = bytearray(path.read_bytes())
    with open(path, "rb") as fh:
        chunks = make_reader(fh).get_summary().chunk_indexes
    third = chunks[2]
    mid = third.chunk_start_offset + third.chunk_length // 2
    data[mid:mid + 64] = b"\xff" * 64                     # garbage inside the compressed data
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    m = read_log(bad)
    assert m.notes["truncated"] is True
    assert "CRC mismatch" in m.notes["warnings"][0] or "ZstdError" in m.notes["warnings"][0]
    assert len(m.gyro_t_ns) < len(meas.gyro_t_ns)
    np.testing.assert_array_equal(m.omega_body_rad_s, meas.omega_body_rad_s[:len(m.gyro_t_ns)])


def test_error_missing_mag_topic_lists_topics(tmp_path):
    with open(tmp_path / "gyro_only.mcap", "wb") as fh:
        w = Ros2Writer(fh)
        schema = w.register_msgdef(S.IMU, S.MSGDEF_TEXT[S.IMU])
        w.write_message("/imu", schema, {"header": {"stamp": _stamp(T0_NS)}}, log_time=T0_NS)
        w.finish()
    with pytest.raises(LogError, match=r"gyro_only\.mcap: no mag topic: expected '/mag' or one "
                                       r"sensor_msgs/msg/MagneticField channel, got topics \[/imu \(sensor_msgs"):
        read_log(tmp_path / "gyro_only.mcap")


def test_error_override_topic_absent(log_path):
    path, _ = log_path
    with pytest.raises(LogError, match=r"imu_topic='/imu/data_raw': expected a topic of the file, got topics \[/gnss"):
        read_log(path, imu_topic="/imu/data_raw")


def test_error_two_candidate_channels(tmp_path):
    path = tmp_path / "two.mcap"
    _write_with_mcap_ros2(path, imu_topics=("/imu_a", "/imu_b"))
    with pytest.raises(LogError, match=r"two\.mcap: expected one sensor_msgs/msg/Imu topic for the gyro, got 2 "
                                       r"candidates \['/imu_a', '/imu_b'\]; choose one with imu_topic="):
        read_log(path)
    assert read_log(path, imu_topic="/imu_b").notes["topics"]["gyro"] == "/imu_b"


@pytest.mark.parametrize("unit, scale, hint", [
    ("gauss", 1e4, "looks like gauss: multiply by 1e-4"),
    ("microtesla", 1e6, "looks like microtesla: multiply by 1e-6"),
    ("nanotesla", 1e9, "looks like nanotesla: multiply by 1e-9"),
])
def test_error_magnetometer_not_tesla(tmp_path, rng, unit, scale, hint):
    meas = make_measurements(rng, full=False, b_scale=scale)
    path = tmp_path / f"{unit}.mcap"
    write_log(path, meas)
    with pytest.raises(LogUnitsError, match=rf"{unit}\.mcap: topic '/mag': expected magnetic field in tesla "
                                            rf"\(geomagnetic 15-70 uT.*got median \|B\| = [0-9.e+]+; {hint}$"):
        read_log(path)
    info = log_info(path)                                  # info warns instead of raising
    assert any(hint in w for w in info["warnings"])


def test_error_gyro_in_deg_s(tmp_path, rng):
    meas = make_measurements(rng, full=False)
    deg = Measurements(meas.gyro_t_ns, meas.omega_body_rad_s * 0 + np.array([60.0, -40.0, 20.0]),
                       meas.mag_t_ns, meas.b_body_T)
    write_log(tmp_path / "deg.mcap", deg)
    with pytest.raises(LogUnitsError, match=r"topic '/imu': expected angular velocity in rad/s .* looks like deg/s"):
        read_log(tmp_path / "deg.mcap")


def test_info_flags_a_static_log_in_deg_s(tmp_path, rng):
    """A resting gyro with a 0.8 deg/s bias logged as deg/s: passes the p99 gate, caught by the soft check."""
    meas = make_measurements(rng, full=False)
    omega = np.array([0.5, -0.6, 0.2]) + rng.normal(size=meas.omega_body_rad_s.shape) * 0.01
    write_log(tmp_path / "static.mcap", Measurements(meas.gyro_t_ns, omega, meas.mag_t_ns, meas.b_body_T))
    read_log(tmp_path / "static.mcap")                     # not an error: it could be a steady spin
    warnings = log_info(tmp_path / "static.mcap")["warnings"]
    assert any("nearly constant rate" in w and "probably deg/s" in w for w in warnings)
    write_log(tmp_path / "moving.mcap", meas)              # zero-mean random rates: no such warning
    assert not any("nearly constant" in w for w in log_info(tmp_path / "moving.mcap")["warnings"])


def _raw_log(path, *, topic="/imu", schema_name=S.IMU, encoding="cdr", payload=None):
    """A log with one odd channel plus a good /mag, written by mcap's plain Writer."""
    good = cdr.encode(S.MAGNETIC_FIELD, _times(3, 1000), "m", magnetic_field=np.full((3, 3), 2e-5))
    with open(path, "wb") as fh:
        w = McapWriter(fh)
        w.start("ros2", "test")
        sid = w.register_schema(schema_name, "ros2msg", S.MSGDEF_TEXT.get(schema_name, "float64 x").encode())
        cid = w.register_channel(topic, encoding, sid)
        msid = w.register_schema(S.MAGNETIC_FIELD, "ros2msg", S.MSGDEF_TEXT[S.MAGNETIC_FIELD].encode())
        mcid = w.register_channel("/mag", "cdr", msid)
        data = payload if payload is not None else cdr.encode(S.IMU, _times(1, 1), "b")[0]
        w.add_message(cid, T0_NS, data, T0_NS)
        for i, p in enumerate(good):
            w.add_message(mcid, T0_NS + i, p, T0_NS + i)
        w.finish()


def test_unchunked_file_is_read(tmp_path, rng):
    """Message records at the top level (no chunks), schemas and channels only in the data section."""
    t = _times(20, 10_000_000)
    omega = rng.normal(size=(20, 3))
    b = rng.normal(size=(20, 3)) * 3e-5
    with open(tmp_path / "flat.mcap", "wb") as fh:
        w = McapWriter(fh, use_chunking=False, repeat_channels=False, repeat_schemas=False)
        w.start("ros2", "test")
        for topic, name, payloads in (("/imu", S.IMU, cdr.encode(S.IMU, t, "imu", angular_velocity=omega)),
                                      ("/mag", S.MAGNETIC_FIELD, cdr.encode(S.MAGNETIC_FIELD, t, "imu",
                                                                          magnetic_field=b))):
            cid = w.register_channel(topic, "cdr", w.register_schema(name, "ros2msg", S.MSGDEF_TEXT[name].encode()))
            for ti, p in zip(t.tolist(), payloads):
                w.add_message(cid, ti, p, ti)
        w.finish()
    m = read_log(tmp_path / "flat.mcap")
    np.testing.assert_array_equal(m.omega_body_rad_s, omega)
    np.testing.assert_array_equal(m.b_body_T, b)
    assert m.notes["warnings"] == []


def test_error_wrong_message_encoding(tmp_path):
    _raw_log(tmp_path / "json.mcap", encoding="json")
    with pytest.raises(LogError, match=r"json\.mcap: topic '/imu' \(gyro\): expected message encoding 'cdr', got 'json'"):
        read_log(tmp_path / "json.mcap")


def test_error_unknown_schema_for_a_known_role(tmp_path):
    _raw_log(tmp_path / "custom.mcap", schema_name="my_msgs/msg/Gyro")
    with pytest.raises(LogError, match=r"custom\.mcap: topic '/imu' \(gyro\): expected schema sensor_msgs/msg/Imu, "
                                       r"got 'my_msgs/msg/Gyro'"):
        read_log(tmp_path / "custom.mcap")


def test_error_undecodable_payload(tmp_path):
    _raw_log(tmp_path / "garbage.mcap", payload=b"\x00\x01\x00\x00" + b"\x07" * 13)
    with pytest.raises(LogError, match=r"garbage\.mcap: topic '/imu' \(gyro\): expected decodable CDR "
                                       r"sensor_msgs/msg/Imu, got undecodable bytes"):
        read_log(tmp_path / "garbage.mcap")


def test_error_bad_site_metadata(tmp_path, rng):
    meas = make_measurements(rng, full=False)
    write_log(tmp_path / "site.mcap", meas, metadata={"site": {"lat_deg": "north", "lon_deg": "0", "alt_m": "0"}})
    with pytest.raises(LogError, match=r"site\.mcap: metadata 'site': expected a number for 'lat_deg', got 'north'"):
        read_log(tmp_path / "site.mcap")


# ---------------------------------------------------------------------------------------------
# Atomic writes

def test_failed_write_leaves_no_partial_and_keeps_the_old_file(log_path, rng, monkeypatch):
    path, meas = log_path
    folder = path.parent
    before = _sha256(path)

    def boom(self):
        self._write(b"half a file")
        raise OSError("disk full")

    monkeypatch.setattr(logs.mcap_file.McapFile, "_write_chunks", boom)
    with pytest.raises(OSError, match="disk full"):
        write_log(path, meas)
    with pytest.raises(OSError, match="disk full"):
        write_fused(folder / "new.mcap", make_estimate(rng))
    assert _sha256(path) == before
    assert not (folder / "new.mcap").exists()
    assert not list(folder.glob("*.partial")) and not list(folder.glob(".*.partial"))


def test_bad_input_fails_before_replacing_the_old_file(log_path):
    path, meas = log_path
    before = _sha256(path)
    bad = Measurements(meas.gyro_t_ns - T0_NS - 1, meas.omega_body_rad_s, meas.mag_t_ns, meas.b_body_T)
    with pytest.raises(ConfigError, match=r"topic '/imu': stamp out of builtin_interfaces/Time range"):
        write_log(path, bad)
    with pytest.raises(ConfigError, match=r"metadata record 'site': expected a name other than"):
        write_log(path, meas, metadata={"site": {"lat_deg": "0"}})
    assert _sha256(path) == before and not list(path.parent.glob("*.partial")) \
        and not list(path.parent.glob(".*.partial"))


def test_write_to_missing_folder_is_a_log_error(tmp_path, rng):
    with pytest.raises(LogError, match=r"expected an existing output folder"):
        write_log(tmp_path / "no" / "such" / "x.mcap", make_measurements(rng, full=False))


def test_info_reports_rates_gaps_and_nans(tmp_path, rng):
    meas = make_measurements(rng, n_gyro=500, full=False)
    keep = np.ones(500, dtype=bool)
    keep[200:230] = False                                  # a 0.31 s hole in a 100 Hz stream: not a gap
    keep[300:360] = False                                  # a 0.61 s hole: a gap (> 0.5 s and 10 periods)
    gappy = Measurements(meas.gyro_t_ns[keep], meas.omega_body_rad_s[keep], meas.mag_t_ns, meas.b_body_T)
    write_log(tmp_path / "gap.mcap", gappy)
    info = log_info(tmp_path / "gap.mcap")
    json.dumps(info, allow_nan=False)
    imu = info["topics"]["/imu"]
    assert imu["count"] == 410 and imu["gaps"] == 1 and imu["stamp_source"] == "header"
    assert imu["largest_gap_s"] == pytest.approx(0.61, abs=1e-9)
    assert imu["median_period_s"] == pytest.approx(0.01, abs=1e-12)
    assert info["topics"]["/mag"]["nan_count"] == 3 and info["topics"]["/mag"]["rate_hz"] == pytest.approx(10.0)
    assert info["roles"] == {"gyro": "/imu", "mag": "/mag", "gnss": None}
    assert 15.0 < info["units"]["mag_median_uT"] < 70.0 and info["warnings"] == []
    assert info["span"]["duration_s"] == pytest.approx(4.99, abs=1e-9)
    text = format_info(info)
    assert "/imu" in text and "sensor_msgs/msg/Imu" in text and "\x1b" not in text
    assert math.isclose(info["units"]["gyro_p99_rad_s"], float(np.percentile(
        np.linalg.norm(gappy.omega_body_rad_s, axis=1), 99)))


def test_windowed_interleave_writes_the_same_bytes_as_one_merge(tmp_path, rng, monkeypatch):
    """The writer merges its series a time window at a time (logs.mcap_file._windows, issue #17). With tiny
    windows (a boundary every ~15 messages: hundreds of windows, a chunk spanning many) the file must be the
    same bytes as with one window over everything: chunk cut points, message order (ties: topic order) and
    sequence numbers all unchanged. A fused input is copied, so series of copied payload blocks (the input's
    walked chunks) are merged beside ours, and /tf carries two child frames at the same stamps (ties)."""
    monkeypatch.setattr(logs.mcap_file, "CHUNK_SIZE_BYTES", 16 * 1024)
    meas = make_measurements(rng, n_gyro=3000, n_mag=300)
    write_log(tmp_path / "a.mcap", meas)
    est = make_estimate(rng, k=300)
    dense = Estimate(estimator="isam2", frame="eci", t_ns=meas.gyro_t_ns, q_ref_body_wxyz=_unit_quats(rng, 3000),
                     gyro_bias_body_rad_s=np.zeros((3000, 3)), cov_att_rad2=np.tile(np.eye(3) * 1e-6, (3000, 1, 1)),
                     cov_bias_rad2_s2=np.tile(np.eye(3) * 1e-9, (3000, 1, 1)), omega_body_rad_s=meas.omega_body_rad_s)
    extras = FusedExtras(mag_t_ns=meas.mag_t_ns, mag_residual_body_T=rng.normal(size=(300, 3)) * 1e-7,
                         mag_sigma_T=1e-7, truth_t_ns=est.t_ns, truth_q_ref_body_wxyz=_unit_quats(rng, 300))
    write_fused(tmp_path / "f.mcap", est, copy_from=str(tmp_path / "a.mcap"), dense=dense, extras=extras)
    windows = []
    real = logs.mcap_file._windows
    monkeypatch.setattr(logs.mcap_file, "_windows", lambda times: windows.append(real(times)) or windows[-1])
    monkeypatch.setattr(logs.mcap_file, "WINDOW_STRIDE", 10**9)              # one window: the whole merge
    write_fused(tmp_path / "one.mcap", est, copy_from=str(tmp_path / "f.mcap"), dense=dense, extras=extras)
    monkeypatch.setattr(logs.mcap_file, "WINDOW_STRIDE", 3)
    monkeypatch.setattr(logs.mcap_file, "WINDOW_POINTS", 5)
    write_fused(tmp_path / "many.mcap", est, copy_from=str(tmp_path / "f.mcap"), dense=dense, extras=extras)
    assert len(windows[0]) == 1 and len(windows[1]) > 100                   # both ways really ran
    assert (tmp_path / "one.mcap").read_bytes() == (tmp_path / "many.mcap").read_bytes()
    assert len(_chunk_records(tmp_path / "many.mcap")) > 20


def test_windows_cover_every_row_once_and_fall_back_to_one_merge_when_unsorted(monkeypatch):
    monkeypatch.setattr(logs.mcap_file, "WINDOW_STRIDE", 4)               # ~32 messages a window
    monkeypatch.setattr(logs.mcap_file, "WINDOW_POINTS", 8)
    times = [np.arange(0, 5000, 2, dtype=np.int64), np.arange(1, 3000, 7, dtype=np.int64), np.zeros(0, np.int64),
             np.full(40, 2500, dtype=np.int64)]                           # ties across series, an empty one
    wins = logs.mcap_file._windows(times)
    assert len(wins) > 1
    for j, t in enumerate(times):                                          # consecutive, covering, no overlap
        assert wins[0][0][j] == 0 and wins[-1][1][j] == len(t)
        assert all(wins[k][1][j] == wins[k + 1][0][j] for k in range(len(wins) - 1))
    for k in range(len(wins) - 1):                                         # every time of a window < the next's
        last = max((int(t[b - 1]) for t, a, b in zip(times, *wins[k]) if b > a), default=None)
        first = min((int(t[a]) for t, a, b in zip(times, *wins[k + 1]) if b > a), default=None)
        assert last is None or first is None or last < first
    shuffled = [times[0][::-1].copy(), times[1]]
    assert logs.mcap_file._windows(shuffled) == [([0, 0], [len(times[0]), len(times[1])])]


def test_copy_of_an_input_that_changed_after_its_scan_fails_with_one_line(tmp_path, rng):
    """The input's chunks are read again when copied (RawChunk.read_record): bytes that changed since the scan
    (its CRC) fail with a LogError naming the input, instead of a file half old, half new."""
    meas = make_measurements(rng, n_gyro=3000, n_mag=300)
    write_log(tmp_path / "a.mcap", meas)
    scan = scan_mcap(tmp_path / "a.mcap", keep_all=True, raw_chunks=True,
                     raw_exclude_topics=logs.writer.FUSED_TOPICS + (S.TOPIC_TF,))
    assert scan.raw_chunks and all(raw.record is None for raw in scan.raw_chunks)   # nothing held in memory
    data = bytearray((tmp_path / "a.mcap").read_bytes())
    data[scan.raw_chunks[0].start + 40] ^= 0xFF
    (tmp_path / "a.mcap").write_bytes(bytes(data))
    out = logs.mcap_file.McapFile(io.BytesIO())
    logs.writer.copy_input(out, scan)
    with pytest.raises(LogError, match="a.mcap: expected the input log unchanged while it is copied"):
        out.finish()


def test_a_derived_field_of_the_wrong_length_fails_when_the_topic_is_added(rng):
    """The quaternion reordering is computed a chunk at a time (logs.cdr.Derived): a quaternion array with a
    row fewer than its stamps must fail when the topic is added, with one line, not with an IndexError in
    the last chunk of the write (Estimate checks its own shapes; this is the writer's own guard)."""
    out = logs.mcap_file.McapFile(io.BytesIO())
    q = _unit_quats(rng, 299)
    with pytest.raises(ConfigError, match=r"/tf.*rotation: expected 300 rows \(one a stamp\), got 299"):
        out.topic(S.TOPIC_TF, S.TF_MESSAGE, _times(300, 10_000_000), "eci", child_frame_id="body",
                  rotation=logs.writer._ros_xyzw_rows(q))
    out.topic(S.TOPIC_TF, S.TF_MESSAGE, _times(299, 10_000_000), "eci", child_frame_id="body",
              rotation=logs.writer._ros_xyzw_rows(q))                # the right length is taken
    assert len(out.series) == 1 and len(out.series[0].payloads) == 299


# a geostationary TLE (mean motion 1.0027 rev/day, e = 0.0001) and the default 500 km circular orbit's scale
GEO_TLE = ("1 99998U 26001A   26350.50000000  .00000000  00000-0  00000-0 0  9990",
           "2 99998   0.0500 100.0000 0001000   0.0000 100.0000  1.00270000    05")


def test_units_gate_scales_with_the_orbit():
    from fusion.types import Orbit
    from logs.checks import orbit_field_scale
    # the dipole falls as (R_E / r)^3: at 42,164 km (R_E 6,371 km) the field is 0.35 % of the ground's
    lo, hi = orbit_field_scale(Orbit(*GEO_TLE))
    assert lo == pytest.approx((6371.2 / 42164.0) ** 3, rel=0.01) and hi == pytest.approx(lo, rel=0.001)
    assert orbit_field_scale(None) == (1.0, 1.0) and orbit_field_scale(Orbit("1 garbage", "2 garbage")) == (1.0, 1.0)


def test_a_geostationary_log_is_read_and_its_unit_errors_still_caught(tmp_path):
    # IGRF at geostationary altitude is ~100-300 nT: the ground's 1 uT floor refused such a log as "not tesla"
    from fusion.simulate import simulate
    from fusion.types import Orbit
    meas = simulate("orbit", duration_s=20.0, seed=1, tle=Orbit(*GEO_TLE))
    med = float(np.median(np.linalg.norm(meas.b_body_T, axis=1)))
    assert 50e-9 < med < 1e-6, med                          # the simulator's IGRF there, with the noise
    write_log(tmp_path / "geo.mcap", meas)
    got = read_log(tmp_path / "geo.mcap")
    # rows the HMC5883L's ~92 nT LSB rounds to all-zero are the reader's "driver placeholder" NaN (counted)
    kept = np.all(np.isfinite(got.b_body_T), axis=1)
    assert got.orbit is not None and np.array_equal(got.b_body_T[kept], meas.b_body_T[kept])
    assert int((~kept).sum()) == got.notes["mag_zero"] < 0.05 * len(kept)
    assert not any("not tesla" in w or "geomagnetic" in w for w in log_info(tmp_path / "geo.mcap")["warnings"])
    # the same field logged in gauss (x 1e4) or nT (x 1e9) is still refused, naming the unit at that orbit
    for unit, scale in (("gauss", 1e4), ("nanotesla", 1e9)):
        bad = dataclasses.replace(meas, b_body_T=meas.b_body_T * scale)
        write_log(tmp_path / f"geo_{unit}.mcap", bad)
        with pytest.raises(LogUnitsError, match=rf"at the orbit's altitudes.*looks like {unit}"):
            read_log(tmp_path / f"geo_{unit}.mcap")
