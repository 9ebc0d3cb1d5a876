"""The continuous-time estimator's cost (issue 11), part by part, on a measurement-level flight.

    python -m pipeline.bench.smoother [--duration 30] [--laser-hz 100] [--reps 3]
                                      [--save ref.npz] [--compare ref.npz]

A flight of the bench's rates (two 100 Hz cameras, 2 kHz pulses, 200 Hz POS; the laser rate an
option) is simulated at the measurement level (:func:`pipeline.studies.smoother.simulate`:
seconds, no images). Per side, timed (median of ``--reps``):

* ``fit``: :func:`pipeline.smoother.prepare` (measurements in the channel basis, mode search,
  maximum-likelihood fit, noise scales);
* ``smooth``: :func:`pipeline.smoother.smooth` (Kalman / RTS over the flight's events, windows,
  outlier gates);
* ``sample``: :class:`pipeline.smoother.SmoothedSampler` at every pulse (in blocks of
  :data:`pipeline.products.BLOCK_PULSES`, as ``write_products`` calls it) and at the POS epochs;
* ``write``: the knots written to and read back from ``motion.h5``.

Each part in wall and CPU seconds (the process's own: steadier on a shared machine). ``--save``
keeps the knots and the samples of the run; ``--compare`` gives the largest relative differences
of another run's (the equivalence check of a faster implementation: means relative to the
sigmas, sigmas relative to themselves). The file uses only the smoother's public functions, so
a copy of it runs against another checkout too (``PYTHONPATH=<checkout> python smoother.py``):
runs of the two alternated give the before/after of docs/performance.md.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

SIDES = ("ant1", "ant2")


def flight(duration_s: float, laser_hz: float, seed: int = 11):
    """The simulated flight (a few seconds): :class:`pipeline.studies.smoother.Flight`."""
    from pipeline.studies import smoother as st

    sc = st.merge(
        st.DEFAULTS,
        {"seed": seed, "duration_s": duration_s, "radar": {"prf_hz": 2000.0}, "laser": {"rate_hz": laser_hz}},
    )
    return st.simulate(sc)


def pos_times(fl) -> np.ndarray:
    """The POS epochs (200 Hz) over the flight, as ``trajectories.h5``'s grid."""
    t0, t1 = fl.t_pulse[0] - 0.5, fl.t_pulse[-1] + 0.5
    return t0 + np.arange(int((t1 - t0) * 200.0) + 1) / 200.0


class _Timer:
    """Wall and CPU seconds of a block (CPU: this process only, steadier on a shared machine)."""

    def __init__(self, sec: dict, key: str):
        self.sec, self.key = sec, key

    def __enter__(self):
        self.t, self.c = time.perf_counter(), time.process_time()

    def __exit__(self, *exc):
        self.sec[self.key] = time.perf_counter() - self.t
        self.sec[self.key + "_cpu"] = time.process_time() - self.c


def run_side(fl, side: str, tmp: Path) -> tuple[dict, dict]:
    """One side once: seconds per part (wall and CPU) and the results (knots, samples)."""
    from pipeline import smoother as sm
    from pipeline.products import BLOCK_PULSES
    from pipeline.studies.smoother import MAX_GAP_S, track_of

    cal, frames, ranges = fl.cal[side], fl.frames[side], fl.ranges[side]
    sec = {}
    with _Timer(sec, "fit"):
        data, model, info = sm.prepare(cal, frames, ranges)
    with _Timer(sec, "smooth"):
        knots, used_f, used_l = sm.smooth(data, model, info["frame_interval_s"], info)
    path = tmp / f"motion-{side}.h5"
    with _Timer(sec, "write_motion"):
        sm.write_motion(path, cal, frames, ranges, log_name=side)
    side_file, _ = sm.open_motion(path, cal)
    samp = sm.SmoothedSampler(track_of(frames), side_file, MAX_GAP_S)
    t_pos = pos_times(fl)
    with _Timer(sec, "sample_pulses"):
        out = [samp(fl.t_pulse[a : a + BLOCK_PULSES]) for a in range(0, fl.t_pulse.size, BLOCK_PULSES)]
    with _Timer(sec, "sample_pos"):
        pos = samp(t_pos)
    side_file.file.close()
    res = {
        "knot_t": np.asarray(knots.t_s),
        "knot_mean": np.asarray(knots.mean),
        "knot_cov": np.asarray(knots.cov),
        "knot_cross": np.asarray(knots.cross),
        "p_body": np.concatenate([s.p_body for s in out]),
        "pos_cov": np.concatenate([s.pos_cov for s in out]),
        "att_var": np.concatenate([s.att_var for s in out]),
        "q_body": np.concatenate([s.q_body for s in out]),
        "pos_p_body": pos.p_body,
        "pos_pos_cov": pos.pos_cov,
        "model": np.concatenate([np.ravel(model.zeta), np.ravel(model.var), model.ou_var, model.ou_tau_s]),
    }
    sec["events"] = int(data.t_frame_s.size + data.t_laser_s.size)
    sec["knots"] = len(knots)
    sec["motion_h5_bytes"] = path.stat().st_size
    path.unlink()
    return sec, res


