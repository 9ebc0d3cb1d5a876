"""Step ``smooth_motion`` (``processing.estimator: smoother``, the default): one side's motion over
the whole flight from its compact per-frame information (``frames.h5`` of ``chain_frames``: LED
centres, poses, status) and every laser reading (``ranges.h5``), never the images:
:func:`pipeline.smoother.write_motion` writes ``work/<side>/motion.h5`` (the motion model fitted
to the flight and the smoothed knots the products sample, docs/solver.md). It runs after the
chunks are gathered, so chunked and unchunked runs give the same bytes. A side whose motion model
cannot be fitted (too few usable frames) gets a ``motion.h5`` that says so, and its pulses are
interpolated per frame (flag ``ANTk_PER_FRAME``)."""

from __future__ import annotations

import json
import logging
import time

from pipeline.io.h5 import read_h5
from pipeline.smoother import write_motion

log = logging.getLogger("pipeline")


def run(ctx, inputs, outputs, wildcards) -> None:
    side = wildcards["side"]
    t0 = time.monotonic()
    info = write_motion(
        outputs.motion, ctx.calibration[side], read_h5(inputs.frames), read_h5(inputs.ranges), log_name=side
    )
    log.info("%s motion (%.1f s): %s", side, time.monotonic() - t0, json.dumps(info, sort_keys=True))
