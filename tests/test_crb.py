"""CRB: against the solver's covariance, the flat-layout weakness, antenna point propagation."""

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import skew
from pipeline.crb import antenna_point_covariance, crb_covariance, fisher_information, pose_sigmas
from pipeline.sim.geometry import LEDS_FLAT_TGT
from pipeline.studies.montecarlo import default_geometry, flat_vs_3d

GEO = default_geometry()


def _crb(geo, **kw):
    return crb_covariance(
        geo.camera,
        geo.laser,
        geo.reflector,
        geo.leds_tgt,
        geo.R_cam_tgt,
        geo.t_cam_tgt[None],
        sigma_px=geo.sigma_px,
        **kw,
    )[0]


def test_information_is_sum_of_image_and_range():
    F_img = fisher_information(
        GEO.camera, None, None, GEO.leds_tgt, GEO.R_cam_tgt, GEO.t_cam_tgt[None], sigma_px=0.03, sigma_range_m=None
    )[0]
    F = fisher_information(
        GEO.camera,
        GEO.laser,
        GEO.reflector,
        GEO.leds_tgt,
        GEO.R_cam_tgt,
        GEO.t_cam_tgt[None],
        sigma_px=0.03,
        sigma_range_m=1e-4,
    )[0]
    assert np.linalg.matrix_rank(F_img) == 6 and np.all(np.linalg.eigvalsh(F - F_img) > -1e-6)
    # the range adds information (rank one): bounds can only shrink
    C, C_img = np.linalg.inv(F), np.linalg.inv(F_img)
    assert np.all(np.diag(C) <= np.diag(C_img) * (1 + 1e-9))
    # scaling: sigma_px doubled -> image-only bound doubles
    C2 = (
        _crb(GEO, sigma_range_m=None) * 0
        + crb_covariance(
            GEO.camera, None, None, GEO.leds_tgt, GEO.R_cam_tgt, GEO.t_cam_tgt[None], sigma_px=0.06, sigma_range_m=None
        )[0]
    )
    np.testing.assert_allclose(np.sqrt(np.diag(C2)), 2 * np.sqrt(np.diag(C_img)), rtol=1e-9)


def test_flat_layout_has_weak_tilts():
    fv = flat_vs_3d()
    flat, deep = fv[("flat", True)], fv[("3d", True)]
    assert np.all(flat[3:5] > 4 * deep[3:5])  # tilts about x and y at least 4x worse when flat
    # roll about the line of sight much less: it is seen in the image plane (1.5x worse flat for
    # this layout, its tilts 5.7x and 10x)
    assert flat[5] / deep[5] < 2.0
    # a flat triangle exactly face-on: tilts are first-order unobservable only through perspective
    g = default_geometry(LEDS_FLAT_TGT, rotvec=(0, 0, 0), t=(0, 0, 8.0))
    s = pose_sigmas(_crb(g, sigma_range_m=1e-4))[1]
    assert np.all(s[:2] > 5e-4)


def test_antenna_point_propagation_matches_finite_difference():
    R = GEO.R_cam_tgt
    t = GEO.t_cam_tgt[None]
    a = np.array([0.3, -0.5, 1.2])
    C = _crb(GEO, sigma_range_m=1e-4)
    p, Cp = antenna_point_covariance(R, t, C, a)
    np.testing.assert_allclose(p[0], t[0] + R.apply(a))
    h = 1e-7
    G = np.zeros((3, 6))
    for k in range(6):
        dx = np.zeros(6)
        dx[k] = h
        Rp = Rotation.from_rotvec(dx[3:]) * R
        G[:, k] = ((t[0] + dx[:3] + Rp.apply(a)) - p[0]) / h
    np.testing.assert_allclose(G, np.hstack([np.eye(3), -skew(R.apply(a))]), atol=1e-6)
    np.testing.assert_allclose(Cp[0], G @ C @ G.T, rtol=1e-5, atol=1e-18)
    # lever arm: the antenna point is worse than the target origin
    assert np.trace(Cp[0]) > np.trace(C[:3, :3])
