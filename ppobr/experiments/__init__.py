"""The user's experiment: what a comparison of methods over seeds needs after a pip install.

- ``stats``: the statistics (IQM, stratified bootstrap, probability of improvement,
  Mann-Whitney, Wilcoxon, Holm, detrended std, convergence step, the return scale, power), one
  definition each; numpy at import, scipy inside the functions that need it (the ``bench`` extra).
- ``results``: a results directory (layout, run summaries, parked runs, the suite.json manifest).
- ``runner``: the fan-out of runs over local processes or Ray, populations where runs share
  their shapes, resume by skipping finished runs.
- ``compare`` and ``compare_report``: ``ppobr compare`` and its report.

The repository's benchmark suite (``benchmarks/``) imports these; nothing here imports it.
"""
