"""LED spot detection and subpixel centres on one camera frame (mono8 / mono16).

ICD §2: the image of an LED is a small bright spot whose intensity centre is the projection of
the LED centre; glints can appear, LEDs can drop out. Pixel coordinates (u, v) = (column, row),
the centre of the top-left pixel is (0, 0).

Pipeline of ``detect_spots`` (full search):

1. Background level and noise: mean and standard deviation of a 1-in-64 decimated frame after
   clipping at median +- 4 x 1.4826 MAD (robust to the spots, and not quantised to whole DN
   like a plain median/MAD of integer data would be). Noise floor 1/sqrt(12) DN.
2. Segmentation: a 4x4 mean-pooled copy (frames >= 256 px a side) thresholded at its own
   background + ``threshold_sigma`` x noise, 8-connected components
   (``cv2.connectedComponentsWithStats``); each component opens a full-resolution search
   window, where a spot needs ``min_area_px`` pixels above the full-resolution threshold.
3. Subpixel centre in a (2h+1)^2 window around the brightest pixel, h = threshold radius
   + 2 px, all spots at once (vectorised):

   - ``"windowed_centroid"`` (default): iterative Gaussian-weighted centroid (SExtractor XWIN
     style, weight sigma = the spot's second-moment sigma, step factor 2);
   - ``"gauss_fit"``: least-squares fit of a pixel-integrated circular Gaussian
     (u0, v0, sigma, flux, background) by Levenberg-Marquardt; saturated pixels and pixels
     outside the image get zero weight, so a saturated spot is centred on its unsaturated wings;
   - ``"centroid"``: intensity-weighted centroid of (I - background) over the window.

Measured precision on the renderer's paper-like spots (``pipeline.render.PAPER_LIKE``:
sigma 1.5 px, 4500 e, background 50 e, read noise 5 e, 2 e/DN, 8 bit; CRB 0.0355 px), 4000
spots at uniformly random subpixel positions, ``python -m pipeline.leds 4000`` (docs/leds.md
has other regimes):

    estimator            std/CRB (u, v)    bias (u, v) px
    windowed_centroid    1.02, 1.00        +0.0007, -0.0002
    gauss_fit            1.07, 1.06        +0.0009, -0.0004
    centroid             2.77, 2.76        -0.0004, -0.0012

so ``windowed_centroid`` is the default (best and ~2x cheaper than the fit; the fit
wins for sharp spots, sigma <= 1 px). ``detect_in_windows`` is the tracking path: it reads only
K small windows around predicted centres (background and noise from each window's border).
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, fields

import cv2
import numpy as np
from scipy.special import ndtr

__all__ = ["Spots", "detect_spots", "detect_in_windows", "detect_in_windows_batch", "estimate_background", "METHODS"]

METHODS = ("windowed_centroid", "gauss_fit", "centroid")
_NOISE_FLOOR_DN = 1.0 / math.sqrt(12.0)  # quantisation noise of a noiseless integer image
_H_MIN, _H_MAX = 3, 15  # half-size limits of the centring window, px
#: The windowed centroid stops when every step is below this, px: 0.3 % of the CRB of the
#: paper-like spots (0.035 px), so it adds nothing measurable to the centre error (1e-5 took
#: two more iterations for the same std/CRB).
_XWIN_TOL_PX = 1e-4


@dataclass
class Spots:
    """Detected spots of one frame; every field is an array with M rows (M may be 0).

    Attributes
    ----------
    uv_px : (M, 2) float64, spot centre (u, v), px (NaN where nothing was found).
    flux_dn : (M,) float64, integrated spot signal above background, DN.
    peak_dn : (M,) float64, brightest raw pixel value in the centring window, DN (with
        background; compare with the saturation level).
    size_px : (M,) float64, Gaussian sigma of the spot, px (fitted for ``gauss_fit``, from
        background-subtracted second moments otherwise).
    area_px : (M,) int64, pixels above the detection threshold.
    saturated : (M,) bool, some pixel of the window is at the saturation level.
    border : (M,) bool, the centring window is cut by the image edge (centre less reliable).
    snr : (M,) float64, (peak - background) / noise, the peak-pixel signal-to-noise ratio.
    background_dn : (M,) float64, background level used, DN.
    noise_dn : (M,) float64, background noise standard deviation, DN.
    valid : (M,) bool, a centre was found (False rows are NaN).
    """

    uv_px: np.ndarray
    flux_dn: np.ndarray
    peak_dn: np.ndarray
    size_px: np.ndarray
    area_px: np.ndarray
    saturated: np.ndarray
    border: np.ndarray
    snr: np.ndarray
    background_dn: np.ndarray
    noise_dn: np.ndarray
    valid: np.ndarray

    def __len__(self):
        return len(self.uv_px)

    @classmethod
    def invalid(cls, n):
        """n rows of 'nothing found' (NaN, False, 0)."""
        nan = np.full(n, np.nan)
        return cls(
            uv_px=np.full((n, 2), np.nan),
            flux_dn=nan.copy(),
            peak_dn=nan.copy(),
            size_px=nan.copy(),
            area_px=np.zeros(n, np.int64),
            saturated=np.zeros(n, bool),
            border=np.zeros(n, bool),
            snr=nan.copy(),
            background_dn=nan.copy(),
            noise_dn=nan.copy(),
            valid=np.zeros(n, bool),
        )

    def select(self, idx):
        """Rows ``idx`` (index array or boolean mask) as a new Spots."""
        return Spots(**{name: getattr(self, name)[idx] for name in _FIELDS})


# ---------------------------------------------------------------------------------------------
# input checks and background

_FIELDS = tuple(f.name for f in fields(Spots))


def _check_image(image):
    image = np.asarray(image)
    if image.ndim != 2:
        raise ValueError(f"image: expected a 2-D (H, W) array, got shape {image.shape}")
    if image.dtype not in (np.uint8, np.uint16):
        raise ValueError(f"image: expected dtype uint8 or uint16 (mono8/mono16), got {image.dtype}")
    return image


def _saturation_dn(image, saturation_dn):
    dmax = np.iinfo(image.dtype).max
    return dmax if saturation_dn is None else min(int(saturation_dn), dmax)


def _median_last(x, axis=-1, keepdims=True):
    """np.median over the last axis (same values: the mean of the two middle elements for an
    even count), by one np.partition without np.median's generic overhead."""
    n = x.shape[-1]
    k = n // 2
    if n % 2:
        return np.partition(x, k, axis=-1)[..., k : k + 1]
    p = np.partition(x, (k - 1, k), axis=-1)
    return (p[..., k - 1 : k] + p[..., k : k + 1]) / 2.0


