"""Step ``decode_ranges``: one side's laser readings in GPS time (``time_offset`` applied), with
validity and the outliers marked (``work/<side>/ranges.h5``). It runs in the ``estimate_nominal``
job, first (that rule's output ``ranges``)."""

from __future__ import annotations

import json
import logging

import numpy as np

from pipeline.io.bags import read_ranges
from pipeline.io.h5 import write_h5
from pipeline.measure import range_table

log = logging.getLogger("pipeline")


def side_ranges(ctx, side: str, bags, stats: dict | None = None):
    """One side's readings of ``bags`` (:func:`pipeline.io.bags.read_ranges`) and their table in
    GPS time with the laser's time offset and the spikes marked, before the readings are
    interpolated to the frame times (:func:`pipeline.measure.range_table`); the bench uses it too."""
    fl = ctx.flight
    rs = read_ranges(bags, fl.topics[side].range, stats=stats)
    table = range_table(
        rs.stamp_ns,
        rs.range_m,
        rs.valid,
        ctx.calibration[side],
        gps_week=fl.gps_week,
        leap_seconds=fl.leap_seconds,
        max_gap_s=fl.processing.range_max_gap_s,
    )
    return rs, table


def run(ctx, inputs, outputs, wildcards) -> dict:
    """Writes ``outputs.ranges`` and returns its datasets ``{name: array}`` (as ``read_h5`` gives
    them), for the rest of the job."""
    side = wildcards.side
    fl = ctx.flight
    stats = {}
    rs, table = side_ranges(ctx, side, ctx.read_bags, stats)
    log.info("%s %s: %s", side, fl.topics[side].range, json.dumps(stats, sort_keys=True))
    if stats.get("out_of_order") or stats.get("duplicates"):
        log.warning(
            "%s: %d range messages out of stamp order, %d duplicates dropped",
            side,
            stats["out_of_order"],
            stats["duplicates"],
        )
    if stats.get("invalid"):
        log.warning(
            "%s: %d range readings invalid (NaN, inf or outside [min_range, max_range])", side, stats["invalid"]
        )
    outlier = table["/outlier"]
    stats["outliers"] = int(outlier.sum())
    if stats["outliers"]:
        log.warning(
            "%s: %d range readings rejected as outliers (inconsistent with their neighbours, "
            "pipeline.measure.range_outliers) at stamps %s",
            side,
            stats["outliers"],
            rs.stamp_ns[outlier][:20].tolist(),
        )
    datasets = {k: np.asarray(table[k]) for k in ("/stamp_ns", "/t_gps_s", "/range_m", "/valid", "/outlier")}
    write_h5(outputs.ranges, {k: (v, {}) for k, v in datasets.items()}, {"stats": json.dumps(stats, sort_keys=True)})
    return datasets
