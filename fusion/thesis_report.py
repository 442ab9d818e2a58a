"""The table and the figures of ``fusion thesis`` from ``run_thesis``'s numbers and series."""
from __future__ import annotations

import math
import textwrap
from pathlib import Path

import numpy as np

from fusion.thesis_experiments import (GYRO_PROFILE, GYRO_RATE_HZ, MAG_PROFILE, STATIC_ESTIMATORS,
                                       THESIS_COMPENSATED_DRIFT_DEG_H, THESIS_TURN_STD_DEG, TURN_METHODS,
                                       ThesisResult)
from fusion.units import RAD2DEG, S_PER_H


# ----------------------------------------------------------------------------- the table

def _f3(v, fmt="{:+.4f}") -> str:
    return "[" + ", ".join("inf" if x is None or not math.isfinite(x) else fmt.format(x) for x in v) + "]"


def _p_text(p: float) -> str:
    return f"p = {p:.2g}" if p >= 1e-3 else f"p = {p:.1e}"


def _chance_text(p: float) -> str:
    """How an efficient estimator's chance of doing this well reads."""
    return "chance does not explain it" if p < 0.01 else "within chance of an efficient estimator"


def thesis_rows(num: dict) -> list[tuple[str, str, str, str, str, str]]:
    """(quantity, thesis, this tool, bound, flag, note) rows of the one table."""
    rows = []
    r90 = num["static_90s"]
    rows.append(("90 s static: mean x,y,z [deg/s]", "figs 5.29-5.31", _f3(r90["mean_deg_s"]), "-", "",
                 "simulated mpu6050 gyro, the first 90 s of the static record"))
    rows.append(("90 s static: std x,y,z [deg/s]", "figs 5.29-5.31", _f3(r90["std_deg_s"], "{:.4f}"), "-", "",
                 "per sample, after the 5 Hz low-pass and the 1/131 deg/s quantisation"))
    sd = num["static_drift"]
    rows.append((f"static drift over {sd['duration_s'] / S_PER_H:.2g} h x,y,z [deg/h]", _f3(sd["thesis_deg_h"]),
                 _f3(sd["drift_deg_h"]), f"+-{sd['measurement_precision_deg_h']:.2f}", "CIRCULAR",
                 "configured from the thesis, not an independent reproduction: the mpu6050 profile's mean "
                 "turn-on bias IS the thesis's measured drift (+ a seeded 3 deg/h spread); the bound is the "
                 "precision N/sqrt(T) of a drift measured over the record, so the thesis's 4th decimal is noise"))
    bb = num["bias_bound"]
    claim = num["compensated_drift_claim"]
    for name in STATIC_ESTIMATORS:
        d = num["compensated_drift"][name]
        val = _f3(d["residual_drift_deg_h"], "{:+.3f}") + " sig " + _f3(d["reported_sigma_deg_h"], "{:.2f}")
        first = name == STATIC_ESTIMATORS[0]
        flag, note = "", ""
        if first:
            p = claim["p_efficient_all_axes_simple"]
            if claim["below_bound"]:
                flag = f"THESIS BELOW BOUND ({claim['ratio_bound_to_claim']:.0f}x)"
            note = (f"residual drift = record mean of (true - estimated bias); bound = the sensors' CRLB "
                    f"(gravity + field), N/sqrt(T) = {claim['bound_deg_h']:.2f} deg/h for {bb['T_s']:.0f} s "
                    f"({claim['bound_1h_deg_h']:.2f} for 1 h). The thesis's +-{claim['thesis_deg_h']:g} deg/h is "
                    f"{claim['ratio_bound_to_claim']:.0f}x below it: an efficient estimator comes that close on "
                    f"all 3 axes with {_p_text(p)}; {_chance_text(p)}. ")
        note += (f"{name}: gravity + field measured, all axes observable" if d["uses_gravity"] else
                 f"{name} measures no gravity: its bias along the field is unobservable (own sigma there "
                 f"{d['along_field_reported_sigma_deg_h']:.0f} deg/h)")
        rows.append((f"drift after compensation, {name} [deg/h]",
                     f"+-{claim['thesis_deg_h']:g}" if first else '"', val,
                     _f3(d["bound_deg_h"], "{:.2f}"), flag, note))
    for name in STATIC_ESTIMATORS:
        d = num["compensated_drift"][name]
        if d["uses_gravity"]:
            continue
        rows.append((f"  {name}: across the field, |2 comps| [deg/h]", "-",
                     f"{d['across_field_norm_deg_h']:.3f} sig {d['across_field_reported_sigma_deg_h']:.2f}",
                     f"{bb['exact_field_only_across_field_deg_h']:.2f}/comp", "",
                     f"the part a field-only estimator observes; chi2(2) = {d['across_field_chi2_2dof']:.2f}"))
    tr = num["turn"]
    b = tr["bound"]
    g = tr["methods"]["gyro-alone"]["trapezoid_delay_removed"]
    ratio = THESIS_TURN_STD_DEG["gyro alone"] / b["gyro_alone_expected_std_deg"]
    rows.append(("turn heading-error std: gyro alone [deg]", f"{THESIS_TURN_STD_DEG['gyro alone']:.4f}",
                 f"{g['std_deg']:.4f} (rms {g['rms_deg']:.4f})",
                 f"exp. {b['gyro_alone_expected_std_deg']:.4f}", f"thesis {ratio:.0f}x expected",
                 "raw gyro (bias included) integrated from the true start; 'exp.' is the expected std for this "
                 "sensor's bias and noise over the record (not a bound); the thesis's gyro-alone error is far "
                 "beyond what they explain; even a naive zero-order hold on the raw stamps (the low-pass lag "
                 f"left in) gives only {tr['methods']['gyro-alone']['zoh_raw_stamps']['std_deg']:.4f} deg"))
    for name in TURN_METHODS:
        m = tr["methods"][name]
        val = f"{m['default']['std_deg']:.4f} (start-hold {m['start_hold']['std_deg']:.4f})"
        kalman = name == "thesis-kf"
        th = THESIS_TURN_STD_DEG["kalman" if kalman else "fusion"]
        flag, note = "", ""
        if name == "isam2":
            p = b["p_efficient_thesis_fusion"]
            if b["thesis_fusion_below_std_bound"]:
                flag = (f"THESIS BELOW BOUND ({_p_text(p)})" if p < 0.01 else
                        f"thesis below bound, within chance ({_p_text(p)})")
            note = (f"bound = CRLB of the record std of the heading (tilt known, {b['heading_sigma_per_sample_deg']:.2f} "
                    f"deg per compass sample, gyro random walk, unknown bias): {b['std_bound_deg']:.4f} deg "
                    f"(rms {b['rms_bound_deg']:.4f}; with the bias known {b['std_bound_bias_known_deg']:.4f}). The "
                    f"thesis's {th:g} deg is {'below' if b['thesis_fusion_below_std_bound'] else 'above'} it; an "
                    f"efficient estimator's record std is that small with {_p_text(p)}: {_chance_text(p)}. ")
        if name == "isam2-heading":
            note += "isam2 with the thesis's tilt-compensated compass (mag_model='heading')"
        elif kalman:
            note += "the thesis's per-axis KF; its thesis number is the 'Kalman' one"
        elif m["default"]["uses_gravity"]:
            note += f"{name}: 3-D field + gravity factor"
        else:
            note += f"{name}: no tilt measurement after alignment, so the tilt-known bound is not its own"
        rows.append((f"turn heading-error std: {'Kalman' if kalman else 'fusion'}, {name} [deg]", f"{th:.4f}", val,
                     f"{b['std_bound_deg']:.4f}", flag, note))
    return rows


