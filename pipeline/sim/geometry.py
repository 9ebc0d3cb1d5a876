"""The one source of simulated geometry: camera intrinsics, LED layout, laser and target mounting.

The flight simulator (:data:`pipeline.sim.flight.DEFAULTS`), the studies
(:mod:`pipeline.studies.montecarlo`, :mod:`pipeline.studies.paper`, and through the simulator
:mod:`pipeline.studies.vibration` and the benchmarks) and the tests take their geometry from here.

* Camera: the paper's (Table 3): 1600 x 1200 px, 7.4 um pixels, 56.2 mm lens, so
  fx = fy = 56.2 / 0.0074 = 7594.59 px; principal point (874.32, 618.73); no distortion.
* LED layout :data:`LEDS_TGT` (target frame ``tgt``: x right, y down, z away from the camera,
  reflector plate z = 0): LEDs 0 and 1 0.85 m apart near the plate's top edge, LED 2 below them
  on a 0.30 m post towards the camera (z = -0.30). Not coplanar with a plane facing the camera
  (a face-on triangle shows its tilts only through second-order foreshortening, ``docs/solver.md``)
  and not mirror-symmetric: its three sides (0.85, 0.58, 0.71 m) are all different, so no
  isometry (rotation or reflection) maps the layout onto itself with the LEDs permuted
  (:func:`mirror_residual_m`: 77 mm at best). A symmetric layout has an exact twin pose for the
  LEDs' swapped identities that fits the image exactly, and for some beam geometries the range too.
* Antenna reference point :data:`T_TGT_ANT` and the laser beam :data:`LASER_ORIGIN_CAM`,
  :data:`LASER_DIRECTION_CAM` of the simulated flights; camera mounting :func:`camera_mount`.

The paper study keeps its own, named replication target (:data:`PAPER_LEDS_TGT`,
:data:`PAPER_T_TGT_ANT`): the paper's section 4 states LEDs 0.8 m apart in X, and that study's
tables and its depth sweep are about that target. It is nearly isosceles (LED 0 is 0.808 m and
0.813 m from LEDs 1 and 2; :func:`mirror_residual_m` 3.7 mm), i.e. close to mirror-symmetric
about the plane through LED 0 that bisects LEDs 1-2; ``docs/paper.md`` says so.

The arrays here are shared objects, not copies (the studies use them as they are): never modify
one in place (copy it first, as ``pipeline.studies.paper.depth_sweep`` does). They are not made
read-only because scipy's rotations refuse read-only input.
"""

from __future__ import annotations

import itertools

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import Camera, Laser, Reflector

__all__ = [
    "CAMERA",
    "camera",
    "LEDS_TGT",
    "LEDS_FLAT_TGT",
    "REFLECTOR_NORMAL_TGT",
    "REFLECTOR_OFFSET_M",
    "reflector",
    "T_TGT_ANT",
    "TARGET_DISTANCE_M",
    "LASER_ORIGIN_CAM",
    "LASER_DIRECTION_CAM",
    "camera_mount",
    "aimed_laser",
    "PAPER_LEDS_TGT",
    "PAPER_LEDS_FLAT_TGT",
    "PAPER_T_TGT_ANT",
    "mirror_residual_m",
]


def _array(a) -> np.ndarray:
    return np.array(a, float)


#: Camera intrinsics (the paper's camera, Table 3): keys as in the calibration's ``camera``
#: block and the simulator's ``camera`` scenario keys.
CAMERA = {
    "width": 1600,
    "height": 1200,
    "fx": 7594.59,
    "fy": 7594.59,
    "cx": 874.32,
    "cy": 618.73,
    "distortion": (0.0, 0.0, 0.0, 0.0, 0.0),
}

#: THE LED layout, m in ``tgt`` (one LED a row). Not mirror-symmetric, not flat.
LEDS_TGT = _array([[-0.4, -0.15, 0.0], [0.45, -0.1, 0.0], [0.1, 0.25, -0.3]])
#: The same triangle flattened onto the plate (z = 0, facing the camera): for the comparison of
#: a face-on layout only (its tilts are nearly unobservable), never a target to build.
LEDS_FLAT_TGT = _array(np.column_stack([LEDS_TGT[:, :2], np.zeros(3)]))

#: Reflector plate ``{p : n . p = offset}`` in ``tgt``: the plane z = 0, normal towards the camera.
REFLECTOR_NORMAL_TGT = _array([0.0, 0.0, -1.0])
REFLECTOR_OFFSET_M = 0.0

#: Antenna reference point in ``tgt``, m: 0.15 m behind the plate.
T_TGT_ANT = _array([0.05, 0.35, 0.15])

