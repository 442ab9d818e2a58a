"""`fusion import px4` on the older ULog layouts (issue #6), built from a real log by pyulog.

We have no real file of these layouts, so they are derived from ../shared/data/px4/sample_px4_events.ulg
(PX4 v1.15 SITL; skipped when absent): pyulog loads it, the copy is edited and written back with
``ULog.write_ulog``, and the written file is imported like any other (``read_px4`` + ``write_imported``):

(a) the magnetometer inside ``sensor_combined`` (``magnetometer_timestamp_relative``, ``magnetometer_ga``,
    placed where the PX4 v1.8 message had them), ``vehicle_magnetometer`` removed. Two ways:
    ``interp``: the field interpolated linearly to sensor_combined's 250 Hz stamps shifted by a relative
    stamp of -2 ms (``INTERP_REL_US``; RELATIVE_TIMESTAMP_INVALID outside the magnetometer's span);
    ``hold``: as old PX4 logged it, the latest sample repeated in every sensor_combined message with the
    relative stamp pointing back at its own sample time (the importer drops the repeats: same stamp).
(b) the gyro bias in ``estimator_states.states[10..12]``, ``estimator_sensor_bias`` removed: as a
    delta-angle bias (bias x EKF2_PREDICT_US, 10 ms or a set 8 ms) with ``ver_sw_release`` set to v1.13.3,
    or in rad/s with v1.14.0 or with no ``ver_sw_release`` at all; and the log's own v1.15
    ``estimator_states`` (real EKF2 states, no synthesis).

Only the topics the importer reads (``px4._TOPICS``) are loaded and written; a copy written without any
edit imports to the same arrays as the original, so the differences below are the layout's alone.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
SRC = DATA / "px4" / "sample_px4_events.ulg"

RELEASE = 0xFF                      # ver_sw_release's last byte: 0xFF = a release build
V1_13_3 = (1 << 24) | (13 << 16) | (3 << 8) | RELEASE
V1_14_0 = (1 << 24) | (14 << 16) | (0 << 8) | RELEASE
SC_PERIOD_US = 4000                 # sensor_combined's period in this log (250 Hz), checked below
# interp layout: the field interpolated to half a period before each sensor_combined stamp. In this SITL
# log the magnetometer's stamps fall on the gyro's 4 ms grid (68 ms = 17 periods, one clock), so at the
# stamps themselves interpolation would give back each sample exactly; half a period off, every original
# sample lies midway between two new ones, where re-interpolation errs most.
INTERP_REL_US = -SC_PERIOD_US // 2
FLOAT32_EPS = float(np.finfo(np.float32).eps)

# `fusion run --estimator batch` on layout (a) against the original, keyframe attitudes (deg); why the
# interp layout differs at all: test_fusion_run_on_the_magnetometer_in_sensor_combined. Measured when
# written: hold 0; interp tilt RMS 0.16, heading RMS 0.03, max 0.21; interp cut back to the original
# rate max 0.004. The bounds sit above those and far below what a wrong unit, axis or stamp gives
# (degrees to tens of degrees), and below the 0.5 deg tilt / 1 deg heading RMS by which test_real_data
# lets this log's estimate differ from EKF2's.
BOUND_RUN_HOLD_DEG = 1e-6
BOUND_RUN_INTERP_TILT_RMS_DEG = 0.3
BOUND_RUN_INTERP_HEADING_RMS_DEG = 0.1
BOUND_RUN_INTERP_MAX_DEG = 0.4
BOUND_RUN_CUT_MAX_DEG = 0.02


def _need(path: Path):
    if not path.exists():
        pytest.skip(f"{path} absent: the shared real-data folder is not installed beside the project")


# ----------------------------------------------------------------------------- building the layouts

def _load():
    from pyulog import ULog
    from logs.importers.px4 import _TOPICS
    return ULog(str(SRC), _TOPICS)


def _vec(d, fmt, idx=range(3)) -> np.ndarray:
    return np.stack([np.asarray(d.data[fmt.format(i)], dtype=float) for i in idx], axis=1)


def _drop(ulog, name: str) -> None:
    d = ulog.get_dataset(name)
    ulog.data_list.remove(d)


def _add_fields(ulog, topic: str, after: str, fields: list[tuple[str, int, str]], values: dict) -> None:
    """Insert ``fields`` (type, array size, name) into ``topic``'s format after field ``after``, and
    the same flattened fields into its data set (``values``: flattened name -> array), so that the
    written message layout matches its format message."""
    from pyulog import ULog
    fmt = ulog.message_formats[topic]
    at = [f[2] for f in fmt.fields].index(after) + 1
    fmt.fields[at:at] = fields
    d = ulog.get_dataset(topic)
    at = [f.field_name for f in d.field_data].index(after) + 1
    flat = []
    for typ, n, name in fields:
        for fname in ([f"{name}[{i}]" for i in range(n)] if n else [name]):
            flat.append(ULog._FieldData(fname, typ))
            d.data[fname] = np.asarray(values[fname], dtype=ULog._UNPACK_TYPES[typ][2])
    d.field_data[at:at] = flat


def _mag_into_sensor_combined(ulog, how: str) -> None:
    """Layout (a): vehicle_magnetometer's field into sensor_combined, the topic removed."""
    from logs.importers.px4 import RELATIVE_TIMESTAMP_INVALID
    vm, sc = ulog.get_dataset("vehicle_magnetometer"), ulog.get_dataset("sensor_combined")
    t_sample = np.asarray(vm.data["timestamp_sample"], dtype=np.int64)    # what the importer uses
    t_pub = np.asarray(vm.data["timestamp"], dtype=np.int64)
    m = _vec(vm, "magnetometer_ga[{}]")
    t_sc = np.asarray(sc.data["timestamp"], dtype=np.int64)
    if how == "interp":
        t_want = t_sc + INTERP_REL_US
        inside = (t_want >= t_sample[0]) & (t_want <= t_sample[-1])
        rel = np.where(inside, INTERP_REL_US, RELATIVE_TIMESTAMP_INVALID)
        mag = np.array([np.interp(t_want, t_sample, m[:, i]) for i in range(3)]).T
    else:   # hold: the latest sample published by each sensor_combined message's time
        k = np.searchsorted(t_pub, t_sc, side="right") - 1
        ok = k >= 0
        kk = np.maximum(k, 0)
        rel = np.where(ok, t_sample[kk] - t_sc, RELATIVE_TIMESTAMP_INVALID)
        mag = np.where(ok[:, None], m[kk], 0.0)
    values = {"magnetometer_timestamp_relative": rel}
    values.update({f"magnetometer_ga[{i}]": mag[:, i] for i in range(3)})
    _add_fields(ulog, "sensor_combined", "accelerometer_integral_dt",
                [("int32_t", 0, "magnetometer_timestamp_relative"), ("float", 3, "magnetometer_ga")], values)
    _drop(ulog, "vehicle_magnetometer")


