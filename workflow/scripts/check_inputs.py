# The rule's step: pipeline/workflow/steps/check_inputs.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import check_inputs

main(snakemake, check_inputs)  # noqa: F821 (snakemake is injected by the script directive)
