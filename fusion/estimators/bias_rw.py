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

With gravity (a ground log with an accelerometer) the graph's own evidence decides instead
(``evidence_bias_rw``): the MEKF's one up-direction per epoch is not the graph's velocity model, and on a walking
phone its likelihood rose to the grid's top (1e-3) where the graph's evidence is flat. The Laplace approximation
of the batch graph at its optimum x* for each candidate sigma_u::

    log p(z | sigma_u) ~ -E(x*) - log det R(x*) - sum_k 3 log(sigma_u sqrt(dt_k)) + const

(E: GTSAM's error, half the whitened squares; R: the square-root information, so log det R = 1/2 log det of the
information; the last sum is the bias chain's normalisation, the only other term that moves with sigma_u). The
default is kept when it lies inside the ~95 % interval (the data do not say otherwise); otherwise the best
candidate is taken. Measured: BROAD 02 / 05 (a lab IMU, optical truth) peak at 1e-4, 15-20 nats above 3e-5 and
the 2e-5 default; the two phone trials and simulated handheld walks (true 5e-6 and 1e-6) are flat to 1-2 nats
below 3e-4, so they keep the default.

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

import numpy as np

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


# the graph's evidence (ground logs with gravity): decades 1e-6 .. 1e-3 (below, the walk is too slow for any log
# of minutes to tell from none), then the half decades beside the best; over at most the log's first 30 min.
# Each candidate is one Gauss-Newton step from the previous optimum (the chain's change is linear in the bias
# states; a second step moved the evidence by < 0.3 nats on BROAD): ~0.25 s a candidate on BROAD's 3 min at 286 Hz
EVIDENCE_DECADES = tuple(10.0 ** e for e in range(-6, -2))
EVIDENCE_MAX_SPAN_S = 1800.0


def evidence_bias_rw(meas, config) -> tuple[float, dict]:
    """(random walk rad/s^2/sqrt(Hz), note): the candidate of largest graph evidence (module docstring), or
    ``config``'s own random walk when that lies inside the ~95 % interval (``note['kept_default']``).

    The graph is built twice about the default's solution (its bias point), then only the bias chain's
    between factors change from candidate to candidate, each solved by one Gauss-Newton step from the previous
    optimum."""
    import gtsam

    from factors import B
    from factors.bias_random_walk import bias_between_factor
    from fusion.estimators.alignment import align
    from fusion.estimators.batch import build_graph
    from fusion.estimators.problem import build_problem
    span_s = (int(meas.gyro_t_ns[-1]) - int(meas.gyro_t_ns[0])) * 1e-9 if len(meas.gyro_t_ns) else 0.0
    if span_s > EVIDENCE_MAX_SPAN_S:
        meas = meas.first(EVIDENCE_MAX_SPAN_S)
    prob = build_problem(meas, config)
    al = align(prob, meas, config)
    dts = np.diff(prob.kf_t_ns) * 1e-9
    K = prob.n_keyframes
    params = gtsam.LevenbergMarquardtParams()
    gn = gtsam.GaussNewtonParams()
    gn.setMaxIterations(1)
    graph, values = build_graph(prob, config, al, None, None)
    res = gtsam.LevenbergMarquardtOptimizer(graph, values, params).optimize()
    bias_hat = np.array([res.atVector(B(k)) for k in range(K)])
    graph, _ = build_graph(prob, config, al, bias_hat, res)
    b_keys = {B(k) for k in range(K)}
    base, chain = gtsam.NonlinearFactorGraph(), []
    for i in range(graph.size()):
        f = graph.at(i)
        if f is None:
            continue
        keys = list(f.keys())
        if isinstance(f, gtsam.BetweenFactorVector) and len(keys) == 2 and set(keys) <= b_keys:
            chain.append((keys[0], keys[1], int(gtsam.Symbol(keys[0]).index())))
        else:
            base.add(f)
    state = {"res": res}
    log_ev: dict[float, float] = {}

    def score(rw: float) -> float:
        if rw not in log_ev:
            g = gtsam.NonlinearFactorGraph(base)
            for ki, kj, k in chain:
                g.add(bias_between_factor(ki, kj, rw, float(dts[k])))
            opt = gtsam.GaussNewtonOptimizer(g, state["res"], gn)
            r = opt.optimize()
            state["res"] = r
            logdet_r = g.linearize(r).eliminateMultifrontal().logDeterminant()
            log_ev[rw] = float(-g.error(r) - logdet_r - 3.0 * sum(math.log(rw * math.sqrt(dts[k])) for *_, k in chain))
        return log_ev[rw]

    best = max(EVIDENCE_DECADES, key=score)
    for rw in (best / HALF, best * HALF):
        if EVIDENCE_DECADES[0] <= rw <= EVIDENCE_DECADES[-1]:
            score(rw)
    grid = sorted(log_ev)
    best = max(grid, key=lambda r: log_ev[r])
    rel = [log_ev[best] - log_ev[r] for r in grid]                   # nats below the best
    inside = [r for r, d in zip(grid, rel) if d <= INTERVAL_NATS]
    lo, hi = min(inside), max(inside)
    default = float(config.gyro_bias_rw_rad_s2_sqrt_hz)
    kept = lo <= default <= hi
    note = {"candidates": len(grid), "grid_rad_s2_sqrt_hz": grid, "log_evidence_rel_nats": rel,
            "interval_rad_s2_sqrt_hz": [lo, hi], "kept_default": kept, "span_s": min(span_s, EVIDENCE_MAX_SPAN_S)}
    return (default if kept else best), note
