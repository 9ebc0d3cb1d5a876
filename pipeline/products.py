"""From per-frame antenna poses and the POS to the ICD products (ICD section 5).

Both products sample the same continuous interpolants:

* per side, the antenna pose in ``body`` from the camera frames (cubic spline of
  ``p_body_ant``, RotationSpline of ``R_body_ant``, gap limit ``max_gap_s``);
* the POS: cubic spline of the body origin in ECEF and RotationSpline of ``R_ecef_body``
  (gap limit ``pos_max_gap_s``).

``trajectories.h5`` evaluates them on the uniform grid of the SBET records (:func:`pos_grid`),
``baseline.h5`` at the pulse times; no value is produced outside a segment of either (never
extrapolated), and a pulse is valid only where both antennas' orbits can be interpolated
(:class:`OrbitCoverage`).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.chain import height_error, length_and_roll
from pipeline.errors import InputError
from pipeline.flags import INVALIDATING, Flag
from pipeline.frames import (
    R_ecef_ned,
    ecef2geodetic,
    geodetic2ecef,
    quat_conj,
    quat_ecef_ned,
    quat_heading,
    quat_matrix,
    quat_mul,
)
from pipeline.interp import SegmentInterpolator, segment_bounds
from pipeline.timebase import leap_second_problem

log = logging.getLogger("pipeline")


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
    ambiguous: np.ndarray  # (N,) bool
    saturated: np.ndarray | None = None  # (N,) bool, a saturated LED spot in the frame
    # times of dropped frames (among t_dropped_gps_s) that repeated the previous picture, and
    # that were dropped because their laser disagreed with the images (pipeline.consistency)
    t_repeated_gps_s: np.ndarray | None = None
    t_inconsistent_gps_s: np.ndarray | None = None


@dataclass
class Sampled:
    """An antenna track sampled at query times."""

    p_body: np.ndarray  # (M, 3)
    q_body: np.ndarray  # (M, 4) xyzw
    pos_cov: np.ndarray  # (M, 3, 3) covariance of p_body, m^2
    att_var: np.ndarray  # (M, 3) variances of the attitude error (body axes), rad^2
    inside: np.ndarray  # (M,)
    near_range_not_used: np.ndarray
    near_ambiguous: np.ndarray
    near_dropped: np.ndarray
    near_saturated: np.ndarray
    near_repeated: np.ndarray | None = None  # a repeated picture between the bracketing frames
    near_inconsistent: np.ndarray | None = None  # a frame whose laser disagreed with its images
    # continuous-time estimate (pipeline.smoother): no frame within max_gap_s, the pose bridged
    # across by the motion model; fallback: the side's motion model could not be fitted
    bridged: np.ndarray | None = None
    fallback: bool = False


class TrackSampler:
    """One side's interpolants, built once and evaluated at any query times (in blocks).

    Only the parts of each frame's 6x6 covariance the products use are propagated: the 3x3
    position block and the three attitude variances (12 numbers instead of 36).
    """

    def __init__(self, track: AntennaTrack, max_gap_s: float):
        self.track = track
        self.it = SegmentInterpolator(track.t_gps_s, track.p_body_ant, track.R_body_ant, max_gap_s=max_gap_s)
        c = np.asarray(track.cov_body_ant, float).reshape(-1, 6, 6)
        self.cov12 = np.concatenate([c[:, :3, :3].reshape(-1, 9), np.diagonal(c[:, 3:, 3:], axis1=1, axis2=2)], axis=1)

    def __call__(self, t_query) -> Sampled:
        track = self.track
        tq = np.asarray(t_query, float)
        p, q, inside = self.it(tq)
        if q is None:  # no frame of this side has a pose: every query is outside
            q = np.full(tq.shape + (4,), np.nan)
        c12 = self.it.propagate_cov(tq, self.cov12) if track.t_gps_s.size else np.full((tq.size, 12), np.nan)
        f = self.frame_flags(tq, inside)
        return Sampled(p, q, c12[:, :9].reshape(-1, 3, 3), c12[:, 9:], inside, **f)

    def frame_flags(self, t_query, inside) -> dict:
        """:func:`frame_flags` of this side's track."""
        return frame_flags(self.track, t_query, inside)


