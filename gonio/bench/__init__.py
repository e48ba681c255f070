"""Reproducible benchmarks behind every quality and speed figure gonio reports.

One module per benchmark, each with a ``run(...)`` that the ``gonio bench``
command (and anything else) calls, and pure functions that turn the recorded
trials into the Markdown report:

* :mod:`gonio.bench.paper_table` -- the seed paper's six materials at six
  rates, gonio's ``fast`` method against the ``paper`` baseline and the
  published figures, with the project's targets checked;
* :mod:`gonio.bench.generalisation` -- ``fast`` on every material of the
  MERL, RGL and Nielsen databases;
* :mod:`gonio.bench.paper_blocks` -- the baseline at several block shapes.

:mod:`gonio.bench.common` holds what they share: the machine header, where
tables come from, and incremental JSON/Markdown writing.
"""
