"""Plots (matplotlib, Agg backend; PNG): attitude error per axis with +-3 sigma bounds, bias estimates
against truth with bounds, magnetometer residuals. Every figure has a title, axis labels with units and
a legend. ``emit_json``: a command's numbers as JSON on stdout or in a file (written atomically).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from fusion.frames import quat_wxyz_to_rotation
from fusion.metrics import attitude_error_ref_rad, truth_bias_at
from fusion.types import Estimate, Measurements
from fusion.units import DEG_H_PER_RAD_S, RAD2DEG


def emit_json(obj, path: str | None) -> None:
    """``obj`` as indented JSON on stdout (``path`` None or '-') or written atomically to ``path``."""
    text = json.dumps(obj, indent=2, sort_keys=False, allow_nan=True)
    if path in (None, "-"):
        print(text)
        return
    from fusion.atomic import atomic_write_text
    atomic_write_text(Path(path), text + "\n")


def _plt():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def _finish(plt, fig, axes, title: str, path: Path, ncol: int = 3, markerscale: float = 1.0) -> Path:
    """The layout every figure here shares: legend on top, time axis below, title; saved and closed."""
    axes[0].legend(fontsize=7, ncol=ncol, loc="upper right", markerscale=markerscale)
    axes[-1].set_xlabel("time since start [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _t_s(est: Estimate, t0_ns: int) -> np.ndarray:
    return (est.t_ns - t0_ns) * 1e-9


def plot_attitude_errors(meas: Measurements, estimates: dict[str, Estimate], path: Path) -> Path | None:
    if meas.truth is None:
        return None
    plt = _plt()
    t0 = int(meas.gyro_t_ns[0])
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 8))
    axis_names = ("x", "y", "z")
    ymax = np.zeros(3)
    for name, est in estimates.items():
        if est.frame != meas.truth.frame:
            continue
        err, inside = attitude_error_ref_rad(est, meas.truth)
        t = _t_s(est, t0)[inside]
        e_deg = err[inside] * RAD2DEG
        sig = np.sqrt(np.einsum("nii->ni", est.cov_att_rad2))[inside] * RAD2DEG
        late = t >= 0.25 * t[-1]            # scale the axes to the converged part (start-up is large)
        if late.any():
            ymax = np.maximum(ymax, np.percentile(np.abs(e_deg[late]), 99, axis=0))
            ymax = np.maximum(ymax, np.percentile(3 * sig[late], 99, axis=0))
        for i, ax in enumerate(axes):
            line, = ax.plot(t, e_deg[:, i], lw=0.8, label=f"{name} error")
            ax.plot(t, 3 * sig[:, i], lw=0.6, ls="--", color=line.get_color(), label=f"{name} ±3σ")
            ax.plot(t, -3 * sig[:, i], lw=0.6, ls="--", color=line.get_color())
    for i, ax in enumerate(axes):
        ax.set_ylabel(f"error about {meas.truth.frame} {axis_names[i]} [deg]")
        ax.grid(alpha=0.3)
        if ymax[i] > 0:
            ax.set_ylim(-1.5 * ymax[i], 1.5 * ymax[i])
    return _finish(plt, fig, axes, "Attitude error against truth with ±3σ bounds (reference axes)", path)


def plot_bias(meas: Measurements, estimates: dict[str, Estimate], path: Path) -> Path:
    plt = _plt()
    t0 = int(meas.gyro_t_ns[0])
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 8))
    for name, est in estimates.items():
        t = _t_s(est, t0)
        b = est.gyro_bias_body_rad_s * DEG_H_PER_RAD_S
        sig = np.sqrt(np.einsum("nii->ni", est.cov_bias_rad2_s2)) * DEG_H_PER_RAD_S
        for i, ax in enumerate(axes):
            line, = ax.plot(t, b[:, i], lw=0.9, label=f"{name}")
            ax.fill_between(t, b[:, i] - 3 * sig[:, i], b[:, i] + 3 * sig[:, i], color=line.get_color(),
                            alpha=0.12, label=f"{name} ±3σ")
    if meas.truth is not None and meas.truth.bias_t_ns is not None:
        tb = (meas.truth.bias_t_ns - t0) * 1e-9
        for i, ax in enumerate(axes):
            ax.plot(tb, meas.truth.gyro_bias_body_rad_s[:, i] * DEG_H_PER_RAD_S, "k", lw=1.2, label="truth")
    ref = meas.reference
    if ref is not None and ref.bias_t_ns is not None:
        tb = (ref.bias_t_ns - t0) * 1e-9
        for i, ax in enumerate(axes):
            ax.plot(tb, ref.gyro_bias_body_rad_s[:, i] * DEG_H_PER_RAD_S, "k--", lw=1.0, label=ref.name)
    for i, ax in enumerate(axes):
        ax.set_ylabel(f"bias {'xyz'[i]} [deg/h]")
        ax.grid(alpha=0.3)
        # keep the converged part readable: the prior's 3 sigma would flatten everything
        vals = np.concatenate([est.gyro_bias_body_rad_s[:, i] * DEG_H_PER_RAD_S for est in estimates.values()])
        if len(vals):
            lo, hi = np.nanpercentile(vals, [5, 95])
            pad = max(hi - lo, 5.0)
            ax.set_ylim(lo - pad, hi + pad)
    return _finish(plt, fig, axes, "Gyro bias estimates with ±3σ bounds (body axes)", path)


def plot_reference_diff(meas: Measurements, estimates: dict[str, Estimate], path: Path) -> Path | None:
    """Tilt and heading of each estimate against the log's reference estimator (e.g. PX4's EKF2)."""
    from fusion.metrics import tilt_heading_deg
    ref = meas.reference
    if ref is None or ref.attitude_t_ns is None or ref.frame not in ("ned", "enu"):
        return None
    plt = _plt()
    t0 = int(meas.gyro_t_ns[0])
    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(10, 6))
    for name, est in estimates.items():
        if est.frame != ref.frame:
            continue
        tilt, dh, _, inside = tilt_heading_deg(est, ref.attitude_t_ns, ref.q_ref_body_wxyz, ref.frame)
        t = _t_s(est, t0)[inside]
        axes[0].plot(t, tilt, lw=0.8, label=name)
        axes[1].plot(t, dh, lw=0.8, label=name)
    axes[0].set_ylabel("tilt difference [deg]")
    axes[1].set_ylabel("heading, ours - theirs [deg]")
    for ax in axes:
        ax.grid(alpha=0.3)
    return _finish(plt, fig, axes, f"Our estimates against {ref.name} (a reference estimate, not truth)", path)


def mag_residuals_nT(meas: Measurements, est: Estimate, b_ref_T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Measured minus predicted body field (nT) at the magnetometer samples that coincide (within 5 ms)
    with an estimate epoch; returns (t_ns, residual (N, 3))."""
    j = np.searchsorted(meas.mag_t_ns, est.t_ns)
    j = np.clip(j, 0, len(meas.mag_t_ns) - 1)
    close = np.abs(meas.mag_t_ns[j] - est.t_ns) <= 5_000_000
    ok = close & np.all(np.isfinite(meas.b_body_T[j]), axis=1)
    R = quat_wxyz_to_rotation(est.q_ref_body_wxyz[ok])
    pred = R.inv().apply(b_ref_T[j[ok]])
    return est.t_ns[ok], (meas.b_body_T[j[ok]] - pred) * 1e9


