"""The ``fusion`` command end to end: simulate -> info -> run, and its one-line errors."""
from __future__ import annotations

import hashlib
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from fusion.cli import main

ROOT = Path(__file__).resolve().parents[1]


def _run(capsys, *argv) -> tuple[int, str, str]:
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


@pytest.fixture(scope="module")
def orbit_log(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("orbit")
    path = d / "orbit.mcap"
    assert main(["simulate", "--scenario", "orbit", "--duration", "300", "--seed", "3", "-o", str(path)]) == 0
    return path


def _sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_help_lists_subcommands():
    r = subprocess.run([sys.executable, "-m", "fusion", "--help"], capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 0
    for name in ("info", "field", "simulate", "run"):
        assert name in r.stdout


def test_field_json_keys(capsys):
    rc, out, _ = _run(capsys, "field", "--lat", "19.43", "--lon", "-99.13", "--alt-km", "2.24", "--date", "2026-06-01", "--json")
    assert rc == 0
    d = json.loads(out)
    for k in ("north_nT", "east_nT", "down_nT", "total_nT", "inclination_deg", "declination_deg"):
        assert k in d
    assert abs(np.hypot(np.hypot(d["north_nT"], d["east_nT"]), d["down_nT"]) - d["total_nT"]) < 1e-6


def test_simulate_is_bit_identical_for_a_seed(tmp_path, capsys):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for p in (a, b):
        assert main(["simulate", "--scenario", "lab-turn", "--seed", "9", "-o", str(p)]) == 0
    assert _sha(a) == _sha(b)


def test_info_json_and_units(orbit_log, capsys):
    rc, out, _ = _run(capsys, "info", str(orbit_log), "--json")
    assert rc == 0
    info = json.loads(out)
    # every number in the JSON carries its unit in its key (STYLE H2), or is a count
    unit_suffixes = ("_ns", "_s", "_hz", "_bytes", "_T", "_uT", "_rad_s")
    counts = {"count", "gaps", "duplicate_stamps", "nan_count", "gyro_saturated_count"}

    def numeric_keys(obj, key=""):
        if isinstance(obj, dict):
            return [k2 for k, v in obj.items() for k2 in numeric_keys(v, k)]
        if isinstance(obj, list):
            return [k2 for v in obj for k2 in numeric_keys(v, key)]
        return [key] if isinstance(obj, (int, float)) and not isinstance(obj, bool) else []

    keys = numeric_keys({k: v for k, v in info.items() if k != "metadata"})   # metadata: the log's own strings
    assert keys and all(k.endswith(unit_suffixes) or k in counts for k in keys), sorted(set(keys))
    # and the values are in those units: the orbit log is 300 s of a 100 Hz gyro and a 10 Hz magnetometer
    # (the simulator's defaults; 1e-9 relative is float rounding of the ns stamps)
    assert info["roles"]["gyro"] == "/imu" and info["roles"]["mag"] == "/mag"
    assert info["span"]["duration_s"] == pytest.approx(300.0, rel=1e-9)
    assert info["span"]["end_ns"] - info["span"]["start_ns"] == 300_000_000_000
    imu, mag = info["topics"]["/imu"], info["topics"]["/mag"]
    assert imu["rate_hz"] == pytest.approx(100.0, rel=1e-9) and imu["median_period_s"] == pytest.approx(0.01, rel=1e-9)
    assert mag["rate_hz"] == pytest.approx(10.0, rel=1e-9) and imu["count"] == 30_001
    u = info["units"]
    # the field in tesla and microtesla agree; at the simulated orbit's ~500 km IGRF gives 18-55 uT
    # (equator to pole), a unit slip (nT, gauss) would be off by 10^3 or more
    assert u["mag_median_uT"] == pytest.approx(u["mag_median_T"] * 1e6, rel=1e-12)
    assert 18.0 < u["mag_median_uT"] < 55.0
    # the body rate in rad/s: the orbit's slow tumble is a few deg/s (0.02-0.2 rad/s), not 57x that (deg/s)
    assert 0.02 < u["gyro_median_rad_s"] < 0.2


def test_run_writes_output_summary_and_keeps_input(orbit_log, tmp_path, capsys):
    before = _sha(orbit_log)
    out = tmp_path / "fused.mcap"
    js = tmp_path / "summary.json"
    rc, stdout, err = _run(capsys, "run", str(orbit_log), "-o", str(out), "--json", str(js))
    assert rc == 0, err
    assert _sha(orbit_log) == before                          # the input is never modified
    s = json.loads(js.read_text())
    assert s["estimator"] == "isam2" and s["frame"] == "eci"
    assert "accuracy" in s and s["accuracy"]["attitude_rms_deg"] < 1.0
    assert "observability" in s and "note" in s["observability"]
    from logs.reader import read_fused
    est = read_fused(str(out))
    # /fusion/imu holds an attitude at every gyro sample inside the estimate's span (10 ms apart), the
    # estimator's keyframes among them; the per-sample accuracy is in the summary
    assert len(est.t_ns) > 50 * s["epochs"] and np.all(np.diff(est.t_ns) == 10_000_000)
    assert s["accuracy_per_sample"]["attitude_rms_deg"] < 1.0
    assert "output:" in stdout


def test_error_truncated_file(orbit_log, tmp_path, capsys):
    bad = tmp_path / "cut.mcap"
    bad.write_bytes(orbit_log.read_bytes()[:200])
    rc, _, err = _run(capsys, "run", str(bad), "-o", str(tmp_path / "o.mcap"))
    assert rc == 2
    assert err.startswith("error: ") and err.count("\n") == 1 and "cut.mcap" in err


def test_error_not_an_mcap(tmp_path, capsys):
    bad = tmp_path / "x.mcap"
    bad.write_text("hello")
    rc, _, err = _run(capsys, "info", str(bad))
    assert rc == 2 and err.startswith("error: ") and "x.mcap" in err and err.count("\n") == 1


def test_error_missing_topic(orbit_log, tmp_path, capsys):
    rc, _, err = _run(capsys, "run", str(orbit_log), "--mag-topic", "/nope", "-o", str(tmp_path / "o.mcap"))
    assert rc == 2 and "/nope" in err and err.count("\n") == 1


def test_error_gauss_written_as_tesla(tmp_path, capsys):
    from fusion.simulate.scenarios import simulate
    from logs.writer import write_log
    import dataclasses
    meas = simulate("lab-turn", seed=2)
    meas = dataclasses.replace(meas, b_body_T=meas.b_body_T * 1e4)    # gauss values in a tesla field
    p = tmp_path / "gauss.mcap"
    write_log(str(p), meas)
    rc, _, err = _run(capsys, "run", str(p), "-o", str(tmp_path / "o.mcap"))
    assert rc == 2 and "gauss" in err and err.count("\n") == 1


def test_error_bad_arguments(capsys, tmp_path):
    rc, _, err = _run(capsys, "field", "--lat", "19", "--lon", "0", "--alt-km", "0", "--date", "yesterday")
    assert rc == 2 and "ISO date" in err
    rc, _, err = _run(capsys, "simulate", "--scenario", "mars", "-o", str(tmp_path / "m.mcap"))
    assert rc == 2 and "orbit" in err
    rc, _, err = _run(capsys, "run", str(tmp_path / "missing.mcap"))
    assert rc == 2 and "missing.mcap" in err


def test_run_prints_mekf_agreement_and_strict_fails_on_disagreement(orbit_log, tmp_path, capsys, monkeypatch):
    js = tmp_path / "s.json"
    rc, out, err = _run(capsys, "run", str(orbit_log), "-o", str(tmp_path / "f.mcap"), "--json", str(js), "--strict")
    assert rc == 0, err
    ag = json.loads(js.read_text())["mekf_agreement"]
    assert ag["max_sigma"] < 5.0 and "iSAM2 vs MEKF" in out
    import fusion.compare as compare
    fake = dict(ag, max_sigma=9.0)
    monkeypatch.setattr(compare, "mekf_agreement", lambda est, mekf: fake)
    rc, out, err = _run(capsys, "run", str(orbit_log), "-o", str(tmp_path / "g.mcap"), "--strict")
    assert rc == 2 and "disagree" in err and err.count("\n") == 1
    rc, out, err = _run(capsys, "run", str(orbit_log), "-o", str(tmp_path / "h.mcap"))
    assert rc == 0                                   # without --strict a disagreement is reported, not fatal


def test_compare_table_json_and_plots(orbit_log, tmp_path, capsys):
    js = tmp_path / "c.json"
    rc, out, err = _run(capsys, "compare", str(orbit_log), "--plots", str(tmp_path / "plots"), "--json", str(js))
    assert rc == 0, err
    d = json.loads(js.read_text())
    names = [r["estimator"] for r in d["rows"]]
    for n in ("isam2", "isam2 (filtered)", "fixed-lag", "batch", "mekf", "thesis-kf"):
        assert n in names
    thesis = next(r for r in d["rows"] if r["estimator"] == "thesis-kf")
    assert "not applicable" in thesis["error"]          # an eci orbit is outside the thesis filter's model
    for p in d["plots"]:
        assert Path(p).stat().st_size > 20_000            # a real figure, not an empty canvas
    isam = next(r for r in d["rows"] if r["estimator"] == "isam2 (filtered)")
    assert isam["mekf_within_3sigma"] >= 0.99
    # the per-sample CRLB column (fusion.bounds): smoothers against the smoothed bound, filters against the
    # filtered one, which is the larger (a filter sees only the past)
    by = {r["estimator"]: r for r in d["rows"]}
    assert by["isam2"]["crlb_kind"] == "smoothed" and by["mekf"]["crlb_kind"] == "filtered"
    assert by["isam2 (filtered)"]["crlb_kind"] == "filtered"
    assert by["mekf"]["crlb_att_rms_deg"] > by["isam2"]["crlb_att_rms_deg"]
    assert "x CRLB" in out


def test_characterize_noise_file_feeds_simulate_and_run(tmp_path, capsys):
    static = tmp_path / "static.mcap"
    assert main(["simulate", "--scenario", "lab-static", "--duration", "1200", "--seed", "4", "-o", str(static)]) == 0
    noise = tmp_path / "noise.yaml"
    rc, out, err = _run(capsys, "characterize", str(static), "--channel", "both", "--out", str(noise),
                        "--plot", str(tmp_path / "allan.png"), "--json", str(tmp_path / "ch.json"))
    assert rc == 0, err
    text = noise.read_text()
    for key in ("gyroscope_noise_density", "gyroscope_random_walk", "update_rate"):
        assert key in text
    assert (tmp_path / "allan_gyro.png").stat().st_size > 20_000
    from fusion.noise_file import read_noise_file
    nm = read_noise_file(str(noise))
    nd = nm.to_config_overrides()["gyro_noise_density_rad_s_sqrt_hz"]
    # the mpu6050's 0.005 deg/s/sqrt(Hz) recovered within 10 % from 20 minutes (Allan: ~1 % statistics,
    # minus the low-pass's ~1 % bend)
    assert abs(nd / np.deg2rad(0.005) - 1) < 0.1
    sim2 = tmp_path / "sim2.mcap"
    assert main(["simulate", "--scenario", "lab-turn", "--noise", str(noise), "-o", str(sim2)]) == 0
    js = tmp_path / "run.json"
    rc, out, err = _run(capsys, "run", str(sim2), "--noise", str(noise), "--no-check", "-o", str(tmp_path / "f.mcap"),
                        "--json", str(js))
    assert rc == 0, err
    # the noise file's numbers reached the run: the summary's model lists each with the file as its source
    import yaml
    nf = yaml.safe_load(text)
    model = {m["name"]: m for m in json.loads(js.read_text())["model"]}
    expect = {"gyro_noise_density": (np.rad2deg(nf["gyroscope_noise_density"]), "deg/s/sqrt(Hz)"),
              "gyro_bias_random_walk": (nf["gyroscope_random_walk"], "rad/s^2/sqrt(Hz)"),
              "mag_sigma": (nf["magnetometer_noise_sigma_T"] * 1e9, "nT")}
    for name, (value, unit) in expect.items():
        m = model[name]
        assert noise.name in m["source"] and m["unit"] == unit, m
        assert m["value"] == pytest.approx(value, rel=1e-12), m        # unit conversion only: float rounding


def test_every_estimation_flag_reaches_run_options():
    # the one place flags become RunOptions (fusion.cli.options.run_options): each flag of `run` and of
    # `live` lands in its field; a flag that is parsed but dropped would run another filter than asked
    from fusion.cli import build_parser
    from fusion.cli.options import run_options
    from fusion.estimators.setup import RunOptions
    args = build_parser().parse_args([
        "run", "x.mcap", "--frame", "enu", "--gyro", "bmi160", "--mag", "ak09911", "--noise", "n.yaml",
        "--noise-from-log", "--keyframe-dt", "0.5", "--lag", "7", "--keyframe-max-angle", "3", "--mag-model", "yaw",
        "--hard-iron", "--declination", "2.5", "--no-gravity", "--field-model", "local"])
    assert run_options(args) == RunOptions(
        frame="enu", gyro_profile="bmi160", mag_profile="ak09911", noise_file="n.yaml", noise_from_log=True,
        keyframe_dt_s=0.5, keyframe_max_angle_deg=3.0, lag_s=7.0, mag_model="yaw", hard_iron=True,
        declination_deg=2.5, gravity=False, field_model="local")
    assert run_options(build_parser().parse_args(["run", "x.mcap"])) == RunOptions()   # nothing said
    live = build_parser().parse_args(["live", "x.mcap", "--frame", "ned", "--gyro", "bmi160", "--mag", "ak09911",
                                      "--lag", "4", "--keyframe-dt", "0.1"])
    assert run_options(live) == RunOptions(frame="ned", gyro_profile="bmi160", mag_profile="ak09911", lag_s=4.0,
                                           keyframe_dt_s=0.1)


def test_nothing_below_the_cli_imports_it_or_argparse():
    # argparse and fusion.cli are the command line's alone: a module below it takes RunOptions and small
    # option dataclasses (the entry point fusion/__main__.py is the one importer outside fusion/cli/)
    import ast
    offenders = []
    for path in sorted((ROOT / "fusion").rglob("*.py")) + sorted((ROOT / "logs").rglob("*.py")) \
            + sorted((ROOT / "factors").rglob("*.py")):
        rel = path.relative_to(ROOT).as_posix()
        if rel.startswith("fusion/cli/") or rel == "fusion/__main__.py":
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            offenders += [f"{rel}: {n}" for n in names if n == "argparse" or n == "fusion.cli" or n.startswith("fusion.cli.")]
    assert not offenders, offenders


def test_tle_gives_an_orbit_to_a_log_that_carries_none(tmp_path, capsys):
    # another simulator's orbit log: gyro and magnetometer (and here the truth, to score), no orbit record, no
    # GNSS track. Without a position it is refused, naming --tle; with the orbit's TLE it runs exactly as the
    # same log carrying its orbit does (the same IGRF along the same orbit), in memory and streamed
    import dataclasses
    from fusion.simulate import simulate
    from logs.writer import write_log
    meas = simulate("orbit", duration_s=200.0, seed=4)
    tle = meas.orbit.tle_line1 + "|" + meas.orbit.tle_line2
    write_log(tmp_path / "own.mcap", dataclasses.replace(meas, gnss=None))        # its position: the orbit record
    write_log(tmp_path / "bare.mcap", dataclasses.replace(meas, orbit=None, gnss=None, notes={}))
    assert main(["run", str(tmp_path / "bare.mcap"), "-o", str(tmp_path / "x.mcap"), "--no-check"]) == 2
    err = capsys.readouterr().err
    assert "expected a position for the reference field" in err and "--tle" in err
    runs = {}
    for name, extra in (("own", []), ("bare", ["--tle", tle])):
        js = tmp_path / f"{name}.json"
        assert main(["run", str(tmp_path / f"{name}.mcap"), "-o", str(tmp_path / f"{name}.out.mcap"), "--no-check",
                     "--json", str(js)] + extra) == 0
        runs[name] = json.loads(js.read_text())
    assert runs["bare"]["accuracy"]["attitude_rms_deg"] == runs["own"]["accuracy"]["attitude_rms_deg"]
    assert runs["bare"]["gyro_bias_final_deg_h"] == runs["own"]["gyro_bias_final_deg_h"]
    assert main(["run", str(tmp_path / "bare.mcap"), "-o", str(tmp_path / "s.mcap"), "--estimator", "fixed-lag",
                 "--stream", "--tle", tle]) == 0
    capsys.readouterr()
    assert main(["run", str(tmp_path / "bare.mcap"), "-o", str(tmp_path / "y.mcap"), "--tle", "not a TLE"]) == 2
    assert "--tle: expected a file (or 'LINE1|LINE2') with two TLE lines, got 0 lines" in capsys.readouterr().err


def test_a_geostationary_log_isam2_says_unobservable_and_batch_fails_in_one_line(tmp_path, capsys):
    # IGRF at geostationary altitude (~100-250 nT) against a 200 nT magnetometer, no gravity: one field direction
    # that hardly moves in 2 min fixes two axes at best. isam2 runs and says so; batch's whole-log solve meets
    # a (nearly) indeterminate system, and says that in one line, naming what reports it instead
    from fusion.simulate import simulate
    from fusion.types import Orbit
    from logs.writer import write_log
    from tests.test_logs import GEO_TLE
    write_log(tmp_path / "geo.mcap", simulate("orbit", duration_s=120.0, seed=1, tle=Orbit(*GEO_TLE), anonymous=True))
    js = tmp_path / "geo.json"
    assert main(["run", str(tmp_path / "geo.mcap"), "-o", str(tmp_path / "a.mcap"), "--no-check", "--json", str(js)]) == 0
    s = json.loads(js.read_text())
    assert "NOT observable" in s["observability"]["note"]
    capsys.readouterr()
    rc = main(["run", str(tmp_path / "geo.mcap"), "-o", str(tmp_path / "b.mcap"), "--estimator", "batch"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and "unobservable" in err and "isam2 or mekf" in err, err
