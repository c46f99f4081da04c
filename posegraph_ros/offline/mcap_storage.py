"""rosbags' MCAP storage with cheaper message records and chunks compressed off the caller's thread.

A replay writes about 1 GB of messages into its output bag (a Path and the
graph markers after every solve). rosbags' ``McapWriter`` builds each record
in a fresh ``BytesIO`` and compresses each ~1 MiB chunk on the writing thread
(about 1.3 s of a 12 s M3500 replay). :class:`ThreadedMcapWriter` writes the
same file: one packed header per message record, and each full chunk handed
to one worker thread, which compresses it (zstd releases the GIL) and appends
the chunk, its message indexes and its chunk index in order. The summary is
rosbags' own (``close`` waits for the worker first). The bytes of the file
are those rosbags writes (a test compares them).

Used through :class:`McapBagWriter`, a ``rosbags.rosbag2.Writer`` whose MCAP
storage plugin is this one; metadata.yaml is rosbags'.
"""

from __future__ import annotations

import queue
import struct
import threading
from collections import defaultdict
from collections.abc import Callable, Mapping
from io import BytesIO
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from rosbags.rosbag2 import Writer
from rosbags.rosbag2.enums import CompressionMode, StoragePlugin
from rosbags.rosbag2.storage_mcap import McapWriter, PendingChunk

# MCAP opcodes (https://mcap.dev/spec).
_OP_MESSAGE = 0x05
_OP_CHUNK = 0x06
_OP_MESSAGE_INDEX = 0x07
# opcode, record length, channel id, sequence, log time, publish time.
_MESSAGE_HEAD = struct.Struct("<BQHIQQ")
_MESSAGE_FIELDS = _MESSAGE_HEAD.size - 9  # the record length counts what follows it
_RECORD_HEAD = struct.Struct("<BQ")
# rosbags closes a chunk once its records pass 1 MiB.
CHUNK_BYTES = 2**20
# Chunks waiting for the worker at most: bounds the memory when it falls behind.
_QUEUE_CHUNKS = 8


def _string(text: str) -> bytes:
    data = text.encode()
    return struct.pack("<I", len(data)) + data


def _new_chunk() -> PendingChunk:
    return PendingChunk(2**63 - 1, 0, BytesIO(), defaultdict(list))


class ThreadedMcapWriter(McapWriter):
    """MCAP storage of a rosbag2 bag; chunks are compressed and written by a worker thread.

    Called from one thread (as rosbags' writer). An error of the worker (a full
    disk) is raised by the next write that closes a chunk, or by :meth:`close`.
    """

    def __init__(self, path: Path, compression: CompressionMode) -> None:
        super().__init__(path, compression)
        self._compress: Callable[[Any], bytes] = self.compressor
        self._queue: queue.Queue[PendingChunk | None] = queue.Queue(_QUEUE_CHUNKS)
        self._error: BaseException | None = None
        self._worker = threading.Thread(target=self._drain, name="mcap-chunk-writer", daemon=True)
        self._worker.start()

    def write(self, connection: Any, timestamp: int, data: bytes | memoryview) -> None:
        """Append one message record to the open chunk (the fields rosbags keeps, updated)."""
        timestamp = int(timestamp)
        cid = connection.id
        if timestamp < self.message_start_time:
            self.message_start_time = timestamp
        if timestamp > self.message_end_time:
            self.message_end_time = timestamp
        self.channel_stats[cid] += 1
        chunk = self.chunk
        if timestamp < chunk.message_start_time:
            chunk.message_start_time = timestamp
        if timestamp > chunk.message_end_time:
            chunk.message_end_time = timestamp
        bio = chunk.bio
        chunk.msgs[cid].append((timestamp, bio.tell()))
        bio.write(
            _MESSAGE_HEAD.pack(
                _OP_MESSAGE, _MESSAGE_FIELDS + len(data), cid, 0, timestamp, timestamp
            )
        )
        bio.write(data)
        if bio.tell() > CHUNK_BYTES:
            self.close_chunk()

    def close_chunk(self) -> None:
        """Hand the open chunk to the worker and start a new one."""
        self._raise_worker_error()
        chunk, self.chunk = self.chunk, _new_chunk()
        self._queue.put(chunk)

    def close(self, version: int, metadata: str) -> None:
        """Write the last chunk, wait for the worker, then rosbags' summary and footer.

        After a failed chunk the file is closed without a summary (it lacks chunks)
        and the failure raised.
        """
        if self.chunk.bio.tell() and self._error is None:
            self.close_chunk()
        self._stop_worker()
        if self._error is not None:
            self.bio.close()
            self._raise_worker_error()
        super().close(version, metadata)

    def abort(self) -> None:
        """Stop the worker and close the file without a summary."""
        self._stop_worker()
        super().abort()

    # ------------------------------------------------------------ worker
    def _stop_worker(self) -> None:
        if self._worker.is_alive():
            self._queue.put(None)
            self._worker.join()

    def _raise_worker_error(self) -> None:
        """Raise the worker's failure (it stays failed: every later chunk is dropped)."""
        error = self._error
        if error is not None:
            raise OSError(f"writing the bag {self.path} failed: {error}") from error

    def _drain(self) -> None:
        while (chunk := self._queue.get()) is not None:
            if self._error is None:  # after a failure the rest is dropped, not written
                try:
                    self._write_chunk(chunk)
                except BaseException as exc:  # raised on the caller's thread
                    self._error = exc

    def _write_chunk(self, chunk: PendingChunk) -> None:
        """The chunk record, its message indexes and its chunk index (as rosbags lays them out)."""
        records = chunk.bio.getbuffer()
        size = len(records)
        compressed = self._compress(records)
        del records  # the BytesIO may be freed
        compression = _string(self.compression)
        head = struct.pack("<QQQI", chunk.message_start_time, chunk.message_end_time, size, 0)
        body_len = len(head) + len(compression) + 8 + len(compressed)
        bio = self.bio
        chunk_start = bio.tell()
        bio.write(_RECORD_HEAD.pack(_OP_CHUNK, body_len))
        bio.write(head)
        bio.write(compression)
        bio.write(struct.pack("<Q", len(compressed)))
        bio.write(compressed)
        chunk_end = bio.tell()
        offsets = []
        for cid, entries in chunk.msgs.items():
            offsets.append((cid, bio.tell()))
            pairs = np.asarray(entries, dtype="<u8").tobytes()  # (log time, offset) per message
            bio.write(_RECORD_HEAD.pack(_OP_MESSAGE_INDEX, 6 + len(pairs)))
            bio.write(struct.pack("<HI", cid, len(pairs)))
            bio.write(pairs)
        index = BytesIO()
        index.write(
            struct.pack(
                "<QQQQ",
                chunk.message_start_time,
                chunk.message_end_time,
                chunk_start,
                chunk_end - chunk_start,
            )
        )
        index.write(struct.pack("<I", len(offsets) * 10))
        for cid, offset in offsets:
            index.write(struct.pack("<HQ", cid, offset))
        index.write(struct.pack("<Q", bio.tell() - chunk_end))
        index.write(compression)
        index.write(struct.pack("<QQ", len(compressed), size))
        self.chunks.append(index)


class McapBagWriter(Writer):
    """``rosbags.rosbag2.Writer`` with :class:`ThreadedMcapWriter` as its MCAP storage."""

    STORAGE_PLUGINS: ClassVar[Mapping[StoragePlugin, Any]] = {
        **Writer.STORAGE_PLUGINS,
        StoragePlugin.MCAP: ThreadedMcapWriter,
    }
