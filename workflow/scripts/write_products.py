# The rule's step: pipeline/workflow/steps/write_products.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import write_products

main(snakemake, write_products)  # noqa: F821 (snakemake is injected by the script directive)
