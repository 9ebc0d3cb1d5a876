"""Camera images and laser ranges from ROS bags (ICD sections 3 and 4): the facade.

Every module outside ``pipeline/io`` reads a recording through this module's public names.
Where the bag code lives:

=============================  ===============================================================
`pipeline.io.bags`             this facade: open a recording, its topics, images in stamp order
                               (the two ordering paths), ranges, raw messages in rosbags'
                               order, the stamp span, the compressed ROS 1 parts
`pipeline.io.mcap`             zero-copy MCAP reading, the chunk table, the chunk CRC check
`pipeline.io.ros1`             zero-copy ROS 1 reading from the index, the uncompressed copy
`pipeline.io.images`           image decoding, the one image size check
`pipeline.io.checks`           one check per input rule (topics, message types) and the one
                               error form of a recording that cannot be opened or read
`pipeline.io.messages`         the ICD's message types and the header stamp (no I/O)
`pipeline.sim.bagwriter`       `BagWriter`, the simulator's (and tests') writer
=============================  ===============================================================

`pipeline.io.mcap` and `pipeline.io.ros1` are the only modules that touch rosbags' internals
(``tests/test_rosbags_pin.py`` pins them to the locked rosbags version); this facade uses
rosbags' public ``AnyReader`` only.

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

Errors: a recording that cannot be opened or read raises `pipeline.io.checks.recording_error`
(an InputError naming the parts, the field, the value and the reader's error); a missing
topic or a wrong message type, `pipeline.io.checks.check_topic`.
"""

from __future__ import annotations

import heapq
from contextlib import contextmanager, nullcontext
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator

import numpy as np
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from pipeline.errors import InputError
from pipeline.io.checks import DAMAGED_FIX, check_topic, recording_error, recording_label
from pipeline.io.images import check_image_size, decode_image
from pipeline.io.mcap import ChunkCrcCheck, mcap_chunk_crcs, mcap_messages, mcap_parts, mcap_storage
from pipeline.io.messages import (
    BAG_KINDS,
    COMPRESSED_IMAGE_TYPE,
    IMAGE_TYPE,
    RANGE_TYPE,
    TOPIC_TYPES,
    raw_stamp_ns,
    stamp_ns,
)
from pipeline.io.ros1 import has_bz2_chunks, has_compressed_chunks, ros1_messages, unpack_ros1

__all__ = [
    "RECEIVE_MARGIN_NS",
    "IMAGE_TYPE",
    "COMPRESSED_IMAGE_TYPE",
    "RANGE_TYPE",
    "TOPIC_TYPES",
    "BAG_KINDS",
    "DAMAGED_FIX",
    "RangeSeries",
    "as_paths",
    "open_bags",
    "topics_of",
    "list_topics",
    "iter_images",
    "read_ranges",
    "read_messages",
    "image_stamp_span_ns",
    "bag_span_ns",
    "raw_stamp_ns",
    "stamp_ns",
    "decode_image",
    "check_image_size",
    "recording_error",
    "REORDER_BUFFER",
    "ReorderOverflow",
    "ChunkCrcCheck",
    "mcap_chunk_crcs",
    "mcap_storage",
    "compressed_ros1_parts",
    "unpack_ros1",
]

#: Margin by which the receive-time prefilter is widened around [start_ns, stop_ns), ns.
RECEIVE_MARGIN_NS = 2_000_000_000
#: Messages held back by the single-pass `iter_images` to put images in stamp order.
REORDER_BUFFER = 8


