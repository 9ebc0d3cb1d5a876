"""Fixed calibration of one side (camera, laser range finder, target), ICD sections 1, 2 and 4.

The sensor models (`Camera`, `Laser`, `Reflector`) live in `pipeline.camera`; this module
groups them with the fixed transforms of one side. Reading and writing the YAML file is
in `pipeline.io.config`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import Camera, Laser, Reflector
from pipeline.errors import InputError

__all__ = ["Camera", "Laser", "Reflector", "SideCalibration", "check_beam_geometry", "MIN_BEAM_INCIDENCE_COS"]

#: Smallest accepted |n_cam . direction|: below it the beam is within ~3 deg of parallel
#: to the reflector plate and the range (ICD section 2) is ill-conditioned.
MIN_BEAM_INCIDENCE_COS = 0.05


@dataclass(frozen=True)
class SideCalibration:
    """Calibration of one side (antenna 1 or 2).

    Attributes
    ----------
    camera : Camera
        Pinhole + OpenCV distortion model (ICD section 2).
    centroid_sigma_px : float
        A priori standard deviation of one LED centre coordinate, px.
    camera_time_offset_s : float
        Added to the image stamps after conversion to GPS seconds, s (ICD section 3).
    R_body_cam : scipy.spatial.transform.Rotation
        Orientation of the camera frame in the body frame.
    t_body_cam : (3,) float64
        Camera projection centre in the body frame, m.
    laser : Laser
        Beam origin and unit direction in the camera frame, range offset and sigma, m.
    laser_time_offset_s : float
        Added to the range stamps after conversion to GPS seconds, s.
    leds_tgt : (3, 3) float64
        LED centres in the target frame, one per row, m.
    reflector : Reflector
        Reflector plate ``{p_tgt : normal . p_tgt = offset}`` in the target frame.
    R_tgt_ant : scipy.spatial.transform.Rotation
        Orientation of the antenna frame in the target frame.
    t_tgt_ant : (3,) float64
        Antenna reference point in the target frame, m.
    """

    camera: Camera
    centroid_sigma_px: float
    camera_time_offset_s: float
    R_body_cam: Rotation
    t_body_cam: np.ndarray
    laser: Laser
    laser_time_offset_s: float
    leds_tgt: np.ndarray
    reflector: Reflector
    R_tgt_ant: Rotation
    t_tgt_ant: np.ndarray


def check_beam_geometry(
    side: SideCalibration,
    R_cam_tgt: Rotation,
    *,
    name: str = "side",
    file: str = "<calibration>",
    min_cos: float = MIN_BEAM_INCIDENCE_COS,
) -> np.ndarray:
    """Check that the laser beam is not nearly parallel to the reflector plate.

    The plate orientation in the camera frame is only known once `R_cam_tgt` is
    (nominally or per frame), so this cannot be checked when the calibration is loaded.

    Parameters
    ----------
    side : SideCalibration
        Calibration of the side.
    R_cam_tgt : scipy.spatial.transform.Rotation, single or of length N
        Target orientation(s) in the camera frame.
    name : str, optional
        Side name for the message (``"ant1"``/``"ant2"``).
    file : str, optional
        File named in the error.
    min_cos : float, optional
        Threshold on ``|n_cam . direction|`` (default 0.05, ~3 deg from parallel).

    Returns
    -------
    cos_incidence : float64 array, shape () or (N,)
        ``|n_cam . direction|`` with ``n_cam = R_cam_tgt @ normal`` (ICD section 2).

    Raises
    ------
    InputError
        When any ``|n_cam . direction| < min_cos``; names ``<name>.lrf.direction`` and
        the smallest cosine.
    """
    n_cam = R_cam_tgt.apply(np.asarray(side.reflector.normal, float))
    cos = np.abs(n_cam @ np.asarray(side.laser.direction, float))
    worst = float(np.min(cos))
    if worst < min_cos:
        raise InputError(
            file,
            f"{name}.lrf.direction",
            [float(v) for v in side.laser.direction],
            f"beam nearly parallel to the reflector plate: |n_cam . direction| = {worst:.4g} "
            f"< {min_cos} (within {np.degrees(np.arcsin(min_cos)):.1f} deg of the plate)",
            fix="check lrf.direction, target.reflector.normal and the target orientation",
        )
    return cos
