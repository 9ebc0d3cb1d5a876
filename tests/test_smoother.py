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
    s1, s2 = sm.open_samplers(tracks, [path, ok_path], fl.cal, st.MAX_GAP_S)
    assert isinstance(s1, sm.FallbackSampler) and isinstance(s2, sm.SmoothedSampler)
    radar = {"look_angle": 0.785, "slant_range": 7071.0}
    out = baseline_at(fl.t_pulse, s1, s2, fl.pos, radar, st.MAX_GAP_S, sigma_policy=st.POLICY)
    fb = (out["/quality/flags"] & np.uint32(Flag.ANT1_PER_FRAME)) != 0
    assert fb.any() and not (out["/quality/flags"] & np.uint32(Flag.ANT2_PER_FRAME)).any()
    s0, _ = sm.open_samplers(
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


def _textbook_smoother(ev, model, knot):
    """The sequential Kalman filter and Rauch-Tung-Striebel smoother with dense matrices, per
    channel, as in the textbooks (the oracle of :func:`pipeline.smoother.rts_smooth`)."""
    C = ev.z.shape[1]
    K = len(model.freqs_hz)
    n = 2 * (K + 1)
    h = sm.h_vector(K)
    E = len(ev.t_s)
    dts = np.diff(ev.t_s, prepend=ev.t_s[0])
    Phi, Q = sm.transition(dts, model.ou_var, model.ou_tau_s, model.freqs_hz, model.zeta, model.var)
    kn = np.flatnonzero(knot)
    out_m, out_c, out_x = np.zeros((kn.size, C, n)), np.zeros((kn.size, C, n, n)), np.zeros((kn.size, C, n, n))
    res, rv = np.full((E, C), np.nan), np.full((E, C), np.nan)
    for c in range(C):
        x = np.zeros(n)
        P = np.diag(np.r_[model.ou_var[c], 1.0, np.repeat(model.var[c], 2)])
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
            Gs[i] = Pf[i] @ Phi[i + 1, c].T @ np.linalg.inv(Pp[i + 1])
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
    the same time)."""
    rng = np.random.default_rng(seed)
    K, C = 2, 6
    model = sm.MotionModel(
        Rotation.identity(),
        np.zeros(3),
        np.eye(6),
        np.eye(6),
        1.0,
        np.sort(rng.uniform(1.0, 12.0, K)),
        10.0 ** rng.uniform(-7, -1.5, (C, K)),
        10.0 ** rng.uniform(-1, 3, (C, K)),
        10.0 ** rng.uniform(-1, 3, C),
        10.0 ** rng.uniform(-1, 3, C),
    )
    tf = np.cumsum(rng.uniform(0.008, 0.012, 160))
    tf = np.delete(tf, np.arange(60, 75))  # a gap of the frames
    tl = np.sort(rng.uniform(tf[0], tf[-1], 90))
    tl[3] = tf[10]  # a reading at a frame's time
    data = sm.SideData(
        tf,
        rng.standard_normal((tf.size, C)) * 3,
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
    parameters also where a batch repeats them (the fit's candidates)."""
    rng = np.random.default_rng(5)
    fl = st.simulate(scenario(duration_s=1.0))
    data, basis, _ = sm.side_data(fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"])
    ev = sm.make_events(data)
    ev.z[rng.random(len(ev.t_s)) < 0.05] = np.nan
    K = 2
    par = (10.0 ** rng.uniform(-1, 3, 6), 10.0 ** rng.uniform(-1, 3, 6), np.array([1.3, 4.1]))
    zeta, var = 10.0 ** rng.uniform(-7, -1.5, (6, K)), 10.0 ** rng.uniform(-1, 3, (6, K))
    ll0, inn0, S0 = sm.kalman_loglik(ev, *par, zeta, var, np.arange(6), innovations=True, n_chunks=1)
    for n_chunks in (None, 3, 17):
        ll, inn, S = sm.kalman_loglik(ev, *par, zeta, var, np.arange(6), innovations=True, n_chunks=n_chunks)
        np.testing.assert_allclose(ll, ll0, rtol=1e-11)
        np.testing.assert_allclose(inn / np.sqrt(S0), inn0 / np.sqrt(S0), rtol=0, atol=1e-9)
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
    tau)^T Q(d)^-1 and h (Q(tau) - P Phi(d - tau) Q(tau)) h^T."""
    rng = np.random.default_rng(2)
    K, C = 3, 6
    model = sm.MotionModel(
        Rotation.identity(), np.zeros(3), np.eye(6), np.eye(6), 1.0,
        np.array([1.3, 4.1, 8.7]), 10.0 ** rng.uniform(-9, -0.5, (C, K)), 10.0 ** rng.uniform(-1, 3, (C, K)),
        10.0 ** rng.uniform(-1, 3, C), 10.0 ** rng.uniform(-2, 3, C),
    )  # fmt: skip
    d = np.r_[rng.uniform(0.003, 0.02, 40), 0.3]
    tau = d * np.r_[rng.uniform(0, 1, 40), 0.5]
    tau[0], tau[1] = 0.0, d[1]
    hA, hP, q_w = sm.conditional_rows(tau, d, model)
    par = model.params()
    Pt, Qt = sm.transition(tau, *par)
    Pr, _ = sm.transition(d - tau, *par)
    Pd, Qd = sm.transition(d, *par)
    Qd[..., 1, 1] = 1.0  # the unobserved constant (no noise): any non-zero value
    P = Qt @ np.swapaxes(Pr, -1, -2) @ np.linalg.inv(Qd)
    A = Pt - P @ Pd
    W = Qt - P @ Pr @ Qt
    h = sm.h_vector(K)
    np.testing.assert_allclose(hP, np.einsum("i,mcij->mcj", h, P), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(hA, np.einsum("i,mcij->mcj", h, A), rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(q_w, np.einsum("i,mcij,j->mc", h, W, h), rtol=1e-7, atol=1e-14 * q_w.max())
    np.testing.assert_array_equal(hA[0], np.tile(h, (C, 1)))  # tau = 0: h x_a
    np.testing.assert_array_equal(hP[0], 0.0)
    np.testing.assert_allclose(hP[1], np.tile(h, (C, 1)), rtol=0, atol=1e-12)  # tau = d: h x_b
    np.testing.assert_allclose(hA[1], 0.0, rtol=0, atol=1e-12)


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


def test_knots_pack_and_unpack_exactly():
    """motion.h5's knot layout (the constant state dropped, covariances packed) round-trips the
    smoother's knots exactly."""
    fl = st.simulate(scenario(duration_s=1.0))
    kn = sm.smooth_side(fl.cal["ant1"], fl.frames["ant1"], fl.ranges["ant1"]).knots
    n = kn.mean.shape[-1]
    packed = sm.pack_knots(kn.mean, kn.cov, kn.cross)
    assert sum(a.size for a in packed) < 0.65 * (kn.mean.size + kn.cov.size + kn.cross.size)
    for kind, a, full in zip(("mean", "cov", "cross"), packed, (kn.mean, kn.cov, kn.cross[:-1])):
        back = sm.unpack_knots(kind, a, n)
        np.testing.assert_array_equal(back[: len(full)], full)
