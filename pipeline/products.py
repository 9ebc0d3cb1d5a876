"""From per-frame antenna poses and the POS to the ICD products (ICD section 5).

Both products sample the same continuous interpolants:

* per side, the antenna pose in ``body`` from the camera frames (cubic spline of
  ``p_body_ant``, RotationSpline of ``R_body_ant``, gap limit ``max_gap_s``);
* the POS: cubic spline of the body origin in ECEF and RotationSpline of ``R_ecef_body``
  (gap limit ``pos_max_gap_s``).

``trajectories.h5`` evaluates them at the POS epochs, ``baseline.h5`` at the pulse times;
no value is produced outside a segment of either (never extrapolated).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation

from pipeline.chain import height_error, length_and_roll
from pipeline.flags import INVALIDATING, Flag
from pipeline.frames import (R_ecef_ned, ecef2geodetic, geodetic2ecef, quat_conj, quat_ecef_ned, quat_heading,
                             quat_matrix, quat_mul)
from pipeline.interp import SegmentInterpolator, segment_bounds


@dataclass(frozen=True)
class AntennaTrack:
    """Per-frame antenna poses of one side, after the chain (only solved frames).

    t_gps_s (N,) frame times; p_body_ant (N, 3) m; R_body_ant Rotation of N;
    cov_body_ant (N, 6, 6) in (p m, phi_body rad); status (N,) resection status bits;
    t_dropped_gps_s (D,) times of frames that gave no pose.
    """

    t_gps_s: np.ndarray
    p_body_ant: np.ndarray
    R_body_ant: Rotation | None
    cov_body_ant: np.ndarray
    status: np.ndarray
    t_dropped_gps_s: np.ndarray
    range_not_used: np.ndarray  # (N,) bool
    ambiguous: np.ndarray       # (N,) bool
    saturated: np.ndarray | None = None  # (N,) bool, a saturated LED spot in the frame
    # times of dropped frames (among t_dropped_gps_s) that repeated the previous picture, and
    # that were dropped because their laser disagreed with the images (pipeline.consistency)
    t_repeated_gps_s: np.ndarray | None = None
    t_inconsistent_gps_s: np.ndarray | None = None


@dataclass
class Sampled:
    """An antenna track sampled at query times."""

    p_body: np.ndarray       # (M, 3)
    q_body: np.ndarray       # (M, 4) xyzw
    pos_cov: np.ndarray      # (M, 3, 3) covariance of p_body, m^2
    att_var: np.ndarray      # (M, 3) variances of the attitude error (body axes), rad^2
    inside: np.ndarray       # (M,)
    near_range_not_used: np.ndarray
    near_ambiguous: np.ndarray
    near_dropped: np.ndarray
    near_saturated: np.ndarray
    near_repeated: np.ndarray | None = None      # a repeated picture between the bracketing frames
    near_inconsistent: np.ndarray | None = None  # a frame whose laser disagreed with its images


class TrackSampler:
    """One side's interpolants, built once and evaluated at any query times (in blocks).

    Only the parts of each frame's 6x6 covariance the products use are propagated: the 3x3
    position block and the three attitude variances (12 numbers instead of 36).
    """

    def __init__(self, track: AntennaTrack, max_gap_s: float):
        self.track = track
        self.it = SegmentInterpolator(track.t_gps_s, track.p_body_ant, track.R_body_ant, max_gap_s=max_gap_s)
        c = np.asarray(track.cov_body_ant, float).reshape(-1, 6, 6)
        self.cov12 = np.concatenate([c[:, :3, :3].reshape(-1, 9),
                                     np.diagonal(c[:, 3:, 3:], axis1=1, axis2=2)], axis=1)

    def __call__(self, t_query) -> Sampled:
        track = self.track
        tq = np.asarray(t_query, float)
        p, q, inside = self.it(tq)
        if q is None:  # no frame of this side has a pose: every query is outside
            q = np.full(tq.shape + (4,), np.nan)
        c12 = (self.it.propagate_cov(tq, self.cov12) if track.t_gps_s.size
               else np.full((tq.size, 12), np.nan))
        n = track.t_gps_s.size
        # the two frames bracketing each query (clipped at the ends)
        j = np.searchsorted(track.t_gps_s, tq)
        ja, jb = np.clip(j - 1, 0, max(n - 1, 0)), np.clip(j, 0, max(n - 1, 0))

        def near(mask_t):
            """True where a flagged frame is among the two frames bracketing the query."""
            if mask_t.size == 0:
                return np.zeros(tq.shape, bool)
            return (mask_t[ja] | mask_t[jb]) & inside

        def between(t_dropped):
            """True where a dropped frame lies between the two frames bracketing the query:
            inside the measured span, also across a gap too long to interpolate (then the row
            is invalid for ANTk_NO_MEASUREMENT, and this bit says why: frames were dropped)."""
            out = np.zeros(tq.shape, bool)
            if t_dropped is None or not t_dropped.size or not n:
                return out
            lo, hi = track.t_gps_s[ja], track.t_gps_s[jb]
            k = np.searchsorted(t_dropped, lo, side="right")
            has = k < t_dropped.size
            span = (tq >= track.t_gps_s[0]) & (tq <= track.t_gps_s[-1])
            return has & (t_dropped[np.clip(k, 0, t_dropped.size - 1)] < hi) & span

        def between_any(t_dropped):
            """True where a dropped frame lies between the query and the solved frames on either
            side of it, beyond the ends of the measured span too (a camera frozen until the end
            leaves no solved frame after the query: the bit still says why the row is invalid)."""
            out = np.zeros(tq.shape, bool)
            if t_dropped is None or not t_dropped.size:
                return out
            lo = np.where(j > 0, track.t_gps_s[np.clip(j - 1, 0, max(n - 1, 0))] if n else -np.inf, -np.inf)
            hi = np.where(j < n, track.t_gps_s[np.clip(j, 0, max(n - 1, 0))] if n else np.inf, np.inf)
            k = np.searchsorted(t_dropped, lo, side="right")
            return (k < t_dropped.size) & (t_dropped[np.clip(k, 0, t_dropped.size - 1)] < hi)

        sat = track.saturated if track.saturated is not None else np.zeros(track.t_gps_s.shape, bool)
        return Sampled(p, q, c12[:, :9].reshape(-1, 3, 3), c12[:, 9:], inside, near(track.range_not_used),
                       near(track.ambiguous), between(track.t_dropped_gps_s), near(sat),
                       between_any(track.t_repeated_gps_s), between_any(track.t_inconsistent_gps_s))


def sample_track(track: AntennaTrack, t_query, max_gap_s: float) -> Sampled:
    """Evaluate one side's interpolants at ``t_query`` (no extrapolation, gaps honoured)."""
    return TrackSampler(track, max_gap_s)(t_query)