def frame_flags(track: AntennaTrack, t_query, inside) -> dict:
    """The per-frame flags of each query (the ``near_*`` fields of :class:`Sampled`) from the
    frames of ``track`` bracketing it; ``inside``: where the side is estimated at all."""
    tq = np.asarray(t_query, float)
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
    return {
        "near_range_not_used": near(track.range_not_used),
        "near_ambiguous": near(track.ambiguous),
        "near_dropped": between(track.t_dropped_gps_s),
        "near_saturated": near(sat),
        "near_repeated": between_any(track.t_repeated_gps_s),
        "near_inconsistent": between_any(track.t_inconsistent_gps_s),
    }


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


@dataclass(frozen=True)
class SigmaPolicy:
    """Where a continuous-time estimate (:mod:`pipeline.smoother`) is valid: both sides inside
    their measured spans and the predicted one-sigma of the baseline length and roll angle
    within these limits (``processing.max_length_sigma_m``, ``processing.max_roll_sigma_rad``).
    It replaces the gap limit ``max_gap_s`` for the smoother's samplers."""

    max_length_sigma_m: float
    max_roll_sigma_rad: float

    def fails(self, length_sigma_m, roll_sigma_rad) -> np.ndarray:
        with np.errstate(invalid="ignore"):
            return ~((length_sigma_m <= self.max_length_sigma_m) & (roll_sigma_rad <= self.max_roll_sigma_rad))


def as_sampler(side, max_gap_s: float):
    """A side's sampler: an :class:`AntennaTrack` is interpolated per frame (:class:`TrackSampler`);
    anything else is taken as a sampler already (``__call__(t) -> Sampled`` and ``.track``, e.g.
    :class:`pipeline.smoother.SmoothedSampler`)."""
    return TrackSampler(side, max_gap_s) if isinstance(side, AntennaTrack) else side


#: pulses per block of :func:`baseline_blocks`: 2**13 rows keep every temporary (the largest
#: are the (M, 16) interpolation weights) at a few MB, inside the CPU caches' reach
BLOCK_PULSES = 1 << 13


