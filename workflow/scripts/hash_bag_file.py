# Thin Snakemake script: see pipeline.workflow.stages.
from pipeline.workflow.stages import run

run(snakemake, "hash_bag_file")  # noqa: F821 (snakemake is injected by the script directive)
