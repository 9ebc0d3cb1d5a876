"""Truth-based tests of LED spot detection (pipeline.leds) on rendered frames.

Tolerances follow from the Cramér-Rao bound of the rendered spots (pipeline.render).
"""

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pipeline.leds import _FIELDS, METHODS, Spots, detect_in_windows, detect_in_windows_batch, detect_spots
from pipeline.render import PAPER_LIKE, centroid_crb_px, render_spots

CRB = centroid_crb_px()  # paper-like spots, px


def _monte_carlo(method, n=300, seed=7, **render_kw):
    """n independent 64x64 frames, one spot at a random subpixel position each."""
    rng = np.random.default_rng(seed)
    kw = dict(PAPER_LIKE)
    kw.update(render_kw)
    err = np.full((n, 2), np.nan)
    for i in range(n):
        truth = np.array([32.0, 32.0]) + rng.uniform(-0.5, 0.5, 2)
        img = render_spots(truth[None], (64, 64), rng=rng, **kw)
        sp = detect_spots(img, method=method)
        assert len(sp) == 1
        err[i] = sp.uv_px[0] - truth
    crb = centroid_crb_px(kw["psf_sigma_px"], kw["flux_e"], kw["background_e"], kw["read_noise_e"], kw["gain_e_per_dn"])
    return err, crb


def _check_precision(err, crb):
    n = len(err)
    std = err.std(axis=0)
    # std/CRB <= 1.5 (the requirement); |bias| below 4 standard errors + 0.002 px
    assert np.all(std / crb <= 1.5), std / crb
    assert np.all(np.abs(err.mean(axis=0)) <= 4 * std / math.sqrt(n) + 0.002), err.mean(0)


@pytest.mark.parametrize("method", ["windowed_centroid", "gauss_fit"])
def test_precision_within_1p5_crb_mono8(method):
    err, crb = _monte_carlo(method)
    _check_precision(err, crb)


def test_precision_mono16():
    err, crb = _monte_carlo("windowed_centroid", n=250, seed=8, bit_depth=16, gain_e_per_dn=0.25, flux_e=2e4)
    _check_precision(err, crb)


def test_plain_centroid_is_worse_but_unbiased():
    err, crb = _monte_carlo("centroid", n=200, seed=9)
    std = err.std(axis=0)
    assert np.all(std / crb > 1.5)  # why it is not the default
    assert np.all(np.abs(err.mean(axis=0)) <= 4 * std / math.sqrt(len(err)) + 0.002)


def _full_frame(seed=21):
    rng = np.random.default_rng(seed)
    leds = np.array([[400.0, 600.0], [800.0, 600.0], [1200.0, 600.0]])
    leds += rng.uniform(-0.5, 0.5, leds.shape)
    glints = np.array(
        [[150.0, 150.0], [1450.0, 200.0], [300.0, 1000.0], [1000.0, 950.0], [700.0, 300.0]]
    ) + rng.uniform(-0.5, 0.5, (5, 2))
    g_sigma, g_flux = 3.5, 20000.0
    img = render_spots(leds, (1200, 1600), rng=rng, glints_uv_px=glints, glint_flux_e=g_flux, glint_sigma_px=g_sigma)
    crb_glint = centroid_crb_px(
        g_sigma, g_flux, PAPER_LIKE["background_e"], PAPER_LIKE["read_noise_e"], PAPER_LIKE["gain_e_per_dn"]
    )
    return img, leds, glints, crb_glint


@pytest.mark.parametrize("method", METHODS)
def test_full_frame_three_leds_five_glints(method):
    img, leds, glints, crb_glint = _full_frame()
    sp = detect_spots(img, method=method)
    truth = np.concatenate([leds, glints])
    assert len(sp) == 8
    d = np.linalg.norm(sp.uv_px[:, None, :] - truth[None], axis=2)
    j = np.argmin(d, axis=0)
    assert len(set(j)) == 8  # one detection per spot
    err = np.abs(sp.uv_px[j] - truth)
    k = 3.0 if method == "centroid" else 1.5  # the centroid's measured std is ~2.5-3 CRB
    tol = 5 * k * np.r_[np.full(3, CRB), np.full(5, crb_glint)]  # 5 sigma per coordinate
    assert np.all(err <= tol[:, None]), err / tol[:, None]
    assert not sp.saturated.any() and not sp.border.any() and sp.valid.all()
    # glints are bigger than LEDs
    assert np.all(sp.size_px[j[3:]] > sp.size_px[j[:3]].max())


def test_window_detection_equals_full_detection():
    img, leds, glints, _ = _full_frame(seed=22)
    full = detect_spots(img)
    rng = np.random.default_rng(1)
    pred = leds + rng.uniform(-2, 2, leds.shape)  # a tracker's prediction, 2 px off
    win = detect_in_windows(img, pred, 8)
    assert win.valid.all()
    j = np.argmin(np.linalg.norm(full.uv_px[:, None] - leds[None], axis=2), axis=0)
    # same pixels, same estimator: only the background estimate (frame vs window border)
    # differs, which moves the centre by far less than the noise
    assert np.all(np.abs(win.uv_px - full.uv_px[j]) <= 0.5 * CRB)
    assert np.all(np.abs(win.uv_px - leds) <= 5 * 1.5 * CRB)


def test_windows_missing_and_nan_rows():
    img, leds, _, _ = _full_frame(seed=23)
    pred = np.array([leds[0], [np.nan, np.nan], [50.0, 1150.0], [-100.0, 5.0], leds[2]])
    sp = detect_in_windows(img, pred, 6)
    assert len(sp) == 5
    assert sp.valid.tolist() == [True, False, False, False, True]
    assert np.isnan(sp.uv_px[1:4]).all()
    assert np.all(np.abs(sp.uv_px[[0, 4]] - leds[[0, 2]]) <= 5 * 1.5 * CRB)


