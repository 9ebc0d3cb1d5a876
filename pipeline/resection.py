"""Joint maximum-likelihood pose ``T_cam_tgt`` per frame from 3 LED centres and 1 laser range.

Measurement model (ICD section 2, paper eqs 13-18 extended by the range):

    z = (u_0, v_0, u_1, v_1, u_2, v_2, range)  ~  N(h(x), diag(sigma_px^2 * 6, sigma_range_m^2))

with ``h`` from :mod:`pipeline.camera` and the pose parameter ``x = (t_cam_tgt, theta)``, theta a
left rotation perturbation in ``cam`` (``R = exp([theta]x) R0``). Covariances are in that order and
frame. The paper's eq (18) is the unweighted image-only Gauss-Newton step; here the step is the
weighted one, ``dx = (J^T W J)^-1 J^T W r``, with the range as a seventh row.

Everything is batched over N frames: the per-frame 7x6 systems are stacked and the 6x6 normal
equations are solved with a batched Cholesky written in numpy (6 vectorised column steps), which is
several times faster than ``np.linalg.solve`` on stacked 6x6 matrices. The only per-frame Python
loop is the P3P root enumeration (``cv2.solveP3P``), which the fast path skips.

Paths:

* fast path (``prior`` given for the frame): Gauss-Newton from the prior pose; accepted when it
  converged, the joint chi2 is below the range gate and the solution is within the prior gate.
* full path (no prior, or the fast path failed): all P3P roots of the 3 image points, each refined
  on image + range, and the root chosen by joint chi2 (+ distance to the prior when given). See
  ``docs/solver.md`` for why the chi2 must be compared: a wrong root reproduces the image exactly
  and can predict a range within millimetres of the true one.
"""

from __future__ import annotations

import enum
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import Camera, Laser, Reflector

__all__ = ["PoseStatus", "PoseSolution", "solve_poses", "exp_so3"]


class PoseStatus(enum.IntFlag):
    """Per-frame status bits (stored as uint8). ``OK`` (0) means none set.

    A usable pose is one without TOO_FEW_LEDS, DEGENERATE, NOT_CONVERGED (see ``valid``).
    AMBIGUOUS can combine with RANGE_MISSING / RANGE_OUTLIER.
    """

    OK = 0
    AMBIGUOUS = 1  # two distinct roots both consistent with the image, range and prior
    RANGE_MISSING = 2  # no range: pose from the image only (weaker along the line of sight)
    RANGE_OUTLIER = 4  # range rejected (> range_gate_sigma from the image solution)
    TOO_FEW_LEDS = 8  # fewer than 3 LEDs: no pose (NaN)
    NOT_CONVERGED = 16  # Gauss-Newton did not meet the tolerance in max_iter
    DEGENERATE = 32  # no P3P root in front of the camera, or singular information matrix


UNUSABLE = PoseStatus.TOO_FEW_LEDS | PoseStatus.DEGENERATE | PoseStatus.NOT_CONVERGED


@dataclass
class PoseSolution:
    """Per-frame poses. Arrays along axis 0 are frames.

    R_cam_tgt : Rotation (N); identity placeholder where there is no pose (t is NaN there)
    t_cam_tgt : (N, 3) m, target origin in ``cam``
    cov : (N, 6, 6) covariance of x = (t_cam_tgt [m], theta [rad]) in ``cam``, ``(J^T W J)^-1``
    chi2 : (N,) weighted residual sum of squares at the solution (NOT divided by dof)
    dof : (N,) degrees of freedom of chi2: 7 - 6 = 1 with range, 0 without
    n_iter : (N,) Gauss-Newton iterations of the chosen solution (fast + full path)
    status : (N,) uint8 PoseStatus bits
    n_roots : (N,) number of distinct refined P3P roots (0 when the fast path was accepted)
    """

    R_cam_tgt: Rotation
    t_cam_tgt: np.ndarray
    cov: np.ndarray
    chi2: np.ndarray
    dof: np.ndarray
    n_iter: np.ndarray
    status: np.ndarray
    n_roots: np.ndarray

    @property
    def valid(self) -> np.ndarray:
        """(N,) bool: a pose was estimated (it may still be AMBIGUOUS or range-less)."""
        return (self.status & int(UNUSABLE)) == 0


