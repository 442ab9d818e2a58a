"""``fusion report FUSED.mcap [-o report.html]``: one self-contained HTML page of a run.

The fused MCAP (``fusion run``'s output, or ``fusion live --serial --record``'s) holds the estimate and a
copy of the input; both are read through ``logs.reader`` (``read_fused``, ``read_log``). The page has
the run's summary table (``fusion.metrics.summary``: the same numbers ``fusion run`` prints), the
observability sentence, the attitude error against truth (or the difference to the log's onboard
estimate) with +-3 sigma, the gyro bias with its sigma and the ARW/sqrt(T) floor, the attitude sigma, the
magnetometer residuals and the magnitude gate's band, and the input's provenance (file, SHA-256, sensor
profiles, every metadata record the input carries: where each number came from).

Self-contained: the figures are inline SVG (matplotlib), the page has no script, stylesheet, font or
image from anywhere else, so it opens offline and can be attached to a mail. The file is walked once;
the attitude at every gyro sample (``/fusion/imu``, 360,000 rows an hour at 100 Hz) is decimated after
reading to the estimator's epochs (``at_epochs``: the rows ``fusion run`` summarised), and every series
to at most ``MAX_POINTS`` points (a stride), which keeps a one-hour report near 1 MiB
(``tests/test_report_html.py`` bounds it at 5 MiB).
"""
from __future__ import annotations

import hashlib
import html
import io
import os
from typing import Optional

import numpy as np

from fusion.units import DEG_H_PER_RAD_S, RAD2DEG

MAX_POINTS = 1500
GATE_FRACTION = 0.25            # build_problem's magnitude gate: 25 % from the log's median |B|/|B_ref|


def _stride(n: int) -> np.ndarray:
    return np.unique(np.linspace(0, n - 1, min(n, MAX_POINTS)).astype(int)) if n else np.zeros(0, int)


def _sha256(path: str) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _svg(fig) -> str:
    import matplotlib.pyplot as plt
    buf = io.StringIO()
    fig.savefig(buf, format="svg", bbox_inches="tight")
    plt.close(fig)
    text = buf.getvalue()
    return text[text.index("<svg"):]                # drop the XML prolog and DOCTYPE (inline in HTML)


def _figure(title: str, n_points: int, svg: str, note: str = "") -> str:
    return (f'<figure class="plot" data-points="{n_points}"><figcaption>{html.escape(title)}</figcaption>'
            f"{svg}" + (f"<p class=note>{html.escape(note)}</p>" if note else "") + "</figure>")


def _axes(n: int, title: str):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(n, 1, sharex=True, figsize=(9, 1.9 * n + 0.6))
    axes = np.atleast_1d(axes)
    fig.suptitle(title, fontsize=10)
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.tick_params(labelsize=8)
    axes[-1].set_xlabel("time since start [s]", fontsize=8)
    return fig, axes


def _attitude_error(est, meas, t0) -> tuple[Optional[str], str]:
    from scipy.spatial.transform import Rotation, Slerp

    from fusion.metrics import attitude_error_ref_rad
    sig = np.sqrt(np.maximum(np.einsum("nii->ni", est.cov_att_rad2), 0.0)) * RAD2DEG
    if meas.truth is not None and meas.truth.frame == est.frame:
        err, inside = attitude_error_ref_rad(est, meas.truth)
        what = "truth"
    elif meas.reference is not None and meas.reference.attitude_t_ns is not None and meas.reference.frame == est.frame:
        ref = meas.reference
        inside = (est.t_ns >= ref.attitude_t_ns[0]) & (est.t_ns <= ref.attitude_t_ns[-1])
        R_ref = Slerp(ref.attitude_t_ns.astype(float), Rotation.from_quat(ref.q_ref_body_wxyz[:, [1, 2, 3, 0]]))(
            est.t_ns[inside].astype(float))
        R_est = Rotation.from_quat(est.q_ref_body_wxyz[inside][:, [1, 2, 3, 0]])
        err = np.zeros((len(est.t_ns), 3))
        err[inside] = (R_est * R_ref.inv()).as_rotvec()       # about the reference axes
        what = f"the onboard estimate ({ref.name}; not truth)"
    else:
        return None, "no truth and no onboard estimate in the input: the attitude sigma is shown instead"
    k = np.nonzero(inside)[0][_stride(int(inside.sum()))]
    t = (est.t_ns[k] - t0) * 1e-9
    fig, axes = _axes(3, f"attitude error against {what}, with +-3 sigma (about the {est.frame} axes)")
    for i, ax in enumerate(axes):
        ax.plot(t, err[k, i] * RAD2DEG, lw=0.8, label="error")
        ax.fill_between(t, -3 * sig[k, i], 3 * sig[k, i], alpha=0.2, color="C1", label="+-3 sigma")
        late = t >= 0.25 * t[-1] if len(t) else t
        if len(t) and late.any():
            y = max(np.percentile(np.abs(err[k, i][late]) * RAD2DEG, 99), np.percentile(3 * sig[k, i][late], 99))
            if y > 0:
                ax.set_ylim(-1.5 * y, 1.5 * y)
        ax.set_ylabel(f"{'xyz'[i]} [deg]", fontsize=8)
    axes[0].legend(fontsize=7, loc="upper right")
    return _figure(f"Attitude error against {what}", len(k), _svg(fig)), ""


