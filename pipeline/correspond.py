"""Which detected spot is LED 0, 1, 2: gated Hungarian with a predicted pose, else triple search.

Detected spots include glints (reflections) and may lack occluded LEDs. Two modes:

(a) predicted pose given (previous frame): project the LEDs, cost = squared pixel distance (or the
    Mahalanobis distance when the predicted pose covariance is given), gate, and assign with the
    Hungarian algorithm (scipy.optimize.linear_sum_assignment). LEDs without a spot in the gate
    stay unassigned (NaN).
(b) no prior: every ordered triple of 3 of the M spots (M <= ~8: <= 336 triples) is pruned by the
    target geometry (pixel side lengths at the measured range: foreshortening can only shorten a
    side, by at most cos(max_tilt)), the survivors are solved in one batched call of
    :func:`pipeline.resection.solve_poses`, and the triple with the lowest joint chi2 (range
    included) is kept if it passes the range gate.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import Camera, Laser, Reflector, project_leds
from pipeline.resection import PoseStatus, solve_poses

__all__ = ["Correspondence", "assign_with_prior", "assign_without_prior"]

_BIG = 1e12


@dataclass
class Correspondence:
    """uv_px (3, 2) px per LED (NaN unassigned); index (3,) spot index per LED (-1 unassigned);
    n_rejected: spots not assigned to any LED; ambiguous: another assignment was nearly as good;
    chi2: joint chi2 of the chosen triple (mode b; NaN in mode a)."""

    uv_px: np.ndarray
    index: np.ndarray
    n_rejected: int
    ambiguous: bool
    chi2: float = np.nan


def assign_with_prior(
    camera: Camera,
    leds_tgt: np.ndarray,
    spots_uv_px: np.ndarray,
    R_cam_tgt: Rotation,
    t_cam_tgt: np.ndarray,
    *,
    gate_px: float = 8.0,
    pose_cov: np.ndarray | None = None,
    sigma_px: float = 0.05,
    gate_chi2: float = 13.8,
) -> Correspondence:
    """Mode (a): predicted pose -> gated Hungarian assignment.

    Parameters
    ----------
    leds_tgt : (3, 3) m; spots_uv_px : (M, 2) px detected spot centres
    R_cam_tgt, t_cam_tgt (3,) m : predicted pose (single)
    gate_px : pixel radius gate, used when pose_cov is None
    pose_cov : optional (6, 6) predicted pose covariance (x = (t, theta), left, cam); then the gate is
        the Mahalanobis distance with S = J P J^T + sigma_px^2 I, threshold gate_chi2 (chi2(2) 0.999)
    """
    spots = np.asarray(spots_uv_px, float).reshape(-1, 2)
    uv_pred, J = project_leds(camera, R_cam_tgt, np.asarray(t_cam_tgt, float).reshape(1, 3), leds_tgt)
    uv_pred, J = uv_pred[0], J[0]
    d = spots[None, :, :] - uv_pred[:, None, :]  # (3, M, 2)
    if pose_cov is None:
        cost = np.sum(d * d, -1)
        limit = gate_px**2
    else:
        S = J @ pose_cov @ np.swapaxes(J, 1, 2) + sigma_px**2 * np.eye(2)  # (3, 2, 2)
        cost = np.einsum("kmi,kij,kmj->km", d, np.linalg.inv(S), d)
        limit = gate_chi2
    cost = np.where(np.isfinite(cost), cost, _BIG)
    gated = np.where(cost <= limit, cost, _BIG)
    index = np.full(3, -1)
    if spots.shape[0]:
        # imported here, not at the top: scipy.optimize is ~0.1 s of the start of every job that
        # imports this module through the measurement engine without assigning (chain_frames),
        # and job starts lie on the DAG's critical path
        from scipy.optimize import linear_sum_assignment

        rows, cols = linear_sum_assignment(gated)
        for k, m in zip(rows, cols):
            if gated[k, m] < _BIG:
                index[k] = m
    uv = np.full((3, 2), np.nan)
    uv[index >= 0] = spots[index[index >= 0]]
    # ambiguous: an LED has a second spot in its gate, or a spot sits in two LEDs' gates
    in_gate = cost <= limit
    ambiguous = bool(np.any(in_gate.sum(1) > 1) or np.any(in_gate.sum(0) > 1))
    return Correspondence(uv, index, int(spots.shape[0] - np.count_nonzero(index >= 0)), ambiguous)


def _candidate_triples(camera, leds_tgt, spots, range_m, max_tilt_rad, margin):
    """Ordered triples (T, 3) of spot indices whose side lengths fit the target at the range."""
    M = spots.shape[0]
    trip = np.array(list(itertools.permutations(range(M), 3)), int).reshape(-1, 3)
    if trip.size == 0 or not np.isfinite(range_m):
        return trip
    f = max(camera.fx, camera.fy)
    ext = np.max(np.linalg.norm(leds_tgt - leds_tgt.mean(0), axis=1))
    z_near, z_far = max(range_m - 2 * ext, 0.1), range_m + 2 * ext
    keep = np.ones(len(trip), bool)
    for a, b in ((0, 1), (1, 2), (0, 2)):
        L = np.linalg.norm(leds_tgt[a] - leds_tgt[b])
        dpx = np.linalg.norm(spots[trip[:, a]] - spots[trip[:, b]], axis=1)
        keep &= dpx <= f * L / z_near * (1 + margin)
        keep &= dpx >= f * L * np.cos(max_tilt_rad) / z_far * (1 - margin)
    return trip[keep]


def assign_without_prior(
    camera: Camera,
    laser: Laser,
    reflector: Reflector,
    leds_tgt: np.ndarray,
    spots_uv_px: np.ndarray,
    range_m: float,
    *,
    sigma_px: float,
    sigma_range_m: float,
    max_tilt_rad: float = np.radians(60.0),
    margin: float = 0.1,
    range_gate_sigma: float = 4.0,
    ambiguity_dchi2: float = 9.0,
    nominal_R_cam_tgt: Rotation | None = None,
    nominal_tol_rad: float = 0.3,
) -> Correspondence:
    """Mode (b): search the ordered triples of spots, keep the best joint chi2 (range included).

    Needs the range (1 dof is what separates a glint triple, whose P3P fit of the image is exact,
    from the LEDs) and all 3 LEDs visible; otherwise nothing is assigned. A triple is ambiguous when
    another (different) triple or P3P root is within ``ambiguity_dchi2``.
    """
    spots = np.asarray(spots_uv_px, float).reshape(-1, 2)
    spots_ok = np.all(np.isfinite(spots), axis=1)
    idx_ok = np.flatnonzero(spots_ok)
    none = Correspondence(np.full((3, 2), np.nan), np.full(3, -1), int(spots.shape[0]), False)
    if idx_ok.size < 3 or not np.isfinite(range_m):
        return none
    trip = _candidate_triples(camera, leds_tgt, spots[idx_ok], range_m, max_tilt_rad, margin)
    if len(trip) == 0:
        return none
    trip = idx_ok[trip]
    sol = solve_poses(
        camera,
        laser,
        reflector,
        leds_tgt,
        spots[trip],
        np.full(len(trip), range_m),
        sigma_px=sigma_px,
        sigma_range_m=sigma_range_m,
    )
    bad = PoseStatus.TOO_FEW_LEDS | PoseStatus.DEGENERATE | PoseStatus.NOT_CONVERGED | PoseStatus.RANGE_OUTLIER
    usable = (sol.status & np.uint8(bad)) == 0
    # plausibility: the plate must face the camera within max_tilt (glint triples often fit the
    # image exactly and the range by chance with a wildly tilted pose), and, when the mounting
    # orientation is roughly known, the rotation must be within nominal_tol_rad of it
    n_cam = sol.R_cam_tgt.apply(np.asarray(reflector.normal, float))
    los = sol.t_cam_tgt / np.linalg.norm(sol.t_cam_tgt, axis=1, keepdims=True)
    usable &= np.abs(np.einsum("ni,ni->n", n_cam, los)) >= np.cos(max_tilt_rad)
    if nominal_R_cam_tgt is not None:
        usable &= (sol.R_cam_tgt * nominal_R_cam_tgt.inv()).magnitude() <= nominal_tol_rad
    if not usable.any():
        return none
    chi2 = np.where(usable, sol.chi2, np.inf)
    order = np.argsort(chi2)
    best = order[0]
    if chi2[best] > range_gate_sigma**2:
        return none
    ambiguous = bool(sol.status[best] & PoseStatus.AMBIGUOUS) or (
        len(order) > 1 and chi2[order[1]] - chi2[best] < ambiguity_dchi2
    )
    index = trip[best].copy()
    return Correspondence(spots[index], index, int(spots.shape[0] - 3), ambiguous, float(chi2[best]))
