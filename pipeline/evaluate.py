"""Compare a product with a simulator's truth: an alias of `pipeline.report.accuracy`.

The one implementation is the report's (`pipeline.report.accuracy.compare`, block by block);
this name stays for code written against it.
"""

from pipeline.report.accuracy import ARCSEC, compare, format_report

__all__ = ["compare", "format_report", "ARCSEC"]
