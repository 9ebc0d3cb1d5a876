"""The continuous-time estimator (pipeline.smoother, issue 11) against known truth.

Flights are simulated at the measurement level (pipeline.studies.smoother.simulate: the
simulator's geometry and motion, Gaussian LED centres and laser readings, each frame solved by
the pipeline's resection): seconds, not minutes. Tolerances: the per-frame errors are at the
measurement noise (~0.14 mm, ~0.6"); the smoother averages over the flight, so its errors must be
several times smaller, and its sigmas must describe its errors. A single short flight has only a
few independent error samples after smoothing (the modes' amplitudes and phases), so the RMS
error/sigma of one flight scatters by ~25 % around 1 (docs/accuracy.md): the bands here are
[0.55, 1.6], which a sigma that ignores the motion between frames (per-frame: 5.7 on the 30 Hz
flight) or a doubled sigma (0.5) fails.
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.linalg import expm
from scipy.spatial.transform import Rotation

from pipeline import smoother as sm
from pipeline.flags import Flag
from pipeline.products import SigmaPolicy, baseline_at
from pipeline.studies import smoother as st

FAST = {
    "ant1": [
        {"freq_hz": 11.3, "amp_m": 0.0008, "amp_rad": 0.00016},
        {"freq_hz": 12.8, "amp_m": 0.0005, "amp_rad": 0.0001},
    ],
    "ant2": [
        {"freq_hz": 11.7, "amp_m": 0.0007, "amp_rad": 0.00014},
        {"freq_hz": 13.0, "amp_m": 0.0006, "amp_rad": 0.00012},
    ],
}


def scenario(**over):
    sc = st.merge(st.DEFAULTS, {"seed": 7, "duration_s": 2.0, "radar": {"prf_hz": 1000.0}})
    return st.merge(sc, over)


@pytest.fixture(scope="module")
def fast30():
    """30 Hz cameras, wing modes up to 13 Hz: cubic interpolation between frames fails here."""
    sc = scenario(camera={"rate_hz": 30.0})
    sc = st.merge(sc, {"sides": {s: {"modes": sc["sides"][s]["modes"] + FAST[s]} for s in FAST}})
    return st.simulate(sc)


@pytest.fixture(scope="module")
def occluded():
    """All LEDs of antenna 1 hidden for 0.2 s, antenna 2's laser silent for 0.3 s."""
    fl = st.simulate(scenario(), occlusion=("ant1", 0.8, 0.2))
    fl2 = st.simulate(scenario(), laser_silent=("ant2", 0.9, 0.3))
    return fl, fl2


