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
from dataclasses import dataclass, field

import numpy as np
from scipy.interpolate import CubicSpline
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
    F[:, 0, 0, 0] = np.exp(-dt / ou_tau[None, :])
    F[:, 0, 0, 1] = -np.expm1(-dt / ou_tau[None, :])
    F[:, 0, 1, 1] = 1.0
    Q[:, 0, 0, 0] = ou_var[None, :] * -np.expm1(-2.0 * dt / ou_tau[None, :])
    for k, f in enumerate(freqs):
        w = 2 * np.pi * f
        z = zeta[:, k][None, :]
        a = z * w
        wd = w * np.sqrt(1.0 - z * z)
        e = np.exp(-a * dt)
        c, s = np.cos(wd * dt), np.sin(wd * dt)
        r = a / wd
        F[:, k + 1, 0, 0] = e * (c + r * s)
        F[:, k + 1, 0, 1] = e * (w / wd) * s
        F[:, k + 1, 1, 0] = -e * (w / wd) * s
        F[:, k + 1, 1, 1] = e * (c - r * s)
        # F F^T = e^2 [[1 + 2rcs + 2r^2 s^2, -2 (w/wd) r s^2], [., 1 - 2rcs + 2r^2 s^2]]
        v = var[:, k][None, :]
        one_m_e2 = -np.expm1(-2 * a * dt)
        e2 = e * e
        Q[:, k + 1, 0, 0] = v * (one_m_e2 - e2 * (2 * r * c * s + 2 * r * r * s * s))
        Q[:, k + 1, 1, 1] = v * (one_m_e2 - e2 * (-2 * r * c * s + 2 * r * r * s * s))
        Q[:, k + 1, 0, 1] = Q[:, k + 1, 1, 0] = v * 2 * e2 * (w / wd) * r * s * s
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


def kalman_loglik(ev: Events, ou_var, ou_tau, freqs, zeta, var, offset_var, channels, innovations: bool = False):
    """Log-likelihood (B,) of the events under B parameter sets; set b models channel
    ``channels[b]`` (its values ``ev.z[:, channels[b]]``; NaN: not measured). Arrays are
    batch-last ("structure of arrays") and the block-diagonal transitions are applied blockwise:
    stacked small matmuls were 10x slower; the per-event cost is mostly numpy's call overhead,
    so every parameter set and channel goes through one pass. ou_var, ou_tau, offset_var (B,),
    zeta, var (B, K). ``innovations``: also return the innovations and their variances (E, B)
    (NaN where not measured)."""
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


