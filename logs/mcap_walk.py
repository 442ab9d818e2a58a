"""One sequential pass over an MCAP file's records (``scan_mcap`` -> ``McapScan``), in bounded memory.

Reading strategy: one sequential pass over the file's records from the start (framing walked here,
records parsed by ``mcap.records``), keeping the payloads of the channels whose schema we know,
then one vectorised decode per channel (``logs.cdr``). The pass does not need the summary
section, so a file whose summary (index) is missing or cut is read like a complete one. No Python
object is made per message: a chunk whose MessageIndex records (written right after it by ours,
mcap's and rosbag2's writers) name offsets that tile the chunk exactly is read at once with numpy
(any other chunk record by record), and payloads are kept as one block of bytes per chunk and
channel (``logs.payloads.Payloads``), decoded block by block into preallocated arrays; ``read_log``
decodes only the fields it uses.

Truncated or corrupt files (decision: keep what is intact). The pass stops at the first record
that cannot be read: a record running past the end of the file, a chunk that does not decompress
or whose CRC does not match (zstd frames carry no checksum of their own), or any exception of the
mcap record classes (EndOfFile, struct.error, McapError, ValueError, ...), all caught here. Then
``notes['truncated'] = True`` and ``notes['warnings']`` says where the damage is and how much was
kept. A damaged chunk is dropped whole, so with the default 1 MiB chunks a cut costs at most
~3000 Imu messages at the end. If nothing of the gyro or magnetometer survives, ``LogError``
("truncated or corrupt MCAP ..."). A file whose data section is complete but whose summary is
missing or damaged is read in full (``notes['summary_missing'] = True``, not truncated).

Resource bounds (a hostile or corrupt file cannot exhaust memory): the file is memory-mapped, not
read; every claimed length (record, chunk records, strings) is checked against the bytes left in
the file or the chunk before anything is sliced, and a chunk's claimed uncompressed size must be at
most ``MAX_CHUNK_UNCOMPRESSED_BYTES`` (1 GiB) and at most ``MAX_CHUNK_RATIO`` (64) times its
compressed size once above ``CHUNK_RATIO_FREE_BYTES`` (64 MiB). The decompressors are capped at the
claimed size (a zstd frame whose header claims another size is rejected before allocating), so the
memory a chunk costs is bounded by its claimed size, and that by the limits. A message whose
log_time or publish_time does not fit int64 (after year 2262) is corrupt. All of these are damage
in the sense above (the walk stops there), never an exception out of ``read_log``.
"""
from __future__ import annotations

import io
import mmap
import os
import struct
import zlib
from typing import Optional

import numpy as np
import zstandard
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Attachment, Channel, DataEnd, Footer, Header, Metadata, Schema

from fusion.errors import LogError

from .cdr import FAST_SCHEMAS
from .mcap_scan import MCAP_MAGIC, MESSAGE_HEAD, ChannelData, Int64Column, McapScan, RawChunk
from .payloads import Payloads, rows_view, scatter_rows

# Exceptions the mcap library and its decompressors raise on damaged input.
_CORRUPT_ERRORS = (McapError, struct.error, ValueError, EOFError, RuntimeError, KeyError, IndexError,
                   UnicodeDecodeError, OverflowError, MemoryError, zstandard.ZstdError)

# Resource bounds (module docstring).
MAX_CHUNK_UNCOMPRESSED_BYTES = 1 << 30          # 1 GiB: mcap writers default to 1-4 MiB chunks
MAX_CHUNK_RATIO = 64                            # claimed uncompressed / compressed size ...
CHUNK_RATIO_FREE_BYTES = 64 << 20               # ... checked only above 64 MiB
_INT64_MAX = (1 << 63) - 1


# One pass over the file
#
# The record framing (MCAP spec: opcode uint8, length uint64, body) is walked here with struct
# rather than with mcap's StreamReader, whose per-record Python overhead (and per-entry parsing of
# MessageIndex records we do not need) costs ~8 us a message: 4 s for a one-hour log instead of
# ~1 s. Message records are parsed inline; every other record is parsed by mcap's own record
# classes. tests/test_logs.py checks the result against mcap's NonSeekingReader.

_RECORD = struct.Struct("<BQ")            # opcode, body length

