"""Flight simulator: ICD-conformant inputs (bags, SBET, pulses, calibration, flight config)
from a scenario file, and the truth to check the products against.

A scenario is a YAML mapping; every key has a default in :data:`DEFAULTS` (the one place the
defaults live) and the file overrides any of them (nested mappings merge). ``docs/simulator.md``
describes every key. Geometry: each camera sits in the fuselage looking out along its wing
(camera z along body -y for antenna 1 on the left wing, +y for antenna 2), the target ~8 m away
nearly facing it (``R_cam_tgt`` close to identity, as in the paper's ground experiments).
"""

from __future__ import annotations

import copy
import datetime as dt
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import yaml
from scipy.spatial.transform import Rotation

from pipeline.calibration import SideCalibration
from pipeline.camera import Camera, Laser, Reflector, laser_range, project
from pipeline.frames import R_ned_body
from pipeline.io.h5 import write_h5
from pipeline.io.pulses import write_pulses
from pipeline.io.sbet import write_sbet
from pipeline.io.config import check_flight_id, dump_calibration
from pipeline.render import PAPER_LIKE, render_spots
from pipeline.sim import geometry
from pipeline.sim.kinematics import Aircraft, Mode, Wing, R_ecef_body
from pipeline.timebase import GPS_EPOCH_UNIX_S, SECONDS_PER_WEEK, gps_s_to_unix_ns, leap_seconds_for

DEFAULTS = {
    "flight_id": "sim-001",
    "seed": 1,
    "start_utc": "2024-06-01T10:00:00",
    "duration_s": 4.0,
    "write_leap_seconds": True,  # put leap_seconds in the flight config
    "bag": {"format": "ros2-mcap", "parts": 1, "encoding": "mono8", "receive_delay_s": 0.003},
    "aircraft": {
        "lat_deg": 34.2,
        "lon_deg": 108.9,
        "alt_m": 5000.0,
        "heading_deg": 75.0,
        "speed_mps": 90.0,
        # turbulence: NED offsets (m) and (roll, pitch, yaw) (rad)
        "turbulence": [
            {"freq_hz": 0.31, "translation_m": [0.2, 0.3, 0.8], "rotation_rad": [0.02, 0.01, 0.005]},
            {"freq_hz": 1.7, "translation_m": [0.02, 0.03, 0.1], "rotation_rad": [0.004, 0.002, 0.001]},
        ],
    },
    "pos": {"rate_hz": 200.0, "margin_s": 0.5},
    "radar": {
        "prf_hz": 2000.0,
        "wavelength": 0.056,
        "look_angle": 0.7853981634,
        "slant_range": 7071.0,
        "margin_s": 0.0,
    },
    "camera": {
        # intrinsics: the paper's camera (pipeline.sim.geometry.CAMERA)
        **{k: (list(v) if k == "distortion" else v) for k, v in geometry.CAMERA.items()},
        "rate_hz": 100.0,
        "jitter_s": 2.0e-5,
        "psf_sigma_px": PAPER_LIKE["psf_sigma_px"],
        "flux_e": 6500.0,
        "background_e": PAPER_LIKE["background_e"],
        "read_noise_e": PAPER_LIKE["read_noise_e"],
        "gain_e_per_dn": 2.5,
        "bit_depth": 8,
        "centroid_sigma": 0.03,  # what the calibration states (a priori)
        "glints": 0,
        "dropout_prob": 0.0,
    },
    "laser": {
        "rate_hz": 100.0,
        "sigma": 1.0e-4,
        "range_offset": 0.012,
        "min_range": 0.5,
        "max_range": 40.0,
        "invalid_prob": 0.0,
    },
    # the one LED layout, plate and antenna point of pipeline.sim.geometry (not mirror-symmetric:
    # a symmetric layout has an exact mirror ambiguity, docs/solver.md)
    "target": {
        "distance_m": geometry.TARGET_DISTANCE_M,
        "leds": geometry.LEDS_TGT.tolist(),
        "reflector": {"normal": geometry.REFLECTOR_NORMAL_TGT.tolist(), "offset": geometry.REFLECTOR_OFFSET_M},
        "t_tgt_ant": geometry.T_TGT_ANT.tolist(),
    },
    "sides": {
        "ant1": {
            "camera_time_offset": 0.0012,
            "laser_time_offset": -0.0007,
            "camera_phase_s": 0.0,
            "laser_phase_s": 0.0031,
            "modes": [
                {"freq_hz": 1.3, "amp_m": 0.02, "amp_rad": 0.002},
                {"freq_hz": 4.1, "amp_m": 0.004, "amp_rad": 0.0008},
                {"freq_hz": 8.7, "amp_m": 0.001, "amp_rad": 0.0002},
            ],
        },
        "ant2": {
            "camera_time_offset": -0.0009,
            "laser_time_offset": 0.0004,
            "camera_phase_s": 0.0043,
            "laser_phase_s": 0.0017,
            "modes": [
                {"freq_hz": 1.25, "amp_m": 0.02, "amp_rad": 0.002},
                {"freq_hz": 4.3, "amp_m": 0.004, "amp_rad": 0.0008},
                {"freq_hz": 9.1, "amp_m": 0.001, "amp_rad": 0.0002},
            ],
        },
    },
}

