"""``fusion import android`` (logs/importers/android.py): the Inria smartphone-benchmark trial folders.

On the real trials (../shared/data/smartphones, skipped when absent): shapes, stamps, units, and the truth's
frame checked physically (gravity seen by the accelerometer, rotated by truth, points up; the gyro integrated
over 1 s matches the truth's rotation). On small synthetic folders: the time conversion and the Qualisys
matrix layout exactly, the variant flags, and bad input.
"""
from __future__ import annotations

import argparse
import hashlib
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion.errors import ConfigError, LogError
from fusion.cli.imports import add_parsers
from logs.importers.android import INRIA_SITE, read_android
from logs.mcap_walk import scan_mcap
from logs.reader import read_log

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data" / "smartphones"
TRIALS = ("Guillaume_Nexus5_NoDist_Phoning", "Guillaume_Nexus5_Dist_FrontPocket")
G_M_S2 = 9.806                 # gravity at 45 deg latitude, 200 m (9.8062 - 0.0006)


def _trial_dir(name: str) -> Path:
    path = DATA / name
    if not path.is_dir():
        pytest.skip(f"{path} absent: the shared smartphone trials are not installed beside the project")
    return path


_CACHE: dict = {}


def _read(name: str, **kw):
    key = (name, tuple(sorted(kw.items())))
    if key not in _CACHE:
        _CACHE[key] = read_android(_trial_dir(name), **kw)
    return _CACHE[key]


def _os_bias(trial) -> np.ndarray:
    return np.median(trial.imported.extra_topics[0].fields["vector"], axis=0)


def _truth_at(meas, t_ns: np.ndarray, shift_ns: int = 0) -> Rotation:
    """Truth slerped at ``t_ns + shift_ns`` (inside its span)."""
    from scipy.spatial.transform import Slerp
    tr = meas.truth
    t0 = int(tr.attitude_t_ns[0])
    sl = Slerp((tr.attitude_t_ns - t0).astype(float), Rotation.from_quat(tr.q_ref_body_wxyz[:, [1, 2, 3, 0]]))
    return sl((np.asarray(t_ns) + shift_ns - t0).astype(float))


def _sha_folder(path: Path) -> dict:
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(path.iterdir()) if p.is_file()}


def _cli(argv):
    p = argparse.ArgumentParser()
    add_parsers(p.add_subparsers())
    args = p.parse_args(argv)
    return args.func(args)


# ----------------------------------------------------------------------------- real trials

@pytest.mark.parametrize("name", TRIALS)
def test_real_trial_shapes_stamps_and_units(name):
    from fusion import field
    tr = _read(name)
    m = tr.meas
    n, k = len(m.gyro_t_ns), len(m.mag_t_ns)
    assert m.omega_body_rad_s.shape == (n, 3) and m.accel_body_m_s2.shape == (n, 3) and m.b_body_T.shape == (k, 3)
    assert np.all(np.diff(m.gyro_t_ns) > 0) and np.all(np.diff(m.mag_t_ns) > 0)
    assert np.all(np.diff(m.truth.attitude_t_ns) > 0)
    # the phone's rates (Android SENSOR_DELAY_FASTEST on the Nexus 5): gyro ~200 Hz, magnetometer ~50 Hz, own stamps
    assert 4.5e6 < np.median(np.diff(m.gyro_t_ns)) < 5.5e6
    assert 18e6 < np.median(np.diff(m.mag_t_ns)) < 22e6
    assert not np.array_equal(m.gyro_t_ns[:k], m.mag_t_ns)
    # StartTime is t = 0 of the files: the first samples come within the first second of the record
    assert 0 < (int(m.gyro_t_ns[0]) - int(tr.start_unix_s * 1e9)) < 1e9
    # a 2-minute walk: 120 s of 60 Hz Qualisys truth (a few hundred NaN frames dropped)
    assert 0.85 * 7200 < len(m.truth.attitude_t_ns) <= 7200 and m.truth.frame == "enu"

    # magnetometer in tesla, hard iron removed: |B| near the Earth's field at Grenoble (IGRF 47 uT); a building's
    # steel and the perturbation trial's magnets move it by up to ~25 %
    s = INRIA_SITE
    igrf_T = field.field_summary(s.lat_deg, s.lon_deg, s.alt_m, int(m.gyro_t_ns[0])).total_nT * 1e-9
    b = np.median(np.linalg.norm(m.b_body_T, axis=1))
    assert 0.75 * igrf_T < b < 1.1 * igrf_T, b
    # accelerometer in m/s^2: ~g where the phone turns slowly (the walker's own accelerations are ~1 m/s^2 at the
    # steps: the median over the quiet samples stays within 0.3 m/s^2 of g)
    w = np.linalg.norm(m.omega_body_rad_s - _os_bias(tr), axis=1)
    quiet = w < 0.1
    assert quiet.sum() > 100
    assert abs(np.median(np.linalg.norm(m.accel_body_m_s2[quiet], axis=1)) - G_M_S2) < 0.3
    # gyro in rad/s: a hand-held phone turns at up to a few hundred deg/s (p99 between 1 and 15 rad/s; deg/s
    # values would be 57x that), and the OS's bias estimate is a few deg/s (< 0.2 rad/s)
    p99 = np.percentile(np.linalg.norm(m.omega_body_rad_s, axis=1), 99)
    assert 1.0 < p99 < 15.0, p99
    assert 0.01 < np.linalg.norm(_os_bias(tr)) < 0.2


