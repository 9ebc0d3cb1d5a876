"""Paper section 4 study (pipeline.studies.paper): reduced run through the real image path.

Tolerances come from the CRB: the step covariance of a 21-frame run is known exactly (per-frame
Fisher information, neighbouring steps share a frame), so the distribution of the mean of k runs'
RMS (a generalised chi-square) is sampled and its 0.1 / 99.9 % quantiles are the band; the upper
edge gets 10 % for the detector (measured 1.00-1.02x the centroid CRB, docs/leds.md). Mean steps:
within 4 sd of the nominal (+ the step length's second-order bias), sd = sd(one run's
mean step) / sqrt(k).
"""

import math

import numpy as np
import pytest

from pipeline.studies import paper as P

REPEATS = 4


@pytest.fixture(scope="module")
def study():
    return P.run_study(repeats=REPEATS, flat_repeats=0, seed=7, jobs=1)


def test_truth_round_trip_and_straightness():
    geo = P.paper_geometry()
    for exp in P.experiments(geo):
        s = P.measure_steps(exp, exp.R_cam_tgt, exp.t_cam_tgt, np.ones(len(exp.t_cam_tgt), bool))
        np.testing.assert_allclose(s, exp.nominal_step, rtol=1e-9)
    # points on a line along x with known offsets: in-plane (y) and line-of-sight (z)
    x = np.linspace(0, 0.2, 21)
    off_y = np.where(np.arange(21) % 2, 1e-4, -1e-4)
    off_z = np.zeros(21)
    off_z[10] = 3e-4
    st = P.straightness(np.stack([x, off_y, off_z], 1))
    assert st["max_inplane"] == pytest.approx(1e-4, rel=0.05)
    assert st["max_3d"] == pytest.approx(math.hypot(1e-4, 3e-4), rel=0.05)


def test_flat_layout_tilts_nearly_unobservable():
    lc = P.layout_crb()
    for use_range in (True, False):
        tilt_3d = lc["3d"][use_range]["pose"][3:5]
        tilt_flat = lc["flat"][use_range]["pose"][3:5]
        assert np.all(tilt_flat > 10 * tilt_3d)


def test_steps_against_truth_crb_and_paper(study):
    for name in P.NAMES:
        e = study["experiments"][name]
        o, c, paper = e["3d"]["ours"], e["3d"]["crb"], P.PAPER[name]
        assert o["n_frames_invalid"] == 0 and o["n_frames_unassigned"] == 0
        # mean step: report units deg / mm, sd in arcsec / mm
        bias = (o["mean_step"] - paper["nominal"]) * (3600.0 if name in ("omega", "kappa") else 1.0)
        if name == "XZ":
            bias = o["mean_step"] - 10.0 * math.sqrt(2.0)
        bias -= c["bias"]  # the Euclidean step length's known second-order bias (~1 um)
        assert abs(bias) <= 4.0 * c["sd_mean_step"] / math.sqrt(REPEATS), (name, bias)
        lo, hi = c["mean_rms_q"][0], c["mean_rms_q"][-1]
        assert lo <= o["rms_mean"] <= 1.10 * hi, (name, o["rms_mean"], lo, hi)
        # the paper's conditions: at or below its figures (mean of the repeats and pooled)
        assert o["rms_mean"] <= paper["rms"] and o["rms_pooled"] <= paper["rms"], name
        # the CRB model itself: sqrt(2) x one-frame bound
        assert c["one_frame_sqrt2"] == pytest.approx(c["rms"], rel=0.01)
    st = study["experiments"]["XZ"]["3d"]["ours"]["straightness_mm"]
    cst = study["experiments"]["XZ"]["3d"]["crb"]["straightness_mm"]
    assert st["max_inplane"]["mean"] <= P.PAPER["straightness_mm"]
    assert st["max_inplane"]["max"] <= 1.5 * cst["max_inplane"]["q"][2]


def test_inversion_consistent(study):
    geo = P.paper_geometry()
    exp = P.experiments(geo)[0]
    s = study["experiments"]["omega"]["3d"]["crb"]["sigma_px_for_paper_rms"]
    assert P.crb_rms(geo, exp, s) * P.ARCSEC_PER_RAD == pytest.approx(67.7, rel=1e-4)
    assert s > study["config"]["sigma_px_crb"]  # the paper's figure is above our ideal spots'
