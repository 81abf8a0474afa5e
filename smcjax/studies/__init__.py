"""Layer 6 — studies over many closed loops: uncertainty sets, statistics, Monte-Carlo sweeps,
worst-case search, gain tuning, the paper's reproduction.  Writes data files; figures are drawn by
:mod:`smcjax.plots` and the command line lives in :mod:`smcjax.cli` (both above this layer).

``smcjax.studies.worst_case(...)`` is :func:`smcjax.studies.worst_case_search.worst_case` (the
module holds the rest of the search: the box, the objective, the ascent, the report).
"""

from smcjax.studies.worst_case_search.search import worst_case as worst_case
