# The rule's step: pipeline/workflow/steps/hash_bag_file.py (run through pipeline.workflow.runner).
from pipeline.workflow.runner import main
from pipeline.workflow.steps import hash_bag_file

main(snakemake, hash_bag_file)  # noqa: F821 (snakemake is injected by the script directive)