def _bias_into_estimator_states(ulog, version, predict_us=None, delta_angle=False) -> None:
    """Layout (b): estimator_states rebuilt at estimator_sensor_bias's samples with states[10..12] the
    bias (x EKF2_PREDICT_US when ``delta_angle``), the other states and covariances from the log's own
    estimator_states (latest sample at or before), estimator_sensor_bias removed; ``version`` the
    ver_sw_release to set (None: none in the log)."""
    b, st = ulog.get_dataset("estimator_sensor_bias"), ulog.get_dataset("estimator_states")
    tb = np.asarray(b.data["timestamp"], dtype=np.int64)
    k = np.maximum(np.searchsorted(np.asarray(st.data["timestamp"], dtype=np.int64), tb, side="right") - 1, 0)
    new = {name: np.asarray(arr)[k].copy() for name, arr in st.data.items()}
    new["timestamp"] = np.asarray(b.data["timestamp"]).copy()
    new["timestamp_sample"] = np.asarray(b.data["timestamp_sample"]).copy()
    if predict_us is not None:
        ulog.initial_parameters["EKF2_PREDICT_US"] = int(predict_us)
    period_s = ulog.initial_parameters.get("EKF2_PREDICT_US", 10000) * 1e-6
    for i in range(3):
        g = np.asarray(b.data[f"gyro_bias[{i}]"], dtype=float)
        new[f"states[{10 + i}]"] = (g * period_s if delta_angle else g).astype(np.float32)
    st.data = new
    if version is None:
        del ulog.msg_info_dict["ver_sw_release"]
    else:
        ulog.msg_info_dict["ver_sw_release"] = int(version)
    _drop(ulog, "estimator_sensor_bias")


