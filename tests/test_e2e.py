"""End to end: simulated flights through the Snakemake DAG, checked against ICD section 5 and truth."""

from __future__ import annotations

import hashlib
import json

import h5py
import numpy as np
import pytest
import yaml

from pipeline.report.accuracy import compare
from pipeline.io.h5 import read_h5
from conftest import run_dag, with_processing

ICD_BASELINE = {
    "/pulse/time": ((None,), np.float64),
    "/pulse/time_utc": ((None,), np.float64),
    "/pulse/index": ((None,), np.int64),
    **{
        f"/antenna{k}/{n}": ((None, w), np.float64)
        for k in (1, 2)
        for n, w in (("position_ecef", 3), ("position_body", 3), ("attitude_body", 4), ("attitude_ned", 4))
    },
    "/baseline/vector_body": ((None, 3), np.float64),
    "/baseline/vector_ned": ((None, 3), np.float64),
    "/baseline/length": ((None,), np.float64),
    "/baseline/roll_angle": ((None,), np.float64),
    "/baseline/length_sigma": ((None,), np.float64),
    "/baseline/roll_angle_sigma": ((None,), np.float64),
    "/baseline/height_error": ((None,), np.float64),
    "/quality/valid": ((None,), np.bool_),
    "/quality/flags": ((None,), np.uint32),
}


def _sha(p):
    return hashlib.sha256(open(p, "rb").read()).hexdigest()


def test_baseline_product_layout(small_flight):
    sim, out = small_flight
    with h5py.File(out / "baseline.h5", "r") as f:
        n = f["/pulse/time"].shape[0]
        for name, (shape, dtype) in ICD_BASELINE.items():
            d = f[name]
            assert d.dtype == dtype, name
            assert d.shape == (n,) + shape[1:], name
            assert "units" in d.attrs and "description" in d.attrs, name
        # product version 1.1: GPS time without a CF "since" string, UTC time the pulse coordinate
        assert f.attrs["product_version"] == "1.1"
        pt = f["/pulse/time"].attrs
        assert (pt["units"], pt["time_scale"], pt["gps_week"], pt["reference_epoch"]) == (
            "s",
            "GPS",
            2316,
            "2024-05-26T00:00:00",
        )
        tu = f["/pulse/time_utc"]
        assert tu.attrs["units"] == "seconds since 2024-06-01T00:00:00" and tu.attrs["calendar"] == "standard"
        # the small flight starts 2024-06-01T10:00:00 UTC; GPS-UTC 18 s
        np.testing.assert_array_equal(tu[()], f["/pulse/time"][()] - (6 * 86400 + 18))
        for a in ("product_version", "software_version", "flight_id", "gps_week", "provenance"):
            assert a in f.attrs
        prov = json.loads(f.attrs["provenance"])
        assert prov["flight_config"]["flight_id"] == "small"
        assert "ant1" in prov["calibration"]
        assert any(k.endswith("sbet.out") for k in prov["sha256"])
        valid = f["/quality/valid"][()]
        assert 0.9 < valid.mean() < 1.0  # the first/last pulses lie outside the measured span
        for name, (_, dtype) in ICD_BASELINE.items():
            if dtype == np.float64 and not name.startswith("/pulse/time"):
                v = f[name][()]
                assert np.all(np.isnan(v[~valid])), name
                assert np.all(np.isfinite(v[valid])), name
        flags = f["/quality/flags"][()]
        assert np.all(flags[~valid] != 0)


def test_trajectories_layout(small_flight):
    sim, out = small_flight
    with h5py.File(out / "trajectories.h5", "r") as f:
        for k in (1, 2):
            t = f[f"antenna{k}/orbit/time"]
            assert t.attrs["units"] == "seconds since 2024-06-01T00:00:00"
            dt = np.diff(t[()])
            assert np.allclose(dt, 0.005, rtol=0, atol=1e-9)  # uniform POS epochs, the nominal interval
            assert f[f"antenna{k}/orbit/orbitType"][()] == b"Custom"
            assert f[f"antenna{k}/orbit/interpMethod"][()] == b"Hermite"
            assert f[f"antenna{k}/orbit/position"].shape == (t.shape[0], 3)
            assert f[f"antenna{k}/orbit/velocity"].shape == (t.shape[0], 3)
            q = f[f"antenna{k}/attitude/quaternions"][()]
            ok = np.isfinite(q).all(1)
            assert ok.all()  # the small flight has no gap: every row of the measured span is finite
            np.testing.assert_allclose(np.linalg.norm(q[ok], axis=1), 1.0, atol=1e-12)