@pytest.mark.parametrize("method", METHODS)
def test_batch_of_frames_equals_one_call_per_frame(method):
    """detect_in_windows_batch is B calls of detect_in_windows in one pass, bit for bit:
    windows near the border and off the image, a NaN row, a lost spot, spots of different
    sizes in different frames (different centring windows)."""
    frames, preds = [], None
    for k in range(6):
        img, leds, _, _ = _full_frame(seed=40 + k)
        if k == 3:
            img[int(leds[1, 1]) - 8 : int(leds[1, 1]) + 9, int(leds[1, 0]) - 8 : int(leds[1, 0]) + 9] = 40
        if k == 5:  # larger spots: a larger centring window in this frame only
            img = render_spots(leds, (1200, 1600), rng=np.random.default_rng(9), **{**PAPER_LIKE, "psf_sigma_px": 2.6})
        frames.append(img)
        preds = leds if preds is None else preds
    pred = np.vstack([preds, [[3.0, 4.0]], [[np.nan, 2.0]], [[-100.0, 5.0]]])
    one = [detect_in_windows(im, pred, 10, method=method) for im in frames]
    batch = detect_in_windows_batch(frames, pred, 10, method=method)
    K = len(pred)
    assert len(batch) == len(frames) * K
    for b, sp in enumerate(one):
        for name in _FIELDS:
            np.testing.assert_array_equal(
                getattr(batch, name)[b * K : (b + 1) * K], getattr(sp, name), err_msg=f"frame {b} field {name}"
            )
    assert not batch.valid[3 * K + 1]  # the erased spot
    assert batch.size_px[5 * K] > 1.4 * batch.size_px[0]
    assert len(detect_in_windows_batch([], pred, 10)) == 0
    with pytest.raises(ValueError, match="one shape"):
        detect_in_windows_batch([frames[0], frames[0][:-1]], pred, 10)


def test_saturated_spot_flagged_and_still_centred():
    rng = np.random.default_rng(4)
    uv = np.array([[40.3, 30.6], [90.8, 60.2]])
    img = render_spots(uv, (100, 128), flux_e=np.array([40000.0, 4500.0]), rng=rng)
    assert img.max() == 255
    for method in METHODS:
        sp = detect_spots(img, method=method)
        assert len(sp) == 2
        i_sat = np.argmin(np.linalg.norm(sp.uv_px - uv[0], axis=1))
        assert sp.saturated[i_sat] and not sp.saturated[1 - i_sat]
        # flat top: no CRB applies; the wings still fix the centre to a few hundredths
        assert np.all(np.abs(sp.uv_px[i_sat] - uv[0]) < 0.1)
    # 12-bit data in uint16: saturation level given explicitly
    img16 = render_spots(uv[:1], (100, 128), bit_depth=16, gain_e_per_dn=1.0, flux_e=1e5, rng=rng)
    img16 = np.minimum(img16, 4095).astype(np.uint16)
    assert detect_spots(img16, saturation_dn=4095).saturated.all()
    assert not detect_spots(img16).saturated.any()


def test_border_dropout_roi_and_degenerate_images():
    rng = np.random.default_rng(5)
    uv = np.array([[1.2, 30.4], [60.0, 40.0]])
    img = render_spots(uv, (80, 100), rng=rng)
    sp = detect_spots(img)
    assert len(sp) == 2
    i = np.argmin(sp.uv_px[:, 0])
    assert sp.border[i] and not sp.border[1 - i]
    # dropout: the caller renders one LED fewer, one spot fewer is found
    assert len(detect_spots(render_spots(uv[1:], (80, 100), rng=rng))) == 1
    # roi: only the ROI is searched, coordinates stay full-frame
    r = detect_spots(img, roi=(40, 20, 50, 50))
    assert len(r) == 1 and np.all(np.abs(r.uv_px[0] - uv[1]) < 0.3)
    for dtype in (np.uint8, np.uint16):
        m = np.iinfo(dtype).max
        for a in (np.zeros((50, 60), dtype), np.full((50, 60), m, dtype)):
            assert len(detect_spots(a)) == 0
            assert not detect_in_windows(a, [[10.0, 10.0]], 5).valid.any()
    with pytest.raises(ValueError):
        detect_spots(np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError):
        detect_spots(np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError):
        detect_spots(img, roi=(90, 0, 50, 10))
    with pytest.raises(ValueError):
        detect_in_windows(img, np.zeros((3,)), 5)


def test_no_false_detections_in_pure_noise():
    img = render_spots(np.zeros((0, 2)), (1200, 1600), rng=np.random.default_rng(6))
    assert len(detect_spots(img)) == 0


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    st.sampled_from([np.uint8, np.uint16]).flatmap(
        lambda dt: arrays(dt, st.tuples(st.integers(1, 40), st.integers(1, 40)))
    ),
    st.sampled_from(METHODS),
    st.lists(st.tuples(st.floats(-20, 60) | st.just(float("nan")), st.floats(-20, 60)), min_size=1, max_size=4),
    st.integers(2, 9),
)
def test_never_crashes_on_random_images(img, method, centres, half):
    sp = detect_spots(img, method=method)
    assert isinstance(sp, Spots) and len(sp) <= 16
    assert sp.uv_px.shape == (len(sp), 2)
    assert np.all(np.isfinite(sp.uv_px))
    w = detect_in_windows(img, np.array(centres, float), half, method=method)
    assert len(w) == len(centres)
    assert np.all(np.isfinite(w.uv_px[w.valid]))