SIDES = ("ant1", "ant2")
TOPICS = {
    "ant1": {"image": "/cam1/image_raw", "range": "/lrf1/range"},
    "ant2": {"image": "/cam2/image_raw", "range": "/lrf2/range"},
}


def merge(base: dict, over: dict) -> dict:
    """Deep merge of mappings (lists and scalars in ``over`` replace)."""
    out = copy.deepcopy(base)
    for k, v in (over or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k] = merge(out[k], v)
        else:
            out[k] = copy.deepcopy(v)
    return out


def load_scenario(path) -> dict:
    """Scenario YAML merged onto :data:`DEFAULTS` (unknown top-level keys are an error)."""
    from pipeline.errors import InputError
    from pipeline.io.config import read_yaml

    over = read_yaml(path, "scenario") or {}  # the project's loader: no alias bombs, duplicates
    if not isinstance(over, dict):
        raise InputError(path, "<root>", over, "a scenario is a mapping of keys")
    over = over.get("scenario", over)
    for k in over:
        if k not in DEFAULTS:
            raise InputError(path, k, over[k], "unknown scenario key", f"use one of {sorted(DEFAULTS)}")
    sc = merge(DEFAULTS, over)
    check_flight_id(sc["flight_id"], path)  # it names folders (outputs/<flight_id>)
    return sc


@dataclass
class SimSide:
    calib: SideCalibration
    wing: Wing
    R_cam_tgt0: Rotation


def build_sides(sc: dict, rng: np.random.Generator) -> dict:
    cam_c, las_c, tgt_c = sc["camera"], sc["laser"], sc["target"]
    camera = Camera(
        int(cam_c["width"]),
        int(cam_c["height"]),
        float(cam_c["fx"]),
        float(cam_c["fy"]),
        float(cam_c["cx"]),
        float(cam_c["cy"]),
        np.asarray(cam_c["distortion"], float),
    )
    out = {}
    for side in SIDES:
        sd = sc["sides"][side]
        R_body_cam, t_body_cam = geometry.camera_mount(side)
        R_cam_tgt0 = Rotation.from_rotvec(rng.normal(0, 0.01, 3))
        t_cam_tgt0 = np.array([rng.normal(0, 0.02), rng.normal(0, 0.02), float(tgt_c["distance_m"])])
        laser = Laser(
            geometry.LASER_ORIGIN_CAM.copy(),
            geometry.LASER_DIRECTION_CAM.copy(),
            float(las_c["range_offset"]),
            float(las_c["sigma"]),
        )
        calib = SideCalibration(
            camera=camera,
            centroid_sigma_px=float(cam_c["centroid_sigma"]),
            camera_time_offset_s=float(sd["camera_time_offset"]),
            R_body_cam=R_body_cam,
            t_body_cam=t_body_cam,
            laser=laser,
            laser_time_offset_s=float(sd["laser_time_offset"]),
            leds_tgt=np.asarray(tgt_c["leds"], float),
            reflector=Reflector(np.asarray(tgt_c["reflector"]["normal"], float), float(tgt_c["reflector"]["offset"])),
            R_tgt_ant=Rotation.from_rotvec(rng.normal(0, 0.02, 3)),
            t_tgt_ant=np.asarray(tgt_c["t_tgt_ant"], float),
        )
        modes = []
        for m in sd["modes"]:
            direction = np.array([0.1, 0.15, 1.0]) * rng.uniform(0.8, 1.0, 3)
            rot = np.array([1.0, 0.4, 0.2]) * rng.uniform(0.6, 1.0, 3)
            modes.append(
                Mode(
                    float(m["freq_hz"]),
                    tuple(m["amp_m"] * direction / np.linalg.norm(direction)),
                    tuple(m["amp_rad"] * rot / np.linalg.norm(rot)),
                    float(rng.uniform(0, 2 * np.pi)),
                )
            )
        wing = Wing(R_body_cam * R_cam_tgt0, t_body_cam + R_body_cam.apply(t_cam_tgt0), tuple(modes))
        out[side] = SimSide(calib, wing, R_cam_tgt0)
    return out


