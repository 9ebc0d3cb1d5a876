"""The products read the way their users read them (issue 12, product version 1.1): ISCE3's HDF5
loaders of orbits and attitudes (re-implemented from isce3's source in tests/isce3_loaders.py),
xarray / CF time decoding, and the snippets of docs/products.md "Reading the products"."""

from __future__ import annotations

import datetime as dt
import re
import sys
import types

import h5py
import numpy as np
import pytest
import yaml
from scipy.spatial.transform import Rotation

import isce3_loaders as isce3
from conftest import REPO
from pipeline.frames import R_ecef_ned, ecef2geodetic
from pipeline.io.sbet import read_sbet
from pipeline.timebase import GPS_EPOCH_UNIX_S, SECONDS_PER_WEEK

GROUPS_BASELINE = ("pulse", "antenna1", "antenna2", "baseline", "quality")
DEMO = REPO / "outputs" / "demo-001"  # `make demo` (config/demo.yaml)
GROUPS_TRAJ = tuple(f"antenna{k}/{g}" for k in (1, 2) for g in ("orbit", "attitude"))


@pytest.fixture(params=["small", "demo"])
def products(request):
    """(simdir, outdir) of the small test flight, and of the demo flight where `make demo` made it."""
    if request.param == "demo":
        if not ((DEMO / "baseline.h5").exists() and (DEMO / "sim" / "flight.yaml").exists()):
            pytest.skip("no demo products (make demo)")
        return DEMO / "sim", DEMO
    return request.getfixturevalue("small_flight")


def _flight(sim):
    return yaml.safe_load((sim / "flight.yaml").read_text())


def true_utc_ns(t_gps_s, gps_week, leap_seconds):
    """The ICD section 3 conversion, GPS seconds of week -> Unix ns (UTC), in integers."""
    t = np.asarray(t_gps_s, np.float64)
    whole = np.floor(t)
    ns = whole.astype(np.int64) * 1_000_000_000 + np.rint((t - whole) * 1e9).astype(np.int64)
    return ns + (GPS_EPOCH_UNIX_S + SECONDS_PER_WEEK * gps_week - leap_seconds) * 1_000_000_000


# ----------------------------------------------------------------------------- ISCE3's loaders


def test_isce3_loaders_accept_the_trajectories(products):
    sim, out = products
    with h5py.File(out / "trajectories.h5", "r") as f:
        assert f.attrs["product_version"] == "1.1"
        for k in (1, 2):
            o = isce3.Orbit.load_from_h5(f[f"antenna{k}/orbit"])
            a = isce3.Attitude.load_from_h5(f[f"antenna{k}/attitude"])
            assert o.interp_method == "Hermite" and o.type == "Custom"
            # the epoch is the UTC midnight of the first row, the times within a day of it
            assert o.reference_epoch == a.reference_epoch
            assert o.reference_epoch.time() == dt.time(0, 0, 0)
            t = f[f"antenna{k}/orbit/time"][()]
            assert 0.0 <= t[0] < 86400.0
            # ISCE3 relabels the rows first + i * spacing, spacing = time[1] - time[0] as doubles,
            # which differs from 0.005 s by a fraction of the doubles' step at 36000 s (7.3e-12 s):
            # 1.5e-9 s at the last of these 318 rows (docs/products.md: grows with the rows)
            relabel = np.abs(o.time(np.arange(o.size)) - t)
            assert relabel.max() < 1e-11 * o.size, relabel.max()
            assert o.spacing == pytest.approx(0.005, abs=1e-10)
            # the first and last rows are finite: ISCE3 would return NaN without an error otherwise
            for name in ("position", "velocity"):
                v = f[f"antenna{k}/orbit/{name}"][()]
                assert np.isfinite(v[[0, -1]]).all(), name
            assert np.isfinite(a.quaternions[[0, -1]]).all()
            np.testing.assert_array_equal(a.time, t)


