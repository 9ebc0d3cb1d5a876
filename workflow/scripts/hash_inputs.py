# The rule's step: pipeline/workflow/steps/hash_inputs.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import hash_inputs

main(snakemake, hash_inputs)  # noqa: F821 (snakemake is injected by the script directive)
