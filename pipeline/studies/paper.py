"""The paper's ground experiments (section 4, Tables 4 and 5) simulated through the real image path.

    python -m pipeline.studies.paper --out outputs/paper [--repeats 20] [--flat-repeats 5]
                                     [--seed 2024] [--jobs 2]

Every frame goes through the production chain: true pose -> LED pixels (:func:`pipeline.camera.
project_leds`) -> noisy 1600x1200 8-bit frame (:func:`pipeline.render.render_spots`, paper-like
spots, ``PAPER_LIKE``) -> the DAG's measurement engine (:func:`pipeline.measure.measure_frames`,
the same call as the ``measure_frames`` step): the frames of a run form one track segment of a
100 Hz camera; the first is searched whole (:func:`pipeline.leds.detect_spots`) and its LEDs
identified by the triple search with the range and the nominal orientation
(:mod:`pipeline.correspond`), every later frame is measured in windows around the previous
frame's LED centres (:func:`pipeline.leds.detect_in_windows`), and all are solved from 3 LEDs +
1 laser range (:func:`pipeline.resection.solve_poses`) with the first pose as the prior. The
laser is read at each frame's time: the true range plus N(0, 0.1 mm).

Setup (paper section 4.1, Table 3): camera 1600x1200 px, 7.4 um pixels, 56.2 mm lens
(fx = fy = 56.2/0.0074 = 7594.6 px), principal point (874.32, 618.73), no distortion; target
~8 m away, near-normal photography (``R_cam_tgt`` = rotation vector (0.004, -0.006, 0.002) rad,
i.e. < 0.4 deg from camera-parallel); reflector plate z_tgt = 0 facing the camera.

Axis mapping. The paper's camera frame (CCS, section 3, Fig. 3/4) has X horizontal in the image,
Y along the optical axis and Z vertical in the image (up); its angles are omega about X, phi about
Y (the optical axis), kappa about Z, with R = R_kappa R_phi R_omega (eq 15). Our ``cam`` is
OpenCV's: x right (columns), y down (rows), z forward. Hence

    paper X = cam +x,   paper Y = cam +z,   paper Z (up) = cam -y;
    omega = rotation about cam +x,  kappa = rotation about cam -y,  phi = about cam +z.

``tgt`` is parallel to ``cam`` at the nominal pose (x right, y down, z away from the camera).
The paper's "X (horizontal)" rail moves along cam +x, "Z (vertical)" along cam -y (up).

Experiments (21 frames each, centred on the nominal pose):

* omega / kappa (Table 4): the turntable turns the target in 0.25 deg steps about cam +x / cam -y,
  the turntable axis passing through the antenna reference point. Measured step = component along
  the nominal axis of the rotation vector of ``R_cam_tgt[k+1] R_cam_tgt[k]^T`` (in ``cam``; equal
  to the difference of the paper's omega / kappa to first order, and linear in the noise).
* X / Z / XZ (Table 5): the rail translates the target by 10 mm per frame along X, Z, or 10 mm
  in X and 10 mm in Z (nominal 14.142 mm). Measured step = Euclidean distance between consecutive
  antenna reference points ``p_cam_ant = t_cam_tgt + R_cam_tgt t_tgt_ant`` (ICD section 1), as
  the paper measures antenna centres.

Step errors are ``measured step - nominal step``; "RMS" is ``sqrt(mean(error^2))`` over the 20
steps of one 21-frame run (about the nominal, so a bias counts). Straightness of the diagonal run:
the 21 antenna points are fitted with a least-squares 3-D line (principal axis); straightness is
the MAXIMUM perpendicular distance from that line, reported in the rail's plane (the component
perpendicular to the line within the cam x-y plane, the plane of the 2-D rail motion) and in 3-D
(including the line-of-sight component, dominated by the 0.1 mm range noise); RMS values too.

LED layout (``pipeline.sim.geometry.PAPER_LEDS_TGT``, the paper-replication target, not the
simulator's layout): ~0.8 m apart in X as in the paper, one LED raised 0.40 m out of the plate
plane towards the camera; nearly isosceles (LED 0 0.808 / 0.813 m from LEDs 1 / 2), so close to
mirror-symmetric, which at this study's pose is harmless (docs/paper.md). The flat layout
``PAPER_LEDS_FLAT_TGT`` (same x, y, all
z = 0: a triangle facing the camera) is kept for the comparison: its tilts (omega, kappa) are
observable only through second-order foreshortening, the CRB is ~20x larger (``layout_crb``).

CRB prediction of a step: ``s_k = g_{k+1} . e_{k+1} - g_k . e_k`` with e the per-frame pose error
(independent frames, covariance F^-1 from :func:`pipeline.crb.crb_covariance` at the true pose,
sigma_px = :func:`pipeline.render.centroid_crb_px`) and g the gradient of the stepped quantity
(``(0, a)`` for an angle about axis a, ``u^T [I, -[R t_tgt_ant]x]`` for a displacement along u).
So one step has variance ~2x the one-frame bound (the sqrt(2) rule) and neighbouring steps share a
frame: correlation -1/2. That leaves E[RMS^2] unchanged but widens the spread of a 20-step RMS
(relative sd ~0.19 instead of ~0.16 for independent steps) and makes the mean step telescope,
``mean = (x_20 - x_0)/20`` (sd sqrt(2) sigma / 20, not / sqrt(20)). The distribution of the RMS
(one run, and the mean over the repeats) is sampled from the exact step covariance.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import brentq
from scipy.spatial.transform import Rotation

from pipeline.camera import laser_range, project_leds, skew
from pipeline.calibration import SideCalibration
from pipeline.crb import crb_covariance, pose_sigmas
from pipeline.measure import FrameTable, gps_times, measure_frames
from pipeline.render import centroid_crb_px, render_spots
from pipeline.resection import PoseStatus
from pipeline.sim import geometry
from pipeline.sim.geometry import PAPER_LEDS_FLAT_TGT, PAPER_LEDS_TGT, PAPER_T_TGT_ANT
from pipeline.studies.montecarlo import Geometry, default_geometry

__all__ = [
    "PAPER",
    "PAPER_LEDS_TGT",
    "PAPER_LEDS_FLAT_TGT",
    "PAPER_T_TGT_ANT",
    "Experiment",
    "paper_geometry",
    "experiments",
    "study_calibration",
    "measure_run",
    "run_sequence",
    "measure_steps",
    "straightness",
    "crb_prediction",
    "layout_crb",
    "invert_sigma_px",
    "run_study",
    "main",
]

ARCSEC_PER_RAD = 180.0 / math.pi * 3600.0

# Paper, Tables 4 and 5 and section 4.3: mean step, RMS of the step errors, nominal step.
PAPER = {
    "omega": dict(mean=0.2547, rms=67.7, nominal=0.25, unit_mean="deg", unit_rms="arcsec"),
    "kappa": dict(mean=0.2513, rms=70.0, nominal=0.25, unit_mean="deg", unit_rms="arcsec"),
    "X": dict(mean=9.98, rms=0.11, nominal=10.00, unit_mean="mm", unit_rms="mm"),
    "Z": dict(mean=10.01, rms=0.08, nominal=10.00, unit_mean="mm", unit_rms="mm"),
    "XZ": dict(mean=14.12, rms=0.08, nominal=14.14, unit_mean="mm", unit_rms="mm"),
    "straightness_mm": 0.17,
}

# The target is the paper-replication target of pipeline.sim.geometry, not the simulator's
# layout: PAPER_LEDS_TGT (LED centres in tgt [m]: x right, y down, z away from the camera; plate
# z = 0), LEDs 0 and 1 0.80 m apart in X as in the paper, LED 2 on a 0.40 m post towards the
# camera, LED 1 0.05 m proud of the plate and 0.10 m lower than LED 0; nearly isosceles
# (geometry.mirror_residual_m: 3.7 mm; docs/paper.md). Its flat counterpart PAPER_LEDS_FLAT_TGT,
# the antenna reference (phase-centre) point PAPER_T_TGT_ANT: 0.15 m behind the plate, 0.05 m
# below its origin (the antenna sits behind its LED plate).

N_FRAMES = 21
STEP_ANGLE_RAD = math.radians(0.25)
STEP_M = 0.010
ROTVEC_NOMINAL = (0.004, -0.006, 0.002)  # rad: near-normal photography
T_NOMINAL = (0.0, 0.0, geometry.TARGET_DISTANCE_M)  # m
SIGMA_RANGE_M = 1e-4  # laser, paper section 4.1
# The frames of a run as the engine reads them: a 100 Hz camera from a whole second (so one track
# segment of 1 s holds the run), in a fixed GPS week; the range interpolated within 50 ms.
STAMP0_NS = 1_717_236_000 * 1_000_000_000  # 2024-06-01T10:00:00 UTC
FRAME_DT_NS = 10_000_000
RESET_NS = 1_000_000_000
GPS_WEEK, LEAP_SECONDS = 2316, 18
RANGE_MAX_GAP_S = 0.05
_AXES_CAM = {"omega": (1.0, 0.0, 0.0), "kappa": (0.0, -1.0, 0.0)}  # paper X, paper Z (up)
_DIRS_CAM = {"X": (1.0, 0.0, 0.0), "Z": (0.0, -1.0, 0.0), "XZ": (1.0, -1.0, 0.0)}
NAMES = ("omega", "kappa", "X", "Z", "XZ")
LAYOUTS = {"3d": PAPER_LEDS_TGT, "flat": PAPER_LEDS_FLAT_TGT}


@dataclass(frozen=True)
class Experiment:
    """One 21-frame run: true poses and what a step is.

    name : "omega", "kappa" (turntable) or "X", "Z", "XZ" (rail)
    kind : "rotation" or "translation"
    R_cam_tgt : Rotation (N); t_cam_tgt : (N, 3) m, true poses
    direction_cam : (3,) unit rotation axis (rotation) or unit step direction (translation) in cam
    nominal_step : rad (rotation) or m (translation)
    """

    name: str
    kind: str
    R_cam_tgt: Rotation
    t_cam_tgt: np.ndarray
    direction_cam: np.ndarray
    nominal_step: float


def paper_geometry(leds_tgt: np.ndarray = PAPER_LEDS_TGT) -> Geometry:
    """Paper camera and laser at the nominal near-normal pose (``montecarlo.default_geometry``:
    the simulator's camera, plate and laser origin), with the paper-replication target."""
    return default_geometry(
        leds_tgt,
        sigma_px=centroid_crb_px(),
        sigma_range_m=SIGMA_RANGE_M,
        rotvec=ROTVEC_NOMINAL,
        t=T_NOMINAL,
        aim_tgt=(0.0, 0.05, 0.0),
    )


def experiments(geo: Geometry, t_tgt_ant: np.ndarray = PAPER_T_TGT_ANT, n_frames: int = N_FRAMES):
    """The five runs of Tables 4 and 5 (true poses), centred on the geometry's nominal pose."""
    k = np.arange(n_frames) - (n_frames - 1) / 2.0
    R0, t0 = geo.R_cam_tgt, geo.t_cam_tgt
    c_cam = t0 + R0.apply(t_tgt_ant)  # turntable axis through the antenna reference point
    out = []
    for name in ("omega", "kappa"):
        a = np.asarray(_AXES_CAM[name])
        turn = Rotation.from_rotvec(np.outer(k * STEP_ANGLE_RAD, a))
        out.append(Experiment(name, "rotation", turn * R0, c_cam + turn.apply(t0 - c_cam), a, STEP_ANGLE_RAD))
    for name in ("X", "Z", "XZ"):
        step = STEP_M * np.asarray(_DIRS_CAM[name])
        out.append(
            Experiment(
                name,
                "translation",
                Rotation.concatenate([R0] * n_frames),
                t0 + np.outer(k, step),
                step / np.linalg.norm(step),
                float(np.linalg.norm(step)),
            )
        )
    return out


# ------------------------------------------------------------------------------ image path


def study_calibration(geo: Geometry, t_tgt_ant: np.ndarray = PAPER_T_TGT_ANT) -> SideCalibration:
    """The geometry as the calibration of one side, as the measurement engine takes it: centroid
    sigma and laser sigma the study's, no time offsets, camera at the body origin."""
    return SideCalibration(
        camera=geo.camera,
        centroid_sigma_px=float(geo.sigma_px),
        camera_time_offset_s=0.0,
        R_body_cam=Rotation.identity(),
        t_body_cam=np.zeros(3),
        laser=geo.laser,
        laser_time_offset_s=0.0,
        leds_tgt=geo.leds_tgt,
        reflector=geo.reflector,
        R_tgt_ant=Rotation.identity(),
        t_tgt_ant=np.asarray(t_tgt_ant, float),
    )


def measure_run(frames, cal: SideCalibration, ranges: dict, nominal) -> FrameTable:
    """The frames of one run through the measurement engine (:func:`pipeline.measure.measure_frames`),
    the one the DAG uses: one track segment per run (stamps within one :data:`RESET_NS`)."""
    return measure_frames(
        frames,
        cal,
        ranges,
        gps_week=GPS_WEEK,
        leap_seconds=LEAP_SECONDS,
        reset_ns=RESET_NS,
        range_max_gap_s=RANGE_MAX_GAP_S,
        nominal=nominal,
    )


def run_sequence(geo: Geometry, exp: Experiment, rng: np.random.Generator):
    """Render the frames of one run and measure them with the DAG's engine.

    The frames are stamped :data:`FRAME_DT_NS` apart from :data:`STAMP0_NS` (a 100 Hz camera, one
    track segment), the laser read at each frame's time (true range + N(0, sigma)); the engine
    interpolates the readings to the frames (at the readings' own times: the readings), tracks
    the LEDs in windows from frame to frame after a full search of the first frame (triple
    search with the range and the nominal orientation), and solves every frame with the first
    pose as the prior. The nominal pose is the run's centre pose (the mounting pose the DAG's
    ``estimate_nominal`` would find).

    Returns
    -------
    dict: R_cam_tgt Rotation (N) (identity where no pose), t_cam_tgt (N, 3) m (NaN where no pose),
    valid (N,) bool, status (N,) uint8, n_spots (N,) (spots of a full search; -1 for a frame
    measured in its tracking windows), full_search (N,) bool, ambiguous (N,) bool (solver flag),
    assigned (N,) bool (3 LEDs found), table (the FrameTable).
    """
    cam, leds = geo.camera, geo.leds_tgt
    n = len(exp.t_cam_tgt)
    uv_true, _ = project_leds(cam, exp.R_cam_tgt, exp.t_cam_tgt, leds)
    r_true, _ = laser_range(geo.laser, geo.reflector, exp.R_cam_tgt, exp.t_cam_tgt)
    range_m = r_true + rng.normal(0.0, geo.sigma_range_m, n)
    stamps = STAMP0_NS + FRAME_DT_NS * np.arange(n, dtype=np.int64)
    ranges = {
        "/t_gps_s": gps_times(stamps, GPS_WEEK, LEAP_SECONDS, 0.0),
        "/range_m": range_m,
        "/valid": np.ones(n, bool),
        "/outlier": np.zeros(n, bool),
    }
    # rendered one at a time as the engine reads them (noise drawn in frame order)
    frames = ((int(stamps[k]), render_spots(uv_true[k], (cam.height, cam.width), rng=rng)) for k in range(n))
    table = measure_run(frames, study_calibration(geo), ranges, (geo.R_cam_tgt, geo.t_cam_tgt))
    valid = np.all(np.isfinite(table.q_cam_tgt), axis=1)
    R_est = Rotation.from_quat(np.where(valid[:, None], table.q_cam_tgt, [0.0, 0.0, 0.0, 1.0]))
    return dict(
        R_cam_tgt=R_est,
        t_cam_tgt=table.t_cam_tgt,
        valid=valid,
        status=table.status,
        n_spots=table.n_spots,
        full_search=table.full_search,
        ambiguous=(table.status & int(PoseStatus.AMBIGUOUS)) != 0,
        assigned=np.all(np.isfinite(table.uv_px), axis=(1, 2)),
        table=table,
    )


def antenna_points(R_cam_tgt: Rotation, t_cam_tgt: np.ndarray, t_tgt_ant: np.ndarray = PAPER_T_TGT_ANT):
    """``p_cam_ant = t_cam_tgt + R_cam_tgt t_tgt_ant`` (N, 3) m (ICD section 1)."""
    return np.asarray(t_cam_tgt, float) + R_cam_tgt.apply(np.asarray(t_tgt_ant, float))


def measure_steps(
    exp: Experiment,
    R_cam_tgt: Rotation,
    t_cam_tgt: np.ndarray,
    valid: np.ndarray,
    t_tgt_ant: np.ndarray = PAPER_T_TGT_ANT,
) -> np.ndarray:
    """Measured steps (N-1,) [rad or m] between consecutive frames; NaN unless both are valid."""
    valid = np.asarray(valid, bool)
    if exp.kind == "rotation":
        R = R_cam_tgt.as_matrix()
        rel = Rotation.from_matrix(R[1:] @ np.swapaxes(R[:-1], 1, 2)).as_rotvec()  # in cam
        s = rel @ exp.direction_cam
    else:
        p = antenna_points(R_cam_tgt, t_cam_tgt, t_tgt_ant)
        s = np.linalg.norm(np.diff(p, axis=0), axis=1)
    return np.where(valid[1:] & valid[:-1], s, np.nan)


def straightness(p_cam: np.ndarray, plane_normal_cam=(0.0, 0.0, 1.0)) -> dict:
    """Deviation of points (..., N, 3) m from their least-squares 3-D line (principal axis).

    Returns max and RMS of the perpendicular distance in 3-D and of its component in the plane
    with normal ``plane_normal_cam`` (the rail plane, cam x-y), each (...,) m. NaN rows dropped
    (only for a single set of points).
    """
    p = np.asarray(p_cam, float)
    if p.ndim == 2:
        p = p[np.all(np.isfinite(p), axis=1)][None]
        squeeze = True
    else:
        squeeze = False
    c = p.mean(axis=-2, keepdims=True)
    q = p - c
    _, _, vt = np.linalg.svd(q, full_matrices=False)
    d = vt[..., 0, :]  # (..., 3) line direction
    perp = q - np.einsum("...k,...j->...kj", np.einsum("...kj,...j->...k", q, d), d)
    w = np.cross(np.asarray(plane_normal_cam, float), d)
    w = w / np.linalg.norm(w, axis=-1, keepdims=True)
    inplane = np.abs(np.einsum("...kj,...j->...k", perp, w))
    dist3 = np.linalg.norm(perp, axis=-1)
    out = dict(
        max_inplane=inplane.max(-1),
        rms_inplane=np.sqrt((inplane**2).mean(-1)),
        max_3d=dist3.max(-1),
        rms_3d=np.sqrt((dist3**2).mean(-1)),
    )
    return {k: (float(v[0]) if squeeze else v) for k, v in out.items()}


def _job(args):
    """One (layout, experiment, repeat) run in a worker: metrics only (small to pickle)."""
    layout, exp_index, repeat, seed = args
    geo = paper_geometry(LAYOUTS[layout])
    exp = experiments(geo)[exp_index]
    rng = np.random.default_rng([seed, list(LAYOUTS).index(layout), exp_index, repeat])
    res = run_sequence(geo, exp, rng)
    steps = measure_steps(exp, res["R_cam_tgt"], res["t_cam_tgt"], res["valid"])
    out = dict(
        layout=layout,
        name=exp.name,
        repeat=repeat,
        steps=steps,
        n_valid=int(res["valid"].sum()),
        n_ambiguous=int(res["ambiguous"].sum()),
        n_unassigned=int((~res["assigned"]).sum()),
        n_full_search=int(res["full_search"].sum()),
        n_extra_spots=int(np.sum(np.maximum(res["n_spots"] - 3, 0))),
    )
    if exp.kind == "translation":
        p = antenna_points(res["R_cam_tgt"], res["t_cam_tgt"])
        out["straightness"] = straightness(p)
    return out


# ------------------------------------------------------------------------------ CRB


def _step_gradients(exp: Experiment, t_tgt_ant: np.ndarray = PAPER_T_TGT_ANT) -> np.ndarray:
    """(N, 6) gradient of the stepped quantity w.r.t. the pose error x = (t, theta) of each frame."""
    n = len(exp.t_cam_tgt)
    if exp.kind == "rotation":
        return np.concatenate([np.zeros((n, 3)), np.tile(exp.direction_cam, (n, 1))], axis=1)
    Ra = exp.R_cam_tgt.apply(np.asarray(t_tgt_ant, float))
    G = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -skew(Ra)], axis=-1)  # (N, 3, 6)
    return np.einsum("i,nij->nj", exp.direction_cam, G)


