"""The gyro calibration state of a run in the summary (text and JSON): each of the 9 (+1) numbers of
``factors/gyro_calibration.py``'s C(0) with its 1-sigma from the marginals, flagged unobservable when the
motion did not excite it. Its own module (not fusion/report.py, which plots through fusion.metrics): the
summary (fusion.metrics) calls it, and nothing here imports back.
"""
from __future__ import annotations


def calibration_summary(diagnostics: dict) -> dict | None:
    """The gyro calibration state of a run (fusion/estimators/calib_point.calibration_diagnostics) for the summary:
    each of the 9 (+1) numbers in display units (scale and cross-axis in %, 1 % = 0.01 rad = 0.573 deg of
    axis misalignment; time offset in ms) with its 1-sigma from the marginals, its prior sigma, and
    "unobservable" when the posterior sigma is not below ``shrink_threshold`` x the prior sigma (the
    motion did not excite it: the number is the prior's, not the data's). None without the state."""
    cal = (diagnostics or {}).get("gyro_calibration")
    if cal is None:
        return None
    rows = []
    for c in cal["components"]:
        k, unit = (1e3, "ms") if c["name"] == "time_offset_s" else (100.0, "%")
        name = "time_offset" if c["name"] == "time_offset_s" else c["name"]
        status = ("not estimated" if not c["estimated"] else "observable" if c["observable"] else "unobservable")
        rows.append({"name": name, "value": c["value"] * k, "sigma": c["sigma"] * k,
                     "prior_sigma": c["prior_sigma"] * k, "unit": unit, "status": status,
                     "sigma_over_prior": c["sigma"] / c["prior_sigma"]})
    out_note = {"note": cal["note"]} if cal.get("note") else {}
    return {**out_note, "components": rows, "shrink_threshold": cal["shrink_threshold"],
            "convention": "corrections: omega_calibrated = (I + M) omega_measured - bias; a gyro reading 1 % high "
                          "has scale -1 %; time offset: gyro stamps lag the magnetometer's by it",
            "correction_matrix": cal["correction_matrix"]}


def calibration_rows(s: dict) -> list[tuple[str, str]]:
    """The summary's gyro calibration lines (``calibration_summary``) as (label, text) rows."""
    cal = s.get("gyro_calibration")
    if not cal:
        return []
    rows = [("gyro calibration", f"corrections with 1-sigma (marginals); unobservable: sigma > "
                                 f"{cal['shrink_threshold']:g} x prior")]
    if cal.get("note"):
        rows.append(("  note", cal["note"]))
    for c in cal["components"]:
        rows.append((f"  {c['name']} [{c['unit']}]", f"{c['value']:+.3f} +- {c['sigma']:.3f} (prior {c['prior_sigma']:.3g}, "
                                                       f"sigma/prior {c['sigma_over_prior']:.2f}) {c['status']}"))
    return rows
