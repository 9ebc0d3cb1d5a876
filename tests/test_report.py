"""Tests for pipeline.report: figures, index.html, summary numbers, robustness without data."""

from __future__ import annotations

import json
import shutil

import h5py
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.io.h5 import read_h5
from pipeline.report import FIGURES, TRUTH_FIGURES, flight_inputs, summary, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _write(out, truth=None):
    """The report of a flight's output_dir as the command line writes it (its DAG layout)."""
    return write_report(out / "report", **flight_inputs(out), truth=truth)


def _summary(out, truth=None):
    return summary(**flight_inputs(out), truth=truth)


def _check_figures(index, names):
    html = index.read_text(encoding="utf-8")
    for name in names:
        p = index.parent / name
        assert p.exists(), name
        data = p.read_bytes()
        assert data[:8] == PNG_MAGIC and len(data) > 2000, name
        assert f"src='{name}'" in html, name
    return html


@pytest.fixture(scope="module")
def report_copy(small_flight, tmp_path_factory):
    """A copy of the small flight's products (tests here modify or overwrite the report)."""
    _, out = small_flight
    dst = tmp_path_factory.mktemp("report") / "out"
    shutil.copytree(out, dst, ignore=shutil.ignore_patterns("report", "chunk_*.h5"))
    return dst


def test_report_with_truth(small_flight, report_copy):
    sim, _ = small_flight
    index = _write(report_copy, truth=sim / "truth.h5")  # its speed: make bench (write_report's seconds)
    assert index == report_copy / "report" / "index.html"
    html = _check_figures(index, FIGURES + TRUTH_FIGURES)
    assert "Accuracy against the truth" in html
    for bit in ("ANT1_NO_MEASUREMENT", "OUTSIDE_MEASURED_SPAN", "ANT2_FRAMES_DROPPED"):
        assert bit in html
    assert (index.parent / "summary.json").exists()


def test_report_without_truth_and_deterministic(report_copy):
    index = _write(report_copy)
    html = _check_figures(index, FIGURES)
    for name in TRUTH_FIGURES:
        assert name not in html
    again = _write(report_copy).read_text(encoding="utf-8")
    assert again == html


def test_summary_matches_product(small_flight, report_copy):
    sim, _ = small_flight
    s = _summary(report_copy, truth=sim / "truth.h5")
    p = read_h5(report_copy / "baseline.h5")
    v = p["/quality/valid"]
    assert s["pulses"] == v.size and s["valid"] == int(v.sum())
    assert s["length_sigma_median_mm"] == pytest.approx(1e3 * np.median(p["/baseline/length_sigma"][v]))
    assert s["flag_counts"]["ANT1_NO_MEASUREMENT"] == int(np.sum(p["/quality/flags"] & 1))
    # radar.wavelength: the height of one phase cycle, lambda r sin(theta) / (B cos(theta - alpha))
    with h5py.File(report_copy / "baseline.h5", "r") as f:
        radar = json.loads(f.attrs["provenance"])["flight_config"]["radar"]
    B, alpha = np.median(p["/baseline/length"][v]), np.median(p["/baseline/roll_angle"][v])
    th = radar["look_angle"]
    expect = radar["wavelength"] * radar["slant_range"] * np.sin(th) / (B * np.cos(th - alpha))
    assert s["height_of_ambiguity_m"] == pytest.approx(expect, rel=1e-6)
    for side in ("ant1", "ant2"):
        d = s["sides"][side]
        f = read_h5(report_copy / "work" / side / "frames.h5")
        assert d["frames"] == f["/t_gps_s"].size and d["with_pose"] == int(f["/ok"].sum())
        # post-fit range residuals are far below the LRF sigma (the range fixes the depth)
        assert d["range_residual_rms_mm"] < 0.1
        assert 0.3 < d["range_residual_standardised_rms"] < 2.0
    assert s["truth"]["valid"] == s["valid"]


