"""Chain eqs (1)-(5) and uncertainty propagation against Monte Carlo and the paper's Table 2."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.camera import perturb
from pipeline.chain import baseline_body, chain_to_body, height_error, length_and_roll


def _setup():
    R_bc = Rotation.from_euler("xyz", [0.1, -0.4, 1.2])
    t_bc = np.array([0.5, -0.2, 0.3])
    R_ta = Rotation.from_euler("xyz", [0.02, 0.01, -0.03])
    t_ta = np.array([0.1, 0.6, -0.25])
    return R_bc, t_bc, R_ta, t_ta


def test_chain_matches_homogeneous_matrices():
    R_bc, t_bc, R_ta, t_ta = _setup()
    R_ct = Rotation.from_rotvec([[0.1, 0.2, -0.1], [0.0, 0.3, 0.1]])
    t_ct = np.array([[0.1, 0.2, 8.0], [-0.3, 0.1, 7.5]])

    def H(R, t):
        m = np.eye(4)
        m[:3, :3] = R.as_matrix()
        m[:3, 3] = t
        return m

    p, R, _ = chain_to_body(R_bc, t_bc, R_ct, t_ct, R_ta, t_ta)
    for i in range(2):
        Hb = H(R_bc, t_bc) @ H(R_ct[i], t_ct[i]) @ H(R_ta, t_ta)
        np.testing.assert_allclose(p[i], Hb[:3, 3], atol=1e-12)
        np.testing.assert_allclose(R[i].as_matrix(), Hb[:3, :3], atol=1e-12)


def test_identical_antennas_zero_baseline():
    p = np.array([[1.0, -7.0, 0.5]])
    assert np.all(baseline_body(p, p) == 0)


def test_covariance_propagation_monte_carlo():
    R_bc, t_bc, R_ta, t_ta = _setup()
    R0 = Rotation.from_rotvec([0.05, -0.1, 0.02])
    t0 = np.array([0.05, -0.1, 8.0])
    rng = np.random.default_rng(4)
    A = rng.normal(size=(6, 6)) * np.array([1e-4, 1e-4, 3e-4, 2e-4, 2e-4, 1e-4])
    C = A @ A.T
    n = 20000
    dx = rng.multivariate_normal(np.zeros(6), C, n)
    Rs, ts = perturb(R0, t0, dx)
    p, R, _ = chain_to_body(R_bc, t_bc, Rs, ts, R_ta, t_ta)
    p0, Rn, cov = chain_to_body(R_bc, t_bc, R0, t0, R_ta, t_ta, C[None])
    err = np.concatenate([p - p0, (R * Rn.inv()).as_rotvec()], -1)
    emp = np.cov(err.T)
    np.testing.assert_allclose(np.sqrt(np.diag(emp)), np.sqrt(np.diag(cov[0])), rtol=0.03)


def test_length_and_roll_values_and_sigma():
    # heading east: cross (right) direction is south; antenna 2 on the right wing, 1 cm higher
    B = np.array([[0.0, 0.0, 0.0]])
    B[0] = [-16.0, 0.0, -0.01]
    h = np.array([np.pi / 2])
    C = np.diag([1e-8, 1e-8, 4e-8])[None]
    L, roll, sL, sr = length_and_roll(B, C, h)
    assert L[0] == pytest.approx(np.hypot(16.0, 0.01))
    assert roll[0] == pytest.approx(np.arctan2(0.01, 16.0))
    assert sL[0] == pytest.approx(1e-4, rel=1e-3)
    assert sr[0] == pytest.approx(2e-4 / 16.0, rel=1e-3)


def test_height_error_reproduces_paper_table2():
    # Table 2: B = 16 m, theta = 45 deg, H = 5 km (r = H / cos theta), alpha = 0:
    # 4" of roll -> 0.1 m and 0.3 mm of length -> 0.1 m
    r = 5000 / np.cos(np.pi / 4)
    s1 = height_error(16.0, 0.0, 0.0, np.deg2rad(4 / 3600), np.pi / 4, r)
    s2 = height_error(16.0, 0.0, 0.3e-3, 0.0, np.pi / 4, r)
    assert s1 == pytest.approx(0.1, abs=0.005)
    assert s2 == pytest.approx(0.1, abs=0.07 * 0.1 + 0.005)
