"""The laser range against the pose solved from the images and the range (frames.h5 rows).

Each frame's pose is the weighted least-squares fit of 7 observations (3 LED centres, u and v,
and the range) to 6 pose parameters (`pipeline.resection`), with covariance
``C = (J^T W J)^-1`` (``cov_cam_tgt``). The range residual ``r = range - h(x_hat)``, with
``h`` the range the solved pose predicts (`pipeline.camera.laser_range`, gradient ``j``), has

* for a range used in the fit: ``var r = sigma^2 (1 - h_lev)``, ``h_lev = j C j^T / sigma^2``
  the leverage of the range in the fit (the fit absorbs that fraction of its noise; near 1 when
  the range fixes the depth far better than the image does);
* for a range not used (rejected as an outlier; the pose is the image's alone, independent of
  it): ``var r = sigma^2 + j C j^T`` (the innovation).

Standardised by its own sigma the residual is N(0, 1) when the a priori sigmas (the LRF's and
the calibration's ``centroid_sigma``) are right. With the range used there is 1 degree of freedom
and the squared standardised residual *is* the fit's chi2 (the residual vector has one direction),
so its RMS is ``sqrt(mean chi2)`` of those frames: below 1, the sigmas are pessimistic (bright
LEDs centre better than a ``centroid_sigma`` written for dimmer ones), above 1 optimistic.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class RangeResiduals:
    """Range residuals of a block's frames with a pose and a finite range (rows ``sel``)."""

    sel: np.ndarray  # (n,) bool over the block: the rows below
    res: np.ndarray  # measured - predicted range [m]
    sigma: np.ndarray  # LRF sigma of the range [m]
    used: np.ndarray  # the range was in the fit (no RANGE_MISSING, RANGE_OUTLIER)
    leverage: np.ndarray  # j C j^T / sigma^2 (NaN without a covariance)
    sd: np.ndarray  # the residual's own sigma [m]: sigma sqrt(1 - leverage) used, else
    # sqrt(sigma^2 + j C j^T) (NaN where not defined)
    z: np.ndarray  # res / sd


def range_residuals(c: dict, ok, cal) -> RangeResiduals | None:
    """The range residuals of one block of frames.h5 columns ``c`` (rows ``ok`` have a pose),
    with the side's calibration ``cal`` (laser, reflector); None if no row has a range."""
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
    lev = np.full(res.size, np.nan)
    if "cov_cam_tgt" in c:
        lev = np.einsum("ni,nij,nj->n", J, c["cov_cam_tgt"][sel], J) / sig**2
    with np.errstate(invalid="ignore"):
        # used: a leverage within rounding of 1 leaves no residual to standardise
        var = np.where(used, np.where(1.0 - lev > 1e-6, sig**2 * (1.0 - lev), np.nan), sig**2 * (1.0 + lev))
    sd = np.sqrt(var)
    return RangeResiduals(sel, res, sig, used, lev, sd, res / sd)
