"""Step ``chain_frames``: the chunks of one side gathered in time order, checked (repeated
pictures, the laser against the images: :mod:`pipeline.consistency`) and chained to the body
frame (paper eqs 1-5, :func:`pipeline.chain.chain_to_body`): ``work/<side>/frames.h5``.

With ``processing.estimator: smoother`` (the default; the rule then has the inputs ``ranges``
and the output ``motion``) the same job goes on to the side's motion over the whole flight from
that compact per-frame information (LED centres, poses, status) and every laser reading
(``ranges.h5``), never the images: :func:`pipeline.smoother.write_motion` writes
``work/<side>/motion.h5`` (the motion model fitted to the flight and the smoothed knots the
products sample, docs/solver.md). It runs after the chunks are gathered, so chunked and
unchunked runs give the same bytes. A side whose motion model cannot be fitted (too few usable
frames) gets a ``motion.h5`` that says so, and its pulses are interpolated per frame (flag
``ANTk_PER_FRAME``)."""

from __future__ import annotations

import json
import logging
import time

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.chain import chain_to_body
from pipeline.consistency import (
    MAX_RANGE_DISAGREEMENT_SCALE,
    MAX_WINDOW_MEAN_Z2,
    RANGE_INCONSISTENT,
    REPEATED_FRAME,
    REPEATED_FRAME_TOL_SIGMA,
    WINDOW_S,
    check_range_agreement,
    range_disagreement_scale,
    range_disagreement_windows,
    range_z2,
    repeated_frames,
)
from pipeline.io.h5 import read_h5, write_h5
from pipeline.measure import FrameTable
from pipeline.resection import UNUSABLE
from pipeline.smoother import write_motion

log = logging.getLogger("pipeline")


def run(ctx, inputs, outputs, wildcards) -> None:
    side = wildcards.side
    cal = ctx.calibration[side]
    chain_frames(ctx.flight, side, cal, inputs.chunks, outputs.frames)
    motion = getattr(outputs, "motion", None)  # the rule has it with processing.estimator: smoother
    if motion is not None:  # after chain_frames returned: its arrays are freed (a long flight's
        # table of frames is ~0.9 kB a frame, and the smoother reads frames.h5 again)
        smooth_motion(cal, side, outputs.frames, inputs.ranges, motion)


def chain_frames(fl, side: str, cal, chunk_paths, frames_path) -> None:
    """The side's chunks gathered in time order, checked and chained: ``frames.h5``."""
    table = FrameTable.concat(FrameTable.from_dict({k[1:]: v for k, v in read_h5(p).items()}) for p in chunk_paths)
    order = np.argsort(table.t_gps_s, kind="stable")
    table = FrameTable(**{k: v[order] for k, v in table.to_dict().items()})
    ok = (table.status & int(UNUSABLE)) == 0
    ok &= _consistency(fl, side, cal, table, ok)
    R = Rotation.from_quat(np.where(ok[:, None], table.q_cam_tgt, [0, 0, 0, 1]))
    p, R_ba, cov = chain_to_body(
        cal.R_body_cam,
        cal.t_body_cam,
        R,
        np.nan_to_num(table.t_cam_tgt),
        cal.R_tgt_ant,
        cal.t_tgt_ant,
        np.nan_to_num(table.cov_cam_tgt),
    )
    q = R_ba.as_quat()
    p[~ok], q[~ok], cov[~ok] = np.nan, np.nan, np.nan
    ds = {f"/{k}": (v, {}) for k, v in table.to_dict().items()}
    ds.update({"/p_body_ant": (p, {}), "/q_body_ant": (q, {}), "/cov_body_ant": (cov, {}), "/ok": (ok, {})})
    log.info("%s: %d frames, %d with a pose", side, len(table), int(ok.sum()))
    write_h5(frames_path, ds)


def smooth_motion(cal, side: str, frames_path, ranges_path, motion_path) -> None:
    """The side's motion over the flight (``processing.estimator: smoother``) from the frames
    just written, as a reader of ``frames.h5`` sees them, and its laser readings."""
    t0 = time.monotonic()
    info = write_motion(motion_path, cal, read_h5(frames_path), read_h5(ranges_path), log_name=side)
    log.info("%s motion (%.1f s): %s", side, time.monotonic() - t0, json.dumps(info, sort_keys=True))


def _consistency(fl, side, cal, table: FrameTable, ok) -> np.ndarray:
    """The checks of :mod:`pipeline.consistency` on one side's frames (sets their status bits);
    returns which frames keep their pose. A whole flight of disagreement is an InputError."""
    rep = repeated_frames(table.uv_px, cal.centroid_sigma_px) & ok
    z2 = np.where(ok & ~rep, range_z2(table.chi2, table.dof, table.status), np.nan)
    scale, n = range_disagreement_scale(z2)
    bad, worst = range_disagreement_windows(table.t_gps_s, z2)
    bad &= ok & ~rep
    log.info(
        "%s consistency: %d repeated pictures; laser - image range over the flight: robust RMS "
        "%.3f sigma over %d frames (limit %g); largest mean z^2 over %g s windows %.3f (limit %g), "
        "%d frames in failed windows",
        side,
        int(rep.sum()),
        scale,
        n,
        MAX_RANGE_DISAGREEMENT_SCALE,
        WINDOW_S,
        worst,
        MAX_WINDOW_MEAN_Z2,
        int(bad.sum()),
    )
    check_range_agreement(
        side,
        z2,
        file=f"{fl.config_path}, {fl.calibration}",
        topics={f"topics.{side}.image": fl.topics[side].image, f"topics.{side}.range": fl.topics[side].range},
    )
    if rep.any():
        log.warning(
            "%s: %d frames are the previous picture again (LED centres equal to %g x centroid_sigma: "
            "a frozen camera or frame grabber), first at stamp %d; their pulses are flagged "
            "ANT%s_REPEATED_FRAMES",
            side,
            int(rep.sum()),
            REPEATED_FRAME_TOL_SIGMA,
            int(table.stamp_ns[rep][0]),
            side[-1],
        )
    if bad.any():
        log.warning(
            "%s: %d frames where the laser range disagrees with the images over %g s (mean z^2 > %g), "
            "first at stamp %d; their pulses are invalid, ANT%s_RANGE_INCONSISTENT",
            side,
            int(bad.sum()),
            WINDOW_S,
            MAX_WINDOW_MEAN_Z2,
            int(table.stamp_ns[bad][0]),
            side[-1],
        )
    table.status[rep] |= np.uint8(REPEATED_FRAME)
    table.status[bad] |= np.uint8(RANGE_INCONSISTENT)
    return ~(rep | bad)
