"""Zero-copy reading of ROS 1 bags from their index records, and the uncompressed copy of a
compressed part.

Where the bag code lives: `pipeline.io.bags` is the facade every other module uses; this
module is the ROS 1 half of its zero-copy reading, `pipeline.io.mcap` the MCAP half (the two
are the only places that touch rosbags' internals, checked for the pinned rosbags version by
``tests/test_rosbags_pin.py``).

rosbags' ROS 1 reader reads (and decompresses) the whole chunk of every message it yields:
reading the ranges of a bag reads every image chunk. The bag's index records give each
message's chunk and offset, so uncompressed chunks (``rosbag record``'s default) are mapped
and the messages handed out as views; a compressed chunk is decompressed once per pass, as
rosbags does. The order is rosbags': per part the connections' index entries merged by
(time, chunk position, offset), the parts merged by time.

rosbags internals used: ``AnyReader.readers``; of ``rosbag1.Reader``: ``indexes``
(``IndexData``: ``time``, ``chunk_pos``, ``offset``), ``chunks`` (``Chunk``: ``datasize``,
``datapos``, ``decompressor``), ``bio``; ``rosbag1.reader.decompressors`` (``none``, ``bz2``,
``lz4``). The record layout is the ROS 1 bag format 2.0
(http://wiki.ros.org/Bags/Format/2.0).
"""

from __future__ import annotations

import heapq
import mmap
import struct
from pathlib import Path

from pipeline.io.messages import NS

__all__ = ["ros1_messages", "part_messages", "has_compressed_chunks", "has_bz2_chunks", "unpack_ros1"]

#: ``op`` header field of a message data record and of a connection record.
OP_MSGDATA, OP_CONNECTION = 2, 7


def _record_header(buf, at: int) -> tuple[dict, int]:
    """The fields of the ROS 1 record header at ``at`` and the position after it."""
    (n,) = struct.unpack_from("<I", buf, at)
    head = bytes(buf[at + 4 : at + 4 + n])
    if len(head) != n:
        raise ValueError(f"ROS 1 record header at chunk offset {at} runs past the chunk")
    fields, i = {}, 0
    while i < n:
        (k,) = struct.unpack_from("<I", head, i)
        name, sep, value = head[i + 4 : i + 4 + k].partition(b"=")
        if not sep or i + 4 + k > n:
            raise ValueError(f"ROS 1 record header at chunk offset {at} is damaged")
        fields[name] = value
        i += 4 + k
    return fields, at + 4 + n


def part_messages(rd, conns, start, stop, small=False):
    """``rd.messages(connections=conns, start=, stop=)`` of one rosbags ROS 1 part reader,
    with uncompressed chunks read zero-copy (module docstring)."""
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
                mm = mmap.mmap(rd.bio.fileno(), ch.datapos + ch.datasize - a0, access=mmap.ACCESS_READ, offset=a0)
                if small:
                    mm.madvise(mmap.MADV_RANDOM)
                buf, base = memoryview(mm), ch.datapos - a0
            else:
                rd.bio.seek(ch.datapos)
                buf, base = memoryview(ch.decompressor(rd.bio.read(ch.datasize))), 0
            cur = entry.chunk_pos
        at = base + entry.offset
        while True:
            fields, at = _record_header(buf, at)
            (n,) = struct.unpack_from("<I", buf, at)
            if fields.get(b"op") != bytes([OP_CONNECTION]):
                break
            at += 4 + n
        if fields.get(b"op") != bytes([OP_MSGDATA]) or len(fields.get(b"time", b"")) != 8:
            raise ValueError(f"ROS 1 chunk at byte {entry.chunk_pos}: no message data at offset {entry.offset}")
        sec, nsec = struct.unpack("<II", fields[b"time"])
        if sec * NS + nsec != entry.time or at + 4 + n > len(buf):
            raise ValueError(
                f"ROS 1 chunk at byte {entry.chunk_pos}: the message at offset {entry.offset} does not match its index"
            )
        yield by_id[struct.unpack("<I", fields[b"conn"])[0]], entry.time, buf[at + 4 : at + 4 + n]


def ros1_messages(reader, conns, start=None, stop=None, small=False):
    """``(connection, receive time ns, raw bytes)`` of ``conns`` from an open ``AnyReader`` of
    ROS 1 parts, in the order of ``reader.messages`` (`part_messages` per part, merged by
    time). ``small``: see `pipeline.io.bags.read_messages`."""
    gens = []
    for rd in reader.readers:
        mine = [c for c in conns if c.owner is rd]
        if mine:
            gens.append(part_messages(rd, mine, start, stop, small))
    yield from heapq.merge(*gens, key=lambda x: x[1])


def has_bz2_chunks(reader) -> bool:
    """Whether any part of an open ``AnyReader`` of ROS 1 parts holds bz2-compressed chunks."""
    from rosbags.rosbag1.reader import decompressors

    return any(c.decompressor is decompressors["bz2"] for rd in reader.readers for c in rd.chunks.values())


def has_compressed_chunks(path) -> bool:
    """Whether the ROS 1 bag ``path`` holds bz2 or lz4 chunks (index only)."""
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag1.reader import decompressors

    with Reader1(Path(path)) as rd:
        return any(c.decompressor is not decompressors["none"] for c in rd.chunks.values())


def unpack_ros1(src, dst) -> dict:
    """Write the ROS 1 bag ``src`` uncompressed to ``dst`` (atomically), every message and
    connection as stored, in the order the readers give them, so that every later pass reads
    it zero-copy: each compressed chunk of the recording is decompressed once per run.

    A copy read by `part_messages` gives the messages of ``src`` in the same order: within a
    part the readers merge the connections' index entries by (time, chunk, offset), and the
    copy stores them in exactly that merged order. Returns counts for the log.
    """
    from rosbags.rosbag1 import Reader as Reader1
    from rosbags.rosbag1 import Writer as Writer1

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
                    made[key] = w.add_connection(
                        c.topic,
                        c.msgtype,
                        msgdef=c.msgdef.data,
                        md5sum=c.digest,
                        callerid=c.ext.callerid,
                        latching=c.ext.latching,
                    )
                conn_map[c.id] = made[key]
            for conn, t, raw in part_messages(rd, rd.connections, None, None):
                w.write(conn_map[conn.id], t, raw)
                n_msg += 1
        except BaseException:
            w.close()
            tmp.unlink(missing_ok=True)
            raise
        w.close()
    tmp.replace(dst)
    return {"messages": n_msg, "chunks": n_chunks, "bytes_in": src.stat().st_size, "bytes_out": dst.stat().st_size}