def test_accuracy_against_truth_and_sigma_calibration(small_flight):
    sim, out = small_flight
    s = compare(out / "baseline.h5", sim / "truth.h5")
    # the reported sigmas describe the actual errors (ICD calibration target 0.7-1.4)
    assert 0.7 <= s["length_error_over_sigma_rms"] <= 1.4
    assert 0.7 <= s["roll_error_over_sigma_rms"] <= 1.4
    # no bias beyond the statistical spread of ~800 correlated samples (~10 independent frames)
    assert abs(s["length_bias_mm"]) < 1.5 * s["length_sigma_median_mm"]


def test_trajectory_positions_match_truth(small_flight):
    sim, out = small_flight
    tr = read_h5(out / "trajectories.h5")
    truth = read_h5(sim / "truth.h5")
    b = read_h5(out / "baseline.h5")
    # antenna ECEF positions at the pulses and at the POS epochs sample the same interpolants:
    # check the trajectory against the product's own per-pulse positions at common instants
    # both products' UTC times share one epoch
    for k in (1, 2):
        t_traj = tr[f"/antenna{k}/orbit/time"]
        common, i_tr, i_b = np.intersect1d(np.round(t_traj, 6), np.round(b["/pulse/time_utc"], 6), return_indices=True)
        assert common.size > 10
        p_tr = tr[f"/antenna{k}/orbit/position"][i_tr]
        p_b = b[f"/antenna{k}/position_ecef"][i_b]
        ok = np.isfinite(p_tr).all(1) & np.isfinite(p_b).all(1)
        np.testing.assert_allclose(p_tr[ok], p_b[ok], atol=1e-6)
        err = p_b[ok] - truth[f"/antenna{k}/position_ecef"][i_b][ok]
        assert np.sqrt(np.mean(np.sum(err**2, 1))) < 3e-3


def test_rerun_is_byte_identical(small_flight, tmp_path):
    sim, out = small_flight
    before = {n: _sha(out / n) for n in ("baseline.h5", "trajectories.h5")}
    for n in before:
        (out / n).unlink()
    run_dag(sim / "flight.yaml")
    assert {n: _sha(out / n) for n in before} == before


def test_chunked_equals_unchunked(small_flight, tmp_path):
    sim, out = small_flight
    flight = with_processing(sim / "flight.yaml", sim / "flight_chunked.yaml", tmp_path / "chunked", chunk_seconds=1.0)
    run_dag(flight)
    a, b = read_h5(out / "baseline.h5"), read_h5(tmp_path / "chunked" / "baseline.h5")
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    chunks = sorted((tmp_path / "chunked" / "work" / "ant1").glob("chunk_*.h5"))
    assert len(chunks) >= 3  # the 1.6 s flight spans several 1 s chunks (plus margins)


def test_variant_inputs_ros1_split_png_week_crossing(variant_flight):
    sim, out = variant_flight
    flight = yaml.safe_load((sim / "flight.yaml").read_text())
    assert len(flight["bags"]) == 3 and "leap_seconds" not in flight
    b = read_h5(out / "baseline.h5")
    assert b["/pulse/time"].max() > 604800.0  # the pulses run into the next GPS week
    # one epoch, the UTC midnight of the first row (Saturday 2024-05-25, 23:59:41 UTC); the GPS
    # week's start (23:59:42 UTC) changes nothing in the UTC times: 86381 s and on
    tr = read_h5(out / "trajectories.h5")
    with h5py.File(out / "trajectories.h5", "r") as f, h5py.File(out / "baseline.h5", "r") as g:
        for ds in (f["antenna1/orbit/time"], f["antenna2/attitude/time"], g["pulse/time_utc"]):
            assert ds.attrs["units"] == "seconds since 2024-05-25T00:00:00", ds.name
        assert g["pulse/time"].attrs["gps_week"] == flight["gps_week"]
    np.testing.assert_array_equal(b["/pulse/time_utc"], b["/pulse/time"] - (6 * 86400 + 18))  # Saturday of week 2315
    assert 86381.0 < tr["/antenna1/orbit/time"][0] < b["/pulse/time_utc"][b["/quality/valid"]][0]
    assert np.max(np.abs(np.diff(tr["/antenna1/orbit/time"]) - 0.005)) < 1e-9  # across the week boundary
    s = compare(out / "baseline.h5", sim / "truth.h5")
    assert s["valid"] > 0.9 * s["pulses"]
    assert 0.7 <= s["length_error_over_sigma_rms"] <= 1.4
    assert 0.7 <= s["roll_error_over_sigma_rms"] <= 1.4


