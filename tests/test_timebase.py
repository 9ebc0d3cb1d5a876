"""Tests for pipeline.timebase (ICD section 3)."""

import datetime as dt

import numpy as np
import pytest

from pipeline import timebase as tb

NS = 1_000_000_000


def unix_s(*args):
    return int(dt.datetime(*args, tzinfo=dt.timezone.utc).timestamp())


@pytest.mark.parametrize(
    "date, leap",
    [
        ("1980-01-06", 0),
        ("1981-06-30T23:59:59", 0),
        ("1981-07-01", 1),
        ("1999-08-22", 13),
        ("2005-12-31T23:59:59", 13),
        ("2006-01-01", 14),
        ("2008-12-31", 14),
        ("2009-01-01", 15),
        ("2012-07-01", 16),
        ("2015-07-01", 17),
        ("2016-12-31T23:59:59", 17),
        ("2017-01-01", 18),
        ("2024-06-15", 18),
    ],
)
def test_leap_seconds_for_dates(date, leap):
    assert tb.leap_seconds_for(date) == leap
    d = dt.datetime.fromisoformat(date)
    assert tb.leap_seconds_for(d) == leap
    stamp_ns = unix_s(d.year, d.month, d.day, d.hour, d.minute, d.second) * NS
    assert tb.leap_seconds_for(stamp_ns) == leap
    assert tb.leap_seconds_for(np.int64(stamp_ns)) == leap


def test_leap_seconds_for_date_object_and_errors():
    assert tb.leap_seconds_for(dt.date(2020, 1, 1)) == 18
    with pytest.raises(ValueError):
        tb.leap_seconds_for("1979-12-31")
    with pytest.raises(TypeError):
        tb.leap_seconds_for(1.5e18)


def test_week_start_iso_known_weeks():
    assert tb.gps_week_start_iso(0) == "1980-01-06T00:00:00"
    assert tb.gps_week_start_iso(1024) == "1999-08-22T00:00:00"  # first rollover
    assert tb.gps_week_start_iso(2048) == "2019-04-07T00:00:00"  # second rollover


def test_unix_to_gps_known_instant():
    # GPS week 2048 starts 2019-04-07T00:00:00 GPS = 2019-04-06T23:59:42 UTC.
    stamp_ns = np.array([unix_s(2019, 4, 6, 23, 59, 42) * NS], dtype=np.int64)
    assert tb.unix_ns_to_gps_s(stamp_ns, 2048, 18)[0] == 0.0
    # Noon UTC on Wednesday 2019-04-10: 3 days + 12 h + 18 s into the week.
    stamp_ns = np.int64(unix_s(2019, 4, 10, 12, 0, 0) * NS + 250_000_000)
    t = tb.unix_ns_to_gps_s(stamp_ns, 2048, 18)
    assert t == 3 * 86400 + 12 * 3600 + 18 + 0.25
    # The ICD formula literally.
    t_unix = unix_s(2019, 4, 10, 12, 0, 0) + 0.25
    assert t == pytest.approx(t_unix + 18 - 315964800 - 604800 * 2048, abs=1e-6)


def test_week_crossing():
    week = 2300
    start_unix = tb.GPS_EPOCH_UNIX_S + tb.SECONDS_PER_WEEK * (week + 1) - 18
    stamp_ns = (start_unix + np.array([-1, 0, 1, 3600])) * NS
    t = tb.unix_ns_to_gps_s(stamp_ns, week, 18)
    np.testing.assert_array_equal(t, 604800.0 + np.array([-1.0, 0.0, 1.0, 3600.0]))
    # Same instants in the next week's base are 604800 s smaller.
    np.testing.assert_array_equal(tb.unix_ns_to_gps_s(stamp_ns, week + 1, 18), t - 604800.0)


