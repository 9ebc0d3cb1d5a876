"""Hostile and mistaken configs (issue 13, the config / CLI / security cases; docs/faults.md).

Each case is made in a copy of the small flight's config (``tests/mutate.py``) and checked at
the level it fails: ``insar-baseline validate`` and ``run`` (in process, through
``pipeline.cli.main``: exit 2, the file, the key and the value, no traceback) and the
Snakemake parse (``snakemake --dry-run``, or a run where the check is at the start of the run),
so that both paths are held to the same checks. Only the two-checkout case runs the DAG.
"""

from __future__ import annotations

import os
import subprocess
import time
from pathlib import Path

import pytest
import yaml

from conftest import REPO, SMALL
from mutate import Flight
from pipeline.cli import EXIT_INPUT, EXIT_OK, EXIT_USAGE, main, snakemake_cmd
from pipeline.errors import InputError
from pipeline.io import config as cfg
from pipeline.workflow import plan

PRODUCTS = ("baseline.h5", "trajectories.h5")


@pytest.fixture(scope="module")
def fl(small_flight):
    sim, out = small_flight
    f = Flight(sim)
    f.out = out
    return f


def snakemake(flight_yaml, *extra, cwd=REPO, timeout=300):
    """Snakemake on a flight (by default a dry run: the parse-time checks only)."""
    return subprocess.run(
        snakemake_cmd(flight_yaml, 1, list(extra or ["--dry-run"])),
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def assert_parse_error(proc, out, *words):
    """Snakemake refused the flight while parsing: no job, no product, the words named."""
    text = proc.stdout + proc.stderr
    assert proc.returncode != 0, text[-3000:]
    assert "invalid flight:" in text, text[-3000:]
    for w in words:
        assert str(w) in text, f"{w!r} not in:\n{text[-4000:]}"
    assert "Traceback" not in text
    for p in PRODUCTS:
        assert not (Path(out) / p).exists()
    assert not (Path(out) / "logs").exists()


def cli(capsys, *argv):
    """``insar-baseline ARGV`` in process: (exit code, stdout + stderr)."""
    try:
        rc = main([str(a) for a in argv])
    except SystemExit as e:  # argparse
        rc = e.code
    got = capsys.readouterr()
    return rc, got.out + got.err


def assert_cli_error(capsys, flight_yaml, *words, commands=("validate", "run")):
    """``validate`` and ``run`` exit 2 naming the words; ``run`` starts no Snakemake."""
    for cmd in commands:
        rc, text = cli(capsys, cmd, flight_yaml)
        assert rc == EXIT_INPUT, (cmd, text[-3000:])
        for w in words:
            assert str(w) in text, f"{cmd}: {w!r} not in:\n{text[-3000:]}"
        assert "Traceback" not in text


# ----------------------------------------------------------------------------- 3: leap seconds


def test_leap_seconds_off_by_one_is_error_in_run_and_validate(fl, tmp_path, capsys):
    out = tmp_path / "out"
    flight = fl.variant(tmp_path, out, config=lambda d: d.__setitem__("leap_seconds", 17))
    assert_cli_error(capsys, flight, str(flight), "leap_seconds = 17", "18 s by the table", "leap_seconds_override")
    assert_parse_error(snakemake(flight), out, "leap_seconds = 17", "18 s by the table")
    # the documented override: accepted, validate still warns
    flight = fl.variant(
        tmp_path, out, config=lambda d: d.__setitem__("leap_seconds", 17), processing={"leap_seconds_override": True}
    )
    rc, text = cli(capsys, "validate", flight)
    assert rc == EXIT_OK, text
    assert "warning: leap_seconds = 17" in text
    assert snakemake(flight).returncode == 0


def test_leap_seconds_checked_within_the_tables_range_only(tmp_path):
    import datetime as dt

    from pipeline.timebase import LEAP_SECONDS_KNOWN_UNTIL

    def probs(week, leap, **proc):
        d = {"gps_week": week, "leap_seconds": leap, "processing": proc}
        return cfg._leap_problems(d)

    assert probs(2316, 18) == [] and probs(2316, 17) and probs(2316, 19)
    assert probs(2316, 17, leap_seconds_override=True) == []
    # the weeks around the 2017-01-01 step (1929: 2016-12-25 .. 12-31, 1930 from 2017-01-01):
    # either value; the recording's start decides (plan.check_leap_at)
    for week in (1929, 1930):
        assert probs(week, 17) == [] and probs(week, 18) == [] and probs(week, 16)
    assert probs(1928, 18) and probs(1931, 17)
    # past the table's known range a newer leap second may exist: the config's value is taken
    week = (LEAP_SECONDS_KNOWN_UNTIL - dt.date(1980, 1, 6)).days // 7
    assert probs(week, 19) == [] and probs(week - 2, 19)


# ----------------------------------------------------------------------------- 4: config via symlink


def test_config_through_a_symlink_is_checked_and_run_with_the_targets_inputs(fl, tmp_path, capsys):
    # a folder beside the link with inputs of the same relative names, all broken
    (tmp_path / "raw").mkdir()
    (tmp_path / "raw" / "calibration.yaml").write_text("ant1: [\n")
    (tmp_path / "raw" / "pulses.csv").write_text("bogus\n")
    link = tmp_path / "flight.yaml"
    link.symlink_to(fl.sim / "flight.yaml")
    assert cfg.config_dir(link) == fl.sim.resolve()
    assert cfg.check_flight(link, repo_root=REPO) == []
    f = cfg.load_flight(link, repo_root=REPO)
    assert f.calibration == (fl.sim / "raw" / "calibration.yaml").resolve()
    assert f.config_path == link  # messages name the file as given
    rc, text = cli(capsys, "validate", link)
    assert rc == EXIT_OK, text
    # Snakemake is given the resolved path: the same inputs
    p = plan.plan_from_file(link.resolve(), repo_root=REPO)
    assert p.flight.calibration == f.calibration and p.flight.pulses == f.pulses


# ----------------------------------------------------------------------------- 5: flight_id


@pytest.mark.parametrize("value", ["short\n", "..", "a/b"])
def test_flight_id_must_match_as_a_whole(fl, tmp_path, capsys, value):
    out = tmp_path / "out"
    flight = fl.variant(tmp_path, out, config=lambda d: d.__setitem__("flight_id", value))
    assert_cli_error(capsys, flight, str(flight), f"flight_id = {value!r}")
    assert_parse_error(snakemake(flight), out, "flight_id")


# ----------------------------------------------------------------------------- 7: simulate


def test_simulate_refuses_to_overwrite_a_real_flight(tmp_path, capsys):
    real = tmp_path / "flight42"
    (real / "raw").mkdir(parents=True)
    (real / "flight.yaml").write_text("flight_id: real\n")
    (real / "raw" / "sbet.out").write_bytes(b"\x01" * 136)
    before = {p: p.read_bytes() for p in real.rglob("*") if p.is_file()}
    rc, text = cli(capsys, "simulate", SMALL, real)
    assert rc == EXIT_INPUT, text
    assert "OUTDIR" in text and str(real) in text and "holds no simulation" in text
    assert "Traceback" not in text
    assert {p: p.read_bytes() for p in real.rglob("*") if p.is_file()} == before
    # a new or empty folder, or an earlier simulation (its marker or truth.h5), is fine
    from pipeline.sim.flight import SIM_MARKER, check_sim_outdir

    check_sim_outdir(tmp_path / "new")
    (tmp_path / "empty").mkdir()
    check_sim_outdir(tmp_path / "empty")
    (real / SIM_MARKER).write_text("")
    check_sim_outdir(real)


# ----------------------------------------------------------------------------- 8: links in output_dir


@pytest.mark.parametrize("where", ["benchmarks/check_inputs.tsv", "logs/check_inputs.log", "baseline.h5", "work"])
def test_symlink_in_output_dir_is_refused_before_any_job(fl, tmp_path, capsys, where):
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "precious.txt").write_text("keep me")
    out = tmp_path / "out"
    link = out / where
    link.parent.mkdir(parents=True, exist_ok=True)
    link.symlink_to(victim if where == "work" else victim / "precious.txt")
    flight = fl.variant(tmp_path / "cfg", out)
    # a real run, not a dry run: Snakemake writes the benchmark of the first job itself
    proc = snakemake(flight, str(out / "baseline.h5"), str(out / "trajectories.h5"))
    text = proc.stdout + proc.stderr
    assert proc.returncode != 0 and "invalid flight:" in text, text[-3000:]
    assert f"{link} is a symbolic link" in text and "output_dir" in text
    assert (victim / "precious.txt").read_text() == "keep me"
    assert sorted(p.name for p in victim.iterdir()) == ["precious.txt"]
    rc, text = cli(capsys, "validate", flight)
    assert rc == EXIT_INPUT and f"{link} is a symbolic link" in text
    rc, text = cli(capsys, "run", flight)
    assert rc == EXIT_INPUT and f"{link} is a symbolic link" in text


