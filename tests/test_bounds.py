"""The per-sample posterior CRLB (fusion.bounds): closed forms, GTSAM's graph at truth, the estimators.

Sensors of the simulated orbit: mpu6050 gyro (0.005 deg/s/sqrt(Hz)), hmc5883l magnetometer (205 nT with
its counts), 100 Hz / 10 Hz; each tolerance has its reason beside it.
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation
from scipy.stats import chi2

from fusion.bounds import BoundError, bound_at_truth, posterior_crlb, run_transitions
from fusion.estimators import config_from_profiles, get_estimator
from fusion.field import default_frame
from fusion.metrics import SETTLE_FRACTION, attitude_error_ref_rad
from fusion.sensors import HMC5883L, MPU6050
from fusion.simulate.scenarios import simulate
from fusion.units import DEG2RAD

ND = 0.005 * DEG2RAD          # rad/s/sqrt(Hz), the mpu6050's white rate noise
B_T = 40e-6                   # a 40 uT field


def _grid(duration_s: float, rate_hz: float) -> np.ndarray:
    return np.rint(np.arange(0.0, duration_s + 1e-9, 1.0 / rate_hz) * 1e9).astype(np.int64)


def _orbit_config(meas, **over):
    return config_from_profiles(MPU6050, HMC5883L, 100.0, frame=default_frame(meas), **over)


def test_scalar_random_walk_equals_the_closed_form_steady_state_smoother():
    """Still body, field along z: the x axis is a random walk (q = ND^2 h per magnetometer period h)
    seen directly with r = (sigma / |B|)^2. In the middle of a long record the smoothed variance is the
    closed form of the steady state: P_pred = (q + sqrt(q^2 + 4 q r)) / 2, P_filt = P_pred r / (P_pred + r),
    1 / P_smooth = 1 / P_filt + 1 / P_pred (forward filter and the time-reversed one are alike). The z
    axis (about the field) gets no information: prior + ND^2 t exactly."""
    grid = _grid(400.0, 100.0)
    mag_t = grid[::10]                                    # 10 Hz
    sigma_T, h = 400e-9, 0.1
    b_ref = np.tile([0.0, 0.0, B_T], (len(mag_t), 1))
    mid = grid[len(grid) // 2: len(grid) // 2 + 1]
    p0 = 1e-2                                             # rad^2
    pb = posterior_crlb(grid, np.repeat(np.eye(3)[None], len(grid), 0), mag_t, b_ref, np.append(mid, grid[-1]),
                        gyro_nd_rad_s_sqrt_hz=ND, bias_rw_rad_s2_sqrt_hz=0.0, mag_sigma_T=sigma_T,
                        P0_att_ref_rad2=np.eye(3) * p0, bias_prior_sigma_rad_s=1e-8)
    q, r = ND**2 * h, (sigma_T / B_T) ** 2
    p_pred = (q + math.sqrt(q * q + 4 * q * r)) / 2
    p_filt = p_pred * r / (p_pred + r)
    p_smooth = 1.0 / (1.0 / p_filt + 1.0 / p_pred)
    # 1e-6: the 1e-8 rad/s bias prior adds (1e-8 * 200 s)^2 = 4e-12 rad^2 against p_smooth ~ 1e-7 (4e-5 of
    # it, and only along the random walk the magnetometer pins, far less); the steady state is reached to
    # exp(-200 s / 0.6 s) in the middle
    np.testing.assert_allclose(pb.cov_att_ref_rad2[0, 0, 0], p_smooth, rtol=1e-4)
    np.testing.assert_allclose(pb.cov_att_ref_rad2[0, 1, 1], p_smooth, rtol=1e-4)
    np.testing.assert_allclose(pb.filtered_cov_att_ref_rad2[1, 0, 0], p_filt, rtol=1e-4)   # end: smoother = filter
    t_mid = (int(mid[0]) - int(grid[0])) * 1e-9
    np.testing.assert_allclose(pb.cov_att_ref_rad2[0, 2, 2], p0 + ND**2 * t_mid, rtol=1e-9)


def _van_loan(R_mid: np.ndarray, h: float, nd: float, qb: float):
    """Exact Phi, Q of x' = F x + w over h with F = [[0, -R], [0, 0]] held constant (Van Loan 1978)."""
    F = np.zeros((6, 6))
    F[:3, 3:] = -R_mid
    G = np.zeros((6, 6))
    G[:3, :3] = R_mid
    G[3:, 3:] = np.eye(3)
    Qc = np.diag([nd**2] * 3 + [qb**2] * 3)
    M = np.zeros((12, 12))
    M[:6, :6] = -F
    M[:6, 6:] = G @ Qc @ G.T
    M[6:, 6:] = F.T
    E = expm(M * h)
    Phi = E[6:, 6:].T
    return Phi, Phi @ E[:6, 6:]


