# Thin Snakemake script: see pipeline.workflow.stages.
from pipeline.workflow.stages import run

run(snakemake, "unpack_bag")  # noqa: F821 (snakemake is injected by the script directive)