def baseline_at(
    t_gps_s,
    side1,
    side2,
    pos: PosInterpolator,
    radar: dict,
    max_gap_s: float,
    coverage=None,
    sigma_policy: SigmaPolicy | None = None,
) -> dict:
    """All per-pulse quantities of ``baseline.h5`` (arrays keyed by dataset path).

    ``side1``, ``side2``: :class:`AntennaTrack` or (to evaluate many blocks of pulses without
    rebuilding the interpolants) :class:`TrackSampler`. ``coverage``: optional pair of
    :class:`OrbitCoverage` (the orbits of ``trajectories.h5``); a pulse that is otherwise valid
    but where an antenna's orbit cannot be interpolated gets ``ANTk_NO_TRAJECTORY`` (so every
    valid pulse can be joined to both orbits). ``sigma_policy``: pulses whose predicted length or
    roll sigma exceeds it get ``ANTk_NO_MEASUREMENT`` of the side(s) responsible (before the
    orbit check, so that bits 4-5 stay only where no bit 0-3 is); a side interpolated per frame
    (``fallback``) is left to its gap limit, as under ``per_frame``.
    """
    t = np.asarray(t_gps_s, float)
    samplers = [as_sampler(s, max_gap_s) for s in (side1, side2)]
    s1, s2 = samplers[0](t), samplers[1](t)
    tr1, tr2 = samplers[0].track, samplers[1].track
    p_ecef_body, q_ecef_body, pos_in, _ = pos(t)
    q_ecef_body = _unit(q_ecef_body)
    # rows without a POS value (masked below) get a point on the equator, not the Earth's
    # centre, where the geodetic latitude is undefined
    p_geo = np.where(
        pos_in[:, None] & np.isfinite(p_ecef_body).all(-1, keepdims=True), p_ecef_body, np.array([6378137.0, 0.0, 0.0])
    )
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
    M = quat_matrix(q_ned_body)
    if sigma_policy is not None:
        both = (flags & np.uint32(INVALIDATING)) == 0
        B_pol = np.where(both[:, None], _apply(M, np.nan_to_num(s2.p_body - s1.p_body)), 1.0)
        ratio = []
        for s, bit in ((s1, Flag.ANT1_NO_MEASUREMENT), (s2, Flag.ANT2_NO_MEASUREMENT)):
            if s.fallback:  # interpolated per frame: valid by its gap limit, as under per_frame
                continue
            c = M @ np.nan_to_num(s.pos_cov) @ M.transpose(0, 2, 1)
            _, _, sl, sr = length_and_roll(B_pol, c, heading)
            flags[both & sigma_policy.fails(sl, sr)] |= np.uint32(bit)
            ratio.append(np.maximum(sl / sigma_policy.max_length_sigma_m, sr / sigma_policy.max_roll_sigma_rad))
        if len(ratio) == 2:
            c = M @ np.nan_to_num(s1.pos_cov + s2.pos_cov) @ M.transpose(0, 2, 1)
            _, _, sl, sr = length_and_roll(B_pol, c, heading)
            rest = both & ((flags & np.uint32(INVALIDATING)) == 0) & sigma_policy.fails(sl, sr)
            # neither side alone, but both together: the side with the larger part
            flags[rest & (ratio[0] >= ratio[1])] |= np.uint32(Flag.ANT1_NO_MEASUREMENT)
            flags[rest & (ratio[0] < ratio[1])] |= np.uint32(Flag.ANT2_NO_MEASUREMENT)
    if coverage is not None:
        measured = (flags & np.uint32(INVALIDATING)) == 0
        for cov, bit in zip(coverage, (Flag.ANT1_NO_TRAJECTORY, Flag.ANT2_NO_TRAJECTORY)):
            flags[measured & ~cov(t)] |= np.uint32(bit)
    for s, bits in (
        (s1, (Flag.ANT1_RANGE_NOT_USED, Flag.ANT1_AMBIGUOUS, Flag.ANT1_FRAMES_DROPPED, Flag.ANT1_SATURATED)),
        (s2, (Flag.ANT2_RANGE_NOT_USED, Flag.ANT2_AMBIGUOUS, Flag.ANT2_FRAMES_DROPPED, Flag.ANT2_SATURATED)),
    ):
        flags[s.near_range_not_used] |= np.uint32(bits[0])
        flags[s.near_ambiguous] |= np.uint32(bits[1])
        flags[s.near_dropped] |= np.uint32(bits[2])
        flags[s.near_saturated] |= np.uint32(bits[3])
    for s, rep, inc in (
        (s1, Flag.ANT1_REPEATED_FRAMES, Flag.ANT1_RANGE_INCONSISTENT),
        (s2, Flag.ANT2_REPEATED_FRAMES, Flag.ANT2_RANGE_INCONSISTENT),
    ):
        if s.near_repeated is not None:
            flags[s.near_repeated] |= np.uint32(rep)
        if s.near_inconsistent is not None:
            flags[s.near_inconsistent] |= np.uint32(inc)
    for s, br, fb in ((s1, Flag.ANT1_BRIDGED, Flag.ANT1_PER_FRAME), (s2, Flag.ANT2_BRIDGED, Flag.ANT2_PER_FRAME)):
        if s.bridged is not None:
            flags[s.bridged] |= np.uint32(br)
        if s.fallback:
            flags[s.inside] |= np.uint32(fb)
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
    B_ned = _apply(M, np.nan_to_num(B_body))
    cov_B_ned = M @ np.nan_to_num(cov_B_body) @ M.transpose(0, 2, 1)
    length, roll, s_len, s_roll = length_and_roll(np.where(valid[:, None], B_ned, 1.0), cov_B_ned, heading)
    out["/baseline/vector_body"] = B_body
    out["/baseline/vector_ned"] = B_ned
    out["/baseline/length"] = length
    out["/baseline/roll_angle"] = roll
    out["/baseline/length_sigma"] = s_len
    out["/baseline/roll_angle_sigma"] = s_roll
    out["/baseline/height_error"] = height_error(length, roll, s_len, s_roll, radar["look_angle"], radar["slant_range"])
    for k, v in out.items():
        v = np.array(v, dtype=np.float64)
        v[~valid] = np.nan
        out[k] = v
    out["/quality/valid"] = valid
    out["/quality/flags"] = flags
    return out