def _import(ulog, folder: Path, name: str):
    """Write ``ulog`` as ``name``.ulg, import it (read_px4 + write_imported), read the contract log back."""
    from logs.importers import write_imported
    from logs.importers.px4 import read_px4, read_reference
    from logs.reader import read_log
    ulg, mcap = folder / f"{name}.ulg", folder / f"{name}.mcap"
    ulog.write_ulog(str(ulg))         # write_ulog opens a str; anything else is taken for an open file
    imp = read_px4(ulg)
    write_imported(mcap, imp, source_path=str(ulg))
    return imp, read_log(mcap), read_reference(mcap), ulg, mcap


@pytest.fixture(scope="module")
def layouts(tmp_path_factory):
    _need(SRC)
    d = tmp_path_factory.mktemp("px4_old")
    before = SRC.read_bytes()
    out = {"original": _import(_load(), d, "original")}
    for how in ("interp", "hold"):
        u = _load()
        _mag_into_sensor_combined(u, how)
        out[f"mag_{how}"] = _import(u, d, f"mag_{how}")
    for name, kw in {"bias_v1_13": dict(version=V1_13_3, delta_angle=True),
                     "bias_v1_13_8ms": dict(version=V1_13_3, delta_angle=True, predict_us=8000),
                     "bias_v1_14": dict(version=V1_14_0),
                     "bias_no_version": dict(version=None)}.items():
        u = _load()
        _bias_into_estimator_states(u, **kw)
        out[name] = _import(u, d, name)
    u = _load()                        # the log's own v1.15 estimator_states, nothing synthesised
    _drop(u, "estimator_sensor_bias")
    out["bias_v1_15_real"] = _import(u, d, "bias_v1_15_real")
    assert SRC.read_bytes() == before
    return out


# ----------------------------------------------------------------------------- the files are what we say

def test_the_written_files_have_the_old_layouts(layouts):
    from pyulog import ULog
    from logs.importers.px4 import _version
    from logs.importers.px4 import read_px4
    # an unedited copy imports to the very same arrays: pyulog's writer loses nothing we read
    imp0 = layouts["original"][0]
    copy = read_px4(layouts["original"][3])
    for k in ("gyro_t_ns", "omega_body_rad_s", "accel_body_m_s2", "mag_t_ns", "b_body_T"):
        assert np.array_equal(getattr(imp0.meas, k), getattr(copy.meas, k)), k
    assert {k: v for k, v in imp0.record.items() if k != "source"} == \
        {k: v for k, v in read_px4(SRC).record.items() if k != "source"}
    sc0 = ULog(str(SRC), ["sensor_combined"]).get_dataset("sensor_combined")
    assert set(np.diff(sc0.data["timestamp"].astype(np.int64))) == {SC_PERIOD_US}
    for how in ("interp", "hold"):
        u = ULog(str(layouts[f"mag_{how}"][3]))
        assert "vehicle_magnetometer" not in {d.name for d in u.data_list}
        names = [f[2] for f in u.message_formats["sensor_combined"].fields]
        assert names[names.index("accelerometer_integral_dt") + 1:][:2] == ["magnetometer_timestamp_relative",
                                                                           "magnetometer_ga"]
        assert "magnetometer_ga[2]" in u.get_dataset("sensor_combined").data
    for name, ver in (("bias_v1_13", (1, 13)), ("bias_v1_14", (1, 14)), ("bias_v1_15_real", (1, 15))):
        u = ULog(str(layouts[name][3]))
        assert "estimator_sensor_bias" not in {d.name for d in u.data_list}
        assert "states[12]" in u.get_dataset("estimator_states").data
        assert _version(u) == ver
    assert ULog(str(layouts["bias_v1_13_8ms"][3])).initial_parameters["EKF2_PREDICT_US"] == 8000
    assert _version(ULog(str(layouts["bias_no_version"][3]))) is None


