"""Fuzzing the readers and the LED detector (issue 5, docs/faults.md): random and mutated
inputs never crash with anything but the project's own InputError.

`make test` runs a few dozen derandomized cases per test, `make fuzz` (INSAR_FUZZ_PROFILE=fuzz)
1500 random ones per test (tests/conftest.py, FUZZ).
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import given
from hypothesis import strategies as st

from conftest import FUZZ
from pipeline.errors import InputError
from pipeline.io import config as cfg
from pipeline.io.bags import iter_images, list_topics, read_ranges
from pipeline.sim.bagwriter import BagWriter
from pipeline.io.pulses import read_pulses
from pipeline.io.sbet import RECORD_BYTES, read_sbet, write_sbet
from pipeline.leds import detect_in_windows, detect_spots

T0 = 1_717_236_000 * 10**9


def expect_input_error_or_value(fn):
    """Run fn; only InputError may escape. Returns the value or the error."""
    try:
        return fn()
    except InputError as err:
        assert str(err) and err.file and err.field, err
        return err


# ----------------------------------------------------------------------------- SBET


def _valid_sbet(path, n=20):
    t = 1000.0 + 0.005 * np.arange(n)
    write_sbet(
        path,
        t,
        np.full(n, 0.6),
        np.full(n, 1.9),
        np.full(n, 5000.0),
        np.full(n, 0.01),
        np.full(n, 0.02),
        np.full(n, 1.3),
    )


@FUZZ
@given(st.data())
def test_fuzz_sbet(tmp_path, data):
    p = tmp_path / "s.out"
    _valid_sbet(p)
    raw = bytearray(p.read_bytes())
    kind = data.draw(st.sampled_from(["bytes", "values", "truncate", "flip"]))
    if kind == "bytes":
        raw = bytearray(data.draw(st.binary(max_size=4 * RECORD_BYTES)))
    elif kind == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw)))]
    elif kind == "flip":
        for _ in range(data.draw(st.integers(1, 16))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] ^= 1 << data.draw(st.integers(0, 7))
    else:
        rec = np.frombuffer(bytes(raw), "<f8").reshape(-1, 17).copy()
        for _ in range(data.draw(st.integers(1, 6))):
            rec[data.draw(st.integers(0, rec.shape[0] - 1)), data.draw(st.integers(0, 16))] = data.draw(
                st.floats(allow_nan=True, allow_infinity=True) | st.sampled_from([np.pi, 1e300, -0.0])
            )
        raw = bytearray(rec.tobytes())
    p.write_bytes(bytes(raw))
    got = expect_input_error_or_value(lambda: read_sbet(p))
    if not isinstance(got, InputError):
        assert np.all(np.diff(got.t_gps_s) > 0) and np.all(np.abs(got.lat_rad) <= np.pi / 2)
        assert np.all(np.isfinite(got.alt_m))


# ----------------------------------------------------------------------------- pulses

PULSE_TEXT = st.lists(
    st.sampled_from(list('0123456789.,-+eEnaif xyz"\n\r\t_') + ["index", "time", "1e308"]), max_size=120
).map("".join)


@FUZZ
@given(st.one_of(PULSE_TEXT.map(lambda s: "index,time\n" + s), PULSE_TEXT, st.binary(max_size=200)))
def test_fuzz_pulses(tmp_path, content):
    p = tmp_path / "p.csv"
    p.write_bytes(content if isinstance(content, bytes) else content.encode("utf-8"))
    got = expect_input_error_or_value(lambda: read_pulses(p))
    if not isinstance(got, InputError):
        t, idx = got
        assert t.size == idx.size > 0 and np.all(np.diff(t) > 0) and np.all(np.isfinite(t))
        assert np.unique(idx).size == idx.size


# ----------------------------------------------------------------------------- calibration, config (text mutations)


@pytest.fixture(scope="module")
def yaml_inputs(tmp_path_factory):
    """A valid calibration and flight config (files the config names exist)."""
    from pipeline.sim.flight import DEFAULTS, build_sides
    from pipeline.io.config import dump_calibration

    d = tmp_path_factory.mktemp("yaml")
    sides = build_sides(DEFAULTS, np.random.default_rng(0))
    dump_calibration({k: s.calib for k, s in sides.items()}, d / "calibration.yaml")
    (d / "sbet.out").write_bytes(b"")
    (d / "pulses.csv").write_text("time\n1.0\n")
    (d / "bag").mkdir()
    (d / "bag" / "metadata.yaml").write_text("{}\n")
    flight = {
        "flight_id": "f",
        "gps_week": 2316,
        "leap_seconds": 18,
        "bags": ["bag"],
        "sbet": "sbet.out",
        "pulses": "pulses.csv",
        "calibration": "calibration.yaml",
        "topics": {"ant1": {"image": "/a", "range": "/b"}, "ant2": {"image": "/c", "range": "/d"}},
        "radar": {"wavelength": 0.056, "look_angle": 0.78, "slant_range": 7000.0},
        "output_dir": "out",
        "processing": {"chunk_seconds": 10.0},
    }
    (d / "flight.yaml").write_text(yaml.safe_dump(flight, sort_keys=False))
    return d


def _mutate_text(data, text):
    s = list(text)
    for _ in range(data.draw(st.integers(1, 5))):
        op = data.draw(st.sampled_from(["del", "ins", "rep"]))
        i = data.draw(st.integers(0, max(len(s) - 1, 0)))
        c = data.draw(st.sampled_from(list(":-[]{},.0123456789e \n\t'\"#&*!|>") + ["nan", "null", "1e999"]))
        if op == "del" and s:
            del s[i]
        elif op == "ins":
            s.insert(i, c)
        elif s:
            s[i] = c
    return "".join(s)


@FUZZ
@given(st.data())
def test_fuzz_calibration_text(yaml_inputs, tmp_path, data):
    text = _mutate_text(data, (yaml_inputs / "calibration.yaml").read_text())
    p = tmp_path / "c.yaml"
    p.write_text(text)
    got = expect_input_error_or_value(lambda: cfg.load_calibration(p))
    if not isinstance(got, InputError):
        assert set(got) == {"ant1", "ant2"}


@FUZZ
@given(st.data())
def test_fuzz_flight_config_text(yaml_inputs, data):
    text = _mutate_text(data, (yaml_inputs / "flight.yaml").read_text())
    p = yaml_inputs / f"f{abs(hash(text)) % 10**8}.yaml"
    p.write_text(text)
    try:
        got = expect_input_error_or_value(lambda: cfg.load_flight(p, repo_root=yaml_inputs))
    finally:
        p.unlink()
    if not isinstance(got, InputError):
        assert got.flight_id and got.bags


# ----------------------------------------------------------------------------- LED detector


@FUZZ
@given(st.data())
def test_fuzz_led_detector(data):
    dtype = data.draw(st.sampled_from([np.uint8, np.uint16]))
    h, w = data.draw(st.integers(1, 80)), data.draw(st.integers(1, 80))
    hi = np.iinfo(dtype).max
    rng = np.random.default_rng(data.draw(st.integers(0, 2**32 - 1)))
    kind = data.draw(st.sampled_from(["noise", "constant", "spots", "extremes"]))
    if kind == "noise":
        img = rng.integers(0, hi + 1, (h, w)).astype(dtype)
    elif kind == "constant":
        img = np.full((h, w), data.draw(st.integers(0, hi)), dtype)
    elif kind == "extremes":
        img = rng.choice(np.array([0, hi], dtype), (h, w))
    else:
        vv, uu = np.mgrid[:h, :w]
        img = rng.normal(20, 2, (h, w))
        for _ in range(data.draw(st.integers(0, 8))):
            u, v, s = rng.uniform(-5, w + 5), rng.uniform(-5, h + 5), rng.uniform(0.3, 4)
            img += rng.uniform(10, 2 * hi) * np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * s * s))
        img = np.clip(img, 0, hi).astype(dtype)
    sp = detect_spots(img)
    assert len(sp) <= 16
    ok = np.isfinite(sp.uv_px).all(axis=1)
    assert np.all(ok == sp.valid)
    # centres on the image, up to the centring window's reach beyond the edge (a spot cut by
    # the edge; on frames smaller than that window the clip of the centroid step is all there is)
    reach = 16.0
    assert np.all((sp.uv_px[ok] >= -reach) & (sp.uv_px[ok] <= np.array([w, h]) + reach))
    if min(h, w) >= 32:
        assert np.all((sp.uv_px[ok] >= -1.0) & (sp.uv_px[ok] <= np.array([w, h])))
    centres = np.column_stack([rng.uniform(-20, w + 20, 3), rng.uniform(-20, h + 20, 3)])
    centres[rng.random(3) < 0.2] = np.nan
    win = detect_in_windows(img, centres, data.draw(st.integers(2, 12)))
    assert len(win) == 3


# ----------------------------------------------------------------------------- bags: bit flips, truncations


@pytest.fixture(scope="module")
def small_bags(tmp_path_factory):
    """A tiny recording (4 images of 24x32, 4 ranges) in each storage format."""
    root = tmp_path_factory.mktemp("bags")
    out = {}
    rng = np.random.default_rng(1)
    for kind in ("ros1", "ros2-mcap", "ros2-sqlite3"):
        p = root / ("r.bag" if kind == "ros1" else kind)
        with BagWriter(p, kind) as w:
            for k in range(4):
                w.add_image("/cam", T0 + k * 10**7, rng.integers(0, 255, (24, 32)).astype(np.uint8))
                w.add_range("/lrf", T0 + k * 10**7 + 3, 8.0 + k * 1e-3, 0.5, 40.0)
        out[kind] = p
    return out


def _data_file(bag: Path) -> Path:
    if bag.is_file():
        return bag
    return next(f for f in bag.iterdir() if f.suffix in (".mcap", ".db3"))


@FUZZ
@given(st.data())
def test_fuzz_bag_mutations(small_bags, tmp_path, data):
    kind = data.draw(st.sampled_from(sorted(small_bags)))
    src = small_bags[kind]
    dst = tmp_path / src.name
    if dst.exists():
        shutil.rmtree(dst) if dst.is_dir() else dst.unlink()
    shutil.copytree(src, dst) if src.is_dir() else shutil.copy(src, dst)
    f = _data_file(dst)
    raw = bytearray(f.read_bytes())
    what = data.draw(st.sampled_from(["flip", "truncate", "overwrite"]))
    if what == "truncate":
        raw = raw[: data.draw(st.integers(0, len(raw) - 1))]
    elif what == "flip":
        for _ in range(data.draw(st.integers(1, 8))):
            i = data.draw(st.integers(0, len(raw) - 1))
            raw[i] ^= 1 << data.draw(st.integers(0, 7))
    else:
        i = data.draw(st.integers(0, len(raw) - 1))
        blob = data.draw(st.binary(min_size=1, max_size=64))
        raw[i : i + len(blob)] = blob
    f.write_bytes(bytes(raw))
    for fn in (
        lambda: list_topics([dst]),
        lambda: read_ranges([dst], "/lrf"),
        lambda: list(iter_images([dst], "/cam")),
        lambda: list(iter_images([dst], "/cam", reorder_buffer=None)),
    ):
        got = expect_input_error_or_value(fn)
        if isinstance(got, list):
            for stamp, img in got:
                assert isinstance(stamp, int) and img.ndim == 2
