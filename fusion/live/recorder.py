"""Recorders: the estimates of a live session as a fused MCAP (in memory, or streamed with bounded memory)."""
from __future__ import annotations

import os
from typing import Optional

import numpy as np

from fusion.errors import ConfigError
from fusion.live.estimator import Update
from fusion.live.problem import _Tail


class Recorder:
    """Keeps every update and its diagnostic rows (``LiveSession.extras_of``) and writes them with
    ``logs.writer.write_fused`` (atomic) at the end: the topics the Foxglove stream published."""

    def __init__(self, path: str, estimator: str, frame: str):
        target = os.path.abspath(os.fspath(path))
        if not os.path.isdir(os.path.dirname(target)):
            raise ConfigError(f"--record {path}: expected an existing output folder, got none at "
                              f"{os.path.dirname(target)}")
        if os.path.isdir(target):
            raise ConfigError(f"--record {path}: expected a file path, got a directory")
        self.path, self.estimator, self.frame = os.fspath(path), estimator, frame
        self._t = _Tail((), np.int64)
        self._q = _Tail((4,))
        self._b = _Tail((3,))
        self._P = _Tail((3, 3))
        self._Pb = _Tail((3, 3))
        self._w = _Tail((3,))
        self._extras = None

    @property
    def epochs(self) -> int:
        return self._t.end

    def on_update(self, upd: Update, session) -> None:
        self._t.append([upd.t_ns])
        self._q.append(upd.q_ref_body_wxyz)
        self._b.append(upd.gyro_bias_body_rad_s)
        self._P.append(upd.cov_att_ref_rad2)
        self._Pb.append(upd.cov_bias_rad2_s2)
        self._w.append(upd.omega_body_rad_s)
        if self._extras is None:
            from fusion.output_extras import ExtrasRows
            self._extras = ExtrasRows(session.config.mag_sigma_T)
        self._extras.append(session.extras_of(upd))

    def extras(self):
        return None if self._extras is None else self._extras.extras()

    def on_tick(self, session) -> None:
        pass

    def estimate(self):
        from fusion.types import Estimate
        return Estimate(estimator=self.estimator, frame=self.frame, t_ns=self._t.array().copy(),
                        q_ref_body_wxyz=self._q.array().copy(), gyro_bias_body_rad_s=self._b.array().copy(),
                        cov_att_rad2=self._P.array().copy(), cov_bias_rad2_s2=self._Pb.array().copy(),
                        omega_body_rad_s=self._w.array().copy(), diagnostics={"live": True})

    def close(self) -> Optional[str]:
        """Write the file; None (and nothing written) when there is no estimate yet."""
        if self.epochs == 0:
            return None
        from logs.writer import write_fused
        write_fused(self.path, self.estimate(), extras=self.extras())
        return self.path


class StreamingRecorder:
    """``fusion.live.Recorder``'s job without its history: each update goes to a
    ``logs.writer.FusedStreamWriter`` (chunks every hour of keyframes; atomic rename at ``close``)."""

    def __init__(self, path: str, estimator: str, frame: str):
        from logs.writer import FusedStreamWriter
        self.path = path
        self._w = FusedStreamWriter(path, estimator, frame)

    @property
    def epochs(self) -> int:
        return self._w.epochs

    def on_update(self, upd, session) -> None:
        self._w.append(upd.t_ns, upd.q_ref_body_wxyz, upd.gyro_bias_body_rad_s, upd.cov_att_ref_rad2,
                       upd.cov_bias_rad2_s2, upd.omega_body_rad_s)

    def on_tick(self, session) -> None:
        pass

    def close(self) -> Optional[str]:
        """Finish the file; None (and nothing left) when there is no estimate."""
        if self._w.epochs == 0:
            self._w.abort()
            return None
        return self._w.close()

    def abort(self) -> None:
        self._w.abort()
