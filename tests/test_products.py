"""Tests for pipeline.products: the per-pulse arithmetic against scipy's Rotation, and the
streamed blocks against one call."""

import h5py
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline.frames import R_ecef_ned, ecef2geodetic
from pipeline.io.product import root_attributes, write_baseline, write_baseline_blocks
from pipeline.io.sbet import Sbet
from pipeline.products import AntennaTrack, PosInterpolator, baseline_at, baseline_blocks
from pipeline.timebase import product_epoch

RADAR = {"look_angle": np.deg2rad(45.0), "slant_range": 8000.0}


def _track(rng, y, t0=100.0, n=400, rate=100.0, gap=None):
    t = t0 + np.arange(n) / rate
    if gap is not None:
        t = np.delete(t, np.arange(gap, gap + 20))
    p = np.array([1.0, y, 0.5]) + 0.003 * np.sin(2 * np.pi * 1.7 * t)[:, None] + 1e-4 * rng.standard_normal((t.size, 3))
    R = Rotation.from_rotvec(np.array([0.01, -0.02, 0.03]) + 1e-3 * np.sin(2 * np.pi * 2.3 * t)[:, None] * [1, 0.5, -1])
    A = rng.standard_normal((t.size, 6, 6)) * 1e-5
    cov = A @ A.transpose(0, 2, 1) + np.eye(6) * 1e-10
    z = np.zeros(t.size, bool)
    return AntennaTrack(t, p, R, cov, np.zeros(t.size, np.int64), np.zeros(0), z, z.copy(), z.copy())


def _pos(t0=99.0, n=1200, rate=200.0):
    t = t0 + np.arange(n) / rate
    return Sbet(
        t_gps_s=t,
        lat_rad=np.deg2rad(34.0) + 1e-6 * (t - t0),
        lon_rad=np.deg2rad(108.9) + 2e-6 * (t - t0),
        alt_m=3000.0 + 0.1 * np.sin(t),
        roll_rad=0.02 * np.sin(0.7 * t),
        pitch_rad=0.03 + 0.01 * np.cos(t),
        heading_rad=np.deg2rad(75.0) + 0.01 * t,
        **_sbet_extra(t),
    )


def _sbet_extra(t):
    import dataclasses

    names = {f.name for f in dataclasses.fields(Sbet)} - {
        "t_gps_s",
        "lat_rad",
        "lon_rad",
        "alt_m",
        "roll_rad",
        "pitch_rad",
        "heading_rad",
    }
    return {k: np.zeros(t.size) for k in names}


def test_baseline_at_equals_scipy_rotation_arithmetic():
    rng = np.random.default_rng(3)
    s1, s2 = _track(rng, -6.0), _track(rng, 6.0, gap=150)
    pos = PosInterpolator(_pos(), 0.05)
    t = np.linspace(99.5, 105.0, 3001)
    out = baseline_at(t, s1, s2, pos, RADAR, 0.05)
    v = out["/quality/valid"]
    assert 0.5 < v.mean() < 1.0  # the gap and the ends are invalid
    # the same quantities the slow way, with scipy Rotation objects
    p_eb, q_eb, _, _ = pos(t[v])
    R_eb = Rotation.from_quat(q_eb)
    lat, lon, _ = ecef2geodetic(p_eb)
    R_nb = R_ecef_ned(lat, lon).inv() * R_eb
    for k in (1, 2):
        pb = out[f"/antenna{k}/position_body"][v]
        Rb = Rotation.from_quat(out[f"/antenna{k}/attitude_body"][v])
        np.testing.assert_allclose(out[f"/antenna{k}/position_ecef"][v], p_eb + R_eb.apply(pb), atol=1e-8, rtol=0)
        got = Rotation.from_quat(out[f"/antenna{k}/attitude_ned"][v])
        assert np.max((got.inv() * (R_nb * Rb)).magnitude()) < 1e-12
    B = out["/baseline/vector_body"][v]
    np.testing.assert_allclose(out["/baseline/vector_ned"][v], R_nb.apply(B), atol=1e-12, rtol=0)
    h = R_nb.as_euler("ZYX")[:, 0]
    Bn = R_nb.apply(B)
    roll = np.arctan2(-Bn[:, 2], -np.sin(h) * Bn[:, 0] + np.cos(h) * Bn[:, 1])
    np.testing.assert_allclose(out["/baseline/roll_angle"][v], roll, atol=1e-12, rtol=0)
    assert np.all(np.isnan(out["/baseline/length"][~v]))


