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

and compared with the truth: RMS length and roll errors, their RMS error/sigma with its 95 %
interval from a bootstrap over the seeds, the share of valid pulses, and the same inside the gap
of the gap flights. After smoothing a flight's error is a handful of independent samples (the
modes' amplitudes and phases, the offset: ~10-15 over a 4 s flight, 3-5 inside a 0.2-0.3 s gap),
so the cases of issue 11's calibration targets run over more seeds (:data:`CALIBRATION_SEEDS`).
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
from pipeline.report.accuracy import ARCSEC
from pipeline.frames import R_ned_body
from pipeline.measure import range_at
from pipeline.products import AntennaTrack, PosInterpolator, SigmaPolicy, baseline_at
from pipeline.resection import PoseStatus, solve_poses
from pipeline.sim.flight import DEFAULTS, SIDES, antenna_in_body, build_sides, merge, target_in_camera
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
    gaps: dict = field(default_factory=dict)  # side -> (kind, t_start, t_stop)
    zeta: float = 0.0  # the modes' damping (0: pure sinusoids)


def sample_times(t0, t1, rate_hz, phase_s, jitter_s, rng):
    """Sample times of a sensor at ``rate_hz`` from ``t0 + phase_s`` with Gaussian jitter, inside
    [t0, t1] (as the simulator's sensors are sampled)."""
    n = int(np.floor((t1 - t0 - phase_s) * rate_hz)) + 1
    t = t0 + phase_s + np.arange(n) / rate_hz
    if jitter_s:
        t = t + rng.normal(0, jitter_s, n)
    return t[(t >= t0) & (t <= t1)]


def _sbet_like(aircraft: Aircraft, t):
    """What :class:`pipeline.products.PosInterpolator` reads of an SBET, from the true aircraft."""
    _, lat, lon, alt, roll, pitch, heading = aircraft.state(t)
    return SimpleNamespace(
        t_gps_s=t, lat_rad=lat, lon_rad=lon, alt_m=alt, R_ned_body=lambda: R_ned_body(roll, pitch, heading)
    )


def narrowband(wing, zeta: float, rng, n: int = 30):
    """The wing with each mode made narrow-band random: ``n`` components of the mode's shape with
    frequencies drawn from a Lorentzian of half-width ``zeta f`` around its frequency (the
    spectrum of a resonator of damping ``zeta`` near its peak), random phases, the same variance."""
    from dataclasses import replace

    modes = []
    for m in wing.modes:
        f = m.freq_hz + zeta * m.freq_hz * np.tan(np.pi * (rng.random(n) - 0.5) * 0.98)
        for fi, ph in zip(np.abs(f), rng.uniform(0, 2 * np.pi, n)):
            modes.append(
                Mode(
                    float(fi),
                    tuple(np.asarray(m.translation_m) / np.sqrt(n)),
                    tuple(np.asarray(m.rotation_rad) / np.sqrt(n)),
                    float(ph),
                )
            )
    return replace(wing, modes=tuple(modes)), wing.modes