# ----------------------------------------------------------------------------- (a) magnetometer in sensor_combined

def test_magnetometer_from_sensor_combined_interpolated(layouts):
    imp0, meas0 = layouts["original"][:2]
    imp, meas = layouts["mag_interp"][:2]
    assert imp0.record["mag_topic"] == "vehicle_magnetometer"
    assert imp.record["mag_topic"] == "sensor_combined.magnetometer_ga (old log)"
    assert imp.record["mag_dropped_not_increasing"] == "0"
    # one sample per sensor_combined message inside the magnetometer's span; the rows marked
    # RELATIVE_TIMESTAMP_INVALID (before the first, after the last sample) are dropped
    t_want = meas0.gyro_t_ns + INTERP_REL_US * 1000
    inside = (t_want >= meas0.mag_t_ns[0]) & (t_want <= meas0.mag_t_ns[-1])
    assert np.array_equal(meas.mag_t_ns, t_want[inside])                 # the relative stamp is applied
    on_grid = np.isin(meas0.mag_t_ns, meas0.gyro_t_ns)                  # the grid claim (INTERP_REL_US)
    assert on_grid[meas0.mag_t_ns >= meas0.gyro_t_ns[0]].all()
    # at the original sample times (those inside the new series' span), re-interpolating the 4 ms grid
    # misses a sample only by the kink there: |error| = |slope after - slope before| * a * (h - a) / h
    # <= max|dB/dt| * h / 2 (h = 4 ms, a the sample's distance to the grid point before it; a = h/2
    # here, the worst case), plus float32 rounding of the stored gauss values
    rate = np.abs(np.diff(meas0.b_body_T, axis=0) / (np.diff(meas0.mag_t_ns)[:, None] * 1e-9)).max(axis=0)  # T/s
    sel = (meas0.mag_t_ns >= meas.mag_t_ns[0]) & (meas0.mag_t_ns <= meas.mag_t_ns[-1])
    B0, t0 = meas0.b_body_T[sel], meas0.mag_t_ns[sel]
    assert len(meas0.mag_t_ns) - sel.sum() <= 2
    bound = rate * SC_PERIOD_US * 1e-6 / 2 + 2 * FLOAT32_EPS * np.abs(B0).max(axis=0)
    B = np.array([np.interp(t0, meas.mag_t_ns, meas.b_body_T[:, i]) for i in range(3)]).T
    err = np.abs(B - B0).max(axis=0)
    print(f"\n(a) interp: max|dB/dt| {np.round(rate * 1e6, 1)} uT/s; max error at {sel.sum()} of "
          f"{len(sel)} original samples {np.round(err * 1e9, 2)} nT, bound {np.round(bound * 1e9, 2)} nT; "
          f"|B| ~{np.median(np.linalg.norm(B0, axis=1)) * 1e6:.1f} uT")
    assert np.all(err <= bound), (err, bound)


def test_magnetometer_from_sensor_combined_held_as_old_px4_logged_it(layouts):
    imp0, meas0 = layouts["original"][:2]
    imp, meas = layouts["mag_hold"][:2]
    assert imp.record["mag_topic"] == "sensor_combined.magnetometer_ga (old log)"
    # each magnetometer sample repeats in ~17 sensor_combined messages (68 ms / 4 ms): all but the first
    # share its absolute stamp and are dropped; what is left is the original series from the sample
    # that was current at the first sensor_combined message on
    n_drop = int(imp.record["mag_dropped_not_increasing"])
    k0 = len(meas0.mag_t_ns) - len(meas.mag_t_ns)
    print(f"\n(a) hold: {len(meas.mag_t_ns)} samples kept of {len(meas.gyro_t_ns)} rows ({n_drop} repeats "
          f"dropped), the original has {len(meas0.mag_t_ns)} ({k0} published before the first gyro sample)")
    assert 0 <= k0 <= 2 and n_drop > 0.9 * len(meas.gyro_t_ns)
    assert np.array_equal(meas.mag_t_ns, meas0.mag_t_ns[k0:])
    assert np.array_equal(meas.b_body_T, meas0.b_body_T[k0:])         # float32 gauss both ways: exact


