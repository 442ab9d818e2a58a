"""The MCAP file we write (``McapFile``): records, chunks, message indexes and the summary, in bulk.

Deterministic: the same input gives the same bytes. Nothing depends on the clock (MCAP
log_time = publish_time = header.stamp), the header's library string is fixed (``LIBRARY``),
metadata records are written in a fixed order, and zstd chunk compression is deterministic for a
given zstandard version. The messages collected as series are interleaved in log-time order (ties:
in the order the topics were added: ``logs.writer``'s module docstring, then in sample order).

A copied input's intact chunks (``raw_chunks``, ``logs.mcap_scan.RawChunk``) are written first, byte for
byte, each with MessageIndex records rebuilt from its walk: so in file order they overlap the new
chunks in time. Readers that play by log time (mcap's indexed reader, Foxglove, ros2 bag) merge
overlapping chunks through the chunk index; in file order every channel stays in log-time order.
"""
from __future__ import annotations

import struct
import zlib
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from typing import Optional

import numpy as np
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (Attachment, AttachmentIndex, Channel, Chunk, ChunkIndex, DataEnd, Footer, Header,
                          Metadata, MetadataIndex, Schema, Statistics, SummaryOffset)

from fusion.heap import trim as heap_trim
from fusion.errors import ConfigError
from fusion.version import __version__

from . import schemas as S
from .cdr import EncodedTopic
from .mcap_scan import MCAP_MAGIC, MESSAGE_HEAD
from .payloads import Payloads, rows_view, scatter_rows

LIBRARY = f"satfusion-logs/{__version__}"
CHUNK_SIZE_BYTES = 1024 * 1024
# zstd level 1, not the library's default 3: our payloads are mostly float64 noise, so level 3 makes the
# one-hour fused file no smaller (89.92 MB against level 1's 89.89 MB) for ~20 % more CPU time in the
# write. Deterministic as any level: the same records give the same bytes for a given zstandard version.
ZSTD_LEVEL = 1


#
# mcap's Writer costs ~7 us per message in Python (Message.write, ChunkBuilder, MessageIndex); a
# one-hour log has ~540,000 messages. So Message and MessageIndex records, the only per-message
# ones, are packed here with numpy, in bulk; every other record (Header, Schema, Channel, Chunk,
# Metadata, Attachment, DataEnd, Statistics, ChunkIndex, MetadataIndex, AttachmentIndex,
# SummaryOffset, Footer) is serialised by mcap's own record classes. Layout: magic, Header, the
# Schema and Channel records, zstd chunks (each followed by its MessageIndex records), attachments,
# metadata, DataEnd, then the summary (schemas, channels, statistics, chunk / attachment /
# metadata indexes, summary offsets), Footer, magic: the same summary mcap's Writer produces.
# A chunk's records are assembled in one numpy buffer (heads and payload rows copied in through
# strided views); our topics are CDR-encoded a chunk at a time (``logs.cdr.EncodedTopic``) and a
# copied input keeps the payload blocks its scan made, so no Python object exists per message and a
# topic's payload bytes never exist all at once.

_INDEX_ENTRY = np.dtype([("log_time", "<u8"), ("offset", "<u8")])


def record_bytes(record) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


@dataclass
class Series:
    channel_id: int
    log_time_ns: np.ndarray        # (n,) int64
    payloads: object               # n payloads: Payloads (bytes in blocks) or EncodedTopic (encoded per chunk)
    publish_time_ns: Optional[np.ndarray] = None
    sequence: Optional[np.ndarray] = None      # None: sequence_start + the row (our topics: no array)
    sequence_start: int = 0


