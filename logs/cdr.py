"""A fast CDR codec for exactly the ROS 2 message types of ``logs.schemas``.

Why a hand-rolled codec: ``mcap_ros2``'s dynamic decoder builds a Python object field by field
(tens of microseconds per ``sensor_msgs/msg/Imu``), which makes a one-hour 100 Hz log take tens of
seconds. Our message types have a fixed layout once the lengths of their strings are known, so a
whole channel is decoded with one ``numpy`` structured view and encoded with one ``tobytes()``.
Anything the fast path does not recognise (big-endian CDR, an unexpected length, a TFMessage with
more than one transform) falls back to ``mcap_ros2``'s decoder, message by message.

CDR layout (OMG CDR / XCDR1, as rmw_fastrtps and ``mcap_ros2`` write it):

- a 4-byte encapsulation header ``00 01 00 00`` (representation id 0x0001 = CDR little-endian,
  then two option bytes, which we ignore on reading and write as zero);
- every primitive is aligned to its own size (max 8), counted from the byte AFTER that header;
- ``string`` = uint32 length including the terminating NUL, the UTF-8 bytes, the NUL;
- fixed arrays (``float64[9]``) are their elements back to back (aligned as the element);
- an unbounded sequence (``TransformStamped[]``) = uint32 count, then the elements;
- ``builtin_interfaces/Time`` = int32 sec, uint32 nanosec (we map it to int64 ns since the epoch).
"""
from __future__ import annotations

import functools

import numpy as np

from .payloads import Payloads, rows_view
from .schemas import (ATTITUDE_ERROR, IMU, MAG_RESIDUAL, MAGNETIC_FIELD, MSGDEF_TEXT, NAV_SAT_FIX, QUATERNION_STAMPED,
                      TF_MESSAGE, VECTOR3_STAMPED)

# ---------------------------------------------------------------------------------------------
# Binary layouts. A spec is a sequence of (field, kind[, count]); kind 'str' is a CDR string.
# Field names are the ROS ones, flattened (header.stamp.sec -> 'sec', status.status -> 'status').
_HEADER_SPEC = (("sec", "i4"), ("nanosec", "u4"), ("frame_id", "str"))

LAYOUT_SPECS: dict[str, tuple] = {
    IMU: _HEADER_SPEC + (
        ("orientation", "f8", 4), ("orientation_covariance", "f8", 9),
        ("angular_velocity", "f8", 3), ("angular_velocity_covariance", "f8", 9),
        ("linear_acceleration", "f8", 3), ("linear_acceleration_covariance", "f8", 9),
    ),
    MAGNETIC_FIELD: _HEADER_SPEC + (("magnetic_field", "f8", 3), ("magnetic_field_covariance", "f8", 9)),
    NAV_SAT_FIX: _HEADER_SPEC + (
        ("status", "i1"), ("service", "u2"),
        ("latitude", "f8"), ("longitude", "f8"), ("altitude", "f8"),
        ("position_covariance", "f8", 9), ("position_covariance_type", "u1"),
    ),
    QUATERNION_STAMPED: _HEADER_SPEC + (("quaternion", "f8", 4),),
    VECTOR3_STAMPED: _HEADER_SPEC + (("vector", "f8", 3),),
    # Only the one-transform case has a fixed layout; others take the fallback decoder.
    TF_MESSAGE: (("transforms_length", "u4"),) + _HEADER_SPEC + (
        ("child_frame_id", "str"), ("translation", "f8", 3), ("rotation", "f8", 4),
    ),
    MAG_RESIDUAL: _HEADER_SPEC + (("residual_tesla", "f8", 3), ("norm_tesla", "f8"), ("normalized", "f8")),
    ATTITUDE_ERROR: _HEADER_SPEC + (("rotation_vector_rad", "f8", 3), ("angle_rad", "f8"), ("angle_deg", "f8")),
}
FAST_SCHEMAS = frozenset(LAYOUT_SPECS)

_ENCAPSULATION_CDR_LE = (0, 1, 0, 0)
_INT32_MAX = 2**31 - 1


def _align(pos: int, size: int) -> int:
    return pos + (-pos % size)


