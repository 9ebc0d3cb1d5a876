"""Quality report of a processed flight: ``<output_dir>/report/index.html`` with PNG figures.

The report is static (HTML + PNG next to it, no scripts, no network) and is meant for a
radar engineer deciding whether the baseline of a flight can be used. It reads

- ``<output_dir>/baseline.h5`` (the product, ICD section 5),
- ``<output_dir>/work/ant{1,2}/frames.h5`` (per-frame table of each side; optional),
- the calibration from the product's ``provenance`` root attribute (JSON; falls back to the
  calibration file named in the flight config inside it),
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
from pipeline.report.summary import format_summary, summary

__all__ = ["write_report", "summary", "format_summary", "FIGURES", "TRUTH_FIGURES", "FIGURE_TEXT"]


def write_report(output_dir, truth_path=None) -> Path:
    """Write ``<output_dir>/report/index.html`` and its figures.

    Parameters
    ----------
    output_dir : path-like
        A processed flight's ``output_dir`` (``baseline.h5``, ``work/ant*/frames.h5``).
    truth_path : path-like, optional
        Simulator ``truth.h5``: adds the error figures and the accuracy table.

    Returns
    -------
    Path
        The ``index.html`` written.

    Raises
    ------
    pipeline.errors.InputError
        No or unreadable ``baseline.h5``; truth missing or for other pulses.
    """
    from pipeline.errors import InputError
    from pipeline.io.files import write_text
    from pipeline.report.figures import draw
    from pipeline.report.html import page
    from pipeline.report.load import load
    from pipeline.report.summary import summary_of

    output_dir = Path(output_dir)
    ld = load(output_dir, truth_path, plots=True)
    s = summary_of(ld)
    rep = output_dir / "report"
    if rep.is_symlink():  # the figures would be written outside output_dir (pipeline.io.files)
        raise InputError(rep, "report", os.readlink(rep), "the report folder is a symbolic link",
                         "remove the link")
    rep.mkdir(parents=True, exist_ok=True)
    figs = draw(ld, rep, truth=truth_path is not None)
    write_text(rep / "summary.json", json.dumps(s, indent=2, sort_keys=True, default=float) + "\n")
    index = rep / "index.html"
    write_text(index, page(s, ld, figs))
    return index