class PosInterpolator:
    """Body origin position and attitude from the SBET at any time inside its segments."""

    def __init__(self, sbet, max_gap_s: float):
        self.sbet = sbet
        p = geodetic2ecef(sbet.lat_rad, sbet.lon_rad, sbet.alt_m)
        R = R_ecef_ned(sbet.lat_rad, sbet.lon_rad) * sbet.R_ned_body()
        self.t_gps_s = np.asarray(sbet.t_gps_s, float)
        self.interp = SegmentInterpolator(self.t_gps_s, p, R, max_gap_s=max_gap_s)

    def __call__(self, t_query, velocity: bool = False):
        p, q, inside = self.interp(t_query)
        v = self.interp(t_query, derivative=1)[0] if velocity else None
        return p, q, inside, v


_IDENTITY = np.array([0.0, 0.0, 0.0, 1.0])


def _unit(q):
    """Quaternions with NaN rows replaced by the identity (those rows are masked later)."""
    return np.where(np.isfinite(q).all(-1, keepdims=True), q, _IDENTITY)


def _apply(M, v):
    """``M @ v`` row by row: (N, 3, 3) and (N, 3)."""
    return np.matmul(M, v[:, :, None])[:, :, 0]


#: pulses per block of :func:`baseline_blocks`: 2**13 rows keep every temporary (the largest
#: are the (M, 16) interpolation weights) at a few MB, inside the CPU caches' reach
BLOCK_PULSES = 1 << 13


