"""Pose solver: synthetic truth, tolerances from the CRB / the noise, statuses, P3P root choice."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.camera import Laser, laser_range, project_leds
from pipeline.crb import crb_covariance
from pipeline.resection import PoseStatus, _model_soa, p3p_roots, solve_poses
from pipeline.studies.montecarlo import default_geometry, pose_error, simulate

GEO = default_geometry()


def _truth(n, seed, jitter=0.02):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(0, jitter, (n, 3))) * GEO.R_cam_tgt
    t = GEO.t_cam_tgt + rng.normal(0, jitter, (n, 3))
    return R, t


def _solve(geo, uv, r, **kw):
    return solve_poses(
        geo.camera,
        geo.laser,
        geo.reflector,
        geo.leds_tgt,
        uv,
        r,
        sigma_px=geo.sigma_px,
        sigma_range_m=geo.sigma_range_m,
        **kw,
    )


def _exact(geo, R, t):
    uv, _ = project_leds(geo.camera, R, t, geo.leds_tgt)
    r, _ = laser_range(geo.laser, geo.reflector, R, t)
    return uv, r


def test_internal_model_matches_camera_module():
    geo = default_geometry(distortion=[-0.12, 0.3, 1e-3, -2e-3, 0.5])
    R, t = _truth(50, 0, 0.2)
    uv, Ju = project_leds(geo.camera, R, t, geo.leds_tgt)
    r, Jr = laser_range(geo.laser, geo.reflector, R, t)
    h, J = _model_soa(
        geo.camera,
        geo.laser,
        geo.reflector,
        geo.leds_tgt,
        np.ascontiguousarray(np.moveaxis(R.as_matrix(), 0, -1)),
        np.ascontiguousarray(t.T),
    )
    np.testing.assert_allclose(h[:6].T, uv.reshape(-1, 6), atol=1e-9)
    np.testing.assert_allclose(h[6], r, atol=1e-12)
    np.testing.assert_allclose(np.moveaxis(J, -1, 0)[:, :6], Ju.reshape(-1, 6, 6), rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(J[6].T, Jr, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("with_prior", [False, True])
@pytest.mark.parametrize("distortion", [None, [-0.12, 0.3, 1e-3, -2e-3, 0.5]])
def test_noise_free_recovers_truth(with_prior, distortion):
    geo = default_geometry(distortion=distortion)
    R, t = _truth(300, 1)
    uv, r = _exact(geo, R, t)
    kw = {}
    if with_prior:
        kw["prior"] = (Rotation.from_rotvec(np.full((300, 3), 3e-3)) * R, t + 3e-3)
    s = _solve(geo, uv, r, **kw)
    assert np.all(s.status == 0)
    assert np.abs(s.t_cam_tgt - t).max() < 1e-9
    assert (s.R_cam_tgt * R.inv()).magnitude().max() < 1e-9
    assert np.all(s.dof == 1) and np.all(s.chi2 < 1e-8)
    if not with_prior:
        assert np.all(s.n_roots >= 2)  # the wrong P3P root exists and was rejected by the range


@pytest.mark.parametrize("with_prior", [False, True])
def test_errors_consistent_with_covariance_and_crb(with_prior):
    n = 200
    R, t = _truth(n, 2)
    rng = np.random.default_rng(3)
    uv, r = simulate(GEO, n, rng, R, t)
    kw = {"prior": (R, t)} if with_prior else {}
    s = _solve(GEO, uv, r, **kw)
    assert np.all(s.status == 0)
    e = pose_error(s.R_cam_tgt, s.t_cam_tgt, R, t)
    z = e / np.sqrt(np.diagonal(s.cov, axis1=1, axis2=2))
    rms = np.sqrt(np.mean(z**2, axis=0))  # N(0,1): RMS of 200 has sd 0.05
    assert np.all((rms > 0.8) & (rms < 1.25)), rms
    # chi2(1): mean of 200 has sd 0.1
    assert abs(s.chi2.mean() - 1.0) < 0.4
    # the solver's covariance is the CRB at the solution
    crb = crb_covariance(
        GEO.camera, GEO.laser, GEO.reflector, GEO.leds_tgt, R, t, sigma_px=GEO.sigma_px, sigma_range_m=GEO.sigma_range_m
    )
    np.testing.assert_allclose(
        np.diagonal(s.cov, axis1=1, axis2=2), np.diagonal(crb, axis1=1, axis2=2), rtol=2e-2
    )  # cov at the estimate, CRB at the truth


def test_missing_led_gives_too_few_leds_and_nan():
    R, t = _truth(10, 4)
    uv, r = _exact(GEO, R, t)
    uv[3, 1] = np.nan
    uv[7, :, :] = np.nan
    s = _solve(GEO, uv, r)
    for i in (3, 7):
        assert s.status[i] & PoseStatus.TOO_FEW_LEDS
        assert np.all(np.isnan(s.t_cam_tgt[i])) and np.all(np.isnan(s.cov[i])) and np.isnan(s.chi2[i])
        assert not s.valid[i]
    others = np.setdiff1d(np.arange(10), [3, 7])
    assert np.all(s.status[others] == 0)


def test_range_missing_weaker_along_line_of_sight():
    R, t = _truth(20, 5)
    uv, r = _exact(GEO, R, t)
    s_full = _solve(GEO, uv, r)
    r2 = r.copy()
    r2[:] = np.nan
    s_prior = _solve(GEO, uv, r2, prior=(R, t + 1e-3))
    assert np.all(s_prior.status == PoseStatus.RANGE_MISSING)
    assert np.all(s_prior.dof == 0)
    assert np.abs(s_prior.t_cam_tgt - t).max() < 1e-9
    los = t / np.linalg.norm(t, axis=1, keepdims=True)
    var_with = np.einsum("ni,nij,nj->n", los, s_full.cov[:, :3, :3], los)
    var_without = np.einsum("ni,nij,nj->n", los, s_prior.cov[:, :3, :3], los)
    assert np.all(var_without > 4 * var_with)
    # without prior and without range the P3P roots cannot be told apart
    s_none = _solve(GEO, uv, r2)
    assert np.all(s_none.status & PoseStatus.RANGE_MISSING)
    assert np.all((s_none.status & PoseStatus.AMBIGUOUS).astype(bool) == (s_none.n_roots > 1))


@pytest.mark.parametrize("with_prior", [False, True])
def test_range_outlier_rejected_and_pose_still_right(with_prior):
    n = 50
    R, t = _truth(n, 6)
    uv, r = simulate(GEO, n, np.random.default_rng(7), R, t)
    r[::5] += 5e-3  # 50 sigma
    kw = {"prior": (R, t)} if with_prior else {}
    s = _solve(GEO, uv, r, **kw)
    bad = np.zeros(n, bool)
    bad[::5] = True
    assert np.all((s.status[bad] & PoseStatus.RANGE_OUTLIER) != 0)
    assert np.all(s.status[~bad] == 0)
    assert np.all(s.dof[bad] == 0) and np.all(s.valid)
    e = pose_error(s.R_cam_tgt, s.t_cam_tgt, R, t)
    z = e / np.sqrt(np.diagonal(s.cov, axis1=1, axis2=2))
    assert np.abs(z[bad]).max() < 5.0  # image-only solution, its own (larger) covariance


def _laser_for_range_gap(geo, gap_m):
    """Aim the beam where the wrong P3P root's plate is ``gap_m`` from the true plate.

    The true and the wrong-root plate planes in cam: n_i . p = c_i. The point nearest the target
    origin with n1 . p = c1 and n2 . p = c2 + gap_m is where both roots predict ranges that differ
    by about gap_m / (n2 . d): gap 0 makes the wrong root reproduce image AND range exactly.
    """
    uv, _ = _exact(geo, geo.R_cam_tgt, geo.t_cam_tgt[None])
    R0, t0, valid = p3p_roots(geo.camera, geo.leds_tgt, uv)
    R0, t0 = R0[0, valid[0]], t0[0, valid[0]]
    Rt = geo.R_cam_tgt.as_matrix()
    dist = [np.linalg.norm(Rotation.from_matrix(Ri @ Rt.T).as_rotvec()) for Ri in R0]
    w = int(np.argmax(dist))
    assert dist[w] > 0.1  # a genuinely different root
    n1, n2 = Rt @ geo.reflector.normal, R0[w] @ geo.reflector.normal
    c1 = geo.reflector.offset + n1 @ geo.t_cam_tgt
    c2 = geo.reflector.offset + n2 @ t0[w]
    A = np.stack([n1, n2])
    p0 = geo.t_cam_tgt
    p = p0 + A.T @ np.linalg.solve(A @ A.T, np.array([c1, c2 + gap_m]) - A @ p0)
    d = p - geo.laser.origin
    laser = Laser(geo.laser.origin, d / np.linalg.norm(d), 0.0, geo.sigma_range_m)
    wrong = (Rotation.from_matrix(R0[w]), t0[w])
    return laser, wrong


def test_wrong_root_with_identical_range_is_flagged_and_prior_resolves_it():
    geo0 = GEO
    laser, (Rw, tw) = _laser_for_range_gap(geo0, 0.0)
    geo = default_geometry()
    geo = type(geo)(
        geo.camera, laser, geo.reflector, geo.leds_tgt, geo.R_cam_tgt, geo.t_cam_tgt, geo.sigma_px, geo.sigma_range_m
    )
    r_true = laser_range(laser, geo.reflector, geo.R_cam_tgt, geo.t_cam_tgt[None])[0]
    r_wrong = laser_range(laser, geo.reflector, Rw, tw[None])[0]
    assert abs(r_true - r_wrong)[0] < 1e-9
    uv, r = simulate(geo, 20, np.random.default_rng(8))
    s = _solve(geo, uv, r)
    assert np.all(s.status & PoseStatus.AMBIGUOUS)
    n = 20
    R_true = Rotation.concatenate([geo.R_cam_tgt] * n)
    t_true = np.tile(geo.t_cam_tgt, (n, 1))
    # a prior 5 mm / 5 mrad off: the fast path converges to the right root
    prior = (Rotation.from_rotvec(np.full((n, 3), 3e-3)) * R_true, t_true + 3e-3)
    s = _solve(geo, uv, r, prior=prior)
    assert np.all(s.status == 0)
    assert (s.R_cam_tgt * R_true.inv()).magnitude().max() < 5e-3
    # a prior that sends the fast path elsewhere still selects the right root in the full path
    s = _solve(geo, uv, r, prior=prior, max_iter_prior=1)
    assert np.all(s.status == 0) and np.all(s.n_roots >= 2)
    assert (s.R_cam_tgt * R_true.inv()).magnitude().max() < 5e-3


def _laser_for_range_difference(geo, dr_m):
    """:func:`_laser_for_range_gap` with the gap chosen so that the two roots' predicted ranges
    differ by ``dr_m`` (the range difference is linear in the gap: two evaluations)."""

    def dr(gap):
        laser, (Rw, tw) = _laser_for_range_gap(geo, gap)
        r_true = laser_range(laser, geo.reflector, geo.R_cam_tgt, geo.t_cam_tgt[None])[0][0]
        return abs(r_true - laser_range(laser, geo.reflector, Rw, tw[None])[0][0])

    g1 = 1e-3
    return _laser_for_range_gap(geo, g1 * dr_m / dr(g1))


@pytest.mark.parametrize("dr_m", [2.7e-3, 5.4e-3])
def test_wrong_root_with_range_mm_off(dr_m):
    """A wrong root a few mm off in range: chi2 picks the right one, or the frame is flagged.

    The joint chi2 of the wrong root is about dr^2 / (sigma_r^2 + sigma_img_r^2), where the image-only
    range prediction has sigma ~0.4 mm here, so 2.7 mm is only ~6 sigma: rare frames are AMBIGUOUS
    (and the chosen root may be wrong there); 5.4 mm is never confused. A prior always resolves it.
    """
    laser, (Rw, tw) = _laser_for_range_difference(GEO, dr_m)
    geo = type(GEO)(
        GEO.camera, laser, GEO.reflector, GEO.leds_tgt, GEO.R_cam_tgt, GEO.t_cam_tgt, GEO.sigma_px, GEO.sigma_range_m
    )
    r_true = laser_range(laser, geo.reflector, geo.R_cam_tgt, geo.t_cam_tgt[None])[0][0]
    r_wrong = laser_range(laser, geo.reflector, Rw, tw[None])[0][0]
    assert abs(r_true - r_wrong) == pytest.approx(dr_m, rel=0.02)  # "within a few millimetres"
    n = 200
    uv, r = simulate(geo, n, np.random.default_rng(9))
    s = _solve(geo, uv, r)
    R_true = Rotation.concatenate([geo.R_cam_tgt] * n)
    wrong = (s.R_cam_tgt * R_true.inv()).magnitude() > 5e-3
    amb = (s.status & PoseStatus.AMBIGUOUS) != 0
    assert not np.any(wrong & ~amb)  # never a silent wrong root
    assert amb.mean() < (0.05 if dr_m < 3e-3 else 0.0 + 1e-9)
    assert np.all(s.status[~amb] == 0)
    prior = (Rotation.from_rotvec(np.full((n, 3), 3e-3)) * R_true, np.tile(geo.t_cam_tgt, (n, 1)) + 3e-3)
    s = _solve(geo, uv, r, prior=prior, max_iter_prior=1)  # force the full path: prior term decides
    assert np.all(s.status == 0)
    assert (s.R_cam_tgt * R_true.inv()).magnitude().max() < 5e-3


def test_bad_prior_falls_back_to_p3p():
    R, t = _truth(30, 10)
    uv, r = simulate(GEO, 30, np.random.default_rng(11), R, t)
    prior = (Rotation.from_rotvec(np.tile([0.6, 0.0, 0.0], (30, 1))) * R, t + [0.3, 0.0, 0.0])
    # from 0.6 rad / 0.3 m Gauss-Newton may or may not converge in its 6 iterations (with this
    # layout it mostly does): either way the pose is right
    s = _solve(GEO, uv, r, prior=prior, prior_sigma=(1.0, 1.0))
    assert np.all(s.valid)
    assert (s.R_cam_tgt * R.inv()).magnitude().max() < 5e-3
    # where it does not (forced: one iteration), the P3P roots are enumerated and the right one kept
    s = _solve(GEO, uv, r, prior=prior, prior_sigma=(1.0, 1.0), max_iter_prior=1)
    assert np.all(s.valid) and np.all(s.n_roots >= 1)
    assert (s.R_cam_tgt * R.inv()).magnitude().max() < 5e-3
    # prior rows with NaN: no prior for those frames
    prior_nan = (R, t.copy())
    prior_nan[1][::3] = np.nan
    s = _solve(GEO, uv, r, prior=prior_nan)
    assert np.all(s.status == 0)
    assert np.all(s.n_roots[::3] >= 2) and np.all(s.n_roots[1::3] == 0)


def test_batch_smoke_fast_path():
    n = 20000
    R, t = _truth(n, 12)
    uv, r = simulate(GEO, n, np.random.default_rng(13), R, t)
    s = _solve(GEO, uv, r, prior=(R, t))
    assert s.t_cam_tgt.shape == (n, 3) and s.cov.shape == (n, 6, 6) and s.status.dtype == np.uint8
    assert np.mean(s.status == 0) > 0.999
    assert np.all(s.n_iter <= 6)


def test_shape_errors():
    with pytest.raises(ValueError, match="uv_px"):
        _solve(GEO, np.zeros((4, 3)), np.zeros(4))
    with pytest.raises(ValueError, match="range_m"):
        _solve(GEO, np.zeros((4, 3, 2)), np.zeros(5))
