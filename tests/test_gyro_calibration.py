"""Gyro calibration states (factors/gyro_calibration.py) and the magnetometer time offset
(factors/mag_time_offset.py): recursions against GTSAM, Jacobians against central differences, the
C = 0 factor against AHRSFactor, and small synthetic batch problems that recover a known calibration."""
import math

import gtsam
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from factors import B, R, gyro, magnetometer
from factors import gyro_calibration as gc
from factors import mag_time_offset as mto
from fusion.estimators import rotations

ND = 1e-4                  # rad/s/sqrt(Hz), a MEMS gyro (0.006 deg/s/sqrt(Hz))
DT_S = 0.01                # 100 Hz gyro
B_REF_T = np.array([22653.3, -1956.8, 44202.5]) * 1e-9   # NOAA field used in GTSAM testMagFactor


def _rand_rot(rng):
    return gtsam.Rot3(Rotation.random(random_state=rng.integers(1 << 31)).as_matrix())


def _pim(rng, n=100, calib_hat=None, bias_hat=None):
    w = rng.normal(0.0, 1.0, (n, 3))                     # ~1 rad/s on each axis: about 1 rad per interval
    b_hat = rng.normal(0.0, 0.01, 3) if bias_hat is None else bias_hat
    return w, gc.preintegrate(w, np.full(n, DT_S), b_hat, ND, calib_hat)


def test_recursion_matches_gtsam_preintegrated_rotation():
    rng = np.random.default_rng(1)
    w, pim = _pim(rng, n=200)
    pr = gtsam.PreintegratedRotation(gyro.rotation_params(ND))
    for wi in w:
        pr.integrateGyroMeasurement(wi, pim.bias_hat_rad_s, DT_S)
    ahrs = gyro.preintegrate(gyro.rotation_params(ND), w, np.full(len(w), DT_S), pim.bias_hat_rad_s)
    # same products of 200 rotations in float64: rounding only (~200 * 1e-16)
    np.testing.assert_allclose(pim.delta_R, pr.deltaRij().matrix(), atol=1e-12)
    np.testing.assert_allclose(pim.d_bias, pr.delRdelBiasOmega(), atol=1e-12)   # entries ~1 s
    np.testing.assert_allclose(pim.cov_rad2, ahrs.preintMeasCov(), rtol=1e-10, atol=1e-22)   # ~ND^2 * 2 s


@pytest.mark.parametrize("index", [0, 2, 3, 8])      # a scale and cross-axis terms of each kind
def test_calibration_jacobian_matches_reintegration(index):
    """D_m (the rate-weighted recursion) against re-integrating with the calibrated rate itself."""
    rng = np.random.default_rng(2)
    w, pim0 = _pim(rng)
    for eps in (1e-4, 1e-5):
        d = np.zeros(gc.CALIB_DIM)
        d[index] = eps
        pim1 = gc.preintegrate(w, np.full(len(w), DT_S), pim0.bias_hat_rad_s, ND, d)
        got = gtsam.Rot3.Logmap(gtsam.Rot3(pim0.delta_R.T @ pim1.delta_R))
        # first order: the remainder is O(eps^2 * |theta|^2) with |theta| ~ 1 rad over the interval,
        # against a first-order term ~eps * 1 rad: a wrong recursion misses by O(eps)
        np.testing.assert_allclose(got, pim0.d_misc[:, index] * eps, atol=5 * eps**2)


def _numerical_jacobian(factor, values, keys_dims, eps=1e-6):
    blocks = []
    for key, dim in keys_dims:
        J = np.zeros((factor.dim(), dim))
        for i in range(dim):
            d = np.zeros(dim)
            d[i] = eps
            out = []
            for s in (1, -1):
                v = gtsam.Values(values)
                if dim == 3 and chr(gtsam.Symbol(key).chr()) == "r":
                    v.update(key, values.atRot3(key).retract(s * d))
                else:
                    v.update(key, values.atVector(key) + s * d)
                out.append(factor.whitenedError(v))
            J[:, i] = (out[0] - out[1]) / (2 * eps)
        blocks.append(J)
    return np.hstack(blocks)


