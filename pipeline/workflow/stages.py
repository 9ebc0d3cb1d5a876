"""One function per DAG rule. Each takes plain paths and the plan, reads, calls the package, and
writes its output atomically. The Snakemake scripts in ``workflow/scripts`` only unpack
``snakemake.input/output/params`` and call :func:`run`.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from pipeline.calibration import check_beam_geometry
from pipeline.chain import chain_to_body
from pipeline.consistency import (MAX_RANGE_DISAGREEMENT_SCALE, MAX_WINDOW_MEAN_Z2, RANGE_INCONSISTENT, REPEATED_FRAME,
                                  REPEATED_FRAME_TOL_SIGMA, WINDOW_S, check_range_agreement, check_wing_side,
                                  range_disagreement_scale, range_disagreement_windows, range_z2, repeated_frames)
from pipeline.errors import InputError
from pipeline.interp import SegmentInterpolator
from pipeline.io.bags import (RECEIVE_MARGIN_NS, REORDER_BUFFER, ChunkCrcCheck, ReorderOverflow, iter_images,
                               open_bags, read_ranges, unpack_ros1)
from pipeline.io.config import load_calibration
from pipeline.io.h5 import read_h5, write_h5
from pipeline.io.product import root_attributes, write_baseline_blocks, write_trajectories
from pipeline.io.pulses import read_pulses
from pipeline.io.sbet import read_sbet
from pipeline.leds import detect_spots
from pipeline.measure import FrameTable, measure_segment, nominal_pose, solve_segments, range_outliers
from pipeline.products import (AntennaTrack, OFF_GRID_WARN_S, PosInterpolator, baseline_blocks, orbit_coverage,
                               pos_grid, products_epoch, trajectories_at)
from pipeline.resection import PoseStatus, UNUSABLE
from pipeline.timebase import leap_second_problem, unix_ns_to_gps_s
from pipeline.io.files import open_write, write_text
from pipeline.workflow.plan import Plan, bag_span_ns, from_params

log = logging.getLogger("pipeline")


# ---------------------------------------------------------------------------------- ranges

def decode_ranges(plan: Plan, side: str, out_path) -> None:
    """Range readings of one side in GPS time (time_offset applied), with validity."""
    fl = plan.flight
    cal = load_calibration(fl.calibration)[side]
    stats = {}
    rs = read_ranges(plan.read_bags, fl.topics[side].range, stats=stats)
    t = unix_ns_to_gps_s(rs.stamp_ns, fl.gps_week, fl.leap_seconds) + cal.laser_time_offset_s
    log.info("%s %s: %s", side, fl.topics[side].range, json.dumps(stats, sort_keys=True))
    if stats.get("out_of_order") or stats.get("duplicates"):
        log.warning("%s: %d range messages out of stamp order, %d duplicates dropped",
                    side, stats["out_of_order"], stats["duplicates"])
    if stats.get("invalid"):
        log.warning("%s: %d range readings invalid (NaN, inf or outside [min_range, max_range])",
                    side, stats["invalid"])
    # spikes are rejected here, before the readings are interpolated to the frame times
    outlier = range_outliers(t, rs.range_m, rs.valid, cal.laser.sigma, fl.processing.range_max_gap_s)
    stats["outliers"] = int(outlier.sum())
    if stats["outliers"]:
        log.warning("%s: %d range readings rejected as outliers (inconsistent with their neighbours, "
                    "pipeline.measure.range_outliers) at stamps %s", side, stats["outliers"],
                    rs.stamp_ns[outlier][:20].tolist())
    write_h5(out_path, {"/stamp_ns": (rs.stamp_ns, {}), "/t_gps_s": (t, {}), "/range_m": (rs.range_m, {}),
                        "/valid": (rs.valid, {}), "/outlier": (outlier, {})},
             {"stats": json.dumps(stats, sort_keys=True)})


def range_at(ranges: dict, t_gps_s, sigma_m: float, max_gap_s: float):
    """Laser range at the frame times: cubic spline of the valid readings within gaps.

    Readings rejected as outliers by :func:`decode_ranges` are left out like invalid ones.
    """
    ok = ranges["/valid"] & ~ranges.get("/outlier", np.zeros_like(ranges["/valid"]))
    it = SegmentInterpolator(ranges["/t_gps_s"][ok], ranges["/range_m"][ok][:, None], max_gap_s=max_gap_s)
    r, _, inside = it(t_gps_s)
    var = it.propagate_cov(t_gps_s, np.full((int(ok.sum()), 1, 1), sigma_m**2))
    return r[:, 0], np.sqrt(var[:, 0, 0])


# ---------------------------------------------------------------------------------- frames

#: Frames sampled across the flight for the nominal pose of each side.
NOMINAL_SAMPLES = 24
#: How far before its stamp an image may have been received and still be sampled, ns.
NOMINAL_LEAD_NS = 100_000_000


def estimate_nominal(plan: Plan, side: str, ranges_path, out_path) -> None:
    """Rough mounting pose of one side from frames spread over the whole recording."""
    fl = plan.flight
    cal = load_calibration(fl.calibration)[side]
    ranges = read_h5(ranges_path)
    start, stop = bag_span_ns(plan.read_bags)
    frames = []
    with open_bags(plan.read_bags) as reader:
        for s in np.linspace(start, stop, NOMINAL_SAMPLES, endpoint=False).astype(np.int64):
            # the first image after s: read from just before s (not the full receive margin,
            # which would read 2 s of the recording per sample) and hold back only a few
            for frame in iter_images(plan.read_bags, fl.topics[side].image, int(s), int(s) + 200_000_000,
                                     reorder_buffer=4, receive_margin_ns=(NOMINAL_LEAD_NS, RECEIVE_MARGIN_NS),
                                     reader=reader):
                frames.append(frame)
                break
    for stamp_ns, image in frames[:1]:  # the first job that reads images: fail early
        check_image_size(fl.bags, fl.topics[side].image, stamp_ns, image, cal, fl.calibration)
    st = np.array([f[0] for f in frames], np.int64)
    t = unix_ns_to_gps_s(st, fl.gps_week, fl.leap_seconds) + cal.camera_time_offset_s
    r, rs = range_at(ranges, t, cal.laser.sigma, fl.processing.range_max_gap_s)
    pose, info = nominal_pose(frames, r, rs, cal)
    if pose is not None:  # the beam must not graze the plate (needs the plate's orientation)
        check_beam_geometry(cal, pose[0], name=side, file=fl.calibration)
        # the antenna must be on the wing of its side (swapped calibration blocks: the other)
        p_body = cal.t_body_cam + cal.R_body_cam.apply(pose[1] + pose[0].apply(cal.t_tgt_ant))
        log.info("%s nominal antenna position in body: %s m", side, np.array2string(p_body, precision=4))
        check_wing_side(side, p_body, calibration_file=fl.calibration,
                        topics={f"topics.{side}.image": fl.topics[side].image,
                                f"topics.{side}.range": fl.topics[side].range})
    else:
        n_usable = sum(1 for (_, image), ri in zip(frames, r) if np.isfinite(ri) and len(detect_spots(image)) >= 3)
        if n_usable >= min(3, len(frames)) and n_usable:
            # frames with the LEDs and a range, none consistent with the calibration: a wrong
            # calibration of this side, not a bad frame (LEDs off or no range only warn below)
            raise InputError(fl.calibration, f"{side}.lrf.direction", [float(v) for v in cal.laser.direction],
                             f"no sampled frame matches the calibration: {n_usable} of {len(frames)} frames "
                             "have 3 or more spots and a valid range, none is consistent with the LED "
                             "layout, the camera and the laser beam / reflector plate (e.g. a beam nearly "
                             "parallel to the plate, or pointing off the target)",
                             f"check {side}.lrf.origin, {side}.lrf.direction, {side}.target.leds, "
                             f"{side}.target.reflector and the camera model {side}.camera (fx, fy, "
                             "cx, cy, distortion)")
    log.info("%s nominal pose: %s", side, json.dumps(info, sort_keys=True))
    if not np.isfinite(r).any():
        log.warning("%s: no valid laser range near any sampled frame (%s): %s; its frames are solved "
                    "from the images alone (RANGE_MISSING, pulses flagged %s_RANGE_NOT_USED)", side,
                    fl.topics[side].range, "LEDs identified by the plate facing the beam" if pose is not None
                    else "the LEDs could not be identified from the images alone",
                    "ANT" + side[-1])
    if pose is None:
        log.warning("%s: no nominal pose (no frame with 3 LEDs and a range matched); segment starts "
                    "will be matched without it", side)
        q, tt = np.full(4, np.nan), np.full(3, np.nan)
    else:
        q, tt = pose[0].as_quat(), pose[1]
        log.info("%s nominal t_cam_tgt = %s m, rotation %.4f rad from identity", side,
                 np.array2string(tt, precision=4), pose[0].magnitude())
    write_h5(out_path, {"/q_cam_tgt": (q, {}), "/t_cam_tgt": (tt, {})}, {"info": json.dumps(info, sort_keys=True)})


def check_image_size(bags, topic, stamp_ns, image, cal, calibration_file) -> None:
    """InputError when an image's size differs from the calibration's width x height."""
    if image.shape != (cal.camera.height, cal.camera.width):
        raise InputError(", ".join(map(str, bags)), f"topic {topic} stamp {stamp_ns} image size (width, height)",
                         tuple(image.shape[::-1]),
                         f"differs from the calibration {calibration_file} "
                         f"(camera.width x camera.height = {cal.camera.width} x {cal.camera.height})",
                         "check the calibration file and the image topic of this side")


def load_nominal(path):
    d = read_h5(path)
    if not np.all(np.isfinite(d["/q_cam_tgt"])):
        return None
    return Rotation.from_quat(d["/q_cam_tgt"]), d["/t_cam_tgt"]


def measure_chunk(plan: Plan, side: str, chunk: int, ranges_path, nominal_path, out_path) -> None:
    """Measure every frame whose stamp falls in chunk ``chunk`` of the plan."""
    fl = plan.flight
    cal = load_calibration(fl.calibration)[side]
    start_ns, stop_ns = plan.chunks[chunk]
    reset_ns = int(round(fl.processing.track_reset_s * 1e9))
    ranges = read_h5(ranges_path)
    nominal = load_nominal(nominal_path)
    topic = fl.topics[side].image
    stats = {}
    tables = []
    seg_frames, seg_key = [], None
    t_start = time.monotonic()
    n_done = 0

    def flush():
        nonlocal seg_frames, n_done
        if not seg_frames:
            return
        st = np.array([f[0] for f in seg_frames], np.int64)
        t = unix_ns_to_gps_s(st, fl.gps_week, fl.leap_seconds) + cal.camera_time_offset_s
        r, rs = range_at(ranges, t, cal.laser.sigma, fl.processing.range_max_gap_s)
        tables.append(measure_segment(seg_frames, t, r, rs, cal, nominal=nominal, solve=False))
        n_done += len(seg_frames)
        seg_frames = []

    def measure_all(reorder_buffer):
        nonlocal tables, seg_frames, seg_key, n_done
        stats.clear()
        tables, seg_frames, seg_key, n_done = [], [], None, 0
        for stamp_ns, image in iter_images(plan.read_bags, topic, start_ns, stop_ns, stats=stats,
                                           reorder_buffer=reorder_buffer):
            if image.shape != (cal.camera.height, cal.camera.width):
                raise InputError(", ".join(map(str, fl.bags)), f"{topic} image size", image.shape[::-1],
                                 f"differs from the calibration ({cal.camera.width} x {cal.camera.height})",
                                 "check the calibration file and the topic")
            key = stamp_ns // reset_ns
            if key != seg_key:
                flush()
                seg_key = key
                if n_done:
                    el = time.monotonic() - t_start
                    log.info("%s chunk %d: %d frames measured, %.1f frames/s", side, chunk, n_done, n_done / el)
            seg_frames.append((stamp_ns, image))
        flush()

    try:  # one pass over the bag; two if the images are stored too far out of stamp order
        measure_all(REORDER_BUFFER)
    except ReorderOverflow as err:
        log.warning("%s chunk %d: %s; reading the chunk again in two passes", side, chunk, err)
        measure_all(None)
    # every segment's frames solved in one call (the same poses as one call per segment)
    table = FrameTable.concat(solve_segments(tables, cal))
    log.info("%s chunk %d [%d, %d) ns: %s", side, chunk, start_ns, stop_ns, json.dumps(stats, sort_keys=True))
    if stats.get("out_of_order") or stats.get("duplicates"):
        log.warning("%s chunk %d: %d image messages out of stamp order (sorted), %d duplicates dropped",
                    side, chunk, stats["out_of_order"], stats["duplicates"])
    _log_status(side, table)
    write_h5(out_path, {f"/{k}": (v, {}) for k, v in table.to_dict().items()},
             {"stats": json.dumps(stats, sort_keys=True)})


def _log_status(side, table: FrameTable) -> None:
    for bit in PoseStatus:
        if bit == PoseStatus.OK:
            continue
        k = int(np.count_nonzero(table.status & int(bit)))
        if k:
            log.warning("%s: %d frames %s", side, k, bit.name)
    if len(table):
        log.info("%s: %d frames, %d full searches, %d spots rejected", side, len(table),
                 int(table.full_search.sum()), int(table.n_rejected.sum()))
        n_sat = int(table.saturated.sum())
        if n_sat:  # handled: the centres stay unbiased (docs/leds.md, docs/faults.md)
            log.warning("%s: %d LED spots saturated in %d frames (centred on the flat top; kept)",
                        side, n_sat, int(table.saturated.any(axis=1).sum()))


def chain_frames(plan: Plan, side: str, chunk_paths, out_path) -> None:
    """Concatenate the chunks of one side, check them (repeated pictures, laser against the
    images: :mod:`pipeline.consistency`) and chain them to the body frame (eqs 1-5)."""
    fl = plan.flight
    cal = load_calibration(fl.calibration)[side]
    table = FrameTable.concat(FrameTable.from_dict({k[1:]: v for k, v in read_h5(p).items()})
                              for p in chunk_paths)
    order = np.argsort(table.t_gps_s, kind="stable")
    table = FrameTable(**{k: v[order] for k, v in table.to_dict().items()})
    ok = (table.status & int(UNUSABLE)) == 0
    ok &= _consistency(fl, side, cal, table, ok)
    R = Rotation.from_quat(np.where(ok[:, None], table.q_cam_tgt, [0, 0, 0, 1]))
    p, R_ba, cov = chain_to_body(cal.R_body_cam, cal.t_body_cam, R, np.nan_to_num(table.t_cam_tgt),
                                 cal.R_tgt_ant, cal.t_tgt_ant, np.nan_to_num(table.cov_cam_tgt))
    q = R_ba.as_quat()
    p[~ok], q[~ok], cov[~ok] = np.nan, np.nan, np.nan
    ds = {f"/{k}": (v, {}) for k, v in table.to_dict().items()}
    ds.update({"/p_body_ant": (p, {}), "/q_body_ant": (q, {}), "/cov_body_ant": (cov, {}), "/ok": (ok, {})})
    log.info("%s: %d frames, %d with a pose", side, len(table), int(ok.sum()))
    write_h5(out_path, ds)


def _consistency(fl, side, cal, table: FrameTable, ok) -> np.ndarray:
    """The checks of :mod:`pipeline.consistency` on one side's frames (sets their status bits);
    returns which frames keep their pose. A whole flight of disagreement is an InputError."""
    rep = repeated_frames(table.uv_px, cal.centroid_sigma_px) & ok
    z2 = np.where(ok & ~rep, range_z2(table.chi2, table.dof, table.status), np.nan)
    scale, n = range_disagreement_scale(z2)
    bad, worst = range_disagreement_windows(table.t_gps_s, z2)
    bad &= ok & ~rep
    log.info("%s consistency: %d repeated pictures; laser - image range over the flight: robust RMS "
             "%.3f sigma over %d frames (limit %g); largest mean z^2 over %g s windows %.3f (limit %g), "
             "%d frames in failed windows", side, int(rep.sum()), scale, n, MAX_RANGE_DISAGREEMENT_SCALE,
             WINDOW_S, worst, MAX_WINDOW_MEAN_Z2, int(bad.sum()))
    check_range_agreement(side, z2, file=f"{fl.config_path}, {fl.calibration}",
                          topics={f"topics.{side}.image": fl.topics[side].image,
                                  f"topics.{side}.range": fl.topics[side].range})
    if rep.any():
        log.warning("%s: %d frames are the previous picture again (LED centres equal to %g x centroid_sigma: "
                    "a frozen camera or frame grabber), first at stamp %d; their pulses are flagged "
                    "ANT%s_REPEATED_FRAMES", side, int(rep.sum()), REPEATED_FRAME_TOL_SIGMA,
                    int(table.stamp_ns[rep][0]), side[-1])
    if bad.any():
        log.warning("%s: %d frames where the laser range disagrees with the images over %g s (mean z^2 > %g), "
                    "first at stamp %d; their pulses are invalid, ANT%s_RANGE_INCONSISTENT", side, int(bad.sum()),
                    WINDOW_S, MAX_WINDOW_MEAN_Z2, int(table.stamp_ns[bad][0]), side[-1])
    table.status[rep] |= np.uint8(REPEATED_FRAME)
    table.status[bad] |= np.uint8(RANGE_INCONSISTENT)
    return ~(rep | bad)


def load_track(path) -> AntennaTrack:
    d = read_h5(path)
    ok = d["/ok"]
    st = d["/status"][ok]
    return AntennaTrack(
        t_gps_s=d["/t_gps_s"][ok], p_body_ant=d["/p_body_ant"][ok],
        R_body_ant=Rotation.from_quat(d["/q_body_ant"][ok]) if ok.any() else None,
        cov_body_ant=d["/cov_body_ant"][ok], status=st, t_dropped_gps_s=d["/t_gps_s"][~ok],
        range_not_used=(st & int(PoseStatus.RANGE_MISSING | PoseStatus.RANGE_OUTLIER)) != 0,
        ambiguous=(st & int(PoseStatus.AMBIGUOUS)) != 0,
        saturated=d["/saturated"][ok].any(axis=1),
        t_repeated_gps_s=d["/t_gps_s"][(d["/status"] & REPEATED_FRAME) != 0],
        t_inconsistent_gps_s=d["/t_gps_s"][(d["/status"] & RANGE_INCONSISTENT) != 0],
    )


# ---------------------------------------------------------------------------------- inputs

def check_inputs(plan: Plan, out_path) -> None:
    """Read the SBET and the pulse file completely, before any long job (docs/faults.md).

    Every other job depends on this one, so a bad SBET or pulse file stops the run before
    the frames are measured (and before any product is written).
    """
    fl = plan.flight
    sbet = read_sbet(fl.sbet)
    t, index = read_pulses(fl.pulses)
    t_pos = sbet.t_gps_s
    grid = check_time_base(fl, t_pos, t)  # nominal SBET interval, no leap second in the flight
    summary = {"sbet_records": len(sbet), "sbet_span_gps_s": [float(t_pos[0]), float(t_pos[-1])],
               "sbet_interval_s": grid.dt_s, "sbet_grid_rows": grid.n, "sbet_off_grid_s": grid.max_offset_s,
               "pulses": int(t.size), "pulse_span_gps_s": [float(t[0]), float(t[-1])]}
    gaps = np.flatnonzero(np.diff(t_pos) > fl.processing.pos_max_gap_s)
    summary["sbet_gaps"] = [[float(t_pos[i]), float(t_pos[i + 1])] for i in gaps[:100]]
    outside = int(np.count_nonzero((t < t_pos[0]) | (t > t_pos[-1])))
    summary["pulses_outside_sbet"] = outside
    log.info("inputs: %s", json.dumps(summary, sort_keys=True))
    if gaps.size:
        log.warning("SBET %s: %d gaps longer than processing.pos_max_gap_s = %g s; pulses in them are "
                    "flagged POS_NO_DATA", fl.sbet, gaps.size, fl.processing.pos_max_gap_s)
    if outside:
        log.warning("pulses %s: %d of %d pulses outside the SBET span [%.6f, %.6f]; flagged POS_NO_DATA",
                    fl.pulses, outside, t.size, t_pos[0], t_pos[-1])
    write_h5(out_path, {}, {"summary": json.dumps(summary, sort_keys=True)})


# ---------------------------------------------------------------------------------- products

def _sha256(path, on_block=None) -> str:
    """SHA-256 of a file, read with one 4 MB buffer; ``on_block(offset, block)`` sees every block."""
    h = hashlib.sha256()
    buf = bytearray(1 << 22)
    view, pos = memoryview(buf), 0
    with open(path, "rb", buffering=0) as f:
        while n := f.readinto(buf):  # no copy per block
            h.update(view[:n])
            if on_block is not None:
                on_block(pos, view[:n])
            pos += n
    return h.hexdigest()


def _input_paths(plan: Plan) -> list:
    return [plan.input_files["config"], *plan.input_files["bags"], plan.input_files["sbet"],
            plan.input_files["pulses"], plan.input_files["calibration"]]


def _rel(plan: Plan, p) -> str:
    base = Path(plan.flight.config_path).parent
    try:
        return str(Path(p).resolve().relative_to(base.resolve()))
    except ValueError:
        return str(p)


def hash_inputs(plan: Plan, out_path) -> None:
    """SHA-256 of the small input files (config, calibration, SBET, pulses, bag metadata)."""
    hash_files(plan, plan.small_input_files, out_path)


def hash_bag_file(plan: Plan, i: int, out_path) -> None:
    """SHA-256 of one data file of the recording (a job per file, so that on a cluster the
    hashing of a recording split in parts runs on as many nodes)."""
    hash_files(plan, [plan.bag_data_files[i]], out_path)


def unpack_bag(plan: Plan, k: int, copy_path, hash_path) -> None:
    """A ROS 1 part with compressed chunks: its SHA-256, then its uncompressed copy for every
    reading job (each chunk decompressed once per run; the hash read puts the file in the page
    cache, so the disk reads it once)."""
    src = plan.flight.bags[k]
    hash_files(plan, [src], hash_path)
    t0 = time.monotonic()
    Path(copy_path).parent.mkdir(parents=True, exist_ok=True)
    st = unpack_ros1(src, copy_path)
    log.info("%s: %d chunks decompressed once into %s: %d messages, %.2f -> %.2f GB in %.1f s", src,
             st["chunks"], copy_path, st["messages"], st["bytes_in"] / 1e9, st["bytes_out"] / 1e9,
             time.monotonic() - t0)


def hash_files(plan: Plan, files, out_path) -> None:
    """SHA-256 of input files (ICD section 5 provenance) as JSON ``{path: hex}``, in jobs of
    their own so that they run while the frames are measured, not after; MCAP chunk CRCs are
    checked on the way. Logs its progress on long recordings."""
    total = sum(Path(p).stat().st_size for p in files)
    out, done, t0, last = {}, 0, time.monotonic(), time.monotonic()
    n_crc = 0
    for p in files:
        crc = ChunkCrcCheck(p) if Path(p).suffix == ".mcap" else None

        def on_block(pos, block, crc=crc):
            nonlocal done, last
            if crc is not None:  # the chunk checksums the zero-copy reader skips
                crc.update(pos, block)
            done += len(block)
            if time.monotonic() - last > 30.0:
                last = time.monotonic()
                log.info("hashing inputs: %.1f of %.1f GB, %.0f MB/s", done / 1e9, total / 1e9,
                         done / 1e6 / (last - t0))
        out[_rel(plan, p)] = _sha256(p, on_block)
        if crc is not None:
            n_crc += crc.checked
            if not crc.chunks and not crc.unchecked:
                log.warning("%s: MCAP file without chunks (noChunking, the fastwrite preset): no "
                            "checksums, damage to its pixels cannot be detected (docs/faults.md)", p)
            elif crc.unchecked:
                log.warning("%s: %d MCAP chunks carry no CRC (written with noChunkCRC, as the zstd_fast "
                            "and fastwrite presets do): damage to their pixels cannot be detected "
                            "(docs/faults.md)", p, crc.unchecked)
    log.info("hashed %d files, %.2f GB in %.1f s; %d MCAP chunk checksums verified", len(files),
             total / 1e9, time.monotonic() - t0, n_crc)
    tmp = Path(out_path).with_suffix(".tmp")
    write_text(tmp, json.dumps(out, sort_keys=True, indent=1))
    tmp.replace(out_path)


def provenance(plan: Plan, hashes: dict | None = None) -> dict:
    """Flight config, calibration and the SHA-256 of every input file (ICD section 5);
    ``hashes`` from the hashing jobs (computed here when None)."""
    fl = plan.flight
    with open(fl.calibration, encoding="utf-8") as f:
        calib = yaml.safe_load(f)
    if hashes is None:
        hashes = {_rel(plan, p): _sha256(p) for p in _input_paths(plan)}
    missing = sorted({_rel(plan, p) for p in _input_paths(plan)} - set(hashes))
    if missing:
        raise ValueError(f"provenance: no SHA-256 for {missing}")
    return {"flight_config": fl.raw, "calibration": calib, "sha256": dict(sorted(hashes.items()))}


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
        log.warning("SBET %s: records up to %.3g s off the uniform grid of %g s (record %d at %.9f s); the "
                    "trajectories are interpolated at the grid", fl.sbet, grid.max_offset_s, grid.dt_s,
                    grid.worst_record, t_sbet[grid.worst_record])
    return grid


def write_trajectories_stage(plan: Plan, traj, grid, epoch, attrs: dict, out_path) -> None:
    """``trajectories.h5``: both antennas on the grid of the SBET records."""
    for k in (1, 2):
        log.info("antenna %d: %d of %d POS epochs valid, rows %d .. %d of the grid (%g s from %.6f s)", k,
                 int(traj[k]["valid"].sum()), grid.n, traj[k]["row0"], traj[k]["row0"] + len(traj[k]["valid"]),
                 grid.dt_s, grid.t0_gps_s)
    write_trajectories(out_path, traj, grid, epoch, attrs)


def write_baseline_stage(plan: Plan, tracks, pos, attrs: dict, out_path, pulses, coverage, epoch) -> None:
    """``baseline.h5``: both antennas and the baseline at the pulse times, in blocks of
    :data:`pipeline.products.BLOCK_PULSES` pulses (memory does not grow with the flight beyond
    the pulse times themselves, 16 bytes a pulse)."""
    fl = plan.flight
    t, index = pulses
    radar = {"look_angle": fl.radar.look_angle_rad, "slant_range": fl.radar.slant_range_m}
    stats = {"valid": 0, "length_sum": 0.0, "s_len": [], "s_roll": []}
    t_start, last = time.monotonic(), time.monotonic()

    def blocks():
        nonlocal last
        for a, arrays in baseline_blocks(t, tracks[0], tracks[1], pos, radar, fl.processing.max_gap_s,
                                         coverage=coverage):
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
        log.info("baseline length %.6f m (mean), sigma %.3f mm (median); roll sigma %.2f arcsec (median)",
                 stats["length_sum"] / nv, 1e3 * np.nanmedian(s_len) if np.isfinite(s_len).any() else np.nan,
                 np.rad2deg(np.nanmedian(s_roll)) * 3600 if np.isfinite(s_roll).any() else np.nan)


def write_products_stage(plan: Plan, ant1, ant2, baseline_path, trajectories_path, hashes_paths=(),
                         done_path=None) -> None:
    """Both products in one job: if either cannot be written, the job fails and Snakemake
    removes both (each file is itself written atomically, :func:`pipeline.io.h5.write_h5`).
    The inputs are read, and hashed for the provenance, once for both. The trajectories are
    computed first: their first row sets the UTC epoch of both products, and a pulse is valid
    only where both orbits can be interpolated.

    The job writes them into ``<output_dir>/work/publish/`` and then ``done_path`` (the list of
    both, with their sizes); :func:`publish_products` (the rule ``publish_products``) then puts
    them in place, so the last good products stay until both new ones are complete
    (docs/faults.md)."""
    fl = plan.flight
    try:
        sbet = read_sbet(fl.sbet)
        pulses = read_pulses(fl.pulses)
        grid = check_time_base(fl, sbet.t_gps_s, pulses[0])
        pos = PosInterpolator(sbet, fl.processing.pos_max_gap_s)
        tracks = (load_track(ant1), load_track(ant2))
        hashes = None
        for p in hashes_paths:  # the hashing jobs' results, one JSON each
            hashes = {**(hashes or {}), **json.loads(Path(p).read_text())}
        attrs = root_attributes(fl.flight_id, fl.gps_week, provenance(plan, hashes))
        traj = trajectories_at(grid, tracks[0], tracks[1], pos, fl.processing.max_gap_s)
        epoch = products_epoch(grid, traj, pulses[0], fl.gps_week, fl.leap_seconds)
        coverage = orbit_coverage(grid, traj, epoch.offset_s)
        write_baseline_stage(plan, tracks, pos, attrs, baseline_path, pulses, coverage, epoch)
        write_trajectories_stage(plan, traj, grid, epoch, attrs, trajectories_path)
        if done_path is not None:
            done = {Path(p).name: Path(p).stat().st_size for p in (baseline_path, trajectories_path)}
            tmp = Path(done_path).with_suffix(".tmp")
            tmp.write_text(json.dumps(done, sort_keys=True))
            tmp.replace(done_path)
    except BaseException:
        for p in (baseline_path, trajectories_path, done_path):
            if p is not None:
                Path(p).unlink(missing_ok=True)
        raise


def publish_products(done_path, targets) -> None:
    """Put complete products in place: each target (``<output_dir>/<name>``) becomes a hard link
    of ``<name>`` beside ``done_path`` (written by :func:`write_products_stage` once both are
    complete, in ``work/publish/``: the same file system), made under a temporary name and
    renamed over the target (``os.replace``); a copy where hard links are not possible.
    Milliseconds for any size.

    The rule's input is ``done_path`` alone, not the products beside it: Snakemake touches a
    job's outputs when it ends, and a hard-linked output shares its inode (its time) with its
    source, which would then look newer than the other output.

    Snakemake deletes a job's outputs before the job starts, so the products of the last run
    stay until this step, which runs only once both new products are complete; were it
    interrupted in its milliseconds, the complete new products are still in ``work/publish/``
    and the next run publishes them (docs/faults.md).
    """
    done_path = Path(done_path)
    sizes = json.loads(done_path.read_text())
    for dst in map(Path, targets):
        src = done_path.parent / dst.name
        if sizes.get(dst.name) != src.stat().st_size:
            raise RuntimeError(f"{src}: size {src.stat().st_size}, but {done_path} records {sizes.get(dst.name)}")
        tmp = dst.with_name(f".{dst.name}.publish.tmp")
        tmp.unlink(missing_ok=True)
        try:
            os.link(src, tmp)
        except OSError:  # no hard links here (another file system, some network mounts)
            shutil.copyfile(src, tmp)
        os.replace(tmp, dst)


# ---------------------------------------------------------------------------------- runner

def run(smk, stage: str) -> None:
    """Entry point of the Snakemake scripts: logging to the rule's log, then the stage."""
    handlers = [logging.StreamHandler(open_write(smk.log[0])), logging.StreamHandler(sys.stderr)]
    logging.basicConfig(level=logging.INFO, handlers=handlers, force=True,
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    plan = from_params(smk.params["plan"])
    try:
        if stage == "check_inputs":
            check_inputs(plan, smk.output[0])
        elif stage == "decode_ranges":
            decode_ranges(plan, smk.wildcards["side"], smk.output[0])
        elif stage == "measure_frames":
            measure_chunk(plan, smk.wildcards["side"], int(smk.wildcards["chunk"]), smk.input["ranges"],
                          smk.input["nominal"], smk.output[0])
        elif stage == "estimate_nominal":
            estimate_nominal(plan, smk.wildcards["side"], smk.input["ranges"], smk.output[0])
        elif stage == "chain_frames":
            chain_frames(plan, smk.wildcards["side"], list(smk.input["chunks"]), smk.output[0])
        elif stage == "write_products":
            write_products_stage(plan, smk.input["ant1"], smk.input["ant2"], smk.output["baseline"],
                                 smk.output["trajectories"], list(smk.input["hashes"]), smk.output["done"])
        elif stage == "hash_inputs":
            hash_inputs(plan, smk.output[0])
        elif stage == "hash_bag_file":
            hash_bag_file(plan, int(smk.wildcards["i"]), smk.output[0])
        elif stage == "unpack_bag":
            unpack_bag(plan, int(smk.wildcards["part"]), smk.output["unpacked"], smk.output["hash"])
        elif stage == "write_report":
            from pipeline.report import write_report

            write_report(smk.output[0], baseline=smk.input["baseline"], calibration=smk.input["calibration"],
                         frames={s: smk.input[s] for s in ("ant1", "ant2")})
        else:
            raise ValueError(f"stage: unknown {stage!r}")
    except InputError as err:
        # bad input is not a bug: the message names the file, key and value; no traceback
        # (the job fails with exit status 2; insar-baseline run exits 2 on this log line)
        log.error("%s", err)
        raise SystemExit(2) from None
    except Exception:
        log.exception("stage %s failed", stage)
        raise
