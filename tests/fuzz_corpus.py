"""Seeds, an MCAP layout map, structure-aware mutators and the reader contract, for the fuzzers.

Used by ``tests/test_fuzz.py`` (a few hundred hypothesis-driven cases in ``make test``) and by
``fuzz/run_fuzz.py`` (the long campaign in ``make fuzz``). Nothing here is imported by the package.

Mutators draw every choice from a *chooser*, anything with ``randint(lo, hi)`` (inclusive):
``random.Random`` in the campaign (case ``i`` is reproducible from ``(seed, i)``), a hypothesis
``data.draw`` adapter in the tests (so hypothesis shrinks a failure), or atheris's
``FuzzedDataProvider`` (coverage guided). Mutations work on the MCAP structure:

- byte level: bit flips, random byte spans, integers at structure offsets (record lengths, chunk
  sizes and CRCs, string / map / CDR string / CDR array lengths, ids, times) set to interesting
  values, including huge claimed lengths (2**62, 2**63, 2**64-1, the bytes remaining + 1);
- inside chunks: the records are decompressed, mutated (fields, CDR payload fields, stamps, float
  values, whole records removed, duplicated, swapped, runs of one channel removed: a long gap) and
  recompressed, usually with a fresh CRC so the damage reaches the record walk and the CDR decoder;
- strings replaced with consistent (or, sometimes, stale) length prefixes (compression names,
  schema names and encodings, message encodings, topics, metadata values);
- truncation at a record boundary (top level or inside a chunk), duplicated / removed records,
  a chunk recompressed with another codec, a zstd frame header claiming a huge content size.

The contract (``check_file``): ``read_log`` / ``log_info`` / ``read_fused`` return or raise a
``LogError`` (a ``FusionError``) whose message is one line naming the file; warnings are errors
(numpy's RuntimeWarnings would print extra lines); ``fusion info`` / ``fusion run`` via
``fusion.cli.main`` return 0 or 2, and for 2 print exactly one ``error: ...`` line naming the
file; the input's bytes are unchanged; a failed run leaves the previous output intact and no
``.partial`` file.
"""
from __future__ import annotations

import contextlib
import hashlib
import io
import json
import struct
import time
import traceback
import warnings
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Optional

import lz4.frame
import numpy as np
import zstandard

from logs import cdr
from logs import schemas as S

MAGIC = b"\x89MCAP0\r\n"
REPO = Path(__file__).resolve().parents[1]
ROS2_DATA = REPO.parent / "shared" / "data" / "ros2_mcap"

# ---------------------------------------------------------------------------------------------
# Choosers


def pick(ch, seq):
    return seq[ch.randint(0, len(seq) - 1)]


def chance(ch, percent: int) -> bool:
    return ch.randint(0, 99) < percent


class DrawChooser:
    """hypothesis: every choice is one ``data.draw(st.integers(lo, hi))`` (shrinks towards lo)."""

    def __init__(self, data):
        from hypothesis import strategies as st
        self._data, self._st = data, st

    def randint(self, lo: int, hi: int) -> int:
        return self._data.draw(self._st.integers(lo, hi))


class FdpChooser:
    """atheris: choices consumed from the fuzzer's input bytes (0 when they run out)."""

    def __init__(self, fdp):
        self._fdp = fdp

    def randint(self, lo: int, hi: int) -> int:
        return self._fdp.ConsumeIntInRange(lo, hi)


# ---------------------------------------------------------------------------------------------
# Seeds


def _small_chunks(size: int):
    import logs.mcap_file
    return _patched(logs.mcap_file, "CHUNK_SIZE_BYTES", size)


@contextlib.contextmanager
def _patched(module, name, value):
    old = getattr(module, name)
    setattr(module, name, value)
    try:
        yield
    finally:
        setattr(module, name, old)