def test_isce3_loader_checks_fail_on_bad_groups(tmp_path):
    """The re-implementation rejects what ISCE3 rejects (else the test above proves nothing)."""

    def group(**over):
        p = tmp_path / f"g{len(list(tmp_path.iterdir()))}.h5"
        t = over.pop("time", 100.0 + 0.005 * np.arange(10))
        with h5py.File(p, "w") as f:
            d = f.create_dataset("o/time", data=t)
            d.attrs["units"] = over.pop("units", "seconds since 2024-06-01T00:00:00")
            f["o/position"] = over.pop("position", np.ones((len(t), 3)))
            f["o/velocity"] = np.ones((len(t), 3))
            for k, v in over.items():
                f[f"o/{k}"] = v
        return h5py.File(p, "r")["o"]

    isce3.Orbit.load_from_h5(group())
    for bad, words in [
        (dict(units="seconds since 2024-06-01T00:00:00Z"), "ISO-8601"),
        (dict(units="seconds since 2024-06-01 00:00:00 UTC"), "ISO-8601"),
        (dict(time=100.0 + 0.005 * np.arange(10) + np.r_[0, 0, 0, 2e-9, 0, 0, 0, 0, 0, 0]), "non-uniform"),
        (dict(position=np.ones((10, 4))), "vector size"),
        (dict(interpMethod=np.bytes_("Linear")), "interpolation method"),
        (dict(time=np.array([100.0])), "at least two"),
    ]:
        with pytest.raises((isce3.Isce3Error, ValueError), match=words):
            isce3.Orbit.load_from_h5(group(**bad))
    # NaN rows inside the span: no error, NaN positions (why the products have none at the ends)
    p = np.ones((10, 3))
    p[0] = np.nan
    o = isce3.Orbit.load_from_h5(group(position=p))
    assert np.isnan(o.interpolate(100.001)[0]).all() and np.isfinite(o.interpolate(100.03)[0]).all()
    with pytest.raises(isce3.Isce3Error, match="outside"):
        o.interpolate(99.0)


def test_hermite_of_the_orbits_matches_every_valid_pulse(products):
    """At every valid pulse, ISCE3's Hermite interpolation of each antenna's orbit at time_utc is
    finite and within 0.05 mm of position_ecef (the same interpolants sampled twice)."""
    sim, out = products
    with h5py.File(out / "trajectories.h5", "r") as f, h5py.File(out / "baseline.h5", "r") as b:
        valid = b["quality/valid"][()]
        t = b["pulse/time_utc"][()][valid]
        assert valid.sum() > 0.9 * valid.size
        # the same epoch: the units strings are equal
        assert b["pulse/time_utc"].attrs["units"] == f["antenna1/orbit/time"].attrs["units"]
        dev = []
        for k in (1, 2):
            o = isce3.Orbit.load_from_h5(f[f"antenna{k}/orbit"])
            pos, vel = o.interpolate(t)  # raises if a valid pulse is outside the orbit
            assert np.isfinite(pos).all() and np.isfinite(vel).all()
            dev.append(np.linalg.norm(pos - b[f"antenna{k}/position_ecef"][()][valid], axis=1).max())
            # the attitude: slerp of R_ecef_ant at the pulse against R_ecef_ned(body origin) R_ned_ant
            a = isce3.Attitude.load_from_h5(f[f"antenna{k}/attitude"])
            q_ned = b[f"antenna{k}/attitude_ned"][()][valid]
            R_body_ant = Rotation.from_quat(b[f"antenna{k}/attitude_body"][()][valid])
            R_ned_body = Rotation.from_quat(q_ned) * R_body_ant.inv()
            p_ant = b[f"antenna{k}/position_ecef"][()][valid]
            lat, lon, _ = ecef2geodetic(p_ant)
            for _ in range(2):  # the NED frame is at the body origin, about 6 m from the antenna
                R_ecef_body = R_ecef_ned(lat, lon) * R_ned_body
                lat, lon, _ = ecef2geodetic(p_ant - R_ecef_body.apply(b[f"antenna{k}/position_body"][()][valid]))
            R_ref = R_ecef_ned(lat, lon) * Rotation.from_quat(q_ned)
            q = np.array([a.interpolate(ti) for ti in t])[:, [1, 2, 3, 0]]
            ang = (Rotation.from_quat(q) * R_ref.inv()).magnitude()
            on_row = np.isin(np.round(t, 6), np.round(a.time, 6))
            assert on_row.sum() > 10 and ang[on_row].max() < 1e-9, ang[on_row].max()
            # between rows slerp is not the product's spline through noisy frame attitudes (steps of
            # up to 1.8 mrad a row on this short-lens flight), but close to it
            assert ang.max() < 2e-3, ang.max()
        assert max(dev) < 5e-5, dev  # measured 5.2 um on the small flight (2.9 um on the demo)


# ----------------------------------------------------------------------------- xarray, CF times


def _all_vars(xr, path, groups):
    for g in groups:
        ds = xr.open_dataset(path, engine="h5netcdf", group=g)
        yield g, ds