@pytest.mark.parametrize("name", TRIALS)
def test_real_truth_frame_gravity_points_up(name):
    """Specific force at quiet samples (slow turning, |f| ~ g: the hand barely accelerates) rotated by the truth
    into ENU points up. Tolerance 3 deg (median): the walker's residual accelerations at such samples
    (~0.2 m/s^2 -> 1.2 deg), the phone accelerometer's bias (~0.1 m/s^2 -> 0.6 deg) and the Qualisys body
    frame's alignment on the phone's sensor axes (~1 deg). The transposed matrix (row-major reshape) must fail."""
    tr = _read(name)
    m, T = tr.meas, tr.meas.truth
    w = np.linalg.norm(m.omega_body_rad_s - _os_bias(tr), axis=1)
    f = np.linalg.norm(m.accel_body_m_s2, axis=1)
    quiet = (w < 0.1) & (np.abs(f - G_M_S2) < 0.2) & (m.gyro_t_ns > T.attitude_t_ns[0]) & \
            (m.gyro_t_ns < T.attitude_t_ns[-1])
    assert quiet.sum() >= 20
    R = _truth_at(m, m.gyro_t_ns[quiet])
    up = R.apply(m.accel_body_m_s2[quiet]) / f[quiet, None]
    ang = np.degrees(np.arccos(np.clip(up[:, 2], -1.0, 1.0)))
    assert np.median(ang) < 3.0, np.median(ang)
    R_t = Rotation.from_matrix(np.transpose(R.as_matrix(), (0, 2, 1)))
    up_t = R_t.apply(m.accel_body_m_s2[quiet]) / f[quiet, None]
    assert np.median(np.degrees(np.arccos(np.clip(up_t[:, 2], -1.0, 1.0)))) > 10.0


@pytest.mark.parametrize("name", TRIALS)
def test_real_truth_rotation_matches_gyro_over_1s(name):
    """The OS-bias-corrected gyro integrated over 1 s intervals against the truth's rotation over the same
    interval (median of ~100 intervals whose truth has no gap). The walk turns the phone 20-35 deg per second;
    the alignment's 0.01 s resolution (and its residual of ~0.02 s) costs <= 0.6 deg per end at those rates, a
    phone gyro's scale error (~2 %) ~0.7 deg: median < 3 deg. The offset applied with the wrong sign (the
    truth 2 x 3.1 s away) must fail by far (> 15 deg: the walk decorrelates within a second)."""
    tr = _read(name)
    m, T = tr.meas, tr.meas.truth
    om = m.omega_body_rad_s - _os_bias(tr)
    ts = m.gyro_t_ns
    inc = Rotation.from_rotvec(om[:-1] * (np.diff(ts) * 1e-9)[:, None])       # sample k -> k+1 (body)
    wrong_ns = int(round(2 * tr.time_offset_s * 1e9))
    errs, errs_wrong = [], []
    starts = np.arange(int(T.attitude_t_ns[0]) + 2_000_000_000, int(T.attitude_t_ns[-1]) - 2_000_000_000, 1_000_000_000)
    for t0 in starts:
        i0, i1 = np.searchsorted(ts, [t0, t0 + 1_000_000_000])
        j0, j1 = np.searchsorted(T.attitude_t_ns, [ts[i0], ts[i1]])
        if np.any(np.diff(T.attitude_t_ns[j0 - 1:j1 + 1]) > 2e9 / 60):            # a dropped (NaN) frame inside
            continue
        R_gyro = Rotation.identity()
        for k in range(i0, i1):
            R_gyro = R_gyro * inc[k]
        Ra, Rb = _truth_at(m, ts[[i0, i1]])
        errs.append(np.degrees(((Ra.inv() * Rb).inv() * R_gyro).magnitude()))
        lo, hi = ts[i0] + wrong_ns, ts[i1] + wrong_ns
        if T.attitude_t_ns[0] < lo and hi < T.attitude_t_ns[-1]:
            Wa, Wb = _truth_at(m, ts[[i0, i1]], wrong_ns)
            errs_wrong.append(np.degrees(((Wa.inv() * Wb).inv() * R_gyro).magnitude()))
    assert len(errs) > 60
    assert np.median(errs) < 3.0, np.median(errs)
    assert np.median(errs_wrong) > 15.0, np.median(errs_wrong)