def test_calibration_factor_jacobians_numerical():
    rng = np.random.default_rng(3)
    for _ in range(5):                                   # random states, residuals of order 1 rad
        _, pim = _pim(rng, calib_hat=rng.normal(0, 0.01, gc.CALIB_DIM))
        f = gc.calibration_factor(pim, R(0), R(1), B(0), gc.C())
        v = gtsam.Values()
        v.insert(R(0), _rand_rot(rng))
        v.insert(R(1), _rand_rot(rng))
        v.insert(B(0), pim.bias_hat_rad_s + rng.normal(0, 0.01, 3))
        v.insert(gc.C(), pim.calib_hat + rng.normal(0, 0.01, gc.CALIB_DIM))
        A, _ = f.linearize(v).jacobian()
        num = _numerical_jacobian(f, v, [(R(0), 3), (R(1), 3), (B(0), 3), (gc.C(), gc.CALIB_DIM)])
        # central differences, eps = 1e-6: truncation ~eps^2 |e'''| and rounding ~1e-16 |e_w| / eps with
        # whitened errors |e_w| ~ 1 rad / (ND * sqrt(1 s)) = 1e4: both below 1e-6 of max|A| (~1e4 s),
        # while a sign or transpose slip gives an O(1) relative difference
        np.testing.assert_allclose(A, num, atol=1e-6 * np.max(np.abs(A)))
        assert np.all(A[:, -1] == 0.0)                   # the time offset is not in the gyro factor


def test_zero_calibration_equals_ahrs_factor():
    rng = np.random.default_rng(4)
    w, pim = _pim(rng, n=150)
    ahrs_pim = gyro.preintegrate(gyro.rotation_params(ND), w, np.full(len(w), DT_S), pim.bias_hat_rad_s)
    ours = gc.calibration_factor(pim, R(0), R(1), B(0), gc.C())
    ahrs = gyro.gyro_factor(R(0), R(1), B(0), ahrs_pim)
    for _ in range(5):
        v = gtsam.Values()
        v.insert(R(0), _rand_rot(rng))
        v.insert(R(1), _rand_rot(rng))
        v.insert(B(0), pim.bias_hat_rad_s + rng.normal(0, 0.02, 3))   # exercises the bias correction
        v.insert(gc.C(), np.zeros(gc.CALIB_DIM))
        # same formula and same sign (e = R_j.localCoordinates(R_i DeltaR(b))); rounding only
        np.testing.assert_allclose(ours.unwhitenedError(v), ahrs.unwhitenedError(v), atol=1e-9)
        np.testing.assert_allclose(ours.error(v), ahrs.error(v), rtol=1e-9)   # same noise model


# ----------------------------------------------------------------------------- synthetic problems

S_TRUE = np.array([0.008, -0.005, 0.003])               # +0.8 % correction on x
M_TRUE_RAD = np.radians([0.3, -0.2, 0.1, 0.3, -0.3, 0.15])  # cross-axis terms, 0.3 deg class
BIAS_TRUE = np.array([0.01, -0.02, 0.005])              # rad/s (0.6, 1.1, 0.3 deg/s)


def _simulate(rng, omega_fn, n_kf=60, dt_true_s=0.0, mag_hz=0.0):
    """ZOH truth R_{k+1} = R_k Exp(omega_k dt) (exactly the model integrated), gyro samples from the
    inverse calibration plus white noise; magnetometer samples at gyro-clock time t_m + dt_true."""
    calib = np.concatenate([S_TRUE, M_TRUE_RAD, [dt_true_s]])
    n = int(round(n_kf / DT_S))
    t_s = np.arange(n) * DT_S
    w_true = omega_fn(t_s)
    A_inv = np.linalg.inv(gc.correction_matrix(calib))
    w_meas = (w_true + BIAS_TRUE) @ A_inv.T + rng.normal(0.0, ND / math.sqrt(DT_S), (n, 3))
    Rs = np.empty((n + 1, 3, 3))
    Rs[0] = Rotation.from_rotvec([0.3, -0.5, 1.2]).as_matrix()
    steps = Rotation.from_rotvec(w_true * DT_S).as_matrix()
    for k in range(n):
        Rs[k + 1] = Rs[k] @ steps[k]
    sim = {"calib": calib, "t_ns": np.arange(n + 1, dtype=np.int64) * 10_000_000, "w": w_meas, "Rs": Rs,
           "kf": np.arange(0, n + 1, int(round(1.0 / DT_S)))}
    if mag_hz:
        t_m = np.arange(0.003, n_kf - 0.01, 1.0 / mag_hz)          # stamps between gyro samples
        tg = t_m + dt_true_s
        k = np.floor(tg / DT_S).astype(int)
        Rm = Rs[k] @ Rotation.from_rotvec(w_true[k] * (tg - k * DT_S)[:, None]).as_matrix()
        sim["mag_t_ns"] = np.round(t_m * 1e9).astype(np.int64)
        sim["b_meas"] = np.einsum("nji,j->ni", Rm, B_REF_T) + rng.normal(0.0, 100e-9, (len(t_m), 3))
    return sim


