"""The paper's chain, eqs (1)-(5) in ICD section 1 notation, with covariance propagation.

    p_body_ant = t_body_cam + R_body_cam @ (t_cam_tgt + R_cam_tgt @ t_tgt_ant)   # eqs (1), (2), (11)
    R_body_ant = R_body_cam @ R_cam_tgt @ R_tgt_ant                               # eqs (3), (4)
    B_body     = p_body_ant2 - p_body_ant1                                        # eq (5)

Covariances: the pose covariance of :mod:`pipeline.resection` is in
``x = (t_cam_tgt, theta_cam)`` (left perturbation in ``cam``, see :mod:`pipeline.camera`).
The antenna covariance returned here is in ``(p_body_ant, phi_body)`` with the attitude error
a left perturbation in ``body``: ``R_body_ant = exp([phi_body]x) @ R_body_ant_0``.
Calibration transforms are fixed: their errors are systematic (paper section 2) and not
propagated.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import skew


def chain_to_body(
    R_body_cam: Rotation, t_body_cam, R_cam_tgt: Rotation, t_cam_tgt, R_tgt_ant: Rotation, t_tgt_ant, cov_cam_tgt=None
):
    """Antenna pose in the body frame for N frames.

    Parameters
    ----------
    R_body_cam, t_body_cam : camera mounting (calibration), Rotation and (3,) m
    R_cam_tgt, t_cam_tgt : measured target poses, Rotation of N and (N, 3) m
    R_tgt_ant, t_tgt_ant : antenna in the target frame (calibration), Rotation and (3,) m
    cov_cam_tgt : optional (N, 6, 6) in (t_cam_tgt m, theta_cam rad)

    Returns
    -------
    p_body_ant : (N, 3) m
    R_body_ant : Rotation of N
    cov_body_ant : (N, 6, 6) in (p_body_ant m, phi_body rad), or None
    """
    t_cam_tgt = np.atleast_2d(np.asarray(t_cam_tgt, float))
    t_tgt_ant = np.asarray(t_tgt_ant, float)
    r_cam = R_cam_tgt.apply(t_tgt_ant)  # R_cam_tgt @ t_tgt_ant, (N, 3)
    p_body_ant = np.asarray(t_body_cam, float) + R_body_cam.apply(t_cam_tgt + r_cam)  # eq (1)
    R_body_ant = R_body_cam * R_cam_tgt * R_tgt_ant  # eq (3)
    if cov_cam_tgt is None:
        return p_body_ant, R_body_ant, None
    M = R_body_cam.as_matrix()
    n = len(t_cam_tgt)
    J = np.zeros((n, 6, 6))
    J[:, :3, :3] = M
    J[:, :3, 3:] = -M @ skew(r_cam)  # d p / d theta: M @ (theta x r_cam)
    J[:, 3:, 3:] = M  # phi_body = R_body_cam @ theta_cam
    cov = J @ np.asarray(cov_cam_tgt, float) @ J.transpose(0, 2, 1)
    return p_body_ant, R_body_ant, cov


def baseline_body(p_body_ant1, p_body_ant2):
    """Baseline vector ``B_body = p_body_ant2 - p_body_ant1`` (eq 5), (N, 3) m."""
    return np.asarray(p_body_ant2, float) - np.asarray(p_body_ant1, float)


def length_and_roll(B_ned, cov_B_ned, heading_rad):
    """Baseline length and roll angle with one-sigma uncertainties (ICD section 5).

    ``roll = atan2(-B_down, B_cross)`` with ``B_cross`` the horizontal component perpendicular
    to the true heading, positive to the right: ``B_cross = -sin(h) B_n + cos(h) B_e``.

    Parameters
    ----------
    B_ned : (N, 3) m;  cov_B_ned : (N, 3, 3) m^2;  heading_rad : (N,) true heading

    Returns
    -------
    length_m, roll_rad, length_sigma_m, roll_sigma_rad : (N,) each
    """
    B = np.asarray(B_ned, float)
    h = np.asarray(heading_rad, float)
    length = np.linalg.norm(B, axis=-1)
    cross_dir = np.stack([-np.sin(h), np.cos(h), np.zeros_like(h)], -1)
    b_cross = np.einsum("ni,ni->n", B, cross_dir)
    b_down = B[:, 2]
    roll = np.arctan2(-b_down, b_cross)
    g_len = B / length[:, None]
    rho2 = b_cross**2 + b_down**2
    # d roll / d B = (d roll/d b_cross) * cross_dir + (d roll/d b_down) * e_down
    g_roll = (b_down / rho2)[:, None] * cross_dir
    g_roll[:, 2] += -b_cross / rho2
    var_len = np.einsum("ni,nij,nj->n", g_len, cov_B_ned, g_len)
    var_roll = np.einsum("ni,nij,nj->n", g_roll, cov_B_ned, g_roll)
    return length, roll, np.sqrt(var_len), np.sqrt(var_roll)


def height_error(length_m, roll_rad, length_sigma_m, roll_sigma_rad, look_angle_rad, slant_range_m):
    """Predicted height error from the baseline uncertainty, paper eqs (9), (10), RSS.

    sigma_h1 = r sin(theta) sigma_alpha                        (9)
    sigma_h2 = r / B tan(theta - alpha) sin(theta) sigma_B     (10)
    """
    r, th = float(slant_range_m), float(look_angle_rad)
    s_h1 = r * np.sin(th) * np.asarray(roll_sigma_rad)
    s_h2 = r / np.asarray(length_m) * np.tan(th - np.asarray(roll_rad)) * np.sin(th) * np.asarray(length_sigma_m)
    return np.hypot(s_h1, s_h2)