def _mcap_ros2_seed(path: Path, compression: str, chunk_size: int) -> None:
    """A seed written by the mcap library itself (another writer's layout), lz4 or uncompressed."""
    from mcap.writer import CompressionType
    from mcap.writer import Writer as McapWriter
    codec = {"lz4": CompressionType.LZ4, "none": CompressionType.NONE, "zstd": CompressionType.ZSTD}[compression]
    t = 1_700_000_000_000_000_000 + np.arange(60, dtype=np.int64) * 10_000_000
    rng = np.random.default_rng(7)
    omega = rng.normal(size=(60, 3)) * 0.1
    b = rng.normal(size=(20, 3)) * 2e-6 + np.array([2e-5, 0.0, 4e-5])
    with open(path, "wb") as fh:
        w = McapWriter(fh, compression=codec, chunk_size=chunk_size)
        w.start("ros2", "fuzz-seed")
        sid = w.register_schema(S.IMU, "ros2msg", S.MSGDEF_TEXT[S.IMU].encode())
        cid = w.register_channel("/imu", "cdr", sid)
        msid = w.register_schema(S.MAGNETIC_FIELD, "ros2msg", S.MSGDEF_TEXT[S.MAGNETIC_FIELD].encode())
        mcid = w.register_channel("/mag", "cdr", msid)
        imu = cdr.encode(S.IMU, t, "imu_link", angular_velocity=omega)
        mag = cdr.encode(S.MAGNETIC_FIELD, t[::3], "imu_link", magnetic_field=b)
        for i, ti in enumerate(t.tolist()):
            w.add_message(cid, ti, imu[i], ti)
            if i % 3 == 0:
                w.add_message(mcid, ti, mag[i // 3], ti)
        w.add_metadata("site", {"lat_deg": "52.2", "lon_deg": "0.12", "alt_m": "20"})
        w.finish()


def _unchunked_seed(path: Path) -> None:
    from mcap.writer import Writer as McapWriter
    t = 1_700_000_000_000_000_000 + np.arange(30, dtype=np.int64) * 10_000_000
    rng = np.random.default_rng(8)
    with open(path, "wb") as fh:
        w = McapWriter(fh, use_chunking=False, repeat_channels=False, repeat_schemas=False)
        w.start("ros2", "fuzz-seed")
        for topic, name, payloads in (
                ("/imu", S.IMU, cdr.encode(S.IMU, t, "imu", angular_velocity=rng.normal(size=(30, 3)))),
                ("/mag", S.MAGNETIC_FIELD, cdr.encode(S.MAGNETIC_FIELD, t, "imu",
                                                    magnetic_field=rng.normal(size=(30, 3)) * 3e-6 + 3e-5))):
            cid = w.register_channel(topic, "cdr", w.register_schema(name, "ros2msg", S.MSGDEF_TEXT[name].encode()))
            for ti, p in zip(t.tolist(), payloads):
                w.add_message(cid, ti, p, ti)
        w.finish()


def _fused_seed(path: Path, copy_from: Path) -> None:
    """write_fused of a small synthetic estimate, with the input copied (so read_log works too)."""
    from fusion.types import Estimate
    from logs.writer import write_fused
    rng = np.random.default_rng(9)
    k = 12
    q = rng.normal(size=(k, 4))
    a = rng.normal(size=(k, 3, 3)) * 1e-2
    est = Estimate(estimator="isam2", frame="ned", t_ns=1_700_000_000_000_000_000 + np.arange(k, dtype=np.int64) * 100_000_000,
                   q_ref_body_wxyz=q / np.linalg.norm(q, axis=1, keepdims=True),
                   gyro_bias_body_rad_s=rng.normal(size=(k, 3)) * 1e-3, cov_att_rad2=a @ a.transpose(0, 2, 1),
                   cov_bias_rad2_s2=np.tile(np.eye(3) * 1e-8, (k, 1, 1)), omega_body_rad_s=rng.normal(size=(k, 3)))
    write_fused(path, est, copy_from=str(copy_from))


SMALL_SEEDS = ("lab_turn", "lab_turn_chunks", "mcap_lz4", "mcap_none", "unchunked", "fused")


def make_seeds(folder, *, real: bool = True) -> dict[str, Path]:
    """Write the seed logs into ``folder`` (deterministic); returns name -> path.

    ``lab_turn``: simulate('lab-turn', seed=1, 2 s) via write_log (one zstd chunk);
    ``lab_turn_chunks``: the same scenario, seed 2, in 4 KiB chunks; ``mcap_lz4`` / ``mcap_none``:
    written by mcap's own Writer with lz4 / uncompressed 2 KiB chunks; ``unchunked``: top-level
    Message records; ``fused``: a write_fused output copying ``lab_turn``; with ``real``, the
    ROS 2 recordings in ../shared/data/ros2_mcap when present.
    """
    from fusion.simulate.scenarios import simulate
    from logs.writer import write_log
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    out: dict[str, Path] = {}
    out["lab_turn"] = folder / "lab_turn.mcap"
    write_log(out["lab_turn"], simulate("lab-turn", seed=1, duration_s=2.0))
    out["lab_turn_chunks"] = folder / "lab_turn_chunks.mcap"
    with _small_chunks(4096):
        write_log(out["lab_turn_chunks"], simulate("lab-turn", seed=2, duration_s=2.0))
    out["mcap_lz4"] = folder / "mcap_lz4.mcap"
    _mcap_ros2_seed(out["mcap_lz4"], "lz4", 2048)
    out["mcap_none"] = folder / "mcap_none.mcap"
    _mcap_ros2_seed(out["mcap_none"], "none", 2048)
    out["unchunked"] = folder / "unchunked.mcap"
    _unchunked_seed(out["unchunked"])
    out["fused"] = folder / "fused.mcap"
    _fused_seed(out["fused"], out["lab_turn"])
    if real and ROS2_DATA.is_dir():
        for p in sorted(ROS2_DATA.glob("*.mcap")):
            out["real_" + p.stem] = p
    return out


# ---------------------------------------------------------------------------------------------
# Layout: where every interesting field of an MCAP file sits

@dataclass(slots=True)
class Field:
    name: str                 # e.g. "chunk.uncompressed_size", "message.cdr.frame_id_len"
    offset: int               # in the buffer the layout was taken of (the file, or a chunk's records)
    size: int                 # bytes
    kind: str                 # "int" (little-endian unsigned), "f64", "bytes" (a string's content)
    record: int               # index of the enclosing record in its Layout
    len_offset: int = -1      # "bytes": offset of its u32 length prefix
    is_length: bool = False   # "int": a claimed length (record, string, map, chunk, CDR string/array)


@dataclass(slots=True)
class Msg:
    record: int
    channel_id: int
    schema: str
    payload: int              # payload offset in the buffer
    payload_len: int
    strlens: Optional[tuple]  # the CDR string lengths (None: not one of our types, or does not fit)
    stamp: Optional[int] = None   # offset of header.stamp.sec when the layout is known


@dataclass
class Record:
    opcode: int
    start: int
    end: int
    fields: list
    chunk: Optional["ChunkInfo"] = None


@dataclass
class ChunkInfo:
    compression: str
    records: bytes            # decompressed
    inner: "Layout"


@dataclass
class Layout:
    buf: bytes
    records: list = field(default_factory=list)
    messages: list = field(default_factory=list)
    clean_end: int = 0        # where the walk stopped (damage or end)

    def all_fields(self):
        """Record-level fields (not CDR payload fields: see ``cdr_fields``)."""
        for i, r in enumerate(self.records):
            if r.fields is None:                       # a Message record: its fields made on demand
                yield Field("message.record_length", r.start + 1, 8, "int", i, is_length=True)
                yield Field("message.opcode", r.start, 1, "int", i)
                for name, off, size in _MESSAGE_FIELDS:
                    if r.start + off + size <= r.end:
                        yield Field(f"message.{name}", r.start + off, size, "int", i)
            else:
                yield from r.fields

    def chunks(self) -> list:
        return [i for i, r in enumerate(self.records) if r.chunk is not None]


_SPECS = {
    0x01: (("profile", "str"), ("library", "str")),
    0x02: (("summary_start", "u64"), ("summary_offset_start", "u64"), ("summary_crc", "u32")),
    0x03: (("id", "u16"), ("name", "str"), ("encoding", "str"), ("data", "str")),
    0x04: (("id", "u16"), ("schema_id", "u16"), ("topic", "str"), ("message_encoding", "str"), ("metadata", "map")),
    0x05: (("channel_id", "u16"), ("sequence", "u32"), ("log_time", "u64"), ("publish_time", "u64")),
    0x06: (("message_start_time", "u64"), ("message_end_time", "u64"), ("uncompressed_size", "u64L"),
           ("uncompressed_crc", "u32"), ("compression", "str"), ("records", "blob64")),
    0x07: (("channel_id", "u16"), ("records", "blob32")),
    0x08: (("message_start_time", "u64"), ("message_end_time", "u64"), ("chunk_start_offset", "u64"),
           ("chunk_length", "u64L"), ("message_index_offsets", "blob32"), ("message_index_length", "u64L"),
           ("compression", "str"), ("compressed_size", "u64L"), ("uncompressed_size", "u64L")),
    0x09: (("log_time", "u64"), ("create_time", "u64"), ("name", "str"), ("media_type", "str"),
           ("data", "blob64"), ("crc", "u32")),
    0x0B: (("message_count", "u64"), ("schema_count", "u16"), ("channel_count", "u32"),
           ("attachment_count", "u32"), ("metadata_count", "u32"), ("chunk_count", "u32"),
           ("message_start_time", "u64"), ("message_end_time", "u64"), ("channel_message_counts", "blob32")),
    0x0C: (("name", "str"), ("metadata", "map")),
    0x0D: (("offset", "u64"), ("length", "u64L"), ("name", "str")),
    0x0E: (("group_opcode", "u8"), ("group_start", "u64"), ("group_length", "u64L")),
    0x0F: (("data_section_crc", "u32"),),
}
_OPNAME = {0x01: "header", 0x02: "footer", 0x03: "schema", 0x04: "channel", 0x05: "message", 0x06: "chunk",
           0x07: "message_index", 0x08: "chunk_index", 0x09: "attachment", 0x0A: "attachment_index",
           0x0B: "statistics", 0x0C: "metadata", 0x0D: "metadata_index", 0x0E: "summary_offset", 0x0F: "data_end"}
_INT_SIZE = {"u8": 1, "u16": 2, "u32": 4, "u64": 8, "u64L": 8}
MAX_PARSE_DECOMPRESSED = 64 << 20


class _Ctx:
    def __init__(self):
        self.schemas: dict[int, str] = {}
        self.channels: dict[int, str] = {}


def _u(buf, off, size) -> int:
    return int.from_bytes(buf[off:off + size], "little")


def _parse_body(buf, opcode, body, end, idx, ctx) -> list:
    prefix = _OPNAME.get(opcode, f"op{opcode:02x}")
    fields: list = []
    p = body
    values: dict = {}
    for name, kind in _SPECS.get(opcode, ()):
        if kind in _INT_SIZE:
            size = _INT_SIZE[kind]
            if p + size > end:
                break
            fields.append(Field(f"{prefix}.{name}", p, size, "int", idx, is_length=kind == "u64L"))
            values[name] = _u(buf, p, size)
            p += size
        elif kind in ("str", "map", "blob32", "blob64"):
            lsize = 8 if kind == "blob64" else 4
            if p + lsize > end:
                break
            n = _u(buf, p, lsize)
            fields.append(Field(f"{prefix}.{name}_len", p, lsize, "int", idx, is_length=True))
            if p + lsize + n > end:
                break
            content = p + lsize
            if kind == "str" or (kind == "blob32" and opcode == 0x03):
                fields.append(Field(f"{prefix}.{name}", content, n, "bytes", idx, len_offset=p))
            values[name] = bytes(buf[content:content + n])
            if kind == "map":
                q = content
                while q + 4 <= content + n:          # string -> string entries
                    for part in ("key", "value"):
                        if q + 4 > content + n:
                            break
                        m = _u(buf, q, 4)
                        fields.append(Field(f"{prefix}.{name}.{part}_len", q, 4, "int", idx, is_length=True))
                        if q + 4 + m > content + n:
                            q = content + n
                            break
                        fields.append(Field(f"{prefix}.{name}.{part}", q + 4, m, "bytes", idx, len_offset=q))
                        q += 4 + m
            p = content + n
    if opcode == 0x03 and "name" in values and "id" in values:
        ctx.schemas[values["id"]] = S.canonical_schema_name(values["name"].decode("utf-8", "replace"))
    elif opcode == 0x04 and "schema_id" in values and "id" in values:
        ctx.channels[values["id"]] = ctx.schemas.get(values["schema_id"], "")
    return fields, values


_CDR_CACHE: dict = {}


def _cdr_layout(schema: str, strlens: tuple):
    """(names, formats, offsets, pending) of ``schema`` for the string lengths known so far (cached)."""
    key = (schema, strlens)
    if key not in _CDR_CACHE:
        names, formats, offsets, _end, pending = cdr._walk(cdr.LAYOUT_SPECS[schema], strlens)
        items = []
        for name, fmt, off in zip(names[1:], formats[1:], offsets[1:]):
            kind, count = (fmt[0], fmt[1][0]) if isinstance(fmt, tuple) else (fmt, 1)
            kind = kind.lstrip("<")
            if not kind.startswith("S"):
                items.append((name, off, np.dtype(kind).itemsize, count, kind == "f8"))
        _CDR_CACHE[key] = (items, pending)
    return _CDR_CACHE[key]


def _cdr_strlens(buf, payload: int, n: int, schema: str) -> Optional[tuple]:
    """The string lengths of one CDR payload of our types, or None when the payload does not fit."""
    if schema not in cdr.LAYOUT_SPECS or n < 8:
        return None
    strlens: tuple = ()
    for _ in range(4):
        _items, pending = _cdr_layout(schema, strlens)
        if pending is None:
            return strlens
        if pending + 4 > n:
            return strlens
        value = _u(buf, payload + pending, 4)
        if value > n:
            return strlens
        strlens += (value,)
    return None


def cdr_fields(buf, m: "Msg") -> list:
    """Fields of one message's CDR payload (computed on demand: there are many messages)."""
    if m.strlens is None:
        return []
    items, _pending = _cdr_layout(m.schema, m.strlens)
    fields = [Field("message.cdr.encapsulation", m.payload, 4, "bytes", m.record)]
    for name, off, size, count, is_float in items:
        if off + size * count > m.payload_len:
            break
        for j in range(count):
            fields.append(Field(f"message.cdr.{name}" + (f"[{j}]" if count > 1 else ""), m.payload + off + j * size,
                                size, "f64" if is_float else "int", m.record,
                                is_length=name.endswith("_len") or name == "transforms_length"))
    return fields


def _stamp_offset(m: "Msg") -> Optional[int]:
    if m.strlens is None:
        return None
    for name, off, size, _count, _f in _cdr_layout(m.schema, m.strlens)[0]:
        if name == "sec":
            return m.payload + off if off + 8 <= m.payload_len else None
    return None


_MESSAGE_FIELDS = (("channel_id", 9, 2), ("sequence", 11, 4), ("log_time", 15, 8), ("publish_time", 23, 8))


def decompress_chunk(compression: str, data: bytes, claimed: int) -> Optional[bytes]:
    if claimed > MAX_PARSE_DECOMPRESSED:
        return None
    try:
        if compression == "zstd":
            if zstandard.frame_content_size(data) not in (-1, claimed):
                return None
            out = zstandard.decompress(data, max_output_size=max(claimed, 1))
        elif compression == "lz4":
            out = lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=claimed + 1)
        elif compression == "":
            out = bytes(data)
        else:
            return None
    except Exception:
        return None
    return out if len(out) == claimed else None


def parse_layout(buf: bytes, *, top: bool = True, ctx: Optional[_Ctx] = None) -> Layout:
    """Walk ``buf`` (a whole file, or with ``top=False`` a chunk's records) and map its fields.

    Tolerant: stops at the first record that does not fit; ``clean_end`` says where.
    """
    ctx = ctx or _Ctx()
    lay = Layout(buf=buf)
    pos = len(MAGIC) if top else 0
    if top and buf[:len(MAGIC)] != MAGIC:
        lay.clean_end = 0
        return lay
    size = len(buf)
    while pos + 9 <= size:
        opcode, length = struct.unpack_from("<BQ", buf, pos)
        body, end = pos + 9, pos + 9 + length
        if end > size:
            break
        idx = len(lay.records)
        if opcode == 0x05:
            rec = Record(opcode, pos, end, None)
            if end - body >= 22:
                cid = _u(buf, body, 2)
                schema = ctx.channels.get(cid, "")
                m = Msg(idx, cid, schema, body + 22, end - body - 22,
                        _cdr_strlens(buf, body + 22, end - body - 22, schema))
                m.stamp = _stamp_offset(m)
                lay.messages.append(m)
            lay.records.append(rec)
            pos = end
            continue
        prefix = _OPNAME.get(opcode, f"op{opcode:02x}")
        fields = [Field(f"{prefix}.record_length", pos + 1, 8, "int", idx, is_length=True),
                  Field(f"{prefix}.opcode", pos, 1, "int", idx)]
        more, values = _parse_body(buf, opcode, body, end, idx, ctx)
        fields += more
        rec = Record(opcode, pos, end, fields)
        if opcode == 0x06 and "records" in values and "compression" in values:
            comp = values["compression"].decode("utf-8", "replace")
            records = decompress_chunk(comp, values["records"], values.get("uncompressed_size", -1))
            if records is not None:
                rec.chunk = ChunkInfo(comp, records, parse_layout(records, top=False, ctx=ctx))
        lay.records.append(rec)
        pos = end
        if top and opcode == 0x02:
            break
    lay.clean_end = pos
    return lay


# ---------------------------------------------------------------------------------------------
# Building blocks


def compress(compression: str, records: bytes, ch=None) -> bytes:
    if compression == "zstd":
        if ch is not None and chance(ch, 20):
            return zstandard.ZstdCompressor(write_content_size=False).compress(records)
        return zstandard.compress(records)
    if compression == "lz4":
        return lz4.frame.compress(records)
    return records


def chunk_record(data: bytes, rec: Record, records: bytes, *, compression: Optional[str] = None,
                 crc: str = "fix", claimed: Optional[int] = None, ch=None) -> bytes:
    """A new Chunk record for ``rec`` with ``records`` inside (times copied from the old one)."""
    times = data[rec.start + 9:rec.start + 25]
    old_crc = data[rec.start + 33:rec.start + 37] if rec.end - rec.start >= 37 else b"\0\0\0\0"
    comp = rec.chunk.compression if compression is None and rec.chunk else (compression or "")
    packed = compress(comp, records, ch)
    crc_bytes = {"fix": struct.pack("<I", zlib.crc32(records)), "zero": b"\0\0\0\0", "stale": old_crc}[crc]
    body = (times + struct.pack("<Q", len(records) if claimed is None else claimed) + crc_bytes
            + struct.pack("<I", len(comp)) + comp.encode() + struct.pack("<Q", len(packed)) + packed)
    return struct.pack("<BQ", 0x06, len(body)) + body


def replace_record(data: bytes, rec: Record, new: bytes) -> bytes:
    return data[:rec.start] + new + data[rec.end:]


def set_int(buf: bytearray, f: Field, value: int) -> None:
    buf[f.offset:f.offset + f.size] = (value % (1 << (8 * f.size))).to_bytes(f.size, "little")


def interesting_ints(ch, f: Field, buf, remaining: int) -> int:
    """A value for the integer field ``f``: edges of its width, huge lengths, the original +- 1."""
    bits = 8 * f.size
    orig = _u(buf, f.offset, f.size)
    cands = [0, 1, 2, 3, 7, 8, (1 << bits) - 1, 1 << (bits - 1), (1 << (bits - 1)) - 1, 0x7F, 0x80, 0xFF, 0x100,
             orig + 1, orig - 1, orig * 2, orig // 2, orig + 8]
    if bits >= 32:
        cands += [1 << 31, 0xFFFFFFFF, 0xFFFFFFFE, 1 << 16]
    if bits == 64:
        cands += [1 << 32, 1 << 62, 1 << 63, (1 << 63) + 1, (1 << 64) - 1, 1 << 40]
    cands += [remaining, remaining + 1, remaining - 1, ch.randint(0, (1 << bits) - 1)]
    return pick(ch, cands)


HUGE = (1 << 62, 1 << 63, (1 << 64) - 1, 1 << 32, 0xFFFFFFFF, 1 << 40, 1 << 31)
FLOATS = (float("nan"), float("inf"), -float("inf"), 1e308, -1e308, 5e-324, 0.0, -0.0, 1e5, -1e5, 35.0,
          4.363323129985824, 1e-3, 1.0)
STRINGS = (b"", b"zstd", b"lz4", b"gzip", b"ZSTD", b"bz2", b"ros2msg", b"ros2idl", b"jsonschema", b"protobuf",
           b"cdr", b"json", b"\xff\xfe\xfd", b"\x00", b"/imu", b"/mag", b"/gnss", b"/truth/attitude",
           S.IMU.encode(), S.MAGNETIC_FIELD.encode(), S.NAV_SAT_FIX.encode(), b"sensor_msgs/Imu",
           b"site", b"orbit", b"nan", b"inf", b"-1e400", b"1 garbage", b"2 garbage", b"eci", b"ned", b"body",
           b"\xe2\x82", "\u00e9t\u00e9".encode())


# ---------------------------------------------------------------------------------------------
# Mutators: (data, layout, chooser) -> (new data, description)

def m_bit_flips(data, lay, ch):
    buf = bytearray(data)
    k = ch.randint(1, 8)
    where = []
    for _ in range(k):
        i = ch.randint(0 if chance(ch, 5) else min(8, len(buf) - 1), len(buf) - 1)
        b = ch.randint(0, 7)
        buf[i] ^= 1 << b
        where.append(i)
    return bytes(buf), f"bit flips at {where}"


def m_byte_span(data, lay, ch):
    buf = bytearray(data)
    i = ch.randint(8, len(buf) - 1)
    n = min(ch.randint(1, 32), len(buf) - i)
    mode = ch.randint(0, 2)
    fill = (bytes(ch.randint(0, 255) for _ in range(n)), b"\0" * n, b"\xff" * n)[mode]
    buf[i:i + n] = fill
    return bytes(buf), f"{n} bytes at {i} set ({('random', 'zero', 'ff')[mode]})"


def _int_fields(lay, lengths_only=False):
    return [f for f in lay.all_fields() if f.kind == "int" and (f.is_length or not lengths_only)]


def m_field_int(data, lay, ch, *, huge=False):
    fields = _int_fields(lay, lengths_only=huge)
    if not fields:
        return m_bit_flips(data, lay, ch)
    f = pick(ch, fields)
    value = pick(ch, HUGE) if huge else interesting_ints(ch, f, data, len(data) - f.offset - f.size)
    buf = bytearray(data)
    set_int(buf, f, value)
    return bytes(buf), f"{f.name} at {f.offset} = {value}"


def m_huge_length(data, lay, ch):
    return m_field_int(data, lay, ch, huge=True)


def _pick_chunk(lay, ch) -> Optional[int]:
    chunks = lay.chunks()
    return pick(ch, chunks) if chunks else None


def _crc_mode(ch) -> str:
    return pick(ch, ("fix",) * 8 + ("stale", "zero"))


def _inner(data, lay, ch, fn, what):
    """Apply ``fn(records_bytearray, inner_layout) -> description`` inside one chunk, recompress."""
    ci = _pick_chunk(lay, ch)
    if ci is None:            # no decodable chunk: act on the top level (unchunked files)
        buf = bytearray(data)
        desc = fn(buf, lay)
        return bytes(buf), f"top-level {what}: {desc}"
    rec = lay.records[ci]
    records = bytearray(rec.chunk.records)
    desc = fn(records, rec.chunk.inner)
    crc = _crc_mode(ch)
    return (replace_record(data, rec, chunk_record(data, rec, bytes(records), crc=crc, ch=ch)),
            f"chunk {ci} {what}: {desc} (crc {crc})")


def m_inner_field_int(data, lay, ch):
    def fn(buf, inner):
        msgs = [m for m in inner.messages if m.strlens is not None]
        if msgs and chance(ch, 60):
            fields = [f for f in cdr_fields(buf, pick(ch, msgs)) if f.kind == "int"]
        else:
            fields = _int_fields(inner)
        if not fields:
            return "no fields"
        f = pick(ch, fields)
        huge = f.is_length and chance(ch, 40)
        value = pick(ch, HUGE) if huge else interesting_ints(ch, f, buf, len(buf) - f.offset - f.size)
        set_int(buf, f, value)
        return f"{f.name} at {f.offset} = {value}"
    return _inner(data, lay, ch, fn, "field")


def _messages(inner, schema=None):
    return [m for m in inner.messages if m.stamp is not None and (schema is None or m.schema == schema)]


def m_values(data, lay, ch):
    """Float fields of one message, or of a run of one channel's messages (a clip level), changed."""
    def fn(buf, inner):
        msgs = _messages(inner)
        if not msgs:
            return "no messages"
        m0 = pick(ch, msgs)
        floats = [f for f in cdr_fields(buf, m0) if f.kind == "f64"]
        if not floats:
            return "no floats"
        f0 = pick(ch, floats)
        value = pick(ch, FLOATS) if chance(ch, 80) else float(np.frombuffer(bytes(ch.randint(0, 255) for _ in range(8)))[0])
        same = [m for m in msgs if m.channel_id == m0.channel_id]
        start = same.index(m0)
        run = same[start:start + (ch.randint(1, 40) if chance(ch, 50) else 1)]
        for m in run:
            for f in cdr_fields(buf, m):
                if f.name == f0.name:
                    buf[f.offset:f.offset + 8] = struct.pack("<d", value)
        return f"{f0.name} = {value!r} in {len(run)} messages of channel {m0.channel_id}"
    return _inner(data, lay, ch, fn, "values")


def _stamp_ns(buf, m) -> int:
    sec, nsec = struct.unpack_from("<iI", buf, m.stamp)
    return sec * 1_000_000_000 + nsec


def _put_stamp(buf, m, t_ns: int) -> None:
    sec, nsec = divmod(t_ns, 1_000_000_000)
    struct.pack_into("<iI", buf, m.stamp, max(min(sec, 2**31 - 1), -2**31), nsec)


def m_stamps(data, lay, ch):
    """header.stamp (and log_time) of messages: duplicates, steps back, jumps, zero, odd fields."""
    def fn(buf, inner):
        msgs = _messages(inner)
        if not msgs:
            return "no messages"
        m = pick(ch, msgs)
        same = [x for x in msgs if x.channel_id == m.channel_id]
        i = same.index(m)
        op = ch.randint(0, 8)
        t = _stamp_ns(buf, m)
        if op == 0 and i > 0:                                   # duplicate of the previous stamp
            _put_stamp(buf, m, _stamp_ns(buf, same[i - 1]))
            return f"stamp of message {i} duplicates message {i - 1}"
        if op == 1:                                             # a step backwards
            _put_stamp(buf, m, t - ch.randint(1, 10) * 10_000_000)
            return f"stamp of message {i} steps back"
        if op == 2:                                             # a jump forward of the rest: a gap
            jump = pick(ch, (1, 30, 3600, 10**6)) * 1_000_000_000
            for x in same[i:]:
                _put_stamp(buf, x, _stamp_ns(buf, x) + jump)
            return f"stamps from message {i} jump by {jump} ns"
        if op == 3:
            struct.pack_into("<iI", buf, m.stamp, 0, 0)
            return f"stamp of message {i} zero"
        if op == 4:
            struct.pack_into("<iI", buf, m.stamp, pick(ch, (-1, -2**31, 2**31 - 1)), pick(ch, (0, 999_999_999, 2**32 - 1)))
            return f"stamp of message {i} extreme"
        if op == 5:                                             # every stamp of the channel reversed
            ts = [_stamp_ns(buf, x) for x in same]
            for x, tt in zip(same, reversed(ts)):
                _put_stamp(buf, x, tt)
            return f"stamps of channel {m.channel_id} reversed"
        if op == 6:                                             # all stamps equal
            for x in same:
                _put_stamp(buf, x, t)
            return f"stamps of channel {m.channel_id} all equal"
        if op == 7:                                             # log_time
            off = inner.records[m.record].start + 9 + 6
            value = pick(ch, (0, 2**63, 2**64 - 1, 2**63 - 1, 1))
            struct.pack_into("<Q", buf, off, value)
            return f"log_time of message {i} = {value}"
        x = [y for y in same[i:i + ch.randint(1, 20)]]
        for y in x:
            struct.pack_into("<iI", buf, y.stamp, 0, 0)
        return f"stamps of {len(x)} messages zero"
    return _inner(data, lay, ch, fn, "stamps")


def _splice_records(buf, inner, ch):
    """Remove / duplicate / swap records, or remove a run of one channel (a gap)."""
    recs = inner.records
    if not recs:
        return bytes(buf), "no records"
    op = ch.randint(0, 3)
    spans = [(r.start, r.end) for r in recs]
    if op == 0:
        i = ch.randint(0, len(recs) - 1)
        a, b = spans[i]
        return bytes(buf[:a] + buf[b:]), f"record {i} (opcode {recs[i].opcode:#x}) removed"
    if op == 1:
        i = ch.randint(0, len(recs) - 1)
        j = ch.randint(0, len(recs))
        a, b = spans[i]
        at = spans[j][0] if j < len(recs) else spans[-1][1]
        return bytes(buf[:at] + buf[a:b] + buf[at:]), f"record {i} duplicated before {j}"
    if op == 2 and len(recs) > 1:
        i = ch.randint(0, len(recs) - 2)
        (a, b), (c, d) = spans[i], spans[i + 1]
        return bytes(buf[:a] + buf[c:d] + buf[a:b] + buf[d:]), f"records {i} and {i + 1} swapped"
    msgs = inner.messages
    if not msgs:
        return bytes(buf), "no messages"
    cid = pick(ch, msgs).channel_id
    same = [m for m in msgs if m.channel_id == cid]
    i = ch.randint(0, len(same) - 1)
    n = ch.randint(1, max(1, len(same) - i))
    drop = {m.record for m in same[i:i + n]}
    out = bytearray(buf[:spans[0][0]])
    for k, (a, b) in enumerate(spans):
        if k not in drop:
            out += buf[a:b]
    out += buf[spans[-1][1]:]
    return bytes(out), f"{n} messages of channel {cid} from {i} removed (a gap)"


def m_records(data, lay, ch):
    ci = _pick_chunk(lay, ch)
    if ci is None or chance(ch, 30):
        body = bytearray(data)
        top = Layout(buf=data, records=lay.records[:len(lay.records)], messages=lay.messages)
        new, desc = _splice_records(body, top, ch)
        return new, f"top level: {desc}"
    rec = lay.records[ci]
    new, desc = _splice_records(bytearray(rec.chunk.records), rec.chunk.inner, ch)
    crc = _crc_mode(ch)
    return replace_record(data, rec, chunk_record(data, rec, new, crc=crc, ch=ch)), f"chunk {ci}: {desc} (crc {crc})"


def record_boundaries(lay) -> list[int]:
    out = sorted({r.start for r in lay.records} | {r.end for r in lay.records} | {len(MAGIC)})
    return out


def m_truncate(data, lay, ch):
    if chance(ch, 70) or not lay.chunks():
        cuts = record_boundaries(lay) + [len(data) - 1, len(data) - 8]
        cut = pick(ch, cuts) + pick(ch, (0, 0, 0, 1, 9, -1, 5))
        cut = max(0, min(cut, len(data)))
        return data[:cut], f"truncated at {cut} of {len(data)}"
    ci = pick(ch, lay.chunks())
    rec = lay.records[ci]
    inner_cuts = record_boundaries(rec.chunk.inner) + [len(rec.chunk.records)]
    cut = max(0, pick(ch, inner_cuts) + pick(ch, (0, 0, 1, 9, -1)))
    records = rec.chunk.records[:cut]
    new = chunk_record(data, rec, records, crc=_crc_mode(ch), ch=ch)
    tail = chance(ch, 50)
    out = data[:rec.start] + new + (data[rec.end:] if tail else b"")
    return out, f"chunk {ci} records cut at {cut}" + ("" if tail else ", file ends there")


def m_string(data, lay, ch):
    """Replace a string's bytes; usually its length prefix and record length follow (consistent)."""
    use_inner = lay.chunks() and chance(ch, 40)
    if use_inner:
        ci = pick(ch, lay.chunks())
        rec = lay.records[ci]
        target, tlay = bytearray(rec.chunk.records), rec.chunk.inner
    else:
        target, tlay = bytearray(data), lay
    strings = [f for f in tlay.all_fields() if f.kind == "bytes" and f.len_offset >= 0]
    msgs = [m for m in tlay.messages if m.strlens]
    if msgs and chance(ch, 30):                           # a CDR string (frame_id): no record length fix
        strings = [f for f in cdr_fields(target, pick(ch, msgs)) if f.name.endswith("frame_id_len")]
        if strings:
            f = strings[0]
            set_int(target, f, interesting_ints(ch, f, target, 0))
            desc = f"CDR {f.name} = {_u(target, f.offset, 4)}"
            if use_inner:
                return replace_record(data, rec, chunk_record(data, rec, bytes(target), crc=_crc_mode(ch), ch=ch)), \
                    f"chunk {ci}: {desc}"
            return bytes(target), desc
    if not strings:
        return m_bit_flips(data, lay, ch)
    f = pick(ch, strings)
    old = bytes(target[f.offset:f.offset + f.size])
    new = pick(ch, STRINGS + (old[:-1], old + b"x", old * 2, old.upper(), b"\xff" + old[1:]))
    delta = len(new) - f.size
    target[f.offset:f.offset + f.size] = new
    consistent = chance(ch, 85)
    if consistent:
        struct.pack_into("<I", target, f.len_offset, len(new))
        r = tlay.records[f.record]
        length = struct.unpack_from("<Q", target, r.start + 1)[0]
        struct.pack_into("<Q", target, r.start + 1, length + delta)
        # an enclosing map's byte length, when the string sits in one (channel / metadata maps)
        for g in r.fields:
            if g.name.endswith("metadata_len") and g.offset < f.offset:
                struct.pack_into("<I", target, g.offset, struct.unpack_from("<I", target, g.offset)[0] + delta)
    desc = f"{f.name} {old[:24]!r} -> {new[:24]!r}" + ("" if consistent else " (lengths stale)")
    if use_inner:
        return replace_record(data, rec, chunk_record(data, rec, bytes(target), crc=_crc_mode(ch), ch=ch)), \
            f"chunk {ci}: {desc}"
    return bytes(target), desc


def m_recompress(data, lay, ch):
    """A chunk rewritten with another codec, or claiming another uncompressed size."""
    ci = _pick_chunk(lay, ch)
    if ci is None:
        return m_field_int(data, lay, ch)
    rec = lay.records[ci]
    op = ch.randint(0, 3)
    if op == 0:
        comp = pick(ch, ("", "lz4", "zstd"))
        return replace_record(data, rec, chunk_record(data, rec, rec.chunk.records, compression=comp, ch=ch)), \
            f"chunk {ci} recompressed as {comp!r}"
    if op == 1:
        claimed = pick(ch, HUGE + (len(rec.chunk.records) + 1, len(rec.chunk.records) - 1, 0))
        return replace_record(data, rec, chunk_record(data, rec, rec.chunk.records, claimed=claimed, ch=ch)), \
            f"chunk {ci} claims {claimed} bytes uncompressed"
    if op == 2 and rec.chunk.compression == "zstd":
        return _zstd_huge_frame(data, lay, ci, ch)
    # codec name and data disagree (zstd data labelled lz4, ...)
    comp = pick(ch, ("", "lz4", "zstd"))
    new = bytearray(chunk_record(data, rec, rec.chunk.records, compression=comp, ch=ch))
    label = pick(ch, (b"zstd", b"lz4\0", b"\0\0\0\0"))
    n = struct.unpack_from("<I", new, 9 + 28)[0]
    if n == 4:
        new[9 + 32:9 + 36] = label
    return replace_record(data, rec, bytes(new)), f"chunk {ci} {comp!r} data labelled {label!r}"


def _zstd_huge_frame(data, lay, ci, ch):
    """The zstd frame header's content size set to all ones (a frame claiming a huge output)."""
    rec = lay.records[ci]
    new = bytearray(chunk_record(data, rec, rec.chunk.records, compression="zstd"))
    n = struct.unpack_from("<I", new, 9 + 28)[0]
    frame = 9 + 32 + n + 8
    fhd = new[frame + 4]
    fcs_flag, single, did_flag = fhd >> 6, (fhd >> 5) & 1, fhd & 3
    fcs = (1 if single else 0, 2, 4, 8)[fcs_flag]
    at = frame + 5 + (0 if single else 1) + (0, 1, 2, 4)[did_flag]
    if fcs:
        new[at:at + fcs] = b"\xff" * fcs
    return replace_record(data, rec, bytes(new)), f"chunk {ci} zstd frame claims a huge content size ({fcs} bytes)"


def systematic_cases(seeds: dict, layouts: dict, inner_cap: int = 150, names=SMALL_SEEDS,
                     top_cap: int = 10**9):
    """(label, seed name, bytes): truncations, removals and duplications at every record (at most
    ``top_cap`` top-level records, evenly spread, and ``inner_cap`` boundaries inside a chunk)."""
    for name in names:
        data = seeds[name]
        lay = layouts[name]
        step = max(1, -(-len(lay.records) // top_cap))
        for i, r in list(enumerate(lay.records))[::step]:
            yield f"{name}: truncated at record {i} start", name, data[:r.start]
            yield f"{name}: truncated 1 byte into record {i}", name, data[:r.start + 1]
            yield f"{name}: record {i} (opcode {r.opcode:#x}) removed", name, data[:r.start] + data[r.end:]
            yield f"{name}: record {i} duplicated", name, data[:r.end] + data[r.start:r.end] + data[r.end:]
        yield f"{name}: truncated 1 byte short", name, data[:-1]
        chunks = lay.chunks()
        if chunks:
            rec = lay.records[chunks[0]]
            bounds = record_boundaries(rec.chunk.inner)
            step = max(1, len(bounds) // inner_cap)
            for cut in bounds[::step]:
                new = chunk_record(data, rec, rec.chunk.records[:cut], crc="fix")
                yield f"{name}: chunk {chunks[0]} records cut at {cut}", name, replace_record(data, rec, new)


MUTATORS: tuple[tuple[str, Callable, int], ...] = (
    # name, function, weight
    ("bit_flips", m_bit_flips, 10),
    ("byte_span", m_byte_span, 5),
    ("field_int", m_field_int, 12),
    ("huge_length", m_huge_length, 8),
    ("inner_field_int", m_inner_field_int, 14),
    ("values", m_values, 10),
    ("stamps", m_stamps, 12),
    ("records", m_records, 10),
    ("truncate", m_truncate, 10),
    ("string", m_string, 10),
    ("recompress", m_recompress, 6),
)
_WEIGHTED = tuple(name for name, _, w in MUTATORS for _ in range(w))
_BY_NAME = {name: fn for name, fn, _ in MUTATORS}


def mutate(data: bytes, ch, *, layout: Optional[Layout] = None, max_mutations: int = 3) -> tuple[bytes, list]:
    """1..max_mutations mutations in a row; returns the bytes and one description each."""
    descs = []
    k = ch.randint(1, max_mutations)
    for i in range(k):
        lay = layout if (i == 0 and layout is not None) else parse_layout(data)
        if len(data) < 16:
            break
        name = pick(ch, _WEIGHTED)
        data, desc = _BY_NAME[name](data, lay, ch)
        descs.append(f"{name}: {desc}")
    return data, descs


# ---------------------------------------------------------------------------------------------
# The contract

@dataclass
class Outcome:
    read: str = ""            # "ok" or the exception's class name
    info: str = ""
    fused: str = ""
    cli: dict = field(default_factory=dict)
    violations: list = field(default_factory=list)
    seconds: dict = field(default_factory=dict)


def _sha(path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def _short_tb(exc: BaseException) -> str:
    tb = traceback.extract_tb(exc.__traceback__)
    where = " <- ".join(f"{Path(f.filename).name}:{f.lineno} {f.name}" for f in reversed(tb[-4:]))
    msg = str(exc).splitlines()[0] if str(exc) else ""
    return f"{type(exc).__name__}: {msg[:200]} [{where}]"


def _check_api(fn, path, name, out: Outcome, what: str):
    from fusion.errors import LogError
    t = time.perf_counter()
    result = None
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            result = fn(path)
        status = "ok"
    except LogError as exc:
        status = type(exc).__name__
        msg = str(exc)
        if "\n" in msg:
            out.violations.append(f"{what}: {status} message has {msg.count(chr(10)) + 1} lines: {msg[:300]!r}")
        if name not in msg:
            out.violations.append(f"{what}: {status} message does not name the file {name!r}: {msg[:300]!r}")
    except Exception as exc:  # noqa: BLE001 - the contract: nothing but LogError escapes
        status = type(exc).__name__
        out.violations.append(f"{what}: unhandled {_short_tb(exc)}")
    out.seconds[what] = time.perf_counter() - t
    return status, result


def _cli(argv: list) -> tuple[int, str, str]:
    from fusion.cli import main
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se), warnings.catch_warnings():
        warnings.simplefilter("error")
        rc = main(argv)
    return rc, so.getvalue(), se.getvalue()


def _check_cli(argv: list, name: str, out: Outcome, what: str) -> int:
    t = time.perf_counter()
    try:
        rc, _stdout, err = _cli(argv)
    except BaseException as exc:  # noqa: BLE001 - main() must not raise
        out.violations.append(f"{what}: main() raised {_short_tb(exc)}")
        return -1
    out.seconds[what] = time.perf_counter() - t
    out.cli[what] = rc
    if rc not in (0, 2):
        detail = err.strip()[:300]
        if rc == 3:
            try:
                _cli(["--debug"] + argv)
            except Exception as exc:  # noqa: BLE001 - the traceback, for the report
                detail = _short_tb(exc)
        out.violations.append(f"{what}: exit {rc}: {detail}")
    elif rc == 2:
        lines = err.splitlines()
        if len(lines) != 1 or not lines[0].startswith("error: "):
            out.violations.append(f"{what}: exit 2 but stderr is not one 'error:' line: {err[:300]!r}")
        elif name not in lines[0]:
            out.violations.append(f"{what}: error line does not name the file {name!r}: {lines[0][:300]!r}")
    elif any(ln.strip() and not ln.startswith("warning: ") for ln in err.splitlines()):
        # exit 0 may warn (one 'warning:' line each: a log that names no sensor, a disturbed field), never more
        out.violations.append(f"{what}: exit 0 with stderr that is not 'warning:' lines {err[:300]!r}")
    return rc


PREVIOUS_OUTPUT = b"a previous good output\n"


def check_file(path, *, fused: bool = False, cli_run: bool = False, work_dir=None,
               run_args: tuple = ()) -> Outcome:
    """Run the contract on one (mutated) file; ``Outcome.violations`` lists every breach."""
    from logs import format_info, log_info, read_fused, read_log
    path = Path(path)
    name = path.name
    out = Outcome()
    before = _sha(path)
    out.read, _ = _check_api(read_log, path, name, out, "read_log")
    out.info, info = _check_api(log_info, path, name, out, "log_info")
    if info is not None:
        try:
            json.dumps(info, allow_nan=False)
            format_info(info)
        except Exception as exc:  # noqa: BLE001
            out.violations.append(f"log_info: result not JSON / not formattable: {_short_tb(exc)}")
    if fused:
        out.fused, _ = _check_api(read_fused, path, name, out, "read_fused")
    if cli_run:
        work = Path(work_dir) if work_dir is not None else path.parent
        target = work / "previous.fused.mcap"
        target.write_bytes(PREVIOUS_OUTPUT)
        rc = _check_cli(["info", str(path)], name, out, "cli info")
        rc = _check_cli(["run", str(path), "-o", str(target), *run_args], name, out, "cli run")
        if rc != 0 and target.read_bytes() != PREVIOUS_OUTPUT:
            out.violations.append("cli run: failed but the previous output was replaced")
        if rc == 0:
            _status, _ = _check_api(read_fused, target, target.name, out, "read_fused(output)")
        partial = [p.name for p in work.iterdir() if p.name.endswith(".partial")]
        if partial:
            out.violations.append(f"cli run: temp files left: {partial}")
    if _sha(path) != before:
        out.violations.append("the input file changed")
    return out
