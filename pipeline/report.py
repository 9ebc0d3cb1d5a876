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

Memory does not grow with the flight: the per-pulse and per-frame datasets (and the truth) are
read in blocks of rows (`BLOCK_BYTES` per block) and reduced on the way: counts, sums and sums
of squares (exact), medians from a bounded sample refined to the exact value by further
passes (`_Median`), and per time bin minima and maxima for the figures (`_Series`). Long flights:
series with more than `MAX_POINTS` samples are drawn as per-bin min/max envelopes over
``MAX_POINTS // 2`` time bins (every spike stays visible), the flag timeline as per-bin
fractions.

Units at this edge (CONVENTIONS: non-SI only in reports): length in mm, angles in arcsec
(roll also in degrees), time in seconds since the first pulse.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import os
from pathlib import Path

import numpy as np

__all__ = ["write_report", "summary", "format_summary", "FIGURES", "TRUTH_FIGURES", "MAX_POINTS"]

ARCSEC = np.pi / 180 / 3600
#: Above this many samples a series is drawn as a per-bin min/max envelope.
MAX_POINTS = 1000
#: Bytes of the datasets read per block of rows (rows per block: this over the bytes per row).
BLOCK_BYTES = 2 << 20
#: Values a median keeps in its first pass (exact up to this many values, see `_Median`).
SAMPLE_CAP = 1 << 12
#: Values kept of a distribution only drawn as a histogram (or a plot level).
HIST_CAP = 1 << 12
#: Values a median keeps around its rank in a further pass (more: a histogram narrows it).
REFINE_CAP = 1 << 12
#: Bins of that histogram.
REFINE_BINS = 1 << 10
FIGURES = ("baseline.png", "height_error.png", "flags_timeline.png", "pose_chi2.png",
           "led_quality.png", "range_residuals.png")
TRUTH_FIGURES = ("truth_errors.png", "truth_normalized.png")
SIDES = ("ant1", "ant2")
CHI2_1_95 = 3.841458820694124  # 95 % quantile of chi2(1)
_FRAME_KEYS = ("t_gps_s", "peak_dn", "size_px", "saturated", "n_spots", "n_rejected",
               "full_search", "range_m", "range_sigma_m", "q_cam_tgt", "t_cam_tgt", "cov_cam_tgt", "chi2",
               "dof", "status", "ok")
_BASELINE = {"length": "baseline/length", "length_sigma": "baseline/length_sigma",
             "roll": "baseline/roll_angle", "roll_sigma": "baseline/roll_angle_sigma",
             "height": "baseline/height_error"}


# ------------------------------------------------------------------------------ reductions

def _block_rows(datasets) -> int:
    """Rows per block for reading these datasets together: a power of two in [2**10, 2**18]."""
    row = sum(ds.dtype.itemsize * int(np.prod(ds.shape[1:], dtype=np.int64)) for ds in datasets)
    rows = BLOCK_BYTES // max(row, 1)
    return int(min(max(1 << max(int(rows).bit_length() - 1, 0), 1 << 10), 1 << 18))


def _blocks(n: int, rows: int):
    for a in range(0, n, rows):
        yield a, min(a + rows, n)


