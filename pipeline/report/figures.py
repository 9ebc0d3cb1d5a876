"""The report's figures: one PNG per figure, drawn from the reduced tables (`load.load`).

Every figure is a function of the reduced data only (no file is read here); `FIGURE_TEXT` holds
each figure's title and caption, for ``index.html`` and for ``snakemake --report``. A panel
without data (a side without any valid frame, an all-invalid product) says "no data" instead of
failing. Units at this edge (CONVENTIONS: non-SI only in reports): length in mm, angles in arcsec
(roll also in degrees), time in seconds since the first pulse.
"""

from __future__ import annotations

import multiprocessing
from pathlib import Path

import numpy as np

from pipeline.report import stats
from pipeline.report.accuracy import ARCSEC
from pipeline.report.frames import CHI2_1_95, SIDES

FIGURES = (
    "baseline.png",
    "height_error.png",
    "flags_timeline.png",
    "pose_chi2.png",
    "led_quality.png",
    "range_residuals.png",
)
TRUTH_FIGURES = ("truth_errors.png", "truth_normalized.png")


def _band(ax, t0, y: stats.Series, lo: stats.Series, hi: stats.Series, color, label, scale=1.0, offset=0.0):
    """y with the band [lo, hi] (y -+ 1 sigma); per-bin extremes of the band for long series."""
    tl, yy = y.xy(t0, scale, offset)
    ax.fill_between(tl, lo.bin_lo(scale, offset), hi.bin_hi(scale, offset), color=color, alpha=0.25, lw=0, label="±1σ")
    ax.plot(tl, yy, color=color, lw=0.8, label=label)


def _no_data(ax, why="no data"):
    ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", va="center", fontsize=12, color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _layout(fig, left=0.08, right=0.97, top=0.94, bottom=0.08, hspace=0.4, wspace=0.22):
    """Fixed margins (constrained/tight layout would draw every figure twice)."""
    fig.subplots_adjust(left=left, right=right, top=top, bottom=bottom, hspace=hspace, wspace=wspace)


def _save(fig, path: Path):
    from pipeline.io.files import open_write

    with open_write(path, "wb") as f:
        fig.savefig(f, format="png", dpi=90, metadata={"Software": None})
    import matplotlib.pyplot as plt

    plt.close(fig)


class Ctx:
    def __init__(self, ld, outdir: Path):
        self.ld, self.outdir = ld, outdir
        self.P = ld["P"]
        self.t0 = self.P["t0"]
        week = ld["attrs"].get("gps_week", "?")
        self.xlabel = f"time since first pulse [s]  (t0 = {self.t0:.6f} s of GPS week {week})"


def _fig_baseline(c: Ctx, plt):
    P = c.P
    fig, axs = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True)
    if not P["valid"] or not {"length", "length_sigma", "roll", "roll_sigma"} <= P["have"]:
        for ax in axs:
            _no_data(ax, "no data: no valid pulse")
        return fig
    S = P["series"]
    Lm, rm = P["med"]["length"].value(), P["med"]["roll"].value()
    _band(axs[0], c.t0, S["L"], S["L-"], S["L+"], "C0", "length - median", 1e3, Lm)
    axs[0].set_ylabel("length - median [mm]")
    axs[0].set_title(f"baseline length (median {Lm:.6f} m) with ±1σ band")
    _band(axs[1], c.t0, S["r"], S["r-"], S["r+"], "C1", "roll - median", 1 / ARCSEC, rm)
    axs[1].set_ylabel("roll - median [arcsec]")
    axs[1].set_title(f"baseline roll angle (median {np.degrees(rm):.6f}°) with ±1σ band")
    axs[2].plot(*S["sL"].xy(c.t0, 1e3), color="C0", lw=0.8, label="σ length [mm]")
    axs[2].set_ylabel("σ length [mm]", color="C0")
    ax2 = axs[2].twinx()
    ax2.plot(*S["sr"].xy(c.t0, 1 / ARCSEC), color="C1", lw=0.8, label="σ roll [arcsec]")
    ax2.set_ylabel("σ roll [arcsec]", color="C1")
    axs[2].set_title("one-sigma uncertainties (NaN gaps = invalid pulses)")
    axs[2].set_xlabel(c.xlabel)
    for ax in axs[:2]:
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    _layout(fig, right=0.92)
    return fig