def _frame_crb(geo: Geometry, exp: Experiment, sigma_px: float) -> np.ndarray:
    return crb_covariance(
        geo.camera,
        geo.laser,
        geo.reflector,
        geo.leds_tgt,
        exp.R_cam_tgt,
        exp.t_cam_tgt,
        sigma_px=sigma_px,
        sigma_range_m=geo.sigma_range_m,
    )


def step_covariance(
    geo: Geometry, exp: Experiment, sigma_px: float, t_tgt_ant: np.ndarray = PAPER_T_TGT_ANT
) -> np.ndarray:
    """CRB covariance (N-1, N-1) of the step errors: tridiagonal, neighbours share a frame."""
    C = _frame_crb(geo, exp, sigma_px)
    g = _step_gradients(exp, t_tgt_ant)
    v = np.einsum("ni,nij,nj->n", g, C, g)  # one-frame variance of the stepped quantity
    S = np.diag(v[1:] + v[:-1])
    off = -v[1:-1]
    S[np.arange(len(off)), np.arange(1, len(off) + 1)] = off
    S[np.arange(1, len(off) + 1), np.arange(len(off))] = off
    return S


def crb_rms(geo: Geometry, exp: Experiment, sigma_px: float) -> float:
    """CRB-predicted RMS of the step errors, ``sqrt(E[RMS^2]) = sqrt(tr S / n)``."""
    S = step_covariance(geo, exp, sigma_px)
    return float(np.sqrt(np.trace(S) / len(S)))


