"""Step ``check_inputs``: read the SBET and the pulse file completely, before any long job.

Every other job depends on this one, so a bad SBET or pulse file, or a time base the products
cannot be written in, stops the run before the frames are measured (docs/faults.md). The
coverage of the pulses by the SBET is logged by ``write_products``, which uses
``processing.pos_max_gap_s`` (a change to it must not rerun the measurement).
"""

from __future__ import annotations

import json
import logging

from pipeline.io.h5 import write_h5
from pipeline.io.pulses import read_pulses
from pipeline.io.sbet import read_sbet
from pipeline.products import check_time_base

log = logging.getLogger("pipeline")


def run(ctx, inputs, outputs, wildcards) -> None:
    fl = ctx.flight
    sbet = read_sbet(fl.sbet)
    t, _ = read_pulses(fl.pulses)
    t_pos = sbet.t_gps_s
    grid = check_time_base(fl, t_pos, t)  # nominal SBET interval, no leap second in the flight
    summary = {
        "sbet_records": len(sbet),
        "sbet_span_gps_s": [float(t_pos[0]), float(t_pos[-1])],
        "sbet_interval_s": grid.dt_s,
        "sbet_grid_rows": grid.n,
        "sbet_off_grid_s": grid.max_offset_s,
        "pulses": int(t.size),
        "pulse_span_gps_s": [float(t[0]), float(t[-1])],
    }
    log.info("inputs: %s", json.dumps(summary, sort_keys=True))
    write_h5(outputs.inputs, {}, {"summary": json.dumps(summary, sort_keys=True)})