def _fig_height(c: Ctx, plt):
    fig, ax = plt.subplots(figsize=(11, 3.5))
    if not c.P["valid"] or "height" not in c.P["have"]:
        _no_data(ax, "no data: no valid pulse")
        return fig
    ax.plot(*c.P["series"]["h"].xy(c.t0), lw=0.8, color="C2")
    fc = c.ld["flight_config"].get("radar", {})
    geo = ", ".join(f"{k} {fc[k]:g}" for k in ("wavelength", "look_angle", "slant_range") if k in fc)
    ax.set_title(
        "predicted height error from the baseline uncertainty, paper eqs (9), (10), RSS"
        + (f"  [{geo}]" if geo else ""),
        fontsize=10,
    )
    ax.set_ylabel("height error [m]")
    ax.set_xlabel(c.xlabel)
    ax.grid(alpha=0.3)
    _layout(fig, bottom=0.15, top=0.9)
    return fig


def _fig_flags(c: Ctx, plt):
    P = c.P
    names = ["INVALID (valid = false)"] + [f"bit {b:2d} {name}" for b, (name, _) in c.ld["bits"].items()]
    img = list(P["flag_img"])
    edges = P["flag_edges"]
    # frame-level rows: frames without a pose and gaps in the frame times, per side
    for side in SIDES:
        Fr = c.ld["frames"][side]
        for i, label in enumerate(("frame without pose", "frame gap > 1.5x spacing")):
            names.append(f"{side} {label}")
            img.append(Fr["flag_rows"][i] if Fr is not None else np.zeros(edges.size - 1))
    fig, ax = plt.subplots(figsize=(11, 1.2 + 0.32 * (1 + len(c.ld["bits"]) + 4)))
    if P["n"] == 0:
        _no_data(ax)
        return fig
    img = np.array(img)
    ax.imshow(
        img,
        aspect="auto",
        interpolation="nearest",
        cmap="Reds",
        vmin=0,
        vmax=1,
        extent=(edges[0], edges[-1], len(names) - 0.5, -0.5),
    )
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    for y in range(len(names)):
        ax.axhline(y + 0.5, color="0.85", lw=0.5)
    ax.set_xlabel(c.xlabel)
    ax.set_title("gaps and flags (dark = set; per-bin fraction of pulses for the product rows)", fontsize=10)
    _layout(fig, left=0.25, bottom=0.1, top=0.93)
    return fig


def _fig_chi2(c: Ctx, plt):
    from scipy import stats as sps

    fig, axs = plt.subplots(2, 2, figsize=(11, 7), gridspec_kw={"width_ratios": [2, 1]})
    for i, side in enumerate(SIDES):
        Fr = c.ld["frames"][side]
        if Fr is None or not Fr["with_pose"] or "chi2" not in Fr["keys"]:
            _no_data(axs[i, 0], f"{side}: no data (no frame with a pose)")
            _no_data(axs[i, 1], f"{side}: no data")
            continue
        S = Fr["series"]
        for d, col, lab in ((1, "C0", "dof 1 (image + range)"), (0, "C3", "dof 0 (no range)")):
            if Fr["dof_n"][d]:
                axs[i, 0].semilogy(*S[f"chi2_{d}"].xy(c.t0), ".", ms=3, color=col, label=lab)
        axs[i, 0].axhline(CHI2_1_95, color="k", ls="--", lw=0.8, label="chi2(1) 95 %")
        axs[i, 0].axhline(sps.chi2.ppf(0.999, 1), color="k", ls=":", lw=0.8, label="chi2(1) 99.9 %")
        axs[i, 0].set_ylabel(f"{side} pose chi2")
        axs[i, 0].legend(fontsize=7, loc="upper right")
        axs[i, 0].grid(alpha=0.3)
        m = Fr["med"]["chi2"]
        ax = axs[i, 1]
        if m.n:
            # histogram of the median's sample: every dof-1 frame up to SAMPLE_CAP, else a
            # random subsample of them; the count and the fraction are exact
            x = m.sample()
            top = max(10.0, m.quantile(0.995))
            ax.hist(
                np.clip(x, 0, top),
                bins=40,
                range=(0, top),
                density=True,
                color="C0",
                alpha=0.6,
                label=f"{side}, {m.n} frames",
            )
            g = np.linspace(top / 400, top, 400)
            ax.plot(g, sps.chi2.pdf(g, 1), "k", lw=1, label="chi2(1) pdf")
            ax.set_yscale("log")
            ax.set_title(
                f"{100 * Fr['chi2_above'] / Fr['chi2_n']:.1f} % above the 95 % quantile (expect 5 %)", fontsize=9
            )
            ax.legend(fontsize=7)
        else:
            _no_data(ax, f"{side}: no frame with dof 1")
        ax.set_xlabel("chi2")
    axs[1, 0].set_xlabel(c.xlabel)
    _layout(fig, hspace=0.3)
    return fig


