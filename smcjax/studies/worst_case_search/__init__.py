"""Worst-case search over the uncertainty box: objective, ascent, set-up and report (``search``).
"""

from smcjax.studies.worst_case_search.search import BOUND_TOL as BOUND_TOL
from smcjax.studies.worst_case_search.search import FORMAT as FORMAT
from smcjax.studies.worst_case_search.search import GRADIENT_COST as GRADIENT_COST
from smcjax.studies.worst_case_search.search import MAX_CORNERS as MAX_CORNERS
from smcjax.studies.worst_case_search.search import REFERENCE_STEP_FACTOR as REFERENCE_STEP_FACTOR
from smcjax.studies.worst_case_search.search import REFERENCE_TOL_FACTOR as REFERENCE_TOL_FACTOR
from smcjax.studies.worst_case_search.search import WORST_CASE_METRICS as WORST_CASE_METRICS
from smcjax.studies.worst_case_search.search import AscentPath as AscentPath
from smcjax.studies.worst_case_search.search import ParameterBox as ParameterBox
from smcjax.studies.worst_case_search.search import SearchPlan as SearchPlan
from smcjax.studies.worst_case_search.search import WorstCaseObjective as WorstCaseObjective
from smcjax.studies.worst_case_search.search import WorstCaseResult as WorstCaseResult
from smcjax.studies.worst_case_search.search import WorstCaseSetup as WorstCaseSetup
from smcjax.studies.worst_case_search.search import ascend as ascend
from smcjax.studies.worst_case_search.search import check_metric as check_metric
from smcjax.studies.worst_case_search.search import gradient_plan as gradient_plan
from smcjax.studies.worst_case_search.search import make_worst_case_setup as make_worst_case_setup
from smcjax.studies.worst_case_search.search import metric_value as metric_value
from smcjax.studies.worst_case_search.search import objective_for as objective_for
from smcjax.studies.worst_case_search.search import plan_search as plan_search
from smcjax.studies.worst_case_search.search import print_worst_case as print_worst_case
from smcjax.studies.worst_case_search.search import reference_settings as reference_settings
from smcjax.studies.worst_case_search.search import search_engine as search_engine
from smcjax.studies.worst_case_search.search import worst_case as worst_case