def baseline_at(t_gps_s, side1, side2, pos: PosInterpolator, radar: dict, max_gap_s: float) -> dict:
    """All per-pulse quantities of ``baseline.h5`` (arrays keyed by dataset path).

    ``side1``, ``side2``: :class:`AntennaTrack` or (to evaluate many blocks of pulses without
    rebuilding the interpolants) :class:`TrackSampler`.
    """
    t = np.asarray(t_gps_s, float)
    samplers = [s if isinstance(s, TrackSampler) else TrackSampler(s, max_gap_s) for s in (side1, side2)]
    s1, s2 = samplers[0](t), samplers[1](t)
    tr1, tr2 = samplers[0].track, samplers[1].track
    p_ecef_body, q_ecef_body, pos_in, _ = pos(t)
    q_ecef_body = _unit(q_ecef_body)
    # rows without a POS value (masked below) get a point on the equator, not the Earth's
    # centre, where the geodetic latitude is undefined
    p_geo = np.where(pos_in[:, None] & np.isfinite(p_ecef_body).all(-1, keepdims=True), p_ecef_body,
                     np.array([6378137.0, 0.0, 0.0]))
    lat, lon, _ = ecef2geodetic(p_geo)
    q_ned_body = quat_mul(quat_conj(quat_ecef_ned(lat, lon)), q_ecef_body)
    heading = quat_heading(q_ned_body)

    flags = np.zeros(t.shape, np.uint32)
    flags[~s1.inside] |= np.uint32(Flag.ANT1_NO_MEASUREMENT)
    flags[~s2.inside] |= np.uint32(Flag.ANT2_NO_MEASUREMENT)
    flags[~pos_in] |= np.uint32(Flag.POS_NO_DATA)
    lo = max(tr1.t_gps_s[:1].tolist() + tr2.t_gps_s[:1].tolist() or [np.inf])
    hi = min(tr1.t_gps_s[-1:].tolist() + tr2.t_gps_s[-1:].tolist() or [-np.inf])
    flags[(t < lo) | (t > hi)] |= np.uint32(Flag.OUTSIDE_MEASURED_SPAN)
    for s, bits in ((s1, (Flag.ANT1_RANGE_NOT_USED, Flag.ANT1_AMBIGUOUS, Flag.ANT1_FRAMES_DROPPED,
                          Flag.ANT1_SATURATED)),
                    (s2, (Flag.ANT2_RANGE_NOT_USED, Flag.ANT2_AMBIGUOUS, Flag.ANT2_FRAMES_DROPPED,
                          Flag.ANT2_SATURATED))):
        flags[s.near_range_not_used] |= np.uint32(bits[0])
        flags[s.near_ambiguous] |= np.uint32(bits[1])
        flags[s.near_dropped] |= np.uint32(bits[2])
        flags[s.near_saturated] |= np.uint32(bits[3])
    for s, rep, inc in ((s1, Flag.ANT1_REPEATED_FRAMES, Flag.ANT1_RANGE_INCONSISTENT),
                        (s2, Flag.ANT2_REPEATED_FRAMES, Flag.ANT2_RANGE_INCONSISTENT)):
        if s.near_repeated is not None:
            flags[s.near_repeated] |= np.uint32(rep)
        if s.near_inconsistent is not None:
            flags[s.near_inconsistent] |= np.uint32(inc)
    valid = (flags & np.uint32(INVALIDATING)) == 0

    out = {}
    M_ecef_body = quat_matrix(q_ecef_body)
    for k, s in ((1, s1), (2, s2)):
        out[f"/antenna{k}/position_body"] = s.p_body
        out[f"/antenna{k}/position_ecef"] = p_ecef_body + _apply(M_ecef_body, np.nan_to_num(s.p_body))
        out[f"/antenna{k}/attitude_body"] = s.q_body
        out[f"/antenna{k}/attitude_ned"] = quat_mul(q_ned_body, _unit(s.q_body))
        # our own datasets (not in the ICD): one-sigma of the body-frame position and of the
        # small attitude-error rotation vector (left perturbation in body, docs/frames.md)
        out[f"/antenna{k}/position_body_sigma"] = np.sqrt(np.clip(np.diagonal(s.pos_cov, axis1=1, axis2=2), 0.0, None))
        out[f"/antenna{k}/attitude_body_sigma"] = np.sqrt(np.clip(s.att_var, 0.0, None))
    B_body = s2.p_body - s1.p_body
    cov_B_body = s1.pos_cov + s2.pos_cov  # the two sides are measured independently
    M = quat_matrix(q_ned_body)
    B_ned = _apply(M, np.nan_to_num(B_body))
    cov_B_ned = M @ np.nan_to_num(cov_B_body) @ M.transpose(0, 2, 1)
    length, roll, s_len, s_roll = length_and_roll(np.where(valid[:, None], B_ned, 1.0), cov_B_ned, heading)
    out["/baseline/vector_body"] = B_body
    out["/baseline/vector_ned"] = B_ned
    out["/baseline/length"] = length
    out["/baseline/roll_angle"] = roll
    out["/baseline/length_sigma"] = s_len
    out["/baseline/roll_angle_sigma"] = s_roll
    out["/baseline/height_error"] = height_error(length, roll, s_len, s_roll,
                                                 radar["look_angle"], radar["slant_range"])
    for k, v in out.items():
        v = np.array(v, dtype=np.float64)
        v[~valid] = np.nan
        out[k] = v
    out["/quality/valid"] = valid
    out["/quality/flags"] = flags
    return out


