"""fusion.metrics helpers that must give scipy's numbers exactly (the fused output and the summary are
compared bit for bit before and after a speed change)."""
from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from fusion import frames
from fusion.metrics import slerp_wxyz_at


def test_slerp_at_few_queries_is_scipy_slerp_to_the_bit():
    rng = np.random.default_rng(7)
    key_t_ns = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(5_000_000, 15_000_000, 5000))  # ~100 Hz, jittered
    q_wxyz = frames.rotation_to_quat_wxyz(Rotation.random(len(key_t_ns), random_state=3))
    # a few queries (the set-up is made for their intervals only): the ends, exact keys, random stamps
    t_ns = np.sort(np.concatenate([key_t_ns[[0, 1, 2, 2500, -2, -1]],
                                   rng.integers(key_t_ns[0], key_t_ns[-1], 400)]))
    t0 = key_t_ns[0]
    expected = Slerp((key_t_ns - t0).astype(float), frames.quat_wxyz_to_rotation(q_wxyz))((t_ns - t0).astype(float))
    got = slerp_wxyz_at(key_t_ns, q_wxyz, t_ns)
    np.testing.assert_array_equal(got.as_quat(), expected.as_quat())      # identical, not close
    # as many queries as keys: scipy's Slerp itself, the same numbers
    t_all = np.sort(rng.integers(key_t_ns[0], key_t_ns[-1], 6000))
    np.testing.assert_array_equal(slerp_wxyz_at(key_t_ns, q_wxyz, t_all).as_quat(),
                                  Slerp((key_t_ns - t0).astype(float), frames.quat_wxyz_to_rotation(q_wxyz))(
                                      (t_all - t0).astype(float)).as_quat())


def test_attitude_error_is_scipys_to_round_off_and_zero_at_truth():
    """The numpy quaternion path of attitude_error_ref_rad against scipy's Rotation and Slerp: the same
    errors to float64 round-off (1e-12 rad: each product or logarithm of unit quaternions rounds at
    ~1e-16, and the attitude errors we report are printed to 1e-6 deg = 2e-8 rad), including angles near
    pi, near zero and exactly at the truth's stamps; the estimate equal to the truth gives zero."""
    from fusion.metrics import attitude_error_ref_rad
    from fusion.types import Estimate, Truth
    rng = np.random.default_rng(11)
    tt = 1_700_000_000_000_000_000 + np.cumsum(rng.integers(50_000_000, 150_000_000, 3000))   # ~10 Hz truth
    q_true = frames.rotation_to_quat_wxyz(Rotation.random(len(tt), random_state=5))
    q_true[::2] *= -1.0                                  # both signs of the same rotations
    t = np.sort(np.concatenate([tt[[0, 7, -1]], rng.integers(tt[0] - 10**9, tt[-1] + 10**9, 20000)]))
    n = len(t)
    small = Rotation.from_rotvec(rng.normal(size=(n, 3)) * 10.0 ** rng.uniform(-12, 0, (n, 1)))
    t0 = tt[0]
    R_true = Slerp((tt - t0).astype(float), frames.quat_wxyz_to_rotation(q_true))(
        (np.clip(t, tt[0], tt[-1]) - t0).astype(float))
    R_est = small * R_true                               # errors from 1e-12 rad to ~pi
    R_est = Rotation.concatenate([R_est[:-50], Rotation.from_rotvec(np.tile([0, 0, np.pi - 1e-9], (50, 1))) * R_true[-50:]])
    est = Estimate(estimator="x", frame="eci", t_ns=t, q_ref_body_wxyz=frames.rotation_to_quat_wxyz(R_est),
                   gyro_bias_body_rad_s=np.zeros((n, 3)), cov_att_rad2=np.tile(np.eye(3), (n, 1, 1)),
                   cov_bias_rad2_s2=np.tile(np.eye(3), (n, 1, 1)))
    truth = Truth(frame="eci", attitude_t_ns=tt, q_ref_body_wxyz=q_true)
    err, inside = attitude_error_ref_rad(est, truth)
    expected = (R_est * R_true.inv()).as_rotvec()
    np.testing.assert_array_equal(inside, (t >= tt[0]) & (t <= tt[-1]))
    near_pi = np.linalg.norm(expected, axis=1) > np.pi - 1e-6     # +-axis at pi: the same rotation either way
    np.testing.assert_allclose(err[~near_pi], expected[~near_pi], rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(err[near_pi], axis=1), np.linalg.norm(expected[near_pi], axis=1),
                               rtol=0, atol=1e-12)
    at_truth = Estimate(estimator="x", frame="eci", t_ns=tt, q_ref_body_wxyz=q_true,
                        gyro_bias_body_rad_s=np.zeros((len(tt), 3)), cov_att_rad2=np.tile(np.eye(3), (len(tt), 1, 1)),
                        cov_bias_rad2_s2=np.tile(np.eye(3), (len(tt), 1, 1)))
    np.testing.assert_allclose(attitude_error_ref_rad(at_truth, truth)[0], 0.0, atol=1e-15)  # round-off of q q^-1