def _attitude_sigma(est, t0) -> str:
    k = _stride(len(est.t_ns))
    t = (est.t_ns[k] - t0) * 1e-9
    sig = np.sqrt(np.maximum(np.einsum("nii->ni", est.cov_att_rad2[k]), 0.0)) * RAD2DEG
    fig, axes = _axes(1, f"attitude 1-sigma about the {est.frame} axes")
    for i in range(3):
        axes[0].semilogy(t, np.maximum(sig[:, i], 1e-6), lw=0.9, label=f"{'xyz'[i]}")
    axes[0].set_ylabel("sigma [deg]", fontsize=8)
    axes[0].legend(fontsize=7)
    return _figure("Attitude sigma", len(k), _svg(fig))


def _bias(est, meas, t0, floor_deg_h: float) -> str:
    from fusion.metrics import truth_bias_at
    k = _stride(len(est.t_ns))
    t = (est.t_ns[k] - t0) * 1e-9
    b = est.gyro_bias_body_rad_s[k] * DEG_H_PER_RAD_S
    s = np.sqrt(np.maximum(np.einsum("nii->ni", est.cov_bias_rad2_s2[k]), 0.0)) * DEG_H_PER_RAD_S
    tb = truth_bias_at(meas.truth, est.t_ns[k]) if meas.truth is not None else None
    fig, axes = _axes(3, "gyro bias (body axes) with +-1 sigma; dotted: ARW/sqrt(T) floor on the sigma")
    T = np.maximum(t, 1e-9)
    for i, ax in enumerate(axes):
        ax.plot(t, b[:, i], lw=0.9, label="estimate")
        ax.fill_between(t, b[:, i] - s[:, i], b[:, i] + s[:, i], alpha=0.25, label="+-1 sigma")
        if tb is not None:
            ax.plot(t, tb[:, i] * DEG_H_PER_RAD_S, lw=0.8, ls="--", color="k", label="truth")
        ax.set_ylabel(f"{'xyz'[i]} [deg/h]", fontsize=8)
    ax2 = axes[-1].twinx()
    ax2.semilogy(t, np.maximum(s.max(axis=1), 1e-9), lw=0.7, color="C2", label="largest sigma")
    ax2.semilogy(t, floor_deg_h * np.sqrt(t[-1] / T) if len(t) else t, lw=0.7, ls=":", color="C3",
                 label="ARW/sqrt(T) floor")
    ax2.set_ylim(max(floor_deg_h / 3, 1e-6), max(float(s.max()) * 3 if s.size else 1.0, floor_deg_h * 10))
    ax2.tick_params(labelsize=7)
    ax2.legend(fontsize=7, loc="upper right")
    axes[0].legend(fontsize=7, loc="upper left")
    return _figure("Gyro bias", len(k), _svg(fig))


