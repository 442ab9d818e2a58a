"""Message payloads kept as blocks of bytes (``Payloads``), and copying rows of bytes in and out of a flat
buffer through strided views (``rows_view``, ``scatter_rows``): the reader and the writer never make a
Python object per message.
"""
from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import as_strided, sliding_window_view

# Payload storage
#
# A one-hour 100 Hz log holds ~500,000 messages; one Python ``bytes`` object each costs ~1 us to make
# and ~60 bytes beside its payload, and a list of them must be joined again before a vectorised
# decode. So payloads are kept as blocks (one per chunk and channel, or one per encoded topic): a
# flat uint8 buffer with each message's offset and size in it.


def rows_view(flat: np.ndarray, offsets: np.ndarray, size: int) -> np.ndarray:
    """The ``size``-byte payloads at ``offsets`` of ``flat`` as a ``(len(offsets), size)`` uint8 array: a
    view when they lie back to back, else a copy (one memcpy per row through a sliding-window view, no
    per-byte index array)."""
    if size == 0 or len(offsets) == 0:
        return np.zeros((len(offsets), size), dtype=np.uint8)
    k = len(offsets)
    first = int(offsets[0])
    if k == 1 or np.all(np.diff(offsets) == size):          # back to back: a plain reshape
        return flat[first:first + k * size].reshape(k, size)
    return sliding_window_view(flat, size)[offsets]


def scatter_rows(out: np.ndarray, offsets: np.ndarray, rows: np.ndarray) -> None:
    """Write each row of ``rows`` (k, size) into the flat uint8 ``out`` at ``offsets`` (rows must not overlap)."""
    k, size = rows.shape
    if size == 0 or k == 0:
        return
    window = as_strided(out, shape=(out.shape[0] - size + 1, size), strides=(1, 1), writeable=True)
    window[offsets] = rows


class Payloads:
    """One channel's payloads in file order, as blocks ``(flat uint8, offsets int64, sizes int64)``;
    payloads appended one at a time (the record-by-record walk) are packed into a block when read."""

    __slots__ = ("_blocks", "_tail", "_n")

    def __init__(self, payloads=()):
        self._blocks: list = []
        self._tail: list = list(payloads)
        self._n = 0

    @classmethod
    def of_rows(cls, rows: np.ndarray) -> "Payloads":
        """Equal-size payloads, one per row of a (n, size) uint8 array."""
        out = cls()
        n, size = rows.shape
        out.add_block(np.ascontiguousarray(rows).reshape(-1), np.arange(n, dtype=np.int64) * size,
                      np.full(n, size, dtype=np.int64))
        return out

    def append(self, payload) -> None:
        self._tail.append(payload)

    def add_block(self, flat: np.ndarray, offsets: np.ndarray, sizes: np.ndarray) -> None:
        self._pack()
        if len(sizes):
            self._blocks.append((flat, np.asarray(offsets, dtype=np.int64), np.asarray(sizes, dtype=np.int64)))
            self._n += len(sizes)

    def _pack(self) -> None:
        if self._tail:
            sizes = np.fromiter(map(len, self._tail), dtype=np.int64, count=len(self._tail))
            offsets = np.zeros(len(sizes), dtype=np.int64)
            np.cumsum(sizes[:-1], out=offsets[1:])
            flat = np.frombuffer(b"".join(self._tail), dtype=np.uint8)
            self._tail = []
            self._blocks.append((flat, offsets, sizes))
            self._n += len(sizes)

    def blocks(self) -> list:
        self._pack()
        return self._blocks

    def __len__(self) -> int:
        return self._n + len(self._tail)

    def __bool__(self) -> bool:
        return len(self) > 0

    def __iter__(self):
        for flat, offsets, sizes in self.blocks():
            for o, k in zip(offsets.tolist(), sizes.tolist()):
                yield flat[o:o + k].tobytes()

    def take(self, idx) -> list:
        """The payloads at positions ``idx`` as ``bytes`` (for the message-by-message fallback decoder)."""
        blocks = self.blocks()
        starts = np.cumsum([0] + [len(b[2]) for b in blocks])
        out = []
        for i in np.asarray(idx, dtype=np.int64).tolist():
            if not 0 <= i < starts[-1]:
                raise IndexError(i)
            b = int(np.searchsorted(starts, i, side="right")) - 1
            flat, offsets, sizes = blocks[b]
            o, k = int(offsets[i - starts[b]]), int(sizes[i - starts[b]])
            out.append(flat[o:o + k].tobytes())
        return out

    def clear(self) -> None:
        self._blocks, self._tail, self._n = [], [], 0

    def truncate(self, n: int) -> None:
        """Keep the first ``n`` payloads."""
        self._pack()
        kept, total = [], 0
        for flat, offsets, sizes in self._blocks:
            if total >= n:
                break
            take = min(len(sizes), n - total)
            kept.append((flat, offsets[:take], sizes[:take]))
            total += take
        self._blocks, self._n = kept, total

    def sizes(self) -> np.ndarray:
        blocks = self.blocks()
        return np.concatenate([b[2] for b in blocks]) if blocks else np.zeros(0, dtype=np.int64)

