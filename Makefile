# All targets create the locked environment in .venv/ first (see requirements.lock).
PYTHON ?= python3.11
VENV   := .venv
PY     := $(VENV)/bin/python
CORES  ?= all
FLIGHT ?= config/demo.yaml
# pytest-xdist workers of make test (each test file on one worker: its module fixtures once)
TEST_WORKERS ?= 2

.PHONY: venv test demo run paper bench fuzz clean lint

$(VENV)/.installed: requirements.lock pyproject.toml
	@command -v $(PYTHON) >/dev/null || { echo "error: $(PYTHON) not found; install Python 3.11 or run make PYTHON=/path/to/python3.11"; exit 1; }
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PY) -m pip install --quiet --disable-pip-version-check -r requirements.lock
	$(PY) -m pip install --quiet --disable-pip-version-check --no-deps --no-build-isolation -e .
	touch $@

venv: $(VENV)/.installed

test: venv
	$(PY) -m pytest -q -n $(TEST_WORKERS) --dist loadfile

# ruff (lint and format check, pyproject.toml) and snakemake --lint (scripts/snakemake_lint.py:
# which lints are accepted and why), on the demo flight config (simulated by make demo, or by
# the lint's own small simulation when absent)
lint: venv
	$(VENV)/bin/ruff check pipeline tests workflow/scripts scripts
	$(VENV)/bin/ruff format --check pipeline tests workflow/scripts scripts
	$(PY) scripts/snakemake_lint.py

# The fuzz tests of tests/test_fuzz.py with thousands of cases each (make test runs a few dozen).
fuzz: venv
	INSAR_FUZZ_PROFILE=fuzz $(PY) -m pytest -q tests/test_fuzz.py

paper: venv
	$(PY) -m pipeline.studies.paper --out outputs/paper

demo: venv
	$(PY) -m pipeline.cli demo

run: venv
	$(PY) -m pipeline.cli run $(FLIGHT) --cores $(CORES)

clean:
	rm -rf outputs/*/ .snakemake

# A real single-node SLURM cluster on this machine (root; Debian packages, daemons started by
# hand), then a small flight through the SLURM executor, byte-identical to the local run.
# Not part of `make test`; see docs/slurm.md for what it needs and how long it takes.
.PHONY: test-slurm
test-slurm: venv
	bash scripts/slurm/setup-single-node.sh
	INSAR_SLURM_TEST=1 $(PY) -m pytest -q -p no:cacheprovider --basetemp=/tmp/insar-slurm-test tests/slurm

# Benchmark suites (not part of make test): issue 4's, outputs/bench/bench.{json,md}, ~15 min on 2
# cores; reading the recording (issue 14), outputs/bench/reading.{json,md}, ~30 min the first time
# (it simulates 30 s flights of two raw 100 Hz cameras, 23 GB) and the PNG decoders.
bench: venv
	$(PY) -m pipeline.bench --out outputs/bench
	$(PY) -m pipeline.bench.reading --out outputs/bench
	$(PY) -m pipeline.bench.png_decoders --out outputs/bench
