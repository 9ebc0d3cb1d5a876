"""Tests for pipeline.io.sbet (ICD section 4)."""

import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.io import sbet as sb


def make(n=50, seed=0):
    rng = np.random.default_rng(seed)
    t = 345600.0 + np.arange(n) * 0.005
    return dict(
        t_gps_s=t,
        lat=np.full(n, 0.9) + rng.normal(0, 1e-6, n),
        lon=np.full(n, 0.2) + rng.normal(0, 1e-6, n),
        alt=np.full(n, 3000.0) + rng.normal(0, 1, n),
        roll=rng.normal(0, 0.05, n),
        pitch=rng.normal(0, 0.05, n),
        heading=rng.uniform(-np.pi, np.pi, n),
    )


def test_round_trip_with_wander(tmp_path):
    d = make()
    wander = np.linspace(-3.0, 3.0, 50)
    p = tmp_path / "sbet.out"
    sb.write_sbet(p, **d, wander=wander)
    assert p.stat().st_size == 50 * 136
    s = sb.read_sbet(p)
    assert len(s) == 50
    np.testing.assert_array_equal(s.t_gps_s, d["t_gps_s"])
    np.testing.assert_array_equal(s.lat_rad, d["lat"])
    np.testing.assert_array_equal(s.lon_rad, d["lon"])
    np.testing.assert_array_equal(s.alt_m, d["alt"])
    np.testing.assert_array_equal(s.roll_rad, d["roll"])
    np.testing.assert_array_equal(s.pitch_rad, d["pitch"])
    dh = sb.wrap_angle_rad(s.heading_rad - d["heading"])
    np.testing.assert_allclose(dh, 0.0, atol=1e-12)
    assert np.all(s.heading_rad > -np.pi) and np.all(s.heading_rad <= np.pi)
    with pytest.raises(Exception):
        s.t_gps_s = None  # frozen


def test_raw_layout_and_unused_fields_ignored(tmp_path):
    rec = np.zeros((3, 17), "<f8")
    rec[:, 0] = [1.0, 2.0, 3.0]
    rec[:, 1] = 0.5
    rec[:, 9] = 1.0  # platform heading
    rec[:, 10] = 0.25  # wander
    rec[:, [4, 5, 6, 11, 12, 13, 14, 15, 16]] = np.nan  # must not be used
    p = tmp_path / "raw.out"
    rec.tofile(p)
    s = sb.read_sbet(p)
    np.testing.assert_array_equal(s.heading_rad, 0.75)
    np.testing.assert_array_equal(s.lat_rad, 0.5)


def test_wrap_angle():
    a = np.array([np.pi, -np.pi, 3 * np.pi, 0.0, -0.1, 2 * np.pi + 0.1])
    w = sb.wrap_angle_rad(a)
    np.testing.assert_allclose(w, [np.pi, np.pi, np.pi, 0.0, -0.1, 0.1], atol=1e-12)


def Rx(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])


def Ry(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])


def Rz(a):
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])


def test_R_ned_body_matches_explicit_matrices():
    rng = np.random.default_rng(3)
    for _ in range(20):
        r, p, h = rng.uniform(-1.5, 1.5, 3)
        R = sb.R_ned_body(r, p, h).as_matrix()
        np.testing.assert_allclose(R, Rz(h) @ Ry(p) @ Rx(r), atol=1e-12)
    # Vectorised form.
    r, p, h = rng.uniform(-1, 1, (3, 7))
    Rs = sb.R_ned_body(r, p, h).as_matrix()
    for k in range(7):
        np.testing.assert_allclose(Rs[k], Rz(h[k]) @ Ry(p[k]) @ Rx(r[k]), atol=1e-12)


def test_R_ned_body_physical_meaning():
    # Heading 90 deg (east): body x (forward) points east in NED.
    np.testing.assert_allclose(sb.R_ned_body(0, 0, np.pi / 2).apply([1, 0, 0]), [0, 1, 0], atol=1e-12)
    # Pitch up: forward axis gets a negative down component.
    assert sb.R_ned_body(0, 0.1, 0).apply([1, 0, 0])[2] < 0
    # Roll right wing down: right wing gets a positive down component.
    assert sb.R_ned_body(0.1, 0, 0).apply([0, 1, 0])[2] > 0


def write_raw(p, rec):
    np.asarray(rec, "<f8").tofile(p)


def good_records(n=20):
    rec = np.zeros((n, 17))
    rec[:, 0] = 1000.0 + np.arange(n) * 0.005
    rec[:, 1] = 0.8
    rec[:, 2] = 0.1
    return rec


@pytest.mark.parametrize(
    "col, value, field",
    [
        (1, np.nan, "record 12 latitude"),
        (1, 1.6, "record 12 latitude"),
        (2, 7.0, "record 12 longitude"),
        (2, np.inf, "record 12 longitude"),
        (3, np.nan, "record 12 altitude"),
        (7, 3.2, "record 12 roll"),
        (8, 1.6, "record 12 pitch"),
        (9, np.nan, "record 12 platform_heading"),
        (10, np.inf, "record 12 wander_angle"),
        (0, np.nan, "record 12 time"),
    ],
)
def test_bad_values(tmp_path, col, value, field):
    rec = good_records()
    rec[12, col] = value
    p = tmp_path / "bad.out"
    write_raw(p, rec)
    with pytest.raises(InputError) as ei:
        sb.read_sbet(p)
    e = ei.value
    assert e.field == field
    assert e.file == str(p)
    assert (np.isnan(value) and np.isnan(e.value)) or e.value == value


@pytest.mark.parametrize("kind, word", [("dup", "repeats"), ("back", "backwards")])
def test_time_not_increasing(tmp_path, kind, word):
    rec = good_records()
    rec[7, 0] = rec[6, 0] if kind == "dup" else rec[6, 0] - 1.0
    p = tmp_path / "t.out"
    write_raw(p, rec)
    with pytest.raises(InputError) as ei:
        sb.read_sbet(p)
    assert ei.value.field == "record 7 time"
    assert word in ei.value.problem


def test_size_errors(tmp_path):
    p = tmp_path / "empty.out"
    p.write_bytes(b"")
    with pytest.raises(InputError, match="empty"):
        sb.read_sbet(p)
    p = tmp_path / "trunc.out"
    write_raw(p, good_records(3))
    with open(p, "ab") as f:
        f.write(b"\0" * 10)
    with pytest.raises(InputError, match="136") as ei:
        sb.read_sbet(p)
    assert ei.value.value == 3 * 136 + 10
    with pytest.raises(InputError, match="does not exist"):
        sb.read_sbet(tmp_path / "nope.out")
