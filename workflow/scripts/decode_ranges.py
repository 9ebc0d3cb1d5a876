# The rule's step: pipeline/workflow/steps/decode_ranges.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import decode_ranges

main(snakemake, decode_ranges)  # noqa: F821 (snakemake is injected by the script directive)
