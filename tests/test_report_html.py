"""``fusion report`` (self-contained HTML, size bound, every plot has data, opens in headless Chromium) and
``fusion layout`` (every topic, field and frame it names exists in a fused file), and the diagnostic topics
of a fused file (attitude error, magnetometer residual)."""
from __future__ import annotations

import copy
import json
import os
import re
import subprocess
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import main as cli_main
from fusion.foxglove_layout import layout
from logs.mcap_walk import scan_mcap
from logs.topics import decode_topic
from tests.layout_check import check_file

CHROMIUM = "/usr/bin/chromium"
ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def fused(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("report")
    log = d / "orbit.mcap"
    assert cli_main(["simulate", "--scenario", "orbit", "--duration", "300", "--seed", "2", "-o", str(log)]) == 0
    out = d / "orbit.fused.mcap"
    assert cli_main(["run", str(log), "--estimator", "fixed-lag", "-o", str(out), "--report"]) == 0
    return out


def test_report_is_self_contained_and_every_plot_has_data(fused):
    page = fused.with_suffix(".html").read_text()
    assert not re.search(r"""(src|href)\s*=\s*["']?\s*(https?:)?//""", page, re.I), "a network reference"
    assert "<script" not in page and "@import" not in page
    assert not re.search(r"url\((?!#)", page), "a url() that is not a fragment of the page itself"
    figs = re.findall(r'<figure class="plot" data-points="(\d+)">(.*?)</figure>', page, re.S)
    assert len(figs) == 4                       # error vs truth, attitude sigma, bias, magnetometer
    for n, body in figs:
        assert int(n) > 100                     # 300 s at 1 s keyframes: ~300 epochs a series
        paths = re.findall(r'<path d="([^"]+)"', body)
        # a drawn series has tens of vertices; axes, ticks and legend boxes have at most 5
        assert max(len(re.findall(r"[ML] ", p)) for p in paths) >= 50, "a figure without a drawn series"
    for text in ("Run summary", "Observability.", "sha256", "sensor_profile", "ARW / sqrt(T)"):
        assert text in page
    # /fusion/imu has a row per gyro sample (100 Hz); the page summarises the run's own epochs (1 s)
    from fusion.html_report import at_epochs
    from logs.reader import read_fused
    est = read_fused(fused)
    ep = at_epochs(est)
    np.testing.assert_array_equal(ep.t_ns, est.diagnostics["epoch_t_ns"])
    assert len(est.t_ns) > 50 * len(ep.t_ns) and f"{len(ep.t_ns)} epochs" in page


def test_report_of_a_one_hour_run_stays_under_5_mib(tmp_path):
    from fusion.frames import rotation_to_quat_wxyz
    from fusion.html_report import MAX_POINTS
    from fusion.metrics import truth_attitude_at
    from fusion.simulate import simulate
    from fusion.types import Estimate
    from logs.writer import write_fused, write_log
    meas = simulate("orbit", duration_s=3600.0, seed=1, gyro_rate_hz=20.0, mag_rate_hz=10.0)
    log = tmp_path / "hour.mcap"
    write_log(log, meas)
    # an estimate at every magnetometer epoch (36 000, ten times the 1 s keyframes) and, as `fusion run`
    # writes, /fusion/imu at every gyro sample (72 000 rows): the decimation after reading bounds both
    tr = meas.truth

    def est_at(t_ns, q):
        n = len(t_ns)
        return Estimate(estimator="test", frame=tr.frame, t_ns=t_ns, q_ref_body_wxyz=q,
                        gyro_bias_body_rad_s=np.zeros((n, 3)), cov_att_rad2=np.tile(np.eye(3) * 1e-6, (n, 1, 1)),
                        cov_bias_rad2_s2=np.tile(np.eye(3) * 1e-10, (n, 1, 1)), omega_body_rad_s=None, diagnostics={})
    est = est_at(tr.attitude_t_ns, tr.q_ref_body_wxyz)
    inside = (meas.gyro_t_ns >= tr.attitude_t_ns[0]) & (meas.gyro_t_ns <= tr.attitude_t_ns[-1])
    t_dense = meas.gyro_t_ns[inside]
    dense = est_at(t_dense, rotation_to_quat_wxyz(truth_attitude_at(tr, t_dense)[0]))
    fused = tmp_path / "hour.fused.mcap"
    write_fused(fused, est, copy_from=str(log), dense=dense)
    out = tmp_path / "hour.html"
    assert cli_main(["report", str(fused), "-o", str(out)]) == 0
    size = out.stat().st_size
    assert size <= 5 * 2**20, size
    page = out.read_text()
    assert max(int(x) for x in re.findall(r'data-points="(\d+)"', page)) <= 2 * MAX_POINTS
    assert f"{len(est.t_ns)} epochs" in page       # summarised at the estimator's epochs, not the dense rows


@pytest.mark.skipif(not os.path.exists(CHROMIUM), reason=f"{CHROMIUM} absent (apt-get install chromium; .ci/run does)")
def test_report_opens_in_headless_chromium(fused, tmp_path):
    page = fused.with_suffix(".html")
    base = [CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
            "--disable-component-update", "--disable-sync", "--no-first-run", f"--user-data-dir={tmp_path / 'profile'}",
            "--enable-logging=stderr", "--v=0", "--hide-scrollbars", "--window-size=1100,2400"]
    shot = tmp_path / "shot.png"
    r = subprocess.run(base + [f"--screenshot={shot}", page.as_uri()], capture_output=True, text=True, timeout=120)
    dom = subprocess.run(base + ["--dump-dom", page.as_uri()], capture_output=True, text=True, timeout=120)
    console = [ln for ln in (r.stderr + dom.stderr).splitlines() if "CONSOLE" in ln]
    assert console == [], console               # no console message at all (the page has no script)
    assert dom.stdout.count('<figure class="plot"') == 4 and dom.stdout.count("<svg") >= 4
    from PIL import Image
    img = np.asarray(Image.open(shot).convert("L"), dtype=float)
    # not blank: a white page with text and plots has many non-white pixels and a wide grey spread
    assert (img < 200).mean() > 0.02 and img.std() > 20, ((img < 200).mean(), img.std())


def test_layout_names_only_topics_and_fields_of_a_fused_file(fused, tmp_path):
    out = tmp_path / "layout.json"
    assert cli_main(["layout", "-o", str(out)]) == 0
    lay = json.loads(out.read_text())
    assert lay == json.loads((ROOT / "examples" / "satfusion-layout.json").read_text())   # the committed copy
    assert lay == layout("eci")
    check_file(fused, lay, "eci", truth=True)


def test_layout_check_fails_on_a_missing_topic_field_or_frame(fused):
    lay = layout("eci")
    bad_field = copy.deepcopy(lay)
    bad_field["configById"]["Plot!magres"]["paths"][0]["value"] = "/fusion/mag_residual.residual_norm_nT"
    bad_topic = copy.deepcopy(lay)
    bad_topic["configById"]["Plot!atterr"]["paths"][0]["value"] = "/truth/attitude_error.angle_deg"
    bad_frame = copy.deepcopy(lay)
    bad_frame["configById"]["3D!satfusion"]["transforms"]["frame:sensor"] = {"visible": True}
    for bad in (bad_field, bad_topic, bad_frame):
        with pytest.raises(AssertionError):
            check_file(fused, bad, "eci", truth=True)
    with pytest.raises(AssertionError):
        check_file(fused, lay, "ned", truth=True)


def test_fused_diagnostics_against_truth_and_the_field_model(fused):
    """/fusion/attitude_error is the estimate against /truth/attitude; /fusion/mag_residual is
    measured minus predicted with the field the estimator used, and its size is the sensor's noise."""
    from scipy.spatial.transform import Rotation, Slerp

    from fusion.estimators.setup import RunOptions, resolve as resolve_setup
    from fusion.metrics import truth_attitude_at
    from logs.reader import read_fused, read_log
    scan = scan_mcap(fused)
    topics = scan.topics()
    est, meas = read_fused(fused), read_log(fused)
    err = decode_topic(scan, "/fusion/attitude_error", topics["/fusion/attitude_error"][0].schema_name, "t")
    R_true, _ = truth_attitude_at(meas.truth, err["stamp_ns"])
    sl = Slerp(est.t_ns.astype(float), Rotation.from_quat(est.q_ref_body_wxyz[:, [1, 2, 3, 0]]))
    e = (sl(err["stamp_ns"].astype(float)) * R_true.inv()).as_rotvec()
    # the rows are at the estimator's epochs, which are /fusion/imu rows: the same rotation to rounding
    np.testing.assert_allclose(err["rotation_vector_rad"], e, atol=1e-9)
    np.testing.assert_allclose(err["angle_rad"], np.linalg.norm(e, axis=1), atol=1e-9)
    np.testing.assert_allclose(err["angle_deg"], np.degrees(err["angle_rad"]), rtol=1e-12)
    late = err["stamp_ns"] > err["stamp_ns"][0] + 0.25 * (err["stamp_ns"][-1] - err["stamp_ns"][0])
    assert np.degrees(np.sqrt(np.mean(err["angle_rad"][late] ** 2))) < 1.0   # the run's summary: 0.30 deg RMS
    res = decode_topic(scan, "/fusion/mag_residual", topics["/fusion/mag_residual"][0].schema_name, "t")
    assert len(res["stamp_ns"]) > 0.9 * len(meas.mag_t_ns)   # every epoch the estimator used (a few gated)
    np.testing.assert_allclose(res["norm_tesla"], np.linalg.norm(res["residual_tesla"], axis=1), rtol=1e-12)
    config = resolve_setup(meas, RunOptions()).config
    np.testing.assert_allclose(res["normalized"], res["norm_tesla"] / config.mag_sigma_T, rtol=1e-12)
    # the simulated HMC5883L's noise is the config's sigma per axis: |r|^2 / sigma^2 is chi2(3), mean 3
    # (3.03 measured; the smoothed attitude fits these samples, so its error adds little); a sigma or a
    # field 20 % off moves the mean by a factor 1.44 (2.1 or 4.3), out of the band
    mean_chi2 = float(np.mean(res["normalized"][len(res["normalized"]) // 4:] ** 2))
    assert 2.0 < mean_chi2 < 4.5, mean_chi2
    # independent check at one epoch: the truth-free recomputation with the reference field at that stamp
    from fusion import field
    i = len(res["stamp_ns"]) // 2
    t_i = res["stamp_ns"][i:i + 1]
    m = int(np.searchsorted(meas.mag_t_ns, t_i[0]))
    assert meas.mag_t_ns[m] == t_i[0]
    b_ref = field.reference_field_T(meas, est.frame, t_i)[0]
    r = meas.b_body_T[m] - sl(float(t_i[0])).inv().apply(b_ref)
    np.testing.assert_allclose(res["residual_tesla"][i], r, atol=1e-12)   # T; slerp over /fusion/imu vs dense rows