def _tumble(t):
    return np.column_stack([1.0 * np.sin(2 * np.pi * 0.13 * t), 0.8 * np.sin(2 * np.pi * 0.21 * t + 1.0),
                            1.2 * np.sin(2 * np.pi * 0.07 * t + 2.0)])


def _spin_z(t):
    return np.column_stack([0 * t, 0 * t, 1.2 * np.sin(2 * np.pi * 0.07 * t + 2.0)])


SIGMA_ATT_RAD = 1e-3       # keyframe attitude measurements (a star tracker class)
MAG_SIGMA_T = 100e-9


def _solve(sim, rng, attitude_priors=True, n_pass=3):
    """Batch LM, re-preintegrated (and magnetometer samples re-moved) about the previous estimate."""
    kf, w, t_ns = sim["kf"], sim["w"], sim["t_ns"]
    sig_prior = gc.prior_sigmas()
    meas = {k: gtsam.Rot3(sim["Rs"][i]).retract(rng.normal(0, SIGMA_ATT_RAD, 3)) for k, i in enumerate(kf)}
    b_hat, c_hat, values = np.zeros(3), np.zeros(gc.CALIB_DIM), None
    for _ in range(n_pass):
        g = gtsam.NonlinearFactorGraph()
        g.add(gc.calibration_prior_factor(gc.C(), sig_prior))
        g.add(gtsam.PriorFactorVector(B(0), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)))
        init = gtsam.Values()
        Rk = meas[0]
        for k in range(len(kf)):
            if attitude_priors or k == 0:
                g.add(gtsam.PriorFactorRot3(R(k), meas[k], gtsam.noiseModel.Isotropic.Sigma(3, SIGMA_ATT_RAD)))
            init.insert(R(k), meas[k] if attitude_priors else Rk)
            if k + 1 == len(kf):
                break
            i0, i1 = kf[k], kf[k + 1]
            pim = gc.preintegrate(w[i0:i1], np.full(i1 - i0, DT_S), b_hat, ND, c_hat)
            g.add(gc.calibration_factor(pim, R(k), R(k + 1), B(0), gc.C()))   # one constant bias here
            Rk = Rk.compose(gtsam.Rot3(pim.delta_R))
            if "mag_t_ns" in sim:
                sel = (sim["mag_t_ns"] > t_ns[i0]) & (sim["mag_t_ns"] <= t_ns[i1])
                carried = mto.moved_samples(w[i0:i1], t_ns[i0:i1], int(t_ns[i1]), sim["mag_t_ns"][sel],
                                            sim["b_meas"][sel], b_hat, c_hat)
                sig = magnetometer.effective_sigma_T(MAG_SIGMA_T, B_REF_T, ND, (t_ns[i1] - sim["mag_t_ns"][sel]) * 1e-9)
                g.add(mto.time_offset_field_factor(R(k + 1), B(0), gc.C(), carried,
                                                   np.tile(B_REF_T, (int(sel.sum()), 1)), sig, b_hat, c_hat))
        init.insert(B(0), b_hat)
        init.insert(gc.C(), c_hat)
        values = gtsam.LevenbergMarquardtOptimizer(g, init if values is None else values).optimize()
        b_hat, c_hat = values.atVector(B(0)), values.atVector(gc.C())
    cov = gtsam.Marginals(g, values).marginalCovariance(gc.C())
    return c_hat, cov, gc.observability(c_hat, cov, sig_prior), values.atVector(B(0))


def test_batch_recovers_scale_and_misalignment_from_attitude_measurements():
    rng = np.random.default_rng(5)
    sim = _simulate(rng, _tumble)
    c, cov, report, b = _solve(sim, rng)
    sig = np.sqrt(np.diag(cov))
    err = c - sim["calib"]
    # the estimate is a Gaussian draw about the truth: 3 sigma holds each component with 99.7 %
    assert np.all(np.abs(err[:9]) < 3 * sig[:9]), f"errors / sigma {err[:9] / sig[:9]}"
    # and the test can tell: the truth is far outside 3 sigma of the nominal (zero) calibration
    assert np.all(np.abs(sim["calib"][:9]) > 3 * sig[:9]), f"sigma {sig[:9]}"
    assert np.all(np.abs(b - BIAS_TRUE) < 3 * 1e-3)     # bias sigma ~ 1 mrad / 60 s ~ 2e-5 rad/s: ample
    flags = {r.name: r.observable for r in report}
    assert all(flags[n] for n in gc.CALIB_NAMES[:9])
    # nothing here measures the time offset (no magnetometer factor): sigma stays at its prior
    assert not flags["time_offset_s"] and report[gc.I_TIME_OFFSET].shrink > 0.99


