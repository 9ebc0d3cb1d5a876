# Validate the flight config once, up front, and plan the chunks.
import sys
from pathlib import Path

sys.path.insert(0, str(Path(workflow.basedir)))

from pipeline.errors import InputError
from pipeline.workflow import plan


def _flight_config_path():
    files = [Path(p) for p in workflow.configfiles]
    if not files:
        raise WorkflowError("no flight config: run 'snakemake --configfile FLIGHT.yaml' (ICD section 4)")
    return files[-1].resolve()


try:
    PLAN = plan.make_plan(dict(config), _flight_config_path())
except InputError as err:
    raise WorkflowError(f"invalid flight: {err}")

FLIGHT = PLAN.flight
OUT = Path(FLIGHT.output_dir)
WORK = OUT / "work"
SIDES = ["ant1", "ant2"]
CHUNKS = list(range(len(PLAN.chunks)))
INPUTS = PLAN.input_files