def test_xarray_decodes_true_utc_and_nothing_wrong(products):
    xr = pytest.importorskip("xarray")
    sim, out = products
    fl = _flight(sim)
    week, leap = fl["gps_week"], fl.get("leap_seconds", 18)
    with h5py.File(out / "baseline.h5", "r") as f:
        t_gps = f["pulse/time"][()]
        assert f["pulse/time"].attrs["units"] == "s" and f["pulse/time"].attrs["gps_week"] == week
    truth = true_utc_ns(t_gps, week, leap).astype("datetime64[ns]")
    decoded = {}
    for g, ds in _all_vars(xr, out / "baseline.h5", GROUPS_BASELINE):
        # every group opens with the pulse coordinate, decoded to the true UTC instant of every pulse
        assert ds["time_utc"].dtype == np.dtype("datetime64[ns]"), g
        err = np.abs((ds["time_utc"].values - truth).astype(np.int64))
        assert err.max() <= 10, (g, err.max())  # ns; measured 1 ns (float64 seconds at 3.6e4 s)
        for name, v in ds.variables.items():
            if v.dtype.kind in "mM":
                decoded[f"{g}/{name}"] = v
        assert "pulses" not in ds.dims and all(d in ("time_utc", "xyz", "xyzw") for d in ds.dims), g
    # nothing else decodes to a time: /pulse/time (GPS, units "s") stays seconds
    assert sorted(decoded) == [f"{g}/time_utc" for g in sorted(GROUPS_BASELINE)]
    p = xr.open_dataset(out / "baseline.h5", engine="h5netcdf", group="pulse")
    assert p["time"].dtype == np.float64 and p["time"].attrs["time_scale"] == "GPS"
    # trajectories: every row decodes to the UTC instant of an SBET record (the grid of the records)
    sbet = read_sbet(sim / fl["sbet"])
    for g, ds in _all_vars(xr, out / "trajectories.h5", GROUPS_TRAJ):
        times = [n for n, v in ds.variables.items() if v.dtype.kind in "mM"]
        assert times == ["time"], (g, times)
        gps = sbet.t_gps_s
        rec_ns = true_utc_ns(gps, week, leap)
        got = ds["time"].values.astype("datetime64[ns]").astype(np.int64)
        j = np.searchsorted(rec_ns, got).clip(1, rec_ns.size - 1)
        near = np.minimum(np.abs(rec_ns[j] - got), np.abs(rec_ns[j - 1] - got))
        assert near.max() <= 1000, (g, near.max())
    # and the two products join on time: pulses at orbit rows have the same instant
    o = xr.open_dataset(out / "trajectories.h5", engine="h5netcdf", group="antenna1/orbit")
    b = xr.open_dataset(out / "baseline.h5", engine="h5netcdf", group="antenna1")
    common = np.intersect1d(o["time"].values.astype("datetime64[us]"), b["time_utc"].values.astype("datetime64[us]"))
    assert common.size > 10
    j = b.sel(time_utc=common.astype("datetime64[ns]"), method="nearest", tolerance=np.timedelta64(1, "us"))
    k = o.sel(time=common.astype("datetime64[ns]"), method="nearest", tolerance=np.timedelta64(1, "us"))
    ok = np.isfinite(j["position_ecef"].values).all(1) & np.isfinite(k["position"].values).all(1)
    np.testing.assert_allclose(j["position_ecef"].values[ok], k["position"].values[ok], rtol=0, atol=1e-6)


# ----------------------------------------------------------------------------- docs snippets


def _snippets():
    text = (REPO / "docs" / "products.md").read_text()
    sec = text.split("## Reading the products", 1)[1].split("\n## ", 1)[0]
    return re.findall(r"```python\n(.*?)```", sec, re.S)


def test_docs_reading_the_products_snippets_run(small_flight, monkeypatch, capsys):
    """Every snippet of docs/products.md "Reading the products" runs on the small flight's
    products (isce3 stood in by tests/isce3_loaders.py: it is not installable from PyPI)."""
    pytest.importorskip("xarray")
    sim, out = small_flight
    blocks = _snippets()
    assert len(blocks) >= 3 and any("isce3" in b for b in blocks) and any("xarray" in b for b in blocks)
    fake = types.ModuleType("isce3")
    fake.core = isce3.core
    monkeypatch.setitem(sys.modules, "isce3", fake)
    monkeypatch.chdir(out)
    for code in blocks:
        exec(compile(code, "docs/products.md", "exec"), {})
    printed = capsys.readouterr().out
    assert "nan" not in printed.lower()
