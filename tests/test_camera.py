"""Camera and laser models: analytic Jacobians against finite differences, OpenCV agreement."""

import dataclasses

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.camera import (
    Laser,
    Reflector,
    laser_range,
    perturb,
    project,
    project_jacobian,
    project_leds,
)

from pipeline.sim import geometry

# the simulator's camera with a strong distortion and fy != fx, so that every term is exercised
CAM = dataclasses.replace(geometry.camera(distortion=[-0.12, 0.3, 1e-3, -2e-3, 0.5]), fy=7590.1)
LEDS = geometry.LEDS_TGT


def _poses(n, seed):
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(0, 0.2, (n, 3)))
    t = np.column_stack([rng.normal(0, 0.2, n), rng.normal(0, 0.2, n), rng.uniform(6, 10, n)])
    return R, t


def test_project_matches_opencv():
    R, t = _poses(20, 1)
    for i in range(20):
        ref, _ = cv2.projectPoints(LEDS, R[i].as_rotvec(), t[i], CAM.K, CAM.distortion)
        ours = project(CAM, R[i].apply(LEDS) + t[i])
        np.testing.assert_allclose(ours, ref[:, 0, :], atol=1e-9)


def test_project_jacobian_finite_difference():
    rng = np.random.default_rng(2)
    p = np.column_stack([rng.normal(0, 0.5, 50), rng.normal(0, 0.5, 50), rng.uniform(3, 10, 50)])
    _, J = project_jacobian(CAM, p)
    h = 1e-6
    for k in range(3):
        e = np.zeros(3)
        e[k] = h
        fd = (project(CAM, p + e) - project(CAM, p - e)) / (2 * h)
        np.testing.assert_allclose(J[..., k], fd, rtol=1e-6, atol=1e-3)


def test_pose_jacobians_finite_difference():
    R, t = _poses(10, 3)
    laser = Laser(np.array([0.05, 0.0, 0.0]), np.array([0.0, 0.0, 1.0]), 0.01, 1e-4)
    refl = Reflector(np.array([0.0, 0.0, -1.0]), 0.02)
    uv, J = project_leds(CAM, R, t, LEDS)
    r0, Jr = laser_range(laser, refl, R, t)
    h = 1e-7
    for k in range(6):
        dx = np.zeros((10, 6))
        dx[:, k] = h
        Rp, tp = perturb(R, t, dx)
        Rm, tm = perturb(R, t, -dx)
        fd = (project_leds(CAM, Rp, tp, LEDS)[0] - project_leds(CAM, Rm, tm, LEDS)[0]) / (2 * h)
        np.testing.assert_allclose(J[..., k], fd, rtol=1e-5, atol=1e-2)
        fdr = (laser_range(laser, refl, Rp, tp)[0] - laser_range(laser, refl, Rm, tm)[0]) / (2 * h)
        np.testing.assert_allclose(Jr[:, k], fdr, rtol=1e-5, atol=1e-7)


def test_laser_range_geometry():
    # plate z_tgt = 0 facing the camera, target 8 m ahead on the optical axis: range is 8 m
    laser = Laser(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.0, 1e-4)
    refl = Reflector(np.array([0.0, 0.0, 1.0]), 0.0)
    r, _ = laser_range(laser, refl, Rotation.identity(1), np.array([[0.1, -0.2, 8.0]]))
    assert r[0] == pytest.approx(8.0, abs=1e-12)
    # range offset is subtracted from the reported value
    laser2 = Laser(np.zeros(3), np.array([0.0, 0.0, 1.0]), 0.25, 1e-4)
    r2, _ = laser_range(laser2, refl, Rotation.identity(1), np.array([[0.0, 0.0, 8.0]]))
    assert r2[0] == pytest.approx(7.75, abs=1e-12)


def test_bad_shape_raises():
    with pytest.raises(ValueError, match="expected shape"):
        project(CAM, np.zeros((4, 2)))