def test_single_axis_motion_leaves_unexcited_terms_unobservable():
    rng = np.random.default_rng(6)
    sim = _simulate(rng, _spin_z)
    c, cov, report, _ = _solve(sim, rng)
    by = {r.name: r for r in report}
    # a spin about z excites only the terms multiplying omega_z: s_z, m_xz, m_yz
    for n in ("scale_z", "misalign_xz", "misalign_yz"):
        assert by[n].observable and abs(by[n].value - sim["calib"][gc.CALIB_NAMES.index(n)]) < 3 * by[n].sigma
    # the others multiply omega_x, omega_y, which only see the bias (a constant, confounded with b):
    # their sigma stays near the prior, and they are flagged
    for n in ("scale_x", "scale_y", "misalign_xy", "misalign_yx", "misalign_zx", "misalign_zy", "time_offset_s"):
        assert not by[n].observable and by[n].shrink > 0.8, f"{n}: sigma / prior {by[n].shrink:.3f}"


def _interval_with_mag(rng, n=100, m=30):
    t_ns = np.arange(n, dtype=np.int64) * 10_000_000
    w = rng.normal(0.0, 1.0, (n, 3))
    mag_t = np.sort(rng.integers(1, n * 10_000_000, m)).astype(np.int64)
    return w, t_ns, int(n * 10_000_000), mag_t, rng.normal(0, 3e-5, (m, 3))


def test_carried_samples_match_partial_rotations_and_their_derivatives():
    rng = np.random.default_rng(7)
    w, t_ns, end, mag_t, b_meas = _interval_with_mag(rng)
    b_hat, c_hat = rng.normal(0, 0.01, 3), rng.normal(0, 0.01, gc.CALIB_DIM)
    c_hat[gc.I_TIME_OFFSET] = 0.0123
    moved, d_dt, d_bm = mto.moved_samples(w, t_ns, end, mag_t, b_meas, b_hat, c_hat)
    # the same rotations as GraphBuilder.add_mag_factors (factors/gyro.py), calibrated rate, shifted stamps
    q = np.append(mag_t + 12_300_000, end)
    dR = rotations.partial_rotations(w @ gc.correction_matrix(c_hat).T, t_ns, end, q, b_hat)
    ref = np.einsum("ji,njk,nk->ni", dR[-1], dR[:-1], b_meas)
    np.testing.assert_allclose(moved, ref, atol=1e-12 * 3e-5)        # rounding of ~100 products
    # derivatives against re-carrying about perturbed points (eps = 1e-5): the central-difference
    # remainder is ~eps^2 |moved| / eps-scale terms ~1e-10 * 3e-5 T, rounding ~1e-16 * 3e-5 / eps; the
    # derivatives themselves are ~3e-5 T per unit, so 1e-8 * 3e-5 fails any sign or index slip
    eps = 1e-5
    for j in range(12):
        d = np.zeros(12)
        d[j] = eps
        b_p, c_p = b_hat + d[:3], c_hat.copy()
        c_p[:9] += d[3:]
        b_m, c_m = b_hat - d[:3], c_hat.copy()
        c_m[:9] -= d[3:]
        num = (mto.moved_samples(w, t_ns, end, mag_t, b_meas, b_p, c_p)[0]
               - mto.moved_samples(w, t_ns, end, mag_t, b_meas, b_m, c_m)[0]) / (2 * eps)
        np.testing.assert_allclose(d_bm[:, :, j], num, atol=1e-8 * 3e-5)
    eps_dt = 1e-4                                          # 100 us: whole nanoseconds, as the stamps are
    c_p, c_m = c_hat.copy(), c_hat.copy()
    c_p[gc.I_TIME_OFFSET] += eps_dt
    c_m[gc.I_TIME_OFFSET] -= eps_dt
    num = (mto.moved_samples(w, t_ns, end, mag_t, b_meas, b_hat, c_p)[0]
           - mto.moved_samples(w, t_ns, end, mag_t, b_meas, b_hat, c_m)[0]) / (2 * eps_dt)
    # the rate is held per sample, so the central difference is exact to rounding (the relative step is
    # eps_dt * 1 rad/s = 1e-4, remainder ~1e-8 * |b| / eps_dt), except where +-100 us crosses a gyro
    # sample edge (a rate jump): those samples are left out
    q = mag_t + 12_300_000
    crosses = np.floor((q - 100_000) / 10_000_000) != np.floor((q + 100_000) / 10_000_000)
    assert (~crosses).sum() >= 25
    np.testing.assert_allclose(d_dt[~crosses], num[~crosses], atol=1e-7 * np.abs(d_dt).max())