def format_table(num: dict) -> str:
    """The one table, its flags, and the notes numbered below it."""
    rows = thesis_rows(num)
    head = ("quantity", "thesis", "this tool", "bound", "flag")
    notes = []
    body = []
    for r in rows:
        ref = ""
        if r[5]:
            notes.append(r[5])
            ref = f"[{len(notes)}]"
        body.append((r[0], r[1], r[2], r[3], (r[4] + " " + ref).strip()))
    w = [max(len(r[i]) for r in body + [head]) for i in range(4)]
    title = (f"fusion thesis: the thesis's experiments on simulated {GYRO_PROFILE} + {MAG_PROFILE} at "
             f"{GYRO_RATE_HZ:g} Hz (seed {num['seed']})")
    lines = [title, "-" * len(title)]
    if num["quick"]:
        lines.append(f"QUICK RUN: the one-hour static record is shortened to {num['static_record_s']:.0f} s; "
                     f"its bounds are for that length (1 h: {num['bias_bound']['simple_1h_deg_h']:.2f} deg/h)")
    fmt = "  ".join(f"{{:<{x}}}" for x in w) + "  {}"
    lines.append(fmt.format(*head))
    lines += [fmt.format(*r) for r in body]
    lines.append("")
    for i, n in enumerate(notes, 1):
        lines += textwrap.wrap(f"[{i}] {n}", width=110, subsequent_indent="    ")
    lines.append("start-hold: the estimators rerun holding each gyro sample over the interval after its stamp "
                 "(lags the sampled rate by 25 ms at 20 Hz); the tool's default holds it around its stamp")
    return "\n".join(lines)


