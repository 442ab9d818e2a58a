"""The recorder: the estimates of a live session (``fusion live --record``, ``fusion run --stream``) streamed
to a fused MCAP in bounded memory, with the diagnostic topics of ``fusion run``'s output."""
from __future__ import annotations

import os
from typing import Optional

import numpy as np

from fusion.errors import ConfigError
from fusion.live.estimator import Update


class Recorder:
    """Each update and its diagnostic rows (``LiveSession.extras_of``: /fusion/mag_residual,
    /fusion/attitude_error, /tf ``body_truth``, /truth/gyro_bias) go to a ``logs.writer.FusedStreamWriter``
    (chunks every hour of keyframes; nothing else is kept, so a day-long session records in the memory
    of an hour), and ``close`` renames the file into place (atomic). So a recording has the topics the
    Foxglove stream published and ``fusion run`` writes (tests/layout_check.py)."""

    def __init__(self, path: str, estimator: str, frame: str):
        from logs.writer import FusedStreamWriter
        target = os.path.abspath(os.fspath(path))
        if not os.path.isdir(os.path.dirname(target)):
            raise ConfigError(f"recording {path}: expected an existing output folder, got none at "
                              f"{os.path.dirname(target)}")
        if os.path.isdir(target):
            raise ConfigError(f"recording {path}: expected a file path, got a directory")
        self.path, self.estimator, self.frame = os.fspath(path), estimator, frame
        self._w = FusedStreamWriter(path, estimator, frame)
        self._samples: list = []             # per-sample rows since the last keyframe solution

    def on_samples(self, rows, session) -> None:
        """The per-sample estimates (``fusion.live.propagate``): written with the next keyframe solution."""
        self._samples.append((rows.t_ns, rows.q_ref_body_wxyz, rows.cov_att_ref_rad2, rows.omega_body_rad_s))

    def _write_samples(self) -> None:
        if self._samples:
            t, q, c, w = (np.concatenate(x) for x in zip(*self._samples))
            self._samples = []
            self._w.append_attitude_rows(t, q, c, w)

    @property
    def epochs(self) -> int:
        return self._w.epochs

    def on_update(self, upd: Update, session) -> None:
        """The keyframe solution (its epoch) and the per-sample rows before it (the writer keeps the
        solution's row at its own stamp, where the prediction was)."""
        self._write_samples()
        self._w.append(upd.t_ns, upd.q_ref_body_wxyz, upd.gyro_bias_body_rad_s, upd.cov_att_ref_rad2,
                       upd.cov_bias_rad2_s2, upd.omega_body_rad_s, extras=session.extras_of(upd))

    def on_tick(self, session) -> None:
        pass

    def close(self) -> Optional[str]:
        """Finish the file; None (and nothing left) when there is no estimate."""
        if self._w.epochs == 0:
            self._w.abort()
            return None
        self._write_samples()               # samples after the last solution (a stop before the final flush)
        return self._w.close()

    def abort(self) -> None:
        self._w.abort()