def test_files_written_by_the_stages_refuse_a_symlink(tmp_path):
    from pipeline.io.files import open_write, write_text

    (tmp_path / "target").write_text("keep me")
    (tmp_path / "link").symlink_to(tmp_path / "target")
    with pytest.raises(OSError, match="refusing to write .*link: it is a symbolic link"):
        write_text(tmp_path / "link", "overwritten")
    with pytest.raises(OSError, match="symbolic link"):
        open_write(tmp_path / "link", "wb")
    assert (tmp_path / "target").read_text() == "keep me"
    write_text(tmp_path / "new.txt", "ok")
    assert (tmp_path / "new.txt").read_text() == "ok"


# ----------------------------------------------------------------------------- 9: demo flight_id


def test_demo_scenario_flight_id_cannot_leave_outputs(tmp_path, capsys):
    name = f"insar-issue13-{os.getpid()}"
    escaped = (REPO / "outputs" / ".." / ".." / name).resolve()
    sc = yaml.safe_load(SMALL.read_text())
    sc["scenario"]["flight_id"] = f"../../{name}"
    (tmp_path / "evil.yaml").write_text(yaml.safe_dump(sc))
    rc, text = cli(capsys, "demo", "--scenario", tmp_path / "evil.yaml")
    assert rc == EXIT_INPUT, text
    assert "evil.yaml" in text and f"flight_id = '../../{name}'" in text and "Traceback" not in text
    assert not escaped.exists()
    rc, text = cli(capsys, "simulate", tmp_path / "evil.yaml", tmp_path / "sim")
    assert rc == EXIT_INPUT and "flight_id" in text and not (tmp_path / "sim").exists()


