"""Physical and geodetic constants, each defined once (H2: SI inside, the unit in every name).

Unit conversions (``DEG2RAD``, ``NT_PER_T``, ...) are ``fusion.units``; this module holds the numbers
of the Earth and of gravity that the simulator, the estimators, the factors and the importers share.
It imports nothing of the package, so any layer may import it.
"""
import math

G0_M_S2 = 9.80665                          # standard gravity (CGPM 1901): the "g" unit of accelerometers

# WGS-84 (NIMA TR8350.2, 3rd ed., tables 3.1 and 3.3)
WGS84_A_M = 6378137.0                      # semi-major axis
WGS84_F = 1.0 / 298.257223563              # flattening
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)       # first eccentricity squared (6.69437999014e-3)
WGS84_B_M = WGS84_A_M * (1.0 - WGS84_F)    # semi-minor axis
MU_EARTH_M3_S2 = 3.986004418e14            # GM, with the atmosphere
OMEGA_EARTH_RAD_S = 7.292115e-5            # Earth rotation rate (15.04 deg/h)

# WGS-84 normal gravity (TR8350.2 eq. 4-1 and 4-3)
GAMMA_EQUATOR_M_S2 = 9.7803253359          # normal gravity on the equator
_SOMIGLIANA_K = 0.00193185265241
_WGS84_M = 0.00344978650684                # omega^2 a^2 b / GM


def normal_gravity_m_s2(lat_deg: float, alt_m: float) -> float:
    """WGS-84 normal gravity magnitude (Somigliana, with the 2nd-order height correction), m/s^2.

    Mexico City (19.43 N, 2240 m): 9.7794 m/s^2.
    """
    s2 = math.sin(math.radians(lat_deg)) ** 2
    gamma = GAMMA_EQUATOR_M_S2 * (1.0 + _SOMIGLIANA_K * s2) / math.sqrt(1.0 - WGS84_E2 * s2)
    h = alt_m / WGS84_A_M
    return gamma * (1.0 - 2.0 * h * (1.0 + WGS84_F + _WGS84_M - 2.0 * WGS84_F * s2) + 3.0 * h * h)

# Rest: VQF's thresholds (Laidig & Seel 2023: restThGyr 2 deg/s, restThAcc 0.5 m/s^2), shared by the
# gravity factors' rest windows (factors/gravity.py), the rest factor's accelerometer check
# (factors/rest.py), the setup's rest check (fusion.estimators.setup) and the noise-from-the-log
# calibration (fusion.calibrate).
REST_RATE_RAD_S = math.radians(2.0)        # mean (bias-corrected) rate below this
REST_SPREAD_M_S2 = 0.5                     # and the specific force's spread below this

# The graph's gravity model on the ground (factors/gravity.py: the window's velocity change, a carried
# sensor's velocity as a Gauss-Markov process); fusion.estimators.setup prints them as model numbers.
ACCEL_SIGMA_M_S2 = 0.05             # a window mean's error beyond the motion: that residual bias
SPEED_SIGMA_M_S = 2.0               # per axis: a brisk walk (1.5 m/s) plus a hand's swing; Huber beyond
REST_SPEED_SIGMA_M_S = 0.02         # still windows: a hand-held or table-top sensor's residual drift speed
SPEED_HUBER_K = 2.5                 # the velocity bound / process is quadratic within 2.5 sigma, linear beyond
SPEED_CORRELATION_S = 3.0           # a carried sensor's velocity: a walker's turns (legs of 5-15 s indoors: one
                                    # axis of the velocity falls to 1/e in a few s) and the hand's reversals (~1 s)
