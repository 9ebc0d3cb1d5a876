"""Monte-Carlo study of the pose solver against the Cramér-Rao bound.

    python -m pipeline.studies.montecarlo --out docs/figures [--trials 5000] [--seed 20240]

Draws seeded Gaussian noise on the LED centres (0.03 px) and on the range (0.1 mm) for the paper's
camera at ~8 m, solves every trial with :func:`pipeline.resection.solve_poses` (no prior: full P3P
path, root chosen by the joint chi2), and compares the RMSE of every pose parameter with the CRB
(:mod:`pipeline.crb`), the NEES with chi2(6) and the chi2 with chi2(1). Also compares the CRB of a
flat LED triangle facing the camera with the 3-D layout used here. The geometry is the
simulator's (:mod:`pipeline.sim.geometry`: camera, LED layout, plate, laser origin). Writes ``montecarlo.png`` and
``montecarlo.md`` into ``--out``.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import stats
from scipy.spatial.transform import Rotation

from pipeline.camera import Camera, Laser, Reflector, laser_range, project_leds
from pipeline.crb import crb_covariance, pose_sigmas
from pipeline.resection import PoseStatus, solve_poses
from pipeline.sim import geometry

PARAMS = ("tx", "ty", "tz", "theta_x", "theta_y", "theta_z")

# The layouts are the simulator's (pipeline.sim.geometry): LEDS_TGT, the 3-D layout of every
# simulated flight, and LEDS_FLAT_TGT, the same triangle flattened onto the plate facing the
# camera, whose two tilts are observable only through the (tiny) perspective foreshortening,
# see flat_vs_3d().


@dataclass(frozen=True)
class Geometry:
    """One side's sensors and a true pose: the paper's camera, target ~8 m away."""

    camera: Camera
    laser: Laser
    reflector: Reflector
    leds_tgt: np.ndarray
    R_cam_tgt: Rotation
    t_cam_tgt: np.ndarray  # (3,) m
    sigma_px: float
    sigma_range_m: float


def default_geometry(
    leds_tgt: np.ndarray = geometry.LEDS_TGT,
    *,
    distortion=None,
    sigma_px=0.03,
    sigma_range_m=1e-4,
    rotvec=(0.04, -0.06, 0.02),
    t=(0.08, -0.05, geometry.TARGET_DISTANCE_M),
    aim_tgt=(0.0, 0.05, 0.0),
) -> Geometry:
    """The simulator's camera, plate and laser (:mod:`pipeline.sim.geometry`), target at ~8 m,
    beam from the simulator's laser origin aimed at ``aim_tgt``; the layout is the simulator's
    unless ``leds_tgt`` is given (the same object: not copied)."""
    R = Rotation.from_rotvec(rotvec)
    t = np.asarray(t, float)
    laser = geometry.aimed_laser(R, t, aim_tgt, sigma_range_m)
    return Geometry(
        geometry.camera(distortion),
        laser,
        geometry.reflector(),
        np.asarray(leds_tgt, float),
        R,
        t,
        sigma_px,
        sigma_range_m,
    )


def simulate(geo: Geometry, n: int, rng: np.random.Generator, R=None, t=None):
    """Noisy measurements of n frames at the geometry's pose (or given poses R, t (n, 3))."""
    if R is None:
        R = Rotation.concatenate([geo.R_cam_tgt] * n)
        t = np.tile(geo.t_cam_tgt, (n, 1))
    uv, _ = project_leds(geo.camera, R, t, geo.leds_tgt)
    rng_m, _ = laser_range(geo.laser, geo.reflector, R, t)
    return uv + rng.normal(0.0, geo.sigma_px, uv.shape), rng_m + rng.normal(0.0, geo.sigma_range_m, n)


def pose_error(R_est: Rotation, t_est: np.ndarray, R_true: Rotation, t_true: np.ndarray) -> np.ndarray:
    """(n, 6) error in the solver's parameterisation: (t_est - t_true, log(R_est R_true^T))."""
    return np.concatenate([t_est - t_true, (R_est * R_true.inv()).as_rotvec().reshape(-1, 3)], axis=1)