def target_in_camera(s: SimSide, t_gps_s, t0_gps_s):
    """True ``R_cam_tgt`` and ``t_cam_tgt`` at GPS times."""
    R_body_tgt, t_body_tgt = s.wing.pose(t_gps_s, t0_gps_s)
    R_cam_body = s.calib.R_body_cam.inv()
    return R_cam_body * R_body_tgt, R_cam_body.apply(t_body_tgt - s.calib.t_body_cam)


def antenna_in_body(s: SimSide, t_gps_s, t0_gps_s):
    """True ``R_body_ant`` and ``p_body_ant`` at GPS times."""
    R_body_tgt, t_body_tgt = s.wing.pose(t_gps_s, t0_gps_s)
    return R_body_tgt * s.calib.R_tgt_ant, t_body_tgt + R_body_tgt.apply(s.calib.t_tgt_ant)


def _grid(t0, t1, rate_hz, phase_s, jitter_s, rng):
    n = int(np.floor((t1 - t0 - phase_s) * rate_hz)) + 1
    t = t0 + phase_s + np.arange(n) / rate_hz
    if jitter_s:
        t = t + rng.normal(0, jitter_s, n)
    return t[(t >= t0) & (t <= t1)]


#: Written first into a simulation's folder: marks it as the simulator's (with truth.h5).
SIM_MARKER = ".insar-simulation"


def check_sim_outdir(outdir) -> None:
    """``simulate`` writes into a new or empty folder, or over an earlier simulation (it has
    SIM_MARKER or the simulator's ``truth.h5``), never over a real flight's files."""
    from pipeline.errors import InputError

    outdir = Path(outdir)
    if outdir.exists() and not outdir.is_dir():
        raise InputError(outdir, "OUTDIR", str(outdir), "exists and is not a folder", "choose a new or empty folder")
    if (
        outdir.is_dir()
        and any(outdir.iterdir())
        and not (outdir / SIM_MARKER).is_file()
        and not (outdir / "truth.h5").is_file()
    ):
        names = sorted(p.name for p in outdir.iterdir())
        raise InputError(
            outdir,
            "OUTDIR",
            str(outdir),
            f"is not empty ({', '.join(names[:5])}"
            f"{', ...' if len(names) > 5 else ''}) and holds no simulation (no "
            f"{SIM_MARKER} nor truth.h5): simulating would overwrite flight.yaml, raw/ "
            "and truth.h5 there",
            "choose a new or empty folder",
        )


