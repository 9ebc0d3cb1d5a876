"""The report's numbers (``summary.json``, the tables of ``index.html``, the terminal lines)."""

from __future__ import annotations

import numpy as np

from pipeline.report.accuracy import ARCSEC
from pipeline.report.frames import SIDES
from pipeline.report.load import load


def side_summary(Fr: dict | None) -> dict:
    if Fr is None:
        return {"frames": 0, "available": False}
    n = Fr["n"]
    out = {"available": True, "frames": n, "with_pose": Fr["with_pose"]}
    if Fr["status"] is not None:
        out["status_counts"] = {b.name: cnt for b, cnt in Fr["status"].items()}
    if n >= 2:
        for k in ("frame_rate_hz", "frame_gaps", "frames_missing_est"):
            out[k] = Fr[k]
    if {"chi2", "dof"} <= Fr["keys"]:
        out["chi2_dof1_frames"] = Fr["chi2_n"]
        out["chi2_median"] = Fr["med"]["chi2"].value()
        out["chi2_frac_above_95"] = Fr["chi2_above"] / Fr["chi2_n"] if Fr["chi2_n"] else float("nan")
    if "n_rejected" in Fr["keys"]:
        out["rejected_spots"] = Fr["rejected"]
    if "full_search" in Fr["keys"]:
        out["full_searches"] = Fr["full"]
    if "saturated" in Fr["keys"]:
        out["saturated_leds"] = Fr["saturated"]
    if "peak_dn" in Fr["keys"]:
        out["peak_dn_median"] = Fr["med"]["peak_dn"].value()
    if "size_px" in Fr["keys"]:
        out["size_px_median"] = Fr["med"]["size_px"].value()
    rr = Fr["rr"]
    if rr is not None:
        out["range_residual_rms_mm"] = 1e3 * rr["res_used"].rms
        out["range_residual_standardised_rms"] = rr["z"].rms
        out["range_frames_not_used"] = rr["not_used"]
    return out


def height_of_ambiguity(radar: dict, length_m: float, roll_rad: float) -> float:
    """The height of one 2 pi phase cycle, m, of a one-transmit-two-receive interferometer:
    ``lambda r sin(theta) / B_perp`` with ``B_perp = B cos(theta - alpha)`` (``radar.wavelength``,
    ``slant_range``, ``look_angle`` of the flight config; ``B``, ``alpha`` the median baseline
    length and roll angle). NaN without the radar keys or a baseline."""
    try:
        lam, r, theta = (float(radar[k]) for k in ("wavelength", "slant_range", "look_angle"))
    except (KeyError, TypeError, ValueError):
        return float("nan")
    b_perp = length_m * np.cos(theta - roll_rad)
    return float(lam * r * np.sin(theta) / b_perp) if np.isfinite(b_perp) and b_perp > 0 else float("nan")


def summary_of(ld: dict) -> dict:
    P = ld["P"]
    n = P["n"]
    s = {
        "flight_id": str(ld["attrs"].get("flight_id", "?")),
        "product_version": str(ld["attrs"].get("product_version", "?")),
        "software_version": str(ld["attrs"].get("software_version", "?")),
        "gps_week": int(ld["attrs"].get("gps_week", -1)),
        "pulses": n,
        "valid": P["valid"],
        "valid_fraction": P["valid"] / n if n else float("nan"),
        "t_first_gps_s": P["t_first"],
        "t_last_gps_s": P["t_last"],
    }
    for key, name, scale in (
        ("length_sigma", "length_sigma_median_mm", 1e3),
        ("roll_sigma", "roll_sigma_median_arcsec", 1 / ARCSEC),
        ("height", "height_error_median_m", 1.0),
        ("length", "length_median_m", 1.0),
        ("roll", "roll_median_deg", 180 / np.pi),
    ):
        s[name] = scale * P["med"][key].value() if key in P["med"] and P["valid"] else float("nan")
    s["height_of_ambiguity_m"] = height_of_ambiguity(
        ld["flight_config"].get("radar", {}), s["length_median_m"], np.deg2rad(s["roll_median_deg"])
    )
    s["flag_counts"] = {name: P["bit_counts"][b] for b, (name, _) in ld["bits"].items()}
    # bits set in the data but not described in the attributes
    undocumented = [b for b in range(32) if P["bit_counts"][b] and b not in ld["bits"]]
    if undocumented:
        s["undocumented_flag_bits"] = undocumented
    s["sides"] = {side: side_summary(ld["frames"][side]) for side in SIDES}
    est = ld["prov"].get("estimator") if isinstance(ld["prov"], dict) else None
    if isinstance(est, dict):  # the estimator asked for and the one each side used
        s["estimator"] = {k: str(v) for k, v in est.items()}
    if P["truth"] is not None:
        s["truth"] = P["truth"]
    return s


def summary(*, baseline, frames=None, calibration=None, truth=None) -> dict:
    """Key numbers of a processed flight (the table at the top of the report).

    Parameters
    ----------
    baseline, frames, calibration, truth
        As `pipeline.report.write_report` (`pipeline.report.flight_inputs` names them in a
        flight's ``output_dir``).

    Returns
    -------
    dict
        ``pulses``, ``valid``, ``valid_fraction``, medians of the sigmas over valid pulses
        (``length_sigma_median_mm``, ``roll_sigma_median_arcsec``, ``height_error_median_m``),
        ``flag_counts`` (pulses per flag bit), and per side ``sides[ant]`` (frames, poses,
        PoseStatus bit counts, chi2 statistics, range residual RMS); with a truth, the accuracy
        of `pipeline.report.accuracy.compare` under ``"truth"``.
    """
    return summary_of(load(baseline, frames, calibration, truth, plots=False))


def format_summary(s: dict) -> str:
    """A few lines for the terminal (`insar-baseline run`)."""
    lines = [f"flight {s['flight_id']}: {s['valid']} of {s['pulses']} pulses valid ({100 * s['valid_fraction']:.2f} %)"]
    if s["valid"]:
        lines.append(
            f"median sigma: length {s['length_sigma_median_mm']:.4f} mm, roll "
            f"{s['roll_sigma_median_arcsec']:.3f} arcsec; median predicted height error "
            f"{s['height_error_median_m']:.4f} m; height of ambiguity {s['height_of_ambiguity_m']:.1f} m"
        )
    est = s.get("estimator")
    if est:
        lines.append(
            f"estimator {est.get('requested', '?')}: "
            + "; ".join(f"{side} {est.get(side, '?')}" for side in s["sides"])
        )
    for side, d in s["sides"].items():
        if d.get("available"):
            lines.append(f"{side}: {d['with_pose']} of {d['frames']} frames with a pose")
        else:
            lines.append(f"{side}: no per-frame table")
    return "\n".join(lines)
