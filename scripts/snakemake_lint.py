"""`snakemake --lint` on the workflow, failing on any lint but the ones the project accepts.

Usage: python scripts/snakemake_lint.py [FLIGHT.yaml]   (exit 0: clean, 1: lints, 2: lint failed)

The Snakefile needs a flight to parse; without one, a 0.3 s flight of the test scenario is
simulated into a temporary folder (a few seconds).

Accepted, and why (docs/processing.md):
- "Specify a conda environment or container for each rule": every rule runs in the one locked
  environment of the project (requirements.lock, `make venv`), the same on a laptop and on SLURM;
  a conda or container directive would install a second, unlocked one.
"""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

ACCEPTED = {"Specify a conda environment or container for each rule."}
REPO = Path(__file__).resolve().parent.parent


def main(argv) -> int:
    if len(argv) > 1:
        print(__doc__, file=sys.stderr)
        return 2
    if not argv:
        import tempfile

        from pipeline.sim.flight import load_scenario, simulate

        with tempfile.TemporaryDirectory(prefix="insar-lint-") as tmp:
            sc = load_scenario(REPO / "tests" / "data" / "small_scenario.yaml")
            sc["duration_s"] = 0.3
            return main([str(simulate(sc, Path(tmp) / "sim", output_dir=Path(tmp) / "out"))])
    exe = Path(sys.executable).with_name("snakemake")
    proc = subprocess.run(
        [
            str(exe),
            "--lint",
            "--snakefile",
            str(REPO / "Snakefile"),
            "--directory",
            str(REPO),
            "--configfile",
            str(Path(argv[0]).resolve()),
        ],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    text = proc.stdout + proc.stderr
    if proc.returncode not in (0, 1) or ("Lints for" not in text and proc.returncode):
        print(text[-4000:], file=sys.stderr)
        return 2
    found, where = [], None
    for line in text.splitlines():
        if line.startswith("Lints for"):
            where = line.rstrip(":")
        m = re.match(r"^\s{4}\* (.*?):?$", line)
        if m and m.group(1).rstrip(":") not in ACCEPTED:
            found.append(f"{where}: {m.group(1)}")
    for f in found:
        print(f"lint: {f}", file=sys.stderr)
    print(f"snakemake --lint: {len(found)} lints (accepted: {', '.join(sorted(ACCEPTED))})")
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