def test_blocks_equal_one_call_and_the_file(tmp_path):
    rng = np.random.default_rng(4)
    s1, s2 = _track(rng, -6.0), _track(rng, 6.0, gap=150)
    pos = PosInterpolator(_pos(), 0.05)
    t = np.linspace(99.5, 105.0, 5003)
    one = baseline_at(t, s1, s2, pos, RADAR, 0.05)
    blocks = list(baseline_blocks(t, s1, s2, pos, RADAR, 0.05, block=700))
    assert [a for a, _ in blocks] == list(range(0, t.size, 700))
    for name, arr in one.items():
        np.testing.assert_array_equal(np.concatenate([b[name] for _, b in blocks]), arr, err_msg=name)
    attrs = root_attributes("f", 2300, {})
    ep = product_epoch(t[0], 2300, 18)
    write_baseline(tmp_path / "one.h5", one, t, np.arange(t.size), 2300, attrs, ep)
    write_baseline_blocks(
        tmp_path / "blocks.h5",
        t.size,
        ((a, t[a : a + 700], np.arange(t.size)[a : a + 700], b) for a, b in blocks),
        2300,
        attrs,
        ep,
    )
    assert (tmp_path / "one.h5").read_bytes() == (tmp_path / "blocks.h5").read_bytes()
    with h5py.File(tmp_path / "blocks.h5") as f:
        np.testing.assert_array_equal(f["/baseline/length"][()], one["/baseline/length"])


def test_missing_rows_leave_no_file(tmp_path):
    rng = np.random.default_rng(5)
    s1, s2 = _track(rng, -6.0), _track(rng, 6.0)
    pos = PosInterpolator(_pos(), 0.05)
    t = np.linspace(100.5, 102.0, 1000)
    blocks = list(baseline_blocks(t, s1, s2, pos, RADAR, 0.05, block=300))[:-1]  # the last one lost
    with pytest.raises(ValueError, match="900 pulse rows written, expected 1000"):
        write_baseline_blocks(
            tmp_path / "b.h5",
            t.size,
            ((a, t[a : a + 300], np.arange(a, a + 300), b) for a, b in blocks),
            2300,
            root_attributes("f", 2300, {}),
            product_epoch(t[0], 2300, 18),
        )
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------- product version 1.1: time


def test_pos_grid_of_a_4_hour_200_hz_sbet_is_exact():
    """4 h at 200 Hz (2 880 001 records, times as an SBET stores them: the doubles nearest the
    exact record instants): the grid is t0 + k * 0.005 exactly, every record on it, none lost."""
    from pipeline.products import pos_grid

    t0_ns, n = 475_200_123_000_000, 4 * 3600 * 200 + 1  # from Friday 12:00:00.123 GPS
    k = np.arange(n, dtype=np.int64)
    t = (t0_ns + k * 5_000_000) / 1e9
    g = pos_grid(t)
    assert g.dt_s == 0.005 and g.n == n  # the nominal interval; no record lost at the end
    rows = g.times()
    assert np.max(np.abs(rows - t)) < 1e-10  # measured 5.8e-11 s: the doubles' step at 4.8e5 s
    # exact to 1e-9 s against the exact instants (long double: 64-bit mantissa on x86)
    exact = (np.longdouble(t0_ns) + k.astype(np.longdouble) * 5_000_000) / np.longdouble(1e9)
    assert np.max(np.abs(rows.astype(np.longdouble) - exact)) < 1e-9
    # the UTC times of trajectories.h5: uniform as ISCE3 checks them (every interval within 1e-9 s
    # of the first, BuildOrbit.cpp 25-40), and exact
    ep = product_epoch(t[0], 2300, 18)
    tu = g.times(ep.offset_s)
    d = np.diff(tu)
    assert np.max(np.abs(d - d[0])) < 1e-9
    assert np.max(np.abs(tu.astype(np.longdouble) - (exact - ep.offset_s))) < 1e-9
    # the old grid (median spacing) drifted away from the records and lost the last one
    med = float(np.median(np.diff(t)))
    old_n = int(np.floor((t[-1] - t[0]) / med + 1e-6)) + 1
    assert med != 0.005 or old_n == n


