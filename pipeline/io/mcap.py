"""Zero-copy reading of ROS 2 MCAP recordings, the chunk table and the chunk CRC check.

Where the bag code lives (docs/processing.md, "Reading the recording"): `pipeline.io.bags` is
the facade every other module uses; this module is the MCAP half of its zero-copy reading,
`pipeline.io.ros1` the ROS 1 half; `pipeline.io.images` decodes images, `pipeline.io.checks`
holds the input rules and the one error form, `pipeline.io.messages` the message types and
stamps; the simulator's writer is `pipeline.sim.bagwriter`.

This module and `pipeline.io.ros1` are the only places that touch rosbags' internals (the
names under "rosbags internals" below and in `pipeline.io.ros1`); ``tests/test_rosbags_pin.py``
checks that they still exist, with the fields and signatures used here, for the rosbags
version pinned in ``requirements.lock``, and fails naming what to re-verify after an upgrade.

rosbags' MCAP reader reads each chunk from the file and copies every message out of it (three
copies of each 1.9 MB frame). A tracking frame needs only the pixels of three small windows,
so for chunks stored without compression (what ros2 bag record writes by default) the
messages are handed out as memoryviews of the memory-mapped file instead: only the pages the
detector reads are ever touched. The index (chunk and message index records) is rosbags'
own; compressed chunks go through rosbags' ``msgsrc``. Messages come in exactly the order of
``AnyReader.messages`` (per chunk by log time, chunks merged by log time, storage files one
after the other, bag parts merged by log time). The chunk CRC is not checked on this path
(that would read every byte); `ChunkCrcCheck` checks it while the provenance SHA-256 reads
every byte anyway.

rosbags internals used: ``AnyReader.readers``, ``rosbag2.Reader.storage``,
``rosbag2.reader.DirectoryReader`` (``metadata.compression_mode``, ``storages``),
``rosbag2.storage_mcap.McapReader`` (``chunks``: ``ChunkInfo``, ``bio``, ``connections``) and
``rosbag2.storage_mcap.msgsrc(chunk, channel_map, start, stop, bio)``.
"""

from __future__ import annotations

import heapq
import mmap
import struct
import zlib
from pathlib import Path

import numpy as np

from pipeline.errors import InputError
from pipeline.io.checks import DAMAGED_FIX

__all__ = [
    "mcap_parts",
    "mcap_messages",
    "chunk_table",
    "mcap_chunk_crcs",
    "mcap_storage",
    "ChunkCrcCheck",
    "RECORD_HEAD",
    "CHUNK_CRC_AT",
    "CHUNK_RECORDS_AT",
    "MESSAGE_DATA_AT",
    "MESSAGE_INDEX_RECORDS_AT",
]

# Byte offsets of the MCAP format (https://mcap.dev/spec), from the start of a record.
#: Every record: opcode (uint8), then the length of its content (uint64).
RECORD_HEAD = 1 + 8
#: Chunk record (opcode 0x06): message_start_time, message_end_time, uncompressed_size (uint64
#: each), then uncompressed_crc (uint32).
CHUNK_CRC_AT = RECORD_HEAD + 3 * 8
#: ... then compression (uint32 length + string), records (uint64 length + bytes): the records
#: start here plus the length of the compression name.
CHUNK_RECORDS_AT = CHUNK_CRC_AT + 4 + 4 + 8
#: Message record (opcode 0x05): channel_id (uint16), sequence (uint32), log_time,
#: publish_time (uint64 each), then the data.
MESSAGE_DATA_AT = RECORD_HEAD + 2 + 4 + 8 + 8
#: MessageIndex record (opcode 0x07): channel_id (uint16), records (uint32 length, then
#: (log_time, offset) uint64 pairs).
MESSAGE_INDEX_RECORDS_AT = RECORD_HEAD + 2 + 4
_OP_MESSAGE, _OP_MESSAGE_INDEX = 0x05, 0x07
_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode 0x05, record length, channel, sequence, log, publish
assert _MSG_HEAD.size == MESSAGE_DATA_AT


def mcap_parts(reader):
    """(bag directory reader, [MCAP files]) per part of an open ``AnyReader``, or None when any
    part is not a ROS 2 directory of indexed MCAP files (then rosbags reads everything)."""
    from rosbags.rosbag2.reader import DirectoryReader
    from rosbags.rosbag2.storage_mcap import McapReader

    if not reader.is2:
        return None
    out = []
    for part in reader.readers:
        d = getattr(part, "storage", None)
        if not isinstance(d, DirectoryReader) or d.metadata.compression_mode == "message":
            return None
        files = list(d.storages)
        if not files or not all(isinstance(st, McapReader) and st.chunks and st.bio is not None for st in files):
            return None
        out.append((d, files))
    return out


