"""One pass over ``baseline.h5`` (and the truth, when given): counts, medians, flag bins, series."""

from __future__ import annotations

import numpy as np

from pipeline.report import stats
from pipeline.report.accuracy import Accuracy

#: The per-pulse datasets the report reduces, by short name.
BASELINE = {
    "length": "baseline/length",
    "length_sigma": "baseline/length_sigma",
    "roll": "baseline/roll_angle",
    "roll_sigma": "baseline/roll_angle_sigma",
    "height": "baseline/height_error",
}


def product_meta(f) -> tuple[dict, dict]:
    """Root attributes and the flag bit names of baseline.h5 (small; no per-pulse data)."""
    attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    bits = {}
    if "quality/flags" in f:
        for k, v in f["quality/flags"].attrs.items():
            if k.startswith("bit_"):
                n = int(k.split("_")[1])
                bits[n] = (k.split("_", 2)[2], v.decode() if isinstance(v, bytes) else str(v))
    return attrs, dict(sorted(bits.items()))


def scan_pulses(f, bits: dict, g, plots: bool) -> dict:
    """Counts, medians, flag bins and series of baseline.h5 (and the truth comparison)."""
    T, V, F = f["pulse/time"], f["quality/valid"], f["quality/flags"]
    n = int(T.shape[0])
    have = {k: f[p] for k, p in BASELINE.items() if p in f}
    t0 = float(T[0]) if n else 0.0
    P = {
        "n": n,
        "valid": 0,
        "t_first": t0 if n else float("nan"),
        "t_last": float(T[-1]) if n else float("nan"),
        "t0": t0,
        "have": set(have),
        "med": {k: stats.Median(keep=False) for k in have},
    }
    count_bits = sorted(set(range(32)) | set(bits))
    bit_counts = dict.fromkeys(count_bits, 0)
    tr = Accuracy(f, g) if g is not None else None
    rows = stats.block_rows([T, V, F, *have.values()] + (tr.datasets() if tr else []))
    bins = None
    if plots:
        # flags timeline: the fraction of pulses per bit in nbf bins over [first, last] pulse
        nbf = int(min(max(n, 1), 1500))
        tl = float(T[-1]) - t0 if n else 0.0
        P["flag_edges"] = edges = np.linspace(0.0, tl if tl > 0.0 else 1e-9, nbf + 1)
        flag_w, flag_n = np.zeros((1 + len(bits), nbf)), np.zeros(nbf)
        bins = stats.Bins(n, *stats.minmax(T, rows)) if n > stats.MAX_POINTS else stats.Bins(n)
        S = P["series"] = {k: stats.Series(bins) for k in ("L", "L-", "L+", "sL", "r", "r-", "r+", "sr", "h")}
        if tr is not None:
            tr.series(bins)
    for a, b in stats.blocks(n, rows):
        t = T[a:b]
        v = V[a:b].astype(bool)
        fl = F[a:b].astype(np.int64)
        P["valid"] += int(np.count_nonzero(v))
        for bit in count_bits:
            bit_counts[bit] += int(np.count_nonzero((fl >> bit) & 1))
        cols = {k: ds[a:b] for k, ds in have.items()}
        for k, m in P["med"].items():
            m.add(cols[k][v])
        ix = None
        if plots:
            kf = np.clip(np.searchsorted(edges, t - t0, side="right") - 1, 0, nbf - 1)
            flag_n += np.bincount(kf, minlength=nbf)
            flag_w[0] += np.bincount(kf, weights=(~v).astype(float), minlength=nbf)
            for i, bit in enumerate(bits):
                flag_w[1 + i] += np.bincount(kf, weights=((fl >> bit) & 1).astype(float), minlength=nbf)
            ix = bins.block(t)
            if {"length", "length_sigma"} <= cols.keys():
                L, sL = cols["length"], cols["length_sigma"]
                for key, y in (("L", L), ("L-", L - sL), ("L+", L + sL), ("sL", sL)):
                    S[key].add(t, y, ix)
            if {"roll", "roll_sigma"} <= cols.keys():
                r, sr = cols["roll"], cols["roll_sigma"]
                for key, y in (("r", r), ("r-", r - sr), ("r+", r + sr), ("sr", sr)):
                    S[key].add(t, y, ix)
            if "height" in cols:
                S["h"].add(t, cols["height"], ix)
        if tr is not None:
            tr.block(a, b, t, v, cols, ix)

    def valid_values(keys):
        for a, b in stats.blocks(n, stats.block_rows([V, *(have[k] for k in keys)])):
            v = V[a:b].astype(bool)
            yield {k: have[k][a:b][v] for k in keys}

    stats.refine_pass(P["med"], valid_values)
    P["bit_counts"] = bit_counts
    if plots:
        P["flag_img"] = flag_w / np.maximum(flag_n, 1)
    P["truth"] = tr.result(P) if tr is not None else None
    P["truth_plot"] = tr if plots else None
    return P
