"""The magnetometer calibration file (``fusion-mag-calibration/1``, JSON), written by ``fusion calibrate-mag``
and read by ``--mag-calibration``: the fields of ``fusion.calibrate.MagCalibration`` (the model and its
fit live there).

One JSON object::

    {"format": "fusion-mag-calibration/1", "model": "full" | "hard-iron", "reference": "igrf" | "median",
     "hard_iron_T": [hx, hy, hz], "soft_iron_inv": [[3 numbers] x 3],
     "residual_before_T": ..., "residual_after_T": ..., "coverage": ..., "samples": ..., "source": "...",
     "equation": "b_cal = soft_iron_inv @ (b_meas - hard_iron_T)"}

Reading checks the format, the shapes (3,) and (3, 3), finite values, an invertible ``soft_iron_inv`` and
a hard iron in tesla (|h| < 0.01 T), and raises ``ConfigError`` naming the file, what was expected and
what arrived. Writing is atomic (``fusion.atomic``).
"""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from fusion.atomic import atomic_write_text
from fusion.errors import ConfigError

FORMAT = "fusion-mag-calibration/1"


def calibration_dict(cal) -> dict:
    """The JSON object of a ``MagCalibration``."""
    return {"format": FORMAT, "model": cal.model, "reference": cal.reference,
            "hard_iron_T": [float(v) for v in cal.hard_iron_T],
            "soft_iron_inv": [[float(v) for v in row] for row in cal.soft_iron_inv],
            "residual_before_T": cal.residual_before_T, "residual_after_T": cal.residual_after_T,
            "coverage": cal.coverage, "samples": cal.samples, "source": cal.source,
            "equation": "b_cal = soft_iron_inv @ (b_meas - hard_iron_T)"}


def calibration_fields(d: dict, path: str = "calibration") -> dict:
    """The validated ``MagCalibration`` fields of a calibration JSON object (module docstring)."""
    try:
        if d.get("format") != FORMAT:
            raise ConfigError(f"{path}: expected format {FORMAT!r}, got {d.get('format')!r}")
        h = np.asarray(d["hard_iron_T"], dtype=float)
        A = np.asarray(d["soft_iron_inv"], dtype=float)
    except (KeyError, TypeError, ValueError) as exc:
        raise ConfigError(f"{path}: expected keys 'hard_iron_T' (3 numbers) and 'soft_iron_inv' (3x3), got "
                          f"{exc.__class__.__name__}: {exc}") from None
    if h.shape != (3,) or A.shape != (3, 3) or not (np.all(np.isfinite(h)) and np.all(np.isfinite(A))):
        raise ConfigError(f"{path}: expected hard_iron_T shape (3,) and soft_iron_inv (3, 3), finite, got "
                          f"{h.shape} and {A.shape}")
    if abs(np.linalg.det(A)) < 1e-12:
        raise ConfigError(f"{path}: soft_iron_inv must be invertible, got det {np.linalg.det(A):.3g}")
    if np.any(np.abs(h) > 1e-2):
        raise ConfigError(f"{path}: hard_iron_T: expected tesla (|h| < 0.01 T), got {h.tolist()}")
    return dict(hard_iron_T=h, soft_iron_inv=A, model=str(d.get("model", "full")),
                reference=str(d.get("reference", "")), residual_before_T=float(d.get("residual_before_T", "nan")),
                residual_after_T=float(d.get("residual_after_T", "nan")), coverage=float(d.get("coverage", "nan")),
                samples=int(d.get("samples", 0)), source=str(d.get("source", "")))


def read_calibration_fields(path) -> dict:
    """The validated ``MagCalibration`` fields of the calibration file at ``path``."""
    name = os.fspath(path)
    if not os.path.exists(name):
        raise ConfigError(f"--mag-calibration {name}: expected a calibration JSON file, got no such file")
    try:
        d = json.loads(Path(name).read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"--mag-calibration {name}: expected JSON, got {exc}") from None
    if not isinstance(d, dict):
        raise ConfigError(f"--mag-calibration {name}: expected a JSON object, got {type(d).__name__}")
    return calibration_fields(d, name)


def save_mag_calibration(path, cal) -> None:
    """Write ``cal`` (a ``MagCalibration``) as a calibration file, atomically (``fusion.atomic``)."""
    atomic_write_text(path, json.dumps(calibration_dict(cal), indent=2) + "\n", "-o")