# ----------------------------------------------------------------------------- 10, 11: bounds


@pytest.mark.parametrize(
    "key, value", [("chunk_seconds", 1e-10), ("track_reset_s", 1e-6), ("chunk_seconds", 1e300), ("max_gap_s", 1e6)]
)
def test_processing_knobs_are_bounded(fl, tmp_path, capsys, key, value):
    out = tmp_path / "out"
    flight = fl.variant(tmp_path, out, processing={key: value})
    t0 = time.monotonic()
    assert_cli_error(capsys, flight, str(flight), f"processing.{key} = {value!r}")
    assert_parse_error(snakemake(flight), out, f"processing.{key}")
    assert time.monotonic() - t0 < 60


def test_number_of_chunks_is_bounded(fl, tmp_path, monkeypatch):
    flight = fl.variant(tmp_path, tmp_path / "out", processing={"chunk_seconds": 0.1, "track_reset_s": 0.1})
    assert len(plan.plan_from_file(flight).chunks) >= 16
    monkeypatch.setattr(plan, "MAX_CHUNKS", 10)
    with pytest.raises(
        InputError,
        match=r"processing.chunk_seconds = 0.1: cuts the .* into \d+ chunks "
        r"per side, more than 10",
    ):
        plan.plan_from_file(flight)


@pytest.mark.parametrize("leap", [None, 18])
def test_gps_week_out_of_range_is_error(fl, tmp_path, capsys, leap):
    def edit(d):
        d["gps_week"] = 600000
        d.pop("leap_seconds", None)
        if leap is not None:
            d["leap_seconds"] = leap

    out = tmp_path / "out"
    flight = fl.variant(tmp_path, out, config=edit)
    assert_cli_error(capsys, flight, str(flight), "gps_week = 600000", "maximum of 9999")
    assert_parse_error(snakemake(flight), out, "gps_week = 600000")
    rc, text = cli(capsys, "inspect", fl.sim / "raw" / "flight", "--gps-week", "600000")
    assert rc == EXIT_USAGE and "--gps-week" in text


def test_huge_integers_are_errors_not_overflows(fl, tmp_path, capsys):
    flight = fl.variant(tmp_path, tmp_path / "out", config=lambda d: d["radar"].__setitem__("slant_range", 10**400))
    assert_cli_error(capsys, flight, "radar.slant_range", commands=("validate",))


# ----------------------------------------------------------------------------- 13: output_dir in a bag


