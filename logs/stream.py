"""An input log read part by part in bounded memory (``LogStream``): ``read_log``'s decoding, ordering
and checks applied to parts, for a replay whose log does not fit in memory (``fusion.replay``).
"""
from __future__ import annotations

import mmap
import os
from dataclasses import dataclass
from typing import Iterator, Optional

import numpy as np

from fusion.errors import ConfigError, LogError
from fusion.gaps import gap_steps
from fusion.types import Measurements, Orbit, Site, Truth

from . import schemas as S
from .checks import MAX_GAPS_LISTED, check_units, gyro_rows, mag_rows, ordered_by_stamp
from .mcap_scan import McapScan
from .mcap_walk import open_input, walk_file_steps
from .reader import orbit_from_metadata, read_gnss, single_frame, site_from_metadata, xyzw_to_wxyz
from .topics import decode_topic, find_role_topic


@dataclass
class LogPart:
    """A slice of a log's sensor (and truth) samples, sorted by stamp, later than every earlier part's."""

    gyro_t_ns: np.ndarray
    omega_body_rad_s: np.ndarray
    accel_body_m_s2: Optional[np.ndarray]
    mag_t_ns: np.ndarray
    b_body_T: np.ndarray
    truth_t_ns: Optional[np.ndarray] = None
    truth_q_ref_body_wxyz: Optional[np.ndarray] = None
    truth_bias_t_ns: Optional[np.ndarray] = None
    truth_bias_body_rad_s: Optional[np.ndarray] = None


RELEASE_EVERY_BYTES = 32 * 2**20


def _release_pages(buf, upto: int, done: int) -> int:
    """Drop the mapped pages already walked (every ``RELEASE_EVERY_BYTES``): they are file cache, but
    they would count in the process's resident memory and grow with the log."""
    if upto - done < RELEASE_EVERY_BYTES or not hasattr(mmap, "MADV_DONTNEED"):
        return done
    end = upto - upto % mmap.PAGESIZE
    try:
        buf.madvise(mmap.MADV_DONTNEED, 0, end)
    except (OSError, ValueError):
        return upto
    return end