def _fusion_run(mcap: Path, out_dir: Path, capsys):
    from fusion.cli import main
    from logs.reader import read_fused
    out, js = out_dir / (mcap.stem + ".fused.mcap"), out_dir / (mcap.stem + ".json")
    rc = main(["run", str(mcap), "-o", str(out), "--estimator", "batch", "--keyframe-dt", "0.5",
               "--mag-model", "yaw", "--json", str(js)])
    _, err = capsys.readouterr()
    assert rc == 0, err
    return read_fused(out), json.loads(js.read_text())


def test_fusion_run_on_the_magnetometer_in_sensor_combined(layouts, tmp_path, capsys):
    """`fusion run --estimator batch --keyframe-dt 0.5 --mag-model yaw` on layout (a) against the original.

    hold carries the very same magnetometer samples: the same attitude, to rounding. interp carries 17
    times as many (one per sensor_combined message), and the estimator takes each as independent: the
    heading information is 17 times larger. With the magnetometer for heading only, the heading moves
    little; the tilt moves more, because the yaw factor's residual depends on the tilt whenever the body
    is tilted, and 17-fold weight lets it pull against gravity. The control experiment: the interp
    series cut back to every 17th sample (the original rate) gives the original's attitude again, so
    the difference is the sample count (how the data are weighted), not the importer's values or times."""
    from fusion.estimators import EstimatorConfig, get_estimator
    from fusion.metrics import tilt_heading_deg
    est0, s0 = _fusion_run(layouts["original"][4], tmp_path, capsys)
    res, lines = {}, []
    for how in ("hold", "interp"):
        est, s = _fusion_run(layouts[f"mag_{how}"][4], tmp_path, capsys)
        assert np.array_equal(est.t_ns, est0.t_ns)
        tilt, dh, whole, inside = tilt_heading_deg(est, est0.t_ns, est0.q_ref_body_wxyz, "ned")
        assert inside.all()
        res[how] = (_rms(tilt), _rms(dh), float(whole.max()))
        lines.append(f"(a) {how}: fusion run batch vs the original, {len(whole)} keyframes: tilt RMS {res[how][0]:.4f}, "
                     f"heading RMS {res[how][1]:.4f}, whole rotation max {res[how][2]:.4f} deg; magnetometer "
                     f"samples used {s['diagnostics']['counts']['mag_used']} (original "
                     f"{s0['diagnostics']['counts']['mag_used']})")
    # the control experiment (in Python, the same settings for both)
    meas0, meas = layouts["original"][1], layouts["mag_interp"][1]
    cfg = EstimatorConfig(frame="ned", keyframe_dt_s=0.5, mag_model="yaw")
    e0 = get_estimator("batch")(meas0, cfg)
    step = round(len(meas.mag_t_ns) / len(meas0.mag_t_ns))
    cut = dataclasses.replace(meas, mag_t_ns=meas.mag_t_ns[::step], b_body_T=meas.b_body_T[::step])
    tilt, dh, whole, _ = tilt_heading_deg(get_estimator("batch")(cut, cfg), e0.t_ns, e0.q_ref_body_wxyz, "ned")
    lines.append(f"(a) interp cut to every {step}th sample ({len(cut.mag_t_ns)}): tilt RMS {_rms(tilt):.4f}, heading "
                 f"RMS {_rms(dh):.4f}, whole rotation max {whole.max():.4f} deg")
    with capsys.disabled():
        print("\n" + "\n".join(lines))
    assert res["hold"][2] <= BOUND_RUN_HOLD_DEG
    assert res["interp"][0] < BOUND_RUN_INTERP_TILT_RMS_DEG and res["interp"][1] < BOUND_RUN_INTERP_HEADING_RMS_DEG
    assert res["interp"][2] < BOUND_RUN_INTERP_MAX_DEG
    assert whole.max() < BOUND_RUN_CUT_MAX_DEG


