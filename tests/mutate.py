"""Helpers of the fault tests: copies of a simulated flight with one input made bad.

A flight's bag is loaded once into plain records (decoded images and ranges, with their
stamps and receive times, in storage order); a fault edits a copy of the records and writes
a new bag with :class:`pipeline.sim.bagwriter.BagWriter`. Unchanged inputs are not copied: the
variant's flight config names them by absolute path.
"""

from __future__ import annotations

import copy
import shutil
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from pipeline.io.images import decode_image
from pipeline.sim.bagwriter import BagWriter
from pipeline.io.sbet import RECORD_BYTES


@dataclass
class Record:
    """One bag message: ``kind`` "image" (``data`` a 2-D array) or "range" (``data`` metres)."""

    topic: str
    kind: str
    stamp_ns: int
    receive_ns: int
    data: object
    min_range: float = 0.0
    max_range: float = 0.0
    encoding: str = "mono8"
    extra: dict = field(default_factory=dict)


def load_records(bag_paths) -> list[Record]:
    """Every image and range message of a recording, in storage order."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    paths = [Path(p) for p in bag_paths]
    store = get_typestore(Stores.ROS1_NOETIC if paths[0].suffix == ".bag" else Stores.ROS2_HUMBLE)
    out = []
    with AnyReader(paths, default_typestore=store) as reader:
        for conn, t, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            stamp = int(msg.header.stamp.sec) * 10**9 + int(msg.header.stamp.nanosec)
            if conn.msgtype.endswith("/Range"):
                out.append(
                    Record(
                        conn.topic, "range", stamp, int(t), float(msg.range), float(msg.min_range), float(msg.max_range)
                    )
                )
            else:
                out.append(Record(conn.topic, "image", stamp, int(t), decode_image(msg, conn.msgtype)))
    return out


def write_records(records, path, kind="ros2-sqlite3") -> list[Path]:
    """Write records to a new bag (storage order = list order); returns the bag paths."""
    path = Path(path)
    if path.exists():
        shutil.rmtree(path) if path.is_dir() else path.unlink()
    with BagWriter(path, kind) as w:
        for r in records:
            if r.kind == "range":
                w.add_range(r.topic, r.stamp_ns, r.data, r.min_range, r.max_range, receive_ns=r.receive_ns)
            else:
                w.add_image(r.topic, r.stamp_ns, r.data, encoding=r.encoding, receive_ns=r.receive_ns, **r.extra)
    return list(w.paths)


def copy_records(records) -> list[Record]:
    """Copies whose images can be edited in place."""
    return [replace(r, data=r.data.copy() if r.kind == "image" else r.data) for r in records]


def read_sbet_records(path) -> np.ndarray:
    return np.fromfile(path, dtype="<f8").reshape(-1, RECORD_BYTES // 8)


def write_sbet_records(rec: np.ndarray, path) -> None:
    np.ascontiguousarray(rec, dtype="<f8").tofile(path)


class Flight:
    """A simulated flight (``sim`` as written by :func:`pipeline.sim.flight.simulate`)."""

    def __init__(self, sim):
        self.sim = Path(sim)
        self.config = yaml.safe_load((self.sim / "flight.yaml").read_text())
        self.raw = self.sim / "raw"

    def abs(self, key):
        return str((self.sim / self.config[key]).resolve())

    def variant(
        self, dst, output_dir, *, bags=None, sbet=None, pulses=None, calibration=None, config=None, processing=None
    ) -> Path:
        """A flight config in ``dst`` naming the original inputs except those given.

        bags : list of paths (already written); sbet, pulses : a path, or the content (bytes);
        calibration : a mapping (written as YAML) or a path; config : function editing the
        config mapping in place (last); processing : processing knobs.
        """
        dst = Path(dst)
        dst.mkdir(parents=True, exist_ok=True)
        d = copy.deepcopy(self.config)
        d["bags"] = (
            [str(Path(b).resolve()) for b in bags]
            if bags is not None
            else [str((self.sim / b).resolve()) for b in self.config["bags"]]
        )
        for key, val, name in (("sbet", sbet, "sbet.out"), ("pulses", pulses, "pulses.csv")):
            if val is None:
                d[key] = self.abs(key)
            elif isinstance(val, bytes):
                (dst / name).write_bytes(val)
                d[key] = name
            else:
                d[key] = str(Path(val).resolve())
        if calibration is None:
            d["calibration"] = self.abs("calibration")
        elif isinstance(calibration, dict):
            (dst / "calibration.yaml").write_text(yaml.safe_dump(calibration, sort_keys=False))
            d["calibration"] = "calibration.yaml"
        else:
            d["calibration"] = str(Path(calibration).resolve())
        d["output_dir"] = str(output_dir)
        if processing:
            d["processing"] = dict(d.get("processing", {}), **processing)
        if config is not None:
            config(d)
        path = dst / "flight.yaml"
        path.write_text(yaml.safe_dump(d, sort_keys=False))
        return path

    def calibration(self) -> dict:
        return yaml.safe_load((self.sim / self.config["calibration"]).read_text())
