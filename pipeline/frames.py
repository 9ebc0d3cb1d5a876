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
    return np.stack(
        [(n + alt) * c * np.cos(lon), (n + alt) * c * np.sin(lon), (n * (1.0 - WGS84_E2) + alt) * s], -1
    )


def ecef2geodetic(p_ecef) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """ECEF (N, 3) m -> WGS84 (lat rad, lon rad, alt m); iterative, converged to < 1e-12 rad."""
    p = np.asarray(p_ecef, dtype=float)
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    lon = np.arctan2(y, x)
    rho = np.hypot(x, y)
    lat = np.arctan2(z, rho * (1.0 - WGS84_E2))
    for _ in range(8):  # fixed-point iteration; converges quadratically-ish near the surface
        s = np.sin(lat)
        n = WGS84_A_M / np.sqrt(1.0 - WGS84_E2 * s * s)
        alt = rho / np.cos(lat) - n
        lat = np.arctan2(z, rho * (1.0 - WGS84_E2 * n / (n + alt)))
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
        "ZYX", np.stack([np.asarray(heading_rad, float), np.asarray(pitch_rad, float),
                         np.asarray(roll_rad, float)], -1)
    )