def _rms(x) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


# ----------------------------------------------------------------------------- (b) bias in estimator_states

def _bias0(layouts):
    return layouts["original"][2]["gyro_bias"]


@pytest.mark.parametrize("name", ["bias_v1_13", "bias_v1_13_8ms", "bias_v1_14", "bias_no_version"])
def test_gyro_bias_from_estimator_states(layouts, name):
    """The synthesised states hold the original estimator_sensor_bias at its own stamps: after the
    importer's conversion the reference must be the original's, up to float32 rounding (the delta angle
    is stored in float32: relative error <= 2 eps of the bias, plus the division)."""
    imp0 = layouts["original"][0]
    imp, _, ref = layouts[name][:3]
    assert imp0.record["px4_gyro_bias"] == "estimator_sensor_bias.gyro_bias (rad/s)"
    t0, b0 = _bias0(layouts)
    t, b = ref["gyro_bias"]
    assert np.array_equal(t, t0)
    err = np.abs(b - b0).max(axis=0)
    rel = (np.abs(b - b0) / np.maximum(np.abs(b0), 1e-12)).max()
    print(f"\n(b) {name}: {imp.record['px4_gyro_bias']}; max |diff| {err} rad/s, max relative {rel:.2e}")
    assert rel <= 4 * FLOAT32_EPS
    unit_warnings = [w for w in imp.warnings if "ver_sw_release" in w]
    if name == "bias_v1_14":
        assert imp.record["px4_gyro_bias"] == "estimator_states.states[10:13] (rad/s, EKF2 v1.14 and later)"
        assert not unit_warnings
    elif name == "bias_no_version":
        # no version, no way to tell the unit: rad/s is assumed, and said so (a pre-1.14 log read this
        # way would give a bias 1/EKF2_PREDICT_US ~ 100 times too small)
        assert "taken as rad/s" in imp.record["px4_gyro_bias"] and "unknown" in imp.record["px4_gyro_bias"]
        assert len(unit_warnings) == 1
    else:
        period = "0.008" if name.endswith("8ms") else "0.01"
        assert imp.record["px4_gyro_bias"].startswith(f"estimator_states.states[10:13] / {period} s")
        assert "log v1.13" in imp.record["px4_gyro_bias"] and not unit_warnings


def test_gyro_bias_from_the_logs_own_estimator_states(layouts):
    """No synthesis: the v1.15 log's estimator_states (1 Hz) against its estimator_sensor_bias (published
    on change). Both are EKF2's gyro-bias state, so they agree up to the bias's motion between their
    stamps; a units slip of the pre-1.14 kind would be a factor 100 (EKF2_PREDICT_US = 10 ms)."""
    imp, _, ref = layouts["bias_v1_15_real"][:3]
    assert imp.record["px4_gyro_bias"] == "estimator_states.states[10:13] (rad/s, EKF2 v1.14 and later)"
    t0, b0 = _bias0(layouts)
    t, b = ref["gyro_bias"]
    b0_at = np.array([np.interp(t, t0, b0[:, i]) for i in range(3)]).T
    diff = np.abs(b - b0_at).max(axis=0)
    scale = float(np.sum(b * b0_at) / np.sum(b0_at * b0_at))      # least-squares b ~ scale * b0
    step = np.abs(np.diff(b0, axis=0)).max(axis=0)                 # the largest change between publications
    print(f"\n(b) v1.15 own estimator_states: {len(t)} samples, max |diff| {np.round(diff * 1e6, 1)} urad/s "
          f"(largest step of estimator_sensor_bias {np.round(step * 1e6, 1)} urad/s), scale {scale:.3f}")
    assert np.all(diff <= step)
    assert 0.8 < scale < 1.25
