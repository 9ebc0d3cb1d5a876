"""What the ICD says about the messages of a recording (section 3): the message types of the
configured topics and the measurement time, ``header.stamp``. No I/O, no rosbags.

Shared by the readers (`pipeline.io.bags` and the modules under it), the input checks
(`pipeline.io.checks`) and the simulator's writer (`pipeline.sim.bagwriter`).
"""

from __future__ import annotations

import struct

__all__ = [
    "NS",
    "IMAGE_TYPE",
    "COMPRESSED_IMAGE_TYPE",
    "RANGE_TYPE",
    "TOPIC_TYPES",
    "BAG_KINDS",
    "stamp_ns",
    "raw_stamp_ns",
]

NS = 1_000_000_000
IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
RANGE_TYPE = "sensor_msgs/msg/Range"
#: Message types a configured topic may carry (ICD section 4), by kind of topic.
TOPIC_TYPES = {"image": (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE), "range": (RANGE_TYPE,)}
#: The recording formats read (and written by the simulator): ROS 1 ``.bag``, ROS 2 folders.
BAG_KINDS = ("ros1", "ros2-sqlite3", "ros2-mcap")


def stamp_ns(msg) -> int:
    """``header.stamp`` of a deserialized message, exact integer ns since the Unix epoch."""
    return int(msg.header.stamp.sec) * NS + int(msg.header.stamp.nanosec)


def raw_stamp_ns(raw, is2: bool) -> int:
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
    return sec * NS + nsec
