"""Interpolation: accuracy, never extrapolating, gap handling, noise propagation vs Monte Carlo."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.interp import SegmentInterpolator, segment_bounds


def test_segments_split_at_gaps():
    t = np.array([0.0, 0.01, 0.02, 0.2, 0.21, 0.5])
    a, b = segment_bounds(t, 0.05)
    assert a.tolist() == [0, 3, 5] and b.tolist() == [3, 5, 6]


def test_cubic_accuracy_on_vibration_and_no_extrapolation():
    t = np.arange(0, 2, 0.01) + 600000.0  # 100 Hz, GPS seconds of week
    f = 5.0
    y = 0.01 * np.sin(2 * np.pi * f * t)[:, None] * np.array([1.0, 0.5, -0.2])
    R = Rotation.from_rotvec(0.001 * np.sin(2 * np.pi * f * t)[:, None] * np.array([1, 0, 0]))
    it = SegmentInterpolator(t, y, R, max_gap_s=0.05)
    tq = np.linspace(t[0] - 0.1, t[-1] + 0.1, 5000)
    v, q, inside = it(tq)
    assert np.all(inside == ((tq >= t[0]) & (tq <= t[-1])))
    assert np.all(np.isnan(v[~inside])) and np.all(np.isnan(q[~inside]))
    truth = 0.01 * np.sin(2 * np.pi * f * tq[inside])[:, None] * np.array([1.0, 0.5, -0.2])
    # cubic error bound ~ A (w dt)^4 / 384 = 1e-2 * 0.098 / 384 ~ 2.6e-6 m (plus end effects)
    assert np.max(np.abs(v[inside] - truth)) < 1e-5
    ang = 0.001 * np.sin(2 * np.pi * f * tq[inside])
    got = Rotation.from_quat(q[inside]).as_rotvec()[:, 0]
    err = np.abs(got - ang)
    interior = (tq[inside] > t[0] + 0.1) & (tq[inside] < t[-1] - 0.1)
    assert np.max(err[interior]) < 1e-7
    # RotationSpline's end conditions (zero angular acceleration) cost more in the last frames
    assert np.max(err) < 5e-6


def test_gap_is_not_bridged():
    t = np.concatenate([np.arange(0, 1, 0.01), np.arange(1.2, 2, 0.01)])
    it = SegmentInterpolator(t, np.ones((t.size, 1)), max_gap_s=0.05)
    _, _, inside = it(np.array([0.5, 1.1, 1.5]))
    assert inside.tolist() == [True, False, True]


def test_noise_propagation_matches_monte_carlo():
    rng = np.random.default_rng(7)
    t = np.arange(0, 1, 0.01)
    tq = np.array([0.305, 0.5, 0.5123, 0.7777])
    it = SegmentInterpolator(t, np.zeros((t.size, 1)), max_gap_s=0.05)
    cov = np.full((t.size, 1, 1), 1.0)
    pred = np.sqrt(it.propagate_cov(tq, cov)[:, 0, 0])
    sims = []
    for _ in range(4000):
        sims.append(SegmentInterpolator(t, rng.normal(size=(t.size, 1)), max_gap_s=0.05)(tq)[0][:, 0])
    emp = np.std(sims, axis=0)
    np.testing.assert_allclose(pred, emp, rtol=0.05)
    # at a sample the spline reproduces it: unit gain
    assert it.propagate_cov(np.array([0.5]), cov)[0, 0, 0] == pytest.approx(1.0, abs=1e-9)


def test_rejects_unsorted():
    with pytest.raises(ValueError, match="strictly increasing"):
        SegmentInterpolator(np.array([0.0, 0.2, 0.1]), np.zeros((3, 1)), max_gap_s=1)


def test_propagate_cov_sparse_blocks_equal_the_direct_sum():
    # The blocked sparse product equals sum_k w^2 cov[idx] formed directly, across a gap,
    # at segment ends and outside (NaN), for any block size.
    rng = np.random.default_rng(4)
    t = np.r_[np.arange(0, 2, 0.01), np.arange(2.3, 3, 0.01)]
    t = np.sort(t + rng.normal(0, 1e-4, t.size))
    it = SegmentInterpolator(t, np.zeros((t.size, 1)), max_gap_s=0.05)
    A = rng.normal(size=(t.size, 6, 6))
    cov = A @ A.transpose(0, 2, 1)
    tq = rng.uniform(-0.1, 3.1, 5000)
    idx, w = it.noise_weights(tq)
    ref = np.einsum("mk,mkij->mij", w**2, cov[idx])
    _, inside = it.locate(tq)
    ref[~inside] = np.nan
    for block in (7, 1000, 65536):
        np.testing.assert_allclose(it.propagate_cov(tq, cov, block=block), ref, rtol=1e-12, atol=1e-12)
    assert np.isnan(it.propagate_cov(tq, cov)[~inside]).all() and (~inside).any()