def test_quaternion_log_at_a_half_turn_and_at_the_identity():
    """The two ends of Log: a rotation by exactly pi (w = 0: no division warning, |v| = pi) and the
    identity (v = 0 exactly), against scipy."""
    from fusion.metrics import quat_log_wxyz
    q = np.array([[0.0, 0.0, 0.0, 1.0], [1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.6, 0.8, 0.0]])
    v = quat_log_wxyz(q)
    np.testing.assert_allclose(np.linalg.norm(v, axis=1), [np.pi, 0.0, 0.0, np.pi], rtol=0, atol=1e-15)
    np.testing.assert_allclose(v, Rotation.from_quat(q[:, [1, 2, 3, 0]]).as_rotvec(), rtol=0, atol=1e-15)


def test_effective_samples_of_white_and_correlated_series():
    # white noise: every value counts (Sokal's window estimate scatters by ~sqrt(2 M / n): a few %); an AR(1)
    # series with coefficient a has tau = (1 + a) / (1 - a) = 19 for a = 0.9: n / 19 values' worth. The NEES
    # band of a run (accuracy's nees_band95) is the chi-square band of that many values
    from fusion.metrics import chi2_band_of_mean, effective_samples
    rng = np.random.default_rng(3)
    n = 20000
    assert 0.85 * n < effective_samples(rng.standard_normal(n)) <= 1.15 * n
    e = rng.standard_normal(n)
    x = np.empty(n)
    x[0] = e[0]
    for i in range(1, n):
        x[i] = 0.9 * x[i - 1] + e[i]
    assert n / 19.0 * 0.75 < effective_samples(x) < n / 19.0 * 1.25
    lo, hi = chi2_band_of_mean(3, n / 19.0)
    assert lo < 3.0 < hi and hi - lo < 0.3                  # ~1050 values: 3 +- 0.15


def test_effective_samples_autocorrelation_is_the_linear_one(monkeypatch):
    # the FFT is zero-padded to a power of two (a size pocketfft does directly: 2n = 720,000 fell back to
    # Bluestein's algorithm, ~110 MiB of work buffers, the hour's peak RSS): the autocorrelation is still the
    # linear one, np.correlate's, to round-off, for a length whose 2n is not a power of two
    from fusion import metrics
    rng = np.random.default_rng(5)
    n = 2999
    x = np.convolve(rng.standard_normal(n + 30), np.ones(30) / 30, mode="valid")[:n]
    seen = {}
    real_irfft = np.fft.irfft

    def spy(f, size=None):
        out = real_irfft(f, size)
        seen["acf"] = out[:n] / out[0]
        return out
    monkeypatch.setattr(metrics.np.fft, "irfft", spy)
    metrics.effective_samples(x)
    y = x - x.mean()
    direct = np.correlate(y, y, mode="full")[n - 1:]
    np.testing.assert_allclose(seen["acf"], direct / direct[0], atol=1e-12)


def test_chi2_band_is_scipy_stats_without_importing_it():
    # scipy.special's chdtri gives scipy.stats.chi2.ppf's numbers; scipy.stats' import cost 0.5 s of every run
    import subprocess
    import sys

    import pytest
    from scipy.stats import chi2

    from fusion.metrics import chi2_band_of_mean
    for dof, n in ((3, 81.3), (3, 2.0), (2, 1e5)):
        lo, hi = chi2_band_of_mean(dof, n)
        assert lo == pytest.approx(chi2.ppf(0.025, dof * n) / n, rel=1e-12)
        assert hi == pytest.approx(chi2.ppf(0.975, dof * n) / n, rel=1e-12)
    code = ("import sys; from fusion.metrics import chi2_band_of_mean; chi2_band_of_mean(3, 50.0); "
            "print('scipy.stats' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"
