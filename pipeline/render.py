"""Image simulator for LED frames: the truth for tests and studies.

Spot model (ICD §2: the image of an LED is a small bright spot whose intensity centre is the
projection of the LED centre): a circular 2-D Gaussian PSF of standard deviation
``psf_sigma_px``, integrated exactly over each pixel (separable erf differences), so the
intensity centroid of the noise-free spot is exactly the true ``uv_px``. Pixel (u, v) covers
``[u - 0.5, u + 0.5] x [v - 0.5, v + 0.5]``; the centre of the top-left pixel is (0, 0).

Noise model, in electrons: every pixel gets ``background_e`` (sky + dark, Poisson) plus read
noise ``read_noise_e`` (Gaussian). Far from the spots the Poisson background is drawn as a
Gaussian of the same mean and variance (counts of ~50 e make that exact enough, and it is fast
for a full 1600x1200 frame); inside each spot's window (+-6 sigma) the pixels are drawn exactly
as Poisson(signal + background) + read noise. Electrons are clipped at the full well, converted
to DN with ``gain_e_per_dn`` (rounded: quantisation noise gain^2/12 e^2) and clipped to
``[0, 2^bit_depth - 1]`` (ADC saturation).

Paper-like defaults (SVS-VISTEK camera, 8-bit, LEDs at ~8 m): psf_sigma_px = 1.5,
flux_e = 4500 e per spot, background_e = 50, read_noise_e = 5, gain_e_per_dn = 2. The
centre pixel of a spot then peaks at ~178 DN (well below the 255 DN saturation) over a
25 DN background with 4.3 DN noise, and the Cramér-Rao bound of one centre coordinate is
~0.036 px (``centroid_crb_px``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.special import erf

__all__ = [
    "PAPER_LIKE",
    "render_spots",
    "spot_profile_1d",
    "spot_mean_e",
    "centroid_crb_px",
]

# The one place where the paper-like defaults live (render_spots and centroid_crb_px use them).
PAPER_LIKE = dict(
    psf_sigma_px=1.5,
    flux_e=4500.0,
    background_e=50.0,
    read_noise_e=5.0,
    gain_e_per_dn=2.0,
    bit_depth=8,
)

_SQRT2 = math.sqrt(2.0)
_WINDOW_SIGMAS = 6.0


def spot_profile_1d(pix_px, centre_px, sigma_px):
    """Fraction of a unit 1-D Gaussian falling in each pixel (exact pixel integration).

    Parameters
    ----------
    pix_px : array (..., n), pixel centre coordinates, px.
    centre_px : array broadcastable to (..., 1), Gaussian centre, px.
    sigma_px : array broadcastable to (..., 1), Gaussian standard deviation, px.

    Returns
    -------
    array (..., n): ``Phi((x + 0.5 - c)/s) - Phi((x - 0.5 - c)/s)``.
    """
    s = np.asarray(sigma_px, dtype=float) * _SQRT2
    d = np.asarray(pix_px, dtype=float) - centre_px
    return 0.5 * (erf((d + 0.5) / s) - erf((d - 0.5) / s))


def _spot_window(u0, v0, sigma, shape):
    """Integer pixel ranges [u_lo, u_hi), [v_lo, v_hi) of the +-6 sigma window, clipped."""
    h = int(math.ceil(_WINDOW_SIGMAS * sigma)) + 1
    H, W = shape
    u_lo = max(int(math.floor(u0)) - h, 0)
    u_hi = min(int(math.floor(u0)) + h + 2, W)
    v_lo = max(int(math.floor(v0)) - h, 0)
    v_hi = min(int(math.floor(v0)) + h + 2, H)
    return u_lo, u_hi, v_lo, v_hi


def spot_mean_e(uv_px, shape, *, psf_sigma_px=PAPER_LIKE["psf_sigma_px"], flux_e=PAPER_LIKE["flux_e"]):
    """Noise-free signal image (electrons, float64, no background) of Gaussian spots.

    Parameters
    ----------
    uv_px : (K, 2) spot centres (u, v), px.
    shape : (H, W) image shape.
    psf_sigma_px : scalar or (K,), PSF standard deviation, px.
    flux_e : scalar or (K,), total electrons per spot (before clipping at the image edge).
    """
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    K = len(uv)
    sig = np.broadcast_to(np.asarray(psf_sigma_px, dtype=float), (K,))
    flux = np.broadcast_to(np.asarray(flux_e, dtype=float), (K,))
    img = np.zeros(shape, dtype=float)
    for k in range(K):  # loop over spots (a handful), never over pixels
        u0, v0 = uv[k]
        if not (np.isfinite(u0) and np.isfinite(v0)):
            continue
        u_lo, u_hi, v_lo, v_hi = _spot_window(u0, v0, sig[k], shape)
        if u_hi <= u_lo or v_hi <= v_lo:
            continue
        ex = spot_profile_1d(np.arange(u_lo, u_hi), u0, sig[k])
        ey = spot_profile_1d(np.arange(v_lo, v_hi), v0, sig[k])
        img[v_lo:v_hi, u_lo:u_hi] += flux[k] * np.outer(ey, ex)
    return img


def render_spots(
    uv_px,
    shape=(1200, 1600),
    *,
    psf_sigma_px=PAPER_LIKE["psf_sigma_px"],
    flux_e=PAPER_LIKE["flux_e"],
    background_e=PAPER_LIKE["background_e"],
    read_noise_e=PAPER_LIKE["read_noise_e"],
    gain_e_per_dn=PAPER_LIKE["gain_e_per_dn"],
    bit_depth=PAPER_LIKE["bit_depth"],
    full_well_e=None,
    rng=None,
    glints_uv_px=None,
    glint_flux_e=None,
    glint_sigma_px=None,
):
    """Render a noisy LED frame.

    Parameters
    ----------
    uv_px : (K, 2) LED spot centres (u, v) = (column, row), px. A dropout is an LED the caller
        leaves out. K may be 0.
    shape : (H, W) image shape, px.
    psf_sigma_px : scalar or (K,), PSF standard deviation, px.
    flux_e : scalar or (K,), total electrons per spot.
    background_e : scalar, mean background per pixel, electrons (Poisson).
    read_noise_e : scalar, read noise standard deviation, electrons.
    gain_e_per_dn : scalar, electrons per DN.
    bit_depth : 8 (uint8 output) or 16 (uint16 output); saturation at 2**bit_depth - 1 DN.
    full_well_e : scalar or None, electrons at which a pixel clips before the ADC
        (None: no full-well clipping, only the ADC clips).
    rng : numpy.random.Generator (required, so every render is reproducible).
    glints_uv_px : (G, 2) or None, extra bright spots (reflections, sun glints), px.
    glint_flux_e : scalar or (G,), electrons per glint (default 5x the LED flux).
    glint_sigma_px : scalar or (G,), glint PSF sigma, px (default 2.5x the LED sigma).

    Returns
    -------
    (H, W) uint8 or uint16 image, DN.
    """
    if not isinstance(rng, np.random.Generator):
        raise TypeError(f"rng: expected numpy.random.Generator, got {type(rng).__name__}")
    if bit_depth not in (8, 16):
        raise ValueError(f"bit_depth: expected 8 or 16, got {bit_depth!r}")
    H, W = (int(shape[0]), int(shape[1]))
    uv = np.asarray(uv_px, dtype=float).reshape(-1, 2)
    K = len(uv)
    sig = np.broadcast_to(np.asarray(psf_sigma_px, dtype=float), (K,))
    flux = np.broadcast_to(np.asarray(flux_e, dtype=float), (K,))
    if glints_uv_px is not None:
        g_uv = np.asarray(glints_uv_px, dtype=float).reshape(-1, 2)
        G = len(g_uv)
        mean_flux = float(np.mean(flux)) if K else PAPER_LIKE["flux_e"]
        mean_sig = float(np.mean(sig)) if K else PAPER_LIKE["psf_sigma_px"]
        g_flux = np.broadcast_to(
            np.asarray(5.0 * mean_flux if glint_flux_e is None else glint_flux_e, dtype=float), (G,)
        )
        g_sig = np.broadcast_to(
            np.asarray(2.5 * mean_sig if glint_sigma_px is None else glint_sigma_px, dtype=float), (G,)
        )
        uv = np.concatenate([uv, g_uv])
        sig = np.concatenate([sig, g_sig])
        flux = np.concatenate([flux, g_flux])

    dtype = np.uint8 if bit_depth == 8 else np.uint16
    max_dn = 2**bit_depth - 1

    # Background everywhere: Gaussian with the Poisson + read variance, quantised by rounding
    # and saturated by cv2.randn itself (~5 ms for 1600x1200; numpy's normal is ~4x slower).
    # OpenCV's generator is seeded from `rng`, so the frame is reproducible from `rng`.
    img = np.empty((H, W), dtype=dtype)
    bg_std_e = math.sqrt(background_e + read_noise_e**2)
    bg_e = background_e if full_well_e is None else min(background_e, full_well_e)
    cv2.setRNGSeed(int(rng.integers(1, 2**31 - 1)))
    cv2.randn(img, bg_e / gain_e_per_dn, bg_std_e / gain_e_per_dn)

    # Spot windows: exact Poisson(signal + background) + read noise, each pixel drawn once.
    windows = []  # [k, u_lo, u_hi, v_lo, v_hi]; loops run over spots, never over pixels
    for k in range(len(uv)):
        u0, v0 = uv[k]
        if not (np.isfinite(u0) and np.isfinite(v0)):
            continue
        u_lo, u_hi, v_lo, v_hi = _spot_window(u0, v0, sig[k], (H, W))
        if u_hi > u_lo and v_hi > v_lo:
            windows.append((k, u_lo, u_hi, v_lo, v_hi))
    for cluster in _overlap_clusters(windows):
        u_min = min(w[1] for w in cluster)
        u_max = max(w[2] for w in cluster)
        v_min = min(w[3] for w in cluster)
        v_max = max(w[4] for w in cluster)
        signal = np.zeros((v_max - v_min, u_max - u_min), dtype=np.float64)
        mask = np.zeros(signal.shape, dtype=bool)
        for k, u_lo, u_hi, v_lo, v_hi in cluster:
            ex = spot_profile_1d(np.arange(u_lo, u_hi), uv[k, 0], sig[k])
            ey = spot_profile_1d(np.arange(v_lo, v_hi), uv[k, 1], sig[k])
            sl = (slice(v_lo - v_min, v_hi - v_min), slice(u_lo - u_min, u_hi - u_min))
            signal[sl] += flux[k] * np.outer(ey, ex)
            mask[sl] = True
        lam = signal[mask] + background_e
        e = rng.poisson(lam) + read_noise_e * rng.standard_normal(lam.shape)
        if full_well_e is not None:
            e = np.minimum(e, full_well_e)
        dn = np.clip(np.rint(e / gain_e_per_dn), 0, max_dn).astype(dtype)
        img[v_min:v_max, u_min:u_max][mask] = dn
    return img


def _overlap_clusters(windows):
    """Group windows (k, u_lo, u_hi, v_lo, v_hi) whose boxes overlap (transitively)."""
    n = len(windows)
    parent = list(range(n))

    def find(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            a, b = windows[i], windows[j]
            if a[1] < b[2] and b[1] < a[2] and a[3] < b[4] and b[3] < a[4]:
                parent[find(i)] = find(j)
    groups = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(windows[i])
    return list(groups.values())


def centroid_crb_px(
    psf_sigma_px=PAPER_LIKE["psf_sigma_px"],
    flux_e=PAPER_LIKE["flux_e"],
    background_e=PAPER_LIKE["background_e"],
    read_noise_e=PAPER_LIKE["read_noise_e"],
    gain_e_per_dn=PAPER_LIKE["gain_e_per_dn"],
    *,
    quantisation=True,
    phase_px=None,
    nuisance=False,
    n_phase=8,
):
    """Cramér-Rao lower bound (one sigma, px) of one centre coordinate of a spot.

    Pixel-integrated Gaussian spot (the ``render_spots`` model) with mean
    ``mu_i = flux * Ex_i * Ey_i`` electrons; per-pixel variance
    ``var_i = mu_i + background + read^2 + q`` with ``q = gain^2/12`` (quantisation, in e^2,
    when ``quantisation``). Fisher information, Gaussian approximation of the Poisson + read
    likelihood (the variance's own dependence on the centre is neglected):

        F_uu = sum_i (d mu_i / d u0)^2 / var_i,        CRB = F_uu^-1/2.

    Parameters
    ----------
    psf_sigma_px, flux_e, background_e, read_noise_e, gain_e_per_dn : scalars (see
        ``render_spots``).
    quantisation : bool, add gain^2/12 to the variance.
    phase_px : (du, dv) or None. Subpixel position of the centre relative to a pixel centre,
        px. None: the RMS of the bound over an ``n_phase x n_phase`` grid of phases in
        [-0.5, 0.5)^2, which is what a Monte Carlo with uniform random subpixel positions sees.
    nuisance : bool. False: the centre is the only unknown (the brief's definition).
        True: joint bound with (u0, v0, flux, background) all unknown (slightly larger).

    Returns
    -------
    float, px (for the u coordinate; v is the same by symmetry).
    """
    s = float(psf_sigma_px)
    h = int(math.ceil(_WINDOW_SIGMAS * s)) + 2
    pix = np.arange(-h, h + 1, dtype=float)
    if phase_px is None:
        ph = (np.arange(n_phase) + 0.5) / n_phase - 0.5
        phases = np.stack(np.meshgrid(ph, ph, indexing="ij"), -1).reshape(-1, 2)
    else:
        phases = np.asarray(phase_px, dtype=float).reshape(1, 2)
    q = gain_e_per_dn**2 / 12.0 if quantisation else 0.0
    var0 = background_e + read_noise_e**2 + q
    crb2 = []
    for du, dv in phases:
        ex = spot_profile_1d(pix, du, s)
        ey = spot_profile_1d(pix, dv, s)
        a_u = (pix - 0.5 - du) / s
        b_u = (pix + 0.5 - du) / s
        a_v = (pix - 0.5 - dv) / s
        b_v = (pix + 0.5 - dv) / s
        phi = lambda x: np.exp(-0.5 * x * x) / math.sqrt(2 * math.pi)  # noqa: E731
        dex = -(phi(b_u) - phi(a_u)) / s  # d Ex / d u0
        dey = -(phi(b_v) - phi(a_v)) / s
        mu = flux_e * np.outer(ey, ex)
        var = mu + var0
        var = np.maximum(var, 1e-12 * max(flux_e, 1.0))
        if not nuisance:
            d_u = flux_e * np.outer(ey, dex)
            crb2.append(1.0 / np.sum(d_u**2 / var))
        else:
            J = np.stack(
                [flux_e * np.outer(ey, dex), flux_e * np.outer(dey, ex), np.outer(ey, ex), np.ones_like(mu)], -1
            ).reshape(-1, 4)
            F = J.T @ (J / var.reshape(-1, 1))
            crb2.append(np.linalg.inv(F)[0, 0])
    return float(math.sqrt(np.mean(crb2)))