def test_run_transitions_equal_van_loan_on_a_tumble_with_epochs_between_gyro_stamps():
    """The vectorised run composition against Van Loan's matrix exponential on 20 micro-steps per gyro
    interval (attitude at each micro-step's middle), composed one by one, for a 20 deg/s tumble with
    events that split gyro intervals. The bias random walk is made large (1e-3 rad/s/sqrt(s)) so that
    its terms weigh in."""
    rate = 50.0
    grid = _grid(2.0, rate)
    w_body = np.array([0.2, -0.25, 0.15]) * 1.0           # rad/s, ~20 deg/s
    t_s = (grid - grid[0]) * 1e-9
    R0 = Rotation.from_rotvec([0.3, -0.2, 0.9])
    R = (R0 * Rotation.from_rotvec(np.outer(t_s, w_body))).as_matrix()
    events = np.array([grid[0], grid[7] + 3_333_333, grid[30], grid[61] + 17_000_000, grid[-1]], np.int64)
    qb = 1e-3
    S, Q = run_transitions(grid, R, events, ND, qb)
    micro = 20
    for j in range(len(events) - 1):
        Phi_tot, Q_tot = np.eye(6), np.zeros((6, 6))
        edges = np.linspace(events[j] * 1e-9 - grid[0] * 1e-9, events[j + 1] * 1e-9 - grid[0] * 1e-9,
                            micro * 40 + 1)
        for a, b in zip(edges[:-1], edges[1:]):
            Rm = (R0 * Rotation.from_rotvec(w_body * 0.5 * (a + b))).as_matrix()
            Phi, Qd = _van_loan(Rm, b - a, ND, qb)
            Phi_tot, Q_tot = Phi @ Phi_tot, Phi @ Q_tot @ Phi.T + Qd
        # S: closed-form integral of the constant-rate attitude against the midpoint sum of 800 micro
        # steps (error (w h)^2 / 24 ~ 1e-8 relative)
        np.testing.assert_allclose(-S[j], Phi_tot[:3, 3:], rtol=0, atol=1e-8 * np.abs(S[j]).max())
        # Q: the white-noise share is exact; the random walk's own share within one gyro interval holds
        # the attitude at its start (w h = 4e-3 rad: ~4e-3 of that share, which is ~1e-4 of Q_tt here)
        np.testing.assert_allclose(Q[j], Q_tot, rtol=0, atol=2e-3 * np.abs(Q_tot).max())


def test_bias_bound_respects_and_reaches_the_arw_floor():
    """With the whole attitude known at every magnetometer epoch (two 1 pT samples of two orthogonal
    fields at each stamp: no axis left about a field), the bias is seen only through the gyro's white
    noise: its bound is the ARW floor (T / ND^2 + 1 / sigma_prior^2)^-1/2 on every body axis, and no
    less. A real magnetometer (one field, 200 nT) can only lose information: the bound stays above it."""
    T = 600.0
    grid = _grid(T, 100.0)
    t_s = (grid - grid[0]) * 1e-9
    R = Rotation.from_rotvec(np.outer(t_s, [0.02, 0.05, -0.03])).as_matrix()     # a slow tumble
    mag_t = grid[::10]
    sp = 0.1 * DEG2RAD
    floor = (T / ND**2 + 1 / sp**2) ** -0.5
    kw = dict(gyro_nd_rad_s_sqrt_hz=ND, bias_rw_rad_s2_sqrt_hz=1e-12, P0_att_ref_rad2=np.eye(3) * 0.25,
              bias_prior_sigma_rad_s=sp)
    two_t = np.repeat(mag_t, 2)
    two_b = np.tile([[B_T, 0.0, 0.0], [0.0, B_T, 0.0]], (len(mag_t), 1))
    known = posterior_crlb(grid, R, two_t, two_b, grid[-1:], mag_sigma_T=1e-12, **kw)
    sig = np.sqrt(np.diag(known.cov_bias_rad2_s2[0]))
    # 1e-3: the attitude is pinned to 1e-12 / 4e-5 rad = 2.5e-8 rad per epoch, against ND sqrt(0.1 s) =
    # 2.8e-5 rad of gyro noise per epoch: the bias sees the gyro alone to 1e-6; the 1e-12 random walk
    # adds nothing visible
    np.testing.assert_allclose(sig, floor, rtol=1e-3)
    tm = (mag_t - grid[0]) * 1e-9
    one_b = B_T * np.stack([np.cos(2e-3 * tm), np.sin(2e-3 * tm), 0.3 + 0 * tm], axis=1)    # one turning field
    real = posterior_crlb(grid, R, mag_t, one_b, grid[-1:], mag_sigma_T=HMC5883L.noise_sigma_T, **kw)
    real_sig = np.sqrt(np.diag(real.cov_bias_rad2_s2[0]))
    assert np.all(real_sig >= floor * (1 - 1e-9)), (real_sig, floor)
    assert np.all(real_sig > 1.2 * floor), (real_sig, floor)          # and measurably above it


