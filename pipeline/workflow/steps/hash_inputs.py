"""Step ``hash_inputs``: SHA-256 of the small input files (flight config, calibration, SBET,
pulses, bag metadata) for the provenance: ``work/hashes/inputs.json``."""

from __future__ import annotations

from pipeline.workflow.hashing import hash_files


def run(ctx, inputs, outputs, wildcards) -> None:
    hash_files(ctx, ctx.small_input_files, outputs.hashes)