def __getattr__(name):
    # `BagWriter` lives with the simulator (`pipeline.sim.bagwriter`); the name is kept here for
    # the callers that import it from the facade, without importing the writer on every read.
    if name == "BagWriter":
        from pipeline.sim.bagwriter import BagWriter

        return BagWriter
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def as_paths(paths) -> list[Path]:
    """The parts of a recording as a list of paths: one path-like or a sequence of them."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    out = [Path(p) for p in paths]
    if not out:
        raise ValueError("paths: expected at least one bag path")
    return out


@contextmanager
def open_bags(paths) -> Iterator[AnyReader]:
    """An open reader of a recording (rosbags' ``AnyReader``), for several reads
    (``iter_images(..., reader=)``, `read_messages`).

    Raises InputError when the parts mix ROS 1 and ROS 2, a part does not exist, the recording
    cannot be opened, or any error of the readers escapes the ``with`` body (`recording_error`).
    """
    paths = as_paths(paths)
    label = recording_label(paths)
    is2 = any(p.suffix != ".bag" for p in paths)
    if is2 and any(p.suffix == ".bag" for p in paths):
        raise InputError(label, "bags", [str(p) for p in paths], "mixes ROS 1 .bag files and ROS 2 bag folders")
    missing = [str(p) for p in paths if not p.exists()]
    if missing:
        raise InputError(label, "bags", missing, "bag does not exist")
    store = get_typestore(Stores.ROS2_HUMBLE if is2 else Stores.ROS1_NOETIC)
    try:
        reader = AnyReader(paths, default_typestore=store)
        reader.open()
    except Exception as err:  # rosbags raises several types for unreadable bags
        raise recording_error(paths, "bags", [str(p) for p in paths], err, "open") from None
    try:
        yield reader
    except InputError:
        raise
    except Exception as err:  # safety net: any rosbags/sqlite/mcap/CDR error while reading
        raise recording_error(paths, "bags", [str(p) for p in paths], err) from None
    finally:
        reader.close()


def topics_of(reader) -> dict[str, tuple[str | None, int]]:
    """`list_topics` of an open reader."""
    return {name: (info.msgtype, int(info.msgcount)) for name, info in reader.topics.items()}


def _connections(reader: AnyReader, paths, topic: str, kind: str):
    """The connections of ``topic``, checked as the ``kind`` ("image", "range") topic."""
    check_topic(topics_of(reader), topic, kind, recording_label(paths), f"topic {topic}")
    return [c for c in reader.connections if c.topic == topic]


def read_messages(reader, conns, start=None, stop=None, small=False):
    """``(connection, receive time ns, raw bytes)`` of ``conns`` in rosbags' order
    (``reader.messages(connections=conns, start=, stop=)``): the reader every stage uses.

    Zero-copy where possible: ROS 1 bags from their index (`pipeline.io.ros1`), MCAP
    recordings with uncompressed chunks, chunks without message index records included
    (`pipeline.io.mcap`); sqlite3 and message-compressed bags through rosbags.

    ``small``: only a few bytes of each message will be read (ranges; the stamps of images):
    the kernel is told not to read ahead around them, which on a recording larger than the
    page cache would otherwise read most of the file from disk to get the ranges.
    """
    if not reader.is2:
        yield from ros1_messages(reader, conns, start, stop, small)
        return
    parts = mcap_parts(reader)
    if parts is None:
        yield from reader.messages(connections=conns, start=start, stop=stop)
        return
    yield from mcap_messages(parts, conns, start, stop, small)


def bag_span_ns(bags) -> tuple[int, int]:
    """Receive-time span of all messages in the bags, ns (bag metadata only, no messages read)."""
    try:
        with AnyReader([Path(b) for b in bags]) as reader:
            return int(reader.start_time), int(reader.end_time)
    except Exception as err:  # rosbags raises its own error types for unreadable bags
        raise recording_error(bags, "bags", [str(b) for b in bags], err, "open") from None


def compressed_ros1_parts(paths) -> list[int]:
    """Indices of the ROS 1 parts of a recording that hold bz2 or lz4 chunks (index only)."""
    return [k for k, p in enumerate(as_paths(paths)) if p.suffix == ".bag" and has_compressed_chunks(p)]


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
    start, stop = (int(x) for x in receive_span_ns)
    w = 2 * RECEIVE_MARGIN_NS
    with open_bags(paths) as reader:
        if reader.is2 and mcap_parts(reader) is None:
            return None
        if not reader.is2 and has_bz2_chunks(reader):
            return None
        conns = [c for c in reader.connections if c.topic in set(topics)]
        if not conns:
            return None
        is2 = reader.is2
        lo = [raw_stamp_ns(raw, is2) for _, _, raw in read_messages(reader, conns, start, start + w, True)]
        hi = [
            raw_stamp_ns(raw, is2) for _, _, raw in read_messages(reader, conns, max(stop - w, start), stop + 1, True)
        ]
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
    with open_bags(paths) as reader:
        return topics_of(reader)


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
    for _, _, raw in read_messages(reader, conns, lo, hi):
        s = raw_stamp_ns(raw, is2)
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
        stats.update(
            messages=int(st.size),
            outside_window=int((~inside).sum()),
            out_of_order=int(n_ooo),
            duplicates=int((~first).sum()),
            kept=int(first.sum()),
        )
    return pos_in[first], st_in[first], lo, hi


def iter_images(
    paths,
    topic: str,
    start_ns: int | None = None,
    stop_ns: int | None = None,
    stats: dict | None = None,
    reorder_buffer: int | None = REORDER_BUFFER,
    receive_margin_ns: tuple[int, int] = (RECEIVE_MARGIN_NS, RECEIVE_MARGIN_NS),
    reader=None,
) -> Iterator[tuple[int, np.ndarray]]:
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
    paths = as_paths(paths)
    before, after = (int(m) for m in receive_margin_ns)
    if reorder_buffer is None:
        yield from _iter_two_pass(paths, topic, start_ns, stop_ns, stats, (before, after))
        return
    k_max = int(reorder_buffer)
    if k_max < 1:
        raise ValueError(f"reorder_buffer: expected an integer >= 1 or None, got {reorder_buffer!r}")
    label = recording_label(paths)
    with open_bags(paths) if reader is None else nullcontext(reader) as reader:
        conns = _connections(reader, paths, topic, "image")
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

        for pos, (conn, _, raw) in enumerate(
            _guarded(read_messages(reader, conns, lo, hi), paths, topic, lambda: last)
        ):
            s = raw_stamp_ns(raw, is2)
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
                raise ReorderOverflow(
                    label,
                    f"topic {topic} message {pos}",
                    s,
                    f"stored after the image of stamp {last} was yielded, more "
                    f"than the reorder buffer ({k_max} messages) allows",
                    fix="read with reorder_buffer=None (two passes)",
                )
            heapq.heappush(heap, (s, pos, conn, raw))
            if len(heap) > k_max and (frame := release()) is not None:
                yield frame
        while heap:
            if (frame := release()) is not None:
                yield frame
    if stats is not None:
        stats.update(messages=n_msg, outside_window=n_out, out_of_order=n_ooo, duplicates=n_dup, kept=n_kept)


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
            raise recording_error(paths, f"topic {topic}", f"message after stamp {last_stamp()}", err) from None
        yield item


def _iter_two_pass(paths, topic, start_ns, stop_ns, stats, margin=(RECEIVE_MARGIN_NS, RECEIVE_MARGIN_NS)):
    """The exact two-pass path of `iter_images` (module docstring)."""
    label = recording_label(paths)
    with open_bags(paths) as reader:
        conns = _connections(reader, paths, topic, "image")
        is2 = reader.is2
        try:
            keep_pos, keep_st, lo, hi = _index(reader, conns, is2, start_ns, stop_ns, stats, margin)
        except Exception as err:  # truncated file, corrupt chunk, short message
            raise recording_error(paths, f"topic {topic}", "reading the stamps", err) from None
        if keep_pos.size == 0:
            return
        # rank of each kept storage position in stamp order
        rank = {int(p): r for r, p in enumerate(keep_pos)}
        pending: dict[int, tuple[int, np.ndarray]] = {}
        nxt = 0
        messages = enumerate(read_messages(reader, conns, lo, hi))
        last = None
        while True:
            try:
                pos, (conn, _, raw) = next(messages)
            except StopIteration:
                break
            except Exception as err:
                raise recording_error(paths, f"topic {topic}", f"message after stamp {last}", err) from None
            r = rank.get(pos)
            if r is None:
                continue
            try:
                msg = reader.deserialize(memoryview(raw), conn.msgtype)
                s = stamp_ns(msg)
            except Exception as err:
                raise recording_error(paths, f"topic {topic}", f"message with stamp {int(keep_st[r])}", err) from None
            if s != int(keep_st[r]):  # the two passes must see the same messages
                raise InputError(
                    label,
                    f"topic {topic}",
                    s,
                    f"message {pos} changed between two reads (stamp {int(keep_st[r])} before)",
                    fix=DAMAGED_FIX,
                )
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
    paths = as_paths(paths)
    with open_bags(paths) as reader:
        conns = _connections(reader, paths, topic, "range")
        rows = []
        try:
            for conn, _, raw in read_messages(reader, conns, small=True):
                m = reader.deserialize(raw, conn.msgtype)
                rows.append((stamp_ns(m), float(m.range), float(m.min_range), float(m.max_range)))
        except Exception as err:  # truncated file, corrupt chunk, bad CDR
            last = f"message after stamp {rows[-1][0]}" if rows else "first message"
            raise recording_error(paths, f"topic {topic}", last, err) from None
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
        stats.update(
            messages=len(rows),
            out_of_order=n_ooo,
            duplicates=int((~first).sum()),
            kept=int(st.size),
            invalid=int((~valid).sum()),
        )
    return RangeSeries(stamp_ns=st, range_m=r.copy(), valid=valid, min_range=lo.copy(), max_range=hi.copy())
