"""Consistency checks of one side's measurements (issue 13): is this side's antenna on its wing,
do its laser and its images agree, and does its camera deliver new pictures?

Each check is a pure function on arrays; the stages call them (``docs/processing.md``):

* :func:`check_wing_side` (``estimate_nominal``): the nominal antenna position, chained to
  ``body``, must lie on the wing the ICD gives the side (antenna 1 left: ``y < 0``; antenna 2
  right: ``y > 0``). Swapped calibration blocks put an antenna on the wrong wing.
* :func:`range_z2`, :func:`range_disagreement_scale`, :func:`check_range_agreement`
  (``chain_frames``): per frame, the squared normalised difference between the laser range and
  the range the image alone predicts (the joint solve's chi2, 1 degree of freedom). Over the whole
  flight its robust scale must be about 1: a side whose laser and images disagree throughout is
  a misconfiguration (image or range topic of the other side, wrong laser calibration, sigmas
  far too small) and an error.
* :func:`range_disagreement_windows` (``chain_frames``): the same statistic over sliding windows
  of :data:`WINDOW_S`; frames in a window where image and laser disagree (a frozen or stale
  picture with a live laser, a laser off its plate) lose their pose and the pulses next to them
  are invalid (``ANTk_RANGE_INCONSISTENT``).
* :func:`repeated_frames` (``chain_frames``): a frame whose LED centres equal the previous
  frame's to far below their noise is the same picture sent again (a frozen frame grabber); it
  loses its pose (``ANTk_REPEATED_FRAMES``).
"""

from __future__ import annotations

import numpy as np

from pipeline.errors import InputError

#: Median of the chi-square distribution with 1 degree of freedom.
CHI2_1_MEDIAN = 0.454936
#: The laser and the images of a side disagree over the flight when the robust RMS of their
#: normalised difference, sqrt(median(z^2) / CHI2_1_MEDIAN), exceeds this (1 for a consistent
#: side; the small simulated flight: 0.99 and 0.81; the other side's image or range topic: 2.5).
MAX_RANGE_DISAGREEMENT_SCALE = 1.8
#: ... judged on at least this many frames with a range (fewer: not judged).
MIN_FRAMES_FOR_FLIGHT_CHECK = 20
#: Sliding window of the local test, s, and the fewest frames with a range it needs.
WINDOW_S = 0.25
MIN_WINDOW_FRAMES = 10
#: A window fails when the mean of z^2 over its frames exceeds this. For independent frames the
#: mean of n = 25 chi2(1) values exceeds 4 with probability ~1e-10 (chi2(25) > 100); the small
#: flight's largest window mean is 1.16.
MAX_WINDOW_MEAN_Z2 = 4.0
#: z^2 given to a frame whose range the solver rejected (RANGE_OUTLIER, joint chi2 above the
#: 4-sigma gate): the gate, a lower bound of its real value.
RANGE_OUTLIER_Z2 = 16.0
#: Two consecutive frames are the same picture when every LED centre coordinate differs by less
#: than this fraction of the calibration's centroid_sigma (0.25 x 0.03 px = 0.0075 px in the
#: small flight, whose good frames differ by 0.034 px at least; one picture measured twice
#: differs by 0.006 px at most: the centroid iteration starts from other windows).
REPEATED_FRAME_TOL_SIGMA = 0.25

# frame status bits set by chain_frames (above the solver's pipeline.resection.PoseStatus bits)
REPEATED_FRAME = 64
RANGE_INCONSISTENT = 128


def side_number(side: str) -> int:
    return int(side[-1])


def check_wing_side(side: str, p_body_ant, *, calibration_file, topics) -> None:
    """InputError when a side's antenna lies on the other wing (ICD section 1 and 4).

    ``p_body_ant`` (3,) m: the antenna origin in ``body`` from the nominal pose and the
    calibration. ICD: antenna 1 on the left wing (body y < 0), antenna 2 on the right (y > 0);
    camera 1 looks along the left wing.
    """
    y = float(np.asarray(p_body_ant, float)[1])
    k = side_number(side)
    want_left = k == 1
    if (y < 0) == want_left and y != 0:
        return
    wing, other = ("left", "right") if want_left else ("right", "left")
    other_side = "ant2" if k == 1 else "ant1"
    raise InputError(
        calibration_file,
        f"{side}.camera.T_body_cam",
        {"measured antenna body position": [round(float(v), 4) for v in p_body_ant], "topics": dict(topics)},
        f"antenna {k} measured on the {other} wing (body y = {y:+.3f} m), but the ICD puts antenna {k} "
        f"on the {wing} wing (body frame FRD, y to the right wing: y {'<' if want_left else '>'} 0; "
        f"camera 1 looks along the left wing)",
        f"check that the {side} and {other_side} blocks of the calibration are not swapped, and that "
        f"topics.{side}.image is camera {k}'s topic",
    )


