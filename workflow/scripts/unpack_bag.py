# The rule's step: pipeline/workflow/steps/unpack_bag.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import unpack_bag

main(snakemake, unpack_bag)  # noqa: F821 (snakemake is injected by the script directive)
