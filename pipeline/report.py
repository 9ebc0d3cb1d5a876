"""Quality report of a processed flight: ``<output_dir>/report/index.html`` with PNG figures.

The report is static (HTML + PNG next to it, no scripts, no network) and is meant for a
radar engineer deciding whether the baseline of a flight can be used. It reads

- ``<output_dir>/baseline.h5`` (the product, ICD section 5),
- ``<output_dir>/work/ant{1,2}/frames.h5`` (per-frame table of each side; optional),
- the calibration from the product's ``provenance`` root attribute (JSON; falls back to the
  calibration file named in the flight config inside it),
- optionally the simulator's ``truth.h5`` (same dataset names as the product).

Figures (file names fixed, see docs/cli.md): ``baseline.png``, ``height_error.png``,
``flags_timeline.png``, ``pose_chi2.png``, ``led_quality.png``, ``range_residuals.png`` and,
with a truth, ``truth_errors.png`` and ``truth_normalized.png``. A panel without data (a side
without any valid frame, an all-invalid product) says "no data" instead of failing.

Long flights: series with more than `MAX_POINTS` samples are drawn as per-bin min/max
envelopes (every spike stays visible), the flag timeline as per-bin fractions.

Units at this edge (CONVENTIONS: non-SI only in reports): length in mm, angles in arcsec
(roll also in degrees), time in seconds since the first pulse.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
from pathlib import Path

import numpy as np

__all__ = ["write_report", "summary", "format_summary", "FIGURES", "TRUTH_FIGURES", "MAX_POINTS"]

ARCSEC = np.pi / 180 / 3600
#: Above this many samples a series is drawn as a per-bin min/max envelope.
MAX_POINTS = 4000
FIGURES = ("baseline.png", "height_error.png", "flags_timeline.png", "pose_chi2.png",
           "led_quality.png", "range_residuals.png")
TRUTH_FIGURES = ("truth_errors.png", "truth_normalized.png")
SIDES = ("ant1", "ant2")
CHI2_1_95 = 3.841458820694124  # 95 % quantile of chi2(1)
_FRAME_KEYS = ("t_gps_s", "peak_dn", "size_px", "saturated", "n_spots", "n_rejected",
               "full_search", "range_m", "range_sigma_m", "q_cam_tgt", "t_cam_tgt", "cov_cam_tgt", "chi2",
               "dof", "status", "ok")


# ------------------------------------------------------------------------------ loading

def _read_product(path: Path) -> tuple[dict, dict, dict]:
    """Datasets, root attributes and the flag bit names of baseline.h5."""
    import h5py

    data = {}
    with h5py.File(path, "r") as f:
        attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}

        def visit(name, obj):
            if isinstance(obj, h5py.Dataset):
                data["/" + name] = obj[()]
        f.visititems(visit)
        bits = {}
        if "quality/flags" in f:
            for k, v in f["quality/flags"].attrs.items():
                if k.startswith("bit_"):
                    n = int(k.split("_")[1])
                    bits[n] = (k.split("_", 2)[2], v.decode() if isinstance(v, bytes) else str(v))
    return data, attrs, dict(sorted(bits.items()))


def _read_frames(path: Path) -> dict | None:
    from pipeline.io.h5 import read_h5

    if not path.exists():
        return None
    d = read_h5(path)
    out = {k: d["/" + k] for k in _FRAME_KEYS if "/" + k in d}
    if "t_gps_s" not in out:
        return None
    if "ok" not in out and "status" in out:
        from pipeline.resection import UNUSABLE
        out["ok"] = (out["status"] & int(UNUSABLE)) == 0
    return out


def _calibration(prov: dict):
    from pipeline.io.config import calibration_from_dict, load_calibration

    try:
        return calibration_from_dict(prov["calibration"], file="<provenance calibration>"), None
    except Exception as err:  # noqa: BLE001 - fall back to the file, report why
        first = f"{type(err).__name__}: {err}"
    try:
        p = Path(prov["flight_config"]["calibration"])
        if p.is_absolute():
            return load_calibration(p), None
    except Exception as err:  # noqa: BLE001
        first += f"; {type(err).__name__}: {err}"
    return None, first


def _load(output_dir: Path) -> dict:
    from pipeline.errors import InputError

    path = output_dir / "baseline.h5"
    if not path.exists():
        raise InputError(path, "baseline.h5", str(path), "product not found",
                         fix="run the pipeline first, or give the flight's output_dir")
    try:
        prod, attrs, bits = _read_product(path)
    except OSError as err:
        raise InputError(path, "baseline.h5", str(path), f"cannot read HDF5: {err}") from None
    for k in ("/pulse/time", "/quality/valid", "/quality/flags"):
        if k not in prod:
            raise InputError(path, k, None, "dataset missing (ICD section 5)")
    try:
        prov = json.loads(attrs.get("provenance", "{}"))
    except json.JSONDecodeError:
        prov = {}
    calib, calib_err = _calibration(prov) if prov else (None, "no provenance attribute")
    frames = {s: _read_frames(output_dir / "work" / s / "frames.h5") for s in SIDES}
    fc = prov.get("flight_config", {}) if isinstance(prov, dict) else {}
    return {"prod": prod, "attrs": attrs, "bits": bits, "prov": prov, "calib": calib,
            "calib_err": calib_err, "frames": frames, "flight_config": fc}


# ------------------------------------------------------------------------------ numbers

def _nanmedian(x) -> float:
    x = np.asarray(x, float)
    x = x[np.isfinite(x)]
    return float(np.median(x)) if x.size else float("nan")


def _range_residuals(fr: dict | None, cal) -> dict | None:
    """Measured minus predicted range (from the solved pose) per frame with a pose, m."""
    from scipy.spatial.transform import Rotation

    from pipeline.camera import laser_range
    from pipeline.resection import PoseStatus

    if fr is None or cal is None or not {"q_cam_tgt", "t_cam_tgt", "range_m"} <= fr.keys():
        return None
    sel = fr["ok"] & np.isfinite(fr["range_m"]) & np.all(np.isfinite(fr["q_cam_tgt"]), axis=1)
    if not sel.any():
        return None
    R = Rotation.from_quat(fr["q_cam_tgt"][sel])
    pred, J = laser_range(cal.laser, cal.reflector, R, fr["t_cam_tgt"][sel])
    res = fr["range_m"][sel] - pred
    sig = fr.get("range_sigma_m", np.full(fr["t_gps_s"].size, cal.laser.sigma))[sel]
    sig = np.where(np.isfinite(sig) & (sig > 0), sig, cal.laser.sigma)
    st = fr.get("status", np.zeros(fr["t_gps_s"].size, np.uint8))[sel]
    used = (st & int(PoseStatus.RANGE_MISSING | PoseStatus.RANGE_OUTLIER)) == 0
    # Post-fit residual of an observation used in the fit: var = sigma^2 - J C J^T (the fit
    # absorbs part of the noise); its standardised value is N(0, 1) if the sigmas are right.
    z = np.full(res.size, np.nan)
    if "cov_cam_tgt" in fr:
        C = fr["cov_cam_tgt"][sel]
        var = sig**2 - np.einsum("ni,nij,nj->n", J, C, J)
        good = used & np.isfinite(var) & (var > 1e-6 * sig**2)
        z[good] = res[good] / np.sqrt(var[good])
    return {"t_gps_s": fr["t_gps_s"][sel], "res_m": res, "sigma_m": sig, "used": used, "z": z}


def _side_summary(fr: dict | None, rr: dict | None) -> dict:
    from pipeline.resection import PoseStatus

    if fr is None:
        return {"frames": 0, "available": False}
    n = int(fr["t_gps_s"].size)
    ok = fr["ok"]
    out = {"available": True, "frames": n, "with_pose": int(ok.sum())}
    if "status" in fr:
        out["status_counts"] = {b.name: int(np.sum((fr["status"] & int(b)) != 0))
                                for b in PoseStatus if b.value}
    if n >= 2:
        dt = np.diff(np.sort(fr["t_gps_s"]))
        med = float(np.median(dt))
        out["frame_rate_hz"] = 1.0 / med if med > 0 else float("nan")
        out["frame_gaps"] = int(np.sum(dt > 1.5 * med))
        out["frames_missing_est"] = int(np.sum(np.maximum(np.rint(dt / med) - 1, 0))) if med > 0 else 0
    if "chi2" in fr and "dof" in fr:
        c = ok & (fr["dof"] == 1) & np.isfinite(fr["chi2"])
        out["chi2_dof1_frames"] = int(c.sum())
        out["chi2_median"] = _nanmedian(fr["chi2"][c])
        out["chi2_frac_above_95"] = float(np.mean(fr["chi2"][c] > CHI2_1_95)) if c.any() else float("nan")
    for k in ("n_rejected",):
        if k in fr:
            out["rejected_spots"] = int(np.sum(np.maximum(fr[k], 0)))
    if "full_search" in fr:
        out["full_searches"] = int(np.sum(fr["full_search"]))
    if "saturated" in fr:
        out["saturated_leds"] = int(np.sum(fr["saturated"]))
    if "peak_dn" in fr:
        out["peak_dn_median"] = _nanmedian(fr["peak_dn"])
    if "size_px" in fr:
        out["size_px_median"] = _nanmedian(fr["size_px"])
    if rr is not None:
        u = rr["used"]
        out["range_residual_rms_mm"] = 1e3 * float(np.sqrt(np.mean(rr["res_m"][u] ** 2))) if u.any() else float("nan")
        z = rr["z"][np.isfinite(rr["z"])]
        out["range_residual_standardised_rms"] = float(np.sqrt(np.mean(z**2))) if z.size else float("nan")
        out["range_frames_not_used"] = int((~u).sum())
    return out


def _summary_from(ld: dict, truth_stats: dict | None = None) -> dict:
    p = ld["prod"]
    v = p["/quality/valid"].astype(bool)
    fl = p["/quality/flags"].astype(np.int64)
    n = int(v.size)
    t = p["/pulse/time"]
    s = {"flight_id": str(ld["attrs"].get("flight_id", "?")),
         "product_version": str(ld["attrs"].get("product_version", "?")),
         "software_version": str(ld["attrs"].get("software_version", "?")),
         "gps_week": int(ld["attrs"].get("gps_week", -1)),
         "pulses": n, "valid": int(v.sum()), "valid_fraction": float(v.mean()) if n else float("nan"),
         "t_first_gps_s": float(t[0]) if n else float("nan"),
         "t_last_gps_s": float(t[-1]) if n else float("nan")}
    for key, name, scale in (("/baseline/length_sigma", "length_sigma_median_mm", 1e3),
                             ("/baseline/roll_angle_sigma", "roll_sigma_median_arcsec", 1 / ARCSEC),
                             ("/baseline/height_error", "height_error_median_m", 1.0),
                             ("/baseline/length", "length_median_m", 1.0),
                             ("/baseline/roll_angle", "roll_median_deg", 180 / np.pi)):
        s[name] = scale * _nanmedian(p[key][v]) if key in p and v.any() else float("nan")
    s["flag_counts"] = {name: int(np.sum((fl >> b) & 1)) for b, (name, _) in ld["bits"].items()}
    # bits set in the data but not described in the attributes
    undocumented = [b for b in range(32) if np.any((fl >> b) & 1) and b not in ld["bits"]]
    if undocumented:
        s["undocumented_flag_bits"] = undocumented
    s["sides"] = {side: _side_summary(ld["frames"][side], ld.get("rr", {}).get(side)) for side in SIDES}
    if truth_stats is not None:
        s["truth"] = truth_stats
    return s


def summary(output_dir, truth_path=None) -> dict:
    """Key numbers of a processed flight (the table at the top of the report).

    Parameters
    ----------
    output_dir : path-like
        The flight's ``output_dir`` (holds ``baseline.h5``).
    truth_path : path-like, optional
        Simulator truth; adds the accuracy of `pipeline.evaluate.compare` under ``"truth"``.

    Returns
    -------
    dict
        ``pulses``, ``valid``, ``valid_fraction``, medians of the sigmas over valid pulses
        (``length_sigma_median_mm``, ``roll_sigma_median_arcsec``, ``height_error_median_m``),
        ``flag_counts`` (pulses per flag bit), and per side ``sides[ant]`` (frames, poses,
        PoseStatus bit counts, chi2 statistics, range residual RMS).
    """
    ld = _load(Path(output_dir))
    ld["rr"] = {s: _range_residuals(ld["frames"][s], ld["calib"][s] if ld["calib"] else None) for s in SIDES}
    return _summary_from(ld, _truth_stats(Path(output_dir) / "baseline.h5", truth_path)[0]
                         if truth_path else None)


def format_summary(s: dict) -> str:
    """A few lines for the terminal (`insar-baseline run`)."""
    lines = [f"flight {s['flight_id']}: {s['valid']} of {s['pulses']} pulses valid "
             f"({100 * s['valid_fraction']:.2f} %)"]
    if s["valid"]:
        lines.append(f"median sigma: length {s['length_sigma_median_mm']:.4f} mm, roll "
                     f"{s['roll_sigma_median_arcsec']:.3f} arcsec; median predicted height error "
                     f"{s['height_error_median_m']:.4f} m")
    for side, d in s["sides"].items():
        if d.get("available"):
            lines.append(f"{side}: {d['with_pose']} of {d['frames']} frames with a pose")
        else:
            lines.append(f"{side}: no per-frame table")
    return "\n".join(lines)


def _truth_stats(product_path: Path, truth_path):
    from pipeline.errors import InputError
    from pipeline.evaluate import compare
    from pipeline.io.h5 import read_h5

    truth_path = Path(truth_path)
    if not truth_path.exists():
        raise InputError(truth_path, "truth", str(truth_path), "truth file not found")
    try:
        stats = compare(product_path, truth_path)
    except (ValueError, KeyError) as err:
        raise InputError(truth_path, "truth", str(truth_path),
                         f"cannot compare with the product: {err}") from None
    return stats, read_h5(truth_path)


# ------------------------------------------------------------------------------ plotting

def _envelope(t, y):
    """(t, y) unchanged if short, else per-bin min/max interleaved (spikes preserved)."""
    t = np.asarray(t, float)
    y = np.asarray(y, float)
    if t.size <= MAX_POINTS:
        return t, y
    nb = MAX_POINTS // 2
    e = np.unique(np.linspace(0, t.size, nb + 1).astype(int))[:-1]
    with np.errstate(invalid="ignore"):
        lo, hi = np.fmin.reduceat(y, e), np.fmax.reduceat(y, e)
    end = np.append(e[1:], t.size) - 1
    tt = np.column_stack([t[e], t[end]]).ravel()
    yy = np.column_stack([lo, hi]).ravel()
    return tt, yy


def _band(ax, t, y, s, color, label):
    """y with a +-s band; enveloped for long series."""
    t = np.asarray(t, float)
    if t.size > MAX_POINTS:
        tl, lo = _envelope(t, y - s)
        _, hi = _envelope(t, y + s)
        lo2 = np.minimum(lo[0::2], lo[1::2]).repeat(2)
        hi2 = np.maximum(hi[0::2], hi[1::2]).repeat(2)
        ax.fill_between(tl, lo2, hi2, color=color, alpha=0.25, lw=0, label="±1σ")
    else:
        ax.fill_between(t, y - s, y + s, color=color, alpha=0.25, lw=0, label="±1σ")
    ax.plot(*_envelope(t, y), color=color, lw=0.8, label=label)


def _no_data(ax, why="no data"):
    ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", va="center", fontsize=12,
            color="0.4")
    ax.set_xticks([])
    ax.set_yticks([])


def _layout(fig, left=0.08, right=0.97, top=0.94, bottom=0.08, hspace=0.4, wspace=0.22):
    """Fixed margins (constrained/tight layout would draw every figure twice)."""
    fig.subplots_adjust(left=left, right=right, top=top, bottom=bottom, hspace=hspace, wspace=wspace)


def _save(fig, path: Path):
    fig.savefig(path, dpi=90, metadata={"Software": None})
    import matplotlib.pyplot as plt
    plt.close(fig)


class _Ctx:
    def __init__(self, ld, outdir: Path):
        self.ld, self.outdir = ld, outdir
        p = ld["prod"]
        self.t = p["/pulse/time"]
        self.v = p["/quality/valid"].astype(bool)
        self.t0 = float(self.t[0]) if self.t.size else 0.0
        self.xlabel = f"time since first pulse [s]  (t0 = {self.t0:.6f} s of GPS week {ld['attrs'].get('gps_week', '?')})"

    def rel(self, t):
        return np.asarray(t, float) - self.t0


def _fig_baseline(c: _Ctx, plt):
    p, v = c.ld["prod"], c.v
    fig, axs = plt.subplots(3, 1, figsize=(11, 8.5), sharex=True)
    keys = ("/baseline/length", "/baseline/length_sigma", "/baseline/roll_angle", "/baseline/roll_angle_sigma")
    if not v.any() or not all(k in p for k in keys):
        for ax in axs:
            _no_data(ax, "no data: no valid pulse")
        return fig
    tr = c.rel(c.t)
    L, sL = p["/baseline/length"], p["/baseline/length_sigma"]
    r, sr = p["/baseline/roll_angle"], p["/baseline/roll_angle_sigma"]
    Lm, rm = np.nanmedian(L[v]), np.nanmedian(r[v])
    _band(axs[0], tr, 1e3 * (L - Lm), 1e3 * sL, "C0", "length - median")
    axs[0].set_ylabel("length - median [mm]")
    axs[0].set_title(f"baseline length (median {Lm:.6f} m) with ±1σ band")
    _band(axs[1], tr, (r - rm) / ARCSEC, sr / ARCSEC, "C1", "roll - median")
    axs[1].set_ylabel("roll - median [arcsec]")
    axs[1].set_title(f"baseline roll angle (median {np.degrees(rm):.6f}°) with ±1σ band")
    axs[2].plot(*_envelope(tr, 1e3 * sL), color="C0", lw=0.8, label="σ length [mm]")
    axs[2].set_ylabel("σ length [mm]", color="C0")
    ax2 = axs[2].twinx()
    ax2.plot(*_envelope(tr, sr / ARCSEC), color="C1", lw=0.8, label="σ roll [arcsec]")
    ax2.set_ylabel("σ roll [arcsec]", color="C1")
    axs[2].set_title("one-sigma uncertainties (NaN gaps = invalid pulses)")
    axs[2].set_xlabel(c.xlabel)
    for ax in axs[:2]:
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    _layout(fig, right=0.92)
    return fig


def _fig_height(c: _Ctx, plt):
    p = c.ld["prod"]
    fig, ax = plt.subplots(figsize=(11, 3.5))
    if not c.v.any() or "/baseline/height_error" not in p:
        _no_data(ax, "no data: no valid pulse")
        return fig
    h = p["/baseline/height_error"]
    ax.plot(*_envelope(c.rel(c.t), h), lw=0.8, color="C2")
    fc = c.ld["flight_config"].get("radar", {})
    geo = ", ".join(f"{k} {fc[k]:g}" for k in ("wavelength", "look_angle", "slant_range") if k in fc)
    ax.set_title(f"predicted height error from the baseline uncertainty, paper eqs (9), (10), RSS"
                 + (f"  [{geo}]" if geo else ""), fontsize=10)
    ax.set_ylabel("height error [m]")
    ax.set_xlabel(c.xlabel)
    ax.grid(alpha=0.3)
    _layout(fig, bottom=0.15, top=0.9)
    return fig


def _fig_flags(c: _Ctx, plt):
    p = c.ld["prod"]
    fl = p["/quality/flags"].astype(np.int64)
    rows, names = [], []
    rows.append(~c.v)
    names.append("INVALID (valid = false)")
    for b, (name, _) in c.ld["bits"].items():
        rows.append(((fl >> b) & 1).astype(bool))
        names.append(f"bit {b:2d} {name}")
    tr = c.rel(c.t)
    fig, ax = plt.subplots(figsize=(11, 1.2 + 0.32 * (len(rows) + 4)))
    if tr.size == 0:
        _no_data(ax)
        return fig
    nb = int(min(max(tr.size, 1), 1500))
    edges = np.linspace(tr[0], tr[-1] if tr[-1] > tr[0] else tr[0] + 1e-9, nb + 1)
    k = np.clip(np.searchsorted(edges, tr, side="right") - 1, 0, nb - 1)
    cnt = np.maximum(np.bincount(k, minlength=nb), 1)
    img = [np.bincount(k, weights=r.astype(float), minlength=nb) / cnt for r in rows]
    # frame-level rows: frames without a pose and gaps in the frame times, per side
    for side in SIDES:
        fr = c.ld["frames"][side]
        for label in ("frame without pose", "frame gap > 1.5x spacing"):
            names.append(f"{side} {label}")
            row = np.zeros(nb)
            if fr is not None and fr["t_gps_s"].size:
                ft = c.rel(fr["t_gps_s"])
                if label.startswith("frame without"):
                    sel = ft[~fr["ok"]]
                else:
                    fs = np.sort(ft)
                    dt = np.diff(fs)
                    sel = np.array([])
                    if dt.size:
                        gi = np.flatnonzero(dt > 1.5 * np.median(dt))
                        # mark every bin the gap spans
                        for g in gi:
                            a, b_ = np.searchsorted(edges, [fs[g], fs[g + 1]])
                            row[max(a - 1, 0):max(b_, a)] = 1.0
                if sel.size:
                    kk = np.searchsorted(edges, sel, side="right") - 1
                    kk = kk[(kk >= 0) & (kk < nb)]
                    row[kk] = 1.0
            img.append(row)
    img = np.array(img)
    ax.imshow(img, aspect="auto", interpolation="nearest", cmap="Reds", vmin=0, vmax=1,
              extent=(edges[0], edges[-1], len(names) - 0.5, -0.5))
    ax.set_yticks(range(len(names)))
    ax.set_yticklabels(names, fontsize=8)
    for y in range(len(names)):
        ax.axhline(y + 0.5, color="0.85", lw=0.5)
    ax.set_xlabel(c.xlabel)
    ax.set_title("gaps and flags (dark = set; per-bin fraction of pulses for the product rows)",
                 fontsize=10)
    _layout(fig, left=0.25, bottom=0.1, top=0.93)
    return fig


def _fig_chi2(c: _Ctx, plt):
    from scipy import stats

    fig, axs = plt.subplots(2, 2, figsize=(11, 7),
                            gridspec_kw={"width_ratios": [2, 1]})
    for i, side in enumerate(SIDES):
        fr = c.ld["frames"][side]
        if fr is None or not fr["ok"].any() or "chi2" not in fr:
            _no_data(axs[i, 0], f"{side}: no data (no frame with a pose)")
            _no_data(axs[i, 1], f"{side}: no data")
            continue
        ok, chi2, dof = fr["ok"], fr["chi2"], fr.get("dof", np.ones_like(fr["chi2"]))
        tr = c.rel(fr["t_gps_s"])
        for d, col, lab in ((1, "C0", "dof 1 (image + range)"), (0, "C3", "dof 0 (no range)")):
            sel = ok & (dof == d)
            if sel.any():
                axs[i, 0].semilogy(tr[sel], np.maximum(chi2[sel], 1e-8), ".", ms=3, color=col, label=lab)
        axs[i, 0].axhline(CHI2_1_95, color="k", ls="--", lw=0.8, label="chi2(1) 95 %")
        axs[i, 0].axhline(stats.chi2.ppf(0.999, 1), color="k", ls=":", lw=0.8, label="chi2(1) 99.9 %")
        axs[i, 0].set_ylabel(f"{side} pose chi2")
        axs[i, 0].legend(fontsize=7, loc="upper right")
        axs[i, 0].grid(alpha=0.3)
        x = chi2[ok & (dof == 1) & np.isfinite(chi2)]
        ax = axs[i, 1]
        if x.size:
            top = max(10.0, float(np.quantile(x, 0.995)))
            ax.hist(np.clip(x, 0, top), bins=40, range=(0, top), density=True, color="C0", alpha=0.6,
                    label=f"{side}, {x.size} frames")
            g = np.linspace(top / 400, top, 400)
            ax.plot(g, stats.chi2.pdf(g, 1), "k", lw=1, label="chi2(1) pdf")
            ax.set_yscale("log")
            ax.set_title(f"{100 * np.mean(x > CHI2_1_95):.1f} % above the 95 % quantile (expect 5 %)",
                         fontsize=9)
            ax.legend(fontsize=7)
        else:
            _no_data(ax, f"{side}: no frame with dof 1")
        ax.set_xlabel("chi2")
    axs[1, 0].set_xlabel(c.xlabel)
    _layout(fig, hspace=0.3)
    return fig


def _fig_leds(c: _Ctx, plt):
    fig, axs = plt.subplots(4, 2, figsize=(12, 9), sharex="col")
    for j, side in enumerate(SIDES):
        fr = c.ld["frames"][side]
        col = axs[:, j]
        if fr is None or fr["t_gps_s"].size == 0 or "peak_dn" not in fr:
            for ax in col:
                _no_data(ax, f"{side}: no data")
            continue
        tr = c.rel(fr["t_gps_s"])
        o = np.argsort(tr)
        tr = tr[o]
        for k in range(fr["peak_dn"].shape[1]):
            col[0].plot(*_envelope(tr, fr["peak_dn"][o, k]), ".", ms=2, label=f"LED {k}")
            if "size_px" in fr:
                col[1].plot(*_envelope(tr, fr["size_px"][o, k]), ".", ms=2, label=f"LED {k}")
        col[0].set_ylabel("spot peak [DN]")
        col[0].set_title(f"{side}: LED spots")
        col[0].legend(fontsize=7, markerscale=3)
        col[1].set_ylabel("spot size [px]")
        if "n_rejected" in fr:
            col[2].plot(*_envelope(tr, fr["n_rejected"][o]), ".", ms=2, color="C3", label="rejected spots")
        if "full_search" in fr and fr["full_search"].any():
            fs = fr["full_search"][o]
            col[2].plot(tr[fs], np.zeros(fs.sum()) - 0.3, "|", color="k", ms=6, label="full search")
        col[2].set_ylabel("spots not assigned")
        col[2].legend(fontsize=7)
        if "saturated" in fr:
            col[3].plot(*_envelope(tr, fr["saturated"][o].sum(axis=1)), ".", ms=2, color="C4")
            col[3].set_title(f"saturated LED spots per frame (total {int(fr['saturated'].sum())})", fontsize=9)
        col[3].set_ylabel("saturated LEDs")
        col[3].set_xlabel(c.xlabel if j == 0 else "time since first pulse [s]")
        for ax in col:
            ax.grid(alpha=0.3)
    _layout(fig, hspace=0.3)
    return fig


def _fig_range(c: _Ctx, plt):
    fig, axs = plt.subplots(2, 2, figsize=(11, 7),
                            gridspec_kw={"width_ratios": [2, 1]})
    for i, side in enumerate(SIDES):
        rr = c.ld["rr"][side]
        if rr is None:
            why = "no calibration" if c.ld["calib"] is None else "no frame with a pose and a range"
            _no_data(axs[i, 0], f"{side}: no data ({why})")
            _no_data(axs[i, 1], f"{side}: no data")
            continue
        tr, res, sig, used = c.rel(rr["t_gps_s"]), rr["res_m"], rr["sigma_m"], rr["used"]
        ax = axs[i, 0]
        ax.plot(tr[used], 1e3 * res[used], ".", ms=3, color="C0", label="range used")
        if (~used).any():
            ax.plot(tr[~used], 1e3 * res[~used], "x", ms=4, color="C3", label="range not used (outlier)")
        s0 = 1e3 * float(np.median(sig))
        for m, ls in ((1, "--"), (3, ":")):
            ax.axhline(m * s0, color="k", ls=ls, lw=0.7)
            ax.axhline(-m * s0, color="k", ls=ls, lw=0.7, label=f"±{m}σ LRF")
        ax.set_ylabel(f"{side} range residual [mm]")
        ax.set_title(f"{side}: measured range - range predicted from the solved pose", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
        ax = axs[i, 1]
        z = rr["z"][np.isfinite(rr["z"])]
        if z.size:
            lim = max(4.0, float(np.quantile(np.abs(z), 0.995)))
            ax.hist(np.clip(z, -lim, lim), bins=40, range=(-lim, lim), density=True, color="C0", alpha=0.6)
            g = np.linspace(-lim, lim, 200)
            ax.plot(g, np.exp(-g * g / 2) / np.sqrt(2 * np.pi), "k", lw=1, label="N(0, 1)")
            ax.set_title(f"standardised residual: mean {z.mean():+.2f}, std {z.std():.2f}", fontsize=9)
            ax.legend(fontsize=7)
        else:
            _no_data(ax, "no range used")
        ax.set_xlabel("residual / sqrt(σ² - J C Jᵀ)")
    axs[1, 0].set_xlabel(c.xlabel)
    _layout(fig, hspace=0.3)
    return fig


def _fig_truth_errors(c: _Ctx, plt, truth: dict):
    p, v = c.ld["prod"], c.v
    fig, axs = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    if not v.any():
        for ax in axs:
            _no_data(ax, "no data: no valid pulse")
        return fig
    tr = c.rel(c.t)
    eL = p["/baseline/length"] - truth["/baseline/length"]
    er = p["/baseline/roll_angle"] - truth["/baseline/roll_angle"]
    for ax, e, s, lab, sc in ((axs[0], eL, p["/baseline/length_sigma"], "length error [mm]", 1e3),
                              (axs[1], er, p["/baseline/roll_angle_sigma"], "roll error [arcsec]", 1 / ARCSEC)):
        _band(ax, tr, np.zeros_like(e), sc * s, "0.6", "0")
        ax.plot(*_envelope(tr, sc * e), lw=0.8, color="C3", label="product - truth")
        ax.set_ylabel(lab)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
    axs[0].set_title("errors against the simulator's truth (grey: ±1σ predicted by the product)")
    for k, ax in zip((1, 2), axs[2:]):
        e = p[f"/antenna{k}/position_ecef"] - truth[f"/antenna{k}/position_ecef"]
        for j, n in enumerate("XYZ"):
            ax.plot(*_envelope(tr, 1e3 * e[:, j]), lw=0.7, label=f"ECEF {n}")
        ax.plot(*_envelope(tr, 1e3 * np.linalg.norm(e, axis=1)), lw=0.9, color="k", label="|error|")
        ax.set_ylabel(f"antenna {k} ECEF error [mm]")
        ax.legend(fontsize=7, loc="upper right", ncol=4)
        ax.grid(alpha=0.3)
    axs[-1].set_xlabel(c.xlabel)
    _layout(fig, hspace=0.25, top=0.95, bottom=0.06)
    return fig


def _fig_truth_norm(c: _Ctx, plt, truth: dict):
    p, v = c.ld["prod"], c.v
    fig, axs = plt.subplots(1, 2, figsize=(11, 4))
    if not v.any():
        for ax in axs:
            _no_data(ax, "no data: no valid pulse")
        return fig
    for ax, key, sk, name in ((axs[0], "/baseline/length", "/baseline/length_sigma", "length"),
                              (axs[1], "/baseline/roll_angle", "/baseline/roll_angle_sigma", "roll angle")):
        z = ((p[key] - truth[key]) / p[sk])[v]
        z = z[np.isfinite(z)]
        if not z.size:
            _no_data(ax)
            continue
        lim = max(4.0, float(np.quantile(np.abs(z), 0.995)))
        ax.hist(np.clip(z, -lim, lim), bins=50, range=(-lim, lim), density=True, alpha=0.6, color="C0")
        g = np.linspace(-lim, lim, 200)
        ax.plot(g, np.exp(-g * g / 2) / np.sqrt(2 * np.pi), "k", lw=1, label="N(0, 1)")
        ax.set_title(f"{name} error / σ: mean {z.mean():+.2f}, std {z.std():.2f}, "
                     f"RMS {np.sqrt(np.mean(z * z)):.2f}", fontsize=9)
        ax.set_xlabel("error / predicted σ")
        ax.legend(fontsize=7)
    _layout(fig, bottom=0.13, top=0.9)
    return fig


# ------------------------------------------------------------------------------ HTML

_CSS = """body{font-family:sans-serif;max-width:1200px;margin:1em auto;color:#222}
table{border-collapse:collapse;margin:0.5em 0 1em}td,th{border:1px solid #ccc;padding:2px 8px;
text-align:left;font-size:90%}th{background:#f3f3f3}img{max-width:100%;border:1px solid #ddd}
.bad{color:#b00}.muted{color:#777}code{font-size:90%}"""


def _fmt(x, nd=4):
    if isinstance(x, (bool, np.bool_)):
        return str(bool(x))
    if isinstance(x, (int, np.integer)):
        return str(int(x))
    if isinstance(x, float):
        return "n/a" if not np.isfinite(x) else f"{x:.{nd}g}" if abs(x) >= 1e5 or abs(x) < 1e-3 and x else f"{x:.{nd}f}"
    return html.escape(str(x))


def _table(rows, head=None) -> str:
    out = ["<table>"]
    if head:
        out.append("<tr>" + "".join(f"<th>{html.escape(h)}</th>" for h in head) + "</tr>")
    for r in rows:
        out.append("<tr>" + "".join(f"<td>{c if isinstance(c, str) and c.startswith('<') else _fmt(c)}</td>"
                                    for c in r) + "</tr>")
    out.append("</table>")
    return "\n".join(out)


def _utc_of(t_gps_s, gps_week, leap) -> str:
    from pipeline.timebase import gps_s_to_unix_ns

    try:
        ns = int(gps_s_to_unix_ns(np.array([t_gps_s]), int(gps_week), int(leap))[0])
    except (ValueError, TypeError):
        return "?"
    sec, rem = divmod(ns, 1_000_000_000)
    return _dt.datetime.fromtimestamp(sec, tz=_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%S") + f".{rem // 1000:06d}Z"


def _html(s: dict, ld: dict, figs: list[tuple[str, str, str]]) -> str:
    from pipeline.flags import INVALIDATING

    fc = ld["flight_config"]
    leap = fc.get("leap_seconds")
    if leap is None:
        from pipeline.timebase import leap_seconds_for
        try:
            leap = leap_seconds_for(_dt.date(1980, 1, 6) + _dt.timedelta(weeks=s["gps_week"]))
        except Exception:  # noqa: BLE001
            leap = 18
    span = (f"{s['t_first_gps_s']:.6f} to {s['t_last_gps_s']:.6f} s of GPS week {s['gps_week']} "
            f"({_utc_of(s['t_first_gps_s'], s['gps_week'], leap)} to "
            f"{_utc_of(s['t_last_gps_s'], s['gps_week'], leap)} UTC)")
    h = [f"<!DOCTYPE html><html><head><meta charset='utf-8'><title>Baseline report {html.escape(s['flight_id'])}</title>"
         f"<style>{_CSS}</style></head><body>",
         f"<h1>Dynamic baseline report: flight {html.escape(s['flight_id'])}</h1>",
         f"<p>product version {_fmt(s['product_version'])}, software {_fmt(s['software_version'])}; "
         f"pulses {span}</p>", "<h2>Summary</h2>"]
    vf = s["valid_fraction"]
    rows = [("pulses", s["pulses"]), ("valid pulses", f"{s['valid']} ({100 * vf:.2f} %)" if s["pulses"] else "0"),
            ("median baseline length [m]", s["length_median_m"]),
            ("median roll angle [deg]", s["roll_median_deg"]),
            ("median σ length [mm]", s["length_sigma_median_mm"]),
            ("median σ roll [arcsec]", s["roll_sigma_median_arcsec"]),
            ("median predicted height error [m]", s["height_error_median_m"])]
    h.append(_table(rows, ("quantity", "value (valid pulses)")))
    if "truth" in s and "length_rms_mm" in s["truth"]:
        t = s["truth"]
        h.append("<h3>Accuracy against the truth</h3>")
        h.append(_table([(k, t[k]) for k in sorted(t)], ("statistic", "value")))
    elif "truth" in s:
        h.append("<p class='bad'>truth given, but no valid pulse to compare</p>")
    h.append("<h3>Pulses per flag bit</h3>")
    desc = {n: d for _, (n, d) in ld["bits"].items()}
    frows = []
    for b, (name, _) in ld["bits"].items():
        kind = "invalidating" if (int(INVALIDATING) >> b) & 1 else "info"
        frows.append((b, name, kind, s["flag_counts"][name], desc[name]))
    h.append(_table(frows, ("bit", "name", "kind", "pulses", "description")))
    if s.get("undocumented_flag_bits"):
        h.append(f"<p class='bad'>flag bits set but not described in the attributes: "
                 f"{s['undocumented_flag_bits']}</p>")
    h.append("<h3>Frames per side</h3>")
    keys = [("frames", "frames"), ("with_pose", "frames with a pose"), ("frame_rate_hz", "frame rate [Hz]"),
            ("frame_gaps", "spacings > 1.5x median"), ("frames_missing_est", "frames missing (est.)"),
            ("chi2_dof1_frames", "frames with dof 1"), ("chi2_median", "median chi2 (dof 1; chi2(1): 0.455)"),
            ("chi2_frac_above_95", "fraction chi2 > 3.84 (expect 0.05)"),
            ("range_residual_rms_mm", "range residual RMS [mm] (range used)"),
            ("range_residual_standardised_rms", "standardised range residual RMS (expect 1)"),
            ("range_frames_not_used", "frames with a range not used"),
            ("full_searches", "full-frame searches"), ("rejected_spots", "spots rejected"),
            ("saturated_leds", "saturated LED spots"), ("peak_dn_median", "median spot peak [DN]"),
            ("size_px_median", "median spot size [px]")]
    srows = []
    sd = s["sides"]
    for k, lab in keys:
        srows.append((lab, *[sd[x].get(k, "n/a") if sd[x].get("available") else "no data" for x in SIDES]))
    from pipeline.resection import PoseStatus
    for b in PoseStatus:
        if b.value:
            srows.append((f"status {b.name} (bit value {int(b)})",
                          *[sd[x].get("status_counts", {}).get(b.name, "n/a") if sd[x].get("available")
                            else "no data" for x in SIDES]))
    h.append(_table(srows, ("", *SIDES)))
    if ld["calib"] is None:
        h.append(f"<p class='bad'>calibration not available: {html.escape(str(ld['calib_err']))}</p>")
    h.append("<h2>Figures</h2>")
    for name, title, text in figs:
        h.append(f"<h3 id='{name[:-4]}'>{html.escape(title)}</h3><p>{html.escape(text)}</p>"
                 f"<p><a href='{name}'><img src='{name}' alt='{html.escape(title)}'></a></p>")
    sha = ld["prov"].get("sha256", {}) if isinstance(ld["prov"], dict) else {}
    if sha:
        h.append("<h2>Inputs (SHA-256, from the product's provenance)</h2>")
        h.append(_table(sorted(sha.items()), ("file", "sha256")))
    h.append("</body></html>\n")
    return "\n".join(h)


_TEXT = {
    "baseline.png": ("Baseline length and roll angle",
                     "Deviation from the flight median with the product's ±1σ band; bottom: the sigmas. "
                     "Gaps are invalid pulses (NaN)."),
    "height_error.png": ("Predicted height error",
                         "Height error predicted from the baseline uncertainty (paper eqs 9, 10, RSS)."),
    "flags_timeline.png": ("Gaps and flags",
                           "One row per /quality/flags bit (fraction of pulses per time bin), and per side "
                           "the frames without a pose and the gaps in the frame times."),
    "pose_chi2.png": ("Pose fit chi2 per side",
                      "Weighted residual sum of squares of each frame's pose (dof 1 with the range, 0 "
                      "without); histogram against chi2(1): too many large values mean the a priori "
                      "sigmas (centroid_sigma, LRF sigma) are optimistic or there are outliers."),
    "led_quality.png": ("LED centre quality",
                        "Spot peak (DN) and size per LED, spots found but not assigned to an LED, full-frame "
                        "searches, saturated spots per frame."),
    "range_residuals.png": ("Laser range residuals",
                            "Measured range minus the range predicted from the solved pose and the "
                            "calibration (ICD section 2); dashed ±1σ, dotted ±3σ of the LRF. The fit absorbs most "
                            "of the range noise (the range fixes the depth), so the histogram shows the "
                            "residual standardised by its own post-fit sigma sqrt(σ² - J C Jᵀ)."),
    "truth_errors.png": ("Errors against the truth",
                         "Product minus simulator truth for length, roll and both antenna ECEF positions."),
    "truth_normalized.png": ("Error / sigma",
                             "Histogram of error divided by the product's sigma; should follow N(0, 1)."),
}


def write_report(output_dir, truth_path=None) -> Path:
    """Write ``<output_dir>/report/index.html`` and its figures.

    Parameters
    ----------
    output_dir : path-like
        A processed flight's ``output_dir`` (``baseline.h5``, ``work/ant*/frames.h5``).
    truth_path : path-like, optional
        Simulator ``truth.h5``: adds the error figures and the accuracy table.

    Returns
    -------
    Path
        The ``index.html`` written.

    Raises
    ------
    pipeline.errors.InputError
        No or unreadable ``baseline.h5``; truth missing or for other pulses.
    """
    import matplotlib
    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    output_dir = Path(output_dir)
    ld = _load(output_dir)
    ld["rr"] = {s: _range_residuals(ld["frames"][s], ld["calib"][s] if ld["calib"] else None) for s in SIDES}
    truth_stats, truth = (None, None)
    if truth_path is not None:
        truth_stats, truth = _truth_stats(output_dir / "baseline.h5", truth_path)
    s = _summary_from(ld, truth_stats)
    rep = output_dir / "report"
    rep.mkdir(parents=True, exist_ok=True)
    c = _Ctx(ld, rep)
    makers = [("baseline.png", _fig_baseline), ("height_error.png", _fig_height),
              ("flags_timeline.png", _fig_flags), ("pose_chi2.png", _fig_chi2),
              ("led_quality.png", _fig_leds), ("range_residuals.png", _fig_range)]
    if truth is not None:
        makers += [("truth_errors.png", lambda c_, plt_: _fig_truth_errors(c_, plt_, truth)),
                   ("truth_normalized.png", lambda c_, plt_: _fig_truth_norm(c_, plt_, truth))]
    figs = []
    with plt.rc_context({"font.size": 9}):
        for name, make in makers:
            _save(make(c, plt), rep / name)
            figs.append((name, *_TEXT[name]))
    (rep / "summary.json").write_text(json.dumps(s, indent=2, sort_keys=True, default=float) + "\n")
    index = rep / "index.html"
    index.write_text(_html(s, ld, figs), encoding="utf-8")
    return index
