"""Step ``write_products``: both products in one job, so that if either cannot be written the job
fails and Snakemake removes both (each file is itself written atomically,
:func:`pipeline.io.h5.write_h5`). The inputs are read, and hashed for the provenance, once for
both. The trajectories are computed first: their first row sets the UTC epoch of both products,
and a pulse is valid only where both orbits can be interpolated.

The job writes them into ``<output_dir>/work/publish/`` and then ``products.json`` (the list of
both, with their sizes); the step ``publish_products`` then puts them in place, so the last good
products stay until both new ones are complete (docs/faults.md)."""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.consistency import RANGE_INCONSISTENT, REPEATED_FRAME
from pipeline.io.h5 import read_h5
from pipeline.io.product import root_attributes, write_baseline_blocks, write_trajectories
from pipeline.io.pulses import read_pulses
from pipeline.io.sbet import read_sbet
from pipeline.products import (
    AntennaTrack,
    PosInterpolator,
    SigmaPolicy,
    baseline_blocks,
    check_time_base,
    orbit_coverage,
    products_epoch,
    sbet_coverage,
    trajectories_at,
)
from pipeline.resection import PoseStatus
from pipeline.workflow.hashing import provenance

log = logging.getLogger("pipeline")


def run(ctx, inputs, outputs, wildcards) -> None:
    fl = ctx.flight
    baseline_path, trajectories_path, done_path = outputs.baseline, outputs.trajectories, outputs.done
    try:
        sbet = read_sbet(fl.sbet)
        pulses = read_pulses(fl.pulses)
        grid = check_time_base(fl, sbet.t_gps_s, pulses[0])
        log_sbet_coverage(fl, sbet.t_gps_s, pulses[0])
        pos = PosInterpolator(sbet, fl.processing.pos_max_gap_s)
        tracks, policy, estimator = samplers(ctx, inputs)
        hashes = None
        for p in inputs.hashes:  # the hashing jobs' results, one JSON each
            hashes = {**(hashes or {}), **json.loads(Path(p).read_text())}
        attrs = root_attributes(fl.flight_id, fl.gps_week, provenance(ctx, hashes, estimator))
        traj = trajectories_at(grid, tracks[0], tracks[1], pos, fl.processing.max_gap_s, sigma_policy=policy)
        epoch = products_epoch(grid, traj, pulses[0], fl.gps_week, fl.leap_seconds)
        coverage = orbit_coverage(grid, traj, epoch.offset_s)
        write_baseline(fl, tracks, pos, attrs, baseline_path, pulses, coverage, epoch, policy)
        write_trajectories_logged(traj, grid, epoch, attrs, trajectories_path)
        done = {Path(p).name: Path(p).stat().st_size for p in (baseline_path, trajectories_path)}
        tmp = Path(done_path).with_suffix(".tmp")
        tmp.write_text(json.dumps(done, sort_keys=True))
        tmp.replace(done_path)
    except BaseException:
        for p in (baseline_path, trajectories_path, done_path):
            Path(p).unlink(missing_ok=True)
        raise


def samplers(ctx, inputs):
    """Both sides' samplers and the sigma policy: with ``processing.estimator: smoother`` the
    continuous-time estimates of ``work/<side>/motion.h5`` (written by step ``chain_frames``;
    :func:`pipeline.smoother.open_samplers`) and :class:`~pipeline.products.SigmaPolicy`; with
    ``per_frame`` the per-frame tracks and no policy (the gap limit ``max_gap_s``). Third: the
    estimator asked for and the one each side used (the provenance's ``estimator``)."""
    p = ctx.flight.processing
    tracks = (load_track(inputs.ant1), load_track(inputs.ant2))
    if p.estimator != "smoother":
        return tracks, None, {"requested": p.estimator, "ant1": p.estimator, "ant2": p.estimator}
    from pipeline.smoother import open_samplers

    policy = SigmaPolicy(p.max_length_sigma_m, p.max_roll_sigma_rad)
    log.info(
        "estimator smoother: pulses valid where length sigma <= %g m and roll sigma <= %g rad",
        policy.max_length_sigma_m,
        policy.max_roll_sigma_rad,
    )
    sides, used = open_samplers(tracks, list(inputs.motion), ctx.calibration, p.max_gap_s)
    return sides, policy, {"requested": p.estimator, **used}