def _fig_leds(c: Ctx, plt):
    fig, axs = plt.subplots(4, 2, figsize=(12, 9), sharex="col")
    for j, side in enumerate(SIDES):
        Fr = c.ld["frames"][side]
        col = axs[:, j]
        if Fr is None or Fr["n"] == 0 or "peak_dn" not in Fr["keys"]:
            for ax in col:
                _no_data(ax, f"{side}: no data")
            continue
        S = Fr["series"]
        for k in range(Fr["n_leds"]):
            col[0].plot(*S[f"peak{k}"].xy(c.t0), ".", ms=2, label=f"LED {k}")
            if "size_px" in Fr["keys"]:
                col[1].plot(*S[f"size{k}"].xy(c.t0), ".", ms=2, label=f"LED {k}")
        col[0].set_ylabel("spot peak [DN]")
        col[0].set_title(f"{side}: LED spots")
        col[0].legend(fontsize=7, markerscale=3)
        col[1].set_ylabel("spot size [px]")
        if "n_rejected" in Fr["keys"]:
            col[2].plot(*S["rejected"].xy(c.t0), ".", ms=2, color="C3", label="rejected spots")
        if Fr["full"]:
            col[2].plot(*S["full"].xy(c.t0), "|", color="k", ms=6, label="full search")
        col[2].set_ylabel("spots not assigned")
        col[2].legend(fontsize=7)
        if "saturated" in Fr["keys"]:
            col[3].plot(*S["saturated"].xy(c.t0), ".", ms=2, color="C4")
            col[3].set_title(f"saturated LED spots per frame (total {Fr['saturated']})", fontsize=9)
        col[3].set_ylabel("saturated LEDs")
        col[3].set_xlabel(c.xlabel if j == 0 else "time since first pulse [s]")
        for ax in col:
            ax.grid(alpha=0.3)
    _layout(fig, hspace=0.3)
    return fig


def _fig_range(c: Ctx, plt):
    """Range residuals standardised by their own sigma (`pipeline.report.ranges`)."""
    fig, axs = plt.subplots(2, 2, figsize=(11, 7), gridspec_kw={"width_ratios": [2, 1]})
    for i, side in enumerate(SIDES):
        Fr = c.ld["frames"][side]
        rr = Fr["rr"] if Fr is not None else None
        if rr is None:
            why = "no calibration" if c.ld["calib"] is None else "no frame with a pose and a range"
            _no_data(axs[i, 0], f"{side}: no data ({why})")
            _no_data(axs[i, 1], f"{side}: no data")
            continue
        S = Fr["series"]
        ax = axs[i, 0]
        ax.plot(*S["z_used"].xy(c.t0), ".", ms=3, color="C0", label="range used: r / (σ √(1 - h))")
        if rr["not_used"]:
            ax.plot(
                *S["z_not_used"].xy(c.t0), "x", ms=4, color="C3", label="range not used (outlier): r / √(σ² + j C jᵀ)"
            )
        for m, ls in ((1, "--"), (3, ":")):
            ax.axhline(m, color="k", ls=ls, lw=0.7)
            ax.axhline(-m, color="k", ls=ls, lw=0.7, label=f"±{m}")
        ax.set_ylabel(f"{side} standardised range residual")
        h = rr["leverage"].value()
        ax.set_title(
            f"{side}: (measured - predicted range) / its own σ\nranges used: RMS residual "
            f"{1e3 * rr['res_used'].rms:.4f} mm, σ LRF {1e3 * rr['sig'].value():.4f} mm, "
            f"median leverage h {h:.4f}",
            fontsize=9,
        )
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
        ax = axs[i, 1]
        z, zs = rr["z"], rr["z_sample"]
        if z.n:
            # histogram of a sample (all values up to stats.HIST_CAP); mean, std and RMS are exact
            x = zs.sample()
            lim = max(4.0, float(np.quantile(np.abs(x), 0.995)))
            ax.hist(np.clip(x, -lim, lim), bins=40, range=(-lim, lim), density=True, color="C0", alpha=0.6)
            g = np.linspace(-lim, lim, 200)
            ax.plot(g, np.exp(-g * g / 2) / np.sqrt(2 * np.pi), "k", lw=1, label="N(0, 1)")
            ax.set_title(
                f"ranges used: mean {z.mean:+.2f}, std {z.std:.2f}\nRMS {z.rms:.2f} (= √ mean chi2 of these frames)",
                fontsize=9,
            )
            ax.legend(fontsize=7)
        else:
            _no_data(ax, "no range used")
        ax.set_xlabel("residual / (σ √(1 - h)),  h = j C jᵀ / σ²")
    axs[1, 0].set_xlabel(c.xlabel)
    _layout(fig, hspace=0.45, top=0.92)
    return fig