def baseline_blocks(
    t_gps_s,
    side1,
    side2,
    pos: PosInterpolator,
    radar: dict,
    max_gap_s: float,
    block: int = BLOCK_PULSES,
    coverage=None,
    sigma_policy: SigmaPolicy | None = None,
):
    """:func:`baseline_at` over ``block`` pulses at a time: yields ``(start, arrays)`` in order.

    The interpolants are built once; memory is bounded by one block, not the flight (every
    row depends only on its own time, so the blocks give the same numbers as one call).
    Threads do not pay here (the GIL: measured slower with small blocks, docs/performance.md).
    """
    t = np.asarray(t_gps_s, float)
    s1, s2 = as_sampler(side1, max_gap_s), as_sampler(side2, max_gap_s)
    for a in range(0, t.size, block):
        yield a, baseline_at(t[a : a + block], s1, s2, pos, radar, max_gap_s, coverage, sigma_policy)


#: the SBET's median record interval must be within this fraction of a nominal one (1/n s or n s)
NOMINAL_RTOL = 1e-3
#: records farther than this from the grid are reported (the products are still right: they are
#: interpolated at the grid, never at the records)
OFF_GRID_WARN_S = 1e-6


def nominal_interval(median_s: float) -> float:
    """The round record interval nearest a measured median: ``1/n`` s (n Hz) below 1 s, else whole seconds."""
    if not np.isfinite(median_s) or median_s <= 0:
        raise ValueError(f"median record interval {median_s!r} s: expected a positive number")
    return 1.0 / round(1.0 / median_s) if median_s < 1.0 else float(round(median_s))


@dataclass(frozen=True)
class PosGrid:
    """The trajectories' time grid: ``t0 + k * dt`` for k in 0..n-1 (GPS seconds of week).

    ``t0`` is the first SBET record, ``dt`` the SBET's nominal interval; every record is on the
    grid (to ``max_offset_s``, at ``worst_record``). Rows are computed as ``t0' + k * dt`` from the
    row number (no accumulation), so the grid is exact to a few 1e-11 s over any flight length.
    """

    t0_gps_s: float
    dt_s: float
    n: int
    max_offset_s: float = 0.0
    worst_record: int = 0

    def times(self, offset_s: float = 0.0, start: int = 0, stop: int | None = None) -> np.ndarray:
        """Rows ``start .. stop`` as seconds since ``offset_s`` (GPS seconds of week)."""
        k = np.arange(start, self.n if stop is None else stop, dtype=np.float64)
        return (self.t0_gps_s - offset_s) + k * self.dt_s


def pos_grid(t_gps_s, path="SBET") -> PosGrid:
    """The uniform grid of the SBET records (ICD section 5, product version 1.1).

    ``dt`` is the nominal interval (:func:`nominal_interval` of the median spacing); records
    missing inside the span are grid rows without a record (interpolated across a gap up to
    ``pos_max_gap_s``, NaN beyond). Raises :class:`~pipeline.errors.InputError` (naming ``path``)
    when the median interval is not a nominal one or two records fall on the same grid row.
    """
    t = np.asarray(t_gps_s, np.float64)
    if t.size < 2:
        raise InputError(path, "time", t.tolist(), "fewer than 2 SBET records: no trajectory grid")
    med = float(np.median(np.diff(t)))
    dt = nominal_interval(med)
    if abs(med - dt) > NOMINAL_RTOL * dt:
        raise InputError(
            path,
            "time",
            med,
            f"the median record interval is not a nominal one (nearest "
            f"{dt:g} s = {1.0 / dt:g} Hz is {abs(med - dt) / dt:.2e} off, more than "
            f"{NOMINAL_RTOL:g}): the trajectories need a uniform grid of the records",
        )
    k = np.rint((t - t[0]) / dt)
    same = np.flatnonzero(np.diff(k) < 1)
    if same.size:
        i = int(same[0]) + 1
        raise InputError(
            path,
            f"record {i} time",
            float(t[i]),
            f"falls on the grid row of record {i - 1} "
            f"({float(t[i - 1])!r}) with the nominal interval {dt:g} s: the records are not "
            "on a uniform grid",
        )
    off = np.abs(t - (t[0] + k * dt))
    w = int(np.argmax(off))
    return PosGrid(float(t[0]), dt, int(k[-1]) + 1, float(off[w]), w)


