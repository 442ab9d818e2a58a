"""``fusion thesis``: the bounds against their textbook limits, and one quick run (table, flags, figures,
JSON) checked against its own physics."""
from __future__ import annotations

import argparse
import contextlib
import io
import json
import math

import numpy as np
import pytest
from scipy.stats import chi2

from fusion.cli import thesis
from fusion import thesis_bounds as bounds
from fusion import thesis_experiments as experiments
from fusion.units import DEG2RAD, DEG_H_PER_RAD_S

MPU6050_N_RAD_S_SQRT_HZ = 0.005 * DEG2RAD        # datasheet rate noise density


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="fusion")
    thesis.add_parser(p.add_subparsers(dest="command"))
    return p


# ----------------------------------------------------------------------------- bounds

def test_bias_bound_one_hour_and_scaling():
    one_hour = bounds.bias_bound_rad_s(MPU6050_N_RAD_S_SQRT_HZ, 3600.0) * DEG_H_PER_RAD_S
    assert one_hour == pytest.approx(0.30, rel=1e-12)          # 0.005 deg/s/sqrt(Hz) / 60 sqrt(s): exact arithmetic
    for T in (60.0, 600.0, 3600.0):                               # 1/sqrt(T): four times longer, half the bound
        assert bounds.bias_bound_rad_s(MPU6050_N_RAD_S_SQRT_HZ, T) / bounds.bias_bound_rad_s(
            MPU6050_N_RAD_S_SQRT_HZ, 4 * T) == pytest.approx(2.0, rel=1e-12)


def test_exact_bias_bound_tends_to_formula_and_grows_with_the_walk():
    N, T, f = MPU6050_N_RAD_S_SQRT_HZ, 600.0, 20.0
    simple = bounds.bias_bound_rad_s(N, T)
    # angle known (1 urad), constant bias, wide prior: the KF's bound is N/sqrt(T); 1e-6 relative covers
    # the 2 sigma_theta^2 / T^2 end term and the 1 rad/s prior
    exact = bounds.bias_mean_bound_rad_s(N, T, f, angle_sigma_rad=1e-6, bias_rw_rad_s2_sqrt_hz=0.0,
                                         bias_prior_sigma_rad_s=1.0)
    assert exact == pytest.approx(simple, rel=1e-6)
    noisy = bounds.bias_mean_bound_rad_s(N, T, f, angle_sigma_rad=5e-3, bias_rw_rad_s2_sqrt_hz=1e-6,
                                         bias_prior_sigma_rad_s=1.0)
    assert noisy > exact                                          # less information cannot tighten a bound
    assert math.isinf(bounds.bias_mean_bound_rad_s(N, T, f, angle_sigma_rad=math.inf))   # angle never measured


@pytest.mark.parametrize("bias_prior", [None, 1.0])
def test_heading_bound_limits(bias_prior):
    sigma_h, n = 0.01, 100
    # no gyro (huge random walk): every epoch stands alone, rms = sigma_h, std = sigma_h sqrt(1 - 1/n)
    loose = bounds.heading_bound(1e3, sigma_h, 20.0, n, bias_prior)
    assert loose.rms_rad == pytest.approx(sigma_h, rel=1e-6)       # 1e-6: the residual gyro coupling
    assert loose.std_rad == pytest.approx(sigma_h * math.sqrt(1 - 1 / n), rel=1e-6)
    if bias_prior is None:
        # a perfect gyro with a known bias: one heading seen n times, rms = sigma_h / sqrt(n), std ~ 0
        tight = bounds.heading_bound(1e-6, sigma_h, 20.0, n, None)
        assert tight.rms_rad == pytest.approx(sigma_h / math.sqrt(n), rel=1e-5)   # N sqrt(T) = 2e-6 rad
        assert tight.std_rad < 1e-3 * tight.rms_rad


def test_prob_record_std_matches_chi_square_for_white_errors():
    n, sigma = 50, 0.01
    C = np.eye(n) * sigma**2                                      # white: n s^2 / sigma^2 ~ chi2(n - 1)
    for x in (0.008, 0.01, 0.012):
        p = bounds.prob_record_std_at_most(C, x)
        assert p == pytest.approx(chi2.cdf(n * x**2 / sigma**2, n - 1), abs=0.006)   # ~4 MC sigma at 1e5 draws


def test_gyro_only_expectation_limits():
    b, T = 30.0 / DEG_H_PER_RAD_S, 20.0
    e = bounds.gyro_only_expected_heading(b, 0.0, 0.0, T)         # a pure ramp b t over [0, T]
    assert e["std_rad"] == pytest.approx(b * T / math.sqrt(12.0), rel=1e-12)
    assert e["rms_rad"] == pytest.approx(b * T / math.sqrt(3.0), rel=1e-12)


def test_add_parser_defaults():
    args = _parser().parse_args(["thesis"])
    assert args.func is thesis.cmd_thesis
    assert (args.out, args.json, args.seed, args.quick) == ("thesis_out", None, experiments.DEFAULT_SEED, False)


