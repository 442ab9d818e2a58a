"""Campaigns and fleet processing on a 2-worker Dask LocalCluster."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fusion.campaign import aggregate, campaign, execute, fleet, run_one, RunSpec


@pytest.fixture(scope="module")
def small_campaign(tmp_path_factory):
    out = tmp_path_factory.mktemp("camp")
    rows = campaign("orbit", 3, out, duration_s=240.0, estimators=("isam2",), first_seed=7, workers=2)
    return out, rows


def test_campaign_runs_and_aggregates(small_campaign):
    out, rows = small_campaign
    assert [r["status"] for r in rows] == ["ok"] * 3
    assert len(list((out / "runs").glob("*.json"))) == 3
    agg = aggregate(rows)
    d = agg["estimators"]["isam2"]
    assert d["nees_samples"] == 12 and np.isfinite(d["nees_mean"])
    # an unbiased estimator cannot beat the Cramer-Rao bound systematically: the bias RMS over three
    # runs is above the chi-square(3)/3 lower 2.5 % quantile of the RMS ratio (0.27) and, for a
    # consistent one, below its upper quantile (1.76) with margin for the short runs' nonlinearity
    assert all(0.27 < r < 3.0 for r in d["bias_to_bound"]), d
    _bound_within_physics(agg["crlb"], first_seed=7, duration_s=240.0)
    # the keyframed graph at truth is within 1 % of the per-sample bound (tests/test_bounds.py): the
    # consistency ratio and the bound ratio agree to that
    assert abs(d["attitude_to_bound"] / d["attitude_consistency_ratio"] - 1.0) < 0.01, d


def _bound_within_physics(crlb: dict, first_seed: int, duration_s: float) -> None:
    """The campaign's pooled CRLB against closed forms for the same sensors (not the bound's own code)."""
    import math
    from fusion.estimators import config_from_profiles
    from fusion.sensors import get_gyro_profile, get_mag_profile
    from fusion.simulate.scenarios import simulate
    meas = simulate("orbit", duration_s=duration_s, seed=first_seed)
    rate_hz = 1e9 / float(np.median(np.diff(meas.gyro_t_ns)))
    cfg = config_from_profiles(get_gyro_profile(meas.sensor_profile["gyro"]),
                               get_mag_profile(meas.sensor_profile["mag"]), rate_hz)
    N = cfg.gyro_noise_density_rad_s_sqrt_hz
    # bias: nothing beats the gyro's white noise averaged over the record, N / sqrt(T) (the CRLB with the
    # attitude known exactly; 1.16 deg/h for 0.005 deg/s/sqrt(Hz) over 240 s; 1 %: T to a sample); the
    # magnetometer sees only the two axes across the field per sample, but the body's 2-4 deg/s rotation
    # sweeps the field through every axis within the record, so at most 5x (every axis observed for an
    # effective T / 25 = 10 s at least); measured 2.0-3.2x
    arw_deg_h = math.degrees(N / math.sqrt(duration_s)) * 3600.0
    ratio = np.asarray(crlb["bias_bound_final_deg_h"]) / arw_deg_h
    assert np.all((0.99 < ratio) & (ratio < 5.0)), ratio
    # attitude: one magnetometer sample alone gives sigma_mag / |B| (0.36 deg) about the axes across the
    # field, so linking the samples with a gyro can only do better; the floor is the gyro with its bias known,
    # the steady-state two-filter smoother of a random walk (q = N^2 / f_mag per sample) in white angle noise
    # (r = (sigma_mag / |B|)^2): P- = (q + sqrt(q^2 + 4 q r)) / 2, P_s = P- r / (P- + 2 r) (0.017 deg)
    mag_ok = np.all(np.isfinite(meas.b_body_T), axis=1)
    f_mag_hz = 1e9 / float(np.median(np.diff(meas.mag_t_ns[mag_ok])))
    sigma_theta_rad = cfg.mag_sigma_T / float(np.median(np.linalg.norm(meas.b_body_T[mag_ok], axis=1)))
    q, r = N**2 / f_mag_hz, sigma_theta_rad**2
    p_minus = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
    floor_deg = math.degrees(math.sqrt(p_minus * r / (p_minus + 2.0 * r)))
    assert floor_deg < crlb["att_bound_rms_deg"] < math.degrees(sigma_theta_rad), (
        floor_deg, crlb["att_bound_rms_deg"], math.degrees(sigma_theta_rad))
    # a causal filter sees only the past: above the smoother, and above the filter's own steady state
    # P_f = P- r / (P- + r) (bias known) as well
    filt_floor_deg = math.degrees(math.sqrt(p_minus * r / (p_minus + r)))
    assert crlb["filtered_att_bound_rms_deg"] > max(crlb["att_bound_rms_deg"], filt_floor_deg)


def _synthetic_rows(scale: float, n: int = 50, seed: int = 3):
    rng = np.random.default_rng(seed)
    rows = []
    for i in range(n):
        e = rng.standard_normal((4, 3)) * np.sqrt(scale)       # unit-covariance errors, scaled
        rows.append({"run_id": f"r{i}", "status": "ok",
                     "crlb": {"graph": {"att_bound_rms_deg": 0.1, "bias_bound_final_deg_h": [2.0, 2.0, 2.0]},
                              "per_sample": {"att_bound_rms_deg": 0.1, "filtered_att_bound_rms_deg": 0.2,
                                             "bias_bound_final_deg_h": [2.0, 2.0, 2.0]}},
                     "results": {"x": {"attitude_rms_deg": 0.1, "attitude_max_deg": 0.2, "nees_mean_run": 3.0,
                                       "nees_samples": list(np.sum(e**2, axis=1)),
                                       "bias_error_final_deg_h": list(2.0 * rng.standard_normal(3)),
                                       "bias_sigma_final_deg_h": [2.0, 2.0, 2.0]}}})
    return rows


def test_aggregate_consistency_check_detects_overconfidence():
    good = aggregate(_synthetic_rows(1.0))["estimators"]["x"]
    assert good["nees_inside_band"] and abs(good["nees_mean"] - 3.0) < 0.6     # 200 samples: sd 0.17
    # bias errors drawn at the bound: the ratio is 1 within the chi-square spread of 50 runs (+-20 %)
    assert all(0.75 < r < 1.25 for r in good["bias_to_bound"]), good
    bad = aggregate(_synthetic_rows(2.0))["estimators"]["x"]                    # covariance half too small
    assert not bad["nees_inside_band"]


def test_campaign_is_resumable(small_campaign):
    out, rows = small_campaign
    mtimes = {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")}
    again = campaign("orbit", 3, out, duration_s=240.0, estimators=("isam2",), first_seed=7, workers=2)
    assert [r["run_id"] for r in again] == [r["run_id"] for r in rows]
    assert {p: p.stat().st_mtime_ns for p in (out / "runs").glob("*.json")} == mtimes   # nothing rerun


def test_failing_run_is_recorded_and_others_finish(tmp_path):
    tasks = [("good", run_one, (RunSpec("lab-turn", 1, None, ("isam2",)),)),
             ("bad", run_one, (RunSpec("no-such-scenario", 2, None, ("isam2",)),))]
    rows = execute(tasks, tmp_path, workers=2)
    by = {r["run_id"]: r for r in rows}
    assert by["lab-turn_seed00001"]["status"] == "ok"
    assert by["no-such-scenario_seed00002"]["status"] == "failed"
    assert "no-such-scenario" in by["no-such-scenario_seed00002"]["error"]


def test_fleet_reports_a_bad_log_while_others_finish(tmp_path):
    from fusion.simulate.scenarios import simulate
    from logs.writer import write_log
    logs = tmp_path / "logs"
    logs.mkdir()
    write_log(str(logs / "a.mcap"), simulate("lab-turn", seed=1))
    (logs / "broken.mcap").write_bytes(b"\x89MCAP0\r\n garbage")
    rows = fleet(str(logs), tmp_path / "out", workers=2)
    by = {r["run_id"]: r for r in rows}
    assert by["a"]["status"] == "ok" and Path(by["a"]["output"]).exists()
    assert by["broken"]["status"] == "failed" and "broken.mcap" in by["broken"]["error"]


def test_aggregate_reads_rows_stored_before_the_per_sample_bound():
    """A resumed campaign directory may hold rows whose ``crlb`` is the graph's alone: they aggregate as
    the consistency reference, with no bound ratio claimed."""
    rows = _synthetic_rows(1.0, n=5)
    for r in rows:
        r["crlb"] = r["crlb"]["graph"]
    agg = aggregate(rows)
    d = agg["estimators"]["x"]
    assert "crlb" not in agg and "attitude_to_bound" not in d and "bias_to_bound" not in d
    assert d["attitude_consistency_ratio"] == pytest.approx(1.0)       # 0.1 deg achieved over a 0.1 deg graph
