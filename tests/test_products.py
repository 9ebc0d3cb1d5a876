"""Tests for pipeline.products: the per-pulse arithmetic against scipy's Rotation, and the
streamed blocks against one call."""

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.frames import R_ecef_ned, ecef2geodetic
from pipeline.io.product import root_attributes, write_baseline, write_baseline_blocks
from pipeline.io.sbet import Sbet
from pipeline.products import AntennaTrack, PosInterpolator, baseline_at, baseline_blocks
from pipeline.timebase import product_epoch

RADAR = {"look_angle": np.deg2rad(45.0), "slant_range": 8000.0}


def _track(rng, y, t0=100.0, n=400, rate=100.0, gap=None):
    t = t0 + np.arange(n) / rate
    if gap is not None:
        t = np.delete(t, np.arange(gap, gap + 20))
    p = np.array([1.0, y, 0.5]) + 0.003 * np.sin(2 * np.pi * 1.7 * t)[:, None] + 1e-4 * rng.standard_normal((t.size, 3))
    R = Rotation.from_rotvec(np.array([0.01, -0.02, 0.03]) + 1e-3 * np.sin(2 * np.pi * 2.3 * t)[:, None] * [1, 0.5, -1])
    A = rng.standard_normal((t.size, 6, 6)) * 1e-5
    cov = A @ A.transpose(0, 2, 1) + np.eye(6) * 1e-10
    z = np.zeros(t.size, bool)
    return AntennaTrack(t, p, R, cov, np.zeros(t.size, np.int64), np.zeros(0), z, z.copy(), z.copy())


def _pos(t0=99.0, n=1200, rate=200.0):
    t = t0 + np.arange(n) / rate
    return Sbet(t_gps_s=t, lat_rad=np.deg2rad(34.0) + 1e-6 * (t - t0), lon_rad=np.deg2rad(108.9) + 2e-6 * (t - t0),
                alt_m=3000.0 + 0.1 * np.sin(t), roll_rad=0.02 * np.sin(0.7 * t), pitch_rad=0.03 + 0.01 * np.cos(t),
                heading_rad=np.deg2rad(75.0) + 0.01 * t, **_sbet_extra(t))


def _sbet_extra(t):
    import dataclasses
    names = {f.name for f in dataclasses.fields(Sbet)} - {"t_gps_s", "lat_rad", "lon_rad", "alt_m", "roll_rad",
                                                          "pitch_rad", "heading_rad"}
    return {k: np.zeros(t.size) for k in names}


def test_baseline_at_equals_scipy_rotation_arithmetic():
    rng = np.random.default_rng(3)
    s1, s2 = _track(rng, -6.0), _track(rng, 6.0, gap=150)
    pos = PosInterpolator(_pos(), 0.05)
    t = np.linspace(99.5, 105.0, 3001)
    out = baseline_at(t, s1, s2, pos, RADAR, 0.05)
    v = out["/quality/valid"]
    assert 0.5 < v.mean() < 1.0  # the gap and the ends are invalid
    # the same quantities the slow way, with scipy Rotation objects
    p_eb, q_eb, _, _ = pos(t[v])
    R_eb = Rotation.from_quat(q_eb)
    lat, lon, _ = ecef2geodetic(p_eb)
    R_nb = R_ecef_ned(lat, lon).inv() * R_eb
    for k in (1, 2):
        pb = out[f"/antenna{k}/position_body"][v]
        Rb = Rotation.from_quat(out[f"/antenna{k}/attitude_body"][v])
        np.testing.assert_allclose(out[f"/antenna{k}/position_ecef"][v], p_eb + R_eb.apply(pb), atol=1e-8, rtol=0)
        got = Rotation.from_quat(out[f"/antenna{k}/attitude_ned"][v])
        assert np.max((got.inv() * (R_nb * Rb)).magnitude()) < 1e-12
    B = out["/baseline/vector_body"][v]
    np.testing.assert_allclose(out["/baseline/vector_ned"][v], R_nb.apply(B), atol=1e-12, rtol=0)
    h = R_nb.as_euler("ZYX")[:, 0]
    Bn = R_nb.apply(B)
    roll = np.arctan2(-Bn[:, 2], -np.sin(h) * Bn[:, 0] + np.cos(h) * Bn[:, 1])
    np.testing.assert_allclose(out["/baseline/roll_angle"][v], roll, atol=1e-12, rtol=0)
    assert np.all(np.isnan(out["/baseline/length"][~v]))


def test_blocks_equal_one_call_and_the_file(tmp_path):
    rng = np.random.default_rng(4)
    s1, s2 = _track(rng, -6.0), _track(rng, 6.0, gap=150)
    pos = PosInterpolator(_pos(), 0.05)
    t = np.linspace(99.5, 105.0, 5003)
    one = baseline_at(t, s1, s2, pos, RADAR, 0.05)
    blocks = list(baseline_blocks(t, s1, s2, pos, RADAR, 0.05, block=700))
    assert [a for a, _ in blocks] == list(range(0, t.size, 700))
    for name, arr in one.items():
        np.testing.assert_array_equal(np.concatenate([b[name] for _, b in blocks]), arr, err_msg=name)
    attrs = root_attributes("f", 2300, {})
    ep = product_epoch(t[0], 2300, 18)
    write_baseline(tmp_path / "one.h5", one, t, np.arange(t.size), 2300, attrs, ep)
    write_baseline_blocks(tmp_path / "blocks.h5", t.size,
                          ((a, t[a:a + 700], np.arange(t.size)[a:a + 700], b) for a, b in blocks), 2300, attrs, ep)
    assert (tmp_path / "one.h5").read_bytes() == (tmp_path / "blocks.h5").read_bytes()
    with h5py.File(tmp_path / "blocks.h5") as f:
        np.testing.assert_array_equal(f["/baseline/length"][()], one["/baseline/length"])


def test_missing_rows_leave_no_file(tmp_path):
    rng = np.random.default_rng(5)
    s1, s2 = _track(rng, -6.0), _track(rng, 6.0)
    pos = PosInterpolator(_pos(), 0.05)
    t = np.linspace(100.5, 102.0, 1000)
    blocks = list(baseline_blocks(t, s1, s2, pos, RADAR, 0.05, block=300))[:-1]  # the last one lost
    with pytest.raises(ValueError, match="900 pulse rows written, expected 1000"):
        write_baseline_blocks(tmp_path / "b.h5", t.size,
                              ((a, t[a:a + 300], np.arange(a, a + 300), b) for a, b in blocks), 2300,
                              root_attributes("f", 2300, {}), product_epoch(t[0], 2300, 18))
    assert list(tmp_path.iterdir()) == []
