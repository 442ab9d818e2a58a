"""The gyro bias random walk of a gyro the log does not name, from the data: the MEKF's innovation likelihood.

A log that names no gyro got a consumer MEMS gyro's rate random walk (2e-5 rad/s^2/sqrt(Hz)). On a
tactical-grade gyro (``fog-tactical``, 5e-9) that lets the bias wander 4000x too fast: measured on a simulated
orbit hour (seed 1) isam2 gave 0.040 deg RMS against 0.0047 deg with the profile (8.4x), the bias sigma
16-20 deg/h against 0.1-0.7.

The random walk is a hyper-parameter of the filter's model, and the prediction-error decomposition gives its
likelihood: the MEKF (``fusion.estimators.mekf``) accumulates J = sum(y^T S^-1 y + log det S) over its
magnetometer innovations, which is -2 log p(data | model) up to a constant. It is run on the log for each
candidate of a grid (decades 1e-9 .. 1e-3, then the half decades beside the best) with the same start, and
the candidate with the smallest J is taken (maximum likelihood; ``note`` gives the grid, how many nats the
neighbours lose and the candidates within 1.92 nats of the best: a ~95 % likelihood interval, which reaches
the grid's floor when the log cannot tell a small walk from none).

Model errors the filter lacks are taken for a faster walk, the safe side (a wider bias sigma): measured on
5-20 min orbits of an ``mpu6050`` in logs that name no gyro (its 45 ms low-pass delay unknown) the choice was
1e-5 - 3e-4 on 4 of 5 seeds (true 1e-6), and 1e-6 on the hour; scoring only the epochs after the first
quarter did not change that (tried), so the whole log is scored.

Only where the MEKF's model is the graph's: without gravity (orbit, or a ground log without an
accelerometer) and without the graph's gyro calibration state (scale, cross-axis, time offset: the MEKF has
none, and would take their effect for a faster walk), where both are the gyro and the field with the same
noises. On the ground the graph's gravity model (velocity states, factors/gravity.py) is not the MEKF's (one
direction per epoch), so the filter's likelihood would judge another model; there the default stays
(printed as such). A turn-on
prior as wide as an unknown gyro's used to send the MEKF into a wrong basin at small random walks (its
bank's start, fusion.estimators.mekf "Start without truth"); the attitude-free start each candidate shares
is what makes the comparison sound.
"""
from __future__ import annotations

import math

DECADES = tuple(10.0 ** e for e in range(-9, -2))      # 1e-9 .. 1e-3 rad/s^2/sqrt(Hz)
HALF = math.sqrt(10.0)
INTERVAL_NATS = 1.92     # a one-parameter likelihood ratio interval of ~95 % (chi-square(1) 3.84 / 2)
# the candidates run over at most the log's first 3 h: ~9 filter runs of 0.3 s per hour of 100 Hz gyro, so a
# day-long log would spend a minute here; two orbits already tell a MEMS walk from a tactical one by tens of nats
MAX_SPAN_S = 3 * 3600.0


def likelihood_bias_rw(meas, config) -> tuple[float, dict]:
    """(random walk rad/s^2/sqrt(Hz), note) maximising the MEKF's innovation likelihood on ``meas``."""
    from fusion.errors import EstimationError
    from fusion.estimators.bias_init import free_bias_start
    from fusion.estimators.mekf import run_mekf
    from fusion.estimators.problem import build_problem
    span_s = (int(meas.gyro_t_ns[-1]) - int(meas.gyro_t_ns[0])) * 1e-9 if len(meas.gyro_t_ns) else 0.0
    if span_s > MAX_SPAN_S:
        meas = meas.first(MAX_SPAN_S)
    prob = build_problem(meas, config)
    start = free_bias_start(prob, config)         # no gravity here (the caller's condition)
    span = min(span_s, MAX_SPAN_S)
    nll: dict[float, float] = {}

    def score(rw: float) -> float:
        if rw not in nll:
            try:
                est = run_mekf(prob, meas, config.replace(gyro_bias_rw_rad_s2_sqrt_hz=rw), start=start)
                nll[rw] = float(est.diagnostics["nll"])
            except EstimationError:       # a candidate the filter cannot run with is the least likely
                nll[rw] = math.inf
        return nll[rw]

    best = min(DECADES, key=score)
    for rw in (best / HALF, best * HALF):
        if DECADES[0] <= rw <= DECADES[-1]:
            score(rw)
    grid = sorted(nll)
    best = min(grid, key=lambda r: nll[r])
    i = grid.index(best)
    # J is twice the negative log-likelihood: a neighbour's loss in nats is half its J difference
    lose = [0.5 * (nll[grid[j]] - nll[best]) for j in (i - 1, i + 1) if 0 <= j < len(grid)]
    rel = [0.5 * (nll[r] - nll[best]) for r in grid]
    inside = [r for r, d in zip(grid, rel) if d <= INTERVAL_NATS]
    note = {"candidates": len(grid), "grid_rad_s2_sqrt_hz": grid, "nll_rel_nats": rel,
            "neighbour_loss_nats": min(lose) if lose else None, "interval_rad_s2_sqrt_hz": [min(inside), max(inside)],
            "start": start[2].get("method"), "span_s": span}
    return best, note
