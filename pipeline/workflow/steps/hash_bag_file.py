"""Step ``hash_bag_file``: SHA-256 of one data file of the recording (and its MCAP chunk CRCs),
``work/hashes/bag_<i>.json``: a job per file, so that on a cluster the hashing of a recording
split in parts runs on as many nodes."""

from __future__ import annotations

from pipeline.workflow.hashing import hash_files


def run(ctx, inputs, outputs, wildcards) -> None:
    hash_files(ctx, [ctx.bag_data_files[int(wildcards.i)]], outputs.hashes)