def _mag(est, meas, t0) -> tuple[str, dict]:
    from scipy.spatial.transform import Rotation, Slerp

    from fusion import field
    ok = np.all(np.isfinite(meas.b_body_T), axis=1)
    b_ref = field.reference_field_T(meas, est.frame, meas.mag_t_ns)
    # the estimate's attitude slerped to the magnetometer epochs (keyframes sit on gyro stamps, moved by the
    # gyro's low-pass delay, so they rarely coincide with a magnetometer sample)
    inside = ok & (meas.mag_t_ns >= est.t_ns[0]) & (meas.mag_t_ns <= est.t_ns[-1])
    t_r = meas.mag_t_ns[inside]
    if len(est.t_ns) > 1 and len(t_r):
        R = Slerp(est.t_ns.astype(float), Rotation.from_quat(est.q_ref_body_wxyz[:, [1, 2, 3, 0]]))(t_r.astype(float))
        res = (meas.b_body_T[inside] - R.inv().apply(b_ref[inside])) * 1e9
    else:
        res = np.zeros((0, 3))
    ratio = np.linalg.norm(meas.b_body_T, axis=1) / np.linalg.norm(b_ref, axis=1)
    med = float(np.nanmedian(ratio[ok])) if ok.any() else float("nan")
    outside = ok & (np.abs(ratio / med - 1.0) > GATE_FRACTION)
    k = _stride(len(t_r))
    km = np.nonzero(ok)[0][_stride(int(ok.sum()))]
    fig, axes = _axes(2, "magnetometer: residual (measured - predicted, body) and the magnitude gate")
    for i in range(3):
        axes[0].plot((t_r[k] - t0) * 1e-9, res[k, i], lw=0.7, label=f"{'xyz'[i]}")
    axes[0].plot((t_r[k] - t0) * 1e-9, np.linalg.norm(res[k], axis=1), lw=0.8, color="k", label="|r|")
    axes[0].set_ylabel("residual [nT]", fontsize=8)
    axes[0].legend(fontsize=7, ncol=4)
    tm = (meas.mag_t_ns[km] - t0) * 1e-9
    axes[1].plot(tm, ratio[km], lw=0.7, label="|B| / |B_ref|")
    for f in (1 - GATE_FRACTION, 1 + GATE_FRACTION):
        axes[1].axhline(med * f, ls="--", lw=0.7, color="C3")
    axes[1].set_ylabel("|B| / |B_ref|", fontsize=8)
    stats = {"residual_rms_nT": float(np.sqrt(np.mean(np.sum(res ** 2, axis=1)))) if len(res) else float("nan"),
             "magnitude_median_ratio": med, "outside_gate": int(outside.sum()), "samples": int(ok.sum())}
    note = (f"residual RMS {stats['residual_rms_nT']:.0f} nT over {len(res)} epochs; {stats['outside_gate']} of "
            f"{stats['samples']} samples outside the +-{GATE_FRACTION:.0%} magnitude band around the median ratio "
            f"{med:.3f} (dashed), which the gate keeps out of the estimate")
    return _figure("Magnetometer residuals and gating", len(k) + len(km), _svg(fig), note), stats


def _table(rows) -> str:
    return "<table>" + "".join(f"<tr><th>{html.escape(str(k))}</th><td>{html.escape(str(v))}</td></tr>"
                               for k, v in rows) + "</table>"


def _v(x, fmt="{:+.2f}") -> str:
    return "[" + ", ".join(fmt.format(float(a)) for a in x) + "]"


CSS = ("body{font-family:sans-serif;max-width:1000px;margin:1em auto;color:#222}"
       "table{border-collapse:collapse;margin:.5em 0}th,td{border:1px solid #ccc;padding:2px 8px;text-align:left;"
       "font-size:13px;vertical-align:top}th{background:#f3f3f3}figure{margin:1em 0}figcaption{font-weight:bold}"
       "svg{max-width:100%;height:auto}.note{font-size:13px;color:#444}.obs{background:#fff6dd;padding:.5em}")


