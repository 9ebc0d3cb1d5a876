# Validate the flight config once, up front, and plan the chunks.
import os
import socket
import sys
from pathlib import Path

sys.path.insert(0, str(Path(workflow.basedir)))

from pipeline.errors import InputError
from pipeline.workflow import context, plan


def _flight_config_path():
    files = [Path(p) for p in workflow.configfiles]
    if not files:
        raise WorkflowError("no flight config: run 'snakemake --configfile FLIGHT.yaml' (ICD section 4)")
    return files[-1].resolve()


# The run context (pipeline.workflow.context): the flight file and the calibration read once with
# the project's loader (YAML 1.2 floats, duplicate keys, alias bombs: the same code as
# `insar-baseline validate`); Snakemake's `config` must hold the same (no --config overrides).
# A job that parses this file again (the SLURM executor's jobs) takes the context the run wrote
# to <output_dir>/work/run.json instead: it does not reopen the recording.
try:
    if workflow.is_main_process:
        CTX = plan.plan_from_file(_flight_config_path(), dict(config))
    else:
        CTX = context.load(context.run_json_path(Path(config["output_dir"]).absolute()))
    FLIGHT = CTX.flight
except InputError as err:
    raise WorkflowError(f"invalid flight: {err}")
PLAN = CTX
OUT = Path(FLIGHT.output_dir)
WORK = OUT / "work"
SIDES = ["ant1", "ant2"]
CHUNKS = list(range(len(PLAN.chunks)))
INPUTS = PLAN.input_files
# what the reading jobs read: the recording, with compressed ROS 1 parts replaced by their
# uncompressed copies (rule unpack_bag)
READ_BAG_FILES = context.bag_files(PLAN.read_bags)
# the provenance hashes, one JSON per hashing job
HASHES = [
    WORK / "hashes" / "inputs.json",
    *[WORK / "hashes" / f"bag_{i}.json" for i in range(len(PLAN.bag_data_files))],
    *[WORK / "hashes" / f"part_{k}.json" for k in PLAN.unpack],
]


onstart:
    # one output_dir, one run at a time, whatever the checkout (pipeline.workflow.plan.lock_output_dir);
    # not in dry runs, nor in the jobs (spawned with --no-hooks)
    try:
        plan.lock_output_dir(FLIGHT, FLIGHT.config_path,
                             f"pid {os.getpid()} on {socket.gethostname()}, checkout {workflow.basedir}, "
                             f"flight config {FLIGHT.config_path}")
    except InputError as err:
        raise WorkflowError(f"invalid flight: {err}")
    context.write_run_json(CTX)  # atomically, only when its content changed


# Every rule's params: where the run context is (constant), what its step uses of it
# (`uses`, per side / chunk / file) and the hash of the code its step imports (`code`), so that a
# job reruns when, and only when, something it uses changed (docs/processing.md, "What reruns").
RUN_JSON = str(context.run_json_path(OUT))


def uses(rule, **kw):
    return context.rule_settings(CTX, rule, **kw)


def code_of(rule):
    return context.step_code_hash(rule)
