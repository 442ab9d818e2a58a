"""Static-log characterisation: the Allan deviation -> the noise model the estimator uses, and the
thesis's drift figures.

``characterize(meas, channel='gyro' | 'mag', plot_path=None) -> dict`` works on a log recorded at
rest, axis by axis (IEEE Std 952-1997 Annex C; El-Sheimy, Hou & Niu, IEEE TIM 57(1) 2008):

* mean (the gyro bias, rad/s and deg/h; the magnetometer's static field, T) and the per-sample std
  after removing the mean;
* gyro only, the thesis's drift: the rate integrated at rest over the whole record (trapezoid on the
  real sample times), ``drift_angle_deg``, and that angle per hour of record, ``drift_deg_h``. For a
  one-hour record the two are the same number, which is how the thesis reports it (-33.8510,
  -32.0197, +30.7415 deg/h). It equals the mean rate up to the end samples' half weights;
* the overlapping Allan deviation and its three read-offs, white noise N, bias instability B and
  random walk K, each with a confidence interval: ``fusion.allan`` (the method and its limits).

The result is a dict of per-axis lists, SI units in the key names; ``plot_allan`` draws it and
``format_characterization`` prints it.
"""
from __future__ import annotations

import math

import numpy as np

from fusion.allan import (BI_FACTOR, CI_LEVEL, TAU_RW_READ_S, TAU_WHITE_READ_S, allan_deviation, read_curve)
from fusion.errors import ConfigError
from fusion.gaps import gap_steps
from fusion.types import Measurements
from fusion.units import DEG_H_PER_RAD_S, NT_PER_T, RAD2DEG, S_PER_H

CHANNELS = ("gyro", "mag")
AXES = ("x", "y", "z")
MIN_SAMPLES = 100

# names and units per channel (H2): what the result's keys end with, and the plot's display unit
_NAMES = {
    "gyro": dict(unit="rad_s", density="rad_s_sqrt_hz", walk="rad_s2_sqrt_hz", mean="bias",
                 white="noise_density", rw="rate_random_walk", plot_unit="deg/h",
                 plot_scale=DEG_H_PER_RAD_S, white_unit="deg/\u221ah", white_scale=RAD2DEG * 60.0,
                 rw_unit="deg/h/\u221ah", rw_scale=DEG_H_PER_RAD_S * 60.0),
    "mag": dict(unit="T", density="T_sqrt_hz", walk="T_s_sqrt_hz", mean="mean",
                white="noise_density", rw="random_walk", plot_unit="nT",
                plot_scale=NT_PER_T, white_unit="nT/\u221aHz", white_scale=NT_PER_T,
                rw_unit="nT/\u221as", rw_scale=NT_PER_T),
}



# ----------------------------------------------------------------------------- the entry point

def _samples(meas: Measurements, channel: str) -> tuple[np.ndarray, np.ndarray]:
    if channel == "gyro":
        return meas.gyro_t_ns, meas.omega_body_rad_s
    return meas.mag_t_ns, meas.b_body_T