@pytest.fixture(scope="module")
def orbit_120():
    return simulate("orbit", duration_s=120.0, seed=3)


def test_graph_at_truth_equals_the_bound_when_its_keyframes_are_the_magnetometer_epochs(orbit_120):
    """GTSAM's own marginals of the graph at truth, with a keyframe at every magnetometer sample (no
    sample moved by the gyro, no sigma inflation), no Huber weights and no gyro delay, are the same
    linear-Gaussian problem: the two implementations agree. The graph holds the bias constant over a
    keyframe where the bound lets it walk (1e-6 rad/s/sqrt(s)): a 1e-4 difference in the bias."""
    from fusion.campaign import graph_marginals_at_truth
    cfg = _orbit_config(orbit_120, keyframe_dt_s=0.1, mag_huber_k=0.0, gyro_delay_s=0.0)
    g = graph_marginals_at_truth(orbit_120, cfg)
    pb = bound_at_truth(orbit_120, cfg, g["kf_t_ns"], P0_att_ref_rad2=g["prior_cov_ref_rad2"])
    np.testing.assert_allclose(pb.cov_att_ref_rad2, g["cov_att_ref_rad2"], rtol=0,
                               atol=1e-4 * np.abs(g["cov_att_ref_rad2"]).max())
    np.testing.assert_allclose(np.einsum("nii->ni", pb.cov_bias_rad2_s2), np.einsum("nii->ni", g["cov_bias_rad2_s2"]),
                               rtol=1e-3)


def test_keyframed_graph_is_within_its_approximation_of_the_per_sample_bound(orbit_120):
    """The default 1 s keyframes move each magnetometer sample up to 1 s with the gyro and treat that
    partial rotation's noise as independent of the preintegrated factor (inflated sigma) and weight
    samples by Huber: information is lost (the graph larger) and correlations are ignored (the graph
    smaller). Either way the effect is of order nd^2 dt |B|^2 / sigma^2 per sample summed over a
    keyframe (~1e-3) times the samples sharing it: within 1 % of the bound in the trace at every
    keyframe. Measured on this run: -0.3 % .. +0.1 %; seed 3 with Huber off: +0.2 .. +0.6 % (the
    keyframed graph is then slightly OPTIMISTIC: it is not a bound, the per-sample recursion is)."""
    from fusion.campaign import graph_marginals_at_truth
    cfg = _orbit_config(orbit_120)
    g = graph_marginals_at_truth(orbit_120, cfg)
    pb = bound_at_truth(orbit_120, cfg, g["kf_t_ns"], P0_att_ref_rad2=g["prior_cov_ref_rad2"])
    ratio = np.einsum("nii->n", pb.cov_att_ref_rad2) / np.einsum("nii->n", g["cov_att_ref_rad2"])
    assert np.all(np.abs(ratio - 1.0) < 0.01), (ratio.min(), ratio.max())
    bias_ratio = np.einsum("nii->ni", pb.cov_bias_rad2_s2) / np.einsum("nii->ni", g["cov_bias_rad2_s2"])
    assert np.all(np.abs(bias_ratio - 1.0) < 0.03), (bias_ratio.min(), bias_ratio.max())   # Huber: 1-2 % of info


def rms_ratio_band(bound_var_axes: np.ndarray, n_runs: int, prob: float = 0.99) -> tuple[float, float]:
    """Two-sided band of (achieved RMS / bound RMS) over n_runs at the bound. Within a run the errors of
    a smoother are strongly correlated in time (the axis about the field drifts over minutes), so each
    run is taken as ONE independent draw per principal axis (the most conservative choice: the fewest
    degrees of freedom, the widest band); the three axes, of variances lambda_i, are pooled with
    Satterthwaite's effective dof nu = (sum lambda)^2 / sum lambda^2 per run. Then
    MSE / bound ~ chi2(nu N) / (nu N)."""
    lam = np.asarray(bound_var_axes, float)
    nu = n_runs * lam.sum() ** 2 / np.sum(lam**2)
    return (math.sqrt(chi2.ppf((1 - prob) / 2, nu) / nu), math.sqrt(chi2.ppf(1 - (1 - prob) / 2, nu) / nu))


