"""Continuous-time estimate of one side's target motion: every frame and every laser reading
fused over time by a Kalman / Rauch-Tung-Striebel smoother (issue 11, ``docs/solver.md``).

State: the target pose in ``cam`` as the 6-vector ``y = (t_cam_tgt - t_nom, log(R_cam_tgt R_nom^T))``
(the order and the left perturbation of :mod:`pipeline.camera`), a continuous-time process.

Measurements, each at its own (offset-corrected) time:

* **frames**: the image-only information of each frame, separated from the range the per-frame
  solve fused. At the per-frame solution ``x_i`` the LED Jacobian ``J_i`` (6 x 6: 3 LEDs, 2
  coordinates) is recomputed (:func:`pipeline.camera.project_leds`) and the image-only pose is
  ``y_i + J_i^-1 (uv_i - h(x_i))`` with covariance ``s_i^2 (J_i^T J_i)^-1`` (``s_i`` the frame's
  centroid sigma). No range enters it, so nothing is counted twice.
* **laser readings**: ``r_k = g(y(t_k)) + n``, ``g`` = :func:`pipeline.camera.laser_range`,
  linearised around a reference trajectory (a cubic spline through the per-frame poses): the
  pseudo-measurement ``r_k - g(y_ref) + j y_ref = j y(t_k) + n``.

Decoupling. With ``C`` the image-only covariance at the nominal pose and ``j`` the laser Jacobian
there, ``w = M y``, ``M = Q^T L^-1`` (``C = L L^T``, ``Q`` orthogonal with first column along
``L^T j^T``), makes every frame's noise ``s_i^2 I`` in ``w`` (to the pose's change of the Jacobian
over the flight, ~0.3 %) and makes the laser measure ``w_0`` alone (``j y = a w_0``). The six
channels are then independent scalar problems with one shared time line, solved together (arrays
batched over channels). The laser Jacobian's change along the flight times the reference's error
(< 1e-6 m) is neglected.

Motion model, per channel: a random constant (the offset from the nominal pose, no process
noise), an Ornstein-Uhlenbeck term (slow motion) and one damped resonator driven by white noise
per wing mode found in the data,

    q'' + 2 zeta w q' + w^2 q = noise,      stationary variance var (so that the process noise
                                             gives the honest growth of the sigma between
                                             measurements and across gaps)

The mode frequencies come from the frames (iterative prewhitening: the strongest periodogram peak
of all channels, its frequency refined by least squares, fitted and removed, until no peak is
significant); each channel's mode variances from the least-squares amplitudes; the dampings and
the OU term by maximum likelihood (the Kalman filter's innovations) on a stretch of the flight,
where both may reach zero process noise: the process noise of a component is proportional to its
variance (``2 var / tau``, ``4 zeta w var``), so for the offset and a mode of hundreds of sigmas
any floor on it would be a random walk comparable with what the measurements leave, and the
sigmas too large.

Output: the smoothed state, its covariance and the covariance with the next knot at the *knots*
(the frame times, and laser readings where no frame is near). Between two knots the state is the
model's conditional given both (exact for a linear Gauss-Markov model, Barfoot et al. 2014),
which includes the uncertainty of the motion between measurements. :class:`SmoothedSampler`
evaluates it at any time inside the measured span (never outside).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

from pipeline.camera import laser_range, project_leds

log = logging.getLogger(__name__)

#: fewer usable frames than this on a side: no motion model, the side falls back to per-frame
MIN_FRAMES = 20
#: shortest measured span to fit a motion model on, s
MIN_SPAN_S = 0.2
#: at most this many wing modes per side
MAX_MODES = 8
#: modes are sought up to this fraction of the frame rate (Nyquist is 0.5)
MAX_MODE_FRACTION = 0.46
#: false-alarm probability of a mode over the whole periodogram
MODE_FALSE_ALARM = 1e-6
#: the motion model is fitted on at most this long a stretch of frames, s
FIT_SPAN_S = 12.0
#: smoothing windows (bounded memory): knots of [a, a + WINDOW_S) from the events of
#: [a - OVERLAP_S, a + WINDOW_S + OVERLAP_S)
WINDOW_S = 60.0
OVERLAP_S = 5.0
#: a laser reading with no frame within this many median frame intervals is a knot
KNOT_GAP_FRAMES = 1.0
#: outlier gates on the smoothed residuals: laser (sigmas), frames (chi2 with 6 dof)
RANGE_GATE_SIGMA = 4.0
FRAME_GATE_CHI2 = 40.0
#: damping bounds of the resonators: zero is a mode the data show to be coherent (no process
#: noise; any floor is ``4 zeta w var`` of it, a random walk for a mode of hundreds of sigmas)
ZETA_MIN, ZETA_MAX = 0.0, 0.5


#: the guard of issue 21 (until the smoother knows when its model is wrong): a side whose
#: smoother rejected more than this share of its frames or of its laser readings as outliers is
#: interpolated per frame instead (the gates delete what the model cannot explain; on a model
#: that fits, chi2(6) > 40 rejects 5e-7 of the frames and |z| > 4 6e-5 of the readings)
GUARD_MAX_REJECTED_SHARE = 0.01


class FitError(RuntimeError):
    """The motion model could not be fitted (too few frames, no usable data): fall back."""


# --------------------------------------------------------------------------- the model


@dataclass
class MotionModel:
    """One side's motion model: channel basis and, per channel, OU + resonators.

    R_nom, t_nom : nominal pose (the chart's origin); M (6, 6): ``w = M y``; M_inv = M^-1;
    laser_gain : ``a`` in ``j y = a w_0``; freqs_hz (K,) mode frequencies (shared by the channels);
    zeta (6, K), var (6, K): damping and stationary variance of each mode in each channel (w units^2);
    ou_var (6,), ou_tau_s (6,): the OU term of each channel; offset_var (6,): prior variance of
    each channel's offset (a random constant, :func:`offset_prior_var`).
    """

    R_nom: Rotation
    t_nom: np.ndarray
    M: np.ndarray
    M_inv: np.ndarray
    laser_gain: float
    freqs_hz: np.ndarray
    zeta: np.ndarray
    var: np.ndarray
    ou_var: np.ndarray
    ou_tau_s: np.ndarray
    offset_var: np.ndarray
    info: dict = field(default_factory=dict)

    @property
    def n_state(self) -> int:
        return 2 * (1 + len(self.freqs_hz))

    def params(self):
        """(ou_var, ou_tau, freqs, zeta, var) broadcastable over a leading batch of channels."""
        return self.ou_var, self.ou_tau_s, self.freqs_hz, self.zeta, self.var


def h_vector(n_modes: int) -> np.ndarray:
    """The channel's position from its state: the first entry of every 2 x 2 block.

    State of a channel: block 0 = (offset + OU term, offset), the offset a random constant, so
    that the position stays the first entry of every block; block k = resonator k as (q, q'/w)."""
    h = np.zeros(2 * (1 + n_modes))
    h[0::2] = 1.0
    return h


def _distinct(a, b):
    """The distinct pairs (U, 2) of two (B,) parameter arrays and the index (B,) of each member's."""
    u, i = np.unique(np.stack([np.asarray(a, float), np.asarray(b, float)], 1), axis=0, return_inverse=True)
    return u, i.ravel()


def transition_blocks(dt, ou_var, ou_tau, freqs, zeta, var, batch_first: bool = False):
    """Transition and process noise over ``dt`` as 2 x 2 blocks, batch last.

    dt : (E,) s; ou_var, ou_tau : (B,); freqs : (K,); zeta, var : (B, K)
    Returns F, Q : (E, K + 1, 2, 2, B) (``batch_first``: (E, B, K + 1, 2, 2), contiguous).
    Block 0 is (p, c) = (offset + OU term, offset): ``p' = e p + (1 - e) c``, the process noise on
    p alone. Resonator states are (q, q'/w), so that the stationary
    covariance of each resonator is ``var I`` and ``Q = var (I - F F^T)``, written out so that it
    keeps its digits for tiny damping.
    """
    dt = np.asarray(dt, float)[:, None]
    ou_var, ou_tau = np.asarray(ou_var, float), np.asarray(ou_tau, float)
    zeta = np.asarray(zeta, float).reshape(ou_var.size, -1)
    var = np.asarray(var, float).reshape(ou_var.size, -1)
    E, B, K = dt.shape[0], ou_var.shape[0], len(freqs)
    if batch_first:
        F = np.zeros((E, B, K + 1, 2, 2))
        Q = np.zeros((E, B, K + 1, 2, 2))
        Fv, Qv = np.moveaxis(F, 1, -1), np.moveaxis(Q, 1, -1)  # views in the (E, K1, 2, 2, B) order
    else:
        F = Fv = np.zeros((E, K + 1, 2, 2, B))
        Q = Qv = np.zeros((E, K + 1, 2, 2, B))
    F, Q, F_out, Q_out = Fv, Qv, F, Q
    # each block from the distinct parameters of the batch only (a fit's candidates share most
    # of them; exp, cos, sin cost ~20 ns a value here), the same numbers as for every member
    ou_u, ou_i = _distinct(ou_var, ou_tau)
    ou_var_u, ou_tau_u = ou_u[None, :, 0], ou_u[None, :, 1]
    F[:, 0, 0, 0] = np.exp(-dt / ou_tau_u)[:, ou_i]
    F[:, 0, 0, 1] = -np.expm1(-dt / ou_tau_u)[:, ou_i]
    F[:, 0, 1, 1] = 1.0
    Q[:, 0, 0, 0] = (ou_var_u * -np.expm1(-2.0 * dt / ou_tau_u))[:, ou_i]
    for k, f in enumerate(freqs):
        w = 2 * np.pi * f
        mode_u, mode_i = _distinct(zeta[:, k], var[:, k])
        z = mode_u[None, :, 0]
        a = z * w
        wd = w * np.sqrt(1.0 - z * z)
        e = np.exp(-a * dt)
        c, s = np.cos(wd * dt), np.sin(wd * dt)
        r = a / wd
        F[:, k + 1, 0, 0] = (e * (c + r * s))[:, mode_i]
        F[:, k + 1, 0, 1] = (e * (w / wd) * s)[:, mode_i]
        F[:, k + 1, 1, 0] = (-e * (w / wd) * s)[:, mode_i]
        F[:, k + 1, 1, 1] = (e * (c - r * s))[:, mode_i]
        # F F^T = e^2 [[1 + 2rcs + 2r^2 s^2, -2 (w/wd) r s^2], [., 1 - 2rcs + 2r^2 s^2]]
        v = mode_u[None, :, 1]
        one_m_e2 = -np.expm1(-2 * a * dt)
        e2 = e * e
        Q[:, k + 1, 0, 0] = (v * (one_m_e2 - e2 * (2 * r * c * s + 2 * r * r * s * s)))[:, mode_i]
        Q[:, k + 1, 1, 1] = (v * (one_m_e2 - e2 * (-2 * r * c * s + 2 * r * r * s * s)))[:, mode_i]
        Q[:, k + 1, 0, 1] = Q[:, k + 1, 1, 0] = (v * 2 * e2 * (w / wd) * r * s * s)[:, mode_i]
    return F_out, Q_out


def band(F, Q):
    """Blocks (E, K1, 2, 2, B) as the arrays :func:`_predict` uses: d = F[i, i], o = F[i, partner(i)]
    and the block of Q, each (E, K1, 2, B) (Q: (E, K1, 2, 2, B))."""
    d = np.stack([F[:, :, 0, 0], F[:, :, 1, 1]], 2)
    o = np.stack([F[:, :, 0, 1], F[:, :, 1, 0]], 2)
    return d, o, Q


def _block_diagonal(P):
    """Writable view (K1, 2, 2, B) of the diagonal blocks of P (K1, 2, K1, 2, B), C-contiguous."""
    s = P.strides
    return np.lib.stride_tricks.as_strided(
        P, shape=(P.shape[0], 2, 2, P.shape[-1]), strides=(s[0] + s[2], s[1], s[3], s[4])
    )


def dense(blocks) -> np.ndarray:
    """Block-diagonal matrices (..., n, n) from 2 x 2 blocks (..., K + 1, 2, 2) (batch not last)."""
    nb = blocks.shape[-3]
    out = np.zeros(blocks.shape[:-3] + (2 * nb, 2 * nb))
    for k in range(nb):
        out[..., 2 * k : 2 * k + 2, 2 * k : 2 * k + 2] = blocks[..., k, :, :]
    return out


def transition(dt, ou_var, ou_tau, freqs, zeta, var):
    """:func:`transition_blocks` as dense matrices, batch first: Phi, Q (E, B, n, n)."""
    F, Q = transition_blocks(dt, ou_var, ou_tau, freqs, zeta, var)
    return dense(np.moveaxis(F, -1, 1)), dense(np.moveaxis(Q, -1, 1))


def stationary_cov(ou_var, var, offset_var) -> np.ndarray:
    """The prior P_0 as (K + 1, 2, K + 1, 2, B): block 0 ``[[ou_var + offset_var, offset_var],
    [offset_var, offset_var]]`` (p = offset + OU, c = offset), then diag(var_1, var_1, ...)."""
    ou_var = np.asarray(ou_var, float)
    var = np.asarray(var, float).reshape(ou_var.size, -1)
    offset_var = np.broadcast_to(np.asarray(offset_var, float), ou_var.shape)
    B, K = var.shape
    d = np.concatenate([(ou_var + offset_var)[:, None], offset_var[:, None], np.repeat(var, 2, axis=1)], axis=1)
    n = d.shape[1]
    P = np.zeros((n, n, B))
    P[np.arange(n), np.arange(n)] = d.T
    P[0, 1] = P[1, 0] = offset_var
    return P.reshape(K + 1, 2, K + 1, 2, B)


#: the offset's prior variance in multiples of the frames' mean square about the nominal pose
#: (+ 1 for a channel that hardly moves): diffuse, so that the offset is the data's alone
OFFSET_PRIOR_FACTOR = 10.0


def offset_prior_var(w_frame) -> np.ndarray:
    """(6,) prior variance of each channel's offset from the nominal pose (w = 0): the nominal
    pose is the mean of the per-frame poses, so no window of the flight sits further from it
    than the frames themselves do; :data:`OFFSET_PRIOR_FACTOR` times their mean square about it
    (w units^2)."""
    w = np.asarray(w_frame, float)
    return OFFSET_PRIOR_FACTOR * (np.mean(w * w, axis=0) + 1.0)


# --------------------------------------------------------------------------- measurements


@dataclass
class SideData:
    """One side's measurements in the channel basis, on one time line.

    t_frame_s (N,), w_frame (N, 6), s2_frame (N,) noise variance of every channel;
    t_laser_s (L,), w_laser (L,) channel-0 values, s2_laser (L,).
    """

    t_frame_s: np.ndarray
    w_frame: np.ndarray
    s2_frame: np.ndarray
    t_laser_s: np.ndarray
    w_laser: np.ndarray
    s2_laser: np.ndarray


def pose_to_y(R: Rotation, t, R_nom: Rotation, t_nom) -> np.ndarray:
    """(N, 6) chart coordinates of poses: ``(t - t_nom, log(R R_nom^T))``."""
    return np.concatenate([np.asarray(t, float) - t_nom, (R * R_nom.inv()).as_rotvec()], axis=-1)


def y_to_pose(y, R_nom: Rotation, t_nom):
    """Inverse of :func:`pose_to_y`: (Rotation, t (N, 3))."""
    y = np.atleast_2d(y)
    return Rotation.from_rotvec(y[:, 3:]) * R_nom, t_nom + y[:, :3]


def image_only_poses(cal, uv_px, R_cam_tgt: Rotation, t_cam_tgt, sigma_px):
    """Image-only poses and covariances of frames, from the per-frame (image + range) solutions.

    One Gauss-Newton step on the LED centres alone from the per-frame solution (exact to first
    order: the image has 6 measurements for 6 unknowns): ``dx = J^-1 (uv - h(x))``.

    Parameters
    ----------
    cal : SideCalibration; uv_px (N, 3, 2); R_cam_tgt Rotation of N, t_cam_tgt (N, 3) m;
    sigma_px (N,) centroid sigma of each frame.

    Returns
    -------
    R_img Rotation of N, t_img (N, 3) m, cov_img (N, 6, 6) in (t m, theta_cam rad)
    """
    uv_hat, J = project_leds(cal.camera, R_cam_tgt, t_cam_tgt, cal.leds_tgt)
    n = len(t_cam_tgt)
    J = J.reshape(n, 6, 6)
    e = (np.asarray(uv_px, float) - uv_hat).reshape(n, 6)
    dx = np.linalg.solve(J, e[:, :, None])[:, :, 0]
    Jinv = np.linalg.inv(J)
    cov = (np.asarray(sigma_px, float) ** 2)[:, None, None] * (Jinv @ np.swapaxes(Jinv, 1, 2))
    return Rotation.from_rotvec(dx[:, 3:]) * R_cam_tgt, np.asarray(t_cam_tgt, float) + dx[:, :3], cov


def channel_basis(cal, R_nom: Rotation, t_nom):
    """``M`` (6, 6), ``M^-1`` and the laser gain ``a`` at the nominal pose (module docstring)."""
    _, J = project_leds(cal.camera, R_nom, t_nom[None], cal.leds_tgt)
    J = J.reshape(6, 6)
    C = float(cal.centroid_sigma_px) ** 2 * np.linalg.inv(J.T @ J)
    L = np.linalg.cholesky(C)
    _, j = laser_range(cal.laser, cal.reflector, R_nom, t_nom[None])
    g = L.T @ j[0]
    Q, _ = np.linalg.qr(np.column_stack([g, np.eye(6)]))
    Q = Q[:, :6]
    if Q[:, 0] @ g < 0:
        Q[:, 0] *= -1
    M = Q.T @ np.linalg.inv(L)
    M_inv = L @ Q
    return M, M_inv, float(np.linalg.norm(g)), j[0]


# --------------------------------------------------------------------------- modes


def _ls_fit(t, Y, wts, freqs):
    """Weighted least squares of a mean + sinusoids at ``freqs`` per channel.

    t (N,), Y (N, C), wts (N,) -> coefficients (C, 1 + 2K), model (N, C)."""
    cols = [np.ones_like(t)]
    for f in freqs:
        cols += [np.cos(2 * np.pi * f * t), np.sin(2 * np.pi * f * t)]
    A = np.column_stack(cols)
    sw = np.sqrt(wts)[:, None]
    coef, *_ = np.linalg.lstsq(A * sw, Y * sw, rcond=None)
    return coef.T, A @ coef


def _power(t, R, wts, f):
    """Reduction of the weighted chi2 of residuals R (N, C) by one sinusoid at f (summed over C)."""
    A = np.column_stack([np.cos(2 * np.pi * f * t), np.sin(2 * np.pi * f * t)]) * np.sqrt(wts)[:, None]
    Rw = R * np.sqrt(wts)[:, None]
    coef, *_ = np.linalg.lstsq(A, Rw, rcond=None)
    return float(np.sum((A @ coef) ** 2))


def find_modes(t_s, W, s2, max_modes: int = MAX_MODES, f_max_hz: float | None = None):
    """Wing-mode frequencies in frame series by iterative prewhitening.

    t_s (N,) frame times, W (N, C) channel values, s2 (N,) noise variances. Each round: the
    periodogram of the residual (FFT on the frame grid, missing frames zero), summed over the
    channels normalised by their noise; its highest peak, if significant (false alarm
    :data:`MODE_FALSE_ALARM` over the periodogram), is refined by golden-section search of the
    least-squares power on the true times; then all modes are fitted again jointly.

    Returns freqs_hz (K,), coef (C, 1 + 2K) of the final joint fit.
    """
    from scipy.special import gammainccinv

    t = np.asarray(t_s, float)
    t = t - t[0]
    W = np.asarray(W, float)
    wts = 1.0 / np.asarray(s2, float)
    dt = float(np.median(np.diff(t)))
    span = t[-1]
    f_min = 2.0 / span
    f_max = MAX_MODE_FRACTION / dt if f_max_hz is None else f_max_hz
    k = np.rint(t / dt).astype(np.int64)
    nfft = 1 << int(np.ceil(np.log2(4 * (k[-1] + 1))))
    freq = np.fft.rfftfreq(nfft, dt)
    band = (freq >= f_min) & (freq <= f_max)
    n_bins = max(int(band.sum() * dt * span / 4), 1)  # independent frequencies in the band
    C = W.shape[1]
    thresh = float(gammainccinv(C, MODE_FALSE_ALARM / n_bins))  # summed chi2(2)/2 of C channels
    freqs: list[float] = []
    coef, model = _ls_fit(t, W, wts, freqs)
    for _ in range(max_modes):
        R = (W - model) * np.sqrt(wts)[:, None]
        grid = np.zeros((nfft, C))
        np.add.at(grid, k, R)
        P = np.abs(np.fft.rfft(grid, axis=0)) ** 2 / len(t)
        Ps = P.sum(1)
        Ps[~band] = 0.0
        i = int(np.argmax(Ps))
        if Ps[i] < thresh:
            break
        # refine on the true times: golden section on +-1 bin
        lo, hi = freq[i] - 1.0 / (nfft * dt), freq[i] + 1.0 / (nfft * dt)
        Rr = W - model
        g = (np.sqrt(5) - 1) / 2
        a, b = lo, hi
        c, d = b - g * (b - a), a + g * (b - a)
        pc, pd = _power(t, Rr, wts, c), _power(t, Rr, wts, d)
        for _ in range(40):
            if pc > pd:
                b, d, pd = d, c, pc
                c = b - g * (b - a)
                pc = _power(t, Rr, wts, c)
            else:
                a, c, pc = c, d, pd
                d = a + g * (b - a)
                pd = _power(t, Rr, wts, d)
        f_new = 0.5 * (a + b)
        if any(abs(f_new - f) < 0.5 / span for f in freqs):
            break  # the same mode again: what is left of it is not another mode
        freqs.append(f_new)
        freqs = _refine_freqs(t, W, wts, freqs)
        coef, model = _ls_fit(t, W, wts, freqs)
    order = np.argsort(freqs)
    freqs = np.asarray(freqs, float)[order]
    coef, _ = _ls_fit(t, W, wts, freqs)
    return freqs, coef


def _refine_freqs(t, W, wts, freqs, rounds: int = 2):
    """Each frequency refined (golden section) with the other modes fitted and removed."""
    freqs = list(freqs)
    span = t[-1]
    g = (np.sqrt(5) - 1) / 2
    for _ in range(rounds):
        for m in range(len(freqs)):
            others = freqs[:m] + freqs[m + 1 :]

            def pw(f):
                _, model = _ls_fit(t, W, wts, others + [f])
                return -float(np.sum(wts[:, None] * (W - model) ** 2))

            a, b = freqs[m] - 0.25 / span, freqs[m] + 0.25 / span
            c, d = b - g * (b - a), a + g * (b - a)
            pc, pd = pw(c), pw(d)
            for _ in range(30):
                if pc > pd:
                    b, d, pd = d, c, pc
                    c = b - g * (b - a)
                    pc = pw(c)
                else:
                    a, c, pc = c, d, pd
                    d = a + g * (b - a)
                    pd = pw(d)
            freqs[m] = 0.5 * (a + b)
    return freqs


# --------------------------------------------------------------------------- Kalman / RTS


@dataclass
class Events:
    """The time line of one stretch: frames and laser readings in time order.

    t_s (E,), z (E, C) values (NaN where a channel has no measurement), r (E,) noise variance,
    is_frame (E,), index (E,) row in the frame or laser arrays."""

    t_s: np.ndarray
    z: np.ndarray
    r: np.ndarray
    is_frame: np.ndarray
    index: np.ndarray


def make_events(data: SideData, t_lo=-np.inf, t_hi=np.inf, use_frame=None, use_laser=None) -> Events:
    """Events of ``data`` with times in [t_lo, t_hi), optionally masked."""
    C = data.w_frame.shape[1]
    fm = (data.t_frame_s >= t_lo) & (data.t_frame_s < t_hi)
    lm = (data.t_laser_s >= t_lo) & (data.t_laser_s < t_hi)
    if use_frame is not None:
        fm &= use_frame
    if use_laser is not None:
        lm &= use_laser
    fi, li = np.flatnonzero(fm), np.flatnonzero(lm)
    zl = np.full((li.size, C), np.nan)
    zl[:, 0] = data.w_laser[li]
    t = np.concatenate([data.t_frame_s[fi], data.t_laser_s[li]])
    z = np.concatenate([data.w_frame[fi], zl])
    r = np.concatenate([data.s2_frame[fi], data.s2_laser[li]])
    is_frame = np.concatenate([np.ones(fi.size, bool), np.zeros(li.size, bool)])
    index = np.concatenate([fi, li])
    o = np.lexsort((~is_frame, t))  # by time, a frame before a reading at the same time
    return Events(t[o], z[o], r[o], is_frame[o], index[o])


_BLOCK = 512  # events whose transitions are computed at once


def _predict(x, P, d, o, Q, P_diag):
    """One transition of x (K1, 2, B) and, in place, P (K1, 2, K1, 2, B; ``P_diag`` its
    :func:`_block_diagonal` view) by the band form (:func:`band`) of a block-diagonal F:
    ``F P F^T + Q`` as products with the diagonal and partner entries, the partner rows and
    columns being reversed views."""
    x = d * x + o * x[:, ::-1]
    FP = d[:, :, None, None] * P + o[:, :, None, None] * P[:, ::-1]
    np.multiply(FP, d[None, None], out=P)
    P += FP[:, :, :, ::-1] * o[None, None]
    P_diag += Q
    return x


def _update(x, P, z, r, gain):
    """Scalar measurement ``z`` (B,) of every member's position with noise variance ``r``; ``gain``
    (B,) is 1 where the member is measured, 0 where not. P is updated in place. Returns x, S,
    innovation."""
    PH = P[:, :, :, 0].sum(2)  # P h, (K1, 2, B)
    S = PH[:, 0].sum(0) + r
    inn = z - x[:, 0].sum(0)
    Kg = PH * (gain / S)
    x = x + Kg * inn
    P -= Kg[:, :, None, None] * PH[None, None]
    return x, S, inn


#: parameter sets at most for which :func:`kalman_loglik` runs in time chunks (larger batches
#: already fill numpy's arrays: the chunks' extra work would cost more than the calls they save)
LOGLIK_CHUNK_MAX_BATCH = 12


def kalman_loglik(
    ev: Events, ou_var, ou_tau, freqs, zeta, var, offset_var, channels, innovations: bool = False, n_chunks=None
):
    """Log-likelihood (B,) of the events under B parameter sets; set b models channel
    ``channels[b]`` (its values ``ev.z[:, channels[b]]``; NaN: not measured). Arrays are
    batch-last ("structure of arrays") and the block-diagonal transitions are applied blockwise:
    stacked small matmuls were 10x slower; the per-event cost is mostly numpy's call overhead,
    so every parameter set and channel goes through one pass, and a small batch (at most
    :data:`LOGLIK_CHUNK_MAX_BATCH` sets) runs in time chunks batched together as in
    :func:`rts_smooth` (the filter from each chunk's entry state, :func:`chunk_entries`).
    ou_var, ou_tau, offset_var (B,), zeta, var (B, K). ``innovations``: also return the
    innovations and their variances (E, B) (NaN where not measured)."""
    B = len(channels)
    K = len(freqs)
    z = ev.z[:, channels]
    meas = np.isfinite(z)
    gain = meas.astype(float)
    z = np.where(meas, z, 0.0)
    any_meas = meas.any(axis=1)
    r = ev.r
    x = np.zeros((K + 1, 2, B))
    P = stationary_cov(ou_var, var, offset_var)
    P_diag = _block_diagonal(P)
    E = len(ev.t_s)
    S_all = np.ones((E, B))
    inn_all = np.zeros((E, B))
    dts = np.diff(ev.t_s, prepend=ev.t_s[0])
    if n_chunks is None:
        n_chunks = default_chunks(E) if B <= LOGLIK_CHUNK_MAX_BATCH else 1
    if n_chunks > 1 and E:
        grid = chunk_grid(np.zeros(E, bool), n_chunks)
        L, Bc = grid.shape
        d, o, Q = band(*transition_blocks(dts, ou_var, ou_tau, freqs, zeta, var))
        d, o, Q, z, gain, r = (
            on_grid(a_, grid, v_)
            for a_, v_ in ((d, 1.0), (o, 0.0), (Q, 0.0), (z, 0.0), (gain, 0.0), (np.repeat(r[:, None], B, 1), 1.0))
        )
        n = 2 * (K + 1)
        x_in, P_in = chunk_entries(d, o, Q, z, r, gain, np.zeros((B, n)), np.moveaxis(P.reshape(n, n, B), -1, 0))
        x = np.ascontiguousarray(np.moveaxis(x_in, (0, 1), (-2, -1))).reshape(K + 1, 2, Bc * B)
        P = np.ascontiguousarray(np.moveaxis(P_in, (0, 1), (-2, -1))).reshape(K + 1, 2, K + 1, 2, Bc * B)
        P_diag = _block_diagonal(P)
        S_g, inn_g = np.empty((L, Bc * B)), np.empty((L, Bc * B))
        for s in range(L):
            x = _predict(x, P, d[s], o[s], Q[s], P_diag)
            x, S_g[s], inn_g[s] = _update(x, P, z[s], r[s], gain[s])
        real = grid < E
        S_all[grid[real]] = S_g.reshape(L, Bc, B)[real]
        inn_all[grid[real]] = inn_g.reshape(L, Bc, B)[real]
    else:
        for a in range(0, E, _BLOCK):
            d, o, Q = band(*transition_blocks(dts[a : a + _BLOCK], ou_var, ou_tau, freqs, zeta, var))
            for e in range(d.shape[0]):
                i = a + e
                x = _predict(x, P, d[e], o[e], Q[e], P_diag)
                if any_meas[i]:
                    x, S_all[i], inn_all[i] = _update(x, P, z[i], r[i], gain[i])
    ll = -0.5 * np.sum(np.where(meas, np.log(2 * np.pi * S_all) + inn_all**2 / S_all, 0.0), axis=0)
    if innovations:
        return ll, np.where(meas, inn_all, np.nan), np.where(meas, S_all, np.nan)
    return ll


@dataclass
class Knots:
    """Smoothed states at the knots of one side, channels batched.

    t_s (K,), mean (K, C, n), cov (K, C, n, n), cross (K, C, n, n) = Cov(x_k, x_{k+1}) (the last
    row is zero), is_frame (K,)."""

    t_s: np.ndarray
    mean: np.ndarray
    cov: np.ndarray
    cross: np.ndarray
    is_frame: np.ndarray

    @classmethod
    def concat(cls, parts):
        parts = list(parts)
        return cls(
            *(np.concatenate([getattr(p, f) for p in parts]) for f in ("t_s", "mean", "cov", "cross", "is_frame"))
        )

    def __len__(self):
        return int(self.t_s.size)


#: time chunks of :func:`rts_smooth`: about sqrt(events / CHUNK_EVENTS_PER_ROOT) of them, none
#: shorter than CHUNK_MIN_EVENTS (a step's numpy call overhead against the work of its batched
#: arrays, measured: docs/performance.md)
CHUNK_MIN_EVENTS = 64
CHUNK_EVENTS_PER_ROOT = 4.0


def chunk_starts(knot_mask, n_chunks: int) -> np.ndarray:
    """Starts (B,) of about ``n_chunks`` near-equal chunks of the event line for :func:`rts_smooth`.

    A chunk starts right after a knot (or before the first knot, or after the last), so that it
    ends at a knot: the backward pass's running cross covariance with the next knot then starts
    every chunk as the chunk's last smoothed covariance, which the chunk combination gives."""
    knot_mask = np.asarray(knot_mask, bool)
    E = knot_mask.size
    kn = np.flatnonzero(knot_mask)
    allowed = np.ones(E, bool)
    if kn.size:
        allowed[kn[0] + 1 : kn[-1] + 1] = False
        allowed[kn[:-1] + 1] = True
    cand = np.flatnonzero(allowed)
    targets = np.floor(np.arange(max(int(n_chunks), 1)) * E / max(int(n_chunks), 1)).astype(np.int64)
    return np.unique(cand[np.clip(np.searchsorted(cand, targets), 0, cand.size - 1)])


def _filter_elements(d, o, Q, z, r, gain, P_shape):
    """Each chunk's element of the associative filtering operator (Sarkka & Garcia-Fernandez,
    "Temporal parallelization of Bayesian smoothers", IEEE TAC 66, 2021) from the chunk's events
    in order: the Kalman filter of the chunk's states *given* the state ``x0`` before it,
    ``x | x0 ~ N(A x0 + b, C)``, and the likelihood of its measurements as a function of ``x0``,
    ``exp(-x0^T J x0 / 2 + eta^T x0)``.

    Per event: predict ``A <- F A``, ``b <- F b``, ``C <- F C F^T + Q``; update with the
    innovation ``e = z - h b`` of variance ``S = h C h^T + r`` and the gain ``k = C h^T / S``:
    ``A <- A - k (h A)``, ``b <- b + k e``, ``C <- C - k h C``, ``J <- J + (h A)^T (h A) / S``,
    ``eta <- eta + (h A)^T e / S`` (with ``h A`` before the update). Arrays batch last
    (:func:`_predict`'s band form); ``d, o`` (L, K1, 2, B), ``Q`` (L, K1, 2, 2, B), ``z, r,
    gain`` (L, B). Returns A, b, C, J, eta ((K1, 2, K1, 2, B) or (K1, 2, B))."""
    K1, B = P_shape[0], P_shape[-1]
    A = np.zeros(P_shape)
    _block_diagonal(A)[...] = np.eye(2)[None, :, :, None]
    b = np.zeros((K1, 2, B))
    C = np.zeros(P_shape)
    C_diag = _block_diagonal(C)
    J = np.zeros(P_shape)
    eta = np.zeros((K1, 2, B))
    for s in range(d.shape[0]):
        ds, os_ = d[s][:, :, None, None], o[s][:, :, None, None]
        A = ds * A + os_ * A[:, ::-1]
        b = _predict(b, C, d[s], o[s], Q[s], C_diag)
        PH = C[:, :, :, 0].sum(2)
        S = PH[:, 0].sum(0) + r[s]
        g = gain[s] / S
        v = A[:, 0].sum(0)  # h A, (K1, 2, B)
        e = z[s] - b[:, 0].sum(0)
        k = PH * g
        A -= k[:, :, None, None] * v[None, None]
        b = b + k * e
        C -= k[:, :, None, None] * PH[None, None]
        J += (g * v)[:, :, None, None] * v[None, None]
        eta += v * (g * e)
    return A, b, C, J, eta


def default_chunks(E: int) -> int:
    """The number of time chunks for ``E`` events (:data:`CHUNK_EVENTS_PER_ROOT`, :data:`CHUNK_MIN_EVENTS`)."""
    return int(np.clip(np.rint(np.sqrt(E / CHUNK_EVENTS_PER_ROOT)), 1, max(E // CHUNK_MIN_EVENTS, 1)))


def chunk_grid(knot_mask, n_chunks: int) -> np.ndarray:
    """The event index (L, B) of every step of every chunk (:func:`chunk_starts`), ``E`` (an
    identity event) where a chunk shorter than the longest is padded at its end."""
    E = np.asarray(knot_mask).size
    starts = chunk_starts(knot_mask, n_chunks)
    lens = np.diff(np.append(starts, E))
    step = np.arange(int(lens.max()))[:, None]
    return np.where(step < lens[None, :], starts[None, :] + step, E)


def on_grid(a, grid, pad_value: float) -> np.ndarray:
    """Per-event arrays (E, ..., N) on the chunk grid (L, B) as (L, ..., B * N), batch (chunk,
    member) last; the padding events get ``pad_value``."""
    a = np.concatenate([a, np.full((1,) + a.shape[1:], pad_value)])
    g = np.moveaxis(a[grid], 1, -2)
    return np.ascontiguousarray(g).reshape(g.shape[:-2] + (-1,))


def chunk_entries(d, o, Q, z, r, gain, x0, P0):
    """The filtered state before every chunk: ``x0`` (N, n), ``P0`` (N, n, n) before the first;
    before each later one the combination of the state before the previous chunk with that
    chunk's element (:func:`_filter_elements`; Sarkka & Garcia-Fernandez 2021): with ``N(m, P)``
    before it, ``N(A (I + P J)^-1 (m + P eta) + b, A (I + P J)^-1 P A^T + C)`` after it.
    Arguments on the chunk grid (:func:`on_grid`, band form). Returns x_in (B, N, n), P_in
    (B, N, n, n)."""
    N, n = x0.shape
    K1 = n // 2
    Bc = d.shape[-1] // N
    x_in = np.zeros((Bc, N, n))
    P_in = np.empty((Bc, N, n, n))
    x_in[0], P_in[0] = x0, P0
    if Bc == 1:
        return x_in, P_in
    A, b, Cc, J, eta = (
        np.moveaxis(a.reshape((n,) * ((a.ndim - 1) // 2) + (Bc, N)), (-2, -1), (0, 1))
        for a in _filter_elements(d, o, Q, z, r, gain, (K1, 2, K1, 2, Bc * N))
    )
    eye = np.eye(n)
    for c in range(1, Bc):
        m, P = x_in[c - 1], P_in[c - 1]
        rhs = np.concatenate([(m + (P @ eta[c - 1][..., None])[..., 0])[..., None], P], -1)
        X = np.linalg.solve(eye + P @ J[c - 1], rhs)  # (I + P J)^-1 (m + P eta), (I + P J)^-1 P
        x_in[c] = (A[c - 1] @ X[..., :1])[..., 0] + b[c - 1]
        Pn = A[c - 1] @ X[..., 1:] @ np.swapaxes(A[c - 1], 1, 2) + Cc[c - 1]
        P_in[c] = 0.5 * (Pn + np.swapaxes(Pn, 1, 2))
    return x_in, P_in


def rts_smooth(ev: Events, model: MotionModel, knot_mask, n_chunks: int | None = None):
    """Kalman filter + Rauch-Tung-Striebel smoother of all channels over the events.

    Returns Knots at the events of ``knot_mask`` and the smoothed residuals (E, C) with their
    variances (for the outlier gates; NaN where a channel is not measured). The channels are
    independent, so each is smoothed on the events that measure it and the knots only: the laser
    measures channel 0 alone, and for channels 1-5 a reading between two frames is a prediction
    step that the exact transition over the whole interval replaces (``Phi(a + b) = Phi(b)
    Phi(a)``, ``Q(a + b) = Phi(b) Q(a) Phi(b)^T + Q(b)``; the process is stationary, so starting
    a line later at the same prior changes nothing). The channels sharing one event line are
    batched (:func:`smooth_line`): with lasers at 5x the frame rate, 3.3x less work."""
    E, C = ev.z.shape
    knot_mask = np.asarray(knot_mask, bool)
    need = np.isfinite(ev.z) | knot_mask[:, None]
    lines: dict = {}
    for c in range(C):
        lines.setdefault(need[:, c].tobytes(), []).append(c)
    if len(lines) == 1:
        return smooth_line(ev, model, knot_mask, n_chunks)
    kn = np.flatnonzero(knot_mask)
    n = model.n_state
    mean, cov, cross = np.empty((kn.size, C, n)), np.empty((kn.size, C, n, n)), np.empty((kn.size, C, n, n))
    res, res_var = np.full((E, C), np.nan), np.full((E, C), np.nan)
    for ch in lines.values():
        sel = np.flatnonzero(need[:, ch[0]])
        sub = Events(ev.t_s[sel], ev.z[sel][:, ch], ev.r[sel], ev.is_frame[sel], ev.index[sel])
        part = replace(
            model,
            zeta=model.zeta[ch],
            var=model.var[ch],
            ou_var=model.ou_var[ch],
            ou_tau_s=model.ou_tau_s[ch],
            offset_var=model.offset_var[ch],
        )
        k, r_, v_ = smooth_line(sub, part, knot_mask[sel], n_chunks)
        mean[:, ch], cov[:, ch], cross[:, ch] = k.mean, k.cov, k.cross
        res[np.ix_(sel, ch)] = np.where(np.isfinite(sub.z), r_, np.nan)
        res_var[np.ix_(sel, ch)] = np.where(np.isfinite(sub.z), v_, np.nan)
    return Knots(ev.t_s[kn], mean, cov, cross, ev.is_frame[kn]), res, res_var


def smooth_line(ev: Events, model: MotionModel, knot_mask, n_chunks: int | None = None):
    """Kalman filter + Rauch-Tung-Striebel smoother of the channels of ``ev`` (the parameters of
    ``model`` one per channel) over one event line, in time chunks batched together
    (:func:`rts_smooth`'s results, residuals at every event).

    The same estimator as the sequential filter and smoother,
    to rounding (``tests/test_smoother.py`` holds it against a textbook sequential
    implementation), organised so that numpy's per-call overhead on the small per-event arrays
    is paid once per chunk step instead of once per event (the associative filtering and
    smoothing elements of Sarkka & Garcia-Fernandez 2021, :func:`_filter_elements`, with
    sequential chunks as the leaves of the scan):

    1. the event line is cut into about ``n_chunks`` chunks (:func:`chunk_starts`, each padded
       to one length with identity events); every chunk's filtering element
       (:func:`_filter_elements`) is computed at once, batched over the chunks;
    2. the elements are combined in order (one small step per chunk): with the filtered
       ``N(m, P)`` before a chunk, the one after it is ``N(A (I + P J)^-1 (m + P eta) + b,
       A (I + P J)^-1 P A^T + C)``;
    3. the Kalman filter is run in every chunk from that state, batched over the chunks; per
       event it keeps the smoother gain into it ``G = P_f F^T P_p^-1`` (of the previous event),
       ``g = x_f - G x_p`` and ``L = P_f - G F P_f``, so that the RTS step is the affine map
       ``x_s <- G x_s + g``, ``P_s <- G P_s G^T + L``;
    4. the backward pass on the same two levels: each chunk's composed map (``E = G_a ... G_b``
       and the accumulated ``g``, ``L``: their smoothing elements) batched, combined from the last chunk (the
       smoothed state at every chunk's end), then every chunk from its end, keeping the knots
       and, with the running ``Cov(x_k, x_m) = G_k+1 ... G_m P_s,m`` back to the previous knot,
       each knot's cross covariance with the next.

    ``n_chunks``: default about sqrt(E / :data:`CHUNK_EVENTS_PER_ROOT`), one chunk below
    2 :data:`CHUNK_MIN_EVENTS` events.
    """
    C = ev.z.shape[1]
    K = len(model.freqs_hz)
    K1, n = K + 1, 2 * (K + 1)
    E = len(ev.t_s)
    kn = np.flatnonzero(knot_mask)
    Kn = kn.size
    k_cross = np.zeros((Kn, C, n, n))
    if E == 0:
        empty = np.full((0, C), np.nan)
        return Knots(ev.t_s[kn], np.empty((0, C, n)), np.empty((0, C, n, n)), k_cross, ev.is_frame[kn]), empty, empty
    grid = chunk_grid(knot_mask, default_chunks(E) if n_chunks is None else n_chunks)
    L, Bc = grid.shape
    B = Bc * C
    pad = grid == E
    d, o, Q = band(*transition_blocks(np.diff(ev.t_s, prepend=ev.t_s[0]), *model.params()))
    meas = np.isfinite(ev.z)
    d, o, Q, z, gain, r = (
        on_grid(a_, grid, v_)
        for a_, v_ in (
            (d, 1.0),
            (o, 0.0),
            (Q, 0.0),
            (np.where(meas, ev.z, 0.0), 0.0),
            (meas.astype(float), 0.0),
            (np.repeat(ev.r[:, None], C, 1), 1.0),
        )
    )
    eye = np.eye(n)
    # 1-2: the filtered state before each chunk (chunk 0: the prior)
    P0 = np.moveaxis(stationary_cov(model.ou_var, model.var, model.offset_var).reshape(n, n, C), -1, 0)
    x_in, P_in = chunk_entries(d, o, Q, z, r, gain, np.zeros((C, n)), P0)
    # 3: the filter in every chunk (batch last: the band form of F); the RTS maps (batch first)
    x = np.ascontiguousarray(np.moveaxis(x_in, (0, 1), (-2, -1))).reshape(K1, 2, B)
    P = np.ascontiguousarray(np.moveaxis(P_in, (0, 1), (-2, -1))).reshape(K1, 2, K1, 2, B)
    G = np.empty((L, B, n, n))
    Lm = np.empty((L, B, n, n))
    g = np.empty((L, B, n))
    for s in range(L):
        FP = d[s][:, :, None, None] * P + o[s][:, :, None, None] * P[:, ::-1]  # F P_f (previous event)
        Pp = FP * d[s][None, None] + FP[:, :, :, ::-1] * o[s][None, None]
        _block_diagonal(Pp)[...] += Q[s]
        xp = d[s] * x + o[s] * x[:, ::-1]
        FP_b = np.moveaxis(FP.reshape(n, n, B), -1, 0)
        Gt = np.linalg.solve(np.moveaxis(Pp.reshape(n, n, B), -1, 0), FP_b)  # G^T = P_p^-1 F P_f
        G[s] = np.swapaxes(Gt, 1, 2)
        L_s = np.moveaxis(P.reshape(n, n, B), -1, 0) - G[s] @ FP_b
        Lm[s] = 0.5 * (L_s + np.swapaxes(L_s, 1, 2))
        g[s] = np.moveaxis(x.reshape(n, B), -1, 0) - (G[s] @ np.moveaxis(xp.reshape(n, B), -1, 0)[..., None])[..., 0]
        # the update with the event's measurement (:func:`_update`)
        PH = Pp[:, :, :, 0].sum(2)
        S = PH[:, 0].sum(0) + r[s]
        k = PH * (gain[s] / S)
        x = xp + k * (z[s] - xp[:, 0].sum(0))
        Pp -= k[:, :, None, None] * PH[None, None]
        P = 0.5 * (Pp + Pp.transpose(2, 3, 0, 1, 4))
    padB = np.repeat(pad, C, axis=1)
    G[padB], Lm[padB], g[padB] = eye, 0.0, 0.0
    # 4: the smoothed state at every chunk's end (the last: the filtered one), then every chunk
    x_end = np.empty((Bc, C, n))
    P_end = np.empty((Bc, C, n, n))
    x_end[-1] = np.moveaxis(x.reshape(n, Bc, C)[:, -1], 0, -1)
    P_end[-1] = np.moveaxis(P.reshape(n, n, Bc, C)[:, :, -1], -1, 0)
    if Bc > 1:
        Em = np.broadcast_to(eye, (B, n, n)).copy()
        La = np.zeros((B, n, n))
        ga = np.zeros((B, n))
        for s in range(L - 1, -1, -1):
            Em = G[s] @ Em
            La = G[s] @ La @ np.swapaxes(G[s], 1, 2) + Lm[s]
            ga = (G[s] @ ga[..., None])[..., 0] + g[s]
        Em, La, ga = (a_.reshape((Bc, C) + a_.shape[1:]) for a_ in (Em, La, ga))
        for c in range(Bc - 2, -1, -1):
            x_end[c] = (Em[c + 1] @ x_end[c + 1][..., None])[..., 0] + ga[c + 1]
            Pn = Em[c + 1] @ P_end[c + 1] @ np.swapaxes(Em[c + 1], 1, 2) + La[c + 1]
            P_end[c] = 0.5 * (Pn + np.swapaxes(Pn, 1, 2))
    knot_e = np.append(np.asarray(knot_mask, bool), False)
    kpos_e = np.append(np.cumsum(knot_mask) - 1, -1)
    is_knot, kpos = knot_e[grid], kpos_e[grid]
    prev = np.where(pad | (grid == 0), E, grid - 1)
    prev_knot, prev_kpos = knot_e[prev], kpos_e[prev]
    k_mean = np.empty((Kn, C, n))
    k_cov = np.empty((Kn, C, n, n))
    hxs = np.empty((L, Bc, C))
    hPsh = np.empty((L, Bc, C))
    xs = x_end.reshape(B, n)
    Ps = P_end.reshape(B, n, n)
    Cr = Ps.copy()  # Cov(x_k, x_m | all), m the next knot (a chunk ends at a knot, or no knot follows)
    for s in range(L - 1, -1, -1):
        hxs[s] = xs[:, 0::2].sum(-1).reshape(Bc, C)
        hPsh[s] = Ps[:, 0::2, 0::2].sum((-1, -2)).reshape(Bc, C)
        ks = np.flatnonzero(is_knot[s])
        if ks.size:
            k_mean[kpos[s, ks]] = xs.reshape(Bc, C, n)[ks]
            k_cov[kpos[s, ks]] = Ps.reshape(Bc, C, n, n)[ks]
        xs = (G[s] @ xs[..., None])[..., 0] + g[s]
        Ps = G[s] @ Ps @ np.swapaxes(G[s], 1, 2) + Lm[s]
        Ps = 0.5 * (Ps + np.swapaxes(Ps, 1, 2))
        Cr = G[s] @ Cr
        ks = np.flatnonzero(prev_knot[s])
        if ks.size:
            Cv, Pv = Cr.reshape(Bc, C, n, n), Ps.reshape(Bc, C, n, n)
            k_cross[prev_kpos[s, ks]] = Cv[ks]
            Cv[ks] = Pv[ks]
    # the per-event residuals for the gates
    real = ~pad
    hxs_e = np.empty((E, C))
    hPsh_e = np.empty((E, C))
    hxs_e[grid[real]] = hxs[real]
    hPsh_e[grid[real]] = hPsh[real]
    return Knots(ev.t_s[kn], k_mean, k_cov, k_cross, ev.is_frame[kn]), ev.z - hxs_e, ev.r[:, None] - hPsh_e


# --------------------------------------------------------------------------- fitting

#: first grid of the maximum-likelihood fit: a damping shared by the modes of a channel, and
#: the OU term's time constant and variance (as multiples of the least-squares residual's excess
#: over the noise, + 0.01); the offset is its own random constant, so the OU term is only slow
#: motion, and _OU_OFF times that variance at the longest time constant is none (a state's
#: variance stays positive; its random walk, 2e-8 per second at most, is nothing)
_ZETA_GRID = (0.0, 1e-7, 1e-5, 1e-3, 0.03)
_TAU_GRID_S = (0.1, 3.0, 1000.0)
_OU_SCALE_GRID = (1.0, 10.0)
_OU_OFF = 1e-3
#: then each parameter on its own, twice: these factors (0.0: the mode coherent; a damping of 0
#: stays 0)
_ZETA_STEPS = (0.0, 0.1, 10.0)
_VAR_STEPS = (0.5, 2.0)
_OU_STEPS = (0.3, 3.0)
#: events of the fitting stretch at most (the likelihood is a Kalman pass per candidate batch)
FIT_MAX_EVENTS = 1500
#: false-alarm probability of a process-noise term (a damping, the OU term) kept in the model
NOISE_FALSE_ALARM = 1e-3


def _loglik_channels(ev: Events, ou_var, ou_tau, freqs, zeta, var, offset_var, innovations: bool = False):
    """Log-likelihoods (S, 6) of S parameter sets of every channel, all in one Kalman pass.
    Arguments are (S, 6) and (S, 6, K); ``offset_var`` (6,) is shared by the sets."""
    S = ou_var.shape[0]
    K = len(freqs)
    out = kalman_loglik(
        ev,
        ou_var.ravel(),
        ou_tau.ravel(),
        freqs,
        zeta.reshape(-1, K),
        var.reshape(-1, K),
        np.tile(np.asarray(offset_var, float), S),
        np.tile(np.arange(6), S),
        innovations,
    )
    if innovations:
        return out[0].reshape(S, 6), out[1], out[2]
    return out.reshape(S, 6)


def _one_at_a_time(ev, freqs, zeta, var, ou_var, ou_tau, offset_var):
    """One round of coordinate search: every parameter of every channel scaled by each step
    with the others held; each (channel, parameter) takes its best step; the combination is
    kept where it does not lower the channel's likelihood."""
    K = len(freqs)
    sets = [(None, None, 1.0)]
    sets += [("zeta", m, f) for m in range(K) for f in _ZETA_STEPS]
    sets += [("var", m, f) for m in range(K) for f in _VAR_STEPS]
    sets += [("tau", None, f) for f in _OU_STEPS] + [("ou", None, f) for f in _OU_STEPS]
    S = len(sets)
    Z = np.repeat(zeta[None], S, 0)
    V = np.repeat(var[None], S, 0)
    OV = np.repeat(ou_var[None], S, 0)
    OT = np.repeat(ou_tau[None], S, 0)
    for i, (kind, m, f) in enumerate(sets):
        if kind == "zeta":
            Z[i, :, m] = np.clip(Z[i, :, m] * f, ZETA_MIN, ZETA_MAX)
        elif kind == "var":
            V[i, :, m] *= f
        elif kind == "tau":
            OT[i] *= f
        elif kind == "ou":
            OV[i] *= f
    ll = _loglik_channels(ev, OV, OT, freqs, Z, V, offset_var)
    ch = np.arange(6)
    new = [zeta.copy(), var.copy(), ou_var.copy(), ou_tau.copy()]
    groups = {}
    for i, (kind, m, _) in enumerate(sets):
        groups.setdefault((kind, m), []).append(i)
    for (kind, m), rows in groups.items():
        if kind is None:
            continue
        rows = np.array(rows)
        best = rows[np.argmax(ll[rows], axis=0)]
        better = ll[best, ch] > ll[0]
        if kind == "zeta":
            new[0][:, m] = np.where(better, Z[best, ch, m], zeta[:, m])
        elif kind == "var":
            new[1][:, m] = np.where(better, V[best, ch, m], var[:, m])
        elif kind == "tau":
            new[3] = np.where(better, OT[best, ch], ou_tau)
        else:
            new[2] = np.where(better, OV[best, ch], ou_var)
    ll_new = _loglik_channels(ev, new[2][None], new[3][None], freqs, new[0][None], new[1][None], offset_var)[0]
    keep = ll_new >= ll[0]
    zeta = np.where(keep[:, None], new[0], zeta)
    var = np.where(keep[:, None], new[1], var)
    ou_var = np.where(keep, new[2], ou_var)
    ou_tau = np.where(keep, new[3], ou_tau)
    return zeta, var, ou_var, ou_tau, np.where(keep, ll_new, ll[0])


def _significant_noise(ev, freqs, zeta, var, ou_var, ou_tau, offset_var, off, ll):
    """Backward elimination of the process-noise terms the data do not ask for.

    A damping and the OU term are variances of process noise whose absence (zeta = 0; the OU
    term ``off`` = (variance, time constant) of the grid's "none") is on the boundary of the
    fit: on noise alone the maximum likelihood puts them above it about half of the time (a
    likelihood gain of order 1, measured 0.1-3.6 on the study's flights), and every such term
    only makes the sigmas larger than the errors (an OU term of 0.03 frame variances at 0.1 s
    doubles the variance of a channel measured by frames alone). So each channel's term with the
    smallest loss of likelihood on removal goes while that loss is below the likelihood ratio of
    false-alarm probability :data:`NOISE_FALSE_ALARM` (half chi2 of 1 degree of freedom for a
    damping, 2 for the OU term), as the modes themselves are kept only when significant
    (:func:`find_modes`). Returns zeta, ou_var, ou_tau, ll."""
    from scipy.special import gammainccinv

    K = len(freqs)
    # half the chi2 quantile of dof degrees of freedom at 2 * alpha (the boundary's half of it)
    thr = np.array([float(gammainccinv(dof / 2, 2 * NOISE_FALSE_ALARM)) for dof in [2] + [1] * K])
    ch = np.arange(6)
    zeta, ou_var, ou_tau = zeta.copy(), ou_var.copy(), ou_tau.copy()
    for _ in range(K + 1):
        S = K + 2  # the model, without its OU term, without each mode's damping
        Z = np.repeat(zeta[None], S, 0)
        OV = np.repeat(ou_var[None], S, 0)
        OT = np.repeat(ou_tau[None], S, 0)
        OV[1], OT[1] = off
        for m in range(K):
            Z[2 + m, :, m] = 0.0
        lls = _loglik_channels(ev, OV, OT, freqs, Z, np.repeat(var[None], S, 0), offset_var)
        present = np.concatenate([(ou_var != off[0])[None], (zeta > 0).T], 0)  # (K + 1, 6)
        loss = np.where(present, lls[0][None] - lls[1:], np.inf)
        j = np.argmin(loss, axis=0)
        drop = loss[j, ch] < thr[j]
        if not drop.any():
            return zeta, ou_var, ou_tau, lls[0]
        ll = np.where(drop, lls[1 + j, ch], lls[0])
        ou_var = np.where(drop & (j == 0), off[0], ou_var)
        ou_tau = np.where(drop & (j == 0), off[1], ou_tau)
        for m in range(K):
            zeta[:, m] = np.where(drop & (j == 1 + m), 0.0, zeta[:, m])
    return zeta, ou_var, ou_tau, ll


def fit_model(data: SideData, basis, *, freqs_hz=None, use_frame=None, use_laser=None) -> MotionModel:
    """Fit the motion model of one side (module docstring) on a stretch of its data.

    ``basis``: (R_nom, t_nom, M, M_inv, laser_gain). ``freqs_hz``: given mode frequencies (the
    study's bound), else found in the data. Raises :class:`FitError`.
    """
    R_nom, t_nom, M, M_inv, gain = basis
    fm = np.ones(data.t_frame_s.size, bool) if use_frame is None else use_frame
    tf = data.t_frame_s[fm]
    if tf.size < MIN_FRAMES or tf[-1] - tf[0] < MIN_SPAN_S:
        raise FitError(
            f"{tf.size} usable frames over {tf[-1] - tf[0] if tf.size else 0:.3f} s "
            f"(at least {MIN_FRAMES} over {MIN_SPAN_S} s needed)"
        )
    # the fitting stretch: the middle of the flight, FIT_SPAN_S and FIT_MAX_EVENTS at most
    mid = 0.5 * (tf[0] + tf[-1])
    lo, hi = max(tf[0], mid - FIT_SPAN_S / 2), min(tf[-1], mid + FIT_SPAN_S / 2) + 1e-9
    ev = make_events(data, lo, hi, use_frame=fm, use_laser=use_laser)
    if len(ev.t_s) > FIT_MAX_EVENTS:
        c = len(ev.t_s) // 2
        lo, hi = ev.t_s[c - FIT_MAX_EVENTS // 2], ev.t_s[c + FIT_MAX_EVENTS // 2 - 1] + 1e-9
        ev = make_events(data, lo, hi, use_frame=fm, use_laser=use_laser)
    sel = fm & (data.t_frame_s >= lo) & (data.t_frame_s < hi)
    t, W, s2 = data.t_frame_s[sel], data.w_frame[sel], data.s2_frame[sel]
    if t.size < MIN_FRAMES:
        raise FitError(f"{t.size} usable frames in the fitting stretch")
    if freqs_hz is None:
        freqs, coef = find_modes(t, W, s2)
    else:
        freqs = np.asarray(freqs_hz, float)
        coef, _ = _ls_fit(t - t[0], W, 1.0 / s2, freqs)
    K = len(freqs)
    var = np.maximum(0.5 * (coef[:, 1::2] ** 2 + coef[:, 2::2] ** 2), 1e-8) if K else np.zeros((6, 0))
    _, model = _ls_fit(t - t[0], W, 1.0 / s2, freqs)
    excess = np.maximum(np.mean((W - model) ** 2 / s2[:, None], axis=0) - 1.0, 0.0)
    ou0 = excess + 1e-2
    offset_var = offset_prior_var(data.w_frame[fm])
    # grid: shared damping x OU time constant x OU variance, and no OU term
    cands = [(z, tau, sc) for z in _ZETA_GRID for tau in _TAU_GRID_S for sc in _OU_SCALE_GRID]
    cands += [(z, _TAU_GRID_S[-1], _OU_OFF) for z in _ZETA_GRID]
    S = len(cands)
    zz, tt, ss = (np.array([c[i] for c in cands]) for i in range(3))
    ll = _loglik_channels(
        ev,
        ss[:, None] * ou0[None],
        np.repeat(tt[:, None], 6, 1),
        freqs,
        np.broadcast_to(zz[:, None, None], (S, 6, K)).copy(),
        np.repeat(var[None], S, 0),
        offset_var,
    )
    b = np.argmax(ll, axis=0)
    zeta = np.repeat(zz[b][:, None], K, axis=1)
    ou_tau, ou_var = tt[b], ss[b] * ou0
    for _ in range(2):
        zeta, var, ou_var, ou_tau, llc = _one_at_a_time(ev, freqs, zeta, var, ou_var, ou_tau, offset_var)
    off = (_OU_OFF * ou0, np.full(6, _TAU_GRID_S[-1]))
    zeta, ou_var, ou_tau, llc = _significant_noise(ev, freqs, zeta, var, ou_var, ou_tau, offset_var, off, llc)
    info = {
        "modes_hz": [round(float(f), 4) for f in freqs],
        "fit_span_s": [float(lo), float(hi)],
        "fit_events": int(len(ev.t_s)),
        "loglik": float(llc.sum()),
        "damped_modes": int(np.count_nonzero(zeta)),
        "slow_channels": int(np.count_nonzero(ou_var != off[0])),
    }
    return MotionModel(R_nom, t_nom, M, M_inv, gain, freqs, zeta, var, ou_var, ou_tau, offset_var, info)


# --------------------------------------------------------------------------- one side


@dataclass
class SmoothedSide:
    """The smoother's result for one side: the model, the knots, and what the flags need.

    t_frames_s: times of the frames used (the bridged flag); t_laser_s: readings used."""

    model: MotionModel
    knots: Knots
    t_frames_s: np.ndarray
    t_laser_s: np.ndarray
    chain: tuple  # (R_body_cam, t_body_cam, R_tgt_ant, t_tgt_ant)
    info: dict = field(default_factory=dict)


def side_data(cal, frames: dict, ranges: dict):
    """Measurements of one side (``frames.h5`` after chain_frames, ``ranges.h5``) in the channel
    basis, with the basis. Frames: those with a pose (``/ok``) and 3 LED centres; readings:
    valid, not outliers, inside the frames' span and not next to a frame dropped for
    disagreeing with its laser (:mod:`pipeline.consistency`).

    Returns SideData, basis, info. Raises :class:`FitError` when too few frames are usable.
    """
    from pipeline.consistency import RANGE_INCONSISTENT
    from pipeline.measure import SATURATED_SIGMA_FACTOR

    ok = np.asarray(frames["/ok"], bool) & np.isfinite(frames["/uv_px"]).all(axis=(1, 2))
    ok &= np.isfinite(frames["/t_cam_tgt"]).all(1) & np.isfinite(frames["/q_cam_tgt"]).all(1)
    t_all = np.asarray(frames["/t_gps_s"], float)
    tf = t_all[ok]
    if tf.size < MIN_FRAMES or tf[-1] - tf[0] < MIN_SPAN_S:
        raise FitError(
            f"{tf.size} usable frames over {tf[-1] - tf[0] if tf.size else 0.0:.3f} s "
            f"(at least {MIN_FRAMES} over {MIN_SPAN_S} s needed)"
        )
    R_hat = Rotation.from_quat(frames["/q_cam_tgt"][ok])
    t_hat = frames["/t_cam_tgt"][ok]
    sat = np.asarray(frames["/saturated"], bool)[ok].any(axis=1)
    sigma_px = np.where(sat, SATURATED_SIGMA_FACTOR, 1.0) * cal.centroid_sigma_px
    R_img, t_img, _ = image_only_poses(cal, frames["/uv_px"][ok], R_hat, t_hat, sigma_px)
    R_nom = R_hat.mean()
    t_nom = t_hat.mean(axis=0)
    M, M_inv, gain, j = channel_basis(cal, R_nom, t_nom)
    y_img = pose_to_y(R_img, t_img, R_nom, t_nom)
    w = y_img @ M.T
    s2 = (sigma_px / cal.centroid_sigma_px) ** 2
    # laser readings, linearised around the cubic spline through the per-frame poses
    dt_med = float(np.median(np.diff(tf)))
    tl = np.asarray(ranges["/t_gps_s"], float)
    use = np.asarray(ranges["/valid"], bool) & ~np.asarray(ranges.get("/outlier", np.zeros(tl.shape, bool)), bool)
    use &= np.isfinite(ranges["/range_m"]) & (tl >= tf[0]) & (tl <= tf[-1])
    bad_t = t_all[(np.asarray(frames["/status"]) & RANGE_INCONSISTENT) != 0]
    if bad_t.size:
        k = np.searchsorted(bad_t, tl)
        near = np.minimum(
            np.abs(tl - bad_t[np.clip(k - 1, 0, bad_t.size - 1)]), np.abs(tl - bad_t[np.clip(k, 0, bad_t.size - 1)])
        )
        use &= near > dt_med
    y_hat = pose_to_y(R_hat, t_hat, R_nom, t_nom)
    # imported here, not at the top: scipy.interpolate is ~0.15 s of a job's start
    # (on the critical path of every run) and this is its one use in the module
    from scipy.interpolate import CubicSpline

    ref = CubicSpline(tf - tf[0], y_hat, axis=0)
    tl_u = tl[use]
    y_ref = ref(tl_u - tf[0])
    R_ref, t_ref = y_to_pose(y_ref, R_nom, t_nom)
    g_ref, _ = laser_range(cal.laser, cal.reflector, R_ref, t_ref)
    z = np.asarray(ranges["/range_m"], float)[use] - g_ref + y_ref @ j
    w_l = z / gain
    s2_l = np.full(w_l.shape, (float(cal.laser.sigma) / gain) ** 2)
    data = SideData(tf, w, s2, tl_u, w_l, s2_l)
    info = {"frames": int(tf.size), "readings": int(tl_u.size), "frame_interval_s": dt_med}
    return data, (R_nom, t_nom, M, M_inv, gain), info


def laser_knots(data: SideData, dt_frame_s: float) -> np.ndarray:
    """(L,) bool: readings with no frame within :data:`KNOT_GAP_FRAMES` frame intervals, which
    are knots (in gaps of the frames; elsewhere the frames are the knots)."""
    if data.t_laser_s.size == 0:
        return np.zeros(0, bool)
    k = np.searchsorted(data.t_frame_s, data.t_laser_s)
    d_prev = data.t_laser_s - data.t_frame_s[np.clip(k - 1, 0, None)]
    d_next = data.t_frame_s[np.clip(k, None, data.t_frame_s.size - 1)] - data.t_laser_s
    return np.minimum(np.abs(d_prev), np.abs(d_next)) > KNOT_GAP_FRAMES * dt_frame_s


def smooth_windows(data: SideData, model: MotionModel, dt_frame_s: float, used_frame, used_laser, info=None):
    """The knots of the flight, window by window (:data:`WINDOW_S`, overlaps of
    :data:`OVERLAP_S`: memory bounded by a window), as a generator of :class:`Knots`.

    Every frame and every laser-knot reading is a knot, used or not, so the number of knots is
    known before smoothing (:func:`count_knots`). One round of outlier gates per window on the
    smoothed residuals (laser: :data:`RANGE_GATE_SIGMA`; frames: chi2 > :data:`FRAME_GATE_CHI2`):
    the rejected measurements are dropped (cleared in ``used_frame`` / ``used_laser``) and the
    window smoothed again. The last knot of a window has its cross covariance with the next
    window's first knot from this window's smoother (both in its overlap).
    """
    t0, t1 = float(data.t_frame_s[0]), float(data.t_frame_s[-1])
    lk = laser_knots(data, dt_frame_s)
    starts = np.arange(t0, t1 + 1e-9, WINDOW_S)
    n_rej = [0, 0]
    for wi, a in enumerate(starts):
        b = a + WINDOW_S
        last = wi == len(starts) - 1
        ev = make_events(data, a - OVERLAP_S, b + OVERLAP_S)
        li = np.where(ev.is_frame, 0, ev.index)
        used = np.where(
            ev.is_frame, used_frame[np.where(ev.is_frame, ev.index, 0)], used_laser[li] if used_laser.size else False
        )
        ev.z[~used] = np.nan
        cand = ev.is_frame | (~ev.is_frame & (lk[li] if lk.size else False))
        in_w = (ev.t_s >= a) & ((ev.t_s < b) | last)
        knot = cand & in_w
        after = np.flatnonzero(cand & ~in_w & (ev.t_s >= b))
        extra = not last and after.size > 0
        if extra:
            knot[after[0]] = True
        for attempt in range(2):
            kn, res, rv = rts_smooth(ev, model, knot)
            if attempt:
                break
            with np.errstate(invalid="ignore", divide="ignore"):
                zf = np.nansum(res**2 / np.where(rv > 0, rv, np.nan), axis=1)
                zl = np.abs(res[:, 0]) / np.sqrt(np.where(rv[:, 0] > 0, rv[:, 0], np.nan))
            bad_f = ev.is_frame & in_w & (zf > FRAME_GATE_CHI2)
            bad_l = ~ev.is_frame & in_w & (zl > RANGE_GATE_SIGMA)
            if not (bad_f.any() or bad_l.any()):
                break
            used_frame[ev.index[bad_f]] = False
            used_laser[ev.index[bad_l]] = False
            ev.z[bad_f | bad_l] = np.nan
            n_rej[0] += int(bad_f.sum())
            n_rej[1] += int(bad_l.sum())
        if extra:
            kn = Knots(kn.t_s[:-1], kn.mean[:-1], kn.cov[:-1], kn.cross[:-1], kn.is_frame[:-1])
        yield kn
    if info is not None:
        info.update(rejected_frames=n_rej[0], rejected_readings=n_rej[1], windows=len(starts))


def count_knots(data: SideData, dt_frame_s: float) -> int:
    """Number of knots :func:`smooth_windows` yields."""
    return int(data.t_frame_s.size + laser_knots(data, dt_frame_s).sum())


def smooth(data: SideData, model: MotionModel, dt_frame_s: float, info=None) -> tuple:
    """:func:`smooth_windows` gathered in memory: (Knots, used_frame, used_laser)."""
    used_f = np.ones(data.t_frame_s.size, bool)
    used_l = np.ones(data.t_laser_s.size, bool)
    knots = Knots.concat(list(smooth_windows(data, model, dt_frame_s, used_f, used_l, info)))
    return knots, used_f, used_l


# --------------------------------------------------------------------------- between knots

#: queries evaluated at once between knots (the (Q, 6, 2n) temporaries stay a few MB)
QUERY_BLOCK = 4096
#: queries of one knot interval evaluated in one small product (a long gap is split)
GROUP_QUERIES = 32


def _exp_difference(e_d, e_t, x):
    """``exp(x)`` for ``x = -a (d - tau)`` as ``e_d / e_t`` (``e^(-a d)``, ``e^(-a tau)``), or
    directly where ``e_t`` may have underflowed (a damped mode across a long gap of knots)."""
    if np.min(e_t) > 1e-250:
        return e_d / e_t
    return np.exp(x)


def conditional_rows(tau_s, d_s, model: MotionModel, interval=None):
    """The position rows of the conditional between two knots, per query and channel.

    For knots a, b (``tau = t - t_a``, ``d = t_b - t_a``) the model's conditional (Barfoot et
    al. 2014) is ``x(t) = A x_a + P x_b + w``, ``P = Q(tau) Phi(d - tau)^T Q(d)^-1``,
    ``A = Phi(tau) - P Phi(d)``, ``Cov w = Q(tau) - P Phi(d - tau) Q(tau)``, all block diagonal
    (the offset + OU block and one 2 x 2 block per mode; ``Q(d)^-1`` on the states with process
    noise: the offset and a coherent mode are their own conditional, ``Phi(tau) x_a``). The
    position ``h x`` needs only the first row of every block of ``A`` and ``P`` and the first
    diagonal entry of every block of ``Cov w``:
    written out here block by block from the closed forms of :func:`transition_blocks`, with
    ``u = Q(tau)[0, :] Phi(d - tau)^T`` serving both ``P`` and ``Cov w`` (``Q(tau)`` is
    symmetric), the terms of ``d`` once per interval and ``Phi(d - tau)`` from those of ``d``
    and ``tau`` (``e^(-a (d - tau)) = e^(-a d) / e^(-a tau)`` and the angle difference).

    tau_s : (M,) s; d_s : (M,) s, or (U,) with ``interval`` (M,) the interval of each query.
    Returns hA, hP (M, 6, n) and the position's own variance ``h Cov(w) h^T`` (M, 6).
    """
    tau = np.asarray(tau_s, float)[:, None]
    d = np.asarray(d_s, float)[:, None]
    at = slice(None) if interval is None else np.asarray(interval)
    ou_var, ou_tau, freqs, zeta, var = model.params()
    M, C, K = tau.shape[0], ou_var.size, len(freqs)
    hA = np.zeros((M, C, K + 1, 2))
    hP = np.zeros((M, C, K + 1, 2))
    # block 0, (p, c) = (offset + OU term, offset): Phi = [[e, 1 - e], [0, 1]], Q = diag(q, 0).
    # The offset has no process noise: Q(tau)'s row 0 is (q_t, 0), so u = (q_t e_r, 0) and P's
    # row 0 is (u0 / q_d, 0) with any finite stand-in for the inverse of Q(d)'s zero entry (c is
    # its own conditional, c(t) = c_a); A's row 0 is Phi(tau)'s minus p0 Phi(d)'s
    e_t = np.exp(-tau / ou_tau)
    e_d = np.exp(-d / ou_tau)[at]
    q_t = ou_var * -np.expm1(-2.0 * tau / ou_tau)
    u0 = q_t * _exp_difference(e_d, e_t, -(d[at] - tau) / ou_tau)
    p0 = u0 / (ou_var * -np.expm1(-2.0 * d / ou_tau))[at]
    hP[:, :, 0, 0] = p0
    hA[:, :, 0, 0] = e_t - p0 * e_d
    hA[:, :, 0, 1] = -np.expm1(-tau / ou_tau) - p0 * -np.expm1(-d / ou_tau)[at]
    q_w = q_t - p0 * u0
    for k, f in enumerate(freqs):
        w = 2 * np.pi * f
        z = zeta[:, k]
        a = z * w
        wd = w * np.sqrt(1.0 - z * z)
        r, m, v = a / wd, w / wd, var[:, k]
        # the interval: Phi(d) and Q(d)^-1
        e, c, s = np.exp(-a * d), np.cos(wd * d), np.sin(wd * d)
        e2 = e * e
        om = -np.expm1(-2 * a * d)
        q00 = v * (om - e2 * (2 * r * c * s + 2 * r * r * s * s))
        q11 = v * (om - e2 * (-2 * r * c * s + 2 * r * r * s * s))
        q01 = v * 2 * e2 * m * r * s * s
        # a coherent mode (zeta = 0) has no process noise: Q(d) = Q(tau) = 0, so u = 0 and the
        # mode is its own conditional, x(t) = Phi(tau) x_a, with any finite stand-in for Q(d)^-1
        det = q00 * q11 - q01 * q01
        det = np.where(det > 0, det, 1.0)
        i00, i01, i11 = (x_[at] for x_ in (q11 / det, -q01 / det, q00 / det))
        e_d, c_d, s_d = e[at], c[at], s[at]
        fd00, fd01, fd11 = e_d * (c_d + r * s_d), e_d * m * s_d, e_d * (c_d - r * s_d)
        # the query: Phi(tau) and Q(tau), row 0
        e, c, s = np.exp(-a * tau), np.cos(wd * tau), np.sin(wd * tau)
        e2 = e * e
        qt00 = v * (-np.expm1(-2 * a * tau) - e2 * (2 * r * c * s + 2 * r * r * s * s))
        qt01 = v * 2 * e2 * m * r * s * s
        # Phi(d - tau)
        e_r, c_r, s_r = _exp_difference(e_d, e, -a * (d[at] - tau)), c_d * c + s_d * s, s_d * c - c_d * s
        fr01 = e_r * m * s_r
        u0 = qt00 * e_r * (c_r + r * s_r) + qt01 * fr01
        u1 = -qt00 * fr01 + qt01 * e_r * (c_r - r * s_r)
        p0 = u0 * i00 + u1 * i01
        p1 = u0 * i01 + u1 * i11
        hP[:, :, k + 1, 0], hP[:, :, k + 1, 1] = p0, p1
        hA[:, :, k + 1, 0] = e * (c + r * s) - (p0 * fd00 - p1 * fd01)
        hA[:, :, k + 1, 1] = e * m * s - (p0 * fd01 + p1 * fd11)
        q_w = q_w + qt00 - (p0 * u0 + p1 * u1)
    return hA.reshape(M, C, -1), hP.reshape(M, C, -1), q_w


def channel_positions(knots: Knots, model: MotionModel, t_query):
    """Mean (M, 6) and variance (M, 6) of every channel's position at query times, and the
    inside mask (M,): the model's conditional given the two bracketing knots
    (:func:`conditional_rows`; exact for a linear Gauss-Markov model), with their smoothed joint
    distribution: with ``v = (hA, hP)`` and ``Sigma`` the joint covariance of the two knots,
    ``mean = v (x_a, x_b)``, ``var = h Cov(w) h^T + v Sigma v^T``. The queries of one interval
    share its ``Sigma`` in one small matrix product (at most :data:`GROUP_QUERIES` rows). Outside
    the knots' span the values are NaN (never extrapolated). ``knots`` arrays may be h5py
    datasets: only the rows around the queries are read.
    """
    tq = np.asarray(t_query, float)
    tk = np.asarray(knots.t_s)
    M = tq.size
    mean = np.full((M, 6), np.nan)
    var = np.full((M, 6), np.nan)
    if tk.size == 0:
        return mean, var, np.zeros(M, bool)
    inside = (tq >= tk[0]) & (tq <= tk[-1])
    h = h_vector(len(model.freqs_hz))
    idx = np.flatnonzero(inside)
    if tk.size == 1:
        mean[idx] = np.asarray(knots.mean[0]) @ h
        var[idx] = np.einsum("i,cij,j->c", h, np.asarray(knots.cov[0]), h)
        return mean, var, inside
    n = h.size
    for s in range(0, idx.size, QUERY_BLOCK):
        q = idx[s : s + QUERY_BLOCK]
        t = tq[q]
        j = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, tk.size - 2)
        j0, j1 = int(j.min()), int(j.max()) + 2
        km = np.asarray(knots.mean[j0:j1])
        kc = np.asarray(knots.cov[j0:j1])
        kx = np.asarray(knots.cross[j0:j1])
        ju, inv = np.unique(j, return_inverse=True)
        hA, hP, q_w = conditional_rows(t - tk[j], tk[ju + 1] - tk[ju], model, inv)
        v = np.concatenate([hA, hP], -1)  # (Q, 6, 2n)
        u = ju - j0
        mean[q] = (v * np.concatenate([km[u], km[u + 1]], -1)[inv]).sum(-1)
        # groups of the queries of one interval (a long one split), each one product with its Sigma
        order = np.argsort(inv, kind="stable")
        first = np.r_[0, np.flatnonzero(np.diff(inv[order])) + 1]
        rank = np.arange(q.size) - np.repeat(first, np.diff(np.r_[first, q.size]))
        grp = np.empty(q.size, np.int64)
        row = np.empty(q.size, np.int64)
        key = inv[order] * (q.size // GROUP_QUERIES + 1) + rank // GROUP_QUERIES
        gk, g_of = np.unique(key, return_inverse=True)
        grp[order], row[order] = g_of, rank % GROUP_QUERIES
        gu = u[gk // (q.size // GROUP_QUERIES + 1)]  # knot a of each group
        Sig = np.empty((gk.size, 6, 2 * n, 2 * n))
        Sig[..., :n, :n] = kc[gu]
        Sig[..., :n, n:] = kx[gu]
        Sig[..., n:, :n] = np.swapaxes(kx[gu], -1, -2)
        Sig[..., n:, n:] = kc[gu + 1]
        V = np.zeros((gk.size, 6, min(GROUP_QUERIES, int(row.max()) + 1), 2 * n))
        V[grp, :, row] = v
        var[q] = q_w + ((V @ Sig) * V).sum(-1)[grp, :, row]
    return mean, var, inside


def antenna_at(side: SmoothedSide, t_query):
    """The antenna in ``body`` at query times: :func:`pipeline.chain.chain_to_body` (eqs 1, 3)
    of the pose :func:`channel_positions` gives, written for this one use so that it costs
    ~1 us a query: the pose ``y = M^-1 w``, ``R_cam_tgt = exp(y_theta) R_nom``; quaternions
    composed with numpy (:func:`pipeline.frames.quat_mul`: scipy's ``Rotation.__mul__`` costs
    0.7 us a rotation) as ``q_body_ant = q_body_cam exp(y_theta) (q_nom q_tgt_ant)``; and, the
    channels being independent, the covariance ``T diag(var) T^T`` with ``T = J M^-1``
    (``J`` the chain's Jacobian, :func:`pipeline.chain.chain_to_body`), only its position block
    and attitude diagonal.

    Returns p_body (M, 3) m, q_body_xyzw (M, 4), pos_cov (M, 3, 3) m^2, att_var (M, 3) rad^2
    (NaN outside) and inside (M,)."""
    from pipeline.frames import quat_mul

    model = side.model
    R_body_cam, t_body_cam, R_tgt_ant, t_tgt_ant = side.chain
    mean, var, inside = channel_positions(side.knots, model, t_query)
    y = np.where(inside[:, None], mean, 0.0) @ model.M_inv.T
    var = np.where(inside[:, None], var, 0.0)
    R_theta = Rotation.from_rotvec(y[:, 3:])
    M_bc = R_body_cam.as_matrix()
    r_cam = R_theta.apply(model.R_nom.apply(np.asarray(t_tgt_ant, float)))  # R_cam_tgt t_tgt_ant
    p = np.asarray(t_body_cam, float) + (model.t_nom + y[:, :3] + r_cam) @ M_bc.T  # eq (1)
    q_nt = (model.R_nom * R_tgt_ant).as_quat()
    q = quat_mul(quat_mul(R_body_cam.as_quat(), R_theta.as_quat()), q_nt)  # eq (3)
    # T = J M^-1: position rows M_bc (M^-1[:3] - [r_cam]x M^-1[3:]), attitude rows M_bc M^-1[3:]
    Mt, Mr = model.M_inv[:3], model.M_inv[3:]
    T_p = (M_bc @ Mt)[None] - np.einsum("ij,mjc->mic", M_bc, np.cross(r_cam[:, None, :], Mr.T[None]).transpose(0, 2, 1))
    pos_cov = np.einsum("mic,mc,mjc->mij", T_p, var, T_p)
    att_var = var @ ((M_bc @ Mr) ** 2).T
    out = ~inside
    p[out], q[out], pos_cov[out], att_var[out] = np.nan, np.nan, np.nan, np.nan
    return p, q, pos_cov, att_var, inside


# --------------------------------------------------------------------------- one side, end to end

#: the noise scales the residuals may give (else they are clipped and the log says so)
NOISE_SCALE_RANGE = (0.5, 2.0)


def noise_scales(data: SideData, model: MotionModel, info: dict) -> tuple[float, float]:
    """Scale factors of the image and the laser noise sigmas from the flight's own innovations.

    The calibration's ``centroid_sigma`` and ``lrf.sigma`` are a-priori values; the Kalman
    filter's innovations over the fitting stretch have ``E[inn^2] = h P h^T + s^2 r`` (``h P h^T
    = S - r`` the predicted state's share), so ``s^2 = sum(inn^2 - (S - r)) / sum r`` per sensor,
    from thousands of innovations (to ~2 %; the first quarter of the stretch, where the filter
    is still converging, is left out). The rendered spots of the demo scatter 0.94-0.96x the
    calibrated 0.03 px. Clipped to :data:`NOISE_SCALE_RANGE`."""
    lo, hi = info.get("fit_span_s", (data.t_frame_s[0], data.t_frame_s[-1] + 1e-9))
    ev = make_events(data, lo, hi)
    _, inn, S = _loglik_channels(
        ev,
        model.ou_var[None],
        model.ou_tau_s[None],
        model.freqs_hz,
        model.zeta[None],
        model.var[None],
        model.offset_var,
        innovations=True,
    )
    late = (np.arange(len(ev.t_s)) >= len(ev.t_s) // 4)[:, None]
    r = ev.r[:, None]
    out = []
    for sel in (ev.is_frame[:, None] & late, ~ev.is_frame[:, None] & late):
        m = sel & np.isfinite(inn)
        s2 = float(np.sum((inn**2 - (S - r))[m]) / np.sum(np.broadcast_to(r, m.shape)[m])) if m.sum() >= 30 else 1.0
        out.append(float(np.sqrt(max(s2, 0.0))))
    return out[0], out[1]


def prepare(cal, frames: dict, ranges: dict, *, model: MotionModel | None = None, estimate_noise: bool = True):
    """Measurements, fitted model (or ``model``) and noise scales of one side: (SideData, model,
    info); the noise variances of ``SideData`` are scaled (:func:`noise_scales`). Raises
    :class:`FitError`."""
    data, basis, info = side_data(cal, frames, ranges)
    if model is None:
        model = fit_model(data, basis)
    info.update(model.info)
    if estimate_noise:
        si_raw, sl_raw = noise_scales(data, model, info)
        si, sl = (float(np.clip(x, *NOISE_SCALE_RANGE)) for x in (si_raw, sl_raw))
        data.s2_frame = data.s2_frame * si * si
        data.s2_laser = data.s2_laser * sl * sl
        info.update(image_noise_scale=round(si, 4), laser_noise_scale=round(sl, 4))
        if (si, sl) != (si_raw, sl_raw):
            info.update(image_noise_scale_unclipped=round(si_raw, 4), laser_noise_scale_unclipped=round(sl_raw, 4))
    return data, model, info


def not_validated(data: SideData, info: dict, smoothed: bool) -> str:
    """Why the smoother is not shown honest on this side's flight, or ``""`` (the guard of issue
    21's first step, until the smoother tests its own model). Before smoothing
    (``smoothed=False``): the model must have been fitted on the whole span it serves, as on the
    flights it was validated on (a model fitted on one stretch and frozen drifts away from the
    data elsewhere: error/sigma 7-13 outside the stretch on a 60 s flight). After smoothing:
    the outlier gates must have rejected at most :data:`GUARD_MAX_REJECTED_SHARE` of the frames
    and of the readings, and the noise scales must not be clipped (both are the model failing
    to explain the data)."""
    t0, t1 = float(data.t_frame_s[0]), float(data.t_frame_s[-1])
    if not smoothed:
        lo, hi = info["fit_span_s"]
        dt = info["frame_interval_s"]
        if lo > t0 + dt or hi < t1 - dt:
            return (
                f"the motion model was fitted on {hi - lo:.2f} s of the {t1 - t0:.2f} s of frames "
                f"(at most {FIT_SPAN_S:g} s or {FIT_MAX_EVENTS} events); the smoother is shown "
                "honest only where its model is fitted to the whole span it serves"
            )
        return ""
    for what, key, n in (
        ("frames", "rejected_frames", data.t_frame_s.size),
        ("laser readings", "rejected_readings", data.t_laser_s.size),
    ):
        if n and info.get(key, 0) > GUARD_MAX_REJECTED_SHARE * n:
            return (
                f"the smoother's outlier gates rejected {info[key]} of {n} {what} (more than "
                f"{100 * GUARD_MAX_REJECTED_SHARE:g} %): its motion model does not describe this flight"
            )
    for sensor in ("image", "laser"):
        raw = info.get(f"{sensor}_noise_scale_unclipped")
        if raw is not None and raw != info[f"{sensor}_noise_scale"]:
            return (
                f"the {sensor} noise scale from the smoother's innovations is {raw:g}, outside "
                f"{list(NOISE_SCALE_RANGE)}: its motion model does not describe this flight"
            )
    return ""


def smooth_side(
    cal, frames: dict, ranges: dict, *, model: MotionModel | None = None, estimate_noise: bool = True
) -> SmoothedSide:
    """The smoother of one side in memory (tests, studies): ``frames.h5`` and ``ranges.h5`` as
    dicts. ``model``: given (the study's bound), else fitted. Raises :class:`FitError`."""
    data, model, info = prepare(cal, frames, ranges, model=model, estimate_noise=estimate_noise)
    knots, used_f, used_l = smooth(data, model, info["frame_interval_s"], info)
    return SmoothedSide(
        model,
        knots,
        data.t_frame_s[used_f],
        data.t_laser_s[used_l],
        (cal.R_body_cam, np.asarray(cal.t_body_cam, float), cal.R_tgt_ant, np.asarray(cal.t_tgt_ant, float)),
        info,
    )


class SmoothedSampler:
    """One side's continuous-time estimate at any query times: the products' sampler
    (:class:`pipeline.products.TrackSampler`'s interface, ``__call__(t) -> Sampled``).

    ``track``: the side's per-frame :class:`~pipeline.products.AntennaTrack` (for the per-frame
    flags and the measured span); ``side``: :class:`SmoothedSide`. Inside the span of the knots
    every query is estimated (``inside``), across gaps too, with its covariance; whether that
    is good enough is the products' sigma policy. ``bridged``: the frames used around the query
    are more than ``max_gap_s`` apart. ``near_range_not_used``: no laser reading was used within
    ``max_gap_s / 2`` of the query.
    """

    def __init__(self, track, side: SmoothedSide, max_gap_s: float):
        self.track = track
        self.side = side
        self.max_gap_s = float(max_gap_s)

    def __call__(self, t_query):
        from pipeline.products import Sampled, frame_flags

        tq = np.asarray(t_query, float)
        p, q, pos_cov, att_var, inside = antenna_at(self.side, tq)
        flags = frame_flags(self.track, tq, inside)
        tf, tl = self.side.t_frames_s, self.side.t_laser_s
        k = np.searchsorted(tf, tq)
        gap = tf[np.clip(k, 0, tf.size - 1)] - tf[np.clip(k - 1, 0, tf.size - 1)]
        bridged = inside & (gap > self.max_gap_s)
        if tl.size:
            j = np.searchsorted(tl, tq)
            d = np.minimum(np.abs(tq - tl[np.clip(j - 1, 0, tl.size - 1)]), np.abs(tl[np.clip(j, 0, tl.size - 1)] - tq))
            flags["near_range_not_used"] = inside & (d > 0.5 * self.max_gap_s)
        else:
            flags["near_range_not_used"] = inside.copy()
        return Sampled(p, q, pos_cov, att_var, inside, **flags, bridged=bridged)


class FallbackSampler:
    """A side without motion model (:class:`FitError`): per-frame interpolation
    (:class:`pipeline.products.TrackSampler`), its samples marked ``fallback`` (``ANTk_PER_FRAME``)."""

    def __init__(self, track, max_gap_s: float):
        from pipeline.products import TrackSampler

        self.track = track
        self._per_frame = TrackSampler(track, max_gap_s)

    def __call__(self, t_query):
        s = self._per_frame(t_query)
        s.fallback = True
        return s


def open_samplers(tracks, motion_paths, cal: dict, max_gap_s: float) -> tuple[list, dict]:
    """Both sides' samplers of ``processing.estimator: smoother``: :class:`SmoothedSampler` from
    each side's ``motion.h5``, or :class:`FallbackSampler` where it holds no model (it could not
    be fitted, or the smoother is not validated for the flight: :func:`not_validated`). Also
    the estimator each side used, for the provenance: ``{side: "smoother"}`` or ``{side:
    "per_frame: <reason>"}``."""
    out, used = [], {}
    for side, track, path in zip(("ant1", "ant2"), tracks, motion_paths):
        sm_side, reason = open_motion(path, cal[side])
        if sm_side is None:
            log.warning("%s: %s: interpolated per frame, flag ANT%s_PER_FRAME", side, reason, side[-1])
            out.append(FallbackSampler(track, max_gap_s))
            used[side] = f"per_frame: {reason}"
        else:
            out.append(SmoothedSampler(track, sm_side, max_gap_s))
            used[side] = "smoother"
    return out, used


# --------------------------------------------------------------------------- motion.h5

#: layout version of ``motion.h5``: 3, the knots with every state (block 0's second, the offset,
#: is coupled to the position) and the covariances packed, the model with ``offset_var``; 2 (cost:
#: without block 0's second state, then a constant no sample depends on; calib: offset_var with
#: the full knots) and 1 are older and read by no code any more
MOTION_VERSION = 3
_MODEL_FIELDS = ("t_nom", "M", "M_inv", "freqs_hz", "zeta", "var", "ou_var", "ou_tau_s", "offset_var")


def pack_knots(mean, cov, cross):
    """The knot arrays as ``motion.h5`` stores them: the mean (K, 6, n) and the cross covariance
    with the next knot (K, 6, n, n) as they are, the covariance as its upper triangle, row by row
    (K, 6, n (n + 1) / 2): 5.2 kB a knot with 3 modes instead of 6.5 kB. Every state is kept:
    block 0's second state is the offset (a random constant), which the position depends on
    (:func:`conditional_rows`), so no state is left out. The covariances are exactly symmetric
    (:func:`rts_smooth`), so the round trip :func:`unpack_knots` is exact."""
    iu = np.triu_indices(mean.shape[-1])
    return mean, cov[..., iu[0], iu[1]], cross


def unpack_knots(kind: str, a, n_state: int) -> np.ndarray:
    """One array of :func:`pack_knots` (``kind``: mean, cov or cross) back in the layout of
    :class:`Knots`."""
    a = np.asarray(a)
    if kind != "cov":
        return a
    iu = np.triu_indices(n_state)
    out = np.empty(a.shape[:-1] + (n_state, n_state))
    out[..., iu[0], iu[1]] = a
    out[..., iu[1], iu[0]] = a
    return out


def write_motion(path, cal, frames: dict, ranges: dict, log_name: str = "") -> dict:
    """Fit and smooth one side and write ``motion.h5``: the model, the knots (window by window:
    memory bounded by a window), the times of the measurements used. When no model can be
    fitted (:class:`FitError`) the file holds only ``fallback`` (the reason) and the side is
    interpolated per frame (flag ``ANTk_PER_FRAME``). Returns the info written."""
    import json

    from pipeline.io.h5 import H5Writer

    def fallback(reason: str, info: dict) -> dict:
        log.warning(
            "%s: %s; this side falls back to per-frame interpolation (as processing.estimator: "
            "per_frame), its pulses flagged ANT%s_PER_FRAME",
            log_name,
            reason,
            log_name[-1:] or "k",
        )
        info = {**info, "fallback": reason}
        with H5Writer(path, {"version": MOTION_VERSION, "fallback": reason}) as w:
            w.create("/knots/t_s", None, None, data=np.zeros(0))
            w.create("/info", None, None, data=np.bytes_(json.dumps(info, sort_keys=True)))
        return info

    try:
        data, model, info = prepare(cal, frames, ranges)
    except (FitError, np.linalg.LinAlgError, ValueError, FloatingPointError) as err:
        return fallback(f"no motion model ({type(err).__name__}: {err})", {})
    reason = not_validated(data, info, smoothed=False)
    if reason:
        return fallback(f"smoother not validated for this flight: {reason}", info)
    dt = info["frame_interval_s"]
    n = count_knots(data, dt)
    K, m = len(model.freqs_hz), model.n_state  # modes, states of a channel
    used_f = np.ones(data.t_frame_s.size, bool)
    used_l = np.ones(data.t_laser_s.size, bool)
    need = n * 6 * (m + m * (m + 1) // 2 + m * m) * 8
    with H5Writer(path, {"version": MOTION_VERSION, "fallback": ""}, need) as w:
        w.create("/model/q_nom_xyzw", None, None, data=model.R_nom.as_quat())
        for f in _MODEL_FIELDS:
            w.create(f"/model/{f}", None, None, data=np.asarray(getattr(model, f), float))
        w.create("/model/laser_gain", None, None, data=np.float64(model.laser_gain))
        w.create("/knots/t_s", (n,), np.float64)
        w.create("/knots/is_frame", (n,), np.bool_)
        states = {"states": "(offset + OU, offset), then (q, q'/w) of every mode (pipeline.smoother.h_vector)"}
        w.create("/knots/mean", (n, 6, m), np.float64, states)
        w.create("/knots/cov", (n, 6, m * (m + 1) // 2), np.float64, {**states, "packed": "upper triangle, by rows"})
        w.create("/knots/cross", (n, 6, m, m), np.float64, {**states, "with": "the next knot"})
        a = 0
        for kn in smooth_windows(data, model, dt, used_f, used_l, info):
            w.write("/knots/t_s", a, kn.t_s)
            w.write("/knots/is_frame", a, kn.is_frame)
            for f, x_ in zip(("mean", "cov", "cross"), pack_knots(kn.mean, kn.cov, kn.cross)):
                w.write(f"/knots/{f}", a, x_)
            a += len(kn)
        if a != n:
            raise RuntimeError(f"{path}: {a} knots smoothed, {n} expected")
        w.create("/t_frames_s", None, None, data=data.t_frame_s[used_f])
        w.create("/t_laser_s", None, None, data=data.t_laser_s[used_l])
        info.update(knots=n, modes=K)
        w.create("/info", None, None, data=np.bytes_(json.dumps(info, sort_keys=True)))
    reason = not_validated(data, info, smoothed=True)
    if reason:  # the smoothed file replaced by the fallback's
        return fallback(f"smoother not validated for this flight: {reason}", info)
    return info


class _StoredKnotArray:
    """A knot dataset of ``motion.h5`` read by rows in the layout of :class:`Knots` (:func:`unpack_knots`)."""

    def __init__(self, ds, kind: str, n_state: int):
        self.ds, self.kind, self.n_state = ds, kind, n_state

    def __getitem__(self, rows):
        return unpack_knots(self.kind, self.ds[rows], self.n_state)


class _LazyKnots:
    """:class:`Knots` whose arrays are the datasets of an open ``motion.h5`` (read by slices)."""

    def __init__(self, f, n_state: int):
        g = f["knots"]
        self.t_s = g["t_s"][()]
        self.is_frame = g["is_frame"]
        self.mean, self.cov, self.cross = (_StoredKnotArray(g[k], k, n_state) for k in ("mean", "cov", "cross"))

    def __len__(self):
        return int(self.t_s.size)


def open_motion(path, cal):
    """A side's :class:`SmoothedSide` from ``motion.h5`` (its knots read lazily, by the rows
    the queries need), or ``(None, reason)`` when the side fell back to per-frame."""
    import json

    import h5py

    from pipeline.errors import InputError

    f = h5py.File(path, "r")
    version = int(f.attrs.get("version", 0))
    if version != MOTION_VERSION:
        f.close()
        raise InputError(
            path,
            "version",
            version,
            f"motion.h5 layout {version}; this code reads layout {MOTION_VERSION}",
            "rerun chain_frames (snakemake reruns it when pipeline/smoother.py changes)",
        )
    reason = f.attrs.get("fallback", "")
    reason = reason.decode() if isinstance(reason, bytes) else str(reason)
    if reason:
        f.close()
        return None, reason
    g = f["model"]
    model = MotionModel(
        Rotation.from_quat(g["q_nom_xyzw"][()]),
        *(g[k][()] for k in _MODEL_FIELDS[:3]),
        float(g["laser_gain"][()]),
        *(g[k][()] for k in _MODEL_FIELDS[3:]),
    )
    info = json.loads(f["info"][()].decode())
    side = SmoothedSide(
        model,
        _LazyKnots(f, model.n_state),
        f["t_frames_s"][()],
        f["t_laser_s"][()],
        (cal.R_body_cam, np.asarray(cal.t_body_cam, float), cal.R_tgt_ant, np.asarray(cal.t_tgt_ant, float)),
        info,
    )
    side.file = f
    return side, ""
