"""The measurement engine of one side: frames in, a :class:`FrameTable` out.

:func:`measure_frames` is the one per-frame loop of the project: the DAG's ``measure_frames``
step, the benchmarks (:mod:`pipeline.bench.suite`) and the paper study
(:mod:`pipeline.studies.paper`) all call it, and the ``estimate_nominal`` step uses its pieces
(:func:`frame_ranges`, :func:`match_spots`, :func:`check_image_size`). It owns

* the size check of every image against the calibration (:func:`check_image_size`);
* the grouping of the frames into *track segments* of ``track_reset_s`` (aligned to the Unix
  epoch, see :mod:`pipeline.workflow.plan`; :func:`track_segments`);
* the stamp-to-GPS conversion with the sensor's time offset (:func:`gps_times`; for the laser
  readings :func:`range_table`, the content of ``ranges.h5``) and the laser range at each frame
  (:func:`range_at`, :func:`frame_ranges`);
* the prior: the nominal mounting pose (:func:`nominal_pose`) as the loose prior of every
  segment start, the segment's first pose as the prior of its frames.

In each segment:

1. the first frame is searched whole (:func:`pipeline.leds.detect_spots`), its spots are
   matched to the LEDs without a prior (:func:`pipeline.correspond.assign_without_prior`, using
   the target geometry, the range and the nominal orientation; :func:`match_spots`);
2. every later frame is measured only in small windows around the previous frame's LED centres
   (:func:`pipeline.leds.detect_in_windows`), so window k is LED k; a frame in which a window
   loses its spot is searched whole again and matched with the segment's first pose as the
   prior (counted as ``full_searches``);
3. all frames of all segments are solved in one batched call (:func:`solve_segments`,
   :func:`pipeline.resection.solve_poses`), each with its segment's first pose as the prior.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, fields

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.correspond import assign_with_prior, assign_without_prior
from pipeline.interp import SegmentInterpolator
from pipeline.io.images import check_image_size  # the one size check; the steps take it from here
from pipeline.leds import Spots, detect_in_windows_batch, detect_spots
from pipeline.resection import PoseStatus, solve_poses
from pipeline.timebase import unix_ns_to_gps_s

log = logging.getLogger(__name__)


@dataclass
class FrameTable:
    """Per-frame results of one side, frames along axis 0 (see docs/processing.md)."""

    stamp_ns: np.ndarray  # (N,) int64, header.stamp as recorded
    t_gps_s: np.ndarray  # (N,) measurement time, GPS s of week, time_offset applied
    uv_px: np.ndarray  # (N, 3, 2) LED centres, NaN where not found
    peak_dn: np.ndarray  # (N, 3)
    size_px: np.ndarray  # (N, 3)
    saturated: np.ndarray  # (N, 3) bool
    n_spots: np.ndarray  # (N,) spots found in a full search (-1: windowed frame)
    n_rejected: np.ndarray  # (N,) spots found but not assigned to an LED
    full_search: np.ndarray  # (N,) bool
    range_m: np.ndarray  # (N,) range interpolated to the frame time, NaN if none
    range_sigma_m: np.ndarray  # (N,)
    q_cam_tgt: np.ndarray  # (N, 4) xyzw, NaN rows without pose
    t_cam_tgt: np.ndarray  # (N, 3)
    cov_cam_tgt: np.ndarray  # (N, 6, 6) in (t m, theta_cam rad)
    chi2: np.ndarray  # (N,)
    dof: np.ndarray  # (N,)
    n_iter: np.ndarray  # (N,)
    status: np.ndarray  # (N,) uint8 PoseStatus bits

    @classmethod
    def empty(cls) -> "FrameTable":
        z = np.zeros
        return cls(
            z(0, np.int64),
            z(0),
            z((0, 3, 2)),
            z((0, 3)),
            z((0, 3)),
            z((0, 3), bool),
            z(0, np.int64),
            z(0, np.int64),
            z(0, bool),
            z(0),
            z(0),
            z((0, 4)),
            z((0, 3)),
            z((0, 6, 6)),
            z(0),
            z(0, np.int64),
            z(0, np.int64),
            z(0, np.uint8),
        )

    def to_dict(self) -> dict:
        return {f.name: getattr(self, f.name) for f in fields(self)}

    @classmethod
    def from_dict(cls, d: dict) -> "FrameTable":
        return cls(**{f.name: np.asarray(d[f.name]) for f in fields(cls)})

    @classmethod
    def concat(cls, tables) -> "FrameTable":
        tables = list(tables)
        if not tables:
            return cls.empty()
        return cls(**{f.name: np.concatenate([getattr(t, f.name) for t in tables]) for f in fields(cls)})

    def __len__(self):
        return int(self.stamp_ns.size)


#: Frames with a saturated LED spot are solved with this many times the calibration's
#: centroid_sigma (docs/faults.md): the flat-topped spot's centre scatters ~3x more.
SATURATED_SIGMA_FACTOR = 4.0


def _repeat(pose, n: int):
    """A single pose ``(Rotation, t (3,))`` as the prior of n frames."""
    return Rotation.from_quat(np.tile(pose[0].as_quat(), (n, 1))), np.repeat(np.atleast_2d(pose[1]), n, 0)


def _take(spots: Spots, idx) -> tuple:
    """uv, peak, size, saturated of the spots assigned to LEDs 0..2 (idx -1 = none)."""
    idx = np.asarray(idx)
    ok = idx >= 0
    uv = np.full((3, 2), np.nan)
    peak = np.full(3, np.nan)
    size = np.full(3, np.nan)
    sat = np.zeros(3, bool)
    uv[ok] = spots.uv_px[idx[ok]]
    peak[ok] = spots.peak_dn[idx[ok]]
    size[ok] = spots.size_px[idx[ok]]
    sat[ok] = spots.saturated[idx[ok]]
    return uv, peak, size, sat


def match_spots(
    image,
    side,
    range_m: float,
    range_sigma_m: float,
    *,
    prior=None,
    nominal=None,
    prior_gate_m: float = 0.06,
    nominal_gate_m: float = 0.15,
):
    """A full search of one frame: its spots (:func:`pipeline.leds.detect_spots`) and which of
    them are LEDs 0, 1, 2 (:mod:`pipeline.correspond`).

    With a ``prior`` pose (the segment's first pose): gated assignment around it, the gate
    ``prior_gate_m`` at the target. Without: the triple search with the range (and the nominal
    orientation when a ``nominal`` pose is given); without a range either, gated assignment
    around the nominal pose (gate ``nominal_gate_m``). ``prior``, ``nominal``: ``(Rotation, t)``.

    Returns
    -------
    (Spots, pipeline.correspond.Correspondence)
    """
    cam, leds = side.camera, side.leds_tgt
    sp = detect_spots(image)
    if prior is None and (nominal is None or np.isfinite(range_m)):
        m = assign_without_prior(
            cam,
            side.laser,
            side.reflector,
            leds,
            sp.uv_px,
            range_m,
            sigma_px=side.centroid_sigma_px,
            sigma_range_m=range_sigma_m,
            nominal_R_cam_tgt=None if nominal is None else nominal[0],
        )
    elif prior is None:  # no range: gate around the nominal pose instead
        gate_px = max(cam.fx, cam.fy) * nominal_gate_m / float(np.linalg.norm(nominal[1]))
        m = assign_with_prior(cam, leds, sp.uv_px, nominal[0], nominal[1], gate_px=gate_px)
    else:
        gate_px = max(cam.fx, cam.fy) * prior_gate_m / float(np.linalg.norm(prior[1]))
        m = assign_with_prior(cam, leds, sp.uv_px, prior[0], prior[1], gate_px=gate_px)
    return sp, m


def track_windows(images, prev_uv, window_half_px: int):
    """One tracking step of :func:`measure_segment` over a batch of frames.

    The three LED windows of every frame, centred on ``prev_uv`` (3, 2), measured in one call.
    Returns ``(lead, spots, uv, found)``: the number of leading frames whose three spots were
    found and moved by at most half a window (to be taken as they are), the Spots (3 rows a
    frame), their centres (B, 3, 2) and whether all three were found in each frame.
    """
    sp = detect_in_windows_batch(images, prev_uv, window_half_px)
    b_uv = sp.uv_px.reshape(-1, 3, 2)
    found = sp.valid.reshape(-1, 3).all(axis=1)
    with np.errstate(invalid="ignore"):
        near = (np.abs(b_uv - prev_uv[None]) <= 0.5 * window_half_px).all(axis=(1, 2))
    take = found & near
    lead = take.size if take.all() else int(np.argmin(take))
    return lead, sp, b_uv, found


def measure_segment(
    frames,
    t_gps_s,
    range_m,
    range_sigma_m,
    side,
    *,
    nominal=None,
    window_half_px: int = 12,
    prior_gate_m: float = 0.06,
    nominal_gate_m: float = 0.15,
    solve: bool = True,
    track_batch: int = 8,
):
    """Measure one track segment.

    Parameters
    ----------
    frames : sequence of (stamp_ns, image) in stamp order
    t_gps_s : (N,) measurement times of the frames
    range_m, range_sigma_m : (N,) range at each frame time (NaN: none)
    side : SideCalibration
    nominal : optional (Rotation, t) rough mounting pose (:func:`nominal_pose`), the loose prior
        of the segment's first full search
    window_half_px : half size of the tracking windows, px
    prior_gate_m : how far (m, at the target) an LED may have moved since the pose used as the
        prior of a full search; sets the pixel gate of the assignment
    nominal_gate_m : the same for the nominal pose (wing flex away from the nominal)
    track_batch : frames whose tracking windows are measured in one vectorised call; their
        windows are centred on the centres of the frame before the batch (1: every frame's
        around its previous frame's)
    solve : False: return the LED measurements unsolved (a `DetectedSegment`), to solve the
        segments of a whole chunk in one batched call with :func:`solve_segments` (the same
        poses: the solver treats every frame on its own)

    Returns
    -------
    FrameTable (``solve=False``: DetectedSegment)
    """
    n = len(frames)
    if n == 0:
        return FrameTable.empty() if solve else DetectedSegment.empty()
    cam, leds = side.camera, side.leds_tgt
    uv = np.full((n, 3, 2), np.nan)
    peak = np.full((n, 3), np.nan)
    size = np.full((n, 3), np.nan)
    sat = np.zeros((n, 3), bool)
    n_spots = np.full(n, -1, np.int64)
    n_rej = np.zeros(n, np.int64)
    full = np.zeros(n, bool)
    last_pose = None  # (Rotation, t) of the last frame matched by a full search
    prev_uv = None
    i = 0
    while i < n:
        image = frames[i][1]
        check_image_size(None, None, frames[i][0], image, side)
        got = None
        if prev_uv is not None:
            # the windows of up to track_batch frames around the centres of the frame before
            # them, measured in one call; the leading frames whose three spots were found and
            # moved by at most half a window are taken, the first other frame is measured
            # again as the first of the next batch (windows around its own previous frame)
            j1 = min(i + max(int(track_batch), 1), n)
            imgs = [frames[j][1] for j in range(i, j1)]
            for j in range(i, j1):
                check_image_size(None, None, frames[j][0], frames[j][1], side)
            lead, sp, b_uv, found = track_windows(imgs, prev_uv, window_half_px)
            if lead:
                r = slice(0, 3 * lead)
                uv[i : i + lead] = b_uv[:lead]
                peak[i : i + lead] = sp.peak_dn[r].reshape(lead, 3)
                size[i : i + lead] = sp.size_px[r].reshape(lead, 3)
                sat[i : i + lead] = sp.saturated[r].reshape(lead, 3)
                i += lead
                prev_uv = uv[i - 1]
                continue
            if found[0]:  # frame i, windows around frame i-1: the per-frame criterion
                got = (b_uv[0], sp.peak_dn[:3], sp.size_px[:3], sp.saturated[:3])  # row k is LED k
        if got is None:
            sp, m = match_spots(
                image,
                side,
                range_m[i],
                range_sigma_m[i],
                prior=last_pose,
                nominal=nominal,
                prior_gate_m=prior_gate_m,
                nominal_gate_m=nominal_gate_m,
            )
            got = _take(sp, m.index)
            full[i] = True
            n_spots[i] = len(sp)
            n_rej[i] = m.n_rejected
            # the segment's prior: the first frame matched with all 3 LEDs AND a range (an
            # image-only P3P solution can be an exact wrong root; the range tells them apart)
            if last_pose is None and np.all(m.index >= 0) and np.isfinite(range_m[i]):
                one = solve_poses(
                    cam,
                    side.laser,
                    side.reflector,
                    leds,
                    got[0][None],
                    range_m[i : i + 1],
                    sigma_px=side.centroid_sigma_px,
                    sigma_range_m=range_sigma_m[i : i + 1],
                    prior=None if nominal is None else _repeat(nominal, 1),
                    n_threads=1,
                )
                if one.valid[0] and not one.status[0] & int(PoseStatus.AMBIGUOUS | PoseStatus.RANGE_OUTLIER):
                    last_pose = (one.R_cam_tgt[0], one.t_cam_tgt[0])
        uv[i], peak[i], size[i], sat[i] = got
        prev_uv = uv[i] if np.isfinite(uv[i]).all() else None
        i += 1
    if last_pose is None:
        last_pose = nominal
    seg = DetectedSegment(
        stamp_ns=np.array([f[0] for f in frames], np.int64),
        t_gps_s=np.asarray(t_gps_s, float),
        uv_px=uv,
        peak_dn=peak,
        size_px=size,
        saturated=sat,
        n_spots=n_spots,
        n_rejected=n_rej,
        full_search=full,
        range_m=np.asarray(range_m, float),
        range_sigma_m=np.asarray(range_sigma_m, float),
        prior=last_pose,
    )
    return solve_segments([seg], side)[0] if solve else seg


@dataclass
class DetectedSegment:
    """LED measurements of one track segment before the pose solve (see FrameTable), and the
    prior of its solve: the segment's first matched pose, else the nominal pose, else None."""

    stamp_ns: np.ndarray
    t_gps_s: np.ndarray
    uv_px: np.ndarray
    peak_dn: np.ndarray
    size_px: np.ndarray
    saturated: np.ndarray
    n_spots: np.ndarray
    n_rejected: np.ndarray
    full_search: np.ndarray
    range_m: np.ndarray
    range_sigma_m: np.ndarray
    prior: tuple | None

    @classmethod
    def empty(cls) -> "DetectedSegment":
        e = FrameTable.empty()
        return cls(**{f.name: getattr(e, f.name) for f in fields(cls) if f.name != "prior"}, prior=None)

    def __len__(self):
        return int(self.stamp_ns.size)


def solve_segments(segments, side) -> list:
    """Poses of several track segments in one batched :func:`pipeline.resection.solve_poses` call.

    Each frame is solved with its own segment's prior (frames of a segment without one have no
    prior), so the result equals solving each segment alone; one call for a chunk's segments
    instead of one per segment saves the solver's fixed cost per call (docs/performance.md).

    Returns
    -------
    list of FrameTable, one per segment
    """
    segments = [s for s in segments]
    out = [FrameTable.empty() for _ in segments]
    keep = [i for i, s in enumerate(segments) if len(s)]
    if not keep:
        return out
    cam, leds = side.camera, side.leds_tgt
    segs = [segments[i] for i in keep]
    cat = {
        f.name: np.concatenate([getattr(s, f.name) for s in segs]) for f in fields(DetectedSegment) if f.name != "prior"
    }
    n = cat["stamp_ns"].size
    prior = None
    if any(s.prior is not None for s in segs):
        q = np.concatenate(
            [np.tile(s.prior[0].as_quat() if s.prior is not None else [0.0, 0.0, 0.0, 1.0], (len(s), 1)) for s in segs]
        )
        t = np.concatenate(
            [
                np.repeat(np.atleast_2d(s.prior[1]) if s.prior is not None else np.full((1, 3), np.nan), len(s), 0)
                for s in segs
            ]
        )
        prior = (Rotation.from_quat(q), t)
    # a saturated spot is centred on its flat top: unbiased but less precise than the
    # calibration's centroid_sigma (docs/leds.md: < 0.1 px for a spot 6x over the ceiling)
    sigma_px = np.where(cat["saturated"].any(axis=1), SATURATED_SIGMA_FACTOR, 1.0) * side.centroid_sigma_px
    sol = solve_poses(
        cam,
        side.laser,
        side.reflector,
        leds,
        cat["uv_px"],
        cat["range_m"],
        sigma_px=sigma_px,
        sigma_range_m=cat["range_sigma_m"],
        prior=prior,
        n_threads=1,
    )
    q = sol.R_cam_tgt.as_quat()
    q[~sol.valid] = np.nan
    t = np.where(sol.valid[:, None], sol.t_cam_tgt, np.nan)
    table = FrameTable(
        **cat,
        q_cam_tgt=q,
        t_cam_tgt=t,
        cov_cam_tgt=np.where(sol.valid[:, None, None], sol.cov, np.nan),
        chi2=sol.chi2,
        dof=np.asarray(sol.dof, np.int64),
        n_iter=np.asarray(sol.n_iter, np.int64),
        status=np.asarray(sol.status, np.uint8),
    )
    a = 0
    for i, s in zip(keep, segs):
        out[i] = FrameTable(**{f.name: getattr(table, f.name)[a : a + len(s)] for f in fields(FrameTable)})
        a += len(s)
    assert a == n
    return out


#: A laser reading is an outlier when it is more than this many sigmas from the cubic
#: through its 4 nearest accepted neighbours (false alarms ~2e-9 per reading for Gaussian noise)...
RANGE_OUTLIER_K = 6.0
#: ... and also more than this many sigmas from the quadratic extrapolations of the 3 readings
#: before it and of the 3 after it (so the neighbours of a spike, which it drags away from
#: their two-sided prediction, are not rejected with it).
RANGE_OUTLIER_K_SIDE = 2.5
#: At most this many rounds of rejection (each round tests again without the readings rejected).
RANGE_OUTLIER_ROUNDS = 20


def _lagrange_weights(dt_nodes):
    """Weights (M, K) of the polynomial through K nodes at offsets ``dt_nodes`` (M, K), at 0."""
    K = dt_nodes.shape[1]
    w = np.ones_like(dt_nodes)
    for j in range(K):
        for k in range(K):
            if j != k:
                w[:, j] *= (0.0 - dt_nodes[:, k]) / (dt_nodes[:, j] - dt_nodes[:, k])
    return w


def range_outliers(
    t_s,
    range_m,
    valid,
    sigma_m: float,
    max_gap_s: float,
    *,
    k_sigma: float = RANGE_OUTLIER_K,
    k_side: float = RANGE_OUTLIER_K_SIDE,
    rounds: int = RANGE_OUTLIER_ROUNDS,
):
    """Laser readings inconsistent with their neighbours (spikes), found before interpolation.

    A spike in one reading would otherwise leak into the cubic-interpolated ranges of the
    frames around it (spline weights 1, -0.27, 0.07, ... per reading), where the solver's
    per-frame range gate sees only part of it. Within runs of accepted readings no more than
    ``max_gap_s`` apart (the interpolation's own gap limit), each reading ``r_i`` is compared
    with three predictions from its accepted neighbours:

    * two-sided: the cubic through the 2 readings before and the 2 after (1 and 3 next to a
      run end); residual standard deviation ``s sqrt(1 + sum w^2)``, ~1.39 s on a uniform grid;
    * left / right: the quadratic through the 3 readings before / after it, extrapolated;
      ~4.5 s.

    It is a candidate when the two-sided residual exceeds ``k_sigma`` and each available
    one-sided residual exceeds ``k_side`` (in their own sigmas); near a run end, where a
    side is missing, the available tests decide, and a run end has only its one-sided test,
    against ``k_sigma``. A reading next to a spike is pulled off by the two-sided and one
    one-sided prediction, but the prediction from its other side is clean, so it is not a
    candidate. Of candidates within 3 readings of each other only the worst is rejected in a
    round (a spike drags the predictions of its neighbours), and a run end only once no
    interior candidate is that close; pairs and bursts of 3 outliers go in two rounds.
    Clusters of outliers can take a good neighbour with them (harmless: the interpolation
    bridges it); isolated spikes above the sensitivity are always found.
    ``s`` is the larger of the calibration's ``sigma_m`` and the robust (MAD) spread of the
    two-sided residuals, so data noisier than calibrated are not thinned out. Rounds repeat
    without the readings rejected until none is. Sensitivity for an isolated spike: about
    ``max(k_sigma 1.39, k_side 4.5) s`` = 11 s (1.1 mm for s = 0.1 mm). The predictions'
    own error on smooth motion, e.g. amplitude A at angular frequency w sampled every h, is
    ``A (w h)^4 / 6`` (two-sided) and ``A (w h)^3`` (one-sided): 0.02 mm and 0.19 mm for
    1 mm at 9 Hz sampled at 100 Hz. Runs of fewer than 5 readings are not tested.

    Parameters
    ----------
    t_s : (N,) increasing reading times, s
    range_m : (N,) readings, m
    valid : (N,) bool, readings the reader accepted (finite, within [min_range, max_range])
    sigma_m : calibrated range noise, m
    max_gap_s : runs are split where readings are more than this apart, s

    Returns
    -------
    (N,) bool, True for rejected readings (always False where ``valid`` is False)
    """
    t_s = np.asarray(t_s, float)
    r = np.asarray(range_m, float)
    out = np.zeros(t_s.shape, bool)
    s_eff = None
    for _ in range(rounds):
        acc = np.flatnonzero(np.asarray(valid, bool) & ~out)
        if acc.size < 5:
            break
        ta, ra = t_s[acc], r[acc]
        brk = np.concatenate([[True], np.diff(ta) > max_gap_s])
        run = np.cumsum(brk) - 1
        start = np.flatnonzero(brk)
        length = np.diff(np.concatenate([start, [acc.size]]))[run]
        pos = np.arange(acc.size) - start[run]
        long_run = length >= 5

        def z_of(i, off):
            nodes = i[:, None] + off
            w = _lagrange_weights(ta[nodes] - ta[i][:, None])
            res = ra[i] - np.einsum("mk,mk->m", w, ra[nodes])
            return res, np.sqrt(1.0 + np.sum(w * w, axis=1))

        # two-sided cubic
        i2 = np.flatnonzero(long_run & (pos >= 1) & (pos <= length - 2))
        off = np.tile(np.array([-2, -1, 1, 2]), (i2.size, 1))
        off[pos[i2] == 1] = [-1, 1, 2, 3]
        off[pos[i2] == length[i2] - 2] = [-3, -2, -1, 1]
        res2, sc2 = z_of(i2, off)
        if s_eff is None:  # the clean data's spread, fixed after the first round
            s_eff = max(float(sigma_m), 1.4826 * float(np.median(np.abs(res2) / sc2)) if i2.size else 0.0)
        z2 = np.full(acc.size, np.nan)
        z2[i2] = np.abs(res2) / (sc2 * s_eff)
        zs = []
        for sel, o in ((pos >= 3, [-1, -2, -3]), (pos <= length - 4, [1, 2, 3])):
            i1 = np.flatnonzero(long_run & sel)
            res1, sc1 = z_of(i1, np.tile(np.array(o), (i1.size, 1)))
            z1 = np.full(acc.size, np.nan)
            z1[i1] = np.abs(res1) / (sc1 * s_eff)
            zs.append(z1)
        zl, zr = zs
        with np.errstate(invalid="ignore"):
            side_ok = (np.isnan(zl) | (zl > k_side)) & (np.isnan(zr) | (zr > k_side))
            cand = np.where(
                np.isfinite(z2),
                (z2 > k_sigma) & side_ok,
                long_run
                & (np.isfinite(zl) | np.isfinite(zr))
                & (np.isnan(zl) | (zl > k_sigma))
                & (np.isnan(zr) | (zr > k_sigma)),
            )
        if not cand.any():
            break
        # of candidates within 3 readings of each other (the reach of the stencils) the worst
        # first; a run end only when no interior candidate is that close (an outlier next to
        # it drags its one-sided prediction with weight 3)
        interior = np.isfinite(z2)
        key = np.where(cand, np.where(interior, z2, np.fmax(zl, zr)), 0.0)
        top = np.where(interior, key, 0.0)
        near_interior = np.zeros(acc.size, bool)
        for d in (-3, -2, -1, 1, 2, 3):
            j = np.clip(np.arange(acc.size) + d, 0, acc.size - 1)
            same = run[j] == run
            top = np.maximum(top, np.where(same & interior[j], key[j], 0.0))
            near_interior |= same & cand[j] & interior[j]
        bad = cand & np.where(interior, key >= top, ~near_interior)
        out[acc[bad]] = True
    return out


def nominal_pose(frames, range_m, range_sigma_m, side, *, cluster_rad: float = 0.05):
    """Rough mounting pose ``T_cam_tgt`` of one side from frames sampled across the flight.

    Each sampled frame is searched whole and matched without a prior; of the poses found, the
    largest cluster (rotations within ``cluster_rad`` of each other) wins, ties broken by the
    lower median chi2. The result is the loose prior of every track-segment start: it rules out
    P3P roots and glint triples far from the mounting orientation (``nominal_tol_rad`` in
    :func:`pipeline.correspond.assign_without_prior`), independently of where chunks begin.

    ``range_m``, ``range_sigma_m``: the range at each frame (:func:`frame_ranges`).

    Returns
    -------
    (Rotation, t (3,)) or None, and a dict of diagnostics
    """
    cam = side.camera
    uv, rng, rs = [], [], []
    for i, (_, image) in enumerate(frames):
        _, m = match_spots(image, side, range_m[i], range_sigma_m[i])  # no prior, no nominal
        if np.all(m.index >= 0) and not m.ambiguous:
            uv.append(m.uv_px)
            rng.append(range_m[i])
            rs.append(range_sigma_m[i])
    info = {"sampled": len(frames), "matched": len(uv)}
    if not uv and not np.isfinite(np.asarray(range_m, float)).any():
        # no valid range on this side at all (a dead laser): the LEDs are identified from the
        # images alone (docs/faults.md); frames are then solved image-only (RANGE_MISSING)
        return nominal_pose_from_images(frames, side, cluster_rad=cluster_rad, info=info)
    if not uv:
        return None, info
    sol = solve_poses(
        cam,
        side.laser,
        side.reflector,
        side.leds_tgt,
        np.array(uv),
        np.array(rng),
        sigma_px=side.centroid_sigma_px,
        sigma_range_m=np.array(rs),
        n_threads=1,
    )
    ok = sol.valid & ((sol.status & int(PoseStatus.AMBIGUOUS)) == 0)
    if not ok.any():
        return None, info
    R = sol.R_cam_tgt[np.flatnonzero(ok)]
    t = sol.t_cam_tgt[ok]
    chi2 = sol.chi2[ok]
    q = R.as_quat()
    ang = 2.0 * np.arccos(np.clip(np.abs(q @ q.T), 0.0, 1.0))  # pairwise rotation angles
    members = ang <= cluster_rad
    count = members.sum(1)
    score = [(-int(count[i]), float(np.median(chi2[members[i]])), i) for i in range(len(R))]
    best = min(score)[2]
    info.update(cluster_size=int(count[best]), poses=int(len(R)))
    return (R[best], t[best]), info


#: Image-only LED identification (a side without any valid range): the reflector plate faces its
#: laser, so of the candidate poses (ordered spot triples x P3P roots) the one whose plate the
#: beam meets most directly is taken, when its incidence is within this angle of the normal ...
IMAGE_ONLY_MAX_INCIDENCE_RAD = np.radians(15.0)
#: ... and every other candidate's incidence is at least this much farther from the normal
#: (otherwise the frame is not used: the identification would be a guess).
IMAGE_ONLY_INCIDENCE_MARGIN_RAD = np.radians(15.0)


def image_only_candidate(spots_uv_px, side):
    """The LED identification and pose of one frame from the image alone, or None.

    Every ordered triple of up to 8 spots and every P3P root (all fit the image exactly: without
    a range nothing in the image tells them apart) is a candidate; candidates with an LED behind
    the camera or the plate facing away from the beam are dropped, and the one whose plate the
    beam meets most directly is returned when it is unambiguous (see
    :data:`IMAGE_ONLY_MAX_INCIDENCE_RAD`, :data:`IMAGE_ONLY_INCIDENCE_MARGIN_RAD`).

    Returns
    -------
    (uv (3, 2), R_cam_tgt Rotation, t_cam_tgt (3,), incidence_rad) or None
    """
    import itertools

    from pipeline.resection import p3p_roots

    spots = np.asarray(spots_uv_px, float).reshape(-1, 2)
    spots = spots[np.all(np.isfinite(spots), axis=1)][:8]
    if len(spots) < 3:
        return None
    trip = np.array(list(itertools.permutations(range(len(spots)), 3)), int)
    uv = spots[trip]
    R, t, valid = p3p_roots(side.camera, side.leds_tgt, uv)
    n_cam = np.einsum("nrij,j->nri", R, np.asarray(side.reflector.normal, float))
    d = np.asarray(side.laser.direction, float)
    cos = np.einsum("nri,i->nr", n_cam, d)
    # the beam must meet the plate from its front (the plate normal against the beam) or back;
    # either way the incidence is arccos |n . d|
    inc = np.where(valid, np.arccos(np.clip(np.abs(cos), 0.0, 1.0)), np.inf)
    order = np.argsort(inc, axis=None)
    best = np.unravel_index(order[0], inc.shape)
    if not np.isfinite(inc[best]) or inc[best] > IMAGE_ONLY_MAX_INCIDENCE_RAD:
        return None
    # the runner-up must be clearly worse, unless it is the same pose (refinement duplicates)
    Rb, tb = R[best], t[best]
    for k in order[1:]:
        j = np.unravel_index(k, inc.shape)
        if not np.isfinite(inc[j]):
            break
        same = np.linalg.norm(t[j] - tb) < 1e-3 and np.allclose(R[j], Rb, atol=1e-3)
        if same:
            continue
        if inc[j] - inc[best] < IMAGE_ONLY_INCIDENCE_MARGIN_RAD:
            return None
        break
    return uv[best[0]], Rotation.from_matrix(Rb), tb, float(inc[best])


def nominal_pose_from_images(frames, side, *, cluster_rad: float = 0.05, info=None):
    """:func:`nominal_pose` for a side without any valid range: the LEDs identified by
    :func:`image_only_candidate` in each sampled frame, the largest rotation cluster kept.

    Returns
    -------
    (Rotation, t (3,)) or None, and a dict of diagnostics (``image_only``: True)
    """
    info = dict(info or {}, image_only=True)
    Rs, ts = [], []
    for _, image in frames:
        got = image_only_candidate(detect_spots(image).uv_px, side)
        if got is not None:
            Rs.append(got[1])
            ts.append(got[2])
    info["matched"] = len(Rs)
    if not Rs:
        return None, info
    R = Rotation.concatenate(Rs)
    q = R.as_quat()
    ang = 2.0 * np.arccos(np.clip(np.abs(q @ q.T), 0.0, 1.0))
    count = (ang <= cluster_rad).sum(1)
    best = int(np.argmax(count))
    info.update(cluster_size=int(count[best]), poses=len(Rs))
    if count[best] < max(3, (len(Rs) + 1) // 2):  # no majority: do not guess
        return None, info
    return (R[best], np.asarray(ts[best], float)), info


# ------------------------------------------------------------------ the range at each frame


def range_at(ranges: dict, t_gps_s, sigma_m: float, max_gap_s: float):
    """Laser range at the frame times: cubic spline of the valid readings within gaps.

    Readings rejected as outliers (:func:`range_outliers`, step ``decode_ranges``) are left out like
    invalid ones. ``ranges``: the ``ranges.h5`` of the side, as read.
    """
    ok = ranges["/valid"] & ~ranges.get("/outlier", np.zeros_like(ranges["/valid"]))
    it = SegmentInterpolator(ranges["/t_gps_s"][ok], ranges["/range_m"][ok][:, None], max_gap_s=max_gap_s)
    r, _, inside = it(t_gps_s)
    var = it.propagate_cov(t_gps_s, np.full((int(ok.sum()), 1, 1), sigma_m**2))
    return r[:, 0], np.sqrt(var[:, 0, 0])


def gps_times(stamp_ns, gps_week: int, leap_seconds: int, offset_s: float) -> np.ndarray:
    """Measurement times, GPS seconds of week: header stamps (Unix ns) converted with the flight's
    GPS week and leap seconds, plus the sensor's calibrated ``time_offset`` (ICD section 3)."""
    return unix_ns_to_gps_s(np.asarray(stamp_ns, np.int64), gps_week, leap_seconds) + offset_s


def range_table(stamp_ns, range_m, valid, side, *, gps_week: int, leap_seconds: int, max_gap_s: float) -> dict:
    """The laser readings of one side as :func:`range_at` takes them (the content of ``ranges.h5``,
    step ``decode_ranges``): ``/stamp_ns``, ``/t_gps_s`` (:func:`gps_times` with the laser's
    time offset), ``/range_m``, ``/valid`` and ``/outlier`` (:func:`range_outliers`, spikes
    rejected before the readings are interpolated to the frame times)."""
    stamp_ns = np.asarray(stamp_ns, np.int64)
    t = gps_times(stamp_ns, gps_week, leap_seconds, side.laser_time_offset_s)
    outlier = range_outliers(t, range_m, valid, side.laser.sigma, max_gap_s)
    return {
        "/stamp_ns": stamp_ns,
        "/t_gps_s": t,
        "/range_m": np.asarray(range_m, float),
        "/valid": np.asarray(valid, bool),
        "/outlier": outlier,
    }


def frame_ranges(stamp_ns, side, ranges: dict, *, gps_week: int, leap_seconds: int, max_gap_s: float):
    """Times of frames (:func:`gps_times` with the camera's time offset) and the laser range and
    its sigma at each (:func:`range_at`). Returns ``(t_gps_s, range_m, range_sigma_m)``."""
    t = gps_times(stamp_ns, gps_week, leap_seconds, side.camera_time_offset_s)
    r, rs = range_at(ranges, t, side.laser.sigma, max_gap_s)
    return t, r, rs


def nominal_arrays(pose):
    """``(q_cam_tgt (4,), t_cam_tgt (3,))`` of a nominal pose, NaN for None (``nominal.h5``)."""
    if pose is None:
        return np.full(4, np.nan), np.full(3, np.nan)
    return pose[0].as_quat(), np.asarray(pose[1], float)


def nominal_from_arrays(q_cam_tgt, t_cam_tgt):
    """The nominal pose ``(Rotation, t)`` of :func:`nominal_arrays`' arrays, or None."""
    if not np.all(np.isfinite(q_cam_tgt)):
        return None
    return Rotation.from_quat(q_cam_tgt), np.asarray(t_cam_tgt, float)


def track_segments(frames, reset_ns: int, check=None):
    """The frames ``(stamp_ns, image)``, in stamp order, grouped into track segments: lists of
    the frames with the same ``stamp_ns // reset_ns`` (a grid aligned to the Unix epoch, so a
    frame's segment does not depend on where a chunk begins). ``check(stamp_ns, image)`` sees
    every frame as it is read (the size check)."""
    seg, key = [], None
    for stamp_ns, image in frames:
        if check is not None:
            check(stamp_ns, image)
        k = int(stamp_ns) // int(reset_ns)
        if k != key and seg:
            yield seg
            seg = []
        key = k
        seg.append((stamp_ns, image))
    if seg:
        yield seg


def detect_frames(
    frames,
    side,
    ranges: dict,
    *,
    gps_week: int,
    leap_seconds: int,
    reset_ns: int,
    range_max_gap_s: float,
    nominal=None,
    check_size=None,
    progress=None,
) -> list:
    """LED centres of every frame, per track segment, before the pose solve (:func:`measure_frames`
    without its last step). Returns a list of :class:`DetectedSegment`.

    Parameters
    ----------
    frames : iterable of ``(stamp_ns, image)`` in stamp order (e.g. :func:`pipeline.io.bags.
        iter_images`; consumed once: an exception it raises, such as ``ReorderOverflow``,
        passes through, and the caller may read the frames again and call this again)
    side : SideCalibration
    ranges : the side's laser readings (:func:`range_table`, ``ranges.h5`` as read)
    gps_week, leap_seconds : the flight's time base (stamps are Unix ns)
    reset_ns : length of a track segment, ns (``processing.track_reset_s``)
    range_max_gap_s : the range is not interpolated across larger gaps between readings
    nominal : ``(Rotation, t)`` rough mounting pose (:func:`nominal_pose`) or None
    check_size : ``check(stamp_ns, image)`` of every frame; default :func:`check_image_size`
        with placeholder names (the DAG passes one naming the bags, topic and calibration file)
    progress : optional ``progress(n_frames_done)``, called after each segment's detection
    """
    if check_size is None:

        def check_size(stamp_ns, image):
            check_image_size(["<frames>"], "<image topic>", stamp_ns, image, side, "<calibration>")

    out, n_done = [], 0
    for seg in track_segments(frames, reset_ns, check_size):
        t, r, rs = frame_ranges(
            np.array([f[0] for f in seg], np.int64),
            side,
            ranges,
            gps_week=gps_week,
            leap_seconds=leap_seconds,
            max_gap_s=range_max_gap_s,
        )
        out.append(measure_segment(seg, t, r, rs, side, nominal=nominal, solve=False))
        n_done += len(seg)
        if progress is not None:
            progress(n_done)
    return out


def measure_frames(frames, side, ranges: dict, **kw) -> FrameTable:
    """The measurement engine: every frame of one side measured, in one table: the LED centres
    of :func:`detect_frames` (its arguments, keywords included), then every segment's frames
    solved in one batched call (the same poses as one call per segment, :func:`solve_segments`).

    Returns a FrameTable, frames in the order given."""
    return FrameTable.concat(solve_segments(detect_frames(frames, side, ranges, **kw), side))
