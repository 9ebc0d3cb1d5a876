# The rule's step: pipeline/workflow/steps/measure_frames.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import measure_frames

main(snakemake, measure_frames)  # noqa: F821 (snakemake is injected by the script directive)
