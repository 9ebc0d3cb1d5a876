"""Tests for pipeline.report: figures, index.html, summary numbers, robustness without data."""

from __future__ import annotations

import shutil
import time

import h5py
import numpy as np
import pytest

from pipeline.errors import InputError
from pipeline.io.h5 import read_h5
from pipeline.report import FIGURES, TRUTH_FIGURES, summary, write_report

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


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
    t0 = time.perf_counter()
    index = write_report(report_copy, truth_path=sim / "truth.h5")
    assert time.perf_counter() - t0 < 10.0
    assert index == report_copy / "report" / "index.html"
    html = _check_figures(index, FIGURES + TRUTH_FIGURES)
    assert "Accuracy against the truth" in html
    for bit in ("ANT1_NO_MEASUREMENT", "OUTSIDE_MEASURED_SPAN", "ANT2_FRAMES_DROPPED"):
        assert bit in html
    assert (index.parent / "summary.json").exists()


def test_report_without_truth_and_deterministic(report_copy):
    index = write_report(report_copy)
    html = _check_figures(index, FIGURES)
    for name in TRUTH_FIGURES:
        assert name not in html
    again = write_report(report_copy).read_text(encoding="utf-8")
    assert again == html


def test_summary_matches_product(small_flight, report_copy):
    sim, _ = small_flight
    s = summary(report_copy, truth_path=sim / "truth.h5")
    p = read_h5(report_copy / "baseline.h5")
    v = p["/quality/valid"]
    assert s["pulses"] == v.size and s["valid"] == int(v.sum())
    assert s["length_sigma_median_mm"] == pytest.approx(1e3 * np.median(p["/baseline/length_sigma"][v]))
    assert s["flag_counts"]["ANT1_NO_MEASUREMENT"] == int(np.sum(p["/quality/flags"] & 1))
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
    index = write_report(out)
    _check_figures(index, FIGURES)
    s = summary(out)
    assert s["valid"] == 0 and s["sides"]["ant2"]["with_pose"] == 0
    assert s["sides"]["ant2"]["status_counts"]["TOO_FEW_LEDS"] == s["sides"]["ant2"]["frames"]
    # no per-frame tables at all
    shutil.rmtree(out / "work")
    _check_figures(write_report(out), FIGURES)
    assert summary(out)["sides"]["ant1"]["available"] is False


def test_report_bad_inputs(report_copy, tmp_path):
    with pytest.raises(InputError, match="product not found"):
        write_report(tmp_path)
    with pytest.raises(InputError, match="truth file not found"):
        write_report(report_copy, truth_path=tmp_path / "missing.h5")
    with h5py.File(tmp_path / "truth.h5", "w") as f:
        f["pulse/time"] = np.arange(3.0)
    with pytest.raises(InputError, match="cannot compare"):
        write_report(report_copy, truth_path=tmp_path / "truth.h5")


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
    index = write_report(tmp_path / "out", truth_path=tmp_path / "sim" / "truth.h5")
    _check_figures(index, FIGURES + TRUTH_FIGURES)