def test_ns_round_trip_exact():
    rng = np.random.default_rng(1)
    week, leap = 2345, 18
    start_ns = (tb.GPS_EPOCH_UNIX_S + 604800 * week - leap) * NS
    # Across the whole week and past its end (up to 1.2 weeks), random nanoseconds.
    stamp_ns = start_ns + rng.integers(-10 * NS, int(1.2 * 604800) * NS, size=20000)
    t = tb.unix_ns_to_gps_s(stamp_ns, week, leap)
    assert t.dtype == np.float64
    back = tb.gps_s_to_unix_ns(t, week, leap)
    assert back.dtype == np.int64
    np.testing.assert_array_equal(back, stamp_ns)


def test_resolution_one_ns_at_600000_s():
    week, leap = 2345, 18
    base_ns = (tb.GPS_EPOCH_UNIX_S + 604800 * week - leap + 600000) * NS + 123_456_789
    stamp_ns = base_ns + np.arange(50, dtype=np.int64)  # 1 ns steps
    t = tb.unix_ns_to_gps_s(stamp_ns, week, leap)
    assert np.all(np.diff(t) > 0)
    np.testing.assert_allclose(np.diff(t), 1e-9, atol=2.5e-10)
    np.testing.assert_allclose(t - 600000.0, 0.123456789 + np.arange(50) * 1e-9, atol=2e-10)


def test_gps_to_unix_errors_and_types():
    with pytest.raises(ValueError):
        tb.gps_s_to_unix_ns([np.nan], 2000, 18)
    with pytest.raises(TypeError):
        tb.unix_ns_to_gps_s(np.array([1.0]), 2000, 18)


def test_product_epoch_is_the_utc_midnight_of_the_instant():
    # 2019-04-07T01:00:00 UTC (GPS week 2048 starts 2019-04-07T00:00:00 GPS = 04-06T23:59:42 UTC)
    stamp_ns = np.int64(unix_s(2019, 4, 7, 1, 0, 0) * NS)
    t_gps_s = float(tb.unix_ns_to_gps_s(stamp_ns, 2048, 18))
    ep = tb.product_epoch(t_gps_s, 2048, 18)
    assert ep.iso == "2019-04-07T00:00:00" and ep.units == "seconds since 2019-04-07T00:00:00"
    assert ep.offset_s == 18 and ep.utc_s(t_gps_s) == 3600.0
    epoch = dt.datetime.fromisoformat(ep.iso).replace(tzinfo=dt.timezone.utc)
    assert epoch.timestamp() + ep.utc_s(t_gps_s) == stamp_ns / NS
    # 10 s into the GPS week is still Saturday in UTC: the epoch is that Saturday's midnight
    ep = tb.product_epoch(10.0, 2048, 18)
    assert ep.iso == "2019-04-06T00:00:00" and ep.offset_s == 18 - 86400
    assert ep.utc_s(10.0) == 86400 - 8.0  # 23:59:52 UTC
    # a time in the next GPS week (> 604800 s): a week later
    ep = tb.product_epoch(604800.0 + 3600.0, 2048, 18)
    assert ep.iso == "2019-04-14T00:00:00" and ep.offset_s == 604800 + 18


def test_leap_second_problem():
    # GPS week 1929 starts 2016-12-25; the leap second 2016-12-31T23:59:60 UTC, GPS-UTC 17 -> 18,
    # is at 2017-01-01T00:00:00 UTC = 604817 s of week 1929
    assert tb.leap_second_problem(600000.0, 604000.0, 1929, 17, True) is None
    msg = tb.leap_second_problem(604800.0, 604830.0, 1929, 17, False)
    assert "crosses the leap second before 2017-01-01T00:00:00 UTC" in msg and "17 -> 18" in msg
    # a whole flight after the step of the same week: the table value at the week start is wrong
    msg = tb.leap_second_problem(3600.0 * 24 * 3.5, 3600.0 * 24 * 3.6, 1851, 16, True)  # 2015-07-02
    assert "GPS-UTC is 17 s during the flight" in msg and "leap_seconds: 17" in msg
    assert tb.leap_second_problem(3600.0 * 24 * 3.5, 3600.0 * 24 * 3.6, 1851, 17, False) is None