def _clipped_mean_std(x, axis=-1):
    """Mean and std of x (float, NaN = missing) after clipping at median +- 4 x 1.4826 MAD."""
    med_f = np.nanmedian if np.isnan(x).any() else _median_last  # nanmedian is slow
    if med_f is _median_last and axis not in (-1, x.ndim - 1):
        med_f = np.median
    med = med_f(x, axis=axis, keepdims=True)
    mad = 1.4826 * med_f(np.abs(x - med), axis=axis, keepdims=True)
    lim = np.maximum(4.0 * mad, 1.0)  # >= 1 DN so integer data keep their neighbours
    keep = np.abs(x - med) <= lim
    n = np.maximum(np.sum(keep, axis=axis), 1)
    xk = np.where(keep, x, 0.0)
    mean = np.sum(xk, axis=axis) / n
    var = np.sum(np.where(keep, (x - np.expand_dims(mean, axis)) ** 2, 0.0), axis=axis)
    std = np.sqrt(var / np.maximum(n - 1, 1))
    return mean, np.maximum(std, _NOISE_FLOOR_DN)


def estimate_background(image, step=8):
    """Robust background level and noise (DN) from a ``step x step`` decimated frame.

    Returns
    -------
    (background_dn, noise_dn) : floats.
    """
    image = _check_image(image)
    sub = image[::step, ::step].astype(np.float64).ravel()
    if sub.size == 0:
        return 0.0, _NOISE_FLOOR_DN
    mean, std = _clipped_mean_std(sub)
    return float(mean), float(std)


# ---------------------------------------------------------------------------------------------
# window gathering and the three centre estimators (all vectorised over spots)


class _Frames:
    """Several frames of one size and dtype, with the frame of each window (``which``).

    Passed where one image is expected, it makes the window gathering read window m from
    ``images[which[m]]``, so that the windows of many frames are measured in one vectorised
    call (:func:`detect_in_windows_batch`). Only the window pixels of each frame are read.
    """

    def __init__(self, images, which):
        self.images = images
        self.which = np.asarray(which, np.int64)
        self.shape = images[0].shape
        self.dtype = images[0].dtype
        self.size = images[0].size

    def take(self, idx) -> "_Frames":
        return _Frames(self.images, self.which[idx])


def _read(image, rows, cols):
    """``image[rows, cols]`` (broadcast (M, n, 1) x (M, 1, n) index arrays); for a
    :class:`_Frames`, window m from frame ``which[m]``."""
    if not isinstance(image, _Frames):
        return image[rows, cols]
    win = np.empty((rows.shape[0], rows.shape[1], cols.shape[2]), image.dtype)
    for f in np.unique(image.which):
        m = np.flatnonzero(image.which == f)
        win[m] = image.images[f][rows[m], cols[m]]
    return win