def characterize(meas: Measurements, *, channel: str = "gyro", plot_path=None) -> dict:
    """Characterise one sensor of a static log (see the module docstring); returns a JSON-ready dict.

    Keys (``<u>`` = ``rad_s`` for the gyro, ``T`` for the magnetometer; per-axis values are lists
    in x, y, z order; intervals are [lo, hi] pairs at ``ci_level``):

    - ``channel``, ``source``, ``sensor_profile``, ``rate_hz``, ``duration_s``, ``n_samples``,
      ``n_gaps`` (``fusion.gaps``: intervals > 0.5 s and 10 median periods), ``n_dropped`` (rows with
      NaN, removed), ``ci_level``, ``ci_method``, ``plot_path``;
    - gyro: ``bias_rad_s``, ``bias_deg_h``, ``drift_angle_deg``, ``drift_deg_h``;
      magnetometer: ``mean_T``;
    - ``sample_std_<u>`` (std after removing the mean; for the magnetometer also ``noise_sigma_T``,
      the per-sample sigma of the magnetometer factor);
    - ``noise_density_<d>`` and ``noise_density_ci_<d>`` (``<d>`` = ``rad_s_sqrt_hz`` / ``T_sqrt_hz``),
      ``white_status`` ('fit' | 'nearest-slope'), ``white_fit_tau_s`` ([lo, hi]),
      ``white_fit_slope``, ``white_fit_slope_se``; gyro also ``arw_deg_sqrt_h``;
    - ``bias_instability_<u>`` and ``_ci_<u>``, ``bias_instability_tau_s``, ``bi_status``
      ('minimum' | 'upper-bound'); gyro also ``bias_instability_deg_h``;
    - ``rate_random_walk_rad_s2_sqrt_hz`` (gyro) or ``random_walk_T_s_sqrt_hz`` (magnetometer) and
      their ``_ci_``, ``rw_status`` ('fit' | 'upper-bound'), ``rw_fit_tau_s``; gyro also
      ``rrw_deg_h_sqrt_h``;
    - ``allan_tau_s`` (K,), ``allan_adev_<u>``, ``allan_adev_lo_<u>``, ``allan_adev_hi_<u>``,
      ``allan_edf`` (3 lists of K).
    """
    if channel not in CHANNELS:
        raise ConfigError(f"characterize channel: expected one of {CHANNELS}, got {channel!r}")
    if not isinstance(meas, Measurements):
        raise ConfigError(f"characterize: expected fusion.types.Measurements, got {type(meas).__name__}")
    nm = _NAMES[channel]
    t_ns, x = _samples(meas, channel)
    keep = np.all(np.isfinite(x), axis=1)
    n_dropped = int(len(x) - np.count_nonzero(keep))
    t_ns, x = t_ns[keep], x[keep]
    if len(t_ns) < MIN_SAMPLES:
        raise ConfigError(f"characterize {channel}: expected a static log of at least {MIN_SAMPLES} "
                          f"finite samples, got {len(t_ns)} in {meas.source or 'the measurements'}")
    dt_ns = np.diff(t_ns)
    dt_med_ns = float(np.median(dt_ns))
    rate_hz = 1e9 / dt_med_ns
    duration_s = (int(t_ns[-1]) - int(t_ns[0])) * 1e-9
    n_gaps = int(len(gap_steps(dt_ns, dt_med_ns)))

    mean = x.mean(axis=0)
    std = x.std(axis=0, ddof=1)
    curves = [allan_deviation(x[:, i], rate_hz) for i in range(3)]
    white, rw, bi = [], [], []
    for c in curves:
        wf, rf, bf = read_curve(c)
        white.append(wf)
        rw.append(rf)
        bi.append(bf)
    u, d, wk = nm["unit"], nm["density"], nm["walk"]

    def vals(fits):
        return [float(f["value"]) for f in fits]

    def cis(fits):
        return [[float(f["ci"][0]), float(f["ci"][1])] for f in fits]

    res: dict = {
        "channel": channel,
        "source": meas.source,
        "sensor_profile": meas.sensor_profile.get(channel, ""),
        "rate_hz": rate_hz,
        "duration_s": duration_s,
        "n_samples": int(len(t_ns)),
        "n_gaps": n_gaps,
        "n_dropped": n_dropped,
        "ci_level": CI_LEVEL,
        "ci_method": "chi-square, Greenhall edf (overlapping ADEV); fits take their best point's interval",
    }
    if channel == "gyro":
        dt_s = (dt_ns * 1e-9)[:, None]
        angle_rad = (0.5 * (x[1:] + x[:-1]) * dt_s).sum(axis=0)        # trapezoid on the sample times
        res["bias_rad_s"] = mean.tolist()
        res["bias_deg_h"] = (mean * DEG_H_PER_RAD_S).tolist()
        res["drift_angle_deg"] = (angle_rad * RAD2DEG).tolist()
        res["drift_deg_h"] = (angle_rad * RAD2DEG / (duration_s / S_PER_H)).tolist()
    else:
        res["mean_T"] = mean.tolist()
    res[f"sample_std_{u}"] = std.tolist()
    if channel == "mag":
        res["noise_sigma_T"] = std.tolist()
    res[f"noise_density_{d}"] = vals(white)
    res[f"noise_density_ci_{d}"] = cis(white)
    res["white_status"] = [f["status"] for f in white]
    res["white_fit_tau_s"] = [[float(c.tau_s[f["i0"]]), float(c.tau_s[f["i1"]])] for c, f in zip(curves, white)]
    res["white_fit_slope"] = [float(f["slope"]) for f in white]
    res["white_fit_slope_se"] = [float(f["slope_se"]) for f in white]
    if channel == "gyro":
        res["arw_deg_sqrt_h"] = [v * RAD2DEG * 60.0 for v in vals(white)]
    res[f"bias_instability_{u}"] = vals(bi)
    res[f"bias_instability_ci_{u}"] = cis(bi)
    res["bias_instability_tau_s"] = [float(f["tau_s"]) for f in bi]
    res["bi_status"] = [f["status"] for f in bi]
    if channel == "gyro":
        res["bias_instability_deg_h"] = [v * DEG_H_PER_RAD_S for v in vals(bi)]
    res[f"{nm['rw']}_{wk}"] = vals(rw)
    res[f"{nm['rw']}_ci_{wk}"] = cis(rw)
    res["rw_status"] = [f["status"] for f in rw]
    res["rw_fit_tau_s"] = [[float(c.tau_s[f["i0"]]), float(c.tau_s[f["i1"]])] for c, f in zip(curves, rw)]
    if channel == "gyro":
        res["rrw_deg_h_sqrt_h"] = [v * DEG_H_PER_RAD_S * 60.0 for v in vals(rw)]
    res["allan_tau_s"] = curves[0].tau_s.tolist()
    res[f"allan_adev_{u}"] = [c.adev.tolist() for c in curves]
    res[f"allan_adev_lo_{u}"] = [c.adev_lo.tolist() for c in curves]
    res[f"allan_adev_hi_{u}"] = [c.adev_hi.tolist() for c in curves]
    res["allan_edf"] = [c.edf.tolist() for c in curves]
    res["plot_path"] = None
    if plot_path is not None:
        plot_allan(res, plot_path)
        res["plot_path"] = str(plot_path)
    return res