_MESSAGE = struct.Struct("<HIQQ")         # channel_id, sequence, log_time, publish_time
_CHUNK_HEAD = struct.Struct("<QQQI")      # message_start_time, message_end_time, uncompressed_size, crc
_U32 = struct.Struct("<I")
_U64 = struct.Struct("<Q")
_PARSED = {Opcode.SCHEMA: Schema, Opcode.CHANNEL: Channel, Opcode.METADATA: Metadata, Opcode.HEADER: Header,
           Opcode.ATTACHMENT: Attachment, Opcode.DATA_END: DataEnd, Opcode.FOOTER: Footer}



class _Damage(Exception):
    """Raised inside the walk for framing that does not add up."""



def open_input(path) -> tuple:
    """Open ``path`` read-only, after checking it exists and starts with the MCAP magic."""
    name = os.fspath(path)
    if not os.path.exists(name):
        raise LogError(f"{name}: expected an MCAP file, got no such file")
    if os.path.isdir(name):
        raise LogError(f"{name}: expected an MCAP file, got a directory")
    try:
        fh = open(name, "rb")
    except OSError as exc:
        raise LogError(f"{name}: expected a readable MCAP file, got {exc.strerror}") from exc
    magic = fh.read(len(MCAP_MAGIC))
    if magic != MCAP_MAGIC:
        fh.close()
        if magic and MCAP_MAGIC.startswith(magic):
            raise LogError(f"{name}: truncated or corrupt MCAP: expected at least the 8-byte magic, "
                           f"got a {len(magic)}-byte file")
        got = "an empty file" if not magic else f"first bytes {magic!r}"
        raise LogError(f"{name}: expected an MCAP file (magic {MCAP_MAGIC!r}), got {got}: not an MCAP (bad magic)")
    fh.seek(0)
    return name, fh


def scan_mcap(path, *, keep_all: bool = False, raw_chunks: bool = False, raw_exclude_topics=(),
              eager: Optional[dict] = None) -> McapScan:
    """Read every record of ``path`` in file order (see module docstring for damaged files).

    Payloads are kept for channels whose schema ``logs.cdr`` decodes; ``keep_all`` keeps every
    channel's payloads, publish times, sequence numbers and the attachments (to copy a log).
    ``raw_chunks`` (with ``keep_all``, to copy a log into another file): a chunk that is intact, read
    from its index (``_walk_indexed_messages``), with messages of known channels only, none on
    ``raw_exclude_topics``, is kept as its record bytes (``scan.raw_chunks``, ``logs.mcap_scan.RawChunk``)
    instead of its messages; every other chunk as without it.
    ``eager`` ({topic: fields}, without ``keep_all``; a field given as (name, k) keeps its first k columns):
    those topics' messages are decoded (``logs.cdr.decode``, only ``fields`` besides the stamps) after each
    chunk and their payloads dropped (``_decode_eager``), so a one-hour 100 Hz Imu topic's ~120 MiB of payload
    bytes never exist at once; ``logs.topics.decode_topic`` joins the parts.
    """
    name, fh = open_input(path)
    with fh:
        size = os.fstat(fh.fileno()).st_size
        scan = McapScan(path=name, size_bytes=size, keep_all=keep_all or raw_chunks,
                        raw_chunks=[] if raw_chunks else None, raw_exclude_topics=frozenset(raw_exclude_topics),
                        eager={} if keep_all or raw_chunks else dict(eager or {}))
        buf = mmap.mmap(fh.fileno(), 0, access=mmap.ACCESS_READ)
        try:
            _walk_file(buf, size, scan)
        finally:
            buf.close()
    _decode_eager(scan)                   # messages outside chunks, or after the last one
    return scan


