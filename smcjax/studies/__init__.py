"""Layer 6 — studies over many closed loops: uncertainty sets, statistics, Monte-Carlo sweeps,
gain tuning, the paper's reproduction.  Writes data files; figures are drawn by
:mod:`smcjax.plots` and the command line lives in :mod:`smcjax.cli` (both above this layer)."""
