"""Topic discovery (which topic is the gyro, the magnetometer, the GNSS) and decoding a topic's
messages into arrays (``logs.cdr.decode``), with one-line errors naming what was expected and what the
file holds.
"""
from __future__ import annotations

from typing import Optional

import numpy as np

from fusion.errors import LogError

from . import schemas as S
from .cdr import decode
from .mcap_scan import McapScan
from .mcap_walk import decode_eager_part
from .payloads import Payloads


_ROLE_ARG = {"gyro": "imu_topic", "mag": "mag_topic", "gnss": "gnss_topic"}
_ROLE_SCHEMA = {"gyro": S.IMU, "mag": S.MAGNETIC_FIELD, "gnss": S.NAV_SAT_FIX}
_ROLE_DEFAULT = {"gyro": S.TOPIC_IMU, "mag": S.TOPIC_MAG, "gnss": S.TOPIC_GNSS}
# Topics that are never sensor input: our own outputs and simulated truth.
_NOT_INPUT_PREFIXES = ("/fusion/", "/truth/") + tuple(S.REFERENCE_SOURCES)


def topic_list(scan: McapScan) -> str:
    items = [f"{t} ({cds[0].schema_name or 'no schema'})" for t, cds in sorted(scan.topics().items())]
    return "[" + ", ".join(items) + "]" if items else "[] (no channels)"


def find_role_topic(scan: McapScan, role: str, override: Optional[str] = None,
                    required: bool = True) -> Optional[str]:
    """The topic for ``role`` ('gyro', 'mag', 'gnss'): the override, else the default topic name,
    else the one input channel whose schema fits. Raises LogError for none (when required) or two."""
    schema = _ROLE_SCHEMA[role]
    topics = scan.topics()
    damaged = f" (truncated or corrupt MCAP: {scan.damage})" if scan.truncated else ""
    if override is not None:
        if override not in topics:
            raise LogError(f"{scan.path}: {_ROLE_ARG[role]}={override!r}: expected a topic of the file, "
                           f"got topics {topic_list(scan)}{damaged}")
        return override
    if _ROLE_DEFAULT[role] in topics:
        return _ROLE_DEFAULT[role]
    candidates = sorted(t for t, cds in topics.items()
                        if any(cd.schema_name == schema for cd in cds) and not t.startswith(_NOT_INPUT_PREFIXES))
    if len(candidates) > 1:
        raise LogError(f"{scan.path}: expected one {schema} topic for the {role}, got {len(candidates)} "
                       f"candidates {candidates}; choose one with {_ROLE_ARG[role]}=")
    if candidates:
        return candidates[0]
    if required and scan.truncated:
        raise LogError(f"{scan.path}: truncated or corrupt MCAP ({scan.damage}): expected a {role} topic "
                       f"({_ROLE_DEFAULT[role]!r} or one {schema} channel) in the intact part, "
                       f"got topics {topic_list(scan)}")
    if required:
        raise LogError(f"{scan.path}: no {role} topic: expected {_ROLE_DEFAULT[role]!r} or one {schema} "
                       f"channel, got topics {topic_list(scan)}")
    return None


def decode_topic(scan: McapScan, topic: str, schema_name: str, role: str, fields=None) -> dict:
    """Decode every message of ``topic`` (all its channels, file order) as ``schema_name``.

    Returns the arrays of ``logs.cdr.decode`` (only ``fields`` besides the stamps, when given) plus
    ``log_time_ns``.
    """
    cds = scan.topics()[topic]
    payloads = Payloads()
    log_times: list = []
    for cd in cds:
        if cd.schema is None or cd.schema_name != schema_name:
            got = cd.schema.name if cd.schema is not None else "no schema"
            raise LogError(f"{scan.path}: topic {topic!r} ({role}): expected schema {schema_name}, got {got!r}")
        if cd.schema.encoding not in (S.SCHEMA_ENCODING, "ros2idl"):
            raise LogError(f"{scan.path}: topic {topic!r} ({role}): expected schema encoding 'ros2msg', "
                           f"got {cd.schema.encoding!r}")
        if cd.channel.message_encoding != S.MESSAGE_ENCODING:
            raise LogError(f"{scan.path}: topic {topic!r} ({role}): expected message encoding 'cdr', "
                           f"got {cd.channel.message_encoding!r}")
        for block in cd.payloads.blocks():
            payloads.add_block(*block)
        log_times.append(cd.log_time_ns.array())
    if any(cd.decoded for cd in cds):
        return _join_decoded(scan, topic, cds, schema_name, role, fields, log_times)
    if not payloads and scan.truncated:
        raise LogError(f"{scan.path}: truncated or corrupt MCAP ({scan.damage}): topic {topic!r} ({role}): "
                       f"expected {schema_name} messages in the intact part, got none")
    if not payloads:
        raise LogError(f"{scan.path}: topic {topic!r} ({role}): expected {schema_name} messages, got none")
    schema_text = None
    if len(cds) == 1 and cds[0].schema.encoding == S.SCHEMA_ENCODING:
        schema_text = cds[0].schema.data.decode("utf-8", "replace")
    try:
        out = decode(schema_name, payloads, schema_text, fields)
    except Exception as exc:  # the mcap_ros2 fallback failed: bytes that fit no layout
        raise _undecodable(scan, topic, role, schema_name, exc) from exc
    out["log_time_ns"] = np.concatenate(log_times) if len(log_times) != 1 else log_times[0]
    return out


def _undecodable(scan: McapScan, topic: str, role: str, schema_name: str, exc: Exception) -> LogError:
    """The one-line error for a topic's bytes that no CDR layout decodes."""
    detail = (str(exc).splitlines() or [type(exc).__name__])[0][:300]
    return LogError(f"{scan.path}: topic {topic!r} ({role}): expected decodable CDR {schema_name}, "
                    f"got undecodable bytes ({detail})")


def _join_decoded(scan: McapScan, topic: str, cds: list, schema_name: str, role: str, fields, log_times: list) -> dict:
    """``decode_topic`` of a topic that ``scan_mcap(eager=...)`` decoded chunk by chunk: each channel's parts
    (and its payloads that stayed, decoded now) copied in file order into arrays made once; the parts are
    consumed (each freed once copied: the topic's arrays exist about once, not twice)."""
    eager = [f if isinstance(f, str) else f[0] for f in scan.eager[topic]]
    if fields is None or not set(fields) <= set(eager):
        raise ValueError(f"{topic}: decoded while scanning with fields {eager}; fields {fields} were asked for")
    parts = []
    for cd in cds:
        parts += cd.decoded
        cd.decoded = []
        if cd.payloads:                   # what eager decoding left (a chunk it could not decode)
            try:
                parts.append(decode_eager_part(cd, scan.eager[topic]))
            except Exception as exc:
                raise _undecodable(scan, topic, role, schema_name, exc) from exc
    keys = ["stamp_ns", "stamp_ok"] + [k for k in fields if k in parts[0]]
    n = sum(len(p["stamp_ns"]) for p in parts)
    out = {k: np.empty((n,) + parts[0][k].shape[1:], dtype=parts[0][k].dtype) for k in keys}
    at = 0
    while parts:
        p = parts.pop(0)
        k = len(p["stamp_ns"])
        for key in keys:
            out[key][at:at + k] = p[key]
        at += k
    out["log_time_ns"] = np.concatenate(log_times) if len(log_times) != 1 else log_times[0]
    return out
