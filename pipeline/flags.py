"""Bits of ``/quality/flags`` (uint32) in the products. One table, documented in docs/faults.md.

A row is invalid (``/quality/valid`` false, every float NaN) when any *invalidating* bit is set.
The other bits are informational: the row is valid but was measured in degraded conditions.
"""

from __future__ import annotations

import enum


class Flag(enum.IntFlag):
    ANT1_NO_MEASUREMENT = 1 << 0  # no antenna-1 pose within the gap limit around this time
    ANT2_NO_MEASUREMENT = 1 << 1  # same for antenna 2
    POS_NO_DATA = 1 << 2  # outside the SBET span or inside an SBET gap
    OUTSIDE_MEASURED_SPAN = 1 << 3  # before the first / after the last measurement of any input
    ANT1_NO_TRAJECTORY = 1 << 4  # measured, but the antenna-1 orbit of trajectories.h5 cannot be interpolated here
    ANT2_NO_TRAJECTORY = 1 << 5  # same for antenna 2
    ANT1_RANGE_INCONSISTENT = 1 << 6  # antenna-1 laser and images disagree here (pipeline.consistency)
    ANT2_RANGE_INCONSISTENT = 1 << 7
    ANT1_RANGE_NOT_USED = 1 << 8  # nearest antenna-1 frame: range missing/invalid/outlier, image-only pose
    ANT2_RANGE_NOT_USED = 1 << 9
    ANT1_AMBIGUOUS = 1 << 10  # nearest antenna-1 frame: two P3P roots fit the data equally well
    ANT2_AMBIGUOUS = 1 << 11
    ANT1_FRAMES_DROPPED = 1 << 12  # an antenna-1 frame was missing or rejected next to this time
    ANT2_FRAMES_DROPPED = 1 << 13
    ANT1_SATURATED = 1 << 14  # a neighbouring antenna-1 frame had saturated LED spots
    ANT2_SATURATED = 1 << 15
    ANT1_REPEATED_FRAMES = 1 << 16  # an antenna-1 frame next to this time repeated the previous picture
    ANT2_REPEATED_FRAMES = 1 << 17
    ANT1_BRIDGED = 1 << 18  # no antenna-1 frame within max_gap_s: bridged by pipeline.smoother
    ANT2_BRIDGED = 1 << 19
    ANT1_PER_FRAME = 1 << 20  # antenna-1 smoother not fitted or not validated: per-frame interpolation
    ANT2_PER_FRAME = 1 << 21


INVALIDATING = (
    Flag.ANT1_NO_MEASUREMENT
    | Flag.ANT2_NO_MEASUREMENT
    | Flag.POS_NO_DATA
    | Flag.OUTSIDE_MEASURED_SPAN
    | Flag.ANT1_NO_TRAJECTORY
    | Flag.ANT2_NO_TRAJECTORY
    | Flag.ANT1_RANGE_INCONSISTENT
    | Flag.ANT2_RANGE_INCONSISTENT
)

