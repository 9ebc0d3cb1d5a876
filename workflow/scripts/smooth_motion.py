# The rule's step: pipeline/workflow/steps/smooth_motion.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import smooth_motion

main(snakemake, smooth_motion)  # noqa: F821 (snakemake is injected by the script directive)
