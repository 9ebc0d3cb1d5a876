"""Step ``measure_frames``: every frame of one side whose stamp falls in one time chunk of the
plan: LED centres, correspondence, resection with the range (``work/<side>/chunk_<k>.h5``,
a :class:`pipeline.measure.FrameTable`)."""

from __future__ import annotations

import json
import logging
import time

import numpy as np

from pipeline.io.bags import REORDER_BUFFER, ReorderOverflow, iter_images
from pipeline.io.h5 import read_h5, write_h5
from pipeline.measure import FrameTable, check_image_size, measure_frames, nominal_from_arrays
from pipeline.resection import PoseStatus

log = logging.getLogger("pipeline")


def load_nominal(path):
    """The nominal pose of ``nominal.h5`` (step ``estimate_nominal``): ``(Rotation, t)`` or None."""
    d = read_h5(path)
    return nominal_from_arrays(d["/q_cam_tgt"], d["/t_cam_tgt"])


def measure_chunk(ctx, side: str, chunk: int, ranges: dict, nominal, reorder_buffer):
    """One pass over the chunk's images through the engine (:func:`pipeline.measure.measure_frames`).

    Returns ``(FrameTable, stats)``, stats those of :func:`pipeline.io.bags.iter_images`; raises
    ``ReorderOverflow`` when the images are stored too far out of stamp order for
    ``reorder_buffer``.
    """
    fl = ctx.flight
    cal = ctx.calibration[side]
    start_ns, stop_ns = ctx.chunks[chunk]
    topic = fl.topics[side].image
    stats = {}
    t_start = time.monotonic()

    def progress(n_done):
        log.info(
            "%s chunk %d: %d frames measured, %.1f frames/s",
            side,
            chunk,
            n_done,
            n_done / max(time.monotonic() - t_start, 1e-9),
        )

    frames = iter_images(ctx.read_bags, topic, start_ns, stop_ns, stats=stats, reorder_buffer=reorder_buffer)
    table = measure_frames(
        frames,
        cal,
        ranges,
        gps_week=fl.gps_week,
        leap_seconds=fl.leap_seconds,
        reset_ns=int(round(fl.processing.track_reset_s * 1e9)),
        range_max_gap_s=fl.processing.range_max_gap_s,
        nominal=nominal,
        progress=progress,
        check_size=lambda stamp_ns, image: check_image_size(fl.bags, topic, stamp_ns, image, cal, fl.calibration),
    )
    return table, stats


def run(ctx, inputs, outputs, wildcards) -> None:
    side, chunk = wildcards.side, int(wildcards.chunk)
    start_ns, stop_ns = ctx.chunks[chunk]
    ranges = read_h5(inputs.ranges)
    nominal = load_nominal(inputs.nominal)
    try:  # one pass over the bag; two if the images are stored too far out of stamp order
        table, stats = measure_chunk(ctx, side, chunk, ranges, nominal, REORDER_BUFFER)
    except ReorderOverflow as err:
        log.warning("%s chunk %d: %s; reading the chunk again in two passes", side, chunk, err)
        table, stats = measure_chunk(ctx, side, chunk, ranges, nominal, None)
    log.info("%s chunk %d [%d, %d) ns: %s", side, chunk, start_ns, stop_ns, json.dumps(stats, sort_keys=True))
    if stats.get("out_of_order") or stats.get("duplicates"):
        log.warning(
            "%s chunk %d: %d image messages out of stamp order (sorted), %d duplicates dropped",
            side,
            chunk,
            stats["out_of_order"],
            stats["duplicates"],
        )
    _log_status(side, table)
    write_h5(
        outputs.frames,
        {f"/{k}": (v, {}) for k, v in table.to_dict().items()},
        {"stats": json.dumps(stats, sort_keys=True)},
    )


def _log_status(side, table: FrameTable) -> None:
    for bit in PoseStatus:
        if bit == PoseStatus.OK:
            continue
        k = int(np.count_nonzero(table.status & int(bit)))
        if k:
            log.warning("%s: %d frames %s", side, k, bit.name)
    if len(table):
        log.info(
            "%s: %d frames, %d full searches, %d spots rejected",
            side,
            len(table),
            int(table.full_search.sum()),
            int(table.n_rejected.sum()),
        )
        n_sat = int(table.saturated.sum())
        if n_sat:  # handled: the centres stay unbiased (docs/leds.md, docs/faults.md)
            log.warning(
                "%s: %d LED spots saturated in %d frames (centred on the flat top; kept)",
                side,
                n_sat,
                int(table.saturated.any(axis=1).sum()),
            )
