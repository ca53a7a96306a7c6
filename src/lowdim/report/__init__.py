"""Tables (Markdown + CSV) and figures (PNG) in the paper's layout, from a results store.

``lowdim reproduce --out DIR`` leaves a results store in ``DIR`` (:mod:`lowdim.experiment.store`);
``lowdim report DIR`` (or :func:`write_report`) turns it into ``DIR/report/index.md`` without
running any training or evaluation again. One module per idea:

- :mod:`~lowdim.report.reader`: the store read as untrusted input (checked columns, types, sizes);
- :mod:`~lowdim.report.stats`: a cell's mean +/- std, per-seed means and their IQM, the seed
  bootstrap CI of a mean, the t interval and t-test of a difference from the baseline (paired
  by seed or Welch, one procedure), Holm's adjustment across a table;
- :mod:`~lowdim.report.paper_numbers`: the paper's Tables 1-4 as data;
- :mod:`~lowdim.report.tables`: Tables 1-4 as long DataFrames (the CSVs) and Markdown;
- :mod:`~lowdim.report.figures`: learning curves, mesh curves with fits, failure bars, scatter;
- :mod:`~lowdim.report.render`: the every-5th-frame rollout overlay (offscreen MuJoCo);
- :mod:`~lowdim.report.summary`: "what the numbers show", the method paragraph and the run's
  facts, as prose;
- :mod:`~lowdim.report.writer`: :func:`write_report`, which puts it all together.

Typical use::

    from lowdim.report import write_report
    index = write_report(Path("demo-output"))   # -> demo-output/report/index.md
"""

from lowdim.report.reader import StoreError
from lowdim.report.writer import ReportResult, build_report, write_report

__all__ = ["ReportResult", "StoreError", "build_report", "write_report"]