def test_time_offset_factor_jacobians_numerical():
    rng = np.random.default_rng(9)
    w, t_ns, end, mag_t, b_meas = _interval_with_mag(rng, m=5)
    b_hat, c_hat = rng.normal(0, 0.01, 3), rng.normal(0, 0.01, gc.CALIB_DIM)
    carried = mto.moved_samples(w, t_ns, end, mag_t, b_meas, b_hat, c_hat)
    f = mto.time_offset_field_factor(R(1), B(0), gc.C(), carried, rng.normal(0, 3e-5, (5, 3)),
                                     np.full(5, MAG_SIGMA_T), b_hat, c_hat)
    v = gtsam.Values()
    v.insert(R(1), _rand_rot(rng))
    v.insert(B(0), b_hat + rng.normal(0, 0.01, 3))
    v.insert(gc.C(), c_hat + rng.normal(0, 0.02, gc.CALIB_DIM))
    A, _ = f.linearize(v).jacobian()
    num = _numerical_jacobian(f, v, [(R(1), 3), (B(0), 3), (gc.C(), gc.CALIB_DIM)])
    # whitened errors ~3e4 nT / 100 nT = 300: rounding ~1e-16 * 300 / 1e-6, far below 1e-6 * max|A|
    np.testing.assert_allclose(A, num, atol=1e-6 * np.max(np.abs(A)))


def test_time_offset_recovered_with_gyro_and_magnetometer():
    """gyro + magnetometer only (an R(0) prior, no keyframe attitudes): 20 ms offset, a tumbling body."""
    rng = np.random.default_rng(8)
    sim = _simulate(rng, _tumble, n_kf=40, dt_true_s=0.020, mag_hz=25.0)
    c, cov, report, _ = _solve(sim, rng, attitude_priors=False)
    sig = np.sqrt(np.diag(cov))
    i = gc.I_TIME_OFFSET
    assert abs(c[i] - 0.020) < 3 * sig[i], f"dt {c[i] * 1e3:.3f} ms, sigma {sig[i] * 1e3:.3f} ms"
    assert 0.020 > 3 * sig[i] and report[i].observable   # resolved, not just the prior
    assert abs(c[0] - S_TRUE[0]) < 3 * sig[0]


def test_bad_input_messages():
    with pytest.raises(ValueError, match="expected omega \\(n, 3\\) and dt \\(n,\\)"):
        gc.preintegrate(np.zeros((4, 2)), np.full(4, 0.01), np.zeros(3), ND)
    with pytest.raises(ValueError, match="every dt > 0"):
        gc.preintegrate(np.zeros((2, 3)), np.array([0.01, 0.0]), np.zeros(3), ND)
    with pytest.raises(ValueError, match="expected 10 values"):
        gc.correction_matrix(np.zeros(9))
    with pytest.raises(ValueError, match="expected time_offset_s sigma > 0"):
        gc.prior_sigmas(time_offset_s=0.0)
    with pytest.raises(ValueError, match="10x10 covariance"):
        gc.observability(np.zeros(10), np.eye(9), gc.prior_sigmas())


# ----------------------------------------------------------------------------- in the estimators (GraphBuilder)

from fusion.estimators import get_estimator                     # noqa: E402
from fusion.estimators.base import EstimatorConfig              # noqa: E402
from fusion.metrics import accuracy                             # noqa: E402
from fusion.types import Measurements, Site, Truth              # noqa: E402

G_NED = np.array([0.0, 0.0, 9.80665])                 # gravity, NED (down): the accelerometer senses -g
B_NED_T = np.array([27.5e-6, 0.0, 29.0e-6])           # a mid-latitude field in a magnetic-north NED frame
MAG_SIGMA_T = 100e-9
# injected sensor (what the gyro does to the true rate): +0.8 % scale on x, -0.5 % on z, 0.3 % cross-axis
E_INJECT = np.array([[0.008, 0.003, 0.0], [0.0, 0.0, 0.003], [-0.003, 0.0, -0.005]])