def _chunk_views(st, chunk, channel_map, start, stop, small=False):
    """Messages of one uncompressed chunk as (log_time, chunk offset, conn, memoryview).

    Each chunk is mapped on its own (and its message index with it), so the mapping, and the
    pages of it the detector touched, go away with the last image of the chunk still in use:
    a job's resident memory does not grow with the length of what it reads.
    """
    yield (chunk.message_start_time, 0, None, None)  # lets heapq.merge start lazily, as rosbags
    end = chunk.chunk_start_offset + chunk.chunk_length + chunk.message_index_length  # + its indexes
    a0 = chunk.chunk_start_offset - chunk.chunk_start_offset % mmap.ALLOCATIONGRANULARITY
    mm = mmap.mmap(st.bio.fileno(), end - a0, access=mmap.ACCESS_READ, offset=a0)
    if small:  # a few bytes per message (ranges, stamps): no read-ahead of the images around them
        mm.madvise(mmap.MADV_RANDOM)
    base = chunk.chunk_start_offset + CHUNK_RECORDS_AT - a0  # uncompressed: empty compression name
    if not chunk.message_index_offsets:  # written without message index records
        yield from _scan_chunk_views(mm, base, chunk, channel_map, start, stop)
        return
    entries = []
    for cid, conn in channel_map.items():
        off = chunk.message_index_offsets.get(cid)
        if off is None:
            continue
        off -= a0
        if mm[off] != _OP_MESSAGE_INDEX:
            raise ValueError(f"MCAP message index at offset {off}: opcode {mm[off]}, expected 7")
        (n_bytes,) = struct.unpack_from("<I", mm, off + RECORD_HEAD + 2)
        pairs = np.frombuffer(mm, dtype="<u8", count=n_bytes // 8, offset=off + MESSAGE_INDEX_RECORDS_AT).reshape(-1, 2)
        for log_time, rec in pairs.tolist():
            if start <= log_time < stop:
                entries.append((log_time, rec, cid, conn))
    entries.sort(key=lambda e: (e[0], e[1]))  # time order, record order for equal times
    for log_time, rec, cid, conn in entries:
        at = base + rec
        op, length, channel, _, lt, _ = _MSG_HEAD.unpack_from(mm, at)
        if op != _OP_MESSAGE or channel != cid or lt != log_time or at + RECORD_HEAD + length > len(mm):
            raise ValueError(
                f"MCAP message record at offset {a0 + at} does not match its index "
                f"(opcode {op}, channel {channel}, log time {lt})"
            )
        yield (
            log_time,
            chunk.chunk_start_offset,
            conn,
            memoryview(mm)[at + MESSAGE_DATA_AT : at + RECORD_HEAD + length],
        )


def _scan_chunk_views(mm, base, chunk, channel_map, start, stop):
    """`_chunk_views` of a chunk without message index records (rosbag2's ``noMessageIndex``
    storage option): its records are walked instead, in the same order (log time, then
    record order). rosbags' reader skips such chunks altogether: they have no channel counts."""
    entries = []
    pos, end = base, base + chunk.uncompressed_size
    while pos < end:
        op, length = mm[pos], _U64.unpack_from(mm, pos + 1)[0]
        if pos + RECORD_HEAD + length > end:
            raise ValueError(f"MCAP record at offset {pos} runs past the end of its chunk")
        if op == _OP_MESSAGE:
            _, _, channel, _, log_time, _ = _MSG_HEAD.unpack_from(mm, pos)
            conn = channel_map.get(channel)
            if conn is not None and start <= log_time < stop:
                entries.append((log_time, pos, conn, pos + RECORD_HEAD + length))
        pos += RECORD_HEAD + length
    entries.sort(key=lambda e: (e[0], e[1]))
    for log_time, at, conn, stop_at in entries:
        yield (log_time, chunk.chunk_start_offset, conn, memoryview(mm)[at + MESSAGE_DATA_AT : stop_at])


def _storage_messages(st, channel_map, start, stop, small=False):
    from rosbags.rosbag2.storage_mcap import msgsrc

    start = -(2**63) if start is None else start
    stop = 2**63 - 1 if stop is None else stop
    srcs = []
    for chunk in st.chunks:
        # a chunk without message index records has no channel counts: it may hold anything
        if not (
            start < chunk.message_end_time + 1
            and chunk.message_start_time < stop
            and (not chunk.message_index_offsets or any(chunk.channel_count.get(cid, 0) for cid in channel_map))
        ):
            continue
        if chunk.compression == "":
            srcs.append(_chunk_views(st, chunk, channel_map, start, stop, small))
        else:
            srcs.append(msgsrc(chunk, channel_map, start, stop, st.bio))
    for log_time, offset, conn, data in heapq.merge(*srcs):
        if offset:
            yield conn, log_time, data


def mcap_messages(parts, conns, start=None, stop=None, small=False):
    """``(connection, receive time ns, raw bytes)`` of ``conns`` from the parts of
    `mcap_parts`, in the order of rosbags' ``AnyReader.messages`` (uncompressed chunks as
    views of the file). ``small``: see `pipeline.io.bags.read_messages`."""
    gens = []
    for part, files in parts:
        mine = [c for c in conns if c.owner is part]
        if not mine:
            continue

        def part_messages(files=files, mine=mine):
            for st in files:
                cmap = {x.id: c for x in st.connections for c in mine if x.topic == c.topic and x.msgtype == c.msgtype}
                if cmap:
                    yield from _storage_messages(st, cmap, start, stop, small)

        gens.append(part_messages())
    yield from heapq.merge(*gens, key=lambda x: x[1])


def chunk_table(path) -> tuple[list[tuple[int, int, int, str]], bool]:
    """`mcap_chunk_crcs` of an MCAP file and whether every chunk has message index records,
    from one read of its index."""
    from rosbags.rosbag2.storage_mcap import McapReader

    st = McapReader(Path(path))
    st.open()
    try:
        out = []
        for c in st.chunks:
            st.bio.seek(c.chunk_start_offset + CHUNK_CRC_AT)
            (crc,) = struct.unpack("<I", st.bio.read(4))
            start = c.chunk_start_offset + CHUNK_RECORDS_AT + len(c.compression)
            out.append(
                (start, start + (c.compressed_size if c.compression else c.uncompressed_size), crc, c.compression)
            )
        return sorted(out), all(c.message_index_offsets for c in st.chunks)
    finally:
        st.close()


def mcap_chunk_crcs(path) -> list[tuple[int, int, int, str]]:
    """``(start, stop, crc32, compression)`` of every chunk of an MCAP file: the file byte
    range of an uncompressed chunk's records, or of a compressed chunk's data; crc32 is that
    of the uncompressed records, 0 when the writer wrote none (``noChunkCRC``)."""
    return chunk_table(path)[0]


def mcap_storage(path) -> dict:
    """How an MCAP file was written, for `inspect` and the logs: ``chunks`` (count),
    ``compression`` (sorted names, ``""`` for none), ``without_crc`` (chunks written without a
    CRC: damage there cannot be detected) and ``message_index`` (False when written with
    rosbag2's ``noMessageIndex``: read from the chunk records themselves)."""
    chunks, indexed = chunk_table(path)
    return {
        "chunks": len(chunks),
        "compression": sorted({c[3] for c in chunks}),
        "without_crc": sum(1 for c in chunks if not c[2]),
        "message_index": indexed,
    }


class ChunkCrcCheck:
    """CRC-32 of the uncompressed MCAP chunks of a file fed in order, block by block.

    The zero-copy reader (`mcap_messages`) does not check chunk CRCs (it does not read the
    pixels it does not need); the job that hashes every input byte for the provenance feeds
    the same blocks here, so a damaged chunk still fails the run before any product exists.
    """

    def __init__(self, path):
        self.path = Path(path)
        try:
            chunks = mcap_chunk_crcs(path)
        except Exception:  # an unreadable index: the reading jobs report the damage
            chunks = []
        #: the uncompressed chunks with a CRC, checked here; compressed ones with a CRC are
        #: checked by rosbags when they are decompressed
        self.chunks = [(a, b, crc) for a, b, crc, comp in chunks if crc and not comp]
        #: chunks written without a CRC (``noChunkCRC``, the zstd_fast and fastwrite presets):
        #: damage in their pixels cannot be detected (docs/faults.md)
        self.unchecked = sum(1 for c in chunks if not c[2])
        self._k = 0
        self._crc = 0
        self.checked = 0

    def update(self, offset: int, block) -> None:
        """``block`` holds the file bytes from ``offset``; raises InputError on a mismatch."""
        end = offset + len(block)
        mv = memoryview(block)
        while self._k < len(self.chunks):
            a, b, want = self.chunks[self._k]
            if a >= end:
                return
            lo, hi = max(a, offset), min(b, end)
            if hi > lo:
                self._crc = zlib.crc32(mv[lo - offset : hi - offset], self._crc)
            if b > end:
                return
            if self._crc != want:
                raise InputError(
                    str(self.path),
                    f"MCAP chunk at byte {a - CHUNK_RECORDS_AT}",
                    f"crc32 {self._crc:#010x}",
                    f"chunk checksum mismatch (stored {want:#010x}): the recording is damaged",
                    fix=DAMAGED_FIX,
                )
            self.checked += 1
            self._k += 1
            self._crc = 0
