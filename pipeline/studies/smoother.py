"""The continuous-time estimator against per-frame interpolation (issue 11).

    python -m pipeline.studies.smoother --out docs/figures [--quick]

Flights are simulated at the measurement level: the simulator's geometry and wing motion
(:mod:`pipeline.sim.flight`: the scenario's modes, cameras, laser, the demo's defaults), LED centres
with Gaussian noise of the calibration's ``centroid_sigma`` (the rendered spots reach that bound,
``docs/leds.md``), laser readings with their noise, each frame solved by the pipeline's own
:func:`pipeline.resection.solve_poses` with the range interpolated to its time
(:func:`pipeline.measure.range_at`) and chained to the body frame, exactly as the DAG's
``measure_frames`` and ``chain_frames`` do, but without rendering and detecting images (so that
a study of dozens of flights takes minutes). An occlusion gives frames without LEDs (no pose,
``TOO_FEW_LEDS``); a silent laser gives no readings in its window.

Each flight's products are computed by :func:`pipeline.products.baseline_at` at the pulses with
three estimators of each side's motion:

* ``per_frame``: today's cubic interpolation of the per-frame poses (gap limit ``max_gap_s``);
* ``smoother``: :mod:`pipeline.smoother` with the motion model fitted to the flight;
* ``bound``: the same smoother given the simulator's true motion parameters (mode frequencies,
  each channel's mode amplitudes, no damping, no slow term): what knowing the motion model
  exactly would give.

and compared with the truth: RMS length and roll errors, their RMS error/sigma, the share of
valid pulses, and the same inside the gap of the gap flights.
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.chain import chain_to_body
from pipeline.camera import laser_range, project
from pipeline.evaluate import ARCSEC
from pipeline.frames import R_ned_body
from pipeline.measure import range_at
from pipeline.products import AntennaTrack, PosInterpolator, SigmaPolicy, baseline_at
from pipeline.resection import PoseStatus, UNUSABLE, solve_poses
from pipeline.sim.flight import DEFAULTS, SIDES, _grid, antenna_in_body, build_sides, merge, target_in_camera
from pipeline.sim.kinematics import Aircraft, Mode
from pipeline.timebase import GPS_EPOCH_UNIX_S, SECONDS_PER_WEEK, leap_seconds_for
from pipeline import smoother as sm

#: the processing defaults the study uses (flight.schema.json's defaults)
MAX_GAP_S = 0.05
RANGE_MAX_GAP_S = 0.05
POLICY = SigmaPolicy(max_length_sigma_m=5e-4, max_roll_sigma_rad=1e-5)


@dataclass
class Flight:
    """A measurement-level simulated flight: per side its frames / ranges tables (as
    ``frames.h5`` / ``ranges.h5``), its calibration and the true motion; the POS, the pulses
    and the truth at the pulses."""

    sc: dict
    cal: dict
    frames: dict
    ranges: dict
    sides: dict
    t0_gps_s: float
    pos: object
    t_pulse: np.ndarray
    truth: dict
    gaps: dict = field(default_factory=dict)   # side -> (kind, t_start, t_stop)


def _sbet_like(aircraft: Aircraft, t):
    """What :class:`pipeline.products.PosInterpolator` reads of an SBET, from the true aircraft."""
    _, lat, lon, alt, roll, pitch, heading = aircraft.state(t)
    return SimpleNamespace(t_gps_s=t, lat_rad=lat, lon_rad=lon, alt_m=alt,
                           R_ned_body=lambda: R_ned_body(roll, pitch, heading))


def simulate(sc: dict, *, occlusion=None, laser_silent=None) -> Flight:
    """A flight of scenario ``sc`` (:data:`pipeline.sim.flight.DEFAULTS` merged with it) at the
    measurement level (module docstring). ``occlusion`` / ``laser_silent``: ``(side, t_start_s,
    length_s)`` from the flight's start: all LEDs of that side hidden / its laser silent."""
    sc = merge(DEFAULTS, sc)
    rng = np.random.default_rng(int(sc["seed"]))
    leap = leap_seconds_for(__import__("datetime").date.fromisoformat(sc["start_utc"][:10]))
    import datetime as dt
    start = dt.datetime.fromisoformat(sc["start_utc"]).replace(tzinfo=dt.timezone.utc)
    gps_abs = start.timestamp() + leap - GPS_EPOCH_UNIX_S
    t0 = gps_abs - (gps_abs // SECONDS_PER_WEEK) * SECONDS_PER_WEEK
    dur = float(sc["duration_s"])
    ac = sc["aircraft"]
    aircraft = Aircraft(np.deg2rad(ac["lat_deg"]), np.deg2rad(ac["lon_deg"]), float(ac["alt_m"]),
                        np.deg2rad(ac["heading_deg"]), float(ac["speed_mps"]), t0,
                        tuple(Mode(float(m["freq_hz"]), tuple(m["translation_m"]), tuple(m["rotation_rad"]))
                              for m in ac["turbulence"]))
    sides = build_sides(sc, rng)
    cam_c, las_c = sc["camera"], sc["laser"]
    frames, ranges, cal, gaps = {}, {}, {}, {}
    for side in SIDES:
        s, sd = sides[side], sc["sides"][side]
        c = s.calib
        cal[side] = c
        tf = _grid(t0, t0 + dur, cam_c["rate_hz"], sd["camera_phase_s"], cam_c["jitter_s"], rng)
        R_ct, t_ct = target_in_camera(s, tf, t0)
        uv = project(c.camera, np.einsum("nij,kj->nki", R_ct.as_matrix(), c.leds_tgt) + t_ct[:, None, :])
        uv = uv + rng.normal(0.0, c.centroid_sigma_px, uv.shape)
        tl = _grid(t0, t0 + dur, las_c["rate_hz"], sd["laser_phase_s"], 0.0, rng)
        R_r, t_r = target_in_camera(s, tl, t0)
        r_true, _ = laser_range(c.laser, c.reflector, R_r, t_r)
        r = r_true + rng.normal(0.0, c.laser.sigma, r_true.size)
        keep_l = np.ones(tl.size, bool)
        if occlusion is not None and occlusion[0] == side:
            a = t0 + occlusion[1]
            uv[(tf >= a) & (tf < a + occlusion[2])] = np.nan
            gaps[side] = ("occlusion", a, a + occlusion[2])
        if laser_silent is not None and laser_silent[0] == side:
            a = t0 + laser_silent[1]
            keep_l = ~((tl >= a) & (tl < a + laser_silent[2]))
            gaps[side] = ("laser_silent", a, a + laser_silent[2])
        tl, r = tl[keep_l], r[keep_l]
        rg = {"/t_gps_s": tl, "/range_m": r, "/valid": np.ones(tl.size, bool), "/outlier": np.zeros(tl.size, bool)}
        rm, rs = range_at(rg, tf, c.laser.sigma, RANGE_MAX_GAP_S)
        sol = solve_poses(c.camera, c.laser, c.reflector, c.leds_tgt, uv, rm, sigma_px=c.centroid_sigma_px,
                          sigma_range_m=np.where(np.isfinite(rs), rs, c.laser.sigma), prior=(R_ct, t_ct),
                          n_threads=1)
        ok = sol.valid
        q = np.where(ok[:, None], sol.R_cam_tgt.as_quat(), np.nan)
        t = np.where(ok[:, None], sol.t_cam_tgt, np.nan)
        cov = np.where(ok[:, None, None], sol.cov, np.nan)
        R = Rotation.from_quat(np.where(ok[:, None], q, [0, 0, 0, 1]))
        p, R_ba, cb = chain_to_body(c.R_body_cam, c.t_body_cam, R, np.nan_to_num(t), c.R_tgt_ant, c.t_tgt_ant,
                                    np.nan_to_num(cov))
        qb = R_ba.as_quat()
        p[~ok], qb[~ok], cb[~ok] = np.nan, np.nan, np.nan
        frames[side] = {"/t_gps_s": tf, "/uv_px": uv, "/q_cam_tgt": q, "/t_cam_tgt": t, "/cov_cam_tgt": cov,
                        "/status": np.asarray(sol.status, np.uint8), "/ok": ok,
                        "/saturated": np.zeros((tf.size, 3), bool), "/range_m": rm, "/range_sigma_m": rs,
                        "/p_body_ant": p, "/q_body_ant": qb, "/cov_body_ant": cb}
        ranges[side] = rg
    rm_ = float(sc["radar"]["margin_s"])
    t_pulse = t0 + rm_ + np.arange(int(np.floor((dur - 2 * rm_) * sc["radar"]["prf_hz"]))) / sc["radar"]["prf_hz"]
    pm = float(sc["pos"]["margin_s"])
    t_pos = t0 - pm + np.arange(int(round((dur + 2 * pm) * sc["pos"]["rate_hz"])) + 1) / sc["pos"]["rate_hz"]
    pos = PosInterpolator(_sbet_like(aircraft, t_pos), 0.05)
    truth = true_baseline(aircraft, sides, t0, t_pulse)
    return Flight(sc, cal, frames, ranges, sides, t0, pos, t_pulse, truth, gaps)


def true_baseline(aircraft, sides, t0, t_pulse) -> dict:
    """True length and roll angle at the pulses (as :func:`pipeline.sim.flight.write_truth`)."""
    _, lat, lon, alt, roll, pitch, heading = aircraft.state(t_pulse)
    p = {k: antenna_in_body(sides[s], t_pulse, t0)[1] for k, s in ((1, "ant1"), (2, "ant2"))}
    B_ned = R_ned_body(roll, pitch, heading).apply(p[2] - p[1])
    b_cross = -np.sin(heading) * B_ned[:, 0] + np.cos(heading) * B_ned[:, 1]
    return {"length": np.linalg.norm(B_ned, axis=1), "roll": np.arctan2(-B_ned[:, 2], b_cross)}


def track_of(frames: dict) -> AntennaTrack:
    """A side's per-frame :class:`AntennaTrack` from its frames table (as the products load it)."""
    ok = frames["/ok"]
    st = frames["/status"][ok]
    return AntennaTrack(t_gps_s=frames["/t_gps_s"][ok], p_body_ant=frames["/p_body_ant"][ok],
                        R_body_ant=Rotation.from_quat(frames["/q_body_ant"][ok]) if ok.any() else None,
                        cov_body_ant=frames["/cov_body_ant"][ok], status=st,
                        t_dropped_gps_s=frames["/t_gps_s"][~ok],
                        range_not_used=(st & int(PoseStatus.RANGE_MISSING | PoseStatus.RANGE_OUTLIER)) != 0,
                        ambiguous=(st & int(PoseStatus.AMBIGUOUS)) != 0,
                        saturated=frames["/saturated"][ok].any(axis=1))


def true_model(fl: Flight, side: str, basis) -> sm.MotionModel:
    """The motion model of a side from the simulator's truth: its modes' frequencies, each
    channel's variance of each mode (from the mode's motion in ``cam``), no damping, a tiny
    slow term (the offset of the mean pose)."""
    R_nom, t_nom, M, M_inv, gain = basis
    s = fl.sides[side]
    R_cam_body = s.calib.R_body_cam.inv()
    freqs, var = [], []
    for m in s.wing.modes:
        # a mode moves the target by translation_m and rotation_rad (body) times sin(w t + phase)
        y = np.concatenate([R_cam_body.apply(np.asarray(m.translation_m)), R_cam_body.apply(np.asarray(m.rotation_rad))])
        freqs.append(m.freq_hz)
        var.append(0.5 * (M @ y) ** 2)
    order = np.argsort(freqs)
    var = np.maximum(np.array(var)[order].T, 1e-8)
    K = len(freqs)
    return sm.MotionModel(R_nom, t_nom, M, M_inv, gain, np.array(freqs)[order], np.full((6, K), sm.ZETA_MIN),
                          var, np.full(6, 100.0), np.full(6, 1e5), {"bound": True})


def samplers(fl: Flight, estimator: str):
    """Both sides' samplers of ``estimator`` (``per_frame``, ``smoother`` or ``bound``)."""
    out, info = [], {}
    for side in SIDES:
        tr = track_of(fl.frames[side])
        if estimator == "per_frame":
            out.append(tr)
            continue
        model = None
        if estimator == "bound":
            _, basis, _ = sm.side_data(fl.cal[side], fl.frames[side], fl.ranges[side])
            model = true_model(fl, side, basis)
        try:
            s = sm.smooth_side(fl.cal[side], fl.frames[side], fl.ranges[side], model=model,
                               estimate_noise=estimator != "bound")
        except sm.FitError as err:
            info[side] = f"fallback: {err}"
            out.append(tr)
            continue
        info[side] = s.info.get("modes_hz")
        out.append(sm.SmoothedSampler(tr, s, MAX_GAP_S))
    return out, info


def evaluate(fl: Flight, estimator: str) -> dict:
    """Errors of ``estimator``'s products against the truth (valid pulses; also in the gaps)."""
    (s1, s2), info = samplers(fl, estimator)
    radar = {"look_angle": float(fl.sc["radar"]["look_angle"]), "slant_range": float(fl.sc["radar"]["slant_range"])}
    pol = None if estimator == "per_frame" else POLICY
    out = baseline_at(fl.t_pulse, s1, s2, fl.pos, radar, MAX_GAP_S, sigma_policy=pol)
    v = out["/quality/valid"]
    res = {"estimator": estimator, "valid_pct": 100.0 * float(v.mean()), "modes": info}
    el = out["/baseline/length"] - fl.truth["length"]
    er = out["/baseline/roll_angle"] - fl.truth["roll"]
    sl, sr = out["/baseline/length_sigma"], out["/baseline/roll_angle_sigma"]

    def stats(sel, tag):
        sel = sel & v
        if not sel.any():
            return
        rms = lambda x: float(np.sqrt(np.mean(np.square(x[sel]))))  # noqa: E731
        res[f"{tag}length_rms_mm"] = 1e3 * rms(el)
        res[f"{tag}roll_rms_arcsec"] = rms(er) / ARCSEC
        res[f"{tag}length_err_over_sigma"] = rms(el / sl)
        res[f"{tag}roll_err_over_sigma"] = rms(er / sr)
        res[f"{tag}length_sigma_mm"] = 1e3 * float(np.median(sl[sel]))
        res[f"{tag}roll_sigma_arcsec"] = float(np.median(sr[sel])) / ARCSEC

    stats(np.ones(v.shape, bool), "")
    for side, (kind, a, b) in fl.gaps.items():
        g = (fl.t_pulse >= a) & (fl.t_pulse < b)
        res["gap_valid_pct"] = 100.0 * float(v[g].mean())
        stats(g, "gap_")
    return res
