"""Step ``measure_frames``: every frame of one side whose stamp falls in one time chunk of the
plan: LED centres, correspondence, resection with the range (``work/<side>/chunk_<k>.h5``,
a :class:`pipeline.measure.FrameTable`)."""

from __future__ import annotations

import json
import logging
import time

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.io.bags import REORDER_BUFFER, ReorderOverflow, iter_images
from pipeline.io.h5 import read_h5, write_h5
from pipeline.measure import FrameTable, check_image_size, measure_segment, range_at, solve_segments
from pipeline.resection import PoseStatus
from pipeline.timebase import unix_ns_to_gps_s

log = logging.getLogger("pipeline")


def load_nominal(path):
    """The nominal pose of ``nominal.h5`` (step ``estimate_nominal``): ``(Rotation, t)`` or None."""
    d = read_h5(path)
    if not np.all(np.isfinite(d["/q_cam_tgt"])):
        return None
    return Rotation.from_quat(d["/q_cam_tgt"]), d["/t_cam_tgt"]


def run(ctx, inputs, outputs, wildcards) -> None:
    side, chunk = wildcards.side, int(wildcards.chunk)
    fl = ctx.flight
    cal = ctx.calibration[side]
    start_ns, stop_ns = ctx.chunks[chunk]
    reset_ns = int(round(fl.processing.track_reset_s * 1e9))
    ranges = read_h5(inputs.ranges)
    nominal = load_nominal(inputs.nominal)
    topic = fl.topics[side].image
    stats = {}
    tables = []
    seg_frames, seg_key = [], None
    t_start = time.monotonic()
    n_done = 0

    def flush():
        nonlocal seg_frames, n_done
        if not seg_frames:
            return
        st = np.array([f[0] for f in seg_frames], np.int64)
        t = unix_ns_to_gps_s(st, fl.gps_week, fl.leap_seconds) + cal.camera_time_offset_s
        r, rs = range_at(ranges, t, cal.laser.sigma, fl.processing.range_max_gap_s)
        tables.append(measure_segment(seg_frames, t, r, rs, cal, nominal=nominal, solve=False))
        n_done += len(seg_frames)
        seg_frames = []

    def measure_all(reorder_buffer):
        nonlocal tables, seg_frames, seg_key, n_done
        stats.clear()
        tables, seg_frames, seg_key, n_done = [], [], None, 0
        for stamp_ns, image in iter_images(ctx.read_bags, topic, start_ns, stop_ns, stats=stats,
                                           reorder_buffer=reorder_buffer):
            check_image_size(fl.bags, topic, stamp_ns, image, cal, fl.calibration)
            key = stamp_ns // reset_ns
            if key != seg_key:
                flush()
                seg_key = key
                if n_done:
                    el = time.monotonic() - t_start
                    log.info("%s chunk %d: %d frames measured, %.1f frames/s", side, chunk, n_done, n_done / el)
            seg_frames.append((stamp_ns, image))
        flush()

    try:  # one pass over the bag; two if the images are stored too far out of stamp order
        measure_all(REORDER_BUFFER)
    except ReorderOverflow as err:
        log.warning("%s chunk %d: %s; reading the chunk again in two passes", side, chunk, err)
        measure_all(None)
    # every segment's frames solved in one call (the same poses as one call per segment)
    table = FrameTable.concat(solve_segments(tables, cal))
    log.info("%s chunk %d [%d, %d) ns: %s", side, chunk, start_ns, stop_ns, json.dumps(stats, sort_keys=True))
    if stats.get("out_of_order") or stats.get("duplicates"):
        log.warning("%s chunk %d: %d image messages out of stamp order (sorted), %d duplicates dropped",
                    side, chunk, stats["out_of_order"], stats["duplicates"])
    _log_status(side, table)
    write_h5(outputs.frames, {f"/{k}": (v, {}) for k, v in table.to_dict().items()},
             {"stats": json.dumps(stats, sort_keys=True)})


def _log_status(side, table: FrameTable) -> None:
    for bit in PoseStatus:
        if bit == PoseStatus.OK:
            continue
        k = int(np.count_nonzero(table.status & int(bit)))
        if k:
            log.warning("%s: %d frames %s", side, k, bit.name)
    if len(table):
        log.info("%s: %d frames, %d full searches, %d spots rejected", side, len(table),
                 int(table.full_search.sum()), int(table.n_rejected.sum()))
        n_sat = int(table.saturated.sum())
        if n_sat:  # handled: the centres stay unbiased (docs/leds.md, docs/faults.md)
            log.warning("%s: %d LED spots saturated in %d frames (centred on the flat top; kept)",
                        side, n_sat, int(table.saturated.any(axis=1).sum()))
