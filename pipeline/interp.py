"""Gap-aware interpolation of measured series, never extrapolating (ICD section 5).

Samples are split into *segments* wherever two consecutive valid samples are more than
``max_gap_s`` apart. A query is answered only inside a segment's span ``[t_first, t_last]``;
elsewhere the result is NaN and ``inside`` is False. Positions use scipy's ``CubicSpline``
(not-a-knot), attitudes scipy's ``RotationSpline`` (cubic in the rotation vector, C2). Both
extrapolate silently in scipy, so the span check here is what prevents it.

Uncertainty through interpolation: a cubic interpolating spline is linear in its samples,
``y(t) = sum_i w_i(t) y_i``, so with independent samples ``C(t) = sum_i w_i(t)^2 C_i``. On a
uniform grid the weights are the *cardinal* cubic spline ``w_i(t) = L((t - t_i)/dt)``, which
decays by about 0.27 per sample; we use it with ``|k| <= 8`` neighbours and the local sample
spacing (camera frames are uniform to within jitter; exact at the grid, an approximation at
segment edges, where not-a-knot weights differ). The same weights are used for attitudes.
"""

from __future__ import annotations

import functools

import numpy as np
from scipy.spatial.transform import Rotation, RotationSpline

from pipeline.frames import quat_mul

_K = 8
_GRID = np.arange(-40, 41, dtype=float)
_OFFSETS = np.arange(-_K + 1, _K + 1)


# scipy.interpolate is imported where a spline is built, not at the top of this module: it is
# ~0.15 s of every job's start (check_inputs and chain_frames import this module
# through others and never build a spline), and job starts lie on the DAG's critical path.
@functools.cache
def _cardinal_poly() -> np.ndarray:
    """The cardinal spline (not-a-knot ``CubicSpline`` through a unit impulse on ``_GRID``) on
    [frac - k] for the 2K offsets k = -K+1..K, as cubic polynomials in frac in [0, 1): row k of
    its PPoly on the unit interval starting at -k, (4, 2K), highest power first. Evaluating
    them as one (M, 4) @ (4, 2K) product is the same numbers as calling the spline, without
    its per-point interval search."""
    from scipy.interpolate import CubicSpline

    cardinal = CubicSpline(_GRID, (_GRID == 0).astype(float))
    return cardinal.c[:, np.searchsorted(_GRID, -_OFFSETS)]