def rts_smooth(ev: Events, model: MotionModel, knot_mask):
    """Kalman filter + RTS smoother of all channels over the events.

    Returns Knots at the events of ``knot_mask`` and the smoothed residuals (E, C) with their
    variances (for the outlier gates)."""
    C = 6
    K = len(model.freqs_hz)
    n = 2 * (K + 1)
    hi = np.flatnonzero(h_vector(K))
    E = len(ev.t_s)
    xf = np.empty((E, n, C))
    Pf = np.empty((E, n, n, C))
    xp = np.empty((E, n, C))
    Pp = np.empty((E, n, n, C))
    Fs = np.empty((E, K + 1, 2, 2, C))
    x = np.zeros((K + 1, 2, C))
    P = stationary_cov(model.ou_var, model.var, model.offset_var)
    P_diag = _block_diagonal(P)
    meas = np.isfinite(ev.z)
    gain = meas.astype(float)
    z0 = np.where(meas, ev.z, 0.0)
    any_meas = meas.any(axis=1)
    dts = np.diff(ev.t_s, prepend=ev.t_s[0] if E else 0.0)
    for a in range(0, E, _BLOCK):
        F, Q = transition_blocks(
            dts[a : a + _BLOCK], model.ou_var, model.ou_tau_s, model.freqs_hz, model.zeta, model.var
        )
        Fs[a : a + F.shape[0]] = F
        d, o, Q = band(F, Q)
        for e in range(F.shape[0]):
            i = a + e
            x = _predict(x, P, d[e], o[e], Q[e], P_diag)
            xp[i], Pp[i] = x.reshape(n, C), P.reshape(n, n, C)
            if any_meas[i]:
                x, _, _ = _update(x, P, z0[i], ev.r[i], gain[i])
                P[...] = 0.5 * (P + P.transpose(2, 3, 0, 1, 4))
            xf[i], Pf[i] = x.reshape(n, C), P.reshape(n, n, C)
    pa = np.arange(n)
    pa[0::2] += 1
    pa[1::2] -= 1
    # backward pass (channels first for the solves); knots keep mean, cov and the cross
    # covariance with the next knot: Cov(x_k, x_j) = G_k ... G_{j-1} P_j for k < j (RTS)
    xf, Pf = np.moveaxis(xf, -1, 1), np.moveaxis(Pf, -1, 1)
    xp, Pp = np.moveaxis(xp, -1, 1), np.moveaxis(Pp, -1, 1)
    kn = np.flatnonzero(knot_mask)
    Kn = kn.size
    k_mean = np.empty((Kn, C, n))
    k_cov = np.empty((Kn, C, n, n))
    k_cross = np.zeros((Kn, C, n, n))
    res = np.full((E, C), np.nan)
    res_var = np.full((E, C), np.nan)
    if E == 0:
        return Knots(ev.t_s[kn], k_mean, k_cov, k_cross, ev.is_frame[kn]), res, res_var
    xs, Ps = xf[E - 1], Pf[E - 1]
    eye = np.broadcast_to(np.eye(n), (C, n, n))
    prod = eye.copy()
    kpos = Kn - 1
    next_Ps = None
    for i in range(E - 1, -1, -1):
        if i < E - 1:
            Fb = Fs[i + 1]  # (K1, 2, 2, C)
            d = np.stack([Fb[:, 0, 0], Fb[:, 1, 1]], 1).reshape(n, C).T  # (C, n): F[i, i]
            o = np.stack([Fb[:, 0, 1], Fb[:, 1, 0]], 1).reshape(n, C).T  # F[i, partner(i)]
            FPf = d[:, :, None] * Pf[i] + o[:, :, None] * Pf[i][:, pa]  # F Pf
            Gt = np.linalg.solve(Pp[i + 1], FPf)  # G^T = Pp^-1 F Pf
            G = np.swapaxes(Gt, 1, 2)
            xs = xf[i] + np.einsum("bij,bj->bi", G, xs - xp[i + 1])
            Ps = Pf[i] + G @ (Ps - Pp[i + 1]) @ Gt
            Ps = 0.5 * (Ps + np.swapaxes(Ps, 1, 2))
            prod = G @ prod
        ze = ev.z[i]
        res[i] = ze - xs[:, hi].sum(-1)
        res_var[i] = ev.r[i] - Ps[:, hi][:, :, hi].sum((-1, -2))
        if kpos >= 0 and kn[kpos] == i:
            k_mean[kpos], k_cov[kpos] = xs, Ps
            if next_Ps is not None:
                k_cross[kpos] = prod @ next_Ps
            next_Ps = Ps
            prod = eye.copy()
            kpos -= 1
    return Knots(ev.t_s[kn], k_mean, k_cov, k_cross, ev.is_frame[kn]), res, res_var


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

#: queries evaluated at once between knots (the (Q, 6, n, n) temporaries stay a few MB)
QUERY_BLOCK = 1024