def test_transition_is_the_resonators_exact_discretisation():
    f, z, var, dt = 7.3, 0.03, 2.5, 0.013
    Phi, Q = sm.transition(
        np.array([dt]), np.array([1.0]), np.array([0.5]), np.array([f]), np.array([[z]]), np.array([[var]])
    )
    w = 2 * np.pi * f
    F = np.array([[0, w], [-w, -2 * z * w]])  # states (q, q'/w)
    qc = 4 * z * w * var  # white noise giving the stationary variance var
    A = np.block([[-F, np.array([[0, 0], [0, qc]])], [np.zeros((2, 2)), F.T]]) * dt
    E = expm(A)  # Van Loan
    Phi_ref = E[2:, 2:].T
    np.testing.assert_allclose(Phi[0, 0, 2:, 2:], Phi_ref, atol=1e-14)
    np.testing.assert_allclose(Q[0, 0, 2:, 2:], Phi_ref @ E[:2, 2:], rtol=1e-10)
    np.testing.assert_allclose(Q[0, 0, 0, 0], 1 - np.exp(-2 * dt / 0.5), rtol=1e-12)
    # block 0, (p, c) = (offset + OU, offset): p' = (c - p) / tau + noise, c' = 0 (Van Loan)
    tau, ou_var = 0.5, 1.0
    F0 = np.array([[-1 / tau, 1 / tau], [0.0, 0.0]])
    A = np.block([[-F0, np.diag([2 * ou_var / tau, 0.0])], [np.zeros((2, 2)), F0.T]]) * dt
    E = expm(A)
    np.testing.assert_allclose(Phi[0, 0, :2, :2], E[2:, 2:].T, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(Q[0, 0, :2, :2], E[2:, 2:].T @ E[:2, 2:], rtol=1e-10, atol=1e-15)
    # a nearly undamped mode keeps its digits (no 1 - (1 - eps) cancellation)
    _, Q = sm.transition(
        np.array([1e-3]), np.array([1.0]), np.array([1.0]), np.array([5.0]), np.array([[1e-9]]), np.array([[1e6]])
    )
    np.testing.assert_allclose(Q[0, 0, 3, 3], 1e6 * 4e-9 * 2 * np.pi * 5.0 * 1e-3, rtol=1e-3)


def test_conditional_between_knots_is_exact_at_the_knots_and_grows_between():
    fl = st.simulate(scenario(duration_s=1.0))
    s = sm.smooth_side(fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"])
    kn = s.knots
    mean, var, inside = sm.channel_positions(kn, s.model, kn.t_s[10:12])
    h = sm.h_vector(len(s.model.freqs_hz))
    np.testing.assert_allclose(mean, kn.mean[10:12] @ h, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(var, np.einsum("i,kcij,j->kc", h, kn.cov[10:12], h), rtol=1e-6)
    mid = 0.5 * (kn.t_s[10] + kn.t_s[11])
    _, v_mid, _ = sm.channel_positions(kn, s.model, [mid])
    assert np.all(v_mid[0] >= 0.999 * np.minimum(var[0], var[1]))


def test_never_extrapolated_past_the_measured_span(occluded):
    fl, _ = occluded
    side = sm.smooth_side(fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"])
    samp = sm.SmoothedSampler(st.track_of(fl.frames["ant1"]), side, st.MAX_GAP_S)
    t0, t1 = side.knots.t_s[0], side.knots.t_s[-1]
    s = samp(np.array([t0 - 1e-3, t0, 0.5 * (t0 + t1), t1, t1 + 1e-3]))
    assert s.inside.tolist() == [False, True, True, True, False]
    assert np.isnan(s.p_body[[0, 4]]).all() and np.isfinite(s.p_body[1:4]).all()
    assert np.isnan(s.pos_cov[[0, 4]]).all()


def test_smoother_beats_per_frame_and_its_sigmas_hold_on_a_30hz_flight(fast30):
    pf = st.evaluate(fast30, "per_frame")
    sm_ = st.evaluate(fast30, "smoother")
    # per-frame: the 11-13 Hz modes between 30 Hz frames are in no sigma (issue 11, item 2)
    assert pf["roll_err_over_sigma"] > 3.0 and pf["roll_rms_arcsec"] > 2.0
    assert sm_["roll_rms_arcsec"] < 0.5 and sm_["length_rms_mm"] < 0.6 * pf["length_rms_mm"]
    for k in ("length_err_over_sigma", "roll_err_over_sigma"):
        assert 0.55 < sm_[k] < 1.6, (k, sm_[k])
    assert sm_["valid_pct"] >= pf["valid_pct"] - 0.01
    assert len(sm_["modes"]["ant1"]) == 5 and len(sm_["modes"]["ant2"]) == 5  # all modes found


def test_gaps_are_bridged_with_honest_sigmas_and_flagged(occluded):
    fl_occ, fl_sil = occluded
    pf = st.evaluate(fl_occ, "per_frame")
    s = st.evaluate(fl_occ, "smoother")
    assert pf["gap_valid_pct"] == 0.0 and s["gap_valid_pct"] == 100.0
    assert 0.5 < s["gap_length_err_over_sigma"] < 2.0 and 0.5 < s["gap_roll_err_over_sigma"] < 2.0
    pf = st.evaluate(fl_sil, "per_frame")
    s = st.evaluate(fl_sil, "smoother")
    assert s["gap_length_rms_mm"] < 0.5 * pf["gap_length_rms_mm"]
    assert 0.5 < s["gap_length_err_over_sigma"] < 2.0
    # the bridged pulses carry ANT1_BRIDGED (info), the others do not
    (s1, s2), _ = st.samplers(fl_occ, "smoother")
    radar = {"look_angle": 0.785, "slant_range": 7071.0}
    out = baseline_at(fl_occ.t_pulse, s1, s2, fl_occ.pos, radar, st.MAX_GAP_S, sigma_policy=st.POLICY)
    _, a, b = fl_occ.gaps["ant1"]
    in_gap = (fl_occ.t_pulse > a + 0.03) & (fl_occ.t_pulse < b - 0.03)
    bridged = (out["/quality/flags"] & np.uint32(Flag.ANT1_BRIDGED)) != 0
    assert bridged[in_gap].all() and not bridged[(fl_occ.t_pulse < a - 0.05) | (fl_occ.t_pulse > b + 0.05)].any()
    assert out["/quality/valid"][in_gap].all()
    # a sigma policy tighter than the estimate's sigmas invalidates the pulses, side named
    tight = baseline_at(fl_occ.t_pulse, s1, s2, fl_occ.pos, radar, st.MAX_GAP_S, sigma_policy=SigmaPolicy(1e-7, 1.0))
    assert not tight["/quality/valid"].any()
    assert np.all(tight["/quality/flags"][in_gap] & np.uint32(Flag.ANT1_NO_MEASUREMENT | Flag.ANT2_NO_MEASUREMENT))


def test_a_side_without_enough_frames_falls_back_to_per_frame(tmp_path, occluded):
    fl, _ = occluded
    frames = {k: v.copy() for k, v in fl.frames["ant1"].items()}
    frames["/ok"][sm.MIN_FRAMES // 2 :] = False  # too few usable frames
    path = tmp_path / "motion.h5"
    info = sm.write_motion(path, fl.cal["ant1"], frames, fl.ranges["ant1"], log_name="ant1")
    assert "usable frames" in info["fallback"]
    frames_none = {k: v.copy() for k, v in fl.frames["ant1"].items()}
    frames_none["/ok"][:] = False  # no usable frame at all
    sm.write_motion(tmp_path / "none.h5", fl.cal["ant1"], frames_none, fl.ranges["ant1"], log_name="ant1")
    ok_path = tmp_path / "ok.h5"
    sm.write_motion(ok_path, fl.cal["ant2"], fl.frames["ant2"], fl.ranges["ant2"], log_name="ant2")
    tracks = (st.track_of(frames), st.track_of(fl.frames["ant2"]))
    (s1, s2), used = sm.open_samplers(tracks, [path, ok_path], fl.cal, st.MAX_GAP_S)
    assert isinstance(s1, sm.FallbackSampler) and isinstance(s2, sm.SmoothedSampler)
    assert used["ant1"].startswith("per_frame: no motion model") and used["ant2"] == "smoother"
    radar = {"look_angle": 0.785, "slant_range": 7071.0}
    out = baseline_at(fl.t_pulse, s1, s2, fl.pos, radar, st.MAX_GAP_S, sigma_policy=st.POLICY)
    fb = (out["/quality/flags"] & np.uint32(Flag.ANT1_PER_FRAME)) != 0
    assert fb.any() and not (out["/quality/flags"] & np.uint32(Flag.ANT2_PER_FRAME)).any()
    (s0, _), _ = sm.open_samplers(
        (st.track_of(frames_none), tracks[1]), [tmp_path / "none.h5", ok_path], fl.cal, st.MAX_GAP_S
    )
    assert not baseline_at(fl.t_pulse, s0, s2, fl.pos, radar, st.MAX_GAP_S, sigma_policy=st.POLICY)[
        "/quality/valid"
    ].any()


def test_motion_file_is_deterministic_and_the_sampler_reads_it_as_in_memory(tmp_path, occluded):
    fl, _ = occluded
    a, b = tmp_path / "a.h5", tmp_path / "b.h5"
    for p in (a, b):
        sm.write_motion(p, fl.cal["ant2"], fl.frames["ant2"], fl.ranges["ant2"], log_name="ant2")
    assert a.read_bytes() == b.read_bytes()
    side_file, _ = sm.open_motion(a, fl.cal["ant2"])
    side_mem = sm.smooth_side(fl.cal["ant2"], fl.frames["ant2"], fl.ranges["ant2"])
    tr = st.track_of(fl.frames["ant2"])
    t = fl.t_pulse[::7]
    x, y = sm.SmoothedSampler(tr, side_file, 0.05)(t), sm.SmoothedSampler(tr, side_mem, 0.05)(t)
    np.testing.assert_array_equal(x.p_body, y.p_body)
    np.testing.assert_array_equal(x.pos_cov, y.pos_cov)
    side_file.file.close()


def test_windows_bound_the_memory_and_keep_the_sigmas_honest(monkeypatch, occluded):
    """Smoothing in windows (with overlaps) uses less of the flight per knot than one window:
    its sigmas are not smaller and it differs from the whole-flight estimate within them."""
    fl, _ = occluded
    one = sm.smooth_side(fl.cal["ant2"], fl.frames["ant2"], fl.ranges["ant2"])
    monkeypatch.setattr(sm, "WINDOW_S", 0.5)
    monkeypatch.setattr(sm, "OVERLAP_S", 0.25)
    many = sm.smooth_side(fl.cal["ant2"], fl.frames["ant2"], fl.ranges["ant2"], model=one.model)
    assert many.info["windows"] == 4 and len(many.knots) == len(one.knots)
    t = np.linspace(one.knots.t_s[0], one.knots.t_s[-1], 997)
    m1, v1, _ = sm.channel_positions(one.knots, one.model, t)
    m2, v2, _ = sm.channel_positions(many.knots, one.model, t)
    assert np.all(v2 >= 0.99 * v1)
    assert np.max(np.abs(m1 - m2) / np.sqrt(v2)) < 3.0


def _inverse(A):
    """The inverse of a small matrix by Gauss-Jordan elimination with partial pivoting in A's
    dtype (np.linalg has no extended precision)."""
    n = A.shape[0]
    X = np.concatenate([A, np.eye(n, dtype=A.dtype)], 1)
    for c in range(n):
        p = c + int(np.argmax(np.abs(X[c:, c])))
        X[[c, p]] = X[[p, c]]
        X[c] /= X[c, c]
        X -= np.outer(X[:, c], X[c]) * (np.arange(n) != c)[:, None]
    return X[:, n:]


def _textbook_smoother(ev, model, knot):
    """The sequential Kalman filter and Rauch-Tung-Striebel smoother with dense matrices, per
    channel, as in the textbooks (the oracle of :func:`pipeline.smoother.rts_smooth`); the prior
    of block 0, (offset + OU, offset), is ``[[ou_var + offset_var, offset_var], [offset_var,
    offset_var]]``. In extended precision (np.longdouble, 18 digits): with the diffuse offset
    prior (variances 1e4 against an OU term of 1e-3) the textbook form ``P_f + G (P_s - P_p)
    G^T`` loses ~1e-8 of the sigmas in float64 (against a 40-digit reference, where the chunked
    smoother is within 2e-11)."""
    ld = np.longdouble
    C = ev.z.shape[1]
    K = len(model.freqs_hz)
    n = 2 * (K + 1)
    h = sm.h_vector(K)
    E = len(ev.t_s)
    dts = np.diff(ev.t_s, prepend=ev.t_s[0])
    Phi, Q = (a.astype(ld) for a in sm.transition(dts, *model.params()))
    kn = np.flatnonzero(knot)
    out_m, out_c, out_x = np.zeros((kn.size, C, n)), np.zeros((kn.size, C, n, n)), np.zeros((kn.size, C, n, n))
    res, rv = np.full((E, C), np.nan), np.full((E, C), np.nan)
    for c in range(C):
        x = np.zeros(n, ld)
        P = np.diag(np.r_[model.ou_var[c] + model.offset_var[c], model.offset_var[c], np.repeat(model.var[c], 2)])
        P[0, 1] = P[1, 0] = model.offset_var[c]
        P = P.astype(ld)
        xf, Pf, xp, Pp = [], [], [], []
        for i in range(E):
            x, P = Phi[i, c] @ x, Phi[i, c] @ P @ Phi[i, c].T + Q[i, c]
            xp.append(x)
            Pp.append(P)
            if np.isfinite(ev.z[i, c]):
                k = P @ h / (h @ P @ h + ev.r[i])
                x, P = x + k * (ev.z[i, c] - h @ x), P - np.outer(k, h @ P)
            xf.append(x)
            Pf.append(P)
        xs, Ps = [None] * E, [None] * E
        Gs = [None] * E
        xs[-1], Ps[-1] = xf[-1], Pf[-1]
        for i in range(E - 2, -1, -1):
            Gs[i] = Pf[i] @ Phi[i + 1, c].T @ _inverse(Pp[i + 1])
            xs[i] = xf[i] + Gs[i] @ (xs[i + 1] - xp[i + 1])
            Ps[i] = Pf[i] + Gs[i] @ (Ps[i + 1] - Pp[i + 1]) @ Gs[i].T
        for j, (a, b) in enumerate(zip(kn, np.r_[kn[1:], -1])):
            out_m[j, c], out_c[j, c] = xs[a], Ps[a]
            if b >= 0:
                prod = np.eye(n)
                for i in range(a, b):
                    prod = prod @ Gs[i]
                out_x[j, c] = prod @ Ps[b]
        res[:, c] = ev.z[:, c] - np.array([h @ v for v in xs])
        rv[:, c] = ev.r - np.array([h @ M @ h for M in Ps])
    return out_m, out_c, out_x, res, rv


@pytest.mark.parametrize("seed", [0, 1])
def test_the_chunked_smoother_is_the_sequential_one(seed):
    """rts_smooth (time chunks batched, Sarkka & Garcia-Fernandez's elements between them) gives
    the textbook sequential filter + RTS smoother's knots and residuals, for any number of chunks,
    on random models and time lines (frames, laser readings, unused events, gaps, two events at
    the same time). The models are the fit's: each channel's offset a random constant of a
    diffuse prior coupled to the position (block 0's second state), coherent modes (zeta = 0)
    and a channel without OU term (the fit's "none": a tiny variance at 1000 s)."""
    rng = np.random.default_rng(seed)
    K, C = 2, 6
    zeta = 10.0 ** rng.uniform(-7, -1.5, (C, K))
    zeta[rng.random((C, K)) < 0.3] = 0.0
    zeta[0, 0] = 0.0
    ou_var, ou_tau = 10.0 ** rng.uniform(-1, 3, C), 10.0 ** rng.uniform(-1, 3, C)
    ou_var[5], ou_tau[5] = 1e-3, 1e3
    model = sm.MotionModel(
        Rotation.identity(),
        np.zeros(3),
        np.eye(6),
        np.eye(6),
        1.0,
        np.sort(rng.uniform(1.0, 12.0, K)),
        zeta,
        10.0 ** rng.uniform(-1, 3, (C, K)),
        ou_var,
        ou_tau,
        10.0 ** rng.uniform(1, 4, C),
    )
    tf = np.cumsum(rng.uniform(0.008, 0.012, 160))
    tf = np.delete(tf, np.arange(60, 75))  # a gap of the frames
    tl = np.sort(rng.uniform(tf[0], tf[-1], 90))
    tl[3] = tf[10]  # a reading at a frame's time
    data = sm.SideData(
        tf,
        rng.standard_normal((tf.size, C)) * 3 + rng.normal(0.0, 30.0, C),
        rng.uniform(0.8, 1.2, tf.size),
        tl,
        rng.standard_normal(tl.size),
        np.full(tl.size, 0.5),
    )
    ev = sm.make_events(data)
    ev.z[rng.random(len(ev.t_s)) < 0.05] = np.nan  # unused measurements
    knot = ev.is_frame | (rng.random(len(ev.t_s)) < 0.2)
    m0, c0, x0, r0, v0 = _textbook_smoother(ev, model, knot)
    s = np.sqrt(np.einsum("kcii->kci", c0))
    ss = s[..., :, None] * s[..., None, :]
    ss_next = s[..., :, None] * np.roll(s, -1, axis=0)[..., None, :]
    m = np.isfinite(ev.z)  # the residuals where measured (NaN elsewhere)
    for n_chunks in (None, 1, 3, 11, 40):
        for smooth in (sm.rts_smooth, sm.smooth_line):  # channels on their own event lines, or all on one
            kn, res, rv = smooth(ev, model, knot, n_chunks=n_chunks)
            np.testing.assert_allclose(kn.mean / s, m0 / s, rtol=0, atol=1e-9)
            np.testing.assert_allclose(kn.cov / ss, c0 / ss, rtol=0, atol=1e-9)
            np.testing.assert_allclose(kn.cross / ss_next, x0 / ss_next, rtol=0, atol=1e-9)
            np.testing.assert_allclose(res[m] / np.sqrt(v0[m]), r0[m] / np.sqrt(v0[m]), rtol=0, atol=1e-9)
            np.testing.assert_allclose(rv[m], v0[m], rtol=1e-9)
            assert kn.cross[-1].max() == 0.0
    assert np.isnan(sm.rts_smooth(ev, model, knot)[2][~m]).all()


def test_the_chunked_likelihood_is_the_sequential_one():
    """kalman_loglik in time chunks (small batches) gives the sequential pass's log-likelihoods,
    innovations and their variances; transition_blocks gives every member the numbers of its own
    parameters also where a batch repeats them (the fit's candidates). With the offset coupled
    (offset_var) and coherent modes."""
    rng = np.random.default_rng(5)
    fl = st.simulate(scenario(duration_s=1.0))
    data, basis, _ = sm.side_data(fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"])
    ev = sm.make_events(data)
    ev.z[rng.random(len(ev.t_s)) < 0.05] = np.nan
    K = 2
    par = (10.0 ** rng.uniform(-1, 3, 6), 10.0 ** rng.uniform(-1, 3, 6), np.array([1.3, 4.1]))
    zeta, var = 10.0 ** rng.uniform(-7, -1.5, (6, K)), 10.0 ** rng.uniform(-1, 3, (6, K))
    zeta[::2, 0] = 0.0
    off = sm.offset_prior_var(data.w_frame)
    ll0, inn0, S0 = sm.kalman_loglik(ev, *par, zeta, var, off, np.arange(6), innovations=True, n_chunks=1)
    for n_chunks in (None, 3, 17):
        ll, inn, S = sm.kalman_loglik(ev, *par, zeta, var, off, np.arange(6), innovations=True, n_chunks=n_chunks)
        np.testing.assert_allclose(ll, ll0, rtol=1e-11)
        # 1e-8: the diffuse offset prior (2e6 frame variances in channel 4) costs both float64
        # filters digits in their first updates: against a 40-digit reference the sequential
        # one's innovations are off by 1.7e-9 of their sigma, the chunked one's by 3.1e-9
        np.testing.assert_allclose(inn / np.sqrt(S0), inn0 / np.sqrt(S0), rtol=0, atol=1e-8)
        np.testing.assert_allclose(S, S0, rtol=1e-9)
    rep = lambda a: np.concatenate([a, a[::-1]])  # noqa: E731
    F2, Q2 = sm.transition_blocks(np.diff(ev.t_s), rep(par[0]), rep(par[1]), par[2], rep(zeta), rep(var))
    F1, Q1 = sm.transition_blocks(np.diff(ev.t_s), *par, zeta, var)
    assert np.array_equal(F2[..., :6], F1) and np.array_equal(Q2[..., 6:], Q1[..., ::-1])


def test_chunks_start_where_the_running_cross_covariance_can_restart():
    rng = np.random.default_rng(4)
    knot = rng.random(500) < 0.3
    knot[:40] = knot[-30:] = False
    kn = np.flatnonzero(knot)
    for n in (1, 5, 17, 100):
        st_ = sm.chunk_starts(knot, n)
        assert st_[0] == 0 and np.all(np.diff(st_) > 0) and st_[-1] < knot.size
        ok = (st_ <= kn[0]) | (st_ > kn[-1]) | knot[np.maximum(st_ - 1, 0)]
        assert ok.all()
        assert abs(st_.size - n) <= max(1, n // 5)


def test_conditional_rows_are_the_dense_conditional():
    """conditional_rows (closed forms per block, Phi(d - tau) from the terms of d and tau) gives
    the position rows of the dense conditional A = Phi(tau) - P Phi(d), P = Q(tau) Phi(d -
    tau)^T Q(d)^-1 and h (Q(tau) - P Phi(d - tau) Q(tau)) h^T, Q(d)^-1 on the states with process
    noise (the offset, block 0's second state, moves the position through Phi's (0, 1) entry;
    a coherent mode, zeta = 0, has none)."""
    rng = np.random.default_rng(2)
    K, C = 3, 6
    zeta = 10.0 ** rng.uniform(-9, -0.5, (C, K))
    zeta[::2, 1] = 0.0
    model = sm.MotionModel(
        Rotation.identity(), np.zeros(3), np.eye(6), np.eye(6), 1.0,
        np.array([1.3, 4.1, 8.7]), zeta, 10.0 ** rng.uniform(-1, 3, (C, K)),
        10.0 ** rng.uniform(-1, 3, C), 10.0 ** rng.uniform(-2, 3, C), 10.0 ** rng.uniform(1, 4, C),
    )  # fmt: skip
    d = np.r_[rng.uniform(0.003, 0.02, 40), 0.3]
    tau = d * np.r_[rng.uniform(0, 1, 40), 0.5]
    tau[0], tau[1] = 0.0, d[1]
    hA, hP, q_w = sm.conditional_rows(tau, d, model)
    par = model.params()
    Pt, Qt = sm.transition(tau, *par)
    Pr, _ = sm.transition(d - tau, *par)
    Pd, Qd = sm.transition(d, *par)
    none = np.all(Qd == 0.0, axis=-1)  # states without process noise: any finite stand-in
    Qd[none] += np.eye(Qd.shape[-1])[np.nonzero(none)[-1]]
    P = Qt @ np.swapaxes(Pr, -1, -2) @ np.linalg.inv(Qd)
    A = Pt - P @ Pd
    W = Qt - P @ Pr @ Qt
    h = sm.h_vector(K)
    np.testing.assert_allclose(hP, np.einsum("i,mcij->mcj", h, P), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(hA, np.einsum("i,mcij->mcj", h, A), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(q_w, np.einsum("i,mcij,j->mc", h, W, h), rtol=1e-7, atol=1e-14 * q_w.max())
    np.testing.assert_array_equal(hA[0], np.tile(h, (C, 1)))  # tau = 0: h x_a
    np.testing.assert_array_equal(hP[0], 0.0)
    # tau = d: h x_b, but a coherent mode's from x_a (x_b = Phi(d) x_a there, no process noise)
    coh = np.repeat(np.c_[np.zeros(C, bool), zeta == 0.0], 2, axis=1)
    np.testing.assert_allclose(hP[1], np.where(coh, 0.0, h), rtol=0, atol=1e-12)
    np.testing.assert_allclose(hA[1], np.where(coh, np.einsum("i,cij->cj", h, Pd[1]), 0.0), rtol=0, atol=1e-12)
    assert np.all(hA[2:, :, 1] > 0)  # the offset moves the position between the knots


def test_the_samplers_chain_is_chain_to_body():
    """antenna_at (the sampler's pose and covariance) equals pipeline.chain.chain_to_body of the
    pose and covariance the channel positions give."""
    from pipeline.chain import chain_to_body

    fl = st.simulate(scenario(duration_s=1.0))
    s = sm.smooth_side(fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"])
    t = np.linspace(s.knots.t_s[0] - 0.01, s.knots.t_s[-1], 301)
    p, q, pos_cov, att_var, inside = sm.antenna_at(s, t)
    mean, var, ins = sm.channel_positions(s.knots, s.model, t)
    m = s.model
    y = mean[ins] @ m.M_inv.T
    cov = np.einsum("ic,mc,jc->mij", m.M_inv, var[ins], m.M_inv)
    R, t_ct = sm.y_to_pose(y, m.R_nom, m.t_nom)
    p0, R0, c0 = chain_to_body(*s.chain[:2], R, t_ct, *s.chain[2:], cov)
    assert np.array_equal(inside, ins) and not inside[0] and np.isnan(p[0]).all()
    np.testing.assert_allclose(p[ins], p0, rtol=0, atol=1e-12)
    np.testing.assert_allclose(q[ins], R0.as_quat(), rtol=0, atol=1e-14)  # the same sign too
    np.testing.assert_allclose(pos_cov[ins], c0[:, :3, :3], rtol=1e-10, atol=1e-24)
    np.testing.assert_allclose(att_var[ins], np.diagonal(c0[:, 3:, 3:], axis1=1, axis2=2), rtol=1e-10)


def test_knots_pack_and_unpack_exactly(tmp_path):
    """motion.h5's knot layout (every state, covariances packed) round-trips the smoother's knots
    exactly; a file of an older layout is an InputError naming it."""
    import h5py

    from pipeline.errors import InputError

    fl = st.simulate(scenario(duration_s=1.0))
    kn = sm.smooth_side(fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"]).knots
    n = kn.mean.shape[-1]
    packed = sm.pack_knots(kn.mean, kn.cov, kn.cross)
    assert sum(a.size for a in packed) == len(kn) * 6 * (n + n * (n + 1) // 2 + n * n)
    for kind, a, full in zip(("mean", "cov", "cross"), packed, (kn.mean, kn.cov, kn.cross[:-1])):
        back = sm.unpack_knots(kind, a, n)
        np.testing.assert_array_equal(back[: len(full)], full)

    path = tmp_path / "motion.h5"
    with h5py.File(path, "w") as f:
        f.attrs["version"] = 2
    with pytest.raises(InputError, match=r"motion\.h5: version = 2: motion\.h5 layout 2; this code reads layout 3"):
        sm.open_motion(path, fl.cal["ant1"])


def test_sigmas_of_coherent_motion_are_the_data_s_own_and_hold_across_a_gap():
    """Coherent modes (pure sinusoids, as the simulator's) of up to 220 frame sigmas and offsets
    of ~100 (the least-squares offset the demo's 1.3 Hz mode leaves is ~30): any process noise the
    data do not ask for (a random walk of the offset, a floor on the dampings, an OU term fitted
    to noise) makes the sigmas too large, most of all across a gap. Before the offset was its own
    random constant and each process-noise term had to be significant: sigmas 1.38-2.02x the
    least-squares posterior's in every flight, RMS error/sigma 0.94 outside and 0.83 inside a
    0.4 s gap. Channel-level flights (no geometry: the channel basis is the identity), the mode
    frequencies given (their estimation is tested elsewhere); six flights, each smoothed with its
    fitted model for 25 draws of the noise: ~6000 degrees of freedom (150 draws x 6 channels x 7
    parameters) per figure, so its RMS error/sigma is known to ~1-2 %; the band is +-10 %."""
    freqs = np.array([1.3, 4.1, 8.7])
    amp = 0.25 * np.array(
        [[5.3, 1.35, 0.34], [88, 19, 4.2], [890, 177, 44], [166, 34, 8.2], [620, 127, 32], [127, 24, 6.0]]
    )  # the demo's ant1 in w units (channel x mode), a quarter
    rate, dur, gap, s2_laser = 50.0, 2.0, (0.9, 0.4), 0.054
    tf = np.arange(0.0, dur, 1 / rate)
    tl = tf[:-1] + 0.3 / rate
    tf = tf[(tf < gap[0]) | (tf >= gap[0] + gap[1])]
    tq = np.linspace(tf[0], tf[-1], 300)
    in_gap = (tq >= gap[0]) & (tq < gap[0] + gap[1])
    basis = (Rotation.identity(), np.zeros(3), np.eye(6), np.eye(6), 1.0)
    rng = np.random.default_rng(3)
    z2, ratio = [], []
    for _ in range(6):
        phase = rng.uniform(0, 2 * np.pi, amp.shape)
        offset = rng.normal(0.0, 100.0, 6)

        def truth(t):
            return offset + np.sum(amp * np.sin(2 * np.pi * freqs * t[:, None, None] + phase), axis=2)

        wf, wl, wq = truth(tf), truth(tl)[:, 0], truth(tq)

        def draw():
            return sm.SideData(
                tf,
                wf + rng.normal(size=wf.shape),
                np.ones(tf.size),
                tl,
                wl + rng.normal(0.0, np.sqrt(s2_laser), tl.size),
                np.full(tl.size, s2_laser),
            )

        data = draw()
        model = sm.fit_model(data, basis, freqs_hz=freqs)
        si, sl = sm.noise_scales(data, model, model.info)
        for r in range(25):
            d = data if r == 0 else draw()
            d.s2_frame, d.s2_laser = d.s2_frame * si * si, d.s2_laser * sl * sl
            kn, _, _ = sm.smooth(d, model, 1 / rate)
            mean, var, _ = sm.channel_positions(kn, model, tq)
            z2.append((wq - mean) ** 2 / var)
            if r == 0:  # the posterior of offset (free) + sinusoids (the model's priors) by least squares
                H = [
                    np.column_stack([np.ones_like(t)] + [g(2 * np.pi * f * t) for f in freqs for g in (np.cos, np.sin)])
                    for t in (d.t_frame_s, d.t_laser_s, tq)
                ]
                v_ls = np.empty_like(var)
                for c in range(6):
                    info = np.diag(np.concatenate([[0.0], np.repeat(1 / model.var[c], 2)]))
                    info += H[0].T @ (H[0] / d.s2_frame[:, None])
                    if c == 0:
                        info += H[1].T @ (H[1] / d.s2_laser[:, None])
                    v_ls[:, c] = np.einsum("ti,ij,tj->t", H[2], np.linalg.inv(info), H[2])
                ratio.append(np.mean(var / v_ls))
    z2 = np.array(z2)
    for sel in (~in_gap, in_gap):  # before: 0.94 and 0.83
        rms = float(np.sqrt(z2[:, sel].mean()))
        assert 0.9 < rms < 1.1, (rms, np.sqrt(z2[:, sel].mean(axis=(0, 1))))
    # no process noise the data do not ask for (one of the six flights keeps a fast OU term in
    # channel 0 at 2x the variance, a false alarm of likelihood gain 6.4); before: 1.38-2.02
    assert 0.99 < np.median(ratio) < 1.01, ratio


# --------------------------------------------------------------------------- the guard (issue 21, step 0)


class _SteppedWing:
    """A wing whose target also moves in ``n`` steps of ``step_m`` (body) every ``every_s``,
    from ``first_s`` after the flight's start: the paper's step experiment (Table 5)."""

    def __init__(self, wing, step_m, every_s=0.4, first_s=0.2, n=10):
        self.wing, self.step_m, self.every_s, self.first_s, self.n = wing, np.asarray(step_m), every_s, first_s, n
        self.modes = wing.modes

    def pose(self, t_gps_s, t0_gps_s):
        R, p = self.wing.pose(t_gps_s, t0_gps_s)
        t = np.atleast_1d(np.asarray(t_gps_s, float)) - t0_gps_s
        k = np.clip(np.floor((t - self.first_s) / self.every_s) + 1, 0, self.n)
        return R, p + k[:, None] * self.step_m


def test_guard_a_model_fitted_on_part_of_the_flight_serves_no_pulse(tmp_path, monkeypatch, occluded):
    """A model fitted on one stretch and frozen drifts away from the data elsewhere (issue 21,
    item 5): until the smoother tests its own model, such a side is interpolated per frame,
    and the file, the samplers and the provenance's estimator say why."""
    fl, _ = occluded
    monkeypatch.setattr(sm, "FIT_MAX_EVENTS", 300)  # the stretch shorter than the 2 s flight
    path = tmp_path / "m.h5"
    info = sm.write_motion(path, fl.cal["ant2"], fl.frames["ant2"], fl.ranges["ant2"], log_name="ant2")
    assert info["fallback"].startswith("smoother not validated for this flight: the motion model was fitted on")
    side, reason = sm.open_motion(path, fl.cal["ant2"])
    assert side is None and reason == info["fallback"]
    monkeypatch.setattr(sm, "FIT_MAX_EVENTS", 1500)
    ok = tmp_path / "ok.h5"
    assert "fallback" not in sm.write_motion(ok, fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"], "ant1")
    tracks = (st.track_of(fl.frames["ant1"]), st.track_of(fl.frames["ant2"]))
    (s1, s2), used = sm.open_samplers(tracks, [ok, path], fl.cal, st.MAX_GAP_S)
    assert isinstance(s1, sm.SmoothedSampler) and isinstance(s2, sm.FallbackSampler)
    assert used == {"ant1": "smoother", "ant2": f"per_frame: {info['fallback']}"}


def test_guard_the_step_experiment_falls_back_to_per_frame(tmp_path, monkeypatch):
    """The paper's step experiment (stationary aircraft, antenna 1 moved in 10 mm steps 0.4 s
    apart): the fixed-mode model cannot follow a step, its gates delete the frames around
    each one. The guard sends that side to per-frame interpolation, which measures the steps."""
    build = st.build_sides

    def stepped(sc, rng):
        sides = build(sc, rng)
        sides["ant1"].wing = _SteppedWing(sides["ant1"].wing, (0.0, 0.0, 0.010))
        return sides

    monkeypatch.setattr(st, "build_sides", stepped)
    fl = st.simulate(scenario(duration_s=2.0))
    path = tmp_path / "m.h5"
    info = sm.write_motion(path, fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"], log_name="ant1")
    assert info["fallback"].startswith("smoother not validated for this flight"), info
    assert "rejected" in info["fallback"] or "noise scale" in info["fallback"]
    # what it falls back to follows the steps: per-frame errors at the measurement noise
    pf = st.evaluate(fl, "per_frame")
    assert pf["valid_pct"] > 95.0 and pf["length_rms_mm"] < 0.5 and 0.6 < pf["length_err_over_sigma"] < 1.6