def baseline_blocks(t_gps_s, side1: AntennaTrack, side2: AntennaTrack, pos: PosInterpolator,
                    radar: dict, max_gap_s: float, block: int = BLOCK_PULSES):
    """:func:`baseline_at` over ``block`` pulses at a time: yields ``(start, arrays)`` in order.

    The interpolants are built once; memory is bounded by one block, not the flight (every
    row depends only on its own time, so the blocks give the same numbers as one call).
    Threads do not pay here (the GIL: measured slower with small blocks, docs/performance.md).
    """
    t = np.asarray(t_gps_s, float)
    s1, s2 = TrackSampler(side1, max_gap_s), TrackSampler(side2, max_gap_s)
    for a in range(0, t.size, block):
        yield a, baseline_at(t[a:a + block], s1, s2, pos, radar, max_gap_s)


def pos_epochs(sbet) -> np.ndarray:
    """Uniform POS epochs spanning the SBET: ``t0 + k * dt`` with dt the median spacing.

    SBET records missing inside the span become epochs without a POS value (NaN rows).
    """
    t = np.asarray(sbet.t_gps_s, float)
    if t.size < 2:
        return t.copy()
    dt = float(np.median(np.diff(t)))
    n = int(np.floor((t[-1] - t[0]) / dt + 1e-6)) + 1
    return t[0] + dt * np.arange(n)


def trajectories_at(t_gps_s, side1: AntennaTrack, side2: AntennaTrack, pos: PosInterpolator,
                    max_gap_s: float) -> dict:
    """Antenna ECEF positions, velocities and ``R_ecef_ant`` at the POS epochs."""
    t = np.asarray(t_gps_s, float)
    p_ecef_body, q_ecef_body, pos_in, _ = pos(t)
    q_ecef_body = _unit(q_ecef_body)
    M_ecef_body = quat_matrix(q_ecef_body)
    out = {}
    for k, side in ((1, side1), (2, side2)):
        s = sample_track(side, t, max_gap_s)
        ok = s.inside & pos_in
        p = p_ecef_body + _apply(M_ecef_body, np.nan_to_num(s.p_body))
        p[~ok] = np.nan
        # velocity: derivative of a cubic spline through the antenna positions at the epochs,
        # within each run of valid epochs (runs shorter than 2 epochs have no velocity)
        v = np.full_like(p, np.nan)
        idx = np.flatnonzero(ok)
        if idx.size:
            a, b = segment_bounds(idx.astype(float), 1.5)
            for i0, i1 in zip(a, b):
                if i1 - i0 >= 2:
                    rows = idx[i0:i1]
                    v[rows] = CubicSpline(t[rows] - t[rows[0]], p[rows], axis=0)(t[rows] - t[rows[0]], 1)
        q = quat_mul(q_ecef_body, _unit(s.q_body))
        q[~ok] = np.nan
        out[k] = {"position": p, "velocity": v, "quat_xyzw": q, "valid": ok}
    return out