def channel_positions(knots: Knots, model: MotionModel, t_query):
    """Mean (M, 6) and variance (M, 6) of every channel's position at query times, and the
    inside mask (M,): the model's conditional given the two bracketing knots (exact for a
    linear Gauss-Markov model), with their smoothed joint distribution. Outside the knots'
    span the values are NaN (never extrapolated).

    For knots a, b (tau = t - t_a, d = t_b - t_a): P = Q(tau) Phi(d - tau)^T Q(d)^-1,
    x(t) = (Phi(tau) - P Phi(d)) x_a + P x_b + w, Cov w = Q(tau) - P Phi(d - tau) Q(tau).
    ``knots`` arrays may be h5py datasets: only the rows around the queries are read.
    """
    tq = np.asarray(t_query, float)
    tk = np.asarray(knots.t_s)
    M = tq.size
    mean = np.full((M, 6), np.nan)
    var = np.full((M, 6), np.nan)
    if tk.size == 0:
        return mean, var, np.zeros(M, bool)
    inside = (tq >= tk[0]) & (tq <= tk[-1])
    K = len(model.freqs_hz)
    h = h_vector(K)
    par = (model.ou_var, model.ou_tau_s, model.freqs_hz, model.zeta, model.var)
    idx = np.flatnonzero(inside)
    if tk.size == 1:
        sel = idx
        mean[sel] = np.asarray(knots.mean[0]) @ h
        var[sel] = np.einsum("i,cij,j->c", h, np.asarray(knots.cov[0]), h)
        return mean, var, inside
    for s in range(0, idx.size, QUERY_BLOCK):
        q = idx[s : s + QUERY_BLOCK]
        t = tq[q]
        j = np.clip(np.searchsorted(tk, t, side="right") - 1, 0, tk.size - 2)
        j0, j1 = int(j.min()), int(j.max()) + 2
        jj = j - j0
        km = np.asarray(knots.mean[j0:j1])
        kc = np.asarray(knots.cov[j0:j1])
        kx = np.asarray(knots.cross[j0:j1])
        tau = t - tk[j]
        # the interval's terms once per knot interval, the query's per query; only row 0 of each
        # block of P and A (h picks the first state of every block) and Qc[0, 0] are needed:
        # P0 = (Q(tau)[0, :] Phi(d - tau)^T) Q(d)^-1, A0 = Phi(tau)[0, :] - P0 Phi(d),
        # Qc00 = Q(tau)[0, 0] - P0 (Phi(d - tau) Q(tau)[:, 0])  (all 2 x 2 blocks, (Q, C, K1, 2))
        ju, inv = np.unique(j, return_inverse=True)
        Pd, Qd = (x_[inv] for x_ in transition_blocks(tk[ju + 1] - tk[ju], *par, batch_first=True))
        Pt, Qt = transition_blocks(tau, *par, batch_first=True)
        Pr, _ = transition_blocks(tk[j + 1] - t, *par, batch_first=True)
        # states without process noise (the offset c of block 0; a coherent mode, zeta = 0) are
        # their own conditional, x(t) = Phi(tau) x_a: Q(tau) is 0 in their rows, so P is 0 there
        # with any finite stand-in for the inverse of their zero Q(d)
        Qd[..., 0, 1, 1] = 1.0
        det = Qd[..., 0, 0] * Qd[..., 1, 1] - Qd[..., 0, 1] * Qd[..., 1, 0]
        det = np.where(det > 0, det, 1.0)
        q0 = Qt[..., 0, :]  # Q(tau)[0, :]
        u = np.stack([(q0 * Pr[..., 0, :]).sum(-1), (q0 * Pr[..., 1, :]).sum(-1)], -1)  # q0 Pr^T
        P0 = (
            np.stack(
                [
                    u[..., 0] * Qd[..., 1, 1] - u[..., 1] * Qd[..., 1, 0],
                    -u[..., 0] * Qd[..., 0, 1] + u[..., 1] * Qd[..., 0, 0],
                ],
                -1,
            )
            / det[..., None]
        )
        A0 = Pt[..., 0, :] - (P0[..., :, None] * Pd).sum(-2)
        w_ = (Pr * Qt[..., None, :, 0]).sum(-1)  # Phi(d - tau) Q(tau)[:, 0]
        Qc00 = Qt[..., 0, 0] - (P0 * w_).sum(-1)
        nq = t.size
        hA = A0.reshape(nq, 6, -1)
        hB = P0.reshape(nq, 6, -1)
        ma, mb = km[jj], km[jj + 1]
        mean[q] = (hA * ma).sum(-1) + (hB * mb).sum(-1)
        # h Cov h^T of x(t): the conditional's own part and the knots' joint covariance
        v = Qc00.sum(-1)
        a_, b_ = hA[..., None, :], hB[..., :, None]
        v += (a_ @ kc[jj] @ hA[..., :, None])[..., 0, 0]
        v += 2 * (a_ @ kx[jj] @ b_)[..., 0, 0]
        v += (hB[..., None, :] @ kc[jj + 1] @ b_)[..., 0, 0]
        var[q] = v
    return mean, var, inside


def pose_at(knots: Knots, model: MotionModel, t_query):
    """Target pose in ``cam`` and its 6 x 6 covariance at query times.

    Returns R_cam_tgt (Rotation of M, identity outside), t_cam_tgt (M, 3) m, cov (M, 6, 6) in
    (t m, theta_cam rad), inside (M,)."""
    mean, var, inside = channel_positions(knots, model, t_query)
    y = np.where(inside[:, None], mean, 0.0) @ model.M_inv.T
    cov = np.einsum("ic,mc,jc->mij", model.M_inv, np.where(inside[:, None], var, 0.0), model.M_inv)
    R, t = y_to_pose(y, model.R_nom, model.t_nom)
    t[~inside] = np.nan
    cov[~inside] = np.nan
    return R, t, cov, inside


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
        out.append(float(np.clip(np.sqrt(max(s2, 0.0)), *NOISE_SCALE_RANGE)))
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
        si, sl = noise_scales(data, model, info)
        data.s2_frame = data.s2_frame * si * si
        data.s2_laser = data.s2_laser * sl * sl
        info.update(image_noise_scale=round(si, 4), laser_noise_scale=round(sl, 4))
    return data, model, info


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
        from pipeline.chain import chain_to_body
        from pipeline.products import Sampled, frame_flags

        tq = np.asarray(t_query, float)
        R, t, cov, inside = pose_at(self.side.knots, self.side.model, tq)
        R_body_cam, t_body_cam, R_tgt_ant, t_tgt_ant = self.side.chain
        p, R_ba, c = chain_to_body(
            R_body_cam, t_body_cam, R, np.nan_to_num(t), R_tgt_ant, t_tgt_ant, np.nan_to_num(cov)
        )
        q = R_ba.as_quat() if len(tq) else np.zeros((0, 4))
        p[~inside], q[~inside], c[~inside] = np.nan, np.nan, np.nan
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
        return Sampled(
            p, q, c[:, :3, :3], np.diagonal(c[:, 3:, 3:], axis1=1, axis2=2).copy(), inside, **flags, bridged=bridged
        )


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