def test_pos_grid_gaps_jitter_and_bad_rates():
    from pipeline.errors import InputError
    from pipeline.products import pos_grid

    t = 1000.0 + np.arange(1000) * 0.005
    g = pos_grid(np.delete(t, np.arange(100, 110)))  # 10 records missing: still 1000 rows
    assert g.n == 1000 and g.max_offset_s < 1e-9
    jit = t + 3e-7 * np.sin(np.arange(t.size))
    g = pos_grid(jit)
    assert g.n == 1000 and 2.9e-7 < g.max_offset_s < 3.1e-7  # reported by the stage (> 1 us: warning)
    assert pos_grid(100.0 + np.arange(50) * 1.0).dt_s == 1.0
    assert pos_grid(100.0 + np.arange(50) / 128.0).dt_s == 1 / 128.0
    with pytest.raises(InputError, match=r"sbet.out: time = 0.00499.*not a nominal one"):
        pos_grid(1000.0 + np.arange(100) * 0.00499, "sbet.out")
    bad = t.copy()
    bad[500] = bad[499] + 0.001  # 1 ms after the previous record: not on a 200 Hz grid
    with pytest.raises(InputError, match=r"record 500 time = 1002.496: falls on the grid row of record 499"):
        pos_grid(bad, "sbet.out")


def _grid_products(tmp_path, t0_pos, t0_track, gap=None, week=2316):
    from pipeline.io.product import write_trajectories
    from pipeline.products import orbit_coverage, pos_grid, products_epoch, trajectories_at

    rng = np.random.default_rng(8)
    s1, s2 = _track(rng, -6.0, t0=t0_track), _track(rng, 6.0, t0=t0_track, gap=gap)
    sbet = _pos(t0=t0_pos)
    pos = PosInterpolator(sbet, 0.05)
    grid = pos_grid(sbet.t_gps_s)
    traj = trajectories_at(grid, s1, s2, pos, 0.05)
    t = np.arange(t0_track - 0.5, t0_track + 4.5, 1 / 997.0)
    ep = products_epoch(grid, traj, t, week, 18)
    cov = orbit_coverage(grid, traj, ep.offset_s)
    out = baseline_at(t, s1, s2, pos, RADAR, 0.05, coverage=cov)
    attrs = root_attributes("f", week, {})
    write_baseline(tmp_path / "baseline.h5", out, t, np.arange(t.size), week, attrs, ep)
    write_trajectories(tmp_path / "trajectories.h5", traj, grid, ep, attrs)
    return t, out, traj, grid, ep


def test_trajectories_span_the_measured_rows_and_valid_pulses_are_on_both_orbits(tmp_path):
    import isce3_loaders as isce3
    from pipeline.flags import Flag

    t, out, traj, grid, ep = _grid_products(tmp_path, 99.0, 100.0, gap=150)
    with h5py.File(tmp_path / "trajectories.h5", "r") as f, h5py.File(tmp_path / "baseline.h5", "r") as b:
        v = b["quality/valid"][()]
        flags = b["quality/flags"][()]
        for k in (1, 2):
            o = isce3.Orbit.load_from_h5(f[f"antenna{k}/orbit"])
            p = f[f"antenna{k}/orbit/position"][()]
            assert np.isfinite(p[[0, -1]]).all()  # finite ends: the antennas' measured span
            assert abs(f[f"antenna{k}/orbit/time"][0] - ep.utc_s(100.0)) < 0.005 + 1e-9
            pos, _ = o.interpolate(b["pulse/time_utc"][()][v])
            assert np.isfinite(pos).all()
            np.testing.assert_allclose(pos, b[f"antenna{k}/position_ecef"][()][v], rtol=0, atol=5e-5)
        # antenna 2 has a gap of 0.2 s: NaN rows inside its span, and the pulses near its edges
        # that were measured (within max_gap_s of a frame) but whose Hermite window has a NaN row
        assert np.isnan(f["antenna2/orbit/position"][()]).any(1).sum() >= 30
        no_traj = (flags & np.uint32(Flag.ANT2_NO_TRAJECTORY)) != 0
        assert 4 <= no_traj.sum() <= 60 and not v[no_traj].any()
        assert not np.any(no_traj & ((flags & np.uint32(0xF)) != 0))  # only where nothing else invalidates
        # each is one the re-implemented ISCE3 would give NaN for, or outside the orbit's span
        o2 = isce3.Orbit.load_from_h5(f["antenna2/orbit"])
        p2, _ = o2.interpolate(b["pulse/time_utc"][()][no_traj], border="fillnan")
        assert np.isnan(p2).any(1).all()


