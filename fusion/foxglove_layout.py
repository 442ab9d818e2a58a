"""``fusion layout -o satfusion-layout.json``: one Foxglove layout for a replay or a live serial session
(``fusion live --foxglove``), a ``fusion live --record`` file and ``fusion run``'s output alike: the
live stream publishes the fused file's topics with the same names, types and bytes
(``logs.writer.fused_messages``). Panels: a 3D panel following the reference frame with the frames
``body`` (the estimate) and ``body_truth`` (the truth) from ``/tf``, and Plot panels of the gyro bias
+- its sigma (``/fusion/gyro_bias``, ``/fusion/gyro_bias_sigma``, and the true bias ``/truth/gyro_bias``),
the attitude sigma about the reference axes (``/fusion/attitude_sigma_ref``), the magnetometer residual
norm (``/fusion/mag_residual.norm_tesla``) and the attitude error against truth
(``/fusion/attitude_error.angle_deg``). Foxglove: Layouts -> Import from file.

Every topic, field and frame named here exists in a fused file of a simulated log and in a recording of
a replay of it; without truth (a bench, a real log) those of ``TRUTH_TOPICS`` / ``TRUTH_FRAMES`` are
absent and their series stay empty (tests/test_report_html.py, tests/test_live.py check all three).
"""
from __future__ import annotations


def _plot(title: str, paths: list[tuple[str, str]]) -> dict:
    return {"title": title, "paths": [{"value": v, "enabled": True, "timestampMethod": "receiveTime", "label": label}
                                      for v, label in paths],
            "showXAxisLabels": True, "showYAxisLabels": True, "showLegend": True, "legendDisplay": "floating",
            "isSynced": True, "xAxisVal": "timestamp"}


TRUTH_TOPICS = ("/truth/gyro_bias", "/fusion/attitude_error")     # only with truth
TRUTH_FRAMES = ("body_truth",)
FRAMES = ("body",) + TRUTH_FRAMES


def layout(frame: str = "eci") -> dict:
    """The layout as a dict (Foxglove's layout JSON: ``configById`` panels and a ``layout`` mosaic)."""
    bias = [(f"/fusion/gyro_bias.vector.{a}", f"bias {a} [rad/s]") for a in "xyz"]
    bias += [(f"/fusion/gyro_bias_sigma.vector.{a}", f"sigma {a} [rad/s]") for a in "xyz"]
    bias += [(f"/truth/gyro_bias.vector.{a}", f"true bias {a} [rad/s]") for a in "xyz"]
    panels = {
        "3D!satfusion": {"followTf": frame, "followMode": "follow-pose",
                         "scene": {"transforms": {"showLabel": True, "axisScale": 1.0}},
                         "transforms": {f"frame:{f}": {"visible": True} for f in FRAMES},
                         "topics": {"/tf": {"visible": True}}, "layers": {}},
        "Plot!bias": _plot("gyro bias +- sigma (body)", bias),
        "Plot!attsigma": _plot(f"attitude sigma about the {frame} axes [rad]",
                               [(f"/fusion/attitude_sigma_ref.vector.{a}", f"sigma {a}") for a in "xyz"]),
        "Plot!magres": _plot("magnetometer residual |measured - predicted| [T]",
                             [("/fusion/mag_residual.norm_tesla", "|r| [T]")]),
        "Plot!atterr": _plot("attitude error against truth [deg]",
                             [("/fusion/attitude_error.angle_deg", "angle [deg]")]),
    }
    mosaic = {"direction": "row", "first": "3D!satfusion",
              "second": {"direction": "column",
                         "first": {"direction": "column", "first": "Plot!bias", "second": "Plot!attsigma"},
                         "second": {"direction": "column", "first": "Plot!magres", "second": "Plot!atterr"}},
              "splitPercentage": 45}
    return {"configById": panels, "globalVariables": {}, "userNodes": {}, "playbackConfig": {"speed": 1.0},
            "layout": mosaic}


def named_paths(lay: dict) -> list[str]:
    """Every message path the layout's plots name (``/topic.field.sub``)."""
    return [p["value"] for cfg in lay["configById"].values() for p in cfg.get("paths", [])]


def named_frames(lay: dict) -> list[str]:
    """The frames the 3D panel shows (``frame:<name>`` keys)."""
    return [k.split(":", 1)[1] for cfg in lay["configById"].values() for k in cfg.get("transforms", {})
            if k.startswith("frame:")]