class McapFile:
    """Collects schemas, channels, messages, metadata and attachments; ``finish`` writes the file."""

    def __init__(self, stream, profile: str = S.PROFILE):
        self.stream = stream
        self.profile = profile
        self.schemas: list[Schema] = []
        self.channels: list[Channel] = []
        self.series: list[Series] = []
        self.metadata: list[tuple[str, dict]] = []
        self.attachments: list[Attachment] = []
        self.raw_chunks: list = []               # logs.mcap_scan.RawChunk: input chunks copied as they are
        self._schema_ids: dict[str, int] = {}
        self._channel_ids: dict[tuple, int] = {}
        self._pos = 0
        self._begun = False
        self._chunk_indexes: list = []
        self._counts: dict = {}
        self._t_min: Optional[int] = None
        self._t_max: Optional[int] = None
        self._n_messages = 0

    # -- registration -------------------------------------------------------------------------
    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        self.schemas.append(Schema(id=len(self.schemas) + 1, name=name, encoding=encoding, data=data))
        if self._begun:
            self._write(record_bytes(self.schemas[-1]))
        return len(self.schemas)

    def register_channel(self, topic: str, message_encoding: str, schema_id: int, metadata=None,
                         channel_id: Optional[int] = None) -> int:
        """A new channel; its id is ``channel_id`` when given (an input channel whose chunks are copied as
        they are keeps its id: their Message records name it), else one past the largest so far."""
        taken = {c.id for c in self.channels}
        if channel_id is None:
            channel_id = max(taken, default=0) + 1
        elif channel_id in taken or not 0 <= channel_id < 1 << 16:
            raise ValueError(f"channel id {channel_id}: expected a free uint16 id, got one taken or out of range")
        self.channels.append(Channel(id=channel_id, topic=topic, message_encoding=message_encoding,
                                     schema_id=schema_id, metadata=dict(metadata or {})))
        if self._begun:                   # streaming: a channel first seen after the start goes out now
            self._write(record_bytes(self.channels[-1]))
        return channel_id

    def our_schema(self, schema_name: str) -> int:
        if schema_name not in self._schema_ids:
            self._schema_ids[schema_name] = self.register_schema(
                schema_name, S.SCHEMA_ENCODING, S.MSGDEF_TEXT[schema_name].encode())
        return self._schema_ids[schema_name]

    def topic(self, topic: str, schema_name: str, stamp_ns: np.ndarray, frame_id: str, **fields) -> None:
        """Encode one topic's messages (log_time = publish_time = stamp, sequence = index)."""
        stamp_ns = np.asarray(stamp_ns, dtype=np.int64)
        try:
            payloads = EncodedTopic(schema_name, stamp_ns, frame_id, **fields)
        except ValueError as exc:
            raise ConfigError(f"topic {topic!r}: {exc}") from None
        key = (topic, schema_name)
        if key not in self._channel_ids:          # the same topic again (a streamed flush): same channel
            self._channel_ids[key] = self.register_channel(topic, S.MESSAGE_ENCODING, self.our_schema(schema_name))
        channel_id = self._channel_ids[key]
        seq0 = self._counts.get(channel_id, 0) + sum(len(x.log_time_ns) for x in self.series if x.channel_id == channel_id)
        self.series.append(Series(channel_id, stamp_ns, payloads, sequence_start=int(seq0)))

    def add_metadata(self, name: str, values: dict) -> None:
        self.metadata.append((name, dict(values)))

    # -- writing ------------------------------------------------------------------------------
    def _write(self, data: bytes) -> int:
        start = self._pos
        self.stream.write(data)
        self._pos += len(data)
        return start

    def begin(self) -> None:
        """Magic, Header, and the Schema and Channel records registered so far (once)."""
        if self._begun:
            return
        self._write(MCAP_MAGIC)
        self._write(record_bytes(Header(profile=self.profile, library=LIBRARY)))
        for record in self.schemas + self.channels:
            self._write(record_bytes(record))
        self._begun = True

    def flush(self) -> None:
        """Write the messages collected so far as chunks and forget them (streamed output: memory
        stays bounded by what is collected between two flushes)."""
        self.begin()
        self._write_raw_chunks()
        chunk_indexes, counts, t_min, t_max, n = self._write_chunks()
        self.series = []
        self._chunk_indexes += chunk_indexes
        for cid, c in counts.items():
            self._counts[cid] = self._counts.get(cid, 0) + c
        if n:
            self._t_min = t_min if self._t_min is None else min(self._t_min, t_min)
            self._t_max = t_max if self._t_max is None else max(self._t_max, t_max)
            self._n_messages += n

    def finish(self) -> None:
        self.flush()
        chunk_indexes, counts, n_messages = self._chunk_indexes, dict(sorted(self._counts.items())), self._n_messages
        t_min, t_max = (self._t_min or 0), (self._t_max or 0)
        attachment_indexes = []
        for att in self.attachments:
            data = record_bytes(att)
            offset = self._write(data)
            attachment_indexes.append(AttachmentIndex(offset=offset, length=len(data), log_time=att.log_time,
                                                      create_time=att.create_time, data_size=len(att.data),
                                                      name=att.name, media_type=att.media_type))
        metadata_indexes = []
        for name, values in self.metadata:
            data = record_bytes(Metadata(name=name, metadata=values))
            metadata_indexes.append(MetadataIndex(offset=self._write(data), length=len(data), name=name))
        self._write(record_bytes(DataEnd(data_section_crc=0)))

        summary_start = self._pos
        statistics = Statistics(message_count=n_messages, schema_count=len(self.schemas),
                                channel_count=len(self.channels), attachment_count=len(self.attachments),
                                metadata_count=len(self.metadata), chunk_count=len(chunk_indexes),
                                message_start_time=t_min, message_end_time=t_max,
                                channel_message_counts=counts)
        groups = ((Opcode.SCHEMA, self.schemas), (Opcode.CHANNEL, self.channels), (Opcode.STATISTICS, [statistics]),
                  (Opcode.CHUNK_INDEX, chunk_indexes), (Opcode.ATTACHMENT_INDEX, attachment_indexes),
                  (Opcode.METADATA_INDEX, metadata_indexes))
        summary = bytearray()
        offsets = []
        for opcode, records in groups:
            group = b"".join(record_bytes(r) for r in records)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + len(summary),
                                         group_length=len(group)))
            summary += group
        summary_offset_start = summary_start + len(summary)
        for offset in offsets:
            summary += record_bytes(offset)
        crc = zlib.crc32(summary)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 8 + 8 + 4, summary_start, summary_offset_start), crc)
        self._write(bytes(summary))
        self._write(record_bytes(Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
                                         summary_crc=crc)))
        self._write(MCAP_MAGIC)

    def _write_raw_chunks(self) -> None:
        """The input chunks kept whole (``raw_chunks``), each followed by its MessageIndex records: bytes
        copied, nothing decompressed or compressed. Their channels kept their input ids (``copy_input``)."""
        known = {c.id for c in self.channels}
        for raw in self.raw_chunks:
            missing = sorted(set(raw.index) - known)
            if missing:
                raise ValueError(f"raw chunk: expected its channels registered, got ids {missing} unknown")
            record = raw.read_record()            # read from the input now: one chunk in memory at a time
            chunk_start = self._write(record)
            index_start = self._pos
            index_offsets = {}
            for cid in sorted(raw.index):
                log_time, offset = raw.index[cid]
                entries = np.empty(len(log_time), dtype=_INDEX_ENTRY)
                entries["log_time"], entries["offset"] = log_time, offset
                body = entries.tobytes()
                index_offsets[cid] = self._write(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(body), cid,
                                                             len(body)) + body)
                self._counts[cid] = self._counts.get(cid, 0) + len(log_time)
                self._n_messages += len(log_time)
            self._chunk_indexes.append(ChunkIndex(
                message_start_time=raw.message_start_time, message_end_time=raw.message_end_time,
                chunk_start_offset=chunk_start, chunk_length=len(record), message_index_offsets=index_offsets,
                message_index_length=self._pos - index_start, compression=raw.compression,
                compressed_size=raw.compressed_size, uncompressed_size=raw.uncompressed_size))
            self._t_min = raw.message_start_time if self._t_min is None else min(self._t_min, raw.message_start_time)
            self._t_max = raw.message_end_time if self._t_max is None else max(self._t_max, raw.message_end_time)
        self.raw_chunks = []

    def _write_chunks(self):
        """Messages of all series in log-time order (ties: series order, then sample order).

        Each chunk's records are assembled in one uint8 buffer: its 31-byte message heads, then each
        series' payloads in it (encoded for that chunk, or copied from the input's payload blocks),
        row by row through strided views (``logs.payloads.scatter_rows``): no Python object per
        message, and no payload bytes of a whole encoded topic at once.

        The interleaving itself is made a time window at a time (``_windows``, ~2^17 messages each) when
        every series is in time order, as ours are: a whole hour's merge (times, order, sizes, offsets:
        ~45 bytes a message, ~50 MiB for a fused hour) was the largest transient of the write (issue #17).
        Messages of a window that do not fill a chunk are carried into the next one, so the chunks, their
        cut points and the message order are exactly those of one merge over everything (a stable sort:
        within a window the rows of each series are consecutive, so its stable sort is the global one)."""
        series = [s for s in self.series if len(s.log_time_ns)]
        if not series:
            return [], {}, 0, 0, 0
        for s in series:
            if len(s.payloads) != len(s.log_time_ns):
                raise ValueError(f"channel {s.channel_id}: {len(s.payloads)} payloads for {len(s.log_time_ns)} times")
        t_lo = min(int(s.log_time_ns.min()) for s in series)
        if t_lo < 0:
            raise ConfigError(f"MCAP log_time: expected ns since the epoch >= 0, got {t_lo}")
        t_hi = max(int(s.log_time_ns.max()) for s in series)
        n = sum(len(s.log_time_ns) for s in series)
        channel_ids = np.array([s.channel_id for s in series], dtype=np.int64)
        # input payload blocks: each row's block (numbered over all series), offset in it and size
        buffers: list = []
        block_of_row, offset_of_row, size_of_row = {}, {}, {}
        for j, s in enumerate(series):
            if isinstance(s.payloads, Payloads):
                blocks = s.payloads.blocks()
                block_of_row[j] = np.concatenate([np.full(len(b[2]), len(buffers) + k, dtype=np.int64)
                                                  for k, b in enumerate(blocks)])
                offset_of_row[j] = np.concatenate([b[1] for b in blocks])
                size_of_row[j] = s.payloads.sizes()
                buffers += [b[0] for b in blocks]
        w = MESSAGE_HEAD.itemsize
        chunk_indexes = []
        windows = _windows([s.log_time_ns for s in series])
        # carried over from the window before: (times, series, rows) of messages not yet in a chunk
        carry = (np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int32), np.zeros(0, dtype=np.int64))
        # each chunk's zstd compression and CRC run in a worker thread (both release the interpreter lock)
        # while the next chunk's records are assembled: at most two chunks (~2 MiB each) are in memory
        pending: list = []
        with ThreadPoolExecutor(max_workers=1, thread_name_prefix="mcap-zstd") as pool:
            for k, (lo, hi) in enumerate(windows):
                last = k == len(windows) - 1
                parts = [(s.log_time_ns[a:b], np.full(b - a, j, dtype=np.int32), np.arange(a, b, dtype=np.int64))
                         for j, (s, a, b) in enumerate(zip(series, lo, hi)) if b > a]
                if parts:
                    t_new = np.concatenate([p[0] for p in parts])
                    order = np.argsort(t_new, kind="stable")
                    t_win = np.concatenate([carry[0], t_new[order]])
                    sid_win = np.concatenate([carry[1], np.concatenate([p[1] for p in parts])[order]])
                    row_win = np.concatenate([carry[2], np.concatenate([p[2] for p in parts])[order]])
                    del t_new, order, parts
                else:
                    t_win, sid_win, row_win = carry
                if not len(t_win):
                    continue
                sizes = np.empty(len(t_win), dtype=np.int64)
                for j in np.unique(sid_win).tolist():
                    sel = sid_win == j
                    s = series[j]
                    sizes[sel] = (s.payloads.size if isinstance(s.payloads, EncodedTopic)
                                  else size_of_row[j][row_win[sel]])
                end_in_window = np.cumsum(w + sizes)      # the window starts where a chunk starts
                m = len(t_win)
                i0 = 0
                while i0 < m:
                    start0 = int(end_in_window[i0 - 1]) if i0 else 0
                    i1 = int(np.searchsorted(end_in_window, start0 + CHUNK_SIZE_BYTES, side="right"))
                    i1 = max(i1, i0 + 1)
                    if i1 >= m and not last:               # the next window's messages may still fit: carry
                        break
                    built = self._chunk_records(series, t_win[i0:i1], sid_win[i0:i1], row_win[i0:i1], sizes[i0:i1],
                                                channel_ids, buffers, block_of_row, offset_of_row)
                    pending.append((built, pool.submit(_compress, built[0])))
                    if len(pending) > 1:                   # the chunk before: compressed while this one was built
                        chunk_indexes.append(self._emit_chunk(*pending.pop(0)))
                    i0 = i1
                carry = (t_win[i0:], sid_win[i0:], row_win[i0:])
                # the window's chunk buffers (records, zstd output, record bytes: ~1 MiB each, some under the
                # mmap threshold) given back to the system: left to malloc, ~45 MiB of an hour's freed buffers
                # stayed resident after the write (measured 410 -> 365 MiB RSS after it, the start 348)
                heap_trim()
            while pending:
                chunk_indexes.append(self._emit_chunk(*pending.pop(0)))
        counts: dict = {}
        for s in series:
            counts[s.channel_id] = counts.get(s.channel_id, 0) + len(s.log_time_ns)
        return chunk_indexes, dict(sorted(counts.items())), t_lo, t_hi, n

    def _chunk_records(self, series, t_chunk, sid, row, size, channel_ids, buffers, block_of_row, offset_of_row):
        """One chunk of the messages (times, series, rows, payload sizes) in file order: (its records,
        uncompressed, as one uint8 buffer; times; channel ids; offsets in the chunk) for ``_emit_chunk``."""
        w = MESSAGE_HEAD.itemsize
        k = len(t_chunk)
        end = np.cumsum(w + size)
        offsets_in_chunk = end - (w + size)
        ch_chunk = channel_ids[sid]
        head = np.zeros(k, dtype=MESSAGE_HEAD)
        head["opcode"] = Opcode.MESSAGE
        head["length"] = 22 + size
        head["channel_id"] = ch_chunk
        head["log_time"] = t_chunk
        records = np.empty(int(end[-1]), dtype=np.uint8)
        for j in np.unique(sid).tolist():
            sel = np.nonzero(sid == j)[0]
            s, r = series[j], row[sel]
            head["sequence"][sel] = s.sequence_start + r if s.sequence is None else s.sequence[r]
            head["publish_time"][sel] = (s.log_time_ns if s.publish_time_ns is None else s.publish_time_ns)[r]
            if isinstance(s.payloads, EncodedTopic):
                scatter_rows(records, offsets_in_chunk[sel] + w, s.payloads.rows(r))
                continue
            blk, src, length = block_of_row[j][r], offset_of_row[j][r], size[sel]
            groups, inverse = np.unique(blk * (int(length.max()) + 1) + length, return_inverse=True)
            for g in range(len(groups)):
                in_group = np.nonzero(inverse == g)[0]
                scatter_rows(records, offsets_in_chunk[sel[in_group]] + w,
                             rows_view(buffers[int(blk[in_group[0]])], src[in_group], int(length[in_group[0]])))
        scatter_rows(records, offsets_in_chunk, head.view(np.uint8).reshape(k, w))
        return records, t_chunk, ch_chunk, offsets_in_chunk

    def _emit_chunk(self, built, compressing) -> ChunkIndex:
        """Write one chunk (``_chunk_records``' output, its compression a future of ``_compress``) and its
        MessageIndex records; returns its ChunkIndex."""
        records, t_chunk, ch_chunk, offsets_in_chunk = built
        compressed, crc = compressing.result()
        chunk = Chunk(compression="zstd", data=compressed, message_start_time=int(t_chunk.min()),
                      message_end_time=int(t_chunk.max()), uncompressed_crc=crc, uncompressed_size=len(records))
        chunk_bytes = record_bytes(chunk)
        chunk_start = self._write(chunk_bytes)
        del chunk
        index_offsets = {}
        index_start = self._pos
        for cid in np.unique(ch_chunk).tolist():
            sel = ch_chunk == cid
            entries = np.zeros(int(sel.sum()), dtype=_INDEX_ENTRY)
            entries["log_time"] = t_chunk[sel]
            entries["offset"] = offsets_in_chunk[sel]
            body = entries.tobytes()
            index_offsets[cid] = self._write(struct.pack("<BQHI", Opcode.MESSAGE_INDEX, 6 + len(body), cid,
                                                         len(body)) + body)
        return ChunkIndex(message_start_time=int(t_chunk.min()), message_end_time=int(t_chunk.max()),
                          chunk_start_offset=chunk_start, chunk_length=len(chunk_bytes),
                          message_index_offsets=index_offsets, message_index_length=self._pos - index_start,
                          compression="zstd", compressed_size=len(compressed), uncompressed_size=len(records))


