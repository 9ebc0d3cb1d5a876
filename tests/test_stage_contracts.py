"""The stage contracts (issue 10): one run context, params that say what a rule uses, a code
hash per step that covers exactly what the step imports, and what a change reruns."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from pipeline.cli import REPO, snakemake_cmd
from pipeline.io.config import check_flight
from pipeline.sim.flight import load_scenario, simulate
from pipeline.validate import errors_in, validate
from pipeline.workflow import context

STEPS = sorted(p.stem for p in (REPO / "pipeline" / "workflow" / "steps").glob("*.py") if p.stem != "__init__")


def _imported_after(steps) -> dict:
    """``{step: pipeline modules in sys.modules after importing the runner and the step}``, each
    in a fresh interpreter (started together)."""
    procs = {}
    for step in steps:
        code = (
            "import sys, importlib\n"
            f"for m in {[context.RUNNER, f'pipeline.workflow.steps.{step}']!r}: importlib.import_module(m)\n"
            "print('\\n'.join(sorted(m for m in sys.modules if m == 'pipeline' or m.startswith('pipeline.'))))"
        )
        procs[step] = subprocess.Popen([sys.executable, "-c", code], cwd=REPO, stdout=subprocess.PIPE, text=True)
    return {step: set(p.communicate()[0].split()) for step, p in procs.items()}


def test_code_hash_covers_what_each_step_imports():
    # the top-level import closure is exactly what importing the step loads; the hash covers
    # that and the modules imported inside functions (they may run), nothing else
    loaded = _imported_after(STEPS)
    for step in STEPS:
        mods = (context.RUNNER, f"pipeline.workflow.steps.{step}")
        assert set(context.module_closure(*mods, nested=False)) == loaded[step], step
        full = set(context.module_closure(*mods))
        assert loaded[step] <= full
        if step != "write_report":
            assert not {m for m in full if m.startswith("pipeline.report")}, f"{step}: the report is not its code"
        if step in ("hash_inputs", "hash_bag_file", "publish_products", "check_inputs"):
            assert "pipeline.leds" not in full and "pipeline.resection" not in full, step
    # and the hash follows the closure: a step's hash differs from another's
    assert len({context.code_hash(s) for s in STEPS}) == len(STEPS)


#: steps that run in another step's job (a job start less on the critical path): step -> host
INNER_STEPS = {"decode_ranges": "estimate_nominal"}


def test_every_rule_has_a_step_and_script():
    for step in STEPS:
        if step == "publish_products":  # a local run: rule in the main process
            continue
        if step in INNER_STEPS:  # no rule of its own: its host step runs it
            host = (REPO / "pipeline" / "workflow" / "steps" / f"{INNER_STEPS[step]}.py").read_text()
            assert f"from pipeline.workflow.steps import {step}" in host
            assert f"{step}.run(" in host
            assert not (REPO / "workflow" / "scripts" / f"{step}.py").exists()
            continue
        script = (REPO / "workflow" / "scripts" / f"{step}.py").read_text()
        assert f"from pipeline.workflow.steps import {step}" in script


def test_no_yaml_parsing_outside_the_loader():
    # nothing in the package parses YAML but pipeline/io/config.py (the project's loader)
    offenders = []
    for p in (REPO / "pipeline").rglob("*.py"):
        if p.name == "config.py" and p.parent.name == "io":
            continue
        text = p.read_text()
        if re.search(r"yaml\.(safe_load|load|full_load|unsafe_load)\(", text):
            offenders.append(str(p.relative_to(REPO)))
    assert not offenders


# ------------------------------------------------------------------------ one parse

CASES = {
    # YAML 1.2 float without a dot: a number for both
    "float_1e-4": ("processing:\n  max_gap_s: 1e-2\n", True),
    "duplicate_key": ("processing:\n  max_gap_s: 0.05\n  max_gap_s: 0.04\n", False),
    # YAML 1.1 boolean: `yes` is true for PyYAML (both), and true is what the schema wants here
    "yes_boolean": ("processing:\n  leap_seconds_override: yes\n", True),
    "tab_indent": ("processing:\n\tmax_gap_s: 0.05\n", False),
}


@pytest.fixture(scope="module")
def tiny_flight(tmp_path_factory):
    root = tmp_path_factory.mktemp("contracts")
    sc = load_scenario(REPO / "tests" / "data" / "small_scenario.yaml")
    sc["duration_s"] = 0.6
    flight = simulate(sc, root / "sim", output_dir=root / "out")
    return Path(flight)


@pytest.mark.parametrize("case", sorted(CASES))
def test_validate_and_the_dag_accept_the_same_files(tiny_flight, tmp_path, case):
    text, ok = CASES[case]
    base = tiny_flight.read_text()
    base = re.sub(r"(?ms)^processing:.*?(?=^\S|\Z)", "", base)
    p = tiny_flight.with_name(f"case_{case}.yaml")
    p.write_text(
        base.replace("output_dir:", f"{text}output_dir:", 1).replace(
            f"output_dir: {tiny_flight.parent.parent / 'out'}", f"output_dir: {tmp_path / 'out'}"
        )
    )
    v = errors_in(validate(p, repo_root=REPO))
    dry = subprocess.run(snakemake_cmd(p, 1, ["-n", "--quiet", "all"]), cwd=REPO, capture_output=True, text=True)
    assert (not v) == ok, v
    assert (dry.returncode == 0) == ok, dry.stderr[-2000:]
    assert (not check_flight(p, repo_root=REPO)) == ok


# ------------------------------------------------------------------------ what reruns


def _dry_jobs(repo: Path, flight: Path) -> list[str]:
    """``rule[side]`` of every job a dry run of the copy of the repository would run."""
    proc = subprocess.run(snakemake_cmd(flight, 2, ["-n"], repo=repo), cwd=repo, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    jobs, rule = [], None
    for line in proc.stdout.splitlines():
        m = re.match(r"^(?:local)?rule (\w+):", line)
        if m:
            rule = m.group(1)
            jobs.append(rule)
        m = re.match(r"^\s+wildcards: (.*)", line)
        if m and rule:
            side = re.search(r"side=(ant[12])", m.group(1))
            if side:
                jobs[-1] = f"{rule}[{side.group(1)}]"
    return sorted(set(jobs) - {"all"})


@pytest.fixture(scope="module")
def processed_copy(tiny_flight, tmp_path_factory):
    """A copy of the repository's workflow and package (so that a test may edit its code) that
    has processed the tiny flight once."""
    repo = tmp_path_factory.mktemp("repo")
    shutil.copy(REPO / "Snakefile", repo / "Snakefile")
    shutil.copytree(REPO / "workflow", repo / "workflow")
    shutil.copytree(REPO / "pipeline", repo / "pipeline", ignore=shutil.ignore_patterns("__pycache__"))
    flight = tiny_flight.with_name("rerun.yaml")
    d = yaml.safe_load(tiny_flight.read_text())
    d["output_dir"] = str(tiny_flight.parent.parent / "rerun-out")
    flight.write_text(yaml.safe_dump(d, sort_keys=False))
    proc = subprocess.run(
        snakemake_cmd(flight, 2, ["--quiet", "all"], repo=repo), cwd=repo, capture_output=True, text=True
    )
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert _dry_jobs(repo, flight) == []
    run_json = json.loads((Path(d["output_dir"]) / "work" / "run.json").read_text())
    assert run_json["flight"]["flight_id"] == d["flight_id"] and "ant1" in run_json["calibration"]
    return repo, flight


def test_editing_the_report_reruns_only_the_report(processed_copy):
    repo, flight = processed_copy
    f = repo / "pipeline" / "report" / "__init__.py"
    if not f.exists():
        f = repo / "pipeline" / "report.py"
    text = f.read_text()
    try:
        f.write_text(text + "\n# an edited comment\n")
        assert _dry_jobs(repo, flight) == ["write_report"]
    finally:
        f.write_text(text)


def test_max_gap_reruns_only_the_products_and_the_report(processed_copy):
    repo, flight = processed_copy
    text = flight.read_text()
    d = yaml.safe_load(text)
    d.setdefault("processing", {})["max_gap_s"] = 0.04
    try:
        flight.write_text(yaml.safe_dump(d, sort_keys=False))
        # hash_inputs: the flight config's SHA-256 is in the products' provenance
        assert _dry_jobs(repo, flight) == ["hash_inputs", "publish_products", "write_products", "write_report"]
    finally:
        flight.write_text(text)


def test_one_sides_calibration_reruns_that_sides_measurement(processed_copy):
    repo, flight = processed_copy
    cal_path = flight.parent / yaml.safe_load(flight.read_text())["calibration"]
    text = cal_path.read_text()
    cal = yaml.safe_load(text)
    cal["ant2"]["camera"]["time_offset"] = cal["ant2"]["camera"]["time_offset"] + 1e-6
    try:
        cal_path.write_text(yaml.safe_dump(cal, sort_keys=False))
        jobs = _dry_jobs(repo, flight)
    finally:
        cal_path.write_text(text)
    assert jobs == [
        "chain_frames[ant2]",
        "estimate_nominal[ant2]",
        "hash_inputs",
        "measure_frames[ant2]",
        "publish_products",
        "write_products",
        "write_report",
    ]


def test_a_job_parsing_the_snakefile_does_not_open_the_recording(processed_copy):
    # a SLURM job parses the Snakefile again (--mode remote): it takes the run context from
    # work/run.json; with the recording unreadable the main parse fails, the job's parse does not
    repo, flight = processed_copy
    d = yaml.safe_load(flight.read_text())
    out = Path(d["output_dir"])
    db = next((flight.parent / d["bags"][0]).glob("*.db3"))
    keep = db.read_bytes()
    target = str(out / "work" / "hashes" / "inputs.json")
    cmd = snakemake_cmd(flight, 1, ["-n", target], repo=repo)
    try:
        db.write_bytes(b"\0" * 4096)
        main = subprocess.run(cmd, cwd=repo, capture_output=True, text=True)
        job = subprocess.run([*cmd, "--mode", "remote"], cwd=repo, capture_output=True, text=True)
    finally:
        db.write_bytes(keep)
    assert main.returncode != 0 and "cannot open the recording" in main.stdout + main.stderr
    assert job.returncode == 0, job.stderr[-3000:]
