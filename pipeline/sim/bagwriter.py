"""Writing ROS 1 and ROS 2 bags of camera images and laser ranges: the simulator's writer
(`pipeline.sim.flight`) and the tests'. The pipeline itself never writes a bag; reading is
`pipeline.io.bags` (the facade).

``kind`` is one of `pipeline.io.messages.BAG_KINDS`: ``"ros1"``, ``"ros2-sqlite3"`` or
``"ros2-mcap"``; `BagWriter.new_part` starts a new split part. rosbags' public writers only.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin, Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from pipeline.io.messages import BAG_KINDS, COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, NS, RANGE_TYPE

__all__ = ["BagWriter", "BAG_KINDS"]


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
        p = self._base if k == 0 else self._base.with_name(f"{self._base.stem}_{k}{self._base.suffix}")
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
        sec, nsec = divmod(int(stamp_ns), NS)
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

    def add_image(
        self,
        topic: str,
        stamp_ns: int,
        image: np.ndarray,
        encoding: str = "mono8",
        step_padding: int = 0,
        bigendian: bool = False,
        receive_ns: int | None = None,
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
            msg = T[COMPRESSED_IMAGE_TYPE](header=hdr, format=fmt, data=np.frombuffer(buf.tobytes(), np.uint8))
            self._write(topic, COMPRESSED_IMAGE_TYPE, msg, stamp_ns, receive_ns)
            return
        if encoding == "mono16":
            img = img.astype(">u2" if bigendian else "<u2")
        h, w = img.shape
        rowbytes = img.view(np.uint8).reshape(h, -1)
        if step_padding:
            pad = np.full((h, step_padding), 0xAB, np.uint8)  # junk that must be ignored
            rowbytes = np.hstack([rowbytes, pad])
        msg = T[IMAGE_TYPE](
            header=hdr,
            height=h,
            width=w,
            encoding=encoding,
            is_bigendian=int(bool(bigendian)),
            step=rowbytes.shape[1],
            data=np.ascontiguousarray(rowbytes).reshape(-1),
        )
        self._write(topic, IMAGE_TYPE, msg, stamp_ns, receive_ns)

    def add_range(
        self,
        topic: str,
        stamp_ns: int,
        range_m: float,
        min_range: float,
        max_range: float,
        receive_ns: int | None = None,
    ) -> None:
        """Add one ``sensor_msgs/msg/Range`` reading (stored as float32), m."""
        T = self._ts.types
        msg = T[RANGE_TYPE](
            header=self._header(stamp_ns),
            radiation_type=1,
            field_of_view=0.001,
            min_range=float(min_range),
            max_range=float(max_range),
            range=float(range_m),
        )
        self._write(topic, RANGE_TYPE, msg, stamp_ns, receive_ns)
