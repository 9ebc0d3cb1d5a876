"""Step ``write_report``: the QC report of the run, ``<output_dir>/report/index.html`` with its
figures (docs/cli.md)."""

from __future__ import annotations


def run(ctx, inputs, outputs, wildcards, threads: int = 1) -> None:
    """``threads``: the rule's (the figures are drawn by as many processes)."""
    from pipeline.report import write_report

    write_report(
        outputs.report,
        baseline=inputs.baseline,
        calibration=ctx.calibration,
        frames={side: inputs[side] for side in ("ant1", "ant2")},
        workers=threads,
    )