# ----------------------------------------------------------------------------- one quick run

@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    d = tmp_path_factory.mktemp("thesis")
    out, js = d / "figs", d / "thesis.json"
    args = _parser().parse_args(["thesis", "--quick", "--out", str(out), "--json", str(js)])
    buf, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(err):
        rc = args.func(args)
    assert rc == 0
    # standard JSON only (no NaN / Infinity tokens)
    num = json.loads(js.read_text(), parse_constant=lambda c: pytest.fail(f"non-standard JSON constant {c}"))
    return {"table": buf.getvalue(), "stderr": err.getvalue(), "num": num, "out": out}


def test_quick_run_table_rows_and_figures(quick_run):
    table = quick_run["table"]
    assert "QUICK RUN" in table and f"{experiments.QUICK_DRIFT_S:.0f} s" in table
    for label in ("90 s static: mean", "90 s static: std", "static drift over", "gyro alone",
                  *(f"drift after compensation, {n}" for n in experiments.STATIC_ESTIMATORS),
                  *(f"turn heading-error std: {'Kalman' if n == 'thesis-kf' else 'fusion'}, {n}"
                    for n in experiments.TURN_METHODS)):
        assert label in table, label
    assert "CIRCULAR" in table and "configured from the thesis, not an independent reproduction" in table
    for name in ("static_90s.png", "drift_per_axis.png", "turn_heading_error.png"):
        p = quick_run["out"] / name
        # a blank 10 x 7 in Agg figure at 110 dpi is ~10 kB; ours carry hundreds of points per curve
        assert p.exists() and p.stat().st_size > 30_000, name
    assert quick_run["num"]["quick"] is True and quick_run["num"]["static_record_s"] == experiments.QUICK_DRIFT_S


def test_table_flags_compensated_drift_claim_below_bound(quick_run):
    claim = quick_run["num"]["compensated_drift_claim"]
    # the datasheet's 0.005 deg/s/sqrt(Hz) over the quick record's 600 s: N / sqrt(T) = 0.005 * 3600 / sqrt(600)
    # = 0.7348 deg/h, and 0.30 deg/h for one hour (hand arithmetic; 1e-3 covers the record being one sample short)
    T_s = quick_run["num"]["static_record_s"]
    assert claim["bound_deg_h"] == pytest.approx(0.005 * 3600.0 / math.sqrt(T_s), rel=1e-3)
    assert claim["bound_1h_deg_h"] == pytest.approx(0.30, rel=1e-12)
    assert claim["below_bound"] and claim["below_1h_bound"]      # the thesis's 0.01 deg/h: 73x and 30x below
    row = next(line for line in quick_run["table"].splitlines() if "drift after compensation, thesis-kf" in line)
    assert "THESIS BELOW BOUND" in row
    # an efficient estimator's error is N(0, b^2) per axis: P(|e| <= x) = erf(x / (sqrt2 b)) ~ 2 x / (sqrt(2 pi) b)
    # for x << b (next term -(x/b)^3 / (3 sqrt(2 pi)) is 3e-5 relative), cubed for three independent axes
    p_hand = (2.0 * 0.01 / (math.sqrt(2.0 * math.pi) * 0.005 * 3600.0 / math.sqrt(T_s))) ** 3
    assert claim["p_efficient_all_axes_simple"] == pytest.approx(p_hand, rel=1e-3)


def test_static_drift_is_the_true_bias_within_its_arw_bound(quick_run):
    sd = quick_run["num"]["static_drift"]
    # the accumulated drift of a gyro at rest is its mean bias plus the mean of its white noise: the
    # latter is N / sqrt(T) = 0.73 deg/h (1 sigma, 600 s, N = 0.005 deg/s/sqrt(Hz)); 4 sigma per axis
    sigma_deg_h = 0.005 * 3600.0 / math.sqrt(sd["duration_s"])
    err = np.asarray(sd["drift_deg_h"]) - np.asarray(sd["true_bias_record_mean_deg_h"])
    assert np.all(np.abs(err) < 4.0 * sigma_deg_h), (err, sigma_deg_h)
    # and it is the thesis's drift within the profile's 3 deg/h turn-on spread (4 sigma) plus that noise
    assert np.all(np.abs(np.asarray(sd["drift_deg_h"]) - np.asarray(sd["thesis_deg_h"]))
                  < 4.0 * math.hypot(3.0, sigma_deg_h))