class OrbitCoverage:
    """Where one antenna's orbit in ``trajectories.h5`` can be interpolated as ISCE3 does.

    ``time_utc``: the orbit's ``time`` as written (seconds since the epoch, ``offset_s`` GPS
    seconds of week); ``valid``: its finite rows. ISCE3 keeps an orbit as first time + spacing
    (the first interval) + size (``cxx/isce3/core/detail/BuildOrbit.cpp`` 25-45), checks only the
    time span (``detail/InterpolateOrbit.icc`` 172-182) and interpolates from the 4 rows
    ``idx .. idx+3``, ``idx = clip(search(t) - 2, 0, n - 4)`` (17-19; ``Linspace::search`` is
    ``int((t - first) / spacing) + 1``). A time is covered when it is inside that span by 1e-9 s
    (ISCE3's own time tolerance) and the 4 rows are finite (both candidate windows where the time
    is within 1e-6 rows of a row).
    """

    def __init__(self, time_utc, valid, offset_s: float):
        self.time = np.asarray(time_utc, np.float64)
        self.valid = np.asarray(valid, bool)
        self.offset_s = offset_s
        self._bad = np.concatenate([[0], np.cumsum(~self.valid)])

    def __call__(self, t_gps_s) -> np.ndarray:
        tu = np.asarray(t_gps_s, np.float64) - np.float64(self.offset_s)  # as /pulse/time_utc
        n = self.valid.size
        if n < 4:
            return np.zeros(tu.shape, bool)
        first, spacing = self.time[0], self.time[1] - self.time[0]
        last = min(first + (n - 1) * spacing, self.time[-1])
        ok = (tu >= first + 1e-9) & (tu <= last - 1e-9)
        x = np.where(ok, (tu - first) / spacing, 0.0)
        for eps in (-1e-6, 1e-6):
            lo = np.clip(np.floor(x + eps) - 1, 0, n - 4).astype(np.int64)
            ok &= (self._bad[lo + 4] - self._bad[lo]) == 0
        return ok


def trajectories_at(
    grid: PosGrid, side1, side2, pos: PosInterpolator, max_gap_s: float, sigma_policy: SigmaPolicy | None = None
) -> dict:
    """Antenna ECEF positions, velocities and ``R_ecef_ant`` at the rows of ``grid``.

    Per antenna ``k``: ``row0`` (first grid row), and from there ``position``, ``velocity``,
    ``quat_xyzw`` and ``valid`` on the rows from the first to the last one where the antenna
    was measured (every value finite; empty when it never was); rows in between without a
    measurement are NaN. ``side1``, ``side2``: :class:`AntennaTrack` or samplers
    (:func:`as_sampler`); with ``sigma_policy`` a row is NaN also where that antenna's own part
    of the predicted length or roll sigma exceeds it (where both antennas are estimated).
    """
    t = grid.times()
    p_ecef_body, q_ecef_body, pos_in, _ = pos(t)
    q_ecef_body = _unit(q_ecef_body)
    M_ecef_body = quat_matrix(q_ecef_body)
    samples = [as_sampler(sd, max_gap_s)(t) for sd in (side1, side2)]
    estimated = [sm.inside.copy() for sm in samples]
    if sigma_policy is not None:
        p_geo = np.where(
            pos_in[:, None] & np.isfinite(p_ecef_body).all(-1, keepdims=True),
            p_ecef_body,
            np.array([6378137.0, 0.0, 0.0]),
        )
        lat, lon, _ = ecef2geodetic(p_geo)
        q_ned_body = quat_mul(quat_conj(quat_ecef_ned(lat, lon)), q_ecef_body)
        heading = quat_heading(q_ned_body)
        M = quat_matrix(q_ned_body)
        both = samples[0].inside & samples[1].inside & pos_in
        B = np.where(both[:, None], _apply(M, np.nan_to_num(samples[1].p_body - samples[0].p_body)), 1.0)
        for k in (0, 1):
            if samples[k].fallback:  # interpolated per frame: its gap limit, as under per_frame
                continue
            c = M @ np.nan_to_num(samples[k].pos_cov) @ M.transpose(0, 2, 1)
            _, _, sl, sr = length_and_roll(B, c, heading)
            estimated[k] &= ~(both & sigma_policy.fails(sl, sr))
    from scipy.interpolate import CubicSpline  # here: see pipeline.interp._cardinal_poly

    out = {}
    for k, s in ((1, samples[0]), (2, samples[1])):
        ok = estimated[k - 1] & pos_in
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
        ok &= np.isfinite(p).all(1) & np.isfinite(v).all(1) & np.isfinite(q).all(1)
        for arr in (p, v, q):
            arr[~ok] = np.nan
        idx = np.flatnonzero(ok)
        r0, r1 = (int(idx[0]), int(idx[-1]) + 1) if idx.size else (0, 0)
        out[k] = {"row0": r0, "position": p[r0:r1], "velocity": v[r0:r1], "quat_xyzw": q[r0:r1], "valid": ok[r0:r1]}
    return out