def crb_prediction(
    geo: Geometry, exp: Experiment, sigma_px: float, n_repeats: int, rng: np.random.Generator, n_samples: int = 4000
) -> dict:
    """CRB prediction of the step statistics of ``n_repeats`` 21-frame runs (units rad or m).

    rms : sqrt(E[RMS^2]); one_frame_sqrt2 : sqrt(2) x the mean one-frame bound of the stepped
    quantity (the two agree: frames are independent); rms_q : 0.1/2.5/50/97.5/99.9 % quantiles of
    one run's RMS; mean_rms_q : same for the mean of n_repeats runs' RMS; bias : expected bias of the
    measured step (0 for angles; for the Euclidean step length the perpendicular error adds
    ``tr(P_perp C_d) / (2 L)``, ~1 um here, not in rms); rms_rel_sd : relative sd of
    one RMS (with the -1/2 neighbour correlation); sd_mean_step : sd of one run's mean step.
    """
    S = step_covariance(geo, exp, sigma_px)
    n = len(S)
    C = _frame_crb(geo, exp, sigma_px)
    g = _step_gradients(exp)
    v = np.einsum("ni,nij,nj->n", g, C, g)
    L = np.linalg.cholesky(S)
    z = rng.standard_normal((n_samples, max(n_repeats, 1), n)) @ L.T
    rms = np.sqrt(np.mean(z**2, axis=-1))
    qs = [0.1, 2.5, 50, 97.5, 99.9]
    ind = rng.standard_normal((n_samples, n)) * np.sqrt(np.diag(S))  # same variances, independent
    bias = 0.0
    if exp.kind == "translation":
        # |d| of a noisy step is biased by the perpendicular error: E|d| ~ L + tr(P_perp C_d) / (2 L)
        Ra = exp.R_cam_tgt.apply(PAPER_T_TGT_ANT)
        G = np.concatenate([np.broadcast_to(np.eye(3), (len(C), 3, 3)), -skew(Ra)], axis=-1)
        Cp = G @ C @ np.swapaxes(G, 1, 2)
        Cd = Cp[1:] + Cp[:-1]
        u = exp.direction_cam
        perp = np.trace(Cd, axis1=1, axis2=2) - np.einsum("i,nij,j->n", u, Cd, u)
        bias = float(np.mean(perp) / (2.0 * exp.nominal_step))
    return dict(
        bias=bias,
        rms=float(np.sqrt(np.trace(S) / n)),
        one_frame_sqrt2=float(np.sqrt(2.0 * v.mean())),
        rms_q=np.percentile(rms[:, 0], qs).tolist(),
        mean_rms_q=np.percentile(rms.mean(1), qs).tolist(),
        rms_rel_sd=float(rms[:, 0].std() / rms[:, 0].mean()),
        rms_rel_sd_independent=float(np.sqrt((ind**2).mean(1)).std() / np.sqrt((ind**2).mean(1)).mean()),
        sd_mean_step=float(np.sqrt(S.sum()) / n),
        quantile_levels=qs,
    )