DESCRIPTIONS = {
    Flag.ANT1_NO_MEASUREMENT: "invalid: no antenna-1 pose within processing.max_gap_s of this time (processing.estimator: per_frame); with the smoother: antenna 1's predicted share of the length or roll sigma, or of both sides' sigma, exceeds processing.max_length_sigma_m or max_roll_sigma_rad",
    Flag.ANT2_NO_MEASUREMENT: "invalid: no antenna-2 pose within processing.max_gap_s of this time (processing.estimator: per_frame); with the smoother: antenna 2's predicted share of the length or roll sigma, or of both sides' sigma, exceeds processing.max_length_sigma_m or max_roll_sigma_rad",
    Flag.POS_NO_DATA: "invalid: time outside the SBET span or in an SBET gap > processing.pos_max_gap_s",
    Flag.OUTSIDE_MEASURED_SPAN: "invalid: time outside the span measured by the cameras",
    Flag.ANT1_NO_TRAJECTORY: "invalid: measured, but the antenna-1 orbit of trajectories.h5 has no 4 finite rows around this time for its Hermite interpolation (within about one POS interval of the ends of the measured span or of a gap)",
    Flag.ANT2_NO_TRAJECTORY: "invalid: measured, but the antenna-2 orbit of trajectories.h5 has no 4 finite rows around this time for its Hermite interpolation (within about one POS interval of the ends of the measured span or of a gap)",
    Flag.ANT1_RANGE_INCONSISTENT: "invalid: an antenna-1 frame next to this time lies in a window where its laser range disagrees with the range its images predict (pipeline.consistency; the frame has no pose)",
    Flag.ANT2_RANGE_INCONSISTENT: "invalid: an antenna-2 frame next to this time lies in a window where its laser range disagrees with the range its images predict (pipeline.consistency; the frame has no pose)",
    Flag.ANT1_RANGE_NOT_USED: "info: a neighbouring antenna-1 frame was solved without its range (missing, invalid or outlier)",
    Flag.ANT2_RANGE_NOT_USED: "info: a neighbouring antenna-2 frame was solved without its range (missing, invalid or outlier)",
    Flag.ANT1_AMBIGUOUS: "info: a neighbouring antenna-1 frame had two P3P roots fitting equally well",
    Flag.ANT2_AMBIGUOUS: "info: a neighbouring antenna-2 frame had two P3P roots fitting equally well",
    Flag.ANT1_FRAMES_DROPPED: "info: an antenna-1 frame next to this time had no pose (LEDs occluded, too few spots)",
    Flag.ANT2_FRAMES_DROPPED: "info: an antenna-2 frame next to this time had no pose (LEDs occluded, too few spots)",
    Flag.ANT1_SATURATED: "info: a neighbouring antenna-1 frame had saturated LED spots (their centre sigma inflated, pipeline.measure.SATURATED_SIGMA_FACTOR)",
    Flag.ANT2_SATURATED: "info: a neighbouring antenna-2 frame had saturated LED spots (their centre sigma inflated, pipeline.measure.SATURATED_SIGMA_FACTOR)",
    Flag.ANT1_REPEATED_FRAMES: "info: an antenna-1 frame next to this time was the previous picture sent again (frozen camera or frame grabber; the frame has no pose); invalid as well when the gap exceeds processing.max_gap_s (bit 0)",
    Flag.ANT2_REPEATED_FRAMES: "info: an antenna-2 frame next to this time was the previous picture sent again (frozen camera or frame grabber; the frame has no pose); invalid as well when the gap exceeds processing.max_gap_s (bit 1)",
    Flag.ANT1_BRIDGED: "info: the antenna-1 frames around this time are more than processing.max_gap_s apart; the pose is the motion model's estimate across the gap (processing.estimator: smoother), valid only where the predicted length and roll sigmas are within processing.max_length_sigma_m and max_roll_sigma_rad (else bit 0)",
    Flag.ANT2_BRIDGED: "info: the antenna-2 frames around this time are more than processing.max_gap_s apart; the pose is the motion model's estimate across the gap (processing.estimator: smoother), valid only where the predicted length and roll sigmas are within processing.max_length_sigma_m and max_roll_sigma_rad (else bit 1)",
    Flag.ANT1_PER_FRAME: "info: antenna 1 is interpolated per frame as with processing.estimator: per_frame, although the smoother was asked for: no motion model could be fitted to its frames (too few usable frames), or the smoother is not validated for this flight (its model was fitted on less than the whole flight, or its outlier gates rejected more than 1 % of the measurements, or a noise scale left its range); the chain_frames log and the provenance's estimator say which",
    Flag.ANT2_PER_FRAME: "info: antenna 2 is interpolated per frame as with processing.estimator: per_frame, although the smoother was asked for: no motion model could be fitted to its frames (too few usable frames), or the smoother is not validated for this flight (its model was fitted on less than the whole flight, or its outlier gates rejected more than 1 % of the measurements, or a noise scale left its range); the chain_frames log and the provenance's estimator say which",
}


def flag_attributes() -> dict:
    """HDF5 attributes describing each bit: ``bit_<n>_<NAME> = description``."""
    out = {}
    for f, text in DESCRIPTIONS.items():
        out[f"bit_{f.bit_length() - 1:02d}_{f.name}"] = text
    out["invalidating_mask"] = int(INVALIDATING)
    return out
