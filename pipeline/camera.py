"""Sensor models of ICD section 2: pinhole camera with OpenCV distortion, laser range to a plate.

Pose parameterisation used by every Jacobian and covariance in the project
(`docs/solver.md`): the 6-vector ``x = (t_cam_tgt [m], theta [rad])`` where the
rotation error is a small rotation vector in the *camera* frame applied on the left,

    R_cam_tgt(theta) = exp([theta]x) @ R_cam_tgt_0 ,

so a 6x6 covariance is ordered ``(tx, ty, tz, theta_x, theta_y, theta_z)`` in ``cam``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation


@dataclass(frozen=True)
class Camera:
    """Pinhole camera with OpenCV distortion ``[k1, k2, p1, p2, k3]`` (ICD section 2)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    distortion: np.ndarray

    @property
    def K(self) -> np.ndarray:
        """3x3 OpenCV camera matrix."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class Laser:
    """Laser range finder rigid to its camera: beam ``origin + s * direction`` in ``cam``."""

    origin: np.ndarray
    direction: np.ndarray
    range_offset: float
    sigma: float


@dataclass(frozen=True)
class Reflector:
    """Reflector plate ``{p_tgt : normal . p_tgt = offset}`` in the target frame."""

    normal: np.ndarray
    offset: float


def skew(v: np.ndarray) -> np.ndarray:
    """Batched cross-product matrices: (..., 3) -> (..., 3, 3) with ``skew(a) @ b = a x b``."""
    z = np.zeros(v.shape[:-1])
    return np.stack(
        [
            np.stack([z, -v[..., 2], v[..., 1]], -1),
            np.stack([v[..., 2], z, -v[..., 0]], -1),
            np.stack([-v[..., 1], v[..., 0], z], -1),
        ],
        -2,
    )


def distort(camera: Camera, xy: np.ndarray) -> np.ndarray:
    """Normalised image coordinates (..., 2) -> pixel coordinates (..., 2), ICD section 2."""
    k1, k2, p1, p2, k3 = np.asarray(camera.distortion, dtype=float)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], -1)


def project(camera: Camera, p_cam: np.ndarray) -> np.ndarray:
    """Project points in the camera frame (..., 3) [m] to pixels (..., 2) [px] (ICD section 2)."""
    p_cam = np.asarray(p_cam, dtype=float)
    if p_cam.shape[-1] != 3:
        raise ValueError(f"p_cam: expected shape (..., 3), got {p_cam.shape}")
    return distort(camera, p_cam[..., :2] / p_cam[..., 2:3])


def project_jacobian(camera: Camera, p_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (..., 2) and their analytic Jacobian d(u, v)/d(X, Y, Z), shape (..., 2, 3)."""
    p_cam = np.asarray(p_cam, dtype=float)
    if p_cam.shape[-1] != 3:
        raise ValueError(f"p_cam: expected shape (..., 3), got {p_cam.shape}")
    k1, k2, p1, p2, k3 = np.asarray(camera.distortion, dtype=float)
    X, Y, Z = p_cam[..., 0], p_cam[..., 1], p_cam[..., 2]
    x, y = X / Z, Y / Z
    r2 = x * x + y * y
    radial = 1.0 + k1 * r2 + k2 * r2**2 + k3 * r2**3
    dradial = k1 + 2 * k2 * r2 + 3 * k3 * r2**2  # d radial / d r2
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    dxd_dx = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
    dxd_dy = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
    dyd_dx = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
    dyd_dy = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
    # d(x, y)/d(X, Y, Z)
    inv_z = 1.0 / Z
    zero = np.zeros_like(X)
    dxy = np.stack([np.stack([inv_z, zero, -x * inv_z], -1), np.stack([zero, inv_z, -y * inv_z], -1)], -2)
    dd = np.stack([np.stack([dxd_dx, dxd_dy], -1), np.stack([dyd_dx, dyd_dy], -1)], -2)
    dd = dd * np.array([camera.fx, camera.fy])[:, None]
    uv = np.stack([camera.fx * xd + camera.cx, camera.fy * yd + camera.cy], -1)
    return uv, dd @ dxy


def project_leds(camera: Camera, R_cam_tgt: Rotation, t_cam_tgt: np.ndarray, leds_tgt: np.ndarray):
    """LED pixels and their pose Jacobian for N poses.

    Parameters
    ----------
    R_cam_tgt : Rotation of N poses (or a single one)
    t_cam_tgt : (N, 3) m, target origin in ``cam``
    leds_tgt : (K, 3) m, LED centres in ``tgt``

    Returns
    -------
    uv_px : (N, K, 2)
    J : (N, K, 2, 6), d uv / d x with x = (t_cam_tgt, theta) as in the module docstring
    """
    t_cam_tgt = np.atleast_2d(np.asarray(t_cam_tgt, dtype=float))
    R = R_cam_tgt.as_matrix().reshape(-1, 3, 3)
    Rp = np.einsum("nij,kj->nki", R, np.asarray(leds_tgt, float))  # (N, K, 3) = R_cam_tgt @ p_tgt
    p_cam = Rp + t_cam_tgt[:, None, :]
    uv, dp = project_jacobian(camera, p_cam)  # (N,K,2), (N,K,2,3)
    dp_dx = np.concatenate([np.broadcast_to(np.eye(3), Rp.shape + (3,)), -skew(Rp)], -1)
    return uv, dp @ dp_dx


def laser_range(laser: Laser, reflector: Reflector, R_cam_tgt: Rotation, t_cam_tgt: np.ndarray):
    """Predicted *reported* range [m] (true range minus ``range_offset``) and its Jacobian.

    ``range = (offset + n_cam . (t_cam_tgt - origin)) / (n_cam . direction)``, ICD section 2.

    Returns
    -------
    range_m : (N,)
    J : (N, 6), d range / d x, x = (t_cam_tgt, theta)
    """
    t_cam_tgt = np.atleast_2d(np.asarray(t_cam_tgt, dtype=float))
    n_cam = R_cam_tgt.apply(np.asarray(reflector.normal, float)).reshape(-1, 3)
    d = np.asarray(laser.direction, float)
    rel = t_cam_tgt - np.asarray(laser.origin, float)
    num = reflector.offset + np.einsum("ni,ni->n", n_cam, rel)
    den = n_cam @ d
    rng = num / den
    # left perturbation: d n_cam = theta x n_cam  =>  d(n.a)/d theta = n x a
    d_dt = n_cam / den[:, None]
    d_dth = np.cross(n_cam, rel) / den[:, None] - (num / den**2)[:, None] * np.cross(n_cam, d)
    return rng - laser.range_offset, np.concatenate([d_dt, d_dth], -1)


def perturb(R_cam_tgt: Rotation, t_cam_tgt: np.ndarray, dx: np.ndarray):
    """Apply a pose increment dx (N, 6) in the module's parameterisation."""
    dx = np.atleast_2d(dx)
    return Rotation.from_rotvec(dx[:, 3:]) * R_cam_tgt, np.atleast_2d(t_cam_tgt) + dx[:, :3]