def _fig_truth_errors(c: Ctx, plt):
    fig, axs = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    if not c.P["valid"]:
        for ax in axs:
            _no_data(ax, "no data: no valid pulse")
        return fig
    S = c.P["truth_plot"].S
    for ax, e, sg, lab in ((axs[0], "eL", "sL", "length error [mm]"), (axs[1], "er", "sr", "roll error [arcsec]")):
        tl, _ = S[sg].xy(c.t0)
        ax.fill_between(tl, -S[sg].bin_hi(), S[sg].bin_hi(), color="0.6", alpha=0.25, lw=0, label="±1σ")
        ax.plot(tl, np.zeros_like(tl), color="0.6", lw=0.8, label="0")
        ax.plot(*S[e].xy(c.t0), lw=0.8, color="C3", label="product - truth")
        ax.set_ylabel(lab)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    axs[0].set_title("errors against the simulator's truth (grey: ±1σ predicted by the product)")
    for k, ax in zip((1, 2), axs[2:]):
        for n in "XYZ":
            ax.plot(*S[f"e{k}{n.lower()}"].xy(c.t0), lw=0.7, label=f"ECEF {n}")
        ax.plot(*S[f"e{k}n"].xy(c.t0), lw=0.9, color="k", label="|error|")
        ax.set_ylabel(f"antenna {k} ECEF error [mm]")
        ax.legend(fontsize=7, loc="upper right", ncol=4)
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel(c.xlabel)
    _layout(fig, hspace=0.25, top=0.95, bottom=0.06)
    return fig


def _fig_truth_norm(c: Ctx, plt):
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    if not c.P["valid"]:
        for ax in axs:
            _no_data(ax, "no data: no valid pulse")
        return fig
    Z = c.P["truth_plot"].z
    for ax, name in ((axs[0], "length"), (axs[1], "roll angle")):
        z, zs = Z[name]
        if not z.n:
            _no_data(ax)
            continue
        # histogram of a sample (all values up to stats.HIST_CAP); mean, std and RMS are exact
        x = zs.sample()
        lim = max(4.0, float(np.quantile(np.abs(x), 0.995)))
        ax.hist(np.clip(x, -lim, lim), bins=50, range=(-lim, lim), density=True, alpha=0.6, color="C0")
        g = np.linspace(-lim, lim, 200)
        ax.plot(g, np.exp(-g * g / 2) / np.sqrt(2 * np.pi), "k", lw=1, label="N(0, 1)")
        ax.set_title(f"{name} error / σ: mean {z.mean:+.2f}, std {z.std:.2f}, RMS {z.rms:.2f}", fontsize=9)
        ax.set_xlabel("error / predicted σ")
        ax.legend(fontsize=7)
    _layout(fig, bottom=0.13, top=0.9)
    return fig


