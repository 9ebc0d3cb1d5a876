"""How the baseline error grows with the wing vibration frequency for a given camera rate.

    python -m pipeline.studies.vibration --out docs/figures [--rate 100] [--freqs 1 2 5 10 15 20 30]

For each frequency, a flight with the paper's camera (demo scenario: the geometry of
:mod:`pipeline.sim.geometry`, LED layout ``LEDS_TGT``) and one wing mode per side
at that frequency (amplitude ``--amp-mm``, both sides, random phases) is simulated and processed
through the whole DAG; the per-pulse errors against the truth are compared with the reported
sigmas. Interpolating a sinusoid of frequency f sampled at rate r with a cubic spline leaves an
error of about ``A (2 pi f / r)^4 / 384`` (centre of an interval), which the reported sigma does
not contain: the study shows where that model error overtakes the measurement noise.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from pipeline.cli import REPO, snakemake_cmd
from pipeline.report.accuracy import compare
from pipeline.sim.flight import load_scenario, merge, simulate


def run_one(freq_hz, rate_hz, amp_m, duration_s, seed, workdir) -> dict:
    sc = merge(
        load_scenario(REPO / "config" / "demo.yaml"),
        {
            "flight_id": f"vib-{freq_hz:g}",
            "seed": seed,
            "duration_s": duration_s,
            "bag": {"format": "ros2-sqlite3", "parts": 1, "encoding": "mono8"},
            "camera": {"rate_hz": rate_hz},
            "laser": {"rate_hz": rate_hz},
            "sides": {
                s: {"modes": [{"freq_hz": freq_hz, "amp_m": amp_m, "amp_rad": amp_m / 10.0}]} for s in ("ant1", "ant2")
            },
        },
    )
    sim, out = Path(workdir) / sc["flight_id"] / "sim", Path(workdir) / sc["flight_id"] / "out"
    flight = simulate(sc, sim, output_dir=out)
    subprocess.run(snakemake_cmd(flight, 2, ["--quiet", "all"]), cwd=REPO, check=True, capture_output=True)
    s = compare(out / "baseline.h5", sim / "truth.h5")
    s["freq_hz"], s["rate_hz"], s["amp_mm"] = freq_hz, rate_hz, amp_m * 1e3
    s["cubic_model_error_mm"] = 1e3 * amp_m * (2 * np.pi * freq_hz / rate_hz) ** 4 / 384
    return s


def plot(rows, out: Path, rate_hz: float) -> None:
    """Length and roll-angle errors against the mode frequency, with the reported sigmas."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fr = [r["freq_hz"] for r in rows]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    ax = axes[0]
    ax.plot(fr, [r["length_rms_mm"] for r in rows], "o-", label="length RMS error")
    ax.plot(fr, [r["length_sigma_median_mm"] for r in rows], "s--", label="reported sigma (median)")
    ax.set_ylim(0, 1.5 * max(r["length_rms_mm"] for r in rows))
    ax.set_ylabel("mm")
    ax.set_title(f"baseline length, {rate_hz:g} Hz cameras")
    ax = axes[1]
    ax.semilogy(fr, [r["roll_rms_arcsec"] for r in rows], "o-", label="roll RMS error")
    ax.semilogy(fr, [r["roll_sigma_median_arcsec"] for r in rows], "s--", label="reported sigma (median)")
    ax.set_ylabel("arcsec")
    ax.set_title(f"roll angle, {rate_hz:g} Hz cameras")
    for ax in axes:
        ax.set_xlabel("wing mode frequency (Hz)")
        ax.grid(True, which="both", alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(out / "vibration.png", dpi=110)
    plt.close(fig)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="docs/figures")
    ap.add_argument("--rate", type=float, default=100.0, help="camera and laser rate, Hz")
    ap.add_argument("--freqs", type=float, nargs="+", default=[1, 2, 5, 10, 15, 20, 30])
    ap.add_argument("--amp-mm", type=float, default=5.0, help="mode amplitude, mm")
    ap.add_argument("--duration", type=float, default=1.5, help="flight length, s")
    ap.add_argument("--seed", type=int, default=3)
    ap.add_argument("--replot", action="store_true", help="only redraw the figure from vibration.json")
    args = ap.parse_args(argv)
    out = Path(args.out)
    if args.replot:
        plot(json.loads((out / "vibration.json").read_text()), out, args.rate)
        return
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    with tempfile.TemporaryDirectory(prefix="vibration-") as tmp:
        for f in args.freqs:
            rows.append(run_one(f, args.rate, args.amp_mm / 1e3, args.duration, args.seed, tmp))
            r = rows[-1]
            print(
                f"{f:6.1f} Hz: length RMS {r['length_rms_mm']:.4f} mm (sigma {r['length_sigma_median_mm']:.4f}, "
                f"err/sigma {r['length_error_over_sigma_rms']:.2f}); roll RMS {r['roll_rms_arcsec']:.3f} arcsec "
                f"(err/sigma {r['roll_error_over_sigma_rms']:.2f})",
                flush=True,
            )
    (out / "vibration.json").write_text(json.dumps(rows, indent=2, sort_keys=True) + "\n")
    lines = [
        "# Baseline error versus wing vibration frequency",
        "",
        f"Camera and laser at {args.rate:g} Hz, one mode per side of {args.amp_mm:g} mm "
        f"(and {args.amp_mm / 10:g} mrad), the paper's camera at 8 m, {args.duration:g} s flights.",
        "",
        "Command: `python -m pipeline.studies.vibration --out docs/figures` "
        f"(`--rate {args.rate:g} --amp-mm {args.amp_mm:g}`)",
        "",
        '| mode (Hz) | length RMS (mm) | median length sigma (mm) | length err/sigma | roll RMS (") '
        "| roll err/sigma | cubic model error A(2πf/r)⁴/384 (mm) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['freq_hz']:g} | {r['length_rms_mm']:.4f} | {r['length_sigma_median_mm']:.4f} | "
            f"{r['length_error_over_sigma_rms']:.2f} | {r['roll_rms_arcsec']:.3f} | "
            f"{r['roll_error_over_sigma_rms']:.2f} | {r['cubic_model_error_mm']:.5f} |"
        )
    (out / "vibration.md").write_text("\n".join(lines) + "\n")
    plot(rows, out, args.rate)


if __name__ == "__main__":
    main()