def test_products_open_in_xarray_with_named_dimensions(small_flight):
    xr = pytest.importorskip("xarray")
    sim, out = small_flight
    b = xr.open_dataset(out / "baseline.h5", engine="h5netcdf", group="baseline")
    assert b["vector_body"].dims == ("time_utc", "xyz")
    assert b["length"].dims == ("time_utc",)
    assert b["length"].attrs["units"] == "m"
    q = xr.open_dataset(out / "baseline.h5", engine="h5netcdf", group="antenna1")
    assert q["attitude_ned"].dims == ("time_utc", "xyzw")
    p = xr.open_dataset(out / "baseline.h5", engine="h5netcdf", group="pulse")
    assert p["time"].attrs["time_scale"] == "GPS" and p["time"].dtype == np.float64
    o = xr.open_dataset(out / "trajectories.h5", engine="h5netcdf", group="antenna2/orbit", decode_times=False)
    assert o["position"].dims == ("time", "xyz") and "time" in o.coords
    a = xr.open_dataset(out / "trajectories.h5", engine="h5netcdf", group="antenna2/attitude")
    assert a["quaternions"].dims == ("time", "wxyz")
    # CF time decoding of the trajectory epochs works
    assert np.issubdtype(a["time"].dtype, np.datetime64)


def test_antenna_sigmas_describe_the_errors(small_flight):
    from scipy.spatial.transform import Rotation

    sim, out = small_flight
    b, t = read_h5(out / "baseline.h5"), read_h5(sim / "truth.h5")
    v = b["/quality/valid"]
    for k in (1, 2):
        e_p = (b[f"/antenna{k}/position_body"] - t[f"/antenna{k}/position_body"])[v]
        z_p = e_p / b[f"/antenna{k}/position_body_sigma"][v]
        # attitude error as a left rotation vector in body: R_est = exp([e]x) R_true
        e_r = (
            Rotation.from_quat(b[f"/antenna{k}/attitude_body"][v])
            * Rotation.from_quat(t[f"/antenna{k}/attitude_body"][v]).inv()
        ).as_rotvec()
        z_r = e_r / b[f"/antenna{k}/attitude_body_sigma"][v]
        for z in (z_p, z_r):
            assert 0.7 <= np.sqrt(np.mean(z**2)) <= 1.4  # measured 0.87-1.01 per axis