def flat_vs_3d(sigma_px=0.03, sigma_range_m=1e-4) -> dict:
    """CRB one-sigma (6,) for the flat and the 3-D layout, near face-on pose, with/without range."""
    out = {}
    for name, leds in (("flat", geometry.LEDS_FLAT_TGT), ("3d", geometry.LEDS_TGT)):
        g = default_geometry(leds, sigma_px=sigma_px, sigma_range_m=sigma_range_m)
        for use_range in (True, False):
            C = crb_covariance(
                g.camera,
                g.laser,
                g.reflector,
                g.leds_tgt,
                g.R_cam_tgt,
                g.t_cam_tgt[None],
                sigma_px=sigma_px,
                sigma_range_m=sigma_range_m if use_range else None,
            )
            p, a = pose_sigmas(C[0])
            out[(name, use_range)] = np.concatenate([p, a])
    return out


def run(trials: int, seed: int, prior: bool = False) -> dict:
    """Monte-Carlo of ``trials`` frames at the default geometry; returns the numbers."""
    geo = default_geometry()
    rng = np.random.default_rng(seed)
    uv, r = simulate(geo, trials, rng)
    R_true = Rotation.concatenate([geo.R_cam_tgt] * trials)
    t_true = np.tile(geo.t_cam_tgt, (trials, 1))
    kw = {}
    if prior:  # previous-frame pose: truth disturbed by 2 mm / 2 mrad
        kw["prior"] = (
            Rotation.from_rotvec(rng.normal(0, 2e-3, (trials, 3))) * R_true,
            t_true + rng.normal(0, 2e-3, (trials, 3)),
        )
    sol = solve_poses(
        geo.camera,
        geo.laser,
        geo.reflector,
        geo.leds_tgt,
        uv,
        r,
        sigma_px=geo.sigma_px,
        sigma_range_m=geo.sigma_range_m,
        **kw,
    )
    err = pose_error(sol.R_cam_tgt, sol.t_cam_tgt, R_true, t_true)
    crb = crb_covariance(
        geo.camera,
        geo.laser,
        geo.reflector,
        geo.leds_tgt,
        geo.R_cam_tgt,
        geo.t_cam_tgt[None],
        sigma_px=geo.sigma_px,
        sigma_range_m=geo.sigma_range_m,
    )[0]
    ok = sol.valid
    e = err[ok]
    nees = np.einsum("ni,nij,nj->n", e, np.linalg.inv(sol.cov[ok]), e)
    return dict(
        trials=trials,
        seed=seed,
        prior=prior,
        n_valid=int(ok.sum()),
        n_ambiguous=int(np.count_nonzero(sol.status & PoseStatus.AMBIGUOUS)),
        n_outlier=int(np.count_nonzero(sol.status & PoseStatus.RANGE_OUTLIER)),
        rmse=np.sqrt(np.mean(e**2, axis=0)),
        mean_err=e.mean(axis=0),
        crb=np.sqrt(np.diag(crb)),
        nees=nees,
        chi2=sol.chi2[ok & (sol.dof == 1)],
        wrong_root=int(np.count_nonzero(np.abs(err[:, 3:]).max(axis=1) > 0.05)),
    )


