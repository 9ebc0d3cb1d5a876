"""Step ``estimate_nominal``: one side's laser readings first (step ``decode_ranges``,
``work/<side>/ranges.h5``; in this job, not one of its own, to spare a job start on the critical
path), then its rough mounting pose (``t_cam_tgt``, ``q_cam_tgt``) from frames spread over the
whole recording (``work/<side>/nominal.h5``): the prior of every track segment's first frame,
and the checks that the calibration fits this side (the beam meets the plate, the antenna is on
the wing of its side)."""

from __future__ import annotations

import json
import logging

import numpy as np

from pipeline.calibration import check_beam_geometry
from pipeline.consistency import check_wing_side
from pipeline.errors import InputError
from pipeline.io.bags import RECEIVE_MARGIN_NS, bag_span_ns, iter_images, open_bags
from pipeline.io.h5 import write_h5
from pipeline.leds import detect_spots
from pipeline.measure import check_image_size, frame_ranges, nominal_arrays, nominal_pose
from pipeline.workflow.steps import decode_ranges

log = logging.getLogger("pipeline")

#: Frames sampled across the flight for the nominal pose of each side.
NOMINAL_SAMPLES = 24
#: How far before its stamp an image may have been received and still be sampled, ns.
NOMINAL_LEAD_NS = 100_000_000


def run(ctx, inputs, outputs, wildcards) -> None:
    side = wildcards.side
    fl = ctx.flight
    cal = ctx.calibration[side]
    ranges = decode_ranges.run(ctx, inputs, outputs, wildcards)  # ranges.h5's datasets
    start, stop = bag_span_ns(ctx.read_bags)
    frames = []
    with open_bags(ctx.read_bags) as reader:
        for s in np.linspace(start, stop, NOMINAL_SAMPLES, endpoint=False).astype(np.int64):
            # the first image after s: read from just before s (not the full receive margin,
            # which would read 2 s of the recording per sample) and hold back only a few
            for frame in iter_images(
                ctx.read_bags,
                fl.topics[side].image,
                int(s),
                int(s) + 200_000_000,
                reorder_buffer=4,
                receive_margin_ns=(NOMINAL_LEAD_NS, RECEIVE_MARGIN_NS),
                reader=reader,
            ):
                frames.append(frame)
                break
    for stamp_ns, image in frames[:1]:  # the first job that reads images: fail early
        check_image_size(fl.bags, fl.topics[side].image, stamp_ns, image, cal, fl.calibration)
    _, r, rs = frame_ranges(
        np.array([f[0] for f in frames], np.int64),
        cal,
        ranges,
        gps_week=fl.gps_week,
        leap_seconds=fl.leap_seconds,
        max_gap_s=fl.processing.range_max_gap_s,
    )
    pose, info = nominal_pose(frames, r, rs, cal)
    if pose is not None:  # the beam must not graze the plate (needs the plate's orientation)
        check_beam_geometry(cal, pose[0], name=side, file=fl.calibration)
        # the antenna must be on the wing of its side (swapped calibration blocks: the other)
        p_body = cal.t_body_cam + cal.R_body_cam.apply(pose[1] + pose[0].apply(cal.t_tgt_ant))
        log.info("%s nominal antenna position in body: %s m", side, np.array2string(p_body, precision=4))
        check_wing_side(
            side,
            p_body,
            calibration_file=fl.calibration,
            topics={f"topics.{side}.image": fl.topics[side].image, f"topics.{side}.range": fl.topics[side].range},
        )
    else:
        n_usable = sum(1 for (_, image), ri in zip(frames, r) if np.isfinite(ri) and len(detect_spots(image)) >= 3)
        if n_usable >= min(3, len(frames)) and n_usable:
            # frames with the LEDs and a range, none consistent with the calibration: a wrong
            # calibration of this side, not a bad frame (LEDs off or no range only warn below)
            raise InputError(
                fl.calibration,
                f"{side}.lrf.direction",
                [float(v) for v in cal.laser.direction],
                f"no sampled frame matches the calibration: {n_usable} of {len(frames)} frames "
                "have 3 or more spots and a valid range, none is consistent with the LED "
                "layout, the camera and the laser beam / reflector plate (e.g. a beam nearly "
                "parallel to the plate, or pointing off the target)",
                f"check {side}.lrf.origin, {side}.lrf.direction, {side}.target.leds, "
                f"{side}.target.reflector and the camera model {side}.camera (fx, fy, "
                "cx, cy, distortion)",
            )
    log.info("%s nominal pose: %s", side, json.dumps(info, sort_keys=True))
    if not np.isfinite(r).any():
        log.warning(
            "%s: no valid laser range near any sampled frame (%s): %s; its frames are solved "
            "from the images alone (RANGE_MISSING, pulses flagged %s_RANGE_NOT_USED)",
            side,
            fl.topics[side].range,
            "LEDs identified by the plate facing the beam"
            if pose is not None
            else "the LEDs could not be identified from the images alone",
            "ANT" + side[-1],
        )
    q, tt = nominal_arrays(pose)
    if pose is None:
        log.warning(
            "%s: no nominal pose (no frame with 3 LEDs and a range matched); segment starts will be matched without it",
            side,
        )
    else:
        log.info(
            "%s nominal t_cam_tgt = %s m, rotation %.4f rad from identity",
            side,
            np.array2string(tt, precision=4),
            pose[0].magnitude(),
        )
    write_h5(
        outputs.nominal, {"/q_cam_tgt": (q, {}), "/t_cam_tgt": (tt, {})}, {"info": json.dumps(info, sort_keys=True)}
    )
