"""Tests for the command line (pipeline.cli), pipeline.inspect_bags and pipeline.validate."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys

import numpy as np
import pytest
import yaml

from pipeline.cli import EXIT_FAILED, EXIT_INPUT, EXIT_OK, EXIT_USAGE, REPO, main
from pipeline.inspect_bags import format_inspection, inspect
from pipeline.sim.bagwriter import BagWriter
from pipeline.io.h5 import read_h5
from pipeline.validate import errors_in, validate
from conftest import with_processing

T0 = 1_717_236_000 * 10**9  # 2024-06-01T10:00:00Z


# ----------------------------------------------------------------------------- inspect


def test_inspect_simulated_flight(small_flight):
    sim, _ = small_flight
    info = inspect([sim / "raw" / "flight"])
    assert set(info["topics"]) == {"/cam1/image_raw", "/cam2/image_raw", "/lrf1/range", "/lrf2/range"}
    assert info["gps_week"] == 2316 and info["leap_seconds"] == 18
    truth = read_h5(sim / "truth.h5")
    for topic, d in info["topics"].items():
        assert d["count"] == 160 and d["duplicates"] == 0 and d["out_of_order"] == 0, topic
        assert d["rate_hz"] == pytest.approx(100.0, rel=2e-3), topic
        assert d["median_rate_hz"] == pytest.approx(100.0, rel=2e-3), topic
        assert d["gaps"]["count"] == 0
        assert d["time_source"] == "header.stamp"
        assert d["start_utc"].startswith("2024-06-01T")
    # image stamps are t_meas - time_offset: GPS seconds of week match the truth within the offset
    d = info["topics"]["/cam1/image_raw"]
    assert d["start_gps_s"] == pytest.approx(truth["/frames/ant1/t_gps_s"][0], abs=2e-3)
    text = format_inspection(info)
    assert "/lrf2/range  [sensor_msgs/msg/Range]" in text and "100.0" in text


@pytest.mark.parametrize("kind", ["ros1", "ros2-sqlite3"])
def test_inspect_disorder_duplicates_gaps(tmp_path, kind):
    # 20 Hz stamps 0..19 without 12, 13, 14 (one gap of 4 spacings, 200 ms), stored out of
    # stamp order (5 before 4, 9 before 8) with stamps 2 and 7 repeated.
    dt = 50_000_000
    order = [0, 1, 2, 2, 3, 5, 4, 6, 7, 9, 8, 7, 10, 11, 15, 16, 17, 18, 19]
    p = tmp_path / ("rec.bag" if kind == "ros1" else "rec")
    with BagWriter(p, kind) as w:
        for j, k in enumerate(order):  # received (stored) in list order
            w.add_range("/lrf1/range", T0 + k * dt, 8.0, 0.5, 40.0, receive_ns=T0 + j * dt + 1000)
        w.add_image("/cam1/image_raw", T0, np.zeros((4, 6), np.uint8))
    info = inspect(w.paths)
    d = info["topics"]["/lrf1/range"]
    assert d["count"] == 19 and d["unique"] == 17 and d["duplicates"] == 2
    assert d["out_of_order"] == 3  # 4 after 5, 8 after 9, the second 7 after 8
    assert d["gaps"]["count"] == 1 and d["gaps"]["largest_s"] == pytest.approx(0.2)
    assert d["rate_hz"] == pytest.approx(16 / 0.95)
    assert d["median_rate_hz"] == pytest.approx(20.0)
    assert d["start_utc"] == "2024-06-01T10:00:00.000000000Z"
    assert d["start_gps_s"] == pytest.approx(554418.0)
    assert info["topics"]["/cam1/image_raw"]["count"] == 1
    assert "rate_hz" not in info["topics"]["/cam1/image_raw"]
    assert "n/a (one stamp)" in format_inspection(info)


# ----------------------------------------------------------------------------- validate


def _copy_flight(sim, tmp_path):
    dst = tmp_path / "sim"
    shutil.copytree(sim, dst, ignore=shutil.ignore_patterns("truth.h5"))
    return dst / "flight.yaml"


def test_validate_clean_flight(small_flight):
    sim, _ = small_flight
    msgs = validate(sim / "flight.yaml")
    assert errors_in(msgs) == [], msgs
    assert all(m.startswith("warning: ") for m in msgs)


def test_validate_lists_every_problem(small_flight, tmp_path, capsys):
    sim, _ = small_flight
    flight = _copy_flight(sim, tmp_path)
    d = yaml.safe_load(flight.read_text())
    d["topics"]["ant2"]["range"] = "/lrf9/range"  # missing topic
    d["topics"]["ant1"]["range"] = "/cam1/image_raw"  # wrong message type
    flight.write_text(yaml.safe_dump(d, sort_keys=False))
    cal_path = flight.parent / "raw" / "calibration.yaml"
    cal = yaml.safe_load(cal_path.read_text())
    cal["ant2"]["camera"]["width"] = 640  # image size vs calibration
    cal_path.write_text(yaml.safe_dump(cal, sort_keys=False))
    sbet = flight.parent / "raw" / "sbet.out"
    sbet.write_bytes(sbet.read_bytes()[:-7])  # not a whole number of records
    msgs = validate(flight)
    errs = errors_in(msgs)
    text = "\n".join(errs)
    assert "/lrf9/range" in text and "topic not in the recording" in text
    assert "topics.ant1.range" in text and "wrong message type sensor_msgs/msg/Image" in text
    assert "image size (width, height) = (320, 240)" in text and "640 x 240" in text
    assert "sbet.out" in text
    assert len(errs) >= 4
    assert main(["validate", str(flight)]) == EXIT_INPUT
    out = capsys.readouterr()
    assert out.out.count("error: ") == len(errs)


def test_validate_refuses_an_sbet_off_any_nominal_grid(small_flight, tmp_path, capsys):
    """The trajectories need the SBET records on a uniform grid of a nominal interval (product
    version 1.1): records every 4.99 ms are an input error, exit 2, before any job."""
    from mutate import read_sbet_records, write_sbet_records

    sim, _ = small_flight
    flight = _copy_flight(sim, tmp_path)
    sbet = flight.parent / "raw" / "sbet.out"
    rec = read_sbet_records(sbet)
    rec[:, 0] = rec[0, 0] + (rec[:, 0] - rec[0, 0]) * 0.998
    write_sbet_records(rec, sbet)
    errs = errors_in(validate(flight))
    assert any(str(sbet) in e and "time = 0.00499" in e and "not a nominal one" in e for e in errs), errs
    assert main(["validate", str(flight)]) == EXIT_INPUT
    capsys.readouterr()


def test_validate_broken_config_still_checks_inputs(small_flight, tmp_path):
    sim, _ = small_flight
    flight = _copy_flight(sim, tmp_path)
    d = yaml.safe_load(flight.read_text())
    d["gps_week"] = "twenty"  # schema error in the config
    d["unknown_key"] = 1
    flight.write_text(yaml.safe_dump(d, sort_keys=False))
    (flight.parent / "raw" / "pulses.csv").write_text("time\n1.0\n0.5\n")
    errs = errors_in(validate(flight))
    assert any("gps_week" in e for e in errs)
    assert any("unknown_key" in e for e in errs)
    assert any("pulses.csv" in e for e in errs)


# ----------------------------------------------------------------------------- CLI


def test_run_writes_report_and_summary(small_flight, tmp_path, capsys):
    # On a copy of the processed flight: Snakemake finds the products up to date (a rerun of
    # the DAG is tested in test_e2e), then `run` writes the report and prints the summary.
    sim, done = small_flight
    out = tmp_path / "out"
    shutil.copytree(done, out, ignore=shutil.ignore_patterns("report"))
    flight = with_processing(sim / "flight.yaml", sim / f"flight_cli_{tmp_path.name}.yaml", out)
    try:
        assert main(["run", str(flight), "--cores", "2"]) == EXIT_OK
    finally:
        flight.unlink()
    stdout = capsys.readouterr().out
    assert "pulses valid" in stdout and "median sigma" in stdout
    assert f"report: {out / 'report' / 'index.html'}" in stdout
    assert (out / "report" / "index.html").exists()
    assert (out / "report" / "baseline.png").stat().st_size > 0


def test_report_and_inspect_commands(small_flight, tmp_path, capsys):
    sim, out = small_flight
    dst = tmp_path / "out"
    shutil.copytree(out, dst, ignore=shutil.ignore_patterns("report", "chunk_*.h5"))
    assert main(["report", str(dst), "--truth", str(sim / "truth.h5")]) == EXIT_OK
    assert (dst / "report" / "truth_errors.png").exists()
    assert "report: " in capsys.readouterr().out
    assert main(["inspect", str(sim / "raw" / "flight"), "--json"]) == EXIT_OK
    info = json.loads(capsys.readouterr().out)
    assert info["topics"]["/cam2/image_raw"]["count"] == 160
    assert main(["inspect", str(sim / "raw" / "flight")]) == EXIT_OK
    assert "/cam1/image_raw" in capsys.readouterr().out


def test_exit_codes(tmp_path, capsys):
    assert main(["report", str(tmp_path)]) == EXIT_INPUT  # no baseline.h5
    assert main(["inspect", str(tmp_path / "missing")]) == EXIT_INPUT
    (tmp_path / "bad.yaml").write_text("flight_id: [\n")
    assert main(["validate", str(tmp_path / "bad.yaml")]) == EXIT_INPUT
    assert main(["run", str(tmp_path / "bad.yaml")]) == EXIT_INPUT
    for argv in ([], ["bogus"], ["inspect"], ["report"], ["run", "a", "--cores"], ["validate", "a", "b"]):
        with pytest.raises(SystemExit) as e:
            main(argv)
        assert e.value.code == EXIT_USAGE, argv
    for cmd in ("run", "inspect", "validate", "report", "simulate", "demo"):
        with pytest.raises(SystemExit) as e:
            main([cmd, "--help"])
        assert e.value.code == EXIT_OK
        assert "usage: insar-baseline" in capsys.readouterr().out
    assert EXIT_FAILED == 1


def test_python_m_pipeline():
    proc = subprocess.run([sys.executable, "-m", "pipeline", "--help"], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == 0 and "validate" in proc.stdout and "Exit codes" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "pipeline", "nope"], cwd=REPO, capture_output=True, text=True)
    assert proc.returncode == EXIT_USAGE
