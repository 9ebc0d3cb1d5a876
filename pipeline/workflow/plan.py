"""The processing plan of one flight: validated config, time chunks, input files.

Chunks partition the camera stamps into half-open windows ``[start_ns, stop_ns)`` on a grid of
``processing.chunk_seconds`` anchored at the Unix epoch, so the same frame always falls in the
same chunk whatever the flight. Within a chunk the tracker restarts at every multiple of
``processing.track_reset_s`` (chunk_seconds must be a multiple of it), so a frame's result does
not depend on where the chunks begin: a chunked run equals the unchunked run bit for bit.
"""

from __future__ import annotations

import hashlib
import os
from dataclasses import dataclass
from pathlib import Path

from pipeline.errors import InputError
from pipeline.io.config import flight_from_dict, load_calibration

NS = 1_000_000_000
#: Margin around the bags' receive-time span when planning chunks (receive time lags stamps).
SPAN_MARGIN_NS = 2 * NS


@dataclass(frozen=True)
class Plan:
    flight: object            # FlightConfig
    chunks: tuple             # ((start_ns, stop_ns), ...)
    input_files: dict         # {"bags": [...files...], "sbet": path, ...} for Snakemake inputs

    def as_params(self) -> dict:
        """Plain data for Snakemake ``params`` (picklable, stable).

        ``code`` is the hash of the package's source: Snakemake tracks a rule's script but not
        the modules it imports, and a changed parameter makes it rerun the rule, so products are
        never left from older code.
        """
        return {"config_path": str(self.flight.config_path), "config": self.flight.raw,
                "chunks": [list(c) for c in self.chunks], "code": code_hash()}


