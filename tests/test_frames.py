"""Geodesy and attitude conventions: round trips and known values."""

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.frames import R_ecef_ned, R_ned_body, ecef2geodetic, geodetic2ecef


def test_geodetic_round_trip():
    rng = np.random.default_rng(0)
    lat = rng.uniform(-1.5, 1.5, 1000)
    lon = rng.uniform(-np.pi, np.pi, 1000)
    alt = rng.uniform(-100, 12000, 1000)
    la, lo, al = ecef2geodetic(geodetic2ecef(lat, lon, alt))
    np.testing.assert_allclose(la, lat, atol=1e-12)
    np.testing.assert_allclose(lo, lon, atol=1e-12)
    np.testing.assert_allclose(al, alt, atol=1e-6)


def test_known_ecef():
    np.testing.assert_allclose(geodetic2ecef(0.0, 0.0, 0.0), [6378137.0, 0, 0], atol=1e-9)
    np.testing.assert_allclose(geodetic2ecef(np.pi / 2, 0.0, 0.0), [0, 0, 6356752.314245], atol=1e-5)


def test_ned_axes():
    # at lat=0, lon=0: north = +z_ecef, east = +y_ecef, down = -x_ecef
    M = R_ecef_ned(0.0, 0.0).as_matrix()
    np.testing.assert_allclose(M, [[0, 0, -1], [0, 1, 0], [1, 0, 0]], atol=1e-15)
    # finite-difference check: d ecef / d lat points north
    lat, lon = 0.7, 0.2
    dn = geodetic2ecef(lat + 1e-7, lon, 0) - geodetic2ecef(lat - 1e-7, lon, 0)
    np.testing.assert_allclose(dn / np.linalg.norm(dn), R_ecef_ned(lat, lon).apply([1, 0, 0]), atol=1e-8)


def test_attitude_convention():
    roll, pitch, heading = 0.1, -0.2, 2.5

    def Rx(a):
        return np.array([[1, 0, 0], [0, np.cos(a), -np.sin(a)], [0, np.sin(a), np.cos(a)]])

    def Ry(a):
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def Rz(a):
        return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])

    np.testing.assert_allclose(
        R_ned_body(roll, pitch, heading).as_matrix(), Rz(heading) @ Ry(pitch) @ Rx(roll), atol=1e-15
    )
    # heading 90 deg: body x (forward) points east
    np.testing.assert_allclose(R_ned_body(0, 0, np.pi / 2).apply([1, 0, 0]), [0, 1, 0], atol=1e-15)


def test_quaternion_helpers_equal_scipy():

    from pipeline.frames import quat_conj, quat_ecef_ned, quat_heading, quat_matrix, quat_mul

    a, b = Rotation.random(500, random_state=1), Rotation.random(500, random_state=2)
    np.testing.assert_allclose(quat_matrix(quat_mul(a.as_quat(), b.as_quat())), (a * b).as_matrix(), atol=1e-14)
    np.testing.assert_allclose(quat_matrix(a.as_quat()), a.as_matrix(), atol=1e-15)
    np.testing.assert_allclose(quat_matrix(quat_conj(a.as_quat())), a.inv().as_matrix(), atol=1e-15)
    np.testing.assert_allclose(quat_heading(a.as_quat()), a.as_euler("ZYX")[:, 0], atol=1e-13)
    rng = np.random.default_rng(3)
    lat, lon = rng.uniform(-1.5, 1.5, 500), rng.uniform(-3.1, 3.1, 500)
    np.testing.assert_allclose(quat_matrix(quat_ecef_ned(lat, lon)), R_ecef_ned(lat, lon).as_matrix(), atol=1e-15)
