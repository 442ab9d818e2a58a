"""fusion.sensors: the gyro low-pass's DC group delay in closed form against scipy.signal's own."""
from __future__ import annotations

import math

import pytest

from fusion.sensors import GYRO_PROFILES, butterworth_dc_delay_s, dc_group_delay_s, lowpass_delay_s, lowpass_design


@pytest.mark.parametrize("order", [1, 2, 3, 4])
@pytest.mark.parametrize("cutoff_hz,rate_hz", [(5.0, 100.0), (20.0, 100.0), (40.0, 100.0), (74.6, 400.0),
                                               (0.5, 10.0)])
def test_closed_form_delay_is_scipys_numerical_group_delay(order, cutoff_hz, rate_hz):
    """The delay the estimators remove (closed form, no scipy.signal import) against scipy's butter +
    group_delay, which the simulator's filter is: equal to 1e-12 relative (scipy's polynomial evaluation
    rounds at ~1e-15 at these orders), so the stamps moved back by it round to the same nanosecond."""
    exact = butterworth_dc_delay_s(cutoff_hz, order, rate_hz)
    scipy_s = dc_group_delay_s(*lowpass_design(cutoff_hz, order, rate_hz), rate_hz)
    assert exact == pytest.approx(scipy_s, rel=1e-12, abs=0)
    assert round(exact * 1e9) == round(scipy_s * 1e9)


def test_closed_form_delay_known_values():
    """2nd order: sqrt(2) / (2 f_s tan(pi f_c / f_s)), which tends to the analog sqrt(2) / (2 pi f_c) as
    f_c / f_s -> 0; 1st order: 1 / (2 f_s tan(pi f_c / f_s))."""
    assert butterworth_dc_delay_s(5.0, 2, 100.0) == pytest.approx(math.sqrt(2) / (200.0 * math.tan(math.pi / 20)),
                                                                   rel=1e-15)
    assert butterworth_dc_delay_s(5.0, 2, 1e6) == pytest.approx(math.sqrt(2) / (2 * math.pi * 5.0), rel=1e-9)
    assert butterworth_dc_delay_s(5.0, 1, 100.0) == pytest.approx(1.0 / (200.0 * math.tan(math.pi / 20)), rel=1e-15)
    mpu = GYRO_PROFILES["mpu6050"]
    assert lowpass_delay_s(mpu, 100.0) == pytest.approx(0.0446, abs=1e-4)           # 45 ms (module docstring)
    assert lowpass_delay_s(GYRO_PROFILES["ideal"], 100.0) == 0.0                    # no low-pass