def plot_mag_residuals(meas: Measurements, estimates: dict[str, Estimate], b_ref_T: np.ndarray, path: Path,
                       mag_sigma_T: float) -> Path:
    plt = _plt()
    t0 = int(meas.gyro_t_ns[0])
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(10, 8))
    for name, est in estimates.items():
        t, r = mag_residuals_nT(meas, est, b_ref_T)
        for i, ax in enumerate(axes):
            ax.plot((t - t0) * 1e-9, r[:, i], ".", ms=1.5, label=name)
    for i, ax in enumerate(axes):
        ax.axhline(3 * mag_sigma_T * 1e9, color="k", ls="--", lw=0.7, label="±3σ noise model")
        ax.axhline(-3 * mag_sigma_T * 1e9, color="k", ls="--", lw=0.7)
        ax.set_ylabel(f"residual {'xyz'[i]} [nT]")
        ax.grid(alpha=0.3)
    return _finish(plt, fig, axes, "Magnetometer residuals: measured minus predicted body field", path, ncol=4, markerscale=6)


def write_compare_plots(meas: Measurements, estimates: dict[str, Estimate], out_dir: Path, frame: str,
                        mag_sigma_T: float) -> list[Path]:
    from fusion.field import reference_field_T
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    p = plot_attitude_errors(meas, estimates, out_dir / "attitude_error.png")
    if p is not None:
        paths.append(p)
    p = plot_reference_diff(meas, estimates, out_dir / "reference_diff.png")
    if p is not None:
        paths.append(p)
    paths.append(plot_bias(meas, estimates, out_dir / "gyro_bias.png"))
    b_ref = reference_field_T(meas, frame, meas.mag_t_ns)
    paths.append(plot_mag_residuals(meas, estimates, b_ref, out_dir / "mag_residuals.png", mag_sigma_T))
    return paths
