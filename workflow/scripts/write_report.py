# The rule's step: pipeline/workflow/steps/write_report.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import write_report

main(snakemake, write_report)  # noqa: F821 (snakemake is injected by the script directive)