def test_report_side_without_valid_frames(report_copy, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(report_copy, out, ignore=shutil.ignore_patterns("report"))
    with h5py.File(out / "work" / "ant2" / "frames.h5", "r+") as f:
        f["ok"][...] = False
        f["status"][...] = 8  # TOO_FEW_LEDS
        for k in ("q_cam_tgt", "t_cam_tgt", "chi2", "p_body_ant"):
            f[k][...] = np.nan
    with h5py.File(out / "baseline.h5", "r+") as f:
        f["quality/valid"][...] = False
        f["quality/flags"][...] = 2
        for g in ("baseline", "antenna1", "antenna2"):
            for k in f[g]:
                f[g][k][...] = np.nan
    index = _write(out)
    _check_figures(index, FIGURES)
    s = _summary(out)
    assert s["valid"] == 0 and s["sides"]["ant2"]["with_pose"] == 0
    assert s["sides"]["ant2"]["status_counts"]["TOO_FEW_LEDS"] == s["sides"]["ant2"]["frames"]
    # no per-frame tables at all
    shutil.rmtree(out / "work")
    _check_figures(_write(out), FIGURES)
    assert _summary(out)["sides"]["ant1"]["available"] is False


def test_report_bad_inputs(report_copy, tmp_path):
    with pytest.raises(InputError, match="product not found"):
        _write(tmp_path)
    with pytest.raises(InputError, match="truth file not found"):
        _write(report_copy, truth=tmp_path / "missing.h5")
    with h5py.File(tmp_path / "truth.h5", "w") as f:
        f["pulse/time"] = np.arange(3.0)
    with pytest.raises(InputError, match="cannot compare"):
        _write(report_copy, truth=tmp_path / "truth.h5")


def test_report_reads_only_its_inputs(small_flight, report_copy, tmp_path):
    """The report reads the files it is given (the rule's inputs), wherever they are: the same
    report from copies under other names in a folder without the DAG's layout, with the
    calibration file given; a frames table given but missing is an error."""
    sim, _ = small_flight
    ref = _write(report_copy)
    src = tmp_path / "elsewhere"
    src.mkdir()
    given = {
        "baseline": src / "product.h5",
        "calibration": src / "cal.yaml",
        "frames": {s: src / f"{s}_table.h5" for s in ("ant1", "ant2")},
    }
    shutil.copy(report_copy / "baseline.h5", given["baseline"])
    shutil.copy(sim / "raw" / "calibration.yaml", given["calibration"])
    for s, p in given["frames"].items():
        shutil.copy(report_copy / "work" / s / "frames.h5", p)
    index = write_report(tmp_path / "rep", **given)
    assert index == tmp_path / "rep" / "index.html"
    for name in FIGURES + ("summary.json", "index.html"):
        assert (index.parent / name).read_bytes() == (ref.parent / name).read_bytes(), name
    assert summary(**given) == _summary(report_copy)
    with pytest.raises(InputError, match="per-frame table not found"):
        write_report(tmp_path / "rep2", baseline=given["baseline"], frames={"ant1": src / "none.h5"})
    one = summary(baseline=given["baseline"], frames={"ant2": given["frames"]["ant2"]})
    assert one["sides"]["ant1"] == {"frames": 0, "available": False} and one["sides"]["ant2"]["available"]


def test_report_of_the_demo_flight(tmp_path):
    """The demo flight's own scenario (paper camera, 100 Hz, ROS 2 mcap in parts), shortened to
    0.6 s: the DAG's write_report rule writes every figure, non-empty, and `insar-baseline demo`'s
    report with the truth adds the error figures."""
    from conftest import run_dag
    from pipeline.cli import REPO
    from pipeline.sim.flight import load_scenario, merge, simulate

    sc = merge(load_scenario(REPO / "config" / "demo.yaml"), {"duration_s": 0.6})
    flight = simulate(sc, tmp_path / "sim", output_dir=tmp_path / "out")
    run_dag(flight)
    _check_figures(tmp_path / "out" / "report" / "index.html", FIGURES)
    index = _write(tmp_path / "out", truth=tmp_path / "sim" / "truth.h5")
    _check_figures(index, FIGURES + TRUTH_FIGURES)


# ----------------------------------------------------------------------------- bounded memory


def _stream(m, x, bs):
    for a in range(0, x.size, bs):
        m.add(x[a : a + bs])
    if m.needs_refine:
        m.begin_refine()
    while m.needs_refine:
        for a in range(0, x.size, bs):
            m.refine(x[a : a + bs])
        m.end_pass()
    return m.value()


def test_streamed_median_is_exact(monkeypatch):
    """The median of a stream longer than the sample (second pass) is np.median's, whatever
    the block size: noise, ties (DN), periodic (sigmas repeat every camera frame), repeated."""
    import pipeline.report.stats as R

    monkeypatch.setattr(R, "SAMPLE_CAP", 1 << 10)
    monkeypatch.setattr(R, "REFINE_CAP", 1 << 7)  # and narrow by the histogram
    rng = np.random.default_rng(3)
    cases = [
        rng.normal(size=50_001),
        rng.integers(150, 230, 60_000).astype(float),
        np.tile(np.sin(np.arange(80) * 2 * np.pi / 80), 1000) + 1e-9 * np.arange(80_000),
        np.tile(rng.normal(size=900), 60),
        np.full(5000, 2.5),
        np.where(rng.random(20_000) < 0.3, np.nan, rng.normal(size=20_000)),
        rng.normal(size=700),
    ]
    for x in cases:
        ref = float(np.median(x[np.isfinite(x)]))
        assert _stream(R.Median(keep=False), x, 1000) == ref
        assert _stream(R.Median(), x, 777) == ref
    assert np.isnan(R.Median().value())


def test_series_bins_match_brute_force(monkeypatch):
    """Per time bin min/max of the finite values (and their first/last times), time-ordered
    blocks (runs) or not (ufunc.at); raw samples for short tables."""
    import pipeline.report.stats as R

    rng = np.random.default_rng(5)
    n = 10_000
    t = np.sort(rng.uniform(0, 100, n))
    y = rng.normal(size=n)
    y[rng.random(n) < 0.1] = np.nan
    y[(t > 40) & (t < 45)] = np.nan  # a gap
    b1, b2 = R.Bins(n, t[0], t[-1]), R.Bins(n, t[0], t[-1])
    s1, s2 = R.Series(b1), R.Series(b2)
    perm = rng.permutation(n)
    for a in range(0, n, 999):
        s1.add(t[a : a + 999], y[a : a + 999], b1.block(t[a : a + 999]))
        p = perm[a : a + 999]
        s2.add(t[p], y[p], b2.block(t[p]))
    tt1, yy1 = s1.xy(0.0)
    tt2, yy2 = s2.xy(0.0)
    np.testing.assert_array_equal(tt1, tt2)
    np.testing.assert_array_equal(yy1, yy2)
    k = np.clip(np.searchsorted(b1.edges, t, side="right") - 1, 0, b1.nb - 1)
    for j in rng.choice(b1.nb, 50):
        sel = (k == j) & np.isfinite(y)
        if sel.any():
            assert yy1[2 * j] == y[sel].min() and yy1[2 * j + 1] == y[sel].max()
            assert tt1[2 * j] == t[sel].min() and tt1[2 * j + 1] == t[sel].max()
        else:
            assert np.isnan(yy1[2 * j]) and np.isnan(yy1[2 * j + 1])
    short = R.Bins(100)
    s = R.Series(short)
    s.add(t[:100][::-1], y[:100][::-1], short.block(t[:100]))
    tt, yy = s.xy(1.0, 2.0)
    np.testing.assert_array_equal(tt, t[:100] - 1.0)
    np.testing.assert_array_equal(yy, 2.0 * y[:100])


def test_report_in_small_blocks_is_the_same(small_flight, report_copy, tmp_path, monkeypatch):
    """Tiny blocks, samples and the envelope threshold (every long-flight code path on the
    small flight): the same summary, counts and medians exact, sums to rounding."""
    import pipeline.report.stats as R

    sim, _ = small_flight
    ref = _summary(report_copy, truth=sim / "truth.h5")
    monkeypatch.setattr(R, "block_rows", lambda datasets: 64)
    monkeypatch.setattr(R, "SAMPLE_CAP", 50)
    monkeypatch.setattr(R, "HIST_CAP", 50)
    monkeypatch.setattr(R, "REFINE_CAP", 8)
    monkeypatch.setattr(R, "MAX_POINTS", 100)
    out = tmp_path / "out"
    shutil.copytree(report_copy, out, ignore=shutil.ignore_patterns("report"))
    index = _write(out, truth=sim / "truth.h5")
    _check_figures(index, FIGURES + TRUTH_FIGURES)
    got = _summary(out, truth=sim / "truth.h5")

    def same(a, b, path=""):
        if isinstance(a, dict):
            assert a.keys() == b.keys(), path
            for k in a:
                same(a[k], b[k], f"{path}/{k}")
        elif isinstance(a, float):
            exact = "median" in path or path.endswith(("_hz", "_gps_s"))
            ok = b == (a if exact else pytest.approx(a, rel=1e-12, nan_ok=True))
            assert ok or (np.isnan(a) and np.isnan(b)), path
        else:
            assert a == b, path

    same(ref, got)
    # a per-frame table not in time order (not written by chain_frames): the same numbers
    with h5py.File(out / "work" / "ant1" / "frames.h5", "r+") as f:
        perm = np.random.default_rng(1).permutation(f["t_gps_s"].shape[0])
        for k in f:
            if isinstance(f[k], h5py.Dataset) and f[k].shape[:1] == perm.shape:
                f[k][...] = f[k][()][perm]
    _check_figures(_write(out, truth=sim / "truth.h5"), FIGURES + TRUTH_FIGURES)
    same(ref, _summary(out, truth=sim / "truth.h5"))


def test_report_memory_does_not_grow_with_the_flight(tmp_path, monkeypatch):
    """Peak traced allocation of the summary of a synthetic product 8x longer stays flat: no
    per-pulse dataset is read whole (small caps and blocks, so that a small file shows it)."""
    import tracemalloc

    import pipeline.report.stats as R

    monkeypatch.setattr(R, "BLOCK_BYTES", 1 << 18)
    monkeypatch.setattr(R, "SAMPLE_CAP", 1 << 12)
    monkeypatch.setattr(R, "REFINE_CAP", 1 << 12)
    peaks = []
    for n in (50_000, 400_000):
        out = tmp_path / f"n{n}"
        out.mkdir()
        rng = np.random.default_rng(0)
        with h5py.File(out / "baseline.h5", "w") as f:
            f["pulse/time"] = 1e5 + np.arange(n) / 2000.0
            f["quality/valid"] = rng.random(n) > 0.01
            f["quality/flags"] = np.where(f["quality/valid"][()], 0, 1).astype(np.uint32)
            f["quality/flags"].attrs["bit_0_ANT1_NO_MEASUREMENT"] = "no antenna 1 pose"
            for k in ("length", "length_sigma", "roll_angle", "roll_angle_sigma", "height_error"):
                f[f"baseline/{k}"] = 1.0 + 0.01 * np.sin(np.arange(n) * 2 * np.pi / 80) + 1e-3 * rng.normal(size=n)
        tracemalloc.start()
        s = _summary(out)
        peaks.append(tracemalloc.get_traced_memory()[1])
        tracemalloc.stop()
        with h5py.File(out / "baseline.h5") as f:
            v = f["quality/valid"][()]
            assert s["valid"] == v.sum()
            assert s["length_sigma_median_mm"] == 1e3 * np.median(f["baseline/length_sigma"][()][v])
    # one whole float64 column of the long product alone would be 3.2 MB
    assert peaks[1] < 1.1 * peaks[0], peaks


def test_compare_is_the_reports_accuracy(small_flight, report_copy, tmp_path):
    """One implementation: `compare` (the demo, the studies, the e2e tests) gives the report's
    accuracy table, and both the numbers of the whole-array formulas (pipeline.evaluate of
    before, kept here as the reference)."""
    from scipy.spatial.transform import Rotation

    from pipeline.evaluate import compare as alias
    from pipeline.report.accuracy import ARCSEC, TruthMismatch, compare

    sim, _ = small_flight
    got = compare(report_copy / "baseline.h5", sim / "truth.h5")
    assert got == _summary(report_copy, truth=sim / "truth.h5")["truth"]
    assert alias is compare
    p, t = read_h5(report_copy / "baseline.h5"), read_h5(sim / "truth.h5")
    v = p["/quality/valid"]

    def rms(x):
        return float(np.sqrt(np.mean(np.square(x))))

    eL = (p["/baseline/length"] - t["/baseline/length"])[v]
    er = (p["/baseline/roll_angle"] - t["/baseline/roll_angle"])[v]
    ref = {
        "pulses": v.size,
        "valid": int(v.sum()),
        "length_rms_mm": 1e3 * rms(eL),
        "length_bias_mm": 1e3 * np.mean(eL),
        "roll_rms_arcsec": rms(er) / ARCSEC,
        "roll_bias_arcsec": np.mean(er) / ARCSEC,
        "length_error_over_sigma_rms": rms(eL / p["/baseline/length_sigma"][v]),
        "roll_error_over_sigma_rms": rms(er / p["/baseline/roll_angle_sigma"][v]),
        "length_sigma_median_mm": 1e3 * np.median(p["/baseline/length_sigma"][v]),
        "roll_sigma_median_arcsec": np.median(p["/baseline/roll_angle_sigma"][v]) / ARCSEC,
        "height_error_median_m": np.median(p["/baseline/height_error"][v]),
    }
    for k in (1, 2):
        e = (p[f"/antenna{k}/position_ecef"] - t[f"/antenna{k}/position_ecef"])[v]
        ref[f"antenna{k}_ecef_rms_mm"] = 1e3 * rms(np.linalg.norm(e, axis=1))
        dq = (
            Rotation.from_quat(p[f"/antenna{k}/attitude_body"][v])
            * Rotation.from_quat(t[f"/antenna{k}/attitude_body"][v]).inv()
        )
        ref[f"antenna{k}_attitude_rms_arcsec"] = rms(dq.magnitude()) / ARCSEC
    assert got.keys() == ref.keys()
    for k in ref:
        assert got[k] == pytest.approx(ref[k], rel=1e-12), k
    with h5py.File(tmp_path / "truth_other.h5", "w") as f:
        f["pulse/time"] = t["/pulse/time"] + 1e-3
    with pytest.raises(TruthMismatch, match="different pulse times"):
        compare(report_copy / "baseline.h5", tmp_path / "truth_other.h5")


# ----------------------------------------------------------------------------- range residuals


def _range_columns(geo, sol, range_m):
    """The frames.h5 columns of solved frames that pipeline.report.ranges reads."""
    return {
        "range_m": range_m,
        "range_sigma_m": np.full(range_m.size, geo.sigma_range_m),
        "q_cam_tgt": sol.R_cam_tgt.as_quat(),
        "t_cam_tgt": sol.t_cam_tgt,
        "cov_cam_tgt": sol.cov,
        "status": sol.status,
    }


@pytest.mark.parametrize("lens_mm", [56.2, 12.0])  # the paper's lens; a short one (leverage ~1)
def test_range_residual_standardised_by_its_own_sigma(lens_mm):
    """The range residual over its own sigma is N(0, 1) when the sigmas are right, whatever the
    leverage: sigma_r sqrt(1 - h) with the range in the fit (its square is the fit's chi2, 1 dof),
    sqrt(sigma_r^2 + j C j^T) with the range left out (the pose the image's alone). LED centres
    four times better than the calibration states (bright LEDs, centroid_sigma unchanged) read
    sqrt(mean((1 - h) + h / 16)) < 1, and chi2 reads the same: a true diagnosis."""
    from dataclasses import replace

    from scipy.spatial.transform import Rotation

    from pipeline.camera import Camera
    from pipeline.report.ranges import range_residuals
    from pipeline.resection import PoseStatus, solve_poses
    from pipeline.studies.montecarlo import default_geometry, simulate

    geo = default_geometry()
    f = lens_mm / 0.0074
    geo = replace(geo, camera=Camera(1600, 1200, f, f, 874.32, 618.73, np.zeros(5)))
    n = 4000
    rng = np.random.default_rng(2)
    cal = type("Cal", (), {"laser": geo.laser, "reflector": geo.reflector})

    def solve(uv, r):  # the true pose as the prior: the image alone has several P3P roots
        prior = (Rotation.concatenate([geo.R_cam_tgt] * n), np.tile(geo.t_cam_tgt, (n, 1)))
        return solve_poses(
            geo.camera,
            geo.laser,
            geo.reflector,
            geo.leds_tgt,
            uv,
            r,
            prior=prior,
            sigma_px=geo.sigma_px,
            sigma_range_m=geo.sigma_range_m,
            n_threads=1,
        )

    for k in (1.0, 0.25):  # true centroid noise / stated centroid_sigma
        uv, r = simulate(replace(geo, sigma_px=k * geo.sigma_px), n, rng)
        sol = solve(uv, r)
        ok = sol.valid & (sol.dof == 1)
        rb = range_residuals(_range_columns(geo, sol, r), ok, cal)
        assert rb.used.all() and rb.sel.sum() > 0.99 * n
        h = rb.leverage
        assert np.all((h > 0) & (h < 1))
        # one degree of freedom: the squared standardised residual is the fit's chi2
        np.testing.assert_allclose(rb.z**2, sol.chi2[rb.sel], rtol=1e-5, atol=1e-9)
        zrms = float(np.sqrt(np.mean(rb.z**2)))
        expect = float(np.sqrt(np.mean((1 - h) + k * k * h)))
        assert zrms == pytest.approx(expect, rel=0.06), (lens_mm, k, zrms, expect)
        if k == 1.0:
            assert 0.94 < zrms < 1.06
        else:
            assert zrms < 0.75
    # a range left out of the fit (as an outlier is): the innovation against the image's pose
    uv, r = simulate(geo, n, rng)
    sol = solve(uv, np.full(n, np.nan))
    c = _range_columns(geo, sol, r)
    c["status"] = sol.status | np.uint8(PoseStatus.RANGE_OUTLIER)
    rb = range_residuals(c, sol.valid, cal)
    assert not rb.used.any() and rb.sel.sum() > 0.99 * n
    assert float(np.sqrt(np.mean(rb.z**2))) == pytest.approx(1.0, abs=0.06)


def test_range_residual_squared_is_the_chi2_on_the_small_flight(small_flight, report_copy):
    """Through the DAG: the report's standardised range residual of every frame with the range
    in its fit squares to the frame's chi2, so the summary's RMS is sqrt(mean chi2)."""
    import h5py as _h5

    from pipeline.io.config import load_calibration
    from pipeline.report.frames import frame_ok
    from pipeline.report.ranges import range_residuals

    sim, _ = small_flight
    cal = load_calibration(sim / "raw" / "calibration.yaml")
    s = _summary(report_copy)
    for side in ("ant1", "ant2"):
        with _h5.File(report_copy / "work" / side / "frames.h5") as f:
            c = {k: f[k][()] for k in f if isinstance(f[k], _h5.Dataset)}
        ok = frame_ok(c, c["t_gps_s"].size)
        rb = range_residuals(c, ok, cal[side])
        dof1 = (c["dof"] == 1)[rb.sel]
        assert dof1.sum() > 100 and np.array_equal(dof1, rb.used)
        np.testing.assert_allclose(rb.z[rb.used] ** 2, c["chi2"][rb.sel][rb.used], rtol=1e-5, atol=1e-9)
        rms = s["sides"][side]["range_residual_standardised_rms"]
        assert rms == pytest.approx(np.sqrt(np.mean(c["chi2"][rb.sel][rb.used])), rel=1e-6)


def test_snakemake_report_has_one_caption_per_figure(small_flight, tmp_path):
    """`snakemake --report` of a processed flight: every figure of the rule write_report with its
    own caption (its title and text in index.html), rendered without a docutils complaint."""
    import json
    import re
    import subprocess

    from pipeline.cli import REPO, snakemake_cmd
    from pipeline.report import FIGURE_TEXT

    sim, _ = small_flight
    out = tmp_path / "smk_report.html"
    proc = subprocess.run(
        snakemake_cmd(sim / "flight.yaml", 1, ["--report", str(out)]), cwd=REPO, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    page = out.read_text(encoding="utf-8")
    found = {
        m.group(1): json.loads(f'"{m.group(2)}"')
        for m in re.finditer(
            r'"filename": "(\w+\.png)", "labels": [^,]*, "size": "[^"]*", "caption": "((?:[^"\\]|\\.)*)"', page
        )
    }
    assert set(FIGURES) <= found.keys(), sorted(found)
    for name in FIGURES:
        title, text = FIGURE_TEXT[name]
        cap = found[name]
        assert f"<strong>{title}</strong>" in cap and text[:60] in cap, (name, cap)
        assert "System Message" not in cap, cap
    assert len({found[n] for n in FIGURES}) == len(FIGURES)