def _figure(res: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(11, 4.2))
    scale = np.array([1e6, 1e6, 1e6, 1e6, 1e6, 1e6])
    x = np.arange(6)
    a1.bar(x - 0.2, res["rmse"] * scale, 0.4, label="Monte-Carlo RMSE")
    a1.bar(x + 0.2, res["crb"] * scale, 0.4, label="CRB one-sigma")
    a1.set_xticks(x, ["tx [um]", "ty [um]", "tz [um]", "thx [urad]", "thy [urad]", "thz [urad]"])
    a1.set_yscale("log")
    a1.set_title(f"RMSE vs CRB, {res['trials']} trials")
    a1.legend()
    for i in range(6):
        a1.text(i, res["rmse"][i] * scale[i] * 1.15, f"{res['rmse'][i] / res['crb'][i]:.3f}", ha="center", fontsize=8)
    a2.hist(res["nees"], bins=60, range=(0, 25), density=True, alpha=0.6, label="NEES")
    s = np.linspace(0, 25, 300)
    a2.plot(s, stats.chi2.pdf(s, 6), "k-", label="chi2(6) pdf")
    a2.set_title(f"NEES mean {res['nees'].mean():.3f} (expect 6)")
    a2.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--trials", type=int, default=5000)
    ap.add_argument("--seed", type=int, default=20240)
    a = ap.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    res = run(a.trials, a.seed)
    res_p = run(a.trials, a.seed + 1, prior=True)
    fv = flat_vs_3d()
    _figure(res, a.out / "montecarlo.png")
    cmd = f"python -m pipeline.studies.montecarlo --out {a.out} --trials {a.trials} --seed {a.seed}"
    unit = ["um", "um", "um", "urad", "urad", "urad"]
    lines = [
        "# Pose solver Monte-Carlo vs Cramér-Rao bound",
        "",
        f"Command: `{cmd}`",
        "",
        "Geometry (`pipeline.sim.geometry`, the simulator's): paper camera (1600x1200, fx = fy = "
        "7594.59 px, principal point 874.32/618.73), target 8.0 m away, rotation vector (0.04, -0.06, "
        f"0.02) rad, LED layout `geometry.LEDS_TGT` = `{geometry.LEDS_TGT.tolist()}` m in tgt "
        "(the layout of every simulated flight), reflector plate z_tgt = 0, beam from "
        f"{tuple(geometry.LASER_ORIGIN_CAM.tolist())} m in cam aimed at (0, 0.05, 0) m in tgt. "
        "Noise: 0.03 px per centre coordinate, 0.1 mm range. Errors in the solver's parameterisation "
        "(t_cam_tgt, left rotation vector in cam).",
        "",
    ]
    for r, title in ((res, "no prior (full P3P path)"), (res_p, "prior = truth + 2 mm / 2 mrad (fast path)")):
        lines += [
            f"## {title}",
            "",
            f"trials {r['trials']}, seed {r['seed']}, valid {r['n_valid']}, AMBIGUOUS {r['n_ambiguous']}, "
            f"RANGE_OUTLIER {r['n_outlier']}, wrong root (> 0.05 rad) {r['wrong_root']}",
            "",
            "| parameter | RMSE | mean error | CRB one-sigma | RMSE / CRB |",
            "|---|---|---|---|---|",
        ]
        for i, p in enumerate(PARAMS):
            lines.append(
                f"| {p} | {r['rmse'][i] * 1e6:.3f} {unit[i]} | {r['mean_err'][i] * 1e6:+.3f} {unit[i]} | "
                f"{r['crb'][i] * 1e6:.3f} {unit[i]} | {r['rmse'][i] / r['crb'][i]:.3f} |"
            )
        n = len(r["nees"])
        lines += [
            "",
            f"NEES mean {r['nees'].mean():.3f} (chi2(6): 6 +- {np.sqrt(12 / n):.3f} one-sigma of the mean); "
            f"chi2 mean {r['chi2'].mean():.3f} (chi2(1): 1 +- {np.sqrt(2 / len(r['chi2'])):.3f}).",
            "",
        ]
    lines += [
        "## Flat vs 3-D LED layout (CRB one-sigma at the same pose)",
        "",
        f"flat: `{geometry.LEDS_FLAT_TGT.tolist()}`; 3-D: `{geometry.LEDS_TGT.tolist()}` (m, tgt).",
        "",
        "| layout | range | tx um | ty um | tz um | thx urad | thy urad | thz urad |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for (name, use_range), s in fv.items():
        lines.append(f"| {name} | {'yes' if use_range else 'no'} | " + " | ".join(f"{v * 1e6:.2f}" for v in s) + " |")
    lines += [
        "",
        "Figure: `montecarlo.png` (left: RMSE and CRB per parameter, ratio on top; right: NEES "
        "histogram of the no-prior run against the chi2(6) pdf).",
        "",
    ]
    (a.out / "montecarlo.md").write_text("\n".join(lines))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