def _decode_eager(scan: McapScan) -> None:
    """Decode the kept payloads of ``scan.eager``'s topics into ``ChannelData.decoded`` and drop them. A
    channel whose schema or encodings ``decode_topic`` would refuse, or whose bytes do not decode, keeps
    its payloads (``eager_off``): ``decode_topic`` then raises its one-line error from them."""
    from . import schemas as S
    if not scan.eager:
        return
    for cd in scan.channels.values():
        fields = scan.eager.get(cd.channel.topic)
        if fields is None or cd.eager_off or not cd.payloads:
            continue
        if (cd.schema is None or cd.schema_name not in FAST_SCHEMAS or cd.channel.message_encoding != S.MESSAGE_ENCODING
                or cd.schema.encoding not in (S.SCHEMA_ENCODING, "ros2idl")):
            cd.eager_off = True
            continue
        try:
            part = decode_eager_part(cd, fields)
        except Exception:                 # undecodable: decode_topic reports it from the payloads
            cd.eager_off = True
            continue
        cd.decoded.append(part)
        cd.decoded_n += len(cd.payloads)
        cd.payloads.clear()


def decode_eager_part(cd, fields) -> dict:
    """``logs.cdr.decode`` of a channel's kept payloads with ``scan_mcap(eager=...)``'s field specs: a field given as
    (name, k) keeps its first k columns. Raises what the decoder raises."""
    from . import schemas as S
    from .cdr import decode
    text = cd.schema.data.decode("utf-8", "replace") if cd.schema.encoding == S.SCHEMA_ENCODING else None
    part = decode(cd.schema_name, cd.payloads, text, [f if isinstance(f, str) else f[0] for f in fields])
    for f in fields:
        if not isinstance(f, str):
            part[f[0]] = np.ascontiguousarray(part[f[0]][:, :f[1]])
    return part


def _walk_file(buf, size: int, scan: McapScan) -> None:
    for _ in walk_file_steps(buf, size, scan):
        pass


def walk_file_steps(buf, size: int, scan: McapScan):
    """``_walk_file`` one top-level record at a time: yields after each (a consumer may drain the
    channels' payload lists between two yields, see ``LogStream``)."""
    pos = len(MCAP_MAGIC)
    scan.intact_bytes = pos
    while True:
        try:
            if pos + 9 > size:
                raise _Damage(f"file ends at byte {size} without a footer" if pos == size
                              else f"record header cut at byte {pos}")
            opcode, length = _RECORD.unpack_from(buf, pos)
            body, end = pos + 9, pos + 9 + length
            if end > size:
                raise _Damage(f"record (opcode 0x{opcode:02x}) at byte {pos} has {length} bytes, "
                              f"the file ends {end - size} bytes short")
            if opcode == Opcode.CHUNK:
                _walk_chunk(buf, body, end, scan)
            elif opcode == Opcode.MESSAGE:
                _walk_records(buf[pos:end], 0, end - pos, scan)
            else:
                _other_record(opcode, buf, body, end, scan)
            if opcode == Opcode.FOOTER:
                if buf[end:end + len(MCAP_MAGIC)] != MCAP_MAGIC:
                    raise _Damage("no closing magic after the footer")
                return
        except (_Damage,) + _CORRUPT_ERRORS as exc:
            if not scan.data_end:
                scan.truncated = True
            detail = str(exc).splitlines()[0] if str(exc) else ""
            scan.damage = detail if isinstance(exc, _Damage) else f"{type(exc).__name__}{': ' + detail if detail else ''}"
            return
        pos = end
        scan.intact_bytes = pos
        yield


def _other_record(opcode: int, buf, body: int, end: int, scan: McapScan) -> None:
    cls = _PARSED.get(opcode)
    if cls is None:                       # indexes, statistics, summary offsets, unknown: skipped
        return
    if cls is Attachment and not scan.keep_all:
        return
    record = cls.read(ReadDataStream(io.BytesIO(buf[body:end])))
    if cls is Channel:
        if record.id not in scan.channels:
            cd = ChannelData(record, scan.schemas.get(record.schema_id))
            if scan.keep_all or (cd.schema_name in FAST_SCHEMAS
                                 and (scan.keep is None or scan.keep(record.topic, cd.schema_name))):
                cd.payloads = Payloads()
            elif not scan.times_for_unkept:
                cd.log_time_ns = None
            if scan.keep_all:
                cd.publish_time_ns, cd.sequence = Int64Column(), Int64Column()
            scan.channels[record.id] = cd
    elif cls is Schema:
        scan.schemas.setdefault(record.id, record)
    elif cls is Metadata:
        scan.metadata.append((record.name, dict(record.metadata)))
    elif cls is Header:
        scan.header = record
    elif cls is Attachment:
        scan.attachments.append(record)
    elif cls is DataEnd:
        scan.data_end = True
    elif cls is Footer:
        scan.footer = True