def range_z2(chi2, dof, status) -> np.ndarray:
    """Squared normalised laser-minus-image range difference of each frame (NaN: no range).

    For a frame solved with its range (dof 1) the joint chi2 is exactly that (the image alone
    fits its 6 coordinates with 6 parameters); a frame whose range was rejected as an outlier
    gets :data:`RANGE_OUTLIER_Z2`.
    """
    from pipeline.resection import PoseStatus

    chi2 = np.asarray(chi2, float)
    st = np.asarray(status)
    out = np.where(np.asarray(dof) == 1, chi2, np.nan)
    out[(st & int(PoseStatus.RANGE_OUTLIER)) != 0] = RANGE_OUTLIER_Z2
    return out


def range_disagreement_scale(z2) -> tuple[float, int]:
    """Robust RMS of the normalised laser-minus-image difference, and the frames it is from."""
    z2 = np.asarray(z2, float)
    z2 = z2[np.isfinite(z2)]
    if z2.size == 0:
        return float("nan"), 0
    return float(np.sqrt(np.median(z2) / CHI2_1_MEDIAN)), int(z2.size)


def check_range_agreement(side: str, z2, *, file, topics) -> float:
    """InputError when a side's laser and images disagree over the whole flight; the scale."""
    s, n = range_disagreement_scale(z2)
    if n < MIN_FRAMES_FOR_FLIGHT_CHECK or not s > MAX_RANGE_DISAGREEMENT_SCALE:
        return s
    raise InputError(
        file,
        f"topics.{side}.image, topics.{side}.range, {side}.lrf",
        dict(topics),
        f"the laser range of {side} disagrees with the range its images predict over the whole flight: "
        f"robust RMS {s:.2f} sigma over {n} frames (a consistent side: about 1; the limit "
        f"{MAX_RANGE_DISAGREEMENT_SCALE}): the image and range topics are not of the same antenna "
        "(swapped between the sides?), or the laser calibration (lrf.origin, direction, range_offset) "
        "or the sigmas (camera.centroid_sigma, lrf.sigma) are wrong",
        "check topics.ant1/ant2 against the recording and the lrf and sigma keys of the calibration",
    )


def range_disagreement_windows(
    t_s, z2, *, window_s: float = WINDOW_S, min_frames: int = MIN_WINDOW_FRAMES, max_mean: float = MAX_WINDOW_MEAN_Z2
):
    """Frames in a window of ``window_s`` where the laser and the images disagree.

    For every frame with a range, the window centred on it holds the frames with a range within
    ``window_s / 2``; it fails when it has at least ``min_frames`` and the mean of their z^2
    exceeds ``max_mean``. Every frame of a failed window is returned (the disagreement may begin
    anywhere in it). Returns (N,) bool and the largest window mean (NaN if no window).
    """
    t = np.asarray(t_s, float)
    z2 = np.asarray(z2, float)
    bad = np.zeros(t.shape, bool)
    have = np.flatnonzero(np.isfinite(z2))
    if have.size == 0:
        return bad, float("nan")
    th, zh = t[have], z2[have]
    c = np.concatenate([[0.0], np.cumsum(zh)])
    lo = np.searchsorted(th, th - 0.5 * window_s, side="left")
    hi = np.searchsorted(th, th + 0.5 * window_s, side="right")
    n = hi - lo
    mean = np.where(n > 0, (c[hi] - c[lo]) / np.maximum(n, 1), np.nan)
    ok_n = n >= min_frames
    worst = float(np.max(mean[ok_n])) if ok_n.any() else float("nan")
    fail = ok_n & (mean > max_mean)
    if fail.any():
        mark = np.zeros(have.size + 1, int)
        np.add.at(mark, lo[fail], 1)
        np.add.at(mark, hi[fail], -1)
        in_failed = np.cumsum(mark)[:-1] > 0
        bad[have[in_failed]] = True
        # a frame without a range between two marked frames goes with them
        no = np.flatnonzero(~np.isfinite(z2))
        if no.size:
            j = np.searchsorted(have, no)
            before = (j > 0) & in_failed[np.clip(j - 1, 0, None)]
            after = (j < have.size) & in_failed[np.clip(j, 0, have.size - 1)]
            bad[no[before & after]] = True
    return bad, worst


def repeated_frames(uv_px, sigma_px: float, tol_sigma: float = REPEATED_FRAME_TOL_SIGMA):
    """(N,) bool: frame k has the LED centres of frame k-1 to within ``tol_sigma * sigma_px``.

    Frames in stamp order; both need all 3 LEDs. The first frame of a run of repeats (the real
    picture) is not marked.
    """
    uv = np.asarray(uv_px, float).reshape(len(uv_px), -1)
    out = np.zeros(len(uv), bool)
    if len(uv) < 2:
        return out
    d = np.abs(np.diff(uv, axis=0))
    with np.errstate(invalid="ignore"):
        out[1:] = np.all(d < tol_sigma * float(sigma_px), axis=1)
    return out
