"""The processing plan of one flight: validated config, time chunks, input files.

Chunks partition the camera stamps into half-open windows ``[start_ns, stop_ns)`` on a grid of
``processing.chunk_seconds`` anchored at the Unix epoch, so the same frame always falls in the
same chunk whatever the flight. Within a chunk the tracker restarts at every multiple of
``processing.track_reset_s`` (chunk_seconds must be a multiple of it), so a frame's result does
not depend on where the chunks begin: a chunked run equals the unchunked run bit for bit.
"""

from __future__ import annotations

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
        """Plain data for Snakemake ``params`` (picklable, stable)."""
        return {"config_path": str(self.flight.config_path), "config": self.flight.raw,
                "chunks": [list(c) for c in self.chunks]}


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
        raise InputError(", ".join(str(b) for b in bags), "bags", "", f"cannot open the recording: {err}",
                         "check that every part of the recording is present and readable") from err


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
    p = flight.processing
    chunk_ns = int(round(p.chunk_seconds * NS))
    reset_ns = int(round(p.track_reset_s * NS))
    if chunk_ns % reset_ns:
        raise InputError(config_path, "processing.chunk_seconds", p.chunk_seconds,
                         f"must be a multiple of processing.track_reset_s = {p.track_reset_s}")
    start, stop = bag_span_ns(flight.bags)
    chunks = chunk_grid(start - SPAN_MARGIN_NS, stop + SPAN_MARGIN_NS, chunk_ns)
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