def crb_straightness(
    geo: Geometry,
    exp: Experiment,
    sigma_px: float,
    rng: np.random.Generator,
    n_samples: int = 4000,
    t_tgt_ant: np.ndarray = PAPER_T_TGT_ANT,
) -> dict:
    """Sampled straightness (mean and 2.5/50/97.5 % quantiles, m) with CRB antenna-point errors."""
    C = _frame_crb(geo, exp, sigma_px)
    n = len(C)
    Ra = exp.R_cam_tgt.apply(t_tgt_ant)
    G = np.concatenate([np.broadcast_to(np.eye(3), (n, 3, 3)), -skew(Ra)], axis=-1)
    Cp = G @ C @ np.swapaxes(G, 1, 2)
    Lp = np.linalg.cholesky(Cp)  # (N, 3, 3)
    e = np.einsum("nij,snj->sni", Lp, rng.standard_normal((n_samples, n, 3)))
    p = antenna_points(exp.R_cam_tgt, exp.t_cam_tgt, t_tgt_ant)[None] + e
    s = straightness(p)
    return {k: dict(mean=float(v.mean()), q=np.percentile(v, [2.5, 50, 97.5]).tolist()) for k, v in s.items()}


def layout_crb(sigma_px: float | None = None) -> dict:
    """One-frame CRB at the nominal pose, 3-D vs flat layout, with and without the range.

    Returns {layout: {"range": bool: (6,) sigmas (m, m, m, rad, rad, rad)}}; antenna point sigmas too.
    """
    sigma_px = centroid_crb_px() if sigma_px is None else sigma_px
    out = {}
    for name, leds in LAYOUTS.items():
        g = paper_geometry(leds)
        out[name] = {}
        for use_range in (True, False):
            C = crb_covariance(
                g.camera,
                g.laser,
                g.reflector,
                g.leds_tgt,
                g.R_cam_tgt,
                g.t_cam_tgt[None],
                sigma_px=sigma_px,
                sigma_range_m=g.sigma_range_m if use_range else None,
            )[0]
            p, a = pose_sigmas(C)
            Ra = g.R_cam_tgt.apply(PAPER_T_TGT_ANT)
            G = np.concatenate([np.eye(3), -skew(Ra)], axis=-1)
            out[name][use_range] = dict(pose=np.concatenate([p, a]), ant=np.sqrt(np.diag(G @ C @ G.T)))
    return out