def _walk_chunk(buf, body: int, end: int, scan: McapScan) -> None:
    """Decompress one Chunk record and walk its records; on damage, undo that chunk's messages."""
    at = f"chunk at byte {body - 9}"
    if end - body < _CHUNK_HEAD.size + 4 + 8:
        raise _Damage(f"{at}: expected at least {_CHUNK_HEAD.size + 12} bytes of chunk header, got {end - body}")
    start_time, end_time, uncompressed_size, crc = _CHUNK_HEAD.unpack_from(buf, body)
    p = body + _CHUNK_HEAD.size
    (n,) = _U32.unpack_from(buf, p)
    if p + 4 + n + 8 > end:
        raise _Damage(f"{at}: compression name of {n} bytes runs past the chunk")
    compression = bytes(buf[p + 4:p + 4 + n]).decode("utf-8")
    p += 4 + n
    (records_length,) = _U64.unpack_from(buf, p)
    p += 8
    if p + records_length > end:
        raise _Damage(f"{at}: records run past the chunk")
    _check_claimed_size(at, uncompressed_size, records_length)
    data = _decompress(at, compression, buf[p:p + records_length], uncompressed_size)
    if len(data) != uncompressed_size:
        raise _Damage(f"chunk at byte {body - 9}: expected {uncompressed_size} bytes uncompressed, got {len(data)}")
    if crc != 0 and zlib.crc32(data) != crc:   # zstd frames carry no checksum: garbage can decompress
        raise _Damage(f"chunk at byte {body - 9}: CRC mismatch (expected {crc:#010x}, got {zlib.crc32(data):#010x})")
    marks = {cid: len(cd.log_time_ns) for cid, cd in scan.channels.items() if cd.log_time_ns is not None}
    orphans = scan.orphan_messages
    try:
        offsets = _indexed_message_offsets(buf, end)
        raw = None
        if scan.raw_chunks is not None:
            raw = dict(record=(buf, body - 9, end), message_start_time=start_time, message_end_time=end_time,
                       compression=compression, compressed_size=records_length, uncompressed_size=uncompressed_size)
        if offsets is None or not _walk_indexed_messages(data, offsets, scan, raw):
            _walk_records(data, 0, len(data), scan)
    except BaseException:
        for cid, cd in scan.channels.items():
            cd._truncate(marks.get(cid, 0))
        scan.orphan_messages = orphans
        raise
    _decode_eager(scan)


def _indexed_message_offsets(buf, end: int) -> Optional[np.ndarray]:
    """The sorted message offsets that the MessageIndex records right after a chunk (ending at ``end``)
    name, or None when there are none or they do not parse. Only a hint: ``_walk_indexed_messages``
    checks it against the chunk's own framing."""
    size = len(buf)
    parts = []
    p = end
    while p + 9 <= size:
        opcode, length = _RECORD.unpack_from(buf, p)
        if opcode != Opcode.MESSAGE_INDEX:
            break
        body, nxt = p + 9, p + 9 + length
        if nxt > size or length < 6:
            return None
        (n,) = _U32.unpack_from(buf, body + 2)
        if n % 16 or 6 + n > length:
            return None
        if n:
            entries = np.frombuffer(bytes(buf[body + 6:body + 6 + n]), dtype="<u8")
            parts.append(entries[1::2])                        # (log_time, offset) pairs: the offsets
        p = nxt
    if not parts:
        return None
    # sorted, not np.unique: a repeated offset cannot tile the chunk (the check below then walks it
    # record by record, as it would walk offsets deduplicated that fail to tile), and sorting is cheaper
    offsets = np.sort(np.concatenate(parts))
    if offsets[-1] > _INT64_MAX:
        return None
    return offsets.astype(np.int64)


