"""Command line: ``insar-baseline`` (also ``python -m pipeline``).

Exit codes: 0 success; 1 processing failed; 2 bad input (the message names file, field, value);
3 wrong usage.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
EXIT_OK, EXIT_FAILED, EXIT_INPUT, EXIT_USAGE = 0, 1, 2, 3


def _progress(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def cmd_simulate(args) -> int:
    from pipeline.sim.flight import load_scenario, simulate

    sc = load_scenario(args.scenario)
    flight = simulate(sc, args.outdir, output_dir=args.output_dir, progress=_progress)
    print(flight)
    return EXIT_OK


def snakemake_cmd(flight, cores, extra=()) -> list[str]:
    """The Snakemake command line that processes a flight (run from the repository root)."""
    exe = Path(sys.executable).with_name("snakemake")
    return [str(exe), "--snakefile", str(REPO / "Snakefile"), "--directory", str(REPO),
            "--cores", str(cores), "--configfile", str(Path(flight).resolve()),
            "--rerun-incomplete", "--printshellcmds", "--show-failed-logs", *extra]


def cmd_run(args) -> int:
    from pipeline.errors import InputError
    from pipeline.io.config import check_flight

    problems = check_flight(args.flight)
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return EXIT_INPUT
    cores = "all" if args.cores in (None, "all") else str(args.cores)
    extra = []
    if args.profile:
        extra += ["--workflow-profile", str(args.profile)]
    rc = subprocess.call(snakemake_cmd(args.flight, cores, extra), cwd=REPO)
    return EXIT_OK if rc == 0 else EXIT_FAILED


def cmd_demo(args) -> int:
    from pipeline.evaluate import compare, format_report
    from pipeline.sim.flight import load_scenario, simulate

    sc = load_scenario(args.scenario)
    simdir = REPO / "outputs" / sc["flight_id"] / "sim"
    out = Path("outputs") / sc["flight_id"]
    if not (simdir / "truth.h5").exists() or args.resimulate:
        _progress(f"simulating {args.scenario} -> {simdir}")
        simulate(sc, simdir, output_dir=out, progress=_progress)
    flight = simdir / "flight.yaml"
    rc = subprocess.call(snakemake_cmd(flight, args.cores), cwd=REPO)
    if rc:
        return EXIT_FAILED
    stats = compare(REPO / out / "baseline.h5", simdir / "truth.h5")
    (REPO / out / "accuracy.json").write_text(json.dumps(stats, indent=2, sort_keys=True) + "\n")
    print(f"\nAccuracy of {REPO / out / 'baseline.h5'} against the simulator's truth:")
    print(format_report(stats))
    return EXIT_OK


def main(argv=None) -> int:
    from pipeline.errors import InputError

    ap = argparse.ArgumentParser(prog="insar-baseline", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("run", help="process a flight (the Snakemake DAG)")
    p.add_argument("flight", help="flight config YAML (ICD section 4)")
    p.add_argument("--cores", default="all", help="cores to use (default: all)")
    p.add_argument("--profile", help="Snakemake workflow profile directory (e.g. profiles/slurm)")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("simulate", help="simulate a flight with its truth")
    p.add_argument("scenario", help="scenario YAML (docs/simulator.md)")
    p.add_argument("outdir", help="where to write raw/, flight.yaml and truth.h5")
    p.add_argument("--output-dir", help="output_dir written into the flight config")
    p.set_defaults(func=cmd_simulate)
    p = sub.add_parser("demo", help="simulate the demo flight, process it, print the accuracy")
    p.add_argument("--scenario", default=str(REPO / "config" / "demo.yaml"))
    p.add_argument("--cores", default="all")
    p.add_argument("--resimulate", action="store_true", help="simulate again even if present")
    p.set_defaults(func=cmd_demo)
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