def test_real_cli_import_round_trip(tmp_path):
    """The command writes the contract: /imu, /mag with their own stamps, /truth/attitude in 'enu', the site
    and date, a sensor_profile that is not one of ours, the OS bias as a reference; the input is unchanged."""
    from fusion.sensors import GYRO_PROFILES, MAG_PROFILES
    name = TRIALS[0]
    folder = _trial_dir(name)
    before = _sha_folder(folder)
    out = tmp_path / "phone.mcap"
    assert _cli(["import", "android", str(folder), "-o", str(out)]) == 0
    assert _sha_folder(folder) == before
    direct = _read(name).meas
    m = read_log(out)
    np.testing.assert_array_equal(m.gyro_t_ns, direct.gyro_t_ns)
    np.testing.assert_array_equal(m.mag_t_ns, direct.mag_t_ns)
    np.testing.assert_allclose(m.b_body_T, direct.b_body_T, rtol=0, atol=1e-15)
    np.testing.assert_allclose(m.accel_body_m_s2, direct.accel_body_m_s2, rtol=0, atol=1e-12)
    assert m.truth is not None and m.truth.frame == "enu"
    assert (m.site.lat_deg, m.site.lon_deg, m.site.alt_m) == (45.187778, 5.726945, 200.0)
    assert m.sensor_profile == {"gyro": "nexus5", "mag": "nexus5"}
    assert "nexus5" not in GYRO_PROFILES and "nexus5" not in MAG_PROFILES
    assert m.reference is not None and m.reference.name == "Android OS (onboard)"
    np.testing.assert_allclose(np.median(m.reference.gyro_bias_body_rad_s, axis=0), _os_bias(_read(name)), atol=1e-9)
    rec = scan_mcap(out).metadata_dict()["import"]
    assert rec["importer"] == "android" and rec["gyro_file"] == "gyroscope.txt"
    assert rec["mag_file"] == "magnetometer-calibrated.txt" and rec["start_utc"].startswith("2016-06-02")


def test_real_variants_read_the_other_files():
    """--gyro-file calibrated: the OS's bias removed (the difference is the bias columns, to the files' 7
    digits); --mag-file uncalibrated: the ~400 uT hard iron stays in (|B| > 300 uT)."""
    name = TRIALS[0]
    raw, cal = _read(name), _read(name, gyro_file="calibrated", mag_file="uncalibrated")
    common, ia, ib = np.intersect1d(raw.meas.gyro_t_ns, cal.meas.gyro_t_ns, return_indices=True)
    assert len(common) > 0.99 * len(raw.meas.gyro_t_ns)
    np.testing.assert_allclose(raw.meas.omega_body_rad_s[ia] - cal.meas.omega_body_rad_s[ib], np.tile(_os_bias(raw),
                               (len(common), 1)), atol=1e-6)       # 1e-6 rad/s: the files' printed precision
    assert np.median(np.linalg.norm(cal.meas.b_body_T, axis=1)) > 300e-6
    assert cal.imported.extra_topics == [] and "os_hard_iron_uT" in cal.imported.record


# ----------------------------------------------------------------------------- synthetic folders

START_S = 1464871407
OFFSET_S = -3.11


