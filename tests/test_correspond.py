"""Correspondence: glints, missing LEDs, with and without a predicted pose."""

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import laser_range, project_leds
from pipeline.correspond import assign_with_prior, assign_without_prior
from pipeline.studies.montecarlo import default_geometry

GEO = default_geometry()


def _scene(seed, n_glints=5, missing=()):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(0, 0.02, 3)) * GEO.R_cam_tgt
    t = GEO.t_cam_tgt + rng.normal(0, 0.02, 3)
    uv = project_leds(GEO.camera, R, t[None], GEO.leds_tgt)[0][0] + rng.normal(0, GEO.sigma_px, (3, 2))
    r = laser_range(GEO.laser, GEO.reflector, R, t[None])[0][0] + rng.normal(0, GEO.sigma_range_m)
    glints = rng.uniform([0, 0], [1600, 1200], (n_glints, 2))
    keep = [k for k in range(3) if k not in missing]
    spots = np.concatenate([uv[keep], glints])
    perm = rng.permutation(len(spots))
    spots = spots[perm]
    truth = np.full(3, -1)
    for j, k in enumerate(keep):
        truth[k] = int(np.flatnonzero(perm == j)[0])
    return R, t, spots, r, truth


def test_with_prior_glints_and_missing_leds():
    for seed, missing in [(0, ()), (1, (1,)), (2, (0, 2)), (3, (2,))]:
        R, t, spots, _, truth = _scene(seed, 5, missing)
        prior_R = Rotation.from_rotvec([1e-3, -1e-3, 5e-4]) * R  # previous frame: few px away
        c = assign_with_prior(GEO.camera, GEO.leds_tgt, spots, prior_R, t + 1e-3)
        np.testing.assert_array_equal(c.index, truth)
        assert np.all(np.isnan(c.uv_px[list(missing)])) if missing else np.all(np.isfinite(c.uv_px))
        assert c.n_rejected == len(spots) - (3 - len(missing))


def test_with_prior_mahalanobis_gate_and_ambiguity():
    R, t, spots, _, truth = _scene(4, 5)
    cov = np.diag([1e-6] * 3 + [1e-6] * 3)
    c = assign_with_prior(GEO.camera, GEO.leds_tgt, spots, R, t, pose_cov=cov)
    np.testing.assert_array_equal(c.index, truth)
    assert not c.ambiguous
    # a glint 1 px next to LED 0: ambiguous
    spots2 = np.concatenate([spots, spots[truth[0]][None] + [1.0, 0.0]])
    c = assign_with_prior(GEO.camera, GEO.leds_tgt, spots2, R, t, gate_px=8.0)
    assert c.ambiguous


def test_without_prior_finds_leds_among_glints():
    n_amb = 0
    for seed in range(5, 25):
        _, _, spots, r, truth = _scene(seed, 5)
        kw = dict(sigma_px=GEO.sigma_px, sigma_range_m=GEO.sigma_range_m)
        c = assign_without_prior(GEO.camera, GEO.laser, GEO.reflector, GEO.leds_tgt, spots, r, **kw)
        # the range gives 1 dof against glint triples: a chance fit must at least be flagged
        assert np.array_equal(c.index, truth) or c.ambiguous
        n_amb += c.ambiguous
        # with the rough mounting orientation (0.3 rad) every case is resolved
        c = assign_without_prior(
            GEO.camera, GEO.laser, GEO.reflector, GEO.leds_tgt, spots, r, nominal_R_cam_tgt=GEO.R_cam_tgt, **kw
        )
        np.testing.assert_array_equal(c.index, truth)
        assert c.n_rejected == 5 and c.chi2 < 16 and not c.ambiguous
    assert n_amb <= 8


def test_without_prior_missing_led_assigns_nothing_wrong():
    _, _, spots, r, truth = _scene(11, 5, missing=(1,))
    c = assign_without_prior(
        GEO.camera,
        GEO.laser,
        GEO.reflector,
        GEO.leds_tgt,
        spots,
        r,
        sigma_px=GEO.sigma_px,
        sigma_range_m=GEO.sigma_range_m,
    )
    # either nothing, or (if a glint triple happens to fit) flagged ambiguous; never silently wrong
    assert np.all(c.index == -1) or c.ambiguous
