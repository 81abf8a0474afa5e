"""Matplotlib figures (never imported by the numerical core: ``import smcjax`` does not load it).

Sub-modules: ``smcjax.plots.sweep`` (robustness sweeps), ``smcjax.plots.paper`` (the paper's
figures), ``smcjax.plots.tuning`` (gain tuning).  Every function returns the matplotlib Figure.
"""
