"""What one pass over an MCAP file found (``McapScan``): its records, and per channel the log times and
payloads, kept as int64 columns and payload blocks (``logs.payloads.Payloads``), no Python object per
message. Walked by ``logs.mcap_walk``; read into arrays by ``logs.topics`` and ``logs.reader``.
"""
from __future__ import annotations

import zlib
from dataclasses import dataclass, field
from typing import Optional

import numpy as np
from mcap.records import Channel, Header, Schema

from fusion.errors import LogError

from . import schemas as S
from .payloads import Payloads

MCAP_MAGIC = b"\x89MCAP0\r\n"
# A Message record's opcode, length and fixed fields, packed (31 bytes), for reading and writing in bulk.
MESSAGE_HEAD = np.dtype([("opcode", "u1"), ("length", "<u8"), ("channel_id", "<u2"), ("sequence", "<u4"),
                         ("log_time", "<u8"), ("publish_time", "<u8")])


class Int64Column:
    """Integers appended one at a time (the record-by-record walk) or as arrays (a chunk at once),
    kept as int64 arrays: no Python int per message."""

    __slots__ = ("_parts", "_tail", "_n")

    def __init__(self):
        self._parts: list = []
        self._tail: list = []
        self._n = 0

    def append(self, value: int) -> None:
        self._tail.append(value)

    def add(self, values: np.ndarray) -> None:
        self._pack()
        if len(values):
            self._parts.append(np.asarray(values, dtype=np.int64))
            self._n += len(values)

    def _pack(self) -> None:
        if self._tail:
            self._parts.append(np.array(self._tail, dtype=np.int64))
            self._n += len(self._tail)
            self._tail = []

    def array(self) -> np.ndarray:
        self._pack()
        if len(self._parts) > 1:
            self._parts = [np.concatenate(self._parts)]
        return self._parts[0] if self._parts else np.zeros(0, dtype=np.int64)

    def __len__(self) -> int:
        return self._n + len(self._tail)

    def __bool__(self) -> bool:
        return len(self) > 0

    def __iter__(self):
        return iter(self.array().tolist())

    def clear(self) -> None:
        self._parts, self._tail, self._n = [], [], 0

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` values."""
        a = self.array()[:n]
        self._parts, self._n = ([a] if len(a) else []), len(a)


@dataclass
class ChannelData:
    """One channel's messages from the pass, in file order: log times always, payloads when kept,
    publish times and sequence numbers with ``keep_all``."""

    channel: Channel
    schema: Optional[Schema]
    log_time_ns: Optional[Int64Column] = field(default_factory=Int64Column)
    payloads: Optional[Payloads] = None
    publish_time_ns: Optional[Int64Column] = None
    sequence: Optional[Int64Column] = None
    # scan_mcap(eager=...): the messages already decoded, one dict of arrays (``logs.cdr.decode``) per chunk,
    # their count, and whether eager decoding stopped for this channel (bytes it could not decode: kept)
    decoded: list = field(default_factory=list)
    decoded_n: int = 0
    eager_off: bool = False

    @property
    def schema_name(self) -> str:
        return S.canonical_schema_name(self.schema.name) if self.schema is not None else ""

    def _truncate(self, n: int) -> None:
        for column in (self.log_time_ns, self.publish_time_ns, self.sequence):
            if column is not None:
                column.truncate(n)
        if self.payloads is not None:          # the payloads after the decoded messages
            self.payloads.truncate(n - self.decoded_n)


@dataclass
class RawChunk:
    """A Chunk record of the input kept as it is on disk (``scan_mcap(raw_chunks=True)``), to be copied
    into another file without decompressing, decoding or compressing its messages again
    (``logs.mcap_file.McapFile.raw_chunks``). Its messages were checked when it was walked (the CRC, the
    framing, the stamps) and are not in any ``ChannelData``; the MessageIndex entries are rebuilt from
    the walk, not copied from the file."""

    record: Optional[bytes]             # the whole Chunk record: opcode, length, body; None: read from source
    message_start_time: int
    message_end_time: int
    compression: str
    compressed_size: int
    uncompressed_size: int
    index: dict                         # channel id -> (log_time (k,) uint64, offset in the chunk (k,) uint64)
    # where the record is in the input file, read again when it is copied (``read_record``): a copied
    # input's chunks are then never all in memory at once (issue #17: ~20 MiB per hour of input log)
    source: Optional[str] = None
    start: int = 0
    length: int = 0
    crc32: int = 0                      # of the record bytes, when the input was scanned

    def read_record(self) -> bytes:
        """The record's bytes: kept ones, or read from ``source`` and checked against the scan's CRC (an
        input that changed between scan and copy fails with one line, it is never copied half old, half new)."""
        if self.record is not None:
            return self.record
        try:
            with open(self.source, "rb") as fh:
                fh.seek(self.start)
                data = fh.read(self.length)
        except OSError as exc:
            raise LogError(f"{self.source}: expected the input log readable while it is copied, got {exc.strerror}") \
                from exc
        if len(data) != self.length or zlib.crc32(data) != self.crc32:
            raise LogError(f"{self.source}: expected the input log unchanged while it is copied, got different "
                           f"bytes at {self.start}")
        return data

    def counts(self) -> dict:
        return {cid: len(t) for cid, (t, _) in self.index.items()}


@dataclass
class McapScan:
    """What one pass over an MCAP file found (file order throughout)."""

    path: str
    size_bytes: int
    keep_all: bool = False
    header: Optional[Header] = None
    schemas: dict = field(default_factory=dict)             # id -> Schema
    channels: dict = field(default_factory=dict)            # id -> ChannelData
    metadata: list = field(default_factory=list)            # [(name, {key: value})]
    attachments: list = field(default_factory=list)         # only with keep_all
    data_end: bool = False                                  # the DataEnd record was reached
    footer: bool = False
    truncated: bool = False                                 # the data section is cut or corrupt
    damage: str = ""                                        # what was wrong, one line
    intact_bytes: int = 0                                   # bytes read before the damage
    orphan_messages: int = 0                                # messages naming an unknown channel
    keep: Optional[object] = None                           # (topic, schema_name) -> bool: payloads kept
    times_for_unkept: bool = True                           # log times of channels without payloads
    raw_chunks: Optional[list] = None                       # [RawChunk] with scan_mcap(raw_chunks=True)
    raw_exclude_topics: frozenset = frozenset()             # a chunk with one of these topics is walked
    eager: dict = field(default_factory=dict)               # topic -> fields: decoded after each chunk

    def topics(self) -> dict:
        """topic -> [ChannelData] (MCAP allows several channels per topic)."""
        out: dict = {}
        for cd in self.channels.values():
            out.setdefault(cd.channel.topic, []).append(cd)
        return out

    def metadata_dict(self) -> dict:
        """name -> {key: value}; a later record of the same name wins."""
        return {name: dict(values) for name, values in self.metadata}

    def message_count(self) -> int:
        return (sum(len(cd.log_time_ns) for cd in self.channels.values() if cd.log_time_ns is not None)
                + sum(len(t) for raw in (self.raw_chunks or ()) for t, _ in raw.index.values()))


def damage_warning(scan: McapScan) -> Optional[str]:
    if scan.truncated:
        n = scan.message_count()
        return (f"{scan.path}: truncated or corrupt MCAP ({scan.damage}); kept the {n} messages in the "
                f"first {scan.intact_bytes} of {scan.size_bytes} bytes")
    if not scan.footer:
        return f"{scan.path}: summary section missing or damaged ({scan.damage or 'no footer'}); data complete"
    return None


