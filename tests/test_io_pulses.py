"""Tests for pipeline.io.pulses (ICD section 4)."""

import numpy as np
import pytest
from hypothesis import given, settings, HealthCheck
from hypothesis import strategies as st

from pipeline.errors import InputError
from pipeline.io.pulses import read_pulses, write_pulses


def write_text(tmp_path, text, name="pulses.csv"):
    p = tmp_path / name
    p.write_bytes(text.encode("utf-8") if isinstance(text, str) else text)
    return p


def test_round_trip_full_precision(tmp_path):
    rng = np.random.default_rng(0)
    t = 600000.0 + np.cumsum(rng.uniform(1e-4, 1e-3, 5000))
    t[10] = np.nextafter(t[9], np.inf)  # adjacent float64 values stay distinct
    idx = np.arange(5000, dtype=np.int64) * 3 + 17
    p = tmp_path / "p.csv"
    write_pulses(p, t, idx)
    t2, i2 = read_pulses(p)
    assert t2.dtype == np.float64 and i2.dtype == np.int64
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(i2, idx)


def test_default_index_and_extra_columns(tmp_path):
    p = write_text(tmp_path, "\ufeffprf,time,comment\n1000,604799.5,a\n1000,604800.25,b\n")
    t, i = read_pulses(p)
    np.testing.assert_array_equal(t, [604799.5, 604800.25])
    np.testing.assert_array_equal(i, [0, 1])


def test_exact_decimal_parse(tmp_path):
    s = "600000.1234567891"
    p = write_text(tmp_path, f"time\n{s}\n600001.0000000001\n")
    t, _ = read_pulses(p)
    assert t[0] == float(s)
    assert t[1] == float("600001.0000000001")


def test_blank_lines_and_quotes_accepted(tmp_path):
    p = write_text(tmp_path, 'index,time\n0,"1.5"\n\n1,2.5\n')
    t, i = read_pulses(p)
    np.testing.assert_array_equal(t, [1.5, 2.5])
    np.testing.assert_array_equal(i, [0, 1])


@pytest.mark.parametrize(
    "text, field, value, word",
    [
        ("index,time\n0,1.0\n1,abc\n2,3.0\n", "line 3 column time", "abc", "not a number"),
        ("index,time\n0,1.0\n1,\n2,3.0\n", "line 3 column time", "", "not a number"),
        ("index,time\n0,1.0\n1,nan\n", "line 3 column time", "nan", "not finite"),
        ("index,time\n0,1.0\n1,inf\n", "line 3 column time", "inf", "not finite"),
        ("index,time\n0,1.0\n1.5,2.0\n", "line 3 column index", "1.5", "integer"),
        ("index,time\n0,1.0\nx,2.0\n", "line 3 column index", "x", "integer"),
        ("index,time\n0,1.0\n1,2.0\n0,3.0\n", "line 4 column index", "0", "duplicate index"),
        ("index,time\n0,1.0\n1,2.0\n2,2.0\n", "line 4 column time", "2.0", "duplicated"),
        ("index,time\n0,1.0\n1,3.0\n2,2.0\n", "line 4 column time", "2.0", "unsorted"),
        ("index,time\n0,1.0\n1\n", "line 3 column time", "1", "fields"),
        ("a,b\n1,2\n", "header", ["a", "b"], "time"),
        ("time\n", "data rows", 0, "no pulses"),
        ("", "line 1", "", "empty"),
    ],
)
def test_errors(tmp_path, text, field, value, word):
    p = write_text(tmp_path, text)
    with pytest.raises(InputError) as ei:
        read_pulses(p)
    e = ei.value
    assert e.file == str(p)
    assert e.field == field
    assert e.value == value
    assert word in e.problem


def test_invalid_utf8_names_line(tmp_path):
    p = write_text(tmp_path, b"time\n1.0\n2.0\xff\n")
    with pytest.raises(InputError, match="UTF-8") as ei:
        read_pulses(p)
    assert ei.value.field == "line 3"


def test_missing_file(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        read_pulses(tmp_path / "none.csv")


def test_large_file_round_trip(tmp_path):  # its speed: not a timed test (make bench)
    n = 1_000_000
    t = 300000.0 + np.arange(n) * 2e-4
    p = tmp_path / "big.csv"
    write_pulses(p, t)
    t2, i2 = read_pulses(p)
    np.testing.assert_array_equal(t2, t)
    assert i2[-1] == n - 1


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.lists(st.floats(min_value=-1e6, max_value=2e6, allow_nan=False), min_size=1, max_size=40, unique=True),
    st.integers(min_value=0, max_value=10**6),
)
def test_property_round_trip(tmp_path, times, i0):
    t = np.sort(np.array(times))
    idx = np.arange(t.size, dtype=np.int64) + i0
    p = tmp_path / "h.csv"
    write_pulses(p, t, idx)
    t2, i2 = read_pulses(p)
    np.testing.assert_array_equal(t2, t)
    np.testing.assert_array_equal(i2, idx)


@settings(max_examples=80, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(
    st.integers(min_value=0, max_value=9),
    st.sampled_from(["", "x", "1.2.3", "nan", "-inf", "1e", "0x1", "--1", "1_0"]),
)
def test_property_corrupt_time_names_line(tmp_path, row, bad):
    lines = [f"{k},{1000.0 + k * 0.001!r}" for k in range(10)]
    lines[row] = f"{row},{bad}"
    p = write_text(tmp_path, "index,time\n" + "\n".join(lines) + "\n", "c.csv")
    with pytest.raises(InputError) as ei:
        read_pulses(p)
    assert ei.value.field == f"line {row + 2} column time"
    assert ei.value.value == bad
