"""The pipeline on real recordings that nobody on this team wrote (../shared/data, skipped when absent):
BROAD (optical truth), PX4 ULogs (against the onboard EKF2) and ROS 2 MCAP logs (end to end).

Settings are principled, never fitted to these files: noise from the log's own rest phases and field
spread (fusion.calibrate.real_sensor_noise), the gravity aid's defaults (factors/gravity.py), the
magnetometer for heading only where gravity holds the tilt (mag_model 'yaw'), keyframes every 0.5 s.
BROAD's reference frame points to the lab's magnetic north, so it is scored with declination 0 in 'enu'.
The bounds below sit above what was measured (module constants MEASURED_*), to catch regressions.
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from fusion import frames
from fusion.calibrate import real_sensor_noise
from fusion.estimators import EstimatorConfig, get_estimator
from fusion.metrics import truth_attitude_at
from fusion.types import Truth

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
BROAD = {"02": DATA / "broad" / "02_undisturbed_slow_rotation_B.hdf5",
         "05": DATA / "broad" / "05_undisturbed_slow_rotation_with_breaks_B.hdf5"}
PX4 = DATA / "px4"
ROS2 = DATA / "ros2_mcap"
KEYFRAME_DT_S = 0.5
# the generic consumer-MEMS numbers these hand-set configurations were measured with (a bare EstimatorConfig()
# is the thesis's MPU6050 + HMC5883L, whose 45 ms low-pass delay these sensors do not have)
GENERIC_MEMS = dict(gyro_delay_s=0.0, gyro_bias_rw_rad_s2_sqrt_hz=2e-5, gyro_bias_prior_sigma_rad_s=np.radians(0.5),
                    mag_sigma_T=200e-9)

# Measured on these trials (RMSE over the movement samples, heading included, deg). Peers on the same
# trials: VQF 1.38 / 0.99 online, 1.01 / 0.63 offline; imufusion 1.71 / 1.83; a reference MEKF 2.09 / 1.17.
MEASURED_RMSE_DEG = {("02", "batch"): 0.95, ("05", "batch"): 0.61, ("02", "isam2"): 0.96, ("05", "isam2"): 0.61,
                     ("02", "mekf"): 2.35, ("05", "mekf"): 1.32}
BOUND_RMSE_DEG = {("02", "batch"): 1.1, ("05", "batch"): 0.75, ("02", "isam2"): 1.1, ("05", "isam2"): 0.75,
                  ("02", "mekf"): 2.7, ("05", "mekf"): 1.6}


def _need(path: Path):
    if not path.exists():
        pytest.skip(f"{path} absent: the shared real-data folder is not installed beside the project")


# ----------------------------------------------------------------------------- helpers (scoring)

def dense_attitude_wxyz(est, meas) -> np.ndarray:
    """A keyframe estimate at every gyro sample: the gyro integrated from each keyframe with its bias,
    the mismatch at the next keyframe spread linearly over the interval (a smoother's dense output)."""
    t, w = meas.gyro_t_ns, meas.omega_body_rad_s
    if len(est.t_ns) == len(t) and np.array_equal(est.t_ns, t):
        return est.q_ref_body_wxyz
    Rk = frames.quat_wxyz_to_rotation(est.q_ref_body_wxyz).as_matrix()
    idx = np.searchsorted(t, est.t_ns)
    out = np.full((len(t), 4), np.nan)
    for k in range(len(idx) - 1):
        i0, i1 = idx[k], idx[k + 1]
        dt = np.diff(t[i0:i1 + 1]) * 1e-9
        steps = Rotation.from_rotvec((w[i0:i1] - est.gyro_bias_body_rad_s[k]) * dt[:, None]).as_matrix()
        seq = np.empty((i1 - i0 + 1, 3, 3))
        seq[0] = Rk[k]
        for j in range(i1 - i0):
            seq[j + 1] = seq[j] @ steps[j]
        E = Rotation.from_matrix(Rk[k + 1] @ seq[-1].T).as_rotvec()
        a = (t[i0:i1 + 1] - t[i0]) / max(int(t[i1] - t[i0]), 1)
        seq = np.einsum("nij,njk->nik", Rotation.from_rotvec(a[:, None] * E).as_matrix(), seq)
        out[i0:i1 + 1] = frames.rotation_to_quat_wxyz(Rotation.from_matrix(seq))
    return out


def broad_rmse_deg(trial, q_wxyz: np.ndarray) -> float:
    """BROAD's metric: RMS geodesic angle to the optical truth over the movement samples (heading in)."""
    sel = trial.movement & trial.truth_valid & np.all(np.isfinite(q_wxyz), axis=1)
    q_true = trial.q_truth_wxyz[sel] / np.linalg.norm(trial.q_truth_wxyz[sel], axis=1, keepdims=True)
    e = (frames.quat_wxyz_to_rotation(q_wxyz[sel]) * frames.quat_wxyz_to_rotation(q_true).inv()).magnitude()
    return float(np.degrees(np.sqrt(np.mean(e**2))))


def broad_rmse_at_stamps_deg(trial, t_ns: np.ndarray, q_wxyz: np.ndarray) -> float:
    """BROAD's metric for estimates stamped between the IMU samples (ours: the gyro stamps less the modelled
    delay): the truth slerped to each estimate's own stamp, counted where both neighbouring samples are
    tracked and in movement (rounding to a sample index would be off by half a sample: 0.2-0.4 deg at 2 rad/s)."""
    t_s = np.asarray(trial.meas.gyro_t_ns, dtype=np.int64)
    t = np.asarray(t_ns, dtype=np.int64)
    i = np.clip(np.searchsorted(t_s, t, side="right") - 1, 0, len(t_s) - 2)
    a = (t - t_s[i]) / (t_s[i + 1] - t_s[i])
    ok = (a >= 0) & (a <= 1) & trial.movement[i] & trial.movement[i + 1] & trial.truth_valid[i] \
        & trial.truth_valid[i + 1] & np.all(np.isfinite(q_wxyz), axis=1)
    R0 = frames.quat_wxyz_to_rotation(trial.q_truth_wxyz[i[ok]])
    R1 = frames.quat_wxyz_to_rotation(trial.q_truth_wxyz[i[ok] + 1])
    R_true = R0 * Rotation.from_rotvec((R0.inv() * R1).as_rotvec() * a[ok][:, None])
    e = (frames.quat_wxyz_to_rotation(q_wxyz[ok]) * R_true.inv()).magnitude()
    return float(np.degrees(np.sqrt(np.mean(e**2))))


def tilt_heading_deg(est, ref_t_ns, ref_q_wxyz, frame="ned"):
    """fusion.metrics.tilt_heading_deg's tilt and heading differences (what `fusion compare` reports)."""
    from fusion.metrics import tilt_heading_deg as th
    tilt, dh, _, _ = th(est, ref_t_ns, ref_q_wxyz, frame)
    return tilt, dh


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# ----------------------------------------------------------------------------- BROAD

@pytest.fixture(scope="module", params=["02", "05"])
def broad(request):
    _need(BROAD[request.param])
    from logs.importers.broad import read_broad
    trial = read_broad(BROAD[request.param])
    noise = real_sensor_noise(trial.meas, KEYFRAME_DT_S)
    cfg = EstimatorConfig(**{**GENERIC_MEMS, **noise.overrides()}, frame="enu", declination_deg=0.0,
                          keyframe_dt_s=KEYFRAME_DT_S, mag_model="yaw")
    return request.param, trial, cfg


def _broad_case(broad, name):
    tr, trial, cfg = broad
    est = get_estimator(name)(trial.meas, cfg)
    rmse = broad_rmse_deg(trial, dense_attitude_wxyz(est, trial.meas))
    print(f"\nBROAD {tr} {name}: RMSE {rmse:.3f} deg (measured when written {MEASURED_RMSE_DEG[(tr, name)]:.2f}); "
          f"gravity used {est.diagnostics['counts'].get('gravity_used')}, gated {est.diagnostics['counts'].get('gravity_gated')}")
    assert rmse < BOUND_RMSE_DEG[(tr, name)], f"BROAD {tr} {name}: RMSE {rmse:.3f} deg"
    return tr, trial, est


def test_broad_batch(broad):
    tr, trial, est = _broad_case(broad, "batch")
    c = est.diagnostics["counts"]
    assert c["gravity_used"] > 0.7 * c["keyframes"] and c["gravity_rest"] > 0
    if tr == "05":
        # the rest phases' mean gyro is the bias (about [0.0035, 0.0021, -0.0040] rad/s)
        rest = trial.meas.omega_body_rad_s[~trial.movement].mean(axis=0)
        err = est.gyro_bias_body_rad_s[-1] - rest
        print(f"BROAD 05 bias: estimate {np.round(est.gyro_bias_body_rad_s[-1], 5)} rest mean {np.round(rest, 5)} rad/s")
        assert np.all(np.abs(err) < 4e-4), err               # measured ~2.5e-4 rad/s on y and z


def test_broad_mekf(broad):
    _broad_case(broad, "mekf")


@pytest.mark.slow
def test_broad_isam2(broad):
    _broad_case(broad, "isam2")


def _readme_broad_headline_deg(trial: str) -> float:
    """The README's headline RMSE for a BROAD trial: its defaults table ("ours (isam2, defaults)")."""
    import re
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    label = r"BROAD 02, RMSE / final bias error" if trial == "02" else r"BROAD 05"
    m = re.search(r"^\| " + re.escape(label) + r" \| ([0-9.]+) deg", readme, re.M)
    assert m, f"README.md: expected a defaults-table row '| {label} | <rmse> deg ...', found none"
    return float(m.group(1))


@pytest.mark.parametrize("tr", ["02", "05"])
def test_readme_broad_headline(tr):
    # the README's headline on BROAD: isam2 with the tool's defaults, as `fusion run LOG --frame enu
    # --declination 0` runs it (the library call the CLI makes), scored the benchmark's way over the
    # movement samples at every gyro sample; ~13 s (02) and ~6 s (05). The threshold is the README's own
    # number to the digits it prints (+ half its last digit): a change that loses accuracy must update it
    _need(BROAD[tr])
    from fusion.api import estimate
    from logs.importers.broad import read_broad
    claim_deg = _readme_broad_headline_deg(tr)
    trial = read_broad(BROAD[tr])
    run = estimate(trial.meas, "isam2", frame="enu", declination_deg=0.0, check=False)
    # an attitude at every gyro sample, stamped at the time the sample stands for (the stamp minus the
    # gyro's delay): scored against the truth at that stamp, as benchmarks/bench_peers.py does
    delay_ns = int(round(run.setup.config.gyro_delay_s * 1e9))
    assert np.array_equal(run.dense.t_ns, trial.meas.gyro_t_ns - delay_ns)
    rmse = broad_rmse_at_stamps_deg(trial, run.dense.t_ns, run.dense.q_ref_body_wxyz)
    print(f"\nBROAD {tr} isam2 defaults: RMSE {rmse:.3f} deg (README {claim_deg:.2f})")
    assert rmse < claim_deg + 0.005, f"BROAD {tr}: RMSE {rmse:.3f} deg, README claims {claim_deg:.2f}"


def test_broad_import_command(tmp_path):
    _need(BROAD["02"])
    from fusion.cli.imports import add_parsers
    from logs.reader import read_log
    import argparse
    p = argparse.ArgumentParser()
    add_parsers(p.add_subparsers())
    out = tmp_path / "b02.mcap"
    args = p.parse_args(["import", "broad", str(BROAD["02"]), "-o", str(out)])
    assert args.func(args) == 0
    meas = read_log(out)
    assert meas.truth.frame == "enu" and meas.site.lat_deg == pytest.approx(52.5167)
    assert 40e-6 < np.median(np.linalg.norm(meas.b_body_T, axis=1)) < 48e-6     # the lab's ~44 uT, in tesla


# ----------------------------------------------------------------------------- PX4 against EKF2

@pytest.fixture(scope="module")
def px4_logs(tmp_path_factory):
    _need(PX4 / "sample_px4_events.ulg")
    from logs.importers import write_imported
    from logs.importers.px4 import read_px4, read_reference
    from logs.reader import read_log
    d = tmp_path_factory.mktemp("px4")
    out = {}
    for name in ("sample_log_small.ulg", "sample_px4_events.ulg"):
        src = PX4 / name
        before = src.read_bytes()
        imp = read_px4(src)
        path = d / (name + ".mcap")
        write_imported(path, imp, source_path=str(src))
        assert src.read_bytes() == before
        out[name] = (imp, read_log(path), read_reference(path))
    return out


def _px4_vs_ekf2(px4_logs, name, estimator="batch"):
    imp, meas, ref = px4_logs[name]
    est = get_estimator(estimator)(meas, EstimatorConfig(**GENERIC_MEMS, frame="ned",
                                                                   keyframe_dt_s=KEYFRAME_DT_S, mag_model="yaw"))
    tilt, dh = tilt_heading_deg(est, *ref["attitude"])
    tb, bb = ref["gyro_bias"]
    b_ekf = np.array([np.interp(est.t_ns, tb, bb[:, i]) for i in range(3)]).T
    db = est.gyro_bias_body_rad_s[-1] - b_ekf[-1]
    print(f"\nPX4 {name} {estimator} vs EKF2: tilt RMS {_rms(tilt):.2f} deg (max {tilt.max():.2f}), heading "
          f"mean {dh.mean():+.2f} RMS {_rms(dh):.2f} deg, final bias ours {np.round(est.gyro_bias_body_rad_s[-1], 4)} "
          f"EKF2 {np.round(b_ekf[-1], 4)} rad/s")
    return imp, est, tilt, dh, db


def test_px4_import_records_conventions(px4_logs):
    imp, meas, ref = px4_logs["sample_log_small.ulg"]
    assert imp.record["time_source"].startswith("GPS time")
    assert imp.record["start_utc"].startswith("2021-04-21T06:30")
    assert meas.gnss is not None and 63.0 < np.median(meas.gnss.lat_deg) < 64.0
    assert "FRD" in imp.record["body_frame"] and imp.record["reference_frame"] == "ned"
    assert -9.9 < np.median(meas.accel_body_m_s2[:, 2]) < -9.5       # FRD at rest: specific force along -z
    assert set(ref) == {"attitude", "gyro_bias"}
    imp2, meas2, _ = px4_logs["sample_px4_events.ulg"]
    assert imp2.record["param_EKF2_MAG_DECL"] and meas2.gnss is not None


def test_px4_sitl_agrees_with_ekf2(px4_logs):
    _, est, tilt, dh, db = _px4_vs_ekf2(px4_logs, "sample_px4_events.ulg")
    assert _rms(tilt) < 0.5 and _rms(dh) < 1.0          # measured 0.08 and 0.26 deg
    assert np.all(np.abs(db) < 5e-4)                    # measured < 3e-4 rad/s


def test_px4_small_log_tilt_agrees_and_the_magnetometer_is_flagged(px4_logs):
    _, est, tilt, dh, db = _px4_vs_ekf2(px4_logs, "sample_log_small.ulg")
    # tilt from gravity agrees with EKF2; the heading cannot: this log's external magnetometer is not in the
    # body axes (its dip against gravity is -8 deg, the IGRF's 75 deg) and EKF2's own heading moves 12 deg
    assert _rms(tilt) < 0.5
    assert any("dip measured against gravity" in w for w in est.diagnostics["warnings"])
    assert abs(db[0]) < 5e-4                             # the x bias, the one EKF2 had settled


def test_px4_compare_sets_our_estimate_beside_ekf2(px4_logs, tmp_path, capsys):
    """`fusion compare` on an imported PX4 log: the second table is EKF2's /px4/* topics against ours."""
    _, meas, _ = px4_logs["sample_px4_events.ulg"]
    js = tmp_path / "c.json"
    out = _run(["compare", meas.source, "--estimators", "batch,mekf", "--keyframe-dt", str(KEYFRAME_DT_S),
                "--mag-model", "yaw", "--json", str(js)], capsys)
    assert "Against PX4 EKF2 (onboard)" in out
    rows = {r["estimator"]: r for r in json.loads(js.read_text())["rows"]}
    for name in ("batch", "mekf"):
        ref = rows[name]["reference"]
        print(f"\nPX4 SITL compare {name} vs EKF2: tilt RMS {ref['tilt_diff_rms_deg']:.3f} deg, heading mean "
              f"{ref['heading_diff_mean_deg']:+.2f} RMS {ref['heading_diff_rms_deg']:.2f} deg, bias diff "
              f"{np.round(ref['bias_diff_final_deg_h'], 1)} deg/h")
        # measured 0.09 / 0.09 deg tilt and 0.23 / 0.36 deg heading RMS; bounds: a few times that, well
        # below what a wrong frame convention gives (tens of degrees)
        assert ref["tilt_diff_rms_deg"] < 0.5 and ref["heading_diff_rms_deg"] < 1.5
        # the bias is weakly observable in 32 s: the difference to EKF2's is bounded at 4 of our own final
        # 1-sigma (the same options through the library call `fusion compare` makes; a Gaussian passes 4 sigma
        # with p = 6e-5 per axis; EKF2's own error adds to the difference, its bias having settled longer)
        from fusion.api import estimate
        own = estimate(meas, name, keyframe_dt_s=KEYFRAME_DT_S, mag_model="yaw", check=False)
        sigma_deg_h = np.asarray(own.summary["gyro_bias_sigma_final_deg_h"])
        assert np.all(np.abs(ref["bias_diff_final_deg_h"]) < 4 * sigma_deg_h), (ref["bias_diff_final_deg_h"],
                                                                                 sigma_deg_h)


# ----------------------------------------------------------------------------- ROS 2 MCAP end to end

def _run(argv, capsys):
    from fusion.cli import main
    rc = main(argv)
    out, err = capsys.readouterr()
    assert rc == 0, err
    return out


def test_ros2_phidgets_runs_and_skips_nan_magnetometer(tmp_path, capsys):
    src = ROS2 / "phidgets_imu_upside_down_ros2.mcap"
    _need(src)
    summary = tmp_path / "s.json"
    _run(["run", str(src), "-o", str(tmp_path / "f.mcap"), "--site", "40.82,-73.95,30", "--frame", "enu",
          "--estimator", "isam2", "--no-check", "--json", str(summary)], capsys)
    s = json.loads(summary.read_text())
    c = s["diagnostics"]["counts"]
    # every non-NaN sample is used or counted by a gate (this uncalibrated magnetometer's |B| swings with
    # orientation): nothing is lost silently
    assert c["mag_nan_skipped"] == 6990 and c["gravity_used"] > 40
    assert c["mag_used"] + c["mag_gated"] + c.get("mag_innovation_gated", 0) >= 6974 - c.get("mag_outside_gyro_span", 0)
    # the import path reads the same file with rosbags: same samples, NaN rows kept and counted
    out = tmp_path / "imp.mcap"
    _run(["import", "rosbag", str(src), "-o", str(out), "--site", "40.82,-73.95,30"], capsys) \
        if _has_import_command() else _import_rosbag(src, out)
    from logs.reader import read_log
    m = read_log(out)
    assert len(m.gyro_t_ns) == 13964 and m.notes["mag_nan"] == 6990


def test_ros2_ardrone_says_the_magnitude_is_not_a_field(tmp_path, capsys):
    src = ROS2 / "ardrone_imu_ros2.mcap"
    _need(src)
    summary = tmp_path / "s.json"
    _run(["run", str(src), "-o", str(tmp_path / "f.mcap"), "--site", "40.82,-73.95,30", "--frame", "enu",
          "--estimator", "mekf", "--json", str(summary)], capsys)
    warnings = json.loads(summary.read_text())["diagnostics"]["warnings"]
    assert any("magnitude is constant" in w and "not a field" in w for w in warnings), warnings
    # the dip against gravity (1.7 deg here) is found by the setup and by build_problem: listed once
    assert any("dip measured against gravity" in w for w in warnings)
    assert len(warnings) == len(set(warnings)), warnings


def _has_import_command() -> bool:
    from fusion.cli import build_parser
    return "import" in build_parser().format_help()


def _import_rosbag(src, out):
    from logs.importers import write_imported
    from logs.importers.rosbag import read_rosbag
    from logs.importers import parse_site
    write_imported(out, read_rosbag(src, site=parse_site("40.82,-73.95,30")), source_path=str(src))
