"""Tests of the LED frame simulator and the centre Cramér-Rao bound (pipeline.render)."""

import math

import numpy as np
import pytest

from pipeline.render import PAPER_LIKE, centroid_crb_px, render_spots, spot_mean_e


def test_crb_analytic_limit_large_flux_no_background():
    # Poisson only, no background/read/quantisation: CRB -> sigma / sqrt(N). Pixel
    # integration adds ~ 1/(24 sigma^2) relative (box of variance 1/12 px^2).
    N = 1e8
    for s, tol in ((3.0, 0.01), (1.5, 0.03)):
        crb = centroid_crb_px(s, N, 0.0, 0.0, 1.0, quantisation=False)
        assert crb == pytest.approx(s / math.sqrt(N), rel=tol)
        assert crb >= s / math.sqrt(N) * (1 - 1e-9)  # pixelation only loses information


def test_crb_grows_with_noise_and_nuisance_is_not_smaller():
    base = centroid_crb_px()
    assert 0.02 < base < 0.05  # paper-like: a few hundredths of a pixel
    assert centroid_crb_px(background_e=500.0) > base
    assert centroid_crb_px(read_noise_e=20.0) > base
    assert centroid_crb_px(flux_e=2 * PAPER_LIKE["flux_e"]) < base
    assert centroid_crb_px(nuisance=True) >= base * (1 - 1e-9)
    assert centroid_crb_px(phase_px=(0.0, 0.0)) > 0


def test_noise_free_spot_centroid_is_truth():
    uv = np.array([[20.37, 31.81], [50.5, 10.02]])
    img = spot_mean_e(uv, (64, 80), psf_sigma_px=1.5, flux_e=1000.0)
    for u0, v0 in uv:
        v, u = np.mgrid[0:64, 0:80]
        w = img * (np.hypot(u - u0, v - v0) < 12)
        assert w.sum() == pytest.approx(1000.0, rel=1e-6)
        assert (w * u).sum() / w.sum() == pytest.approx(u0, abs=1e-6)
        assert (w * v).sum() / w.sum() == pytest.approx(v0, abs=1e-6)


def test_background_level_noise_and_flux():
    rng = np.random.default_rng(11)
    g = PAPER_LIKE["gain_e_per_dn"]
    img = render_spots(np.array([[100.3, 80.6]]), (200, 300), rng=rng)
    assert img.dtype == np.uint8 and img.shape == (200, 300)
    bgpix = img[:, 150:].astype(float)
    bg_dn = PAPER_LIKE["background_e"] / g
    std_dn = math.sqrt(PAPER_LIKE["background_e"] + PAPER_LIKE["read_noise_e"] ** 2 + g * g / 12) / g
    n = bgpix.size
    assert bgpix.mean() == pytest.approx(bg_dn, abs=5 * std_dn / math.sqrt(n))
    assert bgpix.std() == pytest.approx(std_dn, rel=5 / math.sqrt(2 * n) + 0.005)
    win = img[80 - 12 : 80 + 13, 100 - 12 : 100 + 13].astype(float)
    flux_dn = win.sum() - bg_dn * win.size
    flux_sd = math.sqrt(PAPER_LIKE["flux_e"] / g**2 + win.size * std_dn**2)
    assert flux_dn == pytest.approx(PAPER_LIKE["flux_e"] / g, abs=5 * flux_sd)
    assert 150 < img.max() < 220  # paper-like: peak ~180 DN, below saturation


def test_reproducible_bit_depth_saturation_and_glints():
    uv = np.array([[30.2, 30.7]])
    a = render_spots(uv, (64, 64), rng=np.random.default_rng(3))
    b = render_spots(uv, (64, 64), rng=np.random.default_rng(3))
    assert np.array_equal(a, b)
    sat = render_spots(uv, (64, 64), flux_e=1e6, rng=np.random.default_rng(3))
    assert sat.max() == 255
    im16 = render_spots(uv, (64, 64), bit_depth=16, gain_e_per_dn=0.25, flux_e=2e4, rng=np.random.default_rng(3))
    assert im16.dtype == np.uint16 and 1000 < im16.max() < 65535
    fw = render_spots(
        uv, (64, 64), bit_depth=16, gain_e_per_dn=0.25, flux_e=1e6, full_well_e=8000.0, rng=np.random.default_rng(3)
    )
    assert fw.max() == 8000 / 0.25
    gl = render_spots(
        np.zeros((0, 2)),
        (64, 64),
        glints_uv_px=[[20.0, 40.0]],
        glint_flux_e=20000.0,
        glint_sigma_px=4.0,
        rng=np.random.default_rng(3),
    )
    assert np.unravel_index(np.argmax(gl), gl.shape) in {(40, 20), (39, 20), (41, 20), (40, 19), (40, 21)}
    # spots partly or wholly outside the frame and NaN (dropout) rows do not crash
    render_spots([[-3.0, 10.0], [np.nan, 5.0], [500.0, 500.0]], (32, 32), rng=np.random.default_rng(0))
    with pytest.raises(TypeError):
        render_spots(uv, (64, 64), rng=3)
    with pytest.raises(ValueError):
        render_spots(uv, (64, 64), bit_depth=12, rng=np.random.default_rng(0))


def test_overlapping_spots_add():
    uv = np.array([[30.0, 30.0], [31.0, 30.0]])
    img = render_spots(
        uv,
        (64, 64),
        flux_e=4000.0,
        read_noise_e=0.0,
        background_e=0.0,
        gain_e_per_dn=1.0,
        bit_depth=16,
        rng=np.random.default_rng(5),
    )
    assert img.sum() == pytest.approx(8000.0, abs=5 * math.sqrt(8000) + 20)