# ----------------------------------------------------------------------------- batched kernels
#
# Layout: the Gauss-Newton kernel works on "structure of arrays" (frames on the LAST axis:
# R (3, 3, n), t (3, n), J (7, 6, n)) and on chunks of frames, so every numpy operation is a
# contiguous vector operation over frames that fits in cache, and the 6x6 Cholesky is written out
# entry by entry. Stacked (n, 6, 6) np.linalg calls and einsum on (n, 7, 6) were 5-10x slower.
# The chunks run in a thread pool: numpy releases the GIL inside ufunc loops.

_CHUNK = 8192


def exp_so3(theta: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vectors (n, 3) -> rotation matrices (n, 3, 3)."""
    return np.moveaxis(_exp_soa(np.ascontiguousarray(np.asarray(theta, float).T)), -1, 0)


def _exp_soa(th: np.ndarray) -> np.ndarray:
    """Rodrigues on (3, n) -> (3, 3, n)."""
    x, y, z = th
    a2 = x * x + y * y + z * z
    a = np.sqrt(a2)
    small = a < 1e-6
    a_s = np.where(small, 1.0, a)
    s = np.where(small, 1.0 - a2 / 6.0, np.sin(a) / a_s)
    c = np.where(small, 0.5 - a2 / 24.0, (1.0 - np.cos(a)) / (a_s * a_s))
    R = np.empty((3, 3) + x.shape)
    R[0, 0] = 1.0 - c * (y * y + z * z)
    R[1, 1] = 1.0 - c * (x * x + z * z)
    R[2, 2] = 1.0 - c * (x * x + y * y)
    cxy, cxz, cyz = c * x * y, c * x * z, c * y * z
    R[0, 1], R[1, 0] = cxy - s * z, cxy + s * z
    R[0, 2], R[2, 0] = cxz + s * y, cxz - s * y
    R[1, 2], R[2, 1] = cyz - s * x, cyz + s * x
    return R


def _matmul33(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(3, 3, n) @ (3, 3, n) per frame."""
    return np.einsum("ikn,kjn->ijn", A, B)


def _angle_between(Ra: np.ndarray, Rb: np.ndarray) -> np.ndarray:
    """Rotation angle [rad] of Ra Rb^T, both (3, 3, n); accurate for small angles too."""
    D = np.einsum("ikn,jkn->ijn", Ra, Rb)
    vee = np.stack([D[2, 1] - D[1, 2], D[0, 2] - D[2, 0], D[1, 0] - D[0, 1]]) * 0.5
    return np.arctan2(np.sqrt((vee * vee).sum(0)), 0.5 * (D[0, 0] + D[1, 1] + D[2, 2] - 1.0))


def _model_soa(camera, laser, reflector, leds_tgt, R, t):
    """Predicted measurements h (7, n) and Jacobian J (7, 6, n) for R (3, 3, n), t (3, n).

    The projection part mirrors :func:`pipeline.camera.project_jacobian` and the range part
    :func:`pipeline.camera.laser_range` (same equations, ICD section 2), rewritten per entry for
    speed; ``tests/test_resection.py`` checks they agree to rounding.
    """
    n = t.shape[1]
    k1, k2, p1, p2, k3 = np.asarray(camera.distortion, float)
    has_dist = bool(np.any(np.asarray(camera.distortion) != 0))
    h = np.empty((7, n))
    J = np.empty((7, 6, n))
    # the three LEDs at once: every array below is (3 LEDs, n)
    Rp = np.einsum("ijn,kj->ikn", R, leds_tgt)  # (3 xyz, 3 LEDs, n) = R_cam_tgt @ p_tgt
    X, Y, Z = Rp[0] + t[0], Rp[1] + t[1], Rp[2] + t[2]
    iz = 1.0 / Z
    x, y = X * iz, Y * iz
    if has_dist:
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3))
        dradial = k1 + r2 * (2 * k2 + 3 * k3 * r2)
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        dxd_dx = radial + 2 * x * x * dradial + 2 * p1 * y + 6 * p2 * x
        dxd_dy = 2 * x * y * dradial + 2 * p1 * x + 2 * p2 * y
        dyd_dx = dxd_dy
        dyd_dy = radial + 2 * y * y * dradial + 6 * p1 * y + 2 * p2 * x
        fu = (camera.fx * dxd_dx, camera.fx * dxd_dy)
        fv = (camera.fy * dyd_dx, camera.fy * dyd_dy)
    else:
        xd, yd = x, y
        fu = (camera.fx, 0.0)
        fv = (0.0, camera.fy)
    h[0:6:2] = camera.fx * xd + camera.cx
    h[1:6:2] = camera.fy * yd + camera.cy
    for rows, (du_dx, du_dy) in ((slice(0, 6, 2), fu), (slice(1, 6, 2), fv)):
        ax = du_dx * iz
        ay = du_dy * iz
        az = -(ax * x + ay * y)
        J[rows, 0], J[rows, 1], J[rows, 2] = ax, ay, az
        # d p_cam / d theta = -[Rp]x  =>  row a^T (-[Rp]x) = (Rp x a)^T
        J[rows, 3] = Rp[1] * az - Rp[2] * ay
        J[rows, 4] = Rp[2] * ax - Rp[0] * az
        J[rows, 5] = Rp[0] * ay - Rp[1] * ax
    nr = np.asarray(reflector.normal, float)
    d = np.asarray(laser.direction, float)
    o = np.asarray(laser.origin, float)
    nc = R[:, 0] * nr[0] + R[:, 1] * nr[1] + R[:, 2] * nr[2]  # (3, n) n_cam
    rel = t - o[:, None]
    num = reflector.offset + (nc * rel).sum(0)
    iden = 1.0 / (nc[0] * d[0] + nc[1] * d[1] + nc[2] * d[2])
    h[6] = num * iden - laser.range_offset
    J[6, :3] = nc * iden
    c_rel = np.stack(
        [nc[1] * rel[2] - nc[2] * rel[1], nc[2] * rel[0] - nc[0] * rel[2], nc[0] * rel[1] - nc[1] * rel[0]]
    )
    c_d = np.stack([nc[1] * d[2] - nc[2] * d[1], nc[2] * d[0] - nc[0] * d[2], nc[0] * d[1] - nc[1] * d[0]])
    J[6, 3:] = c_rel * iden - (num * iden * iden) * c_d
    return h, J