def _mix(i) -> np.ndarray:
    """splitmix64 of the integers ``i``: a fixed pseudo-random hash (sample membership)."""
    z = np.asarray(i, np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


class _Median:
    """Median (as ``np.median`` of the finite values) of a stream of blocks, in bounded memory.

    First pass (`add`): a deterministic sample of at most ``cap`` (`SAMPLE_CAP`) values: the
    i-th finite value of the stream is kept if the low bits of a hash of i are zero
    (probability 1/``stride``; the stride doubles, dropping about half, whenever more than
    ``cap`` are kept). A hash rather than every stride-th value: the sigmas are periodic in the
    pulse index (a camera frame every PRF/rate pulses) and a power-of-two stride aliases with
    that. Up to ``cap`` values the sample is the whole stream and the median is exact (the
    same number as ``np.median``, from the same values).

    Longer streams: the sample brackets the median's rank (6 standard deviations of a random
    sample's median) and further passes over the same stream (`refine` per block, then
    `end_pass`) count the values below and at the ends of the bracket and keep the ones inside,
    up to `REFINE_CAP`; more than that are counted in `REFINE_BINS` bins instead and the
    bracket narrows to the (lowest, highest) value of the median's bin for another pass (about
    6 n / sqrt(cap) / REFINE_BINS values left). The median is then picked exactly, in fixed
    memory whatever n (one further pass up to ~2e6 values, two up to ~2e9). Should the bracket
    miss (not expected at 6 sigma), the sample's median is kept (approximate, within
    ~1/sqrt(cap) in quantile). An exact method on a bounded subsample rather than a fixed
    histogram: the values' range is not known in advance and a histogram of it would make
    every median approximate. The sample also serves histograms (a random subsample once the
    stream exceeds ``cap``) and plot levels.
    """

    def __init__(self, cap: int | None = None, keep: bool = True):
        self.cap = cap or SAMPLE_CAP
        self.keep = keep  # keep the sample through the further passes (for a histogram)
        self.n = 0
        self.stride = 1
        self._parts: list[np.ndarray] = []  # kept values
        self._hash: list[np.ndarray] = []  # their hashes' low 32 bits (once decimating)
        self._kept = 0
        # further passes (streams longer than cap): bracket, counts, the values inside
        self._approx = self._value = None
        self._done, self._passes = False, 0

    @staticmethod
    def _finite(x) -> np.ndarray:
        x = np.asarray(x, float).ravel()
        return x[np.isfinite(x)]

    def add(self, x) -> None:
        x = self._finite(x)
        if not x.size:
            return
        first, self.n = self.n, self.n + x.size
        if self.stride > 1:
            h = _mix(np.arange(first, self.n, dtype=np.uint64)).astype(np.uint32)
            keep = (h & np.uint32(self.stride - 1)) == 0
            x = x[keep]
            self._hash.append(h[keep])
        self._parts.append(x.copy())
        self._kept += x.size
        while self._kept > self.cap:
            v = np.concatenate(self._parts)
            # while complete the kept values are the stream's positions 0 .. n-1
            h = (np.concatenate(self._hash) if self.stride > 1
                 else _mix(np.arange(v.size, dtype=np.uint64)).astype(np.uint32))
            self.stride *= 2
            keep = (h & np.uint32(self.stride - 1)) == 0
            self._parts, self._hash, self._kept = [v[keep]], [h[keep]], int(np.count_nonzero(keep))

    def sample(self) -> np.ndarray:
        """The kept values (all finite values, in stream order, while `complete`)."""
        if len(self._parts) != 1:
            self._parts = [np.concatenate(self._parts) if self._parts else np.zeros(0)]
        if len(self._hash) > 1:
            self._hash = [np.concatenate(self._hash)]
        return self._parts[0]

    @property
    def complete(self) -> bool:
        return self.stride == 1

    @property
    def needs_refine(self) -> bool:
        """A further pass over the stream is needed (`refine` each block, then `end_pass`)."""
        return not self.complete and not self._done

    def begin_refine(self) -> None:
        if self._approx is not None:
            return
        s = np.sort(self.sample())
        self._approx = float(np.median(s))
        j, d = s.size // 2, int(3 * np.sqrt(s.size)) + 2
        self._bracket(s[max(j - d, 0)], s[min(j + d, s.size - 1)])
        if not self.keep:
            self._parts, self._hash = [], []

    def _bracket(self, lo, hi) -> None:
        self._lo, self._hi = float(lo), float(hi)
        self._below = self._at_lo = self._at_hi = self._n_in = 0
        self._inside: list[np.ndarray] | None = []
        self._edges = np.linspace(self._lo, self._hi, REFINE_BINS + 1)
        self._bn = np.zeros(REFINE_BINS, np.int64)
        self._bmin, self._bmax = np.full(REFINE_BINS, np.inf), np.full(REFINE_BINS, -np.inf)

    def refine(self, x) -> None:
        """One block of the stream (in the first pass's order) in a further pass."""
        if self._done or self._approx is None:
            return
        x = self._finite(x)
        lo, hi = self._lo, self._hi
        self._below += int(np.count_nonzero(x < lo))
        self._at_lo += int(np.count_nonzero(x == lo))
        if hi != lo:
            self._at_hi += int(np.count_nonzero(x == hi))
        inside = x[(x > lo) & (x < hi)]
        if not inside.size:
            return
        self._n_in += inside.size
        if self._inside is not None:
            if self._n_in > REFINE_CAP:  # too many to keep: narrow by the histogram instead
                self._inside = None
            else:
                self._inside.append(inside.copy())
        k = np.clip(np.searchsorted(self._edges, inside, side="right") - 1, 0, REFINE_BINS - 1)
        self._bn += np.bincount(k, minlength=REFINE_BINS)
        np.minimum.at(self._bmin, k, inside)
        np.maximum.at(self._bmax, k, inside)

    def end_pass(self) -> None:
        """After a further pass: the exact median, or a narrower bracket for one more pass."""
        if self._done or self._approx is None:
            return
        self._passes += 1
        inside = np.sort(np.concatenate(self._inside)) if self._inside else np.zeros(0)
        cum = np.cumsum(self._bn)
        ends = []  # per rank: its value if known, else (lowest, highest) value of its bin
        for r in ((self.n - 1) // 2, self.n // 2):
            r -= self._below
            if r < 0 or r >= self._at_lo + self._n_in + self._at_hi:
                ends = None  # the bracket missed (not expected: 6 sigma)
                break
            if r < self._at_lo:
                ends.append(self._lo)
            elif r >= self._at_lo + self._n_in:
                ends.append(self._hi)
            elif self._inside is not None:
                ends.append(float(inside[r - self._at_lo]))
            else:
                j = int(np.searchsorted(cum, r - self._at_lo, side="right"))
                ends.append((self._bmin[j], self._bmax[j]))
        if ends is None or self._passes >= 8:
            self._done = True  # keep the sample's median (approximate)
        elif all(isinstance(e, float) for e in ends):
            self._value, self._done = float((ends[0] + ends[1]) / 2), True
        else:
            lo = ends[0] if isinstance(ends[0], float) else ends[0][0]
            hi = ends[1] if isinstance(ends[1], float) else ends[1][1]
            self._bracket(lo, hi)

    def value(self) -> float:
        if not self.n:
            return float("nan")
        if self._approx is not None:
            return self._approx if self._value is None else self._value
        return float(np.median(self.sample()))

    def quantile(self, q) -> float:
        """Quantile of the sample (exact while `complete`; for plot limits)."""
        return float(np.quantile(self.sample(), q))


def _refine_pass(meds: dict, blocks) -> None:
    """The further passes of the medians of ``meds`` that need them: ``blocks(keys)`` iterates
    over the stream again, per block a {key: values} for those keys (first pass's order)."""
    todo = {k: m for k, m in meds.items() if m.needs_refine}
    for m in todo.values():
        m.begin_refine()
    while todo:
        for vals in blocks(tuple(todo)):
            for k, m in todo.items():
                m.refine(vals[k])
        for m in todo.values():
            m.end_pass()
        todo = {k: m for k, m in todo.items() if m.needs_refine}


class _Moments:
    """Count, sum, sum of squares (and optionally the centred one, for std) of a stream."""

    def __init__(self, centred=False):
        self.n, self.s1, self.s2, self.m2, self.centred = 0, 0.0, 0.0, 0.0, centred

    def add(self, x) -> None:
        x = np.asarray(x, float).ravel()
        if not x.size:
            return
        nb, s1 = x.size, float(np.sum(x))
        if self.centred:  # Chan et al.: merge the block's centred sum of squares
            m2b = float(np.sum((x - s1 / nb) ** 2))
            if self.n:
                d = s1 / nb - self.s1 / self.n
                m2b += d * d * self.n * nb / (self.n + nb)
            self.m2 += m2b
        self.n += nb
        self.s1 += s1
        self.s2 += float(np.sum(x * x))

    @property
    def mean(self) -> float:
        return self.s1 / self.n if self.n else float("nan")

    @property
    def rms(self) -> float:
        return float(np.sqrt(self.s2 / self.n)) if self.n else float("nan")

    @property
    def std(self) -> float:
        return float(np.sqrt(self.m2 / self.n)) if self.n else float("nan")


class _Bins:
    """Time bins shared by the series of one table; none (raw samples) up to MAX_POINTS rows."""

    def __init__(self, n_rows: int, t_lo: float = 0.0, t_hi: float = 0.0):
        self.raw = n_rows <= MAX_POINTS
        if not self.raw:
            self.nb = MAX_POINTS // 2
            self.edges = np.linspace(t_lo, t_hi if t_hi > t_lo else t_lo + 1e-9, self.nb + 1)

    def block(self, t):
        """Bin index of a block's rows: (k, starts of the runs of equal k or None, k per run)."""
        if self.raw:
            return None
        k = np.clip(np.searchsorted(self.edges, t, side="right") - 1, 0, self.nb - 1)
        if k.size and np.all(k[1:] >= k[:-1]):  # time-ordered: reduce the runs
            starts = np.flatnonzero(np.r_[True, k[1:] != k[:-1]])
            return k, starts, k[starts]
        return k, None, None


class _Series:
    """One plotted series, built block by block: the samples themselves if the table has at
    most MAX_POINTS rows, else per time bin of `_Bins` the min and max of its finite values and
    the first and last time of those (NaN where a bin has none: a gap, as invalid pulses are).
    Drawn as (first time, min), (last time, max) per bin, so every spike stays visible."""

    def __init__(self, bins: _Bins):
        self.bins = bins
        if bins.raw:
            self._t, self._y = [], []
        else:
            nb = bins.nb
            self.lo, self.tlo = np.full(nb, np.inf), np.full(nb, np.inf)
            self.hi, self.thi = np.full(nb, -np.inf), np.full(nb, -np.inf)

    def add(self, t, y, ix) -> None:
        y = np.asarray(y, float)
        if self.bins.raw:
            self._t.append(np.array(t, float))
            self._y.append(y.copy())
            return
        k, starts, kk = ix
        f = np.isfinite(y)
        if not f.any():
            return
        for acc, tacc, op, fill in ((self.lo, self.tlo, np.minimum, np.inf),
                                    (self.hi, self.thi, np.maximum, -np.inf)):
            yy, tt = np.where(f, y, fill), np.where(f, t, fill)
            if starts is not None:
                acc[kk] = op(acc[kk], op.reduceat(yy, starts))
                tacc[kk] = op(tacc[kk], op.reduceat(tt, starts))
            else:
                op.at(acc, k, yy)
                op.at(tacc, k, tt)

    def _raw(self):
        t = np.concatenate(self._t) if self._t else np.zeros(0)
        y = np.concatenate(self._y) if self._y else np.zeros(0)
        o = np.argsort(t, kind="stable")
        return t[o], y[o]

    def _bin_y(self, i):
        y = (self.lo, self.hi)[i]
        return np.where(np.isfinite(y), y, np.nan).repeat(2)

    def xy(self, t0: float, scale: float = 1.0, offset: float = 0.0):
        """(t - t0, scale (y - offset)): the samples, or per bin (first, min), (last, max)."""
        if self.bins.raw:
            t, y = self._raw()
        else:
            e = self.bins.edges
            tlo = np.where(np.isfinite(self.tlo), self.tlo, e[:-1])
            thi = np.where(np.isfinite(self.thi), self.thi, e[1:])
            t = np.column_stack([tlo, thi]).ravel()
            y = np.column_stack([self.lo, self.hi]).ravel()
            y = np.where(np.isfinite(y), y, np.nan)
        return t - t0, scale * (y - offset)

    def bin_lo(self, scale=1.0, offset=0.0):
        """Per-bin minimum, twice per bin (to pair with `xy`); the samples if raw."""
        return scale * ((self._raw()[1] if self.bins.raw else self._bin_y(0)) - offset)

    def bin_hi(self, scale=1.0, offset=0.0):
        """Per-bin maximum, twice per bin (to pair with `xy`); the samples if raw."""
        return scale * ((self._raw()[1] if self.bins.raw else self._bin_y(1)) - offset)


# ------------------------------------------------------------------------------ loading

class _TruthMismatch(Exception):
    """The truth does not fit the product (other pulses, missing datasets)."""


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


def _product_meta(f) -> tuple[dict, dict]:
    """Root attributes and the flag bit names of baseline.h5 (small; no per-pulse data)."""
    attrs = {k: (v.decode() if isinstance(v, bytes) else v) for k, v in f.attrs.items()}
    bits = {}
    if "quality/flags" in f:
        for k, v in f["quality/flags"].attrs.items():
            if k.startswith("bit_"):
                n = int(k.split("_")[1])
                bits[n] = (k.split("_", 2)[2], v.decode() if isinstance(v, bytes) else str(v))
    return attrs, dict(sorted(bits.items()))


def _load(output_dir: Path, truth_path=None, plots=True) -> dict:
    """Everything the summary and the figures need, reduced block by block (bounded memory)."""
    import h5py

    from pipeline.errors import InputError

    path = output_dir / "baseline.h5"
    if not path.exists():
        raise InputError(path, "baseline.h5", str(path), "product not found",
                         fix="run the pipeline first, or give the flight's output_dir")
    if truth_path is not None:
        truth_path = Path(truth_path)
        if not truth_path.exists():
            raise InputError(truth_path, "truth", str(truth_path), "truth file not found")
    try:
        f = h5py.File(path, "r")
    except OSError as err:
        raise InputError(path, "baseline.h5", str(path), f"cannot read HDF5: {err}") from None
    with f:
        attrs, bits = _product_meta(f)
        for k in ("/pulse/time", "/quality/valid", "/quality/flags"):
            if k[1:] not in f:
                raise InputError(path, k, None, "dataset missing (ICD section 5)")
        try:
            prov = json.loads(attrs.get("provenance", "{}"))
        except json.JSONDecodeError:
            prov = {}
        calib, calib_err = _calibration(prov) if prov else (None, "no provenance attribute")
        g = None
        if truth_path is not None:
            try:
                g = h5py.File(truth_path, "r")
            except OSError as err:
                raise InputError(truth_path, "truth", str(truth_path), f"cannot read HDF5: {err}") from None
        try:
            P = _scan_pulses(f, bits, g, plots)
        except _TruthMismatch as err:
            raise InputError(truth_path, "truth", str(truth_path),
                             f"cannot compare with the product: {err}") from None
        except OSError as err:
            raise InputError(path, "baseline.h5", str(path), f"cannot read HDF5: {err}") from None
        finally:
            if g is not None:
                g.close()
    frames = {}
    for s in SIDES:
        fp = output_dir / "work" / s / "frames.h5"
        frames[s] = _scan_frames(fp, calib[s] if calib else None, P, plots) if fp.exists() else None
    fc = prov.get("flight_config", {}) if isinstance(prov, dict) else {}
    return {"P": P, "attrs": attrs, "bits": bits, "prov": prov, "calib": calib,
            "calib_err": calib_err, "frames": frames, "flight_config": fc}


# ------------------------------------------------------------------------------ pulses

def _scan_pulses(f, bits: dict, g, plots: bool) -> dict:
    """Counts, medians, flag bins and series of baseline.h5 (and the truth comparison)."""
    T, V, F = f["pulse/time"], f["quality/valid"], f["quality/flags"]
    n = int(T.shape[0])
    have = {k: f[p] for k, p in _BASELINE.items() if p in f}
    t0 = float(T[0]) if n else 0.0
    P = {"n": n, "valid": 0, "t_first": t0 if n else float("nan"),
         "t_last": float(T[-1]) if n else float("nan"), "t0": t0, "have": set(have),
         "med": {k: _Median(keep=False) for k in have}}
    count_bits = sorted(set(range(32)) | set(bits))
    bit_counts = dict.fromkeys(count_bits, 0)
    tr = _Truth(f, g) if g is not None else None
    rows = _block_rows([T, V, F, *have.values()] + (tr.datasets() if tr else []))
    bins = None
    if plots:
        # flags timeline: the fraction of pulses per bit in nbf bins over [first, last] pulse
        nbf = int(min(max(n, 1), 1500))
        tl = float(T[-1]) - t0 if n else 0.0
        P["flag_edges"] = edges = np.linspace(0.0, tl if tl > 0.0 else 1e-9, nbf + 1)
        flag_w, flag_n = np.zeros((1 + len(bits), nbf)), np.zeros(nbf)
        bins = _Bins(n, *_minmax(T, rows)) if n > MAX_POINTS else _Bins(n)
        S = P["series"] = {k: _Series(bins) for k in ("L", "L-", "L+", "sL", "r", "r-", "r+", "sr", "h")}
        if tr is not None:
            tr.series(bins)
    for a, b in _blocks(n, rows):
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
        for a, b in _blocks(n, _block_rows([V, *(have[k] for k in keys)])):
            v = V[a:b].astype(bool)
            yield {k: have[k][a:b][v] for k in keys}

    _refine_pass(P["med"], valid_values)
    P["bit_counts"] = bit_counts
    if plots:
        P["flag_img"] = flag_w / np.maximum(flag_n, 1)
    P["truth"] = tr.result(P) if tr is not None else None
    P["truth_plot"] = tr if plots else None
    return P


def _minmax(ds, rows) -> tuple[float, float]:
    lo, hi = np.inf, -np.inf
    for a, b in _blocks(int(ds.shape[0]), rows):
        x = ds[a:b]
        x = x[np.isfinite(x)]
        if x.size:
            lo, hi = min(lo, float(x.min())), max(hi, float(x.max()))
    return (lo, hi) if lo <= hi else (0.0, 0.0)


class _Truth:
    """The accuracy of the product against the simulator truth, block by block.

    The same numbers as `pipeline.evaluate.compare` (which reads both files whole), from
    counts and sums over the valid pulses (medians: the product's, see `_Median`), plus the
    series of truth_errors.png and the error/sigma moments and samples of truth_normalized.png.
    """

    _PAIRED = ("baseline/length", "baseline/roll_angle", "antenna1/position_ecef",
               "antenna2/position_ecef", "antenna1/attitude_body", "antenna2/attitude_body")

    def __init__(self, f, g):
        if "pulse/time" not in g:
            raise _TruthMismatch("'pulse/time' not in the truth")
        if g["pulse/time"].shape != f["pulse/time"].shape:
            raise _TruthMismatch("product and truth have different pulse times")
        self.f, self.g = f, g
        self.m = {k: _Moments() for k in ("eL", "er", "zL", "zr", "e1", "e2", "a1", "a2")}
        # error / sigma of the valid pulses (finite): moments and a sample for the histogram
        self.z = {"length": (_Moments(centred=True), _Median(HIST_CAP)),
                  "roll angle": (_Moments(centred=True), _Median(HIST_CAP))}
        self.nan = dict.fromkeys(("length_sigma", "roll_sigma", "height"), 0)
        self.S = None

    def datasets(self):
        return [self.g["pulse/time"]] + [h[k] for k in self._PAIRED for h in (self.f, self.g) if k in h]

    def series(self, bins):
        self.S = {k: _Series(bins) for k in ("sL", "sr", "eL", "er", "e1x", "e1y", "e1z", "e1n",
                                            "e2x", "e2y", "e2z", "e2n")}

    def block(self, a, b, t, v, cols, ix):
        from scipy.spatial.transform import Rotation

        if np.any(self.g["pulse/time"][a:b] != t):
            raise _TruthMismatch("product and truth have different pulse times")
        if not v.any() and self.S is None:
            return

        def col(h, name):
            if name not in h:
                raise _TruthMismatch(f"'{name}' not in the {'truth' if h is self.g else 'product'}")
            return h[name][a:b]

        try:
            L, r = col(self.f, "baseline/length"), col(self.f, "baseline/roll_angle")
            sL, sr = col(self.f, "baseline/length_sigma"), col(self.f, "baseline/roll_angle_sigma")
            eL, er = L - col(self.g, "baseline/length"), r - col(self.g, "baseline/roll_angle")
            E = {k: col(self.f, f"antenna{k}/position_ecef") - col(self.g, f"antenna{k}/position_ecef")
                 for k in (1, 2)}
        except _TruthMismatch:
            if v.any():
                raise
            return  # as compare: nothing is compared without a valid pulse
        self.m["eL"].add(eL[v])
        self.m["er"].add(er[v])
        self.m["zL"].add(eL[v] / sL[v])
        self.m["zr"].add(er[v] / sr[v])
        self.nan["length_sigma"] += int(np.count_nonzero(np.isnan(sL[v])))
        self.nan["roll_sigma"] += int(np.count_nonzero(np.isnan(sr[v])))
        if "height" in cols:
            self.nan["height"] += int(np.count_nonzero(np.isnan(cols["height"][v])))
        for name, e, s in (("length", eL, sL), ("roll angle", er, sr)):
            z = (e / s)[v]
            z = z[np.isfinite(z)]
            self.z[name][0].add(z)
            self.z[name][1].add(z)
        for k in (1, 2):
            self.m[f"e{k}"].add(np.linalg.norm(E[k][v], axis=1))
            if v.any():
                dq = (Rotation.from_quat(col(self.f, f"antenna{k}/attitude_body")[v])
                      * Rotation.from_quat(col(self.g, f"antenna{k}/attitude_body")[v]).inv())
                self.m[f"a{k}"].add(dq.magnitude())
        if self.S is not None:
            S = self.S
            S["sL"].add(t, 1e3 * sL, ix)
            S["sr"].add(t, sr / ARCSEC, ix)
            S["eL"].add(t, 1e3 * eL, ix)
            S["er"].add(t, er / ARCSEC, ix)
            for k in (1, 2):
                for j, axis in enumerate("xyz"):
                    S[f"e{k}{axis}"].add(t, 1e3 * E[k][:, j], ix)
                S[f"e{k}n"].add(t, 1e3 * np.linalg.norm(E[k], axis=1), ix)

    def result(self, P) -> dict:
        out = {"pulses": P["n"], "valid": P["valid"]}
        if not P["valid"]:
            return out
        m = self.m
        out["length_rms_mm"] = 1e3 * m["eL"].rms
        out["length_bias_mm"] = 1e3 * m["eL"].mean
        out["roll_rms_arcsec"] = m["er"].rms / ARCSEC
        out["roll_bias_arcsec"] = m["er"].mean / ARCSEC
        out["length_error_over_sigma_rms"] = m["zL"].rms
        out["roll_error_over_sigma_rms"] = m["zr"].rms
        if "height" not in P["med"]:
            raise _TruthMismatch("'baseline/height_error' not in the product")
        # np.median over the valid pulses, as compare: NaN if any is NaN
        med = {k: float("nan") if self.nan[k] else P["med"][k].value() for k in self.nan}
        out["length_sigma_median_mm"] = 1e3 * med["length_sigma"]
        out["roll_sigma_median_arcsec"] = med["roll_sigma"] / ARCSEC
        out["height_error_median_m"] = med["height"]
        for k in (1, 2):
            out[f"antenna{k}_ecef_rms_mm"] = 1e3 * m[f"e{k}"].rms
            out[f"antenna{k}_attitude_rms_arcsec"] = m[f"a{k}"].rms / ARCSEC
        return out
# ------------------------------------------------------------------------------ frames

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


def _frame_ok(c: dict, n: int):
    from pipeline.resection import UNUSABLE

    if "ok" in c:
        return c["ok"].astype(bool)
    if "status" in c:
        return (c["status"] & int(UNUSABLE)) == 0
    return np.ones(n, bool)


def _range_block(c: dict, ok, cal):
    """Measured minus predicted range (from the solved pose) of a block's frames with a pose:
    (selected rows, residual m, sigma m, range used, standardised residual) or None."""
    from scipy.spatial.transform import Rotation

    from pipeline.camera import laser_range
    from pipeline.resection import PoseStatus

    sel = ok & np.isfinite(c["range_m"]) & np.all(np.isfinite(c["q_cam_tgt"]), axis=1)
    if not sel.any():
        return None
    R = Rotation.from_quat(c["q_cam_tgt"][sel])
    pred, J = laser_range(cal.laser, cal.reflector, R, c["t_cam_tgt"][sel])
    res = c["range_m"][sel] - pred
    sig = c["range_sigma_m"][sel] if "range_sigma_m" in c else np.full(res.size, cal.laser.sigma)
    sig = np.where(np.isfinite(sig) & (sig > 0), sig, cal.laser.sigma)
    st = c["status"][sel] if "status" in c else np.zeros(res.size, np.uint8)
    used = (st & int(PoseStatus.RANGE_MISSING | PoseStatus.RANGE_OUTLIER)) == 0
    # Post-fit residual of an observation used in the fit: var = sigma^2 - J C J^T (the fit
    # absorbs part of the noise); its standardised value is N(0, 1) if the sigmas are right.
    z = np.full(res.size, np.nan)
    if "cov_cam_tgt" in c:
        C = c["cov_cam_tgt"][sel]
        var = sig**2 - np.einsum("ni,nij,nj->n", J, C, J)
        good = used & np.isfinite(var) & (var > 1e-6 * sig**2)
        z[good] = res[good] / np.sqrt(var[good])
    return sel, res, sig, used, z


def _scan_frames(path: Path, cal, P: dict, plots: bool) -> dict | None:
    """Counts, medians, range residuals, flag rows and series of one side's frames.h5."""
    import h5py

    from pipeline.resection import PoseStatus

    with h5py.File(path, "r") as f:
        if "t_gps_s" not in f:
            return None
        D = {k: f[k] for k in _FRAME_KEYS if k in f}
        T = D.pop("t_gps_s")
        n = int(T.shape[0])
        rows = _block_rows([T, *D.values()])
        bits = [b for b in PoseStatus if b.value]
        with_range = cal is not None and {"q_cam_tgt", "t_cam_tgt", "range_m"} <= D.keys()
        Fr = {"n": n, "with_pose": 0, "status": dict.fromkeys(bits, 0) if "status" in D else None,
              "keys": set(D), "med": {k: _Median(keep=k == "chi2")  # chi2: also its histogram
                                      for k in ("chi2", "peak_dn", "size_px") if k in D},
              "chi2_n": 0, "chi2_above": 0, "dof_n": {0: 0, 1: 0}, "rejected": 0, "full": 0,
              "saturated": 0, "n_leds": int(D["peak_dn"].shape[1]) if "peak_dn" in D else 0,
              "rr": None}
        if with_range:
            rr = {"n": 0, "res_used": _Moments(), "z": _Moments(centred=True), "z_sample": _Median(HIST_CAP),
                  "sig": _Median(HIST_CAP), "not_used": 0}
        # time order (chain_frames writes the table sorted by time) and span
        lo, hi, ordered, prev = np.inf, -np.inf, True, -np.inf
        for a, b in _blocks(n, rows):
            t = T[a:b]
            ordered = ordered and t[0] >= prev and bool(np.all(t[1:] >= t[:-1]))
            prev = t[-1]
            lo, hi = min(lo, float(np.min(t))), max(hi, float(np.max(t)))
        # a table not in time order (not written by chain_frames): its times alone are sorted
        # in memory (8 bytes per frame) for the spacing statistics; the rest does not need order
        t_sorted = None if ordered else np.sort(T[()])
        if plots:
            bins = _Bins(n, lo, hi)
            S = Fr["series"] = {k: _Series(bins) for k in ("chi2_1", "chi2_0", "rejected", "full", "saturated",
                                                           "res_used", "res_not_used")}
            for k in range(Fr["n_leds"]):
                S[f"peak{k}"], S[f"size{k}"] = _Series(bins), _Series(bins)
            t0, edges = P["t0"], P["flag_edges"]
            nbf = edges.size - 1
            no_pose = np.zeros(nbf)
        for a, b in _blocks(n, rows):
            t = T[a:b]
            c = {k: ds[a:b] for k, ds in D.items()}
            ok = _frame_ok(c, t.size)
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
            rb = _range_block(c, ok, cal) if with_range else None
            if rb is not None:
                sel, res, sig, used, z = rb
                rr["n"] += res.size
                rr["res_used"].add(res[used])
                zf = z[np.isfinite(z)]
                rr["z"].add(zf)
                rr["z_sample"].add(zf)
                rr["sig"].add(sig)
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
                for key, u in (("res_used", used), ("res_not_used", ~used)):
                    y = np.full(t.size, np.nan)
                    y[np.flatnonzero(sel)[u]] = 1e3 * res[u]
                    S[key].add(t, y, ix)
            kk = np.searchsorted(edges, t[~ok] - t0, side="right") - 1
            no_pose[kk[(kk >= 0) & (kk < nbf)]] = 1.0

        def frame_values(keys):
            need = set(keys) | ({"dof", "ok", "status"} if "chi2" in keys else set())
            for a, b in _blocks(n, rows):
                c = {k: D[k][a:b] for k in D if k in need}
                yield _frame_values(c, _frame_ok(c, b - a))

        _refine_pass(Fr["med"], frame_values)

        # frame spacing: median, then the gaps (> 1.5 x median) and the frames they miss
        def spacings():
            if t_sorted is not None:
                for a, b in _blocks(n - 1, rows):
                    yield t_sorted[a:b], t_sorted[a + 1:b + 1]
                return
            last = None
            for a, b in _blocks(n, rows):
                t = T[a:b]
                t = t if last is None else np.r_[last, t]
                last = t[-1:]
                if t.size > 1:
                    yield t[:-1], t[1:]

        if n >= 2:
            mdt = _Median(keep=False)
            for t1, t2 in spacings():
                mdt.add(t2 - t1)
            _refine_pass({"dt": mdt}, lambda keys: ({"dt": t2 - t1} for t1, t2 in spacings()))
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


# ------------------------------------------------------------------------------ numbers

def _side_summary(Fr: dict | None) -> dict:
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


def _summary_from(ld: dict) -> dict:
    P = ld["P"]
    n = P["n"]
    s = {"flight_id": str(ld["attrs"].get("flight_id", "?")),
         "product_version": str(ld["attrs"].get("product_version", "?")),
         "software_version": str(ld["attrs"].get("software_version", "?")),
         "gps_week": int(ld["attrs"].get("gps_week", -1)),
         "pulses": n, "valid": P["valid"], "valid_fraction": P["valid"] / n if n else float("nan"),
         "t_first_gps_s": P["t_first"], "t_last_gps_s": P["t_last"]}
    for key, name, scale in (("length_sigma", "length_sigma_median_mm", 1e3),
                             ("roll_sigma", "roll_sigma_median_arcsec", 1 / ARCSEC),
                             ("height", "height_error_median_m", 1.0),
                             ("length", "length_median_m", 1.0),
                             ("roll", "roll_median_deg", 180 / np.pi)):
        s[name] = scale * P["med"][key].value() if key in P["med"] and P["valid"] else float("nan")
    s["flag_counts"] = {name: P["bit_counts"][b] for b, (name, _) in ld["bits"].items()}
    # bits set in the data but not described in the attributes
    undocumented = [b for b in range(32) if P["bit_counts"][b] and b not in ld["bits"]]
    if undocumented:
        s["undocumented_flag_bits"] = undocumented
    s["sides"] = {side: _side_summary(ld["frames"][side]) for side in SIDES}
    if P["truth"] is not None:
        s["truth"] = P["truth"]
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
    return _summary_from(_load(Path(output_dir), truth_path, plots=False))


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



# ------------------------------------------------------------------------------ plotting

def _band(ax, t0, y: _Series, lo: _Series, hi: _Series, color, label, scale=1.0, offset=0.0):
    """y with the band [lo, hi] (y -+ 1 sigma); per-bin extremes of the band for long series."""
    tl, yy = y.xy(t0, scale, offset)
    ax.fill_between(tl, lo.bin_lo(scale, offset), hi.bin_hi(scale, offset), color=color, alpha=0.25,
                    lw=0, label="±1σ")
    ax.plot(tl, yy, color=color, lw=0.8, label=label)


def _no_data(ax, why="no data"):
    ax.text(0.5, 0.5, why, transform=ax.transAxes, ha="center", va="center", fontsize=12,
            color="0.4")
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



class _Ctx:
    def __init__(self, ld, outdir: Path):
        self.ld, self.outdir = ld, outdir
        self.P = ld["P"]
        self.t0 = self.P["t0"]
        self.xlabel = f"time since first pulse [s]  (t0 = {self.t0:.6f} s of GPS week {ld['attrs'].get('gps_week', '?')})"


def _fig_baseline(c: _Ctx, plt):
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


def _fig_height(c: _Ctx, plt):
    fig, ax = plt.subplots(figsize=(11, 3.5))
    if not c.P["valid"] or "height" not in c.P["have"]:
        _no_data(ax, "no data: no valid pulse")
        return fig
    ax.plot(*c.P["series"]["h"].xy(c.t0), lw=0.8, color="C2")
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
        axs[i, 0].axhline(stats.chi2.ppf(0.999, 1), color="k", ls=":", lw=0.8, label="chi2(1) 99.9 %")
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
            ax.hist(np.clip(x, 0, top), bins=40, range=(0, top), density=True, color="C0", alpha=0.6,
                    label=f"{side}, {m.n} frames")
            g = np.linspace(top / 400, top, 400)
            ax.plot(g, stats.chi2.pdf(g, 1), "k", lw=1, label="chi2(1) pdf")
            ax.set_yscale("log")
            ax.set_title(f"{100 * Fr['chi2_above'] / Fr['chi2_n']:.1f} % above the 95 % quantile (expect 5 %)",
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


def _fig_range(c: _Ctx, plt):
    fig, axs = plt.subplots(2, 2, figsize=(11, 7),
                            gridspec_kw={"width_ratios": [2, 1]})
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
        ax.plot(*S["res_used"].xy(c.t0), ".", ms=3, color="C0", label="range used")
        if rr["not_used"]:
            ax.plot(*S["res_not_used"].xy(c.t0), "x", ms=4, color="C3", label="range not used (outlier)")
        s0 = 1e3 * rr["sig"].value()
        for m, ls in ((1, "--"), (3, ":")):
            ax.axhline(m * s0, color="k", ls=ls, lw=0.7)
            ax.axhline(-m * s0, color="k", ls=ls, lw=0.7, label=f"±{m}σ LRF")
        ax.set_ylabel(f"{side} range residual [mm]")
        ax.set_title(f"{side}: measured range - range predicted from the solved pose", fontsize=9)
        ax.legend(fontsize=7, loc="upper right")
        ax.grid(alpha=0.3)
        ax = axs[i, 1]
        z, zs = rr["z"], rr["z_sample"]
        if z.n:
            # histogram of a sample (all values up to HIST_CAP); mean and std are exact
            x = zs.sample()
            lim = max(4.0, float(np.quantile(np.abs(x), 0.995)))
            ax.hist(np.clip(x, -lim, lim), bins=40, range=(-lim, lim), density=True, color="C0", alpha=0.6)
            g = np.linspace(-lim, lim, 200)
            ax.plot(g, np.exp(-g * g / 2) / np.sqrt(2 * np.pi), "k", lw=1, label="N(0, 1)")
            ax.set_title(f"standardised residual: mean {z.mean:+.2f}, std {z.std:.2f}", fontsize=9)
            ax.legend(fontsize=7)
        else:
            _no_data(ax, "no range used")
        ax.set_xlabel("residual / sqrt(σ² - J C Jᵀ)")
    axs[1, 0].set_xlabel(c.xlabel)
    _layout(fig, hspace=0.3)
    return fig


def _fig_truth_errors(c: _Ctx, plt):
    fig, axs = plt.subplots(4, 1, figsize=(11, 10), sharex=True)
    if not c.P["valid"]:
        for ax in axs:
            _no_data(ax, "no data: no valid pulse")
        return fig
    S = c.P["truth_plot"].S
    for ax, e, sg, lab in ((axs[0], "eL", "sL", "length error [mm]"),
                           (axs[1], "er", "sr", "roll error [arcsec]")):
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


def _fig_truth_norm(c: _Ctx, plt):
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
        # histogram of a sample (all values up to HIST_CAP); mean, std and RMS are exact
        x = zs.sample()
        lim = max(4.0, float(np.quantile(np.abs(x), 0.995)))
        ax.hist(np.clip(x, -lim, lim), bins=50, range=(-lim, lim), density=True, alpha=0.6, color="C0")
        g = np.linspace(-lim, lim, 200)
        ax.plot(g, np.exp(-g * g / 2) / np.sqrt(2 * np.pi), "k", lw=1, label="N(0, 1)")
        ax.set_title(f"{name} error / σ: mean {z.mean:+.2f}, std {z.std:.2f}, "
                     f"RMS {z.rms:.2f}", fontsize=9)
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

    from pipeline.errors import InputError
    from pipeline.io.files import write_text

    output_dir = Path(output_dir)
    ld = _load(output_dir, truth_path, plots=True)
    s = _summary_from(ld)
    rep = output_dir / "report"
    if rep.is_symlink():  # the figures would be written outside output_dir (pipeline.io.files)
        raise InputError(rep, "report", os.readlink(rep), "the report folder is a symbolic link",
                         "remove the link")
    rep.mkdir(parents=True, exist_ok=True)
    c = _Ctx(ld, rep)
    makers = [("baseline.png", _fig_baseline), ("height_error.png", _fig_height),
              ("flags_timeline.png", _fig_flags), ("pose_chi2.png", _fig_chi2),
              ("led_quality.png", _fig_leds), ("range_residuals.png", _fig_range)]
    if truth_path is not None:
        makers += [("truth_errors.png", _fig_truth_errors), ("truth_normalized.png", _fig_truth_norm)]
    figs = []
    with plt.rc_context({"font.size": 9}):
        for name, make in makers:
            _save(make(c, plt), rep / name)
            figs.append((name, *_TEXT[name]))
    write_text(rep / "summary.json", json.dumps(s, indent=2, sort_keys=True, default=float) + "\n")
    index = rep / "index.html"
    write_text(index, _html(s, ld, figs))
    return index