def test_batched_tracking_equals_per_frame_tracking_in_accuracy(small_flight):
    """measure_segment with windows of 8 frames per call (windows around the frame before the
    batch) against one frame per call (windows around the previous frame): the same full
    searches, centres within a small fraction of their noise, poses as close to the truth."""
    from pipeline.io.bags import iter_images
    from pipeline.io.config import load_calibration
    from pipeline.measure import measure_segment
    from pipeline.measure import range_at
    from pipeline.workflow.plan import plan_from_file
    from pipeline.workflow.steps.measure_frames import load_nominal
    from pipeline.timebase import unix_ns_to_gps_s

    sim, out = small_flight
    flight_yaml = next(sim.glob("*.yaml"))
    plan = plan_from_file(flight_yaml)
    fl = plan.flight
    cal = load_calibration(fl.calibration)["ant1"]
    ranges = read_h5(out / "work/ant1/ranges.h5")
    nominal = load_nominal(out / "work/ant1/nominal.h5")
    frames = list(iter_images(fl.bags, fl.topics["ant1"].image))
    segs = {}
    for f in frames:
        segs.setdefault(f[0] // 1_000_000_000, []).append(f)
    truth = read_h5(sim / "truth.h5")
    res = {}
    for batch in (1, 8):
        uv, err, sig, full = [], [], [], 0
        for seg in segs.values():
            st = np.array([s for s, _ in seg])
            t = unix_ns_to_gps_s(st, fl.gps_week, fl.leap_seconds) + cal.camera_time_offset_s
            r, rs = range_at(ranges, t, cal.laser.sigma, fl.processing.range_max_gap_s)
            tab = measure_segment(seg, t, r, rs, cal, nominal=nominal, track_batch=batch)
            uv.append(tab.uv_px)
            full += int(tab.full_search.sum())
            tt = truth["/frames/ant1/t_gps_s"]
            k = np.clip(np.searchsorted(tt, t), 1, tt.size - 1)
            k = np.where(np.abs(tt[k - 1] - t) < np.abs(tt[k] - t), k - 1, k)  # the nearest
            assert np.all(np.abs(tt[k] - t) < 1e-3)
            e = tab.t_cam_tgt - truth["/frames/ant1/t_cam_tgt"][k]
            err.append(e)
            sig.append(np.sqrt(np.diagonal(tab.cov_cam_tgt, axis1=1, axis2=2)[:, :3]))
        res[batch] = (np.concatenate(uv), np.concatenate(err), np.concatenate(sig), full)
    (uv1, e1, s1, f1), (uv8, e8, s8, f8) = res[1], res[8]
    assert f1 == f8 == len(segs)  # one full search per 1 s segment, none lost
    assert np.all(np.isfinite(uv1)) and np.all(np.isfinite(uv8))
    assert np.max(np.abs(uv8 - uv1)) < 0.3 * cal.centroid_sigma_px
    z1, z8 = np.sqrt(np.mean((e1 / s1) ** 2)), np.sqrt(np.mean((e8 / s8) ** 2))
    assert 0.7 < z1 < 1.4 and 0.7 < z8 < 1.4 and abs(z8 - z1) < 0.05


def test_a_flight_beyond_the_fit_stretch_is_processed_per_frame_and_says_so(tmp_path):
    """Issue 21, step 0: with 1 kHz lasers the small flight has more events than the smoother's
    fit stretch (1500), so its model would serve data it was not fitted on. Both sides are then
    interpolated per frame (flags ANTk_PER_FRAME, info), and the chain_frames log, the
    provenance's ``estimator`` and the report say so; the pulses are as valid as per-frame's."""
    from pipeline.flags import Flag
    from pipeline.sim.flight import load_scenario, merge, simulate

    from conftest import SMALL

    sc = merge(load_scenario(SMALL), {"flight_id": "fastlaser", "laser": {"rate_hz": 1000.0}})
    flight = simulate(sc, tmp_path / "sim", output_dir=tmp_path / "out")
    run_dag(flight)
    out = tmp_path / "out"
    with h5py.File(out / "baseline.h5") as f:
        est = json.loads(f.attrs["provenance"])["estimator"]
        flags, valid = f["quality/flags"][()], f["quality/valid"][()]
    assert est["requested"] == "smoother"
    for k in (1, 2):
        assert est[f"ant{k}"].startswith("per_frame: smoother not validated for this flight: the motion model was fit")
        assert np.all(flags[valid] & np.uint32(Flag[f"ANT{k}_PER_FRAME"]))
        assert "falls back to per-frame" in (out / "logs" / f"chain_frames_ant{k}.log").read_text()
    page = (out / "report" / "index.html").read_text()
    assert "Estimator (processing.estimator: smoother)" in page and "per_frame: smoother not validated" in page
    # the same numbers and validity as processing.estimator: per_frame; the flags differ by the
    # two info bits of the fallback
    run_dag(with_processing(flight, flight.parent / "pf.yaml", tmp_path / "pf", estimator="per_frame"))
    a, b = read_h5(out / "baseline.h5"), read_h5(tmp_path / "pf" / "baseline.h5")
    assert valid.mean() > 0.95 and np.array_equal(b["/quality/valid"], valid)
    for k in ("/baseline/length", "/baseline/roll_angle", "/baseline/length_sigma", "/antenna2/position_ecef"):
        np.testing.assert_array_equal(a[k], b[k])
    fb = np.uint32(Flag.ANT1_PER_FRAME | Flag.ANT2_PER_FRAME)
    np.testing.assert_array_equal(a["/quality/flags"] & ~fb, b["/quality/flags"])
