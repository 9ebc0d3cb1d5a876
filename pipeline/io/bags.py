"""Camera images and laser ranges from ROS bags (ICD sections 3 and 4).

Reading goes through `rosbags.highlevel.AnyReader`: ROS 1 ``.bag`` files (one or several
split parts) or ROS 2 bag folders (sqlite3 or mcap storage; several folders are read as
parts of one recording). The message types are taken from the definitions stored in the
bag, with the ROS 2 Humble / ROS 1 Noetic type stores as fallback.

Time: the measurement time is always ``header.stamp`` (UTC, Unix epoch), as exact
integer nanoseconds ``sec * 10**9 + nanosec``. The bag receive time is never used as a
measurement time; it is used only to narrow the read with rosbags' own start/stop
filter, widened by `RECEIVE_MARGIN_NS` on both sides (so a message is found as long as
its receive time is within 2 s of its stamp).

Ordering: messages may be stored out of stamp order and may repeat. `iter_images`
reads the recording once: each serialized message's stamp is parsed from its first bytes,
the message (raw bytes, not yet decoded) goes into a heap of at most `REORDER_BUFFER`
messages, and the earliest is decoded and yielded when the heap is full, so a message may
be stored up to `REORDER_BUFFER` messages after its successors. One that arrives later
than that (earlier than an image already yielded) cannot be put in order any more: the
iterator raises `ReorderOverflow`, and the caller restarts with ``reorder_buffer=None``,
the two-pass path (pass 1 reads only the stamps and builds the index, pass 2 reads again,
decodes the selected messages and yields them in stamp order). Both paths yield the same
images and fill ``stats`` with the same counts. Of several messages with the same stamp
only the first in storage order is kept.

Writing (`BagWriter`, for the simulator and tests): ``kind`` is ``"ros1"``,
``"ros2-sqlite3"`` or ``"ros2-mcap"``; `BagWriter.new_part` starts a new split part.
"""

from __future__ import annotations

import heapq
import struct
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import cv2
import numpy as np

from rosbags.highlevel import AnyReader
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from pipeline.errors import InputError

__all__ = [
    "RECEIVE_MARGIN_NS", "IMAGE_TYPE", "COMPRESSED_IMAGE_TYPE", "RANGE_TYPE", "BAG_KINDS",
    "RangeSeries", "list_topics", "iter_images", "read_ranges", "BagWriter",
    "decode_image", "REORDER_BUFFER", "ReorderOverflow", "ChunkCrcCheck", "open_bags",
    "read_messages", "mcap_chunk_crcs", "mcap_storage", "compressed_ros1_parts", "unpack_ros1",
]

#: Margin by which the receive-time prefilter is widened around [start_ns, stop_ns), ns.
RECEIVE_MARGIN_NS = 2_000_000_000
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
RANGE_TYPE = "sensor_msgs/msg/Range"
BAG_KINDS = ("ros1", "ros2-sqlite3", "ros2-mcap")
#: Messages held back by the single-pass `iter_images` to put images in stamp order.
REORDER_BUFFER = 8
_NS = 1_000_000_000
#: The fix named when a recording cannot be read to the end.
DAMAGED_FIX = ("the recording is truncated or damaged: copy it again from the recorder, or "
               "repair its index (ROS 1: rosbag reindex; ROS 2: ros2 bag reindex)")


def _damaged(paths, topic, where, err) -> InputError:
    """The InputError for a bag that opened but could not be read (any rosbags/sqlite/mcap
    error while iterating or deserializing: truncated file, corrupt chunk, bad CDR)."""
    return InputError(_label(paths), f"topic {topic}", where,
                      f"cannot read the recording: {type(err).__name__}: {err}", fix=DAMAGED_FIX)


def _as_paths(paths) -> list[Path]:
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out = [Path(p) for p in paths]
    if not out:
        raise ValueError("paths: expected at least one bag path")
    return out


def _label(paths: list[Path]) -> str:
    return ", ".join(str(p) for p in paths)


@contextmanager
def _open(paths: list[Path]) -> Iterator[AnyReader]:
    is2 = any(p.suffix != ".bag" for p in paths)
    if is2 and any(p.suffix == ".bag" for p in paths):
        raise InputError(_label(paths), "bags", [str(p) for p in paths],
                         "mixes ROS 1 .bag files and ROS 2 bag folders")
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise InputError(_label(paths), "bags", missing, "bag does not exist")
    store = get_typestore(Stores.ROS2_HUMBLE if is2 else Stores.ROS1_NOETIC)
    try:
        reader = AnyReader(paths, default_typestore=store)
        reader.open()
    except Exception as err:  # rosbags raises several types for unreadable bags
        raise InputError(_label(paths), "bags", [str(p) for p in paths],
                         f"cannot open bag: {type(err).__name__}: {err}", fix=DAMAGED_FIX) from None
    try:
        yield reader
    except InputError:
        raise
    except Exception as err:  # safety net: any rosbags/sqlite/mcap/CDR error while reading
        raise InputError(_label(paths), "bags", [str(p) for p in paths],
                         f"cannot read the recording: {type(err).__name__}: {err}",
                         fix=DAMAGED_FIX) from None
    finally:
        reader.close()


@contextmanager
def open_bags(paths) -> Iterator[AnyReader]:
    """An open reader of a recording, for several ``iter_images(..., reader=)`` calls."""
    with _open(_as_paths(paths)) as reader:
        yield reader