# ----------------------------------------------------------------------------- figures

def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def write_figures(res: ThesisResult, out_dir) -> list[Path]:
    """static_90s.png, drift_per_axis.png, turn_heading_error.png into ``out_dir`` (created)."""
    plt = _plt()
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    num, s = res.numbers, res.series
    paths = []

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 7))
    r90 = num["static_90s"]
    for i, ax in enumerate(axes):
        ax.plot(s["static_t_s"], s["static_w_deg_s"][:, i], lw=0.6, label=f"gyro {'xyz'[i]}")
        ax.axhline(r90["mean_deg_s"][i], color="k", lw=1.0,
                   label=f"mean {r90['mean_deg_s'][i]:+.4f} deg/s, std {r90['std_deg_s'][i]:.4f}")
        ax.set_ylabel(f"rate {'xyz'[i]} [deg/s]")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time since start [s]")
    fig.suptitle(f"Static record, {r90['duration_s']:.0f} s: simulated {GYRO_PROFILE} at {GYRO_RATE_HZ:g} Hz "
                 "(thesis figs 5.29-5.31)")
    fig.tight_layout()
    p = out / "static_90s.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(12, 5))
    x = np.arange(3)
    sd = num["static_drift"]
    a1.bar(x - 0.2, sd["thesis_deg_h"], 0.4, label="thesis (measured)")
    a1.bar(x + 0.2, sd["drift_deg_h"], 0.4, yerr=sd["measurement_precision_deg_h"],
           label="this tool (simulated; profile configured from the thesis)")
    a1.set_xticks(x, ["x", "y", "z"])
    a1.set_xlabel("gyro axis")
    a1.set_ylabel("accumulated drift [deg/h]")
    a1.set_title(f"Static drift over {sd['duration_s'] / S_PER_H:.2g} h")
    a1.grid(alpha=0.3, axis="y")
    a1.legend(fontsize=7)
    width = 0.8 / len(STATIC_ESTIMATORS)
    for j, name in enumerate(STATIC_ESTIMATORS):
        d = num["compensated_drift"][name]
        a2.bar(x - 0.4 + width * (j + 0.5), d["residual_drift_deg_h"], width,
               yerr=d["reported_sigma_deg_h"], capsize=2, label=f"{name} (±own σ)")
    bnd = num["bias_bound"]["simple_deg_h"]
    a2.axhspan(-bnd, bnd, color="grey", alpha=0.25, zorder=0, label=f"CRLB ±N/√T = {bnd:.2f} deg/h")
    c = THESIS_COMPENSATED_DRIFT_DEG_H
    a2.axhspan(-c, c, color="red", alpha=0.35, zorder=0, label=f"thesis claim ±{c:g} deg/h")
    a2.set_yscale("symlog", linthresh=0.01)
    a2.set_xticks(x, ["x", "y", "z"])
    a2.set_xlabel("gyro axis")
    a2.set_ylabel("residual drift, true - estimated bias [deg/h]")
    a2.set_title("Drift after compensation (record mean)")
    a2.grid(alpha=0.3, axis="y")
    a2.legend(fontsize=7)
    fig.tight_layout()
    p = out / "drift_per_axis.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)

    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(10, 8))
    t0 = s["turn_t0_ns"]
    tb = (s["bound_t_ns"] - t0) * 1e-9
    sig = s["bound_sigma_rad"] * RAD2DEG
    for ax, vname in zip(axes, ("start_hold", "default")):
        tg, eg = s["gyro-alone"]
        ax.plot((tg - t0) * 1e-9, eg * RAD2DEG, "k", lw=1.0, label="gyro alone (true start)")
        for name in TURN_METHODS:
            te, ee = s[f"{name}/{vname}"]
            ax.plot((te - t0) * 1e-9, ee * RAD2DEG, lw=0.9, label=name)
        ax.fill_between(tb, -sig, sig, color="grey", alpha=0.3, label="CRLB ±1σ (tilt known, bias unknown)")
        ax.set_ylabel("heading error [deg]")
        ax.set_title(f"estimators with {'the tool defaults (midpoint hold)' if vname == 'default' else 'a start-of-interval hold (25 ms late)'}",
                     fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, ncol=3, loc="upper left")
    axes[-1].set_xlabel("time since start [s]")
    fig.suptitle("Heading error over the ~60 deg turn (lab-turn, 20 Hz)")
    fig.tight_layout()
    p = out / "turn_heading_error.png"
    fig.savefig(p, dpi=110)
    plt.close(fig)
    paths.append(p)
    return paths
