"""Step ``decode_ranges``: one side's laser readings in GPS time (``time_offset`` applied), with
validity and the outliers marked (``work/<side>/ranges.h5``)."""

from __future__ import annotations

import json
import logging

from pipeline.io.bags import read_ranges
from pipeline.io.h5 import write_h5
from pipeline.measure import range_outliers
from pipeline.timebase import unix_ns_to_gps_s

log = logging.getLogger("pipeline")


def run(ctx, inputs, outputs, wildcards) -> None:
    side = wildcards.side
    fl = ctx.flight
    cal = ctx.calibration[side]
    stats = {}
    rs = read_ranges(ctx.read_bags, fl.topics[side].range, stats=stats)
    t = unix_ns_to_gps_s(rs.stamp_ns, fl.gps_week, fl.leap_seconds) + cal.laser_time_offset_s
    log.info("%s %s: %s", side, fl.topics[side].range, json.dumps(stats, sort_keys=True))
    if stats.get("out_of_order") or stats.get("duplicates"):
        log.warning("%s: %d range messages out of stamp order, %d duplicates dropped",
                    side, stats["out_of_order"], stats["duplicates"])
    if stats.get("invalid"):
        log.warning("%s: %d range readings invalid (NaN, inf or outside [min_range, max_range])",
                    side, stats["invalid"])
    # spikes are rejected here, before the readings are interpolated to the frame times
    outlier = range_outliers(t, rs.range_m, rs.valid, cal.laser.sigma, fl.processing.range_max_gap_s)
    stats["outliers"] = int(outlier.sum())
    if stats["outliers"]:
        log.warning("%s: %d range readings rejected as outliers (inconsistent with their neighbours, "
                    "pipeline.measure.range_outliers) at stamps %s", side, stats["outliers"],
                    rs.stamp_ns[outlier][:20].tolist())
    write_h5(outputs.ranges, {"/stamp_ns": (rs.stamp_ns, {}), "/t_gps_s": (t, {}), "/range_m": (rs.range_m, {}),
                              "/valid": (rs.valid, {}), "/outlier": (outlier, {})},
             {"stats": json.dumps(stats, sort_keys=True)})