def _write_folder(path: Path, *, n_gyro=400, n_mag=100, frames=60, bad_line=None, properties=True,
                  R_enu_body: Rotation = Rotation.from_euler("zyx", [30.0, 10.0, -20.0], degrees=True)):
    """A still phone with attitude ``R_enu_body``: gyro 200 Hz, accelerometer 200 Hz (+g up), magnetometer 50 Hz
    (a field 20 uT north, -40 uT up), Qualisys at 60 Hz."""
    import scipy.io
    path.mkdir()
    t_g = 0.5 + np.arange(n_gyro) * 0.005
    t_a = 0.501 + np.arange(n_gyro) * 0.005
    t_m = 0.4 + np.arange(n_mag) * 0.02
    f_body = R_enu_body.inv().apply([0.0, 0.0, G_M_S2])
    b_body_uT = R_enu_body.inv().apply([0.0, 20.0, -40.0])
    bias = np.array([0.01, -0.02, 0.07])
    hard_iron = np.array([60.0, -50.0, 400.0])
    rows = [f"{t:.9f} {bias[0]:.7g} {bias[1]:.7g} {bias[2]:.7g} {bias[0]:.7g} {bias[1]:.7g} {bias[2]:.7g}" for t in t_g]
    if bad_line is not None:
        rows[bad_line] = "0.123 not-a-number 0 0 0 0 0"
    (path / "gyroscope.txt").write_text("\n".join(rows) + "\n")
    (path / "gyroscope-calibrated.txt").write_text("".join(f"{t:.9f} 0 0 0\n" for t in t_g))
    (path / "accelerometer.txt").write_text("".join(f"{t:.9f} {f_body[0]:.7g} {f_body[1]:.7g} {f_body[2]:.7g}\n"
                                                    for t in t_a))
    b_raw = b_body_uT + hard_iron
    (path / "magnetometer.txt").write_text("".join(
        f"{t:.9f} {b_raw[0]:.7g} {b_raw[1]:.7g} {b_raw[2]:.7g} {hard_iron[0]:g} {hard_iron[1]:g} {hard_iron[2]:g}\n"
        for t in t_m))
    (path / "magnetometer-calibrated.txt").write_text("".join(
        f"{t:.9f} {b_body_uT[0]:.7g} {b_body_uT[1]:.7g} {b_body_uT[2]:.7g}\n" for t in t_m))
    if properties:
        (path / "record.properties").write_text(f"[Device]\nManufacturer = LGE\nModel = Nexus 5\nOSVersion = 23\n\n"
                                                f"[Time]\nStartTime = {START_S}")
    (path / "timeAlignment.txt").write_text(f"  {OFFSET_S:.7e}\n")
    rot = np.tile(R_enu_body.as_matrix().reshape(9, order="F")[None, :, None], (1, 1, frames))
    rot[0, :, 5] = np.nan                                       # one lost frame
    scipy.io.savemat(path / "qualisys.mat", {"trial": {"FrameRate": 60.0, "Frames": float(frames),
                                                       "RigidBodies": {"Rotations": rot}}})
    return t_g, t_m


def test_synthetic_times_layout_and_units(tmp_path):
    R = Rotation.from_euler("zyx", [30.0, 10.0, -20.0], degrees=True)
    folder = tmp_path / "trial"
    t_g, t_m = _write_folder(folder, R_enu_body=R)
    tr = read_android(folder)
    m = tr.meas
    # the accelerometer starts 1 ms after the gyro: the first gyro sample has none to interpolate from and goes
    np.testing.assert_array_equal(m.gyro_t_ns, START_S * 10**9 + np.rint(t_g[1:] * 1e9).astype(np.int64))
    np.testing.assert_array_equal(m.mag_t_ns, START_S * 10**9 + np.rint(t_m * 1e9).astype(np.int64))
    assert tr.imported.record["gyro_dropped_outside_accelerometer_span"] == "1"
    np.testing.assert_allclose(m.b_body_T, np.tile(R.inv().apply([0.0, 20.0, -40.0]) * 1e-6, (len(t_m), 1)),
                               rtol=0, atol=2e-11)       # 20 pT: 7 printed digits of 20-40 uT (1e-5 uT)
    np.testing.assert_allclose(R.apply(m.accel_body_m_s2), np.tile([0.0, 0.0, G_M_S2], (len(m.gyro_t_ns), 1)),
                               atol=1e-5)
    # truth: frame k at StartTime + k / 60 - offset, frame 5 (NaN) left out, R_enu_body as written column-major
    k = np.delete(np.arange(60), 5)
    np.testing.assert_array_equal(m.truth.attitude_t_ns,
                                  START_S * 10**9 + np.rint((k / 60.0 - OFFSET_S) * 1e9).astype(np.int64))
    q = Rotation.from_quat(m.truth.q_ref_body_wxyz[:, [1, 2, 3, 0]])
    assert np.degrees((q * R.inv()).magnitude()).max() < 1e-6
    assert tr.imported.record["truth_nan_frames"] == "1"
    assert m.sensor_profile == {"gyro": "nexus5", "mag": "nexus5"}


def test_synthetic_bad_input_one_line_errors(tmp_path):
    with pytest.raises(LogError, match="expected an Android trial folder"):
        read_android(tmp_path / "absent")
    bad = tmp_path / "bad"
    _write_folder(bad, bad_line=7)
    with pytest.raises(LogError, match=r"gyroscope\.txt: expected 7 space-separated numbers") as exc:
        read_android(bad)
    assert "\n" not in str(exc.value)
    noprops = tmp_path / "noprops"
    _write_folder(noprops, properties=False)
    with pytest.raises(LogError, match=r"record\.properties: expected record\.properties with \[Time\] StartTime"):
        read_android(noprops)
    good = tmp_path / "good"
    _write_folder(good)
    with pytest.raises(ConfigError, match="--gyro-file: expected one of uncalibrated, calibrated"):
        read_android(good, gyro_file="raw")
    (good / "timeAlignment.txt").write_text("-3.1 2\n")
    with pytest.raises(LogError, match=r"timeAlignment\.txt: expected one offset in seconds"):
        read_android(good)