def _walk_indexed_messages(data, offsets: np.ndarray, scan: McapScan, raw: Optional[dict] = None) -> bool:
    """The chunk's records read at once from the index's message offsets (vectorised, no Python object
    per message), when they tile the chunk exactly: the first at 0, each next one where the previous
    one's length ends, the last ending at the chunk's end, every one a Message record of >= 22 bytes.
    Then the record-by-record walk would visit exactly these records, so the result is the same.
    Returns False (nothing recorded) when they do not tile it; raises ``_Damage`` as the walk would.
    ``raw`` (``scan_mcap(raw_chunks=True)``): the chunk record's place in the file and its header; when
    the chunk may be copied as it is (``_raw_chunk``), it is kept whole instead of message by message."""
    size = len(data)
    if offsets[0] != 0 or offsets[-1] + MESSAGE_HEAD.itemsize > size:
        return False
    flat = np.frombuffer(data, dtype=np.uint8)
    head = np.ascontiguousarray(rows_view(flat, offsets, MESSAGE_HEAD.itemsize)).view(MESSAGE_HEAD)[:, 0]
    length = head["length"]
    if not (np.all(head["opcode"] == Opcode.MESSAGE) and np.all(length >= 22) and np.all(length <= size)):
        return False
    ends = offsets + 9 + length.astype(np.int64)
    if ends[-1] != size or not np.array_equal(ends[:-1], offsets[1:]):
        return False
    log_time, publish_time = head["log_time"], head["publish_time"]
    bad = log_time > _INT64_MAX
    if scan.keep_all:
        bad |= publish_time > _INT64_MAX
    if bad.any():
        i = int(np.argmax(bad))
        raise _Damage(f"message log_time {int(log_time[i])} / publish_time {int(publish_time[i])} ns: "
                      f"expected int64 ns (before year 2262)")
    channel_id = head["channel_id"]
    order = np.argsort(channel_id, kind="stable")           # file order within each channel
    sorted_ids = channel_id[order]
    starts = np.concatenate([[0], np.flatnonzero(sorted_ids[1:] != sorted_ids[:-1]) + 1])
    ids = sorted_ids[starts]                                # np.unique's (ids, first index), without its sort
    bounds = list(starts.tolist()) + [len(order)]
    if raw is not None and _raw_chunk(scan, raw, ids.tolist(), bounds, order, log_time, offsets):
        return True
    for j, cid in enumerate(ids.tolist()):
        sel = order[bounds[j]:bounds[j + 1]]
        cd = scan.channels.get(cid)
        if cd is None:
            scan.orphan_messages += len(sel)
            continue
        if cd.log_time_ns is None:
            continue
        cd.log_time_ns.add(log_time[sel].astype(np.int64))
        if cd.payloads is not None:
            cd.payloads.add_block(*_compact_payloads(flat, offsets[sel] + MESSAGE_HEAD.itemsize,
                                                     length[sel].astype(np.int64) - 22))
        if scan.keep_all:
            cd.publish_time_ns.add(publish_time[sel].astype(np.int64))
            cd.sequence.add(head["sequence"][sel].astype(np.int64))
    return True


def _raw_chunk(scan: McapScan, raw: dict, ids: list, bounds: list, order, log_time, offsets) -> bool:
    """Keep a walked chunk as its record bytes (``RawChunk``) when a copy of it is the same chunk in the
    new file: every message on a known channel with a known schema, none on ``raw_exclude_topics``
    (those the copy leaves out), and the chunk's claimed time span that of its messages (the chunk index
    says the same as the chunk). Returns False (nothing kept) otherwise."""
    for cid in ids:
        cd = scan.channels.get(cid)
        if cd is None or cd.channel.topic in scan.raw_exclude_topics \
                or not (cd.channel.schema_id == 0 or cd.channel.schema_id in scan.schemas):
            return False
    if int(log_time.min()) != raw["message_start_time"] or int(log_time.max()) != raw["message_end_time"]:
        return False
    index = {}
    for j, cid in enumerate(ids):
        sel = order[bounds[j]:bounds[j + 1]]
        index[cid] = (log_time[sel], offsets[sel].astype(np.uint64))
    buf, start, end = raw.pop("record")
    # not a copy of the record: its place in the input, read again when written (RawChunk.read_record)
    scan.raw_chunks.append(RawChunk(record=None, index=index, source=scan.path, start=start, length=end - start,
                                    crc32=zlib.crc32(buf[start:end]), **raw))
    return True


