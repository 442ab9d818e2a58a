"""What a gap in a sensor's stamps is, defined once for the reader's notes (``logs.checks``, ``logs.stream``),
``fusion info`` (``logs.info``), the noise characterisation (``fusion.characterize``) and the estimators
(``fusion.estimators.graph.gyro_gap_threshold_s``, with the run's ``EstimatorConfig.gap_s``).

A gap is a step between consecutive stamps longer than both ``min_gap_s`` (default ``MIN_GAP_S`` = 0.5 s)
and ``GAP_PERIODS`` = 10 median sample periods. Why both: at 100 Hz a 0.5 s hole is 50 lost samples,
far beyond jitter and an occasional dropped sample (a phone drops ~0.2 %, a UART line now and then;
those are counted elsewhere, as drops, and the estimators integrate across them), and the gyro rate
over it is unknown, so nothing is integrated across a gap; at 10 Hz and below 10 periods (1 s) keeps a
sensor's own slow rate from counting as gaps. numpy only: any layer may import it.
"""
from __future__ import annotations

import numpy as np

MIN_GAP_S = 0.5            # a gap is longer than this ...
GAP_PERIODS = 10.0         # ... and than this many median sample periods


def gap_threshold_s(period_s: float, min_gap_s: float = MIN_GAP_S) -> float:
    """The longest step (s) between consecutive stamps that is not a gap, at a median period ``period_s``."""
    return max(float(min_gap_s), GAP_PERIODS * float(period_s))


def gap_steps(dt_ns: np.ndarray, period_ns: float, min_gap_s: float = MIN_GAP_S) -> np.ndarray:
    """Indices i of the steps dt_ns[i] (int64 ns, stamp i to i + 1) that are gaps at a median period
    ``period_ns``."""
    return np.nonzero(np.asarray(dt_ns) > gap_threshold_s(float(period_ns) * 1e-9, min_gap_s) * 1e9)[0]