@functools.lru_cache(maxsize=256)
def _walk(spec: tuple, strlens: tuple[int, ...]):
    """Lay out ``spec`` with the given string lengths (NUL included).

    Returns ``(names, formats, offsets, end, pending)``; offsets and ``end`` are absolute (the
    4-byte encapsulation header included). When ``strlens`` runs out at a string, ``pending`` is
    the absolute offset of that string's uint32 length and the layout stops there; else None.
    """
    names, formats, offsets = ["encapsulation"], [("u1", (4,))], [0]
    pos = 0                                   # relative to the end of the encapsulation header
    k = 0
    for item in spec:
        name, kind = item[0], item[1]
        count = item[2] if len(item) > 2 else 1
        if kind == "str":
            pos = _align(pos, 4)
            if k == len(strlens):
                return tuple(names), tuple(formats), tuple(offsets), 4 + pos, 4 + pos   # cached: immutable
            names.append(name + "_len"); formats.append("<u4"); offsets.append(4 + pos)
            pos += 4
            length = strlens[k]; k += 1
            if length > 0:
                names.append(name); formats.append(f"S{length}"); offsets.append(4 + pos)
                pos += length
            continue
        size = np.dtype(kind).itemsize
        pos = _align(pos, size)
        names.append(name)
        formats.append(("<" + kind, (count,)) if count > 1 else "<" + kind)
        offsets.append(4 + pos)
        pos += size * count
    return tuple(names), tuple(formats), tuple(offsets), 4 + pos, None


@functools.lru_cache(maxsize=256)         # pure in hashable arguments: a chunk's block reuses the layout
def _dtype(spec: tuple, strlens: tuple[int, ...], itemsize: int | None = None) -> np.dtype:
    names, formats, offsets, end, pending = _walk(spec, strlens)
    assert pending is None
    return np.dtype({"names": list(names), "formats": list(formats), "offsets": list(offsets),
                     "itemsize": end if itemsize is None else itemsize})


def _string_fields(spec: tuple) -> list[str]:
    return [item[0] for item in spec if item[1] == "str"]


# ---------------------------------------------------------------------------------------------
# Encoding