def depth_sweep(depths_m=(0.0, 0.1, 0.2, 0.25, 0.3, 0.4, 0.5), sigma_px: float | None = None) -> list:
    """LED 2 raised by each depth [m] out of the plate (other LEDs as in PAPER_LEDS_TGT).

    Per depth: CRB step RMS of the five runs at ``sigma_px`` (arcsec / mm) and the centroid sigma
    that would give the paper's RMS. Shows which layout the paper's numbers imply.
    """
    sigma_px = centroid_crb_px() if sigma_px is None else sigma_px
    out = []
    for h in depths_m:
        leds = PAPER_LEDS_TGT.copy()
        leds[2, 2] = -h
        g = paper_geometry(leds)
        row = dict(depth_m=float(h), crb_rms={}, sigma_px_for_paper_rms={})
        for e in experiments(g):
            row["crb_rms"][e.name] = _rms_units(e.name, crb_rms(g, e, sigma_px))
            row["sigma_px_for_paper_rms"][e.name] = invert_sigma_px(g, e, _rms_units_inv(e.name, PAPER[e.name]["rms"]))
        out.append(row)
    return out


def invert_sigma_px(geo: Geometry, exp: Experiment, target_rms: float) -> float:
    """Centroid sigma [px] at which the CRB-predicted step RMS equals ``target_rms`` (NaN if none)."""
    f = lambda s: crb_rms(geo, exp, s) - target_rms  # noqa: E731
    lo, hi = 1e-5, 5.0
    if f(lo) > 0 or f(hi) < 0:
        return float("nan")
    return float(brentq(f, lo, hi, xtol=1e-7))


# ------------------------------------------------------------------------------ study


def _to_report_units(name, x):
    """A step value in reporting units: rad -> deg for angles, m -> mm for positions."""
    return math.degrees(x) if name in ("omega", "kappa") else x * 1e3


def _rms_units(name, x):
    return x * ARCSEC_PER_RAD if name in ("omega", "kappa") else x * 1e3