def segment_bounds(t_s: np.ndarray, max_gap_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Index ranges ``[start, stop)`` of runs of samples with spacing <= max_gap_s."""
    t_s = np.asarray(t_s, float)
    if t_s.size == 0:
        return np.zeros(0, int), np.zeros(0, int)
    breaks = np.flatnonzero(np.diff(t_s) > max_gap_s) + 1
    starts = np.concatenate([[0], breaks])
    stops = np.concatenate([breaks, [t_s.size]])
    return starts, stops


class SegmentInterpolator:
    """Cubic interpolation of a sampled series inside gap-free segments only.

    Parameters
    ----------
    t_s : (N,) strictly increasing sample times, s
    values : (N, ...) float samples (positions, ranges), or None
    rotations : Rotation of N, or None
    max_gap_s : largest spacing across which to interpolate, s
    """

    def __init__(self, t_s, values=None, rotations=None, *, max_gap_s: float):
        t_s = np.asarray(t_s, float)
        if t_s.ndim != 1:
            raise ValueError(f"t_s: expected shape (N,), got {t_s.shape}")
        if t_s.size > 1 and not np.all(np.diff(t_s) > 0):
            raise ValueError("t_s: sample times must be strictly increasing")
        self.t_s = t_s
        self.max_gap_s = float(max_gap_s)
        self.values = None if values is None else np.asarray(values, float)
        self.rotations = rotations
        starts, stops = segment_bounds(t_s, max_gap_s)
        keep = stops - starts >= 2  # a lone sample spans no time: nothing to interpolate
        self.starts, self.stops = starts[keep], stops[keep]
        self._pos, self._rot, self._knots = [], [], []
        from scipy.interpolate import CubicSpline  # here, not at the top: see _cardinal_poly

        for a, b in zip(self.starts, self.stops):
            tt = t_s[a:b] - t_s[a]  # local time keeps the spline well conditioned
            self._pos.append(None if self.values is None else CubicSpline(tt, self.values[a:b], axis=0))
            self._rot.append(None if rotations is None else RotationSpline(tt, rotations[a:b]))
            self._knots.append(None if rotations is None else rotations[a:b].as_quat())

    def locate(self, t_query) -> tuple[np.ndarray, np.ndarray]:
        """Segment number of each query (-1 outside every segment) and the inside mask."""
        tq = np.asarray(t_query, float)
        seg = np.full(tq.shape, -1, dtype=np.int64)
        if self.starts.size:
            t0 = self.t_s[self.starts]
            t1 = self.t_s[self.stops - 1]
            k = np.searchsorted(t0, tq, side="right") - 1
            ok = (k >= 0) & (tq <= t1[np.clip(k, 0, None)])
            seg[ok] = k[ok]
        return seg, seg >= 0

    def __call__(self, t_query, derivative: int = 0):
        """Interpolated values (M, ...) (NaN outside), rotations as quaternions (M, 4) xyzw
        (NaN outside), and the inside mask (M,)."""
        tq = np.asarray(t_query, float)
        seg, inside = self.locate(tq)
        vals = None if self.values is None else np.full(tq.shape + self.values.shape[1:], np.nan)
        quat = None if self.rotations is None else np.full(tq.shape + (4,), np.nan)
        for s in np.unique(seg[inside]):
            m = seg == s
            tl = tq[m] - self.t_s[self.starts[s]]
            if vals is not None:
                vals[m] = self._pos[s](tl, derivative)
            if quat is not None:
                quat[m] = self._rotation_at(s, tl)
        return vals, quat, inside

    def _rotation_at(self, s: int, tl) -> np.ndarray:
        """Quaternions (M, 4) of segment s's RotationSpline at local times tl.

        What ``RotationSpline.__call__`` does (knot rotation times the rotation of the cubic
        rotation-vector increment), with the composition done by :func:`quat_mul`: scipy
        1.17's ``Rotation.__mul__`` is 20x slower (see pipeline.frames).
        """
        sp = self._rot[s]
        i = np.clip(np.searchsorted(sp.times, tl, side="right") - 1, 0, len(sp.times) - 2)
        return quat_mul(self._knots[s][i], Rotation.from_rotvec(sp.interpolator(tl)).as_quat())

    def noise_weights(self, t_query):
        """Sample indices (M, 2K) and cardinal-spline weights (M, 2K) of each query (0 outside)."""
        tq = np.asarray(t_query, float)
        seg, inside = self.locate(tq)
        n = self.t_s.size
        i = np.clip(np.searchsorted(self.t_s, tq, side="right") - 1, 0, max(n - 2, 0))
        dt = self.t_s[np.minimum(i + 1, n - 1)] - self.t_s[i]
        frac = np.where(dt > 0, (tq - self.t_s[i]) / np.where(dt > 0, dt, 1.0), 0.0)
        idx = i[:, None] + _OFFSETS[None, :]
        f2 = frac * frac
        w = np.stack([f2 * frac, f2, frac, np.ones_like(frac)], -1) @ _cardinal_poly()
        # neighbours outside the query's segment weigh nothing; only rows within K samples of
        # a segment end (or outside every segment) have any, so only those are masked
        a = np.where(inside, self.starts[np.clip(seg, 0, None)], 0)
        b = np.where(inside, self.stops[np.clip(seg, 0, None)], 0)
        edge = np.flatnonzero(~inside | (i - _K + 1 < a) | (i + _K >= b))
        if edge.size:
            ie = idx[edge]
            w[edge] = np.where((ie >= a[edge, None]) & (ie < b[edge, None]) & inside[edge, None], w[edge], 0.0)
            idx[edge] = np.clip(ie, 0, max(n - 1, 0))
        return idx, w

    def propagate_cov(self, t_query, cov, block: int = 65536) -> np.ndarray:
        """Covariance (M, d, d) of the interpolated value from sample covariances (N, d, d).

        ``out[m] = sum_k w[m, k]^2 cov[idx[m, k]]`` as a sparse (M x N) by dense (N x d^2)
        product, ``block`` queries at a time: neither the (M, 2K, d, d) gather of the sample
        covariances nor any other array of more than ``block`` rows is formed.
        """
        from scipy.sparse import csr_matrix

        tq = np.asarray(t_query, float)
        cov = np.asarray(cov, float)
        d = cov.shape[1:]
        flat = cov.reshape(cov.shape[0], int(np.prod(d, dtype=np.int64)))  # also for N = 0 samples
        out = np.full((tq.size,) + d, np.nan)
        if flat.shape[0] == 0:
            return out
        for a in range(0, tq.size, block):
            b = min(a + block, tq.size)
            idx, w = self.noise_weights(tq[a:b])
            m, k = idx.shape
            W = csr_matrix(((w * w).ravel(), idx.ravel(), np.arange(0, m * k + 1, k)), shape=(m, flat.shape[0]))
            out[a:b] = (W @ flat).reshape((m,) + d)
        _, inside = self.locate(tq)
        out[~inside] = np.nan
        return out
