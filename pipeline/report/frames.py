"""One pass over a side's per-frame table ``frames.h5``: counts, medians, range residuals, series."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from pipeline.report import stats
from pipeline.report.ranges import range_residuals

SIDES = ("ant1", "ant2")
CHI2_1_95 = 3.841458820694124  # 95 % quantile of chi2(1)
#: The datasets of frames.h5 the report reads (those present).
FRAME_KEYS = (
    "t_gps_s",
    "peak_dn",
    "size_px",
    "saturated",
    "n_spots",
    "n_rejected",
    "full_search",
    "range_m",
    "range_sigma_m",
    "q_cam_tgt",
    "t_cam_tgt",
    "cov_cam_tgt",
    "chi2",
    "dof",
    "status",
    "ok",
)


def _frame_values(c: dict, ok) -> dict:
    """Per block, the values whose medians the summary reports (first and second pass)."""
    out = {}
    if "chi2" in c:
        dof = c["dof"] if "dof" in c else np.ones(c["chi2"].shape, np.int64)
        out["chi2"] = c["chi2"][ok & (dof == 1) & np.isfinite(c["chi2"])]
    for k in ("peak_dn", "size_px"):
        if k in c:
            out[k] = c[k]
    return out


def frame_ok(c: dict, n: int):
    """The rows of a block of frames.h5 columns ``c`` (n rows) with a pose."""
    from pipeline.resection import UNUSABLE

    if "ok" in c:
        return c["ok"].astype(bool)
    if "status" in c:
        return (c["status"] & int(UNUSABLE)) == 0
    return np.ones(n, bool)


def scan_frames(path: Path, cal, P: dict, plots: bool) -> dict | None:
    """Counts, medians, range residuals, flag rows and series of one side's frames.h5."""
    import h5py

    from pipeline.resection import PoseStatus

    with h5py.File(path, "r") as f:
        if "t_gps_s" not in f:
            return None
        D = {k: f[k] for k in FRAME_KEYS if k in f}
        T = D.pop("t_gps_s")
        n = int(T.shape[0])
        rows = stats.block_rows([T, *D.values()])
        bits = [b for b in PoseStatus if b.value]
        with_range = cal is not None and {"q_cam_tgt", "t_cam_tgt", "range_m"} <= D.keys()
        Fr = {
            "n": n,
            "with_pose": 0,
            "status": dict.fromkeys(bits, 0) if "status" in D else None,
            "keys": set(D),
            "med": {
                k: stats.Median(keep=k == "chi2")  # chi2: also its histogram
                for k in ("chi2", "peak_dn", "size_px")
                if k in D
            },
            "chi2_n": 0,
            "chi2_above": 0,
            "dof_n": {0: 0, 1: 0},
            "rejected": 0,
            "full": 0,
            "saturated": 0,
            "n_leds": int(D["peak_dn"].shape[1]) if "peak_dn" in D else 0,
            "rr": None,
        }
        if with_range:
            # residuals of the ranges used in the fit: in m, standardised (moments and a sample
            # for the histogram), their leverage; the LRF sigma; the count of ranges not used
            rr = {
                "n": 0,
                "res_used": stats.Moments(),
                "z": stats.Moments(centred=True),
                "z_sample": stats.Median(stats.HIST_CAP),
                "leverage": stats.Median(stats.HIST_CAP),
                "sig": stats.Median(stats.HIST_CAP),
                "not_used": 0,
            }
        # time order (chain_frames writes the table sorted by time) and span
        lo, hi, ordered, prev = np.inf, -np.inf, True, -np.inf
        for a, b in stats.blocks(n, rows):
            t = T[a:b]
            ordered = ordered and t[0] >= prev and bool(np.all(t[1:] >= t[:-1]))
            prev = t[-1]
            lo, hi = min(lo, float(np.min(t))), max(hi, float(np.max(t)))
        # a table not in time order (not written by chain_frames): its times alone are sorted
        # in memory (8 bytes per frame) for the spacing statistics; the rest does not need order
        t_sorted = None if ordered else np.sort(T[()])
        if plots:
            bins = stats.Bins(n, lo, hi)
            S = Fr["series"] = {
                k: stats.Series(bins)
                for k in ("chi2_1", "chi2_0", "rejected", "full", "saturated", "z_used", "z_not_used")
            }
            for k in range(Fr["n_leds"]):
                S[f"peak{k}"], S[f"size{k}"] = stats.Series(bins), stats.Series(bins)
            t0, edges = P["t0"], P["flag_edges"]
            nbf = edges.size - 1
            no_pose = np.zeros(nbf)
        for a, b in stats.blocks(n, rows):
            t = T[a:b]
            c = {k: ds[a:b] for k, ds in D.items()}
            ok = frame_ok(c, t.size)
            Fr["with_pose"] += int(np.count_nonzero(ok))
            if Fr["status"] is not None:
                for bit in bits:
                    Fr["status"][bit] += int(np.count_nonzero((c["status"] & int(bit)) != 0))
            vals = _frame_values(c, ok)
            for k, m in Fr["med"].items():
                m.add(vals[k])
            if "chi2" in vals:
                Fr["chi2_n"] += vals["chi2"].size
                Fr["chi2_above"] += int(np.count_nonzero(vals["chi2"] > CHI2_1_95))
            if "n_rejected" in c:
                Fr["rejected"] += int(np.sum(np.maximum(c["n_rejected"], 0)))
            if "full_search" in c:
                Fr["full"] += int(np.count_nonzero(c["full_search"]))
            if "saturated" in c:
                Fr["saturated"] += int(np.sum(c["saturated"]))
            rb = range_residuals(c, ok, cal) if with_range else None
            if rb is not None:
                used = rb.used
                rr["n"] += rb.res.size
                rr["res_used"].add(rb.res[used])
                zf = rb.z[used & np.isfinite(rb.z)]
                rr["z"].add(zf)
                rr["z_sample"].add(zf)
                rr["leverage"].add(rb.leverage[used])
                rr["sig"].add(rb.sigma)
                rr["not_used"] += int(np.count_nonzero(~used))
            if not plots:
                continue
            ix = bins.block(t)
            if "chi2" in c:
                dof = c["dof"] if "dof" in c else np.ones(t.size, np.int64)
                for d in (1, 0):
                    s = ok & (dof == d)
                    Fr["dof_n"][d] += int(np.count_nonzero(s))
                    S[f"chi2_{d}"].add(t, np.where(s, np.maximum(c["chi2"], 1e-8), np.nan), ix)
            for k in range(Fr["n_leds"]):
                S[f"peak{k}"].add(t, c["peak_dn"][:, k], ix)
                if "size_px" in c:
                    S[f"size{k}"].add(t, c["size_px"][:, k], ix)
            if "n_rejected" in c:
                S["rejected"].add(t, c["n_rejected"], ix)
            if "full_search" in c:
                S["full"].add(t, np.where(c["full_search"], -0.3, np.nan), ix)
            if "saturated" in c:
                S["saturated"].add(t, c["saturated"].sum(axis=1), ix)
            if rb is not None:
                for key, u in (("z_used", rb.used), ("z_not_used", ~rb.used)):
                    y = np.full(t.size, np.nan)
                    y[np.flatnonzero(rb.sel)[u]] = rb.z[u]
                    S[key].add(t, y, ix)
            kk = np.searchsorted(edges, t[~ok] - t0, side="right") - 1
            no_pose[kk[(kk >= 0) & (kk < nbf)]] = 1.0

        def frame_values(keys):
            need = set(keys) | ({"dof", "ok", "status"} if "chi2" in keys else set())
            for a, b in stats.blocks(n, rows):
                c = {k: D[k][a:b] for k in D if k in need}
                yield _frame_values(c, frame_ok(c, b - a))

        stats.refine_pass(Fr["med"], frame_values)

        # frame spacing: median, then the gaps (> 1.5 x median) and the frames they miss
        def spacings():
            if t_sorted is not None:
                for a, b in stats.blocks(n - 1, rows):
                    yield t_sorted[a:b], t_sorted[a + 1 : b + 1]
                return
            last = None
            for a, b in stats.blocks(n, rows):
                t = T[a:b]
                t = t if last is None else np.r_[last, t]
                last = t[-1:]
                if t.size > 1:
                    yield t[:-1], t[1:]

        if n >= 2:
            mdt = stats.Median(keep=False)
            for t1, t2 in spacings():
                mdt.add(t2 - t1)
            stats.refine_pass({"dt": mdt}, lambda keys: ({"dt": t2 - t1} for t1, t2 in spacings()))
            med = mdt.value()
            Fr["frame_rate_hz"] = 1.0 / med if med > 0 else float("nan")
            gaps = missing = 0
            if plots:
                mark = np.zeros(nbf + 2)
            for t1, t2 in spacings():
                dt = t2 - t1
                g = dt > 1.5 * med
                gaps += int(np.count_nonzero(g))
                if med > 0:
                    missing += int(np.sum(np.maximum(np.rint(dt / med) - 1, 0)))
                if plots and g.any():
                    # mark every bin the gap spans
                    ia = np.searchsorted(edges, t1[g] - t0)
                    ib = np.searchsorted(edges, t2[g] - t0)
                    np.add.at(mark, np.maximum(ia - 1, 0), 1)
                    np.add.at(mark, np.minimum(np.maximum(ib, ia), nbf + 1), -1)
            Fr["frame_gaps"], Fr["frames_missing_est"] = gaps, missing
        if plots:
            gap_row = (np.cumsum(mark)[:nbf] > 0).astype(float) if n >= 2 else np.zeros(nbf)
            Fr["flag_rows"] = (no_pose, gap_row)
        if with_range and rr["n"]:
            Fr["rr"] = rr
    return Fr