def test_isam2_is_not_below_the_per_sample_bound_beyond_the_sampling_spread():
    """4 seeded 240 s orbits: the smoothed isam2 RMS over the per-sample CRLB of a smoother (both at the
    keyframe epochs after the first quarter) lies in the 99 % sampling band of an RMS from 4 runs (see
    rms_ratio_band; about 0.3-1.9 here, as the axis about the field dominates). An estimator far below it
    would mean the bound is not one; far above, an inefficient estimator."""
    sq, lam = [], []
    for seed in (1, 2, 3, 4):
        meas = simulate("orbit", duration_s=240.0, seed=seed)
        cfg = _orbit_config(meas)
        est = get_estimator("isam2")(meas, cfg)
        pb = bound_at_truth(meas, cfg, est.t_ns)
        err, _ = attitude_error_ref_rad(est, meas.truth)
        t = (est.t_ns - est.t_ns[0]) * 1e-9
        ok = t >= SETTLE_FRACTION * t[-1]
        sq.append((np.mean(np.sum(err[ok] ** 2, axis=1)), np.mean(np.einsum("nii->n", pb.cov_att_ref_rad2[ok]))))
        lam.append(np.mean(np.linalg.eigvalsh(pb.cov_att_ref_rad2[ok]), axis=0))
    mse, bound = np.sum(sq, axis=0)
    ratio = math.sqrt(mse / bound)
    lo, hi = rms_ratio_band(np.mean(lam, axis=0), 4)
    assert lo < ratio < hi, (ratio, lo, hi)


def test_bound_imports_neither_gtsam_nor_logs():
    """The bound is independent of the graph: computed without GTSAM (and, below the CLI, without logs/)."""
    import subprocess
    import sys
    code = ("import sys, fusion.bounds\n"
            "from fusion.simulate.scenarios import simulate\n"
            "from fusion.estimators.base import EstimatorConfig\n"
            "m = simulate('orbit', duration_s=5.0, seed=1)\n"
            "fusion.bounds.bound_at_truth(m, EstimatorConfig(), m.gyro_t_ns[:2])\n"
            "print(sorted(k for k in sys.modules if k.split('.')[0] in ('gtsam', 'logs')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]"


def test_bound_needs_truth_and_says_so():
    meas = simulate("orbit", duration_s=20.0, seed=1)
    import dataclasses
    no_truth = dataclasses.replace(meas, truth=None)
    with pytest.raises(BoundError, match="linearised at truth, got a log without truth"):
        bound_at_truth(no_truth, _orbit_config(meas), meas.gyro_t_ns[:1])
    with pytest.raises(BoundError, match="query epochs must lie inside the gyro span"):
        bound_at_truth(meas, _orbit_config(meas), np.array([meas.gyro_t_ns[-1] + 10**9]))


def test_compare_shows_the_bound_only_where_its_model_applies(orbit_120):
    """`fusion compare`'s x CRLB: computed for an eci orbit with truth; a ground log (gravity aiding,
    which the bound's model lacks) gets none rather than a ratio against the wrong model."""
    from fusion.compare import bound_applies, compare_rows, run_estimators
    cfg = _orbit_config(orbit_120)
    rows = compare_rows(orbit_120, run_estimators(orbit_120, cfg, ("isam2", "mekf")), cfg)
    by = {r["estimator"]: r for r in rows}
    assert by["isam2"]["crlb_kind"] == "smoothed" and by["mekf"]["crlb_kind"] == "filtered"
    # the bound is at the estimate's own scored epochs: isam2's row against bound_at_truth recomputed there
    est = run_estimators(orbit_120, cfg, ("isam2",))[0].estimate
    t = (est.t_ns - est.t_ns[0]) * 1e-9
    pb = bound_at_truth(orbit_120, cfg, est.t_ns[t >= SETTLE_FRACTION * t[-1]])
    want = math.degrees(math.sqrt(np.mean(np.einsum("nii->n", pb.cov_att_ref_rad2))))
    assert by["isam2"]["crlb_att_rms_deg"] == pytest.approx(want, rel=1e-6)   # same epochs, same recursion
    lab = simulate("lab-turn", seed=1)
    assert not bound_applies(lab, config_from_profiles(MPU6050, HMC5883L, 100.0, frame="ned"))


@pytest.mark.slow
def test_campaign_bound_ratio_inside_the_sampling_band(tmp_path):
    """8 runs of 600 s on Dask: the aggregate's bound ratio of isam2 in the 99 % band of 8 runs (one
    draw per run, the weak axis dominating: nu ~ 1 per run), and the consistency ratio within 2 % of it
    (the keyframed graph at truth is within 1 % of the bound, test above)."""
    from fusion.campaign import aggregate, campaign
    rows = campaign("orbit", 8, tmp_path, duration_s=600.0, estimators=("isam2",), first_seed=21, workers=2)
    agg = aggregate(rows)
    d = agg["estimators"]["isam2"]
    lo, hi = rms_ratio_band(np.array([0.0, 0.0, 1.0]), 8)
    assert lo < d["attitude_to_bound"] < hi, d
    assert abs(d["attitude_to_bound"] / d["attitude_consistency_ratio"] - 1.0) < 0.02, d