def _log(rng, omega_fn, duration_s=60.0, sensitivity=np.eye(3), mag_offset_s=0.0):
    """A ground log (gyro + accelerometer at 100 Hz, magnetometer at 20 Hz) of a sensor turning about its
    centre in a constant field, with truth: ZOH truth R_k+1 = R_k Exp(omega_k dt) (what the graph integrates
    with gyro_delay_s = 0), gyro = sensitivity @ omega + bias + white noise; the magnetometer sample stamped
    t_m saw the attitude at gyro-clock time t_m + mag_offset_s (factors/mag_time_offset.py's dt)."""
    n = int(round(duration_s / DT_S))
    t_s = np.arange(n) * DT_S
    w_true = omega_fn(t_s)
    Rs = np.empty((n, 3, 3))
    Rs[0] = Rotation.from_rotvec([0.2, -0.1, 0.7]).as_matrix()
    steps = Rotation.from_rotvec(w_true * DT_S).as_matrix()
    for k in range(n - 1):
        Rs[k + 1] = Rs[k] @ steps[k]
    bias = np.array([0.004, -0.003, 0.002])                        # rad/s (0.2 deg/s class)
    gyro = w_true @ np.asarray(sensitivity).T + bias + rng.normal(0.0, ND / math.sqrt(DT_S), (n, 3))
    accel = np.einsum("nji,j->ni", Rs, -G_NED) + rng.normal(0.0, 0.01, (n, 3))
    t_m = np.arange(0.104, duration_s - 0.1, 0.05)
    tg = t_m + mag_offset_s
    k = np.floor(tg / DT_S).astype(int)
    Rm = Rs[k] @ Rotation.from_rotvec(w_true[k] * (tg - k * DT_S)[:, None]).as_matrix()
    b = np.einsum("nji,j->ni", Rm, B_NED_T) + rng.normal(0.0, MAG_SIGMA_T, (len(t_m), 3))
    t0 = 1_780_272_000_000_000_000
    g_ns = t0 + np.round(t_s * 1e9).astype(np.int64)
    m_ns = t0 + np.round(t_m * 1e9).astype(np.int64)
    truth = Truth(frame="ned", attitude_t_ns=t0 + np.round(tg * 1e9).astype(np.int64),
                  q_ref_body_wxyz=Rotation.from_matrix(Rm).as_quat(scalar_first=True),
                  bias_t_ns=g_ns[[0, -1]], gyro_bias_body_rad_s=np.tile(bias, (2, 1)))
    return Measurements(gyro_t_ns=g_ns, omega_body_rad_s=gyro, mag_t_ns=m_ns, b_body_T=b, accel_body_m_s2=accel,
                        site=Site(lat_deg=19.43, lon_deg=-99.13, alt_m=2240.0), truth=truth, source="test:tumble")


def _tumbling(t):
    """All three axes excited with changing rates (~1 rad/s), so scale is not a constant bias."""
    return np.column_stack([1.0 * np.sin(2 * np.pi * 0.13 * t), 0.8 * np.sin(2 * np.pi * 0.21 * t + 1.0),
                            0.9 * np.sin(2 * np.pi * 0.07 * t + 2.0)])


def _yaw_only(t):
    return np.column_stack([np.zeros_like(t), np.zeros_like(t), 1.0 * np.sin(2 * np.pi * 0.1 * t)])


def _config(calibration: bool) -> EstimatorConfig:
    return EstimatorConfig(frame="ned", ref_field_T=tuple(B_NED_T), gyro_delay_s=0.0, gyro_noise_density_rad_s_sqrt_hz=ND,
                           gyro_bias_rw_rad_s2_sqrt_hz=1e-6, gyro_bias_prior_sigma_rad_s=0.02, mag_sigma_T=MAG_SIGMA_T,
                           rest_detection=False, gyro_calibration=calibration, calib_scale_prior_sigma=0.02,
                           calib_misalign_prior_sigma_rad=0.01)


def _components(est):
    return {c["name"]: c for c in est.diagnostics["gyro_calibration"]["components"]}


