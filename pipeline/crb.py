"""Cramér-Rao bound of the pose ``T_cam_tgt`` for a given geometry and noise.

For Gaussian noise the Fisher information of x = (t_cam_tgt [m], theta [rad], left perturbation in
``cam``, as in :mod:`pipeline.camera`) is ``F = J^T W J`` at the true pose, with J the 7x6
Jacobian of (u0, v0, u1, v1, u2, v2, range) and ``W = diag(1/sigma_px^2 * 6, 1/sigma_range_m^2)``.
Any unbiased estimator has covariance >= F^-1; the ML solver of :mod:`pipeline.resection` reaches it
at this noise level (``docs/solver.md``, Monte-Carlo study).
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import Camera, Laser, Reflector, laser_range, project_leds, skew

__all__ = ["fisher_information", "crb_covariance", "pose_sigmas", "antenna_point_covariance"]


def fisher_information(
    camera: Camera,
    laser: Laser | None,
    reflector: Reflector | None,
    leds_tgt: np.ndarray,
    R_cam_tgt: Rotation,
    t_cam_tgt: np.ndarray,
    *,
    sigma_px: float,
    sigma_range_m: float | None,
) -> np.ndarray:
    """Fisher information (N, 6, 6) of x = (t_cam_tgt, theta) at the given (true) poses.

    Parameters
    ----------
    leds_tgt : (K, 3) m, LED centres in ``tgt``
    R_cam_tgt : Rotation (N or 1); t_cam_tgt : (N, 3) m
    sigma_px : px per centre coordinate
    sigma_range_m : m; None (or laser None) for the image-only information
    """
    t_cam_tgt = np.atleast_2d(np.asarray(t_cam_tgt, float))
    _, J = project_leds(camera, R_cam_tgt, t_cam_tgt, np.asarray(leds_tgt, float))
    J = J.reshape(len(t_cam_tgt), -1, 6)
    F = np.einsum("nki,nkj->nij", J, J) / sigma_px**2
    if laser is not None and sigma_range_m is not None:
        _, Jr = laser_range(laser, reflector, R_cam_tgt, t_cam_tgt)
        F = F + np.einsum("ni,nj->nij", Jr, Jr) / sigma_range_m**2
    return F


def crb_covariance(*args, **kwargs) -> np.ndarray:
    """Bound covariance F^-1 (N, 6, 6); same arguments as :func:`fisher_information`.

    Rank-deficient information (fewer than 3 LEDs, degenerate geometry) gives inf on the diagonal.
    """
    F = fisher_information(*args, **kwargs)
    out = np.full_like(F, np.nan)
    cond = np.linalg.cond(F)
    good = np.isfinite(cond) & (cond < 1e14)
    out[good] = np.linalg.inv(F[good])
    out[~good] = np.diag(np.full(6, np.inf))
    return out


def pose_sigmas(cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One-sigma bounds from (N, 6, 6): position (N, 3) m in ``cam``, angles (N, 3) rad in ``cam``."""
    d = np.sqrt(np.diagonal(np.asarray(cov), axis1=-2, axis2=-1))
    return d[..., :3], d[..., 3:]


def antenna_point_covariance(
    R_cam_tgt: Rotation, t_cam_tgt: np.ndarray, cov: np.ndarray, t_tgt_ant: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Antenna reference point in ``cam`` and its covariance.

    ``p_cam_ant = t_cam_tgt + R_cam_tgt @ t_tgt_ant`` (ICD section 1); with the left perturbation
    ``d p / d t = I`` and ``d p / d theta = -[R_cam_tgt t_tgt_ant]x``.

    Returns
    -------
    p_cam_ant : (N, 3) m
    cov_p : (N, 3, 3) m^2
    """
    t_cam_tgt = np.atleast_2d(np.asarray(t_cam_tgt, float))
    Ra = R_cam_tgt.apply(np.asarray(t_tgt_ant, float)).reshape(-1, 3)
    G = np.concatenate([np.broadcast_to(np.eye(3), (len(Ra), 3, 3)), -skew(Ra)], axis=-1)  # (N,3,6)
    cov = np.asarray(cov, float).reshape(-1, 6, 6)
    return t_cam_tgt + Ra, G @ cov @ np.swapaxes(G, -1, -2)
