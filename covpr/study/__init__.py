"""The indoor study (``covpr bench``), one way through:

- :mod:`~covpr.study.preset`: what a study generates, trains and evaluates, and its declared endpoints;
- :mod:`~covpr.study.stages`: the stages (generate, train, evaluate, grids: orchestration only), which write
  the per-query files and ``study.json``; the stage bodies beside it: :mod:`~covpr.study.bench_train`,
  :mod:`~covpr.study.bench_eval`, :mod:`~covpr.study.bench_grids`, :mod:`~covpr.study.bench_report`, on the
  folder's record :mod:`~covpr.study.bench_folder`;
- :mod:`~covpr.study.per_query`: the per-query files, the one input of the analysis;
- :mod:`~covpr.study.analysis`: ``results.json`` from the per-query files alone;
- :mod:`~covpr.study.report`: ``report.md`` and plots from ``results.json`` and images alone;
- :mod:`~covpr.study.merge`: the same analysis and report for a merge of runs or a rebuild of a folder;
- :mod:`~covpr.study.layout`: the names of every file of a study folder;
- :mod:`~covpr.study.runner`: where each stage runs (here, or as Ray tasks).
"""
