"""The report's page, ``index.html``: static (no scripts, no network), the PNGs beside it."""

from __future__ import annotations

import datetime as _dt
import html

import numpy as np

from pipeline.report.frames import SIDES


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
        out.append(
            "<tr>"
            + "".join(f"<td>{c if isinstance(c, str) and c.startswith('<') else _fmt(c)}</td>" for c in r)
            + "</tr>"
        )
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


def page(s: dict, ld: dict, figs: list[tuple[str, str, str]]) -> str:
    from pipeline.flags import INVALIDATING

    fc = ld["flight_config"]
    leap = fc.get("leap_seconds")
    if leap is None:
        from pipeline.timebase import leap_seconds_for

        try:
            leap = leap_seconds_for(_dt.date(1980, 1, 6) + _dt.timedelta(weeks=s["gps_week"]))
        except Exception:  # noqa: BLE001
            leap = 18
    span = (
        f"{s['t_first_gps_s']:.6f} to {s['t_last_gps_s']:.6f} s of GPS week {s['gps_week']} "
        f"({_utc_of(s['t_first_gps_s'], s['gps_week'], leap)} to "
        f"{_utc_of(s['t_last_gps_s'], s['gps_week'], leap)} UTC)"
    )
    h = [
        f"<!DOCTYPE html><html><head><meta charset='utf-8'>"
        f"<title>Baseline report {html.escape(s['flight_id'])}</title><style>{_CSS}</style></head><body>",
        f"<h1>Dynamic baseline report: flight {html.escape(s['flight_id'])}</h1>",
        f"<p>product version {_fmt(s['product_version'])}, software {_fmt(s['software_version'])}; pulses {span}</p>",
        "<h2>Summary</h2>",
    ]
    vf = s["valid_fraction"]
    rows = [
        ("pulses", s["pulses"]),
        ("valid pulses", f"{s['valid']} ({100 * vf:.2f} %)" if s["pulses"] else "0"),
        ("median baseline length [m]", s["length_median_m"]),
        ("median roll angle [deg]", s["roll_median_deg"]),
        ("median σ length [mm]", s["length_sigma_median_mm"]),
        ("median σ roll [arcsec]", s["roll_sigma_median_arcsec"]),
        ("median predicted height error [m]", s["height_error_median_m"]),
    ]
    h.append(_table(rows, ("quantity", "value (valid pulses)")))
    est = s.get("estimator")
    if est:
        h.append(f"<h3>Estimator (processing.estimator: {html.escape(est.get('requested', '?'))})</h3>")
        erows = []
        for side in SIDES:
            used = est.get(side, "?")
            cell = used if used == est.get("requested") else f"<span class='bad'>{html.escape(used)}</span>"
            erows.append((side, cell))
        h.append(_table(erows, ("side", "estimator used")))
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
        h.append(f"<p class='bad'>flag bits set but not described in the attributes: {s['undocumented_flag_bits']}</p>")
    h.append("<h3>Frames per side</h3>")
    keys = [
        ("frames", "frames"),
        ("with_pose", "frames with a pose"),
        ("frame_rate_hz", "frame rate [Hz]"),
        ("frame_gaps", "spacings > 1.5x median"),
        ("frames_missing_est", "frames missing (est.)"),
        ("chi2_dof1_frames", "frames with dof 1"),
        ("chi2_median", "median chi2 (dof 1; chi2(1): 0.455)"),
        ("chi2_frac_above_95", "fraction chi2 > 3.84 (expect 0.05)"),
        ("range_residual_rms_mm", "range residual RMS [mm] (range used)"),
        ("range_residual_standardised_rms", "standardised range residual RMS (expect 1; = √ mean chi2)"),
        ("range_frames_not_used", "frames with a range not used"),
        ("full_searches", "full-frame searches"),
        ("rejected_spots", "spots rejected"),
        ("saturated_leds", "saturated LED spots"),
        ("peak_dn_median", "median spot peak [DN]"),
        ("size_px_median", "median spot size [px]"),
    ]
    srows = []
    sd = s["sides"]
    for k, lab in keys:
        srows.append((lab, *[sd[x].get(k, "n/a") if sd[x].get("available") else "no data" for x in SIDES]))
    from pipeline.resection import PoseStatus

    for b in PoseStatus:
        if b.value:
            srows.append(
                (
                    f"status {b.name} (bit value {int(b)})",
                    *[
                        sd[x].get("status_counts", {}).get(b.name, "n/a") if sd[x].get("available") else "no data"
                        for x in SIDES
                    ],
                )
            )
    h.append(_table(srows, ("", *SIDES)))
    if ld["calib"] is None:
        h.append(f"<p class='bad'>calibration not available: {html.escape(str(ld['calib_err']))}</p>")
    h.append("<h2>Figures</h2>")
    for name, title, text in figs:
        h.append(
            f"<h3 id='{name[:-4]}'>{html.escape(title)}</h3><p>{html.escape(text)}</p>"
            f"<p><a href='{name}'><img src='{name}' alt='{html.escape(title)}'></a></p>"
        )
    sha = ld["prov"].get("sha256", {}) if isinstance(ld["prov"], dict) else {}
    if sha:
        h.append("<h2>Inputs (SHA-256, from the product's provenance)</h2>")
        h.append(_table(sorted(sha.items()), ("file", "sha256")))
    h.append("</body></html>\n")
    return "\n".join(h)
