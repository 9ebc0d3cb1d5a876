"""Glue between the Snakemake DAG and the package: planning, per-stage entry points."""