def test_output_dir_inside_a_bag_folder_or_over_an_input_is_error(fl, tmp_path, capsys):
    bag = (fl.sim / fl.config["bags"][0]).resolve()
    out = bag / "out"
    flight = fl.variant(tmp_path, out)
    assert_cli_error(capsys, flight, str(flight), "output_dir", "is inside the input folder", str(bag))
    assert_parse_error(snakemake(flight), out, "is inside the input folder")
    assert not out.exists()
    # an input where the run writes (its work/ folder)
    out2 = tmp_path / "out2"
    (out2 / "work").mkdir(parents=True)
    (out2 / "work" / "pulses.csv").write_bytes(Path(fl.abs("pulses")).read_bytes())
    flight = fl.variant(tmp_path, out2, pulses=out2 / "work" / "pulses.csv")
    assert_cli_error(capsys, flight, "output_dir", f"the run writes {out2 / 'work'}", "pulses")


# ----------------------------------------------------------------------------- 14: one run per output_dir


def test_two_checkouts_one_output_dir_the_second_is_refused(fl, tmp_path, capsys):
    """A second checkout = Snakemake with another working directory (its own .snakemake/)."""
    out = tmp_path / "out"
    flight = fl.variant(tmp_path / "cfg", out)
    first = subprocess.Popen(
        snakemake_cmd(flight, 1, [str(out / p) for p in PRODUCTS]),
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while plan.output_dir_busy(out) is None and first.poll() is None:
            assert time.monotonic() < deadline, "the first run never took the lock"
            time.sleep(0.05)
        other = tmp_path / "other-checkout"
        other.mkdir()
        cmd = snakemake_cmd(flight, 1, [str(out / p) for p in PRODUCTS])
        cmd[cmd.index("--directory") + 1] = str(other)
        second = subprocess.run(cmd, cwd=other, capture_output=True, text=True, timeout=300)
        text = second.stdout + second.stderr
        assert second.returncode != 0, text[-3000:]
        assert "another run is using this output_dir" in text and f"pid {first.pid}" in text, text[-3000:]
        assert "Traceback" not in text
        rc, text = cli(capsys, "run", flight)
        assert rc == EXIT_INPUT and "another run is using this output_dir" in text
        rc, text = cli(capsys, "validate", flight)
        assert rc == EXIT_OK and "warning:" in text and "another run is using this output_dir" in text
        log = first.communicate(timeout=600)[0]
    finally:
        first.kill()
    assert first.returncode == 0, log[-4000:]  # the first run lost nothing
    for p in PRODUCTS:
        assert (out / p).is_file()
    assert plan.output_dir_busy(out) is None  # released at exit


# ----------------------------------------------------------------------------- 15: alias bomb


def _bomb(kind, levels=9):
    if kind == "list":
        lines = ["a0: &a0 [x, x, x, x, x, x, x, x, x]"]
        lines += [f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 9) + "]" for i in range(1, levels)]
    else:
        lines = ["a0: &a0 {" + ", ".join(f"k{j}: x" for j in range(9)) + "}"]
        lines += [f"a{i}: &a{i} {{" + ", ".join(f"k{j}: *a{i - 1}" for j in range(9)) + "}" for i in range(1, levels)]
    return "\n".join(lines) + "\n"


def test_yaml_alias_bomb_is_refused_before_the_tree_is_walked(fl, tmp_path, capsys):
    out = tmp_path / "out"
    flight = fl.variant(tmp_path, out)
    flight.write_text(flight.read_text() + _bomb("list"))
    t0 = time.monotonic()
    assert_cli_error(capsys, flight, str(flight), "expands to more than 10000 nodes")
    assert_parse_error(snakemake(flight), out, "expands to more than 10000 nodes")
    assert time.monotonic() - t0 < 60
    # in the calibration, and a mapping bomb (Snakemake's own config merge walks mappings,
    # so that one is refused by validate and run before Snakemake reads it)
    cal = tmp_path / "cal"
    cal.mkdir()
    (cal / "calibration.yaml").write_text(Path(fl.abs("calibration")).read_text() + _bomb("map"))
    flight = fl.variant(cal, out, calibration=cal / "calibration.yaml")
    assert_cli_error(capsys, flight, "calibration.yaml", "alias bomb")
    # a recursive alias, and anchors of normal size, as people use them
    (tmp_path / "rec.yaml").write_text("a: &a [1, *a]\n")
    with pytest.raises(InputError, match="recursive YAML alias"):
        cfg.read_yaml(tmp_path / "rec.yaml")
    (tmp_path / "ok.yaml").write_text("cam: &cam {fx: 1.0, fy: 1.0}\nant1: *cam\nant2: {<<: *cam, cx: 2.0}\n")
    assert cfg.read_yaml(tmp_path / "ok.yaml")["ant2"] == {"fx": 1.0, "fy": 1.0, "cx": 2.0}


