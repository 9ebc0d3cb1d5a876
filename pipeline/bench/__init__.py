"""Benchmark suite of issue 4 (``make bench``, not part of ``make test``).

Every figure is measured side by side with its baseline in the same run, interleaved and
repeated, and reported as a ratio (the machine is shared, absolute timings are noisy). See
``docs/performance.md`` and :mod:`pipeline.bench.suite`.
"""
