"""Leaf package: one self-contained HTML page per run, comparison, overlay, sweep or benchmark.

* :mod:`harness.report.html` -- escaping, tables, embedded data, the page shell (its safety rules);
* :mod:`harness.report.describe` -- the scenario's nominal model and plant effects in words;
* :mod:`harness.report.run_page` -- ``report.html`` of a run / compare / overlay folder;
* :mod:`harness.report.sweep_page` -- ``report.html`` of a sweep folder;
* :mod:`harness.report.bench_page` -- the page of a benchmark result;
* :mod:`harness.report.cli` -- the ``report`` command and the ``--report`` option.
"""