#: Camera to target distance of the simulated flights and the studies, m.
TARGET_DISTANCE_M = 8.0

#: Laser range finder beam origin in ``cam``, m, beside the lens.
LASER_ORIGIN_CAM = _array([0.06, 0.02, 0.0])
#: The simulated flights' beam direction in ``cam`` (unit): along the optical axis, tilted
#: 4 mrad up so that it meets the plate near the target origin at 8 m.
LASER_DIRECTION_CAM = _array(np.array([0.0, -0.004, 1.0]) / np.linalg.norm([0.0, -0.004, 1.0]))


def camera(distortion=None) -> Camera:
    """The paper's camera (:data:`CAMERA`); ``distortion`` replaces the (zero) OpenCV coefficients."""
    c = CAMERA
    d = np.asarray(c["distortion"] if distortion is None else distortion, float)
    return Camera(int(c["width"]), int(c["height"]), float(c["fx"]), float(c["fy"]), float(c["cx"]), float(c["cy"]), d)


def reflector() -> Reflector:
    """The reflector plate z_tgt = 0 facing the camera."""
    return Reflector(REFLECTOR_NORMAL_TGT, REFLECTOR_OFFSET_M)


def aimed_laser(R_cam_tgt: Rotation, t_cam_tgt, aim_tgt, sigma_m: float, range_offset: float = 0.0) -> Laser:
    """Laser from :data:`LASER_ORIGIN_CAM` aimed at the point ``aim_tgt`` of the target at the pose."""
    d = R_cam_tgt.apply(np.asarray(aim_tgt, float)) + np.asarray(t_cam_tgt, float) - LASER_ORIGIN_CAM
    return Laser(LASER_ORIGIN_CAM, d / np.linalg.norm(d), float(range_offset), float(sigma_m))


def camera_mount(side: str):
    """``(R_body_cam, t_body_cam)`` of a simulated side: the camera in the fuselage looking out
    along its wing (camera z along body -y for ``ant1``, +y for ``ant2``); image down = body down."""
    z = np.array([0.0, -1.0, 0.0]) if side == "ant1" else np.array([0.0, 1.0, 0.0])
    y = np.array([0.0, 0.0, 1.0])
    x = np.cross(y, z)
    R_body_cam = Rotation.from_matrix(np.column_stack([x, y, z]))
    t_body_cam = np.array([0.8, -0.3, 0.4]) if side == "ant1" else np.array([0.8, 0.3, 0.4])
    return R_body_cam, t_body_cam


# ------------------------------------------------------------------ paper replication target

#: The paper study's target (``pipeline.studies.paper``, ``docs/paper.md``), m in ``tgt``: LEDs 0
#: and 1 0.80 m apart in X as the paper states, LED 1 0.05 m proud and 0.10 m lower, LED 2 on a
#: 0.40 m post towards the camera. Nearly isosceles (see the module docstring).
PAPER_LEDS_TGT = _array([[-0.40, -0.20, 0.00], [0.40, -0.10, -0.05], [0.08, 0.32, -0.40]])
#: Its flat counterpart (z = 0): the face-on comparison of the paper study.
PAPER_LEDS_FLAT_TGT = _array(np.column_stack([PAPER_LEDS_TGT[:, :2], np.zeros(3)]))
#: The paper study's antenna reference point, m in ``tgt``: 0.15 m behind the plate, 0.05 m
#: below its origin (the paper measures antenna centres).
PAPER_T_TGT_ANT = _array([0.0, 0.05, 0.15])


def mirror_residual_m(leds_tgt) -> float:
    """How far a layout is from having a symmetry that permutes its LEDs, m.

    For every permutation of the LEDs other than the identity, the least-squares isometry
    (rotation or reflection, about the centroid: orthogonal Procrustes) of the layout onto the
    permuted layout; returns the smallest RMS residual. 0 for a layout with a mirror symmetry
    (an isosceles triangle: the reflection that swaps two LEDs) or a rotational one (equilateral).
    Every 3-point layout is mapped onto itself by the reflection through its own plane with the
    LEDs in place; that one is the identity permutation and says nothing about LED identities.
    """
    P = np.asarray(leds_tgt, float)
    A = P - P.mean(axis=0)
    best = np.inf
    for perm in itertools.permutations(range(len(P))):
        if perm == tuple(range(len(P))):
            continue
        B = A[list(perm)]
        U, _, Vt = np.linalg.svd(B.T @ A)
        Q = U @ Vt  # orthogonal (det +-1) minimising |A Q^T - B|
        best = min(best, float(np.sqrt(np.mean(np.sum((A @ Q.T - B) ** 2, axis=1)))))
    return best