def image_stamp_span_ns(paths, topics, receive_span_ns) -> tuple[int, int] | None:
    """First and last ``header.stamp`` of the image topics, from the messages received in the
    first and last ``2 RECEIVE_MARGIN_NS`` of the recording only, or None where that would mean
    reading whole images (sqlite3, unchunked MCAP, bz2 ROS 1 chunks: 8 s of images to
    decompress at parse time) or nothing was found there. ROS 1 bags and chunked MCAP are read
    from their index: only the first bytes of each uncompressed message are touched.

    Every image the readers can find has its receive time within RECEIVE_MARGIN_NS of its
    stamp, so none has a stamp outside this span (docs/processing.md): chunks can be planned on
    it without a margin of empty chunks.
    """
    paths = _as_paths(paths)
    start, stop = (int(x) for x in receive_span_ns)
    w = 2 * RECEIVE_MARGIN_NS
    with _open(paths) as reader:
        if reader.is2 and _mcap_storages(reader) is None:
            return None
        if not reader.is2:
            from rosbags.rosbag1.reader import decompressors
            if any(c.decompressor is decompressors["bz2"] for rd in reader.readers for c in rd.chunks.values()):
                return None
        conns = [c for c in reader.connections if c.topic in set(topics)]
        if not conns:
            return None
        is2 = reader.is2
        lo = [_raw_stamp_ns(raw, is2) for _, _, raw in _messages(reader, conns, start, start + w, True)]
        hi = [_raw_stamp_ns(raw, is2) for _, _, raw in _messages(reader, conns, max(stop - w, start), stop + 1,
                                                                 True)]
    if not lo or not hi:
        return None
    return min(lo), max(hi)


def list_topics(paths) -> dict[str, tuple[str | None, int]]:
    """Topics of a recording.

    Parameters
    ----------
    paths : path-like or sequence of path-like
        ROS 1 .bag files or ROS 2 bag folders (split parts of one recording).

    Returns
    -------
    dict
        ``topic -> (msgtype, message count)``; msgtype is None if it differs between parts.
    """
    paths = _as_paths(paths)
    with _open(paths) as reader:
        return {name: (info.msgtype, int(info.msgcount)) for name, info in reader.topics.items()}


def _connections(reader: AnyReader, paths, topic: str, allowed: tuple[str, ...]):
    conns = [c for c in reader.connections if c.topic == topic]
    topics = {name: (info.msgtype, int(info.msgcount)) for name, info in reader.topics.items()}
    if not conns or topics.get(topic, (None, 0))[1] == 0:
        avail = ", ".join(f"{t} [{m}, {n}]" for t, (m, n) in sorted(topics.items())) or "none"
        raise InputError(_label(paths), f"topic {topic}", topic,
                         f"topic missing or without messages; available: {avail}",
                         fix="check the topics in the flight config")
    for c in conns:
        if c.msgtype not in allowed:
            raise InputError(_label(paths), f"topic {topic}", c.msgtype,
                             f"wrong message type, expected {' or '.join(allowed)}")
    return conns


# ---------------------------------------------------------------------------------------------
# zero-copy message source for uncompressed MCAP chunks
#
# rosbags' MCAP reader reads each chunk from the file and copies every message out of it (three
# copies of each 1.9 MB frame). A tracking frame needs only the pixels of three small windows,
# so for chunks stored without compression (what ros2 bag record writes by default) the
# messages are handed out as memoryviews of the memory-mapped file instead: only the pages the
# detector reads are ever touched. The index (chunk and message index records) is rosbags'
# own; compressed chunks go through rosbags' ``msgsrc``. Messages come in exactly the order of
# ``AnyReader.messages`` (per chunk by log time, chunks merged by log time, storage files one
# after the other, bag parts merged by log time). The chunk CRC is not checked on this path
# (that would read every byte; the provenance SHA-256 does read them).

_U64 = struct.Struct("<Q")
_MSG_HEAD = struct.Struct("<BQHIQQ")  # opcode 0x05, record length, channel, sequence, log, publish


def _mcap_storages(reader):
    """(bag directory reader, [MCAP files]) per part, or None when any part is not a ROS 2
    directory of indexed MCAP files (then rosbags reads everything)."""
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
        if not files or not all(isinstance(st, McapReader) and st.chunks and st.bio is not None
                                for st in files):
            return None
        out.append((d, files))
    return out