def code_hash() -> str:
    """SHA-256 of every Python source file and schema of the package, in path order."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for p in sorted(root.rglob("*")):
        if p.suffix in (".py", ".json") and "__pycache__" not in p.parts:
            h.update(str(p.relative_to(root)).encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def bag_files(bags) -> list[str]:
    """Every file of the bags (a ROS 2 bag is a folder), sorted, for inputs and provenance."""
    out = []
    for b in bags:
        b = Path(b)
        if b.is_dir():
            out += sorted(str(p) for p in b.rglob("*") if p.is_file())
        else:
            out.append(str(b))
    return out


def bag_span_ns(bags) -> tuple[int, int]:
    """Receive-time span of all messages in the bags, ns (bag metadata only, no messages read)."""
    from rosbags.highlevel import AnyReader

    try:
        with AnyReader([Path(b) for b in bags]) as reader:
            return int(reader.start_time), int(reader.end_time)
    except Exception as err:  # rosbags raises its own error types for unreadable bags
        raise InputError(", ".join(str(b) for b in bags), "bags", [str(b) for b in bags],
                         f"cannot open the recording: {type(err).__name__}: {err}",
                         "check that every part of the recording is present and readable; a truncated "
                         "or damaged bag must be copied again or reindexed (rosbag reindex / "
                         "ros2 bag reindex)") from None


def frame_span_ns(flight, receive_span_ns) -> tuple[int, int]:
    """Span of header stamps the chunks must cover: the image stamps' own span where it can
    be read cheaply (indexed MCAP: the first and last seconds' stamps), otherwise the receive
    span widened by SPAN_MARGIN_NS on both sides (then chunks at the ends may hold no frame)."""
    from pipeline.io.bags import image_stamp_span_ns

    topics = [flight.topics[s].image for s in sorted(flight.topics)]
    try:
        span = image_stamp_span_ns(flight.bags, topics, receive_span_ns)
    except Exception:  # a damaged recording: the job that reads it reports where, with the stamp
        span = None
    if span is None:
        return receive_span_ns[0] - SPAN_MARGIN_NS, receive_span_ns[1] + SPAN_MARGIN_NS
    return span


def check_output_dir(flight, config_path) -> None:
    """``output_dir`` must be (or be creatable as) a writable directory, checked before any job.

    Checks the nearest existing ancestor with ``os.access`` (no side effect: nothing is
    created at parse time). Root passes permission bits but not a read-only file system.
    A full disk is only found when a job writes; see docs/faults.md.
    """
    out = Path(flight.output_dir)
    value = flight.raw.get("output_dir", str(out))
    p = out
    while not p.exists() and p != p.parent:
        p = p.parent
    if not p.is_dir():
        raise InputError(config_path, "output_dir", value, f"{p} exists and is not a directory",
                         "choose another output_dir")
    if not os.access(p, os.W_OK | os.X_OK):
        what = "is not writable" if p == out else f"cannot be created: {p} is not writable"
        raise InputError(config_path, "output_dir", value, f"{out} {what}",
                         "choose a writable output_dir or fix its permissions / mount")


#: Message types a configured topic may carry (ICD section 4).
TOPIC_TYPES = {"image": ("sensor_msgs/msg/Image", "sensor_msgs/msg/CompressedImage"),
               "range": ("sensor_msgs/msg/Range",)}


def topic_problems(topics) -> list[tuple[str, object, str, str]]:
    """The four topics of a flight config must be distinct: one camera and one laser per side.

    ``topics``: ``{side: {"image": ..., "range": ...}}`` (or ``SideTopics``). A topic given twice
    (``ant2``'s topics copied from ``ant1``, an image topic as both sides' image) would measure
    one antenna twice and call it both. Returns ``(keys, value, problem, fix)`` per repeated
    topic; used at parse time (:func:`check_topics`) and by ``insar-baseline validate``/``run``.
    """
    seen: dict = {}
    for side in sorted(topics or {}):
        t = topics[side]
        for kind in ("image", "range"):
            v = t.get(kind) if isinstance(t, dict) else getattr(t, kind, None)
            if isinstance(v, str):
                seen.setdefault(v, []).append(f"topics.{side}.{kind}")
    out = []
    for v, keys in seen.items():
        if len(keys) > 1:
            out.append((", ".join(keys), v,
                        f"the same topic for {len(keys)} sensors: every side needs its own camera and laser "
                        "topic (ICD section 4; antenna 1 is on the left wing, camera 1 looks along it)",
                        "give each of topics.ant1.image, topics.ant1.range, topics.ant2.image, "
                        "topics.ant2.range its own topic (insar-baseline inspect lists them)"))
    return out


def check_topics(flight, config_path) -> None:
    """Every topic of the flight config is distinct and in the recording, with messages of an
    ICD type.

    Bag metadata only (no message is read), so it runs at parse time, before any job.
    """
    from pipeline.io.bags import list_topics

    topics = list_topics(flight.bags)
    avail = ", ".join(f"{t} [{m}, {n}]" for t, (m, n) in sorted(topics.items())) or "none"
    for side in sorted(flight.topics):
        for kind in ("image", "range"):
            topic = getattr(flight.topics[side], kind)
            key = f"topics.{side}.{kind}"
            if topic not in topics:
                raise InputError(config_path, key, topic, f"topic not in the recording; available: {avail}",
                                 "check the topics in the flight config")
            msgtype, count = topics[topic]
            if msgtype not in TOPIC_TYPES[kind]:
                raise InputError(config_path, key, topic, f"wrong message type {msgtype}, expected "
                                 f"{' or '.join(TOPIC_TYPES[kind])}", "check the topics in the flight config")
            if count == 0:
                raise InputError(config_path, key, topic, f"topic has no messages; available: {avail}",
                                 "check the topics in the flight config and that the recorder ran")
    # each in the recording with its type (the more specific message above comes first), and
    # all four distinct
    for keys, value, problem, fix in topic_problems(flight.topics):
        raise InputError(config_path, keys, value, problem, fix)


def chunk_grid(start_ns: int, stop_ns: int, chunk_ns: int) -> tuple:
    """Grid-aligned chunks covering ``[start_ns, stop_ns]``."""
    k0 = start_ns // chunk_ns
    k1 = stop_ns // chunk_ns
    return tuple((k * chunk_ns, (k + 1) * chunk_ns) for k in range(k0, k1 + 1))


def make_plan(config: dict, config_path) -> Plan:
    """Validate the flight config (and its calibration) and plan the chunks."""
    config_path = Path(config_path)
    flight = flight_from_dict(config, file=config_path, base_dir=config_path.parent)
    load_calibration(flight.calibration)  # fail now, before any job starts
    check_output_dir(flight, config_path)
    p = flight.processing
    chunk_ns = int(round(p.chunk_seconds * NS))
    reset_ns = int(round(p.track_reset_s * NS))
    if chunk_ns % reset_ns:
        raise InputError(config_path, "processing.chunk_seconds", p.chunk_seconds,
                         f"must be a multiple of processing.track_reset_s = {p.track_reset_s}")
    start, stop = bag_span_ns(flight.bags)
    check_topics(flight, config_path)
    chunks = chunk_grid(*frame_span_ns(flight, (start, stop)), chunk_ns)
    files = {"bags": bag_files(flight.bags), "sbet": str(flight.sbet), "pulses": str(flight.pulses),
             "calibration": str(flight.calibration), "config": str(config_path)}
    return Plan(flight, chunks, files)


def from_params(params: dict) -> Plan:
    """Rebuild the plan inside a job from :meth:`Plan.as_params` (no bag access)."""
    path = Path(params["config_path"])
    flight = flight_from_dict(params["config"], file=path, base_dir=path.parent)
    files = {"bags": bag_files(flight.bags), "sbet": str(flight.sbet), "pulses": str(flight.pulses),
             "calibration": str(flight.calibration), "config": str(path)}
    return Plan(flight, tuple(tuple(c) for c in params["chunks"]), files)
