# The rule's step: pipeline/workflow/steps/estimate_nominal.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import estimate_nominal

main(snakemake, estimate_nominal)  # noqa: F821 (snakemake is injected by the script directive)