def _normal_eq(Jw: np.ndarray) -> np.ndarray:
    """H = Jw^T Jw, (7, 6, n) -> (6, 6, n)."""
    H = np.empty((6, 6, Jw.shape[2]))
    for i in range(6):
        for j in range(i, 6):
            H[i, j] = H[j, i] = np.einsum("kn,kn->n", Jw[:, i], Jw[:, j])
    return H


def _chol_soa(H: np.ndarray):
    """Cholesky of (6, 6, n) -> lower L (6, 6, n) (upper part unused), ok (n,)."""
    m, n = H.shape[0], H.shape[2]
    L = np.zeros_like(H)
    ok = np.ones(n, bool)
    for j in range(m):
        s = H[j, j] - (L[j, :j] * L[j, :j]).sum(0) if j else H[j, j].copy()
        good = s > 1e-13 * np.abs(H[j, j])  # relative pivot: information numerically singular
        ok &= good
        dj = np.sqrt(np.where(good, s, 1.0))
        L[j, j] = dj
        inv = 1.0 / dj
        for i in range(j + 1, m):
            acc = H[i, j] - (L[i, :j] * L[j, :j]).sum(0) if j else H[i, j]
            L[i, j] = acc * inv
    return L, ok


def _chol_solve_soa(L: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Solve L L^T x = b; L (6, 6, n), b (6, n) or (6, k, n) (k right-hand sides)."""
    m = L.shape[0]
    y = np.array(b, dtype=float, copy=True)
    for i in range(m):  # forward, L y = b
        for k in range(i):
            y[i] -= L[i, k] * y[k]
        y[i] /= L[i, i]
    for i in range(m - 1, -1, -1):  # backward, L^T x = y
        for k in range(i + 1, m):
            y[i] -= L[k, i] * y[k]
        y[i] /= L[i, i]
    return y


def _gn_chunk(model, R, t, z, w, max_iter, tol, Rp, tp, prior_scale):
    """Gauss-Newton for one chunk in SoA layout (see _gauss_newton for the outputs)."""
    n = t.shape[1]
    R, t = R.copy(), t.copy()
    chi2 = np.full(n, np.nan)
    H_out = np.full((6, 6, n), np.nan)
    cov = np.full((6, 6, n), np.nan)
    n_iter = np.zeros(n, np.int32)
    conv = np.zeros(n, bool)
    ok = np.zeros(n, bool)
    act = np.arange(n)
    Ra, ta, za, wa = R, t, z, w
    for it in range(max_iter):
        h, J = model(Ra, ta)
        r = (za - h) * wa
        Jw = J * wa[:, None, :]
        g = np.einsum("kin,kn->in", Jw, r)
        H = _normal_eq(Jw)
        L, pd = _chol_soa(H)
        dx = _chol_solve_soa(L, g)
        dx[:, ~pd] = 0.0
        dec = (dx * g).sum(0)
        bad = ~np.isfinite(dec) | ((dx[3:] ** 2).sum(0) > 1.0)  # diverging (step > 1 rad)
        dx[:, bad] = 0.0
        Ra = _matmul33(_exp_soa(dx[3:]), Ra)
        ta = ta + dx[:3]
        done = (dec < tol) | ~pd | bad
        if it == max_iter - 1:
            done[:] = True
        if done.any():
            a = act[done]
            R[:, :, a], t[:, a] = Ra[:, :, done], ta[:, done]
            n_iter[a] = it + 1
            # the linearised decrement can exceed the residual by rounding when dof = 0
            chi2[a] = np.maximum((r[:, done] ** 2).sum(0) - np.where(bad, 0.0, dec)[done], 0.0)
            H_out[:, :, a] = H[:, :, done]
            Ld = L[:, :, done]
            cov[:, :, a] = _chol_solve_soa(Ld, np.broadcast_to(np.eye(6)[:, :, None], (6, 6, a.size)))
            conv[a] = (dec < tol)[done] & pd[done] & ~bad[done]
            ok[a] = pd[done] & ~bad[done]
        keep = ~done
        if not keep.any():
            break
        if not keep.all():
            act = act[keep]
            Ra, ta, za, wa = Ra[:, :, keep], ta[:, keep], za[:, keep], wa[:, keep]
    ptm = None
    if Rp is not None:
        dt = t - tp
        ptm = (dt * dt).sum(0) / prior_scale[0] ** 2 + _angle_between(R, Rp) ** 2 / prior_scale[1] ** 2
    return R, t, chi2, H_out, cov, n_iter, conv, ok, ptm


def _gauss_newton(model, R, t, z, w, max_iter, tol, prior=None, prior_scale=(1.0, 1.0), n_threads=2):
    """Batched Gauss-Newton on whitened residuals, AoS in and out, SoA chunks inside.

    R (n, 3, 3), t (n, 3), z (n, 7) measurements, w (n, 7) 1/sigma per row (0 = row unused);
    prior: optional (R (n, 3, 3), t (n, 3)) to evaluate the prior term at the solution.
    Returns R, t, chi2, H, cov (n, 6, 6), n_iter, converged, ok (PD information), prior_term.

    The step from x_k is always applied; at convergence (decrement dx^T H dx < tol, chi2 units)
    H and cov are those at x_k and chi2 is reduced by the decrement (the linearised value at
    x_k + dx), so convergence costs no extra model evaluation.
    """
    n = len(t)
    RS = np.ascontiguousarray(np.moveaxis(R, 0, -1))
    tS, zS, wS = (np.ascontiguousarray(a.T) for a in (t, z, w))
    RpS = tpS = None
    if prior is not None:
        RpS = np.ascontiguousarray(np.moveaxis(prior[0], 0, -1))
        tpS = np.ascontiguousarray(prior[1].T)
    bounds = [(s, min(s + _CHUNK, n)) for s in range(0, n, _CHUNK)]

    def run(b):
        s, e = b
        return _gn_chunk(
            model,
            RS[:, :, s:e],
            tS[:, s:e],
            zS[:, s:e],
            wS[:, s:e],
            max_iter,
            tol,
            None if RpS is None else RpS[:, :, s:e],
            None if tpS is None else tpS[:, s:e],
            prior_scale,
        )

    if n_threads > 1 and len(bounds) > 1:
        with ThreadPoolExecutor(n_threads) as ex:
            parts = list(ex.map(run, bounds))
    else:
        parts = [run(b) for b in bounds]
    if not parts:
        e = np.zeros((0,))
        return (
            np.zeros((0, 3, 3)),
            np.zeros((0, 3)),
            e,
            np.zeros((0, 6, 6)),
            np.zeros((0, 6, 6)),
            e.astype(int),
            e.astype(bool),
            e.astype(bool),
            None if prior is None else e,
        )
    cat = [np.concatenate([p[i] for p in parts], axis=-1) for i in range(8)]
    ptm = None if prior is None else np.concatenate([p[8] for p in parts])
    return (
        np.moveaxis(cat[0], -1, 0),
        cat[1].T,
        cat[2],
        np.moveaxis(cat[3], -1, 0),
        np.moveaxis(cat[4], -1, 0),
        cat[5],
        cat[6],
        cat[7],
        ptm,
    )


# ----------------------------------------------------------------------------- P3P enumeration


def p3p_roots(camera: Camera, leds_tgt: np.ndarray, uv_px: np.ndarray):
    """All P3P roots for n frames: (R (n, 4, 3, 3), t (n, 4, 3), valid (n, 4)).

    Points are undistorted in one vectorised cv2 call; cv2.solveP3P (Ding et al. 2023) runs per
    frame, which is acceptable because this path is only for initialisation (no prior / lost
    track); the refinement of every root afterwards is batched.
    """
    n = len(uv_px)
    R = np.tile(np.eye(3), (n, 4, 1, 1))
    t = np.zeros((n, 4, 3))
    valid = np.zeros((n, 4), bool)
    if n == 0:
        return R, t, valid
    xy = cv2.undistortPoints(
        uv_px.reshape(-1, 1, 2).astype(np.float64), camera.K, np.asarray(camera.distortion, float)
    ).reshape(n, 3, 2)
    obj = np.ascontiguousarray(leds_tgt, dtype=np.float64)
    eye = np.eye(3)
    rv = np.zeros((n, 4, 3))
    for i in range(n):
        try:
            k, rvecs, tvecs = cv2.solveP3P(obj, np.ascontiguousarray(xy[i]), eye, None, cv2.SOLVEPNP_P3P)
        except cv2.error:
            continue
        for j in range(min(k, 4)):
            rv[i, j] = np.ravel(rvecs[j])
            t[i, j] = np.ravel(tvecs[j])
            valid[i, j] = True
    R = exp_so3(rv.reshape(-1, 3)).reshape(n, 4, 3, 3)
    # keep only roots with every LED in front of the camera
    z_cam = np.einsum("nrij,kj->nrki", R, obj)[..., 2] + t[:, :, None, 2]
    valid &= np.all(z_cam > 0, axis=-1) & np.all(np.isfinite(t), axis=-1)
    return R, t, valid


# ----------------------------------------------------------------------------- public API


def solve_poses(
    camera: Camera,
    laser: Laser,
    reflector: Reflector,
    leds_tgt: np.ndarray,
    uv_px: np.ndarray,
    range_m: np.ndarray,
    *,
    sigma_px: float,
    sigma_range_m: float,
    prior: tuple[Rotation, np.ndarray] | None = None,
    max_iter: int = 20,
    max_iter_prior: int = 6,
    tol: float = 1e-8,
    range_gate_sigma: float = 4.0,
    ambiguity_dchi2: float = 9.0,
    prior_sigma: tuple[float, float] = (0.05, 0.05),
    prior_gate: float = 25.0,
    n_threads: int = 2,
) -> PoseSolution:
    """Maximum-likelihood ``T_cam_tgt`` for N frames from 3 LED pixels and one range.

    Parameters
    ----------
    camera, laser, reflector : sensor models (ICD section 2)
    leds_tgt : (3, 3) m, LED centres in ``tgt`` (row k is LED k)
    uv_px : (N, 3, 2) px, measured LED centres (u, v); NaN where an LED was not found
    range_m : (N,) m, reported laser range (``range - range_offset``, ICD section 2); NaN if missing
    sigma_px : px, standard deviation of one centre coordinate (scalar or (N,))
    sigma_range_m : m, standard deviation of the range (scalar or (N,))
    prior : optional ``(R_cam_tgt Rotation (N), t_cam_tgt (N, 3) m)``, e.g. the previous frame's
        pose; rows with NaN in t have no prior. Enables the fast path and disambiguates roots.
    max_iter : Gauss-Newton iterations per root on the full path
    max_iter_prior : Gauss-Newton iterations on the fast path before falling back to P3P
    tol : convergence threshold on the Gauss-Newton decrement ``dx^T H dx`` (chi2 units; 1e-8
        means the last step was 1e-4 sigma; the step is applied, so the error is far smaller)
    range_gate_sigma : k; the range is an outlier when the best joint chi2 (1 dof) exceeds k^2
    ambiguity_dchi2 : a distinct second root whose score (chi2 + prior term) is within this of the
        best, and whose chi2 is within the gate, makes the frame AMBIGUOUS
    prior_sigma : (m, rad) spread of the true pose about the prior (inter-frame motion); the prior
        term is ``|t - t_prior|^2 / s_t^2 + angle(R R_prior^T)^2 / s_r^2``
    prior_gate : fast-path solutions with a prior term above this go to the full path
    n_threads : worker threads for the batched Gauss-Newton (numpy releases the GIL)

    Returns
    -------
    PoseSolution
    """
    leds_tgt = np.asarray(leds_tgt, float)
    uv_px = np.asarray(uv_px, float)
    range_m = np.asarray(range_m, float)
    if leds_tgt.shape != (3, 3):
        raise ValueError(f"leds_tgt: expected shape (3, 3), got {leds_tgt.shape}")
    if uv_px.ndim != 3 or uv_px.shape[1:] != (3, 2):
        raise ValueError(f"uv_px: expected shape (N, 3, 2), got {uv_px.shape}")
    N = uv_px.shape[0]
    if range_m.shape != (N,):
        raise ValueError(f"range_m: expected shape ({N},), got {range_m.shape}")
    sig_px = np.broadcast_to(np.asarray(sigma_px, float), (N,))
    sig_r = np.broadcast_to(np.asarray(sigma_range_m, float), (N,))

    def model(R, t):
        return _model_soa(camera, laser, reflector, leds_tgt, R, t)

    have_leds = np.all(np.isfinite(uv_px.reshape(N, 6)), axis=1)
    have_range = np.isfinite(range_m)
    z = np.concatenate([uv_px.reshape(N, 6), range_m[:, None]], axis=1)
    z = np.where(np.isfinite(z), z, 0.0)
    w = np.empty((N, 7))
    w[:, :6] = (1.0 / sig_px)[:, None]
    w[:, 6] = np.where(have_range, 1.0 / sig_r, 0.0)
    ctx = dict(
        model=model,
        z=z,
        w=w,
        tol=tol,
        gate=range_gate_sigma**2,
        max_iter=max_iter,
        ambiguity_dchi2=ambiguity_dchi2,
        prior_sigma=prior_sigma,
        n_threads=n_threads,
    )

    out = dict(
        R=np.tile(np.eye(3), (N, 1, 1)),
        t=np.full((N, 3), np.nan),
        cov=np.full((N, 6, 6), np.nan),
        chi2=np.full(N, np.nan),
        n_iter=np.zeros(N, int),
        n_roots=np.zeros(N, int),
        status=np.zeros(N, np.uint8),
    )
    status = out["status"]
    status[~have_leds] |= np.uint8(PoseStatus.TOO_FEW_LEDS)
    status[have_leds & ~have_range] |= np.uint8(PoseStatus.RANGE_MISSING)

    has_prior = np.zeros(N, bool)
    Rp = tp = None
    if prior is not None:
        tp = np.asarray(prior[1], float).reshape(N, 3)
        Rp = prior[0].as_matrix().reshape(-1, 3, 3)
        if len(Rp) != N:
            raise ValueError(f"prior: expected {N} rotations, got {len(Rp)}")
        has_prior = np.all(np.isfinite(tp), axis=1)
    ctx.update(Rp=Rp, tp=tp, has_prior=has_prior, have_range=have_range)

    # ---- fast path: Gauss-Newton from the prior
    todo = have_leds.copy()
    fast = np.flatnonzero(have_leds & has_prior)
    if fast.size:
        R1, t1, c1, _, C1, it1, conv1, ok1, pt1 = _gauss_newton(
            model,
            Rp[fast],
            tp[fast],
            z[fast],
            w[fast],
            max_iter_prior,
            tol,
            prior=(Rp[fast], tp[fast]),
            prior_scale=prior_sigma,
            n_threads=n_threads,
        )
        accept = conv1 & ok1 & (c1 <= ctx["gate"]) & (pt1 <= prior_gate)
        acc = fast[accept]
        out["R"][acc], out["t"][acc], out["chi2"][acc], out["cov"][acc] = (
            R1[accept],
            t1[accept],
            c1[accept],
            C1[accept],
        )
        out["n_iter"][fast] = it1
        todo[acc] = False

    # ---- full path: every P3P root refined on image + range, then the root choice
    full = np.flatnonzero(todo)
    if full.size:
        _full_path(camera, leds_tgt, uv_px, full, ctx, out)

    dof = (have_leds & have_range & ((status & np.uint8(PoseStatus.RANGE_OUTLIER)) == 0)).astype(int)
    nopose = ~np.isfinite(out["t"][:, 0])
    out["chi2"][nopose] = np.nan
    out["cov"][nopose] = np.nan
    return PoseSolution(
        # every R is a product of Rodrigues rotations (orthonormal to rounding): no re-orthogonalisation
        R_cam_tgt=Rotation.from_matrix(out["R"], assume_valid=True),
        t_cam_tgt=out["t"],
        cov=out["cov"],
        chi2=out["chi2"],
        dof=dof,
        n_iter=out["n_iter"],
        status=status,
        n_roots=out["n_roots"],
    )


def _full_path(camera, leds_tgt, uv_px, full, ctx, out):
    """P3P enumeration, batched refinement and root choice for frames ``full`` (fills ``out``)."""
    model, z, w, tol, gate = ctx["model"], ctx["z"], ctx["w"], ctx["tol"], ctx["gate"]
    status = out["status"]
    R0, t0, valid = p3p_roots(camera, leds_tgt, uv_px[full])
    nf = full.size
    status[full[~valid.any(axis=1)]] |= np.uint8(PoseStatus.DEGENERATE)
    fi, ri = np.nonzero(valid)  # one entry per root: frame index into `full`, root index
    if fi.size == 0:
        return
    g = full[fi]  # global frame index of each root
    pri = ctx["has_prior"][g]
    prior = None
    if ctx["Rp"] is not None:
        tpg = np.where(pri[:, None], ctx["tp"][g], 0.0)
        prior = (ctx["Rp"][g], tpg)

    def refine(wmat, sel):
        return _gauss_newton(
            model,
            R0[fi[sel], ri[sel]],
            t0[fi[sel], ri[sel]],
            z[g[sel]],
            wmat,
            ctx["max_iter"],
            tol,
            prior=None if prior is None else (prior[0][sel], prior[1][sel]),
            prior_scale=ctx["prior_sigma"],
            n_threads=ctx["n_threads"],
        )

    allr = np.ones(fi.size, bool)
    R, t, chi2, H, C, it, conv, ok, ptm = refine(w[g], allr)
    score = np.where(ok, chi2, np.inf)

    # Range outlier: even the best root's joint chi2 exceeds the gate. Drop the range, refine on
    # the image alone (exact P3P fit, dof 0) and rank the roots by their range innovation
    # (r - r_pred)^2 / (sigma_r^2 + J_r C_img J_r^T) instead, so the range still picks the root.
    best = np.full(nf, np.inf)
    np.minimum.at(best, fi, score)
    outl = ctx["have_range"][full] & (best > gate) & np.isfinite(best)
    if outl.any():
        sel = outl[fi]
        w_img = w[g[sel]].copy()
        w_img[:, 6] = 0.0
        Ro, to, co, Ho, Co, ito, convo, oko, pto = refine(w_img, sel)
        h, J = model(np.ascontiguousarray(np.moveaxis(Ro, 0, -1)), np.ascontiguousarray(to.T))
        Jr = J[6].T
        var_r = np.einsum("ni,nij,nj->n", Jr, Co, Jr) + 1.0 / w[g[sel], 6] ** 2
        innov2 = (z[g[sel], 6] - h[6]) ** 2 / var_r
        R[sel], t[sel], chi2[sel], H[sel], C[sel], it[sel], conv[sel], ok[sel] = Ro, to, co, Ho, Co, ito, convo, oko
        if ptm is not None:
            ptm[sel] = pto
        score[sel] = np.where(oko, innov2, np.inf)
        status[full[outl]] |= np.uint8(PoseStatus.RANGE_OUTLIER)
    acceptable = np.isfinite(score) & (outl[fi] | (score <= gate))
    if ptm is not None:
        score = score + np.where(pri, ptm, 0.0)

    # best root per frame: sort roots by (frame, score)
    order = np.lexsort((score, fi))
    first = np.r_[True, fi[order][1:] != fi[order][:-1]]
    b = order[first]
    gb = full[fi[b]]
    out["R"][gb], out["t"][gb], out["chi2"][gb], out["cov"][gb] = R[b], t[b], chi2[b], C[b]
    out["n_iter"][gb] += it[b]
    status[gb[~conv[b]]] |= np.uint8(PoseStatus.NOT_CONVERGED)
    status[gb[~ok[b]]] |= np.uint8(PoseStatus.DEGENERATE)

    # Distinct roots: refinement can pull two P3P roots onto the same pose; a root is distinct
    # when its Mahalanobis distance (information of the best root) exceeds 1.
    best_of = np.full(nf, -1)
    best_of[fi[b]] = b
    bb = best_of[fi]
    is_best = np.arange(fi.size) == bb
    Rrel = Rotation.from_matrix(R @ np.swapaxes(R[bb], 1, 2)).as_rotvec()
    dxx = np.concatenate([t - t[bb], Rrel], axis=1)
    Hb = np.where(np.isfinite(H[bb]), H[bb], 0.0)
    d2 = np.einsum("ni,nij,nj->n", dxx, Hb, dxx)
    distinct = ~is_best & (d2 > 1.0) & np.isfinite(score)
    np.add.at(out["n_roots"], g, (distinct | is_best).astype(int))
    with np.errstate(invalid="ignore"):  # inf - inf for unusable roots -> NaN -> False
        rival = distinct & acceptable & (score - score[bb] < ctx["ambiguity_dchi2"])
    amb = np.zeros(nf, bool)
    np.logical_or.at(amb, fi, rival)
    status[full[amb]] |= np.uint8(PoseStatus.AMBIGUOUS)