def _gather(image, cu, cv, h):
    """(M, n, n) float windows centred on integer pixels (cu, cv), n = 2h+1.

    Returns (win, inside, x) with inside (M, n, n) bool (pixel within the image) and
    x (n,) the offsets -h..h. Only the window pixels are read. ``image`` may be a
    :class:`_Frames` (window m from frame ``which[m]``).
    """
    H, W = image.shape
    x = np.arange(-h, h + 1)
    uu = cu[:, None] + x[None, :]
    vv = cv[:, None] + x[None, :]
    n = 2 * h + 1
    if cu.min() >= h and cv.min() >= h and cu.max() < W - h and cv.max() < H - h:
        # every window inside the image (the usual case): no clipping; `inside` is a
        # read-only broadcast of True (callers test ``inside.all()`` cheaply via _ALL_INSIDE)
        win = _read(image, vv[:, :, None], uu[:, None, :])
        inside = _all_inside(len(cu), n)
    else:
        iu = (uu >= 0) & (uu < W)
        iv = (vv >= 0) & (vv < H)
        win = _read(
            image, np.minimum(np.maximum(vv, 0), H - 1)[:, :, None], np.minimum(np.maximum(uu, 0), W - 1)[:, None, :]
        )
        inside = iv[:, :, None] & iu[:, None, :]
    return win.astype(np.float64), inside, x.astype(np.float64)


_ALL_INSIDE: dict = {}


def _all_inside(m, n):
    """(m, n, n) True, shared and read-only (a window wholly inside the image)."""
    a = _ALL_INSIDE.get((m, n))
    if a is None:
        a = np.ones((m, n, n), bool)
        a.flags.writeable = False
        _ALL_INSIDE[(m, n)] = a
    return a


def _is_all_inside(inside):
    return _ALL_INSIDE.get(inside.shape) is inside


def _centroid(sig, w, x):
    """Weighted first moments of sig (M, n, n) with weights w; returns du, dv (M,)."""
    sw = sig * w
    tot = sw.sum(axis=(1, 2))
    with np.errstate(invalid="ignore", divide="ignore"):
        du = (sw.sum(axis=1) * x).sum(axis=1) / tot
        dv = (sw.sum(axis=2) * x).sum(axis=1) / tot
    return du, dv, tot


def _moment_sigma(sig, w, x, du, dv):
    """Second-moment Gaussian sigma (px) of the positive part of sig about (du, dv)."""
    p = np.maximum(sig, 0.0) * w
    tot = p.sum(axis=(1, 2))
    r2 = (x[None, None, :] - du[:, None, None]) ** 2 + (x[None, :, None] - dv[:, None, None]) ** 2
    with np.errstate(invalid="ignore", divide="ignore"):
        m2 = (p * r2).sum(axis=(1, 2)) / tot
    return np.sqrt(np.maximum(0.5 * m2 - 1.0 / 12.0, 0.09))  # minus the pixel box


def _windowed_centroid(sig, w, x, du, dv, s, n_iter=12, tol_px=_XWIN_TOL_PX):
    """Iterative Gaussian-weighted centroid (SExtractor XWIN): weight sigma = s (M,).

    The circular Gaussian weight is separable, ``g = gv (rows) x gu (columns)``, so each
    iteration works on (M, n) profiles: one product of the windows with the column weights
    and a few row-vector operations, instead of forming the (M, n, n) weight. Stops when
    every step is below ``tol_px``.
    """
    h = x[-1]
    M, n = sig.shape[0], x.size
    a = sig * w
    inv2s2 = (-0.5 / (s * s))[None, :, None]
    xx = np.broadcast_to(x, (2, M, n))
    c = np.empty((2, M))
    rhs = np.empty((M, n, 2))
    active = np.ones(M, bool)
    with np.errstate(invalid="ignore", divide="ignore"):
        for _ in range(n_iter):
            c[0], c[1] = du, dv
            xr = xx - c[:, :, None]  # (2, M, n): x - du, x - dv
            g = np.exp(xr * xr * inv2s2)  # gu, gv
            rhs[:, :, 0] = g[0]
            np.multiply(g[0], xr[0], out=rhs[:, :, 1])
            col = np.matmul(a, rhs)  # (M, n rows, 2)
            row = np.matmul(g[1][:, None, :], col)[:, 0, :]
            tot = row[:, 0]
            ddu = 2.0 * row[:, 1] / tot
            ddv = 2.0 * np.einsum("mi,mi,mi->m", g[1], xr[1], col[:, :, 0]) / tot
            ok = np.isfinite(ddu) & np.isfinite(ddv) & active
            du = np.minimum(np.maximum(np.where(ok, du + ddu, du), -h), h)
            dv = np.minimum(np.maximum(np.where(ok, dv + ddv, dv), -h), h)
            # a window whose step fell below tol_px is done and no longer moves, so each
            # window's result does not depend on which other windows share the call
            active &= ok & ((np.abs(ddu) >= tol_px) | (np.abs(ddv) >= tol_px))
            if not np.any(active):
                break
    return du, dv