class LogStream:
    """An input log read part by part in bounded memory (a day at 100 Hz is ~9 million Imu messages;
    ``read_log`` would hold them all): the same decoding, ordering and value checks as ``read_log``,
    applied to parts of at most ``part_messages`` messages.

    Two passes over the file, neither keeping the sensor payloads of the whole log: the first finds
    the channels, the metadata (site, orbit, sensor profile) and the GNSS track (small: 1 Hz); the
    second (``parts()``) decodes the gyro, magnetometer and truth messages chunk by chunk and hands
    them out once ``part_messages`` have accumulated. Memory is bounded by ``part_messages`` and one
    chunk, whatever the length of the log.

    Differences to ``read_log`` (because it needs the whole log): order, duplicates and steps back are
    resolved within a part and against the previous part's last stamp (a sample not later than that
    one is dropped and counted in ``notes['<role>_backwards']``; files written in log-time order, as
    ours and rosbag2's, have none); the units gate runs on the first part; saturation is not detected
    (``notes['gyro_saturated']`` is None; ``read_log`` / ``fusion info`` report it). ``notes`` grows as
    parts are read; the counters are totals over the parts read so far.
    """

    def __init__(self, path, *, imu_topic: Optional[str] = None, mag_topic: Optional[str] = None,
                 gnss_topic: Optional[str] = None, site: Optional[Site] = None, part_messages: int = 200_000,
                 orbit: Optional[Orbit] = None):
        if part_messages < 1:
            raise ConfigError(f"part_messages: expected >= 1, got {part_messages}")
        self.part_messages = int(part_messages)
        name, fh = open_input(path)
        fh.close()
        self.path = name
        head = McapScan(path=name, size_bytes=os.path.getsize(name),
                        keep=lambda topic, schema: schema == S.NAV_SAT_FIX, times_for_unkept=False)
        for _ in self._steps(head):
            pass
        notes: dict = {"truncated": head.truncated, "summary_missing": not head.footer, "warnings": [],
                       "streamed": True, "gyro_saturated": None, "gyro_saturation_level_rad_s": None}
        if head.truncated:
            notes["warnings"].append(f"{name}: truncated or corrupt MCAP ({head.damage}); read up to byte "
                                     f"{head.intact_bytes} of {head.size_bytes}")
        self.gyro_topic = find_role_topic(head, "gyro", imu_topic)
        self.mag_topic = find_role_topic(head, "mag", mag_topic)
        gnss_topic_ = find_role_topic(head, "gnss", gnss_topic, required=False)
        notes["topics"] = {"gyro": self.gyro_topic, "mag": self.mag_topic, "gnss": gnss_topic_}
        for topic, schema, role in ((self.gyro_topic, S.IMU, "gyro"), (self.mag_topic, S.MAGNETIC_FIELD, "mag")):
            for cd in head.topics()[topic]:
                if cd.schema_name != schema:
                    got = cd.schema.name if cd.schema is not None else "no schema"
                    raise LogError(f"{name}: topic {topic!r} ({role}): expected schema {schema}, got {got!r}")
        meta = head.metadata_dict()
        self.site = site
        notes["site_source"] = "argument" if site is not None else None
        if self.site is None and "site" in meta:
            self.site = site_from_metadata(name, meta["site"])
            notes["site_source"] = "metadata"
        self.orbit = orbit if orbit is not None else (orbit_from_metadata(name, meta["orbit"]) if "orbit" in meta else None)
        if "scenario" in meta:
            notes["scenario"] = meta["scenario"]
        self.gnss = read_gnss(head, gnss_topic_, notes) if gnss_topic_ else None
        self.sensor_profile = dict(meta.get("sensor_profile", {}))
        topics = head.topics()
        self.truth_frame = None
        if S.TOPIC_TRUTH_ATTITUDE in topics:
            self.truth_frame = "pending"            # read from the first part's frame_id
        self._truth_topics = [t for t in (S.TOPIC_TRUTH_ATTITUDE, S.TOPIC_TRUTH_BIAS) if t in topics]
        self.notes = notes
        self._last = {"gyro": None, "mag": None, "truth_attitude": None, "truth_bias": None}
        self._units_checked = False
        self._gyro_period_ns: Optional[float] = None
        self._gyro_prev_ns: Optional[int] = None
        self._first_gyro_ns: Optional[int] = None

    @staticmethod
    def _steps(scan: McapScan):
        """``walk_file_steps`` over the mapped file, the walked pages released as it goes."""
        with open(scan.path, "rb") as fh:
            if scan.size_bytes == 0:
                return
            buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
            try:
                done = 0
                for _ in walk_file_steps(buf, scan.size_bytes, scan):
                    done = _release_pages(buf, scan.intact_bytes, done)
                    yield
            finally:
                buf.close()

    def parts(self) -> Iterator[LogPart]:
        """The log's samples, part by part, in stamp order (see the class docstring)."""
        wanted = {self.gyro_topic, self.mag_topic, *self._truth_topics}
        scan = McapScan(path=self.path, size_bytes=os.path.getsize(self.path),
                        keep=lambda topic, schema: topic in wanted, times_for_unkept=False)
        out: list = []

        def drain(final=False):
            kept = [cd for cd in scan.channels.values() if cd.payloads]
            if not kept or (not final and sum(len(cd.payloads) for cd in kept) < self.part_messages):
                return
            part = self._decode(scan)
            for cd in scan.channels.values():        # the part is decoded: forget its bytes
                if cd.payloads is not None:
                    cd.payloads.clear()
                    cd.log_time_ns.clear()
            if part is not None:
                out.append(part)

        for _ in self._steps(scan):
            drain()
            while out:
                yield out.pop(0)
        drain(final=True)
        while out:
            yield out.pop(0)
        if self._first_gyro_ns is None:
            raise LogError(f"{self.path}: topic {self.gyro_topic!r} (gyro): expected messages with a valid "
                           f"header.stamp, got none")

    def _later(self, role: str, t_ns: np.ndarray) -> np.ndarray:
        """Mask of stamps later than the previous part's last one (counted when not)."""
        last = self._last[role]
        ok = np.ones(len(t_ns), dtype=bool) if last is None else t_ns > last
        if not ok.all():
            self._add(f"{role}_backwards", int((~ok).sum()))
        if ok.any():
            self._last[role] = int(t_ns[ok][-1])
        return ok

    def _add(self, key: str, n: int) -> None:
        self.notes[key] = int(self.notes.get(key, 0)) + int(n)

    def _role(self, scan: McapScan, topic: str, schema: str, role: str):
        if not any(cd.payloads for cd in scan.topics().get(topic, [])):
            return None, None
        d = decode_topic(scan, topic, schema, role)
        tmp: dict = {"warnings": []}
        k = ordered_by_stamp(d, role, tmp, scan.path, topic)
        for key, v in tmp.items():
            if key == "warnings":
                self.notes["warnings"] += v
            elif key != f"{role}_backwards" or v:
                self._add(key, v)
        t = d["stamp_ns"][k]
        ok = self._later(role, t)
        return d, k[ok]

    def _decode(self, scan: McapScan) -> Optional[LogPart]:
        imu, kg = self._role(scan, self.gyro_topic, S.IMU, "gyro")
        mag, km = self._role(scan, self.mag_topic, S.MAGNETIC_FIELD, "mag")
        if imu is not None:
            gyro_t, omega, n_bad, n_nan, accel = gyro_rows(imu, kg)
            self._add("gyro_invalid", n_bad)
            self._add("gyro_nan", n_nan)
            self._gaps(gyro_t)
        else:
            gyro_t, omega, accel = np.zeros(0, np.int64), np.zeros((0, 3)), None
        if mag is not None:
            mag_t, b, n_bad, n_zero, n_nan = mag_rows(mag, km)
            self._add("mag_invalid", n_bad)
            self._add("mag_zero", n_zero)
            self._add("mag_nan", n_nan)
        else:
            mag_t, b = np.zeros(0, np.int64), np.zeros((0, 3))
        if not self._units_checked and len(gyro_t) and len(mag_t):
            check_units(self.path, self.gyro_topic, omega, self.mag_topic, b, self.orbit)
            self._units_checked = True
        part = LogPart(gyro_t, omega, accel, mag_t, b)
        att, ka = self._role(scan, S.TOPIC_TRUTH_ATTITUDE, S.QUATERNION_STAMPED, "truth_attitude") \
            if S.TOPIC_TRUTH_ATTITUDE in self._truth_topics else (None, None)
        if att is not None and len(ka):
            frame = single_frame(scan.path, S.TOPIC_TRUTH_ATTITUDE, att["frame_id"][ka])
            self.truth_frame = frame
            part.truth_t_ns, part.truth_q_ref_body_wxyz = att["stamp_ns"][ka], xyzw_to_wxyz(att["quaternion"][ka])
        bias, kb = self._role(scan, S.TOPIC_TRUTH_BIAS, S.VECTOR3_STAMPED, "truth_bias") \
            if S.TOPIC_TRUTH_BIAS in self._truth_topics else (None, None)
        if bias is not None and len(kb):
            part.truth_bias_t_ns, part.truth_bias_body_rad_s = bias["stamp_ns"][kb], bias["vector"][kb]
        if not len(gyro_t) and not len(mag_t) and part.truth_t_ns is None:
            return None
        return part

    def _gaps(self, t: np.ndarray) -> None:
        """Gyro gaps (``fusion.gaps`` at the first part's median period), across parts too."""
        if not len(t):
            return
        if self._first_gyro_ns is None:
            self._first_gyro_ns = int(t[0])
        steps_t = t if self._gyro_prev_ns is None else np.concatenate([[self._gyro_prev_ns], t])
        self._gyro_prev_ns = int(t[-1])
        if len(steps_t) < 2:
            return
        dt = np.diff(steps_t)
        if self._gyro_period_ns is None and len(dt) > 2:
            self._gyro_period_ns = float(np.median(dt))
        if not self._gyro_period_ns:
            return
        idx = gap_steps(dt, self._gyro_period_ns)
        gaps = self.notes.setdefault("gyro_gaps", [])
        for i in idx[:max(MAX_GAPS_LISTED - len(gaps), 0)]:
            gaps.append([float((steps_t[i] - self._first_gyro_ns) * 1e-9), float(dt[i] * 1e-9)])
        self._add("gyro_gap_count", int(idx.size))

    def position(self) -> Measurements:
        """The position sources (site, orbit, GNSS track) with no samples: what the reference field needs."""
        z = np.zeros(0, np.int64)
        return Measurements(gyro_t_ns=z, omega_body_rad_s=np.zeros((0, 3)), mag_t_ns=z.copy(),
                            b_body_T=np.zeros((0, 3)), site=self.site, orbit=self.orbit, gnss=self.gnss,
                            source=self.path, sensor_profile=self.sensor_profile, notes=self.notes)

    def probe(self, part: LogPart) -> Measurements:
        """Measurements of one part with the log's position sources and truth (its frame), to choose an
        estimator configuration (frame, rate) as ``fusion run`` does from the whole log."""
        truth = None
        if part.truth_t_ns is not None and self.truth_frame not in (None, "pending"):
            truth = Truth(frame=self.truth_frame, attitude_t_ns=part.truth_t_ns,
                          q_ref_body_wxyz=part.truth_q_ref_body_wxyz)
        return Measurements(gyro_t_ns=part.gyro_t_ns, omega_body_rad_s=part.omega_body_rad_s,
                            mag_t_ns=part.mag_t_ns, b_body_T=part.b_body_T, accel_body_m_s2=part.accel_body_m_s2,
                            site=self.site, orbit=self.orbit, gnss=self.gnss, truth=truth, source=self.path,
                            sensor_profile=self.sensor_profile, notes=self.notes)
