"""Importers: each writes the log contract (read back with logs.reader.read_log), converts units, records
its assumptions in the ``import`` metadata record, refuses bad input with one line (file, line / field,
expected, got) and never modifies its input."""
from __future__ import annotations

import argparse
import hashlib
import math
from pathlib import Path

import numpy as np
import pytest

from fusion.errors import ConfigError, EstimationError, LogError
from fusion.estimators import EstimatorConfig
from fusion.estimators.problem import build_problem
from fusion.cli.imports import add_parsers
from logs.importers import write_imported
from logs.importers.csv import read_csv
from logs.importers.serial import HMC5883L_LSB_PER_GAUSS, read_serial
from logs.mcap_walk import scan_mcap
from logs.reader import read_log

GOOD = ("X: {mx:.2f} [mG],\t Y: {my:.2f} [mG],\t Z: {mz:.2f}  [mG],\t\t Direccion: 123.40 [Grados]\t\t  "
        "X: {gx:.2f} [Grad/s], Y: {gy:.2f} [Grad/s], Z: f [Grad/s]")


def _sha(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _cli(argv):
    p = argparse.ArgumentParser()
    add_parsers(p.add_subparsers())
    args = p.parse_args(argv)
    return args.func(args)


def _import_record(path) -> dict:
    return scan_mcap(path).metadata_dict()["import"]


# ----------------------------------------------------------------------------- serial

def _serial_text(n=40, bad_at=(5,)):
    lines = ["Inicializando...", ""]
    for k in range(n):
        if k in bad_at:
            lines.append("X: 12.00 [mG],\t Y: garbled#@!")
        lines.append(GOOD.format(mx=200.0 + k, my=-50.0, mz=400.0, gx=1.5, gy=-0.5))
    return "\n".join(lines) + "\n"


def test_serial_counts_nan_z_times_and_metadata(tmp_path, capsys):
    src = tmp_path / "serial.txt"
    src.write_text(_serial_text())
    before = _sha(src)
    out = tmp_path / "serial.mcap"
    assert _cli(["import", "serial", str(src), "-o", str(out), "--period", "0.05"]) == 0
    assert _sha(src) == before                                     # input untouched
    printed = capsys.readouterr().out
    assert "2 malformed lines skipped (lines 1, 8)" in printed
    assert "gyro z printed as 'f' in 40 of 40 lines" in printed
    meas = read_log(out)
    assert len(meas.gyro_t_ns) == 40
    # counts -> tesla with the HMC5883L gain of register B = 0x20 (1090 LSB/gauss)
    np.testing.assert_allclose(meas.b_body_T[0], np.array([200.0, -50.0, 400.0]) / HMC5883L_LSB_PER_GAUSS * 1e-4)
    np.testing.assert_allclose(meas.omega_body_rad_s[0, :2], np.radians([1.5, -0.5]))
    assert np.all(np.isnan(meas.omega_body_rad_s[:, 2])) and meas.notes["gyro_nan"] == 40
    # the garbled line (line 8 of the file) kept its 50 ms slot: sample 5 is at 6 periods
    dt = np.diff(meas.gyro_t_ns)
    assert dt[4] == 100_000_000 and np.all(np.delete(dt, 4) == 50_000_000)
    rec = _import_record(out)
    assert rec["lines_malformed"] == "2" and rec["malformed_line_numbers"] == "1,8"
    assert rec["gyro_z_missing"] == "40" and "Mexico City" in rec["site_source"]
    assert meas.site is not None and meas.site.lat_deg == pytest.approx(19.43)
    # the estimators refuse to integrate a gyro axis that was never measured
    with pytest.raises(EstimationError, match="axis z never measured"):
        build_problem(meas, EstimatorConfig(frame="ned"))


def test_serial_gyro_z_fill_and_mg_units(tmp_path):
    src = tmp_path / "s.txt"
    src.write_text(_serial_text(n=10, bad_at=()))
    imp = read_serial(src, gyro_z_fill_deg_s=0.0, mag_units="mG")
    assert np.all(imp.meas.omega_body_rad_s[:, 2] == 0.0)
    np.testing.assert_allclose(imp.meas.b_body_T[0], np.array([200.0, -50.0, 400.0]) * 1e-7)
    assert "assumption" in imp.record["gyro_z_fill"]


def test_serial_without_a_good_line_names_the_line(tmp_path):
    src = tmp_path / "junk.txt"
    src.write_text("\nhello\nworld\n")
    with pytest.raises(LogError, match=r"junk\.txt: line 2: expected the firmware's serial format .* got 'hello'"):
        read_serial(src)


# ----------------------------------------------------------------------------- csv

CSV_COLUMNS = "t:ms,gx:deg/s,gy:deg/s,gz:deg/s,mx:uT,my:uT,mz:uT,ax:g,ay:g,az:g"


def _csv(tmp_path, body: str, name="imu.csv") -> Path:
    p = tmp_path / name
    p.write_text("time_ms,gx,gy,gz,mx,my,mz,ax,ay,az\n" + body)
    return p


def test_csv_converts_units(tmp_path):
    src = _csv(tmp_path, "".join(f"{10 * k},1,2,{k},20,-5,40,0,0,1\n" for k in range(50)))
    before = _sha(src)
    out = tmp_path / "csv.mcap"
    assert _cli(["import", "csv", str(src), "--columns", CSV_COLUMNS, "-o", str(out),
                 "--start-utc", "2026-06-01T12:00:00Z", "--site", "19.43,-99.13,2240"]) == 0
    assert _sha(src) == before
    meas = read_log(out)
    np.testing.assert_allclose(meas.omega_body_rad_s[3], np.radians([1.0, 2.0, 3.0]))
    np.testing.assert_allclose(meas.b_body_T[0], [20e-6, -5e-6, 40e-6])
    np.testing.assert_allclose(meas.accel_body_m_s2[0], [0.0, 0.0, 9.80665])
    assert int(meas.gyro_t_ns[1] - meas.gyro_t_ns[0]) == 10_000_000
    rec = _import_record(out)
    assert rec["header_lines"] == "1" and rec["time_source"].startswith("option --start-utc")


def test_csv_unix_times_and_empty_fields(tmp_path):
    src = tmp_path / "u.csv"
    src.write_text("".join(f"{1780000000 + 0.01 * k:.2f};0.1;0;0;;;\n" if k == 3 else
                           f"{1780000000 + 0.01 * k:.2f};0.1;0;0;20;-5;40\n" for k in range(20)))
    imp = read_csv(src, "t:s,gx:rad/s,gy:rad/s,gz:rad/s,mx:uT,my:uT,mz:uT")
    assert int(imp.meas.gyro_t_ns[0]) == 1_780_000_000_000_000_000
    assert np.all(np.isnan(imp.meas.b_body_T[3])) and imp.record["nan_fields"] == "3"
    assert imp.record["time_source"] == "Unix times in column t"


@pytest.mark.parametrize("columns, match", [
    ("t:s,gx:furlongs,gy:rad/s,gz:rad/s,mx:uT,my:uT,mz:uT", r"unknown rate unit 'furlongs'; accepted: rad/s, deg/s, mrad/s"),
    ("t:s,gx:rad/s,gy:rad/s,gz:rad/s,mx:gauss,my:uT,mz:uT", r"unknown field unit 'gauss'; accepted: T, mT, uT, nT, G, mG"),
    ("t:s,gx:rad/s,gy:rad/s,mx:uT,my:uT,mz:uT", r"missing \['gz'\]"),
    ("t:s,gx:rad/s,gy:rad/s,gz:rad/s,mx:uT,my:uT,mz:uT,ax:g", r"all of ax, ay, az or none"),
])
def test_csv_column_spec_errors(tmp_path, columns, match):
    src = _csv(tmp_path, "0,1,2,3,4,5,6,0,0,1\n")
    with pytest.raises(ConfigError, match=match):
        read_csv(src, columns)


def test_csv_bad_value_names_file_line_and_column(tmp_path):
    src = _csv(tmp_path, "0,1,2,3,20,-5,40,0,0,1\n10,1,abc,3,20,-5,40,0,0,1\n", name="bad.csv")
    with pytest.raises(LogError, match=r"bad\.csv:3: column 3 \(gy, deg/s\): expected a number, got 'abc'"):
        read_csv(src, CSV_COLUMNS)
    src = _csv(tmp_path, "0,1,2,3,20,-5,40,0,0,1\n0,1,2,3,20,-5,40,0,0,1\n", name="rep.csv")
    with pytest.raises(LogError, match=r"rep\.csv:3: column t: expected times increasing strictly"):
        read_csv(src, CSV_COLUMNS)
    src = _csv(tmp_path, "0,1,2,3\n", name="short.csv")
    with pytest.raises(LogError, match=r"short\.csv:2: expected 10 fields .* got 4"):
        read_csv(src, CSV_COLUMNS)


def test_csv_wrong_unit_caught_by_the_units_gate(tmp_path):
    # a magnetometer in nT declared as uT: 1000x too large for the geomagnetic field
    src = _csv(tmp_path, "".join(f"{10 * k},1,2,3,20000,-5000,40000,0,0,1\n" for k in range(20)), name="nt.csv")
    with pytest.raises(LogError, match="expected magnetic field in tesla"):
        read_csv(src, CSV_COLUMNS)


# ----------------------------------------------------------------------------- ROS bags (written with rosbags)

def _ros_messages(ts, ros1: bool, n=200, nan_every=0):
    Header, Time = ts.types["std_msgs/msg/Header"], ts.types["builtin_interfaces/msg/Time"]
    V3, Q = ts.types["geometry_msgs/msg/Vector3"], ts.types["geometry_msgs/msg/Quaternion"]
    Imu, Mag = ts.types["sensor_msgs/msg/Imu"], ts.types["sensor_msgs/msg/MagneticField"]
    t0 = 1_700_000_000_000_000_000
    out = []
    for k in range(n):
        t = t0 + k * 10_000_000
        stamp = Time(sec=t // 1_000_000_000, nanosec=t % 1_000_000_000)
        hdr = dict(seq=k, stamp=stamp, frame_id="imu") if ros1 else dict(stamp=stamp, frame_id="imu")
        cov = np.zeros(9)
        imu = Imu(header=Header(**hdr), orientation=Q(x=0.0, y=0.0, z=0.0, w=1.0), orientation_covariance=cov,
                  angular_velocity=V3(x=0.01 * k, y=-0.02, z=0.03), angular_velocity_covariance=cov,
                  linear_acceleration=V3(x=0.0, y=0.0, z=9.81), linear_acceleration_covariance=cov)
        b = (math.nan, math.nan, math.nan) if nan_every and k % nan_every == 0 else (20e-6, 1e-6, -45e-6)
        mag = Mag(header=Header(**hdr), magnetic_field=V3(x=b[0], y=b[1], z=b[2]), magnetic_field_covariance=cov)
        out.append((t, imu, mag))
    return out


def test_rosbag1_import(tmp_path):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS1_NOETIC)
    bag = tmp_path / "test.bag"
    with Writer(bag) as w:
        ci = w.add_connection("/imu/data_raw", "sensor_msgs/msg/Imu", typestore=ts)
        cm = w.add_connection("/imu/mag", "sensor_msgs/msg/MagneticField", typestore=ts)
        for t, imu, mag in _ros_messages(ts, ros1=True, nan_every=4):
            w.write(ci, t, ts.serialize_ros1(imu, "sensor_msgs/msg/Imu"))
            w.write(cm, t, ts.serialize_ros1(mag, "sensor_msgs/msg/MagneticField"))
    before = _sha(bag)
    out = tmp_path / "bag.mcap"
    assert _cli(["import", "rosbag", str(bag), "-o", str(out), "--site", "40.82,-73.95,30"]) == 0
    assert _sha(bag) == before
    meas = read_log(out)
    assert len(meas.gyro_t_ns) == 200 and int(meas.gyro_t_ns[0]) == 1_700_000_000_000_000_000
    np.testing.assert_allclose(meas.omega_body_rad_s[10], [0.1, -0.02, 0.03])
    np.testing.assert_allclose(meas.accel_body_m_s2[0], [0.0, 0.0, 9.81])
    assert meas.notes["mag_nan"] == 50 and meas.site.lat_deg == pytest.approx(40.82)
    assert _import_record(out)["mag_nan_rows"] == "50"


def test_rosbag2_import_and_topic_choice(tmp_path):
    from rosbags.rosbag2 import Writer
    from rosbags.typesys import Stores, get_typestore
    ts = get_typestore(Stores.ROS2_HUMBLE)
    bag = tmp_path / "bag2"
    with Writer(bag, version=9) as w:
        ci = w.add_connection("/a/imu", "sensor_msgs/msg/Imu", typestore=ts)
        ci2 = w.add_connection("/b/imu", "sensor_msgs/msg/Imu", typestore=ts)
        cm = w.add_connection("/a/mag", "sensor_msgs/msg/MagneticField", typestore=ts)
        for t, imu, mag in _ros_messages(ts, ros1=False, n=50):
            w.write(ci, t, ts.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
            w.write(ci2, t, ts.serialize_cdr(imu, "sensor_msgs/msg/Imu"))
            w.write(cm, t, ts.serialize_cdr(mag, "sensor_msgs/msg/MagneticField"))
    from logs.importers.rosbag import read_rosbag
    with pytest.raises(LogError, match=r"expected one sensor_msgs/msg/Imu topic for the gyro, got \['/a/imu', '/b/imu'\]"):
        read_rosbag(bag)
    imp = read_rosbag(bag, imu_topic="/b/imu")
    assert len(imp.meas.gyro_t_ns) == 50 and imp.record["imu_topic"] == "/b/imu"


def test_rosbag_bad_input(tmp_path):
    from logs.importers.rosbag import read_rosbag
    p = tmp_path / "not.bag"
    p.write_text("hello")
    with pytest.raises(LogError, match=r"not\.bag: expected a ROS 1 \.bag or a ROS 2 bag"):
        read_rosbag(p)


# ----------------------------------------------------------------------------- px4 / common

def test_px4_bad_input(tmp_path):
    from logs.importers.px4 import read_px4
    p = tmp_path / "x.ulg"
    p.write_bytes(b"not a ulog at all")
    with pytest.raises(LogError, match=r"x\.ulg: expected a PX4 ULog file \(pyulog\), got an unreadable file"):
        read_px4(p)
    with pytest.raises(LogError, match="no such file"):
        read_px4(tmp_path / "absent.ulg")


def test_import_refuses_to_overwrite_its_input(tmp_path):
    src = tmp_path / "s.txt"
    src.write_text(_serial_text(n=5, bad_at=()))
    with pytest.raises(ConfigError, match="different from the input"):
        _cli(["import", "serial", str(src), "-o", str(src)])
    imp = read_serial(src)
    with pytest.raises(LogError, match="other than the input"):
        write_imported(src, imp, source_path=str(src))