_INV_SQRT_2PI = 1.0 / math.sqrt(2.0 * math.pi)


def _profile(x, c, s):
    """Pixel-integrated unit Gaussian (M, n) and its derivatives wrt centre c and sigma s."""
    a = (x[None, :] - 0.5 - c[:, None]) / s[:, None]
    b = (x[None, :] + 0.5 - c[:, None]) / s[:, None]
    pa = np.exp(-0.5 * a * a) * _INV_SQRT_2PI
    pb = np.exp(-0.5 * b * b) * _INV_SQRT_2PI
    e = ndtr(b) - ndtr(a)
    de_dc = -(pb - pa) / s[:, None]
    de_ds = -(b * pb - a * pa) / s[:, None]
    return e, de_dc, de_ds


def _gauss_fit(win, w, x, p0, n_iter=12):
    """Levenberg-Marquardt fit of A * Ex(u0, s) Ey(v0, s) + B to windows (M, n, n).

    p0 (M, 5) = (u0, v0, s, A, B) with u0, v0 relative to the window centre. Returns the
    fitted (M, 5) and a success mask.
    """
    M, n, _ = win.shape
    h = x[-1]
    p = p0.copy()
    lam = np.full(M, 1e-3)
    wf = w.reshape(M, -1)
    d = win.reshape(M, -1)

    def model_and_jac(p, jac=True):
        ex, dex, sx = _profile(x, p[:, 0], p[:, 2])
        ey, dey, sy = _profile(x, p[:, 1], p[:, 2])
        A = p[:, 3][:, None, None]
        m = A * ey[:, :, None] * ex[:, None, :] + p[:, 4][:, None, None]
        if not jac:
            return m.reshape(M, -1), None
        J = np.empty((M, n, n, 5))
        J[..., 0] = A * ey[:, :, None] * dex[:, None, :]
        J[..., 1] = A * dey[:, :, None] * ex[:, None, :]
        J[..., 2] = A * (sy[:, :, None] * ex[:, None, :] + ey[:, :, None] * sx[:, None, :])
        J[..., 3] = ey[:, :, None] * ex[:, None, :]
        J[..., 4] = 1.0
        return m.reshape(M, -1), J.reshape(M, -1, 5)

    m, J = model_and_jac(p)
    r = d - m
    cost = np.sum(wf * r * r, axis=1)
    eye = np.eye(5)
    active = np.isfinite(cost)
    for _ in range(n_iter):
        Jw = J * wf[:, :, None]
        JTJ = np.einsum("mpi,mpj->mij", Jw, J)
        g = np.einsum("mpi,mp->mi", Jw, r)
        diag = np.einsum("mii->mi", JTJ)
        Al = JTJ + (lam[:, None] * diag + 1e-9 * (diag.sum(axis=1, keepdims=True) + 1e-12))[:, :, None] * eye
        Al[~active] = eye
        g[~active] = 0.0
        try:
            step = np.linalg.solve(Al, g[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            step = np.einsum("mij,mj->mi", np.linalg.pinv(Al), g)
        q = p + step
        q[:, 0] = np.clip(q[:, 0], -h, h)
        q[:, 1] = np.clip(q[:, 1], -h, h)
        q[:, 2] = np.clip(q[:, 2], 0.3, 2.0 * h)
        m_new, _ = model_and_jac(q, jac=False)
        r_new = d - m_new
        cost_new = np.sum(wf * r_new * r_new, axis=1)
        better = active & np.isfinite(cost_new) & (cost_new <= cost)
        p = np.where(better[:, None], q, p)
        cost = np.where(better, cost_new, cost)
        lam = np.where(better, lam * 0.1, lam * 10.0)
        lam = np.clip(lam, 1e-7, 1e7)
        small = np.all(np.abs(step[:, :2]) < 1e-5, axis=1)
        active &= ~((better & small) | (lam >= 1e7))
        if not np.any(active):
            break
        m, J = model_and_jac(p)
        r = d - m
    ok = (
        np.all(np.isfinite(p), axis=1)
        & (np.abs(p[:, 0]) < h)
        & (np.abs(p[:, 1]) < h)
        & (p[:, 2] > 0.3)
        & (p[:, 2] < 2.0 * h)
        & (p[:, 3] > 0)
    )
    return p, ok


def _measure(image, cu, cv, h, bg, noise, sat_dn, method, threshold_sigma):
    """Centre, flux, size, peak, flags of spots seeded at integer (cu, cv), window half h.

    bg, noise (M,) DN. Returns a dict of (M,) arrays (uv_px (M, 2)).
    """
    win, inside, x = _gather(image, cu, cv, h)
    full = _is_all_inside(inside)
    sat = (win >= sat_dn) if full else (win >= sat_dn) & inside
    w_all = inside.astype(np.float64)
    sig = win - bg[:, None, None]
    peak = win.max(axis=(1, 2)) if full else np.where(inside, win, -np.inf).max(axis=(1, 2))
    above = sig > threshold_sigma * noise[:, None, None]
    area = np.sum(above if full else inside & above, axis=(1, 2))
    du, dv, tot = _centroid(sig, w_all, x)
    ok0 = np.isfinite(du) & np.isfinite(dv) & (tot > 0)
    du = np.where(ok0, np.minimum(np.maximum(du, -h), h), 0.0)
    dv = np.where(ok0, np.minimum(np.maximum(dv, -h), h), 0.0)
    s = _moment_sigma(sig, w_all, x, du, dv)
    s = np.where(np.isfinite(s), np.minimum(np.maximum(s, 0.5), h / 1.5), 1.0)
    flux = tot
    if method == "centroid":
        pass
    elif method == "windowed_centroid":
        du, dv = _windowed_centroid(sig, w_all, x, du, dv, s)
    elif method == "gauss_fit":
        # Start from the windowed centroid (robust); saturated / outside pixels weigh nothing.
        du1, dv1 = _windowed_centroid(sig, w_all, x, du, dv, s, n_iter=3)
        p0 = np.stack([du1, dv1, s, np.maximum(tot, noise), bg], axis=1)
        w_fit = (inside & ~sat).astype(np.float64)
        p, ok = _gauss_fit(win, w_fit, x, p0)
        du = np.where(ok, p[:, 0], du1)
        dv = np.where(ok, p[:, 1], dv1)
        s = np.where(ok, p[:, 2], s)
        flux = np.where(ok, p[:, 3], tot)
        bg = np.where(ok, p[:, 4], bg)
    else:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    valid = ok0 & np.isfinite(du) & np.isfinite(dv)
    uv = np.stack([cu + du, cv + dv], axis=1)
    uv[~valid] = np.nan
    return dict(
        uv_px=uv,
        flux_dn=flux,
        peak_dn=peak,
        size_px=s,
        area_px=area,
        saturated=sat.any(axis=(1, 2)),
        border=np.zeros(len(cu), bool) if full else ~inside.all(axis=(1, 2)),
        snr=(peak - bg) / noise,
        background_dn=bg,
        noise_dn=noise,
        valid=valid,
    )


def _half_size(area_px):
    """Centring-window half size from the thresholded area: threshold radius + 2 px."""
    r = np.sqrt(np.maximum(area_px, 1) / math.pi)
    return np.minimum(np.maximum(np.ceil(r).astype(np.int64) + 2, _H_MIN), _H_MAX)


# ---------------------------------------------------------------------------------------------
# public API


def _search_windows(image, cu, cv, hs, bg, noise, threshold_sigma, min_area_px, sat_dn, method, gathered=None):
    """Find the brightest spot in each (2 hs + 1)^2 window at integer (cu, cv) and centre it.

    bg, noise (M,) DN. Returns Spots with M rows (invalid where fewer than min_area_px
    pixels are above threshold).
    """
    M = len(cu)
    win, inside, _ = _gather(image, cu, cv, hs) if gathered is None else gathered
    full = _is_all_inside(inside)
    above = win > (bg + threshold_sigma * noise)[:, None, None]
    area = (above if full else inside & above).sum(axis=(1, 2))
    found = np.flatnonzero(area >= min_area_px)
    if len(found) == 0:
        return Spots.invalid(M)
    if len(found) == M:
        k = np.argmax((win if full else np.where(inside, win, -np.inf)).reshape(M, -1), axis=1)
    else:
        k = np.argmax(np.where(inside[found], win[found], -np.inf).reshape(len(found), -1), axis=1)
    n = 2 * hs + 1
    pu = cu[found] + k % n - hs
    pv = cv[found] + k // n - hs
    # one centring half size per frame (its largest spot's) keeps it one vectorised call per
    # frame; the windows of several frames (_Frames) are measured in one call per half size
    hmax = max(hs, _H_MIN)
    if not isinstance(image, _Frames):  # one frame: the same, without the per-frame grouping
        res = Spots(
            **_measure(
                image,
                pu,
                pv,
                int(min(_half_size(area[found]).max(), hmax)),
                bg[found],
                noise[found],
                sat_dn,
                method,
                threshold_sigma,
            )
        )
        res.area_px = area[found]
        return _scatter(res, found, M)
    sub = image.take(found)
    hf = np.minimum(_half_size(area[found]), hmax)
    per_frame = np.zeros(int(sub.which.max()) + 1, np.int64)
    np.maximum.at(per_frame, sub.which, hf)
    h_of = per_frame[sub.which]
    out = Spots.invalid(M)
    for h in np.unique(h_of):
        m = np.flatnonzero(h_of == h)
        res = Spots(
            **_measure(
                sub.take(m), pu[m], pv[m], int(h), bg[found[m]], noise[found[m]], sat_dn, method, threshold_sigma
            )
        )
        res.area_px = area[found[m]]
        for name in _FIELDS:
            getattr(out, name)[found[m]] = getattr(res, name)
    return out


def _scatter(res: Spots, idx, n: int) -> Spots:
    """``res`` (one row per index in ``idx``) as n rows, 'nothing found' in the others."""
    if len(idx) == n:
        return res
    out = Spots.invalid(n)
    for name in _FIELDS:
        getattr(out, name)[idx] = getattr(res, name)
    return out


_POOL = 4  # block size of the mean-pooled image that detect_spots segments


def detect_spots(
    image, *, max_spots=16, threshold_sigma=5.0, min_area_px=3, roi=None, method="windowed_centroid", saturation_dn=None
):
    """Find bright spots in a mono8/mono16 frame and measure their subpixel centres.

    Segmentation runs on a 4x4 mean-pooled copy (frames of at least 256x256 px; smaller ones
    at full resolution) thresholded at its own robust background + ``threshold_sigma`` noise,
    which is 16x cheaper than labelling the full frame and more sensitive to spots of a few
    px. Each component then opens a full-resolution search window in which the spot is
    found and centred exactly as in ``detect_in_windows`` (with the frame's global background).

    Parameters
    ----------
    image : (H, W) uint8 or uint16, DN.
    max_spots : int, keep at most this many spots (the largest thresholded areas).
    threshold_sigma : float, detection threshold above background, in background noise sigmas.
    min_area_px : int, fewest full-resolution pixels above threshold for a spot.
    roi : (u_min, v_min, width, height) px or None (whole frame). Only the ROI is searched;
        centring windows may reach outside it. Coordinates are always full-frame.
    method : "windowed_centroid" (default), "gauss_fit" or "centroid" (module docstring).
    saturation_dn : int or None. Saturation level, DN (e.g. 4095 for 12-bit data in uint16);
        None: the dtype maximum. A spot with any window pixel >= this level is ``saturated``.

    Returns
    -------
    Spots with M <= max_spots rows, sorted by decreasing area.

    Raises
    ------
    ValueError for a non-2-D image, a dtype other than uint8/uint16, a bad roi or method.
    """
    image = _check_image(image)
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    H, W = image.shape
    u_off = v_off = 0
    sub = image
    if roi is not None:
        u_off, v_off, rw, rh = (int(x) for x in roi)
        if rw <= 0 or rh <= 0 or u_off < 0 or v_off < 0 or u_off + rw > W or v_off + rh > H:
            raise ValueError(f"roi: expected (u_min, v_min, width, height) inside the {W}x{H} image, got {roi!r}")
        sub = image[v_off : v_off + rh, u_off : u_off + rw]
    if sub.size == 0:
        return Spots.invalid(0)
    bg, noise = estimate_background(sub)
    sat_dn = _saturation_dn(image, saturation_dn)

    f = _POOL if min(sub.shape) >= 256 else 1
    if f > 1:
        hp, wp = sub.shape[0] // f, sub.shape[1] // f
        seg = cv2.resize(sub[: hp * f, : wp * f], (wp, hp), interpolation=cv2.INTER_AREA)
        bg_p, noise_p = estimate_background(seg, step=2)
    else:
        seg, bg_p, noise_p = sub, bg, noise
    mask = (seg > bg_p + threshold_sigma * noise_p).view(np.uint8)
    n_lab, _, stats, centroids = cv2.connectedComponentsWithStats(mask, connectivity=8, ltype=cv2.CV_32S)
    area_p = stats[1:, cv2.CC_STAT_AREA].astype(np.int64)
    min_area_p = 1 if f > 1 else min_area_px
    keep = np.flatnonzero(area_p >= min_area_p)
    keep = keep[np.argsort(-area_p[keep], kind="stable")][: 4 * max_spots]
    if len(keep) == 0:
        return Spots.invalid(0)
    # pooled pixel j covers full pixels f j .. f j + f - 1 (centre f j + (f - 1)/2)
    cu = np.rint(centroids[1:][keep, 0] * f + (f - 1) / 2).astype(np.int64) + u_off
    cv = np.rint(centroids[1:][keep, 1] * f + (f - 1) / 2).astype(np.int64) + v_off
    extent = np.maximum(stats[1:][keep, cv2.CC_STAT_WIDTH], stats[1:][keep, cv2.CC_STAT_HEIGHT])
    hs = np.clip((extent * f + 1) // 2 + f + 1, _H_MIN + 1, _H_MAX + 1)
    out = Spots.invalid(len(keep))
    for hv in np.unique(hs):
        idx = np.flatnonzero(hs == hv)
        res = _search_windows(
            image,
            cu[idx],
            cv[idx],
            int(hv),
            np.full(len(idx), bg),
            np.full(len(idx), noise),
            threshold_sigma,
            min_area_px,
            sat_dn,
            method,
        )
        for name in _FIELDS:
            getattr(out, name)[idx] = getattr(res, name)
    out = out.select(np.flatnonzero(out.valid))
    out = out.select(np.argsort(-out.area_px, kind="stable"))
    # Two components of one spot find the same peak: keep the first (largest) of any pair
    # closer than 1.5 px.
    if len(out) > 1:
        d2 = ((out.uv_px[:, None, :] - out.uv_px[None, :, :]) ** 2).sum(-1)
        dup = np.any(np.triu(d2 < 1.5**2, k=1), axis=0)
        out = out.select(np.flatnonzero(~dup))
    return out.select(slice(0, max_spots))


def detect_in_windows(
    image,
    centres_uv_px,
    half_size_px,
    *,
    threshold_sigma=5.0,
    min_area_px=3,
    method="windowed_centroid",
    saturation_dn=None,
):
    """Find one spot in each of K small windows around predicted centres (tracking path).

    Only the pixels of the K windows (and of the centring windows around the found peaks)
    are read, so the cost does not depend on the frame size.

    Parameters
    ----------
    image : (H, W) uint8 or uint16, DN.
    centres_uv_px : (K, 2) predicted centres (u, v), px; NaN rows are skipped.
    half_size_px : int, search-window half size, px (window (2h+1)^2).
    threshold_sigma, min_area_px, method, saturation_dn : as in ``detect_spots``; background
        and noise come from each window's border pixels.

    Returns
    -------
    Spots with exactly K rows, row k for window k; ``valid`` False (and NaN) where no spot
    of at least ``min_area_px`` pixels above threshold is in the window.
    """
    image = _check_image(image)
    return _windows(image, centres_uv_px, half_size_px, threshold_sigma, min_area_px, method, saturation_dn)


def detect_in_windows_batch(
    images,
    centres_uv_px,
    half_size_px,
    *,
    threshold_sigma=5.0,
    min_area_px=3,
    method="windowed_centroid",
    saturation_dn=None,
):
    """:func:`detect_in_windows` on B frames at once, the same K windows in each.

    The same measurement as B calls (window by window the same arithmetic), in one vectorised
    pass: the per-call overhead of numpy, which dominates for a few small windows, is paid
    once for the batch. Only the window pixels of each frame are read.

    Parameters
    ----------
    images : sequence of B (H, W) uint8 or uint16 frames, one size and dtype.
    centres_uv_px : (K, 2) predicted centres, the same for every frame.

    Returns
    -------
    Spots with B * K rows, row ``b * K + k`` for window k of frame b.
    """
    images = [_check_image(im) for im in images]
    if not images:
        return Spots.invalid(0)
    if any(im.shape != images[0].shape or im.dtype != images[0].dtype for im in images):
        raise ValueError("images: expected frames of one shape and dtype")
    c = np.asarray(centres_uv_px, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"centres_uv_px: expected shape (K, 2), got {c.shape}")
    B, K = len(images), len(c)
    frames = _Frames(images, np.repeat(np.arange(B), K))
    return _windows(frames, np.tile(c, (B, 1)), half_size_px, threshold_sigma, min_area_px, method, saturation_dn)


def _windows(image, centres_uv_px, half_size_px, threshold_sigma, min_area_px, method, saturation_dn):
    """The body of :func:`detect_in_windows` (``image`` an array or :class:`_Frames`)."""
    if method not in METHODS:
        raise ValueError(f"method: expected one of {METHODS}, got {method!r}")
    c = np.asarray(centres_uv_px, dtype=np.float64)
    if c.ndim != 2 or c.shape[1] != 2:
        raise ValueError(f"centres_uv_px: expected shape (K, 2), got {c.shape}")
    hs = int(half_size_px)
    if hs < 2:
        raise ValueError(f"half_size_px: expected an integer >= 2, got {half_size_px!r}")
    K = len(c)
    H, W = image.shape
    with np.errstate(invalid="ignore"):
        fin = (c[:, 0] > -hs) & (c[:, 0] < W - 1 + hs) & (c[:, 1] > -hs) & (c[:, 1] < H - 1 + hs)  # False for NaN
    idx = np.flatnonzero(fin)
    if len(idx) == 0 or image.size == 0:
        return Spots.invalid(K)
    if isinstance(image, _Frames):
        image = image.take(idx)
    cu = np.rint(c[idx, 0]).astype(np.int64)
    cv = np.rint(c[idx, 1]).astype(np.int64)
    gathered = _gather(image, cu, cv, hs)
    win, inside, _ = gathered
    ring = _ring(2 * hs + 1)
    if _is_all_inside(inside):
        bg, noise = _clipped_mean_std(win[:, ring], axis=1)
    else:
        border_px = np.where(inside, win, np.nan)[:, ring]
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            bg, noise = _clipped_mean_std(border_px, axis=1)
        bg = np.where(np.isfinite(bg), bg, 0.0)
    sat_dn = _saturation_dn(image, saturation_dn)
    with np.errstate(invalid="ignore", divide="ignore"):
        res = _search_windows(image, cu, cv, hs, bg, noise, threshold_sigma, min_area_px, sat_dn, method, gathered)
    return _scatter(res, idx, K)


_RINGS: dict = {}


def _ring(n):
    """(n, n) bool, True on the border pixels of an n x n window."""
    r = _RINGS.get(n)
    if r is None:
        r = np.zeros((n, n), bool)
        r[[0, -1], :] = True
        r[:, [0, -1]] = True
        _RINGS[n] = r
    return r


# ---------------------------------------------------------------------------------------------
# precision study (a command, not a test): python -m pipeline.leds [n_spots]


def _precision_study(n_spots=2000, seed=1, render_kw=None, methods=METHODS, tile_px=32):
    """Monte Carlo of centre errors vs the CRB on rendered spots; returns a dict per method."""
    from pipeline import render

    kw = dict(render.PAPER_LIKE)
    kw.update(render_kw or {})
    rng = np.random.default_rng(seed)
    side = int(math.ceil(math.sqrt(n_spots)))
    grid = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n_spots]
    truth = (grid + 0.5) * tile_px + rng.uniform(-0.5, 0.5, (n_spots, 2))
    img = render.render_spots(truth, (side * tile_px, side * tile_px), rng=rng, **kw)
    crb = render.centroid_crb_px(
        kw["psf_sigma_px"], kw["flux_e"], kw["background_e"], kw["read_noise_e"], kw["gain_e_per_dn"]
    )
    out = {}
    for m in methods:
        sp = detect_spots(img, max_spots=2 * n_spots + 10, method=m)
        # match each truth to the nearest detection (a miss shows up as a huge error)
        d2 = ((sp.uv_px[None, :, :] - truth[:, None, :]) ** 2).sum(-1)
        err = sp.uv_px[np.argmin(d2, axis=1)] - truth
        out[m] = dict(
            crb_px=crb,
            std_px=np.std(err, axis=0),
            bias_px=np.mean(err, axis=0),
            ratio=np.std(err, axis=0) / crb,
            n=n_spots,
            n_found=len(sp),
        )
    return out


if __name__ == "__main__":  # pragma: no cover
    import sys
    import time

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 2000
    t0 = time.perf_counter()
    res = _precision_study(n)
    print(f"paper-like spots, n = {n}, CRB = {res['gauss_fit']['crb_px']:.4f} px ({time.perf_counter() - t0:.1f} s)")
    for m, r in res.items():
        print(
            f"{m:20s} std/CRB u,v = {r['ratio'][0]:.3f}, {r['ratio'][1]:.3f}   "
            f"bias u,v = {r['bias_px'][0]:+.4f}, {r['bias_px'][1]:+.4f} px"
        )
