"""Command line: ``insar-baseline`` (also ``python -m pipeline``). See docs/cli.md.

Commands:
  run FLIGHT [--cores N] [--profile DIR]   process a flight, then write the report and print a summary
  validate FLIGHT                           check every input of a flight, list all problems
  inspect BAG... [--json]                   topics, counts, rates, time spans, gaps of a recording
  report OUTPUT_DIR [--truth TRUTH.h5]      write OUTPUT_DIR/report/index.html
  simulate SCENARIO OUTDIR                  simulate a flight with its truth
  demo                                      simulate, process and evaluate the demo flight

Exit codes: 0 success; 1 processing failed; 2 bad input (the message names file, field, value);
3 wrong usage.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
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


def snakemake_dir() -> Path:
    """Snakemake's working directory, where it keeps ``.snakemake/`` (job metadata, locks, logs):
    the repository, or the folder ``INSAR_SNAKEMAKE_DIR`` names (the test suite gives each
    pytest-xdist worker its own). Every path of a run is absolute, so this changes nothing else."""
    return Path(os.environ.get("INSAR_SNAKEMAKE_DIR") or REPO)


def snakemake_cmd(flight, cores, extra=(), repo=None) -> list[str]:
    """The Snakemake command line that processes a flight (run from the repository root);
    ``repo``: the Snakefile of another copy of the repository, run in that copy."""
    exe = Path(sys.executable).with_name("snakemake")
    return [
        str(exe),
        "--snakefile",
        str(Path(repo or REPO) / "Snakefile"),
        "--directory",
        str(repo or snakemake_dir()),
        "--cores",
        str(cores),
        "--configfile",
        str(Path(flight).resolve()),
        "--rerun-incomplete",
        "--printshellcmds",
        "--show-failed-logs",
        *extra,
    ]


def _unlock_if_stale(output_dir) -> None:
    """Remove the Snakemake lock files a killed run of this output_dir left (the caller has
    checked that no live run holds the output_dir: pipeline.workflow.locks says why that makes
    them stale). Other runs' lock files are kept; Snakemake says which files are locked."""
    from pipeline.workflow.locks import stale_locks

    stale = stale_locks(snakemake_dir(), output_dir)
    if not stale:
        return
    _progress(
        f"removing the stale Snakemake lock of an interrupted run of {output_dir} ({len(stale)} lock files in "
        f"{snakemake_dir() / '.snakemake' / 'locks'}; no run holds that output_dir)"
    )
    for p in stale:
        try:
            p.unlink()
        except FileNotFoundError:
            pass


def _input_error_logged(output_dir, since: float) -> bool:
    """True when a job of this run stopped on bad input: its log (written since ``since``)
    has the InputError line of pipeline.workflow.runner.main (file, key, value)."""
    for p in (Path(output_dir) / "logs").glob("*.log"):
        try:
            if p.stat().st_mtime < since:
                continue
            text = p.read_text(errors="replace")
        except OSError:
            continue
        for line in text.splitlines():
            i = line.find(" ERROR pipeline: ")
            if i >= 0 and not line[i + 17 :].startswith("stage "):
                return True
    return False


def cmd_run(args) -> int:
    from pipeline.io.config import check_flight
    from pipeline.workflow.plan import output_dir_busy, plan_from_file

    problems = check_flight(args.flight, repo_root=REPO)
    if problems:
        print("\n".join(problems), file=sys.stderr)
        return EXIT_INPUT
    # the checks Snakemake makes while it parses (calibration, output_dir, bags, topics), here
    # too, so that they exit 2; InputError -> exit 2 in main
    flight = plan_from_file(Path(args.flight).resolve(), repo_root=REPO).flight
    holder = output_dir_busy(flight.output_dir)
    if holder:
        print(
            f"error: {args.flight}: output_dir = {flight.raw['output_dir']!r}: another run is "
            f"using this output_dir ({holder})",
            file=sys.stderr,
        )
        return EXIT_INPUT
    cores = "all" if args.cores in (None, "all") else str(args.cores)
    extra = []
    if args.profile:
        extra += ["--workflow-profile", str(args.profile)]
    _unlock_if_stale(flight.output_dir)
    t_start = time.time()
    rc = subprocess.call(snakemake_cmd(args.flight, cores, extra), cwd=REPO)
    out = flight.output_dir
    if rc != 0:
        return EXIT_INPUT if _input_error_logged(out, t_start) else EXIT_FAILED
    from pipeline.report import flight_inputs, format_summary, summary

    print(format_summary(summary(**flight_inputs(out))))  # the DAG's write_report rule wrote the report
    print(f"report: {Path(out) / 'report' / 'index.html'}")
    return EXIT_OK


def _report_and_summary(output_dir, truth) -> int:
    """Write the report of a processed flight and print its summary (stdout)."""
    from pipeline.errors import InputError
    from pipeline.report import flight_inputs, format_summary, summary, write_report

    try:
        index = write_report(Path(output_dir) / "report", **flight_inputs(output_dir), truth=truth)
        s = summary(**flight_inputs(output_dir))
    except InputError as err:
        print(f"error: the products were written but the report failed: {err}", file=sys.stderr)
        return EXIT_FAILED
    print(format_summary(s))
    print(f"report: {index}")
    return EXIT_OK


