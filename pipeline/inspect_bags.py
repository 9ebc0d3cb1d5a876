"""What is in a recording: per topic message type, count, rate, time span, gaps, ordering.

One cheap pass over the bag(s): for topics whose messages start with ``std_msgs/Header``
the ``header.stamp`` is parsed from the first bytes of the serialized message
(`pipeline.io.messages.raw_stamp_ns`, no deserialization, no image decoding). Topics
without a header are counted and timed by the bag receive time (marked as such), since
they have no measurement time.

Per topic (all times from the stamps, ICD section 3):

- ``count``: messages stored; ``unique``: distinct stamps;
- ``duplicates``: messages whose stamp equals one already seen (``count - unique``);
- ``out_of_order``: messages stored with a stamp earlier than a previous one in storage
  order (the same definition as `pipeline.io.bags.iter_images`' ``stats``);
- ``rate_hz``: ``(unique - 1) / span`` and ``median_rate_hz``: ``1 / median spacing``
  (spacing of the sorted distinct stamps);
- ``start``/``end``: first and last stamp in UTC ISO 8601 and in GPS seconds of week
  (`pipeline.timebase`; the week and leap seconds are those of the first stamp unless
  given);
- ``gaps``: spacings larger than 3x the median spacing: count, largest (s) and the UTC
  time at which the largest starts;
- ``receive_lag_max_s``: largest ``|receive time - stamp|``; above
  `pipeline.io.bags.RECEIVE_MARGIN_NS` the windowed reads of the pipeline can miss the
  message.
"""

from __future__ import annotations

import datetime as _dt

import numpy as np

from pipeline.io.bags import RECEIVE_MARGIN_NS, as_paths, mcap_storage, open_bags, raw_stamp_ns, read_messages
from pipeline.timebase import GPS_EPOCH_UNIX_S, SECONDS_PER_WEEK, leap_seconds_for, unix_ns_to_gps_s

__all__ = ["inspect", "format_inspection", "GAP_FACTOR"]

#: A spacing counts as a gap when larger than this many median spacings.
GAP_FACTOR = 3.0
_NS = 1_000_000_000


def _utc_iso(stamp_ns: int) -> str:
    sec, ns = divmod(int(stamp_ns), _NS)
    d = _dt.datetime.fromtimestamp(sec, tz=_dt.timezone.utc)
    return d.strftime("%Y-%m-%dT%H:%M:%S") + f".{ns:09d}Z"


def _has_header(typestore, msgtype: str) -> bool:
    try:
        fields = typestore.fielddefs[msgtype][1]
    except (KeyError, IndexError, TypeError):
        return False
    if not fields:
        return False
    name, (_, detail) = fields[0]
    return name == "header" and str(detail).endswith("Header")


def _topic_stats(stamps_ns: np.ndarray, receive_ns: np.ndarray, gps_week, leap) -> dict:
    n = int(stamps_ns.size)
    out = {"count": n}
    if n == 0:
        return out
    running_max = np.maximum.accumulate(stamps_ns)
    out["out_of_order"] = int(np.sum(stamps_ns[1:] < running_max[:-1]))
    u = np.unique(stamps_ns)
    out["unique"] = int(u.size)
    out["duplicates"] = n - int(u.size)
    first, last = int(u[0]), int(u[-1])
    span_s = (last - first) / 1e9
    out["start_ns"], out["end_ns"] = first, last
    out["start_utc"], out["end_utc"] = _utc_iso(first), _utc_iso(last)
    g = unix_ns_to_gps_s(np.array([first, last], np.int64), gps_week, leap)
    out["start_gps_s"], out["end_gps_s"] = float(g[0]), float(g[1])
    out["duration_s"] = span_s
    out["receive_lag_max_s"] = float(np.max(np.abs(receive_ns - stamps_ns))) / 1e9
    if u.size >= 2:
        d_ns = np.diff(u)
        med = float(np.median(d_ns))
        out["rate_hz"] = (u.size - 1) / span_s
        out["median_dt_s"] = med / 1e9
        out["median_rate_hz"] = 1e9 / med
        big = np.flatnonzero(d_ns > GAP_FACTOR * med)
        gaps = {"threshold_s": GAP_FACTOR * med / 1e9, "count": int(big.size)}
        if big.size:
            k = big[np.argmax(d_ns[big])]
            gaps["largest_s"] = float(d_ns[k]) / 1e9
            gaps["largest_at_utc"] = _utc_iso(int(u[k]))
        out["gaps"] = gaps
    return out