def orbit_time_utc(grid: PosGrid, traj_k: dict, offset_s: int) -> np.ndarray:
    """The ``time`` of one antenna's groups in ``trajectories.h5``: seconds since the epoch."""
    return grid.times(offset_s, traj_k["row0"], traj_k["row0"] + len(traj_k["valid"]))


def products_epoch(grid: PosGrid, traj: dict, t_pulse, gps_week: int, leap_seconds: int):
    """The UTC epoch of both products: 00:00:00 UTC of the day of the earliest of the antennas'
    first trajectory rows and the first pulse (the first SBET record when there are neither)."""
    from pipeline.timebase import product_epoch

    firsts = [float(grid.times(0.0, traj[k]["row0"], traj[k]["row0"] + 1)[0]) for k in (1, 2) if len(traj[k]["valid"])]
    firsts += [float(t_pulse[0])] if len(t_pulse) else []
    return product_epoch(min(firsts, default=grid.t0_gps_s), gps_week, leap_seconds)


def orbit_coverage(grid: PosGrid, traj: dict, offset_s: int) -> tuple:
    """:class:`OrbitCoverage` of both antennas of :func:`trajectories_at`."""
    return tuple(OrbitCoverage(orbit_time_utc(grid, traj[k], offset_s), traj[k]["valid"], offset_s) for k in (1, 2))


# ------------------------------------------------------------------ the time base and the SBET's coverage


def check_time_base(fl, t_sbet, t_pulse):
    """The trajectories' grid of the SBET records (:func:`pipeline.products.pos_grid`), after
    refusing a flight whose UTC times cannot be written with one ``leap_seconds``
    (:func:`pipeline.timebase.leap_second_problem`). Both raise :class:`InputError`.
    ``fl``: the flight (:func:`pipeline.io.config.load_flight`)."""
    ends = [float(t_sbet[0]), float(t_sbet[-1])] + ([float(t_pulse[0]), float(t_pulse[-1])] if len(t_pulse) else [])
    problem = leap_second_problem(min(ends), max(ends), fl.gps_week, fl.leap_seconds, fl.leap_seconds_from_table)
    if problem:
        raise InputError(fl.sbet, "time", [min(ends), max(ends)], problem)
    grid = pos_grid(t_sbet, fl.sbet)
    if grid.max_offset_s > OFF_GRID_WARN_S:
        log.warning(
            "SBET %s: records up to %.3g s off the uniform grid of %g s (record %d at %.9f s); the "
            "trajectories are interpolated at the grid",
            fl.sbet,
            grid.max_offset_s,
            grid.dt_s,
            grid.worst_record,
            t_sbet[grid.worst_record],
        )
    return grid


def sbet_coverage(t_sbet, t_pulse, pos_max_gap_s: float) -> dict:
    """How the SBET covers the pulses: its gaps longer than ``pos_max_gap_s`` (``[[start, end],
    ...]``, the first 100), the number of gaps, the pulses outside its span and in its gaps
    (the pulses flagged ``POS_NO_DATA``). One function for ``write_products`` and ``validate``."""
    t_sbet, t_pulse = np.asarray(t_sbet, float), np.asarray(t_pulse, float)
    gaps = np.flatnonzero(np.diff(t_sbet) > pos_max_gap_s)
    outside = (t_pulse < t_sbet[0]) | (t_pulse > t_sbet[-1])
    k = np.searchsorted(t_sbet, t_pulse, side="right") - 1
    in_gap = np.isin(k, gaps) & (t_pulse > t_sbet[np.clip(k, 0, t_sbet.size - 1)]) & ~outside
    return {
        "gaps": [[float(t_sbet[i]), float(t_sbet[i + 1])] for i in gaps[:100]],
        "n_gaps": int(gaps.size),
        "largest_gap_s": float(np.max(np.diff(t_sbet)[gaps])) if gaps.size else 0.0,
        "pulses_outside": int(outside.sum()),
        "pulses_in_gaps": int(in_gap.sum()),
    }
