"""Quality report of a processed flight: ``<output_dir>/report/index.html`` with PNG figures.

The report is static (HTML + PNG next to it, no scripts, no network) and is meant for a
radar engineer deciding whether the baseline of a flight can be used. It reads the files it is
given (by the rule ``write_report``, or `flight_inputs` for the command line) and no other:

- ``baseline.h5`` (the product, ICD section 5),
- the per-frame table ``frames.h5`` of each side (optional: panels without it say "no data"),
- the calibration (optional: a file, or as read, the run context's in the DAG; else the one in
  the product's ``provenance`` root attribute, or the file named in the flight config inside it),
- optionally the simulator's ``truth.h5`` (same dataset names as the product).

Figures (file names fixed, see docs/cli.md): `FIGURES` and, with a truth, `TRUTH_FIGURES`.

The modules: `stats` (streaming medians, moments, time bins: memory does not grow with the
flight), `pulses` and `frames` (one pass over ``baseline.h5`` and over each ``frames.h5``),
`ranges` (the laser range against the solved pose), `accuracy` (the product against the truth),
`load` (the inputs, read once), `summary` (the numbers), `figures` and `html` (the page).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from pipeline.report.figures import FIGURE_TEXT, FIGURES, TRUTH_FIGURES
from pipeline.report.load import flight_inputs
from pipeline.report.summary import format_summary, summary

__all__ = ["write_report", "summary", "format_summary", "flight_inputs", "FIGURES", "TRUTH_FIGURES", "FIGURE_TEXT"]


def write_report(report_dir, *, baseline, frames=None, calibration=None, truth=None, workers: int = 1) -> Path:
    """Write ``<report_dir>/index.html``, ``summary.json`` and the figures.

    Parameters
    ----------
    report_dir : path-like
        The folder to write (created; a flight's ``<output_dir>/report``).
    baseline : path-like
        The product ``baseline.h5``.
    frames : dict, optional
        ``{"ant1": path, "ant2": path}`` of the per-frame tables ``frames.h5``; a side left out
        has no per-frame panels ("no data").
    calibration : path-like or dict, optional
        The calibration file, or the calibration read (``{"ant1": SideCalibration, ...}``, as
        `pipeline.io.config.load_calibration` returns it: the DAG gives the run context's);
        without it, the calibration in the product's provenance.
    truth : path-like, optional
        Simulator ``truth.h5``: adds the error figures and the accuracy table.
    workers : int
        Processes drawing the figures (`pipeline.report.figures.draw`); the same files either way.

    Returns
    -------
    Path
        The ``index.html`` written.

    Raises
    ------
    pipeline.errors.InputError
        No or unreadable ``baseline.h5``; a given frames table or truth missing; a truth for
        other pulses; the report folder a symbolic link.
    """
    from pipeline.errors import InputError
    from pipeline.io.files import write_text
    from pipeline.report.figures import draw
    from pipeline.report.html import page
    from pipeline.report.load import load
    from pipeline.report.summary import summary_of

    ld = load(baseline, frames, calibration, truth, plots=True)
    s = summary_of(ld)
    rep = Path(report_dir)
    if rep.is_symlink():  # the figures would be written outside output_dir (pipeline.io.files)
        raise InputError(rep, "report", os.readlink(rep), "the report folder is a symbolic link", "remove the link")
    rep.mkdir(parents=True, exist_ok=True)
    figs = draw(ld, rep, truth=truth is not None, workers=workers)
    write_text(rep / "summary.json", json.dumps(s, indent=2, sort_keys=True, default=float) + "\n")
    index = rep / "index.html"
    write_text(index, page(s, ld, figs))
    return index