def inspect(paths, gps_week: int | None = None, leap_seconds: int | None = None) -> dict:
    """Summarise the topics of a recording (one pass, no decoding).

    Parameters
    ----------
    paths : path-like or sequence of path-like
        ROS 1 .bag files or ROS 2 bag folders (split parts of one recording).
    gps_week, leap_seconds : int, optional
        For the GPS seconds of week; default: the week of the earliest stamp and the
        leap seconds of `pipeline.timebase`'s table at that instant.

    Returns
    -------
    dict
        ``{"bags": [str], "format": "ROS 1" | "ROS 2", "gps_week": int, "leap_seconds": int,
        "messages": int, "topics": {topic: {...}}}``; each topic has ``msgtype``,
        ``time_source`` (``"header.stamp"`` or ``"receive time"``) and the fields of the
        module docstring (only ``count`` when it has no messages).

    Raises
    ------
    pipeline.errors.InputError
        Missing or unreadable bag.
    """
    paths = as_paths(paths)
    with open_bags(paths) as reader:
        is2 = reader.is2
        ts = reader.typestore
        topics = {name: info.msgtype for name, info in reader.topics.items()}
        header = {c.id: _has_header(ts, c.msgtype) for c in reader.connections}
        per: dict[str, tuple[list, list]] = {t: ([], []) for t in topics}
        by_conn = {c.id: c.topic for c in reader.connections}
        src = {t: "header.stamp" for t in topics}
        for conn, recv, raw in read_messages(reader, reader.connections, small=True):
            t = by_conn[conn.id]
            if header[conn.id]:
                try:
                    s = raw_stamp_ns(raw, is2)
                except Exception:  # struct.error on a truncated message: fall back
                    s = int(recv)
                    src[t] = "receive time"
            else:
                s = int(recv)
                src[t] = "receive time"
            per[t][0].append(s)
            per[t][1].append(int(recv))
    all_first = [min(v[0]) for v in per.values() if v[0]]
    if leap_seconds is None:
        leap_seconds = leap_seconds_for(min(all_first)) if all_first else 18
    if gps_week is None:
        if all_first:
            gps_abs_s = min(all_first) // _NS + int(leap_seconds) - GPS_EPOCH_UNIX_S
            gps_week = int(gps_abs_s // SECONDS_PER_WEEK)
        else:
            gps_week = 0
    out_topics = {}
    for t in sorted(topics):
        st = np.array(per[t][0], np.int64)
        rv = np.array(per[t][1], np.int64)
        d = {"msgtype": topics[t], "time_source": src[t]}
        d.update(_topic_stats(st, rv, gps_week, leap_seconds))
        out_topics[t] = d
    storage = {}
    for p in paths:
        for f in [p] if p.is_file() else sorted(p.glob("*.mcap")):
            if f.suffix == ".mcap":
                try:
                    storage[str(f)] = mcap_storage(f)
                except Exception:  # noqa: BLE001 - reading above already reported a damaged file
                    pass
    return {
        "bags": [str(p) for p in paths],
        "format": "ROS 2" if is2 else "ROS 1",
        "mcap_storage": storage,
        "gps_week": int(gps_week),
        "leap_seconds": int(leap_seconds),
        "messages": int(sum(len(v[0]) for v in per.values())),
        "topics": out_topics,
    }


def format_inspection(info: dict) -> str:
    """Human-readable text of :func:`inspect`'s result, one block per topic."""
    lines = [
        f"recording: {', '.join(info['bags'])} ({info['format']}), "
        f"{info['messages']} messages, {len(info['topics'])} topics",
        f"GPS seconds of week {info['gps_week']}, leap seconds {info['leap_seconds']}",
    ]
    for f, m in info.get("mcap_storage", {}).items():
        comp = ", ".join(c or "none" for c in m["compression"]) or "none"
        notes = []
        if not m["chunks"]:
            notes.append("not chunked: no chunk checksums")
        elif m["without_crc"]:
            notes.append(f"{m['without_crc']} without CRC: damage there cannot be detected")
        if not m["message_index"]:
            notes.append("no message index records: read from the chunk records")
        lines.append(
            f"MCAP {f}: {m['chunks']} chunks (compression {comp})" + ("; " + "; ".join(notes) if notes else "")
        )
    for t, d in info["topics"].items():
        lines.append("")
        lines.append(f"{t}  [{d['msgtype']}]")
        if d["count"] == 0:
            lines.append("  no messages")
            continue
        rate = (
            f"{d['rate_hz']:.3f} Hz (median spacing {1e3 * d['median_dt_s']:.3f} ms = {d['median_rate_hz']:.3f} Hz)"
            if "rate_hz" in d
            else "n/a (one stamp)"
        )
        lines += [
            f"  messages    {d['count']}  (distinct stamps {d['unique']}, duplicates "
            f"{d['duplicates']}, out of order {d['out_of_order']}; time from {d['time_source']})",
            f"  rate        {rate}",
            f"  start       {d['start_utc']}  GPS {d['start_gps_s']:.6f} s of week",
            f"  end         {d['end_utc']}  GPS {d['end_gps_s']:.6f} s of week",
            f"  duration    {d['duration_s']:.6f} s",
        ]
        g = d.get("gaps")
        if g is not None:
            if g["count"]:
                lines.append(
                    f"  gaps        {g['count']} > {1e3 * g['threshold_s']:.3f} ms; largest "
                    f"{1e3 * g['largest_s']:.3f} ms at {g['largest_at_utc']}"
                )
            else:
                lines.append(f"  gaps        none > {1e3 * g['threshold_s']:.3f} ms")
        lag = d["receive_lag_max_s"]
        note = (
            "  (beyond the reader's margin: windowed reads can miss messages)" if lag * 1e9 > RECEIVE_MARGIN_NS else ""
        )
        lines.append(f"  receive lag max {lag:.6f} s{note}")
    return "\n".join(lines)
