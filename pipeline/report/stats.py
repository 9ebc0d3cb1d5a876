"""Streaming statistics of the report: every table is read in blocks of rows and reduced on the way.

Memory does not grow with the flight: counts, sums and sums of squares are exact (`Moments`);
medians come from a bounded sample refined to the exact value by further passes (`Median`);
the figures get per time bin minima and maxima (`Series` over `Bins`). Series with more than
`MAX_POINTS` samples are drawn as per-bin min/max envelopes over ``MAX_POINTS // 2`` time bins
(every spike stays visible).

The caps below are read when an object is made (``stats.SAMPLE_CAP``), so that the tests can
lower them and drive a small flight through every long-flight code path.
"""

from __future__ import annotations

import numpy as np

#: Above this many samples a series is drawn as a per-bin min/max envelope.
MAX_POINTS = 1000
#: Bytes of the datasets read per block of rows (rows per block: this over the bytes per row).
BLOCK_BYTES = 2 << 20
#: Values a median keeps in its first pass (exact up to this many values, see `Median`).
SAMPLE_CAP = 1 << 12
#: Values kept of a distribution only drawn as a histogram (or a plot level).
HIST_CAP = 1 << 12
#: Values a median keeps around its rank in a further pass (more: a histogram narrows it).
REFINE_CAP = 1 << 12
#: Bins of that histogram.
REFINE_BINS = 1 << 10


def block_rows(datasets) -> int:
    """Rows per block for reading these datasets together: a power of two in [2**10, 2**18]."""
    row = sum(ds.dtype.itemsize * int(np.prod(ds.shape[1:], dtype=np.int64)) for ds in datasets)
    rows = BLOCK_BYTES // max(row, 1)
    return int(min(max(1 << max(int(rows).bit_length() - 1, 0), 1 << 10), 1 << 18))


def blocks(n: int, rows: int):
    for a in range(0, n, rows):
        yield a, min(a + rows, n)


def mix(i) -> np.ndarray:
    """splitmix64 of the integers ``i``: a fixed pseudo-random hash (sample membership)."""
    z = np.asarray(i, np.uint64) + np.uint64(0x9E3779B97F4A7C15)
    z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    return z ^ (z >> np.uint64(31))


class Median:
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
            h = mix(np.arange(first, self.n, dtype=np.uint64)).astype(np.uint32)
            keep = (h & np.uint32(self.stride - 1)) == 0
            x = x[keep]
            self._hash.append(h[keep])
        self._parts.append(x.copy())
        self._kept += x.size
        while self._kept > self.cap:
            v = np.concatenate(self._parts)
            # while complete the kept values are the stream's positions 0 .. n-1
            h = (
                np.concatenate(self._hash)
                if self.stride > 1
                else mix(np.arange(v.size, dtype=np.uint64)).astype(np.uint32)
            )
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


def refine_pass(meds: dict, blocks) -> None:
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


class Moments:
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


class Bins:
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


class Series:
    """One plotted series, built block by block: the samples themselves if the table has at
    most MAX_POINTS rows, else per time bin of `Bins` the min and max of its finite values and
    the first and last time of those (NaN where a bin has none: a gap, as invalid pulses are).
    Drawn as (first time, min), (last time, max) per bin, so every spike stays visible."""

    def __init__(self, bins: Bins):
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
        for acc, tacc, op, fill in ((self.lo, self.tlo, np.minimum, np.inf), (self.hi, self.thi, np.maximum, -np.inf)):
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


def minmax(ds, rows) -> tuple[float, float]:
    """Smallest and largest finite value of a dataset, read in blocks ((0, 0) if none)."""
    lo, hi = np.inf, -np.inf
    for a, b in blocks(int(ds.shape[0]), rows):
        x = ds[a:b]
        x = x[np.isfinite(x)]
        if x.size:
            lo, hi = min(lo, float(x.min())), max(hi, float(x.max()))
    return (lo, hi) if lo <= hi else (0.0, 0.0)
