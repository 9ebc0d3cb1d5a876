"""Shared fixtures: small simulated flights, processed once per test session."""

from __future__ import annotations

import os
import subprocess
from pathlib import Path

import pytest
import yaml

from pipeline.cli import REPO, snakemake_cmd
from pipeline.sim.flight import load_scenario, merge, simulate

SMALL = REPO / "tests" / "data" / "small_scenario.yaml"


@pytest.fixture(scope="session", autouse=True)
def _snakemake_dir_per_worker(tmp_path_factory):
    """Under pytest-xdist (make test) each worker's Snakemake runs keep their ``.snakemake/`` in
    the worker's own folder (pipeline.cli.snakemake_dir): Snakemake removes the whole
    ``.snakemake/locks/`` when a run ends, which would race with another worker's run starting
    in the same directory. A plain ``pytest`` keeps the repository's, as a user's run does."""
    worker = os.environ.get("PYTEST_XDIST_WORKER")
    if not worker or os.environ.get("INSAR_SNAKEMAKE_DIR"):
        yield
        return
    d = tmp_path_factory.getbasetemp() / f"snakemake-{worker}"
    d.mkdir(exist_ok=True)
    os.environ["INSAR_SNAKEMAKE_DIR"] = str(d)
    yield
    del os.environ["INSAR_SNAKEMAKE_DIR"]


def run_dag(flight_yaml, cores=2, check=True, extra=()):
    """Run the Snakemake DAG on a flight config; returns the CompletedProcess."""
    proc = subprocess.run(
        snakemake_cmd(flight_yaml, cores, ["--quiet", "all", *extra]), cwd=REPO, capture_output=True, text=True
    )
    if check and proc.returncode:
        raise AssertionError(f"snakemake failed ({proc.returncode}):\n{proc.stdout[-4000:]}\n{proc.stderr[-8000:]}")
    return proc


def with_processing(flight_yaml, out_yaml, output_dir, **processing):
    """A copy of a flight config with another output_dir and processing knobs."""
    d = yaml.safe_load(Path(flight_yaml).read_text())
    d["output_dir"] = str(output_dir)
    if processing:
        d["processing"] = dict(d.get("processing", {}), **processing)
    # relative input paths stay valid: keep the copy beside the original
    Path(out_yaml).write_text(yaml.safe_dump(d, sort_keys=False))
    return Path(out_yaml)


@pytest.fixture(scope="session")
def small_flight(tmp_path_factory):
    """The small flight (ROS 2 sqlite3, mono8), simulated and processed: (simdir, outdir)."""
    root = tmp_path_factory.mktemp("small")
    sim, out = root / "sim", root / "out"
    flight = simulate(load_scenario(SMALL), sim, output_dir=out)
    run_dag(flight)
    return sim, out


@pytest.fixture(scope="session")
def variant_flight(tmp_path_factory):
    """ROS 1, split in 3 parts, PNG images, crossing a GPS week boundary: (simdir, outdir)."""
    root = tmp_path_factory.mktemp("variant")
    sim, out = root / "sim", root / "out"
    sc = merge(
        load_scenario(SMALL),
        {
            "flight_id": "variant",
            "seed": 11,
            # GPS week 2316 starts 2024-05-26T00:00:00 GPS = 2024-05-25T23:59:42 UTC
            "start_utc": "2024-05-25T23:59:41",
            "bag": {"format": "ros1", "parts": 3, "encoding": "png"},
            "write_leap_seconds": False,
        },
    )
    flight = simulate(sc, sim, output_dir=out)
    run_dag(flight)
    return sim, out


# ----------------------------------------------------------------------------- fuzzing profiles
# tests/test_fuzz.py decorates its tests with FUZZ: a few dozen examples each in `make test`
# (derandomized, so the suite is reproducible), thousands in `make fuzz`
# (INSAR_FUZZ_PROFILE=fuzz, random). The profiles are registered, not loaded: other tests keep
# their own settings.
import os as _os

from hypothesis import HealthCheck as _HealthCheck, settings as _settings

_FUZZ_COMMON = dict(
    deadline=None,
    suppress_health_check=[_HealthCheck.function_scoped_fixture, _HealthCheck.too_slow, _HealthCheck.data_too_large],
)
_settings.register_profile("insar-suite", max_examples=40, derandomize=True, database=None, **_FUZZ_COMMON)
_settings.register_profile("insar-fuzz", max_examples=1500, **_FUZZ_COMMON)
FUZZ_PROFILE = "insar-" + _os.environ.get("INSAR_FUZZ_PROFILE", "suite")
FUZZ = _settings(_settings.get_profile(FUZZ_PROFILE))