def at_epochs(est):
    """The rows of a fused file's estimate at the estimator's own epochs (``read_fused``'s
    ``epoch_t_ns``): a file with the attitude at every gyro sample (360,000 rows an hour at 100 Hz)
    is decimated after reading to the epochs ``fusion run`` summarised (3,600 at 1 s keyframes), so
    the report's numbers are the run's; a file with one row per epoch is returned as it is."""
    import dataclasses
    ep = est.diagnostics.get("epoch_t_ns")
    if ep is None or len(ep) == len(est.t_ns):
        return est
    k = np.nonzero(np.isin(est.t_ns, ep))[0]
    if len(k) < 2:
        return est
    return dataclasses.replace(est, t_ns=est.t_ns[k], q_ref_body_wxyz=est.q_ref_body_wxyz[k],
                               gyro_bias_body_rad_s=est.gyro_bias_body_rad_s[k], cov_att_rad2=est.cov_att_rad2[k],
                               cov_bias_rad2_s2=est.cov_bias_rad2_s2[k],
                               omega_body_rad_s=None if est.omega_body_rad_s is None else est.omega_body_rad_s[k])


def build_report(fused_path: str, config, *, scan=None, meas=None) -> str:
    """The page's HTML text for ``fused_path`` (``config``: the estimator configuration its summary uses;
    ``scan`` / ``meas``: the file's ``scan_mcap`` / ``read_log`` when the caller has them: the file is
    walked once)."""
    from fusion.metrics import summary
    from logs.mcap_walk import scan_mcap
    from logs.reader import read_fused, read_log
    scan = scan_mcap(fused_path) if scan is None else scan
    est = at_epochs(read_fused(fused_path, scan=scan))
    meas = read_log(fused_path, scan=scan) if meas is None else meas
    s = summary(est, meas, config)
    obs = s["observability"]
    t0 = int(min(meas.gyro_t_ns[0], est.t_ns[0]))
    from fusion.metrics import summary_rows
    rows = summary_rows(s)
    rows.insert(6, ("weakest axis", f"{_v(obs['weakest_axis_ref'], '{:+.3f}')} (reference frame), sigma "
                                    f"{obs['attitude_sigma_principal_deg'][-1]:.3f} deg"))
    figs = []
    f, note = _attitude_error(est, meas, t0)
    if f:
        figs.append(f)
    figs.append(_attitude_sigma(est, t0))
    figs.append(_bias(est, meas, t0, obs["bias_sigma_floor_deg_h"]))
    fm, _ = _mag(est, meas, t0)
    figs.append(fm)
    prov = [("file", os.path.abspath(fused_path)), ("size", f"{os.path.getsize(fused_path):,} bytes"),
            ("sha256", _sha256(fused_path)), ("source", meas.source),
            ("sensor profiles", ", ".join(f"{k} {v}" for k, v in sorted(meas.sensor_profile.items())) or "none named"),
            ("model numbers used", f"gyro noise density {config.gyro_noise_density_rad_s_sqrt_hz:.3g} rad/s/sqrt(Hz), "
                                   f"bias random walk {config.gyro_bias_rw_rad_s2_sqrt_hz:.3g} rad/s^2/sqrt(Hz), magnetometer sigma "
                                   f"{config.mag_sigma_T * 1e9:.0f} nT, keyframes every {config.keyframe_dt_s:g} s "
                                   f"(from the profiles above, or the options/noise file of this report)")]
    for name, values in scan.metadata:
        prov.append((f"metadata {name}", "; ".join(f"{k}={v}" for k, v in values.items())))
    title = f"satfusion report: {os.path.basename(fused_path)}"
    return ("<!DOCTYPE html><html lang=en><head><meta charset=utf-8>"
            f"<title>{html.escape(title)}</title><style>{CSS}</style></head><body>"
            f"<h1>{html.escape(title)}</h1><h2>Run summary</h2>{_table(rows)}"
            f"<p class=obs><b>Observability.</b> {html.escape(obs['note'])}</p>"
            + (f"<p class=note>{html.escape(note)}</p>" if note else "")
            + "<h2>Plots</h2>" + "".join(figs)
            + f"<h2>Provenance</h2>{_table(prov)}</body></html>")


def write_report(fused_path: str, out_path: str, config, *, scan=None, meas=None) -> str:
    from fusion.atomic import atomic_write_text
    atomic_write_text(out_path, build_report(fused_path, config, scan=scan, meas=meas))
    return out_path