def compare(a: dict, b: dict) -> dict:
    """Largest differences of run ``b`` from run ``a`` (one side's results): knot and sample
    means relative to their sigmas, sigmas relative to themselves."""
    out = {}
    sig = np.sqrt(np.maximum(np.einsum("kcii->kci", a["knot_cov"]), 1e-300))
    out["knot_mean / sigma"] = float(np.nanmax(np.abs(a["knot_mean"] - b["knot_mean"]) / sig))
    d = np.sqrt(np.einsum("kcii->kci", a["knot_cov"])[..., None] * np.einsum("kcii->kci", a["knot_cov"])[..., None, :])
    out["knot_cov / (sigma sigma)"] = float(np.nanmax(np.abs(a["knot_cov"] - b["knot_cov"]) / d))
    out["knot_cross / (sigma sigma)"] = float(np.nanmax(np.abs(a["knot_cross"] - b["knot_cross"]) / d))
    for tag in ("", "pos_"):
        c = a[f"{tag}pos_cov"]
        s = np.sqrt(np.einsum("mii->mi", c))
        out[f"{tag or 'pulse_'}p_body / sigma"] = float(np.nanmax(np.abs(a[f"{tag}p_body"] - b[f"{tag}p_body"]) / s))
        out[f"{tag or 'pulse_'}sigma rel"] = float(
            np.nanmax(np.abs(np.sqrt(np.einsum("mii->mi", b[f"{tag}pos_cov"])) - s) / s)
        )
    s = np.sqrt(a["att_var"])
    out["pulse_att sigma rel"] = float(np.nanmax(np.abs(np.sqrt(b["att_var"]) - s) / s))
    from scipy.spatial.transform import Rotation

    ok = np.isfinite(a["q_body"]).all(1) & np.isfinite(b["q_body"]).all(1)
    ang = (Rotation.from_quat(a["q_body"][ok]).inv() * Rotation.from_quat(b["q_body"][ok])).magnitude()
    out["pulse_att angle / sigma"] = float(np.max(ang / s[ok].min(axis=1)))
    out["pulse_q_body max abs diff (sign kept)"] = float(np.max(np.abs(a["q_body"][ok] - b["q_body"][ok])))
    out["model rel"] = float(np.max(np.abs(a["model"] - b["model"]) / np.abs(a["model"])))
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(prog="python -m pipeline.bench.smoother", description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=30.0, help="flight length, s")
    ap.add_argument("--laser-hz", type=float, default=100.0, help="laser rate (the bench flight's: 100 Hz)")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--sides", nargs="+", default=list(SIDES))
    ap.add_argument("--save", type=Path)
    ap.add_argument("--compare", type=Path)
    ap.add_argument("--json", type=Path, help="write the timings here")
    a = ap.parse_args(argv)
    import pipeline

    print(f"pipeline from {Path(pipeline.__file__).parent}", flush=True)
    fl = flight(a.duration, a.laser_hz)
    runs = {s: [] for s in a.sides}
    res = {}
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(a.reps):
            for s in a.sides:
                sec, res[s] = run_side(fl, s, Path(tmp))
                runs[s].append(sec)
    table = {}
    for s in a.sides:
        table[s] = {k: statistics.median(r[k] for r in runs[s]) for k in runs[s][0]}
        table[s]["sample_us_per_query"] = (
            1e6 * (table[s]["sample_pulses"] + table[s]["sample_pos"]) / (fl.t_pulse.size + pos_times(fl).size)
        )
    out = {
        "pulses": int(fl.t_pulse.size),
        "pos_epochs": int(pos_times(fl).size),
        "loadavg": os.getloadavg()[0],
        **table,
    }
    print(json.dumps(out, indent=1))
    if a.json:
        a.json.write_text(json.dumps(out, indent=1))
    if a.save:
        np.savez(a.save, **{f"{s}/{k}": v for s in a.sides for k, v in res[s].items() if v is not None})
    if a.compare:
        ref = np.load(a.compare)
        for s in a.sides:
            r = {k.split("/", 1)[1]: ref[k] for k in ref.files if k.startswith(s + "/")}
            print(s, json.dumps(compare(r, res[s]), indent=1))


if __name__ == "__main__":
    main()
