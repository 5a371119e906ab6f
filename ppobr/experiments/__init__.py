"""The user's experiment: what a comparison of methods over seeds needs after a pip install.

``ppobr.experiments.stats`` holds the statistics (IQM, stratified bootstrap, probability of
improvement, Mann-Whitney, Wilcoxon, Holm, detrended std, convergence step, power), one
definition each; the benchmark suite of the repository (``benchmarks/``) imports them. Nothing
here imports torch, and scipy only inside the functions that need it (the ``bench`` extra).
"""