def split_stamp(stamp_ns: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int64 ns since the epoch -> (sec int32, nanosec uint32), floor division (H3)."""
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    sec = stamp_ns // 1_000_000_000
    nanosec = stamp_ns - sec * 1_000_000_000
    if sec.size and (sec.min() < 0 or sec.max() > _INT32_MAX):
        raise ValueError(f"stamp out of builtin_interfaces/Time range [0, 2^31) s: "
                         f"got {int(stamp_ns.min())}..{int(stamp_ns.max())} ns")
    return sec.astype(np.int32), nanosec.astype(np.uint32)


def encode_rows(schema_name: str, stamp_ns: np.ndarray, frame_id: str, *, child_frame_id: str | None = None,
                **fields: np.ndarray) -> np.ndarray:
    """Encode ``len(stamp_ns)`` messages of one of our types to CDR little-endian payloads, one row each
    of a ``(n, payload size)`` uint8 array (all our messages of one topic have the same size).

    ``fields`` are ROS field names (see ``LAYOUT_SPECS``) with arrays of shape (n,) or (n, count);
    fields not given are zero. All messages share ``frame_id`` (and ``child_frame_id`` for
    TFMessage, which carries exactly one transform per message).
    """
    spec = LAYOUT_SPECS[schema_name]
    stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
    n = stamp_ns.shape[0]
    strings = {"frame_id": frame_id.encode()}
    if schema_name == TF_MESSAGE:
        strings["child_frame_id"] = (child_frame_id or "").encode()
    strlens = tuple(len(strings[name]) + 1 for name in _string_fields(spec))
    dtype = _dtype(spec, strlens)
    arr = np.zeros(n, dtype=dtype)               # zeroed: padding bytes are deterministic
    arr["encapsulation"] = _ENCAPSULATION_CDR_LE
    arr["sec"], arr["nanosec"] = split_stamp(stamp_ns)
    for name, value in strings.items():
        arr[name + "_len"] = len(value) + 1
        arr[name] = value
    if schema_name == TF_MESSAGE:
        arr["transforms_length"] = 1
    for name, value in fields.items():
        if name not in dtype.names:
            raise KeyError(f"{schema_name} has no field {name!r}; fields: {dtype.names}")
        arr[name] = value
    return arr.view(np.uint8).reshape(n, dtype.itemsize)


class Derived:
    """A field of ``EncodedTopic`` computed from the rows being encoded, ``fn(idx)`` -> one value a row of
    ``idx`` (a slice or an index array): a quantity derived from the estimate (a reordered quaternion, a
    sigma from a covariance) then exists for one chunk's rows at a time, not for the whole topic. ``fn``
    must work row by row, so the bytes are those of the whole array encoded at once."""

    __slots__ = ("fn", "n")

    def __init__(self, fn, n: int):
        self.fn, self.n = fn, int(n)          # n: the rows it has (checked against the stamps at once)


def derived_fields(fields: dict, idx=slice(None)) -> dict:
    """``fields`` with every ``Derived`` value computed for rows ``idx``."""
    return {name: value.fn(idx) if isinstance(value, Derived) else value for name, value in fields.items()}


class EncodedTopic:
    """One topic's messages to encode, encoded a slice at a time (``rows``) as the writer needs them,
    so that a long topic never exists as payload bytes all at once. The arrays are referenced, not
    copied: they must not change until the file is written. The stamps, the field names and one
    message are checked here, so bad input fails at once (``ValueError`` / ``KeyError``)."""

    def __init__(self, schema_name: str, stamp_ns: np.ndarray, frame_id: str, *,
                 child_frame_id: str | None = None, **fields):
        self.schema_name, self.frame_id, self.child_frame_id = schema_name, frame_id, child_frame_id
        self.stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
        n = self.stamp_ns.shape[0]
        split_stamp(self.stamp_ns)                                    # the range check, on every stamp
        dtype = _encode_dtype(schema_name, frame_id, child_frame_id)
        self._per_row, self._constant, self._derived = {}, {}, {}
        for name, value in fields.items():
            if name not in dtype.names:
                raise KeyError(f"{schema_name} has no field {name!r}; fields: {dtype.names}")
            if isinstance(value, Derived):                            # computed a chunk at a time (rows)
                if value.n != n:
                    raise ValueError(f"field {name}: expected {n} rows (one a stamp), got {value.n}")
                self._derived[name] = value
                continue
            value = np.asarray(value)
            if value.shape == (n,) + dtype.fields[name][0].shape:     # one value a message
                self._per_row[name] = value
            else:                                                     # broadcast over the messages
                self._constant[name] = value
        self.n = n
        self.size = self.rows(np.arange(min(n, 1))).shape[1]         # encodes one message: fails now if bad

    def rows(self, idx: np.ndarray) -> np.ndarray:
        """Messages ``idx`` as a (len(idx), size) uint8 array (``encode_rows`` of those rows)."""
        idx = np.asarray(idx)
        if len(idx) > 1 and idx[0] >= 0 and idx[-1] - idx[0] == len(idx) - 1 and np.all(np.diff(idx) == 1):
            idx = slice(int(idx[0]), int(idx[-1]) + 1)    # consecutive rows (the writer's chunks): views, not copies
        fields = {name: value[idx] for name, value in self._per_row.items()}
        fields.update(self._constant)
        fields.update({name: value.fn(idx) for name, value in self._derived.items()})
        return encode_rows(self.schema_name, self.stamp_ns[idx], self.frame_id,
                           child_frame_id=self.child_frame_id, **fields)

    def __len__(self) -> int:
        return self.n


def _encode_dtype(schema_name: str, frame_id: str, child_frame_id: str | None) -> np.dtype:
    spec = LAYOUT_SPECS[schema_name]
    strings = {"frame_id": frame_id.encode()}
    if schema_name == TF_MESSAGE:
        strings["child_frame_id"] = (child_frame_id or "").encode()
    return _dtype(spec, tuple(len(strings[name]) + 1 for name in _string_fields(spec)))


def encode(schema_name: str, stamp_ns: np.ndarray, frame_id: str, *, child_frame_id: str | None = None,
           **fields: np.ndarray) -> list[bytes]:
    """``encode_rows`` as one ``bytes`` object per message."""
    rows = encode_rows(schema_name, stamp_ns, frame_id, child_frame_id=child_frame_id, **fields)
    raw = rows.tobytes()
    size = rows.shape[1]
    return [raw[i:i + size] for i in range(0, rows.size, size)]


# ---------------------------------------------------------------------------------------------
# Decoding

def _empty_result(schema_name: str, n: int, fields=None) -> dict[str, np.ndarray]:
    spec = LAYOUT_SPECS[schema_name]
    out: dict[str, np.ndarray] = {"stamp_ns": np.zeros(n, dtype=np.int64), "stamp_ok": np.ones(n, dtype=bool)}
    for item in spec:
        name, kind = item[0], item[1]
        count = item[2] if len(item) > 2 else 1
        if name in ("sec", "nanosec", "transforms_length") or (fields is not None and name not in fields):
            continue
        if kind == "str":
            out[name] = np.empty(n, dtype=object)
        elif kind == "f8":
            out[name] = np.zeros((n, count) if count > 1 else n, dtype=np.float64)
        else:
            out[name] = np.zeros(n, dtype=np.int64)
    return out


def decode(schema_name: str, payloads, schema_text: str | None = None, fields=None) -> dict[str, np.ndarray]:
    """Decode CDR payloads (a list of ``bytes`` or ``Payloads``) of one of our types into arrays keyed
    by ROS field name.

    Result: ``stamp_ns`` (int64 ns), ``stamp_ok`` (bool: a valid builtin_interfaces/Time, sec >= 0
    and nanosec < 1e9), one array per field (``(n, count)`` float64 for vectors and
    fixed arrays, int64 for integers, object arrays of ``str`` for strings). For TFMessage only the
    first transform of each message is returned (``transforms_length`` must be >= 1).
    ``schema_text`` is the channel's definition, used by the ``mcap_ros2`` fallback; default ours.
    Raises ``ValueError`` when a payload cannot be decoded by either path.

    ``Payloads`` are decoded block by block (a chunk's messages of one channel) into the preallocated
    result, so no joined copy of the channel's bytes is made. ``fields`` (ROS field names) limits the
    result to those fields besides the stamps (memory: an Imu decoded whole is 37 float64 a message).
    """
    if not isinstance(payloads, Payloads):
        payloads = Payloads(payloads)
    n = len(payloads)
    if fields is not None:
        unknown = set(fields) - {item[0] for item in LAYOUT_SPECS[schema_name]}
        if unknown:
            raise KeyError(f"{schema_name} has no fields {sorted(unknown)}")
    out = _empty_result(schema_name, n, fields)
    if n == 0:
        return out
    spec = LAYOUT_SPECS[schema_name]
    failed: list[np.ndarray] = []
    base = 0
    for flat, offsets, lengths in payloads.blocks():
        k = len(lengths)
        if np.all(lengths == lengths[0]):
            rows = rows_view(flat, offsets, int(lengths[0]))
            _decode_rows(spec, schema_name, rows, base + np.arange(k), (), out, failed)
        else:
            for length in np.unique(lengths):
                idx = np.nonzero(lengths == length)[0]
                rows = rows_view(flat, offsets[idx], int(length))
                _decode_rows(spec, schema_name, rows, base + idx, (), out, failed)
        base += k
    if failed:
        idx = np.concatenate(failed)
        _decode_fallback(schema_name, payloads.take(idx), idx, out, schema_text)
    return out


def _decode_rows(spec, schema_name, rows: np.ndarray, idx: np.ndarray, strlens: tuple, out: dict,
                 failed: list) -> None:
    """Decode equal-length rows (k, L) whose first len(strlens) strings have those lengths."""
    length = rows.shape[1]
    names, formats, offsets, end, pending = _walk(spec, strlens)
    if pending is not None:                       # read the next string length and split on it
        if pending + 4 > length:
            failed.append(idx)
            return
        lens = np.ascontiguousarray(rows[:, pending:pending + 4]).view("<u4")[:, 0]
        for value in np.unique(lens):
            if value > length:
                failed.append(idx[lens == value])
                continue
            sel = lens == value
            _decode_rows(spec, schema_name, rows[sel], idx[sel], strlens + (int(value),), out, failed)
        return
    # trailing padding (Fast-CDR pads to 4) is allowed, up to 7 bytes
    ok_size = end <= length <= end + 7
    ok_header = np.all(rows[:, 0] == 0) & np.all(rows[:, 1] == 1)
    if not (ok_size and ok_header):
        failed.append(idx)
        return
    arr = np.ascontiguousarray(rows).view(_dtype(spec, strlens, itemsize=length))[:, 0]
    if schema_name == TF_MESSAGE:
        good = arr["transforms_length"] == 1
        if not np.all(good):
            failed.append(idx[~good])
            arr, idx = arr[good], idx[good]
    # consecutive rows (a whole block, the common case): plain slices, no fancy indexing (idx is increasing)
    sel = slice(int(idx[0]), int(idx[-1]) + 1) if len(idx) and idx[-1] - idx[0] + 1 == len(idx) else idx
    out["stamp_ns"][sel] = arr["sec"].astype(np.int64) * 1_000_000_000 + arr["nanosec"].astype(np.int64)
    out["stamp_ok"][sel] = (arr["sec"] >= 0) & (arr["nanosec"] < 1_000_000_000)
    for name in out:
        if name in ("stamp_ns", "stamp_ok"):
            continue
        if out[name].dtype == object:             # a string
            if name not in arr.dtype.names:       # zero-length string (no bytes at all)
                out[name][sel] = ""
                continue
            column = arr[name]
            if np.all(column == column[0]):
                out[name][sel] = column[0].decode("utf-8", "replace")
                continue
            uniq, inverse = np.unique(column, return_inverse=True)
            decoded = np.array([u.decode("utf-8", "replace") for u in uniq], dtype=object)
            out[name][sel] = decoded[inverse.ravel()]
        else:
            out[name][sel] = arr[name]


def _decode_fallback(schema_name: str, payloads: list[bytes], idx: np.ndarray, out: dict,
                     schema_text: str | None) -> None:
    """mcap_ros2's dynamic decoder, one message at a time (slow, general: BE CDR, odd lengths)."""
    import contextlib
    import io

    from mcap_ros2._dynamic import generate_dynamic

    # mcap_ros2's vendored msg parser prints "Error with: ..." to stderr on a bad definition: keep
    # that off the terminal (the caller reports one line) and say what failed instead.
    chatter = io.StringIO()
    try:
        with contextlib.redirect_stderr(chatter), contextlib.redirect_stdout(chatter):
            decoder = generate_dynamic(schema_name, schema_text or MSGDEF_TEXT[schema_name])[schema_name]
    except Exception as exc:  # the parser raises ValueError, KeyError, IndexError, ... on damaged text
        detail = str(exc).splitlines()[0] if str(exc) else ""
        raise ValueError(f"the channel's {schema_name} definition cannot be parsed "
                         f"({type(exc).__name__}{': ' + detail[:120] if detail else ''})") from exc
    for i, payload in zip(idx, payloads):
        try:
            msg = decoder(payload)
            row = _row_from_ros(schema_name, msg)
        except Exception as exc:  # the dynamic decoder raises struct.error, IndexError, ...
            raise ValueError(f"message {int(i)}: {type(exc).__name__}: {exc}") from exc
        for name, value in row.items():
            if name in out:
                out[name][i] = value


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def _xyzw(q) -> list[float]:
    return [q.x, q.y, q.z, q.w]


def _row_from_ros(schema_name: str, msg) -> dict:
    if schema_name == TF_MESSAGE:
        if not msg.transforms:
            raise ValueError("TFMessage with no transforms")
        tr = msg.transforms[0]
        header = tr.header
        row = {"child_frame_id": tr.child_frame_id, "translation": _xyz(tr.transform.translation),
               "rotation": _xyzw(tr.transform.rotation)}
    else:
        header = msg.header
        if schema_name == IMU:
            row = {"orientation": _xyzw(msg.orientation),
                   "orientation_covariance": list(msg.orientation_covariance),
                   "angular_velocity": _xyz(msg.angular_velocity),
                   "angular_velocity_covariance": list(msg.angular_velocity_covariance),
                   "linear_acceleration": _xyz(msg.linear_acceleration),
                   "linear_acceleration_covariance": list(msg.linear_acceleration_covariance)}
        elif schema_name == MAGNETIC_FIELD:
            row = {"magnetic_field": _xyz(msg.magnetic_field),
                   "magnetic_field_covariance": list(msg.magnetic_field_covariance)}
        elif schema_name == NAV_SAT_FIX:
            row = {"status": msg.status.status, "service": msg.status.service,
                   "latitude": msg.latitude, "longitude": msg.longitude, "altitude": msg.altitude,
                   "position_covariance": list(msg.position_covariance),
                   "position_covariance_type": msg.position_covariance_type}
        elif schema_name == QUATERNION_STAMPED:
            row = {"quaternion": _xyzw(msg.quaternion)}
        elif schema_name == VECTOR3_STAMPED:
            row = {"vector": _xyz(msg.vector)}
        elif schema_name == MAG_RESIDUAL:
            row = {"residual_tesla": _xyz(msg.residual_tesla), "norm_tesla": msg.norm_tesla,
                   "normalized": msg.normalized}
        elif schema_name == ATTITUDE_ERROR:
            row = {"rotation_vector_rad": _xyz(msg.rotation_vector_rad), "angle_rad": msg.angle_rad,
                   "angle_deg": msg.angle_deg}
        else:  # pragma: no cover - LAYOUT_SPECS and this function list the same types
            raise KeyError(schema_name)
    row["stamp_ns"] = int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
    row["stamp_ok"] = int(header.stamp.sec) >= 0 and 0 <= int(header.stamp.nanosec) < 1_000_000_000
    row["frame_id"] = header.frame_id
    return row