def _compress(records: np.ndarray) -> tuple:
    """(zstd bytes, CRC-32) of a chunk's records: one-shot, no compressor shared between threads."""
    return zstandard.compress(records, level=ZSTD_LEVEL), zlib.crc32(records)


WINDOW_STRIDE = 1024          # a window boundary every ~WINDOW_STRIDE * WINDOW_POINTS messages (~2^17)
WINDOW_POINTS = 128


def _windows(times: list) -> list:
    """Time windows over several series of log times, as (first rows, end rows) per series: consecutive,
    covering every row once, each ~2^17 messages. One window over everything when a series is not in
    time order (then only a merge of all of it is a stable sort)."""
    whole = [([0] * len(times), [len(t) for t in times])]
    if any(len(t) > 1 and bool(np.any(t[1:] < t[:-1])) for t in times):
        return whole
    sample = np.sort(np.concatenate([t[::WINDOW_STRIDE] for t in times]))
    edges = np.unique(sample[WINDOW_POINTS::WINDOW_POINTS])
    if not len(edges):
        return whole
    cuts = [np.searchsorted(t, edges, side="left") for t in times]     # (E,) row of each edge, per series
    out = []
    prev = [0] * len(times)
    for e in range(len(edges) + 1):
        nxt = [int(c[e]) if e < len(edges) else len(t) for c, t in zip(cuts, times)]
        out.append((prev, nxt))
        prev = nxt
    return out