FIGURE_TEXT = {
    "baseline.png": (
        "Baseline length and roll angle",
        "Deviation from the flight median with the product's ±1σ band; bottom: the sigmas. "
        "Gaps are invalid pulses (NaN).",
    ),
    "height_error.png": (
        "Predicted height error",
        "Height error predicted from the baseline uncertainty (paper eqs 9, 10, RSS).",
    ),
    "flags_timeline.png": (
        "Gaps and flags",
        "One row per /quality/flags bit (fraction of pulses per time bin), and per side "
        "the frames without a pose and the gaps in the frame times.",
    ),
    "pose_chi2.png": (
        "Pose fit chi2 per side",
        "Weighted residual sum of squares of each frame's pose (dof 1 with the range, 0 "
        "without); histogram against chi2(1): too many large values mean the a priori "
        "sigmas (centroid_sigma, LRF sigma) are optimistic or there are outliers.",
    ),
    "led_quality.png": (
        "LED centre quality",
        "Spot peak (DN) and size per LED, spots found but not assigned to an LED, full-frame "
        "searches, saturated spots per frame.",
    ),
    "range_residuals.png": (
        "Laser range residuals",
        "Measured range minus the range predicted from the solved pose and the "
        "calibration (ICD section 2), divided by the residual's own sigma: "
        "σ √(1 - h) for a range used in the fit, h = j C jᵀ / σ² its leverage (the "
        "fit absorbs that fraction of the range noise: h near 1 when the range fixes "
        "the depth), and √(σ² + j C jᵀ) for a range rejected as an outlier (the pose "
        "is then the image's alone); dashed ±1, dotted ±3. With the range used the "
        "fit has one degree of freedom and the squared standardised residual is the "
        "pose chi2: RMS below 1 means pessimistic a priori sigmas (bright LEDs "
        "centre better than the calibration's centroid_sigma), above 1 optimistic.",
    ),
    "truth_errors.png": (
        "Errors against the truth",
        "Product minus simulator truth for length, roll and both antenna ECEF positions.",
    ),
    "truth_normalized.png": (
        "Error / sigma",
        "Histogram of error divided by the product's sigma; should follow N(0, 1).",
    ),
}


#: the figures that take longest to draw (30 s bench flight: 0.61, 0.38, 0.33 s; the others
#: 0.09-0.25 s)
_SLOWEST = ("pose_chi2.png", "led_quality.png", "range_residuals.png")
#: (Ctx, makers) of the figures being drawn, for the worker processes of :func:`draw` (forked:
#: they inherit the reduced data instead of being sent it)
_DRAWING: tuple | None = None


def _draw_one(i: int) -> None:
    import matplotlib.pyplot as plt

    c, makers = _DRAWING
    name, make = makers[i]
    with plt.rc_context({"font.size": 9}):
        _save(make(c, plt), c.outdir / name)


def draw(ld: dict, rep: Path, truth: bool, workers: int = 1) -> list[tuple[str, str, str]]:
    """Write every figure into ``rep``: (file name, title, caption) of each, in order.

    ``workers`` > 1: the figures are drawn by that many forked processes (matplotlib's drawing,
    mostly text layout, is ~0.5 s a figure and single-threaded; the report is the last job of a
    run, so the other cores are idle then). Each figure is the same bytes either way."""
    global _DRAWING
    import logging

    import matplotlib

    matplotlib.use("Agg", force=True)
    # matplotlib looks for the STIX / Computer Modern mathtext fonts first and logs a WARNING for
    # each one not installed (about 20 lines in write_report.log) before it falls back to DejaVu
    # Sans, which has the glyphs the figures use: not a problem of the run
    logging.getLogger("matplotlib.font_manager").setLevel(logging.ERROR)

    c = Ctx(ld, rep)
    makers = [
        ("baseline.png", _fig_baseline),
        ("height_error.png", _fig_height),
        ("flags_timeline.png", _fig_flags),
        ("pose_chi2.png", _fig_chi2),
        ("led_quality.png", _fig_leds),
        ("range_residuals.png", _fig_range),
    ]
    if truth:
        makers += [("truth_errors.png", _fig_truth_errors), ("truth_normalized.png", _fig_truth_norm)]
    _DRAWING = (c, makers)
    try:
        workers = min(int(workers), len(makers))
        if workers > 1 and "fork" in multiprocessing.get_all_start_methods():
            # the slowest figures first, one at a time, so that the workers end together
            order = sorted(range(len(makers)), key=lambda i: makers[i][0] not in _SLOWEST)
            with multiprocessing.get_context("fork").Pool(workers) as pool:
                list(pool.imap_unordered(_draw_one, order, chunksize=1))
        else:
            for i in range(len(makers)):
                _draw_one(i)
    finally:
        _DRAWING = None
    return [(name, *FIGURE_TEXT[name]) for name, _ in makers]