def open_samplers(tracks, motion_paths, cal: dict, max_gap_s: float) -> list:
    """Both sides' samplers of ``processing.estimator: smoother``: :class:`SmoothedSampler` from
    each side's ``motion.h5``, or :class:`FallbackSampler` where it holds no model."""
    out = []
    for side, track, path in zip(("ant1", "ant2"), tracks, motion_paths):
        sm_side, reason = open_motion(path, cal[side])
        if sm_side is None:
            log.warning(
                "%s: no motion model (%s): interpolated per frame, flag ANT%s_PER_FRAME", side, reason, side[-1]
            )
            out.append(FallbackSampler(track, max_gap_s))
        else:
            out.append(SmoothedSampler(track, sm_side, max_gap_s))
    return out


# --------------------------------------------------------------------------- motion.h5

#: layout version of ``motion.h5``
MOTION_VERSION = 2
_MODEL_FIELDS = ("t_nom", "M", "M_inv", "freqs_hz", "zeta", "var", "ou_var", "ou_tau_s", "offset_var")


def write_motion(path, cal, frames: dict, ranges: dict, log_name: str = "") -> dict:
    """Fit and smooth one side and write ``motion.h5``: the model, the knots (window by window:
    memory bounded by a window), the times of the measurements used. When no model can be
    fitted (:class:`FitError`) the file holds only ``fallback`` (the reason) and the side is
    interpolated per frame (flag ``ANTk_PER_FRAME``). Returns the info written."""
    import json

    from pipeline.io.h5 import H5Writer

    try:
        data, model, info = prepare(cal, frames, ranges)
    except (FitError, np.linalg.LinAlgError, ValueError, FloatingPointError) as err:
        reason = f"{type(err).__name__}: {err}"
        log.warning(
            "%s: no motion model (%s); this side falls back to per-frame interpolation, its pulses "
            "flagged ANT%s_PER_FRAME",
            log_name,
            reason,
            log_name[-1:] or "k",
        )
        with H5Writer(path, {"version": MOTION_VERSION, "fallback": reason}) as w:
            w.create("/knots/t_s", None, None, data=np.zeros(0))
        return {"fallback": reason}
    dt = info["frame_interval_s"]
    n = count_knots(data, dt)
    K, ns = len(model.freqs_hz), model.n_state
    used_f = np.ones(data.t_frame_s.size, bool)
    used_l = np.ones(data.t_laser_s.size, bool)
    need = n * 6 * (ns + 2 * ns * ns) * 8
    with H5Writer(path, {"version": MOTION_VERSION, "fallback": ""}, need) as w:
        w.create("/model/q_nom_xyzw", None, None, data=model.R_nom.as_quat())
        for f in _MODEL_FIELDS:
            w.create(f"/model/{f}", None, None, data=np.asarray(getattr(model, f), float))
        w.create("/model/laser_gain", None, None, data=np.float64(model.laser_gain))
        w.create("/knots/t_s", (n,), np.float64)
        w.create("/knots/is_frame", (n,), np.bool_)
        w.create("/knots/mean", (n, 6, ns), np.float64)
        w.create("/knots/cov", (n, 6, ns, ns), np.float64)
        w.create("/knots/cross", (n, 6, ns, ns), np.float64)
        a = 0
        for kn in smooth_windows(data, model, dt, used_f, used_l, info):
            for f in ("t_s", "is_frame", "mean", "cov", "cross"):
                w.write(f"/knots/{f}", a, getattr(kn, f))
            a += len(kn)
        if a != n:
            raise RuntimeError(f"{path}: {a} knots smoothed, {n} expected")
        w.create("/t_frames_s", None, None, data=data.t_frame_s[used_f])
        w.create("/t_laser_s", None, None, data=data.t_laser_s[used_l])
        info.update(knots=n, modes=K)
        w.create("/info", None, None, data=np.bytes_(json.dumps(info, sort_keys=True)))
    return info


class _LazyKnots:
    """:class:`Knots` whose arrays are the datasets of an open ``motion.h5`` (read by slices)."""

    def __init__(self, f):
        g = f["knots"]
        self.t_s = g["t_s"][()]
        self.mean, self.cov, self.cross, self.is_frame = g["mean"], g["cov"], g["cross"], g["is_frame"]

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
            "rerun smooth_motion (snakemake reruns it when pipeline/smoother.py changes)",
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
        _LazyKnots(f),
        f["t_frames_s"][()],
        f["t_laser_s"][()],
        (cal.R_body_cam, np.asarray(cal.t_body_cam, float), cal.R_tgt_ant, np.asarray(cal.t_tgt_ant, float)),
        info,
    )
    side.file = f
    return side, ""