# ----------------------------------------------------------------------------- 16: messages, --cores


@pytest.mark.parametrize(
    "key, value, field",
    [
        ("cx", 1e5, "ant1.camera.cx = 100000.0: principal point outside the image"),
        ("k1", -50.0, "ant1.camera.distortion = [-50.0"),
    ],
)
def test_calibration_intrinsics_named_not_the_laser(fl, tmp_path, capsys, key, value, field):
    cal = fl.calibration()
    if key == "k1":
        cal["ant1"]["camera"]["distortion"][0] = value
    else:
        cal["ant1"]["camera"][key] = value
    out = tmp_path / "out"
    flight = fl.variant(tmp_path, out, calibration=cal)
    assert_cli_error(capsys, flight, "calibration.yaml", field)
    text = cli(capsys, "validate", flight)[1]
    assert "lrf.direction" not in text
    assert_parse_error(snakemake(flight), out, field)


def test_cores_must_be_a_positive_integer_or_all(fl, capsys):
    for argv in (
        ["run", fl.sim / "flight.yaml", "--cores", "abc"],
        ["run", fl.sim / "flight.yaml", "--cores", "0"],
        ["demo", "--cores", "abc"],
        ["run", fl.sim / "flight.yaml", "--profile", "no/such/profile"],
    ):
        rc, text = cli(capsys, *argv)
        assert rc == EXIT_USAGE, (argv, text)
        assert "usage: insar-baseline" in text


# ----------------------------------------------------------------------------- one parse for all


def test_snakemake_reads_the_flight_file_with_the_projects_loader(fl, tmp_path):
    out = tmp_path / "out"
    flight = fl.variant(tmp_path, out)
    text = flight.read_text()
    # YAML 1.2 floats without a dot: a float for the project's loader (validate and run), a
    # string for Snakemake's; the DAG used to fail on it
    (tmp_path / "f12.yaml").write_text(text + "processing:\n  max_gap_s: 5e-2\n")
    proc = snakemake(tmp_path / "f12.yaml")
    assert proc.returncode == 0, proc.stderr[-3000:]
    # a duplicate key: Snakemake lets the last win; refused
    (tmp_path / "dup.yaml").write_text(text + "flight_id: other\n")
    assert_parse_error(snakemake(tmp_path / "dup.yaml"), out, "duplicate key")
    # --config overrides would be ignored by the re-read: refused
    proc = snakemake(flight, "--dry-run", "--config", "output_dir=/tmp/elsewhere")
    assert_parse_error(proc, out, "snakemake config = ['output_dir']", "differs from the flight config file")


@pytest.mark.parametrize(
    "path, value, words",
    [
        (("camera", "centroid_sigma"), 1e-300, "is less than the minimum of 1e-06"),
        (("lrf", "sigma"), 1e-300, "is less than the minimum of 1e-09"),
        (("camera", "time_offset"), 1e9, "is greater than the maximum of 10"),
        (("camera", "fx"), 1e300, "is greater than the maximum of 1000000.0"),
        (("camera", "distortion"), [0.0, 0.0, 0.5, 0.0, 0.0], "tangential distortion"),
    ],
)
def test_calibration_numbers_are_bounded(fl, tmp_path, capsys, path, value, words):
    cal = fl.calibration()
    cal["ant2"][path[0]][path[1]] = value
    flight = fl.variant(tmp_path, tmp_path / "out", calibration=cal)
    assert_cli_error(capsys, flight, "calibration.yaml", f"ant2.{'.'.join(path)}", words, commands=("validate",))


def test_report_refuses_a_linked_report_folder(fl, tmp_path, capsys):
    import shutil

    out = tmp_path / "out"
    shutil.copytree(fl.out, out, ignore=shutil.ignore_patterns("report", "chunk_*.h5"))
    (tmp_path / "elsewhere").mkdir()
    (out / "report").symlink_to(tmp_path / "elsewhere")
    rc, text = cli(capsys, "report", out)
    assert rc == EXIT_INPUT and "the report folder is a symbolic link" in text
    assert list((tmp_path / "elsewhere").iterdir()) == []