def test_orbit_coverage_is_where_isce3_hermite_is_finite():
    import isce3_loaders as isce3
    from pipeline.products import OrbitCoverage

    rng = np.random.default_rng(2)
    n = 60
    time = 36000.0 + 0.005 * np.arange(n)
    valid = rng.random(n) > 0.1
    valid[[0, -1]] = True
    o = isce3.Orbit(
        None,
        time[0],
        time[1] - time[0],
        np.where(valid[:, None], 1.0, np.nan) * np.ones((n, 3)),
        np.zeros((n, 3)),
        "Hermite",
        "Custom",
    )
    tq = np.r_[time, time[0] + rng.random(5000) * 0.005 * (n - 1), time[0] - 1e-3, time[-1] + 1e-3]
    cov = OrbitCoverage(time, valid, 1000)(tq + 1000)
    p, _ = o.interpolate(tq, border="fillnan")
    finite = np.isfinite(p).all(1)
    assert not np.any(cov & ~finite)  # covered: ISCE3 gives a finite value
    # not covered but finite: only within 1e-6 rows of a row, where both windows are checked,
    # or within ISCE3's 1e-9 s of the ends
    x = (tq - time[0]) / 0.005
    near_row = np.abs(x - np.rint(x)) < 1e-6
    assert np.all(near_row[~cov & finite])


def test_a_flight_across_utc_midnight_keeps_the_epoch_of_its_first_row(tmp_path):
    """GPS week 2316: 2024-06-01T00:00:00 UTC is 518418 s GPS. The frames run from 1 s before it."""
    xr = pytest.importorskip("xarray")
    import isce3_loaders as isce3
    from pipeline.timebase import GPS_EPOCH_UNIX_S, SECONDS_PER_WEEK

    t, out, traj, grid, ep = _grid_products(tmp_path, 518415.5, 518417.0)
    assert ep.iso == "2024-05-31T00:00:00"
    with h5py.File(tmp_path / "trajectories.h5", "r") as f:
        tt = f["antenna1/orbit/time"][()]
        assert tt[0] < 86400.0 < tt[-1]  # continues past 86400 s, no jump at midnight
        d = np.diff(tt)
        assert np.max(np.abs(d - 0.005)) < 1e-10
        o = isce3.Orbit.load_from_h5(f["antenna1/orbit"])
        assert o.reference_epoch.isoformat() == "2024-05-31T00:00:00"
    b = xr.open_dataset(tmp_path / "baseline.h5", engine="h5netcdf", group="baseline")
    unix_ns = np.rint(t * 1e9).astype(np.int64) + (GPS_EPOCH_UNIX_S + SECONDS_PER_WEEK * 2316 - 18) * 1_000_000_000
    err = np.abs(b["time_utc"].values.astype("datetime64[ns]").astype(np.int64) - unix_ns)
    assert err.max() <= 1000
    assert str(b["time_utc"].values[0])[:10] == "2024-05-31" and str(b["time_utc"].values[-1])[:10] == "2024-06-01"


def test_a_flight_across_a_leap_second_is_refused():
    """GPS week 1929: the leap second of 2016-12-31 is at 604817 s (GPS-UTC 17 before it)."""
    from types import SimpleNamespace

    from pipeline.errors import InputError
    from pipeline.products import check_time_base

    def plan(leap, from_table):
        return SimpleNamespace(
            gps_week=1929, leap_seconds=leap, sbet="raw/sbet.out", leap_seconds_from_table=from_table
        )

    t = 604770.0 + 0.005 * np.arange(20000)  # 100 s across the step
    with pytest.raises(
        InputError,
        match=r"raw/sbet.out: time = .*crosses the leap second before "
        r"2017-01-01T00:00:00 UTC \(GPS-UTC 17 -> 18 s\)",
    ):
        check_time_base(plan(17, True), t, t[100:-100])
    assert check_time_base(plan(17, True), t[:8000], t[:5000]).n == 8000  # ends at 604810 s: before it