def _compact_payloads(flat: np.ndarray, offsets: np.ndarray, sizes: np.ndarray):
    """One channel's payloads copied out of a chunk, back to back: (buffer, offsets, sizes). A copy, so
    that the decompressed chunk itself is not kept alive."""
    out_offsets = np.zeros(len(sizes), dtype=np.int64)
    np.cumsum(sizes[:-1], out=out_offsets[1:])
    if np.all(sizes == sizes[0]):
        rows = rows_view(flat, offsets, int(sizes[0]))
        if np.shares_memory(rows, flat):                   # a view into the chunk (rows back to back): copy
            rows = rows.copy()
        return rows.reshape(-1), out_offsets, sizes
    out = np.empty(int(sizes.sum()), dtype=np.uint8)
    for size in np.unique(sizes).tolist():
        sel = np.nonzero(sizes == size)[0]
        scatter_rows(out, out_offsets[sel], rows_view(flat, offsets[sel], size))
    return out, out_offsets, sizes


def _check_claimed_size(at: str, uncompressed_size: int, compressed_size: int) -> None:
    """Reject a claimed uncompressed size beyond the bounds of the module docstring (before allocating)."""
    if uncompressed_size > MAX_CHUNK_UNCOMPRESSED_BYTES:
        raise _Damage(f"{at}: claims {uncompressed_size} bytes uncompressed, more than the "
                      f"{MAX_CHUNK_UNCOMPRESSED_BYTES} bytes (1 GiB) a chunk may hold")
    if uncompressed_size > max(CHUNK_RATIO_FREE_BYTES, MAX_CHUNK_RATIO * compressed_size):
        raise _Damage(f"{at}: claims {uncompressed_size} bytes uncompressed from {compressed_size} compressed, "
                      f"more than {MAX_CHUNK_RATIO}x")


def _decompress(at: str, compression: str, data, uncompressed_size: int) -> bytes:
    """The chunk's records, never more than ``uncompressed_size`` (+1 byte, to see an overrun) in memory."""
    if compression == "":
        return data
    if compression == "zstd":
        content_size = zstandard.frame_content_size(data)     # -1: not in the frame header
        if content_size not in (-1, uncompressed_size):
            raise _Damage(f"{at}: zstd frame says {content_size} bytes, the chunk {uncompressed_size}")
        if uncompressed_size == 0:                              # max_output_size=0 would mean 'no limit'
            return b""
        return zstandard.decompress(data, max_output_size=uncompressed_size)
    if compression == "lz4":
        try:
            import lz4.frame
        except ImportError:
            raise _Damage(f"{at}: lz4-compressed, but the lz4 package is not installed") from None
        return lz4.frame.LZ4FrameDecompressor().decompress(data, max_length=uncompressed_size + 1)
    raise _Damage(f"{at}: unsupported compression {compression!r}")


def _walk_records(data: bytes, pos: int, end: int, scan: McapScan) -> None:
    """Records inside a chunk (or one top-level Message record): messages inline, others parsed."""
    channels = scan.channels
    unpack_record, unpack_message = _RECORD.unpack_from, _MESSAGE.unpack_from
    keep_all = scan.keep_all
    while pos < end:
        if pos + 9 > end:
            raise _Damage("record header runs past the end of its chunk")
        opcode, length = unpack_record(data, pos)
        body = pos + 9
        nxt = body + length
        if nxt > end:
            raise _Damage("record runs past the end of its chunk")
        if opcode == 0x05:                                     # Opcode.MESSAGE
            if length < 22:
                raise _Damage(f"message record of {length} bytes, expected at least 22")
            cid, sequence, log_time, publish_time = unpack_message(data, body)
            if log_time > _INT64_MAX or (keep_all and publish_time > _INT64_MAX):
                raise _Damage(f"message log_time {log_time} / publish_time {publish_time} ns: "
                              f"expected int64 ns (before year 2262)")
            cd = channels.get(cid)
            if cd is None:
                scan.orphan_messages += 1
            elif cd.log_time_ns is not None:
                cd.log_time_ns.append(log_time)
                if cd.payloads is not None:
                    cd.payloads.append(data[body + 22:nxt])
                if keep_all:
                    cd.publish_time_ns.append(publish_time)
                    cd.sequence.append(sequence)
        else:
            _other_record(opcode, data, body, nxt, scan)
        pos = nxt

