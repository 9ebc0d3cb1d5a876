"""Compare a product with a simulator's truth: errors and error/sigma ratios."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.io.h5 import read_h5

ARCSEC = np.pi / 180 / 3600


def compare(baseline_path, truth_path) -> dict:
    """Error statistics of ``baseline.h5`` against ``truth.h5`` (valid pulses only)."""
    p = read_h5(baseline_path)
    t = read_h5(truth_path)
    if p["/pulse/time"].shape != t["/pulse/time"].shape or np.any(p["/pulse/time"] != t["/pulse/time"]):
        raise ValueError("product and truth have different pulse times")
    v = p["/quality/valid"]
    out = {"pulses": int(v.size), "valid": int(v.sum())}
    if not v.any():
        return out

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x))))

    e_len = (p["/baseline/length"] - t["/baseline/length"])[v]
    e_roll = (p["/baseline/roll_angle"] - t["/baseline/roll_angle"])[v]
    out["length_rms_mm"] = 1e3 * rms(e_len)
    out["length_bias_mm"] = 1e3 * float(np.mean(e_len))
    out["roll_rms_arcsec"] = rms(e_roll) / ARCSEC
    out["roll_bias_arcsec"] = float(np.mean(e_roll)) / ARCSEC
    out["length_error_over_sigma_rms"] = rms(e_len / p["/baseline/length_sigma"][v])
    out["roll_error_over_sigma_rms"] = rms(e_roll / p["/baseline/roll_angle_sigma"][v])
    out["length_sigma_median_mm"] = 1e3 * float(np.median(p["/baseline/length_sigma"][v]))
    out["roll_sigma_median_arcsec"] = float(np.median(p["/baseline/roll_angle_sigma"][v])) / ARCSEC
    out["height_error_median_m"] = float(np.median(p["/baseline/height_error"][v]))
    for k in (1, 2):
        e = (p[f"/antenna{k}/position_ecef"] - t[f"/antenna{k}/position_ecef"])[v]
        out[f"antenna{k}_ecef_rms_mm"] = 1e3 * rms(np.linalg.norm(e, axis=1))
        dq = Rotation.from_quat(p[f"/antenna{k}/attitude_body"][v]) * Rotation.from_quat(t[f"/antenna{k}/attitude_body"][v]).inv()
        out[f"antenna{k}_attitude_rms_arcsec"] = rms(dq.magnitude()) / ARCSEC
    return out


def format_report(stats: dict) -> str:
    """Human-readable lines of :func:`compare`'s result."""
    if "length_rms_mm" not in stats:
        return f"{stats['valid']} of {stats['pulses']} pulses valid: nothing to compare"
    s = stats
    return "\n".join([
        f"pulses valid            {s['valid']} of {s['pulses']}",
        f"baseline length error   RMS {s['length_rms_mm']:.4f} mm  (bias {s['length_bias_mm']:+.4f} mm; "
        f"median sigma {s['length_sigma_median_mm']:.4f} mm; RMS error/sigma {s['length_error_over_sigma_rms']:.2f})",
        f"roll angle error        RMS {s['roll_rms_arcsec']:.3f} arcsec  (bias {s['roll_bias_arcsec']:+.3f}; "
        f"median sigma {s['roll_sigma_median_arcsec']:.3f} arcsec; RMS error/sigma {s['roll_error_over_sigma_rms']:.2f})",
        f"antenna 1 ECEF position RMS {s['antenna1_ecef_rms_mm']:.4f} mm, attitude RMS {s['antenna1_attitude_rms_arcsec']:.1f} arcsec",
        f"antenna 2 ECEF position RMS {s['antenna2_ecef_rms_mm']:.4f} mm, attitude RMS {s['antenna2_attitude_rms_arcsec']:.1f} arcsec",
        f"predicted height error  median {s['height_error_median_m']:.4f} m",
    ])