def cmd_report(args) -> int:
    from pipeline.report import flight_inputs, format_summary, summary, write_report

    inputs = flight_inputs(args.output_dir)  # the DAG's layout of output_dir
    index = write_report(Path(args.output_dir) / "report", **inputs, truth=args.truth)  # InputError -> exit 2
    print(format_summary(summary(**inputs)))
    print(f"report: {index}")
    return EXIT_OK


def cmd_inspect(args) -> int:
    from pipeline.inspect_bags import format_inspection, inspect

    info = inspect(args.bags, gps_week=args.gps_week, leap_seconds=args.leap_seconds)
    print(json.dumps(info, indent=2, sort_keys=True) if args.json else format_inspection(info))
    return EXIT_OK


def cmd_validate(args) -> int:
    from pipeline.validate import errors_in, validate

    msgs = validate(args.flight, repo_root=REPO)
    for m in msgs:
        print(m)
    n_err = len(errors_in(msgs))
    print(f"{args.flight}: {n_err} errors, {len(msgs) - n_err} warnings", file=sys.stderr)
    return EXIT_INPUT if n_err else EXIT_OK


def cmd_demo(args) -> int:
    from pipeline.report.accuracy import compare, format_report
    from pipeline.sim.flight import load_scenario, simulate

    sc = load_scenario(args.scenario)  # flight_id checked there: a single path component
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
    from pipeline.io.files import write_text

    write_text(REPO / out / "accuracy.json", json.dumps(stats, indent=2, sort_keys=True) + "\n")
    print(f"\nAccuracy of {REPO / out / 'baseline.h5'} against the simulator's truth:")
    print(format_report(stats))
    return _report_and_summary(REPO / out, simdir / "truth.h5")


def _cores(value: str) -> str:
    """``--cores``: ``all`` or a positive integer (else a usage error, exit 3)."""
    if value == "all" or (value.isdigit() and int(value) >= 1):
        return value
    raise argparse.ArgumentTypeError(f"{value!r}: expected a positive integer or 'all'")


def _int_in(lo: int, hi: int):
    def parse(value: str) -> int:
        try:
            v = int(value)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{value!r}: expected an integer") from None
        if not lo <= v <= hi:
            raise argparse.ArgumentTypeError(f"{value!r}: expected {lo} to {hi}")
        return v

    return parse


def _directory(value: str) -> str:
    if not Path(value).is_dir():
        raise argparse.ArgumentTypeError(f"{value!r}: not a directory")
    return value


class _Parser(argparse.ArgumentParser):
    """argparse with the documented usage exit code (3) instead of argparse's 2."""

    def error(self, message):
        self.print_usage(sys.stderr)
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def main(argv=None) -> int:
    from pipeline.errors import InputError

    ap = _Parser(prog="insar-baseline", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="cmd", required=True, parser_class=_Parser)
    p = sub.add_parser("run", help="process a flight (the Snakemake DAG)")
    p.add_argument("flight", help="flight config YAML (ICD section 4)")
    p.add_argument("--cores", default="all", type=_cores, help="cores to use (default: all)")
    p.add_argument("--profile", type=_directory, help="Snakemake workflow profile directory (e.g. profiles/slurm)")
    p.set_defaults(func=cmd_run)
    p = sub.add_parser("simulate", help="simulate a flight with its truth")
    p.add_argument("scenario", help="scenario YAML (docs/simulator.md)")
    p.add_argument("outdir", help="where to write raw/, flight.yaml and truth.h5")
    p.add_argument("--output-dir", help="output_dir written into the flight config")
    p.set_defaults(func=cmd_simulate)
    p = sub.add_parser("demo", help="simulate the demo flight, process it, print the accuracy")
    p.add_argument("--scenario", default=str(REPO / "config" / "demo.yaml"))
    p.add_argument("--cores", default="all", type=_cores)
    p.add_argument("--resimulate", action="store_true", help="simulate again even if present")
    p.set_defaults(func=cmd_demo)
    p = sub.add_parser("validate", help="check every input of a flight and list all problems")
    p.add_argument("flight", help="flight config YAML (ICD section 4)")
    p.set_defaults(func=cmd_validate)
    p = sub.add_parser("inspect", help="topics, counts, rates, time spans and gaps of a recording")
    p.add_argument("bags", nargs="+", help="ROS 1 .bag files or ROS 2 bag folders (parts of one recording)")
    p.add_argument("--json", action="store_true", help="print JSON instead of text")
    p.add_argument(
        "--gps-week", type=_int_in(0, 9999), help="GPS week for the seconds of week (default: from the stamps)"
    )
    p.add_argument("--leap-seconds", type=_int_in(0, 100), help="GPS-UTC, s (default: from the table)")
    p.set_defaults(func=cmd_inspect)
    p = sub.add_parser("report", help="write OUTPUT_DIR/report/index.html for a processed flight")
    p.add_argument("output_dir", help="the flight's output_dir (holds baseline.h5)")
    p.add_argument("--truth", help="simulator truth.h5: add the error figures")
    p.set_defaults(func=cmd_report)
    args = ap.parse_args(argv)
    try:
        return args.func(args)
    except InputError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_INPUT


if __name__ == "__main__":
    sys.exit(main())