def simulate(sc: dict, outdir, *, output_dir=None, progress=None) -> Path:
    """Write a simulated flight under ``outdir``; return the path of its flight config.

    Layout: ``outdir/raw/`` (bags, sbet.out, pulses.csv, calibration.yaml), ``outdir/flight.yaml``
    and ``outdir/truth.h5``.
    """
    from pipeline.sim.bagwriter import BagWriter  # rosbags is imported only when writing bags

    outdir = Path(outdir)
    check_flight_id(sc["flight_id"], "<scenario>")
    check_sim_outdir(outdir)
    raw = outdir / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    (outdir / SIM_MARKER).write_text("written by pipeline.sim.flight.simulate\n")
    rng = np.random.default_rng(int(sc["seed"]))
    start = dt.datetime.fromisoformat(sc["start_utc"]).replace(tzinfo=dt.timezone.utc)
    leap = leap_seconds_for(start.date())
    gps_abs = start.timestamp() + leap - GPS_EPOCH_UNIX_S
    gps_week = int(gps_abs // SECONDS_PER_WEEK)
    t0 = gps_abs - gps_week * SECONDS_PER_WEEK  # GPS seconds of week at the start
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

    # POS (SBET) covering the flight plus a margin
    pm = float(sc["pos"]["margin_s"])
    t_pos = t0 - pm + np.arange(int(round((dur + 2 * pm) * sc["pos"]["rate_hz"])) + 1) / sc["pos"]["rate_hz"]
    _, lat, lon, alt, roll, pitch, heading = aircraft.state(t_pos)
    write_sbet(raw / "sbet.out", t_pos, lat, lon, alt, roll, pitch, heading, wander=0.0)

    # radar pulses
    rm = float(sc["radar"]["margin_s"])
    t_pulse = t0 + rm + np.arange(int(np.floor((dur - 2 * rm) * sc["radar"]["prf_hz"]))) / sc["radar"]["prf_hz"]
    write_pulses(raw / "pulses.csv", t_pulse)

    def to_stamp_ns(t_meas_gps, offset_s):
        # the recorder stamps t_meas - time_offset (the pipeline adds time_offset back)
        return gps_s_to_unix_ns(np.asarray(t_meas_gps) - offset_s, gps_week, leap)

    cam_c, las_c, bag_c = sc["camera"], sc["laser"], sc["bag"]
    delay_ns = int(float(bag_c["receive_delay_s"]) * 1e9)
    frame_truth, events, ranges = {}, [], {}
    for side in SIDES:
        s, sd = sides[side], sc["sides"][side]
        cal = s.calib
        t_frames = _grid(t0, t0 + dur, cam_c["rate_hz"], sd["camera_phase_s"], cam_c["jitter_s"], rng)
        R_ct, t_ct = target_in_camera(s, t_frames, t0)
        stamps = to_stamp_ns(t_frames, cal.camera_time_offset_s)
        uv_all = project(cal.camera, np.einsum("nij,kj->nki", R_ct.as_matrix(), cal.leds_tgt) + t_ct[:, None, :])
        frame_truth[side] = (t_frames, R_ct, t_ct, uv_all)
        events += [(int(st) + delay_ns, 0, side, i, int(st)) for i, st in enumerate(stamps)]
        t_rng = _grid(t0, t0 + dur, las_c["rate_hz"], sd["laser_phase_s"], 0.0, rng)
        R_r, t_r = target_in_camera(s, t_rng, t0)
        r_true, _ = laser_range(cal.laser, cal.reflector, R_r, t_r)
        r_meas = r_true + rng.normal(0, cal.laser.sigma, r_true.size)
        r_meas[rng.random(r_true.size) < las_c["invalid_prob"]] = np.nan
        ranges[side] = r_meas
        rstamps = to_stamp_ns(t_rng, cal.laser_time_offset_s)
        events += [(int(st) + delay_ns, 1, side, i, int(st)) for i, st in enumerate(rstamps)]
    events.sort()
    parts = max(1, int(bag_c["parts"]))
    part_edges = np.linspace(events[0][0], events[-1][0] + 1, parts + 1)[1:-1] if events else []
    first = raw / ("flight.bag" if bag_c["format"] == "ros1" else "flight")
    n_img = sum(1 for e in events if e[1] == 0)
    done = 0
    with BagWriter(first, bag_c["format"]) as writer:
        part = 0
        for receive_ns, kind, side, i, stamp in events:
            while part < len(part_edges) and receive_ns >= part_edges[part]:
                writer.new_part()
                part += 1
            cal = sides[side].calib
            if kind == 1:
                writer.add_range(
                    TOPICS[side]["range"],
                    stamp,
                    float(ranges[side][i]),
                    float(las_c["min_range"]),
                    float(las_c["max_range"]),
                    receive_ns=receive_ns,
                )
                continue
            uv = frame_truth[side][3][i]
            keep = rng.random(3) >= cam_c["dropout_prob"]
            glints = None
            if cam_c["glints"]:
                glints = np.column_stack(
                    [
                        rng.uniform(0, cal.camera.width, cam_c["glints"]),
                        rng.uniform(0, cal.camera.height, cam_c["glints"]),
                    ]
                )
            img = render_spots(
                uv[keep],
                (cal.camera.height, cal.camera.width),
                psf_sigma_px=cam_c["psf_sigma_px"],
                flux_e=cam_c["flux_e"],
                background_e=cam_c["background_e"],
                read_noise_e=cam_c["read_noise_e"],
                gain_e_per_dn=cam_c["gain_e_per_dn"],
                bit_depth=int(cam_c["bit_depth"]),
                rng=rng,
                glints_uv_px=glints,
            )
            writer.add_image(TOPICS[side]["image"], stamp, img, encoding=bag_c["encoding"], receive_ns=receive_ns)
            done += 1
            if progress and done % 200 == 0:
                progress(f"rendered {done}/{n_img} frames")
        bag_paths = list(writer.paths)

    calib = {side: sides[side].calib for side in SIDES}
    dump_calibration(calib, raw / "calibration.yaml")
    flight = {
        "flight_id": sc["flight_id"],
        "gps_week": gps_week,
        "bags": [str(Path(p).relative_to(outdir)) for p in bag_paths],
        "sbet": "raw/sbet.out",
        "pulses": "raw/pulses.csv",
        "calibration": "raw/calibration.yaml",
        "topics": TOPICS,
        "radar": {k: float(sc["radar"][k]) for k in ("wavelength", "look_angle", "slant_range")},
        "output_dir": str(output_dir if output_dir is not None else Path("outputs") / sc["flight_id"]),
    }
    if sc["write_leap_seconds"]:
        flight["leap_seconds"] = int(leap)
    with open(outdir / "flight.yaml", "w", encoding="utf-8") as f:
        yaml.safe_dump(flight, f, sort_keys=False)
    write_truth(outdir / "truth.h5", sides, aircraft, t0, t_pulse, frame_truth)
    return outdir / "flight.yaml"


def write_truth(path, sides, aircraft, t0, t_pulse, frame_truth) -> None:
    """Truth at the pulse times (same dataset names as baseline.h5) and per frame."""
    p_ecef_body, lat, lon, alt, roll, pitch, heading = aircraft.state(t_pulse)
    R_eb = R_ecef_body(lat, lon, roll, pitch, heading)
    R_nb = R_ned_body(roll, pitch, heading)
    ds = {"/pulse/time": (t_pulse, {"units": "s"})}
    p_body = {}
    for k, side in ((1, "ant1"), (2, "ant2")):
        R_ba, p_ba = antenna_in_body(sides[side], t_pulse, t0)
        p_body[k] = p_ba
        ds[f"/antenna{k}/position_body"] = (p_ba, {"units": "m"})
        ds[f"/antenna{k}/position_ecef"] = (p_ecef_body + R_eb.apply(p_ba), {"units": "m"})
        ds[f"/antenna{k}/attitude_body"] = (R_ba.as_quat(), {"units": "1"})
        ds[f"/antenna{k}/attitude_ned"] = ((R_nb * R_ba).as_quat(), {"units": "1"})
    B_body = p_body[2] - p_body[1]
    B_ned = R_nb.apply(B_body)
    b_cross = -np.sin(heading) * B_ned[:, 0] + np.cos(heading) * B_ned[:, 1]
    ds["/baseline/vector_body"] = (B_body, {"units": "m"})
    ds["/baseline/vector_ned"] = (B_ned, {"units": "m"})
    ds["/baseline/length"] = (np.linalg.norm(B_body, axis=1), {"units": "m"})
    ds["/baseline/roll_angle"] = (np.arctan2(-B_ned[:, 2], b_cross), {"units": "rad"})
    for side, (t_f, R_ct, t_ct, uv) in frame_truth.items():
        ds[f"/frames/{side}/t_gps_s"] = (t_f, {"units": "s"})
        ds[f"/frames/{side}/q_cam_tgt"] = (R_ct.as_quat(), {"units": "1"})
        ds[f"/frames/{side}/t_cam_tgt"] = (t_ct, {"units": "m"})
        ds[f"/frames/{side}/uv_px"] = (uv, {"units": "px"})
    write_h5(path, ds, {"t0_gps_s": t0})