@pytest.mark.parametrize("estimator", ["batch", "isam2"])
def test_graph_recovers_injected_scale_and_cross_axis(estimator):
    meas = _log(np.random.default_rng(11), _tumbling, sensitivity=np.eye(3) + E_INJECT)
    # the innovation gate on (batch has none): with the alignment carried by the gyro it keeps a tumbling
    # sensor's samples (tests/test_alignment_motion.py)
    cfg = _config(True)
    est = get_estimator(estimator)(meas, cfg)
    comps = _components(est)
    # the state is the correction (I + M) = sensitivity^-1 = I - E + E^2 - ...: first order -E, the E^2 terms
    # are < 1e-4, below a fifth of the sigmas asserted below
    expected = {"scale_x": -0.008, "scale_y": 0.0, "scale_z": 0.005, "misalign_xy": -0.003, "misalign_yz": -0.003,
                "misalign_zx": 0.003, "misalign_xz": 0.0, "misalign_yx": 0.0, "misalign_zy": 0.0}
    for name, want in expected.items():
        c = comps[name]
        assert c["observable"], f"{name}: sigma {c['sigma']:.2g} vs prior {c['prior_sigma']:.2g}"
        # recovered within 3 sigma (the marginal's), and that sigma well below the 0.3 % injected cross-axis
        assert abs(c["value"] - want) < 3 * c["sigma"], f"{name}: {c['value']:+.5f} +- {c['sigma']:.5f}, want {want:+.5f}"
        assert c["sigma"] < 0.003 / 3, f"{name}: sigma {c['sigma']:.2g} not below a third of the 0.3 % injected"
    assert not comps["time_offset_s"]["estimated"] and not comps["time_offset_s"]["observable"]
    # the attitude keeps its accuracy: without the state the 0.8 % scale on 1 rad/s is a ~0.5 deg/s rate error
    acc_on = accuracy(est, meas)
    acc_off = accuracy(get_estimator(estimator)(meas, cfg.replace(gyro_calibration=False)), meas)
    assert acc_on["attitude_rms_deg"] < acc_off["attitude_rms_deg"], (acc_on["attitude_rms_deg"], acc_off["attitude_rms_deg"])
    # NEES of a 3-dof error: mean 3 if consistent; 6 allows the settle-in and the field's few samples a keyframe
    assert acc_on["nees_mean"] < 6.0, acc_on["nees_mean"]


def test_fixed_lag_carries_the_calibration_state():
    """The fixed-lag loop re-stamps C(0) (never marginalised) and reports it, with the summary's warning. Its
    number is a filter's and biased: the magnetometer samples stay carried by the C point of their time (no
    re-build pass), so on this log scale_x ends at -0.0068 +- 0.0001 (injected -0.008) and scale_z at +0.0031
    +- 0.0001 (injected +0.005), many of its sigmas off (README "Gyro calibration"). Asserted: the plumbing
    (the state moved from its prior mean 0 with the right sign by more than half the injected error, its
    sigma far below the prior) and the note that says not to trust the number."""
    meas = _log(np.random.default_rng(11), _tumbling, sensitivity=np.eye(3) + E_INJECT)
    est = get_estimator("fixed-lag")(meas, _config(True).replace(innovation_gate=False))
    comps = _components(est)
    for name, want in (("scale_x", -0.008), ("scale_z", 0.005)):
        c = comps[name]
        assert c["observable"] and c["sigma"] < 0.05 * c["prior_sigma"], c
        assert 0.5 * abs(want) < abs(c["value"]) < 1.5 * abs(want) and np.sign(c["value"]) == np.sign(want), c
    assert "biased" in est.diagnostics["gyro_calibration"]["note"]


@pytest.mark.parametrize("estimator", ["batch", "isam2"])
def test_graph_recovers_the_gyro_magnetometer_time_offset(estimator):
    dt_true_s = 0.020                            # the magnetometer's sample is 20 ms older on the gyro's clock
    meas = _log(np.random.default_rng(15), _tumbling, mag_offset_s=dt_true_s)
    cfg = _config(True).replace(gyro_time_offset=True, calib_time_offset_prior_sigma_s=0.05,
                                innovation_gate=estimator == "batch")
    est = get_estimator(estimator)(meas, cfg)
    c = _components(est)["time_offset_s"]
    assert c["estimated"] and c["observable"], c
    # within 3 sigma, and that sigma inside issue 16's 2 ms (at ~1 rad/s a 1 ms offset turns a sample 0.06 deg)
    assert abs(c["value"] - dt_true_s) < 3 * c["sigma"], c
    assert c["sigma"] < 0.002, c
    # ignoring the offset costs accuracy: 20 ms at ~1 rad/s puts each sample ~1 deg off its attitude
    acc_on = accuracy(est, meas)["attitude_rms_deg"]
    acc_off = accuracy(get_estimator(estimator)(meas, cfg.replace(gyro_time_offset=False)), meas)["attitude_rms_deg"]
    assert acc_on < acc_off, (acc_on, acc_off)