def load_track(path) -> AntennaTrack:
    """One side's solved frames of ``frames.h5`` (step ``chain_frames``) as an :class:`AntennaTrack`."""
    d = read_h5(path)
    ok = d["/ok"]
    st = d["/status"][ok]
    return AntennaTrack(
        t_gps_s=d["/t_gps_s"][ok],
        p_body_ant=d["/p_body_ant"][ok],
        R_body_ant=Rotation.from_quat(d["/q_body_ant"][ok]) if ok.any() else None,
        cov_body_ant=d["/cov_body_ant"][ok],
        status=st,
        t_dropped_gps_s=d["/t_gps_s"][~ok],
        range_not_used=(st & int(PoseStatus.RANGE_MISSING | PoseStatus.RANGE_OUTLIER)) != 0,
        ambiguous=(st & int(PoseStatus.AMBIGUOUS)) != 0,
        saturated=d["/saturated"][ok].any(axis=1),
        t_repeated_gps_s=d["/t_gps_s"][(d["/status"] & REPEATED_FRAME) != 0],
        t_inconsistent_gps_s=d["/t_gps_s"][(d["/status"] & RANGE_INCONSISTENT) != 0],
    )


def log_sbet_coverage(fl, t_sbet, t_pulse) -> None:
    """The SBET's gaps and the pulses it does not cover (flagged ``POS_NO_DATA``), in the log."""
    c = sbet_coverage(t_sbet, t_pulse, fl.processing.pos_max_gap_s)
    log.info("SBET coverage: %s", json.dumps(c, sort_keys=True))
    if c["n_gaps"]:
        log.warning(
            "SBET %s: %d gaps longer than processing.pos_max_gap_s = %g s; pulses in them are flagged POS_NO_DATA",
            fl.sbet,
            c["n_gaps"],
            fl.processing.pos_max_gap_s,
        )
    if c["pulses_outside"]:
        log.warning(
            "pulses %s: %d of %d pulses outside the SBET span [%.6f, %.6f]; flagged POS_NO_DATA",
            fl.pulses,
            c["pulses_outside"],
            len(t_pulse),
            t_sbet[0],
            t_sbet[-1],
        )


def write_trajectories_logged(traj, grid, epoch, attrs: dict, out_path) -> None:
    """``trajectories.h5``: both antennas on the grid of the SBET records."""
    for k in (1, 2):
        log.info(
            "antenna %d: %d of %d POS epochs valid, rows %d .. %d of the grid (%g s from %.6f s)",
            k,
            int(traj[k]["valid"].sum()),
            grid.n,
            traj[k]["row0"],
            traj[k]["row0"] + len(traj[k]["valid"]),
            grid.dt_s,
            grid.t0_gps_s,
        )
    write_trajectories(out_path, traj, grid, epoch, attrs)


def write_baseline(fl, tracks, pos, attrs: dict, out_path, pulses, coverage, epoch, policy=None) -> None:
    """``baseline.h5``: both antennas and the baseline at the pulse times, in blocks of
    :data:`pipeline.products.BLOCK_PULSES` pulses (memory does not grow with the flight beyond
    the pulse times themselves, 16 bytes a pulse)."""
    t, index = pulses
    radar = {"look_angle": fl.radar.look_angle_rad, "slant_range": fl.radar.slant_range_m}
    stats = {"valid": 0, "length_sum": 0.0, "s_len": [], "s_roll": []}
    t_start, last = time.monotonic(), time.monotonic()

    def blocks():
        nonlocal last
        for a, arrays in baseline_blocks(
            t, tracks[0], tracks[1], pos, radar, fl.processing.max_gap_s, coverage=coverage, sigma_policy=policy
        ):
            v = arrays["/quality/valid"]
            stats["valid"] += int(v.sum())
            stats["length_sum"] += float(np.nansum(arrays["/baseline/length"]))
            # every 16th pulse's sigmas for the logged medians (bounded memory)
            stats["s_len"].append(arrays["/baseline/length_sigma"][::16])
            stats["s_roll"].append(arrays["/baseline/roll_angle_sigma"][::16])
            b = a + v.size
            if time.monotonic() - last > 10.0:
                last = time.monotonic()
                log.info("baseline: %d of %d pulses, %.0f pulses/s", b, t.size, b / (last - t_start))
            yield a, t[a:b], index[a:b], arrays

    write_baseline_blocks(out_path, t.size, blocks(), fl.gps_week, attrs, epoch)
    nv = stats["valid"]
    log.info("%d pulses, %d valid (%.2f %%)", t.size, nv, 100.0 * nv / t.size if t.size else 0.0)
    if nv:
        s_len, s_roll = np.concatenate(stats["s_len"]), np.concatenate(stats["s_roll"])
        log.info(
            "baseline length %.6f m (mean), sigma %.3f mm (median); roll sigma %.2f arcsec (median)",
            stats["length_sum"] / nv,
            1e3 * np.nanmedian(s_len) if np.isfinite(s_len).any() else np.nan,
            np.rad2deg(np.nanmedian(s_roll)) * 3600 if np.isfinite(s_roll).any() else np.nan,
        )