def test_isam2_residual_drift_consistent_with_own_sigma_and_bound(quick_run):
    d = quick_run["num"]["compensated_drift"]["isam2"]
    r = np.asarray(d["residual_drift_deg_h"])
    sig = np.asarray(d["reported_sigma_deg_h"])
    bound = np.asarray(d["bound_deg_h"])
    # within 4 of its own sigma per axis: a Gaussian exceeds that with p = 6e-5; the reported sigma is
    # the record-mean variance, which is >= the variance of the record-mean error
    assert np.all(np.abs(r) <= 4.0 * sig), (r, sig)
    # it does not claim to beat the CRLB (1 %: the bound is computed per axis, ignoring correlations)
    assert np.all(sig >= 0.99 * bound), (sig, bound)
    # not closer to truth than chance allows: if its error were the bound's N(0, bound^2) on each axis,
    # sum (r / bound)^2 ~ chi2(3), and P(chi2(3) <= value) >= 1e-3
    assert d["p_below"] >= 1e-3, d["chi2_3dof"]
    # the bias recovered within its ARW bound: no estimator's bound is below N / sqrt(T) (the CRLB with the
    # attitude known exactly; 0.1 %: the record is one sample short of T), and the residual drift is
    # within 4 of those bounds per axis (a Gaussian exceeds 4 sigma with p = 6e-5)
    arw_deg_h = 0.005 * 3600.0 / math.sqrt(quick_run["num"]["static_record_s"])
    assert np.all(bound >= 0.999 * arw_deg_h), (bound, arw_deg_h)
    assert np.all(np.abs(r) <= 4.0 * bound), (r, bound)


def test_turn_gyro_alone_against_fused(quick_run):
    tr = quick_run["num"]["turn"]
    b = tr["bound"]
    g = tr["methods"]["gyro-alone"]["trapezoid_delay_removed"]["std_deg"]
    # physics: over 20 s the MPU6050's ~31 deg/h bias ramps the gyro-alone heading to ~0.05 deg std,
    # more than twice the fused heading's bound (0.022 deg)
    assert b["gyro_alone_expected_std_deg"] > 2.0 * b["std_bound_deg"]
    # the measured gyro-alone std is dominated by b_z T / sqrt(12) (b_z = 30.7 +- 3 deg/h): factor 2
    assert 0.5 < g / b["gyro_alone_expected_std_deg"] < 2.0
    # fused: the thesis's compass in the graph (midpoint hold, the default) is far better than the gyro alone at the
    # default seed (measured 6x; 2x leaves room for the other engineers' estimator changes)
    fused = tr["methods"]["isam2-heading"]["default"]["std_deg"]
    assert g > 2.0 * fused, (g, fused)
    # the start-of-interval hold lags by half a sample: the default midpoint hold must beat it
    assert tr["methods"]["isam2"]["default"]["std_deg"] < tr["methods"]["isam2"]["start_hold"]["std_deg"]


def test_turn_bound_reported_against_thesis_fusion(quick_run):
    b = quick_run["num"]["turn"]["bound"]
    assert b["std_bound_bias_known_deg"] < b["std_bound_deg"]        # knowing the bias can only help
    assert b["std_bound_deg"] < b["rms_bound_deg"]                   # the std removes the record mean
    # physics brackets the heading bound (bias known): at best the gyro is perfect and the n compass samples
    # average to sigma_h / sqrt(n); at worst the gyro adds nothing and each epoch has its own sigma_h
    sigma_h, n = b["heading_sigma_per_sample_deg"], b["n_samples"]
    assert sigma_h / math.sqrt(n) <= b["rms_bound_bias_known_deg"] <= sigma_h
    # the per-sample compass noise is the magnetometer's sigma over the horizontal field (tilt known)
    assert sigma_h == pytest.approx(math.degrees(b["mag_sigma_T"] / b["b_horizontal_T"]), rel=1e-12)
    assert 0.0 <= b["p_efficient_thesis_fusion"] <= 1.0
    row = next(line for line in quick_run["table"].splitlines() if "turn heading-error std: fusion, isam2 " in line)
    assert ("below bound" in row.lower()) == (0.0115 < b["std_bound_deg"])   # the flag says what the numbers say


def test_heading_bound_matches_the_steady_state_smoother():
    # the bias-known heading bound is the RTS smoother of a random walk (q = N^2 dt) seen in white noise
    # (r = sigma_h^2); mid-record, far from both ends, it is the steady-state two-filter smoother:
    # forward predicted P- solves the scalar Riccati P-^2 - q P- - q r = 0, the backward filter (same model)
    # has the same P-, and 1/P_s = 1/P_f + 1/P- with P_f = P- r / (P- + r)  =>  P_s = P- r / (P- + 2 r)
    N, sigma_h, f, n = 1e-2, 1e-2, 20.0, 400       # coherence sqrt(r / q) = 4.5 samples: steady by sample 50
    q, r = N**2 / f, sigma_h**2
    p_minus = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
    p_s = p_minus * r / (p_minus + 2.0 * r)
    hb = bounds.heading_bound(N, sigma_h, f, n, None)
    # the ends' transient decays as ((1 - K))^k with K ~ 0.2: below 1e-9 relative by sample 100
    np.testing.assert_allclose(hb.sigma_t_rad[100:-100], math.sqrt(p_s), rtol=1e-9)


def test_seed_must_be_non_negative():
    from fusion.errors import ConfigError
    with pytest.raises(ConfigError, match="seed: expected a non-negative integer"):
        experiments.run_thesis(seed=-1, quick=True)