def test_rotation_about_one_axis_leaves_the_others_unobservable():
    meas = _log(np.random.default_rng(12), _yaw_only)
    comps = _components(get_estimator("batch")(meas, _config(True)))
    # omega = (0, 0, w_z): only the z column of M multiplies a nonzero rate (scale_z, misalign_xz, misalign_yz);
    # every term of the x and y columns multiplies zero, its sigma stays at its prior
    for name in ("scale_x", "scale_y", "misalign_xy", "misalign_yx", "misalign_zx", "misalign_zy"):
        c = comps[name]
        assert not c["observable"], f"{name}: {c['sigma']:.2g} vs prior {c['prior_sigma']:.2g}"
        assert c["sigma"] > 0.9 * c["prior_sigma"], f"{name}: sigma {c['sigma']:.2g} shrank below 0.9 x prior"
    assert comps["scale_z"]["observable"], comps["scale_z"]


@pytest.mark.xfail(strict=True, reason="measured: on a perfect gyro the state costs +0.0096 +- 0.0058 deg RMS over 8 "
                   "seeds (35 %, 0.027 -> 0.037 deg) where its marginals predict +1.6 %; why is open (issue #16), "
                   "and it is why --gyro-calibration auto asks for a large ratio (setup.AUTO_AIDING_RATIO)")
def test_calibration_on_a_perfect_gyro_costs_no_accuracy():
    """No injected error: the state (9 more unknowns) must not cost attitude accuracy beyond the run-to-run
    spread of the seeds."""
    on, off = [], []
    for seed in (21, 22, 23):
        meas = _log(np.random.default_rng(seed), _tumbling)
        on.append(accuracy(get_estimator("batch")(meas, _config(True)), meas)["attitude_rms_deg"])
        off.append(accuracy(get_estimator("batch")(meas, _config(False)), meas)["attitude_rms_deg"])
    on, off = np.array(on), np.array(off)
    spread = float(np.std(off, ddof=1))
    assert float(np.mean(on - off)) <= spread, f"on {on}, off {off}: mean difference above the spread {spread:.4f}"


def test_setup_auto_switch_and_summary_rows():
    from fusion import api
    from fusion.metrics import summary_rows
    meas = _log(np.random.default_rng(13), _tumbling, duration_s=30.0, sensitivity=np.eye(3) + E_INJECT)
    default = {m["name"]: m for m in api.estimate(meas, "batch", check=False, frame="ned", declination_deg=0.0
                                                   ).summary["model"]}
    # the default is auto; on this ~0.8 rad/s tumble the 3 % default scale prior leaves ~1.4 deg a keyframe, ~5x
    # the gravity window's 0.29 deg, below the 20x that turns the state on (tests/test_fast_rotation.py has one above)
    assert default["gyro_calibration"]["value"] == "off", default["gyro_calibration"]
    assert default["gyro_calibration"]["source"].startswith("auto:") and "below 20 x" in default["gyro_calibration"]["source"]
    run = api.estimate(meas, "batch", check=False, frame="ned", declination_deg=0.0, gyro_calibration="on")
    model = {m["name"]: m for m in run.summary["model"]}
    assert model["gyro_calibration"]["value"] == "on"
    assert model["gyro_scale_prior_sigma"]["source"].startswith("default")
    cal = run.summary["gyro_calibration"]
    assert [c["name"] for c in cal["components"]][-1] == "time_offset"
    assert cal["components"][-1]["status"] in ("observable", "unobservable")     # estimated: an unknown gyro
    text = dict(summary_rows(run.summary))
    assert "  scale_x [%]" in text and ("observable" in text["  scale_x [%]"])
    still = _log(np.random.default_rng(14), lambda t: np.zeros((len(t), 3)), duration_s=30.0)
    model = {m["name"]: m for m in api.estimate(still, "batch", check=False, frame="ned", declination_deg=0.0,
                                                gyro_calibration="auto").summary["model"]}
    assert model["gyro_calibration"]["value"] == "off", model["gyro_calibration"]


def test_calibration_options_errors():
    from fusion.errors import ConfigError
    from fusion.estimators.setup import RunOptions
    with pytest.raises(ConfigError, match="gyro_calibration: expected one of auto, on, off, got 'yes'"):
        RunOptions(gyro_calibration="yes")
    with pytest.raises(ConfigError, match="gyro_time_offset: the time offset lives in the calibration state"):
        EstimatorConfig(gyro_time_offset=True)
    with pytest.raises(ConfigError, match="calib_scale_prior_sigma: expected a finite value > 0"):
        EstimatorConfig(gyro_calibration=True, calib_scale_prior_sigma=0.0)
