"""Reproducible benchmarks behind every quality and speed figure gonio reports.

One module per benchmark, each with a ``run(...)`` that ``gonio bench NAME``
calls, writing ``benchmarks/results/NAME.json`` and ``NAME.md``:

* :mod:`gonio.bench.paper_table` -- the seed paper's six materials at six
  rates, ``fast`` against the ``paper`` baseline and the published figures;
* :mod:`gonio.bench.generalisation` -- ``fast`` on every material of the
  MERL, RGL and Nielsen databases;
* :mod:`gonio.bench.paper_blocks` -- the baseline at several block shapes;
* :mod:`gonio.bench.rig` -- serial round trips per second against the
  simulator process;
* :mod:`gonio.bench.service` -- readings per second through the REST API and
  progress-poll latency;
* :mod:`gonio.bench.sim_quality` -- the whole pipeline (``gonio demo``) on the
  seed materials, scored against the truth, and the demo's own time.

:mod:`gonio.bench.common` holds what they share: the machine header, where
tables come from, verdicts, and incremental JSON/Markdown writing.
"""
