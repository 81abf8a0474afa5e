"""Worst-case search over the uncertainty box: the objective J(z) and its engine (``objective``), the
projected ascent (``ascent``), the set-up, plan and search with :func:`worst_case` (``search``) and
the printed report (``report``); the box itself is :class:`smcjax.studies.uncertainty.ParameterBox`.
"""

from smcjax.studies.uncertainty import BOUND_TOL as BOUND_TOL
from smcjax.studies.uncertainty import ParameterBox as ParameterBox
from smcjax.studies.worst_case_search.ascent import AscentPath as AscentPath
from smcjax.studies.worst_case_search.ascent import ascend as ascend
from smcjax.studies.worst_case_search.objective import WORST_CASE_METRICS as WORST_CASE_METRICS
from smcjax.studies.worst_case_search.objective import WorstCaseObjective as WorstCaseObjective
from smcjax.studies.worst_case_search.objective import check_metric as check_metric
from smcjax.studies.worst_case_search.objective import gradient_plan as gradient_plan
from smcjax.studies.worst_case_search.objective import metric_value as metric_value
from smcjax.studies.worst_case_search.objective import objective_for as objective_for
from smcjax.studies.worst_case_search.objective import search_engine as search_engine
from smcjax.studies.worst_case_search.report import print_worst_case as print_worst_case
from smcjax.studies.worst_case_search.search import FORMAT as FORMAT
from smcjax.studies.worst_case_search.search import (
    FORWARD_BATCHES_ON_GRADIENT_PROGRAM as FORWARD_BATCHES_ON_GRADIENT_PROGRAM,
)
from smcjax.studies.worst_case_search.search import GRADIENT_COST as GRADIENT_COST
from smcjax.studies.worst_case_search.search import MAX_CORNERS as MAX_CORNERS
from smcjax.studies.worst_case_search.search import REFERENCE_STEP_FACTOR as REFERENCE_STEP_FACTOR
from smcjax.studies.worst_case_search.search import REFERENCE_TOL_FACTOR as REFERENCE_TOL_FACTOR
from smcjax.studies.worst_case_search.search import SearchPlan as SearchPlan
from smcjax.studies.worst_case_search.search import WorstCaseResult as WorstCaseResult
from smcjax.studies.worst_case_search.search import WorstCaseSetup as WorstCaseSetup
from smcjax.studies.worst_case_search.search import forward_program as forward_program
from smcjax.studies.worst_case_search.search import make_worst_case_setup as make_worst_case_setup
from smcjax.studies.worst_case_search.search import plan_search as plan_search
from smcjax.studies.worst_case_search.search import reference_settings as reference_settings
from smcjax.studies.worst_case_search.search import worst_case as worst_case
