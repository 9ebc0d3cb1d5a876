# The rule's step: pipeline/workflow/steps/chain_frames.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import chain_frames

main(snakemake, chain_frames)  # noqa: F821 (snakemake is injected by the script directive)
