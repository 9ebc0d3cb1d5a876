"""One check per input rule of a recording, shared by the plan (Snakefile parse time),
``insar-baseline validate`` and the readers, and the one form of the error for a recording
that cannot be opened or read (issue 10, items 6 and 8).

===========================================  =================================================
rule                                         check
===========================================  =================================================
a configured topic is in the recording, of   `topic_problem` (the problem and its fix, for
its ICD message type, with messages          ``validate``, which lists every problem) and
                                             `check_topic` (raises: readers, plan)
the four configured topics are distinct      `topic_problems`
every topic of a flight, at parse time       `check_topics` (the plan)
an image has the calibrated size             `pipeline.io.images.check_image_size`
a recording that cannot be opened or read    `recording_error` (the InputError naming the
                                             parts, the field, the value and the reader's
                                             error, with `DAMAGED_FIX`)
===========================================  =================================================

Each raises (or returns) `pipeline.errors.InputError`: the file, the field, the value, the
problem and the fix. The message types are those of `pipeline.io.messages.TOPIC_TYPES`.
"""

from __future__ import annotations

from pathlib import Path

from pipeline.errors import InputError
from pipeline.io.messages import TOPIC_TYPES

__all__ = [
    "DAMAGED_FIX",
    "TOPIC_TYPES",
    "recording_label",
    "recording_error",
    "format_topics",
    "topic_problem",
    "check_topic",
    "topic_problems",
    "check_topics",
]

#: The fix named when a recording cannot be opened or read to the end.
DAMAGED_FIX = (
    "the recording is truncated or damaged: copy it again from the recorder, or "
    "repair its index (ROS 1: rosbag reindex; ROS 2: ros2 bag reindex)"
)
_TOPIC_FIX = "check the topics in the flight config"


def recording_label(paths) -> str:
    """The parts of a recording as named in errors: ``"a.bag, b.bag"``."""
    if isinstance(paths, (str, Path)):
        paths = [paths]
    return ", ".join(str(p) for p in paths)


def recording_error(paths, field, value, err: BaseException, action: str = "read") -> InputError:
    """The InputError for a recording that could not be opened (``action="open"``) or read:
    any rosbags, sqlite3, MCAP, CDR or zero-copy reader error (truncated file, corrupt chunk or
    record, damaged index). ``field`` and ``value`` say where: ``"bags"`` and the parts, or
    ``"topic <name>"`` and the last stamp read."""
    return InputError(
        recording_label(paths),
        field,
        value,
        f"cannot {action} the recording: {type(err).__name__}: {err}",
        fix=DAMAGED_FIX,
    )


def format_topics(available: dict) -> str:
    """``"topic [msgtype, count], ..."`` of `pipeline.io.bags.list_topics`, or ``"none"``."""
    return ", ".join(f"{t} [{m}, {n}]" for t, (m, n) in sorted(available.items())) or "none"


def topic_problem(available: dict, topic: str, kind: str) -> tuple[str, str] | None:
    """``(problem, fix)`` when ``topic`` cannot be read as the ``kind`` topic, else None.

    ``available``: ``{topic: (msgtype, message count)}`` of the recording
    (`pipeline.io.bags.list_topics`; msgtype None where it differs between parts); ``kind``:
    ``"image"`` or ``"range"``. The rules, in this order: the topic is in the recording, its
    message type is one of ``TOPIC_TYPES[kind]``, it has messages.
    """
    allowed = TOPIC_TYPES[kind]
    if topic not in available:
        return f"topic not in the recording; available: {format_topics(available)}", _TOPIC_FIX
    msgtype, count = available[topic]
    if msgtype is None:
        return (
            f"the message type differs between the parts of the recording, expected {' or '.join(allowed)}",
            _TOPIC_FIX,
        )
    if msgtype not in allowed:
        return f"wrong message type {msgtype}, expected {' or '.join(allowed)}", _TOPIC_FIX
    if int(count) == 0:
        return (
            f"topic has no messages; available: {format_topics(available)}",
            "check the topics in the flight config and that the recorder ran",
        )
    return None


def check_topic(available: dict, topic: str, kind: str, file, field) -> None:
    """`topic_problem` as an InputError naming ``file``, ``field`` and the topic."""
    problem = topic_problem(available, topic, kind)
    if problem is not None:
        raise InputError(file, field, topic, *problem)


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
            out.append(
                (
                    ", ".join(keys),
                    v,
                    f"the same topic for {len(keys)} sensors: every side needs its own camera and laser "
                    "topic (ICD section 4; antenna 1 is on the left wing, camera 1 looks along it)",
                    "give each of topics.ant1.image, topics.ant1.range, topics.ant2.image, "
                    "topics.ant2.range its own topic (insar-baseline inspect lists them)",
                )
            )
    return out


def check_topics(flight, config_path) -> None:
    """Every topic of the flight config is distinct and in the recording, with messages of an
    ICD type (`check_topic` per topic, then `topic_problems`).

    Bag metadata only (no message is read), so it runs at parse time, before any job.
    """
    from pipeline.io.bags import list_topics  # the facade imports this module

    available = list_topics(flight.bags)
    for side in sorted(flight.topics):
        for kind in ("image", "range"):
            check_topic(available, getattr(flight.topics[side], kind), kind, config_path, f"topics.{side}.{kind}")
    # each in the recording with its type (the more specific message above comes first), and
    # all four distinct
    for keys, value, problem, fix in topic_problems(flight.topics):
        raise InputError(config_path, keys, value, problem, fix)