def run_study(repeats: int = 20, flat_repeats: int = 5, seed: int = 2024, jobs: int = 2) -> dict:
    """All runs (3-D layout x ``repeats``, flat x ``flat_repeats``) and the CRB numbers.

    Returns a JSON-ready dict (units: deg / arcsec for angles, mm for positions).
    """
    t_start = time.perf_counter()
    sigma_px = centroid_crb_px()
    tasks = [
        (lay, i, r, seed)
        for lay, nrep in (("3d", repeats), ("flat", flat_repeats))
        for i in range(len(NAMES))
        for r in range(nrep)
    ]
    if jobs > 1 and len(tasks) > 1:
        with ProcessPoolExecutor(jobs) as ex:
            runs = list(ex.map(_job, tasks, chunksize=max(1, len(tasks) // (8 * jobs))))
    else:
        runs = [_job(t) for t in tasks]
    rng = np.random.default_rng([seed, 99])
    res = dict(
        config=dict(
            repeats=repeats,
            flat_repeats=flat_repeats,
            seed=seed,
            n_frames=N_FRAMES,
            sigma_px_crb=sigma_px,
            sigma_range_m=SIGMA_RANGE_M,
            leds_3d_tgt_m=PAPER_LEDS_TGT.tolist(),
            leds_flat_tgt_m=PAPER_LEDS_FLAT_TGT.tolist(),
            t_tgt_ant_m=PAPER_T_TGT_ANT.tolist(),
            rotvec_nominal_rad=list(ROTVEC_NOMINAL),
            t_nominal_m=list(T_NOMINAL),
            step_angle_deg=0.25,
            step_mm=10.0,
        ),
        experiments={},
        layouts={},
    )
    geos = {lay: paper_geometry(leds) for lay, leds in LAYOUTS.items()}
    for i, name in enumerate(NAMES):
        entry = dict(paper={k: v for k, v in PAPER[name].items()})
        for lay, nrep in (("3d", repeats), ("flat", flat_repeats)):
            geo = geos[lay]
            exp = experiments(geo)[i]
            pred = crb_prediction(geo, exp, sigma_px, max(nrep, 1), rng)
            e = dict(
                crb=dict(
                    bias=_rms_units(name, pred["bias"]),
                    rms=_rms_units(name, pred["rms"]),
                    one_frame_sqrt2=_rms_units(name, pred["one_frame_sqrt2"]),
                    rms_q=[_rms_units(name, q) for q in pred["rms_q"]],
                    mean_rms_q=[_rms_units(name, q) for q in pred["mean_rms_q"]],
                    rms_rel_sd=pred["rms_rel_sd"],
                    rms_rel_sd_independent=pred["rms_rel_sd_independent"],
                    sd_mean_step=_rms_units(name, pred["sd_mean_step"]),
                    quantile_levels=pred["quantile_levels"],
                    sigma_px_for_paper_rms=invert_sigma_px(geo, exp, _rms_units_inv(name, PAPER[name]["rms"])),
                )
            )
            mine = [r for r in runs if r["layout"] == lay and r["name"] == name]
            if mine:
                steps = np.array([r["steps"] for r in mine])  # (repeats, 20)
                err = steps - exp.nominal_step
                rms = np.sqrt(np.nanmean(err**2, axis=1))
                means = np.nanmean(steps, axis=1)
                e["ours"] = dict(
                    mean_step=_to_report_units(name, float(np.nanmean(means))),
                    mean_step_sd=_rms_units(name, float(np.nanstd(means, ddof=1))) if len(mine) > 1 else None,
                    rms_mean=_rms_units(name, float(np.nanmean(rms))),
                    rms_sd=_rms_units(name, float(np.nanstd(rms, ddof=1))) if len(mine) > 1 else None,
                    rms_min=_rms_units(name, float(np.nanmin(rms))),
                    rms_max=_rms_units(name, float(np.nanmax(rms))),
                    rms_pooled=_rms_units(name, float(np.sqrt(np.nanmean(err**2)))),
                    rms_per_repeat=[_rms_units(name, float(x)) for x in rms],
                    mean_step_per_repeat=[_to_report_units(name, float(x)) for x in means],
                    frac_repeats_le_paper=float(np.mean(_rms_units(name, rms) <= PAPER[name]["rms"])),
                    n_runs=len(mine),
                    n_steps_missing=int(np.isnan(steps).sum()),
                    n_frames_invalid=int(sum(N_FRAMES - r["n_valid"] for r in mine)),
                    n_frames_ambiguous=int(sum(r["n_ambiguous"] for r in mine)),
                    n_frames_unassigned=int(sum(r["n_unassigned"] for r in mine)),
                    n_frames_full_search=int(sum(r["n_full_search"] for r in mine)),
                )
                if exp.kind == "translation":
                    st = {k: np.array([r["straightness"][k] for r in mine]) * 1e3 for k in mine[0]["straightness"]}
                    e["ours"]["straightness_mm"] = {
                        k: dict(
                            mean=float(v.mean()),
                            sd=float(v.std(ddof=1)) if len(v) > 1 else None,
                            min=float(v.min()),
                            max=float(v.max()),
                        )
                        for k, v in st.items()
                    }
            if exp.kind == "translation":
                cs = crb_straightness(geo, exp, sigma_px, rng)
                e["crb"]["straightness_mm"] = {
                    k: dict(mean=v["mean"] * 1e3, q=[x * 1e3 for x in v["q"]]) for k, v in cs.items()
                }
            entry[lay] = e
        res["experiments"][name] = entry
    lc = layout_crb(sigma_px)
    res["layouts"] = {
        lay: {
            ("with_range" if k else "image_only"): dict(
                t_um=(v["pose"][:3] * 1e6).tolist(),
                theta_arcsec=(v["pose"][3:] * ARCSEC_PER_RAD).tolist(),
                ant_um=(v["ant"] * 1e6).tolist(),
            )
            for k, v in d.items()
        }
        for lay, d in lc.items()
    }
    res["depth_sweep"] = depth_sweep(sigma_px=sigma_px)
    res["runtime_s"] = time.perf_counter() - t_start
    return res


def _rms_units_inv(name, x):
    """Paper units (arcsec / mm) -> rad / m."""
    return x / ARCSEC_PER_RAD if name in ("omega", "kappa") else x * 1e-3


# ------------------------------------------------------------------------------ report


def _f(x, d=3):
    return "-" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{d}f}"


def report_markdown(res: dict, command: str) -> str:
    """tables.md text: Table 4 and 5 (ours | paper | CRB), layout CRB, inversion, interpretation."""
    cfg, ex = res["config"], res["experiments"]
    sig = cfg["sigma_px_crb"]
    L = [
        "# Paper section 4 ground experiments, simulated through the image path",
        "",
        f"Command: `{command}` ({res['runtime_s']:.0f} s)",
        "",
        f"Paper camera (1600x1200, fx = fy = 7594.59 px, principal point 874.32/618.73), target at "
        f"8.0 m, near-normal pose (rotation vector {cfg['rotvec_nominal_rad']} rad), laser sigma 0.1 mm. "
        f"Frames rendered with `render_spots` (PAPER_LIKE: centroid CRB {sig:.4f} px) and measured by the "
        f"DAG's engine, `pipeline.measure.measure_frames` (one track segment per run: a full search and "
        f"the triple search on the first frame, tracking windows afterwards, `solve_poses` with 3 LEDs + "
        f"range). Paper-replication LED layout `geometry.PAPER_LEDS_TGT` = `{cfg['leds_3d_tgt_m']}` m "
        f"(tgt), antenna reference point t_tgt_ant = "
        f"`{cfg['t_tgt_ant_m']}` m. {cfg['repeats']} repeats of every 21-frame run "
        f"(flat layout: {cfg['flat_repeats']} repeats).",
        "",
        '"RMS" = sqrt(mean((step - nominal)^2)) over the 20 steps of one run; ours = mean +- sd over the '
        "repeats [min, max]; CRB = sqrt(E[RMS^2]) from the per-frame Cramér-Rao bound, with the "
        "2.5-97.5 % band of one run's RMS in brackets.",
        "",
    ]
    L += [
        "## Table 4: angle steps (0.25 deg)",
        "",
        '| run | mean step ours (deg) | paper | RMS ours (") | paper (") | CRB (") [95 % of one run] | '
        'flat layout: CRB (") | flat: ours (") |',
        "|---|---|---|---|---|---|---|---|",
    ]
    for name in ("omega", "kappa"):
        L.append(_row(name, ex[name], 4, 1))
    L += [
        "",
        "## Table 5: rail steps (10 mm; XZ: 10 mm + 10 mm)",
        "",
        "| run | mean step ours (mm) | paper | nominal | RMS ours (mm) | paper (mm) | CRB (mm) [95 % of one run] | "
        "flat layout: CRB (mm) | flat: ours (mm) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ("X", "Z", "XZ"):
        L.append(_row(name, ex[name], 3, 3, nominal=True))
    d3 = ex["XZ"]["3d"]
    st_o, st_c = d3["ours"]["straightness_mm"], d3["crb"]["straightness_mm"]
    L += [
        "",
        "Straightness of the XZ run (max perpendicular distance of the 21 antenna points from their "
        "least-squares 3-D line; in the rail plane = the in-plane component, 3-D = the full distance):",
        "",
        "| straightness | ours (mm) | paper (mm) | CRB (mm) [95 %] |",
        "|---|---|---|---|",
    ]
    for k, lab in (
        ("max_inplane", "max, in rail plane"),
        ("rms_inplane", "RMS, in rail plane"),
        ("max_3d", "max, 3-D"),
        ("rms_3d", "RMS, 3-D"),
    ):
        o, c = st_o[k], st_c[k]
        L.append(
            f"| {lab} | {_f(o['mean'])} +- {_f(o['sd'])} [{_f(o['min'])}, {_f(o['max'])}] | "
            f"{PAPER['straightness_mm'] if k.startswith('max') else '-'} | "
            f"{_f(c['mean'])} [{_f(c['q'][0])}, {_f(c['q'][2])}] |"
        )
    lay = res["layouts"]
    L += [
        "",
        f"## LED layout: one-frame CRB at the nominal pose ({sig:.4f} px, 0.1 mm)",
        "",
        '| layout | range | tx um | ty um | tz um | omega " (cam x) | kappa " (cam -y) | phi " (cam z) | '
        "antenna x um | antenna y um | antenna z um |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for name in ("3d", "flat"):
        for k in ("with_range", "image_only"):
            v = lay[name][k]
            L.append(
                f"| {name} | {'yes' if k == 'with_range' else 'no'} | "
                + " | ".join(f"{x:.1f}" for x in v["t_um"] + v["theta_arcsec"] + v["ant_um"])
                + " |"
            )
    L += [
        "",
        "## CRB of a step: the sqrt(2) rule and the neighbour correlation",
        "",
        "| run | sqrt(2) x one-frame bound | sqrt(E[RMS^2]) from the step covariance | rel. sd of one RMS "
        "(steps correlated -1/2) | same if independent | sd of one run's mean step | expected bias of the step |",
        "|---|---|---|---|---|---|---|",
    ]
    for name in NAMES:
        c = ex[name]["3d"]["crb"]
        L.append(
            f"| {name} | {_f(c['one_frame_sqrt2'], 4)} | {_f(c['rms'], 4)} | {c['rms_rel_sd']:.3f} | "
            f"{c['rms_rel_sd_independent']:.3f} | {_f(c['sd_mean_step'], 4)} | {c['bias']:+.4f} |"
        )
    L += ["", "(arcsec for omega/kappa, mm for X/Z/XZ.)"]
    L += [
        "",
        "## Inverting the CRB: centroid sigma that would give the paper's RMS",
        "",
        "| run | paper RMS | sigma_px, our 3-D layout | sigma_px, flat layout | ours (CRB of the spots) |",
        "|---|---|---|---|---|",
    ]
    for name in NAMES:
        e = ex[name]
        u = '"' if name in ("omega", "kappa") else " mm"
        L.append(
            f"| {name} | {PAPER[name]['rms']}{u} | {_f(e['3d']['crb']['sigma_px_for_paper_rms'], 4)} | "
            f"{_f(e['flat']['crb']['sigma_px_for_paper_rms'], 4)} | {sig:.4f} |"
        )
    L += [
        "",
        f"Depth sweep (LED 2 raised by h out of the plate, other LEDs fixed): CRB step RMS at {sig:.4f} px, "
        "and the centroid sigma (px) that would give the paper's RMS:",
        "",
        '| h (m) | omega " | kappa " | X mm | Z mm | XZ mm | sigma_px for paper: omega | kappa | X | Z | XZ |',
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for row in res["depth_sweep"]:
        L.append(
            f"| {row['depth_m']:.2f} | "
            + " | ".join(
                [_f(row["crb_rms"][n], 1 if n in ("omega", "kappa") else 3) for n in NAMES]
                + [_f(row["sigma_px_for_paper_rms"][n], 4) for n in NAMES]
            )
            + " |"
        )
    L += ["", "## Interpretation", "", interpretation(res), ""]
    return "\n".join(L)


def _row(name, e, dm, dr, nominal=False):
    o, c, fl = e["3d"].get("ours"), e["3d"]["crb"], e["flat"]
    p = PAPER[name]
    ours_mean = f"{_f(o['mean_step'], dm)}" if o else "-"
    ours_rms = (
        (f"{_f(o['rms_mean'], dr)} +- {_f(o['rms_sd'], dr)} [{_f(o['rms_min'], dr)}, {_f(o['rms_max'], dr)}]")
        if o
        else "-"
    )
    flat_ours = "-"
    if fl.get("ours"):
        fo = fl["ours"]
        flat_ours = f"{_f(fo['rms_mean'], dr)} +- {_f(fo['rms_sd'], dr)}"
        if fo["n_frames_invalid"] or fo["n_frames_unassigned"]:
            flat_ours += (
                f" ({fo['n_frames_invalid']} of {fo['n_runs'] * N_FRAMES} frames without pose, "
                f"{fo['n_frames_unassigned']} not fully assigned)"
            )
    cols = (
        [name, ours_mean, str(p["mean"])]
        + ([f"{p['nominal']:.2f}"] if nominal else [])
        + [
            ours_rms,
            str(p["rms"]),
            f"{_f(c['rms'], dr)} [{_f(c['rms_q'][1], dr)}, {_f(c['rms_q'][3], dr)}]",
            _f(fl["crb"]["rms"], dr),
            flat_ours,
        ]
    )
    return "| " + " | ".join(cols) + " |"


def interpretation(res: dict) -> str:
    """The paragraph: what the paper's numbers imply, and when ours are at or below them."""
    ex, sig = res["experiments"], res["config"]["sigma_px_crb"]
    s3 = {n: ex[n]["3d"]["crb"]["sigma_px_for_paper_rms"] for n in NAMES}
    sf = {n: ex[n]["flat"]["crb"]["sigma_px_for_paper_rms"] for n in NAMES}
    c3 = {n: ex[n]["3d"]["crb"]["rms"] for n in NAMES}
    cf = {n: ex[n]["flat"]["crb"]["rms"] for n in NAMES}
    ours = {n: ex[n]["3d"].get("ours") for n in NAMES}
    flat_o = {n: ex[n]["flat"].get("ours") for n in NAMES}
    # depth of LED 2 at which the CRB at the spots' own sigma equals the paper's RMS (per run)
    sw = res.get("depth_sweep", [])
    h_cross = {n: float("nan") for n in NAMES}
    if sw:
        h = np.array([r["depth_m"] for r in sw])
        for n in NAMES:
            a = np.array([r["crb_rms"][n] for r in sw])
            k = np.flatnonzero((a[:-1] >= PAPER[n]["rms"]) & (a[1:] < PAPER[n]["rms"]))
            if k.size:
                k = k[-1]
                h_cross[n] = float(np.interp(PAPER[n]["rms"], [a[k + 1], a[k]], [h[k + 1], h[k]]))
    h_paper = 0.5 * (h_cross["omega"] + h_cross["kappa"])
    h_pos = max(h_cross[n] for n in ("X", "Z", "XZ"))
    le = {n: o is not None and o["rms_mean"] <= PAPER[n]["rms"] for n, o in ours.items()}
    fr = {n: (o["frac_repeats_le_paper"] if o else float("nan")) for n, o in ours.items()}
    ratio = {n: (o["rms_mean"] / c3[n] if o else float("nan")) for n, o in ours.items()}
    pos, ang = ("X", "Z", "XZ"), ("omega", "kappa")
    txt = (
        f"With the paper-like spots (centroid CRB {sig:.4f} px; `detect_spots` reaches it to ~2 %) the "
        f'CRB of a 0.25 deg step with our 3-D layout is {c3["omega"]:.1f}" (omega) and '
        f'{c3["kappa"]:.1f}" (kappa), against the paper\'s 67.7" and 70.0"; the same triangle flattened '
        f'onto the plate facing the camera gives {cf["omega"]:.0f}" and {cf["kappa"]:.0f}" '
        f"({cf['omega'] / c3['omega']:.0f}x and {cf['kappa'] / c3['kappa']:.0f}x worse), because a face-on "
        f"plane shows its tilts only through second-order foreshortening, and through the 0.15 m lever "
        f"arm this also ruins the antenna-point steps ({cf['X']:.2f}/{cf['Z']:.2f}/{cf['XZ']:.2f} mm). "
        f"Inverting the CRB, the paper's angle RMS needs a centroid sigma of {s3['omega']:.3f}/"
        f"{s3['kappa']:.3f} px with our layout but {_f(sf['omega'], 4)}/{_f(sf['kappa'], 4)} px with the "
        f"flat one, {sig / max(sf['omega'], sf['kappa']):.0f}x below what a 1.5 px, 4500 e spot allows: "
        f"the paper's LEDs cannot have been coplanar in a plane facing the camera. At the ideal-spot sigma "
        f"its angle figures correspond to the third LED raised ~{h_paper:.2f} m out of the plate (depth "
        f"sweep); with our 0.40 m they correspond to {s3['omega']:.3f}/{s3['kappa']:.3f} px, and the "
        f"paper's position figures (0.11/0.08/0.08 mm) to {s3['X']:.3f}/{s3['Z']:.3f}/{s3['XZ']:.3f} px "
        f"at our antenna point (flat: {_f(sf['X'], 4)}/{_f(sf['Z'], 4)}/{_f(sf['XZ'], 4)} px). So the paper "
        f"is consistent with a 3-D layout and an effective centroid noise of "
        f"~{min(s3.values()):.3f}-{max(s3.values()):.3f} px, {min(s3.values()) / sig:.1f}-"
        f"{max(s3.values()) / sig:.1f}x the ideal spot's bound (real spots, 0.1 mm LED coordinates, rail "
        f"and turntable errors: the turntable's nominal 0.0125 deg = 45\" is itself of the order of the "
        f"paper's RMS). The paper's mean steps are off by more than its own noise allows: the mean of 20 "
        f"steps telescopes to (x_20 - x_0)/20, sd ~ RMS/20, so 0.2547 deg is "
        f"{(0.2547 - 0.25) * 3600 / (67.7 / 20):.1f} sd and 0.2513 deg {(0.2513 - 0.25) * 3600 / (70.0 / 20):.1f} sd "
        f"off 0.25 deg, 9.98 mm {0.02 / (0.11 / 20):.1f} sd off 10 mm: scale errors of the turntable/rail or "
        f"the LED coordinates, not noise (ours: {ex['omega']['3d']['ours']['mean_step']:.4f}/"
        f"{ex['kappa']['3d']['ours']['mean_step']:.4f} deg, {ex['X']['3d']['ours']['mean_step']:.3f}/"
        f"{ex['Z']['3d']['ours']['mean_step']:.3f}/{ex['XZ']['3d']['ours']['mean_step']:.3f} mm). "
        f"Under the paper's stated conditions (8 m, near-normal, 3 LEDs 0.8 m apart in X, 0.1 mm "
        f"laser, ideal 1.5 px spots) and a 3-D layout, the simulated RMS (mean over "
        f"{res['config']['repeats']} repeats) is "
        + ", ".join(
            f"{n} {ours[n]['rms_mean']:.{1 if n in ang else 3}f} ({'<=' if le[n] else '>'} paper {PAPER[n]['rms']})"
            for n in NAMES
            if ours[n]
        )
        + "; measured/CRB = "
        + ", ".join(f"{n} {ratio[n]:.2f}" for n in NAMES)
        + "; single 21-frame runs at or below the paper: "
        + ", ".join(f"{n} {fr[n]:.0%}" for n in NAMES)
        + f". The margin disappears with centroid noise above ~{min(s3[n] for n in pos):.3f} px "
        f"(positions) / ~{min(s3[n] for n in ang):.3f} px (angles), or, at the ideal noise, with the LED 2 "
        f"depth below ~{h_paper:.2f} m (angles) / ~{h_pos:.2f} m (positions at our antenna point); with "
        f"the flat layout every figure is far above the paper's"
    )
    if any(flat_o.values()):
        txt += (
            " (image path, flat: "
            + ", ".join(f"{n} {flat_o[n]['rms_mean']:.{0 if n in ang else 2}f}" for n in NAMES if flat_o[n])
            + "; measured/CRB "
            + ", ".join(f"{n} {flat_o[n]['rms_mean'] / cf[n]:.2f}" for n in NAMES if flat_o[n])
            + ")"
        )
    txt += "."
    st = ex["XZ"]["3d"].get("ours", {}).get("straightness_mm", {})
    if st:
        cst = ex["XZ"]["3d"]["crb"]["straightness_mm"]
        txt += (
            f" Straightness of the XZ run (max perpendicular distance from the fitted line): "
            f"{st['max_inplane']['mean']:.3f} mm in the rail plane (CRB {cst['max_inplane']['mean']:.3f}) "
            f"and {st['max_3d']['mean']:.3f} mm in 3-D (CRB {cst['max_3d']['mean']:.3f}), where the "
            f"line-of-sight error (0.1 mm laser) dominates; the paper's 0.17 mm is "
            f"{'above' if st['max_inplane']['mean'] <= 0.17 else 'below'} our in-plane figure and "
            f"{'above' if st['max_3d']['mean'] <= 0.17 else 'below'} our 3-D one."
        )
    return txt


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else float(x)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--repeats", type=int, default=20, help="repeats of each 21-frame run, 3-D layout")
    ap.add_argument("--flat-repeats", type=int, default=5, help="repeats with the flat layout")
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--jobs", type=int, default=2, help="worker processes")
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    res = run_study(a.repeats, a.flat_repeats, a.seed, a.jobs)
    cmd = (
        f"python -m pipeline.studies.paper --out {a.out} --repeats {a.repeats} "
        f"--flat-repeats {a.flat_repeats} --seed {a.seed} --jobs {a.jobs}"
    )
    res["command"] = cmd
    md = report_markdown(res, cmd)
    (a.out / "tables.md").write_text(md)
    (a.out / "tables.json").write_text(json.dumps(_jsonable(res), indent=1))
    print(md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