def _keys(res: dict) -> dict:
    """The channel-specific key names of a result."""
    ch = res.get("channel")
    if ch not in CHANNELS:
        raise ConfigError(f"characterisation result: expected 'channel' in {CHANNELS}, got {ch!r}")
    nm = _NAMES[ch]
    u, d, wk = nm["unit"], nm["density"], nm["walk"]
    return dict(nm, white_key=f"noise_density_{d}", white_ci=f"noise_density_ci_{d}",
                bi_key=f"bias_instability_{u}", bi_ci=f"bias_instability_ci_{u}",
                rw_key=f"{nm['rw']}_{wk}", rw_ci=f"{nm['rw']}_ci_{wk}", adev=f"allan_adev_{u}",
                adev_lo=f"allan_adev_lo_{u}", adev_hi=f"allan_adev_hi_{u}")


# ----------------------------------------------------------------------------- the plot

def plot_allan(res: dict, path) -> None:
    """Log-log Allan plot of a ``characterize`` result: each axis with its interval band, the fitted
    -1/2 and +1/2 lines (solid over their fit regions, dotted beyond), and the read-off points N at
    1 s, B at the minimum (sigma_min = 0.664 B) and K at 3 s. Matplotlib's Agg canvas, no pyplot."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    k = _keys(res)
    s = k["plot_scale"]
    tau = np.asarray(res["allan_tau_s"])
    fig = Figure(figsize=(8.0, 6.0), dpi=110)
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    colours = ("tab:blue", "tab:orange", "tab:green")
    y_seen = []                     # data and read-off points: the y range (the dotted lines are clipped)
    t_line = np.array([tau[0], tau[-1]])
    for i, (axis, col) in enumerate(zip(AXES, colours)):
        adev = np.asarray(res[k["adev"]][i]) * s
        n = res[k["white_key"]][i]
        b = res[k["bi_key"]][i]
        kk = res[k["rw_key"]][i]
        sigma_txt = (f"\u03c3 = {res['noise_sigma_T'][i] * s:.3g} {k['plot_unit']}, "
                     if res["channel"] == "mag" else "")
        label = (f"{axis}: {sigma_txt}N = {n * k['white_scale']:.3g} {k['white_unit']}, "
                 f"B {'<' if res['bi_status'][i] == 'upper-bound' else '='} {b * s:.3g} {k['plot_unit']}, "
                 f"K {'<' if res['rw_status'][i] == 'upper-bound' else '='} {kk * k['rw_scale']:.3g} {k['rw_unit']}")
        ax.loglog(tau, adev, "-", color=col, lw=1.3, marker=".", ms=4, label=label)
        ax.fill_between(tau, np.asarray(res[k["adev_lo"]][i]) * s, np.asarray(res[k["adev_hi"]][i]) * s,
                        color=col, alpha=0.18, lw=0)
        # fitted lines: solid over the fit region, dotted across the plot
        lo, hi = res["white_fit_tau_s"][i]
        ax.loglog(t_line, n * s / np.sqrt(t_line), ":", color=col, lw=0.9)
        tw = np.array([lo, hi])
        ax.loglog(tw, n * s / np.sqrt(tw), "-", color="k", lw=2.2, alpha=0.55)
        lo, hi = res["rw_fit_tau_s"][i]
        ax.loglog(t_line, kk * s * np.sqrt(t_line / 3.0), ":", color=col, lw=0.9)
        if res["rw_status"][i] == "fit":
            tr = np.array([lo, hi])
            ax.loglog(tr, kk * s * np.sqrt(tr / 3.0), "-", color="k", lw=2.2, alpha=0.55)
        # read-off points
        pts = ((TAU_WHITE_READ_S, n * s / math.sqrt(TAU_WHITE_READ_S), "o", f"N{axis}"),
               (res["bias_instability_tau_s"][i], b * BI_FACTOR * s, "s", f"B{axis}"),
               (TAU_RW_READ_S, kk * s, "^", f"K{axis}"))
        y_seen += [float(np.nanmin(res[k["adev_lo"]][i])) * s, float(np.nanmax(res[k["adev_hi"]][i])) * s]
        y_seen += [p[1] for p in pts]
        for tx, ty, mk, txt in pts:
            ax.loglog([tx], [ty], mk, color=col, mec="k", ms=7, zorder=5)
            ax.annotate(txt, (tx, ty), textcoords="offset points", xytext=(6, 4 + 7 * i), fontsize=8, color=col)
    ax.loglog([], [], "-", color="k", lw=2.2, alpha=0.55, label="-1/2 and +1/2 fits (fit regions)")
    y_pos = [y for y in y_seen if y > 0 and math.isfinite(y)]
    ax.set_ylim(min(y_pos) / 2.0, max(y_pos) * 2.0)
    ax.set_xlabel("averaging time \u03c4 [s]")
    ax.set_ylabel(f"Allan deviation \u03c3(\u03c4) [{k['plot_unit']}]")
    what = "gyroscope" if res["channel"] == "gyro" else "magnetometer"
    ax.set_title(f"Overlapping Allan deviation, {what}"
                 f"{' (' + res['sensor_profile'] + ')' if res.get('sensor_profile') else ''}\n"
                 f"{res.get('source', '')}, {res['duration_s'] / S_PER_H:.2f} h at {res['rate_hz']:.4g} Hz, "
                 f"bands: {100 * res['ci_level']:.0f} % interval", fontsize=10)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=7.5, loc="best")
    fig.tight_layout()
    fig.savefig(path)


# ----------------------------------------------------------------------------- text for the CLI

def _fmt_ci(ci, scale) -> str:
    lo, hi = ci
    if not (math.isfinite(lo) and math.isfinite(hi)):
        return ""
    return f" [{lo * scale:.3g}, {hi * scale:.3g}]"


def characterize_cli_rows(res: dict) -> list[tuple[str, str]]:
    """(label, value text) rows of a ``characterize`` result for the CLI; x, y, z then the mean over
    axes (Kalibr's convention) where a mean is meaningful. Intervals in brackets."""
    k = _keys(res)
    rows: list[tuple[str, str]] = [
        ("channel", f"{res['channel']} ({res.get('sensor_profile') or 'unknown sensor'})"),
        ("source", str(res.get("source", ""))),
        ("record", f"{res['duration_s']:.1f} s at {res['rate_hz']:.6g} Hz, {res['n_samples']} samples, "
                   f"{res['n_gaps']} gaps, {res['n_dropped']} dropped"),
    ]

    def per_axis(values, fmt, scale=1.0, cis=None, statuses=None, mean=True):
        parts = []
        for i, a in enumerate(AXES):
            txt = f"{a} {'<' if statuses and statuses[i] == 'upper-bound' else ''}{fmt.format(values[i] * scale)}"
            if cis is not None:
                txt += _fmt_ci(cis[i], scale)
            parts.append(txt)
        if mean:
            parts.append("mean " + fmt.format(float(np.mean(values)) * scale))
        return ", ".join(parts)

    if res["channel"] == "gyro":
        rows += [
            ("bias [deg/h]", per_axis(res["bias_deg_h"], "{:+.4f}", mean=False)),
            ("bias [rad/s]", per_axis(res["bias_rad_s"], "{:+.4e}", mean=False)),
            ("drift over record [deg/h]", per_axis(res["drift_deg_h"], "{:+.4f}", mean=False)),
            ("accumulated angle [deg]", per_axis(res["drift_angle_deg"], "{:+.4f}", mean=False)),
            ("angle random walk N [deg/\u221ah]", per_axis(res["arw_deg_sqrt_h"], "{:.4g}",
                                                           cis=[[a * RAD2DEG * 60.0 for a in ci] for ci in
                                                                res[k["white_ci"]]])),
            ("noise density [rad/s/\u221aHz]", per_axis(res[k["white_key"]], "{:.4e}")),
            ("bias instability B [deg/h]", per_axis(res["bias_instability_deg_h"], "{:.4g}",
                                                     cis=[[a * DEG_H_PER_RAD_S for a in ci] for ci in
                                                          res[k["bi_ci"]]], statuses=res["bi_status"])),
            ("rate random walk K [rad/s\u00b2/\u221aHz]", per_axis(res[k["rw_key"]], "{:.4e}", cis=res[k["rw_ci"]],
                                                                   statuses=res["rw_status"])),
            ("rate random walk K [deg/h/\u221ah]", per_axis(res["rrw_deg_h_sqrt_h"], "{:.4g}",
                                                           statuses=res["rw_status"])),
        ]
    else:
        rows += [
            ("mean field [nT]", per_axis(res["mean_T"], "{:+.1f}", NT_PER_T, mean=False)),
            ("per-sample sigma [nT]", per_axis(res["noise_sigma_T"], "{:.4g}", NT_PER_T)),
            ("noise density [nT/\u221aHz]", per_axis(res[k["white_key"]], "{:.4g}", NT_PER_T,
                                                     cis=res[k["white_ci"]])),
            ("bias instability [nT]", per_axis(res[k["bi_key"]], "{:.4g}", NT_PER_T, cis=res[k["bi_ci"]],
                                               statuses=res["bi_status"])),
            ("random walk [nT/\u221as]", per_axis(res[k["rw_key"]], "{:.4g}", NT_PER_T, cis=res[k["rw_ci"]],
                                                  statuses=res["rw_status"])),
        ]
    rows += [
        ("white fit region [s]", ", ".join(f"{a} {lo:.3g}-{hi:.3g} (slope {sl:+.3f})" for a, (lo, hi), sl in
                                           zip(AXES, res["white_fit_tau_s"], res["white_fit_slope"]))),
        ("random-walk fit region [s]", ", ".join(
            f"{a} {lo:.3g}-{hi:.3g}" if st == "fit" else f"{a} none (upper bound)"
            for a, (lo, hi), st in zip(AXES, res["rw_fit_tau_s"], res["rw_status"]))),
        ("intervals", f"{100 * res['ci_level']:.1f} %, {res['ci_method']}"),
    ]
    if res.get("plot_path"):
        rows.append(("plot", str(res["plot_path"])))
    return rows


def format_characterization(res: dict) -> str:
    """The rows of ``characterize_cli_rows`` as a plain two-column text table."""
    rows = characterize_cli_rows(res)
    width = max(len(a) for a, _ in rows)
    return "\n".join(f"{a:<{width}}  {b}" for a, b in rows)