def _chunk_views(st, chunk, channel_map, start, stop, small=False):
    """Messages of one uncompressed chunk as (log_time, chunk offset, conn, memoryview).

    Each chunk is mapped on its own (and its message index with it), so the mapping, and the
    pages of it the detector touched, go away with the last image of the chunk still in use:
    a job's resident memory does not grow with the length of what it reads.
    """
    import mmap

    yield (chunk.message_start_time, 0, None, None)  # lets heapq.merge start lazily, as rosbags
    end = chunk.chunk_start_offset + chunk.chunk_length + chunk.message_index_length  # + its indexes
    a0 = chunk.chunk_start_offset - chunk.chunk_start_offset % mmap.ALLOCATIONGRANULARITY
    mm = mmap.mmap(st.bio.fileno(), end - a0, access=mmap.ACCESS_READ, offset=a0)
    if small:  # a few bytes per message (ranges, stamps): no read-ahead of the images around them
        mm.madvise(mmap.MADV_RANDOM)
    base = chunk.chunk_start_offset + 9 + 40 - a0  # opcode, length, 4 fields, empty compression
    if not chunk.message_index_offsets:  # written without message index records
        yield from _scan_chunk_views(mm, base, chunk, channel_map, start, stop)
        return
    entries = []
    for cid, conn in channel_map.items():
        off = chunk.message_index_offsets.get(cid)
        if off is None:
            continue
        off -= a0
        if mm[off] != 0x07:
            raise ValueError(f"MCAP message index at offset {off}: opcode {mm[off]}, expected 7")
        (n_bytes,) = struct.unpack_from("<I", mm, off + 9 + 2)
        pairs = np.frombuffer(mm, dtype="<u8", count=n_bytes // 8, offset=off + 15).reshape(-1, 2)
        for log_time, rec in pairs.tolist():
            if start <= log_time < stop:
                entries.append((log_time, rec, cid, conn))
    entries.sort(key=lambda e: (e[0], e[1]))  # time order, record order for equal times
    for log_time, rec, cid, conn in entries:
        at = base + rec
        op, length, channel, _, lt, _ = _MSG_HEAD.unpack_from(mm, at)
        if op != 0x05 or channel != cid or lt != log_time or at + 9 + length > len(mm):
            raise ValueError(f"MCAP message record at offset {a0 + at} does not match its index "
                             f"(opcode {op}, channel {channel}, log time {lt})")
        yield (log_time, chunk.chunk_start_offset, conn, memoryview(mm)[at + 31:at + 9 + length])


def _scan_chunk_views(mm, base, chunk, channel_map, start, stop):
    """`_chunk_views` of a chunk without message index records (rosbag2's ``noMessageIndex``
    storage option): its records are walked instead, in the same order (log time, then
    record order). rosbags' reader skips such chunks altogether: they have no channel counts."""
    entries = []
    pos, end = base, base + chunk.uncompressed_size
    while pos < end:
        op, length = mm[pos], _U64.unpack_from(mm, pos + 1)[0]
        if pos + 9 + length > end:
            raise ValueError(f"MCAP record at offset {pos} runs past the end of its chunk")
        if op == 0x05:
            _, _, channel, _, log_time, _ = _MSG_HEAD.unpack_from(mm, pos)
            conn = channel_map.get(channel)
            if conn is not None and start <= log_time < stop:
                entries.append((log_time, pos, conn, pos + 9 + length))
        pos += 9 + length
    entries.sort(key=lambda e: (e[0], e[1]))
    for log_time, at, conn, stop_at in entries:
        yield (log_time, chunk.chunk_start_offset, conn, memoryview(mm)[at + 31:stop_at])


def _storage_messages(st, channel_map, start, stop, small=False):
    from rosbags.rosbag2.storage_mcap import msgsrc

    start = -(2**63) if start is None else start
    stop = 2**63 - 1 if stop is None else stop
    srcs = []
    for chunk in st.chunks:
        # a chunk without message index records has no channel counts: it may hold anything
        if not (start < chunk.message_end_time + 1 and chunk.message_start_time < stop
                and (not chunk.message_index_offsets
                     or any(chunk.channel_count.get(cid, 0) for cid in channel_map))):
            continue
        if chunk.compression == "":
            srcs.append(_chunk_views(st, chunk, channel_map, start, stop, small))
        else:
            srcs.append(msgsrc(chunk, channel_map, start, stop, st.bio))
    for log_time, offset, conn, data in heapq.merge(*srcs):
        if offset:
            yield conn, log_time, data


# ---------------------------------------------------------------------------------------------
# zero-copy message source for ROS 1 bags
#
# rosbags' ROS 1 reader reads (and decompresses) the whole chunk of every message it yields:
# reading the ranges of a bag reads every image chunk. The bag's index records give each
# message's chunk and offset, so uncompressed chunks (``rosbag record``'s default) are mapped
# and the messages handed out as views; a compressed chunk is decompressed once per pass, as
# rosbags does. The order is rosbags': per part the connections' index entries merged by
# (time, chunk position, offset), the parts merged by time.

_ROS1_OP_MSGDATA, _ROS1_OP_CONNECTION = 2, 7


def _ros1_header(buf, at: int) -> tuple[dict, int]:
    """The fields of the ROS 1 record header at ``at`` and the position after it."""
    (n,) = struct.unpack_from("<I", buf, at)
    head = bytes(buf[at + 4:at + 4 + n])
    if len(head) != n:
        raise ValueError(f"ROS 1 record header at chunk offset {at} runs past the chunk")
    fields, i = {}, 0
    while i < n:
        (k,) = struct.unpack_from("<I", head, i)
        name, sep, value = head[i + 4:i + 4 + k].partition(b"=")
        if not sep or i + 4 + k > n:
            raise ValueError(f"ROS 1 record header at chunk offset {at} is damaged")
        fields[name] = value
        i += 4 + k
    return fields, at + 4 + n


def _ros1_messages(rd, conns, start, stop, small=False):
    """``rd.messages(connections=conns, start=, stop=)`` of one rosbags ROS 1 part reader,
    with uncompressed chunks read zero-copy (see above)."""
    import mmap

    from rosbags.rosbag1.reader import decompressors

    none = decompressors["none"]
    by_id = {c.id: c for c in rd.connections}
    cur, buf, base = None, None, 0
    for entry in heapq.merge(*[rd.indexes[c.id] for c in conns]):
        if start is not None and entry.time < start:
            continue
        if stop is not None and entry.time >= stop:
            return
        if entry.chunk_pos != cur:
            ch = rd.chunks[entry.chunk_pos]
            if ch.decompressor is none:
                a0 = ch.datapos - ch.datapos % mmap.ALLOCATIONGRANULARITY
                mm = mmap.mmap(rd.bio.fileno(), ch.datapos + ch.datasize - a0, access=mmap.ACCESS_READ,
                               offset=a0)
                if small:
                    mm.madvise(mmap.MADV_RANDOM)
                buf, base = memoryview(mm), ch.datapos - a0
            else:
                rd.bio.seek(ch.datapos)
                buf, base = memoryview(ch.decompressor(rd.bio.read(ch.datasize))), 0
            cur = entry.chunk_pos
        at = base + entry.offset
        while True:
            fields, at = _ros1_header(buf, at)
            (n,) = struct.unpack_from("<I", buf, at)
            if fields.get(b"op") != bytes([_ROS1_OP_CONNECTION]):
                break
            at += 4 + n
        if fields.get(b"op") != bytes([_ROS1_OP_MSGDATA]) or len(fields.get(b"time", b"")) != 8:
            raise ValueError(f"ROS 1 chunk at byte {entry.chunk_pos}: no message data at offset "
                             f"{entry.offset}")
        sec, nsec = struct.unpack("<II", fields[b"time"])
        if sec * _NS + nsec != entry.time or at + 4 + n > len(buf):
            raise ValueError(f"ROS 1 chunk at byte {entry.chunk_pos}: the message at offset "
                             f"{entry.offset} does not match its index")
        yield by_id[struct.unpack("<I", fields[b"conn"])[0]], entry.time, buf[at + 4:at + 4 + n]


def _messages(reader, conns, start=None, stop=None, small=False):
    """``reader.messages(connections=conns, start=, stop=)``, zero-copy where possible.

    ``small``: only a few bytes of each message will be read (ranges; the stamps of images):
    the kernel is told not to read ahead around them, which on a recording larger than the
    page cache would otherwise read most of the file from disk to get the ranges.
    """
    if not reader.is2:
        gens = []
        for rd in reader.readers:
            mine = [c for c in conns if c.owner is rd]
            if mine:
                gens.append(_ros1_messages(rd, mine, start, stop, small))
        yield from heapq.merge(*gens, key=lambda x: x[1])
        return
    parts = _mcap_storages(reader)
    if parts is None:
        yield from reader.messages(connections=conns, start=start, stop=stop)
        return
    gens = []
    for part, files in parts:
        mine = [c for c in conns if c.owner is part]
        if not mine:
            continue

        def part_messages(files=files, mine=mine):
            for st in files:
                cmap = {x.id: c for x in st.connections for c in mine
                        if x.topic == c.topic and x.msgtype == c.msgtype}
                if cmap:
                    yield from _storage_messages(st, cmap, start, stop, small)
        gens.append(part_messages())
    yield from heapq.merge(*gens, key=lambda x: x[1])


def compressed_ros1_parts(paths) -> list[int]:
    """Indices of the ROS 1 parts of a recording that hold bz2 or lz4 chunks (index only)."""
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag1.reader import decompressors

    out = []
    for k, p in enumerate(_as_paths(paths)):
        if p.suffix != ".bag":
            continue
        with Reader1(p) as rd:
            if any(c.decompressor is not decompressors["none"] for c in rd.chunks.values()):
                out.append(k)
    return out


def unpack_ros1(src, dst) -> dict:
    """Write the ROS 1 bag ``src`` uncompressed to ``dst`` (atomically), every message and
    connection as stored, in the order the readers give them, so that every later pass reads
    it zero-copy: each compressed chunk of the recording is decompressed once per run.

    A copy read by `_ros1_messages` gives the messages of ``src`` in the same order: within a
    part the readers merge the connections' index entries by (time, chunk, offset), and the
    copy stores them in exactly that merged order. Returns counts for the log.
    """
    from rosbags.rosbag1 import Reader as Reader1

    src, dst = Path(src), Path(dst)
    tmp = dst.with_name(f".{dst.name}.tmp")
    tmp.unlink(missing_ok=True)
    n_msg = 0
    with Reader1(src) as rd:
        n_chunks = len(rd.chunks)
        w = Writer1(tmp)
        w.open()
        try:
            conn_map, made = {}, {}
            for c in rd.connections:
                key = (c.topic, c.msgtype, c.msgdef.data, c.digest, c.ext.callerid, c.ext.latching)
                if key not in made:  # rosbags refuses the same connection twice: share it
                    made[key] = w.add_connection(c.topic, c.msgtype, msgdef=c.msgdef.data, md5sum=c.digest,
                                                 callerid=c.ext.callerid, latching=c.ext.latching)
                conn_map[c.id] = made[key]
            for conn, t, raw in _ros1_messages(rd, rd.connections, None, None):
                w.write(conn_map[conn.id], t, raw)
                n_msg += 1
        except BaseException:
            w.close()
            tmp.unlink(missing_ok=True)
            raise
        w.close()
    tmp.replace(dst)
    return {"messages": n_msg, "chunks": n_chunks, "bytes_in": src.stat().st_size,
            "bytes_out": dst.stat().st_size}


def read_messages(reader, conns, start=None, stop=None, small=False):
    """``(connection, receive time ns, raw bytes)`` of ``conns`` in rosbags' order: the
    reader every stage uses (zero-copy for uncompressed MCAP chunks, chunks without message
    index records included; see `_messages`)."""
    return _messages(reader, conns, start, stop, small)


def _mcap_chunk_table(path) -> tuple[list[tuple[int, int, int, str]], bool]:
    """`mcap_chunk_crcs` of an MCAP file and whether every chunk has message index records,
    from one read of its index."""
    from rosbags.rosbag2.storage_mcap import McapReader

    st = McapReader(Path(path))
    st.open()
    try:
        out = []
        for c in st.chunks:
            st.bio.seek(c.chunk_start_offset + 9 + 24)
            (crc,) = struct.unpack("<I", st.bio.read(4))
            start = c.chunk_start_offset + 9 + 40 + len(c.compression)
            out.append((start, start + (c.compressed_size if c.compression else c.uncompressed_size),
                        crc, c.compression))
        return sorted(out), all(c.message_index_offsets for c in st.chunks)
    finally:
        st.close()


def mcap_chunk_crcs(path) -> list[tuple[int, int, int, str]]:
    """``(start, stop, crc32, compression)`` of every chunk of an MCAP file: the file byte
    range of an uncompressed chunk's records, or of a compressed chunk's data; crc32 is that
    of the uncompressed records, 0 when the writer wrote none (``noChunkCRC``)."""
    return _mcap_chunk_table(path)[0]


def mcap_storage(path) -> dict:
    """How an MCAP file was written, for `inspect` and the logs: ``chunks`` (count),
    ``compression`` (sorted names, ``""`` for none), ``without_crc`` (chunks written without a
    CRC: damage there cannot be detected) and ``message_index`` (False when written with
    rosbag2's ``noMessageIndex``: read from the chunk records themselves)."""
    chunks, indexed = _mcap_chunk_table(path)
    return {"chunks": len(chunks), "compression": sorted({c[3] for c in chunks}),
            "without_crc": sum(1 for c in chunks if not c[2]), "message_index": indexed}


class ChunkCrcCheck:
    """CRC-32 of the uncompressed MCAP chunks of a file fed in order, block by block.

    The zero-copy reader (:func:`_messages`) does not check chunk CRCs (it does not read the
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
        import zlib

        end = offset + len(block)
        mv = memoryview(block)
        while self._k < len(self.chunks):
            a, b, want = self.chunks[self._k]
            if a >= end:
                return
            lo, hi = max(a, offset), min(b, end)
            if hi > lo:
                self._crc = zlib.crc32(mv[lo - offset:hi - offset], self._crc)
            if b > end:
                return
            if self._crc != want:
                raise InputError(str(self.path), f"MCAP chunk at byte {a - 49}", f"crc32 {self._crc:#010x}",
                                 f"chunk checksum mismatch (stored {want:#010x}): the recording is damaged",
                                 fix=DAMAGED_FIX)
            self.checked += 1
            self._k += 1
            self._crc = 0


def _raw_stamp_ns(raw, is2: bool) -> int:
    """``header.stamp`` in ns from the first bytes of a serialized message.

    Every message read here starts with std_msgs/Header. CDR: 4-byte encapsulation
    header (byte 1 = 1: little endian), then int32 sec, uint32 nanosec. ROS 1: uint32
    seq, uint32 sec, uint32 nsec, little endian.
    """
    if is2:
        fmt = "<iI" if raw[1] == 1 else ">iI"
    else:
        fmt = "<II"
    sec, nsec = struct.unpack_from(fmt, raw, 4)
    return sec * _NS + nsec


def _stamp_ns(msg) -> int:
    return int(msg.header.stamp.sec) * _NS + int(msg.header.stamp.nanosec)


def decode_image(msg, msgtype: str, *, bag="<bag>", topic="<topic>") -> np.ndarray:
    """Decode a mono image message into a 2-D array.

    Parameters
    ----------
    msg : deserialized ``sensor_msgs/msg/Image`` or ``CompressedImage``
    msgtype : str
        Its type name.
    bag, topic : str, optional
        Named in errors.

    Returns
    -------
    numpy.ndarray, (height, width) uint8 or uint16, native byte order
        Row padding (``step``) removed, ``is_bigendian`` honoured.

    Raises
    ------
    InputError
        For encodings other than mono8/mono16, formats other than png, and sizes
        inconsistent with ``step``/``height``.
    """
    stamp = _stamp_ns(msg)
    where = f"topic {topic} stamp {stamp}"
    if msgtype == IMAGE_TYPE:
        enc = msg.encoding
        if enc == "mono8":
            bpp, dt = 1, np.dtype(np.uint8)
        elif enc == "mono16":
            bpp, dt = 2, np.dtype(">u2" if msg.is_bigendian else "<u2")
        else:
            raise InputError(bag, where, enc, "unsupported image encoding (ICD: mono8 or mono16)")
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        data = np.frombuffer(msg.data, dtype=np.uint8)
        if step < w * bpp or data.size < step * h:
            raise InputError(bag, where, {"width": w, "height": h, "step": step,
                                          "data bytes": int(data.size)},
                             "image size inconsistent with step")
        rows = data[: step * h].reshape(h, step)[:, : w * bpp]
        img = np.ascontiguousarray(rows).view(dt)
        return img if bpp == 1 else img.astype(np.uint16, copy=False)
    if msgtype == COMPRESSED_IMAGE_TYPE:
        fmt = msg.format
        if "png" not in fmt.lower():
            raise InputError(bag, where, fmt, "unsupported compressed format (ICD: lossless png)")
        img = cv2.imdecode(np.frombuffer(msg.data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise InputError(bag, where, fmt, "PNG data cannot be decoded")
        if img.ndim != 2 or img.dtype not in (np.uint8, np.uint16):
            raise InputError(bag, where, f"{fmt} {img.dtype} {img.shape}",
                             "PNG is not a single-channel 8- or 16-bit image")
        return img
    raise InputError(bag, f"topic {topic}", msgtype, "not an image message type")


class ReorderOverflow(InputError):
    """An image is stored later than the reorder buffer allows; restart two-pass.

    Raised by `iter_images` (single pass) after it has yielded images; the images yielded so
    far are a wrong prefix. ``iter_images(..., reorder_buffer=None)`` reads the recording
    twice and is exact for any order.
    """


def _index(reader, conns, is2, start_ns, stop_ns, stats, margin=(RECEIVE_MARGIN_NS, RECEIVE_MARGIN_NS)):
    """Pass 1: (position in storage order, stamp) of messages to keep, sorted by stamp."""
    lo = None if start_ns is None else int(start_ns) - int(margin[0])
    hi = None if stop_ns is None else int(stop_ns) + int(margin[1])
    stamps = []
    n_ooo = 0
    latest = None
    for _, _, raw in _messages(reader, conns, lo, hi):
        s = _raw_stamp_ns(raw, is2)
        if latest is not None and s < latest:
            n_ooo += 1
        latest = s if latest is None else max(latest, s)
        stamps.append(s)
    st = np.array(stamps, dtype=np.int64)
    pos = np.arange(st.size, dtype=np.int64)
    inside = np.ones(st.size, bool)
    if start_ns is not None:
        inside &= st >= int(start_ns)
    if stop_ns is not None:
        inside &= st < int(stop_ns)
    order = np.lexsort((pos[inside], st[inside]))  # by stamp, then storage order
    st_in, pos_in = st[inside][order], pos[inside][order]
    first = np.ones(st_in.size, bool)
    first[1:] = st_in[1:] != st_in[:-1]
    if stats is not None:
        stats.update(messages=int(st.size), outside_window=int((~inside).sum()),
                     out_of_order=int(n_ooo), duplicates=int((~first).sum()),
                     kept=int(first.sum()))
    return pos_in[first], st_in[first], lo, hi


def iter_images(paths, topic: str, start_ns: int | None = None, stop_ns: int | None = None,
                stats: dict | None = None, reorder_buffer: int | None = REORDER_BUFFER,
                receive_margin_ns: tuple[int, int] = (RECEIVE_MARGIN_NS, RECEIVE_MARGIN_NS),
                reader=None) -> Iterator[tuple[int, np.ndarray]]:
    """Images of one topic in stamp order, duplicates dropped.

    Parameters
    ----------
    paths : path-like or sequence of path-like
        Bag parts of one recording.
    topic : str
        Image topic (``sensor_msgs/msg/Image`` mono8/mono16 or ``CompressedImage`` png).
    start_ns, stop_ns : int, optional
        Keep images with ``start_ns <= header.stamp < stop_ns`` (Unix ns, UTC).
    stats : dict, optional
        Filled with ``messages`` (read in the widened receive-time window),
        ``outside_window``, ``out_of_order`` (stored with a stamp earlier than a previous
        one), ``duplicates`` (same stamp as a kept one, dropped) and ``kept``: when the
        iterator is exhausted (single pass) or when it starts (two-pass).
    reorder_buffer : int or None
        Single pass holding back at most this many raw messages (module docstring);
        None: the two-pass path, exact for any storage order.
    receive_margin_ns : (before, after) ints
        The receive-time prefilter reads ``[start_ns - before, stop_ns + after)``. Every
        message read before ``start_ns`` in stamp is read for nothing: a caller that wants
        only the first image after ``start_ns`` can lower ``before`` (images received more
        than ``before`` ahead of their stamp are then not seen).

    Yields
    ------
    stamp_ns : int
        ``header.stamp`` in ns since the Unix epoch (exact integer).
    image : numpy.ndarray, (height, width) uint8 or uint16
        A view of the message bytes where the layout allows (no copy).

    Raises
    ------
    InputError
        Missing topic or no messages (lists the available topics), wrong message
        type, unsupported encoding or format (names bag, topic, stamp, encoding); a
        recording that cannot be read to the end (truncated, corrupt chunk or message:
        names the last stamp read and the rosbags error).
    ReorderOverflow
        Single pass only: an image stored more than `reorder_buffer` messages late.

    ``reader``: an open reader of these paths (:func:`open_bags`) to use instead of opening
    them (opening reads the whole index: many short reads share one reader).
    """
    paths = _as_paths(paths)
    before, after = (int(m) for m in receive_margin_ns)
    if reorder_buffer is None:
        yield from _iter_two_pass(paths, topic, start_ns, stop_ns, stats, (before, after))
        return
    k_max = int(reorder_buffer)
    if k_max < 1:
        raise ValueError(f"reorder_buffer: expected an integer >= 1 or None, got {reorder_buffer!r}")
    label = _label(paths)
    with (_open(paths) if reader is None else nullcontext(reader)) as reader:
        conns = _connections(reader, paths, topic, (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE))
        is2 = reader.is2
        lo = None if start_ns is None else int(start_ns) - before
        hi = None if stop_ns is None else int(stop_ns) + after
        s_lo = None if start_ns is None else int(start_ns)
        s_hi = None if stop_ns is None else int(stop_ns)
        n_msg = n_out = n_ooo = n_dup = n_kept = 0
        latest = None
        last = None  # stamp of the last image yielded
        heap: list = []  # (stamp, storage position, connection, raw)

        def release():
            """Pop the earliest held image: (stamp, image), or None for a repeated stamp."""
            nonlocal last, n_dup, n_kept
            s, _, conn, raw = heapq.heappop(heap)
            if s == last:
                n_dup += 1
                return None
            last = s
            n_kept += 1
            # a memoryview: rosbags then slices the message without copying the image bytes
            msg = reader.deserialize(memoryview(raw), conn.msgtype)
            return s, decode_image(msg, conn.msgtype, bag=label, topic=topic)

        for pos, (conn, _, raw) in enumerate(_guarded(_messages(reader, conns, lo, hi), paths, topic,
                                                      lambda: last)):
            s = _raw_stamp_ns(raw, is2)
            n_msg += 1
            if latest is not None and s < latest:
                n_ooo += 1
            latest = s if latest is None or s > latest else latest
            if (s_lo is not None and s < s_lo) or (s_hi is not None and s >= s_hi):
                n_out += 1
                continue
            if last is not None and s <= last:
                if s == last:  # the first in storage order was yielded already
                    n_dup += 1
                    continue
                raise ReorderOverflow(label, f"topic {topic} message {pos}", s,
                                      f"stored after the image of stamp {last} was yielded, more "
                                      f"than the reorder buffer ({k_max} messages) allows",
                                      fix="read with reorder_buffer=None (two passes)")
            heapq.heappush(heap, (s, pos, conn, raw))
            if len(heap) > k_max and (frame := release()) is not None:
                yield frame
        while heap:
            if (frame := release()) is not None:
                yield frame
    if stats is not None:
        stats.update(messages=n_msg, outside_window=n_out, out_of_order=n_ooo, duplicates=n_dup,
                     kept=n_kept)


def _guarded(messages, paths, topic, last_stamp):
    """``messages``, with any error of the reader (truncated file, corrupt chunk or record)
    turned into the InputError naming the last stamp yielded (``last_stamp()``)."""
    while True:
        try:
            item = next(messages)
        except StopIteration:
            return
        except InputError:
            raise
        except Exception as err:
            raise _damaged(paths, topic, f"message after stamp {last_stamp()}", err) from None
        yield item


def _iter_two_pass(paths, topic, start_ns, stop_ns, stats, margin=(RECEIVE_MARGIN_NS, RECEIVE_MARGIN_NS)):
    """The exact two-pass path of `iter_images` (module docstring)."""
    label = _label(paths)
    with _open(paths) as reader:
        conns = _connections(reader, paths, topic, (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE))
        is2 = reader.is2
        try:
            keep_pos, keep_st, lo, hi = _index(reader, conns, is2, start_ns, stop_ns, stats, margin)
        except Exception as err:  # truncated file, corrupt chunk, short message
            raise _damaged(paths, topic, "reading the stamps", err) from None
        if keep_pos.size == 0:
            return
        # rank of each kept storage position in stamp order
        rank = {int(p): r for r, p in enumerate(keep_pos)}
        pending: dict[int, tuple[int, np.ndarray]] = {}
        nxt = 0
        messages = enumerate(_messages(reader, conns, lo, hi))
        last = None
        while True:
            try:
                pos, (conn, _, raw) = next(messages)
            except StopIteration:
                break
            except Exception as err:
                raise _damaged(paths, topic, f"message after stamp {last}", err) from None
            r = rank.get(pos)
            if r is None:
                continue
            try:
                msg = reader.deserialize(memoryview(raw), conn.msgtype)
                s = _stamp_ns(msg)
            except Exception as err:
                raise _damaged(paths, topic, f"message with stamp {int(keep_st[r])}", err) from None
            if s != int(keep_st[r]):  # the two passes must see the same messages
                raise InputError(label, f"topic {topic}", s, f"message {pos} changed between two "
                                 f"reads (stamp {int(keep_st[r])} before)", fix=DAMAGED_FIX)
            last = s
            pending[r] = (s, decode_image(msg, conn.msgtype, bag=label, topic=topic))
            while nxt in pending:
                yield pending.pop(nxt)
                nxt += 1


@dataclass(frozen=True)
class RangeSeries:
    """Laser range readings of one topic, in stamp order, duplicates dropped.

    Attributes
    ----------
    stamp_ns : (N,) int64
        ``header.stamp``, ns since the Unix epoch (UTC).
    range_m : (N,) float64
        Reported range, m (as stored: float32 in the message).
    valid : (N,) bool
        False where the range is NaN, infinite or outside ``[min_range, max_range]``.
    min_range, max_range : (N,) float64
        Limits reported with each reading, m.
    """

    stamp_ns: np.ndarray
    range_m: np.ndarray
    valid: np.ndarray
    min_range: np.ndarray
    max_range: np.ndarray

    def __len__(self) -> int:
        return int(self.stamp_ns.shape[0])


def read_ranges(paths, topic: str, stats: dict | None = None) -> RangeSeries:
    """Read all ``sensor_msgs/msg/Range`` messages of a topic.

    Parameters
    ----------
    paths : path-like or sequence of path-like
        Bag parts of one recording.
    topic : str
        Range topic.
    stats : dict, optional
        Filled with ``messages``, ``out_of_order``, ``duplicates``, ``kept``, ``invalid``.

    Returns
    -------
    RangeSeries
        Sorted by stamp; of several readings with the same stamp the first stored is kept.

    Raises
    ------
    InputError
        Missing topic or no messages, wrong message type, a recording that cannot be
        read to the end.
    """
    paths = _as_paths(paths)
    with _open(paths) as reader:
        conns = _connections(reader, paths, topic, (RANGE_TYPE,))
        rows = []
        try:
            for conn, _, raw in _messages(reader, conns, small=True):
                m = reader.deserialize(raw, conn.msgtype)
                rows.append((_stamp_ns(m), float(m.range), float(m.min_range), float(m.max_range)))
        except Exception as err:  # truncated file, corrupt chunk, bad CDR
            last = f"message after stamp {rows[-1][0]}" if rows else "first message"
            raise _damaged(paths, topic, last, err) from None
    st = np.array([r[0] for r in rows], dtype=np.int64)
    vals = np.array([r[1:] for r in rows], dtype=np.float64).reshape(-1, 3)
    n_ooo = int(np.sum(st[1:] < np.maximum.accumulate(st)[:-1])) if st.size else 0
    order = np.argsort(st, kind="stable")
    st, vals = st[order], vals[order]
    first = np.ones(st.size, bool)
    first[1:] = st[1:] != st[:-1]
    st, vals = st[first], vals[first]
    r, lo, hi = vals[:, 0], vals[:, 1], vals[:, 2]
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(r) & (r >= lo) & (r <= hi)
    if stats is not None:
        stats.update(messages=len(rows), out_of_order=n_ooo, duplicates=int((~first).sum()),
                     kept=int(st.size), invalid=int((~valid).sum()))
    return RangeSeries(stamp_ns=st, range_m=r.copy(), valid=valid, min_range=lo.copy(),
                       max_range=hi.copy())


# --------------------------------------------------------------------------- writing


class BagWriter:
    """Write image and range messages to a ROS 1 or ROS 2 bag (simulator, tests).

    Parameters
    ----------
    path : path-like
        First part: a ``.bag`` file for ``"ros1"``, a (new) folder for ROS 2. Further
        parts (`new_part`) are named ``<stem>_<k><suffix>`` next to it.
    kind : {"ros1", "ros2-sqlite3", "ros2-mcap"}

    Notes
    -----
    Use as a context manager. Messages are written in the order added; ``receive_ns``
    (default: the stamp) is the bag time. `paths` lists the parts written.
    """

    def __init__(self, path, kind: str):
        if kind not in BAG_KINDS:
            raise ValueError(f"kind: expected one of {BAG_KINDS}, got {kind!r}")
        self.kind = kind
        self._base = Path(path)
        if kind == "ros1" and self._base.suffix != ".bag":
            raise ValueError(f"path: a ROS 1 bag must end in .bag, got {self._base}")
        self._ts = get_typestore(Stores.ROS1_NOETIC if kind == "ros1" else Stores.ROS2_HUMBLE)
        self.paths: list[Path] = []
        self._writer = None
        self._conns: dict[tuple[str, str], object] = {}
        self._open_part()

    def _open_part(self):
        k = len(self.paths)
        p = self._base if k == 0 else self._base.with_name(
            f"{self._base.stem}_{k}{self._base.suffix}")
        if self.kind == "ros1":
            w = Writer1(p)
        else:
            plugin = StoragePlugin.MCAP if self.kind == "ros2-mcap" else StoragePlugin.SQLITE3
            w = Writer2(p, version=9, storage_plugin=plugin)
        w.open()
        self._writer, self._conns = w, {}
        self.paths.append(p)

    def new_part(self) -> Path:
        """Close the current part and start the next split part; returns its path."""
        self._writer.close()
        self._open_part()
        return self.paths[-1]

    def close(self) -> None:
        """Close the current part."""
        if self._writer is not None:
            self._writer.close()
            self._writer = None

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _header(self, stamp_ns: int):
        T = self._ts.types
        sec, nsec = divmod(int(stamp_ns), _NS)
        stamp = T["builtin_interfaces/msg/Time"](sec=sec, nanosec=nsec)
        if self.kind == "ros1":
            return T["std_msgs/msg/Header"](seq=0, stamp=stamp, frame_id="")
        return T["std_msgs/msg/Header"](stamp=stamp, frame_id="")

    def _write(self, topic, msgtype, msg, stamp_ns, receive_ns):
        key = (topic, msgtype)
        if key not in self._conns:
            self._conns[key] = self._writer.add_connection(topic, msgtype, typestore=self._ts)
        if self.kind == "ros1":
            data = self._ts.serialize_ros1(msg, msgtype)
        else:
            data = self._ts.serialize_cdr(msg, msgtype)
        t = int(stamp_ns if receive_ns is None else receive_ns)
        self._writer.write(self._conns[key], t, data)

    def add_image(self, topic: str, stamp_ns: int, image: np.ndarray, encoding: str = "mono8",
                  step_padding: int = 0, bigendian: bool = False, receive_ns: int | None = None,
                  ) -> None:
        """Add one image.

        Parameters
        ----------
        topic : str
        stamp_ns : int
            ``header.stamp``, ns since the Unix epoch.
        image : (H, W) uint8 or uint16
        encoding : {"mono8", "mono16", "png"} or any other string
            ``"png"`` writes a ``CompressedImage`` (8 or 16 bit from the dtype); any other
            string is written as an ``Image`` with that encoding and the raw bytes (for
            testing rejection of e.g. ``"rgb8"``).
        step_padding : int
            Extra bytes at the end of each row (``step = width * bpp + step_padding``).
        bigendian : bool
            For mono16: store big-endian with ``is_bigendian = 1``.
        receive_ns : int, optional
            Bag receive time; default `stamp_ns`.
        """
        img = np.asarray(image)
        if img.ndim != 2:
            raise ValueError(f"image: expected shape (H, W), got {img.shape}")
        T = self._ts.types
        hdr = self._header(stamp_ns)
        if encoding == "png":
            ok, buf = cv2.imencode(".png", img)
            if not ok:
                raise ValueError("image: PNG encoding failed")
            fmt = "png" if img.dtype == np.uint8 else "mono16; png compressed"
            msg = T[COMPRESSED_IMAGE_TYPE](header=hdr, format=fmt,
                                           data=np.frombuffer(buf.tobytes(), np.uint8))
            self._write(topic, COMPRESSED_IMAGE_TYPE, msg, stamp_ns, receive_ns)
            return
        if encoding == "mono16":
            img = img.astype(">u2" if bigendian else "<u2")
        h, w = img.shape
        rowbytes = img.view(np.uint8).reshape(h, -1)
        if step_padding:
            pad = np.full((h, step_padding), 0xAB, np.uint8)  # junk that must be ignored
            rowbytes = np.hstack([rowbytes, pad])
        msg = T[IMAGE_TYPE](header=hdr, height=h, width=w, encoding=encoding,
                            is_bigendian=int(bool(bigendian)), step=rowbytes.shape[1],
                            data=np.ascontiguousarray(rowbytes).reshape(-1))
        self._write(topic, IMAGE_TYPE, msg, stamp_ns, receive_ns)

    def add_range(self, topic: str, stamp_ns: int, range_m: float, min_range: float,
                  max_range: float, receive_ns: int | None = None) -> None:
        """Add one ``sensor_msgs/msg/Range`` reading (stored as float32), m."""
        T = self._ts.types
        msg = T[RANGE_TYPE](header=self._header(stamp_ns), radiation_type=1,
                            field_of_view=0.001, min_range=float(min_range),
                            max_range=float(max_range), range=float(range_m))
        self._write(topic, RANGE_TYPE, msg, stamp_ns, receive_ns)
