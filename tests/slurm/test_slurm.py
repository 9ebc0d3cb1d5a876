"""A small flight through a real SLURM cluster gives the same bytes as the local run.

Needs a running cluster (``bash scripts/slurm/setup-single-node.sh``) and is skipped unless
``INSAR_SLURM_TEST=1``; ``make test-slurm`` does both. The plain ``make test`` skips it.

The SLURM run goes through the documented user path, ``insar-baseline run FLIGHT --profile
profiles/slurm``: the executor plugin submits every job with ``sbatch``, polls ``sacct``, and each
job runs Snakemake again on the node (``--executor slurm-jobstep``).
"""

from __future__ import annotations

import hashlib
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

if os.environ.get("INSAR_SLURM_TEST") != "1":
    pytest.skip("SLURM test: run `make test-slurm` (sets INSAR_SLURM_TEST=1)", allow_module_level=True)

REPO = Path(__file__).resolve().parents[2]
PY = sys.executable
SNAKEMAKE = str(Path(PY).with_name("snakemake"))
PRODUCTS = ("baseline.h5", "trajectories.h5")
ACCOUNT = os.environ.get("SLURM_ACCOUNT", "insar")
PARTITION = os.environ.get("SLURM_PARTITION", "main")


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def run(cmd, **kw):
    print("+", " ".join(map(str, cmd)), flush=True)
    proc = subprocess.run(cmd, cwd=REPO, text=True, capture_output=True, **kw)
    print(proc.stdout[-20000:])
    print(proc.stderr[-20000:], file=sys.stderr)
    return proc


@pytest.fixture(scope="module")
def flight(tmp_path_factory):
    """A simulated small flight: its config and output_dir."""
    for tool in ("sbatch", "sacct", "sinfo"):
        if shutil.which(tool) is None:
            pytest.fail(f"{tool} not found: run scripts/slurm/setup-single-node.sh first")
    info = subprocess.run(["sinfo", "-h", "-o", "%T"], text=True, capture_output=True)
    assert info.returncode == 0 and re.search(r"idle|mixed|allocated", info.stdout), (
        f"no usable SLURM node (sinfo: {info.stdout!r} {info.stderr!r}); run scripts/slurm/setup-single-node.sh"
    )
    base = tmp_path_factory.mktemp("slurm")
    proc = run(
        [
            PY,
            "-m",
            "pipeline",
            "simulate",
            "tests/data/small_scenario.yaml",
            str(base / "sim"),
            "--output-dir",
            str(base / "out"),
        ]
    )
    assert proc.returncode == 0, proc.stderr
    return base / "sim" / "flight.yaml", base / "out", base


def test_slurm_run_is_byte_identical_to_local(flight):
    # The products' provenance holds the flight config (with its output_dir) and the config's
    # SHA-256, so both runs use the same config and output_dir: local first, moved aside.
    cfg, out, base = flight
    proc = run([SNAKEMAKE, "--cores", "2", "--configfile", str(cfg)])
    assert proc.returncode == 0, proc.stderr[-5000:]
    # The jobs of the DAG, each printed as `localrule NAME:` in a local run; the target rule
    # `all` stays local under SLURM too (it has nothing to run).
    local_jobs = [r for r in re.findall(r"^(?:local)?rule (\w+):$", proc.stderr, flags=re.M) if r != "all"]
    assert "measure_frames" in local_jobs, "local run did not list its jobs"
    local = base / "local"
    out.rename(local)

    env = dict(os.environ, INSAR_SLURM_ACCOUNT=ACCOUNT, INSAR_SLURM_PARTITION=PARTITION)
    proc = run(
        [PY, "-m", "pipeline", "run", str(cfg), "--profile", "profiles/slurm", "--cores", "2"], env=env, timeout=1200
    )
    assert proc.returncode == 0, proc.stderr[-5000:]

    for name in PRODUCTS:
        assert (out / name).is_file(), f"SLURM run wrote no {name}"
        assert sha256(out / name) == sha256(local / name), f"{name} differs between the local and the SLURM run"

    # The jobs really went through SLURM and its accounting: every one COMPLETED, except the
    # workflow's local rules (publish_products: a rename of the complete products; all).
    slurm_local = set(re.findall(r"^localrule (\w+):$", proc.stderr, flags=re.M))
    assert slurm_local <= {"all", "publish_products"}, slurm_local
    local_jobs = [r for r in local_jobs if r not in slurm_local]
    m = re.search(r"SLURM run ID: (\S+)", proc.stdout + proc.stderr)
    assert m, "the SLURM executor did not report its run ID (was it used?)"
    acct = subprocess.run(
        ["sacct", "-n", "-P", "-X", "--name", m.group(1), "--format", "JobID,State,Account,Partition,Comment"],
        text=True,
        capture_output=True,
        check=True,
    ).stdout
    print(acct)
    rows = [line.split("|") for line in acct.splitlines() if line.strip()]
    assert len(rows) == len(local_jobs), f"sacct lists {len(rows)} jobs, expected {len(local_jobs)}:\n{acct}"
    assert {r[1] for r in rows} == {"COMPLETED"}, acct
    assert {r[2] for r in rows} == {ACCOUNT} and {r[3] for r in rows} == {PARTITION}, acct
    rules = {re.sub(r"^rule_(.+?)(_wildcards_.*)?$", r"\1", r[4]) for r in rows}
    assert rules == set(local_jobs), acct