def simulate(sc: dict, *, occlusion=None, laser_silent=None, zeta: float = 0.0) -> Flight:
    """A flight of scenario ``sc`` (:data:`pipeline.sim.flight.DEFAULTS` merged with it) at the
    measurement level (module docstring). ``occlusion`` / ``laser_silent``: ``(side, t_start_s,
    length_s)`` from the flight's start: all LEDs of that side hidden / its laser silent.
    ``zeta`` > 0: narrow-band random wing modes of that damping (:func:`narrowband`)."""
    sc = merge(DEFAULTS, sc)
    rng = np.random.default_rng(int(sc["seed"]))
    leap = leap_seconds_for(__import__("datetime").date.fromisoformat(sc["start_utc"][:10]))
    import datetime as dt

    start = dt.datetime.fromisoformat(sc["start_utc"]).replace(tzinfo=dt.timezone.utc)
    gps_abs = start.timestamp() + leap - GPS_EPOCH_UNIX_S
    t0 = gps_abs - (gps_abs // SECONDS_PER_WEEK) * SECONDS_PER_WEEK
    dur = float(sc["duration_s"])
    ac = sc["aircraft"]
    aircraft = Aircraft(
        np.deg2rad(ac["lat_deg"]),
        np.deg2rad(ac["lon_deg"]),
        float(ac["alt_m"]),
        np.deg2rad(ac["heading_deg"]),
        float(ac["speed_mps"]),
        t0,
        tuple(Mode(float(m["freq_hz"]), tuple(m["translation_m"]), tuple(m["rotation_rad"])) for m in ac["turbulence"]),
    )
    sides = build_sides(sc, rng)
    if zeta > 0:
        for side in SIDES:
            wing, nominal = narrowband(sides[side].wing, zeta, rng)
            sides[side].wing = wing
            sides[side].nominal_modes = nominal
    cam_c, las_c = sc["camera"], sc["laser"]
    frames, ranges, cal, gaps = {}, {}, {}, {}
    for side in SIDES:
        s, sd = sides[side], sc["sides"][side]
        c = s.calib
        cal[side] = c
        tf = sample_times(t0, t0 + dur, cam_c["rate_hz"], sd["camera_phase_s"], cam_c["jitter_s"], rng)
        R_ct, t_ct = target_in_camera(s, tf, t0)
        uv = project(c.camera, np.einsum("nij,kj->nki", R_ct.as_matrix(), c.leds_tgt) + t_ct[:, None, :])
        uv = uv + rng.normal(0.0, c.centroid_sigma_px, uv.shape)
        tl = sample_times(t0, t0 + dur, las_c["rate_hz"], sd["laser_phase_s"], 0.0, rng)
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
        sol = solve_poses(
            c.camera,
            c.laser,
            c.reflector,
            c.leds_tgt,
            uv,
            rm,
            sigma_px=c.centroid_sigma_px,
            sigma_range_m=np.where(np.isfinite(rs), rs, c.laser.sigma),
            prior=(R_ct, t_ct),
            n_threads=1,
        )
        ok = sol.valid
        q = np.where(ok[:, None], sol.R_cam_tgt.as_quat(), np.nan)
        t = np.where(ok[:, None], sol.t_cam_tgt, np.nan)
        cov = np.where(ok[:, None, None], sol.cov, np.nan)
        R = Rotation.from_quat(np.where(ok[:, None], q, [0, 0, 0, 1]))
        p, R_ba, cb = chain_to_body(
            c.R_body_cam, c.t_body_cam, R, np.nan_to_num(t), c.R_tgt_ant, c.t_tgt_ant, np.nan_to_num(cov)
        )
        qb = R_ba.as_quat()
        p[~ok], qb[~ok], cb[~ok] = np.nan, np.nan, np.nan
        frames[side] = {
            "/t_gps_s": tf,
            "/uv_px": uv,
            "/q_cam_tgt": q,
            "/t_cam_tgt": t,
            "/cov_cam_tgt": cov,
            "/status": np.asarray(sol.status, np.uint8),
            "/ok": ok,
            "/saturated": np.zeros((tf.size, 3), bool),
            "/range_m": rm,
            "/range_sigma_m": rs,
            "/p_body_ant": p,
            "/q_body_ant": qb,
            "/cov_body_ant": cb,
        }
        ranges[side] = rg
    rm_ = float(sc["radar"]["margin_s"])
    t_pulse = t0 + rm_ + np.arange(int(np.floor((dur - 2 * rm_) * sc["radar"]["prf_hz"]))) / sc["radar"]["prf_hz"]
    pm = float(sc["pos"]["margin_s"])
    t_pos = t0 - pm + np.arange(int(round((dur + 2 * pm) * sc["pos"]["rate_hz"])) + 1) / sc["pos"]["rate_hz"]
    pos = PosInterpolator(_sbet_like(aircraft, t_pos), 0.05)
    truth = true_baseline(aircraft, sides, t0, t_pulse)
    return Flight(sc, cal, frames, ranges, sides, t0, pos, t_pulse, truth, gaps, zeta)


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
    return AntennaTrack(
        t_gps_s=frames["/t_gps_s"][ok],
        p_body_ant=frames["/p_body_ant"][ok],
        R_body_ant=Rotation.from_quat(frames["/q_body_ant"][ok]) if ok.any() else None,
        cov_body_ant=frames["/cov_body_ant"][ok],
        status=st,
        t_dropped_gps_s=frames["/t_gps_s"][~ok],
        range_not_used=(st & int(PoseStatus.RANGE_MISSING | PoseStatus.RANGE_OUTLIER)) != 0,
        ambiguous=(st & int(PoseStatus.AMBIGUOUS)) != 0,
        saturated=frames["/saturated"][ok].any(axis=1),
    )


def true_model(fl: Flight, side: str, basis, w_frame) -> sm.MotionModel:
    """The motion model of a side from the simulator's truth: its modes' frequencies, each
    channel's variance of each mode (from the mode's motion in ``cam``), the flight's damping
    (0: pure sinusoids), no slow term (an OU term of negligible variance: it is a state, its
    variance must be positive); the offset of the mean pose is unknown, its prior the smoother's
    (:func:`pipeline.smoother.offset_prior_var` of the frames ``w_frame``)."""
    R_nom, t_nom, M, M_inv, gain = basis
    s = fl.sides[side]
    R_cam_body = s.calib.R_body_cam.inv()
    freqs, var = [], []
    for m in getattr(s, "nominal_modes", s.wing.modes):
        # a mode moves the target by translation_m and rotation_rad (body) times sin(w t + phase)
        y = np.concatenate(
            [R_cam_body.apply(np.asarray(m.translation_m)), R_cam_body.apply(np.asarray(m.rotation_rad))]
        )
        freqs.append(m.freq_hz)
        var.append(0.5 * (M @ y) ** 2)
    order = np.argsort(freqs)
    var = np.maximum(np.array(var)[order].T, 1e-8)
    K = len(freqs)
    zeta = np.full((6, K), max(fl.zeta, sm.ZETA_MIN))
    return sm.MotionModel(
        R_nom,
        t_nom,
        M,
        M_inv,
        gain,
        np.array(freqs)[order],
        zeta,
        var,
        np.full(6, 1e-6),
        np.full(6, 1e3),
        sm.offset_prior_var(w_frame),
        {"bound": True},
    )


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
            data, basis, _ = sm.side_data(fl.cal[side], fl.frames[side], fl.ranges[side])
            model = true_model(fl, side, basis, data.w_frame)
        try:
            s = sm.smooth_side(
                fl.cal[side], fl.frames[side], fl.ranges[side], model=model, estimate_noise=estimator != "bound"
            )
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


# --------------------------------------------------------------------------- the sweeps

#: the issue's fast wing modes (0.5-0.8 mm at 11-13 Hz), added to the demo's
FAST_MODES = {
    "ant1": [
        {"freq_hz": 11.3, "amp_m": 0.0008, "amp_rad": 0.00016},
        {"freq_hz": 12.8, "amp_m": 0.0005, "amp_rad": 0.0001},
    ],
    "ant2": [
        {"freq_hz": 11.7, "amp_m": 0.0007, "amp_rad": 0.00014},
        {"freq_hz": 13.0, "amp_m": 0.0006, "amp_rad": 0.00012},
    ],
}
ESTIMATORS = ("per_frame", "smoother", "bound")


def base_scenario(seed: int, duration_s: float) -> dict:
    """The demo flight (``config/demo.yaml``) at the measurement level, shorter and at 1 kHz PRF."""
    from pipeline.cli import REPO
    from pipeline.sim.flight import load_scenario

    return merge(
        load_scenario(REPO / "config" / "demo.yaml"),
        {"seed": seed, "duration_s": duration_s, "radar": {"prf_hz": 1000.0}},
    )


def with_modes(sc: dict, extra: dict) -> dict:
    return merge(sc, {"sides": {s: {"modes": sc["sides"][s]["modes"] + extra[s]} for s in extra}})


def cases(duration_s: float, quick: bool = False):
    """(sweep, x, scenario(seed), simulate kwargs, calibration) of the study; ``calibration``:
    the cases whose error/sigma are issue 11's calibration targets (the demo, a 0.2 s occlusion, a
    0.3 s silent laser), run over more seeds: inside a gap a flight's error is only 3-5
    independent samples."""

    def base(seed):
        return base_scenario(seed, duration_s)

    rates = (30.0, 100.0) if quick else (25.0, 30.0, 50.0, 100.0)
    for r in rates:
        yield (
            "camera rate (Hz), demo + 11-13 Hz modes",
            r,
            lambda seed, r=r: with_modes(merge(base(seed), {"camera": {"rate_hz": r}}), FAST_MODES),
            {},
            False,
        )
    freqs = (5.0, 13.0) if quick else (2.0, 5.0, 8.0, 11.0, 13.0, 14.0)
    for f in freqs:
        extra = {
            s: [{"freq_hz": f * (1.0 if s == "ant1" else 1.03), "amp_m": 0.0008, "amp_rad": 0.00016}] for s in SIDES
        }
        yield (
            "extra wing mode (Hz), 30 Hz cameras",
            f,
            lambda seed, extra=extra: with_modes(merge(base(seed), {"camera": {"rate_hz": 30.0}}), extra),
            {},
            False,
        )
    yield "demo, no gap (flight length, s)", duration_s, base, {}, True
    for g in (0.2,) if quick else (0.05, 0.2, 0.4):
        yield "ant1 LEDs occluded (s), demo", g, base, {"occlusion": ("ant1", 0.45 * duration_s, g)}, g == 0.2
    for g in (0.3,) if quick else (0.1, 0.3, 0.6):
        yield "ant2 laser silent (s), demo", g, base, {"laser_silent": ("ant2", 0.45 * duration_s, g)}, g == 0.3
    for z in (0.01,) if quick else (0.003, 0.01, 0.03):
        yield "narrow-band random modes (damping), demo", z, base, {"zeta": z}, False


#: figures pooled over the seeds of a case as RMS (errors, error/sigma) or mean (the others)
_RMS_KEYS = ("rms_mm", "rms_arcsec", "err_over_sigma")
#: bootstrap resamples of the seeds for the 95 % intervals of the RMS error/sigma
BOOTSTRAP = 4000


def pool(rs: list) -> dict:
    """The per-seed figures ``rs`` of one case and estimator pooled over the seeds; each RMS
    error/sigma also gets ``<key>_ci``, its 95 % interval from a bootstrap over the seeds (a
    flight's error after smoothing is a handful of independent samples, inside a 0.2-0.3 s gap
    about 3-5: over 30 seeds the whole flight's figure is known to about +-10 %, a gap's to
    +-10-20 %)."""
    out = {k: v for k, v in rs[0].items() if not isinstance(v, float)}
    rng = np.random.default_rng(0)
    for k in rs[0]:
        vals = [r[k] for r in rs if isinstance(r.get(k), float)]
        if vals and isinstance(rs[0][k], float):
            out[k] = float(np.sqrt(np.mean(np.square(vals)))) if k.endswith(_RMS_KEYS) else float(np.mean(vals))
            if k.endswith("err_over_sigma"):
                v2 = np.square(vals)
                boot = np.sqrt(v2[rng.integers(0, v2.size, (BOOTSTRAP, v2.size))].mean(axis=1))
                out[k + "_ci"] = [float(x) for x in np.percentile(boot, [2.5, 97.5])]
    out["seeds"] = len(rs)
    return out


#: the default seeds: of every case, and of the calibration cases (:func:`cases`); with these
#: the study takes ~15 min on one core
SEEDS = tuple(range(11, 21))
CALIBRATION_SEEDS = tuple(range(11, 41))


def run(
    seeds=SEEDS, calibration_seeds=CALIBRATION_SEEDS, duration_s: float = 4.0, quick: bool = False, log=print
) -> list:
    rows = []
    for sweep, x, make, kw, calibration in cases(duration_s, quick):
        t0 = time.monotonic()
        per = {est: [] for est in ESTIMATORS}
        for seed in calibration_seeds if calibration else seeds:
            fl = simulate(make(seed), **kw)
            for est in ESTIMATORS:
                per[est].append(evaluate(fl, est))
        for est in ESTIMATORS:
            r = pool(per[est])
            r.update(sweep=sweep, x=x, modes=[q["modes"] for q in per[est]])
            rows.append(r)
        gap = "gap_" if sweep.endswith(", demo") and "gap_valid_pct" in rows[-1] else ""
        log(
            f"{sweep} = {x:g}: "
            + "; ".join(
                f'{r["estimator"]} roll {r.get(gap + "roll_rms_arcsec", np.nan):.3f}" '
                f"(e/s {r.get(gap + 'roll_err_over_sigma', np.nan):.2f} "
                f"{np.round(r.get(gap + 'roll_err_over_sigma_ci', [np.nan] * 2), 2).tolist()}) length "
                f"{r.get(gap + 'length_rms_mm', np.nan):.4f} mm "
                f"(e/s {r.get(gap + 'length_err_over_sigma', np.nan):.2f} "
                f"{np.round(r.get(gap + 'length_err_over_sigma_ci', [np.nan] * 2), 2).tolist()}) "
                f"valid {r.get(gap + 'valid_pct', r['valid_pct']):.1f} %"
                for r in rows[-3:]
            )
            + f"  [{time.monotonic() - t0:.0f} s]"
        )
    return rows


STYLE = {
    "per_frame": ("o-", "per-frame interpolation"),
    "smoother": ("s-", "smoother (model fitted)"),
    "bound": ("^--", "smoother, true motion model"),
}


def plot(rows, path: Path) -> None:
    """Roll and length RMS error and RMS error/sigma (with its 95 % interval over the seeds)
    against each sweep's variable."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sweeps = list(dict.fromkeys(r["sweep"] for r in rows))
    fig, axes = plt.subplots(3, len(sweeps), figsize=(4.2 * len(sweeps), 9.5), squeeze=False)
    gap = [any("gap_valid_pct" in r for r in rows if r["sweep"] == s) for s in sweeps]
    for c, sw in enumerate(sweeps):
        pre = "gap_" if gap[c] else ""
        for est in ESTIMATORS:
            rr = [r for r in rows if r["sweep"] == sw and r["estimator"] == est]
            x = [r["x"] for r in rr]
            st_, label = STYLE[est]
            axes[0, c].semilogy(x, [r.get(pre + "roll_rms_arcsec", np.nan) for r in rr], st_, label=label)
            axes[1, c].semilogy(x, [r.get(pre + "length_rms_mm", np.nan) for r in rr], st_, label=label)
            color = None  # length in the colour of roll, dotted
            for q, ls in (("roll", st_), ("length", st_[0] + ":")):
                k = f"{pre}{q}_err_over_sigma"
                y = np.array([r.get(k, np.nan) for r in rr], float)
                ci = np.array([r.get(k + "_ci", (np.nan, np.nan)) for r in rr], float).reshape(-1, 2)
                eb = axes[2, c].errorbar(
                    x, y, yerr=np.abs(ci.T - y), fmt=ls, capsize=2, color=color, label=f"{label}: {q}"
                )
                color = eb[0].get_color()
        where = " (in the gap)" if gap[c] else ""
        axes[0, c].set_title(sw, fontsize=9)
        axes[0, c].set_ylabel(f"roll RMS error{where} (arcsec)")
        axes[1, c].set_ylabel(f"length RMS error{where} (mm)")
        axes[2, c].set_ylabel(f"RMS error / sigma{where}")
        axes[2, c].axhspan(0.85, 1.15, color="0.9", zorder=0)
        axes[2, c].set_yscale("log")
        axes[2, c].set_xlabel(sw.split(" (")[0] + " (" + sw.split(" (")[1].split(")")[0] + ")")
        for a in axes[:, c]:
            a.grid(True, which="both", alpha=0.3)
            if len({r["x"] for r in rows if r["sweep"] == sw}) == 1:
                a.set_xticks([rows[[r["sweep"] for r in rows].index(sw)]["x"]])
    axes[0, 0].legend(fontsize=7)
    axes[2, 0].legend(fontsize=6, ncol=1)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def seed_text(seeds) -> str:
    """``11-50`` for a run of consecutive seeds, else the list."""
    seeds = list(seeds)
    if len(seeds) > 2 and seeds == list(range(seeds[0], seeds[0] + len(seeds))):
        return f"{seeds[0]}-{seeds[-1]}"
    return " ".join(map(str, seeds))


def markdown(rows, args) -> str:
    lines = [
        "# The continuous-time estimator against per-frame interpolation (issue 11)",
        "",
        f"Command: `python -m pipeline.studies.smoother --out docs/figures` ({len(args.seeds)} seeds per "
        f"case, {seed_text(args.seeds)}; {len(args.calibration_seeds)} for issue 11's calibration cases "
        f"(the demo, the 0.2 s occlusion, the 0.3 s silent laser), "
        f"{seed_text(args.calibration_seeds)}; each figure pooled over them as RMS, the error/sigma with "
        f"its 95 % interval from a bootstrap over the seeds in brackets; {args.duration:g} s flights "
        "at the measurement level, 1 kHz pulses; "
        "`pipeline/studies/smoother.py` says how they are simulated). Gap rows: the figures inside "
        "the gap (pulses valid and errors there); the others: the whole flight.",
        "",
        '| sweep | x | estimator | seeds | valid % | roll RMS (") | roll err/sigma | length RMS (mm) | '
        'length err/sigma | median roll sigma (") | median length sigma (mm) |',
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        pre = "gap_" if "gap_valid_pct" in r else ""
        val = r.get(pre + "valid_pct", r["valid_pct"]) if pre else r["valid_pct"]

        def g(k, fmt):
            v = r.get(pre + k)
            if v is None:
                return "-"
            ci = r.get(pre + k + "_ci")
            return format(v, fmt) + (f" [{ci[0]:{fmt}}, {ci[1]:{fmt}}]" if ci else "")

        lines.append(
            f"| {r['sweep']} | {r['x']:g} | {r['estimator']} | {r['seeds']} | {val:.1f} | "
            f"{g('roll_rms_arcsec', '.3f')} | "
            f"{g('roll_err_over_sigma', '.2f')} | {g('length_rms_mm', '.4f')} | "
            f"{g('length_err_over_sigma', '.2f')} | {g('roll_sigma_arcsec', '.3f')} | "
            f"{g('length_sigma_mm', '.4f')} |"
        )
    return "\n".join(lines) + "\n"


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/figures")
    ap.add_argument("--seeds", type=int, nargs="+", default=list(SEEDS), help="seeds of every case")
    ap.add_argument(
        "--calibration-seeds",
        type=int,
        nargs="+",
        default=list(CALIBRATION_SEEDS),
        help="seeds of the demo, 0.2 s occlusion and 0.3 s silent-laser cases (issue 11's sigma calibration)",
    )
    ap.add_argument("--duration", type=float, default=4.0, help="flight length, s")
    ap.add_argument("--quick", action="store_true", help="a few cases only (a minute)")
    ap.add_argument("--replot", action="store_true", help="only redraw the figure from smoother.json")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.replot:
        rows = json.loads((out / "smoother.json").read_text())
    else:
        rows = run(
            tuple(args.seeds),
            tuple(args.calibration_seeds),
            args.duration,
            args.quick,
            log=lambda m: print(m, flush=True),
        )
        (out / "smoother.json").write_text(json.dumps(rows, indent=1, sort_keys=True, default=str) + "\n")
    (out / "smoother.md").write_text(markdown(rows, args))
    plot(rows, out / "smoother.png")


if __name__ == "__main__":
    main()
