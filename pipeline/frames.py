"""Frames of ICD section 1 and the geodesy between them.

| token | frame |
|---|---|
| ``body`` | POS body frame, x forward, y right wing, z down (FRD); origin the POS reference point |
| ``ned``  | local North-East-Down at the body origin, same instant |
| ``ecef`` | WGS84 Earth-centred Earth-fixed |
| ``cam``  | camera, OpenCV: x right, y down in the image, z out of the lens; origin the projection centre |
| ``tgt``  | target frame on the antenna (LEDs and reflector surveyed in it) |
| ``ant``  | antenna frame, origin the antenna reference point |

``R_a_b`` / ``t_a_b`` is the pose of frame b in frame a: ``p_a = R_a_b @ p_b + t_a_b``.
Rotations are ``scipy.spatial.transform.Rotation``; quaternions only at I/O.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

WGS84_A_M = 6378137.0
WGS84_F = 1.0 / 298.257223563
WGS84_E2 = WGS84_F * (2.0 - WGS84_F)


def geodetic2ecef(lat_rad, lon_rad, alt_m) -> np.ndarray:
    """WGS84 geodetic (rad, rad, m above the ellipsoid) -> ECEF (N, 3) m."""
    lat, lon, alt = (np.asarray(a, dtype=float) for a in (lat_rad, lon_rad, alt_m))
    s = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
    c = np.cos(lat)
    return np.stack([(n + alt) * c * np.cos(lon), (n + alt) * c * np.sin(lon), (n * (1.0 - WGS84_E2) + alt) * s], -1)


def ecef2geodetic(p_ecef) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF (N, 3) m -> WGS84 (lat rad, lon rad, alt m); iterative, converged to < 1e-12 rad."""
    p = np.asarray(p_ecef, dtype=float)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    lon = np.arctan2(y, x)
    rho = np.hypot(x, y)
    lat = np.arctan2(z, rho * (1.0 - WGS84_E2))
    for _ in range(8):  # fixed-point iteration: the error shrinks by ~e^2 alt / N per step
        s = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
        alt = rho / np.cos(lat) - n
        lat_new = np.arctan2(z, rho * (1.0 - WGS84_E2 * n / (n + alt)))
        done = not np.any(np.abs(lat_new - lat) > 1e-14)  # (NaN rows do not keep it going)
        lat = lat_new
        if done:
            break
    s = np.sin(lat)
    n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
    alt = rho / np.cos(lat) - n
    return lat, lon, alt


def R_ecef_ned(lat_rad, lon_rad) -> Rotation:
    """Rotation of the local NED frame in ECEF at (lat, lon): columns are N, E, D in ECEF."""
    lat, lon = np.asarray(lat_rad, float), np.asarray(lon_rad, float)
    sl, cl, so, co = np.sin(lat), np.cos(lat), np.sin(lon), np.cos(lon)
    north = np.stack([-sl * co, -sl * so, cl], -1)
    east = np.stack([-so, co, np.zeros_like(lat)], -1)
    down = np.stack([-cl * co, -cl * so, -sl], -1)
    return Rotation.from_matrix(np.stack([north, east, down], -1))


def R_ned_body(roll_rad, pitch_rad, heading_rad) -> Rotation:
    """POS attitude, ICD section 4: ``R_ned_body = Rz(heading) @ Ry(pitch) @ Rx(roll)``."""
    return Rotation.from_euler(
        "ZYX", np.stack([np.asarray(heading_rad, float), np.asarray(pitch_rad, float), np.asarray(roll_rad, float)], -1)
    )


# ---------------------------------------------------------------------------------------------
# Quaternion arithmetic on (N, 4) arrays, scalar last (x, y, z, w) as scipy's Rotation.
#
# The per-pulse products compose millions of rotations. scipy 1.17's ``Rotation.__mul__`` costs
# about 0.7 us per rotation here (0.35 s for 500,000; its array-API dispatch, not the
# arithmetic), ``Rotation.from_matrix`` 1 us; the same Hamilton product in numpy is 20x faster.
# These helpers are used only where the row count scales with the pulses or epochs.


def quat_mul(a, b) -> np.ndarray:
    """Hamilton product ``a * b`` of (..., 4) xyzw quaternions: ``R(a b) = R(a) @ R(b)``,
    the same as ``Rotation.from_quat(a) * Rotation.from_quat(b)``."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack(
        [
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ],
        -1,
    )


def quat_conj(q) -> np.ndarray:
    """Inverse of unit quaternions (..., 4) xyzw."""
    q = np.asarray(q, float)
    return np.concatenate([-q[..., :3], q[..., 3:]], -1)


def quat_matrix(q) -> np.ndarray:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4) xyzw."""
    q = np.asarray(q, float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz, wx, wy, wz = x * y, x * z, y * z, w * x, w * y, w * z
    return np.stack(
        [
            np.stack([1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy)], -1),
            np.stack([2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx)], -1),
            np.stack([2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy)], -1),
        ],
        -2,
    )


def quat_ecef_ned(lat_rad, lon_rad) -> np.ndarray:
    """Quaternion (N, 4) xyzw of :func:`R_ecef_ned`: ``Rz(lon) @ Ry(-lat - pi/2)``."""
    lat, lon = np.asarray(lat_rad, float), np.asarray(lon_rad, float)
    hz, hy = 0.5 * lon, 0.5 * (-lat - 0.5 * np.pi)
    sz, cz, sy, cy = np.sin(hz), np.cos(hz), np.sin(hy), np.cos(hy)
    return np.stack([-sz * sy, cz * sy, sz * cy, cz * cy], -1)


def quat_heading(q_ned_body) -> np.ndarray:
    """True heading (rad) of ``R_ned_body`` quaternions: the Z angle of the ZYX Euler sequence."""
    q = np.asarray(q_ned_body, float)
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
