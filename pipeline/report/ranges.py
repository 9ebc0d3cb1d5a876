"""The laser range against the pose solved from the images and the range (frames.h5 rows)."""

from __future__ import annotations

import numpy as np


def range_residuals(c: dict, ok, cal):
    """Measured minus predicted range (from the solved pose) of a block's frames with a pose:
    (selected rows, residual m, sigma m, range used, standardised residual) or None."""
    from scipy.spatial.transform import Rotation

    from pipeline.camera import laser_range
    from pipeline.resection import PoseStatus

    sel = ok & np.isfinite(c["range_m"]) & np.all(np.isfinite(c["q_cam_tgt"]), axis=1)
    if not sel.any():
        return None
    R = Rotation.from_quat(c["q_cam_tgt"][sel])
    pred, J = laser_range(cal.laser, cal.reflector, R, c["t_cam_tgt"][sel])
    res = c["range_m"][sel] - pred
    sig = c["range_sigma_m"][sel] if "range_sigma_m" in c else np.full(res.size, cal.laser.sigma)
    sig = np.where(np.isfinite(sig) & (sig > 0), sig, cal.laser.sigma)
    st = c["status"][sel] if "status" in c else np.zeros(res.size, np.uint8)
    used = (st & int(PoseStatus.RANGE_MISSING | PoseStatus.RANGE_OUTLIER)) == 0
    # Post-fit residual of an observation used in the fit: var = sigma^2 - J C J^T (the fit
    # absorbs part of the noise); its standardised value is N(0, 1) if the sigmas are right.
    z = np.full(res.size, np.nan)
    if "cov_cam_tgt" in c:
        C = c["cov_cam_tgt"][sel]
        var = sig**2 - np.einsum("ni,nij,nj->n", J, C, J)
        good = used & np.isfinite(var) & (var > 1e-6 * sig**2)
        z[good] = res[good] / np.sqrt(var[good])
    return sel, res, sig, used, z
